"""Messages lost between a publisher and a subscription, from publication sequence numbers.

Every RTPS writer numbers its samples 1, 2, 3...; rclpy hands the number to a
subscription callback that takes a second argument (the message info dict,
``publication_sequence_number``). A jump from n to n + k + 1 means k samples of that
publisher never reached the callback: overwritten in the publisher's KEEP_LAST history
before they were acknowledged, dropped from the subscription's full queue, or never
sent to a stopped (SIGSTOP) process. That is exactly the loss a subscriber cannot see
in the data, so every subscription that must not lose silently counts it here.

rclpy's message info (Jazzy, rclpy 7.1.6) carries no publisher GID, so the messages
of several publishers on one topic are told apart by continuity: a message whose
number continues a known stream (n + 1) belongs to it; otherwise the topic's
publishers are looked up (``get_publishers_info_by_topic``, only on such a jump): a
publisher GID not seen before starts a new stream (its first number is not a loss:
what it sent before matching was never meant for this subscription); else the jump is
a loss of the stream with the highest number below it. With one publisher per topic
(the stack's case) the count is exact; with several publishers whose numbers are
close, a loss may be attributed to the wrong one (the total stays right unless a
stream dies and another takes its place between two lookups).
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from typing import Any

__all__ = ['SequenceGaps', 'StampGrid', 'sequence_number', 'publisher_gids']

#: rmw's RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED (UINT64_MAX) and anything above int64.
_UNSUPPORTED = 2 ** 63


def sequence_number(info: Any) -> int | None:
    """``publication_sequence_number`` of an rclpy message info dict (None if absent)."""
    if not isinstance(info, dict):
        return None
    seq = info.get('publication_sequence_number')
    if not isinstance(seq, int) or seq <= 0 or seq >= _UNSUPPORTED:
        return None
    return seq


def publisher_gids(node: Any, topic: str) -> Callable[[], Collection[Any]]:
    """Callable returning the GIDs of the current publishers of ``topic`` (graph lookup)."""
    def gids() -> Collection[Any]:
        return {bytes(i.endpoint_gid) for i in node.get_publishers_info_by_topic(topic)}
    return gids


class SequenceGaps:
    """Counts the messages missing from the publishers' sequences on one subscription.

    Parameters
    ----------
    publishers : callable () -> collection, optional
        The current publishers' GIDs (see :func:`publisher_gids`); called only when a
        number does not continue a known stream. Without it every stream is one publisher.
    max_streams : int
        Streams remembered (the least recently continued one is forgotten first).

    Attributes
    ----------
    lost : int
        Messages missing so far (sum of the jumps).
    received : int
        Messages with a usable sequence number.
    gaps : int
        Number of jumps.
    largest : int
        Largest single jump, messages.
    unsupported : int
        Messages without a number (taken by an executor without the message info, or
        another rmw): each fills one place of the next jump.
    before_first : int
        Messages the publishers had sent before the first one this subscription
        received (sum over streams of first number - 1). Not a loss of the link: for a
        recorder started after its publishers it is the part of the stream that came
        before the recording; for a publisher (re)started while recording it is what
        went out before the recorder matched it. Either way the stream does not begin
        at its first message, and this says by how much.
    """

    def __init__(self, publishers: Callable[[], Collection[Any]] | None = None,
                 max_streams: int = 32):
        self._publishers = publishers
        self._max = int(max_streams)
        self._last: dict[int, int] = {}          # stream id -> last number
        self._next: dict[int, list[int]] = {}    # expected number -> stream ids
        self._used: dict[int, int] = {}          # stream id -> update counter (recency)
        self._ids = 0
        self._tick = 0
        self._known: set[Any] = set()
        self.lost = 0
        self.received = 0
        self.gaps = 0
        self.largest = 0
        self.unsupported = 0
        self.before_first = 0
        self._pending = 0                   # messages without a number since the last one

    @property
    def streams(self) -> int:
        """Publishers (streams) seen and remembered."""
        return len(self._last)

    def update(self, info: Any) -> int:
        """Account one received message (rclpy message info); returns the loss before it."""
        seq = sequence_number(info)
        if seq is None:
            self.unsupported += 1
            self._pending += 1
            return 0
        return self.update_seq(seq)

    def update_seq(self, seq: int) -> int:
        """Account one message with publication sequence number ``seq`` (>= 1)."""
        self.received += 1
        self._tick += 1
        sid = self._take_next(seq)
        if sid is not None:                 # the common case: n + 1 of a known stream
            self._set(sid, seq)
            return 0
        # messages received without a number (taken by an executor that does not hand
        # out the message info) fill the places just before this one
        for k in range(1, min(self._pending, 64) + 1):
            sid = self._take_next(seq - k)
            if sid is not None:
                self._pending -= k
                self._set(sid, seq)
                return 0
        first = not self._last
        if self._publishers is not None:
            try:
                gids = set(self._publishers())
            except Exception:  # noqa: BLE001 - a graph lookup failing must not lose data
                gids = set(self._known)
            fresh = gids - self._known
            self._known = gids
            # a publisher not seen before, or more publishers than streams: a new stream
            # (its first number is no loss: what it sent before matching was not for us)
            if not first and (fresh or len(self._last) < len(gids)):
                self._new(seq, keep=max(len(gids), 1))
                return 0
        if first:
            self._new(seq, keep=self._max)
            return 0
        below = [(last, s) for s, last in self._last.items() if last < seq]
        if not below:                      # restarted publisher (numbers from 1 again)
            self._new(seq, keep=self._max)
            return 0
        last, sid = max(below)
        missing = max(0, seq - last - 1 - self._pending)
        self._pending = 0
        self._drop_next(last + 1, sid)
        self._set(sid, seq)
        self.lost += missing
        self.gaps += 1
        self.largest = max(self.largest, missing)
        return missing

    def _take_next(self, seq: int) -> int | None:
        sids = self._next.get(seq)
        if not sids:
            return None
        sid = sids.pop()
        if not sids:
            del self._next[seq]
        return sid

    def _drop_next(self, seq: int, sid: int) -> None:
        sids = self._next.get(seq)
        if sids and sid in sids:
            sids.remove(sid)
            if not sids:
                del self._next[seq]

    def _set(self, sid: int, seq: int) -> None:
        self._last[sid] = seq
        self._next.setdefault(seq + 1, []).append(sid)
        self._used[sid] = self._tick

    def _new(self, seq: int, keep: int) -> None:
        self._pending = 0
        self.before_first += seq - 1
        self._ids += 1
        self._set(self._ids, seq)
        keep = max(1, min(keep, self._max))
        while len(self._last) > keep:       # forget the least recently continued stream
            old = min((u, s) for s, u in self._used.items() if s != self._ids)[1]
            self._drop_next(self._last.pop(old) + 1, old)
            del self._used[old]

    def summary(self) -> dict[str, int]:
        """Counters as a dict (for diagnostics and the bag's metadata)."""
        return {'lost': self.lost, 'gaps': self.gaps, 'largest_gap': self.largest,
                'received': self.received, 'publishers': self.streams,
                'unnumbered': self.unsupported, 'before_first': self.before_first}


class StampGrid:
    """Samples missing from a stream stamped on a fixed grid (the driver's t_k = t_0 + k/rate).

    Used where the message info is not available (``kinematics_node`` runs on the
    EventsExecutor): a step of k periods between consecutive received stamps means
    k - 1 samples missing. The period is ``1 / rate_hz`` when given, else learned as the
    smallest positive step of the first ``learn`` steps (the steps seen while learning
    are counted once it is known). A step that is not a whole number of periods (within
    a quarter period) is counted as ``off_grid`` and not as a loss: the stream is not on
    a grid (hand-made stamps), so no loss is claimed.

    Parameters
    ----------
    rate_hz : float, Hz
        The driver's rate; 0 = learn the period.
    learn : int
        Steps used to learn the period.
    """

    def __init__(self, rate_hz: float = 0.0, learn: int = 16):
        self.period_ns = 1e9 / rate_hz if rate_hz > 0 else 0.0
        self._learn = int(learn)
        self._steps: list[int] = []
        self._last: int | None = None
        #: Samples missing so far, jumps, largest jump, steps off the grid.
        self.missing = 0
        self.gaps = 0
        self.largest = 0
        self.off_grid = 0

    def update(self, first_ns: int, last_ns: int | None = None, n: int = 1) -> int:
        """Account ``n`` consecutive samples stamped ``first_ns`` .. ``last_ns`` (ns).

        Returns the samples missing before them. Stamps not after the last one are
        ignored (the caller refuses them).
        """
        last_ns = first_ns if last_ns is None else last_ns
        if not self.period_ns and n > 1 and last_ns > first_ns:
            self.period_ns = (last_ns - first_ns) / (n - 1)   # a block is contiguous
            self._flush()
        prev, missing = self._last, 0
        if prev is not None and first_ns > prev:
            step = first_ns - prev
            if self.period_ns:
                missing = self._count(step)
            else:
                self._steps.append(step)
                if len(self._steps) >= self._learn:
                    self.period_ns = float(min(self._steps))
                    self._flush()
        if prev is None or last_ns > prev:
            self._last = last_ns
        return missing

    def _flush(self) -> None:
        steps, self._steps = self._steps, []
        for s in steps:
            self._count(s)

    def _count(self, step: int) -> int:
        k = round(step / self.period_ns)
        if k < 1 or abs(step - k * self.period_ns) > 0.25 * self.period_ns:
            self.off_grid += 1
            return 0
        if k > 1:
            self.missing += k - 1
            self.gaps += 1
            self.largest = max(self.largest, k - 1)
        return k - 1
