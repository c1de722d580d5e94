"""Step 2: the optical TCP by the distance principle (paper eq. 2-9).

The reflector centre is B_P = R_E p + p_E in {B}; for poses i and j, with R ≈ R0 the rotation
of ``tracker_from_base``,

    (R_Ej − R_Ei) p = R0ᵀ (L_Pj − L_Pi) − (p_Ej − p_Ei)

``pairing="consecutive"`` stacks the paper's pairs (1,2), (2,3), ... (eq. 8);
``pairing="centroid"`` (default) differences every pose against the mean of all poses, the
least-squares solution of R0ᵀ L_Pi = R_Ei p + p_Ei + c over every pose with an unknown offset c.
The stacked A x = b is solved by an SVD least squares (not the normal equations), and the
geometry is checked: too few poses, orientations too similar, or rotations all about nearly one
axis raise :class:`DegenerateGeometryError` naming why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.geometry import Pose, Poses
from robcal.solver._arrays import FloatArray, readonly

#: what the solver takes as the flange poses ``base_from_flange``: a :class:`~robcal.geometry.Poses`
#: stack, a sequence of :class:`~robcal.geometry.Pose` or homogeneous matrices (n, 4, 4), mm
FlangePoses = Poses | Sequence[Pose] | ArrayLike


def flange_arrays(base_from_flange: FlangePoses) -> tuple[FloatArray, FloatArray]:
    """(rotations (n, 3, 3), positions (n, 3) mm) of the flange poses: a ``Poses`` stack as it
    is (validated when it was built), a sequence of ``Pose`` or an (n, 4, 4) array."""
    if isinstance(base_from_flange, Poses):
        return np.array(base_from_flange.rotation), np.array(base_from_flange.translation_mm)
    if isinstance(base_from_flange, Sequence) and base_from_flange and isinstance(base_from_flange[0], Pose):
        poses = [p for p in base_from_flange if isinstance(p, Pose)]
        if len(poses) != len(base_from_flange):
            raise SolverError("base_from_flange: mix of Pose and other objects")
        r = np.stack([p.rotation for p in poses])
        t = np.stack([p.translation_mm for p in poses])
        return r, t
    m = np.asarray(base_from_flange, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise SolverError("base_from_flange: expected Poses, a sequence of Pose or an (n, 4, 4) array, "
                          f"got shape {m.shape}")
    r = m[:, :3, :3]
    if not np.all(np.isfinite(m)):
        raise SolverError("base_from_flange: non-finite entries")
    err = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(r)
    bad = np.flatnonzero((err > 1e-6) | (det < 0))
    if bad.size:
        raise SolverError(f"base_from_flange[{int(bad[0])}]: rotation is not a proper rotation matrix")
    return np.array(r), np.array(m[:, :3, 3])


@dataclass(frozen=True)
class TcpEstimate:
    """The TCP (reflector centre in the flange frame {E}, mm) from the distance principle.

    ``condition_number`` and ``singular_values`` of the stacked matrix A (dimensionless);
    ``weak_direction``: the flange-frame direction of the smallest singular value.
    ``residuals_mm``: b − A x per stacked row (m, 3); ``covariance`` (3×3 mm²) is
    s² (AᵀA)⁻¹ with s² from those residuals (indicative: stacked rows are correlated).
    """

    tcp_mm: FloatArray
    condition_number: float
    singular_values: FloatArray
    weak_direction: FloatArray
    residuals_mm: FloatArray
    rmse_mm: float
    covariance: FloatArray
    n_poses: int
    pairing: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "tcp_mm": self.tcp_mm.tolist(),
            "condition_number": self.condition_number,
            "singular_values": self.singular_values.tolist(),
            "weak_direction": self.weak_direction.tolist(),
            "rmse_mm": self.rmse_mm,
            "std_mm": np.sqrt(np.diag(self.covariance)).tolist(),
            "n_poses": self.n_poses,
            "pairing": self.pairing,
        }


def tcp_distance_principle(
    base_from_flange: FlangePoses,
    tracker_mm: ArrayLike,
    tracker_rotation: ArrayLike,
    *,
    pairing: str = "centroid",
    max_condition: float = 100.0,
    min_spread_rad: float = 0.035,
) -> TcpEstimate:
    """TCP from n ≥ 3 flange poses (``base_from_flange``) and the reflector measured at each
    (``tracker_mm``, (n, 3) in {L}), given the rotation of ``tracker_from_base`` (R0 or better).

    ``min_spread_rad``: the smallest singular value of A divided by √(rows/3) must reach this
    (≈ the rms orientation change, rad, about the worst axis; default 2°).
    """
    r_e, p_e = flange_arrays(base_from_flange)
    y = np.asarray(tracker_mm, dtype=np.float64)
    n = r_e.shape[0]
    if y.shape != (n, 3):
        raise SolverError(f"tcp: {n} flange poses but tracker points of shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise SolverError("tcp: non-finite tracker points")
    rot = np.asarray(tracker_rotation, dtype=np.float64)
    if n < 3:
        raise DegenerateGeometryError(
            f"tcp: need at least 3 flange poses with clearly different orientations, got {n}"
        )
    yb = y @ rot  # R0ᵀ L_P per point (row form)
    if pairing == "centroid":
        a = r_e - r_e.mean(axis=0)
        b = (yb - yb.mean(axis=0)) - (p_e - p_e.mean(axis=0))
    elif pairing == "consecutive":
        a = r_e[1:] - r_e[:-1]
        b = (yb[1:] - yb[:-1]) - (p_e[1:] - p_e[:-1])
    else:
        raise SolverError(f"tcp: unknown pairing {pairing!r} (centroid or consecutive)")
    rows = a.shape[0]
    a2 = a.reshape(rows * 3, 3)
    b2 = b.reshape(rows * 3)
    _, s, vt = np.linalg.svd(a2, full_matrices=False)
    spread = s / np.sqrt(rows)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    weak = vt[-1]
    if spread[0] < min_spread_rad:
        raise DegenerateGeometryError(
            f"tcp: the {n} flange orientations are too similar (rms orientation change ≈ "
            f"{np.degrees(spread[0]):.2f}°, need ≥ {np.degrees(min_spread_rad):.1f}°): "
            "turn the flange clearly between the TCP poses"
        )
    if spread[-1] < min_spread_rad or cond > max_condition:
        raise DegenerateGeometryError(
            f"tcp: the TCP system is ill-conditioned (condition number {cond:.3g}, weakest rms "
            f"orientation change {np.degrees(spread[-1]):.2f}°): "
            "the orientation changes are nearly all about "
            f"one axis, so the TCP along flange direction ({weak[0]:.2f}, {weak[1]:.2f}, {weak[2]:.2f}) is "
            "undetermined; add poses rotated about another axis"
        )
    x, *_ = np.linalg.lstsq(a2, b2, rcond=None)
    res = (b2 - a2 @ x).reshape(rows, 3)
    dof = rows * 3 - 3
    s2 = float(np.sum(res**2)) / dof if dof > 0 else float("nan")
    cov = s2 * (vt.T / s**2) @ vt
    return TcpEstimate(
        tcp_mm=readonly(x),
        condition_number=cond,
        singular_values=readonly(s),
        weak_direction=readonly(weak),
        residuals_mm=readonly(res),
        rmse_mm=float(np.sqrt(np.mean(np.sum(res**2, axis=1)))),
        covariance=readonly(cov),
        n_poses=n,
        pairing=pairing,
    )
