"""Does the calibration fit as well as its stated uncertainties say? (Birge ratio test)

:func:`~cmm_ros.core.calibration.fit.identify` weighs the probed readings with the
stated uncertainties (dwell-mean noise and the artifact certificate's ``uncertainty``)
and its posterior covariance believes them. When the artifact's real errors exceed its
certificate (a worn or mis-certified plate) the residuals are larger than predicted and
the posterior is too narrow: coverage after calibration falls to 88 % with errors twice
the certificate and to 68 % with four times (docs/uncertainty.md).

The check, independent of the fit's own code (it rebuilds the linearised model from
the result and the public functions):

* weighted residuals ``r_w = w r`` with ``w = 1 / sqrt(sigma^2 + u_artifact^2)``, the
  fit's weights; design matrix ``J_d`` (machine parameters and the 6 pose unknowns of
  every placement, with the fit's datum basis or its prior rows), hat matrix
  ``H = J_d (J_d^T J_d + P)^-1 J_d^T`` (``P`` the prior's information);
* the residuals' covariance under the stated uncertainties
  ``S = (I - H) (D + u_a^2 J_c J_c^T) (I - H)^T``, ``D`` the reading noise, ``J_c`` the
  sensitivity to the artifact's sphere centres (one error per sphere, shared by every
  placement);
* ``chi2 = r_w^T r_w``, expected ``tr S``; the **Birge ratio** ``R_B = sqrt(chi2 / tr S)``;
  the residuals are not independent, so ``chi2`` is referred to a scaled chi-square with
  the Satterthwaite degrees of freedom ``nu = (tr S)^2 / tr(S^2)``: under the stated
  uncertainties ``R_B^2 ~ chi2_nu / nu``, p-value ``P(chi2_nu >= nu R_B^2)``.

A fit worse than predicted at the 5 % level (``p < alpha``) has its whole posterior
covariance widened by ``R_B^2`` (:func:`widen`; the 15 x 15 and the 9 x 9 one), or,
strictly, is refused. That also widens the directions the artifact cannot see (the
frame's x/y translation and rotation about z, which keep their prior variance), so it
over-covers there; refitting with the stated uncertainties times ``R_B`` instead (only
the data's part widens) was tried and is not enough: 92.5 % coverage at twice the
certificate over 40 seeds, because the larger artifact errors also pull the
prior-dominated near-translations. Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.stats import chi2 as chi2_dist
from scipy.stats import norm
from scipy.stats import t as t_dist

from ..arrays import FloatArray
from ..model.geometry import Geometry
from .artifact import Artifact
from .fit import CalibrationResult, prior_machine_covariance
from .machine import datum_basis
from .posterior import residual_moments
from .probing_data import ProbingData

__all__ = ['MisfitTest', 'misfit_test', 'widen', 'DEFAULT_ALPHA', 'dwell_sigma_floor',
           'student_factor', 'recorded_dwell_sigma']

#: Significance level of the misfit test.
DEFAULT_ALPHA = 0.05


@dataclass(frozen=True)
class MisfitTest:
    """Outcome of :func:`misfit_test` (SI units).

    Attributes
    ----------
    chi2, expected : float
        Sum of the squared weighted residuals, and its expectation under the stated
        uncertainties, ``tr S``.
    dof : float
        Satterthwaite degrees of freedom ``(tr S)^2 / tr(S^2)``.
    birge_ratio : float
        ``sqrt(chi2 / expected)``.
    p_value : float
        ``P(chi2_nu >= nu R_B^2)``: small when the fit is worse than predicted.
    alpha : float
        Significance level of :attr:`worse`.
    observed_rms, predicted_rms : float, m
        RMS of the unweighted residuals, and its prediction from ``S``.
    n_residuals : int
    """

    chi2: float
    expected: float
    dof: float
    birge_ratio: float
    p_value: float
    alpha: float
    observed_rms: float
    predicted_rms: float
    n_residuals: int

    @property
    def worse(self) -> bool:
        """The residuals are significantly larger than the stated uncertainties predict."""
        return self.p_value < self.alpha

    @property
    def factor(self) -> float:
        """Variance factor applied by :func:`widen`: ``R_B^2`` if :attr:`worse`, else 1."""
        return self.birge_ratio ** 2 if self.worse else 1.0

    def line(self) -> str:
        """One line for a report."""
        head = (f'fit check: Birge ratio {self.birge_ratio:.3f} (chi2 {self.chi2:.1f}, '
                f'expected {self.expected:.1f}, {self.dof:.1f} effective dof, p = '
                f'{self.p_value:.3g}); residual RMS {self.observed_rms * 1e9:.1f} nm observed, '
                f'{self.predicted_rms * 1e9:.1f} nm predicted')
        if self.worse:
            return (f'{head}: WORSE THAN PREDICTED (p < {self.alpha:g}), the artifact or probing '
                    f'errors exceed their stated uncertainties; posterior covariance widened '
                    f'by R_B^2 = {self.factor:.3f}')
        return f'{head}: consistent (p >= {self.alpha:g})'

    def summary(self) -> dict[str, Any]:
        return {'chi2': self.chi2, 'expected_chi2': self.expected, 'dof': self.dof,
                'birge_ratio': self.birge_ratio, 'p_value': self.p_value, 'alpha': self.alpha,
                'worse_than_predicted': self.worse, 'covariance_factor': self.factor,
                'observed_rms': self.observed_rms, 'predicted_rms': self.predicted_rms,
                'n_residuals': self.n_residuals}


def _skew(v: FloatArray) -> FloatArray:
    """(N, 3, 3) cross-product matrices [v]x of (N, 3) vectors."""
    z = np.zeros(v.shape[0])
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], axis=1),
                     np.stack([v[:, 2], z, -v[:, 0]], axis=1),
                     np.stack([-v[:, 1], v[:, 0], z], axis=1)], axis=1)


def _information(prior_cov: FloatArray) -> FloatArray:
    """Prior information (pseudo-inverse with eigenvalues floored at 1e-12 of the largest)."""
    w, v = np.linalg.eigh(0.5 * (prior_cov + prior_cov.T))
    w = np.maximum(w, 1e-12 * w[-1])
    return np.asarray((v / w) @ v.T)


def misfit_test(result: CalibrationResult, data: ProbingData, artifact: Artifact,
                nominal: Geometry, prior: Any | None = None, *,
                alpha: float = DEFAULT_ALPHA) -> MisfitTest:
    """Chi-square (Birge ratio) test of a calibration's residuals (module docstring).

    Parameters
    ----------
    result : CalibrationResult
        The fit of ``data`` (``identify(data, artifact, nominal, prior=prior)``).
    data : ProbingData
    artifact : Artifact
    nominal : Geometry
        The fit's nominal (prior mean or datum reference).
    prior : (15,) or (15, 15) array_like, optional
        The prior covariance the fit used (None: the datum fit).
    alpha : float
        Significance level in (0, 1).
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f'alpha must be in (0, 1), got {alpha!r}')
    if (prior is None) != (result.method == 'datum'):
        raise ValueError(f'the result is a {result.method!r} fit but prior is '
                         f'{"None" if prior is None else "given"}')
    m = np.asarray(result.machine, dtype=float)
    res = np.asarray(result.residuals, dtype=float)
    n_t = res.shape[0]
    if data.readings.shape[0] != n_t:
        raise ValueError(f'{data.readings.shape[0]} probed targets for {n_t} residual rows')
    k = len(result.poses)
    rots = np.array([p.R for p in result.poses])                    # (K, 3, 3)
    trans = np.array([p.translation for p in result.poses], dtype=float)
    pi, si = np.asarray(data.pose_index), np.asarray(data.sphere_index)
    rc = np.einsum('nij,nj->ni', rots[pi], artifact.centres[si])    # R c, (M, 3)
    x = rc + trans[pi]
    anchor = np.stack([m[0:3], m[3:6], np.zeros(3)], axis=1)        # (3 legs, 3)
    d = x[:, None, :] - anchor[None]                                 # (M, 3 legs, 3)
    u = d / np.linalg.norm(d, axis=2, keepdims=True)                 # d reading / dX
    rows = 3 * n_t
    # machine columns (a1 a2 a3 b1 b2 b3 o1 o2 o3): dr_i/da_i = -u_ix, /db_i = -u_iy, /do_i = -1
    jm = np.zeros((n_t, 3, 9))
    for leg in range(3):
        jm[:, leg, leg] = -u[:, leg, 0]
        jm[:, leg, 3 + leg] = -u[:, leg, 1]
        jm[:, leg, 6 + leg] = -1.0
    # pose columns: rotation increment (dX = -[R c]x rho) and translation, per placement
    jrot = -np.einsum('nlj,njk->nlk', u, _skew(rc))                   # (M, 3, 3)
    jp = np.zeros((n_t, 3, 6 * k))
    for j in range(k):
        sel = pi == j
        jp[sel, :, 6 * j:6 * j + 3] = jrot[sel]
        jp[sel, :, 6 * j + 3:6 * j + 6] = u[sel]
    # artifact centre columns: dX/dc_s = R_k (one error per sphere, shared by placements),
    # kept as one 3 x 3 block per probing (fit.residual_moments: no 3N x 3N matrix)
    ur = np.einsum('nlj,njk->nlk', u, rots[pi])
    sigma = np.asarray(data.sigma, dtype=float).reshape(-1)
    ua = float(artifact.uncertainty)
    w = 1.0 / np.sqrt(sigma ** 2 + ua ** 2)
    if prior is None:
        nb = datum_basis(np.asarray(result.machine_nominal, dtype=float))
        info_m = np.zeros((nb.shape[1], nb.shape[1]))
    else:
        nb = np.eye(9)
        info_m = _information(prior_machine_covariance(nominal, prior))
    jd = np.concatenate([jm.reshape(rows, 9) @ nb, jp.reshape(rows, 6 * k)], axis=1) * w[:, None]
    info = np.zeros((jd.shape[1], jd.shape[1]))
    info[:nb.shape[1], :nb.shape[1]] = info_m
    diag, expected, frob2 = residual_moments(
        jd, np.linalg.inv(jd.T @ jd + info), (sigma * w) ** 2, ur * w.reshape(-1, 3)[:, :, None],
        si, artifact.n_spheres, ua)
    dof = expected ** 2 / frob2
    rw = res.reshape(-1) * w
    chi2 = float(rw @ rw)
    ratio2 = chi2 / expected
    return MisfitTest(chi2=chi2, expected=expected, dof=dof, birge_ratio=math.sqrt(ratio2),
                      p_value=float(chi2_dist.sf(dof * ratio2, dof)), alpha=float(alpha),
                      observed_rms=float(np.sqrt(np.mean(res ** 2))),
                      predicted_rms=float(np.sqrt(np.sum(diag / w ** 2) / rows)),
                      n_residuals=rows)


def widen(result: CalibrationResult, test: MisfitTest) -> CalibrationResult:
    """The result with its posterior covariances multiplied by ``test.factor``.

    ``R_B^2`` when the fit is worse than predicted, else the result unchanged.
    """
    f = test.factor
    if f == 1.0:
        return result
    return replace(result, covariance=result.covariance * f,
                   covariance_canonical=result.covariance_canonical * f)


def dwell_sigma_floor(data: ProbingData, noise_sigma: float, samples: Any) -> ProbingData:
    """Floor every dwell mean's standard uncertainty at ``noise_sigma / sqrt(samples)``.

    A dwell of n readings estimates its mean's uncertainty as ``s / sqrt(n)`` from its own
    scatter; with few readings ``s`` is itself uncertain (10 readings: 24 % standard
    deviation), and a low estimate gives that dwell too much weight and the posterior
    too little variance. The configured reading noise bounds it from below.

    Parameters
    ----------
    data : ProbingData
    noise_sigma : float, m
        Configured interferometer noise per reading (>= 0; 0 leaves ``data`` unchanged).
    samples : int or (M,) array_like of int
        Readings averaged per dwell (>= 1).
    """
    if not (math.isfinite(noise_sigma) and noise_sigma >= 0.0):
        raise ValueError(f'noise_sigma must be finite and >= 0 m, got {noise_sigma!r}')
    n = np.asarray(samples, dtype=float).reshape(-1)
    if n.size == 1:
        n = np.full(data.readings.shape[0], n[0])
    if n.shape != (data.readings.shape[0],) or not (n >= 1).all():
        raise ValueError(f'samples must be >= 1 per dwell ({data.readings.shape[0]}), '
                         f'got {samples!r}')
    if noise_sigma == 0.0:
        return data
    floor = noise_sigma / np.sqrt(n)[:, None]
    return replace(data, sigma=np.maximum(np.asarray(data.sigma, dtype=float), floor))


def student_factor(samples: Any, p: float = 0.95) -> FloatArray:
    """``t_p(n - 1) / z_p``: widens ``s / sqrt(n)`` of n readings to a normal's interval.

    The mean of n readings lies within ``t_p(n - 1) s / sqrt(n)`` of the truth with
    probability p (Student), a normal standard uncertainty with ``z_p``; multiplying
    ``s / sqrt(n)`` by this factor makes the two intervals the same (GUM G.3). 1.154 at
    n = 10, 1.012 at n = 100.

    Parameters
    ----------
    samples : int or array_like of int
        Readings per dwell (>= 2).
    p : float
        Two-sided level (0.95).

    Returns
    -------
    float array, the shape of ``samples``
    """
    n = np.asarray(samples, dtype=float)
    if not (np.all(np.isfinite(n)) and np.all(n >= 2)):
        raise ValueError(f'samples must be >= 2 per dwell, got {samples!r}')
    if not (math.isfinite(p) and 0 < p < 1):
        raise ValueError(f'level p must be in (0, 1), got {p!r}')
    q = 0.5 + 0.5 * p
    return np.asarray(t_dist.ppf(q, n - 1.0) / norm.ppf(q))


def recorded_dwell_sigma(data: ProbingData, samples: Any | None, noise_sigma: float | None,
                         *, min_samples: int = 10) -> tuple[ProbingData, str]:
    """A recorded session's dwell sigmas, honest for short dwells; and what was done.

    A bag's dwell sigma is its own scatter, ``s / sqrt(n)``. With the configured reading
    noise recorded in the bag (the kinematics node's ``noise_sigma``) and the readings per
    dwell known, it is floored at ``noise / sqrt(n)`` as the simulated calibrations do
    (:func:`dwell_sigma_floor`). Without the noise, each is multiplied by the Student
    factor of its own n (:func:`student_factor`). Without the counts (a bag without the
    session record: windows from receive times, the settled tail's length is not kept),
    by the factor of ``min_samples``, the fewest a dwell may have: the largest factor,
    so an upper bound.

    Parameters
    ----------
    data : ProbingData
    samples : (M,) array_like of int, or None
        Readings averaged in each dwell.
    noise_sigma : float, m, or None
        Configured reading noise (None or 0: not known).
    min_samples : int
        Fewest readings a dwell may have (the adapter's ``min_samples``).

    Returns
    -------
    data : ProbingData
    how : str
        One line for the report.
    """
    sigma = np.asarray(data.sigma, dtype=float)
    if noise_sigma is not None and noise_sigma > 0 and samples is not None:
        return (dwell_sigma_floor(data, noise_sigma, samples),
                f'floored at the recorded reading noise {noise_sigma:g} m / sqrt(n)')
    if samples is None:
        factor = float(student_factor(min_samples))
        return (replace(data, sigma=sigma * factor),
                f'x {factor:.3f} (Student, n = {min_samples}: the fewest a dwell has; no '
                'sample counts without the session record)')
    n = np.asarray(samples, dtype=float).reshape(-1)
    if n.shape != (sigma.shape[0],):
        raise ValueError(f'samples must give one count per dwell ({sigma.shape[0]}), got '
                         f'{n.shape}')
    f = student_factor(n)
    return (replace(data, sigma=sigma * f[:, None]),
            f'x Student factor of each dwell (n = {int(n.min())}-{int(n.max())}: '
            f'{float(f.max()):.3f}-{float(f.min()):.3f}; no recorded reading noise)')

