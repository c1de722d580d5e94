"""Rigid transforms: one :class:`Pose`, or a stack of them as one :class:`Poses` object.

A pose named ``a_from_b`` maps coordinates given in frame b into frame a:
``p_a = rotation @ p_b + translation_mm`` (rotation a proper 3×3 matrix, translation in mm).
``a_from_b @ b_from_c`` is ``a_from_c``; ``a_from_b.inverse()`` is ``b_from_a``. The frame names
live in the variable names (``tracker_from_base``, ``base_from_flange``).

:class:`Poses` is to :class:`Pose` what a stacked :class:`scipy.spatial.transform.Rotation` is to
a single one: ``rotation`` (n, 3, 3) and ``translation_mm`` (n, 3), indexing gives a Pose (int)
or a Poses (slice, index array), and composition broadcasts a single Pose over the stack.
Vendor constructors (``from_kuka``, ``from_ur``, ``from_quat``) and their inverses exist on both;
units are those of the vendor (KUKA mm + deg, UR m + rad rotation vector).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robcal.errors import SolverError
from robcal.geometry.conventions import (
    kuka_abc_deg_to_matrix,
    kuka_abc_deg_to_matrix_many,
    matrix_to_kuka_abc_deg,
    matrix_to_kuka_abc_deg_many,
    matrix_to_quat_wxyz,
    matrix_to_quat_wxyz_many,
    matrix_to_rotvec,
    quat_wxyz_to_matrix,
    quat_wxyz_to_matrix_many,
)
from robcal.geometry.so3 import FloatArray, as_rotation_matrix, exp_so3, log_so3

_Index = slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]


def _frozen(a: FloatArray) -> FloatArray:
    a = a.copy()
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Pose:
    """One rigid transform: ``p_to = rotation @ p_from + translation_mm`` (see the module doc)."""

    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    translation_mm: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = as_rotation_matrix(self.rotation, what="Pose.rotation")
        if r.shape != (3, 3):
            raise SolverError(f"Pose.rotation: expected a 3×3 matrix, got shape {r.shape}")
        t = np.asarray(self.translation_mm, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise SolverError("Pose.translation_mm has non-finite entries")
        object.__setattr__(self, "rotation", _frozen(r))
        object.__setattr__(self, "translation_mm", _frozen(t))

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

    @staticmethod
    def from_rotvec(rotvec_rad: ArrayLike, translation_mm: ArrayLike) -> Pose:
        """From a rotation vector (rad) and a translation (mm)."""
        return Pose(exp_so3(rotvec_rad), np.asarray(translation_mm, dtype=np.float64))

    @property
    def matrix(self) -> FloatArray:
        """The 4×4 homogeneous matrix (translation in mm)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_mm
        return m

    def rotvec(self) -> FloatArray:
        """The rotation as a rotation vector (rad), angle in [0, π]."""
        return log_so3(self.rotation)

    def inverse(self) -> Pose:
        rt = self.rotation.T
        return Pose(rt, -rt @ self.translation_mm)

    @overload
    def __matmul__(self, other: Pose) -> Pose: ...
    @overload
    def __matmul__(self, other: Poses) -> Poses: ...
    def __matmul__(self, other: Pose | Poses) -> Pose | Poses:
        if isinstance(other, Poses):
            return Poses(self.rotation @ other.rotation,
                         other.translation_mm @ self.rotation.T + self.translation_mm)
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
        """From KUKA X, Y, Z (mm) and A, B, C (deg), ``R = Rz(A)·Ry(B)·Rx(C)``."""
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
        """From a translation (mm) and a unit quaternion (w, x, y, z) (ABB's order)."""
        return Pose(quat_wxyz_to_matrix(quat_wxyz), np.asarray(translation_mm, dtype=np.float64))

    def quat_wxyz(self) -> FloatArray:
        """The rotation as a unit quaternion (w, x, y, z), w ≥ 0."""
        return matrix_to_quat_wxyz(self.rotation)


@dataclass(frozen=True)
class Poses:
    """A stack of n rigid transforms as one object: ``rotation`` (n, 3, 3), ``translation_mm``
    (n, 3), ``p_to[i] = rotation[i] @ p_from[i] + translation_mm[i]``."""

    rotation: FloatArray
    translation_mm: FloatArray

    def __post_init__(self) -> None:
        r = as_rotation_matrix(self.rotation, what="Poses.rotation")
        if r.ndim != 3:
            raise SolverError(f"Poses.rotation: expected shape (n, 3, 3), got {r.shape}")
        t = np.asarray(self.translation_mm, dtype=np.float64)
        if t.shape != (r.shape[0], 3):
            raise SolverError(f"Poses.translation_mm: expected shape ({r.shape[0]}, 3), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise SolverError("Poses.translation_mm has non-finite entries")
        object.__setattr__(self, "rotation", _frozen(r))
        object.__setattr__(self, "translation_mm", _frozen(t))

    # ---- construction -------------------------------------------------------------------
    @staticmethod
    def identity(n: int) -> Poses:
        return Poses(np.broadcast_to(np.eye(3), (n, 3, 3)), np.zeros((n, 3)))

    @staticmethod
    def from_poses(poses: Sequence[Pose]) -> Poses:
        """Stack single poses (in order)."""
        if not poses:
            return Poses(np.zeros((0, 3, 3)), np.zeros((0, 3)))
        return Poses(np.stack([p.rotation for p in poses]), np.stack([p.translation_mm for p in poses]))

    @staticmethod
    def from_matrix(m: ArrayLike) -> Poses:
        """From homogeneous matrices (n, 4, 4) (translation in mm)."""
        a = np.asarray(m, dtype=np.float64)
        if a.ndim != 3 or a.shape[1:] != (4, 4) or (
                a.size and np.abs(a[:, 3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9):
            raise SolverError(f"expected homogeneous matrices of shape (n, 4, 4), got {a.shape}")
        return Poses(a[:, :3, :3], a[:, :3, 3])

    @staticmethod
    def from_rotvec(rotvec_rad: ArrayLike, translation_mm: ArrayLike) -> Poses:
        """From rotation vectors (n, 3) in rad and translations (n, 3) in mm."""
        return Poses(exp_so3(np.atleast_2d(rotvec_rad)), np.atleast_2d(translation_mm))

    @staticmethod
    def from_kuka(xyzabc: ArrayLike) -> Poses:
        """From rows [X, Y, Z (mm), A, B, C (deg)], shape (n, 6)."""
        a = np.asarray(xyzabc, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 6:
            raise SolverError(f"KUKA poses: expected shape (n, 6), got {a.shape}")
        return Poses(kuka_abc_deg_to_matrix_many(a[:, 3:]), a[:, :3])

    @staticmethod
    def from_ur(poses_m_rotvec: ArrayLike) -> Poses:
        """From UR rows [x, y, z (m), rx, ry, rz (rad)], shape (n, 6)."""
        a = np.asarray(poses_m_rotvec, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 6:
            raise SolverError(f"UR poses: expected shape (n, 6), got {a.shape}")
        return Poses(exp_so3(a[:, 3:]), a[:, :3] * 1000.0)

    @staticmethod
    def from_quat(translation_mm: ArrayLike, quat_wxyz: ArrayLike) -> Poses:
        """From translations (n, 3) in mm and unit quaternions (n, 4) as (w, x, y, z)."""
        return Poses(quat_wxyz_to_matrix_many(np.atleast_2d(quat_wxyz)), np.atleast_2d(translation_mm))

    # ---- sequence protocol --------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.rotation.shape[0])

    @overload
    def __getitem__(self, index: int) -> Pose: ...
    @overload
    def __getitem__(self, index: _Index) -> Poses: ...
    def __getitem__(self, index: int | _Index) -> Pose | Poses:
        if isinstance(index, int | np.integer):
            return Pose(self.rotation[index], self.translation_mm[index])
        return Poses(self.rotation[index], self.translation_mm[index])

    def __iter__(self) -> Iterator[Pose]:
        for i in range(len(self)):
            yield self[i]

    # ---- algebra ------------------------------------------------------------------------
    @property
    def matrix(self) -> FloatArray:
        """Homogeneous matrices (n, 4, 4), translation in mm."""
        m = np.zeros((len(self), 4, 4))
        m[:, :3, :3] = self.rotation
        m[:, :3, 3] = self.translation_mm
        m[:, 3, 3] = 1.0
        return m

    def inverse(self) -> Poses:
        rt = np.swapaxes(self.rotation, 1, 2)
        return Poses(rt, -np.einsum("nij,nj->ni", rt, self.translation_mm))

    def __matmul__(self, other: Pose | Poses) -> Poses:
        """Compose element-wise (two stacks of one length) or with one Pose on the right."""
        if isinstance(other, Pose):
            return Poses(self.rotation @ other.rotation,
                         self.rotation @ other.translation_mm + self.translation_mm)
        if len(other) != len(self):
            raise SolverError(f"Poses @ Poses: lengths differ ({len(self)} and {len(other)})")
        return Poses(self.rotation @ other.rotation,
                     np.einsum("nij,nj->ni", self.rotation, other.translation_mm) + self.translation_mm)

    def apply(self, points_mm: ArrayLike) -> FloatArray:
        """Map points into the target frames: one point (3,) through every pose, or point i
        (n, 3) through pose i. Returns (n, 3) mm."""
        p = np.asarray(points_mm, dtype=np.float64)
        if p.shape == (3,):
            out: FloatArray = self.rotation @ p + self.translation_mm
            return out
        if p.shape != (len(self), 3):
            raise SolverError(f"Poses.apply: expected (3,) or ({len(self)}, 3) points, got {p.shape}")
        res: FloatArray = np.einsum("nij,nj->ni", self.rotation, p) + self.translation_mm
        return res

    def rotvec(self) -> FloatArray:
        """Rotation vectors (n, 3) in rad."""
        return log_so3(self.rotation)

    # ---- vendor conventions -------------------------------------------------------------
    def to_kuka(self) -> FloatArray:
        """Rows [X, Y, Z (mm), A, B, C (deg)], shape (n, 6)."""
        return np.concatenate([self.translation_mm, matrix_to_kuka_abc_deg_many(self.rotation)], axis=1)

    def to_ur(self) -> FloatArray:
        """UR rows [x, y, z (m), rx, ry, rz (rad, rotation vector)], shape (n, 6)."""
        return np.concatenate([self.translation_mm / 1000.0, matrix_to_rotvec(self.rotation)], axis=1)

    def quat_wxyz(self) -> FloatArray:
        """Unit quaternions (n, 4) as (w, x, y, z), w ≥ 0."""
        return matrix_to_quat_wxyz_many(self.rotation)
