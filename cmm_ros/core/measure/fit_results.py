"""The results of the feature fits: frozen dataclasses of the fitted material surface.

Every result holds the attributes of :class:`_FitBase` (``residuals``, ``form``, ``n``,
``tip_radius``), the round ones (circle, sphere, cylinder, cone) those of :class:`_Sided`
(``radius``, ``inner``), the cylinder and the cone those of :class:`_Axial` (``point``,
``axis``); each class documents what is its own. The fields are keyword-only.
Conventions (tip compensation, signs, batches) are in
:mod:`cmm_ros.core.measure.features`. Pure numpy, never imports rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, overload

import numpy as np

from ..arrays import BoolArray, FloatArray
from .fit_common import _scalar

#: a scalar result: ``float`` for a single fit, a batch-shaped float array for a batch.
Scalar = float | FloatArray
#: ``bool`` for a single fit, a batch-shaped bool array for a batch.
Flag = bool | BoolArray


@dataclass(frozen=True, kw_only=True)
class _FitBase:
    """The attributes every fit result has, next to the surface of its class.

    Attributes
    ----------
    residuals : (..., N) float array, m
        One per compensated point: its deviation from the fitted material surface, as
        the result's class defines it.
    form : float or (...) array, m
        The form deviation drawn from the residuals; every class also gives it under its
        feature's name (``flatness``, ``roundness``, ...).
    n : int
        The number of points fitted.
    tip_radius : float, m
        The tip radius the points were compensated by.
    """

    residuals: FloatArray
    form: Scalar
    n: int
    tip_radius: float

    #: the feature fitted: 'point', 'line', 'plane', 'circle', 'sphere', 'cylinder' or
    #: 'cone' (the class keyword ``kind=``).
    kind: ClassVar[str]

    def __init_subclass__(cls, kind: str = '', **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if kind:
            cls.kind = kind


class _FormAlias:
    """A read-only attribute: ``form`` (m) under the name the feature gives it."""

    @overload
    def __get__(self, fit: None, owner: type) -> _FormAlias: ...

    @overload
    def __get__(self, fit: _FitBase, owner: type) -> Scalar: ...

    def __get__(self, fit: _FitBase | None, owner: type) -> Any:
        return self if fit is None else fit.form


@dataclass(frozen=True, kw_only=True)
class _Sided(_FitBase):
    """The attributes of a result with a radius and a material side (circle, sphere,
    cylinder, cone). Its residuals are signed deviations along the surface normal, + outside
    the material, and its form is their ``max - min``.

    Attributes
    ----------
    radius : float or (...) array, m
        The material radius.
    inner : bool or (...) bool array
        True for an inner feature (a bore, ring, hollow sphere or spherical cup,
        countersink), False for an outer one (a boss, pin, ball, conical pin).
    """

    radius: Scalar
    inner: Flag


@dataclass(frozen=True, kw_only=True)
class _Axial(_Sided):
    """The attributes of a result about an axis (cylinder, cone).

    Attributes
    ----------
    point : (..., 3) float array, m
        On the axis, the foot of the points' centroid.
    axis : (..., 3) float array, unit
        The direction of the axis (its orientation: see the class).
    """

    point: FloatArray
    axis: FloatArray


class _Round:
    """The diameter of a result of one radius (circle, sphere, cylinder)."""

    radius: Scalar

    @property
    def diameter(self) -> Scalar:
        """``2 * radius``, m."""
        return 2.0 * self.radius


# ------------------------------------------------------------------------- results
@dataclass(frozen=True, kw_only=True)
class PointFit(_FitBase, kind='point'):
    """A point: the mean of the tip-compensated contact points. Its residuals are the
    distances of the compensated points from ``position`` (>= 0); ``form``,
    ``2 * max(residuals)``, is the diameter of the sphere about ``position`` holding every
    compensated point (0 for one point).

    Attributes
    ----------
    position : (..., 3) float array, m
        Mean of ``centre_i + tip_radius * direction_i``.
    """

    position: FloatArray


@dataclass(frozen=True, kw_only=True)
class LineFit(_FitBase, kind='line'):
    """A straight line through the compensated points.

    With ``normal``, the residuals are the signed deviations along ``normal``
    (straightness in the probing direction) and ``form`` is their ``max - min``. Without
    (a 3-D line fitted without directions) they are the perpendicular distances from the
    line (>= 0) and ``form`` is ``2 * max``: the diameter of the cylinder about the line
    holding every point.

    Attributes
    ----------
    point : (..., 3) float array, m
        On the material line: the compensated centroid (projected into the plane for
        an in-plane line).
    direction : (..., 3) float array, unit
        From the first towards the last point.
    normal : (..., 3) float array or None, unit
        Perpendicular to the line, out of the material (against the approach
        directions); for an in-plane line it lies in the plane.
    plane_normal : (..., 3) float array or None
        The plane of an in-plane (2-D) line, None for a 3-D line.
    """

    point: FloatArray
    direction: FloatArray
    normal: FloatArray | None = None
    plane_normal: FloatArray | None = None
    straightness = _FormAlias()


@dataclass(frozen=True, kw_only=True)
class PlaneFit(_FitBase, kind='plane'):
    """A plane; its residuals are the signed distances of the compensated points from it,
    + outside, and its form (the flatness) their ``max - min``.

    Attributes
    ----------
    point : (..., 3) float array, m
        The centroid of the points projected onto the material plane.
    normal : (..., 3) float array, unit
        Out of the material.
    """

    point: FloatArray
    normal: FloatArray
    flatness = _FormAlias()

    @property
    def offset(self) -> Scalar:
        """``normal . point`` (m): the plane is ``normal . x = offset``."""
        return _scalar(np.einsum('...i,...i->...', self.normal, self.point))


@dataclass(frozen=True, kw_only=True)
class CircleFit(_Round, _Sided, kind='circle'):
    """A circle in a plane: the compensated points are projected into the plane, and the
    residuals are their radial deviations there.

    Attributes
    ----------
    centre : (..., 3) float array, m
        In the circle's plane.
    normal : (..., 3) float array, unit
        Normal of the circle's plane (the fitted plane of the points, or the given one).
    """

    centre: FloatArray
    normal: FloatArray
    roundness = _FormAlias()


@dataclass(frozen=True, kw_only=True)
class SphereFit(_Round, _Sided, kind='sphere'):
    """A sphere about ``centre``, a (..., 3) float array (m)."""

    centre: FloatArray
    sphericity = _FormAlias()


@dataclass(frozen=True, kw_only=True)
class CylinderFit(_Round, _Axial, kind='cylinder'):
    """A cylinder; its residuals are radial, its ``axis`` points towards -z of cmm_frame
    (ties +x, +y)."""

    cylindricity = _FormAlias()


@dataclass(frozen=True, kw_only=True)
class ConeFit(_Axial, kind='cone'):
    """A cone; its residuals are the signed normal deviations from the cone surface, its
    ``axis`` points from the apex towards the opening.

    Attributes
    ----------
    half_angle : float or (...) array, rad
        In [0, pi/2): the radius at ``point + t * axis`` is
        ``radius + t * tan(half_angle)`` (``radius``: the material radius at ``point``).
    """

    half_angle: Scalar
    conicity = _FormAlias()

    @property
    def apex(self) -> FloatArray:
        """(..., 3) m: the apex of the material cone (inf for a half angle of 0)."""
        with np.errstate(divide='ignore', invalid='ignore'):
            t = -np.asarray(self.radius) / np.tan(np.asarray(self.half_angle))
        return np.asarray(self.point + t[..., None] * self.axis)


Fit = PointFit | LineFit | PlaneFit | CircleFit | SphereFit | CylinderFit | ConeFit
