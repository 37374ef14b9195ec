"""``cmm bench --suite recording``: recorder, replay and offline reprocessing throughput.

Three measurements, all bounded in count and time, loopback only:

- **recorder**: ``session_recorder`` runs as its own process (as in a deployment) and
  records ``/joint_states``; this process publishes exactly ``rate x duration``
  pre-serialized JointState messages (RELIABLE, KEEP_LAST 1000, like the driver) paced
  at each offered rate, waits for the recorder to drain, stops it (SIGINT) and counts
  the bag with an independent reader (``mcap``): lost = published - recorded, and the
  bag's sample stamps must be exactly the published ones. The highest offered rate
  with zero loss is the sustained figure.
- **replay**: ``BagReplay`` (its own playback thread) plays a bag as fast as it can
  (speed factor 1e5) to a raw counting subscriber on this process's executor;
  samples/s = published / playback time, and received is compared with published.
  Once for a per-sample ``/joint_states`` bag, once for a ``joint_states_block`` bag
  (PointCloud2 blocks, samples = points).
- **offline**: samples/s of reading a bag's leg readings with ``cmm_ros.bag.reader``
  (batched numpy CDR decoding) and of the whole ``reprocess_bag`` (read, recompute,
  compare with the recorded points and covariances), against a baseline measured in
  the same run: ``rclpy.serialization.deserialize_message`` per message, then the
  positions copied into an array. Block bags are read per message (one
  ``deserialize_message`` of a PointCloud2 per block) with ``unpack_probe``.

Nothing here asserts a speed; the figures are printed and returned.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..nodes.processes import Proc, exe, spin_until
from . import NumberOption
from ._ros import machine_info, median, report_machine

SUITE_NAME = 'recording'
#: Default of --rec-rates, Hz.
RATES = '1000,5000,10000,20000'
DURATION = NumberOption('--rec-duration', float, 2.0, 0.1, 30.0, unit='s',
                        help='seconds of publishing per recorder run')
SAMPLES = NumberOption('--rec-samples', int, 50000, 100, 2_000_000,
                       help='samples in the bags for replay and offline reprocessing')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('recording suite')
    g.add_argument('--rec-rates', default=RATES,
                   help='offered message rates for the recorder, Hz, comma separated '
                        '(default 1000,5000,10000,20000; each at most 100000)')
    DURATION.add(g)
    SAMPLES.add(g)


# ---------------------------------------------------------------------------- helpers
def count_bag(path: Path, topic: str) -> dict[str, Any]:
    """Messages on ``topic`` and their header stamps (ns), read with ``mcap`` directly."""
    import struct

    from mcap.reader import make_reader
    stamps: list[int] = []
    with open(path, 'rb') as f:
        for _, _channel, message in make_reader(f).iter_messages(topics=[topic]):
            sec, nsec = struct.unpack_from('<iI', message.data, 4)
            stamps.append(sec * 1_000_000_000 + nsec)
    return {'messages': len(stamps), 'stamps_ns': np.asarray(stamps, dtype=np.int64)}


def _joint_state_bytes(n: int, rate: float, start_ns: int) -> tuple[list[bytes], np.ndarray]:
    from ..bag.synthetic import scan_points
    from ..core.model.geometry import Geometry
    from ..core.model.kinematics import inverse
    from ..wire import cdr
    stamps = start_ns + np.round(np.arange(n) * (1e9 / rate)).astype(np.int64)
    legs = inverse(scan_points(n), Geometry())
    data = cdr.encode_joint_state(stamps, ['leg_1', 'leg_2', 'leg_3'], legs, np.zeros((n, 3)))
    return list(data), stamps


# ---------------------------------------------------------------------------- recorder
def run_recorder(rate: float, duration: float, bag: Path, start_timeout: float = 20.0,
                 drain: float = 2.0) -> dict[str, Any]:
    """Publish ``rate x duration`` JointStates to a ``session_recorder`` process; count."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from ..nodes.qos import data_qos

    n = max(1, int(round(rate * duration)))
    datas, stamps = _joint_state_bytes(n, rate, time.time_ns())
    rec = Proc(exe('session_recorder') + [str(bag), '--topics',
                                          'joint_states:sensor_msgs/msg/JointState',
                                          '--ros-args', '--log-level', 'warn'],
               name='session_recorder')
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    node = rclpy.create_node('bench_rec_source', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        pub = node.create_publisher(JointState, 'joint_states', data_qos())
        if not spin_until(ex, lambda: pub.get_subscription_count() > 0, start_timeout):
            raise RuntimeError(f'session_recorder did not subscribe within {start_timeout} s')
        spin_until(ex, lambda: False, 0.3)  # let the match settle on both sides
        publish = pub.publish
        t0 = time.perf_counter()
        i = 0
        while i < n:  # paced like the driver: every message whose time has come
            due = min(n, int((time.perf_counter() - t0) * rate) + 1)
            while i < due:
                publish(datas[i])
                i += 1
            if i < n:
                time.sleep(max(0.0, min(0.001, t0 + i / rate - time.perf_counter())))
        t_pub = time.perf_counter() - t0
        spin_until(ex, lambda: False, drain + 2e-5 * n)  # bounded drain
        rec.stop(timeout=30.0)
        out = rec.output()
        counted = count_bag(bag, '/joint_states')
        got = counted['stamps_ns']
        exact = bool(got.size == n and np.array_equal(np.sort(got), stamps))
        return {'offered_hz': rate, 'published': n, 'recorded': counted['messages'],
                'lost': n - counted['messages'], 'stamps_exact': exact,
                'publish_seconds': t_pub, 'achieved_offered_hz': n / t_pub if t_pub else 0.0,
                'recorder_log': out.strip().splitlines()[-1:] if out else []}
    finally:
        rec.stop()
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


# ---------------------------------------------------------------------------- bags
def write_block_bag(path: Path, n: int, block: int = 10000, rate: float = 1e6) -> Path:
    """A bag of ``n`` leg samples in ``joint_states_block`` and ``probe/points_block``."""
    from rclpy.serialization import serialize_message

    from ..bag.synthetic import scan_points
    from ..bag.writer import BagWriter
    from ..core.model.config import CmmConfig
    from ..core.model.geometry import Geometry
    from ..core.model.kinematics import inverse
    from ..core.model.kinematics_model import KinematicsModel
    from ..nodes.batch import pack_legs, pack_probe
    cfg = CmmConfig()
    model = KinematicsModel(cfg.geometry, cfg.parameter_covariance)
    start = 1_700_000_000 * 10**9
    qos = [{'history': 'keep_last', 'depth': 100, 'reliability': 'reliable',
            'durability': 'volatile'}]
    with BagWriter(path, overwrite=True) as w:
        w.add_topic('/joint_states_block', 'sensor_msgs/msg/PointCloud2', qos)
        w.add_topic('/probe/points_block', 'sensor_msgs/msg/PointCloud2', qos)
        for k0 in range(0, n, block):
            k = np.arange(k0, min(n, k0 + block))
            stamps = start + np.round(k * (1e9 / rate)).astype(np.int64)
            legs = inverse(scan_points(k.size), Geometry())
            p, c, s = model.solve(legs)
            t0 = int(stamps[0])
            w.write('/joint_states_block',
                    serialize_message(pack_legs(stamps, legs, np.ones(k.size, bool))), t0, t0)
            w.write('/probe/points_block', serialize_message(
                pack_probe(t0, ((stamps - t0) * 1e-9).astype(np.float64), p, c, s,
                           'cmm_frame')), t0, t0)
    return path


def run_replay(bag: Path, topic: str, type_name: str, samples_per_message: int,
               timeout: float = 60.0) -> dict[str, Any]:
    """Play ``topic`` of ``bag`` as fast as possible into a raw counting subscriber."""
    import rclpy

    from ..nodes.node_base import message_class
    from ..nodes.processes import spin_for
    from ..nodes.qos import data_qos
    from ..nodes.replay_node import BagReplay
    from ._ros import make_executor

    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    sink = rclpy.create_node('bench_replay_sink', context=ctx)
    # the cheapest receiver: EventsExecutor, raw message-only callback (it works with
    # raw=True; only callbacks that take the message info fail there, docs/performance.md)
    ex = make_executor('events', ctx)
    received = [0]

    def until(cond: Any, limit: float) -> bool:
        end = time.monotonic() + limit
        while not cond() and time.monotonic() < end:
            spin_for(ex, 0.05)
        return bool(cond())

    def on(data: bytes) -> None:
        received[0] += 1
    sink.create_subscription(message_class(type_name), topic, on, data_qos(10000), raw=True)
    ex.add_node(sink)
    rep = None
    try:
        rep = BagReplay(bag, [topic], rate=1e5, autostart=False, context=ctx)
        ex.add_node(rep)
        until(lambda: sink.count_publishers(topic) > 0, 10.0)
        spin_for(ex, 0.3)
        t0 = time.perf_counter()
        rep.play()
        until(rep.finished.is_set, timeout)
        t_play = time.perf_counter() - t0
        published = rep.published[topic]
        until(lambda: received[0] >= published, 5.0)
        return {'topic': topic, 'messages': published, 'received': received[0],
                'lost': published - received[0], 'seconds': t_play,
                'messages_per_s': published / t_play if t_play else 0.0,
                'samples_per_s': published * samples_per_message / t_play if t_play else 0.0,
                'error': rep.error}
    finally:
        if rep is not None:
            rep.stop()
        ex.shutdown()
        for nd in (rep, sink):
            if nd is not None:
                nd.destroy_node()
        rclpy.try_shutdown(context=ctx)


# ---------------------------------------------------------------------------- offline
def _timed(fn: Any, repeats: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return median(times), out


def run_offline(bag: Path, block_bag: Path, n: int, n_block: int, repeats: int
                ) -> dict[str, Any]:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState, PointCloud2

    from ..bag.reader import iter_messages, read_joint_states
    from ..bag.reprocess import reprocess_bag
    from ..nodes.batch import unpack_probe

    def baseline() -> np.ndarray:
        rows = []
        for m in iter_messages(bag, '/joint_states'):
            msg = deserialize_message(m.data, JointState)
            rows.append(list(msg.position))
        return np.asarray(rows)

    def batched() -> np.ndarray:
        return read_joint_states(bag).position

    def reprocess() -> Any:
        return reprocess_bag(bag)

    def blocks() -> int:
        total = 0
        for m in iter_messages(block_bag, '/probe/points_block'):
            total += len(unpack_probe(deserialize_message(m.data, PointCloud2))[0])
        return total

    t_base, a = _timed(baseline, repeats)
    t_batch, b = _timed(batched, repeats)
    if not np.array_equal(a, b):
        raise RuntimeError('read_joint_states and the per-message baseline disagree')
    t_rep, rep = _timed(reprocess, repeats)
    t_blk, nb = _timed(blocks, repeats)
    diff = rep.difference.max_m if rep.difference is not None else float('nan')
    return {
        'samples': n, 'block_samples': nb,
        'baseline_deserialize_per_message_samples_per_s': n / t_base,
        'read_joint_states_samples_per_s': n / t_batch,
        'read_ratio_to_baseline': t_base / t_batch,
        'reprocess_bag_samples_per_s': n / t_rep,
        'reprocess_max_difference_m': diff,
        'block_bag_read_samples_per_s': nb / t_blk,
    }


# ---------------------------------------------------------------------------- suite
def run(args: argparse.Namespace) -> dict[str, Any]:
    from ..bag.synthetic import write_synthetic_session

    rates = [float(v) for v in str(getattr(args, 'rec_rates', RATES)).split(',')
             if v.strip()]
    repeats = int(getattr(args, 'repeats', 3))
    if not rates or any(not 1.0 <= r <= 100000.0 for r in rates):
        raise ValueError(f'--rec-rates must be rates in [1, 100000] Hz, got {rates!r}')
    duration = DURATION.value(args)
    n = SAMPLES.value(args)
    say = (lambda s: None) if getattr(args, 'json', False) else print
    info = report_machine(say)
    results: dict[str, Any] = {'suite': SUITE_NAME, 'machine': info, 'recorder': {},
                               'repeats': repeats}
    with tempfile.TemporaryDirectory(prefix='cmm-bench-rec-') as tmp:
        say(f'recorder (session_recorder process, /joint_states, {duration:g} s per run, '
            f'{repeats} run(s) per rate):')
        best = 0.0
        for rate in rates:
            runs = []
            for r in range(repeats):
                bag = Path(tmp) / f'rec-{rate:g}-{r}.mcap'
                runs.append(run_recorder(rate, duration, bag))
                bag.unlink(missing_ok=True)
            lost = [x['lost'] for x in runs]
            exact = all(x['stamps_exact'] for x in runs)
            ach = median([x['achieved_offered_hz'] for x in runs])
            say(f'  offered {rate:>8g}/s (achieved {ach:8.0f}/s): recorded '
                f'{[x["recorded"] for x in runs]} of {runs[0]["published"]}, lost {lost}'
                f'{"" if exact else " (stamps differ)"}')
            if all(v == 0 for v in lost) and exact:
                best = max(best, ach)
            results['recorder'][f'{rate:g}'] = {'lost': lost, 'stamps_exact': exact,
                                                'achieved_offered_hz': ach, 'runs': runs}
        results['recorder_max_zero_loss_per_s'] = best
        say(f'  highest rate recorded with zero loss: {best:.0f} messages/s')

        bag = write_synthetic_session(Path(tmp) / 'samples.mcap', n=n, rate_hz=1000.0)
        n_block = max(n, 100000)
        block_bag = write_block_bag(Path(tmp) / 'blocks.mcap', n_block)
        rep = [run_replay(bag, '/joint_states', 'sensor_msgs/msg/JointState', 1)
               for _ in range(repeats)]
        blk = [run_replay(block_bag, '/joint_states_block', 'sensor_msgs/msg/PointCloud2',
                          10000) for _ in range(repeats)]
        results['replay'] = {
            'per_sample': {'samples_per_s': median([x['samples_per_s'] for x in rep]),
                           'lost': [x['lost'] for x in rep], 'runs': rep},
            'blocks_10000': {'samples_per_s': median([x['samples_per_s'] for x in blk]),
                             'lost': [x['lost'] for x in blk], 'runs': blk}}
        say(f'replay (BagReplay, speed 1e5, raw counting sink, median of {repeats}):')
        for key, label in (('per_sample', f'/joint_states, {n} JointState'),
                           ('blocks_10000', f'/joint_states_block, {n_block} samples in '
                                            '10000-sample blocks')):
            d = results['replay'][key]
            say(f'  {label:<52s} {d["samples_per_s"]:12.0f} samples/s, lost {d["lost"]}')
        off = run_offline(bag, block_bag, n, n_block, repeats)
        results['offline'] = off
        say(f'offline (median of {repeats}):')
        say(f'  per-message deserialize_message baseline  '
            f'{off["baseline_deserialize_per_message_samples_per_s"]:12.0f} samples/s')
        say(f'  cmm_ros.bag.reader.read_joint_states       '
            f'{off["read_joint_states_samples_per_s"]:12.0f} samples/s '
            f'({off["read_ratio_to_baseline"]:.1f}x the baseline)')
        say(f'  reprocess_bag (read, recompute, compare)   '
            f'{off["reprocess_bag_samples_per_s"]:12.0f} samples/s (max difference '
            f'{off["reprocess_max_difference_m"]:.2e} m)')
        say(f'  block bag, deserialize + unpack per block  '
            f'{off["block_bag_read_samples_per_s"]:12.0f} samples/s')
    results['machine_after'] = machine_info()
    return results
