"""Every place where the stack works around rclpy (Jazzy) or uses its internals, in one module.

No other module of cmm_ros reaches into rclpy internals (``Subscription.handle``,
``rclpy._rclpy_pybind11``, ``take_message``); test/test_rclpy_adapter.py checks that with
the same ``grep`` the issue gave.

1. **Message-info callbacks need the SingleThreadedExecutor.** A subscription callback
   that takes rclpy's message info (the session recorder's: ``raw=True`` and
   ``callback(data, info)``) fails on Jazzy's ``EventsExecutor`` (SystemError; the
   EventsExecutor is otherwise the stack's default, :mod:`.executors`). Nodes with such
   callbacks are spun by :data:`MESSAGE_INFO_EXECUTOR`, beside the others in a thread of
   their own when they share a process (:class:`SideExecutor`).
2. **Taking queued messages without an executor round trip.** rclpy's executor costs
   tens of microseconds per callback; at 3 x 1 kHz on a busy machine the recorder fell
   behind and the publishers' KEEP_LAST history overwrote unacknowledged samples (15 %
   lost in one 30 s run, docs/recording.md). :class:`QueuedTaker` takes what is already
   queued on a subscription with the call the executor itself makes
   (``Subscription.handle.take_message(msg_type, raw)``, rclpy/executors.py).
3. **A subscription no executor sees.** rclpy's executors take a message without its
   message info unless the callback asks for it, and the EventsExecutor (the executables'
   default) cannot pass it at all; the workspace guard needs every request's
   ``publication_sequence_number`` to count dropped ones, so it polls a
   :class:`PolledSubscription` (rclpy's own subscription handle, not registered with the
   node) with the same direct take.
4. **Parameter overrides before declaration.** rclpy keeps a node's overrides (command
   line, params file, ``parameter_overrides=``) in ``Node._parameter_overrides`` until
   they are declared, with no public accessor; :func:`parameter_overrides` returns that
   mapping, so that an integer given for a double parameter can be converted before it
   is declared (:mod:`.tool_params`).
5. **rclpy's error type for rcl failures** (a malformed ``--ros-args`` or params file,
   an invalid topic name) lives in the private ``rclpy._rclpy_pybind11``:
   :func:`rcl_error` returns it.

All of these rely on rclpy internals. If rclpy changes them, :class:`AdapterError` is raised
(at construction where it can be checked, else on the first take) naming what is
missing: the recorder then fails at start instead of silently becoming slower or
losing messages. test/test_rclpy_adapter.py covers each, against the installed rclpy.
"""

from __future__ import annotations

import threading
from typing import Any

from .executors import make_executor

__all__ = ['AdapterError', 'MESSAGE_INFO_EXECUTOR', 'PolledSubscription', 'QueuedTaker',
           'SideExecutor', 'parameter_overrides', 'rcl_error']

#: Executor kind (:func:`.executors.make_executor`) for nodes whose callbacks take the
#: message info: Jazzy's EventsExecutor fails on them.
MESSAGE_INFO_EXECUTOR = 'single'


class AdapterError(RuntimeError):
    """rclpy's internals differ from what this adapter relies on (written for Jazzy)."""


def _rclpy_version() -> str:
    try:
        from importlib.metadata import version
        return version('rclpy')
    except Exception:  # noqa: BLE001 - only for the message
        return 'unknown'


class QueuedTaker:
    """Take the messages already queued on one subscription, as the executor would.

    Parameters
    ----------
    subscription : rclpy.subscription.Subscription

    Raises
    ------
    AdapterError
        The subscription has no ``handle`` with ``take_message`` (and the context
        manager protocol), or no ``msg_type`` / ``raw``.
    """

    def __init__(self, subscription: Any):
        handle = getattr(subscription, 'handle', None)
        missing = [name for name, ok in (
            ('Subscription.handle', handle is not None),
            ('Subscription.handle.take_message', callable(getattr(handle, 'take_message', None))),
            ('Subscription.handle.__enter__/__exit__',
             hasattr(handle, '__enter__') and hasattr(handle, '__exit__')),
            ('Subscription.msg_type', hasattr(subscription, 'msg_type')),
            ('Subscription.raw', hasattr(subscription, 'raw'))) if not ok]
        if missing:
            raise AdapterError(f'rclpy {_rclpy_version()} has no {", ".join(missing)}: the '
                               'direct take of cmm_ros.nodes.rclpy_adapter needs updating')
        self._sub = subscription
        self._raw = bool(subscription.raw)

    def take(self) -> tuple[Any, Any] | None:
        """``(message or bytes, message info)`` of the next queued message, or None.

        Raises
        ------
        AdapterError
            ``take_message`` refused the call or returned something else than
            ``None`` / ``(message, info)``.
        """
        handle = self._sub.handle
        try:
            with handle:
                taken = handle.take_message(self._sub.msg_type, self._raw)
        except TypeError as exc:
            raise AdapterError(f'rclpy {_rclpy_version()}: Subscription.handle.take_message '
                               f'changed ({exc})') from None
        if taken is None:
            return None
        if not (isinstance(taken, tuple) and len(taken) == 2):
            raise AdapterError(f'rclpy {_rclpy_version()}: Subscription.handle.take_message '
                               f'returned {type(taken).__name__}, expected (message, info)')
        return taken


class PolledSubscription:
    """A subscription that no executor takes from: its owner polls :meth:`take`.

    Each take returns the message with its message info (sequence number, timestamps),
    whatever executor spins the node.

    Parameters
    ----------
    node : rclpy.node.Node
    msg_type : message class
    topic : str
        Resolved in the node's namespace by rcl.
    qos : rclpy.qos.QoSProfile

    Raises
    ------
    AdapterError
        rclpy has no ``Subscription`` constructor in its C extension, or its handle
        differs from what :class:`QueuedTaker` needs.
    """

    def __init__(self, node: Any, msg_type: Any, topic: str, qos: Any):
        from rclpy.impl.implementation_singleton import rclpy_implementation
        from rclpy.type_support import check_is_valid_msg_type
        check_is_valid_msg_type(msg_type)
        create = getattr(rclpy_implementation, 'Subscription', None)
        if create is None or not hasattr(node, 'handle'):
            raise AdapterError(f'rclpy {_rclpy_version()} has no '
                               'rclpy_implementation.Subscription / Node.handle: the polled '
                               'subscription of cmm_ros.nodes.rclpy_adapter needs updating')
        with node.handle:
            self.handle = create(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self.msg_type = msg_type
        self.raw = False
        self._taker = QueuedTaker(self)
        self._destroyed = False

    def take(self) -> tuple[Any, Any] | None:
        """``(message, message info)`` of the next queued message, or None (also once
        destroyed)."""
        if self._destroyed:
            return None
        return self._taker.take()

    def destroy(self) -> None:
        """Release the subscription (idempotent)."""
        if not self._destroyed:
            self._destroyed = True
            self.handle.destroy_when_not_in_use()


def parameter_overrides(node: Any) -> dict[str, Any]:
    """The node's not yet declared parameter overrides, name -> ``Parameter`` (mutable).

    Raises
    ------
    AdapterError
        rclpy keeps them elsewhere now.
    """
    overrides = getattr(node, '_parameter_overrides', None)
    if not isinstance(overrides, dict):
        raise AdapterError(f'rclpy {_rclpy_version()} has no Node._parameter_overrides dict: '
                           'cmm_ros.nodes.rclpy_adapter.parameter_overrides needs updating')
    return overrides


def rcl_error() -> type[Exception]:
    """rclpy's exception type for rcl failures (``RCLError``; private module in Jazzy)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation
    err = getattr(rclpy_implementation, 'RCLError', None)
    if not (isinstance(err, type) and issubclass(err, Exception)):
        raise AdapterError(f'rclpy {_rclpy_version()} has no RCLError: '
                           'cmm_ros.nodes.rclpy_adapter.rcl_error needs updating')
    return err


class SideExecutor:
    """A :data:`MESSAGE_INFO_EXECUTOR` spun in a daemon thread until :meth:`stop`.

    For nodes with message-info callbacks (the recorder) that share a process with nodes
    spun by the EventsExecutor.

    Parameters
    ----------
    context : rclpy.Context, optional
    name : str
        Thread name.
    """

    def __init__(self, context: Any = None, name: str = 'side_executor'):
        self.executor = make_executor(MESSAGE_INFO_EXECUTOR, context=context)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def add_node(self, node: Any) -> None:
        self.executor.add_node(node)

    def start(self) -> None:
        if not self._thread.is_alive():
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set() and self.executor.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop spinning; True when the thread ended within ``timeout`` s."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()
