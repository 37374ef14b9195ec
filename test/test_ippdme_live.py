"""End to end: an I++ DME client against ``cmm ippdme-server`` with the reference sphere.

The whole virtual machine (driver with the workpiece, kinematics, guard) and the server
run in one subprocess; the client talks TCP only. It homes, sets the probing
parameters, probes 5 points on the sphere with PtMeas and IJK, fits a sphere to the
reported ball centres and compares it with the true sphere (the workpiece file's,
in MachineCsy) within the stated uncertainty (U, k = 2: the task uncertainty of the
sphere from the published parameter covariance of config/cmm.yaml, plus the probe's
stated errors); a GoTo outside the volume gets 1008 and moves nothing; a PtMeas into
air gets 1006; every response line passes the grammar.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIG, REPO

from cmm_ros.ippdme.dialog import TcpClient, wait_lines
from cmm_ros.ippdme.grammar import check_response

pytest.importorskip('rclpy')
# the server runs as a subprocess (started by the module fixture)
pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

WORKPIECE = REPO / 'config' / 'workpieces' / 'reference_sphere.yaml'
_NUM = r'(-?\d+\.\d+)'


class _Server:
    def __init__(self, bag: Path | None, workpiece: Path = WORKPIECE) -> None:
        env = dict(os.environ)
        self.bag = bag
        record = [] if bag is None else ['--record', str(bag)]
        self.proc = subprocess.Popen(
            [str(Path(sys.executable).with_name('cmm')), 'ippdme-server', '--workpiece',
             str(workpiece), '--port', '0', '--machine-seed', '0', *record],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
        self.lines: list[str] = []
        self.err: list[str] = []
        self.port: int | None = None
        self._ready = threading.Event()
        threading.Thread(target=self._read_out, daemon=True).start()
        threading.Thread(target=self._read_err, daemon=True).start()

    def _read_out(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip('\n'))
            m = re.fullmatch(r'listening on 127\.0\.0\.1:(\d+)', line.strip())
            if m:
                self.port = int(m.group(1))
                self._ready.set()
        self._ready.set()

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line.rstrip('\n'))

    def wait_ready(self, timeout: float) -> int:
        self._ready.wait(timeout)
        assert self.port is not None, f'no "listening on" line: {self.lines} {self.err[-20:]}'
        return self.port

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                return self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
                return -9
        return int(self.proc.returncode)


@pytest.fixture(scope='module')
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Server]:
    s = _Server(tmp_path_factory.mktemp('ippdme') / 'session.mcap')
    try:
        s.wait_ready(150)
        yield s
    finally:
        status = s.stop()
        assert status == 0, f'exit {status}: {s.err[-30:]}'
        assert any(line.startswith('stopped: ') for line in s.lines), s.lines


class _Session:
    def __init__(self, port: int):
        self.c = TcpClient('127.0.0.1', port)

    def tx(self, line: str, timeout: float = 60.0) -> list[str]:
        tag = line[:5]
        n = len(self.c.received.lines)
        self.c.send(line)
        assert wait_lines(self.c, lambda ls: f'{tag} %' in ls[n:], timeout), \
            f'{line}: no "%" within {timeout} s: {self.c.received.lines[n:]}'
        return [ln for ln in self.c.received.lines[n:] if ln.startswith(tag)]


def _point(line: str) -> tuple[np.ndarray, np.ndarray, float]:
    m = re.fullmatch(rf'\d{{5}} # X\({_NUM}\), Y\({_NUM}\), Z\({_NUM}\), '
                     rf'IJK\({_NUM}, {_NUM}, {_NUM}\), ER\({_NUM}\)', line)
    assert m, line
    v = [float(g) for g in m.groups()]
    return np.array(v[:3]), np.array(v[3:6]), v[6]


def test_client_session_measures_the_reference_sphere(server: _Server) -> None:
    from cmm_ros.core.measure.features import fit_sphere
    from cmm_ros.core.measure.workpiece import load_workpiece
    from cmm_ros.core.model.config_file import load_config
    from cmm_ros.core.uncertainty.task import sphere_task, task_uncertainty
    from cmm_ros.ippdme.csy import frame_to_machine, machine_to_frame

    s = _Session(server.wait_ready(1))
    try:
        assert s.tx('00001 StartSession()') == ['00001 &', '00001 %']
        assert s.tx('00002 Home()') == ['00002 &', '00002 %']
        assert s.tx('00003 IsHomed()')[1] == '00003 # IsHomed(1)'
        # the probing parameters: approach and search are honoured up to the stack's
        # probe.approach_distance / probe.search_distance; the speed is the stack's
        assert s.tx('00004 SetProp(Tool.PtMeasPar.Approach(0.8), Tool.PtMeasPar.Search(1.5))'
                    ) == ['00004 &', '00004 %']
        lines = s.tx('00005 GetProp(Tool.PtMeasPar.Approach(), Tool.PtMeasPar.Search())')
        assert lines[1] == '00005 # Tool.PtMeasPar.Approach(0.800000), ' \
                           'Tool.PtMeasPar.Search(1.500000)'
        assert s.tx('00006 SetProp(Tool.PtMeasPar.Speed(5))')[1] == \
            '00006 ! Error(1, 0504, "SetProp", "Argument out of range")'
        assert s.tx('00007 OnPtMeasReport(X(), Y(), Z(), IJK(), ER())') == ['00007 &', '00007 %']

        wp = load_workpiece(WORKPIECE)
        sphere = wp.features[0]
        centre_m = frame_to_machine(np.asarray(sphere.centre, dtype=float))  # mm
        radius_mm = float(sphere.radius) * 1e3
        tip_mm = 0.25
        c45 = np.sqrt(0.5)
        ijks = np.array([[0, 0, 1], [c45, 0, c45], [-c45, 0, c45], [0, c45, c45],
                         [0, -c45, c45]])
        centres, dirs, ers = [], [], []
        for k, ijk in enumerate(ijks):
            nominal = centre_m + (radius_mm + tip_mm) * ijk
            cmd = (f'000{10 + k} PtMeas(X({nominal[0]:.4f}), Y({nominal[1]:.4f}), '
                   f'Z({nominal[2]:.4f}), IJK({ijk[0]:.6f}, {ijk[1]:.6f}, {ijk[2]:.6f}))')
            lines = s.tx(cmd)
            assert len(lines) == 3 and lines[2].endswith(' %'), lines
            c, d, er = _point(lines[1])
            np.testing.assert_allclose(d, ijk, atol=1e-6)
            centres.append(c)
            dirs.append(d)
            ers.append(er)
        centres_a, dirs_a = np.array(centres), np.array(dirs)
        r_eff = ers[0]
        assert r_eff == pytest.approx(0.2497, abs=1e-6)  # tip_radius - pretravel_mean
        # the fit of the ball centres, tip-compensated (directions into the material)
        fit = fit_sphere(machine_to_frame(centres_a), r_eff * 1e-3,
                         -dirs_a * np.array([1.0, -1.0, -1.0]))
        fitted_centre = frame_to_machine(np.asarray(fit.centre))
        fitted_radius = float(fit.radius) * 1e3
        # the stated uncertainty: the sphere task from the published parameter covariance
        # (config/cmm.yaml, rectangular) plus the probe's stated errors, k = 2
        cfg = load_config(CONFIG)
        surface = machine_to_frame(centre_m + radius_mm * ijks)
        tu = task_uncertainty(sphere_task(surface, sphere.centre, sphere.radius),
                              cfg.geometry, cfg.parameter_covariance, noise_sigma=1e-9)
        u_probe = np.hypot(50e-9, 20e-9)  # pretravel lobing amplitude, repeatability
        u = np.sqrt(np.asarray(tu.u) ** 2 + u_probe ** 2) * 1e3          # mm
        err = np.array([*(fitted_centre - centre_m), fitted_radius - radius_mm])
        print(f'sphere fit - truth (um): {np.round(err * 1e3, 3)}, U (k=2, um): '
              f'{np.round(2 * u * 1e3, 3)}')
        assert np.all(np.abs(err) <= 2.0 * u), (err * 1e3, 2.0 * u * 1e3)

        # GoTo outside the volume: 1008, nothing moves
        before = _get_xyz(s, '00020')
        lines = s.tx('00021 GoTo(X(1000))')
        assert lines[1] == '00021 ! Error(3, 1008, "GoTo", ' \
                           '"Target position out of machine volume")'
        assert s.tx('00022 ClearAllErrors()') == ['00022 &', '00022 %']
        after = _get_xyz(s, '00023')
        assert np.linalg.norm(after - before) < 1e-4  # mm: reading noise only
        # PtMeas into air (20 mm beside the sphere): 1006, severity 2
        lines = s.tx('00024 PtMeas(X(20), Y(0), Z(-390), IJK(0, 0, 1))')
        assert lines[1] == '00024 ! Error(2, 1006, "PtMeas", "Surface not found")'
        assert s.tx('00025 ClearAllErrors()') == ['00025 &', '00025 %']
        assert s.tx('00026 EndSession()') == ['00026 &', '00026 %']
        for line in s.c.received.lines:
            check_response(line)
    finally:
        s.c.close()


def _get_xyz(s: _Session, tag: str) -> np.ndarray:
    lines = s.tx(f'{tag} Get(X(), Y(), Z())')
    m = re.fullmatch(rf'{tag} # X\({_NUM}\), Y\({_NUM}\), Z\({_NUM}\)', lines[1])
    assert m, lines
    return np.array([float(g) for g in m.groups()])


def test_a_second_client_is_refused_while_one_is_connected(server: _Server) -> None:
    first = TcpClient('127.0.0.1', server.wait_ready(1))
    try:
        first.send('00001 StartSession()')
        assert wait_lines(first, lambda ls: '00001 %' in ls, 30)
        second = TcpClient('127.0.0.1', server.wait_ready(1))
        assert second.closed.wait(30)
        assert len(second.received.lines) == 1
        assert 'another client is connected' in second.received.lines[0]
        first.send('00002 EndSession()')
        assert wait_lines(first, lambda ls: '00002 %' in ls, 30)
        second.close()
    finally:
        first.close()


def test_the_session_bag_holds_the_transcript(server: _Server) -> None:
    """Last in this module: stop the server (Ctrl-C), read the recording."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    from cmm_ros.bag.reader import iter_messages
    assert server.stop() == 0, server.err[-30:]
    assert server.bag is not None
    lines = [deserialize_message(m.data, String).data
             for m in iter_messages(server.bag, ['/ippdme/transcript'])]
    assert 'C: 00001 StartSession()' in lines and 'S: 00001 &' in lines
    assert 'S: 00024 ! Error(2, 1006, "PtMeas", "Surface not found")' in lines
    contacts = list(iter_messages(server.bag, ['/probe/contact']))
    assert len(contacts) >= 5  # the PtMeas points are ordinary probe/contact messages


# ---------------------------------------------------------------- a part program
PART = REPO / 'config' / 'workpieces' / 'test_part.yaml'
#: A program on the test part's top plane, bore and ball (SI, cmm_frame).
PART_PROGRAM = {'program': {'name': 'ippdme_part', 'features': [
    {'name': 'top', 'kind': 'plane', 'points': 5,
     'nominal': {'point': [-0.020, 0.015, 0.400], 'normal': [0.0, 0.0, -1.0],
                 'size': [0.020, 0.015], 'depth': 0.010}},
    {'name': 'bore', 'kind': 'cylinder', 'points': 8,
     'nominal': {'point': [0.015, 0.015, 0.405], 'axis': [0.0, 0.0, 1.0], 'radius': 0.003,
                 'length': 0.010, 'inner': True, 'wall': 0.004}},
    {'name': 'ball', 'kind': 'sphere', 'points': 5,
     'nominal': {'centre': [0.0, -0.030, 0.400], 'radius': 0.004}}],
    'characteristics': [
        {'name': 'ball_d', 'kind': 'diameter', 'of': 'ball'},
        {'name': 'bore_d', 'kind': 'diameter', 'of': 'bore'},
        {'name': 'ball_to_top', 'kind': 'distance', 'between': ['ball', 'top']}]}}


@pytest.fixture(scope='module')
def part_server() -> Iterator[_Server]:
    s = _Server(None, PART)
    try:
        s.wait_ready(150)
        yield s
    finally:
        assert s.stop() == 0, s.err[-30:]


def test_a_part_program_over_ippdme_is_what_the_virtual_machine_measures(
        part_server: _Server) -> None:
    """Plane, bore and sphere of the test part, probed by PtMeas with clearance GoTos as
    CMM software does. Every reported ball centre is what the virtual machine itself
    measures there: the exact simulation of machine seed 0 (its true geometry drawn as
    interferometer_node draws it, the true part touched with its form error, the probe's
    pretravel and its repeatability draws from the driver's stream [seed, 2], nominal
    forward kinematics), within the reading noise; the characteristics from the I++
    points equal the simulation's. Their errors against the true part and the task
    Monte Carlo's 95 % intervals are printed (one machine: not a coverage test)."""
    from cmm_ros.cli.measure import load_probe
    from cmm_ros.core.calibration.probing_data import virtual_machine
    from cmm_ros.core.measure.evaluation import measure
    from cmm_ros.core.measure.planning import Contacts, plan
    from cmm_ros.core.measure.program import program_from_dict
    from cmm_ros.core.measure.taskmc import task_monte_carlo
    from cmm_ros.core.measure.workpiece import load_workpiece, touch
    from cmm_ros.core.model.config_file import load_config
    from cmm_ros.core.model.kinematics import forward, inverse
    from cmm_ros.ippdme.csy import frame_dir_to_machine, frame_to_machine, machine_to_frame

    prog = program_from_dict(PART_PROGRAM)
    probe = load_probe(None)
    config = load_config(CONFIG)
    true_geometry = virtual_machine(config.geometry, config.tolerances, 0)
    draws = np.random.default_rng([0, 2])       # the driver's probing stream
    r, r_eff = probe.tip_radius, probe.tip_radius - probe.pretravel_mean
    s = _Session(part_server.wait_ready(1))
    measured: dict[str, Contacts] = {}
    simulated: dict[str, Contacts] = {}
    exact: dict[str, Contacts] = {}
    wp = load_workpiece(PART)
    tag = 10
    try:
        assert s.tx('00001 StartSession()')[-1] == '00001 %'
        assert s.tx('00002 Home()')[-1] == '00002 %'
        assert s.tx('00003 OnPtMeasReport(X(), Y(), Z())')[-1] == '00003 %'
        for fp in plan(prog):
            centres = []
            for p, n in zip(fp.points, fp.normals, strict=True):
                nominal = frame_to_machine(p + r * n)       # ball centre, mm
                ijk = frame_dir_to_machine(n)
                above = nominal + 1.0 * ijk                 # the approach point
                # clearance: up to Z -390 (above every feature), over, then PtMeas
                for cmd in ('GoTo(Z(-390))', f'GoTo(X({above[0]:.4f}), Y({above[1]:.4f}))'):
                    tag += 1
                    assert s.tx(f'{tag:05d} {cmd}')[-2:] == [f'{tag:05d} &', f'{tag:05d} %']
                tag += 1
                lines = s.tx(f'{tag:05d} PtMeas(X({nominal[0]:.5f}), Y({nominal[1]:.5f}), '
                             f'Z({nominal[2]:.5f}), IJK({ijk[0]:.6f}, {ijk[1]:.6f}, '
                             f'{ijk[2]:.6f}))')
                m = re.fullmatch(rf'{tag:05d} # X\({_NUM}\), Y\({_NUM}\), Z\({_NUM}\)',
                                 lines[1])
                assert m, (fp.name, lines)
                centres.append(machine_to_frame(np.array([float(g) for g in m.groups()])))
            measured[fp.name] = Contacts(np.array(centres), -fp.normals, r_eff)
            # the true part touched by the ideal ball at the planned points
            start = fp.points + (r + 1e-3) * fp.normals
            t = touch(wp, start, -fp.normals, r, 3e-3)
            assert np.isfinite(t.travel).all()
            touched = start - t.travel[:, None] * fp.normals
            exact[fp.name] = Contacts(touched, -fp.normals, r)
            # what the virtual machine latches there: pretravel + repeatability, then
            # the true legs read through the nominal kinematics
            latched = np.array([c - probe.trigger_offsets(-n[None], draws)[0] * n
                                for c, n in zip(touched, fp.normals, strict=True)])
            seen = forward(inverse(latched, true_geometry), config.geometry)
            simulated[fp.name] = Contacts(np.asarray(seen), -fp.normals, r_eff)
        assert s.tx(f'{tag + 1:05d} EndSession()')[-1] == f'{tag + 1:05d} %'
        for line in s.c.received.lines:
            check_response(line)
    finally:
        s.c.close()
    for name, con in measured.items():
        dev = np.abs(con.centres - simulated[name].centres).max()
        assert dev < 20e-9, (name, dev)        # reading noise (1 nm a leg) and rounding
    got = {c.name: c.value for c in measure(prog, measured).results}
    sim = {c.name: c.value for c in measure(prog, simulated).results}
    true = {c.name: c.value for c in measure(prog, exact).results}
    mc = task_monte_carlo(prog, config, probe, machines=500,
                          rng=np.random.default_rng(21), noise_sigma=1e-9).by_name()
    for name in got:
        assert abs(got[name] - sim[name]) < 20e-9, (name, got[name], sim[name])
        lo, hi = mc[name].interval
        print(f'{name}: measured - true {(got[name] - true[name]) * 1e6:+.4f} um, task '
              f'Monte Carlo 95 % interval of the error [{lo * 1e6:+.4f}, {hi * 1e6:+.4f}] um')
