"""Joint-space moves to a Cartesian target: every joint on one synchronous, jerk-limited profile.

Between two calibration poses where no tool path is required a straight line of the flange is
not the fastest way: the wrist may have to turn far more along the line than between its ends.
A *joint path* goes from the joints held now to the inverse kinematics of the target (the
solution nearest the joints held) along a straight line in joint space, ``q(s) = q0 + s·Δq``,
with ``s(t)`` ruckig's time-optimal jerk-limited rest-to-rest profile (Berscheid & Kröger, RSS
2021) under the limits of every joint divided by its share of the way (so all joints start and
stop together, none beyond its speed, acceleration or jerk limit). The path is checked before
anything is sent:

- both ends within the joint limits (the envelope's and the arm's own; a straight line between
  two points inside a box of joint limits stays inside it);
- the flange's swept path inside the safety box, sampled every :data:`SWEEP_STEP_DEG` of the
  joint that turns most (like the pre-flight's line walk); a path leaving the box is
  :class:`SweepOutsideError`, and the callers then go straight instead (a straight line between
  two points inside the box stays inside it: the box is convex).

The pre-flight (procedure/run/preflight.py) plans the same paths from the planned targets; the robot
(:meth:`robcal.drivers.robot.Robot.move_joint_path`) plans them again from the joints it holds.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from robcal.errors import SafetyError, UnreachableError
from robcal.geometry import Pose

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: The swept path is sampled at least every this many degrees of the joint that turns most.
SWEEP_STEP_DEG = 2.0
MIN_SWEEP_SAMPLES, MAX_SWEEP_SAMPLES = 8, 96
#: Share of each joint's speed limit a joint path uses (the line walk keeps the same margin).
MARGIN = 0.9


class SweepOutsideError(SafetyError):
    """The flange's path of a joint move leaves the safety box (the caller may go straight)."""


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of a joint path (rad/s, rad/s², rad/s³)."""

    speed: tuple[float, ...]
    accel: tuple[float, ...]
    jerk: tuple[float, ...]

    @staticmethod
    def of(speed: Any, accel: float, jerk: float, n: int) -> JointLimits:
        v = np.broadcast_to(np.asarray(speed, dtype=float), (n,))
        return JointLimits(tuple(float(x) for x in v), (float(accel),) * n, (float(max(jerk, accel)),) * n)


@dataclass(frozen=True)
class JointMove:
    """A planned joint path: ends (rad), duration (s) and the profile of the path parameter."""

    q_start: FloatArray
    q_end: FloatArray
    duration_s: float
    v_s: float  # the limits of s (1/s, 1/s², 1/s³) the profile was planned with
    a_s: float
    j_s: float

    @property
    def peak_joint_speed_rad_s(self) -> FloatArray:
        return np.abs(self.q_end - self.q_start) * self.v_s

    def s_at(self, t: FloatArray) -> FloatArray:
        """The path parameter at times ``t`` (s, from the start; clipped to the duration)."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration_s)
        if self.duration_s <= 0.0:
            return np.ones_like(t)
        traj = _profile(self.v_s, self.a_s, self.j_s)
        return np.array([traj.at_time(float(tk))[0][0] for tk in t.tolist()], dtype=np.float64)

    def joints_at(self, t: FloatArray) -> FloatArray:
        s = self.s_at(t)
        return self.q_start[None, :] + s[:, None] * (self.q_end - self.q_start)[None, :]


def _profile(v: float, a: float, j: float) -> Trajectory:
    inp = InputParameter(1)
    inp.current_position, inp.target_position, inp.max_velocity = [0.0], [1.0], [v]
    traj = Trajectory(1)
    for scale in (1.0, 1.0 - 1e-6, 1.0 - 1e-4):  # ruckig's rare exact-boundary refusals
        inp.max_acceleration, inp.max_jerk = [a * scale], [j * scale]
        try:
            if Ruckig(1).calculate(inp, traj) in (Result.Working, Result.Finished):
                return traj
        except RuckigError:
            pass
    raise SafetyError(f"joint path: ruckig could not plan the profile (v {v}, a {a}, j {j})")


def plan_joint_move(kin: Any, q_start: FloatArray, target: Pose, limits: JointLimits, *,
                    envelope: Any = None, what: str = "joint move") -> JointMove:
    """Plan the joint path from ``q_start`` to ``target`` (``base_from_flange``) and check it (see
    the module docstring). Raises :class:`SafetyError` (unreachable, outside the joint limits),
    :class:`SweepOutsideError` (the flange's path leaves ``envelope``'s box)."""
    q0 = np.asarray(q_start, dtype=np.float64)
    try:
        q1 = np.asarray(kin.ik(target, q0), dtype=np.float64)
    except UnreachableError as exc:
        raise SafetyError(f"{what}: the target is not reachable by the nominal arm ({exc})") from exc
    lim = np.asarray(kin.joint_limits_rad, dtype=np.float64)
    for q in (q0, q1):
        bad = np.flatnonzero((q < lim[:, 0] - 1e-9) | (q > lim[:, 1] + 1e-9))
        if bad.size:
            i = int(bad[0])
            raise SafetyError(f"{what}: joint A{i + 1} at {math.degrees(q[i]):.2f}° is outside the arm's "
                              f"limits [{math.degrees(lim[i, 0]):.1f}°, {math.degrees(lim[i, 1]):.1f}°]")
        if envelope is not None and envelope.joint_limits_rad is not None:
            envelope.check_joints(q)
    dq = q1 - q0
    span = float(np.abs(dq).max())
    if envelope is not None and span > 0:
        n = int(np.clip(math.ceil(math.degrees(span) / SWEEP_STEP_DEG), MIN_SWEEP_SAMPLES, MAX_SWEEP_SAMPLES))
        frac = np.arange(1, n) / n
        ps = kin.fk_matrices(q0[None, :] + frac[:, None] * dq[None, :])[:, :3, 3]
        for k, p in zip(range(1, n), ps, strict=True):
            try:
                envelope.check_point(p, what=f"{what} at {100 * k / n:.0f} % of its joint path")
            except SafetyError as exc:
                raise SweepOutsideError(str(exc)) from exc
    return JointMove(q0, q1, *_timing(dq, limits))


def _timing(dq: FloatArray, limits: JointLimits) -> tuple[float, float, float, float]:
    """(duration s, limits of s) of the synchronous profile for joint displacements ``dq``."""
    active = np.abs(dq) > 1e-12
    if not active.any():
        return 0.0, math.inf, math.inf, math.inf
    share = np.abs(dq[active])

    def tightest(x: tuple[float, ...]) -> float:
        return float(np.min(np.asarray(x, dtype=float)[active] / share))

    v_s, a_s, j_s = tightest(limits.speed), tightest(limits.accel), tightest(limits.jerk)
    return float(_profile(v_s, a_s, j_s).duration), v_s, a_s, j_s


def path_duration(q_start: FloatArray, q_end: FloatArray, limits: JointLimits) -> float:
    """How long the joint path between two joint vectors takes (s), unchecked (to order targets)."""
    return _timing(np.asarray(q_end, dtype=float) - np.asarray(q_start, dtype=float), limits)[0]


def joint_path_limits(kin: Any, envelope: Any, accel_rad_s2: float, jerk_rad_s3: float,
                      speed_cap_rad_s: float | None = None) -> JointLimits:
    """The limits a joint path runs at: :data:`MARGIN` of the lower of ``[safety]``'s joint speed
    and the arm's own, the driver's acceleration and jerk (the envelope's acceleration limit,
    where set, caps the acceleration), and the driver's own joint-speed cap where it has one
    (``speed_cap_rad_s``: KUKA RSI's held-cycle limit, drivers/kuka_rsi/holds.py)."""
    n = kin.n_joints
    own = np.asarray(getattr(kin, "max_joint_speed_rad_s", np.full(n, np.inf)), dtype=float)
    v = MARGIN * np.minimum(np.full(n, float(envelope.max_joint_speed_rad_s)), own)
    if speed_cap_rad_s is not None:
        v = np.minimum(v, float(speed_cap_rad_s))
    a = accel_rad_s2
    if envelope.max_joint_accel_rad_s2 is not None:
        a = min(a, MARGIN * float(envelope.max_joint_accel_rad_s2))
    return JointLimits.of(v, a, jerk_rad_s3, n)


def move_along_joint_path(robot: Any, target: Pose, timeout_s: float) -> bool:
    """:meth:`robcal.drivers.robot.Robot.move_joint_path` for a robot that takes joint paths: plan
    from the joints it holds (the inverse kinematics of its pose when its joints are not this
    pose's), check, and execute (``move_joints`` where the back-end takes joint targets, else its
    ``_move_joint_path_internal``). False, with nothing sent, when the path would leave the box."""
    kin = robot.path_limit.kin
    pose = robot._read_pose_internal().base_from_flange
    q0 = None
    try:
        q = np.asarray(robot._read_joints_internal().joints_rad, dtype=np.float64)
        at = kin.fk_matrix(q) if q.size == kin.n_joints else None
        if at is not None and float(np.linalg.norm(at[:3, 3] - pose.translation_mm)) < 1.0:
            q0 = q
    except Exception:  # a back-end that reads no joints: the IK of the pose
        q0 = None
    what = f"{robot.name} joint move to {np.round(target.translation_mm, 1).tolist()} mm"
    limits = joint_path_limits(kin, robot.envelope, *robot.joint_path_dynamics())
    try:
        q0 = kin.ik(pose, kin.home_joints_rad) if q0 is None else q0
        jm = plan_joint_move(kin, q0, target, limits, envelope=robot.envelope, what=what)
    except SweepOutsideError as exc:
        log.info("%s: going straight", exc)
        return False
    robot.envelope.check_point(target.translation_mm)
    log.info("%s: %.2f s", what, jm.duration_s)
    if robot.capabilities.joint_moves:
        robot.move_joints(jm.q_end, speed_rad_s=min(limits.speed), accel_rad_s2=limits.accel[0],
                          timeout_s=timeout_s)
    else:
        robot._move_joint_path_internal(jm, target, timeout_s)
    return True
