"""``cmm bench --suite measure``: least-squares feature fit throughput.

For the vectorised fits (sphere, plane, circle, line, point) one batched call on
``(--fit-batch, --fit-points, 3)`` tip-centre points is compared with a Python loop of
single fits of the same function on ``--fit-baseline`` of them, timed in the same run
(the loop is what a caller without the batch axis would write). Cylinder and cone are
fitted per sample (scipy ``least_squares``), so only their single-fit rate is given
(on at most 30 fits).
The batched and looped results are checked to agree before anything is timed. Times
are medians of ``--repeats`` runs; nothing here asserts a speed.

``taskmc``: the task Monte Carlo of the shipped test part's program (51 points, 7
characteristics) on ``--tmc-machines`` machines (``taskmc.task_monte_carlo``: batched
fits) against the same machines' points evaluated one machine at a time with the single
fits (``taskbatch.values_one_by_one``, what a loop over machines would do) on
``--tmc-baseline`` of them; both checked to agree (1e-12) before timing; machines/s and
points/s (machines x points).

``live``: a program of ``--live-points`` points (the shipped test part's five features,
its point counts scaled) measured once on the live ROS stack in one process
(``session.measure.run_live``: driver with the workpiece, guard, kinematics; probe
speed 10 mm/s, 500 Hz, as ``cmm demo``) against the baseline of the same program on
the core alone (``--simulate``: ``simrun.simulate_run``, the same virtual machine and
probe), timed in the same run; the ratio is live wall time over core time. The live
run moves in real time, so its time is mostly the machine's motion. ROS: the caller's
``ROS_DOMAIN_ID``, loopback only. ``--live-points 0`` skips it.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from ..core.measure import features as F
from . import NumberOption, median_time

SUITE_NAME = 'measure'
#: --fit-batch (fits per batched call), --fit-points (points per fit), --fit-baseline.
OPTIONS = (NumberOption('--fit-batch', int, 10_000, 2, help='fits per batched call'),
           NumberOption('--fit-points', int, 25, 6, 10_000, help='points per fit'),
           NumberOption('--fit-baseline', int, 300, 2,
                        help='fits timed in the single-fit loop baseline'),
           NumberOption('--live-points', int, 100, 0, 2000,
                        help='points of the program measured live (0: skip)'),
           NumberOption('--tmc-machines', int, 2000, 10,
                        help='machines of the timed task Monte Carlo'),
           NumberOption('--tmc-baseline', int, 20, 1,
                        help='machines of its one-by-one baseline'))
TIP = 2.5e-4
NOISE = 1e-6   # m, on every tip centre
#: cylinder and cone (~10 ms a fit): at most this many in the loop.
_SLOW_LOOP = 30


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('measure suite')
    for option in OPTIONS:
        option.add(g)


def _data(kind: str, batch: int, n: int, rng: np.random.Generator
          ) -> tuple[np.ndarray, np.ndarray]:
    """(batch, n, 3) noisy tip centres of one nominal feature and its (n, 3) directions."""
    centre = np.array([0.002, -0.003, 0.41])
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(n)])
    if kind == 'sphere':
        u = rng.normal(size=(n, 3))
        u[:, 2] = -np.abs(u[:, 2])
        u /= np.linalg.norm(u, axis=1)[:, None]
        pts, dirs = centre + (1e-3 + TIP) * u, -u
    elif kind in ('plane', 'point'):
        uv = rng.uniform(-2e-3, 2e-3, (n, 2))
        pts = centre + np.column_stack([uv, np.full(n, -TIP)])
        dirs = np.tile([0.0, 0.0, 1.0], (n, 1))
    elif kind == 'line':
        x = np.linspace(-2e-3, 2e-3, n)
        pts = centre + np.column_stack([x, np.full(n, -TIP), np.zeros(n)])
        dirs = np.tile([0.0, 1.0, 0.0], (n, 1))
    elif kind == 'circle':
        pts, dirs = centre + (1e-3 - TIP) * ring, ring
    elif kind == 'cylinder':
        h = np.linspace(-2e-3, 2e-3, n)[rng.permutation(n)]
        pts = centre + (1e-3 - TIP) * ring + h[:, None] * [0.0, 0.0, 1.0]
        dirs = ring
    else:   # cone, half angle 0.3 rad, a countersink
        h = np.linspace(-1e-3, 1e-3, n)[rng.permutation(n)]
        normal = -(np.cos(0.3) * ring - np.sin(0.3) * np.array([0.0, 0.0, 1.0]))
        surface = centre + (1e-3 + h * np.tan(0.3))[:, None] * ring + h[:, None] * [0, 0, 1.0]
        pts, dirs = surface + TIP * normal, -normal
    return pts + rng.normal(scale=NOISE, size=(batch, n, 3)), dirs


_FITS: dict[str, Callable[..., Any]] = {
    'sphere': F.fit_sphere, 'plane': F.fit_plane, 'circle': F.fit_circle,
    'line': F.fit_line, 'point': F.fit_point, 'cylinder': F.fit_cylinder,
    'cone': F.fit_cone}
_FIELDS = {'sphere': ('centre', 'radius'), 'plane': ('point', 'normal'),
           'circle': ('centre', 'radius'), 'line': ('point', 'direction'),
           'point': ('position',)}


def _loop(fit: Callable[..., Any], pts: np.ndarray, dirs: np.ndarray) -> list[Any]:
    return [fit(p, TIP, dirs) for p in pts]


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the suite, print one line per fit, return the figures (fits/s, points/s)."""
    nbatch, npts, nbase, nlive, ntmc, ntmc_base = (option.value(args) for option in OPTIONS)
    repeats = int(getattr(args, 'repeats', 5))
    quiet = bool(getattr(args, 'json', False))
    rng = np.random.default_rng(0)
    results: dict[str, Any] = {'suite': SUITE_NAME, 'batch': nbatch, 'points': npts,
                               'baseline_fits': nbase, 'repeats': repeats}
    for kind, fit in _FITS.items():
        pts, dirs = _data(kind, max(nbatch, nbase), npts, rng)
        nloop = nbase if kind in _FIELDS else min(nbase, _SLOW_LOOP)
        base_pts = pts[:nloop]
        t_base = median_time(partial(_loop, fit, base_pts, dirs), max(1, repeats // 2))
        base_rate = nloop / t_base
        entry: dict[str, Any] = {'loop_fits_per_s': base_rate,
                                 'loop_points_per_s': base_rate * npts}
        line = (f'{kind:9s} {npts:>5d} points  loop {base_rate:10.4g} fits/s '
                f'{base_rate * npts:10.4g} points/s')
        if kind in _FIELDS:
            batch_pts = pts[:nbatch]
            check = fit(base_pts[:20], TIP, dirs)
            for i, single in enumerate(_loop(fit, base_pts[:20], dirs)):
                for name in _FIELDS[kind]:
                    np.testing.assert_allclose(np.asarray(getattr(check, name))[i],
                                               getattr(single, name), rtol=1e-12, atol=1e-15)
            t_batch = median_time(partial(fit, batch_pts, TIP, dirs), repeats)
            rate = nbatch / t_batch
            entry.update(batch_seconds=t_batch, batch_fits_per_s=rate,
                         batch_points_per_s=rate * npts, ratio=rate / base_rate)
            line += (f'   batch {nbatch:>7d} in {t_batch * 1e3:8.1f} ms {rate:10.4g} fits/s '
                     f'{rate * npts:10.4g} points/s   ratio {rate / base_rate:7.1f}x')
        results[kind] = entry
        if not quiet:
            print(line)
    results['taskmc'] = taskmc_case(int(ntmc), int(ntmc_base), repeats, quiet)
    if nlive:
        results['live'] = live_case(int(nlive), quiet)
    return results


def taskmc_case(machines: int, baseline: int, repeats: int, quiet: bool = False
                ) -> dict[str, Any]:
    """The test part's task Monte Carlo, batched against one machine at a time."""
    from ..core.measure.probe import TouchProbe
    from ..core.measure.taskbatch import (
        batch_values,
        measure_points,
        program_points,
        reference_fits,
        trigger_offsets,
        values_one_by_one,
    )
    from ..core.measure.taskmc import task_monte_carlo
    from ..core.measure.taskpopulation import draw_machines, population_of
    from ..core.model.config import CmmConfig
    prog, cfg, probe = scaled_program(51), CmmConfig(), TouchProbe()
    pp = program_points(prog, probe.tip_radius)
    refs = reference_fits(prog, pp)
    r_comp = float(probe.effective_tip_radius)

    def one_by_one() -> Any:
        rng = np.random.default_rng(1)
        a, b, o = draw_machines(population_of(cfg), baseline, rng)
        off = trigger_offsets(probe, pp.directions, baseline, rng)
        meas = measure_points(pp.centres, pp.directions, a, b, o, cfg.geometry, off, None)
        return meas, values_one_by_one(prog, meas, pp.directions, pp.slices, r_comp)

    meas, slow = one_by_one()
    np.testing.assert_allclose(batch_values(prog, meas, pp.directions, pp.slices, r_comp,
                                            refs), slow, rtol=0, atol=1e-12)
    t_base = median_time(one_by_one, max(1, repeats // 2))
    t_mc = median_time(lambda: task_monte_carlo(prog, cfg, probe, machines=machines,
                                                rng=np.random.default_rng(0),
                                                first_order=False), max(1, repeats // 2))
    n, k = prog.n_points, len(prog.characteristics)
    rate, base = machines / t_mc, baseline / t_base
    if not quiet:
        print(f'taskmc    {n:>5d} points  {k} characteristics  one by one {base:8.4g} '
              f'machines/s {base * n:10.4g} points/s   batched {machines:>6d} in '
              f'{t_mc:6.2f} s {rate:8.4g} machines/s {rate * n:10.4g} points/s   ratio '
              f'{rate / base:7.1f}x')
    return {'points': n, 'characteristics': k, 'machines': machines,
            'seconds': t_mc, 'machines_per_s': rate, 'points_per_s': rate * n,
            'baseline_machines': baseline, 'baseline_machines_per_s': base,
            'ratio': rate / base}


#: Probe speed (m/s) and sample rate (Hz) of the live case (those of ``cmm demo``).
LIVE_SPEED, LIVE_RATE = 0.01, 500.0


def scaled_program(points: int) -> Any:
    """The shipped test part's program with its point counts scaled to ``points`` in all
    (each feature at least its kind's minimum)."""
    import dataclasses

    from .._share import config_dir
    from ..core.measure.program import load_program
    prog = load_program(config_dir('programs') / 'programs' / 'test_part.yaml')
    total = prog.n_points
    counts = [max(f.min_points, round(points * f.points / total)) for f in prog.features]
    counts[-1] = max(prog.features[-1].min_points, counts[-1] + points - sum(counts))
    feats = tuple(dataclasses.replace(f, points=n) for f, n in zip(prog.features, counts,
                                                                     strict=True))
    return dataclasses.replace(prog, features=feats)


def live_case(points: int, quiet: bool = False) -> dict[str, Any]:
    """One program of ``points`` points live (ROS) and on the core; wall times, ratio."""
    import time

    from .._share import config_dir
    from ..core.measure.probe import TouchProbe
    from ..core.measure.simrun import STREAM_MEASURE, simulate_run
    from ..core.measure.workpiece import load_workpiece
    from ..core.model.config import CmmConfig
    from ..session.measure import run_live
    prog = scaled_program(points)
    wp_path = config_dir('workpieces') / 'workpieces' / 'test_part.yaml'
    cfg = CmmConfig()
    res = run_live(prog, wp_path, cfg, 0, None, probe={'speed': LIVE_SPEED},
                   rate_hz=LIVE_RATE, log=lambda _msg: None)
    t0 = time.perf_counter()
    run = simulate_run(prog, load_workpiece(wp_path), res.true_geometry, cfg.geometry,
                       TouchProbe(speed=LIVE_SPEED), np.random.default_rng([0, STREAM_MEASURE]))
    t_core = time.perf_counter() - t0
    n = prog.n_points
    core_found = sum(int(np.isfinite(c.centres).all(axis=1).sum()) for c in run.contacts.values())
    out = {'points': n, 'contacts': int(res.counts['contact']), 'live_seconds': res.elapsed,
           'live_points_per_s': n / res.elapsed, 'core_seconds': t_core,
           'core_points_per_s': n / t_core, 'core_contacts': core_found,
           'ratio': res.elapsed / t_core}
    if not quiet:
        print(f'live      {n:>5d} points  {res.counts["contact"]} contacts in '
              f'{res.elapsed:6.1f} s {n / res.elapsed:8.3g} points/s   core (--simulate) '
              f'{t_core:6.2f} s {n / t_core:8.3g} points/s   ratio live/core '
              f'{res.elapsed / t_core:7.1f}x')
    return out
