"""Nonlinear fits about an axis: cylinder and cone (scipy ``least_squares``, several start
axes, Gauss-Newton polish; a batch is a Python loop).

Conventions in :mod:`cmm_ros.core.measure.features`. Pure numpy/scipy, never imports
rclpy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any, NamedTuple, TypeVar

import numpy as np
from scipy.optimize import least_squares

from ..arrays import FloatArray, as_float_array
from .fit_common import (
    FitError,
    _basis,
    _check_spot,
    _flat,
    _gauss_newton,
    _inputs,
    _orient_default,
    _round_material,
    _singular_values,
)
from .fit_linear import _hypersphere
from .fit_results import ConeFit, CylinderFit

_F = TypeVar('_F', CylinderFit, ConeFit)


def _axis_candidates(y: FloatArray, d: FloatArray | None, axis: Any,
                     what: str) -> list[FloatArray]:
    """Start axes (3,): the hint, the directions' least-spread direction, the points'
    three principal directions."""
    out = []
    if axis is not None:
        a = as_float_array(axis, f'{what}: axis', FitError)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
            raise FitError(f'{what}: axis must be a finite non-zero (3,) vector, got {axis!r}')
        out.append(a / np.linalg.norm(a))
    if d is not None:
        _, vt = _singular_values(d)
        out.append(vt[2])
    _, vt = _singular_values(y)
    out += [vt[0], vt[1], vt[2]]
    return out


def _prepare_round(p: FloatArray, what: str) -> tuple[FloatArray, float, FloatArray]:
    """Centroid (3,), rms spread (m), scaled centred points (N, 3); refuses degenerate
    sets (one spot, collinear, coplanar)."""
    c = p.mean(axis=0)
    y = p - c
    s = float(_check_spot(y, (), what, p))
    sv, _ = _singular_values(y)
    if _flat(sv, 1, p):
        raise FitError(f'{what}: the points are collinear: they do not determine a {what}')
    if _flat(sv, 2, p):
        raise FitError(f'{what}: the points are coplanar: a {what} needs points off one plane '
                       '(at two or more axial positions, around the axis)')
    return c, s, y / s


def _start_circle(y: FloatArray, a0: FloatArray) -> tuple[FloatArray, FloatArray,
                                                          FloatArray, FloatArray] | None:
    """Basis (u0, v0) of ``a0``, the projected circle's centre (2,) and radial distances
    (N,) about it, or None where the projection is degenerate."""
    u0, v0 = _basis(a0)
    pr = np.stack([y @ u0, y @ v0], axis=-1)
    try:
        x = _hypersphere(pr[None], (1,), 'start', refine=False)[0]
    except FitError:
        return None
    return u0, v0, x[:2], np.linalg.norm(pr - x[:2], axis=-1)


def _axis_geometry(x: FloatArray, y: FloatArray, a0: FloatArray, u0: FloatArray,
                   v0: FloatArray) -> tuple[FloatArray, ...]:
    """Axis point p, unit axis a, |m|, w = y - p, t = w . a, q = w - t a, d = |q|."""
    p = x[0] * u0 + x[1] * v0
    m = a0 + x[2] * u0 + x[3] * v0
    mn = float(np.linalg.norm(m))
    a = m / mn
    w = y - p
    t = w @ a
    q = w - t[:, None] * a
    dd = np.linalg.norm(q, axis=-1)
    return p, a, np.asarray(mn), w, t, q, np.where(dd > 0.0, dd, 1e-300)


def _polish(x: FloatArray, fun: Callable[[FloatArray], FloatArray],
            jac: Callable[[FloatArray], FloatArray], what: str) -> FloatArray:
    """Gauss-Newton from the Levenberg-Marquardt result down to a negligible step
    (``least_squares`` stops on a relative cost change, which leaves ~1e-11 in the
    parameters of an ill-conditioned cone)."""
    def rj(xb: FloatArray) -> tuple[FloatArray, FloatArray]:
        return fun(xb[0])[None], jac(xb[0])[None]

    return _gauss_newton(np.asarray(x, dtype=float)[None], rj, (), what)[0]


def _stack(cls: type[_F], fits: list[_F], bshape: tuple[int, ...]) -> _F:
    """A batched result from a flat list of single fits."""
    kw: dict[str, Any] = {}
    for f in fields(cls):
        vals = [getattr(fit, f.name) for fit in fits]
        if f.name in ('n', 'tip_radius'):
            kw[f.name] = vals[0]
        else:
            arr = np.asarray(vals)
            kw[f.name] = arr.reshape(bshape + arr.shape[1:])
    return cls(**kw)


def _loop(fn: Callable[..., _F], cls: type[_F], p: FloatArray, d: Any, **kw: Any) -> _F:
    bshape = p.shape[:-2]
    flat = p.reshape(-1, *p.shape[-2:])
    # the caller's directions, not the normalised ones: the same input as a single call
    dflat = None if d is None else np.broadcast_to(np.asarray(d, dtype=float),
                                                   p.shape).reshape(-1, *p.shape[-2:])
    fits = []
    for i in range(flat.shape[0]):
        try:
            fits.append(fn(flat[i], directions=None if dflat is None else dflat[i], **kw))
        except FitError as exc:
            idx = np.unravel_index(i, bshape)
            raise FitError(f'{exc} (batch element {tuple(int(j) for j in idx)})') from exc
    return _stack(cls, fits, bshape)


class _AxisSolution(NamedTuple):
    """The polished solution of a single axial fit: the parameters ``x`` about the start
    axis ``a0`` (basis ``u0``, ``v0``), the scaled centred points ``y`` (N, 3), their
    centroid ``c`` (3,) m and rms spread ``s`` m."""

    x: FloatArray
    y: FloatArray
    a0: FloatArray
    u0: FloatArray
    v0: FloatArray
    c: FloatArray
    s: float

    def geometry(self) -> tuple[FloatArray, ...]:
        """:func:`_axis_geometry` of the solution."""
        return _axis_geometry(self.x, self.y, self.a0, self.u0, self.v0)


def _fit_about_axis(fit: Callable[..., _F], cls: type[_F],
                    start: Callable[[FloatArray, FloatArray], tuple[Any, ...] | None],
                    finish: Callable[[_AxisSolution, float, FloatArray | None, bool | None], _F],
                    points: Any, tip_radius: float, directions: Any, inner: bool | None,
                    axis: Any) -> _F:
    """The course :func:`fit_cylinder` and :func:`fit_cone` share: the inputs checked, a
    batch fitted as a loop of single ``fit`` calls; for a single fit the starts of
    ``start`` from every start axis, the best one polished, and ``finish(solution,
    tip_radius, directions, inner)`` making the result."""
    what = cls.kind
    p, r, d = _inputs(points, tip_radius, directions, what, round_=True, inner=inner)
    if p.ndim > 2:
        return _loop(fit, cls, p, directions, tip_radius=r, inner=inner, axis=axis)
    c, s, y = _prepare_round(p, what)
    x, a0, u0, v0 = _best_start(y, d, axis, what, start)
    return finish(_AxisSolution(x, y, a0, u0, v0, c, s), r, d, inner)


def fit_cylinder(points: Any, tip_radius: float = 0.0, directions: Any = None, *,
                 inner: bool | None = None, axis: Any = None) -> CylinderFit:
    """Least-squares cylinder (radial distances from the axis), tip-compensated.

    scipy ``least_squares`` (Levenberg-Marquardt, analytic Jacobian) from several start
    axes (``axis`` if given, the direction the approach directions do not span, the
    points' principal directions); the lowest sum of squares wins.

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 5, not coplanar
        Tip-centre points; a batch is fitted in a Python loop.
    tip_radius, directions, inner
        The tip compensation, as in :func:`~cmm_ros.core.measure.fit_linear.fit_circle`
        (outwards from the axis means inner); ``inner``: a bore (True) or a pin (False).
    axis : (3,) array_like or None
        Optional start direction of the axis (e.g. the nominal one).

    Returns
    -------
    CylinderFit
    """
    return _fit_about_axis(fit_cylinder, CylinderFit, _cylinder_from, _cylinder, points,
                           tip_radius, directions, inner, axis)


def _cylinder(sol: _AxisSolution, r: float, d: FloatArray | None,
              inner: bool | None) -> CylinderFit:
    """The cylinder of a polished solution of :func:`_cylinder_from`."""
    x, s = sol.x, sol.s
    pa, a, _, _, _, q, dd = sol.geometry()
    foot = pa + (-(pa @ a)) * a
    a_out = _orient_default(a)
    dist = s * (dd - x[4])
    return CylinderFit(point=sol.c + s * foot, axis=a_out,
                       **_round_material(inner, d, q / dd[:, None], dist, np.asarray(s * x[4]),
                                         r, (), 'cylinder'))


def _cylinder_from(y: FloatArray, a0: FloatArray) -> tuple[Any, ...] | None:
    """One start of :func:`fit_cylinder` about axis ``a0``: ``(cost, x, a0, u0, v0, fun,
    jac)`` of its ``least_squares`` solution, None when it does not give a cylinder.

    ``x``: the axis point (2, in the basis u0, v0 of ``a0``), the axis tilt (2) and the
    radius; the residuals are the radial distances from the axis minus the radius."""
    start = _start_circle(y, a0)
    if start is None:
        return None
    u0, v0, xc, rad = start
    x0 = np.array([xc[0], xc[1], 0.0, 0.0, rad.mean()])

    def fun(x: FloatArray) -> FloatArray:
        dd = _axis_geometry(x, y, a0, u0, v0)[6]
        return np.asarray(dd - x[4])

    def jac(x: FloatArray) -> FloatArray:
        _, _, mn, _, t, q, dd = _axis_geometry(x, y, a0, u0, v0)
        qu, qv = (q @ u0) / dd, (q @ v0) / dd
        return np.stack([-qu, -qv, -t * qu / mn, -t * qv / mn, -np.ones_like(t)], axis=-1)

    sol = least_squares(fun, x0, jac=jac, method='lm', xtol=1e-10, ftol=1e-10, gtol=1e-10)
    if not np.all(np.isfinite(sol.x)):
        return None
    return (sol.cost, sol.x, a0, u0, v0, fun, jac)


def _best_start(y: FloatArray, d: FloatArray | None, axis: Any, what: str,
                start: Callable[[FloatArray, FloatArray], tuple[Any, ...] | None]
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The lowest-cost ``start(y, a0)`` over the start axes, polished: ``x, a0, u0, v0``."""
    best = None
    for a0 in _axis_candidates(y, d, axis, what):
        sol = start(y, a0)
        if sol is not None and (best is None or sol[0] < best[0]):
            best = sol
    if best is None:
        raise FitError(f'{what}: no start axis gave a fit: the points do not determine a '
                       f'{what}')
    _, x, a0, u0, v0, fun, jac = best
    return _polish(x, fun, jac, what), a0, u0, v0


def _cone_from(y: FloatArray, a0: FloatArray) -> tuple[Any, ...] | None:
    """One start of :func:`fit_cone` about axis ``a0``: ``(cost, x, a0, u0, v0, fun,
    jac)`` of its ``least_squares`` solution, None when it does not give a cone."""
    start = _start_circle(y, a0)
    if start is None:
        return None
    u0, v0, xc, rad = start
    t0 = y @ a0
    k, r0 = np.linalg.lstsq(np.column_stack([t0, np.ones_like(t0)]), rad, rcond=None)[0]
    x0 = np.array([xc[0], xc[1], 0.0, 0.0, r0, np.arctan(k)])

    def fun(x: FloatArray) -> FloatArray:
        _, _, _, _, t, _, dd = _axis_geometry(x, y, a0, u0, v0)
        return np.asarray((dd - x[4]) * np.cos(x[5]) - t * np.sin(x[5]))

    def jac(x: FloatArray) -> FloatArray:
        _, a, mn, _, t, q, dd = _axis_geometry(x, y, a0, u0, v0)
        co, si = np.cos(x[5]), np.sin(x[5])
        qu, qv = (q @ u0) / dd, (q @ v0) / dd
        tilt = t * co + dd * si
        return np.stack([-co * qu + si * (a @ u0), -co * qv + si * (a @ v0),
                         -qu * tilt / mn, -qv * tilt / mn, np.full_like(t, -co),
                         -(dd - x[4]) * si - t * co], axis=-1)

    sol = least_squares(fun, x0, jac=jac, method='lm', xtol=1e-10, ftol=1e-10, gtol=1e-10)
    if not (np.all(np.isfinite(sol.x)) and abs(np.cos(sol.x[5])) > 1e-6):
        return None
    return (sol.cost, sol.x, a0, u0, v0, fun, jac)


def fit_cone(points: Any, tip_radius: float = 0.0, directions: Any = None, *,
             inner: bool | None = None, axis: Any = None) -> ConeFit:
    """Least-squares cone (normal distances from the surface), tip-compensated.

    Model: the radius at ``point + t * axis`` is ``R0 + t tan(theta)``; the normal
    distance of a point at axial position ``t`` and radial distance ``d`` is
    ``(d - R0 - t tan(theta)) cos(theta)``. scipy ``least_squares`` (analytic Jacobian)
    from several start axes, like :func:`fit_cylinder`.

    Parameters
    ----------
    points : (..., N, 3) array_like, m, N >= 6, not coplanar
        Tip-centre points; a batch is fitted in a Python loop.
    tip_radius, directions, inner
        As for :func:`fit_cylinder`; the tip-centre cone's radius differs by
        ``tip_radius / cos(theta)``.
    axis : (3,) array_like or None
        Optional start direction of the axis.

    Returns
    -------
    ConeFit
    """
    return _fit_about_axis(fit_cone, ConeFit, _cone_from, _cone, points, tip_radius,
                           directions, inner, axis)


def _cone(sol: _AxisSolution, r: float, d: FloatArray | None, inner: bool | None) -> ConeFit:
    """The cone of a polished solution of :func:`_cone_from`."""
    x, s = sol.x, sol.s
    pa, a, _, _, t, q, dd = sol.geometry()
    theta = float(np.arctan(np.tan(x[5])))      # the same cone with cos(theta) > 0
    r0 = float(x[4])
    e = (dd - r0) * np.cos(theta) - t * np.sin(theta)
    foot_t = -float(pa @ a)                      # the centroid's foot, along a from pa
    r_foot = r0 + foot_t * np.tan(theta)
    foot = pa + foot_t * a
    if theta < 0.0:                              # axis from the apex to the opening
        a, theta = -a, -theta
    dist = s * e
    return ConeFit(point=sol.c + s * foot, axis=np.asarray(a), half_angle=theta,
                   **_round_material(inner, d, q / dd[:, None], dist, np.asarray(s * r_foot),
                                     r, (), 'cone', per=1.0 / np.cos(theta)))
