"""KinematicsModel: forward kinematics and output covariance of one configuration.

The per-sample path of the kinematics node and of ``cmm reprocess``: everything that
depends only on the geometry and on Lambda_p is computed once, the position-dependent
arithmetic runs the kernels of :mod:`cmm_ros.core.model._kernels` (numpy for batches,
Python floats for one message).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arrays import BoolArray, FloatArray
from ._kernels import (
    _covariance,
    _diagonal_constants,
    _diagonal_one,
    _DiagonalKernel,
    _forward_block,
    _forward_constants,
    _forward_one,
    _full_constants,
    _full_one,
    _full_terms,
    _LegConstants,
)
from .config import CmmConfig, ConfigError, as_parameter_covariance
from .geometry import Geometry
from .kinematics import KinematicsError, forward_ab

__all__ = ['KinematicsModel', 'STATUS_NAMES', 'DEFAULT_RANGE_MARGIN', 'published_model',
           'recorded_model']

#: Default accepted excess of a physical leg beyond [l_min, l_max], m (the kinematics
#: node's ``range_margin`` parameter and the offline reprocessing use the same value).
DEFAULT_RANGE_MARGIN = 1e-6

#: Samples per chunk of :meth:`KinematicsModel.solve_into` (preallocated scratch; larger
#: chunks amortise the ~150 numpy calls per chunk, measured best at 16384 here).
_SOLVE_CHUNK = 16384

#: Per-sample status codes of :meth:`KinematicsModel.solve` (index = code; 0 = ok).
STATUS_NAMES: tuple[str, ...] = ('ok', 'non_finite', 'out_of_range', 'inconsistent',
                                 'singular')
_OK, _NON_FINITE, _OUT_OF_RANGE, _INCONSISTENT, _SINGULAR = range(5)


def _finish(status: NDArray[np.int8], singular: BoolArray, points: FloatArray,
            cov: FloatArray) -> None:
    """Mark the singular rows among the ok ones; NaN points and covariances where not ok."""
    ok = status == _OK
    status[ok & singular] = _SINGULAR
    bad = status != _OK
    if bad.any():
        points[bad] = np.nan
        cov[bad] = np.nan


class KinematicsModel:
    """Forward kinematics and output covariance of one configuration, precomputed.

    Everything that depends only on the geometry and the parameter covariance (the
    validated Lambda_p, the joint offsets, the leg offsets, the per-leg constants of the
    explicit covariance formulas and of the 2x2 forward solve) is computed once here, so
    that per sample only the position-dependent arithmetic remains. :meth:`solve`,
    :meth:`solve_into` and :meth:`covariance` run the single numpy writings of each
    formula in :mod:`~cmm_ros.core.model._kernels` (``_forward_into``, ``_diagonal_into``,
    ``_full_terms``), which :func:`~cmm_ros.core.model.kinematics.forward_masked` and
    :func:`~cmm_ros.core.model.errormodel.output_covariance` use too (bit-identical
    results). :meth:`solve_one` runs the scalar writings next to them (``_forward_one``,
    ``_diagonal_one``, ``_full_one``):
    the same formulas in Python floats for one message (numpy's per-call overhead
    would dominate); test_kernel_equivalence proves it equal to the batched kernel
    over the envelope (grid and hypothesis), and both equal to J Lambda_p J^T.

    Parameters
    ----------
    geometry : Geometry
        Nominal geometry.
    param_cov : (15,) or (15, 15) array_like, or ParameterCovariance
        Parameter variances or covariance (canonical order), validated once (not again
        when already a ParameterCovariance): the systematic part.
    range_margin : float, m
        Accepted excess of a physical leg beyond [l_min, l_max].
    noise_sigma : float, m
        Reading noise per sample (1 sigma), added on the leg slots
        (:meth:`ParameterCovariance.with_reading_noise`): the random part; 0 = none.

    Attributes
    ----------
    systematic : ParameterCovariance
        ``param_cov``.
    lambda_p : ParameterCovariance
        What the covariance kernels use: ``systematic`` plus the reading noise (``systematic``
        itself without noise).
    noise_sigma, range_margin : float, m
    lo, hi : float, m
        Accepted range of a physical leg length.
    diagonal : bool
        Lambda_p is diagonal (the fast scalar path of :meth:`solve_one` applies).
    """

    def __init__(self, geometry: Geometry, param_cov: Any, range_margin: float = 0.0, *,
                 noise_sigma: float = 0.0):
        if not (math.isfinite(range_margin) and range_margin >= 0.0):
            raise ValueError(f'range_margin must be finite and >= 0 m, got {range_margin!r}')
        self.geometry = geometry
        self.range_margin = float(range_margin)
        self.systematic = as_parameter_covariance(param_cov)
        self.lambda_p = lam = self.systematic.with_reading_noise(noise_sigma)
        self.noise_sigma = float(noise_sigma)
        self.diagonal = lam.is_diagonal
        self.a, self.b = geometry.joint_offsets()
        self.offset = np.asarray(geometry.leg_offset, dtype=float)
        self.lo = float(geometry.l_min - range_margin)
        self.hi = float(geometry.l_max + range_margin)
        self._consts = _LegConstants(geometry)
        self._var = lam.leg_blocks()  # (3, 5)
        c = self._consts
        # constants of the scalar writings (_kernels._forward_one, _diagonal_one, _full_one)
        self._fwd = _forward_constants(self.a, self.b)
        self._off = tuple(float(v) for v in self.offset)
        self._legs = _diagonal_constants(c, self._var)
        self._d2 = float(c.d2)
        # full Lambda_p: its (9, 9) form over (a_i, b_i, o_i), the same for every sample
        # (a diagonal one is never densified for it: machine_cov is then made on request)
        self._machine_cov: FloatArray | None = None
        self._w: tuple[tuple[float, ...], ...] = ()
        self._full_blocks: tuple[tuple[int, int, float, tuple[float, ...]], ...] = ()
        if not self.diagonal:
            self._w, self._full_blocks = _full_constants(c, self.machine_cov)
        self._kernel: _DiagonalKernel | None = None  # scratch of solve_into, made on first use

    def settings(self) -> dict[str, float]:
        """``noise_sigma`` and ``range_margin`` (m): with the configuration, what rebuilds
        this model (:func:`~cmm_ros.core.model.kinematics_model.recorded_model`; a session records
        them for ``cmm reprocess``)."""
        return {'noise_sigma': self.noise_sigma, 'range_margin': self.range_margin}

    @property
    def param_cov(self) -> FloatArray:
        """(15, 15) Lambda_p (read-only)."""
        return self.lambda_p.matrix

    @property
    def machine_cov(self) -> FloatArray:
        """(9, 9) machine form of Lambda_p, made once.

        See :func:`~cmm_ros.core.model.errormodel.machine_covariance`.
        """
        if self._machine_cov is None:
            self._machine_cov = self.lambda_p.machine_form(self.geometry)
        return self._machine_cov

    # ------------------------------------------------------------------ batch
    def forward(self, legs: Any) -> tuple[FloatArray, BoolArray]:
        """Forward kinematics of readings (no validation).

        Parameters
        ----------
        legs : (N, 3) float array, m
            Interferometer readings (leg offsets are added here).

        Returns
        -------
        points : (N, 3) float array, m (NaN where not valid)
        valid : (N,) bool array
        """
        return forward_ab(np.asarray(legs, dtype=float) + self.offset, self.a, self.b)

    def covariance(self, points: Any) -> tuple[FloatArray, BoolArray]:
        """Output covariance of (N, 3) points without raising for singular ones.

        Returns
        -------
        cov : (N, 3, 3) float array, m^2
            Garbage (possibly inf/NaN) where ``singular``.
        singular : (N,) bool array
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
            return _covariance(pts, self._consts, self._var,
                               None if self.diagonal else self.machine_cov)

    def solve(self, legs: Any) -> tuple[FloatArray, FloatArray, NDArray[np.int8]]:
        """Points, covariances and a status code per sample, one vectorised call.

        Parameters
        ----------
        legs : (N, 3) array_like, m
            Interferometer readings.

        Returns
        -------
        points : (N, 3) float array, m
            NaN where the status is not 0.
        cov : (N, 3, 3) float array, m^2
            NaN where the status is not 0.
        status : (N,) int8 array
            Index into :data:`STATUS_NAMES` (0 ok, 1 non_finite, 2 out_of_range,
            3 inconsistent, 4 singular).
        """
        arr = np.asarray(legs, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise KinematicsError(f'legs must have shape (N, 3) in m, got {arr.shape}')
        n = arr.shape[0]
        status = np.zeros(n, dtype=np.int8)
        pre_ok, work, all_ok = self._screen(arr + self.offset, status)
        points, valid = forward_ab(work, self.a, self.b)
        if not valid.all():
            status[pre_ok & ~valid] = _INCONSISTENT
            all_ok = False
        ok = status == _OK
        cov, singular = self.covariance(points if all_ok
                                        else np.where(ok[:, None], points, (0.0, 0.0, 1.0)))
        _finish(status, singular, points, cov)
        return points, cov, status

    def solve_into(self, legs: Any, points_out: FloatArray, cov_out: FloatArray
                   ) -> NDArray[np.int8]:
        """:meth:`solve` written into caller-provided (possibly strided) arrays.

        The same arithmetic as :meth:`solve` (bit-identical results), without the
        (N, 3, 3) covariance temporary: the batched mode writes straight into the
        outgoing message's buffer.

        Parameters
        ----------
        legs : (N, 3) array_like, m
            Interferometer readings.
        points_out : (N, 3) float array, m
            Receives the points (NaN where the status is not 0).
        cov_out : (N, 6) float array, m^2
            Receives the covariances' upper triangles xx xy xz yy yz zz (NaN where the
            status is not 0).

        Returns
        -------
        status : (N,) int8 array
            As :meth:`solve`.
        """
        arr = np.asarray(legs, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise KinematicsError(f'legs must have shape (N, 3) in m, got {arr.shape}')
        n = arr.shape[0]
        if points_out.shape != (n, 3) or cov_out.shape != (n, 6):
            raise KinematicsError(f'outputs must have shapes ({n}, 3) and ({n}, 6), got '
                                  f'{points_out.shape} and {cov_out.shape}')
        status = np.zeros(n, dtype=np.int8)
        singular = np.zeros(n, dtype=bool)
        # chunk by chunk, so that the temporaries stay in cache
        for s in range(0, n, _SOLVE_CHUNK):
            e = min(s + _SOLVE_CHUNK, n)
            st = status[s:e]
            pre_ok, phys, _ = self._screen(arr[s:e] + self.offset, st)
            valid = np.empty(e - s, dtype=bool)
            if self.diagonal:  # elementwise: rows that are not ok cannot affect the others
                if self._kernel is None:
                    self._kernel = _DiagonalKernel(self._consts, self._var, self.a, self.b,
                                                   _SOLVE_CHUNK)
                with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
                    self._kernel.run(phys, points_out[s:e], cov_out[s:e], valid,
                                     singular[s:e])
            else:
                pts = points_out[s:e]
                _forward_block(phys, self.a, self.b, pts, valid)
                if not bool(valid.all()):
                    pts = np.where(valid[:, None], pts, (0.0, 0.0, 1.0))
                with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
                    terms = _full_terms(pts, self._consts, self.machine_cov)
                co = cov_out[s:e]
                for j in range(6):
                    co[:, j] = terms[j]
                singular[s:e] = terms[6]
            st[pre_ok & ~valid] = _INCONSISTENT
        _finish(status, singular, points_out, cov_out)
        return status

    def _screen(self, phys: FloatArray, status: NDArray[np.int8]
                ) -> tuple[BoolArray, FloatArray, bool]:
        """Mark non-finite and out-of-range rows of (n, 3) physical lengths in ``status``.

        Returns the mask of the rows that passed, the lengths with the others replaced
        by a harmless 0.4 m (so that they cannot raise or warn in the kernels) and
        whether every row passed.
        """
        finite = np.isfinite(phys).all(axis=1)
        with np.errstate(invalid='ignore'):
            in_range = ((phys >= self.lo) & (phys <= self.hi)).all(axis=1)
        pre_ok: BoolArray = np.asarray(finite & in_range)
        if bool(pre_ok.all()):
            return pre_ok, phys, True
        status[~finite] = _NON_FINITE
        status[finite & ~in_range] = _OUT_OF_RANGE
        return pre_ok, np.asarray(np.where(pre_ok[:, None], phys, 0.4), dtype=float), False

    # ------------------------------------------------------------------ one sample
    def solve_one(self, l1: float, l2: float, l3: float
                  ) -> tuple[int, tuple[float, float, float],
                             tuple[float, float, float, float, float, float]]:
        """One sample with Python floats (no numpy call for a diagonal Lambda_p).

        The formulas of :meth:`solve_into`, written for scalars; equal to it to
        rounding (test/test_kernel_equivalence.py).

        Parameters
        ----------
        l1, l2, l3 : float, m
            Interferometer readings.

        Returns
        -------
        status : int
            Index into :data:`STATUS_NAMES`; when not 0 the other values are NaN.
        point : (x, y, z), m
        cov : (xx, xy, xz, yy, yz, zz), m^2
            Upper triangle of the 3x3 covariance.
        """
        nan3 = (math.nan,) * 3
        nan6 = (math.nan,) * 6
        if not (math.isfinite(l1) and math.isfinite(l2) and math.isfinite(l3)):
            return _NON_FINITE, nan3, nan6
        o1, o2, o3 = self._off
        p1, p2, p3 = l1 + o1, l2 + o2, l3 + o3
        lo, hi = self.lo, self.hi
        if not (lo <= p1 <= hi and lo <= p2 <= hi and lo <= p3 <= hi):
            return _OUT_OF_RANGE, nan3, nan6
        xyz = _forward_one(p1, p2, p3, self._fwd)
        if xyz is None:
            return _INCONSISTENT, nan3, nan6
        x, y, z = xyz
        if self.diagonal:
            cov = _diagonal_one(x, y, z, self._legs, self._d2)
        else:
            cov = _full_one(x, y, z, self._w, self._full_blocks, self._d2)
        if cov is None:
            return _SINGULAR, nan3, nan6
        return 0, xyz, cov


def published_model(config: CmmConfig, *, noise_sigma: float = 0.0,
                    range_margin: float = DEFAULT_RANGE_MARGIN) -> KinematicsModel:
    """The model of what the kinematics node publishes for ``config``: the one factory.

    ``config.lambda_p`` (validated once, when the configuration was built: the
    tolerances' diagonal or a full ``tolerance.covariance`` such as a calibration's
    posterior) plus the reading noise on the leg slots, mapped once to the model's
    kinematic form. Per point, ``KinematicsModel.solve_one`` / ``solve`` /
    ``solve_into`` give ``J (Lambda_p + N) J^T``, systematic plus random.

    Parameters
    ----------
    config : CmmConfig
        Nominal geometry and Lambda_p (e.g.
        :func:`~cmm_ros.core.model.config_file.load_config` of a calibrated file).
    noise_sigma : float, m
        Reading noise per sample (the node's ``noise_sigma``); 0 = systematic part only.
    range_margin : float, m
        Accepted excess of a physical leg beyond [l_min, l_max] (the node's
        ``range_margin``).

    Returns
    -------
    KinematicsModel
        ``systematic`` is ``config.lambda_p`` itself (not copied, not validated again).

    Raises
    ------
    NoiseError, ValueError
        For a bad ``noise_sigma`` or ``range_margin`` (named).
    """
    return KinematicsModel(config.geometry, config.lambda_p, range_margin,
                           noise_sigma=noise_sigma)


def recorded_model(config: CmmConfig, settings: Any) -> KinematicsModel:
    """:func:`published_model` with the settings a session recorded
    (``KinematicsModel.settings()``: ``noise_sigma``, ``range_margin``).

    Parameters
    ----------
    config : CmmConfig
    settings : mapping or None
        Missing keys (a recording made before they were recorded, or none at all) take
        0 noise and :data:`DEFAULT_RANGE_MARGIN`.

    Raises
    ------
    ConfigError
        A recorded value that is not a number (named).
    """
    got = settings if isinstance(settings, Mapping) else {}
    values = {'noise_sigma': 0.0, 'range_margin': DEFAULT_RANGE_MARGIN}
    for key in values:
        if key in got:
            try:
                values[key] = float(got[key])
            except (TypeError, ValueError):
                raise ConfigError(f'recorded kinematics {key} must be a number, got '
                                  f'{got[key]!r:.60}') from None
    return published_model(config, **values)
