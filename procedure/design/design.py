"""Experiment design: predicted uncertainty of a pose set, and how many moves generated poses save.

The joint model of the calibration is ``y_i = R (R_Ei p + p_Ei) + t`` (tracker point of pose i
from the flange pose (R_Ei, p_Ei) in the base frame, unknown ``tracker_from_base`` = (R, t) and
TCP p). Its Jacobian over (δθ, t, p) is ``[-[R b_i]×, I, R R_Ei]`` with ``b_i = R_Ei p + p_Ei``.
With isotropic tracker noise σ the predicted covariance is ``σ² (JᵀJ)⁻¹`` and does not depend on
R, so a plan can be scored before the tracker is even placed. (With the real anisotropic noise
model the solver reports the actual covariance after the run.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.geometry import Pose, exp_so3
from robcal.procedure.design.generate import Target, axis_targets, generate_tcp_poses
from robcal.procedure.design.information import information
from robcal.procedure.setup.config import GenerateConfig, ProcedureConfig


def predicted_sigmas(poses: list[Pose], tcp_mm: np.ndarray, sigma_mm: float) -> dict[str, float]:
    """Predicted 1σ (root of the trace over 3 axes) of rotation (arcsec), translation and TCP (mm)."""
    h = information(poses, tcp_mm)
    try:
        cov = np.linalg.inv(h) * sigma_mm**2
    except np.linalg.LinAlgError:
        return {"rotation_arcsec": np.inf, "translation_mm": np.inf, "tcp_mm": np.inf}
    d = np.diag(cov)
    if np.any(d < 0):
        return {"rotation_arcsec": np.inf, "translation_mm": np.inf, "tcp_mm": np.inf}
    return {"rotation_arcsec": float(np.sqrt(d[:3].sum()) * 206264.806),
            "translation_mm": float(np.sqrt(d[3:6].sum())),
            "tcp_mm": float(np.sqrt(d[6:].sum()))}


def paper_tcp_set(home: Pose, n_pairs: int = 5) -> list[Pose]:
    """The paper's style of TCP set: pairs about home differing mainly by a joint-1 rotation
    (about base z) plus a joint-6 turn (about the flange z axis), spread in height."""
    out = []
    for k in range(n_pairs):
        phi = np.radians(8.0 + 4.0 * k)
        psi = np.radians(40.0 + 10.0 * k) * (-1) ** k
        dz = (k - (n_pairs - 1) / 2) * 60.0
        lift = Pose(np.eye(3), np.array([0.0, 0.0, dz]))
        for sign, turn in ((1.0, 0.0), (-1.0, psi)):
            j1 = Pose(exp_so3([0.0, 0.0, sign * phi]), np.zeros(3))
            j6 = Pose(exp_so3([0.0, 0.0, turn]), np.zeros(3))
            out.append(lift @ j1 @ home @ j6)
    return out


@dataclass(frozen=True)
class DesignComparison:
    reference_moves: int
    reference_sigmas: dict[str, float]
    generated_moves_needed: int | None
    generated_sigmas: dict[str, float] | None
    saved_moves: int | None
    sigma_mm: float
    candidates_tried: int = 0

    def to_json(self) -> dict[str, Any]:
        return dict(vars(self))

    def sentence(self) -> str:
        ref, gen = self.reference_sigmas, self.generated_sigmas
        if self.generated_moves_needed is None:
            out = ("generated TCP poses do not reach the paper-style set's predicted uncertainty on every "
                   "reported parameter, so no moves are saved")
            if gen is not None:
                out += (f" (with all {self.candidates_tried} generated: rotation "
                        f"{gen['rotation_arcsec']:.2f}″, translation {gen['translation_mm'] * 1000:.1f} µm, "
                        f"TCP {gen['tcp_mm'] * 1000:.1f} µm; paper-style set: {ref['rotation_arcsec']:.2f}″, "
                        f"{ref['translation_mm'] * 1000:.1f} µm, {ref['tcp_mm'] * 1000:.1f} µm at "
                        f"σ = {self.sigma_mm * 1000:.0f} µm)")
            return out
        return (f"generated TCP poses reach the paper-style set's predicted uncertainty on every reported "
                f"parameter (rotation {ref['rotation_arcsec']:.2f}″, translation "
                f"{ref['translation_mm'] * 1000:.1f} µm, TCP {ref['tcp_mm'] * 1000:.1f} µm at "
                f"σ = {self.sigma_mm * 1000:.0f} µm, {self.reference_moves} TCP poses) with "
                f"{self.generated_moves_needed} poses: {self.saved_moves} moves saved")


#: the reported parameters a generated set must match or beat before it may claim saved moves
DESIGN_KEYS = ("rotation_arcsec", "translation_mm", "tcp_mm")


def compare_with_paper(proc: ProcedureConfig, gen: GenerateConfig, sample: list[Target], *,
                       sigma_mm: float = 0.02, tcp_guess_mm: np.ndarray | None = None,
                       accept: Any = None) -> DesignComparison:
    """How many generated TCP poses give the same or better predicted uncertainty as the paper's
    set (10 poses in 5 pairs) on every reported parameter (base rotation, base translation, TCP),
    with the same axis moves and sample points around them; none when no count does (the TCP
    alone is not the criterion: fewer poses that match the TCP σ can leave the base worse)."""
    tcp = np.array([0.0, 0.0, 100.0]) if tcp_guess_mm is None else tcp_guess_mm
    common = [t.pose for t in axis_targets(proc.home, proc.axis_distance_mm)] + [t.pose for t in sample]
    ref = paper_tcp_set(proc.home)
    ref_s = predicted_sigmas(common + ref, tcp, sigma_mm)
    axes = [t.pose for t in axis_targets(proc.home, proc.axis_distance_mm)]
    g = GenerateConfig(count=len(ref), region_min_mm=gen.region_min_mm,
                       region_max_mm=gen.region_max_mm, tilt_deg=gen.tilt_deg, seed=gen.seed,
                       spin_deg=gen.spin_deg)
    # greedy selection is nested: the first n of the full greedy list are the greedy n-set
    poses = generate_tcp_poses(g, proc.home, accept=accept, common=axes, tcp_guess_mm=tcp)
    s: dict[str, float] | None = None
    for n in range(1, len(poses) + 1):
        s = predicted_sigmas(common + poses[:n], tcp, sigma_mm)
        # "moves saved" only at equal or better predicted uncertainty on every reported parameter
        if all(s[k] <= ref_s[k] for k in DESIGN_KEYS):
            return DesignComparison(len(ref), ref_s, n, s, len(ref) - n, sigma_mm, len(poses))
    return DesignComparison(len(ref), ref_s, None, s, None, sigma_mm, len(poses))

