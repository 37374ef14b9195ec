"""Geometry, tolerances, presets and configuration files: validation errors name the value."""

import math

import numpy as np
import pytest

from cmm_ros.core import PRESETS, CmmConfig, Geometry, GeometryError, Tolerances, load_config
from cmm_ros.core.model.config import ConfigError, config_from_parameters
from cmm_ros.core.model.config_file import read_ros_parameters


@pytest.mark.parametrize('kwargs, match', [
    ({'frame_radius': (0.288, -0.1, 0.288)}, r'geometry.frame_radius\[1\] must be > 0'),
    ({'platform_radius': (0.0, 0.0575, 0.0575)}, r'geometry.platform_radius\[0\] must be > 0'),
    ({'l_min': 0.6}, 'l_min .* must be < geometry.l_max'),
    ({'l_min': math.nan}, 'geometry.l_min must be finite'),
    ({'frame_angle': (0.0, math.nan, 1.0)}, r'geometry.frame_angle\[1\] must be finite'),
    ({'frame_angle': (0.0, 0.0, math.pi)}, 'collinear'),
    ({'frame_radius': (0.288, 0.288)}, 'must have 3 values'),
])
def test_invalid_geometry_names_the_parameter(kwargs, match):
    with pytest.raises(GeometryError, match=match):
        Geometry(**kwargs)


def test_presets_match_the_source_table():
    assert set(PRESETS) == {'design', 'error-model', 'monte-carlo'}
    d = PRESETS['design']
    assert (d.frame_radius[0], d.platform_radius[0], d.l_min, d.l_max) == (0.288, 0.0575, 0.3, 0.55)
    assert PRESETS['error-model'].l_max == 0.433
    assert PRESETS['monte-carlo'].platform_radius[0] == 0.057
    np.testing.assert_allclose(d.frame_angle, np.radians([0, 120, 240]))


def test_default_tolerances_are_the_source_values():
    eps = Tolerances().eps
    np.testing.assert_allclose(eps[:3], 1e-6)
    np.testing.assert_allclose(eps[3:9], 2e-6)
    np.testing.assert_allclose(eps[9:], np.radians(0.0005))
    np.testing.assert_allclose(Tolerances().sigma(), eps / 3)
    np.testing.assert_allclose(Tolerances().sigma('rectangular'), eps / math.sqrt(3))
    with pytest.raises(GeometryError, match='k must be finite and > 0'):
        Tolerances().sigma('normal', k=0.0)
    with pytest.raises(GeometryError, match=r'tolerance.leg\[2\] must be >= 0'):
        Tolerances(leg=(1e-6, 1e-6, -1e-6))


def test_config_file_round_trip(tmp_path, repo):
    cfg = load_config(repo / 'config' / 'cmm.yaml')
    # the live stack's file: the source's design and tolerances, rectangular convention
    assert cfg == CmmConfig(convention='rectangular')
    out = tmp_path / 'x.yaml'
    out.write_text(CmmConfig(Geometry(l_max=0.5)).to_yaml())
    assert load_config(out).geometry.l_max == 0.5
    assert load_config(out, preset_name='error-model').geometry.l_max == 0.433


def test_malformed_config_gives_clear_errors(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**: {ros__parameters: {geometry.l_min: [1, 2}}')
    with pytest.raises(ConfigError, match='not valid YAML'):
        read_ros_parameters(bad)
    bad.write_text('/**: {ros__parameters: {geometry.l_min: 0.7}}')
    with pytest.raises(ConfigError, match=r'l_min .* must be < .*bad.yaml'):
        load_config(bad)
    with pytest.raises(ConfigError, match='cannot read'):
        load_config(tmp_path / 'missing.yaml')
    with pytest.raises(GeometryError, match='unknown geometry key'):
        config_from_parameters({'geometry.lmax': 0.5})
    with pytest.raises(GeometryError, match='unknown preset'):
        config_from_parameters({'preset': 'nope'})
    with pytest.raises(ConfigError, match='convention'):
        config_from_parameters({'tolerance.convention': 'triangular'})
