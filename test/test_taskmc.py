"""Task-specific uncertainty of measurement programs (virtual CMM) and the probing test."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from cmm_ros.core.calibration.artifact import load_artifact
from cmm_ros.core.calibration.probing_data import virtual_machine
from cmm_ros.core.measure.features import fit_cylinder
from cmm_ros.core.measure.probe import TouchProbe
from cmm_ros.core.measure.probing_test import (
    ISO_10360_5_RINGS,
    ProbingTestError,
    iso_sphere_points,
    run_probing_test,
)
from cmm_ros.core.measure.program import load_program
from cmm_ros.core.measure.taskcoverage import measure_coverage
from cmm_ros.core.measure.taskmc import (
    AFTER,
    BEFORE,
    batch_values,
    cylinder_batch,
    draw_machines,
    population_of,
    program_points,
    reference_fits,
    task_monte_carlo,
    values_one_by_one,
)
from cmm_ros.core.measure.workpiece import load_workpiece
from cmm_ros.core.model.config_file import load_config

ROOT = Path(__file__).resolve().parents[1]
PROGRAM = load_program(ROOT / 'config' / 'programs' / 'test_part.yaml')
WORKPIECE = ROOT / 'config' / 'workpieces' / 'test_part.yaml'
CONFIG = load_config(ROOT / 'config' / 'cmm.yaml')


def test_batched_cylinder_is_the_least_squares_cylinder() -> None:
    pp = program_points(PROGRAM, 0.25e-3)
    refs = reference_fits(PROGRAM, pp)
    rng = np.random.default_rng(5)
    for name in ('bore', 'boss'):
        sl = pp.slices[name]
        pts = pp.centres[sl][None] + rng.normal(0.0, 1e-6, (4, sl.stop - sl.start, 3))
        batch = cylinder_batch(pts, refs[name], 0.25e-3)
        for m in range(4):
            one = fit_cylinder(pts[m], 0.25e-3, pp.directions[sl])
            assert abs(batch.radius[m] - one.radius) < 1e-12
            np.testing.assert_allclose(batch.axis[m], one.axis, atol=1e-10)
            np.testing.assert_allclose(batch.point[m], one.point, atol=1e-12)
            assert abs(batch.form[m] - one.form) < 1e-12


def test_batch_values_equal_the_one_by_one_evaluation() -> None:
    pp = program_points(PROGRAM, 0.25e-3)
    pts = pp.centres[None] + np.random.default_rng(1).normal(0.0, 5e-7, (5,) + pp.centres.shape)
    fast = batch_values(PROGRAM, pts, pp.directions, pp.slices, 0.25e-3,
                        reference_fits(PROGRAM, pp))
    slow = values_one_by_one(PROGRAM, pts, pp.directions, pp.slices, 0.25e-3)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)


def test_populations_before_and_after_calibration() -> None:
    before = population_of(CONFIG)
    assert before.label == BEFORE and before.covariance is None
    a, b, o = draw_machines(before, 2000, np.random.default_rng(0))
    dev = o - np.asarray(CONFIG.geometry.leg_offset)
    eps = CONFIG.tolerances.eps[0:3]
    assert (np.abs(dev) <= eps).all()                     # uniform within +-eps
    assert np.abs(dev).max() > 0.95 * eps.max()
    cov = np.diag(np.asarray(CONFIG.tolerances.eps) ** 2 / 300.0)
    after = population_of(CONFIG.with_covariance(cov))
    assert after.label == AFTER
    np.testing.assert_allclose(after.parameter_covariance, cov)
    a2, b2, o2 = draw_machines(after, 4000, np.random.default_rng(1))
    s = (o2 - np.asarray(CONFIG.geometry.leg_offset)).std(axis=0)
    # sample std of 4000 normal draws: relative standard error 1.1 %; 5 SE
    np.testing.assert_allclose(s, np.sqrt(np.diag(cov)[0:3]), rtol=0.056)


def test_monte_carlo_agrees_with_first_order_for_sizes_and_distances() -> None:
    """Without the probe's lobing (whose unknown phase is not Gaussian) the characteristics
    are linear in the point errors: the Monte Carlo's u must match the first-order one to
    its sampling error (std of 3000 draws: about 1.3 %)."""
    probe = TouchProbe(pretravel_amplitude=0.0, repeatability_sigma=30e-9)
    mc = task_monte_carlo(PROGRAM, CONFIG, probe, machines=3000,
                          rng=np.random.default_rng(7))
    for c in mc.characteristics:
        if c.one_sided:
            assert math.isnan(c.u_first_order)
            assert c.U == pytest.approx(np.quantile(mc.errors[:, PROGRAM.characteristics.index(
                next(s for s in PROGRAM.characteristics if s.name == c.name))], 0.95))
            assert c.bias > 0  # form of a perfect feature measured with noise: > 0
            continue
        assert c.u == pytest.approx(c.u_first_order, rel=0.07), c
        assert c.U == pytest.approx(2 * c.u)
        assert c.interval[0] < 0 < c.interval[1]
        assert abs(c.bias) < 4 * c.u / math.sqrt(3000)
    assert not mc.refused.any()


def test_streaming_summary_is_the_whole_sample_one() -> None:
    """The accumulated u, bias and interval are those of every machine's error (the
    formulas of the whole sample: std ddof = 1, mean, 2.5/97.5 % quantiles) while the
    machines fit the reservoir; past it the moments stay those of every machine and the
    kept rows are bounded."""
    probe = TouchProbe()
    kw = {'machines': 600, 'batch': 128, 'first_order': False}
    full = task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(9), **kw)
    assert full.errors.shape == (600, len(PROGRAM.characteristics))
    for j, c in enumerate(full.characteristics):
        e = full.errors[:, j]
        assert c.u == pytest.approx(e.std(ddof=1), rel=1e-12)
        assert c.bias == pytest.approx(e.mean(), rel=1e-10, abs=1e-22)
        if c.one_sided:
            assert c.U == np.quantile(e, 0.95)
        else:
            assert c.interval == tuple(np.quantile(e, [0.025, 0.975]))
    small = task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(9),
                             capacity=200, **kw)
    assert small.errors.shape == (200, len(PROGRAM.characteristics))
    for a, b in zip(full.characteristics, small.characteristics, strict=True):
        assert a.u == b.u and a.bias == b.bias
        assert b.U == pytest.approx(a.U, rel=0.2)   # a reservoir of 200: its quantile


def test_monte_carlo_after_calibration_is_smaller() -> None:
    """A 10 x smaller parameter sigma shrinks the geometry-dominated characteristics (the
    probe's lobing left out: it dominates the ball's centre)."""
    probe = TouchProbe(pretravel_amplitude=0.0, repeatability_sigma=5e-9)
    rng = np.random.default_rng(3)
    before = task_monte_carlo(PROGRAM, CONFIG, probe, machines=500, rng=rng,
                              first_order=False)
    cov = np.diag(np.asarray(CONFIG.tolerances.eps) ** 2 / 300.0)  # 10 x smaller sigma
    after = task_monte_carlo(PROGRAM, CONFIG.with_covariance(cov), probe, machines=500,
                             rng=rng, first_order=False)
    for b, a in zip(before.characteristics, after.characteristics, strict=True):
        if b.name in ('ball_d', 'ball_to_step'):
            assert a.u < 0.8 * b.u, (a, b)


def test_monte_carlo_refuses_bad_input() -> None:
    probe = TouchProbe()
    with pytest.raises(ValueError, match='numpy.random.Generator'):
        task_monte_carlo(PROGRAM, CONFIG, probe, machines=100, rng=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match='machines must be an integer >= 10'):
        task_monte_carlo(PROGRAM, CONFIG, probe, machines=5, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match='noise_sigma'):
        task_monte_carlo(PROGRAM, CONFIG, probe, machines=10, rng=np.random.default_rng(0),
                         noise_sigma=-1.0)


def test_iso_10360_5_points() -> None:
    pts, nrm = iso_sphere_points((0.0, 0.0, 0.4), 0.004)
    assert pts.shape == nrm.shape == (25, 3)
    assert sum(n for _, n in ISO_10360_5_RINGS) == 25
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    assert (nrm[:, 2] <= 0).all()
    assert nrm[0, 2] == -1.0 and np.abs(nrm[-4:, 2]).max() < 1e-12  # pole and equator
    with pytest.raises(ProbingTestError, match='radius must be finite and > 0'):
        iso_sphere_points((0.0, 0.0, 0.4), -1.0)


def test_probing_test_before_and_after() -> None:
    true = virtual_machine(CONFIG.geometry, CONFIG.tolerances, 4)
    ideal = TouchProbe.ideal()
    exact = run_probing_test(true, true, ideal, np.random.default_rng(0), noise_sigma=0.0)
    assert exact.found == 25
    assert exact.form < 1e-11 and abs(exact.size_error) < 1e-11
    probe = TouchProbe()
    nominal = run_probing_test(CONFIG.geometry, true, probe, np.random.default_rng(0))
    known = run_probing_test(true, true, probe, np.random.default_rng(0))
    assert known.form < nominal.form or abs(known.size_error) < abs(nominal.size_error)
    assert known.form > 0 and known.passed  # probe lobing and noise only: well below 0.3 um


@pytest.mark.slow
@pytest.mark.parametrize('calibrated, n', [(False, 120), (True, 40)])
def test_intervals_cover_the_true_values(calibrated: bool, n: int) -> None:
    """The coverage check of docs/measurement.md with fewer machines (a part of the
    stated form drawn per machine, the stated form in the Monte Carlo): every size and
    distance characteristic's count inside must lie in the two-sided 99.9 % binomial
    range of n machines at 95 % (so a correct 95 % interval fails this 1 time in 1000),
    the bore's diameter after calibration included."""
    wp = load_workpiece(WORKPIECE)
    art = load_artifact(ROOT / 'config' / 'artifacts' / 'ball_plate_5x5_20mm.yaml')
    cfg = CONFIG
    probe = dataclasses.replace(TouchProbe())
    cov = measure_coverage(PROGRAM, wp, cfg, probe, range(n), calibrated=calibrated,
                           machines=1000, artifact=art)
    lo, hi = binom.ppf(0.0005, n, 0.95), binom.ppf(0.9995, n, 0.95)
    assert {r.name for r in cov.rows} == {'ball_d', 'bore_d', 'boss_d', 'step_height',
                                          'ball_to_step'}
    for r in cov.rows:
        assert r.machines == n
        assert lo <= r.inside <= hi, (r, lo, hi)


def test_form_contribution() -> None:
    """A stated form RMS above the perfect features' residuals widens the two-sided
    characteristics of that feature, leaves the one-sided ones (their noise bias) and
    the other features alone; below it, nothing is added."""
    probe = TouchProbe(pretravel_amplitude=0.0, repeatability_sigma=5e-9)
    kw = {'machines': 400, 'first_order': False}
    base = task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(2), **kw)
    formed = task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(2),
                              form_rms={'bore': 100e-9, 'ball': 1e-12}, **kw)
    assert formed.form_sigma['bore'] == pytest.approx(100e-9, rel=0.01)
    assert formed.form_sigma['ball'] == 0.0
    b, f = base.by_name(), formed.by_name()
    assert f['bore_d'].u > 1.5 * b['bore_d'].u
    for name in ('ball_d', 'boss_d', 'step_height', 'top_flatness', 'bore_perpendicularity'):
        assert f[name].u == pytest.approx(b[name].u, rel=0.15), name
    with pytest.raises(ValueError, match="form_rms for 'lid'"):
        task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(2),
                         form_rms={'lid': 1e-8}, **kw)
