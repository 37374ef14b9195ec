"""``cmm demo`` (what ``make demo`` runs) with two CPU-bound processes beside it (issue 24,
issue 27): it exits 0, every target's verdict is what the guard decides for its point
(computed with cmm_ros.core.model.guard, with the nominal and with the calibrated
configuration), and it says how long it took."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import REPO

pytest.importorskip('rclpy')
pytestmark = [pytest.mark.ros, pytest.mark.multiprocess, pytest.mark.slow]

#: Bound of the whole demo under load, s: 336 s measured at load average 10-13, 904 s
#: with two busy loops at load average 13-20 (this 2-core machine shared with other test
#: runs); the calibration session's own bound is 2223 s (plan.time_bound).
DEMO_BOUND_S = 2700.0
BUSY = 'while True: pass'


def _truth(points, cfg) -> list[str]:
    from cmm_ros.core.model.guard import GuardLimits, WorkspaceGuard
    guard = WorkspaceGuard(cfg, GuardLimits(sigma_max=1.75e-6))   # the demo's sessions
    return [guard.decide(p).reason or 'accepted' for p in points]


def test_demo_exits_0_with_two_busy_loops_beside_it(tmp_path) -> None:
    from cmm_ros.core.model.config_file import load_config
    from cmm_ros.session import default_plan
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', MPLBACKEND='Agg')
    out = tmp_path / 'demo'
    busy = [subprocess.Popen([sys.executable, '-c', BUSY]) for _ in range(2)]
    try:
        start = time.monotonic()
        proc = subprocess.run([str(REPO / '.venv' / 'bin' / 'cmm'), 'demo', '--overwrite',
                               '--out', str(out), '--json'],
                              capture_output=True, text=True, env=env, timeout=DEMO_BOUND_S,
                              cwd=REPO)
        took = time.monotonic() - start
        assert all(b.poll() is None for b in busy), 'a busy loop ended early'
    finally:
        for b in busy:
            b.kill()
            b.wait(timeout=10)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    data = json.loads(proc.stdout)
    print(f'cmm demo with two busy loops: exit 0 in {took:.1f} s; sessions '
          f'{data["session_wall_time_s"]}; {data["waits"]["scripted"]}')
    points = [t['point'] for t in data['targets']]
    assert [t['name'] for t in data['targets']] == [t.name for t in default_plan()]
    nominal = _truth(points, _demo_config())
    calibrated = _truth(points, load_config(out / 'calibrated.yaml'))
    assert [t['before']['status'] for t in data['targets']] == nominal
    assert [t['before']['verdict'] for t in data['targets']] == nominal
    assert [t['after']['verdict'] for t in data['targets']] == calibrated
    assert [t['after']['status'] for t in data['targets']] == calibrated
    assert data['calibration_spheres'] == 125
    assert data['wall_time_s'] > 0 and all(w.startswith('waited ')
                                           for w in data['waits'].values())


def _demo_config():
    """The configuration ``cmm demo`` runs with (no options: the live one)."""
    from conftest import CONFIG

    from cmm_ros.core.model.config_file import load_config
    return load_config(CONFIG)   # what config_from_args(live=True) loads without --config
