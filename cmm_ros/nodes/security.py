"""Refuse DDS security that the installed Fast DDS cannot enforce, before ``rclpy.init``.

The PyPI Fast DDS (``ros-fastrtps`` 2.14.5) is built without its DDS-Security plugins;
a node given an SROS2 enclave there dies inside ``rclpy.init`` with a traceback, or,
with ``ROS_SECURITY_STRATEGY`` permissive, runs *unsecured*. :func:`check_security`
detects the request (``ROS_SECURITY_ENABLE=true``, ``ROS_SECURITY_ENCLAVE_OVERRIDE`` or
``--enclave`` in the ROS arguments) and looks for the builtin plugins' class ids in the
Fast DDS shared library that rmw_fastrtps will load; without them it raises with one
line. On a ROS 2 install whose Fast DDS has the plugins it does nothing and rcl
enforces the enclave (docs/security.md).
"""

from __future__ import annotations

import mmap
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ['SecurityUnavailable', 'security_requested', 'fastdds_library',
           'fastdds_has_security', 'check_security']

# class id of the builtin authentication plugin; present in every Fast DDS built with
# -DSECURITY=ON (it is the value matched in the participant's property list)
_PLUGIN_MARK = b'dds.sec.auth.builtin.PKI-DH'


class SecurityUnavailable(RuntimeError):
    """Security was requested but cannot be enforced here."""


def security_requested(environ: Mapping[str, str], ros_args: Sequence[str] = ()) -> str | None:
    """Why security is requested (for the message), or None when it is not."""
    if environ.get('ROS_SECURITY_ENABLE', '') == 'true':
        return 'ROS_SECURITY_ENABLE=true'
    if environ.get('ROS_SECURITY_ENCLAVE_OVERRIDE'):
        return f'ROS_SECURITY_ENCLAVE_OVERRIDE={environ["ROS_SECURITY_ENCLAVE_OVERRIDE"]}'
    args = list(ros_args)
    if '--ros-args' in args:
        tail = args[args.index('--ros-args') + 1:]
        for i, a in enumerate(tail):
            if a in ('-e', '--enclave') and i + 1 < len(tail):
                return f'--enclave {tail[i + 1]}'
    return None


def fastdds_library(environ: Mapping[str, str] | None = None) -> Path | None:
    """The Fast DDS shared library rmw_fastrtps would load, or None if not found."""
    env = os.environ if environ is None else environ
    dirs = [Path(p) for p in env.get('LD_LIBRARY_PATH', '').split(os.pathsep) if p]
    dirs += [Path(p) / 'lib' for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    dirs += [Path(sys.prefix) / 'lib', Path(sys.base_prefix) / 'lib']
    for d in dirs:
        for name in ('libfastrtps.so', 'libfastdds.so'):
            if (d / name).exists():
                return (d / name).resolve()
    return None


def fastdds_has_security(lib: Path) -> bool:
    """Whether the Fast DDS library at ``lib`` holds the builtin security plugins."""
    with open(lib, 'rb') as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        return m.find(_PLUGIN_MARK) >= 0


def check_security(environ: Mapping[str, str] | None = None,
                   ros_args: Sequence[str] = ()) -> None:
    """Raise :class:`SecurityUnavailable` if security is requested but impossible here."""
    env = os.environ if environ is None else environ
    why = security_requested(env, ros_args)
    if why is None:
        return
    if env.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') not in ('rmw_fastrtps_cpp',
                                                                   'rmw_fastrtps_dynamic_cpp'):
        return  # another middleware: rcl decides
    lib = fastdds_library(env)
    if lib is None or fastdds_has_security(lib):
        return  # cannot tell (let rcl decide) or supported
    raise SecurityUnavailable(
        f'DDS security requested ({why}) but this Fast DDS ({lib}) is built without its '
        'security plugins, so the enclave cannot be enforced; unset it or use a ROS 2 '
        'install built with security (docs/security.md)')
