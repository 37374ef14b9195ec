"""E0 per ISO 10360-2: the seven positions, the one set of five lengths, 3 repetitions,
and the ISO 14253-1 decision with the gauge's calibration uncertainty."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cmm_ros.cli import main
from cmm_ros.core.calibration.acceptance import AcceptanceError
from cmm_ros.core.calibration.e0 import (
    LINE_NAMES,
    e0_lengths,
    iso_lines,
    length_test_points,
    length_test_uncertainty,
    run_length_test,
)
from cmm_ros.core.calibration.probing_data import virtual_machine
from cmm_ros.core.model.config import Tolerances
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import forward
from cmm_ros.core.simulation.simulator import PICOMETRE, measure_legs

NOMINAL = Geometry()
CENTRE = np.array([0.0, 0.0, 0.4])
SIDE = 0.1
TRUE = virtual_machine(NOMINAL, Tolerances(), 0)


def test_seven_positions_are_the_space_diagonals_and_the_axis_lines_through_the_centre():
    lines = iso_lines()
    assert lines.shape == (7, 2, 3) and len(LINE_NAMES) == 7
    d = lines[:, 1] - lines[:, 0]
    span = np.linalg.norm(d, axis=1)
    np.testing.assert_allclose(span[:4], SIDE * math.sqrt(3), rtol=1e-12)
    # the diagonals join opposite corners, from z_min to z_max
    np.testing.assert_allclose(np.abs(lines[:4] - CENTRE), SIDE / 2, rtol=1e-12)
    assert np.all(lines[:4, 0, 2] < lines[:4, 1, 2])
    assert len({tuple(np.sign(v[:2])) for v in d[:4]}) == 4      # four different diagonals
    # the other three: parallel to x, y, z, through the centre, face centre to face centre
    np.testing.assert_allclose(d[4:] / span[4:, None], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(span[4:], SIDE, rtol=1e-12)
    np.testing.assert_allclose(lines.mean(axis=1), np.broadcast_to(CENTRE, (7, 3)), atol=1e-15)


def test_one_set_of_five_lengths_in_every_position_as_long_as_fits():
    lengths = e0_lengths()
    np.testing.assert_allclose(lengths * 1e3, [10, 32.5, 55, 77.5, 100], rtol=1e-12)
    lines = iso_lines()
    ends, per_line = length_test_points(lines, lengths)
    assert ends.shape == (7, 5, 2, 3) and per_line.shape == (7, 5)
    assert np.all(per_line == lengths)                       # the same set everywhere
    # the reference length is the distance between the two ends, along the position
    np.testing.assert_allclose(np.linalg.norm(ends[:, :, 1] - ends[:, :, 0], axis=2), per_line,
                               rtol=1e-12)
    u = (lines[:, 1] - lines[:, 0]) / np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1)[:, None]
    along = (ends[:, :, 1] - ends[:, :, 0]) / per_line[..., None]
    np.testing.assert_allclose(along, np.broadcast_to(u[:, None], along.shape), atol=1e-12)
    # a step gauge: one first face per position, the longest length centred on the line
    assert np.all(ends[:, :, 0] == ends[:, :1, 0])
    np.testing.assert_allclose(ends[:, -1].mean(axis=1), np.broadcast_to(CENTRE, (7, 3)),
                               atol=1e-15)
    assert np.all(np.abs(ends - CENTRE) <= SIDE / 2 + 1e-15)   # inside the envelope
    # the longest is the side (it spans the axis lines end to end): 57.7 % of the space
    # diagonal, short of ISO's 66 %, which does not fit the axis-parallel positions
    assert lengths.max() / (SIDE * math.sqrt(3)) == pytest.approx(1 / math.sqrt(3))
    with pytest.raises(AcceptanceError, match='fit the axis-parallel'):
        e0_lengths(SIDE, longest=0.66 * SIDE * math.sqrt(3))
    np.testing.assert_allclose(e0_lengths(SIDE, longest=0.05), lengths / 2, rtol=1e-12)
    with pytest.raises(AcceptanceError, match='does not fit'):
        length_test_points(lines[4:], [0.2])


def test_105_measurements_on_the_machine_path_seeded():
    res = run_length_test(NOMINAL, TRUE, np.random.default_rng(5), samples=20)
    assert res.errors.shape == (7, 5, 3) and res.errors.size == 105
    assert res.decisions.shape == (7, 5, 3) and sum(res.counts().values()) == 105
    again = run_length_test(NOMINAL, TRUE, np.random.default_rng(5), samples=20)
    np.testing.assert_array_equal(res.errors, again.errors)
    # the same figures as the readings of the virtual machine through the model: noise
    # and quantisation of every reading, dwell mean, forward kinematics
    ends, lengths = length_test_points(iso_lines(), e0_lengths())
    rng = np.random.default_rng(5)
    for r in range(3):
        legs = measure_legs(np.repeat(ends.reshape(-1, 3), 20, axis=0), TRUE, rng,
                            noise_sigma=1e-9, quantum=PICOMETRE)
        pts = forward(legs.reshape(-1, 20, 3).mean(axis=1), NOMINAL).reshape(ends.shape)
        e0 = np.linalg.norm(pts[:, :, 1] - pts[:, :, 0], axis=2) - lengths
        np.testing.assert_allclose(res.errors[..., r], e0, rtol=0, atol=1e-15)
    # the repetitions differ by the reading noise only
    spread = res.errors.std(axis=2, ddof=1)
    assert 0 < spread.max() < 5e-9


def _decisions_by_hand(errors, mpe, u):
    e, m = np.abs(errors), mpe[..., None]
    return np.where(e <= m - u[..., None], 'pass',
                    np.where(e > m + u[..., None], 'fail', 'undecided'))


def test_decision_is_iso_14253_1_on_constructed_cases():
    """The nominal model on the virtual machine, noise-free: fixed |E0| (0.04-1.2 um);
    the MPE placed so that they fall well inside MPE - U, beyond MPE + U, or between."""
    kw = dict(samples=4, noise_sigma=0.0, mpe_k=1e12, gauge_uncertainty=0.1e-6)
    ref = run_length_test(NOMINAL, TRUE, np.random.default_rng(0), **kw)
    emax = ref.max_abs_error
    u = float(ref.expanded_uncertainty.max())
    assert u == pytest.approx(0.2e-6, rel=1e-3)           # k = 2 x gauge u, repeatability ~0
    cases = {'pass': emax + u + 0.1e-6,      # every |E0| well inside MPE - U
             'undecided': emax + 0.5 * u,    # the largest between MPE - U and MPE
             'fail': emax - u - 0.05e-6}     # the largest beyond MPE + U
    for want, a in cases.items():
        res = run_length_test(NOMINAL, TRUE, np.random.default_rng(0), mpe_a=a, **kw)
        assert res.decision == want, (want, a)
        np.testing.assert_array_equal(res.decisions, _decisions_by_hand(
            res.errors, res.mpe, res.expanded_uncertainty))
        j = int(np.argmax(np.abs(res.errors).max(axis=(0, 2))))  # the length with max |E0|
        assert res.length_decisions[j] == want
    # all of them undecided: MPE exactly at every |E0| (inside +-U of it)
    res = run_length_test(NOMINAL, TRUE, np.random.default_rng(0), mpe_a=0.15e-6, **kw)
    inside = np.abs(np.abs(res.errors) - 0.15e-6) < u
    assert inside.sum() >= 10 and np.all(res.decisions[inside] == 'undecided')
    # no gauge uncertainty: the same errors decide at MPE alone (U ~ 1e-12 m)
    strict = run_length_test(NOMINAL, TRUE, np.random.default_rng(0), mpe_a=emax + 0.5 * u,
                             **{**kw, 'gauge_uncertainty': 0.0})
    assert strict.decision == 'pass'


def test_gauge_u_widens_the_undecided_zone():
    base = length_test_uncertainty(TRUE, samples=100, noise_sigma=1e-9)
    for ug in (0.05e-6, 0.2e-6):
        wide = length_test_uncertainty(TRUE, samples=100, noise_sigma=1e-9, gauge_uncertainty=ug)
        np.testing.assert_allclose(wide, np.sqrt(base ** 2 + (2 * ug) ** 2), rtol=1e-12)
    # the same E0 (same seed) with a growing gauge u: passes turn undecided, never back
    counts = []
    for ug in (0.0, 0.05e-6, 0.1e-6, 0.15e-6, 0.2e-6):
        res = run_length_test(NOMINAL, TRUE, np.random.default_rng(3), samples=10,
                              gauge_uncertainty=ug)
        counts.append(res.counts())
    und = [c['undecided'] for c in counts]
    assert und[0] == 0 and und == sorted(und) and und[-1] > 20
    assert [c['pass'] for c in counts] == sorted((c['pass'] for c in counts), reverse=True)


def test_bad_inputs_are_refused():
    with pytest.raises(AcceptanceError, match='gauge uncertainty'):
        length_test_uncertainty(TRUE, samples=10, noise_sigma=1e-9, gauge_uncertainty=-1e-7)
    with pytest.raises(AcceptanceError, match='gauge uncertainty'):
        run_length_test(TRUE, TRUE, np.random.default_rng(0), gauge_uncertainty=math.nan)
    with pytest.raises(AcceptanceError, match='coverage factor'):
        run_length_test(TRUE, TRUE, np.random.default_rng(0), coverage_factor=0.0)
    with pytest.raises(AcceptanceError, match='repetitions'):
        run_length_test(TRUE, TRUE, np.random.default_rng(0), repetitions=0)
    with pytest.raises(AcceptanceError, match='longest'):
        run_length_test(TRUE, TRUE, np.random.default_rng(0), longest=math.nan)


def test_cli_gauge_u_turns_a_pass_undecided(capsys):
    # nominal, seed 0: max |E0| 1.19 um at 100 mm; MPE 2 um + L/1000 passes it with an
    # exact gauge; a gauge of u = 0.5 um (U = 1 um) leaves it undecided: exit status 1
    assert main(['acceptance-test', '--seed', '0', '--mpe-a', '2', '--samples', '10']) == 0
    out = capsys.readouterr().out
    assert '105 measurements' in out and 'E0 PASS' in out
    assert main(['acceptance-test', '--seed', '0', '--mpe-a', '2', '--samples', '10',
                 '--gauge-u', '0.5']) == 1
    out = capsys.readouterr().out
    assert 'gauge u = 0.5 um: U = 1.0000 um' in out and 'E0 UNDECIDED' in out


@pytest.mark.parametrize('args', [['--gauge-u', '-0.1'], ['--gauge-u', 'nan'],
                                  ['--gauge-u', 'inf'], ['--mpe-k', '0'],
                                  ['--test-k', 'nan'], ['--noise', 'nan']])
def test_cli_bad_numbers_exit_2_with_one_line(capsys, args):
    assert main(['acceptance-test', '--seed', '0', *args]) == 2
    cap = capsys.readouterr()
    assert cap.out == ''
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and args[0] in lines[0] and 'Traceback' not in cap.err
