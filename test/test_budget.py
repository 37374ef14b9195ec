"""Uncertainty budget: contributions add up, correlation row, groups, exports."""

import csv
import io

import numpy as np
import pytest

from cmm_ros.core import preset
from cmm_ros.core.model.config import CmmConfig
from cmm_ros.core.model.errormodel import jacobian, output_covariance
from cmm_ros.core.model.layout import PARAMETER_GROUPS, PARAMETER_NAMES
from cmm_ros.core.uncertainty.budget import budget, region_budget

DESIGN = preset('design')
LAM = CmmConfig().parameter_covariance
P = np.array([0.05, 0.05, 0.35])


def test_independent_contributions_sum_to_total():
    b = budget(P, DESIGN, LAM)
    var = np.diag(output_covariance(P, DESIGN, LAM))
    np.testing.assert_allclose(b.variance, var, rtol=1e-12)
    np.testing.assert_allclose(sum(r.variance for r in b.rows), var, rtol=1e-12)
    np.testing.assert_allclose(sum(r.percent for r in b.rows), 100.0, rtol=1e-12)
    np.testing.assert_allclose(b.correlation, 0.0, atol=1e-12 * var.max())
    np.testing.assert_allclose(sum(b.groups.values()), var, rtol=1e-12)
    jac = jacobian(P, DESIGN)
    for r in b.rows:
        i = PARAMETER_NAMES.index(r.name)
        np.testing.assert_array_equal(r.c, jac[:, i])
        assert r.u == pytest.approx(np.sqrt(LAM[i, i]))
        np.testing.assert_allclose(r.contribution, jac[:, i] * r.u)


@pytest.mark.parametrize('key', ['max', 'x', 'y', 'z'])
def test_rows_sorted_largest_first(key):
    b = budget(P, DESIGN, LAM, sort_by=key)
    vals = [r.percent.max() if key == 'max' else r.percent['xyz'.index(key)] for r in b.rows]
    assert vals == sorted(vals, reverse=True)
    assert {r.name for r in b.rows} == set(PARAMETER_NAMES)


def test_correlated_inputs_go_to_correlation_row():
    lam = LAM.copy()
    i, j = PARAMETER_NAMES.index('Rf1'), PARAMETER_NAMES.index('Rp1')
    lam[i, j] = lam[j, i] = 0.9 * np.sqrt(lam[i, i] * lam[j, j])
    b = budget(P, DESIGN, lam)
    var = np.diag(output_covariance(P, DESIGN, lam))
    np.testing.assert_allclose(b.variance, var, rtol=1e-12)
    jac = jacobian(P, DESIGN)
    np.testing.assert_allclose(b.correlation, 2 * jac[:, i] * jac[:, j] * lam[i, j],
                               rtol=1e-10, atol=1e-12 * var.max())
    # Rf and Rp enter with opposite signs: positive correlation reduces the variance
    assert (b.correlation <= 1e-12 * var.max()).all() and b.correlation.min() < 0
    np.testing.assert_allclose(sum(r.percent for r in b.rows) + b.correlation_percent, 100.0)


def test_region_budget_mean_and_max():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, (300, 2)), rng.uniform(0.35, 0.45, 300)])
    rb = region_budget(pts, DESIGN, LAM)
    per_point = [budget(p, DESIGN, LAM) for p in pts[:20]]
    assert rb.n_points == 300
    var = np.diagonal(output_covariance(pts, DESIGN, LAM), axis1=1, axis2=2)
    np.testing.assert_allclose(rb.variance_mean, var.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(rb.variance_max, var.max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(rb.mean.sum(axis=0), rb.variance_mean, rtol=1e-12)
    assert (rb.max >= rb.mean).all()
    np.testing.assert_allclose(sum(rb.group_mean_percent.values()), 100.0, rtol=1e-10)
    assert set(rb.group_mean) == set(PARAMETER_GROUPS)
    sub = region_budget(pts[:20], DESIGN, LAM)
    for k, name in enumerate(PARAMETER_NAMES):
        row = [next(r for r in b.rows if r.name == name) for b in per_point]
        np.testing.assert_allclose(sub.max[k], np.max([r.variance for r in row], axis=0))


def test_csv_and_markdown_exports():
    b = budget(P, DESIGN, LAM)
    rows = list(csv.DictReader(io.StringIO(b.to_csv())))
    assert [r['parameter'] for r in rows[:15]] == [r.name for r in b.rows]
    assert rows[15]['parameter'] == 'correlation' and rows[16]['parameter'] == 'total'
    np.testing.assert_allclose(float(rows[0]['var_x_m2']), b.rows[0].variance[0])
    np.testing.assert_allclose(sum(float(r['percent_y']) for r in rows[:15]), 100, rtol=1e-5)
    md = b.to_markdown()
    assert md.count('\n| ') >= 15 + 2 + 5
    assert f'| {b.rows[0].name} |' in md and 'correlation' in md and 'frame_angles' in md


def test_bad_input():
    with pytest.raises(ValueError, match='one point'):
        budget(np.zeros((2, 3)) + 0.3, DESIGN, LAM)
    with pytest.raises(ValueError, match='sort_by'):
        budget(P, DESIGN, LAM, sort_by='w')
