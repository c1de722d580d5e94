"""Experiment design: predicted uncertainty of a pose set, and how many moves generated poses save.

The joint model of the calibration is ``y_i = R (R_Ei p + p_Ei) + t`` (tracker point of pose i
from the flange pose (R_Ei, p_Ei) in the base frame, unknown ``tracker_from_base`` = (R, t) and
TCP p). Its Jacobian over (δθ, t, p) is ``[-[R b_i]×, I, R R_Ei]`` with ``b_i = R_Ei p + p_Ei``.
With isotropic tracker noise σ the predicted covariance is ``σ² (JᵀJ)⁻¹`` and does not depend on
R, so a plan can be scored before the tracker is even placed. (With the real anisotropic noise
model the solver reports the actual covariance after the run.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.geometry import Pose, exp_so3
from robcal.procedure.design.generate import Target, axis_targets, generate_tcp_poses, tcp_candidates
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



#: the sample points of the paper procedure as shipped (configs/kr16_geocom_dryrun.toml): offsets
#: from home (mm, base frame) at home's orientation
PAPER_SAMPLE_OFFSETS_MM = ((-150.0, -200.0, -150.0), (150.0, -200.0, 150.0), (150.0, 200.0, -150.0),
                           (-150.0, 200.0, 150.0), (0.0, 0.0, 250.0))


def paper_procedure(proc: ProcedureConfig) -> list[Pose]:
    """The paper-style procedure's calibration poses about ``proc.home``: the 4 axis points, the
    10 paper-style TCP poses (:func:`paper_tcp_set`) and the 5 sample points as shipped."""
    return paper_reference(proc.home, [t.pose for t in axis_targets(proc.home, proc.axis_distance_mm)])


def paper_reference(home: Pose, axes: list[Pose]) -> list[Pose]:
    """:func:`paper_procedure` about ``home`` with its axis points ``axes`` (home and the three
    axis-move ends) given: those, the paper-style TCP set and the shipped sample points."""
    sample = [Pose(home.rotation, home.translation_mm + np.asarray(d)) for d in PAPER_SAMPLE_OFFSETS_MM]
    return list(axes) + paper_tcp_set(home) + sample


@dataclass(frozen=True)
class PaperDesign:
    """TCP poses designed to reach the paper-style procedure's predicted uncertainty on every
    reported parameter with as few calibration points as the candidates allow."""

    poses: list[Pose]
    sigmas: dict[str, float]
    reference_sigmas: dict[str, float]
    points: int  # calibration points of the designed procedure (axis + sample + designed)
    reference_points: int
    reached: bool
    sigma_mm: float

    def sentence(self) -> str:
        s, r = self.sigmas, self.reference_sigmas
        sig = (f"rotation {s['rotation_arcsec']:.2f}″ (paper-style {r['rotation_arcsec']:.2f}″), translation "
               f"{s['translation_mm'] * 1000:.1f} µm ({r['translation_mm'] * 1000:.1f}), TCP "
               f"{s['tcp_mm'] * 1000:.1f} µm ({r['tcp_mm'] * 1000:.1f}) predicted 1σ at σ = "
               f"{self.sigma_mm * 1000:.0f} µm")
        head = (f"designed {len(self.poses)} TCP poses: {self.points} calibration points against the "
                f"paper-style procedure's {self.reference_points} "
                f"({100 * self.points / self.reference_points:.0f} %), {sig}")
        if self.reached:
            return head + f": {self.reference_points - self.points} calibration points saved"
        worst = max(DESIGN_KEYS, key=lambda k: s[k] / r[k])
        return (head + f": short of the paper-style σ, most on {worst.split('_')[0]} "
                f"(× {s[worst] / r[worst]:.2f}) with all {len(self.poses)} the count allows")


def design_to_paper(proc: ProcedureConfig, gen: GenerateConfig, common: list[Pose], *,
                    accept: Callable[[Pose], bool] | None = None, tcp_guess_mm: np.ndarray | None = None,
                    sigma_mm: float = 0.02) -> PaperDesign:
    """:func:`paper_design` among ``gen``'s seeded candidates (:func:`tcp_candidates`) against
    :func:`paper_procedure` about ``proc.home``."""
    return paper_design(tcp_candidates(gen, proc.home, accept=accept), paper_procedure(proc), common,
                        gen.count, tcp_guess_mm=tcp_guess_mm, sigma_mm=sigma_mm)


def paper_design(candidates: list[Pose], reference: list[Pose], common: list[Pose], count: int, *,
                 tcp_guess_mm: np.ndarray | None = None, sigma_mm: float = 0.02) -> PaperDesign:
    """The fewest TCP poses among ``candidates`` (at most ``count``) that, with the ``common``
    poses (axis and sample points), reach the ``reference`` procedure's (:func:`paper_reference`)
    predicted uncertainty on every reported parameter: greedy, each step the pose that most lowers
    the worst ratio of a predicted σ to the paper-style one (minimax), until every ratio is at
    most 1."""
    tcp = np.array([0.0, 0.0, 100.0]) if tcp_guess_mm is None else np.asarray(tcp_guess_mm, float)
    ref = reference
    ref_s = predicted_sigmas(ref, tcp, sigma_mm)
    cands = candidates
    each = [information([c], tcp) for c in cands]
    h = information(common, tcp)
    chosen: list[int] = []

    def worst(hh: np.ndarray) -> tuple[float, dict[str, float]]:
        s = _sigmas_of(hh, sigma_mm)
        return max(s[k] / ref_s[k] for k in DESIGN_KEYS), s

    s = _sigmas_of(h, sigma_mm)
    while len(chosen) < count:
        reg = np.eye(9) * 1e-9 * max(np.trace(h), 1.0)  # until the set determines everything
        scores = [np.inf if k in chosen else worst(h + each[k] + reg)[0] for k in range(len(cands))]
        k = int(np.argmin(scores))
        chosen.append(k)
        h = h + each[k]
        ratio, s = worst(h)
        if ratio <= 1.0:
            break
    reached = all(s[k] <= ref_s[k] for k in DESIGN_KEYS)
    return PaperDesign([cands[k] for k in chosen], s, ref_s, len(common) + len(chosen), len(ref), reached,
                       sigma_mm)


def _sigmas_of(h: np.ndarray, sigma_mm: float) -> dict[str, float]:
    bad = {"rotation_arcsec": np.inf, "translation_mm": np.inf, "tcp_mm": np.inf}
    try:
        cov = np.linalg.inv(h) * sigma_mm**2
    except np.linalg.LinAlgError:
        return bad
    d = np.diag(cov)
    if np.any(d <= 0) or np.linalg.cond(h) > 1e12:
        return bad
    return {"rotation_arcsec": float(np.sqrt(d[:3].sum()) * 206264.806),
            "translation_mm": float(np.sqrt(d[3:6].sum())), "tcp_mm": float(np.sqrt(d[6:].sum()))}
