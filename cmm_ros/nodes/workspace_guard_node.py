"""``workspace_guard_node``: admits or refuses requested targets.

Subscribes ``target/request`` (PointStamped); publishes the accepted point on
``target/accepted`` or a ``diagnostic_msgs/DiagnosticStatus`` on ``target/rejected``
whose ``message`` is the machine-readable reason (``invalid``, ``wrong_frame``,
``outside_frame``, ``unreachable``, ``cone_angle``, ``sigma_too_high``), ``name``
``workspace_guard``, ``level`` WARN and ``values`` the deciding numbers (SI, full
precision): the target, the physical legs with ``l_min``/``l_max``, the frame margin,
the cone angle and its limit, ``sigma_principal`` = sqrt(lambda_max), ``sigma_max``,
``k95`` = 2.7955 and ``u95`` = k95 * sigma. The checks are
:class:`cmm_ros.core.model.guard.WorkspaceGuard`.

Before them, the request's stamp (docs/nodes.md, "Request stamps"):
``invalid_stamp`` (``nanosec`` >= 1e9 or a negative ``sec``), ``stale`` (older than
``guard.max_request_age`` on the node's clock), ``future`` (more than
``guard.max_request_age`` ahead of it), ``no_clock`` (``use_sim_time`` and no
``/clock`` yet: a request cannot be dated). A zero stamp (sec = nanosec = 0) means
"unstamped, now" and is accepted unless ``guard.accept_unstamped`` is false.

Probing requests (``probe/request``, sensor_msgs/PointCloud2 of nominal points and
outward normals): the same stamp checks, then every approach, search-end and retract
point of every row as a target; all pass: the cloud unchanged on ``probe/accepted``,
else ``target/rejected`` with ``request: probe``, the request's ``stamp_ns``, the
failing point's ``index`` and ``point`` kind and the deciding numbers.

Requests lost before the guard saw them (its queue overflowed, the sender's history
overwrote them, the guard was stopped) are counted from the publishers' sequence
numbers (``requests_dropped`` on ``/diagnostics``, :mod:`.sequence`): the guard
polls ``target/request`` itself every ``POLL_PERIOD`` (5 ms) and takes each request
with its message info, whatever executor spins it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rclpy.clock import Clock, ClockType, ROSClock
from sensor_msgs.msg import PointCloud2

from ..core.model.config import CmmConfig
from ..core.model.guard import CMM_FRAME, REASONS, GuardLimits, WorkspaceGuard
from ..core.simulation.probing import probing_path_points
from ..wire import shown
from . import diagnostics as diag
from .batch import BlockError
from .messages import point_from_msg
from .node_base import StackNode
from .params import NodeParameters, ParamSpec
from .probing import probe_settings, unpack_request
from .qos import command_qos
from .rclpy_adapter import PolledSubscription
from .runner import node_main
from .sequence import SequenceGaps, publisher_gids

__all__ = ['WorkspaceGuardNode', 'main', 'node_specs']

NAME = 'workspace_guard_node'
#: What ``workspace_guard_node --help`` says it does.
DESCRIPTION = ('Workspace guard of the tripod CMM: target/request -> '
               'target/accepted | target/rejected.')

#: Period of the poll of ``target/request``, s (the added latency of a verdict, at most).
POLL_PERIOD = 0.005


def node_specs() -> list[ParamSpec]:
    """This node's own parameters."""
    return [
        ParamSpec('guard.sigma_max', 1.75e-6, 'limit on the largest principal standard deviation '
                  'sqrt(lambda_max) of the predicted position covariance', 'm', 1e-12, 1.0,
                  safety=True,
                  doc='1.75 um: with the rectangular default the envelope core is 1.58-1.72 um, '
                      'its corners 1.82-1.91 um; 1e-6 went with the source\'s k = 3.'),
        ParamSpec('guard.max_cone_angle', 0.0, 'spherical joint cone angle limit (angle between '
                  'a leg and the z-axis); 0 = no limit', 'rad', 0.0, 1.5, safety=True),
        ParamSpec('guard.frame_margin', 0.0, 'minimum distance of the target from the frame '
                  'triangle edges (xy)', 'm', 0.0, 1.0, safety=True),
        ParamSpec('guard.max_request_age', 2.0, 'refuse a request whose stamp is older '
                  '(stale) or further ahead (future) than this on the node clock; 0 = no '
                  'check', 's', 0.0, 3600.0, safety=True),
        ParamSpec('guard.accept_unstamped', True, 'a zero stamp means "now" (true) or is '
                  'refused as stale (false)', safety=True),
        ParamSpec('hardware_id', 'cmm-workspace-guard', 'hardware_id in /diagnostics',
                  read_only=True),
    ]


def _limits(values: Mapping[str, Any]) -> GuardLimits:
    return GuardLimits(sigma_max=float(values['guard.sigma_max']),
                       max_cone_angle=float(values['guard.max_cone_angle']),
                       frame_margin=float(values['guard.frame_margin']))


def _check(values: Mapping[str, Any], config: CmmConfig) -> None:
    _limits(values)


class WorkspaceGuardNode(StackNode):
    """Target admission; see the module docstring (and :class:`.StackNode` for the
    construction)."""

    def __init__(self, node_name: str = NAME, **kwargs: Any):
        super().__init__(node_name, node_specs(), check=_check, on_change=self._configure,
                         **kwargs)
        self._configure(self.params)
        self._accepted = self.create_publisher(PointStamped, 'target/accepted', command_qos())
        self._rejected = self.create_publisher(DiagnosticStatus, 'target/rejected',
                                               command_qos())
        self.diagnostics = diag.Diagnostics(self, self.params.values['hardware_id'],
                                            self._status)
        topic = self.resolve_topic_name('target/request')
        self.requests = SequenceGaps(publisher_gids(self, topic))
        self._requests: PolledSubscription | None = PolledSubscription(
            self, PointStamped, topic, command_qos())
        # steady clock: also polls under use_sim_time before any /clock
        self._poll = self.create_timer(POLL_PERIOD, self._poll_requests,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))
        # probing requests: every approach, search-end and retract point is a target
        self.probe_requests_accepted = 0
        self.probe_requests_refused = 0
        self._probe_accepted = self.create_publisher(PointCloud2, 'probe/accepted',
                                                     command_qos())
        self._probe_sub = self.create_subscription(PointCloud2, 'probe/request',
                                                   self._on_probe_request, command_qos())
        lim = self.guard.limits
        self.get_logger().info(f'ready: {topic} -> {self._accepted.topic_name} | '
                               f'{self._rejected.topic_name} '
                               f'(principal sigma <= {lim.sigma_max * 1e6:g} um)')

    def _configure(self, params: NodeParameters) -> None:
        self.guard = WorkspaceGuard(params.config, _limits(params.values))
        self._max_age_ns = int(float(params.values['guard.max_request_age']) * 1e9)
        self._unstamped = bool(params.values['guard.accept_unstamped'])
        self.probe = probe_settings(params.values)

    def _poll_requests(self) -> None:
        """Take every queued request with its message info (sequence number), judge it."""
        sub = self._requests
        if sub is None:
            return
        for _ in range(100_000):
            taken = sub.take()
            if taken is None:
                return
            self.requests.update(taken[1])
            self._on_request(taken[0])

    def destroy_node(self) -> None:
        d = self.diagnostics
        self.get_logger().info(f'shutdown: {d.count} targets accepted, refused '
                               f'{dict(d.rejected) or "none"}')
        if self._requests is not None:
            self._requests.destroy()
            self._requests = None
        super().destroy_node()

    def _now_ns(self) -> int | None:
        """The node's ROS time (wall time unless use_sim_time; None before any /clock)."""
        clock = self.get_clock()
        if isinstance(clock, ROSClock) and clock.ros_time_is_active:
            now = int(clock.now().nanoseconds)
            return now or None
        return time.time_ns()

    def _stamp_refusal(self, msg: PointStamped) -> tuple[str, str] | None:
        st = msg.header.stamp
        if st.nanosec >= 1_000_000_000 or st.sec < 0:
            return 'invalid_stamp', f'stamp sec={st.sec} nanosec={st.nanosec} (nanosec < 1e9)'
        stamp = st.sec * 1_000_000_000 + st.nanosec
        if not self._max_age_ns:
            return None
        if stamp == 0:
            if self._unstamped:
                return None
            return 'stale', 'zero stamp (guard.accept_unstamped is false)'
        now = self._now_ns()
        if now is None:
            return 'no_clock', 'use_sim_time and no /clock yet: the request cannot be dated'
        age = now - stamp
        limit = f'guard.max_request_age {self._max_age_ns * 1e-9:g} s'
        if age > self._max_age_ns:
            return 'stale', f'stamp {stamp} ns is {age * 1e-9:.3f} s old ({limit})'
        if -age > self._max_age_ns:
            return 'future', f'stamp {stamp} ns is {-age * 1e-9:.3f} s ahead ({limit})'
        return None

    def _on_request(self, msg: PointStamped) -> None:
        refusal = self._stamp_refusal(msg)
        if refusal is not None:
            reason, detail = refusal
            self.diagnostics.refuse(reason, detail)
            self.get_logger().warning(f'request refused: {reason}: {detail}',
                                      throttle_duration_sec=1.0)
            st = msg.header.stamp
            self._rejected.publish(diag.status(
                'workspace_guard', self.diagnostics.hardware_id, diag.WARN, reason,
                {'frame_id': msg.header.frame_id, 'stamp_sec': int(st.sec),
                 'stamp_nanosec': int(st.nanosec),
                 'max_request_age': self._max_age_ns * 1e-9}))
            return
        decision = self.guard.decide(point_from_msg(msg), msg.header.frame_id)
        if decision.accepted:
            self._accepted.publish(msg)
            self.diagnostics.count += 1
            return
        reason = decision.reason or 'invalid'
        numbers = ', '.join(f'{k}={v:.6g}' for k, v in decision.values.items()
                            if math.isfinite(v))
        self.diagnostics.refuse(reason, numbers)
        p = msg.point
        self.get_logger().warn(f'refused target ({p.x:.6g}, {p.y:.6g}, {p.z:.6g}) m in '
                               f'{shown(msg.header.frame_id)}: {reason} ({numbers})',
                               throttle_duration_sec=0.2)
        # the request's stamp identifies the verdict (docs/nodes.md, "Verdict identity")
        values: dict[str, Any] = {'frame_id': msg.header.frame_id,
                                  'stamp_sec': int(msg.header.stamp.sec),
                                  'stamp_nanosec': int(msg.header.stamp.nanosec),
                                  'stamp_ns': msg.header.stamp.sec * 1_000_000_000
                                  + msg.header.stamp.nanosec}
        values.update(decision.values)
        self._rejected.publish(diag.status('workspace_guard', self.diagnostics.hardware_id,
                                           diag.WARN, reason, values))

    def _refuse_probe(self, msg: PointCloud2, reason: str, detail: str,
                      values: dict[str, Any]) -> None:
        """``target/rejected`` for a probing request: its stamp, the reason, the numbers."""
        self.probe_requests_refused += 1
        self.diagnostics.refuse(reason, f'probing request: {detail}')
        self.get_logger().warning(f'probing request refused: {reason}: {detail}',
                                  throttle_duration_sec=0.2)
        st = msg.header.stamp
        out: dict[str, Any] = {'request': 'probe', 'frame_id': msg.header.frame_id,
                               'stamp_sec': int(st.sec), 'stamp_nanosec': int(st.nanosec),
                               'stamp_ns': int(st.sec) * 1_000_000_000 + int(st.nanosec)}
        out.update(values)
        self._rejected.publish(diag.status('workspace_guard', self.diagnostics.hardware_id,
                                           diag.WARN, reason, out))

    def _on_probe_request(self, msg: PointCloud2) -> None:
        """Judge a ``probe/request``: stamp, cloud, then every path point like a target.

        The approach, search-end and retract points of every row
        (:func:`~cmm_ros.core.simulation.probing.probing_path_points` with ``probe.*``)
        go through :meth:`WorkspaceGuard.evaluate`; the first failing point decides
        (``values``: ``index``, ``point`` approach | search_end | retract, its
        coordinates and the guard's numbers). All pass: the cloud is republished
        unchanged on ``probe/accepted``.
        """
        refusal = self._stamp_refusal(msg)
        if refusal is not None:
            self._refuse_probe(msg, refusal[0], refusal[1],
                               {'max_request_age': self._max_age_ns * 1e-9})
            return
        if msg.header.frame_id != CMM_FRAME:
            self._refuse_probe(msg, 'wrong_frame', f'frame {shown(msg.header.frame_id)}', {})
            return
        try:
            _, points, normals = unpack_request(msg)
        except (BlockError, ValueError) as exc:
            self._refuse_probe(msg, 'invalid', str(exc), {})
            return
        paths = probing_path_points(points, normals, self.probe)
        ev = self.guard.evaluate(np.concatenate(paths))
        bad = np.flatnonzero(ev.reason >= 0)
        if bad.size:
            k = int(bad[0])
            n = len(points)
            which, index = ('approach', 'search_end', 'retract')[k // n], k % n
            decision = self.guard.decide(ev.points[k])
            reason = REASONS[int(ev.reason[k])]
            where = ', '.join(f'{v * 1e3:.3f}' for v in ev.points[k])
            self._refuse_probe(msg, reason, f'point {index} {which} ({where}) mm',
                               {'index': index, 'point': which, 'points': n,
                                **decision.values})
            return
        self.probe_requests_accepted += 1
        self._probe_accepted.publish(msg)

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        lim = self.guard.limits
        level, message = diag.OK, 'ok'
        if self.requests.lost:
            level, message = diag.WARN, f'{self.requests.lost} request(s) dropped'
        values = {'targets_accepted': self.diagnostics.count,
                  'requests_dropped': self.requests.lost,
                  'probe_requests_accepted': self.probe_requests_accepted,
                  'probe_requests_refused': self.probe_requests_refused,
                  'sigma_max': lim.sigma_max,
                  'max_cone_angle': lim.max_cone_angle,
                  'frame_margin': lim.frame_margin,
                  'max_request_age': self._max_age_ns * 1e-9}
        values.update(self.params.diagnostic_values())
        return level, message, values


#: Console script ``workspace_guard_node``.
main = node_main(WorkspaceGuardNode, NAME, DESCRIPTION)


if __name__ == '__main__':
    raise SystemExit(main())
