"""Task-specific uncertainty (cmm_ros.core.uncertainty.task, ``cmm task-uncertainty``).

Analytic (first order, correlated parameter covariance) against a Monte Carlo over
simulated machines at fixed seeds; tolerances from the sample size: the standard
error of a sample standard deviation from the sample's own 4th moment, and of a mean
from its standard deviation, times 5 (plus 0.1 % for the model's second-order terms,
which are ~1e-5 relative at these tolerances).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cmm_ros.cli import main as cmm
from cmm_ros.core.model.config import CmmConfig
from cmm_ros.core.model.errormodel import KinematicsModel, jacobian, output_covariance
from cmm_ros.core.model.noise import NoiseError
from cmm_ros.core.uncertainty.task import (
    TaskError,
    distance_task,
    plane_points,
    plane_task,
    random_covariance,
    reading_noise_covariance,
    simulate_task,
    sphere_points,
    sphere_task,
    task_uncertainty,
    total_parameter_covariance,
)

CFG = CmmConfig()
G = CFG.geometry
MACHINES = 20000


def correlated_covariance(seed: int = 7) -> np.ndarray:
    """A full, strongly correlated 15x15 covariance with the configuration's sigmas."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((15, 15))
    c = a @ a.T + 5 * np.eye(15)
    d = 1 / np.sqrt(np.diag(c))
    corr = d[:, None] * c * d[None, :]
    s = np.sqrt(np.diag(CFG.parameter_covariance))
    return s[:, None] * corr * s[None, :]


def assert_mc_agrees(tu, sim) -> None:
    u = tu.u
    se = sim.std_standard_error()
    assert np.all(np.abs(sim.std - u) <= 5 * se + 1e-3 * u), (sim.std, u, se)
    assert np.all(np.abs(sim.mean) <= 5 * sim.std / math.sqrt(sim.machines) + 1e-3 * u), \
        (sim.mean, sim.std)


def test_random_part_is_the_leg_jacobian_times_the_noise():
    pts = np.array([[0.0, 0.0, 0.35], [0.05, -0.05, 0.45]])
    rc = random_covariance(pts, G, 2e-9, samples=4)
    jac = jacobian(pts, G)
    expect = jac @ reading_noise_covariance(2e-9, 4) @ np.swapaxes(jac, 1, 2)
    np.testing.assert_allclose(rc, expect, rtol=1e-12, atol=1e-12 * np.abs(expect).max())
    assert rc[0, 2, 2] == pytest.approx(expect[0, 2, 2]) and rc[0, 2, 2] > 0


def test_total_is_systematic_plus_random_and_keeps_the_fast_path():
    lam = CFG.parameter_covariance
    total = total_parameter_covariance(lam, 1e-9)
    model = KinematicsModel(G, total)
    assert model.diagonal                       # the node's scalar path is kept
    pts = np.array([[0.01, 0.02, 0.4]])
    sys_ = output_covariance(pts, G, lam)
    np.testing.assert_allclose(model.covariance(pts)[0], sys_ + random_covariance(pts, G, 1e-9),
                               rtol=1e-12)


def test_nearby_distance_is_far_more_certain_than_either_point_and_mc_agrees():
    lam = correlated_covariance()
    task = distance_task((0.0, 0.0, 0.4), (0.002, 0.001, 0.4))
    tu = task_uncertainty(task, G, lam, noise_sigma=1e-9, samples=100)
    point_u = tu.point_sigma_systematic.max()
    assert tu.u[0] < 0.02 * point_u
    # the naive sum of the point ellipsoids (correlation ignored) is grossly wrong
    cov_pts = output_covariance(task.points, G, lam)
    n = (task.points[1] - task.points[0]) / task.value[0]
    naive = math.sqrt(n @ cov_pts[0] @ n + n @ cov_pts[1] @ n)
    assert naive > 30 * tu.u[0]
    sim = simulate_task(task, G, lam, machines=MACHINES, rng=np.random.default_rng(1),
                        noise_sigma=1e-9, samples=100)
    assert_mc_agrees(tu, sim)
    assert sim.std[0] < naive / 30


def test_far_distance_with_full_covariance_agrees_with_mc():
    lam = correlated_covariance(3)
    task = distance_task((-0.05, -0.05, 0.35), (0.05, 0.05, 0.45))
    tu = task_uncertainty(task, G, lam, noise_sigma=1e-9, samples=10)
    sim = simulate_task(task, G, lam, machines=MACHINES, rng=np.random.default_rng(2),
                        noise_sigma=1e-9, samples=10)
    assert_mc_agrees(tu, sim)
    # without the correlations the analytic value is different (the check can fail)
    tu_diag = task_uncertainty(task, G, np.diag(np.diag(lam)), noise_sigma=1e-9, samples=10)
    assert abs(tu_diag.u[0] - sim.std[0]) > 10 * sim.std_standard_error()[0]


@pytest.mark.parametrize('distribution', ['normal', 'uniform'])
def test_sphere_centre_and_radius_agree_with_mc(distribution):
    lam = correlated_covariance() if distribution == 'normal' else CFG.parameter_covariance
    c = (0.02, -0.01, 0.4)
    task = sphere_task(sphere_points(c, 0.01, 17), c, 0.01)
    tu = task_uncertainty(task, G, lam, noise_sigma=1e-9, samples=100)
    sim = simulate_task(task, G, lam, machines=MACHINES, rng=np.random.default_rng(3),
                        noise_sigma=1e-9, samples=100, distribution=distribution)
    assert_mc_agrees(tu, sim)
    # the radius, a size, is far better known than the centre, a position
    assert tu.u[3] < 0.1 * tu.u[:3].min()


def test_plane_offset_slopes_and_flatness_agree_with_mc():
    lam = correlated_covariance(11)
    normal = (0.1, 0.0, 1.0)
    task = plane_task(plane_points((0.0, 0.01, 0.38), normal, 0.06, 4), normal)
    tu = task_uncertainty(task, G, lam, noise_sigma=1e-9, samples=100)
    sim = simulate_task(task, G, lam, machines=MACHINES, rng=np.random.default_rng(4),
                        noise_sigma=1e-9, samples=100)
    assert_mc_agrees(tu, sim)
    # E[FLTq^2] = tr(Q C Q^T) / N exactly in the linear model
    q2 = sim.flatness_rms ** 2
    se = q2.std(ddof=1) / math.sqrt(q2.size)
    assert abs(q2.mean() - tu.flatness_rms ** 2) <= 5 * se + 1e-3 * tu.flatness_rms ** 2
    assert tu.flatness_rms > 0 and np.all(sim.flatness_pv >= sim.flatness_rms)


def test_random_part_alone_averages_down_and_systematic_part_does_not():
    task = distance_task((0.0, 0.0, 0.4), (0.03, 0.0, 0.4))
    lam = CFG.parameter_covariance
    for samples in (1, 100):
        tu = task_uncertainty(task, G, lam, noise_sigma=5e-9, samples=samples)
        sim = simulate_task(task, G, lam, machines=MACHINES, rng=np.random.default_rng(5),
                            noise_sigma=5e-9, samples=samples)
        assert_mc_agrees(tu, sim)
        # the geometry alone (no noise) gives the systematic part, whatever the dwell
        se = sim.std_standard_error(systematic=True)
        assert abs(sim.std_systematic[0] - tu.u_systematic[0]) <= 5 * se[0] + 1e-3 * tu.u[0]
    one = task_uncertainty(task, G, lam, noise_sigma=5e-9, samples=1)
    many = task_uncertainty(task, G, lam, noise_sigma=5e-9, samples=100)
    assert many.u_random[0] == pytest.approx(one.u_random[0] / 10, rel=1e-12)
    assert many.u_systematic[0] == pytest.approx(one.u_systematic[0], rel=1e-12)
    assert one.u_repeated(100)[0] == pytest.approx(many.u[0], rel=1e-12)
    # pure noise (no geometric uncertainty): MC against u_rand alone
    zero = np.zeros((15, 15))
    tu0 = task_uncertainty(task, G, zero, noise_sigma=5e-9, samples=1)
    sim0 = simulate_task(task, G, zero, machines=MACHINES, rng=np.random.default_rng(6),
                         noise_sigma=5e-9, samples=1)
    assert tu0.u_systematic[0] == 0.0 and tu0.u_random[0] > 0
    assert_mc_agrees(tu0, sim0)


def test_bad_input_is_refused_with_a_message():
    lam = CFG.parameter_covariance
    with pytest.raises(TaskError, match='coincide'):
        distance_task((0, 0, 0.4), (0, 0, 0.4))
    with pytest.raises(TaskError, match='off the sphere'):
        sphere_task([[0, 0, 0.39], [0.01, 0, 0.4], [0, 0.01, 0.4], [0, 0, 0.41 + 1e-6]],
                    (0, 0, 0.4), 0.01)
    with pytest.raises(TaskError, match='collinear'):
        plane_task([[0, 0, 0.4], [0.01, 0, 0.4], [0.02, 0, 0.4]], (0, 0, 1))
    with pytest.raises(NoiseError, match='noise_sigma'):
        random_covariance([0, 0, 0.4], G, -1.0)
    task = distance_task((0, 0, 0.4), (0.01, 0, 0.4))
    with pytest.raises(TaskError, match='diagonal'):
        simulate_task(task, G, correlated_covariance(), machines=10,
                      rng=np.random.default_rng(0), distribution='uniform')
    with pytest.raises(TaskError, match='Generator'):
        simulate_task(task, G, lam, machines=10, rng=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match='symmetric'):
        task_uncertainty(task, G, np.triu(np.ones((15, 15))))


def test_cli_json_and_full_covariance_file(tmp_path, capsys):
    lam = correlated_covariance()
    f = tmp_path / 'cov.npy'
    np.save(f, lam)
    assert cmm(['task-uncertainty', 'distance', '--covariance', str(f), '--machines', '4000',
                '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    d = data['tasks']['distance']
    expect = task_uncertainty(distance_task((0, 0, 0.4), (0.01, 0, 0.4)), G, lam,
                              noise_sigma=1e-9, samples=100)
    assert d['u'][0] == pytest.approx(expect.u[0], rel=1e-12)
    assert d['monte_carlo']['machines'] == 4000 and data['distribution'] == 'normal'
    assert cmm(['task-uncertainty', '--machines', '0']) == 0
    out = capsys.readouterr().out
    assert 'least-squares sphere' in out and 'FLTq' in out and 'MC std' not in out
    bad = tmp_path / 'bad.csv'
    bad.write_text('1 2\n3 4\n')
    assert cmm(['task-uncertainty', '--covariance', str(bad)]) == 2
    assert 'covariance' in capsys.readouterr().err
    assert cmm(['task-uncertainty', '--covariance', str(tmp_path / 'missing.npy')]) == 2
    assert cmm(['task-uncertainty', 'plane', '--plane-grid', '1']) == 2
    assert cmm(['task-uncertainty', 'distance', '--p2', '0', '0', '0.6']) == 2
    assert 'outside the leg stroke' in capsys.readouterr().err


def test_default_is_the_live_machine_file(tmp_path, capsys, monkeypatch):
    """Without --config the command describes the live machine: config/cmm.yaml, whose
    output it prints exactly (from any working directory)."""
    from conftest import CONFIG
    args = ['task-uncertainty', '--machines', '2000']
    monkeypatch.chdir(tmp_path)
    assert cmm(args) == 0
    default = capsys.readouterr().out
    assert cmm(args + ['--config', str(CONFIG)]) == 0
    assert capsys.readouterr().out == default
    assert 'config/cmm.yaml (the live machine)' in default
    assert 'rectangular' in default and 'uniform within +-eps' in default
    assert cmm(args + ['--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['convention'] == 'rectangular' and data['distribution'] == 'simulator'


def test_built_in_monte_carlo_builds_machines_as_the_simulator(capsys):
    """The Monte Carlo draws machines uniform within +-eps whatever the published
    covariance: with the source's eps = 3 sigma (--k 3) it shows the published u is
    sqrt(3) too small, where drawing from that covariance could not."""
    assert cmm(['task-uncertainty', 'distance', '--k', '3', '--machines', '20000',
                '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    d = data['tasks']['distance']
    assert data['distribution'] == 'simulator'
    ratio = d['monte_carlo']['std'][0] / d['u'][0]
    assert ratio == pytest.approx(math.sqrt(3.0), rel=0.03), ratio
    assert cmm(['task-uncertainty', 'distance', '--k', '3', '--machines', '20000',
                '--distribution', 'normal', '--json']) == 0
    d = json.loads(capsys.readouterr().out)['tasks']['distance']
    assert d['monte_carlo']['std'][0] / d['u'][0] == pytest.approx(1.0, rel=0.03)


def test_simulator_distribution_needs_the_tolerances():
    task = distance_task((0, 0, 0.4), (0.01, 0, 0.4))
    with pytest.raises(TaskError, match='build tolerances'):
        simulate_task(task, G, CFG.parameter_covariance, machines=10,
                      rng=np.random.default_rng(0), distribution='simulator')
    sim = simulate_task(task, G, CFG.parameter_covariance, machines=4000,
                        rng=np.random.default_rng(0), distribution='simulator',
                        tolerances=CFG.tolerances)
    assert sim.distribution == 'simulator'
