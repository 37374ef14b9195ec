"""The session driver node and :func:`run_session`.

:class:`SessionDriver` publishes ``target/request``, listens to the guard's verdicts
(``target/accepted``, ``target/rejected``) and to ``probe/pose``, and walks each target
through explicit states (:class:`TargetState`, in :mod:`.states` with the wait account
:class:`WaitLog`)::

    pending -> requested -> accepted -> settling -> measured
                         |            -> timed_out   (not arrived: see below)
                         -> refused                  (a guard reason)
                         -> timed_out                (no verdict: the guard is gone)
    pending -> skipped                               (the session's time limit)

Verdicts are matched to requests by identity, never by order
(:class:`~cmm_ros.session.verdicts.VerdictBook`): each request carries a unique stamp and
the guard's answer carries it back, so a late verdict lands on its own target.

The waits are derived, not fixed, so that a loaded machine makes a session slower, not
wrong:

- verdict: none beyond the protocol. The driver waits while a guard is there (a
  publisher on ``target/rejected``); a request unanswered for ``guard.max_request_age``
  (or twice the longest verdict latency seen, if longer) can only be refused ``stale``
  any more, so it is sent again with a fresh stamp, as after a ``stale`` / ``no_clock``
  refusal (:data:`~cmm_ros.session.verdicts.TRANSIENT`, at most :data:`MAX_TRANSIENT`).
  ``no_verdict`` only when no guard has been there for ``verdict_timeout`` s;
- move: on the sample clock, 1.5 x distance / ``max_speed`` + 1 s + twice the longest
  pipeline lag seen (receive time minus stamp of ``probe/pose``), counted from the
  acceptance; a lagging pipeline delays the samples that show the arrival and the
  deadline alike;
- dwell window: until a sample stamped after it has come through; a window that got less
  than half of its ``dwell x rate`` samples (the kinematics refused or lost them) is
  measured again, at most :data:`MAX_WINDOWS` times;
- every wait also ends when ``probe/pose`` has been silent for ``stall_timeout`` s (the
  stack is stuck), and the whole run at ``time_limit`` (derived from the plan:
  :func:`~cmm_ros.session.plan.time_bound`).

At the end the session says in one line how long it waited for what and why
(:attr:`SessionResult.waits`).

:func:`run_session` brings the stack up (:func:`.stack.session_stack`), waits until the
pipeline delivers measurements, runs the plan on the driver, stops the interferometer
(:meth:`InterferometerNode.stop`) and drains the samples in flight.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.node import Node

from ..bag.writer import BagWriteError
from ..core.arrays import FloatArray
from ..core.model.config import CmmConfig
from ..core.model.geometry import Geometry
from .options import StackOptions
from .plan import Target, time_bound
from .report import RESULTS_METADATA_NAME, SessionResult, TargetResult, results_record
from .stack import ExtraNodesFactory, SessionNodes, Stack, drain, recorder_factory, session_stack
from .states import (
    MAX_TRANSIENT,
    MAX_WINDOWS,
    MIN_FILL,
    MOVE_MARGIN,
    MOVE_SLACK,
    TRANSITIONS,
    TargetState,
    WaitLog,
)
from .verdicts import VerdictBook, stamp_of_rejection

__all__ = ['TargetState', 'TRANSITIONS', 'SessionDriver', 'WaitLog', 'run_session',
           'MAX_TRANSIENT', 'MAX_WINDOWS']


#: Period of the driver's look at the graph (is a guard there?), s.
GRAPH_PERIOD = 0.5
#: ``max_sample_age`` of the session's kinematics node, s. The samples are stamped by this
#: process's own clock, so a sample is old only because the process fell behind (the
#: pipeline lag: up to 5.1 s measured with two busy loops beside a 1 kHz session); the
#: driver selects samples by stamp, so a late one is still right. 1 s refused most of
#: them under load (a target with 0 samples); 30 s still refuses a foreign stream.
SESSION_MAX_SAMPLE_AGE = 30.0
#: Bound (s) of the wait, after the driver stopped, for its last samples to reach
#: kinematics and the recorder (a loaded machine needs seconds; then it is said).
DRAIN_LIMIT = 30.0


class SessionDriver(Node):
    """Requests the targets of a plan and measures the accepted ones.

    Parameters
    ----------
    plan : sequence of Target
    **kwargs
        Passed to ``rclpy.node.Node`` (``context``...).

    Attributes
    ----------
    states : list of TargetState
        Current state of each target of the plan.
    history : list of (int, TargetState)
        Every transition, in order: (target index, new state).
    book : VerdictBook
        Every request's stamp and the verdicts matched to it.
    poses : list of (int, (3,) array, (3, 3) array)
        ``probe/pose`` since the last :meth:`clear_poses`: (stamp ns, point m, cov m^2).
    lag_max : float, s
        Longest pipeline lag seen: receive time (wall clock) minus stamp of ``probe/pose``.
    waits : WaitLog
    """

    def __init__(self, plan: Sequence[Target], node_name: str = 'session_driver',
                 **kwargs: Any):
        from geometry_msgs.msg import PointStamped

        from ..nodes.node_base import subscribe
        from ..nodes.qos import command_qos
        super().__init__(node_name, **kwargs)
        self.plan = list(plan)
        self.states = [TargetState.PENDING] * len(self.plan)
        self.history: list[tuple[int, TargetState]] = []
        self.book = VerdictBook()
        self.poses: list[tuple[int, FloatArray, FloatArray]] = []
        self.lag_max = 0.0
        self.last_pose_time = -math.inf
        self.waits = WaitLog()
        subscribe(self, {'target/accepted': self._on_accepted, 'target/rejected': self._on_rejected,
                         'probe/pose': self._on_pose})
        self._request = self.create_publisher(PointStamped, 'target/request', command_qos())
        self._guard_seen = -math.inf
        self._graph_checked = -math.inf

    # ------------------------------------------------------------------ callbacks
    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _on_accepted(self, msg: Any) -> None:
        st = msg.header.stamp
        self.book.add(st.sec * 1_000_000_000 + st.nanosec, 'accepted', {}, self._now_ns(),
                      (msg.point.x, msg.point.y, msg.point.z))

    def _on_rejected(self, msg: Any) -> None:
        raw = {kv.key: kv.value for kv in msg.values}
        if raw.get('request', 'target') != 'target':  # a probing request's refusal
            self.book.unknown += 1
            return
        vals: dict[str, float] = {}
        for k, v in raw.items():
            try:
                vals[k] = float(v)
            except ValueError:
                pass
        self.book.add(stamp_of_rejection(raw), msg.message, vals, self._now_ns())

    def _on_pose(self, msg: Any) -> None:
        from ..nodes.messages import covariance_from_pose
        p = msg.pose.pose.position
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.poses.append((stamp, np.array([p.x, p.y, p.z]), covariance_from_pose(msg)))
        lag = (time.time_ns() - stamp) * 1e-9
        if lag > self.lag_max:
            self.lag_max = lag
        self.last_pose_time = time.monotonic()

    # ------------------------------------------------------------------ states
    def advance(self, i: int, state: TargetState) -> None:
        """Move target ``i`` to ``state``; ValueError for a transition not in TRANSITIONS."""
        if state not in TRANSITIONS[self.states[i]]:
            raise ValueError(f'target {i} ({self.plan[i].name}): no transition '
                             f'{self.states[i].value} -> {state.value}')
        self.states[i] = state
        self.history.append((i, state))

    def request(self, i: int) -> int:
        """Publish target ``i`` on ``target/request`` with a new unique stamp; the stamp (ns).

        The first request of a target moves it to ``requested``; a repeat (after a
        transient refusal, or unanswered) keeps it there.
        """
        from geometry_msgs.msg import PointStamped
        target = self.plan[i]
        stamp = self.book.stamp(self._now_ns())
        msg = PointStamped()
        msg.header.frame_id = target.frame_id
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.point.x, msg.point.y, msg.point.z = (float(v) for v in target.point)
        self.book.add_request(i, stamp, (msg.point.x, msg.point.y, msg.point.z))
        if self.states[i] is TargetState.PENDING:
            self.advance(i, TargetState.REQUESTED)
        else:
            self.waits.re_requests += 1
        self.waits.requests += 1
        self._request.publish(msg)
        return stamp

    def guard_present(self) -> bool:
        """A guard answers: some node publishes ``target/rejected`` (graph, every 0.5 s)."""
        now = time.monotonic()
        if now - self._graph_checked >= GRAPH_PERIOD:
            self._graph_checked = now
            if self.count_publishers('target/rejected') > 0:
                self._guard_seen = now
        return self._guard_seen >= self._graph_checked

    def skip_from(self, i: int) -> list[TargetResult]:
        """Targets ``i``.. are skipped (the time limit): their results."""
        for j in range(i, len(self.plan)):
            self.advance(j, TargetState.SKIPPED)
        return [TargetResult(t, 'skipped') for t in self.plan[i:]]

    def arrived(self, point: FloatArray, tol: float) -> bool:
        """The latest measured point is within ``tol`` (m) of ``point``."""
        return bool(self.poses) and float(np.linalg.norm(self.poses[-1][1] - point)) < tol

    def stalled(self, stall_timeout: float, since: float = -math.inf) -> bool:
        """No ``probe/pose`` for ``stall_timeout`` s (wall time) since the later of the last
        one and ``since`` (monotonic s: the start of the wait)."""
        return time.monotonic() - max(self.last_pose_time, since) > stall_timeout

    def window(self, first_ns: int, last_ns: int) -> tuple[FloatArray, FloatArray]:
        """Points (M, 3) m and mean covariance (3, 3) m^2 stamped in [first, last] ns."""
        win = [(p, c) for s, p, c in self.poses if first_ns <= s <= last_ns]
        pts = np.array([p for p, _ in win]).reshape(-1, 3)
        cov = np.mean([c for _, c in win], axis=0) if win else np.full((3, 3), np.nan)
        return pts, cov

    def _more_verdicts(self, i: int, n: int) -> bool:
        return len(self.book.verdicts(i)) > n

    def _window_done(self, last_ns: int, stall_timeout: float, since: float,
                     expired: Callable[[], bool]) -> bool:
        return self.poses[-1][0] > last_ns or self.stalled(stall_timeout, since) or expired()

    def verdict_latency_max(self) -> float:
        """Longest request-to-reception latency of a verdict so far, s (0 before any)."""
        return max(self.book.latencies(), default=0.0)

    # ------------------------------------------------------------------ one target
    def wait_verdict(self, i: int, spin_until: Callable[[Callable[[], bool], float], bool],
                     *, request_age: float, verdict_timeout: float,
                     expired: Callable[[], bool]) -> str | None:
        """Request target ``i`` until it has a verdict; its status, or None (no verdict).

        See the module docstring. A status from :data:`TRANSIENT` means the guard refused
        :data:`MAX_TRANSIENT` fresh requests of it for their stamps.
        """
        t0 = time.monotonic()
        self.request(i)
        last_send = t0
        handled = 0
        absent_since: float | None = None
        status: str | None = None
        while True:
            final = self.book.final(i)
            if final is not None:
                status = final.status
                break
            transient = self.book.transient(i)
            if len(transient) > handled:  # refused for its stamp: a fresh request, unless
                handled = len(transient)  # one younger than the request age is pending
                age_ns = self._now_ns() - max(self.book.pending(i), default=0)
                if age_ns >= request_age * 1e9:
                    if handled >= MAX_TRANSIENT:
                        status = transient[-1].status
                        break
                    self.request(i)
                    last_send = time.monotonic()
                continue
            now = time.monotonic()
            if self.guard_present():
                absent_since = None
                resend = max(request_age, 2.0 * self.verdict_latency_max())
                if now - last_send >= resend:
                    self.request(i)
                    last_send = now
            else:
                absent_since = now if absent_since is None else absent_since
                if now - absent_since >= verdict_timeout:
                    break
            if expired():
                break
            spin_until(partial(self._more_verdicts, i, len(self.book.verdicts(i))), 0.05)
        waited = time.monotonic() - t0
        self.waits.verdict += waited
        if waited > self.waits.verdict_longest:
            self.waits.verdict_longest = waited
            self.waits.verdict_longest_target = self.plan[i].name
        if status is None:
            self.book.close(i)
        return status

    def measure(self, i: int, spin_until: Callable[[Callable[[], bool], float], bool], *,
                arrive_tol: float, settle: float, rate_hz: float, max_speed: float,
                request_age: float = 2.0, verdict_timeout: float = 2.0,
                move_timeout: float | None = None, stall_timeout: float = 10.0,
                expired: Callable[[], bool] = lambda: False,
                log: Callable[[str], None] = print) -> TargetResult:
        """Walk target ``i`` from ``pending`` to a final state; its result.

        ``spin_until(cond, limit)`` spins the stack until ``cond()`` or ``limit`` s
        (bounded by the session's time limit too) and says whether ``cond()`` held;
        ``expired()`` says whether the session's time limit has passed. ``move_timeout``
        (s, wall time) replaces the derived move bound when given.
        """
        target = self.plan[i]
        log(f'[{i + 1}/{len(self.plan)}] {target.name}: request '
            f'({", ".join(f"{v * 1e3:.1f}" for v in target.point)}) mm')
        status = self.wait_verdict(i, spin_until, request_age=request_age,
                                   verdict_timeout=verdict_timeout, expired=expired)
        if status is None:
            self.advance(i, TargetState.TIMED_OUT)
            log('    no verdict: no guard answered')
            return self._result(i, 'no_verdict')
        final = self.book.final(i)
        if status != 'accepted':
            self.advance(i, TargetState.REFUSED)
            log(f'    refused: {status}')
            values = final.values if final is not None else self.book.transient(i)[-1].values
            return self._result(i, status, values)
        assert final is not None
        self.advance(i, TargetState.ACCEPTED)
        tgt = np.asarray(target.point, dtype=float)
        start = self.poses[-1][1] if self.poses else tgt
        nominal = float(np.linalg.norm(tgt - start)) / max_speed
        t_move = time.monotonic()
        self.poses.clear()

        if move_timeout is None:
            bound_ns = final.received_ns + int((MOVE_MARGIN * nominal + MOVE_SLACK
                                                + 2.0 * self.lag_max) * 1e9)
            ok = spin_until(lambda: self.arrived(tgt, arrive_tol)
                            or (bool(self.poses) and self.poses[-1][0] > bound_ns)
                            or self.stalled(stall_timeout, t_move) or expired(), math.inf)
            ok = self.arrived(tgt, arrive_tol)
        else:
            ok = spin_until(lambda: self.arrived(tgt, arrive_tol), move_timeout)
        move_time = time.monotonic() - t_move
        self.waits.move += move_time
        self.waits.move_nominal += nominal
        if not ok:
            self.advance(i, TargetState.TIMED_OUT)
            log(f'    not arrived after {move_time:.1f} s')
            return self._result(i, 'not_arrived', move_time=move_time)
        self.advance(i, TargetState.SETTLING)
        t_win = time.monotonic()
        expected = target.dwell * rate_hz
        for k in range(MAX_WINDOWS):
            first = self.poses[-1][0] + int(settle * 1e9)
            last = first + int(target.dwell * 1e9)
            # until a sample stamped after the window has come through the pipeline
            spin_until(partial(self._window_done, last, stall_timeout, t_win, expired),
                       math.inf)
            pts, cov = self.window(first, last)
            self.waits.window_nominal += settle + target.dwell
            if len(pts) >= MIN_FILL * expected or k == MAX_WINDOWS - 1 or expired() \
                    or self.stalled(stall_timeout, t_win):
                break
            self.waits.re_windows += 1
            log(f'    {len(pts)} of {expected:.0f} samples in the window: measuring it again')
        self.waits.window += time.monotonic() - t_win
        self.advance(i, TargetState.MEASURED)
        res = self._result(i, 'accepted', {}, pts, cov, move_time, (first, last))
        log(f'    {len(pts)} samples, error '
            f'{np.linalg.norm(res.error) * 1e6:.3f} um, predicted principal sigma '
            f'{res.principal_sigma * 1e6:.3f} um')
        return res

    def _result(self, i: int, status: str, values: dict[str, float] | None = None,
                points: FloatArray | None = None, cov: FloatArray | None = None,
                move_time: float = math.nan,
                window: tuple[int, int] | None = None) -> TargetResult:
        final = self.book.final(i)
        verdicts = self.book.verdicts(i)
        shown = final if final is not None else (verdicts[-1] if verdicts else None)
        res = TargetResult(self.plan[i], status, dict(values or {}),
                           move_time=move_time, window_ns=window,
                           verdict=None if shown is None else shown.status,
                           stamp_ns=None if shown is None else shown.stamp_ns,
                           requests=len(self.book.stamps(i)))
        if points is not None:
            res.points = points
        if cov is not None:
            res.covariance = cov
        return res

    def late_verdicts(self, results: list[TargetResult]) -> int:
        """File verdicts that came after the driver gave up on a target; how many.

        A ``no_verdict`` target whose verdict came later gets it: a refusal's reason
        (it was refused), or ``accepted_late`` (accepted, never measured).
        """
        n = 0
        for i, r in enumerate(results):
            if r.status != 'no_verdict':
                continue
            final = self.book.final(i)
            if final is None:
                continue
            n += 1
            r.status = 'accepted_late' if final.status == 'accepted' else final.status
            r.guard = dict(final.values)
            r.verdict = final.status
            r.stamp_ns = final.stamp_ns
        return n


STARTUP_S = 30.0  # bound on the stack's first probe/pose, s


def _run_plan(stack: Stack, driver: SessionDriver, deadline: float,
              log: Callable[[str], None], **waits: Any) -> tuple[list[TargetResult], bool]:
    """Every target of the driver's plan, bounded by ``deadline``: (results, timed_out)."""
    def spin_until(cond: Callable[[], bool], limit: float) -> bool:
        return stack.spin_until(cond, limit, deadline)

    def expired() -> bool:
        return time.monotonic() > deadline

    # wait until the pipeline delivers measurements (bounded; generous: on an overloaded
    # machine the first second of samples can be refused as stale, counted)
    if not spin_until(lambda: len(driver.poses) > 0, STARTUP_S):
        raise RuntimeError(f'no probe/pose within {STARTUP_S:g} s: the stack did not come up')
    results: list[TargetResult] = []
    timed_out = False
    for i in range(len(driver.plan)):
        if expired():
            results.extend(driver.skip_from(i))
            return results, True
        res = driver.measure(i, spin_until, log=log, expired=expired, **waits)
        if res.status in ('not_arrived', 'no_verdict'):
            timed_out = timed_out or expired()
        results.append(res)
    return results, timed_out


def _check_session_arguments(plan: Sequence[Target], executor: str,
                             **positive: float) -> None:
    """ValueError naming the first bad argument of :func:`run_session`."""
    if not plan:
        raise ValueError('the plan has no targets')
    if executor not in ('events', 'single'):
        raise ValueError(f"executor must be 'events' or 'single', got {executor!r}")
    for name, v in positive.items():
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f'{name} must be finite and > 0, got {v!r}')


def _record_results(nodes: Any, results: Sequence[Any], log: Callable[[str], None]) -> None:
    """Every target's outcome and dwell window into the bag: a consumer of the recording
    (cmm calibrate) uses what was measured, not what was merely accepted."""
    for node in nodes.extra:
        if callable(getattr(node, 'add_record', None)):
            try:
                node.add_record(RESULTS_METADATA_NAME, results_record(results))
            except BagWriteError as exc:  # the recording already failed (disk full)
                log(f'the session results are not in the recording: {exc}')


def _wind_down(stack: Stack, nodes: SessionNodes, driver: SessionDriver,
               results: list[TargetResult], log: Callable[[str], None]) -> dict[str, Any]:
    """After the plan: the driver stopped, the samples in flight drained, the results
    recorded; the rest of the :class:`SessionResult` (its fields by name).

    The samples in flight reach kinematics and the recorder (bounded by
    :data:`DRAIN_LIMIT`), so that every recorded joint_states has its probe outputs;
    verdicts still in flight land on their own targets.
    """
    nodes.interferometer.stop()
    short = drain(stack, nodes, DRAIN_LIMIT,
                  verdicts=sum(r.status != 'no_verdict' for r in results))
    if short:
        log(f'after {DRAIN_LIMIT:g} s still in flight (not recorded): {short}')
    late = driver.late_verdicts(results)
    _record_results(nodes, results, log)
    book = driver.book
    return {'true_geometry': nodes.interferometer.true_geometry,
            'samples': nodes.interferometer.diagnostics.count,
            'refused_samples': dict(nodes.kinematics.diagnostics.rejected),
            'history': [(i, state.value) for i, state in driver.history],
            'waits': driver.waits.line(driver.lag_max, driver.verdict_latency_max(),
                                       sum(r.status == 'no_verdict' for r in results)),
            'verdict_counts': {'requests': driver.waits.requests, 'unknown': book.unknown,
                               'duplicates': book.duplicates, 'late': book.late,
                               'late_filed': late}}


def run_session(plan: Sequence[Target], config: CmmConfig, *, seed: int = 0,
                rate_hz: float = 200.0, max_speed: float = 0.05,
                sigma_max: float = 1e-6, noise_sigma: float = 1e-9,
                arrive_tol: float = 20e-6, settle: float = 0.05,
                verdict_timeout: float = 2.0, move_timeout: float | None = None,
                stall_timeout: float = 10.0, time_limit: float | None = None,
                record: Path | None = None,
                extra_nodes_factory: ExtraNodesFactory | None = None,
                log: Callable[[str], None] = print,
                executor: str = 'events',
                true_geometry: Geometry | None = None, viz: bool = True) -> SessionResult:
    """Run ``plan`` on the in-process stack and return the measurements.

    Parameters
    ----------
    plan : sequence of Target
    config : CmmConfig
        Nominal geometry and tolerances shared by every node.
    seed, rate_hz, max_speed, noise_sigma, executor, true_geometry, viz
        The simulated stack: :class:`~cmm_ros.session.options.StackOptions` documents each.
    sigma_max : float, m
        Guard limit on the principal sigma.
    arrive_tol : float, m
        Measured-to-target distance that counts as arrived.
    settle : float, s
        Sample-clock time between the arrival and the dwell window.
    verdict_timeout : float, s
        How long no guard may be there (no publisher on ``target/rejected``) before a
        target counts as ``no_verdict``. While a guard is there the driver waits (module
        docstring).
    move_timeout : float, s, optional
        A fixed wall-time bound of each move instead of the derived one (module
        docstring: 1.5 x distance / max_speed + 1 s + the pipeline lag, on the sample
        clock).
    stall_timeout : float, s
        Every wait ends when ``probe/pose`` has been silent this long.
    time_limit : float, s, optional
        Bound of the whole run; default :func:`cmm_ros.session.plan.time_bound` of the plan
        (10 x its idle time + 15 s per target + 60 s: a safety bound, not a speed target).
    record : Path, optional
        MCAP output via :func:`recorder_factory`; if the recorder is not available a
        message says so and the session runs unrecorded.
    extra_nodes_factory : callable (context, metadata) -> nodes, optional
        More nodes for the same process (called after the stack is up).
    log : callable
        Progress messages.
    """
    _check_session_arguments(plan, executor, max_speed=max_speed, rate_hz=rate_hz,
                             stall_timeout=stall_timeout)
    options = StackOptions(seed, rate_hz, max_speed, noise_sigma, executor, true_geometry, viz)
    if time_limit is None:
        time_limit = time_bound(plan, max_speed, settle)
    if record is not None and extra_nodes_factory is None:
        extra_nodes_factory = recorder_factory(record)
        if extra_nodes_factory is None:
            log(f'recording to {record} is not available yet (cmm_ros.nodes.recorder_node '
                'cannot be imported); running without recording')
            record = None
    start = time.monotonic()
    with session_stack(config, plan, sigma_max=sigma_max, extra_nodes_factory=extra_nodes_factory,
                       max_sample_age=SESSION_MAX_SAMPLE_AGE,
                       **options.arguments()) as (stack, nodes):
        driver = stack.add(SessionDriver(plan, context=stack.context))
        request_age = float(nodes.guard.params.values['guard.max_request_age']) or 2.0
        results, timed_out = _run_plan(
            stack, driver, start + time_limit, log, arrive_tol=arrive_tol, settle=settle,
            rate_hz=rate_hz, max_speed=max_speed, request_age=request_age,
            verdict_timeout=verdict_timeout, move_timeout=move_timeout,
            stall_timeout=stall_timeout)
        outcome = _wind_down(stack, nodes, driver, results, log)
    wall = time.monotonic() - start
    log(f'session: {wall:.1f} s; {outcome["waits"]}')
    return SessionResult(results, config, seed=int(seed), rate_hz=float(rate_hz),
                         wall_time=wall, timed_out=timed_out, recorded=record, **outcome)
