"""The virtual position test over the envelope and the ISO 14253-1 decision rules."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cmm_ros.cli import main as cmm
from cmm_ros.core.calibration.acceptance import (
    AcceptanceError,
    envelope_grid,
    position_test_uncertainty,
    run_position_test,
)
from cmm_ros.core.calibration.e0 import length_test_uncertainty, run_length_test
from cmm_ros.core.calibration.probing_data import virtual_machine
from cmm_ros.core.model.config import CmmConfig
from cmm_ros.core.model.errormodel import jacobian
from cmm_ros.core.simulation.simulator import PICOMETRE
from cmm_ros.core.uncertainty.decision import DecisionError, decide, overall
from cmm_ros.core.uncertainty.task import random_covariance

CFG = CmmConfig()


def test_decision_zones_follow_iso_14253_1():
    mpe, u = 1.0, 0.1
    e = np.array([0.0, 0.9, 0.9 + 1e-9, 1.0, 1.1, 1.1 + 1e-9, 5.0])
    assert decide(e, mpe, u).tolist() == ['pass', 'pass', 'undecided', 'undecided',
                                          'undecided', 'fail', 'fail']
    # without uncertainty the rule is the plain comparison
    assert decide(e, mpe, 0.0).tolist() == ['pass'] * 4 + ['fail'] * 3
    # U >= MPE: the conformance zone is empty, nothing can pass
    assert 'pass' not in decide([0.0, 0.5], 1.0, 1.0).tolist()
    assert overall(['pass', 'pass']) == 'pass'
    assert overall(['pass', 'undecided']) == 'undecided'
    assert overall(['undecided', 'fail', 'pass']) == 'fail'
    with pytest.raises(DecisionError, match='MPE'):
        decide([0.1], 0.0, 0.1)
    with pytest.raises(DecisionError, match='U'):
        decide([0.1], 1.0, -0.1)
    with pytest.raises(DecisionError, match='finite'):
        decide([math.nan], 1.0, 0.1)
    with pytest.raises(DecisionError, match='unknown'):
        overall(['maybe'])


def test_test_uncertainty_is_the_dwell_repeatability_plus_the_reference():
    pts = envelope_grid(n=2)
    u0 = position_test_uncertainty(pts, CFG.geometry, samples=100, noise_sigma=1e-9)
    reading = math.sqrt(1e-18 + PICOMETRE ** 2 / 12)
    cov = random_covariance(pts, CFG.geometry, reading, 100)
    np.testing.assert_allclose(u0, 2 * np.sqrt(np.linalg.eigvalsh(cov)[:, -1]), rtol=1e-12)
    u1 = position_test_uncertainty(pts, CFG.geometry, samples=100, noise_sigma=1e-9,
                                   reference_uncertainty=0.2e-6, coverage_factor=2.0)
    assert np.all(u1 > 0.4e-6) and np.all(u1 < 0.4e-6 + u0 + 1e-12)
    with pytest.raises(AcceptanceError, match='reference'):
        position_test_uncertainty(pts, CFG.geometry, samples=1, noise_sigma=1e-9,
                                  reference_uncertainty=-1.0)
    with pytest.raises(AcceptanceError, match='grid'):
        envelope_grid(n=1)


def test_nominal_model_errors_are_the_first_order_geometry_effect():
    true = virtual_machine(CFG.geometry, CFG.tolerances, 3)
    res = run_position_test(CFG.geometry, true, np.random.default_rng(0), grid=3,
                            repetitions=2, noise_sigma=1e-9)
    # independent prediction: e = J (theta_model - theta_true), leg offsets on the l slots
    d = CFG.geometry.parameter_vector() - true.parameter_vector()
    d[:3] = np.asarray(CFG.geometry.leg_offset) - np.asarray(true.leg_offset)
    pred = np.einsum('nap,p->na', jacobian(res.points, CFG.geometry), d)
    mean = res.errors.mean(axis=1)
    assert np.abs(mean - pred).max() < 0.01 * np.abs(pred).max()
    assert res.max_error > 1e-6 and res.decision == 'fail'
    assert res.rigid_residual_max <= res.max_error
    np.testing.assert_array_equal(res.decisions,
                                  decide(res.norms, res.mpe, res.expanded_uncertainty[:, None]))


def test_true_model_passes_and_observed_repeatability_matches_the_prediction():
    true = virtual_machine(CFG.geometry, CFG.tolerances, 1)
    res = run_position_test(true, true, np.random.default_rng(2), grid=5, repetitions=3,
                            samples=50, noise_sigma=2e-9)
    assert res.decision == 'pass' and res.counts() == {'pass': 375, 'undecided': 0, 'fail': 0}
    reading = math.sqrt(4e-18 + PICOMETRE ** 2 / 12)
    cov = random_covariance(res.points, true, reading, 50)
    predicted = math.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2)) / 3)
    # 125 points x 3 axes x 2 degrees of freedom: se of a variance ~ sqrt(2 / 750) = 5 %
    assert res.observed_repeatability == pytest.approx(predicted, rel=0.15)
    # the errors themselves are noise: within a few U of zero
    assert res.norms.max() < 3 * res.expanded_uncertainty.max()


def test_undecided_when_the_error_is_within_u_of_the_mpe():
    true = virtual_machine(CFG.geometry, CFG.tolerances, 0)
    base = run_position_test(CFG.geometry, true, np.random.default_rng(0), grid=3,
                             repetitions=1)
    mpe = float(np.median(base.norms))
    res = run_position_test(CFG.geometry, true, np.random.default_rng(0), grid=3,
                            repetitions=1, mpe=mpe, reference_uncertainty=0.05e-6)
    c = res.counts()
    assert c['undecided'] > 0 and c['pass'] > 0 and c['fail'] > 0
    assert res.decision == 'fail'
    near = np.abs(res.norms[:, 0] - mpe) < res.expanded_uncertainty
    assert np.all(res.decisions[near, 0] == 'undecided')


@pytest.mark.slow   # two simulated calibrations, three position tests and a plot (3.4 s
# CPU); the fast tier keeps the decision, uncertainty and model tests above
def test_cli_before_after_and_the_same_calibration_as_cmm_calibrate(tmp_path, capsys):
    png = tmp_path / 'pos.png'
    assert cmm(['position-test', '--seed', '4', '--grid', '3', '--json', '--plot', str(png)]) == 1
    assert png.stat().st_size > 10000
    data = json.loads(capsys.readouterr().out)
    names = list(data['results'])
    assert names[0].startswith('before') and names[1].startswith('after')
    # E0 passes after the calibration while the positions fail: E0 cannot see them
    after = data['results'][names[1]]
    assert after['decision'] == 'fail' and after['e0']['decision'] == 'pass'
    assert after['rigid_residual_max'] < 0.1 * after['max_error']
    assert data['results'][names[2]]['decision'] == 'pass'           # true geometry
    out = tmp_path / 'cal.yaml'
    assert cmm(['calibrate', '--simulate', '--seed', '4', '--out', str(out), '--json']) == 0
    capsys.readouterr()
    assert cmm(['position-test', '--seed', '4', '--grid', '3', '--calibrated', str(out),
                '--json']) == 1
    from_file = json.loads(capsys.readouterr().out)
    after_file = from_file['results'][list(from_file['results'])[1]]
    np.testing.assert_allclose(after_file['errors'], data['results'][names[1]]['errors'],
                               rtol=0, atol=1e-12)
    assert cmm(['position-test', '--calibrated', str(out), '--no-calibration']) == 2
    assert cmm(['position-test', '--calibrated', str(tmp_path / 'missing.yaml')]) == 2
    assert cmm(['position-test', '--grid', '1', '--no-calibration']) == 2
    err = capsys.readouterr().err
    assert 'grid' in err and 'Traceback' not in err


def test_length_test_uncertainty_is_the_scatter_of_e0_on_an_exact_machine():
    true = virtual_machine(CFG.geometry, CFG.tolerances, 2)
    res = run_length_test(true, true, np.random.default_rng(9), repetitions=20, samples=4,
                          noise_sigma=5e-9)
    u = length_test_uncertainty(true, samples=4, noise_sigma=5e-9, coverage_factor=1.0)
    # 35 lengths x 19 degrees of freedom: se of the pooled variance ~ sqrt(2 / 665) = 5.5 %
    ratio = math.sqrt(np.mean(res.errors.var(axis=2, ddof=1) / u ** 2))
    assert ratio == pytest.approx(1.0, abs=0.15)
    u2 = length_test_uncertainty(true, samples=4, noise_sigma=5e-9, gauge_uncertainty=1e-7)
    np.testing.assert_allclose(u2, 2 * np.sqrt(u ** 2 + 1e-14), rtol=1e-12)
