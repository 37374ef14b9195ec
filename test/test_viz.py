"""Markers of the machine and its covariance ellipsoid; /tf_static in the bags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.viz import (
    BASE_TO_CMM,
    cmm_to_base,
    covariance_ellipsoid,
    ellipsoid_covariance,
    envelope_segments,
    machine_segments,
    quaternion_to_rotation,
    rotation_to_quaternion,
)


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3, 3)) * 1e-6
    return np.einsum('nij,nkj->nik', a, a) + 1e-16 * np.eye(3)


# ---------------------------------------------------------------------- core (no ROS)
def test_ellipsoid_reproduces_the_covariance() -> None:
    rng = np.random.default_rng(14)
    cov = _random_spd(rng, 200)
    scale, quat = covariance_ellipsoid(cov, factor=2e4)
    assert scale.shape == (200, 3) and quat.shape == (200, 4)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    back = ellipsoid_covariance(scale, quat, factor=2e4)
    np.testing.assert_allclose(back, cov, rtol=0, atol=1e-9 * np.abs(cov).max())
    # diameters are 2 * factor * sqrt(eigenvalues), ascending
    lam = np.linalg.eigvalsh(cov)
    np.testing.assert_allclose(scale, 2 * 2e4 * np.sqrt(lam), rtol=1e-10)


def test_ellipsoid_axes_follow_the_eigenvectors() -> None:
    # sigma 2 um along (1, 1, 0)/sqrt 2, 0.5 um along (1, -1, 0)/sqrt 2, 1 um along z
    u = np.array([[1, 1, 0], [1, -1, 0], [0, 0, 1]], float).T
    u /= np.linalg.norm(u, axis=0)
    cov = u @ np.diag([2e-6, 0.5e-6, 1e-6]) ** 2 @ u.T
    scale, quat = covariance_ellipsoid(cov)
    np.testing.assert_allclose(scale, [1e-6, 2e-6, 4e-6], rtol=1e-9)
    rot = quaternion_to_rotation(quat)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    # local x (smallest) along (1, -1, 0), local z (largest) along (1, 1, 0), up to sign
    assert abs(rot[:, 0] @ u[:, 1]) == pytest.approx(1.0)
    assert abs(rot[:, 1] @ u[:, 2]) == pytest.approx(1.0)
    assert abs(rot[:, 2] @ u[:, 0]) == pytest.approx(1.0)


def test_single_and_batch_agree_and_bad_input_is_refused() -> None:
    rng = np.random.default_rng(1)
    cov = _random_spd(rng, 3)
    s_b, q_b = covariance_ellipsoid(cov)
    s_1, q_1 = covariance_ellipsoid(cov[1])
    np.testing.assert_allclose(s_b[1], s_1)
    np.testing.assert_allclose(q_b[1], q_1)
    with pytest.raises(ValueError, match='shape'):
        covariance_ellipsoid(np.eye(2))
    with pytest.raises(ValueError, match='non-finite'):
        covariance_ellipsoid(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match='positive semi-definite'):
        covariance_ellipsoid(np.diag([1e-12, 1e-12, -1e-12]))
    with pytest.raises(ValueError, match='factor'):
        covariance_ellipsoid(np.eye(3), factor=0.0)


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(3)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(rotation_to_quaternion(quaternion_to_rotation(q)), q, atol=1e-12)


def test_base_frame_is_z_up() -> None:
    # cmm_frame z points down to the platform: (0, 0, 0.4) is 0.4 m below cmm_base's origin
    np.testing.assert_allclose(cmm_to_base([0.0, 0.1, 0.4]), [0.0, -0.1, -0.4])
    rot = quaternion_to_rotation(BASE_TO_CMM[1])
    np.testing.assert_allclose(rot @ np.array([0.0, 0.1, 0.4]), [0.0, -0.1, -0.4], atol=1e-15)


def test_machine_segments() -> None:
    g = Geometry()
    seg = machine_segments(g, [0.01, 0.0, 0.4])
    assert seg['legs'].shape == (6, 3)
    lengths = np.linalg.norm(seg['legs'][1::2] - seg['legs'][0::2], axis=1)
    from cmm_ros.core.model.kinematics import inverse
    np.testing.assert_allclose(lengths, inverse([0.01, 0.0, 0.4], g), rtol=1e-12)
    np.testing.assert_allclose(seg['platform_joints'][:, 2], 0.4)
    np.testing.assert_allclose(seg['frame'][:, 2], 0.0)
    env = envelope_segments((0, 0, 0.4), 0.1)
    assert env.shape == (24, 3)
    np.testing.assert_allclose(np.linalg.norm(env[1::2] - env[0::2], axis=1), 0.1)
    np.testing.assert_allclose(env.min(axis=0), [-0.05, -0.05, 0.35])
    with pytest.raises(ValueError, match='finite'):
        machine_segments(g, [np.nan, 0, 0.4])


# ---------------------------------------------------------------------- /tf_static
def test_tf_message_cdr_matches_rosbags() -> None:
    rosbags = pytest.importorskip('rosbags')  # noqa: F841
    from rosbags.typesys import Stores, get_typestore

    from cmm_ros.bag.tf import encode_tf_message, static_transforms
    ts = get_typestore(Stores.ROS2_JAZZY)
    tfs = static_transforms(1_700_000_000_123_456_789) + [
        (5, 'a', 'child_with_longer_name', (0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0))]
    data = encode_tf_message(tfs)
    msg = ts.deserialize_cdr(data, 'tf2_msgs/msg/TFMessage')
    assert [t.child_frame_id for t in msg.transforms] == ['cmm_frame', 'child_with_longer_name']
    assert msg.transforms[0].header.frame_id == 'cmm_base'
    assert msg.transforms[0].header.stamp.sec == 1_700_000_000
    assert msg.transforms[0].header.stamp.nanosec == 123_456_789
    assert msg.transforms[0].transform.rotation.x == 1.0
    assert ts.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage') == data


def test_rihs01_reproduces_installed_hashes() -> None:
    from cmm_ros.bag.schemas import find_interface_file
    from cmm_ros.bag.tf import rihs01, tf_type_hash
    for name in ('geometry_msgs/msg/TransformStamped', 'sensor_msgs/msg/JointState',
                 'visualization_msgs/msg/MarkerArray'):
        doc = json.loads(find_interface_file(name, '.json').read_text())
        td = doc['type_description_msg']
        want = next(h['hash_string'] for h in doc['type_hashes'] if h['type_name'] == name)
        assert rihs01(td['type_description'], td['referenced_type_descriptions']) == want
    assert tf_type_hash().startswith('RIHS01_') and len(tf_type_hash()) == 7 + 64


def test_tf_schema_parses(tmp_path: Path) -> None:
    pytest.importorskip('rosbags')
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from cmm_ros.bag.tf import encode_tf_message, static_transforms, tf_message_definition
    # the schema as a reader sees it: the first block names TFMessage's fields
    text = tf_message_definition()
    first = text.split('=' * 80)[0]
    types = get_types_from_msg(first, 'tf2_msgs/msg/TFMessage')
    ts = get_typestore(Stores.EMPTY)
    ts.register(get_typestore(Stores.ROS2_JAZZY).fielddefs and {
        k: v for k, v in get_typestore(Stores.ROS2_JAZZY).fielddefs.items()
        if not k.startswith('tf2_msgs/')})
    ts.register(types)
    msg = ts.deserialize_cdr(encode_tf_message(static_transforms(0)), 'tf2_msgs/msg/TFMessage')
    assert msg.transforms[0].child_frame_id == 'cmm_frame'
    assert 'MSG: geometry_msgs/TransformStamped' in text and 'MSG: std_msgs/Header' in text


# ---------------------------------------------------------------------- the node
rclpy = pytest.importorskip('rclpy')


@pytest.mark.ros
def test_viz_node_machine_latched_and_probe_ellipsoid(ros_context, probe) -> None:
    from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from visualization_msgs.msg import Marker, MarkerArray

    from cmm_ros.core.model.config import CmmConfig
    from cmm_ros.core.model.errormodel import output_covariance
    from cmm_ros.nodes.messages import ns_to_stamp, pose_with_covariance
    from cmm_ros.nodes.qos import command_qos, data_qos
    from cmm_ros.nodes.viz_node import VizNode, machine_qos, probe_qos

    node, spin_probe = probe
    viz_node = VizNode(context=ros_context, parameter_overrides=[
        Parameter('probe_rate_hz', value=50.0), Parameter('ellipsoid_scale', value=1e4)])
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(viz_node)

    def spin() -> None:
        ex.spin_once(timeout_sec=0.01)
        spin_probe()

    try:
        machine: list = []
        probes: list = []
        # subscribed after the node published: the latched machine still arrives
        node.create_subscription(MarkerArray, 'viz/machine', machine.append, machine_qos())
        node.create_subscription(MarkerArray, 'viz/probe', probes.append, probe_qos())
        wait_for(lambda: bool(machine), 5.0, spin, 'latched viz/machine')
        ns = {m.ns: m for m in machine[-1].markers}
        assert {'frame', 'legs', 'platform', 'envelope', 'frame_joints'} <= set(ns)
        assert ns['legs'].type == Marker.LINE_LIST and len(ns['legs'].points) == 6
        assert len(ns['envelope'].points) == 24
        assert ns['legs'].header.frame_id == 'cmm_frame'

        pose_pub = node.create_publisher(PoseWithCovarianceStamped, 'probe/pose', data_qos())
        req = node.create_publisher(PointStamped, 'target/request', command_qos())
        wait_for(lambda: pose_pub.get_subscription_count() > 0
                 and req.get_subscription_count() > 0, 5.0, spin, 'viz_node subscriptions')
        cfg = CmmConfig()
        point = np.array([0.03, -0.02, 0.42])
        cov = output_covariance(point, cfg.geometry, cfg.parameter_covariance)
        cov = np.asarray(cov).reshape(3, 3)
        pose_pub.publish(pose_with_covariance(ns_to_stamp(10**9), 'cmm_frame', point, cov))
        wait_for(lambda: any(m.ns == 'ellipsoid' for a in probes for m in a.markers), 5.0,
                 spin, 'viz/probe with the ellipsoid')
        got = {m.ns: m for m in probes[-1].markers}
        ell = got['ellipsoid']
        assert ell.type == Marker.SPHERE
        np.testing.assert_allclose([ell.pose.position.x, ell.pose.position.y,
                                    ell.pose.position.z], point)
        o = ell.pose.orientation
        back = ellipsoid_covariance([ell.scale.x, ell.scale.y, ell.scale.z],
                                    [o.x, o.y, o.z, o.w], 1e4)
        np.testing.assert_allclose(back, cov, atol=1e-6 * np.abs(cov).max())
        assert 'x10000' in got['sigma'].text and 'um' in got['sigma'].text
        sig = np.sqrt(np.diag(cov)) * 1e6
        assert f'{sig[0]:.3f}' in got['sigma'].text
        # the platform moved: viz/machine follows (legs end at the new platform joints)
        wait_for(lambda: np.isclose(
            [m for m in machine[-1].markers if m.ns == 'platform_joints'][0].points[0].z,
            point[2]), 5.0, spin, 'viz/machine at the new platform position')
        # a refused target is drawn in red where it was requested
        from diagnostic_msgs.msg import DiagnosticStatus

        from cmm_ros.nodes import diagnostics as diag
        rej = node.create_publisher(DiagnosticStatus, 'target/rejected', command_qos())
        acc = node.create_publisher(PointStamped, 'target/accepted', command_qos())
        wait_for(lambda: rej.get_subscription_count() > 0 and acc.get_subscription_count() > 0,
                 5.0, spin, 'target subscriptions')
        bad = PointStamped()
        bad.header.frame_id = 'cmm_frame'
        bad.header.stamp.sec = 7
        bad.point.x, bad.point.y, bad.point.z = 0.3, 0.0, 0.4
        req.publish(bad)
        wait_for(lambda: len(viz_node._requests) == 1, 5.0, spin, 'request seen')
        rej.publish(diag.status('workspace_guard', 'x', diag.WARN, 'outside_frame',
                                {'stamp_ns': 7_000_000_000}))
        good = PointStamped()
        good.point.x, good.point.y, good.point.z = 0.0, 0.0, 0.4
        acc.publish(good)

        def drawn() -> bool:
            m = {k.ns: k for k in probes[-1].markers}
            return (len(m['targets_refused'].points) == 1
                    and len(m['targets_accepted'].points) == 1)
        wait_for(drawn, 5.0, spin, 'targets drawn')
        m = {k.ns: k for k in probes[-1].markers}
        assert m['targets_refused'].points[0].x == pytest.approx(0.3)
        assert m['targets_refused'].color.r > 0.9 and m['targets_refused'].color.g < 0.1
        assert m['targets_accepted'].color.g > 0.8 and m['targets_accepted'].color.r < 0.2
        assert m['last_refused'].text == 'refused: outside_frame'
    finally:
        ex.remove_node(viz_node)
        viz_node.destroy_node()
        ex.shutdown()


@pytest.mark.ros
@pytest.mark.slow
def test_session_bag_has_markers_and_tf_static(tmp_path: Path) -> None:
    """What `make demo` writes: MarkerArrays whose ellipsoid is the published covariance."""
    pytest.importorskip('rosbags')
    from rosbags.highlevel import AnyReader

    from cmm_ros.core.model.config import CmmConfig
    from cmm_ros.session import Target, run_session

    bag = tmp_path / 's.mcap'
    plan = [Target('centre', (0.0, 0.0, 0.4), 0.3, 'accepted'),
            Target('off axis', (0.02, -0.015, 0.38), 0.3, 'accepted'),
            Target('outside', (0.3, 0.0, 0.4), 0.3, 'outside_frame')]
    res = run_session(plan, CmmConfig(), rate_hz=200.0, record=bag, log=lambda s: None)
    assert all(r.as_expected for r in res.results)
    with AnyReader([bag]) as reader:  # the bag's own schemas, no built-in typestore
        cons = {c.topic: c for c in reader.connections}
        assert cons['/tf_static'].msgtype == 'tf2_msgs/msg/TFMessage'
        assert cons['/viz/machine'].msgcount >= 1 and cons['/viz/probe'].msgcount >= 1
        tf = [reader.deserialize(raw, c.msgtype) for c, _, raw
              in reader.messages(connections=[cons['/tf_static']])]
        assert tf[0].transforms[0].header.frame_id == 'cmm_base'
        assert tf[0].transforms[0].child_frame_id == 'cmm_frame'
        poses = {}
        for c, _, raw in reader.messages(connections=[cons['/probe/pose']]):
            m = reader.deserialize(raw, c.msgtype)
            poses[(m.header.stamp.sec, m.header.stamp.nanosec)] = np.asarray(
                m.pose.covariance).reshape(6, 6)[:3, :3]
        checked = 0
        refused_seen = False
        for c, _, raw in reader.messages(connections=[cons['/viz/probe']]):
            arr = reader.deserialize(raw, c.msgtype)
            by_ns = {m.ns: m for m in arr.markers}
            ell = by_ns['ellipsoid']
            cov = poses[(ell.header.stamp.sec, ell.header.stamp.nanosec)]
            o = ell.pose.orientation
            from cmm_ros.nodes.viz_node import DEFAULT_ELLIPSOID_SCALE
            back = ellipsoid_covariance([ell.scale.x, ell.scale.y, ell.scale.z],
                                        [o.x, o.y, o.z, o.w], DEFAULT_ELLIPSOID_SCALE)
            np.testing.assert_allclose(back, cov, atol=1e-6 * np.abs(cov).max())
            checked += 1
            refused_seen |= len(by_ns['targets_refused'].points) > 0
        assert checked > 5 and refused_seen
        machine = [reader.deserialize(raw, c.msgtype) for c, _, raw
                   in reader.messages(connections=[cons['/viz/machine']])]
        assert {'frame', 'legs', 'platform', 'envelope'} <= {m.ns for m in machine[0].markers}
        qos = cons['/viz/machine'].ext.offered_qos_profiles
        assert 'transient_local' in str(qos).lower()


def test_shipped_layout_plots_fit_what_the_shipped_config_publishes() -> None:
    """The sigma plot was fixed to 0-1.2 um while sigma x/y of the shipped (rectangular)
    configuration are 1.5-1.9 um: two of three curves were off the plot. Its range must
    hold every axis sigma over the 100 mm envelope, and the ellipsoid drawn at the
    default scale must stay smaller than the platform it sits on."""
    import itertools
    import json

    from conftest import CONFIG, REPO

    from cmm_ros.core.model.config_file import load_config
    from cmm_ros.core.model.errormodel import output_covariance
    from cmm_ros.nodes.viz_node import node_specs
    cfg = load_config(CONFIG)
    corners = [(x, y, z) for x, y, z in itertools.product((-0.05, 0.0, 0.05), (-0.05, 0.0, 0.05),
                                                          (0.35, 0.4, 0.45))]
    cov = np.asarray(output_covariance(np.array(corners), cfg.geometry,
                                       cfg.parameter_covariance))
    sig_um = np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]], axis=1)) * 1e6
    layout = json.loads((REPO / 'config' / 'foxglove' / 'cmm_layout.json').read_text())
    plot = layout['configById']['Plot!sigma']
    assert plot['minYValue'] <= sig_um.min() and sig_um.max() < plot['maxYValue'], \
        (sig_um.min(), sig_um.max(), plot['maxYValue'])
    assert sig_um.max() > 0.5 * plot['maxYValue']       # not squashed at the bottom either
    scale = {s.name: s.default for s in node_specs()}['ellipsoid_scale']
    largest = float(np.sqrt(np.linalg.eigvalsh(cov).max()))
    assert 2 * scale * largest < 2 * float(np.max(cfg.geometry.platform_radius))
