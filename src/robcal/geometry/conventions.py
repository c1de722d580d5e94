"""Vendor rotation conventions, converted only at a driver boundary.

- KUKA A/B/C (degrees): ``R = Rz(A) · Ry(B) · Rx(C)`` (intrinsic Z-Y'-X''). A and C are returned
  in (−180°, 180°], B in [−90°, 90°]; at the gimbal lock (B = ±90°) only A ∓ C is defined and C
  is returned as 0.
- FANUC W/P/R (degrees): ``R = Rz(R) · Ry(P) · Rx(W)`` (fixed axes: W about X first, then P
  about Y, then R about Z): the same matrix as KUKA with C = W, B = P, A = R.
- UR rotation vector (radians): axis × angle, ``|r| ≤ π`` on output; UR positions are metres
  (see :meth:`robcal.geometry.Pose.from_ur`).
- ABB (and robcal) quaternions are (w, x, y, z), scalar first, unit norm, ``w ≥ 0`` on output.

Each ``*_to_matrix`` / ``matrix_to_*`` pair has a stacked twin (``…_many``) taking and returning
arrays with a leading axis, for trajectories and Monte Carlo draws.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from robcal.errors import SolverError
from robcal.geometry.so3 import FloatArray, as_rotation_matrix, exp_so3, log_so3

#: |cos B| below this is the KUKA gimbal lock (B = ±90°): A gets the whole of A ∓ C.
_GIMBAL_COS = 1e-9


# ---- KUKA A/B/C --------------------------------------------------------------------------------
def kuka_abc_deg_to_matrix_many(abc_deg: ArrayLike) -> FloatArray:
    """KUKA (A, B, C) in degrees, shape (..., 3) → rotation matrices (..., 3, 3)."""
    a = np.asarray(abc_deg, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise SolverError(f"KUKA A/B/C: expected 3 angles per row, got shape {a.shape}")
    m: FloatArray = Rotation.from_euler("ZYX", a.reshape(-1, 3), degrees=True).as_matrix()
    return m.reshape(*a.shape[:-1], 3, 3)


def matrix_to_kuka_abc_deg_many(r: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) → KUKA (A, B, C) in degrees, shape (..., 3)."""
    m = as_rotation_matrix(r)
    # atan2 rather than arcsin(-m[2,0]): arcsin loses half the digits next to B = ±90°
    cb = np.hypot(m[..., 0, 0], m[..., 1, 0])
    b = np.degrees(np.arctan2(-m[..., 2, 0], cb))
    lock = cb < _GIMBAL_COS
    a = np.where(lock, np.degrees(np.arctan2(-m[..., 0, 1], m[..., 1, 1])),
                 np.degrees(np.arctan2(m[..., 1, 0], m[..., 0, 0])))
    c = np.where(lock, 0.0, np.degrees(np.arctan2(m[..., 2, 1], m[..., 2, 2])))
    out: FloatArray = np.stack([a, b, c], axis=-1)
    return out


def kuka_abc_deg_to_matrix(a_deg: float, b_deg: float, c_deg: float) -> FloatArray:
    """KUKA A, B, C (degrees) → rotation matrix ``Rz(A)·Ry(B)·Rx(C)``."""
    return kuka_abc_deg_to_matrix_many([a_deg, b_deg, c_deg])


def matrix_to_kuka_abc_deg(r: ArrayLike) -> tuple[float, float, float]:
    """One rotation matrix → KUKA (A, B, C) in degrees (ranges and gimbal lock: module doc)."""
    m = as_rotation_matrix(r)
    if m.shape != (3, 3):
        raise SolverError(f"rotation: expected a 3×3 matrix, got shape {m.shape}")
    # scalar arithmetic, the same as the stacked twin's: this runs every RSI cycle
    cb = math.hypot(m[0, 0], m[1, 0])
    b = math.degrees(math.atan2(-m[2, 0], cb))
    if cb < _GIMBAL_COS:
        return math.degrees(math.atan2(-m[0, 1], m[1, 1])), b, 0.0
    return math.degrees(math.atan2(m[1, 0], m[0, 0])), b, math.degrees(math.atan2(m[2, 1], m[2, 2]))


# ---- FANUC W/P/R -------------------------------------------------------------------------------
def fanuc_wpr_deg_to_matrix(w_deg: float, p_deg: float, r_deg: float) -> FloatArray:
    """FANUC W, P, R (degrees) → rotation matrix ``Rz(R)·Ry(P)·Rx(W)``."""
    m: FloatArray = Rotation.from_euler("xyz", [w_deg, p_deg, r_deg], degrees=True).as_matrix()
    return m


def matrix_to_fanuc_wpr_deg(r: ArrayLike) -> tuple[float, float, float]:
    """Rotation matrix → FANUC (W, P, R) in degrees (KUKA's ranges with C=W, B=P, A=R)."""
    a, b, c = matrix_to_kuka_abc_deg(r)
    return c, b, a


# ---- UR rotation vector ------------------------------------------------------------------------
def rotvec_to_matrix(rotvec_rad: ArrayLike) -> FloatArray:
    """Rotation vector(s) (..., 3) in radians → rotation matrices (..., 3, 3)."""
    return exp_so3(rotvec_rad)


def matrix_to_rotvec(r: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) → rotation vectors (..., 3) in radians, angle in [0, π]."""
    return log_so3(as_rotation_matrix(r))


# ---- quaternions (w, x, y, z) ------------------------------------------------------------------
def quat_wxyz_to_matrix_many(q_wxyz: ArrayLike) -> FloatArray:
    """Unit quaternions (..., 4) as (w, x, y, z) → rotation matrices (..., 3, 3).

    A norm off 1 by more than 1e-6 is an error (a typo in a configured quaternion, not a
    rounding)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise SolverError(f"quaternion (w,x,y,z): expected 4 values, got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1)
    bad = ~np.isfinite(n) | (np.abs(n - 1.0) > 1e-6)
    if np.any(bad):
        worst = float(np.atleast_1d(n)[np.argmax(np.atleast_1d(bad))])
        raise SolverError(f"quaternion (w,x,y,z) must have unit norm, got |q| = {worst:.9g}")
    m: FloatArray = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix()
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat_wxyz_many(r: ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) → unit quaternions (..., 4) as (w, x, y, z), w ≥ 0."""
    m = as_rotation_matrix(r)
    xyzw = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()
    q: FloatArray = xyzw[:, [3, 0, 1, 2]]
    q = np.where(q[:, :1] < 0.0, -q, q)
    return q.reshape(*m.shape[:-2], 4)


def quat_wxyz_to_matrix(q_wxyz: ArrayLike) -> FloatArray:
    """One unit quaternion (w, x, y, z) → rotation matrix (norm check as the stacked twin)."""
    return quat_wxyz_to_matrix_many(np.asarray(q_wxyz, dtype=np.float64).reshape(4))


def matrix_to_quat_wxyz(r: ArrayLike) -> FloatArray:
    """One rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0."""
    return matrix_to_quat_wxyz_many(r)
