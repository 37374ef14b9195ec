"""measure.alignment: PartFrame, the 3-2-1 alignment from fits, the best-fit frame.

A block in a known pose is probed (exact tip centres, tip radius 0.25 mm) on its top
face, a side face and an end face; the 3-2-1 alignment of the fits gives back the pose
to 1e-12 (m, and for the rotation's entries).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from cmm_ros.core.calibration.artifact import best_fit_rigid
from cmm_ros.core.measure.alignment import (
    AlignmentError,
    PartFrame,
    align_321,
    best_fit_frame,
)
from cmm_ros.core.measure.features import fit_line, fit_plane, fit_point

TIP = 2.5e-4
EXACT = 1e-12


def rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_frame(rng: np.random.Generator) -> PartFrame:
    return PartFrame(rotation(rng), np.array([0.0, 0.0, 0.4]) + rng.uniform(-0.02, 0.02, 3))


def probe_block(frame: PartFrame, rng: np.random.Generator, noise: float = 0.0):
    """Tip centres and directions (cmm_frame) on a block x in [0, 10], y in [0, 8],
    z in [-5, 0] mm of the part: top face (z = 0), side face (y = 0), end face (x = 0)."""
    def probe(surface_part, outward_part):
        pts = frame.to_machine(surface_part) + TIP * frame.vectors_to_machine(outward_part)
        dirs = np.broadcast_to(-frame.vectors_to_machine(outward_part), pts.shape)
        return pts + rng.normal(scale=noise, size=pts.shape) if noise else pts, dirs

    uv = rng.uniform([1e-3, 1e-3], [9e-3, 7e-3], (12, 2))
    top = probe(np.column_stack([uv, np.zeros(12)]), np.array([0.0, 0.0, 1.0]))
    xs = np.linspace(1e-3, 9e-3, 5)
    side = probe(np.column_stack([xs, np.zeros(5), np.full(5, -2e-3)]),
                 np.array([0.0, -1.0, 0.0]))
    end = probe(np.array([[0.0, 4e-3, -2.5e-3]]), np.array([-1.0, 0.0, 0.0]))
    return top, side, end


def align_block(top, side, end) -> PartFrame:
    plane = fit_plane(top[0], TIP, top[1])
    line = fit_line(side[0], TIP, side[1], plane=plane)
    point = fit_point(end[0], TIP, end[1])
    return align_321(plane, line, point)


def test_part_frame_round_trip_and_vectors() -> None:
    rng = np.random.default_rng(1)
    f = random_frame(rng)
    x = rng.normal(size=(4, 5, 3))
    np.testing.assert_allclose(f.to_part(f.to_machine(x)), x, atol=1e-15)
    np.testing.assert_allclose(f.to_machine([0.0, 0.0, 0.0]), f.origin, atol=0)
    np.testing.assert_allclose(f.vectors_to_machine(np.eye(3)), f.axes, atol=1e-15)
    np.testing.assert_allclose(f.vectors_to_part(f.vectors_to_machine(x)), x, atol=1e-15)
    inv = f.inverse()
    np.testing.assert_allclose(inv.to_machine(x), f.to_part(x), atol=1e-15)
    assert np.array_equal(PartFrame.identity().to_machine(x), x)


def test_part_frame_refuses_non_rotations() -> None:
    with pytest.raises(AlignmentError, match='proper rotation'):
        PartFrame(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(AlignmentError, match='proper rotation'):
        PartFrame(np.eye(3) * 1.001, np.zeros(3))
    with pytest.raises(AlignmentError, match=r'finite \(3, 3\)'):
        PartFrame(np.eye(2), np.zeros(3))
    with pytest.raises(AlignmentError, match=r'origin must be a finite \(3,\)'):
        PartFrame(np.eye(3), [0.0, np.nan, 0.0])
    with pytest.raises(AlignmentError, match=r'shape \(\.\.\., 3\)'):
        PartFrame.identity().to_machine(np.zeros((3, 2)))


def test_321_recovers_the_block_pose_exactly() -> None:
    rng = np.random.default_rng(2)
    true = random_frame(rng)
    got = align_block(*probe_block(true, rng))
    assert np.abs(got.rotation - true.rotation).max() < EXACT
    assert np.abs(got.origin - true.origin).max() < EXACT


@settings(max_examples=examples(30), deadline=None, derandomize=True)
@given(st.integers(min_value=0, max_value=2**32 - 1))
def test_321_any_pose_and_noisy_probing(seed: int) -> None:
    rng = np.random.default_rng(seed)
    true = random_frame(rng)
    got = align_block(*probe_block(true, rng, noise=1e-7))
    # 0.1 um noise over 8 mm baselines: a few 1e-5 rad, a few 0.1 um at the origin
    assert np.abs(got.rotation - true.rotation).max() < 2e-4
    assert np.abs(got.origin - true.origin).max() < 2e-6
    # the nominal block corner maps back to the part origin
    assert np.abs(got.to_part(true.origin)).max() < 2e-6


def test_321_sign_conventions() -> None:
    """z = the plane's outward normal; x = the line's direction (first -> last point)."""
    rng = np.random.default_rng(3)
    true = random_frame(rng)
    top, side, end = probe_block(true, rng)
    reversed_side = (side[0][::-1], side[1][::-1])
    got = align_block(top, reversed_side, end)
    np.testing.assert_allclose(got.rotation[:, 0], -true.rotation[:, 0], atol=EXACT)
    np.testing.assert_allclose(got.rotation[:, 2], true.rotation[:, 2], atol=EXACT)
    # the material is below the datum face: every top-face tip centre at z_part = +TIP
    np.testing.assert_allclose(got.to_part(top[0])[:, 2], TIP, atol=EXACT)


def test_321_with_a_3d_line_projects_it_into_the_plane() -> None:
    rng = np.random.default_rng(4)
    true = random_frame(rng)
    top, side, end = probe_block(true, rng)
    plane = fit_plane(top[0], TIP, top[1])
    tilted = side[0] + np.linspace(0.0, 1e-4, 5)[:, None] * true.rotation[:, 2]  # climbs in z
    got = align_321(plane, fit_line(tilted, TIP, side[1]), fit_point(end[0], TIP, end[1]))
    np.testing.assert_allclose(got.rotation[:, 2], true.rotation[:, 2], atol=EXACT)
    assert abs(got.rotation[:, 0] @ true.rotation[:, 2]) < EXACT


def test_321_refusals() -> None:
    rng = np.random.default_rng(5)
    true = random_frame(rng)
    top, side, end = probe_block(true, rng)
    plane = fit_plane(top[0], TIP, top[1])
    z = true.rotation[:, 2]
    vertical = fit_line(end[0] + np.linspace(0, 3e-3, 4)[:, None] * z)
    with pytest.raises(AlignmentError, match='along the primary plane normal'):
        align_321(plane, vertical, end[0][0])
    batch = fit_plane(np.stack([top[0], top[0]]), TIP, top[1])
    line = fit_line(side[0], TIP, side[1], plane=plane)
    with pytest.raises(AlignmentError, match='single fit, not a batch'):
        align_321(batch, line, end[0][0])


def test_best_fit_frame_is_kabsch_and_maps_nominal_onto_measured() -> None:
    rng = np.random.default_rng(6)
    true = random_frame(rng)
    nominal = rng.uniform(-5e-3, 5e-3, (7, 3))
    f = best_fit_frame(nominal, true.to_machine(nominal))
    assert np.abs(f.rotation - true.rotation).max() < EXACT
    assert np.abs(f.origin - true.origin).max() < EXACT
    noisy = true.to_machine(nominal) + rng.normal(scale=1e-6, size=(7, 3))
    g = best_fit_frame(nominal, noisy)
    r, t = best_fit_rigid(nominal, noisy)
    assert np.array_equal(g.rotation, r) and np.array_equal(g.origin, t)
    # least squares: any small perturbation of the frame fits worse
    base = np.sum((g.to_machine(nominal) - noisy) ** 2)
    for axis in np.eye(3):
        for eps in (1e-6, -1e-6):
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]],
                          [-axis[1], axis[0], 0]]) * eps
            turned = PartFrame(g.rotation @ (np.eye(3) + k + k @ k / 2), g.origin)
            moved = PartFrame(g.rotation, g.origin + eps * axis)
            assert np.sum((turned.to_machine(nominal) - noisy) ** 2) > base
            assert np.sum((moved.to_machine(nominal) - noisy) ** 2) > base


def test_best_fit_frame_refusals() -> None:
    line = np.linspace(0, 1e-3, 4)[:, None] * np.ones(3)
    with pytest.raises(AlignmentError, match='collinear'):
        best_fit_frame(line, line)
    with pytest.raises(AlignmentError, match='N >= 3'):
        best_fit_frame(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(AlignmentError, match='must be finite'):
        best_fit_frame(np.full((3, 3), np.nan), np.zeros((3, 3)))
