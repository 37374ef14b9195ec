"""The part's stated form as an uncertain contribution of the task Monte Carlo.

A real part is not its nominal feature: its surface is lobed and rough
(:class:`~cmm_ros.core.measure.workpiece.FormError`). A size or distance measured at a
few points then depends on where the lobes fall between the points: a plane with
``count`` waves along a side probed on a grid of ``count`` columns sees every point at
the same phase and is displaced by up to the amplitude; a bore's diameter from 12
points is moved by the mean of its roughness at those points. The measurement knows the
form only as stated (the drawing's or a previous inspection's amplitude, lobe count and
roughness), never its phase against the sampling pattern. :class:`StatedForm` draws it
per trial:

* **lobing**: ``a cos(count phi - psi)`` (the workpiece's own model,
  :class:`~cmm_ros.core.measure.workpiece.FormError`), with the phase ``psi`` of each
  feature uniform in [-pi, pi) per trial, independent between features. Written as
  ``cos(psi) c + sin(psi) s`` with ``c`` and ``s`` the feature's lobing at phase 0 and
  pi/2 at the nominal points (computed once with the workpiece's ``deviation``). A
  count of 0 (a uniform offset) becomes ``a cos(psi)``: the stated amplitude as the bound
  of an unknown offset. The stated amplitude and count are taken as known.
* **roughness**: independent normal per point of the stated ``roughness_sigma``. The
  workpiece's roughness field (16 plane waves of 0.5..2 mm wavelength, its seed unknown)
  has exactly that variance at every point; between points farther apart than its
  longest wavelength it is nearly uncorrelated (test_taskform checks the field over
  seeds at the shipped program's points).

A positive deviation is more material: the probe touches earlier, so the tip centre is
moved against the search direction by the deviation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray, IntArray
from .program import Program

__all__ = ['StatedForm', 'stated_form', 'stated_forms']


@dataclass(frozen=True)
class StatedForm:
    """The stated form of a program's features at its stacked points (P of them).

    Attributes
    ----------
    names : tuple of str
        Features with a stated form (F of them), in program order.
    feature : (P,) int array
        Index into ``names`` of each point's feature (-1: no stated form).
    in_phase, quadrature : (P,) float arrays, m
        The lobing at each point at phase 0 and pi/2 (0 without a stated form).
    sigma : (P,) float array, m
        Roughness standard deviation at each point.
    """

    names: tuple[str, ...]
    feature: IntArray
    in_phase: FloatArray
    quadrature: FloatArray
    sigma: FloatArray

    def draw(self, m: int, rng: np.random.Generator) -> FloatArray:
        """(m, P) form deviations of m trials (m; positive: more material)."""
        psi = rng.uniform(-math.pi, math.pi, (int(m), max(len(self.names), 1)))
        ph = psi[:, np.maximum(self.feature, 0)]
        lob = np.cos(ph) * self.in_phase + np.sin(ph) * self.quadrature
        return np.asarray(lob + rng.standard_normal(lob.shape) * self.sigma)

    def variance_terms(self) -> tuple[FloatArray, FloatArray]:
        """The first-order covariance of the deviations: ``(basis (2F, P), sigma2 (P,))``,
        Cov = basis^T basis / 2 + diag(sigma2) (per feature its phase-0 and pi/2 rows)."""
        f = len(self.names)
        basis = np.zeros((2 * f, self.feature.shape[0]))
        for i in range(f):
            on = self.feature == i
            basis[2 * i, on] = self.in_phase[on]
            basis[2 * i + 1, on] = self.quadrature[on]
        return basis, self.sigma ** 2


def stated_forms(program: Program, workpiece: Any | None = None) -> dict[str, Any]:
    """The stated form of each program feature (``FormError`` by name, non-zero ones).

    A program feature's own ``nominal.form`` (what its drawing states) comes first;
    else the form of the workpiece's feature of the same name (the part's stated form),
    when a workpiece is given and has that feature.
    """
    from .form import FormError
    out: dict[str, Any] = {}
    names = set() if workpiece is None else {f.name for f in workpiece.features}
    for spec in program.features:
        form = None
        if spec.nominal.get('form') is not None:
            form = FormError.from_dict(spec.nominal['form'])
        elif workpiece is not None and spec.name in names:
            form = workpiece.feature(spec.name).form
        if form is not None and not form.is_zero:
            out[spec.name] = form
    return out


def stated_form(program: Program, forms: Mapping[str, Any], slices: Mapping[str, slice]
                ) -> StatedForm:
    """The :class:`StatedForm` of ``forms`` (``FormError`` by feature name) at the
    program's points (``slices`` into the stacked points of
    :func:`~cmm_ros.core.measure.taskbatch.program_points`).

    The lobing is evaluated on the program's nominal features (part frame) at their
    nominal probing points, the stated phase replaced by 0 and pi/2.
    """
    from .form import FormError
    unknown = sorted(set(forms) - {f.name for f in program.features})
    if unknown:
        raise ValueError(f'stated form for {unknown[0]!r}: the program has no such feature')
    n = max(sl.stop for sl in slices.values())
    feature = np.full(n, -1, dtype=np.int64)
    c, s, sig = np.zeros(n), np.zeros(n), np.zeros(n)
    wp = program.nominal_workpiece()
    names = tuple(f.name for f in program.features if f.name in forms)
    for i, name in enumerate(names):
        form, sl = forms[name], slices[name]
        nominal = wp.feature(name)
        pts, _ = nominal.probe_points(program.feature(name).points)
        for phase, out in ((0.0, c), (0.5 * math.pi, s)):
            lob = FormError(form.lobing_amplitude, form.lobing_count, lobing_phase=phase)
            out[sl] = dataclasses.replace(nominal, form=lob).deviation(pts)
        feature[sl] = i
        sig[sl] = form.roughness_sigma
    return StatedForm(names, feature, c, s, sig)
