"""Part coordinate frames: the 3-2-1 alignment and the best-fit (Kabsch) alignment.

A :class:`PartFrame` maps part coordinates to machine (cmm_frame) coordinates,
``x_machine = R @ x_part + origin``; vectors (directions) map with ``R`` alone.

:func:`align_321` builds it from a primary plane, a secondary line and a tertiary
point, the classic datum sequence:

- part z axis = the primary plane's normal, which the fit orients OUT OF THE MATERIAL
  (the datum face is z_part = 0 and the part lies at z_part < 0 under it);
- part x axis = the secondary line's direction (first towards last probed point)
  projected into the primary plane;
- part y axis = z x x (right-handed);
- origin: on the primary plane (z_part = 0), on the secondary datum plane (the plane
  through the line perpendicular to the primary, y_part = 0) and on the tertiary
  plane through the point perpendicular to x (x_part = 0).

:func:`best_fit_frame` is the least-squares rigid motion taking nominal part points onto
measured machine points (the Kabsch solution of
:func:`cmm_ros.core.calibration.artifact.best_fit_rigid`).

Pure numpy, never imports rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray, as_float_array
from ..calibration.artifact import ArtifactError, best_fit_rigid
from .fit_results import LineFit, PlaneFit, PointFit

__all__ = ['AlignmentError', 'PartFrame', 'align_321', 'best_fit_frame']

#: smallest sine of the angle between the secondary line and the primary normal.
MIN_LINE_SINE = 1e-3


class AlignmentError(ValueError):
    """An alignment that cannot be built; the message names the offending input."""


@dataclass(frozen=True)
class PartFrame:
    """A part coordinate frame in cmm_frame: ``x_machine = rotation @ x_part + origin``.

    Parameters
    ----------
    rotation : (3, 3) float array
        Proper rotation (orthonormal, det +1); its columns are the part's x, y, z axes
        in cmm_frame.
    origin : (3,) float array, m
        The part origin in cmm_frame.
    """

    rotation: FloatArray
    origin: FloatArray

    def __post_init__(self) -> None:
        r = as_float_array(self.rotation, 'PartFrame rotation', AlignmentError)
        o = as_float_array(self.origin, 'PartFrame origin', AlignmentError)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise AlignmentError(f'PartFrame rotation must be a finite (3, 3) matrix, got '
                                 f'shape {r.shape}')
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise AlignmentError(f'PartFrame origin must be a finite (3,) vector, got {o!r}')
        err = float(np.abs(r.T @ r - np.eye(3)).max())
        if err > 1e-9 or np.linalg.det(r) < 0.0:
            raise AlignmentError('PartFrame rotation must be a proper rotation (R^T R = I to '
                                 f'1e-9, det +1), got |R^T R - I| = {err:.3g}, '
                                 f'det {np.linalg.det(r):.6g}')
        object.__setattr__(self, 'rotation', r)
        object.__setattr__(self, 'origin', o)

    @property
    def axes(self) -> FloatArray:
        """(3, 3): rows are the part's x, y, z axes in cmm_frame (unit)."""
        return np.asarray(self.rotation.T)

    def to_machine(self, points: Any) -> FloatArray:
        """Part points ``(..., 3)`` m to cmm_frame ``(..., 3)`` m."""
        return np.asarray(_vectors(points, 'points') @ self.rotation.T + self.origin)

    def to_part(self, points: Any) -> FloatArray:
        """cmm_frame points ``(..., 3)`` m to part coordinates ``(..., 3)`` m."""
        return np.asarray((_vectors(points, 'points') - self.origin) @ self.rotation)

    def vectors_to_machine(self, vectors: Any) -> FloatArray:
        """Part vectors (directions, normals) ``(..., 3)`` to cmm_frame (rotation only)."""
        return np.asarray(_vectors(vectors, 'vectors') @ self.rotation.T)

    def vectors_to_part(self, vectors: Any) -> FloatArray:
        """cmm_frame vectors ``(..., 3)`` to the part frame (rotation only)."""
        return np.asarray(_vectors(vectors, 'vectors') @ self.rotation)

    def inverse(self) -> PartFrame:
        """The frame mapping cmm_frame to part coordinates as "machine"."""
        return PartFrame(self.rotation.T, -self.rotation.T @ self.origin)

    @classmethod
    def identity(cls) -> PartFrame:
        """Part frame = cmm_frame."""
        return cls(np.eye(3), np.zeros(3))


def _vectors(value: Any, what: str) -> FloatArray:
    v = as_float_array(value, what, AlignmentError, show=False)
    if v.ndim < 1 or v.shape[-1] != 3:
        raise AlignmentError(f'{what} must have shape (..., 3), got {v.shape}')
    return v


def _single(value: Any, what: str) -> FloatArray:
    v = as_float_array(value, what, AlignmentError)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise AlignmentError(f'{what} must be one finite (3,) vector (a single fit, not a '
                             f'batch), got shape {v.shape}')
    return v


def align_321(plane: PlaneFit, line: LineFit, point: PointFit | Any) -> PartFrame:
    """The 3-2-1 alignment from a primary plane, a secondary line, a tertiary point.

    Parameters
    ----------
    plane : PlaneFit
        Primary datum: its normal (out of the material) is the part z axis.
    line : LineFit
        Secondary datum: its direction projected into the plane is the part x axis
        (an in-plane line fitted with ``plane=`` lies in it already).
    point : PointFit or (3,) array_like, m
        Tertiary datum: fixes the origin along x.

    Returns
    -------
    PartFrame
        Rotation columns x, y = z x x, z; origin as in the module docstring.

    Raises
    ------
    AlignmentError
        A batched fit, or a line (nearly) along the plane normal.
    """
    z = _single(plane.normal, 'align_321: plane normal')
    q = _single(plane.point, 'align_321: plane point')
    d = _single(line.direction, 'align_321: line direction')
    lp = _single(line.point, 'align_321: line point')
    p = _single(point.position if isinstance(point, PointFit) else point,
                'align_321: point')
    z = z / np.linalg.norm(z)
    x = d - (d @ z) * z
    s = float(np.linalg.norm(x))
    if s < MIN_LINE_SINE:
        raise AlignmentError(f'align_321: the secondary line is (nearly) along the primary '
                             f'plane normal (sine {s:.3g} < {MIN_LINE_SINE}): it does not '
                             'give an x axis')
    x = x / s
    y = np.cross(z, x)
    origin = (x @ p) * x + (y @ lp) * y + (z @ q) * z
    return PartFrame(np.column_stack([x, y, z]), origin)


def best_fit_frame(nominal_points: Any, measured_points: Any) -> PartFrame:
    """Least-squares rigid alignment: the frame taking nominal part points onto the
    measured ones (Kabsch, via ``best_fit_rigid``).

    Parameters
    ----------
    nominal_points : (N, 3) array_like, m, N >= 3 not collinear
        In the part frame (e.g. nominal sphere centres of the part).
    measured_points : (N, 3) array_like, m
        The same points measured in cmm_frame.

    Returns
    -------
    PartFrame
        ``measured ~ frame.to_machine(nominal)`` in the least-squares sense.
    """
    nom = as_float_array(nominal_points, 'best_fit_frame: nominal_points', AlignmentError,
                         show=False)
    mea = as_float_array(measured_points, 'best_fit_frame: measured_points', AlignmentError,
                         show=False)
    for name, arr in (('nominal_points', nom), ('measured_points', mea)):
        if not np.all(np.isfinite(arr)):
            raise AlignmentError(f'best_fit_frame: {name} must be finite')
    if nom.ndim == 2 and nom.shape == mea.shape and nom.shape[1] == 3 and nom.shape[0] >= 3:
        c = nom - nom.mean(axis=0)
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[1] <= 1e-9 * max(float(sv[0]), 1e-300):
            raise AlignmentError('best_fit_frame: the nominal points are collinear (or in one '
                                 'spot): the rotation about their line is not determined')
    try:
        r, t = best_fit_rigid(nom, mea)
    except ArtifactError as exc:
        raise AlignmentError(f'best_fit_frame: {exc}') from exc
    return PartFrame(r, t)
