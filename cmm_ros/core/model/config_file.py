"""ROS 2 parameter files -> :class:`~cmm_ros.core.model.config.CmmConfig`.

:func:`read_ros_parameters` merges a file's ``/**`` section with one node's section, the
way rcl does, and refuses a key no node of the stack declares; :func:`load_config` turns
a file (or a preset) into the configuration (:mod:`cmm_ros.core.model.config`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..yaml_io import read_yaml
from .config import CmmConfig, ConfigError, config_from_parameters
from .geometry import GeometryError
from .parameter_names import NODE_PARAMETERS, is_declared

__all__ = ['read_ros_parameters', 'load_config']


def read_ros_parameters(path: str | Path, node_name: str | None = None, *,
                        check_names: bool = True) -> dict[str, Any]:
    """Read a ROS 2 parameters YAML file into a flat dictionary.

    Merges the ``/**`` section with the section of ``node_name`` (if given), the way
    rcl does.

    Parameters
    ----------
    path : path
    node_name : str, optional
    check_names : bool
        Refuse a key that no node of the stack declares (in the merged sections and in
        the section of any of the stack's nodes): rclpy would silently ignore it, so a
        typo (``geometry.l_maxx``, ``guard.sigma_mx``) would go unnoticed
        (:mod:`cmm_ros.core.model.parameter_names`).

    Raises
    ------
    ConfigError
        With the file name, for malformed files and unknown keys (named).
    """
    path = Path(path)
    doc = read_yaml(path, 'parameters file', ConfigError)
    if not isinstance(doc, dict):
        raise ConfigError(f'parameters file {path} must map node names to ros__parameters')
    flat: dict[str, Any] = {}
    for section, body in doc.items():
        if section != '/**' and (node_name is None or section.lstrip('/') != node_name):
            continue
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            raise ConfigError(f'parameters file {path}: section {section!r} has no '
                              'ros__parameters mapping')
        flat.update(_flatten(body['ros__parameters']))
    if check_names:
        _check_names(path, doc)
    if not flat:
        raise ConfigError(f"parameters file {path} has no '/**' ros__parameters section")
    return flat


def _check_names(path: Path, doc: Mapping[str, Any]) -> None:
    """ConfigError naming the first key of a stack section that no node declares."""
    ours = set(NODE_PARAMETERS) - {'shared'}
    for section, body in doc.items():
        node = str(section).rsplit('/', 1)[-1]
        if section != '/**' and node not in ours:
            continue  # another package's node: not ours to judge
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            raise ConfigError(f'parameters file {path}: section {section!r} has no '
                              'ros__parameters mapping')
        for key in _flatten(body['ros__parameters']):
            if not is_declared(key):
                raise ConfigError(f'parameters file {path}: unknown parameter {key!r} in '
                                  f'section {section!r}: no node of cmm_ros declares it '
                                  '(a typo? declared names: docs/nodes.md)')


def _flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def load_config(path: str | Path | None = None, *, preset_name: str | None = None) -> CmmConfig:
    """Load the configuration from a parameters file, a preset, or the defaults.

    Parameters
    ----------
    path : path, optional
        ROS 2 parameters file. With neither argument, the ``design`` preset and the
        source's tolerances with k = 3.
    preset_name : str, optional
        Named preset (overrides the file's ``preset`` key).
    """
    params: dict[str, Any] = read_ros_parameters(path) if path is not None else {}
    if preset_name is not None:
        params = {k: v for k, v in params.items() if not k.startswith('geometry.')}
        params['preset'] = preset_name
    name = None if path is None else (preset_name or params.get('preset') or Path(path).name)
    try:
        return config_from_parameters(params, name=name)
    except GeometryError as exc:
        where = f' in {path}' if path is not None else ''
        raise ConfigError(f'{exc}{where}') from exc
