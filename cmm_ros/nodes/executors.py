"""Executor choice for the stack (measured in docs/performance.md).

Jazzy's ``rclpy.experimental.EventsExecutor`` costs several times less per callback
than the ``SingleThreadedExecutor``, which rebuilds its wait set over every entity
(each node's ~20 parameter services included) on every iteration: with it a node keeps
up with 1 kHz on this project's 2-core machine where the SingleThreadedExecutor falls
behind. Known limits of the Jazzy EventsExecutor: subscription callbacks that take the
message info (the session recorder's) fail on it, so the recorder keeps a
``SingleThreadedExecutor``; ``spin_until_future_complete`` may not return while its
queue is flooded; and ``spin()`` busy-waits at 100 % CPU when idle and does not return
on shutdown (measured: an idle node's process used 0.9996 of a core with ``spin()`` and
0.027 with a ``spin_once(timeout_sec=0.1)`` loop), so callers loop over ``spin_once``.
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ['EXECUTORS', 'DRAIN_TIMEOUT', 'make_executor']

#: Executor names accepted by :func:`make_executor` (the first is the default).
EXECUTORS = ('events', 'single', 'multi')


def make_executor(kind: str = 'events', context: Any = None,
                  num_threads: int | None = None) -> Any:
    """A new executor of the given kind for ``context``.

    ``num_threads`` applies to ``'multi'`` (rclpy's default when None).

    ``'events'``: rclpy's EventsExecutor, also when ``sys.stderr`` has no file
    descriptor (its constructor calls ``faulthandler.enable()``, which fails under output
    capture; the process's real stderr is used for that call then).
    """
    if kind == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    if kind == 'multi':
        return _draining_multi_threaded(num_threads, context)
    if kind != 'events':
        raise ValueError(f'executor must be one of {EXECUTORS}, got {kind!r}')
    from rclpy.experimental import EventsExecutor
    saved = sys.stderr
    try:
        saved.fileno()
    except (AttributeError, OSError, ValueError):
        if sys.__stderr__ is not None:
            sys.stderr = sys.__stderr__
    try:
        return EventsExecutor(context=context)
    finally:
        sys.stderr = saved


#: Longest wait of a draining shutdown for the callbacks still running, s (a shutdown
#: without a timeout would wait for ever on a callback that never returns).
DRAIN_TIMEOUT = 10.0


def _draining_multi_threaded(num_threads: int | None, context: Any) -> Any:
    """rclpy's MultiThreadedExecutor whose ``shutdown()`` also ends its thread pool.

    In Jazzy's rclpy (7.1.5) ``Executor.shutdown()`` does not wait for outstanding
    callbacks (the wait is skipped: the flag it tests was set just before) and the
    MultiThreadedExecutor leaves its pool running, so a node destroyed right after
    ``shutdown()`` could still be in one of its callbacks, or get one queued before
    (printed at exit: ``The following exception was never retrieved: cannot use
    Destroyable because destruction was requested``). Here ``shutdown()`` cancels the
    callbacks not started yet and waits for the running ones (``timeout_sec``, at most
    :data:`DRAIN_TIMEOUT` when None; False if one is still running then), before rclpy's
    own shutdown; then the nodes can go (test/test_executors.py). Called once spinning has
    stopped, as the session stack and the node runner do.
    """
    import time

    from rclpy.executors import MultiThreadedExecutor

    class DrainingMultiThreadedExecutor(MultiThreadedExecutor):
        def shutdown(self, timeout_sec: float | None = None) -> bool:
            # the pool first: a callback finishing after rclpy's shutdown would trigger its
            # destroyed guard condition ('Unhandled exception in done callback')
            limit = DRAIN_TIMEOUT if timeout_sec is None or timeout_sec < 0 else timeout_sec
            end = time.monotonic() + limit
            drained = True
            pool = getattr(self, '_executor', None)  # rclpy's ThreadPoolExecutor
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
                for thread in list(getattr(pool, '_threads', ())):
                    thread.join(max(0.0, end - time.monotonic()))
                    drained = drained and not thread.is_alive()
            for task in list(getattr(self, '_futures', ())):  # the handlers handed out
                if not task.done() and not task.executing():
                    task.cancel()  # never started: closes its coroutine (no warning)
            return bool(super().shutdown(timeout_sec)) and drained

    return DrainingMultiThreadedExecutor(num_threads=num_threads, context=context)
