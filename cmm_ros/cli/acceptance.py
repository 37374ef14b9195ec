"""``cmm acceptance-test``: E0 per ISO 10360-2 on the seeded virtual machine.

One calibrated set of five test lengths in seven positions x three repetitions
(:mod:`cmm_ros.core.calibration.e0`), for the nominal geometry and the given
configuration (a calibrated file), each |E0| decided by ISO 14253-1 with the test's own
expanded uncertainty (the gauge's ``--gauge-u`` in it): pass / undecided / fail per
length and overall, as ``cmm position-test`` decides positions; the ISO 10360-5 probing
test beside it (:func:`cmm_ros.cli.measure.probing_test_report`).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..core.calibration.e0 import (
    DEFAULT_MPE_A,
    DEFAULT_MPE_K,
    LengthTestResult,
    predicted_length_sigma,
    run_length_test,
)
from ..core.calibration.probing_data import STREAM_ACCEPTANCE, virtual_machine
from ..core.model.config import CmmConfig
from ..core.model.config_file import load_config, read_ros_parameters
from ..core.model.geometry import Geometry, preset
from ..core.simulation.simulator import PICOMETRE
from ..core.yaml_io import read_yaml
from ._common import CliError, add_command, add_simulation_arguments, config_from_args, emit
from ._common import table as make_table
from .calibrate import covariance_path


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, 'acceptance-test', _acceptance, plot=True,
                    simulation={'seed': 'virtual machine seed'},
                    help='virtual ISO 10360-2 length test: E0 of one set of 5 lengths in 7 '
                         'positions x 3, ISO 14253-1 decision (pass / undecided / fail)')
    p.add_argument('--nominal-config', type=Path, metavar='FILE',
                   help='nominal configuration the virtual machine is drawn from (default: '
                        'recorded in the calibration\'s covariance file, else the preset)')
    p.add_argument('--mpe-a', type=float, default=DEFAULT_MPE_A * 1e6, metavar='UM',
                   help='MPE constant A, um (default 0.3)')
    p.add_argument('--mpe-k', type=float, default=DEFAULT_MPE_K * 1e-3, metavar='K',
                   help='MPE divisor K in the data-sheet form A + L/K, L in mm, um '
                        '(default 1000)')
    p.add_argument('--gauge-u', type=float, default=0.0, metavar='UM',
                   help='standard uncertainty of the gauge\'s calibrated lengths, um (default '
                        '0: the virtual gauge is exact); widens the undecided zone')
    p.add_argument('--test-k', type=float, default=2.0, metavar='K',
                   help='coverage factor of the test\'s expanded uncertainty (default 2)')
    p.add_argument('--repetitions', type=int, default=3,
                   help='measurements of each length in each position (ISO 10360-2: 3)')
    add_simulation_arguments(p, samples='interferometer samples averaged per probed point',
                             noise='interferometer noise per sample, m')


def _nominal_for(args: argparse.Namespace, cfg: CmmConfig) -> tuple[Geometry, str]:
    """The nominal geometry the virtual machine is drawn from, and where it came from."""
    if args.nominal_config is not None:
        return load_config(args.nominal_config).geometry, str(args.nominal_config)
    if args.config is not None:
        cov = covariance_path(Path(args.config))
        if cov.is_file():
            doc = read_yaml(cov, 'calibration covariance file') or {}
            params = (doc.get('cmm_calibration') or {}).get('nominal_parameters')
            if isinstance(params, dict):
                from ..core.model.config import config_from_parameters
                return config_from_parameters(params).geometry, f'{cov.name} (nominal)'
        name = str(read_ros_parameters(args.config).get('preset', 'design'))
        return preset(name), f'preset {name!r} of {args.config}'
    return cfg.geometry, 'configuration'


def _calibration_covariance(args: argparse.Namespace) -> np.ndarray | None:
    if args.config is None:
        return None
    cov = covariance_path(Path(args.config))
    if not cov.is_file():
        return None
    doc = (read_yaml(cov, 'calibration covariance file') or {}).get('cmm_calibration') or {}
    mat = doc.get('covariance_canonical')
    return None if mat is None else np.asarray(mat, dtype=float)


def _acceptance(args: argparse.Namespace) -> int:
    """E0 per ISO 10360-2 on the seeded virtual machine: one calibrated set of 5 test lengths
    (10 to 100 mm, the longest as long as fits every position) in 7 positions (the 4 space
    diagonals and the 3 axis-parallel lines through the centre of the 100 mm envelope) x 3
    repetitions = 105 measurements, for the nominal geometry and for --config. Each |E0| is
    judged against MPE = A + L/K with the test's expanded uncertainty U (repeatability and the
    gauge's --gauge-u): pass if <= MPE - U, fail if > MPE + U, otherwise undecided
    (ISO 14253-1); per length and overall. Exit status 0 only if the judged model passes.
    """
    cfg = config_from_args(args)
    if args.repetitions < 1 or args.samples < 1:
        raise CliError('--repetitions and --samples must be >= 1')
    _check_numbers(args)
    nominal, nominal_from = _nominal_for(args, cfg)
    true = virtual_machine(nominal, cfg.tolerances, args.seed)
    a, k = args.mpe_a * 1e-6, args.mpe_k * 1e3
    models: list[tuple[str, Geometry]] = [('nominal', nominal)]
    if args.config is not None:
        models.append((f'config {args.config.name}', cfg.geometry))
    models.append(('true geometry (noise floor)', true))
    results: list[tuple[str, LengthTestResult]] = []
    for name, model in models:
        rng = np.random.default_rng([args.seed, STREAM_ACCEPTANCE])
        results.append((name, run_length_test(
            model, true, rng, repetitions=args.repetitions, samples=args.samples,
            noise_sigma=args.noise, quantum=PICOMETRE, mpe_a=a, mpe_k=k,
            gauge_uncertainty=args.gauge_u * 1e-6, coverage_factor=args.test_k)))
    judged_name, judged = results[1] if args.config is not None else results[0]
    cov = _calibration_covariance(args)
    predicted = None if cov is None else predicted_length_sigma(cfg.geometry, cov)
    if args.plot is not None:
        _plot_acceptance(results, predicted, args.plot)
    lines = _acceptance_lines(args, results, judged_name, judged, nominal_from, predicted)
    from .measure import probing_test_report  # ISO 10360-5 beside E0
    probing_lines, probing = probing_test_report(args, models, true)
    lines += probing_lines
    lines += ['', f'acceptance test ({judged_name}): E0 {judged.decision.upper()}']
    data = {'seed': args.seed, 'mpe_a': a, 'mpe_k': k, 'gauge_u': args.gauge_u * 1e-6,
            'test_k': args.test_k, 'nominal_from': nominal_from,
            'judged': judged_name, 'decision': judged.decision, 'passed': judged.passed,
            'results': {name: r.summary() for name, r in results},
            'predicted_sigma': predicted, 'probing_test': probing}
    emit(args, '\n'.join(lines), data)
    return 0 if judged.passed else 1


def _check_numbers(args: argparse.Namespace) -> None:
    """Refuse a NaN, infinite or out-of-range number option in one line (exit 2)."""
    for flag, value, unit in (('--gauge-u', args.gauge_u, ' um'), ('--mpe-a', args.mpe_a, ' um'),
                              ('--noise', args.noise, ' m')):
        if not (math.isfinite(value) and value >= 0):
            raise CliError(f'{flag} must be finite and >= 0{unit}, got {value}')
    for flag, value in (('--mpe-k', args.mpe_k), ('--test-k', args.test_k)):
        if not (math.isfinite(value) and value > 0):
            raise CliError(f'{flag} must be finite and > 0, got {value}')


def _acceptance_lines(args: argparse.Namespace, results: list[tuple[str, LengthTestResult]],
                      judged_name: str, judged: LengthTestResult, nominal_from: str,
                      predicted: Any) -> list[str]:
    """The report of ``cmm acceptance-test``'s E0 part."""
    ls = ', '.join(f'{v * 1e3:g}' for v in judged.test_lengths)
    u = judged.expanded_uncertainty * 1e6
    lines = [f'virtual ISO 10360-2 length test (E0), seed {args.seed}: one calibrated set of '
             f'5 test lengths ({ls} mm) in 7 positions (4 space diagonals, 3 axis-parallel '
             f'lines through the centre) x {args.repetitions} repetitions = '
             f'{judged.errors.size} measurements ({args.samples} samples/point, noise '
             f'{args.noise * 1e9:g} nm/sample)',
             f'longest length as long as fits every position: '
             f'{100 * judged.longest_fraction:.1f} % of the '
             f'{judged.space_diagonal * 1e3:.1f} mm space diagonal (ISO 10360-2 asks >= 66 %; '
             f'the axis-parallel positions are one side long)',
             f'virtual machine drawn from {nominal_from}',
             f'MPE_E0 = {args.mpe_a:g} um + L/{args.mpe_k:g} (L in mm)',
             f'ISO 14253-1: pass if |E0| <= MPE - U, fail if |E0| > MPE + U, otherwise '
             f'undecided; U = {args.test_k:g} sqrt(u_rep^2 + u_gauge^2), gauge u = '
             f'{args.gauge_u:g} um: U = {_span(u)} um', '']
    rows = []
    for name, r in results:
        c = r.counts()
        rows.append((name, f'{r.max_abs_error * 1e6:.4f}', f'{r.rms_error * 1e6:.4f}',
                     f'{r.ratio:.3f}', f"{c['pass']}/{c['undecided']}/{c['fail']}",
                     r.decision.upper()))
    lines.append(make_table(('model', 'max |E0| um', 'RMS E0 um', 'max |E0|/MPE',
                             'pass/undecided/fail', 'E0'), rows))
    lines += ['', f'per test length, {judged_name} (over 7 positions x {args.repetitions}):']
    lrows = []
    for j, dec in enumerate(judged.length_decisions):
        d = judged.decisions[:, j]
        lrows.append((f'{judged.test_lengths[j] * 1e3:g}', f'{judged.mpe[0, j] * 1e6:.4f}',
                      f'{u[:, j].max():.4f}',
                      f'{np.max(np.abs(judged.errors[:, j])) * 1e6:.4f}',
                      '/'.join(str(int(np.count_nonzero(d == x)))
                               for x in ('pass', 'undecided', 'fail')), dec.upper()))
    lines.append(make_table(('L mm', 'MPE um', 'U um', 'max |E0| um', 'pass/undecided/fail',
                             'decision'), lrows))
    lines += ['', f'E0 per position and length, {judged_name} (max |E0| over repetitions, um):']
    prow = [[ln] + [f'{np.max(np.abs(judged.errors[i, j])) * 1e6:.4f}'
                    for j in range(judged.lengths.shape[1])]
            for i, ln in enumerate(judged.line_names)]
    lines.append(make_table(('position',) + tuple(f'{v * 1e3:g} mm' for v in judged.test_lengths),
                            prow))
    if predicted is not None:
        lines += ['', f'predicted by the calibration covariance: u(E0) up to '
                      f'{predicted.max() * 1e6:.4f} um (2u = {2 * predicted.max() * 1e6:.4f} um)']
    return lines


def _span(values: Any) -> str:
    """``a-b`` (4 decimals) of an array's range, one number when both print the same."""
    lo, hi = f'{np.min(values):.4f}', f'{np.max(values):.4f}'
    return lo if lo == hi else f'{lo}-{hi}'


def _plot_acceptance(results: list[tuple[str, LengthTestResult]], predicted: Any,
                     path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5))
    marks = ('o', 's', '^')
    for (name, r), mk in zip(results, marks, strict=False):
        ll = np.repeat(r.lengths[..., None], r.errors.shape[-1], axis=-1).ravel() * 1e3
        ax.plot(ll, r.errors.ravel() * 1e6, mk, ms=4, alpha=0.7, label=f'{name}: {r.decision}')
    r0 = results[0][1]
    lgrid = np.linspace(0, r0.lengths.max() * 1.05, 50)
    m = (r0.mpe_a + lgrid / r0.mpe_k) * 1e6
    ax.plot(lgrid * 1e3, m, 'k--', label='MPE')
    ax.plot(lgrid * 1e3, -m, 'k--')
    lt = r0.test_lengths * 1e3
    u = r0.expanded_uncertainty.max(axis=0) * 1e6
    mt = r0.mpe[0] * 1e6
    for sign in (1, -1):
        ax.fill_between(lt, sign * np.maximum(mt - u, 0), sign * (mt + u), color='orange',
                        alpha=0.3, label='undecided (MPE +- U)' if sign > 0 else None)
    if predicted is not None:
        order = np.argsort(r0.lengths.ravel())
        ax.plot(r0.lengths.ravel()[order] * 1e3, 2 * predicted.ravel()[order] * 1e6, 'g:',
                label='calibration 2u')
        ax.plot(r0.lengths.ravel()[order] * 1e3, -2 * predicted.ravel()[order] * 1e6, 'g:')
    ax.set_xlabel('test length L, mm')
    ax.set_ylabel('E0, um')
    ax.set_title('virtual ISO 10360-2 length test, ISO 14253-1 zones')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
