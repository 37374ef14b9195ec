"""Probing on the live stack: probe/request -> guard -> driver -> probe/trigger -> probe/contact.

Core (no ROS): :class:`cmm_ros.core.simulation.probing.ProbingMachine` against an analytic
world (a half-space of material below a plane, exact touch travel), so the move, the
trigger latch and the refusals are checked against numbers computed here. In-process
ROS: the guard, the driver with ``simulator.workpiece`` and kinematics on one executor.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import wait_for

from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import forward, inverse
from cmm_ros.core.simulation.probing import (
    COLLISION,
    CONTACT,
    REFUSED,
    SURFACE_NOT_FOUND,
    ProbingMachine,
    ProbingRequest,
    probing_path_points,
)
from cmm_ros.core.simulation.simulator import VirtualMachine

RATE = 1000.0


class _Slab:
    """Material where z >= top (the surface faces the platform, normal -z) within |x| <= w."""

    def __init__(self, top: float, half_width: float = 0.02):
        self.top = top
        self.w = half_width

    def touch(self, start: Any, direction: Any, tip_radius: float, max_travel: float) -> Any:
        s = np.asarray(start, float).reshape(-1, 3)
        d = np.asarray(direction, float).reshape(-1, 3)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = (self.top - tip_radius - s[:, 2]) / d[:, 2]
        x = s[:, 0] + t * d[:, 0]
        ok = (d[:, 2] > 0) & (t >= 0) & (t <= max_travel) & (np.abs(x) <= self.w)
        return np.where(ok, t, np.nan)

    def collides(self, start: Any, end: Any, tip_radius: float) -> Any:
        a = np.asarray(start, float).reshape(-1, 3)
        b = np.asarray(end, float).reshape(-1, 3)
        deepest = np.maximum(a[:, 2], b[:, 2])
        return (deepest + tip_radius > self.top) & (np.minimum(np.abs(a[:, 0]),
                                                               np.abs(b[:, 0])) <= self.w)


class _Probe:
    """Deterministic trigger offsets: 0.4 um + 1 nm x point index."""

    tip_radius = 2.5e-4
    speed = 1e-2
    approach_distance = 1e-3
    search_distance = 2e-3
    retract_distance = 1e-3

    def trigger_offsets(self, directions: Any, rng: np.random.Generator) -> Any:
        return 0.4e-6 + 1e-9 * np.arange(len(directions))


def _machine(world: Any, position: Any = (0.0, 0.0, 0.40)) -> tuple[ProbingMachine, Geometry]:
    g = Geometry()
    vm = VirtualMachine(g, np.random.default_rng(1), position=position, noise_sigma=0.0)
    return ProbingMachine(vm, _Probe(), world=world, rng=np.random.default_rng(2)), g


def _probe_all(pm: ProbingMachine, limit_s: float = 30.0, batch: int = 97) -> tuple[list[Any], Any]:
    """Sample until idle (bounded by ``limit_s`` of machine time): events, samples."""
    events: list[Any] = []
    times, legs = [], []
    k = 0
    while pm.busy and k < limit_s * RATE:
        t = np.arange(k, k + batch) / RATE
        k += batch
        s, ev = pm.sample(t)
        assert np.array_equal(s.times, t)
        times.append(s.times)
        legs.append(s.legs)
        events += ev
    assert not pm.busy, 'the request did not finish within the bound'
    return events, (np.concatenate(times), np.concatenate(legs))


def test_contact_latches_the_sample_at_the_trigger_point() -> None:
    top = 0.41
    pm, g = _machine(_Slab(top))
    pts = np.array([[0.0, 0.0, top], [0.01, 0.005, top]])
    nrm = np.array([[0.0, 0.0, -1.0]] * 2)
    pm.submit(ProbingRequest(7, pts, nrm, 0.0))
    events, (times, legs) = _probe_all(pm)
    assert [(e.request_ns, e.index, e.outcome) for e in events] == [(7, 0, CONTACT),
                                                                    (7, 1, CONTACT)]
    for e in events:
        # the ball touched at top - r, then travelled the trigger offset
        expect = pts[e.index] + np.array([0, 0, -_Probe.tip_radius + 0.4e-6 + 1e-9 * e.index])
        np.testing.assert_allclose(e.true_centre, expect, rtol=0, atol=1e-12)
        # the latched readings are exactly the published sample of that time (noise 0)
        np.testing.assert_array_equal(legs[int(np.flatnonzero(times == e.time)[0])], e.legs)
        np.testing.assert_allclose(forward(e.legs[None], g)[0], expect, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(e.direction, [0.0, 0.0, 1.0])
    assert pm.counts['contact'] == 2 and pm.requests_done == 1
    # after the last point the machine stands at its retract point
    final = pm.machine.position_at(float(times[-1]))
    np.testing.assert_allclose(final, events[-1].true_centre - [0, 0, _Probe.retract_distance],
                               atol=1e-12)


def test_search_duration_follows_probe_speed() -> None:
    top = 0.41
    pm, _ = _machine(_Slab(top), position=(0.0, 0.0, 0.40))
    pts = np.array([[0.0, 0.0, top]])
    pm.submit(ProbingRequest(1, pts, np.array([[0.0, 0.0, -1.0]]), 0.0))
    events, _ = _probe_all(pm)
    a, _, _ = probing_path_points(pts, [[0, 0, -1.0]], _Probe())
    travel_a = np.linalg.norm(a[0] - [0.0, 0.0, 0.40]) / pm.travel_speed
    search = (_Probe.approach_distance + 0.4e-6) / _Probe.speed
    # latched at the first sample at/after the arrival
    assert events[0].time == pytest.approx(np.ceil((travel_a + search) * RATE - 1e-6) / RATE)


def test_miss_reports_surface_not_found_at_the_end_of_the_search() -> None:
    pm, _ = _machine(_Slab(0.41, half_width=0.001))
    pts = np.array([[0.01, 0.0, 0.41]])  # outside the slab's width: air
    pm.submit(ProbingRequest(3, pts, np.array([[0.0, 0.0, -1.0]]), 0.0))
    events, _ = _probe_all(pm)
    (e,) = events
    assert e.outcome == SURFACE_NOT_FOUND and np.isnan(e.legs).all()
    assert pm.counts['surface_not_found'] == 1
    a, end, _ = probing_path_points(pts, [[0, 0, -1.0]], _Probe())
    np.testing.assert_allclose(pm.machine.position_at(e.time), end[0], atol=1e-12)


def test_colliding_request_is_refused_before_any_motion() -> None:
    top = 0.41
    pm, _ = _machine(_Slab(top))
    # the first point is given 10 mm inside the material: its approach point is in the
    # material, so every path to it drives the tip into it; the second is fine
    pts = np.array([[0.01, 0.0, top], [0.0, 0.0, top + 0.01]])
    pm.submit(ProbingRequest(5, pts, np.array([[0.0, 0.0, -1.0]] * 2), 0.0))
    events, (times, legs) = _probe_all(pm)
    assert [(e.index, e.outcome) for e in events] == [(0, REFUSED), (1, COLLISION)]
    assert all(e.sample == -1 and np.isnan(e.legs).all() for e in events)
    assert pm.counts['collision'] == 1 and pm.counts['refused'] == 1
    # nothing moved: every sample is at the start
    expect = inverse(np.array([[0.0, 0.0, 0.40]]), pm.machine.true_geometry)
    np.testing.assert_allclose(legs, np.broadcast_to(expect, legs.shape), atol=1e-12)


def test_requests_queue_and_keep_their_identity() -> None:
    top = 0.41
    pm, _ = _machine(_Slab(top))
    for stamp in (11, 12):
        pm.submit(ProbingRequest(stamp, np.array([[0.0, 0.0, top]]),
                                 np.array([[0.0, 0.0, -1.0]]), 0.0))
    assert pm.queued == 2
    events, _ = _probe_all(pm)
    assert [(e.request_ns, e.index) for e in events] == [(11, 0), (12, 0)]
    assert events[1].time > events[0].time


def test_bad_rows_are_refused_with_a_reason() -> None:
    pm, _ = _machine(_Slab(0.41))
    with pytest.raises(ValueError, match='not a unit vector'):
        pm.submit(ProbingRequest(1, np.zeros((1, 3)), np.array([[0.0, 0.0, -2.0]]), 0.0))
    with pytest.raises(ValueError, match=r'shape \(N, 3\)'):
        pm.submit(ProbingRequest(1, np.zeros((0, 3)), np.zeros((0, 3)), 0.0))


# ---------------------------------------------------------------- the live stack (in-process)

SPHERE_CENTRE = np.array([0.0, 0.0, 0.425])
SPHERE_RADIUS = 0.01
#: A lobed ball: its true surface is up to 8 um off the nominal sphere, several times the
#: published sigma, so a contact on the nominal surface would fail the checks below.
LOBING = 8.0e-6
FAST_PROBE = {'speed': 0.01}


def _workpiece_file(tmp_path: Any) -> Any:
    path = tmp_path / 'ball.yaml'
    path.write_text(
        'workpiece:\n  name: lobed_ball\n  features:\n'
        f'    - {{name: ball, kind: sphere, centre: {SPHERE_CENTRE.tolist()}, '
        f'radius: {SPHERE_RADIUS}, form: {{lobing_amplitude: {LOBING:.6e}, '
        'lobing_count: 3}}\n')
    return path


def _rotate_z(q: Any) -> Any:
    """R(q) e_z of a geometry_msgs Quaternion."""
    v = np.array([q.x, q.y, q.z])
    e = np.array([0.0, 0.0, 1.0])
    t = 2.0 * np.cross(v, e)
    return e + q.w * t + np.cross(v, t)


@pytest.mark.slow
def test_run_live_contacts_lie_on_the_true_surface(tmp_path: Any) -> None:
    from cmm_ros.bag.reader import bag_info
    from cmm_ros.core.measure.workpiece import load_workpiece
    from cmm_ros.core.model.config import CmmConfig
    from cmm_ros.session.measure import MEASURE_RESULTS_NAME, parse_results_record, run_live

    wp_path = _workpiece_file(tmp_path)
    ball = load_workpiece(wp_path).feature('ball')
    pts, nrm = ball.probe_points(8)
    air = SPHERE_CENTRE + [0.0, 0.0, -SPHERE_RADIUS - 0.005]  # 5 mm above the pole
    bag = tmp_path / 'live.mcap'
    res = run_live(None, wp_path, CmmConfig(), machine_seed=3, bag_path=bag,
                   points=[('ball', pts, nrm), ('air', air[None], [[0.0, 0.0, -1.0]])],
                   probe=FAST_PROBE, rate_hz=500.0, log=lambda s: None)
    assert res.counts['contact'] == 8 and res.counts['surface_not_found'] == 1
    assert res.counts['timed_out'] == 0 and res.counts['collision'] == 0
    (ball_req, air_req) = res.requests
    assert ball_req.verdict == air_req.verdict == 'accepted'
    assert res.diagnostics['driver']['probe_misses'] == 1
    assert res.diagnostics['kinematics_contacts'] == 8
    assert res.diagnostics['unmatched'] == {'trigger': 0, 'contact': 0, 'verdict': 0}
    z_true, z_nominal = [], []
    for row, n in zip(ball_req.rows, nrm, strict=True):
        assert row.outcome == 'contact'
        sigma_n = float(np.sqrt(n @ row.covariance @ n))
        z_true.append(float(ball.distance(row.position[None])[0]) / sigma_n)
        z_nominal.append(float(ball.nominal_distance(row.position[None])[0]) / sigma_n)
    # the published covariance covers the contact's deviation from the TRUE surface (the
    # drawn machine's systematic error, the probe lobing, the noise) ...
    assert max(abs(z) for z in z_true) < 3.0, z_true
    # ... and the lobed true surface is not the nominal one (the check can fail)
    assert max(abs(z) for z in z_nominal) > 3.0, z_nominal
    # tip centres and Contacts: what evaluation.evaluate takes
    c = res.contacts['ball']
    np.testing.assert_allclose(c.centres, np.array([r.position for r in ball_req.rows])
                               - c.tip_radius * c.directions, rtol=0, atol=1e-15)
    assert c.tip_radius == pytest.approx(2.5e-4 - 0.3e-6)
    assert not res.contacts['air'].found.any()
    # the recording: the probing topics and the results record
    info = bag_info(bag)
    counts = {name: t.count for name, t in info.topics.items()}
    assert counts['/probe/request'] == 2 and counts['/probe/accepted'] == 2
    assert counts['/probe/trigger'] == 9 and counts['/probe/contact'] == 8
    doc = parse_results_record(info.records[MEASURE_RESULTS_NAME])
    assert [f['name'] for f in doc['features']] == ['ball', 'air']
    assert [p['outcome'] for p in doc['features'][1]['points']] == ['surface_not_found']


@pytest.fixture
def stack_with_ball(tmp_path: Any) -> Any:
    from cmm_ros.core.model.config import CmmConfig
    from cmm_ros.session.measure import live_stack
    with live_stack(CmmConfig(), _workpiece_file(tmp_path), seed=1, rate_hz=500.0,
                    probe=FAST_PROBE, viz=True) as (stack, nodes):
        yield stack, nodes


def test_guard_refuses_unreachable_search_end_and_driver_refuses_collisions(
        stack_with_ball: Any) -> None:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2
    from visualization_msgs.msg import Marker

    from cmm_ros.nodes.probing import request_message, unpack_trigger
    from cmm_ros.nodes.qos import command_qos, data_qos
    stack, nodes = stack_with_ball
    t = stack.create_node('probing_test')
    triggers: list[Any] = []
    contacts: list[Any] = []
    rejected: list[Any] = []
    diags: list[Any] = []
    t.create_subscription(PointCloud2, 'probe/trigger', triggers.append, data_qos())
    t.create_subscription(PoseWithCovarianceStamped, 'probe/contact', contacts.append,
                          data_qos())
    t.create_subscription(DiagnosticStatus, 'target/rejected', rejected.append, command_qos())
    t.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    pub = t.create_publisher(PointCloud2, 'probe/request', command_qos())
    assert stack.spin_until(lambda: pub.get_subscription_count() >= 1
                            and nodes.kinematics.diagnostics.count > 0, 20.0)

    def stamp() -> int:
        return int(t.get_clock().now().nanoseconds)

    # 1. the search end lies beyond the lowest reachable z (0.4994 m at x = y = 0)
    s1 = stamp()
    pub.publish(request_message(s1, [[0.0, 0.0, 0.4985]], [[0.0, 0.0, -1.0]]))
    assert stack.spin_until(lambda: len(rejected) >= 1, 10.0)
    values = {kv.key: kv.value for kv in rejected[0].values}
    assert rejected[0].message == 'unreachable'
    assert values['point'] == 'search_end' and values['index'] == '0'
    assert int(values['stamp_ns']) == s1
    # 2. a point inside the ball: its approach point is in material; the request is
    # refused whole, before anything moves
    target_before = nodes.interferometer.machine.target
    s2 = stamp()
    inside = SPHERE_CENTRE + [0.0, 0.0, -0.002]
    top = SPHERE_CENTRE + [0.0, 0.0, -SPHERE_RADIUS]
    pub.publish(request_message(s2, [top, inside], [[0.0, 0.0, -1.0]] * 2))
    assert stack.spin_until(lambda: len(triggers) >= 2, 10.0)
    rows = [unpack_trigger(m)[1][0] for m in triggers]
    assert [(int(r['index']), int(r['outcome'])) for r in rows] == [(0, REFUSED),
                                                                    (1, COLLISION)]
    assert all(int(r['request_sec']) * 10**9 + int(r['request_nanosec']) == s2 for r in rows)
    np.testing.assert_array_equal(nodes.interferometer.machine.target, target_before)
    # 3. an oblique contact: probe/contact's orientation maps +z onto the outward normal
    n = np.array([0.0, np.sin(0.6), -np.cos(0.6)])
    s3 = stamp()
    pub.publish(request_message(s3, [SPHERE_CENTRE + SPHERE_RADIUS * n], [n]))
    assert stack.spin_until(lambda: len(contacts) >= 1, 20.0)
    np.testing.assert_allclose(_rotate_z(contacts[0].pose.pose.orientation), n, atol=1e-12)
    q = contacts[0].pose.pose.orientation
    assert q.x**2 + q.y**2 + q.z**2 + q.w**2 == pytest.approx(1.0, abs=1e-12)
    # 4. counted on /diagnostics (interferometer: collisions, contacts; kinematics: contacts)
    name = nodes.interferometer.get_fully_qualified_name()
    kin = nodes.kinematics.get_fully_qualified_name()

    def status(node: str) -> dict[str, str]:
        for m in reversed(diags):
            for st in m.status:
                if st.name == node:
                    return {kv.key: kv.value for kv in st.values}
        return {}

    assert stack.spin_until(lambda: status(name).get('probe_contacts') == '1'
                            and status(kin).get('probe_contacts') == '1', 10.0)
    assert status(name)['probe_collisions'] == '1' and status(name)['probe_refused'] == '1'
    assert status(kin)['probe_triggers.collision'] == '1'
    assert nodes.guard.probe_requests_refused == 1 and nodes.guard.probe_requests_accepted == 2
    # 5. viz/probing: the ball's nominal shape and the contact point
    markers = nodes.viz.probing_markers()
    ball, dots = markers.markers
    assert (ball.type, ball.ns) == (Marker.SPHERE, 'workpiece')
    assert ball.scale.x == pytest.approx(2 * SPHERE_RADIUS)
    np.testing.assert_allclose([ball.pose.position.x, ball.pose.position.y,
                                ball.pose.position.z], SPHERE_CENTRE)
    p = contacts[0].pose.pose.position
    assert [(d.x, d.y, d.z) for d in dots.points] == [(p.x, p.y, p.z)]


def test_bad_probe_or_workpiece_parameters_stop_a_node_at_start(ros_context, tmp_path) -> None:
    from rclpy.parameter import Parameter

    from cmm_ros.nodes.interferometer_node import InterferometerNode
    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.nodes.params import ParameterError
    bad = [Parameter('probe.tip_radius', value=1e-6), Parameter('probe.pretravel_mean', value=2e-6)]
    for cls in (InterferometerNode, KinematicsNode):
        with pytest.raises(ParameterError, match=r'probe\.\*: pretravel_mean .* tip_radius'):
            cls(context=ros_context, parameter_overrides=bad)
    missing = tmp_path / 'nowhere.yaml'
    with pytest.raises(ParameterError, match=r"simulator\.workpiece '.*nowhere\.yaml'"):
        InterferometerNode(context=ros_context, parameter_overrides=[
            Parameter('simulator.workpiece', value=str(missing))])
    broken = tmp_path / 'broken.yaml'
    broken.write_text('workpiece:\n  name: b\n  features:\n    - {name: s, kind: sphere, '
                      'centre: [0.0, 0.0, 0.4], radius: -1.0}\n')
    with pytest.raises(ParameterError, match=r'features\[0\]\.radius'):
        InterferometerNode(context=ros_context, parameter_overrides=[
            Parameter('simulator.workpiece', value=str(broken))])


def test_the_platform_starts_above_a_workpiece_that_reaches_home(tmp_path) -> None:
    from cmm_ros.core.measure.workpiece import Workpiece
    from cmm_ros.session.measure import HOME, START_CLEARANCE, start_position
    assert start_position(None) == HOME
    wp = Workpiece.from_dict({'workpiece': {'name': 'w', 'features': [
        {'name': 'ball', 'kind': 'sphere', 'centre': [0.0, 0.0, 0.4], 'radius': 0.004}]}})
    x, y, z = start_position(wp)
    assert (x, y) == (0.0, 0.0) and z == pytest.approx(0.396 - START_CLEARANCE)
    low = Workpiece.from_dict({'workpiece': {'name': 'w', 'features': [
        {'name': 'ball', 'kind': 'sphere', 'centre': [0.0, 0.0, 0.44], 'radius': 0.004}]}})
    assert start_position(low) == HOME


@pytest.mark.slow
def test_run_live_measures_the_shipped_test_part(repo, tmp_path) -> None:
    """The program of config/programs/test_part.yaml on the live stack: every point of
    the 5 features (planes, a bore, a boss, a ball; 51 points, transits lifted over the
    part) touches, and every characteristic evaluates within its tolerance; the bag
    carries the program and the evaluated characteristics."""
    from cmm_ros.bag.reader import bag_info
    from cmm_ros.core.measure.evaluation import evaluate
    from cmm_ros.core.measure.program import load_program
    from cmm_ros.core.model.config import CmmConfig
    from cmm_ros.session.measure import MEASURE_RESULTS_NAME, parse_results_record, run_live
    program_file = repo / 'config' / 'programs' / 'test_part.yaml'
    prog = load_program(program_file)
    bag = tmp_path / 'part.mcap'
    res = run_live(prog, repo / 'config' / 'workpieces' / 'test_part.yaml', CmmConfig(),
                   machine_seed=0, bag_path=bag, probe=FAST_PROBE, rate_hz=500.0,
                   log=lambda s: None)
    assert res.counts['contact'] == prog.n_points == 51
    assert res.diagnostics['driver']['probe_lifted_transits'] > 0
    results = evaluate(prog, res.contacts)
    assert len(results) == len(prog.characteristics)
    for r in results:
        assert r.tolerance is not None
        lo, hi = r.tolerance
        assert np.isfinite(r.deviation) and lo < r.deviation < hi, r.summary()
    doc = parse_results_record(bag_info(bag).records[MEASURE_RESULTS_NAME])
    assert doc['program']['text'] == program_file.read_text()
    assert [c['value'] for c in doc['characteristics']] == [r.value for r in results]
    assert sum(p['outcome'] == 'contact' for f in doc['features'] for p in f['points']) == 51


def test_block_mode_driver_probes_too(ros_context, harness, tmp_path) -> None:
    """In batched mode (block.size > 0) the driver latches and publishes trigger rows the
    same way: one contact on the ball, solved by kinematics."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2

    from cmm_ros.nodes.interferometer_node import InterferometerNode
    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.nodes.probing import request_message, unpack_trigger
    from cmm_ros.nodes.workspace_guard_node import WorkspaceGuardNode
    probe = [Parameter(f'probe.{k}', value=v) for k, v in FAST_PROBE.items()]
    drv = InterferometerNode(context=ros_context, parameter_overrides=[
        *probe, Parameter('block.size', value=50), Parameter('rate_hz', value=1000.0),
        Parameter('simulator.workpiece', value=str(_workpiece_file(tmp_path)))])
    kin = KinematicsNode(context=ros_context, parameter_overrides=probe)
    grd = WorkspaceGuardNode(context=ros_context, parameter_overrides=probe)
    h = harness(drv, kin, grd)
    triggers = h.listen(PointCloud2, 'probe/trigger')
    contacts = h.listen(PoseWithCovarianceStamped, 'probe/contact')
    pub = h.publisher(PointCloud2, 'probe/request')
    wait_for(lambda: triggers.matched() and contacts.matched(), 10.0, h.spin, 'matched')
    top = SPHERE_CENTRE + [0.0, 0.0, -SPHERE_RADIUS]
    stamp = int(h.probe.get_clock().now().nanoseconds)
    pub.publish(request_message(stamp, [top], [[0.0, 0.0, -1.0]]))
    wait_for(lambda: len(contacts) >= 1, 20.0, h.spin, 'a contact')
    ts, rows = unpack_trigger(triggers[0])
    assert int(rows[0]['outcome']) == CONTACT
    assert contacts[0].header.stamp.sec * 10**9 + contacts[0].header.stamp.nanosec == ts
    assert drv.blocks_published > 0


def test_probing_messages_round_trip_and_refuse_bad_clouds() -> None:
    from cmm_ros.core.simulation.probing import TriggerEvent
    from cmm_ros.nodes.batch import BlockError, pack_block
    from cmm_ros.nodes.probing import (
        MAX_REQUEST_POINTS,
        REQUEST_FIELDS,
        normal_quaternion,
        request_message,
        trigger_message,
        unpack_request,
        unpack_trigger,
    )
    pts = np.array([[0.0, 0.01, 0.4], [0.01, 0.0, 0.41]])
    nrm = np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -0.8]])
    stamp, p, n = unpack_request(request_message(1_700_000_000_123_456_789, pts, nrm))
    assert stamp == 1_700_000_000_123_456_789
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(n, nrm)
    ev = TriggerEvent(1_700_000_000_123_456_789, 7, CONTACT, np.array([0.4, 0.41, 0.42]),
                      -nrm[1], 1.5)
    ts, rows = unpack_trigger(trigger_message(42, ev))
    assert ts == 42 and len(rows) == 1
    r = rows[0]
    assert (int(r['index']), int(r['outcome'])) == (7, CONTACT)
    assert int(r['request_sec']) * 10**9 + int(r['request_nanosec']) == ev.request_ns
    assert [r['l1'], r['l2'], r['l3'], r['dir_x'], r['dir_z']] == [0.4, 0.41, 0.42, -0.6, 0.8]
    big = pack_block(1, 'cmm_frame', REQUEST_FIELDS,
                     np.tile([0.0, 0.0, 0.4, 0.0, 0.0, -1.0], (MAX_REQUEST_POINTS + 1, 1)))
    with pytest.raises(ValueError, match='at most'):
        unpack_request(big)
    with pytest.raises(ValueError, match='finite'):
        unpack_request(pack_block(1, 'cmm_frame', REQUEST_FIELDS,
                                  np.array([[np.nan, 0.0, 0.4, 0.0, 0.0, -1.0]])))
    with pytest.raises(BlockError, match='normal_z'):
        unpack_request(pack_block(1, 'cmm_frame', REQUEST_FIELDS[:5],
                                  np.array([[0.0, 0.0, 0.4, 0.0, 0.0]])))
    with pytest.raises(BlockError, match="no field 'l1'"):
        unpack_trigger(big)
    assert normal_quaternion([0.0, 0.0, -1.0]) == (1.0, 0.0, 0.0, 0.0)
    assert normal_quaternion([0.0, 0.0, 1.0]) == (0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match='non-zero'):
        normal_quaternion([0.0, 0.0, 0.0])
