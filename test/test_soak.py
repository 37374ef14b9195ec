"""Load and soak: the whole stack at 1 kHz for 60 s, every node its own process.

interferometer_node (1 kHz) -> kinematics_node -> probe/point + probe/pose, the guard
answering a target every 5 s, and session_recorder recording every topic. Measured
and printed (docs/reliability.md quotes it): messages lost per topic (counted on the
exact 1 ms stamp grid and by matching stamps), RSS of each process after a 5 s warm-up
and at the end, and the latency leg sample -> probe point (p50/p99). Assertions: zero
loss; latency and memory only against generous sanity bounds. ``CMM_SOAK_S`` shortens
the run for a quick local check (the default, 60 s, is what CI runs).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from _faults import Stack, bag_diagnostics, cpu_s, grid_gaps, percentiles_ms, rss_kib, statuses
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402

from cmm_ros.bag.reader import (  # noqa: E402
    bag_info,
    iter_messages,
    read_joint_states,
    read_probe_points,
    read_probe_poses,
)

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

RATE = 1000.0
PERIOD_NS = 1_000_000
DURATION_S = float(os.environ.get('CMM_SOAK_S', '60'))
TARGETS = [(0.02, 0.0, 0.40), (0.0, 0.02, 0.42), (-0.02, -0.01, 0.39), (0.01, -0.02, 0.41)]




def test_soak_1khz_all_nodes_and_recorder(probe, tmp_path) -> None:
    node, spin = probe
    diags: list = []
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 100)
    req = node.create_publisher(PointStamped, 'target/request', 10)
    bag = tmp_path / 'soak.mcap'
    stack = Stack(tmp_path, node, spin, RATE, bag)
    stack.drain_s = 3.0   # the kinematics backlog (up to ~1 s) plus one 1 Hz status
    rss: dict[str, list[int]] = {}
    sent_targets = 0
    try:
        wait_for(lambda: any(v.key == 'count' and int(v.value) > 0
                             for s in statuses(diags, 'kinematics_node') for v in s.values),
                 60.0, spin, 'kinematics measuring')
        # every request reaches the guard and the recorder: our writer matched both readers
        # (a request sent before the recorder's reader matched was missing from the bag)
        wait_for(lambda: req.get_subscription_count() >= 2, 30.0, spin,
                 'target/request matched by the guard and the recorder')
        t0 = time.monotonic()
        next_target, next_rss = t0, t0 + 5.0
        while time.monotonic() - t0 < DURATION_S:
            now = time.monotonic()
            if now >= next_target:
                m = PointStamped()
                m.header.frame_id = 'cmm_frame'
                m.point.x, m.point.y, m.point.z = TARGETS[sent_targets % len(TARGETS)]
                req.publish(m)
                sent_targets += 1
                next_target += 5.0
            if now >= next_rss:
                for k, p in stack.procs.items():
                    assert p.alive(), f'{k} died: {p.output()[-2000:]}'
                    rss.setdefault(k, []).append(rss_kib(p.pid))
                next_rss += 5.0
            spin()
        elapsed = time.monotonic() - t0
        cpu = {k: round(cpu_s(p.pid) / elapsed, 2) for k, p in stack.procs.items()}
    finally:
        rcs = stack.stop()
    assert all(rc == 0 for rc in rcs.values()), (rcs, {k: p.output()[-1500:]
                                                       for k, p in stack.procs.items()})
    info = bag_info(bag)
    assert info.complete
    js = read_joint_states(bag)
    pp = read_probe_points(bag)
    po = read_probe_poses(bag)
    pub_pp = np.array([m.publish_time_ns for m in iter_messages(bag, '/probe/point')])
    # joint_states: complete on the 1 ms grid from the recorder's first sample on
    js_missing, js_gap = grid_gaps(js.stamp_ns, PERIOD_NS)
    sim = bag_diagnostics(bag, 'interferometer_node')[-1][1]
    kin = bag_diagnostics(bag, 'kinematics_node')[-1][1]
    # probe/*: one per joint_states sample, from the first one the kinematics node saw
    start = max(int(js.stamp_ns[0]), int(pp.stamp_ns[0]))
    want = set(js.stamp_ns[js.stamp_ns >= start].tolist())
    pp_lost = len(want - set(pp.stamp_ns.tolist()))
    po_lost = len(want - set(po.stamp_ns.tolist()))
    refused = int(kin.get('rejected_total', '0'))
    lat_pub = percentiles_ms(pub_pp - pp.stamp_ns)
    lat_rec = percentiles_ms(pp.log_time_ns - pp.stamp_ns)
    lat_js = percentiles_ms(js.publish_time_ns - js.stamp_ns)
    counts = {t.name: t.count for t in info.topics.values()}
    growth = {k: (v[-1] - v[0]) for k, v in rss.items()}
    print(f'\nsoak {elapsed:.1f} s at {RATE:.0f} Hz, {os.cpu_count()} cores: bag counts {counts}')
    print(f'joint_states: {len(js)} recorded, missing on the grid {js_missing} (largest step '
          f'{js_gap}), interferometer samples_published {sim.get("samples_published")} '
          f'samples_skipped {sim.get("samples_skipped")} rate_hz {sim.get("rate_hz")}')
    print(f'probe/point lost {pp_lost}, probe/pose lost {po_lost} of {len(want)} '
          f'(kinematics refused {refused}, rate_hz {kin.get("rate_hz")})')
    print(f'targets sent {sent_targets}, recorded request {counts.get("/target/request", 0)}'
          f', accepted {counts.get("/target/accepted", 0)}, rejected '
          f'{counts.get("/target/rejected", 0)}')
    print('latency sample stamp -> joint_states sent  (ms):', lat_js)
    print('latency sample stamp -> probe/point sent   (ms):', lat_pub)
    print('latency sample stamp -> probe/point in bag (ms):', lat_rec)
    print('RSS KiB every 5 s after warm-up:', rss)
    print('RSS growth KiB (last - first sample):', growth)
    print('CPU (cores busy, whole run incl. start-up):', cpu, 'load average', os.getloadavg())
    # driver -> recorder: nothing lost; kinematics -> recorder: the recorder has every
    # probe/point the kinematics node says it published (its last count, after the drain)
    assert js_missing == 0 and int(sim.get('samples_skipped', '0')) == 0
    assert int(kin['count']) == len(pp) == len(po), (kin['count'], len(pp), len(po))
    assert refused == 0
    assert len(want) >= 0.95 * DURATION_S * RATE
    assert counts.get('/target/request', 0) == sent_targets
    # every verdict is in the bag but those the guard sent before its writer had matched
    # the recorder's reader (discovery is asymmetric: seen once, the first verdict): the
    # recorded publication sequence numbers say which, exactly (a fresh writer starts at 1)
    verdicts = 0
    for topic in ('/target/accepted', '/target/rejected'):
        seqs = sorted(m.sequence for m in iter_messages(bag, topic))
        if seqs:
            assert seqs == list(range(seqs[0], seqs[-1] + 1)), (topic, seqs)  # no gap
            verdicts += seqs[-1]           # sent by the guard, 1..last
    assert verdicts == sent_targets
    # sanity bounds only (a loaded CI machine is slow, not wrong)
    assert lat_pub['p50'] < 1000.0 and lat_pub['p99'] < 5000.0
    for k, v in rss.items():
        assert v[-1] - v[0] < 100 * 1024, f'{k}: RSS grew {v[-1] - v[0]} KiB'
    # driver -> kinematics: nothing lost either (the nodes run on the EventsExecutor;
    # with the SingleThreadedExecutor this lost up to 17 % here, docs/reliability.md)
    assert pp_lost == 0 and po_lost == 0, (
        f'kinematics_node lost {pp_lost} probe/point, {po_lost} probe/pose of {len(want)} '
        f'samples at 1 kHz (latency p99 {lat_rec["p99"]:.0f} ms)')
