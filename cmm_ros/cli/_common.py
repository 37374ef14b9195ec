"""Helpers shared by the ``cmm`` sub-commands: config options, output, units."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..core.config import CmmConfig, load_config
from ..core.geometry import PRESETS

__all__ = ['CliError', 'add_config_arguments', 'add_output_arguments', 'config_from_args',
           'emit', 'table', 'to_jsonable', 'point_argument', 'progress']


class CliError(Exception):
    """A user error: printed as ``cmm CMD: error: ...`` with exit status 2."""


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--config FILE / --preset NAME / --k / --rectangular (tolerance convention)."""
    g = parser.add_argument_group('configuration (default: design preset, source tolerances, k=3)')
    g.add_argument('--config', type=Path, metavar='FILE',
                   help='ROS 2 parameters file (e.g. config/cmm.yaml)')
    g.add_argument('--preset', choices=sorted(PRESETS), help='named parameter set')
    g.add_argument('--k', type=float, dest='coverage_factor', metavar='K',
                   help='coverage factor: tolerance eps = K sigma (source: 3)')
    g.add_argument('--rectangular', action='store_true',
                   help='treat each tolerance as a rectangular +-eps (sigma = eps/sqrt 3)')


def add_output_arguments(parser: argparse.ArgumentParser, plot: bool = True) -> None:
    """--json (SI units, machine output) and optionally --plot FILE.png."""
    parser.add_argument('--json', action='store_true', help='machine-readable output, SI units')
    if plot:
        parser.add_argument('--plot', type=Path, metavar='FILE.png', help='write a figure')


def config_from_args(args: argparse.Namespace, *, live: bool = False) -> CmmConfig:
    """The configuration selected by :func:`add_config_arguments` options.

    ``live=True`` (commands of the live stack: session, calibrate, coverage): without
    ``--config`` the convention is the live stack's, rectangular (as ``config/cmm.yaml``);
    otherwise the source's eps = 3 sigma. ``--k`` / ``--rectangular`` override both.
    """
    cfg = load_config(getattr(args, 'config', None), preset_name=getattr(args, 'preset', None))
    if live and getattr(args, 'config', None) is None:
        cfg = cfg.with_convention('rectangular')
    k = getattr(args, 'coverage_factor', None)
    rect = getattr(args, 'rectangular', False)
    if k is not None or rect:
        # --k K selects the normal convention (eps = K sigma) even where the file says
        # rectangular (config/cmm.yaml): the source's convention stays one flag away
        cfg = CmmConfig(cfg.geometry, cfg.tolerances,
                        'rectangular' if rect else 'normal',
                        k if k is not None else cfg.coverage_factor, cfg.covariance)
    return cfg


def point_argument(parser: argparse.ArgumentParser, required: bool = True,
                   default: Sequence[float] | None = None) -> None:
    """--point X Y Z in metres."""
    parser.add_argument('--point', nargs=3, type=float, metavar=('X', 'Y', 'Z'),
                        required=required, default=default,
                        help='probe position in cmm_frame, m (e.g. 0 0 0.35)')


def to_jsonable(obj: Any) -> Any:
    """numpy -> plain Python for json; non-finite floats become None (never NaN in JSON)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def emit(args: argparse.Namespace, human: str, data: dict[str, Any]) -> None:
    """Print ``data`` as JSON with --json, else the human text."""
    if getattr(args, 'json', False):
        json.dump(to_jsonable(data), sys.stdout, indent=2)
        sys.stdout.write('\n')
    else:
        sys.stdout.write(human.rstrip('\n') + '\n')


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]], fmt: str = '{:.4f}') -> str:
    """A plain-text table with right-aligned columns; floats formatted with ``fmt``."""
    cells = [[h for h in headers]]
    for row in rows:
        cells.append([fmt.format(v) if isinstance(v, (float, np.floating)) else str(v)
                      for v in row])
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ['  '.join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    lines.insert(1, '  '.join('-' * w for w in widths))
    return '\n'.join(lines)


def progress(iterable: Iterable[Any] | None = None, **kwargs: Any) -> Any:
    """A tqdm progress bar on stderr, silent when stderr is not a terminal or with --json."""
    from tqdm import tqdm
    kwargs.setdefault('disable', None)  # tqdm: None disables on non-TTY
    kwargs.setdefault('file', sys.stderr)
    kwargs.setdefault('leave', False)
    return tqdm(iterable, **kwargs)
