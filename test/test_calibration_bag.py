"""Calibration from a recorded session: which dwell belongs to which sphere.

The bag adapter of ``cmm calibrate`` (:func:`cmm_ros.cli.calibrate.probing_data_from_bag`)
must use what the session measured, not every accepted target: a target accepted just
before the session's time limit was never reached, and its "dwell" holds the previous
sphere's readings (the demo's calibration fitted one such sphere: residual 1.06 mm
against 47 nm predicted).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmm_ros.bag import BagWriter
from cmm_ros.bag.reader import bag_info
from cmm_ros.cli import CliError
from cmm_ros.cli.calibrate import probing_data_from_bag
from cmm_ros.core.calibration.artifact import ball_plate, make_plan, standard_plate_poses
from cmm_ros.core.calibration.probing_data import virtual_setup, window_means
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import inverse
from cmm_ros.session.plan import Target
from cmm_ros.session.report import (
    RESULTS_METADATA_NAME,
    TargetResult,
    parse_results_record,
    results_record,
)
from cmm_ros.wire import cdr

NOMINAL = Geometry()
PLATE = ball_plate(5, 5, 0.02)
RATE = 1000
MOVE, DWELL = 100, 100  # samples per move and per dwell
T0 = 1_700_000_000_000_000_000


def _plan():
    poses, centres = virtual_setup(PLATE, standard_plate_poses(), 0)
    return make_plan(PLATE, poses, dwell=DWELL / RATE, true_centres=centres, name='plate')


def _session_bag(path: Path, *, record: bool, status_last: str = 'not_arrived',
                 rows: list[TargetResult] | None = None) -> tuple[Path, dict]:
    """Four accepted targets of the plan; the platform never reaches the fourth.

    Returns the bag and the truth: ``windows`` (the three dwells, ns) and ``legs`` (all
    readings, with their stamps).
    """
    plan = _plan()
    rng = np.random.default_rng(1)
    legs_at = inverse(plan.points[:4], NOMINAL)
    seg, acc_idx, windows = [], [], []
    pos = legs_at[0] + 1e-3
    for k in range(4):
        acc_idx.append(sum(len(s) for s in seg))
        goal = legs_at[k] if k < 3 else pos  # the fourth: still at the third sphere
        move = pos + (goal - pos) * np.linspace(0.0, 1.0, MOVE)[:, None]
        dwell = np.repeat(goal[None, :], DWELL, axis=0)
        start = sum(len(s) for s in seg) + MOVE
        seg += [move, dwell]
        if k < 3:
            windows.append((T0 + start * 1_000_000, T0 + (start + DWELL - 1) * 1_000_000))
        pos = goal
    legs = np.concatenate(seg) + rng.standard_normal((sum(len(s) for s in seg), 3)) * 1e-9
    stamps = T0 + np.arange(legs.shape[0], dtype=np.int64) * 1_000_000
    js = cdr.encode_joint_state(stamps, ['leg_1', 'leg_2', 'leg_3'], legs, np.zeros_like(legs))
    tg = cdr.encode_point_stamped(stamps[acc_idx], plan.points[:4])
    with BagWriter(path) as w:
        w.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        w.add_topic('/target/accepted', 'geometry_msgs/msg/PointStamped')
        j = 0
        for i, s in enumerate(stamps.tolist()):
            if j < 4 and i == acc_idx[j]:
                w.write('/target/accepted', tg[j], s, s)
                j += 1
            w.write('/joint_states', js[i], s + 100_000, s)
        if record:
            if rows is None:
                rows = [TargetResult(Target(f'pose0/sphere{k:02d}', tuple(plan.points[k]),
                                            DWELL / RATE), 'accepted',
                                     points=np.zeros((DWELL, 3)), window_ns=windows[k])
                        for k in range(3)]
                rows.append(TargetResult(Target('pose0/sphere03', tuple(plan.points[3]),
                                                DWELL / RATE), status_last))
            w.add_metadata(RESULTS_METADATA_NAME, results_record(rows))
    return path, {'windows': windows, 'legs': legs, 'stamps': stamps, 'plan': plan}


def test_session_record_windows_use_only_the_measured_targets(tmp_path):
    bag, truth = _session_bag(tmp_path / 'cal.mcap', record=True)
    data = probing_data_from_bag(bag, truth['plan'], geometry=NOMINAL)
    assert data.truth['targets'] == {'accepted': 3, 'not_arrived': 1}
    assert data.truth['used'] == 3 and data.truth['measured'] == 3
    assert list(data.sphere_index) == [0, 1, 2] and list(data.pose_index) == [0, 0, 0]
    for k, (a, b) in enumerate(truth['windows']):
        inside = (truth['stamps'] >= a) & (truth['stamps'] <= b)
        assert np.count_nonzero(inside) == DWELL
        np.testing.assert_array_equal(data.readings[k], truth['legs'][inside].mean(axis=0))


def test_without_a_record_the_dwell_off_its_sphere_is_not_used(tmp_path):
    # an older bag: windows from target/accepted; the fourth "dwell" sits at the third
    # sphere (20 mm away): the label check drops it, and says so
    bag, truth = _session_bag(tmp_path / 'old.mcap', record=False)
    data = probing_data_from_bag(bag, truth['plan'], geometry=NOMINAL)
    assert data.truth['used'] == 3 and data.truth['not_at_label'] == 1
    assert list(data.sphere_index) == [0, 1, 2]
    assert 'no session record' in data.truth['windows']


def test_a_bag_whose_session_measured_nothing_is_refused(tmp_path):
    plan = _plan()
    rows = [TargetResult(Target('pose0/sphere00', tuple(plan.points[0]), 0.1), 'skipped')]
    bag, _ = _session_bag(tmp_path / 'none.mcap', record=True, rows=rows)
    with pytest.raises(CliError, match="measured none of its 1 targets.*skipped"):
        probing_data_from_bag(bag, plan)


def test_a_record_it_did_not_write_is_refused(tmp_path):
    with pytest.raises(ValueError, match='format'):
        parse_results_record({'format': 'other/1', 'yaml': '[]'})
    with pytest.raises(ValueError, match='target 0'):
        parse_results_record({'format': 'cmm_ros.session_results/1',
                              'yaml': '- {name: a, point: [0, 0], status: accepted}'})
    with pytest.raises(ValueError, match='target 0'):
        parse_results_record({'format': 'cmm_ros.session_results/1',
                              'yaml': '- {name: a, point: [0, 0, 1], status: accepted, '
                                      'samples: 3, window_ns: [5, 4]}'})


def test_window_means_counts_and_nans():
    t = np.array([30, 10, 20, 40], dtype=np.int64)
    x = np.array([[3.0] * 3, [1.0] * 3, [2.0] * 3, [np.nan] * 3])
    means, sigma, counts = window_means(t, x, [[10, 30], [35, 45], [0, 5]], min_samples=2)
    np.testing.assert_array_equal(means[0], [2.0, 2.0, 2.0])
    assert list(counts) == [3, 0, 0]
    assert np.all(np.isnan(means[1:])) and np.all(sigma[0] > 0)


@pytest.mark.ros
def test_recorded_session_carries_its_outcomes_and_calibrate_uses_them(tmp_path):
    """A real recorded session: the record says what happened; the adapter takes it."""
    pytest.importorskip('rclpy')
    from cmm_ros.core.model.config import CmmConfig
    from cmm_ros.session import run_session
    plan = _plan()
    targets = [Target(f'pose0/sphere{k:02d}', tuple(float(v) for v in plan.points[k]), 0.05,
                      'accepted') for k in range(3)]
    targets.insert(1, Target('below', (0.0, 0.0, 0.05), 0.05))  # unreachable: refused
    cfg = CmmConfig().with_convention('rectangular')
    bag = tmp_path / 'cal.mcap'
    res = run_session(targets, cfg, seed=0, rate_hz=500.0, max_speed=0.25, sigma_max=1e-5,
                      time_limit=120.0, record=bag, log=lambda s: None)
    info = bag_info(bag)
    rows = parse_results_record(info.records[RESULTS_METADATA_NAME])
    assert [r['status'] for r in rows] == [r.status for r in res.results]
    assert [r['window_ns'] for r in rows] == [r.window_ns for r in res.results]
    assert rows[1]['status'] != 'accepted' and rows[1]['window_ns'] is None
    measured = [r for r in res.results if r.accepted]
    assert len(measured) == 3, [r.status for r in res.results]
    data = probing_data_from_bag(bag, plan, geometry=cfg.geometry)
    assert data.truth['used'] == 3 and list(data.sphere_index) == [0, 1, 2]
    # the readings of each recorded window put the probe where the node measured it
    from cmm_ros.core.model.kinematics import forward
    for k, r in enumerate(measured):
        assert len(r.points) > 0
        np.testing.assert_allclose(forward(data.readings[k], cfg.geometry), r.mean, atol=1e-8)


def test_demo_refuses_an_earlier_run_before_it_starts(tmp_path, capsys):
    """``cmm demo`` into a directory of an earlier run: exit 2 naming the files and the
    flag, before any node is up (it used to start the stack, then fail on the bag);
    ``make demo`` passes ``--overwrite`` (running it twice works)."""
    from cmm_ros.cli import main
    (tmp_path / 'session.mcap').write_bytes(b'old')
    (tmp_path / 'calibrated.yaml').write_text('old')
    assert main(['demo', '--out', str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert 'session.mcap' in err and 'calibrated.yaml' in err and '--overwrite' in err
    assert (tmp_path / 'session.mcap').read_bytes() == b'old'
    assert 'cmm demo --overwrite' in (Path(__file__).parents[1] / 'Makefile').read_text()
