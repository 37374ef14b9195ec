"""A simulated :class:`~cmm_ros.ippdme.machine.Machine` for protocol tests and benchmarks.

Exact geometry, no ROS: a box-shaped volume in ``cmm_frame`` (default the 100 mm work
envelope, x and y within +-50 mm, z 350..450 mm), a set of spheres and planes as the
part, an ideal touch-trigger (the latched centre is where the ball first touches the
surface, plus optional seeded noise). Motion is instantaneous unless the machine is
*gated* (:meth:`SimulatedMachine.gate`): then every motion waits until
:meth:`SimulatedMachine.release` or :meth:`SimulatedMachine.abort`, so a test can act
while a move runs without depending on timing (:meth:`SimulatedMachine.wait_moving`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.arrays import FloatArray
from .machine import (
    MachineBase,
    MachineError,
    MotionAborted,
    PropLimits,
    PtMeasHit,
    PtMeasRequest,
    ToolLimits,
)

__all__ = ['SimulatedMachine', 'SimSphere', 'SimPlane', 'default_limits']

#: The sub-moves that wait at the gate: the first of every motion command.
_GATED = frozenset({'home', 'goto', 'approach'})


@dataclass(frozen=True)
class SimSphere:
    """A solid sphere: ``centre`` (3,) m, ``radius`` m."""

    centre: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class SimPlane:
    """A half-space of material below ``point`` (3,) along ``normal`` (3,) unit outward."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]


def default_limits() -> ToolLimits:
    """Tool property limits of the simulated machine (SI)."""
    return ToolLimits(
        goto_speed=PropLimits(0.010, 0.0001, 0.050),
        goto_accel=PropLimits(0.100, 0.001, 1.0),
        ptmeas_speed=PropLimits(0.001, 0.00001, 0.005),
        ptmeas_accel=PropLimits(0.050, 0.001, 1.0),
        approach=PropLimits(0.001, 0.0, 0.010),
        search=PropLimits(0.002, 0.0001, 0.020),
        retract=PropLimits(0.001, -1.0, 0.010))


class SimulatedMachine(MachineBase):
    """See the module docstring.

    Parameters
    ----------
    spheres, planes : sequences
        The part's surfaces (``cmm_frame``, m).
    tip_radius : float
        Ball radius, m.
    lower, upper : (3,) m
        The volume (a box) the tool centre may reach.
    home_position : (3,) m
        Where Home goes.
    noise_sigma : float
        Standard deviation of the latched centre along the probing direction, m.
    rng : numpy.random.Generator or None
        Required when ``noise_sigma`` > 0.
    """

    def __init__(self, spheres: Sequence[SimSphere] = (), planes: Sequence[SimPlane] = (), *,
                 tip_radius: float = 0.25e-3, lower: Sequence[float] = (-0.05, -0.05, 0.35),
                 upper: Sequence[float] = (0.05, 0.05, 0.45),
                 home_position: Sequence[float] = (0.0, 0.0, 0.40),
                 start: Sequence[float] = (0.0, 0.0, 0.38), noise_sigma: float = 0.0,
                 rng: np.random.Generator | None = None):
        if not tip_radius > 0:
            raise ValueError(f'tip_radius must be > 0 m, got {tip_radius}')
        if noise_sigma > 0 and rng is None:
            raise ValueError('noise_sigma > 0 needs an explicit rng')
        super().__init__(tip_radius, default_limits())
        self.spheres = tuple(spheres)
        self.planes = tuple(planes)
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.home_position = np.asarray(home_position, dtype=float)
        self._pos = np.asarray(start, dtype=float).copy()
        self.noise_sigma = float(noise_sigma)
        self.rng = rng
        self._lock = threading.Lock()
        self._aborted = threading.Event()
        self._gated = False
        self._release = threading.Event()
        self._moving = threading.Event()
        #: every motion executed: (kind, target (3,)) in order
        self.moves: list[tuple[str, FloatArray]] = []
        self.fail_home = False

    # -------------------------------------------------------------- Machine protocol
    def position(self) -> FloatArray:
        with self._lock:
            return self._pos.copy()

    def home(self) -> None:
        if self.fail_home:
            raise MachineError(1005, 'simulated home failure')
        self._move('home', self.home_position)
        self._homed = True

    def goto(self, target: FloatArray, speed: float, accel: float) -> None:
        t = np.asarray(target, dtype=float)
        self._check_volume(t, 'target')
        self._move('goto', t)

    def ptmeas(self, request: PtMeasRequest) -> PtMeasHit:
        n = np.asarray(request.nominal, dtype=float)
        v = np.asarray(request.direction, dtype=float)
        a = n + request.approach * v
        self._check_volume(a, 'approach point')
        self._move('approach', a)
        travel = request.approach + request.search
        t_hit = self._contact(a, -v)
        t_exit = self._exit(a, -v)
        if t_hit <= min(travel, t_exit):
            c = a - t_hit * v
            if self.noise_sigma > 0 and self.rng is not None:
                c = c - float(self.rng.normal(0.0, self.noise_sigma)) * v
            self._move('search', c)
            end = a if request.retract < 0 else c + request.retract * v
            self._move('retract', self._clip(end))
            return PtMeasHit(c, v.copy())
        if t_exit < travel:
            self._move('search', a - t_exit * v)
            self._move('retract', a)
            raise MachineError(2500, f'search reached the machine limit {t_exit * 1e3:.3f} mm '
                                     'from the approach point')
        self._move('search', a - travel * v)
        self._move('retract', a)
        raise MachineError(1006, f'no contact within {travel * 1e3:.3f} mm')

    def abort(self) -> None:
        self._aborted.set()
        self._release.set()

    def clear_abort(self) -> None:
        self._aborted.clear()
        self._release.clear()

    # -------------------------------------------------------------- test controls
    def gate(self, on: bool = True) -> None:
        """Gated: every motion waits for :meth:`release` (or :meth:`abort`)."""
        self._gated = on
        if not on:
            self._release.set()

    def release(self) -> None:
        """Let the motion that waits at the gate finish."""
        self._release.set()

    def wait_moving(self, timeout: float = 10.0) -> bool:
        """Block until a motion waits at the gate (bounded); whether one does."""
        return self._moving.wait(timeout)

    @property
    def moving(self) -> bool:
        """Whether a motion waits at the gate now."""
        return self._moving.is_set()

    # -------------------------------------------------------------- internals
    def _check_volume(self, p: FloatArray, what: str) -> None:
        if not (np.all(np.isfinite(p)) and np.all(p >= self.lower - 1e-12)
                and np.all(p <= self.upper + 1e-12)):
            raise MachineError(1008, f'{what} {np.round(p * 1e3, 6).tolist()} mm '
                                     'outside the volume')

    def _clip(self, p: FloatArray) -> FloatArray:
        return np.clip(p, self.lower, self.upper)

    def _move(self, kind: str, target: FloatArray) -> None:
        if self._aborted.is_set():
            raise MotionAborted(kind)
        if self._gated and kind in _GATED:
            with self._lock:
                self._pos = 0.5 * (self._pos + target)
            self._moving.set()
            try:
                self._release.wait()
            finally:
                self._moving.clear()
            if self._aborted.is_set():
                raise MotionAborted(kind)
            self._release.clear()
        with self._lock:
            self._pos = np.asarray(target, dtype=float).copy()
        self.moves.append((kind, self._pos.copy()))

    def _contact(self, start: FloatArray, d: FloatArray) -> float:
        """Travel of the ball centre from ``start`` along unit ``d`` to the first touch."""
        best = math.inf
        r = self._tip_radius
        for s in self.spheres:
            oc = start - np.asarray(s.centre)
            big = s.radius + r
            b = float(oc @ d)
            c = float(oc @ oc) - big * big
            disc = b * b - c
            if disc < 0:
                continue
            t = -b - math.sqrt(disc)
            if t >= -1e-12:
                best = min(best, max(t, 0.0))
        for p in self.planes:
            nrm = np.asarray(p.normal, dtype=float)
            height = float((start - np.asarray(p.point)) @ nrm) - r
            rate = float(d @ nrm)
            if rate < 0 and height >= -1e-12:
                best = min(best, max(height / -rate, 0.0))
        return best

    def _exit(self, start: FloatArray, d: FloatArray) -> float:
        """Travel from ``start`` along ``d`` until the volume's boundary."""
        t = math.inf
        for i in range(3):
            if d[i] > 1e-15:
                t = min(t, (self.upper[i] - start[i]) / d[i])
            elif d[i] < -1e-15:
                t = min(t, (self.lower[i] - start[i]) / d[i])
        return max(t, 0.0)
