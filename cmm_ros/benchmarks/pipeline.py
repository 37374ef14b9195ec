"""``cmm bench --suite batch``: batched high-rate mode, driver -> kinematics -> recorder.

``interferometer_node`` in block mode (``block.size`` samples per
``joint_states_block`` PointCloud2) -> ``kinematics_node`` (one vectorised
``KinematicsModel.solve`` per block -> ``probe/points_block``) -> session recorder
(MCAP, both block topics). The driver runs for ``--batch-duration`` s and is then
stopped; the chain is drained (bounded) and every count is compared: samples the
driver published, samples the kinematics node solved, blocks the recorder wrote per
topic. Zero loss means all of them agree. ``--batch-where multiprocess`` runs the
three as separate processes (loopback) and counts from the bag with an independent
reader (``mcap``); ``inprocess`` runs them on one SingleThreadedExecutor.
Multi-process runs also report the last block's lag (recorder receive time of the last
``probe/points_block`` minus the time that block was due): it stays at about one
block's processing time when the chain keeps up with the rate, and grows with the
duration when it does not. End to end (N / (last block recorded - first sample)) is
below the offered rate by construction (one block period plus that lag). They also
report each process's CPU time per sample (``/proc/<pid>/stat``, all threads, start-up
left out), the figure that does not depend on the other load the way throughput does.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from ..nodes.processes import Proc, exe, spin_for
from . import NumberOption
from ._ros import kin_overrides, kin_ros_args, machine_info, make_executor, median, start_run

SUITE_NAME = 'batch'

TOPICS = ('/joint_states_block', '/probe/points_block')


RATE = NumberOption('--batch-rate', float, 1e6, 1.0, 1e7, unit='Hz', help='leg sample rate, Hz')
DURATION = NumberOption('--batch-duration', float, 3.0, 0.1, 30.0, unit='s',
                        help='seconds the driver publishes per run')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('batch suite')
    RATE.add(g)
    g.add_argument('--block-sizes', default='1000,10000',
                   help='samples per block, comma separated (default 1000,10000)')
    DURATION.add(g)
    g.add_argument('--batch-where', default='inprocess,multiprocess',
                   help='inprocess and/or multiprocess (default both)')
    g.add_argument('--batch-compression', default='lz4',
                   help="recorder chunk compression, comma separated: zstd, lz4, none "
                        "(default lz4)")


def _count_bag(path: Path) -> dict[str, dict[str, int]]:
    """Messages and samples (PointCloud2 width) per block topic, read with ``mcap`` directly
    (the recorder's own /tf_static and any other topic are left out)."""
    import struct

    from mcap.reader import make_reader
    out: dict[str, dict[str, int]] = {}
    with open(path, 'rb') as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is None or schema.name != 'sensor_msgs/msg/PointCloud2':
                continue
            d = out.setdefault(channel.topic, {'messages': 0, 'samples': 0,
                                               'first_ns': 2**63, 'last_ns': 0,
                                               'last_log_ns': 0})
            d['messages'] += 1
            d['last_log_ns'] = max(d['last_log_ns'], message.log_time)
            data = message.data
            sec, nsec = struct.unpack_from('<iI', data, 4)
            st = sec * 1_000_000_000 + nsec
            d['first_ns'] = min(d['first_ns'], st)
            d['last_ns'] = max(d['last_ns'], st)
            # CDR: header (sec, nanosec, frame_id string), then height, width
            flen = struct.unpack_from('<I', data, 12)[0]
            off = 16 + flen
            off += (-off) % 4
            _, width = struct.unpack_from('<II', data, off)
            d['samples'] += width
    return out


def run_inprocess(rate: float, block: int, duration: float, bag: Path,
                  compression: str = 'zstd', drain_timeout: float = 20.0) -> dict[str, Any]:
    from rclpy.parameter import Parameter

    from ..nodes.interferometer_node import InterferometerNode
    from ..nodes.kinematics_node import KinematicsNode
    from ..nodes.recorder_node import SessionRecorder
    from ..session.stack import Stack

    # few messages per second in block mode: the executor's per-callback cost does not
    # matter; the EventsExecutor fails on the recorder's raw subscriptions (SystemError)
    with Stack('single') as stack:
        ctx, ex = stack.context, stack.executor
        rec = stack.add(SessionRecorder(bag, {t: 'sensor_msgs/msg/PointCloud2' for t in TOPICS},
                                        context=ctx, depth=1000, compression=compression))
        kin = stack.add(KinematicsNode(context=ctx, parameter_overrides=[
            *kin_overrides(), Parameter('block.enabled', value=True)]))
        spin_for(ex, 0.3)
        src = stack.add(InterferometerNode(context=ctx, parameter_overrides=[
            Parameter('rate_hz', value=float(rate)), Parameter('block.size', value=block),
            Parameter('simulator.true_geometry', value='nominal')]))
        t0 = time.monotonic()
        spin_for(ex, duration)
        src.stop()  # stop the driver, then drain
        t_pub = time.monotonic() - t0
        published = src.diagnostics.count
        end = time.monotonic() + drain_timeout
        while time.monotonic() < end:
            c = rec.counts
            if all(c.get(t, 0) * block >= published for t in TOPICS):
                break
            spin_for(ex, 0.1)
        t_all = time.monotonic() - t0
        counts = rec.close()
        return {'published': published, 'solved': kin.block_samples,
                'recorded_messages': {t: counts.get(t, 0) for t in TOPICS},
                'recorded_samples': {t: counts.get(t, 0) * block for t in TOPICS},
                'publish_seconds': t_pub, 'total_seconds': t_all,
                'skipped': src.samples_skipped}


def _cpu_s(proc: Proc) -> float:
    """CPU time (utime + stime, all threads) a child process has used so far, s; NaN once
    it has exited (``/proc/<pid>/stat``, Linux)."""
    try:
        with open(f'/proc/{proc.pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return float('nan')


def _wait_drained(ex: Any, bag: Path, quiet: float = 1.5, timeout: float = 60.0) -> None:
    """Until the recorder's file (flushed every 0.5 s) stopped growing for ``quiet`` s."""
    from ..nodes.processes import spin_until
    last, still, end = -1, time.monotonic(), time.monotonic() + timeout
    while time.monotonic() < end:
        size = bag.stat().st_size if bag.exists() else 0
        if size != last:
            last, still = size, time.monotonic()
        elif time.monotonic() - still > quiet:
            return
        spin_until(ex, lambda: False, 0.25)


def _bag_figures(bag: Path, block: int, rate: float) -> dict[str, Any]:
    """Counts, stamp span, end to end time and last-block lag from the bag (``mcap``)."""
    counts = _count_bag(bag)
    legs, probe = counts.get(TOPICS[0], {}), counts.get(TOPICS[1], {})
    both = bool(legs and probe)
    # end to end: first sample time -> the recorder received the last probe block; lag of
    # the last block: recorded minus the time its last sample was due, bounded (about one
    # block's processing) when the chain keeps up, growing with the duration when not
    return {'stamp_span_s': (legs['last_ns'] - legs['first_ns']) * 1e-9 if legs else 0.0,
            'end_to_end_s': (probe['last_log_ns'] - legs['first_ns']) * 1e-9 if both else 0.0,
            'last_block_lag_s': ((probe['last_log_ns'] - legs['last_ns']) * 1e-9 - block / rate
                                 if both else 0.0),
            'recorded_messages': {t: counts.get(t, {}).get('messages', 0) for t in TOPICS},
            'recorded_samples': {t: counts.get(t, {}).get('samples', 0) for t in TOPICS}}


def run_multiprocess(rate: float, block: int, duration: float, bag: Path,
                     compression: str = 'zstd', start_timeout: float = 20.0) -> dict[str, Any]:
    """Three processes; exact counts from the bag (independent reader).

    The driver is told to publish exactly ``N = rate x duration`` samples (rounded to
    whole blocks, ``max_samples``) and to start its sample clock only once both
    ``kinematics_node`` and ``session_recorder`` subscribe to ``joint_states_block``
    (``wait_for_subscribers = 2``), so that discovery cannot eat the first blocks:
    zero loss means exactly N samples on both block topics of the bag.

    ``cpu_ns_per_sample``: CPU time of each process (``/proc``, all its threads) per
    sample, which does not depend on the other load the way throughput does: recorder
    and kinematics from the driver's start to the drained bag, the driver from its first
    ``/diagnostics`` report to the last sample (its start-up left out).
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from ..nodes.processes import spin_until
    from ..nodes.qos import diagnostics_qos

    n_target = max(1, int(rate * duration) // block) * block
    rec = Proc(exe('session_recorder') + [
        str(bag), '--topics', *(f'{t}:sensor_msgs/msg/PointCloud2' for t in TOPICS),
        '--depth', '1000', '--compression', compression, '--ros-args', '--log-level', 'warn'],
        name='session_recorder')
    kin = Proc(exe('kinematics_node') + ['--ros-args', *kin_ros_args(), '--log-level', 'warn',
                                         '-p', 'block.enabled:=true'], name='kinematics')
    procs = [rec, kin]
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    node = rclpy.create_node('bench_batch_probe', context=ctx)
    ex = make_executor('single', ctx)
    ex.add_node(node)
    published = [0]
    first: list[float] = []   # driver (CPU s, samples published) at its first report

    def on_diag(msg: Any) -> None:
        for kv in (kv for st in msg.status if 'interferometer' in st.name for kv in st.values):
            if kv.key == 'samples_published' and int(kv.value) > 0:
                published[0] = max(published[0], int(kv.value))
                first[:] = first or [_cpu_s(procs[-1]), published[0]]
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, diagnostics_qos())
    try:
        if not spin_until(ex, lambda: (node.count_subscribers('/joint_states_block') >= 2
                                       and node.count_subscribers('/probe/points_block') >= 1),
                          start_timeout):
            raise RuntimeError('kinematics_node / session_recorder did not come up')
        cpu0 = [_cpu_s(rec), _cpu_s(kin)]
        procs.append(Proc(exe('interferometer_node') + [
            '--ros-args', '-p', f'rate_hz:={float(rate)}', '-p', f'block.size:={block}',
            '-p', f'max_samples:={n_target}', '-p', 'wait_for_subscribers:=2',
            '-p', 'simulator.true_geometry:=nominal', '--log-level', 'warn'], name='driver'))
        t0 = time.monotonic()
        # until the driver reports (on /diagnostics) that it published all N samples
        spin_until(ex, lambda: published[0] >= n_target, n_target / rate + 30.0)
        t_pub = time.monotonic() - t0
        drv_cpu = _cpu_s(procs[-1])
        _wait_drained(ex, bag)
        cpu = {'session_recorder': (_cpu_s(rec) - cpu0[0]) / n_target * 1e9,
               'kinematics': (_cpu_s(kin) - cpu0[1]) / n_target * 1e9,
               'driver': ((drv_cpu - first[0]) / (n_target - first[1]) * 1e9
                          if first and n_target > first[1] else float('nan'))}
        for p in reversed(procs):
            p.stop(timeout=30.0)
        return {'published': n_target, 'target_samples': n_target, 'publish_seconds': t_pub,
                'cpu_ns_per_sample': cpu, **_bag_figures(bag, block, rate)}
    finally:
        for p in reversed(procs):
            p.stop()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _one_run(where: str, rate: float, block: int, duration: float, bag: Path,
             comp: str) -> dict[str, Any]:
    """One run and its derived figures (lost, samples/s, end to end)."""
    fn = run_inprocess if where == 'inprocess' else run_multiprocess
    res = fn(rate, block, duration, bag, compression=comp)
    res['bag_bytes'] = bag.stat().st_size if bag.exists() else 0
    rec = res['recorded_samples']
    legs, probe = rec[TOPICS[0]], rec[TOPICS[1]]
    ref = res['published']
    # a sample is lost if it is missing on either block topic
    res['lost'] = max(ref - legs, 0) + max(ref - probe, 0)
    if res.get('solved') is not None:
        res['lost'] = max(res['lost'], ref - res['solved'])
    secs = res.get('stamp_span_s')
    secs = secs + block / rate if secs else res['publish_seconds']
    res['samples_per_s'] = probe / secs
    if res.get('end_to_end_s'):
        res['end_to_end_samples_per_s'] = probe / res['end_to_end_s']
    bag.unlink(missing_ok=True)
    return res


def _summary(runs: list[dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """The printed figures of a set of runs (medians) and their results entry."""
    med = median([r['samples_per_s'] for r in runs])
    lost = [int(r['lost']) for r in runs]
    e2e = median([r.get('end_to_end_samples_per_s', float('nan')) for r in runs])
    cpu = {p: median([r['cpu_ns_per_sample'][p] for r in runs])
           for p in (runs[0].get('cpu_ns_per_sample') or {})}
    text = (f'{med:12.0f} leg samples/s through driver -> kinematics -> recorder (median of '
            f'{len(runs)}); recorded {[r["recorded_samples"][TOPICS[1]] for r in runs]} probe '
            f'samples, lost {lost}')
    if all('end_to_end_samples_per_s' in r for r in runs):
        text += f'; end to end (first sample -> last block recorded) {e2e:.0f}/s'
    if all('last_block_lag_s' in r for r in runs):
        text += f'; last-block lag {[round(r["last_block_lag_s"], 3) for r in runs]} s'
    if cpu:
        text += '; CPU per sample ' + ', '.join(f'{p} {v:.0f} ns' for p, v in cpu.items())
    return text, {'samples_per_s': med, 'lost': lost, 'end_to_end_samples_per_s': e2e,
                  'cpu_ns_per_sample': cpu, 'runs': runs}


def run(args: argparse.Namespace) -> dict[str, Any]:
    rate = RATE.value(args)
    sizes = [int(v) for v in str(getattr(args, 'block_sizes', '1000,10000')).split(',') if v]
    duration = DURATION.value(args)
    wheres = [w for w in str(getattr(args, 'batch_where', 'inprocess,multiprocess')).split(',')
              if w]
    repeats = int(getattr(args, 'repeats', 3))
    comps = [c for c in str(getattr(args, 'batch_compression', 'lz4')).split(',') if c]
    for c in comps:
        if c not in ('zstd', 'lz4', 'none'):
            raise ValueError(f'--batch-compression: unknown {c!r} (zstd, lz4, none)')
    for w in wheres:
        if w not in ('inprocess', 'multiprocess'):
            raise ValueError(f'--batch-where: unknown {w!r} (inprocess, multiprocess)')
    for b in sizes:
        if not 1 <= b <= 1_000_000:
            raise ValueError(f'--block-sizes: {b} outside [1, 1e6]')
    say = (lambda s: None) if getattr(args, 'json', False) else print
    info = start_run(args, say)
    results: dict[str, Any] = {'suite': SUITE_NAME, 'machine': info, 'rate_hz': rate,
                               'duration_s': duration, 'runs': {}}
    with tempfile.TemporaryDirectory(prefix='cmm-bench-') as tmp:
        for where in wheres:
            for block, comp in [(b, c) for b in sizes for c in comps]:
                runs = [_one_run(where, rate, block, duration,
                                 Path(tmp) / f'{where}-{block}-{comp}-{r}.mcap', comp)
                        for r in range(repeats)]
                text, entry = _summary(runs)
                say(f'{where:12s} block {block:>6d} {comp:>4s}: {text}')
                results['runs'][f'{where}/{block}/{comp}'] = entry
    results['machine_after'] = machine_info()
    return results
