"""``cmm calibrate`` and ``cmm calibration-plan`` (``cmm acceptance-test``: :mod:`.acceptance`).

* ``cmm calibrate BAG --artifact FILE --plan PLAN``: identify the machine from a
  recorded artifact session (offline reading of the MCAP file).
* ``cmm calibrate --simulate --seed S --artifact FILE``: the same, on probing data
  generated directly with the pure simulator (the seeded virtual machine of
  ``interferometer_node``), with a held-out validation artifact before and after.
* ``cmm calibration-plan --artifact FILE --seed S --out PLAN``: a session plan that
  probes the artifact in five placements of the seeded virtual set-up.
"""

from __future__ import annotations

import argparse
import math
import os
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..core.calibration.acceptance import measure_artifact
from ..core.calibration.artifact import (
    Artifact,
    ArtifactError,
    Plan,
    Pose,
    load_artifact,
    load_plan,
    make_plan,
    plan_from_targets,
    standard_plate_poses,
)
from ..core.calibration.fit import DATUM, PRIOR_TEXT, CalibrationResult, identify
from ..core.calibration.machine import (
    MACHINE_PARAMETER_NAMES,
    MAPPING,
    CalibrationError,
    machine_vector,
)
from ..core.calibration.misfit import (
    misfit_test,
    recorded_dwell_sigma,
    widen,
)
from ..core.calibration.probing_data import (
    STREAM_VALIDATION,
    ProbingData,
    virtual_machine,
    virtual_setup,
)
from ..core.model.config import COVARIANCE_FLOOR, CmmConfig, covariance_ratio
from ..core.model.geometry import Geometry
from ..core.model.kinematics import KinematicsError, forward
from ..core.uncertainty.coverage import simulated_probing
from ._common import (
    ARTIFACTS,
    CliError,
    add_command,
    add_simulation_arguments,
    config_from_args,
    emit,
)
from ._common import table as make_table

DEFAULT_VALIDATION = ARTIFACTS / 'validation_cube_3x3x3_35mm.yaml'
#: Placement of the validation artifact (rotated 20 deg about z, tilted 3 deg about x).
VALIDATION_POSE = Pose((0.05, 0.0, math.radians(20.0)), (0.003, -0.002, 0.400))
#: Interferometer rate assumed to turn a plan's dwell into samples, Hz.
RATE_HZ = 1000.0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub, 'calibrate', _calibrate, plot=True,
        help='identify the kinematic parameters from an artifact session')
    p.add_argument('bag', nargs='?', type=Path, help='recorded session (MCAP file)')
    add_simulation_arguments(
        p, artifact='artifact description (default: config/artifacts/ball_plate_5x5_20mm)')
    p.add_argument('--plan', type=Path, metavar='FILE',
                   help='the session plan (labels targets with placement/sphere); default: '
                        'the plan embedded in the bag\'s session configuration')
    p.add_argument('--simulate', action='store_true',
                   help='no bag: probe the artifact on the pure simulator (virtual machine '
                        'of --seed, 5 placements) and validate on a held-out artifact')
    add_simulation_arguments(
        p, seed='virtual machine seed (--simulate)',
        samples='interferometer samples averaged per probed sphere (--simulate)',
        noise='interferometer noise per sample, m (--simulate; default 1e-9)')
    p.add_argument('--validation-artifact', type=Path, default=DEFAULT_VALIDATION,
                   metavar='FILE', help='held-out artifact measured before/after (--simulate)')
    p.add_argument('--out', type=Path, metavar='FILE.yaml',
                   help='write the calibrated parameters file (geometry and the full 15x15 '
                        'posterior covariance as tolerance.covariance; every node and cmm '
                        'command loads it as it is) and the report FILE.covariance.yaml')
    p.add_argument('--no-prior', action='store_true',
                   help='the plain least-squares fit with an inner-constraint datum instead of '
                        'the MAP fit with the tolerance prior (the default); its covariance '
                        'has zero variance along the three gauge directions')
    p.add_argument('--artifact-error-scale', type=float, default=1.0, metavar='F',
                   help='--simulate: the artifact\'s true errors are F times its certificate '
                        '(default 1), to test the fit check')
    p.add_argument('--strict', action='store_true',
                   help='refuse (exit 2, nothing written) a fit whose residuals are '
                        'significantly larger than the stated uncertainties predict, instead '
                        'of widening its covariance by the Birge ratio squared')

    p = add_command(sub, 'calibration-plan', _plan, config=False, output=False,
                    simulation={'artifact': '', 'seed': 'seed of the virtual set-up'},
                    help='write a session plan probing an artifact in 5 placements')
    p.add_argument('--dwell', type=float, default=0.3, help='dwell per sphere, s')
    p.add_argument('--out', type=Path, required=True, metavar='PLAN.yaml')


# ------------------------------------------------------------------ bag input
#: A dwell whose mean readings put the probe (nominal kinematics) farther than this from
#: its labelled target is not that target's dwell (the plate pitch is 20 mm; the session
#: itself counts a target arrived within 20 um): it is not used, and counted.
LABEL_GATE = 1e-3


def probing_data_from_bag(bag: Path, plan: Plan, *, match_tolerance: float = 1e-6,
                          geometry: Geometry | None = None) -> ProbingData:
    """The bag adapter: recorded readings + measured targets -> :class:`ProbingData`.

    A session bag holds its per-target outcomes (``cmm_ros.session_results``,
    :func:`cmm_ros.session.report.results_record`): each measured target's dwell window
    on the sample clock. Its readings are the ``/joint_states`` samples stamped in that
    window (:func:`cmm_ros.core.calibration.fit.window_means`); a target that was accepted but
    never measured (not arrived, the time limit) is not used, and counted. A bag without
    that record (older recordings) falls back to ``/target/accepted`` receive times and
    the settled tail of each window (:func:`cmm_ros.core.calibration.fit.dwell_means`).

    Each target is labelled with the plan's (placement, sphere) by position (within
    ``match_tolerance``, m; targets not in the plan are not used). With ``geometry``, a
    dwell whose nominal forward kinematics lies farther than :data:`LABEL_GATE` from its
    label is not used either (it was not at that sphere). Target positions are labels and
    that check only, never measurements. ``truth`` counts what was and was not used.

    A dwell's sigma (its scatter ``s / sqrt(n)``) is floored at the session's recorded noise,
    else widened by a Student factor (:func:`cmm_ros.core.calibration.misfit.recorded_dwell_sigma`,
    ``truth['dwell_sigma']``).
    """
    from ..bag.info import bag_info
    from ..bag.reader import read_probe_points
    from ..bag.scan import BagReadError
    from ..bag.stream import dwell_means_from_bag, window_means_from_bag
    from ..session.report import RESULTS_METADATA_NAME, parse_results_record
    try:
        info = bag_info(bag)
        record = info.records.get(RESULTS_METADATA_NAME)
        tg = None if record is not None else read_probe_points(bag, '/target/accepted')
    except BagReadError as exc:
        raise CliError(str(exc)) from exc
    except (KeyError, ValueError) as exc:
        raise CliError(f'{bag}: cannot read joint_states/target/accepted: {exc}') from exc
    js_topic = info.topics.get('/joint_states')
    if js_topic is None or js_topic.count == 0:
        raise CliError(f'{bag}: no joint_states readings recorded')
    counts: dict[str, int] = {}
    if record is not None:
        try:
            rows = parse_results_record(record)
        except ValueError as exc:
            raise CliError(f'{bag}: {exc}') from exc
        for r in rows:
            counts[r['status']] = counts.get(r['status'], 0) + 1
        rows = [r for r in rows if r['status'] == 'accepted' and r['window_ns'] is not None]
        if not rows:
            raise CliError(f'{bag}: the session measured none of its {sum(counts.values())} '
                           f'targets ({counts})')
        points = np.array([r['point'] for r in rows], dtype=float)
        means, sigma, n_win = _streamed(bag, js_topic.count, window_means_from_bag,
                                        [r['window_ns'] for r in rows])
        windows = 'the session record (cmm_ros.session_results)'
    else:
        assert tg is not None
        if tg.point.shape[0] == 0:
            raise CliError(f'{bag}: no accepted targets recorded')
        points = tg.point
        counts['accepted'] = int(points.shape[0])
        means, sigma, _ok = _streamed(bag, js_topic.count, dwell_means_from_bag,
                                      tg.log_time_ns)
        n_win = None  # the settled tail's length is not kept
        windows = 'target/accepted receive times (no session record)'
    nearest, labelled, settled, at_label = _labels(plan, points, means, match_tolerance,
                                                   geometry)
    use = labelled & settled & at_label
    truth = {'windows': windows, 'targets': counts, 'measured': int(points.shape[0]),
             'used': int(np.count_nonzero(use)),
             'not_in_plan': int(np.count_nonzero(~labelled)),
             'not_settled': int(np.count_nonzero(labelled & ~settled)),
             'not_at_label': int(np.count_nonzero(labelled & settled & ~at_label))}
    if not np.any(use):
        raise CliError(f'{bag}: none of the {points.shape[0]} measured targets matches the '
                       f'plan {plan.name!r} with a settled dwell ({truth})')
    idx = nearest[use]
    data = ProbingData(means[use], sigma[use], plan.pose_index[idx], plan.sphere_index[idx],
                       f'bag {bag}', truth)
    data, truth['dwell_sigma'] = _dwell_sigma(data, info.session_config,
                                              None if n_win is None else np.asarray(n_win)[use])
    return data


def _labels(plan: Plan, points: Any, means: Any, match_tolerance: float,
            geometry: Geometry | None) -> tuple[Any, Any, Any, Any]:
    """Nearest plan target of each measured one (a k-d tree: memory linear in the targets),
    and which are labelled, settled and (with ``geometry``) at their label."""
    from scipy.spatial import cKDTree
    dist, nearest = cKDTree(plan.points).query(points)
    nearest = np.asarray(nearest, dtype=np.intp)
    labelled = (dist <= match_tolerance) & (plan.pose_index[nearest] >= 0)
    settled = np.all(np.isfinite(means), axis=1)
    at_label = np.ones_like(settled)
    if geometry is not None:
        at_label[settled] = [_near_label(m, x, geometry)
                             for m, x in zip(means[settled], points[settled], strict=True)]
    return nearest, labelled, settled, at_label


def _dwell_sigma(data: ProbingData, session: Any, counts: Any) -> tuple[ProbingData, str]:
    """A short dwell's own scatter is itself uncertain: the noise the session recorded
    floors it, else the Student factor widens it (misfit.recorded_dwell_sigma)."""
    kin = (session or {}).get('kinematics')
    noise = kin.get('noise_sigma') if isinstance(kin, dict) else None
    return recorded_dwell_sigma(data, counts,
                                float(noise) if isinstance(noise, (int, float)) else None)


def _streamed(bag: Path, total: int, fn: Any, windows: Any) -> tuple[Any, Any, Any]:
    """Dwell means of ``/joint_states`` read chunk by chunk (:mod:`cmm_ros.bag.stream`:
    memory bounded by the open windows, not the bag), with a progress bar."""
    from ..bag.scan import BagReadError
    from ._common import progress
    with progress(total=total, desc='joint_states', unit='msg', unit_scale=True) as bar:
        try:
            means, sigma, extra, _ = fn(bag, windows, on_messages=bar.update)
        except BagReadError as exc:
            raise CliError(str(exc)) from exc
    return means, sigma, extra


def _near_label(legs: Any, label: Any, geometry: Geometry) -> bool:
    """The nominal forward kinematics of ``legs`` (3,) m is within LABEL_GATE of ``label``."""
    try:
        return bool(np.linalg.norm(forward(legs, geometry) - label) <= LABEL_GATE)
    except KinematicsError:  # lengths no platform position has: not at any sphere
        return False


def bag_use_text(truth: dict[str, Any]) -> str:
    """One line: what of a bag's targets the calibration used, and why not the others."""
    why = [f'{truth[k]} {k.replace("_", " ")}' for k in ('not_in_plan', 'not_settled',
                                                         'not_at_label') if truth.get(k)]
    outcomes = ', '.join(f'{v} {k}' for k, v in truth.get('targets', {}).items())
    return (f'bag: {outcomes}; {truth["used"]} of {truth["measured"]} measured targets used'
            + (f' (not used: {", ".join(why)})' if why else '')
            + f'; windows from {truth["windows"]}'
            + (f'; dwell sigma {truth["dwell_sigma"]}' if truth.get('dwell_sigma') else ''))


def _bag_session(bag: Path) -> dict[str, Any]:
    from ..bag.info import bag_info
    from ..bag.scan import BagReadError
    try:
        info = bag_info(bag)
    except BagReadError as exc:
        raise CliError(str(exc)) from exc
    return dict(info.session_config or {})


def _plan_from_session(session: dict[str, Any], bag: Path) -> Plan:
    """The plan embedded in the session configuration (``plan``: list of targets)."""
    targets = session.get('plan')
    if isinstance(targets, dict):
        targets = targets.get('targets')
    if not isinstance(targets, list) or not targets:
        raise CliError(f'{bag}: the session configuration holds no plan; pass --plan FILE')
    try:
        return plan_from_targets(targets, name=f'plan of {bag.name}', source=str(bag))
    except ArtifactError as exc:
        raise CliError(str(exc)) from exc


# ------------------------------------------------------------------- writing
def covariance_path(out: Path) -> Path:
    """``calibrated.yaml`` -> ``calibrated.covariance.yaml``."""
    return out.with_name(out.stem + '.covariance.yaml')


def loading_refusal(cal: CmmConfig, method: str) -> str | None:
    """Why the nodes would refuse the calibrated configuration ``cal`` of a fit by
    ``method`` (its covariance claims less than
    :data:`~cmm_ros.core.model.config.COVARIANCE_FLOOR` of the tolerances along some
    kinematic direction, as a datum fit's does along the directions its datum fixes), or
    None when they load it."""
    ratio = covariance_ratio(cal)
    if ratio >= COVARIANCE_FLOOR:
        return None
    why = (f'its covariance claims {ratio:.3g} of the tolerances along one kinematic '
           f'direction (at least {COVARIANCE_FLOOR:g} accepted), which the nodes refuse '
           'unless tolerance.allow_implausible_covariance is set')
    if method != 'map':
        why += ('; a datum fit (--no-prior) fixes 3 directions by its datum instead of '
                'measuring them: the MAP fit (without --no-prior) writes a file they load')
    return why


def write_calibration(result: CalibrationResult, config: CmmConfig, out: Path,
                      extra: dict[str, Any]) -> tuple[Path, str | None]:
    """Write the calibrated parameters file and its covariance companion; returns the
    companion's path and why the nodes would refuse the file (None: they load it)."""
    from ._common import to_jsonable
    cal = CmmConfig(result.geometry, config.tolerances, config.convention,
                    config.coverage_factor, result.covariance_canonical)
    cov_file = covariance_path(out)
    fit = ('MAP fit with the tolerance prior' if result.method == 'map'
           else 'least squares with an inner-constraint datum (no prior)')
    refusal = loading_refusal(cal, result.method)
    use = ('use as\n# --config or --params-file.\n' if refusal is None else 'NOT loadable\n'
           + textwrap.fill(f'as it is: {refusal}.', 90, initial_indent='# ',
                           subsequent_indent='# ') + '\n')
    header = (f'# Calibrated cmm_ros parameters (cmm calibrate, {result.source}).\n'
              f'# Geometry identified against artifact {result.artifact!r} ({fit}); {use}'
              '# tolerance.covariance: the 15x15 parameter covariance after calibration\n'
              '# (row-major, canonical order l1..3 Rp1..3 Rf1..3 thp1..3 thf1..3; SI), which\n'
              '# the nodes publish J Lambda J^T from. tolerance.leg..frame_angle are the input\n'
              '# (build) tolerances, kept for reference and for drawing virtual machines.\n'
              f'# Report: {cov_file.name}. Mapping: {MAPPING}.\n')
    mis = extra.get('misfit') or {}
    if mis.get('worse_than_predicted'):
        header += (f"# Fit check: residuals larger than the stated uncertainties predict (Birge "
                   f"ratio {mis['birge_ratio']:.3f}, p = {mis['p_value']:.3g}); the covariance "
                   f"is widened by {mis['covariance_factor']:.3f}.\n")
    out.write_text(header + cal.to_yaml())
    doc = {'cmm_calibration': to_jsonable({
        **result.summary(), 'nominal_parameters': config.to_parameters(),
        'parameters_file': out.name, **extra})}
    cov_file.write_text('# Calibration report and parameter covariance (SI: m, m^2, rad).\n'
                        + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None,
                                         width=120))
    return cov_file, refusal


# ---------------------------------------------------------------- handlers
def load_artifact_file(path: Path) -> Artifact:
    """The artifact described in ``path`` (an ``--artifact`` option); a file that cannot be
    read or is not a valid description is a :class:`CliError` (one line, exit 2)."""
    try:
        return load_artifact(path)
    except ArtifactError as exc:
        raise CliError(str(exc)) from exc


def _um(x: Any) -> Any:
    return np.asarray(x) * 1e6


def _calibrate(args: argparse.Namespace) -> int:
    """MAP estimate of the kinematic parameters jointly with the artifact placements, the
    tolerances as the prior (``--no-prior``: the datum fit, inner constraints); the fit
    checked against its predicted residuals; writes a calibrated parameters file and its
    covariance report.
    """
    cfg = config_from_args(args, live=True)
    art = load_artifact_file(args.artifact)
    extra: dict[str, Any] = {}
    validation: dict[str, Any] | None = None
    true = None
    if args.simulate == (args.bag is not None):
        raise CliError('give either a BAG or --simulate')
    if args.simulate:
        if args.samples < 2:
            raise CliError(f'--samples must be >= 2, got {args.samples}')
        true = virtual_machine(cfg.geometry, cfg.tolerances, args.seed)
        scale = args.artifact_error_scale
        if not (math.isfinite(scale) and scale >= 0):
            raise CliError(f'--artifact-error-scale must be finite and >= 0, got {scale}')
        data = simulated_probing(art, true, args.seed, samples=args.samples,
                                 noise_sigma=args.noise, error_scale=scale)
        extra['simulator'] = {'seed': args.seed, 'samples': args.samples,
                              'artifact_error_scale': scale,
                              'noise_sigma': args.noise, 'true_geometry': true.to_dict()}
    else:
        plan = load_plan(args.plan) if args.plan is not None \
            else _plan_from_session(_bag_session(args.bag), args.bag)
        data = probing_data_from_bag(args.bag, plan, geometry=cfg.geometry)
        session = _bag_session(args.bag)
        extra['bag'] = {'path': str(args.bag), **data.truth,
                        'simulator': session.get('simulator')}
    try:
        result = identify(data, art, cfg.geometry,
                          prior=None if args.no_prior else cfg.parameter_covariance)
    except CalibrationError as exc:
        raise CliError(str(exc)) from exc
    fit_check = misfit_test(result, data, art, cfg.geometry,
                            None if args.no_prior else cfg.parameter_covariance)
    if fit_check.worse and args.strict:
        raise CliError(f'--strict: {fit_check.line()}'.replace(
            '; posterior covariance widened', '; refused, covariance would be widened'))
    result = widen(result, fit_check)
    extra['misfit'] = fit_check.summary()

    if true is not None:
        val = load_artifact_file(args.validation_artifact)
        vref = val.realise(np.random.default_rng([args.seed, STREAM_VALIDATION]))
        validation = {'artifact': val.name, 'pose': {'rotvec': VALIDATION_POSE.rotvec,
                                                     'translation': VALIDATION_POSE.translation}}
        for name, model in (('nominal', cfg.geometry), ('calibrated', result.geometry),
                            ('true', true)):
            chk = measure_artifact(val, VALIDATION_POSE, model, true,
                                   np.random.default_rng([args.seed, STREAM_VALIDATION, 1]),
                                   reference=vref, samples=args.samples, noise_sigma=args.noise)
            validation[name] = {'max_error': chk.max_error, 'rms_error': chk.rms_error}
        extra['validation'] = validation

    files: dict[str, str] = {}
    if args.out is not None:
        cov, refusal = write_calibration(result, cfg, args.out, extra)
        files = {'parameters': str(args.out), 'covariance': str(cov)}
        if refusal is not None:
            files['refused'] = refusal
    if args.plot is not None:
        plot_calibration(result, args.plot)
    text = _calibration_text(result, validation, files,
                             None if true is None else machine_vector(true), fit_check.line())
    if args.bag is not None:
        text = bag_use_text(data.truth) + '\n' + text
    emit(args, text, {**result.summary(), **extra, 'files': files})
    return 0


def _calibration_text(res: CalibrationResult, validation: dict[str, Any] | None,
                      files: dict[str, str], true_m: Any = None,
                      fit_line: str | None = None) -> str:
    sf, sd = res.svd_full, res.svd_datum
    lines = [f'calibration from {res.source}: {res.n_targets} probed spheres of '
             f'{res.artifact!r} in {len(res.poses)} placements ({res.nfev} evaluations)',
             '',
             f"identification Jacobian (9 machine + {6 * len(res.poses)} pose unknowns, "
             'rotations scaled by the artifact extent):',
             f"  without datum: rank {sf['rank']} of {sf['n_unknowns']}, smallest singular "
             'values ' + ', '.join(f'{v:.3g}' for v in sf['singular_values'][-4:]),
             "  null space = x/y translation and z rotation of the frame (gauge), e.g. "
             + ', '.join(f'{k} {v:+.2f}' for k, v in list(sf['null_space'][0].items())[:4])
             if sf['null_space'] else '  null space: none',
             (f"  with datum:    rank {sd['rank']} of {sd['n_unknowns']}, condition number "
              f"{sd['condition']:.4g}" if res.method == 'datum' else
              f"  with the tolerance prior (MAP): rank {sd['rank']} of {sd['n_unknowns']}, "
              f"condition number {sd['condition']:.4g}"),
             f'  datum: {DATUM}' if res.method == 'datum' else f'  {PRIOR_TEXT}', '']
    dev = res.machine - res.machine_nominal
    rows = [(n, res.machine_nominal[i] * 1e3, res.machine[i] * 1e3, dev[i] * 1e6,
             res.sigma[i] * 1e6) for i, n in enumerate(MACHINE_PARAMETER_NAMES)]
    cells: list[tuple[str, ...]] = [
        (r[0], f'{r[1]:.6f}', f'{r[2]:.6f}', f'{r[3]:+.3f}', f'{r[4]:.3f}') for r in rows]
    heads: tuple[str, ...] = ('param', 'nominal mm', 'identified mm', 'dev um', 'u um')
    if true_m is not None:  # simulated: the truth is known
        tdev = (np.asarray(true_m) - res.machine_nominal) * 1e6
        cells = [(*r, f'{tdev[i]:+.3f}', f'{dev[i] * 1e6 - tdev[i]:+.3f}')
                 for i, r in enumerate(cells)]
        heads = (*heads, 'true dev um', 'error um')
    lines.append(make_table(heads, cells))
    lines += ['', f'residuals (readings): RMS {res.residual_rms * 1e9:.1f} nm observed, '
                  f'{res.predicted_residual_rms * 1e9:.1f} nm predicted '
                  f'(noise + artifact uncertainty); nominal geometry: '
                  f'{res.initial_residual_rms * 1e9:.1f} nm']
    if fit_line:
        lines.append(fit_line)
    if validation is not None:
        lines += ['', f"held-out validation artifact {validation['artifact']!r} "
                      '(best-fit rigid, 3-D error of the sphere centres):',
                  make_table(('model', 'max um', 'RMS um'),
                             [(k, validation[k]['max_error'] * 1e6,
                               validation[k]['rms_error'] * 1e6)
                              for k in ('nominal', 'calibrated', 'true')], fmt='{:.4f}')]
    if files:
        lines += ['', f"wrote {files['parameters']} and {files['covariance']}"]
        if files.get('refused'):
            lines.append(f"{files['parameters']} is not loadable by the nodes as it is: "
                         f"{files['refused']}")
    return '\n'.join(lines)


def plot_calibration(res: CalibrationResult, path: Path) -> None:
    """The identification Jacobian's singular values and the reading residuals."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    s = res.svd_full['singular_values']
    ax[0].semilogy(np.arange(1, s.size + 1), s, 'o-', label='without datum')
    ax[0].semilogy(np.arange(1, res.svd_datum['singular_values'].size + 1),
                   res.svd_datum['singular_values'], 'x', label='with datum')
    ax[0].set_xlabel('index')
    ax[0].set_ylabel('singular value (weighted)')
    ax[0].set_title('identification Jacobian')
    ax[0].legend()
    ax[1].hist(res.residuals.reshape(-1) * 1e9, bins=30)
    ax[1].set_xlabel('reading residual, nm')
    ax[1].set_title(f'residuals: RMS {res.residual_rms * 1e9:.1f} nm '
                    f'(pred. {res.predicted_residual_rms * 1e9:.1f})')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def recorded_nominal(config: Path | None) -> CmmConfig | None:
    """The nominal (uncalibrated) configuration a calibrated parameters file was made
    from, as recorded in its report ``<file>.covariance.yaml``; None if there is none."""
    if config is None:
        return None
    cov = covariance_path(Path(config))
    if not cov.is_file():
        return None
    doc = yaml.safe_load(cov.read_text()) or {}
    params = (doc.get('cmm_calibration') or {}).get('nominal_parameters')
    if not isinstance(params, dict):
        return None
    from ..core.model.config import config_from_parameters
    return config_from_parameters(params)


def _plan(args: argparse.Namespace) -> int:
    """Targets = sphere centres of the artifact in 5 placements of the seeded virtual set-up
    (physical positions: placement errors and the artifact's calibration errors included;
    unknown to cmm calibrate).
    """
    art = load_artifact_file(args.artifact)
    if not (math.isfinite(args.dwell) and args.dwell > 0):
        raise CliError(f'--dwell must be > 0 s, got {args.dwell}')
    poses, true_centres = virtual_setup(art, standard_plate_poses(), args.seed)
    rel = os.path.relpath(Path(args.artifact).resolve(), args.out.resolve().parent)
    plan = make_plan(art, poses, dwell=args.dwell, true_centres=true_centres,
                     name=f'{art.name}_5_placements_seed{args.seed}', artifact_file=rel,
                     meta={'generated_by': f'cmm calibration-plan --seed {args.seed}',
                           'note': 'targets are the physical sphere centres of the seeded '
                                   'virtual set-up (placement and artifact errors included)'})
    header = ('# Session plan: probe every sphere of the artifact in 5 placements (point probe:\n'
              '# probing a sphere = moving the probe to its centre). Frame cmm_frame, SI units.\n'
              '# Each target: name pose<k>/sphere<jj> (placement k, sphere jj), point (m), '
              'dwell (s).\n')
    args.out.write_text(header + plan.to_yaml())
    print(f'wrote {args.out}: {plan.points.shape[0]} targets, dwell {args.dwell:g} s')
    return 0
