"""Calibration checks its own fit (issue 22): Birge ratio test, widened posterior, --strict.

An artifact whose true errors are F times its certificate (``--artifact-error-scale F``)
makes the residuals F times larger than predicted; the fit check sees it and widens the
posterior by R_B^2, so the published region holds the true errors again.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIG, REPO

from cmm_ros.core.calibration.artifact import load_artifact
from cmm_ros.core.calibration.misfit import dwell_sigma_floor, misfit_test, widen
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.uncertainty.coverage import calibration_coverage, simulated_calibration

PLATE = load_artifact(REPO / 'config' / 'artifacts' / 'ball_plate_5x5_20mm.yaml')
LIVE = load_config(CONFIG)
CMM = str(Path(sys.executable).parent / 'cmm')


@pytest.mark.parametrize('prior', [True, False])
def test_independent_linearisation_predicts_the_fit_s_residuals(prior: bool) -> None:
    """misfit_test rebuilds the residual covariance from the result alone: its predicted RMS
    is the fit's own (fit.py's sandwich), to 1e-9."""
    sim = simulated_calibration(LIVE, PLATE, 2, prior=prior, misfit=False)
    lam = LIVE.parameter_covariance if prior else None
    t = misfit_test(sim.result, sim.data, PLATE, LIVE.geometry, lam)
    assert t.predicted_rms == pytest.approx(sim.result.predicted_residual_rms, rel=1e-9)
    assert t.observed_rms == pytest.approx(sim.result.residual_rms, rel=1e-12)
    assert t.n_residuals == sim.result.residuals.size
    # correlated residuals (one artifact error per sphere, shared by 5 placements):
    # far fewer effective degrees of freedom than residuals
    assert 20 < t.dof < t.n_residuals / 3
    with pytest.raises(ValueError, match='fit but prior'):
        misfit_test(sim.result, sim.data, PLATE, LIVE.geometry,
                    None if prior else LIVE.parameter_covariance)


def test_consistent_fit_is_left_alone_and_a_misfit_is_widened_by_the_birge_ratio() -> None:
    ok = simulated_calibration(LIVE, PLATE, 0, misfit=True)
    assert ok.misfit is not None and not ok.misfit.worse and ok.misfit.factor == 1.0
    assert 'consistent' in ok.misfit.line()
    raw = simulated_calibration(LIVE, PLATE, 0, artifact_error_scale=4.0, misfit=False)
    bad = misfit_test(raw.result, raw.data, PLATE, LIVE.geometry, LIVE.parameter_covariance)
    assert bad.worse and bad.p_value < 1e-10
    assert 3.0 < bad.birge_ratio < 5.0                     # ~ F = 4
    # the residuals scale with the artifact's errors: R_B(F=4) = 4 R_B(F=1), same streams
    assert bad.birge_ratio == pytest.approx(4 * ok.misfit.birge_ratio, rel=0.02)
    wide = widen(raw.result, bad)
    np.testing.assert_allclose(wide.covariance_canonical,
                               bad.birge_ratio ** 2 * raw.result.covariance_canonical, rtol=1e-12)
    np.testing.assert_allclose(wide.covariance, bad.birge_ratio ** 2 * raw.result.covariance,
                               rtol=1e-12)
    assert wide.geometry == raw.result.geometry
    assert 'WORSE THAN PREDICTED' in bad.line() and '\n' not in bad.line()


def test_dwell_sigma_floor() -> None:
    sim = simulated_calibration(LIVE, PLATE, 1, samples=10, misfit=False)
    floored = sim.data.sigma
    assert np.all(floored >= 1e-9 / np.sqrt(10) * (1 - 1e-12))
    lowered = dataclasses.replace(sim.data, sigma=floored * 0.1)
    again = dwell_sigma_floor(lowered, 1e-9, 10)
    np.testing.assert_allclose(again.sigma, 1e-9 / np.sqrt(10), rtol=1e-12)
    assert dwell_sigma_floor(lowered, 0.0, 10) is lowered
    with pytest.raises(ValueError, match='noise_sigma'):
        dwell_sigma_floor(lowered, float('nan'), 10)
    with pytest.raises(ValueError, match='samples'):
        dwell_sigma_floor(lowered, 1e-9, 0)


def test_cli_reports_widens_records_and_refuses_with_strict(tmp_path: Path) -> None:
    out = tmp_path / 'F4.yaml'
    r = subprocess.run([CMM, 'calibrate', '--simulate', '--seed', '0', '--artifact-error-scale',
                        '4', '--out', str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith('fit check:')]
    assert len(lines) == 1 and 'WORSE THAN PREDICTED' in lines[0], r.stdout
    ref = simulated_calibration(LIVE, PLATE, 0, artifact_error_scale=4.0)
    cal = load_config(out)
    np.testing.assert_allclose(cal.parameter_covariance, ref.result.covariance_canonical,
                               rtol=1e-9, atol=1e-30)
    assert '# Fit check: residuals larger than' in out.read_text()
    report = (tmp_path / 'F4.covariance.yaml').read_text()
    assert 'birge_ratio' in report and 'worse_than_predicted: true' in report
    # --strict: one line, exit 2, nothing written
    strict = tmp_path / 'strict.yaml'
    r = subprocess.run([CMM, 'calibrate', '--simulate', '--seed', '0', '--artifact-error-scale',
                        '4', '--strict', '--out', str(strict)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and not strict.exists()
    assert r.stderr.count('\n') == 1 and 'refused' in r.stderr and 'Traceback' not in r.stderr
    r = subprocess.run([CMM, 'calibrate', '--simulate', '--artifact-error-scale', '-1'],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and 'artifact-error-scale' in r.stderr
    # scale 1 (the default): consistent, nothing widened, the JSON says so
    r = subprocess.run([CMM, 'calibrate', '--simulate', '--seed', '0', '--json'],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    mis = json.loads(r.stdout)['misfit']
    assert mis['worse_than_predicted'] is False and mis['covariance_factor'] == 1.0


@pytest.mark.slow
@pytest.mark.parametrize('scale', [2.0, 4.0])
def test_coverage_after_calibration_holds_with_a_bad_artifact_over_200_seeds(scale: float
                                                                              ) -> None:
    """>= 93 % of the true errors inside the published 95 % region after calibration with an
    artifact 2 and 4 times worse than its certificate (without the fit check: 88.0 % and
    68.0 % in the issue's measurement)."""
    cal = calibration_coverage(LIVE, PLATE, range(200), artifact_error_scale=scale)
    assert cal.after.pooled >= 0.93, (scale, cal.after.pooled)
    assert cal.widened >= 190, (scale, cal.widened)


@pytest.mark.slow
def test_fit_check_leaves_a_good_calibration_as_narrow_as_before_over_200_seeds() -> None:
    """With a good artifact (F = 1) the fit check flags about alpha = 5 % of the fits and
    leaves the published covariance as narrow as without it (within 5 %)."""
    good = calibration_coverage(LIVE, PLATE, range(200))
    factors = np.array([t.factor for t in good.misfit])
    assert good.widened <= 20                        # binomial(200, 0.05): mean 10, sd 3
    r2 = np.array([t.birge_ratio ** 2 for t in good.misfit])
    assert abs(r2.mean() - 1.0) < 0.06                 # E[R_B^2] = 1 under the stated u
    # the published sigma without the widening: the widening is a scalar per seed
    unwidened = good.after.sigma / np.sqrt(factors)[:, None, None]
    ratio = np.sqrt(np.mean(good.after.sigma ** 2)) / np.sqrt(np.mean(unwidened ** 2))
    assert 1.0 <= ratio < 1.05, ratio
    assert good.after.pooled >= 0.93
