"""Bag replay: republish a bag's topics raw, with their recorded timing and QoS.

``BagReplay`` is a ``Node``; playback runs in its own thread (so it never blocks the
executor the node is spun in, and the timing does not depend on the executor's
latency). Message ``i`` is published at ``t0_wall + (logTime_i - t0_bag) / rate``,
where ``t0_bag`` is the bag's first log time plus ``start_offset``. Each topic is
offered with the QoS its publishers offered when it was recorded
(:func:`cmm_ros.bag.qos.replay_profile`). With ``clock=True`` the bag time is also
published on ``/clock`` (rosgraph_msgs/Clock) at ``clock_rate_hz`` and before every
message, so nodes with ``use_sim_time`` follow the bag.

Safe by default:

- **No commands.** The command topics (:data:`COMMAND_TOPICS`: ``target/request``,
  ``target/accepted``, under any namespace) are not replayed unless
  ``include_commands`` (``--include-commands``): a session bag played next to a live
  stack must not move the machine. Remap them (``--ros-args -r``) to replay them
  elsewhere.
- **Trusted types only.** Every replayed topic passes
  :func:`cmm_ros.bag.trust.check_topic` (installed interface, CDR, schema equal to the
  installed definition) before its message class is imported.
- **Subscribers first.** ``wait_for_subscribers=N`` holds playback until every replayed
  topic has N matched subscriptions (bounded by ``wait_timeout``); the per-topic report
  counts messages published with and without a matched subscriber.
- **Bounded gaps.** A log-time gap longer than ``max_gap`` (bag seconds) is shortened
  to ``max_gap``; the number of gaps and the longest are reported.
"""

from __future__ import annotations

import argparse
import importlib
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
from ..bag.reader import DEFAULT_LIMITS, BagReadError, Limits, bag_info, iter_messages
from ..bag.tf import TF_TYPE
from ..bag.trust import UntrustedBag, check_topic
from ..wire import COMMAND_TOPICS
from . import prepare_process

__all__ = ['BagReplay', 'COMMAND_TOPICS', 'is_command_topic', 'trusted_message_class', 'main']



def is_command_topic(topic: str) -> bool:
    """Whether ``topic`` (absolute, any namespace) is one of :data:`COMMAND_TOPICS`."""
    return any(topic == '/' + c or topic.endswith('/' + c) for c in COMMAND_TOPICS)


def trusted_message_class(info: Any) -> Any:
    """The message class of a recorded topic, after :func:`check_topic` accepted it."""
    pkg, ns, name = check_topic(info).split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{ns}'), name)
    except (ImportError, AttributeError) as exc:
        raise UntrustedBag(f'topic {info.name}: {pkg}/{ns}/{name} has no Python message '
                           f'class here ({exc})') from None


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
        Accept a truncated or damaged bag: bad chunks are skipped (listed in
        ``skipped``), a truncated file is played up to its damage (in file order);
        without it such a bag raises :class:`~cmm_ros.bag.reader.BagReadError`.
    include_commands : bool
        Also replay the command topics (:data:`COMMAND_TOPICS`); default False.
    wait_for_subscribers : int
        Hold playback until every replayed topic has this many matched subscriptions.
    wait_timeout : float, s
        Bound of that wait; when it passes, playback does not start (``error`` says why).
    max_gap : float, s
        Longest log-time gap played as recorded (bag seconds); longer ones are shortened.
    limits : Limits
        Chunk and message size caps (:class:`~cmm_ros.bag.reader.Limits`).

    Attributes
    ----------
    error : str or None
        Why playback stopped early (e.g. a corrupt chunk), else None.
    skipped_commands : list of str
        Command topics of the bag that are not replayed.
    matched, unmatched : dict
        Per topic: messages published with at least one / no matched subscriber.
    gaps : int
        Log-time gaps shortened to ``max_gap``; ``longest_gap_s`` the longest, s.
    """

    def __init__(self, path: str | Path, topics: Sequence[str] | None = None, *,
                 rate: float = 1.0, start_offset: float = 0.0, loop: bool = False,
                 clock: bool = False, clock_rate_hz: float = 100.0, autostart: bool = True,
                 remap: dict[str, str] | None = None, node_name: str = 'bag_replay',
                 recover: bool = False, include_commands: bool = False,
                 wait_for_subscribers: int = 0, wait_timeout: float = 10.0,
                 max_gap: float = 2.0, limits: Limits = DEFAULT_LIMITS, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        if not (isinstance(wait_for_subscribers, int) and wait_for_subscribers >= 0):
            raise ValueError(f'wait_for_subscribers must be an integer >= 0, '
                             f'got {wait_for_subscribers!r}')
        if not (wait_timeout > 0 and wait_timeout <= 3600):
            raise ValueError(f'wait_timeout must be in (0, 3600] s, got {wait_timeout!r}')
        if not (max_gap > 0 and max_gap <= 3600):
            raise ValueError(f'max_gap must be in (0, 3600] s, got {max_gap!r}')
        if not (rate > 0 and rate < 1e6):
            raise ValueError(f'rate must be > 0, got {rate!r}')
        if not start_offset >= 0:
            raise ValueError(f'start_offset must be >= 0 s, got {start_offset!r}')
        if not clock_rate_hz > 0:
            raise ValueError(f'clock_rate_hz must be > 0, got {clock_rate_hz!r}')
        self.path = Path(path)
        self.recover = bool(recover)
        self.error: str | None = None
        self.limits = limits
        self.skipped: list[str] = []
        # every chunk read once before anything is published: a corrupt or oversized
        # chunk stops the replay here, not half-way through the stream
        self.info = bag_info(self.path, recover=self.recover, verify=True, limits=limits)
        wanted = None if topics is None else {t if t.startswith('/') else '/' + t
                                              for t in topics}
        if wanted is not None:
            missing = wanted - set(self.info.topics)
            if missing:
                raise ValueError(f'{self.path} has no topic(s) {sorted(missing)}; it has '
                                 f'{sorted(self.info.topics)}')
            asked = sorted(t for t in wanted if is_command_topic(t))
            if asked and not include_commands:
                raise ValueError(f'{", ".join(asked)}: command topic(s) move the machine; '
                                 'add --include-commands to replay them (or remap them)')
        candidates = sorted(wanted if wanted is not None else self.info.topics)
        self.skipped_commands = [t for t in candidates
                                 if is_command_topic(t) and not include_commands]
        self.topics = [t for t in candidates if t not in self.skipped_commands]
        remap = remap or {}
        self._pubs: dict[str, Any] = {}
        self.qos: dict[str, QoSProfile] = {}
        #: Topics left out because their message package is not installed: only the
        #: stack's own /tf_static (tf2_msgs/msg/TFMessage: no tf2_msgs wheel on PyPI, the
        #: recorder writes it itself), and only when no topic list was given. Any other
        #: type that is not installed is refused (never imported).
        self.skipped_types: dict[str, str] = {}
        classes: dict[str, Any] = {}
        for t in list(self.topics):
            ti = self.info.topics[t]
            try:
                classes[t] = trusted_message_class(ti)
            except UntrustedBag:
                if wanted is not None or ti.type != TF_TYPE or _installed(TF_TYPE):
                    raise
                self.skipped_types[t] = ti.type
                self.topics.remove(t)
                self.get_logger().warning(f'not replaying {t}: {ti.type} is not installed')
        for t in self.topics:
            ti = self.info.topics[t]
            self.qos[t] = replay_profile(ti.offered_qos_profiles)
            self._pubs[t] = self.create_publisher(classes[t], remap.get(t, t), self.qos[t])
        self.wait_for_subscribers = wait_for_subscribers
        self.wait_timeout = float(wait_timeout)
        self.max_gap_ns = int(round(max_gap * 1e9))
        self.gaps = 0
        self.longest_gap_s = 0.0
        self.matched = dict.fromkeys(self.topics, 0)
        self.unmatched = dict.fromkeys(self.topics, 0)
        self._match_cache: dict[str, tuple[float, int]] = {}
        self.bad_input = False      # error is about the bag or the graph, not a crash
        self.log_errors = True      # log a playback error (main() prints it instead)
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

    def _subscribers(self, topic: str, pub: Any) -> int:
        """Matched subscriptions of ``topic``, asked of rmw at most every 5 ms."""
        now = time.monotonic()
        last = self._match_cache.get(topic)
        if last is None or now - last[0] > 0.005:
            last = (now, pub.get_subscription_count())
            self._match_cache[topic] = last
        return last[1]

    def _log_error(self) -> None:
        if self.log_errors and self.context.ok():
            self.get_logger().error(f'replay failed: {self.error}')

    def _wait_subscribers(self) -> bool:
        """Hold until every topic has ``wait_for_subscribers`` matches (bounded)."""
        n = self.wait_for_subscribers
        if n <= 0:
            return True
        deadline = time.monotonic() + self.wait_timeout
        while True:
            short = {t: p.get_subscription_count() for t, p in self._pubs.items()
                     if p.get_subscription_count() < n}
            if not short:
                return True
            if time.monotonic() > deadline:
                self.error = (f'timed out after {self.wait_timeout:g} s waiting for {n} '
                              'subscriber(s): ' + ', '.join(f'{t} has {c}'
                                                           for t, c in short.items()))
                self.bad_input = True
                return False
            if self._stop.wait(0.02) or not self.context.ok():
                return False

    def _run(self) -> None:
        try:
            if not self._wait_subscribers():
                return
            while not self._stop.is_set():
                played = self._play_once()
                # nothing to play (all topics skipped, or none has a message): a loop
                # would spin without end
                if not self.loop or self._stop.is_set() or played == 0:
                    break
                self.loops_done += 1
        except BagReadError as exc:  # a damaged or refused bag: the message says it all
            self.error = str(exc)
            self.bad_input = True
            self._log_error()
        except Exception as exc:  # keep the error visible: the thread has no caller
            self.error = f'{type(exc).__name__}: {exc}'
            self._log_error()
        finally:
            self.finished.set()

    def _play_once(self) -> int:
        """Play the bag once; return the number of messages published."""
        played = 0
        t0_wall: float | None = None
        next_clock = time.monotonic()
        self._last_clock = -1
        shift_ns = 0          # bag time removed by shortened gaps so far
        prev_ns: int | None = None
        if not self.topics:
            return 0
        for m in iter_messages(self.path, self.topics, start_ns=self.start_ns,
                               recover=self.recover, limits=self.limits,
                               skipped=self.skipped):
            if prev_ns is not None and m.log_time_ns - prev_ns > self.max_gap_ns:
                gap = m.log_time_ns - prev_ns
                self.gaps += 1
                self.longest_gap_s = max(self.longest_gap_s, gap * 1e-9)
                shift_ns += gap - self.max_gap_ns
            prev_ns = m.log_time_ns if prev_ns is None else max(prev_ns, m.log_time_ns)
            play_ns = m.log_time_ns - shift_ns
            if t0_wall is None:  # after opening/decompressing: the first message is on time
                t0_wall = time.monotonic() - (play_ns - self.start_ns) * 1e-9 / self.rate
            due = t0_wall + (play_ns - self.start_ns) * 1e-9 / self.rate
            while True:
                now = time.monotonic()
                if self._clock_pub is not None and now >= next_clock:
                    self._publish_clock(min(m.log_time_ns, shift_ns + self.start_ns
                                            + int((now - t0_wall) * self.rate * 1e9)))
                    next_clock = now + self._clock_period
                wait = due - now
                if wait <= 0:
                    break
                if self._stop.wait(min(wait, self._clock_period)):
                    return played
            if not self.context.ok():
                return played
            self._publish_clock(m.log_time_ns)
            pub = self._pubs[m.topic]
            if self._subscribers(m.topic, pub) > 0:
                self.matched[m.topic] += 1
            else:
                self.unmatched[m.topic] += 1
            pub.publish(m.data)
            self.published[m.topic] += 1
            self.position_ns = m.log_time_ns
            played += 1
        return played

    def report(self) -> list[str]:
        """One line per topic (published, with/without a matched subscriber) and notes."""
        lines = [f'{t}: published {self.published[t]} ({self.matched[t]} with a matched '
                 f'subscriber, {self.unmatched[t]} with none)' for t in self.topics]
        if self.skipped_commands:
            lines.append('not replayed (command topics; --include-commands to replay): '
                         + ', '.join(self.skipped_commands))
        if self.gaps:
            lines.append(f'{self.gaps} log-time gap(s) longer than {self.max_gap_ns * 1e-9:g} s '
                         f'shortened to it (longest {self.longest_gap_s:.3f} s)')
        for s in self.skipped:
            lines.append(f'skipped {s}')
        for t, typ in self.skipped_types.items():
            lines.append(f'not replayed: {t} ({typ} is not installed)')
        return lines

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()


def _installed(type_name: str) -> bool:
    pkg, ns, name = type_name.split('/')
    try:
        return hasattr(importlib.import_module(f'{pkg}.{ns}'), name)
    except ImportError:
        return False


def _progress_line(node: BagReplay, span: float) -> str:
    done = max(node.position_ns - node.start_ns, 0) * 1e-9
    pct = 100.0 * done / span if span > 0 else 100.0
    loops = f', loop {node.loops_done + 1}' if node.loop else ''
    return (f'bag_replay: {done:.1f} / {span:.1f} s ({pct:.0f} %), '
            f'{sum(node.published.values())} messages published{loops}')


def main(args: Sequence[str] | None = None) -> int:
    """``bag_replay BAG [--topics ...] [--rate R] [--start S] [--loop] [--clock] ...``."""
    argv = list(sys.argv[1:] if args is None else args)
    ros_args: list[str] = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_args = argv[:i], argv[i:]
    p = argparse.ArgumentParser(prog='bag_replay',
                                description='Republish a session bag with its timing and QoS. '
                                            'Command topics (target/request, target/accepted) '
                                            'are not replayed unless --include-commands.')
    p.add_argument('bag', type=Path)
    p.add_argument('--topics', nargs='+', help='only these topics')
    p.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1)')
    p.add_argument('--start', type=float, default=0.0, metavar='S',
                   help='skip the first S seconds')
    p.add_argument('--loop', action='store_true')
    p.add_argument('--clock', action='store_true', help='publish /clock (sim time)')
    p.add_argument('--recover', action='store_true',
                   help='skip bad chunks, play the valid part of a truncated or damaged bag')
    p.add_argument('--include-commands', action='store_true',
                   help='also replay target/request and target/accepted (moves a live '
                        'machine: remap them unless that is what you want)')
    p.add_argument('--wait-for-subscribers', type=int, default=0, metavar='N',
                   help='start only when every replayed topic has N matched subscribers')
    p.add_argument('--wait-timeout', type=float, default=10.0, metavar='S',
                   help='give up waiting for subscribers after S seconds (default 10)')
    p.add_argument('--max-gap', type=float, default=2.0, metavar='S',
                   help='shorten log-time gaps longer than S bag seconds to S (default 2)')
    p.add_argument('--max-chunk-mib', type=float, default=None, metavar='MIB',
                   help=f'largest uncompressed chunk read (default '
                        f'{DEFAULT_LIMITS.max_chunk_bytes >> 20})')
    p.add_argument('--max-message-mib', type=float, default=None, metavar='MIB',
                   help=f'largest message published (default '
                        f'{DEFAULT_LIMITS.max_message_bytes >> 20})')
    p.add_argument('--progress', type=float, default=1.0, metavar='S',
                   help='print a progress line every S seconds (default 1; 0 = off)')
    opts = p.parse_args(argv)
    if not opts.progress >= 0:
        print(f'bag_replay: error: --progress must be >= 0 s, got {opts.progress!r}',
              file=sys.stderr)
        return 2
    status = prepare_process('bag_replay', ros_args)
    if status is not None:
        return status
    try:
        limits = Limits.from_mib(opts.max_chunk_mib, opts.max_message_mib)
    except ValueError as exc:
        print(f'bag_replay: error: {exc}', file=sys.stderr)
        return 2
    try:
        rclpy.init(args=['bag_replay', *ros_args])
    except Exception as exc:  # RCLError: bad --ros-args
        print(f'bag_replay: invalid ROS arguments: {exc}', file=sys.stderr)
        return 2
    node = None
    status = 0
    try:
        node = BagReplay(opts.bag, opts.topics, rate=opts.rate, start_offset=opts.start,
                         loop=opts.loop, clock=opts.clock, recover=opts.recover,
                         include_commands=opts.include_commands,
                         wait_for_subscribers=opts.wait_for_subscribers,
                         wait_timeout=opts.wait_timeout, max_gap=opts.max_gap, limits=limits,
                         autostart=False)
        node.log_errors = False
        node.play()
        if node.skipped_commands:
            print('bag_replay: not replaying command topics '
                  f'{", ".join(node.skipped_commands)} (--include-commands to replay them)',
                  file=sys.stderr)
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
    except (ValueError, OSError, BagReadError) as exc:  # UntrustedBag is a ValueError
        print(f'bag_replay: error: {exc}', file=sys.stderr)
        status = 2
    finally:
        if node is not None:
            node.stop()
            if status == 0 and node.error is None:
                for line in node.report():
                    print(f'bag_replay: {line}', file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    if status == 0 and node is not None and node.error is not None:
        print(f'bag_replay: error: {node.error}', file=sys.stderr)
        return 2 if node.bad_input else 1
    return status


if __name__ == '__main__':
    sys.exit(main())
