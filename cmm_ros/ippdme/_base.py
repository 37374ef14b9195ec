"""What every I++ DME method group shares: the protocol state, the output, the arguments.

:class:`DmeBase` is the base of :class:`~cmm_ros.ippdme.session.DmeCore` and of its
method groups (:mod:`.methods_session`, :mod:`.methods_motion`, :mod:`.methods_tools`,
:mod:`.methods_csy`): it holds the state the handlers read and change (the session, the
error state, the tools and their properties, the coordinate systems, the report
definition, the daemon), sends lines to the client and parses the common arguments.
The queue, the threads and the transactions are :mod:`.session`'s. A handler names the
I++ DME methods it serves with :func:`handles`.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

from ..core.arrays import FloatArray
from .csy import CsyChain
from .errors import ERRORS, DmeError
from .grammar import Arg, Command, LineError, Name, Number, String, data, error_line
from .machine import Machine

__all__ = ['DME_METHODS', 'Daemon', 'DmeBase', 'Handler', 'Out', 'Txn', 'handles']


@dataclass
class Txn:
    """One transaction: its tag, the parsed command or the line error, its method."""

    tag: str
    command: Command | None
    error: LineError | None = None

    @property
    def method(self) -> str:
        if self.command is not None:
            return self.command.name
        return self.error.method if self.error is not None else ''


@dataclass
class Daemon:
    """A running OnMoveReportE daemon: its items, its period (s) and distance (mm)."""

    tag: str
    items: tuple[str, ...]
    period: float | None
    distance: float | None
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    last: FloatArray | None = None
    last_time: float = 0.0


class Out:
    """What a running handler may send: data lines and warnings (severity < 2)."""

    def __init__(self, core: DmeBase, txn: Txn):
        self.core = core
        self.txn = txn

    def data(self, body: str) -> None:
        self.core._emit(data(self.txn.tag, body))

    def warn(self, code: int, reason: str = '') -> None:
        self.core._emit_error(self.txn.tag, code, self.txn.method, reason)


Handler = Callable[[Command, Out], None]
_F = TypeVar('_F', bound=Callable[..., None])

#: The attribute :func:`handles` sets on a handler: the I++ DME methods it serves.
DME_METHODS = '_dme_methods'


def handles(*methods: str) -> Callable[[_F], _F]:
    """Mark a method group's handler ``(self, cmd, out)`` as the one of ``methods``.

    The core's handler table (:meth:`cmm_ros.ippdme.session.DmeCore._handler_table`)
    is every handler so marked, by the I++ DME method names given here.
    """
    def mark(fn: _F) -> _F:
        setattr(fn, DME_METHODS, methods)
        return fn
    return mark


class DmeBase:
    """The protocol state, the output and the argument helpers of the core.

    Parameters
    ----------
    machine : Machine
        What the commands move and probe.
    log : callable or None
        ``log(level, message)`` with level ``'info'``, ``'warn'`` or ``'error'``.
    """

    def __init__(self, machine: Machine, log: Callable[[str, str], None] | None = None):
        self.machine = machine
        self._log = log or (lambda level, msg: None)
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._sink: Callable[[str], None] | None = None
        self._on_line: Callable[[str, str], None] | None = None
        self._running_motion = False
        self.session_open = False
        self.error_state = False
        self.user_enabled = False
        self.report_items: tuple[str, ...] = ('X', 'Y', 'Z')
        self.csy = CsyChain()
        self.tool = 'Probe1'
        self.found_tool = 'UnDefTool'
        self._props: dict[str, dict[tuple[str, str], float]] = {}
        self._commanded: FloatArray | None = None  # MachineCsy, mm
        self._daemon: Daemon | None = None
        #: counters for /diagnostics: lines_in, lines_out, transactions, events,
        #: errors, error.NNNN, aborted, held, ...
        self.counts: Counter[str] = Counter()
        #: the last error answered: (code, reason)
        self.last_error: tuple[int, str] | None = None

    # ================================================================ output
    def _note(self, direction: str, line: str) -> None:
        if self._on_line is not None:
            self._on_line(direction, line)

    def _emit(self, line: str) -> None:
        with self._lock:
            self.counts['lines_out'] += 1
            self._note('out', line)
            if self._sink is not None:
                self._sink(line)

    def _emit_error(self, tag: str, code: int, method: str, reason: str = '') -> None:
        with self._lock:
            self.counts['errors'] += 1
            self.counts[f'error.{code:04d}'] += 1
            self.last_error = (code, reason)
            entry = ERRORS[code]
            level = 'warn' if entry.severity >= 2 else 'info'
            self._log(level, f'{tag} {method or "?"}: {code:04d} {entry.text}'
                             + (f' ({reason})' if reason else ''))
            self._emit(error_line(tag, code, method))

    # ================================================================ arguments
    @staticmethod
    def _no_args(cmd: Command) -> None:
        if cmd.args:
            raise DmeError(502, f'{cmd.name} takes no arguments')

    @staticmethod
    def _string_arg(cmd: Command) -> str:
        if len(cmd.args) != 1 or not isinstance(cmd.args[0], String):
            raise DmeError(502, f'{cmd.name} takes one string')
        return cmd.args[0].value

    @staticmethod
    def _name_arg(arg: Arg, what: str) -> str:
        if not isinstance(arg, Name):
            raise DmeError(509, f'{what}: expected a bare name, got {arg!r}')
        return arg.name

    @staticmethod
    def _value(arg: Arg, what: str) -> float:
        if not isinstance(arg, Number):
            raise DmeError(502, f'{what}: expected a number')
        return arg.value
