"""Exact tip-centre data of known features, shared by the fit and characteristic tests.

Tip centres generated from known material surfaces (inner and outer), with the approach
directions (into the material) a probe would have travelled; a fit of them gives back
the surface to ``EXACT``. The ``exact_*`` functions return such fits.
"""

from __future__ import annotations

import numpy as np

from cmm_ros.core.measure.features import (
    CylinderFit,
    PlaneFit,
    SphereFit,
    fit_cylinder,
    fit_plane,
    fit_sphere,
)

TIP = 2.5e-4           # m: the tip radius of the data
EXACT = 1e-12          # m (and rad for unit vectors): what a fit of exact data meets


def rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def place(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation and a point of the measuring volume (m)."""
    return rotation(rng), np.array([0.0, 0.0, 0.4]) + rng.uniform(-0.03, 0.03, 3)


def frame(normal: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit ``normal`` (the first: normal x
    (0.3, 0.5, 0.8), normalised)."""
    u = np.cross(normal, [0.3, 0.5, 0.8])
    u /= np.linalg.norm(u)
    return np.column_stack([u, np.cross(normal, u), normal])


def up_to_sign(a: np.ndarray, b: np.ndarray) -> float:
    """Max abs difference of two unit vectors, the sign of ``b`` free."""
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


def unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def sphere_data(rng, centre, radius, inner, n=25, r=TIP, cap=True):
    """Tip centres and approach directions (into the material) on a sphere."""
    u = unit_rows(rng.normal(size=(n, 3)))
    if cap:   # the half facing the probe (-z), as a real ball is probed
        u[:, 2] = -np.abs(u[:, 2])
    out = -1.0 if inner else 1.0       # outward normal = out * u
    return centre + (radius + out * r) * u, -out * u


def cylinder_frame(rot):
    return rot[:, 0], rot[:, 1], rot[:, 2]


def cylinder_data(rng, point, rot, radius, inner, n=30, length=4e-3, r=TIP):
    e1, e2, ax = cylinder_frame(rot)
    phi = rng.uniform(0, 2 * np.pi, n)
    h = rng.uniform(-length / 2, length / 2, n)
    radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    out = -1.0 if inner else 1.0
    return point + h[:, None] * ax + (radius + out * r) * radial, -out * radial


def cone_data(rng, point, rot, radius, half_angle, inner, n=30, length=2e-3, r=TIP):
    """Radius ``radius + h tan(half_angle)`` at ``point + h * axis``."""
    e1, e2, ax = cylinder_frame(rot)
    phi = rng.uniform(0, 2 * np.pi, n)
    h = rng.uniform(-length / 2, length / 2, n)
    radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    normal = np.cos(half_angle) * radial - np.sin(half_angle) * ax   # out of a pin
    if inner:
        normal = -normal
    surface = point + h[:, None] * ax + (radius + h * np.tan(half_angle))[:, None] * radial
    return surface + r * normal, -normal


def plane_data(rng, point, rot, n=20, size=4e-3, r=TIP):
    """Material plane through ``point`` with outward normal ``rot[:, 2]``."""
    uv = rng.uniform(-size / 2, size / 2, (n, 2))
    normal = rot[:, 2]
    pts = point + uv[:, :1] * rot[:, 0] + uv[:, 1:] * rot[:, 1] + r * normal
    return pts, np.tile(-normal, (n, 1))


def circle_data(rng, centre, rot, radius, inner, n=16, r=TIP):
    e1, e2, _ = cylinder_frame(rot)
    phi = np.sort(rng.uniform(0, 2 * np.pi, n))
    radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    out = -1.0 if inner else 1.0
    return centre + (radius + out * r) * radial, -out * radial


def exact_plane(rng, point, normal, n=20) -> PlaneFit:
    """The fit of :func:`plane_data` through ``point``, outward ``normal``."""
    pts, dirs = plane_data(rng, point, frame(normal), n=n)
    return fit_plane(pts, TIP, dirs)


def exact_sphere(rng, centre, radius, n=25) -> SphereFit:
    """The fit of :func:`sphere_data` of a ball probed all round."""
    pts, dirs = sphere_data(rng, centre, radius, False, n=n, cap=False)
    return fit_sphere(pts, TIP, dirs)


def exact_cylinder(rng, point, axis, radius, inner, n=30) -> CylinderFit:
    """The fit of :func:`cylinder_data` about the unit ``axis``."""
    pts, dirs = cylinder_data(rng, point, frame(axis), radius, inner, n=n)
    return fit_cylinder(pts, TIP, dirs)
