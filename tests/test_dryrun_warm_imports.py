"""The dry-run imports the report's plotting library while the procedure runs: the subscriber
starts it once, at the first move's intent, and the thread imports only third-party modules."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from robcal.geometry import Pose
from robcal.procedure.run import dryrun
from robcal.procedure.setup.records import NoteRecord, StepRecord
from robcal.procedure.setup.steps import Move, Note


def test_the_warm_up_starts_once_at_the_first_move(monkeypatch: Any) -> None:
    started: list[int] = []
    monkeypatch.setattr(dryrun, "warm_report_imports", lambda: started.append(1) or "thread")
    sub = dryrun.WarmAtFirstMove()
    sub(NoteRecord(text="acquiring the reflector"))
    sub(StepRecord(seq=0, step=Note("start")))
    assert started == [] and sub.thread is None  # nothing before a move
    move = Move(Pose(np.eye(3), np.array([1000.0, 0.0, 1200.0])), "home[0]")
    sub(StepRecord(seq=1, step=move))
    sub(StepRecord(seq=2, step=move))
    assert started == [1] and sub.thread == "thread"  # once


def test_the_warm_up_imports_the_plotting_library() -> None:
    assert all(not m.startswith("robcal") for m in dryrun.REPORT_IMPORTS)
    t = dryrun.warm_report_imports()
    t.join(60.0)
    assert not t.is_alive()
    assert all(m in sys.modules for m in dryrun.REPORT_IMPORTS)
