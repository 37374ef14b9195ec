"""Offline reprocessing and the ``cmm bag info`` / ``cmm reprocess`` commands."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cmm_ros.bag.reader import read_joint_states, read_probe_points, read_probe_poses
from cmm_ros.bag.reprocess import recompute, reprocess_bag
from cmm_ros.bag.synthetic import write_synthetic_session
from cmm_ros.bag.writer import BagWriter
from cmm_ros.cli import main as cmm
from cmm_ros.core.model.config import CmmConfig, ConfigError
from cmm_ros.core.model.geometry import preset
from cmm_ros.core.model.kinematics import forward, inverse
from cmm_ros.wire import cdr


@pytest.fixture
def bag(tmp_path):
    return write_synthetic_session(tmp_path / 'scan.mcap', n=600, seed=2, noise_sigma=2e-9)


def _perturbed() -> CmmConfig:
    base = CmmConfig()
    g = base.geometry.with_changes(platform_radius=(0.0576, 0.0575, 0.0575),
                                   leg_offset=(0.0, 2e-6, 0.0))
    return CmmConfig(g, base.tolerances)


def test_same_config_gives_zero_difference(bag):
    rep = reprocess_bag(bag)
    d = rep.difference
    assert d.n_matched == 600 and d.n_recorded_only == 0 and d.n_recomputed_only == 0
    assert d.max_m == 0.0 and d.rms_m == 0.0
    assert rep.covariance_max_rel == 0.0
    assert rep.explanation['changed_parameters'] == {}


def test_other_geometry_difference_is_the_geometry_effect(bag):
    cfg = _perturbed()
    rep = reprocess_bag(bag, cfg)
    legs = read_joint_states(bag).position
    expected = forward(legs, cfg.geometry) - read_probe_points(bag).point  # independent path
    np.testing.assert_allclose(rep.difference.delta, expected, rtol=0, atol=1e-15)
    dist = np.linalg.norm(expected, axis=1)
    assert rep.difference.max_m == pytest.approx(dist.max(), rel=1e-12)
    assert rep.difference.rms_m == pytest.approx(np.sqrt(np.mean(dist ** 2)), rel=1e-12)
    assert rep.difference.max_m > 10e-6  # a 100 um radius change moves the probe by tens of um
    e = rep.explanation
    assert e['changed_parameters'] == pytest.approx({'Rp1': 1e-4, 'leg_offset2': 2e-6})
    # the first-order model J dtheta explains it up to second-order terms (~ (1e-4)^2 / L)
    assert e['residual_max_m'] < 1e-3 * rep.difference.max_m
    assert e['explained_fraction'] > 0.999
    assert 0 < rep.covariance_max_rel < 1e-2


def test_outputs_csv_and_mcap(bag, tmp_path, capsys):
    out = tmp_path / 'new.mcap'
    assert cmm(['reprocess', str(bag), '--out', str(out), '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['difference']['max_m'] == 0.0 and data['n_valid'] == 600
    np.testing.assert_array_equal(read_probe_points(out).point, read_probe_points(bag).point)
    np.testing.assert_array_equal(read_probe_poses(out).covariance[:, :3, :3],
                                  read_probe_poses(bag).covariance[:, :3, :3])
    out_csv = tmp_path / 'new.csv'
    assert cmm(['reprocess', str(bag), '--out', str(out_csv)]) == 0
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == 600 and float(rows[0]['z_m']) == pytest.approx(0.40, abs=1e-6)
    assert cmm(['reprocess', str(bag), '--out', str(out_csv)]) == 2  # never overwrites
    assert 'refusing to overwrite' in capsys.readouterr().err


def test_cli_reprocess_with_config_file(bag, tmp_path, capsys):
    cfg_file = tmp_path / 'cal.yaml'
    cfg_file.write_text(_perturbed().to_yaml())
    assert cmm(['reprocess', str(bag), '--config', str(cfg_file)]) == 0
    out = capsys.readouterr().out
    assert 'Rp1 +1.000e-04' in out and 'first-order prediction' in out
    assert cmm(['reprocess', str(bag), '--json']) == 0
    assert json.loads(capsys.readouterr().out)['difference']['rms_m'] == 0.0


def test_bag_info_cli(bag, capsys):
    assert cmm(['bag', 'info', str(bag), '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert {t: v['count'] for t, v in data['topics'].items()} == {
        '/joint_states': 600, '/probe/point': 600, '/probe/pose': 600}
    assert data['topics']['/probe/pose']['type'] == 'geometry_msgs/msg/PoseWithCovarianceStamped'
    assert data['session_config']['parameters']['preset'] == 'design'
    assert cmm(['bag', 'info', str(bag)]) == 0
    assert 'session configuration' in capsys.readouterr().out


def test_invalid_samples_and_missing_config(tmp_path):
    st = 10**18 + np.arange(4) * 10**6
    legs = np.array([[0.45, 0.45, 0.45], [np.nan, 0.45, 0.45], [0.1, 0.1, 0.9],
                     [0.44, 0.45, 0.46]])
    res = recompute(st, legs, CmmConfig())
    assert res.valid.tolist() == [True, False, False, True]
    assert np.isnan(res.point[1:3]).all() and np.isfinite(res.covariance[[0, 3]]).all()
    path = tmp_path / 'nocfg.mcap'
    with BagWriter(path) as w:
        w.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        for s, d in zip(st.tolist(), cdr.encode_joint_state(st, ['leg_1', 'leg_2', 'leg_3'],
                                                              legs), strict=True):
            w.write('/joint_states', d, s)
    with pytest.raises(ConfigError, match='--config'):
        reprocess_bag(path)
    rep = reprocess_bag(path, CmmConfig(preset('design')))
    assert rep.difference is None and int(rep.result.valid.sum()) == 2


def test_session_layout_nominal_key_is_understood():
    from cmm_ros.bag.reprocess import recorded_config
    cfg = _perturbed()
    got = recorded_config({'nominal': cfg.to_parameters(), 'simulator_seed': 3})
    assert got.geometry == cfg.geometry and got.tolerances == cfg.tolerances


def test_recompute_adds_the_nodes_random_part():
    from cmm_ros.core.model.errormodel import random_covariance
    cfg = CmmConfig()
    pts = np.array([[0.0, 0.0, 0.4], [0.04, -0.03, 0.36]])
    from cmm_ros.core.model.kinematics import inverse
    legs = inverse(pts, cfg.geometry)
    without = recompute([1, 2], legs, cfg)
    with_noise = recompute([1, 2], legs, cfg, noise_sigma=3e-9)
    np.testing.assert_allclose(with_noise.covariance - without.covariance,
                               random_covariance(without.point, cfg.geometry, 3e-9),
                               rtol=1e-6, atol=1e-15 * np.abs(without.covariance).max())


def test_offline_refuses_exactly_what_the_node_refuses(ros_context) -> None:
    """``recompute`` (offline) and the kinematics node's per-message path give the same
    status and the same point for samples at the edges of the accepted leg range."""
    pytest.importorskip('rclpy')
    from cmm_ros.core.model.config import total_parameter_covariance
    from cmm_ros.core.model.errormodel import STATUS_NAMES
    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.nodes.messages import joint_state

    node = KinematicsNode(context=ros_context)
    try:
        cfg = CmmConfig(convention='rectangular')  # the nodes' default
        g = cfg.geometry
        margin = float(node.params.values['range_margin'])
        np.testing.assert_array_equal(
            node.model.param_cov,
            total_parameter_covariance(cfg.parameter_covariance, node.noise_sigma))
        assert node.model.geometry == g and margin > 0
        off = np.asarray(g.leg_offset)
        good = inverse(np.array([0.01, -0.02, 0.40]), g)
        rows = [good]
        for phys in (g.l_max + 0.5 * margin, g.l_max + 2 * margin,
                     g.l_min - 0.5 * margin, g.l_min - 2 * margin):
            r = good.copy()
            r[1] = phys - off[1]
            rows.append(r)
        rows.append(np.array([np.nan, good[1], good[2]]))
        legs = np.array(rows)
        stamps = 1_000_000_000 + np.arange(len(rows), dtype=np.int64) * 1_000_000
        offline = recompute(stamps, legs, cfg, node.noise_sigma, margin)
        online = [node._solve(joint_state(int(s), row, [0, 0, 0]))
                  for s, row in zip(stamps, legs, strict=True)]
        names = [STATUS_NAMES[o[0]] for o in online]
        assert names[2] == 'out_of_range' and names[4] == 'out_of_range'
        assert names[-1] == 'non_finite'
        assert [STATUS_NAMES[s] for s in offline.status] == names
        for i, o in enumerate(online):
            if o[0] == 0:
                np.testing.assert_allclose(offline.point[i], o[1], rtol=0, atol=1e-15)
            else:
                assert not offline.valid[i] and np.isnan(offline.point[i]).all()
    finally:
        node.destroy_node()
