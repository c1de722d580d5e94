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
from robcal.procedure.history.history import History
from robcal.procedure.run import session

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
    from robcal.procedure.run.dryrun import default_out_dir
    from robcal.procedure.setup.config import load_config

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
    from robcal.procedure.run import session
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


# ---- 3: --db URLs are parsed first; readers never create a database ---------------------------
@pytest.mark.parametrize("url", ["mysql://u@h/db", "host=plant-db dbname=robcal",
                                 "sqlite://relative.sqlite", "sqlite:///", "sqlite:", ""])
def test_a_bad_db_url_is_refused_before_any_motion(tmp_path, fakes, capsys, monkeypatch, url):
    monkeypatch.chdir(tmp_path)
    cal = _calibration(tmp_path)
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(tmp_path / "c"),
               "--quiet", "--db", url])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "robot" not in fakes and not (tmp_path / "c").exists()  # nothing moved
    assert "Traceback" not in err and "--db" in err
    assert not Path("/relative.sqlite").exists()


@pytest.mark.parametrize("form", ["plain", "sqlite:///abs", "sqlite:rel"])
def test_the_sqlite_url_forms(tmp_path, monkeypatch, form):
    from robcal.procedure.history.history import parse_url

    monkeypatch.chdir(tmp_path)
    url = {"plain": "h.sqlite", "sqlite:///abs": f"sqlite://{tmp_path}/h.sqlite",
           "sqlite:rel": "sqlite:h.sqlite"}[form]
    assert parse_url(url) == ("sqlite", str(tmp_path / "h.sqlite") if form == "sqlite:///abs"
                              else "h.sqlite")
    with History(url) as db:
        db.add({"uid": "x", "kind": "check", "cell": "c", "utc": "2026-01-01T00:00:00Z"})
    assert (tmp_path / "h.sqlite").exists()
    assert parse_url("postgresql://u@h/db")[0] == "postgresql"


def test_reading_the_history_never_creates_a_database(tmp_path, capsys):
    typo = tmp_path / "histroy.sqlite"
    for extra in ([], ["--json"], ["--csv"], ["--report", str(tmp_path / "r.html")]):
        rc = main(["history", "--db", str(typo), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and "no such history database" in err, err
    assert not typo.exists() and not (tmp_path / "r.html").exists()


def test_a_password_in_the_query_string_is_redacted():
    from robcal.procedure.history.history import describe_url

    assert "s3cret" not in describe_url("postgresql://u:s3cret@h/db")
    d = describe_url("postgresql://u@h/db?sslmode=require&password=s3cret")
    assert "s3cret" not in d and "sslmode=require" in d and "password=" in d


# ---- 4: readers never write: no wait behind a writer ------------------------------------------
def test_a_reader_does_not_wait_behind_a_writer(tmp_path, capsys):
    import sqlite3
    import threading

    db = tmp_path / "h.sqlite"
    with History(str(db)) as h:
        h.add({"uid": "x", "kind": "check", "cell": "c", "utc": "2026-01-01T00:00:00Z"})
        assert h._query("PRAGMA journal_mode")[0][0] == "wal"
    writer = sqlite3.connect(db, isolation_level=None)
    writer.execute("BEGIN IMMEDIATE")  # a check recording its row
    result: dict = {}
    t = threading.Thread(target=lambda: result.update(rc=main(["history", "--db", str(db), "--json"])))
    try:
        t.start()
        t.join(10.0)
        assert not t.is_alive(), "the reader waited for the writer's lock"
    finally:
        writer.execute("ROLLBACK")
        writer.close()
        t.join()
    assert result["rc"] == 0
    assert json.loads(capsys.readouterr().out)[0]["uid"] == "x"
    before = db.stat().st_mtime_ns
    assert main(["history", "--db", f"sqlite:{db}"]) == 0
    assert db.stat().st_mtime_ns == before


# ---- 6 (the database part): a --db that cannot be written is refused before the check ----------
def test_a_db_under_a_regular_file_is_refused_before_the_check(tmp_path, fakes, capsys):
    (tmp_path / "file").write_text("x")
    cal = _calibration(tmp_path)
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(tmp_path / "c"),
               "--quiet", "--db", str(tmp_path / "file" / "h.sqlite")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and "not a folder" in err and "robot" not in fakes


# ---- 5: a calibration of another robot is refused; one whose verification failed is flagged --
ROOT = HERE.parent


@pytest.mark.parametrize("how", ["provenance", "config file"])
def test_a_calibration_of_another_robot_is_refused_before_motion(tmp_path, fakes, capsys, how):
    from robcal.procedure.setup.config import load_config

    if how == "provenance":  # what robcal writes into result.json now
        prov = {"robot": {"driver": "ur-rtde", "model": "ur5e"}, "cell": "UR5e cell"}
    else:  # an older result.json: the configuration it names (with its sha256) says which robot
        ur = load_config(ROOT / "configs" / "ur5e_t2sa_dryrun.toml")
        prov = {"config_path": str(ROOT / "configs" / "ur5e_t2sa_dryrun.toml"), "config_sha256": ur.sha256}
    cal = _calibration(tmp_path, provenance=prov)
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(tmp_path / "c"), "--quiet",
               "--no-db"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "robot" not in fakes and not (tmp_path / "c").exists()
    assert "kuka-rsi" in err and ("ur-rtde" in err or "ur" in err) and str(cal) in err


def test_a_calibration_whose_verification_failed_is_flagged_and_recorded(tmp_path, fakes, capsys):
    cal = _calibration(tmp_path, verification={"passed": False, "n_points": 6, "rmse_mm": 0.9,
                                               "max_error_mm": 1.4, "tolerance_mm": 0.5})
    db = tmp_path / "h.sqlite"
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(tmp_path / "c"), "--quiet",
               "--db", str(db)])
    err = capsys.readouterr().err
    assert rc == 0, err  # the points agree with it, but it never met its tolerance
    assert "verification failed" in err
    res = json.loads((tmp_path / "c" / "check.json").read_text())
    assert any("verification failed" in w for w in res["check"]["warnings"])
    assert "verification failed" in res["check"]["verdict"]
    with History(str(db), readonly=True) as h:
        assert "verification failed" in h.rows()[0]["verdict"]


# ---- 6: one-line errors (exit 2), not tracebacks ----------------------------------------------
def _db_with_a_row(tmp_path: Path) -> Path:
    db = tmp_path / "h.sqlite"
    with History(str(db)) as h:
        h.add({"uid": "x", "kind": "check", "cell": "a very long cell name, line 9",
               "utc": "2026-01-01T00:00:00Z", "rmse_mm": 0.1, "passed": True, "data": {"k": 1}})
    return db


def test_a_schema_version_that_is_not_an_integer_is_one_line(tmp_path, capsys):
    import sqlite3

    db = _db_with_a_row(tmp_path)
    with sqlite3.connect(db) as c:
        c.execute("UPDATE robcal_schema SET version = 'two'")
    log = tmp_path / "d.csv"
    log.write_text(HEAD + "2026-01-01T00:00:00Z,c.toml,ab,6,0.1,0.2,0,0,0,0.5,yes\n")
    for argv in (["history", "--db", str(db)], ["history", "--db", str(db), "--import-csv", str(log)]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and "not an integer" in err and "Traceback" not in err, err


@pytest.mark.parametrize("where", ["missing/r.html", "file/r.html"])
def test_history_report_into_a_missing_folder_is_one_line(tmp_path, capsys, where):
    db = _db_with_a_row(tmp_path)
    (tmp_path / "file").write_text("x")
    rc = main(["history", "--db", str(db), "--report", str(tmp_path / where)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "r.html" in err, err


HEAD = ("utc,config,calibration_sha256,n_points,rmse_mm,max_error_mm,mean_dx_mm,mean_dy_mm,mean_dz_mm,"
        "tolerance_mm,passed\n")


def test_import_csv_not_utf8_is_one_line(tmp_path, capsys):
    log = tmp_path / "d.csv"
    line = "2026-01-01T00:00:00Z,c\xe9ll.toml,ab,6,0.1,0.2,0,0,0,0.5,yes\n"
    log.write_bytes(HEAD.encode() + line.encode("latin-1"))
    rc = main(["history", "--db", str(tmp_path / "h.sqlite"), "--import-csv", str(log)])
    err = capsys.readouterr().err
    assert rc == 2 and "UTF-8" in err and "Traceback" not in err, err


@pytest.mark.parametrize("col,value", [("rmse_mm", "nan"), ("max_error_mm", "inf"), ("rmse_mm", "-0.1"),
                                       ("n_points", "-3"), ("tolerance_mm", "Infinity")])
def test_import_csv_refuses_nan_inf_and_negatives(tmp_path, capsys, col, value):
    good = "2026-01-01T00:00:00Z,c.toml,ab,6,0.1,0.2,0,0,0,0.5,yes"
    row = dict(zip(HEAD.strip().split(","), good.split(","), strict=True))
    row[col] = value
    log = tmp_path / "d.csv"
    log.write_text(HEAD + ",".join(row.values()) + "\n")
    db = tmp_path / "h.sqlite"
    rc = main(["history", "--db", str(db), "--import-csv", str(log)])
    err = capsys.readouterr().err
    assert rc == 2 and "line 2" in err and col in err, err
    if db.exists():
        assert main(["history", "--db", str(db), "--json"]) == 0
        out = capsys.readouterr().out
        assert "Infinity" not in out and "NaN" not in out


# ---- 7: the EWMA of identical checks, whole cell names, --csv uid and data ---------------------
def test_ewma_of_identical_checks_has_no_limits_and_nothing_out_of_control():
    from robcal.procedure.history.history import ewma

    e = ewma([0.1234, 0.1234, 0.1234])
    assert e.out_of_control == [False, False, False]
    assert e.sigma == 0.0 and "no control limits" in e.note


def test_the_table_shows_whole_cell_names_and_csv_has_uid_and_data(tmp_path, capsys):
    db = _db_with_a_row(tmp_path)
    assert main(["history", "--db", str(db)]) == 0
    assert "a very long cell name, line 9" in capsys.readouterr().out
    assert main(["history", "--db", str(db), "--csv"]) == 0
    import csv
    import io

    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert rows[0]["uid"] == "x" and json.loads(rows[0]["data"]) == {"k": 1}
