"""Probing data of the calibration: recorded dwell means, simulated probings, virtual set-ups.

:class:`ProbingData` holds the dwell-averaged interferometer readings of probed
artifact spheres that :func:`cmm_ros.core.calibration.fit.identify` fits; they come
from a recorded reading stream (:func:`dwell_means`, :func:`window_means`) or from the
pure simulator (:func:`simulate_probing`) on a seeded virtual machine and set-up
(:func:`virtual_machine`, :func:`virtual_setup`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arrays import BoolArray, FloatArray, Int64Array, IntArray
from ..model.geometry import Geometry
from ..simulation.simulator import PICOMETRE, measure_legs
from .artifact import Artifact, Pose
from .machine import CalibrationError

__all__ = [
    'ProbingData',
    'simulate_probing',
    'dwell_means',
    'window_means',
    'virtual_machine',
    'virtual_setup',
    'STREAM_SETUP',
    'STREAM_PROBING',
    'STREAM_ACCEPTANCE',
    'STREAM_VALIDATION',
    'PLACEMENT_SHIFT',
    'PLACEMENT_ANGLE',
]


@dataclass(frozen=True)
class ProbingData:
    """Dwell-averaged interferometer readings of probed artifact spheres.

    Parameters
    ----------
    readings : (M, 3) float array, m
        Mean readings per probed target.
    sigma : (M, 3) float array, m
        Standard uncertainty of each mean (reading noise only, > 0).
    pose_index : (M,) int array
        Placement 0..K-1 of the artifact for each target.
    sphere_index : (M,) int array
        Sphere of the artifact for each target.
    source : str
        Where the data came from (bag path, or ``simulate seed=S``).
    """

    readings: FloatArray
    sigma: FloatArray
    pose_index: IntArray
    sphere_index: IntArray
    source: str = ''
    truth: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        r = np.asarray(self.readings, dtype=float)
        s = np.broadcast_to(np.asarray(self.sigma, dtype=float), r.shape).copy()
        if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] == 0:
            raise CalibrationError(f'readings must have shape (M, 3), M > 0, got {r.shape}')
        bad = np.argwhere(~np.isfinite(r))
        if bad.size:
            raise CalibrationError(f'reading {bad[0].tolist()} is not finite')
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise CalibrationError('reading sigma must be finite and > 0 m, got min '
                                   f'{float(np.nanmin(s))!r}')
        pk = np.asarray(self.pose_index, dtype=np.intp).reshape(-1)
        sj = np.asarray(self.sphere_index, dtype=np.intp).reshape(-1)
        if pk.shape != (r.shape[0],) or sj.shape != (r.shape[0],):
            raise CalibrationError(f'pose_index and sphere_index need {r.shape[0]} entries')
        if np.any(pk < 0) or np.any(sj < 0):
            raise CalibrationError('pose_index and sphere_index must be >= 0')
        object.__setattr__(self, 'readings', r)
        object.__setattr__(self, 'sigma', s)
        object.__setattr__(self, 'pose_index', pk)
        object.__setattr__(self, 'sphere_index', sj)

    @property
    def n_poses(self) -> int:
        return int(self.pose_index.max()) + 1


def simulate_probing(artifact: Artifact, true_geometry: Geometry, poses: Sequence[Pose],
                     rng: np.random.Generator, *, true_centres: Any | None = None,
                     samples: int = 100, noise_sigma: float = 1e-9,
                     quantum: float = PICOMETRE, source: str = 'simulate') -> ProbingData:
    """Probe every sphere in every placement on the pure simulator.

    Each target is held for ``samples`` interferometer samples (the dwell at 1 kHz)
    drawn with :func:`cmm_ros.core.simulation.simulator.measure_legs`; the mean and its standard
    uncertainty (sample std / sqrt(samples)) are returned.

    Parameters
    ----------
    artifact : Artifact
    true_geometry : Geometry
        The virtual machine.
    poses : sequence of Pose
        Physical placements.
    rng : numpy.random.Generator
        Interferometer noise.
    true_centres : (N, 3) array_like, m, optional
        Physical sphere centres (default: the calibrated ones).
    samples : int >= 2
    noise_sigma, quantum : float, m
        As :func:`measure_legs`.
    """
    if samples < 2:
        raise CalibrationError(f'samples per target must be >= 2, got {samples!r}')
    c = artifact.centres if true_centres is None else np.asarray(true_centres, dtype=float)
    pts = np.concatenate([pose.apply(c) for pose in poses])
    legs = measure_legs(np.repeat(pts, samples, axis=0), true_geometry, rng,
                        noise_sigma=noise_sigma, quantum=quantum).reshape(-1, samples, 3)
    mean = legs.mean(axis=1)
    sd = legs.std(axis=1, ddof=1) / math.sqrt(samples)
    floor = max(quantum / math.sqrt(12.0 * samples), 1e-15)
    n = artifact.n_spheres
    return ProbingData(mean, np.maximum(sd, floor), np.repeat(np.arange(len(poses)), n),
                       np.tile(np.arange(n), len(poses)), source,
                       {'points': pts, 'geometry': true_geometry})


def _stamped_readings(stamps: Any, legs: Any, dtype: type) -> tuple[NDArray[Any], FloatArray]:
    """The stamps (S,) as ``dtype`` and the readings (S, 3) as floats, m, of a reading
    stream; CalibrationError when the readings are not one row of three per stamp."""
    t: NDArray[Any] = np.asarray(stamps, dtype=dtype).reshape(-1)
    x = np.asarray(legs, dtype=float)
    if x.shape != (t.size, 3):
        raise CalibrationError(f'legs must have shape ({t.size}, 3), got {x.shape}')
    return t, x


def dwell_means(stamps: Any, legs: Any, target_stamps: Any, *, settle_tolerance: float = 1e-7,
                min_samples: int = 10) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Dwell-averaged readings from a recorded reading stream (the bag adapter's core).

    For target ``k`` accepted at ``target_stamps[k]`` the window runs to the next
    accepted target (or the end). The platform moves first; the settled tail of the
    window is the run of samples within ``settle_tolerance`` (per leg) of the median of
    the last fifth of the window.

    Parameters
    ----------
    stamps : (S,) array_like, s
        Sample times of the readings (sorted).
    legs : (S, 3) array_like, m
        Interferometer readings (``joint_states`` positions).
    target_stamps : (K,) array_like, s
        Times at which the targets were accepted.
    settle_tolerance : float, m
    min_samples : int

    Returns
    -------
    means, sigma : (K, 3) float arrays, m
        The mean readings and their standard uncertainties.
    ok : (K,) bool array
        False where fewer than ``min_samples`` settled samples were found (rows NaN).
    """
    t, x = _stamped_readings(stamps, legs, float)
    tk = np.asarray(target_stamps, dtype=float).reshape(-1)
    if np.any(np.diff(t) < 0):
        raise CalibrationError('reading stamps must be sorted')
    means = np.full((tk.size, 3), np.nan)
    sigma = np.full((tk.size, 3), np.nan)
    ok = np.zeros(tk.size, dtype=bool)
    ends = np.append(tk[1:], np.inf)
    for k, (t0, t1) in enumerate(zip(tk, ends, strict=True)):
        lo, hi = np.searchsorted(t, t0, side='left'), np.searchsorted(t, t1, side='left')
        win = x[lo:hi]
        win = win[np.all(np.isfinite(win), axis=1)]
        if win.shape[0] < min_samples:
            continue
        ref = np.median(win[-max(win.shape[0] // 5, 1):], axis=0)
        near = np.all(np.abs(win - ref) <= settle_tolerance, axis=1)
        # the settled run: from the last sample that was not near, to the end
        far = np.flatnonzero(~near)
        tail = win[far[-1] + 1:] if far.size else win
        if tail.shape[0] < min_samples:
            continue
        means[k], sigma[k] = _mean_and_sigma(tail)
        ok[k] = True
    return means, sigma, ok


def _mean_and_sigma(win: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Mean (3,) of a dwell's readings (n, 3) and its standard uncertainty (3,), m."""
    n = win.shape[0]
    return win.mean(axis=0), np.maximum(win.std(axis=0, ddof=1) / math.sqrt(n),
                                        PICOMETRE / math.sqrt(12.0 * n))


def window_means(stamps_ns: Any, legs: Any, windows_ns: Any, *, min_samples: int = 10
                 ) -> tuple[FloatArray, FloatArray, Int64Array]:
    """Mean readings over known dwell windows (a recorded session's own windows).

    Parameters
    ----------
    stamps_ns : (S,) array_like of int, ns
        Sample stamps of the readings (``joint_states`` header stamps), any order.
    legs : (S, 3) array_like, m
        Interferometer readings.
    windows_ns : (K, 2) array_like of int, ns
        [first, last] of each dwell on the same clock (inclusive).
    min_samples : int
        Fewer finite readings than this in a window: that row is NaN.

    Returns
    -------
    means, sigma : (K, 3) float arrays, m
        The mean readings and their standard uncertainties.
    counts : (K,) int array
        Finite readings found in each window.
    """
    t, x = _stamped_readings(stamps_ns, legs, np.int64)
    w = np.asarray(windows_ns, dtype=np.int64).reshape(-1, 2)
    order = np.argsort(t, kind='stable')
    t, x = t[order], x[order]
    lo = np.searchsorted(t, w[:, 0], side='left')
    hi = np.searchsorted(t, w[:, 1], side='right')
    means = np.full((w.shape[0], 3), np.nan)
    sigma = np.full((w.shape[0], 3), np.nan)
    counts = np.zeros(w.shape[0], dtype=np.int64)
    for k in range(w.shape[0]):
        win = x[lo[k]:hi[k]]
        win = win[np.all(np.isfinite(win), axis=1)]
        counts[k] = win.shape[0]
        if win.shape[0] >= max(min_samples, 2):
            means[k], sigma[k] = _mean_and_sigma(win)
    return means, sigma, counts


#: Streams of the seeded virtual set-up (the interferometer node uses [seed, 1]).
STREAM_SETUP, STREAM_PROBING, STREAM_ACCEPTANCE, STREAM_VALIDATION = 101, 102, 103, 104

#: Placement errors of the artifact in the virtual set-up: +-shift (m), +-angle (rad).
PLACEMENT_SHIFT = 2e-3
PLACEMENT_ANGLE = math.radians(0.5)


def virtual_machine(nominal: Geometry, tolerances: Any, seed: int) -> Geometry:
    """The seeded virtual machine, exactly as ``interferometer_node`` draws it.

    ``draw_true_geometry(nominal, tolerances, numpy.random.default_rng(seed))``: every
    parameter uniform within its tolerance, leg zero offsets included.
    """
    from ..model.machines import draw_true_geometry
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CalibrationError(f'seed must be a non-negative integer, got {seed!r}')
    return draw_true_geometry(nominal, tolerances, np.random.default_rng(int(seed)))


def virtual_setup(artifact: Artifact, poses: Sequence[Pose], seed: int) -> tuple[list[Pose],
                                                                                 FloatArray]:
    """Physical placements and physical sphere centres of a seeded virtual set-up.

    Each nominal placement is misplaced by uniform +-2 mm and +-0.5 deg per axis, and
    the physical centres deviate from the calibrated ones by the artifact's
    uncertainty (:meth:`Artifact.realise`); stream ``[seed, STREAM_SETUP]``.
    """
    rng = np.random.default_rng([int(seed), STREAM_SETUP])
    placed = [p.perturbed(rng, PLACEMENT_SHIFT, PLACEMENT_ANGLE) for p in poses]
    return placed, artifact.realise(rng)

