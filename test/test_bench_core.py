"""``cmm bench`` runs with tiny sizes and prints the ratio lines (timing never asserted)."""

import json

from cmm_ros.benchmarks import discover_suites
from cmm_ros.cli import main


def test_core_suite_is_discovered():
    suites = discover_suites()
    assert 'core' in suites and callable(suites['core'].run)


def test_bench_prints_ratio_lines(capsys):
    assert main(['bench', '--samples', '2000', '--trials', '2000', '--baseline', '60',
                 '--repeats', '1']) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = [ln.split()[0] for ln in lines]
    assert names[:3] == ['forward_kinematics', 'forward_kinematics+covariance', 'monte_carlo']
    # the node's paths, diagonal and full Lambda, batched and per message
    assert [ln[:42].strip() for ln in lines[3:]] == [
        'node batch solve_into, diagonal Lambda', 'node per-message solve_one, diagonal',
        'node batch solve_into, full Lambda', 'node per-message solve_one, full']
    assert all('ratio' in ln and 'baseline' in ln for ln in lines)


def test_bench_json(capsys):
    assert main(['bench', '--samples', '500', '--trials', '500', '--baseline', '60',
                 '--repeats', '1', '--json']) == 0
    d = json.loads(capsys.readouterr().out)
    for key in ('forward_kinematics', 'forward_kinematics+covariance', 'monte_carlo'):
        assert d[key]['ratio'] > 0 and d[key]['baseline_per_s'] > 0
