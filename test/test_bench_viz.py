"""Smoke run of ``cmm bench --suite viz`` with tiny sizes (timing never asserted)."""

import argparse
import math

import pytest

pytest.importorskip('rclpy')

from cmm_ros.benchmarks import discover_suites  # noqa: E402

pytestmark = pytest.mark.ros


def test_viz_suite_reports_every_figure(capsys) -> None:
    res = discover_suites()['viz'].run(argparse.Namespace(repeats=1, viz_samples=200))
    for key in ('ellipsoid_batch_us', 'ellipsoid_single_us', 'per_sample_null_us',
                'per_sample_viz_us', 'viz_probe_tick_us', 'viz_machine_us',
                'core_fraction_1khz_30hz'):
        assert math.isfinite(res[key]), key
    assert res['ellipsoid_batch_us'] > 0 and res['viz_probe_tick_us'] > 0
    out = capsys.readouterr().out
    assert 'covariance_ellipsoid: batch' in out and 'of a core' in out
    with pytest.raises(ValueError, match='viz-samples'):
        discover_suites()['viz'].run(argparse.Namespace(repeats=1, viz_samples=5))
