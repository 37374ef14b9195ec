"""A measurement program evaluated on a batch of simulated machines at once.

The pieces of the task Monte Carlo (:mod:`.taskmc`) that turn machines into
characteristic values: the program's stacked probing points (:func:`program_points`),
the trigger offsets of a batch of probes (:func:`trigger_offsets`), the tip centres a
batch of machines measures there (:func:`measure_points`) and every characteristic of
the batch from the batched fits (:func:`batch_values`, with :func:`cylinder_batch` for
the cylinders, :func:`values_one_by_one` as the fallback).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.geometry import Geometry
from ..model.kinematics import forward_ab, physical_lengths
from ..simulation.simulator import PICOMETRE
from .evaluation import characteristic_value, characteristic_values, fit_features, fit_kind
from .planning import Contacts, FeaturePlan, plan
from .program import Program

__all__ = ['ProgramPoints', 'program_points', 'batch_values', 'cylinder_batch',
           'values_one_by_one', 'reference_fits', 'trigger_offsets', 'measure_points']

@dataclass(frozen=True)
class ProgramPoints:
    """The program's probing points stacked over features.

    Attributes
    ----------
    plans : list of FeaturePlan
    centres : (P, 3) float array, m
        Exact tip centres ``point + tip_radius * normal``.
    directions : (P, 3) float array
        Search directions (-normal).
    slices : dict of slice by feature name
    tip_radius : float, m
    """

    plans: list[FeaturePlan]
    centres: FloatArray
    directions: FloatArray
    slices: dict[str, slice]
    tip_radius: float


def program_points(program: Program, tip_radius: float, part_frame: Any | None = None
                   ) -> ProgramPoints:
    """Stack the nominal probing points of every feature (see :class:`ProgramPoints`)."""
    plans = plan(program, part_frame)
    slices: dict[str, slice] = {}
    s = 0
    for p in plans:
        slices[p.name] = slice(s, s + p.points.shape[0])
        s += p.points.shape[0]
    pts = np.concatenate([p.points for p in plans])
    nrm = np.concatenate([p.normals for p in plans])
    return ProgramPoints(plans, pts + tip_radius * nrm, -nrm, slices, float(tip_radius))


def batch_values(program: Program, centres: Any, directions: Any, slices: dict[str, slice],
                 tip_radius: float, references: dict[str, Any] | None = None,
                 residual_ms: dict[str, FloatArray] | None = None) -> FloatArray:
    """Characteristic values of M measured point sets (batched fits).

    Every feature is fitted once for the whole batch (the vectorised fits of
    :mod:`cmm_ros.core.measure.features`); a cylinder with a reference fit in
    ``references`` by :func:`cylinder_batch` (``fit_cylinder`` loops over a batch with
    several starts per element: too slow for a Monte Carlo). A batch in which a fit is
    refused is evaluated machine by machine, the refused machines' characteristics NaN.

    Parameters
    ----------
    program : Program
    centres : (M, P, 3) array_like, m
        Tip centres of every point of the program (feature slices ``slices``).
    directions : (P, 3) array_like
    slices : dict of slice
    tip_radius : float, m
    references : dict, optional
        Cylinder fits of the exact points (:func:`reference_fits`).
    residual_ms : dict, optional
        Filled with each feature's mean squared residual per element, (M,) m^2.

    Returns
    -------
    (M, K) float array
        m or rad, in the program's characteristic order.
    """
    from .fit_common import FitError
    c = np.asarray(centres, dtype=float)
    d = np.asarray(directions, dtype=float)
    if not np.isfinite(c).all():
        return values_one_by_one(program, c, d, slices, tip_radius)
    refs = references or {}
    try:
        fits = {}
        for f in program.features:
            pts, dd = c[:, slices[f.name]], d[slices[f.name]]
            if f.kind == 'cylinder' and f.name in refs:
                fits[f.name] = cylinder_batch(pts, refs[f.name], tip_radius)
            else:
                fits[f.name] = fit_kind(f.kind, pts, dd, tip_radius, f.nominal)
    except FitError:
        return values_one_by_one(program, c, d, slices, tip_radius)
    if residual_ms is not None:
        for name, fit in fits.items():
            residual_ms[name] = np.mean(np.asarray(fit.residuals, dtype=float) ** 2, axis=-1)
    out = np.empty((c.shape[0], len(program.characteristics)))
    for k, ch in enumerate(program.characteristics):
        out[:, k] = characteristic_values(ch, [fits[n] for n in ch.features], c.shape[0])
    return out


def cylinder_batch(points: Any, reference: Any, tip_radius: float, iterations: int = 4) -> Any:
    """Least-squares cylinders of M point sets near a reference cylinder, batched.

    Gauss-Newton on the radial distances (the objective of
    :func:`~cmm_ros.core.measure.features.fit_cylinder`), started for every element
    from ``reference`` (the fit of the exact points): a machine's points differ from
    those by micrometres, so a few steps reach the same least-squares cylinder
    (test_taskmc compares it with ``fit_cylinder``). The side (inner/outer) is the
    reference's; the result has the conventions of ``fit_cylinder`` (``point`` = the
    centroid's foot on the axis, the axis oriented as the reference's).

    Parameters
    ----------
    points : (M, N, 3) array_like, m
        Tip centres.
    reference : CylinderFit
        A single fit (tip radius compensated with ``reference.tip_radius``).
    tip_radius : float, m
        Compensation of the batch.

    Returns
    -------
    CylinderFit
        Batched: point (M, 3), axis (M, 3), radius (M,), residuals (M, N), form (M,).
    """
    from .fit_common import FitError
    from .fit_results import CylinderFit
    p = np.asarray(points, dtype=float)
    a_ref = np.asarray(reference.axis, dtype=float)
    inner = bool(reference.inner)
    r0 = float(reference.tip_radius)
    tc_radius = float(reference.radius) + (-r0 if inner else r0)  # tip-centre surface
    h = np.array([1.0, 0.0, 0.0]) if abs(a_ref[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u0 = h - (h @ a_ref) * a_ref
    u0 /= np.linalg.norm(u0)
    v0 = np.cross(a_ref, u0)
    origin = np.asarray(reference.point, dtype=float)
    y = p - origin                                                  # (M, N, 3)
    m = p.shape[0]
    x = np.zeros((m, 5))
    x[:, 4] = tc_radius
    for _ in range(iterations):
        pa = x[:, 0:1] * u0 + x[:, 1:2] * v0                        # (M, 3)
        mv = a_ref + x[:, 2:3] * u0 + x[:, 3:4] * v0
        mn = np.linalg.norm(mv, axis=1)
        a = mv / mn[:, None]
        w = y - pa[:, None, :]
        t = np.einsum('mnc,mc->mn', w, a)
        q = w - t[..., None] * a[:, None, :]
        dd = np.linalg.norm(q, axis=2)
        qu, qv = (q @ u0) / dd, (q @ v0) / dd
        jac = np.stack([-qu, -qv, -t * qu / mn[:, None], -t * qv / mn[:, None],
                        -np.ones_like(t)], axis=-1)                 # (M, N, 5)
        res = dd - x[:, 4:5]
        jtj = np.einsum('mni,mnj->mij', jac, jac)
        jtr = np.einsum('mni,mn->mi', jac, res)
        try:
            x -= np.linalg.solve(jtj, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            raise FitError('cylinder: singular normal equations in the batched fit') from None
    pa = origin + x[:, 0:1] * u0 + x[:, 1:2] * v0
    mv = a_ref + x[:, 2:3] * u0 + x[:, 3:4] * v0
    a = mv / np.linalg.norm(mv, axis=1)[:, None]
    w = p - pa[:, None, :]
    t = np.einsum('mnc,mc->mn', w, a)
    dd = np.linalg.norm(w - t[..., None] * a[:, None, :], axis=2)
    dist = dd - x[:, 4:5]
    res = -dist if inner else dist
    cen = p.mean(axis=1)
    foot = pa + np.einsum('mc,mc->m', cen - pa, a)[:, None] * a
    radius = x[:, 4] + (tip_radius if inner else -tip_radius)
    if not (radius > 0).all():
        raise FitError('cylinder: compensated radius <= 0 in the batched fit')
    return CylinderFit(point=foot, axis=a, radius=radius, residuals=res,
                       form=res.max(axis=1) - res.min(axis=1), n=p.shape[1],
                       tip_radius=float(tip_radius), inner=np.full(m, inner))


def values_one_by_one(program: Program, c: FloatArray, d: FloatArray,
                      slices: dict[str, slice], tip_radius: float) -> FloatArray:
    """:func:`batch_values` machine by machine with the single fits (NaN where refused)."""
    out = np.full((c.shape[0], len(program.characteristics)), np.nan)
    for m in range(c.shape[0]):
        con = {name: Contacts(c[m, sl], d[sl], tip_radius) for name, sl in slices.items()}
        fits = fit_features(program, con)
        for k, ch in enumerate(program.characteristics):
            fs = [fits[n].fit for n in ch.features]
            if all(f is not None for f in fs):
                out[m, k] = characteristic_value(ch, fs)
    return out


def trigger_offsets(probe: Any, directions: FloatArray, m: int, rng: np.random.Generator
                    ) -> FloatArray:
    """(m, P) trigger offsets of m probes: the probe's model with an unknown lobing phase.

    The lobing phase of a probe is not known to the user (only its amplitude is stated),
    so each simulated machine gets a probe whose ``pretravel_phase`` is uniform in
    [-pi, pi); the repeatability is drawn per touch (``probe.trigger_offsets``).
    """
    lobing = (float(getattr(probe, 'pretravel_amplitude', 0.0)) > 0.0
              and int(getattr(probe, 'pretravel_lobes', 0)) > 0
              and dataclasses.is_dataclass(probe))
    if not lobing:
        dirs = np.broadcast_to(directions, (m,) + directions.shape).reshape(-1, 3)
        return np.asarray(probe.trigger_offsets(dirs, rng), dtype=float).reshape(m, -1)
    phases = rng.uniform(-math.pi, math.pi, m)
    return np.stack([np.asarray(dataclasses.replace(probe, pretravel_phase=float(ph))
                                .trigger_offsets(directions, rng), dtype=float)
                     for ph in phases])


def measure_points(x: FloatArray, directions: FloatArray, a: FloatArray, b: FloatArray,
                   o: FloatArray, model: Geometry, offsets: FloatArray,
                   noise: FloatArray | None) -> FloatArray:
    """(m, P, 3) tip centres computed with ``model`` from machines (a, b, o) at x.

    Parameters
    ----------
    x : (P, 3) float array, m
        Exact tip centres.
    directions : (P, 3) float array
        Search directions (unit, into the material).
    a, b, o : (m, 3) float arrays, m
        Joint offsets and leg zero offsets of the machines.
    model : Geometry
        What the CMM computes with.
    offsets : (m, P) float array, m
        Travel of each touch beyond the exact tip centre along its direction.
    noise : (m, P, 3) float array or None, m
        Reading noise added to every leg reading (then quantised to 1 pm).
    """
    true = x[None] + offsets[..., None] * directions[None]           # (m, P, 3)
    readings = physical_lengths(true, a[:, None, :], b[:, None, :]) - o[:, None, :]
    if noise is not None:
        readings = readings + noise
    readings = np.round(readings / PICOMETRE) * PICOMETRE
    a0, b0 = model.joint_offsets()
    pts, valid = forward_ab((readings + np.asarray(model.leg_offset)).reshape(-1, 3), a0, b0)
    pts[~valid] = np.nan
    return pts.reshape(true.shape)


def reference_fits(program: Program, pp: ProgramPoints) -> dict[str, Any]:
    """The single fits of the cylinders of the program at the exact points (by name)."""
    out = {}
    for f in program.features:
        if f.kind == 'cylinder':
            sl = pp.slices[f.name]
            out[f.name] = fit_kind(f.kind, pp.centres[sl], pp.directions[sl], pp.tip_radius,
                                   f.nominal)
    return out
