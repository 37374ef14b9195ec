"""Virtual ISO 10360-5 probing test: 25 points on a reference sphere (pure numpy).

ISO 10360-5 checks the probing system of a CMM with a calibrated reference sphere
(10-50 mm diameter, form much smaller than the MPE): 25 points, one at the pole, 4 at
22.5 deg from the pole, 8 at 45 deg, 8 at 67.5 deg and 4 on the equator (each ring
turned against the previous one), one least-squares (Gaussian) sphere, and

* ``P_FTU`` (form): the range of the 25 radial residuals (max - min);
* ``P_STU`` (size): the fitted diameter minus the calibrated diameter.

The tripod's stylus hangs along +z of cmm_frame, so the pole faces the platform (its
outward normal is -z) and the equator points are probed horizontally. On the virtual
machine the sphere is exact (no form error unless the workpiece says so) and its
diameter is known: the test sees the machine's geometry errors, the reading noise and
the probe's trigger errors (pretravel lobing, repeatability), compensated with the
probe's effective (qualified) tip radius. The moves between points go via a clearance
height 5 mm above the highest approach point (a straight move would cross the sphere).
It is run beside the E0 length test of ``cmm acceptance-test``, with the nominal
geometry (before calibration) and with the given configuration (after).

MPE: ``MPE_PFTU`` and ``MPE_PSTU`` (default 0.3 um each, the project's submicron goal);
passed when ``P_FTU <= MPE_PFTU`` and ``|P_STU| <= MPE_PSTU`` (ISO 10360-5 compares the
values themselves, like the E0 test of :mod:`cmm_ros.core.calibration.acceptance`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.geometry import Geometry

__all__ = ['ProbingTestError', 'ISO_10360_5_RINGS', 'iso_sphere_points', 'ProbingTestResult',
           'run_probing_test', 'STREAM_PROBING_TEST', 'DEFAULT_MPE_PFTU', 'DEFAULT_MPE_PSTU',
           'DEFAULT_SPHERE']

#: (polar angle from the pole in rad, number of points) of the 25-point pattern.
ISO_10360_5_RINGS: tuple[tuple[float, int], ...] = (
    (0.0, 1), (math.radians(22.5), 4), (math.radians(45.0), 8), (math.radians(67.5), 8),
    (math.radians(90.0), 4))
#: Default MPEs, m.
DEFAULT_MPE_PFTU = 0.3e-6
DEFAULT_MPE_PSTU = 0.3e-6
#: Random stream of the probing test of ``cmm acceptance-test`` (``[seed, this]``).
STREAM_PROBING_TEST = 202
#: The default reference sphere: 10 mm diameter at the envelope centre (centre, radius), m.
DEFAULT_SPHERE: tuple[tuple[float, float, float], float] = ((0.0, 0.0, 0.400), 0.005)


class ProbingTestError(ValueError):
    """Bad input to the probing test; the message names the value."""


def iso_sphere_points(centre: Any, radius: float) -> tuple[FloatArray, FloatArray]:
    """The 25 points of ISO 10360-5 on a sphere whose pole faces -z.

    Parameters
    ----------
    centre : (3,) array_like, m
    radius : float, m

    Returns
    -------
    points : (25, 3) float array, m
    normals : (25, 3) float array
        Outward unit normals (n_z <= 0: every point faces the platform or is horizontal).
    """
    c = np.asarray(centre, dtype=float)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ProbingTestError(f'sphere centre must be 3 finite values in m, got {centre!r}')
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise ProbingTestError(f'sphere radius must be finite and > 0 m, got {radius!r}')
    nrm = []
    for j, (theta, count) in enumerate(ISO_10360_5_RINGS):
        turn = (math.pi / count) * (j % 2)
        for i in range(count):
            phi = 2 * math.pi * i / count + turn
            nrm.append((math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                        -math.cos(theta)))
    n = np.array(nrm)
    n[np.abs(n) < 1e-15] = 0.0
    return c + radius * n, n


@dataclass(frozen=True)
class ProbingTestResult:
    """Outcome of :func:`run_probing_test` (SI units).

    Attributes
    ----------
    form : float, m
        P_FTU, the range of the radial residuals.
    size_error : float, m
        P_STU, fitted minus calibrated diameter.
    diameter : float, m
        Fitted diameter.
    reference_diameter : float, m
    residuals : (25,) float array, m
    found : int
        Points that touched (25 unless the sphere is not where the test expects it).
    mpe_form, mpe_size : float, m
    """

    form: float
    size_error: float
    diameter: float
    reference_diameter: float
    residuals: FloatArray
    found: int
    mpe_form: float = DEFAULT_MPE_PFTU
    mpe_size: float = DEFAULT_MPE_PSTU

    @property
    def passed(self) -> bool:
        return bool(self.found == 25 and self.form <= self.mpe_form
                    and abs(self.size_error) <= self.mpe_size)

    def summary(self) -> dict[str, Any]:
        return {'P_FTU': self.form, 'P_STU': self.size_error, 'diameter': self.diameter,
                'reference_diameter': self.reference_diameter, 'residuals': self.residuals,
                'found': self.found, 'mpe_PFTU': self.mpe_form, 'mpe_PSTU': self.mpe_size,
                'passed': self.passed}


def run_probing_test(model: Geometry, true_geometry: Geometry, probe: Any,
                     rng: np.random.Generator, *, centre: Any = DEFAULT_SPHERE[0],
                     radius: float = DEFAULT_SPHERE[1], noise_sigma: float = 1e-9,
                     mpe_form: float = DEFAULT_MPE_PFTU, mpe_size: float = DEFAULT_MPE_PSTU,
                     workpiece: Any = None) -> ProbingTestResult:
    """The 25-point probing test on the virtual machine.

    Parameters
    ----------
    model : Geometry
        What the CMM computes with (nominal: before calibration; calibrated: after).
    true_geometry : Geometry
        The virtual machine.
    probe : TouchProbe
    rng : numpy.random.Generator
        Reading noise and trigger draws.
    centre : (3,) array_like, m
    radius : float, m
        The reference sphere (calibrated diameter ``2 radius``).
    noise_sigma : float, m
    mpe_form, mpe_size : float, m
    workpiece : Workpiece, optional
        The sphere on the machine (default: an exact sphere ``centre``, ``radius``
        named ``reference_sphere``).

    Returns
    -------
    ProbingTestResult
    """
    from ..model.kinematics import forward_masked
    from .fit_linear import fit_sphere
    from .probe import simulate_probing
    from .taskmc import CLEARANCE
    from .taskpopulation import effective_tip_radius
    for name, v in (('mpe_form', mpe_form), ('mpe_size', mpe_size)):
        if not (math.isfinite(v) and v > 0):
            raise ProbingTestError(f'{name} must be finite and > 0 m, got {v!r}')
    pts, nrm = iso_sphere_points(centre, radius)
    if workpiece is None:
        from .workpiece import Workpiece
        workpiece = Workpiece.from_dict({'workpiece': {'name': 'reference_sphere', 'features': [
            {'name': 'reference_sphere', 'kind': 'sphere',
             'centre': [float(v) for v in np.asarray(centre, dtype=float)],
             'radius': float(radius)}]}})
    lift = float(probe.tip_radius) + float(probe.approach_distance)
    clearance = float((pts[:, 2] + lift * nrm[:, 2]).min()) - CLEARANCE
    res = simulate_probing(workpiece, true_geometry, pts, nrm, probe, rng,
                           noise_sigma=noise_sigma, clearance_z=clearance)
    found = np.asarray(res.found, dtype=bool)
    centres = np.full(pts.shape, np.nan)
    if found.any():
        c, valid = forward_masked(np.asarray(res.legs, dtype=float)[found], model)
        centres[found] = np.where(valid[:, None], c, np.nan)
    ok = np.isfinite(centres).all(axis=1)
    n_ok = int(ok.sum())
    if n_ok < 4:
        raise ProbingTestError(f'probing test: only {n_ok} of 25 points touched the reference '
                               'sphere (is it where the test expects it?)')
    fit = fit_sphere(centres[ok], effective_tip_radius(probe),
                     np.asarray(res.directions, dtype=float)[ok])
    resid = np.full(25, np.nan)
    resid[ok] = np.asarray(fit.residuals, dtype=float)
    d = 2.0 * float(fit.radius)
    return ProbingTestResult(float(fit.form), d - 2.0 * float(radius), d, 2.0 * float(radius),
                             resid, n_ok, float(mpe_form), float(mpe_size))
