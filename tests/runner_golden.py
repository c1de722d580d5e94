"""A deterministic run on the object-level fakes, journaled to bytes, for the journal-format tests.

:func:`journal_of_a_run` drives the runner through the full calibration (with monuments, beam
breaks after the axis moves, a robot fault and a resume) on a fixed host clock and returns the
journal's bytes and every search the tracker was asked for (where and how wide). Its output was
written once by the runner as it stood before the records were typed
(``procedure_data/journal_untyped_runner.jsonl`` and ``procedure_data/searches_untyped_runner.json``);
tests/test_runner_records.py holds today's runner to those bytes, and resumes the old journal.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
from procedure_fakes import TRUE_TRACKER_FROM_BASE, FakeRobot, FakeTracker

from robcal.geometry import Pose
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.run.plans import full_calibration
from robcal.procedure.run.runner import Runner, RunStopped
from robcal.procedure.setup.config import RunConfig, load_config
from robcal.procedure.setup.journal import Journal, read_journal
from robcal.procedure.setup.monuments import monument_handler
from robcal.procedure.setup.steps import MeasureFixed

DATA = Path(__file__).parent / "procedure_data"
OLD_JOURNAL = DATA / "journal_untyped_runner.jsonl"
OLD_SEARCHES = DATA / "searches_untyped_runner.json"

NESTS = {"M1": [0.0, 0.0, 0.0], "M2": [3000.0, 0.0, 200.0], "M3": [0.0, 2500.0, 1500.0],
         "M4": [3000.0, 2500.0, 0.0]}
CELL_FROM_BASE = Pose.from_kuka(1500.0, 800.0, 0.0, 30.0, 0.0, 0.0)
START = {"type": "start", "robcal_version": "golden", "config_path": "golden.toml",
         "config_sha256": "0" * 64, "devices": {"tracker": {"dialect": "fake"}, "robot": {"serial": "R1"}},
         "utc": "2026-01-01T00:00:00Z"}


def golden_config(tmp_path: Path) -> RunConfig:
    lines = ["[cell]", "monument_sigma_mm = 0.005",
             "base_in_cell_approx = [1505.0, 797.0, 2.0, 30.3, 0.1, -0.1]", "[cell.monuments]"]
    lines += [f"{k} = [{', '.join(str(v) for v in p)}]" for k, p in NESTS.items()]
    p = tmp_path / "golden.toml"
    p.write_text((DATA / "minimal.toml").read_text() + "\n" + "\n".join(lines) + "\n")
    return load_config(p)


def fixed_nests() -> dict[str, np.ndarray]:
    """The nests in the fake tracker's frame (tracker frame, mm)."""
    tracker_from_cell = TRUE_TRACKER_FROM_BASE @ CELL_FROM_BASE.inverse()
    return {k: tracker_from_cell.apply(np.asarray(p)) for k, p in NESTS.items()}


class StatsRobot(FakeRobot):
    """Keeps link statistics; its settled readings carry a settle count for the controller's
    clock (the monotonic clock's times would differ from run to run)."""

    settles = 0

    def link_stats(self) -> dict[str, Any] | None:
        return {"cycles": 10, "late_cycles": 0}

    def wait_settled(self, **kw: Any) -> Any:
        self.settles += 1
        return dataclasses.replace(super().wait_settled(**kw), t_start_s=float(self.settles),
                                   t_end_s=self.settles + 0.5)


class LoggingTracker(FakeTracker):
    """Breaks the beam at the given measure calls (1-based), logs every search and stamps its
    measurements with the call count (for the clocks, which differ from run to run)."""

    def __init__(self, robot: FakeRobot, *, break_at: frozenset[int] = frozenset(), **kw: Any) -> None:
        super().__init__(robot, **kw)
        self.break_at = break_at
        self.search_log: list[Any] = []

    def _search_internal(self, near, radius_mm):
        self.search_log.append([None if near is None else [float(v) for v in near], float(radius_mm)])
        super()._search_internal(near, radius_mm)

    def _measure_internal(self, duration_s, timeout_s):
        if self.calls + 1 in self.break_at:
            self.calls += 1
            from robcal.errors import BeamBrokenError

            raise BeamBrokenError("beam interrupted", code=1, device="fake")
        m = super()._measure_internal(duration_s, timeout_s)
        return dataclasses.replace(m, t_host_s=float(self.calls), t_monotonic_s=float(self.calls))


def journal_of_a_run(tmp_path: Path, monkeypatch: Any) -> tuple[bytes, list[Any]]:
    """The journal's bytes and the searches of a run that a robot fault stops and a resume ends."""
    clock = itertools.count(1_000_000)
    monkeypatch.setattr("time.time", lambda: float(next(clock)))
    # a log record takes its time from the same clock on every Python: time.time() up to 3.12,
    # time.time_ns() from 3.13 (the golden bytes were written on 3.11, where each warning the run
    # logs took a tick)
    monkeypatch.setattr("time.time_ns", lambda: next(clock) * 1_000_000_000)
    cfg = golden_config(tmp_path)
    targets = resolve_targets(cfg.procedure)
    fixed = fixed_nests()
    jpath = tmp_path / "journal.jsonl"
    searches: list[Any] = []
    for attempt, (fail_on_move, breaks) in enumerate(((17, frozenset({6, 7})), (None, frozenset({3})))):
        robot = StatsRobot(cfg.safety, fail_on_move=fail_on_move)
        tracker = LoggingTracker(robot, seed=5 + attempt, break_at=breaks, fixed_mm=fixed)
        tracker.connect()
        robot.connect()
        state = read_journal(jpath) if attempt else None
        with Journal(jpath) as journal:
            journal.append({**START, "type": "resume" if attempt else "start"})
            runner = Runner(cfg, tracker, robot, journal, replay=state, sleep=lambda s: None)
            runner.handle(MeasureFixed, monument_handler(runner))
            try:
                runner.run(full_calibration(cfg, targets))
            except RunStopped:
                pass
        searches.append(tracker.search_log)
    return jpath.read_bytes(), searches


def write_golden(tmp_path: Path, monkeypatch: Any) -> None:
    """Write the golden files (run once, by hand, with the runner the files are to pin)."""
    data, searches = journal_of_a_run(tmp_path, monkeypatch)
    OLD_JOURNAL.write_bytes(data)
    OLD_SEARCHES.write_text(json.dumps(searches, indent=1) + "\n")
