"""``cmm coverage``: does the published 95 % region hold the true error?

Over N virtual machines built within tolerance (by default every deviation uniform in
+-eps, as ``interferometer_node`` draws them; ``--distribution`` other build assumptions)
and over M seeded calibrations (``cmm calibrate
--simulate --seed S`` for S = seed .. seed + M - 1), the fraction of true errors
(position the node computes minus true position) inside the 3-D 95 % ellipsoid of the
covariance the node publishes, per point and pooled, with Clopper-Pearson intervals.
Core: :mod:`cmm_ros.core.uncertainty.coverage`.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from ..core.model.kinematics_model import KinematicsModel
from ..core.uncertainty.coverage import (
    BUILD_DISTRIBUTIONS,
    ENVELOPE_POINT_NAMES,
    K95_3D,
    calibration_coverage,
    coverage_over_machines,
    envelope_points,
)
from ..core.uncertainty.coverage_counts import CoverageResult
from ._common import (
    CliError,
    add_command,
    add_simulation_arguments,
    config_from_args,
    emit,
    progress,
)
from ._common import table as make_table


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, 'coverage', _coverage, help='fraction of true errors inside the '
                    'published 95 %% region, before and after calibration')
    p.add_argument('--machines', type=int, default=1000, metavar='N',
                   help='machines for the uncalibrated coverage (default 1000)')
    p.add_argument('--calibrations', type=int, default=20, metavar='M',
                   help='seeded calibrations for the coverage after calibration (default 20; '
                        '0 = skip)')
    add_simulation_arguments(
        p, seed='seed of the N machines; the calibrations use seeds S .. S+M-1',
        artifact='calibration artifact (default: the 5x5 ball plate)',
        noise='interferometer noise per reading, m (default 1e-9)')
    p.add_argument('--no-prior', action='store_true',
                   help='calibrate without the tolerance prior (inner-constraint datum)')
    p.add_argument('--centre', type=float, nargs=3, default=(0.0, 0.0, 0.4),
                   metavar=('X', 'Y', 'Z'), help='envelope centre, m (default 0 0 0.4)')
    p.add_argument('--half', type=float, default=0.05, help='envelope half edge, m (0.05)')
    p.add_argument('--distribution', choices=BUILD_DISTRIBUTIONS, default='uniform',
                   help='how the machines\' deviations are spread within +-eps: uniform (as the '
                        'simulator builds them, the state of knowledge the covariance states; '
                        'default), normal (sigma = eps/3 truncated at +-eps), arcsine '
                        '(U-shaped), corners (every deviation at +-eps, random signs)')
    p.add_argument('--artifact-error-scale', type=float, default=1.0, metavar='F',
                   help='calibrations: the artifact\'s true errors are F times its certificate')
    p.add_argument('--no-fit-check', action='store_true',
                   help='calibrations: do not widen a posterior that fits worse than predicted')


def _rows(res: CoverageResult) -> list[tuple[Any, ...]]:
    lo, hi = res.per_point_interval()
    return [(nm, f'{pt[0] * 1e3:.0f} {pt[1] * 1e3:.0f} {pt[2] * 1e3:.0f}', int(n),
             f'{f * 100:.1f}', f'[{a * 100:.1f}, {b * 100:.1f}]')
            for nm, pt, n, f, a, b in zip(res.names, res.points, res.n_valid, res.per_point,
                                          lo, hi, strict=True)]


def _pooled(label: str, res: CoverageResult) -> str:
    lo, hi = res.pooled_interval()
    e, s = res.rms_error * 1e6, res.rms_sigma * 1e6
    return (f'{label}: pooled {res.pooled * 100:.1f} % [{lo * 100:.1f}, {hi * 100:.1f}] of '
            f'{int(res.n_valid.sum())}; RMS true error x/y/z {e[0]:.2f}/{e[1]:.2f}/{e[2]:.2f} '
            f'um, RMS published sigma {s[0]:.2f}/{s[1]:.2f}/{s[2]:.2f} um')


def _after_calibration(args: argparse.Namespace, cfg: Any, pts: Any, quiet: bool | None
                       ) -> tuple[list[str], dict[str, Any]]:
    """The lines and JSON of the coverage after the M seeded calibrations."""
    from .calibrate import load_artifact_file
    lines: list[str] = []
    data: dict[str, Any] = {}
    art = load_artifact_file(args.artifact)
    with progress(total=args.calibrations, desc='calibrations', unit='calibration',
                  disable=quiet) as bar:
        cal = calibration_coverage(
            cfg, art, range(args.seed, args.seed + args.calibrations), pts,
            ENVELOPE_POINT_NAMES, prior=not args.no_prior, noise_sigma=args.noise,
            distribution=args.distribution, artifact_error_scale=args.artifact_error_scale,
            misfit=not args.no_fit_check, callback=bar.update)
    how = 'MAP with the tolerance prior' if cal.method == 'map' else 'datum fit, no prior'
    scale = args.artifact_error_scale
    same = ('= cmm calibrate --simulate --seed S'
            + (f' --artifact-error-scale {scale:g}' if scale != 1.0 else '')
            if args.distribution == 'uniform' else f'{args.distribution} machines')
    check = ('no fit check' if args.no_fit_check else
             f'fit check widened {cal.widened} of {args.calibrations} posteriors')
    lines += ['', f'after calibration ({how}; artifact {art.name}, true errors {scale:g} x '
                  f'its certificate; {check}), {args.calibrations} '
                  f'machines, seeds {args.seed}..{args.seed + args.calibrations - 1} '
                  f'({same}):',
              make_table(('point', 'x y z mm', 'n', 'inside %', 'Clopper-Pearson 95 %'),
                         _rows(cal.after)),
              _pooled('  after, all points', cal.after),
              _pooled('  the same machines before', cal.before)]
    data['after'] = cal.after.summary()
    data['before_same_machines'] = cal.before.summary()
    data['calibration_seeds'] = list(cal.seeds)
    data['method'] = cal.method
    data['artifact_error_scale'] = args.artifact_error_scale
    data['fit_check'] = [t.summary() for t in cal.misfit]
    return lines, data


def _coverage(args: argparse.Namespace) -> int:
    """N machines drawn uniformly within the tolerances and M seeded ball-plate calibrations; per
    point (centre, axis and corner points of the 100 mm envelope) and pooled fractions of true
    errors inside the 3-D 95 % ellipsoid (k_p = 2.7955) of the published covariance, with
    Clopper-Pearson 95 % intervals. Default configuration: the live stack's (design preset,
    rectangular convention).
    """
    cfg = config_from_args(args, live=True)
    if args.machines < 1:
        raise CliError(f'--machines must be >= 1, got {args.machines}')
    if args.calibrations < 0:
        raise CliError(f'--calibrations must be >= 0, got {args.calibrations}')
    if args.seed < 0:
        raise CliError(f'--seed must be >= 0, got {args.seed}')
    if not (np.isfinite(args.noise) and args.noise >= 0):
        raise CliError(f'--noise must be finite and >= 0 m, got {args.noise}')
    if not (np.isfinite(args.artifact_error_scale) and args.artifact_error_scale >= 0):
        raise CliError(f'--artifact-error-scale must be finite and >= 0, got '
                       f'{args.artifact_error_scale}')
    build = {'uniform': 'machines uniform within +-eps (as the simulator builds them)',
             'normal': 'machines normal, sigma = eps/3, truncated at +-eps',
             'arcsine': 'machines arcsine (U-shaped) within +-eps',
             'corners': 'machines at the corners of the tolerance box (+-eps, random signs)'
             }[args.distribution]
    pts = envelope_points(args.centre, args.half)
    model = KinematicsModel(cfg.geometry, cfg.parameter_covariance, 1e-6)
    rng = np.random.default_rng([args.seed, 7])
    quiet = True if args.json else None
    with progress(total=args.machines, desc='machines', unit=' machines', unit_scale=True,
                  disable=quiet) as bar:
        before = coverage_over_machines(model, cfg.geometry, cfg.tolerances, args.machines,
                                        rng, pts, ENVELOPE_POINT_NAMES, noise_sigma=args.noise,
                                        distribution=args.distribution, callback=bar.update)
    lines = [f'coverage of the published 95 % region (3-D ellipsoid, k_p = {K95_3D:.4f}), '
             f'geometry {cfg.geometry.name}, published covariance: {cfg.convention_text}',
             f'true error = position computed from the leg readings with the configured '
             f'geometry - true position; {build}; noise '
             f'{args.noise * 1e9:g} nm per reading', '',
             f'before calibration, {args.machines} machines (seed {args.seed}):',
             make_table(('point', 'x y z mm', 'n', 'inside %', 'Clopper-Pearson 95 %'),
                        _rows(before)),
             _pooled('  all points', before)]
    data: dict[str, Any] = {'config': cfg.convention_text, 'k': K95_3D,
                            'distribution': args.distribution,
                            'before': before.summary()}
    if args.calibrations:
        more, extra = _after_calibration(args, cfg, pts, quiet)
        lines += more
        data.update(extra)
    lines += ['', 'Per-point intervals are exact (independent machines); the pooled interval '
                  'treats the points of one machine as independent, which they are not.']
    emit(args, '\n'.join(lines), data)
    return 0
