"""Shared pieces of the feature fits: input checks, refusals, vector helpers, the batched
Gauss-Newton solver and the tip compensation of a radius.

The fits themselves are in :mod:`cmm_ros.core.measure.fit_linear` and
:mod:`cmm_ros.core.measure.fit_axial`; the conventions in
:mod:`cmm_ros.core.measure.features`. Pure numpy, never imports rclpy.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..arrays import FloatArray, as_float_array

#: minimum number of points per fit.
MIN_POINTS = {'point': 1, 'line': 2, 'plane': 3, 'circle': 3, 'sphere': 4, 'cylinder': 5,
              'cone': 6}

#: rms spread (m) at or below which the points are "in one spot".
SPOT_SPREAD = 1e-12
#: m: the largest coordinate accepted (SI units; keeps every square finite).
MAX_COORDINATE = 1e6
#: singular-value ratio at or below which points are collinear / coplanar.
DEGENERATE_RATIO = 1e-9
#: smallest |mean(direction . normal)| that decides the side of the material.
MIN_SIDE_COSINE = 0.1
#: Gauss-Newton: an element stops once its step (in units of the rms spread) is below.
_GN_TOL = 1e-12
_GN_MAX_ITER = 100


class FitError(ValueError):
    """A fit that cannot be made: too few points, a degenerate set, an unknown side."""


def _scalar(x: Any) -> Any:
    """0-d arrays to Python scalars, anything else unchanged."""
    a = np.asarray(x)
    if a.ndim == 0:
        return a.item()
    return a


def _where(bshape: tuple[int, ...], mask: Any) -> str:
    """`` (batch element (i, j))`` of the first True of ``mask``, '' for a single fit."""
    if not bshape:
        return ''
    idx = tuple(int(i) for i in np.argwhere(np.asarray(mask))[0])
    return f' (batch element {idx})'


def _refuse(mask: Any, bshape: tuple[int, ...], message: str) -> None:
    m = np.asarray(mask)
    if m.any():
        raise FitError(message + _where(bshape, m))


def _points(points: Any, what: str) -> FloatArray:
    p = as_float_array(points, f'{what}: points', FitError, show=False)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise FitError(f'{what}: points must have shape (..., N, 3), got {p.shape}')
    need = MIN_POINTS[what]
    if p.shape[-2] < need:
        raise FitError(f'{what}: needs at least {need} points, got {p.shape[-2]}')
    bad = np.argwhere(~np.isfinite(p))
    if bad.size:
        raise FitError(f'{what}: points{bad[0].tolist()} must be finite, '
                       f'got {p[tuple(bad[0])]!r}')
    far = np.argwhere(np.abs(p) > MAX_COORDINATE)
    if far.size:
        raise FitError(f'{what}: points{far[0].tolist()} = {p[tuple(far[0])]!r} m is beyond '
                       f'{MAX_COORDINATE:g} m: not a coordinate in metres')
    return p


def _tip(tip_radius: Any, what: str) -> float:
    try:
        r = float(tip_radius)
    except (TypeError, ValueError) as exc:
        shown = f'an array of shape {np.shape(tip_radius)}' if np.ndim(tip_radius) else \
            repr(tip_radius)
        raise FitError(f'{what}: tip_radius must be a number (m), got {shown}') from exc
    if not np.isfinite(r) or r < 0.0:
        raise FitError(f'{what}: tip_radius must be finite and >= 0 m, got {tip_radius!r}')
    return r


def _directions(directions: Any, p: FloatArray, what: str, required: bool,
                alternative: str = '') -> FloatArray | None:
    """Unit approach directions broadcast to ``p.shape``, or None."""
    if directions is None:
        if required:
            raise FitError(f'{what}: tip_radius > 0 needs the approach directions{alternative}'
                           ' to know on which side the material is')
        return None
    d = as_float_array(directions, f'{what}: directions', FitError, show=False)
    try:
        d = np.broadcast_to(d, p.shape)
    except ValueError as exc:
        raise FitError(f'{what}: directions must broadcast to the points\' shape {p.shape}, '
                       f'got {d.shape}') from exc
    bad = np.argwhere(~np.isfinite(d))
    if bad.size:
        raise FitError(f'{what}: directions{bad[0].tolist()} must be finite, '
                       f'got {d[tuple(bad[0])]!r}')
    big = np.max(np.abs(d), axis=-1)
    zero = np.argwhere(big < 1e-12)
    if zero.size:
        raise FitError(f'{what}: directions{zero[0].tolist()} is zero, an approach direction '
                       'must be a unit vector')
    d = d / big[..., None]            # scaled first: no overflow in the squares
    return np.asarray(d / _norm(d)[..., None])


def _inputs(points: Any, tip_radius: Any, directions: Any, what: str, *, round_: bool = False,
            inner: bool | None = None) -> tuple[FloatArray, float, FloatArray | None]:
    """Checked points, tip radius and unit directions (None when not given) of one fit.

    The directions are required when ``tip_radius > 0``, except for a round feature
    (``round_``) whose side is given by ``inner``."""
    p = _points(points, what)
    r = _tip(tip_radius, what)
    if round_:
        return p, r, _directions(directions, p, what, r > 0.0 and inner is None, ' (or inner=)')
    return p, r, _directions(directions, p, what, r > 0.0)


def _dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(np.einsum('...i,...i->...', a, b))


def _norm(v: FloatArray) -> FloatArray:
    """Euclidean norm over the last axis (einsum: fast for a short last axis)."""
    return np.asarray(np.sqrt(_dot(v, v)))


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / _norm(v)[..., None])


def _orient_default(v: FloatArray) -> FloatArray:
    """Flip each vector (..., 3) so it points towards -z (ties: +x, then +y)."""
    key = -v[..., 2]
    key = np.where(np.abs(key) > 1e-12, key, v[..., 0])
    key = np.where(np.abs(key) > 1e-12, key, v[..., 1])
    return np.asarray(np.where((key < 0.0)[..., None], -v, v))


def _side(cosines: FloatArray, bshape: tuple[int, ...], what: str) -> FloatArray:
    """Mean of ``cosines (..., N)``, refused where too close to 0 to decide a side."""
    m = np.asarray(cosines.mean(axis=-1))
    _refuse(np.abs(m) < MIN_SIDE_COSINE, bshape,
            f'{what}: the approach directions are (on average) tangential to the surface '
            f'(|mean cosine| < {MIN_SIDE_COSINE}): cannot tell on which side the material is')
    return m


def _spread(y: FloatArray) -> FloatArray:
    """rms distance (..., ) of centred points ``y (..., N, k)`` from their centroid."""
    return np.asarray(np.sqrt(np.mean(_dot(y, y), axis=-1)))


def _check_spot(y: FloatArray, bshape: tuple[int, ...], what: str,
                p: FloatArray | None = None) -> FloatArray:
    """rms spread (...,) of centred ``y``; refused at or below SPOT_SPREAD (or the rounding
    floor of the coordinates ``p``)."""
    s = _spread(y)
    limit: Any = SPOT_SPREAD
    if p is not None:
        limit = np.maximum(SPOT_SPREAD, 1e3 * np.finfo(float).eps
                           * np.max(np.abs(p), axis=(-2, -1)))
    _refuse(s <= limit, bshape,
            f'{what}: all points are in one spot (rms spread <= {SPOT_SPREAD:g} m)')
    return s


def _flat(sv: FloatArray, k: int, p: FloatArray) -> FloatArray:
    """Singular value ``k`` of the centred points negligible: at most DEGENERATE_RATIO of
    the largest, or at the rounding floor of the coordinates (``p (..., N, dim)``)."""
    floor = 1e3 * np.finfo(float).eps * np.sqrt(p.shape[-2]) * np.max(np.abs(p), axis=(-2, -1))
    return np.asarray(sv[..., k] <= np.maximum(DEGENERATE_RATIO * sv[..., 0], floor))


def _singular_values(y: FloatArray) -> tuple[FloatArray, FloatArray]:
    _, s, vt = np.linalg.svd(y, full_matrices=False)
    return np.asarray(s), np.asarray(vt)


def _basis(normal: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors (..., 3) completing ``normal`` to a right-handed frame."""
    ex = np.array([1.0, 0.0, 0.0])
    ey = np.array([0.0, 1.0, 0.0])
    a = np.where((np.abs(normal[..., 0]) < 0.9)[..., None], ex, ey)
    u = _unit(a - _dot(a, normal)[..., None] * normal)
    v = np.cross(normal, u)
    return u, np.asarray(v)


def _gauss_newton(x: FloatArray, residual_jacobian: Callable[[FloatArray],
                  tuple[FloatArray, FloatArray]], bshape: tuple[int, ...],
                  what: str) -> FloatArray:
    """Batched Gauss-Newton: ``x (..., P)``; ``residual_jacobian(x) -> (e (..., N),
    J (..., N, P))``. Each batch element stops once its own step is below ``_GN_TOL``."""
    active = np.ones(x.shape[:-1], dtype=bool)
    for _ in range(_GN_MAX_ITER):
        e, jac = residual_jacobian(x)
        jt = np.swapaxes(jac, -1, -2)
        try:
            step = -np.linalg.solve(jt @ jac, (jt @ e[..., None]))[..., 0]
        except np.linalg.LinAlgError as exc:
            raise FitError(f'{what}: singular normal equations: the points do not determine '
                           'the feature') from exc
        _refuse(~np.isfinite(step).all(axis=-1) & active, bshape,
                f'{what}: the Gauss-Newton step is not finite: degenerate points')
        x = np.where(active[..., None], x + step, x)
        active &= ~(np.max(np.abs(step), axis=-1) <= _GN_TOL * (1.0 + np.max(np.abs(x),
                                                                            axis=-1)))
        if not active.any():
            return x
    raise FitError(f'{what}: no convergence in {_GN_MAX_ITER} Gauss-Newton iterations'
                   + _where(bshape, active))


def _radial_side(inner: bool | None, d: FloatArray | None, radial: FloatArray,
                 bshape: tuple[int, ...], what: str) -> FloatArray:
    """Inner flags (bshape) from ``inner`` or from the directions' radial cosines.

    ``radial (..., N, 3)`` unit vectors from the centre/axis out to each point."""
    if inner is not None:
        return np.broadcast_to(np.asarray(bool(inner)), bshape)
    if d is None:   # tip_radius == 0 (else _directions refused): no compensation needed
        return np.zeros(bshape, dtype=bool)
    return np.asarray(_side(_dot(d, radial), bshape, what) > 0.0)


def _compensate_radius(r_tc: FloatArray, inner: FloatArray, r: float,
                       bshape: tuple[int, ...], what: str, per: Any = 1.0) -> FloatArray:
    """Material radius from the tip-centre radius: ``r_tc -+ r * per`` (outer/inner)."""
    radius = np.where(inner, r_tc + r * per, r_tc - r * per)
    _refuse(radius <= 0.0, bshape,
            f'{what}: the compensated (material) radius is <= 0: the tip radius {r:g} m is '
            'not smaller than the fitted tip-centre radius of an outer feature')
    return np.asarray(radius)


def _round_material(inner: bool | None, d: FloatArray | None, radial: FloatArray,
                    dist: FloatArray, r_tc: FloatArray, r: float, bshape: tuple[int, ...],
                    what: str, per: Any = 1.0) -> dict[str, Any]:
    """The fields a round result shares (``radius``, ``inner``, ``residuals``, ``form``,
    ``n``, ``tip_radius``): the inner flags (bshape), material radius and residuals
    (..., N) of a round feature.

    ``dist (..., N)``: the tip-centre points' deviations from the fitted tip-centre
    surface (+ away from the centre/axis); ``r_tc``: its radius. The residuals are
    + outside the material (``-dist`` for an inner feature)."""
    inn = _radial_side(inner, d, radial, bshape, what)
    radius = _compensate_radius(r_tc, inn, r, bshape, what, per=per)
    res = np.asarray(np.where(inn[..., None], -dist, dist))
    return {'radius': _scalar(radius), 'inner': _scalar(inn), 'residuals': res,
            'form': _form(res), 'n': res.shape[-1], 'tip_radius': r}


def _form(res: FloatArray) -> Any:
    """``max - min`` of the residuals (..., N): a float, or a batch-shaped array."""
    return _scalar(res.max(axis=-1) - res.min(axis=-1))
