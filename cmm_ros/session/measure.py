"""Measuring a program on the live stack: :func:`run_live` and its driver node.

The stack comes up in one process the way ``cmm session`` brings it up (the
interferometer driver with ``simulator.workpiece`` and the machine seed, kinematics,
the guard, optionally viz and the recorder), then :class:`MeasureDriver` sends each
feature's planned points (:func:`cmm_ros.core.measure.planning.plan`) as one
``probe/request`` and collects what comes back, matched **by identity**, never by
order:

- the guard's verdict: ``probe/accepted`` carries the request's stamp;
  ``target/rejected`` carries it in its values (``stamp_ns``, ``request: probe``);
- each ``probe/trigger`` row names its request (``request_sec``/``request_nanosec``) and
  its point (``index``);
- each ``probe/contact`` is stamped with its trigger row's stamp (the latched sample),
  which names the row, hence the request and the point.

Tip centres are ``contact position - r * direction`` with the qualified tip radius
``r = probe.tip_radius - probe.pretravel_mean`` (what kinematics compensated); a point without
contact (no surface within the search, refused, collision, not executed) has a NaN
centre. The recording carries every topic of the run plus the ``cmm_ros.measure_results``
metadata record (the program, and per point its feature, outcome, tip centre,
direction and stamps: :func:`results_record`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.node import Node

from ..core.arrays import FloatArray
from ..core.model.config import CmmConfig
from ..core.model.geometry import Geometry
from ..core.simulation.probing import OUTCOMES
from .driver import DRAIN_LIMIT, SESSION_MAX_SAMPLE_AGE
from .options import StackOptions
from .report import load_yaml_record, yaml_record
from .stack import SessionNodes, Stack, drain, recorder_factory, session_stack

__all__ = ['MEASURE_RESULTS_NAME', 'MEASURE_RESULTS_FORMAT', 'PointOutcome',
           'RequestOutcome', 'LiveResult', 'MeasureDriver', 'run_live', 'results_record',
           'parse_results_record', 'live_stack', 'start_position']


#: Name and format of the MCAP metadata record of a live measurement.
MEASURE_RESULTS_NAME = 'cmm_ros.measure_results'
MEASURE_RESULTS_FORMAT = 'cmm_ros.measure_results/1'
#: Outcome of a point whose request got no verdict or rows in time.
TIMED_OUT = 'timed_out'
#: Outcome of every point of a request the guard refused.
GUARD_REFUSED = 'guard_refused'


@dataclass
class PointOutcome:
    """What came back for one planned point.

    Attributes
    ----------
    outcome : str
        :data:`~cmm_ros.core.simulation.probing.OUTCOMES`, ``guard_refused`` or
        ``timed_out`` (no row yet).
    trigger_ns : int or None
        Stamp of its ``probe/trigger`` row (the latched sample).
    position : (3,) float array, m
        ``probe/contact`` position (tip-compensated surface point), NaN without contact.
    covariance : (3, 3) float array, m^2
        Its position covariance (NaN without contact).
    centre : (3,) float array, m
        Tip centre (NaN without contact).
    """

    outcome: str = TIMED_OUT
    trigger_ns: int | None = None
    position: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    covariance: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))
    centre: FloatArray = field(default_factory=lambda: np.full(3, np.nan))


@dataclass
class RequestOutcome:
    """One ``probe/request`` (a feature) and what came back.

    Attributes
    ----------
    feature : str
    stamp_ns : int
        The request's identity.
    points, normals : (n, 3) float array
        Planned nominal points (m) and outward normals.
    verdict : str or None
        ``accepted``, a guard reason, or None (none yet).
    verdict_values : dict
        The guard's numbers of a refusal.
    rows : list of PointOutcome
    """

    feature: str
    stamp_ns: int
    points: FloatArray
    normals: FloatArray
    verdict: str | None = None
    verdict_values: dict[str, str] = field(default_factory=dict)
    rows: list[PointOutcome] = field(default_factory=list)

    def done(self) -> bool:
        """Refused, or every row in and every contact row with its contact."""
        if self.verdict is None:
            return False
        if self.verdict != 'accepted':
            return True
        return all(r.trigger_ns is not None
                   and (r.outcome != 'contact' or np.isfinite(r.position).all())
                   for r in self.rows)


class MeasureDriver(Node):
    """Sends ``probe/request`` clouds and matches every answer to its request and point.

    Parameters
    ----------
    tip_radius : float, m
        The stack's compensation radius ``probe.tip_radius - probe.pretravel_mean`` (tip
        centre = contact - r * direction).
    **kwargs
        Passed to ``rclpy.node.Node`` (``context``...).

    Attributes
    ----------
    requests : dict of int to RequestOutcome
        By request stamp (ns).
    unmatched : dict of str to int
        Answers that named no request of this driver (``trigger``, ``contact``,
        ``verdict``): another client on the same stack, counted, never used.
    """

    def __init__(self, tip_radius: float, node_name: str = 'measure_driver', **kwargs: Any):
        from sensor_msgs.msg import PointCloud2

        from ..nodes.node_base import subscribe
        from ..nodes.qos import command_qos
        super().__init__(node_name, **kwargs)
        self.tip_radius = float(tip_radius)
        self.requests: dict[int, RequestOutcome] = {}
        self._by_trigger: dict[int, tuple[int, int]] = {}
        self._early_contacts: dict[int, Any] = {}
        self.unmatched = {'trigger': 0, 'contact': 0, 'verdict': 0}
        self._last_stamp = 0
        self._pub = self.create_publisher(PointCloud2, 'probe/request', command_qos())
        subscribe(self, {'probe/accepted': self._on_accepted, 'target/rejected': self._on_rejected,
                         'probe/trigger': self._on_trigger, 'probe/contact': self._on_contact})

    @property
    def publisher(self) -> Any:
        """The ``probe/request`` publisher (for matching checks)."""
        return self._pub

    def request(self, feature: str, points: Any, normals: Any) -> RequestOutcome:
        """Publish one feature's points as a ``probe/request``; its record.

        The stamp is the node's clock, made strictly increasing so that it identifies the
        request.
        """
        from ..nodes.probing import request_message
        stamp = max(int(self.get_clock().now().nanoseconds), self._last_stamp + 1)
        self._last_stamp = stamp
        msg = request_message(stamp, points, normals)
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        rec = RequestOutcome(feature, stamp, p, np.asarray(normals, dtype=float).reshape(-1, 3),
                             rows=[PointOutcome() for _ in range(len(p))])
        self.requests[stamp] = rec
        self._pub.publish(msg)
        return rec

    # ------------------------------------------------------------------ answers
    def _on_accepted(self, msg: Any) -> None:
        from ..nodes.messages import stamp_to_ns
        rec = self.requests.get(stamp_to_ns(msg.header.stamp))
        if rec is None:
            self.unmatched['verdict'] += 1
            return
        rec.verdict = 'accepted'

    def _on_rejected(self, msg: Any) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        if values.get('request') != 'probe':
            return  # a target's refusal, not a probing request's
        try:
            stamp = int(values.get('stamp_ns', ''))
        except ValueError:
            self.unmatched['verdict'] += 1
            return
        rec = self.requests.get(stamp)
        if rec is None:
            self.unmatched['verdict'] += 1
            return
        rec.verdict = str(msg.message)
        rec.verdict_values = values
        for row in rec.rows:
            row.outcome = GUARD_REFUSED

    def _on_trigger(self, msg: Any) -> None:
        from ..nodes.probing import unpack_trigger
        try:
            stamp_ns, rows = unpack_trigger(msg)
        except ValueError:
            self.unmatched['trigger'] += 1
            return
        for row in rows:
            req = int(row['request_sec']) * 1_000_000_000 + int(row['request_nanosec'])
            rec = self.requests.get(req)
            index = int(row['index'])
            if rec is None or not 0 <= index < len(rec.rows):
                self.unmatched['trigger'] += 1
                continue
            code = int(row['outcome'])
            point = rec.rows[index]
            point.outcome = OUTCOMES[code] if code < len(OUTCOMES) else 'refused'
            point.trigger_ns = stamp_ns
            self._by_trigger[stamp_ns] = (req, index)
            early = self._early_contacts.pop(stamp_ns, None)
            if early is not None:
                self._on_contact(early)

    def _on_contact(self, msg: Any) -> None:
        from ..nodes.messages import covariance_from_pose, stamp_to_ns
        stamp = stamp_to_ns(msg.header.stamp)
        key = self._by_trigger.get(stamp)
        if key is None:  # its trigger row may still be on its way (another topic)
            if len(self._early_contacts) < 10_000:
                self._early_contacts[stamp] = msg
            else:
                self.unmatched['contact'] += 1
            return
        rec = self.requests[key[0]]
        point = rec.rows[key[1]]
        p = msg.pose.pose.position
        point.position = np.array([p.x, p.y, p.z])
        point.covariance = covariance_from_pose(msg)
        direction = -rec.normals[key[1]]
        point.centre = point.position - self.tip_radius * direction

    def all_done(self) -> bool:
        """Every request sent so far is answered completely."""
        return all(r.done() for r in self.requests.values())


@dataclass
class LiveResult:
    """A program measured on the live stack.

    Attributes
    ----------
    contacts : dict of str to Contacts
        Per feature (``cmm_ros.core.measure.planning.Contacts``): what
        :func:`~cmm_ros.core.measure.evaluation.evaluate` takes.
    requests : list of RequestOutcome
        In the program's feature order.
    counts : dict of str to int
        Points by outcome (``contact``, ``surface_not_found``, ``collision``,
        ``refused``, ``guard_refused``, ``timed_out``).
    true_geometry : Geometry
        The virtual machine's (known to the simulator only).
    seed : int
    bag : Path or None
    elapsed : float, s
    diagnostics : dict
        The driver's and kinematics' probing counters at the end.
    """

    contacts: dict[str, Any]
    requests: list[RequestOutcome]
    counts: dict[str, int]
    true_geometry: Any
    seed: int
    bag: Path | None
    elapsed: float
    diagnostics: dict[str, Any]


def _counts(requests: Sequence[RequestOutcome]) -> dict[str, int]:
    out = {name: 0 for name in (*OUTCOMES, GUARD_REFUSED, TIMED_OUT)}
    for rec in requests:
        for row in rec.rows:
            out[row.outcome] = out.get(row.outcome, 0) + 1
    return out


def _counts_line(counts: Mapping[str, int]) -> str:
    """The one line of a run's :func:`_counts`: contacts, misses, collisions, refusals."""
    return (f'{counts["contact"]} contact(s), {counts["surface_not_found"]} without surface, '
            f'{counts["collision"]} collision(s), {counts["refused"] + counts[GUARD_REFUSED]} '
            f'refused, {counts[TIMED_OUT]} timed out')


#: Largest program file copied into the results record, bytes.
MAX_PROGRAM_TEXT = 1 << 20


def results_record(program: Any, requests: Sequence[RequestOutcome], tip_radius: float,
                   characteristics: Sequence[Mapping[str, Any]] = ()) -> dict[str, str]:
    """The :data:`MEASURE_RESULTS_NAME` record (MCAP metadata is str -> str).

    ``program``: its name, source file and (up to :data:`MAX_PROGRAM_TEXT`) the file's
    text; ``tip_radius`` m (the compensation radius); ``features``: per feature its
    request stamp, the guard's verdict and per point ``point`` (nominal, m), ``normal``,
    ``outcome``, ``trigger_ns`` and ``centre`` (tip centre, m, or null);
    ``characteristics``: the evaluated ones (``CharacteristicResult.summary()``, SI).
    """

    def vec(v: Any) -> list[float] | None:
        a = np.asarray(v, dtype=float)
        return [float(x) for x in a] if np.isfinite(a).all() else None

    feats = [{'name': r.feature, 'request_ns': int(r.stamp_ns), 'verdict': r.verdict,
              'points': [{'point': vec(r.points[i]), 'normal': vec(r.normals[i]),
                          'outcome': row.outcome, 'trigger_ns': row.trigger_ns,
                          'centre': vec(row.centre)} for i, row in enumerate(r.rows)]}
             for r in requests]
    source = str(getattr(program, 'source', '') or '')
    text = None
    if source:
        try:
            path = Path(source)
            if path.is_file() and path.stat().st_size <= MAX_PROGRAM_TEXT:
                text = path.read_text()
        except (OSError, UnicodeDecodeError):
            text = None
    doc = {'program': {'name': str(getattr(program, 'name', '')), 'source': source,
                       'text': text},
           'tip_radius': float(tip_radius), 'features': feats,
           'characteristics': [dict(c) for c in characteristics]}
    return yaml_record(MEASURE_RESULTS_FORMAT, doc)


def parse_results_record(record: Mapping[str, str]) -> dict[str, Any]:
    """The document of a :func:`results_record`; ValueError for one it did not write."""
    doc = load_yaml_record(record, MEASURE_RESULTS_NAME, MEASURE_RESULTS_FORMAT)
    if not isinstance(doc, dict) or not isinstance(doc.get('features'), list):
        raise ValueError(f'{MEASURE_RESULTS_NAME}: expected a mapping with features')
    return doc


#: Where the platform starts without a workpiece (the envelope centre), m.
HOME = (0.0, 0.0, 0.4)
#: Clearance of the start position above the workpiece's top, m.
START_CLEARANCE = 0.01


def start_position(workpiece: Any) -> tuple[float, float, float]:
    """Where the platform starts: :data:`HOME`, or above a workpiece that reaches it.

    ``START_CLEARANCE`` above the top of the workpiece's true solid (its smallest z: the
    platform side), at x = y = 0; never lower than :data:`HOME`. A platform starting
    inside the part would make every probing request a collision.
    """
    if workpiece is None or not workpiece.features:
        return HOME
    top = min(float(np.asarray(f.bounds[0])[2]) for f in workpiece.features)
    return (0.0, 0.0, min(HOME[2], top - START_CLEARANCE))


@contextmanager
def live_stack(config: CmmConfig, workpiece: str | Path | None, *, seed: int = 0,
               rate_hz: float = 1000.0, max_speed: float = 0.05, noise_sigma: float = 1e-9,
               probe: Mapping[str, Any] | None = None, executor: str = 'events',
               viz: bool = False, record: Path | None = None,
               metadata: Mapping[str, Any] | None = None,
               true_geometry: Geometry | None = None,
               ) -> Iterator[tuple[Stack, SessionNodes]]:
    """The measurement stack with a workpiece, up for the ``with`` block.

    As :func:`cmm_ros.session.stack.session_stack`: the driver (``simulator.seed`` =
    ``seed``, drawn true geometry, ``simulator.workpiece``), kinematics (samples further
    from the clock than the session's ``SESSION_MAX_SAMPLE_AGE`` refused: a loaded
    one-process stack falls seconds behind), the guard and the recorder (side thread with the
    events executor), viz if asked; ``probe`` gives ``probe.*`` values (names without
    the prefix) to every node. The platform starts at :func:`start_position`.
    """
    from rclpy.parameter import Parameter
    wp = None
    if workpiece is not None:
        from ..core.measure.workpiece import load_workpiece
        wp = load_workpiece(workpiece)
    where = '' if workpiece is None else str(workpiece)
    extra = {'shared': [Parameter(f'probe.{k}', value=v) for k, v in (probe or {}).items()],
             'interferometer_node': [Parameter('simulator.workpiece', value=where)],
             'viz_node': [Parameter('workpiece', value=where)]}
    factory = None
    if record is not None:
        factory = recorder_factory(record)
        if factory is None:
            raise RuntimeError('the session recorder is not available')
    with session_stack(config, seed=seed, rate_hz=rate_hz, max_speed=max_speed,
                       sigma_max=None, noise_sigma=noise_sigma, executor=executor,
                       true_geometry=true_geometry, viz=viz, extra_nodes_factory=factory,
                       max_sample_age=SESSION_MAX_SAMPLE_AGE,
                       initial_position=start_position(wp), extra_parameters=extra,
                       metadata=metadata) as (stack, nodes):
        yield stack, nodes


def _evaluated(program: Any, contacts: Mapping[str, Any], log: Callable[[str], None]
               ) -> list[dict[str, Any]]:
    """``evaluation.evaluate`` summaries for the record; [] (said) when it cannot run."""
    from ..core.measure.evaluation import evaluate
    try:
        return [r.summary() for r in evaluate(program, contacts)]
    except ValueError as exc:
        log(f'characteristics not evaluated for the recording: {exc}')
        return []


def _record_measure(nodes: SessionNodes, program: Any, requests: Sequence[RequestOutcome],
                    contacts: Mapping[str, Any], r_eff: float,
                    log: Callable[[str], None]) -> None:
    """The :data:`MEASURE_RESULTS_NAME` record (with the program's evaluated
    characteristics, when there is a program) into the recorder(s) among the nodes."""
    summaries = _evaluated(program, contacts, log) if program is not None else []
    for node in nodes.extra:
        if callable(getattr(node, 'add_record', None)):
            node.add_record(MEASURE_RESULTS_NAME,
                            results_record(program, requests, r_eff, summaries))


def _probe_values(probe: Mapping[str, Any] | None) -> dict[str, Any]:
    """Every ``probe.*`` value without the prefix: ``probe``'s, else the default."""
    from ..nodes.params import probe_specs
    values = {s.name[len('probe.'):]: s.default for s in probe_specs()}
    values.update(probe or {})
    return values


def _motion_bound(plans: Sequence[Any], probe: Any, max_speed: float) -> float:
    """A generous bound (s) on the machine time of the plan: transits + searches."""
    pts = np.concatenate([np.asarray(p.points).reshape(-1, 3) for p in plans])
    path = float(np.linalg.norm(np.diff(np.vstack([[0.0, 0.0, 0.4], pts]), axis=0),
                                axis=1).sum())
    search = (float(probe['approach_distance']) + float(probe['search_distance'])) \
        / float(probe['speed'])
    return 3.0 * (path / max_speed + len(pts) * (search + 0.2)) + 10.0


def run_live(program: Any, workpiece_path: str | Path | None, config: CmmConfig,
             machine_seed: int = 0, bag_path: Path | None = None, *,
             part_frame: Any = None, probe: Mapping[str, Any] | None = None,
             points: Sequence[tuple[str, Any, Any]] | None = None,
             rate_hz: float = 1000.0, max_speed: float = 0.05, noise_sigma: float = 1e-9,
             executor: str = 'events', viz: bool = False, time_limit: float | None = None,
             verdict_timeout: float = 10.0, log: Callable[[str], None] = print,
             true_geometry: Geometry | None = None) -> LiveResult:
    """Measure ``program`` on the in-process live stack; contacts per feature and counts.

    Parameters
    ----------
    program : Program
        ``cmm_ros.core.measure.program.Program``; its points are
        ``planning.plan(program, part_frame)``. May be None when ``points`` is given.
    workpiece_path : str or Path or None
        The workpiece on the table (``simulator.workpiece``).
    config : CmmConfig
        Nominal configuration of every node.
    machine_seed : int
        ``simulator.seed``: ``seed`` of :class:`~cmm_ros.session.options.StackOptions`.
    bag_path : Path, optional
        Record the run (every topic, plus :data:`MEASURE_RESULTS_NAME`).
    part_frame : PartFrame, optional
        Passed to ``plan``.
    probe : mapping, optional
        ``probe.*`` values without the prefix (e.g. ``{'speed': 0.005}``); the rest are
        the parameter defaults.
    points : sequence of (name, points (n, 3), normals (n, 3)), optional
        Probe these instead of a program's plan.
    rate_hz, max_speed, noise_sigma, executor, viz, true_geometry
        The simulated stack: :class:`~cmm_ros.session.options.StackOptions` documents each.
    time_limit : float, s, optional
        Bound of the whole measurement (default: three times the planned motion).
    verdict_timeout : float, s
        Bound on the stack's start-up and on each verdict.
    log : callable
        Progress messages.

    Returns
    -------
    LiveResult

    Raises
    ------
    ValueError
        No points, or ``program`` and ``points`` both None.
    RuntimeError
        The stack did not come up (no matched guard, no samples).
    """
    from ..core.measure.planning import Contacts
    probe_values = _probe_values(probe)
    plans = _live_plans(program, points, part_frame)
    r_eff = float(probe_values['tip_radius']) - float(probe_values['pretravel_mean'])
    bound = time_limit if time_limit is not None else _motion_bound(plans, probe_values,
                                                                    max_speed)
    options = StackOptions(machine_seed, rate_hz, max_speed, noise_sigma, executor,
                           true_geometry, viz)
    start = time.monotonic()
    meta: dict[str, Any] = {'measure': {
        'program': None if program is None else str(getattr(program, 'name', '')),
        'workpiece': None if workpiece_path is None else str(workpiece_path),
        'probe': dict(probe_values)}}
    with live_stack(config, workpiece_path, probe=probe_values, record=bag_path, metadata=meta,
                    **options.arguments()) as (stack, nodes):
        driver = stack.add(MeasureDriver(r_eff, context=stack.context))
        requests = _drive(stack, nodes, driver, plans, start + verdict_timeout + bound,
                          verdict_timeout, bound, log)
        contacts = {rec.feature: Contacts(np.array([row.centre for row in rec.rows]),
                                          -rec.normals, r_eff) for rec in requests}
        if bag_path is not None:
            _record_measure(nodes, program, requests, contacts, r_eff, log)
        diag = {'driver': nodes.interferometer.probing_status(),
                'kinematics_contacts': nodes.kinematics.contacts,
                'unmatched': dict(driver.unmatched)}
        true = nodes.interferometer.true_geometry
    counts = _counts(requests)
    log(_counts_line(counts))
    return LiveResult(contacts, requests, counts, true, int(machine_seed), bag_path,
                      time.monotonic() - start, diag)


def _live_plans(program: Any, points: Sequence[tuple[str, Any, Any]] | None,
                part_frame: Any) -> list[Any]:
    """The features to probe: ``points`` as given, else the program's plan (checked)."""
    from ..core.measure.planning import plan
    if points is not None:
        from types import SimpleNamespace
        plans: list[Any] = [SimpleNamespace(name=n, points=np.asarray(p, dtype=float),
                                            normals=np.asarray(q, dtype=float))
                            for n, p, q in points]
    elif program is not None:
        plans = list(plan(program, part_frame))
    else:
        raise ValueError('run_live needs a program or points')
    if not plans or not all(len(p.points) for p in plans):
        raise ValueError('run_live: a feature without points')
    return plans


def _drive(stack: Stack, nodes: SessionNodes, driver: MeasureDriver, plans: Sequence[Any],
           deadline: float, verdict_timeout: float, bound: float,
           log: Callable[[str], None]) -> list[RequestOutcome]:
    """Request every feature's points once the stack is up, spin until each is answered
    or ``deadline`` (monotonic s); the requests in stamp order."""
    guard_ready = stack.spin_until(
        lambda: driver.publisher.get_subscription_count() >= 1
        and nodes.kinematics.diagnostics.count > 0, verdict_timeout)
    if not guard_ready:
        raise RuntimeError(f'the stack did not come up within {verdict_timeout:g} s '
                           '(no guard subscribed to probe/request, or no samples)')
    for p in plans:
        rec = driver.request(p.name, p.points, p.normals)
        log(f'{p.name}: {len(p.points)} point(s) requested (stamp {rec.stamp_ns})')
    if not stack.spin_until(driver.all_done, deadline - time.monotonic()):
        log(f'time limit ({bound:.0f} s of motion) reached: unanswered points are '
            f'{TIMED_OUT}')
    nodes.interferometer.stop()
    short = drain(stack, nodes, DRAIN_LIMIT)   # the last samples reach the recorder
    if short:
        log(f'after {DRAIN_LIMIT:g} s still in flight (not recorded): {short}')
    return [driver.requests[s] for s in sorted(driver.requests)]
