"""Step 1: initial rotation from translations along the base axes (paper eq. 1).

From home, the flange is translated along +X_B, +Y_B, +Z_B (orientation constant) and the
reflector is measured in {L} at home (P0) and at each end (P1, P2, P3). With the orientation
constant the TCP offset cancels: P_k − P0 = R (p_Ek − p_E0). The unit vectors
n0 = P0P1/|P0P1|, o0 = P0P2/|P0P2|, a0 = P0P3/|P0P3| are the base axes seen from {L};
R0 = [n0 o0 a0] is not orthonormal (path error, noise), so it is reported and orthonormalised by
polar decomposition (the nearest rotation in the Frobenius norm).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.solver._arrays import FloatArray, readonly


def _pts(a: ArrayLike, what: str) -> FloatArray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise SolverError(f"{what}: expected a point (3,) or points (k, 3) in mm, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise SolverError(f"{what}: non-finite coordinates")
    return p


@dataclass(frozen=True)
class InitialRotation:
    """The paper's R0 and its diagnostics.

    ``raw``: [n0 o0 a0], columns the base X, Y, Z axes seen in the tracker frame (unit vectors).
    ``rotation``: the nearest proper rotation (polar decomposition), an estimate of the
    rotation of ``tracker_from_base``. ``orthogonality_error``: max |rawᵀ raw − I|.
    ``axis_angles_deg``: angles between (X, Y), (Y, Z), (Z, X) (90 ideally).
    ``column_corrections_deg``: angle between each raw axis and its orthonormalised axis.
    ``move_lengths_mm``: length of each axis move seen by the tracker. ``length_errors_mm``:
    tracker length − commanded (flange) length, when the flange moves were given.
    """

    raw: FloatArray
    rotation: FloatArray
    orthogonality_error: float
    axis_angles_deg: FloatArray
    column_corrections_deg: FloatArray
    move_lengths_mm: FloatArray
    length_errors_mm: FloatArray | None = None

    @property
    def determinant(self) -> float:
        return float(np.linalg.det(self.raw))

    def as_dict(self) -> dict[str, Any]:
        return {
            "raw": self.raw.tolist(),
            "rotation": self.rotation.tolist(),
            "orthogonality_error": self.orthogonality_error,
            "determinant": self.determinant,
            "axis_angles_deg": self.axis_angles_deg.tolist(),
            "column_corrections_deg": self.column_corrections_deg.tolist(),
            "move_lengths_mm": self.move_lengths_mm.tolist(),
            "length_errors_mm": None if self.length_errors_mm is None else self.length_errors_mm.tolist(),
        }


def orthonormalize(m: ArrayLike) -> FloatArray:
    """Nearest proper rotation to a 3×3 matrix (polar decomposition via SVD)."""
    a = np.asarray(m, dtype=np.float64)
    u, s, vt = np.linalg.svd(a)
    if np.linalg.det(u @ vt) < 0:
        raise DegenerateGeometryError(
            "the axis directions form a left-handed frame (det < 0): check the signs of the X/Y/Z moves"
        )
    if s[-1] < 0.2 * s[0]:
        raise DegenerateGeometryError(
            f"the axis directions are nearly coplanar (singular values {s.round(3).tolist()}): "
            "the X/Y/Z moves do not span three directions"
        )
    out: FloatArray = u @ vt
    return out


def initial_rotation(
    home_mm: ArrayLike,
    x_mm: ArrayLike,
    y_mm: ArrayLike,
    z_mm: ArrayLike,
    *,
    base_moves_mm: Sequence[ArrayLike] | None = None,
) -> InitialRotation:
    """R0 from tracker points at home and at the ends of the +X/+Y/+Z moves (mm, tracker frame).

    Each of ``home_mm``, ``x_mm``, ``y_mm``, ``z_mm`` is one point (3,) or several (k, 3); the home
    points are averaged, and an axis direction is the normalised sum of its displacements.
    ``base_moves_mm``: optionally the flange displacements (k, 3) in {B} for the x, y and z
    points; a move along −X then counts with its sign, and move lengths are checked.
    """
    p0 = _pts(home_mm, "home points").mean(axis=0)
    ends = [_pts(a, f"{n} move points") for a, n in zip((x_mm, y_mm, z_mm), "xyz", strict=True)]
    cols = []
    lengths = []
    len_err: list[float] = []
    for j, e in enumerate(ends):
        d = e - p0
        if base_moves_mm is not None:
            b = _pts(base_moves_mm[j], f"{'xyz'[j]} flange moves")
            if b.shape[0] != d.shape[0]:
                raise SolverError(
                    f"{'xyz'[j]} moves: {d.shape[0]} tracker points but {b.shape[0]} flange moves"
                )
            sign = np.sign(b[:, j])
            if np.any(sign == 0):
                raise DegenerateGeometryError(f"{'xyz'[j]} moves: a flange move has no {'XYZ'[j]} component")
            len_err.extend((np.linalg.norm(d, axis=1) - np.linalg.norm(b, axis=1)).tolist())
            d = d * sign[:, None]
        s = d.sum(axis=0)
        ln = float(np.linalg.norm(s))
        if ln < 1e-6:
            raise DegenerateGeometryError(f"{'xyz'[j]} moves: the tracker saw no displacement from home")
        cols.append(s / ln)
        lengths.append(float(np.mean(np.linalg.norm(d, axis=1))))
    raw = np.stack(cols, axis=1)
    rot = orthonormalize(raw)
    g = raw.T @ raw

    def ang(a: FloatArray, b: FloatArray) -> float:
        return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))

    return InitialRotation(
        raw=readonly(raw),
        rotation=readonly(rot),
        orthogonality_error=float(np.abs(g - np.eye(3)).max()),
        axis_angles_deg=readonly(
            [ang(raw[:, 0], raw[:, 1]), ang(raw[:, 1], raw[:, 2]), ang(raw[:, 2], raw[:, 0])]
        ),
        column_corrections_deg=readonly([ang(raw[:, j], rot[:, j]) for j in range(3)]),
        move_lengths_mm=readonly(lengths),
        length_errors_mm=None if base_moves_mm is None else readonly(len_err),
    )
