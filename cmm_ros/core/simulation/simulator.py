"""The virtual machine behind the simulated interferometer (pure numpy).

A "true" geometry (nominal plus deviations drawn once, seeded, from the tolerances)
that nothing downstream knows; interferometer noise and picometre quantisation.
Motion of the platform and beam interruptions are modelled here too, so that the
driver node only adapts this model to ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import BoolArray, FloatArray
from ..model.geometry import Geometry
from ..model.kinematics import inverse, physical_lengths
from ..model.machines import draw_true_geometry

__all__ = ['draw_true_geometry', 'measure_legs', 'PICOMETRE', 'BeamSettings', 'Samples',
           'move_towards', 'VirtualMachine']


#: Quantum of a real interferometer head's output (integer picometres), m.
PICOMETRE = 1e-12


def measure_legs(points: Any, true_geometry: Geometry, rng: np.random.Generator, *,
                 noise_sigma: float = 1e-9, quantum: float = PICOMETRE) -> FloatArray:
    """Interferometer readings of the true machine at ``points``.

    Parameters
    ----------
    points : (N, 3) or (3,) array_like, m
        True probe positions.
    true_geometry : Geometry
    rng : numpy.random.Generator
    noise_sigma : float, m
        White noise standard deviation per reading (>= 0).
    quantum : float, m
        Output resolution (> 0): readings are rounded to integer multiples.

    Returns
    -------
    (N, 3) or (3,) float array, m
    """
    if not (noise_sigma >= 0.0 and np.isfinite(noise_sigma)):
        raise ValueError(f'noise_sigma must be finite and >= 0 m, got {noise_sigma!r}')
    if not (quantum > 0.0 and np.isfinite(quantum)):
        raise ValueError(f'quantum must be finite and > 0 m, got {quantum!r}')
    legs = inverse(points, true_geometry)
    legs = legs + rng.standard_normal(legs.shape) * noise_sigma
    return np.round(legs / quantum) * quantum


# ---------------------------------------------------------------------------- motion, beam
@dataclass(frozen=True)
class BeamSettings:
    """Beam interruptions of the interferometer heads (Poisson events).

    Parameters
    ----------
    rate : float, 1/s
        Mean number of interruptions per second over all three heads (0 = none).
    duration : float, s
        Length of each interruption; the interrupted leg's readings are NaN (invalid).
    """

    rate: float = 0.0
    duration: float = 0.01

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate >= 0.0):
            raise ValueError(f'beam interruption rate must be finite and >= 0 1/s, '
                             f'got {self.rate!r}')
        if not (math.isfinite(self.duration) and self.duration > 0.0):
            raise ValueError(f'beam interruption duration must be finite and > 0 s, '
                             f'got {self.duration!r}')


@dataclass
class Samples:
    """A batch of interferometer samples.

    Attributes
    ----------
    times : (N,) float array, s
        Sample times.
    positions : (N, 3) float array, m
        True probe positions (unknown downstream; for tests and summaries only).
    legs : (N, 3) float array, m
        Readings (noise, quantisation); NaN where the beam is interrupted.
    velocities : (N, 3) float array, m/s
        True leg rates dL_i/dt (noise-free); NaN where the beam is interrupted.
    beam_ok : (N, 3) bool array
        False where the leg's beam is interrupted.
    """

    times: FloatArray
    positions: FloatArray
    legs: FloatArray
    velocities: FloatArray
    beam_ok: BoolArray


def move_towards(start: Any, target: Any, max_speed: float, elapsed: Any) -> FloatArray:
    """Straight-line motion at bounded speed from ``start`` towards ``target``.

    Parameters
    ----------
    start, target : (3,) array_like, m
    max_speed : float, m/s
        > 0.
    elapsed : (N,) array_like, s
        Times since ``start`` (>= 0).

    Returns
    -------
    (N, 3) float array, m
        Positions; the platform stops exactly at ``target``.
    """
    if not (math.isfinite(max_speed) and max_speed > 0.0):
        raise ValueError(f'max_speed must be finite and > 0 m/s, got {max_speed!r}')
    p0 = np.asarray(start, dtype=float)
    delta = np.asarray(target, dtype=float) - p0
    dist = float(np.sqrt(delta @ delta))
    t = np.asarray(elapsed, dtype=float).reshape(-1)
    if dist == 0.0:
        return np.broadcast_to(p0, (t.size, 3)).copy()
    s = np.minimum(max_speed * np.maximum(t, 0.0), dist)
    return p0 + (s / dist)[:, None] * delta


class VirtualMachine:
    """The simulated tripod: true geometry, platform motion, interferometer heads.

    Pure numpy and deterministic for a given generator: :meth:`sample` advances the
    platform towards the last target at ``max_speed`` and returns the readings at the
    requested (increasing) sample times.

    Parameters
    ----------
    true_geometry : Geometry
        The machine as built (e.g. from :func:`draw_true_geometry`).
    rng : numpy.random.Generator
        Noise and beam interruptions.
    position : (3,) array_like, m
        Initial true probe position (must be reachable by the true geometry's kinematics).
    max_speed : float, m/s
    noise_sigma : float, m
    quantum : float, m
    beam : BeamSettings
    start_time : float, s
        Time of the initial position.
    """

    def __init__(self, true_geometry: Geometry, rng: np.random.Generator, *,
                 position: Any = (0.0, 0.0, 0.4), max_speed: float = 0.05,
                 noise_sigma: float = 1e-9, quantum: float = PICOMETRE,
                 beam: BeamSettings | None = None, start_time: float = 0.0):
        self.true_geometry = true_geometry
        self.rng = rng
        pos = np.asarray(position, dtype=float)
        if pos.shape != (3,) or not np.isfinite(pos).all() or pos[2] <= 0.0:
            raise ValueError(f'initial position must be 3 finite values with z > 0 m, '
                             f'got {position!r}')
        move_towards(pos, pos, max_speed, [0.0])  # validates max_speed
        measure_legs(pos, true_geometry, rng, noise_sigma=noise_sigma, quantum=quantum)
        self.max_speed = float(max_speed)
        self.noise_sigma = float(noise_sigma)
        self.quantum = float(quantum)
        self.beam = beam if beam is not None else BeamSettings()
        self._a, self._b = true_geometry.joint_offsets()
        self._segment_start = pos
        self._segment_time = float(start_time)
        self._target = pos.copy()
        self._last_time = float(start_time)
        self._beam_until = np.full(3, -math.inf)  # interruption end time per leg
        self.interruptions = 0

    @property
    def target(self) -> FloatArray:
        """(3,) current target, m."""
        return self._target.copy()

    def position_at(self, t: float) -> FloatArray:
        """(3,) true position at time ``t`` (s) on the current segment, m."""
        return move_towards(self._segment_start, self._target, self.max_speed,
                            [t - self._segment_time])[0]

    def set_target(self, target: Any, t: float) -> None:
        """Start moving towards ``target`` (3,) m from the position at time ``t`` (s)."""
        tgt = np.asarray(target, dtype=float)
        if tgt.shape != (3,) or not np.isfinite(tgt).all():
            raise ValueError(f'target must be 3 finite values in m, got {target!r}')
        self._segment_start = self.position_at(t)
        self._segment_time = float(t)
        self._target = tgt

    def sample(self, times: Any) -> Samples:
        """Readings at increasing sample times (s), shape (N,).

        Vectorised without per-sample Python; while the platform stands still over the
        whole batch (the common case between targets) the geometry is evaluated once and
        only the noise is drawn per sample. Results are the same either way.
        """
        t = np.asarray(times, dtype=float).reshape(-1)
        n = t.size
        if n > 1 and (t[1:] < t[:-1]).any():
            raise ValueError('sample times must be non-decreasing')
        # validated here as measure_legs does (live parameter updates)
        if not (self.noise_sigma >= 0.0 and np.isfinite(self.noise_sigma)):
            raise ValueError(f'noise_sigma must be finite and >= 0 m, got {self.noise_sigma!r}')
        if not (self.quantum > 0.0 and np.isfinite(self.quantum)):
            raise ValueError(f'quantum must be finite and > 0 m, got {self.quantum!r}')
        delta = self._target - self._segment_start
        dist = float(np.sqrt(delta @ delta))
        still = n > 0 and (dist == 0.0 or self.max_speed * max(float(t[0]) - self._segment_time,
                                                               0.0) >= dist)
        if still:  # one position for the whole batch, zero leg rates
            row = move_towards(self._segment_start, self._target, self.max_speed,
                               t[:1] - self._segment_time)
            pos = np.empty((n, 3))
            pos[:] = row
            exact = inverse(row, self.true_geometry)  # (1, 3), broadcast below
            rates = np.zeros((n, 3))
        else:
            pos = move_towards(self._segment_start, self._target, self.max_speed,
                               t - self._segment_time)
            moving = (self.max_speed * (t - self._segment_time) < dist)
            vel = np.zeros_like(pos)
            if dist > 0.0:
                vel[moving] = delta * (self.max_speed / dist)
            ux = pos[:, 0:1] - self._a
            uy = pos[:, 1:2] - self._b
            phys = physical_lengths(pos, self._a, self._b)
            exact = phys - np.asarray(self.true_geometry.leg_offset)  # = inverse(pos)
            rates = (ux * vel[:, 0:1] + uy * vel[:, 1:2] + pos[:, 2:3] * vel[:, 2:3]) / phys
        # measure_legs' arithmetic, in place: round((exact + noise * sigma) / q) * q
        legs = self.rng.standard_normal((n, 3))
        legs *= self.noise_sigma
        legs += exact
        legs /= self.quantum
        np.round(legs, out=legs)
        legs *= self.quantum
        ok = self._beam(t)
        if not ok.all():
            legs = np.where(ok, legs, np.nan)
            rates = np.where(ok, rates, np.nan)
        if n:
            self._last_time = float(t[-1])
        return Samples(t, pos, legs, rates, ok)

    def _beam(self, t: FloatArray) -> BoolArray:
        """(N, 3) beam status at times ``t``; draws new interruptions since the last batch."""
        # interruptions that started in an earlier batch and are still running
        ok = t[:, None] >= self._beam_until[None, :]
        if t.size and self.beam.rate > 0.0:
            span = max(float(t[-1]) - self._last_time, 0.0)
            n = int(self.rng.poisson(self.beam.rate * span))
            for start in np.sort(self._last_time + self.rng.uniform(0.0, span, n)):
                leg = int(self.rng.integers(3))
                end = float(start) + self.beam.duration
                ok[(t >= start) & (t < end), leg] = False
                self._beam_until[leg] = max(self._beam_until[leg], end)
                self.interruptions += 1
        return ok
