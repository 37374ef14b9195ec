"""Inverse and forward kinematics of the tripod, vectorised over a batch axis.

Derivation of the forward solution (replaces the source's eq. 6 and eq. 17, see
docs/errata in the README). With the leg equations
``L_i^2 = (x - a_i)^2 + (y - b_i)^2 + z^2``, subtracting leg 1 from legs 2 and 3
cancels ``x^2 + y^2 + z^2``::

    2 (a_i - a_1) x + 2 (b_i - b_1) y = (L_1 - L_i)(L_1 + L_i) + (a_i^2 + b_i^2) - (a_1^2 + b_1^2)

for i = 2, 3: a 2x2 linear system in (x, y) whose determinant is four times the
signed area of the triangle (a_i, b_i); it is non-zero for every non-collinear
geometry (the source's eq. 17 divides by x3 - x2, which is zero for the nominal
symmetric machine). Then ``z = +sqrt(L_k^2 - (x - a_k)^2 - (y - b_k)^2)``; the three
radicands are equal in exact arithmetic and their mean is used. A radicand <= 0 means
the lengths are inconsistent (no real solution above the frame).

The numpy writing of this solution (``_forward_into``) and its scalar writing
(``_forward_one``) are in :mod:`~cmm_ros.core.model._kernels`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..arrays import BoolArray, FloatArray, IntArray, as_float_array
from ._kernels import _forward_block
from .geometry import Geometry

__all__ = [
    'KinematicsError',
    'InconsistentLengthsError',
    'as_points',
    'as_legs',
    'inverse',
    'physical_lengths',
    'forward',
    'forward_masked',
    'forward_ab',
]


class KinematicsError(ValueError):
    """Invalid input to the kinematics (wrong shape, non-finite, non-positive)."""


class InconsistentLengthsError(KinematicsError):
    """Leg lengths with no real forward solution above the frame.

    Attributes
    ----------
    indices : (M,) int array
        Batch indices of the inconsistent samples.
    """

    def __init__(self, message: str, indices: IntArray):
        super().__init__(message)
        self.indices = indices


def _as_batch(value: Any, what: str, unit: str) -> tuple[FloatArray, bool]:
    arr = as_float_array(value, what, KinematicsError)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise KinematicsError(f'{what} must have shape (3,) or (N, 3) in {unit}, got {arr.shape}')
    _reject_rows(arr, np.asarray(~np.isfinite(arr).all(axis=1)), f'{what} must be finite')
    return arr, single


def _reject_rows(arr: FloatArray, bad: BoolArray, requirement: str) -> None:
    """Raise :class:`KinematicsError` naming how many rows of ``arr`` are ``bad``, and the first."""
    if bad.any():
        idx = np.flatnonzero(bad)
        raise KinematicsError(
            f'{requirement}; {idx.size} sample(s) are not, first at index {idx[0]}: '
            f'{arr[idx[0]].tolist()}')


def as_points(points: Any) -> tuple[FloatArray, bool]:
    """Validate probe positions: returns an (N, 3) float array (m) and whether input was 1-D."""
    return _as_batch(points, 'points', 'm')


def as_legs(legs: Any) -> tuple[FloatArray, bool]:
    """Validate leg readings: (N, 3) float array (m), all > 0, and whether input was 1-D."""
    arr, single = _as_batch(legs, 'legs', 'm')
    _reject_rows(arr, np.asarray((arr <= 0.0).any(axis=1)), 'leg lengths must be > 0 m')
    return arr, single


def physical_lengths(points: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Physical leg lengths ``L_i = |(x - a_i, y - b_i, z)|`` (no validation).

    The one writing of the inverse-kinematics formula; :func:`inverse` is this minus
    the leg offsets.

    Parameters
    ----------
    points : (..., 3) float array, m
    a, b : (3,) float arrays, m
        Planar joint offsets (``Geometry.joint_offsets()``), or any shape ending in 3
        that broadcasts against ``points`` (e.g. ``(M, 1, 3)`` for M machines against
        ``(1, N, 3)`` points).

    Returns
    -------
    (..., 3) float array, m (inf or NaN where the points are)
    """
    dx = points[..., 0:1] - a
    dy = points[..., 1:2] - b
    return np.asarray(np.sqrt(dx * dx + dy * dy + points[..., 2:3] ** 2))


def inverse(points: Any, geometry: Geometry) -> FloatArray:
    """Leg readings for probe positions (inverse kinematics).

    Parameters
    ----------
    points : (3,) or (N, 3) array_like, m
        Probe positions in ``cmm_frame``.
    geometry : Geometry

    Returns
    -------
    legs : (3,) or (N, 3) float array, m
        Interferometer readings (physical length minus ``leg_offset``).
    """
    pts, single = as_points(points)
    a, b = geometry.joint_offsets()
    lengths = physical_lengths(pts, a, b) - np.asarray(geometry.leg_offset)
    return lengths[0] if single else lengths


def forward_ab(lengths: FloatArray, a: FloatArray, b: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Forward kinematics from physical lengths and joint offsets (no validation).

    Parameters
    ----------
    lengths : (N, 3) float array, m
        Physical leg lengths L_i.
    a, b : (3,) or (N, 3) float arrays, m
        Planar joint offsets, shared or per sample (Monte Carlo trials).

    Returns
    -------
    points : (N, 3) float array, m
        NaN where ``valid`` is False.
    valid : (N,) bool array
        False where the lengths admit no real solution with z > 0.
    """
    lengths = np.asarray(lengths, dtype=float)
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    n = lengths.shape[0]
    points = np.empty((n, 3))
    valid = np.empty(n, dtype=bool)
    per_sample = a.ndim == 2
    # blocks small enough that the temporaries stay in cache (the loop is memory-bound),
    # with one work space for all of them
    work = np.empty((7, min(n, _CHUNK)))
    okb = np.empty(work.shape[1], dtype=bool)
    for s in range(0, n, _CHUNK):
        e = min(s + _CHUNK, n)
        _forward_block(lengths[s:e], a[s:e] if per_sample else a, b[s:e] if per_sample else b,
                       points[s:e], valid[s:e], work, okb)
    return points, valid


#: Samples per vectorised block in :func:`forward_ab`.
_CHUNK = 8192


def forward_masked(legs: Any, geometry: Geometry) -> tuple[FloatArray, BoolArray]:
    """Forward kinematics with a per-sample validity mask.

    Parameters
    ----------
    legs : (3,) or (N, 3) array_like, m
        Interferometer readings; must be finite and > 0 (else KinematicsError).
    geometry : Geometry

    Returns
    -------
    points : (N, 3) float array, m
        Probe positions; rows where ``valid`` is False are NaN and must not be used.
    valid : (N,) bool array
        False for inconsistent lengths (no real solution with z > 0).
    """
    arr, _ = as_legs(legs)
    a, b = geometry.joint_offsets()
    return forward_ab(arr + np.asarray(geometry.leg_offset), a, b)


def forward(legs: Any, geometry: Geometry) -> FloatArray:
    """Probe positions from leg readings (forward kinematics).

    Parameters
    ----------
    legs : (3,) or (N, 3) array_like, m
        Interferometer readings.
    geometry : Geometry

    Returns
    -------
    points : (3,) or (N, 3) float array, m

    Raises
    ------
    KinematicsError
        For non-finite or non-positive readings or a wrong shape.
    InconsistentLengthsError
        When any sample has no real solution; ``.indices`` lists them. Use
        :func:`forward_masked` to keep the valid samples of a batch.
    """
    arr, single = as_legs(legs)
    points, valid = forward_masked(arr, geometry)
    if not valid.all():
        idx = np.flatnonzero(~valid)
        raise InconsistentLengthsError(
            f'{idx.size} of {valid.size} leg-length sample(s) are inconsistent (no real '
            f'solution with z > 0), first at index {idx[0]}: {arr[idx[0]].tolist()} m', idx)
    return points[0] if single else points
