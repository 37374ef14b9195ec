"""The published covariance: one factory from the configuration to probe/pose.

``published_model`` (the kinematics node, ``cmm reprocess``; ``cmm session`` through the
node and the settings it records) must give the numbers the stack published before it
existed, bit for bit: the test rebuilds that earlier path inline (the dense 15 x 15
Lambda_p plus a dense reading-noise matrix, validated again by the model) and checks
both against an independent J (Lambda_p + N) J^T.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import cmm_ros.core.model.config as pc
from cmm_ros.bag.reprocess import recompute
from cmm_ros.core.model.config import (
    CmmConfig,
    ConfigError,
    ParameterCovariance,
    config_from_parameters,
)
from cmm_ros.core.model.config_file import load_config
from cmm_ros.core.model.errormodel import (
    DEFAULT_RANGE_MARGIN,
    KinematicsModel,
    jacobian,
    output_covariance,
    random_covariance,
)
from cmm_ros.core.model.geometry import Geometry
from cmm_ros.core.model.kinematics import inverse
from cmm_ros.core.model.kinematics_model import published_model, recorded_model
from cmm_ros.core.model.layout import LEGS, N_PARAMS
from cmm_ros.core.model.noise import NoiseError, reading_noise_variances

ROOT = Path(__file__).resolve().parents[1]
PTS = np.array([[0.0, 0.0, 0.4], [0.012, -0.021, 0.41], [0.03, -0.02, 0.38],
                [-0.04, 0.05, 0.43], [0.05, 0.05, 0.45]])
NOISES = (0.0, 1e-9, 3e-9)
ON_LEGS = np.zeros(N_PARAMS, dtype=bool)
ON_LEGS[LEGS] = True


def _calibrated_file(tmp: Path) -> Path:
    """A parameters file with a full, correlated tolerance.covariance (as ``cmm calibrate
    --out`` writes one): 0.6 of the tolerances' sigmas, random correlations."""
    base = load_config(ROOT / 'config' / 'cmm.yaml')
    a = np.random.default_rng(7).standard_normal((N_PARAMS, N_PARAMS))
    corr = 0.5 * np.eye(N_PARAMS) + 0.5 * (a @ a.T) / N_PARAMS
    d = 1.0 / np.sqrt(np.diag(corr))
    s = 0.6 * base.sigma
    path = tmp / 'calibrated.yaml'
    path.write_text(base.with_covariance(corr * np.outer(d, d) * np.outer(s, s)).to_yaml())
    return path


@pytest.fixture(scope='module')
def configs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, CmmConfig]:
    cal = load_config(_calibrated_file(tmp_path_factory.mktemp('cal')))
    assert cal.covariance is not None and not cal.lambda_p.is_diagonal
    return {'default': load_config(ROOT / 'config' / 'cmm.yaml'), 'source': CmmConfig(),
            'calibrated': cal}


def _earlier_model(cfg: CmmConfig, noise: float, margin: float) -> KinematicsModel:
    """The construction before the factory: dense Lambda_p + dense noise, validated again."""
    dense_noise = np.zeros((N_PARAMS, N_PARAMS))
    dense_noise[[0, 1, 2], [0, 1, 2]] = noise ** 2
    return KinematicsModel(cfg.geometry, cfg.parameter_covariance + dense_noise, margin)


@pytest.mark.parametrize('name', ['default', 'source', 'calibrated'])
@pytest.mark.parametrize('noise', NOISES)
def test_factory_gives_the_earlier_numbers_bit_for_bit(configs, name, noise) -> None:
    cfg = configs[name]
    legs = inverse(PTS, cfg.geometry)
    new = published_model(cfg, noise_sigma=noise, range_margin=DEFAULT_RANGE_MARGIN)
    old = _earlier_model(cfg, noise, DEFAULT_RANGE_MARGIN)
    assert new.diagonal == old.diagonal == cfg.lambda_p.is_diagonal
    p_new, c_new, s_new = new.solve(legs)
    p_old, c_old, s_old = old.solve(legs)
    assert (s_new == 0).all()
    assert c_new.tobytes() == c_old.tobytes() and p_new.tobytes() == p_old.tobytes()
    outs = []
    for m in (new, old):
        pts, cov = np.empty((len(legs), 3)), np.empty((len(legs), 6))
        m.solve_into(legs, pts, cov)
        outs.append(cov)
    assert outs[0].tobytes() == outs[1].tobytes()
    for row in legs:
        assert new.solve_one(*row) == old.solve_one(*row)
    # and both are J (Lambda_p + N) J^T, written out independently
    lam = cfg.parameter_covariance + np.diag(np.where(ON_LEGS, noise ** 2, 0.0))
    jac = jacobian(PTS, cfg.geometry)
    np.testing.assert_allclose(c_new, jac @ lam @ np.swapaxes(jac, 1, 2), rtol=1e-11,
                               atol=1e-12 * np.abs(c_new).max())
    # the systematic and random parts (the node's diagnostics) add up to the published one
    np.testing.assert_allclose(output_covariance(PTS, cfg.geometry, new.systematic)
                               + random_covariance(PTS, cfg.geometry, noise), c_new,
                               rtol=1e-11, atol=1e-12 * np.abs(c_new).max())


@pytest.mark.parametrize('name', ['default', 'calibrated'])
def test_built_once_validated_once_mapped_once(configs, name, monkeypatch) -> None:
    maps: list[int] = []
    real = pc._machine_form
    monkeypatch.setattr(pc, '_machine_form', lambda g, m: maps.append(1) or real(g, m))
    checks: list[int] = []
    real_check = ParameterCovariance._init_matrix
    monkeypatch.setattr(ParameterCovariance, '_init_matrix',
                        lambda self, arr: checks.append(1) or real_check(self, arr))
    cfg = config_from_parameters(configs[name].to_parameters())
    full = not cfg.lambda_p.is_diagonal
    assert len(checks) == (1 if full else 0)  # tolerance.covariance: checked once, as parsed
    # a full covariance is mapped by the plausibility check (with the tolerances' prior)
    assert len(maps) == (2 if full else 0)

    def no_validation(self, value):  # noqa: ANN001
        raise AssertionError('Lambda_p validated again on the published path')
    monkeypatch.setattr(ParameterCovariance, '__init__', no_validation)
    model = published_model(cfg, noise_sigma=1e-9)
    legs = inverse(PTS, cfg.geometry)
    model.solve(legs)
    model.solve_into(legs, np.empty((len(legs), 3)), np.empty((len(legs), 6)))
    model.solve_one(*legs[0])
    output_covariance(PTS, cfg.geometry, model.systematic)  # the node's diagnostics
    assert model.systematic is cfg.lambda_p                   # the config's own object
    assert model.lambda_p.is_diagonal != full                 # the noise keeps the kind
    assert len(maps) == (2 if full else 0)                    # the 9 x 9 form: not again
    if not full:
        assert model.lambda_p._matrix is None                 # never densified


@pytest.mark.parametrize('seed', range(4))
def test_kept_machine_form_carries_the_noise_exactly(seed) -> None:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((N_PARAMS, N_PARAMS)) * 1e-6
    lam = a @ a.T
    geometry = Geometry(frame_radius=tuple(0.288 + rng.uniform(-1e-3, 1e-3, 3)),
                        platform_angle=tuple(np.array(Geometry().platform_angle)
                                             + rng.uniform(-1e-2, 1e-2, 3)))
    kept = ParameterCovariance(lam)
    kept.machine_form(geometry)
    noise = reading_noise_variances(float(rng.uniform(1e-10, 1e-8)))
    carried = kept.with_added_variances(noise).machine_form(geometry)
    fresh = ParameterCovariance(lam + np.diag(noise)).machine_form(geometry)
    assert carried.tobytes() == fresh.tobytes()
    # variances off the leg slots change more than the o_i diagonal: made anew
    other = np.full(N_PARAMS, 1e-14)
    np.testing.assert_array_equal(kept.with_added_variances(other).machine_form(geometry),
                                  ParameterCovariance(lam + np.diag(other)).machine_form(geometry))
    # another geometry: made anew
    assert kept.machine_form(Geometry()).tobytes() == \
        ParameterCovariance(lam).machine_form(Geometry()).tobytes()


def test_noise_goes_through_one_method(configs) -> None:
    cfg = configs['calibrated']
    model = published_model(cfg, noise_sigma=2e-9)
    expect = cfg.lambda_p.with_reading_noise(2e-9)
    assert model.lambda_p.matrix.tobytes() == expect.matrix.tobytes()
    np.testing.assert_array_equal(model.lambda_p.diagonal,
                                  cfg.lambda_p.diagonal + np.where(ON_LEGS, 4e-18, 0.0))
    assert published_model(cfg).lambda_p is cfg.lambda_p
    assert cfg.lambda_p.with_reading_noise(0.0) is cfg.lambda_p
    with pytest.raises(NoiseError, match='noise_sigma'):
        published_model(cfg, noise_sigma=-1e-9)
    with pytest.raises(NoiseError, match='samples'):
        cfg.lambda_p.with_reading_noise(1e-9, 0)
    with pytest.raises(ValueError, match='range_margin'):
        published_model(cfg, range_margin=float('nan'))


def test_recorded_settings_rebuild_the_model(configs) -> None:
    cfg = configs['calibrated']
    model = published_model(cfg, noise_sigma=3e-9, range_margin=2e-6)
    again = recorded_model(cfg, model.settings())
    legs = inverse(PTS, cfg.geometry)
    assert again.settings() == {'noise_sigma': 3e-9, 'range_margin': 2e-6}
    assert again.solve(legs)[1].tobytes() == model.solve(legs)[1].tobytes()
    # what cmm reprocess computes for the same readings
    r = recompute(np.arange(len(legs)), legs, cfg, 3e-9, 2e-6)
    assert r.covariance.tobytes() == model.solve(legs)[1].tobytes()
    # a recording without settings (older bags): no noise, the default margin
    assert recorded_model(cfg, None).settings() == {'noise_sigma': 0.0,
                                                    'range_margin': DEFAULT_RANGE_MARGIN}
    assert recorded_model(cfg, {'noise_sigma': 1e-9}).settings()['noise_sigma'] == 1e-9
    with pytest.raises(ConfigError, match='noise_sigma'):
        recorded_model(cfg, {'noise_sigma': 'loud'})
    with pytest.raises(NoiseError, match='noise_sigma'):
        recorded_model(cfg, {'noise_sigma': -1.0})


@pytest.mark.ros
def test_node_publishes_what_the_factory_builds(configs, ros_context) -> None:
    from rclpy.parameter import Parameter

    from cmm_ros.nodes.kinematics_node import KinematicsNode
    from cmm_ros.nodes.messages import joint_state
    cfg = configs['calibrated']
    node = KinematicsNode(context=ros_context, parameter_overrides=[
        *(Parameter(k, value=v) for k, v in cfg.to_parameters().items()),
        Parameter('noise_sigma', value=3e-9)])
    try:
        model = published_model(cfg, noise_sigma=3e-9)
        assert node.model.settings() == model.settings()
        for i, row in enumerate(inverse(PTS, cfg.geometry)):
            point, cov, _ = node.process(joint_state(1000 + i, row, [0, 0, 0]))
            status, p, c = model.solve_one(*row)
            xx, xy, xz, yy, yz, zz = c
            assert status == 0 and tuple(point) == p
            assert cov.tobytes() == np.array([[xx, xy, xz], [xy, yy, yz],
                                              [xz, yz, zz]]).tobytes()
    finally:
        node.destroy_node()
