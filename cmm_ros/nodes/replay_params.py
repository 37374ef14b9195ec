"""``bag_replay``'s parameters and their command-line forms.

:func:`node_specs`: every setting of :class:`~cmm_ros.nodes.replay_node.BagReplay`, a
read-only ROS parameter (docs/nodes.md); :func:`cli_overrides`: the executable's flags
(``bag_replay BAG --rate 2 --loop ...``, generated from the specs) as parameter overrides,
``bag_replay BAG --rate 2`` = ``bag_replay --ros-args -p bag:=BAG -p rate:=2.0``; and the
node's constructor arguments as overrides. ROS-free but for the ``Parameter`` type.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.parameter import Parameter

from ..bag.reader import DEFAULT_LIMITS
from ..bag.scan import Limits
from .params import ParameterError, ParamSpec
from .tool_params import spec_overrides, spec_parser, spec_values

__all__ = ['NAME', 'node_specs', 'cli_overrides']

NAME = 'bag_replay'
#: What ``bag_replay --help`` says it does, and its exit statuses.
DESCRIPTION = ('Republish a session bag with its timing and QoS. Command topics '
               '(target/request, target/accepted) are not replayed unless '
               '--include-commands. Every option is also a ROS parameter: bag_replay '
               'BAG --rate 2 = bag_replay --ros-args -p bag:=BAG -p rate:=2.0 '
               '(docs/nodes.md).')
EPILOG = ('Exit status: 0 played; 1 playback failed, or a matched reader did not '
          'acknowledge everything by the end; 2 bad input (a damaged or untrusted bag, '
          'no subscriber within --wait-timeout, a live publisher on a replayed topic).')
_MIB = float(2**20)


def node_specs() -> list[ParamSpec]:
    """The replay's parameters (all read-only; the command-line forms map onto them)."""
    return [
        ParamSpec('bag', '', 'the .mcap file to replay (required; positional argument of '
                  'bag_replay)', read_only=True),
        ParamSpec('topics', [], 'replay only these topics (empty: all but the command '
                  'topics)', read_only=True),
        ParamSpec('rate', 1.0, 'playback speed factor (2.0 = twice as fast)', '', 1e-6, 1e6,
                  read_only=True),
        ParamSpec('start_offset', 0.0, 'skip this much of the bag\'s beginning', 's', 0.0,
                  1e9, read_only=True),
        ParamSpec('loop', False, 'start over at the end', read_only=True),
        ParamSpec('clock', False, 'publish the bag time on /clock (for use_sim_time)',
                  read_only=True),
        ParamSpec('clock_rate_hz', 100.0, 'rate of /clock between messages', 'Hz', 1e-3, 1e4,
                  read_only=True),
        ParamSpec('recover', False, 'play the valid part of a truncated or damaged bag (bad '
                  'chunks skipped and listed)', read_only=True),
        ParamSpec('include_commands', False, 'also replay target/request and target/accepted '
                  '(moves a live machine: remap them unless that is what you want)',
                  read_only=True),
        ParamSpec('wait_for_subscribers', 0, 'hold playback until every replayed topic has '
                  'this many matched subscriptions', '', 0, 1000, read_only=True),
        ParamSpec('wait_timeout', 10.0, 'bound of that wait; then playback does not start '
                  '(exit 2)', 's', 1e-3, 3600.0, read_only=True),
        ParamSpec('max_gap', 2.0, 'log-time gaps longer than this (bag time) are shortened '
                  'to it', 's', 1e-6, 3600.0, read_only=True),
        ParamSpec('max_chunk_mib', DEFAULT_LIMITS.max_chunk_bytes / _MIB, 'largest '
                  'uncompressed chunk read', 'MiB', 1e-3, 65536.0, read_only=True),
        ParamSpec('max_message_mib', DEFAULT_LIMITS.max_message_bytes / _MIB, 'largest '
                  'message published', 'MiB', 1e-3, 65536.0, read_only=True),
        ParamSpec('progress', 1.0, 'bag_replay prints a progress line this often (0 = off)',
                  's', 0.0, 3600.0, read_only=True),
        ParamSpec('into_live', False, 'replay onto topics that a live node also publishes '
                  '(old and live data mixed, and recorded together); false: such a topic stops '
                  'the replay (exit 2), checked before playback and every second',
                  read_only=True),
    ]


def _explicit_overrides(path: str | Path | None, topics: Sequence[str] | None,
                        limits: Limits | None, **named: Any) -> list[Parameter]:
    """The constructor's keyword arguments as parameter overrides (None: not given)."""
    wait = named.get('wait_for_subscribers')
    if wait is not None and not (isinstance(wait, int) and not isinstance(wait, bool)):
        raise ParameterError(f'wait_for_subscribers must be an integer >= 0, got {wait!r}')
    return spec_overrides(node_specs(), {
        **named, 'bag': None if path is None else str(path),
        'topics': None if topics is None else list(topics),
        'max_chunk_mib': None if limits is None else limits.max_chunk_bytes / _MIB,
        'max_message_mib': None if limits is None else limits.max_message_bytes / _MIB})


def _build_parser() -> argparse.ArgumentParser:
    p = spec_parser(NAME, node_specs(), DESCRIPTION, EPILOG, positional='bag',
                    flags={'start_offset': 'start'}, metavars={'wait_for_subscribers': 'N'})
    p.add_argument('--reprocess', action='store_true',
                   help='feed a live kinematics_node: replay joint_states only, once it has '
                        'a subscriber (= --topics joint_states --wait-for-subscribers 1); '
                        'the live node publishes the new probe/* (docs/recording.md)')
    return p


def cli_overrides(argv: Sequence[str]) -> list[Parameter]:
    """The command-line forms (``BAG --rate 2 --loop ...``) as parameter overrides; the
    ones not given are left to ``--ros-args`` and the defaults."""
    specs = node_specs()
    o = _build_parser().parse_args(list(argv))
    values = spec_values(specs, o)
    if o.reprocess:   # the one form of "recompute a recording through a live node"
        values['topics'] = values['topics'] or ['joint_states']
        if values['wait_for_subscribers'] is None:
            values['wait_for_subscribers'] = 1
    return spec_overrides(specs, values)
