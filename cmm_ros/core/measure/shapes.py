"""The workpiece features: sphere, box, plane face and cylinder, each with its
exact signed distance and its contact candidates (pure numpy)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeAlias

import numpy as np

from ..arrays import FloatArray
from .form import FormError
from .raycast import ray_cylinder, ray_plane, ray_sphere, ray_torus
from .shape_base import FeatureBase
from .wpcheck import (
    DEFAULT_DEPTH,
    DEFAULT_WALL,
    WorkpieceError,
    check_positive,
    check_rotation,
    check_unit,
    check_vector,
    frozen_array,
    key_error,
    perpendicular,
)


def _ring_normals(n: int) -> FloatArray:
    """Fibonacci directions on the cap of polar angle <= 80 deg about -z (n, 3), pole first."""
    theta_max = math.radians(80.0)
    i = np.arange(n, dtype=float)
    c = 1.0 - (1.0 - math.cos(theta_max)) * (i / max(n - 1, 1))
    polar = np.arccos(np.clip(c, -1.0, 1.0))
    az = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([np.sin(polar) * np.cos(az), np.sin(polar) * np.sin(az), -np.cos(polar)],
                    axis=1)


@dataclass(frozen=True, eq=False)
class SphereFeature(FeatureBase):
    """A solid sphere (a reference sphere, a ball); its probe points lie on the cap
    about -z.

    Parameters
    ----------
    name : str
    centre : (3,) float, m
    radius : float, m
    form : FormError
    frame : (3, 3) float, optional
        Rows: the local x, y, z axes of the form (lobing about local z); default identity.
    """

    kind: ClassVar[str] = 'sphere'
    name: str
    centre: FloatArray
    radius: float
    form: FormError = field(default_factory=FormError)
    frame: FloatArray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, 'centre', check_vector(self.centre, 'centre'))
        object.__setattr__(self, 'radius', check_positive(self.radius, 'radius'))
        object.__setattr__(self, 'frame', frozen_array(np.eye(3) if self.frame is None
                                                  else self.frame))
        self._check_form()

    def _sdf(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        w = p - self.centre
        r = np.linalg.norm(w, axis=1)
        g = np.where(r[:, None] > 0.0, w / np.where(r > 0.0, r, 1.0)[:, None], [0.0, 0.0, -1.0])
        return r - self.radius, g

    def _candidates(self, o: FloatArray, d: FloatArray, rad: float) -> FloatArray:
        return ray_sphere(o, d, self.centre, self.radius + rad)

    def _local(self, p: FloatArray) -> FloatArray:
        return np.asarray((p - self.centre) @ np.asarray(self.frame).T)

    def _lobing(self, q: FloatArray, a: float, k: int) -> FloatArray:
        r = np.linalg.norm(q, axis=1)
        z = (q[:, 0] + 1j * q[:, 1]) / np.where(r > 0.0, r, 1.0)
        return np.asarray(a * (z ** k * self.form.rotor).real)

    @property
    def _lobing_radius(self) -> float:
        return self.radius

    @property
    def bounds(self) -> tuple[FloatArray, FloatArray]:
        r = self.radius + self.form.bound
        return self.centre - r, self.centre + r

    def placed(self, rotation: Any, translation: Any) -> SphereFeature:
        r, t = check_rotation(rotation, translation)
        return SphereFeature(self.name, r @ self.centre + t, self.radius, self.form,
                             np.asarray(self.frame) @ r.T)

    def probe_points(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``n`` points on the upper cap (polar angle 0..80 deg from -z), pole first."""
        n = _count(n)
        normals = _ring_normals(n)
        return self.centre + self.radius * normals, normals


def _count(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= int(n) <= 100000:
        raise ValueError(f'number of probe points must be an integer 1..100000, got {n!r}')
    return int(n)


def _box_sdf(q: FloatArray, half: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Exact SDF of an axis-aligned box about the origin and its gradient, local coordinates."""
    s = np.where(q >= 0.0, 1.0, -1.0)
    e = np.abs(q) - half
    pos = np.maximum(e, 0.0)
    out = np.linalg.norm(pos, axis=1)
    inside_depth = np.minimum(e.max(axis=1), 0.0)
    k = np.argmax(e, axis=1)
    g_in = np.zeros_like(q)
    g_in[np.arange(q.shape[0]), k] = s[np.arange(q.shape[0]), k]
    g_out = pos * s / np.where(out > 0.0, out, 1.0)[:, None]
    g = np.where((out > 0.0)[:, None], g_out, g_in)
    return out + inside_depth, g


def _box_candidates(q: FloatArray, dq: FloatArray, half: FloatArray, rad: float) -> FloatArray:
    """Ray parameters where the ball meets the Minkowski sum of box and ball (local frame)."""
    n = q.shape[0]
    out = []
    eye = np.eye(3)
    zero = np.zeros(3)
    for k in range(3):
        for sgn in (-1.0, 1.0):
            out.append(ray_plane(q, dq, zero, eye[k], sgn * (half[k] + rad)))
    if rad > 0.0:
        for k in range(3):  # edges parallel to axis k
            i, j = [m for m in range(3) if m != k]
            for si in (-1.0, 1.0):
                for sj in (-1.0, 1.0):
                    p = np.zeros(3)
                    p[i], p[j] = si * half[i], sj * half[j]
                    out.append(ray_cylinder(q, dq, p, eye[k], rad))
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                for sz in (-1.0, 1.0):
                    out.append(ray_sphere(q, dq, half * np.array([sx, sy, sz]), rad))
    return np.concatenate(out, axis=1) if out else np.full((n, 1), np.nan)


class _BoxSolid(FeatureBase):
    """The exact distance, contact candidates and bounds of a solid rectangular box: a
    :class:`BoxFeature`, or the slab under a :class:`PlaneFeature`'s face."""

    def _box(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The box: rows of unit side directions (3, 3), its centre (3,) m and half sides
        (3,) m."""
        raise NotImplementedError

    def _sdf(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        ax, centre, half = self._box()
        d, g = _box_sdf((p - centre) @ ax.T, half)
        return d, np.asarray(g @ ax)

    def _candidates(self, o: FloatArray, d: FloatArray, rad: float) -> FloatArray:
        ax, centre, half = self._box()
        return _box_candidates((o - centre) @ ax.T, d @ ax.T, half, rad)

    @property
    def bounds(self) -> tuple[FloatArray, FloatArray]:
        ax, centre, half = self._box()
        ext = np.abs(ax).T @ half + self.form.bound
        return centre - ext, centre + ext


@dataclass(frozen=True, eq=False)
class BoxFeature(_BoxSolid):
    """A solid rectangular box (a gauge block); its probe points lie on each face
    towards the platform, on a grid.

    Parameters
    ----------
    name : str
    centre : (3,) float, m
    size : (3,) float, m
        Side lengths along the rows of ``axes``.
    axes : (3, 3) float, optional
        Rows: unit directions of the sides (orthonormal, right-handed); default identity.
    form : FormError
    """

    kind: ClassVar[str] = 'box'
    name: str
    centre: FloatArray
    size: FloatArray
    axes: FloatArray | None = None
    form: FormError = field(default_factory=FormError)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'centre', check_vector(self.centre, 'centre'))
        size = check_vector(self.size, 'size')
        for i, v in enumerate(size):
            check_positive(v, f'size[{i}]')
        object.__setattr__(self, 'size', size)
        object.__setattr__(self, 'axes', _axes(self.axes, 'axes'))
        self._check_form()

    @property
    def half(self) -> FloatArray:
        return np.asarray(self.size) / 2.0

    def _box(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        return np.asarray(self.axes), self.centre, self.half

    def _local(self, p: FloatArray) -> FloatArray:
        return np.asarray((p - self.centre) @ np.asarray(self.axes).T)

    def _lobing(self, q: FloatArray, a: float, k: int) -> FloatArray:
        rho = self._lobing_radius
        return np.asarray(a * ((((q[:, 0] + 1j * q[:, 1]) / rho) ** k) * self.form.rotor).real)

    @property
    def _lobing_radius(self) -> float:
        """The half diagonal of the local x-y face."""
        return float(np.hypot(self.half[0], self.half[1]))

    def placed(self, rotation: Any, translation: Any) -> BoxFeature:
        r, t = check_rotation(rotation, translation)
        return BoxFeature(self.name, r @ self.centre + t, self.size,
                          np.asarray(self.axes) @ r.T, self.form)

    def probe_points(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``n`` points spread round-robin over the probeable faces (outward n_z <= 0), each
        face on a grid inset by 20 % of its sides."""
        n = _count(n)
        ax = np.asarray(self.axes)
        faces = []
        for k in range(3):
            for sgn in (-1.0, 1.0):
                normal = sgn * ax[k]
                if normal[2] <= 1e-12:
                    faces.append((k, sgn, normal))
        if not faces:
            raise WorkpieceError(f'feature {self.name!r}: no face of the box faces the probe')
        faces.sort(key=lambda f: f[2][2])  # the face most towards the platform first
        share = [n // len(faces) + (1 if i < n % len(faces) else 0) for i in range(len(faces))]
        pts, nrm = [], []
        half = self.half
        for (k, sgn, normal), m in zip(faces, share, strict=True):
            if m == 0:
                continue
            i, j = [x for x in range(3) if x != k]
            uv = _grid(m, 0.8 * self.size[i], 0.8 * self.size[j])
            local = np.zeros((m, 3))
            local[:, k] = sgn * half[k]
            local[:, i], local[:, j] = uv[:, 0], uv[:, 1]
            pts.append(self.centre + local @ ax)
            nrm.append(np.tile(normal, (m, 1)))
        return np.concatenate(pts), np.concatenate(nrm)


def _axes(value: Any, key: str) -> FloatArray:
    if value is None:
        return frozen_array(np.eye(3))
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise key_error(key, f'must be 3 rows of 3 numbers, got {value!r}')
    m = np.array([check_vector(row, f'{key}[{i}]') for i, row in enumerate(value)])
    if not np.allclose(m @ m.T, np.eye(3), atol=1e-9):
        raise key_error(key, 'rows must be orthonormal (to 1e-9)')
    if np.linalg.det(m) < 0.0:
        raise key_error(key, 'must be right-handed (det +1)')
    return frozen_array(m)


def _grid(m: int, a: float, b: float) -> FloatArray:
    """``m`` points (m, 2) of a serpentine grid over the a x b rectangle about 0 (cell centres)."""
    cols = max(1, math.ceil(math.sqrt(m * a / b))) if b > 0 else m
    cols = min(cols, m)
    rows = math.ceil(m / cols)
    out = []
    for r in range(rows):
        order = range(cols) if r % 2 == 0 else range(cols - 1, -1, -1)
        for c in order:
            out.append(((c + 0.5) / cols - 0.5, (r + 0.5) / rows - 0.5))
    uv = np.array(out[:m])
    return uv * np.array([a, b])


@dataclass(frozen=True, eq=False)
class PlaneFeature(_BoxSolid):
    """A plane face: the top of a slab under the a x b rectangle about ``point``, probed
    on a grid over its middle.

    Parameters
    ----------
    name : str
    point : (3,) float, m
        Centre of the rectangle.
    normal : (3,) float
        Outward unit normal (out of the material).
    size : (2,) float, m
        Sides a (along ``u_axis``) and b (along ``normal x u_axis``).
    u_axis : (3,) float, optional
        In-plane direction of side a; default cmm x projected into the plane (or y).
    depth : float, m
        Depth of the slab under the face (default :data:`DEFAULT_DEPTH`).
    form : FormError
        Lobing here is a waviness ``a cos(count 2 pi u / a_size)`` along side a.
    """

    kind: ClassVar[str] = 'plane'
    name: str
    point: FloatArray
    normal: FloatArray
    size: FloatArray
    u_axis: FloatArray | None = None
    depth: float = DEFAULT_DEPTH
    form: FormError = field(default_factory=FormError)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'point', check_vector(self.point, 'point'))
        normal = check_unit(self.normal, 'normal')
        object.__setattr__(self, 'normal', normal)
        size = check_vector(self.size, 'size', 2)
        for i, v in enumerate(size):
            check_positive(v, f'size[{i}]')
        object.__setattr__(self, 'size', size)
        if self.u_axis is None:
            u = perpendicular(normal)
        else:
            u = np.array(check_unit(self.u_axis, 'u_axis'))
            if abs(float(u @ normal)) > 1e-9:
                raise key_error('u_axis', f'must be perpendicular to the normal, got u.n = '
                                     f'{float(u @ normal):.3g}')
            u = u - float(u @ normal) * normal
            u /= np.linalg.norm(u)
        object.__setattr__(self, 'u_axis', frozen_array(u))
        object.__setattr__(self, 'depth', check_positive(self.depth, 'depth'))
        self._check_form()

    @property
    def v_axis(self) -> FloatArray:
        """In-plane direction of side b: ``normal x u_axis`` (3,)."""
        return np.asarray(np.cross(self.normal, np.asarray(self.u_axis)))

    @property
    def _axes(self) -> FloatArray:
        return np.stack([np.asarray(self.u_axis), self.v_axis, self.normal])

    def _box(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The slab: the face's axes, the centre ``depth / 2`` under ``point``."""
        return (self._axes, np.asarray(self.point - 0.5 * self.depth * self.normal),
                np.array([self.size[0] / 2, self.size[1] / 2, self.depth / 2]))

    def _local(self, p: FloatArray) -> FloatArray:
        return np.asarray((p - self.point) @ self._axes.T)

    def _lobing(self, q: FloatArray, a: float, k: int) -> FloatArray:
        return np.asarray(a * np.cos(k * 2.0 * math.pi * q[:, 0] / self.size[0]
                                     - self.form.lobing_phase))

    def _lobing_slope(self) -> float:
        return (abs(self.form.lobing_amplitude) * 2.0 * math.pi * self.form.lobing_count
                / self.size[0])

    def placed(self, rotation: Any, translation: Any) -> PlaneFeature:
        r, t = check_rotation(rotation, translation)
        return PlaneFeature(self.name, r @ self.point + t, r @ self.normal, self.size,
                            r @ np.asarray(self.u_axis), self.depth, self.form)

    def probe_points(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``n`` points of a serpentine grid over the central 80 % x 80 % of the rectangle."""
        n = _count(n)
        if self.normal[2] > 1e-12:
            raise WorkpieceError(f'feature {self.name!r}: the plane faces away from the probe '
                                 f'(normal z = {self.normal[2]:.3g} > 0)')
        uv = _grid(n, 0.8 * self.size[0], 0.8 * self.size[1])
        pts = self.point + uv[:, :1] * np.asarray(self.u_axis) + uv[:, 1:] * self.v_axis
        return pts, np.tile(self.normal, (n, 1))


def _rect2_sdf(rho: FloatArray, s: FloatArray, r0: float, r1: float,
               h: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact SDF of the meridian rectangle r0 <= rho <= r1, |s| <= h and its (d/drho, d/ds)."""
    if r0 > 0.0:
        below = r0 - rho
        above = rho - r1
        qx = np.maximum(below, above)
        sx = np.where(below > above, -1.0, 1.0)
    else:
        qx = rho - r1
        sx = np.ones_like(rho)
    qy = np.abs(s) - h
    sy = np.where(s >= 0.0, 1.0, -1.0)
    px, py = np.maximum(qx, 0.0), np.maximum(qy, 0.0)
    out = np.hypot(px, py)
    d = out + np.minimum(np.maximum(qx, qy), 0.0)
    safe = np.where(out > 0.0, out, 1.0)
    gx = np.where(out > 0.0, px * sx / safe, np.where(qx >= qy, sx, 0.0))
    gy = np.where(out > 0.0, py * sy / safe, np.where(qx >= qy, 0.0, sy))
    return d, gx, gy


@dataclass(frozen=True, eq=False)
class CylinderFeature(FeatureBase):
    """A cylinder: a hole (``inner``: bore, ring gauge) or a boss / pin, probed on its
    wall.

    Parameters
    ----------
    name : str
    point : (3,) float, m
        On the axis at mid-length.
    axis : (3,) float
        Unit axis direction (its sign does not matter).
    radius, length : float, m
    inner : bool
        True: the material is the tube ``radius .. radius + wall`` (a hole); False: the
        solid cylinder (a boss).
    wall : float, m
        Wall of a hole (default :data:`DEFAULT_WALL`); a boss has none.
    u_axis : (3,) float, optional
        Reference direction of the lobing azimuth (default cmm x projected, or y).
    form : FormError
    """

    kind: ClassVar[str] = 'cylinder'
    name: str
    point: FloatArray
    axis: FloatArray
    radius: float
    length: float
    inner: bool
    wall: float = DEFAULT_WALL
    u_axis: FloatArray | None = None
    form: FormError = field(default_factory=FormError)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'point', check_vector(self.point, 'point'))
        axis = check_unit(self.axis, 'axis')
        object.__setattr__(self, 'axis', axis)
        object.__setattr__(self, 'radius', check_positive(self.radius, 'radius'))
        object.__setattr__(self, 'length', check_positive(self.length, 'length'))
        if not isinstance(self.inner, (bool, np.bool_)):
            raise key_error('inner', f'must be true (a hole) or false (a boss), got {self.inner!r}')
        object.__setattr__(self, 'inner', bool(self.inner))
        object.__setattr__(self, 'wall', check_positive(self.wall, 'wall'))
        u = perpendicular(axis, None if self.u_axis is None
                           else np.array(check_unit(self.u_axis, 'u_axis')))
        object.__setattr__(self, 'u_axis', frozen_array(u))
        self._check_form()

    @property
    def _r0(self) -> float:
        return self.radius if self.inner else 0.0

    @property
    def _r1(self) -> float:
        return self.radius + self.wall if self.inner else self.radius

    def _meridian(self, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        w = p - self.point
        s = w @ self.axis
        perp = w - np.outer(s, self.axis)
        rho = np.linalg.norm(perp, axis=1)
        e = np.where(rho[:, None] > 0.0, perp / np.where(rho > 0.0, rho, 1.0)[:, None],
                     np.asarray(self.u_axis))
        return rho, s, e

    def _sdf(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        rho, s, e = self._meridian(p)
        d, gr, gs = _rect2_sdf(rho, s, self._r0, self._r1, self.length / 2)
        return d, gr[:, None] * e + gs[:, None] * self.axis

    def _candidates(self, o: FloatArray, d: FloatArray, rad: float) -> FloatArray:
        h = self.length / 2
        out = [ray_cylinder(o, d, self.point, self.axis, self._r1 + rad),
               ray_plane(o, d, self.point, self.axis, h + rad),
               ray_plane(o, d, self.point, self.axis, -h - rad)]
        rims = [self._r1]
        if self._r0 > 0.0:
            rims.append(self._r0)
            if self._r0 > rad:
                out.append(ray_cylinder(o, d, self.point, self.axis, self._r0 - rad))
        for r in rims:
            for sgn in (-1.0, 1.0):
                out.append(ray_torus(o, d, self.point + sgn * h * self.axis, self.axis, r, rad))
        return np.concatenate(out, axis=1)

    def _local(self, p: FloatArray) -> FloatArray:
        u = np.asarray(self.u_axis)
        ax = np.stack([u, np.cross(self.axis, u), self.axis])
        return np.asarray((p - self.point) @ ax.T)

    def _lobing(self, q: FloatArray, a: float, k: int) -> FloatArray:
        rho = np.hypot(q[:, 0], q[:, 1])
        phi = np.arctan2(q[:, 1], q[:, 0])
        return np.asarray(a * np.cos(k * phi - self.form.lobing_phase)
                          * (np.minimum(rho, self.radius) / self.radius) ** k)

    @property
    def _lobing_radius(self) -> float:
        return self.radius

    @property
    def bounds(self) -> tuple[FloatArray, FloatArray]:
        a = self.axis
        h = self.length / 2
        r = self._r1
        ext = np.abs(a) * h + r * np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0)) + self.form.bound
        return self.point - ext, self.point + ext

    def placed(self, rotation: Any, translation: Any) -> CylinderFeature:
        r, t = check_rotation(rotation, translation)
        return CylinderFeature(self.name, r @ self.point + t, r @ self.axis, self.radius,
                               self.length, self.inner, self.wall, r @ np.asarray(self.u_axis),
                               self.form)

    def probe_points(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``n`` points on the wall in 1 (n < 6), 2 (n < 12) or 3 levels within the middle
        60 % of the length, evenly spread in azimuth (staggered between levels); on a tilted
        axis only the half of the wall facing the platform."""
        n = _count(n)
        levels = 1 if n < 6 else (2 if n < 12 else 3)
        heights = np.linspace(-0.3, 0.3, levels) * self.length if levels > 1 else np.zeros(1)
        per = [n // levels + (1 if i < n % levels else 0) for i in range(levels)]
        # radial reference: the in-plane direction pointing most towards -z (the platform)
        up = np.array([0.0, 0.0, -1.0])
        u_up = up - float(up @ self.axis) * self.axis
        tilted = float(np.linalg.norm(u_up)) > 1e-9
        u = u_up / np.linalg.norm(u_up) if tilted else np.asarray(self.u_axis)
        v = np.cross(self.axis, u)
        sign = -1.0 if self.inner else 1.0   # outward normal = sign * radial
        pts, nrm = [], []
        for lvl, (s, m) in enumerate(zip(heights, per, strict=True)):
            if m == 0:
                continue
            j = np.arange(m, dtype=float)
            if tilted:  # radial directions with sign * radial . z <= 0
                phi = (j + 0.5) / m * math.pi - math.pi / 2 + (0.0 if sign > 0 else math.pi)
            else:
                phi = 2.0 * math.pi * (j + 0.5 * (lvl % 2)) / m
            radial = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
            pts.append(self.point + s * self.axis + self.radius * radial)
            nrm.append(sign * radial)
        return np.concatenate(pts), np.concatenate(nrm)


#: Any feature.
Feature: TypeAlias = SphereFeature | PlaneFeature | CylinderFeature | BoxFeature
