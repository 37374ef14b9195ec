"""Benchmark suites for ``cmm bench --suite NAME``.

A suite is a module in this package that defines ``SUITE_NAME: str`` and
``run(args: argparse.Namespace) -> dict`` (it prints its own lines and returns the
figures for ``--json``). Optionally ``add_arguments(parser)`` adds suite options
(they must not clash with other suites'). Modules are discovered on import, so a new
suite is one new file, e.g. ``cmm_ros/benchmarks/ros.py`` with ``SUITE_NAME = 'ros'``.
"""

from __future__ import annotations

import argparse
import importlib
import math
import pkgutil
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

__all__ = ['discover_suites', 'median_time', 'NumberOption']


def discover_suites() -> dict[str, ModuleType]:
    """Suite name -> module, for every module here that defines SUITE_NAME and run()."""
    suites: dict[str, ModuleType] = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith('_'):
            continue
        module = importlib.import_module(f'{__name__}.{info.name}')
        name = getattr(module, 'SUITE_NAME', None)
        if isinstance(name, str) and callable(getattr(module, 'run', None)):
            suites[name] = module
    return suites


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time (s, perf_counter) of ``repeats`` calls of ``fn`` after one warm-up."""
    fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _number(v: float) -> str:
    """1000000 -> '1e6', 2000 -> '2000', 0.1 -> '0.1'."""
    return f'{v:.6g}'.replace('e+0', 'e').replace('e+', 'e')


@dataclass(frozen=True)
class NumberOption:
    """A numeric suite option: its flag, type, default and accepted range in one place.

    The help states the default and the range; :meth:`value` reads the option from a
    (possibly partial) namespace, falling back to the same default, and refuses a value
    outside ``[low, high]`` with a ``ValueError`` naming the flag.
    """

    flag: str
    kind: type[int] | type[float]
    default: float
    low: float
    high: float = math.inf
    help: str = ''
    unit: str = ''

    @property
    def dest(self) -> str:
        return self.flag.lstrip('-').replace('-', '_')

    def add(self, group: Any) -> None:
        """Add the option to an argument parser or group."""
        bounds = (f'at least {_number(self.low)}' if math.isinf(self.high)
                  else f'{_number(self.low)} to {_number(self.high)}')
        group.add_argument(self.flag, type=self.kind, default=self.default,
                           help=f'{self.help} (default {_number(self.default)}; {bounds})')

    def value(self, args: argparse.Namespace) -> Any:
        """The option's value in ``args`` (the default if absent), checked against the range."""
        v = self.kind(getattr(args, self.dest, self.default))
        if not self.low <= v <= self.high:
            unit = f' {self.unit}' if self.unit else ''
            if math.isinf(self.high):
                raise ValueError(f'{self.flag} must be >= {_number(self.low)}{unit}, got {v!r}')
            raise ValueError(f'{self.flag} must be in [{_number(self.low)}, '
                             f'{_number(self.high)}]{unit}, got {v!r}')
        return v
