"""First-order error model: the 3x15 Jacobian and the output covariance J Lambda J^T.

Implicit differentiation of ``G_i = (x - a_i)^2 + (y - b_i)^2 + z^2 - L_i^2 = 0``
(model.md section 6). With ``u_i = (x - a_i, y - b_i, z)`` stacked as the rows of
``U`` (so ``dG/dX = 2 U``) and ``dG_i/dp = -2 c_ip`` for the five parameters of leg i,
``J = U^-1 C`` where ``C`` (3 x 15) is block-sparse: leg i's row holds

    c_l   = L_i
    c_Rf  =  u_ix cos thf_i + u_iy sin thf_i
    c_Rp  = -(u_ix cos thp_i + u_iy sin thp_i)
    c_thf = Rf_i (u_iy cos thf_i - u_ix sin thf_i)
    c_thp = Rp_i (u_ix sin thp_i - u_iy cos thp_i)

so ``Lambda_F = U^-1 (C Lambda_p C^T) U^-T``. The 3x3 middle matrix is cheap to
form from the 5 coefficients per leg, which is why the batched covariance does not
need the full (N, 3, 15) Jacobian.

The random (interferometer) part of a point's covariance goes through the leg columns
only, ``J_l diag(noise_sigma^2 / samples) J_l^T`` (:func:`random_covariance`); in
parameter space it is :meth:`ParameterCovariance.with_reading_noise`.

This module is the public API (J, Lambda_F, the random part, the machine form, the
constants). The
formulas' numpy and scalar writings are in :mod:`~cmm_ros.core.model._kernels`; the
per-configuration :class:`KinematicsModel` (re-exported here) is in
:mod:`~cmm_ros.core.model.kinematics_model`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..arrays import FloatArray
from ._kernels import _covariance, _LegConstants
from .config import ParameterCovariance, as_parameter_covariance
from .geometry import Geometry
from .kinematics import KinematicsError, as_points
from .kinematics_model import DEFAULT_RANGE_MARGIN, STATUS_NAMES, KinematicsModel
from .layout import N_LEGS, N_PARAMS, leg_block_indices
from .noise import check_noise

__all__ = [
    'SingularConfigurationError',
    'jacobian',
    'leg_jacobian',
    'output_covariance',
    'random_covariance',
    'validate_parameter_covariance',
    'ParameterCovariance',
    'machine_covariance',
    'principal_sigma',
    'K95_3D',
    'DEFAULT_RANGE_MARGIN',
    'KinematicsModel',
    'STATUS_NAMES',
]


#: 95 % coverage factor of a 3-D Gaussian ellipsoid: sqrt(chi2_3^-1(0.95)) (JCGM 102 7.7).
K95_3D = 2.7954834829151074


class SingularConfigurationError(KinematicsError):
    """The leg directions are (nearly) coplanar, e.g. z -> 0: no finite Jacobian."""


class _Frames:
    """Explicit components of U^-1 and of the per-leg coefficients (no (N,3,3) temporaries).

    With u_i = (x - a_i, y - b_i, z), the columns of U^-1 are w_i = (u_j x u_k) / det
    for (i, j, k) cyclic. Because u_j - u_k = (a_k - a_j, b_k - b_j, 0), the x and y
    components of w_i are geometry constants and det = D2 z with the constant
    D2 = det[[ux, uy, 1]] (twice the signed area of the joint-offset triangle):

        w_i = ((b_k - b_j) / D2, (a_j - a_k) / D2, (ux_j uy_k - uy_j ux_k) / (D2 z)).

    Attributes
    ----------
    ux, uy : (N, 3) arrays, m (leg i in column i); z : (N,) array, m
    wx, wy : (3,) arrays, 1/m (constant x and y components of w_i)
    wz : (N, 3) array, 1/m (z components of w_i)
    l2 : (N, 3) array, m^2 (squared physical leg lengths)
    """

    __slots__ = ('ux', 'uy', 'z', 'wx', 'wy', 'wz', 'l2')

    def __init__(self, pts: FloatArray, geometry: Geometry):
        a, b = geometry.joint_offsets()
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        ux = x[:, None] - a
        uy = y[:, None] - b
        z2 = z * z
        l2 = ux * ux + uy * uy + z2[:, None]
        d2 = float((a[1] - a[0]) * (b[2] - b[0]) - (a[2] - a[0]) * (b[1] - b[0]))
        det = d2 * z
        # same criterion as |det U| > 1e-12 prod_i |u_i| (a norm bound of the rows)
        bad = ~(det * det > 1e-24 * (l2[:, 0] * l2[:, 1] * l2[:, 2]))
        if bad.any():
            idx = np.flatnonzero(bad)
            raise SingularConfigurationError(
                f'{idx.size} point(s) are at a singular configuration (legs coplanar), first '
                f'at index {idx[0]}: {pts[idx[0]].tolist()} m')
        wz = np.empty_like(ux)
        inv_det = 1.0 / det
        wx = np.empty(3)
        wy = np.empty(3)
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            wx[i] = (b[k] - b[j]) / d2
            wy[i] = (a[j] - a[k]) / d2
            wz[:, i] = (ux[:, j] * uy[:, k] - uy[:, j] * ux[:, k]) * inv_det
        self.ux, self.uy, self.z = ux, uy, z
        self.wx, self.wy, self.wz, self.l2 = wx, wy, wz, l2

    def uinv(self) -> FloatArray:
        """U^-1 as an (N, 3, 3) array (row = x, y, z; column = leg)."""
        n = self.z.shape[0]
        out = np.empty((n, 3, 3))
        out[:, 0, :] = self.wx
        out[:, 1, :] = self.wy
        out[:, 2, :] = self.wz
        return out

    def coefficients(self, geometry: Geometry) -> FloatArray:
        """Per-leg coefficients C (N, 3, 5) in leg-block order (l, Rp, Rf, thp, thf)."""
        ux, uy = self.ux, self.uy
        rf = np.asarray(geometry.frame_radius)
        rp = np.asarray(geometry.platform_radius)
        cf, sf = np.cos(geometry.frame_angle), np.sin(geometry.frame_angle)
        cp, sp = np.cos(geometry.platform_angle), np.sin(geometry.platform_angle)
        coeff = np.empty(ux.shape + (5,))
        coeff[..., 0] = np.sqrt(self.l2)               # l
        coeff[..., 1] = -(ux * cp + uy * sp)          # Rp
        coeff[..., 2] = ux * cf + uy * sf             # Rf
        coeff[..., 3] = rp * (ux * sp - uy * cp)      # thp
        coeff[..., 4] = rf * (uy * cf - ux * sf)      # thf
        return coeff


def _frames(pts: FloatArray, geometry: Geometry) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return U^-1 (N,3,3), the per-leg coefficients C (N,3,5) and lengths (N,3)."""
    fr = _Frames(pts, geometry)
    coeff = fr.coefficients(geometry)
    return fr.uinv(), coeff, coeff[..., 0].copy()


def jacobian(points: Any, geometry: Geometry) -> FloatArray:
    """Sensitivity of the probe position to the 15 parameters.

    Parameters
    ----------
    points : (3,) or (N, 3) array_like, m
        Probe positions (evaluated with the nominal geometry).
    geometry : Geometry

    Returns
    -------
    J : (3, 15) or (N, 3, 15) float array
        dF/dp in canonical parameter order (columns: m/m for legs and radii, m/rad
        for angles).

    Raises
    ------
    SingularConfigurationError
        Where the three leg directions are coplanar.
    """
    pts, single = as_points(points)
    uinv, coeff, _ = _frames(pts, geometry)
    jac = np.zeros((pts.shape[0], 3, N_PARAMS))
    for leg in range(N_LEGS):
        # column block of leg `leg`: U^-1[:, :, leg] (N,3) outer coeff[:, leg, :] (N,5)
        jac[:, :, list(leg_block_indices(leg))] = uinv[:, :, leg, None] * coeff[:, None, leg, :]
    return jac[0] if single else jac


def leg_jacobian(points: Any, geometry: Geometry) -> FloatArray:
    """dF/dl, the 3x3 sensitivity to the three leg readings, (N, 3, 3) or (3, 3)."""
    pts, single = as_points(points)
    uinv, coeff, _ = _frames(pts, geometry)
    out = uinv * coeff[:, None, :, 0]
    return out[0] if single else out


def validate_parameter_covariance(cov: Any) -> FloatArray:
    """Check a parameter covariance: (15,) variances or a (15, 15) symmetric PSD matrix.

    The checks of :class:`~cmm_ros.core.model.config.ParameterCovariance`;
    kernels take that type (or build it once) so that a diagonal one stays diagonal.

    Returns
    -------
    (15, 15) float array
        A new (writable) dense matrix.
    """
    return np.array(as_parameter_covariance(cov).matrix)


def output_covariance(points: Any, geometry: Geometry, param_cov: Any) -> FloatArray:
    """Covariance of the probe position, Lambda_F = J Lambda_p J^T.

    Parameters
    ----------
    points : (3,) or (N, 3) array_like, m
    geometry : Geometry
        Nominal geometry the Jacobian is evaluated with.
    param_cov : (15,) or (15, 15) array_like, or ParameterCovariance
        Parameter variances or full (correlated) covariance, canonical order.

    Returns
    -------
    (3, 3) or (N, 3, 3) float array, m^2
        Full covariance (correlations between x, y, z kept).
    """
    lam = as_parameter_covariance(param_cov)
    pts, single = as_points(points)
    with np.errstate(divide='ignore', invalid='ignore'):  # singular points raise below
        cov, bad = _covariance(pts, _LegConstants(geometry), lam.leg_blocks(),
                               None if lam.is_diagonal else lam.machine_form(geometry))
    if bad.any():
        idx = np.flatnonzero(bad)
        raise SingularConfigurationError(
            f'{idx.size} point(s) are at a singular configuration (legs coplanar), first '
            f'at index {idx[0]}: {pts[idx[0]].tolist()} m')
    return cov[0] if single else cov


def random_covariance(points: Any, geometry: Geometry, noise_sigma: float, samples: int = 1
                      ) -> FloatArray:
    """Random (interferometer) part of the covariance of points, ``J_l diag J_l^T``.

    Parameters
    ----------
    points : (3,) or (N, 3) array_like, m
    geometry : Geometry
    noise_sigma : float, m
        Per reading.
    samples : int >= 1
        Readings averaged per point.

    Returns
    -------
    (3, 3) or (N, 3, 3) float array, m^2

    Raises
    ------
    NoiseError
        For a bad ``noise_sigma`` or ``samples``.
    """
    check_noise(noise_sigma, samples)
    jl = leg_jacobian(points, geometry)
    return np.asarray(jl @ np.swapaxes(jl, -1, -2) * (noise_sigma ** 2 / samples))


def machine_covariance(geometry: Geometry, param_cov: Any) -> FloatArray:
    """Covariance of the nine kinematic numbers (a_i, b_i, o_i) from a 15-parameter one.

    Only the planar joint offsets ``a_i = Rf_i cos thf_i - Rp_i cos thp_i``,
    ``b_i = Rf_i sin thf_i - Rp_i sin thp_i`` and the leg zero offsets ``o_i`` (the
    ``l_i`` entries) enter the kinematics, so to first order
    ``J Lambda_p J^T = J_m (T Lambda_p T^T) J_m^T`` with ``T = d(a, b, o)/dp`` (9 x 15).

    Parameters
    ----------
    geometry : Geometry
    param_cov : (15,) or (15, 15) array_like, or ParameterCovariance
        Canonical parameter variances or covariance.

    Returns
    -------
    (9, 9) float array, m^2
        In leg-block order ``a1 b1 o1 a2 b2 o2 a3 b3 o3``; a new array (the form is made
        once per ParameterCovariance and geometry: :meth:`ParameterCovariance.machine_form`).
    """
    return np.array(as_parameter_covariance(param_cov).machine_form(geometry))


def principal_sigma(cov: Any) -> FloatArray:
    """Largest principal standard deviation sqrt(lambda_max) of (N,3,3) or (3,3) covariances, m."""
    arr = np.asarray(cov, dtype=float)
    w = np.linalg.eigvalsh(arr)
    return np.sqrt(np.maximum(w[..., -1], 0.0))
