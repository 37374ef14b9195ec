"""Worst-case bound of the systematic error over the whole tolerance box.

The published covariance (rectangular convention) is a *state of knowledge*: "each of
the 15 deviations anywhere within +-eps, all values equally likely". Its 95 % region
holds 95 % of the true errors **on average over machines built that way**; it says
nothing certain about one machine, whose deviations may all sit near +-eps (coverage
over the 2^15 corners of the box is 42-45 %, docs/uncertainty.md). What does hold for
every machine within tolerance is a bound on the box itself.

To first order the systematic error of the position the node computes is linear in the
deviations d (|d_p| <= eps_p), e_k = sum_p J_kp d_p (J = dF/dp, the 3 x 15 Jacobian of
:func:`~cmm_ros.core.model.errormodel.jacobian`), so per axis

    max over the box |e_k| = sum_p |J_kp| eps_p,

attained at the corner d = sign(J_k) eps (a linear function's maximum over a box is at
a corner). The exact (nonlinear) error differs from the linear one by second-order
terms, which grow with the square of the tolerances: at the design's tolerances the exact
maximum over the corners exceeds sum |J| eps by up to 5.5e-6 of it (5e-11 m), at 100
times them by 5.5e-4. :func:`worst_case_systematic` adds ``|b|^2 / l_min`` to every axis
(``b`` the first-order bound vector), about 5.6 times that excess at both scales; the
tests enumerate all 32,768 corners of the box at the envelope's centre, axis and corner
points with the exact forward kinematics of each corner machine.

The leg entries of eps are the interferometer zero offsets (as the simulator draws
them). Pure numpy.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.config import Tolerances
from ..model.errormodel import jacobian
from ..model.geometry import Geometry
from ..model.kinematics import as_points, forward_ab, physical_lengths
from ..model.layout import N_PARAMS

__all__ = ['worst_case_systematic', 'worst_corner', 'corner_errors',
           'box_corners']

def _eps(tolerances: Tolerances | Any) -> FloatArray:
    eps = (tolerances.eps if isinstance(tolerances, Tolerances)
           else np.asarray(tolerances, dtype=float).reshape(-1))
    if eps.shape != (N_PARAMS,) or not np.isfinite(eps).all() or (eps < 0).any():
        raise ValueError(f'tolerances must be 15 finite values >= 0 (m, rad), got {eps!r}')
    return eps


def worst_case_systematic(points: Any, geometry: Geometry, tolerances: Tolerances | Any, *,
                          second_order: bool = True) -> FloatArray:
    """Per-axis bound of the systematic error over the tolerance box.

    Parameters
    ----------
    points : (3,) or (N, 3) array_like, m
        Probe positions.
    geometry : Geometry
        The geometry the node computes with (the nominal).
    tolerances : Tolerances or (15,) array_like
        +-eps per parameter, canonical order (m, rad).
    second_order : bool
        Add the allowance ``|b|^2 / l_min`` for the second-order terms (module
        docstring); False gives the first-order bound ``sum_p |J_kp| eps_p`` alone.

    Returns
    -------
    (3,) or (N, 3) float array, m
        Per axis x, y, z: no machine whose 15 deviations all lie within +-eps has a larger
        systematic error on that axis.
    """
    eps = _eps(tolerances)
    pts, single = as_points(points)
    bound = np.abs(jacobian(pts, geometry)) @ eps                     # (N, 3)
    if second_order:
        bound = bound + np.sum(bound ** 2, axis=1, keepdims=True) / geometry.l_min
    return np.asarray(bound[0] if single else bound)


def worst_corner(point: Any, geometry: Geometry, tolerances: Tolerances | Any) -> FloatArray:
    """(3, 15) the corner of the box that maximises each axis' first-order error, m / rad.

    Row k is ``sign(J_k) eps`` (a zero sensitivity gives +eps).
    """
    eps = _eps(tolerances)
    j = jacobian(np.asarray(point, dtype=float).reshape(3), geometry)
    return np.where(j >= 0.0, 1.0, -1.0) * eps


def box_corners(tolerances: Tolerances | Any) -> FloatArray:
    """All 2^15 = 32768 corners of the tolerance box, (32768, 15) deviations (m, rad)."""
    eps = _eps(tolerances)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=N_PARAMS)))
    return signs * eps


def corner_errors(points: Any, geometry: Geometry, deviations: Any) -> FloatArray:
    """Exact systematic errors of machines ``geometry + deviations`` measured with ``geometry``.

    The true machine reads its legs at the true points (inverse kinematics with its
    joints and zero offsets); the node computes with ``geometry`` (forward kinematics).

    Parameters
    ----------
    points : (P, 3) array_like, m
        True probe positions.
    geometry : Geometry
        The model (nominal).
    deviations : (M, 15) array_like
        Canonical parameter deviations of the true machines (m, rad; l = zero offsets).

    Returns
    -------
    (M, P, 3) float array, m
        Computed minus true position.
    """
    from ..model.machines import machine_offsets
    pts, _ = as_points(points)
    a, b, o = machine_offsets(geometry, deviations)
    legs = physical_lengths(pts[None], a[:, None, :], b[:, None, :]) - o[:, None, :]
    a0, b0 = geometry.joint_offsets()
    phys = legs + np.asarray(geometry.leg_offset)
    computed, valid = forward_ab(phys.reshape(-1, 3), a0, b0)
    if not valid.all():
        raise ValueError('some corner machines give leg lengths with no forward solution: '
                         'the tolerances are far too large')
    return np.asarray(computed.reshape(a.shape[0], pts.shape[0], 3) - pts[None])
