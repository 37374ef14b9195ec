"""The I++ DME 1.4.3 protocol state machine: transactions, queue, errors, methods.

:class:`DmeCore` takes client lines (bytes, from any transport) and sends server lines
to a *sink* (a callable taking one line without CR LF). It runs against a
:class:`~cmm_ros.ippdme.machine.Machine` and owns the protocol state: the session, the
error state, the tools and their properties, the coordinate systems, the report
definition and the daemon.

Threads: normal commands run one at a time, in order, on a worker thread (the FIFO
queue); event commands (``AbortE``, ``GetErrStatusE``, ``GetPropE``,
``OnMoveReportE``: E tags) run on a second thread at once, bypassing the queue; a
daemon (``OnMoveReportE``) has its own. :meth:`DmeCore.receive` never blocks. Every
line goes out under one lock, so the order rules hold: no ``#``/``!``/``%`` of a later
normal transaction before the ``%`` of an earlier one.

Flow control: at most ``queue_limit`` acknowledged transactions wait in the queue;
a normal line beyond that is *held* without its ``&`` until the queue has room (the
spec's flow control); :attr:`DmeCore.accepting` turns false once ``hold_limit`` lines
are held (or event commands wait), and the transport then stops reading until the
``on_ready`` callback fires.

Decisions where the spec is silent or the sources disagree (docs/ippdme.md): a
malformed line with a valid tag is a transaction that fails (``&``, ``!``, ``%``, in
queue order for a numeric tag); a line whose tag is unusable is answered by one
``E0000 !`` line; StartSession inside a session is 0008 (the spec); a target the
machine refuses before moving is 1008 (NIST; the spec's example shows 2500, which we
keep for a limit reached during a move); after a severity >= 2 error every pending
transaction gets ``! Error(2, 0006, ...)`` and ``%``; AbortE and EndSession also run in
the error state; a 0514 answer does not abort the pending transactions (a queued

Layout: this module holds the transport side, the queue, the threads, the transactions
and the error state (and AbortE, which drives them); the methods are mixins, one module
a group: :mod:`.methods_session` (session, errors), :mod:`.methods_motion` (Home, GoTo,
PtMeas, the reports, the daemon), :mod:`.methods_tools` (tools and their properties)
and :mod:`.methods_csy` (coordinate systems); :mod:`._base` holds the state they share,
the output and the argument helpers.
"""

from __future__ import annotations

import threading
import traceback
from collections import deque
from collections.abc import Callable

from ._base import DME_METHODS, Handler, Out, Txn, handles
from .errors import ERRORS, DmeError
from .grammar import (
    SERVER_TAG,
    Command,
    LineError,
    ack,
    complete,
    is_event_tag,
    parse_command,
)
from .machine import Machine, MachineError, MotionAborted
from .methods_csy import CsyMethods
from .methods_motion import MotionMethods
from .methods_session import DME_VERSION, SessionMethods
from .methods_tools import TOOLS, ToolMethods

__all__ = ['DmeCore', 'DME_VERSION', 'EVENT_METHODS', 'UNSUPPORTED', 'TOOLS']

#: Methods that carry an E tag and bypass the queue.
EVENT_METHODS = frozenset({'AbortE', 'GetErrStatusE', 'GetPropE', 'OnMoveReportE'})

#: I++ DME methods this server does not implement (answered 0501).
UNSUPPORTED = frozenset({
    'AlignPart', 'AlignTool', 'ReQualify', 'LockAxis', 'OnScanReport', 'ScanOnCircle',
    'ScanOnCircleHint', 'ScanOnLine', 'ScanOnLineHint', 'ScanOnCurve', 'ScanOnCurveHint',
    'ScanOnCurveDensity', 'ScanOnHelix', 'ScanUnknownHint', 'ScanUnknownDensity',
    'ScanInPlaneEndIsSphere', 'ScanInPlaneEndIsPlane', 'ScanInPlaneEndIsCyl',
    'ScanInCylEndIsSphere', 'ScanInCylEndIsPlane', 'SaveActiveCoordSystem',
    'LoadCoordSystem', 'DeleteCoordSystem', 'EnumCoordSystems',
    'GetNamedCsyTransformation', 'SaveNamedCsyTransformation', 'SetProbeParameters',
    'EnumToolCollection', 'EnumAllToolCollections', 'OpenToolCollection', 'IsTouchEnabled',
    'CenterPart', 'TiltPart', 'TiltCenterPart', 'RotateTable', 'SetAvoidanceVolume',
    'GetDMEInfo', 'EnableCollisionDetection', 'DisableCollisionDetection',
    'FormScan', 'AlignAndCenter',
})

_CONTEXT_ONLY = ('X', 'Y', 'Z', 'Tool.A', 'Tool.B', 'Tool.C', 'IJK', 'ER', 'Q', 'R',
                 'Time', 'Dis')


class DmeCore(SessionMethods, MotionMethods, ToolMethods, CsyMethods):
    """The I++ DME server's protocol core; see the module docstring.

    Parameters
    ----------
    machine : Machine
        What the commands move and probe.
    queue_limit : int
        Acknowledged transactions that may wait (>= 1).
    hold_limit : int
        Lines held without ``&`` before :attr:`accepting` turns false (>= 1).
    log : callable or None
        ``log(level, message)`` with level ``'info'``, ``'warn'`` or ``'error'``.
    abort_timeout : float
        How long AbortE and a disconnect wait for the running command to stop, s.
    """

    def __init__(self, machine: Machine, *, queue_limit: int = 64, hold_limit: int = 16,
                 log: Callable[[str, str], None] | None = None,
                 abort_timeout: float = 30.0):
        if int(queue_limit) < 1:
            raise ValueError(f'queue_limit must be >= 1, got {queue_limit}')
        if int(hold_limit) < 1:
            raise ValueError(f'hold_limit must be >= 1, got {hold_limit}')
        super().__init__(machine, log)
        self.queue_limit = int(queue_limit)
        self.hold_limit = int(hold_limit)
        self.abort_timeout = float(abort_timeout)
        self._on_ready: Callable[[], None] | None = None
        self._queue: deque[Txn] = deque()
        self._held: deque[Txn] = deque()
        self._events: deque[tuple[Txn, Handler | None]] = deque()
        self._running: Txn | None = None
        self._aborting = False
        self._closed = False
        self._handlers: dict[str, Handler] = self._handler_table()
        for t in (*TOOLS, 'BaseTool'):
            self._reset_tool(t)
        self._worker = threading.Thread(target=self._work, name='ippdme-queue', daemon=True)
        self._eventer = threading.Thread(target=self._work_events, name='ippdme-events',
                                         daemon=True)
        self._worker.start()
        self._eventer.start()

    # ================================================================ connection
    def attach(self, sink: Callable[[str], None], on_ready: Callable[[], None] | None = None,
               on_line: Callable[[str, str], None] | None = None) -> None:
        """A client connected: its lines go to ``sink``; ``on_ready()`` when
        :attr:`accepting` turns true again; ``on_line(direction, line)`` sees every line
        in (``'in'``) and out (``'out'``) for the transcript."""
        with self._lock:
            self._sink = sink
            self._on_ready = on_ready
            self._on_line = on_line

    def detach(self) -> None:
        """The client disconnected: stop the motion, drop its transactions, end the session.

        Blocks until the running command stopped (bounded by ``abort_timeout``).
        """
        with self._cond:
            had_client = self._sink is not None
            self._sink = None
            self._on_ready = None
            self._queue.clear()
            self._held.clear()
            self._events.clear()
            busy = self._running is not None
            self._aborting = True
            self._stop_daemon_locked()
        if busy:
            self.machine.abort()
        with self._cond:
            self._cond.wait_for(lambda: self._running is None, self.abort_timeout)
            self._aborting = False
            self.session_open = False
            self.error_state = False
            self._cond.notify_all()
        self.machine.clear_abort()
        self._on_line = None
        if had_client:
            self._log('info', 'client gone' + (': motion stopped' if busy else ''))

    def close(self) -> None:
        """Stop the threads (the core cannot be used afterwards)."""
        self.detach()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._worker.join(5.0)
        self._eventer.join(5.0)

    @property
    def accepting(self) -> bool:
        """Whether the transport should read more lines (False: hold the input)."""
        with self._lock:
            return len(self._held) < self.hold_limit and len(self._events) < self.hold_limit

    def idle(self) -> bool:
        """Nothing queued, held, running or waiting to run."""
        with self._lock:
            return not (self._queue or self._held or self._events or self._running
                        or self._aborting)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until :meth:`idle` (bounded); whether it became idle."""
        with self._cond:
            return self._cond.wait_for(self.idle, timeout)

    # ================================================================ input
    def receive(self, raw: bytes) -> None:
        """One client line: the bytes before its LF (the CR of CR LF included).

        A line not ending in CR (a bare LF), a CR or LF inside it or any byte outside
        32..126 is 0007 (illegal character).
        """
        with self._cond:
            self.counts['lines_in'] += 1
            if raw.endswith(b'\r'):
                body = raw[:-1]
                terminator_ok = True
            else:
                body = raw
                terminator_ok = False
            text = body.decode('latin-1')
            self._note('in', text)
            try:
                if not terminator_ok:
                    cmd = parse_command(text)  # a worse error first, else 0007 below
                    raise LineError(7, cmd.tag, cmd.name, 'line ends in LF without CR')
                cmd = parse_command(text)
            except LineError as exc:
                self.counts['malformed'] += 1
                self._line_error(exc)
                return
            self._route(cmd)

    def receive_overlong(self, prefix: bytes) -> None:
        """The transport dropped a line longer than the limit (given its first bytes)."""
        with self._cond:
            self.counts['lines_in'] += 1
            self.counts['overlong'] += 1
            self._note('in', prefix[:80].decode('latin-1') + '...')
            self._emit_error(SERVER_TAG, 8, 'Line', 'line longer than 65536 characters')
            self._enter_error_state()

    def _line_error(self, exc: LineError) -> None:
        if exc.tag == SERVER_TAG:
            self._emit_error(SERVER_TAG, exc.code, exc.method or 'Line', exc.reason)
            if ERRORS[exc.code].severity >= 2:
                self._enter_error_state()
            return
        txn = Txn(exc.tag, None, exc)
        if is_event_tag(exc.tag):
            self._queue_event(txn, None)
        else:
            self._admit(txn)

    def _route(self, cmd: Command) -> None:
        name = cmd.name
        if cmd.is_event != (name in EVENT_METHODS) and (name in self._handlers
                                                         or name in EVENT_METHODS):
            kind = 'an event' if name in EVENT_METHODS else 'a normal'
            self.counts['malformed'] += 1
            self._emit_error(SERVER_TAG, 1, name, f'{name} is {kind} command: tag {cmd.tag}')
            self._enter_error_state()
            return
        txn = Txn(cmd.tag, cmd)
        if cmd.is_event:
            self._queue_event(txn, self._handlers.get(name))
        else:
            self._admit(txn)

    def _admit(self, txn: Txn) -> None:
        if len(self._queue) < self.queue_limit and not self._held:
            self._queue.append(txn)
            self._emit(ack(txn.tag))
            self._cond.notify_all()
        else:
            self._held.append(txn)
            self.counts['held'] += 1

    def _queue_event(self, txn: Txn, handler: Handler | None) -> None:
        self.counts['events'] += 1
        self._emit(ack(txn.tag))
        self._events.append((txn, handler))
        self._cond.notify_all()

    def _refill(self) -> None:
        """Acknowledge held lines while the queue has room (under the lock)."""
        was_full = not (len(self._held) < self.hold_limit)
        while self._held and len(self._queue) < self.queue_limit:
            txn = self._held.popleft()
            self._queue.append(txn)
            self._emit(ack(txn.tag))
        if was_full and len(self._held) < self.hold_limit and self._on_ready is not None:
            self._on_ready()
        self._cond.notify_all()

    # ================================================================ error state
    def _enter_error_state(self) -> None:
        """Severity >= 2: the error state; every pending transaction is aborted."""
        with self._lock:
            self.error_state = True
            self._abort_pending()

    def _abort_pending(self) -> None:
        while self._queue:
            txn = self._queue.popleft()
            self.counts['aborted'] += 1
            self._emit_error(txn.tag, 6, txn.method, 'pending when an error occurred')
            self._emit(complete(txn.tag))
        self._refill()

    # ================================================================ execution
    def _work(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closed or (self._queue and not
                                                             self._aborting))
                if self._closed:
                    return
                txn = self._queue.popleft()
                self._running = txn
                self._refill()
            try:
                self._execute(txn, self._handlers.get(txn.method) if txn.command else None)
            finally:
                with self._cond:
                    self._running = None
                    self._running_motion = False
                    self._cond.notify_all()

    def _work_events(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closed or bool(self._events))
                if self._closed:
                    return
                txn, handler = self._events.popleft()
                was_full = not len(self._events) + 1 < self.hold_limit
                if was_full and self._on_ready is not None:
                    self._on_ready()
            self._execute(txn, handler)
            with self._cond:
                self._cond.notify_all()

    def _gate(self, txn: Txn) -> None:
        """The checks before a command runs: session, error state, homing."""
        name = txn.method
        if txn.error is not None:
            raise DmeError(txn.error.code, txn.error.reason)
        if name in UNSUPPORTED:
            raise DmeError(501, f'{name} is not supported')
        if name not in self._handlers:
            if name in _CONTEXT_ONLY:
                raise DmeError(508, f'{name}() is valid only inside Get or a report')
            raise DmeError(507, f'unknown command {name!r}')
        if name == 'AbortE':
            return
        if not self.session_open and name not in ('StartSession', 'EndSession'):
            raise DmeError(507, 'no session is open (StartSession first)')
        if self.error_state and name not in ('GetErrStatusE', 'GetXtdErrStatus',
                                             'ClearAllErrors', 'EndSession', 'StartSession'):
            raise DmeError(514, 'in the error state')
        if name in ('GoTo', 'PtMeas') and not self.machine.homed:
            raise DmeError(507, f'{name} before Home')

    def _execute(self, txn: Txn, handler: Handler | None) -> None:
        out = Out(self, txn)
        failed: int | None = None
        with self._lock:
            self.counts['transactions'] += 1
        try:
            self._gate(txn)
            assert handler is not None and txn.command is not None
            handler(txn.command, out)
        except DmeError as exc:
            failed = exc.code
            self._emit_error(txn.tag, exc.code, txn.method, exc.reason)
        except MachineError as exc:
            code = exc.code if exc.code in ERRORS else 511
            failed = code
            self._emit_error(txn.tag, code, txn.method, exc.reason)
        except MotionAborted:
            failed = 6
            with self._lock:
                self.counts['aborted'] += 1
            self._emit_error(txn.tag, 6, txn.method, 'stopped by AbortE or a disconnect')
        except Exception as exc:  # a server bug must not kill the server: 0511
            failed = 511
            self._log('error', f'{txn.tag} {txn.method}: internal error: {exc!r}\n'
                               + traceback.format_exc())
            self._emit_error(txn.tag, 511, txn.method, f'internal error {exc!r}')
        with self._lock:
            self._emit(complete(txn.tag))
            if failed is not None and ERRORS[failed].severity >= 2 and failed != 514:
                self.error_state = True
                if not (txn.command is not None and txn.command.is_event
                        and txn.method == 'AbortE'):
                    self._abort_pending()

    # ================================================================ abort
    @handles('AbortE')
    def _abort(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        with self._cond:
            self._aborting = True
            busy = self._running is not None
        try:
            if busy:
                self.machine.abort()
            with self._cond:
                if not self._cond.wait_for(lambda: self._running is None, self.abort_timeout):
                    self._log('error', f'AbortE: the running command did not stop within '
                                       f'{self.abort_timeout:g} s')
                self._abort_pending()
                self.error_state = True
        finally:
            with self._cond:
                self._aborting = False
                self._cond.notify_all()
        self._log('warn', 'AbortE: motion stopped, pending transactions aborted')

    # ================================================================ handlers
    def _handler_table(self) -> dict[str, Handler]:
        """Every handler of the method groups, by the I++ DME method it serves
        (:func:`~._base.handles`)."""
        table: dict[str, Handler] = {}
        for cls in reversed(type(self).__mro__):
            for attr, fn in vars(cls).items():
                for method in getattr(fn, DME_METHODS, ()):
                    table[method] = getattr(self, attr)
        return table
