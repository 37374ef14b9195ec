"""Characteristics derived from feature fits: sizes, locations, distances, angles.

Every function takes fits of :mod:`cmm_ros.core.measure.features` (single or batched:
the values broadcast over the fits' leading batch shape) and returns m or rad, a
``float`` for single fits and an array of the batch shape for batched ones.

Conventions
-----------
- centre of a feature: the point's position, a sphere's or circle's centre, the axis
  point of a cylinder or cone (the foot of its points' centroid);
- direction of a feature, for angles: a plane by its normal ("plane-like"); a line,
  the axis of a cylinder, cone or circle ("line-like");
- ``angle(a, b)`` is the geometric angle between the two elements in [0, pi/2]:
  between two lines, between two planes (the dihedral angle), or between a line and a
  plane (90 deg for a line along the plane's normal);
- ``perpendicularity = pi/2 - angle`` and ``parallelism = angle``, both as angles (rad),
  for any combination of line- and plane-like elements;
- ``position``: ``2 |c - nominal|`` (the ISO 1101 position value, the diameter of the
  zone about the nominal centre), 3-D, or in a plane (the deviation along the plane's
  normal removed);
- ``frame=`` (a :class:`~cmm_ros.core.measure.alignment.PartFrame`) expresses centres
  in part coordinates (``centre_x`` etc., ``position``: the nominal is then a part
  coordinate).

:data:`CHARACTERISTIC_KINDS` maps each kind name to what it takes and its function;
:func:`evaluate_characteristic` is the one entry point of a measuring program.

Pure numpy, never imports rclpy.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from ..arrays import FloatArray, as_float_array
from .alignment import PartFrame
from .fit_results import CircleFit, ConeFit, CylinderFit, LineFit, PlaneFit, PointFit, SphereFit

__all__ = ['CharacteristicError', 'CharacteristicKind', 'CHARACTERISTIC_KINDS',
           'evaluate_characteristic', 'diameter', 'radius', 'centre', 'centre_coordinate',
           'distance', 'angle', 'perpendicularity', 'parallelism', 'position', 'form',
           'cone_angle', 'MAX_PARALLEL_ANGLE']

#: rad: planes further from parallel than this have no plane-plane distance.
MAX_PARALLEL_ANGLE = np.radians(1.0)

_POINT_LIKE = (PointFit, SphereFit, CircleFit)
_CENTRED = (PointFit, SphereFit, CircleFit, CylinderFit, ConeFit)
_ROUND = (SphereFit, CircleFit, CylinderFit)
_LINE_LIKE = (LineFit, CylinderFit, ConeFit, CircleFit)


class CharacteristicError(ValueError):
    """A characteristic that cannot be evaluated from the given fits or options."""


class CharacteristicKind(NamedTuple):
    """One registry entry: what the kind takes (for messages) and its function."""

    takes: str
    function: Callable[..., Any]


def _label(fit: Any) -> str:
    kind = getattr(fit, 'kind', None)
    return f'a {kind}' if isinstance(kind, str) else f'a {type(fit).__name__}'


def _what(kind: str, fits: tuple[Any, ...]) -> str:
    if len(fits) == 1:
        return f'{kind} of {_label(fits[0])}'
    if len(fits) == 2:
        return f'{kind} between {_label(fits[0])} and {_label(fits[1])}'
    return f'{kind} of {len(fits)} features' if fits else f'{kind} of no feature'


def _refuse(kind: str, fits: tuple[Any, ...], needs: str) -> CharacteristicError:
    return CharacteristicError(f'{_what(kind, fits)}: needs {needs}')


def _out(x: Any) -> Any:
    a = np.asarray(x, dtype=float)
    return a.item() if a.ndim == 0 else a


def _dot(a: Any, b: Any) -> FloatArray:
    return np.asarray(np.einsum('...i,...i->...', a, b))


# ------------------------------------------------------------------------- sizes
def diameter(fit: Any) -> Any:
    """Diameter (m) of a sphere, circle or cylinder: ``2 * radius``."""
    if not isinstance(fit, _ROUND):
        raise _refuse('diameter', (fit,), 'one sphere, circle or cylinder')
    return _out(2.0 * np.asarray(fit.radius))


def radius(fit: Any) -> Any:
    """Radius (m) of a sphere, circle or cylinder, or a cone's radius at its point."""
    if not isinstance(fit, (*_ROUND, ConeFit)):
        raise _refuse('radius', (fit,), 'one sphere, circle, cylinder or cone')
    return _out(fit.radius)


def cone_angle(fit: Any) -> Any:
    """Included angle (rad) of a cone: ``2 * half_angle``."""
    if not isinstance(fit, ConeFit):
        raise _refuse('cone_angle', (fit,), 'one cone')
    return _out(2.0 * np.asarray(fit.half_angle))


_ANY_FIT: tuple[Any, ...] = (PointFit, LineFit, PlaneFit, CircleFit, SphereFit, CylinderFit,
                             ConeFit)
_FORM_OF: dict[str, tuple[Any, ...]] = {
    'flatness': (PlaneFit,), 'straightness': (LineFit,), 'roundness': (CircleFit,),
    'sphericity': (SphereFit,), 'cylindricity': (CylinderFit,), 'conicity': (ConeFit,)}


def form(fit: Any, *, kind: str = 'form') -> Any:
    """The fit's form (m): residual max - min (see each fit's ``form``).

    ``kind`` names the expected one ('flatness' needs a plane, 'roundness' a circle,
    'sphericity' a sphere, 'cylindricity' a cylinder, 'conicity' a cone, 'straightness'
    a line); 'form' takes any fit.
    """
    allowed = _FORM_OF.get(kind, _ANY_FIT)
    value = getattr(fit, 'form', None)
    if not isinstance(fit, allowed) or value is None:
        names = ' or '.join(c.kind for c in allowed)
        raise _refuse(kind, (fit,), f'one {names}')
    return _out(value)


# ------------------------------------------------------------------------- locations
def centre(fit: Any, frame: PartFrame | None = None) -> FloatArray:
    """Centre (..., 3) m of a point, sphere, circle, cylinder or cone (see the module
    conventions), in cmm_frame or, with ``frame``, in part coordinates."""
    if isinstance(fit, PointFit):
        c = fit.position
    elif isinstance(fit, (SphereFit, CircleFit)):
        c = fit.centre
    elif isinstance(fit, (CylinderFit, ConeFit)):
        c = fit.point
    else:
        raise _refuse('centre', (fit,), 'one point, sphere, circle, cylinder or cone')
    c = np.asarray(c, dtype=float)
    return c if frame is None else frame.to_part(c)


def centre_coordinate(fit: Any, axis: int | str, frame: PartFrame | None = None) -> Any:
    """One coordinate (m) of :func:`centre`: ``axis`` 0/1/2 or 'x'/'y'/'z'."""
    index = {'x': 0, 'y': 1, 'z': 2, 0: 0, 1: 1, 2: 2}.get(axis)
    if index is None:
        raise CharacteristicError(f'centre coordinate: axis must be x, y or z, got {axis!r}')
    return _out(centre(fit, frame)[..., index])


def position(fit: Any, plane: PlaneFit | None = None, *, nominal: Any,
             frame: PartFrame | None = None, normal: Any = None) -> Any:
    """ISO position value (m): ``2 |c - nominal|``, 3-D or in a plane.

    Parameters
    ----------
    fit : PointFit, SphereFit, CircleFit, CylinderFit or ConeFit
    plane : PlaneFit or None
        The deviation along its normal is ignored (position in that plane).
    nominal : (3,) array_like, m
        Nominal centre, in part coordinates when ``frame`` is given, else cmm_frame.
    frame : PartFrame or None
    normal : (3,) array_like or None
        Instead of ``plane``: the direction whose deviation is ignored (same frame as
        ``nominal``), e.g. a bore's nominal axis.
    """
    if not isinstance(fit, _CENTRED) or (plane is not None
                                         and not isinstance(plane, PlaneFit)):
        raise _refuse('position', (fit,) if plane is None else (fit, plane),
                      'one point, sphere, circle, cylinder or cone (and optionally a plane)')
    nom = as_float_array(nominal, 'position: nominal', CharacteristicError)
    if nom.shape[-1:] != (3,) or not np.all(np.isfinite(nom)):
        raise CharacteristicError(f'position: nominal must be a finite (3,) point, got {nominal!r}')
    delta = centre(fit, frame) - nom
    if plane is not None and normal is not None:
        raise CharacteristicError('position: give a plane or a normal, not both')
    n = None
    if plane is not None:
        n = np.asarray(plane.normal, dtype=float)
        if frame is not None:
            n = frame.vectors_to_part(n)
    elif normal is not None:
        n = as_float_array(normal, 'position: normal', CharacteristicError)
        norm = float(np.linalg.norm(n)) if n.shape == (3,) else 0.0
        if n.shape != (3,) or not np.isfinite(norm) or norm < 1e-12:
            raise CharacteristicError(f'position: normal must be a non-zero (3,) vector, '
                                      f'got {normal!r}')
        n = n / norm
    if n is not None:
        delta = delta - _dot(delta, n)[..., None] * n
    return _out(2.0 * np.linalg.norm(delta, axis=-1))


# ------------------------------------------------------------------------- distances
def distance(a: Any, b: Any, *, signed: bool = False,
             max_angle: float = MAX_PARALLEL_ANGLE) -> Any:
    """Distance (m) between two features.

    - point-like (point, sphere, circle: their centres) to point-like: ``|c_a - c_b|``;
    - point-like to plane (either order): the distance of the centre from the plane,
      signed (+ on the plane's outward side) with ``signed=True``;
    - plane to plane: the distance of ``b``'s centroid point from plane ``a`` (signed:
      along ``a``'s outward normal); refused when the planes make more than
      ``max_angle`` (rad, default 1 deg): non-parallel planes have no distance.
    """
    def fold(x: FloatArray) -> Any:
        return _out(x if signed else np.abs(x))

    if isinstance(a, _POINT_LIKE) and isinstance(b, _POINT_LIKE):
        return _out(np.linalg.norm(centre(a) - centre(b), axis=-1))
    if isinstance(a, _POINT_LIKE) and isinstance(b, PlaneFit):
        return fold(_dot(b.normal, centre(a) - b.point))
    if isinstance(a, PlaneFit) and isinstance(b, _POINT_LIKE):
        return fold(_dot(a.normal, centre(b) - a.point))
    if isinstance(a, PlaneFit) and isinstance(b, PlaneFit):
        tilt = np.asarray(_undirected_angle(a.normal, b.normal))
        if np.any(tilt > max_angle):
            raise CharacteristicError(
                f'distance between a plane and a plane: the planes are not parallel (angle '
                f'{float(np.max(tilt)):.3g} rad > max_angle {max_angle:.3g} rad): a distance '
                'between them is not defined')
        return fold(_dot(a.normal, b.point - a.point))
    raise _refuse('distance', (a, b), 'two of point/sphere/circle (centre to centre), one '
                  'of those and a plane, or two (parallel) planes')


# ------------------------------------------------------------------------- angles
def _direction(fit: Any) -> tuple[FloatArray, bool] | None:
    """(unit direction (..., 3), is_plane) of a line- or plane-like fit, else None."""
    if isinstance(fit, PlaneFit):
        return np.asarray(fit.normal, dtype=float), True
    if isinstance(fit, LineFit):
        return np.asarray(fit.direction, dtype=float), False
    if isinstance(fit, (CylinderFit, ConeFit)):
        return np.asarray(fit.axis, dtype=float), False
    if isinstance(fit, CircleFit):
        return np.asarray(fit.normal, dtype=float), False
    return None


def _undirected_angle(u: Any, v: Any) -> FloatArray:
    """Angle in [0, pi/2] between the lines along ``u`` and ``v`` (..., 3)."""
    cross = np.linalg.norm(np.cross(u, v), axis=-1)
    return np.asarray(np.arctan2(cross, np.abs(_dot(u, v))))


def _element_angle(kind: str, a: Any, b: Any) -> FloatArray:
    da, db = _direction(a), _direction(b)
    if da is None or db is None:
        raise _refuse(kind, (a, b), 'two lines, planes or axes (line, plane, cylinder, '
                      'cone, circle)')
    theta = _undirected_angle(da[0], db[0])
    return theta if da[1] == db[1] else np.asarray(np.pi / 2 - theta)


def angle(a: Any, b: Any) -> Any:
    """Angle (rad, [0, pi/2]) between two lines, two planes, or a line and a plane."""
    return _out(_element_angle('angle', a, b))


def perpendicularity(a: Any, datum: Any) -> Any:
    """Deviation (rad) of ``a`` from perpendicular to ``datum``: ``pi/2 - angle``."""
    return _out(np.pi / 2 - _element_angle('perpendicularity', a, datum))


def parallelism(a: Any, datum: Any) -> Any:
    """Deviation (rad) of ``a`` from parallel to ``datum``: the angle between them."""
    return _out(_element_angle('parallelism', a, datum))


# ------------------------------------------------------------------------- registry
def _one(kind: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def call(*fits: Any, **options: Any) -> Any:
        if len(fits) != 1:
            raise _refuse(kind, fits, CHARACTERISTIC_KINDS[kind].takes)
        return fn(fits[0], **options)
    call.__signature__ = inspect.signature(fn)      # type: ignore[attr-defined]
    return call


def _two(kind: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def call(*fits: Any, **options: Any) -> Any:
        if len(fits) != 2:
            raise _refuse(kind, fits, CHARACTERISTIC_KINDS[kind].takes)
        return fn(*fits, **options)
    call.__signature__ = inspect.signature(fn)      # type: ignore[attr-defined]
    return call


def _coordinate(axis: str) -> Callable[..., Any]:
    def fn(fit: Any, frame: PartFrame | None = None) -> Any:
        return centre_coordinate(fit, axis, frame)
    return fn


def _named_form(kind: str) -> Callable[..., Any]:
    def fn(fit: Any) -> Any:
        return form(fit, kind=kind)
    return fn


def _position(*fits: Any, nominal: Any = None, frame: PartFrame | None = None,
              normal: Any = None) -> Any:
    if len(fits) not in (1, 2):
        raise _refuse('position', fits, CHARACTERISTIC_KINDS['position'].takes)
    if nominal is None:
        raise CharacteristicError('position: needs the option nominal= (3,) m, the nominal '
                                  'centre')
    return position(*fits, nominal=nominal, frame=frame, normal=normal)


_CENTRED_TEXT = 'one point, sphere, circle, cylinder or cone'
#: kind name -> (what it takes, function(*fits, **options) -> float or batch array).
CHARACTERISTIC_KINDS: dict[str, CharacteristicKind] = {
    'diameter': CharacteristicKind('one sphere, circle or cylinder',
                                   _one('diameter', diameter)),
    'radius': CharacteristicKind('one sphere, circle, cylinder or cone',
                                 _one('radius', radius)),
    'centre_x': CharacteristicKind(_CENTRED_TEXT, _one('centre_x', _coordinate('x'))),
    'centre_y': CharacteristicKind(_CENTRED_TEXT, _one('centre_y', _coordinate('y'))),
    'centre_z': CharacteristicKind(_CENTRED_TEXT, _one('centre_z', _coordinate('z'))),
    'position': CharacteristicKind(_CENTRED_TEXT + ' (and optionally a plane); option '
                                   'nominal=', _position),
    'distance': CharacteristicKind('two of point/sphere/circle (centre to centre), one of '
                                   'those and a plane, or two (parallel) planes',
                                   _two('distance', distance)),
    'angle': CharacteristicKind('two lines, planes or axes', _two('angle', angle)),
    'perpendicularity': CharacteristicKind('two lines, planes or axes (feature, datum)',
                                           _two('perpendicularity', perpendicularity)),
    'parallelism': CharacteristicKind('two lines, planes or axes (feature, datum)',
                                      _two('parallelism', parallelism)),
    'cone_angle': CharacteristicKind('one cone', _one('cone_angle', cone_angle)),
    'form': CharacteristicKind('one fit of any kind', _one('form', _named_form('form'))),
    **{kind: CharacteristicKind(f'one {classes[0].kind}', _one(kind, _named_form(kind)))
       for kind, classes in _FORM_OF.items()},
}


def evaluate_characteristic(kind: str, *fits: Any, **options: Any) -> Any:
    """Evaluate one characteristic of the fits (m or rad).

    Parameters
    ----------
    kind : str
        A key of :data:`CHARACTERISTIC_KINDS`.
    *fits : feature fits
        What the kind takes (``CHARACTERISTIC_KINDS[kind].takes``), in order
        (feature first, datum second for perpendicularity / parallelism).
    **options
        The kind's options: ``frame`` (centre_*, position), ``nominal``, ``normal``
        (position), ``signed``, ``max_angle`` (distance).

    Returns
    -------
    float, or an array of the fits' batch shape for batched fits.

    Raises
    ------
    CharacteristicError (a ValueError)
        Unknown kind or option, or a wrong combination of features.
    """
    entry = CHARACTERISTIC_KINDS.get(kind)
    if entry is None:
        raise CharacteristicError(f'unknown characteristic kind {kind!r}; known: '
                                  f'{", ".join(sorted(CHARACTERISTIC_KINDS))}')
    params = inspect.signature(entry.function).parameters
    allowed = sorted(n for n, p in params.items()
                     if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default
                     is not p.empty)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise CharacteristicError(f'{kind}: unknown option(s) {", ".join(unknown)}; '
                                  f'allowed: {", ".join(allowed) or "none"}')
    return entry.function(*fits, **options)
