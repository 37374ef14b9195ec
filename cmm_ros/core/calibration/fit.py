"""Kinematic calibration of the tripod against a reference artifact (pure numpy/scipy).

Model
-----
Only nine numbers enter the kinematics (model.md section 3): the planar joint
offsets ``(a_i, b_i)`` and the interferometer zero offsets ``o_i``. A probed sphere
centre ``c_s`` of an artifact in placement ``k`` sits at ``X = R_k c_s + t_k`` and the
interferometer of leg ``i`` reads

    r_i = || X - (a_i, b_i, 0) || - o_i.

The unknowns are the machine vector ``m = (a1 a2 a3 b1 b2 b3 o1 o2 o3)`` and six pose
parameters per placement (a rotation increment ``rho_k``, rad, left-multiplying an
initial rotation, and ``t_k``, m), fitted by weighted nonlinear least squares
(:func:`scipy.optimize.least_squares`, analytic Jacobian) to the dwell-averaged
readings.

Gauge and datum
---------------
A rigid motion of the whole machine frame that keeps z (translation in x and y,
rotation about z) moves every ``(a_i, b_i)`` and every ``X`` alike and leaves all leg
lengths unchanged; the artifact poses absorb it. The identification Jacobian of the
9 + 6K unknowns therefore has exactly three null directions (checked by SVD in
:func:`identify` and reported). The datum is fixed explicitly by **inner constraints
relative to the nominal geometry**: the deviations ``d = m - m_nominal`` satisfy

    sum_i da_i = 0,   sum_i db_i = 0,   sum_i (a0_i db_i - b0_i da_i) = 0,

i.e. the centroid of the joint-offset triangle and its mean orientation stay where
the nominal geometry puts them (the frame centre and the x-axis of cmm_frame).
The fit runs in the 6-dimensional complement ``m = m_nominal + N q``; the
identified set is ``q`` (six combinations of the (a, b) and all three offsets).

Scale is not a gauge freedom: the interferometers measure length, and the
artifact's calibrated coordinates carry the unit as well. A scale error of the
interferometers themselves (wavelength) is not part of this model.

Back to the 15 parameters
-------------------------
Convention: the platform joints ``Rp_i, thp_i`` stay nominal and the frame joints
absorb the identified offsets, ``f_i = (a_i, b_i) + Rp_i (cos thp_i, sin thp_i)``,
``Rf_i = |f_i|``, ``thf_i = atan2``; ``leg_offset = o``. Any other split gives the same
kinematics.

Uncertainty
-----------
Residual weights are ``1 / sqrt(u_noise^2 + u_artifact^2)``; the parameter covariance
is the sandwich ``A^-1 J^T Sigma J A^-1`` with ``Sigma`` the reading noise plus the
artifact's calibration uncertainty propagated through the model (the same artifact
errors act on every placement, so they are correlated across placements).

Modules
-------
This module holds the fit and its result; the machine parameters and the readings
model live in :mod:`cmm_ros.core.calibration.machine`, the probing data (recorded and
simulated) in :mod:`cmm_ros.core.calibration.probing_data`, the linearisation at the
solution (identifiability, posterior covariance) in
:mod:`cmm_ros.core.calibration.posterior`; each name is imported from its own module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from ..arrays import FloatArray
from ..model.geometry import Geometry
from ..model.kinematics import forward_masked, inverse
from .artifact import (
    Artifact,
    ArtifactError,
    Pose,
    best_fit_rigid,
    rotation_matrix,
    rotation_vector,
)
from .machine import (
    MACHINE_PARAMETER_NAMES,
    MAPPING,
    CalibrationError,
    _machine_to_canonical,
    _Problem,
    datum_basis,
    geometry_from_machine,
    machine_vector,
)
from .posterior import _Linearisation
from .probing_data import ProbingData

__all__ = [
    'CalibrationResult',
    'identify',
    'prior_machine_covariance',
    'initial_poses',
    'DATUM',
    'PRIOR_TEXT',
]

DATUM = ('inner constraints relative to the nominal geometry: sum(da_i) = 0, '
         'sum(db_i) = 0, sum(a0_i db_i - b0_i da_i) = 0 (centroid and mean orientation '
         'of the joint-offset triangle kept nominal)')

PRIOR_TEXT = ('no datum: MAP with the tolerance prior m ~ N(m_nominal, T Lambda_p T^T); '
              'the gauge directions (x/y translation, z rotation of the frame) keep their '
              'prior uncertainty')


# ------------------------------------------------------------------ the result
@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`identify` (SI units).

    Attributes
    ----------
    geometry : Geometry
        Calibrated 15-parameter geometry (convention :data:`MAPPING`).
    machine, machine_nominal : (9,) float arrays, m
    covariance : (9, 9) float array, m^2
        Covariance of ``machine`` (rank 6: the datum directions have zero variance).
    covariance_canonical : (15, 15) float array
        The same mapped to the canonical 15 parameters (l rows = offsets).
    poses : list of Pose
        Estimated artifact placements.
    residuals : (M, 3) float array, m
    residual_rms, predicted_residual_rms : float, m
    svd_full, svd_datum : dict
        :func:`singular_value_report` without and with the datum.
    """

    geometry: Geometry
    nominal: Geometry
    machine: FloatArray
    machine_nominal: FloatArray
    covariance: FloatArray
    covariance_canonical: FloatArray
    poses: list[Pose]
    residuals: FloatArray
    residual_rms: float
    predicted_residual_rms: float
    svd_full: dict[str, Any]
    svd_datum: dict[str, Any]
    n_targets: int
    source: str
    artifact: str
    nfev: int
    status: str
    initial_residual_rms: float
    method: str = 'datum'

    @property
    def sigma(self) -> FloatArray:
        """(9,) standard uncertainties of the machine parameters, m."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def summary(self) -> dict[str, Any]:
        """A JSON-ready dictionary (SI units)."""
        return {
            'source': self.source, 'artifact': self.artifact, 'n_targets': self.n_targets,
            'n_poses': len(self.poses),
            'parameters': list(MACHINE_PARAMETER_NAMES),
            'nominal': self.machine_nominal, 'identified': self.machine,
            'deviation': self.machine - self.machine_nominal, 'sigma': self.sigma,
            'covariance': self.covariance,
            'canonical_parameters': list(_canonical_names()),
            'covariance_canonical': self.covariance_canonical,
            'method': self.method,
            'datum': DATUM if self.method == 'datum' else PRIOR_TEXT, 'mapping': MAPPING,
            'identifiability': {'without_datum': self.svd_full, 'with_datum': self.svd_datum},
            'residual_rms': self.residual_rms,
            'predicted_residual_rms': self.predicted_residual_rms,
            'initial_residual_rms': self.initial_residual_rms,
            'poses': [{'rotvec': p.rotvec, 'translation': p.translation} for p in self.poses],
            'geometry': self.geometry.to_dict(),
            'nfev': self.nfev, 'status': self.status,
        }


def _canonical_names() -> tuple[str, ...]:
    from ..model.layout import PARAMETER_NAMES
    return PARAMETER_NAMES


# ---------------------------------------------------------------- identification
def initial_poses(data: ProbingData, artifact: Artifact, nominal: Geometry) -> FloatArray:
    """(K, 3, 3) rotations and (K, 3) translations from the nominal forward kinematics.

    Each placement's probed points (forward kinematics with the nominal geometry) are
    matched to the calibrated centres by a rigid best fit (Kabsch); needs >= 3
    non-collinear spheres per placement.
    """
    pts, valid = forward_masked(data.readings, nominal)
    if not valid.all():
        bad = int(np.flatnonzero(~valid)[0])
        raise CalibrationError(f'readings of target {bad} are inconsistent with the nominal '
                               f'geometry: {data.readings[bad].tolist()} m')
    rots = np.empty((data.n_poses, 3, 3))
    trans = np.empty((data.n_poses, 3))
    for k in range(data.n_poses):
        sel = data.pose_index == k
        if np.count_nonzero(sel) < 3:
            raise CalibrationError(f'placement {k} has {np.count_nonzero(sel)} probed '
                                   'sphere(s); at least 3 are needed')
        try:
            rots[k], trans[k] = best_fit_rigid(artifact.centres[data.sphere_index[sel]],
                                               pts[sel])
        except ArtifactError as exc:
            raise CalibrationError(f'placement {k}: {exc}') from exc
    return np.concatenate([rots.reshape(-1, 9), trans], axis=1)


def prior_machine_covariance(nominal: Geometry, param_cov: Any) -> FloatArray:
    """(9, 9) prior covariance of ``m = (a1 a2 a3 b1 b2 b3 o1 o2 o3)`` from a 15-parameter one.

    First order: ``T Lambda_p T^T`` with ``T = dm/dp`` at the nominal geometry
    (:func:`cmm_ros.core.model.errormodel.machine_covariance`, reordered).
    """
    from ..model.errormodel import machine_covariance
    lb = machine_covariance(nominal, param_cov)          # a1 b1 o1 a2 b2 o2 a3 b3 o3
    perm = np.array([0, 3, 6, 1, 4, 7, 2, 5, 8])         # machine order -> leg-block order
    return np.asarray(lb[np.ix_(perm, perm)])


def _whitener(cov: FloatArray) -> FloatArray:
    """W with W cov W^T = I (eigenvalues floored at 1e-12 of the largest: hard constraints)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    if not np.isfinite(w).all() or w[-1] <= 0:
        raise CalibrationError('the prior covariance must be finite and not zero')
    w = np.maximum(w, 1e-12 * w[-1])
    return np.asarray((v / np.sqrt(w)).T)


def identify(data: ProbingData, artifact: Artifact, nominal: Geometry, *,
             rtol: float = 1e-8, prior: Any | None = None) -> CalibrationResult:
    """Identify the machine parameters and the artifact placements (see module docstring).

    Parameters
    ----------
    data : ProbingData
    artifact : Artifact
        Calibrated centres and their standard uncertainty.
    nominal : Geometry
        Starting point, datum reference (or prior mean) and source of Rp, thp, l_min, l_max.
    rtol : float
        Relative singular-value threshold of the rank test.
    prior : (15,) or (15, 15) array_like, optional
        Covariance of the nominal's canonical parameters (the tolerance prior, e.g.
        ``CmmConfig.parameter_covariance``). Given, the fit is the **MAP** estimate
        (regularised least squares) of all nine machine numbers with the prior
        ``m ~ N(m_nominal, T prior T^T)``, no datum needed: directions the artifact
        cannot see (the three gauge motions) keep their prior uncertainty, weakly seen
        ones (common leg offsets ~ z, the near-translations in x and y) cannot end
        worse than the prior, and the covariance is the posterior one. Without it, the
        inner-constraint datum fit (the three gauge directions get zero variance).

    Returns
    -------
    CalibrationResult
    """
    _check_sizes(data, artifact)
    init = initial_poses(data, artifact, nominal)
    r0 = init[:, :9].reshape(-1, 3, 3)
    prob = _Problem(data, artifact, r0)
    k = prob.K
    m0 = machine_vector(nominal)
    nb, wp = _fitted_directions(nominal, m0, prior)
    nq = nb.shape[1]
    w = 1.0 / np.sqrt(data.sigma.reshape(-1) ** 2 + artifact.uncertainty ** 2)

    def unpack(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        return m0 + nb @ p[:nq], p[nq:].reshape(k, 6)

    def fun(p: FloatArray) -> FloatArray:
        m, poses = unpack(p)
        return np.concatenate([prob.residuals(m, poses).reshape(-1) * w, wp @ p[:nq]])

    def jac(p: FloatArray) -> FloatArray:
        m, poses = unpack(p)
        jm, jp, _ = prob.jacobian(m, poses)
        jdat = np.concatenate([jm @ nb, jp], axis=1) * w[:, None]
        jpri = np.concatenate([wp, np.zeros((wp.shape[0], 6 * k))], axis=1)
        return np.concatenate([jdat, jpri], axis=0)

    p0 = np.concatenate([np.zeros(nq), np.concatenate([np.zeros((k, 3)), init[:, 9:]],
                                                       axis=1).reshape(-1)])
    initial_rms = float(np.sqrt(np.mean(prob.residuals(*unpack(p0)) ** 2)))
    sol = least_squares(fun, p0, jac=jac, method='trf', x_scale='jac',
                        ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=200)
    m, poses = unpack(sol.x)
    res = prob.residuals(m, poses)
    lin = _Linearisation(prob, m, poses, nb, wp, w)
    svd_full, svd_datum = lin.identifiability(artifact.extent, prior is not None, rtol)
    cov_m, predicted = lin.covariance(data.sigma.reshape(-1), artifact.uncertainty, res.size)
    t15 = _machine_to_canonical(nominal, m)
    cov15 = t15 @ cov_m @ t15.T
    geometry = geometry_from_machine(nominal, m)
    _check_reproduces(geometry, prob.points(poses), res, data.readings)
    return CalibrationResult(
        geometry=geometry, nominal=nominal, machine=m, machine_nominal=m0,
        covariance=0.5 * (cov_m + cov_m.T), covariance_canonical=0.5 * (cov15 + cov15.T),
        poses=_pose_list(poses, r0), residuals=res,
        residual_rms=float(np.sqrt(np.mean(res ** 2))), predicted_residual_rms=predicted,
        svd_full=svd_full, svd_datum=svd_datum, n_targets=int(res.shape[0]),
        source=data.source, artifact=artifact.name, nfev=int(sol.nfev),
        status=str(sol.message), initial_residual_rms=initial_rms,
        method='datum' if prior is None else 'map')


def _fitted_directions(nominal: Geometry, m0: FloatArray, prior: Any | None
                       ) -> tuple[FloatArray, FloatArray]:
    """Basis ``nb`` (9, nq) of the fitted machine directions and whitened prior rows ``wp``.

    Without a prior: the datum's six directions and no prior rows (0, 6); with one:
    all nine numbers and the (9, 9) whitened prior.
    """
    if prior is None:
        return datum_basis(m0), np.zeros((0, 6))
    # all nine numbers, no datum; (9, 9) prior rows
    return np.eye(9), _whitener(prior_machine_covariance(nominal, prior))


def _check_reproduces(geometry: Geometry, points: FloatArray, res: FloatArray,
                      readings: FloatArray) -> None:
    """Consistency: the mapped ``geometry`` reproduces the fitted readings at ``points``."""
    check = inverse(points, geometry) - res - readings
    if float(np.max(np.abs(check))) > 1e-10:
        raise CalibrationError('internal: calibrated geometry does not reproduce the fit '
                               f'(max {float(np.max(np.abs(check))):.3g} m)')


def _check_sizes(data: ProbingData, artifact: Artifact) -> None:
    """Enough equations for the unknowns, and sphere indices within the artifact."""
    if data.readings.shape[0] * 3 < 6 + 6 * data.n_poses:
        raise CalibrationError(
            f'{data.readings.shape[0]} targets give {3 * data.readings.shape[0]} equations '
            f'for {6 + 6 * data.n_poses} unknowns')
    if int(data.sphere_index.max()) >= artifact.n_spheres:
        raise CalibrationError(
            f'sphere index {int(data.sphere_index.max())} out of range for artifact '
            f'{artifact.name!r} with {artifact.n_spheres} spheres')


def _pose_list(poses: FloatArray, r0: FloatArray) -> list[Pose]:
    """(K, 6) fitted pose corrections on the initial rotations ``r0`` -> K :class:`Pose`."""
    pose_list = []
    for j in range(poses.shape[0]):
        rv = rotation_vector(rotation_matrix(poses[j, :3]) @ r0[j])
        pose_list.append(Pose((float(rv[0]), float(rv[1]), float(rv[2])),
                              (float(poses[j, 3]), float(poses[j, 4]), float(poses[j, 5]))))
    return pose_list
