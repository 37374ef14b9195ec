"""The machine the I++ DME server drives: the :class:`Machine` protocol and its types.

The protocol core (:mod:`.session`) works in the I++ units and systems (mm, s, the
current coordinate system); a Machine works in the stack's: metres and seconds in
``cmm_frame`` (z down, away from the frame), positions are the tool (tip-ball) centre.
Implementations: :class:`cmm_ros.ippdme.simulated.SimulatedMachine` (tests, benchmarks)
and the ROS one in :mod:`cmm_ros.nodes.ippdme_server` (through the stack's topics), both
on :class:`MachineBase` (the properties of the protocol).

A Machine method that fails raises :class:`MachineError` with the protocol error code
to answer (1008 target out of volume, 1006 surface not found, 2500 limit reached
during a move, 2504 collision, 1005 home failed, 0503 no answer from the stack) and a
reason for the log; a motion stopped by :meth:`Machine.abort` raises
:class:`MotionAborted`. Methods block until done; :meth:`Machine.abort` is called from
another thread and must be safe to call at any time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from ..core.arrays import FloatArray

__all__ = ['Machine', 'MachineBase', 'MachineError', 'MotionAborted', 'PropLimits', 'PtMeasHit',
           'PtMeasRequest', 'ToolLimits']


class MachineError(Exception):
    """A machine failure: ``code`` (I++ error code) and ``reason`` (for the log)."""

    def __init__(self, code: int, reason: str):
        self.code = int(code)
        self.reason = reason
        super().__init__(f'{self.code:04d}: {reason}')


class MotionAborted(Exception):
    """The motion was stopped by :meth:`Machine.abort`."""


@dataclass(frozen=True)
class PropLimits:
    """Def, Min and Max of one tool property, SI (m, m/s, m/s^2)."""

    default: float
    min: float
    max: float

    def __post_init__(self) -> None:
        if not self.min <= self.default <= self.max:
            raise ValueError(f'property limits need min <= default <= max, got {self}')


@dataclass(frozen=True)
class ToolLimits:
    """The tool properties' Def/Min/Max a machine supports (SI).

    ``retract`` may be negative (Retract < 0 means "back to the approach point").
    """

    goto_speed: PropLimits
    goto_accel: PropLimits
    ptmeas_speed: PropLimits
    ptmeas_accel: PropLimits
    approach: PropLimits
    search: PropLimits
    retract: PropLimits


@dataclass(frozen=True)
class PtMeasRequest:
    """One probing move in ``cmm_frame`` (m, m/s).

    ``nominal`` (3,): the expected tool (ball) centre at contact; ``direction`` (3,)
    unit, the outward surface normal (from the material towards the probe). Approach
    point ``A = nominal + approach * direction``, search end ``S = nominal - search *
    direction``, retract to ``C + retract * direction`` (``retract`` < 0: back to A).
    """

    nominal: FloatArray
    direction: FloatArray
    approach: float
    search: float
    retract: float
    speed: float
    accel: float
    goto_speed: float
    goto_accel: float


@dataclass(frozen=True)
class PtMeasHit:
    """A probing result: the latched tool (ball) centre ``centre`` (3,) m, ``cmm_frame``,
    and the probing direction ``direction`` (3,) unit, out of the material."""

    centre: FloatArray
    direction: FloatArray


@runtime_checkable
class Machine(Protocol):
    """What the I++ DME session needs from a machine (all SI, ``cmm_frame``)."""

    @property
    def tip_radius(self) -> float:
        """Tip-ball radius, m (the ``ER()`` of a report)."""
        ...

    @property
    def tool_limits(self) -> ToolLimits:
        """Def/Min/Max of GoToPar and PtMeasPar."""
        ...

    @property
    def homed(self) -> bool:
        """Whether the machine has been homed."""
        ...

    def home(self) -> None:
        """Move to the home position; MachineError(1005) on failure. An implementation
        may name it ``home_position`` (3,) m: the commanded position after Home."""
        ...

    def position(self) -> FloatArray:
        """Current tool centre (3,) m."""
        ...

    def goto(self, target: FloatArray, speed: float, accel: float) -> None:
        """Move the tool centre to ``target`` (3,) m; nothing moves if it is refused."""
        ...

    def ptmeas(self, request: PtMeasRequest) -> PtMeasHit:
        """Probe one point (approach, search, trigger, retract)."""
        ...

    def abort(self) -> None:
        """Stop all motion now; the running and every later motion raise MotionAborted
        until :meth:`clear_abort`."""
        ...

    def clear_abort(self) -> None:
        """Allow motion again after :meth:`abort`."""
        ...


class MachineBase:
    """The properties of the :class:`Machine` protocol, from what a machine is built with.

    Parameters
    ----------
    tip_radius : float, m
        The tip-ball radius a report gives as ``ER()``.
    limits : ToolLimits
        The tool properties' Def/Min/Max it supports (SI).

    Attributes
    ----------
    _homed : bool
        Whether it has been homed: False until its ``home()`` sets it.
    """

    def __init__(self, tip_radius: float, limits: ToolLimits):
        self._tip_radius = float(tip_radius)
        self._limits = limits
        self._homed = False

    @property
    def tip_radius(self) -> float:
        """Tip-ball radius, m."""
        return self._tip_radius

    @property
    def tool_limits(self) -> ToolLimits:
        """Def/Min/Max of GoToPar and PtMeasPar."""
        return self._limits

    @property
    def homed(self) -> bool:
        """Whether the machine has been homed."""
        return self._homed
