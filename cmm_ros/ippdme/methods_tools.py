"""The I++ DME tool and property methods: EnumTools, ChangeTool, GetProp, SetProp, ...

A mixin of :class:`~cmm_ros.ippdme.session.DmeCore` (the state is :class:`DmeBase`'s).
Each tool has its own GoToPar and PtMeasPar values (``Act``), reset to the machine's
defaults on ChangeTool; the machine's :attr:`~cmm_ros.ippdme.machine.Machine.tool_limits`
give ``Def``, ``Min`` and ``Max`` (SI there, mm units on the wire).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ._base import DmeBase, Out, handles
from .errors import DmeError
from .grammar import Call, Command, fmt_number

__all__ = ['TOOLS', 'ToolMethods']

#: Listed tools (EnumTools order); BaseTool and UnDefTool are hidden.
TOOLS: tuple[str, ...] = ('RefTool', 'NoTool', 'Probe1')

#: property name -> (block, key into the limits)
_PROPS: dict[str, tuple[str, ...]] = {
    'GoToPar': ('Speed', 'Accel'),
    'PtMeasPar': ('Speed', 'Accel', 'Approach', 'Search', 'Retract'),
}
_LIMIT_FIELDS = {('GoToPar', 'Speed'): 'goto_speed', ('GoToPar', 'Accel'): 'goto_accel',
                 ('PtMeasPar', 'Speed'): 'ptmeas_speed', ('PtMeasPar', 'Accel'): 'ptmeas_accel',
                 ('PtMeasPar', 'Approach'): 'approach', ('PtMeasPar', 'Search'): 'search',
                 ('PtMeasPar', 'Retract'): 'retract'}


class ToolMethods(DmeBase):
    """EnumTools, FindTool, ChangeTool, SetTool, GetChangeToolAction and the properties."""

    # from MotionMethods (the daemon)
    _daemon_shift: Callable[[], None]

    def _limits(self) -> dict[tuple[str, str], tuple[float, float, float]]:
        """(block, name) -> (Def, Min, Max) in mm units."""
        lim = self.machine.tool_limits
        out = {}
        for key, fld in _LIMIT_FIELDS.items():
            p = getattr(lim, fld)
            out[key] = (p.default * 1000.0, p.min * 1000.0, p.max * 1000.0)
        return out

    def _reset_tool(self, tool: str) -> None:
        self._props[tool] = {k: v[0] for k, v in self._limits().items()}

    def _known_tool(self, name: str, code_undef: int = 1503) -> str:
        if name == 'UnDefTool':
            raise DmeError(code_undef, 'UnDefTool')
        if name not in TOOLS and name != 'BaseTool':
            raise DmeError(1502, f'no tool {name!r}')
        return name

    @handles('EnumTools')
    def _enum_tools(self, cmd: Command, out: Out) -> None:
        self._no_args(cmd)
        for t in TOOLS:
            out.data(f'"{t}"')

    @handles('FindTool')
    def _find_tool(self, cmd: Command, out: Out) -> None:
        name = self._string_arg(cmd)
        try:
            self.found_tool = self._known_tool(name)
        except DmeError:
            self.found_tool = 'UnDefTool'
            raise

    def _tool_to_set(self, cmd: Command) -> str:
        """The known tool that ChangeTool or SetTool names (never BaseTool)."""
        name = self._string_arg(cmd)
        if name == 'BaseTool':
            raise DmeError(509, f'{cmd.name} to BaseTool')
        return self._known_tool(name)

    @handles('ChangeTool')
    def _change_tool(self, cmd: Command, out: Out) -> None:
        self.tool = self._tool_to_set(cmd)
        self._reset_tool(self.tool)
        self._daemon_shift()

    @handles('SetTool')
    def _set_tool(self, cmd: Command, out: Out) -> None:
        self.tool = self._tool_to_set(cmd)

    @handles('GetChangeToolAction')
    def _change_tool_action(self, cmd: Command, out: Out) -> None:
        self._known_tool(self._string_arg(cmd))
        z = fmt_number(0.0)
        out.data(f'ChangeToolAction(Switch, X({z}), Y({z}), Z({z}))')

    def _prop_path(self, name: str) -> tuple[str, list[str]]:
        """'Tool.PtMeasPar.Speed.Max' -> ('Probe1', ['PtMeasPar', 'Speed', 'Max'])."""
        parts = name.split('.')
        if parts[0] == 'Tool':
            tool = self.tool
        elif parts[0] == 'FoundTool':
            tool = self.found_tool
        else:
            raise DmeError(510, f'{name}: a property path starts with Tool or FoundTool')
        if tool == 'UnDefTool':
            raise DmeError(1503, f'{parts[0]} is UnDefTool')
        return tool, parts[1:]

    def _prop_value(self, tool: str, rest: list[str], full: str) -> str:
        if rest in (['Name'], ['Id']):
            return f'"{tool}"'
        if rest == ['Alignment']:
            v = self.csy.dir_to_csy(np.array([0.0, 0.0, 1.0]))
            return ', '.join(fmt_number(c) for c in v)
        if len(rest) in (2, 3) and rest[0] in _PROPS and rest[1] in _PROPS[rest[0]]:
            key = (rest[0], rest[1])
            suffix = rest[2] if len(rest) == 3 else 'Act'
            d, lo, hi = self._limits()[key]
            values = {'Act': self._props[tool][key], 'Def': d, 'Min': lo, 'Max': hi}
            if suffix in values:
                return fmt_number(values[suffix])
        raise DmeError(510, f'no property {full}')

    @handles('GetProp', 'GetPropE')
    def _get_prop(self, cmd: Command, out: Out) -> None:
        if not cmd.args:
            raise DmeError(502, f'{cmd.name} needs at least one property')
        parts = []
        for a in cmd.args:
            if not isinstance(a, Call) or a.args:
                raise DmeError(502, f'{cmd.name}: expected paths like Tool.PtMeasPar.Speed()')
            tool, rest = self._prop_path(a.name)
            parts.append(f'{a.name}({self._prop_value(tool, rest, a.name)})')
        out.data(', '.join(parts))

    @handles('SetProp')
    def _set_prop(self, cmd: Command, out: Out) -> None:
        if not cmd.args:
            raise DmeError(502, 'SetProp needs at least one property')
        updates = []
        for a in cmd.args:
            if not isinstance(a, Call) or len(a.args) != 1:
                raise DmeError(502, 'SetProp: expected paths with one value, e.g. '
                                    'Tool.PtMeasPar.Speed(5)')
            tool, rest = self._prop_path(a.name)
            if tool == 'BaseTool':
                raise DmeError(509, 'BaseTool properties cannot be set')
            suffix = rest[2] if len(rest) == 3 else 'Act'
            if len(rest) not in (2, 3) or rest[0] not in _PROPS or rest[1] not in _PROPS[rest[0]]:
                if rest in (['Name'], ['Id'], ['Alignment']):
                    raise DmeError(509, f'{a.name} cannot be set')
                raise DmeError(510, f'no property {a.name}')
            if suffix in ('Def', 'Min', 'Max'):
                raise DmeError(509, f'{a.name}: only Act can be set')
            if suffix != 'Act':
                raise DmeError(510, f'no property {a.name}')
            v = self._value(a.args[0], a.name)
            if not math.isfinite(v):
                raise DmeError(509, f'{a.name}: not finite')
            updates.append((tool, (rest[0], rest[1]), v, a.name))
        limits = self._limits()
        clamped = []
        for tool, key, v, name in updates:
            _, lo, hi = limits[key]
            c = min(max(v, lo), hi)
            if c != v:
                clamped.append(f'{name} {v:g} -> {c:g}')
            self._props[tool][key] = c
        if clamped:
            out.warn(504, 'clamped: ' + '; '.join(clamped))

    def _enum_node(self, name: str) -> list[tuple[str, str]]:
        """Direct children of a property node as (name, type)."""
        tool, rest = self._prop_path(name)
        if rest == []:
            return [('Name', 'String'), ('Id', 'String'), ('GoToPar', 'Property'),
                    ('PtMeasPar', 'Property')]
        if len(rest) == 1 and rest[0] in _PROPS:
            out = []
            for p in _PROPS[rest[0]]:
                out += [(p, 'Number'), (p, 'Property')]
            return out
        if len(rest) == 2 and rest[0] in _PROPS and rest[1] in _PROPS[rest[0]]:
            return [(s, 'Number') for s in ('Act', 'Def', 'Min', 'Max')]
        raise DmeError(510, f'{name} has no properties')

    def _enum_arg(self, cmd: Command) -> str:
        if len(cmd.args) != 1 or not isinstance(cmd.args[0], Call) or cmd.args[0].args:
            raise DmeError(502, f'{cmd.name} takes one node, e.g. {cmd.name}(Tool.PtMeasPar())')
        return cmd.args[0].name

    @handles('EnumProp')
    def _enum_prop(self, cmd: Command, out: Out) -> None:
        for n, t in self._enum_node(self._enum_arg(cmd)):
            out.data(f'"{n}", "{t}"')

    @handles('EnumAllProp')
    def _enum_all_prop(self, cmd: Command, out: Out) -> None:
        root = self._enum_arg(cmd)
        lines: list[tuple[str, str]] = []

        def walk(path: str, prefix: str) -> None:
            for n, t in self._enum_node(path):
                lines.append((prefix + n, t))
                if t == 'Property':
                    walk(f'{path}.{n}', f'{prefix}{n}.')
        walk(root, '')
        for n, t in lines:
            out.data(f'"{n}", "{t}"')
