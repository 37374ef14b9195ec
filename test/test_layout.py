"""The named layout of the 15 parameters (core.model.layout)."""

from __future__ import annotations

import numpy as np
import pytest

from cmm_ros.core.model import layout
from cmm_ros.core.model.config import Tolerances
from cmm_ros.core.model.geometry import Geometry


def test_canonical_order_and_groups() -> None:
    assert layout.N_PARAMS == 15
    assert layout.PARAMETER_NAMES == (
        'l1', 'l2', 'l3', 'Rp1', 'Rp2', 'Rp3', 'Rf1', 'Rf2', 'Rf3',
        'thp1', 'thp2', 'thp3', 'thf1', 'thf2', 'thf3')
    assert [g.slice for g in layout.GROUPS] == [slice(0, 3), slice(3, 6), slice(6, 9),
                                                 slice(9, 12), slice(12, 15)]
    assert layout.PLATFORM_RADII == slice(3, 6) and layout.FRAME_ANGLES == slice(12, 15)
    assert layout.PARAMETER_UNITS == ('m',) * 9 + ('rad',) * 6
    assert layout.PARAMETER_GROUPS['frame_radii'] == (6, 7, 8)
    for g in layout.GROUPS:
        assert [layout.index(n) for n in g.names] == list(g.indices)
        assert layout.group(g.key) is g and layout.group(g.symbol) is g
    assert layout.index('Rf2') == 7
    with pytest.raises(KeyError, match='Rf4'):
        layout.index('Rf4')
    with pytest.raises(KeyError, match='frame'):
        layout.group('frame')


def test_leg_blocks() -> None:
    assert layout.leg_block_indices(1) == (1, 4, 7, 10, 13)
    names = [layout.PARAMETER_NAMES[i] for i in layout.leg_block_indices(2)]
    assert names == [k + '3' for k in layout.LEG_PARAMETER_KINDS]
    with pytest.raises(ValueError):
        layout.leg_block_indices(3)


def test_vectors_follow_the_layout() -> None:
    g = Geometry(frame_radius=(0.28, 0.29, 0.3), platform_angle=(0.0, 2.1, 4.2))
    p = g.parameter_vector(legs=[0.4, 0.41, 0.42])
    assert p.shape == (layout.N_PARAMS,)
    np.testing.assert_array_equal(p[layout.LEGS], [0.4, 0.41, 0.42])
    np.testing.assert_array_equal(p[layout.FRAME_RADII], g.frame_radius)
    np.testing.assert_array_equal(p[layout.PLATFORM_ANGLES], g.platform_angle)
    t = Tolerances(frame_angle=(1e-6, 2e-6, 3e-6))
    for grp in layout.GROUPS:
        np.testing.assert_array_equal(t.eps[grp.slice], getattr(t, grp.key))
