"""``cmm bench --suite ros``: per-message pipeline vs a bare echo ceiling, per executor.

For each executor (SingleThreaded, MultiThreaded with 2 threads, rclpy.experimental
EventsExecutor) and each offered rate, two chains run with the same source
(``interferometer_node`` publishing JointState at ``rate_hz``), the same sink and the
same number of publications per sample:

- ``echo``: interferometer -> bare echo node (subscribe, republish the message
  unchanged on ``echo/a`` and ``echo/b``) -> sink on ``echo/a``;
- ``pipeline``: interferometer -> ``kinematics_node`` (``probe/point`` and
  ``probe/pose``) -> sink on ``probe/pose``.

The sink counts samples and gaps in the stamp grid (lost samples) and the latency
receive time - sample stamp (leg sample -> probe point). Each figure is the median of
``--repeats`` runs of ``--duration`` s; the ratio pipeline / echo is taken on the
medians of the same run. ``--processes`` adds the same chains as separate processes
(source and middle node as subprocesses, sink here; the children spin rclpy's default
SingleThreadedExecutor). Nothing asserts a speed.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from ..nodes.processes import Proc, exe, spin_for
from . import NumberOption
from ._ros import (
    EXECUTORS,
    StampSink,
    kin_overrides,
    kin_ros_args,
    machine_info,
    make_echo_node,
    start_run,
)
from ._ros import median as _median

SUITE_NAME = 'ros'
DURATION = NumberOption('--duration', float, 2.0, 0.1, 30.0, unit='s',
                        help='measured seconds per run')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('ros suite')
    g.add_argument('--ros-rates', default='1000,10000',
                   help='offered sample rates, Hz, comma separated (default 1000,10000)')
    DURATION.add(g)
    g.add_argument('--executors', default=','.join(EXECUTORS),
                   help=f'executors to compare (default {",".join(EXECUTORS)})')
    g.add_argument('--processes', action='store_true',
                   help='also run the chains across processes (loopback)')
    g.add_argument('--kin-params', metavar='FILE',
                   help='parameters file of the benchmarked kinematics_node (ros and batch '
                        'suites), e.g. a calibrated one with a full tolerance.covariance')


def _parse_list(text: str, conv: Any, what: str) -> list[Any]:
    try:
        out = [conv(v) for v in str(text).split(',') if v.strip()]
    except ValueError:
        raise ValueError(f'{what} must be a comma-separated list, got {text!r}') from None
    if not out:
        raise ValueError(f'{what} is empty')
    return out


def _params(rate: float) -> list[Any]:
    from rclpy.parameter import Parameter
    return [Parameter('rate_hz', value=float(rate)),
            Parameter('simulator.true_geometry', value='nominal')]


def run_inprocess(executor_kind: str, chain: str, rate: float, duration: float,
                  warmup: float = 0.5) -> dict[str, float]:
    """One in-process run; returns the sink's figures."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import JointState

    from ..nodes.interferometer_node import InterferometerNode
    from ..nodes.kinematics_node import KinematicsNode
    from ..session.stack import Stack

    if executor_kind not in EXECUTORS:
        raise ValueError(f'executor must be one of {EXECUTORS}, got {executor_kind!r}')
    with Stack(executor_kind, num_threads=2 if executor_kind == 'multi' else None) as stack:
        ctx = stack.context
        stack.add(InterferometerNode(context=ctx, parameter_overrides=_params(rate)))
        if chain == 'echo':
            stack.add(make_echo_node(ctx, JointState, 'joint_states', ['echo/a', 'echo/b']))
            topic, mtype = 'echo/a', JointState
        else:
            stack.add(KinematicsNode(context=ctx, parameter_overrides=kin_overrides()))
            topic, mtype = 'probe/pose', PoseWithCovarianceStamped
        sink = StampSink(stack.create_node('bench_sink'), mtype, topic, rate)
        spin_for(stack.executor, warmup)
        sink.recording = True
        spin_for(stack.executor, duration)
        sink.recording = False
        return sink.figures()


def run_multiprocess(chain: str, rate: float, duration: float,
                     discovery_timeout: float = 20.0) -> dict[str, float]:
    """Source and middle node as subprocesses, the sink in this process."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from ..nodes.processes import spin_until

    ros = ['--ros-args', '-p', f'rate_hz:={float(rate)}', '-p',
           'simulator.true_geometry:=nominal', '--log-level', 'warn']
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    procs: list[Proc] = []
    node = None
    ex = SingleThreadedExecutor(context=ctx)
    try:
        if chain == 'echo':
            topic, mtype = 'echo/a', JointState
            procs.append(Proc(exe('echo') + ['--ros-args', '--log-level', 'warn'], name='echo'))
        else:
            topic, mtype = 'probe/pose', PoseWithCovarianceStamped
            procs.append(Proc(exe('kinematics_node') + ['--ros-args', *kin_ros_args(),
                                                        '--log-level', 'warn'],
                              name='kinematics_node'))
        node = rclpy.create_node('bench_sink', context=ctx)
        sink = StampSink(node, mtype, topic, rate)
        sink.recording = True
        ex.add_node(node)
        # the source starts once the middle node is up, so discovery does not eat samples
        spin_until(ex, lambda: node.count_publishers(topic) > 0, discovery_timeout)
        procs.append(Proc(exe('interferometer_node') + ros, name='interferometer_node'))
        if not spin_until(ex, lambda: sink.count > 0, discovery_timeout):
            raise RuntimeError(f'no message on {topic} within {discovery_timeout} s '
                               f'({chain}, {rate:g} Hz across processes)')
        # discard the start-up burst, then measure
        spin_until(ex, lambda: False, 0.5)
        sink.count, sink.first_ns, sink.latencies = 0, None, []
        spin_until(ex, lambda: False, duration)
        sink.recording = False
        return sink.figures()
    finally:
        for p in reversed(procs):
            p.stop()
        if node is not None:
            ex.remove_node(node)
            node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)


def _summarise(runs: list[dict[str, float]]) -> dict[str, float]:
    keys = ('throughput_per_s', 'latency_p50_s', 'latency_p99_s')
    out = {k: _median([r[k] for r in runs]) for k in keys}
    out['lost'] = int(sum(r['lost'] for r in runs))
    out['received'] = int(sum(r['received'] for r in runs))
    return out


def _line(label: str, s: dict[str, float], rate: float) -> str:
    return (f'  {label:<22s} {s["throughput_per_s"]:9.0f}/s ({s["throughput_per_s"] / rate:6.1%}'
            f' of offered)  lost {s["lost"]:>6d}/{s["received"] + s["lost"]:<7d} latency p50 '
            f'{s["latency_p50_s"] * 1e3:7.3f} ms  p99 {s["latency_p99_s"] * 1e3:8.3f} ms')


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the suite; print one line per chain and the pipeline / echo ratios."""
    rates = _parse_list(getattr(args, 'ros_rates', '1000,10000'), float, '--ros-rates')
    kinds = _parse_list(getattr(args, 'executors', ','.join(EXECUTORS)), str, '--executors')
    for k in kinds:
        if k not in EXECUTORS:
            raise ValueError(f'--executors: unknown executor {k!r} (choose from {EXECUTORS})')
    for r in rates:
        if not 1.0 <= r <= 10000.0:
            raise ValueError(f'--ros-rates: {r:g} Hz outside [1, 10000] (per-sample mode)')
    duration = DURATION.value(args)
    repeats = int(getattr(args, 'repeats', 3))
    quiet = bool(getattr(args, 'json', False))
    say = (lambda s: None) if quiet else print
    info = start_run(args, say)
    results: dict[str, Any] = {'suite': SUITE_NAME, 'machine': info, 'repeats': repeats,
                               'duration_s': duration, 'inprocess': {}, 'multiprocess': {}}
    configs: list[tuple[str, str]] = [('inprocess', k) for k in kinds]
    if getattr(args, 'processes', False):
        configs.append(('multiprocess', 'single'))
    for where, kind in configs:
        for rate in rates:
            say(f'{where} {kind} executor, {rate:g} Hz offered, {repeats} x {duration:g} s:')
            per_chain: dict[str, Any] = {}
            runs: dict[str, list[dict[str, float]]] = {'echo': [], 'pipeline': []}
            for _ in range(repeats):
                for chain in ('echo', 'pipeline'):  # interleaved: same load for both
                    if where == 'inprocess':
                        runs[chain].append(run_inprocess(kind, chain, rate, duration))
                    else:
                        runs[chain].append(run_multiprocess(chain, rate, duration))
            for chain in ('echo', 'pipeline'):
                per_chain[chain] = _summarise(runs[chain])
                say(_line(chain, per_chain[chain], rate))
            ratio = (per_chain['pipeline']['throughput_per_s']
                     / per_chain['echo']['throughput_per_s']
                     if per_chain['echo']['throughput_per_s'] > 0 else float('nan'))
            per_chain['ratio_pipeline_to_echo'] = ratio
            say(f'  pipeline / echo throughput ratio: {ratio:.3f}')
            results[where].setdefault(kind, {})[f'{rate:g}'] = per_chain
    results['machine_after'] = machine_info()
    return results


if __name__ == '__main__':  # pragma: no cover
    ns = argparse.Namespace(repeats=1, ros_rates='1000', duration=1.0, executors='single',
                            processes=False, json=False)
    t = time.monotonic()
    run(ns)
    print(f'{time.monotonic() - t:.1f} s')
