"""Monte Carlo propagation of the 15 parameter uncertainties (source section 5.2).

Trials are rows of one array: ``params`` has shape (n, 15) in canonical order and the
forward kinematics is evaluated for all trials in one vectorised call with per-trial
joint offsets. :func:`run_monte_carlo` draws them a chunk at a time and keeps only the
running mean and covariance (:class:`~cmm_ros.core.uncertainty.streaming.Moments`,
a pairwise merge), so its memory is one chunk whatever the trial count (unless the
samples are asked for). Every function takes an explicit seed or
``numpy.random.Generator``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..arrays import BoolArray, FloatArray
from ..model.config import CmmConfig
from ..model.errormodel import validate_parameter_covariance
from ..model.geometry import GeometryError
from ..model.kinematics import as_points, forward_ab, inverse
from ..model.layout import FRAME_ANGLES, FRAME_RADII, N_PARAMS, PLATFORM_ANGLES, PLATFORM_RADII
from ..model.machines import joint_offsets, normal_deviations, uniform_deviations
from .streaming import Moments

__all__ = ['Distribution', 'MonteCarloResult', 'as_generator', 'sample_parameters',
           'propagate', 'run_monte_carlo', 'DEFAULT_TRIALS']

Distribution = Literal['normal', 'uniform']

#: The source's trial count.
DEFAULT_TRIALS = 50_000


def as_generator(seed: int | np.random.Generator | None) -> np.random.Generator:
    """A Generator from a seed (int), a Generator, or None (fresh OS entropy, not reproducible)."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is not None and (not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f'seed must be a non-negative integer, got {seed!r}')
    return np.random.default_rng(seed)


def sample_parameters(nominal: Any, n: int, rng: np.random.Generator, *,
                      distribution: Distribution = 'normal',
                      covariance: Any | None = None,
                      half_width: Any | None = None) -> FloatArray:
    """Draw ``n`` parameter vectors around ``nominal``.

    Parameters
    ----------
    nominal : (15,) array_like
        Nominal parameters (m, rad), canonical order.
    n : int
        Number of trials (> 0).
    rng : numpy.random.Generator
    distribution : {'normal', 'uniform'}
        ``'normal'`` needs ``covariance`` ((15,) variances or (15, 15), correlations
        allowed); ``'uniform'`` needs ``half_width`` ((15,) eps, independent +-eps).
    covariance, half_width : array_like

    Returns
    -------
    (n, 15) float array
    """
    nom = np.asarray(nominal, dtype=float)
    if nom.shape != (N_PARAMS,):
        raise GeometryError(f'nominal parameters must have shape (15,), got {nom.shape}')
    if not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f'number of trials must be a positive integer, got {n!r}')
    if distribution == 'normal':
        if covariance is None:
            raise ValueError("distribution 'normal' needs a covariance")
        cov = validate_parameter_covariance(covariance)
        return nom + normal_deviations(cov, n, rng, scale_if_diagonal=True)
    if distribution == 'uniform':
        if half_width is None:
            raise ValueError("distribution 'uniform' needs half_width")
        hw = np.asarray(half_width, dtype=float)
        if hw.shape != (N_PARAMS,) or not np.isfinite(hw).all() or (hw < 0).any():
            raise GeometryError('half_width must be 15 finite values >= 0')
        return nom + uniform_deviations(hw, n, rng)
    raise ValueError(f"distribution must be 'normal' or 'uniform', got {distribution!r}")


def propagate(params: FloatArray, leg_offset: Any = (0.0, 0.0, 0.0)) -> tuple[FloatArray,
                                                                            BoolArray]:
    """Forward kinematics of every trial.

    Parameters
    ----------
    params : (n, 15) float array
        Trials in canonical order (legs are readings, m).
    leg_offset : (3,) array_like, m

    Returns
    -------
    points : (n, 3) float array, m (NaN where not valid)
    valid : (n,) bool array
    """
    p = np.asarray(params, dtype=float)
    rp, rf = p[:, PLATFORM_RADII], p[:, FRAME_RADII]
    thp, thf = p[:, PLATFORM_ANGLES], p[:, FRAME_ANGLES]
    a, b = joint_offsets(rf, thf, rp, thp)
    return forward_ab(p[:, :3] + np.asarray(leg_offset, dtype=float), a, b)


@dataclass(frozen=True)
class MonteCarloResult:
    """Outcome of :func:`run_monte_carlo` (SI units).

    Attributes
    ----------
    point : (3,) nominal probe position, m
    mean : (3,) sample mean, m
    shift : (3,) mean - point (second-order bias), m
    sigma : (3,) sample standard deviations (ddof=1), m
    covariance : (3, 3) sample covariance, m^2
    trials : int, trials evaluated; invalid : int, trials with no real solution
    distribution : str; seed : int or None
    samples : (trials, 3) points or None
    """

    point: FloatArray
    mean: FloatArray
    shift: FloatArray
    sigma: FloatArray
    covariance: FloatArray
    trials: int
    invalid: int
    distribution: str
    seed: int | None
    samples: FloatArray | None = None


def run_monte_carlo(point: Any, config: CmmConfig, *, trials: int = DEFAULT_TRIALS,
                    seed: int | None = 0, distribution: Distribution = 'normal',
                    covariance: Any | None = None, keep_samples: bool = False,
                    chunk: int = 262_144,
                    callback: Callable[[int], None] | None = None) -> MonteCarloResult:
    """Monte Carlo evaluation of the probe position at ``point``.

    Parameters
    ----------
    point : (3,) array_like, m
    config : CmmConfig
        Nominal geometry and tolerances; ``'normal'`` uses sigma = eps / k (or the
        rectangular sigma when the config says so), ``'uniform'`` draws +-eps.
    trials : int
    seed : int or None
    distribution : {'normal', 'uniform'}
    covariance : (15,) or (15, 15), optional
        Overrides the configuration's parameter covariance (normal only).
    keep_samples : bool
        Return the (trials, 3) simulated points (memory grows with the trials; without
        them it is one chunk).
    chunk : int
        Trials per vectorised batch (bounds memory).
    callback : callable, optional
        Called with the number of trials done after each batch (progress bars).
    """
    if not isinstance(trials, (int, np.integer)) or trials < 2:
        raise ValueError(f'number of trials must be an integer >= 2, got {trials!r}')
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f'chunk must be a positive integer, got {chunk!r}')
    pts, _ = as_points(point)
    if pts.shape[0] != 1:
        raise ValueError('run_monte_carlo takes a single point of shape (3,)')
    p0 = pts[0]
    geometry = config.geometry
    legs = inverse(p0, geometry)
    nominal = geometry.parameter_vector(legs)
    rng = as_generator(seed)
    cov = config.parameter_covariance if covariance is None else covariance
    kept = np.empty((trials, 3)) if keep_samples else None
    moments = Moments(3)
    invalid = 0
    for start in range(0, trials, chunk):
        m = min(chunk, trials - start)
        params = sample_parameters(nominal, m, rng, distribution=distribution,
                                   covariance=cov, half_width=config.tolerances.eps)
        out, valid = propagate(params, geometry.leg_offset)
        moments.add(out[valid])
        invalid += int((~valid).sum())
        if kept is not None:
            kept[start:start + m] = out
        if callback is not None:
            callback(m)
    if moments.n < 2:
        raise ValueError('fewer than two Monte Carlo trials had a real solution')
    mean = moments.mean
    covm = moments.covariance()
    return MonteCarloResult(point=p0, mean=mean, shift=mean - p0,
                            sigma=np.sqrt(np.diag(covm)), covariance=covm,
                            trials=trials, invalid=invalid,
                            distribution=distribution,
                            seed=seed if isinstance(seed, int) else None,
                            samples=kept)
