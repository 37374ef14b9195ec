"""Evaluating a measurement program: fits of its features, values of its characteristics.

:func:`evaluate` is the one evaluation of a measurement: the live path (ROS), the bag
path and ``cmm measure --simulate`` all call it with the tip-centre points of every
feature (:class:`~cmm_ros.core.measure.planning.Contacts`). A point whose search found
no surface is a NaN row of its feature's contacts: it is counted, the feature is fitted
from the points that touched, and it is refused (its characteristics are NaN, with the
reason) when fewer than its kind's minimum remain. Nominal values are the
characteristics of the nominal features, evaluated by the same code on exact,
noise-free points of the nominals (:func:`nominal_values`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..arrays import FloatArray
from .planning import Contacts, ideal_contacts
from .program import CharacteristicSpec, Program, ProgramError

__all__ = ['FeatureFit', 'CharacteristicLabel', 'CharacteristicResult', 'Measurement',
           'measure', 'evaluate', 'characteristic_value', 'characteristic_values',
           'fit_features', 'fit_kind', 'nominal_values']


@dataclass(frozen=True)
class FeatureFit:
    """One feature as measured.

    Attributes
    ----------
    name, kind : str
    fit : fit result of :mod:`cmm_ros.core.measure.features`, or None (refused)
    n_planned, n_found : int
        Points of the program, points that touched.
    error : str
        Why it was refused ('' when fitted).
    """

    name: str
    kind: str
    fit: Any
    n_planned: int
    n_found: int
    error: str = ''


@dataclass(frozen=True)
class CharacteristicLabel:
    """Which characteristic a result is of: the first fields of every per-characteristic
    result (evaluated value, task uncertainty, coverage count).

    Attributes
    ----------
    name, kind : str
        As in the program (:class:`~.program.CharacteristicSpec`).
    unit : str
        'm' or 'rad', by the kind (:func:`~.program.characteristic_unit`).
    """

    name: str
    kind: str
    unit: str


@dataclass(frozen=True)
class CharacteristicResult(CharacteristicLabel):
    """One evaluated characteristic (SI: m or rad), after its :class:`CharacteristicLabel`.

    Attributes
    ----------
    features : tuple of str
    nominal : float
        The characteristic of the nominal features.
    value : float
        As measured (NaN when a feature was refused; see ``note``).
    deviation : float
        ``value - nominal``.
    tolerance : (float, float) or None
    note : str
    """

    features: tuple[str, ...]
    nominal: float
    value: float
    deviation: float
    tolerance: tuple[float, float] | None = None
    note: str = ''

    def summary(self) -> dict[str, Any]:
        return {'name': self.name, 'kind': self.kind, 'unit': self.unit,
                'features': list(self.features), 'nominal': self.nominal,
                'value': self.value, 'deviation': self.deviation,
                'tolerance': None if self.tolerance is None else list(self.tolerance),
                'note': self.note}


@dataclass(frozen=True)
class Measurement:
    """Everything :func:`measure` computed.

    Attributes
    ----------
    results : list of CharacteristicResult
    fits : dict of FeatureFit by feature name
    part_frame : PartFrame or None
        The measured part frame of the program's alignment.
    not_found : int
        Points with no surface found over the program.
    """

    results: list[CharacteristicResult]
    fits: dict[str, FeatureFit]
    part_frame: Any = None
    not_found: int = 0
    nominal_fits: dict[str, Any] = field(default_factory=dict)


def fit_kind(kind: str, centres: Any, directions: Any, tip_radius: float,
             nominal: Mapping[str, Any]) -> Any:
    """The least-squares fit of one feature kind (single ``(n, 3)`` or batched ``(M, n, 3)``).

    The nominal's ``inner`` (cylinder) and ``axis`` (start of the cylinder fit) are used.
    """
    from . import features as F
    c, d, r = centres, directions, float(tip_radius)
    if kind == 'sphere':
        return F.fit_sphere(c, r, d)
    if kind == 'plane':
        return F.fit_plane(c, r, d)
    if kind == 'cylinder':
        inner = nominal.get('inner')
        return F.fit_cylinder(c, r, d, inner=None if inner is None else bool(inner),
                              axis=nominal.get('axis'))
    if kind == 'circle':
        return F.fit_circle(c, r, d)
    if kind == 'cone':
        return F.fit_cone(c, r, d)
    if kind == 'line':
        return F.fit_line(c, r, d)
    if kind == 'point':
        return F.fit_point(c, r, d)
    raise ProgramError(f'unknown feature kind {kind!r}')


def _fit(kind: str, contacts: Contacts, nominal: Mapping[str, Any]) -> Any:
    """The fit of a feature from its found tip-centre points."""
    ok = contacts.found
    return fit_kind(kind, contacts.centres[ok], contacts.directions[ok], contacts.tip_radius,
                    nominal)


def fit_features(program: Program, contacts: Mapping[str, Contacts]
                 ) -> dict[str, FeatureFit]:
    """Fit every feature of ``program`` from ``contacts`` (refused below its minimum).

    Raises
    ------
    ProgramError
        A feature of the program has no contacts, or contacts name an unknown feature.
    """
    from .fit_common import FitError
    unknown = sorted(set(contacts) - {f.name for f in program.features})
    if unknown:
        raise ProgramError(f'contacts for {unknown[0]!r}: the program has no such feature')
    out: dict[str, FeatureFit] = {}
    for spec in program.features:
        if spec.name not in contacts:
            raise ProgramError(f'no contacts for feature {spec.name!r}')
        con = contacts[spec.name]
        n_found = int(con.found.sum())
        if n_found < spec.min_points:
            out[spec.name] = FeatureFit(
                spec.name, spec.kind, None, spec.points, n_found,
                f'{n_found} of {con.centres.shape[0]} points touched, a {spec.kind} needs '
                f'{spec.min_points}')
            continue
        try:
            fit = _fit(spec.kind, con, spec.nominal)
        except FitError as exc:
            out[spec.name] = FeatureFit(spec.name, spec.kind, None, spec.points, n_found,
                                        str(exc))
            continue
        out[spec.name] = FeatureFit(spec.name, spec.kind, fit, spec.points, n_found)
    return out


def characteristic_value(spec: CharacteristicSpec, fits: Sequence[Any]) -> float:
    """The value of one characteristic from its features' fits (m or rad)."""
    from .characteristics import evaluate_characteristic
    if spec.is_form:
        return float(fits[0].form)
    return float(evaluate_characteristic(_KIND_OF.get(spec.kind, spec.kind), *fits,
                                         **_OPTIONS.get(spec.kind, {})))


#: Program kinds evaluated by another characteristics kind, and their options: a step is
#: the signed distance of the second plane from the first along the first's outward
#: normal (a height, not folded at 0).
_KIND_OF = {'step': 'distance'}
_OPTIONS: dict[str, dict[str, Any]] = {'step': {'signed': True}}


def characteristic_values(spec: CharacteristicSpec, fits: Sequence[Any], m: int) -> FloatArray:
    """(m,) values of one characteristic from batched fits (leading batch axis m)."""
    if spec.is_form:
        return np.asarray(fits[0].form, dtype=float).reshape(m)
    from .characteristics import evaluate_characteristic
    try:
        v = np.asarray(evaluate_characteristic(_KIND_OF.get(spec.kind, spec.kind), *fits,
                                               **_OPTIONS.get(spec.kind, {})), dtype=float)
        if v.shape == (m,):
            return v
    except (TypeError, ValueError, IndexError):
        pass
    return np.array([characteristic_value(spec, [_slice_fit(f, i) for f in fits])
                     for i in range(m)])


def _slice_fit(fit: Any, i: int) -> Any:
    """Element ``i`` of a batched fit result (a frozen dataclass)."""
    import dataclasses
    kw = {}
    for f in dataclasses.fields(fit):
        v = getattr(fit, f.name)
        if f.name in ('n', 'tip_radius') or v is None:
            kw[f.name] = v
            continue
        a = np.asarray(v)
        kw[f.name] = a[i].item() if a.ndim == 1 and f.name not in _VECTOR_FIELDS else a[i]
    return type(fit)(**kw)


#: Fit fields that are vectors even for a single fit (a batch of them is (m, 3) or (m, N)).
_VECTOR_FIELDS = ('position', 'point', 'direction', 'normal', 'plane_normal', 'centre', 'axis',
                  'residuals')



def nominal_values(program: Program) -> tuple[FloatArray, dict[str, Any]]:
    """(K,) nominal characteristic values (m or rad) and the nominal fits by feature."""
    con = ideal_contacts(program.nominal_workpiece(), program, 0.0)
    fits = fit_features(program, con)
    bad = [f for f in fits.values() if f.fit is None]
    if bad:
        raise ProgramError(f'program.features: nominal feature {bad[0].name!r} cannot be '
                           f'fitted from its own points: {bad[0].error}')
    vals = np.array([characteristic_value(c, [fits[n].fit for n in c.features])
                     for c in program.characteristics])
    for c, v in zip(program.characteristics, vals, strict=True):
        if c.is_form:
            continue
        if not math.isfinite(float(v)):
            raise ProgramError(f'characteristic {c.name!r}: no nominal value')
    return vals, {k: f.fit for k, f in fits.items()}


def measure(program: Program, contacts: Mapping[str, Contacts]) -> Measurement:
    """Fit every feature and evaluate every characteristic (see :func:`evaluate`)."""
    fits = fit_features(program, contacts)
    nominal, nominal_fits = nominal_values(program)
    results = []
    for c, nom in zip(program.characteristics, nominal, strict=True):
        refused = [fits[n] for n in c.features if fits[n].fit is None]
        if c.is_form:
            nom = 0.0  # a perfect nominal feature has no form deviation
        if refused:
            value = math.nan
            note = '; '.join(f'feature {f.name!r} refused: {f.error}' for f in refused)
        else:
            missing = [f for f in (fits[n] for n in c.features) if f.n_found < f.n_planned]
            note = '; '.join(f'{f.name}: {f.n_planned - f.n_found} of {f.n_planned} points '
                             'not found' for f in missing)
            try:
                value = characteristic_value(c, [fits[n].fit for n in c.features])
            except ValueError as exc:  # e.g. planes measured too far from parallel
                value = math.nan
                note = '; '.join(x for x in (note, str(exc)) if x)
        results.append(CharacteristicResult(c.name, c.kind, c.unit, c.features, float(nom),
                                            float(value), float(value - nom), c.tolerance,
                                            note))
    frame = None
    if program.alignment is not None:
        frame = _part_frame(program, fits, nominal_fits, contacts)
    not_found = sum(int((~contacts[f.name].found).sum()) for f in program.features)
    return Measurement(results, fits, frame, not_found, nominal_fits)


def evaluate(program: Program, contacts: Mapping[str, Contacts]) -> list[CharacteristicResult]:
    """Fit every feature from its tip-centre points and evaluate every characteristic.

    THE evaluation of a measurement: the live path, the bag path and ``cmm measure
    --simulate`` call it.

    Parameters
    ----------
    program : Program
    contacts : mapping of feature name -> Contacts
        Every feature of the program: tip-centre points (n, 3) m in cmm_frame (NaN
        rows where no surface was found), search directions (n, 3), tip radius (m).

    Returns
    -------
    list of CharacteristicResult
        In the program's order: nominal (of the nominal features), measured value and
        deviation (m or rad). A characteristic of a refused feature (fewer found points
        than its kind needs, or a degenerate set) is NaN with the reason in ``note``.
    """
    return measure(program, contacts).results


def _part_frame(program: Program, fits: Mapping[str, FeatureFit],
                nominal_fits: Mapping[str, Any],
                contacts: Mapping[str, Contacts] | None = None) -> Any:
    """The measured part frame of the program's alignment (None if a feature is refused).

    3-2-1: the primary plane's fit; the secondary line: a line feature's fit, or a
    plane feature's points fitted as a line in the primary plane (a side face probed
    along a row); the tertiary point: a point feature's fit, a sphere's or circle's
    centre, or a plane feature's compensated points' mean. Best fit: the rigid motion
    taking the nominal feature centres onto the measured ones.
    """
    from . import alignment as A
    from . import features as F
    al = program.alignment
    assert al is not None
    if al.kind == '321':
        assert al.plane is not None and al.line is not None and al.point is not None
        used = [fits[n] for n in (al.plane, al.line, al.point)]
        if any(f.fit is None for f in used):
            return None
        primary, line, point = (f.fit for f in used)
        if used[1].kind == 'plane':
            if contacts is None:
                return None
            con = contacts[al.line]
            ok = con.found
            line = F.fit_line(con.centres[ok], con.tip_radius, con.directions[ok],
                              plane=primary)
        if used[2].kind == 'plane':
            if contacts is None:
                return None
            con = contacts[al.point]
            ok = con.found
            point = F.fit_point(con.centres[ok], con.tip_radius, con.directions[ok])
        elif used[2].kind != 'point':
            point = _centre(point)
        return A.align_321(primary, line, point)
    names = [f.name for f in program.features if fits[f.name].fit is not None
             and _centre(fits[f.name].fit) is not None]
    if len(names) < 3:
        return None
    nom = np.array([_centre(nominal_fits[n]) for n in names])
    meas = np.array([_centre(fits[n].fit) for n in names])
    return A.best_fit_frame(nom, meas)


def _centre(fit: Any) -> FloatArray | None:
    for attr in ('centre', 'point', 'center'):
        v = getattr(fit, attr, None)
        if v is not None:
            return np.asarray(v, dtype=float).reshape(3)
    return None
