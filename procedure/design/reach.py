"""Which generated poses the cell allows, and the nominal arm the config names.

A generated pose is kept when its flange lies inside the safety box and, with a
``[robot].model``, the nominal arm reaches it by inverse kinematics from home within its joint
limits. The run, its pre-flight and its result's design section all screen with this one filter.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np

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
    if model is not None:
        kinematics_of(model)  # an unknown model is refused here, as before
    lo, hi = np.asarray(cfg.safety.box_min_mm), np.asarray(cfg.safety.box_max_mm)

    def accept(pose: Pose) -> bool:
        p = pose.translation_mm
        if not (np.all(p >= lo) and np.all(p <= hi)):
            return False
        if model is None:
            return True
        return _reachable_from_home(model, pose.matrix.tobytes())

    return accept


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


__all__ = ["kinematics_of", "reach_filter"]
