"""Shared by the end-to-end tests: run the installed ``robcal`` command in a child process
(``robcal``) or through ``robcal.cli.main`` in the test's own process (``robcal_here``: the same
exit code, stdout and stderr, for the runs whose process itself is not under test), and read what
a run left in its folder (result.json, the journal, the measurements).

One home for these helpers, so every end-to-end test reads a run the same way: ``journal`` is
strict (every line must be a JSON record: a run that ended, even by a fault, wrote whole lines);
``records`` and ``measured`` tolerate a torn last line (a run killed with SIGKILL mid-write).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def robcal(*args: str, timeout: float = 240.0, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """``python -m robcal ARGS`` (the installed package), output captured, bounded in time."""
    return subprocess.run([sys.executable, "-m", "robcal", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def robcal_here(*args: str) -> subprocess.CompletedProcess[str]:
    """``robcal ARGS`` through ``robcal.cli.main`` in the test's own process, with what a child
    process would give: the exit code, stdout, and stderr with the log lines (the CLI's
    ``logging.basicConfig`` writes to this call's stderr, as in a fresh process). For the runs
    whose process itself is not under test (no signal, no kill, no exit by a crash): it saves
    the child's Python start-up and robcal's imports (~1.5 s of CPU a run). A dry-run still
    starts its mocks in a child process."""
    import contextlib
    import io
    import logging

    from robcal.cli import main

    out, err = io.StringIO(), io.StringIO()
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    root.handlers = []  # so that main()'s basicConfig sets up logging as in a new process
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        for h in root.handlers:
            h.close()
        root.handlers = saved_handlers
        root.setLevel(saved_level)
    return subprocess.CompletedProcess(["robcal", *args], int(code), out.getvalue(), err.getvalue())


def result_of(run_dir: Path) -> dict:
    """The run's result.json."""
    return json.loads((run_dir / "result.json").read_text())


def journal(run_dir: Path) -> list[dict]:
    """Every journal record, in order; a line that is not JSON fails the test."""
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines() if line]


def records(run_dir: Path) -> list[dict]:
    """The journal records that parse (a killed run may leave a torn last line)."""
    out = []
    for line in (run_dir / "journal.jsonl").read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def measured(run_dir: Path) -> list[dict]:
    """The measurement responses in the journal, in order (a later record of a step wins)."""
    by_seq: dict[int, dict] = {}
    for rec in records(run_dir):
        if rec["type"] == "done" and isinstance(rec.get("response"), dict) and "phase" in rec["response"]:
            by_seq[rec["seq"]] = rec["response"]
    return [by_seq[k] for k in sorted(by_seq)]


def with_text(tmp_path: Path, base: Path, extra: str, name: str = "faulty.toml") -> Path:
    """A copy of config ``base`` with ``extra`` (TOML tables, e.g. ``[[mock.faults]]``) appended."""
    p = tmp_path / name
    p.write_text(base.read_text() + "\n" + extra)
    return p


#: the cell's clock of a config run through Modbus: the Modbus mock's fastest (docs/cell.md, "How
#: fast the mock clocks may run"; a 'when = moving' fault is what bounds it, and the shipped
#: RSI configs schedule none). The cell's results are drawn on its simulated clock, so only the
#: wall time changes.
THROUGH_MODBUS_TIME_SCALE = 100.0


def through_modbus(tmp_path: Path, base: Path, name: str = "modbus.toml") -> Path:
    """A copy of a KUKA RSI dry-run config ``base`` with the robot driven through Modbus TCP (the
    robcal-mailbox profile) instead: the same cell, procedure, safety and solver. For the tests
    of what does not depend on the robot's link (identification, designed poses): the Modbus mock
    runs at the cell clock's rate, RSI at 3× (bound by its 4 ms wall cycle, docs/cell.md), and
    the cell's clock ([mock].time_scale) at ``THROUGH_MODBUS_TIME_SCALE``."""
    text = base.read_text()

    def table(name: str) -> tuple[int, int]:
        start = text.index(f"\n[{name}]") + 1
        end = text.find("\n[", start + 1)
        return start, len(text) if end < 0 else end + 1

    assert text.count('driver = "kuka-rsi"') == 1, base
    text = text.replace('driver = "kuka-rsi"', 'driver = "modbus"')
    a, b = table("robot.options")
    text = (text[:a] + '[robot.options]\nurl = "modbus://127.0.0.1:502"  # replaced by the mock\'s address\n'
            'profile = "robcal-mailbox"\n\n' + text[b:])
    a, b = table("mock.kuka_rsi")
    text = text[:a] + "[mock.modbus]\nlatency_ms = 1.0\n" + text[b:]
    a, b = table("mock")
    mock = text[a:b]
    assert "[[mock.faults]]" not in text and mock.count("\ntime_scale = ") == 1, base
    start = mock.index("\ntime_scale = ") + 1
    end = mock.index("\n", start)
    text = text[:a] + mock[:start] + f"time_scale = {THROUGH_MODBUS_TIME_SCALE}" + mock[end:] + text[b:]
    p = tmp_path / name
    p.write_text(text)
    return p


#: the cell's clock for a fault that must land inside a move (``when = "moving"``): at 100× the
#: small Modbus cell's shortest moves last about 11 ms of wall time, no longer than the driver's
#: 10 ms poll plus a round trip, so a poll may miss every move; at 20× a move spans several polls
MOVING_FAULT_TIME_SCALE = 20.0


def slower_clock(text: str, scale: float = MOVING_FAULT_TIME_SCALE) -> str:
    """``text`` (the small Modbus cell's config, clock at 100×) with ``[mock].time_scale`` at
    ``scale``; the cell's draws are on its simulated clock, so only the wall time changes."""
    line = "\ntime_scale = 100.0"
    assert text.count(line) == 1, "expected one [mock] time_scale = 100.0"
    return text.replace(line, f"\ntime_scale = {scale}")
