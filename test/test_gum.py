"""GUM evaluation: adaptive Monte Carlo, coverage, validation, input models, Table 1."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from cmm_ros.cli import main
from cmm_ros.core.model.config import CmmConfig, Tolerances
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.model.errormodel import output_covariance
from cmm_ros.core.model.kinematics import inverse
from cmm_ros.core.uncertainty import gum, gum_inputs
from cmm_ros.core.uncertainty.montecarlo import propagate

DESIGN = load_config()
P0 = np.array([0.0, 0.0, 0.35])
DEG = math.pi / 180.0


def _nominal(point, cfg=DESIGN):
    return cfg.geometry.parameter_vector(inverse(np.asarray(point, float), cfg.geometry))


# ------------------------------------------------------------------ building blocks
def test_batch_size_follows_jcgm101_794b():
    assert gum.batch_size(0.95) == 10_000          # 100 / 0.05 = 2000 < 10^4
    assert gum.batch_size(0.999) == 100_000        # 100 / 0.001
    assert gum.batch_size(0.9999) == 1_000_000
    with pytest.raises(gum.GumError, match='coverage probability'):
        gum.batch_size(1.0)


def test_numerical_tolerance_is_half_unit_of_last_digit():
    u = np.array([0.9151e-6, 1.0e-6, 0.0999, 3.2])
    # u = c 10^l with c of ndig digits: 92e-8, 10e-7, 10e-2 (0.0999 rounds up), 32e-1
    np.testing.assert_allclose(gum.numerical_tolerance(u, 2), [5e-9, 5e-8, 5e-3, 5e-2])
    np.testing.assert_allclose(gum.numerical_tolerance(u, 1), [5e-8, 5e-7, 5e-2, 5e-1])
    with pytest.raises(gum.GumError, match='ndig'):
        gum.numerical_tolerance(u, 0)
    with pytest.raises(gum.GumError, match='> 0'):
        gum.numerical_tolerance([0.0], 2)


def test_coverage_intervals_index_rule_and_shortest():
    m = 10_000
    vals = np.random.default_rng(1).permutation(m).astype(float)[:, None] * np.ones(3)
    sym, sho = gum.coverage_intervals(vals, 0.95)
    # q = pM = 9500, r = (M - q) / 2 = 250: [y_(250), y_(9750)] (1-based)
    np.testing.assert_array_equal(sym, [[249.0] * 3, [9749.0] * 3])
    np.testing.assert_array_equal(sho[1] - sho[0], [9500.0] * 3)
    # exponential: shortest 95 % interval is [0, -ln 0.05], symmetric [-ln .975, ln 40]
    n = 200_000
    e = np.random.default_rng(2).exponential(size=(n, 3))
    sym, sho = gum.coverage_intervals(e, 0.95)
    tol = 5.0 * math.sqrt(0.05 * 0.95 / n) / 0.05   # 5 sigma of the order statistic
    np.testing.assert_allclose(sho[0], 0.0, atol=1e-3)
    np.testing.assert_allclose(sho[1], -math.log(0.05), atol=tol)
    np.testing.assert_allclose(sym[0], -math.log(0.975), atol=5.0 * math.sqrt(
        0.025 * 0.975 / n) / 0.975)
    np.testing.assert_allclose(sym[1], math.log(40.0), atol=5.0 * math.sqrt(
        0.025 * 0.975 / n) / 0.025)


def test_ellipsoid_coverage_factor():
    assert gum.ellipsoid_k(0.95) == pytest.approx(2.796, abs=1e-3)  # issue: 2.796
    assert gum.ellipsoid_k(0.95) == pytest.approx(math.sqrt(stats.chi2.ppf(0.95, 3)))
    # Gaussian samples: fraction inside the true-covariance ellipsoid is p
    rng = np.random.default_rng(3)
    cov = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 1.0]])
    n = 100_000
    s = rng.multivariate_normal(np.zeros(3), cov, size=n)
    ell = gum.coverage_ellipsoid(np.zeros(3), cov, 0.95, samples=s)
    assert abs(ell.mc_fraction - 0.95) < 4.0 * math.sqrt(0.95 * 0.05 / n)
    assert ell.mc_k == pytest.approx(ell.k, rel=0.01)
    np.testing.assert_allclose(np.sort(ell.semi_axes), ell.k * np.sqrt(np.linalg.eigvalsh(cov)))


# ------------------------------------------------------------------ the must-show case
@pytest.mark.parametrize('ndig', [1, pytest.param(2, marks=pytest.mark.slow)])
def test_design_point_adaptive_run_validates(ndig):
    """ndig = 2 is the must-show case (4.4 M trials, 5 s; make test); ndig = 1 (90 k trials,
    the same checks at the tolerance of one digit) is its fast-tier version."""
    ev = gum.evaluate(P0, DESIGN, ndig=ndig, seed=0)
    mc, val = ev.mc, ev.validation
    assert mc.converged, mc.message
    assert mc.trials == mc.batches * mc.batch_size and mc.batch_size == 10_000
    assert mc.batches >= 2 and str(mc.trials) in mc.message
    for v in mc.stability.values():          # the stopping rule really holds
        assert (v <= mc.target).all()
    assert val.all_passed, (val.d_low, val.d_high, val.delta)
    np.testing.assert_allclose(val.delta, gum.numerical_tolerance(ev.guf.u, ndig))
    # MC u agrees with first order within the sampling error of a standard deviation
    assert np.all(np.abs(mc.u / ev.guf.u - 1.0) < 5.0 / math.sqrt(2.0 * mc.trials))
    assert abs(ev.ellipsoid.mc_fraction - 0.95) < 4.0 * math.sqrt(0.0475 / mc.trials)
    # reproducible
    again = gum.adaptive_monte_carlo(P0, DESIGN, ndig=1, seed=5)
    twice = gum.adaptive_monte_carlo(P0, DESIGN, ndig=1, seed=5)
    assert again.trials == twice.trials
    np.testing.assert_array_equal(again.symmetric, twice.symmetric)


def test_hard_cap_reports_non_convergence():
    res = gum.adaptive_monte_carlo(P0, DESIGN, ndig=4, seed=0, max_trials=30_000)
    assert not res.converged
    assert res.trials == 30_000 and res.batches == 3
    assert 'NOT converged' in res.message and '30000' in res.message
    with pytest.raises(gum.GumError, match='max_trials'):
        gum.adaptive_monte_carlo(P0, DESIGN, max_trials=15_000)
    with pytest.raises(gum.GumError, match='z > 0'):
        gum.evaluate([0.0, 0.0, -0.1], DESIGN)
    with pytest.raises(gum.GumError, match='tolerance_scale'):
        gum.adaptive_monte_carlo(P0, DESIGN, tolerance_scale=0.0)


def _second_order_bias_z(point, cfg, cov):
    """0.5 sum_i d2z/dp_i^2 sigma_i^2 by central differences (independent inputs)."""
    nom = _nominal(point, cfg)
    sig = np.sqrt(np.diag(cov))
    h = np.where(sig > 0, sig, 1.0) * 1e-1
    plus = nom + np.diag(h)
    minus = nom - np.diag(h)
    fp, _ = propagate(plus)
    fm, _ = propagate(minus)
    f0, _ = propagate(nom[None, :])
    d2 = (fp[:, 2] - 2.0 * f0[0, 2] + fm[:, 2]) / h ** 2
    return 0.5 * float(np.sum(d2 * sig ** 2))


def test_nonlinear_case_fails_validation_for_a_real_reason():
    # eps = 5 deg on all six joint angles at the envelope corner (50, 50, 350) mm
    tol = Tolerances(leg=(0.0,) * 3, platform_radius=(0.0,) * 3, frame_radius=(0.0,) * 3,
                     platform_angle=(5.0 * DEG,) * 3, frame_angle=(5.0 * DEG,) * 3)
    cfg = CmmConfig(DESIGN.geometry, tol)
    pt = np.array([0.05, 0.05, 0.35])
    ev = gum.evaluate(pt, cfg, ndig=2, seed=0, tolerance_scale=1.0, max_trials=3_000_000)
    val = ev.validation
    assert not val.passed[2]                      # z fails ...
    assert max(val.d_low[2], val.d_high[2]) > 5.0 * val.delta[2]   # ... by far, not by noise
    # the cause: the second-order bias the linear model ignores, E[z] - z0 < 0
    shift = ev.mc.mean[2] - pt[2]
    bias = _second_order_bias_z(pt, cfg, ev.inputs.covariance)
    assert bias < 0 and shift < 0
    assert abs(shift) > 5.0 * val.delta[2]
    assert shift == pytest.approx(bias, rel=0.15)
    # both MC endpoints sit below the GUF ones: the distribution is shifted, not widened
    assert ev.mc.symmetric[0, 2] < ev.guf.interval[0, 2]
    assert ev.mc.symmetric[1, 2] < ev.guf.interval[1, 2]


# ------------------------------------------------------------------ input models
def test_rectangular_inputs_match_eps_over_sqrt3():
    nom = _nominal(P0)
    model = gum_inputs.input_model(DESIGN, nom, distribution='rectangular')
    np.testing.assert_allclose(model.sigma, DESIGN.tolerances.eps / math.sqrt(3.0))
    x = model.sample(100_000, np.random.default_rng(0))
    assert (np.abs(x - nom) <= DESIGN.tolerances.eps + 1e-18).all()
    out, _ = propagate(x)
    an = np.sqrt(np.diag(output_covariance(P0, DESIGN.geometry, model.covariance)))
    assert np.all(np.abs(out.std(axis=0, ddof=1) / an - 1.0) < 5.0 / math.sqrt(2e5))


def _corr():
    r = np.eye(15)
    for i, j, v in ((3, 6, 0.8), (9, 13, -0.5), (0, 1, 0.6), (4, 7, 0.7)):
        r[i, j] = r[j, i] = v
    return r


@pytest.mark.parametrize('dist', ['normal', 'rectangular'])
def test_correlated_inputs_in_both_paths(dist):
    r = _corr()
    nom = _nominal(P0)
    model = gum_inputs.input_model(DESIGN, nom, distribution=dist, correlation=r)
    n = 200_000
    x = model.sample(n, np.random.default_rng(4))
    emp = np.corrcoef(x, rowvar=False)
    for i, j, v in ((3, 6, 0.8), (9, 13, -0.5), (0, 1, 0.6), (4, 7, 0.7), (2, 5, 0.0)):
        assert emp[i, j] == pytest.approx(v, abs=5.0 * (1 - v * v) / math.sqrt(n) + 1e-3)
    if dist == 'rectangular':
        assert (np.abs(x - nom) <= DESIGN.tolerances.eps + 1e-18).all()
    out, _ = propagate(x)
    an = output_covariance(P0, DESIGN.geometry, model.covariance)
    ind = output_covariance(P0, DESIGN.geometry, np.diag(model.sigma ** 2))
    mc = np.cov(out, rowvar=False)
    rel = np.sqrt(np.diag(mc) / np.diag(an))
    assert np.all(np.abs(rel - 1.0) < 5.0 / math.sqrt(2.0 * n))
    # and the correlation really changes the answer (here by more than the MC error)
    assert np.max(np.abs(np.sqrt(np.diag(an) / np.diag(ind)) - 1.0)) > 20.0 / math.sqrt(n)


def test_copula_mapping_gives_requested_pearson_correlation():
    r = _corr()
    rg = gum_inputs.copula_correlation(r)
    assert rg[3, 6] == pytest.approx(2.0 * math.sin(math.pi * 0.8 / 6.0))
    # Pearson of uniforms from a Gaussian copula with rg is (6/pi) arcsin(rg / 2) = r
    np.testing.assert_allclose(6.0 / math.pi * np.arcsin(rg / 2.0), r, atol=1e-12)


def test_correlation_validation_names_the_problem(tmp_path):
    r = _corr()
    bad = r.copy()
    bad[0, 1] = 0.1
    with pytest.raises(gum_inputs.InputModelError, match='not symmetric'):
        gum_inputs.validate_correlation(bad)
    bad = r.copy()
    bad[2, 2] = 2.0
    with pytest.raises(gum_inputs.InputModelError, match='l3 must be 1'):
        gum_inputs.validate_correlation(bad)
    bad = np.eye(15)
    bad[0, 1] = bad[1, 0] = bad[0, 2] = bad[2, 0] = 0.9
    bad[1, 2] = bad[2, 1] = -0.9
    with pytest.raises(gum_inputs.InputModelError, match='positive semi-definite'):
        gum_inputs.validate_correlation(bad)
    with pytest.raises(gum_inputs.InputModelError, match='15 x 15'):
        gum_inputs.validate_correlation(np.eye(3))
    np.save(tmp_path / 'r.npy', r)
    np.testing.assert_array_equal(gum_inputs.load_correlation(tmp_path / 'r.npy'), r)
    from cmm_ros.core.model.layout import PARAMETER_NAMES
    csv = tmp_path / 'r.csv'
    csv.write_text(','.join(PARAMETER_NAMES) + '\n'
                   + '\n'.join(','.join(f'{v:g}' for v in row) for row in r))
    np.testing.assert_allclose(gum_inputs.load_correlation(csv), r)
    with pytest.raises(gum_inputs.InputModelError, match='does not exist'):
        gum_inputs.load_correlation(tmp_path / 'missing.csv')


# ------------------------------------------------------------------ Table 1
def test_table1_ratio_is_uniform_half_width_against_eps_over_3():
    n = 50_000
    ex = gum.explain_table1(P0, DESIGN, trials=n, seed=0)
    key = ('uniform +-eps/2', 'normal, sigma = eps/3')
    assert ex.best == key
    tol = 5.0 / math.sqrt(2.0 * n)   # relative sampling error of a standard deviation
    np.testing.assert_allclose(ex.ratio[key], math.sqrt(3.0) / 2.0, rtol=tol)
    # the other candidate conventions do not give 0.866
    for k, r in ex.ratio.items():
        if k != key:
            assert np.all(np.abs(r - math.sqrt(3.0) / 2.0) > 0.05), k
        np.testing.assert_allclose(r, ex.expected[k], rtol=tol)


# ------------------------------------------------------------------ grid and CLI
def test_grid_marks_unreachable_points_and_passes_in_the_linear_regime():
    res = gum.validate_grid(DESIGN, [0.0, 0.03], [0.0], [0.15, 0.4], ndig=1, seed=0)
    assert not res.reachable[:, 0, 0].any()     # z = 150 mm needs legs < l_min
    assert res.reachable[:, 0, 1].all()
    assert res.passed[:, 0, 1].all() and res.failures == []
    assert np.isnan(res.d_low[:, 0, 0]).all()


def test_cli_point_json(capsys):
    assert main(['uncertainty', '--point', '0', '0', '0.35', '--ndig', '1', '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    mc = data['monte_carlo']
    assert mc['converged'] and mc['trials'] == mc['batches'] * 10_000
    assert data['validation']['all_passed'] is True
    assert data['ellipsoid']['k'] == pytest.approx(2.7955, abs=1e-4)
    assert len(data['first_order']['covariance']) == 3


def test_cli_grid_plot_and_bad_correlation(tmp_path, capsys):
    png = tmp_path / 'grid.png'
    assert main(['uncertainty', '--validate-grid', '--grid', '1', '1', '2', '--ndig', '1',
                 '--plot', str(png)]) == 0
    assert png.stat().st_size > 1000
    assert 'reachable points pass' in capsys.readouterr().out
    bad = tmp_path / 'bad.csv'
    bad.write_text('1,0\n0,1\n')
    assert main(['uncertainty', '--correlation', str(bad)]) == 2
    assert '15 x 15' in capsys.readouterr().err


def test_cli_explain_table1(capsys):
    assert main(['uncertainty', '--explain-table1', '--trials', '20000', '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['best'] == {'monte_carlo': 'uniform +-eps/2',
                            'analytic': 'normal, sigma = eps/3'}


def test_cli_rectangular_with_correlation_file(tmp_path, capsys):
    r = _corr()
    f = tmp_path / 'r.npy'
    np.save(f, r)
    args = ['uncertainty', '--distribution', 'rectangular', '--ndig', '1', '--json']
    assert main(args + ['--correlation', str(f)]) == 0
    corr = json.loads(capsys.readouterr().out)
    assert main(args) == 0
    ind = json.loads(capsys.readouterr().out)
    assert corr['inputs']['distribution'] == 'rectangular'
    np.testing.assert_allclose(corr['inputs']['correlation'], r)
    assert ind['inputs']['correlation'] is None
    u_c, u_i = np.array(corr['first_order']['u']), np.array(ind['first_order']['u'])
    assert np.max(np.abs(u_c / u_i - 1.0)) > 0.05       # the correlation is used ...
    mc_u = np.array(corr['monte_carlo']['u'])            # ... in both paths alike
    n = corr['monte_carlo']['trials']
    assert np.all(np.abs(mc_u / u_c - 1.0) < 5.0 / math.sqrt(2.0 * n))
    assert corr['within_leg_range'] is True
