"""The named layout of the 15 geometric parameters (pure Python, no numpy needed).

Every 15-vector of the stack (Jacobian columns, parameter covariance rows, tolerances,
Monte Carlo draws) is ordered canonically as in the source: five groups of three, one
value per leg::

    index   0   1   2    3   4   5    6   7   8    9    10   11    12   13   14
    name    l1  l2  l3   Rp1 Rp2 Rp3  Rf1 Rf2 Rf3  thp1 thp2 thp3  thf1 thf2 thf3
    group   legs         platform_    frame_       platform_        frame_
                         radii        radii        angles           angles

Use the group slices (:data:`LEGS`, :data:`PLATFORM_RADII`, :data:`FRAME_RADII`,
:data:`PLATFORM_ANGLES`, :data:`FRAME_ANGLES`) and :func:`index` instead of literal
``3:6`` or ``15``; :data:`N_PARAMS` is the length.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TypeVar

__all__ = [
    'N_PARAMS',
    'N_LEGS',
    'ParameterGroup',
    'GROUPS',
    'LEGS',
    'PLATFORM_RADII',
    'FRAME_RADII',
    'PLATFORM_ANGLES',
    'FRAME_ANGLES',
    'PARAMETER_NAMES',
    'PARAMETER_UNITS',
    'PARAMETER_GROUPS',
    'LEG_PARAMETER_KINDS',
    'index',
    'group',
    'leg_block_indices',
    'lookup',
]

_T = TypeVar('_T')

#: Number of legs (and of values per parameter group).
N_LEGS = 3


@dataclass(frozen=True)
class ParameterGroup:
    """One group of three parameters (one per leg) in the canonical 15-vector.

    Attributes
    ----------
    name : str
        Group name, e.g. ``'platform_radii'`` (the budget's groups).
    symbol : str
        Per-leg symbol: parameter names are ``symbol + '1'`` .. ``symbol + '3'``.
    key : str
        Field of :class:`~cmm_ros.core.model.config.Tolerances` (and the ``tolerance.*``
        parameter) holding its +-eps; for the radii and angles also the field of
        :class:`~cmm_ros.core.model.geometry.Geometry` holding its nominal values.
    unit : str
        SI unit of the group's values.
    slice : slice
        Its place in the 15-vector.
    """

    name: str
    symbol: str
    key: str
    unit: str
    slice: slice

    @property
    def indices(self) -> tuple[int, int, int]:
        """The three canonical indices (leg 1, 2, 3)."""
        s = self.slice.start
        return (s, s + 1, s + 2)

    @property
    def names(self) -> tuple[str, str, str]:
        """The three parameter names (``l1 l2 l3``, ``Rp1 Rp2 Rp3``...)."""
        return (f'{self.symbol}1', f'{self.symbol}2', f'{self.symbol}3')


def _group(position: int, name: str, symbol: str, key: str, unit: str) -> ParameterGroup:
    start = N_LEGS * position
    return ParameterGroup(name, symbol, key, unit, slice(start, start + N_LEGS))


#: The five groups in canonical order.
GROUPS: tuple[ParameterGroup, ...] = (
    _group(0, 'legs', 'l', 'leg', 'm'),
    _group(1, 'platform_radii', 'Rp', 'platform_radius', 'm'),
    _group(2, 'frame_radii', 'Rf', 'frame_radius', 'm'),
    _group(3, 'platform_angles', 'thp', 'platform_angle', 'rad'),
    _group(4, 'frame_angles', 'thf', 'frame_angle', 'rad'),
)

#: Length of the canonical parameter vector.
N_PARAMS = N_LEGS * len(GROUPS)

#: Slices of the groups in the 15-vector.
LEGS, PLATFORM_RADII, FRAME_RADII, PLATFORM_ANGLES, FRAME_ANGLES = (g.slice for g in GROUPS)

#: Canonical order of the 15 parameters (Jacobian columns, covariance rows).
PARAMETER_NAMES: tuple[str, ...] = tuple(n for g in GROUPS for n in g.names)

#: SI unit of each canonical parameter.
PARAMETER_UNITS: tuple[str, ...] = tuple(g.unit for g in GROUPS for _ in range(N_LEGS))

#: Parameter groups used by the uncertainty budget: name -> canonical indices.
PARAMETER_GROUPS: dict[str, tuple[int, ...]] = {g.name: g.indices for g in GROUPS}

#: Per-leg parameter kinds, in the order used inside a leg block.
LEG_PARAMETER_KINDS: tuple[str, ...] = tuple(g.symbol for g in GROUPS)

_INDEX = {n: i for i, n in enumerate(PARAMETER_NAMES)}
_GROUP = {g.name: g for g in GROUPS} | {g.key: g for g in GROUPS} | {g.symbol: g for g in GROUPS}


def index(name: str) -> int:
    """Canonical index of a parameter (``'Rf2'`` -> 7).

    Raises
    ------
    KeyError
        For an unknown name (the message lists the known ones).
    """
    return lookup(_INDEX, name, lambda: KeyError(f'unknown parameter {name!r}; expected one '
                                                f'of {list(PARAMETER_NAMES)}'))


def group(name: str) -> ParameterGroup:
    """A group by its name (``'frame_radii'``), tolerance key (``'frame_radius'``) or
    symbol (``'Rf'``).

    Raises
    ------
    KeyError
        For an unknown name.
    """
    return lookup(_GROUP, name, lambda: KeyError(f'unknown parameter group {name!r}; expected '
                                                f'one of {[g.name for g in GROUPS]}'))


def lookup(table: Mapping[str, _T], name: str, error: Callable[[], Exception]) -> _T:
    """``table[name]``, or ``error()`` raised (without the KeyError as its context): the
    named-entry lookups of the model (parameters, groups, presets) with their own message."""
    try:
        return table[name]
    except KeyError:
        raise error() from None


def leg_block_indices(leg: int) -> tuple[int, int, int, int, int]:
    """Canonical indices of leg ``leg``'s five parameters (l, Rp, Rf, thp, thf).

    Parameters
    ----------
    leg : int
        Leg index 0, 1 or 2.

    Returns
    -------
    tuple of 5 int
        Indices into the canonical 15-vector.
    """
    if leg not in range(N_LEGS):
        raise ValueError(f'leg index must be 0, 1 or 2, got {leg!r}')
    i0, i1, i2, i3, i4 = (g.slice.start + leg for g in GROUPS)
    return (i0, i1, i2, i3, i4)
