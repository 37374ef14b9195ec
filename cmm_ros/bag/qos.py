"""Offered QoS profiles in rosbag2's YAML form (Jazzy, metadata version 9).

rosbag2 stores, per topic, the QoS profiles the publishers offered when the topic was
first recorded, as a YAML *string* holding a list of mappings::

    - history: keep_last
      depth: 10
      reliability: reliable
      durability: volatile
      deadline:
        sec: 9223372036
        nsec: 854775807
      lifespan: {sec: 9223372036, nsec: 854775807}
      liveliness: automatic
      liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}
      avoid_ros_namespace_conventions: false

Policy values are the rmw short names (``keep_last``, ``best_effort``,
``transient_local``...), durations ``{sec, nsec}``; ``{9223372036, 854775807}`` is
RMW_DURATION_INFINITE. The same string is both the MCAP channel's
``offered_qos_profiles`` metadata and ``topic_metadata.offered_qos_profiles`` in the
bag metadata. Conversions from/to rclpy ``QoSProfile`` import rclpy lazily, so the
rest of this module works without ROS.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import yaml

from ..core.yaml_io import safe_load_text

__all__ = ['QosError', 'INFINITE_DURATION', 'profile_to_dict', 'dump_qos_profiles',
           'parse_qos_profiles', 'profile_from_dict', 'replay_profile']

#: RMW_DURATION_INFINITE as rosbag2 writes it.
INFINITE_DURATION = {'sec': 9223372036, 'nsec': 854775807}
_INFINITE_NS = 9223372036854775807
_POLICIES = {
    'history': ('system_default', 'keep_last', 'keep_all', 'unknown'),
    'reliability': ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available'),
    'durability': ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available'),
    'liveliness': ('system_default', 'automatic', 'manual_by_topic', 'unknown', 'best_available'),
}
# Integer values of the rmw enums, for version <= 8 bags that store numbers.
_POLICY_INTS = {
    'history': {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'},
    'reliability': {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                    4: 'best_available'},
    'durability': {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
                   4: 'best_available'},
    'liveliness': {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
                   5: 'best_available'},
}


class QosError(ValueError):
    """A malformed offered_qos_profiles string or profile mapping."""


def _duration(ns: int) -> dict[str, int]:
    ns = int(ns)
    if ns >= _INFINITE_NS or ns < 0:
        return dict(INFINITE_DURATION)
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def profile_to_dict(profile: Any) -> dict[str, Any]:
    """rosbag2 mapping of an rclpy ``QoSProfile`` (e.g. from ``get_publishers_info_by_topic``)."""
    def policy(value: Any) -> str:
        return str(getattr(value, 'name', value)).lower()

    return {
        'history': policy(profile.history),
        'depth': int(profile.depth),
        'reliability': policy(profile.reliability),
        'durability': policy(profile.durability),
        'deadline': _duration(profile.deadline.nanoseconds),
        'lifespan': _duration(profile.lifespan.nanoseconds),
        'liveliness': policy(profile.liveliness),
        'liveliness_lease_duration': _duration(profile.liveliness_lease_duration.nanoseconds),
        'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions),
    }


def dump_qos_profiles(profiles: Iterable[Any]) -> str:
    """The ``offered_qos_profiles`` YAML string of rclpy profiles or rosbag2 mappings."""
    items = [_validate(p) if isinstance(p, Mapping) else profile_to_dict(p) for p in profiles]
    if not items:
        return ''
    return yaml.safe_dump(items, sort_keys=False, default_flow_style=False)


def _validate(item: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, names in _POLICIES.items():
        value = item.get(key, 'system_default')
        if isinstance(value, int) and not isinstance(value, bool):
            value = _POLICY_INTS[key].get(value, 'unknown')
        value = str(value).lower()
        if value not in names:
            raise QosError(f'QoS {key} must be one of {names}, got {item.get(key)!r}')
        out[key] = value
    try:
        out['depth'] = int(item.get('depth', 0))
    except (TypeError, ValueError):
        raise QosError(f'QoS depth must be an integer, got {item.get("depth")!r}') from None
    for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
        d = item.get(key, {'sec': 0, 'nsec': 0})
        try:
            out[key] = {'sec': int(d['sec']), 'nsec': int(d['nsec'])}
        except (TypeError, KeyError, ValueError):
            raise QosError(f'QoS {key} must be a mapping with sec and nsec, got {d!r}') from None
    out['avoid_ros_namespace_conventions'] = bool(item.get('avoid_ros_namespace_conventions',
                                                           False))
    order = ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
             'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions')
    return {k: out[k] for k in order}


def parse_qos_profiles(text: str | bytes | None) -> list[dict[str, Any]]:
    """Parse an ``offered_qos_profiles`` string (empty -> ``[]``)."""
    if text is None:
        return []
    if isinstance(text, bytes):
        text = text.decode('utf-8')
    if not text.strip():
        return []
    try:
        doc = safe_load_text(text)
    except yaml.YAMLError as exc:
        raise QosError(f'offered_qos_profiles is not valid YAML: {exc}') from exc
    if not isinstance(doc, list) or not all(isinstance(d, Mapping) for d in doc):
        raise QosError(f'offered_qos_profiles must be a YAML list of mappings, got {text!r}')
    return [_validate(d) for d in doc]


def profile_from_dict(item: Mapping[str, Any]) -> Any:
    """An rclpy ``QoSProfile`` from a rosbag2 mapping (imports rclpy)."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    d = _validate(item)

    def dur(value: Mapping[str, int]) -> Any:
        if value == INFINITE_DURATION:
            return Duration()  # 0 = rmw default (infinite for deadline, lifespan, lease)
        return Duration(seconds=value['sec'], nanoseconds=value['nsec'])

    history = HistoryPolicy[d['history'].upper()]
    return QoSProfile(
        history=history,
        depth=max(d['depth'], 1) if history == HistoryPolicy.KEEP_LAST else d['depth'],
        reliability=ReliabilityPolicy[d['reliability'].upper()],
        durability=DurabilityPolicy[d['durability'].upper()],
        deadline=dur(d['deadline']), lifespan=dur(d['lifespan']),
        liveliness=LivelinessPolicy[d['liveliness'].upper()],
        liveliness_lease_duration=dur(d['liveliness_lease_duration']),
        avoid_ros_namespace_conventions=d['avoid_ros_namespace_conventions'])


def replay_profile(profiles: list[dict[str, Any]], default_depth: int = 100) -> Any:
    """The rclpy profile a replay offers for a topic recorded with ``profiles``.

    Like rosbag2's ``adapt_offer_to_recorded_offers``: when all recorded publishers
    offered the same reliability/durability/liveliness, that profile is offered with
    KEEP_LAST ``default_depth`` history (discovery does not carry history and depth,
    which are recorded as ``unknown``/0); with none or mixed offers, RELIABLE +
    VOLATILE, KEEP_LAST ``default_depth``.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    keys = ('reliability', 'durability', 'deadline', 'liveliness', 'liveliness_lease_duration')
    if profiles and all(all(p[k] == profiles[0][k] for k in keys) for p in profiles):
        first = dict(profiles[0])
        first['history'] = 'keep_last'
        first['depth'] = max(int(first['depth']), default_depth)
        for key in ('reliability', 'durability', 'liveliness'):
            if first[key] == 'unknown':
                first[key] = 'system_default'
        return profile_from_dict(first)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=default_depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
