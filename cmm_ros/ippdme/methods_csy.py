"""The I++ DME coordinate-system methods: Set/GetCoordSystem, Set/GetCsyTransformation.

A mixin of :class:`~cmm_ros.ippdme.session.DmeCore` (the state is :class:`DmeBase`'s);
the chain of transformations is :class:`~cmm_ros.ippdme.csy.CsyChain`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from ._base import DmeBase, Out, handles
from .csy import CHAIN, Transformation
from .errors import DmeError
from .grammar import Command, fmt_number

__all__ = ['CsyMethods']

_SETTABLE_CSY = ('PartCsy', 'JogDisplayCsy', 'JogMoveCsy', 'SensorCsy', 'MoveableMachineCsy',
                 'MultipleArmCsy')


class CsyMethods(DmeBase):
    """SetCoordSystem, GetCoordSystem, SetCsyTransformation, GetCsyTransformation."""

    # from MotionMethods (the daemon)
    _daemon_shift: Callable[[], None]

    def _csy_arg(self, cmd: Command, n_args: int, usage: str) -> str:
        """The coordinate system named first of ``cmd``'s ``n_args`` arguments; 0502 with
        ``usage`` for another number of arguments."""
        if len(cmd.args) != n_args:
            raise DmeError(502, usage)
        return self._name_arg(cmd.args[0], cmd.name)

    @handles('SetCoordSystem')
    def _set_coord_system(self, cmd: Command, out: Out) -> None:
        name = self._csy_arg(cmd, 1, 'SetCoordSystem takes one system')
        if name not in CHAIN:
            raise DmeError(509, f'no coordinate system {name!r} (MachineCsy, '
                                'MultipleArmCsy, MoveableMachineCsy, PartCsy)')
        self.csy.active = name
        self._daemon_shift()

    @handles('GetCoordSystem')
    def _get_coord_system(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        out.data(f'CoordSystem({self.csy.active})')

    @handles('SetCsyTransformation')
    def _set_csy_transformation(self, cmd: Command, out: Out) -> None:
        name = self._csy_arg(cmd, 7, 'SetCsyTransformation(csy, X0, Y0, Z0, Theta, Psi, Phi)')
        if name not in _SETTABLE_CSY:
            raise DmeError(509, f'{name} has no settable transformation')
        v = [self._value(a, 'SetCsyTransformation') for a in cmd.args[1:]]
        if not all(math.isfinite(x) for x in v):
            raise DmeError(509, 'SetCsyTransformation: values must be finite')
        if not 0.0 <= v[3] <= 180.0:
            raise DmeError(1007, f'Theta {v[3]:g} outside 0..180')
        self.csy.levels[name] = Transformation.make(*v)
        if name in CHAIN:
            self._daemon_shift()

    @handles('GetCsyTransformation')
    def _get_csy_transformation(self, cmd: Command, out: Out) -> None:
        name = self._csy_arg(cmd, 1, 'GetCsyTransformation takes one system')
        if name == 'MachineCsy':
            t = Transformation()
        elif name in _SETTABLE_CSY:
            t = self.csy.levels[name]
        else:
            raise DmeError(509, f'no coordinate system {name!r}')
        out.data('GetCsyTransformation(' + ', '.join(fmt_number(x) for x in t.values()) + ')')
