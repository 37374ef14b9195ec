"""Recorder faults: SIGKILL at random moments, full disk, unwritable path; damaged bags
given to replay and reprocessing.

The 1 kHz publisher, the stream counter and the recorder executable come from
``test_recorder``. The full disk is a small tmpfs mounted by the test (root; CI runs as
root) or, where mounting is not permitted, a file-size limit (RLIMIT_FSIZE) on the
recorder process; the test prints which one it used.
"""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _faults import Proc, exe, mount_tmpfs, recorder_proc, ros_env, umount
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from mcap.reader import make_reader  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from test_recorder import _Publisher, _stream_count  # noqa: E402

from cmm_ros.bag.reader import BagReadError, bag_info, read_joint_states  # noqa: E402
from cmm_ros.bag.synthetic import write_synthetic_session  # noqa: E402
from cmm_ros.nodes.recorder_node import SessionRecorder  # noqa: E402
from cmm_ros.nodes.replay_node import BagReplay  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess]

IS_ROOT = os.geteuid() == 0


# ---------------------------------------------------------------- SIGKILL

@pytest.mark.slow
@pytest.mark.parametrize('seed', [0, 1, 2, 3])
def test_sigkill_at_a_random_moment_loses_at_most_one_second(ros_context, tmp_path,
                                                             seed) -> None:
    rng = np.random.default_rng(seed)
    kill_after = float(rng.uniform(0.2, 2.5))      # s after the stream started
    path = tmp_path / f'killed_{seed}.mcap'
    proc = recorder_proc(path, tmp_path, ['joint_states', 'probe/pose'],
                         extra=['--flush-period', '0.5'])
    pub = _Publisher(ros_context, ['joint_states', 'probe/pose'])
    killed: list[int] = []

    def kill() -> None:
        killed.append(time.time_ns())
        proc.popen.send_signal(signal.SIGKILL)
    try:
        pub.wait_matched(30.0)
        timer = threading.Timer(kill_after, kill)
        timer.start()
        pub.run(kill_after + 0.5)
        timer.join(timeout=5)
        proc.popen.wait(timeout=10)
    finally:
        proc.stop(signal.SIGKILL)
        pub.close()
    assert proc.popen.returncode == -signal.SIGKILL
    n, last_log, err = _stream_count(path)
    assert err is not None, 'a killed recorder cannot have written the footer'
    with pytest.raises(BagReadError, match='recover'):
        bag_info(path)
    info = bag_info(path, recover=True)
    assert not info.complete and info.session_config is None   # no --config given
    before_kill = int(np.count_nonzero(np.asarray(pub.times) < killed[0]))
    js = read_joint_states(path, recover=True) if n else None
    n_js = len(js) if js is not None else 0
    # what is readable is the exact prefix of what was sent
    if n_js:
        np.testing.assert_array_equal(js.position[:, 0], 0.4 + 1e-6 * np.arange(n_js))
    lost_s = (before_kill - n_js) / 1000.0
    print(f'seed {seed}: SIGKILL {kill_after:.3f} s into the 1 kHz stream (joint_states + '
          f'probe/pose): {before_kill} joint_states sent before the kill, {n_js} readable, '
          f'lost {before_kill - n_js} = {lost_s:.3f} s')
    assert lost_s <= 1.0
    assert info.topics.get('/joint_states') is None or \
        info.topics['/joint_states'].count == n_js


# ---------------------------------------------------------------- full disk, unwritable

def _fsize_limit(limit: int):
    def pre() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # write() fails with EFBIG instead
    return pre


@pytest.fixture
def small_disk(tmp_path):
    """(directory, how, preexec): a 96 KiB tmpfs (root) or an RLIMIT_FSIZE fallback."""
    where = tmp_path / 'small'
    if IS_ROOT and mount_tmpfs(where, '96k'):
        try:
            yield where, 'tmpfs size=96k', None
        finally:
            umount(where)
    else:
        where.mkdir(exist_ok=True)
        yield where, 'RLIMIT_FSIZE 96 KiB', _fsize_limit(96 * 1024)


def test_full_disk_stops_recording_with_clear_error_data_readable(ros_context, tmp_path,
                                                                  small_disk) -> None:
    where, how, pre = small_disk
    path = where / 'full.mcap'
    proc = Proc([exe('session_recorder'), str(path), '--topics', 'joint_states', 'probe/pose',
                 '--flush-period', '0.25'], tmp_path / 'full.log', ros_env(),
                preexec_fn=pre)
    pub = _Publisher(ros_context, ['joint_states', 'probe/pose'])
    try:
        pub.wait_matched(30.0)
        t0 = time.monotonic()
        while proc.alive() and time.monotonic() - t0 < 40.0:
            pub.run(0.5)
        proc.popen.wait(timeout=15)
    finally:
        rc = proc.stop()
        pub.close()
    out = proc.output()
    print(f'full disk ({how}): recorder exit {rc}; {out.strip().splitlines()[-2:]}')
    assert rc == 1, out
    assert 'Traceback' not in out
    assert re.search(r'recording stopped: cannot write .*full\.mcap: '
                     r'(No space left on device|File too large)', out), out
    taken = int(re.search(r'\((\d+) messages taken', out).group(1))
    js = read_joint_states(path, recover=True)
    info = bag_info(path, recover=True)
    readable = sum(t.count for t in info.topics.values())
    assert len(js) > 0 and 0 < readable <= taken
    # pub.run(0.5) restarts its counter: 500 samples per round, readable part is the prefix
    np.testing.assert_array_equal(js.position[:, 0], 0.4 + 1e-6 * (np.arange(len(js)) % 500))
    print(f'full disk: {taken} messages taken before the error, {readable} readable '
          f'({taken - readable} lost = the open chunk, {(taken - readable) / 2000:.3f} s at '
          f'2 x 1 kHz); sent {sum(pub.sent.values())}')
    assert (taken - readable) / 2000 <= 1.0


def test_full_disk_in_process_does_not_break_the_executor(ros_context, small_disk) -> None:
    where, how, pre = small_disk
    if pre is not None:
        pytest.skip('needs the tmpfs: RLIMIT_FSIZE would also limit this test process')
    rec = SessionRecorder(where / 'inproc.mcap', ['joint_states'], context=ros_context,
                          flush_period=0.1)
    other = Node('still_running', context=ros_context)
    ticks = [0]
    other.create_timer(0.01, lambda: ticks.__setitem__(0, ticks[0] + 1))
    pub = other.create_publisher(JointState, 'joint_states', 1000)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    ex.add_node(other)
    spin = lambda: ex.spin_once(timeout_sec=0.01)  # noqa: E731
    try:
        wait_for(lambda: pub.get_subscription_count() > 0, 10.0, spin, 'matched')
        i = 0

        def fill() -> bool:
            nonlocal i
            for _ in range(50):
                m = JointState()
                m.name = ['leg_1', 'leg_2', 'leg_3']
                m.position = [0.4 + 1e-6 * i, float(i), float(-i)]
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(i * 10**6, 10**9)
                pub.publish(m)
                i += 1
            return rec.error is not None
        wait_for(fill, 60.0, spin, 'the recorder to hit the full disk')
        frozen = dict(rec.counts)
        t_before = ticks[0]
        wait_for(lambda: ticks[0] > t_before + 10, 5.0, spin, 'executor keeps running')
        assert 'No space left on device' in rec.error
        assert rec.counts == frozen
        assert len(read_joint_states(rec.path, recover=True)) > 0
    finally:
        rec.destroy_node()
        other.destroy_node()
        ex.shutdown()


@pytest.fixture
def unwritable(tmp_path):
    """A directory the recorder cannot create files in."""
    where = tmp_path / 'ro'
    if IS_ROOT and mount_tmpfs(where, '64k', 'ro'):
        try:
            yield where, 'Read-only file system'
        finally:
            umount(where)
    else:
        where.mkdir()
        where.chmod(0o500)
        yield where, 'Permission denied'
        where.chmod(0o700)


@pytest.mark.parametrize('case', ['read_only_dir', 'parent_is_a_file'])
def test_unwritable_path_clear_error_exit_2(tmp_path, unwritable, case) -> None:
    where, why = unwritable
    if case == 'parent_is_a_file':
        (tmp_path / 'afile').write_text('x')
        path, why = tmp_path / 'afile' / 'x.mcap', 'Not a directory|File exists'
    else:
        path = where / 'x.mcap'
    res = subprocess.run([exe('session_recorder'), str(path)], capture_output=True, text=True,
                         timeout=60, env=ros_env())
    assert res.returncode == 2, res.stderr
    assert 'Traceback' not in res.stderr
    assert re.search(rf'session_recorder: error: cannot create .*{path.name}.*: ({why})',
                     res.stderr), res.stderr
    assert not path.exists()


def test_malformed_config_for_recorder_clear_error(tmp_path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters: [\n')
    res = subprocess.run([exe('session_recorder'), str(tmp_path / 'x.mcap'), '--config',
                          str(bad)], capture_output=True, text=True, timeout=60, env=ros_env())
    assert res.returncode == 2 and 'Traceback' not in res.stderr, res.stderr
    assert 'not valid YAML' in res.stderr and str(bad) in res.stderr
    assert not (tmp_path / 'x.mcap').exists()


# ---------------------------------------------------------------- damaged bags

N = 3000


@pytest.fixture
def damaged(tmp_path):
    """(truncated, corrupt, full joint_states) from one synthetic 3 s, 1 kHz session."""
    path = write_synthetic_session(tmp_path / 'ok.mcap', n=N, seed=5)
    data = path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) // 2])
    with open(path, 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    c = chunks[len(chunks) // 2]
    bad = bytearray(data)
    mid = c.chunk_start_offset + c.chunk_length // 2
    bad[mid:mid + 64] = b'\xff' * 64
    corrupt = tmp_path / 'corrupt.mcap'
    corrupt.write_bytes(bytes(bad))
    return cut, corrupt, read_joint_states(path)


def test_replay_of_damaged_bag_clear_error_or_valid_part(ros_context, damaged) -> None:
    cut, corrupt, full = damaged
    with pytest.raises(BagReadError, match='truncated.*recover=True'):
        BagReplay(cut, context=ros_context, autostart=False)
    for bag in (cut, corrupt):
        valid = read_joint_states(bag, recover=True)
        assert 0 < len(valid) < N
        sink = Node('sink', context=ros_context)
        got: list = []
        sink.create_subscription(JointState, '/joint_states', got.append, 5000)
        replay = BagReplay(bag, ['joint_states'], rate=20.0, recover=True, autostart=False,
                           context=ros_context)
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(sink)
        ex.add_node(replay)
        spin = lambda ex=ex: ex.spin_once(timeout_sec=0.005)  # noqa: E731
        try:
            wait_for(lambda r=replay: r._pubs['/joint_states'].get_subscription_count() > 0,
                     10.0, spin, 'sink matched')
            replay.play()
            wait_for(replay.finished.is_set, 20.0, spin, 'replay finished')
            wait_for(lambda v=valid, g=got: len(g) >= len(v), 10.0, spin, 'valid part received')
        finally:
            replay.destroy_node()
            sink.destroy_node()
            ex.shutdown()
        assert replay.error is None and replay.published == {'/joint_states': len(valid)}
        np.testing.assert_array_equal([m.position[0] for m in got], valid.position[:, 0])
        # what is played is recorded data: the truncated file's prefix, or (one corrupt
        # chunk skipped) everything but that chunk
        idx = np.searchsorted(full.stamp_ns, valid.stamp_ns)
        np.testing.assert_array_equal(full.stamp_ns[idx], valid.stamp_ns)
        np.testing.assert_array_equal(valid.position, full.position[idx])
        assert bool(replay.skipped) == (bag == corrupt), replay.skipped


def test_replay_executable_damaged_bag(damaged, tmp_path) -> None:
    cut, corrupt, _ = damaged
    env = ros_env()
    res = subprocess.run([exe('bag_replay'), str(cut)], capture_output=True, text=True,
                         timeout=60, env=env)
    assert res.returncode == 2 and 'Traceback' not in res.stderr, res.stderr
    assert 'truncated' in res.stderr and '--recover' in res.stderr
    res = subprocess.run([exe('bag_replay'), str(corrupt), '--rate', '50'], capture_output=True,
                         text=True, timeout=60, env=env)
    assert res.returncode == 2 and 'corrupt' in res.stderr and '--recover' in res.stderr, \
        res.stderr
    for bag in (cut, corrupt):
        n_valid = len(read_joint_states(bag, recover=True))
        res = subprocess.run([exe('bag_replay'), str(bag), '--recover', '--rate', '50',
                              '--topics', 'joint_states'], capture_output=True, text=True,
                             timeout=60, env=env)
        assert res.returncode == 0, res.stderr
        assert f'/joint_states: published {n_valid} ' in res.stderr, res.stderr
        assert ('skipped chunk' in res.stderr) == (bag == corrupt), res.stderr


def test_reprocess_damaged_bag_clear_error_or_valid_part(damaged, tmp_path) -> None:
    cut, corrupt, full = damaged
    for bag, needle in ((cut, 'truncated'), (corrupt, 'corrupt')):
        res = subprocess.run([exe('cmm'), 'reprocess', str(bag)], capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 2 and 'Traceback' not in res.stderr, res.stderr
        assert needle in res.stderr and 'recover' in res.stderr
        res = subprocess.run([exe('cmm'), 'reprocess', str(bag), '--recover', '--json'],
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        data = json.loads(res.stdout)
        n_valid = len(read_joint_states(bag, recover=True))
        assert data['n_samples'] == n_valid == data['n_valid'] and 0 < n_valid < N
        assert data['difference']['max_m'] < 1e-12       # the valid part reprocesses exactly
        print(f'{bag.name}: {n_valid} of {N} samples recovered and reprocessed')


def test_corrupt_bag_info_names_the_file(damaged) -> None:
    cut, corrupt, _ = damaged
    res = subprocess.run([exe('cmm'), 'bag', 'info', str(cut)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2 and str(cut) in res.stderr and 'Traceback' not in res.stderr
    res = subprocess.run([exe('cmm'), 'bag', 'info', str(cut), '--recover'],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and 'NO (recovered part only)' in res.stdout
    Path(cut).write_bytes(b'garbage' * 10)
    res = subprocess.run([exe('cmm'), 'bag', 'info', str(cut), '--recover'],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and 'not an MCAP file' in res.stderr
