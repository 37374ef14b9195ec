"""launch/cmm.launch.py: runs where launch/launch_ros import (ROS installs), else skips."""

from __future__ import annotations

import importlib.util
import os

import pytest
from conftest import REPO

LAUNCH_FILE = REPO / 'launch' / 'cmm.launch.py'


def _missing() -> str | None:
    for mod in ('launch', 'launch_ros', 'ament_index_python'):
        if importlib.util.find_spec(mod) is None:
            return mod
    return None


def test_launch_file_exists_and_names_every_node() -> None:
    text = LAUNCH_FILE.read_text()
    for node in ('interferometer_node', 'kinematics_node', 'workspace_guard_node', 'viz_node'):
        assert f"'{node}'" in text
    assert "'config', 'cmm.yaml'" in text


@pytest.mark.skipif(_missing() is not None,
                    reason=f'{_missing()} is not importable: launch/launch_ros are not on PyPI, '
                           'this test runs on a ROS 2 Jazzy install')
def test_launch_description_has_four_nodes(tmp_path) -> None:
    from launch_ros.actions import Node

    share = tmp_path / 'share' / 'cmm_ros' / 'config'
    share.mkdir(parents=True)
    (share / 'cmm.yaml').write_text((REPO / 'config' / 'cmm.yaml').read_text())
    (tmp_path / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (tmp_path / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'cmm_ros').touch()
    os.environ['AMENT_PREFIX_PATH'] = f'{tmp_path}{os.pathsep}' + os.environ.get(
        'AMENT_PREFIX_PATH', '')
    spec = importlib.util.spec_from_file_location('cmm_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    ld = module.generate_launch_description()
    nodes = [a for a in ld.entities if isinstance(a, Node)]
    assert len(nodes) == 4  # the stack's three nodes and viz_node
