"""Bad samples, bad targets and bad configuration: refused, counted, named; nothing else lost.

Every bad ``joint_states`` sample / ``target/request`` is followed by a good one: the
bad one must produce no output and one more ``rejected.<reason>`` on ``/diagnostics``;
the good one must come out (the node keeps going). Configuration: every geometry and
tolerance parameter refused at start (in-process and by the executables, exit 2, one
line naming it), refused as a live change, and malformed parameter files.
"""

from __future__ import annotations

import math
import subprocess
import time

import numpy as np
import pytest
from _faults import (
    Harness,
    diag_values,
    exe,
    listen,
    matched_publisher,
    node_proc,
    ros_env,
    stamp_ns,
    statuses,
)
from conftest import CONFIG, wait_for

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cmm_ros.core.model.config import CmmConfig  # noqa: E402
from cmm_ros.core.model.geometry import preset  # noqa: E402
from cmm_ros.core.model.kinematics import inverse  # noqa: E402
from cmm_ros.nodes.kinematics_node import KinematicsNode  # noqa: E402
from cmm_ros.nodes.params import ParameterError, shared_specs  # noqa: E402
from cmm_ros.nodes.workspace_guard_node import WorkspaceGuardNode  # noqa: E402

pytestmark = pytest.mark.ros

GOOD_POINT = np.array([0.012, -0.021, 0.41])
GOOD_LEGS = inverse(GOOD_POINT, CmmConfig().geometry)


class _Rig:
    """One node + probe on an executor (a :class:`Harness`), shared by the parametrised
    cases of a module; the probe listens to /diagnostics."""

    def __init__(self, h: Harness, node):
        self.node, self.h = node, h
        self.diags = h.listen(DiagnosticArray, '/diagnostics', 100)

    def spin(self) -> None:
        self.h.spin()

    def diag_reports(self, reason: str, count: int) -> bool:
        for st in statuses(self.diags, self.node.get_fully_qualified_name()):
            if diag_values(st).get(f'rejected.{reason}') == str(count):
                return True
        return False

    def assert_counted_on_diagnostics(self, reason: str) -> None:
        count = self.node.diagnostics.rejected[reason]
        self.node.diagnostics.publish()
        wait_for(lambda: self.diag_reports(reason, count), 5.0, self.spin,
                 f'/diagnostics with rejected.{reason} = {count}')


@pytest.fixture(scope='module')
def module_context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _kinematics_rig(make, ctx, *overrides: Parameter) -> _Rig:
    """A kinematics node; the probe listens to probe/point (``rig.points``) and publishes
    joint_states (``rig.pub``, returned once the node's subscription is matched)."""
    node = KinematicsNode(context=ctx, parameter_overrides=list(overrides))
    rig = _Rig(make(node), node)
    rig.points = rig.h.listen(PointStamped, 'probe/point')
    rig.pub = rig.h.publisher(JointState, 'joint_states', 1000)
    return rig


@pytest.fixture(scope='module')
def kin(module_context):
    # l_min lowered so that equal legs of 0.2 m are in range but have no real solution
    rig = _kinematics_rig(lambda node: Harness(module_context, node), module_context,
                          Parameter('geometry.l_min', value=0.1))
    rig.clock = [time.time_ns()]
    yield rig
    rig.h.close()


def _next_stamp(rig) -> int:
    rig.clock[0] += 1_000_000
    return rig.clock[0]


def _js(stamp: int, positions, names=('leg_1', 'leg_2', 'leg_3'), velocity=(0.0, 0.0, 0.0)):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    m.name = list(names)
    m.position = [float(v) for v in positions]
    m.velocity = [float(v) for v in velocity]
    return m


NAN, INF = math.nan, math.inf
# (case id, positions, names, stamp offset from the next stamp (ns), reason)
SAMPLES = [
    ('nan', [NAN, 0.4, 0.4], None, 0, 'non_finite'),
    ('plus_inf', [0.4, INF, 0.4], None, 0, 'non_finite'),
    ('minus_inf', [0.4, 0.4, -INF], None, 0, 'non_finite'),
    ('negative', [-0.4, 0.4, 0.4], None, 0, 'out_of_range'),
    ('above_l_max', [0.6, 0.6, 0.6], None, 0, 'out_of_range'),
    ('below_l_min', [0.05, 0.45, 0.45], None, 0, 'out_of_range'),
    ('huge', [1e300, 1e300, 1e300], None, 0, 'out_of_range'),
    ('no_real_solution', [0.2, 0.2, 0.2], None, 0, 'inconsistent'),
    ('two_positions', [0.4, 0.4], None, 0, 'wrong_length'),
    ('four_positions', [0.4, 0.4, 0.4, 0.4], None, 0, 'wrong_length'),
    ('no_positions', [], None, 0, 'wrong_length'),
    ('foreign_names', None, ['a', 'b', 'c'], 0, 'wrong_names'),
    ('duplicate_name', None, ['leg_1', 'leg_1', 'leg_2'], 0, 'wrong_names'),
    ('two_names', None, ['leg_1', 'leg_2'], 0, 'wrong_names'),
    ('no_names', None, [], 0, 'wrong_names'),
    ('stamp_backwards', None, None, -10_000_000, 'stamp_backwards'),
]


@pytest.mark.parametrize('case, positions, names, dt, reason', SAMPLES,
                         ids=[c[0] for c in SAMPLES])
def test_bad_joint_state_refused_counted_and_node_keeps_going(kin, case, positions, names, dt,
                                                              reason) -> None:
    node = kin.node
    before = dict(node.diagnostics.rejected)
    n_out = len(kin.points)
    # a good sample first, so that "backwards" is relative to an accepted stamp
    good0 = _next_stamp(kin)
    kin.pub.publish(_js(good0, GOOD_LEGS))
    bad_stamp = _next_stamp(kin) + dt
    bad = _js(bad_stamp, GOOD_LEGS if positions is None else positions,
              names=('leg_1', 'leg_2', 'leg_3') if names is None else names)
    kin.pub.publish(bad)
    good = _next_stamp(kin)
    kin.pub.publish(_js(good, GOOD_LEGS))
    wait_for(lambda: len(kin.points) >= n_out + 2, 5.0, kin.spin, 'the two good samples')
    kin.spin()
    after = dict(node.diagnostics.rejected)
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    assert {k: v for k, v in delta.items() if v} == {reason: 1}, case
    new = kin.points[n_out:]
    assert [stamp_ns(p) for p in new] == [good0, good], 'no output for the refused sample'
    got = np.array([new[-1].point.x, new[-1].point.y, new[-1].point.z])
    np.testing.assert_allclose(got, GOOD_POINT, atol=1e-9, rtol=0)
    assert reason in node.diagnostics.last_error
    kin.assert_counted_on_diagnostics(reason)


@pytest.mark.parametrize('case, names, positions, velocity', [
    ('permuted_names', ['leg_3', 'leg_1', 'leg_2'], [GOOD_LEGS[2], GOOD_LEGS[0], GOOD_LEGS[1]],
     [0.0, 0.0, 0.0]),
    ('velocity_not_used', ['leg_1', 'leg_2', 'leg_3'], list(GOOD_LEGS), []),
    ('equal_stamp', ['leg_1', 'leg_2', 'leg_3'], list(GOOD_LEGS), [0.0, 0.0, 0.0]),
])
def test_tolerated_variants_are_measured(kin, case, names, positions, velocity) -> None:
    """Documented as accepted (docs/nodes.md): name permutations, velocity ignored, t equal."""
    before = sum(kin.node.diagnostics.rejected.values())
    n_out = len(kin.points)
    stamp = _next_stamp(kin)
    if case == 'equal_stamp':
        kin.pub.publish(_js(stamp, GOOD_LEGS))
    kin.pub.publish(_js(stamp, positions, names=names, velocity=velocity))
    want = n_out + (2 if case == 'equal_stamp' else 1)
    wait_for(lambda: len(kin.points) >= want, 5.0, kin.spin, 'output')
    assert sum(kin.node.diagnostics.rejected.values()) == before
    p = kin.points[-1]
    np.testing.assert_allclose([p.point.x, p.point.y, p.point.z], GOOD_POINT, atol=1e-9)
    assert stamp_ns(p) == stamp


def test_stale_sample_is_refused(ros_context, harness) -> None:
    # the check is off by default (bag replays without /clock); a live machine turns it on
    rig = _kinematics_rig(harness, ros_context, Parameter('max_sample_age', value=1.0))
    node, points, pub = rig.node, rig.points, rig.pub
    stale = time.time_ns() - 3600 * 10**9
    pub.publish(_js(stale, GOOD_LEGS))
    wait_for(lambda: points or node.diagnostics.rejected, 5.0, rig.spin, 'sample processed')
    assert not points, f'stale sample (stamp 1 h old) published: {stamp_ns(points[0])}'
    assert dict(node.diagnostics.rejected) == {'stale': 1}
    fresh = time.time_ns()
    pub.publish(_js(fresh, GOOD_LEGS))                 # the node keeps going
    wait_for(lambda: points, 5.0, rig.spin, 'the fresh sample measured')
    assert [stamp_ns(p) for p in points] == [fresh]
    rig.assert_counted_on_diagnostics('stale')


def test_stale_check_off_by_default_for_replays(ros_context, harness) -> None:
    """Default max_sample_age 0: old stamps (a bag replayed without /clock) are measured."""
    rig = _kinematics_rig(harness, ros_context)
    old = time.time_ns() - 3600 * 10**9
    rig.pub.publish(_js(old, GOOD_LEGS))
    wait_for(lambda: rig.points, 5.0, rig.spin, 'measured')
    assert stamp_ns(rig.points[0]) == old and not rig.node.diagnostics.rejected


# ---------------------------------------------------------------- target/request


@pytest.fixture(scope='module')
def guard(module_context):
    node = WorkspaceGuardNode(context=module_context)
    rig = _Rig(Harness(module_context, node), node)
    rig.accepted = rig.h.listen(PointStamped, 'target/accepted')
    rig.rejected = rig.h.listen(DiagnosticStatus, 'target/rejected')
    rig.pub = rig.h.publisher(PointStamped, 'target/request', 100)
    yield rig
    rig.h.close()


def _target(xyz, frame='cmm_frame') -> PointStamped:
    m = PointStamped()
    m.header.frame_id = frame
    m.point.x, m.point.y, m.point.z = (float(v) for v in xyz)
    return m


TARGETS = [
    ('frame_map', (0.0, 0.01, 0.4), 'map', 'wrong_frame'),
    ('frame_empty', (0.0, 0.01, 0.4), '', 'wrong_frame'),
    ('nan_x', (NAN, 0.0, 0.4), 'cmm_frame', 'invalid'),
    ('inf_z', (0.0, 0.0, INF), 'cmm_frame', 'invalid'),
    ('minus_inf_y', (0.0, -INF, 0.4), 'cmm_frame', 'invalid'),
    ('nan_wrong_frame', (NAN, 0.0, 0.4), 'map', 'invalid'),
    ('z_too_high', (0.0, 0.0, 0.6), 'cmm_frame', 'unreachable'),
    ('z_negative', (0.0, 0.0, -0.4), 'cmm_frame', 'unreachable'),
    ('z_zero', (0.0, 0.0, 0.0), 'cmm_frame', 'unreachable'),
    ('outside_triangle', (0.5, 0.0, 0.4), 'cmm_frame', 'outside_frame'),
    ('huge', (1e300, -1e300, 1e300), 'cmm_frame', 'outside_frame'),
    ('corner_sigma', (0.05, 0.05, 0.45), 'cmm_frame', 'sigma_too_high'),
]


@pytest.mark.parametrize('case, xyz, frame, reason', TARGETS, ids=[t[0] for t in TARGETS])
def test_bad_target_refused_with_reason_and_guard_keeps_going(guard, case, xyz, frame,
                                                              reason) -> None:
    n_acc, n_rej = len(guard.accepted), len(guard.rejected)
    guard.pub.publish(_target(xyz, frame))
    guard.pub.publish(_target((0.0, 0.01, 0.4)))
    wait_for(lambda: len(guard.accepted) > n_acc and len(guard.rejected) > n_rej, 5.0,
             guard.spin, 'both verdicts')
    guard.spin()
    assert len(guard.accepted) == n_acc + 1 and len(guard.rejected) == n_rej + 1
    assert guard.accepted[-1].point.y == 0.01       # the good one, not the bad one
    verdict = guard.rejected[-1]
    assert verdict.message == reason and verdict.name == 'workspace_guard'
    vals = diag_values(verdict)
    if reason == 'unreachable' and math.isfinite(xyz[2]) and xyz[2] > 0:
        assert float(vals['leg_1']) > float(vals['l_max'])
    if reason == 'sigma_too_high':
        assert float(vals['sigma_principal']) > float(vals['sigma_max'])
    if reason == 'wrong_frame':
        assert vals['frame_id'] == frame
    guard.assert_counted_on_diagnostics(reason)


def test_oversized_frame_id_is_refused_and_never_echoed_whole(guard) -> None:
    """A 1 MB frame_id: refused as wrong_frame; the verdict, the node's last_error on
    /diagnostics and the log line carry at most a bounded cut of it (it was echoed whole:
    a 10 MB frame_id gave 150 MB of log and a 120 MB bag in 16 s)."""
    from cmm_ros.nodes.diagnostics import MAX_VALUE
    big = 'x' * 1_000_000
    n_rej = len(guard.rejected)
    guard.pub.publish(_target((0.0, 0.01, 0.4), big))
    wait_for(lambda: len(guard.rejected) > n_rej, 10.0, guard.spin, 'the verdict')
    verdict = guard.rejected[-1]
    assert verdict.message == 'wrong_frame'
    vals = diag_values(verdict)
    assert vals['frame_id'].endswith('... (1000000 characters)')
    assert max(len(v) for v in vals.values()) <= MAX_VALUE + 40
    last = guard.node.diagnostics.last_error
    assert 'wrong_frame' in last and len(last) <= MAX_VALUE + 40
    guard.node.diagnostics.publish()
    wait_for(lambda: any(max(len(kv.value) for kv in st.values) <= MAX_VALUE + 40
                         for st in statuses(guard.diags, guard.node.get_fully_qualified_name())),
             5.0, guard.spin, 'a bounded status')


# ---------------------------------------------------------------- the real executables


@pytest.mark.multiprocess
def test_executables_refuse_bad_input_and_keep_going(probe, tmp_path) -> None:
    node, spin = probe
    diags = listen(node, DiagnosticArray, '/diagnostics', 100)
    # own namespace: the module's in-process nodes (not spun here) must not count as peers
    points = listen(node, PointStamped, '/exe/probe/point', 100)
    accepted = listen(node, PointStamped, '/exe/target/accepted', 100)
    rejected = listen(node, DiagnosticStatus, '/exe/target/rejected', 100)
    kin = node_proc('kinematics_node', tmp_path, '-r', '__ns:=/exe')
    grd = node_proc('workspace_guard_node', tmp_path, '-r', '__ns:=/exe')
    try:
        js = matched_publisher(node, JointState, '/exe/joint_states', 100, spin, timeout=30.0)
        req = matched_publisher(node, PointStamped, '/exe/target/request', 100, spin,
                                timeout=30.0)
        wait_for(lambda: points.matched() and accepted.matched() and rejected.matched(), 30.0,
                 spin, 'our readers matched by both processes')
        # warm-up: our reader can be matched before the node's writer matched it (what the
        # node sends before that is lost), so the warm-up ends on answers
        warm0 = time.time_ns()
        warm = [warm0]

        def answered() -> bool:
            warm[0] += 1
            js.publish(_js(warm[0], GOOD_LEGS))
            req.publish(_target((0.0, 0.01, 0.4)))
            return bool(points) and bool(accepted)
        wait_for(answered, 30.0, spin, 'first answers from both processes')
        # warm-up messages sent before the writers matched are lost (volatile QoS); once the
        # answer to a final marker arrives, every earlier matched message has been answered
        # (RELIABLE, in order), so nothing of the warm-up can leak into the counts below
        marker = warm[0] + 1000
        js.publish(_js(marker, GOOD_LEGS))
        req.publish(_target((0.0, 0.0125, 0.4)))
        wait_for(lambda: any(stamp_ns(p) == marker for p in points)
                 and any(a.point.y == 0.0125 for a in accepted), 10.0, spin,
                 'answers to the warm-up marker')
        points.clear()
        accepted.clear()
        t = time.time_ns() + 10**9
        bad = [_js(t + 11, [NAN, 0.4, 0.4]), _js(t + 12, [0.7, 0.4, 0.4]),
               _js(t + 13, GOOD_LEGS, names=['x', 'y', 'z']), _js(t + 14, [0.4, 0.4])]
        js.publish(_js(t + 10, GOOD_LEGS))
        for m in bad:
            js.publish(m)
        js.publish(_js(t + 5, GOOD_LEGS))        # backwards vs t + 10
        js.publish(_js(t + 20, GOOD_LEGS))
        for xyz, frame in [((NAN, 0, 0.4), 'cmm_frame'), ((0, 0, 0.4), 'map'),
                           ((0, 0, 0.7), 'cmm_frame'), ((0.0, 0.01, 0.4), 'cmm_frame')]:
            req.publish(_target(xyz, frame))

        def kin_reported() -> bool:
            last = statuses(diags, '/exe/kinematics_node')
            return bool(last) and diag_values(last[-1]).get('rejected_total') == '5'
        def done() -> bool:
            grd_st = statuses(diags, '/exe/workspace_guard_node')
            return (len(points) >= 2 and len(rejected) >= 3 and bool(accepted)
                    and kin_reported() and bool(grd_st)
                    and diag_values(grd_st[-1]).get('rejected_total') == '3')
        try:
            wait_for(done, 15.0, spin, 'verdicts and diagnostics')
        except AssertionError as exc:
            seen = [(s.name, diag_values(s).get('rejected_total'))
                    for a in diags[-4:] for s in a.status]
            raise AssertionError(f'{exc}: {len(points)} points, {len(rejected)} rejected, '
                                 f'{len(accepted)} accepted, statuses {seen}') from None
        assert kin.alive() and grd.alive()
    finally:
        kin_rc, grd_rc = kin.stop(), grd.stop()
    assert [stamp_ns(p) for p in points] == [t + 10, t + 20]
    kv = diag_values(statuses(diags, '/exe/kinematics_node')[-1])
    assert {k: kv[k] for k in kv if k.startswith('rejected.')} == {
        'rejected.non_finite': '1', 'rejected.out_of_range': '1', 'rejected.wrong_names': '1',
        'rejected.wrong_length': '1', 'rejected.stamp_backwards': '1'}
    assert [r.message for r in rejected] == ['invalid', 'wrong_frame', 'unreachable']
    assert len(accepted) == 1 and accepted[0].point.y == 0.01
    assert kin_rc == 0 and grd_rc == 0, (kin.output(), grd.output())




# ---------------------------------------------------------------- configuration

def _invalid_values() -> list[tuple[str, object, str]]:
    """(parameter, invalid value, what) for every geometry.* and tolerance.* parameter."""
    out: list[tuple[str, object, str]] = []
    for spec in shared_specs(preset('design')):
        if spec.choices:
            out.append((spec.name, 'bogus', 'choice'))
            continue
        d = spec.default
        if spec.name == 'tolerance.covariance':  # 15 x 15, row-major (unset by default)
            eye = list(np.eye(15).reshape(-1) * 1e-12)
            asym = list(eye)
            asym[1] = 0.5e-12
            not_psd = list(eye)
            not_psd[1] = not_psd[15] = 2e-12
            nan = list(eye)
            nan[7] = math.nan
            out.append((spec.name, eye[:224], 'wrong count'))
            out.append((spec.name, asym, 'asymmetric'))
            out.append((spec.name, not_psd, 'not positive semi-definite'))
            out.append((spec.name, nan, 'NaN element'))
            # finite, symmetric, PSD, but claims a perfect machine: disarmed the guard
            out.append((spec.name, [0.0] * 225, 'zero: implausibly small'))
            continue
        if isinstance(d, bool):   # not 'yes': rcl's -p parser reads that as true (YAML 1.1)
            out.append((spec.name, 'maybe', 'string for a bool'))
            continue
        if isinstance(d, list) and spec.name.startswith('tolerance.'):
            out.append((spec.name, [d[0], 0.0, d[2]], 'zero tolerance'))
        if isinstance(d, list):
            out.append((spec.name, [d[0], spec.high * 10 + 1, d[2]], 'element above range'))
            out.append((spec.name, [d[0], d[1], math.nan], 'NaN element'))
            out.append((spec.name, [float(v) for v in d[:2]], 'two values'))
        else:
            out.append((spec.name, float(spec.low) - 1.0, 'below range'))
            out.append((spec.name, math.nan, 'NaN'))
            out.append((spec.name, 'x', 'string for a double'))  # integers are accepted
    # cross-field checks of the core
    out.append(('geometry.l_min', 0.6, 'l_min >= l_max'))
    out.append(('geometry.frame_angle', [0.0, 0.0, 0.0], 'collinear joints'))
    return out


INVALID = _invalid_values()
NAMES = sorted({n for n, _, _ in INVALID})


def test_every_shared_parameter_has_invalid_cases() -> None:
    assert {s.name for s in shared_specs(preset('design'))} == set(NAMES)
    assert len(NAMES) == 16


@pytest.mark.parametrize('name, value, what', INVALID,
                         ids=[f'{n}-{w.replace(" ", "_")}' for n, _, w in INVALID])
def test_invalid_parameter_refused_at_start_and_live(ros_context, name, value, what) -> None:
    match = 'collinear' if what == 'collinear joints' else name.replace('.', r'\.')
    with pytest.raises(ParameterError, match=match):
        KinematicsNode(context=ros_context, parameter_overrides=[Parameter(name, value=value)])
    # live changes allowed, so that the value checks are reached (locked by default)
    node = WorkspaceGuardNode(context=ros_context,
                              parameter_overrides=[Parameter('allow_live_changes', value=True)])
    try:
        before = _value(node, name)
        res = node.set_parameters([Parameter(name, value=value)])[0]
        assert not res.successful
        if what in ('string for a double', 'string for a bool'):
            # refused by rclpy's static typing before our callback runs; the result is the
            # one for this parameter, but rclpy's reason does not repeat its name
            assert 'Wrong parameter type' in res.reason and 'STRING' in res.reason
        else:
            assert name in res.reason or (what == 'collinear joints'
                                          and 'collinear' in res.reason)
        after = _value(node, name)
        assert list(np.atleast_1d(after)) == list(np.atleast_1d(before))
        assert node.guard.decide([0.0, 0.01, 0.4]).accepted     # still the old geometry
    finally:
        node.destroy_node()


def _value(node, name: str) -> object:
    """A parameter's value; None for a declared but unset one (tolerance.covariance)."""
    from rclpy.exceptions import ParameterUninitializedException
    try:
        return node.get_parameter(name).value
    except ParameterUninitializedException:
        return None


def _ros_value(v: object) -> str:
    if isinstance(v, list):
        return '[' + ', '.join(repr(float(x)) if isinstance(x, float) else str(x)
                               for x in v) + ']'
    return 'nan' if isinstance(v, float) and math.isnan(v) else repr(v)


EXES = ('kinematics_node', 'workspace_guard_node', 'interferometer_node')


@pytest.mark.multiprocess
def test_executables_exit_2_naming_each_invalid_parameter(tmp_path) -> None:
    """One invalid value per parameter (15), each given to one of the three executables."""
    cases = []
    for i, name in enumerate(NAMES):
        value, what = next((v, w) for n, v, w in INVALID if n == name and 'NaN' not in w)
        cases.append((EXES[i % 3], name, value, what))
    procs = []
    for exe_name, name, value, _ in cases:
        argv = [exe(exe_name), '--ros-args', '--params-file', str(CONFIG),
                '-p', f'{name}:={_ros_value(value)}']
        procs.append(subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, env=ros_env()))
    failures = []
    for (exe_name, name, value, what), p in zip(cases, procs, strict=True):
        try:
            _, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            failures.append(f'{exe_name} {name}={value!r}: still running')
            continue
        line = err.strip().splitlines()[-1] if err.strip() else ''
        if p.returncode != 2 or name not in err or 'Traceback' in err:
            failures.append(f'{exe_name} {name}={value!r} ({what}): rc {p.returncode}, {err!r}')
        elif not line.startswith(f'{exe_name}: invalid parameter'):
            failures.append(f'{exe_name}: unexpected message {line!r}')
    assert not failures, '\n'.join(failures)


MALFORMED = [
    ('bad_yaml', lambda t: '/**:\n  ros__parameters:\n    geometry: {l_min: [0.3\n',
     'params file'),
    ('not_a_mapping', lambda t: '- just\n- a list\n', 'params file'),
    ('int_for_double', lambda t: t.replace('l_min: 0.300', 'l_min: 0'), 'geometry.l_min'),
    ('string_for_array', lambda t: t.replace('leg_offset: [0.0, 0.0, 0.0]', 'leg_offset: zero'),
     'geometry.leg_offset'),
    ('unknown_preset', lambda t: t.replace('preset: design ', 'preset: bogus '), 'preset'),
    ('missing_file', None, 'params file'),
]


@pytest.mark.multiprocess
@pytest.mark.parametrize('case, edit, needle', MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_params_file_clear_error(tmp_path, case, edit, needle) -> None:
    path = tmp_path / f'{case}.yaml'
    if edit is not None:
        path.write_text(edit(CONFIG.read_text()))
        assert path.read_text() != CONFIG.read_text()
    res = subprocess.run([exe('kinematics_node'), '--ros-args', '--params-file', str(path)],
                         capture_output=True, text=True, timeout=60, env=ros_env())
    assert res.returncode == 2, res.stderr
    assert 'Traceback' not in res.stderr, res.stderr
    assert needle in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith('kinematics_node: ')


# ---------------------------------------------------------------- plausible uncertainty

def _live_config() -> CmmConfig:
    from cmm_ros.core.model.config_file import load_config
    return load_config(CONFIG)


def test_implausibly_small_covariance_is_refused_and_the_guard_stays_armed(
        ros_context, harness, tmp_path) -> None:
    """tolerance.covariance = a calibrated posterior x 1e-6 (or 0) was accepted: the node
    published sigma 1.6 nm and the guard accepted the envelope corners it refuses by
    default as sigma_too_high. Now refused at start, naming the parameter; accepted only
    with tolerance.allow_implausible_covariance, and then WARN on /diagnostics."""
    from cmm_ros.core.model.config import COVARIANCE_FLOOR, covariance_ratio
    cfg = _live_config()
    lam = np.asarray(cfg.lambda_p.matrix)
    for scale in (1e-8, 0.0):
        tiny = [float(v) for v in (lam * scale).reshape(-1)]
        with pytest.raises(ParameterError, match='tolerance.covariance is implausibly small'):
            WorkspaceGuardNode(context=ros_context, parameter_overrides=[
                Parameter('tolerance.covariance', value=tiny)])
    # the tolerances' own covariance x 0.5 (sigma x 0.7): plausible, accepted, no warning
    plausible = [float(v) for v in (lam * 0.5).reshape(-1)]
    node = WorkspaceGuardNode(context=ros_context, parameter_overrides=[
        Parameter('tolerance.covariance', value=plausible)])
    try:
        assert covariance_ratio(node.params.config) >= COVARIANCE_FLOOR
        assert node.params.warnings == []
    finally:
        node.destroy_node()
    # the default guard refuses an envelope corner on sigma (what the tiny file defeated)
    default = WorkspaceGuardNode(context=ros_context)
    try:
        decision = default.guard.decide([0.05, 0.05, 0.45])
        assert not decision.accepted and decision.reason == 'sigma_too_high'
    finally:
        default.destroy_node()
    # accepted on request only, and then said on /diagnostics
    tiny = [float(v) for v in (lam * 1e-8).reshape(-1)]
    node = WorkspaceGuardNode(context=ros_context, parameter_overrides=[
        Parameter('tolerance.covariance', value=tiny),
        Parameter('tolerance.allow_implausible_covariance', value=True)])
    h = harness(node)
    diags = h.listen(DiagnosticArray, '/diagnostics', 100)
    node.diagnostics.publish()

    def warned() -> bool:
        return any(st.level == DiagnosticStatus.WARN and 'implausibly small' in st.message
                   and 'config_warning' in diag_values(st)
                   for st in statuses(diags, node.get_fully_qualified_name()))
    wait_for(warned, 10.0, h.spin, 'WARN with config_warning on /diagnostics')


def test_a_refused_node_leaves_the_graph_before_its_error_propagates(ros_context) -> None:
    """A node whose parameters are refused releases its rcl handles at once: not when the
    garbage collector reaches the half-built object, which the traceback keeps alive."""
    import gc
    import uuid

    import rclpy
    watcher = rclpy.create_node('refusal_watcher', context=ros_context)

    def ours() -> list[str]:  # this process's nodes are in its graph at once (no discovery)
        return [n for n, _ in watcher.get_node_names_and_namespaces() if tag in n]

    tag = uuid.uuid4().hex[:8]
    gc.disable()  # nothing but the fix may release the refused node
    try:
        accepted = KinematicsNode(f'accepted_{tag}', context=ros_context)
        assert ours() == [f'accepted_{tag}']  # the check sees a node at once...
        accepted.destroy_node()
        assert ours() == []  # ...and its leaving
        for cls in (KinematicsNode, WorkspaceGuardNode):
            with pytest.raises(ParameterError, match=r'tolerance\.leg'):
                cls(f'refused_{tag}', context=ros_context, parameter_overrides=[
                    Parameter('tolerance.leg', value=[-1.0, 0.0, 0.0])])
            assert ours() == [], cls.__name__
        # the tools too: a recorder without its output, a replay without its bag
        from cmm_ros.nodes.recorder_node import SessionRecorder
        from cmm_ros.nodes.replay_node import BagReplay
        for tool, what in ((SessionRecorder, 'output'), (BagReplay, 'bag')):
            with pytest.raises(ParameterError, match=f'{what}: no'):
                tool(node_name=f'refused_{tag}', context=ros_context)
            assert ours() == [], tool.__name__
    finally:
        gc.enable()
        watcher.destroy_node()
