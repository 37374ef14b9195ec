"""Does the task Monte Carlo's 95 % interval hold the true value? (``cmm measure-coverage``)

:func:`measure_coverage` measures a workpiece on many seeded virtual machines, each
drawn exactly as ``interferometer_node`` draws it, and counts per size, distance and
angle characteristic how often the interval of :func:`~.taskmc.task_monte_carlo` holds
the simulator's true value, before or after calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.geometry import Geometry
from .evaluation import CharacteristicLabel, measure
from .program import Program
from .simrun import STREAM_MEASURE, part_of_machine, probe_of_machine, simulate_run, true_values
from .taskform import stated_forms
from .taskmc import TaskMonteCarlo, coverage_interval, task_monte_carlo
from .taskpopulation import AFTER, BEFORE

__all__ = ['CoverageRow', 'MeasureCoverage', 'measure_coverage', 'form_rms_of']


@dataclass(frozen=True)
class CoverageRow(CharacteristicLabel):
    """How often one characteristic's 95 % interval held the true value (after its
    :class:`~.evaluation.CharacteristicLabel`).

    Attributes
    ----------
    machines : int
        Machines with a value (not refused).
    inside : int
    fraction : float
    low, high : float
        Clopper-Pearson 95 % interval of the fraction.
    U : float
        The stated U (k = 2), m or rad.
    rms_error : float
        RMS of value - truth over the machines.
    """

    machines: int
    inside: int
    fraction: float
    low: float
    high: float
    U: float
    rms_error: float

    def summary(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class MeasureCoverage:
    """Coverage of the task uncertainty over seeded virtual machines.

    Attributes
    ----------
    label : str
        :data:`BEFORE` or :data:`AFTER`.
    seeds : tuple of int
    rows : list of CoverageRow
        Size, distance and angle characteristics (form is one-sided, not checked).
    errors : (S, K) float array
        Measured minus true value per seed (every characteristic).
    task : TaskMonteCarlo
        The uncertainty the intervals came from.
    not_found : int
        Points without a contact (surface not found, collision) over all runs.
    """

    label: str
    seeds: tuple[int, ...]
    rows: list[CoverageRow]
    errors: FloatArray
    task: TaskMonteCarlo
    not_found: int

    def summary(self) -> dict[str, Any]:
        return {'label': self.label, 'machines': len(self.seeds),
                'seeds': [self.seeds[0], self.seeds[-1]] if self.seeds else [],
                'mc_machines': self.task.machines, 'not_found': self.not_found,
                'rows': [r.summary() for r in self.rows]}


def measure_coverage(program: Program, workpiece: Any, config: Any, probe: Any,
                     seeds: Any, *, calibrated: bool, machines: int = 2000,
                     mc_seed: int = 0, noise_sigma: float = 1e-9, artifact: Any = None,
                     samples: int = 100, progress: Any = None, form: bool = False,
                     stated: bool = True, drawn_parts: bool = True) -> MeasureCoverage:
    """Measure the workpiece on many seeded virtual machines; count interval hits.

    Seed S: the machine ``virtual_machine(config.geometry, config.tolerances, S)``
    (``interferometer_node``'s, ``cmm measure --simulate --machine-seed S``), its probe
    (:func:`~.simrun.probe_of_machine`: lobing phase drawn per machine, as the Monte
    Carlo does) and its part (``drawn_parts``: :func:`~.simrun.part_of_machine`, the
    form's phase and roughness drawn as the Monte Carlo states them; else ``workpiece``
    on every machine) run the program (:func:`~.simrun.simulate_run`, stream ``[S,
    STREAM_MEASURE]``); each characteristic's 95 % interval
    (:func:`~.taskmc.coverage_interval`, one :func:`~.taskmc.task_monte_carlo` of
    ``machines`` machines) is checked against the truth (:func:`~.simrun.true_values`).

    ``calibrated=False``: the CMM computes with the nominal ``config.geometry``, the
    Monte Carlo draws machines within the tolerances. ``calibrated=True``: each machine
    is first calibrated on the ball plate ``artifact`` as ``cmm calibrate --simulate
    --seed S`` (MAP fit, tolerance prior) and measures with its calibrated geometry; the
    Monte Carlo draws from the first seed's posterior (a design's posterior hardly
    depends on the machine's own deviations: one Monte Carlo serves all).

    Parameters
    ----------
    config : CmmConfig
        The nominal configuration (no ``tolerance.covariance``).
    seeds : sequence of int
    artifact : Artifact
        Needed with ``calibrated``.
    samples : int
        Interferometer samples per probed sphere of the calibration.
    form : bool
        The part's form as measured on the first seed (``form_rms``, conservative).
    stated : bool
        The workpiece's stated form (``task_monte_carlo(form=...)``, :mod:`.taskform`).
    drawn_parts : bool
        A part drawn per machine (see above) or the one ``workpiece``.
    progress : callable, optional
        ``progress(iterable)`` wrapper (a progress bar).

    Returns
    -------
    MeasureCoverage
        With drawn parts the ``errors`` of the one-sided characteristics (not checked;
        their truth is each part's own form) are NaN.
    """
    seeds = _checked(seeds, config, calibrated, artifact)
    calib: dict[int, tuple[Geometry, FloatArray]] = {}
    mc_config = _mc_config(config, artifact, seeds[0], samples, calibrated, calib)

    def run_on(seed: int, model: Geometry) -> Any:
        from ..calibration.probing_data import virtual_machine
        part = part_of_machine(workpiece, seed) if drawn_parts else workpiece
        return simulate_run(program, part,
                            virtual_machine(config.geometry, config.tolerances, seed), model,
                            probe_of_machine(probe, seed),
                            np.random.default_rng([seed, STREAM_MEASURE]),
                            noise_sigma=noise_sigma)

    form_rms = None
    if form:
        form_rms = form_rms_of(measure(program, run_on(seeds[0], mc_config.geometry).contacts))
    task = task_monte_carlo(program, mc_config, probe, machines=machines,
                            rng=np.random.default_rng([int(mc_seed), STREAM_MEASURE + 1]),
                            noise_sigma=noise_sigma, first_order=False, form_rms=form_rms,
                            form=stated_forms(program, workpiece) if stated else None)
    values, missing = _measure_seeds(program, seeds, run_on, config, artifact, samples,
                                     calib if calibrated else None, progress)
    truth = true_values(program, workpiece, float(probe.tip_radius), config.geometry)
    errors = values - truth[None]
    if drawn_parts:
        errors[:, [j for j, c in enumerate(program.characteristics) if c.one_sided]] = np.nan
    rows = _rows(program, task, values, truth, errors)
    return MeasureCoverage(AFTER if calibrated else BEFORE, seeds, rows, errors, task, missing)


def _checked(seeds: Any, config: Any, calibrated: bool, artifact: Any) -> tuple[int, ...]:
    out = tuple(int(s) for s in seeds)
    if not out:
        raise ValueError('need at least one machine seed')
    if config.covariance is not None:
        raise ValueError('measure_coverage needs the nominal configuration (without '
                         'tolerance.covariance): the machines are drawn from its tolerances')
    if calibrated and artifact is None:
        raise ValueError('calibrated coverage needs the calibration artifact')
    return out


def _measure_seeds(program: Program, seeds: tuple[int, ...], run_on: Any, config: Any,
                   artifact: Any, samples: int,
                   calib: dict[int, tuple[Geometry, FloatArray]] | None, progress: Any
                   ) -> tuple[FloatArray, int]:
    """(S, K) measured values of every seed's run (``run_on(seed, model)``), the model the
    nominal geometry or (``calib`` given) the seed's calibrated one; points without a
    contact over all runs."""
    values = np.full((len(seeds), len(program.characteristics)), np.nan)
    missing = 0
    for i, seed in enumerate(progress(seeds) if progress is not None else seeds):
        model = config.geometry
        if calib is not None:
            model = (calib.get(seed) or _calibrate(config, artifact, seed, samples))[0]
        run = run_on(seed, model)
        missing += run.not_found + run.collisions
        values[i] = [res.value for res in measure(program, run.contacts).results]
    return values, missing


def _mc_config(config: Any, artifact: Any, seed: int, samples: int, calibrated: bool,
               calib: dict[int, tuple[Geometry, FloatArray]]) -> Any:
    """The configuration of the Monte Carlo: ``config``, or after calibration the first
    seed's calibrated geometry and posterior (kept in ``calib``)."""
    if not calibrated:
        return config
    from ..model.config import CmmConfig
    calib[seed] = _calibrate(config, artifact, seed, samples)
    geo0, cov0 = calib[seed]
    return CmmConfig(geo0, config.tolerances, config.convention, config.coverage_factor, cov0)


def _rows(program: Program, task: TaskMonteCarlo, values: FloatArray, truth: FloatArray,
          errors: FloatArray) -> list[CoverageRow]:
    """One :class:`CoverageRow` per two-sided characteristic."""
    from ..uncertainty.coverage_counts import clopper_pearson
    rows = []
    for j, (ch, u) in enumerate(zip(program.characteristics, task.characteristics,
                                    strict=True)):
        if ch.one_sided:
            continue
        ok = np.isfinite(values[:, j])
        inside = 0
        for v in values[ok, j]:
            lo, hi = coverage_interval(float(v), u)
            inside += int(lo <= truth[j] <= hi)
        n = int(ok.sum())
        lo_, hi_ = clopper_pearson(inside, max(n, 1))
        rms = float(np.sqrt(np.mean(errors[ok, j] ** 2))) if n else math.nan
        rows.append(CoverageRow(ch.name, ch.kind, ch.unit, n, inside,
                                inside / n if n else math.nan, float(lo_), float(hi_), u.U,
                                rms))
    return rows


def form_rms_of(measurement: Any) -> dict[str, float]:
    """RMS residual (m) of every fitted feature of a :class:`~.evaluation.Measurement`."""
    out = {}
    for name, f in measurement.fits.items():
        if f.fit is not None:
            r = np.asarray(f.fit.residuals, dtype=float)
            out[name] = float(np.sqrt(np.mean(r ** 2)))
    return out


def _calibrate(config: Any, artifact: Any, seed: int, samples: int
               ) -> tuple[Geometry, FloatArray]:
    """``cmm calibrate --simulate --seed S``: the calibrated geometry and its posterior."""
    from ..calibration.artifact import standard_plate_poses
    from ..calibration.fit import identify
    from ..calibration.probing_data import STREAM_PROBING, virtual_machine, virtual_setup
    from ..calibration.probing_data import simulate_probing as probe_plate
    true = virtual_machine(config.geometry, config.tolerances, seed)
    poses, centres = virtual_setup(artifact, standard_plate_poses(), seed)
    data = probe_plate(artifact, true, poses, np.random.default_rng([seed, STREAM_PROBING]),
                       true_centres=centres, samples=samples, noise_sigma=1e-9)
    res = identify(data, artifact, config.geometry, prior=config.parameter_covariance)
    return res.geometry, np.asarray(res.covariance_canonical, dtype=float)
