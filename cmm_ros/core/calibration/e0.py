"""E0 per ISO 10360-2: one calibrated set of five test lengths in seven positions.

What the standard asks, and what this test does
-----------------------------------------------
ISO 10360-2:2009 checks the length measuring error E0 of a CMM with one calibrated set
of material standards of size (gauge blocks or a step gauge) holding **five different
test lengths**, measured in **seven positions** (location and orientation) of the
measuring volume, **each length three times** in each position: 5 x 7 x 3 = 105
measurements. Four of the positions are the volume's **space diagonals**; the other
three are the user's choice, by default **one parallel to each machine axis**. Each
``E0 = L_measured - L_reference`` is compared with ``MPE_E0 = A + L / K``, and the
conformance decision follows ISO 14253-1: the test's own expanded uncertainty ``U``
(in it, the gauge's calibration uncertainty) narrows the zone in which conformance is
proven and widens the zone in which non-conformance is proven.

On the tripod:

* **Measuring volume**: the 100 mm work envelope (a cube centred on the z-axis at
  ``z = 0.400 m`` by default).
* **Positions** (:func:`iso_lines`, names :data:`LINE_NAMES`): the 4 space diagonals
  of the cube (173.2 mm, each from its ``z_min`` corner to the opposite ``z_max``
  corner) and the standard's default for the other three, one line parallel to each
  axis, here the ``cmm_frame`` x, y and z axes (the tripod has no axes of its own),
  each through the envelope's centre (100 mm, face centre to face centre).
* **Test lengths** (:func:`e0_lengths`): one set for all seven positions, evenly spaced
  from 10 % to 100 % of the longest, :data:`LENGTH_FRACTIONS`. The standard asks the
  longest to be at least 66 % of the space diagonal (114.3 mm here), but a set measured
  in every position must also fit the axis-parallel lines, which are only one side long
  (57.7 % of the diagonal). The longest is therefore **as long as fits**: the side,
  100 mm, and the set is 10, 32.5, 55, 77.5 and 100 mm (a longer ``longest`` that does
  not fit is refused, a shorter one may be given).
* **Placement**: a step gauge along each line, its longest length centred on the line's
  midpoint (the envelope's centre for all seven); every length runs from the gauge's
  first face, so the 100 mm length spans the axis-parallel lines end to end.
* **Probing**: the probe is a point, so a length is the distance between the two probed
  end points, each the mean of a dwell of interferometer readings of the virtual
  machine (:func:`~cmm_ros.core.calibration.acceptance.measure_points`: noise and
  quantisation of every reading); no bidirectional probing, no probe radius. The
  repetitions differ by that noise only.
* **Decision** (:func:`~cmm_ros.core.uncertainty.decision.decide`, the one
  ISO 14253-1 rule ``cmm position-test`` uses): ``|E0| <= MPE - U`` passes,
  ``|E0| > MPE + U`` fails, otherwise undecided; per measurement, then per length (over
  its 7 x 3 measurements) and overall: fail if any fails, else undecided if any is.
  ``U = k sqrt(u_rep^2 + u_gauge^2)`` (:func:`length_test_uncertainty`): the
  repeatability of the two dwell means along the line and the gauge's standard
  calibration uncertainty ``u_gauge`` (0 for the exact virtual gauge), ``k = 2``. The
  standard's retest of a value out of its limits is not done: one fail fails.

MPE: ``A + L / K`` with A and L in m, K dimensionless; the default ``A = 0.3e-6 m``,
``K = 1e6`` is the data-sheet form ``0.3 um + L/1000`` (L in mm), i.e. 0.3 um plus
1 um per metre: the project's submicron goal, 0.4 um at the longest (100 mm) test
length. ``cmm acceptance-test --mpe-a/--mpe-k`` takes the data-sheet form (A in um, K
with L in mm) and ``--gauge-u`` the gauge's standard uncertainty in um.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arrays import FloatArray
from ..model.errormodel import jacobian, random_covariance
from ..model.geometry import Geometry
from ..simulation.simulator import PICOMETRE
from ..uncertainty.decision import FAIL, PASS, UNDECIDED, decide, overall
from .acceptance import AcceptanceError, check_envelope, measure_points

__all__ = [
    'DEFAULT_MPE_A',
    'DEFAULT_MPE_K',
    'LENGTH_FRACTIONS',
    'LINE_NAMES',
    'ISO_MIN_LONGEST',
    'iso_lines',
    'e0_lengths',
    'length_test_points',
    'mpe',
    'LengthTestResult',
    'run_length_test',
    'length_test_uncertainty',
    'predicted_length_sigma',
]

#: MPE constant term A, m (0.3 um).
DEFAULT_MPE_A = 0.3e-6
#: MPE length divisor K (dimensionless, L in m): 1e6 = 1 um per metre (0.3 + L/1000 in um, mm).
DEFAULT_MPE_K = 1.0e6

#: The five test lengths as fractions of the longest (evenly spaced, 10 % to 100 %).
LENGTH_FRACTIONS: tuple[float, ...] = (0.1, 0.325, 0.55, 0.775, 1.0)
#: ISO 10360-2's longest test length as a fraction of the space diagonal (at least).
ISO_MIN_LONGEST = 0.66

LINE_NAMES: tuple[str, ...] = ('diag(+x+y)', 'diag(-x+y)', 'diag(-x-y)', 'diag(+x-y)',
                               'x', 'y', 'z')


def iso_lines(centre: Any = (0.0, 0.0, 0.400), side: float = 0.100) -> FloatArray:
    """The 7 ISO 10360-2 positions in a cube envelope.

    Parameters
    ----------
    centre : (3,) array_like, m
        Centre of the cube envelope.
    side : float, m
        Its edge length (> 0).

    Returns
    -------
    (7, 2, 3) float array, m
        Start and end of the 4 space diagonals (each from z_min to z_max) and of the 3
        axis-parallel lines through the centre (x, y, z), names in :data:`LINE_NAMES`.
    """
    c = check_envelope(centre, side)
    h = side / 2
    lines = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        lines.append([c + h * np.array([-sx, -sy, -1.0]), c + h * np.array([sx, sy, 1.0])])
    for ax in range(3):
        e = np.zeros(3)
        e[ax] = h
        lines.append([c - e, c + e])
    return np.asarray(lines, dtype=float)


def e0_lengths(side: float = 0.100, longest: float | None = None) -> FloatArray:
    """The calibrated set of five test lengths, (5,) m.

    Parameters
    ----------
    side : float, m
        Envelope side; the longest length that fits every position is the side (the
        axis-parallel lines).
    longest : float, m, optional
        The set's longest length (default: as long as fits, ``side``); must fit.
    """
    check_envelope((0.0, 0.0, 0.0), side)
    top = side if longest is None else longest
    if not (math.isfinite(top) and 0 < top <= side * (1 + 1e-12)):
        raise AcceptanceError(f'longest test length must be > 0 m and fit the axis-parallel '
                              f'positions (<= {side!r} m), got {longest!r}')
    return np.asarray(top * np.asarray(LENGTH_FRACTIONS))


def length_test_points(lines: FloatArray, lengths: Any) -> tuple[FloatArray, FloatArray]:
    """End points of the test lengths in each position: a step gauge centred on the line.

    Parameters
    ----------
    lines : (P, 2, 3) float array, m
        Start and end of each position (:func:`iso_lines`).
    lengths : (L,) array_like, m
        The set of test lengths (:func:`e0_lengths`); the longest must fit every line.

    Returns
    -------
    ends : (P, L, 2, 3) float array, m
        First face and the face at each length.
    lengths : (P, L) float array, m
        The reference length of each (the same set in every position).
    """
    ln = np.asarray(lengths, dtype=float).reshape(-1)
    if ln.size == 0 or not (np.all(np.isfinite(ln)) and np.all(ln > 0)):
        raise AcceptanceError(f'test lengths must be finite and > 0 m, got {lengths!r}')
    d = lines[:, 1] - lines[:, 0]
    span = np.linalg.norm(d, axis=1)
    if ln.max() > span.min() * (1 + 1e-12):
        raise AcceptanceError(f'the longest test length {ln.max()!r} m does not fit the '
                              f'shortest position ({span.min()!r} m)')
    u = d / span[:, None]
    p0 = 0.5 * (lines[:, 0] + lines[:, 1]) - 0.5 * ln.max() * u          # (P, 3)
    p1 = p0[:, None, :] + ln[None, :, None] * u[:, None, :]              # (P, L, 3)
    ends = np.stack([np.broadcast_to(p0[:, None, :], p1.shape), p1], axis=2)
    return ends, np.asarray(np.broadcast_to(ln, p1.shape[:2]).copy())


def _test_points(centre: Any, side: float, longest: float | None
                 ) -> tuple[FloatArray, FloatArray]:
    return length_test_points(iso_lines(centre, side), e0_lengths(side, longest))


def mpe(length: Any, a: float = DEFAULT_MPE_A, k: float = DEFAULT_MPE_K) -> FloatArray:
    """MPE_E0 = A + L / K, m (L in m)."""
    if not (math.isfinite(a) and a >= 0):
        raise AcceptanceError(f'MPE constant A must be >= 0 m, got {a!r}')
    if not (math.isfinite(k) and k > 0):
        raise AcceptanceError(f'MPE divisor K must be > 0, got {k!r}')
    return np.asarray(a + np.asarray(length, dtype=float) / k)


@dataclass(frozen=True)
class LengthTestResult:
    """Outcome of :func:`run_length_test` (SI units).

    Attributes
    ----------
    lengths : (7, 5) float array, m
        Reference lengths (the same set of five in every position).
    errors : (7, 5, R) float array, m
        E0 = measured - reference for each repetition.
    mpe : (7, 5) float array, m
    expanded_uncertainty : (7, 5) float array, m
        U of the test for each length and position (:func:`length_test_uncertainty`).
    decisions : (7, 5, R) str array
        ISO 14253-1 decision of each |E0| (``'pass'``, ``'undecided'``, ``'fail'``).
    gauge_uncertainty : float, m
        Standard uncertainty of the gauge's calibrated lengths.
    space_diagonal : float, m
        Of the envelope (the longest length's share of it: :attr:`longest_fraction`).
    """

    lengths: FloatArray
    errors: FloatArray
    mpe: FloatArray
    mpe_a: float
    mpe_k: float
    line_names: tuple[str, ...]
    expanded_uncertainty: FloatArray
    decisions: NDArray[np.str_]
    gauge_uncertainty: float
    coverage_factor: float
    space_diagonal: float

    @property
    def test_lengths(self) -> FloatArray:
        """(5,) the set of test lengths, m."""
        return np.asarray(self.lengths[0])

    @property
    def longest_fraction(self) -> float:
        """Longest test length / the envelope's space diagonal (ISO asks >= 0.66)."""
        return float(self.lengths.max() / self.space_diagonal)

    @property
    def max_abs_error(self) -> float:
        return float(np.max(np.abs(self.errors)))

    @property
    def rms_error(self) -> float:
        return float(np.sqrt(np.mean(self.errors ** 2)))

    @property
    def ratio(self) -> float:
        """Largest |E0| / MPE."""
        return float(np.max(np.abs(self.errors) / self.mpe[..., None]))

    @property
    def decision(self) -> str:
        """Overall: fail if any measurement fails, else undecided if any is, else pass."""
        return overall(self.decisions.ravel())

    @property
    def passed(self) -> bool:
        """Conformance proven (:attr:`decision` is pass)."""
        return self.decision == PASS

    @property
    def length_decisions(self) -> list[str]:
        """Decision per test length, over its 7 positions x R repetitions."""
        return [overall(self.decisions[:, j].ravel()) for j in range(self.lengths.shape[1])]

    def counts(self) -> dict[str, int]:
        return {k: int(np.count_nonzero(self.decisions == k)) for k in (PASS, UNDECIDED, FAIL)}

    def summary(self) -> dict[str, Any]:
        return {'lengths': self.lengths, 'test_lengths': self.test_lengths,
                'errors': self.errors, 'mpe': self.mpe,
                'mpe_a': self.mpe_a, 'mpe_k': self.mpe_k, 'lines': list(self.line_names),
                'expanded_uncertainty': self.expanded_uncertainty,
                'gauge_uncertainty': self.gauge_uncertainty,
                'coverage_factor': self.coverage_factor,
                'longest_fraction_of_space_diagonal': self.longest_fraction,
                'max_abs_error': self.max_abs_error, 'rms_error': self.rms_error,
                'ratio_to_mpe': self.ratio, 'counts': self.counts(),
                'length_decisions': self.length_decisions, 'decision': self.decision,
                'passed': self.passed}


def run_length_test(model: Geometry, true_geometry: Geometry, rng: np.random.Generator, *,
                    repetitions: int = 3, samples: int = 100, noise_sigma: float = 1e-9,
                    quantum: float = PICOMETRE, centre: Any = (0.0, 0.0, 0.400),
                    side: float = 0.100, longest: float | None = None,
                    mpe_a: float = DEFAULT_MPE_A, mpe_k: float = DEFAULT_MPE_K,
                    gauge_uncertainty: float = 0.0,
                    coverage_factor: float = 2.0) -> LengthTestResult:
    """E0: 5 lengths x 7 positions x ``repetitions`` on the virtual machine, ISO 14253-1.

    Parameters
    ----------
    model : Geometry
        What the machine believes (nominal or calibrated).
    true_geometry : Geometry
        The virtual machine.
    rng : numpy.random.Generator
        Interferometer noise.
    repetitions : int >= 1
        3 in ISO 10360-2.
    samples : int >= 1
        Interferometer samples averaged per probed point (the dwell).
    noise_sigma, quantum : float, m
    centre, side : envelope (m)
    longest : float, m, optional
        Longest test length (default: as long as fits, :func:`e0_lengths`).
    mpe_a, mpe_k : MPE = A + L / K (A in m)
    gauge_uncertainty : float, m
        Standard uncertainty of the gauge's calibrated lengths (0: the virtual gauge is
        exact).
    coverage_factor : float
        k of the test's expanded uncertainty (2).
    """
    if not (isinstance(repetitions, (int, np.integer)) and repetitions >= 1
            and isinstance(samples, (int, np.integer)) and samples >= 1):
        raise AcceptanceError(f'repetitions and samples must be integers >= 1, got '
                              f'{repetitions!r}, {samples!r}')
    ends, lengths = _test_points(centre, side, longest)
    limit = mpe(lengths, mpe_a, mpe_k)
    u_exp = length_test_uncertainty(model, samples=samples, noise_sigma=noise_sigma,
                                    quantum=quantum, gauge_uncertainty=gauge_uncertainty,
                                    coverage_factor=coverage_factor, centre=centre, side=side,
                                    longest=longest)
    flat = ends.reshape(-1, 3)
    errs = np.empty(lengths.shape + (repetitions,))
    for r in range(repetitions):
        pts = measure_points(flat, model, true_geometry, rng, samples, noise_sigma,
                             quantum).reshape(ends.shape)
        errs[..., r] = np.linalg.norm(pts[:, :, 1] - pts[:, :, 0], axis=2) - lengths
    dec = decide(np.abs(errs), limit[..., None], u_exp[..., None])
    return LengthTestResult(lengths, errs, limit, float(mpe_a), float(mpe_k), LINE_NAMES,
                            u_exp, dec, float(gauge_uncertainty), float(coverage_factor),
                            float(side * math.sqrt(3.0)))


def length_test_uncertainty(model: Geometry, *, samples: int, noise_sigma: float,
                            quantum: float = PICOMETRE, gauge_uncertainty: float = 0.0,
                            coverage_factor: float = 2.0, centre: Any = (0.0, 0.0, 0.400),
                            side: float = 0.100, longest: float | None = None) -> FloatArray:
    """Expanded uncertainty U of the E0 test itself for each test length, m.

    The repeatability of the two probed end points (dwell means of ``samples`` readings,
    independent) along the line, ``n^T (R_start + R_end) n``, plus the gauge's standard
    calibration uncertainty ``gauge_uncertainty`` (0 for the exact virtual gauge), times
    ``coverage_factor``.

    Returns
    -------
    (7, 5) float array, m
    """
    if not (math.isfinite(gauge_uncertainty) and gauge_uncertainty >= 0):
        raise AcceptanceError(f'gauge uncertainty must be finite and >= 0 m, got '
                              f'{gauge_uncertainty!r}')
    if not (math.isfinite(coverage_factor) and coverage_factor > 0):
        raise AcceptanceError(f'coverage factor must be > 0, got {coverage_factor!r}')
    if not (math.isfinite(noise_sigma) and noise_sigma >= 0):
        raise AcceptanceError(f'noise sigma must be finite and >= 0 m, got {noise_sigma!r}')
    ends, lengths = _test_points(centre, side, longest)
    reading = math.sqrt(noise_sigma ** 2 + quantum ** 2 / 12.0)
    rc = random_covariance(ends.reshape(-1, 3), model, reading, samples).reshape(
        ends.shape[:3] + (3, 3))
    n = (ends[:, :, 1] - ends[:, :, 0]) / lengths[..., None]
    var = np.einsum('lka,lkab,lkb->lk', n, rc[:, :, 0] + rc[:, :, 1], n)
    return np.asarray(coverage_factor * np.sqrt(var + gauge_uncertainty ** 2))


def predicted_length_sigma(geometry: Geometry, covariance: Any, *,
                           centre: Any = (0.0, 0.0, 0.400), side: float = 0.100,
                           longest: float | None = None) -> FloatArray:
    """First-order standard uncertainty of each test length from a parameter covariance.

    Parameters
    ----------
    geometry : Geometry
    covariance : (15, 15) array_like
        Canonical-order covariance (e.g. a calibration's ``covariance_canonical``).

    Returns
    -------
    (7, 5) float array, m
    """
    cov = np.asarray(covariance, dtype=float)
    if cov.shape != (15, 15):
        raise AcceptanceError(f'covariance must be (15, 15), got {cov.shape}')
    ends, lengths = _test_points(centre, side, longest)
    jac = jacobian(ends.reshape(-1, 3), geometry).reshape(ends.shape[:3] + (3, 15))
    n = (ends[:, :, 1] - ends[:, :, 0]) / lengths[..., None]                 # (7, 5, 3)
    g = np.einsum('lka,lkap->lkp', n, jac[:, :, 1] - jac[:, :, 0])          # (7, 5, 15)
    var = np.einsum('lkp,pq,lkq->lk', g, cov, g)
    return np.asarray(np.sqrt(np.clip(var, 0.0, None)))
