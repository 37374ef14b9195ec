"""``workspace_guard_node``: admits or refuses requested targets.

Subscribes ``target/request`` (PointStamped); publishes the accepted point on
``target/accepted`` or a ``diagnostic_msgs/DiagnosticStatus`` on ``target/rejected``
whose ``message`` is the machine-readable reason (``invalid``, ``wrong_frame``,
``outside_frame``, ``unreachable``, ``cone_angle``, ``sigma_too_high``), ``name``
``workspace_guard``, ``level`` WARN and ``values`` the deciding numbers (SI, full
precision): the target, the physical legs with ``l_min``/``l_max``, the frame margin,
the cone angle and its limit, ``sigma_principal`` = sqrt(lambda_max), ``sigma_max``,
``k95`` = 2.7955 and ``u95`` = k95 * sigma. The checks are
:class:`cmm_ros.core.guard.WorkspaceGuard`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rclpy.node import Node

from ..core.config import CmmConfig
from ..core.guard import GuardLimits, WorkspaceGuard
from . import _diagnostics as diag
from ._messages import point_from_msg
from ._params import NodeParameters, ParamSpec
from ._qos import command_qos

__all__ = ['WorkspaceGuardNode', 'main', 'node_specs']

NAME = 'workspace_guard_node'


def node_specs() -> list[ParamSpec]:
    """This node's own parameters."""
    return [
        ParamSpec('guard.sigma_max', 1e-6, 'limit on the largest principal standard deviation '
                  'sqrt(lambda_max) of the predicted position covariance', 'm', 1e-12, 1.0),
        ParamSpec('guard.max_cone_angle', 0.0, 'spherical joint cone angle limit (angle between '
                  'a leg and the z-axis); 0 = no limit', 'rad', 0.0, 1.5),
        ParamSpec('guard.frame_margin', 0.0, 'minimum distance of the target from the frame '
                  'triangle edges (xy)', 'm', 0.0, 1.0),
        ParamSpec('hardware_id', 'cmm-workspace-guard', 'hardware_id in /diagnostics',
                  read_only=True),
    ]


def _limits(values: Mapping[str, Any]) -> GuardLimits:
    return GuardLimits(sigma_max=float(values['guard.sigma_max']),
                       max_cone_angle=float(values['guard.max_cone_angle']),
                       frame_margin=float(values['guard.frame_margin']))


def _check(values: Mapping[str, Any], config: CmmConfig) -> None:
    _limits(values)


class WorkspaceGuardNode(Node):
    """Target admission; see the module docstring.

    Parameters
    ----------
    **kwargs
        Passed to ``rclpy.node.Node``.
    """

    def __init__(self, node_name: str = NAME, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self.params = NodeParameters(self, node_specs(), check=_check,
                                     on_change=self._configure)
        self._configure(self.params)
        self._accepted = self.create_publisher(PointStamped, 'target/accepted', command_qos())
        self._rejected = self.create_publisher(DiagnosticStatus, 'target/rejected',
                                               command_qos())
        self.diagnostics = diag.Diagnostics(self, self.params.values['hardware_id'],
                                            self._status)
        self._sub = self.create_subscription(PointStamped, 'target/request', self._on_request,
                                             command_qos())
        lim = self.guard.limits
        self.get_logger().info(f'ready: target/request -> target/accepted | target/rejected '
                               f'(principal sigma <= {lim.sigma_max * 1e6:g} um)')

    def _configure(self, params: NodeParameters) -> None:
        self.guard = WorkspaceGuard(params.config, _limits(params.values))

    def _on_request(self, msg: PointStamped) -> None:
        decision = self.guard.decide(point_from_msg(msg), msg.header.frame_id)
        if decision.accepted:
            self._accepted.publish(msg)
            self.diagnostics.count += 1
            return
        reason = decision.reason or 'invalid'
        numbers = ', '.join(f'{k}={v:.6g}' for k, v in decision.values.items()
                            if math.isfinite(v))
        self.diagnostics.refuse(reason, numbers)
        p = msg.point
        self.get_logger().warn(f'refused target ({p.x:.6g}, {p.y:.6g}, {p.z:.6g}) m in '
                               f'{msg.header.frame_id!r}: {reason} ({numbers})',
                               throttle_duration_sec=0.2)
        values: dict[str, Any] = {'frame_id': msg.header.frame_id,
                                  'stamp_ns': msg.header.stamp.sec * 1_000_000_000
                                  + msg.header.stamp.nanosec}
        values.update(decision.values)
        self._rejected.publish(diag.status('workspace_guard', self.diagnostics.hardware_id,
                                           diag.WARN, reason, values))

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        lim = self.guard.limits
        return diag.OK, 'ok', {'targets_accepted': self.diagnostics.count,
                               'sigma_max': lim.sigma_max,
                               'max_cone_angle': lim.max_cone_angle,
                               'frame_margin': lim.frame_margin}


    def destroy_node(self) -> None:
        d = self.diagnostics
        self.get_logger().info(f'shutdown: {d.count} targets accepted, refused '
                               f'{dict(d.rejected) or "none"}')
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``workspace_guard_node``."""
    from . import run_node
    return run_node(WorkspaceGuardNode, args, prog=NAME,
                    description='Workspace guard of the tripod CMM: target/request -> '
                                'target/accepted | target/rejected.')


if __name__ == '__main__':
    raise SystemExit(main())
