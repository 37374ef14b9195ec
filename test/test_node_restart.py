"""Killing and restarting ``kinematics_node`` mid-session (every node its own process).

The interferometer, the guard and the recorder keep running; the gap is visible in the
bag (``/probe/point`` stamps jump while ``/joint_states`` stays complete) and in
``/diagnostics`` (no kinematics status during the gap, its counters start again).
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from _faults import Stack, bag_diagnostics, grid_gaps, listen, pause, statuses
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402

from cmm_ros.bag.reader import bag_info, read_joint_states, read_probe_points  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess]

RATE = 500.0
PERIOD_NS = int(1e9 / RATE)
GAP_S = 2.5


def test_kinematics_restart_leaves_the_rest_running_gap_visible(probe, tmp_path) -> None:
    node, spin = probe
    diags = listen(node, DiagnosticArray, '/diagnostics', 100)
    accepted = listen(node, PointStamped, 'target/accepted', 10)
    req = node.create_publisher(PointStamped, 'target/request', 10)
    bag = tmp_path / 'restart.mcap'
    t0 = time.monotonic()
    stack = Stack(tmp_path, node, spin, RATE, bag)
    print(f'stack up in {time.monotonic() - t0:.1f} s')
    try:
        def kin_count() -> int:
            st = statuses(diags, 'kinematics_node')
            return int(st[-1].values and dict((kv.key, kv.value) for kv in st[-1].values)
                       .get('count', 0)) if st else 0
        def counting(since: int = 0) -> int:
            return sum(1 for st in statuses(diags[since:], 'kinematics_node')
                       if any(kv.key == 'count' and kv.value != '0' for kv in st.values))
        # two statuses with a count: the earlier one has surely reached the recorder (the
        # last one before a SIGKILL may not: its reliable repair dies with the process)
        wait_for(lambda: kin_count() > 200 and counting() >= 2, 30.0, spin,
                 'kinematics measuring')
        kin = stack.procs['kinematics']
        kin.popen.send_signal(signal.SIGKILL)
        kin.popen.wait(timeout=10)
        n_diag = len(diags)
        pause(GAP_S, spin)
        # the others keep reporting (a condition, bounded: a 1 Hz status can be late by
        # seconds on a loaded machine, so no "within the gap" timing is asserted)
        wait_for(lambda: statuses(diags[n_diag:], 'interferometer_node')
                 and statuses(diags[n_diag:], 'workspace_guard_node'), 30.0, spin,
                 'driver and guard still reporting')
        during = diags[n_diag:]
        print('statuses during the gap:', [st.name for a in during for st in a.status])
        assert stack.procs['interferometer'].alive() and stack.procs['guard'].alive()
        assert stack.procs['recorder'].alive()
        assert not statuses(during, 'kinematics_node'), 'killed node still reporting'
        stack.restart_kinematics(2)
        n_diag = len(diags)
        try:
            wait_for(lambda: statuses(diags[n_diag:], 'kinematics_node') and kin_count() > 0,
                     30.0, spin, 'restarted kinematics measuring')
        except AssertionError as exc:
            raise AssertionError(f'{exc}\n{stack.explain(diags[n_diag:])}') from None
        m = PointStamped()
        m.header.frame_id = 'cmm_frame'
        m.point.x, m.point.y, m.point.z = 0.0, 0.01, 0.41
        # matched both ways before the one request: neither it nor its verdict can be lost
        wait_for(lambda: req.get_subscription_count() >= 1 and accepted.matched(), 30.0, spin,
                 'the guard matched with this probe')
        req.publish(m)
        wait_for(lambda: accepted, 10.0, spin, 'guard still answering')
        # two statuses of the new process with a count: the earlier one has surely reached
        # the recorder (as before the kill), so the bag has a status after the restart
        wait_for(lambda: counting(n_diag) >= 2, 30.0, spin, 'restarted kinematics reporting')
    finally:
        t1 = time.monotonic()
        rcs = stack.stop()
        print(f'run {t1 - t0:.1f} s, stop {time.monotonic() - t1:.1f} s: {stack.stop_s}')
    assert rcs['recorder'] == 0 and rcs['interferometer'] == 0, rcs

    info = bag_info(bag)
    assert info.complete
    js = read_joint_states(bag)
    pp = read_probe_points(bag)
    js_missing, _ = grid_gaps(js.stamp_ns, PERIOD_NS)
    pp_missing, pp_gap = grid_gaps(pp.stamp_ns, PERIOD_NS)
    # the driver and the recorder went on: joint_states complete up to the driver's last
    # status but for what the driver itself counted skipped (starved > 1 s on a loaded
    # machine); probe/point has the gap
    drv = bag_diagnostics(bag, 'interferometer_node')[-1][1]
    upto = js.stamp_ns[js.stamp_ns <= int(drv['last_stamp_ns'])]
    assert grid_gaps(upto, PERIOD_NS)[0] == int(drv['samples_skipped']), drv
    assert pp_gap * PERIOD_NS * 1e-9 >= GAP_S
    # (the interferometer's writer may match the kinematics reader a few samples before
    # the recorder's: compare from the recorder's first joint_states on)
    extra = set(pp.stamp_ns[pp.stamp_ns >= js.stamp_ns[0]].tolist()) - set(js.stamp_ns.tolist())
    assert not extra, (len(extra), (min(extra) - js.stamp_ns[0]) * 1e-9)
    kin_diag = bag_diagnostics(bag, 'kinematics_node')
    print('live kinematics statuses (count):',
          [dict((kv.key, kv.value) for kv in st.values)['count']
           for st in statuses(diags, 'kinematics_node')])
    print('bag kinematics statuses (count):', [v['count'] for _, v in kin_diag])
    times = np.array([t for t, _ in kin_diag])
    sim_times = np.array([t for t, _ in bag_diagnostics(bag, 'interferometer_node')])
    counts = [int(v['count']) for _, v in kin_diag]
    diag_gap = float(np.diff(times).max()) * 1e-9
    restart = int(np.argmax(np.diff(times))) + 1       # first status after the gap
    assert diag_gap >= GAP_S
    # the driver kept reporting after the kill (checked live above) and to the end
    assert sim_times.size and sim_times[-1] > times[restart]
    assert counts[restart - 1] > 0
    # a fresh process: its count is exactly the probe points it published, all of which
    # are in the bag (it took no sample before the recorder matched: wait_for_subscribers);
    # a counter carried over from the killed process would add that one's count
    gap_end = int(pp.stamp_ns[np.argmax(np.diff(pp.stamp_ns)) + 1])
    first = next(i for i in range(restart, len(kin_diag)) if counts[i] > 0)
    last_stamp = int(kin_diag[first][1]['last_stamp_ns'])
    assert kin_diag[first][1]['state'] == 'measuring'
    assert kin_diag[first][1]['started_without_subscribers'] == 'False'
    n_after = int(np.count_nonzero((pp.stamp_ns >= gap_end) & (pp.stamp_ns <= last_stamp)))
    assert counts[first] == n_after, (counts[restart - 1], counts[first], n_after)
    # and so for its last recorded status: nothing it published went unrecorded
    last = kin_diag[-1][1]
    assert int(np.count_nonzero((pp.stamp_ns >= gap_end)
                                & (pp.stamp_ns <= int(last['last_stamp_ns'])))) \
        == int(last['count'])
    print(f'restart: joint_states {len(js)} (missing {js_missing}), probe/point {len(pp)} '
          f'(missing {pp_missing}, largest gap {pp_gap * PERIOD_NS * 1e-9:.3f} s), kinematics '
          f'diagnostics gap {diag_gap:.3f} s, count {counts[restart - 1]} -> {counts[first]}'
          f' ({n_after} probe points of the new process recorded by then)'
          f', interferometer diagnostics max interval '
          f'{float(np.diff(sim_times).max()) * 1e-9:.3f} s')
