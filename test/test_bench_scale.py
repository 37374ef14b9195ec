"""``cmm bench --suite scale``: its inputs and a smoke run (no timing asserted)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from cmm_ros.bag.reader import bag_info, read_joint_states, read_probe_points, read_probe_poses
from cmm_ros.bag.synthetic import _fractions, write_synthetic_session
from cmm_ros.benchmarks import discover_suites
from cmm_ros.benchmarks.scale import plate_file, write_scan_bag
from cmm_ros.core.calibration.artifact import load_artifact


def test_block_written_bag_is_the_synthetic_session(tmp_path):
    ref = write_synthetic_session(tmp_path / 'ref.mcap', n=1300, seed=0, noise_sigma=2e-9)
    got = write_scan_bag(tmp_path / 'got.mcap', 1300, block=500)
    for read in (read_joint_states, read_probe_points):
        a, b = read(ref), read(got)
        np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)
        np.testing.assert_array_equal(a.log_time_ns, b.log_time_ns)
    np.testing.assert_array_equal(read_joint_states(ref).position,
                                  read_joint_states(got).position)
    np.testing.assert_array_equal(read_probe_points(ref).point, read_probe_points(got).point)
    np.testing.assert_array_equal(read_probe_poses(ref).covariance,
                                  read_probe_poses(got).covariance)
    assert bag_info(got).session_config == bag_info(ref).session_config


@pytest.mark.parametrize('n', [1, 2, 3, 1300, 50_001])
def test_block_fractions_are_the_linspace_of_the_whole_scan(n):
    whole = np.linspace(0.0, 1.0, n)
    assert np.array_equal(_fractions(np.arange(n), n), whole)
    i = np.arange(n // 2, n)  # a block from the middle to the last sample
    assert np.array_equal(_fractions(i, n), whole[n // 2:])


def test_plate_file_spans_the_80_mm_square(tmp_path):
    art = load_artifact(plate_file(7, tmp_path))
    assert art.n_spheres == 49 and art.uncertainty == 50e-9
    span = art.centres.max(axis=0) - art.centres.min(axis=0)
    assert span[:2] == pytest.approx([0.08, 0.08], abs=5e-6) and span[2] == 0.0


@pytest.mark.multiprocess  # each measured command is its own process
@pytest.mark.slow
def test_scale_suite_runs_each_command_and_reports_its_peak(tmp_path):
    suite = discover_suites()['scale']
    res = suite.run(argparse.Namespace(repeats=1, json=True, scale_plates='3',
                                       scale_bag_samples='400', scale_cal_bags='3',
                                       scale_dir=tmp_path))
    (cal,), (rep,), (cbag,) = res['calibration'], res['reprocess'], res['calibration_bag']
    assert cal['probings'] == 45 and rep['samples'] == 400 and rep['matched'] == 400
    assert cbag['targets'] == 45 and cbag['bag_bytes'] > 45 * 70 * 30
    for row in (cal, rep, cbag):
        # a Python process with numpy/scipy loaded: tens of MB at least, not kB or 0
        assert 30e6 < row['peak_rss_bytes'] < 2e9 and row['wall_s'] > 0 < row['cpu_s']
    assert rep['bag_bytes'] > 400 * 100 and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('kw, match', [({'scale_plates': '1'}, '--scale-plates'),
                                        ({'scale_bag_samples': 'x'}, '--scale-bag-samples')])
def test_scale_suite_refuses_bad_sizes(kw, match):
    args = argparse.Namespace(**{'repeats': 1, 'json': True, 'scale_plates': '',
                                 'scale_bag_samples': '', 'scale_cal_bags': '',
                                 'scale_dir': None, **kw})
    with pytest.raises(ValueError, match=match):
        discover_suites()['scale'].run(args)
