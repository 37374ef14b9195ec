"""``cmm bench --suite ippdme``: I++ DME transaction latency and PtMeas throughput.

Over TCP on loopback, as a client sees it:

- **protocol** (no ROS): the server core on a simulated machine (instantaneous motion):
  the latency of ``Get(X(), Y(), Z())`` (send to ``%``, median of ``--ippdme-gets``) next
  to its in-run baseline, a bare TCP echo round trip on the same loopback; and the rate
  of ``PtMeas`` transactions when motion costs nothing (the protocol's own ceiling).
- **live**: ``cmm ippdme-server``'s stack in this process (driver with the reference
  sphere, kinematics, guard, the server; ``--ippdme-rate`` Hz): the same Get latency
  (it reads the latest ``probe/point``), and a PtMeas program of ``--ippdme-points``
  points on the sphere, in points/s (approach, search at ``probe.speed``, retract: the
  machine's motion dominates).

Medians, no assertion on speed; the figures go to ``--json``.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import threading
import time
from typing import Any

import numpy as np

from . import NumberOption

SUITE_NAME = 'ippdme'
OPTIONS = (NumberOption('--ippdme-gets', int, 200, 10, 100_000,
                        help='Get transactions timed'),
           NumberOption('--ippdme-points', int, 5, 1, 200,
                        help='PtMeas points on the live stack (reference sphere)'),
           NumberOption('--ippdme-rate', float, 250.0, 10.0, 10_000.0,
                        help='sample rate of the live stack', unit='Hz'))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('ippdme suite')
    for option in OPTIONS:
        option.add(g)
    g.add_argument('--ippdme-no-live', action='store_true',
                   help='only the protocol part (no ROS stack)')


def _echo_rtt(n: int) -> float:
    """Median round trip (s) of a 25-byte line through a loopback TCP echo server."""
    srv = socket.socket()
    srv.bind(('127.0.0.1', 0))
    srv.listen(1)

    def serve() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while True:
                data = conn.recv(4096)
                if not data:
                    return
                conn.sendall(data)
    t = threading.Thread(target=serve, daemon=True)
    t.start()
    c = socket.create_connection(srv.getsockname())
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    line = b'00001 Get(X(), Y(), Z())\r\n'
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        c.sendall(line)
        got = b''
        while len(got) < len(line):
            got += c.recv(4096)
        times.append(time.perf_counter() - t0)
    c.close()
    t.join(5)
    srv.close()
    return statistics.median(times)


def _transact(client: Any, line: str, timeout: float = 120.0) -> list[str]:
    from ..ippdme.dialog import wait_lines
    tag = line[:5]
    n = len(client.received.lines)
    client.send(line)
    if not wait_lines(client, lambda ls: f'{tag} %' in ls[n:], timeout):
        raise RuntimeError(f'{line}: no "%" within {timeout:g} s')
    return [ln for ln in client.received.lines[n:] if ln.startswith(tag)]


def _get_latency(client: Any, n: int) -> float:
    times = []
    for i in range(n):
        tag = f'{10000 + i % 80000:05d}'
        t0 = time.perf_counter()
        lines = _transact(client, f'{tag} Get(X(), Y(), Z())')
        times.append(time.perf_counter() - t0)
        if len(lines) != 3:
            raise RuntimeError(f'Get: unexpected answer {lines}')
    return statistics.median(times)


def _sphere_program(n: int) -> list[str]:
    """PtMeas lines on the reference sphere (MachineCsy: centre (0, 0, -400) mm, r 4)."""
    lines = []
    golden = np.pi * (3 - np.sqrt(5))
    for k in range(n):
        elev = np.radians(25 + 55 * (k % 5) / 4) if n > 1 else np.pi / 2
        az = golden * k
        ijk = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
        c = np.array([0.0, 0.0, -400.0]) + 4.25 * ijk
        lines.append(f'{20000 + k:05d} PtMeas(X({c[0]:.4f}), Y({c[1]:.4f}), Z({c[2]:.4f}), '
                     f'IJK({ijk[0]:.6f}, {ijk[1]:.6f}, {ijk[2]:.6f}))')
    return lines


def _ptmeas_rate(client: Any, program: list[str]) -> tuple[float, int]:
    t0 = time.perf_counter()
    ok = 0
    for line in program:
        answer = _transact(client, line)
        ok += any(' # X(' in a for a in answer)
    return len(program) / (time.perf_counter() - t0), ok


def _protocol(gets: int) -> dict[str, Any]:
    from ..ippdme.dialog import TcpClient
    from ..ippdme.server import DmeServer
    from ..ippdme.session import DmeCore
    from ..ippdme.simulated import SimSphere, SimulatedMachine
    machine = SimulatedMachine([SimSphere((0.0, 0.0, 0.4), 0.004)])
    core = DmeCore(machine)
    server = DmeServer(core, '127.0.0.1', 0)
    address = server.start()
    client = TcpClient(*address)
    try:
        _transact(client, '00001 StartSession()')
        _transact(client, '00002 Home()')
        latency = _get_latency(client, gets)
        rate, ok = _ptmeas_rate(client, _sphere_program(max(50, gets // 2)))
    finally:
        client.close()
        server.stop()
        core.close()
    return {'get_latency_s': latency, 'ptmeas_per_s': rate, 'ptmeas_contacts': ok}


def _live(gets: int, points: int, rate_hz: float) -> dict[str, Any]:
    from rclpy.parameter import Parameter

    from .._share import config_dir
    from ..core.model.config_file import load_config
    from ..ippdme.dialog import TcpClient
    from ..nodes.ippdme_server import IppdmeServerNode
    from ..nodes.network import apply_network_profile
    from ..session.measure import live_stack
    apply_network_profile()
    cfg_dir = config_dir()
    config = load_config(cfg_dir / 'cmm.yaml').with_convention('rectangular')
    workpiece = cfg_dir / 'workpieces' / 'reference_sphere.yaml'
    shared = [Parameter(k, value=v) for k, v in config.to_parameters().items()]
    result: dict[str, Any] = {}
    errors: list[BaseException] = []
    with live_stack(config, workpiece, rate_hz=rate_hz) as (stack, _nodes):
        node = stack.add(IppdmeServerNode(context=stack.context, parameter_overrides=[
            *shared, Parameter('ippdme.port', value=0)]))
        if not stack.spin_until(lambda: node.machine._point is not None
                                and node.machine._probe_pub.get_subscription_count() > 0, 30.0):
            raise RuntimeError('the live stack did not come up within 30 s')
        done = threading.Event()

        def client_run() -> None:
            client = TcpClient(*node.address)
            try:
                _transact(client, '00001 StartSession()')
                _transact(client, '00002 Home()')
                _transact(client, '00003 OnPtMeasReport(X(), Y(), Z(), IJK(), ER())')
                result['get_latency_s'] = _get_latency(client, gets)
                r, ok = _ptmeas_rate(client, _sphere_program(points))
                result['ptmeas_per_s'], result['ptmeas_contacts'] = r, ok
                _transact(client, '00004 EndSession()')
            except BaseException as exc:  # reported in the main thread
                errors.append(exc)
            finally:
                client.close()
                done.set()
        t = threading.Thread(target=client_run, daemon=True)
        t.start()
        stack.spin_until(done.is_set, 600.0)
        t.join(10)
    if errors:
        raise RuntimeError(f'live ippdme benchmark: {errors[0]}')
    return result


def run(args: argparse.Namespace) -> dict[str, Any]:
    gets, points, rate_hz = (o.value(args) for o in OPTIONS)
    echo = _echo_rtt(gets)
    proto = _protocol(gets)
    print(f'ippdme protocol (simulated machine, TCP loopback): Get(X(), Y(), Z()) '
          f'{proto["get_latency_s"] * 1e3:.3f} ms median (TCP echo baseline '
          f'{echo * 1e3:.3f} ms), PtMeas {proto["ptmeas_per_s"]:.0f} points/s '
          f'(instant motion: the protocol ceiling)')
    out: dict[str, Any] = {'tcp_echo_s': echo, 'protocol': proto}
    if not getattr(args, 'ippdme_no_live', False):
        live = _live(gets, points, rate_hz)
        print(f'ippdme live stack ({rate_hz:g} Hz, reference sphere): Get(X(), Y(), Z()) '
              f'{live["get_latency_s"] * 1e3:.3f} ms median, PtMeas '
              f'{live["ptmeas_per_s"]:.3f} points/s ({live["ptmeas_contacts"]} of {points} '
              'contacts; approach, search at probe.speed and retract per point)')
        out['live'] = live
    return out
