"""The kernels of the forward kinematics and of J Lambda_p J^T, each formula once per form.

Every formula has one numpy writing (in place, into preallocated arrays, vectorised
over a batch) and, where the per-message path needs it, one scalar writing in Python
floats (numpy's per-call overhead would dominate a single sample), side by side:

=========================  ===========================  ============================
formula                    numpy (batch)                scalar (one sample)
=========================  ===========================  ============================
closed-form forward        :func:`_forward_into`        :func:`_forward_one`
diagonal-Lambda_p J L J^T  :func:`_diagonal_into`       :func:`_diagonal_one`
full Lambda_p (machine)    :func:`_full_terms`          :func:`_full_one`
=========================  ===========================  ============================

The constants the scalar writings need are made once per configuration by
:func:`_forward_constants`, :func:`_diagonal_constants` and :func:`_full_constants`
(what :class:`~cmm_ros.core.model.kinematics_model.KinematicsModel` precomputes).
:func:`_covariance` and :class:`_DiagonalKernel` run the numpy writings chunk by
chunk. test/test_kernel_equivalence.py proves the two forms equal to rounding over the
measuring envelope, and both equal to the explicit ``J Lambda_p J^T``.

Notation (:mod:`cmm_ros.core.model.errormodel`): ``u_i = (x - a_i, y - b_i, z)``,
``w_i`` the columns of U^-1, ``w_i = (wx_i, wy_i, (alpha_i x + beta_i y + gamma_i) /
(D2 z))`` with geometry constants wx, wy, alpha, beta, gamma and D2 (twice the signed
area of the joint-offset triangle).
"""

from __future__ import annotations

import math

import numpy as np

from ..arrays import BoolArray, FloatArray
from .geometry import Geometry
from .layout import N_PARAMS, leg_block_indices

#: Points per vectorised block in :func:`_covariance`.
_CHUNK = 8192

#: Python-float tuples of the scalar writings (one leg's constants, one covariance).
Cov6 = tuple[float, float, float, float, float, float]


class _LegConstants:
    """Geometry constants of the explicit covariance formulas.

    See :class:`~cmm_ros.core.model.errormodel._Frames`.
    """

    def __init__(self, geometry: Geometry):
        a, b = geometry.joint_offsets()
        self.a, self.b = a, b
        self.d2 = float((a[1] - a[0]) * (b[2] - b[0]) - (a[2] - a[0]) * (b[1] - b[0]))
        self.rf = np.asarray(geometry.frame_radius)
        self.rp = np.asarray(geometry.platform_radius)
        self.cf, self.sf = np.cos(geometry.frame_angle), np.sin(geometry.frame_angle)
        self.cp, self.sp = np.cos(geometry.platform_angle), np.sin(geometry.platform_angle)
        # w_i = (wx_i, wy_i, (alpha_i x + beta_i y + gamma_i) / (D2 z))
        self.wx = np.empty(3)
        self.wy = np.empty(3)
        self.alpha = np.empty(3)
        self.beta = np.empty(3)
        self.gamma = np.empty(3)
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            self.wx[i] = (b[k] - b[j]) / self.d2
            self.wy[i] = (a[j] - a[k]) / self.d2
            self.alpha[i] = b[j] - b[k]
            self.beta[i] = a[k] - a[j]
            self.gamma[i] = a[j] * b[k] - a[k] * b[j]

# ------------------------------------------------------------------ forward
def _forward_block(lengths: FloatArray, a: FloatArray, b: FloatArray, out: FloatArray,
                   valid: BoolArray, work: FloatArray | None = None,
                   okb: BoolArray | None = None) -> None:
    """:func:`_forward_into` for one block, written into ``out`` (n, 3) (NaN rows where
    not ``valid``); ``work`` (7, >= n) and ``okb`` (>= n,) are optional work space."""
    n = lengths.shape[0]
    if work is None or okb is None:
        work = np.empty((7, n))
        okb = np.empty(n, dtype=bool)
    w = work[:, :n]
    _forward_into(lengths, a, b, w[0], w[1], w[2], valid, w[3:7], okb[:n])
    out[:, 0] = w[0]
    out[:, 1] = w[1]
    out[:, 2] = w[2]
    if not valid.all():
        out[~valid] = np.nan


def _forward_into(lengths: FloatArray, a: FloatArray, b: FloatArray, x: FloatArray,
                  y: FloatArray, z: FloatArray, ok: BoolArray, scratch: FloatArray,
                  okb: BoolArray) -> None:
    """The one writing of the closed-form forward solution (:mod:`~cmm_ros.core.model.kinematics`
    docstring), in place.

    Parameters
    ----------
    lengths : (n, 3) float array, m
        Physical leg lengths.
    a, b : (3,) or (n, 3) float arrays, m
        Planar joint offsets, shared or per sample.
    x, y, z : (n,) float arrays, m
        Receive the solution; ``z`` is 1.0 (a harmless placeholder) where not ``ok``.
    ok : (n,) bool array
        Receives False where the lengths admit no real solution with z > 0.
    scratch : (4, n) float array; okb : (n,) bool array
        Work space (no allocation per call:
        :class:`~cmm_ros.core.model.kinematics_model.KinematicsModel` reuses it chunk after chunk).
    """
    mul, add, sub = np.multiply, np.add, np.subtract
    t, u, r0, r1 = scratch[0], scratch[1], scratch[2], scratch[3]
    rad = z  # the radicand is accumulated in z, then replaced by its square root
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    s1 = a1 * a1 + b1 * b1
    m00, m01 = 2.0 * (a2 - a1), 2.0 * (b2 - b1)
    m10, m11 = 2.0 * (a3 - a1), 2.0 * (b3 - b1)
    det = m00 * m11 - m01 * m10
    l1, l2, l3 = lengths[:, 0], lengths[:, 1], lengths[:, 2]
    # r0 = (l1 - l2)(l1 + l2) + (a2^2 + b2^2) - s1, r1 likewise with leg 3
    sub(l1, l2, out=t)
    add(l1, l2, out=u)
    mul(t, u, out=r0)
    r0 += a2 * a2 + b2 * b2
    r0 -= s1
    sub(l1, l3, out=t)
    add(l1, l3, out=u)
    mul(t, u, out=r1)
    r1 += a3 * a3 + b3 * b3
    r1 -= s1
    # Cramer's rule for the 2x2 system
    mul(r0, m11, out=t)
    mul(r1, m01, out=u)
    sub(t, u, out=x)
    x /= det
    mul(r1, m00, out=t)
    mul(r0, m10, out=u)
    sub(t, u, out=y)
    y /= det
    # z^2: the mean of the three radicands
    rad.fill(0.0)
    for li, ai, bi in ((l1, a1, b1), (l2, a2, b2), (l3, a3, b3)):
        mul(li, li, out=t)
        sub(x, ai, out=u)
        mul(u, u, out=u)
        t -= u
        sub(y, bi, out=u)
        mul(u, u, out=u)
        t -= u
        rad += t
    rad /= 3.0
    # finite check too: absurdly large inputs overflow the squares rather than fail loudly
    np.greater(rad, 0.0, out=ok)
    np.isfinite(rad, out=okb)
    ok &= okb
    np.isfinite(x, out=okb)
    ok &= okb
    np.isfinite(y, out=okb)
    ok &= okb
    np.sqrt(rad, out=z, where=ok)
    np.logical_not(ok, out=okb)
    z[okb] = 1.0


def _forward_constants(a: FloatArray, b: FloatArray
                       ) -> tuple[float, float, float, float, float, float, float,
                                  tuple[float, float, float], tuple[float, float, float]]:
    """Constants of :func:`_forward_one` from (3,) joint offsets ``a``, ``b`` (m).

    The formulas of :func:`_forward_into` in Python floats (``k2``, ``k3`` folded with
    ``s1``, so equal to rounding: test_kernel_equivalence).
    """
    a1, a2, a3 = (float(v) for v in a)
    b1, b2, b3 = (float(v) for v in b)
    s1 = a1 * a1 + b1 * b1
    m00, m01 = 2.0 * (a2 - a1), 2.0 * (b2 - b1)
    m10, m11 = 2.0 * (a3 - a1), 2.0 * (b3 - b1)
    det = m00 * m11 - m01 * m10
    return (m00, m01, m10, m11, det, (a2 * a2 + b2 * b2) - s1,
            (a3 * a3 + b3 * b3) - s1, (a1, a2, a3), (b1, b2, b3))


def _forward_one(p1: float, p2: float, p3: float,
                 k: tuple[float, float, float, float, float, float, float,
                          tuple[float, float, float], tuple[float, float, float]]
                 ) -> tuple[float, float, float] | None:
    """:func:`_forward_into` for one sample of physical lengths (m), Python floats.

    ``k`` is :func:`_forward_constants`. Returns the point (m), or None where the
    lengths admit no real solution with z > 0.
    """
    m00, m01, m10, m11, det, k2, k3, (a1, a2, a3), (b1, b2, b3) = k
    r0 = (p1 - p2) * (p1 + p2) + k2
    r1 = (p1 - p3) * (p1 + p3) + k3
    x = (r0 * m11 - m01 * r1) / det
    y = (m00 * r1 - r0 * m10) / det
    rad = (p1 * p1 - (x - a1) ** 2 - (y - b1) ** 2
           + p2 * p2 - (x - a2) ** 2 - (y - b2) ** 2
           + p3 * p3 - (x - a3) ** 2 - (y - b3) ** 2) / 3.0
    if not (rad > 0.0 and math.isfinite(rad) and math.isfinite(x) and math.isfinite(y)):
        return None
    return x, y, math.sqrt(rad)


# ------------------------------------------------------------------ diagonal Lambda_p
def _add_radius_angle_into(d: FloatArray, ux: FloatArray, uy: FloatArray, cs: float,
                           sn: float, v_rest: float, v_angle: float, rho2: FloatArray,
                           t: FloatArray, u: FloatArray) -> None:
    """``d += (ux cs + uy sn)^2 v_rest + rho2 v_angle``, one radius-and-angle pair of a leg.

    With ``v_angle = R^2 var_th`` and ``v_rest = var_R - v_angle`` this is
    ``(ux cs + uy sn)^2 var_R + R^2 (ux sn - uy cs)^2 var_th`` (:func:`_diagonal_into`);
    ``t`` and ``u`` are work space.
    """
    np.multiply(ux, cs, out=t)
    np.multiply(uy, sn, out=u)
    t += u
    t *= t
    t *= v_rest
    d += t
    np.multiply(rho2, v_angle, out=u)
    d += u


def _diagonal_into(x: FloatArray, y: FloatArray, z: FloatArray, c: _LegConstants,
                   var: FloatArray, acc: FloatArray, scratch: FloatArray,
                   singular: BoolArray) -> None:
    """The one writing of the diagonal-Lambda covariance sum_i d_i w_i w_i^T, in place.

    ``d_i = sum_p c_ip^2 var_ip`` over leg i's five parameters (``var`` is (3, 5); the
    coefficients c_ip and the columns w_i of U^-1 as in
    :class:`~cmm_ros.core.model.errormodel._Frames`), using
    ``(ux sp - uy cp)^2 = rho^2 - (ux cp + uy sp)^2`` so that each angle costs one
    product.

    Parameters
    ----------
    x, y, z : (n,) float arrays, m
        Coordinates of the points (contiguous).
    c : _LegConstants
    var : (3, 5) float array
        Parameter variances in leg-block order.
    acc : (6, n) float array
        Receives xx, xy, xz, yy, yz, zz, m^2.
    scratch : (10, n) float array
        Work space (no allocation per call:
        :class:`~cmm_ros.core.model.kinematics_model.KinematicsModel` reuses it).
    singular : (n,) bool array
        Receives the singular-point mask (the criterion of
        :class:`~cmm_ros.core.model.errormodel._Frames`).
    """
    mul, sub = np.multiply, np.subtract
    xx, xy, xz, yy, yz, zz = acc
    ux, uy, rho2, l2, d, t, u, lprod, z2, inv = scratch
    mul(z, z, out=z2)
    mul(z, c.d2, out=t)
    np.divide(1.0, t, out=inv)
    acc.fill(0.0)
    lprod.fill(1.0)
    for i in range(3):
        vp = c.rp[i] ** 2 * var[i, 3]
        vf = c.rf[i] ** 2 * var[i, 4]
        wxi, wyi = c.wx[i], c.wy[i]
        sub(x, c.a[i], out=ux)
        sub(y, c.b[i], out=uy)
        mul(ux, ux, out=rho2)
        mul(uy, uy, out=u)
        rho2 += u
        np.add(rho2, z2, out=l2)
        lprod *= l2
        mul(l2, var[i, 0], out=d)
        # Rp and thp: (ux cp + uy sp)^2 vRp + Rp^2 (ux sp - uy cp)^2 vthp; Rf and thf
        _add_radius_angle_into(d, ux, uy, c.cp[i], c.sp[i], var[i, 1] - vp, vp, rho2, t, u)
        _add_radius_angle_into(d, ux, uy, c.cf[i], c.sf[i], var[i, 2] - vf, vf, rho2, t, u)
        mul(d, wxi * wxi, out=u)
        xx += u
        mul(d, wxi * wyi, out=u)
        xy += u
        mul(d, wyi * wyi, out=u)
        yy += u
        # z component of w_i: (alpha_i x + beta_i y + gamma_i) / (D2 z)
        mul(x, c.alpha[i], out=t)
        mul(y, c.beta[i], out=u)
        t += u
        t += c.gamma[i]
        t *= inv
        d *= t
        mul(d, wxi, out=u)
        xz += u
        mul(d, wyi, out=u)
        yz += u
        d *= t
        zz += d
    mul(z2, c.d2 * c.d2, out=t)
    mul(lprod, 1e-24, out=u)
    np.greater(t, u, out=singular)
    np.logical_not(singular, out=singular)


def _diagonal_constants(c: _LegConstants, var: FloatArray) -> tuple[tuple[float, ...], ...]:
    """Per-leg Python-float constants of :func:`_diagonal_one` (``var`` (3, 5) variances)."""
    legs = []
    for i in range(3):
        v = var[i]
        vp = float(c.rp[i] ** 2 * v[3])
        vf = float(c.rf[i] ** 2 * v[4])
        legs.append((float(c.a[i]), float(c.b[i]), float(v[0]), float(c.cp[i]),
                     float(c.sp[i]), float(v[1]) - vp, float(c.cf[i]), float(c.sf[i]),
                     float(v[2]) - vf, vp + vf, float(c.wx[i]), float(c.wy[i]),
                     float(c.alpha[i]), float(c.beta[i]), float(c.gamma[i])))
    return tuple(legs)


def _diagonal_one(x: float, y: float, z: float, legs: tuple[tuple[float, ...], ...],
                  d2: float) -> Cov6 | None:
    """:func:`_diagonal_into` for one point (m), Python floats.

    ``legs`` is :func:`_diagonal_constants`, ``d2`` the constant D2 (m^2). Returns
    (xx, xy, xz, yy, yz, zz) in m^2, or None at a singular configuration.
    """
    z2 = z * z
    inv = 1.0 / (d2 * z)
    xx = xy = yy = xz = yz = zz = 0.0
    lprod = 1.0
    for (ai, bi, vl, cp, sp, vp_rest, cf, sf, vf_rest, vpf, wxi, wyi, al, be,
         ga) in legs:
        ux = x - ai
        uy = y - bi
        rho2 = ux * ux + uy * uy
        l2 = rho2 + z2
        lprod *= l2
        tp = ux * cp + uy * sp
        tf = ux * cf + uy * sf
        d = l2 * vl + tp * tp * vp_rest + tf * tf * vf_rest + rho2 * vpf
        xx += d * (wxi * wxi)
        xy += d * (wxi * wyi)
        yy += d * (wyi * wyi)
        wz = (x * al + y * be + ga) * inv
        d *= wz
        xz += d * wxi
        yz += d * wyi
        zz += d * wz
    if not (d2 * d2 * z2 > 1e-24 * lprod):
        return None
    return xx, xy, xz, yy, yz, zz


# ------------------------------------------------------------------ full Lambda_p
def _machine_form(geometry: Geometry, lam: FloatArray) -> FloatArray:
    """:func:`machine_covariance` of an already validated (15, 15) ``lam``."""
    rf = np.asarray(geometry.frame_radius)
    rp = np.asarray(geometry.platform_radius)
    cf, sf = np.cos(geometry.frame_angle), np.sin(geometry.frame_angle)
    cp, sp = np.cos(geometry.platform_angle), np.sin(geometry.platform_angle)
    t = np.zeros((9, N_PARAMS))
    for i in range(3):
        il, irp, irf, ithp, ithf = leg_block_indices(i)
        t[3 * i, [irp, irf, ithp, ithf]] = (-cp[i], cf[i], rp[i] * sp[i], -rf[i] * sf[i])
        t[3 * i + 1, [irp, irf, ithp, ithf]] = (-sp[i], sf[i], -rp[i] * cp[i], rf[i] * cf[i])
        t[3 * i + 2, il] = 1.0
    out = t @ lam @ t.T
    return np.asarray(0.5 * (out + out.T))


def _full_terms(pts: FloatArray, c: _LegConstants, lam_m: FloatArray
                ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray,
                           FloatArray, BoolArray]:
    """(xx, xy, xz, yy, yz, zz, singular) for a full Lambda through its (9, 9) machine form.

    With q_i = (ux_i, uy_i, L_i) the sensitivities of G_i to (a_i, b_i, o_i),
    ``M_ij = q_i^T Lambda_m[i, j] q_j`` and ``Lambda_F = sum_ij M_ij w_i w_j^T``
    (``w_i`` the columns of U^-1, :class:`~cmm_ros.core.model.errormodel._Frames`).
    """
    x = np.ascontiguousarray(pts[:, 0])
    y = np.ascontiguousarray(pts[:, 1])
    z = np.ascontiguousarray(pts[:, 2])
    z2 = z * z
    inv = 1.0 / (c.d2 * z)
    lprod = np.ones_like(x)
    q = []
    wz = []
    for i in range(3):
        ux = x - c.a[i]
        uy = y - c.b[i]
        l2 = ux * ux + uy * uy + z2
        lprod *= l2
        q.append((ux, uy, np.sqrt(l2)))
        w = x * c.alpha[i]
        w += y * c.beta[i]
        w += c.gamma[i]
        w *= inv
        wz.append(w)
    xx = np.zeros_like(x)
    xy = np.zeros_like(x)
    yy = np.zeros_like(x)
    xz = np.zeros_like(x)
    yz = np.zeros_like(x)
    zz = np.zeros_like(x)
    for i in range(3):
        for j in range(i, 3):
            blk = lam_m[3 * i:3 * i + 3, 3 * j:3 * j + 3]
            m = np.zeros_like(x)
            for r in range(3):
                for s_ in range(3):
                    v = blk[r, s_]
                    if v != 0.0:
                        m += (v * q[i][r]) * q[j][s_]
            # symmetric pair (i, j) and (j, i) contribute w_i w_j^T + w_j w_i^T
            f = 1.0 if i == j else 2.0
            xx += m * (f * c.wx[i] * c.wx[j])
            yy += m * (f * c.wy[i] * c.wy[j])
            xy += m * (0.5 * f * (c.wx[i] * c.wy[j] + c.wx[j] * c.wy[i]))
            xz += m * (0.5 * f * (c.wx[i] * wz[j] + c.wx[j] * wz[i]))
            yz += m * (0.5 * f * (c.wy[i] * wz[j] + c.wy[j] * wz[i]))
            zz += m * (f * wz[i] * wz[j])
    det2 = c.d2 * c.d2 * z2
    return xx, xy, xz, yy, yz, zz, ~(det2 > 1e-24 * lprod)


def _full_constants(c: _LegConstants, lam_m: FloatArray
                    ) -> tuple[tuple[tuple[float, ...], ...],
                               tuple[tuple[int, int, float, tuple[float, ...]], ...]]:
    """Python-float constants of :func:`_full_one` from the (9, 9) machine form ``lam_m``.

    Returns the per-leg ``(wx, wy, alpha, beta, gamma, a, b)`` and the upper blocks
    ``(i, j, f, Lambda_m[i, j] row-major)`` with ``f`` 2 off the diagonal (symmetry).
    """
    blocks = tuple(
        (i, j, 1.0 if i == j else 2.0,
         tuple(float(v) for v in lam_m[3 * i:3 * i + 3, 3 * j:3 * j + 3].reshape(-1)))
        for i in range(3) for j in range(i, 3))
    w = tuple((float(c.wx[i]), float(c.wy[i]), float(c.alpha[i]), float(c.beta[i]),
               float(c.gamma[i]), float(c.a[i]), float(c.b[i])) for i in range(3))
    return w, blocks


def _full_one(x: float, y: float, z: float, w: tuple[tuple[float, ...], ...],
              blocks: tuple[tuple[int, int, float, tuple[float, ...]], ...],
              d2: float) -> Cov6 | None:
    """:func:`_full_terms` for one point (m), Python floats.

    ``w``, ``blocks`` are :func:`_full_constants`, ``d2`` the constant D2 (m^2).
    Returns (xx, xy, xz, yy, yz, zz) in m^2, or None at a singular configuration.
    """
    z2 = z * z
    inv = 1.0 / (d2 * z)
    q = []
    wz = []
    lprod = 1.0
    for _wx, _wy, al, be, ga, ai, bi in w:
        ux = x - ai
        uy = y - bi
        l2 = ux * ux + uy * uy + z2
        lprod *= l2
        q.append((ux, uy, math.sqrt(l2)))
        wz.append((x * al + y * be + ga) * inv)
    if not (d2 * d2 * z2 > 1e-24 * lprod):
        return None
    xx = xy = yy = xz = yz = zz = 0.0
    for i, j, f, (b00, b01, b02, b10, b11, b12, b20, b21, b22) in blocks:
        qi0, qi1, qi2 = q[i]
        qj0, qj1, qj2 = q[j]
        m = (qi0 * (b00 * qj0 + b01 * qj1 + b02 * qj2)
             + qi1 * (b10 * qj0 + b11 * qj1 + b12 * qj2)
             + qi2 * (b20 * qj0 + b21 * qj1 + b22 * qj2)) * f
        wxi, wyi = w[i][0], w[i][1]
        wxj, wyj = w[j][0], w[j][1]
        wzi, wzj = wz[i], wz[j]
        xx += m * wxi * wxj
        yy += m * wyi * wyj
        zz += m * wzi * wzj
        h = 0.5 * m
        xy += h * (wxi * wyj + wxj * wyi)
        xz += h * (wxi * wzj + wxj * wzi)
        yz += h * (wyi * wzj + wyj * wzi)
    return xx, xy, xz, yy, yz, zz


# ------------------------------------------------------------------ chunked drivers
def _covariance(pts: FloatArray, c: _LegConstants, var: FloatArray,
                lam_m: FloatArray | None) -> tuple[FloatArray, BoolArray]:
    """Lambda_F (N, 3, 3) of (N, 3) points and the singular-point mask, chunk by chunk.

    :func:`_diagonal_into` (``var`` (3, 5) variances in leg-block order) when ``lam_m``
    is None, else :func:`_full_terms` with ``lam_m`` the (9, 9) machine form. Singular
    points get garbage (possibly inf/NaN) covariances; the caller decides.
    """
    n = pts.shape[0]
    cov = np.empty((n, 3, 3))
    bad = np.zeros(n, dtype=bool)
    work = np.empty((19, min(n, _CHUNK)))
    # chunks small enough that every temporary stays in cache (memory-bound otherwise)
    for s in range(0, n, _CHUNK):
        e = min(s + _CHUNK, n)
        if lam_m is None:
            w = work[:, :e - s]
            for j in range(3):
                w[j] = pts[s:e, j]
            _diagonal_into(w[0], w[1], w[2], c, var, w[3:9], w[9:19], bad[s:e])
            xx, xy, xz, yy, yz, zz = w[3:9]
        else:
            xx, xy, xz, yy, yz, zz, bad[s:e] = _full_terms(pts[s:e], c, lam_m)
        blk = cov[s:e]
        blk[:, 0, 0] = xx
        blk[:, 0, 1] = blk[:, 1, 0] = xy
        blk[:, 0, 2] = blk[:, 2, 0] = xz
        blk[:, 1, 1] = yy
        blk[:, 1, 2] = blk[:, 2, 1] = yz
        blk[:, 2, 2] = zz
    return cov, bad


class _DiagonalKernel:
    """Scratch buffers for :func:`_forward_into` followed by
    :func:`_diagonal_into` on one chunk: no allocation (hence no page faults) per chunk."""

    def __init__(self, c: _LegConstants, var: FloatArray, a: FloatArray, b: FloatArray,
                 size: int):
        self.c, self.var, self.a, self.b = c, var, a, b
        self.size = size
        self.buf = np.empty((23, size))
        self.ok = np.empty(size, dtype=bool)
        self.okb = np.empty(size, dtype=bool)

    def run(self, phys: FloatArray, points_out: FloatArray, cov_out: FloatArray,
            valid: BoolArray, singular: BoolArray) -> None:
        """Solve (n, 3) physical lengths ``phys`` (n <= size) into the given views."""
        n = phys.shape[0]
        buf = self.buf[:, :n]
        x, y, z = buf[0], buf[1], buf[2]
        acc, scratch = buf[3:9], buf[9:19]
        ok, okb = self.ok[:n], self.okb[:n]
        _forward_into(phys, self.a, self.b, x, y, z, ok, buf[19:23], okb)
        valid[:] = ok
        points_out[:, 0] = x
        points_out[:, 1] = y
        points_out[:, 2] = z
        _diagonal_into(x, y, z, self.c, self.var, acc, scratch, singular)
        for j in range(6):
            cov_out[:, j] = acc[j]
        if not ok.all():
            points_out[~ok] = np.nan
