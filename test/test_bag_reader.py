"""Reader: numpy decoding against rclpy, listing, session config, truncated/corrupt files."""

from __future__ import annotations

import time

import numpy as np
import pytest
from mcap.reader import make_reader

from cmm_ros.bag.reader import (
    BagReadError,
    bag_info,
    iter_messages,
    read_joint_states,
    read_probe_points,
    read_probe_poses,
)
from cmm_ros.bag.synthetic import write_synthetic_session
from cmm_ros.bag.writer import BagWriter
from cmm_ros.wire import cdr

QOS = [{'history': 'keep_last', 'depth': 10, 'reliability': 'reliable',
        'durability': 'volatile'}]


def _rclpy_bag(path, n=300):
    """Messages serialized by rclpy (uninitialised padding), mixed frames and name orders."""
    ser = pytest.importorskip('rclpy.serialization')
    from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
    from sensor_msgs.msg import JointState
    rng = np.random.default_rng(5)
    legs = rng.uniform(0.35, 0.5, (n, 3))
    pts = rng.normal(size=(n, 3))
    cov = rng.normal(size=(n, 6, 6))
    stamps = 1_700_000_000 * 10**9 + np.arange(n) * 1_000_000 + 7
    orders = [(0, 1, 2), (2, 0, 1)]
    with BagWriter(path) as w:
        w.add_topic('/joint_states', 'sensor_msgs/msg/JointState', QOS)
        w.add_topic('/probe/point', 'geometry_msgs/msg/PointStamped', QOS)
        w.add_topic('/probe/pose', 'geometry_msgs/msg/PoseWithCovarianceStamped', QOS)
        for i in range(n):
            sec, nsec = divmod(int(stamps[i]), 10**9)
            js = JointState()
            js.header.stamp.sec, js.header.stamp.nanosec = sec, nsec
            js.header.frame_id = 'f' * (i % 3)
            order = orders[i % 2]
            js.name = [f'leg_{k + 1}' for k in order]
            js.position = [float(legs[i, k]) for k in order]
            if i % 5:
                js.velocity = [0.1 * k for k in order]
            w.write('/joint_states', ser.serialize_message(js), int(stamps[i]) + 5)
            p = PointStamped()
            p.header.stamp = js.header.stamp
            p.header.frame_id = 'cmm_frame' if i % 7 else 'other'
            p.point.x, p.point.y, p.point.z = (float(v) for v in pts[i])
            w.write('/probe/point', ser.serialize_message(p), int(stamps[i]) + 6)
            q = PoseWithCovarianceStamped()
            q.header = p.header
            q.pose.pose.position.x, q.pose.pose.position.y, q.pose.pose.position.z = (
                float(v) for v in pts[i])
            q.pose.covariance = cov[i].reshape(36).tolist()
            w.write('/probe/pose', ser.serialize_message(q), int(stamps[i]) + 7)
    return stamps, legs, pts, cov


def test_numpy_decoding_equals_rclpy_values(tmp_path):
    path = tmp_path / 'r.mcap'
    stamps, legs, pts, cov = _rclpy_bag(path)
    js = read_joint_states(path)
    np.testing.assert_array_equal(js.stamp_ns, stamps)
    np.testing.assert_array_equal(js.position, legs)  # joints matched by name
    assert np.isnan(js.velocity[::5]).all() and not np.isnan(js.velocity[1::5]).any()
    np.testing.assert_allclose(js.velocity[1], [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(js.log_time_ns, stamps + 5)
    pp = read_probe_points(path)
    np.testing.assert_array_equal(pp.point, pts)
    assert pp.frame_ids[0] == 'other' and pp.frame_ids[1] == 'cmm_frame'
    po = read_probe_poses(path)
    np.testing.assert_array_equal(po.covariance, cov)
    np.testing.assert_array_equal(po.orientation[:, 3], 1.0)
    with pytest.raises(BagReadError, match='has type'):
        read_probe_points(path, '/joint_states')


def test_listing_and_session_config(tmp_path):
    path = write_synthetic_session(tmp_path / 's.mcap', n=100, seed=11)
    info = bag_info(path)
    assert info.complete and info.profile == 'ros2'
    assert {t: (v.type, v.count) for t, v in info.topics.items()} == {
        '/joint_states': ('sensor_msgs/msg/JointState', 100),
        '/probe/point': ('geometry_msgs/msg/PointStamped', 100),
        '/probe/pose': ('geometry_msgs/msg/PoseWithCovarianceStamped', 100)}
    assert info.duration_s == pytest.approx(0.099 + 2e-4, abs=1e-9)  # log times, 2 latencies
    assert info.session_config['simulator'] == {'seed': 11}
    assert info.session_config['parameters']['preset'] == 'design'
    assert info.topics['/joint_states'].offered_qos_profiles[0]['reliability'] == 'reliable'
    assert [m.topic for m in iter_messages(path, ['probe/point'])] == ['/probe/point'] * 100


def test_truncated_file_error_and_recovery(tmp_path):
    path = write_synthetic_session(tmp_path / 't.mcap', n=3000, seed=1)
    full = read_joint_states(path)
    data = path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    with pytest.raises(BagReadError, match='truncated.*recover=True'):
        bag_info(cut)
    with pytest.raises(BagReadError, match='truncated'):
        read_joint_states(cut)
    info = bag_info(cut, recover=True)
    assert not info.complete and info.error and 0 < info.chunk_count
    part = read_joint_states(cut, recover=True)
    assert 0 < len(part) < len(full)
    assert info.topics['/joint_states'].count == len(part)
    np.testing.assert_array_equal(part.position, full.position[:len(part)])  # exact prefix
    assert info.session_config is not None  # written first, survives truncation


def test_not_mcap_and_missing(tmp_path):
    bad = tmp_path / 'x.mcap'
    bad.write_bytes(b'hello world, not a bag')
    with pytest.raises(BagReadError, match='not an MCAP file'):
        bag_info(bad)
    with pytest.raises(BagReadError, match='no such bag file'):
        bag_info(tmp_path / 'missing.mcap')
    # corrupt chunk in the middle: recovery keeps what precedes it
    path = write_synthetic_session(tmp_path / 'c.mcap', n=3000, seed=1)
    with open(path, 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    data = bytearray(path.read_bytes())
    mid = chunks[len(chunks) // 2].chunk_start_offset + chunks[len(chunks) // 2].chunk_length // 2
    data[mid:mid + 64] = b'\xff' * 64  # inside the compressed data of a middle chunk
    path.write_bytes(bytes(data))
    with pytest.raises(BagReadError):
        read_joint_states(path)
    assert 0 < len(read_joint_states(path, recover=True)) < 3000


def test_batch_decoding_is_fast():
    n = 50_000
    st = 10**18 + np.arange(n) * 10**6
    datas = cdr.encode_joint_state(st, ['leg_1', 'leg_2', 'leg_3'],
                                    np.full((n, 3), 0.4), np.zeros((n, 3)))
    t0 = time.perf_counter()
    b = cdr.decode_batch(datas, cdr.parse_joint_state, {'position': 3})
    dt = time.perf_counter() - t0
    np.testing.assert_array_equal(b.stamp_ns, st)
    assert dt < 1.0, f'{n} JointState decoded in {dt:.3f} s'
