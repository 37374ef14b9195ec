"""Coverage of the published uncertainty (issue 12): core, calibration and the real node.

"True error" = position the node computes from the leg readings with its configured
geometry - true probe position, on machines whose deviations are uniform within +-eps
(as interferometer_node's simulator draws them). The published 95 % region is the 3-D
ellipsoid of the 3x3 block of probe/pose with k_p = sqrt(chi2_3^-1(0.95)) = 2.7955.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _faults import node_proc
from conftest import CONFIG, FAST_TIER, REPO, wait_for
from scipy.stats import binomtest, chi2

from cmm_ros.core.calibration.artifact import load_artifact, standard_plate_poses
from cmm_ros.core.calibration.fit import identify
from cmm_ros.core.calibration.probing_data import (
    STREAM_PROBING,
    simulate_probing,
    virtual_machine,
    virtual_setup,
)
from cmm_ros.core.model.config import CmmConfig
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.model.errormodel import KinematicsModel, output_covariance
from cmm_ros.core.model.kinematics import forward, inverse
from cmm_ros.core.simulation.simulator import draw_true_geometry
from cmm_ros.core.uncertainty.coverage import (
    BUILD_DISTRIBUTIONS,
    K95_3D,
    calibration_coverage,
    clopper_pearson,
    coverage_of_models,
    coverage_over_machines,
    draw_deviations,
    envelope_points,
    machine_offsets,
    mahalanobis2,
    simulated_calibration,
    true_errors,
)
from cmm_ros.core.uncertainty.task import total_parameter_covariance

PLATE = load_artifact(REPO / 'config' / 'artifacts' / 'ball_plate_5x5_20mm.yaml')
LIVE = CmmConfig(convention='rectangular')
SOURCE = CmmConfig()  # eps = 3 sigma
POINTS = envelope_points()


def test_k95_is_the_chi2_quantile_and_envelope_points() -> None:
    assert K95_3D ** 2 == pytest.approx(chi2.ppf(0.95, 3), rel=1e-12)
    assert POINTS.shape == (15, 3)
    np.testing.assert_allclose(POINTS[0], [0, 0, 0.4])
    corners = {tuple(np.round(p * 1e3).astype(int).tolist()) for p in POINTS[7:]}
    assert corners == {(sx * 50, sy * 50, 400 + sz * 50)
                       for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)}


def test_clopper_pearson_matches_scipy_and_edges() -> None:
    for k, n in ((0, 20), (19, 20), (20, 20), (958, 1000), (5, 10)):
        lo, hi = clopper_pearson(k, n)
        ci = binomtest(k, n).proportion_ci(0.95, method='exact')
        assert float(lo) == pytest.approx(ci.low, abs=1e-12)
        assert float(hi) == pytest.approx(ci.high, abs=1e-12)
    with pytest.raises(ValueError, match='0 <= k <= n'):
        clopper_pearson(3, 2)


def test_true_error_is_the_simulator_machine_read_by_the_node() -> None:
    """The vectorised path equals draw_true_geometry + inverse + forward, machine by machine."""
    model = KinematicsModel(LIVE.geometry, LIVE.parameter_covariance)
    for seed in (0, 1, 2):
        true = draw_true_geometry(LIVE.geometry, LIVE.tolerances, np.random.default_rng(seed))
        a, b = true.joint_offsets()
        err, computed, cov = true_errors(model, a[None], b[None],
                                         np.asarray(true.leg_offset)[None], POINTS)
        legs = inverse(POINTS, true)                       # what the interferometer reads
        np.testing.assert_allclose(computed[0], forward(legs, LIVE.geometry), atol=1e-12)
        np.testing.assert_allclose(err[0], computed[0] - POINTS, atol=0)
        np.testing.assert_allclose(cov[0], output_covariance(computed[0], LIVE.geometry,
                                                             LIVE.parameter_covariance),
                                   rtol=1e-10)
    # the vectorised draw: every deviation within +-eps, leg entries are the offsets
    d = draw_deviations(LIVE.tolerances, 2000, np.random.default_rng(3))
    assert np.all(np.abs(d) <= LIVE.tolerances.eps)
    assert np.all(np.abs(d).max(axis=0) > 0.99 * LIVE.tolerances.eps)
    _, _, o = machine_offsets(LIVE.geometry, d)
    np.testing.assert_array_equal(o, d[:, :3])


def test_mahalanobis_of_a_known_case() -> None:
    cov = np.diag([1.0, 4.0, 9.0])
    assert float(mahalanobis2([1.0, 2.0, 3.0], cov)) == pytest.approx(3.0)


def test_rectangular_default_covers_and_source_convention_does_not() -> None:
    """>= 1000 machines over centre, axis and corner points: pooled in 93-98 %."""
    live = coverage_over_machines(KinematicsModel(LIVE.geometry, LIVE.parameter_covariance),
                                  LIVE.geometry, LIVE.tolerances, 2000,
                                  np.random.default_rng(12))
    assert 0.93 <= live.pooled <= 0.98, live.pooled
    lo, hi = live.per_point_interval()
    assert np.all(hi >= 0.93) and np.all(lo <= 0.98)          # every point consistent too
    src = coverage_over_machines(KinematicsModel(SOURCE.geometry, SOURCE.parameter_covariance),
                                 SOURCE.geometry, SOURCE.tolerances, 2000,
                                 np.random.default_rng(12))
    assert src.pooled < 0.6                                    # the 51.7 %
    # the same machines: only the published covariance differs
    np.testing.assert_array_equal(live.rms_error, src.rms_error)
    np.testing.assert_array_equal(live.n_valid, src.n_valid)
    assert not np.array_equal(live.rms_sigma, src.rms_sigma)
    # the published rectangular sigma is the spread of the true errors (first order)
    np.testing.assert_allclose(live.rms_sigma, live.rms_error, rtol=0.06)


def test_config_file_is_the_live_default() -> None:
    cfg = load_config(CONFIG)
    assert cfg.convention == 'rectangular'
    np.testing.assert_array_equal(cfg.parameter_covariance, LIVE.parameter_covariance)


def _calibrated(seed: int, prior: bool = True, artifact_error_scale: float = 1.0):
    """``cmm calibrate --simulate --seed S [--artifact-error-scale F]`` in the core: the
    machine and its fit (widened by the fit check when it finds a misfit)."""
    sim = simulated_calibration(LIVE, PLATE, seed, prior=prior,
                                artifact_error_scale=artifact_error_scale)
    return sim.true, sim.result


def test_simulated_calibration_is_the_fit_of_the_seeded_machine() -> None:
    """simulated_calibration = virtual_machine + virtual_setup + simulate_probing + identify
    (+ dwell floor, + the fit check, which leaves this consistent fit alone)."""
    seed = 4
    true = virtual_machine(LIVE.geometry, LIVE.tolerances, seed)
    poses, centres = virtual_setup(PLATE, standard_plate_poses(), seed)
    data = simulate_probing(PLATE, true, poses, np.random.default_rng([seed, STREAM_PROBING]),
                            true_centres=centres)
    res = identify(data, PLATE, LIVE.geometry, prior=LIVE.parameter_covariance)
    sim = simulated_calibration(LIVE, PLATE, seed)
    assert sim.true == true and sim.misfit is not None and not sim.misfit.worse
    np.testing.assert_allclose(sim.result.machine, res.machine, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.result.covariance_canonical, res.covariance_canonical,
                               rtol=1e-4)


def test_build_distributions_stay_in_the_box_with_their_variances() -> None:
    eps = LIVE.tolerances.eps
    rng = np.random.default_rng(5)
    n = 40000
    want = {'uniform': 1 / 3, 'arcsine': 1 / 2, 'corners': 1.0,
            # normal sigma = eps/3 truncated at 3 sigma: 1 - 2*3*phi(3)/(2 Phi(3) - 1)
            'normal': (1 - 6 * math.exp(-4.5) / math.sqrt(2 * math.pi)
                       / (2 * 0.9986501019683699 - 1)) / 9}
    for name in BUILD_DISTRIBUTIONS:
        d = draw_deviations(LIVE.tolerances, n, rng, name)
        assert d.shape == (n, 15) and np.all(np.abs(d) <= eps), name
        var = (d / eps) ** 2
        # 4 standard errors of a mean of n squared unit deviations (each <= 1)
        assert abs(var.mean() - want[name]) < 4 * var.std() / math.sqrt(n * 15) + 1e-12, name
    assert np.all(np.abs(draw_deviations(LIVE.tolerances, 10, rng, 'corners')) == eps)
    with pytest.raises(ValueError, match='distribution must be one of'):
        draw_deviations(LIVE.tolerances, 10, rng, 'gaussian')


def test_coverage_depends_on_the_build_assumption() -> None:
    """The published covariance states 'anywhere within +-eps, equally likely': 95 % on
    average over such machines; more for a centred process, much less for machines at the
    limits (the issue's 99.8 / 84.3 / 43.3 %)."""
    model = KinematicsModel(LIVE.geometry, LIVE.parameter_covariance)
    got = {name: coverage_over_machines(model, LIVE.geometry, LIVE.tolerances, 2000,
                                        np.random.default_rng(31), distribution=name).pooled
           for name in BUILD_DISTRIBUTIONS}
    assert 0.93 <= got['uniform'] <= 0.98
    assert got['normal'] > 0.99
    assert 0.78 < got['arcsine'] < 0.90
    assert 0.36 < got['corners'] < 0.50, got


def test_cli_reports_the_build_assumption(capsys) -> None:
    from cmm_ros.cli import main as cmm
    assert cmm(['coverage', '--machines', '400', '--calibrations', '0', '--distribution',
                'corners', '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['distribution'] == 'corners' and data['before']['pooled'] < 0.55
    assert cmm(['coverage', '--machines', '400', '--calibrations', '0',
                '--distribution', 'normal']) == 0
    assert 'normal, sigma = eps/3, truncated' in capsys.readouterr().out
    assert cmm(['coverage', '--calibrations', '1', '--artifact-error-scale', '-2']) == 2


@pytest.mark.slow
def test_map_calibration_improves_every_axis_and_covers_over_20_seeds() -> None:
    cal = calibration_coverage(LIVE, PLATE, range(20))
    assert cal.method == 'map'
    assert cal.after.pooled >= 0.93, cal.after.pooled
    assert np.all(cal.after.rms_error < cal.before.rms_error), (cal.after.rms_error,
                                                                cal.before.rms_error)
    # the posterior is tighter than the prior on every axis, and honest about it
    assert np.all(cal.after.rms_sigma < cal.before.rms_sigma)
    # without the prior the weakly determined combinations end worse than before
    # (the 2.7/3.4/1.7 um): that is what the prior is for
    nodatum = calibration_coverage(LIVE, PLATE, range(20), prior=False)
    assert np.any(nodatum.after.rms_error > cal.before.rms_error)


def test_map_leg_offsets_stay_within_their_prior() -> None:
    """Datum fit: offsets off by several um though the truth is within +-1 um; MAP: not.
    Seeds 0..4 in make test, 0..1 in the fast tier (10 fits cost ~10 s)."""
    worst_map, worst_datum = 0.0, 0.0
    for seed in range(2 if FAST_TIER else 5):
        true, res = _calibrated(seed)
        _, res0 = _calibrated(seed, prior=False)
        truth = np.asarray(true.leg_offset)
        worst_map = max(worst_map, float(np.max(np.abs(res.machine[6:] - truth))))
        worst_datum = max(worst_datum, float(np.max(np.abs(res0.machine[6:] - truth))))
        assert res.method == 'map' and res.svd_datum['rank'] == res.svd_datum['n_unknowns']
        cov = res.covariance_canonical
        np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-30)
        assert np.linalg.eigvalsh(cov).min() > -1e-12 * np.abs(cov).max()
    assert worst_map < 2e-6 < worst_datum, (worst_map, worst_datum)


def test_calibrated_parameters_file_round_trip(tmp_path: Path) -> None:
    """cmm calibrate --out F.yaml: geometry + full covariance, loaded as it is."""
    out = tmp_path / 'F.yaml'
    r = subprocess.run([str(Path(sys.executable).parent / 'cmm'), 'calibrate', '--simulate',
                        '--seed', '3', '--out', str(out), '--json'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    cfg = load_config(out)
    true, res = _calibrated(3)
    assert cfg.covariance is not None
    np.testing.assert_allclose(cfg.parameter_covariance, res.covariance_canonical, rtol=1e-12,
                               atol=1e-30)
    np.testing.assert_allclose(cfg.geometry.frame_radius, res.geometry.frame_radius, atol=0)
    assert report['simulator']['true_geometry'] == true.to_dict()
    side = (tmp_path / 'F.covariance.yaml').read_text()
    assert 'true_geometry' in side and 'leg_offset' in side


# ------------------------------------------------------------------- the real node
rclpy = pytest.importorskip('rclpy')


def _legs(nominal, tolerances, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    a, b, o = machine_offsets(nominal, draw_deviations(tolerances, n, np.random.default_rng(seed)))
    ux = POINTS[None, :, 0:1] - a[:, None, :]
    uy = POINTS[None, :, 1:2] - b[:, None, :]
    legs = np.sqrt(ux * ux + uy * uy + POINTS[None, :, 2:3] ** 2) - o[:, None, :]
    truth = np.broadcast_to(POINTS, legs.shape)
    return legs.reshape(-1, 3), truth.reshape(-1, 3)


def _through_node(probe, legs: np.ndarray, namespace: str = ''):
    """Publish leg readings on joint_states, collect probe/pose: (points, covariances)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import JointState

    from cmm_ros.nodes.messages import covariance_from_pose, joint_state
    from cmm_ros.nodes.qos import data_qos
    node, spin = probe
    got: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def on_pose(msg) -> None:
        p = msg.pose.pose.position
        got[msg.header.stamp.nanosec] = (np.array([p.x, p.y, p.z]), covariance_from_pose(msg))
    sub = node.create_subscription(PoseWithCovarianceStamped, f'{namespace}probe/pose',
                                   on_pose, data_qos())
    pub = node.create_publisher(JointState, f'{namespace}joint_states', data_qos())
    wait_for(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0,
             30.0, spin, 'kinematics_node matched')
    # the node's writer may match our reader after our reader matched it (volatile: what it
    # sends before is lost), so the warm-up ends on an answer: a marker stamped 0 (before
    # every real stamp, and an equal stamp is not 'backwards') until its pose comes back
    def marker_answered() -> bool:
        pub.publish(joint_state(0, legs[0], [0.0, 0.0, 0.0]))
        return 0 in got
    wait_for(marker_answered, 30.0, spin, 'the marker answered')
    n = legs.shape[0]
    for s in range(0, n, 400):   # within the RELIABLE depth (1000), waiting per batch
        end = min(s + 400, n)
        for i in range(s, end):
            pub.publish(joint_state(i + 1, legs[i], [0.0, 0.0, 0.0]))
        wait_for(lambda end=end: len(got) - (0 in got) >= end, 30.0, spin, f'{end} poses')
    node.destroy_subscription(sub)
    node.destroy_publisher(pub)
    pts = np.array([got[i + 1][0] for i in range(n)])
    cov = np.array([got[i + 1][1] for i in range(n)])
    return pts, cov


NODE_NOISE = 1e-9  # kinematics_node's default noise_sigma, m


def _through_node_process(probe, params: Path, log_dir: Path, legs: np.ndarray):
    """:func:`_through_node` with ``kinematics_node --params-file params`` as a process."""
    proc = node_proc('kinematics_node', log_dir, params=params)
    try:
        return _through_node(probe, legs)
    finally:
        rc = proc.stop(signal.SIGTERM, timeout=10.0)
        assert rc in (0, -15), f'kinematics_node exited with {rc}'


@pytest.mark.ros
@pytest.mark.multiprocess
def test_node_with_config_file_covers_1000_machines(probe, tmp_path: Path) -> None:
    """kinematics_node --params-file config/cmm.yaml: 1000 machines x 15 envelope points."""
    cfg = load_config(CONFIG)
    legs, truth = _legs(cfg.geometry, cfg.tolerances, 1000, 2026)
    pts, cov = _through_node_process(probe, CONFIG, tmp_path, legs)
    # the node publishes the total of one sample: geometry plus its noise_sigma (1 nm)
    model = KinematicsModel(cfg.geometry,
                            total_parameter_covariance(cfg.parameter_covariance, NODE_NOISE), 1e-6)
    core_pts, core_cov, status = model.solve(legs)
    assert np.all(status == 0)
    np.testing.assert_allclose(pts, core_pts, atol=1e-12, rtol=0)
    np.testing.assert_allclose(cov, core_cov, rtol=1e-9, atol=1e-9 * np.abs(core_cov).max())
    inside = mahalanobis2(pts - truth, cov) <= K95_3D ** 2
    frac = float(inside.mean())
    assert 0.93 <= frac <= 0.98, frac
    # per point too (1000 independent machines each): every interval meets 93-98 %
    # (the rectangular convention over-covers slightly, ~96.3 %: light-tailed sums of uniforms)
    lo, hi = clopper_pearson(inside.reshape(1000, 15).sum(axis=0), 1000)
    assert np.all((lo <= 0.98) & (hi >= 0.93)), (lo, hi)


@pytest.mark.ros
@pytest.mark.multiprocess
def test_node_with_calibrated_file_publishes_the_posterior(probe, tmp_path: Path) -> None:
    """kinematics_node --params-file F.yaml (cmm calibrate --simulate --seed 0 --out F.yaml)."""
    out = tmp_path / 'F.yaml'
    r = subprocess.run([str(Path(sys.executable).parent / 'cmm'), 'calibrate', '--simulate',
                        '--seed', '0', '--out', str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    cfg = load_config(out)
    true = virtual_machine(LIVE.geometry, LIVE.tolerances, 0)
    legs = inverse(POINTS, true)
    pts, cov = _through_node_process(probe, out, tmp_path, legs)
    expect = output_covariance(pts, cfg.geometry,
                               total_parameter_covariance(cfg.parameter_covariance, NODE_NOISE))
    np.testing.assert_allclose(cov, expect, rtol=1e-9, atol=1e-9 * np.abs(expect).max())
    assert np.abs(expect[:, 0, 1]).max() > 0                    # full, correlated
    # tighter than before calibration, on every axis
    before = output_covariance(POINTS, LIVE.geometry, LIVE.parameter_covariance)
    assert np.all(np.diagonal(cov, axis1=1, axis2=2) < np.diagonal(before, axis1=1, axis2=2))


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('scale, seeds', [(1.0, 20), (4.0, 40)])
def test_node_after_calibration_covers_over_20_seeds(tmp_path: Path, scale: float,
                                                     seeds: int) -> None:
    """kinematics_node with each seed's calibrated parameters file (--params-file through
    the context's arguments, one context per seed): >= 93 % of the true errors in the
    published region, pooled over the seeds x 15 envelope points, in cmm_frame; also with
    an artifact 4 times worse than its certificate (the fit check widens the file's
    covariance; the 200-seed figure of test_misfit is the core's, equal to the node's)."""
    from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: F401

    from cmm_ros.cli.calibrate import write_calibration
    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.session.stack import Stack
    inside, n = 0, 0
    fits = []
    for seed in range(seeds):
        true, res = _calibrated(seed, artifact_error_scale=scale)
        fits.append((true, res))
        f = tmp_path / f'cal{seed}.yaml'
        write_calibration(res, LIVE, f, {})
        with Stack('single', args=['--ros-args', '--params-file', str(f)]) as stack:
            kin = stack.add(KinematicsNode(context=stack.context))
            probe_node = stack.create_node('cov_probe')
            assert kin.frame_id == 'cmm_frame'
            np.testing.assert_allclose(
                kin.model.param_cov,
                total_parameter_covariance(res.covariance_canonical, kin.noise_sigma),
                rtol=1e-12, atol=1e-30)
            pts, cov = _through_node((probe_node, lambda: stack.spin_once(0.02)),
                                     inverse(POINTS, true))
        d2 = mahalanobis2(pts - POINTS, cov)
        assert np.all(np.isfinite(d2))
        inside += int(np.sum(d2 <= K95_3D ** 2))
        n += d2.size
    # the same number from the core (no ROS) for the same machines
    core = coverage_of_models(
        [KinematicsModel(res.geometry, res.covariance_canonical) for _, res in fits],
        [true for true, _ in fits], POINTS)
    assert inside / n == pytest.approx(core.pooled, abs=1e-12)
    assert inside / n >= 0.93, inside / n
    assert math.isfinite(core.pooled)
