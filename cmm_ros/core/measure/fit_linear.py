"""Closed-form and linear-start fits: point, plane, line, circle, sphere (batched).

Conventions in :mod:`cmm_ros.core.measure.features`. Pure numpy, never imports rclpy.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..arrays import FloatArray
from .fit_common import (
    MIN_SIDE_COSINE,
    FitError,
    _basis,
    _check_spot,
    _dot,
    _flat,
    _form,
    _gauss_newton,
    _inputs,
    _norm,
    _orient_default,
    _refuse,
    _round_material,
    _scalar,
    _side,
    _singular_values,
    _spread,
    _unit,
)
from .fit_results import CircleFit, LineFit, PlaneFit, PointFit, SphereFit


# ------------------------------------------------------------------------- point
def fit_point(points: Any, tip_radius: float = 0.0, directions: Any = None) -> PointFit:
    """Mean of the tip-compensated points.

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 1
        Tip-centre points.
    tip_radius : float, m
    directions : (..., N, 3) array_like or None
        Approach directions into the material; needed when ``tip_radius > 0``
        (each point is compensated by ``tip_radius * direction``).

    Returns
    -------
    PointFit
    """
    what = 'point'
    p, r, d = _inputs(points, tip_radius, directions, what)
    x = p if d is None else p + r * d
    pos = x.mean(axis=-2)
    res = _norm(x - pos[..., None, :])
    return PointFit(position=pos, residuals=res, form=_scalar(2.0 * res.max(axis=-1)),
                    n=p.shape[-2], tip_radius=r)


# ------------------------------------------------------------------------- plane
def _plane_core(p: FloatArray, d: FloatArray | None, bshape: tuple[int, ...],
                what: str) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centroid (..., 3), oriented unit normal (..., 3), signed distances (..., N)."""
    c = p.mean(axis=-2)
    y = p - c[..., None, :]
    _check_spot(y, bshape, what, p)
    s, vt = _singular_values(y)
    _refuse(_flat(s, 1, p), bshape,
            f'{what}: the points are collinear: they do not determine a plane')
    normal = vt[..., 2, :]
    if d is None:
        normal = _orient_default(normal)
    else:
        side = _side(_dot(d, normal[..., None, :]), bshape, what)
        normal = np.where((side > 0.0)[..., None], -normal, normal)
    return c, np.asarray(normal), _dot(y, normal[..., None, :])


def fit_plane(points: Any, tip_radius: float = 0.0, directions: Any = None) -> PlaneFit:
    """Least-squares plane (orthogonal distances), tip-compensated.

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 3, not collinear
        Tip-centre points.
    tip_radius : float, m
    directions : (..., N, 3) array_like or None
        Approach directions into the material; they orient the normal out of the
        material. Needed when ``tip_radius > 0``.

    Returns
    -------
    PlaneFit
        ``point`` = centroid moved by ``tip_radius`` against the outward normal.
    """
    what = 'plane'
    p, r, d = _inputs(points, tip_radius, directions, what)
    bshape = p.shape[:-2]
    c, normal, dist = _plane_core(p, d, bshape, what)
    return PlaneFit(point=np.asarray(c - r * normal), normal=normal, residuals=dist,
                    form=_form(dist), n=p.shape[-2],
                    tip_radius=r)


# ------------------------------------------------------------------------- line
def fit_line(points: Any, tip_radius: float = 0.0, directions: Any = None, *,
             plane: PlaneFit | None = None) -> LineFit:
    """Least-squares straight line, in space or in a plane (3-2-1 secondary datum).

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 2, not all in one spot
        Tip-centre points.
    tip_radius : float, m
    directions : (..., N, 3) array_like or None
        Approach directions into the material. They give the line's outward
        ``normal`` (the component of their mean perpendicular to the line, reversed)
        and the compensation (``tip_radius`` along ``-normal``). Needed when
        ``tip_radius > 0``.
    plane : PlaneFit or None
        Fit in this plane (batch shape broadcasting with the points'): the points are
        projected into it and the line lies in it; ``normal`` is then in the plane.

    Returns
    -------
    LineFit
    """
    what = 'line'
    p, r, d = _inputs(points, tip_radius, directions, what)
    pn = None
    if plane is not None:
        p, d, pn, pp = _in_plane(p, d, plane, what)
        p = p - _dot(p - pp[..., None, :], pn[..., None, :])[..., None] * pn[..., None, :]
    bshape = p.shape[:-2]
    c = p.mean(axis=-2)
    y = p - c[..., None, :]
    _check_spot(y, bshape, what, p)
    _, vt = _singular_values(y)
    u = vt[..., 0, :]
    if pn is not None:
        u = _unit(u - _dot(u, pn)[..., None] * pn)
    chord = p[..., -1, :] - p[..., 0, :]
    sign = _dot(chord, u)
    # a closed or back-and-forth path (first ~ last point): the default orientation
    sign = np.where(np.abs(sign) > 1e-9 * _spread(y), sign, _dot(_orient_default(u), u))
    u = np.asarray(np.where((sign < 0.0)[..., None], -u, u))
    along = _dot(y, u[..., None, :])
    perp = y - along[..., None] * u[..., None, :]
    normal: FloatArray | None
    if pn is not None:
        normal = np.asarray(np.cross(pn, u))
    elif d is not None:
        w = d.mean(axis=-2)
        w = w - _dot(w, u)[..., None] * u
        wn = _norm(w)
        _refuse(wn < MIN_SIDE_COSINE, bshape,
                f'{what}: the approach directions are (on average) along the line: cannot '
                'tell on which side the material is')
        normal = np.asarray(-w / wn[..., None])
    else:
        normal = None
    if normal is None:
        res = _norm(perp)
        form = 2.0 * res.max(axis=-1)
        point = c
    else:
        if d is not None:
            side = _side(_dot(d, normal[..., None, :]), bshape, what)
            normal = np.asarray(np.where((side > 0.0)[..., None], -normal, normal))
        elif pn is not None:
            normal = _orient_default(normal)
        res = _dot(perp, normal[..., None, :])
        form = res.max(axis=-1) - res.min(axis=-1)
        point = c - r * normal
    return LineFit(point=np.asarray(point), direction=u, residuals=res, form=_scalar(form),
                   n=p.shape[-2], tip_radius=r, normal=normal,
                   plane_normal=None if pn is None else np.asarray(pn))


def _in_plane(p: FloatArray, d: FloatArray | None, plane: Any, what: str
              ) -> tuple[FloatArray, FloatArray | None, FloatArray, FloatArray]:
    """Points, directions, plane normal and point broadcast to one batch shape."""
    try:
        normal = np.asarray(plane.normal, dtype=float)
        point = np.asarray(plane.point, dtype=float)
    except (AttributeError, TypeError, ValueError) as exc:
        raise FitError(f'{what}: plane must be a PlaneFit, got {type(plane).__name__}') from exc
    try:
        bshape = np.broadcast_shapes(p.shape[:-2], normal.shape[:-1], point.shape[:-1])
    except ValueError as exc:
        raise FitError(f'{what}: the plane\'s batch shape {normal.shape[:-1]} does not '
                       f'broadcast with the points\' {p.shape[:-2]}') from exc
    shape = bshape + p.shape[-2:]
    return (np.broadcast_to(p, shape), None if d is None else np.broadcast_to(d, shape),
            np.broadcast_to(normal, bshape + (3,)), np.broadcast_to(point, bshape + (3,)))


# ------------------------------------------------------------------------- circle
def _hypersphere(a: FloatArray, bshape: tuple[int, ...], what: str,
                 refine: bool = True) -> FloatArray:
    """Geometric least-squares circle (k = 2) or sphere (k = 3) of scaled points
    ``a (..., N, k)``: (..., k + 1) = centre, radius.

    Algebraic start (the linear least squares of ``|a|^2 = 2 a . c + (R^2 - |c|^2)``), then
    Gauss-Newton on the radial distances ``|a - c| - R`` unless ``refine`` is False."""
    k = a.shape[-1]
    noun = {2: 'circle', 3: 'sphere'}[k]
    q = _dot(a, a)
    m = np.concatenate([2.0 * a, np.ones(a.shape[:-1] + (1,))], axis=-1)
    mt = np.swapaxes(m, -1, -2)
    try:
        sol = np.linalg.solve(mt @ m, mt @ q[..., None])[..., 0]
    except np.linalg.LinAlgError as exc:
        raise FitError(f'{what}: singular algebraic start: the points do not determine a '
                       f'{noun}') from exc
    r2 = sol[..., k] + np.sum(sol[..., :k] ** 2, axis=-1)
    _refuse(~(r2 > 0.0), bshape, f'{what}: no {noun} through the points (algebraic start)')
    x0 = np.concatenate([sol[..., :k], np.sqrt(r2)[..., None]], axis=-1)
    if not refine:
        return x0

    def rj(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        w = a - x[..., None, :k]
        dist = _norm(w)
        dist_safe = np.where(dist > 0.0, dist, 1.0)
        jac = np.concatenate([-w / dist_safe[..., None], -np.ones(dist.shape + (1,))], axis=-1)
        return dist - x[..., k:k + 1], jac

    return _gauss_newton(x0, rj, bshape, what)


def _radial(a: FloatArray, x: FloatArray, s: FloatArray
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """About the fitted centre ``x[..., :k]`` of the scaled points ``a (..., N, k)``: the
    offsets ``w``, their lengths ``|w|`` (scaled) and the radial deviations (m)."""
    k = a.shape[-1]
    w = a - x[..., None, :k]
    dist_s = _norm(w)
    return w, dist_s, s[..., None] * (dist_s - x[..., None, k])


def fit_circle(points: Any, tip_radius: float = 0.0, directions: Any = None, *,
               inner: bool | None = None, plane: PlaneFit | None = None) -> CircleFit:
    """Least-squares circle in a plane, tip-compensated.

    The points are projected into the plane (their own least-squares plane, or
    ``plane``) and the circle minimises the squared radial (in-plane) deviations.

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 3, not collinear in the circle's plane
        Tip-centre points.
    tip_radius : float, m
    directions : (..., N, 3) array_like or None
        Approach directions into the material: outwards from the centre (or the axis, for
        the other round fits) means inner. Needed when ``tip_radius > 0`` and ``inner``
        is None.
    inner : bool or None
        Explicit inner (bore, True) / outer (boss, False); wins over ``directions``.
    plane : PlaneFit or None
        The circle's plane (e.g. a fitted face), batch shape broadcasting with the
        points'; None fits the plane of the points themselves.

    Returns
    -------
    CircleFit
    """
    what = 'circle'
    p, r, d = _inputs(points, tip_radius, directions, what, round_=True, inner=inner)
    if plane is not None:
        p, d, normal, origin = _in_plane(p, d, plane, what)
    bshape = p.shape[:-2]
    c = p.mean(axis=-2)
    if plane is None:
        _, normal, _ = _plane_core(p, None, bshape, what)
        origin = c
    u, v = _basis(normal)
    y = p - c[..., None, :]
    a = np.stack([_dot(y, u[..., None, :]), _dot(y, v[..., None, :])], axis=-1)
    s = _check_spot(a, bshape, what, p)
    sv, _ = _singular_values(a)
    _refuse(_flat(sv, 1, p), bshape,
            f'{what}: the points are collinear in the circle\'s plane: they do not determine '
            'a circle')
    a = a / s[..., None, None]
    x = _hypersphere(a, bshape, what)
    centre = c + s[..., None] * (x[..., 0:1] * u + x[..., 1:2] * v)
    if plane is not None:
        centre = centre - _dot(centre - origin, normal)[..., None] * normal
    w, dist_s, dist = _radial(a, x, s)
    radial = (w[..., 0:1] * u[..., None, :] + w[..., 1:2] * v[..., None, :]) \
        / np.where(dist_s > 0.0, dist_s, 1.0)[..., None]
    return CircleFit(centre=np.asarray(centre), normal=np.asarray(normal),
                     **_round_material(inner, d, radial, dist, s * x[..., 2], r, bshape, what))


# ------------------------------------------------------------------------- sphere
def fit_sphere(points: Any, tip_radius: float = 0.0, directions: Any = None, *,
               inner: bool | None = None) -> SphereFit:
    """Least-squares sphere (radial distances), tip-compensated.

    Algebraic (linear) start, then batched Gauss-Newton on the geometric distances.

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 4, not coplanar
        Tip-centre points.
    tip_radius, directions, inner
        The tip compensation, as in :func:`fit_circle`; ``inner``: a hollow sphere (True)
        or a ball (False).

    Returns
    -------
    SphereFit
    """
    what = 'sphere'
    p, r, d = _inputs(points, tip_radius, directions, what, round_=True, inner=inner)
    bshape = p.shape[:-2]
    c = p.mean(axis=-2)
    y = p - c[..., None, :]
    s = _check_spot(y, bshape, what, p)
    sv, _ = _singular_values(y)
    _refuse(_flat(sv, 1, p), bshape,
            f'{what}: the points are collinear: they do not determine a sphere')
    _refuse(_flat(sv, 2, p), bshape,
            f'{what}: the points are coplanar: they do not determine a sphere')
    y = y / s[..., None, None]
    x = _hypersphere(y, bshape, what)
    centre = c + s[..., None] * x[..., :3]
    w, dist_s, dist = _radial(y, x, s)
    radial = w / np.where(dist_s > 0.0, dist_s, 1.0)[..., None]
    return SphereFit(centre=np.asarray(centre),
                     **_round_material(inner, d, radial, dist, s * x[..., 3], r, bshape, what))


