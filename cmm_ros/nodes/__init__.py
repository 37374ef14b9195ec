"""ROS 2 nodes of the stack: thin adapters between messages/parameters and the core.

:func:`run_node` is the shared ``main`` of every executable: rclpy init, construct,
spin, and clean shutdown; an invalid parameter prints one line naming it and exits
with status 2 (no traceback).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ['run_node', 'prepare_process']


def prepare_process(prog: str, argv: Sequence[str] = ()) -> int | None:
    """Network profile and security check before ``rclpy.init``.

    Returns None when the process may go on, else the exit status (2) after printing
    one line naming the problem. See :mod:`._network` and :mod:`._security`.
    """
    from ._network import NetworkConfigError, apply_network_profile
    from ._security import SecurityUnavailable, check_security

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
    from rclpy.utilities import remove_ros_args

    from ._executors import EXECUTORS, make_executor
    from ._params import ParameterError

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
        rclpy.init(args=argv)
    except RCLError as exc:  # unreadable or malformed --params-file, bad --ros-args
        print(f'{prog}: invalid ROS arguments or params file: {exc}', file=sys.stderr)
        return 2
    node = None
    executor = None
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
        while rclpy.ok():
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
    return 0
