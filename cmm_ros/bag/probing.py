"""Probing records in a bag: ``probe/request`` and ``probe/trigger`` clouds, without rclpy.

A live measurement (``cmm measure`` on the stack) records the requests it sent
(``probe/request``: one ``sensor_msgs/PointCloud2`` per request, rows ``x y z normal_x
normal_y normal_z`` FLOAT64, the nominal surface points and outward normals in
cmm_frame, ``header.stamp`` = the request's identity) and one ``probe/trigger`` row per
executed point (fields ``l1 l2 l3`` latched readings (NaN on a miss), ``dir_x dir_y
dir_z`` search direction, ``index`` UINT32, ``request_sec`` INT32, ``request_nanosec``
UINT32, ``outcome`` UINT8: 0 contact, 1 surface not found, 2 collision, 3 refused).

This module decodes them from the CDR bytes (fields found by name and datatype, as
``cmm_ros.nodes.probing.unpack_trigger`` does on ROS), streamed with
:func:`cmm_ros.bag.reader.iter_messages`, and encodes them (the same layout) for tests
and synthetic bags. Pure Python/numpy.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.arrays import FloatArray, Int64Array
from ..wire import CMM_FRAME
from .reader import iter_messages
from .scan import BagReadError

__all__ = ['ProbeCloudError', 'CloudField', 'Cloud', 'decode_cloud', 'encode_cloud',
           'REQUEST_FIELDS', 'TRIGGER_FIELDS', 'encode_request', 'encode_trigger',
           'ProbeTriggers', 'read_probe_requests', 'read_probe_triggers', 'REQUEST_TOPIC',
           'TRIGGER_TOPIC']

REQUEST_TOPIC, TRIGGER_TOPIC = '/probe/request', '/probe/trigger'
CLOUD_TYPE = 'sensor_msgs/msg/PointCloud2'

#: PointField datatypes: code -> (numpy little-endian type, size).
_TYPES = {1: ('i1', 1), 2: ('u1', 1), 3: ('<i2', 2), 4: ('<u2', 2), 5: ('<i4', 4),
          6: ('<u4', 4), 7: ('<f4', 4), 8: ('<f8', 8)}
FLOAT64, UINT32, INT32, UINT8 = 8, 6, 5, 2

REQUEST_FIELDS: tuple[tuple[str, int], ...] = tuple(
    (n, FLOAT64) for n in ('x', 'y', 'z', 'normal_x', 'normal_y', 'normal_z'))
TRIGGER_FIELDS: tuple[tuple[str, int], ...] = (
    ('l1', FLOAT64), ('l2', FLOAT64), ('l3', FLOAT64), ('dir_x', FLOAT64), ('dir_y', FLOAT64),
    ('dir_z', FLOAT64), ('index', UINT32), ('request_sec', INT32), ('request_nanosec', UINT32),
    ('outcome', UINT8))


class ProbeCloudError(ValueError):
    """A probing cloud that does not decode, or lacks a field; the message says which."""


@dataclass(frozen=True)
class CloudField:
    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True)
class Cloud:
    """A decoded ``PointCloud2`` (little-endian data only)."""

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    fields: tuple[CloudField, ...]
    point_step: int
    data: bytes

    def rows(self, wanted: Sequence[tuple[str, int]]) -> NDArray[Any]:
        """A structured array of the ``wanted`` (name, datatype) fields, one per point."""
        by_name = {f.name: f for f in self.fields}
        names, formats, offsets = [], [], []
        for name, dt in wanted:
            f = by_name.get(name)
            if f is None:
                raise ProbeCloudError(f'cloud has no field {name!r} (fields: {sorted(by_name)})')
            np_type, size = _TYPES[dt]
            if f.datatype != dt or f.count != 1 or f.offset + size > self.point_step:
                raise ProbeCloudError(f'field {name!r} must be one value of datatype {dt}, got '
                                      f'datatype {f.datatype}, count {f.count}, offset '
                                      f'{f.offset}')
            names.append(name)
            formats.append(np_type)
            offsets.append(f.offset)
        n = self.width * self.height
        if len(self.data) != n * self.point_step:
            raise ProbeCloudError(f'cloud data has {len(self.data)} bytes, expected {n} x '
                                  f'{self.point_step}')
        dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                          'itemsize': self.point_step})
        return np.frombuffer(self.data, dtype=dtype)


class _Cur:
    def __init__(self, buf: bytes):
        if len(buf) < 4 or buf[:2] != b'\x00\x01':
            raise ProbeCloudError('not a little-endian CDR message')
        self.b, self.p = buf, 4

    def take(self, fmt: str, size: int) -> Any:
        self.p += (-(self.p - 4)) % size
        end = self.p + struct.calcsize('<' + fmt)
        if end > len(self.b):
            raise ProbeCloudError(f'message truncated at byte {self.p}')
        v = struct.unpack_from('<' + fmt, self.b, self.p)
        self.p = end
        return v

    def string(self) -> str:
        (n,) = self.take('I', 4)
        if n < 1 or self.p + n > len(self.b):
            raise ProbeCloudError(f'bad string length {n}')
        s = bytes(self.b[self.p:self.p + n - 1]).decode('utf-8', errors='replace')
        self.p += n
        return s


def decode_cloud(buf: bytes) -> Cloud:
    """Decode the CDR bytes of a ``sensor_msgs/msg/PointCloud2``.

    Raises
    ------
    ProbeCloudError
        Not CDR, truncated, big-endian point data, or more than 1e7 points.
    """
    c = _Cur(bytes(buf))
    sec, nsec = c.take('iI', 4)
    frame = c.string()
    height, width = c.take('II', 4)
    (nf,) = c.take('I', 4)
    if nf > 1000:
        raise ProbeCloudError(f'cloud declares {nf} fields')
    fields = []
    for _ in range(nf):
        name = c.string()
        (offset,) = c.take('I', 4)
        (dt,) = c.take('B', 1)
        (count,) = c.take('I', 4)
        if dt not in _TYPES:
            raise ProbeCloudError(f'field {name!r}: unknown datatype {dt}')
        fields.append(CloudField(name, int(offset), int(dt), int(count)))
    (big,) = c.take('B', 1)
    point_step, _row_step = c.take('II', 4)
    (n,) = c.take('I', 4)
    if c.p + n > len(c.b):
        raise ProbeCloudError(f'cloud data of {n} bytes truncated')
    data = bytes(c.b[c.p:c.p + n])
    if big:
        raise ProbeCloudError('big-endian clouds are not supported')
    if height * width > 10_000_000:
        raise ProbeCloudError(f'cloud of {height * width} points refused')
    return Cloud(int(sec) * 1_000_000_000 + int(nsec), frame, int(width), int(height),
                 tuple(fields), int(point_step), data)


def encode_cloud(stamp_ns: int, fields: Sequence[tuple[str, int]], rows: NDArray[Any],
                 frame_id: str = CMM_FRAME) -> bytes:
    """CDR bytes of a one-row-high ``PointCloud2`` with the structured ``rows``.

    ``fields`` (name, datatype) in order, packed at the offsets of ``rows.dtype``.
    """
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    out = bytearray(b'\x00\x01\x00\x00')

    def put(fmt: str, size: int, *v: Any) -> None:
        out.extend(b'\x00' * ((-(len(out) - 4)) % size))
        out.extend(struct.pack('<' + fmt, *v))

    def put_str(s: str) -> None:
        raw = s.encode('utf-8') + b'\x00'
        put('I', 4, len(raw))
        out.extend(raw)

    put('iI', 4, sec, nsec)
    put_str(frame_id)
    put('II', 4, 1, len(rows))
    put('I', 4, len(fields))
    layout: Mapping[str, Any] = rows.dtype.fields or {}
    for name, dt in fields:
        put_str(name)
        put('I', 4, layout[name][1])
        put('B', 1, dt)
        put('I', 4, 1)
    put('B', 1, 0)
    put('II', 4, rows.dtype.itemsize, rows.dtype.itemsize * len(rows))
    data = rows.tobytes()
    put('I', 4, len(data))
    out.extend(data)
    put('B', 1, 0)
    return bytes(out)


def _dtype(fields: Sequence[tuple[str, int]], align: int = 8) -> np.dtype[Any]:
    names, formats, offsets, off = [], [], [], 0
    for name, dt in fields:
        np_type, size = _TYPES[dt]
        off += (-off) % size
        names.append(name)
        formats.append(np_type)
        offsets.append(off)
        off += size
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                     'itemsize': off + (-off) % align})


def encode_request(stamp_ns: int, points: Any, normals: Any) -> bytes:
    """``probe/request`` bytes: N nominal points (m) and outward unit normals."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    rows = np.zeros(p.shape[0], dtype=_dtype(REQUEST_FIELDS))
    for i, (name, _) in enumerate(REQUEST_FIELDS):
        rows[name] = (p if i < 3 else n)[:, i % 3]
    return encode_cloud(stamp_ns, REQUEST_FIELDS, rows)


def encode_trigger(stamp_ns: int, legs: Any, direction: Any, index: int, request_ns: int,
                   outcome: int) -> bytes:
    """One ``probe/trigger`` row's bytes (layout of ``interferometer_node``)."""
    rows = np.zeros(1, dtype=_dtype(TRIGGER_FIELDS))
    for name, v in zip(('l1', 'l2', 'l3'), np.asarray(legs, dtype=float).reshape(3),
                       strict=True):
        rows[name] = v
    for name, v in zip(('dir_x', 'dir_y', 'dir_z'), np.asarray(direction, dtype=float)
                       .reshape(3), strict=True):
        rows[name] = v
    sec, nsec = divmod(int(request_ns), 1_000_000_000)
    rows['index'], rows['request_sec'], rows['request_nanosec'] = int(index), sec, nsec
    rows['outcome'] = int(outcome)
    return encode_cloud(stamp_ns, TRIGGER_FIELDS, rows)


@dataclass(frozen=True)
class ProbeTriggers:
    """Every ``probe/trigger`` row of a bag, in log-time order.

    Attributes
    ----------
    stamps : (N,) int64 array, ns
    legs : (N, 3) float array, m (NaN unless outcome 0)
    directions : (N, 3) float array
    index : (N,) int64 array
    request_ns : (N,) int64 array
    outcome : (N,) int64 array
    """

    stamps: Int64Array
    legs: FloatArray
    directions: FloatArray
    index: Int64Array
    request_ns: Int64Array
    outcome: Int64Array

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


def read_probe_triggers(path: str | os.PathLike[str], topic: str = TRIGGER_TOPIC, *,
                        recover: bool = False) -> ProbeTriggers:
    """The ``probe/trigger`` rows of a bag (streamed; bad clouds raise ProbeCloudError)."""
    st, legs, dirs, idx, req, out = [], [], [], [], [], []
    for msg in iter_messages(path, topic, recover=recover):
        if msg.type and msg.type != CLOUD_TYPE:
            raise BagReadError(f'{path}: {topic} is {msg.type}, not {CLOUD_TYPE}')
        cloud = decode_cloud(msg.data)
        rows = cloud.rows(TRIGGER_FIELDS)
        for r in rows:
            st.append(cloud.stamp_ns)
            legs.append((r['l1'], r['l2'], r['l3']))
            dirs.append((r['dir_x'], r['dir_y'], r['dir_z']))
            idx.append(int(r['index']))
            req.append(int(r['request_sec']) * 1_000_000_000 + int(r['request_nanosec']))
            out.append(int(r['outcome']))
    return ProbeTriggers(np.asarray(st, dtype=np.int64),
                         np.asarray(legs, dtype=float).reshape(-1, 3),
                         np.asarray(dirs, dtype=float).reshape(-1, 3),
                         np.asarray(idx, dtype=np.int64), np.asarray(req, dtype=np.int64),
                         np.asarray(out, dtype=np.int64))


def read_probe_requests(path: str | os.PathLike[str], topic: str = REQUEST_TOPIC, *,
                        recover: bool = False) -> dict[int, tuple[FloatArray, FloatArray]]:
    """``{request stamp ns: (points (N, 3) m, normals (N, 3))}`` of a bag's requests."""
    out: dict[int, tuple[FloatArray, FloatArray]] = {}
    for msg in iter_messages(path, topic, recover=recover):
        if msg.type and msg.type != CLOUD_TYPE:
            raise BagReadError(f'{path}: {topic} is {msg.type}, not {CLOUD_TYPE}')
        cloud = decode_cloud(msg.data)
        rows = cloud.rows(REQUEST_FIELDS)
        p = np.stack([rows['x'], rows['y'], rows['z']], axis=1).astype(float)
        n = np.stack([rows['normal_x'], rows['normal_y'], rows['normal_z']], axis=1).astype(float)
        out[cloud.stamp_ns] = (p, n)
    return out
