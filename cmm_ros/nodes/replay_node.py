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
  ``target/accepted``, ``probe/request``, ``probe/accepted``, under any namespace) are
  not replayed unless ``include_commands`` (``--include-commands``): a session bag
  played next to a live stack must not move the machine. Remap them (``--ros-args -r``)
  to replay them elsewhere.
- **Trusted types only.** Every replayed topic passes
  :func:`cmm_ros.bag.trust.check_topic` (installed interface, CDR, schema equal to the
  installed definition) before its message class is imported.
- **Subscribers first.** ``wait_for_subscribers=N`` holds playback until every replayed
  topic has N matched subscriptions (bounded by ``wait_timeout``); the per-topic report
  counts messages published with and without a matched subscriber.
- **Bounded gaps.** A log-time gap longer than ``max_gap`` (bag seconds) is shortened
  to ``max_gap``; the number of gaps and the longest are reported.

Every setting is a read-only ROS parameter (:func:`node_specs`, docs/nodes.md); the
``bag_replay`` executable runs through the shared :func:`cmm_ros.nodes.run_node`, its
flags mapped onto the parameters (:func:`cli_overrides`: ``bag_replay BAG --rate 2`` =
``bag_replay --ros-args -p bag:=BAG -p rate:=2.0``). Both live in
:mod:`.replay_params`, re-exported here.
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.qos import QoSProfile

from ..bag.info import bag_info
from ..bag.qos import replay_profile
from ..bag.reader import iter_messages
from ..bag.scan import BagReadError, Limits
from ..bag.tf import TF_TYPE
from ..bag.trust import UntrustedBag, check_topic
from ..wire import COMMAND_TOPICS
from . import MainHooks, run_node
from .node_base import GuardedNode
from .params import ParameterError
from .replay_params import NAME, _build_parser, _explicit_overrides, cli_overrides, node_specs
from .tool_params import ToolParameters

__all__ = ['BagReplay', 'COMMAND_TOPICS', 'is_command_topic', 'trusted_message_class', 'main',
           'node_specs', 'cli_overrides']

#: Bound on the wait for readers' acknowledgements once playback has ended, s.
DELIVERY_TIMEOUT_S = 10.0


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


class BagReplay(GuardedNode):
    """Replay an MCAP bag.

    Every setting is a read-only ROS parameter (:func:`node_specs`); an argument given
    here overrides the parameter (passed as a parameter override), an argument left None
    keeps the parameter's value (its default, or ``--ros-args -p`` / a params file).

    Parameters
    ----------
    path : path, optional
        The bag (parameter ``bag``, required).
    topics : sequence of str, optional
        Only these topics (parameter ``topics``; None or empty: all).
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
    limits : Limits, optional
        Chunk and message size caps (:class:`~cmm_ros.bag.reader.Limits`; parameters
        ``max_chunk_mib``, ``max_message_mib``).

    Raises
    ------
    ParameterError
        An invalid parameter (no bag, a rate out of range...).
    ValueError, BagReadError, OSError
        A topic the bag does not have, a command topic asked without
        ``include_commands``, an untrusted type (:class:`UntrustedBag`), a damaged bag.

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

    def __init__(self, path: str | Path | None = None, topics: Sequence[str] | None = None, *,
                 rate: float | None = None, start_offset: float | None = None,
                 loop: bool | None = None, clock: bool | None = None,
                 clock_rate_hz: float | None = None, autostart: bool = True,
                 remap: dict[str, str] | None = None, node_name: str = NAME,
                 recover: bool | None = None, include_commands: bool | None = None,
                 wait_for_subscribers: int | None = None, wait_timeout: float | None = None,
                 max_gap: float | None = None, limits: Limits | None = None, **kwargs: Any):
        kwargs['parameter_overrides'] = [*(kwargs.get('parameter_overrides') or []),
                                         *_explicit_overrides(
            path, topics, limits, rate=rate, start_offset=start_offset, loop=loop,
            clock=clock, clock_rate_hz=clock_rate_hz, recover=recover,
            include_commands=include_commands, wait_for_subscribers=wait_for_subscribers,
            wait_timeout=wait_timeout, max_gap=max_gap)]
        super().__init__(node_name, **kwargs)
        self.params = ToolParameters(self, node_specs())
        v = self.params.values
        if not v['bag']:
            raise ParameterError('bag: no bag given (bag_replay BAG.mcap, or -p bag:=BAG.mcap)')
        # a Limits given here is taken as it is (bytes); the parameters are in MiB
        self.limits = limits or Limits(int(v['max_chunk_mib'] * 2**20),
                                       int(v['max_message_mib'] * 2**20))
        #: Seconds between progress lines of ``bag_replay`` (0: none).
        self.progress = float(v['progress'])
        self.into_live = bool(v['into_live'])
        self._next_live_check = 0.0
        self.path = Path(v['bag'])
        self.recover = bool(v['recover'])
        self.error: str | None = None
        self.skipped: list[str] = []
        # every chunk read once before anything is published: a corrupt or oversized
        # chunk stops the replay here, not half-way through the stream
        self.info = bag_info(self.path, recover=self.recover, verify=True, limits=self.limits)
        wanted = None if not v['topics'] else {t if t.startswith('/') else '/' + t
                                               for t in v['topics']}
        self._select_topics(wanted, bool(v['include_commands']))
        self._create_publishers(wanted, remap or {})
        self._playback_state(v)
        if autostart:
            self.play()

    def _playback_state(self, v: dict[str, Any]) -> None:
        """Timing, clock and counters of the playback, from the parameter values."""
        self.wait_for_subscribers = int(v['wait_for_subscribers'])
        self.wait_timeout = float(v['wait_timeout'])
        self.max_gap_ns = int(round(float(v['max_gap']) * 1e9))
        self.gaps = 0
        self.longest_gap_s = 0.0
        self.matched = dict.fromkeys(self.topics, 0)
        self.unmatched = dict.fromkeys(self.topics, 0)
        self._match_cache: dict[str, tuple[float, int]] = {}
        self.bad_input = False      # error is about the bag or the graph, not a crash
        self.log_errors = True      # log a playback error (main() prints it instead)
        self._clock_pub = None
        if v['clock']:
            from rosgraph_msgs.msg import Clock
            self._clock_cls = Clock
            self._clock_pub = self.create_publisher(Clock, '/clock', 10)
        self._clock_period = 1.0 / float(v['clock_rate_hz'])
        self._last_clock = -1
        self.rate = float(v['rate'])
        self.start_ns = self.info.start_ns + int(round(float(v['start_offset']) * 1e9))
        self.loop = bool(v['loop'])
        self.published = dict.fromkeys(self.topics, 0)
        #: Log time (ns) of the last message published (for progress reports).
        self.position_ns = self.start_ns
        self.loops_done = 0
        self._stop = threading.Event()
        self.finished = threading.Event()
        self._thread: threading.Thread | None = None

    def _select_topics(self, wanted: set[str] | None, include_commands: bool) -> None:
        """``topics`` and ``skipped_commands`` from the bag and the requested topics.

        Raises ValueError for a requested topic the bag lacks, or a command topic asked
        for without ``include_commands``.
        """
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

    def _create_publishers(self, wanted: set[str] | None, remap: dict[str, str]) -> None:
        """One publisher per replayed topic, with the recorded QoS; trusted types only."""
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

    def live_publishers(self) -> dict[str, list[str]]:
        """Replayed topics that another node also publishes: topic -> its node names."""
        me = (self.get_name(), self.get_namespace())
        out: dict[str, list[str]] = {}
        for t, pub in self._pubs.items():
            others = [f'{i.node_namespace.rstrip("/")}/{i.node_name}'
                      for i in self.get_publishers_info_by_topic(pub.topic_name)
                      if (i.node_name, i.node_namespace) != me]
            if others:
                out[t] = sorted(set(others))
        return out

    def _refuse_live(self) -> bool:
        """Unless ``into_live``: an error (and True) when a replayed topic has a live
        publisher. Checked at most once a second: a replay beside a running stack would
        put hours-old samples and statuses under the live names into its recordings."""
        if self.into_live:
            return False
        now = time.monotonic()
        if now < self._next_live_check:
            return False
        self._next_live_check = now + 1.0
        live = self.live_publishers()
        if not live:
            return False
        self.error = ('live publisher(s) on replayed topic(s): '
                      + '; '.join(f'{t} by {", ".join(n)}' for t, n in sorted(live.items()))
                      + ': replaying would mix old and live data; remap the replay (--ros-args '
                        '-r), choose --topics, or pass --into-live')
        self.bad_input = True
        return True

    def _run(self) -> None:
        try:
            if self._refuse_live() or not self._wait_subscribers():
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
            if not self.context.ok() or self._refuse_live():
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

    def wait_delivered(self, timeout: float = DELIVERY_TIMEOUT_S) -> list[str]:
        """Wait (bounded, ``timeout`` s in all) until every matched reliable reader has
        acknowledged every message still held by each topic's publisher; the topics
        for which that did not happen.

        Called once playback has ended, before the process exits: messages still in
        flight then would otherwise be lost for a reader without any trace (they follow
        its last received one, so no sequence gap shows them).
        """
        from rclpy.duration import Duration
        deadline = time.monotonic() + timeout
        late = []
        for t, pub in self._pubs.items():
            left = max(deadline - time.monotonic(), 0.0)
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                late.append(t)
        return late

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



class _Console:
    """``bag_replay``'s lines on stderr: the start, progress every ``node.progress`` s,
    and the per-topic report or the error at the end."""

    def __init__(self) -> None:
        self.span = 0.0
        self.next_report = 0.0

    def started(self, node: BagReplay) -> None:
        node.log_errors = False     # the error is printed once, by finish()
        node.play()
        if node.skipped_commands:
            print(f'{NAME}: not replaying command topics {", ".join(node.skipped_commands)} '
                  '(--include-commands to replay them)', file=sys.stderr)
        self.span = max(node.info.end_ns - node.start_ns, 0) * 1e-9
        total = sum(node.info.topics[t].count for t in node.topics)
        print(f'{NAME}: playing {node.path} ({self.span:.1f} s of bag time, {total} messages '
              f'on {len(node.topics)} topics) at x{node.rate:g}', file=sys.stderr, flush=True)
        self.next_report = time.monotonic() + node.progress

    def poll(self, node: BagReplay) -> bool:
        if node.progress and time.monotonic() >= self.next_report:
            self.next_report += node.progress
            print(_progress_line(node, self.span), file=sys.stderr, flush=True)
        return node.finished.is_set()

    def finish(self, node: BagReplay) -> int:
        node.stop()
        if node.error is not None:
            print(f'{NAME}: error: {node.error}', file=sys.stderr)
            return 2 if node.bad_input else 1
        late = node.wait_delivered()
        for line in node.report():
            print(f'{NAME}: {line}', file=sys.stderr)
        if late:
            print(f'{NAME}: not acknowledged by every matched reader within '
                  f'{DELIVERY_TIMEOUT_S:g} s of the end (a reader stalled or gone; what it '
                  f'had not received is lost to it): {", ".join(late)}', file=sys.stderr)
            return 1   # data lost to a reader: not a success
        return 0


def main(args: Sequence[str] | None = None) -> int:
    """``bag_replay BAG [--topics ...] [--rate R] [--start S] [--loop] [--clock] ...`` or
    ``bag_replay --ros-args -p bag:=BAG ...``; prints the per-topic report at the end.

    ``args``: the whole command line, program name first (default ``sys.argv``).
    """
    console = _Console()
    # the SingleThreadedExecutor, as before: the node only serves its parameter services
    # (playback has its own thread)
    hooks = MainHooks(cli=cli_overrides, executor='single',
                      errors=(ValueError, OSError, BagReadError),
                      started=console.started, poll=console.poll, finish=console.finish)
    return run_node(lambda **kw: BagReplay(autostart=False, **kw), args, prog=NAME,
                    description=_build_parser().description or '', hooks=hooks)


if __name__ == '__main__':
    sys.exit(main())
