"""Shared machinery of the ROS benchmark suites (bounded, loopback only).

Every process started here gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the
caller's ``ROS_DOMAIN_ID``; every wait has a deadline; every subprocess is stopped by
its own handle (SIGINT, then kill) in a ``finally``.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ['EXECUTORS', 'make_executor', 'EchoNode', 'StampSink', 'median', 'machine_info']

EXECUTORS = ('single', 'multi', 'events')


def make_executor(kind: str, context: Any) -> Any:
    """SingleThreadedExecutor, MultiThreadedExecutor (2 threads) or EventsExecutor."""
    from ..nodes.executors import make_executor as _make
    if kind not in EXECUTORS:
        raise ValueError(f'executor must be one of {EXECUTORS}, got {kind!r}')
    return _make(kind, context, num_threads=2 if kind == 'multi' else None)


def make_echo_node(context: Any, msg_type: Any, inp: str, outputs: Sequence[str],
                   depth: int = 1000, name: str = 'echo') -> Any:
    """A bare echo: subscribe ``inp`` and republish each message unchanged on ``outputs``."""
    from rclpy.node import Node

    from ..nodes.qos import data_qos

    class EchoNode(Node):
        def __init__(self) -> None:
            super().__init__(name, context=context)
            self.pubs = [self.create_publisher(msg_type, o, data_qos(depth)) for o in outputs]
            self.count = 0
            self.create_subscription(msg_type, inp, self._on, data_qos(depth))

        def _on(self, msg: Any) -> None:
            for p in self.pubs:
                p.publish(msg)
            self.count += 1
    return EchoNode()


EchoNode = make_echo_node


class StampSink:
    """Counts messages on a topic and records receive - stamp latencies (ns).

    Stamps on an exact grid of ``rate_hz`` let it count gaps (lost samples) without
    knowing the source: index = round((stamp - first) * rate).
    """

    def __init__(self, node: Any, msg_type: Any, topic: str, rate_hz: float,
                 depth: int = 1000, stamp_of: Callable[[Any], int] | None = None):
        from ..nodes.qos import data_qos
        self.rate_hz = rate_hz
        self.count = 0
        self.first_ns: int | None = None
        self.last_ns = 0
        self.recv_first = 0.0
        self.recv_last = 0.0
        self.latencies: list[int] = []
        self.recording = False
        self._stamp_of = stamp_of or (lambda m: m.header.stamp.sec * 1_000_000_000
                                      + m.header.stamp.nanosec)
        node.create_subscription(msg_type, topic, self._on, data_qos(depth))

    def _on(self, msg: Any) -> None:
        now = time.time_ns()
        if not self.recording:
            return
        st = self._stamp_of(msg)
        if self.first_ns is None:
            self.first_ns = st
            self.recv_first = time.monotonic()
        self.last_ns = st
        self.recv_last = time.monotonic()
        self.count += 1
        self.latencies.append(now - st)

    @property
    def expected(self) -> int:
        """Samples between the first and last received stamps (inclusive)."""
        if self.first_ns is None:
            return 0
        return int(round((self.last_ns - self.first_ns) * self.rate_hz / 1e9)) + 1

    @property
    def lost(self) -> int:
        return max(0, self.expected - self.count)

    def figures(self) -> dict[str, float]:
        lat = np.asarray(self.latencies, dtype=float) * 1e-9
        span = self.recv_last - self.recv_first
        return {
            'received': self.count, 'expected': self.expected, 'lost': self.lost,
            'throughput_per_s': (self.count - 1) / span if span > 0 and self.count > 1
            else 0.0,
            'latency_p50_s': float(np.percentile(lat, 50)) if lat.size else float('nan'),
            'latency_p99_s': float(np.percentile(lat, 99)) if lat.size else float('nan'),
        }


def median(values: Sequence[float]) -> float:
    vals = [v for v in values if v == v]
    return statistics.median(vals) if vals else float('nan')


def machine_info() -> dict[str, Any]:
    """nproc, CPU model and load average (quoted beside every figure)."""
    model = ''
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = (float('nan'),) * 3
    return {'nproc': os.cpu_count(), 'cpu': model, 'loadavg': [round(v, 2) for v in load]}


#: Parameters file of the benchmarked kinematics_node (``cmm bench --kin-params FILE``,
#: e.g. a calibrated file with a full tolerance.covariance); None = the node defaults.
KIN_PARAMS: list[str | None] = [None]


def start_run(args: Any, say: Callable[[str], None]) -> dict[str, Any]:
    """Begin a suite run: take ``--kin-params`` into :data:`KIN_PARAMS`, report the machine.

    Returns
    -------
    dict
        :func:`machine_info` at the start (quoted in the results).
    """
    KIN_PARAMS[0] = getattr(args, 'kin_params', None)
    if KIN_PARAMS[0] is not None:
        say(f'kinematics_node parameters: {KIN_PARAMS[0]}')
    return report_machine(say)


def report_machine(say: Callable[[str], None]) -> dict[str, Any]:
    """:func:`machine_info`, said on one line."""
    info = machine_info()
    say(f'machine: {info["nproc"]} CPU(s), {info["cpu"]}, load average {info["loadavg"]}')
    return info


def kin_overrides() -> list[Any]:
    """In-process ``parameter_overrides`` of the benchmarked kinematics_node."""
    if KIN_PARAMS[0] is None:
        return []
    from rclpy.parameter import Parameter

    from ..core.model.config_file import load_config
    return [Parameter(k, value=v) for k, v in load_config(KIN_PARAMS[0]).to_parameters().items()]


def kin_ros_args() -> list[str]:
    """``--params-file FILE`` for a kinematics_node subprocess (or nothing)."""
    return [] if KIN_PARAMS[0] is None else ['--params-file', str(KIN_PARAMS[0])]
