"""Ctrl-C / SIGTERM stop an executable cleanly: exit 0, no FATAL line, no traceback.

With rclpy's own signal handler the context was shut down while the EventsExecutor ran
interferometer_node's 1 kHz timer, whose publish then failed ("[FATAL] Exception in
'timers' callback", 1 of 6 stops measured here before the fix in nodes.run_node).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import CONFIG, wait_for

rclpy = pytest.importorskip('rclpy')

from sensor_msgs.msg import JointState  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

BIN = Path(sys.executable).parent


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_interferometer_stops_cleanly_while_publishing(probe, sig) -> None:
    node, spin = probe
    got: list[int] = []

    def stamp(m: JointState) -> None:
        got.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
    node.create_subscription(JointState, 'joint_states', stamp, 1000)
    for _ in range(6):
        started = time.time_ns()
        proc = subprocess.Popen([str(BIN / 'interferometer_node'), '--ros-args',
                                 '--params-file', str(CONFIG)], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
        try:
            # stop it while its timer publishes at full rate: 200 samples of *this* process
            # (stamped after its start; the previous one's may still sit in the queue, and
            # counting them sent the signal before this one had installed its handlers)
            wait_for(lambda started=started: sum(t >= started for t in got) >= 200, 20.0, spin,
                     'joint_states from the node')
            proc.send_signal(sig)
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
        assert proc.returncode == 0, out
        assert 'FATAL' not in out and 'Traceback' not in out, out
