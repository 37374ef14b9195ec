"""Offline reprocessing: probe points and covariances recomputed from recorded legs.

Pure numpy (no ROS graph): the recorded ``joint_states`` leg readings go through the
same :class:`~cmm_ros.core.model.errormodel.KinematicsModel` the kinematics node uses, from
the same factory (:func:`~cmm_ros.core.model.kinematics_model.published_model`: its geometry,
parameter covariance plus reading noise, and range margin, the last two as the session
recorded them: a sample the node refuses is refused here with the same status), then
the result is compared, sample by sample (matched on the header stamp), with the
recorded ``probe/point``. With the recording's own configuration the difference is
zero up to floating-point rounding; with another configuration (e.g. a calibrated
geometry) it is the effect of the geometry change, and :func:`explain` predicts it to
first order as ``J(p) (theta_new - theta_recorded)`` with the 15-parameter Jacobian.

:func:`reprocess_bag` streams: it reads the bag once, chunk by chunk
(:func:`cmm_ros.bag.stream.iter_batches`, :data:`cmm_ros.bag.stream.BATCH` messages per
topic at a time), recomputes and compares each batch, pairs recorded and recomputed
samples by stamp with a bounded backlog (:class:`cmm_ros.bag.stream.StampMatcher`) and
writes ``out`` as it goes. With ``keep_arrays=False`` (``cmm reprocess``) memory is
bounded by those constants whatever the bag size (:data:`MEMORY_BOUND_TEXT`); with
``keep_arrays=True`` (the default, for callers that want the arrays) the recomputed
samples and the per-sample differences are kept as well.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.arrays import BoolArray, FloatArray, Int64Array, IntArray
from ..core.model.config import CmmConfig, ConfigError, config_from_parameters
from ..core.model.errormodel import DEFAULT_RANGE_MARGIN, jacobian
from ..core.model.geometry import Geometry
from ..core.model.kinematics_model import KinematicsModel, published_model, recorded_model
from ..core.model.layout import PARAMETER_NAMES
from .outputs import CsvSink, McapSink, write_csv, write_mcap

__all__ = ['Reprocessed', 'Difference', 'recompute', 'compare_points', 'explain',
           'recorded_config', 'reprocess_bag', 'write_csv', 'write_mcap', 'ReprocessReport',
           'CsvSink', 'McapSink', 'MEMORY_BOUND_TEXT']

#: What bounds the memory of a streaming :func:`reprocess_bag` (``keep_arrays=False``).
MEMORY_BOUND_TEXT = ('one decoded batch of 20 000 messages per topic, the chunks overlapping '
                     'in log time (256 KiB each as the recorder writes them), at most '
                     '200 000 samples waiting per side of each stamp pairing, the output '
                     "writer's open chunk: under 300 MB peak RSS with the Python runtime "
                     '(155-246 MB measured from 1e4 to 6.2e6 samples), whatever the bag size')



@dataclass
class Reprocessed:
    """Recomputed outputs.

    Attributes
    ----------
    stamp_ns : (N,) int64   sample stamps, ns
    legs : (N, 3) float, m
    point : (N, 3) float, m   NaN where ``valid`` is False
    covariance : (N, 3, 3) float, m^2   NaN where not valid
    valid : (N,) bool   ``status == 0``: the samples the kinematics node publishes
    status : (N,) int8   :data:`~cmm_ros.core.model.errormodel.STATUS_NAMES` index per sample
        (non_finite, out_of_range, inconsistent, singular: the node's refusal reasons)
    """

    stamp_ns: Int64Array
    legs: FloatArray
    point: FloatArray
    covariance: FloatArray
    valid: BoolArray
    status: NDArray[np.int8]


def recompute(stamp_ns: Any, legs: Any, config: CmmConfig, noise_sigma: float = 0.0,
              range_margin: float = DEFAULT_RANGE_MARGIN) -> Reprocessed:
    """Probe points and position covariances for recorded leg readings.

    The kinematics node's own path (:meth:`KinematicsModel.solve`), so offline equals
    online by construction, range checks included.

    Parameters
    ----------
    stamp_ns : (N,) int array, ns
    legs : (N, 3) float array, m
        Interferometer readings; samples the node would refuse (non-finite, a
        physical leg outside [l_min - range_margin, l_max + range_margin], no real
        solution, singular) are marked invalid with their status (not an error: a
        recording may hold beam interruptions).
    config : CmmConfig
    noise_sigma : float, m
        The kinematics node's ``noise_sigma``: its random part is added as the node
        does (0 = the systematic part only, what nodes before it published).
    range_margin : float, m
        The kinematics node's ``range_margin``.
    """
    model = published_model(config, noise_sigma=noise_sigma, range_margin=range_margin)
    return _recompute_with(model, stamp_ns, legs)


def _recompute_with(model: KinematicsModel, stamp_ns: Any, legs: Any) -> Reprocessed:
    legs = np.asarray(legs, dtype=float).reshape(-1, 3)
    stamps = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
    if stamps.shape[0] != legs.shape[0]:
        raise ValueError(f'{stamps.shape[0]} stamps for {legs.shape[0]} leg samples')
    point, cov, status = model.solve(legs)
    return Reprocessed(stamps, legs, point, cov, status == 0, status)


@dataclass
class Difference:
    """Recomputed minus recorded probe points, over samples matched by stamp (SI, m).

    ``max_m`` / ``rms_m`` are of the 3-D distance; ``mean_xyz_m`` the mean vector.
    """

    n_matched: int
    n_recomputed_only: int
    n_recorded_only: int
    max_m: float
    rms_m: float
    mean_xyz_m: FloatArray
    max_abs_xyz_m: FloatArray
    delta: FloatArray = field(repr=False)
    index_recomputed: IntArray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {'n_matched': self.n_matched, 'n_recomputed_only': self.n_recomputed_only,
                'n_recorded_only': self.n_recorded_only, 'max_m': self.max_m,
                'rms_m': self.rms_m, 'mean_xyz_m': self.mean_xyz_m.tolist(),
                'max_abs_xyz_m': self.max_abs_xyz_m.tolist()}


def compare_points(result: Reprocessed, recorded_stamp_ns: Any, recorded_point: Any
                   ) -> Difference:
    """Match recomputed and recorded points on their stamps and measure the difference."""
    rs = np.asarray(recorded_stamp_ns, dtype=np.int64)
    rp = np.asarray(recorded_point, dtype=float).reshape(-1, 3)
    keep = result.valid
    cs = result.stamp_ns[keep]
    common, ia, ib = np.intersect1d(cs, rs, assume_unique=False, return_indices=True)
    ia_full = np.flatnonzero(keep)[ia]
    delta = result.point[ia_full] - rp[ib]
    dist = np.linalg.norm(delta, axis=1)
    n = common.size
    return Difference(
        n_matched=int(n), n_recomputed_only=int(cs.size - n), n_recorded_only=int(rs.size - n),
        max_m=float(dist.max()) if n else 0.0,
        rms_m=float(np.sqrt(np.mean(dist ** 2))) if n else 0.0,
        mean_xyz_m=delta.mean(axis=0) if n else np.zeros(3),
        max_abs_xyz_m=np.abs(delta).max(axis=0) if n else np.zeros(3),
        delta=delta, index_recomputed=ia_full)


def _theta(g: Geometry) -> FloatArray:
    """15 canonical parameters with the leg offsets in the l slots."""
    return np.concatenate([g.leg_offset, g.platform_radius, g.frame_radius,
                           g.platform_angle, g.frame_angle])


def explain(points: Any, recorded: CmmConfig, other: CmmConfig,
            observed_delta: Any | None = None) -> dict[str, Any]:
    """First-order explanation of a difference caused by a geometry change.

    Parameters
    ----------
    points : (N, 3) float, m
        Probe points computed with ``recorded``.
    recorded, other : CmmConfig
    observed_delta : (N, 3) float, m, optional
        Recomputed minus recorded points, to report the residual of the prediction.

    Returns
    -------
    dict
        ``changed_parameters`` (name -> delta, SI), ``predicted_max_m``,
        ``predicted_rms_m`` and, with ``observed_delta``, ``residual_max_m`` (what the
        linear model does not explain) and ``explained_fraction`` (1 - rms residual /
        rms observed).
    """
    acc = _Explainer(recorded, other)
    acc.add(points, observed_delta)
    return acc.result()


class _Explainer:
    """:func:`explain` accumulated over batches of points (same figures, any length)."""

    def __init__(self, recorded: CmmConfig, other: CmmConfig) -> None:
        self.recorded = recorded
        self.d = _theta(other.geometry) - _theta(recorded.geometry)
        self.changed: dict[str, float] = {
            PARAMETER_NAMES[i] if i >= 3 else f'leg_offset{i + 1}': float(self.d[i])
            for i in np.flatnonzero(self.d != 0.0)}
        for key in ('l_min', 'l_max'):
            if getattr(other.geometry, key) != getattr(recorded.geometry, key):
                self.changed[key] = getattr(other.geometry, key) - getattr(recorded.geometry,
                                                                           key)
        self.n = 0
        self.observed = False
        self.pmax = self.psum2 = self.rmax = self.rsum2 = self.osum2 = 0.0

    def add(self, points: Any, observed_delta: Any | None = None) -> None:
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if pts.shape[0] == 0:
            return
        pred = np.zeros_like(pts)
        for s in range(0, pts.shape[0], 20000):
            pred[s:s + 20000] = jacobian(pts[s:s + 20000], self.recorded.geometry) @ self.d
        pdist = np.linalg.norm(pred, axis=1)
        self.n += pts.shape[0]
        self.pmax = max(self.pmax, float(pdist.max()))
        self.psum2 += float(np.sum(pdist ** 2))
        if observed_delta is not None:
            self.observed = True
            obs = np.asarray(observed_delta, dtype=float).reshape(-1, 3)
            res = np.linalg.norm(obs - pred, axis=1)
            self.rmax = max(self.rmax, float(res.max()))
            self.rsum2 += float(np.sum(res ** 2))
            self.osum2 += float(np.sum(obs ** 2))

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {'changed_parameters': dict(self.changed)}
        if self.n == 0:
            return out
        out['predicted_max_m'] = self.pmax
        out['predicted_rms_m'] = float(np.sqrt(self.psum2 / self.n))
        if self.observed:
            odist = float(np.sqrt(self.osum2 / self.n))
            out['residual_max_m'] = self.rmax
            out['residual_rms_m'] = float(np.sqrt(self.rsum2 / self.n))
            out['explained_fraction'] = (float(1.0 - out['residual_rms_m'] / odist)
                                         if odist > 0 else 1.0)
        return out


def recorded_config(session_config: dict[str, Any] | None) -> CmmConfig:
    """The configuration a session was recorded with.

    Read from the flat ROS parameters (``CmmConfig.to_parameters()``) stored under
    ``parameters`` (:func:`cmm_ros.bag.writer.make_session_config`) or ``nominal``
    (``cmm session``).

    Raises
    ------
    ConfigError
        When the bag holds no session configuration with such parameters.
    """
    for key in ('parameters', 'nominal'):
        params = (session_config or {}).get(key)
        if isinstance(params, dict) and any(str(k).startswith('geometry.') or k == 'preset'
                                            for k in params):
            return config_from_parameters(params, name='recorded')
    raise ConfigError('the bag holds no cmm_ros.session configuration with flat '
                      "'parameters' or 'nominal' parameters; give the configuration "
                      'explicitly (--config FILE)')


@dataclass
class ReprocessReport:
    """Result of :func:`reprocess_bag`.

    ``result`` (all recomputed samples) and ``difference.delta`` /
    ``difference.index_recomputed`` are filled with ``keep_arrays=True`` only (else
    None and empty); the counts and figures always.
    """

    path: Path
    config: CmmConfig
    config_source: str
    result: Reprocessed | None
    difference: Difference | None
    explanation: dict[str, Any] | None
    covariance_max_rel: float | None
    skipped: list[str] = field(default_factory=list)
    n_samples: int = 0
    n_valid: int = 0
    n_messages: int = 0
    elapsed_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {'bag': str(self.path), 'config': self.config_source,
                'skipped_chunks': list(self.skipped),
                'n_samples': self.n_samples,
                'n_valid': self.n_valid,
                'difference': self.difference.to_dict() if self.difference else None,
                'explanation': self.explanation,
                'covariance_max_rel_diff': self.covariance_max_rel,
                'n_messages': self.n_messages, 'elapsed_s': self.elapsed_s}


class _DiffAcc:
    """:class:`Difference` accumulated over batches of paired samples."""

    def __init__(self, keep: bool) -> None:
        self.keep = keep
        self.n = 0
        self.dmax = self.dsum2 = 0.0
        self.dsum = np.zeros(3)
        self.amax = np.zeros(3)
        self.parts: list[tuple[Int64Array, IntArray, FloatArray]] = []

    def add(self, stamps: Int64Array, index: IntArray, delta: FloatArray) -> None:
        if delta.shape[0] == 0:
            return
        dist = np.linalg.norm(delta, axis=1)
        self.n += delta.shape[0]
        self.dmax = max(self.dmax, float(dist.max()))
        self.dsum2 += float(np.sum(dist ** 2))
        self.dsum += delta.sum(axis=0)
        self.amax = np.maximum(self.amax, np.abs(delta).max(axis=0))
        if self.keep:
            self.parts.append((stamps, index, delta))

    def result(self, only_recomputed: int, only_recorded: int) -> Difference:
        n = self.n
        if self.parts:
            st = np.concatenate([p[0] for p in self.parts])
            order = np.argsort(st, kind='stable')       # as intersect1d: by stamp
            delta = np.concatenate([p[2] for p in self.parts])[order]
            index = np.concatenate([p[1] for p in self.parts])[order]
        else:
            delta, index = np.zeros((0, 3)), np.zeros(0, dtype=np.intp)
        return Difference(
            n_matched=n, n_recomputed_only=only_recomputed, n_recorded_only=only_recorded,
            max_m=self.dmax if n else 0.0,
            rms_m=float(np.sqrt(self.dsum2 / n)) if n else 0.0,
            mean_xyz_m=self.dsum / n if n else np.zeros(3),
            max_abs_xyz_m=self.amax if n else np.zeros(3),
            delta=delta, index_recomputed=index)


def reprocess_bag(path: str | os.PathLike[str], config: CmmConfig | None = None, *,
                  joint_topic: str = '/joint_states', point_topic: str = '/probe/point',
                  pose_topic: str = '/probe/pose', recover: bool = False,
                  config_source: str | None = None, limits: Any = None,
                  keep_arrays: bool = True, out: str | os.PathLike[str] | None = None,
                  batch: int | None = None,
                  on_progress: Callable[[int, int], Any] | None = None) -> ReprocessReport:
    """Recompute a bag's probe outputs and compare them with the recorded ones.

    One pass over the file, batch by batch (module docstring); the figures are those
    of the whole bag.

    Parameters
    ----------
    config : CmmConfig, optional
        Default: the configuration embedded in the bag.
    recover : bool
        Read a truncated bag and skip bad chunks (listed in ``ReprocessReport.skipped``).
    limits : cmm_ros.bag.reader.Limits, optional
        Chunk and message size caps.
    keep_arrays : bool
        Keep every recomputed sample (``ReprocessReport.result``) and the per-sample
        differences (``Difference.delta``); False: bounded memory, figures only.
    out : path, optional
        Write the recomputed outputs as they are computed: ``.csv``
        (:class:`CsvSink`) or ``.mcap`` (:class:`McapSink`, the bag's session
        configuration plus ``reprocessed: {from, parameters}``). Never overwrites; a
        partial file is removed when reading fails.
    batch : int, optional
        Messages decoded at a time per topic (default
        :data:`cmm_ros.bag.stream.BATCH`).
    on_progress : callable, optional
        ``on_progress(messages_read, messages_total)`` after each batch.

    Raises
    ------
    cmm_ros.bag.trust.UntrustedBag
        A topic read whose encoding or schema is not the installed definition.
    """
    import time

    from .info import bag_info
    from .reader import DEFAULT_LIMITS
    from .stream import BATCH, iter_batches
    from .trust import check_topic

    t_start = time.perf_counter()
    limits = DEFAULT_LIMITS if limits is None else limits
    skipped: list[str] = []
    info = bag_info(path, recover=recover, limits=limits)
    for t in (joint_topic, point_topic, pose_topic):
        if t in info.topics:
            check_topic(info.topics[t])
    cfg, rec_cfg = _configs(info.session_config, config)
    source = config_source or ('recorded (embedded in the bag)' if config is None else 'given')
    if joint_topic not in info.topics:
        raise ValueError(f'{path} has no {joint_topic} topic (topics: {sorted(info.topics)})')
    topics = {t: kind for t, kind in ((joint_topic, 'joint_states'), (point_topic, 'point'),
                                      (pose_topic, 'pose')) if t in info.topics}
    # the node's model: its reading noise and range margin as the session recorded them
    # (older bags: none)
    model = recorded_model(cfg, (info.session_config or {}).get('kinematics'))
    sink = _open_sink(out, path, info.session_config, cfg)
    pairing = _Pairing(model, rec_cfg, cfg, point_topic in topics, pose_topic in topics,
                       keep_arrays, sink)
    pairing.total, pairing.on_progress = sum(info.topics[t].count for t in topics), on_progress
    with sink if sink is not None else contextlib.nullcontext():
        for topic, b in iter_batches(path, topics, batch=batch or BATCH, recover=recover,
                                     limits=limits, skipped=skipped, on_messages=pairing.progress):
            if topic == joint_topic:
                pairing.recomputed(b.stamp_ns, b.position)  # type: ignore[union-attr]
            elif topic == point_topic:
                pairing.recorded_points(b.stamp_ns, b.point)  # type: ignore[union-attr]
            else:
                pairing.recorded_poses(b.stamp_ns, b.covariance[:, :3, :3])  # type: ignore
        pairing.finish()
    difference, explanation, result = pairing.result()
    return ReprocessReport(Path(path), cfg, source, result, difference, explanation,
                           pairing.cov_rel, list(dict.fromkeys(skipped)), pairing.n_samples,
                           pairing.n_valid, pairing.done, time.perf_counter() - t_start)


def _configs(session_config: dict[str, Any] | None, config: CmmConfig | None
             ) -> tuple[CmmConfig, CmmConfig | None]:
    """(the configuration to recompute with, the recorded one or None): ``config`` if
    given, else the recorded one (:func:`recorded_config`, whose ConfigError says why
    there is none)."""
    try:
        recorded = recorded_config(session_config)
    except ConfigError:
        if config is None:
            raise
        return config, None
    return (config if config is not None else recorded), recorded


def _open_sink(out: str | os.PathLike[str] | None, path: str | os.PathLike[str],
               session_config: dict[str, Any] | None, cfg: CmmConfig
               ) -> CsvSink | McapSink | None:
    """The output of :func:`reprocess_bag` (``.csv`` or ``.mcap``), or None."""
    if out is None:
        return None
    if Path(out).suffix == '.csv':
        return CsvSink(out)
    session = dict(session_config or {})
    session['reprocessed'] = {'from': str(path), 'parameters': cfg.to_parameters()}
    return McapSink(out, session_config=session)


class _Pairing:
    """:func:`reprocess_bag`'s state: recomputed batches paired by stamp with the recorded
    points and poses, the differences accumulated, the output written.

    The sink (if any) is the caller's to close (its own context: removed on error).
    """

    def __init__(self, model: KinematicsModel, rec_cfg: CmmConfig | None, cfg: CmmConfig,
                 has_points: bool, has_poses: bool, keep_arrays: bool,
                 sink: CsvSink | McapSink | None) -> None:
        from .stream import StampMatcher
        self.model, self.has_points, self.has_poses = model, has_points, has_poses
        self.keep, self.sink = keep_arrays, sink
        self.points = StampMatcher()   # a: recomputed (valid), b: recorded points
        self.poses = StampMatcher()    # a: recomputed (valid), b: recorded poses
        self.diff = _DiffAcc(keep_arrays)
        self.expl = _Explainer(rec_cfg, cfg) if rec_cfg is not None else None
        self.cov_rel: float | None = None
        self.kept: list[Reprocessed] = []
        self.n_samples = self.n_valid = 0
        self.done = self.total = 0   # messages read, in the topics read
        self.on_progress: Callable[[int, int], Any] | None = None

    def progress(self, n: int) -> None:
        """``n`` more messages read: ``on_progress(done, total)``."""
        self.done += n
        if self.on_progress is not None:
            self.on_progress(self.done, self.total)

    def finish(self) -> None:
        """The last pairings, once every batch is in."""
        self.points.finish()
        self.poses.finish()

    def recomputed(self, stamp_ns: Any, legs: Any) -> None:
        r = _recompute_with(self.model, stamp_ns, legs)
        v = np.flatnonzero(r.valid)
        if self.has_points:
            self._pair_points(*self.points.add('a', r.stamp_ns[v], index=v + self.n_samples,
                                               point=r.point[v]))
        if self.has_poses:
            self._pair_poses(*self.poses.add('a', r.stamp_ns[v], cov=r.covariance[v]))
        self.n_samples += r.stamp_ns.size
        self.n_valid += v.size
        if self.sink is not None:
            self.sink.write(r)
        if self.keep:
            self.kept.append(r)

    def recorded_points(self, stamp_ns: Any, point: Any) -> None:
        self._pair_points(*self.points.add('b', stamp_ns, point=point))

    def recorded_poses(self, stamp_ns: Any, cov: Any) -> None:
        self._pair_poses(*self.poses.add('b', stamp_ns, cov=cov))

    def _pair_points(self, pa: dict[str, Any], pb: dict[str, Any]) -> None:
        if not pa:
            return
        delta = pa['point'] - pb['point']
        self.diff.add(pa['stamp'], pa['index'], delta)
        if self.expl is not None:
            self.expl.add(pb['point'], delta)

    def _pair_poses(self, pa: dict[str, Any], pb: dict[str, Any]) -> None:
        if not pa or pa['stamp'].size == 0:
            return
        mine, theirs = pa['cov'], pb['cov']
        scale = np.abs(theirs).max(axis=(1, 2))
        rel = float((np.abs(mine - theirs).max(axis=(1, 2))
                     / np.where(scale > 0, scale, 1.0)).max())
        self.cov_rel = rel if self.cov_rel is None else max(self.cov_rel, rel)

    def result(self) -> tuple[Difference | None, dict[str, Any] | None, Reprocessed | None]:
        """(difference, explanation, all recomputed samples or None)."""
        difference = (self.diff.result(self.points.only_a, self.points.only_b)
                      if self.has_points else None)
        explanation = (self.expl.result() if self.expl is not None and difference is not None
                       and difference.n_matched else None)
        if not self.keep:
            return difference, explanation, None
        if not self.kept:
            return difference, explanation, _recompute_with(self.model, np.zeros(0, np.int64),
                                                            np.zeros((0, 3)))
        fields = ('stamp_ns', 'legs', 'point', 'covariance', 'valid', 'status')
        return difference, explanation, Reprocessed(
            *(np.concatenate([getattr(r, f) for r in self.kept]) for f in fields))
