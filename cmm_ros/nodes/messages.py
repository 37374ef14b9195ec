"""Message <-> numpy conversions (no validation of physics here, only of structure).

Stamps are handled as integer nanoseconds so that ordering checks are exact. The
conventions (frame, leg names, covariance layout, stamps) are :mod:`cmm_ros.wire`, the
byte-level encoder :class:`cmm_ros.wire.cdr.ProbeEncoder` (re-exported here).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from sensor_msgs.msg import JointState

from ..core.arrays import FloatArray
from ..wire import (
    CMM_FRAME,
    LEG_NAMES,
    NS_PER_S,
    ORIENTATION_VARIANCE,
    covariance_from_upper,
    cut,
    full_covariance,
    position_covariance,
    split_ns,
)
from ..wire.cdr import ProbeEncoder

__all__ = ['CMM_FRAME', 'LEG_NAMES', 'SampleError', 'stamp_to_ns', 'ns_to_stamp',
           'joint_state', 'legs_from_joint_state', 'point_stamped', 'point_from_msg',
           'pose_with_covariance', 'covariance_from_pose', 'ORIENTATION_VARIANCE',
           'legs_tuple_from_joint_state', 'point_stamped_xyz', 'pose_with_covariance_upper',
           'ProbeEncoder']


class SampleError(ValueError):
    """A refused sample; ``reason`` is the machine-readable counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f'{reason}: {detail}')
        self.reason = reason
        self.detail = detail


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (nanosec taken as it is)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    sec, nsec = split_ns(ns)
    return Time(sec=sec, nanosec=nsec)


def joint_state(stamp_ns: int, positions: Any, velocities: Any) -> JointState:
    """JointState with names leg_1..3, position (m) and velocity (m/s)."""
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.name = list(LEG_NAMES)
    msg.position = [float(v) for v in positions]
    msg.velocity = [float(v) for v in velocities]
    return msg


_ORDER_CACHE: dict[tuple[str, ...], tuple[int, int, int] | None] = {}


def _order(names: tuple[str, ...]) -> tuple[int, int, int] | None:
    """Index of leg_1..3 in ``names`` (cached: JointState name lists repeat)."""
    try:
        return _ORDER_CACHE[names]
    except KeyError:
        pass
    order: tuple[int, int, int] | None = None
    if len(names) == 3 and sorted(names) == list(LEG_NAMES):
        i1, i2, i3 = (names.index(n) for n in LEG_NAMES)
        order = (i1, i2, i3)
    if len(_ORDER_CACHE) < 64:
        _ORDER_CACHE[names] = order
    return order


def _ordered_positions(msg: JointState) -> tuple[tuple[int, int, int], Any]:
    """(leg order, positions) of a JointState; SampleError ``wrong_names``/``wrong_length``."""
    order = _order(tuple(msg.name))
    if order is None:
        raise SampleError('wrong_names', f'joint names {cut(repr(list(msg.name)))}, '
                          f'expected {list(LEG_NAMES)!r}')
    pos = msg.position
    if len(pos) != 3:
        raise SampleError('wrong_length', f'{len(pos)} positions, expected 3')
    return order, pos


def legs_from_joint_state(msg: JointState) -> tuple[FloatArray, int]:
    """Leg readings (3,) m in leg_1..3 order and the stamp (ns) of a JointState.

    Raises
    ------
    SampleError
        ``wrong_names`` (names not a permutation of leg_1..3), ``wrong_length``
        (position not 3 values) or ``non_finite``.
    """
    order, pos = _ordered_positions(msg)
    p0, p1, p2 = pos[order[0]], pos[order[1]], pos[order[2]]
    if not (math.isfinite(p0) and math.isfinite(p1) and math.isfinite(p2)):
        raise SampleError('non_finite', f'positions {[p0, p1, p2]!r}')
    return np.array([p0, p1, p2]), stamp_to_ns(msg.header.stamp)


def legs_tuple_from_joint_state(msg: JointState) -> tuple[float, float, float, int]:
    """(l1, l2, l3) in m (leg_1..3 order) and the stamp (ns) of a JointState, no numpy.

    The per-message fast path of ``kinematics_node``: finiteness is left to the
    caller (``KinematicsModel.solve_one`` reports it).

    Raises
    ------
    SampleError
        ``wrong_names`` or ``wrong_length``.
    """
    order, pos = _ordered_positions(msg)
    st = msg.header.stamp
    return (float(pos[order[0]]), float(pos[order[1]]), float(pos[order[2]]),
            st.sec * NS_PER_S + st.nanosec)


def point_stamped_xyz(stamp: Time, frame_id: str, x: float, y: float, z: float
                      ) -> PointStamped:
    """PointStamped (m) from three floats."""
    msg = PointStamped()
    h = msg.header
    h.stamp = stamp
    h.frame_id = frame_id
    p = msg.point
    p.x = x
    p.y = y
    p.z = z
    return msg


def pose_with_covariance_upper(stamp: Time, frame_id: str, x: float, y: float, z: float,
                               cov: tuple[float, float, float, float, float, float]
                               ) -> PoseWithCovarianceStamped:
    """As :func:`pose_with_covariance`, the covariance given as its upper triangle.

    Parameters
    ----------
    cov : (xx, xy, xz, yy, yz, zz), m^2
    """
    msg = PoseWithCovarianceStamped()
    h = msg.header
    h.stamp = stamp
    h.frame_id = frame_id
    pose = msg.pose
    p = pose.pose.position
    p.x = x
    p.y = y
    p.z = z
    pose.pose.orientation.w = 1.0
    pose.covariance = np.array(covariance_from_upper(cov))
    return msg


def point_stamped(stamp: Time, frame_id: str, xyz: Any) -> PointStamped:
    """PointStamped (m)."""
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.point.x, msg.point.y, msg.point.z = (float(v) for v in xyz)
    return msg


def point_from_msg(msg: PointStamped) -> FloatArray:
    """(3,) point of a PointStamped, m."""
    return np.array([msg.point.x, msg.point.y, msg.point.z], dtype=float)


def pose_with_covariance(stamp: Time, frame_id: str, xyz: Any,
                         cov: FloatArray) -> PoseWithCovarianceStamped:
    """PoseWithCovarianceStamped: position, identity orientation, 6x6 row-major covariance.

    Parameters
    ----------
    cov : (3, 3) float array, m^2
        Position covariance; goes to the top-left block (REP 103 order x y z, rot x y z).
    """
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    p = msg.pose.pose.position
    p.x, p.y, p.z = (float(v) for v in xyz)
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance = full_covariance(cov)
    return msg


def covariance_from_pose(msg: PoseWithCovarianceStamped) -> FloatArray:
    """(3, 3) position covariance (m^2) from the 6x6 row-major block."""
    return position_covariance(msg.pose.covariance)

