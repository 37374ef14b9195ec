"""Typing aliases of the core's numpy arrays (one home; shapes and units are in docstrings)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ['FloatArray', 'IntArray', 'Int64Array', 'BoolArray']

#: float64 arrays: positions (m), covariances (m^2), parameters.
FloatArray = NDArray[np.float64]
#: index arrays (numpy's native index type).
IntArray = NDArray[np.intp]
#: int64 arrays of codes and counts.
Int64Array = NDArray[np.int64]
#: masks.
BoolArray = NDArray[np.bool_]
