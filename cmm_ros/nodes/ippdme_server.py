"""``ippdme_server``: an I++ DME 1.4.3 server (TCP) in front of the running stack.

CMM software (PC-DMIS, Calypso, Metrolog, open clients) connects to
``ippdme.address:ippdme.port`` (default ``127.0.0.1:1294``: loopback only, the protocol has no
authentication; another address is logged as a warning) and drives the machine through
the stack's topics, never around them (:class:`RosMachine`):

- **GoTo** -> ``target/request`` (PointStamped, ``cmm_frame``, a unique stamp); waits
  for the guard's verdict matched by that stamp (``target/accepted``, or
  ``target/rejected`` whose values carry ``stamp_ns``: answered 1008 "Target position
  out of machine volume", the guard's reason in the log and on ``/diagnostics``), then
  for the arrival (``probe/point`` standing still within ``ippdme.arrive_tolerance`` of
  the target).
- **PtMeas** -> one ``probe/request`` row (the nominal surface point ``N - r n`` shifted
  for the requested approach distance, and the outward normal ``n``); waits for the
  verdict (``probe/accepted`` / ``target/rejected`` with ``request: probe``), the
  ``probe/trigger`` row of that request (outcome 1 surface not found -> 1006, 2
  collision -> 2504, 3 refused -> 1008) and its ``probe/contact`` (matched by the
  trigger stamp); the reported X, Y, Z are the ball centre ``contact - r_eff d``
  (``r_eff = probe.tip_radius - probe.pretravel_mean``, d the search direction),
  ``ER`` is ``r_eff``.
- **Get** reads the latest ``probe/point``; **AbortE** sends ``target/request`` to the
  current position (a PtMeas in progress finishes its one point: the driver refuses
  targets while probing).

Every line in and out is logged (truncated) and published on ``ippdme/transcript``
(std_msgs/String, ``C: <line>`` / ``S: <line>``, a dialog file when concatenated).
``/diagnostics`` counts lines, transactions, errors by code, malformed lines, clients,
refused and dropped clients, and shows the last refusal (docs/ippdme.md).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from ..core.arrays import FloatArray
from ..ippdme import MachineError, MotionAborted, PtMeasHit, PtMeasRequest
from ..ippdme.machine import MachineBase, PropLimits, ToolLimits
from ..ippdme.server import DmeServer, is_loopback
from ..ippdme.session import DmeCore
from . import diagnostics as diag
from .messages import CMM_FRAME, ns_to_stamp, point_from_msg, stamp_to_ns
from .node_base import StackNode, subscribe
from .params import ParameterError, ParamSpec
from .qos import command_qos, data_qos
from .runner import node_main

__all__ = ['IppdmeServerNode', 'RosMachine', 'main', 'node_specs', 'TRANSCRIPT_TOPIC']

NAME = 'ippdme_server'
#: What ``ippdme_server --help`` says it does.
DESCRIPTION = ('I++ DME 1.4.3 server (TCP, default 127.0.0.1:1294) driving '
               'the stack through target/request and probe/request.')
TRANSCRIPT_TOPIC = 'ippdme/transcript'
#: Default home position of the tool centre, cmm_frame m: on the envelope's axis, 10 mm
#: from its frame-side face (clear of a part at the envelope centre).
HOME = (0.0, 0.0, 0.36)
_LOG_CHARS = 200


def node_specs() -> list[ParamSpec]:
    """This node's own parameters."""
    return [
        ParamSpec('ippdme.address', '127.0.0.1', 'address the I++ DME server listens on; anything '
                  'but loopback is reachable from other hosts and I++ DME has no '
                  'authentication (logged as a warning)', read_only=True),
        ParamSpec('ippdme.port', 1294, 'TCP port (1294: the I++ DME port; 0: any free port)', '',
                  0, 65535, read_only=True),
        ParamSpec('ippdme.queue_limit', 64, 'acknowledged transactions that may wait; beyond, the '
                  '"&" is held (flow control)', '', 1, 100000, read_only=True),
        ParamSpec('ippdme.max_output', 1048576, 'unsent bytes after which a client that stopped '
                  'reading is dropped', 'bytes', 1024, 1 << 30, read_only=True),
        ParamSpec('ippdme.verdict_timeout', 5.0, 'wait for the guard\'s verdict on a request', 's',
                  0.1, 600.0, read_only=True),
        ParamSpec('ippdme.motion_timeout', 30.0, 'extra time allowed beyond distance / '
                  'max_speed for an arrival or a probing point', 's', 0.1, 3600.0, read_only=True),
        ParamSpec('ippdme.arrive_tolerance', 50e-6, 'a motion is complete when probe/point stands '
                  'still within this distance of the target (the measured point differs from '
                  'the commanded one by the machine\'s geometric error, a few um before '
                  'calibration)', 'm', 1e-9, 1e-3, read_only=True),
        ParamSpec('ippdme.still_window', 10, 'probe/point samples over which "stands still" is '
                  'judged', '', 2, 10000, read_only=True),
        ParamSpec('ippdme.still_spread', 2e-7, 'largest spread of a coordinate over still_window '
                  'samples that counts as standing still', 'm', 1e-12, 1e-3, read_only=True),
        ParamSpec('ippdme.max_speed', 0.05, 'the machine\'s travel speed (simulator.max_speed '
                  'of the driver): GoToPar.Speed and the motion time bounds', 'm/s', 1e-6, 1.0,
                  read_only=True),
        ParamSpec('ippdme.home_position', list(HOME), 'where Home moves the tool centre '
                  '(cmm_frame)', 'm', -1.0, 1.0, read_only=True),
        ParamSpec('hardware_id', 'cmm-ippdme-server', 'hardware_id in /diagnostics',
                  read_only=True),
    ]


class RosMachine(MachineBase):
    """The :class:`~cmm_ros.ippdme.machine.Machine` of the live stack, through its topics.

    Parameters
    ----------
    node : rclpy.node.Node
        Owns the publishers and subscriptions (spun by someone else).
    probe : mapping
        ``probe.*`` parameter values.
    max_speed, verdict_timeout, motion_timeout, arrive_tolerance : float
        See :func:`node_specs`.
    """

    def __init__(self, node: Node, probe: dict[str, Any], *, max_speed: float,
                 verdict_timeout: float, motion_timeout: float, arrive_tolerance: float,
                 still_window: int = 10, still_spread: float = 2e-7,
                 home_position: Sequence[float] = HOME):
        self.node = node
        self.r = float(probe['probe.tip_radius'])
        self.r_eff = self.r - float(probe['probe.pretravel_mean'])
        self.a0 = float(probe['probe.approach_distance'])
        self.s0 = float(probe['probe.search_distance'])
        self.r0 = float(probe['probe.retract_distance'])
        self.probe_speed = float(probe['probe.speed'])
        self.max_speed = float(max_speed)
        self.verdict_timeout = float(verdict_timeout)
        self.motion_timeout = float(motion_timeout)
        self.tol = float(arrive_tolerance)
        self._cond = threading.Condition()
        self._point: FloatArray | None = None
        self._point_seq = 0
        self._window = int(still_window)
        self._recent: deque[FloatArray] = deque(maxlen=self._window)
        self.still_spread = float(still_spread)
        self.home_position = np.array(home_position, dtype=float)
        self._pending: set[int] = set()
        self._verdicts: dict[int, tuple[str, dict[str, str]]] = {}
        self._triggers: dict[int, tuple[int, int, FloatArray]] = {}
        self._trigger_stamps: set[int] = set()
        self._contacts: dict[int, FloatArray] = {}
        self._last_stamp = 0
        self._aborted = False
        self._moving_target: FloatArray | None = None
        #: the last refusal (reason and numbers), for /diagnostics
        self.last_refusal = ''
        self.refusals = 0
        #: called with (reason, detail) for every refusal by the guard
        self.on_refusal: Any = None
        super().__init__(self.r_eff, ToolLimits(
            goto_speed=PropLimits(self.max_speed, self.max_speed, self.max_speed),
            goto_accel=PropLimits(0.0, 0.0, 0.0),
            ptmeas_speed=PropLimits(self.probe_speed, self.probe_speed, self.probe_speed),
            ptmeas_accel=PropLimits(0.0, 0.0, 0.0),
            approach=PropLimits(self.a0, 0.0, self.a0),
            search=PropLimits(self.s0, 1e-6, self.s0),
            retract=PropLimits(self.r0, self.r0, self.r0)))
        self._target_pub = node.create_publisher(PointStamped, 'target/request', command_qos())
        self._probe_pub = node.create_publisher(PointCloud2, 'probe/request', command_qos())
        subscribe(node, {'probe/point': self._on_point, 'target/accepted': self._on_target_accepted,
                         'target/rejected': self._on_rejected,
                         'probe/accepted': self._on_probe_accepted,
                         'probe/trigger': self._on_trigger, 'probe/contact': self._on_contact})

    # ------------------------------------------------------------------ subscriptions
    def _on_point(self, msg: PointStamped) -> None:
        with self._cond:
            self._point = point_from_msg(msg)
            self._point_seq += 1
            self._recent.append(self._point)
            self._cond.notify_all()

    def _verdict(self, stamp: int, verdict: str, values: dict[str, str]) -> None:
        with self._cond:
            if stamp in self._pending:
                self._verdicts[stamp] = (verdict, values)
                self._cond.notify_all()

    def _on_target_accepted(self, msg: PointStamped) -> None:
        self._verdict(stamp_to_ns(msg.header.stamp), 'accepted', {})

    def _on_probe_accepted(self, msg: PointCloud2) -> None:
        self._verdict(stamp_to_ns(msg.header.stamp), 'accepted', {})

    def _on_rejected(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        try:
            if 'stamp_ns' in values:
                stamp = int(values['stamp_ns'])
            else:  # the guard's stamp refusals (stale, future...) carry sec and nanosec
                stamp = int(values['stamp_sec']) * 1_000_000_000 + int(values['stamp_nanosec'])
        except (KeyError, ValueError):
            return
        self._verdict(stamp, str(msg.message) or 'refused', values)

    def _on_trigger(self, msg: PointCloud2) -> None:
        from .probing import unpack_trigger
        try:
            stamp, rows = unpack_trigger(msg)
        except ValueError:
            return
        with self._cond:
            for row in rows:
                req = int(row['request_sec']) * 1_000_000_000 + int(row['request_nanosec'])
                if req in self._pending and int(row['index']) == 0:
                    d = np.array([row['dir_x'], row['dir_y'], row['dir_z']], dtype=float)
                    self._triggers[req] = (stamp, int(row['outcome']), d)
                    self._trigger_stamps.add(stamp)
                    self._cond.notify_all()

    def _on_contact(self, msg: PoseWithCovarianceStamped) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        p = msg.pose.pose.position
        with self._cond:
            # a contact may come before its trigger row (two topics): keep a few
            if stamp in self._trigger_stamps or len(self._contacts) < 64:
                self._contacts[stamp] = np.array([p.x, p.y, p.z])
                self._cond.notify_all()

    # ------------------------------------------------------------------ helpers
    def _stamp(self) -> int:
        with self._cond:
            stamp = max(int(self.node.get_clock().now().nanoseconds), self._last_stamp + 1)
            self._last_stamp = stamp
            self._pending.add(stamp)
            return stamp

    def _forget(self, stamp: int) -> None:
        with self._cond:
            self._pending.discard(stamp)
            self._verdicts.pop(stamp, None)
            trig = self._triggers.pop(stamp, None)
            if trig is not None:
                self._trigger_stamps.discard(trig[0])
                self._contacts.pop(trig[0], None)

    @contextmanager
    def _request(self) -> Iterator[tuple[FloatArray, int]]:
        """One request to the stack: yields the start position (3,) m and a new request
        stamp (ns); MotionAborted while aborted; the stamp's answers forgotten after it."""
        start = self.position()
        stamp = self._stamp()
        try:
            with self._cond:
                if self._aborted:
                    raise MotionAborted('aborted')
            yield start, stamp
        finally:
            self._forget(stamp)

    def _wait(self, cond: Any, timeout: float, abortable: bool = True) -> bool:
        """Wait for ``cond()`` under the lock; MotionAborted when aborted (if abortable)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if abortable and self._aborted:
                    raise MotionAborted('aborted')
                if cond():
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))

    def _await_verdict(self, stamp: int, what: str) -> None:
        if not self._wait(lambda: stamp in self._verdicts, self.verdict_timeout, False):
            raise MachineError(503, f'no verdict of the workspace guard on the {what} within '
                                    f'{self.verdict_timeout:g} s (is the stack running?)')
        verdict, values = self._verdicts[stamp]
        if verdict != 'accepted':
            shown = ', '.join(f'{k}={v}' for k, v in values.items()
                              if k not in ('frame_id', 'stamp_sec', 'stamp_nanosec',
                                           'stamp_ns', 'request'))
            self.refusals += 1
            self.last_refusal = f'{what}: {verdict} ({shown})'[:500]
            if self.on_refusal is not None:
                self.on_refusal(verdict, self.last_refusal)
            raise MachineError(1008, f'the guard refused the {what}: {verdict} ({shown})')

    def _still(self, since: int) -> bool:
        """Standing still, judged on samples after ``since``."""
        if self._point_seq - since < self._window:
            return False
        pts = np.array(self._recent)
        return float(np.max(pts.max(axis=0) - pts.min(axis=0))) <= self.still_spread

    def _arrived(self, target: FloatArray, since: int) -> bool:
        """Standing still within the tolerance of ``target``, on samples after ``since``."""
        p = self._point
        if p is None or float(np.linalg.norm(p - target)) > self.tol:
            return False
        return self._still(since)

    def _travel_time(self, a: FloatArray, b: FloatArray) -> float:
        return float(np.linalg.norm(b - a)) / self.max_speed * 2.0 + self.motion_timeout

    # ------------------------------------------------------------------ Machine protocol
    def position(self) -> FloatArray:
        with self._cond:
            if self._point is None:
                raise MachineError(503, 'no probe/point received yet')
            return self._point.copy()

    def home(self) -> None:
        self.goto(self.home_position, self.max_speed, 0.0)
        self._homed = True

    def goto(self, target: FloatArray, speed: float, accel: float) -> None:
        t = np.asarray(target, dtype=float)
        with self._request() as (start, stamp):
            msg = PointStamped()
            msg.header.stamp = ns_to_stamp(stamp)
            msg.header.frame_id = CMM_FRAME
            msg.point.x, msg.point.y, msg.point.z = (float(v) for v in t)
            self._target_pub.publish(msg)
            self._await_verdict(stamp, f'target ({", ".join(f"{v * 1e3:.6f}" for v in t)}) mm')
            with self._cond:
                self._moving_target = t
                since = self._point_seq
            try:
                try:
                    arrived = self._wait(lambda: self._arrived(t, since),
                                         self._travel_time(start, t))
                except MotionAborted:
                    # AbortE (or a disconnect) sent the stop target: return once it stands
                    with self._cond:
                        stop_since = self._point_seq
                    self._wait(lambda: self._still(stop_since), self.motion_timeout,
                               abortable=False)
                    raise
                if not arrived:
                    raise MachineError(2502, f'target accepted by the guard but not reached '
                                             f'within {self._travel_time(start, t):.1f} s (the '
                                             'driver refused it? see its /diagnostics)')
            finally:
                with self._cond:
                    self._moving_target = None

    def ptmeas(self, request: PtMeasRequest) -> PtMeasHit:
        from .probing import request_message
        n_ = np.asarray(request.nominal, dtype=float)
        v = np.asarray(request.direction, dtype=float)
        v = v / float(np.linalg.norm(v))
        a = min(max(float(request.approach), 0.0), self.a0)
        s = min(max(float(request.search), 1e-6), self.s0)
        surface = n_ + (a - self.a0 - self.r) * v      # the stack's nominal surface point
        approach = n_ + a * v                           # = surface + v (r + a0)
        with self._request() as (start, stamp):
            self._probe_pub.publish(request_message(stamp, surface[None], v[None]))
            self._await_verdict(stamp, 'probing point')
            bound = (self._travel_time(start, approach) + (self.a0 + self.s0) / self.probe_speed
                     + self._travel_time(approach, approach + v * self.r0))
            # the driver finishes the point even after AbortE (it refuses targets while
            # probing): wait for its row, then report the abort
            if not self._wait(lambda: stamp in self._triggers, bound, abortable=False):
                raise MachineError(503, f'no probe/trigger row within {bound:.1f} s')
            trig_stamp, outcome, d = self._triggers[stamp]
            if outcome == 0:
                if not self._wait(lambda: trig_stamp in self._contacts, self.verdict_timeout,
                                  abortable=False):
                    raise MachineError(503, 'no probe/contact for the trigger')
                centre = self._contacts[trig_stamp] - self.r_eff * d
                end = centre + self.r0 * v
            else:
                centre = None
                end = approach
            with self._cond:
                since = self._point_seq
            self._wait(lambda: self._arrived(end, since), self._travel_time(approach, end),
                       abortable=False)
            with self._cond:
                if self._aborted:
                    raise MotionAborted('aborted')
            if outcome == 1:
                raise MachineError(1006, f'no contact within {(self.a0 + self.s0) * 1e3:.3f} mm '
                                         'of the approach point')
            if outcome == 2:
                raise MachineError(2504, 'the probing path collides with the workpiece')
            if outcome != 0 or centre is None:
                raise MachineError(1008, f'the driver refused the probing point (outcome '
                                         f'{outcome})')
            travel = float((approach - centre) @ v)
            if travel > a + s + 1e-6:
                raise MachineError(1006, f'contact {travel * 1e3:.6f} mm from the approach '
                                         f'point, beyond approach + search {(a + s) * 1e3:.6f} mm')
            return PtMeasHit(centre, v)

    def abort(self) -> None:
        with self._cond:
            self._aborted = True
            moving = self._moving_target is not None
            here = self._point
            self._cond.notify_all()
        if moving and here is not None:   # stop: a target at the current position
            msg = PointStamped()
            msg.header.stamp = self.node.get_clock().now().to_msg()
            msg.header.frame_id = CMM_FRAME
            msg.point.x, msg.point.y, msg.point.z = (float(v) for v in here)
            self._target_pub.publish(msg)

    def clear_abort(self) -> None:
        with self._cond:
            self._aborted = False


class IppdmeServerNode(StackNode):
    """The I++ DME server node; see the module docstring (and :class:`.StackNode` for the
    construction).

    Raises
    ------
    ParameterError
        Invalid parameters, or the address cannot be bound (names it).
    """

    def __init__(self, node_name: str = NAME, **kwargs: Any):
        super().__init__(node_name, node_specs(), **kwargs)
        v = self.params.values
        self.machine = RosMachine(self, v, max_speed=float(v['ippdme.max_speed']),
                                  verdict_timeout=float(v['ippdme.verdict_timeout']),
                                  motion_timeout=float(v['ippdme.motion_timeout']),
                                  arrive_tolerance=float(v['ippdme.arrive_tolerance']),
                                  still_window=int(v['ippdme.still_window']),
                                  still_spread=float(v['ippdme.still_spread']),
                                  home_position=[float(x) for x in v['ippdme.home_position']])
        self._transcript = self.create_publisher(String, TRANSCRIPT_TOPIC, data_qos())
        self.core = DmeCore(self.machine, queue_limit=int(v['ippdme.queue_limit']), log=self._log)
        self.server = DmeServer(self.core, str(v['ippdme.address']), int(v['ippdme.port']),
                                max_output=int(v['ippdme.max_output']), log=self._log,
                                on_line=self._line)
        self.diagnostics = diag.Diagnostics(self, str(v['hardware_id']), self._status)
        self.machine.on_refusal = self.diagnostics.refuse
        try:
            self.address = self.server.start()
        except (OSError, TimeoutError) as exc:
            self.core.close()
            where = f'{v["ippdme.address"]}:{v["ippdme.port"]}'
            raise ParameterError(f'ippdme.port: cannot listen on {where}: {exc}') from None
        where = f'{self.address[0]}:{self.address[1]}'
        extra = '' if is_loopback(str(v['ippdme.address'])) else \
            ' (NOT loopback: reachable from other hosts, no authentication)'
        self.get_logger().info(f'ready: I++ DME 1.4.3 listening on {where}{extra} -> '
                               'target/request, probe/request')

    def _log(self, level: str, message: str) -> None:
        text = message if len(message) <= 2000 else message[:2000] + '...'
        logger = self.get_logger()
        if level == 'error':
            logger.error(text)
        elif level == 'warn':
            logger.warning(text)
        else:
            logger.info(text)

    def _line(self, direction: str, line: str) -> None:
        tag = 'C: ' if direction == 'in' else 'S: '
        self._transcript.publish(String(data=tag + line))
        shown = line if len(line) <= _LOG_CHARS else line[:_LOG_CHARS] + f'... ({len(line)} chars)'
        self.get_logger().info(tag + shown)

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        c, s = self.core.counts, self.server.counts
        values: dict[str, Any] = {
            'address': f'{self.address[0]}:{self.address[1]}' if hasattr(self, 'address')
            else '', 'client_connected': self.server.client_connected(),
            'session_open': self.core.session_open, 'error_state': self.core.error_state,
            'lines_in': c['lines_in'], 'lines_out': c['lines_out'],
            'transactions': c['transactions'], 'events': c['events'],
            'malformed_lines': c['malformed'], 'overlong_lines': s['overlong'],
            'held_lines': c['held'], 'aborted': c['aborted'], 'errors': c['errors'],
            'daemon_reports': c['daemon_reports'], 'clients': s['clients'],
            'clients_refused': s['refused'], 'clients_dropped_slow': s['dropped_slow'],
            'disconnects': s['disconnects'], 'guard_refusals': self.machine.refusals,
            'last_refusal': self.machine.last_refusal}
        for key in sorted(k for k in c if k.startswith('error.')):
            values[key] = c[key]
        if self.core.last_error is not None:
            code, reason = self.core.last_error
            values['last_error'] = f'{code:04d}: {reason}'[:500]
        level = diag.WARN if self.core.error_state else diag.OK
        message = 'error state' if self.core.error_state else (
            'client connected' if self.server.client_connected() else 'listening')
        return level, message, values

    def destroy_node(self) -> None:
        c = self.core.counts
        self.get_logger().info(f'shutdown: {self.server.counts["clients"]} client(s), '
                               f'{c["transactions"]} transactions, {c["errors"]} errors')
        self.server.stop()
        self.core.close()
        super().destroy_node()


#: Console script ``ippdme_server``.
main = node_main(IppdmeServerNode, NAME, DESCRIPTION)


if __name__ == '__main__':
    raise SystemExit(main())
