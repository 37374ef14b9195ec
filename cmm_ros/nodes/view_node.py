"""Live view without a ROS install: the stack's topics on a Foxglove WebSocket server.

:class:`FoxgloveBridge` is a plain ``Node`` that subscribes raw (CDR bytes, no Python
message conversion) to the stack's topics and logs them on ``foxglove-sdk`` channels
(message encoding ``cdr``, schema ``ros2msg`` as the recorder writes it), so Foxglove
or Lichtblick connect to ``ws://127.0.0.1:8765`` and decode them like a bag. Every
topic is throttled to at most ``max_rate`` Hz (default 30: faster stutters in web
viewers; the 1 kHz measurement topics would cost a core). ``/tf_static`` (z-up
``cmm_base`` -> ``cmm_frame``) and the latched ``viz/machine`` are sent again to each
client that subscribes to them.

``cmm view`` runs the bridge on its own (it bridges whatever stack runs in the same
``ROS_DOMAIN_ID``: ``cmm session`` in another terminal, the launch file, the nodes).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..bag.schemas import message_definition
from ..bag.tf import TF_STATIC, TF_TYPE, encode_tf_message, static_transforms, tf_message_definition
from ..ippdme.server import is_loopback as is_loopback_host
from ..view_gate import DEFAULT_MAX_CLIENTS, ViewGate
from .node_base import GuardedNode, message_class
from .recorder_node import LATCHED_TOPICS, STACK_TOPIC_TYPES

__all__ = ['FoxgloveBridge', 'start_server']


#: Largest message bridged (bytes): the stack's largest is a few kB (viz markers,
#: /diagnostics); a bigger one (a 10 MB string on any bridged topic) is dropped and
#: counted, never queued for the clients.
MAX_BRIDGED_BYTES = 256 * 1024
#: Messages queued per client before the oldest is dropped (foxglove-sdk
#: ``message_backlog_size``; its default 1024 x any size was unbounded in bytes). With
#: MAX_BRIDGED_BYTES a client that stops reading holds at most 16 MiB.
CLIENT_BACKLOG = 64


def start_server(host: str = '127.0.0.1', port: int = 8765, listener: Any = None) -> Any:
    """A foxglove-sdk WebSocket server (``port=0``: a free port, see ``server.port``);
    at most :data:`CLIENT_BACKLOG` messages of at most :data:`MAX_BRIDGED_BYTES` are
    queued per client."""
    try:
        import foxglove
    except ImportError as exc:  # pragma: no cover - pinned in requirements-jazzy.txt
        raise RuntimeError(f'foxglove-sdk is not installed ({exc}); pip install '
                           'foxglove-sdk') from None
    return foxglove.start_server(name='cmm_ros', host=host, port=int(port),
                                 server_listener=listener,
                                 message_backlog_size=CLIENT_BACKLOG)


def _listener_base() -> type:
    try:
        import foxglove
        return foxglove.ServerListener
    except ImportError:  # pragma: no cover
        return object


class _Listener(_listener_base()):  # type: ignore[misc]
    """Re-sends latched messages to a client that subscribes (foxglove ServerListener)."""

    def __init__(self) -> None:
        super().__init__()
        self.bridge: FoxgloveBridge | None = None

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if self.bridge is not None:
            self.bridge.resend_latched(str(channel.topic))


class FoxgloveBridge(GuardedNode):
    """Bridge the stack's topics to foxglove-sdk channels, throttled.

    Parameters
    ----------
    topics : mapping of topic -> type, optional
        Default: the recorder's stack topics (joint_states, probe/*, target/*,
        /diagnostics, viz/*).
    max_rate : float, Hz
        At most this many messages per second per topic (the newest is sent).
    **kwargs
        Passed to ``Node``.
    """

    def __init__(self, topics: Mapping[str, str] | None = None, *, max_rate: float = 30.0,
                 node_name: str = 'foxglove_bridge', **kwargs: Any):
        import foxglove
        if not (0.0 < max_rate <= 1000.0):
            raise ValueError(f'max_rate must be in (0, 1000] Hz, got {max_rate!r}')
        super().__init__(node_name, **kwargs)
        self.period_ns = int(1e9 / max_rate)
        wanted = dict(STACK_TOPIC_TYPES if topics is None else topics)
        self._lock = threading.Lock()
        self.channels: dict[str, Any] = {}
        self._last_sent: dict[str, int] = {}
        self._pending: dict[str, bytes] = {}
        self._latched: dict[str, bytes] = {}
        self.sent: dict[str, int] = {}
        self.received: dict[str, int] = {}
        #: Messages over MAX_BRIDGED_BYTES, dropped, per topic.
        self.oversized: dict[str, int] = {}
        for name, type_name in wanted.items():
            topic = self.resolve_topic_name(name)
            latched = any(topic == self.resolve_topic_name(t) for t in LATCHED_TOPICS)
            self.channels[topic] = foxglove.Channel(
                topic, message_encoding='cdr',
                schema=foxglove.Schema(name=type_name, encoding='ros2msg',
                                       data=message_definition(type_name).encode()))
            qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST, depth=10,
                             durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                         else DurabilityPolicy.VOLATILE))

            def cb(data: bytes, topic: str = topic, latched: bool = latched) -> None:
                self._on_message(topic, data, latched)
            self.create_subscription(message_class(type_name), topic, cb, qos, raw=True)
            self.sent[topic] = 0
            self.received[topic] = 0
        self.channels[TF_STATIC] = foxglove.Channel(
            TF_STATIC, message_encoding='cdr',
            schema=foxglove.Schema(name=TF_TYPE, encoding='ros2msg',
                                   data=tf_message_definition().encode()))
        self._latched[TF_STATIC] = encode_tf_message(static_transforms(time.time_ns()))
        self.sent[TF_STATIC] = 0
        self._timer = self.create_timer(min(self.period_ns * 1e-9, 0.1), self._flush)
        self.resend_latched(TF_STATIC)
        self.get_logger().info(f'bridging {len(wanted)} topic(s) at <= {max_rate:g} Hz each, '
                               'plus /tf_static')

    def _log(self, topic: str, data: bytes) -> None:
        self.channels[topic].log(data, log_time=time.time_ns())
        self.sent[topic] += 1

    def _on_message(self, topic: str, data: bytes, latched: bool) -> None:
        self.received[topic] += 1
        if len(data) > MAX_BRIDGED_BYTES:
            self.oversized[topic] = self.oversized.get(topic, 0) + 1
            self.get_logger().warning(
                f'{topic}: message of {len(data)} bytes over the {MAX_BRIDGED_BYTES} bridged, '
                f'dropped ({self.oversized[topic]} so far)', throttle_duration_sec=5.0)
            return
        now = time.monotonic_ns()
        with self._lock:
            if latched:
                self._latched[topic] = data
            if now - self._last_sent.get(topic, -self.period_ns) >= self.period_ns:
                self._last_sent[topic] = now
                self._pending.pop(topic, None)
                self._log(topic, data)
            else:  # sent by the timer when the period is over (the newest wins)
                self._pending[topic] = data

    def _flush(self) -> None:
        now = time.monotonic_ns()
        with self._lock:
            for topic, data in list(self._pending.items()):
                if now - self._last_sent.get(topic, 0) >= self.period_ns:
                    self._last_sent[topic] = now
                    del self._pending[topic]
                    self._log(topic, data)

    def resend_latched(self, topic: str) -> None:
        """Log the last message of a latched topic again (for a new subscriber)."""
        with self._lock:
            data = self._latched.get(topic)
            if data is not None:
                self._log(topic, data)

    def destroy_node(self) -> None:
        for ch in self.channels.values():
            ch.close()
        super().destroy_node()


def run_view(host: str, port: int, max_rate: float, duration: float | None,
             log: Any = print, *, allowed_origins: Sequence[str] = (),
             max_clients: int = DEFAULT_MAX_CLIENTS) -> dict[str, int]:
    """``cmm view``: serve until Ctrl-C (or ``duration`` s); returns messages sent per topic.

    The foxglove-sdk server listens on an ephemeral loopback port behind a
    :class:`~cmm_ros.view_gate.ViewGate` on ``host:port`` (both subprotocol names,
    ``Origin`` allow-list, ``max_clients``, a byte budget per client).
    """
    import rclpy

    from .executors import make_executor
    if not is_loopback_host(host):
        log(f'cmm view: WARNING: serving on {host}, not loopback: any host that reaches it '
            'can connect and read every bridged topic (no authentication in the protocol; '
            'docs/security.md)')
    listener = _Listener()
    server = start_server('127.0.0.1', 0, listener)
    try:
        gate = ViewGate(host, port, server.port, allowed_origins=allowed_origins,
                        max_clients=max_clients).start()
    except BaseException:
        server.stop()
        raise
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    bridge = None
    executor = None
    try:
        bridge = FoxgloveBridge(max_rate=max_rate, context=context)
        listener.bridge = bridge
        executor = make_executor('events', context)
        executor.add_node(bridge)
        log(f'cmm view: ws://{host}:{gate.port} (Foxglove / Lichtblick: Open connection -> '
            'Foxglove WebSocket); Ctrl-C to stop')
        end = None if duration is None else time.monotonic() + duration
        while context.ok() and (end is None or time.monotonic() < end):
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        sent = dict(bridge.sent) if bridge is not None else {}
        if executor is not None:
            executor.shutdown()
        if bridge is not None:
            bridge.destroy_node()
        counts = gate.counts()
        gate.stop()
        server.stop()
        refused = {k[len('refused.'):]: v for k, v in counts.items() if k.startswith('refused.')}
        log(f"cmm view: {counts.get('accepted', 0)} client(s) served, "
            f"{counts.get('closed_slow', 0)} closed for falling {gate.client_budget >> 20} MiB "
            'behind, refused: ' + (', '.join(f'{k} {v}' for k, v in sorted(refused.items()))
                                   or 'none'))
        rclpy.try_shutdown(context=context)
    return sent
