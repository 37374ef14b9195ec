"""What the session and demo figures show, read back from the matplotlib objects.

Regressions of issue 24 ("the picture"): the verification plot had the session plot's
title; the per-target bars compared |mean - target| with the principal sigma while the
verdict uses the Mahalanobis distance d_M; the legend covered the last bars; no figure
showed before vs after calibration or the calibration residuals. Each figure is rendered
with the Agg backend into a temporary directory and its Figure/Axes are inspected
(titles, labels, bar heights against the data, the legend's box against the bars); no
pixels are compared.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import REPO  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.text import Annotation  # noqa: E402

from cmm_ros.core.model.config_file import load_config  # noqa: E402
from cmm_ros.core.model.errormodel import K95_3D  # noqa: E402
from cmm_ros.session.plan import Target  # noqa: E402
from cmm_ros.session.report import SessionResult, TargetResult, plot_session  # noqa: E402

#: The calibration commands' default artifact (cmm calibrate --artifact).
DEFAULT_ARTIFACT = REPO / 'config' / 'artifacts' / 'ball_plate_5x5_20mm.yaml'


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[Figure]]:
    """The figures the plotting functions close, kept for inspection (then closed)."""
    kept: list[Figure] = []
    close = plt.close

    def keep(fig: Any = None) -> None:
        if isinstance(fig, Figure):
            kept.append(fig)
        close(fig)

    monkeypatch.setattr(plt, 'close', keep)
    yield kept
    for fig in kept:
        close(fig)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def _measured(name: str, point: tuple[float, float, float], error_um: tuple[float, ...],
              sigmas_um: tuple[float, float, float], rng: np.random.Generator,
              n: int = 40) -> TargetResult:
    """An accepted target whose points average exactly to ``point + error``, with an
    anisotropic, rotated covariance (so that d_M is not |e| / principal sigma)."""
    err = np.asarray(error_um) * 1e-6
    noise = rng.normal(scale=0.05e-6, size=(n, 3))
    noise -= noise.mean(axis=0)
    rot = _rotation(rng)
    cov = rot @ np.diag((np.asarray(sigmas_um) * 1e-6) ** 2) @ rot.T
    return TargetResult(Target(name, point), 'accepted', points=np.asarray(point) + err + noise,
                        covariance=cov, verdict='accepted')


def _session(seed: int, errors: dict[str, tuple[float, ...]], refused: tuple[str, ...] = (),
             isotropic: bool = False) -> SessionResult:
    """A session over the same eight targets: those in ``errors`` measured with that error
    (um), those in ``refused`` refused ``sigma_too_high``, one with a single point; the
    predicted sigmas anisotropic and different per target, or 1 um each."""
    rng = np.random.default_rng(seed)
    cfg = load_config(None)
    names = ['centre', 'x+', 'x-', 'y+', 'y-', 'z+', 'corner', 'single']
    points = [(0.0, 0.0, 0.40), (0.03, 0.0, 0.40), (-0.03, 0.0, 0.40), (0.0, 0.03, 0.40),
              (0.0, -0.03, 0.40), (0.0, 0.0, 0.43), (0.05, 0.05, 0.45), (0.01, 0.01, 0.41)]
    sigmas = [(0.3, 0.6, 1.2), (1.1, 0.2, 0.5), (0.4, 0.4, 1.6), (0.9, 0.3, 0.3),
              (0.5, 1.5, 0.2), (0.2, 0.7, 0.9), (0.8, 0.8, 2.0), (0.5, 0.5, 0.5)]
    results = []
    for name, p, s in zip(names, points, sigmas, strict=True):
        s = (1.0, 1.0, 1.0) if isotropic else s
        if name in refused:
            results.append(TargetResult(Target(name, p), 'sigma_too_high',
                                        verdict='sigma_too_high'))
        elif name == 'single':
            results.append(_measured(name, p, (0.1, 0.1, 0.1), s, rng, n=1))
        else:
            results.append(_measured(name, p, errors[name], s, rng))
    return SessionResult(results, cfg, cfg.geometry, seed, 1000.0, 1.0, 1000, {}, False)


#: Errors (um) chosen so that the order of |e| differs from the order of d_M, and one
#: target ('y-') lies outside the 95 % region.
BEFORE = {'centre': (0.5, -0.4, 0.9), 'x+': (2.5, 0.3, -0.2), 'x-': (-0.6, 0.8, 1.9),
          'y+': (0.2, 1.1, -0.3), 'y-': (0.9, -0.1, 1.4), 'z+': (-0.3, 0.5, 0.6),
          'corner': (1.0, 1.0, 1.0)}
AFTER = {'centre': (0.05, -0.04, 0.09), 'x+': (0.2, 0.03, -0.02), 'x-': (-0.06, 0.08, 0.2),
         'y+': (0.02, 0.1, -0.03), 'y-': (0.3, -0.01, 0.1), 'z+': (-0.03, 0.05, 0.06),
         'corner': (0.1, 0.1, 0.1)}


def _bars(ax: Any) -> list[Rectangle]:
    return [p for c in ax.containers for p in c.patches]


def _legend_clear_of(ax: Any, artists: list[Any]) -> list[str]:
    """The artists whose box overlaps the axes' legend box (display coordinates of the
    figure drawn again on an Agg canvas: the closed figure has none)."""
    canvas = FigureCanvasAgg(ax.figure)
    canvas.draw()
    renderer = canvas.get_renderer()
    box = ax.get_legend().get_window_extent(renderer)
    return [f'{type(a).__name__} at x={a.get_window_extent(renderer).x0:.0f}'
            for a in artists if box.overlaps(a.get_window_extent(renderer))]


def _hline_at(ax: Any, y: float) -> bool:
    return any(isinstance(ln, Line2D) and np.allclose(ln.get_ydata(), y, rtol=1e-12)
               for ln in ax.get_lines())


def test_session_plot_has_its_own_title_and_the_verdicts_d_m(
        tmp_path: Path, figures: list[Figure]) -> None:
    session = _session(3, BEFORE)
    acc = [r for r in session.results if r.accepted and len(r.points) > 1]
    dm = np.array([r.mahalanobis for r in acc])
    err = np.array([np.linalg.norm(r.error) * 1e6 for r in acc])
    # the chosen data separate the two quantities: the ranks of |e| and d_M differ, one
    # target is outside the 95 % region, one inside
    assert list(np.argsort(dm)) != list(np.argsort(err))
    assert (dm > K95_3D).any() and (dm <= K95_3D).any()

    out = plot_session(session, tmp_path / 'a' / 'verification.png',
                       title='verification session, calibrated parameters')
    plot_session(session, tmp_path / 'session.png', title='scripted session, nominal parameters')
    assert out.is_file() and (tmp_path / 'session.png').is_file()
    verification, scripted = figures
    assert verification._suptitle.get_text() == (
        'verification session, calibrated parameters (seed 3, 1000 Hz)')
    assert scripted._suptitle.get_text() == 'scripted session, nominal parameters (seed 3, 1000 Hz)'

    ax = verification.axes[1]
    bars = _bars(ax)
    # one bar per accepted target with samples, its height the verdict's d_M (not |e|,
    # not the principal sigma), red where d_M is over k_p
    assert len(bars) == len(acc)
    np.testing.assert_allclose([b.get_height() for b in bars], dm, rtol=1e-12)
    reds = [tuple(b.get_facecolor()[:3]) == matplotlib.colors.to_rgb('tab:red') for b in bars]
    assert reds == list(dm > K95_3D)
    assert [t.get_text() for t in ax.get_xticklabels()] == [r.target.name for r in acc]
    assert _hline_at(ax, K95_3D), 'no line at the 95 % bound k_p'
    assert 'd_M' in ax.get_ylabel() and 'd_M' in ax.get_title()
    assert ax.get_yscale() == 'linear'
    # the labels: |e| / principal sigma in um, over each bar
    notes = [a for a in ax.texts if isinstance(a, Annotation)]
    assert [a.get_text() for a in notes] == [
        f'{e:.2f} / {r.principal_sigma * 1e6:.2f}' for e, r in zip(err, acc, strict=True)]
    # every bar inside the plot, and the legend over none of them nor their labels
    assert ax.get_ylim()[0] <= 0 and ax.get_ylim()[1] >= max(dm.max(), K95_3D)
    assert not _legend_clear_of(ax, bars + notes)


def test_session_plot_legend_clear_when_the_last_bars_are_the_tallest(
        tmp_path: Path, figures: list[Figure]) -> None:
    """The issue's case: twelve targets, the tallest bars at the right end, where a
    default legend sits."""
    rng = np.random.default_rng(11)
    cfg = load_config(None)
    results = [_measured(f't{i:02d}', (0.004 * i - 0.02, 0.0, 0.4), (0.1 * (i + 1) ** 1.5, 0, 0),
                         (1.0, 1.0, 1.0), rng) for i in range(12)]
    session = SessionResult(results, cfg, cfg.geometry, 5, 1000.0, 1.0, 1000, {}, False)
    plot_session(session, tmp_path / 's.png', title='t')
    ax = figures[0].axes[1]
    bars = _bars(ax)
    assert not _legend_clear_of(ax, bars + list(ax.texts))
    heights = [b.get_height() for b in bars]
    assert heights == sorted(heights) and heights[-1] > K95_3D


def test_before_after_figure_shows_both_sessions_per_target(
        tmp_path: Path, figures: list[Figure]) -> None:
    from cmm_ros.cli.demo import plot_before_after
    # the case for the legend: the tallest bars at the right end
    rising = {k: (0.5 * (i + 1), 0.2, -0.1) for i, k in enumerate(BEFORE)}
    before = _session(1, rising, refused=('corner',), isotropic=True)
    after = _session(2, AFTER, isotropic=True)
    plot_before_after(before, after, tmp_path / 'before_after.png')
    assert (tmp_path / 'before_after.png').is_file()
    (fig,) = figures
    assert 'before' in fig._suptitle.get_text() and 'after' in fig._suptitle.get_text()
    # the targets measured in both sessions (the one-point target too), not the corner
    # refused before calibration
    pairs = [(b, a) for b, a in zip(before.results, after.results, strict=True)
             if b.accepted and a.accepted and len(b.points) and len(a.points)]
    names = [b.target.name for b, _ in pairs]
    assert 'corner' not in names and len(names) == 7
    err_ax, dm_ax = fig.axes
    for ax, value in ((err_ax, lambda r: np.linalg.norm(r.error) * 1e6),
                      (dm_ax, lambda r: r.mahalanobis)):
        assert [t.get_text() for t in ax.get_xticklabels()] == names
        b_bars, a_bars = (list(c.patches) for c in ax.containers)
        np.testing.assert_allclose([p.get_height() for p in b_bars],
                                   [value(b) for b, _ in pairs], rtol=1e-12)
        np.testing.assert_allclose([p.get_height() for p in a_bars],
                                   [value(a) for _, a in pairs], rtol=1e-12)
        # before and after side by side at each target, not on top of each other
        assert all(pb.get_x() + pb.get_width() <= pa.get_x() + 1e-12
                   for pb, pa in zip(b_bars, a_bars, strict=True))
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert {'before (nominal)', 'after (calibrated)'} <= set(labels)
        assert ax.get_ylim()[1] >= max(p.get_height() for p in b_bars + a_bars)
        assert not _legend_clear_of(ax, b_bars + a_bars)
    assert 'um' in err_ax.get_ylabel() and 'd_M' in dm_ax.get_ylabel()
    assert _hline_at(dm_ax, K95_3D) and dm_ax.get_ylim()[1] >= K95_3D


@pytest.fixture(scope='module')
def calibration_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from cmm_ros.benchmarks.scale import write_calibration_bag
    d = tmp_path_factory.mktemp('calbag')
    return write_calibration_bag(d / 'cal.mcap', DEFAULT_ARTIFACT, seed=0, move=5, dwell=20)


@pytest.mark.slow
def test_demo_calibration_step_writes_the_residuals_figure(
        tmp_path: Path, figures: list[Figure], monkeypatch: pytest.MonkeyPatch,
        calibration_bag: tuple[Path, Path]) -> None:
    """`cmm demo` step 3 writes calibration.png beside calibrated.yaml: the Jacobian's
    singular values and every reading residual of the fit it made."""
    from cmm_ros.cli import demo
    from cmm_ros.core.calibration import fit
    from cmm_ros.core.calibration.artifact import load_artifact, load_plan
    from cmm_ros.core.calibration.probing_data import virtual_machine
    bag, plan_file = calibration_bag
    results: list[Any] = []
    identify = fit.identify

    def spy(*a: Any, **k: Any) -> Any:
        results.append(identify(*a, **k))
        return results[-1]

    monkeypatch.setattr(fit, 'identify', spy)
    cfg = load_config(None)
    true = virtual_machine(cfg.geometry, cfg.tolerances, 0)
    cal_file = tmp_path / 'calibrated.yaml'
    demo._calibrate(bag, load_plan(plan_file), load_artifact(DEFAULT_ARTIFACT), cfg, true, 0,
                    cal_file, lambda s: None)
    assert cal_file.is_file()
    assert (tmp_path / 'calibration.png').is_file(), 'the demo wrote no calibration figure'
    assert {'calibration.png', 'before_after.png'} <= set(demo.OUTPUTS)
    (res,) = results
    (fig,) = figures
    sv_ax, res_ax = fig.axes
    lines = sv_ax.get_lines()
    np.testing.assert_allclose(lines[0].get_ydata(), res.svd_full['singular_values'],
                               rtol=1e-12)
    np.testing.assert_allclose(lines[1].get_ydata(), res.svd_datum['singular_values'],
                               rtol=1e-12)
    assert sv_ax.get_yscale() == 'log'
    # the histogram holds every reading residual, in nm, over their whole range
    heights = [p.get_height() for p in res_ax.patches]
    assert sum(heights) == res.residuals.size
    r_nm = res.residuals.reshape(-1) * 1e9
    left = min(p.get_x() for p in res_ax.patches)
    right = max(p.get_x() + p.get_width() for p in res_ax.patches)
    assert left <= r_nm.min() + 1e-9 and right >= r_nm.max() - 1e-9
    assert 'nm' in res_ax.get_xlabel()
    assert f'RMS {res.residual_rms * 1e9:.1f} nm' in res_ax.get_title()
    assert f'pred. {res.predicted_residual_rms * 1e9:.1f}' in res_ax.get_title()
