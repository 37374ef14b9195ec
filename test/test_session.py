"""``cmm session``: the in-process stack on a short plan."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmm_ros.core.model.config import CmmConfig
from cmm_ros.session import Target, default_plan, load_plan, run_session, summary_text
from cmm_ros.session.states import MIN_FILL

pytest.importorskip('rclpy')
pytestmark = pytest.mark.ros


def test_short_plan_verdicts_and_measurements() -> None:
    plan = [Target('centre', (0.0, 0.0, 0.4), 0.3, 'accepted'),
            Target('high', (0.05, 0.05, 0.45), 0.3, 'sigma_too_high'),
            Target('far', (0.0, 0.0, 0.6), 0.3, 'unreachable'),
            Target('side', (0.01, 0.0, 0.41), 0.3, 'accepted')]
    logs: list[str] = []
    res = run_session(plan, CmmConfig(), seed=4, rate_hz=200.0, time_limit=30.0,
                      log=logs.append)
    assert [r.status for r in res.results] == ['accepted', 'sigma_too_high', 'unreachable',
                                               'accepted']
    for r in (res.results[0], res.results[3]):
        # 0.3 s at 200 Hz: at most 61 samples in the window; a window short of MIN_FILL of
        # them is probed again, so a loaded machine (late timer ticks) can give fewer, never
        # less than that
        assert MIN_FILL * 0.3 * 200.0 <= len(r.points) <= 62
        # systematic error of the drawn machine: within a few um, far above the noise
        assert 1e-8 < np.linalg.norm(r.error) < 1e-5
        assert np.all(r.scatter < 1e-8)
        assert 0.5e-6 < r.principal_sigma < 1e-6
    text = summary_text(res)
    assert 'accepted 2, refused 2' in text and 'UNEXPECTED' not in text
    assert res.true_geometry != CmmConfig().geometry


def test_plan_file_and_errors(tmp_path) -> None:
    f = tmp_path / 'plan.yaml'
    f.write_text('targets:\n  - {point: [0.0, 0.0, 0.4], dwell: 0.2, name: c}\n'
                 '  - point: [0.01, 0.0, 0.4]\n')
    plan = load_plan(f, default_dwell=0.7)
    assert plan[0] == Target('c', (0.0, 0.0, 0.4), 0.2)
    assert plan[1].dwell == 0.7
    f.write_text('- {point: [0.0, 0.4]}\n')
    with pytest.raises(ValueError, match='entry 0: point must be 3 numbers'):
        load_plan(f)
    f.write_text('- {point: [0.0, 0.0, 0.4], dwel: 1}\n')
    with pytest.raises(ValueError, match='unknown key'):
        load_plan(f)
    expects = {t.expect for t in default_plan()}
    assert {'unreachable', 'outside_frame', 'sigma_too_high', 'accepted'} <= expects


def test_cli_json_with_plan(tmp_path, capsys) -> None:
    from cmm_ros.cli import main
    f = tmp_path / 'plan.yaml'
    f.write_text('- {point: [0.0, 0.0, 0.4], dwell: 0.2, expect: accepted}\n'
                 '- {point: [0.3, 0.0, 0.4], expect: outside_frame}\n')
    rc = main(['session', '--plan', str(f), '--json', '--no-record',
               '--plot', str(tmp_path / 's.png'), '--time-limit', '20'])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [t['status'] for t in data['targets']] == ['accepted', 'outside_frame']
    assert (tmp_path / 's.png').stat().st_size > 10_000


@pytest.mark.slow   # a simulated calibration and two sessions (2.5 s CPU); the fast tier
# checks the published covariance in test_parameter_covariance_published
def test_same_machine_with_calibrated_parameters(tmp_path, capsys) -> None:
    """cmm session --config F.yaml --machine-seed S measures the machine F.yaml was made on."""
    from cmm_ros.cli import main
    from cmm_ros.core.calibration.probing_data import virtual_machine
    from cmm_ros.core.model.config_file import load_config
    from cmm_ros.core.model.errormodel import K95_3D, output_covariance
    cal = tmp_path / 'F.yaml'
    assert main(['calibrate', '--simulate', '--seed', '5', '--out', str(cal), '--json']) == 0
    capsys.readouterr()
    f = tmp_path / 'plan.yaml'
    f.write_text('- {point: [0.02, -0.01, 0.4], dwell: 0.2, expect: accepted}\n')
    live = CmmConfig(convention='rectangular')
    true = virtual_machine(live.geometry, live.tolerances, 5)
    runs = {}
    for label, extra in (('cal', ['--config', str(cal), '--machine-seed', '5', '--seed', '1']),
                         ('nominal', ['--seed', '5'])):
        rc = main(['session', '--plan', str(f), '--json', '--no-record', '--no-plot',
                   '--time-limit', '20', '--rate', '500', *extra])
        runs[label] = json.loads(capsys.readouterr().out)
        assert rc == 0
        assert runs[label]['true_geometry'] == true.to_dict()        # the same machine
    cfg = load_config(cal)
    t_cal = runs['cal']['targets'][0]
    t_nom = runs['nominal']['targets'][0]
    # what the node published is the calibrated posterior, full and correlated
    # (plus the node's 1 nm reading noise: probe/pose is the total of one sample)
    from cmm_ros.core.model.config import total_parameter_covariance
    expect = output_covariance(t_cal['mean'], cfg.geometry,
                               total_parameter_covariance(cfg.parameter_covariance, 1e-9))
    np.testing.assert_allclose(np.array(t_cal['covariance']), expect, rtol=1e-6)
    assert runs['nominal']['published_covariance'].startswith('rectangular')
    assert t_cal['mahalanobis'] < K95_3D and t_cal['inside95']
    assert np.linalg.norm(t_cal['error']) < np.linalg.norm(t_nom['error'])


def test_source_convention_is_one_flag_away(tmp_path, capsys) -> None:
    from cmm_ros.cli import main
    f = tmp_path / 'plan.yaml'
    f.write_text('- {point: [0.0, 0.0, 0.4], dwell: 0.2, expect: accepted}\n'
                 '- {point: [0.05, 0.05, 0.45], expect: sigma_too_high}\n')
    rc = main(['session', '--plan', str(f), '--json', '--no-record', '--no-plot', '--k', '3',
               '--time-limit', '20', '--rate', '500'])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0 and data['published_covariance'].startswith('normal: sigma = eps / 3')
    assert data['targets'][0]['principal_sigma'] < 1e-6 < data['targets'][1]['guard'][
        'sigma_principal']


def test_recorded_session_reprocesses_to_the_node_exactly(tmp_path, capsys) -> None:
    """The bag records the kinematics node's noise_sigma and range_margin, so offline
    equals online: the same points and covariances to rounding (the node's per-message
    path and the batch kernel agree within 1e-15 m and 1e-13 relative,
    test_kernel_equivalence); without the record the covariances differed by ~3e-6."""
    from cmm_ros.bag.reader import bag_info
    from cmm_ros.bag.reprocess import reprocess_bag
    from cmm_ros.cli import main
    from cmm_ros.core.model.errormodel import DEFAULT_RANGE_MARGIN
    f = tmp_path / 'plan.yaml'
    f.write_text('- {point: [0.01, 0.0, 0.4], dwell: 0.2, expect: accepted}\n')
    bag = tmp_path / 's.mcap'
    assert main(['session', '--plan', str(f), '--json', '--no-plot', '--record', str(bag),
                 '--time-limit', '20', '--rate', '200']) == 0
    capsys.readouterr()
    kin = bag_info(bag).session_config['kinematics']
    assert kin == {'noise_sigma': 1e-9, 'range_margin': DEFAULT_RANGE_MARGIN}
    rep = reprocess_bag(bag)
    assert rep.difference.n_matched > 50 and rep.difference.n_recorded_only == 0
    assert rep.difference.max_m <= 1e-15
    assert rep.covariance_max_rel is not None and rep.covariance_max_rel <= 1e-12


@pytest.mark.ros
@pytest.mark.multiprocess
def test_ctrl_c_stops_a_session_cleanly(probe, tmp_path) -> None:
    """Ctrl-C in the middle of a recorded ``cmm session``: exit 130, no traceback, and the
    bag is closed (footer and summary written: complete, readable without --recover)."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from conftest import wait_for
    from geometry_msgs.msg import PointStamped

    from cmm_ros.bag.reader import bag_info
    node, spin = probe
    got: list = []
    sub = node.create_subscription(PointStamped, 'probe/point', got.append, 1000)
    bag = tmp_path / 'cut.mcap'
    proc = subprocess.Popen([str(Path(sys.executable).parent / 'cmm'), 'session', '--no-plot',
                             '--record', str(bag), '--time-limit', '60'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: sub.get_publisher_count() >= 1 and len(got) >= 200, 60.0, spin,
                 'the session measuring')
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode == 130, out
    assert 'Traceback' not in out, out
    info = bag_info(bag)
    assert info.complete and info.topics['/joint_states'].count > 0
