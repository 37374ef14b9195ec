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
    node, spin = probe
    bag = tmp_path / 'stopped.mcap'
    rec = recorder_proc(bag, tmp_path, ['joint_states'])
    sim = None
    try:
        wait_for(lambda: node.count_subscribers('joint_states') >= 1, 30.0, spin, 'recorder')
        sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=1000.0',
                        '-p', 'simulator.true_geometry:=nominal')
        wait_for(lambda: bag.exists() and bag.stat().st_size > 20_000, 30.0, spin,
                 'recording under way')
        rec.popen.send_signal(signal.SIGSTOP)
        _sleep(spin, STOP_S)
        rec.popen.send_signal(signal.SIGCONT)
        _sleep(spin, 1.5)
        sim.stop()
        wait_file_quiet(bag, 1.0, 30.0)
    finally:
        if sim is not None:
            sim.stop()
        rec.popen.send_signal(signal.SIGCONT)
        rc = rec.stop()
    out = rec.output()
    js = read_joint_states(bag)
    missing, largest = grid_gaps(js.stamp_ns, PERIOD_NS)
    m = re.search(r'session_recorder: lost (\d+) message', out)
    assert m, out
    counted = int(m.group(1))
    meta = _metadata(bag)['cmm_ros.recording']
    print(f'recorder SIGSTOP {STOP_S} s at 1 kHz: {len(js.stamp_ns)} joint_states recorded, '
          f'missing on the grid {missing} (largest gap {largest}), counted {counted}, '
          f'exit {rc}, record {meta["complete"]} lost_total {meta["lost_total"]}')
    assert missing > 500, 'the stop must have cost samples (publisher keeps 1000)'
    assert counted == missing
    assert meta['complete'] == 'false' and int(meta['lost_total']) == missing
    assert rc == 1 and 'partial' in out


def test_sigstop_of_kinematics_loss_counted_exactly(probe, tmp_path) -> None:
    node, spin = probe
    bag = tmp_path / 'kin.mcap'
    rec = recorder_proc(bag, tmp_path, ['probe/point', '/diagnostics'])
    kin = node_proc('kinematics_node', tmp_path)
    sim = None
    try:
        wait_for(lambda: node.count_subscribers('probe/point') >= 1
                 and node.count_subscribers('joint_states') >= 1, 30.0, spin,
                 'recorder and kinematics')
        sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=1000.0',
                        '-p', 'simulator.true_geometry:=nominal')
        wait_for(lambda: bag.exists() and bag.stat().st_size > 20_000, 30.0, spin,
                 'probe points recorded')
        kin.popen.send_signal(signal.SIGSTOP)
        _sleep(spin, STOP_S)
        kin.popen.send_signal(signal.SIGCONT)
        _sleep(spin, 3.0)           # two kinematics statuses after the gap
        sim.stop()
        _sleep(spin, 2.5)
        wait_file_quiet(bag, 1.0, 30.0)
    finally:
        if sim is not None:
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
