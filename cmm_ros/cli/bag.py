"""``cmm bag info BAG`` and ``cmm reprocess BAG``: session bags without a ROS graph."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import yaml

from ..bag.info import bag_info
from ..bag.reader import DEFAULT_LIMITS
from ..bag.scan import BagReadError, Limits
from ..core.model.geometry import PRESETS
from ._common import CliError, emit, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser('bag', help='inspect session bags (MCAP)')
    bsub = p.add_subparsers(dest='bag_command', metavar='BAG_COMMAND')
    bsub.required = True
    q = bsub.add_parser('info', help='topics, types, counts, duration, session configuration')
    q.add_argument('bag', type=Path, help='.mcap file')
    q.add_argument('--recover', action='store_true',
                   help='read the complete chunks of a truncated file (killed recorder)')
    q.add_argument('--json', action='store_true', help='machine-readable output, SI units')
    q.add_argument('--no-verify', action='store_true',
                   help='trust the summary: do not read every chunk to check its CRC')
    _limit_args(q)
    q.set_defaults(func=_info)

    r = sub.add_parser('reprocess', help='recompute probe points/covariances from recorded legs')
    r.add_argument('bag', type=Path, help='.mcap session bag')
    r.add_argument('--config', type=Path, metavar='FILE',
                   help='ROS 2 parameters file (default: the configuration embedded in the bag)')
    r.add_argument('--preset', choices=sorted(PRESETS),
                   help='reprocess with a named parameter set instead (with --config: its base)')
    r.add_argument('--out', type=Path, metavar='FILE.mcap|FILE.csv',
                   help='write the recomputed outputs (never overwrites)')
    r.add_argument('--recover', action='store_true',
                   help='accept a truncated bag; skip bad chunks (reported)')
    r.add_argument('--json', action='store_true', help='machine-readable output, SI units')
    _limit_args(r)
    r.set_defaults(func=_reprocess)


def _limit_args(p: argparse.ArgumentParser) -> None:
    p.add_argument('--max-chunk-mib', type=float, default=None, metavar='MIB',
                   help='largest uncompressed chunk read (default '
                        f'{DEFAULT_LIMITS.max_chunk_bytes >> 20} MiB)')
    p.add_argument('--max-message-mib', type=float, default=None, metavar='MIB',
                   help=f'largest message read (default {DEFAULT_LIMITS.max_message_bytes >> 20}'
                        ' MiB)')


def _limits(args: argparse.Namespace) -> Limits:
    try:
        return Limits.from_mib(args.max_chunk_mib, args.max_message_mib)
    except ValueError as exc:
        raise CliError(f'--max-chunk-mib/--max-message-mib: {exc}') from None


def _info(args: argparse.Namespace) -> int:
    try:
        info = bag_info(args.bag, recover=args.recover, verify=not args.no_verify,
                        limits=_limits(args))
    except BagReadError as exc:
        raise CliError(str(exc)) from None
    rows = [(t.name, t.type, t.count, f'{t.count / info.duration_s:.1f}'
             if info.duration_s > 0 else '-') for t in info.topics.values()]
    lines = [f'bag:       {info.path}',
             f'complete:  {"yes" if info.complete else "NO (recovered part only)"}'
             + (f' - {info.error}' if info.error else ''),
             f'profile:   {info.profile}   library: {info.library}',
             f'duration:  {info.duration_s:.3f} s   messages: {info.message_count}   '
             f'chunks: {info.chunk_count}',
             'crc:       ' + ('every chunk read and verified' if info.crc_verified else
                              'NOT verified (--no-verify: the summary was trusted)'),
             *[f'skipped:   {s}' for s in info.skipped], '',
             table(['topic', 'type', 'count', 'rate_hz'], rows), '',
             *_record_lines(info.records), '']
    if info.session_config is not None:
        lines += ['session configuration (cmm_ros.session):',
                  yaml.safe_dump(info.session_config, sort_keys=False).rstrip()]
    else:
        lines.append('no session configuration record')
    data: dict[str, Any] = {
        'path': info.path, 'complete': info.complete, 'error': info.error,
        'profile': info.profile, 'library': info.library, 'duration_s': info.duration_s,
        'start_ns': info.start_ns, 'end_ns': info.end_ns, 'message_count': info.message_count,
        'chunk_count': info.chunk_count, 'crc_verified': info.crc_verified,
        'skipped_chunks': list(info.skipped),
        'topics': {t.name: {'type': t.type, 'count': t.count, 'type_hash': t.type_hash,
                            'offered_qos_profiles': t.offered_qos_profiles}
                   for t in info.topics.values()},
        'session_config': info.session_config, 'records': info.records}
    emit(args, '\n'.join(lines), data)
    return 0


def _record_lines(records: dict[str, dict[str, str]]) -> list[str]:
    """The recorder's loss record and the session's per-target outcomes, one line each."""
    from ..session.report import RESULTS_METADATA_NAME, parse_results_record
    rec = records.get('cmm_ros.recording')
    if rec is None:
        lines = ['recording: no loss record (not written by session_recorder)']
    else:
        try:
            per_topic = yaml.safe_load(rec.get('yaml') or '{}') or {}
        except yaml.YAMLError:
            per_topic = {}
        if not isinstance(per_topic, dict):
            per_topic = {}
        lost = {t: v.get('lost') for t, v in per_topic.items()
                if isinstance(v, dict) and v.get('lost')}
        lines = ['recording: complete, 0 lost' if rec.get('complete') == 'true'
                 else f'recording: PARTIAL, {rec.get("lost_total", "?")} messages lost'
                 + ''.join(f', {t} {n}' for t, n in lost.items())]
        late = {t: v.get('before_first') for t, v in per_topic.items()
                if isinstance(v, dict) and v.get('before_first')}
        if late:
            lines.append('recording: streams that begin after their publisher\'s first '
                         'message (sent before the first one recorded): '
                         + ', '.join(f'{t} {n}' for t, n in late.items()))
    res = records.get(RESULTS_METADATA_NAME)
    if res is not None:
        try:
            rows = parse_results_record(res)
        except ValueError as exc:
            lines.append(f'session targets: unreadable record ({exc})')
        else:
            counts: dict[str, int] = {}
            for r in rows:
                counts[r['status']] = counts.get(r['status'], 0) + 1
            lines.append(f'session targets: {len(rows)}: '
                         + ', '.join(f'{v} {k}' for k, v in counts.items()))
    return lines


def _reprocess(args: argparse.Namespace) -> int:
    from ..bag.reprocess import reprocess_bag
    from ..core.model.config_file import load_config
    from ._common import progress

    cfg = (load_config(args.config, preset_name=args.preset)
           if args.config is not None or args.preset is not None else None)
    if args.out is not None and args.out.suffix not in ('.mcap', '.csv'):
        raise CliError(f'--out must end in .mcap or .csv, got {args.out}')
    if args.out is not None and (args.out.exists() or args.out.is_symlink()):
        raise CliError(f'{args.out} exists (or is a symlink); refusing to overwrite it')
    # streams: bounded memory whatever the bag size, the outputs written as computed
    with progress(total=None, desc='reprocess', unit='msg', unit_scale=True,
                  disable=None if not getattr(args, 'json', False) else True) as bar:
        def on_progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        try:
            rep = reprocess_bag(args.bag, cfg, recover=args.recover, limits=_limits(args),
                                config_source=(str(args.config) if args.config
                                               else f'preset {args.preset}' if args.preset
                                               else None),
                                keep_arrays=False, out=args.out, on_progress=on_progress)
        except BagReadError as exc:
            raise CliError(str(exc)) from None
    data = rep.to_dict()
    data['out'] = str(args.out) if args.out else None
    lines = [f'bag:     {args.bag}', f'config:  {rep.config_source}',
             f'samples: {data["n_samples"]} ({data["n_valid"]} valid)']
    d = rep.difference
    if d is None:
        lines.append('no recorded probe/point topic to compare with')
    else:
        lines += [f'compared with recorded /probe/point: {d.n_matched} samples matched by stamp'
                  f' ({d.n_recomputed_only} only recomputed, {d.n_recorded_only} only recorded)',
                  f'difference: max {d.max_m * 1e6:.6f} um   rms {d.rms_m * 1e6:.6f} um   '
                  'mean xyz [' + ', '.join(f'{v * 1e6:.4f}' for v in d.mean_xyz_m) + '] um']
    e = rep.explanation
    if e:
        if e['changed_parameters']:
            lines.append('parameters changed vs the recording: ' + ', '.join(
                f'{k} {v:+.3e}' for k, v in e['changed_parameters'].items()))
            lines.append(f'first-order prediction J*dtheta: max {e["predicted_max_m"] * 1e6:.6f}'
                         f' um, rms {e["predicted_rms_m"] * 1e6:.6f} um; unexplained residual '
                         f'max {e.get("residual_max_m", 0.0) * 1e6:.6f} um')
        else:
            lines.append('same geometry as the recording (difference is rounding only)')
    if rep.covariance_max_rel is not None:
        lines.append(f'position covariance vs recorded /probe/pose: max relative difference '
                     f'{rep.covariance_max_rel:.3e}')
    lines += [f'skipped: {s}' for s in rep.skipped]
    if args.out is not None:
        lines.append(f'wrote {args.out}')
    emit(args, '\n'.join(lines), data)
    return 0
