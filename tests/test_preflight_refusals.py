"""The pre-flight's refusals of a configured plan, each before anything moves or is journaled:
a step longer than [safety].max_step_mm, fewer than 3 TCP poses, an axis move too short for
the initial rotation. Driven through the session (the path `robcal run` takes) with fakes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.errors import ConfigError, SafetyError
from robcal.procedure.run import session
from robcal.procedure.setup.config import load_config, parse_config

DATA = Path(__file__).parent / "procedure_data"


def _refused(tmp_path: Path, edit: Any, error: type[Exception], match: str) -> None:
    raw = load_config(DATA / "minimal.toml").raw
    edit(raw)
    cfg = parse_config(raw, file="edited.toml")
    robot = FakeRobot(cfg.safety)
    tracker = FakeTracker(robot)
    with pytest.raises(error, match=match):
        session.execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.moves == 0 and tracker.searches == 0
    assert not (tmp_path / "run" / "journal.jsonl").exists()


def test_a_step_longer_than_max_step_is_refused(tmp_path: Path) -> None:
    # the axis moves are 300 mm from home: with max_step_mm = 250 the first one is refused
    def edit(raw: dict) -> None:
        raw["procedure"]["axis_distance_mm"] = 300.0
        raw["safety"]["max_step_mm"] = 250.0

    _refused(tmp_path, edit, SafetyError, r"moves 300\.0 mm in one step .*\[safety\]\.max_step_mm = 250")


def test_fewer_than_three_tcp_poses_are_refused(tmp_path: Path) -> None:
    def edit(raw: dict) -> None:
        raw["procedure"]["tcp_poses"] = raw["procedure"]["tcp_poses"][:2]

    _refused(tmp_path, edit, ConfigError, r"\[procedure\]: 2 TCP poses; at least 3")


def test_an_axis_move_too_short_for_the_initial_rotation_is_refused(tmp_path: Path) -> None:
    def edit(raw: dict) -> None:
        raw["procedure"]["axis_distance_mm"] = 20.0

    _refused(tmp_path, edit, ConfigError,
             r"axis_distance_mm = 20 mm is too short for the initial rotation \(at least 50 mm\)")


def test_a_target_beyond_the_robots_correction_range_is_refused_once_connected(tmp_path: Path) -> None:
    """A robot moved by streamed corrections (KUKA RSI's POSCORR/POSCORRMON) declares its range
    (Capabilities.correction_range): a plan with a target beyond it from the pose the session
    starts at is refused once connected, before the first move, naming the target and both
    numbers (the correction it needs and the range), never stopped part way by the controller."""
    import dataclasses
    import math

    from robcal.drivers.robot import CorrectionRange

    cfg = load_config(DATA / "minimal.toml")
    robot = FakeRobot(cfg.safety)
    robot.capabilities = dataclasses.replace(robot.capabilities, correction_range=CorrectionRange(
        max_translation_mm=150.0, max_axis_mm=150.0, max_rotation_rad=math.radians(85.0), source="test"))
    tracker = FakeTracker(robot)
    with pytest.raises(SafetyError, match=r"pre-flight: \[procedure\] target .* needs a correction of "
                       r"[0-9.]+ mm .* beyond the controller's correction range of 150 mm .*nothing moved"):
        session.execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.moves == 0 and tracker.searches == 0
    assert not (tmp_path / "run" / "journal.jsonl").exists()
    # the same plan within a range wide enough runs
    robot2 = FakeRobot(cfg.safety)
    robot2.capabilities = dataclasses.replace(robot2.capabilities, correction_range=CorrectionRange(
        max_translation_mm=5000.0, max_axis_mm=5000.0, max_rotation_rad=math.pi, source="test"))
    out = session.execute(cfg, tmp_path / "run2", tracker=FakeTracker(robot2), robot=robot2, quiet=True)
    assert robot2.moves > 0 and out.points
