"""Session recorder: subscribes raw to the stack's topics and writes a rosbag2-style MCAP.

``SessionRecorder`` is a plain ``Node``: add it to any executor (``cmm session`` runs it
beside the other nodes in one process). Each configured topic is subscribed with
``raw=True`` (the CDR bytes are stored untouched) and a callback that also receives
rclpy's message info, so that

- logTime = ``received_timestamp`` (the middleware's receive time, ns since the epoch),
- publishTime = ``source_timestamp`` (the publisher's send time),
- sequence = ``publication_sequence_number`` (mod 2^32).

The MCAP channel of a topic is created on its first message, when its publishers are
known: ``offered_qos_profiles`` are their offered profiles
(``get_publishers_info_by_topic``), ``topic_type_hash`` their RIHS01 hash. A timer
flushes the open chunk every ``flush_period`` s (default 0.5 s) so that a killed
recorder loses at most that much. ``close()`` (called by ``destroy_node``, and by
``main`` on SIGINT/SIGTERM) writes the index, the summary and the ``rosbag2``
metadata record.

Loss: every message a publisher sent that never reached the recorder (its queue
overflowed, the publisher's KEEP_LAST history overwrote it before it was acknowledged,
the recorder was stopped) shows as a jump in that publisher's sequence numbers
(:mod:`cmm_ros.nodes.sequence`). ``close()`` writes them in the ``cmm_ros.recording``
metadata record (``complete: false``, per topic ``lost``), and ``session_recorder``
prints them on stdout and exits 1 ("partial"). Bound: a recorder that stops taking
messages for longer than ``depth / rate`` (default depth 1000 = what the stack's
publishers keep, ``qos.depth``: 1 s at 1 kHz) loses messages, all of them counted.

Output file: never written through a symbolic link. Without ``overwrite`` an existing
path (a symlink, dangling or not, included) is refused; with ``overwrite`` a regular
file or a symlink is unlinked (the link, never its target) and a new file is created
exclusively (``O_CREAT | O_EXCL``, which does not follow symlinks); anything else
(device, FIFO, directory) is refused.

Topic types: the stack's topics have known types; other topics may be given as
``name:pkg/msg/Type``, or are subscribed once the graph shows their type.

Parameters: every setting is a read-only ROS parameter (:func:`node_specs`,
docs/nodes.md); ``session_recorder`` runs through the shared
:func:`cmm_ros.nodes.run_node`, its positional and flag forms mapped onto the parameters
(:func:`cli_overrides`: ``session_recorder out.mcap --topics a b`` =
``session_recorder --ros-args -p output:=out.mcap -p topics:=[a,b]``).
"""

from __future__ import annotations

import argparse
import os
import stat
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rclpy.exceptions import InvalidTopicNameException
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import wire
from ..bag.qos import profile_to_dict
from ..bag.schemas import normalize_type
from ..bag.tf import write_static_transforms
from ..bag.writer import BagWriteError, BagWriter, in_use
from ..wire import topic_types
from . import MainHooks, run_node
from .node_base import GuardedNode, message_class
from .params import ParameterError, ParamSpec
from .qos import DEFAULT_DEPTH
from .rclpy_adapter import MESSAGE_INFO_EXECUTOR, AdapterError, QueuedTaker, rcl_error
from .sequence import SequenceGaps, publisher_gids
from .tool_params import ToolParameters, spec_overrides, spec_parser, spec_values

__all__ = ['SessionRecorder', 'DEFAULT_TOPICS', 'STACK_TOPIC_TYPES', 'main', 'parse_topics',
           'node_specs', 'cli_overrides']

NAME = 'session_recorder'
#: What ``session_recorder --help`` says it does, and its exit statuses.
DESCRIPTION = ('Record the stack\'s topics (raw CDR) to a rosbag2-compatible MCAP file. '
               'Every option is also a ROS parameter: session_recorder OUT.mcap '
               '--topics a b = session_recorder --ros-args -p output:=OUT.mcap '
               '-p topics:=[a,b] (docs/nodes.md).')
EPILOG = ('Exit status: 0 complete; 1 partial (messages lost, counted from the '
          'publishers\' sequence numbers, or a write error); 2 bad input.')

#: The stack's recorded topics and their types (the table is :data:`cmm_ros.wire.TOPICS`).
STACK_TOPIC_TYPES: dict[str, str] = topic_types()
#: Latched topics (TRANSIENT_LOCAL publishers): subscribed TRANSIENT_LOCAL so that what
#: was published before the recorder started is recorded too.
LATCHED_TOPICS: frozenset[str] = wire.LATCHED_TOPICS
DEFAULT_TOPICS: tuple[str, ...] = tuple(STACK_TOPIC_TYPES)


def parse_topics(specs: Iterable[str]) -> dict[str, str | None]:
    """``['joint_states', 'foo:std_msgs/msg/String']`` -> {name: type or None}."""
    out: dict[str, str | None] = {}
    for spec in specs:
        name, _, type_name = spec.partition(':')
        name = name.strip()
        if not name:
            raise ValueError(f'empty topic name in {spec!r}')
        out[name] = normalize_type(type_name) if type_name else STACK_TOPIC_TYPES.get(name)
    return out


def node_specs() -> list[ParamSpec]:
    """The recorder's parameters (all read-only; the command-line forms map onto them)."""
    return [
        ParamSpec('output', '', 'output .mcap file (required; positional argument of '
                  'session_recorder); never written through a symbolic link', read_only=True),
        ParamSpec('topics', list(DEFAULT_TOPICS), 'topics to record, NAME or '
                  'NAME:pkg/msg/Type (relative names resolve in the node\'s namespace; a '
                  'name without a type that is not the stack\'s is subscribed once the '
                  'graph shows its type)', read_only=True),
        ParamSpec('overwrite', False, 'replace an existing file or symbolic link (the link, '
                  'never its target)', read_only=True),
        ParamSpec('config', '', 'ROS 2 parameters file embedded as the session '
                  'configuration (cmm_ros.session record); empty: none', read_only=True),
        ParamSpec('flush_period', 0.5, 'close the open chunk at least this often (bounds '
                  'what a killed recorder loses)', 's', 0.001, 3599.0, read_only=True),
        ParamSpec('qos.depth', DEFAULT_DEPTH, 'subscription queue depth (RELIABLE); '
                  'the stack\'s publishers keep as many', '', 1, 1000000, read_only=True),
        ParamSpec('compression', 'zstd', 'chunk compression: zstd (smallest files), lz4 '
                  '(about 2x cheaper per byte, for the batched high-rate mode), none',
                  read_only=True, choices=('zstd', 'lz4', 'none')),
    ]


def recorder_qos(depth: int) -> QoSProfile:
    """What the recorder requests: RELIABLE, VOLATILE, KEEP_LAST ``depth``.

    A RELIABLE request matches only RELIABLE offers; the stack's topics are all RELIABLE
    (measurements are data), so nothing is dropped between them and the recorder.
    """
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class SessionRecorder(GuardedNode):
    """Record topics raw to an MCAP file.

    Every setting is a read-only ROS parameter (:func:`node_specs`: ``output``,
    ``topics``, ``overwrite``, ``config``, ``flush_period``, ``qos.depth``,
    ``compression``); an argument given here overrides the parameter (it is passed as a
    parameter override), an argument left None keeps the parameter's value (its default,
    or ``--ros-args -p`` / a params file).

    Parameters
    ----------
    path : path, optional
        Output ``.mcap`` file (never overwritten unless ``overwrite``); parameter
        ``output``, required.
    topics : iterable of str, or mapping name -> type, optional
        Default :data:`DEFAULT_TOPICS`. Relative names resolve in the node's namespace.
    session_config : mapping, optional
        Embedded as the ``cmm_ros.session`` metadata record (else the parameters file
        named by the parameter ``config``, if any).
    depth : int, optional
        Subscription queue depth (parameter ``qos.depth``, default 1000 = ``qos.depth``
        of the stack's publishers: a deeper queue does not help once the publisher's
        history is the bound).
    flush_period : float, s, optional
        Chunk flush period (bounds the loss of a killed recorder; default 0.5 s).
    compression : {'zstd', 'lz4', 'none'}, optional
        Chunk compression: zstd (default, smallest files), lz4 (about 2x cheaper per
        byte, for the batched high-rate mode), none (cheapest, largest).
    overwrite : bool, optional
    node_name : str
    **kwargs
        Passed to ``Node`` (``context``, ``namespace``, ``parameter_overrides``...).

    Raises
    ------
    ParameterError
        An invalid parameter (``output`` empty, ``qos.depth`` out of range...).
    ValueError, FileExistsError, BagWriteError
        A bad topic name or type, or an output path that is refused.
    """

    def __init__(self, path: str | Path | None = None,
                 topics: Iterable[str] | Mapping[str, str | None] | None = None,
                 session_config: Mapping[str, Any] | None = None, *,
                 depth: int | None = None, flush_period: float | None = None,
                 overwrite: bool | None = None, compression: str | None = None,
                 node_name: str = NAME, **kwargs: Any):
        if isinstance(topics, Mapping):
            topics = [f'{k}:{v}' if v else k for k, v in topics.items()]
        if depth is not None and (isinstance(depth, bool) or not isinstance(depth, int)):
            raise ParameterError(f'qos.depth must be an integer >= 1, got {depth!r}')
        explicit = spec_overrides(node_specs(), {
            'output': None if path is None else str(path),
            'topics': None if topics is None else list(topics), 'qos.depth': depth,
            'flush_period': flush_period, 'overwrite': overwrite,
            'compression': compression})
        kwargs['parameter_overrides'] = [*(kwargs.get('parameter_overrides') or []),
                                         *explicit]
        super().__init__(node_name, **kwargs)
        self.params = ToolParameters(self, node_specs())
        v = self.params.values
        if not v['output']:
            raise ParameterError('output: no output file given (session_recorder OUT.mcap, '
                                 'or -p output:=OUT.mcap)')
        path = Path(v['output'])
        if session_config is None and v['config']:
            session_config = _session_config(Path(v['config']))
        overwrite = bool(v['overwrite'])
        flush_period = float(v['flush_period'])
        compression = str(v['compression'])
        wanted = parse_topics(v['topics'])
        self._depth = int(v['qos.depth'])
        # names and types checked before the file exists (no empty bag left behind)
        resolved = {self._resolve(name): t for name, t in wanted.items()}
        for type_name in resolved.values():
            if type_name is not None:
                message_class(type_name)
        _prepare_output(Path(path), overwrite)
        self.writer = BagWriter(path, overwrite=False, session_config=session_config,
                                flush_period=flush_period, compression=compression)
        self.path = self.writer.path
        # the z-up base frame of the viewers (REP 103/105): /tf_static in every bag
        write_static_transforms(self.writer, time.time_ns())
        self._subs: dict[str, Any] = {}
        self._takers: dict[str, QueuedTaker] = {}
        self._types: dict[str, str] = {}
        self._pending: set[str] = set()
        #: Loss per fully qualified topic, from the publishers' sequence numbers.
        self.gaps: dict[str, SequenceGaps] = {}
        self._closed = False
        self._records: dict[str, dict[str, str]] = {}
        #: Why recording stopped early (disk full, I/O error), else None.
        self.error: str | None = None
        for full, type_name in resolved.items():
            if type_name is None:
                self._pending.add(full)
            else:
                self._subscribe(full, type_name)
        self._flush_timer = self.create_timer(min(flush_period, 0.25), self._on_timer)
        self.get_logger().info(
            f'recording {len(wanted)} topic(s) to {self.path}: {sorted(self._types)}'
            + (f', waiting for the type of {sorted(self._pending)}' if self._pending else ''))

    def _resolve(self, name: str) -> str:
        try:
            return self.resolve_topic_name(name)
        except (rcl_error(), InvalidTopicNameException) as exc:
            detail = str(exc).split(', at ')[0].removeprefix('failed to resolve name: ')
            raise ValueError(f'invalid topic name {name!r}: {detail}') from None

    # ------------------------------------------------------------------ graph
    def _subscribe(self, topic: str, type_name: str) -> None:
        cls = message_class(type_name)
        self._types[topic] = normalize_type(type_name)
        self.gaps[topic] = SequenceGaps(publisher_gids(self, topic))

        def callback(data: bytes, info: Any, topic: str = topic) -> None:
            self._on_message(topic, data, info)
            self._drain(topic)

        qos = recorder_qos(self._depth)
        if any(topic == self.resolve_topic_name(t) for t in LATCHED_TOPICS):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        # rclpy passes the MessageInfo to a two-argument callback (Jazzy), but its
        # annotation only admits Callable[[msg], None]
        self._subs[topic] = self.create_subscription(
            cls, topic, callback, qos, raw=True)  # type: ignore[arg-type]
        self._takers[topic] = QueuedTaker(self._subs[topic])  # AdapterError if rclpy changed

    def _on_timer(self) -> None:
        if self._closed:
            return
        if self._pending:
            for name, types in self.get_topic_names_and_types():
                if name in self._pending and types:
                    self._pending.discard(name)
                    self._subscribe(name, types[0])
                    self.get_logger().info(f'recording {name} ({types[0]})')
        try:
            self.writer.maybe_flush()
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        """Stop recording after a write error; what was flushed before stays readable."""
        if self.error is not None:
            return
        detail = getattr(exc, 'strerror', None) or str(exc)
        self.error = (f'recording stopped: cannot write {self.path}: {detail} '
                      f'({sum(self.writer.counts.values())} messages taken; the file has no '
                      'footer, read it with recover=True / --recover)')
        self.get_logger().error(self.error)
        self._closed = True
        for sub in self._subs.values():
            self.destroy_subscription(sub)
        self._subs.clear()
        self.writer.abort()

    def _drain(self, topic: str, limit: int = 2000) -> None:
        """Take the messages already queued on ``topic`` without an executor round trip.

        rclpy's executor has a large per-callback overhead; at 3 x 1 kHz on a busy machine
        the recorder fell behind and the publishers' KEEP_LAST history overwrote
        unacknowledged samples (15 % lost in one 30 s run, docs/recording.md). Taking
        queued messages directly (:class:`.rclpy_adapter.QueuedTaker`, the same
        call the executor makes) keeps up; it raises
        :class:`.rclpy_adapter.AdapterError` if the rclpy internals differ.
        """
        taker = self._takers.get(topic)
        if taker is None or topic not in self._subs:
            return
        for _ in range(limit):
            if self._closed:  # stopped (write error) while draining
                return
            taken = taker.take()
            if taken is None:
                return
            self._on_message(topic, taken[0], taken[1])

    def _on_message(self, topic: str, data: bytes, info: Any) -> None:
        if self._closed:
            return
        if topic not in self.writer.topics:
            infos = self.get_publishers_info_by_topic(topic)
            qos = [profile_to_dict(i.qos_profile) for i in infos]
            thash = next((str(i.topic_type_hash) for i in infos
                          if str(i.topic_type_hash).startswith('RIHS01_')), None)
            self.writer.add_topic(topic, self._types[topic], qos, thash)
            deeper = [i.qos_profile.depth for i in infos if i.qos_profile.depth > self._depth]
            if deeper:
                self.get_logger().warning(
                    f'{topic}: a publisher keeps {max(deeper)} messages, this recorder\'s '
                    f'queue {self._depth}: a stall loses from {self._depth} on (counted)')
        self.gaps[topic].update(info)
        now = time.time_ns()
        recv = info.get('received_timestamp') if isinstance(info, dict) else None
        src = info.get('source_timestamp') if isinstance(info, dict) else None
        seq = info.get('publication_sequence_number') if isinstance(info, dict) else None
        try:
            self.writer.write(topic, data, int(recv) if recv else now,
                              int(src) if src else None, int(seq or 0))
        except OSError as exc:  # disk full, I/O error: stop cleanly, keep what is on disk
            self._fail(exc)

    # ------------------------------------------------------------------ results
    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded per topic (fully qualified names; 0 for silent topics)."""
        out = dict.fromkeys(self._types, 0)
        out.update(self.writer.counts)
        return out

    @property
    def lost(self) -> dict[str, int]:
        """Messages lost per topic (publisher sequence gaps); only topics with a loss."""
        return {t: g.lost for t, g in self.gaps.items() if g.lost}

    def loss_record(self) -> dict[str, str]:
        """The ``cmm_ros.recording`` metadata record (MCAP metadata is str -> str)."""
        import yaml
        lost = self.lost
        per_topic = {t: g.summary() for t, g in self.gaps.items() if g.received}
        return {'format': 'cmm_ros.recording/1', 'complete': 'false' if lost else 'true',
                'lost_total': str(sum(lost.values())),
                'yaml': yaml.safe_dump(per_topic, sort_keys=True)}

    def add_record(self, name: str, record: Mapping[str, str]) -> None:
        """One more MCAP metadata record, written when the file is closed.

        For what the recording's owner knows only at its end (the session's per-target
        outcomes). Checked now (:meth:`BagWriter.add_metadata` rules): a bad record is
        refused here, not lost at close.

        Raises
        ------
        BagWriteError
            The file is closed, or ``name`` / ``record`` would be refused by the writer.
        """
        if self._closed:
            raise BagWriteError(f'{self.path} is closed: record {name!r} not written')
        if name in ('cmm_ros.recording',) or not isinstance(name, str) or not name:
            raise BagWriteError(f'metadata record name {name!r} is reserved or empty')
        rec = dict(record)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in rec.items()):
            raise BagWriteError(f'metadata record {name!r}: keys and values must be str')
        self._records[name] = rec

    def close(self) -> dict[str, int]:
        """Finish the file (index, summary, rosbag2 and loss records); returns the counts."""
        if not self._closed:
            # what the readers already hold is recorded, not dropped with the subscriptions
            # (a stop right after a burst left up to a queue of messages unrecorded and
            # uncounted: they follow the last taken one, so no sequence gap shows them)
            for topic in list(self._subs):
                self._drain(topic, limit=10 * self._depth + 100)
            self._closed = True
            for sub in self._subs.values():
                self.destroy_subscription(sub)
            self._subs.clear()
            self._takers.clear()
            try:
                for name, rec in self._records.items():
                    self.writer.add_metadata(name, rec)
                self.writer.add_metadata('cmm_ros.recording', self.loss_record())
                self.writer.close()
            except OSError as exc:
                self._closed = False
                self._fail(exc)
                return self.counts
            total = sum(self.writer.counts.values())
            self.get_logger().info(f'closed {self.path}: {total} messages '
                                   f'{self.writer.counts}')
            if self.lost:
                self.get_logger().error(f'{self.path} is partial: lost {self.lost}')
        return self.counts

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def _prepare_output(path: Path, overwrite: bool) -> None:
    """Refuse or clear the output path so that it is created exclusively, never through a link."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as exc:   # e.g. a path component is a regular file
        raise BagWriteError(f'cannot create {path}: {exc.strerror or exc}') from None
    link = stat.S_ISLNK(st.st_mode)
    if not overwrite:
        if link:
            raise BagWriteError(f'{path} is a symbolic link; refusing to write through it '
                                '(give another path, or --overwrite to replace the link)')
        raise FileExistsError(f'{path} exists; refusing to overwrite it '
                              '(pass overwrite=True / --overwrite)')
    if not (link or stat.S_ISREG(st.st_mode)):
        raise BagWriteError(f'{path} is not a regular file; refusing to overwrite it')
    if not link and in_use(path):   # another recorder holds its lock (BagWriter)
        raise BagWriteError(f'{path} is being written by another recorder; refusing to '
                            'overwrite it')
    try:
        os.unlink(path)   # the link itself, never its target
    except OSError as exc:
        raise BagWriteError(f'cannot replace {path}: {exc.strerror or exc}') from None


def _session_config(path: Path) -> dict[str, Any]:
    """The session configuration embedded from the parameters file ``path``."""
    from ..bag.writer import make_session_config
    from ..core.model.config import ConfigError
    from ..core.model.config_file import load_config
    try:
        return make_session_config(load_config(path), config_file=str(path))
    except (ConfigError, ValueError) as exc:
        raise ValueError(f'config {path}: {exc}') from None


def _build_parser() -> argparse.ArgumentParser:
    return spec_parser(NAME, node_specs(), DESCRIPTION, EPILOG, positional='output',
                       flags={'qos.depth': 'depth'},
                       metavars={'topics': 'TOPIC[:TYPE]', 'config': 'FILE'})


def cli_overrides(argv: Sequence[str]) -> list[Parameter]:
    """The command-line forms (``OUT.mcap --topics a b --depth N ...``) as parameter
    overrides; the ones not given are left to ``--ros-args`` and the defaults."""
    specs = node_specs()
    return spec_overrides(specs, spec_values(specs, _build_parser().parse_args(list(argv))))


def _finish(node: SessionRecorder) -> int:
    """Close the file and report: 0 complete, 1 partial (loss or write error)."""
    counts = node.close()
    status = 0
    if node.error is not None:
        print(f'{NAME}: error: {node.error}', file=sys.stderr)
        status = 1
    lost = node.lost
    if lost:
        status = 1
        print(f'{NAME}: lost {sum(lost.values())} message(s) (publisher sequence gaps): '
              + ', '.join(f'{t} {n}' for t, n in lost.items()))
    else:
        print(f'{NAME}: lost 0 messages (publisher sequence numbers contiguous)')
    print(f'{NAME}: {"wrote" if status == 0 else "partial"} {node.path}: '
          + ', '.join(f'{t} {n}' for t, n in counts.items()), file=sys.stderr)
    return status


#: ``session_recorder`` through :func:`run_node`: the message-info executor, a write
#: error ends the run, bad input is one line with exit 2, the loss decides the status.
HOOKS = MainHooks(cli=cli_overrides, executor=MESSAGE_INFO_EXECUTOR,
                  errors=(FileExistsError, BagWriteError, ValueError, OSError, AdapterError,
                          InvalidTopicNameException),
                  poll=lambda node: node.error is not None, finish=_finish)


def main(args: Sequence[str] | None = None) -> int:
    """``session_recorder OUT.mcap [--topics ...]`` or ``session_recorder --ros-args -p
    output:=OUT.mcap ...``; SIGINT/SIGTERM finish the file.

    ``args``: the whole command line, program name first (default ``sys.argv``).
    """
    return run_node(SessionRecorder, args, prog=NAME,
                    description=DESCRIPTION, hooks=HOOKS)


if __name__ == '__main__':
    sys.exit(main())
