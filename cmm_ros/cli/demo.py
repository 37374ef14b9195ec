"""``cmm demo``: the main job with its loop closed (``make demo``).

1. the scripted session (default plan) on the virtual machine of ``--seed``, recorded;
2. a ball-plate calibration session on the **same** machine (the 5 x 5 plate in the 5
   placements of the seeded virtual set-up), recorded;
3. ``cmm calibrate`` of that recording (MAP with the tolerance prior) ->
   ``calibrated.yaml`` (geometry + full posterior covariance);
4. a verification session with ``calibrated.yaml`` on that same machine (the machine is
   passed explicitly to the interferometer: ``simulator.true_geometry: explicit``);
5. the shipped test part measured live on that machine with the calibrated parameters
   (``config/programs/test_part.yaml`` on ``config/workpieces/test_part.yaml``): every
   characteristic with its task uncertainty U (k = 2) and ISO 14253-1 decision, recorded;
6. before/after per target: error (um, per axis and norm), its Mahalanobis distance
   against the published covariance, inside/outside the 95 % ellipsoid, and the
   virtual ISO 10360-2 length test (E0, ISO 14253-1 decision) of both configurations on
   the machine.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .._share import config_dir
from ..core.model.errormodel import K95_3D
from ._common import (
    CliError,
    add_command,
    config_from_args,
    emit,
    to_jsonable,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, 'demo', _demo, json_help='machine-readable summary, SI units',
                    simulation={'seed': 'virtual machine and noise seed (default 0)',
                                'artifact': ''},
                    help='session, ball-plate calibration session, calibrate, verification '
                         'session on the same virtual machine; before/after table (make demo)')
    p.add_argument('--out', type=Path, default=Path('out/demo'), metavar='DIR',
                   help='recordings, calibrated.yaml and plots (default out/demo)')
    p.add_argument('--overwrite', action='store_true',
                   help="replace the outputs of an earlier run in --out (make demo passes it: "
                        "out/demo is the demo's own directory)")
    p.add_argument('--dwell', type=float, default=0.3,
                   help='dwell per target of the scripted sessions, s (default 0.3)')
    p.add_argument('--cal-dwell', type=float, default=0.05,
                   help='dwell per sphere of the calibration session, s (default 0.05)')
    p.add_argument('--cal-speed', type=float, default=0.25,
                   help='platform speed of the calibration session, m/s (default 0.25)')


def _verification_plan(dwell: float) -> list[Any]:
    """The default plan; after calibration the guard may accept the envelope corners."""
    from ..session import Target, default_plan
    return [Target(t.name, t.point, t.dwell, None if t.expect == 'sigma_too_high' else t.expect,
                   t.frame_id) for t in default_plan(dwell)]


def _fmt(r: Any) -> tuple[str, ...]:
    if not (r.accepted and len(r.points)):
        return (r.status, '', '', '', '', '', '')
    e = r.error * 1e6
    return ('measured', f'{e[0]:+.3f}', f'{e[1]:+.3f}', f'{e[2]:+.3f}',
            f'{np.linalg.norm(e):.3f}', f'{r.mahalanobis:.2f}', 'in' if r.inside95 else 'OUT')


def _check_args(args: argparse.Namespace) -> None:
    if args.seed < 0:
        raise CliError(f'--seed must be >= 0, got {args.seed}')
    for name in ('dwell', 'cal_dwell', 'cal_speed'):
        v = getattr(args, name)
        if not (np.isfinite(v) and 0 < v <= 60):
            raise CliError(f'--{name.replace("_", "-")} must be in (0, 60], got {v!r}')


def _calibration_session(args: argparse.Namespace, cfg: Any, art: Any, true: Any,
                         cal_bag: Path, log: Any) -> tuple[Any, list[Any], Any, int]:
    """Step 2: the ball plate probed on the machine: (plan, targets, session, probed)."""
    from ..core.calibration.artifact import make_plan, standard_plate_poses
    from ..core.calibration.probing_data import virtual_setup
    from ..session import Target, run_session
    seed = args.seed
    poses, centres = virtual_setup(art, standard_plate_poses(), seed)
    plan = make_plan(art, poses, dwell=args.cal_dwell, true_centres=centres,
                     name=f'{art.name}_5_placements_seed{seed}')
    targets = [Target(f'pose{int(k)}/sphere{int(j):02d}', (float(p[0]), float(p[1]), float(p[2])),
                      float(d), 'accepted')
               for p, d, k, j in zip(plan.points, plan.dwell, plan.pose_index,
                                     plan.sphere_index, strict=True)]
    cal_log = [0]

    def quiet(s: str) -> None:  # one line per placement, not per sphere
        cal_log[0] += 1
        if s.startswith('[') and 'sphere00' in s:
            log(s)
    # the guard's limit is opened for the uncalibrated machine: the plate spans the
    # whole envelope (docs/calibration.md)
    # no fixed time limit: the session's default bound (plan.time_bound: 2223 s for the 125
    # spheres at 0.25 m/s, ~30 s idle); a loaded machine makes it slower, not shorter
    cal = run_session(targets, cfg, seed=seed, rate_hz=1000.0, max_speed=args.cal_speed,
                      sigma_max=1e-5, record=cal_bag, log=quiet, true_geometry=true)
    # measured = the dwell ran (its window is in the bag); cmm calibrate uses the readings
    # of that window, so a dwell whose probe points the kinematics refused still counts
    n_ok = sum(r.accepted and r.window_ns is not None for r in cal.results)
    no_points = sum(r.accepted and r.window_ns is not None and not len(r.points)
                    for r in cal.results)
    log(f'    {n_ok} of {len(targets)} spheres probed, {cal.wall_time:.1f} s'
        + (f' ({no_points} without a probe point: kinematics refused '
           f'{sum(cal.refused_samples.values())} samples, {cal.refused_samples})'
           if no_points else ''))
    log(f'    {cal.waits}')
    return plan, targets, cal, n_ok


def _calibrate(cal_bag: Path, plan: Any, art: Any, cfg: Any, true: Any, seed: int,
               cal_file: Path, log: Any) -> Any:
    """Step 3: ``cmm calibrate`` of the recording; the calibrated configuration."""
    from ..core.calibration.fit import identify
    from ..core.calibration.machine import CalibrationError
    from ..core.model.config_file import load_config
    from .calibrate import bag_use_text, probing_data_from_bag, write_calibration
    data = probing_data_from_bag(cal_bag, plan, geometry=cfg.geometry)
    log(f'    {bag_use_text(data.truth)}')
    try:
        result = identify(data, art, cfg.geometry, prior=cfg.parameter_covariance)
    except CalibrationError as exc:
        raise CliError(str(exc)) from exc
    from .calibrate import plot_calibration
    plot_calibration(result, cal_file.with_name('calibration.png'))
    write_calibration(result, cfg, cal_file,
                      {'bag': {'path': str(cal_bag)},
                       'simulator': {'seed': seed, 'true_geometry': true.to_dict()}})
    log(f'    {result.n_targets} spheres, residual RMS {result.residual_rms * 1e9:.1f} nm '
        f'(predicted {result.predicted_residual_rms * 1e9:.1f} nm); wrote {cal_file}')
    return load_config(cal_file)


def _length_tests(cfg: Any, cal_cfg: Any, true: Any, seed: int) -> dict[str, Any]:
    """E0 of both configurations on the machine (the virtual ISO 10360-2 length test)."""
    from ..core.calibration.e0 import run_length_test
    from ..core.calibration.probing_data import STREAM_ACCEPTANCE
    from ..core.simulation.simulator import PICOMETRE
    e0 = {}
    for label, geom in (('nominal', cfg.geometry), ('calibrated', cal_cfg.geometry)):
        e0[label] = run_length_test(geom, true, np.random.default_rng([seed, STREAM_ACCEPTANCE]),
                                    samples=100, noise_sigma=1e-9, quantum=PICOMETRE)
    return e0


def _comparison_lines(before: Any, after: Any, cfg: Any, cal_cfg: Any, seed: int,
                      e0: dict[str, Any]) -> list[str]:
    """The before / after table, its medians and the length tests."""
    from ._common import table
    rows = []
    for rb, ra in zip(before.results, after.results, strict=True):
        x, y, z = (v * 1e3 for v in rb.target.point)
        rows.append((rb.target.name, f'{x:.0f} {y:.0f} {z:.0f}', *_fmt(rb), *_fmt(ra)))
    heads = ('target', 'x y z mm',
             'before', 'ex um', 'ey um', 'ez um', '|e| um', 'd_M', '95%',
             'after', 'ex um', 'ey um', 'ez um', '|e| um', 'd_M', '95%')
    acc_b = [r for r in before.results if r.accepted and len(r.points)]
    acc_a = [r for r in after.results if r.accepted and len(r.points)]
    sig_b = np.median([r.principal_sigma for r in acc_b]) * 1e6 if acc_b else float('nan')
    sig_a = np.median([r.principal_sigma for r in acc_a]) * 1e6 if acc_a else float('nan')
    lines = ['', f'before / after calibration on the same virtual machine (seed {seed}); '
                 'e = measured mean - true position (um); d_M = Mahalanobis distance of e '
                 'against the published covariance; 95%: inside the 95 % ellipsoid '
                 f'(d_M <= k_p = {K95_3D:.4f}) or OUT',
             f'published covariance before: {cfg.convention_text}; median largest principal '
             f'standard deviation {sig_b:.3f} um',
             f'published covariance after:  {cal_cfg.convention_text}; median largest '
             f'principal standard deviation {sig_a:.3f} um',
             table(heads, rows), '']
    ins_b = sum(r.inside95 for r in acc_b)
    ins_a = sum(r.inside95 for r in acc_a)
    nb = [np.linalg.norm(r.error) * 1e6 for r in acc_b]
    na = [np.linalg.norm(r.error) * 1e6 for r in acc_a]
    lines.append(f'|e| before: median {np.median(nb):.3f} um, {ins_b} of {len(acc_b)} inside; '
                 f'after: median {np.median(na):.3f} um, {ins_a} of {len(acc_a)} inside '
                 '(the targets of one machine are correlated: not independent trials; '
                 'coverage over machines: cmm coverage)')
    lines.append('what is left after calibration is mostly a common translation / rotation '
                 'of the frame (the three gauge directions): an artifact whose placement is '
                 'unknown cannot see it, so it keeps its prior uncertainty and stays inside '
                 'the published region')
    lines.append('length test (virtual ISO 10360-2: one set of 5 lengths, 10-100 mm, in 7 '
                 'positions x 3 repetitions, MPE_E0 = 0.3 um + L/1000, ISO 14253-1 decision):')
    for label, r in e0.items():
        lines.append(f'  {label:<10} max |E0| {r.max_abs_error * 1e6:.4f} um, '
                     f'{r.ratio:.3f} of MPE: {r.decision.upper()}')
    lines.append('  (E0 compares lengths; a common translation of all points is invisible to '
                 'it, the position errors above are not)')
    return lines


def _demo(args: argparse.Namespace) -> int:
    """The main job with the loop closed: see the module docstring. Default configuration: the live
    stack (config/cmm.yaml semantics).
    """
    from ..core.calibration.probing_data import virtual_machine
    from ..session import default_plan, plot_session, run_session, summary_text
    from .calibrate import load_artifact_file

    _check_args(args)
    cfg = config_from_args(args, live=True)
    art = load_artifact_file(args.artifact)
    out = args.out
    _prepare_out(out, args.overwrite)
    log = (lambda s: None) if args.json else print
    t_start = time.monotonic()
    seed = args.seed
    true = virtual_machine(cfg.geometry, cfg.tolerances, seed)
    log(f'virtual machine: seed {seed}, every deviation uniform within +-eps around the '
        f'{cfg.geometry.name} nominal (as interferometer_node and cmm calibrate --simulate '
        f'--seed {seed} draw it); passed explicitly to every session below')

    # 1. scripted session, the live configuration
    log('\n== 1/5 scripted session, nominal parameters ==')
    before = run_session(default_plan(args.dwell), cfg, seed=seed, rate_hz=1000.0,
                         sigma_max=1.75e-6, record=out / 'session.mcap', log=log,
                         true_geometry=true)
    plot_session(before, out / 'session.png', title='scripted session, nominal parameters')

    # 2. ball-plate calibration session on the same machine
    log('\n== 2/5 ball-plate calibration session (same machine) ==')
    cal_bag = out / 'calibration.mcap'
    plan, targets, cal, n_ok = _calibration_session(args, cfg, art, true, cal_bag, log)

    # 3. cmm calibrate of the recording
    log('\n== 3/5 cmm calibrate (MAP with the tolerance prior) ==')
    cal_file = out / 'calibrated.yaml'
    cal_cfg = _calibrate(cal_bag, plan, art, cfg, true, seed, cal_file, log)

    # 4. verification session with the calibrated parameters, same machine
    log('\n== 4/5 verification session, calibrated parameters, same machine ==')
    after = run_session(_verification_plan(args.dwell), cal_cfg, seed=seed, rate_hz=1000.0,
                        sigma_max=1.75e-6, log=log, true_geometry=true)
    plot_session(after, out / 'verification.png',
                 title='verification session, calibrated parameters')

    # 5. the machine's purpose: measure the shipped test part, calibrated, same machine
    log('\n== 5/5 measure the test part (live, calibrated parameters, same machine) ==')
    part = _measure_part(cal_cfg, true, seed, out, log)

    e0 = _length_tests(cfg, cal_cfg, true, seed)
    plot_before_after(before, after, out / 'before_after.png')
    lines = _comparison_lines(before, after, cfg, cal_cfg, seed, e0)
    lines += part['lines']
    lines += _closing_lines(out, cal_bag, cal_file, before, after, cal, part,
                            time.monotonic() - t_start)
    if not args.json:
        log('\n-- verification session summary --')
        log(summary_text(after))
    data_out = _demo_json(seed, true, cal_file, before, after, cal, e0, n_ok, part,
                          time.monotonic() - t_start)
    emit(args, '\n'.join(lines), data_out)
    ok = all(r.as_expected for r in before.results) and n_ok == len(targets) and part['ok']
    return 0 if ok else 1


def _closing_lines(out: Path, cal_bag: Path, cal_file: Path, before: Any, after: Any,
                   cal: Any, part: dict[str, Any], total: float) -> list[str]:
    """The demo's last lines: the files it wrote and where the time went."""
    return [f'files: {out / "session.mcap"}, {cal_bag}, {cal_file}, '
            f'{out / "session.png"}, {out / "verification.png"}, '
            f'{out / "before_after.png"}, {out / "calibration.png"}',
            f'took {total:.1f} s: scripted session {before.wall_time:.1f} s, calibration '
            f'session {cal.wall_time:.1f} s, verification session {after.wall_time:.1f} s, '
            f'measuring the part {part["elapsed_s"]:.1f} s '
            '(each session\'s "waited" line above says what for; a loaded machine makes '
            'them slower, not different)']


def _demo_json(seed: int, true: Any, cal_file: Path, before: Any, after: Any, cal: Any,
               e0: dict[str, Any], n_ok: int, part: dict[str, Any],
               wall: float) -> dict[str, Any]:
    """``cmm demo --json``: every target before and after, E0, the part, the times."""
    return {
        'seed': seed, 'true_geometry': true.to_dict(), 'calibrated': str(cal_file),
        'targets': [{'name': rb.target.name, 'point': list(rb.target.point),
                     'before': _json(rb), 'after': _json(ra)}
                    for rb, ra in zip(before.results, after.results, strict=True)],
        'e0': {k: v.summary() for k, v in e0.items()},
        'calibration_spheres': n_ok, 'wall_time_s': wall,
        'measurement': part['report'],
        'session_wall_time_s': {'scripted': before.wall_time, 'calibration': cal.wall_time,
                                'verification': after.wall_time},
        'waits': {'scripted': before.waits, 'calibration': cal.waits,
                  'verification': after.waits},
    }


def plot_before_after(before: Any, after: Any, path: Path) -> None:
    """Per target measured in both sessions: |error| before and after calibration, and
    the Mahalanobis distance d_M against the published covariance (the 95 % bound)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    pairs = [(b, a) for b, a in zip(before.results, after.results, strict=True)
             if b.accepted and a.accepted and len(b.points) and len(a.points)]
    fig, ax = plt.subplots(1, 2, figsize=(13, 5))
    idx = np.arange(len(pairs))
    for k, (label, pick) in enumerate((('before (nominal)', 0), ('after (calibrated)', 1))):
        err = [np.linalg.norm(p[pick].error) * 1e6 for p in pairs]
        dm = [p[pick].mahalanobis for p in pairs]
        ax[0].bar(idx + (k - 0.5) * 0.4, err, 0.4, label=label)
        ax[1].bar(idx + (k - 0.5) * 0.4, dm, 0.4, label=label)
    ax[1].axhline(K95_3D, color='k', lw=1.5, label=f'95 % region: d_M <= {K95_3D:.3f}')
    names = [p[0].target.name for p in pairs]
    for a, ylabel, title in ((ax[0], '|measured mean - target| [um]', 'error'),
                             (ax[1], 'Mahalanobis distance d_M',
                              'd_M against the published covariance')):
        a.set_xticks(idx, names, rotation=40, ha='right', fontsize=8)
        a.set_ylabel(ylabel)
        a.set_title(title)
        a.legend(fontsize=8, loc='upper left', framealpha=0.9)
    ax[1].set_ylim(0, max(K95_3D, *(p[i].mahalanobis for p in pairs for i in (0, 1))) * 1.3)
    ax[0].set_ylim(0, max(np.linalg.norm(p[i].error) for p in pairs for i in (0, 1)) * 1.3e6)
    fig.suptitle('before vs after calibration, same virtual machine')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: What step 5 measures: the shipped test part and its program.
PART_PROGRAM = config_dir('programs') / 'programs' / 'test_part.yaml'
PART_WORKPIECE = config_dir('workpieces') / 'workpieces' / 'test_part.yaml'
#: Virtual machines of step 5's task Monte Carlo (drawn from the calibrated posterior).
PART_MACHINES = 200
#: Step 5's probing speed (m/s) and sample rate (Hz).
PART_PROBE_SPEED = 0.01
PART_RATE_HZ = 500.0


def _measure_part(cal_cfg: Any, true: Any, seed: int, out: Path,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """Step 5: the test part probed live (``run_live``, the machine ``true``), fitted and
    evaluated with its task uncertainty from the calibrated posterior, recorded in
    ``out/measure.mcap`` and ``out/measure.json``; each deviation from the part's truth
    (which the simulator knows) is shown beside its U."""
    from ..core.measure.program import load_program
    from ..core.measure.simrun import true_values
    from ..core.measure.workpiece import load_workpiece
    from ..session.measure import run_live
    from .measure import load_probe, probe_parameters, report_measurement
    prog = load_program(PART_PROGRAM)
    probe = load_probe(None)
    # the probe searches at PART_PROBE_SPEED (the model has no speed-dependent error)
    # and the legs are sampled at PART_RATE_HZ, so that the 51 points take ~30 s here
    res = run_live(prog, PART_WORKPIECE, cal_cfg, seed, out / 'measure.mcap',
                   probe={**probe_parameters(None), 'speed': PART_PROBE_SPEED},
                   rate_hz=PART_RATE_HZ, true_geometry=true, log=log)
    part = load_workpiece(PART_WORKPIECE)
    rep, meas, _ = report_measurement(
        prog, res.contacts, cal_cfg, probe, machines=PART_MACHINES, workpiece=part,
        info={'program': {'name': prog.name, 'file': str(PART_PROGRAM)},
              'workpiece': {'file': str(PART_WORKPIECE)},
              'machine': {'source': 'live stack', 'seed': seed, 'bag': str(res.bag)},
              'outcomes': dict(res.counts)})
    truth = true_values(prog, part, float(probe.tip_radius), true)
    data = rep.to_dict()
    (out / 'measure.json').write_text(json.dumps(to_jsonable(data), indent=2) + '\n')
    lines = ['', f'-- measured part {prog.name!r}: {prog.n_points} points, '
             f'{meas.not_found} without contact; calibrated parameters --', rep.table()]
    inside = 0
    for ch, t in zip(data['characteristics'], truth, strict=True):
        inside += abs(ch['value'] - float(t)) <= ch['U']
    lines.append(f'{inside} of {len(truth)} characteristics within their U (k = 2) of the '
                 'part\'s true value (known to the simulator, never used by the measurement); '
                 f'recorded in {out / "measure.mcap"}, report {out / "measure.json"}')
    ok = meas.not_found == 0 and all(f.fit is not None for f in meas.fits.values())
    return {'lines': lines, 'report': data, 'elapsed_s': res.elapsed, 'ok': ok}


#: What a run writes into --out.
OUTPUTS = ('session.mcap', 'session.png', 'calibration.mcap', 'calibrated.yaml',
           'calibrated.covariance.yaml', 'verification.png', 'measure.mcap', 'measure.json',
           'before_after.png', 'calibration.png')


def _prepare_out(out: Path, overwrite: bool) -> None:
    """Refuse (before anything runs) or, with ``overwrite``, remove an earlier run's outputs."""
    if out.exists() and not out.is_dir():
        raise CliError(f'--out {out} exists and is not a directory')
    old = [out / name for name in OUTPUTS if (out / name).exists() or (out / name).is_symlink()]
    if old and not overwrite:
        names = ', '.join(p.name for p in old)
        raise CliError(f'{out} holds the outputs of an earlier run ({names}); pass '
                       '--overwrite to replace them, or another --out')
    for path in old:
        path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _json(r: Any) -> dict[str, Any]:
    measured = bool(r.accepted and len(r.points))
    return {'status': r.status, 'verdict': r.verdict, 'error': r.error if measured else None,
            'covariance': r.covariance if measured else None,
            'mahalanobis': r.mahalanobis if measured else None,
            'inside95': r.inside95 if measured else None}
