"""Probing messages: ``probe/request``, ``probe/trigger``, ``probe/contact`` (docs/nodes.md).

- ``probe/request`` / ``probe/accepted`` (sensor_msgs/PointCloud2): one row per point,
  FLOAT64 fields :data:`REQUEST_FIELDS` (``x y z normal_x normal_y normal_z``, the PCL
  PointNormal names): the nominal surface point (m) and its unit outward normal in
  ``cmm_frame``; ``header.stamp`` is the request's identity.
- ``probe/trigger`` (sensor_msgs/PointCloud2): one row per probed point, fields
  :data:`TRIGGER_FIELDS` (``l1 l2 l3`` latched readings m, NaN unless contact;
  ``dir_x dir_y dir_z`` the search direction into the material; ``index`` UINT32 point
  index in its request; ``request_sec`` INT32, ``request_nanosec`` UINT32 the request's
  stamp; ``outcome`` UINT8, :data:`cmm_ros.core.simulation.probing.OUTCOMES`),
  ``header.stamp`` = the latched sample's time (a miss: the end of the search).
- ``probe/contact`` (geometry_msgs/PoseWithCovarianceStamped): the tip-compensated
  surface point, orientation taking +z onto the outward normal (:func:`normal_quaternion`).

Also the probe parameters as objects: :func:`probe_settings` (distances only: the
guard) and :func:`touch_probe` (``core.measure.probe.TouchProbe``: the driver's trigger
draws, kinematics' contact covariance).
"""

from __future__ import annotations

import array
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sensor_msgs.msg import PointCloud2, PointField

from ..core.arrays import FloatArray
from ..core.simulation.probing import OUTCOMES, TriggerEvent, as_request_rows
from .batch import BlockError, pack_block, unpack_block
from .messages import CMM_FRAME, ns_to_stamp, stamp_to_ns

__all__ = ['REQUEST_FIELDS', 'MAX_REQUEST_POINTS', 'TRIGGER_FIELDS', 'TRIGGER_DTYPE',
           'ProbeSettings', 'probe_settings', 'check_probe', 'touch_probe', 'request_message',
           'unpack_request', 'trigger_message', 'unpack_trigger', 'normal_quaternion', 'OUTCOMES']


REQUEST_FIELDS: tuple[str, ...] = ('x', 'y', 'z', 'normal_x', 'normal_y', 'normal_z')
#: Most points in one ``probe/request`` (a larger cloud is refused ``invalid`` unread).
MAX_REQUEST_POINTS = 10_000

#: (name, PointField datatype, numpy type, offset) of a ``probe/trigger`` row.
_TRIGGER_LAYOUT: tuple[tuple[str, int, str, int], ...] = (
    ('l1', PointField.FLOAT64, '<f8', 0), ('l2', PointField.FLOAT64, '<f8', 8),
    ('l3', PointField.FLOAT64, '<f8', 16), ('dir_x', PointField.FLOAT64, '<f8', 24),
    ('dir_y', PointField.FLOAT64, '<f8', 32), ('dir_z', PointField.FLOAT64, '<f8', 40),
    ('index', PointField.UINT32, '<u4', 48), ('request_sec', PointField.INT32, '<i4', 52),
    ('request_nanosec', PointField.UINT32, '<u4', 56), ('outcome', PointField.UINT8, 'u1', 60),
)
TRIGGER_FIELDS: tuple[str, ...] = tuple(f[0] for f in _TRIGGER_LAYOUT)
#: Bytes per ``probe/trigger`` row (8-byte aligned).
TRIGGER_STEP = 64
#: numpy dtype of one ``probe/trigger`` row as published.
TRIGGER_DTYPE = np.dtype({'names': list(TRIGGER_FIELDS),
                          'formats': [f[2] for f in _TRIGGER_LAYOUT],
                          'offsets': [f[3] for f in _TRIGGER_LAYOUT],
                          'itemsize': TRIGGER_STEP})
_SIZES = {PointField.INT8: 1, PointField.UINT8: 1, PointField.INT16: 2, PointField.UINT16: 2,
          PointField.INT32: 4, PointField.UINT32: 4, PointField.FLOAT32: 4,
          PointField.FLOAT64: 8}


@dataclass(frozen=True)
class ProbeSettings:
    """The probe's geometry of a probing move (what the guard needs), SI."""

    tip_radius: float
    speed: float
    approach_distance: float
    search_distance: float
    retract_distance: float


def probe_settings(values: Mapping[str, Any]) -> ProbeSettings:
    """:class:`ProbeSettings` from a node's parameter values (``probe.*``)."""
    return ProbeSettings(float(values['probe.tip_radius']), float(values['probe.speed']),
                         float(values['probe.approach_distance']),
                         float(values['probe.search_distance']),
                         float(values['probe.retract_distance']))


def check_probe(values: Mapping[str, Any]) -> None:
    """ValueError (naming ``probe.*``) for a probe parameter set ``TouchProbe`` refuses
    (e.g. ``probe.pretravel_mean >= probe.tip_radius``); a node's start-up check."""
    try:
        touch_probe(values)
    except ImportError:  # no probe model installed: the nodes say so on /diagnostics
        return
    except ValueError as exc:
        raise ValueError(f'probe.*: {exc}') from None


def touch_probe(values: Mapping[str, Any]) -> Any:
    """``cmm_ros.core.measure.probe.TouchProbe`` from the ``probe.*`` parameter values."""
    from ..core.measure.probe import TouchProbe
    return TouchProbe(tip_radius=float(values['probe.tip_radius']),
                      speed=float(values['probe.speed']),
                      approach_distance=float(values['probe.approach_distance']),
                      search_distance=float(values['probe.search_distance']),
                      retract_distance=float(values['probe.retract_distance']),
                      pretravel_amplitude=float(values['probe.pretravel_amplitude']),
                      pretravel_lobes=int(values['probe.pretravel_lobes']),
                      pretravel_mean=float(values['probe.pretravel_mean']),
                      repeatability_sigma=float(values['probe.repeatability_sigma']))


# ---------------------------------------------------------------- probe/request
def request_message(stamp_ns: int, points: Any, normals: Any,
                    frame_id: str = CMM_FRAME) -> PointCloud2:
    """``probe/request`` of N nominal points (m) and unit outward normals.

    Raises
    ------
    ValueError
        Shapes, non-finite values or non-unit normals (:func:`as_request_rows`).
    """
    p, n = as_request_rows(points, normals)
    return pack_block(int(stamp_ns), frame_id, REQUEST_FIELDS, np.hstack([p, n]))


def unpack_request(msg: PointCloud2) -> tuple[int, FloatArray, FloatArray]:
    """(stamp ns, points (N, 3) m, normals (N, 3)) of a ``probe/request``.

    Raises
    ------
    BlockError
        Not a cloud of the six FLOAT64 fields.
    ValueError
        No row, more than :data:`MAX_REQUEST_POINTS`, non-finite values or a normal that
        is not unit length.
    """
    rows = int(msg.width) * int(msg.height)
    if rows > MAX_REQUEST_POINTS:
        raise ValueError(f'probing request of {rows} points (at most {MAX_REQUEST_POINTS})')
    stamp, view = unpack_block(msg, REQUEST_FIELDS)
    p, n = as_request_rows(np.array(view[:, :3]), np.array(view[:, 3:6]))
    return stamp, p, n


# ---------------------------------------------------------------- probe/trigger
def trigger_message(stamp_ns: int, event: TriggerEvent, frame_id: str = CMM_FRAME
                    ) -> PointCloud2:
    """One ``probe/trigger`` row, ``header.stamp`` = ``stamp_ns`` (the latched sample)."""
    row = np.zeros(1, dtype=TRIGGER_DTYPE)
    row['l1'], row['l2'], row['l3'] = (float(v) for v in event.legs)
    row['dir_x'], row['dir_y'], row['dir_z'] = (float(v) for v in event.direction)
    row['index'] = int(event.index)
    sec, nsec = divmod(int(event.request_ns), 1_000_000_000)
    row['request_sec'] = sec
    row['request_nanosec'] = nsec
    row['outcome'] = int(event.outcome)
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(int(stamp_ns))
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = 1
    msg.fields = [PointField(name=name, offset=off, datatype=dt, count=1)
                  for name, dt, _, off in _TRIGGER_LAYOUT]
    msg.is_bigendian = False
    msg.point_step = TRIGGER_STEP
    msg.row_step = TRIGGER_STEP
    msg.is_dense = False
    data = array.array('B')
    data.frombytes(row.tobytes())
    msg.data = data
    return msg


def unpack_trigger(msg: PointCloud2) -> tuple[int, NDArray[Any]]:
    """(stamp ns, rows) of a ``probe/trigger``: a structured array of :data:`TRIGGER_DTYPE`.

    Fields are found by name (their offsets may differ from this node's).

    Raises
    ------
    BlockError
        A field missing or of another datatype, big-endian data, or a size mismatch.
    """
    if bool(msg.is_bigendian) != (sys.byteorder != 'little'):
        raise BlockError('big-endian clouds are not supported')
    by_name = {f.name: f for f in msg.fields}
    step = int(msg.point_step)
    n = int(msg.width) * int(msg.height)
    if len(msg.data) != n * step:
        raise BlockError(f'data has {len(msg.data)} bytes, expected {n} points x {step}')
    names, formats, offsets = [], [], []
    for name, dt, np_type, _ in _TRIGGER_LAYOUT:
        f = by_name.get(name)
        if f is None:
            raise BlockError(f'probe/trigger has no field {name!r} (fields: {sorted(by_name)})')
        if f.datatype != dt or f.count != 1 or f.offset + _SIZES[dt] > step:
            raise BlockError(f'field {name!r} must be one of datatype {dt} inside the point, '
                             f'got datatype {f.datatype}, count {f.count}, offset {f.offset}')
        names.append(name)
        formats.append(np_type)
        offsets.append(int(f.offset))
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                      'itemsize': step})
    rows = np.frombuffer(bytes(msg.data), dtype=dtype)
    return stamp_to_ns(msg.header.stamp), rows


# ---------------------------------------------------------------- probe/contact
def normal_quaternion(normal: Any) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the shortest rotation taking +z onto the unit vector ``normal``.

    ``normal = -z`` (a surface facing the platform, the common case) is the half turn
    about x.
    """
    nx, ny, nz = (float(v) for v in normal)
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    if not (math.isfinite(norm) and norm > 0.0):
        raise ValueError(f'normal must be a finite non-zero vector, got {normal!r}')
    nx, ny, nz = nx / norm, ny / norm, nz / norm
    w = 1.0 + nz  # q = (z x n, 1 + z . n), normalised
    if w < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    x, y = -ny, nx
    s = math.sqrt(x * x + y * y + w * w)
    return (x / s, y / s, 0.0, w / s)
