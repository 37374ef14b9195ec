"""Every loss counted exactly: a 3 s SIGSTOP of the recorder or of kinematics_node at 1 kHz
(real executables), the counted loss against the true one from the 1 ms stamp grid."""

from __future__ import annotations

import re
import signal
import time

import numpy as np
import pytest
from _faults import bag_diagnostics, grid_gaps, node_proc, recorder_proc, wait_file_quiet
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from mcap.reader import make_reader  # noqa: E402

from cmm_ros.bag.reader import iter_messages, read_joint_states  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

PERIOD_NS = 1_000_000
STOP_S = 3.0


def _sleep(spin, seconds: float) -> None:
    end = time.monotonic() + seconds
    wait_for(lambda: time.monotonic() >= end, seconds + 5.0, spin, f'{seconds} s')


def _metadata(path) -> dict[str, dict[str, str]]:
    with open(path, 'rb') as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def _point_stamps(path) -> np.ndarray:
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import deserialize_message
    out = []
    for m in iter_messages(path, '/probe/point'):
        st = deserialize_message(m.data, PointStamped).header.stamp
        out.append(st.sec * 1_000_000_000 + st.nanosec)
    return np.array(out, dtype=np.int64)


def test_sigstop_of_the_recorder_loss_counted_exactly(probe, tmp_path) -> None:
    """The truth is the driver's own budget: it publishes or skips exactly BUDGET sample
    periods, starting only once the recorder and this probe are matched, so every one of
    them is recorded, lost by the recorder or counted as skipped by the driver (a starved
    driver under load skips; the recorder cannot see that in sequence numbers)."""
    from _faults import diag_values, statuses
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from cmm_ros.nodes.qos import data_qos, diagnostics_qos
    node, spin = probe
    budget = 10_000
    seen: list = []
    diags: list = []
    node.create_subscription(JointState, 'joint_states', seen.append, data_qos(1000))
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, diagnostics_qos())
    bag = tmp_path / 'stopped.mcap'
    rec = recorder_proc(bag, tmp_path, ['joint_states'])
    sim = None

    def driver_done() -> dict[str, str] | None:
        done = [diag_values(s) for s in statuses(diags, 'interferometer_node')]
        done = [v for v in done if v.get('state') == 'done']
        return done[-1] if done else None
    try:
        wait_for(lambda: node.count_subscribers('joint_states') >= 2, 30.0, spin, 'recorder')
        sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=1000.0',
                        '-p', 'simulator.true_geometry:=nominal',
                        '-p', f'max_samples:={budget}', '-p', 'wait_for_subscribers:=2')
        wait_for(lambda: len(seen) >= 300, 60.0, spin, 'samples flowing')
        rec.popen.send_signal(signal.SIGSTOP)
        _sleep(spin, STOP_S)
        rec.popen.send_signal(signal.SIGCONT)
        wait_for(driver_done, 60.0, spin, 'the driver to spend its budget')
        final = driver_done()
        assert final is not None
        sim.stop()
        wait_file_quiet(bag, 1.0, 30.0)
    finally:
        if sim is not None:
            sim.stop()
        rec.popen.send_signal(signal.SIGCONT)
        rc = rec.stop()
    out = rec.output()
    js = read_joint_states(bag)
    skipped = int(final['samples_skipped'])
    assert int(final['samples_published']) + skipped == budget
    missing, largest = grid_gaps(js.stamp_ns, PERIOD_NS)
    m = re.search(r'session_recorder: lost (\d+) message', out)
    assert m, out
    counted = int(m.group(1))
    meta = _metadata(bag)['cmm_ros.recording']
    truth = budget - skipped - len(js.stamp_ns)
    print(f'recorder SIGSTOP {STOP_S} s at 1 kHz: {len(js.stamp_ns)} of {budget} joint_states '
          f'recorded, driver skipped {skipped}, lost {truth} (grid: {missing} missing, largest '
          f'gap {largest}); recorder counted {counted}, exit {rc}, record '
          f'{meta["complete"]} lost_total {meta["lost_total"]}')
    assert truth > 500, 'the stop must have cost samples (publisher keeps 1000)'
    assert counted == truth
    assert meta['complete'] == 'false' and int(meta['lost_total']) == truth
    assert rc == 1 and 'partial' in out


def test_sigstop_of_kinematics_loss_counted_exactly(probe, tmp_path) -> None:
    from geometry_msgs.msg import PointStamped

    from cmm_ros.nodes.qos import data_qos
    node, spin = probe
    seen: list = []
    node.create_subscription(PointStamped, 'probe/point', seen.append, data_qos(1000))
    bag = tmp_path / 'kin.mcap'
    rec = recorder_proc(bag, tmp_path, ['probe/point', 'probe/pose', '/diagnostics'])
    # the chain starts on matching, not on a sleep: kinematics waits for the recorder's
    # (and this probe's) readers, the driver's clock for kinematics' subscription
    kin = node_proc('kinematics_node', tmp_path, '-p', 'wait_for_subscribers:=1')
    sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=1000.0',
                    '-p', 'simulator.true_geometry:=nominal', '-p', 'wait_for_subscribers:=1')
    try:
        wait_for(lambda: len(seen) >= 300, 60.0, spin, 'probe points flowing')
        kin.popen.send_signal(signal.SIGSTOP)
        _sleep(spin, STOP_S)
        kin.popen.send_signal(signal.SIGCONT)
        _sleep(spin, 3.0)           # two kinematics statuses after the gap
        sim.stop()
        _sleep(spin, 2.5)
        wait_file_quiet(bag, 1.0, 30.0)
    finally:
        sim.stop()
        kin.popen.send_signal(signal.SIGCONT)
        kin.stop()
        rec.stop()
    out = rec.output()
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
    from _faults import diag_values, statuses
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PointStamped

    from cmm_ros.nodes.qos import command_qos, diagnostics_qos
    node, spin = probe
    # no stamp check here: every request that reaches the guard is accepted
    guard = node_proc('workspace_guard_node', tmp_path, '-p', 'guard.max_request_age:=0.0')
    accepted: list = []
    diags: list = []
    sub_acc = node.create_subscription(PointStamped, 'target/accepted', accepted.append, 10000)
    rejected: list = []
    sub_rej = node.create_subscription(DiagnosticStatus, 'target/rejected', rejected.append,
                                       10000)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, diagnostics_qos())
    pub = node.create_publisher(PointStamped, 'target/request', command_qos())  # keeps 100

    def request(y: float = 0.01) -> None:
        m = PointStamped()
        m.header.frame_id = 'cmm_frame'
        m.header.stamp = node.get_clock().now().to_msg()
        m.point.x, m.point.y, m.point.z = 0.0, y, 0.4
        pub.publish(m)
    try:
        # matched both ways (not only seen in the graph): request and verdict delivered
        wait_for(lambda: pub.get_subscription_count() >= 1
                 and sub_acc.get_publisher_count() >= 1
                 and sub_rej.get_publisher_count() >= 1, 30.0, spin, 'guard')
        request()
        wait_for(lambda: accepted, 30.0, spin, 'first verdict')
        before = len(accepted)
        guard.popen.send_signal(signal.SIGSTOP)
        sent = 0
        start = time.monotonic()
        while time.monotonic() - start < STOP_S:      # 100 Hz for 3 s while it is stopped
            if sent < (time.monotonic() - start) * 100:
                request()
                sent += 1
            spin()
        request(0.011)            # the last one, marked: it is always in the history
        sent += 1
        guard.popen.send_signal(signal.SIGCONT)
        wait_for(lambda: accepted and accepted[-1].point.y == 0.011, 30.0, spin,
                 'the last request answered')
        answered = len(accepted) - before
        n_diag = len(diags)
        wait_for(lambda: statuses(diags[n_diag:], 'workspace_guard_node'), 10.0, spin,
                 'a status after the backlog')
    finally:
        guard.popen.send_signal(signal.SIGCONT)
        guard.stop()
    status = diag_values(statuses(diags[n_diag:], 'workspace_guard_node')[-1])
    counted = int(status['requests_dropped'])
    print(f'guard SIGSTOP {STOP_S} s: {sent} requests sent during the stop, {answered} '
          f'answered, counted dropped {counted}')
    assert not rejected and answered < sent
    assert counted == sent - answered


def test_sigstop_of_the_driver_skipped_samples_counted_exactly(probe, tmp_path) -> None:
    node, spin = probe
    bag = tmp_path / 'drv.mcap'
    rec = recorder_proc(bag, tmp_path, ['joint_states', '/diagnostics'])
    # the driver's clock starts once the recorder's reader is matched
    sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=1000.0',
                    '-p', 'simulator.true_geometry:=nominal', '-p', 'wait_for_subscribers:=1')
    try:
        wait_for(lambda: bag.exists() and bag.stat().st_size > 20_000, 30.0, spin,
                 'recording under way')
        sim.popen.send_signal(signal.SIGSTOP)
        _sleep(spin, STOP_S)
        sim.popen.send_signal(signal.SIGCONT)
        _sleep(spin, 3.0)            # two driver statuses after the gap
        sim.stop()
        wait_file_quiet(bag, 1.0, 30.0)
    finally:
        sim.popen.send_signal(signal.SIGCONT)
        sim.stop()
        rec.stop()
    out = rec.output()
    js = read_joint_states(bag)
    missing, largest = grid_gaps(js.stamp_ns, PERIOD_NS)
    skipped = int(bag_diagnostics(bag, 'interferometer_node')[-1][1]['samples_skipped'])
    rec_line = re.search(r'lost \d+ message', out)
    print(f'driver SIGSTOP {STOP_S} s: missing on the grid {missing} (largest gap {largest}), '
          f'driver samples_skipped {skipped}; recorder: {rec_line and rec_line.group(0)}')
    assert 'lost 0 messages' in out
    assert missing > 500 and missing == skipped
