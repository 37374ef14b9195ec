"""The part's stated form in the task Monte Carlo (core/measure/taskform.py)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cmm_ros.core.measure.probe import TouchProbe
from cmm_ros.core.measure.program import load_program, program_from_dict
from cmm_ros.core.measure.simrun import part_of_machine
from cmm_ros.core.measure.taskbatch import program_points
from cmm_ros.core.measure.taskform import stated_form, stated_forms
from cmm_ros.core.measure.taskmc import task_monte_carlo
from cmm_ros.core.measure.workpiece import FormError, load_workpiece
from cmm_ros.core.model.config_file import load_config

ROOT = Path(__file__).resolve().parents[1]
PROGRAM = load_program(ROOT / 'config' / 'programs' / 'test_part.yaml')
WORKPIECE = load_workpiece(ROOT / 'config' / 'workpieces' / 'test_part.yaml')
CONFIG = load_config(ROOT / 'config' / 'cmm.yaml')


def test_phase_basis_is_the_workpiece_lobing_at_any_phase() -> None:
    """cos(psi) c + sin(psi) s is the workpiece's own lobing model at phase psi, at the
    program's points, for every kind of the test part (plane, cylinder, sphere)."""
    forms = {n: dataclasses.replace(f, roughness_sigma=0.0)
             for n, f in stated_forms(PROGRAM, WORKPIECE).items()}
    pp = program_points(PROGRAM, 0.25e-3)
    sf = stated_form(PROGRAM, forms, pp.slices)
    wp = PROGRAM.nominal_workpiece()
    assert set(sf.names) == {'top', 'step', 'bore', 'boss', 'ball'}
    for psi in (0.3, -2.0, math.pi):
        for name, form in forms.items():
            feat = wp.feature(name)
            pts, _ = feat.probe_points(PROGRAM.feature(name).points)
            true = dataclasses.replace(feat, form=dataclasses.replace(form, lobing_phase=psi))
            sl = pp.slices[name]
            got = math.cos(psi) * sf.in_phase[sl] + math.sin(psi) * sf.quadrature[sl]
            np.testing.assert_allclose(got, true.deviation(pts), rtol=0, atol=1e-20)
    for name in ('bore', 'boss', 'top', 'step'):  # constant envelope on these surfaces
        sl = pp.slices[name]
        np.testing.assert_allclose(np.hypot(sf.in_phase[sl], sf.quadrature[sl]),
                                   forms[name].lobing_amplitude, rtol=1e-9)


def test_roughness_is_independent_per_point_with_its_sigma() -> None:
    """The assumption of the roughness line: over 400 seeds of the workpiece's field, at
    the program's points, the standard deviation is sigma (within 10 %) and points are
    uncorrelated (mean correlation within 0.05 of 0, every pair within 0.25: the
    sampling error of 400 seeds is 0.05)."""
    wp = PROGRAM.nominal_workpiece()
    for spec in PROGRAM.features:
        feat = wp.feature(spec.name)
        pts, _ = feat.probe_points(spec.points)
        vals = np.array([dataclasses.replace(feat, form=FormError(roughness_sigma=1e-8, seed=s))
                         .deviation(pts) for s in range(400)])
        assert vals.std(axis=0).mean() == pytest.approx(1e-8, rel=0.1)
        r = np.corrcoef(vals.T)[~np.eye(spec.points, dtype=bool)]
        assert abs(r.mean()) < 0.05 and np.abs(r).max() < 0.25, spec.name


def test_draw_has_the_stated_variance() -> None:
    forms = stated_forms(PROGRAM, WORKPIECE)
    pp = program_points(PROGRAM, 0.25e-3)
    sf = stated_form(PROGRAM, forms, pp.slices)
    d = sf.draw(20000, np.random.default_rng(0))
    basis, sigma2 = sf.variance_terms()
    want = 0.5 * basis.T @ basis + np.diag(sigma2)  # one phase per feature: correlated
    scale = want.diagonal().max()
    np.testing.assert_allclose(np.cov(d.T), want, rtol=0, atol=0.05 * scale)
    top = pp.slices['top']
    assert np.corrcoef(d[:, top].T)[~np.eye(9, dtype=bool)].max() > 0.5


def test_stated_forms_program_first_then_workpiece() -> None:
    doc = {'program': {'name': 'p', 'features': [
        {'name': 'ball', 'kind': 'sphere', 'points': 9,
         'nominal': {'centre': [0.0, -0.030, 0.400], 'radius': 0.004,
                     'form': {'lobing_amplitude': 1.0e-7, 'lobing_count': 2}}},
        {'name': 'bore', 'kind': 'cylinder', 'points': 12,
         'nominal': {'point': [0.015, 0.015, 0.405], 'axis': [0.0, 0.0, 1.0],
                     'radius': 0.003, 'length': 0.010, 'inner': True}},
        {'name': 'other', 'kind': 'sphere', 'points': 9,
         'nominal': {'centre': [0.0, 0.030, 0.400], 'radius': 0.004}}],
        'characteristics': [{'name': 'd', 'kind': 'diameter', 'of': 'ball'}]}}
    prog = program_from_dict(doc)
    forms = stated_forms(prog, WORKPIECE)
    assert forms['ball'].lobing_amplitude == 1.0e-7          # the program's
    assert forms['bore'] == WORKPIECE.feature('bore').form    # the workpiece's
    assert 'other' not in forms                               # stated nowhere
    assert stated_forms(prog) == {'ball': forms['ball']}
    with pytest.raises(ValueError, match="stated form for 'lid'"):
        stated_form(prog, {'lid': forms['ball']}, {'ball': slice(0, 9)})


def test_monte_carlo_with_a_stated_form() -> None:
    """A stated form on the bore changes the bore's diameter only (one batch: the same
    machines, probes and noise; the form drawn after them), and widens it as the first
    order says; the one-sided characteristics keep their perfect-feature distribution."""
    probe = TouchProbe(pretravel_amplitude=0.0, repeatability_sigma=5e-9)
    form = {'bore': FormError(lobing_amplitude=5e-8, lobing_count=4, roughness_sigma=2e-8)}
    kw = {'machines': 250, 'batch': 256}
    base = task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(4), **kw)
    formed = task_monte_carlo(PROGRAM, CONFIG, probe, rng=np.random.default_rng(4),
                              form=form, **kw)
    assert formed.stated_form == ('bore',)
    j = [c.name for c in PROGRAM.characteristics].index('bore_d')
    keep = [k for k in range(len(PROGRAM.characteristics)) if k != j]
    np.testing.assert_array_equal(formed.errors[:, keep], base.errors[:, keep])
    b, f = base.by_name()['bore_d'], formed.by_name()['bore_d']
    assert f.u > 1.3 * b.u
    assert f.u_first_order > 1.3 * b.u_first_order
    assert f.u == pytest.approx(f.u_first_order, rel=0.2)   # 250 draws: about 5 % SE


def test_part_of_machine_draws_the_form_not_the_geometry() -> None:
    a, b = part_of_machine(WORKPIECE, 1), part_of_machine(WORKPIECE, 2)
    again = part_of_machine(WORKPIECE, 1)
    for fa, fb, f0, f1 in zip(a.features, b.features, WORKPIECE.features, again.features,
                              strict=True):
        assert fa.form.lobing_amplitude == f0.form.lobing_amplitude
        assert fa.form.lobing_phase != fb.form.lobing_phase
        assert fa.form.seed != fb.form.seed
        assert fa.form == f1.form                       # seeded
        pts = f0.probe_points(9)[0] + np.random.default_rng(0).normal(0.0, 1e-4, (9, 3))
        np.testing.assert_array_equal(fa.nominal_distance(pts), f0.nominal_distance(pts))
        assert np.abs(fa.deviation(pts) - f0.deviation(pts)).max() > 0
