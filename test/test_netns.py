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

Those processes run in multi-host mode (``CMM_ROS_NETWORK=multi-host``): by default the
executables load the loopback-only Fast DDS profile (docs/security.md), and the remote
injection tests below show it: a participant in the other namespace that names the
stack's address as a static peer matches nothing by default, and everything in
multi-host mode (or with rmw's LOCALHOST alone, the case measured in issue 13).

Needs root and ``ip`` (iproute2); skips with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from _faults import node_proc, recorder_proc
from conftest import CONFIG, wait_for

pytest.importorskip('rclpy')

from cmm_ros.bag.reader import bag_info, read_joint_states, read_probe_points  # noqa: E402
from cmm_ros.core.model.config_file import load_config  # noqa: E402
from cmm_ros.core.model.kinematics import forward  # noqa: E402
from cmm_ros.nodes.network import ENV, PROFILE_ENVS  # noqa: E402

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


def _clean_env() -> dict[str, str]:
    """The environment without the loopback profile conftest applied to this process."""
    env = {k: v for k, v in os.environ.items()
           if k not in (*PROFILE_ENVS, ENV, '_CMM_ROS_USER_DISCOVERY_RANGE')}
    env.update({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_DOMAIN_ID': DOMAIN,
                'PYTHONUNBUFFERED': '1'})
    return env


def _env(peer: str) -> dict[str, str]:
    """Multi-host mode (the documented switch), discovery across the link."""
    env = _clean_env()
    env.update({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': peer,
                ENV: 'multi-host', 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'})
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
        # data arrives once discovery crossed the link; the recorder flushes every 0.5 s:
        # wait (bounded) until its growing file holds probe points, not just some bytes
        # both streams: the recorder's joint_states reader matches the driver across the
        # veth, later than kinematics' (one fresh-clone run recorded 148 joint_states next
        # to 710 probe points; the bag's before_first said 105+ were sent before it matched)
        def recorded() -> int:
            try:
                if not bag.exists():
                    return 0
                return min(len(read_probe_points(bag, recover=True)),
                           len(read_joint_states(bag, recover=True)))
            except Exception:  # noqa: BLE001 - a chunk being written: read again
                return 0
        wait_for(lambda: recorded() > 200, 90.0, None,
                 'joint_states and probe points recorded in the second namespace')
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
    env.pop(ENV)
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


# ---------------------------------------------------------------- remote injection

# A participant in the second namespace that names the first one's address as a static
# peer (what an attacker on the network does): it offers target/request and subscribes
# to target/accepted and joint_states, then reports what it matched within ``wait`` s.
_INTRUDER = r"""
import json, sys, time
opts = sys.argv[2:]
if 'profile' in opts:  # a local participant of the stack's own kind
    from cmm_ros.nodes.network import apply_network_profile
    apply_network_profile()
import rclpy
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
wait = float(sys.argv[1])
rclpy.init()
node = rclpy.create_node('intruder')
pub = node.create_publisher(PointStamped, 'target/request', 10)
subs = [node.create_subscription(PointStamped, 'target/accepted', lambda m: None, 10),
        node.create_subscription(JointState, 'joint_states', lambda m: None, 10)]
deadline = time.monotonic() + wait
def seen():
    return {'request_subscribers': pub.get_subscription_count(),
            'accepted_publishers': node.count_publishers('target/accepted'),
            'joint_states_publishers': node.count_publishers('joint_states'),
            'nodes': sorted(n for n in node.get_node_names() if n != 'intruder')}
while time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
    s = seen()
    if 'stop' in opts and s['request_subscribers'] and s['joint_states_publishers']:
        break
print(json.dumps(seen()), flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""


def _intruder(ns: str, wait: float, until_matched: bool, local: bool = False) -> dict:
    """Run the participant in ``ns``: remote (static peer = the stack's host) or local."""
    if local:
        env = _clean_env()
    else:
        env = _env(ADDR['a'])           # a plain rclpy process, no cmm_ros hook
        env.pop(ENV)
    argv = ['ip', 'netns', 'exec', ns, sys.executable, '-c', _INTRUDER, str(wait)]
    argv += (['stop'] if until_matched else []) + (['profile'] if local else [])
    res = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=wait + 60)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def _stack(ns: str, tmp_path, env: dict[str, str], tag: str):
    prefix = ['ip', 'netns', 'exec', ns]
    return [node_proc('workspace_guard_node', tmp_path, env=env, prefix=prefix,
                      tag=f'guard_{tag}'),
            node_proc('interferometer_node', tmp_path, '-p', 'rate_hz:=100.0', env=env,
                      prefix=prefix, tag=f'sim_{tag}')]


def _udp_sockets(ns: str, pids: list[int]) -> list[str]:
    """Local addresses of the UDP sockets of ``pids`` (and their children) in ``ns``."""
    out = _ip('netns', 'exec', ns, 'ss', '-ulpnH').stdout
    found = []
    for line in out.splitlines():
        if any(f'pid={p},' in line for p in pids):
            found.append(line.split()[3])
    return found


def _pids(procs) -> list[int]:
    """The node processes (``ip netns exec`` execs the command, so the pid is the node's)."""
    return [p.pid for p in procs]


def _wait_local_match(ns: str) -> None:
    """The stack works on its own host: a local participant (default mode) matches it."""
    local = _intruder(ns, 30.0, until_matched=True, local=True)
    assert local['request_subscribers'] == 1 and local['joint_states_publishers'] == 1, local


def test_remote_participant_matches_nothing_by_default(two_hosts, tmp_path) -> None:
    """Started as the README says (LOCALHOST, no profile of the user's), every DDS socket
    of the nodes is on 127.0.0.1 and a static-peer intruder in the other namespace
    discovers no node and matches no topic; a local participant does."""
    ns, _ = two_hosts
    env = _clean_env()              # what `make` gives: LOCALHOST, CMM_ROS_NETWORK unset
    procs = _stack(ns['a'], tmp_path, env, 'default')
    try:
        _wait_local_match(ns['a'])
        socks = _udp_sockets(ns['a'], _pids(procs))
        assert socks and all(s.startswith('127.0.0.1:') for s in socks), socks
        seen = _intruder(ns['b'], 8.0, until_matched=False)   # multi-host case: ~2 s
        for p in procs:
            assert p.alive(), p.output()[-1500:]
    finally:
        rcs = [p.stop() for p in procs]
    print(f'netns default: node sockets {socks}; intruder saw {seen}')
    assert seen == {'request_subscribers': 0, 'accepted_publishers': 0,
                    'joint_states_publishers': 0, 'nodes': []}, seen
    assert rcs == [0, 0]


@pytest.mark.parametrize('mode', ['multi-host', 'rmw-localhost'])
def test_remote_participant_matches_everything_in_multi_host_mode(two_hosts, tmp_path,
                                                                  mode) -> None:
    """CMM_ROS_NETWORK=multi-host lifts the profile: the same intruder matches the guard's
    request topic and the driver's joint_states. ``rmw-localhost`` (multi-host switch with
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, i.e. no profile) is the issue's measurement:
    LOCALHOST alone does not keep a static peer out."""
    ns, _ = two_hosts
    env = _clean_env()
    env[ENV] = 'multi-host'
    env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    if mode == 'multi-host':
        env.update({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': ADDR['b']})
    procs = _stack(ns['a'], tmp_path, env, mode)
    try:
        seen = _intruder(ns['b'], 40.0, until_matched=True)
        socks = _udp_sockets(ns['a'], _pids(procs))
        for p in procs:
            assert p.alive(), p.output()[-1500:]
    finally:
        rcs = [p.stop() for p in procs]
    print(f'netns {mode}: node sockets {socks}; intruder saw {seen}')
    assert seen['request_subscribers'] == 1 and seen['joint_states_publishers'] == 1, seen
    assert any(not s.startswith('127.0.0.1:') for s in socks), socks
    assert rcs == [0, 0]
