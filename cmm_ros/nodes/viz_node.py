"""``viz_node``: the machine and its uncertainty as ``visualization_msgs/MarkerArray``.

Publishes, in ``frame_id`` (``cmm_frame``; viewers relate it to the z-up ``cmm_base``
through ``/tf_static``, see ``cmm_ros.core.model.viz``):

- ``viz/machine`` (RELIABLE, TRANSIENT_LOCAL depth 1, i.e. latched): frame triangle and
  frame joints, the three legs, the platform with its joints, the 100 mm work envelope.
  Published at start and again (at most ``machine_rate_hz``) when the measured platform
  has moved by more than ``machine_min_move``, so a late joiner gets the current pose.
- ``viz/probing`` (latched like ``viz/machine``): the nominal shapes of the ``workpiece``
  file (sphere, cylinder, plane slab, box) and the last ``contact_history`` points of
  ``probe/contact`` (yellow), republished at most ``probe_rate_hz`` when a contact comes.
- ``viz/probe`` (RELIABLE, VOLATILE depth 10), throttled to ``probe_rate_hz`` (default
  30 Hz: faster stutters in web viewers): the probe point, the 1-sigma covariance
  ellipsoid of the latest ``probe/pose`` as a SPHERE scaled and rotated from the
  eigen-decomposition of its 3x3 position covariance, drawn ``ellipsoid_scale`` times
  its size, a TEXT marker with sigma x/y/z and the principal sigma in um and the
  exaggeration factor, and the last accepted (green) and refused (red) targets with the
  last refusal's reason.

``probe/pose`` is subscribed raw (serialized bytes, no per-message Python conversion);
only the newest sample is decoded, once per ``viz/probe`` tick.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Point, PointStamped, PoseWithCovarianceStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from ..core.model import viz
from .messages import CMM_FRAME, covariance_from_pose, ns_to_stamp, stamp_to_ns
from .node_base import StackNode, subscribe
from .params import ParamSpec, workpiece_parameter
from .runner import node_main

__all__ = ['VizNode', 'main', 'node_specs', 'COLOURS', 'machine_qos', 'probe_qos',
           'shape_marker']

NAME = 'viz_node'
#: What ``viz_node --help`` says it does.
DESCRIPTION = ('Markers of the tripod CMM and its covariance ellipsoid: '
               'probe/pose, target/* -> viz/machine, viz/probe.')

#: RGBA of each part (distinct hues, so a screenshot test can find each part).
COLOURS: dict[str, tuple[float, float, float, float]] = {
    'frame': (0.55, 0.55, 0.60, 1.0),
    'frame_joints': (0.30, 0.30, 0.35, 1.0),
    'legs': (1.00, 0.55, 0.00, 1.0),        # orange
    'platform': (0.10, 0.35, 1.00, 1.0),    # blue
    'platform_joints': (0.05, 0.20, 0.70, 1.0),
    'envelope': (0.00, 0.75, 0.75, 0.8),    # cyan
    'probe': (1.00, 1.00, 1.00, 1.0),
    'ellipsoid': (0.90, 0.00, 0.90, 0.85),  # magenta
    'text': (1.00, 1.00, 1.00, 1.0),
    'accepted': (0.10, 0.85, 0.20, 1.0),    # green
    'refused': (0.95, 0.05, 0.05, 1.0),     # red
    'workpiece': (0.60, 0.70, 0.55, 0.45),  # translucent grey-green
    'contacts': (1.00, 0.90, 0.00, 1.0),    # yellow
}


def machine_qos() -> QoSProfile:
    """RELIABLE, TRANSIENT_LOCAL, KEEP_LAST(1): ``viz/machine`` is latched."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def probe_qos() -> QoSProfile:
    """RELIABLE, VOLATILE, KEEP_LAST(10): ``viz/probe`` (a picture, not data)."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=10, durability=DurabilityPolicy.VOLATILE)


#: Default ``ellipsoid_scale``.
DEFAULT_ELLIPSOID_SCALE = 15000.0


def node_specs() -> list[ParamSpec]:
    """This node's own parameters."""
    return [
        ParamSpec('frame_id', CMM_FRAME, 'frame of the markers', read_only=True),
        ParamSpec('probe_rate_hz', 30.0, 'maximum rate of viz/probe', 'Hz', 0.1, 1000.0,
                  read_only=True),
        ParamSpec('machine_rate_hz', 30.0, 'maximum rate of viz/machine updates (as '
                  'viz/probe: the platform and the ellipsoid move together)', 'Hz',
                  0.01, 100.0, read_only=True),
        ParamSpec('machine_min_move', 1e-4, 'platform motion that triggers a viz/machine '
                  'update', 'm', 0.0, 1.0),
        ParamSpec('ellipsoid_scale', DEFAULT_ELLIPSOID_SCALE, 'exaggeration of the 1-sigma '
                  'covariance ellipsoid (drawn this many times its true size; 15000: a '
                  '1.7 um sigma is a 51 mm wide ellipsoid, smaller than the 115 mm '
                  'platform)', '', 1.0, 1e9),
        ParamSpec('target_history', 20, 'accepted and refused targets kept on viz/probe',
                  '', 1, 1000, read_only=True),
        ParamSpec('envelope_centre', list(viz.ENVELOPE_CENTRE), 'centre of the drawn work '
                  'envelope', 'm', -10.0, 10.0),
        ParamSpec('envelope_size', viz.ENVELOPE_SIZE, 'edge of the drawn work envelope', 'm',
                  1e-3, 10.0),
        ParamSpec('workpiece', '', 'workpiece YAML whose nominal shapes are drawn on '
                  'viz/probing (empty = none)', read_only=True,
                  doc='The same file as the driver\'s `simulator.workpiece`; drawn nominal '
                      '(no form error). An unreadable file stops the node at start.'),
        ParamSpec('contact_history', 1000, 'probe/contact points kept on viz/probing', '',
                  1, 100000, read_only=True),
    ]


def _check(values: Any, config: Any) -> None:
    workpiece_parameter('workpiece', str(values['workpiece']))


def _frame(z: Any, x: Any = None) -> np.ndarray:
    """(3, 3) rotation whose columns are unit x', y', z' with z' along ``z``."""
    zz = np.asarray(z, dtype=float) / np.linalg.norm(z)
    xx = np.asarray(x, dtype=float) if x is not None else (
        np.array([1.0, 0.0, 0.0]) if abs(zz[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    xx = xx - (xx @ zz) * zz
    xx /= np.linalg.norm(xx)
    return np.column_stack([xx, np.cross(zz, xx), zz])


def shape_marker(feature: Any, frame_id: str, stamp_ns: int, index: int) -> Marker | None:
    """The nominal shape of a workpiece feature as one Marker (None for an unknown kind).

    sphere: SPHERE; cylinder (boss or bore): CYLINDER along its axis; plane: the slab
    under its rectangle (CUBE a x b x depth); box: CUBE.
    """
    kind = getattr(feature, 'kind', '')
    if kind == 'sphere':
        d = 2.0 * float(feature.radius)
        m = _marker('workpiece', Marker.SPHERE, frame_id, stamp_ns, 'workpiece', (d, d, d))
        centre, rot = np.asarray(feature.centre, dtype=float), np.eye(3)
    elif kind == 'cylinder':
        d = 2.0 * float(feature.radius)
        m = _marker('workpiece', Marker.CYLINDER, frame_id, stamp_ns, 'workpiece',
                    (d, d, float(feature.length)))
        centre, rot = np.asarray(feature.point, dtype=float), _frame(feature.axis)
    elif kind == 'plane':
        a, b = (float(v) for v in feature.size)
        depth = float(getattr(feature, 'depth', 0.0)) or 1e-4
        n = np.asarray(feature.normal, dtype=float)
        m = _marker('workpiece', Marker.CUBE, frame_id, stamp_ns, 'workpiece', (a, b, depth))
        centre = np.asarray(feature.point, dtype=float) - n * depth / 2.0
        rot = _frame(n, getattr(feature, 'u_axis', None))
    elif kind == 'box':
        a, b, c = (float(v) for v in feature.size)
        m = _marker('workpiece', Marker.CUBE, frame_id, stamp_ns, 'workpiece', (a, b, c))
        axes = getattr(feature, 'axes', None)
        centre = np.asarray(feature.centre, dtype=float)
        rot = np.eye(3) if axes is None else np.asarray(axes, dtype=float).T
    else:
        return None
    m.id = index
    m.pose.position = Point(x=float(centre[0]), y=float(centre[1]), z=float(centre[2]))
    o = m.pose.orientation
    o.x, o.y, o.z, o.w = (float(q) for q in viz.rotation_to_quaternion(rot))
    return m


def _colour(name: str) -> ColorRGBA:
    r, g, b, a = COLOURS[name]
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _points(arr: Any) -> list[Point]:
    return [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in np.asarray(arr)]


def _marker(ns: str, kind: int, frame_id: str, stamp_ns: int, colour: str,
            scale: tuple[float, float, float]) -> Marker:
    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.ns = ns
    m.id = 0
    m.type = kind
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x, m.scale.y, m.scale.z = scale
    m.color = _colour(colour)
    return m


class VizNode(StackNode):
    """Markers of the machine and of the probe uncertainty; see the module docstring (and
    :class:`.StackNode` for the construction)."""

    def __init__(self, node_name: str = NAME, **kwargs: Any):
        super().__init__(node_name, node_specs(), check=_check, **kwargs)
        v = self.params.values
        self.frame_id = str(v['frame_id'])
        self.workpiece = workpiece_parameter('workpiece', str(v['workpiece']))
        self.contacts: deque[tuple[float, float, float]] = deque(
            maxlen=int(v['contact_history']))
        self._contacts_changed = False
        self.published_probing = 0
        self._pub_probing = self.create_publisher(MarkerArray, 'viz/probing', machine_qos())
        self.create_subscription(PoseWithCovarianceStamped, 'probe/contact', self._on_contact,
                                 QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                            history=HistoryPolicy.KEEP_LAST, depth=100))
        self._pub_machine = self.create_publisher(MarkerArray, 'viz/machine', machine_qos())
        self._pub_probe = self.create_publisher(MarkerArray, 'viz/probe', probe_qos())
        self._latest: bytes | None = None
        self._drawn_pose: bytes | None = None
        self._machine_at: np.ndarray | None = None
        self._probe_at: tuple[np.ndarray, int] | None = None
        self._machine_due = 0.0
        self._machine_period = 1.0 / float(v['machine_rate_hz'])
        n = int(v['target_history'])
        self._requests: deque[tuple[int, tuple[float, float, float]]] = deque(maxlen=4 * n)
        self.accepted: deque[tuple[float, float, float]] = deque(maxlen=n)
        self.refused: deque[tuple[tuple[float, float, float], str]] = deque(maxlen=n)
        self.published_probe = 0
        self.published_machine = 0
        self.poses_seen = 0
        self._targets_changed = False
        self.create_subscription(PoseWithCovarianceStamped, 'probe/pose', self._on_pose,
                                 QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                            history=HistoryPolicy.KEEP_LAST, depth=10),
                                 raw=True)
        subscribe(self, {'target/request': self._on_request, 'target/accepted': self._on_accepted,
                         'target/rejected': self._on_rejected})
        self._timer = self.create_timer(1.0 / float(v['probe_rate_hz']), self._on_timer)
        self.publish_machine(np.asarray(v['envelope_centre'], dtype=float))
        if self.workpiece is not None:
            self.publish_probing()
        self.get_logger().info(
            f'ready: viz/machine (latched) and viz/probe (<= {v["probe_rate_hz"]:g} Hz) in '
            f'{self.frame_id}, ellipsoid drawn x{v["ellipsoid_scale"]:g}')

    # ------------------------------------------------------------------ inputs
    def _on_pose(self, data: bytes) -> None:
        self._latest = data
        self.poses_seen += 1

    def _on_contact(self, msg: PoseWithCovarianceStamped) -> None:
        p = msg.pose.pose.position
        self.contacts.append((p.x, p.y, p.z))
        self._contacts_changed = True

    def _on_request(self, msg: PointStamped) -> None:
        p = msg.point
        self._requests.append((stamp_to_ns(msg.header.stamp), (p.x, p.y, p.z)))

    def _on_accepted(self, msg: PointStamped) -> None:
        p = msg.point
        self.accepted.append((p.x, p.y, p.z))
        self._targets_changed = True

    def _on_rejected(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        try:
            stamp = int(values.get('stamp_ns', ''))
        except ValueError:
            return
        point = next((p for s, p in reversed(self._requests) if s == stamp), None)
        if point is not None:
            self.refused.append((point, msg.message or 'refused'))
            self._targets_changed = True

    # ------------------------------------------------------------------ outputs
    def machine_markers(self, probe: Any, stamp_ns: int = 0) -> MarkerArray:
        """``viz/machine`` for a platform centre ``probe`` (3,) m in ``frame_id``."""
        v = self.params.values
        seg = viz.machine_segments(self.params.config.geometry, probe)
        fid = self.frame_id
        out = []
        for ns, kind, width in (('frame', Marker.LINE_LIST, 0.004),
                                ('legs', Marker.LINE_LIST, 0.008),
                                ('platform', Marker.LINE_LIST, 0.006)):
            m = _marker(ns, kind, fid, stamp_ns, ns, (width, 0.0, 0.0))
            m.points = _points(seg[ns])
            out.append(m)
        for ns, d in (('frame_joints', 0.016), ('platform_joints', 0.012)):
            m = _marker(ns, Marker.SPHERE_LIST, fid, stamp_ns, ns, (d, d, d))
            m.points = _points(seg[ns])
            out.append(m)
        env = _marker('envelope', Marker.LINE_LIST, fid, stamp_ns, 'envelope', (0.002, 0.0, 0.0))
        env.points = _points(viz.envelope_segments(v['envelope_centre'],
                                                   float(v['envelope_size'])))
        out.append(env)
        return MarkerArray(markers=out)

    def publish_machine(self, probe: Any, stamp_ns: int = 0) -> None:
        self._pub_machine.publish(self.machine_markers(probe, stamp_ns))
        self._machine_at = np.asarray(probe, dtype=float)
        self._machine_due = self._clock_s() + self._machine_period
        self.published_machine += 1

    def probe_markers(self, pose: PoseWithCovarianceStamped) -> MarkerArray:
        """``viz/probe`` for one ``probe/pose``."""
        factor = float(self.params.values['ellipsoid_scale'])
        stamp_ns = stamp_to_ns(pose.header.stamp)
        fid = self.frame_id
        pos = pose.pose.pose.position
        cov = covariance_from_pose(pose)
        out = []
        probe = _marker('probe', Marker.SPHERE, fid, stamp_ns, 'probe', (0.004, 0.004, 0.004))
        probe.pose.position = Point(x=pos.x, y=pos.y, z=pos.z)
        out.append(probe)
        text = _marker('sigma', Marker.TEXT_VIEW_FACING, fid, stamp_ns, 'text',
                       (0.0, 0.0, 0.012))
        text.pose.position = Point(x=pos.x, y=pos.y, z=pos.z + 0.03)
        try:
            scale, quat = viz.covariance_ellipsoid(cov, factor)
        except ValueError as exc:
            text.text = f'covariance not drawable: {exc}'
            out.append(text)
        else:
            ell = _marker('ellipsoid', Marker.SPHERE, fid, stamp_ns, 'ellipsoid',
                          tuple(float(s) for s in scale))  # type: ignore[arg-type]
            ell.pose.position = Point(x=pos.x, y=pos.y, z=pos.z)
            o = ell.pose.orientation
            o.x, o.y, o.z, o.w = (float(q) for q in quat)
            out.append(ell)
            sig = np.sqrt(np.maximum(np.diag(cov), 0.0)) * 1e6
            text.text = (f'sigma x {sig[0]:.3f}  y {sig[1]:.3f}  z {sig[2]:.3f} um '
                         f'(principal {scale[-1] / (2 * factor) * 1e6:.3f} um); '
                         f'1-sigma ellipsoid drawn x{factor:g}')
            out.append(text)
        for ns, pts in (('accepted', list(self.accepted)),
                        ('refused', [p for p, _ in self.refused])):
            m = _marker(f'targets_{ns}', Marker.SPHERE_LIST, fid, stamp_ns, ns,
                        (0.008, 0.008, 0.008))
            m.points = _points(np.asarray(pts, dtype=float).reshape(-1, 3))
            if not pts:
                m.action = Marker.DELETE
            out.append(m)
        last = _marker('last_refused', Marker.TEXT_VIEW_FACING, fid, stamp_ns, 'refused',
                       (0.0, 0.0, 0.010))
        if self.refused:
            (x, y, z), reason = self.refused[-1]
            last.pose.position = Point(x=x, y=y, z=z - 0.015)
            last.text = f'refused: {reason}'
        else:
            last.action = Marker.DELETE
        out.append(last)
        return MarkerArray(markers=out)

    def probing_markers(self, stamp_ns: int = 0) -> MarkerArray:
        """``viz/probing``: the workpiece's nominal shapes and the contact points so far."""
        out = []
        features = () if self.workpiece is None else self.workpiece.features
        for i, feature in enumerate(features):
            m = shape_marker(feature, self.frame_id, stamp_ns, i)
            if m is not None:
                out.append(m)
        pts = _marker('contacts', Marker.SPHERE_LIST, self.frame_id, stamp_ns, 'contacts',
                      (0.001, 0.001, 0.001))
        pts.points = _points(np.asarray(list(self.contacts), dtype=float).reshape(-1, 3))
        if not self.contacts:
            pts.action = Marker.DELETE
        out.append(pts)
        return MarkerArray(markers=out)

    def publish_probing(self) -> None:
        self._pub_probing.publish(self.probing_markers())
        self._contacts_changed = False
        self.published_probing += 1

    def _clock_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_timer(self) -> None:
        if self._contacts_changed:
            self.publish_probing()
        data = self._latest
        if data is not None and (data is not self._drawn_pose or self._targets_changed):
            self._drawn_pose = data
            self._targets_changed = False
            pose = deserialize_message(data, PoseWithCovarianceStamped)
            self._pub_probe.publish(self.probe_markers(pose))
            self.published_probe += 1
            p = pose.pose.pose.position
            self._probe_at = (np.array([p.x, p.y, p.z]), stamp_to_ns(pose.header.stamp))
        if self._probe_at is None or self._clock_s() < self._machine_due:
            return
        here, stamp_ns = self._probe_at
        if np.isfinite(here).all() and (
                self._machine_at is None or np.linalg.norm(here - self._machine_at)
                > float(self.params.values['machine_min_move'])):
            self.publish_machine(here, stamp_ns)

    @property
    def drawn(self) -> bool:
        """Everything received so far is in the markers published (the latest pose, the
        targets' verdicts, the contacts): what a session waits for before it ends."""
        return not (self._contacts_changed or self._targets_changed
                    or (self._latest is not None and self._latest is not self._drawn_pose))

    def destroy_node(self) -> None:
        self.get_logger().info(f'shutdown: {self.published_probe} viz/probe and '
                               f'{self.published_machine} viz/machine updates from '
                               f'{self.poses_seen} probe/pose samples')
        super().destroy_node()


#: Console script ``viz_node``.
main = node_main(VizNode, NAME, DESCRIPTION)


if __name__ == '__main__':
    raise SystemExit(main())
