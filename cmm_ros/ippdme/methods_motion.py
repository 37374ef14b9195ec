"""The I++ DME motion methods: Home, Get, GoTo, PtMeas, the reports and the daemon.

A mixin of :class:`~cmm_ros.ippdme.session.DmeCore` (the state is :class:`DmeBase`'s).
Positions are MachineCsy in mm inside the core (:mod:`.csy`); the machine is driven in
its frame in m. The daemon (``OnMoveReportE``) reports on its own thread, at most
10 lines per second.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from ..core.arrays import FloatArray
from ._base import Daemon, DmeBase, Out, handles
from .csy import frame_dir_to_machine, frame_to_machine, machine_dir_to_frame, machine_to_frame
from .errors import DmeError
from .grammar import Call, Command, Name, data, fmt_number, is_event_tag
from .machine import MachineError, PtMeasRequest

__all__ = ['MotionMethods']

_ITEMS_GET = ('X', 'Y', 'Z', 'Tool.A', 'Tool.B', 'Tool.C')
_ITEMS_REPORT = (*_ITEMS_GET, 'IJK', 'ER')
_MIN_DAEMON_PERIOD = 0.1  # s: at most 10 lines per second


class MotionMethods(DmeBase):
    """Home, the user enable, Get, GoTo, PtMeas, OnPtMeasReport and the daemon (IsHomed
    and IsUserEnabled are :data:`.methods_session.STATE_QUERIES`)."""

    # ================================================================ positions
    def _position_machine(self) -> FloatArray:
        """The tool centre in MachineCsy, mm."""
        p = np.asarray(self.machine.position(), dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise MachineError(503, 'no valid machine position')
        return frame_to_machine(p)

    def _commanded_machine(self) -> FloatArray:
        if self._commanded is None:
            return self._position_machine()
        return self._commanded.copy()

    def _item_values(self, items: tuple[str, ...], pos_csy: FloatArray,
                     dir_csy: FloatArray | None = None) -> str:
        parts = []
        for it in items:
            if it in ('X', 'Y', 'Z'):
                parts.append(f'{it}({fmt_number(pos_csy["XYZ".index(it)])})')
            elif it in ('Tool.A', 'Tool.B', 'Tool.C'):
                parts.append(f'{it}({fmt_number(0.0)})')
            elif it == 'IJK':
                assert dir_csy is not None
                parts.append('IJK(' + ', '.join(fmt_number(c) for c in dir_csy) + ')')
            elif it == 'ER':
                parts.append(f'ER({fmt_number(self.machine.tip_radius * 1000.0)})')
        return ', '.join(parts)

    def _items(self, cmd: Command, allowed: tuple[str, ...], code: int) -> tuple[str, ...]:
        names: list[str] = []
        for a in cmd.args:
            if not isinstance(a, Call):
                raise DmeError(code, f'{cmd.name}: expected items like X(), got {a!r}')
            if a.args:
                raise DmeError(code, f'{cmd.name}: {a.name}() takes no value here')
            if a.name not in allowed:
                if a.name in ('IJK', 'ER', 'Q') and cmd.name == 'Get':
                    raise DmeError(508, f'{a.name}() is valid only in report definitions')
                raise DmeError(code, f'{cmd.name}: {a.name}() is not supported here')
            if a.name in names:
                raise DmeError(code, f'{cmd.name}: {a.name}() given twice')
            names.append(a.name)
        if not names:
            raise DmeError(502, f'{cmd.name} needs at least one item')
        return tuple(names)

    # ================================================================ machine
    @handles('Home')
    def _home(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        self.user_enabled = False
        self._motion(True)
        try:
            self.machine.home()
        except MachineError as exc:
            if exc.code in (1005, 503, 500):
                raise
            raise MachineError(1005, exc.reason) from None
        home = getattr(self.machine, 'home_position', None)
        self._commanded = (frame_to_machine(np.asarray(home, dtype=float)) if home is not None
                           else self._position_machine())

    def _motion(self, on: bool) -> None:
        with self._lock:
            self._running_motion = on

    @handles('EnableUser')
    def _enable_user(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        self.user_enabled = True

    @handles('DisableUser')
    def _disable_user(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        self.user_enabled = False

    @handles('Get')
    def _get(self, cmd: Command, out: Out) -> None:
        for a in cmd.args:
            if isinstance(a, Call) and a.name == 'R':
                raise DmeError(509, 'R() exists only on a machine with a rotary table')
        items = self._items(cmd, _ITEMS_GET, 509)
        self._check_tool_defined()
        pos = self.csy.to_csy(self._position_machine())
        out.data(self._item_values(items, pos))

    def _check_tool_defined(self) -> None:
        if self.tool == 'UnDefTool':
            raise DmeError(1503, 'the active tool is UnDefTool')

    def _axes(self, cmd: Command, ijk_ok: bool) -> tuple[dict[int, float], FloatArray | None]:
        axes: dict[int, float] = {}
        ijk: FloatArray | None = None
        for a in cmd.args:
            if not isinstance(a, Call):
                raise DmeError(502, f'{cmd.name}: expected X(x), Y(y), Z(z), got {a!r}')
            if a.name in ('X', 'Y', 'Z'):
                i = 'XYZ'.index(a.name)
                if i in axes or len(a.args) != 1:
                    raise DmeError(502, f'{cmd.name}: {a.name} needs one value, once')
                v = self._value(a.args[0], a.name)
                if not math.isfinite(v):
                    raise DmeError(509, f'{cmd.name}: {a.name} is not finite')
                axes[i] = v
            elif a.name == 'IJK' and ijk_ok:
                if ijk is not None or len(a.args) != 3:
                    raise DmeError(502, f'{cmd.name}: IJK needs three values, once')
                ijk = np.array([self._value(x, 'IJK') for x in a.args])
                if not np.all(np.isfinite(ijk)):
                    raise DmeError(509, f'{cmd.name}: IJK is not finite')
            else:
                raise DmeError(509 if a.name == 'IJK' else 502,
                               f'{cmd.name}: {a.name}() is not allowed here')
        if not axes:
            raise DmeError(502, f'{cmd.name} needs at least one of X, Y, Z')
        return axes, ijk

    def _target(self, axes: dict[int, float]) -> FloatArray:
        """The commanded point with the given axes replaced, MachineCsy mm."""
        base = self.csy.to_csy(self._commanded_machine())
        for i, v in axes.items():
            base[i] = v
        return self.csy.from_csy(base)

    def _prop(self, block: str, name: str) -> float:
        return self._props[self.tool][(block, name)]

    @handles('GoTo')
    def _goto(self, cmd: Command, out: Out) -> None:
        axes, _ = self._axes(cmd, ijk_ok=False)
        self._check_tool_defined()
        target = self._target(axes)
        self.user_enabled = False
        self._motion(True)
        self.machine.goto(machine_to_frame(target), self._prop('GoToPar', 'Speed') / 1000.0,
                          self._prop('GoToPar', 'Accel') / 1000.0)
        self._commanded = target

    @handles('PtMeas')
    def _ptmeas(self, cmd: Command, out: Out) -> None:
        axes, ijk = self._axes(cmd, ijk_ok=True)
        if self.tool == 'NoTool':
            raise DmeError(507, 'NoTool cannot measure')
        self._check_tool_defined()
        nominal = self._target(axes)          # MachineCsy mm
        if ijk is not None:
            norm = float(np.linalg.norm(ijk))
            if norm < 1e-12:
                raise DmeError(1010, 'IJK is the zero vector')
            v = self.csy.dir_from_csy(ijk / norm)
        else:
            d = self._commanded_machine() - nominal
            norm = float(np.linalg.norm(d))
            if norm < 1e-9:
                raise DmeError(1010, 'no IJK and the nominal point is the current position')
            v = d / norm
        p = self._prop
        request = PtMeasRequest(
            nominal=machine_to_frame(nominal), direction=machine_dir_to_frame(v),
            approach=p('PtMeasPar', 'Approach') / 1000.0, search=p('PtMeasPar', 'Search') / 1000.0,
            retract=p('PtMeasPar', 'Retract') / 1000.0, speed=p('PtMeasPar', 'Speed') / 1000.0,
            accel=p('PtMeasPar', 'Accel') / 1000.0, goto_speed=p('GoToPar', 'Speed') / 1000.0,
            goto_accel=p('GoToPar', 'Accel') / 1000.0)
        self.user_enabled = False
        self._motion(True)
        try:
            hit = self.machine.ptmeas(request)
        finally:
            try:
                self._commanded = self._position_machine()
            except MachineError:
                self._commanded = None
        centre = self.csy.to_csy(frame_to_machine(np.asarray(hit.centre, dtype=float)))
        direction = self.csy.dir_to_csy(frame_dir_to_machine(np.asarray(hit.direction,
                                                                        dtype=float)))
        out.data(self._item_values(self.report_items, centre, direction))

    @handles('OnPtMeasReport')
    def _on_ptmeas_report(self, cmd: Command, out: Out) -> None:
        for a in cmd.args:
            if isinstance(a, Call) and a.name in ('Q', 'R'):
                raise DmeError(509, f'{a.name}() is not reported by this server')
        items = self._items(cmd, _ITEMS_REPORT, 510)
        self.report_items = items

    # ================================================================ daemons
    @handles('OnMoveReportE')
    def _on_move_report(self, cmd: Command, out: Out) -> None:
        period: float | None = None
        distance: float | None = None
        rest = []
        for a in cmd.args:
            if isinstance(a, Call) and a.name in ('Time', 'Dis'):
                if len(a.args) != 1:
                    raise DmeError(502, f'{a.name} needs one value')
                v = self._value(a.args[0], a.name)
                if a.name == 'Time':
                    if period is not None or not v >= _MIN_DAEMON_PERIOD or not math.isfinite(v):
                        raise DmeError(510, f'Time must be >= {_MIN_DAEMON_PERIOD} s, once')
                    period = v
                else:
                    if distance is not None or not v >= 0 or not math.isfinite(v):
                        raise DmeError(510, 'Dis must be >= 0 mm, once')
                    distance = v
            else:
                rest.append(a)
        if period is None and distance is None:
            raise DmeError(502, 'OnMoveReportE needs Time(s) or Dis(d)')
        items = self._items(Command(cmd.tag, cmd.name, tuple(rest)), _ITEMS_GET, 510)
        with self._lock:
            if self._daemon is not None:
                raise DmeError(515, f'daemon {self._daemon.tag} runs')
            d = Daemon(cmd.tag, items, period, distance)
            d.thread = threading.Thread(target=self._daemon_loop, args=(d,),
                                        name=f'ippdme-daemon-{cmd.tag}', daemon=True)
            self._daemon = d
        d.thread.start()

    def _daemon_loop(self, d: Daemon) -> None:
        step = min(0.05, (d.period or 0.1) / 2)
        while not d.stop.wait(step):
            try:
                pos = self.csy.to_csy(self._position_machine())
            except MachineError:
                continue
            now = time.monotonic()
            if now - d.last_time < _MIN_DAEMON_PERIOD:
                continue
            moved = d.last is None or (d.distance is not None
                                       and float(np.linalg.norm(pos - d.last)) > d.distance)
            timed = (d.period is not None and now - d.last_time >= d.period
                     and self._running_motion)
            if moved or timed:
                self._daemon_report(d, pos, now)

    def _daemon_report(self, d: Daemon, pos: FloatArray, now: float) -> None:
        with self._lock:
            if d.stop.is_set() or self._daemon is not d:
                return
            d.last = pos
            d.last_time = now
            self.counts['daemon_reports'] += 1
            self._emit(data(d.tag, self._item_values(d.items, pos)))

    def _daemon_shift(self) -> None:
        """One report when the position changes without motion (csy or tool change)."""
        d = self._daemon
        if d is None:
            return
        try:
            pos = self.csy.to_csy(self._position_machine())
        except MachineError:
            return
        self._daemon_report(d, pos, time.monotonic())

    def _stop_daemon_locked(self) -> Daemon | None:
        d = self._daemon
        if d is not None:
            d.stop.set()
            self._daemon = None
        return d

    @handles('StopDaemon')
    def _stop_daemon(self, cmd: Command, out: Out) -> None:
        if len(cmd.args) != 1 or not isinstance(cmd.args[0], Name) \
                or not is_event_tag(cmd.args[0].name):
            raise DmeError(502, 'StopDaemon takes one event tag, e.g. StopDaemon(E0030)')
        tag = cmd.args[0].name
        with self._lock:
            if self._daemon is None or self._daemon.tag != tag:
                raise DmeError(513, f'no daemon {tag}')
            self._stop_daemon_locked()

    @handles('StopAllDaemons')
    def _stop_all_daemons(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        with self._lock:
            if self._stop_daemon_locked() is None:
                out.warn(512, 'no daemon runs')
