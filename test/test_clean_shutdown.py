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


@pytest.mark.multiprocess
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_signal_while_the_executable_imports_is_one_line(tmp_path, sig) -> None:
    """A Ctrl-C while an executable was still importing rclpy (the first ~0.4 s) ended in
    a KeyboardInterrupt traceback from inside an import. The signal is sent here at a
    known point (after cmm_ros.nodes, before the node module and rclpy are imported), as
    the console script would meet it: one line, 128 + signal, nothing started."""
    import subprocess
    import sys

    from _faults import ros_env
    # the dispositions of a console script started from a terminal, whatever this test
    # process inherited: a shell without job control starts a background job (`make test &`)
    # with SIGINT ignored, which the child would inherit, and an executable that inherits
    # an ignored SIGINT keeps ignoring it (runner._guard_startup), as it should
    code = ('import os, signal, sys\n'
            'signal.signal(signal.SIGINT, signal.default_int_handler)\n'
            'signal.signal(signal.SIGTERM, signal.SIG_DFL)\n'
            "sys.argv[0] = 'session_recorder'\n"
            'import cmm_ros.nodes\n'
            f'os.kill(os.getpid(), {int(sig)})\n'
            'from cmm_ros.nodes.recorder_node import main\n'
            f"sys.exit(main(['session_recorder', {str(tmp_path / 'x.mcap')!r}]))\n")
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60, env=ros_env())
    assert res.returncode == 128 + int(sig), res.stderr
    assert 'Traceback' not in res.stderr, res.stderr
    assert res.stderr.strip().splitlines()[-1] == \
        f'session_recorder: interrupted ({signal.Signals(sig).name}) before the node started'
    assert not (tmp_path / 'x.mcap').exists()

# that the start-up guard knows every installed node executable:
# test/test_packaging.py::test_installed_console_scripts_are_the_registrys
