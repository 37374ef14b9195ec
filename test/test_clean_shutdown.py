"""Ctrl-C / SIGTERM stop an executable cleanly: exit 0, no FATAL line, no traceback.

With rclpy's own signal handler the context was shut down while the EventsExecutor ran
interferometer_node's 1 kHz timer, whose publish then failed ("[FATAL] Exception in
'timers' callback", 1 of 6 stops measured here before the fix in nodes.run_node).
"""

from __future__ import annotations

import signal
import time

import pytest
from _faults import listen, node_proc, stamp_ns
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from sensor_msgs.msg import JointState  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_interferometer_stops_cleanly_while_publishing(probe, tmp_path, sig) -> None:
    node, spin = probe
    got = listen(node, JointState, 'joint_states', 1000)
    for run in range(6):
        started = time.time_ns()
        proc = node_proc('interferometer_node', tmp_path, tag=f'interferometer_{run}')
        try:
            # stop it while its timer publishes at full rate: 200 samples of *this* process
            # (stamped after its start; the previous one's may still sit in the queue, and
            # counting them sent the signal before this one had installed its handlers)
            wait_for(lambda started=started: sum(stamp_ns(m) >= started for m in got) >= 200,
                     20.0, spin, 'joint_states from the node')
        finally:
            rc = proc.stop(sig, timeout=20.0)     # SIGKILL (rc -9) if it does not exit
        out = proc.output()
        assert rc == 0, out
        assert 'FATAL' not in out and 'Traceback' not in out, out
