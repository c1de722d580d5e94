"""Instrument polar coordinates ↔ Cartesian, for laser trackers and total stations.

The Leica convention (GeoCOM, and the tracker frame of robcal): station at the origin, no
orientation, right-handed, z up. ``Hz`` is the horizontal direction, measured clockwise seen from
above, from the instrument's zero direction (+y, "north") towards +x ("east"), in [0, 2π); ``V``
is the zenith angle (0 = straight up, π/2 = horizontal), in [0, π]; ``d`` is the slope distance
(mm inside robcal; GeoCOM sends metres, converted in the driver). Face I. So

    x = d·sin V·sin Hz,   y = d·sin V·cos Hz,   z = d·cos V.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import SolverError
from robcal.geometry.so3 import FloatArray

_TWO_PI = 2.0 * math.pi


def polar_to_xyz(hz_rad: float, v_rad: float, distance_mm: float) -> FloatArray:
    """One (Hz, V, slope distance) → xyz (3,) in mm, tracker frame."""
    sv = math.sin(v_rad)
    return np.array([distance_mm * sv * math.sin(hz_rad), distance_mm * sv * math.cos(hz_rad),
                     distance_mm * math.cos(v_rad)])


def xyz_to_polar(xyz_mm: ArrayLike) -> tuple[float, float, float]:
    """One point (mm, tracker frame) → (Hz rad in [0, 2π), V rad in [0, π], slope distance mm).

    The instrument's own centre has no direction: raises :class:`~robcal.errors.SolverError`."""
    x, y, z = (float(c) for c in np.asarray(xyz_mm, dtype=np.float64).reshape(3))
    d = math.sqrt(x * x + y * y + z * z)
    if d == 0.0:
        raise SolverError("the instrument's own centre (0, 0, 0) has no polar direction")
    hz = math.atan2(x, y) % _TWO_PI
    v = math.atan2(math.hypot(x, y), z)
    return hz, v, d


def polar_to_xyz_many(hz_v_d: ArrayLike) -> FloatArray:
    """Rows (Hz rad, V rad, d mm), shape (..., 3) → xyz (..., 3) mm."""
    a = np.asarray(hz_v_d, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise SolverError(f"polar rows: expected (Hz, V, d) per row, got shape {a.shape}")
    hz, v, d = a[..., 0], a[..., 1], a[..., 2]
    sv = np.sin(v)
    out: FloatArray = np.stack([d * sv * np.sin(hz), d * sv * np.cos(hz), d * np.cos(v)], axis=-1)
    return out


def xyz_to_polar_many(xyz_mm: ArrayLike) -> FloatArray:
    """Points (..., 3) mm → rows (Hz rad in [0, 2π), V rad in [0, π], d mm), shape (..., 3)."""
    p = np.asarray(xyz_mm, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise SolverError(f"points: expected xyz per row, got shape {p.shape}")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    d = np.sqrt(x * x + y * y + z * z)
    if np.any(d == 0.0):
        raise SolverError("the instrument's own centre (0, 0, 0) has no polar direction")
    out: FloatArray = np.stack([np.arctan2(x, y) % _TWO_PI, np.arctan2(np.hypot(x, y), z), d], axis=-1)
    return out
