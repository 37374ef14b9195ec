"""The route of ``tolerance.*`` from the parameters file to the covariance on probe/pose.

Issue 23 asks that a tolerance reach the published covariance through at most five files,
in one direction, validated once; it takes six, one of them only for the per-leg vector
check that ``Tolerances`` shares with ``Geometry`` (geometry.as_vec3). Five would need that
check in config.py: then geometry.py would import config.py, which imports geometry.py
(a cycle), or Geometry would join config.py (over 800 lines), or Tolerances would keep a
second copy of the check; none is done. The route is followed at run time: a
profile hook sees every call into ``cmm_ros`` while a kinematics node is built from
``config/cmm.yaml`` (or a calibrated file with a full ``tolerance.covariance``) and
solves one sample. A call is on the route when one of its arguments is a form of the
tolerance: the ``tolerance.*`` parameter values themselves, the node's
``NodeParameters``, a ``Tolerances``, a ``CmmConfig``, a ``ParameterCovariance``, a
``KinematicsModel``, or a value returned by a call on the
route (the variances, the leg blocks, the 9 x 9 kinematic form, the kernels'
constants). The route ends with the model's per-sample solve: what it returns is the
published 3 x 3 covariance J (Lambda_p + N) J^T of one point, no longer a form of the
tolerance (the node's encoder packs it as any other output).
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from rclpy.parameter import Parameter  # noqa: E402

from cmm_ros.core.model.config import CmmConfig, ParameterCovariance, Tolerances  # noqa: E402
from cmm_ros.core.model.config_file import load_config, read_ros_parameters  # noqa: E402
from cmm_ros.core.model.kinematics import inverse  # noqa: E402
from cmm_ros.core.model.kinematics_model import KinematicsModel  # noqa: E402
from cmm_ros.nodes.kinematics_node import KinematicsNode  # noqa: E402
from cmm_ros.nodes.messages import joint_state  # noqa: E402
from cmm_ros.nodes.params import NodeParameters  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PKG = str(REPO / 'cmm_ros') + '/'
FORMS = (Tolerances, CmmConfig, ParameterCovariance, KinematicsModel, NodeParameters)
#: the per-sample solves: their result is the published covariance, the route's end
ENDS = {'KinematicsModel.solve_one', 'KinematicsModel.solve', 'KinematicsModel.solve_into'}
#: geometry.py: only its per-leg vector check (``as_vec3``), which Tolerances shares with
#: Geometry
ROUTE = ['nodes/params.py', 'core/model/config.py', 'core/model/geometry.py',
         'nodes/kinematics_node.py', 'core/model/kinematics_model.py', 'core/model/_kernels.py']


class Route:
    """The calls on the route, in order: ``(file relative to cmm_ros, qualified name)``."""

    def __init__(self, tolerance_values: list[Any]):
        self.calls: list[tuple[str, str]] = []
        self._derived: dict[int, Any] = {id(v): v for v in tolerance_values}
        self._carrying: set[int] = set()

    def _carries(self, value: Any) -> bool:
        return isinstance(value, FORMS) or id(value) in self._derived

    def __call__(self, frame: FrameType, event: str, arg: Any) -> None:
        code = frame.f_code
        if not code.co_filename.startswith(PKG) or code.co_name.startswith('<'):
            return
        if event == 'call':
            names = code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]
            if any(n in frame.f_locals and self._carries(frame.f_locals[n]) for n in names):
                self.calls.append((code.co_filename[len(PKG):], code.co_qualname))
                if code.co_qualname not in ENDS:
                    self._carrying.add(id(frame))
        elif event == 'return' and id(frame) in self._carrying:
            self._carrying.discard(id(frame))
            if isinstance(arg, (np.ndarray, tuple, list, float)):
                self._derived[id(arg)] = arg  # kept alive: ids are not reused

    @property
    def files(self) -> list[str]:
        return list(dict.fromkeys(f for f, _ in self.calls))

    def stays(self) -> list[str]:
        """The files in the order the route enters them, one entry per stay."""
        out: list[str] = []
        for f, _ in self.calls:
            if not out or out[-1] != f:
                out.append(f)
        return out


def _follow(ros_context: object, path: Path) -> Route:
    params = read_ros_parameters(path)
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    tol = [p.value for p in overrides if p.name.startswith('tolerance.')]
    route = Route(tol)
    sys.setprofile(route)
    try:
        node = KinematicsNode(context=ros_context, parameter_overrides=overrides)
    finally:
        sys.setprofile(None)
    try:
        legs = inverse(np.array([0.012, -0.021, 0.41]), node.geometry)
        msg = joint_state(1000, legs, [0.0, 0.0, 0.0])
        sys.setprofile(route)
        try:
            node.process(msg)
        finally:
            sys.setprofile(None)
    finally:
        node.destroy_node()
    return route


@pytest.fixture(scope='module')
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A parameters file with a full, correlated ``tolerance.covariance``."""
    base = load_config(REPO / 'config' / 'cmm.yaml')
    rng = np.random.default_rng(7)
    a = rng.standard_normal((15, 15))
    corr = 0.5 * np.eye(15) + 0.5 * (a @ a.T) / 15
    d = 1.0 / np.sqrt(np.diag(corr))
    s = base.sigma * 0.6
    path = tmp_path_factory.mktemp('route') / 'calibrated.yaml'
    path.write_text(base.with_covariance(corr * np.outer(d, d) * np.outer(s, s)).to_yaml())
    return path


@pytest.mark.parametrize('which', ['default', 'calibrated'])
def test_tolerance_reaches_probe_pose_through_six_files_one_way(ros_context, calibrated,
                                                                which) -> None:
    path = REPO / 'config' / 'cmm.yaml' if which == 'default' else calibrated
    route = _follow(ros_context, path)
    # the route ends in the per-sample solve (and the kernels' scalar writing it calls)
    solve = route.calls.index(('core/model/kinematics_model.py', 'KinematicsModel.solve_one'))
    assert {f for f, _ in route.calls[solve + 1:]} <= {'core/model/_kernels.py'}
    assert sorted(route.files) == sorted(ROUTE), route.stays()
    assert {q for f, q in route.calls if f == 'core/model/geometry.py'} == {'as_vec3'}
    # one way: the ROS layer hands the configuration over once, the node builds its model
    # once; no form goes back to the ROS layer
    stays = route.stays()
    assert stays[0] == 'nodes/params.py'
    assert stays.count('nodes/kinematics_node.py') == 1, stays
    assert 'nodes/params.py' not in stays[stays.index('nodes/kinematics_node.py'):], stays


@pytest.mark.parametrize('which', ['default', 'calibrated'])
def test_lambda_p_is_built_and_checked_once_on_the_route(ros_context, calibrated, which,
                                                         monkeypatch) -> None:
    path = REPO / 'config' / 'cmm.yaml' if which == 'default' else calibrated
    built: list[str] = []
    real_init = ParameterCovariance.__init__
    real_sym = ParameterCovariance.from_symmetric.__func__  # type: ignore[attr-defined]

    def init(self: ParameterCovariance, value: Any) -> None:
        built.append('init')
        real_init(self, value)

    def from_symmetric(cls: type, matrix: Any) -> ParameterCovariance:
        built.append('from_symmetric')
        return real_sym(cls, matrix)

    monkeypatch.setattr(ParameterCovariance, '__init__', init)
    monkeypatch.setattr(ParameterCovariance, 'from_symmetric', classmethod(from_symmetric))
    route = _follow(ros_context, path)
    # the configuration's Lambda_p (a diagonal one from the tolerances; a full one parsed
    # once); a full one also builds the tolerances' prior for the plausibility check
    assert built == (['init'] if which == 'default' else ['from_symmetric', 'init'])
    assert ('core/model/config.py', 'check_plausible') in route.calls or which == 'default'
