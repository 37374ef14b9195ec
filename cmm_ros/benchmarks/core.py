"""``cmm bench --suite core``: batch kinematics, covariance and Monte Carlo throughput.

Each batch figure is compared against a straightforward per-sample numpy baseline
run in the same process: a Python loop over samples with ``np.linalg.solve`` per
sample, timed on a subset (``--baseline``) and expressed per sample. Times are
medians of ``--repeats`` runs; nothing here asserts a speed.

The baselines (``_baseline_fk``, ``_baseline_cov``, ``_baseline_mc``) are deliberately
a second, straightforward writing of the forward kinematics, of J Lambda J^T and of the
Monte Carlo, independent of cmm_ros.core's kernels: they are what the batch figures are
compared with, and a cross-check of the kernels before anything is timed. They are not
used anywhere else.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from ..core.model.config import CmmConfig
from ..core.model.errormodel import output_covariance
from ..core.model.geometry import Geometry
from ..core.model.kinematics import forward, inverse
from ..core.model.kinematics_model import KinematicsModel
from ..core.uncertainty.montecarlo import run_monte_carlo
from . import NumberOption, median_time

SUITE_NAME = 'core'
#: --samples (batch size), --trials (Monte Carlo), --baseline (per-sample loop size).
OPTIONS = (NumberOption('--samples', int, 1_000_000, 2,
                        help='batch size for kinematics / covariance'),
           NumberOption('--trials', int, 1_000_000, 2, help='Monte Carlo trials'),
           NumberOption('--baseline', int, 2000, 2,
                        help='samples timed for the per-sample baseline'))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group('core suite')
    for option in OPTIONS:
        option.add(g)


def _baseline_fk(legs: np.ndarray, geometry: Geometry) -> np.ndarray:
    """Per-sample forward kinematics: 2x2 np.linalg.solve, then z."""
    a, b = geometry.joint_offsets()
    m = 2.0 * np.array([[a[1] - a[0], b[1] - b[0]], [a[2] - a[0], b[2] - b[0]]])
    s = a * a + b * b
    out = np.empty((legs.shape[0], 3))
    for n in range(legs.shape[0]):
        L = legs[n] + np.asarray(geometry.leg_offset)
        rhs = np.array([L[0] ** 2 - L[1] ** 2 + s[1] - s[0], L[0] ** 2 - L[2] ** 2 + s[2] - s[0]])
        xy = np.linalg.solve(m, rhs)
        out[n, :2] = xy
        out[n, 2] = np.sqrt(L[0] ** 2 - (xy[0] - a[0]) ** 2 - (xy[1] - b[0]) ** 2)
    return out


def _baseline_cov(points: np.ndarray, geometry: Geometry, lam: np.ndarray) -> np.ndarray:
    """Per-sample J = U^-1 C by np.linalg.solve, then J Lambda J^T."""
    a, b = geometry.joint_offsets()
    rf, rp = np.asarray(geometry.frame_radius), np.asarray(geometry.platform_radius)
    thf, thp = np.asarray(geometry.frame_angle), np.asarray(geometry.platform_angle)
    out = np.empty((points.shape[0], 3, 3))
    for n in range(points.shape[0]):
        x, y, z = points[n]
        u = np.array([[x - a[i], y - b[i], z] for i in range(3)])
        c = np.zeros((3, 15))
        for i in range(3):
            ux, uy = u[i, 0], u[i, 1]
            c[i, i] = np.linalg.norm(u[i])
            c[i, 3 + i] = -(ux * np.cos(thp[i]) + uy * np.sin(thp[i]))
            c[i, 6 + i] = ux * np.cos(thf[i]) + uy * np.sin(thf[i])
            c[i, 9 + i] = rp[i] * (ux * np.sin(thp[i]) - uy * np.cos(thp[i]))
            c[i, 12 + i] = rf[i] * (uy * np.cos(thf[i]) - ux * np.sin(thf[i]))
        j = np.linalg.solve(u, c)
        out[n] = j @ lam @ j.T
    return out


def _baseline_chain(legs: np.ndarray, geometry: Geometry, lam: np.ndarray) -> np.ndarray:
    """The per-sample baseline of the node's path: forward kinematics, then covariance."""
    return _baseline_cov(_baseline_fk(legs, geometry), geometry, lam)


def _solve_each(model: KinematicsModel, legs: list[list[float]]) -> list[Any]:
    """The per-message path: one :meth:`KinematicsModel.solve_one` call per sample."""
    return [model.solve_one(*row) for row in legs]


def _baseline_mc(point: np.ndarray, cfg: CmmConfig, trials: int, seed: int) -> np.ndarray:
    """Per-trial Monte Carlo: draw 15 parameters, 2x2 solve, z."""
    g = cfg.geometry
    nominal = g.parameter_vector(inverse(point, g) + np.asarray(g.leg_offset))
    sig = cfg.sigma
    rng = np.random.default_rng(seed)
    out = np.empty((trials, 3))
    for n in range(trials):
        p = nominal + rng.standard_normal(15) * sig
        a = p[6:9] * np.cos(p[12:15]) - p[3:6] * np.cos(p[9:12])
        b = p[6:9] * np.sin(p[12:15]) - p[3:6] * np.sin(p[9:12])
        m = 2.0 * np.array([[a[1] - a[0], b[1] - b[0]], [a[2] - a[0], b[2] - b[0]]])
        s = a * a + b * b
        L = p[:3]
        xy = np.linalg.solve(m, [L[0] ** 2 - L[1] ** 2 + s[1] - s[0],
                                 L[0] ** 2 - L[2] ** 2 + s[2] - s[0]])
        out[n, :2] = xy
        out[n, 2] = np.sqrt(L[0] ** 2 - (xy[0] - a[0]) ** 2 - (xy[1] - b[0]) ** 2)
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the suite, print one line per figure, return the figures (SI: samples/s)."""
    n, trials, nb = (option.value(args) for option in OPTIONS)
    repeats = int(getattr(args, 'repeats', 5))
    quiet = bool(getattr(args, 'json', False))
    cfg = CmmConfig()
    g = cfg.geometry
    lam = cfg.parameter_covariance
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, (n, 2)), rng.uniform(0.35, 0.45, n)])
    legs = inverse(pts, g)
    sub_legs, sub_pts = legs[:nb], pts[:nb]
    point = np.array([0.0, 0.0, 0.35])

    # the batch and baseline paths agree before anything is timed
    np.testing.assert_allclose(_baseline_fk(sub_legs[:50], g), forward(sub_legs[:50], g),
                               atol=1e-12)
    np.testing.assert_allclose(_baseline_cov(sub_pts[:50], g, lam),
                               output_covariance(sub_pts[:50], g, lam), rtol=1e-9, atol=1e-25)

    results: dict[str, Any] = {'suite': SUITE_NAME, 'samples': n, 'trials': trials,
                               'baseline_samples': nb, 'repeats': repeats}
    cases: list[tuple[str, int, Callable[[], Any], int, Callable[[], Any]]] = [
        ('forward_kinematics', n, lambda: forward(legs, g),
         nb, lambda: _baseline_fk(sub_legs, g)),
        ('forward_kinematics+covariance', n,
         lambda: output_covariance(forward(legs, g), g, lam),
         nb, lambda: _baseline_cov(_baseline_fk(sub_legs, g), g, lam)),
        ('monte_carlo', trials,
         lambda: run_monte_carlo(point, cfg, trials=trials, seed=1),
         nb, lambda: _baseline_mc(point, cfg, nb, 1)),
    ]
    # the node's paths (KinematicsModel), with the diagonal and with a full, correlated
    # Lambda_p (as after calibration: tolerance.covariance)
    d = np.sqrt(np.diag(lam))
    corr = 0.5 * np.eye(15) + 0.5 * np.ones((15, 15))      # every pair correlated 0.5
    lam_full = d[:, None] * corr * d[None, :]
    po, co = np.empty((n, 3)), np.empty((n, 6))
    n1 = min(n, 20000)
    legs1 = legs[:n1].tolist()
    for label, lm in (('diagonal', lam), ('full', lam_full)):
        model = KinematicsModel(g, lm)
        ref = output_covariance(forward(sub_legs[:50], g), g, lm)
        np.testing.assert_allclose(_baseline_cov(sub_pts[:50], g, lm), ref, rtol=1e-9,
                                   atol=1e-25)
        st = model.solve_into(legs[:50], po[:50], co[:50])
        assert not st.any()
        np.testing.assert_allclose(co[:50, 5], ref[:, 2, 2], rtol=1e-9)
        one = model.solve_one(*legs1[0])[2]
        assert abs(one[0] - ref[0, 0, 0]) <= 1e-9 * ref[0, 0, 0]
        chain_base = partial(_baseline_chain, sub_legs, g, lm)
        cases.append((f'node batch solve_into, {label} Lambda', n,
                      partial(model.solve_into, legs, po, co), nb, chain_base))
        cases.append((f'node per-message solve_one, {label}', n1,
                      partial(_solve_each, model, legs1), nb, chain_base))
    for name, size, batch, bsize, base in cases:
        t_batch = median_time(batch, repeats)
        t_base = median_time(base, max(1, repeats // 2))
        rate, base_rate = size / t_batch, bsize / t_base
        results[name] = {'batch_seconds': t_batch, 'batch_per_s': rate,
                         'baseline_per_s': base_rate, 'ratio': rate / base_rate}
        if not quiet:
            print(f'{name:42s} {size:>9d} in {t_batch * 1e3:8.1f} ms  {rate:12.4g}/s   '
                  f'baseline {base_rate:10.4g}/s   ratio {rate / base_rate:8.1f}x')
    return results
