"""Worst-case bound of the systematic error over the tolerance box (issue 22).

The bound must hold for every machine within +-eps: checked by enumerating all 2^15 =
32768 corners of the box (exact forward kinematics of each corner machine against the
nominal) at the envelope's centre, axis and corner points, at the design's tolerances and
at 100 times them (where the second-order terms are 1e4 times larger).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIG

from cmm_ros.core.model.config import Tolerances
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.uncertainty.coverage import (
    ENVELOPE_POINT_NAMES,
    envelope_points,
    machine_offsets,
    true_errors,
)
from cmm_ros.core.uncertainty.worstcase import (
    box_corners,
    corner_errors,
    worst_case_systematic,
    worst_corner,
)

LIVE = load_config(CONFIG)
POINTS = envelope_points()


@pytest.mark.parametrize('factor', [1.0, 100.0])
def test_bound_holds_at_every_corner_of_the_tolerance_box(factor: float) -> None:
    eps = LIVE.tolerances.eps * factor
    corners = box_corners(eps)
    assert corners.shape == (32768, 15)
    assert np.array_equal(np.abs(corners), np.broadcast_to(eps, corners.shape))
    assert len({tuple(np.sign(r)) for r in corners}) == 32768          # all distinct
    errors = corner_errors(POINTS, LIVE.geometry, corners)             # (32768, 15, 3)
    worst = np.abs(errors).max(axis=0)                                 # (15, 3)
    bound = worst_case_systematic(POINTS, LIVE.geometry, eps)
    first = worst_case_systematic(POINTS, LIVE.geometry, eps, second_order=False)
    for i, name in enumerate(ENVELOPE_POINT_NAMES):
        assert np.all(worst[i] <= bound[i]), (name, worst[i], bound[i])
    # and it is tight: the exact maximum is the first-order one up to second-order terms
    rel = np.abs(worst - first) / first
    assert rel.max() < 1e-5 * factor, rel.max()
    # the first-order bound alone is exceeded by the exact kinematics somewhere: the
    # second-order allowance is needed, not decoration
    assert np.any(worst > first)


def test_worst_corner_attains_the_bound_and_random_machines_stay_inside() -> None:
    p = np.array([0.05, -0.05, 0.45])
    corner = worst_corner(p, LIVE.geometry, LIVE.tolerances)           # (3, 15)
    e = corner_errors(p[None], LIVE.geometry, corner)[:, 0, :]        # row k: axis k's corner
    first = worst_case_systematic(p, LIVE.geometry, LIVE.tolerances, second_order=False)
    np.testing.assert_allclose(np.abs(np.diag(e)), first, rtol=1e-5)
    assert np.all(np.abs(np.diag(e)) <= worst_case_systematic(p, LIVE.geometry,
                                                             LIVE.tolerances))
    # machines drawn uniformly inside the box: far inside the bound
    rng = np.random.default_rng(3)
    dev = rng.uniform(-1.0, 1.0, (20000, 15)) * LIVE.tolerances.eps
    inside = np.abs(corner_errors(POINTS, LIVE.geometry, dev))
    assert np.all(inside <= worst_case_systematic(POINTS, LIVE.geometry, LIVE.tolerances))


def test_corner_errors_are_the_coverage_true_errors() -> None:
    """Two implementations of 'the node's error on a machine' agree."""
    from cmm_ros.core.model.errormodel import KinematicsModel
    dev = box_corners(LIVE.tolerances)[::4096]
    a, b, o = machine_offsets(LIVE.geometry, dev)
    err, _, _ = true_errors(KinematicsModel(LIVE.geometry, LIVE.parameter_covariance), a, b, o,
                            POINTS)
    np.testing.assert_allclose(corner_errors(POINTS, LIVE.geometry, dev), err, rtol=0,
                               atol=1e-15)


def test_bound_is_larger_than_the_published_sigma_and_scales_with_eps() -> None:
    b1 = worst_case_systematic(POINTS, LIVE.geometry, LIVE.tolerances)
    b2 = worst_case_systematic(POINTS, LIVE.geometry, 2 * LIVE.tolerances.eps,
                               second_order=False)
    np.testing.assert_allclose(b2, 2 * worst_case_systematic(POINTS, LIVE.geometry,
                                                             LIVE.tolerances,
                                                             second_order=False), rtol=1e-12)
    from cmm_ros.core.model.errormodel import output_covariance
    sig = np.sqrt(np.diagonal(output_covariance(POINTS, LIVE.geometry,
                                                LIVE.parameter_covariance), axis1=1, axis2=2))
    assert np.all(b1 > 2.8 * sig)   # beyond the 95 % ellipsoid's semi-axis everywhere


def test_bad_tolerances_are_refused() -> None:
    with pytest.raises(ValueError, match='15 finite values'):
        worst_case_systematic(POINTS, LIVE.geometry, np.ones(14))
    with pytest.raises(ValueError, match='15 finite values'):
        worst_case_systematic(POINTS, LIVE.geometry, -LIVE.tolerances.eps)
    assert np.all(worst_case_systematic(POINTS, LIVE.geometry,
                                        Tolerances((0,) * 3, (0,) * 3, (0,) * 3,
                                                   (0,) * 3, (0,) * 3)) == 0.0)


def test_cmm_uncertainty_states_the_bound() -> None:
    cmm = str(Path(sys.executable).parent / 'cmm')
    r = subprocess.run([cmm, 'uncertainty', '--point', '0', '0', '0.4', '--config', str(CONFIG),
                        '--ndig', '1', '--json'], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)['worst_case_systematic']
    np.testing.assert_allclose(got, worst_case_systematic([0, 0, 0.4], LIVE.geometry,
                                                          LIVE.tolerances), rtol=1e-12)


@pytest.mark.ros
def test_kinematics_node_publishes_the_bound_on_diagnostics(ros_context, harness) -> None:
    pytest.importorskip('rclpy')
    from conftest import wait_for
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from cmm_ros.core.model.kinematics import inverse
    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.nodes.messages import joint_state
    node = KinematicsNode(context=ros_context)
    h = harness(node)
    diags = h.listen(DiagnosticArray, '/diagnostics', 10)
    poses = h.listen(PoseWithCovarianceStamped, 'probe/pose')
    target = np.array([0.04, 0.03, 0.43])
    pub = h.publisher(JointState, 'joint_states', 10)
    pub.publish(joint_state(1_000, inverse(target, LIVE.geometry), [0, 0, 0]))
    wait_for(lambda: poses, 5.0, h.spin, 'probe/pose')
    node.diagnostics.publish()

    def values() -> dict[str, str] | None:
        for arr in diags:
            kv = {v.key: v.value for v in arr.status[0].values}
            if 'worst_case_systematic.z' in kv:
                return kv
        return None
    wait_for(lambda: values() is not None, 5.0, h.spin, 'diagnostics with the bound')
    kv = values()
    assert kv is not None
    want = worst_case_systematic(target, LIVE.geometry, LIVE.tolerances)
    for i, axis in enumerate('xyz'):
        assert float(kv[f'worst_case_systematic.{axis}']) == pytest.approx(want[i], rel=1e-6)
    assert kv['worst_case_systematic.basis'].startswith('tolerance box')
    # a full (posterior) covariance has no box: no bound, and it says why
    cal = KinematicsNode(context=ros_context, node_name='kin_calibrated', parameter_overrides=[
        Parameter('tolerance.covariance',
                  value=[float(v) for v in LIVE.parameter_covariance.reshape(-1)])])
    try:
        cal._last_point = tuple(target)
        got = cal.uncertainty_split()
    finally:
        cal.destroy_node()
    assert 'worst_case_systematic.x' not in got
    assert got['worst_case_systematic.basis'].startswith('none')
