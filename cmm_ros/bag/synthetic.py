"""A synthetic session bag without ROS: for tests, docs and trying ``cmm reprocess``.

It holds what a session's stack would publish for a straight scan, computed with the
core only: ``/joint_states`` (leg readings of the given geometry by inverse
kinematics, optionally with noise), ``/probe/point`` and ``/probe/pose`` (through
:func:`cmm_ros.bag.reprocess.recompute`, i.e. the kinematics node's
``KinematicsModel`` with the same geometry: samples the node would refuse are not
written to the probe topics), and
the ``cmm_ros.session`` record. Real session bags come from ``cmm session``
(docs/recording.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..core.model.config import CmmConfig
from ..core.model.kinematics import inverse
from ..wire import cdr
from .reprocess import recompute
from .writer import BagWriter, make_session_config

__all__ = ['scan_points', 'write_synthetic_session']

_QOS = [{'history': 'keep_last', 'depth': 1000, 'reliability': 'reliable',
         'durability': 'volatile'}]


#: The topics of a synthetic session: (name, type).
TOPICS = (('/joint_states', 'sensor_msgs/msg/JointState'),
          ('/probe/point', 'geometry_msgs/msg/PointStamped'),
          ('/probe/pose', 'geometry_msgs/msg/PoseWithCovarianceStamped'))


def scan_points(n: int, *, z: float = 0.40, half_width: float = 0.02) -> np.ndarray:
    """(n, 3) points of a zig-zag line scan in the horizontal plane z (m)."""
    if n < 1:
        raise ValueError(f'n must be >= 1, got {n!r}')
    return _scan_at(np.linspace(0.0, 1.0, n), z, half_width)


def _scan_at(t: np.ndarray, z: float = 0.40, half_width: float = 0.02) -> np.ndarray:
    """(len(t), 3) points of the scan at fractions ``t`` in [0, 1] of its length, m."""
    x = half_width * np.sin(2 * np.pi * 3 * t)
    y = half_width * (2 * t - 1)
    return np.stack([x, y, np.full(t.size, z)], axis=1)


def _fractions(i: np.ndarray, n: int) -> np.ndarray:
    """``numpy.linspace(0, 1, n)[i]`` bit for bit, without the whole (n,) array."""
    if n == 1:
        return np.zeros(i.size)
    t = i * (1.0 / (n - 1))
    t[i == n - 1] = 1.0
    return t


def write_synthetic_session(path: str | os.PathLike[str], config: CmmConfig | None = None, *,
                            n: int = 500, rate_hz: float = 1000.0, seed: int = 0,
                            noise_sigma: float = 0.0, start_ns: int = 1_700_000_000 * 10**9,
                            overwrite: bool = False, latency_ns: int = 200_000,
                            chunk_size: int = 256 * 1024, block: int | None = None) -> Path:
    """Write a bag of ``n`` samples at ``rate_hz``.

    Parameters
    ----------
    block : int, optional
        Samples generated and written at a time (default: all ``n`` at once): the same
        bag in memory bounded by ``block`` whatever ``n`` (``cmm bench --suite scale``).

    Returns
    -------
    Path of the bag. Stamps are ``start_ns + i / rate_hz``; logTime is the stamp plus
    ``latency_ns``.
    """
    if n < 1:
        raise ValueError(f'n must be >= 1, got {n!r}')
    if block is not None and block < 1:
        raise ValueError(f'block must be >= 1, got {block!r}')
    cfg = config if config is not None else CmmConfig()
    rng = np.random.default_rng(seed)
    session: dict[str, Any] = make_session_config(cfg, seed=seed, synthetic=True)
    with BagWriter(path, overwrite=overwrite, session_config=session,
                   chunk_size=chunk_size) as w:
        for topic, type_name in TOPICS:
            w.add_topic(topic, type_name, _QOS)
        step = n if block is None else block
        for s in range(0, n, step):
            i = np.arange(s, min(s + step, n))
            legs = (inverse(_scan_at(_fractions(i, n)), cfg.geometry)
                    + rng.standard_normal((i.size, 3)) * noise_sigma)
            stamps = start_ns + np.round(i * 1e9 / rate_hz).astype(np.int64)
            _write_samples(w, stamps, legs, cfg, latency_ns)
        return w.path


def _write_samples(w: BagWriter, stamps: np.ndarray, legs: np.ndarray, cfg: CmmConfig,
                   latency_ns: int) -> None:
    """``/joint_states`` of every sample (stamps (N,) ns, legs (N, 3) m) and the probe
    topics of those the kinematics node would accept."""
    out = recompute(stamps, legs, cfg)
    ok = out.valid
    js = cdr.encode_joint_state(stamps, ['leg_1', 'leg_2', 'leg_3'], legs,
                                np.zeros((stamps.size, 3)))
    pp = cdr.encode_point_stamped(stamps[ok], out.point[ok])
    pose = cdr.encode_pose_with_covariance_stamped(stamps[ok], out.point[ok],
                                                   out.covariance[ok])
    published = np.cumsum(ok) - 1  # index into pp / pose of sample k (when ok[k])
    for k, st in enumerate(stamps.tolist()):
        w.write('/joint_states', js[k], st + latency_ns, st)
        if ok[k]:
            j = int(published[k])
            w.write('/probe/point', pp[j], st + 2 * latency_ns, st + latency_ns)
            w.write('/probe/pose', pose[j], st + 2 * latency_ns, st + latency_ns)
