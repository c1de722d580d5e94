"""Commissioning, step 2: the safety box, the tracker's view and the procedure's targets around home.

Everything here is computed from the :class:`~robcal.procedure.commission.survey.Survey` and the
operator's answers, before anything moves again:

- :func:`singularity` / :func:`refuse_singular_home`: the smallest singular value of the nominal
  arm's Jacobian at home (translation rows in metres, so both halves are about 1 for a 1 m arm);
  a home below :data:`HOME_SINGULAR` is refused with the one-joint turn that leaves it best.
- :func:`default_box`: a box of the stated size around home, each face pulled in to the last
  point (home orientation) the nominal arm reaches within its limits and clear of singularities.
- :class:`SightModel`: the tracker where the survey put it; a target is visible when its reflector
  lies within the tracker's range and faces it within the acceptance cone less a margin. The
  reflector's axis (flange frame) is the one the operator gives (``--facing``, as mounted), else
  the direction to the tracker at home (the operator aimed it there); ``--check-sight`` confirms
  on the real cell.
- :func:`design_targets`: the design code's generators (:mod:`robcal.procedure.design.generate`)
  with a filter that adds the tracker's view to the box and reach; TCP poses turn about the
  reflector's axis (so it keeps facing the tracker) and tilt within the cone. A tracker that can
  see fewer than half of the candidates in the box is refused with what to change.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robcal.errors import ConfigError, UnreachableError
from robcal.geometry import Pose, exp_so3
from robcal.kinematics import Kinematics
from robcal.procedure.design.generate import generate_positions, generate_tcp_poses, short_tour
from robcal.procedure.setup.config import GenerateConfig

#: the smallest singular value (Jacobian, translation rows in m) below which home is refused
HOME_SINGULAR = 0.06
#: designed targets and the box's faces stay above this
TARGET_SINGULAR = 0.04
#: the acceptance used for the design is the reflector's less this (deg)
SIGHT_MARGIN_DEG = 5.0
#: candidates screened per TCP design (half as many for the sample and verification points): each
#: costs an inverse kinematics, and the greedy choice gains little beyond ~100
CANDIDATES = 120
#: verification points lie within this share of the way from home to each face of the box
VERIFY_SHARE = 0.75
#: a tracker that sees fewer than this share of the reachable candidates is refused
MIN_VISIBLE_SHARE = 0.5


def singularity(kin: Kinematics, q_rad: np.ndarray) -> float:
    """The smallest singular value of the nominal Jacobian at ``q_rad`` (translation rows in m)."""
    j = np.array(kin.jacobian(q_rad), dtype=float)
    j[:3] /= 1000.0
    return float(np.linalg.svd(j, compute_uv=False)[-1])


def way_out(kin: Kinematics, q_rad: np.ndarray, step_deg: float = 20.0) -> tuple[int, float, float]:
    """The one-joint turn of ``step_deg`` (within the limits) that raises :func:`singularity`
    most: (joint, 1-based; the turn in deg; the value it gives)."""
    best = (0, 0.0, -1.0)
    for j in range(kin.n_joints):
        for d in (step_deg, -step_deg):
            q = np.array(q_rad, dtype=float)
            q[j] += math.radians(d)
            if kin.within_limits(q):
                v = singularity(kin, q)
                if v > best[2]:
                    best = (j + 1, d, v)
    return best


def refuse_singular_home(kin: Kinematics, q_rad: np.ndarray) -> float:
    s = singularity(kin, q_rad)
    if s < HOME_SINGULAR:
        deg = ", ".join(f"{v:.1f}" for v in np.degrees(q_rad))
        joint, turn, after = way_out(kin, q_rad)
        raise ConfigError(
            f"home is near a singularity of the {kin.name} (joints [{deg}] deg; smallest singular "
            f"value of the Jacobian {s:.3f}, at least {HOME_SINGULAR:g} needed): jog the arm away "
            f"from it, e.g. turn joint {joint} by {turn:+g} deg (that gives {after:.2f}), then run "
            "robcal init again")
    return s


def _ok(kin: Kinematics, pose: Pose, seed: np.ndarray) -> np.ndarray | None:
    try:
        q = kin.ik(pose, seed)
    except UnreachableError:
        return None
    if not kin.within_limits(q) or singularity(kin, q) < TARGET_SINGULAR:
        return None
    return q


def default_box(kin: Kinematics, home: Pose, q_home: np.ndarray, size_mm: float,
                step_mm: float = 10.0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A cube of side ``size_mm`` centred on home, each face pulled in to what the arm reaches
    (home orientation, clear of singularities); returns (min, max, the faces that were clipped)."""
    half = size_mm / 2.0
    p0 = home.translation_mm
    lo, hi = p0 - half, p0 + half
    clipped = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            q = q_home
            reach = 0.0
            d = step_mm
            while d <= half + 1e-9:
                off = np.zeros(3)
                off[axis] = sign * d
                q_new = _ok(kin, Pose(home.rotation, p0 + off), q)
                if q_new is None:
                    break
                q, reach = q_new, d
                d += step_mm
            if reach < half - 1e-9:
                clipped.append(f"{'-+'[sign > 0]}{'XYZ'[axis]} to {reach:g} mm")
                if sign < 0:
                    lo[axis] = p0[axis] - reach
                else:
                    hi[axis] = p0[axis] + reach
    return lo, hi, clipped


@dataclass(frozen=True)
class SightModel:
    """The tracker as the survey located it (base frame) and the reflector's axis (flange frame)."""

    tracker_mm: np.ndarray
    facing_flange: np.ndarray
    tcp_mm: np.ndarray
    acceptance_deg: float
    range_mm: tuple[float, float]

    def off_deg(self, pose: Pose) -> float:
        """The angle between the reflector's axis at ``pose`` and the beam to the tracker (deg)."""
        p = pose.apply(self.tcp_mm)
        d = self.tracker_mm - p
        c = float((pose.rotation @ self.facing_flange) @ d) / max(float(np.linalg.norm(d)), 1e-9)
        return math.degrees(math.acos(max(-1.0, min(1.0, c))))

    def why_not(self, pose: Pose) -> str:
        """"" when the tracker sees the reflector at ``pose``, else the reason."""
        p = pose.apply(self.tcp_mm)
        d = self.tracker_mm - p
        dist = float(np.linalg.norm(d))
        lo, hi = self.range_mm
        if not lo <= dist <= hi:
            return "out of range"
        if self.off_deg(pose) > self.acceptance_deg:
            return "reflector turned away"
        return ""


def sight_model(tracker_mm: np.ndarray, home: Pose, tcp_mm: np.ndarray, acceptance_deg: float,
                range_m: tuple[float, float], facing_flange: np.ndarray | None = None) -> SightModel:
    """The tracker's view. ``facing_flange``: the reflector's axis in the flange frame as mounted
    (asked); None: the direction to the tracker at home (the operator aimed it there). A home
    where the given axis is already outside the cone is refused."""
    b = home.apply(tcp_mm)
    u = (tracker_mm - b) / float(np.linalg.norm(tracker_mm - b))
    if facing_flange is None:
        facing = home.rotation.T @ u
    else:
        facing = np.asarray(facing_flange, dtype=float) / float(np.linalg.norm(facing_flange))
    model = SightModel(tracker_mm, facing, tcp_mm, acceptance_deg - SIGHT_MARGIN_DEG,
                       (range_m[0] * 1000.0, range_m[1] * 1000.0))
    off = math.degrees(math.acos(max(-1.0, min(1.0, float((home.rotation @ facing) @ u)))))
    if off > model.acceptance_deg:
        raise ConfigError(f"at home the reflector's axis is {off:.1f}° off the beam to the tracker (the "
                          f"design keeps within ±{model.acceptance_deg:g}°, the reflector's "
                          f"±{acceptance_deg:g}° less {SIGHT_MARGIN_DEG:g}°): turn the reflector (or the "
                          "flange) towards the tracker at home, or check --facing")
    return model


@dataclass
class Screen:
    """The filter every designed pose passes, with a tally of why candidates were dropped."""

    kin: Kinematics
    q_home: np.ndarray
    box: tuple[np.ndarray, np.ndarray]
    sight: SightModel
    tally: Counter[str] = field(default_factory=Counter)
    skip: Callable[[Pose], bool] | None = None

    def __call__(self, pose: Pose) -> bool:
        p = pose.translation_mm
        if np.any(p < self.box[0]) or np.any(p > self.box[1]):
            self.tally["outside the box"] += 1
            return False
        why = self.sight.why_not(pose)  # the cheap test first: an inverse kinematics costs ~10 ms
        if why:
            self.tally[why] += 1
            return False
        if _ok(self.kin, pose, self.q_home) is None:
            self.tally["unreachable or near a singularity"] += 1
            return False
        if self.skip is not None and self.skip(pose):
            self.tally["seen to be blocked"] += 1
            return False
        self.tally["visible"] += 1
        return True

    def refuse_if_blind(self, advice: str) -> None:
        inside = sum(v for k, v in self.tally.items() if k != "outside the box")
        seen = inside - sum(self.tally[k] for k in ("out of range", "reflector turned away"))
        if inside and seen < MIN_VISIBLE_SHARE * inside:
            lost = ", ".join(f"{k}: {self.tally[k]}" for k in ("out of range", "reflector turned away")
                             if self.tally[k])
            raise ConfigError(f"the tracker can see only {seen} of the {inside} candidate poses in the box "
                              f"around home ({lost}): {advice}")


def _frame_to(facing: np.ndarray) -> np.ndarray:
    """A rotation Q with Q·z = ``facing`` (the flange frame turned so its z is the reflector's axis)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, facing)
    s, c = float(np.linalg.norm(axis)), float(z @ facing)
    if s < 1e-9:
        return np.eye(3) if c > 0 else exp_so3([math.pi, 0.0, 0.0])
    return exp_so3(axis / s * math.atan2(s, c))


@dataclass(frozen=True)
class DesignedTargets:
    axis_distance_mm: float
    tcp: list[Pose]
    sample: list[Pose]
    verify: list[Pose]
    tcp_tilt_deg: float
    tcp_spread_mm: float
    verify_share: float = VERIFY_SHARE


def design_targets(home: Pose, screen: Screen, *, n_tcp: int, n_sample: int, n_verify: int,
                   seed: int, tcp_guess_mm: np.ndarray, advice: str, axis_mm: float = 300.0,
                   tcp_spread_mm: float = 150.0) -> DesignedTargets:
    """The procedure's targets around ``home`` (flange poses, base frame), every one through
    ``screen``; axis moves as long as the box allows (at most ``axis_mm``)."""
    lo, hi = screen.box
    p0 = home.translation_mm
    room = float(np.min(hi - p0))
    axis = math.floor(min(axis_mm, 0.9 * room))
    if axis < 50.0:
        raise ConfigError(f"home is {room:.0f} mm from the safety box's upper faces (+X/+Y/+Z): the axis "
                          "moves need at least 50 mm; jog home away from them or give a larger box")
    tilt = max(5.0, min(20.0, screen.sight.acceptance_deg - 5.0))
    q = _frame_to(screen.sight.facing_flange)
    home_q = Pose(home.rotation @ q, p0)
    axes = [Pose(home.rotation @ q, p0 + np.eye(3)[i] * axis) for i in range(3)] + [home_q]

    def accept_q(pose: Pose) -> bool:
        return screen(Pose(pose.rotation @ q.T, pose.translation_mm))

    region_lo = np.maximum(lo, p0 - tcp_spread_mm)
    region_hi = np.minimum(hi, p0 + tcp_spread_mm)
    try:
        gen = GenerateConfig(count=n_tcp, region_min_mm=tuple(region_lo), region_max_mm=tuple(region_hi),
                             tilt_deg=tilt, seed=seed, spin_deg=90.0)
        tcp_q = generate_tcp_poses(gen, home_q, accept=accept_q, common=axes,
                                   tcp_guess_mm=q.T @ tcp_guess_mm, candidates=CANDIDATES)
        tcp = short_tour([Pose(p.rotation @ q.T, p.translation_mm) for p in tcp_q])
        box = (tuple(float(v) for v in lo), tuple(float(v) for v in hi))
        sample = generate_positions(GenerateConfig(count=n_sample, region_min_mm=box[0], region_max_mm=box[1],
                                                   tilt_deg=0.0, seed=seed + 1), home.rotation,
                                    phase="sample", accept=screen, candidates=CANDIDATES // 2)
        # verification points inside the part of the box the fit's points surround (3/4 of the way
        # from home to each face): the base and TCP are checked where they were determined
        v_lo = tuple(float(v) for v in p0 - VERIFY_SHARE * (p0 - lo))
        v_hi = tuple(float(v) for v in p0 + VERIFY_SHARE * (hi - p0))
        verify = generate_positions(GenerateConfig(count=n_verify, region_min_mm=v_lo,
                                                   region_max_mm=v_hi, tilt_deg=0.0, seed=seed + 2),
                                    home.rotation, phase="verify", accept=screen,
                                    candidates=CANDIDATES // 2) if n_verify else []
    except ConfigError as exc:
        screen.refuse_if_blind(advice)
        raise ConfigError(f"cannot design the procedure around this home: {exc}; a larger box, "
                          "another home or fewer targets may help") from exc
    screen.refuse_if_blind(advice)
    return DesignedTargets(float(axis), tcp, sample, verify, tilt, tcp_spread_mm, VERIFY_SHARE)


__all__ = ["DesignedTargets", "Screen", "SightModel", "default_box", "design_targets",
           "refuse_singular_home", "sight_model", "singularity", "way_out"]
