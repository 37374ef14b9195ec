"""Kinematic identification: gauge, datum, recovery, covariance, held-out proof."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmm_ros.core.calibration.acceptance import measure_artifact
from cmm_ros.core.calibration.artifact import (
    Artifact,
    Pose,
    ball_plate,
    rotation_matrix,
    standard_plate_poses,
)
from cmm_ros.core.calibration.e0 import predicted_length_sigma, run_length_test
from cmm_ros.core.calibration.fit import identify
from cmm_ros.core.calibration.machine import (
    CalibrationError,
    datum_basis,
    gauge_basis,
    geometry_from_machine,
    machine_vector,
    predict_readings,
)
from cmm_ros.core.calibration.probing_data import (
    ProbingData,
    dwell_means,
    simulate_probing,
    virtual_machine,
    virtual_setup,
)
from cmm_ros.core.model.config import Tolerances
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import inverse

NOMINAL = Geometry()
TOL = Tolerances()
PLATE = ball_plate(5, 5, 0.02, uncertainty=50e-9)


def _data(seed, artifact=PLATE, noise=1e-9, samples=100, quantum=1e-12):
    true = virtual_machine(NOMINAL, TOL, seed)
    poses, centres = virtual_setup(artifact, standard_plate_poses(), seed)
    data = simulate_probing(artifact, true, poses, np.random.default_rng([seed, 9]),
                            true_centres=centres, samples=samples, noise_sigma=noise,
                            quantum=quantum)
    return true, poses, centres, data


def test_gauge_motion_leaves_readings_unchanged():
    m = machine_vector(virtual_machine(NOMINAL, TOL, 3))
    pts = np.random.default_rng(0).uniform([-0.05, -0.05, 0.35], [0.05, 0.05, 0.45], (20, 3))
    phi, shift = 0.01, np.array([1e-3, -2e-3, 0.0])
    rz = rotation_matrix([0.0, 0.0, phi])
    anchors = np.stack([m[0:3], m[3:6], np.zeros(3)], axis=1) @ rz.T + shift
    m2 = np.concatenate([anchors[:, 0], anchors[:, 1], m[6:]])
    assert np.allclose(predict_readings(m2, pts @ rz.T + shift), predict_readings(m, pts),
                       atol=1e-15, rtol=0)
    # the datum basis is orthonormal and orthogonal to the gauge directions
    n = datum_basis(m)
    assert np.allclose(n.T @ n, np.eye(6), atol=1e-14)
    assert np.allclose(gauge_basis(m).T @ n, 0.0, atol=1e-14)


def test_geometry_mapping_round_trip():
    true = virtual_machine(NOMINAL, TOL, 5)
    m = machine_vector(true)
    geo = geometry_from_machine(NOMINAL, m)
    assert np.allclose(machine_vector(geo), m, atol=1e-15, rtol=0)
    assert geo.platform_radius == NOMINAL.platform_radius  # convention: Rp, thp nominal
    pts = np.array([[0.01, -0.02, 0.38], [0.04, 0.03, 0.44]])
    assert np.allclose(inverse(pts, geo), inverse(pts, true), atol=1e-15, rtol=0)
    with pytest.raises(CalibrationError, match='9 finite'):
        geometry_from_machine(NOMINAL, [0.0] * 8)


def test_rank_and_exact_recovery_without_errors():
    """Perfect artifact, no noise: the gauge-invariant quantities are recovered exactly."""
    plate = ball_plate(5, 5, 0.02, uncertainty=0.0)
    true, _, _, data = _data(4, plate, noise=0.0, samples=2, quantum=1e-15)
    res = identify(data, plate, NOMINAL)
    assert res.svd_full['n_unknowns'] == 9 + 6 * 5
    assert res.svd_full['rank'] == res.svd_full['n_unknowns'] - 3     # x, y, rot z gauge
    assert res.svd_datum['rank'] == res.svd_datum['n_unknowns']
    mt, me = machine_vector(true), res.machine
    assert np.allclose(me[6:], mt[6:], atol=1e-10, rtol=0)          # offsets
    for i, j in ((0, 1), (1, 2), (0, 2)):                            # joint-offset triangle
        dt = math.hypot(mt[i] - mt[j], mt[3 + i] - mt[3 + j])
        de = math.hypot(me[i] - me[j], me[3 + i] - me[3 + j])
        assert abs(dt - de) < 1e-10
    assert res.residual_rms < 1e-12
    # the datum holds: centroid and mean orientation of (a, b) stay nominal
    assert np.allclose(gauge_basis(res.machine_nominal).T @ (me - res.machine_nominal), 0,
                       atol=1e-12)


@pytest.mark.parametrize('trials', [8, pytest.param(24, marks=pytest.mark.slow)])
def test_covariance_matches_monte_carlo_scatter(trials):
    """Predicted covariance vs the scatter over artifact and noise realisations: 24 in
    make test; 8 in the fast tier, against the 99.9 % band of the statistic's chi2."""
    from scipy.stats import chi2
    true = virtual_machine(NOMINAL, TOL, 6)
    plate = ball_plate(4, 4, 0.025, uncertainty=50e-9)
    poses = standard_plate_poses()
    ests = []
    res = None
    for t in range(trials):
        rng = np.random.default_rng([6, t])
        data = simulate_probing(plate, true, poses, rng, true_centres=plate.realise(rng),
                                samples=20)
        res = identify(data, plate, NOMINAL)
        ests.append(res.machine)
    assert res is not None
    d = np.asarray(ests) - np.mean(ests, axis=0)
    n = datum_basis(res.machine_nominal)
    q = d @ n                                                  # the 6 identified coordinates
    cq = n.T @ res.covariance @ n
    stat = float(np.mean(np.einsum('ti,ij,tj->t', q, np.linalg.inv(cq), q)))
    # E[stat] = 6 (n-1)/n; chi2 with 6 (n-1) dof / n: 99.9 % bounds about +-45 % (n = 24)
    expect = 6 * (trials - 1) / trials
    dof = 6 * (trials - 1)
    lo, hi = (0.55, 1.5) if trials == 24 else chi2.ppf([0.0005, 0.9995], dof) / dof
    assert lo * expect < stat < hi * expect, (stat / expect, lo, hi)
    # residual scatter: observed vs predicted
    assert 0.75 < res.residual_rms / res.predicted_residual_rms < 1.25


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_held_out_errors_fall_to_predicted_level(seed):
    true, _, _, data = _data(seed)
    res = identify(data, PLATE, NOMINAL)
    cube = Artifact('cube', np.stack(np.meshgrid(*[[-0.035, 0.0, 0.035]] * 3, indexing='ij'),
                                     -1).reshape(-1, 3), 0.0, 'space_frame')
    pose = Pose((0.05, 0.0, 0.35), (0.003, -0.002, 0.4))
    before = measure_artifact(cube, pose, NOMINAL, true, np.random.default_rng(1))
    after = measure_artifact(cube, pose, res.geometry, true, np.random.default_rng(1))
    assert after.rms_error < 0.25 * before.rms_error
    lt_nom = run_length_test(NOMINAL, true, np.random.default_rng(2))
    lt_cal = run_length_test(res.geometry, true, np.random.default_rng(2))
    assert lt_cal.max_abs_error < 0.25 * lt_nom.max_abs_error
    # every E0 within 4.5 predicted standard deviations (plus a 1 nm noise allowance)
    sig = predicted_length_sigma(res.geometry, res.covariance_canonical)
    assert np.all(np.abs(lt_cal.errors) < 4.5 * sig[..., None] + 1e-9)


def test_perfect_artifact_reaches_noise_floor():
    plate = ball_plate(5, 5, 0.02, uncertainty=0.0)
    true, _, _, data = _data(7, plate)
    res = identify(data, plate, NOMINAL)
    rng = np.random.default_rng
    floor = run_length_test(true, true, rng(3))
    cal = run_length_test(res.geometry, true, rng(3))
    nom = run_length_test(NOMINAL, true, rng(3))
    assert cal.max_abs_error < 0.01 * nom.max_abs_error
    sig = predicted_length_sigma(res.geometry, res.covariance_canonical)
    noise = float(np.std(floor.errors))
    assert cal.max_abs_error < 4.5 * math.sqrt(sig.max() ** 2 + noise ** 2)
    assert cal.max_abs_error < 10 * floor.max_abs_error


def test_bad_probing_data():
    with pytest.raises(CalibrationError, match='not finite'):
        ProbingData(np.array([[0.4, 0.4, float('nan')]]), 1e-9, [0], [0])
    with pytest.raises(CalibrationError, match='sigma'):
        ProbingData(np.array([[0.4, 0.4, 0.4]]), 0.0, [0], [0])
    true, _, _, data = _data(0)
    few = ProbingData(data.readings[:27], data.sigma[:27], data.pose_index[:27],
                      data.sphere_index[:27])
    with pytest.raises(CalibrationError, match='placement 1 has 2'):
        identify(few, PLATE, NOMINAL)
    small = ball_plate(2, 2, 0.02)
    with pytest.raises(CalibrationError, match='out of range'):
        identify(data, small, NOMINAL)


def test_dwell_means_picks_the_settled_tail():
    rng = np.random.default_rng(0)
    t = np.arange(0, 2.0, 1e-3)
    legs = np.empty((t.size, 3))
    targets = [np.array([0.40, 0.41, 0.42]), np.array([0.43, 0.40, 0.41])]
    for k, t0 in enumerate((0.0, 1.0)):
        sel = (t >= t0) & (t < t0 + 1.0)
        start = targets[k - 1] if k else targets[0] - 1e-3
        ramp = np.clip((t[sel] - t0) / 0.3, 0, 1)[:, None]        # moves for 0.3 s
        legs[sel] = start + ramp * (targets[k] - start)
    legs += rng.normal(scale=1e-9, size=legs.shape)
    means, sigma, ok = dwell_means(t, legs, [0.0, 1.0])
    assert ok.all()
    assert np.allclose(means, targets, atol=5 * 1e-9 / math.sqrt(600))
    assert np.all(sigma < 1e-10)
    _, _, ok = dwell_means(t, legs, [0.0, 1.995])
    assert not ok[1]                                            # 5 samples only
    with pytest.raises(CalibrationError, match='sorted'):
        dwell_means(t[::-1], legs, [0.0])


def _dense_covariance(lin, sigma, u_artifact):
    """The sandwich covariance and predicted residual rms with dense 3N x 3N matrices
    (the formula before issue 26), from a linearisation's Jacobian blocks."""
    jd, jpri, w = lin.jd, lin.jpri, lin.w
    n = jd.shape[0] // 3
    jc = np.zeros((n, 3, 3 * lin.n_spheres))
    for j in range(3):                      # expand the (N, 3, 3) blocks to (3N, 3 n_spheres)
        jc[np.arange(n), :, 3 * lin.sphere + j] = lin.jc[:, :, j]
    jcw = jc.reshape(3 * n, -1) * w[:, None]
    a_inv = np.linalg.inv(jd.T @ jd + jpri.T @ jpri)
    noise_w = (sigma * w) ** 2
    g = jd.T @ jcw
    meat = (jd * noise_w[:, None]).T @ jd + jpri.T @ jpri + u_artifact ** 2 * (g @ g.T)
    cov_p = a_inv @ meat @ a_inv
    cov_m = lin.nb @ cov_p[:lin.nq, :lin.nq] @ lin.nb.T
    ih = np.eye(3 * n) - jd @ a_inv @ jd.T
    sig_w = np.diag(noise_w) + u_artifact ** 2 * (jcw @ jcw.T)
    res_cov_w = ih @ sig_w @ ih.T
    return cov_m, float(np.sqrt(np.mean(np.diag(res_cov_w) / w ** 2)))


@pytest.mark.parametrize('with_prior', [False, True])
def test_block_covariance_equals_the_dense_formula(monkeypatch, with_prior):
    """The per-probing covariance and residual prediction equal the dense 3N x 3N ones.

    Irregular data: some spheres probed in only some placements, one never, so the
    per-sphere sums see 0..5 probings each.
    """
    from cmm_ros.core.calibration import fit
    from cmm_ros.core.model.config_file import load_config
    plate = ball_plate(4, 3, 0.025, uncertainty=80e-9)
    _, _, _, full = _data(11, plate)
    keep = (np.arange(full.readings.shape[0]) % 7 != 3) & (full.sphere_index != 5)
    data = ProbingData(full.readings[keep], full.sigma[keep], full.pose_index[keep],
                       full.sphere_index[keep])
    seen = []
    block = fit._Linearisation.covariance

    def spy(self, sigma, u_artifact, n_residuals):
        out = block(self, sigma, u_artifact, n_residuals)
        seen.append((self, sigma, u_artifact, out))
        return out

    monkeypatch.setattr(fit._Linearisation, 'covariance', spy)
    prior = load_config(None).parameter_covariance if with_prior else None
    res = identify(data, plate, NOMINAL, prior=prior)
    (lin, sigma, u_art, (cov_block, pred_block)), = seen
    assert lin.jc.shape == (data.readings.shape[0], 3, 3)
    cov_dense, pred_dense = _dense_covariance(lin, sigma, u_art)
    # rounding: cond(A) ~ 1e7 lets a reordered sum move entries by ~1e-10 of the largest
    scale = np.abs(cov_dense).max()
    assert np.allclose(cov_block, cov_dense, rtol=1e-8, atol=1e-8 * scale)
    assert pred_block == pytest.approx(pred_dense, rel=1e-12)
    assert res.predicted_residual_rms == pred_block
    # and the centre blocks are d(readings)/d(centres): central differences
    init = fit.initial_poses(data, plate, NOMINAL)
    r0 = init[:, :9].reshape(-1, 3, 3)
    prob = fit._Problem(data, plate, r0)
    poses = np.concatenate([np.full((prob.K, 3), 1e-3), init[:, 9:]], axis=1)
    m = machine_vector(NOMINAL)
    jc = prob.jacobian(m, poses)[2]
    h = 1e-7
    for s, j in ((0, 0), (7, 1), (11, 2)):
        moved = []
        for sign in (1.0, -1.0):
            c = plate.centres.copy()
            c[s, j] += sign * h
            art = Artifact(plate.name, c, plate.uncertainty, plate.kind)
            moved.append(fit._Problem(data, art, r0).residuals(m, poses))
        fd = (moved[0] - moved[1]) / (2 * h)                           # (N, 3)
        expect = np.where((data.sphere_index == s)[:, None], jc[:, :, j], 0.0)
        assert np.allclose(fd, expect, atol=1e-7, rtol=0)


def test_residual_moments_equal_the_dense_residual_covariance():
    """diag, trace and Frobenius norm of (I - H) Sigma (I - H)^T without 3N x 3N matrices."""
    from cmm_ros.core.calibration.posterior import residual_moments
    rng = np.random.default_rng(3)
    n, p, n_sph = 40, 7, 9
    jd = rng.standard_normal((3 * n, p))
    prior = np.diag(rng.uniform(0.0, 2.0, p))
    a_inv = np.linalg.inv(jd.T @ jd + prior)
    noise_w = rng.uniform(0.2, 1.0, 3 * n)
    cw = rng.standard_normal((n, 3, 3))
    sphere = rng.integers(0, n_sph - 1, n)                    # the last sphere never probed
    u = 0.7
    c = np.zeros((n, 3, 3 * n_sph))
    for j in range(3):
        c[np.arange(n), :, 3 * sphere + j] = cw[:, :, j]
    c = c.reshape(3 * n, -1)
    m = np.eye(3 * n) - jd @ a_inv @ jd.T
    s = m @ (np.diag(noise_w) + u ** 2 * c @ c.T) @ m.T
    diag, trace, frob2 = residual_moments(jd, a_inv, noise_w, cw, sphere, n_sph, u)
    np.testing.assert_allclose(diag, np.diag(s), rtol=1e-11)
    assert trace == pytest.approx(np.trace(s), rel=1e-12)
    assert frob2 == pytest.approx(np.sum(s * s), rel=1e-11)
    with pytest.raises(ValueError, match='inconsistent'):
        residual_moments(jd, a_inv, noise_w[:-3], cw, sphere, n_sph, u)
