"""The stack's executors: what their shutdown guarantees before the nodes are destroyed."""

from __future__ import annotations

import gc
import threading
import warnings

import pytest

rclpy = pytest.importorskip('rclpy')

from rclpy.callback_groups import ReentrantCallbackGroup  # noqa: E402

from cmm_ros.nodes.executors import EXECUTORS, make_executor  # noqa: E402


# one thread on purpose: the second callback is queued behind the first
@pytest.mark.filterwarnings('ignore:MultiThreadedExecutor is used with a single thread')
def test_multi_executor_shutdown_returns_with_no_callback_running(ros_context) -> None:
    """Jazzy's MultiThreadedExecutor.shutdown() returned while its pool still ran a
    callback (and could start a queued one); a node destroyed then raised 'cannot use
    Destroyable' in it. Here shutdown waits for the running callback and drops the queued
    one (its coroutine closed), so every callback that started has finished when it returns."""
    ex = make_executor('multi', ros_context, num_threads=1)
    node = rclpy.create_node('executor_drain_test', context=ros_context)
    started: list[int] = []
    finished: list[int] = []
    release = threading.Event()

    def callback(i: int) -> None:
        started.append(i)
        release.wait(10.0)
        finished.append(i)

    group = ReentrantCallbackGroup()
    guards = [node.create_guard_condition(lambda i=i: callback(i), callback_group=group)
              for i in range(2)]
    ex.add_node(node)
    try:
        for g in guards:
            g.trigger()
        for _ in range(100):  # bounded: the first callback starts on the only thread
            ex.spin_once(timeout_sec=0.1)
            if started:
                break
        assert started, 'the first callback never started'
        ex.spin_once(timeout_sec=0.1)  # hands the second one to the pool's queue
        # release the running callback a little later: without the wait, shutdown would
        # return before that; with it, the result is the same whenever the release comes
        timer = threading.Timer(0.2, release.set)
        timer.start()
        ex.shutdown()
        assert sorted(finished) == sorted(started), (started, finished)
        timer.join()
        # the dropped callback's coroutine was closed, not left to warn when collected
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            del ex
            gc.collect()
        assert not [w for w in caught if 'never awaited' in str(w.message)]
    finally:
        release.set()
        node.destroy_node()


@pytest.mark.filterwarnings('ignore:MultiThreadedExecutor is used with a single thread')
def test_multi_executor_shutdown_is_bounded(ros_context) -> None:
    """A callback that does not return does not hang the shutdown: it waits timeout_sec
    and says False."""
    ex = make_executor('multi', ros_context, num_threads=1)
    node = rclpy.create_node('executor_bound_test', context=ros_context)
    started = threading.Event()
    release = threading.Event()

    def stuck() -> None:
        started.set()
        release.wait(30.0)

    guard = node.create_guard_condition(stuck)
    ex.add_node(node)
    try:
        guard.trigger()
        for _ in range(100):  # bounded
            ex.spin_once(timeout_sec=0.1)
            if started.is_set():
                break
        assert started.is_set()
        assert ex.shutdown(timeout_sec=0.2) is False
    finally:
        release.set()
        node.destroy_node()


@pytest.mark.parametrize('kind', EXECUTORS)
def test_every_executor_shuts_down_then_its_nodes_go(ros_context, kind) -> None:
    """The order the stack tears down in (executor, then nodes) works for every kind."""
    ex = make_executor(kind, ros_context)
    node = rclpy.create_node(f'executor_order_{kind}', context=ros_context)
    ticks: list[int] = []
    node.create_timer(0.001, lambda: ticks.append(1))
    ex.add_node(node)
    for _ in range(500):  # bounded
        ex.spin_once(timeout_sec=0.01)
        if ticks:
            break
    assert ticks
    ex.shutdown()
    node.destroy_node()
