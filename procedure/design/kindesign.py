"""Poses for the kinematic identification: greedy A-optimal over every identified parameter.

The TCP design (:func:`robcal.procedure.design.generate.generate_tcp_poses`) scores a pose set by the
predicted TCP variance of the base + TCP fit. The identification's design scores it by the
Bayesian A-criterion over *every* parameter the identification reports: base rotation (in
mrad), base translation and TCP (mm) and the arm's error entries (in units of their prior σ):

    minimise  trace (H + P)⁻¹,   H = Σ_i J_iᵀ J_i / σ²,   P = blockdiag(ε I₉, I_m)

J_i the Jacobian of pose i's TCP point over (δθ, δt, δp, errors) at the nominal arm
(:func:`robcal.solver.identify.design_jacobian`, scaled as above), σ an isotropic tracker σ
(with isotropic noise the information does not depend on where the tracker stands). The prior
term P keeps redundant entries from dominating the trace: an entry no pose can identify adds
exactly 1 whatever the poses, so the design spends its poses on what can be learnt. Candidates
are seeded random joint vectors around home's (:data:`JOINT_SPREAD_DEG`) whose flange lies in
``[procedure.kinematics]``'s region (default the safety box) and passes the same filter as every
generated pose (inside the safety box, reachable by the nominal arm from home), within half of
``[safety].max_step_mm`` of home (so any two of them are one allowed step apart), with the flange
axis within ``tilt_deg`` of home's, so a reflector that faces the tracker at home still does
(a retro-reflector accepts about ±30°) and the whole orientation within ``turn_deg`` of home's
(KUKA RSI corrects at most 80° from the pose at its start by default). Each greedy step
is a rank-3 update (Woodbury), so the selection costs O(candidates · count) small solves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robcal.errors import ConfigError, UnreachableError
from robcal.geometry import Pose
from robcal.kinematics import Kinematics, nominal
from robcal.procedure.design.generate import short_tour
from robcal.procedure.design.kingain import GainPrediction, predict_gain
from robcal.procedure.setup.config import KinematicsConfig
from robcal.solver.identify import analyse, design_jacobian, parameter_names, prior_sigmas
from robcal.solver.uncertainty import ARCSEC_PER_RAD

_BASE_SCALES = np.array([1e-3] * 3 + [1.0] * 6)
#: candidates: joints drawn uniformly within ± this of home (deg, per axis; clipped to the limits),
#: so every candidate is a configuration next to home's (no branch flips), wrist turned widely
JOINT_SPREAD_DEG = (60.0, 35.0, 35.0, 60.0, 40.0, 75.0, 75.0)
#: the fifth joint at least this far from 0 (the wrist singularity of a spherical wrist) on
#: home's side, so the straight moves between designed poses stay clear of it
WRIST_CLEARANCE_RAD = math.radians(20.0)


def _scaled_prior(kin: KinematicsConfig) -> tuple[Kinematics, np.ndarray]:
    nom = nominal(kin.model)
    return nom, _prior_sigmas(nom, kin)


def _prior_sigmas(nom: Kinematics, kin: KinematicsConfig) -> np.ndarray:
    """1σ of every error entry of ``nom`` from ``[procedure.kinematics].prior``."""
    off, link, tilt = kin.prior
    return prior_sigmas(nom, joint_offset_rad=math.radians(off), link_mm=link,
                        axis_tilt_rad=math.radians(tilt))


def _rows(nom: Kinematics, sig: np.ndarray, joints: np.ndarray, tcp: np.ndarray,
          sigma_mm: float) -> np.ndarray:
    """Scaled Jacobian rows per pose, (n, 3, 9 + live entries)."""
    j = design_jacobian(nom, joints, tcp)
    live = sig > 0
    d = np.concatenate([_BASE_SCALES, sig[live]])
    out: np.ndarray = np.concatenate([j[..., :9], j[..., 9:][..., live]], axis=-1) * d / sigma_mm
    return out


def _joints(nom: Kinematics, poses: Sequence[Pose], seed: np.ndarray | None = None) -> np.ndarray:
    out = []
    for p in poses:
        try:
            out.append(nom.ik(p, nom.home_joints_rad if seed is None else seed))
        except UnreachableError:
            continue
    return np.array(out).reshape(-1, nom.n_joints)


def predicted_trace(kin: KinematicsConfig, poses: Sequence[Pose], tcp_mm: np.ndarray,
                    sigma_mm: float = 0.02) -> float:
    """trace (H + P)⁻¹ of a pose set (the design criterion, scaled units)."""
    nom, sig = _scaled_prior(kin)
    a = _rows(nom, sig, _joints(nom, poses), tcp_mm, sigma_mm)
    a = a.reshape(-1, a.shape[-1])
    keep, _ = _not_redundant(nom, sig, a)
    a = a[:, keep]
    return float(np.trace(np.linalg.inv(a.T @ a + _prior_info(a.shape[-1]))))


def _not_redundant(nom: Kinematics, sig: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Columns of the scaled rows (9 + live entries) to keep, and the redundant entries' names:
    those only rename the base and TCP frames (and add a constant to the criterion), so they are
    left out and the predicted σ are those of the identified model's frames."""
    live_names = [nm for nm, s_ in zip(parameter_names(nom), sig, strict=True) if s_ > 0]
    obs = analyse(rows[:, :9], rows[:, 9:], np.ones(len(live_names)), live_names, info_threshold=1e-12)
    keep = np.concatenate([np.ones(9, dtype=bool), np.array([r != "redundant" for r in obs.reason])])
    return keep, [nm for nm, r in zip(live_names, obs.reason, strict=True) if r == "redundant"]


def _prior_info(k: int) -> np.ndarray:
    """P: the base and TCP (9) nearly free, every kept error entry its prior (1 in prior units)."""
    return np.diag(np.concatenate([np.full(9, 1e-6), np.ones(k - 9)]))


@dataclass(frozen=True)
class KinematicsDesign:
    """The designed poses (visit order) and what they are predicted to give.

    ``predicted[n - 1]`` is the predicted 1σ after the first ``n`` poses of the greedy choice
    (with the common poses): base translation and rotation (largest tracker axis: mm, arcsec) and
    the TCP (largest axis, mm), in the identified model's frames (the redundant entries, which
    only rename the base and TCP frames, left out), from the Bayesian covariance (H + P)⁻¹ at the
    config's point σ. ``needed`` is the count that meets the targets (None: not met).
    """

    poses: list[Pose]
    predicted: list[dict[str, float]]
    point_sigma_mm: float
    needed: int | None
    redundant: list[str] = field(default_factory=list)
    #: the base + TCP fit's predicted base error and the expected gain (procedure/design/kingain.py)
    gain: GainPrediction | None = None
    #: the target it was designed to (``[procedure.kinematics]``'s, in words), None without one
    target: str | None = None

    def summary(self) -> str:
        p = self.predicted[len(self.poses) - 1] if self.poses else {}
        s = (f"{len(self.poses)} poses designed for the identification; predicted 1σ (point σ "
             f"{self.point_sigma_mm:.3f} mm): base {p.get('base_mm', float('nan')):.3f} mm, "
             f"{p.get('base_arcsec', float('nan')):.1f} arcsec, TCP {p.get('tcp_mm', float('nan')):.3f} mm")
        if self.target is not None:
            s += f" (target {self.target}: reached with {self.needed})"
        if self.gain is not None:
            s += "; " + self.gain.text()
        return s

    def as_dict(self) -> dict[str, Any]:
        return {"poses": len(self.poses), "point_sigma_mm": self.point_sigma_mm, "needed": self.needed,
                "predicted_by_count": self.predicted, "redundant_left_out": self.redundant,
                "predicted_gain": None if self.gain is None else self.gain.as_dict()}


def _targeted(kin: KinematicsConfig) -> bool:
    return kin.target_base_mm is not None or kin.target_base_arcsec is not None or kin.target_gain is not None


def _target_text(kin: KinematicsConfig) -> str:
    parts = []
    if kin.target_base_mm is not None:
        parts.append(f"base {kin.target_base_mm:g} mm")
    if kin.target_base_arcsec is not None:
        parts.append(f"{kin.target_base_arcsec:g} arcsec")
    if kin.target_gain is not None:
        parts.append(f"expected gain {kin.target_gain:g}×")
    return " and ".join(parts)


def _meets(kin: KinematicsConfig, p: dict[str, float], gain: GainPrediction | None) -> bool:
    return ((kin.target_base_mm is None or p["base_mm"] <= kin.target_base_mm)
            and (kin.target_base_arcsec is None or p["base_arcsec"] <= kin.target_base_arcsec)
            and (kin.target_gain is None or (gain is not None and min(gain.expected) >= kin.target_gain)))


def _predicted(c: np.ndarray) -> dict[str, float]:
    """1σ from the scaled posterior covariance c (rows of A are J · scales / σ)."""
    d = np.sqrt(np.clip(np.diag(c)[:9], 0.0, None)) * _BASE_SCALES
    return {"base_arcsec": float(d[0:3].max() * ARCSEC_PER_RAD), "base_mm": float(d[3:6].max()),
            "tcp_mm": float(d[6:9].max())}


def generate_kinematics_poses(kin: KinematicsConfig, home: Pose, *,
                              accept: Callable[[Pose], bool] | None = None,
                              common: Sequence[Pose] = (), tcp_guess_mm: np.ndarray | None = None,
                              candidates: int = 100) -> list[Pose]:
    """The poses of :func:`design_kinematics` (what the plan measures) for the nominal arm of
    ``kin.model``."""
    return design_kinematics(kin, home, nominal(kin.model), accept=accept, common=common,
                             tcp_guess_mm=tcp_guess_mm, candidates=candidates).poses


def _information(nom: Kinematics, sig: np.ndarray, q: np.ndarray, qc: np.ndarray, tcp: np.ndarray,
                 sigma_mm: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The candidates' whitened rows ``a`` (n, 3, k) and the information ``h`` (k, k) of the prior
    and the common poses at joints ``qc``, both without the redundant entries (named)."""
    a = _rows(nom, sig, q, tcp, sigma_mm)
    ac = _rows(nom, sig, qc, tcp, sigma_mm).reshape(-1, a.shape[-1])
    keep, redundant = _not_redundant(nom, sig, np.concatenate([ac, a.reshape(-1, a.shape[-1])]))
    a, ac = a[..., keep], ac[:, keep]
    return a, _prior_info(a.shape[-1]) + ac.T @ ac, redundant


def evaluate_kinematics(kin: KinematicsConfig, poses: Sequence[Pose], arm: Kinematics, *,
                        common: Sequence[Pose] = (), tcp_guess_mm: np.ndarray | None = None,
                        home_joints_rad: np.ndarray | None = None) -> KinematicsDesign:
    """What given identification poses (``[procedure.kinematics].poses``, in their order) are
    predicted to give with ``common``: the same figures as :func:`design_kinematics`' (no choice).
    ``arm``: the nominal arm of ``kin.model``."""
    sigma_mm = kin.point_sigma_mm
    nom, sig = arm, _prior_sigmas(arm, kin)
    tcp = np.array([0.0, 0.0, 100.0]) if tcp_guess_mm is None else np.asarray(tcp_guess_mm, float)
    q, qc = _joints(nom, poses, home_joints_rad), _joints(nom, common, home_joints_rad)
    a, h, redundant = _information(nom, sig, q, qc, tcp, sigma_mm)  # a: (nc, 3, k)
    predicted = []
    for ai in a:
        h = h + ai.T @ ai
        predicted.append(_predicted(np.linalg.inv(h)))
    gain = predict_gain(nom, sig, np.concatenate([qc, q]), tcp, sigma_mm,
                        info_threshold=kin.info_threshold, seed=kin.seed)
    return KinematicsDesign(list(poses), predicted, sigma_mm, None, redundant, gain)


def design_kinematics(kin: KinematicsConfig, home: Pose, arm: Kinematics, *,
                      accept: Callable[[Pose], bool] | None = None,
                      common: Sequence[Pose] = (), tcp_guess_mm: np.ndarray | None = None,
                      candidates: int = 100, home_joints_rad: np.ndarray | None = None) -> KinematicsDesign:
    """Up to ``kin.count`` flange poses chosen greedily to minimise trace (H + P)⁻¹ given
    ``common``; with a target, the first ones that meet it. A target that ``kin.count`` poses do
    not meet is refused here, before anything moves, with the σ they reach. ``arm``: the nominal
    arm of ``kin.model`` (the one the run's reach filter screens with, handed down).
    ``home_joints_rad``: the joints the arm stands at home (robcal init reads them; default the
    nominal arm's inverse kinematics from its own home joints), around which candidates are drawn."""
    sigma_mm = kin.point_sigma_mm
    target = _target_text(kin) if _targeted(kin) else None
    if kin.count == 0:
        return KinematicsDesign([], [], sigma_mm, None, target=target)
    assert kin.region_min_mm is not None and kin.region_max_mm is not None
    nom, sig = arm, _prior_sigmas(arm, kin)
    rng = np.random.default_rng(kin.seed)
    lo, hi = np.asarray(kin.region_min_mm), np.asarray(kin.region_max_mm)
    tcp = np.array([0.0, 0.0, 100.0]) if tcp_guess_mm is None else np.asarray(tcp_guess_mm, float)
    q_home = (nom.ik(home, nom.home_joints_rad) if home_joints_rad is None
              else np.asarray(home_joints_rad, dtype=float))
    spread = np.radians(JOINT_SPREAD_DEG[:nom.n_joints])
    lim = nom.joint_limits_rad
    cos_tilt = math.cos(math.radians(kin.tilt_deg))
    cos_turn = math.cos(math.radians(kin.turn_deg))
    cands: list[Pose] = []
    qs: list[np.ndarray] = []
    tries = 0
    while len(cands) < candidates and tries < candidates * 100:
        tries += 1
        q = np.clip(q_home + rng.uniform(-1.0, 1.0, nom.n_joints) * spread, lim[:, 0], lim[:, 1])
        if nom.n_joints == 6 and (q[4] * q_home[4] <= 0 or abs(q[4]) < WRIST_CLEARANCE_RAD):
            continue  # the wrist stays on home's side of A5 = 0 (straight moves avoid the singularity)
        m = nom.fk_matrix(q)  # the Pose (and its checks) only for the candidates that pass
        rot, pos = m[:3, :3], m[:3, 3]
        if np.any(pos < lo) or np.any(pos > hi):
            continue
        if float(np.linalg.norm(pos - home.translation_mm)) > kin.radius_mm:
            continue  # every move between designed poses stays one allowed step
        if np.trace(home.rotation.T @ rot) < 1.0 + 2.0 * cos_turn:
            continue  # within turn_deg of home's orientation (a streaming driver's correction limit)
        if float(rot[:, 2] @ home.rotation[:, 2]) < cos_tilt:
            continue  # the reflector (on the flange axis) would face too far from home's direction
        pose = Pose(rot, pos)
        if accept is None or accept(pose):
            cands.append(pose)
            qs.append(q)
    if len(cands) < kin.count:
        raise ConfigError(f"[procedure.kinematics]: only {len(cands)} reachable candidate poses found in "
                          f"the region, {kin.count} asked")
    q = np.array(qs)
    qc = _joints(nom, common, home_joints_rad)
    a, h, redundant = _information(nom, sig, q, qc, tcp, sigma_mm)  # a: (nc, 3, k)
    c = np.linalg.inv(h)
    chosen: list[int] = []
    predicted: list[dict[str, float]] = []
    needed = None
    targeted = target is not None
    expect: GainPrediction | None = None

    def gain_of(chosen_now: list[int]) -> GainPrediction:
        return predict_gain(nom, sig, np.concatenate([qc, q[chosen_now]]), tcp, sigma_mm,
                            info_threshold=kin.info_threshold, seed=kin.seed)

    for _ in range(kin.count):
        m = a @ c  # (nc, 3, k)
        s = np.eye(3) + np.einsum("nik,njk->nij", m, a)
        gain = np.einsum("nij,nji->n", np.linalg.inv(s), np.einsum("nik,njk->nij", m, m))
        gain[chosen] = -np.inf
        best = int(np.argmax(gain))
        chosen.append(best)
        mb, sb = m[best], s[best]
        c = c - mb.T @ np.linalg.solve(sb, mb)
        predicted.append(_predicted(c))
        if kin.target_gain is not None:  # the gain only where a target asks for it at every count
            expect = gain_of(chosen)
        if targeted and _meets(kin, predicted[-1], expect):
            needed = len(chosen)
            break
    if expect is None:
        expect = gain_of(chosen)
    if targeted and needed is None:
        p = predicted[-1]
        raise ConfigError(
            f"[procedure.kinematics]: target {target} (predicted 1σ, expected gain) not reached "
            f"with count = {kin.count} poses: they reach base {p['base_mm']:.3f} mm, "
            f"{p['base_arcsec']:.1f} arcsec, expected gain "
            f"{expect.expected[0]:.1f}×/{expect.expected[1]:.1f}×; "
            "raise count, widen the region (or [safety].max_step_mm) or relax the target")
    # visit order: from the one nearest home, nearest neighbour next (short moves, like every
    # generated set; the pre-flight still checks each step against [safety].max_step_mm)
    picked = sorted((cands[i] for i in chosen),
                    key=lambda p: float(np.linalg.norm(p.translation_mm - home.translation_mm)))
    return KinematicsDesign(short_tour(picked), predicted, sigma_mm, needed, redundant, expect, target)


__all__ = ["KinematicsDesign", "design_kinematics", "evaluate_kinematics", "generate_kinematics_poses",
           "predicted_trace"]
