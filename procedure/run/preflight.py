"""Pre-flight checks: everything the plan will do is checked before the robot moves.

The pre-flight runs *the plan itself* without hardware (like bluesky's ``check_limits``):
:func:`simulate` drives the same generator the runner will execute, answering every settle with
the last move's target (reached exactly) and every measurement with a stand-in point, and
records each move and measurement. The checks below read that record, so a move added to a plan
is checked without any other edit; no second list of the plan's moves exists.

Refused (raises :class:`~robcal.errors.SafetyError` or :class:`~robcal.errors.ConfigError`):
a target outside the safety box, a step longer than ``max_step_mm``, a target the nominal
kinematic model cannot reach (when ``[robot].model`` names one), fewer than 3 TCP poses or a
TCP orientation set that does not determine the TCP; once the robot is connected and before it
moves, a target beyond its correction range (:func:`check_correction_range`). Warned (journaled
and reported): a poorly conditioned TCP set, axis moves short for the tracker's noise.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robcal.drivers.joint_path import SweepOutsideError, joint_path_limits, plan_joint_move
from robcal.drivers.path_limits import PathLimiter
from robcal.drivers.robot import CorrectionRange
from robcal.errors import ConfigError, DegenerateGeometryError, SafetyError, UnreachableError
from robcal.geometry import Pose
from robcal.procedure.design.reach import kinematics_of, path_limiter
from robcal.procedure.design.tour import Tour, tour_of
from robcal.procedure.run.plans import Plan
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import (
    Checkpoint,
    Measure,
    MeasuredPoint,
    Move,
    Note,
    Settle,
    SettledReading,
)
from robcal.solver.tcp import tcp_distance_principle

# thresholds, documented in docs/procedure.md
TCP_COND_WARN = 30.0
AXIS_DIRECTION_WARN_RAD = 200e-6
AXIS_MIN_MM = 50.0
ASSUMED_RANGE_MM = 5000.0


@dataclass(frozen=True)
class Finding:
    severity: str  # "warning" (refusals raise instead)
    code: str
    message: str
    details: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"severity": self.severity, "code": self.code, "message": self.message}
        if self.details:
            out["details"] = list(self.details)
        return out


@dataclass
class SimulatedRun:
    """What a plan does, recorded by :func:`simulate`: its moves in order, and each measurement
    with the flange pose it is taken at."""

    moves: list[Move] = field(default_factory=list)
    measures: list[tuple[Measure, Pose]] = field(default_factory=list)


def simulate(plan: Plan, *, max_steps: int = 1_000_000) -> SimulatedRun:
    """Drive ``plan`` without hardware and record what it does.

    A settle is answered as if the robot had reached the last move's target exactly; a
    measurement with a point at that flange pose (the flange position standing in for the
    tracker's); a checkpoint, a note or a step type that declares ``moves_robot = False`` (e.g.
    a tracker-only measurement) is answered with None. A plan that settles or measures before it
    moves anywhere, or that yields another step type (it could move the robot unchecked: teach
    it to this function when adding it to the runner), is refused.
    """
    run = SimulatedRun()
    response: Any = None
    for _ in range(max_steps):
        try:
            step = plan.send(response)
        except StopIteration:
            return run
        response = None
        if isinstance(step, Move):
            run.moves.append(step)
        elif isinstance(step, Settle | Measure):
            if not run.moves:
                raise ConfigError(f"the plan's {step.label}: settles or measures before any move")
            pose = run.moves[-1].target
            if isinstance(step, Settle):
                response = SettledReading.reached(pose)
            else:
                run.measures.append((step, pose))
                response = MeasuredPoint(phase=step.phase, index=step.index, label=step.label,
                                         repeat=step.repeat, base_from_flange=pose,
                                         joints_rad=np.zeros(0), tracker_mm=pose.translation_mm.copy(),
                                         robot={"simulated": True}, tracker={"simulated": True})
        elif not (isinstance(step, Checkpoint | Note) or getattr(type(step), "moves_robot", True) is False):
            raise ConfigError(f"the pre-flight cannot check a {type(step).__name__} step "
                              f"({step!r}): it does not know what it does")
    raise ConfigError(f"the plan did not end within {max_steps} steps")


def preflight(cfg: RunConfig, plan: Plan, *, tcp: bool = True,
              joint_paths: tuple[float, float, float | None] | None = None) -> list[Finding]:
    """:func:`preflight_with` the configured arm's joint-speed limiter
    (:func:`~robcal.procedure.design.reach.path_limiter`), derived from ``cfg`` here."""
    return preflight_with(cfg, plan, path_limiter(cfg), tcp=tcp, joint_paths=joint_paths)


def preflight_with(cfg: RunConfig, plan: Plan, limiter: PathLimiter | None, *, tcp: bool = True,
                   joint_paths: tuple[float, float, float | None] | None = None) -> list[Finding]:
    """Check what ``plan`` will do (it is driven here, without hardware: :func:`simulate`; pass
    a fresh generator, the run executes another one); ``tcp=False`` for a plan without TCP
    poses (a check). ``limiter``: the configured arm's joint-speed limiter (its nominal arm
    checks reach; None without a ``[robot].model``), the one the session hands the robot.
    ``joint_paths``: the robot moves ``path = "joint"`` moves along joint paths
    with this (acceleration rad/s², jerk rad/s³, the back-end's joint-speed cap rad/s or None)
    of every joint (:func:`robcal.procedure.run.session.probe_drivers`);
    None: they go straight and are walked as lines."""
    findings: list[Finding] = []
    env, sigma = cfg.safety, _point_sigma_mm(cfg)  # what the checks below read of the config
    run = simulate(plan)
    moves = [m.target for m in run.moves]
    for m in run.moves:
        env.check_point(m.target.translation_mm, what=f"[procedure] target {m.label}")
    for a, b in itertools.pairwise(moves):
        step = float(np.linalg.norm(b.translation_mm - a.translation_mm))
        if step > env.max_step_mm:
            raise SafetyError(f"the plan moves {step:.1f} mm in one step (from "
                              f"{np.round(a.translation_mm, 1).tolist()} to "
                              f"{np.round(b.translation_mm, 1).tolist()} mm), more than "
                              f"[safety].max_step_mm = {env.max_step_mm:g}")

    kin = None if limiter is None else limiter.kin
    if kin is not None:
        q = None
        for m in run.moves:
            seed = q if q is not None else kin.home_joints_rad
            try:
                q = kin.ik(m.target, seed)
            except UnreachableError as exc:
                raise SafetyError(f"[procedure] target {m.label} is not reachable by a nominal "
                                  f"{cfg.robot.model}: {exc}") from exc
            if env.joint_limits_rad is not None:
                env.check_joints(q)
        findings += joint_speed_findings(cfg, run.moves, limiter, joint_paths)

    if not tcp:
        return findings
    tcp_poses = [pose for step, pose in run.measures if step.phase == "tcp" and step.repeat == 0]
    if len(tcp_poses) < 3:
        raise ConfigError(f"[procedure]: {len(tcp_poses)} TCP poses; at least 3 with clearly "
                          "different orientations are needed")
    # the solver's own observability test on the planned orientations (it needs no tracker data:
    # the flange positions stand in for the tracker points), so a plan the solve would refuse
    # is refused before the robot moves
    try:
        est = tcp_distance_principle(tcp_poses, np.array([p.translation_mm for p in tcp_poses]),
                                     np.eye(3))
    except DegenerateGeometryError as exc:
        raise ConfigError(f"[procedure]: the planned TCP poses do not determine the TCP: {exc}") from exc
    cond = est.condition_number
    if cond > TCP_COND_WARN:
        findings.append(Finding("warning", "tcp_conditioning",
                                f"TCP orientation set poorly conditioned (condition {cond:.1f} > "
                                f"{TCP_COND_WARN:g}); the TCP will be weakly determined along flange "
                                f"direction {np.round(est.weak_direction, 2).tolist()}"))

    d = cfg.procedure.axis_distance_mm
    if d < AXIS_MIN_MM:
        raise ConfigError(f"[procedure].axis_distance_mm = {d:g} mm is too short for the initial "
                          f"rotation (at least {AXIS_MIN_MM:g} mm)")
    if sigma is not None:
        dir_sigma = math.sqrt(2.0) * sigma / d
        if dir_sigma > AXIS_DIRECTION_WARN_RAD:
            findings.append(Finding("warning", "axis_short",
                                    f"axis moves of {d:g} mm give the initial axes a direction "
                                    f"uncertainty of about {dir_sigma * 1e6:.0f} µrad for the "
                                    f"tracker noise ({sigma * 1000:.0f} µm); longer moves help"))
    return findings


def check_correction_range(plan: Plan, correction_range: CorrectionRange, start: Pose) -> int:
    """Refuse a plan with a target beyond the robot's correction range
    (:attr:`~robcal.drivers.robot.Capabilities.correction_range`, e.g. KUKA RSI's POSCORR and
    POSCORRMON) from ``start``, the pose its session started at (read once connected, before
    anything moves): a SafetyError naming the target with the correction it needs and the range,
    instead of a controller that stops the arm part way. The straight line between two targets
    within range stays within it (the range is convex). Returns the number of moves checked."""
    run = simulate(plan)
    for m in run.moves:
        why = correction_range.excess(start, m.target)
        if why:
            raise SafetyError(f"pre-flight: [procedure] target {m.label} {why}; nothing moved")
    return len(run.moves)


def joint_tour(cfg: RunConfig, joint_paths: tuple[float, float, float | None] | None) -> Tour | None:
    """:func:`~robcal.procedure.design.tour.tour_of` the configured arm (``[robot].model``),
    derived from ``cfg`` here."""
    return tour_of(kinematics_of(cfg.robot.model), cfg.safety, joint_paths)


def joint_speed_findings(cfg: RunConfig, moves: list[Move], limiter: PathLimiter | None,
                         joint_paths: tuple[float, float, float | None] | None = None) -> list[Finding]:
    """Every planned move, from the previous target, along its whole path. A straight line (and a
    ``path = "joint"`` move without ``joint_paths``) is walked: a move whose joints would exceed
    ``[safety].max_joint_speed_deg_s`` at its speed is slowed (a warning naming it; the driver then
    runs at the lowered speed), one that cannot be driven is refused. A joint path is planned as
    the robot will (robcal.drivers.joint_path): its ends within the joint limits, its swept flange
    path inside the box (sampled; one leaving it goes straight and is walked as a line, noted),
    each joint's peak speed within ``[safety]``."""
    if limiter is None:
        return []
    env = cfg.safety
    jl = None if joint_paths is None else joint_path_limits(limiter.kin, env, *joint_paths)
    slowed: list[tuple[float, str]] = []
    straight: list[str] = []
    n_joint = 0
    q = None
    pairs = list(itertools.pairwise(moves))
    for a, b in pairs:
        what = f"[procedure] move {a.label} → {b.label}"
        if jl is not None and b.path == "joint":
            q0 = q if q is not None else limiter.kin.ik(a.target, limiter.kin.home_joints_rad)
            try:
                jm = plan_joint_move(limiter.kin, q0, b.target, jl, envelope=env, what=what)
            except SweepOutsideError as exc:
                straight.append(str(exc))
            else:
                peak = jm.peak_joint_speed_rad_s
                if np.any(peak > limiter.max_qd * (1 + 1e-9)):
                    j = int(np.argmax(peak / limiter.max_qd))
                    raise SafetyError(f"{what}: its joint path turns A{j + 1} at "
                                      f"{math.degrees(peak[j]):.1f}°/s, over "
                                      f"{math.degrees(limiter.max_qd[j]):.1f}°/s")
                q = jm.q_end
                n_joint += 1
                continue
        speed = b.speed_mm_s or cfg.robot.speed_mm_s
        ps = limiter(a.target, b.target, speed, accel_mm_s2=cfg.robot.accel_mm_s2, q_start=q, what=what)
        q = ps.joints_end_rad
        if ps.lowered:
            slowed.append((ps.speed_mm_s / speed, ps.reason))
    out: list[Finding] = []
    if straight:
        out.append(Finding("warning", "joint_path_outside",
                           f"{len(straight)} moves go straight: their joint path would leave the "
                           f"safety box (the first: {straight[0]})", tuple(straight)))
    if slowed:
        worst = min(slowed)[1]
        out.append(Finding("warning", "joint_speed",
                           f"{len(slowed)} of {len(pairs) - n_joint} straight-line moves slowed to keep "
                           f"every joint within [safety].max_joint_speed_deg_s = "
                           f"{math.degrees(env.max_joint_speed_rad_s):g} along its line (details in the "
                           f"journal); the slowest: {worst}", tuple(r for _, r in slowed)))
    return out


def _point_sigma_mm(cfg: RunConfig) -> float | None:
    n = cfg.solver.noise
    if n is None:
        return None
    if n.sigma_mm is not None:
        return n.sigma_mm
    assert n.range_sigma_mm is not None and n.angle_sigma_rad is not None
    return max(n.range_sigma_mm, n.angle_sigma_rad * ASSUMED_RANGE_MM)
