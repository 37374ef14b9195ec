"""``cmm budget``: GUM-style uncertainty budget at a point (and over the envelope)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..core.model.layout import PARAMETER_GROUPS
from ..core.model.workspace import ENVELOPE_SIDE, cube_fit, reachability
from ..core.uncertainty.budget import budget, region_budget
from ._common import CliError, add_command, config_from_args, emit, table


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, 'budget', _budget, point=True,
                    help='per-parameter / per-group uncertainty budget (GUM)')
    p.add_argument('--sort', choices=('max', 'x', 'y', 'z'), default='max',
                   help='order rows by the largest percentage over axes, or one axis')
    p.add_argument('--csv', type=Path, metavar='FILE', help='write the budget as CSV (SI)')
    p.add_argument('--markdown', type=Path, metavar='FILE', help='write the budget as Markdown')
    p.add_argument('--region', action='store_true',
                   help='also summarise the groups over the 100 mm envelope (9^3 grid)')


def _budget(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    p = np.array(args.point, dtype=float)
    r = reachability(p, cfg.geometry)
    b = budget(p, cfg.geometry, cfg.parameter_covariance, sort_by=args.sort)
    rows = [(r_.name, r_.group, r_.u * 1e6, *r_.c, *r_.percent) for r_ in b.rows]
    rows.append(('correlation', '', '', '', '', '', *b.correlation_percent))
    human = [f'budget at {np.round(p * 1e3, 3).tolist()} mm, preset {cfg.geometry.name}, '
             f'sigma = ({", ".join(f"{v * 1e6:.4f}" for v in b.sigma)}) um',
             table(['input', 'group', 'u (um|urad)', 'c_x', 'c_y', 'c_z', '%x', '%y', '%z'],
                   rows, fmt='{:.3f}'),
             '', table(['group', '%x', '%y', '%z'],
                       [(k, *v) for k, v in b.group_percent().items()], fmt='{:.2f}')]
    if not r.reachable[0]:
        human.append(f'warning: point not reachable: {r.reason[0]}')
    data = {**b.to_dict(), 'reachable': bool(r.reachable[0]), 'reason': r.reason[0],
            'geometry': cfg.geometry.name}
    if args.region:
        fit = cube_fit(ENVELOPE_SIDE, cfg.geometry)
        if fit.z_centre is None:
            raise CliError(f'the {ENVELOPE_SIDE * 1e3:g} mm envelope does not fit for preset '
                           f'{cfg.geometry.name}; no region budget')
        s = ENVELOPE_SIDE / 2
        u = np.linspace(-s, s, 9)
        gx, gy, gz = np.meshgrid(u, u, fit.z_centre + u, indexing='ij')
        rb = region_budget(np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()]),
                           cfg.geometry, cfg.parameter_covariance)
        human += ['', f'over the envelope (centre z {fit.z_centre * 1e3:.1f} mm, '
                      f'{rb.n_points} points): group share of the mean variance',
                  table(['group', '%x mean', '%y mean', '%z mean'],
                        [(k, *rb.group_mean_percent[k]) for k in PARAMETER_GROUPS],
                        fmt='{:.2f}')]
        data['region'] = rb.to_dict()
    for path, text in ((args.csv, b.to_csv), (args.markdown, b.to_markdown)):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text())
            human.append(f'wrote {path}')
    emit(args, '\n'.join(human), data)
    return 0
