"""Blocks of samples as sensor_msgs/PointCloud2 with named float64 fields.

The batched high-rate mode (docs/performance.md) carries many samples per message:

- ``joint_states_block``: one point per leg sample, fields :data:`LEG_FIELDS`
  (``t`` = sample time minus ``header.stamp`` in s, so that float64 keeps nanoseconds;
  ``l1 l2 l3`` readings in m; ``valid`` 1.0 when every head had its beam, else 0.0).
- ``probe/points_block``: one point per computed sample, fields :data:`PROBE_FIELDS`
  (``t`` as above; ``x y z`` in m; ``cxx cxy cxz cyy cyz czz`` the upper triangle of
  the 3x3 position covariance in m^2; ``status`` the code of
  ``cmm_ros.core.model.errormodel.STATUS_NAMES``, 0 = ok, as a float64).

``height`` is 1, ``width`` the number of samples, little-endian, ``point_step`` =
8 x number of fields, ``is_dense`` False (NaN marks refused samples). A block is
packed with one copy into the message's byte array and unpacked without copying
(``numpy.frombuffer``), which is what makes a million samples per second cheap.
"""

from __future__ import annotations

import array
import sys
import threading
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from sensor_msgs.msg import PointCloud2, PointField

from ..core.arrays import BoolArray, FloatArray, Int64Array
from ..wire.cdr import CdrError, Cloud, CloudEncoder, parse_point_cloud2
from .messages import ns_to_stamp, stamp_to_ns

__all__ = ['LEG_FIELDS', 'PROBE_FIELDS', 'BlockError', 'pack_block', 'unpack_block',
           'new_block', 'block_message', 'parse_block', 'unpack_block_cdr', 'pack_legs',
           'pack_legs_cdr', 'unpack_legs', 'pack_probe', 'unpack_probe', 'block_times_ns']

LEG_FIELDS: tuple[str, ...] = ('t', 'l1', 'l2', 'l3', 'valid')
PROBE_FIELDS: tuple[str, ...] = ('t', 'x', 'y', 'z', 'cxx', 'cxy', 'cxz', 'cyy', 'cyz',
                                 'czz', 'status')

_LITTLE = sys.byteorder == 'little'


class BlockError(ValueError):
    """A PointCloud2 that is not a block of the expected float64 fields."""


def pack_block(stamp_ns: int, frame_id: str, fields: Sequence[str],
               columns: FloatArray) -> PointCloud2:
    """PointCloud2 from an (N, F) float64 array whose columns are ``fields``.

    Parameters
    ----------
    stamp_ns : int, ns
        ``header.stamp`` (the first sample's time, by convention).
    frame_id : str
    fields : sequence of F str
    columns : (N, F) float array
        One row per sample (copied once into ``data``).
    """
    block = np.ascontiguousarray(columns, dtype='<f8')
    if block.ndim != 2 or block.shape[1] != len(fields):
        raise BlockError(f'block must have shape (N, {len(fields)}), got {block.shape}')
    data = array.array('B')
    data.frombytes(block.data.cast('B'))
    return block_message(stamp_ns, frame_id, fields, data)


def new_block(n: int, nfields: int) -> tuple[array.array, FloatArray]:
    """A message buffer for N points of F float64 fields and its writable (N, F) view.

    Fill the view, then hand the buffer to :func:`block_message`: the samples are
    written once, straight into the message (no temporary block, no copy).
    """
    data = array.array('B', b'\0') * (8 * nfields * n)
    return data, np.frombuffer(data, dtype='<f8').reshape(n, nfields)


def block_message(stamp_ns: int, frame_id: str, fields: Sequence[str],
                  data: array.array) -> PointCloud2:
    """PointCloud2 around ``data`` (array of 'B', N x 8F bytes, e.g. from :func:`new_block`)."""
    step = 8 * len(fields)
    if len(data) % step:
        raise BlockError(f'data of {len(data)} bytes is not a whole number of {step}-byte points')
    n = len(data) // step
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = n
    msg.fields = [PointField(name=name, offset=8 * i, datatype=PointField.FLOAT64, count=1)
                  for i, name in enumerate(fields)]
    msg.is_bigendian = False
    msg.point_step = step
    msg.row_step = step * n
    msg.is_dense = False
    msg.data = data
    return msg


def unpack_block(msg: PointCloud2, fields: Sequence[str]) -> tuple[int, FloatArray]:
    """(header stamp in ns, (N, F) float64 view) of the named fields of a block.

    Only the listed fields are returned, in that order; other fields are ignored. The
    result is a read-only view of the message's buffer when the fields are the first F
    in order (the common case), else a gathered copy.

    Raises
    ------
    BlockError
        Missing field, a field that is not a single FLOAT64, big-endian data, or a
        ``data`` length that does not match ``width x height x point_step``.
    """
    have = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    offsets = _columns(have, fields, bool(msg.is_bigendian), n, step, len(msg.data))
    view = np.frombuffer(msg.data, dtype=np.float64).reshape(n, step // 8)
    return stamp_to_ns(msg.header.stamp), _select(view, offsets)


def parse_block(data: bytes) -> Cloud:
    """The layout of a serialized PointCloud2 (:func:`cmm_ros.wire.cdr.parse_point_cloud2`).

    Raises
    ------
    BlockError
        The bytes are not a PointCloud2 (truncated, bad lengths).
    """
    try:
        return parse_point_cloud2(data)
    except CdrError as exc:
        raise BlockError(f'not a PointCloud2: {exc}') from None


def unpack_block_cdr(data: bytes, cloud: Cloud, fields: Sequence[str]) -> FloatArray:
    """:func:`unpack_block` of the serialized message ``data`` (``cloud`` its
    :func:`parse_block`): the (N, F) float64 view of the named fields, read in place.

    Raises
    ------
    BlockError
        As :func:`unpack_block`.
    """
    n = cloud.width * cloud.height
    step = cloud.point_step
    offsets = _columns(cloud.fields, fields, cloud.is_bigendian, n, step, cloud.data_size)
    view = np.frombuffer(data, dtype='<f8', count=n * step // 8,
                         offset=cloud.data_offset).reshape(n, step // 8)
    return _select(view, offsets)


def _columns(have: Sequence[tuple[str, int, int, int]], fields: Sequence[str], big: bool,
             n: int, step: int, size: int) -> list[int]:
    """Column (float64) index of each of ``fields`` in points of ``step`` bytes.

    ``have``: (name, offset, datatype, count) of the message's fields; ``size`` the
    length of its data in bytes.
    """
    by_name = {f[0]: f for f in have}
    offsets = []
    for name in fields:
        f = by_name.get(name)
        if f is None:
            raise BlockError(f'block has no field {name!r} (fields: {sorted(by_name)})')
        _, offset, datatype, count = f
        if datatype != PointField.FLOAT64 or count != 1 or offset % 8:
            raise BlockError(f'field {name!r} must be one FLOAT64 at an offset multiple of 8, '
                             f'got datatype {datatype}, count {count}, offset {offset}')
        offsets.append(offset // 8)
    if big != (not _LITTLE):
        raise BlockError('big-endian blocks are not supported')
    if step % 8 or (offsets and max(offsets) >= step // 8):
        raise BlockError(f'point_step {step} does not hold the fields')
    if size != n * step:
        raise BlockError(f'data has {size} bytes, expected {n} points x {step}')
    return offsets


def _select(view: FloatArray, offsets: list[int]) -> FloatArray:
    """The columns ``offsets`` of ``view``: a view when they are the first ones in order."""
    if offsets == list(range(len(offsets))):
        return view[:, :len(offsets)]
    return view[:, offsets]


def block_times_ns(stamp_ns: int, t: FloatArray) -> Int64Array:
    """Absolute sample times (int ns) from the header stamp and the ``t`` column (s)."""
    return stamp_ns + np.rint(np.asarray(t) * 1e9).astype(np.int64)


def pack_legs(stamps_ns: Int64Array, legs: FloatArray, valid: BoolArray,
              frame_id: str = '') -> PointCloud2:
    """``joint_states_block`` message of N leg samples.

    Parameters
    ----------
    stamps_ns : (N,) int array, ns
        Sample times (header.stamp = the first).
    legs : (N, 3) float array, m
        Readings (NaN while a beam is interrupted).
    valid : (N,) bool array
    """
    data, block = new_block(len(stamps_ns), len(LEG_FIELDS))
    return block_message(_fill_legs(block, stamps_ns, legs, valid), frame_id, LEG_FIELDS, data)


def pack_legs_cdr(stamps_ns: Int64Array, legs: FloatArray, valid: BoolArray,
                  frame_id: str = '') -> bytes:
    """:func:`pack_legs`, serialized (CDR): written once, straight into the message bytes
    that ``Publisher.publish`` sends as they are (no message object, no conversion)."""
    encoders = _LEG_ENCODERS.__dict__.setdefault('by_frame', {})
    enc = encoders.get(frame_id)
    if enc is None:
        enc = encoders[frame_id] = CloudEncoder(frame_id, LEG_FIELDS)
    n = len(stamps_ns)
    buf, block = enc.new(int(stamps_ns[0]) if n else 0, n)
    _fill_legs(block, stamps_ns, legs, valid)
    return enc.finish(buf)


#: The leg-block encoders of this thread, by frame (an encoder reuses its buffer).
_LEG_ENCODERS = threading.local()


def _fill_legs(block: FloatArray, stamps_ns: Int64Array, legs: FloatArray,
               valid: BoolArray) -> int:
    """Write N leg samples into the (N, 5) view ``block``; returns the header stamp (ns)."""
    t0 = int(stamps_ns[0]) if len(stamps_ns) else 0
    np.multiply(np.subtract(stamps_ns, t0), 1e-9, out=block[:, 0])
    block[:, 1:4] = legs
    block[:, 4] = valid
    return t0


def unpack_legs(msg: PointCloud2) -> tuple[Int64Array, FloatArray, FloatArray]:
    """(stamps (N,) int ns, legs (N, 3) m, valid (N,) 0/1) of a ``joint_states_block``."""
    t0, view = unpack_block(msg, LEG_FIELDS)
    return block_times_ns(t0, view[:, 0]), view[:, 1:4], view[:, 4]


def pack_probe(stamp_ns: int, t: FloatArray, points: FloatArray, cov: FloatArray,
               status: NDArray[np.int8], frame_id: str) -> PointCloud2:
    """``probe/points_block`` of N samples.

    Parameters
    ----------
    stamp_ns : int, ns
        Header stamp; ``t`` is relative to it.
    t : (N,) float array, s
    points : (N, 3) float array, m
    cov : (N, 3, 3) float array, m^2
    status : (N,) int array
        Codes of ``STATUS_NAMES``.
    """
    n = len(t)
    data, block = new_block(n, len(PROBE_FIELDS))
    block[:, 0] = t
    block[:, 1:4] = points
    c = cov.reshape(n, 9)
    block[:, 4:7] = c[:, 0:3]
    block[:, 7:9] = c[:, 4:6]
    block[:, 9] = c[:, 8]
    block[:, 10] = status
    return block_message(stamp_ns, frame_id, PROBE_FIELDS, data)


def unpack_probe(msg: PointCloud2) -> tuple[Int64Array, FloatArray, FloatArray,
                                             NDArray[np.int8]]:
    """(stamps (N,) ns, points (N, 3) m, covariances (N, 3, 3) m^2, status (N,))."""
    t0, view = unpack_block(msg, PROBE_FIELDS)
    n = view.shape[0]
    cov = np.empty((n, 3, 3))
    cov[:, 0, 0] = view[:, 4]
    cov[:, 0, 1] = cov[:, 1, 0] = view[:, 5]
    cov[:, 0, 2] = cov[:, 2, 0] = view[:, 6]
    cov[:, 1, 1] = view[:, 7]
    cov[:, 1, 2] = cov[:, 2, 1] = view[:, 8]
    cov[:, 2, 2] = view[:, 9]
    return (block_times_ns(t0, view[:, 0]), np.array(view[:, 1:4]), cov,
            view[:, 10].astype(np.int8))
