"""The pre-flight checks the plan the runner executes: it drives the same generator without
hardware, so a move added to a plan is checked with no other edit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.errors import SafetyError
from robcal.geometry import Pose
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.run import session
from robcal.procedure.run.plans import full_calibration
from robcal.procedure.run.preflight import preflight, simulate
from robcal.procedure.setup.config import load_config, parse_config
from robcal.procedure.setup.steps import Measure, Move

DATA = Path(__file__).parent / "procedure_data"


def test_simulation_records_the_full_plan_in_the_order_the_runner_moves() -> None:
    cfg = load_config(DATA / "minimal.toml")
    targets = resolve_targets(cfg.procedure)
    run = simulate(full_calibration(cfg, targets))
    home = cfg.procedure.home
    labels = [m.label for m in run.moves]
    # home, each axis move and back to home, the TCP poses, home, samples, verification, home
    assert labels[:7] == ["home[0]", "x[0]", "home after x[0]", "y[0]", "home after y[0]", "z[0]",
                          "home after z[0]"]
    assert labels[7:13] == [f"tcp[{i}]" for i in range(6)]
    assert labels[13] == "home before samples" and labels[-1] == "home (end)"
    assert len(run.moves) == 7 + 6 + 1 + 5 + 6 + 1
    np.testing.assert_allclose(run.moves[1].target.translation_mm,
                               home.translation_mm + np.array([300.0, 0.0, 0.0]))
    # every measurement is taken at the pose of the move before it
    assert [s.label for s, _ in run.measures][:4] == ["home[0]", "x[0]", "y[0]", "z[0]"]
    for step, pose in run.measures:
        assert isinstance(step, Measure)
        target = next(t for ts in targets.values() for t in ts if t.label == step.label)
        np.testing.assert_allclose(pose.translation_mm, target.pose.translation_mm)


def _with_extra_move(pose: Pose, label: str):
    def plan(cfg, targets):
        points = yield from full_calibration(cfg, targets)
        yield Move(pose, label, cfg.robot.speed_mm_s)
        return points

    return plan


def test_a_move_added_to_a_plan_is_checked_by_the_preflight() -> None:
    cfg = load_config(DATA / "minimal.toml")
    targets = resolve_targets(cfg.procedure)
    assert preflight(cfg, full_calibration(cfg, targets)) == []  # the shipped plan passes, unwarned
    outside = Pose.from_kuka(1200.0, 0.0, 1650.0, 0.0, 90.0, 0.0)  # z above box_max 1600
    with pytest.raises(SafetyError, match=r"target extra\[0\].*axis z"):
        preflight(cfg, _with_extra_move(outside, "extra[0]")(cfg, targets))
    far = Pose.from_kuka(200.0, 0.0, 1000.0, 0.0, 90.0, 0.0)  # inside the box, 1000 mm from home
    raw = load_config(DATA / "minimal.toml").raw
    raw["safety"]["max_step_mm"] = 900.0
    cfg2 = parse_config(raw, file="short.toml")
    with pytest.raises(SafetyError, match=r"moves 1000\.0 mm in one step"):
        preflight(cfg2, _with_extra_move(far, "far")(cfg2, targets))


def test_the_run_refuses_a_plan_whose_added_move_leaves_the_box_before_any_motion(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_config(DATA / "minimal.toml")
    outside = Pose.from_kuka(1800.0, 0.0, 1000.0, 0.0, 90.0, 0.0)
    monkeypatch.setattr(session, "full_calibration", _with_extra_move(outside, "extra[0]"))
    robot = FakeRobot(cfg.safety)
    tracker = FakeTracker(robot)
    with pytest.raises(SafetyError, match=r"target extra\[0\].*axis x"):
        session.execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.moves == 0 and not (tmp_path / "run" / "journal.jsonl").exists()



def test_a_step_type_the_preflight_cannot_simulate_is_refused_before_motion() -> None:
    from dataclasses import dataclass

    from robcal.errors import ConfigError

    @dataclass(frozen=True)
    class MoveJoints:  # a step that would move the robot in a way the pre-flight cannot check
        joints_deg: tuple[float, ...]

        def to_json(self) -> dict:
            return {"kind": "move_joints", "joints_deg": list(self.joints_deg)}

    def plan(cfg, targets):
        points = yield from full_calibration(cfg, targets)
        yield MoveJoints((0.0, -90.0, 90.0, 0.0, 0.0, 0.0))
        return points

    cfg = load_config(DATA / "minimal.toml")
    with pytest.raises(ConfigError, match="cannot check a MoveJoints step"):
        preflight(cfg, plan(cfg, resolve_targets(cfg.procedure)))
