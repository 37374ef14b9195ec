"""Named QoS profiles of the stack (docs/nodes.md, "QoS").

Measurements are data: RELIABLE, KEEP_LAST with a depth of ``qos.depth`` (default
1000, one second at 1 kHz) so that a 1 kHz stream loses nothing between local
processes even when a subscriber stalls for up to a second. VOLATILE durability: a
late joiner gets no history (use the recorder for that).
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['DEFAULT_DEPTH', 'data_qos', 'command_qos', 'diagnostics_qos']

#: Default history depth of measurement topics (1 s at 1 kHz).
DEFAULT_DEPTH = 1000


def data_qos(depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """RELIABLE, KEEP_LAST(depth), VOLATILE: ``joint_states``, ``probe/*``."""
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=int(depth), durability=DurabilityPolicy.VOLATILE)


def command_qos(depth: int = 100) -> QoSProfile:
    """RELIABLE, KEEP_LAST(100), VOLATILE: ``target/request|accepted|rejected``."""
    return data_qos(depth)


def diagnostics_qos() -> QoSProfile:
    """RELIABLE, KEEP_LAST(10), VOLATILE: ``/diagnostics`` (as diagnostic_updater)."""
    return data_qos(10)
