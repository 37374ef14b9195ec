"""Bring nodes and executors up and down: :class:`Stack` and :func:`session_stack`.

:class:`Stack` is a context manager around one isolated ``rclpy.Context``: on entry it
initialises the context and creates the executor (rclpy's ``EventsExecutor``,
``'events'``, or a ``SingleThreadedExecutor``, ``'single'``; any kind
``nodes.executors.make_executor`` knows); :meth:`Stack.add` puts a node on it (or, with
``side=True``, on a ``SingleThreadedExecutor`` spun in a second thread of this process,
for nodes Jazzy's EventsExecutor cannot serve: subscriptions that take the message info,
like the recorder's); on exit every node is removed and destroyed, the executors are
shut down and the context is shut down, whatever happened inside.

:func:`session_stack` builds the measurement stack of ``cmm session`` on a Stack: the
interferometer driver, kinematics, workspace guard, viz (optional) and the recorder
(optional, any ``extra_nodes_factory``): the nodes of the registry's ``session`` process
(:data:`cmm_ros.nodes.registry.PROCESSES`, its enclave) but the driver, which
:func:`~cmm_ros.session.driver.run_session` adds; their classes come from the registry.
The benchmarks use :class:`Stack` directly.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.model.config import CmmConfig
from ..core.model.geometry import Geometry
from ..nodes.registry import node_class
from .plan import Target

if TYPE_CHECKING:
    from ..nodes.rclpy_adapter import SideExecutor

__all__ = ['Stack', 'SessionNodes', 'session_stack', 'recorder_factory',
           'ExtraNodesFactory', 'drain']

ExtraNodesFactory = Callable[[Any, dict[str, Any]], Sequence[Any]]


class _DeferredSigint:
    """For the life of a :class:`Stack`: SIGINT only sets a flag, taken between callbacks.

    Installed once (main thread only) on entry, restored on close. A KeyboardInterrupt
    raised inside the EventsExecutor's C++ callback dispatch comes out as a pybind11
    RuntimeError ("Unable to convert call argument"), a traceback instead of a clean
    stop; so the first Ctrl-C is raised by :meth:`Stack.spin_once` between callbacks. A
    second one, before that, interrupts at once (the default handler is back).
    """

    def __init__(self) -> None:
        self.hit = threading.Event()
        self._previous: Any = None

    def install(self) -> None:
        import signal
        if threading.current_thread() is not threading.main_thread():
            return

        def handler(signum: int, frame: Any) -> None:
            self.hit.set()
            signal.signal(signal.SIGINT, signal.default_int_handler)
        self._previous = signal.signal(signal.SIGINT, handler)

    def restore(self) -> None:
        import signal
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def check(self) -> None:
        """Raise the deferred KeyboardInterrupt (once)."""
        if self.hit.is_set():
            self.hit.clear()
            raise KeyboardInterrupt


class Stack:
    """Nodes on executors in one isolated context; a context manager.

    Parameters
    ----------
    executor : str
        Kind of the main executor: ``'events'``, ``'single'`` (or ``'multi'``).
    args : sequence of str, optional
        Arguments of ``rclpy.init`` (e.g. ``['--ros-args', '--params-file', F]``).
    num_threads : int, optional
        Threads of a ``'multi'`` executor (rclpy's default when None).
    network : bool
        Apply the project's DDS network profile and security check before
        ``rclpy.init`` (what every executable does; loopback-only unless
        ``CMM_ROS_NETWORK=multi-host``).

    Attributes
    ----------
    context : rclpy.Context
    executor : rclpy executor
        The main executor; spun by :meth:`spin_once` / :meth:`spin_until` in the caller's
        thread.
    nodes : list of Node
        Every node added, in order.
    """

    def __init__(self, executor: str = 'events', args: Sequence[str] | None = None,
                 num_threads: int | None = None, network: bool = False):
        self.kind = executor
        self.num_threads = num_threads
        self.args = list(args or [])
        self.network = network
        self.context: Any = None
        self.executor: Any = None
        self.nodes: list[Any] = []
        self._side: SideExecutor | None = None
        self._sigint = _DeferredSigint()

    def __enter__(self) -> Stack:
        import rclpy

        from ..nodes.executors import make_executor
        if self.network:
            from ..nodes.network import apply_network_profile
            from ..nodes.security import check_security
            apply_network_profile()
            check_security()
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=self.args)
        try:
            self.executor = make_executor(self.kind, self.context, self.num_threads)
        except BaseException:
            rclpy.try_shutdown(context=self.context)
            raise
        self._sigint.install()
        return self

    def add(self, node: Any, side: bool = False) -> Any:
        """Put ``node`` on the main executor, or on the side thread's (``side=True``).

        The side thread starts with its first node. Returns ``node``.
        """
        if side:
            if self._side is None:
                from ..nodes.rclpy_adapter import SideExecutor
                self._side = SideExecutor(self.context, name='session_side_executor')
            self._side.add_node(node)
            self._side.start()
        else:
            self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def create_node(self, name: str, **kwargs: Any) -> Any:
        """A plain ``rclpy`` node in this context, added to the main executor."""
        import rclpy
        return self.add(rclpy.create_node(name, context=self.context, **kwargs))

    def spin_once(self, timeout_sec: float = 0.005) -> None:
        """One executor step; a Ctrl-C received since the last step is raised here."""
        self._spin_once(timeout_sec)

    def spin_until(self, cond: Callable[[], bool], limit: float,
                   deadline: float = float('inf'), step: float = 0.005) -> bool:
        """Spin until ``cond()`` (True) or ``limit`` s / the monotonic ``deadline`` (False)."""
        end = min(time.monotonic() + limit, deadline)
        while not cond():
            if time.monotonic() > end:
                return False
            self._spin_once(step)
        return True

    def spin_for(self, seconds: float, step: float = 0.01) -> None:
        """Spin for ``seconds`` (wall time)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._spin_once(step)

    def _spin_once(self, step: float) -> None:
        # Ctrl-C is taken between callbacks (_DeferredSigint)
        self._sigint.check()
        self.executor.spin_once(timeout_sec=step)
        self._sigint.check()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Stop the side thread, shut the executors down (no callback runs after), then
        destroy every node and shut the context down."""
        import rclpy
        self._sigint.restore()
        if self._side is not None:
            self._side.stop()
        if self.executor is not None:
            self.executor.shutdown()
        if self._side is not None:
            self._side.executor.shutdown()
        for node in self.nodes:
            node.destroy_node()
        self.nodes = []
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)


def recorder_factory(path: Path) -> ExtraNodesFactory | None:
    """The session recorder as an ``extra_nodes_factory``, or None if not available yet.

    Uses the registry's ``session_recorder`` (``SessionRecorder(path, session_config=...,
    context=...)``, a Node subclass taking the output path, the session metadata and the context; it
    closes the file in ``destroy_node``).
    """
    try:
        cls = node_class('session_recorder')
    except (ImportError, AttributeError):
        return None

    def make(context: Any, metadata: dict[str, Any]) -> list[Any]:
        path.parent.mkdir(parents=True, exist_ok=True)
        return [cls(path, session_config=metadata, context=context)]
    return make


@dataclass
class SessionNodes:
    """The nodes of the measurement stack (all added to one :class:`Stack`)."""

    interferometer: Any
    kinematics: Any
    guard: Any
    viz: Any = None
    extra: list[Any] = field(default_factory=list)


def _shortfall(nodes: SessionNodes, verdicts: int = 0) -> dict[str, int]:
    """What has not arrived yet, by where: the driver's samples not yet taken (or counted
    missing) by kinematics, the ``verdicts`` guard verdicts not yet drawn by viz (its pose
    input may drop samples by design: it draws the latest), each recorded topic's messages
    not yet in the recorder."""
    published = int(nodes.interferometer.diagnostics.count)
    kin = nodes.kinematics
    out = {'kinematics': published - int(kin.input_messages) - int(kin.grid.missing)}
    viz = nodes.viz
    if viz is not None:
        out['viz verdicts'] = verdicts - len(viz.accepted) - len(viz.refused)
        out['viz drawing'] = 0 if viz.drawn else 1
    expected = {'/joint_states': published, '/probe/point': int(kin.diagnostics.count),
                '/probe/pose': int(kin.diagnostics.count)}
    for node in nodes.extra:
        counts, lost = getattr(node, 'counts', None), getattr(node, 'lost', None)
        if not isinstance(counts, dict) or not isinstance(lost, dict):
            continue
        for topic, n in expected.items():
            if topic in counts:
                out[f'recorder {topic}'] = n - int(counts[topic]) - int(lost.get(topic, 0))
    return {k: v for k, v in out.items() if v > 0}


def drain(stack: Stack, nodes: SessionNodes, limit: float,
          verdicts: int = 0) -> dict[str, int]:
    """After the driver stopped: spin until every sample it published reached kinematics,
    viz drew the last pose and the ``verdicts`` verdicts, and every probe output reached
    the recorder (or was counted lost), at most ``limit`` s. Returns what is still
    missing, by where (empty: all arrived); a loaded machine makes this take longer, not
    lose silently."""
    stack.spin_until(lambda: not _shortfall(nodes, verdicts), limit)
    return _shortfall(nodes, verdicts)


def _parameters(config: CmmConfig, seed: int, rate_hz: float, max_speed: float,
                noise_sigma: float, sigma_max: float | None,
                true_geometry: Geometry | None, initial_position: Sequence[float],
                extra: Mapping[str, Sequence[Any]]) -> dict[str, list[Any]]:
    """Parameter overrides by node name; ``extra['shared']`` goes to every node."""
    from rclpy.parameter import Parameter
    shared = [Parameter(k, value=v) for k, v in config.to_parameters().items()]
    shared += list(extra.get('shared', ()))
    sim = shared + [Parameter('rate_hz', value=float(rate_hz)),
                    Parameter('simulator.seed', value=int(seed)),
                    Parameter('simulator.max_speed', value=float(max_speed)),
                    Parameter('simulator.noise_sigma', value=float(noise_sigma)),
                    Parameter('simulator.initial_position',
                              value=[float(v) for v in initial_position])]
    sim += true_geometry_parameters(true_geometry)
    guard = shared + ([] if sigma_max is None
                      else [Parameter('guard.sigma_max', value=float(sigma_max))])
    # the kinematics' random part is the noise the driver adds (one number, both nodes)
    kin = shared + [Parameter('noise_sigma', value=float(noise_sigma))]
    out = {'interferometer_node': sim, 'kinematics_node': kin, 'workspace_guard_node': guard,
           'viz_node': list(shared)}
    for name, params in out.items():
        params += list(extra.get(name, ()))
    return out


def true_geometry_parameters(true_geometry: Geometry | None) -> list[Any]:
    """The driver's overrides that make ``true_geometry`` its (secret) machine; none for
    None (the driver then draws it from its seed)."""
    from rclpy.parameter import Parameter
    if true_geometry is None:
        return []
    return [Parameter('simulator.true_geometry', value='explicit'),
            *(Parameter(f'simulator.true.{k}', value=v)
              for k, v in true_geometry.to_dict().items())]


def session_metadata(config: CmmConfig, true_geometry: Geometry, seed: int, rate_hz: float,
                     plan: Sequence[Target], kinematics: Any = None) -> dict[str, Any]:
    """The ``cmm_ros.session`` record handed to the extra nodes (the recorder).

    With the running ``kinematics`` node, the settings of its model (``noise_sigma``,
    ``range_margin``, m: ``KinematicsModel.settings()``) are recorded too, so that
    ``cmm reprocess`` rebuilds the node's model with the same factory and recomputes its
    covariance and range checks exactly
    (:func:`~cmm_ros.core.model.kinematics_model.recorded_model`).
    """
    meta: dict[str, Any] = {
        'nominal': config.to_parameters(),
        'true_geometry': true_geometry.to_dict(),
        'simulator_seed': int(seed), 'rate_hz': float(rate_hz),
        'plan': [{'name': t.name, 'point': list(t.point), 'dwell': t.dwell} for t in plan],
    }
    if kinematics is not None:
        meta['kinematics'] = kinematics.model.settings()
    return meta


@contextmanager
def session_stack(config: CmmConfig, plan: Sequence[Target] = (), *, seed: int = 0,
                  rate_hz: float = 200.0, max_speed: float = 0.05,
                  sigma_max: float | None = 1e-6, noise_sigma: float = 1e-9,
                  executor: str = 'events', true_geometry: Geometry | None = None,
                  viz: bool = True,
                  extra_nodes_factory: ExtraNodesFactory | None = None,
                  max_sample_age: float = 1.0,
                  initial_position: Sequence[float] = (0.0, 0.0, 0.4),
                  extra_parameters: Mapping[str, Sequence[Any]] | None = None,
                  metadata: Mapping[str, Any] | None = None,
                  ) -> Iterator[tuple[Stack, SessionNodes]]:
    """The measurement stack, up for the ``with`` block: ``(stack, nodes)``.

    The one in-process stack of ``cmm session``, ``cmm measure`` and ``cmm
    ippdme-server`` (:func:`cmm_ros.session.measure.live_stack` adds the workpiece). The
    interferometer (simulated driver, ``seed``, ``rate_hz``, ``max_speed``,
    ``noise_sigma``, ``true_geometry`` as in :func:`cmm_ros.session.run_session`, the
    platform at ``initial_position``, m), kinematics (a live session: samples further than
    ``max_sample_age`` s from the clock are refused as stale; its noise part is
    ``noise_sigma``), viz (if ``viz``) on the main executor; the guard (``sigma_max``,
    None: the configuration's) and the nodes of ``extra_nodes_factory(context,
    metadata)`` (the recorder) on the side thread with ``executor='events'`` (Jazzy's
    EventsExecutor raises ``SystemError`` on subscription callbacks that take the
    message info; the guard dates requests without queueing behind the sample stream),
    else on the main executor. ``extra_parameters`` adds overrides by node name
    (``'shared'``: every node); ``metadata`` is merged into the recorded session record.
    """
    if executor not in ('events', 'single'):
        raise ValueError(f"executor must be 'events' or 'single', got {executor!r}")
    from rclpy.parameter import Parameter
    params = _parameters(config, seed, rate_hz, max_speed, noise_sigma, sigma_max,
                         true_geometry, initial_position, extra_parameters or {})
    params['kinematics_node'].append(Parameter('max_sample_age', value=float(max_sample_age)))
    side = executor == 'events'
    with Stack(executor, network=True) as stack:
        ctx = stack.context

        def make(name: str, **where: Any) -> Any:
            return stack.add(node_class(name)(context=ctx, parameter_overrides=params[name]),
                             **where)
        # the guard beside the recorder (events): it dates each request when it is
        # sent, not after the 1 kHz stream queued ahead of it on the main executor
        nodes = SessionNodes(make('interferometer_node'), make('kinematics_node'),
                             make('workspace_guard_node', side=side))
        if viz:  # markers of the machine and the covariance ellipsoid (nodes.viz_node)
            nodes.viz = make('viz_node')
        if extra_nodes_factory is not None:
            meta = session_metadata(config, nodes.interferometer.true_geometry, seed,
                                    rate_hz, plan, nodes.kinematics)
            meta.update(metadata or {})
            for node in extra_nodes_factory(ctx, meta):
                nodes.extra.append(stack.add(node, side=side))
        yield stack, nodes
