"""Packaging: the node registry is complete and every entry real; the installed console
scripts are the registry's; colcon build of the ament_python package yields the ROS
install layout.

A new node is its module and one entry in cmm_ros/nodes/registry.py: the first tests
fail when a module defines a node the registry lacks, or an entry does not import (its
class, ``main``, ``node_specs``, ``NAME``).
"""

from __future__ import annotations

import ast
import importlib
import importlib.metadata
import inspect
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

from cmm_ros.nodes import registry

EXECUTABLES = (*registry.executables(), 'cmm')


#: The package's base classes of nodes (``cmm_ros.nodes.node_base``): not nodes themselves,
#: a subclass of one is a node as a ``Node`` subclass is.
NODE_BASES = {'GuardedNode', 'StackNode'}


def _defined_nodes() -> set[tuple[str, str]]:
    """(module, class) of every top-level ``Node`` (or node base) subclass in the package,
    read from the source (no import: a module the registry forgot is found even if it
    cannot import)."""
    found = set()
    for path in sorted((REPO / 'cmm_ros').rglob('*.py')):
        module = '.'.join(path.relative_to(REPO).with_suffix('').parts)
        for stmt in ast.parse(path.read_text()).body:
            if isinstance(stmt, ast.ClassDef) and stmt.name not in NODE_BASES and any(
                    (b.id if isinstance(b, ast.Name) else getattr(b, 'attr', None))
                    in {'Node', *NODE_BASES} for b in stmt.bases):
                found.add((module, stmt.name))
    return found


def test_every_node_in_the_package_is_in_the_registry() -> None:
    defined = _defined_nodes()
    registered = {(n.module, n.cls) for n in registry.NODES.values()}
    assert any(m.startswith('cmm_ros.nodes.') for m, _ in defined)
    assert not defined - registered, f'nodes missing from the registry: {defined - registered}'
    assert not registered - defined, f'registry entries with no such class: {registered - defined}'


def test_every_registry_entry_imports_with_its_main_and_specs() -> None:
    rclpy_node = pytest.importorskip('rclpy.node').Node
    from cmm_ros.nodes.params import ParamSpec
    for info in registry.NODES.values():
        module = importlib.import_module(info.module)
        cls = registry.node_class(info.name)
        assert issubclass(cls, rclpy_node), info
        if info.executable:
            assert callable(module.main) and module.NAME == info.name, info
        else:  # a library node: its default node name is the registry's
            assert inspect.signature(cls).parameters['node_name'].default == info.name, info
        if info.params:
            specs = module.node_specs()
            assert specs and all(isinstance(s, ParamSpec) for s in specs), info
        else:
            assert not hasattr(module, 'node_specs'), f'{info.name}: node_specs not tabled'
        assert not info.launched or info.executable, info


def test_installed_console_scripts_are_the_registrys() -> None:
    """`pip install -e .` (make venv) installed what setup.py derives from the registry;
    after adding a node: `.venv/bin/pip install -e . --no-deps --no-build-isolation`."""
    from cmm_ros.nodes import EXECUTABLES as guarded
    scripts = {e.name: e.value for e in importlib.metadata.distribution('cmm_ros').entry_points
               if e.group == 'console_scripts'}
    wanted = {n.name: f'{n.module}:main' for n in registry.NODES.values() if n.executable}
    assert scripts == {'cmm': 'cmm_ros.cli:main', **wanted}, 'reinstall: pip install -e .'
    # the start-up signal guard (nodes.runner) knows every node executable installed
    assert set(guarded) == set(wanted)
    for name in scripts:
        assert Path(sys.executable).with_name(name).is_file(), name


@pytest.fixture(scope='module')
def install(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp('colcon')
    colcon = Path(sys.executable).with_name('colcon')
    proc = subprocess.run(
        [str(colcon), '--log-base', str(base / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install')],
        cwd=base, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return base / 'install' / 'cmm_ros'


def test_layout(install: Path) -> None:
    for exe in EXECUTABLES:
        path = install / 'lib' / 'cmm_ros' / exe
        assert path.is_file() and os.access(path, os.X_OK), path
    assert (install / 'share' / 'cmm_ros' / 'config' / 'cmm.yaml').is_file()
    assert (install / 'share' / 'cmm_ros' / 'launch' / 'cmm.launch.py').is_file()
    # the loopback-only Fast DDS profile every executable loads (docs/security.md)
    assert (install / 'share' / 'cmm_ros' / 'config' / 'fastdds' / 'loopback.xml').is_file()
    share = install / 'share' / 'cmm_ros' / 'config'
    assert (share / 'artifacts' / 'ball_plate_5x5_20mm.yaml').is_file()
    assert (share / 'artifacts' / 'validation_cube_3x3x3_35mm.yaml').is_file()
    assert (share / 'plans' / 'ball_plate_5_placements.yaml').is_file()
    for name in ('reference_sphere', 'ring_gauge', 'gauge_block', 'test_part'):
        assert (share / 'workpieces' / f'{name}.yaml').is_file(), name
    assert (share / 'foxglove' / 'cmm_layout.json').is_file()
    assert (install / 'share' / 'cmm_ros' / 'package.xml').is_file()
    assert (install / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'cmm_ros').is_file()


def test_installed_executable_runs_from_the_install(install: Path) -> None:
    site = next((install / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, PYTHONPATH=str(site))
    proc = subprocess.run([str(install / 'lib' / 'cmm_ros' / 'kinematics_node'), '--help'],
                          capture_output=True, text=True, timeout=30, env=env)
    assert proc.returncode == 0, proc.stderr
    assert 'usage: kinematics_node' in proc.stdout
    # the package imported is the installed copy, not the source tree
    proc = subprocess.run([sys.executable, '-c', 'import cmm_ros.nodes, sys; '
                           'print(cmm_ros.nodes.__file__)'],
                          capture_output=True, text=True, timeout=30, env=env, cwd=install)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().startswith(str(site)), proc.stdout
    # and it finds the installed loopback profile (share/cmm_ros/config/fastdds)
    proc = subprocess.run([sys.executable, '-c', 'from cmm_ros.nodes.network import '
                           'loopback_profile; print(loopback_profile())'],
                          capture_output=True, text=True, timeout=30,
                          env={k: v for k, v in env.items() if k != 'AMENT_PREFIX_PATH'},
                          cwd=install)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(install / 'share' / 'cmm_ros' / 'config' / 'fastdds'
                                      / 'loopback.xml'), proc.stdout


def test_env_script_puts_venv_and_install_on_the_ament_index(install: Path) -> None:
    """After `make colcon`, `. ./env.sh` lets ament_index find the Jazzy wheels and cmm_ros."""
    script = (
        f'. {REPO / "env.sh"} && {sys.executable} -c "'
        'from ament_index_python.packages import get_package_share_directory as g; '
        "print(g('geometry_msgs')); print(g('visualization_msgs')); print(g('cmm_ros'))\"")
    env = {k: v for k, v in os.environ.items() if k != 'AMENT_PREFIX_PATH'}
    env['CMM_INSTALL'] = str(install.parent)
    proc = subprocess.run(['bash', '-c', script], capture_output=True, text=True, env=env,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    geometry, viz, cmm = proc.stdout.split()
    assert Path(geometry, 'msg', 'Point.msg').is_file()
    assert Path(viz, 'msg', 'MarkerArray.msg').is_file()
    assert Path(cmm) == install / 'share' / 'cmm_ros'


def test_installed_cmm_finds_artifacts_in_the_share_directory(install: Path, tmp_path) -> None:
    """`cmm calibration-plan` from the colcon install, far from the source tree."""
    site = next((install / 'lib').glob('python3*/site-packages'))
    env = {k: v for k, v in os.environ.items() if k != 'AMENT_PREFIX_PATH'}
    env['PYTHONPATH'] = str(site)
    out = tmp_path / 'plan.yaml'
    proc = subprocess.run([str(install / 'lib' / 'cmm_ros' / 'cmm'), 'calibration-plan',
                           '--out', str(out)], capture_output=True, text=True, timeout=120,
                          env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and 'point' in out.read_text()
    proc = subprocess.run([sys.executable, '-c', 'from cmm_ros._share import config_dir; '
                           'print(config_dir())'], capture_output=True, text=True,
                          timeout=30, env=env, cwd=tmp_path)
    assert Path(proc.stdout.strip()) == install / 'share' / 'cmm_ros' / 'config'
