"""Cartesian moves respect the joint speed limit along their whole straight path: the pre-flight
walks every planned move with the nominal inverse kinematics and lowers its speed (a finding
that names the move) or refuses it, and Robot.move_linear streams the move at that speed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import FakeRobot

from robcal.drivers.path_limits import PathLimiter
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import SafetyError
from robcal.geometry import Pose, exp_so3, log_so3
from robcal.kinematics import nominal
from robcal.procedure.design.reach import path_limiter, reach_filter
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.run.preflight import joint_speed_findings
from robcal.procedure.setup.config import load_config, parse_config
from robcal.procedure.setup.steps import Move

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "configs" / "kr16_geocom_dryrun.toml"
LIMIT = math.radians(30.0)


def issue_config():
    """The shipped dry-run with the verification region of the report: every generated point is
    inside the safety box, and the move verify[26] → verify[27] sweeps A3 from 49.6° to 12.2°."""
    raw = load_config(SHIPPED).raw
    raw["procedure"]["verify_generate"]["region_max_mm"] = [1350.0, 300.0, 2500.0]
    return parse_config(raw, file=str(SHIPPED))


def peak_joint_speed(kin, a: Pose, b: Pose, speed_mm_s: float, q0) -> float:
    """Independently of the limiter: IK every 0.5 mm along the line, at the given speed."""
    length = float(np.linalg.norm(b.translation_mm - a.translation_mm))
    n = max(int(length / 0.5), 50)
    w = log_so3(a.rotation.T @ b.rotation)
    q = np.asarray(q0, dtype=float)
    worst = 0.0
    for k in range(1, n + 1):
        s = k / n
        p = a.translation_mm + (b.translation_mm - a.translation_mm) * s
        qk = kin.ik(Pose(a.rotation @ exp_so3(w * s), p), q)
        worst = max(worst, float(np.abs(qk - q).max()) * n / (length / speed_mm_s))
        q = qk
    return worst


def test_the_reported_move_is_slowed_to_the_joint_limit() -> None:
    cfg = issue_config()
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg))
    verify = [t for t in targets["verify"]]
    a, b = verify[26], verify[27]
    kin = nominal("kr16_2")
    q_a = kin.ik(a.pose, kin.home_joints_rad)
    asked = peak_joint_speed(kin, a.pose, b.pose, cfg.robot.speed_mm_s, q_a)
    assert asked > 2 * LIMIT  # the move as planned drives A3 far past 30°/s
    limiter = path_limiter(cfg)
    ps = limiter(a.pose, b.pose, cfg.robot.speed_mm_s, q_start=q_a, what="verify[26] → verify[27]")
    assert ps.lowered and ps.speed_mm_s < cfg.robot.speed_mm_s / 2
    assert "A3" in ps.reason and "verify[26] → verify[27]" in ps.reason
    assert peak_joint_speed(kin, a.pose, b.pose, ps.speed_mm_s, q_a) <= LIMIT * 1.02


def test_preflight_findings_name_every_slowed_move() -> None:
    cfg = issue_config()
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg))
    moves = [Move(label=f"verify[{i}]", target=t.pose) for i, t in enumerate(targets["verify"])][25:29]
    found = joint_speed_findings(cfg, moves, path_limiter(cfg))
    (f,) = found
    assert f.code == "joint_speed" and "slowed" in f.message
    assert any("verify[26] → verify[27]" in d and "A3" in d for d in f.details)
    assert any("verify[26] → verify[27]" in d for d in f.to_json()["details"])


class SpeedRobot(FakeRobot):
    def __init__(self, envelope, start: Pose) -> None:
        super().__init__(envelope)
        self.pose = start
        self.speeds: list[float] = []

    def _move_linear_internal(self, target, speed_mm_s, accel_mm_s2, timeout_s):
        self.speeds.append(speed_mm_s)
        self.pose = target


def test_move_linear_streams_at_the_lowered_speed() -> None:
    cfg = issue_config()
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg))
    a, b = targets["verify"][26].pose, targets["verify"][27].pose
    robot = SpeedRobot(cfg.safety, a)
    robot.path_limit = path_limiter(cfg)
    with robot:
        robot.move_linear(b, speed_mm_s=cfg.robot.speed_mm_s)
    (v,) = robot.speeds
    assert v < cfg.robot.speed_mm_s / 2
    kin = nominal("kr16_2")
    assert peak_joint_speed(kin, a, b, v, kin.ik(a, kin.home_joints_rad)) <= LIMIT * 1.02


def test_a_fast_reorientation_in_place_is_refused_before_anything_moves() -> None:
    kin = nominal("kr16_2")
    env = SafetyEnvelope(max_angular_speed_rad_s=math.radians(60.0), max_joint_speed_rad_s=LIMIT)
    limiter = PathLimiter(kin, max_joint_speed_rad_s=LIMIT, max_angular_speed_rad_s=math.radians(60.0))
    a = Pose.from_kuka(1200.0, 0.0, 1000.0, 0.0, 90.0, 0.0)
    b = Pose(a.rotation @ exp_so3(a.rotation.T @ a.rotation @ np.array([0.0, 0.0, math.radians(90.0)])),
             a.translation_mm)
    robot = SpeedRobot(env, a)
    robot.path_limit = limiter
    with robot, pytest.raises(SafetyError, match="reorientation"):
        robot.move_linear(b, speed_mm_s=100.0)
    assert robot.speeds == []
