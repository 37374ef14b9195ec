"""Machine geometry, the per-leg value check it shares with the tolerances, and named presets.

The tripod has three legs. Leg ``i`` runs from the frame joint
``f_i = (Rf_i cos thf_i, Rf_i sin thf_i, 0)`` to the platform joint
``p_i = (x, y, z) + (Rp_i cos thp_i, Rp_i sin thp_i, 0)``. Because the platform only
translates, each leg equation is a sphere about the planar joint offset
``(a_i, b_i, 0)`` with ``a_i = Rf_i cos thf_i - Rp_i cos thp_i`` and
``b_i = Rf_i sin thf_i - Rp_i sin thp_i`` (model.md section 3).

The 15 parameters are ordered canonically as in the source (named layout, groups and
slices: :mod:`cmm_ros.core.model.layout`)::

    l1 l2 l3  Rp1 Rp2 Rp3  Rf1 Rf2 Rf3  thp1 thp2 thp3  thf1 thf2 thf3

``leg_offset`` is an extra, optional zero offset of each interferometer: the
physical leg length is ``reading + leg_offset``. It enters the kinematics exactly
like ``l_i`` and is what a kinematic calibration identifies.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..arrays import FloatArray
from .layout import GROUPS, LEGS, N_PARAMS, lookup
from .machines import joint_offsets as planar_joint_offsets

__all__ = ['GeometryError', 'Geometry', 'PRESETS', 'PRESET_NOTES', 'preset', 'as_vec3',
           'refuse_unknown_keys', 'MAX_LENGTH']


class GeometryError(ValueError):
    """An invalid geometry or tolerance; the message names the offending value."""


def as_vec3(name: str, value: Any) -> tuple[float, float, float]:
    """Coerce ``value`` to a 3-tuple of finite floats or raise naming ``name``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f'{name} must be 3 numbers, got {value!r}') from exc
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise GeometryError(f'{name} must have 3 values (one per leg), got shape {arr.shape}')
    for i, v in enumerate(arr):
        if not math.isfinite(v):
            raise GeometryError(f'{name}[{i}] must be finite, got {v!r}')
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _scalar(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f'{name} must be a number, got {value!r}') from exc
    if not math.isfinite(v):
        raise GeometryError(f'{name} must be finite, got {v!r}')
    return v


#: Plausibility bound on every length parameter, m (keeps the numerics far from overflow).
MAX_LENGTH = 1000.0

_THIRDS = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)


@dataclass(frozen=True)
class Geometry:
    """Nominal (or true) geometry of the tripod, SI units.

    Parameters
    ----------
    frame_radius : (3,) float, m
        Rf_i, distance of frame joint i from the frame centre.
    platform_radius : (3,) float, m
        Rp_i, distance of platform joint i from the probe (platform centre).
    frame_angle : (3,) float, rad
        thf_i, angle of frame joint i from the x-axis.
    platform_angle : (3,) float, rad
        thp_i, angle of platform joint i from the x-axis.
    l_min, l_max : float, m
        Leg stroke limits (physical length).
    leg_offset : (3,) float, m
        Interferometer zero offsets: physical length = reading + offset.
    name : str
        Label for reports (preset name or file).
    """

    frame_radius: tuple[float, float, float] = (0.288, 0.288, 0.288)
    platform_radius: tuple[float, float, float] = (0.0575, 0.0575, 0.0575)
    frame_angle: tuple[float, float, float] = _THIRDS
    platform_angle: tuple[float, float, float] = _THIRDS
    l_min: float = 0.300
    l_max: float = 0.550
    leg_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = field(default='design', compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, 'frame_radius', as_vec3('geometry.frame_radius', self.frame_radius))
        object.__setattr__(
            self, 'platform_radius', as_vec3('geometry.platform_radius', self.platform_radius))
        object.__setattr__(self, 'frame_angle', as_vec3('geometry.frame_angle', self.frame_angle))
        object.__setattr__(
            self, 'platform_angle', as_vec3('geometry.platform_angle', self.platform_angle))
        object.__setattr__(self, 'leg_offset', as_vec3('geometry.leg_offset', self.leg_offset))
        object.__setattr__(self, 'l_min', _scalar('geometry.l_min', self.l_min))
        object.__setattr__(self, 'l_max', _scalar('geometry.l_max', self.l_max))
        for key in ('frame_radius', 'platform_radius'):
            for i, v in enumerate(getattr(self, key)):
                if v <= 0.0:
                    raise GeometryError(f'geometry.{key}[{i}] must be > 0 m, got {v!r}')
                if v > MAX_LENGTH:
                    raise GeometryError(
                        f'geometry.{key}[{i}] must be <= {MAX_LENGTH:g} m, got {v!r}')
        for key in ('l_min', 'l_max'):
            if abs(getattr(self, key)) > MAX_LENGTH:
                raise GeometryError(
                    f'geometry.{key} must be <= {MAX_LENGTH:g} m, got {getattr(self, key)!r}')
        for i, v in enumerate(self.leg_offset):
            if abs(v) > MAX_LENGTH:
                raise GeometryError(
                    f'geometry.leg_offset[{i}] must be within +-{MAX_LENGTH:g} m, got {v!r}')
        if self.l_min <= 0.0:
            raise GeometryError(f'geometry.l_min must be > 0 m, got {self.l_min!r}')
        if self.l_min >= self.l_max:
            raise GeometryError(
                f'geometry.l_min ({self.l_min!r} m) must be < geometry.l_max ({self.l_max!r} m)')
        fx = np.asarray(self.frame_radius) * np.cos(self.frame_angle)
        fy = np.asarray(self.frame_radius) * np.sin(self.frame_angle)
        if abs(_signed_area(fx, fy)) < 1e-9 * max(self.frame_radius) ** 2:
            raise GeometryError(
                'geometry.frame_angle / geometry.frame_radius: the frame joints are collinear '
                f'(angles {self.frame_angle} rad)')
        a, b = self.joint_offsets()
        if abs(_signed_area(a, b)) < 1e-9 * max(self.frame_radius) ** 2:
            raise GeometryError(
                'geometry: the planar joint offsets (a_i, b_i) are collinear, so forward '
                'kinematics is singular; check frame/platform radii and angles')

    # ------------------------------------------------------------------ derived
    def joint_offsets(self) -> tuple[FloatArray, FloatArray]:
        """Planar joint offsets (a_i, b_i) of the three leg spheres.

        Returns
        -------
        a, b : (3,) float arrays, m
        """
        rf = np.asarray(self.frame_radius)
        rp = np.asarray(self.platform_radius)
        thf = np.asarray(self.frame_angle)
        thp = np.asarray(self.platform_angle)
        return planar_joint_offsets(rf, thf, rp, thp)

    def frame_joints(self) -> FloatArray:
        """Frame joint positions f_i, shape (3, 3) (row = joint), m."""
        rf = np.asarray(self.frame_radius)
        thf = np.asarray(self.frame_angle)
        return np.stack([rf * np.cos(thf), rf * np.sin(thf), np.zeros(3)], axis=1)

    def platform_joint_offsets(self) -> FloatArray:
        """Platform joints relative to the probe, shape (3, 3) (row = joint), m."""
        rp = np.asarray(self.platform_radius)
        thp = np.asarray(self.platform_angle)
        return np.stack([rp * np.cos(thp), rp * np.sin(thp), np.zeros(3)], axis=1)

    def parameter_vector(self, legs: Any | None = None) -> FloatArray:
        """The 15 parameters in canonical order.

        Parameters
        ----------
        legs : (3,) or (N, 3) array, m, optional
            Leg readings; zeros when omitted.

        Returns
        -------
        (15,) or (N, 15) float array (m and rad)
        """
        geo = np.concatenate([getattr(self, g.key) for g in GROUPS[1:]])
        if legs is None:
            return np.concatenate([np.zeros(LEGS.stop), geo])
        legs_arr = np.asarray(legs, dtype=float)
        if legs_arr.shape[-1:] != (3,):
            raise ValueError(f'legs must have shape (..., 3), got {legs_arr.shape}')
        out = np.empty(legs_arr.shape[:-1] + (N_PARAMS,))
        out[..., LEGS] = legs_arr
        out[..., LEGS.stop:] = geo
        return out

    def with_changes(self, **changes: Any) -> Geometry:
        """A validated copy with some fields replaced."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain SI dictionary (ROS parameter names without the ``geometry.`` prefix)."""
        return {
            'frame_radius': list(self.frame_radius),
            'platform_radius': list(self.platform_radius),
            'frame_angle': list(self.frame_angle),
            'platform_angle': list(self.platform_angle),
            'leg_offset': list(self.leg_offset),
            'l_min': self.l_min,
            'l_max': self.l_max,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: Geometry | None = None,
                  name: str | None = None) -> Geometry:
        """Build from a mapping of the keys of :meth:`to_dict` (missing keys from ``base``).

        Unknown keys raise :class:`GeometryError` so that typos are not ignored.
        """
        base = base if base is not None else Geometry()
        refuse_unknown_keys(data, base.to_dict(), 'geometry')
        return replace(base, **dict(data), name=name if name is not None else base.name)


def _signed_area(x: FloatArray, y: FloatArray) -> float:
    return 0.5 * float((x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0]))


def refuse_unknown_keys(data: Mapping[str, Any], known: Mapping[str, Any], what: str) -> None:
    """GeometryError naming the keys of ``data`` that ``known`` lacks (typos are not ignored)."""
    unknown = set(data) - set(known)
    if unknown:
        raise GeometryError(
            f'unknown {what} key(s) {sorted(unknown)}; expected some of {sorted(known)}')


#: Named parameter sets from the source (model.md section 8). ``design`` is the default.
PRESETS: dict[str, Geometry] = {
    'design': Geometry(name='design'),
    'error-model': Geometry(l_min=0.288, l_max=0.433, name='error-model'),
    'monte-carlo': Geometry(platform_radius=(0.057, 0.057, 0.057), name='monte-carlo'),
}

PRESET_NOTES: dict[str, str] = {
    'design': 'structure section of the source; consistent with a 350..450 mm z-envelope',
    'error-model': ('error-model section: l_max = 433 mm ends the z-range near 367 mm, so the '
                    'stated envelope and the point (50, 50, 350) mm are unreachable '
                    '(a contradiction in the source)'),
    'monte-carlo': 'Monte Carlo section: Rp = 57 mm, likely a typo for 57.5 mm',
}


def preset(name: str) -> Geometry:
    """Return the named preset geometry.

    Raises
    ------
    GeometryError
        For an unknown name (the message lists the known ones).
    """
    return lookup(PRESETS, name, lambda: GeometryError(
        f'unknown preset {name!r}; choose one of {sorted(PRESETS)}'))
