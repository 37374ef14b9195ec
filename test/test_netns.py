"""Across hosts: the driver and the kinematics node in two network namespaces.

Two namespaces created by the test, joined by a veth pair with addresses of our own
(10.231.0.1/24 and 10.231.0.2/24), stand for two hosts. ``interferometer_node`` runs in
the first; ``kinematics_node`` and ``session_recorder`` in the second; DDS must carry
``joint_states`` over the link and the recorder must see the probe points computed from
them.

Network rule: inside the namespaces the processes run with
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (plus ``ROS_STATIC_PEERS`` = the other end),
because LOCALHOST would keep discovery on each namespace's own loopback and never
cross the veth. That is still within the rule: the namespaces have no other interface
than their loopback and the veth between them, no route out, and the addresses are
private ones of our own, so every packet stays between two namespaces this test
created on this machine (and they are deleted in ``finally``).
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` turns Fast DDS's shared-memory transport off
(``/dev/shm`` is common to both namespaces), so that the data really goes over the
link; the veth byte counters are checked.

Needs root and ``ip`` (iproute2); skips with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest
from _faults import node_proc, recorder_proc
from conftest import CONFIG, wait_for

pytest.importorskip('rclpy')

from cmm_ros.bag.reader import bag_info, read_joint_states, read_probe_points  # noqa: E402
from cmm_ros.core.config import load_config  # noqa: E402
from cmm_ros.core.kinematics import forward  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

ADDR = {'a': '10.231.0.1', 'b': '10.231.0.2'}
DOMAIN = '28'


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(['ip', *args], capture_output=True, text=True, check=check,
                          timeout=30)


@pytest.fixture
def two_hosts():
    """Two namespaces joined by a veth pair; always deleted afterwards."""
    if shutil.which('ip') is None:
        pytest.skip('`ip` (iproute2) is not installed: cannot create network namespaces')
    if os.geteuid() != 0:
        pytest.skip('network namespaces need root (ip netns add); not root here')
    tag = f'{os.getpid() % 100000}'
    ns = {'a': f'cmm27a{tag}', 'b': f'cmm27b{tag}'}
    dev = {'a': f'c27a{tag}', 'b': f'c27b{tag}'}
    made: list[str] = []
    try:
        for k in 'ab':
            res = _ip('netns', 'add', ns[k], check=False)
            if res.returncode != 0:
                pytest.skip(f'ip netns add not permitted here: {res.stderr.strip()}')
            made.append(ns[k])
        _ip('link', 'add', dev['a'], 'type', 'veth', 'peer', 'name', dev['b'])
        for k in 'ab':
            _ip('link', 'set', dev[k], 'netns', ns[k])
            _ip('-n', ns[k], 'addr', 'add', f'{ADDR[k]}/24', 'dev', dev[k])
            _ip('-n', ns[k], 'link', 'set', 'lo', 'up')
            _ip('-n', ns[k], 'link', 'set', dev[k], 'up')
            _ip('-n', ns[k], 'route', 'add', '224.0.0.0/4', 'dev', dev[k])  # DDS discovery
        yield ns, dev
    finally:
        for name in made:
            _ip('netns', 'del', name, check=False)
        left = _ip('netns', 'list', check=False).stdout
        assert not any(name in left for name in made), left


def _env(peer: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': peer,
                'ROS_DOMAIN_ID': DOMAIN, 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4',
                'PYTHONUNBUFFERED': '1'})
    return env


def _rx_bytes(ns: str, dev: str) -> int:
    info = json.loads(_ip('-n', ns, '-j', '-s', 'link', 'show', dev).stdout)
    return int(info[0]['stats64']['rx']['bytes'])


def test_driver_and_kinematics_in_two_namespaces(two_hosts, tmp_path) -> None:
    ns, dev = two_hosts
    bag = tmp_path / 'netns.mcap'
    in_a = ['ip', 'netns', 'exec', ns['a']]
    in_b = ['ip', 'netns', 'exec', ns['b']]
    kin = node_proc('kinematics_node', tmp_path, env=_env(ADDR['a']), prefix=in_b)
    rec = recorder_proc(bag, tmp_path, ['joint_states', 'probe/point'], env=_env(ADDR['a']),
                        prefix=in_b)
    sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=200.0',
                    '-p', 'simulator.true_geometry:=nominal', env=_env(ADDR['b']),
                    prefix=in_a)
    rx0 = _rx_bytes(ns['b'], dev['b'])
    procs = [sim, kin, rec]
    try:
        # data arrives once discovery crossed the link; the recorder flushes every 0.5 s
        wait_for(lambda: bag.exists() and bag.stat().st_size > 20_000, 60.0, None,
                 'probe points recorded in the second namespace')
        end = time.monotonic() + 2.0
        wait_for(lambda: time.monotonic() >= end, 10.0, None, 'two more seconds of data')
        for p in procs:
            assert p.alive(), p.output()[-2000:]
    finally:
        rcs = [sim.stop(), kin.stop(), rec.stop(signal.SIGINT)]
    rx = _rx_bytes(ns['b'], dev['b']) - rx0
    assert rcs == [0, 0, 0], [p.output()[-1500:] for p in procs]
    info = bag_info(bag)
    js = read_joint_states(bag)
    pp = read_probe_points(bag)
    print(f'netns: {len(js)} joint_states from {ns["a"]} and {len(pp)} probe/point computed in '
          f'{ns["b"]}, {rx} bytes received on {dev["b"]}')
    assert info.complete and len(js) > 200 and len(pp) > 200
    # the samples crossed the veth: at least the CDR payload of every recorded sample
    assert rx > len(js) * 80
    # probe points are the forward kinematics of the recorded legs, same stamps
    common, ij, ip_ = np.intersect1d(js.stamp_ns, pp.stamp_ns, return_indices=True)
    assert len(common) >= 0.9 * len(pp)
    cfg = load_config(CONFIG)
    np.testing.assert_allclose(pp.point[ip_], forward(js.position[ij], cfg.geometry),
                               atol=1e-9, rtol=0)


def test_localhost_discovery_does_not_cross_the_link(two_hosts, tmp_path) -> None:
    """The control: with the default LOCALHOST range nothing reaches the other namespace."""
    ns, dev = two_hosts
    env = dict(_env(ADDR['a']))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_STATIC_PEERS')
    bag = tmp_path / 'control.mcap'
    rec = recorder_proc(bag, tmp_path, ['joint_states'], env=env,
                        prefix=['ip', 'netns', 'exec', ns['b']])
    sim = node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=200.0', env=env,
                    prefix=['ip', 'netns', 'exec', ns['a']])
    try:
        end = time.monotonic() + 6.0        # the SUBNET run had data within ~3 s
        wait_for(lambda: time.monotonic() >= end, 10.0, None, 'six seconds')
        assert sim.alive() and rec.alive(), (sim.output()[-1500:], rec.output()[-1500:])
    finally:
        rcs = [sim.stop(), rec.stop()]
    assert rcs == [0, 0]
    info = bag_info(bag)
    # nothing crossed the link: the only message is the recorder's own /tf_static
    received = {t: i.count for t, i in info.topics.items() if t != '/tf_static'}
    assert info.complete and sum(received.values()) == 0, info.topics
