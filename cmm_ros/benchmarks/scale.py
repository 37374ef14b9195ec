"""``cmm bench --suite scale``: how time and peak memory grow with the work.

Three commands, each run as its own process (as a user runs it) at several sizes:

- **calibration**: ``cmm calibrate --simulate --artifact PLATE`` with an n x n ball
  plate (80 mm square, 50 nm certificate, 5 placements: 5 n^2 probings), written to a
  temporary artifact file (:func:`plate_file`);
- **calibration from a bag**: ``cmm calibrate BAG --plan PLAN`` of a recorded session
  probing such a plate (:func:`write_calibration_bag`: ``/joint_states`` and the
  session's per-target record, no ROS);
- **reprocess**: ``cmm reprocess BAG`` of a synthetic session bag of N samples at
  1 kHz (``/joint_states``, ``/probe/point``, ``/probe/pose``: what
  :func:`cmm_ros.bag.synthetic.write_synthetic_session` writes, here written block by
  block so that bags of any size can be made, :func:`write_scan_bag`);
- **Monte Carlo in bounded memory**: ``cmm uncertainty --ndig 3 --max-trials T`` (the
  adaptive run stops at the cap: exactly T trials; its exit status 1, "not
  converged", is expected) and ``cmm coverage --machines N --calibrations 0``: peak
  memory flat in T and N (:func:`run_montecarlo`).

Each figure is the median over ``--repeats`` runs of the wall time from process start
to exit, of the child's CPU time (user + system: what a shared, loaded machine changes
least) and of the child's peak resident set size (``ru_maxrss`` from ``os.wait4``, the
figure ``/usr/bin/time -v`` prints as "Maximum resident set size"). For reprocess the
command's own ``elapsed_s`` (reading, computing, comparing, without the interpreter
start) gives the throughput. Nothing here asserts a speed.

Default sizes run in about a minute on two quiet cores (``--repeats 3``); the big ones
are options: ``--scale-plates 28,45 --scale-cal-bags 28 --scale-bag-samples 6000000``.
A bag is deleted when its measurement is done (``--scale-dir`` says where they are
written; watch the free disk: ~154 bytes per sample).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np

SUITE_NAME = 'scale'
#: Default of --scale-plates (n of the n x n plates).
PLATES = '5,10,20'
#: Default of --scale-bag-samples.
BAG_SAMPLES = '10000,30000,100000'
#: Default of --scale-cal-bags (n of the n x n plates probed in a recorded session).
CAL_BAGS = '5,10'
#: Samples generated and written per block by :func:`write_scan_bag`.
BLOCK = 50_000
#: Default of --scale-mc-trials (trials of cmm uncertainty --ndig 3 --max-trials T).
MC_TRIALS = '200000,1600000'
#: Default of --scale-coverage-machines (cmm coverage --machines N --calibrations 0).
COVERAGE_MACHINES = '2000,16000'
_CLI = 'import sys; from cmm_ros.cli import main; sys.exit(main(sys.argv[1:]))'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('scale suite')
    g.add_argument('--scale-plates', default=PLATES, metavar='N,N,...',
                   help=f'ball plates n x n for cmm calibrate --simulate (default {PLATES}; '
                        '2 to 200 each; empty: none)')
    g.add_argument('--scale-bag-samples', default=BAG_SAMPLES, metavar='N,N,...',
                   help=f'bag sizes in samples for cmm reprocess (default {BAG_SAMPLES}; '
                        '100 to 50000000 each; empty: none)')
    g.add_argument('--scale-cal-bags', default=CAL_BAGS, metavar='N,N,...',
                   help=f'ball plates n x n probed in a synthetic recorded session for cmm '
                        f'calibrate BAG (default {CAL_BAGS}; 2 to 100 each; empty: none)')
    g.add_argument('--scale-mc-trials', default=MC_TRIALS, metavar='T,T,...',
                   help=f'trials of cmm uncertainty --ndig 3 --max-trials T (default '
                        f'{MC_TRIALS}; multiples of 10000, 20000 to 10^9; empty: none)')
    g.add_argument('--scale-coverage-machines', default=COVERAGE_MACHINES, metavar='N,N,...',
                   help=f'machines of cmm coverage --machines N --calibrations 0 (default '
                        f'{COVERAGE_MACHINES}; 1 to 10^8; empty: none)')
    g.add_argument('--scale-dir', type=Path, default=None, metavar='DIR',
                   help='where the bags are written (default: a temporary directory)')


def _sizes(text: str, flag: str, low: int, high: int) -> list[int]:
    out = []
    for part in str(text).split(','):
        if not part.strip():
            continue
        try:
            v = int(float(part))
        except ValueError:
            raise ValueError(f'{flag}: {part!r} is not a number') from None
        if not low <= v <= high:
            raise ValueError(f'{flag}: {v} outside [{low}, {high}]')
        out.append(v)
    return out


# ----------------------------------------------------------------------- inputs
def plate_file(n: int, directory: Path) -> Path:
    """An n x n ball plate on an 80 mm square (pitch 80 mm / (n - 1)), u = 50 nm, with
    +-2 um seeded manufacturing deviations, as an artifact file in ``directory``."""
    from ..core.calibration.artifact import ball_plate
    pitch = 0.080 / (n - 1)
    art = ball_plate(n, n, pitch, uncertainty=50e-9, manufacturing=min(2e-6, 0.05 * pitch),
                     rng=np.random.default_rng(2024))
    path = directory / f'plate_{n}x{n}.yaml'
    path.write_text(art.to_yaml())
    return path


def write_scan_bag(path: str | os.PathLike[str], n: int, *, rate_hz: float = 1000.0,
                   seed: int = 0, noise_sigma: float = 2e-9,
                   start_ns: int = 1_700_000_000 * 10**9, latency_ns: int = 200_000,
                   block: int = BLOCK) -> Path:
    """A synthetic session bag of ``n`` samples, generated and written ``block`` at a time.

    :func:`cmm_ros.bag.synthetic.write_synthetic_session` (the zig-zag scan, legs by
    inverse kinematics plus seeded noise, probe topics through ``recompute``, session
    record) with the noise of a real session, in memory bounded by ``block`` whatever ``n``.
    """
    from ..bag.synthetic import write_synthetic_session
    return write_synthetic_session(path, n=n, rate_hz=rate_hz, seed=seed,
                                   noise_sigma=noise_sigma, start_ns=start_ns,
                                   latency_ns=latency_ns, block=block)


def write_calibration_bag(path: str | os.PathLike[str], artifact_file: Path, *,
                          seed: int = 0, move: int = 20, dwell: int = 50,
                          noise_sigma: float = 1e-9, rate_hz: float = 1000.0,
                          start_ns: int = 1_700_000_000 * 10**9) -> tuple[Path, Path]:
    """A recorded calibration session without ROS: ``/joint_states`` and the session's
    per-target record, for ``cmm calibrate BAG --plan PLAN``.

    The artifact in the 5 placements of the seeded virtual set-up (``cmm
    calibration-plan``), the legs of the seeded virtual machine at each physical sphere
    centre: ``move`` samples of linear travel from the previous target, then ``dwell``
    samples at the target with ``noise_sigma`` noise, at ``rate_hz``; every target
    ``accepted`` with its dwell window. Returns the bag and the plan file written beside
    it.
    """
    from ..bag.writer import BagWriter
    from ..core.calibration.artifact import load_artifact, make_plan, standard_plate_poses
    from ..core.calibration.probing_data import virtual_machine, virtual_setup
    from ..core.model.config_file import load_config
    from ..core.model.kinematics import inverse
    from ..session.plan import Target
    from ..session.report import RESULTS_METADATA_NAME, TargetResult, results_record
    from ..wire import cdr

    art = load_artifact(artifact_file)
    cfg = load_config(None)
    true = virtual_machine(cfg.geometry, cfg.tolerances, seed)
    poses, centres = virtual_setup(art, standard_plate_poses(), seed)
    plan = make_plan(art, poses, dwell=dwell / rate_hz, true_centres=centres,
                     name=f'{art.name}_bench', artifact_file=str(artifact_file))
    plan_path = Path(path).with_suffix('.plan.yaml')
    plan_path.write_text(plan.to_yaml())
    rng = np.random.default_rng([seed, 7])
    goals = inverse(plan.points, true)
    per = move + dwell
    rows = []
    with BagWriter(path) as w:
        w.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        pos = goals[0]
        for k in range(0, goals.shape[0], 500):          # 500 targets per block
            g = goals[k:k + 500]
            prev = np.vstack([pos[None, :], g[:-1]])
            f = np.r_[np.linspace(0.0, 1.0, move), np.ones(dwell)][None, :, None]
            legs = (prev[:, None, :] + f * (g - prev)[:, None, :]).reshape(-1, 3)
            legs = legs + rng.standard_normal(legs.shape) * noise_sigma
            i0 = k * per
            stamps = start_ns + np.round((i0 + np.arange(legs.shape[0])) * 1e9 / rate_hz
                                         ).astype(np.int64)
            js = cdr.encode_joint_state(stamps, ['leg_1', 'leg_2', 'leg_3'], legs,
                                        np.zeros_like(legs))
            for st, d in zip(stamps.tolist(), js, strict=True):
                w.write('/joint_states', d, st + 200_000, st)
            st2 = stamps.reshape(-1, per)
            for j in range(g.shape[0]):
                t = k + j
                rows.append(TargetResult(
                    Target(f'pose{plan.pose_index[t]}/sphere{plan.sphere_index[t]:02d}',
                           tuple(plan.points[t]), dwell / rate_hz), 'accepted',
                    points=np.zeros((dwell, 3)),
                    window_ns=(int(st2[j, move]), int(st2[j, -1]))))
            pos = g[-1]
        w.add_metadata(RESULTS_METADATA_NAME, results_record(rows))
    return Path(path), plan_path


# ------------------------------------------------------------------ measuring
def run_measured(argv: list[str], ok: tuple[int, ...] = (0,)) -> dict[str, Any]:
    """Run ``cmm ARGV`` as a child process: wall time (s), peak RSS (bytes), stdout.

    The child is reaped with ``os.wait4``, whose ``ru_maxrss`` is that child's own peak.
    An exit status outside ``ok`` raises.
    """
    with tempfile.TemporaryFile() as fout, tempfile.TemporaryFile() as ferr:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, '-c', _CLI, *argv], stdout=fout,
                                stderr=ferr)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        fout.seek(0)
        ferr.seek(0)
        out, err = fout.read(), ferr.read()
    if proc.returncode not in ok:
        raise RuntimeError(f'cmm {" ".join(argv)} exited {proc.returncode}: '
                           f'{err.decode(errors="replace").strip()[-500:]}')
    return {'wall_s': wall, 'cpu_s': float(usage.ru_utime + usage.ru_stime),
            'peak_rss_bytes': int(usage.ru_maxrss) * 1024, 'stdout': out}


def _measure(argv: list[str], repeats: int, ok: tuple[int, ...] = (0,)) -> dict[str, Any]:
    runs = [run_measured(argv, ok) for _ in range(max(1, repeats))]
    return {'wall_s': statistics.median(r['wall_s'] for r in runs),
            'cpu_s': statistics.median(r['cpu_s'] for r in runs),
            'peak_rss_bytes': int(statistics.median(r['peak_rss_bytes'] for r in runs)),
            'runs': len(runs), 'all_wall_s': [r['wall_s'] for r in runs],
            'all_peak_rss_bytes': [r['peak_rss_bytes'] for r in runs],
            'stdout': [r['stdout'] for r in runs]}


def _measure_files(files: tuple[Path, ...], argv: list[str], repeats: int
                   ) -> tuple[dict[str, Any], int]:
    """:func:`_measure` of ``cmm ARGV`` on files written for it (a bag first, its plan):
    the figures and the bag's size, bytes; the files are deleted after, whatever happens."""
    size = files[0].stat().st_size
    try:
        return _measure(argv, repeats), size
    finally:
        for path in files:
            path.unlink()


def _mb(b: float) -> float:
    return b / 1e6


#: A column of a printed table: title, width, format spec, its value in a row.
_Column = tuple[str, int, str, Callable[[dict[str, Any]], Any]]
_Table = tuple[_Column, ...]

#: The figures of every row: median wall time, CPU time, peak RSS.
_FIGURES: _Table = (('time s', 8, '.2f', itemgetter('wall_s')),
                    ('CPU s', 7, '.2f', itemgetter('cpu_s')),
                    ('peak RSS MB', 12, '.0f', lambda row: _mb(row['peak_rss_bytes'])))
_BAG_MB: _Column = ('bag MB', 8, '.1f', lambda row: _mb(row['bag_bytes']))
_PLATE: _Column = ('plate', 9, '', itemgetter('plate'))
#: The printed tables of the suite's parts.
_CALIBRATION: _Table = (_PLATE, ('probings', 9, '', itemgetter('probings')), *_FIGURES)
_CALIBRATION_BAG: _Table = (_PLATE, ('targets', 9, '', itemgetter('targets')), _BAG_MB,
                            *_FIGURES)
_REPROCESS: _Table = (('samples', 10, '', itemgetter('samples')), _BAG_MB, *_FIGURES,
                      ('samples/s', 11, '.0f', itemgetter('samples_per_s')))
_UNCERTAINTY: _Table = (('trials', 11, '', itemgetter('trials')), *_FIGURES,
                        ('us/trial', 9, '.2f', lambda row: 1e6 * row['cpu_s'] / row['trials']))
_COVERAGE: _Table = (('machines', 11, '', itemgetter('machines')), *_FIGURES)


def _heading(say: Any, sizes: list[int], title: str, columns: _Table) -> None:
    """The title of a part and its columns' titles (right-aligned), if it measures a size."""
    if sizes:
        say(title)
        say('  ' + ' '.join(f'{name:>{width}}' for name, width, _, _ in columns))


def _line(columns: _Table, row: dict[str, Any]) -> str:
    """One row of a table: each column's value in its format, right-aligned."""
    return '  ' + ' '.join(format(value(row), f'>{width}{spec}')
                           for _, width, spec, value in columns)


def run(args: argparse.Namespace) -> dict[str, Any]:
    plates = _sizes(getattr(args, 'scale_plates', PLATES), '--scale-plates', 2, 200)
    bags = _sizes(getattr(args, 'scale_bag_samples', BAG_SAMPLES), '--scale-bag-samples',
                  100, 50_000_000)
    cal_bags = _sizes(getattr(args, 'scale_cal_bags', CAL_BAGS), '--scale-cal-bags', 2, 100)
    mc_sizes = _montecarlo_sizes(args)
    repeats = int(getattr(args, 'repeats', 3))
    say = print if not getattr(args, 'json', False) else (lambda *a, **k: None)
    out: dict[str, Any] = {'calibration': [], 'calibration_bag': [], 'reprocess': [],
                           'repeats': repeats,
                           'load_average': list(os.getloadavg())}
    say(f'scale suite: medians of {repeats} runs, each its own process; load average '
        f'{os.getloadavg()[0]:.2f}')
    base = getattr(args, 'scale_dir', None)
    if base is not None:
        Path(base).mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix='cmm_scale_', dir=base) as tmp:
        d = Path(tmp)
        _heading(say, plates, 'cmm calibrate --simulate --artifact PLATE (n x n plate, 5 '
                 'placements)', _CALIBRATION)
        for n in plates:
            plate = plate_file(n, d)
            m = _measure(['calibrate', '--simulate', '--seed', '0', '--artifact', str(plate)],
                         repeats)
            row = {'plate': f'{n}x{n}', 'n': n, 'probings': 5 * n * n, **_figures(m)}
            out['calibration'].append(row)
            say(_line(_CALIBRATION, row))
        _heading(say, cal_bags, 'cmm calibrate BAG --plan PLAN (recorded session: 20 samples '
                 'travel + 50 dwell per target at 1 kHz)', _CALIBRATION_BAG)
        for n in cal_bags:
            plate = plate_file(n, d)
            bag, plan = write_calibration_bag(d / f'session_{n}.mcap', plate)
            m, size = _measure_files((bag, plan), ['calibrate', str(bag), '--artifact',
                                                   str(plate), '--plan', str(plan)], repeats)
            row = {'plate': f'{n}x{n}', 'n': n, 'targets': 5 * n * n, 'bag_bytes': size,
                   **_figures(m)}
            out['calibration_bag'].append(row)
            say(_line(_CALIBRATION_BAG, row))
        _heading(say, bags, 'cmm reprocess BAG (synthetic 1 kHz session: joint_states, '
                 'probe/point, probe/pose)', _REPROCESS)
        for n in bags:
            bag = write_scan_bag(d / f'scan_{n}.mcap', n)
            m, size = _measure_files((bag,), ['reprocess', str(bag), '--json'], repeats)
            elapsed = statistics.median(json.loads(s)['elapsed_s'] for s in m['stdout'])
            matched = [json.loads(s)['difference']['n_matched'] for s in m['stdout']]
            row = {'samples': n, 'bag_bytes': size, 'wall_s': m['wall_s'], 'cpu_s': m['cpu_s'],
                   'peak_rss_bytes': m['peak_rss_bytes'], 'reprocess_s': elapsed,
                   'samples_per_s': n / elapsed if elapsed > 0 else float('inf'),
                   'matched': matched[0], 'all_wall_s': m['all_wall_s'],
                   'all_peak_rss_bytes': m['all_peak_rss_bytes']}
            out['reprocess'].append(row)
            say(_line(_REPROCESS, row))
    out.update(run_montecarlo(*mc_sizes, repeats, say))
    return out


def _montecarlo_sizes(args: argparse.Namespace) -> tuple[list[int], list[int]]:
    """(trials, machines) of :func:`run_montecarlo`; a caller without the options (a
    programmatic ``run``) measures none."""
    trials = _sizes(getattr(args, 'scale_mc_trials', ''), '--scale-mc-trials', 20_000,
                    10**9)
    bad = [t for t in trials if t % 10_000]
    if bad:
        raise ValueError(f'--scale-mc-trials: {bad[0]} is not a multiple of the batch 10000')
    machines = _sizes(getattr(args, 'scale_coverage_machines', ''),
                      '--scale-coverage-machines', 1, 10**8)
    return trials, machines


def _figures(m: dict[str, Any]) -> dict[str, Any]:
    """The figures of a :func:`_measure` result that a row reports."""
    keys = ('wall_s', 'cpu_s', 'peak_rss_bytes', 'all_wall_s', 'all_peak_rss_bytes')
    return {k: m[k] for k in keys}


def run_montecarlo(trials: list[int], machines: list[int], repeats: int,
                   say: Any = print) -> dict[str, Any]:
    """Time and peak RSS of ``cmm uncertainty`` at T trials and ``cmm coverage`` at N
    machines, each its own process (medians of ``repeats``): both flat in memory."""
    out: dict[str, Any] = {'uncertainty': [], 'coverage': []}
    _heading(say, trials, 'cmm uncertainty --ndig 3 --max-trials T (adaptive Monte Carlo '
             'stopped at T)', _UNCERTAINTY)
    for t in trials:
        m = _measure(['uncertainty', '--ndig', '3', '--max-trials', str(t), '--json'],
                     repeats, ok=(0, 1))
        done = json.loads(m['stdout'][0])['monte_carlo']['trials']
        out['uncertainty'].append({'trials': done, **_figures(m)})
        say(_line(_UNCERTAINTY, out['uncertainty'][-1]))
    _heading(say, machines, 'cmm coverage --machines N --calibrations 0 (N virtual machines '
             'at 15 points)', _COVERAGE)
    for n in machines:
        m = _measure(['coverage', '--machines', str(n), '--calibrations', '0', '--json'],
                     repeats)
        out['coverage'].append({'machines': n, **_figures(m),
                                'pooled': json.loads(m['stdout'][0])['before']['pooled']})
        say(_line(_COVERAGE, out['coverage'][-1]))
    return out
