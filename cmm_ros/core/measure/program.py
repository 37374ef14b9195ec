"""Measurement programs: features to probe, characteristics to evaluate (pure numpy).

A program file (YAML, SI units, cmm_frame or the part frame of its alignment)::

    program:
      name: demo
      alignment: {kind: '321', plane: top, line: edge, point: corner}  # optional
      features:
        - {name: ball, kind: sphere, points: 9,
           nominal: {centre: [0.0, 0.0, 0.40], radius: 0.004}}
        - {name: top, kind: plane, points: 9,
           nominal: {point: [0.0, 0.02, 0.41], normal: [0, 0, -1], size: [0.01, 0.01]}}
        - {name: bore, kind: cylinder, points: 12,
           nominal: {point: [...], axis: [0, 0, 1], radius: 0.003, length: 0.004,
                     inner: true}}
      characteristics:
        - {name: ball_d, kind: diameter, of: ball, tolerance: [-2.0e-6, 2.0e-6]}
        - {name: ball_to_top, kind: distance, between: [ball, top]}

``nominal`` takes the keys of a workpiece feature of the same kind
(:mod:`cmm_ros.core.measure.workpiece`); the program's nominal features are built and
checked by that module, so a program and a workpiece describe a feature the same way.
``alignment``: absent = the nominals are in cmm_frame; ``{kind: '321', plane, line,
point}`` = the part frame of a 3-2-1 alignment on the named features (a plane, a line
feature, a point feature); ``{kind: best_fit}`` = the rigid frame that best maps the
nominal feature centres onto the measured ones. The nominals are given in the part
frame; :func:`~cmm_ros.core.measure.planning.plan` maps them into cmm_frame with a
known (or assumed) part frame.

This module holds the program and its validation; :mod:`.planning` the points to probe
(:func:`~cmm_ros.core.measure.planning.plan`) and the contacts they give, and
:mod:`.evaluation` the one evaluation of a measurement
(:func:`~cmm_ros.core.measure.evaluation.evaluate`; see there). Every public name of
both is importable from here too.

Characteristics (values in m or rad): ``diameter``, ``radius`` (sphere, cylinder,
circle), ``distance`` (between two features: centre-centre, centre-plane,
plane-plane; unsigned, so keep it away from 0), ``step`` (the signed distance of the
second plane from the first along the first's outward normal: a step height),
``angle``, ``perpendicularity``, ``parallelism`` (angles between two features'
directions, rad), ``form`` and its named forms ``flatness``, ``sphericity``,
``cylindricity``, ``roundness``, ``straightness`` (range of the fit's residuals, m).
Nominal values are the characteristics of the nominal features (evaluated by the same
code on exact, noise-free points of the nominals).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..yaml_io import read_yaml
from .fit_common import MIN_POINTS

__all__ = [
    'ProgramError',
    'FEATURE_KINDS',
    'CHARACTERISTIC_KINDS',
    'FORM_KINDS',
    'ORIENTATION_KINDS',
    'FeatureSpec',
    'CharacteristicSpec',
    'AlignmentSpec',
    'Program',
    'program_from_dict',
    'load_program',
    'characteristic_unit',
]


class ProgramError(ValueError):
    """A malformed measurement program; the message names the key path."""


#: Feature kinds a program can measure: those the fits know (the fewest points that define
#: each: :data:`~cmm_ros.core.measure.fit_common.MIN_POINTS`).
FEATURE_KINDS: tuple[str, ...] = tuple(MIN_POINTS)

#: Form characteristics: the range of the fit's residuals (m), with the kinds they apply to.
FORM_KINDS: dict[str, tuple[str, ...]] = {
    'form': FEATURE_KINDS, 'flatness': ('plane',), 'sphericity': ('sphere',),
    'cylindricity': ('cylinder',), 'roundness': ('circle',), 'straightness': ('line',)}
#: Size characteristics of one feature.
SIZE_KINDS: tuple[str, ...] = ('diameter', 'radius')
#: Characteristics between two features.
PAIR_KINDS: tuple[str, ...] = ('distance', 'step', 'angle', 'perpendicularity', 'parallelism')
CHARACTERISTIC_KINDS: tuple[str, ...] = SIZE_KINDS + PAIR_KINDS + tuple(FORM_KINDS)
#: Orientation characteristics (ISO 1101 zones, as angles): >= 0, nominal 0.
ORIENTATION_KINDS: tuple[str, ...] = ('perpendicularity', 'parallelism')
_SIZED = ('sphere', 'cylinder', 'circle')
_POINT_LIKE = ('sphere', 'circle', 'point')
_DIRECTED = ('plane', 'cylinder', 'line', 'cone', 'circle')
_ALIGNMENT_KINDS = ('321', 'best_fit')


def characteristic_unit(kind: str) -> str:
    """``'rad'`` for the angle characteristics, else ``'m'``."""
    return 'rad' if kind in ('angle', 'perpendicularity', 'parallelism') else 'm'


# ------------------------------------------------------------------- specification
@dataclass(frozen=True)
class FeatureSpec:
    """A feature of a program.

    Attributes
    ----------
    name, kind : str
    nominal : dict
        The nominal feature's keys (as a workpiece feature of ``kind``), SI units, in the
        part frame (cmm_frame without alignment).
    points : int
        Points to probe (>= :data:`MIN_POINTS` of the kind).
    """

    name: str
    kind: str
    nominal: Mapping[str, Any]
    points: int

    @property
    def min_points(self) -> int:
        return MIN_POINTS[self.kind]


@dataclass(frozen=True)
class CharacteristicSpec:
    """A characteristic: ``kind`` of feature ``features[0]`` (or between two).

    Attributes
    ----------
    name, kind : str
    features : tuple of str
        One feature (size, form) or two (distance, angles).
    tolerance : (float, float) or None
        Lower and upper limit of the deviation from nominal (m or rad); for form
        characteristics the limits of the value itself (usually ``[0, t]``).
    """

    name: str
    kind: str
    features: tuple[str, ...]
    tolerance: tuple[float, float] | None = None

    @property
    def unit(self) -> str:
        return characteristic_unit(self.kind)

    @property
    def is_form(self) -> bool:
        return self.kind in FORM_KINDS

    @property
    def one_sided(self) -> bool:
        """A zone value >= 0 whose nominal is 0 (form, perpendicularity, parallelism):
        biased by noise, its uncertainty one-sided (:mod:`cmm_ros.core.measure.taskmc`)."""
        return self.kind in FORM_KINDS or self.kind in ORIENTATION_KINDS


@dataclass(frozen=True)
class AlignmentSpec:
    """``kind`` '321' (``plane``, ``line``, ``point`` feature names) or 'best_fit'."""

    kind: str
    plane: str | None = None
    line: str | None = None
    point: str | None = None


@dataclass(frozen=True)
class Program:
    """A validated measurement program (see the module docstring)."""

    name: str
    features: tuple[FeatureSpec, ...]
    characteristics: tuple[CharacteristicSpec, ...]
    alignment: AlignmentSpec | None = None
    source: str = ''

    def feature(self, name: str) -> FeatureSpec:
        for f in self.features:
            if f.name == name:
                return f
        raise ProgramError(f'program {self.name!r} has no feature {name!r}')

    @property
    def n_points(self) -> int:
        """Points probed by the whole program."""
        return sum(f.points for f in self.features)

    def nominal_workpiece(self) -> Any:
        """The program's nominal features as a :class:`~cmm_ros.core.measure.workpiece.
        Workpiece` (part frame; perfect form)."""
        return _nominal_workpiece(self.name, self.features)


_PROGRAM_KEYS = {'name', 'alignment', 'features', 'characteristics'}
_FEATURE_KEYS = {'name', 'kind', 'nominal', 'points'}
_CHAR_KEYS = {'name', 'kind', 'of', 'between', 'tolerance'}
_ALIGN_KEYS = {'kind', 'plane', 'line', 'point'}
_NAME = re.compile(r'^[A-Za-z_][A-Za-z0-9_.-]{0,63}$')


def _mapping(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ProgramError(f'{where}: must be a mapping, got {type(value).__name__}')
    return value


def _keys(d: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(str(k) for k in d if k not in allowed)
    if unknown:
        raise ProgramError(f'{where}.{unknown[0]}: unknown key (allowed: '
                           f'{", ".join(sorted(allowed))})')


def _name(value: Any, where: str) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise ProgramError(f'{where}: must be a name (letters, digits, _ . -, starting with '
                           f'a letter or _), got {value!r}')
    return value


def _choice(value: Any, choices: Sequence[str], where: str) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ProgramError(f'{where}: must be one of {", ".join(choices)}, got {value!r}')
    return value


def _entry(raw: Any, allowed: set[str], where: str, seen: set[str], what: str
           ) -> tuple[Mapping[str, Any], str]:
    """A list entry (a mapping of ``allowed`` keys) and its name, new among ``seen``
    (added to it); ``what`` names the entry in the error."""
    d = _mapping(raw, where)
    _keys(d, allowed, where)
    name = _name(d.get('name'), f'{where}.name')
    if name in seen:
        raise ProgramError(f'{where}.name: duplicate {what} name {name!r}')
    seen.add(name)
    return d, name


def program_from_dict(doc: Any, *, source: str = '') -> Program:
    """Validate a parsed program document (``{'program': {...}}``).

    Raises
    ------
    ProgramError
        Naming the key path (``program.features[2].points: ...``).
    """
    top = _mapping(doc, 'program file')
    _keys(top, {'program'}, '')
    if 'program' not in top:
        raise ProgramError("program: missing (the file's top-level key)")
    body = _mapping(top['program'], 'program')
    _keys(body, _PROGRAM_KEYS, 'program')
    name = _name(body.get('name'), 'program.name')
    seen: set[str] = set()
    features = [_feature(raw, f'program.features[{i}]', seen) for i, raw in
                enumerate(_entries(body, 'features', 'a non-empty list of features'))]
    kinds = {f.name: f.kind for f in features}
    cseen: set[str] = set()
    chars = [_characteristic(raw, f'program.characteristics[{i}]', kinds, cseen) for i, raw
             in enumerate(_entries(body, 'characteristics', 'a non-empty list'))]
    alignment = None
    if body.get('alignment') is not None:
        alignment = _alignment(body['alignment'], kinds)
    prog = Program(name, tuple(features), tuple(chars), alignment, source)
    _nominal_workpiece(name, prog.features)  # the nominals are valid features
    return prog


def _entries(body: Mapping[str, Any], key: str, must: str) -> list[Any]:
    """``body[key]``, a non-empty list (else the error: ``program.key: must be must``)."""
    raw = body.get(key)
    if not isinstance(raw, list) or not raw:
        raise ProgramError(f'program.{key}: must be {must}')
    return raw


def _feature(raw: Any, where: str, seen: set[str]) -> FeatureSpec:
    d, fname = _entry(raw, _FEATURE_KEYS, where, seen, 'feature')
    kind = _choice(d.get('kind'), FEATURE_KINDS, f'{where}.kind')
    nominal = dict(_mapping(d.get('nominal'), f'{where}.nominal'))
    for bad in ('name', 'kind'):
        if bad in nominal:
            raise ProgramError(f'{where}.nominal.{bad}: given by the feature, not its '
                               'nominal')
    n = d.get('points')
    if isinstance(n, bool) or not isinstance(n, int):
        raise ProgramError(f'{where}.points: must be an integer, got {n!r}')
    if n < MIN_POINTS[kind]:
        raise ProgramError(f'{where}.points: a {kind} needs at least {MIN_POINTS[kind]} '
                           f'points, got {n}')
    if n > 10000:
        raise ProgramError(f'{where}.points: at most 10000 points per feature, got {n}')
    return FeatureSpec(fname, kind, nominal, n)


def _characteristic(raw: Any, where: str, kinds: Mapping[str, str], seen: set[str]
                    ) -> CharacteristicSpec:
    d, cname = _entry(raw, _CHAR_KEYS, where, seen, 'characteristic')
    kind = _choice(d.get('kind'), CHARACTERISTIC_KINDS, f'{where}.kind')
    if kind in PAIR_KINDS:
        if 'of' in d:
            raise ProgramError(f'{where}.of: a {kind} is between two features: use between')
        pair = d.get('between')
        if not (isinstance(pair, list) and len(pair) == 2):
            raise ProgramError(f'{where}.between: a {kind} needs a list of two feature names, '
                               f'got {pair!r}')
        names = tuple(_name(p, f'{where}.between[{j}]') for j, p in enumerate(pair))
        if names[0] == names[1]:
            raise ProgramError(f'{where}.between: two different features, got {names[0]!r} '
                               'twice')
        for j, nm in enumerate(names):
            if nm not in kinds:
                raise ProgramError(f'{where}.between[{j}]: no feature named {nm!r}')
        k0, k1 = kinds[names[0]], kinds[names[1]]
        if kind == 'step' and (k0, k1) != ('plane', 'plane'):
            raise ProgramError(f'{where}.between: a step is between two planes, got {k0} and '
                               f'{k1}')
        if kind in ('angle', 'perpendicularity', 'parallelism'):
            for j, kk in enumerate((k0, k1)):
                if kk not in _DIRECTED:
                    raise ProgramError(f'{where}.between[{j}]: a {kind} needs features with a '
                                       f'direction ({", ".join(_DIRECTED)}), got a {kk}')
        if kind == 'distance':
            for j, kk in enumerate((k0, k1)):
                if kk not in _POINT_LIKE + ('plane',):
                    raise ProgramError(f'{where}.between[{j}]: a distance is between centres '
                                       f'({", ".join(_POINT_LIKE)}) and planes, got a {kk}')
    else:
        if 'between' in d:
            raise ProgramError(f'{where}.between: a {kind} is of one feature: use of')
        of = _name(d.get('of'), f'{where}.of')
        if of not in kinds:
            raise ProgramError(f'{where}.of: no feature named {of!r}')
        fk = kinds[of]
        if kind in SIZE_KINDS and fk not in _SIZED:
            raise ProgramError(f'{where}.of: a {kind} needs a {", ".join(_SIZED)}, '
                               f'{of!r} is a {fk}')
        if kind in FORM_KINDS and fk not in FORM_KINDS[kind]:
            raise ProgramError(f'{where}.of: {kind} applies to a {" or ".join(FORM_KINDS[kind])}, '
                               f'{of!r} is a {fk}')
        names = (of,)
    tol = d.get('tolerance')
    tolerance = None
    if tol is not None:
        if not (isinstance(tol, list) and len(tol) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in tol)):
            raise ProgramError(f'{where}.tolerance: must be [lower, upper] in '
                               f'{characteristic_unit(kind)}, got {tol!r}')
        lo, hi = float(tol[0]), float(tol[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ProgramError(f'{where}.tolerance: need finite lower < upper, got {tol!r}')
        one_sided = kind in FORM_KINDS or kind in ORIENTATION_KINDS
        if one_sided and lo != 0:
            raise ProgramError(f'{where}.tolerance: a {kind} tolerance is [0, t] (its value '
                               f'is >= 0), got {tol!r}')
        if not one_sided and not lo <= 0.0 <= hi:
            raise ProgramError(f'{where}.tolerance: the limits of the deviation from nominal '
                               f'must hold 0, got {tol!r}')
        tolerance = (lo, hi)
    return CharacteristicSpec(cname, kind, names, tolerance)


def _alignment(raw: Any, kinds: Mapping[str, str]) -> AlignmentSpec:
    where = 'program.alignment'
    d = _mapping(raw, where)
    _keys(d, _ALIGN_KEYS, where)
    kind = d.get('kind')
    kind = str(kind) if isinstance(kind, (int, str)) and not isinstance(kind, bool) else kind
    kind = _choice(kind, _ALIGNMENT_KINDS, f'{where}.kind')
    if kind == 'best_fit':
        extra = sorted(k for k in ('plane', 'line', 'point') if k in d)
        if extra:
            raise ProgramError(f'{where}.{extra[0]}: a best_fit alignment uses every '
                               'feature centre, it names none')
        return AlignmentSpec(kind)
    need = {'plane': ('plane',), 'line': ('line', 'plane'),
            'point': ('point', 'sphere', 'circle', 'plane')}
    names: dict[str, str] = {}
    for role, allowed in need.items():
        nm = _name(d.get(role), f'{where}.{role}')
        if nm not in kinds:
            raise ProgramError(f'{where}.{role}: no feature named {nm!r}')
        if kinds[nm] not in allowed:
            raise ProgramError(f'{where}.{role}: needs a {" or ".join(allowed)}, {nm!r} is a '
                               f'{kinds[nm]}')
        names[role] = nm
    return AlignmentSpec(kind, names['plane'], names['line'], names['point'])


def load_program(path: str | Path) -> Program:
    """Read and validate a program file (YAML; see the module docstring).

    Raises
    ------
    ProgramError
        Unreadable file, bad YAML, or an invalid key (named by its path).
    """
    doc = read_yaml(path, 'program', ProgramError)
    return program_from_dict(doc, source=str(path))


_WP_PATH = re.compile(r'workpiece\.features\[(\d+)\]\.?')


def _nominal_workpiece(name: str, features: Sequence[FeatureSpec]) -> Any:
    """The nominal features as a Workpiece (WorkpieceError -> ProgramError, path mapped)."""
    from .workpiece import Workpiece
    from .wpcheck import WorkpieceError
    doc = {'workpiece': {'name': name, 'features': [
        {'name': f.name, 'kind': f.kind, **dict(f.nominal)} for f in features]}}
    try:
        return Workpiece.from_dict(doc)
    except WorkpieceError as exc:
        msg = _WP_PATH.sub(lambda m: f'program.features[{m.group(1)}].nominal.', str(exc))
        raise ProgramError(msg.replace('.nominal.:', '.nominal:')) from None
