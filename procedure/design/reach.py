"""Which generated poses the cell allows, the nominal arm the config names, and its path limiter.

A generated pose is kept when its flange lies inside the safety box and, with a
``[robot].model``, the nominal arm reaches it by inverse kinematics from home within its joint
limits. The run, its pre-flight and its result's design section all screen with this one filter.
The same arm limits the joint speed along every straight-line move (:func:`path_limiter`: the
pre-flight checks the plan with it, the session hands it to the robot driver).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.drivers.path_limits import PathLimiter
from robcal.errors import ConfigError, UnreachableError
from robcal.geometry import Pose
from robcal.kinematics import Kinematics, nominal
from robcal.procedure.setup.config import RunConfig


def kinematics_of(model: str | None) -> Any:
    """The nominal kinematic model named by ``[robot].model`` (None when not given)."""
    if model is None:
        return None
    try:
        return nominal(model)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"[robot].model: unknown robot model {model!r} ({exc})") from exc


@dataclass(frozen=True)
class ArmReach:
    """What the configured arm allows, derived once from ``[robot]`` and ``[safety]``: the nominal
    arm (``[robot].model``; None without one), the filter of generated poses and the joint-speed
    limiter of straight-line moves (None without an arm). The session derives it once and hands
    its parts on: the filter and the arm to the designs, the arm to the tour, the limiter to the
    pre-flight and the robot."""

    arm: Kinematics | None
    accept: Callable[[Pose], bool]
    limiter: PathLimiter | None


def arm_reach(cfg: RunConfig) -> ArmReach:
    """The :class:`ArmReach` of ``cfg``: an unknown ``[robot].model`` is refused here, before any
    pose is screened."""
    model = cfg.robot.model
    arm = None if model is None else _nominal_arm(model)
    accept = _screen(cfg, arm)
    if arm is None:
        return ArmReach(None, accept, None)
    env = cfg.safety
    key = (model, env, cfg.robot.accel_mm_s2, cfg.robot.move_timeout_s)
    if key not in _LIMITERS:  # one per arm and limits: the run reuses the pre-flight's walks
        _LIMITERS.clear()
        _LIMITERS[key] = PathLimiter(arm, max_joint_speed_rad_s=env.max_joint_speed_rad_s,
                                     max_angular_speed_rad_s=env.max_angular_speed_rad_s,
                                     max_joint_accel_rad_s2=env.max_joint_accel_rad_s2,
                                     default_accel_mm_s2=cfg.robot.accel_mm_s2 or 1000.0,
                                     max_duration_s=cfg.robot.move_timeout_s)
    return ArmReach(arm, accept, _LIMITERS[key])


def _screen(cfg: RunConfig, arm: Kinematics | None) -> Callable[[Pose], bool]:
    """The filter of :func:`reach_filter` for ``arm``, the nominal arm of ``[robot].model``."""
    lo, hi = np.asarray(cfg.safety.box_min_mm), np.asarray(cfg.safety.box_max_mm)

    def accept(pose: Pose) -> bool:
        p = pose.translation_mm
        if not (np.all(p >= lo) and np.all(p <= hi)):
            return False
        if arm is None:
            return True
        return _reachable_from_home(arm, pose.matrix.tobytes())

    return accept


def reach_filter(cfg: RunConfig) -> Callable[[Pose], bool]:
    """For generated poses: inside the safety box and, with a ``[robot].model``, reachable by
    the nominal arm (IK from home) within the joint limits (:attr:`ArmReach.accept`). An unknown
    model is refused here, before any pose is screened."""
    model = cfg.robot.model
    return _screen(cfg, None if model is None else _nominal_arm(model))


def path_limiter(cfg: RunConfig) -> PathLimiter | None:
    """The joint-speed limiter for straight-line moves of the configured arm (None without a
    ``[robot].model``; :attr:`ArmReach.limiter`): the pre-flight checks every planned move with
    it, and the session gives it to the robot driver, whose move_linear applies it again from
    the pose it actually holds."""
    return arm_reach(cfg).limiter


_LIMITERS: dict[Any, PathLimiter] = {}


@functools.lru_cache(maxsize=4)
def _nominal_arm(model: str) -> Any:
    """The nominal arm of ``model``, one object per model (the reach cache is keyed on it)."""
    return kinematics_of(model)


@functools.lru_cache(maxsize=1 << 16)
def _reachable_from_home(arm: Kinematics, base_from_flange: bytes) -> bool:
    """Whether the nominal ``arm`` (one per model: :func:`_nominal_arm`) reaches the flange pose
    (4×4 float64 bytes) by IK from home. A pure function of its arguments, cached: a plan's poses
    are generated from seeds, so the same candidates are screened again whenever the plan is
    resolved (the run, its result's design section, the pre-flight)."""
    m = np.frombuffer(base_from_flange, dtype=np.float64).reshape(4, 4)
    try:
        arm.ik(Pose(m[:3, :3], m[:3, 3]), arm.home_joints_rad)
    except UnreachableError:
        return False
    return True


__all__ = ["ArmReach", "arm_reach", "kinematics_of", "path_limiter", "reach_filter"]
