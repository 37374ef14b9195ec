"""The one parameter table: docs/nodes.md tables, core.model.parameter_names and config/cmm.yaml
follow the node specs; keys no node declares are refused (cmm commands and nodes)."""

from __future__ import annotations

import subprocess

import pytest
import yaml
from _faults import exe, ros_env
from conftest import CONFIG

from cmm_ros.core.model import parameter_names
from cmm_ros.core.model.config import ConfigError
from cmm_ros.core.model.config_file import load_config, read_ros_parameters

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402

from cmm_ros.cli import main as cmm  # noqa: E402
from cmm_ros.nodes import param_table, registry  # noqa: E402
from cmm_ros.nodes.kinematics_node import KinematicsNode  # noqa: E402
from cmm_ros.nodes.params import ParameterError, ParamSpec  # noqa: E402

#: The launched nodes (they start with their defaults; the tools need a file).
NODE_CLASSES = {name: registry.node_class(name) for name in registry.launched()}
TYPOS = [('geometry.l_maxx', 0.5), ('guard.sigma_mx', 0.002)]


# ------------------------------------------------------------------ generated parts
def test_docs_tables_are_the_generated_ones() -> None:
    text = param_table.DOCS.read_text()
    assert param_table.render_docs(text) == text, \
        'docs/nodes.md is out of date: python -m cmm_ros.nodes.param_table --write'
    for name, table in param_table.tables().items():
        assert f'<!-- params:{name} -->\n{table}<!-- /params -->' in text


def test_names_module_is_the_generated_one() -> None:
    assert param_table.NAMES_MODULE.read_text() == param_table.render_names_module(), \
        'cmm_ros/core/model/parameter_names.py is out of date: ' \
        'python -m cmm_ros.nodes.param_table --write'
    assert param_table.main(['--check']) == 0


def test_render_docs_refuses_unknown_or_missing_markers() -> None:
    text = param_table.DOCS.read_text()
    with pytest.raises(ValueError, match='params:nope'):
        param_table.render_docs(text + '<!-- params:nope -->\n<!-- /params -->\n')
    with pytest.raises(ValueError, match='viz_node'):
        param_table.render_docs(text.replace('<!-- params:viz_node -->', ''))


def test_rendered_rows_keep_type_default_range_and_meaning() -> None:
    table = param_table.render_table([
        ParamSpec('a.b', 1e-6, 'the meaning', 'm', 0.0, 1e-2, read_only=True, doc='More.'),
        ParamSpec('c', [0.0, 2.0943951023931953], 'angles', 'rad', -6.283185307179586,
                  6.283185307179586, safety=True),
        ParamSpec('d', 'x', 'a | choice', choices=('x', 'y')),
        ParamSpec('e', None, 'unset array')])
    rows = table.splitlines()[2:]
    assert rows[0] == '| `a.b` | double | 1e-6 | [0.0, 0.01] m, read-only | the meaning. More. |'
    assert rows[1] == '| `c` | double[2] | [0.0, 2pi/3] | each [-2pi, 2pi] rad, locked | angles |'
    assert rows[2] == '| `d` | string | `x` | `x`, `y` | a \\| choice |'
    assert rows[3] == '| `e` | double[] | unset | - | unset array |'


def test_table_is_what_the_nodes_declare(ros_context) -> None:
    shared = [s.name for s in param_table.shared()]
    for name, cls in NODE_CLASSES.items():
        node = cls(context=ros_context)
        try:
            own = [s.name for s in param_table.node_specs(name)]
            assert list(node.params.specs) == [shared[0], shared[1], *shared[2:], *own]
            declared = set(node.list_parameters([], 0).names)
            assert declared == {*shared, *own, *param_table.ROS_PARAMETERS}, name
            assert set(parameter_names.NODE_PARAMETERS[name]) == set(own)
        finally:
            node.destroy_node()


def test_config_yaml_keys_are_declared_with_their_types_and_defaults() -> None:
    specs = {s.name: s for s in param_table.shared()}
    for node in param_table.NODES:
        specs.update({s.name: s for s in param_table.node_specs(node)})
    doc = yaml.safe_load(CONFIG.read_text())
    assert list(doc) == ['/**']
    values = read_ros_parameters(CONFIG)
    assert values
    for key, value in values.items():
        assert key in specs, f'{key} in config/cmm.yaml is declared by no node'
        default = specs[key].default
        assert type(value) is type(default), (key, value, default)
        if isinstance(default, list):
            assert [type(v) for v in value] == [type(v) for v in default], key
        specs[key].check(value)
        assert value == default, f'{key}: config/cmm.yaml {value!r} != spec default {default!r}'
    # the operator's overrides are not configuration: not in the shipped file
    shared_keys = {s.name for s in param_table.shared()} - {
        'allow_live_changes', 'tolerance.covariance', 'tolerance.allow_implausible_covariance'}
    assert shared_keys <= set(values), shared_keys - set(values)


# ------------------------------------------------------------------ unknown keys
def _bad_file(tmp_path, key, value, section='/**'):
    path = tmp_path / 'bad.yaml'
    text = CONFIG.read_text()
    if section == '/**':
        text += f'    {key}: {value!r}\n'
    else:
        text += f'{section}:\n  ros__parameters:\n    {key}: {value!r}\n'
    path.write_text(text)
    return path


@pytest.mark.parametrize('key, value', TYPOS)
def test_read_ros_parameters_and_load_config_name_an_unknown_key(tmp_path, key, value) -> None:
    path = _bad_file(tmp_path, key, value)
    with pytest.raises(ConfigError, match=f"unknown parameter '{key}'"):
        read_ros_parameters(path)
    with pytest.raises(ConfigError, match=f"unknown parameter '{key}'"):
        load_config(path)
    assert read_ros_parameters(path, check_names=False)[key] == value
    node_section = _bad_file(tmp_path, key, value, section='/cmm/kinematics_node')
    with pytest.raises(ConfigError, match=key):
        read_ros_parameters(node_section)
    foreign = _bad_file(tmp_path, key, value, section='/foxglove_bridge')
    assert key not in read_ros_parameters(foreign)      # another package's node: not judged


@pytest.mark.parametrize('key, value', TYPOS)
def test_cmm_command_exits_2_with_one_line(tmp_path, capsys, key, value) -> None:
    path = _bad_file(tmp_path, key, value)
    assert cmm(['ik', '--point', '0', '0', '0.4', '--config', str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == ''
    assert len(err.strip().splitlines()) == 1 and key in err and err.startswith('cmm ik: error:')
    assert cmm(['ik', '--point', '0', '0', '0.4', '--config', str(CONFIG)]) == 0


@pytest.mark.parametrize('key, value', TYPOS)
def test_node_refuses_an_unknown_override(ros_context, key, value) -> None:
    with pytest.raises(ParameterError, match=f'{key}: unknown parameter'):
        KinematicsNode(context=ros_context, parameter_overrides=[Parameter(key, value=value)])


def test_node_accepts_keys_another_node_declares(ros_context) -> None:
    node = KinematicsNode(context=ros_context, parameter_overrides=[
        Parameter('guard.sigma_max', value=1e-6), Parameter('simulator.seed', value=3),
        Parameter('use_sim_time', value=False)])
    try:
        assert not node.has_parameter('guard.sigma_max')
    finally:
        node.destroy_node()


@pytest.mark.multiprocess
@pytest.mark.parametrize('key, value', TYPOS)
def test_executable_logs_error_and_exits_2(tmp_path, key, value) -> None:
    path = _bad_file(tmp_path, key, value)
    res = subprocess.run([exe('kinematics_node'), '--ros-args', '--params-file', str(path)],
                         capture_output=True, text=True, timeout=60, env=ros_env())
    assert res.returncode == 2, res.stderr
    assert 'Traceback' not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f'kinematics_node: invalid parameter {key}: unknown parameter')


def test_config_dict_round_trip_uses_the_shared_names() -> None:
    import numpy as np

    from cmm_ros.core.model.config import CmmConfig, config_from_parameters
    shared = {s.name: s for s in param_table.shared()}
    cfg = CmmConfig(convention='rectangular')
    params = cfg.to_parameters()
    probe = {n for n in shared if n.startswith('probe.')}  # the touch probe, not the machine
    # (the acceptance flag of an implausible covariance is a node's choice, not the machine's)
    assert set(params) == set(shared) - {'allow_live_changes', 'tolerance.covariance',
                                         'tolerance.allow_implausible_covariance'} - probe
    for key, value in params.items():
        assert value == shared[key].default, key       # the live defaults are the specs'
    assert config_from_parameters(params) == cfg
    full = cfg.with_covariance(np.diag(cfg.sigma ** 2) * 1.5)
    assert 'tolerance.covariance' in full.to_parameters()
    back = config_from_parameters(full.to_parameters())
    np.testing.assert_array_equal(back.covariance, full.covariance)


def test_missing_rclpy_overrides_attribute_is_loud() -> None:
    from types import SimpleNamespace

    from cmm_ros.nodes.rclpy_adapter import AdapterError, parameter_overrides
    with pytest.raises(AdapterError, match='_parameter_overrides'):
        parameter_overrides(SimpleNamespace())
