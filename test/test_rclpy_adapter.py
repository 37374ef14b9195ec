"""cmm_ros.nodes.rclpy_adapter: the direct take and the side executor, against the installed
rclpy; and that a changed rclpy is reported, not silently worked around."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest

pytest.importorskip('rclpy')

from conftest import wait_for  # noqa: E402

from cmm_ros.nodes.rclpy_adapter import (  # noqa: E402
    MESSAGE_INFO_EXECUTOR,
    AdapterError,
    QueuedTaker,
    SideExecutor,
)

pytestmark = pytest.mark.ros


def test_queued_taker_takes_what_is_queued(ros_context) -> None:
    import rclpy
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import UInt32

    from cmm_ros.nodes.qos import data_qos
    node = rclpy.create_node('adapter_take', context=ros_context)
    try:
        pub = node.create_publisher(UInt32, 'adapter/take', data_qos(100))
        sub = node.create_subscription(UInt32, 'adapter/take', lambda *a: None, data_qos(100),
                                       raw=True)
        taker = QueuedTaker(sub)
        assert taker.take() is None                       # nothing queued yet
        wait_for(lambda: pub.get_subscription_count() == 1, 10.0, what='matching')
        for k in range(20):
            pub.publish(UInt32(data=k))
        got: list[int] = []
        infos: list[object] = []

        def drain() -> bool:
            while (taken := taker.take()) is not None:
                got.append(deserialize_message(taken[0], UInt32).data)
                infos.append(taken[1])
            return len(got) >= 20
        wait_for(drain, 10.0, what='20 queued messages taken')
        assert got == list(range(20))                     # in order, none twice
        assert all(int(i['publication_sequence_number']) > 0 for i in infos)  # message info
    finally:
        node.destroy_node()


def test_queued_taker_refuses_a_changed_rclpy() -> None:
    with pytest.raises(AdapterError, match='Subscription.handle.take_message'):
        QueuedTaker(SimpleNamespace(handle=object(), msg_type=int, raw=True))
    with pytest.raises(AdapterError, match='Subscription.raw'):
        QueuedTaker(SimpleNamespace(handle=_Handle(lambda t, r: None), msg_type=int))

    def new_signature(msg_type: object) -> None:   # take_message(msg_type) only
        return None
    taker = QueuedTaker(SimpleNamespace(handle=_Handle(new_signature), msg_type=int, raw=True))
    with pytest.raises(AdapterError, match='changed'):
        taker.take()
    taker = QueuedTaker(SimpleNamespace(handle=_Handle(lambda t, r: b'data'), msg_type=int,
                                        raw=True))
    with pytest.raises(AdapterError, match='returned bytes, expected'):
        taker.take()


class _Handle:
    def __init__(self, take):
        self.take_message = take

    def __enter__(self) -> _Handle:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def test_side_executor_spins_a_message_info_node(ros_context) -> None:
    """A raw subscription with a message-info callback runs on the side executor."""
    import rclpy
    from std_msgs.msg import UInt32

    from cmm_ros.nodes.qos import data_qos
    assert MESSAGE_INFO_EXECUTOR == 'single'
    node = rclpy.create_node('adapter_side', context=ros_context)
    seen: list[object] = []
    lock = threading.Lock()

    def callback(data: bytes, info: object) -> None:
        with lock:
            seen.append(info)
    side = SideExecutor(ros_context, name='adapter_side')
    try:
        pub = node.create_publisher(UInt32, 'adapter/side', data_qos(10))
        node.create_subscription(UInt32, 'adapter/side', callback, data_qos(10), raw=True)
        side.add_node(node)
        side.start()
        wait_for(lambda: pub.get_subscription_count() == 1, 10.0, what='matching')
        pub.publish(UInt32(data=1))
        wait_for(lambda: len(seen) == 1, 10.0, what='the callback on the side executor')
        assert isinstance(seen[0], dict) and 'received_timestamp' in seen[0]
    finally:
        assert side.stop(5.0)
        side.executor.shutdown()
        node.destroy_node()


def test_polled_subscription_takes_message_and_info(ros_context) -> None:
    """The guard's subscription: no executor sees it, each take has its message info."""
    import rclpy
    from std_msgs.msg import UInt32

    from cmm_ros.nodes.qos import data_qos
    from cmm_ros.nodes.rclpy_adapter import PolledSubscription
    node = rclpy.create_node('adapter_polled', context=ros_context)
    try:
        pub = node.create_publisher(UInt32, 'adapter/polled', data_qos(100))
        sub = PolledSubscription(node, UInt32, node.resolve_topic_name('adapter/polled'),
                                 data_qos(100))
        assert sub.take() is None
        wait_for(lambda: pub.get_subscription_count() == 1, 10.0, what='matching')
        for k in range(5):
            pub.publish(UInt32(data=k))
        got: list[tuple[int, int]] = []

        def drain() -> bool:
            while (taken := sub.take()) is not None:
                got.append((taken[0].data, int(taken[1]['publication_sequence_number'])))
            return len(got) >= 5
        wait_for(drain, 10.0, what='5 polled messages')
        assert [g[0] for g in got] == list(range(5))
        seqs = [g[1] for g in got]
        assert seqs == list(range(seqs[0], seqs[0] + 5))   # consecutive sequence numbers
        sub.destroy()
        sub.destroy()                                      # idempotent
        assert sub.take() is None
        wait_for(lambda: pub.get_subscription_count() == 0, 10.0, what='unmatched')
    finally:
        node.destroy_node()


def test_rcl_error_and_parameter_overrides(ros_context) -> None:
    import rclpy
    from rclpy.parameter import Parameter

    from cmm_ros.nodes.rclpy_adapter import parameter_overrides, rcl_error
    err = rcl_error()
    assert issubclass(err, Exception)
    ctx = rclpy.Context()
    with pytest.raises(err):                   # a malformed --ros-args is an RCLError
        rclpy.init(context=ctx, args=['x', '--ros-args', '-p', 'no_value'])
    node = rclpy.create_node('adapter_overrides', context=ros_context,
                             parameter_overrides=[Parameter('a', value=2)])
    try:
        overrides = parameter_overrides(node)
        assert overrides['a'].value == 2
        overrides['a'] = Parameter('a', Parameter.Type.DOUBLE, 2.0)   # before declaration
        assert node.declare_parameter('a', 1.5).value == 2.0
    finally:
        node.destroy_node()
    with pytest.raises(AdapterError, match='_parameter_overrides'):
        parameter_overrides(SimpleNamespace())


def test_no_module_but_the_adapter_reaches_into_rclpy_internals() -> None:
    """Issue 15 item 5: ``grep -rn "handle\\.\\|_rclpy_pybind11\\|take_message" cmm_ros``
    finds the adapter only."""
    import re
    from pathlib import Path

    import cmm_ros
    root = Path(cmm_ros.__file__).parent
    pattern = re.compile(r'handle\.|_rclpy_pybind11|take_message|_parameter_overrides|'
                         r'implementation_singleton')
    allowed = {root / 'nodes' / 'rclpy_adapter.py'}
    files = sorted(root.rglob('*.py'))
    assert root / 'nodes' / 'workspace_guard_node.py' in files and len(files) > 30
    hits = [f'{p.relative_to(root)}:{i}' for p in files if p not in allowed
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert hits == []
