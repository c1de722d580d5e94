"""Issue 22: checks and history must not lose or mix records. In-process through the CLI with the
object-level fakes (tests/procedure_fakes.py), like test_check_exits.py; the SIGTERM case runs
in a child process (a signal to the test process itself would end pytest on a robcal without
the handler)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from procedure_fakes import TRUE_TCP_MM, TRUE_TRACKER_FROM_BASE, FakeRobot, FakeTracker

from robcal.cli import main
from robcal.procedure import session
from robcal.procedure.history import History

HERE = Path(__file__).parent
DATA = HERE / "procedure_data"
CFG = DATA / "minimal.toml"


def _calibration(tmp_path: Path, **extra) -> Path:
    p = tmp_path / "cal.json"
    p.write_text(json.dumps({"tracker_from_base": TRUE_TRACKER_FROM_BASE.matrix.tolist(),
                             "tcp_mm": TRUE_TCP_MM.tolist(), **extra}))
    return p


class SignallingTracker(FakeTracker):
    """Sends ``signum`` to this process at its ``at``-th measurement (after the first one is
    journaled), as an operator's Ctrl-C or a scheduler's SIGTERM would."""

    def __init__(self, robot, signum: int | None = None, at: int = 2):
        super().__init__(robot)
        self.signum, self.at = signum, at

    def _measure_internal(self, duration_s, timeout_s):
        if self.signum is not None and self.calls + 1 == self.at:
            os.kill(os.getpid(), self.signum)
        return super()._measure_internal(duration_s, timeout_s)


@pytest.fixture
def fakes(monkeypatch: pytest.MonkeyPatch) -> dict:
    made: dict = {}

    def build(cfg):
        robot = FakeRobot(cfg.safety)
        tracker = SignallingTracker(robot, made.get("signum"))
        made.update(robot=robot, tracker=tracker)
        return tracker, robot

    monkeypatch.setattr(session, "build_devices", build)
    return made


# ---- 1: default run folders are unique --------------------------------------------------------
def test_two_checks_in_the_same_second_get_two_folders(tmp_path, fakes, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    real = time.strftime
    # both checks start "in the same second"
    monkeypatch.setattr(time, "strftime",
                        lambda fmt, *a: "20260101-000000" if fmt == "%Y%m%d-%H%M%S" else real(fmt, *a))
    cal = _calibration(tmp_path)
    for _ in range(2):
        rc = main(["check", str(CFG), "--calibration", str(cal), "--quiet", "--no-db"])
        _, err = capsys.readouterr()
        assert rc == 0, err
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert folders == ["check-minimal-20260101-000000", "check-minimal-20260101-000000-2"]
    for f in folders:
        assert (tmp_path / "runs" / f / "check.json").exists()


def test_default_run_folder_is_made_exclusively(tmp_path, monkeypatch):
    from robcal.procedure.config import load_config
    from robcal.procedure.dryrun import default_out_dir

    monkeypatch.chdir(tmp_path)
    cfg = load_config(CFG)
    a, b, c = default_out_dir(cfg), default_out_dir(cfg), default_out_dir(cfg, prefix="check-")
    assert a != b and a.is_dir() and b.is_dir() and c.name.startswith("check-minimal-")


def test_a_refused_run_leaves_no_default_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "cal.json"
    bad.write_text("{}")
    assert main(["check", str(CFG), "--calibration", str(bad), "--quiet", "--no-db"]) == 2
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


# ---- 2: SIGINT / SIGTERM: stop, journal, record, 130 / 143, resumable --------------------------
def _journal(d: Path) -> list[dict]:
    return [json.loads(line) for line in (d / "journal.jsonl").read_text().splitlines()]


def test_sigint_is_an_interrupted_check_exit_130_recorded_and_resumable(tmp_path, fakes, capsys):
    cal, out, db = _calibration(tmp_path), tmp_path / "chk", tmp_path / "h.sqlite"
    fakes["signum"] = signal.SIGINT
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(out), "--quiet",
               "--db", str(db)])
    _, err = capsys.readouterr()
    assert rc == 130, err
    assert "device fault" not in err and "--resume" in err and "Traceback" not in err
    assert fakes["robot"].stops >= 1  # the robot was told to stop
    stops = [r for r in _journal(out) if r["type"] == "stop"]
    assert stops and stops[-1]["reason"] == "interrupted" and stops[-1]["signal"] == "SIGINT"
    with History(str(db)) as h:
        rows = h.rows()
    assert len(rows) == 1 and rows[0]["exit_code"] == 130 and "SIGINT" in rows[0]["verdict"]
    assert "device fault" not in rows[0]["verdict"]
    fakes["signum"] = None
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(out), "--quiet",
               "--db", str(db), "--resume"])
    assert rc == 0, capsys.readouterr().err


_CHILD = textwrap.dedent("""
    import signal, sys
    sys.path.insert(0, {tests!r})
    from procedure_fakes import FakeRobot
    from test_check_records import SignallingTracker
    from robcal.procedure import session
    from robcal.cli import main

    def build(cfg):
        robot = FakeRobot(cfg.safety)
        return SignallingTracker(robot, signal.SIGTERM), robot

    session.build_devices = build
    sys.exit(main(sys.argv[1:]))
""")


def test_sigterm_stops_journals_and_records_the_check_exit_143(tmp_path):
    cal, out, db = _calibration(tmp_path), tmp_path / "chk", tmp_path / "h.sqlite"
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(tests=str(HERE)))
    p = subprocess.run([sys.executable, str(script), "check", str(CFG), "--calibration", str(cal),
                        "--out", str(out), "--quiet", "--db", str(db)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 143, p.stderr
    assert "Traceback" not in p.stderr and "--resume" in p.stderr
    recs = _journal(out)
    assert any(r["type"] == "done" for r in recs)  # it had measured
    stops = [r for r in recs if r["type"] == "stop"]
    assert stops and stops[-1]["reason"] == "interrupted" and stops[-1]["signal"] == "SIGTERM"
    with History(str(db)) as h:
        rows = h.rows()
    assert len(rows) == 1 and rows[0]["exit_code"] == 143
    assert json.loads(rows[0]["data"])["resumable"] is True
