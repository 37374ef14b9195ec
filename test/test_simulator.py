"""Virtual machine: bounded-speed motion, readings of the true geometry, beam interruptions."""

from __future__ import annotations

import numpy as np
import pytest

from cmm_ros.core.model.config import Tolerances
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import inverse
from cmm_ros.core.simulation.simulator import (
    BeamSettings,
    VirtualMachine,
    draw_true_geometry,
    measure_legs,
    move_towards,
)


def test_move_towards_bounded_speed_and_stops_at_target() -> None:
    t = np.linspace(0.0, 3.0, 301)
    pos = move_towards([0, 0, 0.4], [0.03, 0.04, 0.4], 0.025, t)  # 50 mm at 25 mm/s = 2 s
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() <= 0.025 * 0.01 * (1 + 1e-12)
    np.testing.assert_allclose(pos[t >= 2.0], [[0.03, 0.04, 0.4]] * int((t >= 2.0).sum()),
                               atol=1e-15)
    assert np.linalg.norm(pos[100] - [0, 0, 0.4]) == pytest.approx(0.025, rel=1e-12)
    with pytest.raises(ValueError, match='max_speed'):
        move_towards([0, 0, 0.4], [0, 0, 0.5], 0.0, [1.0])


def test_readings_follow_true_geometry_with_noise_and_quantum() -> None:
    nominal = Geometry()
    true = draw_true_geometry(nominal, Tolerances(), np.random.default_rng(1))
    vm = VirtualMachine(true, np.random.default_rng(2), position=[0.01, 0.0, 0.4],
                        noise_sigma=1e-9)
    s = vm.sample(np.arange(4000) / 1000.0)
    exact = inverse([0.01, 0.0, 0.4], true)
    resid = s.legs - exact
    n = resid.shape[0]
    # std of 4000 normal samples: relative standard error ~ 1/sqrt(2n) = 1.1 %, allow 5 sigma
    assert resid.std() == pytest.approx(1e-9, rel=5 / np.sqrt(2 * n * 3))
    assert abs(resid.mean()) < 5e-9 / np.sqrt(n * 3)
    np.testing.assert_allclose(s.legs / 1e-12, np.round(s.legs / 1e-12), atol=1e-3)
    assert np.all(s.velocities == 0.0)
    assert np.abs(inverse([0.01, 0.0, 0.4], nominal) - exact).max() > 1e-7


def test_moving_leg_rates_match_finite_differences() -> None:
    vm = VirtualMachine(Geometry(), np.random.default_rng(0), max_speed=0.05, noise_sigma=0.0,
                        quantum=1e-15)
    vm.set_target([0.04, -0.02, 0.43], 0.0)
    t = np.arange(0, 0.5, 1e-3)
    s = vm.sample(t)
    fd = np.gradient(s.legs, t, axis=0)
    np.testing.assert_allclose(s.velocities[1:-1], fd[1:-1], atol=1e-7)
    assert np.abs(np.linalg.norm(np.diff(s.positions, axis=0), axis=1) / 1e-3).max() \
        <= 0.05 * (1 + 1e-9)


def test_beam_interruptions_rate_and_reproducibility() -> None:
    def run(seed: int):
        vm = VirtualMachine(Geometry(), np.random.default_rng(seed),
                            beam=BeamSettings(rate=5.0, duration=0.01))
        oks = [vm.sample(np.arange(k * 100, (k + 1) * 100) / 1000.0).beam_ok for k in range(200)]
        return np.concatenate(oks), vm.interruptions
    ok, n = run(7)
    # 20 s at 5 /s: Poisson(100); 4 sigma bounds
    assert 60 <= n <= 140
    bad = (~ok).any(axis=1).mean()
    assert 0.5 * n * 0.01 / 20.0 < bad <= n * 0.01 / 20.0 + 1e-3
    ok2, n2 = run(7)
    assert n2 == n and np.array_equal(ok, ok2)


def test_interrupted_samples_are_nan_and_bad_inputs_refused() -> None:
    vm = VirtualMachine(Geometry(), np.random.default_rng(3),
                        beam=BeamSettings(rate=50.0, duration=0.05))
    s = vm.sample(np.arange(2000) / 1000.0)
    assert np.isnan(s.legs[~s.beam_ok]).all() and np.isfinite(s.legs[s.beam_ok]).all()
    with pytest.raises(ValueError, match='rate'):
        BeamSettings(rate=-1.0)
    with pytest.raises(ValueError, match='initial position'):
        VirtualMachine(Geometry(), np.random.default_rng(0), position=[0, 0, -0.1])
    with pytest.raises(ValueError, match='non-decreasing'):
        vm.sample([3.0, 2.5])
    with pytest.raises(ValueError, match='noise_sigma'):
        measure_legs([0, 0, 0.4], Geometry(), np.random.default_rng(0), noise_sigma=-1.0)
