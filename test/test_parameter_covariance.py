"""ParameterCovariance: diagonal or full Lambda_p, validated once, diagonal never densified."""

from __future__ import annotations

import numpy as np
import pytest

from cmm_ros.core.model.config import (
    CmmConfig,
    ConfigError,
    ParameterCovariance,
    Tolerances,
    parse_parameter_covariance,
)
from cmm_ros.core.model.errormodel import (
    KinematicsModel,
    machine_covariance,
    output_covariance,
    validate_parameter_covariance,
)
from cmm_ros.core.model.geometry import Geometry, GeometryError
from cmm_ros.core.model.layout import LEGS, N_PARAMS

DESIGN = Geometry()
PTS = np.array([[0.0, 0.0, 0.4], [0.03, -0.02, 0.38], [-0.04, 0.05, 0.43]])


def _full() -> np.ndarray:
    rng = np.random.default_rng(3)
    a = rng.standard_normal((N_PARAMS, N_PARAMS)) * 1e-6
    return a @ a.T + np.diag(np.full(N_PARAMS, 1e-13))


def test_diagonal_from_variances_is_never_densified() -> None:
    var = Tolerances().sigma('rectangular') ** 2
    lam = ParameterCovariance.from_variances(var)
    assert lam.is_diagonal
    np.testing.assert_array_equal(lam.diagonal, var)
    model = KinematicsModel(DESIGN, lam, 1e-6)
    model.solve(np.array([[0.42, 0.43, 0.44]]))
    model.solve_into(np.array([[0.42, 0.43, 0.44]]), np.empty((1, 3)), np.empty((1, 6)))
    model.solve_one(0.42, 0.43, 0.44)
    output_covariance(PTS, DESIGN, lam)
    assert lam._matrix is None  # nobody asked for the dense form
    assert model.diagonal and model.lambda_p is lam
    with pytest.raises(ValueError, match='read-only'):
        lam.diagonal[0] = 1.0


def test_same_numbers_as_the_dense_matrix() -> None:
    var = Tolerances().sigma('normal', 3.0) ** 2
    lam = ParameterCovariance(var)
    dense = np.diag(var)
    assert ParameterCovariance(dense).is_diagonal           # found once, at construction
    np.testing.assert_array_equal(output_covariance(PTS, DESIGN, lam),
                                  output_covariance(PTS, DESIGN, dense))
    np.testing.assert_array_equal(lam.matrix, dense)
    np.testing.assert_array_equal(machine_covariance(DESIGN, lam),
                                  machine_covariance(DESIGN, dense))
    full = ParameterCovariance(_full())
    assert not full.is_diagonal
    np.testing.assert_array_equal(output_covariance(PTS, DESIGN, full),
                                  output_covariance(PTS, DESIGN, _full()))
    assert not KinematicsModel(DESIGN, full).diagonal


@pytest.mark.parametrize('value, match', [
    (np.ones(14), 'got'),
    ('x', 'numeric'),
    (np.r_[np.nan, np.ones(14)], 'finite'),
    (-np.ones(15), 'variance of l1 is negative'),
    (np.eye(15) + np.triu(np.full((15, 15), 0.1), 1), 'symmetric'),
    (np.eye(15) + 1.8 * np.diag(np.ones(14), 1) + 1.8 * np.diag(np.ones(14), -1),
     'positive semi-definite'),
])
def test_invalid_refused_at_construction(value, match) -> None:
    with pytest.raises(GeometryError, match=match):
        ParameterCovariance(value)
    with pytest.raises(GeometryError, match=match):
        validate_parameter_covariance(value)


def test_added_variances_keep_the_kind() -> None:
    noise = np.zeros(N_PARAMS)
    noise[LEGS] = 1e-18
    lam = ParameterCovariance(np.full(N_PARAMS, 1e-12)).with_added_variances(noise)
    assert lam.is_diagonal and lam.diagonal[0] == 1e-12 + 1e-18
    full = ParameterCovariance(_full()).with_added_variances(noise)
    assert not full.is_diagonal
    np.testing.assert_array_equal(full.matrix, _full() + np.diag(noise))
    with pytest.raises(GeometryError, match='>= 0'):
        lam.with_added_variances(-noise)


def test_config_carries_the_type() -> None:
    cfg = CmmConfig(convention='rectangular')
    assert cfg.lambda_p.is_diagonal
    np.testing.assert_array_equal(cfg.lambda_p.diagonal, cfg.sigma ** 2)
    np.testing.assert_array_equal(cfg.parameter_covariance, np.diag(cfg.sigma ** 2))
    full = cfg.with_covariance(_full())
    assert not full.lambda_p.is_diagonal
    np.testing.assert_allclose(full.covariance, _full(), rtol=0, atol=0)
    assert full.with_convention('normal').lambda_p is full.lambda_p   # not validated again
    assert parse_parameter_covariance(full.lambda_p) is full.lambda_p
    with pytest.raises(ConfigError, match='tolerance.covariance'):
        cfg.with_covariance(-np.eye(15))
