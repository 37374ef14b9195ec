"""Results of a session and their report: the table, its interpretation, the plot."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.arrays import FloatArray
from ..core.model.config import CmmConfig
from ..core.model.errormodel import K95_3D
from ..core.model.geometry import Geometry
from .plan import Target

__all__ = ['TargetResult', 'SessionResult', 'summary_text', 'plot_session',
           'RESULTS_METADATA_NAME', 'results_record', 'parse_results_record', 'yaml_record',
           'load_yaml_record']

#: The MCAP metadata record of a recorded session's per-target outcomes.
RESULTS_METADATA_NAME = 'cmm_ros.session_results'
RESULTS_FORMAT = 'cmm_ros.session_results/1'



@dataclass
class TargetResult:
    """Outcome of one target.

    Attributes
    ----------
    status : str
        ``'accepted'`` (measured), a guard reason, ``'no_verdict'``, ``'accepted_late'``
        (accepted after the driver had given up on it: never measured), ``'not_arrived'``
        or ``'skipped'``.
    guard : dict
        The guard's numbers (from ``target/rejected``; empty when accepted).
    points : (M, 3) float array, m
        Measured probe points during the dwell.
    covariance : (3, 3) float array, m^2
        Mean predicted covariance over the dwell (NaN without samples).
    window_ns : (int, int) or None
        The dwell window on the sample clock, [first, last] ns (header stamps of
        ``joint_states`` and of the probe outputs); None when the target was not measured.
    verdict : str or None
        The guard's verdict on this target (``'accepted'`` or its reason), matched to the
        request by its stamp; None when none came.
    stamp_ns : int or None
        Stamp of the request that verdict answers, ns.
    requests : int
        Requests sent for this target (more than one after a ``stale`` refusal or an
        unanswered request).
    """

    target: Target
    status: str
    guard: dict[str, float] = field(default_factory=dict)
    points: FloatArray = field(default_factory=lambda: np.empty((0, 3)))
    covariance: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))
    move_time: float = math.nan
    window_ns: tuple[int, int] | None = None
    verdict: str | None = None
    stamp_ns: int | None = None
    requests: int = 0

    @property
    def accepted(self) -> bool:
        return self.status == 'accepted'

    @property
    def mean(self) -> FloatArray:
        """(3,) mean measured point, m (NaN without samples)."""
        return self.points.mean(axis=0) if len(self.points) else np.full(3, np.nan)

    @property
    def error(self) -> FloatArray:
        """(3,) mean measured minus target, m."""
        return self.mean - np.asarray(self.target.point)

    @property
    def scatter(self) -> FloatArray:
        """(3,) observed standard deviation of the measured points, m."""
        return self.points.std(axis=0, ddof=1) if len(self.points) > 1 else np.full(3, np.nan)

    @property
    def predicted_sigma(self) -> FloatArray:
        """(3,) predicted sigma_x, sigma_y, sigma_z, m."""
        return np.sqrt(np.diag(self.covariance))

    @property
    def principal_sigma(self) -> float:
        """Largest principal predicted sigma, m."""
        if not np.isfinite(self.covariance).all():
            return math.nan
        return float(np.sqrt(max(np.linalg.eigvalsh(self.covariance)[-1], 0.0)))

    @property
    def mahalanobis(self) -> float:
        """sqrt(e^T C^-1 e) of the error of the mean against the published covariance C."""
        if not (len(self.points) and np.isfinite(self.covariance).all()):
            return math.nan
        e = self.error
        try:
            return float(np.sqrt(e @ np.linalg.solve(self.covariance, e)))
        except np.linalg.LinAlgError:
            return math.nan

    @property
    def inside95(self) -> bool:
        """The error lies inside the published 95 % ellipsoid (Mahalanobis <= k_p = 2.7955)."""
        return bool(self.mahalanobis <= K95_3D)

    @property
    def as_expected(self) -> bool:
        return self.target.expect is None or self.target.expect == self.status


@dataclass
class SessionResult:
    """Everything a summary, a plot or a test needs from a session."""

    results: list[TargetResult]
    config: CmmConfig
    true_geometry: Geometry
    seed: int
    rate_hz: float
    wall_time: float
    samples: int
    refused_samples: dict[str, int]
    timed_out: bool
    recorded: Path | None = None
    #: The driver's state transitions, in order: (target index, state name), see
    #: :class:`cmm_ros.session.driver.TargetState`.
    history: list[tuple[int, str]] = field(default_factory=list)
    #: One line: how long the session waited for verdicts, moves and windows, and why.
    waits: str = ''
    #: Verdict matching: ``requests`` sent, verdicts with an ``unknown`` stamp (another
    #: requester's), ``duplicates``, ``late`` (after the driver gave up on the target)
    #: and ``late_filed`` (targets whose late verdict replaced ``no_verdict``).
    verdict_counts: dict[str, int] = field(default_factory=dict)


def yaml_record(fmt: str, doc: Any) -> dict[str, str]:
    """A metadata record (MCAP metadata is str -> str): its ``format`` and ``doc`` as YAML."""
    import yaml
    return {'format': fmt, 'yaml': yaml.safe_dump(doc, sort_keys=False)}


def load_yaml_record(record: Mapping[str, str], name: str, fmt: str) -> Any:
    """The document of a :func:`yaml_record` of format ``fmt``.

    Raises
    ------
    ValueError
        Another format, or not YAML; the message starts with the record's ``name``.
    """
    import yaml
    if record.get('format') != fmt:
        raise ValueError(f'{name}: format {record.get("format")!r}, expected {fmt!r}')
    try:
        return yaml.safe_load(record.get('yaml', ''))
    except yaml.YAMLError as exc:
        raise ValueError(f'{name}: not YAML: {exc}') from exc


def results_record(results: Sequence[TargetResult]) -> dict[str, str]:
    """The :data:`RESULTS_METADATA_NAME` record of a session (MCAP metadata is str -> str).

    One entry per target of the plan, in order: ``name``, ``point`` (m), ``status``
    (:attr:`TargetResult.status`), ``samples`` (probe points in the dwell),
    ``window_ns`` ([first, last] on the sample clock, or null), ``verdict`` (the guard's
    verdict matched to the target's request by its stamp, or null) and ``stamp_ns`` (that
    request's stamp, or null). A bag's consumer (``cmm calibrate``) thus knows which
    accepted targets were measured, and where, instead of guessing it from the readings.
    """
    rows = [{'name': r.target.name, 'point': [float(v) for v in r.target.point],
             'status': r.status, 'samples': int(len(r.points)),
             'window_ns': None if r.window_ns is None else [int(r.window_ns[0]),
                                                            int(r.window_ns[1])],
             'verdict': r.verdict,
             'stamp_ns': None if r.stamp_ns is None else int(r.stamp_ns)}
            for r in results]
    return yaml_record(RESULTS_FORMAT, rows)


def parse_results_record(record: Mapping[str, str]) -> list[dict[str, Any]]:
    """The rows of a :func:`results_record`; ValueError for a record it did not write.

    ``verdict`` and ``stamp_ns`` are None in the rows of records written before they were
    added (same format: the keys are optional).
    """
    rows = load_yaml_record(record, RESULTS_METADATA_NAME, RESULTS_FORMAT)
    if not isinstance(rows, list):
        raise ValueError(f'{RESULTS_METADATA_NAME}: expected a list of targets')
    out = []
    for k, row in enumerate(rows):
        try:
            point = [float(v) for v in row['point']]
            win = row.get('window_ns')
            window = None if win is None else (int(win[0]), int(win[1]))
            if len(point) != 3 or not np.all(np.isfinite(point)) or (
                    window is not None and window[1] < window[0]):
                raise ValueError('bad point or window')
            verdict = row.get('verdict')
            stamp = row.get('stamp_ns')
            out.append({'name': str(row['name']), 'point': point,
                        'status': str(row['status']), 'samples': int(row['samples']),
                        'window_ns': window,
                        'verdict': None if verdict is None else str(verdict),
                        'stamp_ns': None if stamp is None else int(stamp)})
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ValueError(f'{RESULTS_METADATA_NAME}: target {k}: {exc}') from exc
    return out


def summary_text(session: SessionResult) -> str:
    """Human summary: verdicts, measured mean vs target, predicted sigma vs scatter (um)."""
    lines = [f'session: {len(session.results)} targets, seed {session.seed}, '
             f'{session.rate_hz:g} Hz, {session.samples} samples, '
             f'{session.wall_time:.1f} s wall time'
             + (' (time limit reached)' if session.timed_out else '')]
    acc = [r for r in session.results if r.accepted]
    rej = [r for r in session.results if not r.accepted]
    lines.append(f'accepted {len(acc)}, refused {len(rej)}'
                 + (': ' + ', '.join(f'{r.target.name} ({r.status})' for r in rej) if rej
                    else ''))
    head = (f'{"target":<18} {"x":>7} {"y":>7} {"z":>7}  {"verdict":<15}{"n":>5} '
            f'{"ex":>7} {"ey":>7} {"ez":>7} {"|e|":>6}  {"d_M":>5} {"in95":>4}  '
            f'{"sig1":>6} {"a95":>6}  {"obs sx":>6} {"obs sy":>6} {"obs sz":>6}')
    lines += ['', 'positions in mm; e = measured mean - target, um; d_M = Mahalanobis '
              'distance of e against the published covariance (inside the 95 % ellipsoid: '
              f'd_M <= {K95_3D:.4f}); sig1 = largest principal standard deviation, um; '
              'a95 = largest semi-axis of the 95 % ellipsoid, um; obs = observed scatter, um',
              f'published covariance: {session.config.convention_text}',
              head, '-' * len(head)]
    for r in session.results:
        x, y, z = (v * 1e3 for v in r.target.point)
        flag = '' if r.as_expected else f'  (expected {r.target.expect})'
        row = f'{r.target.name[:18]:<18} {x:7.1f} {y:7.1f} {z:7.1f}  {r.status:<15}'
        if r.accepted and len(r.points):
            e = r.error * 1e6
            s = r.principal_sigma * 1e6
            sc = r.scatter * 1e6
            row += (f'{len(r.points):5d} {e[0]:7.3f} {e[1]:7.3f} {e[2]:7.3f} '
                    f'{np.linalg.norm(e):6.3f}  {r.mahalanobis:5.2f} '
                    f'{"yes" if r.inside95 else "NO":>4}  {s:6.3f} {K95_3D * s:6.3f}  '
                    f'{sc[0]:6.4f} {sc[1]:6.4f} {sc[2]:6.4f}')
        elif 'sigma_principal' in r.guard:
            row += f'{"":5} guard: principal sigma {r.guard["sigma_principal"] * 1e6:.3f} um'
        elif 'leg_1' in r.guard:
            legs = [r.guard[f'leg_{i}'] * 1e3 for i in (1, 2, 3)]
            row += (f'{"":5} guard: legs {", ".join(f"{v:.1f}" for v in legs)} mm, range '
                    f'[{r.guard["l_min"] * 1e3:.0f}, {r.guard["l_max"] * 1e3:.0f}] mm')
        elif 'frame_margin' in r.guard:
            row += f'{"":5} guard: {-r.guard["frame_margin"] * 1e3:.1f} mm outside the frame'
        lines.append(row + flag)
    if acc:
        dm = np.array([r.mahalanobis for r in acc if len(r.points)])
        scat = np.array([r.scatter for r in acc if len(r.points) > 1]) * 1e6
        lines += ['', 'interpretation: the error of the mean is the simulated machine\'s '
                  'systematic deviation (one machine, so it is correlated between targets: '
                  'the targets are not independent trials);',
                  f'  Mahalanobis distance d_M: median {np.median(dm):.2f}, max {dm.max():.2f}; '
                  f'{int(np.sum(dm <= K95_3D))} of {dm.size} inside the 95 % ellipsoid. The '
                  'simulator draws each deviation uniformly within +-eps;',
                  f'  the published covariance: {session.config.convention_text} '
                  '(over many machines its 95 % region holds ~96 % of the true errors with the '
                  'rectangular convention, ~52 % with eps = 3 sigma: cmm coverage).',
                  '  The observed scatter is interferometer noise only '
                  f'(median {np.median(scat):.4f} um per axis), far below the predicted sigma.']
    lines.append(f'kinematics refused samples: {session.refused_samples or "none"}')
    vc = session.verdict_counts
    if vc.get('unknown') or vc.get('duplicates') or vc.get('late'):
        lines.append(f'verdicts not used: {vc.get("unknown", 0)} for requests this session did '
                     f'not send, {vc.get("duplicates", 0)} duplicate(s); '
                     f'{vc.get("late", 0)} came after the driver had given up on the target')
    if session.waits:
        lines.append(session.waits)
    bad = [r for r in session.results if not r.as_expected]
    if bad:
        lines.append('UNEXPECTED: ' + ', '.join(f'{r.target.name} -> {r.status} (expected '
                                                f'{r.target.expect})' for r in bad))
    if session.recorded is not None:
        lines.append(f'recorded to {session.recorded}')
    return '\n'.join(lines)


def plot_session(session: SessionResult, path: str | Path, title: str = 'cmm session') -> Path:
    """Top view of the targets with verdicts, and per accepted target what the verdict
    uses: the Mahalanobis distance d_M of the error against the published covariance,
    beside the 95 % bound k_p; plus |error| and the predicted principal sigma (um)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    f = session.config.geometry.frame_joints() * 1e3
    tri = np.vstack([f, f[:1]])
    ax1.plot(tri[:, 0], tri[:, 1], 'k-', lw=1, label='frame triangle')
    ax1.add_patch(plt.Rectangle((-50, -50), 100, 100, fill=False, ls='--', color='grey',
                                label='100 mm envelope'))
    for r in session.results:
        x, y, _ = (v * 1e3 for v in r.target.point)
        if r.accepted:
            ax1.plot(x, y, 'o', color='tab:green', ms=7)
        else:
            ax1.plot(x, y, 'x', color='tab:red', ms=9, mew=2)
            ax1.annotate(r.status, (x, y), textcoords='offset points', xytext=(5, 5),
                         fontsize=8, color='tab:red')
    ax1.plot([], [], 'o', color='tab:green', label='accepted')
    ax1.plot([], [], 'x', color='tab:red', label='refused')
    ax1.set_xlabel('x [mm]')
    ax1.set_ylabel('y [mm]')
    ax1.set_aspect('equal')
    ax1.set_title('targets (top view, cmm_frame)')
    ax1.legend(fontsize=8, loc='lower left')
    acc = [r for r in session.results if r.accepted and len(r.points) > 1]
    if acc:
        idx = np.arange(len(acc))
        dm = [r.mahalanobis for r in acc]
        ax2.bar(idx, dm, 0.6, color=['tab:blue' if d <= K95_3D else 'tab:red' for d in dm],
                label='d_M = sqrt(e^T C^-1 e), e = mean - target')
        ax2.axhline(K95_3D, color='k', lw=1.5, label=f'95 % region: d_M <= {K95_3D:.3f}')
        for i, r in zip(idx, acc, strict=True):
            ax2.annotate(f'{np.linalg.norm(r.error) * 1e6:.2f} / {r.principal_sigma * 1e6:.2f}',
                         (i, dm[i]), textcoords='offset points', xytext=(0, 3), ha='center',
                         fontsize=7)
        ax2.set_xticks(idx, [r.target.name for r in acc], rotation=40, ha='right', fontsize=8)
        ax2.set_ylabel('Mahalanobis distance d_M (labels: |e| / principal sigma, um)')
        ax2.set_ylim(0, max(max(dm), K95_3D) * 1.35)
        ax2.legend(fontsize=8, loc='upper left', framealpha=0.9)
    ax2.set_title('accepted targets: the verdict\'s d_M against the 95 % bound')
    fig.suptitle(f'{title} (seed {session.seed}, {session.rate_hz:g} Hz)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
