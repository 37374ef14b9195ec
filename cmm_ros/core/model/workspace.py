"""Reachable workspace (model.md section 5): reachability, z-range, volume, surfaces, cubes.

A probe position is reachable when every physical leg length lies in
[l_min, l_max], z > 0 and the point lies inside the frame triangle (the source's
bounds y = +-(Rf - x) tan 30 deg, -Rf/2 <= x <= Rf for the nominal frame; the
general triangle of the frame joints f_i here).

Column form. Over a fixed (x, y) with planar distances rho_i to the sphere centres
(a_i, b_i), leg i is in range exactly for z in [sqrt(l_min^2 - rho_i^2)_+,
sqrt(l_max^2 - rho_i^2)], so the reachable set over (x, y) is the single interval
[z_lo(x, y), z_hi(x, y)] with z_lo = max_i sqrt(max(l_min^2 - rho_i^2, 0)) and
z_hi = min_i sqrt(l_max^2 - rho_i^2). The volume is the integral of
max(z_hi - z_lo, 0) over the triangle (grid integration, error estimated from two
resolutions), and an axis-aligned square column [-s, s]^2 admits a cube of side 2s
iff min z_hi - max z_lo >= 2 s over the square: min z_hi is attained at a corner
(rho_i^2 is convex) and max z_lo at the point of the square nearest each centre, so
the cube test is exact, not sampled.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import BoolArray, FloatArray, Int64Array
from .errormodel import output_covariance, validate_parameter_covariance
from .geometry import Geometry
from .kinematics import as_points, forward_masked, physical_lengths

__all__ = [
    'REASONS', 'Reachability', 'reachability', 'classify_legs', 'column_limits',
    'in_frame', 'z_range', 'volume', 'VolumeEstimate', 'boundary_surfaces',
    'CubeFit', 'cube_fit', 'largest_centred_cube', 'submicron_envelope',
    'SubmicronEnvelope', 'ENVELOPE_SIDE',
]

#: Reason codes of :func:`reachability` (index = code).
REASONS: tuple[str, ...] = ('reachable', 'z<=0', 'outside_frame', 'leg_below_min',
                            'leg_above_max', 'inconsistent')

#: Side of the source's work envelope cube, m.
ENVELOPE_SIDE = 0.100


@dataclass(frozen=True)
class Reachability:
    """Per-point reachability.

    Attributes
    ----------
    reachable : (N,) bool
    code : (N,) int, index into :data:`REASONS` (first failing check, in that order)
    leg : (N,) int, offending leg 0..2 for leg_below_min / leg_above_max, else -1
    lengths : (N, 3) physical leg lengths, m (NaN for inconsistent leg inputs)
    """

    reachable: BoolArray
    code: Int64Array
    leg: Int64Array
    lengths: FloatArray

    @property
    def reason(self) -> list[str]:
        """Human reason per point, e.g. ``'leg_above_max (leg 2)'`` (legs counted from 1)."""
        return [REASONS[c] + (f' (leg {g + 1})' if g >= 0 else '')
                for c, g in zip(self.code.tolist(), self.leg.tolist(), strict=True)]


def in_frame(points: FloatArray, geometry: Geometry) -> BoolArray:
    """Whether (x, y) of each point lies inside (or on) the frame-joint triangle, (N,) bool."""
    f = geometry.frame_joints()[:, :2]
    x, y = points[:, 0], points[:, 1]
    sign = np.sign((f[1, 0] - f[0, 0]) * (f[2, 1] - f[0, 1])
                   - (f[2, 0] - f[0, 0]) * (f[1, 1] - f[0, 1]))
    inside = np.ones(points.shape[0], dtype=bool)
    for i in range(3):
        p, q = f[i], f[(i + 1) % 3]
        cross = (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0])
        inside &= sign * cross >= -1e-12
    return inside


def reachability(points: Any, geometry: Geometry) -> Reachability:
    """Reachability test of probe positions with the reason when unreachable.

    Parameters
    ----------
    points : (3,) or (N, 3) array_like, m
    geometry : Geometry

    Returns
    -------
    Reachability
        Checks in order: z <= 0, outside the frame triangle, a leg shorter than
        l_min, a leg longer than l_max (the leg with the largest violation is named).
    """
    pts, _ = as_points(points)
    a, b = geometry.joint_offsets()
    lengths = physical_lengths(pts, a, b)
    return _classify(pts, lengths, geometry)


def _classify(pts: FloatArray, lengths: FloatArray, geometry: Geometry) -> Reachability:
    n = pts.shape[0]
    code = np.zeros(n, dtype=np.int64)
    leg = np.full(n, -1, dtype=np.int64)
    below = geometry.l_min - lengths
    above = lengths - geometry.l_max
    undecided = np.ones(n, dtype=bool)
    for c, mask in ((1, ~(pts[:, 2] > 0.0)), (2, ~in_frame(pts, geometry))):
        m = undecided & mask
        code[m] = c
        undecided &= ~m
    for c, viol in ((3, below), (4, above)):
        m = undecided & (viol > 0).any(axis=1)
        code[m] = c
        leg[m] = np.argmax(viol[m], axis=1)
        undecided &= ~m
    return Reachability(reachable=code == 0, code=code, leg=leg, lengths=lengths)


def classify_legs(legs: Any, geometry: Geometry) -> tuple[FloatArray, Reachability]:
    """Reachability of leg readings: 'inconsistent' where forward kinematics has no solution.

    Parameters
    ----------
    legs : (3,) or (N, 3) array_like, m (interferometer readings)

    Returns
    -------
    points : (N, 3) m (NaN where inconsistent); Reachability
    """
    pts, valid = forward_masked(legs, geometry)
    lengths = np.atleast_2d(np.asarray(legs, dtype=float)) + np.asarray(geometry.leg_offset)
    safe = np.where(valid[:, None], pts, 1.0)
    r = _classify(safe, lengths, geometry)
    code = np.where(valid, r.code, 5)
    leg = np.where(valid, r.leg, -1)
    return pts, Reachability(reachable=code == 0, code=code, leg=leg, lengths=lengths)


def column_limits(x: Any, y: Any, geometry: Geometry) -> tuple[FloatArray, FloatArray]:
    """Reachable z-interval [z_lo, z_hi] over planar positions (leg limits only).

    Parameters
    ----------
    x, y : array_like (same shape), m

    Returns
    -------
    z_lo, z_hi : float arrays of that shape, m; the column is empty where z_lo > z_hi
        (z_hi is NaN where a leg cannot reach even at z = 0... i.e. rho_i > l_max).
    """
    xa = np.asarray(x, dtype=float)
    ya = np.asarray(y, dtype=float)
    a, b = geometry.joint_offsets()
    lo = np.zeros(np.broadcast(xa, ya).shape)
    hi = np.full(lo.shape, np.inf)
    for i in range(3):
        rho2 = (xa - a[i]) ** 2 + (ya - b[i]) ** 2
        lo = np.maximum(lo, np.sqrt(np.maximum(geometry.l_min ** 2 - rho2, 0.0)))
        with np.errstate(invalid='ignore'):
            hi = np.minimum(hi, np.sqrt(np.where(geometry.l_max ** 2 >= rho2,
                                                 geometry.l_max ** 2 - rho2, np.nan)))
    hi = np.where(np.isnan(hi), -np.inf, hi)
    return lo, hi


def _triangle_grid(geometry: Geometry, n: int) -> tuple[FloatArray, FloatArray, float]:
    f = geometry.frame_joints()
    x0, x1 = f[:, 0].min(), f[:, 0].max()
    y0, y1 = f[:, 1].min(), f[:, 1].max()
    h = max(x1 - x0, y1 - y0) / n
    xs = np.arange(x0 + h / 2, x1, h)
    ys = np.arange(y0 + h / 2, y1, h)
    gx, gy = np.meshgrid(xs, ys, indexing='ij')
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    keep = in_frame(pts, geometry)
    return gx.ravel()[keep], gy.ravel()[keep], h


@dataclass(frozen=True)
class VolumeEstimate:
    """Workspace volume by grid integration of the column heights.

    Attributes
    ----------
    volume : m^3 (finest grid)
    uncertainty : m^3, |V(h) - V(2h)| (the midpoint rule's error is at most of that order)
    cell : m, grid spacing h of the finest grid
    z_min, z_max : m, lowest / highest reachable z found on the grid (column extrema)
    """

    volume: float
    uncertainty: float
    cell: float
    z_min: float
    z_max: float


def volume(geometry: Geometry, n: int = 800) -> VolumeEstimate:
    """Volume of the reachable workspace, midpoint rule on an n x n grid of the frame box.

    Parameters
    ----------
    geometry : Geometry
    n : int
        Cells along the larger side of the frame triangle's bounding box (>= 10).
    """
    if not isinstance(n, (int, np.integer)) or n < 10:
        raise ValueError(f'grid size n must be an integer >= 10, got {n!r}')

    def integrate(m: int) -> tuple[float, float, float, float]:
        gx, gy, h = _triangle_grid(geometry, m)
        lo, hi = column_limits(gx, gy, geometry)
        height = np.maximum(hi - lo, 0.0)
        ok = height > 0
        return (float(height.sum() * h * h), h,
                float(lo[ok].min()) if ok.any() else math.nan,
                float(hi[ok].max()) if ok.any() else math.nan)

    v_fine, h, zlo, zhi = integrate(int(n))
    v_coarse = integrate(int(n) // 2)[0]
    return VolumeEstimate(volume=v_fine, uncertainty=abs(v_fine - v_coarse), cell=h,
                          z_min=zlo, z_max=zhi)


def z_range(geometry: Geometry) -> dict[str, float]:
    """z-limits of the workspace, m.

    Returns
    -------
    dict with ``z_min_axis``/``z_max_axis`` (along x = y = 0, exact) and
    ``z_min``/``z_max`` overall (column extrema over an 800 x 800 grid, never beyond
    the axis values by more than the grid allows).
    """
    lo, hi = column_limits(0.0, 0.0, geometry)
    v = volume(geometry, 400)
    z_lo_axis = float(lo)
    z_hi_axis = float(hi)
    return {'z_min_axis': z_lo_axis, 'z_max_axis': z_hi_axis,
            'z_min': min(v.z_min, z_lo_axis), 'z_max': max(v.z_max, z_hi_axis)}


def boundary_surfaces(geometry: Geometry, n: int = 40) -> dict[str, FloatArray]:
    """The source's boundary construction as sampled surfaces for plotting.

    ``S_out-l<i>``: leg i held at l_min, the other two swept l_min..l_max;
    ``S_in-l<i>``: leg i held at l_max, the others swept; ``S<i>``: the vertical side
    planes of the frame triangle between the column limits. Points that are not
    reachable (inconsistent lengths or outside the frame) are NaN.

    Returns
    -------
    dict name -> (n, n, 3) float array, m
    """
    g = geometry
    sweep = np.linspace(g.l_min, g.l_max, n)
    s1, s2 = np.meshgrid(sweep, sweep, indexing='ij')
    out: dict[str, FloatArray] = {}
    for label, held in (('S_out', g.l_min), ('S_in', g.l_max)):
        for leg in range(3):
            lengths = np.empty((n * n, 3))
            others = [k for k in range(3) if k != leg]
            lengths[:, leg] = held
            lengths[:, others[0]] = s1.ravel()
            lengths[:, others[1]] = s2.ravel()
            pts, _ = classify_legs(lengths - np.asarray(g.leg_offset), g)
            r = reachability(np.where(np.isnan(pts), 1.0, pts), g)
            bad = np.isnan(pts).any(axis=1) | (r.code == 2) | (r.code == 1)
            pts[bad] = np.nan
            out[f'{label}-l{leg + 1}'] = pts.reshape(n, n, 3)
    f = g.frame_joints()
    t = np.linspace(0.0, 1.0, n)
    zr = z_range(g)
    zs = np.linspace(zr['z_min'], zr['z_max'], n)
    for i in range(3):
        p, q = f[i], f[(i + 1) % 3]
        ex = p[0] + t * (q[0] - p[0])
        ey = p[1] + t * (q[1] - p[1])
        lo, hi = column_limits(ex, ey, g)
        surf = np.empty((n, n, 3))
        surf[:, :, 0] = ex[:, None]
        surf[:, :, 1] = ey[:, None]
        surf[:, :, 2] = zs[None, :]
        inside = (zs[None, :] >= lo[:, None]) & (zs[None, :] <= hi[:, None])
        surf[~inside] = np.nan
        out[f'S{i + 1}'] = surf
    return out


def _square_limits(s: float, geometry: Geometry) -> tuple[float, float, bool]:
    """Exact max z_lo, min z_hi over the square [-s, s]^2 and whether it is in the frame."""
    a, b = geometry.joint_offsets()
    corners = np.array([[-s, -s], [-s, s], [s, -s], [s, s]])
    _, hi = column_limits(corners[:, 0], corners[:, 1], geometry)
    zhi = float(hi.min())
    # nearest point of the square to each centre
    nx = np.clip(a, -s, s)
    ny = np.clip(b, -s, s)
    lo, _ = column_limits(nx, ny, geometry)
    zlo = float(lo.max())
    inside = bool(in_frame(np.column_stack([corners, np.ones(4)]), geometry).all())
    return zlo, zhi, inside


@dataclass(frozen=True)
class CubeFit:
    """Where an axis-aligned cube centred on the z-axis fits.

    Attributes
    ----------
    side : float, m
        Edge length of the cube.
    fits : bool
        Whether some centre height places the whole cube in the workspace.
    z_centre_range : (lo, hi) tuple of float, m, or None
        The feasible centre heights (None when it does not fit).
    z_centre : float, m, or None
        The chosen placement, the middle of the feasible range (None when it does not fit).
    margin : float, m
        ``(min z_hi - max z_lo) - side`` over the square; negative: the shortfall
        (-inf when the square leaves the frame triangle).
    """

    side: float
    fits: bool
    z_centre_range: tuple[float, float] | None
    z_centre: float | None
    margin: float

    def to_dict(self) -> dict[str, Any]:
        return {'side': self.side, 'fits': self.fits, 'z_centre_range': self.z_centre_range,
                'z_centre': self.z_centre, 'margin': self.margin}


def cube_fit(side: float, geometry: Geometry) -> CubeFit:
    """Whether a cube of ``side`` m centred on the z-axis fits in the workspace (exact).

    The cube is [-s, s] x [-s, s] x [zc - s, zc + s] with s = side / 2; the feasible
    zc form one interval, of which the middle is reported as the placement.
    """
    if not (math.isfinite(side) and side > 0):
        raise ValueError(f'cube side must be finite and > 0 m, got {side!r}')
    s = side / 2
    zlo, zhi, inside = _square_limits(s, geometry)
    margin = (zhi - zlo) - side
    fits = inside and margin >= 0 and zlo + s > 0
    rng = (zlo + s, zhi - s) if fits else None
    return CubeFit(side=side, fits=fits, z_centre_range=rng,
                   z_centre=(rng[0] + rng[1]) / 2 if rng else None,
                   margin=margin if inside else -math.inf)


def _bisect(ok: Callable[[float], bool], hi: float, tol: float) -> float:
    lo = 0.0
    if ok(hi):
        return hi
    while hi - lo > tol:
        mid = (lo + hi) / 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def largest_centred_cube(geometry: Geometry, tol: float = 1e-6) -> CubeFit:
    """The largest axis-aligned cube centred on the z-axis that fits (side to ``tol`` m)."""
    top = 2 * max(geometry.frame_radius)
    side = _bisect(lambda s: s > 0 and cube_fit(s, geometry).fits, top, tol)
    return cube_fit(max(side, tol), geometry) if side > 0 else CubeFit(tol, False, None, None,
                                                                         -math.inf)


@dataclass(frozen=True)
class SubmicronEnvelope:
    """Largest centred cube in which every predicted sigma is below ``threshold``.

    Attributes
    ----------
    threshold : m
    side : m (0 when no such cube exists)
    z_centre : m or None
    max_sigma : (3,) m, largest sigma_x, sigma_y, sigma_z on the cube's grid
    grid : int, points per edge of the cube grid the sigmas were checked on
    min_sigma_axis : float, smallest max(sigma) along the z-axis, m
    """

    threshold: float
    side: float
    z_centre: float | None
    max_sigma: FloatArray | None
    grid: int
    min_sigma_axis: float

    def to_dict(self) -> dict[str, Any]:
        return {'threshold': self.threshold, 'side': self.side, 'z_centre': self.z_centre,
                'max_sigma': self.max_sigma, 'grid': self.grid,
                'min_sigma_axis': self.min_sigma_axis}


def _cube_points(side: float, zc: float, m: int) -> FloatArray:
    s = side / 2
    u = np.linspace(-s, s, m)
    gx, gy, gz = np.meshgrid(u, u, zc + u, indexing='ij')
    return np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])


def submicron_envelope(geometry: Geometry, param_cov: Any, threshold: float = 1e-6, *,
                       grid: int = 7, n_centres: int = 41,
                       tol: float = 1e-4) -> SubmicronEnvelope:
    """The largest centred cube where sigma_x, sigma_y and sigma_z all stay below a threshold.

    For each trial side the feasible centre heights (exact, :func:`cube_fit`) are
    scanned at ``n_centres`` values and the sigmas checked on a ``grid``^3 lattice of
    the cube (faces, edges and corners included); the side is found by bisection to
    ``tol`` m. Sigmas grow towards the cube's corners, so the lattice includes them.

    Parameters
    ----------
    geometry : Geometry
    param_cov : (15,) or (15, 15) array_like
    threshold : float, m (default 1 um)
    """
    if not (math.isfinite(threshold) and threshold > 0):
        raise ValueError(f'sigma threshold must be finite and > 0 m, got {threshold!r}')
    lam = validate_parameter_covariance(param_cov)
    zr = z_range(geometry)
    zs = np.linspace(zr['z_min_axis'], zr['z_max_axis'], 400)[1:-1]
    cov_axis = output_covariance(np.column_stack([np.zeros_like(zs), np.zeros_like(zs), zs]),
                                 geometry, lam)
    axis_max = np.sqrt(np.diagonal(cov_axis, axis1=1, axis2=2)).max(axis=1)
    best: dict[float, tuple[float, FloatArray]] = {}

    def ok(side: float) -> bool:
        fit = cube_fit(side, geometry)
        if not fit.fits or fit.z_centre_range is None:
            return False
        for zc in np.linspace(*fit.z_centre_range, n_centres):
            pts = _cube_points(side, float(zc), grid)
            sig = np.sqrt(np.diagonal(output_covariance(pts, geometry, lam),
                                      axis1=1, axis2=2)).max(axis=0)
            if (sig < threshold).all():
                best[side] = (float(zc), sig)
                return True
        return False

    top = largest_centred_cube(geometry).side
    side = _bisect(ok, top, tol) if axis_max.min() < threshold else 0.0
    if side > 0 and side not in best:
        ok(side)
    found = best.get(side)
    return SubmicronEnvelope(threshold=threshold, side=side if found else 0.0,
                             z_centre=found[0] if found else None,
                             max_sigma=found[1] if found else None, grid=grid,
                             min_sigma_axis=float(axis_max.min()))
