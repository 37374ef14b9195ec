"""Task-specific uncertainty: systematic (geometric) and random (interferometer) parts.

Two kinds of error reach a probed point, and they behave differently:

* **Systematic** (the machine's geometry): the 15 parameters deviate from the
  values the model uses by the same amount for every sample and every point, so the
  error ``-J(p) dtheta`` is a smooth, fixed function of the position. Its covariance
  ``J Lambda_p J^T`` is the same for every repetition and **correlated between
  points**: averaging does not reduce it, and a quantity computed from several points
  (a distance, a fitted sphere or plane) sees it through the *joint* covariance of the
  points, ``Cov(P_a, P_b) = J_a Lambda_p J_b^T``, not through the per-point ellipsoids.
* **Random** (interferometer noise, ``noise_sigma`` per reading, white): independent
  per sample and per point, through the leg part of the Jacobian only,
  ``J_l diag(sigma_noise^2) J_l^T``; the mean of ``samples`` readings has
  ``1 / samples`` of it.

A task ``y = f(P_1, ..., P_N)`` (here: the distance between two points, a least-squares
sphere and a least-squares plane) is evaluated the way a virtual CMM does (ISO 15530-4
style): first order, ``dy = S dP`` with the task's sensitivity ``S`` to the points, so
``Cov_sys(y) = (S J) Lambda_p (S J)^T`` with the stacked Jacobian of all points and the
full (correlated) ``Lambda_p``, and ``Cov_rand(y) = sum_n S_n R_n S_n^T`` with
``R_n`` the random covariance of point n. :func:`simulate_task` checks it by Monte
Carlo over simulated machines: each machine is a parameter deviation drawn as the
simulator builds machines (``simulator``: uniform within the build tolerances +-eps,
:func:`~cmm_ros.core.uncertainty.coverage.draw_deviations`, whatever covariance is
published: so the check catches a published covariance that does not describe the
machines) or from ``Lambda_p`` (multivariate normal, or uniform with the same standard
deviations when ``Lambda_p`` is diagonal), it measures the task's true points (inverse kinematics of
the true machine, noise on the mean readings, forward kinematics with the model
geometry) and the task is evaluated on what it measured.

Everything is SI (m, rad, m^2); numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..arrays import FloatArray
from ..model.config import total_parameter_covariance
from ..model.errormodel import jacobian, random_covariance, validate_parameter_covariance
from ..model.geometry import Geometry
from ..model.kinematics import forward_ab, physical_lengths
from ..model.layout import FRAME_ANGLES, FRAME_RADII, PLATFORM_ANGLES, PLATFORM_RADII
from ..model.machines import build_deviations, joint_offsets, normal_deviations, uniform_deviations
from ..model.noise import check_noise, reading_noise_covariance

__all__ = [
    'TaskError',
    'reading_noise_covariance',
    'total_parameter_covariance',
    'random_covariance',
    'Task',
    'distance_task',
    'sphere_task',
    'plane_task',
    'sphere_points',
    'plane_points',
    'TaskUncertainty',
    'task_uncertainty',
    'TaskSimulation',
    'simulate_task',
    'fit_sphere',
    'fit_plane',
    'draw_parameter_deviations',
]

Distribution = Literal['simulator', 'normal', 'uniform']


class TaskError(ValueError):
    """Bad input to a task-uncertainty evaluation; the message names the value."""


# ------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class Task:
    """A measurement task on probed points.

    Attributes
    ----------
    kind : {'distance', 'sphere', 'plane'}
    points : (N, 3) float array, m
        The true probed points (on the workpiece, in cmm_frame).
    names : tuple of str
        Measurands (see the task builders).
    units : tuple of str
    value : (K,) float array
        Their true values (SI).
    frame : (3, 3) float array
        Plane tasks: rows u, v, n of the plane's nominal frame; identity otherwise.
    origin : (3,) float array, m
        Plane: nominal centroid; sphere: true centre; distance: first point.
    """

    kind: str
    points: FloatArray
    names: tuple[str, ...]
    units: tuple[str, ...]
    value: FloatArray
    frame: FloatArray = field(default_factory=lambda: np.eye(3))
    origin: FloatArray = field(default_factory=lambda: np.zeros(3))

    def sensitivity(self) -> FloatArray:
        """dy/dP, (K, N, 3): first-order change of each measurand per point coordinate."""
        if self.kind == 'distance':
            d = self.points[1] - self.points[0]
            n = d / np.linalg.norm(d)
            return np.stack([-n, n])[None, :, :]
        if self.kind == 'sphere':
            d = self.points - self.origin
            n = d / np.linalg.norm(d, axis=1, keepdims=True)
            a = np.concatenate([n, np.ones((n.shape[0], 1))], axis=1)  # -(dr/dtheta)
            # residual_i = |P_i - c| - r; dtheta = (A^T A)^-1 A^T (n_i . dP_i)
            m = np.linalg.solve(a.T @ a, a.T)                         # (4, N)
            return m[:, :, None] * n[None, :, :]
        if self.kind == 'plane':
            q = (self.points - self.origin) @ self.frame.T           # local u, v, n
            a = np.stack([np.ones(q.shape[0]), q[:, 0], q[:, 1]], axis=1)
            m = np.linalg.solve(a.T @ a, a.T)                         # (3, N)
            return m[:, :, None] * self.frame[2][None, None, :]
        raise TaskError(f'unknown task kind {self.kind!r}')


def _points(points: Any, what: str, n_min: int) -> FloatArray:
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TaskError(f'{what}: points must be numeric, got {points!r}') from exc
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < n_min:
        raise TaskError(f'{what}: points must have shape (N, 3) with N >= {n_min}, '
                        f'got {arr.shape}')
    if not np.isfinite(arr).all():
        raise TaskError(f'{what}: points must be finite')
    return arr


def distance_task(p1: Any, p2: Any) -> Task:
    """The distance between two probed points (m)."""
    pts = _points([np.asarray(p1, dtype=float).reshape(-1),
                   np.asarray(p2, dtype=float).reshape(-1)], 'distance', 2)
    d = float(np.linalg.norm(pts[1] - pts[0]))
    if not d > 0:
        raise TaskError('distance: the two points coincide')
    return Task('distance', pts, ('distance',), ('m',), np.array([d]), origin=pts[0].copy())


def sphere_points(centre: Any, radius: float, n: int = 25, *, polar_max: float = math.pi / 2
                  ) -> FloatArray:
    """``n`` probing points on a spherical cap facing the frame (towards -z).

    A pole point and rings of 8 points at equal polar steps up to ``polar_max`` from
    the pole (pi/2: a hemisphere). Returns (n, 3) m.
    """
    if not (math.isfinite(radius) and radius > 0):
        raise TaskError(f'sphere radius must be > 0 m, got {radius!r}')
    if n < 5:
        raise TaskError(f'a sphere needs >= 5 probing points, got {n!r}')
    if not (0 < polar_max <= math.pi):
        raise TaskError(f'polar_max must be in (0, pi] rad, got {polar_max!r}')
    c = np.asarray(centre, dtype=float).reshape(3)
    rings = max(1, math.ceil((n - 1) / 8))
    pts = [np.array([0.0, 0.0, -1.0])]
    k = 0
    for j in range(1, rings + 1):
        th = polar_max * j / rings
        m = min(8, n - 1 - k)
        for i in range(m):
            ph = 2 * math.pi * i / m + (math.pi / 8) * (j % 2)
            pts.append(np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph),
                                 -math.cos(th)]))
        k += m
    return c + radius * np.asarray(pts)


def sphere_task(points: Any, centre: Any, radius: float) -> Task:
    """A least-squares (geometric) sphere through probed points: centre (m), radius (m).

    Parameters
    ----------
    points : (N, 3) array_like, m, N >= 4
        True probed points on the sphere of ``centre`` and ``radius``.
    """
    pts = _points(points, 'sphere', 4)
    c = np.asarray(centre, dtype=float).reshape(3)
    off = np.abs(np.linalg.norm(pts - c, axis=1) - radius).max()
    if off > 1e-9 * max(radius, 1e-3):
        raise TaskError(f'sphere: the points are up to {off:.3g} m off the sphere')
    return Task('sphere', pts, ('centre_x', 'centre_y', 'centre_z', 'radius'),
                ('m', 'm', 'm', 'm'), np.array([*c, radius]), origin=c)


def _plane_frame(normal: Any) -> FloatArray:
    n = np.asarray(normal, dtype=float).reshape(3)
    norm = float(np.linalg.norm(n))
    if not (math.isfinite(norm) and norm > 0):
        raise TaskError(f'plane normal must be a non-zero vector, got {normal!r}')
    n = n / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = helper - (helper @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return np.stack([u, v, n])


def plane_points(centre: Any, normal: Any = (0.0, 0.0, 1.0), size: float = 0.05,
                 grid: int = 5) -> FloatArray:
    """A ``grid`` x ``grid`` square of probing points of side ``size`` (m) in a plane."""
    if not (math.isfinite(size) and size > 0):
        raise TaskError(f'plane size must be > 0 m, got {size!r}')
    if grid < 2:
        raise TaskError(f'plane grid must be >= 2, got {grid!r}')
    f = _plane_frame(normal)
    s = np.linspace(-size / 2, size / 2, grid)
    ss, tt = np.meshgrid(s, s, indexing='ij')
    c = np.asarray(centre, dtype=float).reshape(3)
    return c + ss.reshape(-1, 1) * f[0] + tt.reshape(-1, 1) * f[1]


def plane_task(points: Any, normal: Any) -> Task:
    """A least-squares plane through probed points.

    Measurands, in the plane's nominal frame (u, v, n) with origin at the points'
    centroid: ``offset`` (m, the plane's position along n at the centroid),
    ``slope_u``, ``slope_v`` (rad, the tilt of the plane along u and v: the fitted
    normal is n - slope_u u - slope_v v to first order). The form error (flatness) of
    a perfect plane is reported separately (:attr:`TaskUncertainty.flatness_rms`).
    """
    pts = _points(points, 'plane', 3)
    f = _plane_frame(normal)
    c = pts.mean(axis=0)
    q = (pts - c) @ f.T
    if np.abs(q[:, 2]).max() > 1e-9 * max(np.abs(q).max(), 1e-3):
        raise TaskError('plane: the points do not lie in a plane with that normal')
    a = np.stack([np.ones(q.shape[0]), q[:, 0], q[:, 1]], axis=1)
    if np.linalg.matrix_rank(a) < 3:
        raise TaskError('plane: the points are collinear')
    return Task('plane', pts, ('offset', 'slope_u', 'slope_v'), ('m', 'rad', 'rad'),
                np.zeros(3), frame=f, origin=c)


# -------------------------------------------------------------- analytic
@dataclass(frozen=True)
class TaskUncertainty:
    """First-order task uncertainty (SI units).

    Attributes
    ----------
    task : Task
    cov_systematic, cov_random : (K, K) float arrays
        ``(S J) Lambda_p (S J)^T`` and ``sum_n S_n R_n S_n^T``.
    sensitivity : (K, 15) float array
        ``S J``, dy/dtheta (correlations between points included by construction).
    point_sigma_systematic, point_sigma_random : (N, 3) float arrays, m
        Per-axis standard uncertainties of each point, for comparison.
    flatness_rms_systematic, flatness_rms_random : float, m
        Plane tasks: sqrt(E[FLTq^2]) of a perfect plane, the RMS residual of the points
        about the fitted plane (ISO 12781 FLTq): sqrt(tr(Q C Q^T) / N) with Q the
        residual operator; NaN for other tasks.
    samples : int
        Readings averaged per probed point.
    """

    task: Task
    cov_systematic: FloatArray
    cov_random: FloatArray
    sensitivity: FloatArray
    point_sigma_systematic: FloatArray
    point_sigma_random: FloatArray
    flatness_rms_systematic: float
    flatness_rms_random: float
    samples: int
    noise_sigma: float

    @property
    def u_systematic(self) -> FloatArray:
        return np.sqrt(np.clip(np.diag(self.cov_systematic), 0.0, None))

    @property
    def u_random(self) -> FloatArray:
        return np.sqrt(np.clip(np.diag(self.cov_random), 0.0, None))

    @property
    def u(self) -> FloatArray:
        """Combined standard uncertainty of one execution of the task."""
        return np.sqrt(self.u_systematic ** 2 + self.u_random ** 2)

    @property
    def flatness_rms(self) -> float:
        return math.hypot(self.flatness_rms_systematic, self.flatness_rms_random)

    def u_repeated(self, repetitions: int) -> FloatArray:
        """Standard uncertainty of the mean of ``repetitions`` executions on one machine.

        Only the random part falls with 1/sqrt(R); the systematic part stays.
        """
        if repetitions < 1:
            raise TaskError(f'repetitions must be >= 1, got {repetitions!r}')
        return np.sqrt(self.u_systematic ** 2 + self.u_random ** 2 / repetitions)

    def summary(self) -> dict[str, Any]:
        return {'task': self.task.kind, 'measurands': list(self.task.names),
                'units': list(self.task.units), 'value': self.task.value,
                'points': self.task.points, 'samples_per_point': self.samples,
                'noise_sigma': self.noise_sigma,
                'u_systematic': self.u_systematic, 'u_random': self.u_random, 'u': self.u,
                'cov_systematic': self.cov_systematic, 'cov_random': self.cov_random,
                'point_sigma_systematic_max': float(self.point_sigma_systematic.max()),
                'point_sigma_random_max': float(self.point_sigma_random.max()),
                'flatness_rms_systematic': self.flatness_rms_systematic,
                'flatness_rms_random': self.flatness_rms_random}


def _residual_operator(task: Task) -> FloatArray:
    """Plane: Q (N, N, 3), residual_i = sum_j Q_ij . dP_j about the fitted plane."""
    s = task.sensitivity()                      # (3, N, 3): theta = sum_j s[:, j] . dP_j
    q = (task.points - task.origin) @ task.frame.T
    a = np.stack([np.ones(q.shape[0]), q[:, 0], q[:, 1]], axis=1)  # (N, 3)
    n = task.frame[2]
    ident = np.eye(q.shape[0])[:, :, None] * n[None, None, :]      # h_i = n . dP_i
    return ident - np.einsum('ik,kjc->ijc', a, s)


def task_uncertainty(task: Task, geometry: Geometry, param_cov: Any, *,
                     noise_sigma: float = 1e-9, samples: int = 1) -> TaskUncertainty:
    """Systematic and random covariance of a task's measurands, first order.

    Parameters
    ----------
    task : Task
    geometry : Geometry
        What the machine's model uses (nominal or calibrated).
    param_cov : (15,) or (15, 15) array_like
        Systematic parameter covariance (full, correlated accepted), canonical order.
    noise_sigma : float, m
        Interferometer noise per reading (random).
    samples : int >= 1
        Readings averaged per probed point (the dwell).
    """
    lam = validate_parameter_covariance(param_cov)
    check_noise(noise_sigma, samples)
    pts = task.points
    jac = jacobian(pts, geometry)                                  # (N, 3, 15)
    s = task.sensitivity()                                         # (K, N, 3)
    g = np.einsum('knc,ncp->kp', s, jac)                           # (K, 15)
    cov_sys = g @ lam @ g.T
    rand = random_covariance(pts, geometry, noise_sigma, samples)  # (N, 3, 3)
    cov_rand = np.einsum('kna,nab,lnb->kl', s, rand, s)
    psys = np.sqrt(np.clip(np.einsum('ncp,pq,ncq->nc', jac, lam, jac), 0.0, None))
    prand = np.sqrt(np.clip(np.diagonal(rand, axis1=1, axis2=2), 0.0, None))
    fl_sys = fl_rand = math.nan
    if task.kind == 'plane':
        q = _residual_operator(task)                               # (N, N, 3)
        qj = np.einsum('ijc,jcp->ip', q, jac)                      # (N, 15)
        fl_sys = math.sqrt(max(float(np.einsum('ip,pq,iq->', qj, lam, qj)), 0.0)
                           / pts.shape[0])
        fl_rand = math.sqrt(max(float(np.einsum('ija,jab,ijb->', q, rand, q)), 0.0)
                            / pts.shape[0])
    return TaskUncertainty(task, 0.5 * (cov_sys + cov_sys.T), 0.5 * (cov_rand + cov_rand.T),
                           g, psys, prand, fl_sys, fl_rand, int(samples), float(noise_sigma))


# ------------------------------------------------------------- Monte Carlo
def fit_sphere(points: Any, centre0: Any, radius0: float, iterations: int = 4) -> FloatArray:
    """Least-squares (geometric) spheres of M point sets, Gauss-Newton from a start.

    Parameters
    ----------
    points : (M, N, 3) array_like, m
    centre0 : (3,) array_like, m
    radius0 : float, m

    Returns
    -------
    (M, 4) float array: centre (m) and radius (m)
    """
    p = np.asarray(points, dtype=float)
    c0 = np.asarray(centre0, dtype=float).reshape(3)
    d0 = p - c0                                   # work about the start (no cancellation)
    theta = np.zeros((p.shape[0], 4))
    theta[:, 3] = radius0
    for _ in range(iterations):
        d = d0 - theta[:, None, :3]
        rho = np.linalg.norm(d, axis=2)
        n = d / rho[..., None]
        res = rho - theta[:, 3:4]
        a = np.concatenate([n, np.ones(rho.shape + (1,))], axis=2)  # -(dres/dtheta)
        ata = np.einsum('mni,mnj->mij', a, a)
        atr = np.einsum('mni,mn->mi', a, res)
        theta += np.linalg.solve(ata, atr[..., None])[..., 0]
    theta[:, :3] += c0
    return theta


def fit_plane(points: Any, frame: Any, origin: Any) -> tuple[FloatArray, FloatArray]:
    """Least-squares planes of M point sets in a fixed nominal frame.

    ``h = offset + slope_u s + slope_v t`` fitted to the points' local coordinates
    (s, t, h) in the frame (u, v, n) about ``origin``; equal to the orthogonal (total)
    least-squares plane to first order in the tilt.

    Returns
    -------
    theta : (M, 3) float array
        offset (m), slope_u, slope_v (rad).
    residuals : (M, N) float array, m
        Form deviations of the points from the fitted plane.
    """
    p = np.asarray(points, dtype=float)
    q = (p - np.asarray(origin, dtype=float)) @ np.asarray(frame, dtype=float).T
    a = np.stack([np.ones(q.shape[:2]), q[..., 0], q[..., 1]], axis=2)     # (M, N, 3)
    ata = np.einsum('mni,mnj->mij', a, a)
    ath = np.einsum('mni,mn->mi', a, q[..., 2])
    theta = np.linalg.solve(ata, ath[..., None])[..., 0]
    return theta, q[..., 2] - np.einsum('mni,mi->mn', a, theta)


@dataclass(frozen=True)
class TaskSimulation:
    """Monte Carlo of a task over simulated machines (SI units).

    Attributes
    ----------
    errors : (M, K) float array
        Measured minus true measurand, per machine.
    errors_systematic : (M, K) float array
        The same without reading noise (the machine's geometry alone).
    flatness_rms, flatness_pv : (M,) float arrays, m
        Plane tasks: FLTq and FLTt (peak-to-valley) of the perfect plane as measured;
        empty for other tasks.
    machines : int
    distribution : str
    """

    errors: FloatArray
    errors_systematic: FloatArray
    flatness_rms: FloatArray
    flatness_pv: FloatArray
    machines: int
    distribution: str

    @property
    def std(self) -> FloatArray:
        return np.asarray(self.errors.std(axis=0, ddof=1))

    @property
    def std_systematic(self) -> FloatArray:
        return np.asarray(self.errors_systematic.std(axis=0, ddof=1))

    @property
    def mean(self) -> FloatArray:
        return np.asarray(self.errors.mean(axis=0))

    def std_standard_error(self, systematic: bool = False) -> FloatArray:
        """Standard error of :attr:`std` from the sample's own 4th moment (any shape).

        ``se(s^2) = sqrt((m4 - s^4) / M)``, ``se(s) = se(s^2) / (2 s)``.
        """
        e = self.errors_systematic if systematic else self.errors
        c = e - e.mean(axis=0)
        s2 = (c ** 2).mean(axis=0)
        m4 = (c ** 4).mean(axis=0)
        return np.asarray(np.sqrt(np.clip(m4 - s2 ** 2, 0.0, None) / e.shape[0])
                          / (2.0 * np.sqrt(np.where(s2 > 0, s2, 1.0))))

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {'machines': self.machines, 'distribution': self.distribution,
                               'mean_error': self.mean, 'std': self.std,
                               'std_standard_error': self.std_standard_error(),
                               'std_systematic': self.std_systematic}
        if self.flatness_rms.size:
            out['flatness_rms_rms'] = float(np.sqrt(np.mean(self.flatness_rms ** 2)))
            out['flatness_pv_mean'] = float(self.flatness_pv.mean())
            out['flatness_pv_p95'] = float(np.quantile(self.flatness_pv, 0.95))
        return out


def _draw_deviations(lam: FloatArray, machines: int, rng: np.random.Generator,
                     distribution: Distribution, tolerances: Any | None = None) -> FloatArray:
    if distribution == 'simulator':
        from ..model.config import Tolerances
        if not isinstance(tolerances, Tolerances):
            raise TaskError("distribution 'simulator' needs the build tolerances "
                            f'(a Tolerances), got {tolerances!r}')
        return build_deviations(tolerances, machines, rng, 'uniform')
    if distribution == 'uniform':
        if np.count_nonzero(lam - np.diag(np.diag(lam))):
            raise TaskError("distribution 'uniform' needs a diagonal parameter covariance "
                            "(independent parameters); use 'normal' for a correlated one")
        return uniform_deviations(np.sqrt(3.0 * np.diag(lam)), machines, rng)
    if distribution != 'normal':
        raise TaskError("distribution must be 'simulator', 'normal' or 'uniform', "
                        f'got {distribution!r}')
    return normal_deviations(lam, machines, rng)


#: The sampler of :func:`simulate_task` under a public name (the task Monte Carlo of
#: ``cmm_ros.core.measure.taskmc`` draws its machines with it): ``(lam (15, 15), machines,
#: rng, distribution) -> (machines, 15)`` canonical parameter deviations.
draw_parameter_deviations = _draw_deviations


def simulate_task(task: Task, geometry: Geometry, param_cov: Any, *, machines: int,
                  rng: np.random.Generator, noise_sigma: float = 1e-9, samples: int = 1,
                  distribution: Distribution = 'normal', chunk: int = 20000,
                  tolerances: Any | None = None) -> TaskSimulation:
    """The task measured by ``machines`` simulated machines (vectorised, seeded).

    Machine m has parameters ``theta_model + d_m`` with ``d_m`` drawn as the simulator
    builds machines (``simulator``: each deviation uniform within +-eps of
    ``tolerances``, independent of ``param_cov``) or from ``param_cov`` (``normal``:
    multivariate normal, full correlations; ``uniform``: independent uniform with the
    same standard deviations, diagonal only). It reads
    the task's true points (inverse kinematics of the true machine, leg zero offsets
    included) with the mean of ``samples`` readings of noise ``noise_sigma`` (drawn
    as one normal per leg with sigma / sqrt(samples)); the points are computed with
    ``geometry`` and the task is evaluated on them.

    Parameters
    ----------
    task : Task
    geometry : Geometry
        The model (nominal or calibrated).
    param_cov : (15,) or (15, 15) array_like
    machines : int >= 2
    rng : numpy.random.Generator
    noise_sigma : float, m
    samples : int >= 1
    distribution : {'simulator', 'normal', 'uniform'}
    chunk : int
        Machines per vectorised block.
    tolerances : Tolerances, optional
        Build tolerances +-eps (needed by ``simulator``).
    """
    if not isinstance(rng, np.random.Generator):
        raise TaskError('rng must be a numpy.random.Generator (seeded)')
    if not (isinstance(machines, (int, np.integer)) and machines >= 2):
        raise TaskError(f'machines must be an integer >= 2, got {machines!r}')
    if not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
        raise TaskError(f'chunk must be an integer >= 1, got {chunk!r}')
    lam = validate_parameter_covariance(param_cov)
    check_noise(noise_sigma, samples)
    dev = _draw_deviations(lam, int(machines), rng, distribution, tolerances)
    x = task.points
    n = x.shape[0]
    a0, b0 = geometry.joint_offsets()
    o0 = np.asarray(geometry.leg_offset, dtype=float)
    rp0, rf0 = np.asarray(geometry.platform_radius), np.asarray(geometry.frame_radius)
    tp0, tf0 = np.asarray(geometry.platform_angle), np.asarray(geometry.frame_angle)
    k = len(task.names)
    errs = np.empty((machines, k))
    errs_sys = np.empty((machines, k))
    fl_rms = np.empty(machines if task.kind == 'plane' else 0)
    fl_pv = np.empty_like(fl_rms)
    sd = noise_sigma / math.sqrt(samples)
    for s in range(0, machines, chunk):
        e = min(s + chunk, machines)
        d = dev[s:e]
        rp, rf = rp0 + d[:, PLATFORM_RADII], rf0 + d[:, FRAME_RADII]
        tp, tf = tp0 + d[:, PLATFORM_ANGLES], tf0 + d[:, FRAME_ANGLES]
        a, b = joint_offsets(rf, tf, rp, tp)                        # (m, 3)
        phys = physical_lengths(x[None], a[:, None, :], b[:, None, :])  # (m, N, 3)
        readings = phys - (o0 + d[:, None, 0:3])
        noise = rng.standard_normal(readings.shape) * sd
        for target_e, target_fl, r in ((errs_sys, False, readings),
                                       (errs, True, readings + noise)):
            pts, valid = forward_ab((r + o0).reshape(-1, 3), a0, b0)
            if not valid.all():
                raise TaskError(f'{int((~valid).sum())} simulated point(s) have no forward '
                                'solution: the parameter covariance is far too large')
            pts = pts.reshape(e - s, n, 3)
            target_e[s:e] = _evaluate(task, pts, fl_rms[s:e] if target_fl else None,
                                      fl_pv[s:e] if target_fl else None) - task.value
    return TaskSimulation(errs, errs_sys, fl_rms, fl_pv, int(machines), distribution)


def _evaluate(task: Task, pts: FloatArray, fl_rms: FloatArray | None,
              fl_pv: FloatArray | None) -> FloatArray:
    """Measurands of (m, N, 3) measured point sets, (m, K)."""
    if task.kind == 'distance':
        return np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1)[:, None]
    if task.kind == 'sphere':
        return fit_sphere(pts, task.origin, float(task.value[3]))
    if task.kind == 'plane':
        theta, res = fit_plane(pts, task.frame, task.origin)
        if fl_rms is not None and fl_pv is not None and fl_rms.size:
            fl_rms[:] = np.sqrt(np.mean(res ** 2, axis=1))
            fl_pv[:] = res.max(axis=1) - res.min(axis=1)
        return theta
    raise TaskError(f'unknown task kind {task.kind!r}')
