"""ROS 2 nodes of the stack: thin adapters between messages/parameters and the core.

:func:`run_node` is the shared ``main`` of every executable: rclpy init, construct,
spin, and clean shutdown; an invalid parameter prints one line naming it and exits
with status 2 (no traceback).

Shutdown on SIGINT/SIGTERM: rclpy's own signal handler shuts the context down at once,
while the EventsExecutor may still be running a timer callback, whose publish then
fails ("[FATAL] Exception in 'timers' callback: ... publisher's context is invalid",
seen in 1 of 6 Ctrl-C stops of interferometer_node at 1 kHz). So ``run_node``
initialises rclpy without its signal handlers and installs its own, which only sets a
flag; the spin loop (``spin_once(timeout_sec=0.1)``) sees it between callbacks, and the
executor, the node and then the context are shut down in that order. A second signal
during the clean-up falls back to the default handlers.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ['run_node', 'prepare_process']

def prepare_process(prog: str, argv: Sequence[str] = ()) -> int | None:
    """Network profile and security check before ``rclpy.init``.

    Returns None when the process may go on, else the exit status (2) after printing
    one line naming the problem. See :mod:`.network` and :mod:`.security`.
    """
    from .network import NetworkConfigError, apply_network_profile
    from .security import SecurityUnavailable, check_security

    try:
        apply_network_profile()
        check_security(ros_args=argv)
    except (NetworkConfigError, SecurityUnavailable) as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        return 2
    return None


def run_node(factory: Callable[[], Any], args: Sequence[str] | None = None, *,
             prog: str, description: str) -> int:
    """Run one node until Ctrl-C or shutdown; return the exit status.

    Parameters
    ----------
    factory : callable
        Builds the node (after ``rclpy.init``); raises ``ParameterError`` for bad params.
    args : sequence of str, optional
        Command line (default ``sys.argv``); ROS arguments follow ``--ros-args``.
    prog, description : str
        For ``--help``.
    """
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    from .executors import EXECUTORS, make_executor
    from .params import ParameterError

    argv = list(sys.argv if args is None else args)
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog='ROS arguments: --ros-args --params-file config/cmm.yaml [-p name:=value] '
               '[-r __ns:=/ns]; parameters are documented in docs/nodes.md.')
    parser.add_argument('--executor', choices=EXECUTORS, default=EXECUTORS[0],
                        help='rclpy executor (default: events, the cheapest per callback; '
                             'see docs/performance.md)')
    try:
        opts = parser.parse_args(remove_ros_args(argv)[1:])
        status = prepare_process(prog, argv)
        if status is not None:
            return status
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:  # unreadable or malformed --params-file, bad --ros-args
        print(f'{prog}: invalid ROS arguments or params file: {exc}', file=sys.stderr)
        return 2
    node = None
    executor = None
    stop = threading.Event()
    previous = _install_stop_handlers(stop)
    try:
        try:
            node = factory()
        except ParameterError as exc:
            print(f'{prog}: invalid parameter {exc}', file=sys.stderr)
            return 2
        executor = make_executor(opts.executor)
        executor.add_node(node)
        # not executor.spin(): Jazzy's EventsExecutor.spin() busy-waits at 100 % CPU when
        # idle and does not return on shutdown; a bounded spin_once loop costs ~3 % idle
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:  # a second Ctrl-C during clean-up must not end in a traceback
            if executor is not None:
                executor.shutdown()
            if node is not None:
                node.destroy_node()
        except KeyboardInterrupt:
            pass
        finally:
            rclpy.try_shutdown()
            _restore_handlers(previous)
    return 0


def _install_stop_handlers(stop: threading.Event) -> dict[int, Any]:
    """SIGINT/SIGTERM set ``stop`` (then restore the defaults, so a second one interrupts)."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous

    def handler(signum: int, frame: Any) -> None:
        stop.set()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


def _restore_handlers(previous: dict[int, Any]) -> None:
    for sig, old in previous.items():
        signal.signal(sig, old if old is not None else signal.SIG_DFL)
