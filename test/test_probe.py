"""The touch-trigger probe model and simulated probing on the virtual machine."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import CONFIG, REPO

from cmm_ros.core.measure.probe import (
    COLLISION,
    CONTACT,
    SURFACE_NOT_FOUND,
    TouchProbe,
    plan_probing,
    simulate_probing,
)
from cmm_ros.core.measure.workpiece import SphereFeature, Workpiece, load_workpiece
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import forward
from cmm_ros.core.simulation.simulator import draw_true_geometry

PART = REPO / 'config' / 'workpieces' / 'test_part.yaml'


def _horizontal(az: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=1)


def test_pretravel_lobing_and_mean() -> None:
    probe = TouchProbe(pretravel_amplitude=80e-9, pretravel_lobes=3, pretravel_mean=0.4e-6,
                       repeatability_sigma=0.0)
    az = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    p = probe.pretravel(_horizontal(az))
    assert np.abs(p - (0.4e-6 + 80e-9 * np.cos(3 * az))).max() <= 1e-18
    # along the stylus the lobing vanishes: the mean only
    assert probe.pretravel([[0.0, 0.0, 1.0]])[0] == pytest.approx(0.4e-6, abs=1e-18)
    assert probe.effective_tip_radius == pytest.approx(probe.tip_radius - 0.4e-6, abs=1e-18)


def test_trigger_offsets_statistics_match_the_stated_repeatability() -> None:
    probe = TouchProbe(repeatability_sigma=30e-9)
    d = np.tile([[0.6, 0.8, 0.0]], (20000, 1))
    e = probe.trigger_offsets(d, np.random.default_rng(0)) - probe.pretravel(d)
    n = e.size
    assert abs(e.mean()) <= 4 * 30e-9 / math.sqrt(n)
    assert abs(e.std() / 30e-9 - 1.0) <= 4 / math.sqrt(2 * n)
    again = probe.trigger_offsets(d, np.random.default_rng(0))
    assert np.array_equal(again - probe.pretravel(d), e)


def test_contact_covariance_is_rectangular_lobing_plus_normal_repeatability() -> None:
    probe = TouchProbe(pretravel_amplitude=60e-9, repeatability_sigma=20e-9)
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    cov = probe.contact_covariance(d)
    h = np.array([1.0, 0.0, 0.6])
    var = (60e-9 * h) ** 2 / 3 + (20e-9) ** 2
    assert np.allclose(cov, var[:, None, None] * d[:, :, None] * d[:, None, :], rtol=0,
                       atol=1e-30)
    # the lobing part (with the mean removed by qualification) lies within the stated bound
    az = np.linspace(0, 2 * np.pi, 1000)
    lob = probe.pretravel(_horizontal(az)) - probe.pretravel_mean
    assert np.abs(lob).max() <= 60e-9 * (1 + 1e-12)


def test_bad_probe_parameters() -> None:
    with pytest.raises(ValueError, match='tip_radius'):
        TouchProbe(tip_radius=0.0)
    with pytest.raises(ValueError, match='speed'):
        TouchProbe(speed=-1.0)
    with pytest.raises(ValueError, match='pretravel_lobes'):
        TouchProbe(pretravel_lobes=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match='repeatability_sigma'):
        TouchProbe(repeatability_sigma=math.nan)
    with pytest.raises(ValueError, match='normals must be unit'):
        simulate_probing(Workpiece('w', (SphereFeature('s', [0, 0, 0.4], 0.004),)), Geometry(),
                         [[0, 0, 0.396]], [[0, 0, -2.0]], TouchProbe(),
                         np.random.default_rng(0))


@pytest.mark.parametrize('name', ['top', 'step', 'bore', 'boss', 'ball'])
def test_zero_noise_probing_on_the_nominal_machine_reproduces_the_true_contacts(
        name: str) -> None:
    part = load_workpiece(PART)
    geometry = load_config(CONFIG).geometry
    pts, nrm = part.feature(name).probe_points(16)
    probe = TouchProbe.ideal()
    res = simulate_probing(part, geometry, pts, nrm, probe, np.random.default_rng(1),
                           noise_sigma=0.0, clearance_z=0.390)
    assert (res.outcome == CONTACT).all() and res.found.all()
    centres = forward(res.legs, geometry)
    assert np.abs(centres - res.true_centres).max() <= 1e-9
    # the true centre is at the tip radius from the true surface, on the search line
    assert np.abs(part.distance(res.true_centres) - probe.tip_radius).max() <= 2e-12
    approach = probe.approach_points(pts, nrm)
    off_line = np.cross(res.true_centres - approach, res.directions)
    assert np.abs(off_line).max() <= 1e-15
    assert np.abs(part.distance(res.true_contacts)).max() <= 1e-9
    assert np.allclose(res.directions, -nrm)


def test_probe_errors_reach_the_latched_legs() -> None:
    sphere = load_workpiece(REPO / 'config' / 'workpieces' / 'reference_sphere.yaml')
    geometry = Geometry()
    pts, nrm = sphere.features[0].probe_points(25)
    probe = TouchProbe(pretravel_amplitude=50e-9, pretravel_mean=0.3e-6,
                       repeatability_sigma=20e-9)
    res = simulate_probing(sphere, geometry, pts, nrm, probe, np.random.default_rng(2),
                           noise_sigma=0.0, clearance_z=0.390)
    assert res.found.all()
    depth = np.einsum('ij,ij->i', forward(res.legs, geometry) - res.true_centres,
                      res.directions)
    assert np.abs(depth - res.offsets).max() <= 1e-9
    assert np.abs(res.offsets - probe.pretravel(res.directions)).max() <= 6 * 20e-9
    # compensated with the qualified radius, the mean pretravel is gone
    surface = forward(res.legs, geometry) + probe.effective_tip_radius * res.directions
    lobing = probe.pretravel(res.directions) - probe.pretravel_mean
    feature = sphere.features[0]
    assert isinstance(feature, SphereFeature)
    radial = np.linalg.norm(surface - feature.centre, axis=1)
    true_radius = np.linalg.norm(res.true_contacts - feature.centre, axis=1)
    assert np.abs(radial - true_radius + lobing).max() <= 6 * 20e-9 + 1e-9


def test_true_machine_latches_its_own_legs() -> None:
    cfg = load_config(CONFIG)
    true = draw_true_geometry(cfg.geometry, cfg.tolerances, np.random.default_rng(7))
    part = load_workpiece(PART)
    pts, nrm = part.feature('ball').probe_points(9)
    res = simulate_probing(part, true, pts, nrm, TouchProbe.ideal(), np.random.default_rng(0),
                           noise_sigma=0.0, clearance_z=0.390)
    assert np.abs(forward(res.legs, true) - res.true_centres).max() <= 1e-9
    # the nominal machine's kinematics sees the machine's geometry errors (um, not nm)
    err = np.linalg.norm(forward(res.legs, cfg.geometry) - res.true_centres, axis=1)
    assert 1e-8 < err.max() < 2e-5


def test_surface_not_found_and_collision() -> None:
    part = load_workpiece(PART)
    ball = part.feature('ball')
    pts, nrm = ball.probe_points(3)
    air = np.array([0.0, 0.030, 0.380])                    # nothing under it
    wrong = np.array([0.015, 0.015 + 0.003, 0.405])        # bore wall, normal into the wall
    points = np.array([pts[0], air, wrong, pts[1], pts[2]])
    normals = np.array([nrm[0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], nrm[1], nrm[2]])
    probe = TouchProbe.ideal()
    res = simulate_probing(part, Geometry(), points, normals, probe, np.random.default_rng(0),
                           noise_sigma=0.0, clearance_z=0.390)
    assert res.outcome.tolist() == [CONTACT, SURFACE_NOT_FOUND, COLLISION, CONTACT, CONTACT]
    assert np.isnan(res.legs[1:3]).all() and np.isfinite(res.legs[[0, 3, 4]]).all()
    assert res.n_not_found == 1 and res.n_collisions == 1
    assert not res.found[1:3].any()


def test_straight_goto_through_the_part_is_a_collision_and_nothing_moves() -> None:
    sphere = Workpiece('w', (SphereFeature('s', [0.0, 0.0, 0.4], 0.004),))
    x = np.array([1.0, 0.0, 0.0])
    n45 = np.array([-1.0, 0.0, -1.0]) / math.sqrt(2.0)
    points = np.array([[0.0, 0.0, 0.4] - 0.004 * x, [0.0, 0.0, 0.4] + 0.004 * x,
                       [0.0, 0.0, 0.4] + 0.004 * n45])
    normals = np.array([-x, x, n45])
    probe = TouchProbe.ideal()
    res = simulate_probing(sphere, Geometry(), points, normals, probe, np.random.default_rng(0),
                           noise_sigma=0.0)
    # from the -x side straight to the +x side runs through the sphere; the third point's
    # GoTo starts where the probe still is (after the first point): the chord between the
    # two approach points 45 deg apart passes 5.25 cos(22.5 deg) = 4.85 mm from the centre,
    # clear of the 4.25 mm the ball needs
    assert res.outcome.tolist() == [CONTACT, COLLISION, CONTACT]
    # via a clearance height all three are probed
    res = simulate_probing(sphere, Geometry(), points, normals, probe, np.random.default_rng(0),
                           noise_sigma=0.0, clearance_z=0.390)
    assert res.outcome.tolist() == [CONTACT] * 3
    # a start position inside the material refuses the first GoTo
    res = simulate_probing(sphere, Geometry(), points[:1], normals[:1], probe,
                           np.random.default_rng(0), start=[0.0, 0.0, 0.4])
    assert res.outcome.tolist() == [COLLISION]


def test_a_plan_is_reused_across_machines_and_draws() -> None:
    part = load_workpiece(PART)
    pts, nrm = part.feature('bore').probe_points(12)
    probe = TouchProbe()
    plan = plan_probing(part, pts, nrm, probe, clearance_z=0.390)
    cfg = load_config(CONFIG)
    for seed in range(3):
        true = draw_true_geometry(cfg.geometry, cfg.tolerances, np.random.default_rng(seed))
        a = simulate_probing(part, true, pts, nrm, probe, np.random.default_rng(seed),
                             clearance_z=0.390)
        b = simulate_probing(part, true, pts, nrm, probe, np.random.default_rng(seed),
                             plan=plan)
        assert np.array_equal(a.legs, b.legs) and np.array_equal(a.outcome, b.outcome)
    with pytest.raises(ValueError, match='plan was made for other points'):
        simulate_probing(part, cfg.geometry, pts[:6], nrm[:6], probe, np.random.default_rng(0),
                         plan=plan)
