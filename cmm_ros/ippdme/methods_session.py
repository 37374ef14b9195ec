"""The I++ DME session methods: StartSession, EndSession, the state queries, errors.

A mixin of :class:`~cmm_ros.ippdme.session.DmeCore` (the state is :class:`DmeBase`'s).
"""

from __future__ import annotations

from collections.abc import Callable

from ._base import Daemon, DmeBase, Out, handles
from .errors import ERRORS, DmeError
from .grammar import Command, Number

__all__ = ['DME_VERSION', 'STATE_QUERIES', 'SessionMethods']

DME_VERSION = '1.4.3'

#: The state queries (no arguments) and the items of the data lines each answers, in
#: order: ``DMEVersion("1.4.3")``, ``GetMachineClass("CartCMM")``, ``ErrStatus(0|1)``,
#: ``IsHomed(0|1)``, ``IsUserEnabled(0|1)``.
STATE_QUERIES: dict[str, tuple[str, ...]] = {
    'GetDMEVersion': ('DMEVersion',), 'GetMachineClass': ('GetMachineClass',),
    'GetErrStatusE': ('ErrStatus',), 'IsHomed': ('IsHomed',),
    'IsUserEnabled': ('IsUserEnabled',),
    'GetXtdErrStatus': ('IsHomed', 'IsUserEnabled', 'ErrStatus')}


class SessionMethods(DmeBase):
    """StartSession, EndSession, the state queries (:data:`STATE_QUERIES`) and the error
    methods."""

    # from MotionMethods (the daemon)
    _stop_daemon_locked: Callable[[], Daemon | None]

    @handles('StartSession')
    def _start_session(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        with self._lock:
            if self.session_open:
                raise DmeError(8, 'a session is already open')
            self.session_open = True
            self.error_state = False
            self.report_items = ('X', 'Y', 'Z')
            self._stop_daemon_locked()
        self.machine.clear_abort()

    @handles('EndSession')
    def _end_session(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        with self._lock:
            self._stop_daemon_locked()
            self.session_open = False

    @handles(*STATE_QUERIES)
    def _state_query(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        values = {'DMEVersion': f'"{DME_VERSION}"', 'GetMachineClass': '"CartCMM"',
                  'ErrStatus': int(self.error_state), 'IsHomed': int(self.machine.homed),
                  'IsUserEnabled': int(self.user_enabled)}
        for item in STATE_QUERIES[cmd.name]:
            out.data(f'{item}({values[item]})')

    @handles('ClearAllErrors')
    def _clear_all_errors(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        with self._lock:
            self.error_state = False
        self.machine.clear_abort()

    @handles('GetErrorInfo')
    def _error_info(self, cmd: Command, out: Out) -> None:
        if len(cmd.args) != 1 or not isinstance(cmd.args[0], Number):
            raise DmeError(502, 'GetErrorInfo takes one error number')
        v = cmd.args[0].value
        if v != int(v) or int(v) not in ERRORS:
            out.warn(504, f'no error {cmd.args[0].text}')
            return
        out.data(f'"{ERRORS[int(v)].text}"')
