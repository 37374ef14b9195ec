"""The simulated stack's options, shared by ``cmm session`` and ``cmm measure``.

:func:`cmm_ros.session.run_session` and :func:`cmm_ros.session.measure.run_live` take
these as keyword arguments of the same names (``machine_seed`` for ``seed`` in
``run_live``) and pass them on to the stack (:func:`cmm_ros.session.stack.session_stack`)
through one :class:`StackOptions`; its attributes are their documentation.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from ..core.model.geometry import Geometry

__all__ = ['StackOptions']


@dataclass(frozen=True)
class StackOptions:
    """The simulated stack of a session: its machine, its rates, its executor.

    Attributes
    ----------
    seed : int
        ``simulator.seed``: the interferometer's noise, and the true geometry of the
        virtual machine (drawn around the configuration's nominal, as
        interferometer_node draws it) unless ``true_geometry`` is given.
    rate_hz : float, Hz
        Interferometer rate. ``cmm session`` uses 1 kHz (the standalone default), which
        the EventsExecutor keeps with zero loss (docs/performance.md); ``run_session``
        defaults to 200 Hz (for the SingleThreadedExecutor), ``run_live`` to 1 kHz.
    max_speed : float, m/s
        The driver's travel speed.
    noise_sigma : float, m
        Interferometer reading noise (also kinematics' noise part).
    executor : {'events', 'single'}
        Executor of the stack's nodes: rclpy's ``EventsExecutor`` (default; 5-10x
        cheaper per callback, docs/performance.md) or the ``SingleThreadedExecutor``.
        With ``'events'`` the extra nodes (the recorder) and the guard run on a
        ``SingleThreadedExecutor`` in a second thread of this process: Jazzy's
        EventsExecutor raises ``SystemError`` on subscription callbacks that take the
        message info, which the recorder needs for its receive timestamps, and the guard
        then dates requests without queueing behind the 1 kHz stream.
    true_geometry : Geometry, optional
        The virtual machine, given explicitly (``simulator.true_geometry: explicit``):
        the same machine can be measured with another configuration (e.g. calibrated
        parameters, or ``cmm demo``'s one machine for all its sessions), which a draw
        from the configured nominal would not give.
    viz : bool
        Also run ``viz_node`` (``viz/machine``, ``viz/probe`` markers, the contacts and
        the workpiece's nominal shapes; recorded).
    """

    seed: int = 0
    rate_hz: float = 200.0
    max_speed: float = 0.05
    noise_sigma: float = 1e-9
    executor: str = 'events'
    true_geometry: Geometry | None = None
    viz: bool = True

    def arguments(self) -> dict[str, Any]:
        """The options as the stack's keyword arguments (``session_stack``, ``live_stack``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
