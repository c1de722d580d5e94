"""The history database: schema and migrations, records from robcal's files, parallel writers,
the CSV import, the EWMA chart and the CLI, on SQLite and on a real PostgreSQL server."""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import pg_server
import pytest

from robcal.cli import main
from robcal.errors import ConfigError, InputFileError
from robcal.procedure.history.history import (
    SCHEMA_VERSION,
    History,
    HistoryError,
    ewma,
    normalise_since,
    record_from_check,
    record_from_file,
    record_from_result,
    records_from_csv,
)


@pytest.fixture(scope="session")
def postgres():
    server, why = pg_server.start()
    if server is None:
        pytest.skip(f"PostgreSQL tests skipped: {why}")
    yield server
    server.stop()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'h.sqlite'}"
    return request.getfixturevalue("postgres").new_database()


def rec(uid: str, cell: str = "cellA", utc: str = "2026-01-01T00:00:00Z", **kw) -> dict:
    return {"uid": uid, "kind": "check", "cell": cell, "utc": utc, "rmse_mm": 0.1, "passed": True, **kw}


# ---- schema ------------------------------------------------------------------------------------
def test_new_database_has_the_newest_schema_and_rejects_a_newer_one(db_url):
    with History(db_url) as db:
        assert db.version() == SCHEMA_VERSION
        assert {"uid", "base_shift_mm", "ap_mm", "rp_mm", "exit_code"} <= db._columns()
        with db._write() as cur:
            cur.execute("UPDATE robcal_schema SET version = 99")
    with pytest.raises(HistoryError, match="schema version 99 was written by a newer robcal"):
        History(db_url)


def test_migration_from_version_1_keeps_the_rows(db_url):
    with History(db_url, target_version=1) as db:
        assert db.version() == 1
        assert "base_shift_mm" not in db._columns()
        assert db.add(rec("old-1", rmse_mm=0.25, base_shift_mm=9.9))  # v1 has no drift column: dropped
    with History(db_url) as db:  # opening with this robcal upgrades
        assert db.version() == SCHEMA_VERSION
        (old,) = db.rows()
        assert old["uid"] == "old-1" and old["rmse_mm"] == 0.25 and old["base_shift_mm"] is None
        assert old["passed"] is True
        assert db.add(rec("new-1", utc="2026-01-02T00:00:00Z", base_shift_mm=0.2, moved="not moved"))
        assert [r["base_shift_mm"] for r in db.rows()] == [None, 0.2]
    with History(db_url) as db:  # re-opening at the newest version changes nothing
        assert db.version() == SCHEMA_VERSION and db.count() == 2


def test_same_uid_is_stored_once_and_filters(db_url):
    with History(db_url) as db:
        assert db.add(rec("a", utc="2026-03-01T10:00:00Z"))
        assert not db.add(rec("a", utc="2026-03-01T10:00:00Z"))
        assert db.add_many([rec("b", cell="cellB", utc="2026-03-02T10:00:00Z"),
                            rec("c", utc="2026-03-03T10:00:00Z", kind="calibration"), rec("a")]) == 2
        assert db.count() == 3
        assert [r["uid"] for r in db.rows(cell="cellA")] == ["a", "c"]
        assert [r["uid"] for r in db.rows(since="2026-03-02T00:00:00Z")] == ["b", "c"]
        assert [r["uid"] for r in db.rows(kind="calibration")] == ["c"]
        assert db.cells() == ["cellA", "cellB"]
        with pytest.raises(ConfigError, match="without cell"):
            db.add({"uid": "x", "kind": "check", "utc": "2026-01-01T00:00:00Z"})


# ---- parallel writers --------------------------------------------------------------------------
N_PROC, N_EACH = 4, 40


def _writer(url: str, cell: str, barrier) -> None:
    barrier.wait(timeout=60)  # all open the (new) database at once: the migration lock is tested too
    with History(url) as db:
        for i in range(N_EACH):
            db.add(rec(f"{cell}-{i}", cell=cell, utc=f"2026-05-01T00:{i // 60:02d}:{i % 60:02d}Z"))


def test_parallel_writers_from_several_cells_lose_nothing(db_url):
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(N_PROC)
    procs = [ctx.Process(target=_writer, args=(db_url, f"cell{k}", barrier)) for k in range(N_PROC)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=180)
    assert [p.exitcode for p in procs] == [0] * N_PROC
    with History(db_url) as db:
        assert db.version() == SCHEMA_VERSION
        rows = db.rows()
    assert len(rows) == N_PROC * N_EACH
    assert {r["uid"] for r in rows} == {f"cell{k}-{i}" for k in range(N_PROC) for i in range(N_EACH)}


# ---- records from robcal's files ---------------------------------------------------------------
def write_result(d: Path, *, passed=True, name="kr16_cell3") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    res = {"name": name, "created_utc": "2026-02-01T08:00:00Z", "robcal_version": "0.1.0",
           "tracker_from_base": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
           "tcp_mm": [1.0, 2.0, 3.0],
           "verification": {"n_points": 3, "rmse_mm": 0.12, "max_error_mm": 0.2, "tolerance_mm": 0.5,
                            "passed": passed, "errors_xyz_mm": [[0.1, 0, 0], [0.2, 0, 0], [0.3, 0.3, 0]]},
           "provenance": {"config_path": "/x/c.toml", "config_sha256": "ab" * 32,
                          "devices": {"tracker": {"serial": "7"}}}}
    (d / "result.json").write_text(json.dumps(res))
    return d / "result.json"


def write_check(d: Path, *, passed=True, utc="2026-02-02T08:00:00Z", rmse=0.1) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    res = {"cell": "kr16_cell3", "utc": utc, "config": "/x/c.toml", "config_sha256": "ab" * 32,
           "robcal_version": "0.1.0", "exit_code": 0 if passed else 4, "devices": {"robot": {"x": "1"}},
           "check": {"calibration_sha256": "cd" * 32, "n_points": 30, "rmse_mm": rmse, "max_error_mm": 0.3,
                     "mean_error_xyz_mm": [0.01, -0.02, 0.03], "tolerance_mm": 0.5, "passed": passed,
                     "verdict": "holds: …", "errors_xyz_mm": [[0, 0, 0]] * 30}}
    (d / "check.json").write_text(json.dumps(res))
    return d / "check.json"


def test_records_from_result_and_check(tmp_path):
    r = record_from_result(write_result(tmp_path / "run"))
    assert r["kind"] == "calibration" and r["cell"] == "kr16_cell3" and r["utc"] == "2026-02-01T08:00:00Z"
    assert r["passed"] is True and r["rmse_mm"] == 0.12 and r["config_sha256"] == "ab" * 32
    assert r["mean_dx_mm"] == pytest.approx(0.2) and r["mean_dy_mm"] == pytest.approx(0.1)
    assert r["devices"] == {"tracker": {"serial": "7"}} and r["uid"].startswith("calibration:")
    c = record_from_file(write_check(tmp_path / "chk").parent)
    assert c["kind"] == "check" and c["calibration_sha256"] == "cd" * 32 and c["exit_code"] == 0
    assert (c["mean_dx_mm"], c["mean_dy_mm"], c["mean_dz_mm"]) == (0.01, -0.02, 0.03)
    assert "errors_xyz_mm" not in c["data"]["check"]
    with pytest.raises(InputFileError, match="no 'check'"):
        record_from_check(write_result(tmp_path / "r2"))
    with pytest.raises(InputFileError, match=r"neither check\.json nor result\.json"):
        record_from_file(tmp_path)


# ---- CSV import of today's drift log -----------------------------------------------------------
def test_csv_drift_log_from_robcal_check_imports_once(tmp_path, db_url):
    from robcal.procedure.check.check import append_history

    log = tmp_path / "drift.csv"
    for i, (rmse, ok) in enumerate([(0.11, True), (0.62, False)]):
        append_history(log, {"utc": f"2026-04-0{i + 1}T06:00:00Z", "config": "/plant/cell7.toml",
                             "check": {"calibration_sha256": "ef" * 32, "n_points": 30, "rmse_mm": rmse,
                                       "max_error_mm": rmse * 2, "mean_error_xyz_mm": [0.1, 0.2, -0.3],
                                       "tolerance_mm": 0.5, "passed": ok}})
    recs = records_from_csv(log)
    assert [(r["cell"], r["utc"], r["rmse_mm"], r["passed"], r["exit_code"]) for r in recs] == [
        ("cell7", "2026-04-01T06:00:00Z", 0.11, True, 0), ("cell7", "2026-04-02T06:00:00Z", 0.62, False, 4)]
    with History(db_url) as db:
        assert db.add_many(recs) == 2
        assert db.add_many(records_from_csv(log)) == 0
        assert [r["mean_dz_mm"] for r in db.rows()] == [-0.3, -0.3]
    bad = tmp_path / "bad.csv"
    bad.write_text(log.read_text().replace("0.62000", "zero"))
    with pytest.raises(InputFileError, match=r"bad.csv: line 3: not a number"):
        records_from_csv(bad)
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(InputFileError, match="line 1: expected the header"):
        records_from_csv(tmp_path / "other.csv")


# ---- EWMA --------------------------------------------------------------------------------------
def test_ewma_by_hand():
    # baseline 1, 2, 1, 2: μ0 = 1.5, mean moving range 1 → σ = 1/1.128; λ = 0.2, L = 3
    e = ewma([1, 2, 1, 2, 10], baseline=4)
    assert e.center == 1.5 and e.sigma == pytest.approx(1 / 1.128)
    assert e.z == pytest.approx([1.4, 1.52, 1.416, 1.5328, 3.22624])
    w1 = 3 / 1.128 * (0.2 / 1.8 * (1 - 0.8 ** 2)) ** 0.5
    assert e.upper[0] == pytest.approx(1.5 + w1) and e.lower[0] == pytest.approx(1.5 - w1)
    w5 = 3 / 1.128 * (0.2 / 1.8 * (1 - 0.8 ** 10)) ** 0.5
    assert e.upper[4] == pytest.approx(1.5 + w5)
    assert e.out_of_control == [False, False, False, False, True]


def test_since_forms():
    assert normalise_since("2026-03-04") == "2026-03-04T00:00:00Z"
    assert normalise_since("2026-03-04T05:06") == "2026-03-04T05:06:00Z"
    with pytest.raises(ConfigError, match="--since 'yesterday'"):
        normalise_since("yesterday")


# ---- the command line --------------------------------------------------------------------------
def test_cli_record_print_json_csv_report(tmp_path, db_url, capsys):
    write_result(tmp_path / "cal")
    for i in range(12):
        write_check(tmp_path / f"chk{i}", utc=f"2026-02-{i + 2:02d}T08:00:00Z",
                    rmse=0.4 if i == 11 else 0.1, passed=i != 11)
    dirs = [str(tmp_path / "cal"), *(str(tmp_path / f"chk{i}") for i in range(12))]
    assert main(["history", "--db", db_url, "--record", *dirs]) == 0
    assert "13 new of 13" in capsys.readouterr().out
    assert main(["history", "--db", db_url, "--record", dirs[0]]) == 0
    assert "0 new of 1" in capsys.readouterr().out
    assert main(["history", "--db", db_url, "--cell", "kr16_cell3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:3] == ["utc", "cell", "kind"] and len(lines) == 14
    assert main(["history", "--db", db_url, "--json", "--kind", "check", "--since", "2026-02-10"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert [r["utc"][:10] for r in js] == ["2026-02-10", "2026-02-11", "2026-02-12", "2026-02-13"]
    assert js[-1]["passed"] is False and js[-1]["exit_code"] == 4
    assert js[-1]["devices"] == {"robot": {"x": "1"}}
    assert main(["history", "--db", db_url, "--csv", "--kind", "calibration"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("id,utc,cell,kind,passed") and len(out) == 2 and ",calibration," in out[1]
    report = tmp_path / "trend.html"
    assert main(["history", "--db", db_url, "--report", str(report)]) == 0
    html = report.read_text()
    assert "kr16_cell3" in html and html.count("data:image/png;base64,") >= 1 and "EWMA" in html
    assert main(["history", "--db", db_url, "--since", "last week"]) == 2
    assert "--since 'last week'" in capsys.readouterr().err


def test_cli_import_csv(tmp_path, capsys):
    log = tmp_path / "d.csv"
    log.write_text("utc,config,calibration_sha256,n_points,rmse_mm,max_error_mm,mean_dx_mm,mean_dy_mm,"
                   "mean_dz_mm,tolerance_mm,passed\n2026-01-05T03:00:00Z,cfg/c9.toml,abcd,30,0.1,0.2,0,0,0,0.5,yes\n")
    db = tmp_path / "h.sqlite"
    assert main(["history", "--db", str(db), "--import-csv", str(log), "--cell", "line9"]) == 0
    assert "imported 1 new of 1" in capsys.readouterr().out
    with History(str(db)) as h:
        (r,) = h.rows()
    assert r["cell"] == "line9" and r["source"] == "csv-import d.csv"


def test_unreachable_postgres_is_a_one_line_error(tmp_path, capsys):
    pytest.importorskip("psycopg")
    url = f"postgresql://nobody@/nodb?host={tmp_path}&connect_timeout=2"
    assert main(["history", "--db", url]) == 2
    err = capsys.readouterr().err
    assert err.startswith("robcal: error: postgresql://nobody@/nodb") and "cannot connect" in err
    assert len(err.strip().splitlines()) == 1


# ---- a stopped check is recorded by the runner subscriber ---------------------------------------
def test_a_check_stopped_by_a_robot_fault_is_in_the_history(tmp_path, db_url):
    from procedure_fakes import FakeRobot, FakeTracker

    from robcal.procedure.history.history import StopRecorder
    from robcal.procedure.run.runner import RunStopped
    from robcal.procedure.run.session import execute
    from robcal.procedure.setup.config import load_config

    cfg = load_config(Path(__file__).parent / "procedure_data" / "minimal.toml")
    robot = FakeRobot(cfg.safety, fail_on_move=3)
    out = tmp_path / "chk"
    rec = StopRecorder(db_url, kind="check", cell="cell9", out_dir=out)
    with pytest.raises(RunStopped):
        execute(cfg, out, tracker=FakeTracker(robot, beam_breaks=1), robot=robot, quiet=True, check=True,
                subscribers=[rec])
    assert rec.stored, rec.message
    with History(db_url) as db:
        (r,) = db.rows()
    assert (r["kind"], r["cell"], r["exit_code"], r["passed"]) == ("check", "cell9", 3, None)
    assert r["verdict"].startswith("device fault: ") and "injected controller fault" in r["verdict"]
    assert r["config_sha256"] == cfg.sha256 and json.loads(r["devices"])["robot"]["serial"] == "R1"
    data = json.loads(r["data"])
    assert data["resumable"] and [f["during"] for f in data["faults"]][:1] == ["measure"]
