"""Pose conventions, in one place, on :class:`scipy.spatial.transform.Rotation`.

Inside robcal a pose is a :class:`Pose`: a proper rotation matrix and a translation in
millimetres. A pose named ``a_from_b`` maps coordinates given in frame b into frame a
(``p_a = R p_b + t``). Vendor conventions are converted here and only used at driver
boundaries:

- KUKA A/B/C (degrees): ``R = Rz(A) · Ry(B) · Rx(C)`` (intrinsic Z-Y'-X'').
- FANUC W/P/R (degrees): ``R = Rz(R) · Ry(P) · Rx(W)`` (fixed axes X, then Y, then Z).
- UR rotation vector (radians): axis × angle, ``|r| <= pi``.
- Quaternions are (w, x, y, z), scalar first, normalised, ``w >= 0`` on output.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation  # type: ignore[import-untyped]

from robcal.errors import SolverError

FloatArray = NDArray[np.float64]

_ORTHO_TOL = 1e-6


def _as_rotation_matrix(r: ArrayLike, *, what: str = "rotation") -> FloatArray:
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3):
        raise SolverError(f"{what}: expected a 3×3 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise SolverError(f"{what}: matrix has non-finite entries")
    if np.abs(m.T @ m - np.eye(3)).max() > _ORTHO_TOL or np.linalg.det(m) < 0.0:
        raise SolverError(f"{what}: not a proper rotation (RᵀR ≠ I or det < 0)")
    return m


def skew(v: ArrayLike) -> FloatArray:
    """The 3×3 matrix [v]× with [v]× w = v × w."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(omega_rad: ArrayLike) -> FloatArray:
    """Rotation matrix exp([ω]×) of a rotation vector ω (radians)."""
    m: FloatArray = Rotation.from_rotvec(np.asarray(omega_rad, dtype=np.float64)).as_matrix()
    return m


def log_so3(r: ArrayLike) -> FloatArray:
    """Rotation vector (radians) of a rotation matrix."""
    v: FloatArray = Rotation.from_matrix(np.asarray(r, dtype=np.float64)).as_rotvec()
    return v


def rotation_angle_rad(r: ArrayLike) -> float:
    """Angle of a rotation matrix, in [0, π] radians."""
    return float(np.linalg.norm(log_so3(r)))


@dataclass(frozen=True)
class Pose:
    """A rigid transform: ``p_to = rotation @ p_from + translation_mm``.

    The frame names live in the variable name (``tracker_from_base``, ``base_from_flange``).
    """

    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    translation_mm: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = _as_rotation_matrix(self.rotation, what="Pose.rotation")
        t = np.asarray(self.translation_mm, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise SolverError("Pose.translation_mm has non-finite entries")
        r = r.copy()
        t = t.copy()
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation_mm", t)

    @staticmethod
    def identity() -> Pose:
        return Pose()

    @staticmethod
    def from_matrix(m: ArrayLike) -> Pose:
        """From a 4×4 homogeneous matrix (translation in mm)."""
        a = np.asarray(m, dtype=np.float64)
        if a.shape != (4, 4) or np.abs(a[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
            raise SolverError(f"expected a 4×4 homogeneous matrix, got shape {a.shape}")
        return Pose(a[:3, :3], a[:3, 3])

    @property
    def matrix(self) -> FloatArray:
        """The 4×4 homogeneous matrix (translation in mm)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_mm
        return m

    def inverse(self) -> Pose:
        rt = self.rotation.T
        return Pose(rt, -rt @ self.translation_mm)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(
            self.rotation @ other.rotation,
            self.rotation @ other.translation_mm + self.translation_mm,
        )

    def apply(self, points_mm: ArrayLike) -> FloatArray:
        """Map points (3,) or (n, 3) in mm from the source frame into the target frame."""
        p = np.asarray(points_mm, dtype=np.float64)
        out: FloatArray = p @ self.rotation.T + self.translation_mm
        return out

    # ---- vendor conventions -------------------------------------------------------------
    @staticmethod
    def from_kuka(x_mm: float, y_mm: float, z_mm: float, a_deg: float, b_deg: float, c_deg: float) -> Pose:
        return Pose(kuka_abc_deg_to_matrix(a_deg, b_deg, c_deg), np.array([x_mm, y_mm, z_mm]))

    def to_kuka(self) -> tuple[float, float, float, float, float, float]:
        """(X, Y, Z) in mm and (A, B, C) in degrees."""
        a, b, c = matrix_to_kuka_abc_deg(self.rotation)
        x, y, z = (float(v) for v in self.translation_mm)
        return x, y, z, a, b, c

    @staticmethod
    def from_ur(pose_m_rotvec: ArrayLike) -> Pose:
        """From a UR pose [x, y, z (m), rx, ry, rz (rad, rotation vector)]."""
        p = np.asarray(pose_m_rotvec, dtype=np.float64).reshape(6)
        return Pose(exp_so3(p[3:]), p[:3] * 1000.0)

    def to_ur(self) -> list[float]:
        """UR pose [x, y, z (m), rx, ry, rz (rad, rotation vector)]."""
        return [*(self.translation_mm / 1000.0).tolist(), *matrix_to_rotvec(self.rotation).tolist()]

    @staticmethod
    def from_quat(translation_mm: ArrayLike, quat_wxyz: ArrayLike) -> Pose:
        return Pose(quat_wxyz_to_matrix(quat_wxyz), np.asarray(translation_mm, dtype=np.float64))

    def quat_wxyz(self) -> FloatArray:
        return matrix_to_quat_wxyz(self.rotation)


def kuka_abc_deg_to_matrix(a_deg: float, b_deg: float, c_deg: float) -> FloatArray:
    """KUKA A, B, C (degrees) → rotation matrix ``Rz(A)·Ry(B)·Rx(C)``."""
    m: FloatArray = Rotation.from_euler("ZYX", [a_deg, b_deg, c_deg], degrees=True).as_matrix()
    return m


def matrix_to_kuka_abc_deg(r: ArrayLike) -> tuple[float, float, float]:
    """Rotation matrix → KUKA (A, B, C) in degrees, A and C in (-180, 180], B in [-90, 90].

    At the gimbal lock (B = ±90°) only A ∓ C is defined; C is then set to 0.
    """
    m = _as_rotation_matrix(r)
    # atan2 rather than arcsin(-m[2,0]): arcsin loses half the digits next to B = ±90°
    cb = float(np.hypot(m[0, 0], m[1, 0]))
    b = float(np.degrees(np.arctan2(-m[2, 0], cb)))
    if cb < 1e-9:
        # Gimbal lock: put everything in A.
        a = float(np.degrees(np.arctan2(-m[0, 1], m[1, 1])))
        c = 0.0
    else:
        a = float(np.degrees(np.arctan2(m[1, 0], m[0, 0])))
        c = float(np.degrees(np.arctan2(m[2, 1], m[2, 2])))
    return a, b, c


def fanuc_wpr_deg_to_matrix(w_deg: float, p_deg: float, r_deg: float) -> FloatArray:
    """FANUC W, P, R (degrees) → rotation matrix ``Rz(R)·Ry(P)·Rx(W)``."""
    m: FloatArray = Rotation.from_euler("xyz", [w_deg, p_deg, r_deg], degrees=True).as_matrix()
    return m


def matrix_to_fanuc_wpr_deg(r: ArrayLike) -> tuple[float, float, float]:
    """Rotation matrix → FANUC (W, P, R) in degrees (same matrix as KUKA with C=W, B=P, A=R)."""
    a, b, c = matrix_to_kuka_abc_deg(r)
    return c, b, a


def rotvec_to_matrix(rotvec_rad: ArrayLike) -> FloatArray:
    return exp_so3(rotvec_rad)


def matrix_to_rotvec(r: ArrayLike) -> FloatArray:
    """Rotation matrix → rotation vector (radians), angle in [0, π]."""
    return log_so3(_as_rotation_matrix(r))


def quat_wxyz_to_matrix(q_wxyz: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z) → rotation matrix. Non-unit input (|q| off by >1e-6) is an error."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-6:
        raise SolverError(f"quaternion (w,x,y,z) must have unit norm, got |q| = {n:.9g}")
    m: FloatArray = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
    return m


def matrix_to_quat_wxyz(r: ArrayLike) -> FloatArray:
    """Rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0."""
    xyzw = Rotation.from_matrix(_as_rotation_matrix(r)).as_quat()
    q: FloatArray = xyzw[[3, 0, 1, 2]]
    if q[0] < 0:
        q = -q
    return q
