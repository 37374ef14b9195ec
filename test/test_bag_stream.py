"""Streaming bag tools (cmm_ros.bag.stream): the same figures as whole-topic reading,
in bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from cmm_ros.bag.reader import read_joint_states, read_probe_points, read_probe_poses
from cmm_ros.bag.reprocess import reprocess_bag, write_csv
from cmm_ros.bag.stream import (
    StampMatcher,
    dwell_means_from_bag,
    iter_batches,
    iter_windows,
    window_means_from_bag,
)
from cmm_ros.bag.synthetic import write_synthetic_session
from cmm_ros.core.calibration.probing_data import dwell_means, window_means
from cmm_ros.core.model.config import CmmConfig


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return write_synthetic_session(tmp_path_factory.mktemp('s') / 'scan.mcap', n=3000, seed=4,
                                   noise_sigma=2e-9, chunk_size=16 * 1024)


def test_batches_are_the_whole_topics_in_pieces(bag):
    got: dict[str, list] = {}
    seen = []
    for topic, b in iter_batches(bag, {'/joint_states': 'joint_states', '/probe/point': 'point',
                                       '/probe/pose': 'pose'}, batch=700,
                                 on_messages=seen.append):
        assert len(b) <= 700
        got.setdefault(topic, []).append(b)
    assert sum(seen) == 9000
    js, pp, po = read_joint_states(bag), read_probe_points(bag), read_probe_poses(bag)
    cat = np.concatenate
    np.testing.assert_array_equal(cat([b.position for b in got['/joint_states']]), js.position)
    np.testing.assert_array_equal(cat([b.stamp_ns for b in got['/joint_states']]), js.stamp_ns)
    np.testing.assert_array_equal(cat([b.log_time_ns for b in got['/joint_states']]),
                                  js.log_time_ns)
    np.testing.assert_array_equal(cat([b.point for b in got['/probe/point']]), pp.point)
    np.testing.assert_array_equal(cat([b.covariance for b in got['/probe/pose']]),
                                  po.covariance)
    with pytest.raises(ValueError, match='kind'):
        next(iter_batches(bag, {'/joint_states': 'legs'}))


def test_stamp_matcher_pairs_like_intersect1d_with_a_bounded_backlog():
    rng = np.random.default_rng(0)
    stamps = np.arange(10_000, dtype=np.int64) * 1_000_000          # 1 kHz
    a_keep = rng.random(stamps.size) > 0.05
    b_keep = rng.random(stamps.size) > 0.05
    a, b = stamps[a_keep], stamps[b_keep]
    m = StampMatcher(horizon_ns=50_000_000, pending_max=1000)
    pairs = []
    lag = 37                                                         # b runs 37 rows behind
    for s in range(0, a.size + lag + 500, 500):
        pa, _ = m.add('a', a[s:s + 500], v=a[s:s + 500] + 1)
        pairs += [pa['stamp']] if pa else []
        pa, pb = m.add('b', b[max(s - lag, 0):max(s - lag + 500, 0)])
        if pa:
            assert np.array_equal(pa['stamp'], pb['stamp'])
            assert np.array_equal(pa['v'], pa['stamp'] + 1)
            pairs.append(pa['stamp'])
        assert m.pending('a') <= 1000 and m.pending('b') <= 1000
    m.finish()
    common = np.intersect1d(a, b)
    np.testing.assert_array_equal(np.sort(np.concatenate(pairs)), common)
    assert m.only_a == a.size - common.size and m.only_b == b.size - common.size
    # a stream that stops: the other side's backlog stays at pending_max
    m = StampMatcher(horizon_ns=10**12, pending_max=100)
    m.add('b', [0])
    for s in range(0, 5000, 250):
        m.add('a', stamps[s:s + 250] + 1)
        assert m.pending('a') <= 100
    m.finish()
    assert m.only_a == 5000 and m.only_b == 1


def test_windows_see_exactly_their_samples():
    t = np.arange(0, 10_000, 3, dtype=np.int64)
    x = np.stack([t, -t, 2 * t], axis=1).astype(float)
    windows = np.array([[100, 400], [350, 900], [5000, 5000], [9990, 20_000], [-5, -1]])
    batches = ((t[s:s + 97], x[s:s + 97]) for s in range(0, t.size, 97))
    got = {k: (tt, xx) for k, tt, xx in iter_windows(batches, windows, horizon=30)}
    assert sorted(got) == list(range(len(windows)))
    for k, (lo, hi) in enumerate(windows):
        sel = (t >= lo) & (t <= hi)
        np.testing.assert_array_equal(got[k][0], t[sel])
        np.testing.assert_array_equal(got[k][1], x[sel])
    with pytest.raises(ValueError, match='end'):
        next(iter_windows(iter(()), windows, end='half'))


def test_dwell_figures_equal_the_whole_topic_ones(bag):
    js = read_joint_states(bag)
    st = js.stamp_ns
    windows = np.stack([st[100::250], st[100::250] + 120_000_000], axis=1)
    windows[3] = [st[-5], st[-1]]                                   # 5 samples: too few
    ref = window_means(st, js.position, windows)
    got = window_means_from_bag(bag, windows)
    for r, g in zip(ref, got[:3], strict=True):
        np.testing.assert_array_equal(g, r)
    assert got[3] == 3000 and not np.isfinite(got[0][3]).any()
    targets = js.log_time_ns[[0, 400, 1100, 2500]]
    ref = dwell_means(js.log_time_ns * 1e-9, js.position, targets * 1e-9,
                      settle_tolerance=0.05)
    got = dwell_means_from_bag(bag, targets, settle_tolerance=0.05)
    for r, g in zip(ref, got[:3], strict=True):
        np.testing.assert_array_equal(g, r)
    assert got[2].all()


@pytest.mark.parametrize('other', [False, True])
def test_streamed_reprocess_equals_the_kept_arrays(bag, tmp_path, other):
    cfg = None
    if other:
        base = CmmConfig()
        cfg = CmmConfig(base.geometry.with_changes(platform_radius=(0.0576, 0.0575, 0.0575)),
                        base.tolerances)
    whole = reprocess_bag(bag, cfg)
    out = tmp_path / 'new.csv'
    progress = []
    streamed = reprocess_bag(bag, cfg, keep_arrays=False, batch=400, out=out,
                             on_progress=lambda done, total: progress.append((done, total)))
    assert streamed.result is None and streamed.difference.delta.shape == (0, 3)
    assert progress[-1] == (9000, 9000)
    assert (streamed.n_samples, streamed.n_valid) == (3000, 3000)
    a, b = whole.difference, streamed.difference
    assert (a.n_matched, a.n_recomputed_only, a.n_recorded_only) == (3000, 0, 0)
    assert (b.n_matched, b.n_recomputed_only, b.n_recorded_only) == (3000, 0, 0)
    assert b.max_m == a.max_m and b.rms_m == pytest.approx(a.rms_m, rel=1e-12, abs=0)
    np.testing.assert_allclose(b.mean_xyz_m, a.mean_xyz_m, rtol=1e-9, atol=1e-20)
    np.testing.assert_array_equal(b.max_abs_xyz_m, a.max_abs_xyz_m)
    assert streamed.covariance_max_rel == whole.covariance_max_rel
    for k, v in whole.explanation.items():
        assert streamed.explanation[k] == (v if k == 'changed_parameters'
                                           else pytest.approx(v, rel=1e-9, abs=1e-15))
    assert (a.max_m > 1e-6) == other
    # the streamed CSV is the whole-array writer's file
    ref = tmp_path / 'ref.csv'
    write_csv(ref, whole.result)
    assert out.read_bytes() == ref.read_bytes()


def test_failed_stream_leaves_no_partial_output(tmp_path):
    broken = tmp_path / 'broken.mcap'
    src = write_synthetic_session(tmp_path / 'ok.mcap', n=2000, chunk_size=8 * 1024)
    raw = bytearray(src.read_bytes())
    raw[len(raw) // 2] ^= 0xFF                                       # a chunk fails its CRC
    broken.write_bytes(bytes(raw))
    out = tmp_path / 'out.mcap'
    from cmm_ros.bag.reader import BagReadError
    with pytest.raises(BagReadError):
        reprocess_bag(broken, keep_arrays=False, out=out)
    assert not out.exists()


def _damaged_copies(tmp_path):
    src = write_synthetic_session(tmp_path / 'ok.mcap', n=2000, chunk_size=8 * 1024)
    raw = src.read_bytes()
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0xFF                                   # one chunk's CRC fails
    (tmp_path / 'crc.mcap').write_bytes(bytes(flipped))
    (tmp_path / 'cut.mcap').write_bytes(raw[:len(raw) * 2 // 3])     # no footer: streamed
    return tmp_path / 'crc.mcap', tmp_path / 'cut.mcap'


def test_recover_skips_what_the_whole_topic_reader_skips(tmp_path):
    for path in _damaged_copies(tmp_path):
        ref_skipped: list[str] = []
        ref = read_joint_states(path, recover=True, skipped=ref_skipped)
        skipped: list[str] = []
        got = [b for _, b in iter_batches(path, {'/joint_states': 'joint_states'}, batch=300,
                                          recover=True, skipped=skipped)]
        assert 0 < len(ref) < 2000
        np.testing.assert_array_equal(np.concatenate([b.position for b in got]), ref.position)
        assert list(dict.fromkeys(skipped)) == list(dict.fromkeys(ref_skipped))
