"""The runner's records and subscribers (journal first and synchronous, then the others) and its
dispatch table keyed by step type."""

from __future__ import annotations

import io
import json
import re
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
from robcal.procedure.setup.records import DoneRecord, EndRecord, RunRecord
from robcal.procedure.setup.steps import MeasuredPoint, Note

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

    def history(record: RunRecord) -> None:  # e.g. a history database
        seen.append(record)
        if record.journaled:
            on_disk_when_seen.append(_lines(jpath)[-1] == record.to_json())

    runner, cfg, journal = _runner(tmp_path, subscribers=[history])
    with journal:
        points = runner.run(full_calibration(cfg, resolve_targets(cfg.procedure)))
    assert len(points) == N_POINTS
    journaled = _lines(jpath)
    # the same records, same order
    assert [r.to_json() for r in seen if not isinstance(r, EndRecord)] == journaled
    assert isinstance(seen[-1], EndRecord)
    assert on_disk_when_seen and all(on_disk_when_seen)
    measured = [r for r in seen if isinstance(r, DoneRecord) and isinstance(r.response, MeasuredPoint)]
    assert [r.response for r in measured] == points
    assert len(measured) == N_POINTS


def test_a_failing_subscriber_does_not_stop_the_run_or_the_journal(tmp_path: Path) -> None:
    calls = []

    def broken(record: RunRecord) -> None:
        calls.append(record.type)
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


# ---- the journal's format: the records are typed, the bytes on disk are the untyped runner's -----
def test_the_journal_is_byte_for_byte_the_untyped_runners(tmp_path: Path, monkeypatch) -> None:
    """The same run (monuments, beam breaks, a robot fault, a resume) on a fixed host clock writes
    the journal the runner wrote when its records were dicts, and asks the tracker to search at
    the same places (so the reflector's predicted positions, now made by the plan, are the same)."""
    from runner_golden import OLD_JOURNAL, OLD_SEARCHES, journal_of_a_run

    data, searches = journal_of_a_run(tmp_path, monkeypatch)
    _same_bytes_but_the_last_digits(data, OLD_JOURNAL.read_bytes())
    assert _close(searches, json.loads(OLD_SEARCHES.read_text()))


_FLOAT = re.compile(rb"-?\d+\.\d+(?:e[-+]?\d+)?")


def _close(a: Any, b: Any, rel: float = 1e-12) -> bool:
    """Equal, the floats within ``rel`` (another numpy build may round the last digit apart)."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, rel) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= rel * max(1.0, abs(a), abs(b))
    return a == b


def _same_bytes_but_the_last_digits(data: bytes, old: bytes) -> None:
    """Byte for byte, except that a float may differ from the golden one by a few ulps: the golden
    file was written with numpy 2.4 on Python 3.11, and the newest Python's numpy rounds some
    geometry (the nests' predicted positions) a digit apart. The rest of each line (keys, their
    order, the separators, integers, strings) must be the same bytes."""
    if data == old:
        return
    new_lines, old_lines = data.splitlines(keepends=True), old.splitlines(keepends=True)
    assert len(new_lines) == len(old_lines)
    for i, (a, b) in enumerate(zip(new_lines, old_lines, strict=True)):
        assert _FLOAT.sub(b"F", a) == _FLOAT.sub(b"F", b), (i, a, b)
        fa, fb = [float(x) for x in _FLOAT.findall(a)], [float(x) for x in _FLOAT.findall(b)]
        assert _close(fa, fb), (i, a, b)


def test_a_journal_of_the_untyped_runner_resumes(tmp_path: Path) -> None:
    """The untyped runner's journal cut after its robot fault resumes to the end, replaying
    what it measured (read back as typed points and monument readings)."""
    from procedure_fakes import FakeRobot, FakeTracker
    from runner_golden import OLD_JOURNAL, fixed_nests, golden_config

    from robcal.procedure.setup.journal import read_journal
    from robcal.procedure.setup.monuments import monument_handler
    from robcal.procedure.setup.steps import MeasureFixed

    lines = OLD_JOURNAL.read_bytes().splitlines(keepends=True)
    first_stop = next(i for i, line in enumerate(lines) if b'"type":"stop"' in line)
    jpath = tmp_path / "journal.jsonl"
    jpath.write_bytes(b"".join(lines[:first_stop + 2]))  # the stop and its link_stats
    state = read_journal(jpath)
    replayed = [r["response"] for r in state.records
                if r["type"] == "done" and isinstance(r.get("response"), dict) and "phase" in r["response"]]
    cfg = golden_config(tmp_path)
    robot = FakeRobot(cfg.safety)
    tracker = FakeTracker(robot, seed=9, fixed_mm=fixed_nests())
    tracker.connect()
    robot.connect()
    with Journal(jpath) as journal:
        runner = Runner(cfg, tracker, robot, journal, replay=state)
        runner.handle(MeasureFixed, monument_handler(runner))
        points = runner.run(full_calibration(cfg, resolve_targets(cfg.procedure)))
    assert len(points) == N_POINTS
    assert [p.to_json() for p in points[:len(replayed)]] == replayed
    assert tracker.calls == N_POINTS - len(replayed) + len(cfg.cell.names)  # the nests measured live
    state = read_journal(jpath)
    assert state.completed
    nests = [r["response"] for r in state.records[first_stop + 2:]
             if r["type"] == "done" and isinstance(r.get("response"), dict) and "monument" in r["response"]]
    assert [n["monument"] for n in nests] == list(cfg.cell.names) and all(n["reading"] for n in nests)


# ---- what a step needs travels with it; what the tracker can do is read from its capabilities ----
def _plan_measuring_once(settled: bool, near: tuple[float, float, float] | None = None):
    from robcal.geometry import Pose
    from robcal.procedure.setup.steps import Measure, Move, Settle

    pose = Pose.from_kuka(1200.0, 0.0, 1000.0, 0.0, 90.0, 0.0)
    yield Move(pose, "p")
    reading = yield Settle("p")
    point = yield Measure("sample", 0, "p", settled=reading if settled else None, near_tracker_mm=near,
                          search_radius_mm=40.0)
    return [point]


def test_a_measure_without_the_settled_reading_it_pairs_with_is_refused(tmp_path: Path) -> None:
    runner, _, journal = _runner(tmp_path)
    with journal, pytest.raises(RunStopped, match=r"step 2: measure without a settled robot reading"):
        runner.run(_plan_measuring_once(settled=False))
    runner, _, journal = _runner(tmp_path / "b")
    with journal:
        (point,) = runner.run(_plan_measuring_once(settled=True))
    assert point.robot["n_samples"] >= 1 and point.base_from_flange.translation_mm[0] == pytest.approx(1200.0)


@pytest.mark.parametrize(("search", "needs_guess", "near", "searched"), [
    (True, False, (1.0, 2.0, 3.0), [([1.0, 2.0, 3.0], 40.0)]),
    (True, False, None, [(None, 40.0)]),
    (True, True, None, []),         # it needs a point to search near and the step has none
    (False, False, (1.0, 2.0, 3.0), []),
])
def test_the_search_is_where_the_step_says_as_far_as_the_tracker_can(tmp_path: Path, monkeypatch, search,
                                                                      needs_guess, near, searched) -> None:
    """The acquisition before the first measurement searches at the step's point within its
    radius; a tracker whose capabilities say it cannot (search, or search without a point) is
    given half a second instead, and no search is sent to it."""
    from robcal.drivers.tracker import TrackerCapabilities

    waits: list[float] = []
    runner, _, journal = _runner(tmp_path, sleep=waits.append)
    calls: list[tuple[Any, float]] = []
    runner.tracker._search_internal = lambda n, r: calls.append((None if n is None else n.tolist(), r))
    caps = TrackerCapabilities(search=search, search_needs_guess=needs_guess)
    monkeypatch.setattr(type(runner.tracker), "capabilities", property(lambda self: caps))
    with journal:
        runner.run(_plan_measuring_once(settled=True, near=near))
    assert calls == searched
    assert waits == ([] if searched else [0.5])
