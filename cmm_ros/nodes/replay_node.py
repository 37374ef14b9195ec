"""Bag replay: republish a bag's topics raw, with their recorded timing and QoS.

``BagReplay`` is a ``Node``; playback runs in its own thread (so it never blocks the
executor the node is spun in, and the timing does not depend on the executor's
latency). Message ``i`` is published at ``t0_wall + (logTime_i - t0_bag) / rate``,
where ``t0_bag`` is the bag's first log time plus ``start_offset``. Each topic is
offered with the QoS its publishers offered when it was recorded
(:func:`cmm_ros.bag.qos.replay_profile`). With ``clock=True`` the bag time is also
published on ``/clock`` (rosgraph_msgs/Clock) at ``clock_rate_hz`` and before every
message, so nodes with ``use_sim_time`` follow the bag.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile

from ..bag.qos import replay_profile
from ..bag.reader import BagReadError, bag_info, iter_messages
from .recorder_node import message_class

__all__ = ['BagReplay', 'main']


class BagReplay(Node):
    """Replay an MCAP bag.

    Parameters
    ----------
    path : path
        The bag.
    topics : sequence of str, optional
        Only these topics (default all).
    rate : float
        Playback speed factor (> 0; 2.0 = twice as fast).
    start_offset : float, s
        Skip this much of the bag's beginning.
    loop : bool
        Start over at the end.
    clock : bool
        Publish ``/clock``.
    clock_rate_hz : float
    autostart : bool
        Start playing at construction (else call :meth:`play`).
    remap : dict, optional
        Recorded topic -> topic to publish on.
    recover : bool
        Accept a truncated or damaged bag and play what precedes the damage (in file
        order); without it such a bag raises :class:`~cmm_ros.bag.reader.BagReadError`.

    Attributes
    ----------
    error : str or None
        Why playback stopped early (e.g. a corrupt chunk), else None.
    """

    def __init__(self, path: str | Path, topics: Sequence[str] | None = None, *,
                 rate: float = 1.0, start_offset: float = 0.0, loop: bool = False,
                 clock: bool = False, clock_rate_hz: float = 100.0, autostart: bool = True,
                 remap: dict[str, str] | None = None, node_name: str = 'bag_replay',
                 recover: bool = False, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        if not (rate > 0 and rate < 1e6):
            raise ValueError(f'rate must be > 0, got {rate!r}')
        if not start_offset >= 0:
            raise ValueError(f'start_offset must be >= 0 s, got {start_offset!r}')
        if not clock_rate_hz > 0:
            raise ValueError(f'clock_rate_hz must be > 0, got {clock_rate_hz!r}')
        self.path = Path(path)
        self.recover = bool(recover)
        self.error: str | None = None
        self.info = bag_info(self.path, recover=self.recover)
        wanted = None if topics is None else {t if t.startswith('/') else '/' + t
                                              for t in topics}
        if wanted is not None:
            missing = wanted - set(self.info.topics)
            if missing:
                raise ValueError(f'{self.path} has no topic(s) {sorted(missing)}; it has '
                                 f'{sorted(self.info.topics)}')
        self.topics = sorted(wanted if wanted is not None else self.info.topics)
        remap = remap or {}
        self._pubs: dict[str, Any] = {}
        self.qos: dict[str, QoSProfile] = {}
        #: Topics left out because their message package is not installed (e.g.
        #: /tf_static: no tf2_msgs wheel on PyPI); only when no topic list was given.
        self.skipped: dict[str, str] = {}
        for t in list(self.topics):
            ti = self.info.topics[t]
            try:
                cls = message_class(ti.type)
            except ValueError:
                if wanted is not None:
                    raise
                self.skipped[t] = ti.type
                self.topics.remove(t)
                self.get_logger().warn(f'not replaying {t}: {ti.type} is not installed')
                continue
            self.qos[t] = replay_profile(ti.offered_qos_profiles)
            self._pubs[t] = self.create_publisher(cls, remap.get(t, t), self.qos[t])
        self._clock_pub = None
        if clock:
            from rosgraph_msgs.msg import Clock
            self._clock_cls = Clock
            self._clock_pub = self.create_publisher(Clock, '/clock', 10)
        self._clock_period = 1.0 / clock_rate_hz
        self._last_clock = -1
        self.rate = float(rate)
        self.start_ns = self.info.start_ns + int(round(start_offset * 1e9))
        self.loop = loop
        self.published = dict.fromkeys(self.topics, 0)
        #: Log time (ns) of the last message published (for progress reports).
        self.position_ns = self.start_ns
        self.loops_done = 0
        self._stop = threading.Event()
        self.finished = threading.Event()
        self._thread: threading.Thread | None = None
        if autostart:
            self.play()

    def play(self) -> None:
        """Start the playback thread (no-op if already playing)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name='bag_replay', daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop playback and wait for the thread (bounded)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _publish_clock(self, bag_ns: int) -> None:
        """Publish the bag time, never going backwards (a late message does not rewind)."""
        if self._clock_pub is not None and bag_ns > self._last_clock:
            self._last_clock = bag_ns
            msg = self._clock_cls()
            msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
            self._clock_pub.publish(msg)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._play_once()
                if not self.loop or self._stop.is_set():
                    break
                self.loops_done += 1
        except Exception as exc:  # keep the error visible: the thread has no caller
            self.error = f'{type(exc).__name__}: {exc}'
            if self.context.ok():
                self.get_logger().error(f'replay failed: {self.error}')
        finally:
            self.finished.set()

    def _play_once(self) -> None:
        t0_wall: float | None = None
        next_clock = time.monotonic()
        self._last_clock = -1
        for m in iter_messages(self.path, self.topics, start_ns=self.start_ns,
                               recover=self.recover):
            if t0_wall is None:  # after opening/decompressing: the first message is on time
                t0_wall = time.monotonic() - (m.log_time_ns - self.start_ns) * 1e-9 / self.rate
            due = t0_wall + (m.log_time_ns - self.start_ns) * 1e-9 / self.rate
            while True:
                now = time.monotonic()
                if self._clock_pub is not None and now >= next_clock:
                    self._publish_clock(min(m.log_time_ns, self.start_ns
                                            + int((now - t0_wall) * self.rate * 1e9)))
                    next_clock = now + self._clock_period
                wait = due - now
                if wait <= 0:
                    break
                if self._stop.wait(min(wait, self._clock_period)):
                    return
            if not self.context.ok():
                return
            self._publish_clock(m.log_time_ns)
            self._pubs[m.topic].publish(m.data)
            self.published[m.topic] += 1
            self.position_ns = m.log_time_ns

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()


def _progress_line(node: BagReplay, span: float) -> str:
    done = max(node.position_ns - node.start_ns, 0) * 1e-9
    pct = 100.0 * done / span if span > 0 else 100.0
    loops = f', loop {node.loops_done + 1}' if node.loop else ''
    return (f'bag_replay: {done:.1f} / {span:.1f} s ({pct:.0f} %), '
            f'{sum(node.published.values())} messages published{loops}')


def main(args: Sequence[str] | None = None) -> int:
    """``bag_replay BAG [--topics ...] [--rate R] [--start S] [--loop] [--clock]``."""
    argv = list(sys.argv[1:] if args is None else args)
    ros_args: list[str] = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i:]
    p = argparse.ArgumentParser(prog='bag_replay',
                                description='Republish a session bag with its timing and QoS.')
    p.add_argument('bag', type=Path)
    p.add_argument('--topics', nargs='+', help='only these topics')
    p.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1)')
    p.add_argument('--start', type=float, default=0.0, metavar='S',
                   help='skip the first S seconds')
    p.add_argument('--loop', action='store_true')
    p.add_argument('--clock', action='store_true', help='publish /clock (sim time)')
    p.add_argument('--recover', action='store_true',
                   help='play the valid part of a truncated or damaged bag')
    p.add_argument('--progress', type=float, default=1.0, metavar='S',
                   help='print a progress line every S seconds (default 1; 0 = off)')
    opts = p.parse_args(argv)
    if not opts.progress >= 0:
        print(f'bag_replay: error: --progress must be >= 0 s, got {opts.progress!r}',
              file=sys.stderr)
        return 2
    rclpy.init(args=['bag_replay', *ros_args])
    node = None
    try:
        node = BagReplay(opts.bag, opts.topics, rate=opts.rate, start_offset=opts.start,
                         loop=opts.loop, clock=opts.clock, recover=opts.recover)
        span = max(node.info.end_ns - node.start_ns, 0) * 1e-9
        total = sum(node.info.topics[t].count for t in node.topics)
        print(f'bag_replay: playing {opts.bag} ({span:.1f} s of bag time, {total} messages on '
              f'{len(node.topics)} topics) at x{opts.rate:g}', file=sys.stderr, flush=True)
        next_report = time.monotonic() + opts.progress
        while rclpy.ok() and not node.finished.is_set():
            rclpy.spin_once(node, timeout_sec=0.1)
            if opts.progress and time.monotonic() >= next_report:
                next_report += opts.progress
                print(_progress_line(node, span), file=sys.stderr, flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError, BagReadError) as exc:
        print(f'bag_replay: error: {exc}', file=sys.stderr)
        return 2
    finally:
        if node is not None:
            print(f'bag_replay: published {node.published}', file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    if node is not None and node.error is not None:
        print(f'bag_replay: error: {node.error}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
