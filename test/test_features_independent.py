"""measure.features against an independent solver: on noisy data every fit minimises the
same objective as a second, differently written solver (scipy.optimize.minimize, BFGS,
on a generic parametrisation), to 1e-10 m.
"""

from __future__ import annotations

import numpy as np
from _shared_fit_data import (
    TIP,
    circle_data,
    cone_data,
    cylinder_data,
    place,
    plane_data,
    sphere_data,
    up_to_sign,
)
from scipy.optimize import minimize

from cmm_ros.core.measure.features import (
    fit_circle,
    fit_cone,
    fit_cylinder,
    fit_line,
    fit_plane,
    fit_sphere,
)


def _angles_to_unit(th: float, ph: float) -> np.ndarray:
    return np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def _unit_to_angles(u: np.ndarray) -> tuple[float, float]:
    return float(np.arccos(np.clip(u[2], -1, 1))), float(np.arctan2(u[1], u[0]))


def _minimise(cost, x0):
    """BFGS (central-difference gradients), restarted twice from its own result (a fresh
    Hessian estimate each time)."""
    x = np.asarray(x0, dtype=float)
    for _ in range(3):
        x = minimize(cost, x, method='BFGS', jac='3-point',
                     options={'gtol': 1e-14, 'maxiter': 5000}).x
    return x


NOISE = 2e-6      # m
SCALE = 1e-3      # m: the independent solver works in mm about the nominal centre
AGREE = 1e-10     # m (measured: they agree to 1e-11 m)
#: m: directions are compared by the displacement an angle error makes across a feature
EXTENT = 4e-3


def test_independent_sphere_and_plane() -> None:
    rng = np.random.default_rng(19)
    rot0, centre = place(rng)
    pts, dirs = sphere_data(rng, centre, 1e-3, False, n=30)
    pts = pts + rng.normal(scale=NOISE, size=pts.shape)
    y = (pts - centre) / SCALE

    def sphere_cost(v):
        return np.sum((np.linalg.norm(y - v[:3], axis=1) - v[3]) ** 2)

    v = _minimise(sphere_cost, np.array([0.0, 0.0, 0.0, (1e-3 + TIP) / SCALE]))
    f = fit_sphere(pts, TIP, dirs)
    assert np.abs(centre + SCALE * v[:3] - f.centre).max() < AGREE
    assert abs(SCALE * v[3] - TIP - f.radius) < AGREE

    pts, dirs = plane_data(rng, centre, rot0)
    pts = pts + rng.normal(scale=NOISE, size=pts.shape)
    y = (pts - centre) / SCALE

    def plane_cost(v):
        return np.sum((y @ _angles_to_unit(v[0], v[1]) - v[2]) ** 2)

    th, ph = _unit_to_angles(rot0[:, 2])
    v = _minimise(plane_cost, np.array([th, ph, 0.0]))
    g = fit_plane(pts, TIP, dirs)
    n = _angles_to_unit(v[0], v[1])
    assert np.abs(n - g.normal).max() * EXTENT < AGREE
    assert abs((centre + SCALE * v[2] * n - TIP * n - g.point) @ n) < AGREE


def test_independent_circle_and_line() -> None:
    rng = np.random.default_rng(20)
    rot0, centre = place(rng)
    pts, dirs = circle_data(rng, centre, rot0, 1e-3, True, n=20)
    pts = pts + rng.normal(scale=NOISE, size=pts.shape)
    f = fit_circle(pts, TIP, dirs)
    # the plane independently: the eigenvector of the scatter matrix's smallest eigenvalue
    c = pts.mean(axis=0)
    n = np.linalg.eigh((pts - c).T @ (pts - c))[1][:, 0]
    e1 = np.cross(n, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    uv = np.stack([(pts - c) @ e1, (pts - c) @ e2], axis=1) / SCALE

    def circle_cost(v):
        return np.sum((np.hypot(uv[:, 0] - v[0], uv[:, 1] - v[1]) - v[2]) ** 2)

    v = _minimise(circle_cost, np.array([0.0, 0.0, 1.0]))
    assert np.abs(c + SCALE * (v[0] * e1 + v[1] * e2) - f.centre).max() < AGREE
    assert abs(SCALE * v[2] + TIP - f.radius) < AGREE          # inner: R = R_tc + r

    t = np.linspace(-3e-3, 3e-3, 12)
    line = centre + t[:, None] * rot0[:, 0] + rng.normal(scale=NOISE, size=(12, 3))
    y = (line - centre) / SCALE

    def line_cost(v):
        u = _angles_to_unit(v[3], v[4])
        w = y - v[:3]
        return np.sum(w * w) - np.sum((w @ u) ** 2)

    th, ph = _unit_to_angles(rot0[:, 0])
    v = _minimise(line_cost, np.array([0.0, 0.0, 0.0, th, ph]))
    g = fit_line(line)
    u = _angles_to_unit(v[3], v[4])
    assert up_to_sign(u, g.direction) * EXTENT < AGREE
    w = (g.point - centre) / SCALE - v[:3]
    assert SCALE * np.linalg.norm(w - (w @ u) * u) < AGREE


def test_independent_cylinder_and_cone() -> None:
    rng = np.random.default_rng(21)
    rot0, centre = place(rng)
    pts, dirs = cylinder_data(rng, centre, rot0, 1e-3, False, n=40)
    pts = pts + rng.normal(scale=NOISE, size=pts.shape)
    y = (pts - centre) / SCALE

    def cyl_cost(v):
        # generic: a point anywhere (3, redundant along the axis) and spherical angles
        a = _angles_to_unit(v[3], v[4])
        return np.sum((np.linalg.norm(np.cross(y - v[:3], a), axis=1) - v[5]) ** 2)

    th, ph = _unit_to_angles(rot0[:, 2])
    v = _minimise(cyl_cost, np.array([0.0, 0.0, 0.0, th, ph, (1e-3 + TIP) / SCALE]))
    f = fit_cylinder(pts, TIP, dirs)
    a = _angles_to_unit(v[3], v[4])
    assert up_to_sign(a, f.axis) * EXTENT < AGREE
    w = (f.point - centre) / SCALE - v[:3]
    assert SCALE * np.linalg.norm(w - (w @ a) * a) < AGREE
    assert abs(SCALE * v[5] - TIP - f.radius) < AGREE

    theta = 0.35
    pts, dirs = cone_data(rng, centre, rot0, 1e-3, theta, True, n=40)
    pts = pts + rng.normal(scale=NOISE, size=pts.shape)
    y = (pts - centre) / SCALE

    def cone_cost(v):
        # apex (3), axis angles (2), half angle: normal distance rho cos - t sin
        a = _angles_to_unit(v[3], v[4])
        w = y - v[:3]
        t = w @ a
        rho = np.linalg.norm(w - t[:, None] * a, axis=1)
        return np.sum((rho * np.cos(v[5]) - t * np.sin(v[5])) ** 2)

    th, ph = _unit_to_angles(rot0[:, 2])
    # the tip-centre cone of a conical bore: apex shifted along the axis by r / sin(theta)
    apex0 = (-1e-3 / np.tan(theta) - TIP / np.sin(theta)) * rot0[:, 2] / SCALE
    v = _minimise(cone_cost, np.concatenate([apex0, [th, ph, theta]]))
    g = fit_cone(pts, TIP, dirs)
    a = _angles_to_unit(v[3], v[4])
    assert np.abs(a - g.axis).max() * EXTENT < AGREE
    assert abs(v[5] - g.half_angle) * EXTENT < AGREE
    # the fitted material radius at g.point against the independent tip-centre cone
    t = ((g.point - centre) / SCALE - v[:3]) @ a
    rho = np.linalg.norm((g.point - centre) / SCALE - v[:3] - t * a)
    assert SCALE * rho < AGREE                           # g.point is on the independent axis
    assert abs(SCALE * t * np.tan(v[5]) + TIP / np.cos(v[5]) - g.radius) < AGREE
