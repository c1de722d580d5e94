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
