"""The shared ``main`` of every node executable: :func:`run_node`.

rclpy init, construct, spin, and clean shutdown; an invalid parameter prints one line
naming it and exits with status 2 (no traceback).

Shutdown on SIGINT/SIGTERM: rclpy's own signal handler shuts the context down at once,
while the EventsExecutor may still be running a timer callback, whose publish then
fails ("[FATAL] Exception in 'timers' callback: ... publisher's context is invalid",
seen in 1 of 6 Ctrl-C stops of interferometer_node at 1 kHz). So ``run_node``
initialises rclpy without its signal handlers and installs its own, which only sets a
flag; the spin loop (``spin_once(timeout_sec=0.1)``) sees it between callbacks, and the
executor, the node and then the context are shut down in that order. A second signal
during the clean-up falls back to the default handlers. The handlers are installed
first of all (before rclpy is even imported), so a signal while the executable is still
starting up never ends in a KeyboardInterrupt traceback: before the node exists it ends
the process with one line and status 128 + signal; during the node's construction it
lets the construction finish and the node shut down cleanly (the recorder's file is
finished).

The tools (``session_recorder``, ``bag_replay``) use the same main with
:class:`MainHooks`: their positional and flag command-line forms mapped onto their ROS
parameters, their bad-input errors, the end of the run (a write error, the end of the
bag) and their exit status.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from .registry import executables

__all__ = ['run_node', 'node_main', 'NodeMain', 'prepare_process', 'MainHooks', 'one_line',
           'EXECUTABLES']

#: The console scripts whose start-up this package guards (setup.py entry points).
EXECUTABLES = frozenset(executables())
# Signals that came while an executable was still importing its node module (rclpy and
# the messages take ~0.4 s): recorded here instead of a KeyboardInterrupt traceback from
# deep inside an import, and handed to run_node, which then ends with one line and
# 128 + signal. Installed only when this process is one of the executables (never in a
# library user's or the test runner's process).
_EARLY: list[int] = []


def _early_handler(signum: int, frame: Any) -> None:
    _EARLY.append(signum)


def _guard_startup() -> None:
    import os
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ''
    if (name in EXECUTABLES and threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
        signal.signal(signal.SIGINT, _early_handler)
        signal.signal(signal.SIGTERM, _early_handler)


_guard_startup()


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


@dataclass(frozen=True)
class MainHooks:
    """What an executable adds to :func:`run_node`; the stack's measurement nodes use none.

    Attributes
    ----------
    cli : callable (argv) -> list of rclpy.parameter.Parameter, optional
        Parses the command line left after the ROS arguments (positional and flag forms;
        it owns ``--help`` and exits as argparse does) and returns parameter overrides,
        passed to the factory as ``parameter_overrides=``: so ``prog out.mcap`` is
        ``prog --ros-args -p output:=out.mcap``. With ``cli`` there is no ``--executor``
        option (the executor is ``executor``).
    executor : str, optional
        Executor kind (:func:`.executors.make_executor`); default: ``--executor``.
    errors : tuple of exception types
        Raised by the factory for bad input (an unwritable path, a damaged bag): printed
        as one line ``{prog}: error: {exc}``, exit status 2.
    started : callable (node) -> None, optional
        After the node has been added to the executor, before the first spin.
    poll : callable (node) -> bool, optional
        After every ``spin_once`` (at most 0.1 s apart); True ends the run.
    finish : callable (node) -> int, optional
        After the run (poll, signal or shutdown), before ``destroy_node``; returns the
        exit status (default 0).
    """

    cli: Callable[[Sequence[str]], list[Any]] | None = None
    executor: str | None = None
    errors: tuple[type[BaseException], ...] = ()
    started: Callable[[Any], None] | None = None
    poll: Callable[[Any], bool] | None = None
    finish: Callable[[Any], int] | None = None


NO_HOOKS = MainHooks()


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (rclpy's name errors span three)."""
    text = ' '.join(ln.strip() for ln in str(exc).splitlines() if ln.strip())
    return text or type(exc).__name__


def run_node(factory: Callable[..., Any], args: Sequence[str] | None = None, *,
             prog: str, description: str, hooks: MainHooks = NO_HOOKS) -> int:
    """Run one node until Ctrl-C, shutdown or ``hooks.poll``; return the exit status.

    Parameters
    ----------
    factory : callable
        Builds the node (after ``rclpy.init``); raises ``ParameterError`` for bad params.
        Called with ``parameter_overrides=`` when ``hooks.cli`` is given.
    args : sequence of str, optional
        Command line (default ``sys.argv``, program name first); ROS arguments follow
        ``--ros-args``.
    prog, description : str
        For ``--help`` and the error lines.
    hooks : MainHooks
        The executable's additions (command-line forms, exit status, ...).

    Returns
    -------
    int
        0; 2 for invalid arguments, parameters or ``hooks.errors``; ``hooks.finish``'s
        status; 128 + signal number if SIGINT/SIGTERM came before the node existed.
    """
    # first of all: a signal during the imports, rclpy.init or the node's construction
    # sets the flag instead of raising KeyboardInterrupt somewhere in the middle
    stop = threading.Event()
    caught: list[int] = list(_EARLY)      # a signal during the imports (_guard_startup)
    previous = _install_stop_handlers(stop, caught)
    if caught:
        stop.set()
    try:
        return _run(factory, list(sys.argv if args is None else args), prog, description,
                    hooks, stop, caught)
    finally:
        _restore_handlers(previous)


class NodeMain(Protocol):
    """A console script's ``main``: ``main(args=None) -> exit status``."""

    def __call__(self, args: Sequence[str] | None = None) -> int: ...


def node_main(factory: Callable[..., Any], prog: str, description: str) -> NodeMain:
    """The console-script ``main`` of a measurement node: :func:`run_node` without hooks.

    Parameters
    ----------
    factory : callable
        The node class (or what builds it), as for :func:`run_node`.
    prog, description : str
        The executable's name and its ``--help`` description.

    Returns
    -------
    NodeMain
        ``main(args=None)``: ``args`` the whole command line, program name first
        (default ``sys.argv``); returns :func:`run_node`'s exit status.
    """
    def main(args: Sequence[str] | None = None) -> int:
        return run_node(factory, args, prog=prog, description=description)

    main.__doc__ = f'Console script ``{prog}``: {description}'
    return main


def _command_line(argv: list[str], prog: str, description: str,
                  hooks: MainHooks) -> tuple[dict[str, Any], str]:
    """The factory's keyword arguments and the executor kind, from the non-ROS arguments."""
    from rclpy.utilities import remove_ros_args

    from .executors import EXECUTORS

    plain = remove_ros_args(argv)[1:]
    if hooks.cli is not None:
        return {'parameter_overrides': hooks.cli(plain)}, hooks.executor or EXECUTORS[0]
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog='ROS arguments: --ros-args --params-file config/cmm.yaml [-p name:=value] '
               '[-r __ns:=/ns]; parameters are documented in docs/nodes.md.')
    if hooks.executor is not None:
        parser.parse_args(plain)
        return {}, hooks.executor
    parser.add_argument('--executor', choices=EXECUTORS, default=EXECUTORS[0],
                        help='rclpy executor (default: events, the cheapest per callback; '
                             'see docs/performance.md)')
    return {}, str(parser.parse_args(plain).executor)


def _check_params_files(argv: list[str]) -> None:
    """Read every ``--params-file`` with the project's bounded YAML reader first: rcl's
    own parser took 77 s to refuse a 100,000-deep file; ours refuses it at once (aliases,
    depth, size: :mod:`cmm_ros.core.yaml_io`), as a ParameterError naming the file."""
    from ..core.yaml_io import read_yaml
    from .params import ParameterError
    for flag, path in zip(argv, argv[1:], strict=False):
        if flag == '--params-file':
            read_yaml(path, 'params file', ParameterError)


def _run(factory: Callable[..., Any], argv: list[str], prog: str, description: str,
         hooks: MainHooks, stop: threading.Event, caught: list[int]) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from .executors import make_executor
    from .params import ParameterError
    from .rclpy_adapter import rcl_error

    RCLError = rcl_error()
    try:
        _check_params_files(argv)  # before rcl parses them (remove_ros_args does)
        kwargs, kind = _command_line(argv, prog, description, hooks)
        if stop.is_set():
            return _interrupted(prog, caught)
        status = prepare_process(prog, argv)
        if status is not None:
            return status
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except ParameterError as exc:
        print(f'{prog}: invalid parameter {one_line(exc)}', file=sys.stderr)
        return 2
    except RCLError as exc:  # unreadable or malformed --params-file, bad --ros-args
        print(f'{prog}: invalid ROS arguments or params file: {one_line(exc)}',
              file=sys.stderr)
        return 2
    node = None
    executor = None
    status = 0
    try:
        try:
            node = factory(**kwargs)
        except ParameterError as exc:
            print(f'{prog}: invalid parameter {one_line(exc)}', file=sys.stderr)
            return 2
        except hooks.errors as exc:
            print(f'{prog}: error: {one_line(exc)}', file=sys.stderr)
            return 2
        executor = make_executor(kind)
        executor.add_node(node)
        if hooks.started is not None and not stop.is_set():
            hooks.started(node)
        # not executor.spin(): Jazzy's EventsExecutor.spin() busy-waits at 100 % CPU when
        # idle and does not return on shutdown; a bounded spin_once loop costs ~3 % idle
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
            if hooks.poll is not None and hooks.poll(node):
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:  # a second Ctrl-C during clean-up must not end in a traceback
            if node is not None and hooks.finish is not None:
                status = hooks.finish(node)
            if executor is not None:
                executor.shutdown()
            if node is not None:
                node.destroy_node()
        except KeyboardInterrupt:
            pass
        finally:
            rclpy.try_shutdown()
    if node is None and caught:
        return _interrupted(prog, caught)
    return status


def _interrupted(prog: str, caught: list[int]) -> int:
    """Stopped by a signal before the node existed: nothing was done."""
    signum = caught[0] if caught else signal.SIGINT
    print(f'{prog}: interrupted ({signal.Signals(signum).name}) before the node started',
          file=sys.stderr)
    return 128 + int(signum)


def _install_stop_handlers(stop: threading.Event, caught: list[int]) -> dict[int, Any]:
    """SIGINT/SIGTERM set ``stop`` and append to ``caught`` (then restore the defaults,
    so a second one interrupts)."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous

    def handler(signum: int, frame: Any) -> None:
        caught.append(signum)
        stop.set()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


def _restore_handlers(previous: dict[int, Any]) -> None:
    for sig, old in previous.items():
        signal.signal(sig, old if old is not None else signal.SIG_DFL)
