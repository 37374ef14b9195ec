"""The touch-trigger probe and simulated probing on the virtual machine (pure numpy).

A probing move (per nominal point ``p`` with outward normal ``n``):

1. GoTo the approach point ``p + n (tip_radius + approach_distance)`` (the ball centre
   there is ``approach_distance`` off the nominal surface);
2. search along ``-n`` at ``speed`` for up to ``approach_distance + search_distance``;
   the trigger fires when the ball touches the true surface, after the probe's
   pretravel, and latches the interferometer readings of that instant;
3. retract to ``retract_distance`` back along ``+n`` from the touch (a miss: from the
   search end).

The geometry (approach, true touch, collisions: :func:`plan_probing`) does not depend
on the machine or on the probe's random errors, so a Monte Carlo over machines plans
once and passes ``plan=`` to :func:`simulate_probing`.

Outcomes (:data:`OUTCOMES`): 0 ``contact``; 1 ``surface_not_found`` (nothing within the
search: the caller reports "surface not found"); 2 ``collision``: the approach point is
in material or the GoTo from the previous position would drive the ball into material:
refused, the probe does not move.

Probe errors (ISO 10360-5 view). The ball centre latched is ``p_touch + e d`` with ``d``
the search direction (into the material) and the trigger offset

    e = pretravel_mean + pretravel_amplitude * h * cos(pretravel_lobes * (az - phase)) + w

where ``az = atan2(d_y, d_x)`` is the direction's azimuth about the stylus axis (+z of
cmm_frame), ``h = sqrt(d_x^2 + d_y^2)`` its horizontal part (a kinematic probe's lobing
is in the plane normal to the stylus; a touch along the stylus sees the mean only) and
``w ~ N(0, repeatability_sigma^2)`` the trigger repeatability, drawn per touch.

Qualification. The mean pretravel is systematic and, as on a real CMM, absorbed by
probe qualification on a reference sphere: the centres latch ``pretravel_mean`` deeper,
so the qualified ("effective") tip radius is ``tip_radius - pretravel_mean``
(:attr:`TouchProbe.effective_tip_radius`); compensating the tip-centre points with it
removes the mean exactly. What remains is the lobing (unknown in phase to the user) and
the repeatability.

Stated bounds (:meth:`TouchProbe.contact_covariance`): the lobing is bounded by
``+-pretravel_amplitude * h`` and stated as a rectangular distribution over that bound
(variance ``(A h)^2 / 3``, GUM 4.3.7); the repeatability is normal with
``repeatability_sigma``. Both act along the search direction:
``Lambda_probe = (A^2 h^2 / 3 + sigma^2) d d^T`` (m^2). The rectangular statement is
the GUM's for a quantity known only to lie within a bound; a sinusoidal lobing sampled
at uniformly spread azimuths has the arcsine variance ``(A h)^2 / 2``, 1.5 x more: for
the default probe (A = 50 nm) that is 35 nm against 29 nm, both small beside the
machine's micrometres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import BoolArray, FloatArray, Int64Array
from ..model.geometry import Geometry
from ..simulation.simulator import PICOMETRE, measure_legs
from .contact import path_collides, touch
from .workpiece import Workpiece

__all__ = ['TouchProbe', 'ProbingResult', 'ProbingPlan', 'plan_probing', 'simulate_probing',
           'OUTCOMES', 'CONTACT', 'SURFACE_NOT_FOUND', 'COLLISION']

#: Outcome codes of a probing point (index = code).
OUTCOMES: tuple[str, ...] = ('contact', 'surface_not_found', 'collision')
CONTACT, SURFACE_NOT_FOUND, COLLISION = 0, 1, 2


def _check(name: str, value: Any, lo: float, hi: float, *, open_lo: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{name} must be a number, got {value!r}') from exc
    if isinstance(value, bool) or not math.isfinite(v) or v > hi or v < lo or (open_lo and v == lo):
        rel = '>' if open_lo else '>='
        raise ValueError(f'{name} must be finite, {rel} {lo} and <= {hi}, got {value!r}')
    return v


#: Accepted range of the numeric fields of :class:`TouchProbe`, SI units: name ->
#: (lo, hi, lo excluded), checked in this order.
_RANGES: dict[str, tuple[float, float, bool]] = {
    'tip_radius': (0.0, 5e-3, True),
    'speed': (0.0, 0.1, True),
    'approach_distance': (0.0, 0.05, True),
    'search_distance': (0.0, 0.05, True),
    'retract_distance': (0.0, 0.05, True),
    'pretravel_amplitude': (0.0, 1e-4, False),
    'pretravel_mean': (0.0, 1e-4, False),
    'repeatability_sigma': (0.0, 1e-4, False),
    'pretravel_phase': (-2 * math.pi, 2 * math.pi, False),
}


@dataclass(frozen=True)
class TouchProbe:
    """A touch-trigger probe with a ball tip, SI units.

    Parameters
    ----------
    tip_radius : float, m
        Radius of the stylus tip ball (0 < r <= 5e-3).
    speed : float, m/s
        Probing (search) speed (> 0).
    approach_distance : float, m
        Clearance of the ball from the nominal surface at the approach point (> 0).
    search_distance : float, m
        How far beyond the nominal surface the search goes (> 0).
    retract_distance : float, m
        Retract after the trigger, back along the surface normal (> 0).
    pretravel_amplitude : float, m
        Lobing half range A of the pretravel (>= 0), see the module docstring.
    pretravel_lobes : int
        Number of lobes about the stylus axis (0..12; a three-point kinematic seat: 3).
    pretravel_mean : float, m
        Mean pretravel (>= 0), absorbed by qualification (:attr:`effective_tip_radius`).
    pretravel_phase : float, rad
        Azimuth of the first lobe maximum.
    repeatability_sigma : float, m
        Standard deviation of the trigger repeatability (>= 0).
    """

    tip_radius: float = 0.25e-3
    speed: float = 1e-3
    approach_distance: float = 1e-3
    search_distance: float = 2e-3
    retract_distance: float = 1e-3
    pretravel_amplitude: float = 50e-9
    pretravel_lobes: int = 3
    pretravel_mean: float = 0.3e-6
    pretravel_phase: float = 0.0
    repeatability_sigma: float = 20e-9

    def __post_init__(self) -> None:
        for name, (lo, hi, open_lo) in _RANGES.items():
            _check(name, getattr(self, name), lo, hi, open_lo=open_lo)
        lobes = self.pretravel_lobes
        if isinstance(lobes, bool) or not isinstance(lobes, (int, np.integer)) or not (
                0 <= int(lobes) <= 12):
            raise ValueError(f'pretravel_lobes must be an integer 0..12, got {lobes!r}')
        if self.pretravel_mean >= self.tip_radius:
            raise ValueError(f'pretravel_mean ({self.pretravel_mean!r} m) must be smaller than '
                             f'tip_radius ({self.tip_radius!r} m)')

    @classmethod
    def ideal(cls, **changes: Any) -> TouchProbe:
        """The probe without errors (no pretravel, no repeatability), other values as given."""
        return cls(**{'pretravel_amplitude': 0.0, 'pretravel_mean': 0.0,
                      'repeatability_sigma': 0.0, **changes})

    @property
    def effective_tip_radius(self) -> float:
        """Qualified tip radius, m: ``tip_radius - pretravel_mean`` (what compensation uses)."""
        return self.tip_radius - self.pretravel_mean

    @property
    def search_length(self) -> float:
        """Longest travel of a search from the approach point, m."""
        return self.approach_distance + self.search_distance

    def _directions(self, directions: Any) -> FloatArray:
        d = np.asarray(directions, dtype=float)
        if d.ndim == 1:
            d = d[None, :]
        if d.ndim != 2 or d.shape[1] != 3 or not np.isfinite(d).all():
            raise ValueError(f'directions must be finite, shape (N, 3), got {d.shape}')
        norm = np.linalg.norm(d, axis=1)
        if not (norm > 0.0).all():
            raise ValueError('directions must be non-zero')
        return np.asarray(d / norm[:, None])

    def pretravel(self, directions: Any) -> FloatArray:
        """Deterministic pretravel (N,) m for search directions (N, 3): mean plus lobing."""
        d = self._directions(directions)
        h = np.hypot(d[:, 0], d[:, 1])
        az = np.arctan2(d[:, 1], d[:, 0])
        return np.asarray(self.pretravel_mean + self.pretravel_amplitude * h
                          * np.cos(self.pretravel_lobes * (az - self.pretravel_phase)))

    def trigger_offsets(self, directions: Any, rng: np.random.Generator) -> FloatArray:
        """Extra travel (N,) m beyond the true touch at which the trigger latches.

        Parameters
        ----------
        directions : (N, 3) array_like
            Search directions (into the material).
        rng : numpy.random.Generator
            Draws the repeatability (one standard normal per direction).
        """
        p = self.pretravel(directions)
        return np.asarray(p + self.repeatability_sigma * rng.standard_normal(p.shape[0]))

    def contact_variance(self, directions: Any) -> FloatArray:
        """Stated variance (N,) m^2 of the probe along each search direction (after
        qualification): ``(A h)^2 / 3 + sigma^2``."""
        d = self._directions(directions)
        h = np.hypot(d[:, 0], d[:, 1])
        return np.asarray((self.pretravel_amplitude * h) ** 2 / 3.0
                          + self.repeatability_sigma ** 2)

    def contact_covariance(self, directions: Any) -> FloatArray:
        """The probe's part of the contact covariance (N, 3, 3) m^2: variance along ``d``.

        Lobing: rectangular over ``+-A h`` (variance ``(A h)^2 / 3``); repeatability:
        normal, ``sigma``. The mean pretravel is absorbed by qualification.
        """
        d = self._directions(directions)
        var = self.contact_variance(d)
        return np.asarray(var[:, None, None] * d[:, :, None] * d[:, None, :])

    def approach_points(self, points: Any, normals: Any) -> FloatArray:
        """Approach ball-centre positions (N, 3) m: ``p + n (tip_radius + approach_distance)``."""
        p, n = _points_normals(points, normals)
        return np.asarray(p + n * (self.tip_radius + self.approach_distance))


def _points_normals(points: Any, normals: Any) -> tuple[FloatArray, FloatArray]:
    p = np.asarray(points, dtype=float)
    n = np.asarray(normals, dtype=float)
    if p.ndim == 1:
        p = p[None, :]
    if n.ndim == 1:
        n = n[None, :]
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != n.shape:
        raise ValueError(f'nominal points {p.shape} and normals {n.shape} must both be (N, 3)')
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise ValueError('nominal points and normals must be finite')
    norm = np.linalg.norm(n, axis=1)
    if not (np.abs(norm - 1.0) <= 1e-6).all():
        i = int(np.argmax(np.abs(norm - 1.0)))
        raise ValueError(f'normals must be unit vectors; row {i} has norm {norm[i]!r}')
    return p, n / norm[:, None]


@dataclass(frozen=True)
class ProbingResult:
    """Result of :func:`simulate_probing` (cmm_frame, m).

    Attributes
    ----------
    legs : (N, 3) float
        Latched leg readings of the true machine (NaN rows where no contact).
    found : (N,) bool
        A contact (outcome 0).
    directions : (N, 3) float
        Search directions (unit, into the material: minus the nominal normals).
    true_centres : (N, 3) float
        Ball centre at the true geometric touch (NaN where none).
    true_contacts : (N, 3) float
        The touched point of the true surface: ``true_centre - tip_radius * true_normal``.
    outcome : (N,) int
        :data:`OUTCOMES` code: 0 contact, 1 surface_not_found, 2 collision.
    latched_centres : (N, 3) float
        True ball centre when the trigger latched: ``true_centre + offset * direction``.
    true_normals : (N, 3) float
        True outward surface normal at the touch.
    offsets : (N,) float
        Trigger offset beyond the true touch (pretravel + repeatability), m.
    """

    legs: FloatArray
    found: BoolArray
    directions: FloatArray
    true_centres: FloatArray
    true_contacts: FloatArray
    outcome: Int64Array
    latched_centres: FloatArray
    true_normals: FloatArray
    offsets: FloatArray

    @property
    def n_not_found(self) -> int:
        """Points whose search found no surface."""
        return int((self.outcome == SURFACE_NOT_FOUND).sum())

    @property
    def n_collisions(self) -> int:
        """Points refused as collisions."""
        return int((self.outcome == COLLISION).sum())


def _goto_segments(prev: FloatArray, target: FloatArray,
                   clearance_z: float | None) -> list[tuple[FloatArray, FloatArray]]:
    if clearance_z is None:
        return [(prev, target)]
    up = prev.copy()
    up[:, 2] = clearance_z
    over = target.copy()
    over[:, 2] = clearance_z
    return [(prev, up), (up, over), (over, target)]


def _goto_collides(workpiece: Workpiece, prev: FloatArray, target: FloatArray, r: float,
                   clearance_z: float | None) -> BoolArray:
    out = np.zeros(prev.shape[0], dtype=bool)
    for a, b in _goto_segments(prev, target, clearance_z):
        out |= path_collides(workpiece, a, b, r)
    return out


@dataclass(frozen=True)
class ProbingPlan:
    """The geometric part of a probing run (no machine, no randomness), see :func:`plan_probing`.

    Attributes
    ----------
    points, normals : (N, 3) float
        Nominal surface points (m) and their outward unit normals.
    directions : (N, 3) float
        Search directions (``-normals``).
    approach : (N, 3) float, m
        Approach ball-centre positions.
    travel : (N,) float, m
        Search travel from the approach point to the true touch (NaN: none).
    true_normals : (N, 3) float
        True outward surface normals at the touches (NaN rows where none).
    outcome : (N,) int
        :data:`OUTCOMES` code.
    tip_radius : float, m
    """

    points: FloatArray
    normals: FloatArray
    directions: FloatArray
    approach: FloatArray
    travel: FloatArray
    true_normals: FloatArray
    outcome: Int64Array
    tip_radius: float

    @property
    def true_centres(self) -> FloatArray:
        """Ball centres at the true touches (N, 3) m, NaN rows unless outcome 0."""
        ok = (self.outcome == CONTACT)[:, None]
        return np.where(ok, self.approach + np.nan_to_num(self.travel)[:, None] * self.directions,
                        np.nan)


def plan_probing(workpiece: Workpiece, nominal_points: Any, nominal_normals: Any,
                 probe: TouchProbe, *, start: Any | None = None,
                 clearance_z: float | None = None) -> ProbingPlan:
    """Approach, search and collision checks of probing points on the true workpiece.

    Point after point: GoTo the approach point (refused as a collision if the approach
    point is in material or the GoTo would touch material), search along ``-normal`` for
    up to ``probe.search_length``, retract to ``touch - retract_distance * direction`` (a
    miss: from the search end). A refused point leaves the probe where it was. The motion
    is the commanded one (the machine's errors enter through its readings,
    :func:`simulate_probing`), so the plan holds for every machine and every draw of the
    probe's errors.

    Parameters
    ----------
    workpiece : Workpiece
        The true workpiece (cmm_frame).
    nominal_points : (N, 3) array_like, m
    nominal_normals : (N, 3) array_like
        Outward unit normals.
    probe : TouchProbe
    start : (3,) array_like, m, optional
        Ball-centre position before the first point; None: the GoTo to the first approach
        point is not checked (only the approach point itself).
    clearance_z : float, m, optional
        None: straight GoTos from the previous position (the previous retract point). A
        value: GoTos via the clearance height ``z = clearance_z`` (up, across, down; z
        points away from the frame, so a clearance above the part has a smaller z).

    Returns
    -------
    ProbingPlan
    """
    pts, nrm = _points_normals(nominal_points, nominal_normals)
    if clearance_z is not None:
        clearance_z = _check('clearance_z', clearance_z, 0.0, 10.0, open_lo=True)
    n = pts.shape[0]
    r = probe.tip_radius
    direction = -nrm
    approach = probe.approach_points(pts, nrm)
    res = touch(workpiece, approach, direction, r, probe.search_length)
    travel = np.where(res.found, res.travel, probe.search_length)
    retract = approach + (travel - probe.retract_distance)[:, None] * direction
    outcome = np.where(res.found, CONTACT, SURFACE_NOT_FOUND).astype(np.int64)
    app_in = workpiece.distance(approach) <= r
    prev = np.empty_like(approach)
    if n:
        prev[1:] = retract[:-1]
        prev[0] = approach[0] if start is None else _start(start)
    goto = _goto_collides(workpiece, prev, approach, r, clearance_z)
    if start is None and n:
        goto[0] = False
    if (app_in | goto).any():  # after a refused point the probe is still where it was
        position = prev[0].copy()
        first = True
        for i in range(n):
            hit = False
            if not first or start is not None:
                hit = bool(_goto_collides(workpiece, position[None], approach[i:i + 1], r,
                                          clearance_z)[0])
            if app_in[i] or hit:
                outcome[i] = COLLISION
                continue
            first = False
            position = retract[i].copy()
    ok = outcome == CONTACT
    return ProbingPlan(points=pts, normals=nrm, directions=direction, approach=approach,
                       travel=np.where(ok, res.travel, np.nan),
                       true_normals=np.where(ok[:, None], res.normal, np.nan), outcome=outcome,
                       tip_radius=r)


def simulate_probing(workpiece: Workpiece, true_geometry: Geometry, nominal_points: Any,
                     nominal_normals: Any, probe: TouchProbe, rng: np.random.Generator, *,
                     noise_sigma: float = 1e-9, quantum: float = PICOMETRE,
                     start: Any | None = None, clearance_z: float | None = None,
                     plan: ProbingPlan | None = None) -> ProbingResult:
    """Probe nominal points on a workpiece with the true machine, point after point.

    Parameters
    ----------
    workpiece : Workpiece
        The true workpiece (cmm_frame).
    true_geometry : Geometry
        The true machine: the trigger latches its leg readings
        (:func:`cmm_ros.core.simulation.simulator.measure_legs`).
    nominal_points : (N, 3) array_like, m
        Nominal surface points.
    nominal_normals : (N, 3) array_like
        Their outward unit normals; the search runs along ``-normal``.
    probe : TouchProbe
    rng : numpy.random.Generator
        Draws the trigger offsets (N standard normals, first) and the reading noise.
    noise_sigma : float, m
        Interferometer reading noise per leg (>= 0).
    quantum : float, m
        Reading resolution.
    start, clearance_z
        The path between points (:func:`plan_probing`).
    plan : ProbingPlan, optional
        The result of :func:`plan_probing` for these points, workpiece and probe (reuse it
        across machines and draws: the geometry is the costly part); checked against the
        points, normals and tip radius.

    Returns
    -------
    ProbingResult
        Per point: the latched legs (NaN rows unless outcome 0), the outcome, the true
        touch. A collision refuses the point and leaves the probe where it was.
    """
    if plan is None:
        plan = plan_probing(workpiece, nominal_points, nominal_normals, probe, start=start,
                            clearance_z=clearance_z)
    else:
        pts, nrm = _points_normals(nominal_points, nominal_normals)
        if (pts.shape != plan.points.shape or not np.array_equal(pts, plan.points)
                or not np.allclose(nrm, plan.normals, rtol=0.0, atol=1e-12)
                or plan.tip_radius != probe.tip_radius):
            raise ValueError('plan was made for other points, normals or tip radius')
    n = plan.points.shape[0]
    r = plan.tip_radius
    direction = plan.directions
    offsets = probe.trigger_offsets(direction, rng)
    ok = plan.outcome == CONTACT
    true_centres = plan.true_centres
    latched = np.where(ok[:, None], true_centres + offsets[:, None] * direction, np.nan)
    legs = np.full((n, 3), np.nan)
    if ok.any():
        legs[ok] = measure_legs(latched[ok], true_geometry, rng, noise_sigma=noise_sigma,
                                quantum=quantum)
    return ProbingResult(legs=legs, found=ok, directions=direction, true_centres=true_centres,
                         true_contacts=true_centres - r * plan.true_normals,
                         outcome=plan.outcome.copy(), latched_centres=latched,
                         true_normals=plan.true_normals, offsets=offsets)


def _start(start: Any) -> FloatArray:
    s = np.asarray(start, dtype=float)
    if s.shape != (3,) or not np.isfinite(s).all():
        raise ValueError(f'start must be 3 finite numbers (m), got {start!r}')
    return s
