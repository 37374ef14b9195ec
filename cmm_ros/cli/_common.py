"""Helpers shared by the ``cmm`` sub-commands: commands, config and simulation options, output."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._share import config_dir
from ..core.model.config import CmmConfig
from ..core.model.config_file import load_config
from ..core.model.geometry import PRESETS

__all__ = ['CliError', 'add_command', 'add_config_arguments', 'add_output_arguments',
           'add_simulation_arguments', 'config_from_args', 'emit', 'table', 'to_jsonable',
           'point_argument', 'progress', 'ARTIFACTS', 'DEFAULT_ARTIFACT', 'LIVE_CONFIG',
           'is_live_config', 'config_path']

#: The shipped artifact descriptions (source tree, else the installed share: cmm_ros._share).
ARTIFACTS = config_dir('artifacts') / 'artifacts'
#: The calibration artifact of the commands that calibrate: the 5 x 5 ball plate.
DEFAULT_ARTIFACT = ARTIFACTS / 'ball_plate_5x5_20mm.yaml'
#: Interferometer noise per reading of the seeded virtual machine, m (the simulator's).
DEFAULT_NOISE = 1e-9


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


def add_output_arguments(parser: argparse.ArgumentParser, plot: bool | str = True,
                         json_help: str = 'machine-readable output, SI units') -> None:
    """--json (SI units, machine output) and optionally --plot FILE.png (``plot``: its help)."""
    parser.add_argument('--json', action='store_true', help=json_help)
    if plot:
        parser.add_argument('--plot', type=Path, metavar='FILE.png',
                            help=plot if isinstance(plot, str) else 'write a figure')


def add_command(sub: argparse._SubParsersAction, name: str, func: Any, *,
                point: bool | Sequence[float] = False, config: bool = True,
                output: bool = True, plot: bool | str = False,
                json_help: str = 'machine-readable output, SI units',
                simulation: Mapping[str, str] | None = None,
                **parser_kw: Any) -> argparse.ArgumentParser:
    """A sub-command ``name`` run by ``func(args)`` with the usual options.

    Parameters
    ----------
    sub : the sub-parsers of ``cmm``
    name : str
    func : callable
        ``func(args) -> int`` (the exit status).
    point : bool or (3,) sequence of float, m
        Add ``--point X Y Z``: required if True, else with this default.
    config, output : bool
        Add :func:`add_config_arguments`, :func:`add_output_arguments`.
    plot : bool or str
        With ``output``: add ``--plot`` (a str is its help).
    json_help : str
        With ``output``: the help of ``--json``.
    simulation : dict of str to str, optional
        The options of a run on the seeded virtual machine that come next, as
        :func:`add_simulation_arguments`' keywords (``{'seed': HELP}``...).
    **parser_kw
        ``help``, ``description``... of the sub-parser; the description defaults to
        ``func``'s docstring (one home for what the command does).
    """
    if 'description' not in parser_kw and getattr(func, '__doc__', None):
        parser_kw['description'] = ' '.join(func.__doc__.split())
    p = sub.add_parser(name, **parser_kw)
    if point is True:
        point_argument(p)
    elif point is not False:
        point_argument(p, required=False, default=point)
    if config:
        add_config_arguments(p)
    if output:
        add_output_arguments(p, plot=plot, json_help=json_help)
    if simulation:
        add_simulation_arguments(p, **simulation)
    p.set_defaults(func=func)
    return p


def add_simulation_arguments(parser: Any, *, seed: str | None = None,
                             artifact: str | None = None, samples: str | None = None,
                             noise: str | None = None) -> None:
    """The options of a run on the seeded virtual machine; each given help adds its option.

    ``--seed S`` (int, 0), ``--artifact FILE`` (:data:`DEFAULT_ARTIFACT`), ``--samples N``
    (readings averaged per probed point, 100), ``--noise SIGMA`` (interferometer noise per
    reading, m, :data:`DEFAULT_NOISE`): one type, default and metavar for every command.
    An empty help adds the option without a help text. ``parser`` may be an argument group.
    """
    if seed is not None:
        parser.add_argument('--seed', type=int, default=0, help=seed or None)
    if artifact is not None:
        parser.add_argument('--artifact', type=Path, default=DEFAULT_ARTIFACT, metavar='FILE',
                            help=artifact or None)
    if samples is not None:
        parser.add_argument('--samples', type=int, default=100, help=samples or None)
    if noise is not None:
        parser.add_argument('--noise', type=float, default=DEFAULT_NOISE, metavar='SIGMA',
                            help=noise)


#: The live machine's parameters file (``config/cmm.yaml``, source tree or installed share).
LIVE_CONFIG = config_dir('cmm.yaml') / 'cmm.yaml'


def is_live_config(path: Path | None) -> bool:
    """``path`` is the shipped live parameters file :data:`LIVE_CONFIG`."""
    try:
        return path is not None and Path(path).resolve() == LIVE_CONFIG.resolve()
    except OSError:
        return False


def config_path(args: argparse.Namespace, *, live: bool = False) -> Path | None:
    """The parameters file :func:`config_from_args` reads: ``--config``, else for a live
    command without ``--preset`` :data:`LIVE_CONFIG` (when it exists), else None."""
    path = getattr(args, 'config', None)
    if path is None and live and getattr(args, 'preset', None) is None and LIVE_CONFIG.is_file():
        return LIVE_CONFIG
    return None if path is None else Path(path)


def config_from_args(args: argparse.Namespace, *, live: bool = False) -> CmmConfig:
    """The configuration selected by :func:`add_config_arguments` options.

    ``live=True`` (the commands that describe the live machine, docs/uncertainty.md):
    without ``--config`` and ``--preset`` the live machine's file :data:`LIVE_CONFIG`
    (``config/cmm.yaml``, rectangular convention, :func:`config_path`); with ``--preset``
    alone that preset in the live convention, rectangular. Otherwise (the commands that
    reproduce the source) the source's eps = 3 sigma. ``--k`` / ``--rectangular``
    override all of them.
    """
    path = config_path(args, live=live)
    cfg = load_config(path, preset_name=getattr(args, 'preset', None))
    if live and path is None:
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
