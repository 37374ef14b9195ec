"""The machine as stated: geometry, tolerances, Lambda_p, and their ROS parameters.

One ROS 2 parameters file (``config/cmm.yaml``, keyed ``/**: ros__parameters:``; read by
:mod:`cmm_ros.core.model.config_file`) holds the geometry and tolerances every node
shares. Keys (SI units)::

    preset: design                 # base parameter set, see geometry.PRESETS
    geometry.frame_radius: [..3..] # m     (any geometry.* key overrides the preset)
    geometry.platform_radius, geometry.frame_angle (rad), geometry.platform_angle (rad),
    geometry.leg_offset, geometry.l_min, geometry.l_max
    tolerance.leg, tolerance.platform_radius, tolerance.frame_radius (m),
    tolerance.platform_angle, tolerance.frame_angle (rad)   # +-eps, 3 values each
    tolerance.convention: normal   # or rectangular
    tolerance.coverage_factor: 3.0 # k, sigma = eps / k for 'normal'
    tolerance.covariance: [..225..] # optional: full 15 x 15 parameter covariance
                                   # (row-major, canonical order, m^2 / m rad / rad^2),
                                   # e.g. after calibration; replaces the tolerances'
                                   # diagonal covariance when present

Conventions: the source's eps = 3 sigma (``normal``, k = 3) is :class:`CmmConfig`'s
default, which the commands that reproduce the source use; the live stack
(``config/cmm.yaml``, the nodes' parameter defaults, ``cmm session``) states the
uncertainty of a machine built anywhere within +-eps: ``rectangular``
(sigma = eps / sqrt 3, GUM 4.3.7), chosen by the coverage test (docs/uncertainty.md).

The tolerance flows one way, in one form at each step, through this module: the
parameters become :class:`Tolerances` (:func:`config_from_parameters`); :class:`CmmConfig`
builds and validates Lambda_p once (:attr:`CmmConfig.lambda_p`, a
:class:`ParameterCovariance`: the tolerances' 15 variances, never densified, or a full
``tolerance.covariance`` checked once); the kinematics model's factory
(:func:`~cmm_ros.core.model.kinematics_model.published_model`) adds the reading noise
(:meth:`ParameterCovariance.with_reading_noise`) and maps it once to its kinematic form.
test/test_tolerance_route.py follows the route at run time.

Canonical parameter order: :mod:`cmm_ros.core.model.layout`. Pure Python/numpy; the nodes
declare the same names as ROS parameters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import yaml

from ..arrays import FloatArray
from ._kernels import _machine_form
from .geometry import PRESETS, Geometry, GeometryError, as_vec3, preset, refuse_unknown_keys
from .layout import GROUPS, LEGS, N_LEGS, N_PARAMS, PARAMETER_NAMES, leg_block_indices
from .noise import reading_noise_variances

__all__ = ['CmmConfig', 'ConfigError', 'Tolerances', 'ParameterCovariance',
           'as_parameter_covariance', 'total_parameter_covariance', 'config_from_parameters',
           'parse_covariance', 'parse_parameter_covariance', 'COVARIANCE_FLOOR',
           'covariance_ratio', 'check_plausible']

#: Smallest accepted ratio of a full parameter covariance to what the tolerances allow,
#: in standard deviations along its most improved kinematic direction
#: (:func:`covariance_ratio`). The shipped ball-plate calibration (125 probings,
#: ``cmm calibrate --simulate``) reaches 0.025; a covariance that claims less than 1e-3 of
#: the tolerance (one scaled by 1e-6, or zero) is refused: it would publish nanometre
#: sigmas and disarm the guard's sigma limit.
COVARIANCE_FLOOR = 1e-3

Convention = Literal['normal', 'rectangular']

_LEG_BLOCKS = np.array([leg_block_indices(i) for i in range(N_LEGS)])  # (3, 5)
_OFF_LEGS = np.ones(N_PARAMS, dtype=bool)
_OFF_LEGS[LEGS] = False
_O_SLOTS = np.arange(2, 9, 3)  # o_1..3 in the (9, 9) form's order a1 b1 o1 a2 b2 o2 ...

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class Tolerances:
    """Symmetric tolerances +-eps of the 15 parameters, SI units.

    Parameters
    ----------
    leg : (3,) float, m
        eps(l_i), interferometer / leg-length tolerance.
    platform_radius, frame_radius : (3,) float, m
        eps(Rp_i), eps(Rf_i).
    platform_angle, frame_angle : (3,) float, rad
        eps(thp_i), eps(thf_i).

    Notes
    -----
    The source's values are the defaults: 1 um on legs, 2 um on radii and
    0.0005 deg on every angle.
    """

    leg: tuple[float, float, float] = (1.0e-6, 1.0e-6, 1.0e-6)
    platform_radius: tuple[float, float, float] = (2.0e-6, 2.0e-6, 2.0e-6)
    frame_radius: tuple[float, float, float] = (2.0e-6, 2.0e-6, 2.0e-6)
    platform_angle: tuple[float, float, float] = (0.0005 * _DEG,) * 3
    frame_angle: tuple[float, float, float] = (0.0005 * _DEG,) * 3

    def __post_init__(self) -> None:
        for key in (g.key for g in GROUPS):
            vals = as_vec3(f'tolerance.{key}', getattr(self, key))
            for i, v in enumerate(vals):
                if v < 0.0:
                    raise GeometryError(f'tolerance.{key}[{i}] must be >= 0, got {v!r}')
            object.__setattr__(self, key, vals)

    @property
    def eps(self) -> FloatArray:
        """(15,) tolerances in canonical order (m, rad)."""
        return np.concatenate([getattr(self, g.key) for g in GROUPS])

    def sigma(self, convention: Literal['normal', 'rectangular'] = 'normal',
              k: float = 3.0) -> FloatArray:
        """(15,) standard uncertainties from the tolerances.

        Parameters
        ----------
        convention : {'normal', 'rectangular'}
            ``'normal'``: eps is k standard deviations (the source, k = 3).
            ``'rectangular'``: uniform over +-eps, sigma = eps / sqrt(3) (GUM 4.3.7).
        k : float
            Coverage factor for ``'normal'``; must be > 0.
        """
        if convention == 'normal':
            if not (math.isfinite(k) and k > 0):
                raise GeometryError(f'coverage factor k must be finite and > 0, got {k!r}')
            return self.eps / k
        if convention == 'rectangular':
            return self.eps / math.sqrt(3.0)
        raise GeometryError(
            f"tolerance convention must be 'normal' or 'rectangular', got {convention!r}")

    def covariance(self, convention: Literal['normal', 'rectangular'] = 'normal',
                   k: float = 3.0) -> FloatArray:
        """(15, 15) diagonal parameter covariance Lambda_p (m^2, rad^2, m rad)."""
        return np.diag(self.sigma(convention, k) ** 2)

    def scaled(self, leg: float | None = None) -> Tolerances:
        """A copy with the leg tolerance replaced (m), for comparison curves."""
        return replace(self, leg=(leg, leg, leg)) if leg is not None else self

    def to_dict(self) -> dict[str, list[float]]:
        """Plain SI dictionary (ROS parameter names without the ``tolerance.`` prefix)."""
        return {
            'leg': list(self.leg),
            'platform_radius': list(self.platform_radius),
            'frame_radius': list(self.frame_radius),
            'platform_angle': list(self.platform_angle),
            'frame_angle': list(self.frame_angle),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: Tolerances | None = None) -> Tolerances:
        """Build from a mapping of the keys of :meth:`to_dict` (missing keys from ``base``)."""
        base = base if base is not None else Tolerances()
        refuse_unknown_keys(data, base.to_dict(), 'tolerance')
        return replace(base, **dict(data))


def _frozen(arr: FloatArray) -> FloatArray:
    arr.setflags(write=False)
    return arr


class ParameterCovariance:
    """Lambda_p of the 15 parameters (canonical order; m^2, m rad, rad^2).

    Parameters
    ----------
    value : (15,) or (15, 15) array_like, or ParameterCovariance
        Variances (diagonal) or a full covariance.

    Attributes
    ----------
    is_diagonal : bool
        No correlations: the fast diagonal kernels apply.

    Raises
    ------
    GeometryError
        Not numeric, wrong shape, not finite, not symmetric (relative 1e-10), a
        negative variance (named), or not positive semi-definite (correlation
        eigenvalue below -1e-9).
    """

    __slots__ = ('_var', '_matrix', 'is_diagonal', '_machine')
    _var: FloatArray
    _matrix: FloatArray | None
    is_diagonal: bool
    _machine: tuple[Geometry, FloatArray] | None

    def __init__(self, value: Any):
        self._machine = None
        if isinstance(value, ParameterCovariance):
            self._var, self._matrix = value._var, value._matrix
            self.is_diagonal, self._machine = value.is_diagonal, value._machine
            return
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise GeometryError(f'parameter covariance must be numeric, got {value!r}') from exc
        n = N_PARAMS
        if arr.shape == (n,):
            self._init_diagonal(arr)
            return
        if arr.shape != (n, n):
            raise GeometryError(
                f'parameter covariance must be (15,) variances or (15, 15), got {arr.shape}')
        if not np.isfinite(arr).all():
            raise GeometryError('parameter covariance must be finite')
        if not np.allclose(arr, arr.T, rtol=1e-10, atol=0.0):
            raise GeometryError('parameter covariance must be symmetric')
        self._init_matrix(arr)

    @classmethod
    def from_symmetric(cls, matrix: FloatArray) -> ParameterCovariance:
        """A Lambda_p from a (15, 15) float array its caller has checked finite and
        symmetric (``config.parse_parameter_covariance``): only the variances and positive
        semi-definiteness are checked here, not the rest again. Keeps ``matrix``."""
        out = cls.__new__(cls)
        out._machine = None
        out._init_matrix(matrix)
        return out

    def _init_matrix(self, arr: FloatArray) -> None:
        """The checks of a finite, symmetric (15, 15) ``arr`` that remain: non-negative
        variances, diagonal or positive semi-definite."""
        diag = np.diag(arr).copy()
        _check_variances(diag)
        if np.count_nonzero(arr - np.diag(diag)) == 0:
            self._var, self._matrix = _frozen(diag), None
            self.is_diagonal = True
            return
        pos = np.maximum(diag, 0)
        scale = np.sqrt(np.outer(pos, pos))
        with np.errstate(invalid='ignore', divide='ignore'):
            corr = np.where(scale > 0, arr / np.where(scale > 0, scale, 1.0), 0.0)
        if np.linalg.eigvalsh(corr).min() < -1e-9:
            raise GeometryError('parameter covariance is not positive semi-definite')
        self._var, self._matrix = _frozen(diag), _frozen(arr)
        self.is_diagonal = False

    def _init_diagonal(self, var: FloatArray) -> None:
        if not np.isfinite(var).all():
            raise GeometryError('parameter covariance must be finite')
        _check_variances(var)
        self._var, self._matrix = _frozen(var), None
        self.is_diagonal = True

    @classmethod
    def from_variances(cls, variances: Any) -> ParameterCovariance:
        """A diagonal Lambda_p from (15,) variances."""
        arr = np.array(variances, dtype=float)
        if arr.shape != (N_PARAMS,):
            raise GeometryError(f'parameter variances must have shape (15,), got {arr.shape}')
        return cls(arr)

    @classmethod
    def from_sigma(cls, sigma: Any) -> ParameterCovariance:
        """A diagonal Lambda_p from (15,) standard uncertainties (m, rad)."""
        return cls.from_variances(np.asarray(sigma, dtype=float) ** 2)

    @property
    def diagonal(self) -> FloatArray:
        """(15,) variances (read-only)."""
        return self._var

    @property
    def matrix(self) -> FloatArray:
        """(15, 15) matrix (read-only; built on first use when diagonal)."""
        if self._matrix is None:
            self._matrix = _frozen(np.diag(self._var))
        return self._matrix

    @property
    def sigma(self) -> FloatArray:
        """(15,) standard uncertainties sqrt(max(variance, 0)) (m, rad)."""
        return np.sqrt(np.maximum(self._var, 0.0))

    def machine_form(self, geometry: Geometry) -> FloatArray:
        """(9, 9) form over the kinematic numbers (a_i, b_i, o_i) for ``geometry``
        (:func:`~cmm_ros.core.model.errormodel.machine_covariance`), made once and kept
        (read-only; made anew for another geometry)."""
        if self._machine is None or self._machine[0] != geometry:
            self._machine = (geometry, _frozen(_machine_form(geometry, self.matrix)))
        return self._machine[1]

    def leg_blocks(self) -> FloatArray:
        """(3, 5) variances in leg-block order (l, Rp, Rf, thp, thf) of each leg."""
        return self._var[_LEG_BLOCKS]

    def with_added_variances(self, variances: Any) -> ParameterCovariance:
        """Lambda_p + diag(``variances``) (e.g. reading noise on the leg slots); a diagonal
        one stays diagonal.

        Not validated again: a valid covariance plus non-negative variances is valid.

        Parameters
        ----------
        variances : (15,) array_like
            Non-negative variances to add.
        """
        add = np.asarray(variances, dtype=float)
        if add.shape != (N_PARAMS,) or not np.isfinite(add).all() or (add < 0).any():
            raise GeometryError('added variances must be 15 finite values >= 0')
        out = ParameterCovariance.__new__(ParameterCovariance)
        out._var = _frozen(self._var + add)
        out._matrix = None if self.is_diagonal else _frozen(self.matrix + np.diag(add))
        out.is_diagonal = self.is_diagonal
        out._machine = None
        if self._machine is not None and not add[_OFF_LEGS].any():
            # variances on the leg slots only: the o_i diagonal of the (9, 9) form (T maps
            # l_i to o_i with 1 and to nothing else), so the kept form carries over exactly
            geometry, form = self._machine
            moved = form.copy()
            moved[_O_SLOTS, _O_SLOTS] += add[LEGS]
            out._machine = (geometry, _frozen(moved))
        return out

    def with_reading_noise(self, noise_sigma: float, samples: int = 1) -> ParameterCovariance:
        """Lambda_p plus the reading noise on the leg slots: what one sample (the mean of
        ``samples`` readings of ``noise_sigma`` m each) sees; ``self`` when ``noise_sigma``
        is 0. The variances and the NoiseError of :func:`reading_noise_variances`."""
        add = reading_noise_variances(noise_sigma, samples)
        return self if noise_sigma == 0 else self.with_added_variances(add)

    def __repr__(self) -> str:
        kind = 'diagonal' if self.is_diagonal else 'full'
        return f'ParameterCovariance({kind}, sigma={self.sigma.tolist()!r})'


def _check_variances(var: FloatArray) -> None:
    if (var < 0).any():
        i = int(np.flatnonzero(var < 0)[0])
        raise GeometryError(f'variance of {PARAMETER_NAMES[i]} is negative: {var[i]!r}')


def as_parameter_covariance(value: Any) -> ParameterCovariance:
    """``value`` itself if it is a :class:`ParameterCovariance`, else one built from it."""
    return value if isinstance(value, ParameterCovariance) else ParameterCovariance(value)


def total_parameter_covariance(param_cov: Any, noise_sigma: float, samples: int = 1
                               ) -> FloatArray:
    """Dense (15, 15) ``Lambda_p`` plus the reading noise, for callers that want a matrix
    (the published path keeps the object: :meth:`ParameterCovariance.with_reading_noise`).

    Parameters
    ----------
    param_cov : (15,) or (15, 15) array_like, or ParameterCovariance
    noise_sigma : float, m
    samples : int >= 1

    Returns
    -------
    (15, 15) float array, m^2
        A new array.
    """
    lam = as_parameter_covariance(param_cov).with_reading_noise(noise_sigma, samples)
    return np.array(lam.matrix)


class ConfigError(GeometryError):
    """A malformed or invalid configuration file or parameter set."""


@dataclass(frozen=True)
class CmmConfig:
    """Geometry, tolerances and the tolerance-to-sigma convention.

    Parameters
    ----------
    geometry : Geometry
    tolerances : Tolerances
    convention : {'normal', 'rectangular'}
    coverage_factor : float
        k for the normal convention (sigma = eps / k); the source uses 3.
    covariance : (15, 15) or (225,) array_like, or ParameterCovariance, optional
        Full parameter covariance (``tolerance.covariance``); replaces the tolerances'
        diagonal one. Validated once here (:func:`parse_covariance`); kept as a
        (15, 15) array.

    Attributes
    ----------
    lambda_p : ParameterCovariance
        The published parameter covariance: the full one if given, else the diagonal one
        of the tolerances and the convention (never densified).
    """

    geometry: Geometry = field(default_factory=Geometry)
    tolerances: Tolerances = field(default_factory=Tolerances)
    convention: Convention = 'normal'
    coverage_factor: float = 3.0
    covariance: FloatArray | None = field(default=None, compare=False)
    lambda_p: ParameterCovariance = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.convention not in ('normal', 'rectangular'):
            raise ConfigError(
                "tolerance.convention must be 'normal' or 'rectangular', "
                f'got {self.convention!r}')
        k = self.coverage_factor
        if not (isinstance(k, (int, float)) and math.isfinite(k) and k > 0):
            raise ConfigError(f'tolerance.coverage_factor must be finite and > 0, got {k!r}')
        if self.covariance is not None:
            lam = parse_parameter_covariance(self.covariance)
            object.__setattr__(self, 'covariance', np.array(lam.matrix))
        else:
            lam = ParameterCovariance.from_variances(
                self.tolerances.sigma(self.convention, self.coverage_factor) ** 2)
        object.__setattr__(self, 'lambda_p', lam)

    @property
    def sigma(self) -> FloatArray:
        """(15,) parameter standard uncertainties (m, rad)."""
        if self.covariance is not None:
            return self.lambda_p.sigma
        return self.tolerances.sigma(self.convention, self.coverage_factor)

    @property
    def parameter_covariance(self) -> FloatArray:
        """(15, 15) parameter covariance as a new dense array: ``tolerance.covariance``
        if given, else the diagonal one of the tolerances and the convention (kernels take
        :attr:`lambda_p`, which keeps a diagonal one diagonal)."""
        return np.array(self.lambda_p.matrix)

    @property
    def convention_text(self) -> str:
        """How the published covariance is obtained, for reports."""
        if self.covariance is not None:
            return 'full parameter covariance (tolerance.covariance, e.g. after calibration)'
        if self.convention == 'rectangular':
            return 'rectangular: sigma = eps / sqrt 3 (GUM 4.3.7)'
        k = self.coverage_factor
        return f'normal: sigma = eps / {k:g} (eps = {k:g} sigma)'

    def to_parameters(self) -> dict[str, Any]:
        """Flat ROS parameter dictionary (the keys of ``config/cmm.yaml``)."""
        out: dict[str, Any] = {'preset': self.geometry.name if self.geometry.name in PRESETS
                               else 'design'}
        out.update({f'geometry.{k}': v for k, v in self.geometry.to_dict().items()})
        out.update({f'tolerance.{k}': v for k, v in self.tolerances.to_dict().items()})
        out['tolerance.convention'] = self.convention
        out['tolerance.coverage_factor'] = float(self.coverage_factor)
        if self.covariance is not None:
            out['tolerance.covariance'] = [float(v) for v in self.covariance.reshape(-1)]
        return out

    def to_yaml(self) -> str:
        """A ROS 2 parameters file (``/**: ros__parameters:``) for this configuration."""
        return yaml.safe_dump({'/**': {'ros__parameters': self.to_parameters()}},
                              sort_keys=False, default_flow_style=None, width=100)

    def with_covariance(self, covariance: Any | None) -> CmmConfig:
        """A copy whose published parameter covariance is ``covariance`` (or none)."""
        if covariance is not None and not isinstance(covariance, ParameterCovariance):
            covariance = np.asarray(covariance, dtype=float)
        return CmmConfig(self.geometry, self.tolerances, self.convention, self.coverage_factor,
                         covariance)  # type: ignore[arg-type]

    def with_convention(self, convention: str, coverage_factor: float | None = None
                        ) -> CmmConfig:
        """A copy with another tolerance convention (keeps a full covariance)."""
        return CmmConfig(self.geometry, self.tolerances, convention,  # type: ignore[arg-type]
                         self.coverage_factor if coverage_factor is None else coverage_factor,
                         None if self.covariance is None else self.lambda_p)  # type: ignore[arg-type]


def parse_covariance(value: Any) -> FloatArray:
    """Validate ``tolerance.covariance``: 225 values (row-major) or a (15, 15) matrix.

    Finite, symmetric (relative 1e-9), positive semi-definite, non-negative variances.

    Returns
    -------
    (15, 15) float array
        Symmetrised.

    Raises
    ------
    ConfigError
        Naming ``tolerance.covariance`` and what is wrong.
    """
    return np.array(parse_parameter_covariance(value).matrix)


def parse_parameter_covariance(value: Any) -> ParameterCovariance:
    """:func:`parse_covariance` as a :class:`ParameterCovariance` (one validation; a
    ParameterCovariance is returned as it is)."""
    if isinstance(value, ParameterCovariance):
        return value
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError('tolerance.covariance must be 225 numbers (15 x 15, row-major, '
                          f'canonical order), got {value!r:.60}') from None
    n = N_PARAMS
    if arr.size != n * n or arr.ndim not in (1, 2) or (arr.ndim == 2 and arr.shape != (n, n)):
        raise ConfigError('tolerance.covariance must have 225 values (15 x 15, row-major, '
                          f'canonical order), got shape {arr.shape}')
    arr = arr.reshape(n, n)
    if not np.isfinite(arr).all():
        i = int(np.flatnonzero(~np.isfinite(arr.reshape(-1)))[0])
        raise ConfigError(f'tolerance.covariance[{i}] must be finite, got {arr.reshape(-1)[i]!r}')
    scale = float(np.max(np.abs(arr))) or 1.0
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-9 * scale):
        raise ConfigError('tolerance.covariance must be symmetric (entry [i*15+j] = [j*15+i])')
    arr = 0.5 * (arr + arr.T)
    try:
        return ParameterCovariance.from_symmetric(arr)
    except GeometryError as exc:
        raise ConfigError(f'tolerance.covariance: {exc}') from None


def covariance_ratio(config: CmmConfig) -> float:
    """How much a full parameter covariance claims to improve on the tolerances.

    The smallest standard-deviation ratio over all directions of the nine kinematic
    numbers (a_i, b_i, o_i): ``sqrt(min eig(M_t^-1/2 M M_t^-1/2))`` with ``M`` the machine
    form of ``config``'s covariance and ``M_t`` that of its tolerances taken as
    rectangular (sigma = eps / sqrt 3). 1.0 without a full covariance.

    Returns
    -------
    float
        >= 0; 0 for a covariance that claims some combination exactly.
    """
    if config.covariance is None:
        return 1.0
    prior = CmmConfig(config.geometry, config.tolerances, 'rectangular')
    m_t = prior.lambda_p.machine_form(config.geometry)
    m = config.lambda_p.machine_form(config.geometry)  # kept: the node's model reuses it
    w, v = np.linalg.eigh(m_t)
    if not (w > 0).all():
        return 1.0  # a zero tolerance: nothing to compare with (its range refuses it)
    s = (v / np.sqrt(w)) @ v.T
    g = np.linalg.eigvalsh(s @ m @ s)
    return float(math.sqrt(max(float(g.min()), 0.0)))


def check_plausible(config: CmmConfig) -> None:
    """ConfigError when ``config``'s covariance claims more than a calibration can
    identify (:data:`COVARIANCE_FLOOR`); the message says how to accept it anyway."""
    ratio = covariance_ratio(config)
    if ratio < COVARIANCE_FLOOR:
        raise ConfigError(
            f'tolerance.covariance is implausibly small: along one kinematic direction its '
            f'standard deviation is {ratio:.3g} of what the tolerances allow (at least '
            f'{COVARIANCE_FLOOR:g} accepted; the shipped ball-plate calibration reaches 0.025); '
            'set tolerance.allow_implausible_covariance to accept it (WARN on /diagnostics)')


def config_from_parameters(params: Mapping[str, Any], *, name: str | None = None) -> CmmConfig:
    """Build a configuration from flat ROS parameters (unknown ``geometry.*`` keys refused).

    Keys that are not ``preset``, ``geometry.*`` or ``tolerance.*`` are ignored (they
    belong to individual nodes).
    """
    base = preset(str(params.get('preset', 'design')))
    geo: dict[str, Any] = {}
    tol: dict[str, Any] = {}
    convention = 'normal'
    k = 3.0
    cov = None
    allow_implausible = False
    for key, value in params.items():
        if key.startswith('geometry.'):
            geo[key[len('geometry.'):]] = value
        elif key == 'tolerance.covariance':
            cov = None if value is None or (hasattr(value, '__len__') and len(value) == 0) \
                else parse_parameter_covariance(value)
        elif key == 'tolerance.convention':
            convention = str(value)
        elif key == 'tolerance.allow_implausible_covariance':
            allow_implausible = bool(value)
        elif key == 'tolerance.coverage_factor':
            try:
                k = float(value)
            except (TypeError, ValueError):
                raise ConfigError(
                    f'tolerance.coverage_factor must be a number, got {value!r}') from None
        elif key.startswith('tolerance.'):
            tol[key[len('tolerance.'):]] = value
    geometry = Geometry.from_dict(geo, base=base, name=name or base.name)
    config = CmmConfig(geometry, Tolerances.from_dict(tol), convention, k,  # type: ignore[arg-type]
                       cov)  # type: ignore[arg-type]
    if cov is not None and not allow_implausible:
        check_plausible(config)
    return config
