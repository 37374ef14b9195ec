"""Uncertainty budget: which inputs make up the variance of x, y and z (GUM style).

For an output axis k (x, y or z) and input p the GUM (JCGM 100, 5.1.3) terms are

    c_kp = dF_k / dp_p                 sensitivity coefficient (m/m or m/rad)
    u_p  = sqrt(Lambda_pp)             standard uncertainty of the input (m or rad)
    c_kp u_p                           contribution to u(F_k) (m, signed)
    (c_kp u_p)^2                       contribution to the variance u^2(F_k) (m^2)

and ``u^2(F_k) = sum_p (c_kp u_p)^2 + 2 sum_{p<q} c_kp c_kq Lambda_pq``.

Attribution of correlated inputs: every input row carries only its own (diagonal)
term; all cross terms ``2 sum_{p<q} c_kp c_kq Lambda_pq`` (within a group and between
groups) go to one separate ``correlation`` row, which may be negative. Percentages
are of the full variance ``(J Lambda J^T)_kk``, so input rows plus the correlation
row add up to 100 % per axis. Group rows (PARAMETER_GROUPS) are sums of their
members' diagonal terms; with independent inputs (the default) the correlation row
is exactly zero.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..arrays import FloatArray
from ..model.errormodel import jacobian, validate_parameter_covariance
from ..model.geometry import Geometry
from ..model.kinematics import as_points
from ..model.layout import PARAMETER_GROUPS, PARAMETER_NAMES, PARAMETER_UNITS

__all__ = ['BudgetRow', 'Budget', 'RegionBudget', 'budget', 'region_budget', 'SortKey',
           'group_of']

SortKey = Literal['max', 'x', 'y', 'z']
_AXES = ('x', 'y', 'z')


def group_of(index: int) -> str:
    """Name of the PARAMETER_GROUPS group holding canonical parameter ``index``."""
    for name, members in PARAMETER_GROUPS.items():
        if index in members:
            return name
    raise ValueError(f'parameter index {index!r} is in no group')


@dataclass(frozen=True)
class BudgetRow:
    """One input of the budget (SI units).

    Attributes
    ----------
    name, group, unit : str
        Canonical parameter name, its group and its SI unit (m or rad).
    u : float
        Standard uncertainty u(p), m or rad.
    c : (3,) sensitivity coefficients dF/dp for x, y, z (m/m or m/rad)
    contribution : (3,) c u, m (signed)
    variance : (3,) (c u)^2, m^2
    percent : (3,) 100 (c u)^2 / u^2(F) per axis
    """

    name: str
    group: str
    unit: str
    u: float
    c: FloatArray
    contribution: FloatArray
    variance: FloatArray
    percent: FloatArray


def _sort_value(percent: FloatArray, sort_by: str) -> float:
    if sort_by == 'max':
        return float(np.max(percent))
    if sort_by in _AXES:
        return float(percent[_AXES.index(sort_by)])
    raise ValueError(f"sort_by must be 'max', 'x', 'y' or 'z', got {sort_by!r}")


@dataclass(frozen=True)
class Budget:
    """GUM-style budget at one point.

    Attributes
    ----------
    point : (3,) m
    rows : tuple of BudgetRow, largest contributor first (see ``sort_by``)
    correlation : (3,) m^2, all cross terms (zero for independent inputs)
    variance : (3,) m^2, total u^2(x), u^2(y), u^2(z) (diagonal of J Lambda J^T)
    groups : dict group -> (3,) m^2 (sum of member diagonal terms)
    sort_by : str
    """

    point: FloatArray
    rows: tuple[BudgetRow, ...]
    correlation: FloatArray
    variance: FloatArray
    groups: dict[str, FloatArray]
    sort_by: str

    def _percent(self, term: FloatArray) -> FloatArray:
        """(3,) a variance term in percent of u^2(x), u^2(y), u^2(z)."""
        return 100.0 * term / self.variance

    @property
    def sigma(self) -> FloatArray:
        """(3,) combined standard uncertainties u(x), u(y), u(z), m."""
        return np.sqrt(self.variance)

    @property
    def correlation_percent(self) -> FloatArray:
        return self._percent(self.correlation)

    def group_percent(self) -> dict[str, FloatArray]:
        return {k: self._percent(v) for k, v in self.groups.items()}

    def to_dict(self) -> dict[str, Any]:
        """Plain SI dictionary (JSON-ready after numpy conversion)."""
        return {
            'point': self.point,
            'sigma': self.sigma,
            'variance': self.variance,
            'sort_by': self.sort_by,
            'parameters': [{
                'name': r.name, 'group': r.group, 'unit': r.unit, 'u': r.u,
                'sensitivity': r.c, 'contribution': r.contribution,
                'variance': r.variance, 'percent': r.percent} for r in self.rows],
            'correlation': {'variance': self.correlation, 'percent': self.correlation_percent},
            'groups': {k: {'variance': v, 'percent': self._percent(v)}
                       for k, v in self.groups.items()},
        }

    def to_csv(self) -> str:
        """The budget as CSV text, SI units (m, rad, m^2), one row per input + correlation."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator='\n')
        w.writerow(['parameter', 'group', 'unit', 'u',
                    *(f'c_{a}' for a in _AXES), *(f'cu_{a}_m' for a in _AXES),
                    *(f'var_{a}_m2' for a in _AXES), *(f'percent_{a}' for a in _AXES)])
        for r in self.rows:
            w.writerow([r.name, r.group, r.unit, repr(r.u), *map(repr, r.c.tolist()),
                        *map(repr, r.contribution.tolist()), *map(repr, r.variance.tolist()),
                        *(f'{v:.6g}' for v in r.percent)])
        w.writerow(['correlation', '', 'm^2', '', '', '', '', '', '', '',
                    *map(repr, self.correlation.tolist()),
                    *(f'{v:.6g}' for v in self.correlation_percent)])
        w.writerow(['total', '', 'm^2', '', '', '', '', *map(repr, self.sigma.tolist()),
                    *map(repr, self.variance.tolist()), '100', '100', '100'])
        return buf.getvalue()

    def to_markdown(self) -> str:
        """The budget as Markdown tables (human units: um, urad, um/um, um/urad, %)."""
        p = self.point * 1e3
        lines = [f'Uncertainty budget at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) mm, '
                 f'sorted by {self.sort_by} percentage.', '',
                 '| input | group | u(p) | c_x | c_y | c_z | c_x u (um) | c_y u (um) '
                 '| c_z u (um) | % of u^2(x) | % of u^2(y) | % of u^2(z) |',
                 '|---|---|---|---|---|---|---|---|---|---|---|---|']
        for r in self.rows:
            uu = f'{r.u * 1e6:.4g} ' + ('um' if r.unit == 'm' else 'urad')
            lines.append(
                f'| {r.name} | {r.group} | {uu} | '
                + ' | '.join(f'{v:.4g}' for v in r.c) + ' | '
                + ' | '.join(f'{v * 1e6:.4f}' for v in r.contribution) + ' | '
                + ' | '.join(f'{v:.2f}' for v in r.percent) + ' |')
        lines.append('| correlation | | | | | | | | | '
                     + ' | '.join(f'{v:.2f}' for v in self.correlation_percent) + ' |')
        lines.append('| **combined u** | | | | | | '
                     + ' | '.join(f'**{v * 1e6:.4f}**' for v in self.sigma)
                     + ' | 100 | 100 | 100 |')
        lines += ['', 'c in um/um (legs, radii) or um/urad (angles), numerically the SI '
                  'values m/m and m/rad.', '',
                  '| group | % of u^2(x) | % of u^2(y) | % of u^2(z) |', '|---|---|---|---|']
        for k, v in self.group_percent().items():
            lines.append(f'| {k} | ' + ' | '.join(f'{x:.2f}' for x in v) + ' |')
        return '\n'.join(lines) + '\n'


def _terms(points: Any, geometry: Geometry, param_cov: Any) -> tuple[
        FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Points (N,3), J (N,3,15), u (15,), diagonal terms (N,3,15), total variance (N,3)."""
    lam = validate_parameter_covariance(param_cov)
    pts, _ = as_points(points)
    jac = jacobian(pts, geometry)
    u = np.sqrt(np.diag(lam))
    diag_terms = (jac * u) ** 2
    total = np.einsum('nkp,pq,nkq->nk', jac, lam, jac, optimize=True)
    return pts, jac, u, diag_terms, total


def budget(point: Any, geometry: Geometry, param_cov: Any, *,
           sort_by: SortKey = 'max') -> Budget:
    """Per-parameter and per-group contributions to u^2(x), u^2(y), u^2(z) at a point.

    Parameters
    ----------
    point : (3,) array_like, m
    geometry : Geometry
        Nominal geometry (Jacobian evaluated there).
    param_cov : (15,) or (15, 15) array_like
        Parameter variances or full covariance (m^2, rad^2), canonical order.
    sort_by : {'max', 'x', 'y', 'z'}
        Order of the rows: by the largest percentage over the axes, or for one axis.

    Returns
    -------
    Budget
    """
    pts, single = as_points(point)
    if pts.shape[0] != 1:
        raise ValueError(f'budget takes one point of shape (3,), got {pts.shape}')
    _sort_value(np.zeros(3), sort_by)  # validate early
    _, jac, u, diag_terms, total = _terms(pts, geometry, param_cov)
    j, d, var = jac[0], diag_terms[0], total[0]
    rows = []
    for i, name in enumerate(PARAMETER_NAMES):
        rows.append(BudgetRow(name=name, group=group_of(i), unit=PARAMETER_UNITS[i],
                              u=float(u[i]), c=j[:, i].copy(), contribution=j[:, i] * u[i],
                              variance=d[:, i].copy(), percent=100.0 * d[:, i] / var))
    rows.sort(key=lambda r: -_sort_value(r.percent, sort_by))
    groups = {k: d[:, list(v)].sum(axis=1) for k, v in PARAMETER_GROUPS.items()}
    return Budget(point=pts[0], rows=tuple(rows), correlation=var - d.sum(axis=1),
                  variance=var, groups=groups, sort_by=sort_by)


@dataclass(frozen=True)
class RegionBudget:
    """Budget statistics over a set of points.

    Attributes
    ----------
    n_points : int
    mean, max : (15, 3) m^2, mean / max over points of each input's variance term
    mean_percent : (15, 3) 100 mean(term) / mean(u^2(F)) per axis
    max_percent : (15, 3) largest pointwise percentage over the points
    group_mean, group_max : dict group -> (3,) m^2
    group_mean_percent : dict group -> (3,)
    correlation_mean : (3,) m^2
    variance_mean, variance_max : (3,) m^2 of u^2(x), u^2(y), u^2(z)
    """

    n_points: int
    mean: FloatArray
    max: FloatArray
    mean_percent: FloatArray
    max_percent: FloatArray
    group_mean: dict[str, FloatArray]
    group_max: dict[str, FloatArray]
    group_mean_percent: dict[str, FloatArray]
    correlation_mean: FloatArray
    variance_mean: FloatArray
    variance_max: FloatArray

    def to_dict(self) -> dict[str, Any]:
        return {
            'n_points': self.n_points,
            'variance_mean': self.variance_mean, 'variance_max': self.variance_max,
            'sigma_max': np.sqrt(self.variance_max),
            'parameters': [{'name': n, 'variance_mean': self.mean[i],
                            'variance_max': self.max[i], 'percent_mean': self.mean_percent[i],
                            'percent_max': self.max_percent[i]}
                           for i, n in enumerate(PARAMETER_NAMES)],
            'groups': {k: {'variance_mean': self.group_mean[k],
                           'variance_max': self.group_max[k],
                           'percent_mean': self.group_mean_percent[k]}
                       for k in PARAMETER_GROUPS},
            'correlation_mean': self.correlation_mean,
        }


def region_budget(points: Any, geometry: Geometry, param_cov: Any) -> RegionBudget:
    """Budget over a region given by sample points (e.g. a grid of the work envelope).

    Parameters
    ----------
    points : (N, 3) array_like, m
    geometry : Geometry
    param_cov : (15,) or (15, 15) array_like

    Returns
    -------
    RegionBudget
        Means and maxima over the points of each term (max of a sum is not the sum of
        maxima: group maxima are taken of the pointwise group sums).
    """
    pts, _, _, diag_terms, total = _terms(points, geometry, param_cov)
    terms = diag_terms.transpose(0, 2, 1)  # (N, 15, 3)
    vmean = total.mean(axis=0)
    groups = {k: terms[:, list(v), :].sum(axis=1) for k, v in PARAMETER_GROUPS.items()}
    return RegionBudget(
        n_points=int(pts.shape[0]),
        mean=terms.mean(axis=0), max=terms.max(axis=0),
        mean_percent=100.0 * terms.mean(axis=0) / vmean,
        max_percent=(100.0 * terms / total[:, None, :]).max(axis=0),
        group_mean={k: g.mean(axis=0) for k, g in groups.items()},
        group_max={k: g.max(axis=0) for k, g in groups.items()},
        group_mean_percent={k: 100.0 * g.mean(axis=0) / vmean for k, g in groups.items()},
        correlation_mean=(total - diag_terms.sum(axis=2)).mean(axis=0),
        variance_mean=vmean, variance_max=total.max(axis=0))
