"""The real executables as subprocesses with ``--ros-args --params-file config/cmm.yaml``."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from _faults import Proc, node_proc
from conftest import CONFIG, wait_for

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cmm_ros.core.model.config_file import load_config  # noqa: E402
from cmm_ros.core.model.errormodel import output_covariance  # noqa: E402
from cmm_ros.core.model.kinematics import inverse  # noqa: E402
from cmm_ros.core.uncertainty.task import total_parameter_covariance  # noqa: E402
from cmm_ros.nodes.messages import covariance_from_pose, joint_state  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess]

def start(exe: str, log_dir: Path, params: Path = CONFIG) -> Proc:
    """An executable with ``--ros-args --params-file params``, its output in ``log_dir``."""
    return node_proc(exe, log_dir, params=params)


def stop(proc: Proc) -> int:
    """SIGTERM, wait (bounded), SIGKILL if needed; the exit status."""
    return proc.stop(signal.SIGTERM, timeout=5.0)


def test_kinematics_process_known_point(probe, tmp_path) -> None:
    node, spin = probe
    poses: list = []
    node.create_subscription(PoseWithCovarianceStamped, 'probe/pose', poses.append, 100)
    pub = node.create_publisher(JointState, 'joint_states', 100)
    cfg = load_config(CONFIG)
    target = np.array([0.03, -0.02, 0.38])
    legs = inverse(target, cfg.geometry)
    proc = start('kinematics_node', tmp_path)
    try:
        stamp = 0

        def answered() -> bool:
            nonlocal stamp
            stamp += 1_000_000
            pub.publish(joint_state(stamp, legs, [0.0, 0.0, 0.0]))
            return bool(poses)
        wait_for(answered, 20.0, spin, 'probe/pose from the kinematics_node process')
    finally:
        stop(proc)
    pose = poses[0]
    got = np.array([pose.pose.pose.position.x, pose.pose.pose.position.y,
                    pose.pose.pose.position.z])
    np.testing.assert_allclose(got, target, atol=1e-9, rtol=0)
    # total of one sample: systematic plus the default 1 nm reading noise (random)
    expect = output_covariance(target, cfg.geometry,
                               total_parameter_covariance(cfg.parameter_covariance, 1e-9))
    np.testing.assert_allclose(covariance_from_pose(pose), expect, rtol=1e-9, atol=0)
    assert pose.header.frame_id == 'cmm_frame'


def test_guard_process_verdicts(probe, tmp_path) -> None:
    node, spin = probe
    accepted: list = []
    rejected: list = []
    sub_acc = node.create_subscription(PointStamped, 'target/accepted', accepted.append, 10)
    sub_rej = node.create_subscription(DiagnosticStatus, 'target/rejected', rejected.append, 10)
    pub = node.create_publisher(PointStamped, 'target/request', 10)
    proc = start('workspace_guard_node', tmp_path)

    def request(xyz) -> None:
        m = PointStamped()
        m.header.frame_id = 'cmm_frame'
        m.point.x, m.point.y, m.point.z = xyz
        pub.publish(m)
    try:
        # matched both ways (not only seen in the graph): no verdict can be lost
        wait_for(lambda: pub.get_subscription_count() > 0 and sub_acc.get_publisher_count() > 0
                 and sub_rej.get_publisher_count() > 0, 20.0, spin,
                 'guard process matched')
        for xyz in [(0.0, 0.0, 0.6), (0.05, 0.05, 0.45), (0.0, 0.01, 0.4)]:
            request(xyz)
        wait_for(lambda: len(rejected) >= 2 and accepted, 10.0, spin, 'three verdicts')
    finally:
        stop(proc)
    assert [r.message for r in rejected] == ['unreachable', 'sigma_too_high']
    assert accepted[0].point.y == 0.01
    high = {kv.key: kv.value for kv in rejected[1].values}
    # config/cmm.yaml: rectangular convention, guard.sigma_max 1.75 um
    assert float(high['sigma_principal']) > float(high['sigma_max']) == 1.75e-6
    unreach = {kv.key: kv.value for kv in rejected[0].values}
    assert float(unreach['leg_1']) > float(unreach['l_max'])


@pytest.mark.parametrize('exe', ['kinematics_node', 'workspace_guard_node',
                                 'interferometer_node'])
def test_invalid_params_file_exits_nonzero_naming_parameter(tmp_path, exe) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text(CONFIG.read_text().replace('l_min: 0.300', 'l_min: 0.600'))
    proc = start(exe, tmp_path, bad)
    try:
        proc.popen.wait(timeout=30)
    finally:
        rc = stop(proc)
    out = proc.output()           # stdout and stderr
    assert rc == 2, out
    assert 'geometry.l_min' in out
    assert 'Traceback' not in out
