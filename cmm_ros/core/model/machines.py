"""Machines: the joint offsets of a parameter set and the samplers of machine populations.

The one home of

- the planar joint offsets ``a_i = Rf_i cos thf_i - Rp_i cos thp_i``,
  ``b_i = Rf_i sin thf_i - Rp_i sin thp_i`` (:func:`joint_offsets`; the geometry, the
  Monte Carlo, the coverage and the task uncertainty all call it), and of the kinematic
  numbers (a, b, o) of machines given by canonical deviations (:func:`machine_offsets`);
- the draws of parameter deviations: machines as built within the tolerances
  (:func:`build_deviations`, :func:`draw_true_geometry`), normal with a covariance
  (:func:`normal_deviations`, through :func:`psd_root`) and independent uniform
  (:func:`uniform_deviations`).

A change of how one parameter group is drawn is a change here. Every sampler takes an
explicit ``numpy.random.Generator``; deviations are (n, 15) in canonical order (m, rad;
the l entries are interferometer zero offsets).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import ndtr, ndtri

from ..arrays import FloatArray
from .layout import FRAME_ANGLES, FRAME_RADII, N_PARAMS, PLATFORM_ANGLES, PLATFORM_RADII

if TYPE_CHECKING:
    from .config import Tolerances
    from .geometry import Geometry

__all__ = [
    'BUILD_DISTRIBUTIONS',
    'NORMAL_BUILD_K',
    'joint_offsets',
    'machine_offsets',
    'psd_root',
    'normal_deviations',
    'uniform_deviations',
    'build_deviations',
    'draw_true_geometry',
]

#: How the machines' deviations are spread within +-eps (:func:`build_deviations`).
BUILD_DISTRIBUTIONS: tuple[str, ...] = ('uniform', 'normal', 'arcsine', 'corners')

#: Standard deviations of eps of the truncated normal build distribution (the source's
#: eps = 3 sigma, truncated at +-eps).
NORMAL_BUILD_K = 3.0


def joint_offsets(rf: Any, thf: Any, rp: Any, thp: Any) -> tuple[FloatArray, FloatArray]:
    """Planar joint offsets ``(a, b)`` from the radii (m) and angles (rad), broadcast.

    Parameters
    ----------
    rf, thf, rp, thp : array_like
        Frame radius, frame angle, platform radius, platform angle, any broadcastable
        shapes ((3,) for one machine, (n, 3) for n).

    Returns
    -------
    a, b : float arrays, m
        ``rf cos thf - rp cos thp`` and ``rf sin thf - rp sin thp``.
    """
    a = rf * np.cos(thf) - rp * np.cos(thp)
    b = rf * np.sin(thf) - rp * np.sin(thp)
    return a, b


def machine_offsets(nominal: Geometry, deviations: Any) -> tuple[FloatArray, FloatArray,
                                                                  FloatArray]:
    """Joint offsets and leg offsets of machines given by canonical deviations.

    Parameters
    ----------
    nominal : Geometry
    deviations : (N, 15) array_like
        Canonical parameter deviations (m, rad); the l entries are leg offsets.

    Returns
    -------
    a, b, o : (N, 3) float arrays, m
    """
    d = np.asarray(deviations, dtype=float)
    if d.ndim != 2 or d.shape[1] != N_PARAMS:
        raise ValueError(f'deviations must have shape (N, 15), got {d.shape}')
    rp = np.asarray(nominal.platform_radius) + d[:, PLATFORM_RADII]
    rf = np.asarray(nominal.frame_radius) + d[:, FRAME_RADII]
    thp = np.asarray(nominal.platform_angle) + d[:, PLATFORM_ANGLES]
    thf = np.asarray(nominal.frame_angle) + d[:, FRAME_ANGLES]
    a, b = joint_offsets(rf, thf, rp, thp)
    o = np.asarray(nominal.leg_offset) + d[:, 0:3]
    return a, b, o


def psd_root(cov: FloatArray) -> FloatArray:
    """A square root ``F`` with ``F F^T = cov`` of a symmetric PSD matrix (rank-deficient ok).

    ``F = V sqrt(max(w, 0))`` from the eigen decomposition ``cov = V diag(w) V^T``.
    """
    w, v = np.linalg.eigh(cov)
    return np.asarray(v * np.sqrt(np.clip(w, 0.0, None)))


def normal_deviations(cov: FloatArray, n: int, rng: np.random.Generator, *,
                      scale_if_diagonal: bool = False) -> FloatArray:
    """(n, k) zero-mean normal draws with the (k, k) covariance ``cov`` (validated before).

    ``z @ psd_root(cov).T`` with ``z`` standard normal (n, k). With
    ``scale_if_diagonal`` a diagonal ``cov`` draws ``z * sqrt(diag)`` instead: the same
    distribution, another assignment of the random stream to the columns (the Monte
    Carlo's; the task uncertainty and the GUM inputs always go through the root).
    """
    k = cov.shape[0]
    if scale_if_diagonal:
        diag = np.diag(cov)
        if np.count_nonzero(cov - np.diag(diag)) == 0:
            return np.asarray(rng.standard_normal((n, k)) * np.sqrt(diag))
    return np.asarray(rng.standard_normal((n, k)) @ psd_root(cov).T)


def uniform_deviations(half_width: Any, n: int, rng: np.random.Generator) -> FloatArray:
    """(n, k) independent draws uniform within +-``half_width`` ((k,) array_like)."""
    hw = np.asarray(half_width, dtype=float)
    return np.asarray(rng.uniform(-1.0, 1.0, (n, hw.shape[0])) * hw)


def build_deviations(tolerances: Tolerances, n: int, rng: np.random.Generator,
                     distribution: str = 'uniform') -> FloatArray:
    """(n, 15) parameter deviations within +-eps (canonical order), independent per parameter.

    The one place where the machines of the coverage and task Monte Carlos are built. The
    leg entries are the interferometer zero offsets.

    Parameters
    ----------
    tolerances : Tolerances
    n : int >= 1
    rng : numpy.random.Generator
    distribution : {'uniform', 'normal', 'arcsine', 'corners'}
        ``uniform``: every value within +-eps equally likely, as ``interferometer_node``'s
        simulator draws them (:func:`draw_true_geometry`; the same distribution
        vectorised, not the same random stream), the state of knowledge the live
        covariance states. ``normal``: normal with sigma = eps / 3 truncated at +-eps (a
        well-centred process). ``arcsine``: eps sin(pi (U - 1/2)), U-shaped, most
        machines near the limits. ``corners``: every deviation at +eps or -eps with
        random signs (the corners of the tolerance box).
    """
    if n < 1:
        raise ValueError(f'number of machines must be >= 1, got {n!r}')
    shape = (int(n), N_PARAMS)
    if distribution == 'uniform':
        unit = rng.uniform(-1.0, 1.0, shape)
    elif distribution == 'normal':
        lo = float(ndtr(-NORMAL_BUILD_K))
        unit = ndtri(rng.uniform(lo, 1.0 - lo, shape)) / NORMAL_BUILD_K
    elif distribution == 'arcsine':
        unit = np.sin(np.pi * (rng.uniform(0.0, 1.0, shape) - 0.5))
    elif distribution == 'corners':
        unit = np.where(rng.uniform(0.0, 1.0, shape) < 0.5, -1.0, 1.0)
    else:
        raise ValueError(f'distribution must be one of {", ".join(BUILD_DISTRIBUTIONS)}, '
                         f'got {distribution!r}')
    return np.asarray(unit * tolerances.eps)


def draw_true_geometry(nominal: Geometry, tolerances: Tolerances, rng: np.random.Generator,
                       *, leg_offsets: bool = True) -> Geometry:
    """A machine as built: each parameter uniform within its +-eps of the nominal.

    Parameters
    ----------
    nominal : Geometry
    tolerances : Tolerances
        +-eps per parameter; the leg tolerance bounds the interferometer zero offsets.
    rng : numpy.random.Generator
    leg_offsets : bool
        Also draw interferometer zero offsets within +-eps(l).

    Returns
    -------
    Geometry
        Named ``'<nominal>-true'``.
    """
    def draw(base: Any, eps: Any) -> FloatArray:
        return np.asarray(base, dtype=float) + rng.uniform(-1.0, 1.0, 3) * np.asarray(eps)

    return nominal.with_changes(
        frame_radius=draw(nominal.frame_radius, tolerances.frame_radius),
        platform_radius=draw(nominal.platform_radius, tolerances.platform_radius),
        frame_angle=draw(nominal.frame_angle, tolerances.frame_angle),
        platform_angle=draw(nominal.platform_angle, tolerances.platform_angle),
        leg_offset=draw(nominal.leg_offset, tolerances.leg) if leg_offsets
        else nominal.leg_offset,
        name=f'{nominal.name}-true')
