"""A recorded short dwell's sigma: floored at the recorded noise, else a Student factor.

``cmm calibrate BAG`` weighs each dwell mean by its own scatter ``s / sqrt(n)``; with
few readings ``s`` is itself uncertain and a low one over-weights its dwell. The bag
adapter (:func:`cmm_ros.cli.calibrate.probing_data_from_bag`) handles it as the
simulated calibrations do when the session recorded its reading noise, and by
:func:`cmm_ros.core.calibration.misfit.student_factor` otherwise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import norm
from scipy.stats import t as t_dist

from cmm_ros.bag import BagWriter
from cmm_ros.cli.calibrate import probing_data_from_bag
from cmm_ros.core.calibration.artifact import ball_plate, make_plan, standard_plate_poses
from cmm_ros.core.calibration.misfit import recorded_dwell_sigma, student_factor
from cmm_ros.core.calibration.probing_data import ProbingData, virtual_setup
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import inverse
from cmm_ros.session.plan import Target
from cmm_ros.session.report import RESULTS_METADATA_NAME, TargetResult, results_record
from cmm_ros.wire import cdr

NOMINAL = Geometry()
PLATE = ball_plate(5, 5, 0.02)
NOISE = 1e-9
T0 = 1_700_000_000_000_000_000


def test_student_factor_values():
    assert student_factor(10) == pytest.approx(t_dist.ppf(0.975, 9) / norm.ppf(0.975))
    # printed t and z tables: t_0.975 = 2.2622 (9 dof), 12.7062 (1), 1.98422 (99)
    assert float(student_factor(10)) == pytest.approx(2.2622 / 1.95996, abs=1e-4)
    np.testing.assert_allclose(student_factor([2, 100, 10 ** 6]),
                               [12.7062 / 1.95996, 1.98422 / 1.95996, 1.0], atol=1e-4)
    for bad in (1, 0, float('nan')):
        with pytest.raises(ValueError, match='samples'):
            student_factor(bad)


def test_short_dwells_cover_95_percent_only_when_handled():
    """20,000 dwells of 10 readings: s / sqrt(n) alone covers 91.8 % (Student, 9 dof); the
    factor or the floor at the true noise bring it to >= 95 % (binomial se 0.15 %)."""
    rng = np.random.default_rng(11)
    m, n = 20_000, 10
    x = rng.normal(scale=NOISE, size=(m, n, 3))
    mean = x.mean(axis=1)
    data = ProbingData(np.full((m, 3), 0.4) + mean, x.std(axis=1, ddof=1) / np.sqrt(n),
                       np.zeros(m, int), np.zeros(m, int))
    counts = np.full(m, n)

    def cover(d: ProbingData) -> float:
        return float(np.mean(np.abs(mean) <= norm.ppf(0.975) * d.sigma))

    assert cover(data) == pytest.approx(0.918, abs=0.006)
    student, how = recorded_dwell_sigma(data, counts, None)
    assert cover(student) == pytest.approx(0.95, abs=0.006) and 'Student' in how
    floored, how = recorded_dwell_sigma(data, counts, NOISE)
    assert cover(floored) >= 0.95 and 'floored' in how
    assert np.all(floored.sigma >= NOISE / np.sqrt(n) * (1 - 1e-12))
    bound, how = recorded_dwell_sigma(data, None, None, min_samples=n)
    np.testing.assert_allclose(bound.sigma, student.sigma, rtol=1e-12)
    with pytest.raises(ValueError, match='one count per dwell'):
        recorded_dwell_sigma(data, counts[:5], None)


def _bag(path: Path, dwell: int, kinematics: dict | None) -> tuple[Path, list]:
    """Three dwells of ``dwell`` readings at three plate spheres, with the session record;
    returns the bag and each dwell's readings."""
    poses, centres = virtual_setup(PLATE, standard_plate_poses(), 0)
    plan = make_plan(PLATE, poses, dwell=dwell / 1000, true_centres=centres, name='plate')
    rng = np.random.default_rng(4)
    rows, windows, stamp = [], [], T0
    with BagWriter(path, session_config={'kinematics': kinematics} if kinematics else None) as w:
        w.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
        for k in range(3):
            legs = inverse(plan.points[k], NOMINAL) + rng.normal(scale=NOISE, size=(dwell, 3))
            stamps = stamp + np.arange(dwell, dtype=np.int64) * 1_000_000
            for s, msg in zip(stamps.tolist(), cdr.encode_joint_state(
                    stamps, ['leg_1', 'leg_2', 'leg_3'], legs, np.zeros_like(legs)), strict=True):
                w.write('/joint_states', msg, s, s)
            rows.append(TargetResult(Target(f'pose0/sphere{k:02d}', tuple(plan.points[k]),
                                            dwell / 1000), 'accepted',
                                     points=np.zeros((dwell, 3)),
                                     window_ns=(int(stamps[0]), int(stamps[-1]))))
            windows.append(legs)
            stamp = int(stamps[-1]) + 50_000_000
        w.add_metadata(RESULTS_METADATA_NAME, results_record(rows))
    return path, [plan, windows]


@pytest.mark.parametrize('dwell', [12, 40])
def test_bag_adapter_floors_at_the_recorded_noise_else_student(tmp_path, dwell):
    for kin in ({'noise_sigma': 3 * NOISE}, None):
        bag, (plan, windows) = _bag(tmp_path / f'd{dwell}{bool(kin)}.mcap', dwell, kin)
        data = probing_data_from_bag(bag, plan, geometry=NOMINAL)
        raw = np.array([w.std(axis=0, ddof=1) / np.sqrt(dwell) for w in windows])
        if kin:   # the recorded noise (3x the readings' real one) is the floor
            np.testing.assert_allclose(data.sigma, np.maximum(raw, 3 * NOISE / np.sqrt(dwell)),
                                       rtol=1e-9)
            assert np.all(data.sigma > raw) and 'floored' in data.truth['dwell_sigma']
        else:
            np.testing.assert_allclose(data.sigma, raw * student_factor(dwell), rtol=1e-9)
            assert 'Student' in data.truth['dwell_sigma']
