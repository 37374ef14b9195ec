"""Virtual acceptance tests: the machine path they share, artifact validation, positions.

* :func:`measure_points`: what every virtual test measures, the dwell-averaged readings
  of the virtual machine (noise and quantisation of every reading) through the model's
  forward kinematics.
* :func:`measure_artifact`: a (validation) artifact after a best-fit rigid alignment.
* :func:`run_position_test`: true vs measured positions on a grid over the envelope,
  judged by ISO 14253-1 with the test's own uncertainty (``cmm position-test``).

The length test E0 per ISO 10360-2 (``cmm acceptance-test``) is
:mod:`cmm_ros.core.calibration.e0`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arrays import FloatArray
from ..model.errormodel import random_covariance
from ..model.geometry import Geometry
from ..model.kinematics import forward
from ..simulation.simulator import PICOMETRE, measure_legs
from ..uncertainty.decision import FAIL, PASS, UNDECIDED, decide, overall
from .artifact import Artifact, Pose, best_fit_rigid

__all__ = [
    'AcceptanceError',
    'measure_points',
    'ArtifactCheck',
    'measure_artifact',
    'DEFAULT_MPE_POSITION',
    'check_envelope',
    'envelope_grid',
    'position_test_uncertainty',
    'PositionTestResult',
    'run_position_test',
]


class AcceptanceError(ValueError):
    """Bad input to an acceptance test; the message names the offending value."""


def measure_points(points: FloatArray, model: Geometry, true_geometry: Geometry,
                   rng: np.random.Generator, samples: int, noise_sigma: float,
                   quantum: float) -> FloatArray:
    """The virtual machine's measured positions: dwell-averaged readings, model kinematics.

    Parameters
    ----------
    points : (N, 3) float array, m
        True positions probed.
    model : Geometry
        What the machine believes (its forward kinematics turns the readings into
        positions).
    true_geometry : Geometry
        The virtual machine (its readings, :func:`~cmm_ros.core.simulation.simulator.measure_legs`).
    rng : numpy.random.Generator
    samples : int
        Readings averaged per point (the dwell).
    noise_sigma, quantum : float, m
        Reading noise (1 sigma) and quantisation step.

    Returns
    -------
    (N, 3) float array, m
    """
    legs = measure_legs(np.repeat(points, samples, axis=0), true_geometry, rng,
                        noise_sigma=noise_sigma, quantum=quantum)
    mean = legs.reshape(points.shape[0], samples, 3).mean(axis=1)
    return np.asarray(forward(mean, model))


class _ErrorMagnitudes:
    """``norms``, ``max_error`` and ``rms_error`` of the (..., 3) error vectors of a test
    result."""

    def _error_vectors(self) -> FloatArray:
        raise NotImplementedError

    @property
    def norms(self) -> FloatArray:
        """3-D error magnitudes, m: (N,) for an artifact check, (N, R) for a position test."""
        return np.asarray(np.linalg.norm(self._error_vectors(), axis=-1))

    @property
    def max_error(self) -> float:
        """Largest 3-D error magnitude, m."""
        return float(self.norms.max())

    @property
    def rms_error(self) -> float:
        """RMS of the 3-D error magnitudes, m."""
        return float(np.sqrt(np.mean(self.norms ** 2)))


@dataclass(frozen=True)
class ArtifactCheck(_ErrorMagnitudes):
    """Errors of a measured artifact after a best-fit rigid alignment (SI units).

    Attributes
    ----------
    deviations : (N, 3) float array, m
        Measured minus reference centres after the 6-dof best fit.
    """

    deviations: FloatArray
    artifact: str

    def _error_vectors(self) -> FloatArray:
        return self.deviations


def measure_artifact(artifact: Artifact, pose: Pose, model: Geometry, true_geometry: Geometry,
                     rng: np.random.Generator, *, reference: Any | None = None,
                     samples: int = 100, noise_sigma: float = 1e-9,
                     quantum: float = PICOMETRE) -> ArtifactCheck:
    """Measure a (validation) artifact in ``pose`` and compare with its reference centres.

    The probed centres (forward kinematics with ``model``) are aligned to the
    reference by a least-squares rigid motion (the pose is unknown), so only the
    machine's distortion remains.

    Parameters
    ----------
    reference : (N, 3) array_like, m, optional
        The artifact's true centres (default: the calibrated ones).
    """
    ref = artifact.centres if reference is None else np.asarray(reference, dtype=float)
    pts = measure_points(pose.apply(ref), model, true_geometry, rng, samples, noise_sigma,
                         quantum)
    rot, t = best_fit_rigid(ref, pts)
    aligned = (pts - t) @ rot          # back into the artifact frame
    return ArtifactCheck(np.asarray(aligned - ref), artifact.name)


# ------------------------------------------------------------------ position test
#: MPE of the 3-D position error |P - X| in the envelope, m (the submicron goal: 1 um).
DEFAULT_MPE_POSITION = 1.0e-6
#: Random stream of the position test's interferometer noise ([seed, STREAM_POSITION]).
STREAM_POSITION = 105


def check_envelope(centre: Any, side: float) -> FloatArray:
    """The cube envelope's centre as a (3,) float array, m, after checking it and ``side``."""
    c = np.asarray(centre, dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise AcceptanceError(f'envelope centre must be 3 finite values, got {centre!r}')
    if not (math.isfinite(side) and side > 0):
        raise AcceptanceError(f'envelope side must be > 0 m, got {side!r}')
    return c


def envelope_grid(centre: Any = (0.0, 0.0, 0.400), side: float = 0.100, n: int = 5
                  ) -> FloatArray:
    """``n`` x ``n`` x ``n`` points on a regular grid over the cube envelope, (n^3, 3) m."""
    c = check_envelope(centre, side)
    if not (isinstance(n, (int, np.integer)) and n >= 2):
        raise AcceptanceError(f'grid must be an integer >= 2 points per axis, got {n!r}')
    s = np.linspace(-side / 2, side / 2, int(n))
    gx, gy, gz = np.meshgrid(s, s, s, indexing='ij')
    return np.asarray(c + np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1))


def position_test_uncertainty(points: Any, model: Geometry, *, samples: int,
                              noise_sigma: float, quantum: float = PICOMETRE,
                              reference_uncertainty: float = 0.0,
                              coverage_factor: float = 2.0) -> FloatArray:
    """Expanded uncertainty U of the position test itself at each point, m.

    The test compares a measured point (the mean of ``samples`` readings) with a
    reference position. Its own uncertainty: the repeatability of that mean (reading
    noise and quantisation, ``(noise_sigma^2 + quantum^2 / 12) / samples`` per leg,
    through the leg Jacobian) and the reference's standard uncertainty
    ``reference_uncertainty`` (isotropic, per axis; 0 for the virtual machine, whose
    reference points are exact). The judged quantity is the 3-D error |e|; its
    uncertainty is bounded by the worst direction, so
    ``U = k sqrt(lambda_max(C_test))`` with ``C_test`` the 3x3 covariance above.

    Returns
    -------
    (N,) float array, m
    """
    if not (math.isfinite(reference_uncertainty) and reference_uncertainty >= 0):
        raise AcceptanceError('reference uncertainty must be finite and >= 0 m, got '
                              f'{reference_uncertainty!r}')
    if not (math.isfinite(coverage_factor) and coverage_factor > 0):
        raise AcceptanceError(f'coverage factor must be > 0, got {coverage_factor!r}')
    reading = math.sqrt(noise_sigma ** 2 + quantum ** 2 / 12.0)
    cov = random_covariance(np.asarray(points, dtype=float).reshape(-1, 3), model, reading,
                            samples)
    cov = cov + reference_uncertainty ** 2 * np.eye(3)
    return np.asarray(coverage_factor * np.sqrt(np.linalg.eigvalsh(cov)[:, -1]))


@dataclass(frozen=True)
class PositionTestResult(_ErrorMagnitudes):
    """Outcome of :func:`run_position_test` (SI units).

    Attributes
    ----------
    points : (N, 3) float array, m
        Reference (true) positions on the grid.
    errors : (N, R, 3) float array, m
        Measured minus true position, per repetition.
    mpe : float, m
    expanded_uncertainty : (N,) float array, m
        U of the test at each point (:func:`position_test_uncertainty`).
    decisions : (N, R) str array
        ISO 14253-1 decision of each |error| (:func:`cmm_ros.core.uncertainty.decision.decide`).
    predicted_repeatability : (N,) float array, m
        Largest principal standard deviation of a measured point from the noise alone.
    """

    points: FloatArray
    errors: FloatArray
    mpe: float
    expanded_uncertainty: FloatArray
    decisions: NDArray[np.str_]
    coverage_factor: float
    reference_uncertainty: float
    predicted_repeatability: FloatArray

    def _error_vectors(self) -> FloatArray:
        return self.errors

    @property
    def rms_xyz(self) -> FloatArray:
        """(3,) RMS error per axis over points and repetitions, m."""
        return np.asarray(np.sqrt(np.mean(self.errors ** 2, axis=(0, 1))))

    @property
    def observed_repeatability(self) -> float:
        """RMS over points and axes of the std over repetitions (Type A), m (NaN if R < 2)."""
        if self.errors.shape[1] < 2:
            return math.nan
        return float(np.sqrt(np.mean(self.errors.var(axis=1, ddof=1))))

    @property
    def rigid_residual_max(self) -> float:
        """Largest |residual| after a best-fit rigid motion of the mean measured grid, m.

        What a test with an artifact of unknown placement (E0, ball plate) can see: the
        difference to :attr:`max_error` is a rigid motion of the whole envelope.
        """
        mean = self.points + self.errors.mean(axis=1)
        rot, t = best_fit_rigid(self.points, mean)
        aligned = (mean - t) @ rot
        return float(np.linalg.norm(aligned - self.points, axis=1).max())

    @property
    def decision(self) -> str:
        return overall(self.decisions.ravel())

    def counts(self) -> dict[str, int]:
        return {k: int(np.count_nonzero(self.decisions == k)) for k in (PASS, UNDECIDED, FAIL)}

    def summary(self) -> dict[str, Any]:
        return {'points': self.points, 'errors': self.errors, 'mpe': self.mpe,
                'expanded_uncertainty': self.expanded_uncertainty,
                'coverage_factor': self.coverage_factor,
                'reference_uncertainty': self.reference_uncertainty,
                'max_error': self.max_error, 'rms_xyz': self.rms_xyz,
                'rigid_residual_max': self.rigid_residual_max,
                'observed_repeatability': self.observed_repeatability,
                'predicted_repeatability_max': float(self.predicted_repeatability.max()),
                'counts': self.counts(), 'decision': self.decision}


def run_position_test(model: Geometry, true_geometry: Geometry, rng: np.random.Generator, *,
                      grid: int = 5, repetitions: int = 3, samples: int = 100,
                      noise_sigma: float = 1e-9, quantum: float = PICOMETRE,
                      centre: Any = (0.0, 0.0, 0.400), side: float = 0.100,
                      mpe: float = DEFAULT_MPE_POSITION, reference_uncertainty: float = 0.0,
                      coverage_factor: float = 2.0) -> PositionTestResult:
    """True vs measured positions on a grid over the envelope, judged by ISO 14253-1.

    Each grid point is probed ``repetitions`` times (mean of ``samples`` readings of
    the virtual machine ``true_geometry``, positions computed with ``model``); each
    3-D error |P - X| is judged against ``mpe`` with the test's expanded uncertainty
    (pass if <= MPE - U, fail if > MPE + U, undecided otherwise).

    Parameters
    ----------
    model : Geometry
        What the machine believes (nominal or calibrated).
    true_geometry : Geometry
    rng : numpy.random.Generator
        Interferometer noise.
    grid : int >= 2
        Points per axis (grid^3 in all).
    mpe : float, m
        Maximum permissible 3-D position error.
    reference_uncertainty : float, m
        Standard uncertainty of the reference positions per axis (0: virtual, exact).
    coverage_factor : float
        k of the test's expanded uncertainty (2).
    """
    if repetitions < 1 or samples < 1:
        raise AcceptanceError(f'repetitions and samples must be >= 1, got {repetitions!r}, '
                              f'{samples!r}')
    if not (math.isfinite(mpe) and mpe > 0):
        raise AcceptanceError(f'position MPE must be > 0 m, got {mpe!r}')
    pts = envelope_grid(centre, side, grid)
    errs = np.empty((pts.shape[0], repetitions, 3))
    for r in range(repetitions):
        errs[:, r] = measure_points(pts, model, true_geometry, rng, samples, noise_sigma,
                                    quantum) - pts
    u_exp = position_test_uncertainty(pts, model, samples=samples, noise_sigma=noise_sigma,
                                      quantum=quantum,
                                      reference_uncertainty=reference_uncertainty,
                                      coverage_factor=coverage_factor)
    rep = position_test_uncertainty(pts, model, samples=samples, noise_sigma=noise_sigma,
                                    quantum=quantum, coverage_factor=1.0)
    dec = decide(np.linalg.norm(errs, axis=2), mpe, u_exp[:, None])
    return PositionTestResult(pts, errs, float(mpe), u_exp, dec, float(coverage_factor),
                              float(reference_uncertainty), rep)
