"""The solver's array types and its one read-only array constructor."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robcal.geometry import FloatArray

BoolArray = NDArray[np.bool_]


def readonly(a: ArrayLike) -> FloatArray:
    """A float64 copy of ``a`` that cannot be written (the frozen results hold these)."""
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


__all__ = ["BoolArray", "FloatArray", "readonly"]
