"""A session whose guard is SIGSTOPped longer than the former verdict timeout (issue 27).

The interferometer, kinematics and the session driver in this process; the real
``workspace_guard_node`` executable beside them, stopped for 5 s (the driver used to give
up after 2 s and take the next verdict for the next target) while one refused and one
accepted target wait for their verdicts. Every target's recorded verdict must be what the
guard decides for its point (computed with cmm_ros.core.model.guard).
"""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest
from _faults import node_proc
from conftest import CONFIG, wait_for

from cmm_ros.session import Target
from cmm_ros.session.verdicts import TRANSIENT

pytest.importorskip('rclpy')
pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

STOP_S = 5.0        # > 2 s: the former verdict timeout, and guard.max_request_age
SIGMA_MAX = 1.75e-6


def test_guard_stopped_longer_than_the_old_verdict_timeout(tmp_path) -> None:
    from rclpy.parameter import Parameter

    from cmm_ros.core.model.config_file import load_config
    from cmm_ros.core.model.guard import GuardLimits, WorkspaceGuard
    from cmm_ros.nodes.interferometer_node import InterferometerNode
    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.session.driver import SessionDriver
    from cmm_ros.session.stack import Stack, _parameters

    cfg = load_config(CONFIG)     # what the guard executable reads (--params-file)
    plan = [Target('centre', (0.0, 0.0, 0.4), 0.2),
            Target('corner', (0.05, 0.05, 0.45), 0.2),      # stopped, refused
            Target('side', (0.01, 0.0, 0.41), 0.2),         # stopped, accepted
            Target('far', (0.0, 0.0, 0.6), 0.2),
            Target('outside', (0.3, 0.0, 0.4), 0.2),
            Target('back', (0.0, 0.0, 0.4), 0.2)]
    stopped = {1, 2}
    guard = WorkspaceGuard(cfg, GuardLimits(sigma_max=SIGMA_MAX))
    truth = [guard.decide(t.point).reason or 'accepted' for t in plan]
    assert truth == ['accepted', 'sigma_too_high', 'accepted', 'unreachable',
                     'outside_frame', 'accepted']
    proc = node_proc('workspace_guard_node', tmp_path, '-p', f'guard.sigma_max:={SIGMA_MAX}')
    timers: list[threading.Timer] = []
    results = []
    try:
        params = _parameters(cfg, 3, 200.0, 0.1, 1e-9, SIGMA_MAX, None, (0.0, 0.0, 0.4), {})
        with Stack('events', network=True) as stack:
            ctx = stack.context
            stack.add(InterferometerNode(context=ctx,
                                         parameter_overrides=params['interferometer_node']))
            stack.add(KinematicsNode(context=ctx, parameter_overrides=[
                *params['kinematics_node'], Parameter('max_sample_age', value=30.0)]))
            driver = stack.add(SessionDriver(plan, context=ctx))
            wait_for(lambda: driver.poses and driver.count_publishers('target/rejected') > 0
                     and driver._request.get_subscription_count() > 0, 30.0,
                     lambda: stack.spin_once(0.02), 'the stack and the guard process')
            end = time.monotonic() + 120.0

            def spin_until(cond, limit):
                return stack.spin_until(cond, limit, end)
            for i in range(len(plan)):
                if i in stopped:
                    proc.popen.send_signal(signal.SIGSTOP)
                    timers.append(threading.Timer(
                        STOP_S, lambda: proc.popen.send_signal(signal.SIGCONT)))
                    timers[-1].start()
                    t0 = time.monotonic()
                results.append(driver.measure(
                    i, spin_until, arrive_tol=20e-6, settle=0.05, rate_hz=200.0,
                    max_speed=0.1, expired=lambda: time.monotonic() > end, log=print))
                if i in stopped:
                    assert time.monotonic() - t0 > STOP_S - 0.5   # it did wait the stop out
            book = driver.book
            verdicts = {i: [v.status for v in book.verdicts(i)] for i in range(len(plan))}
            counts = (book.unknown, book.duplicates, book.late)
    finally:
        for t in timers:
            t.cancel()
        proc.popen.send_signal(signal.SIGCONT)
        rc = proc.stop()
    print({i: v for i, v in verdicts.items()}, counts)
    assert [r.status for r in results] == truth
    assert [r.verdict for r in results] == truth
    for i in stopped:
        # the request sent during the stop was older than guard.max_request_age when the
        # guard went on: refused stale, then a fresh request got the verdict on the target
        assert verdicts[i][0] == 'stale', verdicts[i]
        assert {v for v in verdicts[i] if v not in TRANSIENT} == {truth[i]}, verdicts[i]
        assert results[i].requests >= 2
    for r in results:
        if r.status == 'accepted':
            assert len(r.points) > 0.5 * 0.2 * 200
            assert np.linalg.norm(r.mean - np.asarray(r.target.point)) < 1e-4
        else:
            assert (r.guard['x'], r.guard['y'], r.guard['z']) == r.target.point
    assert counts == (0, 0, 0)
    assert rc == 0, proc.output()
