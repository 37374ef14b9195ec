"""``cmm session``: the main job, the whole stack in one process with a scripted scan."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from ._common import CliError, add_command, add_simulation_arguments, config_from_args, emit


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub, 'session', _session, json_help='machine-readable summary, SI units',
        help='run the stack in one process on a scripted scan (the main job)')
    p.add_argument('--plan', type=Path, metavar='FILE',
                   help='YAML list of targets: {point: [x, y, z] (m), dwell: s, name, expect}')
    add_simulation_arguments(p, seed='simulator seed (interferometer noise; the machine too '
                                      'unless --machine-seed is given)')
    p.add_argument('--machine-seed', type=int, metavar='S',
                   help='the virtual machine: draw_true_geometry(nominal, tolerances, '
                        'default_rng(S)), exactly as interferometer_node and cmm calibrate '
                        '--simulate --seed S draw it (default: --seed). The nominal is the '
                        'uncalibrated one recorded in FILE.covariance.yaml when --config is a '
                        'calibrated parameters file, so the same machine is measured with the '
                        'calibrated parameters')
    p.add_argument('--dwell', type=float, default=0.5,
                   help='default dwell per target, s (default 0.5)')
    p.add_argument('--rate', type=float, default=1000.0,
                   help='interferometer rate, Hz (default 1000; zero loss with the events '
                        'executor, docs/performance.md)')
    p.add_argument('--executor', choices=('events', 'single'), default='events',
                   help="executor of the stack: rclpy's EventsExecutor (default; the "
                        'recorder then spins in its own thread) or SingleThreadedExecutor')
    p.add_argument('--speed', type=float, default=0.05, help='platform speed, m/s')
    p.add_argument('--sigma-max', type=float,
                   help='guard limit on the largest principal standard deviation, m (default '
                        '1.75e-6, the guard node\'s: the rectangular convention\'s envelope core; '
                        '1e-6 with --k, the source convention)')
    p.add_argument('--time-limit', type=float,
                   help='bound of the whole run, s (default: 10 x the plan\'s time on an idle '
                        'machine + 15 s per target + 60 s, a safety bound: a loaded machine makes '
                        'the session slower, and it says how long it waited and why)')
    p.add_argument('--plot', type=Path, default=Path('out/session.png'), metavar='FILE.png',
                   help='figure (default out/session.png)')
    p.add_argument('--no-plot', action='store_true', help='do not write the figure')
    p.add_argument('--record', type=Path, metavar='FILE.mcap',
                   help='MCAP output (default bags/session-<time>.mcap when the recorder '
                        'is available)')
    p.add_argument('--no-record', action='store_true', help='do not record')


def _session(args: argparse.Namespace) -> int:
    """Interferometer, kinematics and workspace guard nodes on one executor in an isolated context;
    a scan of the 100 mm work envelope (or --plan FILE) with targets the guard must refuse; a
    summary and a plot.
    """
    from ..session import default_plan, load_plan, plot_session, run_session, summary_text

    if not (0.0 < args.dwell <= 60.0):
        raise CliError(f'--dwell must be in (0, 60] s, got {args.dwell!r}')
    if not (1.0 <= args.rate <= 10000.0):
        raise CliError(f'--rate must be in [1, 10000] Hz, got {args.rate!r}')
    if args.time_limit is not None and not (0.0 < args.time_limit <= 3600.0):
        raise CliError(f'--time-limit must be in (0, 3600] s, got {args.time_limit!r}')
    cfg = config_from_args(args, live=True)
    true, machine_text = session_machine(args, cfg)
    sigma_max = args.sigma_max
    if sigma_max is None:
        sigma_max = 1e-6 if (cfg.convention == 'normal' and cfg.covariance is None) else 1.75e-6
    plan = load_plan(args.plan, args.dwell) if args.plan else default_plan(args.dwell)
    record = None
    if not args.no_record:
        record = args.record or Path('bags') / time.strftime('session-%Y%m%d-%H%M%S.mcap')
    log = (lambda s: None) if args.json else print
    result = run_session(plan, cfg, seed=args.seed, rate_hz=args.rate, max_speed=args.speed,
                         sigma_max=sigma_max, time_limit=args.time_limit,
                         record=record, log=log, executor=args.executor, true_geometry=true)
    plot = None if args.no_plot else plot_session(result, args.plot)
    text = (f'virtual machine: {machine_text}\n' + summary_text(result)
            + (f'\nplot: {plot}' if plot else ''))
    data = {
        'seed': result.seed, 'rate_hz': result.rate_hz, 'samples': result.samples,
        'wall_time_s': result.wall_time, 'timed_out': result.timed_out,
        'waits': result.waits, 'verdict_counts': result.verdict_counts,
        'refused_samples': result.refused_samples,
        'recorded': result.recorded, 'plot': plot,
        'targets': [{'name': r.target.name, 'point': list(r.target.point),
                     'status': r.status, 'expected': r.target.expect,
                     'verdict': r.verdict, 'request_stamp_ns': r.stamp_ns,
                     'requests': r.requests,
                     'n': len(r.points), 'mean': r.mean, 'error': r.error,
                     'predicted_sigma': r.predicted_sigma,
                     'principal_sigma': r.principal_sigma, 'scatter': r.scatter,
                     'covariance': r.covariance, 'mahalanobis': r.mahalanobis,
                     'inside95': r.inside95 if r.accepted and len(r.points) else None,
                     'guard': r.guard} for r in result.results],
        'machine': machine_text, 'true_geometry': true.to_dict(),
        'published_covariance': cfg.convention_text,
    }
    emit(args, text, data)
    return 0 if all(r.as_expected for r in result.results) and not result.timed_out else 1


def session_machine(args: argparse.Namespace, cfg: Any) -> tuple[Any, str]:
    """The virtual machine of a session: (true geometry, description).

    ``--machine-seed S`` (default ``--seed``) drawn around the uncalibrated nominal: the
    one recorded beside a calibrated ``--config`` (``FILE.covariance.yaml``), else the
    configuration's own geometry and tolerances.
    """
    from ..core.calibration.probing_data import virtual_machine
    from .calibrate import recorded_nominal
    seed = args.seed if args.machine_seed is None else args.machine_seed
    if seed < 0:
        raise CliError(f'--machine-seed must be >= 0, got {seed}')
    nominal = recorded_nominal(getattr(args, 'config', None))
    where = 'the nominal recorded with the calibration' if nominal is not None else \
        f'nominal {cfg.geometry.name}'
    if nominal is None:
        nominal = cfg
    return (virtual_machine(nominal.geometry, nominal.tolerances, seed),
            f'seed {seed}, drawn uniformly within +-eps around {where}')
