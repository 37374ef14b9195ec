"""``kinematics_node``: leg readings -> probe position with its 15-parameter covariance.

Subscribes ``joint_states``; publishes ``probe/point`` (PointStamped) and
``probe/pose`` (PoseWithCovarianceStamped: 3x3 position covariance in the top-left
block, identity orientation with a zero orientation block, see docs/nodes.md) in
``frame_id`` (``cmm_frame``), stamped with the measurement's stamp.

The published covariance is the **total** of one sample: the systematic (geometric)
part J Lambda_p J^T, the same for every sample and correlated between points, plus the
random interferometer part J_l diag(noise_sigma^2) J_l^T (parameter ``noise_sigma``),
independent per sample; both are added in parameter space (the noise on the leg
slots), so the per-message cost is unchanged. ``/diagnostics`` states the two parts
separately at the last accepted point (``sigma_systematic.*``, ``sigma_random.*``,
:mod:`.kinematics_uncertainty`): averaging n samples reduces only the random one
(docs/uncertainty.md).

Refused samples (never published, counted by reason on ``/diagnostics``):
``wrong_names``, ``wrong_length``, ``non_finite``, ``invalid_stamp`` (``nanosec``
>= 1e9), ``future`` (stamp more than ``max_future`` ahead of the node's clock; on by
default, so that one sample stamped years ahead cannot make every later sample
``stamp_backwards``), ``stamp_backwards`` (stamp earlier
than the last accepted one), ``stale`` (stamp further than ``max_sample_age`` from the
node's clock, when that check is on), ``out_of_range`` (a physical leg outside
[l_min - range_margin, l_max + range_margin]), ``inconsistent`` (no real forward
solution), ``singular`` (covariance undefined).

Per-message work: a :class:`~cmm_ros.core.model.errormodel.KinematicsModel` (the
configuration's parameter covariance plus the reading noise, joint and leg offsets,
per-leg constants) is built once per configuration (start and valid live changes) by
:func:`~cmm_ros.core.model.kinematics_model.published_model`, the factory ``cmm reprocess`` uses
too; a sample goes through its scalar path
``solve_one`` (Python floats, no numpy call), about 7 us instead of ~0.65 ms through
the generic batch functions with N = 1 (docs/performance.md).

The published covariance is J Lambda_p J^T with Lambda_p from ``tolerance.*`` (the
rectangular convention by default) or, when set, the full 15 x 15
``tolerance.covariance`` (e.g. a calibration's posterior); a full Lambda_p goes through
the model's 9 x 9 form over (a_i, b_i, o_i), about 5 us per sample in ``solve_one``.

Batched mode: ``joint_states_block`` (sensor_msgs/PointCloud2, fields t l1 l2 l3
valid, see ``batch``) is solved in one vectorised call (``KinematicsModel.solve``)
and published on ``probe/points_block`` (t x y z cxx cxy cxz cyy cyz czz status);
refused samples stay in the block with NaN values and their status code, and are
counted by reason like per-sample refusals.

Probing: each ``probe/trigger`` row with outcome 0 (contact) becomes one
``probe/contact`` (:meth:`KinematicsNode.contact`: tip-compensated surface point,
orientation +z onto the outward normal, covariance as ``probe/pose`` plus the probe's
stated part), stamped with the row's stamp; counted on ``/diagnostics``.

Loss: samples missing from the driver's stream are counted from the stamp grid
(``samples_missing``, :class:`.sequence.StampGrid`; the period is ``stream.rate_hz``
or learned from the stream), per-sample and batched.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from rclpy.clock import ROSClock
from sensor_msgs.msg import JointState, PointCloud2

from ..core.model.errormodel import DEFAULT_RANGE_MARGIN, STATUS_NAMES
from ..core.model.kinematics_model import published_model
from ..wire.cdr import CloudEncoder, ProbeEncoder
from . import diagnostics as diag
from .batch import (
    LEG_FIELDS,
    PROBE_FIELDS,
    BlockError,
    block_times_ns,
    parse_block,
    unpack_block_cdr,
)
from .kinematics_uncertainty import uncertainty_split
from .messages import (
    CMM_FRAME,
    SampleError,
    legs_tuple_from_joint_state,
    ns_to_stamp,
    pose_with_covariance,
)
from .node_base import StackNode
from .params import NodeParameters, ParamSpec
from .probing import OUTCOMES, check_probe, normal_quaternion, touch_probe, unpack_trigger
from .qos import DEFAULT_DEPTH, data_qos
from .runner import node_main
from .sequence import StampGrid

__all__ = ['KinematicsNode', 'main', 'node_specs', 'REFUSAL_REASONS']

NAME = 'kinematics_node'
#: What ``kinematics_node --help`` says it does.
DESCRIPTION = ('Forward kinematics with 15-parameter covariance of the tripod CMM: '
               'joint_states -> probe/point, probe/pose.')

#: A matched leg stream silent this long (s) is a WARN on /diagnostics: the stream runs at
#: hundreds of Hz, so two status periods without a message is a fault, not a lull (a
#: publisher whose sample budget is spent says so itself, state ``done``).
INPUT_SILENT_S = 2.0

REFUSAL_REASONS = ('wrong_names', 'wrong_length', 'non_finite', 'invalid_stamp', 'future',
                   'stamp_backwards', 'stale', 'out_of_range', 'inconsistent', 'singular',
                   'bad_block')

_DETAIL = {
    'non_finite': 'a non-finite position',
    'out_of_range': 'a physical leg outside [l_min - range_margin, l_max + range_margin]',
    'inconsistent': 'lengths with no real solution (z > 0)',
    'singular': 'covariance undefined (legs coplanar)',
}


def node_specs() -> list[ParamSpec]:
    """This node's own parameters."""
    return [
        ParamSpec('frame_id', CMM_FRAME, 'frame of probe/point and probe/pose', read_only=True),
        ParamSpec('qos.depth', DEFAULT_DEPTH, 'history depth of joint_states and probe/* '
                  '(RELIABLE)', '', 1, 100000, read_only=True),
        ParamSpec('qos.block_depth', 100, 'history depth of joint_states_block and '
                  'probe/points_block (RELIABLE; blocks, not samples)', '', 1, 10000,
                  read_only=True),
        ParamSpec('range_margin', DEFAULT_RANGE_MARGIN, 'accepted excess of a physical leg beyond '
                  '[l_min, l_max]', 'm', 0.0, 1e-2, safety=True),
        ParamSpec('max_future', 5.0, 'refuse a sample (reason future) stamped more than this '
                  'ahead of the node clock, whatever max_sample_age; 0 = off (then one '
                  'sample stamped far ahead blocks every later one as stamp_backwards)', 's',
                  0.0, 3600.0, safety=True,
                  doc='5 s: far above any clock offset between hosts synchronised by NTP/PTP '
                      'and any delivery delay, far below a wrong stamp that would block the '
                      'stream; 0 is not recommended.'),
        ParamSpec('stream.rate_hz', 0.0, 'rate of the driver\'s stamp grid, for counting '
                  'missing samples (samples_missing); 0 = learn it from the stream', 'Hz',
                  0.0, 1e7, read_only=True,
                  doc='Learnt: the smallest step of the first 16 steps.'),
        ParamSpec('max_sample_age', 0.0, 'refuse a sample (reason stale) whose stamp is further '
                  'than this from the node clock (ROS time, so /clock under use_sim_time); '
                  '0 = off, the default, so that bag replays without /clock and synthetic '
                  'stamps are processed; a live machine sets e.g. 1.0', 's', 0.0, 3600.0,
                  safety=True,
                  doc='`cmm session` uses 30 s (one process: its samples are stamped by the '
                      'same clock, so an old one only means the process fell behind, '
                      'docs/nodes.md "Verdict identity"); for replays run `bag_replay` with '
                      '`/clock` and `use_sim_time:=true`.'),
        ParamSpec('hardware_id', 'cmm-kinematics', 'hardware_id in /diagnostics',
                  read_only=True),
        ParamSpec('wait_for_subscribers', 0, 'take no sample until probe/point and probe/pose '
                  'each have at least this many matched subscriptions (e.g. 1 for a '
                  'recorder), so that a (re)started node publishes nothing a known '
                  'subscriber misses; 0 = start at once', '', 0, 100, read_only=True,
                  doc='A node (re)started beside a running recorder otherwise publishes its '
                      'first ~0.1-1 s of points before the recorder\'s reader has matched '
                      'them, and those points are lost. While it waits, /diagnostics says '
                      '`state: waiting_for_subscribers`.'),
        ParamSpec('wait_for_subscribers_timeout', 30.0, 'after this long without them, start '
                  'anyway, with a warning and started_without_subscribers in /diagnostics',
                  's', 0.0, 3600.0, read_only=True),
        ParamSpec('noise_sigma', 1e-9, 'interferometer noise per reading (1 sigma, random, '
                  'independent per sample); its part J_l diag(noise_sigma^2) J_l^T is added to '
                  'the systematic J Lambda_p J^T on probe/pose', 'm', 0.0, 1e-6,
                  doc='Set it to the head\'s noise (the simulator\'s `simulator.noise_sigma`); '
                      '0 publishes the systematic part only.'),
        ParamSpec('block.enabled', False, 'batched mode: also subscribe joint_states_block '
                  'and publish probe/points_block (off: those topics are not advertised)',
                  read_only=True),
    ]


def _check(values: Any, config: Any) -> None:
    """The node's own check of a parameter set: its ``probe.*`` (the configuration, which
    holds the tolerance, goes to the model and nowhere else)."""
    check_probe(values)


class KinematicsNode(StackNode):
    """Forward kinematics and covariance per sample; see the module docstring (and
    :class:`.StackNode` for the construction)."""

    def __init__(self, node_name: str = NAME, **kwargs: Any):
        super().__init__(node_name, node_specs(), check=_check, on_change=self._configure,
                         **kwargs)
        v = self.params.values
        self.frame_id = str(v['frame_id'])
        self._configure(self.params)
        qos = data_qos(v['qos.depth'])
        self._pub_point = self.create_publisher(PointStamped, 'probe/point', qos)
        self._pub_pose = self.create_publisher(PoseWithCovarianceStamped, 'probe/pose', qos)
        bqos = data_qos(v['qos.block_depth'])
        self.block_mode = bool(v['block.enabled'])
        self._pub_block = (self.create_publisher(PointCloud2, 'probe/points_block', bqos)
                           if self.block_mode else None)
        self._setup_contacts(qos)
        self._last_stamp = -1
        self._last_point: tuple[float, float, float] | None = None
        self._encoder = ProbeEncoder(self.frame_id)
        self._block_encoder = CloudEncoder(self.frame_id, PROBE_FIELDS)
        self._last_block_stamp = -1
        self.grid = StampGrid(float(v['stream.rate_hz']))
        self.blocks = 0
        self.block_samples = 0
        self.diagnostics = diag.Diagnostics(self, v['hardware_id'], self._status)
        self._sub_qos, self._sub_bqos = qos, bqos
        self._sub: Any = None
        self._sub_block: Any = None
        self.state = 'waiting_for_subscribers'
        self.started_without_subscribers = False
        # input liveness: messages received (accepted or refused), and since when the count
        # has not moved (checked at the status rate: no clock read per message)
        self.input_messages = 0
        self._input_seen = 0
        self._input_since = time.monotonic()
        self._wait_for = int(v['wait_for_subscribers'])
        self._wait_deadline = time.monotonic() + float(v['wait_for_subscribers_timeout'])
        self._gate: Any = None
        if self._wait_for and not self._subscribers_matched():
            self.get_logger().info(f'waiting for {self._wait_for} subscriber(s) of probe/point '
                                   f'and probe/pose before taking joint_states')
            self._gate = self.create_timer(0.02, self._check_gate)
        else:
            self._start_measuring()

    def _subscribers_matched(self) -> bool:
        return min(self._pub_point.get_subscription_count(),
                   self._pub_pose.get_subscription_count()) >= self._wait_for

    def _check_gate(self) -> None:
        matched = self._subscribers_matched()
        if not matched and time.monotonic() < self._wait_deadline:
            return
        if not matched:
            self.started_without_subscribers = True
            self.get_logger().warning(
                f'wait_for_subscribers: fewer than {self._wait_for} subscriber(s) of probe/* '
                'after wait_for_subscribers_timeout; measuring anyway (a late subscriber '
                'misses the first points)')
        self.destroy_timer(self._gate)
        self._gate = None
        self._start_measuring()

    def _start_measuring(self) -> None:
        """Subscribe the leg streams: from here on every accepted sample is published."""
        self._sub = self.create_subscription(JointState, 'joint_states', self._on_joint_state,
                                             self._sub_qos)
        self._sub_block = (self.create_subscription(PointCloud2, 'joint_states_block',
                                                    self._on_block, self._sub_bqos, raw=True)
                           if self.block_mode else None)
        self.state = 'measuring'
        self._input_since = time.monotonic()
        g = self.geometry
        # the names in force, after namespaces and remapping (-r joint_states:=/legs)
        self.get_logger().info(
            f'ready: {self._sub.topic_name} -> {self._pub_point.topic_name}, '
            f'{self._pub_pose.topic_name} in {self.frame_id} '
            f'(geometry {g.name}, legs [{g.l_min:g}, {g.l_max:g}] m)')

    def _configure(self, params: NodeParameters) -> None:
        cfg = params.config
        # the worst-case bound needs the tolerance box: none for a full (posterior) covariance
        self._box = cfg.tolerances if cfg.covariance is None else None
        self.model = published_model(cfg, noise_sigma=float(params.values['noise_sigma']),
                                     range_margin=float(params.values['range_margin']))
        self.noise_sigma = self.model.noise_sigma
        self.geometry = cfg.geometry
        self._max_age_ns = int(float(params.values['max_sample_age']) * 1e9)
        self._max_future_ns = int(float(params.values['max_future']) * 1e9)

    def _now_ns(self) -> int:
        """The node's ROS time in ns (wall time unless use_sim_time; 0 before any /clock)."""
        clock = self.get_clock()
        if isinstance(clock, ROSClock) and clock.ros_time_is_active:
            return int(clock.now().nanoseconds)
        return time.time_ns()

    def _check_future(self, stamp_ns: int) -> None:
        if not self._max_future_ns:
            return
        now = self._now_ns()
        if now and stamp_ns - now > self._max_future_ns:
            raise SampleError('future', f'stamp {stamp_ns} ns is {(stamp_ns - now) * 1e-9:.3f} s '
                              f'ahead of the node clock (max_future '
                              f'{self._max_future_ns * 1e-9:g} s)')

    def _check_age(self, stamp_ns: int) -> None:
        if not self._max_age_ns:
            return
        now = self._now_ns()
        if now and abs(now - stamp_ns) > self._max_age_ns:
            age = (now - stamp_ns) * 1e-9
            when = f'{age:.3f} s older than' if age > 0 else f'{-age:.3f} s ahead of'
            raise SampleError('stale', f'stamp {stamp_ns} ns is {when} the node clock '
                              f'(max_sample_age {self._max_age_ns * 1e-9:g} s)')

    def process(self, msg: JointState) -> tuple[np.ndarray, np.ndarray, int]:
        """Point (3,) m, covariance (3, 3) m^2 and stamp (ns) of one sample.

        Raises
        ------
        SampleError
            With the refusal reason.
        """
        status, p, c, stamp_ns = self._solve(msg)
        if status:
            self._raise(status, msg)
        xx, xy, xz, yy, yz, zz = c
        return (np.array(p), np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]), stamp_ns)

    def _solve(self, msg: JointState) -> tuple[int, tuple[float, float, float],
                                               tuple[float, float, float, float, float, float],
                                               int]:
        l1, l2, l3, stamp_ns = legs_tuple_from_joint_state(msg)
        if msg.header.stamp.nanosec >= 1_000_000_000:
            raise SampleError('invalid_stamp', f'nanosec {msg.header.stamp.nanosec} >= 1e9')
        self._check_future(stamp_ns)
        if stamp_ns < self._last_stamp:
            raise SampleError('stamp_backwards',
                              f'stamp {stamp_ns} ns before the last {self._last_stamp} ns')
        self._check_age(stamp_ns)
        self.grid.update(stamp_ns)
        status, p, c = self.model.solve_one(l1, l2, l3)
        return status, p, c, stamp_ns

    def _raise(self, status: int, msg: JointState) -> None:
        reason = STATUS_NAMES[status]
        m = self.model
        legs = list(legs_tuple_from_joint_state(msg)[:3])
        if reason == 'out_of_range':
            phys = (np.asarray(legs) + m.offset).tolist()
            raise SampleError(reason, f'physical legs {phys} m outside [{m.lo!r}, {m.hi!r}] m')
        if reason == 'non_finite':
            raise SampleError(reason, f'positions {legs!r}')
        if reason == 'inconsistent':
            raise SampleError(reason, f'legs {legs} m have no real solution')
        raise SampleError(reason, f'legs {legs} m: {_DETAIL.get(reason, reason)}')

    def _on_joint_state(self, msg: JointState) -> None:
        self.input_messages += 1
        try:
            status, (x, y, z), cov, stamp_ns = self._solve(msg)
            if status:
                self._raise(status, msg)
        except SampleError as exc:
            self.diagnostics.refuse(exc.reason, exc.detail)
            self.get_logger().warn(f'refused sample ({exc.reason}): {exc.detail} '
                                   f'[{sum(self.diagnostics.rejected.values())} refused so far]',
                                   throttle_duration_sec=1.0)
            return
        self._last_stamp = stamp_ns
        self._last_point = (x, y, z)
        # serialized publish: the CDR bytes are packed directly (ProbeEncoder), which
        # skips rclpy's Python -> C conversion of two nested messages per sample
        enc = self._encoder
        self._pub_point.publish(enc.point(stamp_ns, x, y, z))
        self._pub_pose.publish(enc.pose(stamp_ns, x, y, z, cov))
        self.diagnostics.count += 1

    def process_block(self, msg: PointCloud2) -> PointCloud2:
        """:meth:`process_block_cdr` of a message object (for in-process callers)."""
        from rclpy.serialization import deserialize_message, serialize_message
        return deserialize_message(self.process_block_cdr(serialize_message(msg)), PointCloud2)

    def process_block_cdr(self, data: bytes) -> bytes:
        """``probe/points_block`` (CDR) of a serialized ``joint_states_block``: one
        vectorised call, read in place and solved straight into the outgoing message.
        Raises BlockError (not a leg block) or SampleError (``invalid_stamp``, ``future``,
        ``stamp_backwards``: before the previous block's end, ``stale``)."""
        cloud = parse_block(data)
        if cloud.nanosec >= 1_000_000_000:
            raise SampleError('invalid_stamp', f'block nanosec {cloud.nanosec} >= 1e9')
        view = unpack_block_cdr(data, cloud, LEG_FIELDS)
        stamps = block_times_ns(cloud.sec * 1_000_000_000 + cloud.nanosec, view[:, 0])
        n = len(stamps)
        t0, last = (int(stamps[0]), int(stamps[-1])) if n else (0, -1)
        if n:
            self._check_future(last)
            if t0 < self._last_block_stamp:
                raise SampleError('stamp_backwards', f'block stamp {t0} ns before the last '
                                  f'{self._last_block_stamp} ns')
            self._check_age(last)
            self.grid.update(t0, last, n)
        buf, block = self._block_encoder.new(t0, n)
        np.multiply(np.subtract(stamps, t0), 1e-9, out=block[:, 0])
        status = self.model.solve_into(view[:, 1:4], block[:, 1:4], block[:, 4:10])
        block[:, 10] = status
        self._last_block_stamp = last if n else self._last_block_stamp
        self._count_block(status, block)
        return self._block_encoder.finish(buf)

    def _count_block(self, status: Any, block: Any) -> None:
        """Diagnostics of one solved block: accepted and refused (by reason) samples."""
        n = len(status)
        # by reason; all ok (the common case) without a pass over the block
        counts = (np.bincount(status, minlength=len(STATUS_NAMES)) if np.count_nonzero(status)
                  else np.array([n] + [0] * (len(STATUS_NAMES) - 1)))
        if counts[0]:                   # the last accepted sample
            x, y, z = (float(v) for v in block[n - 1 - int(np.argmax(status[::-1] == 0)), 1:4])
            self._last_point = (x, y, z)
        self.diagnostics.count += int(counts[0])
        self.block_samples += n
        self.blocks += 1
        for code in np.flatnonzero(counts[1:]) + 1:
            reason = STATUS_NAMES[code]
            self.diagnostics.rejected[reason] += int(counts[code])
            self.diagnostics.last_error = (f'{reason}: {int(counts[code])} sample(s) of a '
                                           f'block: {_DETAIL.get(reason, reason)}')

    def _on_block(self, data: bytes) -> None:   # raw subscription: the serialized block
        self.input_messages += 1
        try:
            out = self.process_block_cdr(data)
        except BlockError as exc:
            self.diagnostics.refuse('bad_block', str(exc))
            return
        except SampleError as exc:
            self.diagnostics.refuse(exc.reason, exc.detail)
            return
        if self._pub_block is not None:
            self._pub_block.publish(out)

    # ------------------------------------------------------------------ probing
    def _setup_contacts(self, qos: Any) -> None:
        """``probe/trigger`` in, ``probe/contact`` out (docs/nodes.md, "Probing")."""
        v = self.params.values
        #: Compensation radius: the qualified one, tip_radius - pretravel_mean (the mean
        #: pretravel is absorbed by qualification, core.measure.probe).
        self.tip_radius = float(v['probe.tip_radius']) - float(v['probe.pretravel_mean'])
        self.probe: Any = None
        self.probe_error = ''
        try:
            self.probe = touch_probe(v)
            self.tip_radius = float(self.probe.effective_tip_radius)
        except (ImportError, ValueError) as exc:  # contacts refused, said on /diagnostics
            self.probe_error = f'no touch probe model: {exc}'
        self.triggers = {name: 0 for name in OUTCOMES}
        self.contacts = 0
        self._pub_contact = self.create_publisher(PoseWithCovarianceStamped, 'probe/contact',
                                                  qos)
        self._sub_trigger = self.create_subscription(PointCloud2, 'probe/trigger',
                                                     self._on_trigger, qos)

    def contact(self, legs: Any, direction: Any) -> tuple[np.ndarray, np.ndarray]:
        """Surface point (3,) m and its covariance (3, 3) m^2 of one contact.

        Position = tip centre (forward kinematics of the latched readings) + the
        qualified tip radius (``probe.tip_radius - probe.pretravel_mean``) x direction;
        covariance = systematic + random (as ``probe/pose``) + the probe's
        ``contact_covariance(direction)``.

        Raises
        ------
        SampleError
            ``bad_trigger`` (direction not unit, no probe model) or the kinematics status.
        """
        d = np.asarray(direction, dtype=float).reshape(3)
        if not (np.isfinite(d).all() and abs(float(np.linalg.norm(d)) - 1.0) < 1e-6):
            raise SampleError('bad_trigger', f'search direction {d.tolist()} is not a unit '
                              'vector')
        if self.probe is None:
            raise SampleError('bad_trigger', self.probe_error)
        pts, cov, status = self.model.solve(np.asarray(legs, dtype=float).reshape(1, 3))
        if status[0]:
            raise SampleError(STATUS_NAMES[int(status[0])],
                              f'contact legs {np.asarray(legs).tolist()} m: '
                              f'{_DETAIL.get(STATUS_NAMES[int(status[0])], "refused")}')
        probe_cov = np.asarray(self.probe.contact_covariance(d[None]), dtype=float)[0]
        return pts[0] + self.tip_radius * d, cov[0] + probe_cov

    def _on_trigger(self, msg: PointCloud2) -> None:
        """Each outcome-0 row of a ``probe/trigger`` becomes one ``probe/contact``."""
        try:
            stamp_ns, rows = unpack_trigger(msg)
        except BlockError as exc:
            self.diagnostics.refuse('bad_trigger', str(exc))
            return
        for row in rows:
            code = int(row['outcome'])
            self.triggers[OUTCOMES[code] if code < len(OUTCOMES) else 'refused'] += 1
            if code != 0:
                continue
            d = (float(row['dir_x']), float(row['dir_y']), float(row['dir_z']))
            try:
                position, cov = self.contact((row['l1'], row['l2'], row['l3']), d)
            except SampleError as exc:
                self.diagnostics.refuse(f'contact_{exc.reason}', exc.detail)
                self.get_logger().warning(f'contact refused ({exc.reason}): {exc.detail}',
                                          throttle_duration_sec=1.0)
                continue
            out = pose_with_covariance(ns_to_stamp(stamp_ns), self.frame_id, position, cov)
            q = out.pose.pose.orientation
            q.x, q.y, q.z, q.w = normal_quaternion((-d[0], -d[1], -d[2]))
            self._pub_contact.publish(out)
            self.contacts += 1

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        d = self.diagnostics
        g = self.grid
        parts = []
        if d.rejected:
            parts.append(f'{sum(d.rejected.values())} sample(s) refused')
        if g.missing:
            parts.append(f'{g.missing} sample(s) missing from the stream')
        if self.started_without_subscribers:
            parts.append('started without its wait_for_subscribers')
        publishers = self._input_publishers()
        idle = self._input_idle_s()
        if self.state == 'measuring' and publishers == 0:
            parts.append('no joint_states publisher matched')
        elif self.state == 'measuring' and idle >= INPUT_SILENT_S:
            parts.append(f'{publishers} joint_states publisher(s) matched, nothing received '
                         f'for {idle:.1f} s')
        level, message = (diag.WARN, '; '.join(parts)) if parts else (diag.OK, 'ok')
        values: dict[str, Any] = {
            'state': self.state, 'started_without_subscribers': self.started_without_subscribers,
            'last_stamp_ns': self._last_stamp,
            'samples_accepted': d.count, 'geometry': self.geometry.name,
            'joint_states_publishers': publishers,
            'input_messages': self.input_messages, 'input_idle_s': round(idle, 3),
            'probe_point_subscribers': self._pub_point.get_subscription_count(),
            'frame_id': self.frame_id, 'blocks': self.blocks,
            'block_samples': self.block_samples,
            'samples_missing': g.missing, 'missing_gaps': g.gaps,
            'missing_largest_gap': g.largest,
            'stream_off_grid_steps': g.off_grid,
            'stream_period_s': g.period_ns * 1e-9,
            'probe_contacts': self.contacts,
            **{f'probe_triggers.{k}': n for k, n in self.triggers.items()},
            'probe_model_error': self.probe_error,
            **self.params.diagnostic_values()}
        values.update(self.uncertainty_split())
        return level, message, values

    def _input_idle_s(self) -> float:
        """Seconds since the input count last moved (as seen at the status rate), s."""
        now = time.monotonic()
        if self.input_messages != self._input_seen:
            self._input_seen, self._input_since = self.input_messages, now
        return now - self._input_since

    def _input_publishers(self) -> int:
        """Writers matched with the leg-stream subscription(s) (0 before measuring)."""
        return sum(sub.get_publisher_count() for sub in (self._sub, self._sub_block)
                   if sub is not None)

    def uncertainty_split(self) -> dict[str, Any]:
        """Systematic and random standard uncertainties (m) at the last accepted point,
        and the worst-case systematic bound (:func:`.kinematics_uncertainty.uncertainty_split`
        names them). Empty before the first accepted sample. Computed at the diagnostics
        rate, not per message."""
        return uncertainty_split(self._last_point, self.geometry, self.model.systematic,
                                 self.noise_sigma, self._box)

    def destroy_node(self) -> None:
        d = self.diagnostics
        self.get_logger().info(f'shutdown: {d.count} samples solved, {self.blocks} blocks, '
                               f'refused {dict(d.rejected) or "none"}')
        super().destroy_node()


#: Console script ``kinematics_node``.
main = node_main(KinematicsNode, NAME, DESCRIPTION)


if __name__ == '__main__':
    raise SystemExit(main())
