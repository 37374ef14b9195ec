"""One measurement program run on a virtual machine, core only (no ROS).

:func:`simulate_run` is ``cmm measure --simulate``: the machine probes the planned
points of every feature on the workpiece's true surface with the touch probe, and the
CMM computes the tip centres with the geometry it believes. :func:`true_values` are the
characteristics the simulator knows to be true. :func:`probe_of_machine` and
:func:`part_of_machine` draw a coverage check's probe and part per machine seed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.geometry import Geometry
from .evaluation import measure
from .planning import Contacts, ideal_contacts, plan
from .program import Program
from .taskpopulation import effective_tip_radius

__all__ = ['STREAM_MEASURE', 'CLEARANCE', 'SimulatedRun', 'simulate_run', 'true_values',
           'probe_of_machine', 'part_of_machine']

#: Random stream of the probing of ``cmm measure --simulate`` (with the machine seed:
#: ``default_rng([seed, STREAM_MEASURE])``; the interferometer node uses [seed, 1], the
#: calibration 101-104).
STREAM_MEASURE = 201
#: Clearance of the moves between points above the highest approach point, m.
CLEARANCE = 5e-3


@dataclass(frozen=True)
class SimulatedRun:
    """One program run on a virtual machine (core only, no ROS).

    Attributes
    ----------
    contacts : dict of Contacts by feature name
        Tip centres computed with the model geometry (NaN rows: no contact).
    not_found : int
        Points whose search found no surface (outcome ``surface_not_found``).
    collisions : int
        Points refused because the move would drive the tip into material.
    true_centres : dict of (n, 3) float arrays, m
        Where the tip centres really were (NaN rows: no contact).
    clearance_z : float, m
        The clearance height of the moves between points.
    legs, outcomes : dict by feature name
        The latched readings (n, 3) m (NaN rows without contact) and the outcome codes
        (n,) of :mod:`cmm_ros.core.measure.probe` (what a live run records).
    """

    contacts: dict[str, Contacts]
    not_found: int
    collisions: int
    true_centres: dict[str, FloatArray]
    clearance_z: float
    legs: dict[str, FloatArray] = field(default_factory=dict)
    outcomes: dict[str, np.ndarray] = field(default_factory=dict)


def simulate_run(program: Program, workpiece: Any, true_geometry: Geometry, model: Geometry,
                 probe: Any, rng: np.random.Generator, *, noise_sigma: float = 1e-9,
                 part_frame: Any | None = None, clearance_z: float | None = None
                 ) -> SimulatedRun:
    """Probe every feature of ``program`` on ``workpiece`` with the virtual machine.

    The machine ``true_geometry`` probes the planned points feature by feature
    (:func:`~cmm_ros.core.measure.probe.simulate_probing`: GoTo via the clearance
    height, approach, search, the trigger latching the true machine's readings); the
    tip centres are computed from the latched readings with ``model`` (what the CMM
    believes) and compensated with the probe's effective (qualified) tip radius.

    Parameters
    ----------
    clearance_z : float, m, optional
        Height of the moves between points (z grows away from the frame, so "above the
        part" is a smaller z); default :data:`CLEARANCE` above the highest approach
        point of the program.
    """
    from ..model.kinematics import forward_masked
    from .probe import COLLISION, SURFACE_NOT_FOUND, simulate_probing
    r_comp = effective_tip_radius(probe)
    plans = plan(program, part_frame)
    if clearance_z is None:
        lift = float(probe.tip_radius) + float(getattr(probe, 'approach_distance', 1e-3))
        clearance_z = min(float((p.points[:, 2] + lift * p.normals[:, 2]).min())
                          for p in plans) - CLEARANCE
    contacts: dict[str, Contacts] = {}
    true: dict[str, FloatArray] = {}
    legs: dict[str, FloatArray] = {}
    outcomes: dict[str, np.ndarray] = {}
    missing = collided = 0
    for fp in plans:
        res = simulate_probing(workpiece, true_geometry, fp.points, fp.normals, probe, rng,
                               noise_sigma=noise_sigma, clearance_z=clearance_z)
        found = np.asarray(res.found, dtype=bool)
        outcome = np.asarray(res.outcome)
        missing += int((outcome == SURFACE_NOT_FOUND).sum())
        collided += int((outcome == COLLISION).sum())
        centres = np.full(fp.points.shape, np.nan)
        if found.any():
            pts, valid = forward_masked(np.asarray(res.legs, dtype=float)[found], model)
            centres[found] = np.where(valid[:, None], pts, np.nan)
        contacts[fp.name] = Contacts(centres, np.asarray(res.directions, dtype=float), r_comp)
        tc = np.asarray(res.true_centres, dtype=float).copy()
        tc[~found] = np.nan
        true[fp.name] = tc
        legs[fp.name] = np.where(found[:, None], np.asarray(res.legs, dtype=float), np.nan)
        outcomes[fp.name] = outcome.copy()
    return SimulatedRun(contacts, missing, collided, true, float(clearance_z), legs, outcomes)


def true_values(program: Program, workpiece: Any, tip_radius: float = 0.25e-3,
                geometry: Geometry | None = None) -> FloatArray:
    """(K,) the true values of the program's characteristics on ``workpiece`` (m or rad).

    Sizes, distances, steps and angles: the characteristics of the workpiece's own
    features (their geometric surfaces, sampled exactly:
    :func:`~cmm_ros.core.measure.planning.ideal_contacts`). One-sided characteristics
    (form, perpendicularity, parallelism): of the true surface (form error included)
    at the program's points, probed without any error (``geometry`` as the machine and
    its model, an ideal probe of ``tip_radius``, no noise) -- the form of the geometric
    features is 0 by construction, the part's is not.
    """
    from ..model.geometry import Geometry as _Geometry
    from .probe import TouchProbe
    con = ideal_contacts(workpiece, program, tip_radius)
    out = np.array([r.value for r in measure(program, con).results])
    if any(c.one_sided for c in program.characteristics):
        g = geometry if geometry is not None else _Geometry()
        run = simulate_run(program, workpiece, g, g, TouchProbe.ideal(tip_radius=tip_radius),
                           np.random.default_rng(0), noise_sigma=0.0)
        exact = np.array([r.value for r in measure(program, run.contacts).results])
        for k, c in enumerate(program.characteristics):
            if c.one_sided:
                out[k] = exact[k]
    return out


def probe_of_machine(probe: Any, seed: int) -> Any:
    """The probe of virtual machine ``seed`` in a coverage check: ``probe`` with its
    lobing phase drawn uniform in [-pi, pi) (stream ``[seed, STREAM_MEASURE + 2]``).

    The Monte Carlo states the lobing with an unknown phase (one draw per machine); a
    coverage check over machines must draw it the same way, or every machine would share
    one phase and the check would test one probe's fixed systematic error.
    """
    if not hasattr(probe, 'pretravel_phase'):
        return probe
    phase = np.random.default_rng([int(seed), STREAM_MEASURE + 2]).uniform(-math.pi, math.pi)
    return dataclasses.replace(probe, pretravel_phase=float(phase))


def part_of_machine(workpiece: Any, seed: int) -> Any:
    """The part measured on virtual machine ``seed`` in a coverage check: ``workpiece``
    with every feature's form at a lobing phase drawn uniform in [-pi, pi) and a
    roughness seed drawn (stream ``[seed, STREAM_MEASURE + 3]``), its geometric features
    (the truth of sizes and distances) unchanged.

    The task Monte Carlo states the part's form with an unknown phase against the
    sampling pattern (:mod:`.taskform`); a check of its coverage over machines measures
    a part of that stated form on each (one shared part would test its one fixed form
    error, as one shared probe phase would test one probe).
    """
    from .workpiece import Workpiece
    rng = np.random.default_rng([int(seed), STREAM_MEASURE + 3])
    out = []
    for f in workpiece.features:
        phase = float(rng.uniform(-math.pi, math.pi))
        rough = int(rng.integers(0, 2**32))
        if f.form.is_zero:
            out.append(f)
            continue
        form = dataclasses.replace(f.form, lobing_phase=phase, seed=rough)
        out.append(dataclasses.replace(f, form=form))
    return Workpiece(workpiece.name, tuple(out), getattr(workpiece, 'source', ''))
