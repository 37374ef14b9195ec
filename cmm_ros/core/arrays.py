"""Typing aliases of the core's numpy arrays (one home; shapes and units are in docstrings)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ['FloatArray', 'IntArray', 'Int64Array', 'BoolArray', 'as_float_array']

#: float64 arrays: positions (m), covariances (m^2), parameters.
FloatArray = NDArray[np.float64]
#: index arrays (numpy's native index type).
IntArray = NDArray[np.intp]
#: int64 arrays of codes and counts.
Int64Array = NDArray[np.int64]
#: masks.
BoolArray = NDArray[np.bool_]


def as_float_array(value: Any, what: str, error: type[Exception] = ValueError, *,
                   show: bool = True) -> FloatArray:
    """``value`` as a float64 array (no copy if it is one), or a domain error.

    Parameters
    ----------
    value : array_like
    what : str
        What the value is, for the message (``'points'``, ``'correlation matrix'``).
    error : exception type
        Raised as ``error('<what> must be numeric, got <value!r>')``, the conversion
        error chained; without ``, got ...`` if ``show`` is False (large matrices).
    """
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f'{what} must be numeric' + (f', got {value!r}' if show else '')) from exc
