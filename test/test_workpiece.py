"""Workpieces: file validation, exact tip-ball contact, form error, shipped parts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import CONFIG, REPO, examples
from hypothesis import given, settings
from hypothesis import strategies as st

from cmm_ros.core.calibration.artifact import rotation_matrix
from cmm_ros.core.measure.probe import TouchProbe
from cmm_ros.core.measure.workpiece import (
    BoxFeature,
    CylinderFeature,
    FormError,
    PlaneFeature,
    SphereFeature,
    Workpiece,
    WorkpieceError,
    load_workpiece,
    path_collides,
    touch,
)
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.model.kinematics import inverse

R_TIP = 2.5e-4
WORKPIECES = sorted((REPO / 'config' / 'workpieces').glob('*.yaml'))
C = np.array([0.001, -0.002, 0.400])

EXACT = [
    SphereFeature('s', C, 0.004),
    PlaneFeature('p', C, [0.0, 0.0, -1.0], [0.010, 0.006], depth=0.004),
    PlaneFeature('pt', C, [0.3, -0.2, -1.0], [0.010, 0.006], u_axis=None, depth=0.003),
    BoxFeature('b', C, [0.008, 0.005, 0.003], rotation_matrix([0.2, -0.4, 0.7])),
    CylinderFeature('hole', C, [0.0, 0.0, 1.0], 0.003, 0.006, True, wall=0.002),
    CylinderFeature('hole_t', C, [0.2, 0.3, 1.0], 0.003, 0.004, True, wall=0.003),
    CylinderFeature('pin', C, [0.0, 0.0, 1.0], 0.002, 0.005, False),
    CylinderFeature('pin_t', C, [-0.5, 0.1, 1.0], 0.002, 0.005, False),
]
FORMED = [
    SphereFeature('s', C, 0.004, FormError(1e-6, 5, 1e-7, 1)),
    PlaneFeature('p', C, [0.0, 0.0, -1.0], [0.010, 0.006], depth=0.004,
                 form=FormError(1e-6, 2, 1e-7, 2)),
    BoxFeature('b', C, [0.008, 0.005, 0.003], form=FormError(5e-7, 3, 5e-8, 3)),
    CylinderFeature('hole', C, [0.0, 0.0, 1.0], 0.003, 0.006, True, wall=0.002,
                    form=FormError(1e-6, 3, 1e-7, 4)),
    CylinderFeature('pin', C, [0.1, 0.0, 1.0], 0.002, 0.005, False,
                    form=FormError(5e-7, 4, 1e-7, 5)),
]


def _rays(n: int, seed: int, spread: float = 0.008) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    start = C + rng.uniform(-spread, spread, (n, 3))
    # aim roughly at the feature so that most rays touch
    aim = C + rng.uniform(-0.004, 0.004, (n, 3)) - start
    d = aim / np.linalg.norm(aim, axis=1, keepdims=True)
    return start, d


def _check_contacts(wp: Workpiece, start: np.ndarray, d: np.ndarray, max_travel: float,
                    tol: float, samples: int = 401) -> int:
    """Touched centres at R_TIP (to tol); no sampled point before is closer; misses clear."""
    res = touch(wp, start, d, R_TIP, max_travel)
    outside = wp.distance(start) > R_TIP
    hit = res.found & outside
    centre = start + np.nan_to_num(res.travel)[:, None] * d
    if hit.any():
        err = np.abs(wp.distance(centre[hit]) - R_TIP)
        assert err.max() <= tol, err.max()
    # the path before the contact (or the whole path of a miss) stays clear
    end = np.where(res.found, res.travel, max_travel)
    s = np.linspace(0.0, 1.0, samples)[None, :-1]
    pts = start[:, None, :] + (s * end[:, None])[..., None] * d[:, None, :]
    dist = wp.distance(pts.reshape(-1, 3)).reshape(start.shape[0], -1)
    assert (dist[outside] >= R_TIP - tol).all(), (dist[outside] - R_TIP).min()
    miss = ~res.found & outside
    assert (res.feature[miss] == -1).all() and (res.feature[res.found] >= 0).all()
    return int(hit.sum())


def _touched(feature: object, rays: int, seed: int, tol: float) -> int:
    """:func:`_check_contacts` of ``rays`` seeded rays at the feature alone: the touches."""
    wp = Workpiece('w', (feature,))  # type: ignore[arg-type]
    start, d = _rays(rays, seed)
    return _check_contacts(wp, start, d, 0.03, tol)


# ----------------------------------------------------------------- exact contact
@pytest.mark.parametrize('feature', EXACT, ids=lambda f: f.name)
def test_exact_contact_on_exact_primitives(feature: object) -> None:
    assert _touched(feature, 600, 1, 1e-12) > 100


def test_sphere_contact_is_the_closed_form() -> None:
    sp = SphereFeature('s', C, 0.004)
    rng = np.random.default_rng(3)
    u = rng.standard_normal((200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    start = C + 0.01 * u
    res = touch(Workpiece('w', (sp,)), start, -u, R_TIP, 0.02)
    assert np.abs(res.travel - (0.01 - 0.004 - R_TIP)).max() <= 1e-15
    assert np.abs(res.normal - u).max() <= 1e-12


def test_edges_corners_and_rims_are_touched_by_the_ball() -> None:
    # box corner: a ray along the body diagonal touches the corner sphere
    box = BoxFeature('b', [0.0, 0.0, 0.4], [0.002, 0.004, 0.006])
    corner = np.array([0.001, 0.002, 0.403])
    u = np.array([1.0, 1.0, 1.0]) / math.sqrt(3.0)
    res = touch(Workpiece('w', (box,)), corner + 0.005 * u, -u, R_TIP, 0.01)
    assert abs(res.travel[0] - (0.005 - R_TIP)) <= 1e-15
    # bore rim (torus): moving along the axis at a radius between R - r and R, the ball
    # meets the rim circle at height sqrt(r^2 - (R - rho)^2) above the end face
    bore = CylinderFeature('h', [0.0, 0.0, 0.4], [0.0, 0.0, 1.0], 0.003, 0.006, True)
    rho = np.array([0.003 - 0.9 * R_TIP, 0.003 - 0.5 * R_TIP, 0.003 - 0.1 * R_TIP])
    start = np.stack([rho, np.zeros(3), np.full(3, 0.4 - 0.003 - 0.002)], axis=1)
    res = touch(Workpiece('w', (bore,)), start, [[0.0, 0.0, 1.0]] * 3, R_TIP, 0.01)
    expect = 0.002 - np.sqrt(R_TIP ** 2 - (0.003 - rho) ** 2)
    assert np.abs(res.travel - expect).max() <= 1e-13
    # inside the bore, radially: travel R - r from the axis
    res = touch(Workpiece('w', (bore,)), [0.0, 0.0, 0.4], [0.6, 0.8, 0.0], R_TIP, 0.01)
    assert abs(res.travel[0] - (0.003 - R_TIP)) <= 1e-15
    assert np.allclose(res.normal[0], [-0.6, -0.8, 0.0], atol=1e-12)


def test_distance_matches_brute_force_on_the_surface() -> None:
    """The exact SDFs against the minimum over a dense sampling of the nominal surface."""
    pin = CylinderFeature('pin', C, [0.0, 0.0, 1.0], 0.002, 0.005, False)
    phi, s = np.meshgrid(np.linspace(0, 2 * np.pi, 721), np.linspace(-0.0025, 0.0025, 251))
    wall = np.stack([0.002 * np.cos(phi), 0.002 * np.sin(phi), s], axis=-1).reshape(-1, 3)
    rr, pp = np.meshgrid(np.linspace(0, 0.002, 101), np.linspace(0, 2 * np.pi, 721))
    cap = np.stack([rr * np.cos(pp), rr * np.sin(pp), np.full_like(rr, 0.0025)],
                   axis=-1).reshape(-1, 3)
    surface = C + np.concatenate([wall, cap, cap * [1, 1, -1]])
    cell = math.hypot(2 * np.pi * 0.002 / 720, 0.005 / 250)  # largest grid cell diagonal
    rng = np.random.default_rng(5)
    pts = C + np.concatenate([rng.uniform(-0.005, 0.005, (16, 3)),
                              rng.uniform(-0.0012, 0.0012, (4, 3))])  # 4 inside
    brute = np.array([np.linalg.norm(surface - p, axis=1).min() for p in pts])
    d = np.abs(pin.distance(pts))
    # a sampled minimum is never below the true distance, and above it by less than a
    # half cell s: (s^2 / 2d)(1 + d / R) on the wall of radius R
    assert (brute >= d - 1e-15).all()
    assert (brute - d <= (cell / 2) ** 2 / (2 * d) * (1 + d / 0.002) + 1e-12).all()
    assert (pin.distance(pts) < 0).any() and (pin.distance(pts) > 0).any()


# ------------------------------------------------------------------- form error
@pytest.mark.parametrize('feature', FORMED, ids=lambda f: f.name)
def test_formed_contact_is_at_tip_radius_of_the_true_surface(feature: object) -> None:
    assert _touched(feature, 300, 2, 2e-12) > 50


def test_formed_rays_grazing_a_rim_are_followed_to_the_far_wall() -> None:
    """Rays entering a formed bore close to its rim (inside the form's band there) must
    still find the far wall (a first version lost 6 of 4000 such rays)."""
    hole = FORMED[3]
    wp = Workpiece('w', (hole,))
    rng = np.random.default_rng(0)
    n = 4000
    rim = C + np.array([-0.003, 0.0, -0.003])
    off = R_TIP + rng.uniform(-2.0, 3.0, n) * hole.form.bound
    ang = rng.uniform(0.3, 1.2, n)
    d = np.stack([np.sin(ang), np.zeros(n), np.cos(ang)], axis=1)
    perp = np.stack([np.cos(ang), np.zeros(n), -np.sin(ang)], axis=1)
    start = rim + off[:, None] * perp - 0.003 * d
    hits = _check_contacts(wp, start, d, 0.02, 2e-12, samples=101)  # the far wall: mm deep
    assert hits > 2400


def test_lobing_is_seen_at_its_amplitude() -> None:
    amp, lobes = 2e-6, 5
    sp = SphereFeature('s', C, 0.004, FormError(amp, lobes))
    phi = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
    u = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)  # the equator
    res = touch(Workpiece('w', (sp,)), C + 0.01 * u, -u, R_TIP, 0.02)
    radius = 0.01 - res.travel - R_TIP
    assert np.abs(radius - (0.004 + amp * np.cos(lobes * phi))).max() <= 1e-12
    assert abs((radius.max() - radius.min()) - 2 * amp) <= 1e-9
    # a bore with 3 lobes: the hole's radius shrinks where the lobing adds material
    hole = CylinderFeature('h', C, [0.0, 0.0, 1.0], 0.003, 0.006, True, form=FormError(amp, 3))
    res = touch(Workpiece('w', (hole,)), np.tile(C, (360, 1)), u, R_TIP, 0.01)
    assert np.abs(res.travel + R_TIP - (0.003 - amp * np.cos(3 * phi))).max() <= 1e-12


def test_roughness_has_its_sigma_and_is_deterministic() -> None:
    sigma = 1e-7
    top = PlaneFeature('p', C, [0.0, 0.0, -1.0], [0.04, 0.04], form=FormError(0.0, 0, sigma, 7))
    rng = np.random.default_rng(0)
    pts = C + np.column_stack([rng.uniform(-0.02, 0.02, (4000, 2)), np.zeros(4000)])
    dev = top.deviation(pts)
    assert 0.7 * sigma < dev.std() < 1.3 * sigma  # 16 waves over 40 mm: a few % scatter
    assert np.abs(dev).max() <= top.form.bound
    assert np.array_equal(dev, top.deviation(pts))
    other = PlaneFeature('p', C, [0.0, 0.0, -1.0], [0.04, 0.04], form=FormError(0.0, 0, sigma, 8))
    assert np.abs(other.deviation(pts) - dev).max() > sigma


def test_formed_contact_is_close_to_the_exact_euclidean_distance() -> None:
    """The first-order form model against the Euclidean distance to the deviated sphere."""
    amp, lobes, radius = 1e-6, 5, 0.004
    sp = SphereFeature('s', C, radius, FormError(amp, lobes))
    rng = np.random.default_rng(4)
    u = rng.standard_normal((20, 3))
    u[:, 2] = -np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    res = touch(Workpiece('w', (sp,)), C + 0.006 * u, -u, R_TIP, 0.01)
    centre = C + (0.006 - res.travel)[:, None] * u

    def surface(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        n = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                      np.cos(theta)], axis=-1)
        rad = radius + amp * np.sin(theta) ** lobes * np.cos(lobes * phi)
        return C + rad[..., None] * n

    worst = 0.0
    for c, w in zip(centre, u, strict=True):
        th0, ph0, span = math.acos(w[2]), math.atan2(w[1], w[0]), 0.05
        for _ in range(6):  # zooming grid search of the nearest surface point
            th, ph = np.meshgrid(np.linspace(th0 - span, th0 + span, 41),
                                 np.linspace(ph0 - span, ph0 + span, 41))
            dist = np.linalg.norm(surface(th, ph) - c, axis=-1)
            k = np.unravel_index(np.argmin(dist), dist.shape)
            th0, ph0, span = th[k], ph[k], span / 8
        worst = max(worst, abs(float(dist[k]) - R_TIP))
    slope = 2 * amp * lobes / radius
    assert worst <= R_TIP * slope ** 2 / 2 + 1e-12, worst


@settings(max_examples=examples(150), deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
       st.integers(0, len(FORMED) + len(EXACT) - 1))
def test_property_touch_of_random_rays(v: list[float], which: int) -> None:
    feature = (EXACT + FORMED)[which]
    start = C + 0.008 * np.array(v[:3])
    d = np.array(v[3:])
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.0, 0.0, 1.0])
    d /= np.linalg.norm(d)
    _check_contacts(Workpiece('w', (feature,)), start[None], d[None], 0.03, 2e-12)


def test_placed_workpiece_moves_contacts_and_form() -> None:
    wp = Workpiece('w', tuple(FORMED[:3]) + tuple(EXACT[4:6]))
    rot = rotation_matrix([0.3, -0.1, 0.5])
    t = np.array([0.01, -0.02, 0.005])
    start, d = _rays(200, 9)
    moved = wp.placed(rot, t)
    a = touch(wp, start, d, R_TIP, 0.03)
    b = touch(moved, start @ rot.T + t, d @ rot.T, R_TIP, 0.03)
    assert np.array_equal(a.found, b.found) and a.found.sum() > 50
    assert np.abs(a.travel[a.found] - b.travel[b.found]).max() <= 1e-11
    assert np.abs(a.normal[a.found] @ rot.T - b.normal[b.found]).max() <= 1e-6


# ------------------------------------------------------------------- collisions
def test_path_collides() -> None:
    sp = Workpiece('w', (SphereFeature('s', C, 0.004),))
    x = np.array([1.0, 0.0, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    clear = 0.004 + R_TIP
    starts = np.array([C - 0.01 * x, C - 0.01 * x + (clear + 1e-9) * z,
                       C - 0.01 * x + (clear - 1e-9) * z, C + 0.001 * x, C - 0.01 * x])
    ends = np.array([C + 0.01 * x, C + 0.01 * x + (clear + 1e-9) * z,
                     C + 0.01 * x + (clear - 1e-9) * z, C + 0.001 * x, C - 0.0045 * x])
    assert path_collides(sp, starts, ends, R_TIP).tolist() == [True, False, True, True, False]


# ------------------------------------------------------------------ bad files
BAD = [
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radius: -1}]}', r'^workpiece\.features\[0\]\.radius: must be > 0 m, got -1'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radiu: 1.0}]}', r'^workpiece\.features\[0\]\.radiu: unknown key'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4]}]}',
     r'^workpiece\.features\[0\]\.radius: missing'),
    ('workpiece: {name: w, features: [{name: b, kind: cone}]}',
     r'^workpiece\.features\[0\]\.kind: must be one of'),
    ('workpiece: {name: w, features: [{kind: sphere}]}',
     r'^workpiece\.features\[0\]\.name: missing'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0], radius: 1.0}]}',
     r'^workpiece\.features\[0\]\.centre: must be a list of 3 numbers'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, .nan], '
     'radius: 1.0}]}', r'^workpiece\.features\[0\]\.centre\[2\]: must be finite'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radius: 4e-3}]}', r'^workpiece\.features\[0\]\.radius: must be a number.*with a dot'),
    ('workpiece: {name: w, features: [{name: t, kind: plane, point: [0, 0, 0.4], '
     'normal: [0, 0, 0], size: [0.01, 0.01]}]}',
     r'^workpiece\.features\[0\]\.normal: must be a non-zero direction'),
    ('workpiece: {name: w, features: [{name: t, kind: plane, point: [0, 0, 0.4], '
     'normal: [0, 0, -1], size: [0.01, 0.0]}]}',
     r'^workpiece\.features\[0\]\.size\[1\]: must be > 0'),
    ('workpiece: {name: w, features: [{name: t, kind: plane, point: [0, 0, 0.4], '
     'normal: [0, 0, -1], size: [0.01, 0.01], u_axis: [0, 0, 1]}]}',
     r'^workpiece\.features\[0\]\.u_axis: must be perpendicular'),
    ('workpiece: {name: w, features: [{name: h, kind: cylinder, point: [0, 0, 0.4], '
     'axis: [0, 0, 1], radius: 0.003, length: 0.01, inner: yes please}]}',
     r'^workpiece\.features\[0\]\.inner: must be true'),
    ('workpiece: {name: w, features: [{name: h, kind: cylinder, point: [0, 0, 0.4], '
     'axis: [0, 0, 1], radius: 0.003, length: 0.01, inner: false, wall: 0.001}]}',
     r'^workpiece\.features\[0\]\.wall: only a hole'),
    ('workpiece: {name: w, features: [{name: b, kind: box, centre: [0, 0, 0.4], '
     'size: [0.01, 0.01, 0.01], axes: [[1, 0, 0], [1, 0, 0], [0, 0, 1]]}]}',
     r'^workpiece\.features\[0\]\.axes: rows must be orthonormal'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radius: 0.004, form: {lobing_amplitud: 1.0e-6}}]}',
     r'^workpiece\.features\[0\]\.form\.lobing_amplitud: unknown key'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radius: 0.004, form: {lobing_count: 2.5}}]}',
     r'^workpiece\.features\[0\]\.form\.lobing_count: must be an integer'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radius: 0.004, form: {lobing_amplitude: 1.0e-4, lobing_count: 50}}]}',
     r'^workpiece\.features\[0\]\.form: slope bound'),
    ('workpiece: {name: w, features: [{name: b, kind: sphere, centre: [0, 0, 0.4], '
     'radius: 0.004}, {name: b, kind: sphere, centre: [0, 0, 0.41], radius: 0.004}]}',
     r'^workpiece\.features\[1\]\.name: duplicate'),
    ('workpiece: {name: w, features: []}', r'^workpiece\.features: must be a non-empty list'),
    ('workpiece: {name: w, features: [1]}', r'^workpiece\.features\[0\]: must be a mapping'),
    ('workpiece: {name: w, feature: []}', r'^workpiece\.feature: unknown key'),
    ('parts: {}', r'^workpiece: missing'),
    ('workpiece: {name: w, features: [&a {name: b}, *a]}', r'refused: YAML aliases'),
    ('workpiece: [', r'not valid YAML'),
]


@pytest.mark.parametrize(('text', 'match'), BAD)
def test_bad_file_gives_one_line_naming_the_key(tmp_path: object, text: str,
                                                match: str) -> None:
    path = tmp_path / 'w.yaml'  # type: ignore[operator]
    path.write_text(text + '\n')
    with pytest.raises(WorkpieceError, match=match) as info:
        load_workpiece(path)
    assert '\n' not in str(info.value) or 'not valid YAML' in str(info.value)


def test_missing_file() -> None:
    with pytest.raises(WorkpieceError, match='cannot read workpiece'):
        load_workpiece(REPO / 'config' / 'workpieces' / 'nonexistent.yaml')


def test_bad_call_arguments() -> None:
    wp = Workpiece('w', (EXACT[0],))
    with pytest.raises(ValueError, match='unit vectors'):
        touch(wp, C, [0.0, 0.0, 2.0], R_TIP, 0.01)
    with pytest.raises(ValueError, match='tip_radius'):
        touch(wp, C, [0.0, 0.0, 1.0], -1.0, 0.01)
    with pytest.raises(ValueError, match='max_travel'):
        touch(wp, C, [0.0, 0.0, 1.0], R_TIP, math.nan)
    with pytest.raises(ValueError, match='number of probe points'):
        EXACT[0].probe_points(0)
    with pytest.raises(WorkpieceError, match='faces away'):
        PlaneFeature('p', C, [0.0, 0.0, 1.0], [0.01, 0.01]).probe_points(3)


# ---------------------------------------------------------- shipped workpieces
def test_the_four_shipped_workpieces() -> None:
    names = {p.stem for p in WORKPIECES}
    assert {'reference_sphere', 'ring_gauge', 'gauge_block', 'test_part'} <= names
    part = load_workpiece(REPO / 'config' / 'workpieces' / 'test_part.yaml')
    kinds = {f.name: f.kind for f in part.features}
    assert kinds == {'top': 'plane', 'step': 'plane', 'bore': 'cylinder', 'boss': 'cylinder',
                     'ball': 'sphere'}
    bore, boss = part.feature('bore'), part.feature('boss')
    assert isinstance(bore, CylinderFeature) and isinstance(boss, CylinderFeature)
    assert bore.inner and not boss.inner
    top, step = part.feature('top'), part.feature('step')
    assert isinstance(top, PlaneFeature) and isinstance(step, PlaneFeature)
    assert np.allclose(top.normal, step.normal)
    assert step.point[2] - top.point[2] == pytest.approx(0.005, abs=1e-15)


@pytest.mark.parametrize('path', WORKPIECES, ids=lambda p: p.stem)
def test_shipped_workpiece_probe_points_are_reachable(path: object) -> None:
    """Every probing point (approach, touch, search end, retract) is inside the 100 mm work
    envelope and reachable by the default machine (l_min <= l <= l_max)."""
    wp = load_workpiece(path)  # type: ignore[arg-type]
    geometry = load_config(CONFIG).geometry
    probe = TouchProbe()
    for feature in wp.features:
        pts, nrm = feature.probe_points(25)
        assert pts.shape == (25, 3) and (nrm[:, 2] <= 1e-12).all()
        assert np.abs(np.linalg.norm(nrm, axis=1) - 1.0).max() <= 1e-12
        assert np.abs(feature.nominal_distance(pts)).max() <= 1e-15
        r = probe.tip_radius
        centres = np.concatenate([
            pts + nrm * (r + probe.approach_distance),             # approach
            pts + nrm * r,                                        # touch
            pts + nrm * (r - probe.search_distance),              # search end
            pts + nrm * (r + probe.retract_distance)])            # retract
        assert (np.abs(centres[:, :2]) <= 0.05).all(), feature.name
        assert ((centres[:, 2] >= 0.35) & (centres[:, 2] <= 0.45)).all(), feature.name
        lengths = inverse(centres, geometry) + np.asarray(geometry.leg_offset)
        assert ((lengths >= geometry.l_min) & (lengths <= geometry.l_max)).all(), feature.name
        # the approach points are outside the material, with room for the ball
        assert (wp.distance(pts + nrm * (r + probe.approach_distance)) > r).all(), feature.name


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
       st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_property_touch_on_the_shipped_test_part(u: list[float], v: list[float]) -> None:
    """Several formed features at once: the first touch is the nearest one along the ray."""
    part = load_workpiece(REPO / 'config' / 'workpieces' / 'test_part.yaml')
    lo, hi = part.bounds
    start = lo - 0.002 + (hi - lo + 0.004) * np.array(u)
    d = np.array(v)
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.0, 0.0, 1.0])
    d /= np.linalg.norm(d)
    _check_contacts(part, start[None], d[None], 0.08, 2e-12)


@pytest.mark.parametrize('n', [1, 2, 3, 5, 9, 12, 25, 40])
def test_probe_points_of_every_kind(n: int) -> None:
    for feature in EXACT + FORMED:
        pts, nrm = feature.probe_points(n)
        assert pts.shape == (n, 3) and nrm.shape == (n, 3), feature.name
        assert np.abs(feature.nominal_distance(pts)).max() <= 1e-15, feature.name
        assert (nrm[:, 2] <= 1e-12).all(), feature.name
        # the normal is the nominal surface's outward normal there
        outside = feature.nominal_distance(pts + 1e-6 * nrm)
        assert np.abs(outside - 1e-6).max() <= 1e-12, feature.name
        if n > 1:
            gaps = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n)
            assert gaps.min() > 1e-4, feature.name  # distinct, spread points
