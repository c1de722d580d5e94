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
from typing import Any

import numpy as np

from robcal.drivers.path_limits import PathLimiter
from robcal.errors import ConfigError, UnreachableError
from robcal.geometry import Pose
from robcal.kinematics import nominal
from robcal.procedure.setup.config import RunConfig


def kinematics_of(model: str | None) -> Any:
    """The nominal kinematic model named by ``[robot].model`` (None when not given)."""
    if model is None:
        return None
    try:
        return nominal(model)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"[robot].model: unknown robot model {model!r} ({exc})") from exc


def reach_filter(cfg: RunConfig) -> Callable[[Pose], bool]:
    """For generated poses: inside the safety box and, with a ``[robot].model``, reachable by
    the nominal arm (IK from home) within the joint limits."""
    model = cfg.robot.model
    lo, hi = np.asarray(cfg.safety.box_min_mm), np.asarray(cfg.safety.box_max_mm)

    def accept(pose: Pose) -> bool:
        p = pose.translation_mm
        if not (np.all(p >= lo) and np.all(p <= hi)):
            return False
        if model is None:
            return True
        return _reachable_from_home(model, pose.matrix.tobytes())

    if model is not None:
        _nominal_arm(model)  # an unknown model is refused here, before any pose is screened
    return accept


def path_limiter(cfg: RunConfig) -> PathLimiter | None:
    """The joint-speed limiter for straight-line moves of the configured arm (None without a
    ``[robot].model``): the pre-flight checks every planned move with it, and the session gives
    it to the robot driver, whose move_linear applies it again from the pose it actually holds."""
    kin = kinematics_of(cfg.robot.model)
    if kin is None:
        return None
    env = cfg.safety
    key = (cfg.robot.model, env, cfg.robot.accel_mm_s2, cfg.robot.move_timeout_s)
    if key not in _LIMITERS:  # one per arm and limits: the run reuses the pre-flight's walks
        _LIMITERS.clear()
        _LIMITERS[key] = PathLimiter(kin, max_joint_speed_rad_s=env.max_joint_speed_rad_s,
                                     max_angular_speed_rad_s=env.max_angular_speed_rad_s,
                                     max_joint_accel_rad_s2=env.max_joint_accel_rad_s2,
                                     default_accel_mm_s2=cfg.robot.accel_mm_s2 or 1000.0,
                                     max_duration_s=cfg.robot.move_timeout_s)
    return _LIMITERS[key]


_LIMITERS: dict[Any, PathLimiter] = {}


@functools.lru_cache(maxsize=4)
def _nominal_arm(model: str) -> Any:
    return kinematics_of(model)


@functools.lru_cache(maxsize=1 << 16)
def _reachable_from_home(model: str, base_from_flange: bytes) -> bool:
    """Whether the nominal arm ``model`` reaches the flange pose (4×4 float64 bytes) by IK from
    home. A pure function of its arguments, cached: a plan's poses are generated from seeds, so
    the same candidates are screened again whenever the plan is resolved (the run, its result's
    design section, the pre-flight)."""
    kin = _nominal_arm(model)
    m = np.frombuffer(base_from_flange, dtype=np.float64).reshape(4, 4)
    try:
        kin.ik(Pose(m[:3, :3], m[:3, 3]), kin.home_joints_rad)
    except UnreachableError:
        return False
    return True


__all__ = ["kinematics_of", "path_limiter", "reach_filter"]
