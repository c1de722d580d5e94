"""The runner's records and subscribers (journal first and synchronous, then the others) and its
dispatch table keyed by step type."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.run.plans import full_calibration
from robcal.procedure.run.runner import Progress, Runner, RunStopped
from robcal.procedure.setup.config import load_config
from robcal.procedure.setup.journal import Journal
from robcal.procedure.setup.steps import Note

DATA = Path(__file__).parent / "procedure_data"
N_POINTS = 4 + 6 + 5 + 6


def _runner(tmp_path: Path, **kw: Any) -> tuple[Runner, Any, Journal]:
    """A runner on connected fakes (the session's part, done here by hand)."""
    cfg = load_config(DATA / "minimal.toml")
    robot = FakeRobot(cfg.safety)
    tracker = FakeTracker(robot)
    tracker.connect()
    robot.connect()
    journal = Journal(tmp_path / "journal.jsonl")
    return Runner(cfg, tracker, robot, journal, **kw), cfg, journal


def _lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_subscriber_sees_every_record_after_it_is_on_disk(tmp_path: Path) -> None:
    jpath = tmp_path / "journal.jsonl"
    seen: list[dict[str, Any]] = []
    on_disk_when_seen: list[bool] = []

    def history(record: dict[str, Any]) -> None:  # e.g. a history database
        seen.append(record)
        if record["type"] not in ("replayed", "end"):
            on_disk_when_seen.append(_lines(jpath)[-1] == record)

    runner, cfg, journal = _runner(tmp_path, subscribers=[history])
    with journal:
        points = runner.run(full_calibration(cfg, resolve_targets(cfg.procedure)))
    assert len(points) == N_POINTS
    journaled = _lines(jpath)
    assert [r for r in seen if r["type"] != "end"] == journaled  # the same records, same order
    assert seen[-1]["type"] == "end"
    assert on_disk_when_seen and all(on_disk_when_seen)
    measured = [r for r in seen if r["type"] == "done" and isinstance(r["response"], dict)
                and "tracker" in r["response"]]
    assert len(measured) == N_POINTS


def test_a_failing_subscriber_does_not_stop_the_run_or_the_journal(tmp_path: Path) -> None:
    calls = []

    def broken(record: dict[str, Any]) -> None:
        calls.append(record["type"])
        raise RuntimeError("UI went away")

    runner, cfg, journal = _runner(tmp_path, subscribers=[broken])
    with journal:
        points = runner.run(full_calibration(cfg, resolve_targets(cfg.procedure)))
    assert len(points) == N_POINTS
    assert calls == ["note"]  # called once, then left out of the run
    assert _lines(tmp_path / "journal.jsonl")[-1]["reason"] == "completed"


def test_progress_is_a_subscriber_counting_measured_and_replayed_points(tmp_path: Path) -> None:
    stream = io.StringIO()
    stream.isatty = lambda: True  # type: ignore[method-assign]
    bar = Progress(N_POINTS, stream=stream)
    runner, cfg, journal = _runner(tmp_path, progress=bar)
    with journal:
        runner.run(full_calibration(cfg, resolve_targets(cfg.procedure)))
    assert bar.done == N_POINTS
    text = stream.getvalue()
    assert f"{N_POINTS}/{N_POINTS} measured verify[5]" in text and text.endswith("\n")
    assert "moving to x[0]" in text and "measuring tcp[0]" in text


@dataclass(frozen=True)
class Beep:
    """A step type the runner does not know by default."""

    label: str

    def to_json(self) -> dict[str, Any]:
        return {"kind": "beep", "label": self.label}


def _plan_with_beep():
    yield Note("before")
    answer = yield Beep("hello")
    yield Note(f"got {answer}")
    return []


def test_a_step_type_is_executed_by_the_handler_registered_for_it(tmp_path: Path) -> None:
    runner, _, journal = _runner(tmp_path)
    with journal, pytest.raises(RunStopped, match=r"step 1: unknown step Beep"):
        runner.run(_plan_with_beep())
    runner, _, journal = _runner(tmp_path / "b")
    beeps: list[tuple[int, str]] = []

    def beep(seq: int, step: Beep) -> str:
        beeps.append((seq, step.label))
        return "pong"

    runner.handle(Beep, beep)
    with journal:
        runner.run(_plan_with_beep())
    assert beeps == [(1, "hello")]
    notes = [r["step"]["text"] for r in _lines(tmp_path / "b" / "journal.jsonl")
             if r["type"] == "step" and r["step"]["kind"] == "note"]
    assert notes == ["before", "got pong"]
