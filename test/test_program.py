"""Measurement programs: loading, validation (key paths), plan, evaluate."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cmm_ros.core.measure.alignment import PartFrame
from cmm_ros.core.measure.evaluation import evaluate, measure
from cmm_ros.core.measure.planning import Contacts, ideal_contacts, plan
from cmm_ros.core.measure.program import ProgramError, load_program, program_from_dict
from cmm_ros.core.measure.workpiece import Workpiece, load_workpiece

ROOT = Path(__file__).resolve().parents[1]
TEST_PART = ROOT / 'config' / 'programs' / 'test_part.yaml'
TEST_PART_WP = ROOT / 'config' / 'workpieces' / 'test_part.yaml'
SPHERE = ROOT / 'config' / 'programs' / 'reference_sphere.yaml'
R = 0.25e-3


def _doc() -> dict[str, Any]:
    return {'program': {'name': 'demo', 'features': [
        {'name': 'ball', 'kind': 'sphere', 'points': 9,
         'nominal': {'centre': [0.0, 0.0, 0.40], 'radius': 0.004}},
        {'name': 'top', 'kind': 'plane', 'points': 9,
         'nominal': {'point': [0.0, 0.02, 0.41], 'normal': [0, 0, -1], 'size': [0.01, 0.01]}},
        {'name': 'bore', 'kind': 'cylinder', 'points': 12,
         'nominal': {'point': [0.02, 0.0, 0.40], 'axis': [0, 0, 1], 'radius': 0.003,
                     'length': 0.004, 'inner': True}}],
        'characteristics': [
            {'name': 'ball_d', 'kind': 'diameter', 'of': 'ball', 'tolerance': [-2e-6, 2e-6]},
            {'name': 'ball_to_top', 'kind': 'distance', 'between': ['ball', 'top']},
            {'name': 'bore_d', 'kind': 'diameter', 'of': 'bore'},
            {'name': 'flat', 'kind': 'flatness', 'of': 'top'}]}}


def test_shipped_programs_load() -> None:
    prog = load_program(TEST_PART)
    assert prog.name == 'test_part'
    assert [f.name for f in prog.features] == ['top', 'step', 'bore', 'boss', 'ball']
    assert prog.n_points == 51
    kinds = {c.kind for c in prog.characteristics}
    assert {'diameter', 'flatness', 'step', 'distance', 'perpendicularity'} <= kinds
    wp = load_workpiece(TEST_PART_WP)
    for f in prog.features:  # the program measures the shipped part's features
        assert wp.feature(f.name).kind == f.kind
    ref = load_program(SPHERE)
    assert ref.features[0].points == 25


def _edit(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    doc = copy.deepcopy(_doc())
    node: Any = doc
    for key in path[:-1]:
        node = node[key]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


_DELETE = object()


@pytest.mark.parametrize('path, value, match', [
    (('program', 'colour'), 'red', r'program\.colour: unknown key'),
    (('program', 'features', 0, 'colour'), 1, r'program\.features\[0\]\.colour: unknown key'),
    (('program', 'features', 1, 'points'), 2,
     r'program\.features\[1\]\.points: a plane needs at least 3 points, got 2'),
    (('program', 'features', 2, 'points'), 4.5, r'program\.features\[2\]\.points: must be an '
                                                r'integer'),
    (('program', 'features', 0, 'kind'), 'torus', r'program\.features\[0\]\.kind: must be one'),
    (('program', 'features', 0, 'nominal', 'radius'), -1.0,
     r'program\.features\[0\]\.nominal\.radius'),
    (('program', 'features', 1, 'name'), 'ball', r'program\.features\[1\]\.name: duplicate'),
    (('program', 'characteristics', 0, 'of'), 'knob',
     r"program\.characteristics\[0\]\.of: no feature named 'knob'"),
    (('program', 'characteristics', 1, 'between'), ['ball', 'lid'],
     r"program\.characteristics\[1\]\.between\[1\]: no feature named 'lid'"),
    (('program', 'characteristics', 1, 'between'), ['ball'],
     r'program\.characteristics\[1\]\.between: a distance needs a list of two'),
    (('program', 'characteristics', 2, 'of'), 'top',
     r"program\.characteristics\[2\]\.of: a diameter needs a sphere, cylinder, circle, 'top' "
     r'is a plane'),
    (('program', 'characteristics', 3, 'of'), 'ball',
     r'program\.characteristics\[3\]\.of: flatness applies to a plane'),
    (('program', 'characteristics', 0, 'tolerance'), [1e-6, -1e-6],
     r'program\.characteristics\[0\]\.tolerance: need finite lower < upper'),
    (('program', 'characteristics', 0, 'tolerance'), [1e-6, 2e-6],
     r'program\.characteristics\[0\]\.tolerance: the limits of the deviation'),
    (('program', 'characteristics', 3, 'tolerance'), [-1e-6, 1e-6],
     r'program\.characteristics\[3\]\.tolerance: a flatness tolerance is \[0, t\]'),
    (('program', 'characteristics', 1, 'between'), ['ball', 'bore'],
     r'program\.characteristics\[1\]\.between\[1\]: a distance is between centres'),
    (('program', 'alignment'), {'kind': '321', 'plane': 'ball', 'line': 'bore', 'point': 'ball'},
     r"program\.alignment\.plane: needs a plane, 'ball' is a sphere"),
    (('program', 'alignment'), {'kind': 'magic'}, r'program\.alignment\.kind: must be one of'),
    (('program', 'characteristics'), [], r'program\.characteristics: must be a non-empty'),
    (('program', 'name'), _DELETE, r'program\.name: must be a name'),
])
def test_validation_names_the_key_path(path: tuple[Any, ...], value: Any, match: str) -> None:
    with pytest.raises(ProgramError, match=match):
        program_from_dict(_edit(path, value))


@pytest.mark.parametrize(('text', 'match'), [
    (None, 'cannot read program'),                  # no file
    ('program: [unclosed\n', 'not valid YAML'),
    ('prog: {}\n', r'\.prog: unknown key'),
])
def test_bad_files(tmp_path: Path, text: str | None, match: str) -> None:
    bad = tmp_path / 'bad.yaml'
    if text is not None:
        bad.write_text(text)
    with pytest.raises(ProgramError, match=match):
        load_program(bad)


def test_plan_points_lie_on_the_nominal_surfaces() -> None:
    prog = program_from_dict(_doc())
    wp = prog.nominal_workpiece()
    plans = plan(prog)
    assert [p.name for p in plans] == ['ball', 'top', 'bore']
    for p, spec in zip(plans, prog.features, strict=True):
        assert p.points.shape == (spec.points, 3) == p.normals.shape
        np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1.0, atol=1e-12)
        assert np.abs(wp.feature(p.name).distance(p.points)).max() < 1e-12
        assert (p.normals[:, 2] <= 1e-12).all()  # probeable from the platform side
    # a part frame moves the plan rigidly
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    frame = PartFrame(rot, np.array([0.001, -0.002, 0.003]))
    moved = plan(prog, frame)
    for a, b in zip(plans, moved, strict=True):
        np.testing.assert_allclose(b.points, a.points @ rot.T + frame.origin, atol=1e-15)
        np.testing.assert_allclose(b.normals, a.normals @ rot.T, atol=1e-15)


def test_evaluate_nominal_contacts_gives_zero_deviation() -> None:
    prog = program_from_dict(_doc())
    res = evaluate(prog, ideal_contacts(prog.nominal_workpiece(), prog, R))
    by = {r.name: r for r in res}
    assert by['ball_d'].nominal == pytest.approx(0.008, abs=1e-15)
    assert by['ball_to_top'].nominal == pytest.approx(0.010, abs=1e-14)
    assert by['bore_d'].nominal == pytest.approx(0.006, abs=1e-15)
    for r in res:
        assert abs(r.deviation) < 1e-12, r
        assert r.unit == 'm' and r.note == ''


def _true_workpiece(dr_ball: float, dz_top: float, dr_bore: float) -> Workpiece:
    doc = _doc()['program']
    feats = []
    for f in doc['features']:
        d = {'name': f['name'], 'kind': f['kind'], **f['nominal']}
        if f['name'] == 'ball':
            d['radius'] += dr_ball
        if f['name'] == 'top':
            d['point'] = [d['point'][0], d['point'][1], d['point'][2] + dz_top]
        if f['name'] == 'bore':
            d['radius'] += dr_bore
        feats.append(d)
    return Workpiece.from_dict({'workpiece': {'name': 'true', 'features': feats}})


def test_evaluate_sees_the_workpiece() -> None:
    """Points of a part that differs from nominal give the differences, with the tip
    compensation of the fits (each point 0.25 mm off the surface)."""
    prog = program_from_dict(_doc())
    wp = _true_workpiece(1e-6, -3e-6, -0.5e-6)
    by = {r.name: r for r in evaluate(prog, ideal_contacts(wp, prog, R))}
    assert by['ball_d'].deviation == pytest.approx(2e-6, abs=1e-12)
    assert by['ball_to_top'].deviation == pytest.approx(-3e-6, abs=1e-12)
    assert by['bore_d'].deviation == pytest.approx(-1e-6, abs=1e-12)
    assert by['flat'].value < 1e-12


def test_points_not_found_are_counted_and_the_feature_refused_below_its_minimum() -> None:
    prog = program_from_dict(_doc())
    con = dict(ideal_contacts(prog.nominal_workpiece(), prog, R))
    c = con['ball'].centres.copy()
    c[[1, 4]] = np.nan
    con['ball'] = Contacts(c, con['ball'].directions, R)
    m = measure(prog, con)
    by = {r.name: r for r in m.results}
    assert m.not_found == 2
    assert m.fits['ball'].n_found == 7
    assert abs(by['ball_d'].deviation) < 1e-12          # fitted from the 7 that touched
    assert '2 of 9 points not found' in by['ball_d'].note
    c = con['top'].centres.copy()
    c[2:] = np.nan                                     # 2 of 9 left, a plane needs 3
    con['top'] = Contacts(c, con['top'].directions, R)
    m = measure(prog, con)
    by = {r.name: r for r in m.results}
    assert m.not_found == 9
    assert math.isnan(by['flat'].value) and math.isnan(by['ball_to_top'].value)
    assert 'refused: 2 of 9 points touched, a plane needs 3' in by['flat'].note
    assert abs(by['bore_d'].deviation) < 1e-12         # the program went on


def test_evaluate_refuses_missing_or_unknown_contacts() -> None:
    prog = program_from_dict(_doc())
    con = dict(ideal_contacts(prog.nominal_workpiece(), prog, R))
    extra = {**con, 'lid': con['ball']}
    with pytest.raises(ProgramError, match="contacts for 'lid'"):
        evaluate(prog, extra)
    del con['bore']
    with pytest.raises(ProgramError, match="no contacts for feature 'bore'"):
        evaluate(prog, con)
    with pytest.raises(ValueError, match='3 centres for 2 directions'):
        Contacts(np.zeros((3, 3)), np.zeros((2, 3)), R)


def test_shipped_program_on_its_nominal_part() -> None:
    prog = load_program(TEST_PART)
    res = {r.name: r for r in evaluate(prog, ideal_contacts(prog.nominal_workpiece(), prog,
                                                            R))}
    assert res['step_height'].nominal == pytest.approx(0.005, abs=1e-14)
    assert res['ball_to_step'].nominal == pytest.approx(0.005, abs=1e-14)
    assert res['boss_d'].nominal == pytest.approx(0.008, abs=1e-14)
    assert res['bore_perpendicularity'].unit == 'rad'
    assert all(abs(r.deviation) < 1e-11 for r in res.values())


def test_321_alignment_follows_the_part() -> None:
    """A part placed rotated and shifted: the measured 3-2-1 frame is the nominal one moved
    by the placement (primary: the top plane; secondary: a side face's points as a line in
    it; tertiary: a front face's points)."""
    doc = {'program': {'name': 'aligned', 'alignment': {
        'kind': '321', 'plane': 'top', 'line': 'side', 'point': 'front'}, 'features': [
        {'name': 'top', 'kind': 'plane', 'points': 9,
         'nominal': {'point': [0.0, 0.0, 0.40], 'normal': [0, 0, -1], 'size': [0.02, 0.02]}},
        {'name': 'side', 'kind': 'plane', 'points': 6,
         'nominal': {'point': [-0.015, 0.0, 0.405], 'normal': [-1, 0, 0],
                     'size': [0.02, 0.006]}},
        {'name': 'front', 'kind': 'plane', 'points': 6,
         'nominal': {'point': [0.0, -0.015, 0.405], 'normal': [0, -1, 0],
                     'size': [0.02, 0.006]}}],
        'characteristics': [{'name': 'f', 'kind': 'flatness', 'of': 'top'}]}}
    prog = program_from_dict(doc)
    nominal = measure(prog, ideal_contacts(prog.nominal_workpiece(), prog, R)).part_frame
    c, s = math.cos(0.01), math.sin(0.01)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = np.array([0.002, -0.001, 0.0005])
    placed = prog.nominal_workpiece().placed(rot, shift)
    moved = measure(prog, ideal_contacts(placed, prog, R)).part_frame
    assert nominal is not None and moved is not None
    np.testing.assert_allclose(moved.rotation, rot @ nominal.rotation, atol=1e-12)
    np.testing.assert_allclose(moved.origin, rot @ nominal.origin + shift, atol=1e-12)
