"""The interferometer's reading noise in parameter space (pure numpy).

A reading error acts exactly like a leg-length error (physical length = reading +
offset), so the noise of the mean of ``samples`` readings is the variance
``noise_sigma^2 / samples`` on the three leg slots (:func:`reading_noise_variances`),
added to Lambda_p by :meth:`~cmm_ros.core.model.config.ParameterCovariance.with_reading_noise`:
``J (Lambda_p + N) J^T`` is then the total covariance of one measured point, systematic
plus random.
"""

from __future__ import annotations

import math

import numpy as np

from ..arrays import FloatArray
from .layout import LEGS, N_PARAMS

__all__ = ['NoiseError', 'check_noise', 'reading_noise_variances', 'reading_noise_covariance']



class NoiseError(ValueError):
    """A bad reading noise or number of readings; the message names the value."""


def check_noise(noise_sigma: float, samples: int = 1) -> None:
    """NoiseError unless ``noise_sigma`` (m) is finite and >= 0 and ``samples`` an
    integer >= 1."""
    if not (isinstance(noise_sigma, (int, float)) and math.isfinite(noise_sigma)
            and noise_sigma >= 0.0):
        raise NoiseError(f'noise_sigma must be finite and >= 0 m, got {noise_sigma!r}')
    if not (isinstance(samples, (int, np.integer)) and samples >= 1):
        raise NoiseError(f'samples must be an integer >= 1, got {samples!r}')


def reading_noise_variances(noise_sigma: float, samples: int = 1) -> FloatArray:
    """The reading noise as (15,) parameter variances: ``noise_sigma^2 / samples`` on the
    three leg slots of the canonical order, 0 elsewhere (``J diag(.) J^T =
    J_l diag(sigma_noise^2 / samples) J_l^T``).

    Parameters
    ----------
    noise_sigma : float, m
        Standard deviation of one reading (white, independent between legs).
    samples : int >= 1
        Readings averaged.

    Returns
    -------
    (15,) float array, m^2
    """
    check_noise(noise_sigma, samples)
    out = np.zeros(N_PARAMS)
    out[LEGS] = noise_sigma ** 2 / samples
    return out


def reading_noise_covariance(noise_sigma: float, samples: int = 1) -> FloatArray:
    """:func:`reading_noise_variances` as a dense (15, 15) matrix, m^2."""
    return np.diag(reading_noise_variances(noise_sigma, samples))
