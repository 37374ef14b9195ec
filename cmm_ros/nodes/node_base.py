"""What the stack's nodes share: :class:`GuardedNode`, :class:`StackNode`, :func:`subscribe`.

:class:`GuardedNode` is the base of every node of the stack: one whose construction
raises leaves the graph at once. :class:`StackNode` is the base of the parameterised
nodes (interferometer, kinematics, workspace guard, viz, I++ DME server): it constructs
the ``rclpy`` node and declares, checks and tracks its ROS parameters
(:class:`~.params.NodeParameters`) as ``self.params``, so that a node's own ``__init__``
starts from its values. :func:`subscribe` subscribes a node to topics of the stack's
table (:data:`cmm_ros.wire.TOPICS`), each with the message type and the QoS profile its
row names, so that a subscriber states only the topic and its callback;
:func:`message_class` imports a message class by its type name.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSProfile

from ..bag.schemas import normalize_type
from ..core.model.config import CmmConfig
from ..wire import TOPICS
from .params import NodeParameters, ParamSpec
from .qos import command_qos, data_qos

__all__ = ['GuardedNode', 'StackNode', 'subscribe', 'message_class', 'SUBSCRIBER_QOS']

#: The subscriber profile of each QoS kind of :class:`cmm_ros.wire.Topic` that
#: :func:`subscribe` serves (``data`` with the default depth, :data:`.qos.DEFAULT_DEPTH`).
SUBSCRIBER_QOS: dict[str, Callable[[], QoSProfile]] = {'data': data_qos, 'command': command_qos}


def message_class(type_name: str) -> Any:
    """The Python message class of ``pkg/msg/Type``.

    Raises
    ------
    ValueError
        The type's package is not installed (names the type).
    """
    pkg, ns, name = normalize_type(type_name).split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.{ns}'), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'message type {type_name} is not installed ({exc})') from None


def subscribe(node: Node, callbacks: Mapping[str, Callable[[Any], None]]) -> None:
    """Subscribe ``node`` to stack topics, each with its table row's type and QoS.

    Parameters
    ----------
    node : rclpy.node.Node
    callbacks : mapping of str to callable (message) -> None
        Topic name (a key of :data:`cmm_ros.wire.TOPICS`, resolved in the node's
        namespace) -> its callback.

    Raises
    ------
    ValueError
        A topic not in the table, or of a QoS kind without a subscriber profile here
        (:data:`SUBSCRIBER_QOS`: such a subscriber gives its own profile).
    """
    for topic, callback in callbacks.items():
        row = TOPICS.get(topic)
        if row is None or row.qos not in SUBSCRIBER_QOS:
            raise ValueError(f'subscribe: {topic!r} is not a data or command topic of '
                             'wire.TOPICS')
        node.create_subscription(message_class(row.type), topic, callback,
                                 SUBSCRIBER_QOS[row.qos]())


class GuardedNode(Node):
    """An ``rclpy`` node that leaves the graph when its construction raises.

    A node whose ``__init__`` raises (a refused parameter, a bag or workpiece that does
    not load) releases its rcl handles before the error propagates, not whenever the
    garbage collector reaches the half-built object: while a traceback holds it, it would
    stay on the graph with its parameter services. Every subclass's ``__init__`` is
    wrapped (:meth:`__init_subclass__`); on an exception only the ``rclpy`` base is
    destroyed, since the subclass is half-built.
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Wrap the subclass's own ``__init__``: destroy the base node if it raises."""
        super().__init_subclass__(**kwargs)
        if '__init__' not in cls.__dict__:
            return
        init = cls.__init__

        @functools.wraps(init)
        def construct(self: GuardedNode, *args: Any, **kw: Any) -> None:
            try:
                init(self, *args, **kw)
            except BaseException:
                # once, by the outermost constructor (a base's own wrapper lets it pass)
                if type(self).__init__ is construct and getattr(self, 'handle', None) is not None:
                    Node.destroy_node(self)  # the base's only: the subclass is half-built
                raise

        cls.__init__ = construct  # type: ignore[method-assign,assignment]


class StackNode(GuardedNode):
    """A node of the stack with its ROS parameters (``self.params``).

    Every subclass is constructed as ``Cls(node_name=NAME, **kwargs)``: ``node_name``
    defaults to its module's ``NAME`` and ``kwargs`` go to ``rclpy.node.Node``.

    Parameters
    ----------
    node_name : str
        The ROS node name.
    specs : sequence of ParamSpec
        The node's own parameters (its module's ``node_specs()``); the shared ones are
        added by :class:`~.params.NodeParameters`.
    check : callable (values, config) -> None, optional
        The node's cross checks of its values; raise ``ValueError`` naming the parameter.
    on_change : callable (NodeParameters) -> None, optional
        Applies a valid live change of the parameters.
    **kwargs
        Passed to ``rclpy.node.Node`` (``context``, ``parameter_overrides``,
        ``namespace``...).

    Attributes
    ----------
    params : NodeParameters
        The declared parameters; ``params.values`` their current values by name.

    Raises
    ------
    ParameterError
        An invalid parameter value (the message names it).
    """

    def __init__(self, node_name: str, specs: Sequence[ParamSpec], *,
                 check: Callable[[Mapping[str, Any], CmmConfig], None] | None = None,
                 on_change: Callable[[NodeParameters], None] | None = None, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self.params = NodeParameters(self, specs, check=check, on_change=on_change)

