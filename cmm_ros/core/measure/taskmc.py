"""Task-specific uncertainty of a measurement program: a virtual CMM (ISO 15530-4).

Every characteristic of a program is "measured" by ``N`` simulated machines, each one
a draw of the machine population the configuration publishes (:mod:`.taskpopulation`:
before calibration uniform within the tolerances as the simulator builds machines,
after calibration normal from the calibration's posterior covariance).

Each machine probes the program's nominal points of the program's nominal (perfect)
features: the true tip centres are ``point + tip_radius * normal`` moved along the
search direction by the probe's trigger draw (``probe.trigger_offsets``: the
direction-dependent pretravel, its lobing phase unknown and drawn per machine, and the
trigger repeatability per touch); the machine reads its
legs there (its own geometry: one machine's parameters are common to all its points,
so the points' errors are correlated as on a real machine) with 1 nm white noise per
reading (``noise_sigma``) and picometre quantisation; the points are computed with the
configured geometry and every feature is fitted and every characteristic evaluated
exactly as a measurement is (:func:`cmm_ros.core.measure.evaluation.characteristic_value`),
tip compensation with the probe's effective (qualified) tip radius. The error of a
characteristic on machine m is its value minus its value on the exact points.

Per characteristic: ``u`` (standard deviation of the errors), ``U = 2 u``, the
probabilistically symmetric 95 % coverage interval of the error (2.5 % and 97.5 %
quantiles), the mean error (bias) and, beside them, the first-order result
``u_lin^2 = (S J) Lambda (S J)^T + sum_p S_p (R_p + P_p) S_p^T`` with ``S`` the
characteristic's sensitivity to the tip centres (central differences through the fit),
``J`` the 3 x 15 point Jacobian, ``Lambda`` the covariance of the drawn machines (the
uniform's eps^2 / 3 before calibration), ``R_p`` the reading noise and ``P_p`` the
probe's contact covariance of point p.

Form characteristics (flatness, sphericity, ... = range of the residuals) are not
linear in the errors and are biased by noise: on a perfect feature the measured range
is > 0 and grows with the noise. The orientation characteristics perpendicularity and
parallelism (as angles, >= 0, nominal 0) are folded the same way: a perfectly
perpendicular bore is measured off 90 deg in some direction, always > 0. These
"one-sided" characteristics are reported with their Monte Carlo distribution on the
perfect nominal features: ``bias`` (its mean) is stated, not subtracted; ``U`` is its
95 % quantile and one-sided (the true value lies in ``[value - U, value]`` under the
model, clipped at 0); no first-order value (NaN: the linearisation does not hold at
a fold or a range).

The part's stated form (:mod:`.taskform`, ``form=``): each feature's lobing at a phase
drawn per trial against the sampling pattern and its roughness per point, added to the
two-sided characteristics (the one-sided ones keep their distribution on perfect
features); in the first-order value as the covariance of those deviations.

Machines are processed in batches of ``batch`` (memory: (batch, points, 3) arrays) and
their errors accumulated as they come (:class:`~.taskstats.ErrorAccumulator`: streaming
mean and standard deviation, the quantiles from a reservoir holding every trial up to
``capacity`` = 100 000 and a uniform sample of that size beyond): memory does not grow
with the trial count past ``capacity``.

The pieces live in :mod:`.taskpopulation` (machines), :mod:`.taskbatch` (a batch of
machines measuring the program), :mod:`.taskform` (the stated form),
:mod:`.taskstats` (the accumulator), :mod:`.simrun` (one simulated run, the truth) and
:mod:`.taskcoverage` (the coverage check); their names are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.errormodel import jacobian, random_covariance
from .evaluation import CharacteristicLabel
from .program import CharacteristicSpec, Program
from .simrun import (
    CLEARANCE,
    STREAM_MEASURE,
    SimulatedRun,
    part_of_machine,
    probe_of_machine,
    simulate_run,
    true_values,
)
from .taskbatch import (
    ProgramPoints,
    batch_values,
    cylinder_batch,
    measure_points,
    program_points,
    reference_fits,
    trigger_offsets,
    values_one_by_one,
)
from .taskform import StatedForm, stated_form, stated_forms
from .taskpopulation import (
    AFTER,
    BEFORE,
    K,
    MachinePopulation,
    draw_machines,
    effective_tip_radius,
    population_of,
)
from .taskstats import DEFAULT_CAPACITY, ErrorAccumulator

__all__ = [
    'BEFORE', 'AFTER', 'MachinePopulation', 'population_of', 'draw_machines',
    'effective_tip_radius', 'ProgramPoints', 'program_points', 'batch_values',
    'values_one_by_one', 'cylinder_batch', 'reference_fits', 'trigger_offsets',
    'measure_points', 'StatedForm', 'stated_form', 'stated_forms', 'ErrorAccumulator',
    'DEFAULT_CAPACITY', 'CharacteristicUncertainty', 'TaskMonteCarlo', 'task_monte_carlo',
    'coverage_interval', 'STREAM_MEASURE', 'CLEARANCE', 'SimulatedRun', 'simulate_run',
    'true_values', 'probe_of_machine', 'part_of_machine', 'budget_lines',
]


@dataclass(frozen=True)
class CharacteristicUncertainty(CharacteristicLabel):
    """Task uncertainty of one characteristic (m or rad), after its
    :class:`~.evaluation.CharacteristicLabel`.

    Attributes
    ----------
    u : float
        Standard uncertainty (std of the Monte Carlo errors); one-sided kinds: std of
        their distribution on perfect features.
    U : float
        Expanded uncertainty, k = 2; one-sided kinds: the 95 % quantile of their
        distribution on perfect features.
    interval : (float, float)
        95 % coverage interval of the error (value - true): 2.5 % and 97.5 %
        quantiles; the measurand lies in ``[value - interval[1], value - interval[0]]``.
        Form: (0, the 95 % quantile).
    bias : float
        Mean error (form: mean of the noise-only form; stated, not subtracted).
    u_first_order : float
        ``sqrt((S J) Lambda (S J)^T + sum S (R + P) S^T)``; NaN for form.
    one_sided : bool
        True for form characteristics.
    """

    u: float
    U: float
    interval: tuple[float, float]
    bias: float
    u_first_order: float
    one_sided: bool
    k: float = K

    def summary(self) -> dict[str, Any]:
        return {'name': self.name, 'kind': self.kind, 'unit': self.unit, 'u': self.u,
                'U': self.U, 'k': self.k, 'interval': list(self.interval), 'bias': self.bias,
                'u_first_order': self.u_first_order, 'one_sided': self.one_sided}


@dataclass(frozen=True)
class TaskMonteCarlo:
    """The Monte Carlo of a program over machines.

    Attributes
    ----------
    characteristics : list of CharacteristicUncertainty
    errors : (R, K) float array
        Value minus exact value per machine (form: the form value itself): every
        machine's while ``machines <= capacity`` (R = machines, in draw order), else a
        uniform sample of R = ``capacity`` of them (the reservoir of the quantiles).
    reference : (K,) float array
        The characteristics on the exact points (the nominal values).
    population : MachinePopulation
    machines : int
    noise_sigma : float, m
    refused : (K,) int array
        Machines on which a characteristic could not be evaluated (NaN, left out).
    form_sigma : dict of float by feature name, m
        The per-point form deviation of ``form_rms`` included (empty: none).
    stated_form : tuple of str
        Features whose stated form (``form=``) is included.
    capacity : int
        Rows of the quantiles' reservoir.
    """

    characteristics: list[CharacteristicUncertainty]
    errors: FloatArray
    reference: FloatArray
    population: MachinePopulation
    machines: int
    noise_sigma: float
    refused: np.ndarray
    form_sigma: dict[str, float] = field(default_factory=dict)
    stated_form: tuple[str, ...] = ()
    capacity: int = DEFAULT_CAPACITY

    def by_name(self) -> dict[str, CharacteristicUncertainty]:
        return {c.name: c for c in self.characteristics}

    def summary(self) -> dict[str, Any]:
        return {'population': self.population.label, 'machines': self.machines,
                'noise_sigma': self.noise_sigma, 'k': K,
                'characteristics': [c.summary() for c in self.characteristics],
                'refused': self.refused, 'form_sigma': dict(self.form_sigma),
                'stated_form': list(self.stated_form), 'capacity': self.capacity}


@dataclass(frozen=True)
class _Setup:
    """What every batch of a task Monte Carlo shares."""

    program: Program
    geometry: Any
    population: MachinePopulation
    probe: Any
    points: ProgramPoints
    reference: FloatArray
    cylinders: dict[str, Any]
    r_comp: float
    noise_sigma: float
    stated: StatedForm | None
    two_sided: list[int]
    one_sided: list[int]


def _setup(program: Program, config: Any, probe: Any, population: MachinePopulation | None,
           noise_sigma: float, form: Mapping[str, Any] | None) -> _Setup:
    pop = population if population is not None else population_of(config)
    r_true = float(probe.tip_radius)
    pp = program_points(program, r_true)
    ref = batch_values(program, pp.centres[None], pp.directions, pp.slices, r_true)[0]
    stated = stated_form(program, form, pp.slices) if form else None
    chars = program.characteristics
    return _Setup(program, config.geometry, pop, probe, pp, ref, reference_fits(program, pp),
                  effective_tip_radius(probe), float(noise_sigma), stated,
                  [j for j, c in enumerate(chars) if not c.one_sided],
                  [j for j, c in enumerate(chars) if c.one_sided])


def _batch(st: _Setup, m: int, rng: np.random.Generator, sd: FloatArray | None,
           residual_ms: dict[str, FloatArray]) -> FloatArray:
    """(m, K) errors of m machines (perfect features, or with the form of ``sd`` /
    the stated form on the two-sided characteristics)."""
    pp = st.points
    a, b, o = draw_machines(st.population, m, rng)
    offsets = trigger_offsets(st.probe, pp.directions, m, rng)
    if sd is not None:  # the part's form: more material moves the centre out
        offsets = offsets - rng.standard_normal(offsets.shape) * sd
    noise = (rng.standard_normal((m, *pp.centres.shape)) * st.noise_sigma if st.noise_sigma > 0
             else None)
    delta = st.stated.draw(m, rng) if st.stated is not None else None

    def values(off: FloatArray, got: dict[str, FloatArray] | None) -> FloatArray:
        meas = measure_points(pp.centres, pp.directions, a, b, o, st.geometry, off, noise)
        return batch_values(st.program, meas, pp.directions, pp.slices, st.r_comp,
                            st.cylinders, got) - st.reference

    if delta is None:
        return values(offsets, residual_ms)
    formed = values(offsets - delta, None)
    if st.one_sided:
        formed[:, st.one_sided] = values(offsets, residual_ms)[:, st.one_sided]
    return formed


def _run(st: _Setup, machines: int, batch: int, rng: np.random.Generator,
         capacity: int, sd: FloatArray | None = None
         ) -> tuple[ErrorAccumulator, dict[str, float]]:
    """Every batch through :func:`_batch` into an accumulator; also each feature's mean
    squared residual over the machines (m^2)."""
    acc = ErrorAccumulator(len(st.program.characteristics), capacity, machines)
    ms = {f.name: 0.0 for f in st.program.features}
    for s in range(0, machines, batch):
        got: dict[str, FloatArray] = {}
        acc.add(_batch(st, min(batch, machines - s), rng, sd, got))
        for n, v in got.items():
            ms[n] += float(np.sum(v))
    return acc, {n: v / machines for n, v in ms.items()}


def _check(machines: Any, rng: Any, batch: Any, noise_sigma: float) -> None:
    if not isinstance(rng, np.random.Generator):
        raise ValueError('rng must be a numpy.random.Generator (seeded)')
    if isinstance(machines, bool) or not isinstance(machines, (int, np.integer)) \
            or machines < 10:
        raise ValueError(f'machines must be an integer >= 10, got {machines!r}')
    if not (isinstance(batch, (int, np.integer)) and batch >= 1):
        raise ValueError(f'batch must be an integer >= 1, got {batch!r}')
    if not (math.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f'noise_sigma must be finite and >= 0 m, got {noise_sigma!r}')


def task_monte_carlo(program: Program, config: Any, probe: Any, *, machines: int,
                     rng: np.random.Generator, noise_sigma: float = 1e-9,
                     population: MachinePopulation | None = None, batch: int = 256,
                     first_order: bool = True, form_rms: Mapping[str, float] | None = None,
                     form: Mapping[str, Any] | None = None,
                     capacity: int = DEFAULT_CAPACITY) -> TaskMonteCarlo:
    """Task-specific uncertainty of every characteristic of ``program``.

    Parameters
    ----------
    program : Program
    config : CmmConfig
        The configuration the CMM measures with; its population (:func:`population_of`)
        unless ``population`` is given.
    probe : TouchProbe
        ``tip_radius``, ``trigger_offsets(directions, rng)``,
        ``contact_covariance(directions)``.
    machines : int >= 10
    rng : numpy.random.Generator
    noise_sigma : float, m
        Reading noise per leg reading (1 nm, the simulator's).
    population : MachinePopulation, optional
    batch : int
        Machines per vectorised block (bounds memory: batch x points x 3 floats).
    first_order : bool
        Also the linearised u (costs 6 evaluations per point).
    form_rms : mapping of feature name -> float, m, optional
        The RMS residual each feature was measured with. The part's own form deviation
        (unknown point by point) then enters as an independent normal deviation of each
        point along its normal, of standard deviation
        ``sqrt(form_rms^2 - <residual^2 of a perfect feature>)`` (the latter from a
        first pass of the Monte Carlo: noise and probe alone), for the two-sided
        characteristics (conservative for a lobed form); the one-sided ones keep their
        distribution on perfect features (their bias).
    form : mapping of feature name -> FormError, optional
        The part's stated form (:func:`~.taskform.stated_forms`): its lobing at a phase
        drawn per machine and its roughness per point (:mod:`.taskform`), for the
        two-sided characteristics.
    capacity : int
        Rows kept for the quantiles (:class:`~.taskstats.ErrorAccumulator`).

    Returns
    -------
    TaskMonteCarlo
    """
    _check(machines, rng, batch, noise_sigma)
    machines, batch = int(machines), int(batch)
    st = _setup(program, config, probe, population, noise_sigma, form)
    acc, perfect_ms = _run(st, machines, batch, rng, capacity)
    form_sd: dict[str, float] = {}
    if form_rms:
        names = [f.name for f in program.features]
        unknown = sorted(set(form_rms) - set(names))
        if unknown:
            raise ValueError(f'form_rms for {unknown[0]!r}: the program has no such feature')
        form_sd = {n: math.sqrt(max(float(form_rms[n]) ** 2 - perfect_ms[n], 0.0))
                   for n in form_rms}
        sd = np.concatenate([np.full(st.points.slices[n].stop - st.points.slices[n].start,
                                     form_sd.get(n, 0.0)) for n in names])
        acc = acc.with_columns(st.two_sided, _run(st, machines, batch, rng, capacity, sd)[0])
    lin = (_first_order(st, form_sd) if first_order
           else np.full(len(program.characteristics), math.nan))
    out = [_summarise(ch, acc, j, float(lin[j]))
           for j, ch in enumerate(program.characteristics)]
    refused = machines - acc.count
    return TaskMonteCarlo(out, acc.rows.copy(), st.reference, st.population, machines,
                          float(noise_sigma), refused, form_sd,
                          () if st.stated is None else st.stated.names, int(capacity))


def _summarise(ch: CharacteristicSpec, acc: ErrorAccumulator, j: int, lin: float
               ) -> CharacteristicUncertainty:
    if acc.count[j] < 2:
        nan = math.nan
        return CharacteristicUncertainty(ch.name, ch.kind, ch.unit, nan, nan, (nan, nan), nan,
                                         lin, ch.one_sided)
    u, mean = float(acc.std()[j]), float(acc.mean[j])
    if ch.one_sided:
        q95 = float(acc.quantiles(j, [0.95])[0])
        return CharacteristicUncertainty(ch.name, ch.kind, ch.unit, u, q95, (0.0, q95), mean,
                                         math.nan, True)
    lo, hi = (float(v) for v in acc.quantiles(j, [0.025, 0.975]))
    return CharacteristicUncertainty(ch.name, ch.kind, ch.unit, u, K * u, (lo, hi), mean,
                                     lin, False)


def _first_order(st: _Setup, form_sd: Mapping[str, float] | None = None,
                 step: float = 1e-9) -> FloatArray:
    """(K,) first-order standard uncertainties (NaN for form characteristics)."""
    program, pp, population = st.program, st.points, st.population
    x, d = pp.centres, pp.directions
    n = x.shape[0]
    pert = np.repeat(x[None], 6 * n, axis=0)                          # (6P, P, 3)
    idx = np.arange(n)
    for c in range(3):
        pert[2 * (3 * idx + c), idx, c] += step
        pert[2 * (3 * idx + c) + 1, idx, c] -= step
    vals = batch_values(program, pert, d, pp.slices, st.r_comp, st.cylinders)  # (6P, K)
    sens = (vals[0::2] - vals[1::2]) / (2 * step)                     # (3P, K)
    s = sens.T.reshape(-1, n, 3)                                      # (K, P, 3)
    jac = jacobian(x, population.geometry)                            # (P, 3, 15)
    g = np.einsum('knc,ncp->kp', s, jac)
    lam = population.parameter_covariance
    var = np.einsum('kp,pq,kq->k', g, lam, g)
    rand = random_covariance(x, population.geometry, st.noise_sigma, 1)  # (P, 3, 3)
    probe_cov = np.asarray(st.probe.contact_covariance(d), dtype=float)  # (P, 3, 3)
    for name, sd in (form_sd or {}).items():
        sl = pp.slices[name]
        probe_cov[sl] += sd ** 2 * d[sl, :, None] * d[sl, None, :]
    var = var + np.einsum('kna,nab,knb->k', s, rand + probe_cov, s)
    if st.stated is not None:  # the stated form along the search directions
        basis, sigma2 = st.stated.variance_terms()
        sd_ = np.einsum('knc,nc->kn', s, d)                            # (K, P)
        var = var + 0.5 * ((sd_ @ basis.T) ** 2).sum(axis=1) + (sd_ ** 2) @ sigma2
    out = np.sqrt(np.clip(var, 0.0, None))
    for k, ch in enumerate(program.characteristics):
        if ch.one_sided:
            out[k] = math.nan
    return out


def coverage_interval(value: float, unc: CharacteristicUncertainty) -> tuple[float, float]:
    """The 95 % interval of the measurand given a measured ``value`` (m or rad)."""
    if unc.one_sided:
        return (max(value - unc.U, 0.0), value)
    return (value - unc.interval[1], value - unc.interval[0])


def budget_lines(task: TaskMonteCarlo) -> list[str]:
    """What the stated U contains, one named line per contribution with its assumption."""
    pop = task.population
    machine = ('machine geometry: 15 parameters '
               + ('uniform within +-eps of the configured geometry'
                  if pop.covariance is None else 'normal, the calibration\'s posterior')
               + ', common to all points of a machine')
    lines = [machine,
             'probe: pretravel lobing at an unknown phase (drawn per machine), trigger '
             'repeatability per touch; its mean absorbed by the qualified tip radius',
             f'readings: {task.noise_sigma:g} m white noise per leg reading, 1 pm '
             'quantisation']
    if task.stated_form:
        lines.append('stated part form of ' + ', '.join(task.stated_form) + ': lobing at a '
                     'phase drawn per machine against the sampling pattern, roughness '
                     'independent per point (two-sided characteristics)')
    if task.form_sigma:
        lines.append('measured part form of ' + ', '.join(sorted(task.form_sigma)) + ': '
                     'independent normal per point (conservative)')
    return lines
