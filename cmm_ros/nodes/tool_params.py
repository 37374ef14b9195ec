"""Parameters of the stack's tools (``session_recorder``, ``bag_replay``).

The measurement nodes declare theirs through :class:`.params.NodeParameters`, which adds
the shared ``preset``, ``geometry.*`` and ``tolerance.*``; the recorder and the replay
have no geometry, so :class:`ToolParameters` declares only their own
:class:`~.params.ParamSpec` list, with the same descriptors (description, range,
choices, read-only) and the same checks (:meth:`ParamSpec.check`). Every tool parameter
is read-only: an output path or a replay rate changed under a running node would mean
something else than what was asked at start.

Type of a parameter = type of its spec's default; an empty list default declares an
unset string array (``topics`` of the replay: all topics). An integer given for a double
(``-p rate:=2``) is taken as 2.0, as the other nodes do.

:func:`add_spec_options` writes a tool's command line from the same specs (one option
a parameter: ``--flush-period`` for ``flush_period``, the help its description, unit and
default), so the command line and the parameters cannot drift apart, and
:func:`spec_values` reads the parsed options back by parameter name.
:func:`spec_overrides` turns Python or command-line values into typed
``rclpy.parameter.Parameter`` overrides, so that ``session_recorder out.mcap --topics a b``
is the node started with ``-p output:=out.mcap -p topics:=[a,b]`` (without going through
a YAML string: a topic name cannot break the quoting).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from .params import ParameterError, ParamSpec, refuse_unknown
from .rclpy_adapter import parameter_overrides

__all__ = ['ToolParameters', 'add_spec_options', 'spec_parser', 'spec_overrides', 'spec_values']


def _type_of(spec: ParamSpec) -> Parameter.Type:
    d = spec.default
    if isinstance(d, bool):
        return Parameter.Type.BOOL
    if isinstance(d, int):
        return Parameter.Type.INTEGER
    if isinstance(d, float):
        return Parameter.Type.DOUBLE
    if isinstance(d, str):
        return Parameter.Type.STRING
    if isinstance(d, (list, tuple)) and all(isinstance(v, str) for v in d):
        return Parameter.Type.STRING_ARRAY
    raise TypeError(f'{spec.name}: tool parameters are bool, int, float, str or str lists, '
                    f'not {type(d).__name__}')


def _typed(spec: ParamSpec, value: Any) -> Parameter:
    kind = _type_of(spec)
    if kind == Parameter.Type.STRING_ARRAY:
        if isinstance(value, str):
            raise ParameterError(f'{spec.name} must be a list of strings, got {value!r}')
        return Parameter(spec.name, kind, [str(v) for v in value])
    cast = {Parameter.Type.BOOL: bool, Parameter.Type.INTEGER: int,
            Parameter.Type.DOUBLE: float, Parameter.Type.STRING: str}[kind]
    if kind == Parameter.Type.INTEGER and isinstance(value, float) and not value.is_integer():
        raise ParameterError(f'{spec.name} must be an integer, got {value!r}')
    return Parameter(spec.name, kind, cast(value))


def spec_overrides(specs: Iterable[ParamSpec], values: Mapping[str, Any]) -> list[Parameter]:
    """Typed overrides for the ``values`` that are not None (names must be specs').

    Raises
    ------
    ParameterError
        A name that is no spec's, or a value that cannot have the spec's type.
    """
    by_name = {s.name: s for s in specs}
    out: list[Parameter] = []
    for name, value in values.items():
        if value is None:
            continue
        spec = by_name.get(name)
        if spec is None:
            raise ParameterError(f'{name}: no such parameter (known: {sorted(by_name)})')
        out.append(_typed(spec, value))
    return out


def _option(spec: ParamSpec, flags: Mapping[str, str]) -> str:
    return '--' + flags.get(spec.name, spec.name.replace('.', '-').replace('_', '-'))


def _dest(spec: ParamSpec) -> str:
    return 'param:' + spec.name


def _shown_default(default: Any) -> str:
    if isinstance(default, bool) or default in ('', []):
        return ''
    if isinstance(default, (list, tuple)):
        return f' (default: {" ".join(map(str, default))})'
    return f' (default {default})'


def add_spec_options(parser: argparse.ArgumentParser, specs: Iterable[ParamSpec], *,
                     positional: str | None = None, flags: Mapping[str, str] | None = None,
                     metavars: Mapping[str, str] | None = None) -> None:
    """Add one option a spec to ``parser``: the tool's command line, written from its specs.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    specs : iterable of ParamSpec
        A bool is a flag (``store_true``), a string list takes one or more values, a
        number or string one value; ``choices`` are argparse choices. Every option's
        default is None ("not given": left to ``--ros-args`` and the spec's default).
    positional : str, optional
        The spec given as the optional positional argument (the recorder's ``output``).
    flags : mapping, optional
        Option names other than the spec's (``{'qos.depth': 'depth'}`` -> ``--depth``).
    metavars : mapping, optional
        Metavars by spec name (default: the unit, upper case, or argparse's own).
    """
    flags = flags or {}
    metavars = metavars or {}
    for spec in specs:
        kind = _type_of(spec)
        shown = _shown_default(spec.default)
        help_text = spec.description + (f' [{spec.unit}]' if spec.unit else '') + shown
        help_text = help_text.replace('%', '%%')
        if spec.name == positional:
            parser.add_argument(_dest(spec), nargs='?', metavar=spec.name.upper(),
                                help=help_text)
            continue
        kw: dict[str, Any] = {'dest': _dest(spec), 'default': None, 'help': help_text}
        if kind == Parameter.Type.BOOL:
            kw['action'] = 'store_true'
        else:
            kw['type'] = {Parameter.Type.INTEGER: int, Parameter.Type.DOUBLE: float}.get(
                kind, str)
            if kind == Parameter.Type.STRING_ARRAY:
                kw['nargs'] = '+'
            if spec.choices:
                kw['choices'] = spec.choices
            if not spec.choices:
                kw['metavar'] = metavars.get(spec.name) or (
                    spec.unit.upper() if spec.unit else spec.name.split('.')[-1].upper())
        parser.add_argument(_option(spec, flags), **kw)


def spec_parser(prog: str, specs: Iterable[ParamSpec], description: str, epilog: str, *,
                positional: str | None = None, flags: Mapping[str, str] | None = None,
                metavars: Mapping[str, str] | None = None) -> argparse.ArgumentParser:
    """A tool's command-line parser: its ``--help`` texts and one option a spec.

    Parameters
    ----------
    prog, description, epilog : str
        As for ``argparse.ArgumentParser``.
    specs, positional, flags, metavars
        As for :func:`add_spec_options`.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog)
    add_spec_options(parser, specs, positional=positional, flags=flags, metavars=metavars)
    return parser


def spec_values(specs: Iterable[ParamSpec], opts: argparse.Namespace) -> dict[str, Any]:
    """The options :func:`add_spec_options` added, by parameter name (None: not given)."""
    return {s.name: getattr(opts, _dest(s), None) for s in specs}


class ToolParameters:
    """Declare ``specs`` (read-only) on ``node`` and check their values.

    Parameters
    ----------
    node : rclpy.node.Node
    specs : sequence of ParamSpec

    Attributes
    ----------
    values : dict
        Value by name (plain Python: lists, not arrays; an unset string array is []).
    specs : dict
        Spec by name.

    Raises
    ------
    ParameterError
        A value of the wrong type or out of its range or choices (message names it).
    """

    def __init__(self, node: Node, specs: Sequence[ParamSpec]):
        self.specs = {s.name: replace(s, read_only=True) for s in specs}
        overrides = parameter_overrides(node)
        for name, spec in self.specs.items():
            param = overrides.get(name)
            if (param is not None and _type_of(spec) == Parameter.Type.DOUBLE
                    and param.type_ == Parameter.Type.INTEGER):
                overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(param.value))
        self.values: dict[str, Any] = {}
        for spec in self.specs.values():
            default: Any = spec.default
            if isinstance(default, (list, tuple)):
                default = list(default) if default else Parameter.Type.STRING_ARRAY
            try:
                param = node.declare_parameter(spec.name, default, spec.descriptor())
            except ParameterException as exc:
                raise ParameterError(f'{spec.name}: {exc}') from None
            value = param.value
            if _type_of(spec) == Parameter.Type.STRING_ARRAY:
                value = [str(v) for v in value] if value is not None else []
            spec.check(value)
            self.values[spec.name] = value
        refuse_unknown(node, overrides)  # a typo ('-p ovewrite:=true') is refused, not dropped

    def __getitem__(self, name: str) -> Any:
        return self.values[name]
