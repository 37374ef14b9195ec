"""Workspace guard: may the machine be sent to a requested target? (pure numpy).

Checks, in this order, with the first failing one as the reason:

``invalid``
    a coordinate is not finite;
``wrong_frame``
    the request is not expressed in ``cmm_frame``;
``outside_frame``
    the (x, y) projection is not inside the frame triangle (the triangle of the frame
    joints f_i, shrunk by ``frame_margin``; for the nominal machine this is the source's
    ``x <= Rf``, ``x >= -Rf/2``, ``|y| <= (Rf - x) tan 30 deg``);
``unreachable``
    z <= 0, or a physical leg length (inverse kinematics with the nominal geometry)
    outside [l_min, l_max];
``cone_angle``
    a spherical joint would be tilted more than ``max_cone_angle`` (0 = no limit). The
    cone angle of leg i is the angle between the leg and the z-axis, arccos(z / L_i); it
    is the same at both ends because the platform stays parallel to the frame;
``sigma_too_high``
    the largest principal standard deviation sqrt(lambda_max(Lambda_F)) of the
    15-parameter output covariance exceeds ``sigma_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arrays import BoolArray, FloatArray
from .config import CmmConfig
from .errormodel import K95_3D, output_covariance, principal_sigma
from .kinematics import physical_lengths

__all__ = ['REASONS', 'GuardLimits', 'GuardDecision', 'GuardEvaluation', 'WorkspaceGuard']


#: Machine-readable rejection reasons, in the order the checks run.
REASONS: tuple[str, ...] = ('invalid', 'wrong_frame', 'outside_frame', 'unreachable',
                            'cone_angle', 'sigma_too_high')

#: Frame id every target must be expressed in.
CMM_FRAME = 'cmm_frame'


@dataclass(frozen=True)
class GuardLimits:
    """Limits of the guard beyond the geometry's leg range.

    Parameters
    ----------
    sigma_max : float, m
        Limit on the largest principal standard deviation (> 0).
    max_cone_angle : float, rad
        Spherical-joint cone angle limit in [0, pi/2); 0 disables the check.
    frame_margin : float, m
        Distance the target must keep from the frame triangle's edges (>= 0).
    """

    sigma_max: float = 1e-6
    max_cone_angle: float = 0.0
    frame_margin: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma_max) and self.sigma_max > 0.0):
            raise ValueError(f'guard.sigma_max must be finite and > 0 m, got {self.sigma_max!r}')
        if not (math.isfinite(self.max_cone_angle) and 0.0 <= self.max_cone_angle < math.pi / 2):
            raise ValueError('guard.max_cone_angle must be in [0, pi/2) rad, '
                             f'got {self.max_cone_angle!r}')
        if not (math.isfinite(self.frame_margin) and self.frame_margin >= 0.0):
            raise ValueError(
                f'guard.frame_margin must be finite and >= 0 m, got {self.frame_margin!r}')


@dataclass(frozen=True)
class GuardDecision:
    """The verdict on one target.

    Attributes
    ----------
    accepted : bool
        True when every check passed: the target may be sent to the machine.
    reason : str or None
        One of :data:`REASONS` when rejected.
    values : dict of str to float
        The deciding numbers (SI): target, physical legs, limits, frame margin, cone
        angle, principal sigma and ``k95 * sigma``; only those that were evaluated.
    """

    accepted: bool
    reason: str | None
    values: dict[str, float]


@dataclass(frozen=True)
class GuardEvaluation:
    """Vectorised results of :meth:`WorkspaceGuard.evaluate` for N targets.

    Attributes
    ----------
    points : (N, 3) float array, m
    reason : (N,) int array
        Index into :data:`REASONS`, or -1 when accepted (``wrong_frame`` never occurs here).
    legs : (N, 3) float array, m
        Physical leg lengths (NaN for non-finite points).
    frame_margin : (N,) float array, m
        Signed distance to the nearest frame-triangle edge (> 0 inside).
    cone_angle : (N,) float array, rad
        Largest joint cone angle (NaN where z <= 0).
    sigma : (N,) float array, m
        Largest principal sigma (NaN where not evaluated: earlier check failed).
    """

    points: FloatArray
    reason: NDArray[np.int_]
    legs: FloatArray
    frame_margin: FloatArray
    cone_angle: FloatArray
    sigma: FloatArray

    @property
    def accepted(self) -> BoolArray:
        """(N,) bool."""
        return self.reason < 0


class WorkspaceGuard:
    """Decides whether targets are safe and measurable with the nominal geometry.

    Parameters
    ----------
    config : CmmConfig
        Nominal geometry (leg range, frame triangle) and tolerances (covariance).
    limits : GuardLimits
    """

    def __init__(self, config: CmmConfig, limits: GuardLimits | None = None):
        self.config = config
        self.limits = limits if limits is not None else GuardLimits()
        g = config.geometry
        self._a, self._b = g.joint_offsets()
        self._param_cov = config.parameter_covariance
        f = g.frame_joints()[:, :2]
        # inward unit normals n_k and offsets c_k of the triangle's edges: n_k . p + c_k >= 0
        centre = f.mean(axis=0)
        normals = np.empty((3, 2))
        offsets = np.empty(3)
        for k in range(3):
            p, q = f[k], f[(k + 1) % 3]
            n = np.array([-(q - p)[1], (q - p)[0]])
            n /= np.linalg.norm(n)
            if n @ (centre - p) < 0:
                n = -n
            normals[k] = n
            offsets[k] = -n @ p
        self._normals, self._offsets = normals, offsets

    def frame_margin(self, points: Any) -> FloatArray:
        """Signed distance of (N, 3) points' xy from the nearest frame edge (> 0 inside), m."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        with np.errstate(over='ignore', invalid='ignore'):  # huge xy -> -inf: outside
            return (pts[:, :2] @ self._normals.T + self._offsets).min(axis=1)

    def evaluate(self, points: Any) -> GuardEvaluation:
        """Run every check on a batch of targets.

        Parameters
        ----------
        points : (N, 3) or (3,) array_like, m
            Targets in ``cmm_frame`` (the frame id is checked by :meth:`decide`).

        Returns
        -------
        GuardEvaluation
        """
        pts = np.asarray(points, dtype=float)
        if pts.ndim == 1:
            pts = pts[None, :]
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f'targets must have shape (3,) or (N, 3) in m, got {pts.shape}')
        n = pts.shape[0]
        g = self.config.geometry
        reason = np.full(n, -1)
        finite = np.isfinite(pts).all(axis=1)
        reason[~finite] = REASONS.index('invalid')
        safe = np.where(finite[:, None], pts, 0.0)
        margin = np.where(finite, self.frame_margin(safe), np.nan)
        outside = finite & ~(margin >= self.limits.frame_margin)
        reason[outside & (reason < 0)] = REASONS.index('outside_frame')
        with np.errstate(over='ignore', invalid='ignore'):  # huge targets -> inf: unreachable
            legs = physical_lengths(safe, self._a, self._b)
        legs[~finite] = np.nan
        z = safe[:, 2]
        in_range = (z > 0.0) & ((legs >= g.l_min) & (legs <= g.l_max)).all(axis=1)
        reason[~in_range & (reason < 0)] = REASONS.index('unreachable')
        with np.errstate(invalid='ignore', divide='ignore'):
            cone = np.where(finite & (z > 0.0),
                            np.arccos(np.clip(z / legs.max(axis=1), -1.0, 1.0)), np.nan)
        if self.limits.max_cone_angle > 0.0:
            reason[(cone > self.limits.max_cone_angle) & (reason < 0)] = \
                REASONS.index('cone_angle')
        sigma = np.full(n, np.nan)
        todo = np.flatnonzero(reason < 0)
        if todo.size:
            cov = output_covariance(pts[todo], g, self._param_cov)
            sigma[todo] = principal_sigma(cov)
            high = todo[~(sigma[todo] <= self.limits.sigma_max)]
            reason[high] = REASONS.index('sigma_too_high')
        return GuardEvaluation(pts, reason, legs, margin, cone, sigma)

    def decide(self, point: Any, frame_id: str = CMM_FRAME) -> GuardDecision:
        """The verdict on one target with its deciding numbers.

        Parameters
        ----------
        point : (3,) array_like, m
        frame_id : str
            Must be ``'cmm_frame'``.
        """
        try:
            pt = np.asarray(point, dtype=float).reshape(3)
        except (TypeError, ValueError):
            return GuardDecision(False, 'invalid', {})
        values: dict[str, float] = {'x': float(pt[0]), 'y': float(pt[1]), 'z': float(pt[2])}
        if not np.isfinite(pt).all():  # checked first, as documented (REASONS order)
            return GuardDecision(False, 'invalid', values)
        if frame_id != CMM_FRAME:
            return GuardDecision(False, 'wrong_frame', values)
        ev = self.evaluate(pt)
        g = self.config.geometry
        code = int(ev.reason[0])
        if np.isfinite(ev.frame_margin[0]):
            values['frame_margin'] = float(ev.frame_margin[0])
            values['frame_margin_min'] = self.limits.frame_margin
        if np.isfinite(ev.legs[0]).all():
            for i in range(3):
                values[f'leg_{i + 1}'] = float(ev.legs[0, i])
            values['l_min'] = g.l_min
            values['l_max'] = g.l_max
        if np.isfinite(ev.cone_angle[0]):
            values['cone_angle'] = float(ev.cone_angle[0])
            values['max_cone_angle'] = self.limits.max_cone_angle
        if np.isfinite(ev.sigma[0]):
            values['sigma_principal'] = float(ev.sigma[0])
            values['sigma_max'] = self.limits.sigma_max
            values['k95'] = K95_3D
            values['u95'] = K95_3D * float(ev.sigma[0])
        reason = None if code < 0 else REASONS[code]
        return GuardDecision(code < 0, reason, values)
