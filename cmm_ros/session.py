"""A measurement session: the whole stack in one process on one executor.

:func:`run_session` creates an isolated ``rclpy.Context``, puts the interferometer,
kinematics and workspace guard nodes (plus any ``extra_nodes_factory`` nodes, e.g. the
session recorder) on rclpy's ``EventsExecutor`` (the recorder on a
``SingleThreadedExecutor`` in a second thread; ``executor='single'`` puts everything
on one ``SingleThreadedExecutor``), and drives a plan: for each
target it publishes ``target/request``, waits for the guard's verdict, and for an
accepted target waits until the measured probe point is within ``arrive_tol`` of the
target, lets it settle, and collects ``probe/pose`` for the dwell time. Every wait
is bounded; the whole run stops at ``time_limit``.

The summary compares, per target, the measured mean with the target (the difference
is the true machine's systematic error, which the 15-parameter model predicts
statistically) and the observed scatter (interferometer noise only) with the
predicted sigma.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .core._yaml import read_yaml
from .core.config import CmmConfig
from .core.errormodel import K95_3D
from .core.geometry import Geometry

__all__ = ['Target', 'TargetResult', 'SessionResult', 'default_plan', 'load_plan',
           'run_session', 'summary_text', 'plot_session', 'recorder_factory']

FloatArray = NDArray[np.float64]
ExtraNodesFactory = Callable[[Any, dict[str, Any]], Sequence[Any]]


@dataclass(frozen=True)
class Target:
    """One plan entry.

    Attributes
    ----------
    name : str
    point : (3,) tuple of float, m (cmm_frame)
    dwell : float, s
        Measuring time at the target once it has arrived and settled.
    expect : str or None
        ``'accepted'`` or a guard reason; the summary flags a different outcome.
    frame_id : str
    """

    name: str
    point: tuple[float, float, float]
    dwell: float = 0.5
    expect: str | None = None
    frame_id: str = 'cmm_frame'


def default_plan(dwell: float = 0.5) -> list[Target]:
    """A scan of the 100 mm work envelope centred at (0, 0, 0.4) m.

    Points of the envelope whose predicted principal sigma is below the guard's 1 um
    limit are measured (with the source's tolerances and k = 3 that is the core of
    the envelope: the axis and the +-25 mm square at z = 0.35 m); two envelope corners
    (principal sigma 1.05 and 1.10 um), a point above the leg range and one outside
    the frame triangle must be refused.
    """
    pts: list[tuple[str, tuple[float, float, float], str]] = [
        ('centre', (0.0, 0.0, 0.40), 'accepted'),
        ('axis top', (0.0, 0.0, 0.35), 'accepted'),
        ('axis bottom', (0.0, 0.0, 0.45), 'accepted'),
        ('+x+y z350', (0.025, 0.025, 0.35), 'accepted'),
        ('-x+y z350', (-0.025, 0.025, 0.35), 'accepted'),
        ('-x-y z350', (-0.025, -0.025, 0.35), 'accepted'),
        ('+x-y z350', (0.025, -0.025, 0.35), 'accepted'),
        ('+x z400', (0.03, 0.0, 0.40), 'accepted'),
        ('corner +x+y z450', (0.05, 0.05, 0.45), 'sigma_too_high'),
        ('corner -x-y z350', (-0.05, -0.05, 0.35), 'sigma_too_high'),
        ('beyond l_max', (0.0, 0.0, 0.60), 'unreachable'),
        ('outside frame', (0.30, 0.0, 0.40), 'outside_frame'),
        ('back to centre', (0.0, 0.0, 0.40), 'accepted'),
    ]
    return [Target(n, p, dwell, e) for n, p, e in pts]


def load_plan(path: str | Path, default_dwell: float = 0.5) -> list[Target]:
    """Read a YAML plan: a list (or ``targets:`` list) of ``{point, dwell, name, expect}``.

    ``point`` is [x, y, z] in m (required); ``dwell`` in s (default ``default_dwell``).
    """
    path = Path(path)
    doc = read_yaml(path, 'plan', ValueError)
    if isinstance(doc, dict):
        doc = doc.get('targets')
    if not isinstance(doc, list) or not doc:
        raise ValueError(f'plan {path} must be a non-empty list of targets '
                         '(or a mapping with a "targets" list)')
    out = []
    for i, entry in enumerate(doc):
        where = f'plan {path} entry {i}'
        if not isinstance(entry, dict) or 'point' not in entry:
            raise ValueError(f'{where} must be a mapping with a "point: [x, y, z]" (m)')
        try:
            pt = [float(v) for v in entry['point']]
        except (TypeError, ValueError):
            raise ValueError(f'{where}: point must be 3 numbers in m, '
                             f'got {entry["point"]!r}') from None
        if len(pt) != 3:
            raise ValueError(f'{where}: point must be 3 numbers in m, got {entry["point"]!r}')
        dwell = float(entry.get('dwell', default_dwell))
        if not (math.isfinite(dwell) and 0.0 < dwell <= 60.0):
            raise ValueError(f'{where}: dwell must be in (0, 60] s, got {dwell!r}')
        unknown = set(entry) - {'point', 'dwell', 'name', 'expect', 'frame_id'}
        if unknown:
            raise ValueError(f'{where}: unknown key(s) {sorted(unknown)}')
        out.append(Target(str(entry.get('name', f'target {i + 1}')),
                          (pt[0], pt[1], pt[2]), dwell,
                          None if entry.get('expect') is None else str(entry['expect']),
                          str(entry.get('frame_id', 'cmm_frame'))))
    return out


@dataclass
class TargetResult:
    """Outcome of one target.

    Attributes
    ----------
    status : str
        ``'accepted'``, a guard reason, ``'no_verdict'``, ``'not_arrived'`` or ``'skipped'``.
    guard : dict
        The guard's numbers (from ``target/rejected``; empty when accepted).
    points : (M, 3) float array, m
        Measured probe points during the dwell.
    covariance : (3, 3) float array, m^2
        Mean predicted covariance over the dwell (NaN without samples).
    """

    target: Target
    status: str
    guard: dict[str, float] = field(default_factory=dict)
    points: FloatArray = field(default_factory=lambda: np.empty((0, 3)))
    covariance: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))
    move_time: float = math.nan

    @property
    def accepted(self) -> bool:
        return self.status == 'accepted'

    @property
    def mean(self) -> FloatArray:
        """(3,) mean measured point, m (NaN without samples)."""
        return self.points.mean(axis=0) if len(self.points) else np.full(3, np.nan)

    @property
    def error(self) -> FloatArray:
        """(3,) mean measured minus target, m."""
        return self.mean - np.asarray(self.target.point)

    @property
    def scatter(self) -> FloatArray:
        """(3,) observed standard deviation of the measured points, m."""
        return self.points.std(axis=0, ddof=1) if len(self.points) > 1 else np.full(3, np.nan)

    @property
    def predicted_sigma(self) -> FloatArray:
        """(3,) predicted sigma_x, sigma_y, sigma_z, m."""
        return np.sqrt(np.diag(self.covariance))

    @property
    def principal_sigma(self) -> float:
        """Largest principal predicted sigma, m."""
        if not np.isfinite(self.covariance).all():
            return math.nan
        return float(np.sqrt(max(np.linalg.eigvalsh(self.covariance)[-1], 0.0)))

    @property
    def mahalanobis(self) -> float:
        """sqrt(e^T C^-1 e) of the error of the mean against the published covariance C."""
        if not (len(self.points) and np.isfinite(self.covariance).all()):
            return math.nan
        e = self.error
        try:
            return float(np.sqrt(e @ np.linalg.solve(self.covariance, e)))
        except np.linalg.LinAlgError:
            return math.nan

    @property
    def inside95(self) -> bool:
        """The error lies inside the published 95 % ellipsoid (Mahalanobis <= k_p = 2.7955)."""
        return bool(self.mahalanobis <= K95_3D)

    @property
    def as_expected(self) -> bool:
        return self.target.expect is None or self.target.expect == self.status


@dataclass
class SessionResult:
    """Everything a summary, a plot or a test needs from a session."""

    results: list[TargetResult]
    config: CmmConfig
    true_geometry: Geometry
    seed: int
    rate_hz: float
    wall_time: float
    samples: int
    refused_samples: dict[str, int]
    timed_out: bool
    recorded: Path | None = None


def recorder_factory(path: Path) -> ExtraNodesFactory | None:
    """The session recorder as an ``extra_nodes_factory``, or None if not available yet.

    Uses ``cmm_ros.nodes.recorder_node.SessionRecorder(path, session_config=..., context=...)``
    (a Node subclass taking the output path, the session metadata and the context; it
    closes the file in ``destroy_node``).
    """
    try:
        from .nodes import recorder_node
    except ImportError:
        return None
    cls = getattr(recorder_node, 'SessionRecorder', None)
    if cls is None:
        return None

    def make(context: Any, metadata: dict[str, Any]) -> list[Any]:
        path.parent.mkdir(parents=True, exist_ok=True)
        return [cls(path, session_config=metadata, context=context)]
    return make


class _SideExecutor:
    """A ``SingleThreadedExecutor`` spun in a daemon thread until :meth:`stop` (bounded)."""

    def __init__(self, context: Any):
        import threading

        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=context)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='session_side_executor',
                                        daemon=True)

    def add_node(self, node: Any) -> None:
        self.executor.add_node(node)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set() and self.executor.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)


def run_session(plan: Sequence[Target], config: CmmConfig, *, seed: int = 0,
                rate_hz: float = 200.0, max_speed: float = 0.05,
                sigma_max: float = 1e-6, noise_sigma: float = 1e-9,
                arrive_tol: float = 20e-6, settle: float = 0.05,
                verdict_timeout: float = 2.0, move_timeout: float = 10.0,
                time_limit: float = 45.0, record: Path | None = None,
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
    seed : int
        Simulator seed (noise; also the true geometry unless ``true_geometry`` is given).
    rate_hz : float, Hz
        Interferometer rate. ``cmm session`` uses 1 kHz (the standalone default), which
        the EventsExecutor keeps with zero loss (docs/performance.md); this function
        keeps 200 Hz as its default for the SingleThreadedExecutor.
    max_speed : float, m/s
    sigma_max : float, m
        Guard limit on the principal sigma.
    noise_sigma : float, m
        Interferometer noise.
    arrive_tol : float, m
        Measured-to-target distance that counts as arrived.
    settle, verdict_timeout, move_timeout, time_limit : float, s
        Bounds of every wait; ``time_limit`` bounds the whole run.
    record : Path, optional
        MCAP output via :func:`recorder_factory`; if the recorder is not available a
        message says so and the session runs unrecorded.
    extra_nodes_factory : callable (context, metadata) -> nodes, optional
        More nodes for the same executor (called after the stack is up).
    log : callable
        Progress messages.
    executor : {'events', 'single'}
        Executor of the stack's nodes: rclpy's ``EventsExecutor`` (default; 5-10x
        cheaper per callback, docs/performance.md) or the ``SingleThreadedExecutor``.
        With ``'events'`` the extra nodes (the recorder) run on their own
        ``SingleThreadedExecutor`` in a second thread of this process: Jazzy's
        EventsExecutor raises ``SystemError`` on subscription callbacks that take the
        message info, which the recorder needs for its receive timestamps.
    true_geometry : Geometry, optional
        The virtual machine, given explicitly (``simulator.true_geometry: explicit``):
        the same machine can be measured with another configuration (e.g. calibrated
        parameters), which a draw from the configured nominal would not give.
    viz : bool
        Also run ``viz_node`` (``viz/machine``, ``viz/probe`` markers, recorded).
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from .nodes._executors import make_executor
    from .nodes._messages import covariance_from_pose
    from .nodes._qos import command_qos, data_qos
    from .nodes.interferometer_node import InterferometerNode
    from .nodes.kinematics_node import KinematicsNode
    from .nodes.workspace_guard_node import WorkspaceGuardNode

    if not plan:
        raise ValueError('the plan has no targets')
    if executor not in ('events', 'single'):
        raise ValueError(f"executor must be 'events' or 'single', got {executor!r}")
    shared = [Parameter(k, value=v) for k, v in config.to_parameters().items()]
    sim = shared + [Parameter('rate_hz', value=float(rate_hz)),
                    Parameter('simulator.seed', value=int(seed)),
                    Parameter('simulator.max_speed', value=float(max_speed)),
                    Parameter('simulator.noise_sigma', value=float(noise_sigma)),
                    Parameter('simulator.initial_position', value=[0.0, 0.0, 0.4])]
    if true_geometry is not None:
        sim += [Parameter('simulator.true_geometry', value='explicit')]
        sim += [Parameter(f'simulator.true.{k}', value=v)
                for k, v in true_geometry.to_dict().items()]
    guard = shared + [Parameter('guard.sigma_max', value=float(sigma_max))]

    if record is not None and extra_nodes_factory is None:
        extra_nodes_factory = recorder_factory(record)
        if extra_nodes_factory is None:
            log(f'recording to {record} is not available yet (cmm_ros.nodes.recorder_node '
                'cannot be imported); running without recording')
            record = None

    from .nodes._network import apply_network_profile
    from .nodes._security import check_security
    apply_network_profile()  # loopback-only DDS unless CMM_ROS_NETWORK=multi-host
    check_security()
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    nodes: list[Any] = []
    extra: list[Any] = []
    if executor == 'events':
        stack_executor: Any = make_executor('events', context)
    else:
        stack_executor = SingleThreadedExecutor(context=context)
    side = _SideExecutor(context) if executor == 'events' else None
    results: list[TargetResult] = []
    start = time.monotonic()
    deadline = start + time_limit
    timed_out = False
    try:
        interferometer = InterferometerNode(context=context, parameter_overrides=sim)
        # a live session: samples further than 1 s from the clock are refused as stale
        kinematics = KinematicsNode(context=context, parameter_overrides=[
            *shared, Parameter('max_sample_age', value=1.0)])
        guard_node = WorkspaceGuardNode(context=context, parameter_overrides=guard)
        driver = rclpy.create_node('session_driver', context=context)
        nodes = [interferometer, kinematics, guard_node, driver]
        if viz:  # markers of the machine and the covariance ellipsoid (cmm_ros.nodes.viz_node)
            from .nodes.viz_node import VizNode
            nodes.append(VizNode(context=context, parameter_overrides=shared))
        if extra_nodes_factory is not None:
            metadata = {
                'nominal': config.to_parameters(),
                'true_geometry': interferometer.true_geometry.to_dict(),
                'simulator_seed': int(seed), 'rate_hz': float(rate_hz),
                'plan': [{'name': t.name, 'point': list(t.point), 'dwell': t.dwell}
                         for t in plan],
            }
            extra = list(extra_nodes_factory(context, metadata))
        for node in nodes:
            stack_executor.add_node(node)
        for node in extra:
            if side is not None:
                side.add_node(node)
            else:
                stack_executor.add_node(node)
        if side is not None:
            side.start()
        nodes.extend(extra)

        verdicts: list[tuple[str, dict[str, float]]] = []
        poses: list[tuple[int, FloatArray, FloatArray]] = []

        def on_accepted(msg: Any) -> None:
            verdicts.append(('accepted', {}))

        def on_rejected(msg: Any) -> None:
            vals: dict[str, float] = {}
            for kv in msg.values:
                try:
                    vals[kv.key] = float(kv.value)
                except ValueError:
                    pass
            verdicts.append((msg.message, vals))

        def on_pose(msg: Any) -> None:
            p = msg.pose.pose.position
            poses.append((msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
                          np.array([p.x, p.y, p.z]), covariance_from_pose(msg)))

        driver.create_subscription(PointStamped, 'target/accepted', on_accepted, command_qos())
        driver.create_subscription(DiagnosticStatus, 'target/rejected', on_rejected,
                                   command_qos())
        driver.create_subscription(PoseWithCovarianceStamped, 'probe/pose', on_pose,
                                   data_qos())
        request = driver.create_publisher(PointStamped, 'target/request', command_qos())

        def spin_until(cond: Callable[[], bool], limit: float) -> bool:
            end = min(time.monotonic() + limit, deadline)
            while not cond():
                if time.monotonic() > end:
                    return False
                stack_executor.spin_once(timeout_sec=0.005)
            return True

        # wait until the pipeline delivers measurements
        if not spin_until(lambda: len(poses) > 0, 10.0):
            raise RuntimeError('no probe/pose within 10 s: the stack did not come up')
        for i, target in enumerate(plan):
            if time.monotonic() > deadline:
                timed_out = True
                results.extend(TargetResult(t, 'skipped') for t in plan[i:])
                break
            log(f'[{i + 1}/{len(plan)}] {target.name}: request '
                f'({", ".join(f"{v * 1e3:.1f}" for v in target.point)}) mm')
            verdicts.clear()
            msg = PointStamped()
            msg.header.frame_id = target.frame_id
            msg.header.stamp = driver.get_clock().now().to_msg()
            msg.point.x, msg.point.y, msg.point.z = target.point
            request.publish(msg)
            if not spin_until(lambda: bool(verdicts), verdict_timeout):
                results.append(TargetResult(target, 'no_verdict'))
                continue
            status, values = verdicts[0]
            if status != 'accepted':
                log(f'    refused: {status}')
                results.append(TargetResult(target, status, values))
                continue
            tgt = np.asarray(target.point)
            t_move = time.monotonic()
            poses.clear()

            def arrived(tgt: FloatArray = tgt) -> bool:
                return bool(poses) and float(np.linalg.norm(poses[-1][1] - tgt)) < arrive_tol
            if not spin_until(arrived, move_timeout):
                timed_out = time.monotonic() > deadline
                results.append(TargetResult(target, 'not_arrived'))
                continue
            move_time = time.monotonic() - t_move
            t_arrive = poses[-1][0]
            first = t_arrive + int(settle * 1e9)
            last = first + int(target.dwell * 1e9)
            # until a sample stamped after the window has come through the pipeline
            def past_window(last: int = last) -> bool:
                return bool(poses[-1][0] > last)
            spin_until(past_window, settle + target.dwell + 2.0)
            window = [(p, c) for s, p, c in poses if first <= s <= last]
            pts = np.array([p for p, _ in window]).reshape(-1, 3)
            cov = (np.mean([c for _, c in window], axis=0) if window
                   else np.full((3, 3), np.nan))
            res = TargetResult(target, 'accepted', {}, pts, cov, move_time)
            log(f'    {len(pts)} samples, error '
                f'{np.linalg.norm(res.error) * 1e6:.3f} um, predicted principal sigma '
                f'{res.principal_sigma * 1e6:.3f} um')
            results.append(res)
        # stop the driver, then let the samples in flight reach kinematics and the
        # recorder (bounded), so that every recorded joint_states has its probe outputs
        interferometer.destroy_timer(interferometer._timer)
        end_drain = time.monotonic() + 0.3
        while time.monotonic() < end_drain:
            stack_executor.spin_once(timeout_sec=0.01)
        refused = dict(kinematics.diagnostics.rejected)
        samples = interferometer.diagnostics.count
        true_geometry = interferometer.true_geometry
    finally:
        if side is not None:
            side.stop()
        for node in nodes:
            if node in extra and side is not None:
                side.executor.remove_node(node)
            else:
                stack_executor.remove_node(node)
            node.destroy_node()
        stack_executor.shutdown()
        if side is not None:
            side.executor.shutdown()
        rclpy.try_shutdown(context=context)
    return SessionResult(results, config, true_geometry, int(seed), float(rate_hz),
                         time.monotonic() - start, samples, refused, timed_out, record)


def summary_text(session: SessionResult) -> str:
    """Human summary: verdicts, measured mean vs target, predicted sigma vs scatter (um)."""
    lines = [f'session: {len(session.results)} targets, seed {session.seed}, '
             f'{session.rate_hz:g} Hz, {session.samples} samples, '
             f'{session.wall_time:.1f} s wall time'
             + (' (time limit reached)' if session.timed_out else '')]
    acc = [r for r in session.results if r.accepted]
    rej = [r for r in session.results if not r.accepted]
    lines.append(f'accepted {len(acc)}, refused {len(rej)}'
                 + (': ' + ', '.join(f'{r.target.name} ({r.status})' for r in rej) if rej
                    else ''))
    head = (f'{"target":<18} {"x":>7} {"y":>7} {"z":>7}  {"verdict":<15}{"n":>5} '
            f'{"ex":>7} {"ey":>7} {"ez":>7} {"|e|":>6}  {"d_M":>5} {"in95":>4}  '
            f'{"sig1":>6} {"a95":>6}  {"obs sx":>6} {"obs sy":>6} {"obs sz":>6}')
    lines += ['', 'positions in mm; e = measured mean - target, um; d_M = Mahalanobis '
              'distance of e against the published covariance (inside the 95 % ellipsoid: '
              f'd_M <= {K95_3D:.4f}); sig1 = largest principal standard deviation, um; '
              'a95 = largest semi-axis of the 95 % ellipsoid, um; obs = observed scatter, um',
              f'published covariance: {session.config.convention_text}',
              head, '-' * len(head)]
    for r in session.results:
        x, y, z = (v * 1e3 for v in r.target.point)
        flag = '' if r.as_expected else f'  (expected {r.target.expect})'
        row = f'{r.target.name[:18]:<18} {x:7.1f} {y:7.1f} {z:7.1f}  {r.status:<15}'
        if r.accepted and len(r.points):
            e = r.error * 1e6
            s = r.principal_sigma * 1e6
            sc = r.scatter * 1e6
            row += (f'{len(r.points):5d} {e[0]:7.3f} {e[1]:7.3f} {e[2]:7.3f} '
                    f'{np.linalg.norm(e):6.3f}  {r.mahalanobis:5.2f} '
                    f'{"yes" if r.inside95 else "NO":>4}  {s:6.3f} {K95_3D * s:6.3f}  '
                    f'{sc[0]:6.4f} {sc[1]:6.4f} {sc[2]:6.4f}')
        elif 'sigma_principal' in r.guard:
            row += f'{"":5} guard: principal sigma {r.guard["sigma_principal"] * 1e6:.3f} um'
        elif 'leg_1' in r.guard:
            legs = [r.guard[f'leg_{i}'] * 1e3 for i in (1, 2, 3)]
            row += (f'{"":5} guard: legs {", ".join(f"{v:.1f}" for v in legs)} mm, range '
                    f'[{r.guard["l_min"] * 1e3:.0f}, {r.guard["l_max"] * 1e3:.0f}] mm')
        elif 'frame_margin' in r.guard:
            row += f'{"":5} guard: {-r.guard["frame_margin"] * 1e3:.1f} mm outside the frame'
        lines.append(row + flag)
    if acc:
        dm = np.array([r.mahalanobis for r in acc if len(r.points)])
        scat = np.array([r.scatter for r in acc if len(r.points) > 1]) * 1e6
        lines += ['', 'interpretation: the error of the mean is the simulated machine\'s '
                  'systematic deviation (one machine, so it is correlated between targets: '
                  'the targets are not independent trials);',
                  f'  Mahalanobis distance d_M: median {np.median(dm):.2f}, max {dm.max():.2f}; '
                  f'{int(np.sum(dm <= K95_3D))} of {dm.size} inside the 95 % ellipsoid. The '
                  'simulator draws each deviation uniformly within +-eps;',
                  f'  the published covariance: {session.config.convention_text} '
                  '(over many machines its 95 % region holds ~96 % of the true errors with the '
                  'rectangular convention, ~52 % with eps = 3 sigma: cmm coverage).',
                  '  The observed scatter is interferometer noise only '
                  f'(median {np.median(scat):.4f} um per axis), far below the predicted sigma.']
    lines.append(f'kinematics refused samples: {session.refused_samples or "none"}')
    bad = [r for r in session.results if not r.as_expected]
    if bad:
        lines.append('UNEXPECTED: ' + ', '.join(f'{r.target.name} -> {r.status} (expected '
                                                f'{r.target.expect})' for r in bad))
    if session.recorded is not None:
        lines.append(f'recorded to {session.recorded}')
    return '\n'.join(lines)


def plot_session(session: SessionResult, path: str | Path) -> Path:
    """Top view of the targets with verdicts, and error / sigma / scatter per target."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    f = session.config.geometry.frame_joints() * 1e3
    tri = np.vstack([f, f[:1]])
    ax1.plot(tri[:, 0], tri[:, 1], 'k-', lw=1, label='frame triangle')
    ax1.add_patch(plt.Rectangle((-50, -50), 100, 100, fill=False, ls='--', color='grey',
                                label='100 mm envelope'))
    for r in session.results:
        x, y, _ = (v * 1e3 for v in r.target.point)
        if r.accepted:
            ax1.plot(x, y, 'o', color='tab:green', ms=7)
        else:
            ax1.plot(x, y, 'x', color='tab:red', ms=9, mew=2)
            ax1.annotate(r.status, (x, y), textcoords='offset points', xytext=(5, 5),
                         fontsize=8, color='tab:red')
    ax1.plot([], [], 'o', color='tab:green', label='accepted')
    ax1.plot([], [], 'x', color='tab:red', label='refused')
    ax1.set_xlabel('x [mm]')
    ax1.set_ylabel('y [mm]')
    ax1.set_aspect('equal')
    ax1.set_title('targets (top view, cmm_frame)')
    ax1.legend(fontsize=8, loc='lower left')
    acc = [r for r in session.results if r.accepted and len(r.points) > 1]
    if acc:
        idx = np.arange(len(acc))
        ax2.bar(idx - 0.2, [np.linalg.norm(r.error) * 1e6 for r in acc], 0.4,
                label='|mean - target|')
        ax2.bar(idx + 0.2, [r.principal_sigma * 1e6 for r in acc], 0.4,
                label='predicted principal sigma')
        ax2.plot(idx, [K95_3D * r.principal_sigma * 1e6 for r in acc], 'k_', ms=20, mew=2,
                 label=f'k95 = {K95_3D:.3f} x sigma')
        ax2.plot(idx, [float(np.max(r.scatter)) * 1e6 for r in acc], 'v', color='tab:purple',
                 label='observed scatter (max axis)')
        ax2.set_yscale('log')
        ax2.set_xticks(idx, [r.target.name for r in acc], rotation=40, ha='right', fontsize=8)
        ax2.set_ylabel('um')
        ax2.legend(fontsize=8)
    ax2.set_title('accepted targets: error, predicted sigma, scatter')
    fig.suptitle(f'cmm session (seed {session.seed}, {session.rate_hz:g} Hz)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
