"""Input-quantity distributions for the GUM evaluation (JCGM 100 4.3, JCGM 101 6).

The 15 geometry parameters (canonical order, see :mod:`cmm_ros.core.model.geometry`) are
described by an :class:`InputModel`: nominal values, a marginal family shared by all
inputs and an optional 15 x 15 correlation matrix.

- ``'normal'``: Gaussian marginals with sigma = eps / k (the source, k = 3); with a
  correlation matrix R the inputs are multivariate normal with covariance D R D,
  D = diag(sigma), drawn by :func:`cmm_ros.core.uncertainty.montecarlo.sample_parameters`.
- ``'rectangular'``: uniform over +-eps, sigma = eps / sqrt 3 (JCGM 100 4.3.7). With
  a correlation matrix R the inputs are drawn through a **Gaussian copula**:
  Z ~ N(0, R_g), U = Phi(Z), X = x0 + eps (2 U - 1). For uniform marginals the
  Pearson correlation of X equals the Spearman rank correlation of Z, which is
  (6 / pi) arcsin(R_g / 2). We therefore set R_g = 2 sin(pi R / 6) so that the
  *Pearson* (= rank) correlation of the rectangular inputs is exactly the requested
  R, and the analytic path (covariance D R D) and the Monte Carlo path describe the
  same second moments. R_g must be positive semi-definite; when the mapping of a
  valid R is not, :class:`InputModelError` says so.

Both paths therefore share one covariance, :attr:`InputModel.covariance`, which is
what :func:`cmm_ros.core.model.errormodel.output_covariance` receives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import special

from ..arrays import FloatArray, as_float_array
from ..model.config import CmmConfig
from ..model.geometry import GeometryError
from ..model.layout import PARAMETER_NAMES
from ..model.machines import normal_deviations
from .montecarlo import sample_parameters

__all__ = ['InputDistribution', 'InputModelError', 'InputModel', 'validate_correlation',
           'load_correlation', 'copula_correlation', 'input_model']

InputDistribution = Literal['normal', 'rectangular']


class InputModelError(GeometryError):
    """An invalid input distribution or correlation matrix (message names the value)."""


def validate_correlation(corr: Any, what: str = 'correlation matrix') -> FloatArray:
    """Check a 15 x 15 correlation matrix.

    Parameters
    ----------
    corr : (15, 15) array_like
        Symmetric, unit diagonal, entries in [-1, 1], positive semi-definite.
    what : str
        Name used in error messages (e.g. the file name).

    Returns
    -------
    (15, 15) float array
    """
    r = as_float_array(corr, what, InputModelError, show=False)
    if r.shape != (15, 15):
        raise InputModelError(f'{what} must be 15 x 15 (canonical parameter order), '
                              f'got shape {r.shape}')
    if not np.isfinite(r).all():
        i, j = np.argwhere(~np.isfinite(r))[0]
        raise InputModelError(f'{what}[{i}, {j}] is not finite: {r[i, j]!r}')
    diag = np.diag(r)
    bad = np.flatnonzero(np.abs(diag - 1.0) > 1e-9)
    if bad.size:
        i = int(bad[0])
        raise InputModelError(
            f'{what}: diagonal entry for {PARAMETER_NAMES[i]} must be 1, got {diag[i]!r}')
    asym = np.abs(r - r.T)
    if asym.max() > 1e-9:
        i, j = np.unravel_index(int(np.argmax(asym)), asym.shape)
        raise InputModelError(
            f'{what} is not symmetric: [{i}, {j}] = {r[i, j]!r} but [{j}, {i}] = {r[j, i]!r}')
    if np.abs(r).max() > 1.0 + 1e-12:
        i, j = np.unravel_index(int(np.argmax(np.abs(r))), r.shape)
        raise InputModelError(f'{what}[{i}, {j}] = {r[i, j]!r} is outside [-1, 1]')
    r = 0.5 * (r + r.T)
    wmin = float(np.linalg.eigvalsh(r).min())
    if wmin < -1e-9:
        raise InputModelError(
            f'{what} is not positive semi-definite (smallest eigenvalue {wmin:.3g})')
    return r


def load_correlation(path: str | Path) -> FloatArray:
    """Read a 15 x 15 correlation matrix from ``.npy`` or CSV (comma or whitespace).

    Rows and columns are in the canonical parameter order (``l1 .. thf3``). A CSV
    may start with one header row of names, which must then be the canonical ones.
    """
    p = Path(path)
    if not p.is_file():
        raise InputModelError(f'correlation file {str(p)!r} does not exist')
    if p.suffix.lower() == '.npy':
        try:
            data = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise InputModelError(f'cannot read correlation file {str(p)!r}: {exc}') from exc
        return validate_correlation(data, f'correlation matrix in {p.name}')
    text = p.read_text(encoding='utf-8').strip().splitlines()
    rows = [line.replace(',', ' ').split() for line in text if line.strip()
            and not line.lstrip().startswith('#')]
    if rows and rows[0] and not _is_number(rows[0][0]):
        header = tuple(rows.pop(0))
        if header != PARAMETER_NAMES:
            raise InputModelError(
                f'correlation file {p.name}: header must be the canonical names '
                f'{" ".join(PARAMETER_NAMES)}, got {" ".join(header)}')
    try:
        data = np.array([[float(v) for v in row] for row in rows], dtype=float)
    except ValueError as exc:
        raise InputModelError(f'correlation file {p.name}: {exc}') from exc
    return validate_correlation(data, f'correlation matrix in {p.name}')


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def copula_correlation(corr: FloatArray) -> FloatArray:
    """Gaussian-copula correlation R_g = 2 sin(pi R / 6) giving uniform marginals correlation R.

    Parameters
    ----------
    corr : (15, 15) float array
        Target Pearson (= Spearman) correlation of the rectangular inputs.

    Returns
    -------
    (15, 15) float array
        Correlation of the underlying normal variables; raises
        :class:`InputModelError` if it is not positive semi-definite.
    """
    rg = 2.0 * np.sin(math.pi * np.asarray(corr, dtype=float) / 6.0)
    np.fill_diagonal(rg, 1.0)
    wmin = float(np.linalg.eigvalsh(rg).min())
    if wmin < -1e-9:
        raise InputModelError(
            'the Gaussian-copula correlation 2 sin(pi R / 6) of the requested rectangular-input '
            f'correlation is not positive semi-definite (smallest eigenvalue {wmin:.3g}); '
            'this R cannot be realised with uniform marginals by a Gaussian copula')
    return rg


@dataclass(frozen=True)
class InputModel:
    """Joint distribution of the 15 input quantities.

    Attributes
    ----------
    nominal : (15,) float array
        Best estimates x (m, rad), canonical order (legs = readings).
    distribution : {'normal', 'rectangular'}
    sigma : (15,) float array
        Standard uncertainties u(x_i) (m, rad).
    half_width : (15,) float array
        Tolerances eps_i (m, rad); the rectangular support is x_i +- eps_i.
    correlation : (15, 15) float array or None
        Correlation matrix r(x_i, x_j); None means independent inputs.
    """

    nominal: FloatArray
    distribution: InputDistribution
    sigma: FloatArray
    half_width: FloatArray
    correlation: FloatArray | None = None

    @property
    def covariance(self) -> FloatArray:
        """(15, 15) input covariance U_x = D R D (m^2, rad^2, m rad)."""
        if self.correlation is None:
            return np.diag(self.sigma ** 2)
        return self.correlation * np.outer(self.sigma, self.sigma)

    def sample(self, n: int, rng: np.random.Generator) -> FloatArray:
        """Draw ``n`` input vectors.

        Parameters
        ----------
        n : int
            Number of trials (> 0).
        rng : numpy.random.Generator

        Returns
        -------
        (n, 15) float array (m, rad)
        """
        if self.distribution == 'normal':
            return sample_parameters(self.nominal, n, rng, distribution='normal',
                                     covariance=self.covariance)
        if self.correlation is None:
            return sample_parameters(self.nominal, n, rng, distribution='uniform',
                                     half_width=self.half_width)
        if not isinstance(n, (int, np.integer)) or n <= 0:
            raise ValueError(f'number of trials must be a positive integer, got {n!r}')
        rg = copula_correlation(self.correlation)
        z = normal_deviations(rg, n, rng)
        u = special.ndtr(z)
        return self.nominal + (2.0 * u - 1.0) * self.half_width


def input_model(config: CmmConfig, nominal: Any, *,
                distribution: InputDistribution | None = None,
                correlation: Any | None = None) -> InputModel:
    """Build the :class:`InputModel` for a configuration.

    Parameters
    ----------
    config : CmmConfig
        Tolerances and convention (k for the normal distribution).
    nominal : (15,) array_like
        Nominal parameter vector (m, rad).
    distribution : {'normal', 'rectangular'}, optional
        Defaults to the configuration's convention. ``'normal'`` uses
        sigma = eps / k with the configuration's coverage factor.
    correlation : (15, 15) array_like, optional
        Input correlation matrix (validated by :func:`validate_correlation`).
    """
    dist = config.convention if distribution is None else distribution
    if dist not in ('normal', 'rectangular'):
        raise InputModelError(
            f"input distribution must be 'normal' or 'rectangular', got {dist!r}")
    nom = np.asarray(nominal, dtype=float)
    if nom.shape != (15,) or not np.isfinite(nom).all():
        raise InputModelError(f'nominal parameters must be 15 finite values, got {nom!r}')
    eps = config.tolerances.eps
    sigma = config.tolerances.sigma(dist, config.coverage_factor)
    corr = None if correlation is None else validate_correlation(correlation)
    if corr is not None and np.count_nonzero(corr - np.eye(15)) == 0:
        corr = None
    if corr is not None and dist == 'rectangular':
        copula_correlation(corr)  # fail early if not realisable
    return InputModel(nominal=nom, distribution=dist, sigma=sigma, half_width=eps,
                      correlation=corr)
