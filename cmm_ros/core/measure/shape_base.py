"""The common part of the workpiece features: signed distance with form error,
the exact tip-ball contact along rays (nominal and formed surface) (pure numpy)."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from ..arrays import FloatArray, IntArray
from .form import MAX_FORM_SLOPE, ROUGHNESS_WAVELENGTHS, FormError
from .wpcheck import as_points, key_error

_ACCEPT = 1e-9      # a candidate root is a contact if the exact distance is r to this, m
_TOL = 1e-13        # contact solved to this distance residual, m


# ------------------------------------------------------------------- features
class FeatureBase:
    """Common API of the features (see :mod:`cmm_ros.core.measure.workpiece`)."""

    kind: ClassVar[str] = ''
    name: str
    form: FormError

    # -- to be provided per kind
    def _sdf(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Exact nominal signed distance (N,) m and its unit gradient (N, 3)."""
        raise NotImplementedError

    def _candidates(self, o: FloatArray, d: FloatArray, rad: float) -> FloatArray:
        """Candidate ray parameters (N, K) m where the ball of radius ``rad`` may touch."""
        raise NotImplementedError

    def _local(self, p: FloatArray) -> FloatArray:
        """Local coordinates (N, 3) m of points in the feature's own frame."""
        raise NotImplementedError

    def _lobing(self, q: FloatArray, a: float, k: int) -> FloatArray:
        """Lobing (N,) m of amplitude ``a`` (not 0) and count ``k`` at local ``q`` (N, 3)."""
        raise NotImplementedError

    @property
    def _lobing_radius(self) -> float:
        """The radius (m) over which the lobing turns, for :meth:`_lobing_slope`."""
        raise NotImplementedError

    def _lobing_slope(self) -> float:
        """Bound on the lobing's slope, ``2 |a| max(k, 1) / radius`` (a plane face has its
        own)."""
        return (2.0 * abs(self.form.lobing_amplitude) * max(self.form.lobing_count, 1)
                / self._lobing_radius)

    def placed(self, rotation: FloatArray, translation: FloatArray) -> Any:
        """The same feature moved rigidly: ``p -> rotation @ p + translation``."""
        raise NotImplementedError

    def probe_points(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``n`` nominal surface points (n, 3) m and outward normals (n, 3), probeable.

        Deterministic and well spread; every normal has ``n_z <= 0`` (the surface faces
        the platform: the stylus hangs along +z of cmm_frame) up to rounding.
        """
        raise NotImplementedError

    # -- common
    def _lobing_at(self, q: FloatArray) -> FloatArray:
        """The lobing (N,) m at local coordinates ``q`` (N, 3): 0 without one."""
        a, k = self.form.lobing_amplitude, self.form.lobing_count
        if a == 0.0:
            return np.zeros(q.shape[0])
        return self._lobing(q, a, k)

    def _check_form(self) -> None:
        slope = self._lobing_slope() + self.form.roughness_slope()
        if slope > MAX_FORM_SLOPE:
            raise key_error('form', f'slope bound {slope:.3g} exceeds {MAX_FORM_SLOPE} (lobing '
                               f'amplitude x count / size, roughness sigma / wavelength too large)')

    def deviation(self, points: Any) -> FloatArray:
        """Form deviation ``delta`` (N,) m at the feet of ``points`` (N, 3) m on the nominal
        surface (positive: more material)."""
        p = as_points(points, 'points')
        if self.form.is_zero:
            return np.zeros(p.shape[0])
        d, g = self._sdf(p)
        q = self._local(p - d[:, None] * g)
        return np.asarray(self._lobing_at(q) + self.form.roughness(q))

    def nominal_distance(self, points: Any) -> FloatArray:
        """Signed distance (N,) m of ``points`` (N, 3) from the nominal surface (no form)."""
        return self._sdf(as_points(points, 'points'))[0]

    def distance(self, points: Any) -> FloatArray:
        """Signed distance (N,) m of ``points`` (N, 3) m from the TRUE surface (form included),
        positive outside the material."""
        p = as_points(points, 'points')
        d, g = self._sdf(p)
        if self.form.is_zero:
            return d
        q = self._local(p - d[:, None] * g)
        return np.asarray(d - self._lobing_at(q) - self.form.roughness(q))

    def surface_normal(self, points: Any) -> FloatArray:
        """Unit gradient (N, 3) of :meth:`distance` at ``points`` (the true outward normal at
        the nearest surface point; central differences with form error)."""
        p = as_points(points, 'points')
        _, g = self._sdf(p)
        if self.form.is_zero:
            return g
        h = 1e-7
        grad = np.empty_like(p)
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            grad[:, k] = (self.distance(p + e) - self.distance(p - e)) / (2 * h)
        return np.asarray(grad / np.linalg.norm(grad, axis=1, keepdims=True))

    @property
    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box (lo (3,), hi (3,)) m of the true solid."""
        raise NotImplementedError

    # -- contact
    def _first_nominal(self, o: FloatArray, d: FloatArray, rad: float,
                       max_travel: FloatArray, min_travel: float = 0.0) -> FloatArray:
        """First t in [min_travel, max_travel] where the nominal distance of o + t d is
        ``rad`` (NaN where none; 0 where ``o`` is already within ``rad``)."""
        n = o.shape[0]
        out = np.full(n, np.nan)
        d0 = self._sdf(o)[0] - rad
        inside = d0 <= 0.0
        out[inside] = 0.0
        rest = np.flatnonzero(~inside)
        if rest.size == 0:
            return out
        oo, dd = o[rest], d[rest]
        cand = self._candidates(oo, dd, rad)
        k = cand.shape[1]
        valid = (np.isfinite(cand) & (cand >= min_travel - 1e-12)
                 & (cand <= max_travel[rest, None] + 1e-9))
        tc = np.where(valid, cand, 0.0)
        pts = (oo[:, None, :] + tc[..., None] * dd[:, None, :]).reshape(-1, 3)
        res = (self._sdf(pts)[0] - rad).reshape(-1, k)
        valid &= np.abs(res) <= _ACCEPT
        t = np.where(valid, cand, np.inf).min(axis=1)
        hit = np.isfinite(t)
        if hit.any():
            t = self._polish(oo, dd, rad, t, hit)
        t = np.where(hit & (t <= max_travel[rest]), np.maximum(t, 0.0), np.nan)
        out[rest] = t
        return out

    def _polish(self, o: FloatArray, d: FloatArray, rad: float, t: FloatArray,
                hit: FloatArray) -> FloatArray:
        t = t.copy()
        idx = np.flatnonzero(hit)
        for _ in range(3):
            dist, g = self._sdf(o[idx] + t[idx, None] * d[idx])
            f = dist - rad
            slope = np.einsum('ij,ij->i', g, d[idx])
            ok = slope < -1e-3
            t[idx[ok]] -= f[ok] / slope[ok]
        return t

    def _level_roots(self, o: FloatArray, d: FloatArray, rad: float,
                     max_travel: FloatArray) -> FloatArray:
        """Sorted t in [0, max_travel] (N, K) where the nominal distance crosses ``rad``
        (NaN padded; polished to the exact distance)."""
        cand = self._candidates(o, d, rad)
        k = cand.shape[1]
        valid = np.isfinite(cand) & (cand >= -1e-12) & (cand <= max_travel[:, None] + 1e-9)
        tc = np.where(valid, cand, 0.0)
        pts = (o[:, None, :] + tc[..., None] * d[:, None, :]).reshape(-1, 3)
        dist, g = self._sdf(pts)
        f = (dist - rad).reshape(-1, k)
        slope = np.einsum('ij,ij->i', g, np.repeat(d, k, axis=0)).reshape(-1, k)
        valid &= np.abs(f) <= _ACCEPT
        step = np.where(valid & (np.abs(slope) > 1e-3), f / np.where(slope == 0.0, 1.0, slope), 0.0)
        t = np.clip(np.where(valid, cand - step, np.nan), 0.0, max_travel[:, None])
        return np.sort(t, axis=1)

    def _first_formed(self, o: FloatArray, d: FloatArray, rad: float,
                      max_travel: FloatArray) -> FloatArray:
        """First contact with the formed surface (NaN where none within ``max_travel``).

        The true surface lies within +-B of the nominal one, so a contact needs the ball
        centre in the band ``d_nominal <= rad + B``: its intervals along the ray come in
        closed form; on each, in order, the true distance is sampled (finer than the
        shortest wavelength of the form / 16), a sign change is refined by bisection and
        secant steps, and without one the deepest sample's neighbourhood is searched
        (golden section) for a dip below the tip radius.
        """
        n = o.shape[0]
        out = np.full(n, np.nan)
        rb = rad + self.form.bound
        roots = self._level_roots(o, d, rb, max_travel)
        knots = np.concatenate([np.zeros((n, 1)), roots, max_travel[:, None]], axis=1)
        knots = np.sort(np.where(np.isnan(knots), np.inf, knots), axis=1)
        knots = np.minimum(knots, max_travel[:, None])
        a, b = knots[:, :-1], knots[:, 1:]
        mid = 0.5 * (a + b)
        pts = (o[:, None, :] + mid[..., None] * d[:, None, :]).reshape(-1, 3)
        in_band = ((self._sdf(pts)[0] <= rb).reshape(n, -1)) & (b >= a)
        pending = np.ones(n, dtype=bool)
        for j in range(a.shape[1]):
            rows = np.flatnonzero(pending & in_band[:, j])
            if rows.size == 0:
                continue
            t = self._root_in(o[rows], d[rows], rad, a[rows, j], b[rows, j])
            ok = np.isfinite(t)
            out[rows[ok]] = t[ok]
            pending[rows[ok]] = False
        return out

    def _wavelength(self) -> float:
        """Shortest wavelength of the form along the surface, m."""
        lam = math.inf
        if self.form.roughness_sigma > 0.0:
            lam = ROUGHNESS_WAVELENGTHS[0]
        if self.form.lobing_amplitude != 0.0 and self.form.lobing_count > 0:
            lam = min(lam, self._lobing_wavelength())
        return lam

    def _lobing_wavelength(self) -> float:
        return 2.0 * math.pi * abs(self.form.lobing_amplitude) / max(self._lobing_slope(), 1e-300)

    def _root_in(self, o: FloatArray, d: FloatArray, rad: float, a: FloatArray,
                 b: FloatArray) -> FloatArray:
        """First root (N,) of the true distance minus ``rad`` on [a, b] per row (NaN: none).

        Samples every 1/16 of the form's shortest wavelength (at least 32 steps per
        interval, at most 2048), window after window from ``a``: the first sign change
        is refined; without one, the deepest sample's neighbourhood is searched for a dip.
        """
        n = o.shape[0]

        def f_of(tt: FloatArray, rows: IntArray) -> FloatArray:
            return np.asarray(self.distance(o[rows] + tt[:, None] * d[rows]) - rad)

        out = np.full(n, np.nan)
        f_a = f_of(a, np.arange(n))
        out[f_a <= 0.0] = a[f_a <= 0.0]  # touching at the start
        steps = np.minimum(2048, np.maximum(
            32, np.ceil(16.0 * (b - a) / self._wavelength()))).astype(int)
        h = (b - a) / steps
        lo = np.full(n, np.nan)
        hi = np.full(n, np.nan)
        best_f = f_a.copy()          # deepest sample so far and its index
        best_k = np.zeros(n, dtype=int)
        act = np.flatnonzero(f_a > 0.0)
        window = 32
        k0 = 0
        while act.size:
            k = k0 + 1 + np.arange(window)[None, :]                    # sample indices
            valid = k <= steps[act, None]
            kk = np.minimum(k, steps[act, None])
            ts = a[act, None] + h[act, None] * kk
            fs = f_of(ts.reshape(-1), np.repeat(act, window)).reshape(act.size, window)
            fs = np.where(valid, fs, np.inf)
            neg = fs <= 0.0
            has = neg.any(axis=1)
            first = np.argmax(neg, axis=1)
            rows = act[has]
            lo[rows] = a[rows] + h[rows] * (k0 + first[has])
            hi[rows] = ts[has, first[has]]
            kmin = np.argmin(fs, axis=1)
            deeper = ~has & (fs[np.arange(act.size), kmin] < best_f[act])
            best_f[act[deeper]] = fs[deeper, kmin[deeper]]
            best_k[act[deeper]] = k0 + 1 + kmin[deeper]
            k0 += window
            act = act[~has & (k0 < steps[act])]
        # no sign change: look for a dip between the deepest sample's neighbours
        dip = np.flatnonzero(np.isnan(out) & np.isnan(lo))
        if dip.size:
            km = best_k[dip]
            x0 = a[dip] + h[dip] * np.maximum(km - 1, 0)
            x3 = a[dip] + h[dip] * np.minimum(km + 1, steps[dip])
            g = (math.sqrt(5.0) - 1.0) / 2.0
            x1, x2 = x3 - g * (x3 - x0), x0 + g * (x3 - x0)
            f1, f2 = f_of(x1, dip), f_of(x2, dip)
            for _ in range(80):
                left = f1 < f2
                x3 = np.where(left, x2, x3)
                x0 = np.where(left, x0, x1)
                x1, x2 = (np.where(left, x3 - g * (x3 - x0), x2),
                          np.where(left, x1, x0 + g * (x3 - x0)))
                fe = f_of(np.where(left, x1, x2), dip)
                f1, f2 = np.where(left, fe, f2), np.where(left, f1, fe)
                if float(np.max(x3 - x0)) <= 1e-15:
                    break
            found = np.minimum(f1, f2) <= 0.0
            rows = dip[found]
            lo[rows] = a[rows] + h[rows] * np.maximum(km[found] - 1, 0)
            hi[rows] = np.where(f1 < f2, x1, x2)[found]
        rows = np.flatnonzero(np.isfinite(lo))
        if rows.size:
            out[rows] = self._bisect(f_of, rows, lo[rows], hi[rows])
        return out

    @staticmethod
    def _bisect(f_of: Any, rows: IntArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
        """Root in [lo, hi] (f(lo) > 0 >= f(hi)): alternating secant and bisection steps."""
        f_lo, f_hi = f_of(lo, rows), f_of(hi, rows)
        out = np.full(rows.size, np.nan)
        act = np.ones(rows.size, dtype=bool)
        for it in range(100):
            i = np.flatnonzero(act)
            if i.size == 0:
                break
            w = hi[i] - lo[i]
            den = f_hi[i] - f_lo[i]
            sec = lo[i] - f_lo[i] * w / np.where(den == 0.0, -1.0, den)
            inner = (sec > lo[i] + 0.05 * w) & (sec < hi[i] - 0.05 * w)
            tm = np.where(inner & (it % 2 == 0), sec, 0.5 * (lo[i] + hi[i]))
            fm = f_of(tm, rows[i])
            done = (np.abs(fm) <= _TOL) | (w <= 1e-16)
            out[i[done]] = np.where(np.abs(fm[done]) <= _TOL, tm[done], hi[i[done]])
            act[i[done]] = False
            pos = ~done & (fm > 0.0)
            ng = ~done & (fm <= 0.0)
            lo[i[pos]], f_lo[i[pos]] = tm[pos], fm[pos]
            hi[i[ng]], f_hi[i[ng]] = tm[ng], fm[ng]
        rest = np.flatnonzero(act)
        out[rest] = hi[rest]
        return out

    def first_contact(self, start: FloatArray, direction: FloatArray, tip_radius: float,
                      max_travel: FloatArray) -> FloatArray:
        """Travel (N,) m of the ball centre from ``start`` along unit ``direction`` until the
        ball of ``tip_radius`` touches this feature's true surface (0 if it already
        touches or penetrates; NaN where no contact within ``max_travel``)."""
        if self.form.is_zero:
            return self._first_nominal(start, direction, tip_radius, max_travel)
        return self._first_formed(start, direction, tip_radius, max_travel)
