"""The machines of a task Monte Carlo and the probe's qualified radius.

A configuration stands for a population of machines (:class:`MachinePopulation`):

* **before calibration** (a configuration without ``tolerance.covariance``): machines
  the way the simulator builds them, each of the 15 parameters uniform within its
  +-eps of the configured geometry (the sampler of
  :func:`cmm_ros.core.uncertainty.coverage.draw_deviations`, the distribution of
  :func:`~cmm_ros.core.simulation.simulator.draw_true_geometry`);
* **after calibration** (a file written by ``cmm calibrate --out``): the calibrated
  geometry plus deviations drawn from its posterior covariance ``tolerance.covariance``
  (multivariate normal, the sampler of
  :func:`cmm_ros.core.uncertainty.task.draw_parameter_deviations`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..arrays import FloatArray
from ..model.config import Tolerances
from ..model.geometry import Geometry
from ..model.machines import build_deviations as draw_deviations
from ..model.machines import machine_offsets
from ..uncertainty.task import draw_parameter_deviations

__all__ = ['BEFORE', 'AFTER', 'K', 'MachinePopulation', 'population_of', 'draw_machines',
           'effective_tip_radius']

#: Coverage factor of the stated expanded uncertainty.
K = 2.0
#: The labels of the two populations (:attr:`MachinePopulation.label`).
BEFORE, AFTER = 'before calibration', 'after calibration'


@dataclass(frozen=True)
class MachinePopulation:
    """The machines a configuration stands for.

    Attributes
    ----------
    geometry : Geometry
        What the CMM computes with (nominal or calibrated); the machines scatter about it.
    label : str
        :data:`BEFORE` or :data:`AFTER`.
    tolerances : Tolerances or None
        Before calibration: each parameter uniform within +-eps.
    covariance : (15, 15) float array or None
        After calibration: the posterior covariance (multivariate normal).
    """

    geometry: Geometry
    label: str
    tolerances: Tolerances | None = None
    covariance: FloatArray | None = None

    @property
    def parameter_covariance(self) -> FloatArray:
        """(15, 15) covariance of the drawn deviations (uniform: eps^2 / 3)."""
        if self.covariance is not None:
            return np.asarray(self.covariance, dtype=float)
        assert self.tolerances is not None
        return np.diag(np.asarray(self.tolerances.eps, dtype=float) ** 2 / 3.0)


def population_of(config: Any) -> MachinePopulation:
    """The population of a :class:`~cmm_ros.core.model.config.CmmConfig`.

    A configuration with ``tolerance.covariance`` (a calibrated file) stands for the
    machines after calibration; one without it for machines as built (before).
    """
    if config.covariance is not None:
        return MachinePopulation(config.geometry, AFTER,
                                 covariance=np.asarray(config.parameter_covariance))
    return MachinePopulation(config.geometry, BEFORE, tolerances=config.tolerances)


def draw_machines(population: MachinePopulation, n: int, rng: np.random.Generator
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Joint offsets ``a, b`` and leg zero offsets ``o`` of ``n`` machines, (n, 3) m each."""
    if population.covariance is not None:
        dev = draw_parameter_deviations(np.asarray(population.covariance, dtype=float), int(n),
                                        rng, 'normal')
    else:
        assert population.tolerances is not None
        dev = draw_deviations(population.tolerances, int(n), rng)
    return machine_offsets(population.geometry, dev)


def effective_tip_radius(probe: Any) -> float:
    """The qualified tip radius used for compensation, m.

    ``probe.effective_tip_radius`` when the probe model states it (the nominal radius
    less the mean pretravel absorbed by qualification), else ``probe.tip_radius``.
    """
    r = getattr(probe, 'effective_tip_radius', None)
    if callable(r):
        r = r()
    return float(probe.tip_radius if r is None else r)
