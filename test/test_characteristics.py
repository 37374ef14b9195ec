"""measure.characteristics: sizes, locations, distances, angles, position, the registry.

Fits of exact tip-centre data of known features give the known characteristic values
(1e-12 m / rad); wrong feature combinations, kinds and options are refused by name;
batched fits give the loop's values.
"""

from __future__ import annotations

import numpy as np
import pytest
from _shared_fit_data import EXACT, TIP, exact_cylinder, exact_plane, exact_sphere

from cmm_ros.core.measure.alignment import PartFrame
from cmm_ros.core.measure.characteristics import (
    CHARACTERISTIC_KINDS,
    CharacteristicError,
    angle,
    distance,
    evaluate_characteristic,
    parallelism,
    perpendicularity,
    position,
)
from cmm_ros.core.measure.features import fit_circle, fit_cone, fit_line, fit_point, fit_sphere

RNG = np.random.default_rng(7)
Q, _ = np.linalg.qr(RNG.normal(size=(3, 3)))
ROT = Q if np.linalg.det(Q) > 0 else -Q          # a general orientation of the part
E1, E2, E3 = ROT[:, 0], ROT[:, 1], ROT[:, 2]
C0 = np.array([0.003, -0.004, 0.41])


def turn(axis: np.ndarray, v: np.ndarray, a: float) -> np.ndarray:
    """``v`` rotated by ``a`` about unit ``axis`` (Rodrigues)."""
    return v * np.cos(a) + np.cross(axis, v) * np.sin(a) + axis * (axis @ v) * (1 - np.cos(a))


def plane(point: np.ndarray, normal: np.ndarray, n: int = 12):
    return exact_plane(RNG, point, normal, n)


def sphere(centre: np.ndarray, r: float = 1e-3):
    return exact_sphere(RNG, centre, r, n=20)


def cylinder(point: np.ndarray, axis: np.ndarray, r: float = 1e-3, inner: bool = True):
    return exact_cylinder(RNG, point, axis, r, inner, n=24)


def circle(centre: np.ndarray, normal: np.ndarray, r: float = 1e-3):
    u = np.cross(normal, [0.3, 0.5, 0.8])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    phi = np.linspace(0, 2 * np.pi, 9)[:-1]
    radial = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    return fit_circle(centre + (r - TIP) * radial, TIP, radial)          # a bore


def test_sizes() -> None:
    s = sphere(C0, 1.2e-3)
    assert abs(evaluate_characteristic('diameter', s) - 2.4e-3) < EXACT
    assert abs(evaluate_characteristic('radius', s) - 1.2e-3) < EXACT
    c = cylinder(C0, E3, 0.8e-3)
    assert abs(evaluate_characteristic('diameter', c) - 1.6e-3) < EXACT
    assert abs(evaluate_characteristic('diameter', circle(C0, E3, 0.7e-3)) - 1.4e-3) < EXACT
    assert isinstance(evaluate_characteristic('diameter', s), float)


def test_centre_coordinates_in_machine_and_part_frame() -> None:
    s = sphere(C0)
    for i, axis in enumerate('xyz'):
        assert abs(evaluate_characteristic(f'centre_{axis}', s) - C0[i]) < EXACT
    frame = PartFrame(ROT, C0 - 0.002 * E1)
    assert abs(evaluate_characteristic('centre_x', s, frame=frame) - 0.002) < EXACT
    assert abs(evaluate_characteristic('centre_y', s, frame=frame)) < EXACT


def test_distances() -> None:
    a, b = sphere(C0), sphere(C0 + 3e-3 * E1 + 4e-3 * E2)
    assert abs(evaluate_characteristic('distance', a, b) - 5e-3) < EXACT
    top = plane(C0 + 2e-3 * E3, E3)
    assert abs(distance(a, top) - 2e-3) < EXACT and abs(distance(top, a) - 2e-3) < EXACT
    assert abs(distance(a, top, signed=True) + 2e-3) < EXACT       # below the outward side
    bottom = plane(C0 - 3e-3 * E3, -E3)                            # a gauge block 5 mm
    assert abs(evaluate_characteristic('distance', top, bottom) - 5e-3) < EXACT
    tilted = plane(C0, turn(E1, E3, 0.05))
    with pytest.raises(CharacteristicError, match='planes are not parallel'):
        distance(top, tilted)
    assert abs(distance(top, tilted, max_angle=0.1) - abs(E3 @ (tilted.point - top.point))) \
        < EXACT
    with pytest.raises(CharacteristicError,
                       match='distance between a sphere and a cylinder: needs two of point'):
        evaluate_characteristic('distance', a, cylinder(C0, E3))


def test_angles_perpendicularity_parallelism() -> None:
    top = plane(C0, E3)
    for tilt in (0.0, 0.01, 0.3):
        other = plane(C0, turn(E1, E3, tilt))
        assert abs(angle(top, other) - tilt) < EXACT
        assert abs(parallelism(other, top) - tilt) < EXACT
        bore = cylinder(C0, turn(E2, E3, tilt))                  # axis tilted from the normal
        assert abs(perpendicularity(bore, top) - tilt) < 1e-11
        assert abs(evaluate_characteristic('angle', bore, top) - (np.pi / 2 - tilt)) < 1e-11
        side = plane(C0, turn(E2, E1, tilt))                     # a side face, nearly square
        assert abs(evaluate_characteristic('perpendicularity', side, top) - tilt) < EXACT
    x = np.linspace(-2e-3, 2e-3, 5)[:, None]
    line = fit_line(C0 + x * E1)
    line2 = fit_line(C0 + x * turn(E3, E1, 0.2))
    assert abs(angle(line, line2) - 0.2) < EXACT
    assert abs(angle(line2, fit_line(C0 - x * E1)) - 0.2) < EXACT   # undirected
    c = circle(C0, turn(E1, E3, 0.02))
    assert abs(parallelism(c, cylinder(C0, E3)) - 0.02) < 1e-11
    with pytest.raises(CharacteristicError, match='angle between a sphere and a plane: needs'):
        angle(sphere(C0), top)


def test_position_iso_value() -> None:
    delta = 3e-6 * E1 + 4e-6 * E2 + 10e-6 * E3
    c = circle(C0 + delta, E3)
    top = plane(C0, E3)
    assert abs(position(c, nominal=C0) - 2 * np.linalg.norm(delta)) < EXACT
    assert abs(evaluate_characteristic('position', c, top, nominal=C0) - 1e-5) < EXACT
    assert abs(evaluate_characteristic('position', c, nominal=C0, normal=E3) - 1e-5) < EXACT
    frame = PartFrame(ROT, C0)
    nominal_part = np.array([1e-6, 0.0, 0.0])
    got = evaluate_characteristic('position', c, top, nominal=nominal_part, frame=frame)
    assert abs(got - 2 * np.hypot(2e-6, 4e-6)) < EXACT
    with pytest.raises(CharacteristicError, match='needs the option nominal='):
        evaluate_characteristic('position', c)
    with pytest.raises(CharacteristicError, match='plane or a normal, not both'):
        position(c, top, nominal=C0, normal=E3)


def test_form_kinds() -> None:
    top = plane(C0, E3)
    assert evaluate_characteristic('flatness', top) == top.form
    s = sphere(C0)
    assert evaluate_characteristic('form', s) == s.form
    with pytest.raises(CharacteristicError, match='roundness of a sphere: needs one circle'):
        evaluate_characteristic('roundness', s)
    pts = np.concatenate([C0 + (1e-3 + 0.5 * h) * np.stack(
        [np.cos(p) * E1 + np.sin(p) * E2 for p in np.linspace(0, 2 * np.pi, 7)[:-1]])
        + h * E3 for h in (-1e-3, 0.0, 1e-3)])
    cone = fit_cone(pts)
    assert abs(evaluate_characteristic('cone_angle', cone) - 2 * np.arctan(0.5)) < EXACT
    assert abs(evaluate_characteristic('conicity', cone)) < EXACT


def test_registry_and_refusals() -> None:
    for kind, (takes, fn) in CHARACTERISTIC_KINDS.items():
        assert isinstance(takes, str) and takes and callable(fn), kind
    s = sphere(C0)
    with pytest.raises(CharacteristicError, match="unknown characteristic kind 'diametre'"):
        evaluate_characteristic('diametre', s)
    with pytest.raises(CharacteristicError, match='diameter of a plane: needs one sphere'):
        evaluate_characteristic('diameter', plane(C0, E3))
    with pytest.raises(CharacteristicError, match='diameter between a sphere and a sphere'):
        evaluate_characteristic('diameter', s, s)
    with pytest.raises(CharacteristicError, match='unknown option.*signd; allowed: max_angle'):
        evaluate_characteristic('distance', s, s, signd=True)
    with pytest.raises(CharacteristicError, match='distance of a sphere: needs two of'):
        evaluate_characteristic('distance', s)


def test_batched_fits_give_the_loop_values() -> None:
    u = RNG.normal(size=(20, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    pts = C0 + (1e-3 + TIP) * u + RNG.normal(scale=1e-6, size=(8, 20, 3))
    batch = fit_sphere(pts, TIP, -u)
    singles = [fit_sphere(p, TIP, -u) for p in pts]
    top = plane(C0 + 2e-3 * E3, E3)
    for kind, extra, options in (('diameter', (), {}), ('centre_z', (), {}),
                                 ('distance', (top,), {'signed': True}),
                                 ('position', (top,), {'nominal': C0})):
        got = evaluate_characteristic(kind, batch, *extra, **options)
        want = [evaluate_characteristic(kind, s, *extra, **options) for s in singles]
        assert got.shape == (8,)
        np.testing.assert_allclose(got, want, rtol=1e-15, atol=1e-20, err_msg=kind)
    assert fit_point(pts[:, :1], TIP, -u[:1]).position.shape == (8, 3)
