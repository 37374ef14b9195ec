"""Coverage of the published uncertainty: how often the 95 % region holds the true error.

The product of ``kinematics_node`` is a point **and** its covariance. Whether that
covariance is honest is an empirical question about machines: build many virtual
machines within tolerance (each deviation uniform within +-eps, exactly as
``interferometer_node``'s simulator draws them,
:func:`~cmm_ros.core.simulation.simulator.draw_true_geometry`),
read the legs of each at known probe positions, and count how often the true error

    e = (position the node computes from the readings with its configured geometry)
        - (true probe position)

lies inside the published 95 % ellipsoid ``e^T Lambda_F^-1 e <= k_p^2``, with
``Lambda_F`` the covariance the node publishes at its computed point and
``k_p = sqrt(chi2_3^-1(0.95)) = 2.7955`` (JCGM 102 7.7).

Results are given per evaluation point (N independent machines: a Clopper-Pearson
interval is exact) and pooled over the points (the points of one machine are
correlated, so the pooled interval is narrower than the information it holds; the
per-point intervals are the rigorous ones).

Pure numpy/scipy; every draw takes an explicit :class:`numpy.random.Generator`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.config import Tolerances
from ..model.errormodel import K95_3D
from ..model.geometry import Geometry
from ..model.kinematics import physical_lengths
from ..model.kinematics_model import KinematicsModel
from ..model.layout import FRAME_ANGLES, FRAME_RADII, N_PARAMS, PLATFORM_ANGLES, PLATFORM_RADII
from ..model.machines import BUILD_DISTRIBUTIONS, machine_offsets
from ..model.machines import build_deviations as draw_deviations
from .coverage_counts import CoverageResult, CoverageTally, clopper_pearson, mahalanobis2

__all__ = [
    'K95_3D',
    'CoverageResult',
    'envelope_points',
    'clopper_pearson',
    'draw_deviations',
    'build_machine',
    'BUILD_DISTRIBUTIONS',
    'machine_offsets',
    'true_errors',
    'mahalanobis2',
    'coverage_of_models',
    'coverage_over_machines',
    'COVERAGE_BATCH',
    'CalibrationCoverage',
    'calibration_coverage',
    'scaled_artifact_errors',
    'SimulatedCalibration',
    'simulated_probing',
    'simulated_calibration',
    'STREAM_BUILD',
    'ENVELOPE_POINT_NAMES',
]

#: Names of the points of :func:`envelope_points`, in order.
ENVELOPE_POINT_NAMES: tuple[str, ...] = (
    'centre', '+x', '-x', '+y', '-y', '+z', '-z',
    '+x+y+z', '+x+y-z', '+x-y+z', '+x-y-z', '-x+y+z', '-x+y-z', '-x-y+z', '-x-y-z')


def envelope_points(centre: Any = (0.0, 0.0, 0.4), half: float = 0.05) -> FloatArray:
    """Centre, 6 face-centre (axis) points and 8 corners of a cube envelope.

    Parameters
    ----------
    centre : (3,) array_like, m
        Envelope centre (default: the 100 mm envelope centred at z = 400 mm).
    half : float, m
        Half the edge length (default 50 mm).

    Returns
    -------
    (15, 3) float array, m
        In the order of :data:`ENVELOPE_POINT_NAMES`.
    """
    c = np.asarray(centre, dtype=float).reshape(3)
    if not (math.isfinite(half) and half > 0):
        raise ValueError(f'half must be finite and > 0 m, got {half!r}')
    pts = [np.zeros(3)]
    for axis in range(3):
        for sign in (1.0, -1.0):
            v = np.zeros(3)
            v[axis] = sign
            pts.append(v)
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            for sz in (1.0, -1.0):
                pts.append(np.array([sx, sy, sz]))
    return c + half * np.array(pts)


def build_machine(nominal: Geometry, deviations: Any, *, name: str | None = None) -> Geometry:
    """The geometry ``nominal + deviations`` ((15,) canonical, l entries = zero offsets)."""
    d = np.asarray(deviations, dtype=float).reshape(-1)
    if d.shape != (N_PARAMS,):
        raise ValueError(f'deviations must have 15 values, got {d.shape}')
    return nominal.with_changes(
        leg_offset=np.asarray(nominal.leg_offset) + d[0:3],
        platform_radius=np.asarray(nominal.platform_radius) + d[PLATFORM_RADII],
        frame_radius=np.asarray(nominal.frame_radius) + d[FRAME_RADII],
        platform_angle=np.asarray(nominal.platform_angle) + d[PLATFORM_ANGLES],
        frame_angle=np.asarray(nominal.frame_angle) + d[FRAME_ANGLES],
        name=name or f'{nominal.name}-true')


def true_errors(model: KinematicsModel, a: Any, b: Any, o: Any, points: Any,
                rng: np.random.Generator | None = None, noise_sigma: float = 0.0
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Errors of the node's positions on machines (a, b, o) at true points.

    Parameters
    ----------
    model : KinematicsModel
        What the node computes with (its configured geometry and covariance).
    a, b, o : (N, 3) array_like, m
        True joint offsets and leg zero offsets of N machines.
    points : (P, 3) array_like, m
        True probe positions.
    rng : numpy.random.Generator, optional
        Interferometer noise (needed when ``noise_sigma`` > 0).
    noise_sigma : float, m
        White noise per reading.

    Returns
    -------
    errors : (N, P, 3) float array, m
        Computed minus true position (NaN where the node refuses the sample).
    computed : (N, P, 3) float array, m
    cov : (N, P, 3, 3) float array, m^2
        The published covariance of each computed point.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    o = np.asarray(o, dtype=float)
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    n, p = a.shape[0], pts.shape[0]
    legs = physical_lengths(pts[None], a[:, None, :], b[:, None, :]) - o[:, None, :]  # readings
    if noise_sigma > 0.0:
        if rng is None:
            raise ValueError('noise_sigma > 0 needs an rng')
        legs = legs + rng.standard_normal(legs.shape) * noise_sigma
    computed, cov, status = model.solve(legs.reshape(-1, 3))
    computed = computed.reshape(n, p, 3)
    return computed - pts[None], computed, cov.reshape(n, p, 3, 3)


def coverage_of_models(models: Any, machines: Any, points: Any,
                       names: tuple[str, ...] | None = None, *,
                       rng: np.random.Generator | None = None, noise_sigma: float = 0.0,
                       k: float = K95_3D) -> CoverageResult:
    """Coverage when machine j is measured with model j (e.g. after its own calibration).

    Parameters
    ----------
    models : sequence of KinematicsModel (length N), or one shared model
    machines : sequence of Geometry (length N)
        The true machines.
    points : (P, 3) array_like, m
    names : tuple of str, optional
    rng, noise_sigma :
        Interferometer noise, as :func:`true_errors`.
    k : float
        Coverage factor of the region.
    """
    machines = list(machines)
    if not machines:
        raise ValueError('need at least one machine')
    shared = isinstance(models, KinematicsModel)
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    tally = CoverageTally(pts.shape[0], k, keep=True)
    if shared:
        a = np.array([g.joint_offsets()[0] for g in machines])
        b = np.array([g.joint_offsets()[1] for g in machines])
        o = np.array([g.leg_offset for g in machines], dtype=float)
        err, _, cov = true_errors(models, a, b, o, pts, rng, noise_sigma)
        tally.add(err, cov)
    else:
        models = list(models)
        if len(models) != len(machines):
            raise ValueError(f'{len(models)} models for {len(machines)} machines')
        for model, g in zip(models, machines, strict=True):
            ga, gb = g.joint_offsets()
            e, _, c = true_errors(model, ga[None], gb[None], np.asarray(g.leg_offset)[None],
                                  pts, rng, noise_sigma)
            tally.add(e, c)
    return tally.result(pts, names, k)


#: Machines per batch of :func:`coverage_over_machines` (~2.6 kB each while in flight).
COVERAGE_BATCH = 8192


def coverage_over_machines(model: KinematicsModel, nominal: Geometry, tolerances: Tolerances,
                           n: int, rng: np.random.Generator, points: Any | None = None,
                           names: tuple[str, ...] | None = None, *,
                           noise_sigma: float = 0.0, k: float = K95_3D,
                           distribution: str = 'uniform', batch: int = COVERAGE_BATCH,
                           callback: Callable[[int], None] | None = None) -> CoverageResult:
    """Coverage of ``model`` over ``n`` machines built within the tolerances.

    Machines are built, read and counted ``batch`` at a time: memory does not grow
    with ``n`` (8192 machines at 15 points are ~20 MB in flight). The random stream is
    that of one draw of all ``n`` machines followed by the noise of all readings (with
    noise, the machines come from a copy of ``rng`` while ``rng`` skips their draws),
    so the result does not depend on ``batch``: counts and sums equal the all-at-once
    computation bit for bit.

    Parameters
    ----------
    model : KinematicsModel
        The node's configuration (geometry and published covariance).
    nominal : Geometry
        The design the machines are built to (deviations are drawn around it).
    tolerances : Tolerances
        Build tolerances +-eps (the leg tolerance bounds the interferometer zero offsets).
    n : int
        Number of machines.
    rng : numpy.random.Generator
        Draws the machines (then the noise, when ``noise_sigma`` > 0).
    points : (P, 3) array_like, m, optional
        Default: :func:`envelope_points` (centre, axis and corner points of the 100 mm
        envelope).
    distribution : {'uniform', 'normal', 'arcsine', 'corners'}
        How the deviations are spread within +-eps (:func:`draw_deviations`; uniform as
        the simulator builds machines).
    batch : int
        Machines per batch (bounds memory).
    callback : callable, optional
        Called with the number of machines counted after each batch (progress bars).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f'number of machines must be an integer >= 1, got {n!r}')
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f'batch must be a positive integer, got {batch!r}')
    if points is None:
        points = envelope_points()
        names = ENVELOPE_POINT_NAMES if names is None else names
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    sizes = [min(batch, n - start) for start in range(0, n, batch)]
    build = rng
    if noise_sigma > 0.0:
        build = copy.deepcopy(rng)
        for m in sizes:  # the noise follows every machine's draw in the stream
            draw_deviations(tolerances, m, rng, distribution)
    tally = CoverageTally(pts.shape[0], k)
    for m in sizes:
        a, b, o = machine_offsets(nominal, draw_deviations(tolerances, m, build, distribution))
        err, _, cov = true_errors(model, a, b, o, pts, rng, noise_sigma)
        tally.add(err, cov)
        if callback is not None:
            callback(m)
    return tally.result(pts, names, k)


@dataclass(frozen=True)
class CalibrationCoverage:
    """Coverage before and after calibration on the same seeded virtual machines.

    Attributes
    ----------
    seeds : tuple of int
        Machine seeds (``calibration.virtual_machine``, as ``interferometer_node``).
    before, after : CoverageResult
        Nominal configuration vs each machine's own calibrated configuration.
    method : str
        ``'map'`` (tolerance prior) or ``'datum'``.
    misfit : tuple of MisfitTest, or empty
        The fit check of each calibration (when it was done).
    """

    seeds: tuple[int, ...]
    before: CoverageResult
    after: CoverageResult
    method: str
    misfit: tuple[Any, ...] = ()

    @property
    def widened(self) -> int:
        """Calibrations whose posterior the fit check widened."""
        return sum(1 for t in self.misfit if t.worse)


def calibration_coverage(config: Any, artifact: Any, seeds: Any, points: Any | None = None,
                         names: tuple[str, ...] | None = None, *, prior: bool = True,
                         samples: int = 100, noise_sigma: float = 1e-9,
                         k: float = K95_3D, distribution: str = 'uniform',
                         artifact_error_scale: float = 1.0, misfit: bool = True,
                         callback: Callable[[int], None] | None = None
                         ) -> CalibrationCoverage:
    """Calibrate each seeded virtual machine on its ball plate and measure coverage.

    For each seed S: the machine ``virtual_machine(nominal, tolerances, S)``, the
    placements of ``virtual_setup(artifact, standard_plate_poses(), S)`` (the artifact's
    true errors scaled by ``artifact_error_scale``), probing with noise stream
    ``[S, STREAM_PROBING]``, dwell sigmas floored at the configured noise, then
    :func:`~cmm_ros.core.calibration.fit.identify` (MAP with ``config.parameter_covariance``
    as prior unless ``prior=False``) and the fit check of
    :mod:`~cmm_ros.core.calibration.misfit` widening a posterior that fits worse than
    predicted (unless ``misfit=False``): exactly ``cmm calibrate --simulate --seed S
    --artifact-error-scale F``. Then the coverage of the nominal model and of the
    calibrated one (its geometry and posterior covariance) at ``points``. With another
    ``distribution`` than ``uniform`` the machine is ``nominal + draw_deviations(...)``
    from stream ``[S, STREAM_BUILD]`` instead.

    Parameters
    ----------
    config : CmmConfig
        Nominal configuration (geometry, tolerances, convention or covariance).
    artifact : Artifact
    seeds : sequence of int
    points : (P, 3) array_like, m, optional
        Default: :func:`envelope_points`.
    prior : bool
    samples : int
        Interferometer samples per probed sphere.
    noise_sigma : float, m
    k : float
        Coverage factor of the region.
    distribution : {'uniform', 'normal', 'arcsine', 'corners'}
        How the machines are built (:func:`draw_deviations`).
    artifact_error_scale : float
        The artifact's true errors are this many times its certificate (>= 0).
    misfit : bool
        Apply the fit check (widen a posterior that fits worse than predicted).
    callback : callable, optional
        Called with 1 after each calibration (progress bars).
    """
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError('need at least one seed')
    if points is None:
        points = envelope_points()
        names = ENVELOPE_POINT_NAMES if names is None else names
    machines: list[Geometry] = []
    models: list[KinematicsModel] = []
    tests: list[Any] = []
    method = 'map' if prior else 'datum'
    for seed in seeds:
        sim = simulated_calibration(config, artifact, seed, prior=prior, samples=samples,
                                    noise_sigma=noise_sigma, distribution=distribution,
                                    artifact_error_scale=artifact_error_scale, misfit=misfit)
        if sim.misfit is not None:
            tests.append(sim.misfit)
        machines.append(sim.true)
        models.append(KinematicsModel(sim.result.geometry, sim.result.covariance_canonical, 1e-6))
        if callback is not None:
            callback(1)
    nominal = KinematicsModel(config.geometry, config.parameter_covariance, 1e-6)
    before = coverage_of_models(nominal, machines, points, names, k=k)
    after = coverage_of_models(models, machines, points, names, k=k)
    return CalibrationCoverage(seeds, before, after, method, tuple(tests))


#: Random stream of a seeded machine built with another distribution than the simulator's.
STREAM_BUILD = 105


def scaled_artifact_errors(artifact: Any, true_centres: Any, scale: float) -> FloatArray:
    """Physical sphere centres whose errors are ``scale`` times those drawn.

    ``artifact.centres + scale (true_centres - artifact.centres)``: with centres drawn
    from the certificate (:meth:`Artifact.realise`), an artifact whose real errors are
    ``scale`` times its stated uncertainty (``cmm calibrate --artifact-error-scale``).
    """
    if not (math.isfinite(scale) and scale >= 0.0):
        raise ValueError(f'artifact error scale must be finite and >= 0, got {scale!r}')
    c0 = np.asarray(artifact.centres, dtype=float)
    return np.asarray(c0 + scale * (np.asarray(true_centres, dtype=float) - c0))


def simulated_probing(artifact: Any, true: Any, seed: int, *, samples: int,
                      noise_sigma: float, error_scale: float | None = None) -> Any:
    """The probing data of ``cmm calibrate --simulate --seed S`` (``cmm position-test``
    and :func:`simulated_calibration` probe alike).

    Parameters
    ----------
    artifact : Artifact
        Probed in the 5 placements of the virtual set-up of ``seed``
        (:func:`~cmm_ros.core.calibration.artifact.standard_plate_poses`).
    true : Geometry
        The virtual machine.
    seed : int
        Seed of the set-up and of the noise stream ``[seed, STREAM_PROBING]``.
    samples : int
        Readings averaged per probed sphere.
    noise_sigma : float, m
        Interferometer noise per reading; the dwell sigmas are floored at
        ``noise_sigma / sqrt(samples)``
        (:func:`~cmm_ros.core.calibration.misfit.dwell_sigma_floor`).
    error_scale : float, optional
        The artifact's true errors are this many times its certificate's
        (:func:`scaled_artifact_errors`); None: as drawn.

    Returns
    -------
    ProbingData
    """
    from ..calibration.artifact import standard_plate_poses
    from ..calibration.misfit import dwell_sigma_floor
    from ..calibration.probing_data import STREAM_PROBING, simulate_probing, virtual_setup
    poses, centres = virtual_setup(artifact, standard_plate_poses(), seed)
    if error_scale is not None:
        centres = scaled_artifact_errors(artifact, centres, error_scale)
    data = simulate_probing(artifact, true, poses,
                            np.random.default_rng([int(seed), STREAM_PROBING]),
                            true_centres=centres, samples=samples, noise_sigma=noise_sigma,
                            source=f'simulate seed={seed} (pure simulator)')
    return dwell_sigma_floor(data, noise_sigma, samples)


@dataclass(frozen=True)
class SimulatedCalibration:
    """One seeded simulated calibration (:func:`simulated_calibration`).

    Attributes
    ----------
    true : Geometry
        The virtual machine.
    data : ProbingData
        Its probing of the artifact (dwell sigmas floored at the configured noise).
    result : CalibrationResult
        The fit, its posterior widened by the fit check when that found a misfit.
    misfit : MisfitTest or None
        The fit check (None when not done).
    """

    true: Geometry
    data: Any
    result: Any
    misfit: Any | None


def simulated_calibration(config: Any, artifact: Any, seed: int, *, prior: bool = True,
                          samples: int = 100, noise_sigma: float = 1e-9,
                          distribution: str = 'uniform', artifact_error_scale: float = 1.0,
                          misfit: bool = True) -> SimulatedCalibration:
    """``cmm calibrate --simulate --seed S [--artifact-error-scale F]`` in the core.

    The machine ``virtual_machine(nominal, tolerances, S)`` (or, for another
    ``distribution``, ``nominal + draw_deviations(...)`` from stream ``[S, STREAM_BUILD]``),
    the placements of ``virtual_setup(artifact, standard_plate_poses(), S)`` with the
    artifact's true errors times ``artifact_error_scale``, probing with noise stream
    ``[S, STREAM_PROBING]``, dwell sigmas floored at ``noise_sigma / sqrt(samples)``
    (:func:`~cmm_ros.core.calibration.misfit.dwell_sigma_floor`), the fit
    (:func:`~cmm_ros.core.calibration.fit.identify`, MAP with the configuration's
    covariance as prior unless ``prior=False``) and its check
    (:func:`~cmm_ros.core.calibration.misfit.misfit_test`, widening the posterior of a fit
    worse than predicted) unless ``misfit=False``.
    """
    from ..calibration.fit import identify
    from ..calibration.misfit import misfit_test, widen
    from ..calibration.probing_data import virtual_machine
    if distribution not in BUILD_DISTRIBUTIONS:
        raise ValueError(f'distribution must be one of {", ".join(BUILD_DISTRIBUTIONS)}, '
                         f'got {distribution!r}')
    if distribution == 'uniform':
        true = virtual_machine(config.geometry, config.tolerances, seed)
    else:
        dev = draw_deviations(config.tolerances, 1,
                              np.random.default_rng([int(seed), STREAM_BUILD]), distribution)[0]
        true = build_machine(config.geometry, dev)
    data = simulated_probing(artifact, true, seed, samples=samples, noise_sigma=noise_sigma,
                             error_scale=artifact_error_scale)
    lam = config.parameter_covariance if prior else None
    res = identify(data, artifact, config.geometry, prior=lam)
    test = None
    if misfit:
        test = misfit_test(res, data, artifact, config.geometry, lam)
        res = widen(res, test)
    return SimulatedCalibration(true, data, res, test)
