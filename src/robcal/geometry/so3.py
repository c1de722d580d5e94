"""SO(3): skew matrices, exponential and logarithm, on :class:`scipy.spatial.transform.Rotation`.

Every function takes a single value or a stack with leading axes, like ``Rotation``: a rotation
vector ``(..., 3)`` (radians, axis × angle) maps to rotation matrices ``(..., 3, 3)`` and back.
A rotation matrix ``R`` turns vectors actively: ``v' = R v``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from robcal.errors import SolverError

#: The array type of every float computation in robcal (mm, rad, ...).
FloatArray = NDArray[np.float64]

#: Largest |RᵀR − I| entry accepted for a rotation matrix.
ORTHO_TOL = 1e-6


def as_rotation_matrix(r: ArrayLike, *, what: str = "rotation") -> FloatArray:
    """``r`` as a float array of proper rotation matrices ``(..., 3, 3)``; raises
    :class:`~robcal.errors.SolverError` naming ``what`` if it is not one (shape, non-finite
    entries, RᵀR ≠ I beyond :data:`ORTHO_TOL`, or det < 0)."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape == (3, 3):  # the common case, kept cheap: Pose() runs it every controller cycle
        if not np.all(np.isfinite(m)):
            raise SolverError(f"{what}: matrix has non-finite entries")
        if np.abs(m.T @ m - np.eye(3)).max() > ORTHO_TOL or np.linalg.det(m) < 0.0:
            raise SolverError(f"{what}: not a proper rotation (RᵀR ≠ I or det < 0)")
        return m
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise SolverError(f"{what}: expected a 3×3 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise SolverError(f"{what}: matrix has non-finite entries")
    if m.size and (np.abs(np.swapaxes(m, -1, -2) @ m - np.eye(3)).max() > ORTHO_TOL
                   or np.any(np.linalg.det(m) < 0.0)):
        raise SolverError(f"{what}: not a proper rotation (RᵀR ≠ I or det < 0)")
    return m


def skew(v: ArrayLike) -> FloatArray:
    """The cross-product matrices ``[v]×`` of vectors ``(..., 3)``: ``[v]× w = v × w``."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise SolverError(f"skew: expected vectors of length 3, got shape {a.shape}")
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 1] = -a[..., 2]
    out[..., 0, 2] = a[..., 1]
    out[..., 1, 0] = a[..., 2]
    out[..., 1, 2] = -a[..., 0]
    out[..., 2, 0] = -a[..., 1]
    out[..., 2, 1] = a[..., 0]
    return out


def exp_so3(omega_rad: ArrayLike) -> FloatArray:
    """Rotation matrices ``exp([ω]×)`` of rotation vectors ``(..., 3)`` (radians)."""
    w = np.asarray(omega_rad, dtype=np.float64)
    if w.shape[-1:] != (3,):
        raise SolverError(f"exp_so3: expected rotation vectors of length 3, got shape {w.shape}")
    m: FloatArray = Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(*w.shape[:-1], 3, 3)
    return m


def log_so3(r: ArrayLike) -> FloatArray:
    """Rotation vectors ``(..., 3)`` (radians, angle in [0, π]) of rotation matrices
    ``(..., 3, 3)``. The matrices are not checked; use :func:`as_rotation_matrix` first where
    input is untrusted.

    A stack goes through scipy (``Rotation.from_matrix(...).as_rotvec()``, which projects a
    slightly non-orthogonal matrix onto the nearest rotation). One matrix takes the closed form,
    ``θ = atan2(|w|/2, (tr R − 1)/2)`` with ``w = vee(R − Rᵀ)``, the axis from the symmetric part
    within 1e-6 rad of π: the same vector to rounding, without scipy's per-call cost (the IK
    calls it in every iteration, inside the mock controller's cycle).
    """
    m = np.asarray(r, dtype=np.float64)
    if m.shape == (3, 3):
        return _log_one(m)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise SolverError(f"log_so3: expected 3×3 matrices, got shape {m.shape}")
    v: FloatArray = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec().reshape(*m.shape[:-2], 3)
    return v


def _log_one(r: FloatArray) -> FloatArray:
    cos_t = max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_t = 0.5 * float(np.linalg.norm(w))
    theta = math.atan2(sin_t, cos_t)
    if theta < 1e-12:
        out: FloatArray = 0.5 * w
        return out
    if math.pi - theta < 1e-6:
        # near π: the axis from the symmetric part, its sign from w
        m = (r + r.T) / 2.0 - cos_t * np.eye(3)
        k = int(np.argmax(np.diag(m)))
        axis = m[:, k] / math.sqrt(max(float(m[k, k]) * (1.0 - cos_t), 1e-300))  # = (1 − cos θ) a aᵀ
        if float(np.dot(axis, w)) < 0.0:
            axis = -axis
        near_pi: FloatArray = axis * theta
        return near_pi
    res: FloatArray = w * (theta / (2.0 * sin_t))
    return res


def rotation_angle_rad(r: ArrayLike) -> float:
    """Angle of one rotation matrix, in [0, π] radians."""
    return float(np.linalg.norm(log_so3(r)))


def rotations_about_axes(axes: ArrayLike, angles_rad: ArrayLike) -> FloatArray:
    """Rotations by ``angles_rad`` (n,) about unit ``axes`` (n, 3), shape (n, 3, 3).

    Rodrigues, ``R = I + sin θ [a]× + (1 − cos θ) [a]×²``, in plain numpy: the same matrices as
    ``exp_so3(axes · angles)`` (to rounding) without scipy's per-call cost, for the hot paths
    (a robot's joints in forward kinematics, run every controller cycle). The axes must be unit
    vectors; they are not normalised here.
    """
    k1 = skew(axes)
    th = np.asarray(angles_rad, dtype=np.float64)
    c, s = np.cos(th), np.sin(th)
    out: FloatArray = np.eye(3) + s[..., None, None] * k1 + (1.0 - c)[..., None, None] * (k1 @ k1)
    return out


def rotation_about(axis: ArrayLike, angle_rad: float) -> FloatArray:
    """Rotation matrix turning by ``angle_rad`` (right hand) about ``axis`` (normalised here);
    Rodrigues in scalar arithmetic (cheap enough for closed-form IK)."""
    x, y, z = (float(c) for c in np.asarray(axis, dtype=np.float64).reshape(3))
    n = math.sqrt(x * x + y * y + z * z)
    if not n > 0.0:
        raise SolverError("rotation_about: the axis has zero length")
    if n != 1.0:
        x, y, z = x / n, y / n, z / n
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    v = 1.0 - c
    return np.array([
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ])


def rot_x(angle_rad: float) -> FloatArray:
    """Elementary rotation about x by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> FloatArray:
    """Elementary rotation about y by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> FloatArray:
    """Elementary rotation about z by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
