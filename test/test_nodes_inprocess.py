"""The three nodes on one executor in an isolated Context."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from _faults import pause
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cmm_ros.core.model.config import CmmConfig  # noqa: E402
from cmm_ros.core.model.errormodel import output_covariance  # noqa: E402
from cmm_ros.core.model.kinematics import inverse  # noqa: E402
from cmm_ros.core.uncertainty.task import total_parameter_covariance  # noqa: E402
from cmm_ros.nodes.interferometer_node import InterferometerNode  # noqa: E402
from cmm_ros.nodes.kinematics_node import KinematicsNode  # noqa: E402
from cmm_ros.nodes.messages import covariance_from_pose, joint_state  # noqa: E402
from cmm_ros.nodes.workspace_guard_node import WorkspaceGuardNode  # noqa: E402

pytestmark = pytest.mark.ros


def test_kinematics_known_point_and_refusals(ros_context, harness) -> None:
    # l_min lowered so that a sample can be in range but inconsistent (0.2 m < |(a_i, b_i)|)
    node = KinematicsNode(context=ros_context,
                          parameter_overrides=[Parameter('geometry.l_min', value=0.1)])
    h = harness(node)
    poses = h.listen(PoseWithCovarianceStamped, 'probe/pose')
    points = h.listen(PointStamped, 'probe/point')
    cfg = CmmConfig(convention='rectangular')  # the nodes' default
    target = np.array([0.012, -0.021, 0.41])
    legs = inverse(target, cfg.geometry)
    bad = [
        joint_state(2_000, [math.nan, 0.4, 0.4], [0, 0, 0]),          # non_finite
        joint_state(2_000, [0.05, 0.45, 0.45], [0, 0, 0]),            # out_of_range
        joint_state(2_000, [0.2, 0.2, 0.2], [0, 0, 0]),               # inconsistent
    ]
    wrong_names = joint_state(2_000, legs, [0, 0, 0])
    wrong_names.name = ['a', 'b', 'c']
    short = joint_state(2_000, legs, [0, 0, 0])
    short.position = [0.4, 0.4]
    good = joint_state(1_000_000_123, legs, [0, 0, 0])
    back = joint_state(5, legs, [0, 0, 0])                            # stamp_backwards
    pub = h.publisher(JointState, 'joint_states', 1000)
    for m in [*bad, wrong_names, short, good, back]:
        pub.publish(m)
    wait_for(lambda: sum(node.diagnostics.rejected.values()) >= 6 and poses and points, 5.0,
             h.spin,
             what='all samples processed')
    assert dict(node.diagnostics.rejected) == {
        'non_finite': 1, 'out_of_range': 1, 'inconsistent': 1, 'wrong_names': 1,
        'wrong_length': 1, 'stamp_backwards': 1}
    assert len(poses) == 1 and len(points) == 1
    pose = poses[0]
    got = np.array([pose.pose.pose.position.x, pose.pose.pose.position.y,
                    pose.pose.pose.position.z])
    np.testing.assert_allclose(got, target, atol=1e-9)
    assert (pose.header.stamp.sec, pose.header.stamp.nanosec) == (1, 123)
    assert pose.header.frame_id == 'cmm_frame' and points[0].header.frame_id == 'cmm_frame'
    # total of one sample: systematic plus the default 1 nm reading noise (random)
    expect = output_covariance(target, cfg.geometry,
                               total_parameter_covariance(cfg.parameter_covariance, 1e-9))
    np.testing.assert_allclose(covariance_from_pose(pose), expect, rtol=1e-6, atol=0)
    full = np.asarray(pose.pose.covariance).reshape(6, 6)
    assert np.all(full[3:, :] == 0) and np.all(full[:, 3:] == 0)
    assert pose.pose.pose.orientation.w == 1.0


def test_diagnostics_report_refusals(ros_context, harness) -> None:
    node = KinematicsNode(context=ros_context)
    h = harness(node)
    diags = h.listen(DiagnosticArray, '/diagnostics', 10)
    pub = h.publisher(JointState, 'joint_states', 10)
    pub.publish(joint_state(1, [math.nan, 0.4, 0.4], [0, 0, 0]))
    wait_for(lambda: node.diagnostics.rejected, 5.0, h.spin, 'refusal')
    node.diagnostics.publish()

    def reported() -> bool:
        for arr in diags:
            kv = {v.key: v.value for v in arr.status[0].values}
            if kv.get('rejected.non_finite') == '1':
                return True
        return False
    wait_for(reported, 5.0, h.spin, 'diagnostics with the refusal')
    assert diags[-1].status[0].hardware_id == 'cmm-kinematics'


def test_guard_then_interferometer_moves_there(ros_context, harness) -> None:
    sim = InterferometerNode(context=ros_context, parameter_overrides=[
        Parameter('rate_hz', value=500.0), Parameter('simulator.max_speed', value=0.1),
        Parameter('simulator.true_geometry', value='nominal'),
        Parameter('simulator.noise_sigma', value=0.0)])
    kin = KinematicsNode(context=ros_context)
    guard = WorkspaceGuardNode(context=ros_context)
    h = harness(sim, kin, guard)
    points = h.listen(PointStamped, 'probe/point')
    rejected = h.listen(DiagnosticStatus, 'target/rejected')
    states = h.listen(JointState, 'joint_states')
    req = h.publisher(PointStamped, 'target/request', 10)
    wait_for(lambda: len(points) > 10, 10.0, h.spin, 'measurements')
    for xyz in [(0.0, 0.0, 0.6), (0.05, 0.05, 0.45), (0.01, 0.02, 0.42)]:
        m = PointStamped()
        m.header.frame_id = 'cmm_frame'
        m.point.x, m.point.y, m.point.z = xyz
        req.publish(m)
    target = np.array([0.01, 0.02, 0.42])

    def at_target() -> bool:
        p = points[-1].point
        return bool(np.linalg.norm([p.x - target[0], p.y - target[1], p.z - target[2]]) < 1e-9)
    wait_for(at_target, 10.0, h.spin, 'platform at the accepted target')
    assert [r.message for r in rejected] == ['unreachable', 'sigma_too_high']
    vals = {kv.key: float(kv.value) for kv in rejected[1].values if kv.key != 'frame_id'}
    assert vals['sigma_principal'] > vals['sigma_max'] == 1.75e-6  # the guard's default
    assert vals['k95'] == pytest.approx(2.796, abs=1e-3)
    # stamps on the exact sample grid of 500 Hz (strictly increasing; a sample this
    # test's reader missed on a loaded machine is a gap of whole periods, never off-grid)
    ns = np.array([s.header.stamp.sec * 10**9 + s.header.stamp.nanosec for s in states])
    assert ns.size > 10 and np.all(np.diff(ns) > 0)
    np.testing.assert_array_equal((ns - ns[0]) % 2_000_000, np.zeros(ns.size, dtype=np.int64))
    assert list(states[0].name) == ['leg_1', 'leg_2', 'leg_3']


def test_block_mode_driver_to_kinematics(ros_context, harness) -> None:
    """Batched mode: every sample of the driver's blocks comes out of kinematics once."""
    from sensor_msgs.msg import PointCloud2

    from cmm_ros.nodes.batch import unpack_probe

    drv = InterferometerNode(context=ros_context, parameter_overrides=[
        Parameter('rate_hz', value=20000.0), Parameter('block.size', value=500),
        Parameter('block.decimation', value=100),
        Parameter('simulator.true_geometry', value='nominal')])
    kin = KinematicsNode(context=ros_context,
                         parameter_overrides=[Parameter('block.enabled', value=True)])
    h = harness(drv, kin)
    blocks = h.listen(PointCloud2, 'probe/points_block', depth=100)
    singles = h.listen(PoseWithCovarianceStamped, 'probe/pose')
    wait_for(lambda: len(blocks) >= 6 and len(singles) >= 5, 10.0, h.spin, "blocks")
    drv.stop()
    published = drv.diagnostics.count
    wait_for(lambda: kin.block_samples >= published and len(blocks) * 500 >= published, 5.0,
             h.spin, "drain")
    stamps = np.concatenate([unpack_probe(b)[0] for b in blocks])
    status = np.concatenate([unpack_probe(b)[3] for b in blocks])
    assert (status == 0).all()
    # exact grid, no gap, no duplicate: 20 kHz = 50 us
    assert (np.diff(stamps) == 50_000).all()
    pts = np.concatenate([unpack_probe(b)[1] for b in blocks])
    np.testing.assert_allclose(pts[0], [0.0, 0.0, 0.4], atol=1e-6)
    # the decimated per-sample topic carries every 100th sample with the same point
    single_ns = [s.header.stamp.sec * 10**9 + s.header.stamp.nanosec for s in singles]
    idx = np.searchsorted(stamps, single_ns[0])
    assert stamps[idx] == single_ns[0]
    p = singles[0].pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], pts[idx], atol=1e-12)
    assert np.all(np.diff(single_ns) == 100 * 50_000)


def test_stale_samples_refused_against_wall_and_sim_time(ros_context, harness) -> None:
    """max_sample_age: live stamps pass, an hour-old stamp is 'stale'; under use_sim_time the
    node compares with /clock, so a replayed (old) sample passes when /clock is its time."""
    import time

    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    legs = inverse(np.array([0.0, 0.01, 0.4]), CmmConfig().geometry)
    live = KinematicsNode('kin_live', context=ros_context,
                          parameter_overrides=[Parameter('max_sample_age', value=1.0)])
    sim = KinematicsNode('kin_sim', context=ros_context, namespace='sim',
                         parameter_overrides=[Parameter('max_sample_age', value=1.0),
                                              Parameter('use_sim_time', value=True)])
    h = harness(live, sim)
    points = h.listen(PointStamped, 'probe/point')
    sim_points = h.listen(PointStamped, '/sim/probe/point')
    pub = h.publisher(JointState, 'joint_states', 100)
    sim_pub = h.publisher(JointState, '/sim/joint_states', 100)
    clock_pub = h.publisher(Clock, '/clock', 10)
    hour_ago = time.time_ns() - 3600 * 10**9
    pub.publish(joint_state(hour_ago, legs, [0, 0, 0]))
    pub.publish(joint_state(time.time_ns(), legs, [0, 0, 0]))
    wait_for(lambda: points and live.diagnostics.rejected.get('stale'), 5.0, h.spin,
             'live samples processed')
    assert dict(live.diagnostics.rejected) == {'stale': 1} and len(points) == 1
    assert 'max_sample_age' in live.diagnostics.last_error
    # sim time at the old stamp: the same hour-old sample is current there
    sec, nsec = divmod(hour_ago, 10**9)
    clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=nsec)))
    wait_for(lambda: sim.get_clock().now().nanoseconds == hour_ago, 5.0, h.spin, '/clock')
    sim_pub.publish(joint_state(hour_ago + 1000, legs, [0, 0, 0]))
    sim_pub.publish(joint_state(time.time_ns(), legs, [0, 0, 0]))  # an hour "in the future"
    # an hour ahead: refused 'future' (max_future, 5 s by default) before the age check
    wait_for(lambda: sim_points and sim.diagnostics.rejected.get('future'), 5.0, h.spin,
             'sim-time samples processed')
    assert len(sim_points) == 1
    assert (sim_points[0].header.stamp.sec, sim_points[0].header.stamp.nanosec) == (
        divmod(hour_ago + 1000, 10**9))


def test_kinematics_waits_for_its_subscribers_before_taking_samples(ros_context,
                                                                    harness) -> None:
    # wait_for_subscribers = 1: no joint_states subscription (so no sample taken, nothing
    # published that a recorder would miss) until probe/point and probe/pose are matched
    node = KinematicsNode(context=ros_context,
                          parameter_overrides=[Parameter('wait_for_subscribers', value=1)])
    h = harness(node)
    pub = h.probe.create_publisher(JointState, 'joint_states', 1000)
    for _ in range(20):
        h.spin()
    assert node.state == 'waiting_for_subscribers'
    assert pub.get_subscription_count() == 0
    poses = h.listen(PoseWithCovarianceStamped, 'probe/pose')
    wait_for(lambda: node._pub_pose.get_subscription_count() == 1, 5.0, h.spin, 'pose matched')
    for _ in range(20):
        h.spin()
    assert node.state == 'waiting_for_subscribers'  # probe/point has no subscriber yet
    points = h.listen(PointStamped, 'probe/point')
    wait_for(lambda: node.state == 'measuring' and pub.get_subscription_count() == 1, 5.0,
             h.spin, 'both matched, joint_states subscribed')
    assert not node.started_without_subscribers
    legs = inverse(np.array([0.0, 0.01, 0.4]), CmmConfig().geometry)
    pub.publish(joint_state(1_000, legs, [0, 0, 0]))
    wait_for(lambda: poses and points, 5.0, h.spin, 'first sample published')
    assert node._status()[2]['last_stamp_ns'] == 1_000


def test_kinematics_wait_for_subscribers_times_out_with_a_warning(ros_context,
                                                                   harness) -> None:
    node = KinematicsNode(context=ros_context, parameter_overrides=[
        Parameter('wait_for_subscribers', value=1),
        Parameter('wait_for_subscribers_timeout', value=0.2)])
    h = harness(node)
    wait_for(lambda: node.state == 'measuring', 5.0, h.spin, 'start after the timeout')
    assert node.started_without_subscribers
    level, message, values = node._status()
    assert level == DiagnosticStatus.WARN
    assert 'started without' in message and values['started_without_subscribers'] is True


def test_kinematics_says_when_its_leg_stream_is_unmatched_or_silent(ros_context, harness,
                                                                    monkeypatch) -> None:
    """A measuring node with no joint_states writer, or a matched one that sends nothing
    (what a restarted node fed by nobody looks like), is a WARN naming it; input clears it."""
    import cmm_ros.nodes.kinematics_node as kn
    monkeypatch.setattr(kn, 'INPUT_SILENT_S', 0.3)  # the 2 s of the node, shortened
    node = KinematicsNode(context=ros_context)
    h = harness(node)
    assert node.state == 'measuring'
    level, message, values = node._status()
    assert level == DiagnosticStatus.WARN and 'no joint_states publisher matched' in message
    assert values['joint_states_publishers'] == 0 and values['input_messages'] == 0
    pub = h.publisher(JointState, 'joint_states', 10)
    wait_for(lambda: node._sub.get_publisher_count() == 1, 5.0, h.spin, 'writer matched')
    pause(kn.INPUT_SILENT_S + 0.1, h.spin)
    level, message, values = node._status()
    assert level == DiagnosticStatus.WARN, message
    assert '1 joint_states publisher(s) matched, nothing received for' in message
    assert values['joint_states_publishers'] == 1
    assert values['input_idle_s'] >= kn.INPUT_SILENT_S
    legs = inverse(np.array([0.0, 0.01, 0.4]), node.params.config.geometry)
    pub.publish(joint_state(time.time_ns(), legs, [0, 0, 0]))
    wait_for(lambda: node.input_messages == 1, 5.0, h.spin, 'the sample received')
    level, message, values = node._status()
    assert (level, message) == (DiagnosticStatus.OK, 'ok'), message
    assert values['input_messages'] == 1 and values['input_idle_s'] < kn.INPUT_SILENT_S


def test_diagnostics_separate_systematic_and_random_parts(ros_context, harness) -> None:
    from cmm_ros.core.uncertainty.task import random_covariance
    node = KinematicsNode(context=ros_context,
                          parameter_overrides=[Parameter('noise_sigma', value=5e-9)])
    h = harness(node)
    diags = h.listen(DiagnosticArray, '/diagnostics', 10)
    poses = h.listen(PoseWithCovarianceStamped, 'probe/pose')
    assert node.uncertainty_split() == {}          # nothing measured yet
    cfg = node.params.config   # the node's own (live default: rectangular)
    target = np.array([0.03, -0.02, 0.38])
    pub = h.publisher(JointState, 'joint_states', 10)
    pub.publish(joint_state(1_000, inverse(target, cfg.geometry), [0, 0, 0]))
    wait_for(lambda: poses, 5.0, h.spin, 'probe/pose')
    sys_cov = output_covariance(target, cfg.geometry, cfg.parameter_covariance)
    rand_cov = random_covariance(target, cfg.geometry, 5e-9)
    # probe/pose is the total; the two parts add up to it
    np.testing.assert_allclose(covariance_from_pose(poses[0]), sys_cov + rand_cov, rtol=1e-9,
                               atol=1e-12 * sys_cov.max())
    node.diagnostics.publish()

    def split() -> dict[str, float] | None:
        for arr in diags:
            kv = {v.key: v.value for v in arr.status[0].values}
            if 'sigma_random.z' in kv:
                return {k: float(v) for k, v in kv.items() if k.startswith(('sigma_', 'noise'))}
        return None
    wait_for(lambda: split() is not None, 5.0, h.spin, 'diagnostics with the split')
    kv = split()
    assert kv is not None and kv['noise_sigma'] == 5e-9
    for i, axis in enumerate('xyz'):
        assert kv[f'sigma_systematic.{axis}'] == pytest.approx(math.sqrt(sys_cov[i, i]), rel=1e-9)
        assert kv[f'sigma_random.{axis}'] == pytest.approx(math.sqrt(rand_cov[i, i]), rel=1e-9)
    assert 1e-9 < kv['sigma_random.principal'] < 1e-8 < 1e-7 < kv['sigma_systematic.principal']
    # a live change of the noise changes the random part only
    node.set_parameters([Parameter('noise_sigma', value=1e-8)])
    got = node.uncertainty_split()
    assert got['sigma_random.x'] == pytest.approx(2 * kv['sigma_random.x'], rel=1e-9)
    assert got['sigma_systematic.x'] == pytest.approx(kv['sigma_systematic.x'], rel=1e-12)


def test_batched_mode_publishes_the_total_and_updates_the_split(ros_context) -> None:
    from cmm_ros.core.uncertainty.task import random_covariance
    from cmm_ros.nodes.batch import pack_legs, unpack_probe
    node = KinematicsNode(context=ros_context,
                          parameter_overrides=[Parameter('noise_sigma', value=3e-9)])
    try:
        cfg = node.params.config
        pts = np.array([[0.0, 0.0, 0.4], [0.02, 0.01, 0.42], [0.0, 0.0, 0.4]])
        legs = inverse(pts, cfg.geometry)
        legs[2, 0] = math.nan                                  # last sample refused
        out = node.process_block(pack_legs(np.array([10, 20, 30]), legs,
                                           np.array([True, True, False])))
        _, got_pts, cov, status = unpack_probe(out)
        assert status.tolist() == [0, 0, 1]
        expect = (output_covariance(pts[:2], cfg.geometry, cfg.parameter_covariance)
                  + random_covariance(pts[:2], cfg.geometry, 3e-9))
        np.testing.assert_allclose(cov[:2], expect, rtol=1e-9, atol=1e-12 * expect.max())
        split = node.uncertainty_split()                      # the last *accepted* sample
        assert split['last_point.x'] == pytest.approx(0.02, abs=1e-9)
    finally:
        node.destroy_node()
def test_block_topics_only_in_block_mode(ros_context) -> None:
    """Per-sample mode (the default) advertises no *_block topic."""
    per_sample = InterferometerNode(context=ros_context)
    kin = KinematicsNode(context=ros_context)
    block_kin = KinematicsNode('kin_blocks', context=ros_context, namespace='b',
                               parameter_overrides=[Parameter('block.enabled', value=True)])
    try:
        names = {n for n, _ in kin.get_topic_names_and_types()}
        for node in (per_sample, kin):
            pubs = {n for n, _ in node.get_publisher_names_and_types_by_node(
                node.get_name(), node.get_namespace())}
            subs = {n for n, _ in node.get_subscriber_names_and_types_by_node(
                node.get_name(), node.get_namespace())}
            assert not any(t.endswith('_block') for t in pubs | subs), (pubs, subs)
        pubs = {n for n, _ in block_kin.get_publisher_names_and_types_by_node('kin_blocks', '/b')}
        subs = {n for n, _ in block_kin.get_subscriber_names_and_types_by_node('kin_blocks',
                                                                                '/b')}
        assert '/b/probe/points_block' in pubs and '/b/joint_states_block' in subs
        assert '/joint_states_block' not in names
    finally:
        for n in (per_sample, kin, block_kin):
            n.destroy_node()


def test_diagnostics_status_names_are_fully_qualified(ros_context, harness) -> None:
    kin = KinematicsNode(context=ros_context, namespace='cmm')
    guard = WorkspaceGuardNode(context=ros_context)
    h = harness(kin, guard)
    diags = h.listen(DiagnosticArray, '/diagnostics')
    names = lambda: {s.name for a in diags for s in a.status}  # noqa: E731
    wait_for(lambda: {'/cmm/kinematics_node', '/workspace_guard_node'} <= names(), 5.0, h.spin,
             'both nodes reporting')
