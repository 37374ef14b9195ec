"""``cmm bench --suite viz``: what the markers cost.

- core: ``covariance_ellipsoid`` over a batch vs the same call per sample (N = 1 loop);
- node: per ``probe/pose`` sample, the cost of ``viz_node``'s raw subscription, against
  an in-run baseline subscriber that does nothing with the bytes (same executor, same
  publisher); the difference is what the viz node adds per sample;
- per tick: building and publishing one ``viz/probe`` and one ``viz/machine``
  MarkerArray (median of ``--repeats`` x 50 calls);
- the estimate at 1 kHz input and the default 30 Hz marker rate, as a fraction of a core.

Nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from ..core.model.config import CmmConfig
from ..core.model.errormodel import output_covariance
from ..core.model.viz import covariance_ellipsoid
from . import NumberOption, median_time

SUITE_NAME = 'viz'
SAMPLES = NumberOption('--viz-samples', int, 3000, 100,
                       help='probe/pose samples pushed through viz_node')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    SAMPLES.add(parser.add_argument_group('viz suite'))


def _core(repeats: int) -> dict[str, float]:
    cfg = CmmConfig()
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, (20000, 2)), rng.uniform(0.35, 0.45, 20000)])
    cov = np.asarray(output_covariance(pts, cfg.geometry, cfg.parameter_covariance))
    batch = median_time(lambda: covariance_ellipsoid(cov, 2e4), repeats) / len(cov)
    sub = cov[:500]

    def loop() -> None:
        for c in sub:
            covariance_ellipsoid(c, 2e4)
    single = median_time(loop, repeats) / len(sub)
    return {'ellipsoid_batch_us': batch * 1e6, 'ellipsoid_single_us': single * 1e6}


class _Pusher:
    """Publishes ``samples`` raw probe/pose messages and times what the executor does."""

    def __init__(self, ex: Any, pub: Any, samples: int, p: np.ndarray,
                 upper: tuple[float, float, float, float, float, float]) -> None:
        from ..wire.cdr import ProbeEncoder
        self.ex, self.pub, self.samples, self.p, self.upper = ex, pub, samples, p, upper
        self.enc = ProbeEncoder('cmm_frame')

    def push(self, count_fn: Any, min_fraction: float = 0.9) -> float:
        """CPU seconds per sample until ``count_fn()`` has grown by ``samples``."""
        ex, pub, samples, p = self.ex, self.pub, self.samples, self.p
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
        start_count = count_fn()
        t0 = time.process_time()
        for i in range(samples):
            pub.publish(self.enc.pose(1_000_000_000 + i * 1_000_000, p[0], p[1], p[2],
                                      self.upper))
            ex.spin_once(timeout_sec=0)  # taken at once, as a live executor does
        deadline = time.monotonic() + 20.0
        while count_fn() - start_count < samples and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.01)
        got = count_fn() - start_count
        if got < min_fraction * samples:
            raise RuntimeError(f'only {got} of {samples} samples arrived')
        return (time.process_time() - t0) / samples


def _null_baseline(ctx: Any, pusher: _Pusher) -> float:
    """Per-sample cost of a raw subscriber that only counts, s."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile
    base = rclpy.create_node('viz_bench_null', context=ctx)
    seen = [0]

    def null_cb(data: bytes) -> None:
        seen[0] += 1
    sub = base.create_subscription(PoseWithCovarianceStamped, 'probe/pose', null_cb,
                                   QoSProfile(depth=10), raw=True)
    pusher.ex.add_node(base)
    t_null = pusher.push(lambda: seen[0])
    base.destroy_subscription(sub)
    pusher.ex.remove_node(base)
    base.destroy_node()
    return t_null


def _viz_costs(ctx: Any, pusher: _Pusher, cov: np.ndarray, repeats: int
               ) -> tuple[float, float, float]:
    """viz_node's per-sample intake and per-call probe / machine marker costs, s."""
    from ..nodes.messages import ns_to_stamp, pose_with_covariance
    from ..nodes.viz_node import VizNode
    p = pusher.p
    viz = VizNode(context=ctx)
    pusher.ex.add_node(viz)
    t_viz = pusher.push(lambda: viz.poses_seen)
    pose = pose_with_covariance(ns_to_stamp(10**9), 'cmm_frame', p, cov)

    def tick() -> None:
        for _ in range(50):
            viz._pub_probe.publish(viz.probe_markers(pose))

    def machine() -> None:
        for _ in range(50):
            viz._pub_machine.publish(viz.machine_markers(p))
    t_tick = median_time(tick, repeats) / 50
    t_machine = median_time(machine, repeats) / 50
    pusher.ex.remove_node(viz)
    viz.destroy_node()
    return t_viz, t_tick, t_machine


def _bridge_cost(ctx: Any, pusher: _Pusher) -> tuple[float, float]:
    """cmm view's bridge (foxglove-sdk): per-sample cost and the fraction taken (NaN if absent)."""
    t_bridge = float('nan')
    got_bridge = float('nan')
    try:  # raw intake + throttled forwarding
        from ..nodes.view_node import FoxgloveBridge, start_server
        server = start_server('127.0.0.1', 0)
        bridge = FoxgloveBridge({'probe/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped'},
                                max_rate=30.0, context=ctx)
        pusher.ex.add_node(bridge)
        # a viewer keeps the newest: its depth-10 queue may drop under this burst
        t_bridge = pusher.push(lambda: bridge.received['/probe/pose'], min_fraction=0.5)
        got_bridge = bridge.received['/probe/pose'] / pusher.samples
        pusher.ex.remove_node(bridge)
        bridge.destroy_node()
        server.stop()
    except (ImportError, RuntimeError) as exc:
        print(f'cmm view bridge not measured: {exc}')
    return t_bridge, got_bridge


def _node(samples: int, repeats: int) -> dict[str, float]:
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from ..nodes.executors import make_executor

    cfg = CmmConfig()
    p = np.array([0.01, 0.02, 0.4])
    cov = np.asarray(output_covariance(p, cfg.geometry, cfg.parameter_covariance)).reshape(3, 3)
    upper = (float(cov[0, 0]), float(cov[0, 1]), float(cov[0, 2]), float(cov[1, 1]),
             float(cov[1, 2]), float(cov[2, 2]))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    out: dict[str, float] = {}
    try:
        ex = make_executor('events', ctx)
        src = rclpy.create_node('viz_bench_source', context=ctx)
        qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, depth=samples)
        pub = src.create_publisher(PoseWithCovarianceStamped, 'probe/pose', qos)
        ex.add_node(src)
        pusher = _Pusher(ex, pub, samples, p, upper)
        t_null = _null_baseline(ctx, pusher)
        t_viz, t_tick, t_machine = _viz_costs(ctx, pusher, cov, repeats)
        t_bridge, got_bridge = _bridge_cost(ctx, pusher)
        ex.remove_node(src)
        src.destroy_node()
        ex.shutdown()
        out = {'per_sample_null_us': t_null * 1e6, 'per_sample_viz_us': t_viz * 1e6,
               'viz_probe_tick_us': t_tick * 1e6, 'viz_machine_us': t_machine * 1e6,
               'per_sample_view_bridge_us': t_bridge * 1e6,
               'view_bridge_taken_fraction': got_bridge}
        out['core_fraction_1khz_30hz'] = (
            (t_viz - t_null) * 1000.0 + t_tick * 30.0 + t_machine * 2.0)
    finally:
        rclpy.try_shutdown(context=ctx)
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    samples = SAMPLES.value(args)
    res = _core(args.repeats)
    print(f'covariance_ellipsoid: batch {res["ellipsoid_batch_us"]:.2f} us/sample, '
          f'per-sample call {res["ellipsoid_single_us"]:.1f} us '
          f'({res["ellipsoid_single_us"] / res["ellipsoid_batch_us"]:.0f}x)')
    node = _node(samples, args.repeats)
    res.update(node)
    print(f'probe/pose intake (process CPU per sample, events executor): null subscriber '
          f'{node["per_sample_null_us"]:.1f} us, viz_node {node["per_sample_viz_us"]:.1f} us')
    print(f'one viz/probe MarkerArray (build + publish): {node["viz_probe_tick_us"]:.0f} us; '
          f'one viz/machine: {node["viz_machine_us"]:.0f} us')
    print(f'cmm view bridge (foxglove-sdk, no client): {node["per_sample_view_bridge_us"]:.1f} '
          f'us per published probe/pose sample ({node["view_bridge_taken_fraction"]:.0%} taken '
          'in, the rest dropped by its depth-10 queue), forwarded at <= 30 Hz')
    print(f'viz_node at 1 kHz probe/pose, 30 Hz viz/probe, 2 Hz viz/machine: '
          f'~{node["core_fraction_1khz_30hz"] * 100:.1f} % of a core beyond the baseline '
          'subscriber')
    return res
