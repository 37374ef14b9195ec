"""measure.features: least-squares fits of tip-centre points with tip compensation.

Exact data (tip-centre points generated from known material surfaces, inner and outer)
is fitted to 1e-12 m; rigid motions and permutations of the points move / leave the
fit; lobed data has the lobing's peak-to-valley as form; a batch equals a loop of
single fits. (test_features_independent checks the fits against a second solver.)
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _shared_fit_data import (
    EXACT,
    TIP,
    circle_data,
    cone_data,
    cylinder_data,
    cylinder_frame,
    place,
    plane_data,
    rotation,
    sphere_data,
    unit_rows,
    up_to_sign,
)
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from cmm_ros.core.measure.features import (
    FitError,
    fit_circle,
    fit_cone,
    fit_cylinder,
    fit_line,
    fit_plane,
    fit_point,
    fit_sphere,
)

SETTINGS = settings(max_examples=examples(25), deadline=None, derandomize=True)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def fitted_plane(rng, point, rot):
    return fit_plane(*plane_data(rng, point, rot)[:1], TIP, plane_data(rng, point, rot)[1])


def placed_data(seed, data, *shape, inner):
    """The generator of ``seed``, a random placement ``rot, point`` of it and the exact data
    ``data(rng, point, rot, *shape, inner)`` (tip centres, approach directions) there."""
    rng = np.random.default_rng(seed)
    rot, point = place(rng)
    pts, dirs = data(rng, point, rot, *shape, inner)
    return rng, rot, point, pts, dirs


# ------------------------------------------------------------------ exact fits
@pytest.mark.parametrize('inner', [False, True])
def test_sphere_exact(inner: bool) -> None:
    rng = np.random.default_rng(1)
    centre = np.array([0.004, -0.003, 0.41])
    pts, dirs = sphere_data(rng, centre, 1e-3, inner)
    for f in (fit_sphere(pts, TIP, dirs), fit_sphere(pts, TIP, inner=inner)):
        assert f.inner is inner
        assert np.abs(f.centre - centre).max() < EXACT
        assert abs(f.radius - 1e-3) < EXACT
        assert abs(f.diameter - 2e-3) < 2 * EXACT
        assert np.abs(f.residuals).max() < EXACT and 0.0 <= f.form < EXACT
        assert f.n == 25 and f.tip_radius == TIP


@pytest.mark.parametrize('inner', [False, True])
def test_cylinder_exact(inner: bool) -> None:
    _, rot, point, pts, dirs = placed_data(2, cylinder_data, 1.5e-3, inner=inner)
    f = fit_cylinder(pts, TIP, dirs)
    ax = rot[:, 2]
    assert f.inner is inner
    assert up_to_sign(f.axis, ax) < EXACT
    assert f.axis[2] <= 0.0                       # the documented orientation: towards -z
    off_axis = (f.point - point) - ((f.point - point) @ ax) * ax
    assert np.abs(off_axis).max() < EXACT
    # the reported point is the foot of the points' centroid on the axis
    assert abs((pts.mean(axis=0) - f.point) @ ax) < EXACT
    assert abs(f.radius - 1.5e-3) < EXACT and f.form < EXACT


@pytest.mark.parametrize('inner', [False, True])
def test_cone_exact(inner: bool) -> None:
    theta = 0.4
    _, rot, point, pts, dirs = placed_data(3, cone_data, 1.5e-3, theta, inner=inner)
    f = fit_cone(pts, TIP, dirs)
    ax = rot[:, 2]
    assert f.inner is inner
    assert np.abs(f.axis - ax).max() < EXACT      # apex -> opening: radius grows along +ax
    assert abs(f.half_angle - theta) < EXACT
    h = (f.point - point) @ ax
    assert np.abs((f.point - point) - h * ax).max() < EXACT
    assert abs(f.radius - (1.5e-3 + h * np.tan(theta))) < EXACT
    apex = point - 1.5e-3 / np.tan(theta) * ax
    assert np.abs(f.apex - apex).max() < 1e-11   # extrapolated by 1/tan(theta) ~ 2.3
    assert f.form < EXACT


@pytest.mark.parametrize('inner', [False, True])
def test_circle_exact_in_own_plane_and_given_plane(inner: bool) -> None:
    rng, rot, centre, pts, dirs = placed_data(4, circle_data, 2e-3, inner=inner)
    f = fit_circle(pts, TIP, dirs)
    assert f.inner is inner
    assert np.abs(f.centre - centre).max() < EXACT
    assert abs(f.radius - 2e-3) < EXACT and f.form < EXACT
    assert up_to_sign(f.normal, rot[:, 2]) < EXACT and f.normal[2] <= 0.0
    # a given plane, the points lifted off it along its normal: same circle, in the plane
    plane = fitted_plane(rng, centre + 1e-3 * rot[:, 2], rot)
    lifted = pts + rng.uniform(-1e-4, 1e-4, (len(pts), 1)) * rot[:, 2]
    g = fit_circle(lifted, TIP, inner=inner, plane=plane)
    assert np.abs(g.centre - (centre + 1e-3 * rot[:, 2])).max() < EXACT
    assert abs(g.radius - 2e-3) < EXACT and g.form < EXACT
    assert np.array_equal(g.normal, plane.normal)


def test_plane_exact_and_normal_out_of_material() -> None:
    rng = np.random.default_rng(5)
    rot, point = place(rng)
    pts, dirs = plane_data(rng, point, rot)
    f = fit_plane(pts, TIP, dirs)
    assert np.abs(f.normal - rot[:, 2]).max() < EXACT
    assert abs(f.normal @ (f.point - point)) < EXACT
    assert abs(f.offset - rot[:, 2] @ point) < EXACT
    assert f.form < EXACT and f.flatness == f.form
    # the same tip centres probed from the other side: the material is on the other side
    g = fit_plane(pts, TIP, -dirs)
    assert np.abs(g.normal + rot[:, 2]).max() < EXACT
    assert abs(g.normal @ (g.point - point) + 2 * TIP) < EXACT


def test_plane_without_directions_faces_minus_z() -> None:
    rng = np.random.default_rng(6)
    rot, point = place(rng)
    pts, _ = plane_data(rng, point, rot, r=0.0)
    f = fit_plane(pts)
    assert f.normal[2] < 0.0 and up_to_sign(f.normal, rot[:, 2]) < EXACT


def test_line_in_plane_exact() -> None:
    """The secondary datum of a 3-2-1 alignment: a side face probed horizontally."""
    rng = np.random.default_rng(7)
    rot, point = place(rng)
    top = fitted_plane(rng, point, rot)
    x = np.linspace(-2e-3, 2e-3, 6)
    side = -rot[:, 1]                              # outward normal of the side face
    surface = point + x[:, None] * rot[:, 0] + 1e-3 * side - 0.3e-3 * rot[:, 2]
    pts = surface + TIP * side
    f = fit_line(pts, TIP, np.tile(-side, (6, 1)), plane=top)
    assert np.abs(f.direction - rot[:, 0]).max() < EXACT        # first -> last point
    assert np.abs(f.normal - side).max() < EXACT
    assert np.array_equal(f.plane_normal, top.normal)
    # on the material line, in the plane
    assert abs((f.point - point) @ rot[:, 2]) < EXACT
    assert abs((f.point - point) @ side - 1e-3) < EXACT
    assert f.form < EXACT and f.straightness == f.form
    rev = fit_line(pts[::-1], TIP, np.tile(-side, (6, 1)), plane=top)
    assert np.abs(rev.direction + rot[:, 0]).max() < EXACT


def test_line_3d_exact_with_and_without_directions() -> None:
    rng = np.random.default_rng(8)
    rot, point = place(rng)
    t = np.sort(rng.uniform(-3e-3, 3e-3, 9))
    side = rot[:, 1]
    pts = point + t[:, None] * rot[:, 0] + TIP * side
    f = fit_line(pts, TIP, np.tile(-side, (9, 1)))
    assert np.abs(f.direction - rot[:, 0]).max() < EXACT
    off = (f.point - point) - ((f.point - point) @ rot[:, 0]) * rot[:, 0]
    assert np.abs(off).max() < EXACT
    g = fit_line(pts)
    assert g.normal is None and np.abs(g.residuals).max() < EXACT
    assert abs((g.point - point) @ side - TIP) < EXACT   # uncompensated: the tip-centre line


def test_point_exact() -> None:
    rng = np.random.default_rng(9)
    rot, point = place(rng)
    d = unit_rows(rng.normal(size=(1, 3)))
    f = fit_point(point - TIP * d, TIP, d)
    assert np.abs(f.position - point).max() < EXACT and f.form == 0.0 and f.n == 1
    g = fit_point([point + [1e-6, 0, 0], point - [1e-6, 0, 0]])
    assert np.abs(g.position - point).max() < EXACT and abs(g.form - 2e-6) < EXACT


@pytest.mark.parametrize('inner', [False, True])
def test_residual_sign_is_positive_outside_the_material(inner: bool) -> None:
    rng = np.random.default_rng(10)
    rot, point = place(rng)
    pts, dirs = cylinder_data(rng, point, rot, 1e-3, inner, n=40)
    pts[0] -= 1e-6 * dirs[0]                 # moved against the approach: out of material
    assert np.argmax(fit_cylinder(pts, TIP, dirs).residuals) == 0
    sp, sd = sphere_data(rng, point, 1e-3, inner, n=40)
    sp[0] -= 1e-6 * sd[0]
    assert np.argmax(fit_sphere(sp, TIP, sd).residuals) == 0
    cp, cd = circle_data(rng, point, rot, 1e-3, inner, n=40)
    cp[0] -= 1e-6 * cd[0]
    assert np.argmax(fit_circle(cp, TIP, cd).residuals) == 0
    pp, pd = plane_data(rng, point, rot, n=40)
    pp[0] -= 1e-6 * pd[0]
    assert np.argmax(fit_plane(pp, TIP, pd).residuals) == 0


# ------------------------------------------------------------------ lobed form
A_LOBE = 3e-6   # m


@pytest.mark.parametrize('lobes', [3, 5])
def test_lobed_circle_cylinder_sphere_form_is_peak_to_valley(lobes: int) -> None:
    """Radial lobing a cos(k phi) sampled at 2k*m even azimuths (peaks and valleys hit):
    the least-squares feature is the nominal one and the form is 2a. Tip centres offset
    along the nominal normal (the model the compensation assumes)."""
    rng = np.random.default_rng(11)
    rot, centre = place(rng)
    e1, e2, ax = cylinder_frame(rot)
    phi = np.arange(4 * lobes) * 2 * np.pi / (4 * lobes)
    radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    rad = 1e-3 + A_LOBE * np.cos(lobes * phi)
    ring = centre + (rad + TIP)[:, None] * radial
    c = fit_circle(ring, TIP, -radial)
    assert abs(c.form - 2 * A_LOBE) < EXACT and abs(c.radius - 1e-3) < EXACT
    cyl_pts = np.concatenate([ring + h * ax for h in (-1e-3, 0.0, 1e-3)])
    cyl = fit_cylinder(cyl_pts, TIP, np.tile(-radial, (3, 1)))
    assert abs(cyl.cylindricity - 2 * A_LOBE) < EXACT and abs(cyl.radius - 1e-3) < EXACT
    sph, dirs = [], []
    for lat in (-0.6, -0.2, 0.3):      # azimuthal lobing on three latitude circles
        u = np.cos(lat) * radial + np.sin(lat) * ax
        sph.append(centre + (rad + TIP)[:, None] * u)
        dirs.append(-u)
    s = fit_sphere(np.concatenate(sph), TIP, np.concatenate(dirs))
    assert abs(s.sphericity - 2 * A_LOBE) < EXACT and abs(s.radius - 1e-3) < EXACT
    assert np.abs(s.centre - centre).max() < EXACT


def test_lobed_plane_and_line_form_is_peak_to_valley() -> None:
    rng = np.random.default_rng(12)
    rot, point = place(rng)
    x = np.linspace(-2e-3, 2e-3, 17)             # symmetric grid, whole periods
    xx, yy = np.meshgrid(x, x[::2])
    dev = A_LOBE * np.cos(2 * np.pi * 2 * xx / 4e-3)
    n = rot[:, 2]
    pts = (point + xx.reshape(-1, 1) * rot[:, 0] + yy.reshape(-1, 1) * rot[:, 1]
           + (dev.reshape(-1, 1) + TIP) * n)
    f = fit_plane(pts, TIP, np.tile(-n, (len(pts), 1)))
    assert abs(f.flatness - 2 * A_LOBE) < EXACT
    line = pts[:17]
    g = fit_line(line, TIP, np.tile(-n, (17, 1)))
    assert abs(g.straightness - 2 * A_LOBE) < EXACT


# ------------------------------------------------------------------ refusals
@pytest.mark.parametrize(('fit', 'n'), [(fit_line, 1), (fit_plane, 2), (fit_circle, 2),
                                        (fit_sphere, 3), (fit_cylinder, 4), (fit_cone, 5)])
def test_too_few_points_refused(fit, n) -> None:
    rng = np.random.default_rng(13)
    with pytest.raises(FitError, match=f'needs at least {n + 1} points, got {n}'):
        fit(rng.normal(size=(n, 3)))


def test_degenerate_sets_refused() -> None:
    t = np.linspace(0, 1e-3, 5)[:, None]
    line = np.array([0.0, 0.0, 0.4]) + t * np.array([1.0, 2.0, 0.5])
    with pytest.raises(FitError, match='plane: the points are collinear'):
        fit_plane(line)
    with pytest.raises(FitError, match='circle: the points are collinear'):
        fit_circle(line)
    rng = np.random.default_rng(14)
    rot, centre = place(rng)
    ring, _ = circle_data(rng, centre, rot, 1e-3, False, r=0.0)
    with pytest.raises(FitError, match='sphere: the points are coplanar'):
        fit_sphere(ring)
    with pytest.raises(FitError, match='cylinder: the points are coplanar'):
        fit_cylinder(ring)
    with pytest.raises(FitError, match='cone: the points are coplanar'):
        fit_cone(np.concatenate([ring, ring[:2]]))
    # a 0.1 nm patch at z = 0.4 m: coplanar within the rounding of its coordinates
    patch = np.column_stack([rng.normal(scale=1e-10, size=(6, 2)), np.full(6, 0.4)])
    with pytest.raises(FitError, match='sphere: the points are coplanar'):
        fit_sphere(patch)
    with pytest.raises(FitError, match='beyond 1e.06 m: not a coordinate in metres'):
        fit_plane(ring * 1e9)
    spot = np.tile([0.01, 0.0, 0.4], (6, 1))
    for fit in (fit_line, fit_plane, fit_circle, fit_sphere, fit_cylinder, fit_cone):
        with pytest.raises(FitError, match='all points are in one spot'):
            fit(spot)
    with pytest.raises(FitError, match='in one spot'):
        fit_line(np.array([[0.0, 0.0, 0.4], [0.0, 0.0, 0.4]]))


def test_material_side_refusals() -> None:
    rng = np.random.default_rng(15)
    rot, point = place(rng)
    pts, dirs = plane_data(rng, point, rot)
    with pytest.raises(FitError, match='tip_radius > 0 needs the approach directions'):
        fit_plane(pts, TIP)
    with pytest.raises(FitError, match=r'needs the approach directions \(or inner=\)'):
        fit_sphere(sphere_data(rng, point, 1e-3, False)[0], TIP)
    tangential = np.tile(rot[:, 0], (len(pts), 1))
    with pytest.raises(FitError, match='tangential to the surface'):
        fit_plane(pts, TIP, tangential)
    sp, _ = sphere_data(rng, point, 1e-4, False, r=0.0)
    with pytest.raises(FitError, match='compensated .material. radius is <= 0'):
        fit_sphere(sp, TIP, inner=False)
    with pytest.raises(FitError, match='tip_radius must be finite and >= 0'):
        fit_plane(pts, -1.0, dirs)
    with pytest.raises(FitError, match=r'directions\[3\] is zero'):
        fit_plane(pts, TIP, np.where(np.arange(len(pts))[:, None] == 3, 0.0, dirs))
    bad = pts.copy()
    bad[2, 1] = np.nan
    with pytest.raises(FitError, match=r'points\[2, 1\] must be finite'):
        fit_plane(bad, TIP, dirs)
    with pytest.raises(FitError, match=r'shape \(\.\.\., N, 3\)'):
        fit_sphere(np.zeros((5, 2)))
    with pytest.raises(FitError, match='directions must broadcast'):
        fit_plane(pts, TIP, dirs[:3])


def test_batch_refusal_names_the_element() -> None:
    rng = np.random.default_rng(16)
    rot, centre = place(rng)
    pts, dirs = sphere_data(rng, centre, 1e-3, False)
    batch = np.stack([pts, pts, pts])
    batch[1] = batch[1, :1]
    with pytest.raises(FitError, match=r'one spot.*\(batch element \(1,\)\)'):
        fit_sphere(batch, TIP, dirs)


# ------------------------------------------------------------------ invariances
def _moved(rot, t, x):
    return x @ rot.T + t


@SETTINGS
@given(seeds, st.booleans())
def test_rigid_motion_invariance(seed: int, inner: bool) -> None:
    rng = np.random.default_rng(seed)
    rot0, centre = place(rng)
    motion = rotation(rng)
    shift = rng.uniform(-0.02, 0.02, 3)
    noise = lambda shape: rng.normal(scale=2e-7, size=shape)  # noqa: E731
    cases = [
        (fit_sphere, sphere_data(rng, centre, 1e-3, inner), ('centre',), (), ('radius',)),
        (fit_cylinder, cylinder_data(rng, centre, rot0, 1e-3, inner), ('point',),
         ('axis',), ('radius',)),
        (fit_cone, cone_data(rng, centre, rot0, 1e-3, 0.3, inner), ('point',), ('axis',),
         ('radius', 'half_angle')),
        (fit_circle, circle_data(rng, centre, rot0, 1e-3, inner), ('centre',), ('normal',),
         ('radius',)),
        (fit_plane, plane_data(rng, centre, rot0), ('point',), ('normal',), ()),
    ]
    for fit, (pts, dirs), positions, vectors, scalars in cases:
        pts = pts + noise(pts.shape)
        a = fit(pts, TIP, dirs)
        b = fit(_moved(motion, shift, pts), TIP, dirs @ motion.T)
        for name in positions:
            assert np.abs(_moved(motion, shift, getattr(a, name)) - getattr(b, name)).max() \
                < 1e-11, (fit.__name__, name)
        for name in vectors:
            moved = getattr(a, name) @ motion.T
            got = getattr(b, name)
            err = up_to_sign(moved, got) if fit in (fit_cylinder, fit_circle) \
                else np.abs(moved - got).max()
            assert err < 1e-9, (fit.__name__, name)
        for name in scalars:
            assert abs(getattr(a, name) - getattr(b, name)) < 1e-11, (fit.__name__, name)
        assert np.abs(np.sort(a.residuals) - np.sort(b.residuals)).max() < 1e-11
        assert a.inner is b.inner if hasattr(a, 'inner') else True


@SETTINGS
@given(seeds)
def test_permutation_invariance(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rot0, centre = place(rng)
    cases = [(fit_sphere, sphere_data(rng, centre, 1e-3, False), 'centre'),
             (fit_cylinder, cylinder_data(rng, centre, rot0, 1e-3, True), 'point'),
             (fit_cone, cone_data(rng, centre, rot0, 1e-3, 0.3, False), 'point'),
             (fit_circle, circle_data(rng, centre, rot0, 1e-3, True), 'centre'),
             (fit_plane, plane_data(rng, centre, rot0), 'point'),
             (fit_point, plane_data(rng, centre, rot0), 'position')]
    for fit, (pts, dirs), name in cases:
        pts = pts + rng.normal(scale=2e-7, size=pts.shape)
        perm = rng.permutation(len(pts))
        a, b = fit(pts, TIP, dirs), fit(pts[perm], TIP, dirs[perm])
        assert np.abs(getattr(a, name) - getattr(b, name)).max() < 1e-11, fit.__name__
        assert np.abs(a.residuals[perm] - b.residuals).max() < 1e-11, fit.__name__
    x = np.linspace(-2e-3, 2e-3, 8)
    pts = centre + x[:, None] * rot0[:, 0] + rng.normal(scale=2e-7, size=(8, 3))
    perm = rng.permutation(8)
    a, b = fit_line(pts), fit_line(pts[perm])
    assert up_to_sign(a.direction, b.direction) < 1e-9     # the sign follows first -> last
    assert np.abs(a.point - b.point).max() < 1e-11


# ------------------------------------------------------------------ batch = loop
def _assert_batch_equals_loop(batch, singles, names) -> None:
    for name in names:
        got = np.asarray(getattr(batch, name))
        want = np.stack([np.asarray(getattr(s, name)) for s in singles])
        np.testing.assert_allclose(got.reshape(want.shape), want, rtol=1e-15, atol=0, err_msg=name)


def test_batch_equals_loop() -> None:
    rng = np.random.default_rng(17)
    rot0, centre = place(rng)
    nb = 64
    pts, dirs = sphere_data(rng, centre, 1e-3, True)
    batch = pts + rng.normal(scale=1e-6, size=(nb,) + pts.shape)
    b = fit_sphere(batch, TIP, dirs)
    assert b.centre.shape == (nb, 3) and b.radius.shape == (nb,) and b.residuals.shape == (nb, 25)
    _assert_batch_equals_loop(b, [fit_sphere(x, TIP, dirs) for x in batch],
                              ('centre', 'radius', 'residuals', 'form', 'inner'))
    pts, dirs = plane_data(rng, centre, rot0)
    batch = (pts + rng.normal(scale=1e-6, size=(4, nb // 4) + pts.shape))
    b = fit_plane(batch, TIP, dirs)
    assert b.point.shape == (4, nb // 4, 3)
    _assert_batch_equals_loop(b, [fit_plane(x, TIP, dirs) for x in batch.reshape(nb, -1, 3)],
                              ('point', 'normal', 'residuals', 'form'))
    pts, dirs = circle_data(rng, centre, rot0, 1e-3, False)
    batch = pts + rng.normal(scale=1e-6, size=(nb,) + pts.shape)
    b = fit_circle(batch, TIP, dirs)
    _assert_batch_equals_loop(b, [fit_circle(x, TIP, dirs) for x in batch],
                              ('centre', 'normal', 'radius', 'residuals', 'form', 'inner'))
    planes = fitted_plane(rng, centre, rot0)
    b = fit_circle(batch, TIP, dirs, plane=planes)
    _assert_batch_equals_loop(b, [fit_circle(x, TIP, dirs, plane=planes) for x in batch],
                              ('centre', 'radius', 'residuals'))
    x = np.linspace(-2e-3, 2e-3, 7)
    side = rot0[:, 1]
    line = centre + x[:, None] * rot0[:, 0] + TIP * side
    batch = line + rng.normal(scale=1e-6, size=(nb, 7, 3))
    ldirs = np.tile(-side, (7, 1))
    b = fit_line(batch, TIP, ldirs)
    _assert_batch_equals_loop(b, [fit_line(x, TIP, ldirs) for x in batch],
                              ('point', 'direction', 'normal', 'residuals', 'form'))
    b = fit_point(batch, TIP, ldirs)
    _assert_batch_equals_loop(b, [fit_point(x, TIP, ldirs) for x in batch],
                              ('position', 'residuals', 'form'))
    pts, dirs = cylinder_data(rng, centre, rot0, 1e-3, False)
    batch = pts + rng.normal(scale=1e-6, size=(3,) + pts.shape)
    b = fit_cylinder(batch, TIP, dirs)
    _assert_batch_equals_loop(b, [fit_cylinder(x, TIP, dirs) for x in batch],
                              ('point', 'axis', 'radius', 'residuals', 'inner'))


def test_batched_in_plane_lines_take_their_own_planes() -> None:
    rng = np.random.default_rng(18)
    rot0, centre = place(rng)
    nb = 16
    pp, pd = plane_data(rng, centre, rot0)
    planes = fit_plane(pp + rng.normal(scale=1e-6, size=(nb,) + pp.shape), TIP, pd)
    x = np.linspace(-2e-3, 2e-3, 5)
    side = -rot0[:, 1]
    line = centre + x[:, None] * rot0[:, 0] + 1e-3 * side + TIP * side
    batch = line + rng.normal(scale=1e-6, size=(nb, 5, 3))
    ld = np.tile(-side, (5, 1))
    b = fit_line(batch, TIP, ld, plane=planes)
    singles = [fit_line(batch[i], TIP, ld, plane=_index_plane(planes, i)) for i in range(nb)]
    _assert_batch_equals_loop(b, singles, ('point', 'direction', 'normal', 'residuals'))
    assert np.abs(np.einsum('bi,bi->b', b.direction, planes.normal)).max() < 1e-15


def _index_plane(planes, i):
    from cmm_ros.core.measure.features import PlaneFit
    return PlaneFit(point=planes.point[i], normal=planes.normal[i],
                    residuals=planes.residuals[i], form=float(planes.form[i]), n=planes.n,
                    tip_radius=planes.tip_radius)


# ------------------------------------------------------------------ any input
finite = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False, width=64)
anyfloat = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=examples(150), deadline=None, derandomize=True)
@given(st.integers(min_value=1, max_value=9).flatmap(
    lambda n: st.tuples(st.lists(st.one_of(finite, anyfloat), min_size=3 * n,
                                 max_size=3 * n),
                        st.lists(finite, min_size=3 * n, max_size=3 * n))),
       st.sampled_from([0.0, TIP]), st.floats(min_value=-30, max_value=0))
def test_any_input_gives_a_finite_fit_or_a_fit_error(data, tip, log_scale) -> None:
    """Arbitrary numbers (scaled down to anything from 1e-30 to 1): a finite result or
    FitError, never another exception, a warning or a NaN."""
    raw, raw_dirs = data
    pts = np.array(raw).reshape(-1, 3) * 10.0 ** log_scale
    dirs = np.array(raw_dirs).reshape(-1, 3)
    for fit in (fit_point, fit_line, fit_plane, fit_circle, fit_sphere, fit_cylinder,
                fit_cone):
        for directions in (None, dirs):
            try:
                with np.errstate(over='raise', invalid='raise', divide='raise'), \
                        warnings.catch_warnings():
                    warnings.simplefilter('error')
                    out = fit(pts, tip, directions)
            except FitError:
                continue
            for name, value in vars(out).items():
                if value is not None and not isinstance(value, (bool, int)):
                    assert np.all(np.isfinite(np.asarray(value, dtype=float))), \
                        (fit.__name__, name)


def test_one_point_set_in_a_batch_of_planes() -> None:
    """Points (N, 3) with a batched plane (B,): a (B,) batch, each in its own plane."""
    rng = np.random.default_rng(22)
    rot0, centre = place(rng)
    pp, pd = plane_data(rng, centre, rot0)
    planes = fit_plane(pp + rng.normal(scale=1e-6, size=(5,) + pp.shape), TIP, pd)
    pts, dirs = circle_data(rng, centre, rot0, 1e-3, True)
    b = fit_circle(pts, TIP, dirs, plane=planes)
    assert b.centre.shape == (5, 3) and b.residuals.shape == (5, len(pts))
    for i in range(5):
        one = fit_circle(pts, TIP, dirs, plane=_index_plane(planes, i))
        np.testing.assert_allclose(b.centre[i], one.centre, rtol=1e-15, atol=0)
    x = np.linspace(-2e-3, 2e-3, 5)
    line = centre + x[:, None] * rot0[:, 0]
    assert fit_line(line, plane=planes).direction.shape == (5, 3)
    with pytest.raises(FitError, match='does not broadcast'):
        fit_circle(np.stack([pts] * 3), TIP, dirs, plane=planes)
