"""Touch-trigger probing on the virtual machine: moves, trigger, latch (pure numpy).

:class:`ProbingMachine` wraps a :class:`~.simulator.VirtualMachine` and executes probing
requests point by point, the way ``interferometer_node`` does on ROS:

1. transit to the approach point ``A = p + n (r + approach_distance)`` at the machine's
   travel speed (straight, or lifted over the workpiece when the straight line would
   touch material: up to ``-z``, across, down);
2. search from ``A`` along ``d = -n`` at ``probe.speed`` for up to
   ``approach_distance + search_distance`` (search end ``E = A + d (approach + search)``);
   the ball (radius ``r``) touches the TRUE surface after a travel ``tau``
   (:func:`cmm_ros.core.measure.workpiece.touch`, form error included) and the probe
   triggers ``delta`` later (``probe.trigger_offsets``: pretravel and repeatability);
   the platform stops at the trigger point ``T = A + d (tau + delta)``;
3. the trigger latches the first sample at or after the arrival at ``T`` whose three
   beams are valid: the readings of the true machine at the ball centre where it
   triggered, with noise and quantisation like every sample (the row is the
   ``joint_states`` sample of the same stamp); on a miss the sample at the end of the
   search, readings NaN;
4. retract: to ``T + n * retract_distance`` after a contact, to ``A`` after a miss
   (I++ DME's suggestion), at the travel speed.

A request whose transit would drive the tip into material (no straight or lifted path
is free, :func:`cmm_ros.core.measure.workpiece.path_collides`) or whose path leaves the
reachable workspace is refused as a whole before anything moves: outcome
``collision`` for the points whose transit collides, ``refused`` for the others.

Only the tip ball is modelled, not the stylus shaft.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..arrays import BoolArray, FloatArray
from .simulator import Samples, VirtualMachine

__all__ = ['OUTCOMES', 'CONTACT', 'SURFACE_NOT_FOUND', 'COLLISION', 'REFUSED',
           'ProbeGeometry', 'ProbeModel', 'ProbingWorld', 'NoWorkpiece', 'WorkpieceWorld',
           'ProbingRequest', 'TriggerEvent', 'ProbingMachine', 'probing_path_points',
           'as_request_rows']


#: ``probe/trigger`` outcome codes (index = code).
OUTCOMES: tuple[str, ...] = ('contact', 'surface_not_found', 'collision', 'refused')
CONTACT, SURFACE_NOT_FOUND, COLLISION, REFUSED = range(4)

#: Lifts (m) tried, in order, for a transit whose straight line touches material.
LIFTS: tuple[float, ...] = (1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 4e-2)


class ProbeGeometry(Protocol):
    """The tip and the distances of a probing move (SI), read-only."""

    @property
    def tip_radius(self) -> float: ...

    @property
    def speed(self) -> float: ...

    @property
    def approach_distance(self) -> float: ...

    @property
    def search_distance(self) -> float: ...

    @property
    def retract_distance(self) -> float: ...


class ProbeModel(ProbeGeometry, Protocol):
    """What the machine needs of a touch probe (``core.measure.probe.TouchProbe``)."""

    def trigger_offsets(self, directions: Any, rng: np.random.Generator) -> Any:
        """(N,) extra travel beyond the true touch, m."""
        ...


class ProbingWorld(Protocol):
    """The material the tip can touch (the TRUE workpiece)."""

    def touch(self, start: FloatArray, direction: FloatArray, tip_radius: float,
              max_travel: float) -> FloatArray:
        """(N,) travel of the ball centre from ``start`` along ``direction`` to the first
        touch, m; NaN where there is none within ``max_travel``."""
        ...

    def collides(self, start: FloatArray, end: FloatArray, tip_radius: float
                 ) -> BoolArray:
        """(N,) the ball moving from ``start`` to ``end`` would touch material."""
        ...


class NoWorkpiece:
    """No material anywhere: every search misses, nothing collides."""

    def touch(self, start: FloatArray, direction: FloatArray, tip_radius: float,
              max_travel: float) -> FloatArray:
        return np.full(np.asarray(start).reshape(-1, 3).shape[0], np.nan)

    def collides(self, start: FloatArray, end: FloatArray, tip_radius: float
                 ) -> BoolArray:
        return np.zeros(np.asarray(start).reshape(-1, 3).shape[0], dtype=bool)


class WorkpieceWorld:
    """A :class:`cmm_ros.core.measure.workpiece.Workpiece` (its true surfaces) as a world.

    Parameters
    ----------
    workpiece : Workpiece
    """

    def __init__(self, workpiece: Any):
        self.workpiece = workpiece

    def touch(self, start: FloatArray, direction: FloatArray, tip_radius: float,
              max_travel: float) -> FloatArray:
        from ..measure.contact import touch
        res = touch(self.workpiece, start, direction, tip_radius, max_travel)
        return np.asarray(res.travel, dtype=float)

    def collides(self, start: FloatArray, end: FloatArray, tip_radius: float
                 ) -> BoolArray:
        from ..measure.contact import path_collides
        return np.asarray(path_collides(self.workpiece, start, end, tip_radius), dtype=bool)


def as_request_rows(points: Any, normals: Any) -> tuple[FloatArray, FloatArray]:
    """Validated (N, 3) nominal surface points (m) and unit outward normals.

    Raises
    ------
    ValueError
        Wrong shapes, no point, non-finite values or a normal that is not unit length
        (within 1e-6).
    """
    p = np.asarray(points, dtype=float)
    n = np.asarray(normals, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape or p.shape[0] == 0:
        raise ValueError(f'probing points and normals must both have shape (N, 3) with N >= 1,'
                         f' got {p.shape} and {n.shape}')
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise ValueError('probing points and normals must be finite')
    norm = np.linalg.norm(n, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-6)
    if bad.size:
        raise ValueError(f'probing normal {int(bad[0])} is not a unit vector '
                         f'(|n| = {norm[bad[0]]:.9g})')
    return p, n


def probing_path_points(points: Any, normals: Any, probe: ProbeGeometry
                        ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Approach, search-end and (nominal) retract points of probing rows, (N, 3) m each.

    ``A = p + n (r + approach)``, ``E = A - n (approach + search)``,
    ``R = p + n (r + retract)``: the points the guard checks like targets.
    """
    p, n = as_request_rows(points, normals)
    r = float(probe.tip_radius)
    a = p + n * (r + float(probe.approach_distance))
    e = a - n * (float(probe.approach_distance) + float(probe.search_distance))
    rt = p + n * (r + float(probe.retract_distance))
    return a, e, rt


@dataclass(frozen=True)
class ProbingRequest:
    """One accepted probing request.

    Attributes
    ----------
    stamp_ns : int
        The request's identity (its header stamp), ns.
    points, normals : (N, 3) float array
        Nominal surface points (m) and unit outward normals, cmm_frame.
    submitted : float, s
        Machine time at which it arrived (the earliest start).
    """

    stamp_ns: int
    points: FloatArray
    normals: FloatArray
    submitted: float = 0.0


@dataclass(frozen=True)
class TriggerEvent:
    """One ``probe/trigger`` row.

    Attributes
    ----------
    request_ns : int
        Stamp of the request, ns.
    index : int
        Point index in its request.
    outcome : int
        :data:`OUTCOMES` code.
    legs : (3,) float array, m
        Latched readings (NaN unless ``contact``).
    direction : (3,) float array
        Search direction, unit, into the material (``-n``).
    time : float, s
        Machine time of the latched sample (contact, miss) or of the refusal.
    sample : int
        Index of the latched sample in the ``times`` of the :meth:`ProbingMachine.sample`
        call that produced the event; -1 for ``collision`` and ``refused`` (no sample).
    true_centre : (3,) float array, m
        TRUE ball centre at the trigger (NaN unless contact): for tests, never published.
    """

    request_ns: int
    index: int
    outcome: int
    legs: FloatArray
    direction: FloatArray
    time: float
    sample: int = -1
    true_centre: FloatArray = field(default_factory=lambda: np.full(3, np.nan))


@dataclass
class _Move:
    target: FloatArray
    speed: float
    #: (point index, outcome, true centre) latched on arrival, or None (plain move)
    latch: tuple[int, int, FloatArray] | None = None


@dataclass
class _Run:
    request: ProbingRequest
    moves: deque[_Move]
    directions: FloatArray


class ProbingMachine:
    """A :class:`VirtualMachine` that executes probing requests; see the module docstring.

    Parameters
    ----------
    machine : VirtualMachine
        The machine (its ``max_speed`` is the travel speed; set per segment here).
    probe : ProbeModel
        Tip radius, speeds, distances and the trigger draws.
    world : ProbingWorld, optional
        The true material (:class:`WorkpieceWorld`); default :class:`NoWorkpiece`.
    rng : numpy.random.Generator
        Trigger draws (separate from the machine's noise generator).
    reachable : callable ((M, 3) points) -> (M,) bool, optional
        The machine's own workspace check of every path point (the driver's re-check);
        a request with an unreachable point is refused.
    travel_speed : float, m/s, optional
        Speed of transits and retracts (default the machine's ``max_speed``).
    max_queue : int
        Requests waiting beyond the one being executed; more are refused.
    """

    def __init__(self, machine: VirtualMachine, probe: ProbeModel, *,
                 world: ProbingWorld | None = None, rng: np.random.Generator,
                 reachable: Callable[[FloatArray], BoolArray] | None = None,
                 travel_speed: float | None = None, max_queue: int = 100):
        self.machine = machine
        self.probe = probe
        self.world: ProbingWorld = world if world is not None else NoWorkpiece()
        self.rng = rng
        self.reachable = reachable
        self.travel_speed = float(machine.max_speed if travel_speed is None else travel_speed)
        self.max_queue = int(max_queue)
        self._queue: deque[ProbingRequest] = deque()
        self._run: _Run | None = None
        self._move: _Move | None = None
        self._move_end = 0.0   # arrival time of the current move, s
        self._free_at = -math.inf  # when the last request finished, s
        self._latch_from = 0.0
        #: Refusals produced by :meth:`submit` itself (queue full), taken by :meth:`sample`.
        self._pending: list[TriggerEvent] = []
        self.counts: dict[str, int] = {name: 0 for name in OUTCOMES}
        self.requests_received = 0
        self.requests_done = 0
        self.lifted_transits = 0

    # ------------------------------------------------------------------ state
    @property
    def busy(self) -> bool:
        """A request is being executed or waiting."""
        return self._run is not None or bool(self._queue)

    @property
    def queued(self) -> int:
        """Requests waiting (not counting the one being executed)."""
        return len(self._queue)

    def submit(self, request: ProbingRequest) -> None:
        """Queue a request; it starts at ``request.submitted`` or when the machine is free.

        A full queue refuses it (outcome ``refused`` for every point, emitted by the next
        :meth:`sample`).
        """
        as_request_rows(request.points, request.normals)
        self.requests_received += 1
        if len(self._queue) >= self.max_queue:
            self._refuse_all(request, request.submitted, np.zeros(len(request.points), bool),
                             into=self._pending)
            return
        self._queue.append(request)

    # ------------------------------------------------------------------ planning
    def _reach_ok(self, pts: FloatArray) -> bool:
        if self.reachable is None:
            return True
        return bool(np.all(self.reachable(pts)))

    def _route(self, start: FloatArray, end: FloatArray) -> list[FloatArray] | None:
        """Via points + end of a collision-free transit, or None (every try collides)."""
        r = float(self.probe.tip_radius)
        if not self.world.collides(start[None], end[None], r)[0]:
            return [end]
        for lift in LIFTS:
            z = min(start[2], end[2]) - lift
            up = np.array([start[0], start[1], z])
            over = np.array([end[0], end[1], z])
            segs_a = np.stack([start, up, over])
            segs_b = np.stack([up, over, end])
            if z <= 0.0 or not self._reach_ok(np.stack([up, over])):
                return None
            if not self.world.collides(segs_a, segs_b, r).any():
                self.lifted_transits += 1
                return [up, over, end]
        return None

    def _refuse_all(self, request: ProbingRequest, t: float, collided: BoolArray,
                    into: list[TriggerEvent]) -> None:
        dirs = -np.asarray(request.normals, dtype=float)
        for i in range(len(request.points)):
            outcome = COLLISION if collided[i] else REFUSED
            self.counts[OUTCOMES[outcome]] += 1
            into.append(TriggerEvent(int(request.stamp_ns), i, outcome, np.full(3, np.nan),
                                     dirs[i].copy(), float(t)))
        self.requests_done += 1

    def _plan(self, request: ProbingRequest, t: float, out: list[TriggerEvent]) -> bool:
        """Plan ``request`` from the position at ``t``; False (refusal rows in ``out``)."""
        p, n = as_request_rows(request.points, request.normals)
        probe = self.probe
        r = float(probe.tip_radius)
        a, e, _ = probing_path_points(p, n, probe)
        d = -n
        reach = float(probe.approach_distance) + float(probe.search_distance)
        travel = np.asarray(self.world.touch(a, d, r, reach), dtype=float).reshape(-1)
        offsets = np.asarray(probe.trigger_offsets(d, self.rng), dtype=float).reshape(-1)
        found = np.isfinite(travel)
        trig = np.where(found[:, None], a + d * (travel + offsets)[:, None], e)
        retract = np.where(found[:, None], trig + n * float(probe.retract_distance), a)
        moves: deque[_Move] = deque()
        collided = np.zeros(len(p), dtype=bool)
        position = self.machine.position_at(t)
        refused = not self._reach_ok(np.concatenate([a, e, trig, retract]))
        for i in range(len(p)):
            route = self._route(position, a[i])
            if route is None:
                collided[i] = True
                continue
            moves.extend(_Move(v, self.travel_speed) for v in route)
            outcome = CONTACT if found[i] else SURFACE_NOT_FOUND
            moves.append(_Move(trig[i], float(probe.speed),
                               (i, outcome, trig[i] if found[i] else np.full(3, np.nan))))
            moves.append(_Move(retract[i], self.travel_speed))
            position = retract[i]
        if refused or collided.any():
            self._refuse_all(request, t, collided, out)
            return False
        self._run = _Run(request, moves, d)
        return True

    # ------------------------------------------------------------------ motion
    def _start_move(self, t: float) -> None:
        """Start the next move of the current run at ``t`` (or finish the run)."""
        run = self._run
        assert run is not None
        if not run.moves:
            self._run, self._move = None, None
            self._free_at = t
            self.requests_done += 1
            return
        mv = run.moves.popleft()
        m = self.machine
        start = m.position_at(t)
        m.set_target(mv.target, t)  # the segment so far ends here (old speed)
        m.max_speed = mv.speed
        self._move = mv
        self._move_end = t + float(np.linalg.norm(mv.target - start)) / mv.speed
        self._latch_from = self._move_end

    def _try_start(self, t_min: float, out: list[TriggerEvent]) -> float | None:
        """Start queued requests whose time has come by ``t_min`` (refused ones are skipped).

        Returns the start time of the next request when it lies after ``t_min``, else None.
        """
        while self._run is None and self._queue:
            req = self._queue[0]
            start = max(req.submitted, self._free_at)
            if start > t_min:
                return start
            self._queue.popleft()
            if self._plan(req, start, out):
                self._start_move(start)
        return None

    def sample(self, times: Any) -> tuple[Samples, list[TriggerEvent]]:
        """Samples at ``times`` (s, non-decreasing) and the trigger rows they produced.

        The same as :meth:`VirtualMachine.sample` while idle; during a request the batch
        is split at every segment change, and each latch takes its sample from the batch
        (``TriggerEvent.sample``).
        """
        t = np.asarray(times, dtype=float).reshape(-1)
        n = t.size
        events: list[TriggerEvent] = self._pending
        self._pending = []
        parts: list[Samples] = []
        i = 0
        while i < n:
            if self._run is None:
                wait = self._try_start(float(t[i]), events)
                if self._run is None:
                    j = n if wait is None else int(np.searchsorted(t, wait, 'left'))
                    parts.append(self.machine.sample(t[i:j]))
                    i = j
                    continue
            mv = self._move
            assert mv is not None
            if mv.latch is None:
                # plain move: samples before its arrival, then the next move starts there
                j = int(np.searchsorted(t, self._move_end, 'left'))
                if j >= n:
                    parts.append(self.machine.sample(t[i:]))
                    break
                if j > i:
                    parts.append(self.machine.sample(t[i:j]))
                    i = j
                self._start_move(self._move_end)
                continue
            # search: the first sample at/after arrival (valid beams) is latched
            j = int(np.searchsorted(t, self._latch_from, 'left'))
            if j >= n:
                parts.append(self.machine.sample(t[i:]))
                break
            s = self.machine.sample(t[i:j + 1])
            parts.append(s)
            i = j + 1
            index, outcome, centre = mv.latch
            legs = s.legs[-1]
            if outcome == CONTACT and not np.isfinite(legs).all():
                self._latch_from = float(np.nextafter(t[j], math.inf))  # beam out: next one
                continue
            run = self._run
            assert run is not None
            self.counts[OUTCOMES[outcome]] += 1
            events.append(TriggerEvent(
                int(run.request.stamp_ns), index, outcome,
                legs.copy() if outcome == CONTACT else np.full(3, np.nan),
                run.directions[index].copy(), float(t[j]), j, centre.copy()))
            self._start_move(float(t[j]))
        if not parts:
            return self.machine.sample(t), events
        if len(parts) == 1:
            return parts[0], events
        return Samples(np.concatenate([p.times for p in parts]),
                       np.concatenate([p.positions for p in parts]),
                       np.concatenate([p.legs for p in parts]),
                       np.concatenate([p.velocities for p in parts]),
                       np.concatenate([p.beam_ok for p in parts])), events
