"""kinematics_node and the guard say what they do: ready, refusals (throttled),
parameter changes, shutdown summary (read from /rosout, as `ros2 topic echo` would)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import PointStamped  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cmm_ros.nodes.kinematics_node import KinematicsNode  # noqa: E402
from cmm_ros.nodes.messages import joint_state  # noqa: E402
from cmm_ros.nodes.qos import command_qos, data_qos  # noqa: E402
from cmm_ros.nodes.workspace_guard_node import WorkspaceGuardNode  # noqa: E402

pytestmark = pytest.mark.ros


def _texts(logs: list, name: str) -> list[str]:
    return [m.msg for m in logs if m.name == name]


class _Rosout:
    """A probe node reading /rosout and the nodes under test on one executor: ``logs``
    (the Log messages so far), ``spin()`` (one turn), ``stop(node)`` (its shutdown, which
    it logs); every node still there destroyed by :meth:`close`."""

    def __init__(self, context: object) -> None:
        self.logs: list = []
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes: list = []
        self.probe = rclpy.create_node('log_probe', context=context)
        self.probe.create_subscription(Log, '/rosout', self.logs.append, QoSProfile(
            depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.add(self.probe)

    def add(self, *nodes: object) -> None:
        for node in nodes:
            self.nodes.append(node)
            self.executor.add_node(node)

    def spin(self) -> None:
        self.executor.spin_once(timeout_sec=0.02)

    def stop(self, node: object) -> None:
        self.executor.remove_node(node)
        node.destroy_node()
        self.nodes.remove(node)

    def close(self) -> None:
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


@pytest.fixture
def rosout(ros_context) -> Iterator[_Rosout]:
    """A :class:`_Rosout` in the test's context, closed after the test."""
    watch = _Rosout(ros_context)
    try:
        yield watch
    finally:
        watch.close()


def test_kinematics_and_guard_logs(ros_context, rosout) -> None:
    logs, spin, probe = rosout.logs, rosout.spin, rosout.probe
    # live changes allowed (they are locked by default) so that the log of one shows
    kin = KinematicsNode(context=ros_context,
                         parameter_overrides=[Parameter('allow_live_changes', value=True)])
    guard = WorkspaceGuardNode(context=ros_context)
    rosout.add(kin, guard)
    wait_for(lambda: any('ready' in t for t in _texts(logs, 'kinematics_node'))
             and any('ready' in t for t in _texts(logs, 'workspace_guard_node')),
             10.0, spin, 'ready lines')
    js = probe.create_publisher(JointState, 'joint_states', data_qos())
    req = probe.create_publisher(PointStamped, 'target/request', command_qos())
    wait_for(lambda: js.get_subscription_count() >= 1 and req.get_subscription_count() >= 1,
             10.0, spin, 'subscriptions')
    for i in range(50):  # 50 refused samples: one throttled warning, not 50
        js.publish(joint_state(10**9 + i, [0.1, 0.1, 0.1], [0.0, 0.0, 0.0]))
    bad = PointStamped()
    bad.header.frame_id = 'cmm_frame'
    bad.point.x, bad.point.y, bad.point.z = 0.0, 0.0, 0.9
    req.publish(bad)
    wait_for(lambda: sum(kin.diagnostics.rejected.values()) == 50
             and any('refused target' in t for t in _texts(logs, 'workspace_guard_node')),
             10.0, spin, 'refusals')
    refusals = [t for t in _texts(logs, 'kinematics_node') if 'refused sample' in t]
    assert 1 <= len(refusals) <= 3 and 'out_of_range' in refusals[0]
    assert 'unreachable' in next(t for t in _texts(logs, 'workspace_guard_node')
                                 if 'refused target' in t)
    assert kin.set_parameters([Parameter('range_margin', value=2e-6)])[0].successful
    assert not kin.set_parameters([Parameter('geometry.l_min', value=0.9)])[0].successful
    wait_for(lambda: any('parameter range_margin: 1e-06 -> 2e-06' in t
                         for t in _texts(logs, 'kinematics_node'))
             and any('parameter change refused: geometry.l_min' in t
                     for t in _texts(logs, 'kinematics_node')), 10.0, spin, 'param logs')
    rosout.stop(kin)
    rosout.stop(guard)
    wait_for(lambda: any(t.startswith('shutdown: 0 samples solved') and 'out_of_range' in t
                         for t in _texts(logs, 'kinematics_node'))
             and any(t.startswith('shutdown: 0 targets accepted')
                     for t in _texts(logs, 'workspace_guard_node')), 10.0, spin,
             'shutdown summaries')


def test_ready_lines_name_the_topics_in_force_and_the_driver_sums_up(ros_context,
                                                                      rosout) -> None:
    """The ready line named topics before remapping (`joint_states` under
    `-r joint_states:=/legs`); interferometer_node had no shutdown summary; a locked
    parameter's descriptor says it is locked (`ros2 param describe`)."""
    from cmm_ros.nodes.interferometer_node import InterferometerNode
    logs, spin = rosout.logs, rosout.spin
    kin = KinematicsNode(context=ros_context,
                         cli_args=['--ros-args', '-r', 'joint_states:=/legs', '-r',
                                   'probe/point:=/cmm/p'])
    drv = InterferometerNode(context=ros_context, cli_args=['--ros-args', '-r',
                                                           'joint_states:=/legs'])
    rosout.add(kin, drv)
    wait_for(lambda: any(t.startswith('ready: /legs -> /cmm/p, /probe/pose')
                         for t in _texts(logs, 'kinematics_node'))
             and any(t.startswith('ready: /target/accepted -> /legs at 1000 Hz')
                     for t in _texts(logs, 'interferometer_node')), 10.0, spin,
             'ready lines with the remapped names')
    d = kin.describe_parameters(['geometry.l_max'])[0]
    assert 'locked' in d.additional_constraints
    rosout.stop(drv)
    wait_for(lambda: any(t.startswith('shutdown: ') and 'samples published' in t
                         for t in _texts(logs, 'interferometer_node')), 10.0, spin,
             "the driver's shutdown summary")


def test_sim_time_nodes_report_without_clock_and_say_when_it_is_switched(ros_context,
                                                                         rosout) -> None:
    """Under use_sim_time a node's /diagnostics stopped with /clock (after a replay the
    node looked dead), and use_sim_time could be flipped live without a log line."""
    from diagnostic_msgs.msg import DiagnosticArray
    logs, spin = rosout.logs, rosout.spin
    diags: list = []
    rosout.probe.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 100)
    guard = WorkspaceGuardNode(context=ros_context, parameter_overrides=[
        Parameter('use_sim_time', value=True)])
    rosout.add(guard)
    # no /clock at all: the status timer runs on the steady clock
    wait_for(lambda: any(st.name.endswith('workspace_guard_node')
                         for m in diags for st in m.status), 10.0, spin,
             'a status without /clock')
    assert guard.set_parameters([Parameter('use_sim_time', value=False)])[0].successful
    wait_for(lambda: any('use_sim_time -> False' in t
                         for t in _texts(logs, 'workspace_guard_node')), 10.0, spin,
             'the switch logged')
