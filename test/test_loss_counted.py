"""Every loss counted exactly: a 3 s SIGSTOP of the recorder or of kinematics_node at 1 kHz
(real executables), the counted loss against the true one from the 1 ms stamp grid."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from _faults import (
    Chain,
    bag_diagnostics,
    grid_gaps,
    listen,
    matched_publisher,
    node_proc,
    node_values,
    pause,
    sigstopped,
    wait_file_quiet,
)
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cmm_ros.bag.reader import iter_messages, read_joint_states  # noqa: E402
from cmm_ros.nodes.qos import command_qos, data_qos, diagnostics_qos  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

PERIOD_NS = 1_000_000
STOP_S = 3.0
BUDGET = 10_000     # sample periods the driver spends (10 s at 1 kHz), from matching on


def _metadata(path) -> dict[str, dict[str, str]]:
    with open(path, 'rb') as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def _point_stamps(path) -> np.ndarray:
    from rclpy.serialization import deserialize_message
    out = []
    for m in iter_messages(path, '/probe/point'):
        st = deserialize_message(m.data, PointStamped).header.stamp
        out.append(st.sec * 1_000_000_000 + st.nanosec)
    return np.array(out, dtype=np.int64)


def _states(diags, name: str, done) -> list[dict[str, str]]:
    """The statuses of node ``name`` received so far for which ``done(values)`` holds."""
    return [v for v in node_values(diags, name) if done(v)]


def _driver_done(v: dict[str, str]) -> bool:
    return v.get('state') == 'done'


def test_sigstop_of_the_recorder_loss_counted_exactly(probe, tmp_path) -> None:
    """The truth is the driver's own budget: it publishes or skips exactly BUDGET sample
    periods, starting only once the recorder and this probe are matched, so every one of
    them is recorded, lost by the recorder or counted as skipped by the driver (a starved
    driver under load skips; the recorder cannot see that in sequence numbers)."""
    node, spin = probe
    seen = listen(node, JointState, 'joint_states', data_qos(1000))
    diags = listen(node, DiagnosticArray, '/diagnostics', diagnostics_qos())
    bag = tmp_path / 'stopped.mcap'
    # the driver's clock starts once the recorder and this probe are matched (2 readers)
    with Chain(tmp_path, bag, ['joint_states'], readers=2, budget=BUDGET) as chain:
        wait_for(lambda: len(seen) >= 300, 60.0, spin, 'samples flowing')
        with sigstopped(chain.recorder):
            pause(STOP_S, spin)
        wait_for(lambda: _states(diags, 'interferometer_node', _driver_done), 60.0, spin,
                 'the driver to spend its budget')
        final = _states(diags, 'interferometer_node', _driver_done)[-1]
        chain.driver.stop()
        wait_file_quiet(bag, 1.0, 30.0)
    rc = chain.rcs['recorder']
    out = chain.recorder.output()
    js = read_joint_states(bag)
    skipped = int(final['samples_skipped'])
    assert int(final['samples_published']) + skipped == BUDGET
    missing, largest = grid_gaps(js.stamp_ns, PERIOD_NS)
    m = re.search(r'session_recorder: lost (\d+) message', out)
    assert m, out
    counted = int(m.group(1))
    meta = _metadata(bag)['cmm_ros.recording']
    truth = BUDGET - skipped - len(js.stamp_ns)
    print(f'recorder SIGSTOP {STOP_S} s at 1 kHz: {len(js.stamp_ns)} of {BUDGET} joint_states '
          f'recorded, driver skipped {skipped}, lost {truth} (grid: {missing} missing, largest '
          f'gap {largest}); recorder counted {counted}, exit {rc}, record '
          f'{meta["complete"]} lost_total {meta["lost_total"]}')
    assert truth > 500, 'the stop must have cost samples (publisher keeps 1000)'
    # and the recorder resumed after SIGCONT: the stop explains the whole loss
    assert truth < (STOP_S + 1.0) * 1000, 'more lost than the stop can explain'
    assert counted == truth
    assert meta['complete'] == 'false' and int(meta['lost_total']) == truth
    assert rc == 1 and 'partial' in out


def test_sigstop_of_kinematics_loss_counted_exactly(probe, tmp_path) -> None:
    """The truth is the grid of the recorded probe points. The driver spends a budget of
    BUDGET periods, so the end is known: once kinematics has taken or counted missing
    every one of them (samples_accepted + rejected_total + samples_missing, said in two
    statuses: the earlier has reached the recorder), its last recorded status is final."""
    node, spin = probe
    seen = listen(node, PointStamped, 'probe/point', data_qos(1000))
    diags = listen(node, DiagnosticArray, '/diagnostics', diagnostics_qos())
    bag = tmp_path / 'kin.mcap'

    def drained(v: dict[str, str]) -> bool:   # every period taken, refused or missing
        return (int(v['samples_accepted']) + int(v['rejected_total'])
                + int(v['samples_missing'])) >= BUDGET
    # the chain starts on matching, not on a sleep: kinematics waits for the recorder's
    # (and this probe's) readers, the driver's clock for kinematics' subscription
    with Chain(tmp_path, bag, ['probe/point', 'probe/pose', '/diagnostics'], readers=1,
               budget=BUDGET, kinematics=True) as chain:
        wait_for(lambda: len(seen) >= 300, 60.0, spin, 'probe points flowing')
        with sigstopped(chain.kinematics):
            pause(STOP_S, spin)
        wait_for(lambda: len(_states(diags, 'kinematics_node', drained)) >= 2, 60.0, spin,
                 'kinematics to account for the driver\'s whole budget, twice')
        chain.driver.stop()
        wait_file_quiet(bag, 1.0, 30.0)
    out = chain.recorder.output()
    pts = _point_stamps(bag)
    grid_missing, largest = grid_gaps(pts, PERIOD_NS)
    m = re.search(r'session_recorder: lost (\d+) message', out)
    assert m, out
    rec_lost = int(m.group(1))           # the recorder's own loss (all topics), counted
    status = bag_diagnostics(bag, 'kinematics_node')[-1][1]
    counted = int(status['samples_missing'])
    print(f'kinematics SIGSTOP {STOP_S} s at 1 kHz: {len(pts)} probe points recorded, '
          f'missing on the grid {grid_missing} (largest gap {largest}); kinematics counted '
          f'{counted} (rejected_total {status["rejected_total"]}), recorder lost {rec_lost}')
    assert grid_missing > 500
    assert status['rejected_total'] == '0'
    assert counted + rec_lost == grid_missing


def test_sigstop_of_the_guard_dropped_requests_counted_exactly(probe, tmp_path) -> None:
    node, spin = probe
    # no stamp check here: every request that reaches the guard is accepted
    guard = node_proc('workspace_guard_node', tmp_path, '-p', 'guard.max_request_age:=0.0')
    accepted = listen(node, PointStamped, 'target/accepted', 10000)
    rejected = listen(node, DiagnosticStatus, 'target/rejected', 10000)
    diags = listen(node, DiagnosticArray, '/diagnostics', diagnostics_qos())

    def request(y: float = 0.01) -> None:
        m = PointStamped()
        m.header.frame_id = 'cmm_frame'
        m.header.stamp = node.get_clock().now().to_msg()
        m.point.x, m.point.y, m.point.z = 0.0, y, 0.4
        pub.publish(m)
    try:
        # matched both ways (not only seen in the graph): request and verdict delivered
        pub = matched_publisher(node, PointStamped, 'target/request', command_qos(), spin,
                                timeout=30.0)                                # keeps 100
        wait_for(lambda: accepted.matched() and rejected.matched(), 30.0, spin, 'guard')
        # our reader matching the guard's writer does not mean its writer matched our
        # reader (a verdict sent before that is lost: one CI run): warm-up requests, marked
        # y = 0.005, until one is answered; only the test's own requests count below
        warm_end = time.monotonic() + 30.0
        while not accepted and time.monotonic() < warm_end:
            request(0.005)
            step_end = time.monotonic() + 0.5
            while not accepted and time.monotonic() < step_end:
                spin()
        assert accepted, 'no verdict from the guard within 30 s of warm-up requests'
        sent = 0
        with sigstopped(guard):
            start = time.monotonic()
            while time.monotonic() - start < STOP_S:  # 100 Hz for 3 s while it is stopped
                if sent < (time.monotonic() - start) * 100:
                    request()
                    sent += 1
                spin()
            request(0.011)            # the last one, marked: it is always in the history
            sent += 1
        wait_for(lambda: accepted and accepted[-1].point.y == 0.011, 30.0, spin,
                 'the last request answered')
        answered = sum(1 for a in accepted if a.point.y in (0.01, 0.011))
        n_diag = len(diags)
        wait_for(lambda: node_values(diags[n_diag:], 'workspace_guard_node'), 10.0, spin,
                 'a status after the backlog')
    finally:
        guard.stop()
    status = node_values(diags[n_diag:], 'workspace_guard_node')[-1]
    counted = int(status['requests_dropped'])
    print(f'guard SIGSTOP {STOP_S} s: {sent} requests sent during the stop, {answered} '
          f'answered, counted dropped {counted}')
    assert not rejected and answered < sent
    assert counted == sent - answered


def test_sigstop_of_the_driver_skipped_samples_counted_exactly(probe, tmp_path) -> None:
    """The truth is the grid of the recorded joint_states; the driver counts what it could
    not publish (samples_skipped). It spends a budget, so its final count is known: the
    last recorded status once it said 'done' twice (the earlier has reached the recorder)."""
    node, spin = probe
    diags = listen(node, DiagnosticArray, '/diagnostics', diagnostics_qos())
    bag = tmp_path / 'drv.mcap'
    # the driver's clock starts once the recorder's reader is matched
    with Chain(tmp_path, bag, ['joint_states', '/diagnostics'], readers=1,
               budget=BUDGET) as chain:
        wait_for(lambda: _states(diags, 'interferometer_node',
                                 lambda v: v.get('state') == 'publishing'), 30.0, spin,
                 'the driver publishing')
        with sigstopped(chain.driver):
            pause(STOP_S, spin)
        wait_for(lambda: len(_states(diags, 'interferometer_node', _driver_done)) >= 2, 60.0,
                 spin, 'the driver to spend its budget, said twice')
        chain.driver.stop()
        wait_file_quiet(bag, 1.0, 30.0)
    out = chain.recorder.output()
    js = read_joint_states(bag)
    missing, largest = grid_gaps(js.stamp_ns, PERIOD_NS)
    skipped = int(bag_diagnostics(bag, 'interferometer_node')[-1][1]['samples_skipped'])
    rec_line = re.search(r'lost \d+ message', out)
    print(f'driver SIGSTOP {STOP_S} s: missing on the grid {missing} (largest gap {largest}), '
          f'driver samples_skipped {skipped}; recorder: {rec_line and rec_line.group(0)}')
    assert 'lost 0 messages' in out
    assert missing > 500 and missing == skipped
