"""``cmm position-test``: true vs measured positions over the envelope, before/after calibration.

The companion of ``cmm acceptance-test`` (E0, lengths): a grid of points over the
100 mm envelope measured on the seeded virtual machine, each 3-D position error judged
against an MPE with the ISO 14253-1 decision rules (the test's own expanded
uncertainty reduces the conformance zone and enlarges the non-conformance zone).
"After calibration" is either a parameters file (``--calibrated F.yaml``, e.g. from
``cmm calibrate --simulate --seed S --out F.yaml``) or, by default, the same simulated
calibration done in-process through ``cmm_ros.core.calibration.fit``'s public functions
(same artifact, placements, random streams and seed as ``cmm calibrate --simulate``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ..core.calibration.acceptance import (
    DEFAULT_MPE_POSITION,
    STREAM_POSITION,
    PositionTestResult,
    run_position_test,
)
from ..core.calibration.e0 import LengthTestResult, run_length_test
from ..core.calibration.fit import identify
from ..core.calibration.machine import CalibrationError
from ..core.calibration.probing_data import STREAM_ACCEPTANCE, virtual_machine
from ..core.model.config import CmmConfig, ConfigError
from ..core.model.config_file import load_config
from ..core.model.geometry import Geometry
from ..core.uncertainty.coverage import simulated_probing
from ._common import CliError, add_command, add_simulation_arguments, config_from_args, emit, table
from .calibrate import load_artifact_file


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, 'position-test', _run,
                    plot='sorted |e| against MPE and the undecided zone',
                    simulation={'seed': 'virtual machine seed (as cmm calibrate)'},
                    help='virtual position test over the envelope before/after calibration, '
                         'ISO 14253-1 decision rules')
    p.add_argument('--calibrated', type=Path, metavar='FILE.yaml',
                   help='calibrated parameters file to judge (default: calibrate in-process)')
    p.add_argument('--no-calibration', action='store_true',
                   help='only the nominal model (before calibration)')
    add_simulation_arguments(p, artifact='calibration artifact of the in-process calibration')
    p.add_argument('--grid', type=int, default=5, help='points per axis (default 5: 125)')
    p.add_argument('--side', type=float, default=0.100, help='envelope side, m (0.1)')
    p.add_argument('--centre', nargs=3, type=float, default=(0.0, 0.0, 0.400),
                   metavar=('X', 'Y', 'Z'), help='envelope centre, m')
    p.add_argument('--repetitions', type=int, default=3)
    add_simulation_arguments(p, samples='readings averaged per point',
                             noise='interferometer noise per reading, m')
    p.add_argument('--mpe', type=float, default=DEFAULT_MPE_POSITION * 1e6, metavar='UM',
                   help='MPE of the 3-D position error, um (default 1.0)')
    p.add_argument('--reference-u', type=float, default=0.0, metavar='UM',
                   help='standard uncertainty of the reference positions per axis, um '
                        '(default 0: the virtual reference is exact)')
    p.add_argument('--gauge-u', type=float, default=0.0, metavar='UM',
                   help='standard uncertainty of the E0 reference lengths, um (default 0)')
    p.add_argument('--test-k', type=float, default=2.0, metavar='K',
                   help='coverage factor of the test\'s expanded uncertainty (default 2)')


def _calibrate_in_process(cfg: CmmConfig, true: Geometry, args: argparse.Namespace
                          ) -> Geometry:
    """``cmm calibrate --simulate --seed S``'s calibration (same streams), its geometry."""
    art = load_artifact_file(args.artifact)
    data = simulated_probing(art, true, args.seed, samples=max(args.samples, 2),
                             noise_sigma=args.noise)
    try:
        # the same fit as cmm calibrate: MAP with the tolerance prior
        return identify(data, art, cfg.geometry, prior=cfg.parameter_covariance).geometry
    except CalibrationError as exc:
        raise CliError(str(exc)) from exc


def _models(cfg: CmmConfig, true: Geometry, args: argparse.Namespace
            ) -> list[tuple[str, Geometry]]:
    models = [('before calibration (nominal)', cfg.geometry)]
    if args.calibrated is not None:
        try:
            cal = load_config(args.calibrated)
        except ConfigError as exc:
            raise CliError(str(exc)) from exc
        models.append((f'after calibration ({args.calibrated.name})', cal.geometry))
    elif not args.no_calibration:
        models.append(('after calibration (in-process, ball plate)',
                       _calibrate_in_process(cfg, true, args)))
    models.append(('true geometry (noise floor)', true))
    return models


def _run(args: argparse.Namespace) -> int:
    """True vs measured points on a grid over the work envelope of the seeded virtual machine,
    before and after calibration; each 3-D error is judged against MPE with the test's expanded
    uncertainty U: pass if <= MPE - U, fail if > MPE + U, otherwise undecided (ISO 14253-1).
    --config/--preset give the nominal configuration the virtual machine is drawn from (as for
    cmm calibrate --simulate); a calibrated file goes to --calibrated. Exit status 0 only if the
    judged model passes.
    """
    cfg = config_from_args(args, live=True)
    if args.calibrated is not None and args.no_calibration:
        raise CliError('give --calibrated or --no-calibration, not both')
    if args.repetitions < 1 or args.samples < 1:
        raise CliError('--repetitions and --samples must be >= 1')
    true = virtual_machine(cfg.geometry, cfg.tolerances, args.seed)
    results: list[tuple[str, PositionTestResult]] = []
    e0: dict[str, tuple[LengthTestResult, Any, str]] = {}
    for name, model in _models(cfg, true, args):
        results.append((name, run_position_test(
            model, true, np.random.default_rng([args.seed, STREAM_POSITION]), grid=args.grid,
            repetitions=args.repetitions, samples=args.samples, noise_sigma=args.noise,
            centre=args.centre, side=args.side, mpe=args.mpe * 1e-6,
            reference_uncertainty=args.reference_u * 1e-6, coverage_factor=args.test_k)))
        e0[name] = _length_test(model, true, args)
    judged_name, judged = results[-2] if len(results) > 2 else results[0]
    r0 = results[0][1]
    u_max = max(r.expanded_uncertainty.max() for _, r in results)
    lines = [f'virtual position test, seed {args.seed}: {r0.points.shape[0]} points '
             f'({args.grid}^3 grid over the {args.side * 1e3:g} mm envelope at '
             f'{tuple(round(v * 1e3, 1) for v in args.centre)} mm) x {args.repetitions} '
             f'repetitions, {args.samples} samples/point, noise {args.noise * 1e9:g} nm/sample',
             f'MPE(|P - X|) = {args.mpe:g} um (3-D error). Test uncertainty: repeatability of '
             f'the dwell mean + reference u = {args.reference_u:g} um per axis, '
             f'U = {args.test_k:g} sqrt(lambda_max) <= {u_max * 1e6:.4f} um',
             f'ISO 14253-1: pass if |e| <= MPE - U = {(args.mpe * 1e-6 - u_max) * 1e6:.4f} um, '
             f'fail if |e| > MPE + U, otherwise undecided', '']
    rows = []
    for name, r in results:
        c = r.counts()
        rx, ry, rz = r.rms_xyz * 1e6
        lt, _, e0_decision = e0[name]
        rows.append((name, f'{r.max_error * 1e6:.4f}', f'{rx:.4f}/{ry:.4f}/{rz:.4f}',
                     f'{r.rigid_residual_max * 1e6:.4f}',
                     f"{c['pass']}/{c['undecided']}/{c['fail']}", r.decision.upper(),
                     f'{lt.max_abs_error * 1e6:.4f}', e0_decision.upper()))
    lines.append(table(('model', 'max |e| um', 'RMS x/y/z um', 'max after rigid fit um',
                        'pass/undecided/fail', 'position', 'max |E0| um', 'E0'), rows))
    lines += ['', f'test repeatability: predicted (noise) up to '
                  f'{judged.predicted_repeatability.max() * 1e9:.3f} nm, observed over '
                  f'repetitions {judged.observed_repeatability * 1e9:.3f} nm (RMS per axis)',
              '"max after rigid fit": what a test with an artifact of unknown placement (E0, '
              'ball plate) can see; the rest of |e| is a rigid motion of the whole envelope.',
              'E0: the ISO 10360-2 length test of cmm acceptance-test (same machine, '
              'same streams, MPE_E0 0.3 um + L/1000), with the same decision rule and its own '
              f'U (repeatability of both ends along the line + gauge u = {args.gauge_u:g} um)',
              f'position test ({judged_name}): {judged.decision.upper()}']
    if args.plot is not None:
        _plot(results, args.plot)
    data: dict[str, Any] = {'seed': args.seed, 'mpe': args.mpe * 1e-6, 'judged': judged_name,
                            'decision': judged.decision,
                            'results': {name: {**r.summary(), 'e0': {
                                **e0[name][0].summary(), 'expanded_uncertainty': e0[name][1],
                                'decision': e0[name][2]}} for name, r in results}}
    emit(args, '\n'.join(lines), data)
    return 0 if judged.decision == 'pass' else 1


def _length_test(model: Geometry, true: Geometry, args: argparse.Namespace
                 ) -> tuple[LengthTestResult, Any, str]:
    """E0 as ``cmm acceptance-test`` runs it, judged by ISO 14253-1 with its own U."""
    lt = run_length_test(model, true, np.random.default_rng([args.seed, STREAM_ACCEPTANCE]),
                         repetitions=args.repetitions, samples=args.samples,
                         noise_sigma=args.noise, gauge_uncertainty=args.gauge_u * 1e-6,
                         coverage_factor=args.test_k)
    return lt, lt.expanded_uncertainty, lt.decision


def _plot(results: list[tuple[str, PositionTestResult]], path: Path) -> None:
    """|e| of every point and repetition, sorted, against MPE and the MPE +- U zones."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5))
    for (name, r), mk in zip(results, ('o', 's', '^', 'v'), strict=False):
        e = np.sort(r.norms.ravel()) * 1e6
        ax.semilogy(np.arange(e.size), np.maximum(e, 1e-6), mk, ms=3, label=f'{name}: '
                    f'{r.decision}')
    r0 = results[0][1]
    u = max(r.expanded_uncertainty.max() for _, r in results)
    m = r0.mpe * 1e6
    ax.axhline(m, color='k', ls='--', label=f'MPE {m:g} um')
    ax.axhspan(max(m - u * 1e6, 1e-6), m + u * 1e6, color='orange', alpha=0.3,
               label=f'undecided (MPE +- U, U = {u * 1e6:.4f} um)')
    ax.set_xlabel('point x repetition (sorted by |e|)')
    ax.set_ylabel('|P - X|, um')
    ax.set_title('virtual position test, ISO 14253-1 zones')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which='both')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
