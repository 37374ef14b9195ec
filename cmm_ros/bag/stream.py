"""Bags read chunk by chunk: decoded numpy batches of several topics in one pass.

:func:`cmm_ros.bag.reader.read_joint_states` and its siblings return whole topics
(memory grows with the bag, one pass over the file per topic). The tools that must run
on bags of any size (``cmm reprocess``, ``cmm calibrate BAG``) use this module instead:

* :func:`iter_batches` walks the file once (:func:`cmm_ros.bag.reader.iter_messages`,
  chunk by chunk through the index, CRC and size caps as there) and yields each wanted
  topic's messages decoded in batches of at most ``batch`` messages;
* :class:`StampMatcher` pairs two such streams by equal header stamp with a bounded
  look-ahead (:data:`MATCH_HORIZON_NS`, :data:`MATCH_PENDING_MAX`);
* :func:`iter_windows` hands out the samples of each time window (session dwells) as
  soon as the stream has passed the window, holding only the open windows.

Memory is bounded by constants, not by the bag: one decoded batch per topic
(:data:`BATCH` messages), the reader's chunk heap (chunks overlapping in log time,
each at most ``Limits.max_chunk_bytes`` uncompressed; the recorder writes 256 KiB),
and the pending rows of a matcher (at most :data:`MATCH_PENDING_MAX` per side).
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Schema
from numpy.typing import NDArray

from ..core.arrays import BoolArray, FloatArray, Int64Array
from ..wire import LEG_NAMES, cdr
from .reader import JointStates, ProbePoints, ProbePoses, _decode, iter_messages
from .scan import (
    DEFAULT_LIMITS,
    BagReadError,
    Limits,
    _BadChunk,
    _index_summary,
    _indexed_chunk,
    _open,
    _sorted_indexes,
)

__all__ = ['BATCH', 'MATCH_HORIZON_NS', 'MATCH_PENDING_MAX', 'TOPIC_TYPES', 'iter_batches',
           'StampMatcher', 'iter_windows', 'window_means_from_bag', 'dwell_means_from_bag']

#: Messages per decoded batch and topic (a JointState batch: ~4 MB of arrays + the CDR).
BATCH = 20_000
#: A row waits for its partner on the other stream until that stream's stamps are this
#: far past it (ns): the recorded probe point of a reading is logged within
#: milliseconds of it; 1 s of stamps is ~1 000 rows at 1 kHz.
MATCH_HORIZON_NS = 1_000_000_000
#: At most this many rows wait per side of a :class:`StampMatcher` (the oldest stamps
#: beyond it are counted unmatched): bounds the memory at high rates or when one
#: stream stops (~100 B per row).
MATCH_PENDING_MAX = 200_000

#: Decoded kinds: the ROS type each expects.
TOPIC_TYPES = {'joint_states': 'sensor_msgs/msg/JointState',
               'point': 'geometry_msgs/msg/PointStamped',
               'pose': 'geometry_msgs/msg/PoseWithCovarianceStamped'}

Batch = JointStates | ProbePoints | ProbePoses


def _decode_kind(path: Any, topic: str, kind: str, datas: list[bytes], logs: list[int],
                 pubs: list[int], names: Sequence[str]) -> Batch:
    """One batch of raw messages -> the reader's dataclass (the same decoding)."""
    lg = np.asarray(logs, dtype=np.int64)
    pb = np.asarray(pubs, dtype=np.int64)
    if kind == 'joint_states':
        want = tuple(names)

        def select(lay: cdr.Layout, key: str) -> list[int | None]:
            return [lay.names.index(n) if n in lay.names else None for n in want]

        b = _decode(path, topic, datas, cdr.parse_joint_state,
                    {'position': len(want), 'velocity': len(want)}, select)
        return JointStates(b.stamp_ns, lg, pb, b.values['position'], b.values['velocity'],
                           want)
    if kind == 'point':
        b = _decode(path, topic, datas, cdr.parse_point_stamped, {'point': 3})
        return ProbePoints(b.stamp_ns, lg, b.values['point'],
                           [b.frame_ids[t] for t in b.template])
    b = _decode(path, topic, datas, cdr.parse_pose_with_covariance_stamped,
                {'position': 3, 'orientation': 4, 'covariance': 36})
    return ProbePoses(b.stamp_ns, lg, b.values['position'], b.values['orientation'],
                      b.values['covariance'].reshape(len(datas), 6, 6),
                      [b.frame_ids[t] for t in b.template])


_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05
_RECORD = struct.Struct('<BQ')
_MESSAGE = struct.Struct('<HIQQ')           # channel id, sequence, log time, publish time


def _split_chunk(data: bytes, limits: Limits, schemas: dict[int, Any],
                 channels: dict[int, Any], want: set[str] | None
                 ) -> tuple[list[str], list[int], list[int], list[bytes]]:
    """The messages of a decompressed chunk: topics, log times, publish times, payloads.

    What :func:`cmm_ros.bag.scan._split_records` yields, without a Python object per
    record (Schema/Channel records update ``schemas``/``channels``); malformed records
    and oversized messages raise ``_BadChunk`` with the reader's texts.
    """
    topics: list[str] = []
    logs: list[int] = []
    pubs: list[int] = []
    datas: list[bytes] = []
    pos, n = 0, len(data)
    unpack_rec, unpack_msg = _RECORD.unpack_from, _MESSAGE.unpack_from
    cap = limits.max_message_bytes
    try:
        while pos < n:
            if pos + 9 > n:
                raise ValueError(f'record header at byte {pos} runs past the chunk')
            op, length = unpack_rec(data, pos)
            body, end = pos + 9, pos + 9 + length
            if end > n:
                raise ValueError(f'record at byte {pos} runs past the chunk')
            if op == _OP_MESSAGE:
                if length < 22:
                    raise ValueError(f'message record at byte {pos} is {length} bytes')
                cid, _seq, log, pub = unpack_msg(data, body)
                if length - 22 > cap:
                    raise _BadChunk(f'is refused: holds a message of {length - 22} bytes on '
                                    f'channel {cid}, over the limit of {cap} '
                                    '(--max-message-mib)')
                ch = channels.get(cid)
                if ch is not None and (want is None or ch.topic in want):
                    topics.append(ch.topic)
                    logs.append(log)
                    pubs.append(pub)
                    datas.append(data[body + 22:end])
            elif op == _OP_SCHEMA:
                sc = Schema.read(ReadDataStream(io.BytesIO(data[body:end])))
                schemas.setdefault(sc.id, sc)
            elif op == _OP_CHANNEL:
                ch = Channel.read(ReadDataStream(io.BytesIO(data[body:end])))
                channels.setdefault(ch.id, ch)
            pos = end
    except _BadChunk:
        raise
    except Exception as exc:
        raise _BadChunk(f'is corrupt: malformed records ({type(exc).__name__}: {exc})'
                        ) from None
    return topics, logs, pubs, datas


_Msgs = tuple[list[str], list[int], list[int], list[bytes]]
_MsgsTyped = tuple[list[str], list[int], list[int], list[bytes], dict[str, str]]


def _take(cols: _Msgs, idx: list[int]) -> _Msgs:
    return ([cols[0][i] for i in idx], [cols[1][i] for i in idx], [cols[2][i] for i in idx],
            [cols[3][i] for i in idx])


def _fast_messages(path: Any, want: set[str], recover: bool, limits: Limits,
                   skipped: list[str]) -> Iterator[_MsgsTyped]:
    """Messages of an indexed, complete bag in log-time order, a list per chunk.

    The order and checks of :func:`cmm_ros.bag.reader.iter_messages` on such a file
    (chunks by the index, bounded decompression, CRC, size caps; messages held back
    while a later chunk may still hold earlier log times, as its heap does), at a
    fraction of the per-message cost. Yields ``(topics, logs, pubs, datas, types)``.
    Raises ``LookupError`` before yielding anything when the file needs the general
    reader (truncated, no summary or no chunk index).
    """
    p, f = _open(path)
    with f:
        summary = _index_summary(p, f)
        if summary is None:
            raise LookupError('truncated, no summary or no chunk index')
        channels: dict[int, Any] = dict(summary.channels)
        schemas: dict[int, Any] = dict(summary.schemas)
        indexes = _sorted_indexes(summary)
        held: _Msgs = ([], [], [], [])

        def types() -> dict[str, str]:
            out = {}
            for ch in channels.values():
                sc = schemas.get(ch.schema_id)
                out[ch.topic] = sc.name if sc else ''
            return out

        def release(before: int | None) -> _Msgs | None:
            """Held messages with log time < ``before`` (all: None), in (log, arrival)
            order; the others stay held."""
            nonlocal held
            if not held[1]:
                return None
            lg = np.asarray(held[1], dtype=np.uint64)
            order = np.argsort(lg, kind='stable')
            if before is not None:
                order = order[lg[order] < before]
            if order.size == 0:
                return None
            if order.size == lg.size and np.all(order[1:] > order[:-1]):
                out, held = held, ([], [], [], [])
                return out
            keep = np.ones(lg.size, dtype=bool)
            keep[order] = False
            out = _take(held, order.tolist())
            held = _take(held, np.flatnonzero(keep).tolist())
            return out

        for n, ci in enumerate(indexes, 1):
            ready = release(ci.message_start_time)
            if ready is not None:
                yield (*ready, types())
            got = _indexed_chunk(p, f, ci, n, len(indexes), limits, recover, skipped,
                                 lambda data: _split_chunk(data, limits, schemas, channels,
                                                           want))
            if got is None:
                continue
            held[0].extend(got[0])
            held[1].extend(got[1])
            held[2].extend(got[2])
            held[3].extend(got[3])
        ready = release(None)
        if ready is not None:
            yield (*ready, types())


def _general_messages(path: Any, want: set[str], recover: bool, limits: Limits,
                      skipped: list[str]) -> Iterator[_MsgsTyped]:
    """:func:`_fast_messages`'s shape from :func:`iter_messages` (any readable file)."""
    topics: list[str] = []
    logs: list[int] = []
    pubs: list[int] = []
    datas: list[bytes] = []
    kinds: dict[str, str] = {}
    for m in iter_messages(path, sorted(want), recover=recover, limits=limits,
                           skipped=skipped):
        kinds[m.topic] = m.type
        topics.append(m.topic)
        logs.append(m.log_time_ns)
        pubs.append(m.publish_time_ns)
        datas.append(m.data)
        if len(datas) >= BATCH:
            yield topics, logs, pubs, datas, dict(kinds)
            topics, logs, pubs, datas = [], [], [], []
    if datas:
        yield topics, logs, pubs, datas, dict(kinds)


def _messages(path: Any, want: set[str], recover: bool, limits: Limits, skipped: list[str]
              ) -> Iterator[_MsgsTyped]:
    fast = _fast_messages(path, want, recover, limits, skipped)
    try:
        first = next(fast)
    except StopIteration:
        return
    except LookupError:
        yield from _general_messages(path, want, recover, limits, skipped)
        return
    yield first
    yield from fast


def iter_batches(path: str | os.PathLike[str], topics: Mapping[str, str], *,
                 batch: int = BATCH, recover: bool = False, limits: Limits = DEFAULT_LIMITS,
                 skipped: list[str] | None = None, names: Sequence[str] = LEG_NAMES,
                 on_messages: Callable[[int], Any] | None = None
                 ) -> Iterator[tuple[str, Batch]]:
    """Decoded batches of several topics, one pass over the bag, in log-time order.

    Parameters
    ----------
    topics : mapping topic -> kind
        Kinds: ``'joint_states'`` (-> :class:`~cmm_ros.bag.reader.JointStates`, columns
        in ``names`` order), ``'point'`` (-> ``ProbePoints``), ``'pose'``
        (-> ``ProbePoses``).
    batch : int
        Largest batch per topic (messages); a topic's batch is yielded when full, the
        rest at the end. Batches of one topic come in log-time order.
    on_messages : callable, optional
        Called with the number of messages read since the last call (progress bars),
        once per yielded batch.

    Raises
    ------
    BagReadError
        A message whose type is not its kind's (:data:`TOPIC_TYPES`), undecodable CDR,
        and whatever :func:`cmm_ros.bag.reader.iter_messages` raises.
    """
    if batch < 1:
        raise ValueError(f'batch must be >= 1, got {batch!r}')
    for kind in topics.values():
        if kind not in TOPIC_TYPES:
            raise ValueError(f'unknown kind {kind!r} (one of {sorted(TOPIC_TYPES)})')
    norm = {(t if t.startswith('/') else '/' + t): k for t, k in topics.items()}
    pending: dict[str, tuple[list[bytes], list[int], list[int]]] = {
        t: ([], [], []) for t in norm}
    read = 0

    def flush(topic: str) -> tuple[str, Batch]:
        nonlocal read
        datas, logs, pubs = pending[topic]
        out = _decode_kind(path, topic, norm[topic], datas, logs, pubs, names)
        pending[topic] = ([], [], [])
        if on_messages is not None:
            on_messages(read)
        read = 0
        return topic, out

    skipped = skipped if skipped is not None else []
    for topics_, logs_, pubs_, datas_, types in _messages(path, set(norm), recover, limits,
                                                          skipped):
        for topic, log, pub, data in zip(topics_, logs_, pubs_, datas_, strict=True):
            kind = norm[topic]
            if types.get(topic) != TOPIC_TYPES[kind]:
                raise BagReadError(f'{path}: topic {topic} has type {types.get(topic)}, '
                                   f'expected {TOPIC_TYPES[kind]}')
            datas, logs, pubs = pending[topic]
            datas.append(data)
            logs.append(log)
            pubs.append(pub)
            read += 1
            if len(datas) >= batch:
                yield flush(topic)
    for t in norm:
        if pending[t][0]:
            yield flush(t)


class StampMatcher:
    """Pair the rows of two stamped streams on equal stamps, holding a bounded backlog.

    Rows are added in batches (``add('a' | 'b', stamps, index, **arrays)``); each call
    returns the pairs found so far. A row still unpaired when the other side's largest
    stamp is more than ``horizon_ns`` past it, or pushed out by more than ``pending_max``
    waiting rows (oldest stamps first), or left at :meth:`finish`, is counted in
    ``only_a`` / ``only_b``. Between two complete streams with unique stamps whose
    partners are logged within ``horizon_ns`` of each other this is the same pairing as
    :func:`numpy.intersect1d` over the whole streams; with duplicate stamps the first
    waiting row of each stamp pairs.
    """

    def __init__(self, horizon_ns: int = MATCH_HORIZON_NS,
                 pending_max: int = MATCH_PENDING_MAX) -> None:
        self.horizon_ns = int(horizon_ns)
        self.pending_max = int(pending_max)
        self.only = {'a': 0, 'b': 0}
        self._rows: dict[str, dict[str, NDArray[Any]] | None] = {'a': None, 'b': None}
        self._max_stamp: dict[str, int | None] = {'a': None, 'b': None}

    @property
    def only_a(self) -> int:
        return self.only['a']

    @property
    def only_b(self) -> int:
        return self.only['b']

    def pending(self, side: str) -> int:
        rows = self._rows[side]
        return 0 if rows is None else int(rows['stamp'].size)

    def add(self, side: str, stamps: Any, **arrays: Any
            ) -> tuple[dict[str, NDArray[Any]], dict[str, NDArray[Any]]]:
        """Add rows to side ``'a'`` or ``'b'``; returns the newly paired rows of both sides
        (dicts of arrays, ``'stamp'`` included, row ``i`` of one pairs row ``i`` of the
        other, sorted by stamp)."""
        st = np.asarray(stamps, dtype=np.int64).reshape(-1)
        new = {'stamp': st, **{k: np.asarray(v) for k, v in arrays.items()}}
        old = self._rows[side]
        self._rows[side] = new if old is None else {
            k: np.concatenate([old[k], new[k]]) for k in new}
        if st.size:
            top = int(st.max())
            cur = self._max_stamp[side]
            self._max_stamp[side] = top if cur is None else max(cur, top)
        pa, pb = self._pair()
        for s in ('a', 'b'):
            self._evict(s)
        return pa, pb

    def finish(self) -> None:
        """Count every row still waiting as unpaired."""
        for s in ('a', 'b'):
            self.only[s] += self.pending(s)
            self._rows[s] = None

    def _pair(self) -> tuple[dict[str, NDArray[Any]], dict[str, NDArray[Any]]]:
        a, b = self._rows['a'], self._rows['b']
        if a is None or b is None:
            empty: dict[str, NDArray[Any]] = {}
            return empty, empty
        _, ia, ib = np.intersect1d(a['stamp'], b['stamp'], return_indices=True)
        pa = {k: v[ia] for k, v in a.items()}
        pb = {k: v[ib] for k, v in b.items()}
        for side, rows, idx in (('a', a, ia), ('b', b, ib)):
            keep = np.ones(rows['stamp'].size, dtype=bool)
            keep[idx] = False
            self._rows[side] = {k: v[keep] for k, v in rows.items()}
        return pa, pb

    def _evict(self, side: str) -> None:
        rows = self._rows[side]
        if rows is None or rows['stamp'].size == 0:
            return
        other = self._max_stamp['b' if side == 'a' else 'a']
        drop = np.zeros(rows['stamp'].size, dtype=bool)
        if other is not None:
            drop |= rows['stamp'] < other - self.horizon_ns
        extra = int(np.count_nonzero(~drop)) - self.pending_max
        if extra > 0:
            alive = np.flatnonzero(~drop)
            oldest = alive[np.argsort(rows['stamp'][alive], kind='stable')[:extra]]
            drop[oldest] = True
        if drop.any():
            self.only[side] += int(np.count_nonzero(drop))
            self._rows[side] = {k: v[~drop] for k, v in rows.items()}


def iter_windows(batches: Iterator[tuple[NDArray[Any], FloatArray]],
                 windows: Any, *, horizon: float = MATCH_HORIZON_NS, end: str = 'closed'
                 ) -> Iterator[tuple[int, NDArray[Any], FloatArray]]:
    """The samples of each window, handed out once the stream has passed it.

    Parameters
    ----------
    batches : iterator of (t (n,), x (n, 3) float)
        A sample stream in batches (e.g. ``/joint_states`` stamps in ns, or log times
        in s), roughly in ``t`` order.
    windows : (W, 2) array, the unit and dtype of ``t``
        Windows ``[lo, hi]`` (``end='closed'``) or ``[lo, hi)`` (``end='open'``; ``hi``
        may be ``inf`` for "to the end").
    horizon : float, the unit of ``t``
        A window is complete once a sample with ``t > hi + horizon`` was seen (or at
        the end of the stream); later samples in it are not used.

    Yields
    ------
    (k, t, x)
        Window index, its samples' times and values, in stream order; every window
        exactly once (possibly with no samples), in the order they complete. Only the
        samples of windows still open are held.
    """
    if end not in ('closed', 'open'):
        raise ValueError(f"end must be 'closed' or 'open', got {end!r}")
    w = np.asarray(windows).reshape(-1, 2)
    lo, hi = w[:, 0], w[:, 1]
    order = np.argsort(hi, kind='stable')            # completion order
    held: dict[int, list[tuple[NDArray[Any], FloatArray]]] = {}
    done = np.zeros(w.shape[0], dtype=bool)
    nxt = 0                                           # next window (in `order`) to complete
    by_lo = np.argsort(lo, kind='stable')
    lo_sorted = lo[by_lo]

    def emit(k: int) -> tuple[int, NDArray[Any], FloatArray]:
        parts = held.pop(k, [])
        done[k] = True
        if not parts:
            return k, np.zeros(0, dtype=w.dtype), np.zeros((0, 3))
        return k, np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    top: Any = None
    for t, x in batches:
        t = np.asarray(t)
        if t.size == 0:
            continue
        t_min, t_max = t.min(), t.max()
        # windows that may hold samples of this batch: lo <= t_max and hi >= t_min
        cand = by_lo[:np.searchsorted(lo_sorted, t_max, side='right')]
        cand = cand[(hi[cand] >= t_min) & ~done[cand]]
        for k in cand.tolist():
            sel = (t >= lo[k]) & ((t <= hi[k]) if end == 'closed' else (t < hi[k]))
            if sel.any():
                held.setdefault(k, []).append((t[sel], np.asarray(x)[sel]))
        top = t_max if top is None else max(top, t_max)
        while nxt < order.size and hi[order[nxt]] < top - horizon:
            k = int(order[nxt])
            nxt += 1
            if not done[k]:
                yield emit(k)
    for k in order[nxt:].tolist():
        if not done[k]:
            yield emit(k)


def _joint_stream(path: Any, topic: str, clock: str, recover: bool, limits: Limits,
                  on_messages: Callable[[int], Any] | None, counter: list[int]
                  ) -> Iterator[tuple[NDArray[Any], FloatArray]]:
    for _, b in iter_batches(path, {topic: 'joint_states'}, recover=recover, limits=limits,
                             on_messages=on_messages):
        assert isinstance(b, JointStates)
        counter[0] += len(b)
        yield (b.stamp_ns if clock == 'stamp'
               else np.asarray(b.log_time_ns) * 1e-9), b.position


def window_means_from_bag(path: str | os.PathLike[str], windows_ns: Any, *,
                          topic: str = '/joint_states', min_samples: int = 10,
                          recover: bool = False, limits: Limits = DEFAULT_LIMITS,
                          on_messages: Callable[[int], Any] | None = None
                          ) -> tuple[FloatArray, FloatArray,
                                     Int64Array, int]:
    """:func:`cmm_ros.core.calibration.fit.window_means` of a bag's readings, streamed.

    The same figures as reading the whole topic and calling ``window_means`` (each
    window's samples, sorted by stamp the same way, go through it), holding only the
    samples of the windows still open (samples stamped more than
    :data:`MATCH_HORIZON_NS` after the end of their window in the stream are not used).

    Returns
    -------
    means, sigma : (W, 3) float, m
    counts : (W,) int
    n_samples : int
        Readings on ``topic``.
    """
    from ..core.calibration.probing_data import window_means
    w = np.asarray(windows_ns, dtype=np.int64).reshape(-1, 2)
    means = np.full((w.shape[0], 3), np.nan)
    sigma = np.full((w.shape[0], 3), np.nan)
    counts = np.zeros(w.shape[0], dtype=np.int64)
    n = [0]
    for k, t, x in iter_windows(_joint_stream(path, topic, 'stamp', recover, limits,
                                              on_messages, n), w):
        m, s, c = window_means(t, x, w[k:k + 1], min_samples=min_samples)
        means[k], sigma[k], counts[k] = m[0], s[0], c[0]
    return means, sigma, counts, n[0]


def dwell_means_from_bag(path: str | os.PathLike[str], target_log_ns: Any, *,
                         topic: str = '/joint_states', recover: bool = False,
                         limits: Limits = DEFAULT_LIMITS,
                         on_messages: Callable[[int], Any] | None = None, **kwargs: Any
                         ) -> tuple[FloatArray, FloatArray,
                                    BoolArray, int]:
    """:func:`cmm_ros.core.calibration.fit.dwell_means` on receive times, streamed.

    Windows run from each target's receive time to the next one's (in seconds, as the
    whole-topic call computes them); each window's readings go through ``dwell_means``
    alone, so the figures are the same, holding only the open window's samples.
    ``kwargs``: ``settle_tolerance``, ``min_samples``.

    Returns
    -------
    means, sigma : (K, 3) float, m
    ok : (K,) bool
    n_samples : int
    """
    from ..core.calibration.probing_data import dwell_means
    tk = np.asarray(target_log_ns) * 1e-9
    ends = np.append(tk[1:], np.inf)
    means = np.full((tk.size, 3), np.nan)
    sigma = np.full((tk.size, 3), np.nan)
    ok = np.zeros(tk.size, dtype=bool)
    n = [0]
    for k, t, x in iter_windows(_joint_stream(path, topic, 'log', recover, limits,
                                              on_messages, n),
                                np.stack([tk, ends], axis=1), horizon=0.0, end='open'):
        if t.size:
            m, s, good = dwell_means(t, x, tk[k:k + 1], **kwargs)
            means[k], sigma[k], ok[k] = m[0], s[0], good[0]
    return means, sigma, ok, n[0]
