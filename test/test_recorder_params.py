"""session_recorder and bag_replay as first-class nodes (issue 15 item 5): read-only ROS
parameters with descriptions and ranges, the command-line forms equal to ``--ros-args -p``,
``run_node`` as their main, and a Ctrl-C while the recorder is still starting up."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _faults import Proc, exe, ros_env
from conftest import wait_for

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cmm_ros.bag.reader import bag_info, read_joint_states  # noqa: E402
from cmm_ros.nodes import recorder_node, replay_node  # noqa: E402
from cmm_ros.nodes.params import ParameterError, ParamSpec  # noqa: E402
from cmm_ros.nodes.qos import data_qos  # noqa: E402
from cmm_ros.nodes.tool_params import ToolParameters, spec_overrides  # noqa: E402

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / 'bags' / 'sample.mcap'


def _context(*ros_args: str) -> object:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['test', '--ros-args', *ros_args])
    return ctx


# ---------------------------------------------------------------- ToolParameters

SPECS = [ParamSpec('n', 3, 'a count', '', 1, 10), ParamSpec('x', 0.5, 'a period', 's', 0.0, 1.0),
         ParamSpec('mode', 'a', 'a mode', choices=('a', 'b')),
         ParamSpec('names', [], 'names (empty: all)'), ParamSpec('flag', False, 'a flag')]


def test_tool_parameters_read_only_typed_with_descriptions() -> None:
    ctx = _context('-p', 'x:=1', '-p', 'names:=[p, q]')  # an integer for a double: 1.0
    try:
        node = Node('tool_params', context=ctx)
        params = ToolParameters(node, SPECS)
        assert params.values == {'n': 3, 'x': 1.0, 'mode': 'a', 'names': ['p', 'q'],
                                 'flag': False}
        for name in ('n', 'x', 'mode', 'names', 'flag'):
            d = node.describe_parameter(name)
            assert d.read_only and d.description, name
        assert node.describe_parameter('x').floating_point_range[0].to_value == 1.0
        assert 'one of: a, b' in node.describe_parameter('mode').description
        assert not node.set_parameters([Parameter('n', value=4)])[0].successful
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize('arg, match', [
    ('n:=0', 'n'), ('x:=2.0', 'x'), ('mode:=c', 'mode must be one of'),
    ('n:=three', 'n'), ('flag:=1', 'flag')])
def test_tool_parameters_refuse_bad_values_naming_them(arg, match) -> None:
    ctx = _context('-p', arg)
    try:
        node = Node('tool_params_bad', context=ctx)
        with pytest.raises(ParameterError, match=match):
            ToolParameters(node, SPECS)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_spec_overrides_are_typed_and_refuse_unknown_names() -> None:
    got = spec_overrides(SPECS, {'n': 4, 'x': 1, 'names': ('a',), 'flag': None})
    assert [(p.name, p.type_, p.value) for p in got] == [
        ('n', Parameter.Type.INTEGER, 4), ('x', Parameter.Type.DOUBLE, 1.0),
        ('names', Parameter.Type.STRING_ARRAY, ['a'])]
    with pytest.raises(ParameterError, match='nope: no such parameter'):
        spec_overrides(SPECS, {'nope': 1})
    with pytest.raises(ParameterError, match='list of strings'):
        spec_overrides(SPECS, {'names': 'a'})


# ---------------------------------------------------------------- CLI forms == --ros-args

def test_recorder_cli_forms_equal_ros_parameters(tmp_path) -> None:
    out_a, out_b = tmp_path / 'a.mcap', tmp_path / 'b.mcap'
    cli = recorder_node.cli_overrides([str(out_a), '--topics', 'joint_states',
                                       'foo:std_msgs/msg/String', '--depth', '7',
                                       '--flush-period', '0.25', '--compression', 'lz4'])
    ctx_a = _context()
    ctx_b = _context('-p', f'output:={out_b}', '-p',
                     "topics:=['joint_states', 'foo:std_msgs/msg/String']",
                     '-p', 'qos.depth:=7', '-p', 'flush_period:=0.25', '-p', 'compression:=lz4')
    try:
        a = recorder_node.SessionRecorder(parameter_overrides=cli, context=ctx_a)
        b = recorder_node.SessionRecorder(context=ctx_b)
        va, vb = dict(a.params.values), dict(b.params.values)
        assert va.pop('output') == str(out_a) and vb.pop('output') == str(out_b)
        assert va == vb == {'topics': ['joint_states', 'foo:std_msgs/msg/String'],
                            'overwrite': False, 'config': '', 'flush_period': 0.25,
                            'qos.depth': 7, 'compression': 'lz4'}
        assert a._depth == b._depth == 7 and set(a._types) == set(b._types) == {
            '/joint_states', '/foo'}
        a.destroy_node()
        b.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx_a)
        rclpy.try_shutdown(context=ctx_b)
    assert bag_info(out_a).complete and bag_info(out_b).complete


def test_recorder_python_arguments_override_parameters(tmp_path) -> None:
    ctx = _context('-p', f'output:={tmp_path / "ros.mcap"}', '-p', 'qos.depth:=5')
    try:
        rec = recorder_node.SessionRecorder(tmp_path / 'py.mcap', ['joint_states'],
                                            context=ctx)
        assert rec.path == tmp_path / 'py.mcap' and rec._depth == 5   # depth from -p
        assert rec.get_parameter('output').value == str(tmp_path / 'py.mcap')
        rec.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert not (tmp_path / 'ros.mcap').exists()


def test_replay_cli_forms_equal_ros_parameters() -> None:
    cli = replay_node.cli_overrides([str(SAMPLE), '--topics', 'joint_states', '--rate', '2',
                                     '--start', '1.5', '--loop', '--max-gap', '0.5',
                                     '--wait-for-subscribers', '1', '--progress', '0'])
    ctx_a = _context()
    ctx_b = _context('-p', f'bag:={SAMPLE}', '-p', 'topics:=[joint_states]',
                     '-p', 'rate:=2', '-p', 'start_offset:=1.5', '-p', 'loop:=true',
                     '-p', 'max_gap:=0.5', '-p', 'wait_for_subscribers:=1', '-p', 'progress:=0')
    try:
        a = replay_node.BagReplay(parameter_overrides=cli, autostart=False, context=ctx_a)
        b = replay_node.BagReplay(autostart=False, context=ctx_b)
        assert a.params.values == b.params.values
        assert a.params.values['rate'] == 2.0 and a.params.values['loop'] is True
        for r in (a, b):
            assert r.topics == ['/joint_states'] and r.rate == 2.0 and r.loop
            assert r.max_gap_ns == 500_000_000 and r.wait_for_subscribers == 1
            assert r.progress == 0.0
        a.destroy_node()
        b.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx_a)
        rclpy.try_shutdown(context=ctx_b)


@pytest.mark.parametrize('argv, needle', [
    ([], 'bag_replay: invalid parameter bag: no bag given'),
    ([str(SAMPLE), '--progress', '-1'], 'bag_replay: invalid parameter progress'),
    (['--ros-args', '-p', f'bag:={SAMPLE}', '-p', 'rate:=0.0'],
     'bag_replay: invalid parameter rate'),
    (['--ros-args', '-p', f'bag:={SAMPLE}', '-p', 'topics:=[nope]'],
     'bag_replay: error: ' + str(SAMPLE) + ' has no topic'),
    (['--ros-args', '-p', f'bag:={SAMPLE}', '-p', 'rte:=2.0'],
     'bag_replay: invalid parameter rte: unknown parameter'),
], ids=['no_bag', 'negative_progress', 'zero_rate', 'unknown_topic', 'typo'])
def test_replay_bad_parameters_one_line_exit_2(argv, needle) -> None:
    res = subprocess.run([exe('bag_replay'), *argv], capture_output=True, text=True,
                         timeout=60, env=ros_env())
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and 'Traceback' not in res.stderr, res.stderr
    assert len(lines) == 1 and lines[0].startswith(needle), lines


def test_replay_executable_with_ros_parameters_only() -> None:
    res = subprocess.run([exe('bag_replay'), '--ros-args', '-p', f'bag:={SAMPLE}', '-p',
                          'rate:=50', '-p', 'topics:=[joint_states]'], capture_output=True,
                         text=True, timeout=60, env=ros_env())
    assert res.returncode == 0, res.stderr
    n = bag_info(SAMPLE).topics['/joint_states'].count
    assert f'bag_replay: /joint_states: published {n} (' in res.stderr, res.stderr


@pytest.mark.multiprocess
def test_recorder_executable_with_ros_parameters_only(ros_context, tmp_path) -> None:
    """``session_recorder --ros-args -p output:=... -p topics:=[...]`` records (the form
    ``ros2 run cmm_ros session_recorder`` takes); SIGINT finishes the file, exit 0."""
    path = tmp_path / 'ros_args.mcap'
    proc = Proc([exe('session_recorder'), '--ros-args', '-p', f'output:={path}',
                 '-p', 'topics:=[joint_states]', '-p', 'flush_period:=0.05'],
                tmp_path / 'rec.log')
    node = Node('ros_args_source', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    spin = lambda: ex.spin_once(timeout_sec=0.02)  # noqa: E731
    try:
        pub = node.create_publisher(JointState, 'joint_states', data_qos())
        wait_for(lambda: pub.get_subscription_count() == 1, 30.0, spin, 'recorder matched')
        for i in range(20):
            m = JointState(name=['leg_1', 'leg_2', 'leg_3'], position=[0.4 + i * 1e-6, 0.4, 0.4])
            m.header.stamp.sec = 1 + i
            pub.publish(m)

        def recorded() -> bool:   # flushed every 0.05 s: readable before the footer
            try:
                return len(read_joint_states(path, recover=True)) == 20
            except Exception:   # noqa: BLE001 - a chunk being written
                return False
        wait_for(recorded, 30.0, spin, '20 messages in the file')
    finally:
        status = proc.stop(signal.SIGINT)
        ex.shutdown()
        node.destroy_node()
    out = proc.output()
    assert status == 0 and 'Traceback' not in out, out
    assert 'session_recorder: lost 0 messages' in out and 'wrote' in out, out
    assert len(read_joint_states(path)) == 20 and bag_info(path).complete


# ---------------------------------------------------------------- Ctrl-C at start-up

_SCRIPT = textwrap.dedent('''
    import dataclasses, signal, sys
    from cmm_ros.nodes import recorder_node as r, run_node
    where = sys.argv[1]

    def factory(**kw):
        signal.raise_signal(signal.SIGINT)   # Ctrl-C while the recorder is starting up
        return r.SessionRecorder(**kw)

    def cli(argv):
        signal.raise_signal(signal.SIGINT)   # Ctrl-C before rclpy.init
        return r.cli_overrides(argv)

    hooks = r.HOOKS if where == 'construction' else dataclasses.replace(r.HOOKS, cli=cli)
    make = factory if where == 'construction' else r.SessionRecorder
    sys.exit(run_node(make, ['session_recorder', sys.argv[2], '--topics', 'joint_states'],
                      prog='session_recorder', description='', hooks=hooks))
''')


def test_sigint_during_recorder_construction_finishes_the_file(tmp_path) -> None:
    """The signal arrives before the node exists or has matched anything: the node is
    built, not spun, and shut down; the file is complete; no traceback (issue 15)."""
    path = tmp_path / 'early.mcap'
    res = subprocess.run([sys.executable, '-c', _SCRIPT, 'construction', str(path)],
                         capture_output=True, text=True, timeout=60, env=ros_env())
    assert res.returncode == 0 and 'Traceback' not in res.stderr, res.stderr
    assert 'session_recorder: lost 0 messages' in res.stdout, res.stdout
    assert f'session_recorder: wrote {path}: /joint_states 0' in res.stderr, res.stderr
    info = bag_info(path)
    assert info.complete and info.topics['/tf_static'].count == 1


def test_sigint_before_rclpy_init_is_one_line(tmp_path) -> None:
    path = tmp_path / 'never.mcap'
    res = subprocess.run([sys.executable, '-c', _SCRIPT, 'cli', str(path)],
                         capture_output=True, text=True, timeout=60, env=ros_env())
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 128 + signal.SIGINT, res.stderr
    assert lines == ['session_recorder: interrupted (SIGINT) before the node started'], lines
    assert not path.exists()


@pytest.mark.multiprocess
def test_sigint_of_the_executable_as_its_file_appears(tmp_path) -> None:
    """The real ``session_recorder``, SIGINT as soon as its output file exists (while it
    is still being built, before any publisher exists): whatever the moment, the file is
    finished, exit 0, no traceback."""
    path = tmp_path / 'early_exe.mcap'
    proc = subprocess.Popen([exe('session_recorder'), str(path), '--topics', 'joint_states'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ros_env())
    try:
        wait_for(path.exists, 30.0, what='the output file')
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0 and 'Traceback' not in err, err
    assert 'session_recorder: lost 0 messages' in out and f'wrote {path}' in err, (out, err)
    assert bag_info(path).complete
