"""``cmm measure`` and ``cmm measure-coverage``: run a measurement program, report it.

* ``cmm measure PROGRAM.yaml --workpiece W.yaml --simulate [--machine-seed S]``: the
  virtual machine of the live stack (true geometry drawn with the machine seed exactly
  as ``interferometer_node`` draws it), the touch probe and the workpiece, on the core
  alone (no ROS): every feature probed, fitted, every characteristic evaluated, its
  task-specific uncertainty by a Monte Carlo over ``--machines`` virtual machines
  (``cmm_ros.core.measure.taskmc``), ISO 14253-1 decisions.
* ``cmm measure PROGRAM.yaml --from-bag B.mcap``: the same evaluation of the
  ``probe/trigger`` rows a live run recorded (latched leg readings and search
  directions, turned into tip centres with ``--config``'s geometry).
* ``cmm measure PROGRAM.yaml --workpiece W.yaml`` (neither): the live stack
  (``cmm_ros.session.measure.run_live``), when available.
* ``cmm measure-coverage PROGRAM.yaml --workpiece W.yaml --machines-tested N``: the
  coverage of the stated 95 % intervals over N seeded virtual machines, before and after
  calibration (docs/measurement.md).

A point whose search found no surface is counted and reported; the program goes on,
the feature is fitted from the points that touched and refused (its characteristics
n/a) below its kind's minimum.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..core.measure.program import Program, ProgramError, load_program
from ._common import (
    CliError,
    add_command,
    config_from_args,
    config_path,
    progress,
    table,
    to_jsonable,
)

__all__ = ['register', 'load_probe', 'true_machine', 'report_measurement']

#: Default number of virtual machines of the task Monte Carlo.
DEFAULT_MACHINES = 1000
#: Monte Carlo machines of ``cmm measure-coverage`` (all its tested machines share it).
COVERAGE_MACHINES = 10000


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub, 'measure', _measure, output=False,
        help='run a measurement program (simulated, from a bag or live) and report every '
             'characteristic with its task-specific uncertainty and ISO 14253-1 decision')
    p.add_argument('program', type=Path, metavar='PROGRAM.yaml')
    _common_args(p)
    src = p.add_argument_group('source of the points')
    src.add_argument('--simulate', action='store_true',
                     help='the seeded virtual machine, probe and workpiece on the core alone '
                          '(no ROS)')
    src.add_argument('--from-bag', type=Path, metavar='B.mcap',
                     help='re-evaluate the probe/trigger rows recorded in a bag')
    out = p.add_argument_group('outputs (an existing file is refused unless --overwrite)')
    out.add_argument('--json', type=Path, metavar='OUT.json', help='report, SI units')
    out.add_argument('--csv', type=Path, metavar='OUT.csv', help='table, SI units')
    out.add_argument('--plot', type=Path, metavar='OUT.png', help='deviations with U bars')
    out.add_argument('--bag', dest='bag_out', type=Path, metavar='OUT.mcap',
                     help='record the run (live path: passed to the live stack)')

    c = add_command(
        sub, 'measure-coverage', _coverage, output=False,
        help='coverage of the task-uncertainty intervals over many seeded virtual machines, '
             'before and after calibration')
    c.add_argument('program', type=Path, metavar='PROGRAM.yaml')
    # every tested machine shares this one Monte Carlo: its own sampling error of the
    # interval matters more than for one measurement (2000 machines: 2 % narrow)
    _common_args(c, COVERAGE_MACHINES)
    c.add_argument('--machines-tested', type=int, default=1000, metavar='N',
                   help='virtual machines measured (seeds FIRST .. FIRST+N-1, default 1000)')
    c.add_argument('--first-seed', type=int, default=0, metavar='FIRST')
    c.add_argument('--which', choices=('before', 'after', 'both'), default='both',
                   help='before calibration (nominal geometry), after (each machine '
                        'calibrated on the ball plate first), or both (default)')
    c.add_argument('--json', type=Path, metavar='OUT.json', help='the table, SI units')
    c.add_argument('--same-part', action='store_true',
                   help='measure the workpiece itself on every machine (default: a part of '
                        'its stated form drawn per machine, the lobing phase and roughness '
                        'drawn as the Monte Carlo states them)')


def _common_args(p: argparse.ArgumentParser, machines: int = DEFAULT_MACHINES) -> None:
    p.add_argument('--workpiece', type=Path, metavar='W.yaml',
                   help='the workpiece on the machine (--simulate: required)')
    p.add_argument('--machine-seed', type=int, default=0, metavar='S',
                   help='seed of the virtual machine (the live stack\'s simulator.seed)')
    p.add_argument('--machines', type=int, default=machines, metavar='N',
                   help=f'virtual machines of the task Monte Carlo (default '
                        f'{machines}; 0 = no uncertainty)')
    p.add_argument('--noise', type=float, default=1e-9, metavar='SIGMA',
                   help='interferometer noise per reading, m (default 1e-9, the simulator\'s)')
    p.add_argument('--mc-seed', type=int, default=0, metavar='SEED',
                   help='seed of the task Monte Carlo')
    p.add_argument('--form', action='store_true',
                   help='include the part\'s form in the uncertainty: each feature\'s '
                        'measured RMS residual (less the noise and probe part) as an '
                        'independent deviation per point (conservative for lobed forms)')
    p.add_argument('--no-stated-form', dest='stated_form', action='store_false',
                   help='leave the part\'s stated form (the program\'s nominal.form, else the '
                        'workpiece\'s) out of the uncertainty; by default each feature\'s '
                        'lobing at an unknown phase and its roughness are a budget line')


# ------------------------------------------------------------------ shared pieces
def probe_parameters(config_file: Path | None) -> dict[str, Any]:
    """The ``probe.*`` values (prefix removed) of the live parameters file
    (``config/cmm.yaml``), overridden by those of ``config_file`` (a calibrated file
    written by ``cmm calibrate --out`` has none)."""
    from ..core.model.config_file import read_ros_parameters
    from ._common import LIVE_CONFIG
    params: dict[str, Any] = {}
    for path in (LIVE_CONFIG if LIVE_CONFIG.is_file() else None, config_file):
        if path is not None:
            params.update({k[len('probe.'):]: v for k, v in read_ros_parameters(path).items()
                           if k.startswith('probe.')})
    return params


def load_probe(config_file: Path | None) -> Any:
    """The touch probe of the stack (:func:`probe_parameters`, then the model's
    defaults)."""
    import dataclasses

    from ..core.measure.probe import TouchProbe
    params = probe_parameters(config_file)
    names = {f.name for f in dataclasses.fields(TouchProbe)}
    unknown = sorted(set(params) - names)
    if unknown:
        raise CliError(f'probe.{unknown[0]}: not a parameter of the touch probe')
    try:
        return TouchProbe(**params)
    except (TypeError, ValueError) as exc:
        raise CliError(f'probe parameters: {exc}') from None


def true_machine(args: argparse.Namespace, cfg: Any) -> tuple[Any, Any, str]:
    """The seeded virtual machine: (true geometry, nominal configuration, where from).

    Drawn as ``interferometer_node`` draws it (``simulator.seed``): from the nominal
    configuration; for a calibrated ``--config`` the nominal one recorded beside it
    (``<file>.covariance.yaml``, as ``cmm acceptance-test``).
    """
    from ..core.calibration.probing_data import virtual_machine
    from .calibrate import recorded_nominal
    nominal = recorded_nominal(args.config) if args.config is not None else None
    source = 'the calibration\'s recorded nominal configuration'
    if nominal is None:
        if cfg.covariance is not None:
            raise CliError(f'{args.config} has a tolerance.covariance (calibrated) but no '
                           'recorded nominal configuration beside it: the virtual machine '
                           'cannot be drawn')
        nominal, source = cfg, 'the configuration'
    if args.machine_seed < 0:
        raise CliError(f'--machine-seed must be >= 0, got {args.machine_seed}')
    return virtual_machine(nominal.geometry, nominal.tolerances, args.machine_seed), nominal, \
        source


def report_measurement(program: Program, contacts: Any, config: Any, probe: Any, *,
                       machines: int = DEFAULT_MACHINES, mc_seed: int = 0,
                       noise_sigma: float = 1e-9, info: dict[str, Any] | None = None,
                       form: bool = False, workpiece: Any = None,
                       stated_form: bool = True) -> tuple[Any, Any, Any]:
    """Evaluate contacts, add the task uncertainty, build the report.

    The one function behind every ``cmm measure`` path (the live one calls it too).

    Parameters
    ----------
    program : Program
    contacts : mapping of feature name -> Contacts
    config : CmmConfig
        What the CMM measured with (its population is the Monte Carlo's).
    probe : TouchProbe
    machines : int
        Monte Carlo machines (0: no uncertainty, decisions undecided).
    mc_seed : int
    noise_sigma : float, m
    info : dict
        Program, workpiece, machine... (merged into the report's JSON).
    form : bool
        Include the part's form as measured (``task_monte_carlo(form_rms=...)``).
    workpiece : Workpiece, optional
        The part; its features' forms are the stated form where the program's nominals
        state none.
    stated_form : bool
        Include the stated form (``task_monte_carlo(form=stated_forms(program,
        workpiece))``).

    Returns
    -------
    report : MeasurementReport
    measurement : Measurement
    task : TaskMonteCarlo or None
    """
    from ..core.measure.evaluation import measure
    from ..core.measure.report import build_report
    from ..core.measure.taskcoverage import form_rms_of
    from ..core.measure.taskform import stated_forms
    from ..core.measure.taskmc import STREAM_MEASURE, budget_lines, task_monte_carlo
    meas = measure(program, contacts)
    task = None
    info = dict(info or {})
    if machines:
        if machines < 10:
            raise CliError(f'--machines must be 0 or >= 10, got {machines}')
        task = task_monte_carlo(program, config, probe, machines=machines,
                                rng=np.random.default_rng([mc_seed, STREAM_MEASURE + 1]),
                                noise_sigma=noise_sigma,
                                form_rms=form_rms_of(meas) if form else None,
                                form=stated_forms(program, workpiece) if stated_form else None)
        info['uncertainty'] = {'method': 'task Monte Carlo (virtual CMM, ISO 15530-4)',
                               'population': task.population.label, 'machines': machines,
                               'mc_seed': mc_seed, 'noise_sigma': noise_sigma, 'k': 2.0,
                               'form_sigma': task.form_sigma,
                               'stated_form': list(task.stated_form),
                               'budget': budget_lines(task)}
    info['not_found'] = meas.not_found
    if meas.part_frame is not None:
        info['part_frame'] = {'rotation': np.asarray(meas.part_frame.rotation),
                              'origin': np.asarray(meas.part_frame.origin)}
    info['features'] = {name: {'kind': f.kind, 'planned': f.n_planned, 'found': f.n_found,
                               'form': (None if f.fit is None else float(np.asarray(f.fit.form))),
                               'refused': f.error or None}
                        for name, f in meas.fits.items()}
    rep = build_report(meas.results, None if task is None else task.by_name(), info)
    return rep, meas, task


def _program(path: Path) -> Program:
    try:
        return load_program(path)
    except ProgramError as exc:
        raise CliError(f'{path}: {exc}') from None


def _workpiece(path: Path | None, required: bool) -> Any:
    if path is None:
        if required:
            raise CliError('--simulate needs --workpiece W.yaml (the part on the machine)')
        return None
    from ..core.measure.workpiece import load_workpiece
    try:
        return load_workpiece(path)
    except ValueError as exc:
        raise CliError(f'{path}: {exc}') from None


def write_probing_bag(path: Path, program: Program, run: Any, config: Any, *,
                      overwrite: bool = False) -> None:
    """Record a simulated run as a live one is recorded: one ``probe/request`` per feature
    (its planned points), one ``probe/trigger`` row per point (what ``--from-bag``
    reads). Stamps: 1 s per request from t = 1 s, 1 ms per point."""
    from ..bag.probing import (
        CLOUD_TYPE,
        REQUEST_TOPIC,
        TRIGGER_TOPIC,
        encode_request,
        encode_trigger,
    )
    from ..bag.writer import BagWriter, make_session_config
    from ..core.measure.planning import plan
    with BagWriter(path, overwrite=overwrite, session_config=make_session_config(config)) as bag:
        bag.add_topic(REQUEST_TOPIC, CLOUD_TYPE)
        bag.add_topic(TRIGGER_TOPIC, CLOUD_TYPE)
        for k, fp in enumerate(plan(program)):
            req = (k + 1) * 1_000_000_000
            bag.write(REQUEST_TOPIC, encode_request(req, fp.points, fp.normals), req)
            legs, outcome = run.legs[fp.name], run.outcomes[fp.name]
            for i in range(fp.points.shape[0]):
                t = req + (i + 1) * 1_000_000
                bag.write(TRIGGER_TOPIC, encode_trigger(t, legs[i], -fp.normals[i], i, req,
                                                        int(outcome[i])), t)


# ---------------------------------------------------------------------- bag input
#: A recorded request point matches a planned point within this distance, m.
MATCH_TOLERANCE = 1e-9


def contacts_from_bag(path: Path, program: Program, config: Any, probe: Any
                      ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The program's contacts from the ``probe/request`` and ``probe/trigger`` of a bag.

    Each trigger row is matched, through its request stamp and index, to the recorded
    nominal point of its request, and that point to the program's planned point (within
    :data:`MATCH_TOLERANCE`); its latched readings become a tip centre with
    ``config``'s geometry (forward kinematics), compensated with the probe's effective
    tip radius. Rows of other requests are counted and left out; a point probed twice
    keeps its last contact; a planned point without a contact row is NaN (not found).
    """
    from ..bag.probing import ProbeCloudError, read_probe_requests, read_probe_triggers
    from ..bag.scan import BagReadError
    from ..core.measure.planning import Contacts, plan
    from ..core.measure.taskpopulation import effective_tip_radius
    from ..core.model.kinematics import forward_masked
    if not path.is_file():
        raise CliError(f'--from-bag {path}: no such file')
    try:
        requests = read_probe_requests(path)
        trig = read_probe_triggers(path)
    except (BagReadError, ProbeCloudError) as exc:
        raise CliError(f'{path}: {exc}') from None
    if not len(trig):
        raise CliError(f'{path}: no probe/trigger rows (not a probing run?)')
    plans = plan(program)
    planned = np.concatenate([p.points for p in plans])
    owner = np.concatenate([np.full(p.points.shape[0], i) for i, p in enumerate(plans)])
    local = np.concatenate([np.arange(p.points.shape[0]) for p in plans])
    centres = [np.full(p.points.shape, np.nan) for p in plans]
    dirs = [-p.normals.copy() for p in plans]
    counts = {'rows': len(trig), 'contact': 0, 'surface_not_found': 0, 'collision': 0,
              'refused': 0, 'not_in_program': 0, 'no_request': 0, 'repeated': 0}
    names = ('contact', 'surface_not_found', 'collision', 'refused')
    seen: set[tuple[int, int]] = set()
    ok = trig.outcome == 0
    legs_ok = np.where(ok[:, None] & np.isfinite(trig.legs), trig.legs, np.nan)
    pts = np.full(trig.legs.shape, np.nan)
    good = np.isfinite(legs_ok).all(axis=1)
    if good.any():
        xyz, valid = forward_masked(legs_ok[good], config.geometry)
        pts[good] = np.where(valid[:, None], xyz, np.nan)
    for k in range(len(trig)):
        oc = int(trig.outcome[k])
        counts[names[oc] if 0 <= oc < 4 else 'refused'] += 1
        req = requests.get(int(trig.request_ns[k]))
        if req is None or not 0 <= int(trig.index[k]) < req[0].shape[0]:
            counts['no_request'] += 1
            continue
        nominal = req[0][int(trig.index[k])]
        dist = np.linalg.norm(planned - nominal, axis=1)
        j = int(np.argmin(dist))
        if dist[j] > MATCH_TOLERANCE:
            counts['not_in_program'] += 1
            continue
        f, i = int(owner[j]), int(local[j])
        if (f, i) in seen:
            counts['repeated'] += 1
        seen.add((f, i))
        centres[f][i] = pts[k] if oc == 0 else np.nan
        if np.isfinite(trig.directions[k]).all():
            dirs[f][i] = trig.directions[k]
    r = effective_tip_radius(probe)
    contacts = {p.name: Contacts(centres[i], dirs[i], r) for i, p in enumerate(plans)}
    counts['planned_without_row'] = int(planned.shape[0] - len(seen))
    return contacts, {'rows': counts}


# ------------------------------------------------------------------------ measure
def _measure(args: argparse.Namespace) -> int:
    """Probe every feature of a measurement program, fit it, evaluate every
    characteristic with its task-specific uncertainty (virtual CMM) and ISO 14253-1
    decision; --simulate on the seeded virtual machine (no ROS), --from-bag from a
    recorded run, else the live stack."""
    if args.simulate and args.from_bag is not None:
        raise CliError('give --simulate or --from-bag, not both')
    prog = _program(args.program)
    cfg = config_from_args(args, live=True)
    cfg_file = config_path(args, live=True)
    probe = load_probe(cfg_file)
    live = not args.simulate and args.from_bag is None
    wp = _workpiece(args.workpiece, required=args.simulate)
    info: dict[str, Any] = {
        'program': {'name': prog.name, 'file': str(args.program), 'points': prog.n_points},
        'workpiece': None if args.workpiece is None else {
            'name': getattr(wp, 'name', ''), 'file': str(args.workpiece)},
        'configuration': {'file': None if cfg_file is None else str(cfg_file),
                          'covariance': cfg.convention_text},
        'probe': {'tip_radius': float(probe.tip_radius),
                  'effective_tip_radius': float(probe.effective_tip_radius)}}
    truth = None
    if live:
        try:
            from ..session.measure import run_live
        except ImportError:
            raise CliError('live measuring not available: use --simulate') from None
        res = run_live(prog, args.workpiece, cfg, args.machine_seed, args.bag_out,
                       probe=probe_parameters(cfg_file), noise_sigma=args.noise)
        contacts = res.contacts
        info['machine'] = {'source': 'live stack', 'seed': res.seed,
                           'bag': None if res.bag is None else str(res.bag),
                           'elapsed_s': res.elapsed}
        info['outcomes'] = dict(res.counts)
    elif args.simulate:
        from ..core.measure.simrun import simulate_run, true_values
        from ..core.measure.taskmc import STREAM_MEASURE
        true, _, source = true_machine(args, cfg)
        run = simulate_run(prog, wp, true, cfg.geometry, probe,
                           np.random.default_rng([args.machine_seed, STREAM_MEASURE]),
                           noise_sigma=args.noise)
        contacts = run.contacts
        info['machine'] = {'source': 'simulate (core, no ROS)', 'seed': args.machine_seed,
                           'drawn_from': source, 'noise_sigma': args.noise,
                           'clearance_z': run.clearance_z}
        info['outcomes'] = {'surface_not_found': run.not_found, 'collision': run.collisions}
        try:  # the simulator knows the truth when the part has every programmed feature
            truth = true_values(prog, wp, float(probe.tip_radius), cfg.geometry)
        except (KeyError, ValueError):
            truth = None
        if args.bag_out is not None:
            write_probing_bag(args.bag_out, prog, run, cfg,
                              overwrite=bool(getattr(args, 'overwrite', False)))
    else:
        contacts, bag_info = contacts_from_bag(args.from_bag, prog, cfg, probe)
        info['machine'] = {'source': 'bag', 'bag': str(args.from_bag), **bag_info}
    rep, meas, _ = report_measurement(prog, contacts, cfg, probe, machines=args.machines,
                                      mc_seed=args.mc_seed, noise_sigma=args.noise, info=info,
                                      form=args.form, workpiece=wp,
                                      stated_form=args.stated_form)
    if truth is not None:  # the simulator knows the truth: shown, never used
        info_truth = {c.name: float(t) for c, t in zip(prog.characteristics, truth,
                                                       strict=True)}
        rep.info['truth'] = info_truth
    outcomes = info.get('outcomes', {})
    print(f'program {prog.name!r}: {prog.n_points} points, {meas.not_found} without contact'
          + (' (' + ', '.join(f'{v} {k}' for k, v in outcomes.items() if k != 'contact') + ')'
             if outcomes else '') + f'; {info["machine"]["source"]}')
    print(rep.table())
    for line in rep.info.get('uncertainty', {}).get('budget', []):
        print(f'  U (k = 2) covers {line}')
    if args.json is not None:
        args.json.write_text(json.dumps(to_jsonable(rep.to_dict()), indent=2) + '\n')
    if args.csv is not None:
        args.csv.write_text(rep.to_csv())
    if args.plot is not None:
        from ..core.measure.report import plot_deviations
        plot_deviations(rep, args.plot, title=f'{prog.name}: deviations, U (k = 2)')
    refused = [f for f in meas.fits.values() if f.fit is None]
    return 1 if refused else 0


# ----------------------------------------------------------------------- coverage
def _coverage(args: argparse.Namespace) -> int:
    """Measure the workpiece on N seeded virtual machines (each drawn as
    interferometer_node draws it) and count how often each size, distance and angle
    characteristic's 95 % interval (task Monte Carlo) holds its true value, before and
    after calibration."""
    from ..core.measure.taskcoverage import measure_coverage
    from ..core.measure.taskmc import budget_lines
    if args.machines_tested < 1 or args.first_seed < 0:
        raise CliError('--machines-tested must be >= 1 and --first-seed >= 0')
    if args.machines < 10:
        raise CliError(f'--machines must be >= 10, got {args.machines}')
    prog = _program(args.program)
    cfg = config_from_args(args, live=True)
    if cfg.covariance is not None:
        raise CliError('measure-coverage takes the nominal configuration (the machines are '
                       'drawn from its tolerances; "after" calibrates each one)')
    probe = load_probe(config_path(args, live=True))
    wp = _workpiece(args.workpiece, required=True)
    seeds = range(args.first_seed, args.first_seed + args.machines_tested)
    art = None
    if args.which in ('after', 'both'):
        from ..core.calibration.artifact import load_artifact
        from ._common import DEFAULT_ARTIFACT
        art = load_artifact(DEFAULT_ARTIFACT)
    out: dict[str, Any] = {'program': str(args.program), 'workpiece': str(args.workpiece),
                           'mc_machines': args.machines, 'results': []}
    lines = []
    for which in (('before', 'after') if args.which == 'both' else (args.which,)):
        cov = measure_coverage(prog, wp, cfg, probe, seeds, calibrated=which == 'after',
                               machines=args.machines, mc_seed=args.mc_seed,
                               noise_sigma=args.noise, artifact=art, form=args.form,
                               stated=args.stated_form, drawn_parts=not args.same_part,
                               progress=lambda s, w=which: progress(s, desc=w,
                                                                    total=len(seeds)))
        out['results'].append(cov.summary())
        rows = []
        for r in cov.rows:
            scale, unit = (1e6, 'um') if r.unit == 'm' else (1e6, 'urad')
            rows.append((r.name, r.kind, f'{r.U * scale:.4f} {unit}',
                         f'{r.rms_error * scale:.4f} {unit}', f'{r.inside}/{r.machines}',
                         f'{100 * r.fraction:.1f} %',
                         f'[{100 * r.low:.1f}, {100 * r.high:.1f}] %'))
        lines.append(f'{cov.label}: {len(cov.seeds)} machines (seeds {cov.seeds[0]}..'
                     f'{cov.seeds[-1]}), task Monte Carlo {args.machines} machines, '
                     f'{cov.not_found} points without surface; '
                     + ('the workpiece itself on every machine' if args.same_part
                        else 'a part of the stated form drawn per machine'))
        lines.append('U: ' + '; '.join(budget_lines(cov.task)))
        lines.append(table(('characteristic', 'kind', 'U (k=2)', 'RMS error', 'inside',
                            'coverage', '95 % CI'), rows))
        lines.append('')
    print('\n'.join(lines).rstrip())
    if args.json is not None:
        args.json.write_text(json.dumps(to_jsonable(out), indent=2) + '\n')
    bad = [r for res in out['results'] for r in res['rows']
           if not (math.isfinite(r['fraction']) and 0.93 <= r['fraction'] <= 0.98)]
    return 1 if bad else 0


# ------------------------------------------------------- acceptance-test probing part
def probing_test_report(args: argparse.Namespace, models: Any, true: Any
                        ) -> tuple[list[str], dict[str, Any]]:
    """The ISO 10360-5 probing test of ``cmm acceptance-test``, beside its E0 test.

    Every model of the acceptance test (nominal = before calibration, ``--config`` =
    after, the true geometry = the noise floor) measures the 25 points of the reference
    sphere on the same virtual machine ``true`` (same random stream per model, as E0).

    Returns
    -------
    lines : list of str
        The table (um).
    data : dict
        JSON-ready results per model (SI).
    """
    from ..core.measure.probing_test import STREAM_PROBING_TEST, run_probing_test
    probe = load_probe(getattr(args, 'config', None))
    noise = float(getattr(args, 'noise', 1e-9))
    rows, data = [], {}
    for name, model in models:
        rng = np.random.default_rng([int(args.seed), STREAM_PROBING_TEST])
        r = run_probing_test(model, true, probe, rng, noise_sigma=noise)
        data[name] = r.summary()
        rows.append((name, f'{r.form * 1e6:.4f}', f'{r.size_error * 1e6:+.4f}',
                     'PASS' if r.passed else 'FAIL'))
    first = next(iter(data.values()))
    lines = ['', f'virtual ISO 10360-5 probing test: 25 points on a '
                 f'{first["reference_diameter"] * 1e3:g} mm reference sphere, probe tip '
                 f'{probe.tip_radius * 1e3:g} mm (MPE_PFTU {first["mpe_PFTU"] * 1e6:g} um, '
                 f'MPE_PSTU {first["mpe_PSTU"] * 1e6:g} um)',
             table(('model', 'P_FTU um', 'P_STU um', 'result'), rows)]
    return lines, data
