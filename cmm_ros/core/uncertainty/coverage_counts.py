"""Counting true errors against a published region, in memory that does not grow.

:class:`CoverageResult` holds what the coverage fractions, their exact (Clopper-Pearson)
intervals and the RMS figures need: per point the count inside the region and the
count not refused, per axis the sums of the squared true errors and published variances
(sequential sums, :func:`~cmm_ros.core.uncertainty.streaming.running_column_sum`, so a
result counted batch by batch equals the one counted at once, bit for bit).
:class:`CoverageTally` accumulates it batch by batch for
:mod:`cmm_ros.core.uncertainty.coverage`, which re-exports these names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import beta

from ..arrays import FloatArray, IntArray
from ..model.errormodel import K95_3D
from .streaming import running_column_sum

__all__ = ['clopper_pearson', 'mahalanobis2', 'CoverageResult', 'CoverageTally']


def clopper_pearson(k: Any, n: Any, level: float = 0.95) -> tuple[FloatArray, FloatArray]:
    """Exact (Clopper-Pearson) two-sided confidence interval of a binomial proportion.

    Parameters
    ----------
    k : int or array of int
        Successes (inside the region).
    n : int or array of int
        Trials (> 0).
    level : float
        Confidence level in (0, 1).

    Returns
    -------
    low, high : float arrays
        Interval bounds of k / n.
    """
    k = np.asarray(k, dtype=float)
    n = np.asarray(n, dtype=float)
    if np.any(n <= 0) or np.any(k < 0) or np.any(k > n):
        raise ValueError(f'need 0 <= k <= n and n > 0, got k={k!r}, n={n!r}')
    if not 0.0 < level < 1.0:
        raise ValueError(f'level must be in (0, 1), got {level!r}')
    a = 0.5 * (1.0 - level)
    with np.errstate(invalid='ignore'):
        low = np.where(k > 0, beta.ppf(a, k, n - k + 1), 0.0)
        high = np.where(k < n, beta.ppf(1.0 - a, k + 1, n - k), 1.0)
    return np.asarray(low, dtype=float), np.asarray(high, dtype=float)


def mahalanobis2(errors: Any, cov: Any) -> FloatArray:
    """Squared Mahalanobis distances e^T C^-1 e of (..., 3) errors and (..., 3, 3) C."""
    e = np.asarray(errors, dtype=float)
    c = np.asarray(cov, dtype=float)
    with np.errstate(invalid='ignore'):
        sol = np.linalg.solve(c, e[..., None])[..., 0]
    return np.asarray(np.einsum('...i,...i->...', e, sol))


@dataclass(frozen=True)
class CoverageResult:
    """Fractions of true errors inside the published region, from counts and sums.

    A few numbers per point, whatever the number of machines (accumulated batch by
    batch by :func:`coverage_over_machines`).

    Attributes
    ----------
    points : (P, 3) float array, m
    names : tuple of str
    n_machines : int
    n_inside : (P,) int array
        Machines whose true error lies inside the region, per point.
    n_valid : (P,) int array
        Samples that were not refused, per point.
    sum_e2, sum_s2 : (3,) float arrays, m^2
        Sums over machines and points of the squared true error and of the published
        variance (sigma^2) per axis, refused samples left out.
    n_e2, n_s2 : (3,) int arrays
        Their numbers of terms.
    k : float
        Coverage factor of the region (k_p = 2.7955 for 95 % in 3-D).
    level : float
        Confidence level of the Clopper-Pearson intervals.
    d2, errors, sigma : (N, P), (N, P, 3), (N, P, 3) float arrays or None
        Per machine: squared Mahalanobis distances (NaN where refused), true errors
        (m) and published sigmas (m). Kept by :func:`coverage_of_models` (one model per
        machine: the few machines of seeded calibrations), None from
        :func:`coverage_over_machines` (any number).
    """

    points: FloatArray
    names: tuple[str, ...]
    n_machines: int
    n_inside: IntArray
    n_valid: IntArray
    sum_e2: FloatArray
    n_e2: IntArray
    sum_s2: FloatArray
    n_s2: IntArray
    k: float = K95_3D
    level: float = 0.95
    d2: FloatArray | None = None
    errors: FloatArray | None = None
    sigma: FloatArray | None = None

    @property
    def per_point(self) -> FloatArray:
        """(P,) fraction inside, per point."""
        return np.asarray(self.n_inside / np.maximum(self.n_valid, 1))

    def per_point_interval(self) -> tuple[FloatArray, FloatArray]:
        """(P,) Clopper-Pearson bounds of :attr:`per_point`."""
        return clopper_pearson(self.n_inside, np.maximum(self.n_valid, 1), self.level)

    @property
    def pooled(self) -> float:
        """Fraction inside over every machine and point."""
        return float(np.sum(self.n_inside) / max(int(np.sum(self.n_valid)), 1))

    def pooled_interval(self) -> tuple[float, float]:
        """Clopper-Pearson bounds of :attr:`pooled` (treats the samples as independent)."""
        lo, hi = clopper_pearson(int(np.sum(self.n_inside)), max(int(np.sum(self.n_valid)), 1),
                                 self.level)
        return float(lo), float(hi)

    @property
    def rms_error(self) -> FloatArray:
        """(3,) RMS of the true error per axis over machines and points, m."""
        return np.asarray(np.sqrt(self.sum_e2 / self.n_e2))

    @property
    def rms_sigma(self) -> FloatArray:
        """(3,) RMS of the published per-axis sigma over machines and points, m."""
        return np.asarray(np.sqrt(self.sum_s2 / self.n_s2))

    def summary(self) -> dict[str, Any]:
        """JSON-ready dictionary (SI units)."""
        lo, hi = self.per_point_interval()
        plo, phi = self.pooled_interval()
        return {
            'k': self.k, 'level': self.level, 'n_machines': self.n_machines,
            'pooled': self.pooled, 'pooled_interval': [plo, phi],
            'rms_error': self.rms_error, 'rms_sigma': self.rms_sigma,
            'points': [{'name': nm, 'point': pt, 'fraction': f, 'interval': [lw, hg],
                        'n': int(nv)}
                       for nm, pt, f, lw, hg, nv in zip(self.names, self.points,
                                                        self.per_point, lo, hi, self.n_valid,
                                                        strict=True)],
        }


class CoverageTally:
    """Counts and sums of true errors against the published region, batch by batch.

    Parameters
    ----------
    n_points : int
        Evaluation points P.
    k : float
        Coverage factor of the region.
    keep : bool
        Also keep the per-machine distances, errors and sigmas (few machines only).
    """

    def __init__(self, n_points: int, k: float, keep: bool = False) -> None:
        self.k2 = float(k) * float(k)
        self.kept: list[tuple[FloatArray, FloatArray, FloatArray]] | None = [] if keep else None
        self.n_machines = 0
        self.n_inside = np.zeros(n_points, dtype=np.intp)
        self.n_valid = np.zeros(n_points, dtype=np.intp)
        self.sums = np.zeros(6)  # squared error x y z, published variance x y z
        self.terms = np.zeros(6, dtype=np.intp)

    def add(self, err: FloatArray, cov: FloatArray) -> None:
        """Count (N, P, 3) true errors (NaN where refused) and their (N, P, 3, 3) covariances."""
        d2 = mahalanobis2(err, cov)
        with np.errstate(invalid='ignore'):
            self.n_inside += np.sum(d2 <= self.k2, axis=0)
        self.n_valid += np.sum(np.isfinite(d2), axis=0)
        self.n_machines += err.shape[0]
        sig = np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0))
        sq = np.hstack([err.reshape(-1, 3) ** 2, sig.reshape(-1, 3) ** 2])
        self.sums = running_column_sum(self.sums, sq)
        self.terms += np.sum(np.isfinite(sq), axis=0)
        if self.kept is not None:
            self.kept.append((d2, err, sig))

    def result(self, pts: FloatArray, names: tuple[str, ...] | None, k: float
               ) -> CoverageResult:
        """The result over every machine counted, at points ``pts`` (P, 3), m."""
        if names is None:
            names = tuple(f'p{i}' for i in range(pts.shape[0]))
        if len(names) != pts.shape[0]:
            raise ValueError(f'{len(names)} names for {pts.shape[0]} points')
        per = [np.concatenate(a) for a in zip(*self.kept, strict=True)] if self.kept else []
        return CoverageResult(pts, tuple(names), self.n_machines, self.n_inside.copy(),
                              self.n_valid.copy(), self.sums[:3], self.terms[:3].copy(),
                              self.sums[3:], self.terms[3:].copy(), float(k), 0.95, *per)
