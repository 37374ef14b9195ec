"""Shared fixtures and helpers. Every ROS process the tests start stays on loopback."""

from __future__ import annotations

import ast
import inspect
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

# Network rule (README, docs/security.md): set before rclpy is imported anywhere.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(60 + os.getpid() % 40))
os.environ.setdefault('MPLBACKEND', 'Agg')
# One BLAS thread: the fits' small SVDs ran 2 to 13 times slower with OpenBLAS's default
# threads on this 2-core machine whenever another process was busy (threads that wait
# for a descheduled peer spin); set before numpy is imported (docs/performance.md)
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
# loopback-only DDS sockets for the in-process tests too (the executables do it themselves)
from cmm_ros.nodes.network import apply_network_profile  # noqa: E402

apply_network_profile()

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / 'config' / 'cmm.yaml'


def wait_for(condition: Callable[[], bool], timeout: float, spin: Callable[[], None] | None = None,
             what: str = 'condition') -> None:
    """Spin (or poll) until ``condition()`` is true; fail after ``timeout`` s (steady clock)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out after {timeout} s waiting for {what}')
        if spin is not None:
            spin()
        else:
            time.sleep(0.01)


FAST_TIER = os.environ.get('CMM_TEST_TIER') == 'fast'


def examples(n: int) -> int:
    """Hypothesis ``max_examples`` of a property test that draws ``n`` in make test: a
    fifth of them in the fast tier (at least 10, or ``n`` if fewer), where the full count
    is not needed to run a property that can fail."""
    return max(min(n, 10), n // 5) if FAST_TIER else n


@pytest.fixture
def ros_context() -> Iterator[object]:
    """An isolated, initialised rclpy Context, shut down after the test."""
    rclpy = pytest.importorskip('rclpy')
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def probe(ros_context: object) -> Iterator[tuple[object, Callable[[], None]]]:
    """A plain node on its own SingleThreadedExecutor in the test's context: (node, spin)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    node = rclpy.create_node('test_probe', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    yield node, (lambda: ex.spin_once(timeout_sec=0.02))
    ex.remove_node(node)
    node.destroy_node()
    ex.shutdown()


@pytest.fixture
def harness(ros_context: object) -> Iterator[Callable[..., object]]:
    """``harness(*nodes)``: the nodes and a probe on one executor (``_faults.Harness``),
    all closed after the test."""
    from _faults import Harness
    made: list[Harness] = []

    def make(*nodes: object) -> Harness:
        made.append(Harness(ros_context, *nodes))
        return made[-1]
    yield make
    for h in made:
        h.close()


@pytest.fixture
def repo() -> Path:
    return REPO


# ---------------------------------------------------------------- test tiers
# Markers are applied here, from what a test uses, so that `make test-fast`
# (-m "not slow and not multiprocess") never starts a process by accident:
# - `ros`: the module needs rclpy (imports it, or a ROS fixture is used);
# - `multiprocess`: the test, a fixture of this directory it uses (any scope), or a
#   module helper either calls, starts an executable or a subprocess (`exe(`, `Proc(`,
#   `Chain(`, `subprocess.`, `sys.executable`); such tests also get `slow`.
# In the fast tier a test that still starts a process fails and names itself, and the
# summary names the tests over FAST_TEST_CPU_S (below).

ROS_FIXTURES = frozenset({'ros_context', 'probe', 'harness', 'module_context'})
_SPAWNS = re.compile(r'\b(?:exe|Proc|Chain|run_cli|_run|_cmm)\(|\bsubprocess\.|sys\.executable')
_ROS_IMPORT = re.compile(r"^(?:import rclpy|from rclpy\b)|importorskip\('rclpy'\)", re.M)


class _ModuleInfo:
    """One test module read once: whether it imports rclpy, the source of each function and
    method by qualified name (decorators included), its module-level functions that spawn."""

    def __init__(self, path: str) -> None:
        try:
            self.src = Path(path).read_text()
            tree = ast.parse(self.src)
        except (OSError, SyntaxError, ValueError):
            self.src, tree = '', ast.Module(body=[], type_ignores=[])
        lines = self.src.splitlines(keepends=True)
        self.functions: dict[str, str] = {}

        def visit(body: list[ast.stmt], prefix: str) -> None:
            for node in body:
                if isinstance(node, ast.ClassDef):
                    visit(node.body, f'{prefix}{node.name}.')
                elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                    self.functions[prefix + node.name] = ''.join(
                        lines[first - 1:node.end_lineno])
        visit(tree.body, '')
        self.spawning = {name for name, code in self.functions.items()
                         if '.' not in name and _SPAWNS.search(code)}
        self.imports_rclpy = _ROS_IMPORT.search(self.src) is not None


_modules: dict[str, _ModuleInfo] = {}


def _module_info(module: object) -> _ModuleInfo:
    path = getattr(module, '__file__', '') or ''
    if path not in _modules:
        _modules[path] = _ModuleInfo(path)
    return _modules[path]


def _starts_process(fn: Callable[..., object]) -> bool:
    """Whether ``fn`` (a test or a fixture function) starts a process, itself or through a
    module-level function of its module."""
    fn = inspect.unwrap(fn)
    module = sys.modules.get(getattr(fn, '__module__', ''))
    info = _module_info(module) if module is not None else None
    src = info.functions.get(getattr(fn, '__qualname__', '')) if info is not None else None
    if src is None:          # not found in its module's source: read it the slow way
        try:
            src = inspect.getsource(fn)
        except (OSError, TypeError):
            return False
    if _SPAWNS.search(src):
        return True
    return info is not None and any(re.search(rf'\b{re.escape(other)}\(', src)
                                    for other in info.spawning
                                    if other != getattr(fn, '__name__', None))


def _test_fixtures(item: pytest.Item) -> Iterator[Callable[..., object]]:
    """The functions of the fixtures ``item`` uses (all scopes) that are written here."""
    info = getattr(item, '_fixtureinfo', None)
    for name in getattr(item, 'fixturenames', ()):
        for fixturedef in (info.name2fixturedefs.get(name, ()) if info is not None else ()):
            path = getattr(inspect.getmodule(fixturedef.func), '__file__', None) or ''
            if Path(path).parent == REPO / 'test':
                yield fixturedef.func


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = getattr(item, 'module', None)
        fn = getattr(item, 'function', None)
        if module is None or fn is None:
            continue
        info = _module_info(module)
        if info.imports_rclpy or ROS_FIXTURES & set(getattr(item, 'fixturenames', ())):
            item.add_marker(pytest.mark.ros)
        if _starts_process(fn) or any(_starts_process(f) for f in _test_fixtures(item)):
            item.add_marker(pytest.mark.multiprocess)
            item.add_marker(pytest.mark.slow)


# With CMM_TEST_TIER=fast (make test-fast) a test that starts a process although it is
# not marked multiprocess fails, naming itself (its marker is missing): in its body or
# in a fixture of any scope, set up or torn down for it.
_running: list[pytest.Item] = []
_cpu: dict[str, float] = {}
#: CPU seconds above which a fast-tier test is named in the summary (a candidate for slow)
FAST_TEST_CPU_S = 2.0


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> object:
    _running.append(item)
    t0 = time.process_time()
    try:
        return (yield)
    finally:
        _cpu[item.nodeid] = time.process_time() - t0
        _running.pop()


def pytest_configure(config: pytest.Config) -> None:
    if not FAST_TIER:
        return
    import subprocess
    real = subprocess.Popen.__init__

    def guarded(self: object, *args: object, **kwargs: object) -> None:
        item = _running[-1] if _running else None
        if item is not None and item.get_closest_marker('multiprocess') is None:
            raise AssertionError(f'{item.nodeid} starts a process but is not marked '
                                 f'multiprocess (add @pytest.mark.multiprocess): '
                                 f'{args[0] if args else ""}')
        real(self, *args, **kwargs)  # type: ignore[arg-type]
    subprocess.Popen.__init__ = guarded  # type: ignore[method-assign]
    config.add_cleanup(lambda: setattr(subprocess.Popen, '__init__', real))


def pytest_terminal_summary(terminalreporter: object, exitstatus: int,
                            config: pytest.Config) -> None:
    """In the fast tier: its CPU time, and the tests over FAST_TEST_CPU_S (mark them slow,
    with a smaller version if they cover something the tier needs)."""
    if not FAST_TIER or not _cpu:
        return
    write = terminalreporter.write_line  # type: ignore[attr-defined]
    over = sorted(((t, k) for k, t in _cpu.items() if t > FAST_TEST_CPU_S), reverse=True)
    write(f'fast tier: {len(_cpu)} tests, {sum(_cpu.values()):.1f} s CPU in the tests; '
          f'{len(over)} over {FAST_TEST_CPU_S:g} s CPU' + (':' if over else ''))
    for t, k in over:
        write(f'  {t:5.1f} s  {k}')
