"""The E0 length test through the CLI (calibrate, then acceptance-test), the bag input path.

The ISO 10360-2 layout and the ISO 14253-1 decisions themselves: test_e0.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmm_ros.cli import main
from cmm_ros.core.calibration.acceptance import AcceptanceError
from cmm_ros.core.calibration.e0 import (
    e0_lengths,
    iso_lines,
    length_test_points,
    mpe,
    predicted_length_sigma,
    run_length_test,
)
from cmm_ros.core.calibration.probing_data import STREAM_PROBING, virtual_machine
from cmm_ros.core.model.config import ConfigError, Tolerances
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import forward, inverse

NOMINAL = Geometry()


def test_mpe_form():
    assert mpe(0.1, 0.3e-6, 1e6) == pytest.approx(0.4e-6)
    with pytest.raises(AcceptanceError, match='divisor K'):
        mpe(0.1, 0.3e-6, 0.0)


def test_noise_floor_and_a_known_error():
    true = virtual_machine(NOMINAL, Tolerances(), 0)
    floor = run_length_test(true, true, np.random.default_rng(0), samples=100)
    # 1 nm per reading averaged over 100 samples: errors of a few 0.1 nm
    assert floor.max_abs_error < 5e-9 and floor.passed and floor.decision == 'pass'
    assert floor.errors.shape == (7, 5, 3)
    # a 1e-5 relative error of every leg length reading scales the measured lengths
    # by about the same factor; a model that ignores it fails the MPE at long lengths
    scaled = NOMINAL.with_changes(frame_radius=tuple(np.asarray(NOMINAL.frame_radius)
                                                     * (1 + 2e-5)))
    bad = run_length_test(scaled, NOMINAL, np.random.default_rng(0), noise_sigma=0.0)
    assert not bad.passed and bad.ratio > 1 and bad.decision == 'fail'


def test_predicted_length_sigma_matches_finite_differences():
    # one parameter, variance s^2: u(L) = |dL/dp| s
    s = 1e-6
    cov = np.zeros((15, 15))
    cov[7, 7] = s ** 2                       # Rf2
    sig = predicted_length_sigma(NOMINAL, cov)
    ends, lengths = length_test_points(iso_lines(), e0_lengths())
    legs = inverse(ends.reshape(-1, 3), NOMINAL)
    h = 1e-7
    rf = np.asarray(NOMINAL.frame_radius)
    geo = NOMINAL.with_changes(frame_radius=tuple(rf + [0, h, 0]))
    pts = forward(legs, geo).reshape(ends.shape)
    dl = (np.linalg.norm(pts[:, :, 1] - pts[:, :, 0], axis=2) - lengths) / h
    assert np.allclose(sig, np.abs(dl) * s, rtol=1e-4, atol=1e-15)


def test_cli_calibrate_no_prior_says_its_file_is_refused(tmp_path, capsys):
    """A datum fit's covariance is zero along the directions its datum fixes: the nodes
    refuse it as tolerance.covariance, and cmm calibrate says so in the file and on the
    console instead of 'use as --config'; the MAP fit's file says it loads, and does."""
    out = tmp_path / 'datum.yaml'
    assert main(['calibrate', '--simulate', '--seed', '1', '--no-prior', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert f'{out} is not loadable by the nodes as it is' in text
    head = out.read_text().split('/**:')[0]
    assert 'NOT loadable' in head and 'use as' not in head
    assert 'tolerance.allow_implausible_covariance' in head
    with pytest.raises(ConfigError, match='implausibly small'):
        load_config(out)
    told = tmp_path / 'datum_told.yaml'   # what the message says to set, and it loads
    told.write_text(out.read_text() + '    tolerance.allow_implausible_covariance: true\n')
    assert load_config(told).covariance is not None
    ok = tmp_path / 'map.yaml'
    assert main(['calibrate', '--simulate', '--seed', '1', '--out', str(ok)]) == 0
    assert 'not loadable' not in capsys.readouterr().out
    assert 'use as' in ok.read_text().split('/**:')[0]
    assert load_config(ok).covariance is not None


def test_cli_calibrate_then_acceptance(tmp_path, capsys):
    out = tmp_path / 'calibrated.yaml'
    assert main(['calibrate', '--simulate', '--seed', '0', '--out', str(out), '--json']) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep['identifiability']['without_datum']['rank'] == 36
    # the default MAP fit: nine machine numbers + 30 pose unknowns, full rank with the prior
    assert rep['method'] == 'map' and rep['identifiability']['with_datum']['rank'] == 39
    val = rep['validation']
    assert val['calibrated']['rms_error'] < 0.2 * val['nominal']['rms_error']
    cfg = load_config(out)                        # usable as --config
    assert cfg.geometry.leg_offset == pytest.approx(rep['identified'][6:], abs=1e-15)
    cov = np.asarray(__import__('yaml').safe_load(
        (tmp_path / 'calibrated.covariance.yaml').read_text())['cmm_calibration']['covariance'])
    assert cov.shape == (9, 9) and np.allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > -1e-25
    rc = main(['acceptance-test', '--config', str(out), '--seed', '0', '--json',
               '--plot', str(tmp_path / 'acc.png')])
    acc = json.loads(capsys.readouterr().out)
    assert rc == 0 and acc['passed'] and acc['decision'] == 'pass'
    res = acc['results']
    assert res['config calibrated.yaml']['length_decisions'] == ['pass'] * 5
    # seed 0: the uncalibrated machine fails (21 of its 105 measurements out of MPE + U)
    assert not res['nominal']['passed'] and res['nominal']['decision'] == 'fail'
    assert sum(res['nominal']['counts'].values()) == 105
    after = res['config calibrated.yaml']['max_abs_error']
    assert after < 0.1 * res['nominal']['max_abs_error']
    assert after < 4.5 * max(acc['predicted_sigma'][i][j] for i in range(7) for j in range(5))
    assert (tmp_path / 'acc.png').stat().st_size > 0
    # the uncalibrated machine fails: exit status 1
    assert main(['acceptance-test', '--seed', '0']) == 1
    capsys.readouterr()


def test_cli_errors(capsys):
    assert main(['calibrate']) == 2
    assert 'either a BAG or --simulate' in capsys.readouterr().err


def _write_session_bag(path, plan_file, seed):
    """A bag as a session records it: joint_states at 1 kHz while the platform moves
    through the plan, target/accepted on arrival requests, the plan in the metadata."""
    from cmm_ros.bag.writer import BagWriter
    from cmm_ros.core.calibration.artifact import load_plan
    from cmm_ros.core.simulation.simulator import measure_legs
    from cmm_ros.wire import cdr
    plan = load_plan(plan_file)
    true = virtual_machine(NOMINAL, Tolerances(), seed)
    rng = np.random.default_rng([seed, STREAM_PROBING])
    t0, rate, move = 1_700_000_000 * 10 ** 9, 1000, 0.05
    qos = [{'history': 'keep_last', 'depth': 1000, 'reliability': 'reliable',
            'durability': 'volatile'}]
    session = {'plan': [{'name': f'pose{k}/sphere{j:02d}', 'point': p.tolist(), 'dwell': float(d)}
                        for p, d, k, j in zip(plan.points, plan.dwell, plan.pose_index,
                                              plan.sphere_index, strict=True)],
               'simulator': {'seed': seed}}
    with BagWriter(path, session_config=session) as w:
        w.add_topic('/joint_states', 'sensor_msgs/msg/JointState', qos)
        w.add_topic('/target/accepted', 'geometry_msgs/msg/PointStamped', qos)
        now = t0
        prev = np.array([0.0, 0.0, 0.4])
        for pt, dwell in zip(plan.points, plan.dwell, strict=True):
            w.write('/target/accepted', cdr.encode_point_stamped([now], pt[None])[0], now)
            n_move, n_dwell = int(move * rate), int(dwell * rate)
            f = np.clip(np.arange(n_move + n_dwell) / n_move, 0, 1)[:, None]
            pts = prev + f * (pt - prev)
            legs = measure_legs(pts, true, rng)
            stamps = now + (np.arange(len(pts)) + 1) * 10 ** 6
            for s, row in zip(cdr.encode_joint_state(stamps, ('leg_1', 'leg_2', 'leg_3'),
                                                      legs, np.zeros_like(legs)),
                              stamps, strict=True):
                w.write('/joint_states', s, int(row))
            now = int(stamps[-1]) + 10 ** 6
            prev = pt
    return true


def test_calibrate_from_bag(tmp_path, capsys):
    from pathlib import Path
    REPO = Path(__file__).resolve().parents[1]
    plan_file = tmp_path / 'plan.yaml'
    assert main(['calibration-plan', '--seed', '3', '--dwell', '0.1',
                 '--artifact', str(REPO / 'config/artifacts/ball_plate_5x5_20mm.yaml'),
                 '--out', str(plan_file)]) == 0
    bag = tmp_path / 'cal.mcap'
    _write_session_bag(bag, plan_file, 3)
    capsys.readouterr()
    out = tmp_path / 'cal.yaml'
    # the plan comes from the bag's session configuration
    assert main(['calibrate', str(bag), '--out', str(out), '--json']) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep['n_targets'] == 125
    assert rep['residual_rms'] < 1.3 * rep['predicted_residual_rms']
    rc = main(['acceptance-test', '--config', str(out), '--seed', '3', '--json'])
    acc = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert acc['results']['config cal.yaml']['max_abs_error'] < \
        0.2 * acc['results']['nominal']['max_abs_error']
