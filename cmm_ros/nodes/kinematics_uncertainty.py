"""The uncertainty split that ``kinematics_node`` states on ``/diagnostics``.

:func:`uncertainty_split`: at one point, the systematic (geometric) and the random
(reading noise) standard uncertainties, and the worst-case bound of the systematic error
over the tolerance box. ``probe/pose`` publishes their total; ``/diagnostics`` states
them apart, because averaging n samples reduces only the random part
(docs/uncertainty.md). ROS-free: the node passes its model and last accepted point.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..core.model.config import ParameterCovariance, Tolerances
from ..core.model.errormodel import output_covariance, principal_sigma, random_covariance
from ..core.model.geometry import Geometry
from ..core.uncertainty.worstcase import worst_case_systematic

__all__ = ['uncertainty_split']


def uncertainty_split(point: tuple[float, float, float] | None, geometry: Geometry,
                      systematic: ParameterCovariance, noise_sigma: float,
                      box: Tolerances | None) -> dict[str, Any]:
    """Systematic and random standard uncertainties (m) at ``point``, by name.

    Parameters
    ----------
    point : (x, y, z) m, or None
        The last accepted point; None (nothing measured yet) gives ``{}``.
    geometry : Geometry
    systematic : ParameterCovariance
        Lambda_p of the geometric parameters (without the reading noise).
    noise_sigma : float, m
        Reading noise of one interferometer reading (1 sigma).
    box : Tolerances or None
        The tolerance box +-eps of the worst-case bound; None when the covariance is a
        full ``tolerance.covariance`` (a posterior, which has no box).

    Returns
    -------
    dict
        ``last_point.{x,y,z}``; ``sigma_systematic.{x,y,z,principal}`` from
        J Lambda_p J^T (does not average down), ``sigma_random.{x,y,z,principal}`` of
        one sample from the reading noise (the mean of n samples has 1/sqrt(n) of it),
        ``noise_sigma``; and ``worst_case_systematic.{x,y,z}``, the bound of the
        systematic error over the whole tolerance box
        (:func:`~cmm_ros.core.uncertainty.worstcase.worst_case_systematic`: holds for
        every machine within +-eps, where the covariance holds on average over machines
        spread uniformly), with ``worst_case_systematic.basis`` (no bound for
        ``box=None``). Empty for ``point=None`` or a point where the covariance is
        undefined (e.g. the geometry changed live and the point is now singular).
    """
    if point is None:
        return {}
    p = np.array(point)
    try:
        sys_cov = output_covariance(p, geometry, systematic)
        rand_cov = random_covariance(p, geometry, noise_sigma)
    except ValueError:  # e.g. the geometry changed live and the point is now singular
        return {}
    out: dict[str, Any] = {'noise_sigma': noise_sigma}
    for axis, v in zip('xyz', p, strict=True):
        out[f'last_point.{axis}'] = float(v)
    for name, cov in (('sigma_systematic', sys_cov), ('sigma_random', rand_cov)):
        for i, axis in enumerate('xyz'):
            out[f'{name}.{axis}'] = float(np.sqrt(max(cov[i, i], 0.0)))
        out[f'{name}.principal'] = float(principal_sigma(cov))
    if box is None:
        out['worst_case_systematic.basis'] = ('none: tolerance.covariance is set (a '
                                              'posterior covariance has no bound)')
    else:
        bound = worst_case_systematic(p, geometry, box)
        out['worst_case_systematic.basis'] = 'tolerance box +-eps (every machine within it)'
        for i, axis in enumerate('xyz'):
            out[f'worst_case_systematic.{axis}'] = float(bound[i])
    return out
