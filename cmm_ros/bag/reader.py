"""Read session bags: topic listing, embedded configuration, numpy arrays of the data.

Complete files are read through their index and summary (``mcap.reader``); a file
without a valid footer (recorder killed, disk full) raises :class:`BagReadError`
unless ``recover=True``, in which case it is streamed record by record and every
complete chunk before the damage is used (``BagInfo.complete`` is then False and
``BagInfo.error`` says where reading stopped).

``JointState``, ``PointStamped`` and ``PoseWithCovarianceStamped`` payloads are
decoded in batches with numpy (:mod:`cmm_ros.wire.cdr`), not one Python object per message.

Hostile files: only regular files are opened (a FIFO or device is refused before any
blocking open); chunks are decompressed by :mod:`.scan`, not by ``mcap``, after checking their
declared uncompressed size against :class:`Limits` and with a decompressor bounded by
it (a chunk that inflates past what it declares is refused); every message is checked
against the message-size cap; CRCs are verified. With ``recover=True`` a bad chunk
(CRC, decompression, size) is skipped and reading goes on through the chunk index
(or the stream, for a file without summary); each skip is appended to ``skipped``.

The limits, the bounded chunk reading and the record stream live in :mod:`.scan`,
:func:`bag_info` in :mod:`.info`; both are re-exported here.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Schema

from ..core.arrays import FloatArray, Int64Array
from ..wire import LEG_NAMES, cdr
from .info import BagInfo, TopicInfo, bag_info
from .scan import (
    DEFAULT_LIMITS,
    BagReadError,
    Limits,
    _check_counts,
    _damaged,
    _has_index,
    _indexed_chunk,
    _is_complete,
    _open,
    _read_summary,
    _sorted_indexes,
    _split_records,
    _Stream,
)

__all__ = ['Limits', 'DEFAULT_LIMITS', 'BagReadError', 'TopicInfo', 'BagInfo', 'RawMessage',
           'JointStates', 'ProbePoints',
           'ProbePoses', 'bag_info', 'iter_messages', 'read_joint_states', 'read_probe_points',
           'read_probe_poses', 'LEG_NAMES']



@dataclass(frozen=True)
class RawMessage:
    """One message as stored: topic, type, times (ns) and the CDR bytes."""

    topic: str
    type: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


# ---------------------------------------------------------------- messages

def _norm_topics(topics: Sequence[str] | str | None) -> set[str] | None:
    if topics is None:
        return None
    if isinstance(topics, str):
        topics = [topics]
    return {t if t.startswith('/') else '/' + t for t in topics}


def _in_window(t: int, start_ns: int | None, end_ns: int | None) -> bool:
    """Whether log time ``t`` lies in [start_ns, end_ns) (None: unbounded)."""
    return (start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns)


def _raw(rec: Message, ch: Channel, schemas: dict[int, Schema]) -> RawMessage:
    sc = schemas.get(ch.schema_id)
    return RawMessage(ch.topic, sc.name if sc else '', rec.log_time, rec.publish_time,
                      rec.sequence, rec.data)


def _indexed_messages(p: Path, f: Any, summary: Any, wanted: set[str] | None,
                      start_ns: int | None, end_ns: int | None, recover: bool,
                      skipped: list[str], limits: Limits) -> Iterator[RawMessage]:
    """Messages of a complete file in log-time order, chunk by chunk through the index."""
    channels = dict(summary.channels)
    schemas = dict(summary.schemas)
    want_ids = None if wanted is None else {c for c, ch in channels.items() if ch.topic in wanted}
    indexes = _sorted_indexes(summary)
    heap: list[tuple[int, int, RawMessage]] = []
    order = 0
    for n, ci in enumerate(indexes, 1):
        if (end_ns is not None and ci.message_start_time >= end_ns) or (
                start_ns is not None and ci.message_end_time < start_ns):
            continue
        while heap and heap[0][0] < ci.message_start_time:
            yield heapq.heappop(heap)[2]
        recs = _indexed_chunk(p, f, ci, n, len(indexes), limits, recover, skipped,
                              lambda data: _split_records(data, limits))
        for rec in recs or ():
            if isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
                _check_counts(p, len(channels), len(schemas), limits)
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, rec)
                _check_counts(p, len(channels), len(schemas), limits)
            elif isinstance(rec, Message):
                if want_ids is not None and rec.channel_id not in want_ids:
                    continue
                ch = channels.get(rec.channel_id)
                if ch is None or not _in_window(rec.log_time, start_ns, end_ns):
                    continue
                order += 1
                heapq.heappush(heap, (rec.log_time, order, _raw(rec, ch, schemas)))
    while heap:
        yield heapq.heappop(heap)[2]


def _streamed_messages(f: Any, wanted: set[str] | None, start_ns: int | None,
                       end_ns: int | None, recover: bool, skipped: list[str], limits: Limits
                       ) -> Iterator[RawMessage]:
    """Messages in write order, record by record, stopping at the first damaged record."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in _Stream(f, limits, recover=recover, skipped=skipped).records():
        if isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None or (wanted is not None and ch.topic not in wanted):
                continue
            if _in_window(rec.log_time, start_ns, end_ns):
                yield _raw(rec, ch, schemas)
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec


def iter_messages(path: str | os.PathLike[str], topics: Sequence[str] | str | None = None, *,
                  recover: bool = False, start_ns: int | None = None,
                  end_ns: int | None = None, limits: Limits = DEFAULT_LIMITS,
                  skipped: list[str] | None = None) -> Iterator[RawMessage]:
    """Messages in log-time order (truncated file with ``recover``: file order).

    Parameters
    ----------
    topics : str or sequence of str, optional
        Only these topics (leading ``/`` optional).
    start_ns, end_ns : int, optional
        Log-time window [start, end).
    recover : bool
        Skip bad chunks (each appended to ``skipped``) and read a truncated file up to
        its damage; without it a bad chunk raises :class:`BagReadError`.
    limits : Limits
        Chunk and message size caps.
    skipped : list, optional
        Receives one line per skipped chunk.
    """
    wanted = _norm_topics(topics)
    skipped = skipped if skipped is not None else []
    p, f = _open(path)
    with f:
        summary = None
        complete = _is_complete(f)
        if complete:
            try:
                summary = _read_summary(p, f, limits)
            except BagReadError:
                if not recover:
                    raise
        if summary is not None and _has_index(summary):
            yield from _indexed_messages(p, f, summary, wanted, start_ns, end_ns, recover,
                                         skipped, limits)
            return
        if not (recover or (complete and summary is not None)):
            raise _damaged(p)
        # no usable index: stream the file in write order (a complete file without chunk
        # index is streamed without --recover)
        yield from _streamed_messages(f, wanted, start_ns, end_ns, recover, skipped, limits)


# ---------------------------------------------------------------- numpy readers

class _Rows:
    """``len()`` of a recorded topic: its number of messages (rows of ``stamp_ns``)."""

    stamp_ns: Int64Array

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass
class JointStates(_Rows):
    """Recorded leg readings.

    Attributes
    ----------
    stamp_ns : (N,) int64, ns   header stamps (sample times)
    log_time_ns : (N,) int64, ns   receive times
    publish_time_ns : (N,) int64, ns   send times
    position : (N, 3) float, m   in ``names`` order (NaN where a joint is missing)
    velocity : (N, 3) float, m/s   (NaN when not published)
    names : tuple of str
    """

    stamp_ns: Int64Array
    log_time_ns: Int64Array
    publish_time_ns: Int64Array
    position: FloatArray
    velocity: FloatArray
    names: tuple[str, ...]


@dataclass
class ProbePoints(_Rows):
    """Recorded probe points: ``stamp_ns`` (N,), ``log_time_ns`` (N,), ``point`` (N, 3) m."""

    stamp_ns: Int64Array
    log_time_ns: Int64Array
    point: FloatArray
    frame_ids: list[str]


@dataclass
class ProbePoses(_Rows):
    """Recorded poses: ``position`` (N, 3) m, ``orientation`` (N, 4) xyzw,
    ``covariance`` (N, 6, 6) (m^2 in the top-left block)."""

    stamp_ns: Int64Array
    log_time_ns: Int64Array
    position: FloatArray
    orientation: FloatArray
    covariance: FloatArray
    frame_ids: list[str]


def _collect(path: str | os.PathLike[str], topic: str, expected_type: str, recover: bool,
             limits: Limits = DEFAULT_LIMITS, skipped: list[str] | None = None
             ) -> tuple[list[bytes], Int64Array, Int64Array]:
    datas: list[bytes] = []
    logs: list[int] = []
    pubs: list[int] = []
    for m in iter_messages(path, topic, recover=recover, limits=limits, skipped=skipped):
        if m.type != expected_type:
            raise BagReadError(f'{path}: topic {m.topic} has type {m.type}, '
                               f'expected {expected_type}')
        datas.append(m.data)
        logs.append(m.log_time_ns)
        pubs.append(m.publish_time_ns)
    return datas, np.asarray(logs, dtype=np.int64), np.asarray(pubs, dtype=np.int64)


def _decode(path: Any, topic: str, datas: list[bytes], parse: Any, widths: dict[str, int],
            select: Any = None) -> cdr.Batch:
    try:
        return cdr.decode_batch(datas, parse, widths, select)
    except cdr.CdrError as exc:
        raise BagReadError(f'{path}: topic {topic}: {exc}') from exc


def read_joint_states(path: str | os.PathLike[str], topic: str = '/joint_states', *,
                      names: Sequence[str] = LEG_NAMES, recover: bool = False,
                      limits: Limits = DEFAULT_LIMITS, skipped: list[str] | None = None
                      ) -> JointStates:
    """Leg readings and stamps of a recorded ``sensor_msgs/JointState`` topic.

    Columns follow ``names`` (joints are matched by name, whatever order the publisher
    used); a missing joint gives NaN.
    """
    datas, logs, pubs = _collect(path, topic, 'sensor_msgs/msg/JointState', recover, limits,
                                 skipped)
    want = tuple(names)

    def select(lay: cdr.Layout, key: str) -> list[int | None]:
        return [lay.names.index(n) if n in lay.names else None for n in want]

    b = _decode(path, topic, datas, cdr.parse_joint_state,
                {'position': len(want), 'velocity': len(want)}, select)
    return JointStates(b.stamp_ns, logs, pubs, b.values['position'], b.values['velocity'], want)


def read_probe_points(path: str | os.PathLike[str], topic: str = '/probe/point', *,
                      recover: bool = False, limits: Limits = DEFAULT_LIMITS,
                      skipped: list[str] | None = None) -> ProbePoints:
    """Probe points of a recorded ``geometry_msgs/PointStamped`` topic."""
    datas, logs, _ = _collect(path, topic, 'geometry_msgs/msg/PointStamped', recover, limits,
                              skipped)
    b = _decode(path, topic, datas, cdr.parse_point_stamped, {'point': 3})
    return ProbePoints(b.stamp_ns, logs, b.values['point'], [b.frame_ids[t] for t in b.template])


def read_probe_poses(path: str | os.PathLike[str], topic: str = '/probe/pose', *,
                     recover: bool = False, limits: Limits = DEFAULT_LIMITS,
                     skipped: list[str] | None = None) -> ProbePoses:
    """Poses and covariances of a recorded ``PoseWithCovarianceStamped`` topic."""
    datas, logs, _ = _collect(path, topic, 'geometry_msgs/msg/PoseWithCovarianceStamped',
                              recover, limits, skipped)
    b = _decode(path, topic, datas, cdr.parse_pose_with_covariance_stamped,
                {'position': 3, 'orientation': 4, 'covariance': 36})
    n = len(datas)
    return ProbePoses(b.stamp_ns, logs, b.values['position'], b.values['orientation'],
                      b.values['covariance'].reshape(n, 6, 6),
                      [b.frame_ids[t] for t in b.template])
