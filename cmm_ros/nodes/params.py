"""Declaration and validation of the shared and per-node ROS parameters.

Every node declares the shared ``preset``, ``geometry.*`` and ``tolerance.*``
parameters of ``config/cmm.yaml`` plus its own, each with a ``ParameterDescriptor``
(description, range, read-only where a live change makes no sense). Scalars are
range-checked by rclpy; array elements and string choices are checked here;
cross-field consistency goes through :func:`cmm_ros.core.model.config.config_from_parameters`
(non-positive radius, l_min >= l_max, collinear joints...).

- At start, an invalid value raises :class:`ParameterError` naming the parameter;
  :func:`cmm_ros.nodes.run_node` prints it and exits with status 2.
- So does an override (``--params-file``, ``-p``, ``parameter_overrides``) that no node of
  the stack declares (a typo such as ``geometry.l_maxx``), logged as an ERROR: rclpy
  would keep it unused without a word. Keys another node declares (``guard.*`` in the
  shared ``/**`` section of config/cmm.yaml) pass (:mod:`cmm_ros.core.model.parameter_names`,
  generated from the node specs by :mod:`cmm_ros.nodes.param_table`).
- Integers are accepted for double parameters (``-p rate_hz:=1000``, ``l_max: 1`` in a
  YAML file, ``ros2 param set ... 500``): rclpy's types are strict, so integer
  overrides of a double (or double array) parameter are converted before it is declared,
  and a pre-set callback converts live integer values.
- At a live change, the on-set callback refuses an invalid set with a
  ``SetParametersResult`` whose ``reason`` names the parameter; a valid set is applied
  atomically and the node's ``on_change`` hook receives the new values.
- Safety limits (``ParamSpec.safety``: every ``geometry.*`` and ``tolerance.*``
  parameter and the nodes' limits, e.g. ``guard.*``, ``range_margin``) are locked at
  start: a live change is refused (reason ``... is locked ...``) unless the node was
  started with the read-only ``allow_live_changes:=true`` (default false:
  docs/nodes.md, "Locked limits").
- Every accepted live change is logged (``parameter NAME: OLD -> NEW``), counted and
  shown on ``/diagnostics`` (``param_changes``, ``last_param_change``), beside the
  current values of the safety parameters (:meth:`NodeParameters.diagnostic_values`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.model.config import CmmConfig, Tolerances, config_from_parameters
from ..core.model.geometry import PRESETS, Geometry, GeometryError, preset
from ..core.model.parameter_names import is_declared
from .rclpy_adapter import parameter_overrides

__all__ = ['ParamSpec', 'ParameterError', 'NodeParameters', 'shared_specs', 'geometry_specs',
           'probe_specs', 'workpiece_parameter']


def workpiece_parameter(name: str, path: str) -> Any:
    """The workpiece file a node's parameter ``name`` names (None for ''); a ValueError
    naming the parameter and the file when it cannot be read or is invalid."""
    if not path:
        return None
    from ..core.measure.workpiece import load_workpiece
    try:
        return load_workpiece(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f'{name} {path!r}: {exc}') from None


class ParameterError(ValueError):
    """An invalid parameter value; the message starts with the parameter name."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default (its type is the parameter's type), description.

    ``low``/``high`` bound a number or every element of a number array (inclusive);
    ``choices`` lists the allowed strings; ``unit`` is appended to the description;
    ``doc`` is extra text for the generated table of docs/nodes.md only
    (:mod:`cmm_ros.nodes.param_table`).
    """

    name: str
    default: Any
    description: str
    unit: str = ''
    low: float | None = None
    high: float | None = None
    read_only: bool = False
    choices: tuple[str, ...] | None = None
    #: A safety limit or the geometry it is computed from: locked at start unless
    #: ``allow_live_changes`` (and always shown on /diagnostics).
    safety: bool = False
    #: Extra explanation for the documentation table (not in the ROS descriptor).
    doc: str = ''

    def descriptor(self) -> ParameterDescriptor:
        text = self.description + (f' [{self.unit}]' if self.unit else '')
        if self.choices:
            text += f' (one of: {", ".join(self.choices)})'
        d = ParameterDescriptor(name=self.name, description=text, read_only=self.read_only)
        if self.low is not None and self.high is not None:
            if isinstance(self.default, bool):
                pass
            elif isinstance(self.default, int) or (
                    isinstance(self.default, list) and self.default
                    and isinstance(self.default[0], int)):
                d.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high),
                                                step=0)]
            else:
                d.floating_point_range = [FloatingPointRange(
                    from_value=float(self.low), to_value=float(self.high), step=0.0)]
            d.additional_constraints = f'each value in [{self.low!r}, {self.high!r}]'
        if self.safety:   # `ros2 param describe` shows the lock, not only a refusal does
            lock = ('locked: fixed at start unless the node runs with allow_live_changes:=true '
                    '(docs/nodes.md, "Locked limits")')
            d.additional_constraints = '; '.join(c for c in (d.additional_constraints, lock)
                                                 if c)
        return d

    def check(self, value: Any) -> None:
        """Range and choice checks (rclpy checks scalar ranges already; arrays here)."""
        if self.choices is not None and value not in self.choices:
            raise ParameterError(f'{self.name} must be one of {list(self.choices)}, '
                                 f'got {value!r}')
        if self.low is None or self.high is None or isinstance(value, (str, bool)) \
                or value is None:
            return
        array = isinstance(self.default, list) or self.default is None
        items = list(value) if array else [value]
        if isinstance(self.default, list) and len(items) != len(self.default):
            raise ParameterError(f'{self.name} must have {len(self.default)} values, '
                                 f'got {len(items)}')
        for i, v in enumerate(items):
            where = f'{self.name}[{i}]' if array else self.name
            if not (math.isfinite(v) and self.low <= v <= self.high):
                raise ParameterError(f'{where} must be in [{self.low!r}, {self.high!r}]'
                                     f'{" " + self.unit if self.unit else ""}, got {v!r}')


_TWO_PI = 2.0 * math.pi


def geometry_specs(prefix: str, base: Geometry, what: str) -> list[ParamSpec]:
    """The seven geometry parameters under ``prefix`` (e.g. ``geometry.``)."""
    g = base.to_dict()
    return [
        ParamSpec(f'{prefix}frame_radius', g['frame_radius'], f'{what}: frame joint radii Rf_i',
                  'm', 1e-3, 10.0),
        ParamSpec(f'{prefix}platform_radius', g['platform_radius'],
                  f'{what}: platform joint radii Rp_i', 'm', 1e-3, 10.0),
        ParamSpec(f'{prefix}frame_angle', g['frame_angle'],
                  f'{what}: frame joint angles thf_i from the x-axis', 'rad', -_TWO_PI, _TWO_PI),
        ParamSpec(f'{prefix}platform_angle', g['platform_angle'],
                  f'{what}: platform joint angles thp_i', 'rad', -_TWO_PI, _TWO_PI),
        ParamSpec(f'{prefix}leg_offset', g['leg_offset'],
                  f'{what}: interferometer zero offsets (physical = reading + offset)', 'm',
                  -1.0, 1.0),
        ParamSpec(f'{prefix}l_min', g['l_min'], f'{what}: shortest physical leg length', 'm',
                  1e-3, 10.0, doc=f'Must be < {prefix}l_max.'),
        ParamSpec(f'{prefix}l_max', g['l_max'], f'{what}: longest physical leg length', 'm',
                  1e-3, 10.0),
    ]


def _safety(specs: Sequence[ParamSpec]) -> list[ParamSpec]:
    return [replace(s, safety=True) for s in specs]


#: Smallest tolerance accepted (m or rad): a zero tolerance claims a perfect part of the
#: machine and would publish a covariance that disarms the guard's sigma limit.
TOL_MIN = 1e-10


def shared_specs(base: Geometry) -> list[ParamSpec]:
    """``geometry.*`` (defaults from the preset ``base``) and ``tolerance.*``."""
    t = Tolerances().to_dict()
    tol = [
        ParamSpec('tolerance.leg', t['leg'], 'tolerance +-eps of the leg readings', 'm',
                  TOL_MIN, 1e-2),
        ParamSpec('tolerance.platform_radius', t['platform_radius'], 'tolerance of Rp_i', 'm',
                  TOL_MIN, 1e-2),
        ParamSpec('tolerance.frame_radius', t['frame_radius'], 'tolerance of Rf_i', 'm',
                  TOL_MIN, 1e-2),
        ParamSpec('tolerance.platform_angle', t['platform_angle'], 'tolerance of thp_i', 'rad',
                  TOL_MIN, 0.1, doc='Default 0.0005 deg.'),
        ParamSpec('tolerance.frame_angle', t['frame_angle'], 'tolerance of thf_i', 'rad',
                  TOL_MIN, 0.1, doc='Default 0.0005 deg.'),
        ParamSpec('tolerance.convention', 'rectangular',
                  'tolerance to sigma: rectangular (sigma = eps / sqrt 3, GUM 4.3.7: the state '
                  'of knowledge "each deviation anywhere within +-eps, equally likely"; its 95 '
                  '% region holds on average over machines built so, not for one machine, '
                  'whose bound is worst_case_systematic.* on /diagnostics; the live default, '
                  'chosen by the coverage test) or normal (sigma = eps / k, the source: k = 3)',
                  choices=('normal', 'rectangular'), doc='See docs/uncertainty.md.'),
        ParamSpec('tolerance.coverage_factor', 3.0, 'k of the normal convention', '',
                  1e-3, 100.0),
        ParamSpec('tolerance.covariance', None,
                  'full 15 x 15 parameter covariance, 225 values row-major in canonical order '
                  '(l1..3 Rp1..3 Rf1..3 thp1..3 thf1..3; m^2, m rad, rad^2), e.g. written by '
                  'cmm calibrate; when set (not empty) it replaces the tolerances\' diagonal '
                  'covariance. '
                  'Must be finite, symmetric, positive semi-definite', '', -1.0, 1.0,
                  doc='`cmm calibrate --out F.yaml` writes the posterior. Published per message '
                      'and in batched mode (`KinematicsModel.solve_one` / `solve_into`, through '
                      'its 9 x 9 form over (a_i, b_i, o_i)). Refused when it claims less than '
                      '1e-3 of the tolerances along any kinematic direction (docs/security.md, '
                      '"Plausible uncertainty").'),
        ParamSpec('tolerance.allow_implausible_covariance', False,
                  'accept a tolerance.covariance that claims less than 1e-3 of the tolerances '
                  '(a calibration reaches ~0.025); the node then reports WARN on /diagnostics'),
    ]
    return _safety(geometry_specs('geometry.', base, 'nominal geometry') + tol)


def probe_specs() -> list[ParamSpec]:
    """``probe.*``: the touch probe every node agrees on (tip, distances, probe errors).

    Read-only (fixed at start): the guard checks the approach, search-end and retract
    points with them, the driver probes with them and kinematics compensates the tip
    with ``probe.tip_radius``, so a live change in one node would break the others.
    """
    return [
        ParamSpec('probe.tip_radius', 2.5e-4, 'radius of the stylus tip ball; tip compensation '
                  'uses the qualified radius tip_radius - pretravel_mean', 'm', 1e-6, 5e-3,
                  read_only=True),
        ParamSpec('probe.speed', 1e-3, 'search speed (approach point to trigger)', 'm/s',
                  1e-6, 0.1, read_only=True),
        ParamSpec('probe.approach_distance', 1e-3, 'approach point: nominal point + normal x '
                  '(tip_radius + approach_distance)', 'm', 1e-6, 0.05, read_only=True),
        ParamSpec('probe.search_distance', 2e-3, 'search end: nominal point + normal x '
                  '(tip_radius - search_distance)', 'm', 1e-6, 0.05, read_only=True),
        ParamSpec('probe.retract_distance', 1e-3, 'retract this far along the normal from '
                  'the trigger point', 'm', 1e-6, 0.05, read_only=True),
        ParamSpec('probe.pretravel_mean', 0.3e-6, 'mean extra travel beyond the touch before '
                  'the trigger (systematic: absorbed by qualification, the compensation '
                  'radius is tip_radius - pretravel_mean); must be < tip_radius', 'm',
                  0.0, 1e-4, read_only=True),
        ParamSpec('probe.pretravel_amplitude', 50e-9, 'direction-dependent pretravel: '
                  'amplitude of its lobing about the stylus axis', 'm', 0.0, 1e-4,
                  read_only=True),
        ParamSpec('probe.pretravel_lobes', 3, 'lobes of the pretravel variation (3: a '
                  'kinematic touch-trigger probe)', '', 0, 12, read_only=True),
        ParamSpec('probe.repeatability_sigma', 20e-9, 'trigger repeatability (1 sigma, random '
                  'per touch)', 'm', 0.0, 1e-4, read_only=True,
                  doc='The probe model: `cmm_ros.core.measure.probe.TouchProbe` (its stated '
                      'contact covariance is added to probe/contact).'),
    ]


ALLOW_LIVE_SPEC = ParamSpec(
    'allow_live_changes', False, 'accept live changes (parameter service) of the safety '
    'limits and the geometry (geometry.*, tolerance.*, the node\'s limits); false: they are '
    'locked at start (docs/nodes.md, "Locked limits")', read_only=True)

PRESET_SPEC = ParamSpec('preset', 'design',
                        'base parameter set; geometry.* values override it', read_only=True,
                        choices=tuple(sorted(PRESETS)),
                        doc='The defaults of geometry.* come from it.')


class NodeParameters:
    """Declares, validates and tracks the parameters of one node.

    Parameters
    ----------
    node : rclpy.node.Node
    specs : sequence of ParamSpec
        The node's own parameters (the shared ones are added).
    check : callable (values, config) -> None, optional
        Node-specific cross checks; raise ``ValueError`` naming the parameter.
    on_change : callable (NodeParameters) -> None, optional
        Called after a valid live change has been applied.

    Attributes
    ----------
    values : dict
        Current values by name.
    config : CmmConfig
        Nominal configuration built from the shared parameters.

    Raises
    ------
    ParameterError
        At construction, for an invalid value (message names the parameter).
    """

    def __init__(self, node: Node, specs: Sequence[ParamSpec] = (), *,
                 check: Callable[[Mapping[str, Any], CmmConfig], None] | None = None,
                 on_change: Callable[[NodeParameters], None] | None = None):
        self._node = node
        self._check = check
        self._on_change = on_change
        self.values: dict[str, Any] = {}
        self._declare(PRESET_SPEC)
        PRESET_SPEC.check(self.values['preset'])
        base = preset(self.values['preset'])
        self.specs: dict[str, ParamSpec] = {PRESET_SPEC.name: PRESET_SPEC}
        all_specs = [ALLOW_LIVE_SPEC, *shared_specs(base), *probe_specs(), *specs]
        for spec in all_specs:
            self.specs[spec.name] = spec
        overrides = parameter_overrides(node)
        for name, param in list(overrides.items()):
            known = self.specs.get(name)
            if known is not None:
                overrides[name] = _as_double(known, param)
        node.add_pre_set_parameters_callback(self._pre_set)
        for spec in all_specs:
            self._declare(spec)
        self._refuse_unknown(overrides)
        self.allow_live_changes = bool(self.values['allow_live_changes'])
        #: Accepted live changes so far, and the last one (``name: old -> new``).
        self.changes = 0
        self.last_change = ''
        self.config = self.validate(self.values)
        self._pending: tuple[dict[str, Any], CmmConfig] | None = None
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    @property
    def warnings(self) -> list[str]:
        """What the configuration in use accepts only because it was told to (shown as
        WARN on every node's /diagnostics): an implausibly small covariance."""
        from ..core.model.config import COVARIANCE_FLOOR, covariance_ratio
        ratio = covariance_ratio(self.config)
        if ratio < COVARIANCE_FLOOR:
            return [f'tolerance.covariance accepted although implausibly small ({ratio:.3g} of '
                    'the tolerances along one direction; tolerance.allow_implausible_covariance)']
        return []

    def _refuse_unknown(self, overrides: Mapping[str, Parameter]) -> None:
        refuse_unknown(self._node, overrides)

    def _declare(self, spec: ParamSpec) -> None:
        # default None: a statically typed double array that may stay unset
        default = Parameter.Type.DOUBLE_ARRAY if spec.default is None else spec.default
        try:
            param = self._node.declare_parameter(spec.name, default, spec.descriptor())
            if param.type_ == Parameter.Type.NOT_SET:
                # An unset parameter makes rclpy's GetParameters answer an empty list for the
                # whole request (ros2 param dump printed `ros__parameters: {}`): unset is the
                # empty array, which every reader of the value takes as "none".
                self._node.set_parameters([Parameter(spec.name, Parameter.Type.DOUBLE_ARRAY,
                                                     [])])
                param = self._node.get_parameter(spec.name)
        except ParameterException as exc:
            raise ParameterError(f'{spec.name}: {exc}') from None
        self.values[spec.name] = _plain(param.value)

    def validate(self, values: Mapping[str, Any]) -> CmmConfig:
        """Check a complete value set; returns its configuration or raises ParameterError."""
        for name, value in values.items():
            spec = self.specs.get(name)
            if spec is not None:
                spec.check(value)
        shared = {k: v for k, v in values.items()
                  if k == 'preset' or k.startswith(('geometry.', 'tolerance.'))}
        try:
            config = config_from_parameters(shared, name=str(values.get('preset', 'design')))
        except GeometryError as exc:
            raise ParameterError(str(exc)) from None
        if self._check is not None:
            try:
                self._check(values, config)
            except ParameterError:
                raise
            except ValueError as exc:
                raise ParameterError(str(exc)) from None
        return config

    def _pre_set(self, params: list[Parameter]) -> list[Parameter]:
        """Live integers for double parameters become doubles."""
        return [_as_double(self.specs[p.name], p) if p.name in self.specs else p
                for p in params]

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        merged = dict(self.values)
        for p in params:
            spec = self.specs.get(p.name)
            if spec is None:
                continue
            value = _plain(p.value)
            if (spec.safety and not self.allow_live_changes
                    and value != self.values.get(p.name)):
                self._pending = None
                reason = (f'{p.name} is locked: safety limits and geometry are fixed at start '
                          '(start the node with allow_live_changes:=true to change them live)')
                self._node.get_logger().warning(f'refused live change: {reason}')
                return SetParametersResult(successful=False, reason=reason)
            merged[p.name] = value
        try:
            config = self.validate(merged)
        except ParameterError as exc:
            self._pending = None
            self._node.get_logger().warn(f'parameter change refused: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        self._pending = (merged, config)
        return SetParametersResult(successful=True)

    def _post_set(self, params: list[Parameter]) -> None:
        for p in params:   # rclpy's own switch: said, as every other accepted change
            if p.name == 'use_sim_time':
                self._node.get_logger().warning(f'parameter use_sim_time -> {p.value!r} (the '
                                                'node clock is now '
                                                f'{"/clock" if p.value else "the system clock"})')
        if self._pending is None:
            return
        old = self.values
        self.values, self.config = self._pending
        self._pending = None
        log = self._node.get_logger()
        for name in sorted(self.values):
            if self.values[name] != old.get(name):
                self.changes += 1
                self.last_change = f'{name}: {old.get(name)!r} -> {self.values[name]!r}'
                log.warning(f'parameter {self.last_change}')
        if self._on_change is not None:
            self._on_change(self)

    def diagnostic_values(self) -> dict[str, Any]:
        """The safety parameters' current values (``param.NAME``, arrays as text) and the
        live-change bookkeeping, for ``/diagnostics``."""
        out: dict[str, Any] = {'allow_live_changes': self.allow_live_changes,
                               'param_changes': self.changes,
                               'last_param_change': self.last_change}
        for name, spec in self.specs.items():
            if spec.safety:
                v = self.values[name]
                out[f'param.{name}'] = (' '.join(repr(float(x)) for x in v)
                                        if isinstance(v, list) else v)
        return out


def _as_double(spec: ParamSpec, param: Parameter) -> Parameter:
    """``param`` as DOUBLE (or DOUBLE_ARRAY) when ``spec`` is a double and it is an integer."""
    d = spec.default
    if isinstance(d, float) and param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if (isinstance(d, list) and d and isinstance(d[0], float)
            and param.type_ == Parameter.Type.INTEGER_ARRAY):
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


def _plain(value: Any) -> Any:
    """rclpy array values (array.array, numpy) -> plain lists."""
    if isinstance(value, (str, bool, int, float)) or value is None:
        return value
    return [v for v in value]


def refuse_unknown(node: Node, overrides: Mapping[str, Parameter]) -> None:
    """ParameterError for an override that neither ``node`` nor
    any other node of cmm_ros declares (a typo: rclpy drops it without a word).

    Call after the node declared its parameters; ``overrides`` from
    :func:`.rclpy_adapter.parameter_overrides`.
    """
    unknown = sorted(n for n in overrides if not node.has_parameter(n) and not is_declared(n))
    if unknown:
        more = f' (and {len(unknown) - 1} more: {unknown[1:]})' if len(unknown) > 1 else ''
        msg = (f'{unknown[0]}: unknown parameter, no node of cmm_ros declares it{more}; '
               'a typo? (declared names: docs/nodes.md)')
        raise ParameterError(msg)  # run_node prints it: one line, exit 2
