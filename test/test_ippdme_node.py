"""ippdme_server on the in-process live stack (no workpiece): AbortE stops a GoTo, a
client that disconnects mid-move stops the machine, the guard's refusal is on
/diagnostics, every line is on ippdme/transcript."""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from conftest import CONFIG

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from cmm_ros.core.model.config_file import load_config  # noqa: E402
from cmm_ros.ippdme.dialog import TcpClient, wait_lines  # noqa: E402
from cmm_ros.ippdme.grammar import check_response  # noqa: E402
from cmm_ros.nodes.ippdme_server import IppdmeServerNode  # noqa: E402
from cmm_ros.nodes.qos import data_qos, diagnostics_qos  # noqa: E402
from cmm_ros.session.measure import live_stack  # noqa: E402

_NUM = r'(-?\d+\.\d+)'


@pytest.fixture(scope='module')
def rig() -> Iterator[tuple[Any, IppdmeServerNode, list[str], list[Any]]]:
    config = load_config(CONFIG)
    shared = [Parameter(k, value=v) for k, v in config.to_parameters().items()]
    # slow travel (5 mm/s): a 40 mm GoTo runs for 8 s, long enough to stop it; but the
    # platform starts 40 mm above the ippdme home, so it goes home at 50 mm/s first
    with live_stack(config, None, rate_hz=250.0, max_speed=0.05) as (stack, nodes):
        node = stack.add(IppdmeServerNode(context=stack.context, parameter_overrides=[
            *shared, Parameter('ippdme.port', value=0),
            Parameter('ippdme.max_speed', value=0.005)]))
        listener = stack.add(rclpy.create_node('ippdme_listener', context=stack.context))
        transcript: list[str] = []
        statuses: list[Any] = []
        listener.create_subscription(String, 'ippdme/transcript',
                                     lambda m: transcript.append(m.data), data_qos())

        def on_diag(msg: DiagnosticArray) -> None:
            statuses.extend(s for s in msg.status if s.name.endswith('ippdme_server'))
        listener.create_subscription(DiagnosticArray, '/diagnostics', on_diag,
                                     diagnostics_qos())
        assert stack.spin_until(lambda: node.machine._point is not None
                                and node.machine._target_pub.get_subscription_count() > 0,
                                30.0)
        _in_thread(stack, node.machine.home)
        done = nodes.interferometer.set_parameters([Parameter('simulator.max_speed',
                                                              value=0.005)])
        assert all(r.successful for r in done) and nodes.interferometer.machine.max_speed == 0.005
        yield stack, node, transcript, statuses


def _in_thread(stack: Any, fn: Callable[[], None], limit: float = 240.0) -> None:
    """Run the client ``fn`` in a thread while this one spins the stack; re-raise."""
    errors: list[BaseException] = []
    done = threading.Event()

    def run() -> None:
        try:
            fn()
        except BaseException as exc:
            errors.append(exc)
        finally:
            done.set()
    threading.Thread(target=run, daemon=True).start()
    assert stack.spin_until(done.is_set, limit), 'client did not finish'
    if errors:
        raise errors[0]


def _tx(c: TcpClient, line: str, timeout: float = 60.0) -> list[str]:
    tag = line[:5]
    n = len(c.received.lines)
    c.send(line)
    assert wait_lines(c, lambda ls: f'{tag} %' in ls[n:], timeout), c.received.lines[n:]
    return [ln for ln in c.received.lines[n:] if ln.startswith(tag)]


def _x(lines: list[str]) -> float:
    m = re.search(rf'X\({_NUM}\)', lines[1])
    assert m, lines
    return float(m.group(1))


def test_abort_stops_a_goto_and_refusals_are_counted(rig) -> None:
    stack, node, transcript, statuses = rig

    def client() -> None:
        c = TcpClient(*node.address)
        try:
            assert _tx(c, '00001 StartSession()') == ['00001 &', '00001 %']
            assert _tx(c, '00002 Home()') == ['00002 &', '00002 %']
            assert _tx(c, 'E0003 OnMoveReportE(Dis(1), X())') == ['E0003 &', 'E0003 %']
            c.send('00004 GoTo(X(40))')
            # the daemon shows the motion; stop it a few mm out
            assert wait_lines(c, lambda ls: any(
                re.fullmatch(rf'E0003 # X\({_NUM}\)', ln) and float(ln[10:-1]) > 3.0
                for ln in ls), 60)
            n = len(c.received.lines)
            c.send('E0005 AbortE()')
            assert wait_lines(c, lambda ls: 'E0005 %' in ls[n:], 60)
            mine = [ln for ln in c.received.lines[n:] if not ln.startswith('E0003')]
            assert mine == ['E0005 &', '00004 ! Error(2, 0006, "GoTo", "Transaction aborted '
                            '(Use ClearAllErrors to Continue)")', '00004 %', 'E0005 %'], mine
            assert _tx(c, '00006 ClearAllErrors()') == ['00006 &', '00006 %']
            x1 = _x(_tx(c, '00007 Get(X())'))
            assert 3.0 < x1 < 30.0, x1     # stopped on the way, far from 40
            # the guard refuses a target outside the volume: 1008, nothing moves
            lines = _tx(c, '00008 GoTo(X(1000))')
            assert lines[1] == ('00008 ! Error(3, 1008, "GoTo", '
                                '"Target position out of machine volume")')
            assert _tx(c, '00009 ClearAllErrors()')[1] == '00009 %'
            assert _tx(c, '00010 StopDaemon(E0003)') == ['00010 &', '00010 %']
            assert abs(_x(_tx(c, '00011 Get(X())')) - x1) < 1e-3
            assert _tx(c, '00012 EndSession()') == ['00012 &', '00012 %']
            for ln in c.received.lines:
                check_response(ln)
        finally:
            c.close()
    _in_thread(stack, client)
    assert node.machine.refusals == 1 and 'outside_frame' in node.machine.last_refusal
    assert stack.spin_until(lambda: 'S: 00012 %' in transcript, 10)
    assert 'C: 00004 GoTo(X(40))' in transcript and 'C: E0005 AbortE()' in transcript
    n0 = len(statuses)
    assert stack.spin_until(lambda: len(statuses) > n0, 10)
    values = {kv.key: kv.value for kv in statuses[-1].values}
    assert values['guard_refusals'] == '1' and 'outside_frame' in values['last_refusal']
    assert values['rejected.outside_frame'] == '1'
    assert int(values['error.0006']) >= 1 and int(values['transactions']) >= 12


def test_a_disconnect_in_the_middle_of_a_move_stops_the_machine(rig) -> None:
    stack, node, _transcript, _statuses = rig
    positions: dict[str, np.ndarray] = {}

    def client() -> None:
        c = TcpClient(*node.address)
        assert _tx(c, '00001 StartSession()')[-1] == '00001 %'
        assert _tx(c, '00002 Home()')[-1] == '00002 %'
        assert _tx(c, 'E0003 OnMoveReportE(Dis(1), Y())')[-1] == 'E0003 %'
        c.send('00004 GoTo(Y(40))')
        assert wait_lines(c, lambda ls: any(
            re.fullmatch(rf'E0003 # Y\({_NUM}\)', ln) and float(ln[10:-1]) > 3.0
            for ln in ls), 60)
        c.close()   # gone mid-move

    _in_thread(stack, client)
    assert stack.spin_until(lambda: node.core.idle() and not node.server.client_connected(),
                            30)
    positions['stop'] = node.machine.position()

    def second() -> None:
        c = TcpClient(*node.address)  # the server listens again, a fresh session
        try:
            assert _tx(c, '00001 StartSession()') == ['00001 &', '00001 %']
            lines = _tx(c, '00002 Get(Y())')
            positions['later'] = np.array([_x([lines[0], lines[1].replace('Y(', 'X(')])])
        finally:
            c.close()
    _in_thread(stack, second)
    y_stop = -positions['stop'][1] * 1e3    # cmm_frame m -> MachineCsy mm
    assert 3.0 < y_stop < 30.0, y_stop
    assert abs(positions['later'][0] - y_stop) < 1e-3   # it stays where it stopped
