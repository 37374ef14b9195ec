"""I++ DME protocol core: grammar, error table, coordinate systems, transactions, methods.

Dialog files (test/ippdme_dialogs/*.dlg) run against a :class:`DmeCore` over a
:class:`SimulatedMachine` (a 5 mm sphere at (0, 0, 400) mm in cmm_frame, ball radius
0.25 mm); every response line is checked against the digest's section-7 grammar.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cmm_ros.ippdme.csy import (
    CsyChain,
    Transformation,
    euler_angles,
    euler_matrix,
    frame_to_machine,
    machine_to_frame,
)
from cmm_ros.ippdme.dialog import (
    CoreClient,
    load_dialog,
    match_line,
    parse_dialog,
    run_dialog,
    wait_lines,
)
from cmm_ros.ippdme.errors import ERRORS, NIST_CODES, DmeError, error_entry
from cmm_ros.ippdme.grammar import (
    Call,
    LineError,
    Name,
    Number,
    ResponseError,
    String,
    check_response,
    error_line,
    fmt_number,
    parse_command,
)
from cmm_ros.ippdme.session import DmeCore
from cmm_ros.ippdme.simulated import SimPlane, SimSphere, SimulatedMachine

DIALOGS = Path(__file__).with_name('ippdme_dialogs')


def _machine() -> SimulatedMachine:
    return SimulatedMachine([SimSphere((0.0, 0.0, 0.4), 0.005)])


@pytest.fixture
def sim() -> Iterator[tuple[DmeCore, CoreClient, SimulatedMachine]]:
    m = _machine()
    core = DmeCore(m)
    client = CoreClient(core)
    try:
        yield core, client, m
    finally:
        m.gate(False)
        core.close()


def _dialog(text: str, core: DmeCore, client: CoreClient, m: SimulatedMachine) -> None:
    r = run_dialog(parse_dialog(text), client, machine=m, timeout=10)
    assert r.ok, r.report()


def _exchange(tag: str, command: str, *replies: str) -> str:
    """The dialog lines of one command: the client's ``tag command``, the server's
    ``tag &``, its ``replies`` (data or ``! Error(...)``) and its ``tag %``."""
    return ''.join([f'C: {tag} {command}\n', f'S: {tag} &\n',
                    *(f'S: {tag} {reply}\n' for reply in replies), f'S: {tag} %\n'])


START = 'C: 00001 StartSession()\nS: 00001 &\nS: 00001 %\nC: 00002 Home()\nS: 00002 &\nS: 00002 %\n'


# ------------------------------------------------------------------ dialog files
@pytest.mark.parametrize('path', sorted(DIALOGS.glob('*.dlg')), ids=lambda p: p.stem)
def test_dialog_file(path: Path) -> None:
    m = _machine()
    core = DmeCore(m)
    try:
        r = run_dialog(load_dialog(path), CoreClient(core), machine=m, timeout=10)
        assert r.ok, r.report()
        assert r.received, 'no lines'
    finally:
        m.gate(False)
        core.close()


def test_every_method_is_exercised() -> None:
    """Every implemented method appears in a dialog file or in this module's dialogs."""
    core = DmeCore(_machine())
    try:
        names = set(core._handlers)
    finally:
        core.close()
    text = ''.join(p.read_text() for p in DIALOGS.glob('*.dlg')) + Path(__file__).read_text()
    used = {a or b for a, b in re.findall(
        r"(?:C: |send\(')[E0-9]{5} ([A-Za-z]+)\(|_exchange\('[E0-9]{5}', '([A-Za-z]+)\(", text)}
    assert names - used == set()


# ------------------------------------------------------------------ grammar: client lines
def test_parse_command_arguments() -> None:
    c = parse_command('00021 SetProp(Tool.PtMeasPar.Approach(2), Tool.PtMeasPar.Search(+.5e-1))')
    assert c.tag == '00021' and c.name == 'SetProp' and not c.is_event
    assert c.args == (Call('Tool.PtMeasPar.Approach', (Number(2.0, '2'),)),
                      Call('Tool.PtMeasPar.Search', (Number(0.05, '+.5e-1'),)))
    c = parse_command('E0030 OnMoveReportE( Time(0.1) , Dis(1) ,X(), Y())')
    assert c.is_event and c.args[0] == Call('Time', (Number(0.1, '0.1'),))
    c = parse_command('00002 SetCoordSystem(PartCsy)')
    assert c.args == (Name('PartCsy'),)
    c = parse_command('00003 FindTool("Probe 1")')
    assert c.args == (String('Probe 1'),)
    assert parse_command('00004 StopDaemon(E0030)').args == (Name('E0030'),)
    for text in ('0090', '+.197', '3.', '-6.382E-012', '1.3e02', '1234567890123456'):
        assert isinstance(parse_command(f'00005 X({text})').args[0], Number), text


@pytest.mark.parametrize('line, code, tag', [
    ('00000 StartSession()', 1, 'E0000'),
    ('E0000 AbortE()', 1, 'E0000'),
    ('abcde StartSession()', 1, 'E0000'),
    ('1234 StartSession()', 1, 'E0000'),
    ('', 1, 'E0000'),
    ('00001StartSession()', 2, '00001'),
    ('00001', 2, '00001'),
    ('00001 Start\tSession()', 7, '00001'),
    ('00001 Get(X())\x7f', 7, '00001'),
    ('000\x0101 Get()', 7, 'E0000'),
    ('00001 StartSession', 8, '00001'),
    ('00001  StartSession()', 8, '00001'),
    ('00001 StartSession() ', 8, '00001'),
    ('00001 StartSession()x', 8, '00001'),
    ('00001 GetProp(Tool. PtMeasPar.Speed())', 8, '00001'),
    ('00001 Get(X() Y())', 8, '00001'),
    ('00001 Get(X(), Y()', 8, '00001'),
    ('00001 FindTool("Probe1)', 8, '00001'),
    ('00001 GoTo(X(1.2.3))', 502, '00001'),
    ('00001 GoTo(X(1E1234))', 502, '00001'),
    ('00001 GoTo(X(12345678901234567))', 502, '00001'),
])
def test_parse_command_errors(line: str, code: int, tag: str) -> None:
    with pytest.raises(LineError) as info:
        parse_command(line)
    assert (info.value.code, info.value.tag) == (code, tag), info.value.reason


def test_spaces_where_the_grammar_allows_them() -> None:
    for line in ('00001 Get( X() , Y() )', '00001 Get (X())', '00001 Get(X( ))'):
        assert parse_command(line).name == 'Get', line


# ------------------------------------------------------------------ grammar: responses
DIGEST_SERVER_LINES = [
    '00001 &', '00001 %', '00002 # DMEVersion("1.4.3")', '00004 # IsHomed(1)',
    '00011 # X(10.00000), Y(20.00000), Z(30.00000)',
    '00012 ! Error(3, 2500, "GoTo", "Machine limit encountered [Move Out Of Limits]")',
    'E0013 # ErrStatus(1)',
    '00022 # X(10.00000), Y(20.00000), Z(5.49120), IJK(0.00000, 0.00000, 1.00000), ER(0.50000)',
    '00023 ! Error(2, 1006, "PtMeas", "Surface not found")',
    '00051 ! Error(2, 0006, "GoTo", "Transaction aborted (Use ClearAllErrors to Continue)")',
    'E0000 ! Error(3, 0500, "HealthCheck", "Emergency stop")',
    '00030 # ChangeToolAction(Switch, X(0), Y(0), Z(0))', '00031 # CoordSystem(PartCsy)',
    '00032 # GetCsyTransformation(1, 2, 3, 4, 5, 6)', '00033 # "Speed", "Number"',
    '00034 # "Probe1"', '00035 # Tool.PtMeasPar.Speed(100), Tool.PtMeasPar.Retract(2)',
    '00036 # FoundTool.PtMeasPar.Speed(20)', '00037 # Tool.GoToPar.Speed.Max(300)',
    '00038 # Tool.Alignment(0, 0, 1)', '00039 # GetMachineClass("CartCMM")',
    '00040 # Tool.Name("Probe1")', '00041 # R(0), X(-4.30052E001), Y(9.95606E-001), Z(1)',
    'E0000 # KeyPress("F1")', 'E0000 # GoTo(X(1), IJK(0, 0, 0))',
]


@pytest.mark.parametrize('line', DIGEST_SERVER_LINES)
def test_check_response_accepts(line: str) -> None:
    check_response(line)


@pytest.mark.parametrize('line, why', [
    ('00001 & ', '7 characters'),
    ('E0000 %', 'E0000'),
    ('00000 &', 'tag'),
    ('00001 #  X(1)', 'column 9'),
    ('00001 # X(1) ', 'trailing'),
    ('00001 # X(1),Y( 2)', ''),  # accepted: a space next to "(" is allowed
    ('00001 # IsHomed(1.0)', '0 or 1'),
    ('00001 # ErrStatus(2)', '0 or 1'),
    ('00001 ! Error(3, 1006, "PtMeas", "Surface not found")', 'SEVERITY'),
    ('00001 ! Error(2, 1006, "PtMeas", "Surface Not Found")', 'TEXT'),
    ('00001 ! Error(2, 1011, "GoTo", "Unable to move")', 'not in the table'),
    ('00001 ! Error(2, 6, "GoTo", "Transaction aborted (Use ClearAllErrors to Continue)")',
     'Error'),
    ('00001 ! Error(2, 1006, PtMeas, "Surface not found")', 'Error'),
    ('00001 # X(1), X(2)', 'twice'),
    ('00001 # X(1), Q(0)', 'point item'),
    ('00001 # Tool.AvrRadius(0.25)', 'unknown property'),
    ('00001 # GetMachineClass(CartCMM)', 'one string'),
    ('00001 # X(inf)', ''),
    ('00001 # X(12345678901234567)', ''),
    ('00001 # X(1E1234)', ''),
    ('00001 # "a", "b", "c"', 'strings'),
    ('E0000 # GoTo(IJK(0, 0, 1))', 'IJK'),
    ('00001 # X(1) Y(2)', ''),
])
def test_check_response_rejects(line: str, why: str) -> None:
    if line == '00001 # X(1),Y( 2)':
        check_response(line)
        return
    with pytest.raises(ResponseError, match=re.escape(why) if why else None):
        check_response(line)


def test_fmt_number() -> None:
    assert fmt_number(-1e-9) == '0.000000' and fmt_number(-0.0) == '0.000000'
    assert fmt_number(12.5) == '12.500000'
    big = fmt_number(-3.5e12)
    check_response(f'00001 # X({big})')
    assert float(big) == -3.5e12
    with pytest.raises(ValueError, match='non-finite'):
        fmt_number(float('nan'))


def test_error_line_sanitises_the_method() -> None:
    line = error_line('00001', 8, 'A"b\x00c')
    assert line == '00001 ! Error(3, 0008, "Abc", "Protocol error")'
    check_response(line)


# ------------------------------------------------------------------ error table
def test_error_table() -> None:
    assert len(ERRORS) == 52 and len(NIST_CODES) == 50
    assert error_entry(6).text == 'Transaction aborted (Use ClearAllErrors to Continue)'
    assert (error_entry(514).severity, error_entry(514).text) == (
        2, 'Use ClearAllErrors to continue')
    assert error_entry(504).severity == 1 and error_entry(512).severity == 1
    assert error_entry(503).severity == 9 and error_entry(2503).severity == 9
    assert error_entry(2500).text == 'Machine limit encountered [Move Out Of Limits]'
    for code, e in ERRORS.items():
        assert e.severity in (0, 1, 2, 3, 9) and e.code == code
        if code in NIST_CODES:
            check_response(error_line('00001', code, 'M'))
    with pytest.raises(ValueError, match='8123'):
        error_entry(8123)
    assert DmeError(1006, 'air').code == 1006


# ------------------------------------------------------------------ coordinate systems
def test_euler_matrix_matches_the_spec_formula_and_inverts() -> None:
    rng = np.random.default_rng(21)
    for _ in range(200):
        t, p, f = rng.uniform(0, 180), rng.uniform(-180, 180), rng.uniform(-180, 180)
        m = euler_matrix(t, p, f)
        tr, pr, fr = np.radians([t, p, f])
        assert m[0, 2] == pytest.approx(np.sin(tr) * np.sin(fr))
        assert m[2, 0] == pytest.approx(np.sin(tr) * np.sin(pr))
        assert m[1, 1] == pytest.approx(-np.sin(pr) * np.sin(fr)
                                        + np.cos(tr) * np.cos(pr) * np.cos(fr))
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(m) == pytest.approx(1.0)
        np.testing.assert_allclose(euler_matrix(*euler_angles(m)), m, atol=1e-9)


def test_chain_maps_points_and_directions_back_and_forth() -> None:
    chain = CsyChain(active='PartCsy')
    chain.levels['PartCsy'] = Transformation.make(10, -20, -400, 30, 40, 50)
    chain.levels['MultipleArmCsy'] = Transformation.make(1, 2, 3, 0, 0, 15)
    p = np.array([3.0, -7.0, -390.0])
    q = chain.to_csy(p)
    np.testing.assert_allclose(chain.from_csy(q), p, atol=1e-9)
    # the spec's equation, level by level
    t1, t2 = chain.levels['MultipleArmCsy'], chain.levels['PartCsy']
    expect = t2.matrix @ (t1.matrix @ (p - np.array(t1.origin)) - np.array(t2.origin))
    np.testing.assert_allclose(q, expect, atol=1e-12)
    v = np.array([0.0, 0.6, 0.8])
    np.testing.assert_allclose(chain.dir_from_csy(chain.dir_to_csy(v)), v, atol=1e-12)
    with pytest.raises(ValueError, match='Theta'):
        Transformation.make(0, 0, 0, 181, 0, 0)


def test_machine_csy_is_cmm_base_in_mm() -> None:
    p = np.array([0.01, 0.02, 0.4])
    np.testing.assert_allclose(frame_to_machine(p), [10.0, -20.0, -400.0])
    np.testing.assert_allclose(machine_to_frame(frame_to_machine(p)), p)


def test_ptmeas_in_a_rotated_part_system(sim) -> None:
    """IJK and the reported point are in PartCsy; the probe hits the sphere's side."""
    core, client, m = sim
    # part frame: origin at the sphere centre (machine (0, 0, -400)), Theta 90: part z is
    # machine -y, part y is machine z
    _dialog(START + """= tolerance 0.000002
C: 00003 SetCsyTransformation(PartCsy, 0, 0, -400, 90, 0, 0)
S: 00003 &
S: 00003 %
C: 00004 SetCoordSystem(PartCsy)
S: 00004 &
S: 00004 %
C: 00005 OnPtMeasReport(X(), Y(), Z(), IJK())
S: 00005 &
S: 00005 %
C: 00006 PtMeas(X(0), Y(0), Z(5.5), IJK(0, 0, 1))
S: 00006 &
S: 00006 # X(0), Y(0), Z(5.25), IJK(0, 0, 1)
S: 00006 %
C: 00007 SetCoordSystem(MachineCsy)
S: 00007 &
S: 00007 %
C: 00008 Get(X(), Y(), Z())
S: 00008 &
S: 00008 # X(0), Y(-6.25), Z(-400)
S: 00008 %
""", core, client, m)
    # in cmm_frame: machine -y is frame +y; the ball centre at y = 5.25 mm
    kind, where = m.moves[-2]
    assert kind == 'search'
    np.testing.assert_allclose(where, [0.0, 0.00525, 0.4], atol=1e-12)


# ------------------------------------------------------------------ methods in Python
def test_ptmeas_without_ijk_probes_towards_the_nominal_from_the_last_point(sim) -> None:
    core, client, m = sim
    _dialog(START + """= tolerance 0.000002
C: 00003 GoTo(X(0), Y(0), Z(-390))
S: 00003 &
S: 00003 %
C: 00004 PtMeas(X(0), Y(0), Z(-394.6))
S: 00004 &
S: 00004 # X(0), Y(0), Z(-394.75)
S: 00004 %
C: 00005 PtMeas(Z(-393.75))
S: 00005 &
S: 00005 ! Error(2, 1010, "PtMeas", "Vector has no norm")
S: 00005 %
""", core, client, m)


def test_ptmeas_retract_and_search_distances(sim) -> None:
    core, client, m = sim
    _dialog(START + """C: 00003 SetProp(Tool.PtMeasPar.Approach(3), Tool.PtMeasPar.Search(1), \
Tool.PtMeasPar.Retract(0.5))
S: 00003 &
S: 00003 %
C: 00004 PtMeas(X(0), Y(0), Z(-394.75), IJK(0, 0, 1))
S: 00004 &
S: 00004 # X(0.000000), Y(0.000000), Z(-394.750000)
S: 00004 %
""", core, client, m)
    kinds = [k for k, _ in m.moves[-3:]]
    assert kinds == ['approach', 'search', 'retract']
    np.testing.assert_allclose(m.moves[-3][1], [0, 0, 0.4 - 0.00525 - 0.003], atol=1e-12)
    np.testing.assert_allclose(m.moves[-1][1], [0, 0, 0.4 - 0.00525 - 0.0005], atol=1e-12)
    # search 1 mm from the nominal: a surface 1.5 mm below is not found
    _dialog("""C: 00005 PtMeas(X(0), Y(0), Z(-393.25), IJK(0, 0, 1))
S: 00005 &
S: 00005 ! Error(2, 1006, "PtMeas", "Surface not found")
S: 00005 %
""", core, client, m)
    np.testing.assert_allclose(m.position(), [0, 0, 0.4 - 0.00675 - 0.003], atol=1e-12)


def test_ptmeas_search_reaching_the_limit_is_2500() -> None:
    m = SimulatedMachine([SimSphere((0.0, 0.0, 0.4), 0.005)],
                         [SimPlane((0.0, 0.0, 0.5), (0.0, 0.0, -1.0))])
    core = DmeCore(m)
    client = CoreClient(core)
    try:
        _dialog(START + """C: 00003 SetProp(Tool.PtMeasPar.Search(20))
S: 00003 &
S: 00003 %
C: 00004 PtMeas(X(40), Y(0), Z(-351), IJK(0, 0, -1))
S: 00004 &
S: 00004 ! Error(3, 2500, "PtMeas", "Machine limit encountered [Move Out Of Limits]")
S: 00004 %
""", core, client, m)
    finally:
        core.close()


def test_daemon_reports_during_motion_and_stops(sim) -> None:
    core, client, m = sim
    _dialog(START + _exchange('E0030', 'OnMoveReportE(Time(0.1), X(), Z())')
            + _exchange('E0031', 'OnMoveReportE(Time(0.2), X())',
                        '! Error(2, 0515, "OnMoveReportE", "Daemon already exists")')
            + _exchange('00032', 'ClearAllErrors()'), core, client, m)
    m.gate(True)
    client.send('00033 GoTo(X(20), Z(-420))')
    assert m.wait_moving(10)
    assert wait_lines(client, lambda ls: sum(x.startswith('E0030 #') for x in ls) >= 3, 10)
    m.gate(False)
    assert wait_lines(client, lambda ls: '00033 %' in ls, 10)
    _dialog(_exchange('00034', 'StopDaemon(E0030)')
            + _exchange('00035', 'StopDaemon(E0030)',
                        '! Error(2, 0513, "StopDaemon", "Daemon does not exist")')
            + _exchange('00036', 'ClearAllErrors()')
            + _exchange('00037', 'StopAllDaemons()',
                        '! Error(1, 0512, "StopAllDaemons", "No daemons are active")'),
            core, client, m)
    assert core.wait_idle(10)
    lines = list(client.received.lines)
    reports = [x for x in lines if x.startswith('E0030 #')]
    for r in reports:
        assert re.fullmatch(r'E0030 # X\(-?[\d.]+\), Z\(-?[\d.]+\)', r), r
        check_response(r)
    # none after StopDaemon's %
    stop = lines.index('00034 %')
    assert all(not x.startswith('E0030') for x in lines[stop:])
    # a daemon survives errors and ClearAllErrors, EndSession ends it
    _dialog(_exchange('E0040', 'OnMoveReportE(Dis(0.5), X())')
            + _exchange('E0041', 'OnMoveReportE(Time(0.05), X())',
                        '! Error(3, 0510, "OnMoveReportE", "Bad property")')
            + _exchange('00042', 'ClearAllErrors()'), core, client, m)
    n0 = len(client.received.lines)
    client.send('00043 GoTo(X(0))')
    assert wait_lines(client, lambda ls: any(x.startswith('E0040 # X(0.0') for x in ls[n0:]),
                      10)
    client.send('00044 EndSession()')
    assert wait_lines(client, lambda ls: '00044 %' in ls, 10)
    assert core._daemon is None


def test_flow_control_holds_the_ack_when_the_queue_is_full() -> None:
    m = _machine()
    core = DmeCore(m, queue_limit=2, hold_limit=3)
    client = CoreClient(core)
    try:
        _dialog(START, core, client, m)
        m.gate(True)
        client.send('00010 GoTo(X(1))')
        assert m.wait_moving(10)
        for i in range(11, 16):
            client.send(f'000{i} Get(X())')
        # running 00010, queue 00011 00012, held 00013..00015 without "&"
        assert wait_lines(client, lambda ls: '00012 &' in ls, 10)
        lines = list(client.received.lines)
        assert '00013 &' not in lines and '00015 &' not in lines
        assert not core.accepting
        m.gate(False)
        assert wait_lines(client, lambda ls: '00015 %' in ls, 10)
        assert core.accepting and core.counts['held'] == 3
        lines = list(client.received.lines)
        # ordering rule: no data/complete of a later normal transaction before the
        # complete of an earlier one
        done = [ln[:5] for ln in lines if ln.endswith(' %')]
        assert done[-6:] == ['00010', '00011', '00012', '00013', '00014', '00015']
    finally:
        m.gate(False)
        core.close()


def test_malformed_lines_through_the_core(sim) -> None:
    core, client, m = sim
    for raw in (b'00001 StartSession()\n',             # LF without CR
                b'\x80\x81garbage\r\n',                # binary garbage, no tag
                b'00002 Get(X())\rY\r\n',              # CR inside the line
                b'00003GetDMEVersion()\r\n', b'00004 GetDMEVersion\r\n',
                b'00005 GoTo(X(1.2.3))\r\n'):
        n = len(client.received.lines)
        client.send_raw(raw)
        assert wait_lines(client, lambda ls, n=n: len(ls) > n and (
            ls[-1].endswith('%') or ls[-1].startswith('E0000')), 10)
        assert core.wait_idle(10)
    lines = list(client.received.lines)
    assert lines == [
        '00001 &', '00001 ! Error(3, 0007, "StartSession", "Illegal character")', '00001 %',
        'E0000 ! Error(3, 0007, "Line", "Illegal character")',
        '00002 &', '00002 ! Error(3, 0007, "Get", "Illegal character")', '00002 %',
        '00003 &', '00003 ! Error(2, 0002, "Line", "No space at pos. 6")', '00003 %',
        '00004 &', '00004 ! Error(3, 0008, "GetDMEVersion", "Protocol error")', '00004 %',
        '00005 &', '00005 ! Error(3, 0502, "GoTo", "Incorrect arguments")', '00005 %',
    ]
    for ln in lines:
        check_response(ln)
    assert core.error_state and core.counts['malformed'] == 6
    # 'inf' is no number: a bare name where a value belongs
    _dialog('''C: 00006 StartSession()
S: 00006 &
S: 00006 %
C: 00007 Home()
S: 00007 &
S: 00007 %
C: 00008 GoTo(X(inf))
S: 00008 &
S: 00008 ! Error(3, 0502, "GoTo", "Incorrect arguments")
S: 00008 %
''', core, client, m)


def test_get_before_and_after_motion_reads_the_machine(sim) -> None:
    core, client, m = sim
    _dialog(START + """C: 00003 Get(X(), Y(), Z())
S: 00003 &
S: 00003 # X(0), Y(0), Z(-400)
S: 00003 %
""", core, client, m)


def test_match_line() -> None:
    assert match_line('00001 # X(1), Y(*)', '00001 # X(1.0000004), Y(-3.5)', 1e-6)
    assert not match_line('00001 # X(1), Y(*)', '00001 # X(1.00001), Y(-3.5)', 1e-6)
    assert not match_line('00001 # X(1)', '00001 # Y(1)', 1e-6)
    with pytest.raises(ValueError, match=':1:'):
        parse_dialog('X: nonsense')
