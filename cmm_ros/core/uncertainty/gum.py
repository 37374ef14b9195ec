"""Uncertainty evaluation of the probe position to the GUM (JCGM 100, 101, 102).

The measurand is Y = (x, y, z) = f(X), the forward kinematics of the 15 input
quantities X (canonical order, see :mod:`cmm_ros.core.model.geometry`). This module gives

- the GUM uncertainty framework (GUF, JCGM 100 5.1/5.2): y = f(x) at the nominal
  inputs, U_y = J U_x J^T (:func:`first_order`), per-axis intervals y +- k u(y) with
  the normal coverage factor;
- the **adaptive Monte Carlo method** (JCGM 101 7.9, :func:`adaptive_monte_carlo`):
  batches of M = max(ceil(100 / (1 - p)), 10^4) trials until twice the standard
  deviation of the batch means of y, u(y) and of the coverage-interval endpoints
  (probabilistically symmetric and shortest) is no larger than the numerical
  tolerance delta of u(y) (JCGM 101 7.9.2) for every axis, with a hard trial cap,
  in memory bounded by one chunk of batches (defined in :mod:`.adaptive`, with
  :func:`batch_size`, :func:`numerical_tolerance` and :func:`coverage_intervals`, and
  re-exported here);
- the 3-D **coverage ellipsoid** (JCGM 102 7.7): k_p = sqrt(chi2_3^-1(p)) for a
  Gaussian output and its Monte Carlo counterparts (:func:`coverage_ellipsoid`);
- **validation** of the first-order model (JCGM 101 8, :func:`validate_first_order`):
  d_low = |y - U_p - y_low|, d_high = |y + U_p - y_high| against delta, per axis,
  at a point (:func:`evaluate`) or over a grid (:func:`validate_grid`);
- the explanation of the source's Table 1 ratio (:func:`explain_table1`).

Every length is in metres; every stochastic function takes a seed or Generator.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from ..arrays import BoolArray, FloatArray, Int64Array
from ..model.config import CmmConfig
from ..model.errormodel import output_covariance
from ..model.kinematics import as_points, inverse
from . import adaptive
from .adaptive import (
    DEFAULT_MAX_TRIALS,
    KEPT_SAMPLES,
    AdaptiveResult,
    GumError,
    RegionStatistics,
    _check_below_frame,
    _check_ndig,
    _check_p,
    _mahalanobis2,
    _nominal_inputs,
    adaptive_monte_carlo,
    numerical_tolerance,
)
from .adaptive import batch_size as batch_size
from .adaptive import coverage_intervals as coverage_intervals
from .gum_inputs import InputDistribution, InputModel, input_model
from .montecarlo import propagate, sample_parameters

#: This module's names, after those of :mod:`.adaptive` that it re-exports (the ones it
#: does not use itself are imported ``as`` themselves: explicit re-exports).
__all__ = [*adaptive.__all__,
           'GufResult', 'first_order', 'CoverageEllipsoid', 'coverage_ellipsoid', 'ellipsoid_k',
           'Validation', 'validate_first_order', 'Evaluation', 'evaluate', 'GridValidation',
           'validate_grid', 'Table1Explanation', 'explain_table1', 'VALIDATION_TOLERANCE_SCALE']

#: Numerical tolerance of the MCM run used for validation, as a fraction of delta.
VALIDATION_TOLERANCE_SCALE = 0.5


# --------------------------------------------------------------------- GUF
@dataclass(frozen=True)
class GufResult:
    """GUM uncertainty framework result (first-order, JCGM 100).

    Attributes
    ----------
    point : (3,) estimate y = f(x), m
    covariance : (3, 3) U_y = J U_x J^T, m^2
    u : (3,) standard uncertainties sqrt(diag U_y), m
    p : float, coverage probability; k : float, normal coverage factor
    interval : (2, 3) y -+ k u, m
    """

    point: FloatArray
    covariance: FloatArray
    u: FloatArray
    p: float
    k: float
    interval: FloatArray


def first_order(point: Any, config: CmmConfig, inputs: InputModel, p: float = 0.95) -> GufResult:
    """First-order (GUF) evaluation at one point with the inputs' full covariance.

    Parameters
    ----------
    point : (3,) array_like, m
    config : CmmConfig
        Nominal geometry.
    inputs : InputModel
        Input covariance U_x (correlations kept).
    p : float
        Coverage probability of the per-axis intervals (k from the normal).
    """
    pv = _check_p(p)
    pts, single = as_points(point)
    if not single:
        raise GumError('first_order takes a single point of shape (3,)')
    y = pts[0]
    _check_below_frame(y)
    cov = output_covariance(y, config.geometry, inputs.covariance)
    u = np.sqrt(np.maximum(np.diag(cov), 0.0))
    k = float(stats.norm.ppf(0.5 * (1.0 + pv)))
    return GufResult(point=y, covariance=cov, u=u, p=pv, k=k,
                     interval=np.stack([y - k * u, y + k * u]))


# --------------------------------------------------------------------- ellipsoid
def ellipsoid_k(p: float = 0.95, dim: int = 3) -> float:
    """Coverage factor of a Gaussian coverage ellipsoid, sqrt(chi2_dim^-1(p)) (JCGM 102 7.7)."""
    pv = _check_p(p)
    return float(np.sqrt(stats.chi2.ppf(pv, dim)))


@dataclass(frozen=True)
class CoverageEllipsoid:
    """3-D coverage region (JCGM 102 7.7).

    The region is given by ``p``, ``center`` and ``covariance``; its coverage factor,
    semi-axes and axes follow from them (properties).

    Attributes
    ----------
    p : float
    center : (3,) y, m; covariance : (3, 3) U_y, m^2
    mc_fraction : float or None
        Fraction of the MC trials inside this (analytic) ellipsoid.
    mc_k : float or None
        p-quantile of the Mahalanobis distance of the MC trials about the MC mean with
        the MC covariance: the MC ellipsoid's coverage factor (JCGM 102 7.7.2).
    mc_k_analytic : float or None
        The same about y with U_y: the k the analytic ellipsoid would need.
    """

    p: float
    center: FloatArray
    covariance: FloatArray
    mc_fraction: float | None = None
    mc_k: float | None = None
    mc_k_analytic: float | None = None

    @property
    def k(self) -> float:
        """sqrt(chi2_3^-1(p)) (2.796 for p = 0.95)."""
        return ellipsoid_k(self.p)

    @cached_property
    def _eigh(self) -> tuple[FloatArray, FloatArray]:
        w, v = np.linalg.eigh(self.covariance)
        return w, v

    @property
    def semi_axes(self) -> FloatArray:
        """(3,) k sqrt(eigenvalues of the covariance), ascending, m."""
        return self.k * np.sqrt(np.maximum(self._eigh[0], 0.0))

    @property
    def axes(self) -> FloatArray:
        """(3, 3) unit eigenvectors (columns) of the covariance, in semi-axis order."""
        return self._eigh[1]


def coverage_ellipsoid(center: Any, covariance: Any, p: float = 0.95,
                       samples: Any | None = None,
                       region: RegionStatistics | None = None) -> CoverageEllipsoid:
    """Coverage ellipsoid from a covariance, with its Monte Carlo check.

    Parameters
    ----------
    center : (3,) array_like, m
    covariance : (3, 3) array_like, m^2
    p : float
    samples : (M, 3) array_like, optional
        Monte Carlo values of (x, y, z), m, held in memory: the check from them exactly
        (``mc_k`` about their mean with their covariance).
    region : RegionStatistics, optional
        The same check accumulated over a run of any length by
        :func:`adaptive_monte_carlo` (``ellipsoid=(center, covariance, k)``); ``mc_k``
        is then its one-pass ``k_mc``. Used when ``samples`` is None.
    """
    k = ellipsoid_k(p)
    c = np.asarray(center, dtype=float)
    cov = np.asarray(covariance, dtype=float)
    if c.shape != (3,) or cov.shape != (3, 3):
        raise GumError(f'center must be (3,) and covariance (3, 3), got {c.shape}, {cov.shape}')
    frac = mck = mcka = None
    if samples is not None:
        s = np.asarray(samples, dtype=float)
        d2 = _mahalanobis2(s, c, cov)
        frac = float(np.mean(d2 <= k * k))
        mcka = float(np.sqrt(np.quantile(d2, p)))
        d2m = _mahalanobis2(s, s.mean(axis=0), np.cov(s, rowvar=False))
        mck = float(np.sqrt(np.quantile(d2m, p)))
    elif region is not None:
        frac, mcka, mck = region.fraction, region.k_reference, region.k_mc
    return CoverageEllipsoid(p=_check_p(p), center=c, covariance=cov, mc_fraction=frac,
                             mc_k=mck, mc_k_analytic=mcka)


# --------------------------------------------------------------------- validation
@dataclass(frozen=True)
class Validation:
    """JCGM 101 8.2 comparison of the GUF interval with the MCM interval, per axis.

    Attributes
    ----------
    ndig : int
    delta : (3,) numerical tolerance of the GUF u(y), m
    d_low, d_high : (3,) |y - U_p - y_low|, |y + U_p - y_high| (MCM symmetric interval), m
    passed : (3,) bool, both <= delta
    """

    ndig: int
    delta: FloatArray
    d_low: FloatArray
    d_high: FloatArray
    passed: BoolArray

    @property
    def all_passed(self) -> bool:
        """True when the first-order model is validated on all three axes."""
        return bool(self.passed.all())


def validate_first_order(guf: GufResult, mc: AdaptiveResult, ndig: int = 2) -> Validation:
    """Validate the GUF against the MCM probabilistically symmetric interval (JCGM 101 8.2)."""
    nd = _check_ndig(ndig)
    delta = numerical_tolerance(guf.u, nd)
    d_low = np.abs(guf.interval[0] - mc.symmetric[0])
    d_high = np.abs(guf.interval[1] - mc.symmetric[1])
    return Validation(ndig=nd, delta=delta, d_low=d_low, d_high=d_high,
                      passed=(d_low <= delta) & (d_high <= delta))


@dataclass(frozen=True)
class Evaluation:
    """Everything :func:`evaluate` computes at one point."""

    inputs: InputModel
    guf: GufResult
    mc: AdaptiveResult
    ellipsoid: CoverageEllipsoid
    validation: Validation


def evaluate(point: Any, config: CmmConfig, *, p: float = 0.95, ndig: int = 2,
             distribution: InputDistribution | None = None, correlation: Any | None = None,
             seed: int | np.random.Generator | None = 0, max_trials: int = DEFAULT_MAX_TRIALS,
             tolerance_scale: float = VALIDATION_TOLERANCE_SCALE,
             keep_samples: int = KEPT_SAMPLES,
             callback: Callable[[int], None] | None = None) -> Evaluation:
    """GUF, adaptive MCM, coverage ellipsoid and validation at one point.

    The MCM run stops at ``tolerance_scale * delta`` (default delta / 2) so that its
    own numerical noise is small against the validation tolerance delta
    (JCGM 101 8.2 asks for MCM results whose numerical tolerance is small compared
    with delta); the Monte Carlo check of the GUF ellipsoid is accumulated during the
    run (bounded memory, :class:`RegionStatistics`); see :func:`adaptive_monte_carlo`
    for the other parameters (``keep_samples``: the first trials kept for a plot).
    """
    y0, nominal = _nominal_inputs(point, config)
    model = input_model(config, nominal, distribution=distribution, correlation=correlation)
    guf = first_order(y0, config, model, p)
    mc = adaptive_monte_carlo(y0, config, p=p, ndig=ndig, inputs=model, seed=seed,
                              max_trials=max_trials, tolerance_scale=tolerance_scale,
                              keep_samples=keep_samples, callback=callback,
                              ellipsoid=(guf.point, guf.covariance, ellipsoid_k(p)))
    ell = coverage_ellipsoid(guf.point, guf.covariance, p, region=mc.region)
    val = validate_first_order(guf, mc, ndig)
    return Evaluation(inputs=model, guf=guf, mc=mc, ellipsoid=ell, validation=val)


# --------------------------------------------------------------------- grid
@dataclass(frozen=True)
class GridValidation:
    """Validation over a grid of points (arrays indexed [ix, iy, iz, axis]).

    Attributes
    ----------
    xs, ys, zs : 1-D grid coordinates, m
    reachable : (nx, ny, nz) bool (all legs within [l_min, l_max])
    d_low, d_high, delta : (nx, ny, nz, 3) m (NaN where not reachable)
    passed : (nx, ny, nz, 3) bool (False where not reachable)
    trials : (nx, ny, nz) int; converged : (nx, ny, nz) bool
    """

    xs: FloatArray
    ys: FloatArray
    zs: FloatArray
    reachable: BoolArray
    d_low: FloatArray
    d_high: FloatArray
    delta: FloatArray
    passed: BoolArray
    trials: Int64Array
    converged: BoolArray

    @property
    def failures(self) -> list[tuple[float, float, float, str]]:
        """(x, y, z, axes) of every reachable point where the validation fails."""
        out = []
        for idx in zip(*np.nonzero(self.reachable & ~self.passed.all(axis=-1)), strict=True):
            ix, iy, iz = (int(i) for i in idx)
            axes = ''.join(a for a, ok in zip('xyz', self.passed[ix, iy, iz], strict=True)
                           if not ok)
            out.append((float(self.xs[ix]), float(self.ys[iy]), float(self.zs[iz]), axes))
        return out


def validate_grid(config: CmmConfig, xs: ArrayLike, ys: ArrayLike, zs: ArrayLike, *,
                  p: float = 0.95, ndig: int = 2,
                  distribution: InputDistribution | None = None,
                  correlation: Any | None = None, seed: int = 0,
                  max_trials: int = DEFAULT_MAX_TRIALS,
                  tolerance_scale: float = VALIDATION_TOLERANCE_SCALE,
                  progress: Callable[[int], None] | None = None) -> GridValidation:
    """JCGM 101 8 validation at every point of a grid of the work envelope.

    Point ``n`` (C order) uses the n-th child of ``numpy.random.SeedSequence(seed)``,
    so the map is reproducible and independent of evaluation order.

    Parameters
    ----------
    config : CmmConfig
    xs, ys, zs : (nx,), (ny,), (nz,) array_like, m
    progress : callable, optional
        Called with 1 after each point (e.g. a tqdm ``update``).
    Other parameters as in :func:`evaluate`.
    """
    gx, gy, gz = (np.asarray(v, dtype=float).ravel() for v in (xs, ys, zs))
    for name, g in (('xs', gx), ('ys', gy), ('zs', gz)):
        if g.size == 0 or not np.isfinite(g).all():
            raise GumError(f'grid {name} must be a non-empty list of finite values, got {g!r}')
    shape = (gx.size, gy.size, gz.size)
    n = int(np.prod(shape))
    children = np.random.SeedSequence(seed).spawn(n)
    reach = np.zeros(shape, dtype=bool)
    d_low = np.full(shape + (3,), np.nan)
    d_high = np.full(shape + (3,), np.nan)
    delta = np.full(shape + (3,), np.nan)
    passed = np.zeros(shape + (3,), dtype=bool)
    trials = np.zeros(shape, dtype=np.int64)
    conv = np.zeros(shape, dtype=bool)
    geo = config.geometry
    for flat in range(n):
        ix, iy, iz = np.unravel_index(flat, shape)
        pt = np.array([gx[ix], gy[iy], gz[iz]])
        legs = inverse(pt, geo) + np.asarray(geo.leg_offset)
        if ((legs >= geo.l_min) & (legs <= geo.l_max)).all():
            ev = evaluate(pt, config, p=p, ndig=ndig, distribution=distribution,
                          correlation=correlation, seed=np.random.default_rng(children[flat]),
                          max_trials=max_trials, tolerance_scale=tolerance_scale,
                          keep_samples=0)
            reach[ix, iy, iz] = True
            d_low[ix, iy, iz] = ev.validation.d_low
            d_high[ix, iy, iz] = ev.validation.d_high
            delta[ix, iy, iz] = ev.validation.delta
            passed[ix, iy, iz] = ev.validation.passed
            trials[ix, iy, iz] = ev.mc.trials
            conv[ix, iy, iz] = ev.mc.converged
        if progress is not None:
            progress(1)
    return GridValidation(xs=gx, ys=gy, zs=gz, reachable=reach, d_low=d_low, d_high=d_high,
                          delta=delta, passed=passed, trials=trials, converged=conv)


# --------------------------------------------------------------------- Table 1
@dataclass(frozen=True)
class Table1Explanation:
    """Ratios MC sigma / analytic sigma for several input conventions.

    Attributes
    ----------
    point : (3,) m; trials : int; seed : int
    analytic : dict label -> (3,) analytic sigma (sigma_i = eps_i / k), m
    simulated : dict label -> (3,) MC sigma (ddof = 1), m
    ratio : dict (mc label, analytic label) -> (3,) ratio
    expected : dict (mc label, analytic label) -> float, exact ratio of the input sigmas
    best : (mc label, analytic label) whose mean ratio is closest to sqrt(3) / 2
    """

    point: FloatArray
    trials: int
    seed: int
    analytic: dict[str, FloatArray]
    simulated: dict[str, FloatArray]
    ratio: dict[tuple[str, str], FloatArray]
    expected: dict[tuple[str, str], float]
    best: tuple[str, str]

#: analytic conventions: label -> sigma / eps
TABLE1_ANALYTIC: dict[str, float] = {
    'normal, sigma = eps/3': 1.0 / 3.0,
    'normal, sigma = eps/2': 0.5,
    'rectangular, sigma = eps/sqrt3': 1.0 / math.sqrt(3.0),
}
#: MC draws: label -> (distribution, scale of eps, sigma / eps)
TABLE1_SIMULATED: dict[str, tuple[str, float, float]] = {
    'normal, sigma = eps/3': ('normal', 1.0 / 3.0, 1.0 / 3.0),
    'uniform +-eps': ('uniform', 1.0, 1.0 / math.sqrt(3.0)),
    'uniform +-eps/2': ('uniform', 0.5, 0.5 / math.sqrt(3.0)),
}


def explain_table1(point: Any, config: CmmConfig, *, trials: int = 50_000,
                   seed: int = 0) -> Table1Explanation:
    """Reproduce the source's Table 1 ratio sigma_MC / sigma_analytic ~ 0.866.

    Runs the source's fixed-size Monte Carlo (``trials``, default 50,000) with three
    input conventions and compares each with three analytic conventions. Because
    the model is linear at these tolerances, every ratio is the ratio of the input
    sigmas; sqrt(3)/2 = 0.866 arises for a uniform draw over +-eps/2 (full width
    eps, e.g. ``eps * (rand - 0.5)``) against the analytic sigma = eps / 3.
    """
    if isinstance(trials, bool) or not isinstance(trials, (int, np.integer)) or trials < 2:
        raise GumError(f'trials must be an integer >= 2, got {trials!r}')
    y0, nominal = _nominal_inputs(point, config)
    eps = config.tolerances.eps
    jac_cov = {lab: np.sqrt(np.diag(output_covariance(y0, config.geometry, (eps * f) ** 2)))
               for lab, f in TABLE1_ANALYTIC.items()}
    root = np.random.SeedSequence(seed)
    simulated: dict[str, FloatArray] = {}
    for (lab, (dist, scale, _)), child in zip(TABLE1_SIMULATED.items(),
                                              root.spawn(len(TABLE1_SIMULATED)), strict=True):
        rng = np.random.default_rng(child)
        if dist == 'normal':
            params = sample_parameters(nominal, int(trials), rng, distribution='normal',
                                       covariance=(eps * scale) ** 2)
        else:
            params = sample_parameters(nominal, int(trials), rng, distribution='uniform',
                                       half_width=eps * scale)
        out, valid = propagate(params, config.geometry.leg_offset)
        if not valid.all():
            raise GumError('Monte Carlo trials without a real forward solution in Table 1 run')
        simulated[lab] = out.std(axis=0, ddof=1)
    ratio = {(s, a): simulated[s] / jac_cov[a] for s in simulated for a in jac_cov}
    expected = {(s, a): TABLE1_SIMULATED[s][2] / TABLE1_ANALYTIC[a]
                for s in simulated for a in jac_cov}
    target = math.sqrt(3.0) / 2.0
    best = min(ratio, key=lambda key: abs(float(ratio[key].mean()) - target))
    return Table1Explanation(point=y0, trials=int(trials), seed=seed, analytic=jac_cov,
                             simulated=simulated, ratio=ratio, expected=expected, best=best)
