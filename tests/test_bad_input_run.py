"""``robcal run``, ``dry-run`` and ``check`` refuse what they cannot do before any device is
opened: a broken calibration file, a resume of the wrong kind of run or of a finished one, a
template configuration with placeholders. The resume advice names the command that resumes."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.cli import main
from robcal.procedure.run.runner import RunStopped
from robcal.procedure.run.session import execute
from robcal.procedure.setup.config import load_config

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).parent / "procedure_data"
SMALL = DATA / "dryrun_small.toml"
SITE = ROOT / "configs" / "kr16_geocom_site.toml"


def run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(args)
    out, err = capsys.readouterr()
    return rc, out, err


def error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("robcal: error: ")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


IDENTITY = np.eye(4).tolist()


def calibration(tmp_path: Path, **fields: object) -> Path:
    doc = {"tracker_from_base": IDENTITY, "tcp_mm": [1.0, 2.0, 90.0], **fields}
    p = tmp_path / "result.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("fields, key", [
    ({"tcp_mm": [float("nan"), 0.0, 90.0]}, "tcp_mm[0]"),
    ({"tcp_mm": "abc"}, "tcp_mm"),
    ({"tcp_mm": [1.0, True, 3.0]}, "tcp_mm[1]"),
    ({"tracker_from_base": (np.eye(4) * [1.01, 1.0, 1.0, 1.0]).tolist()}, "tracker_from_base"),
    ({"tracker_from_base": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, "tracker_from_base"),
    ({"tracker_from_base": IDENTITY[:3]}, "tracker_from_base"),
    ({"tracker_from_base": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 2]]}, "tracker_from_base[3]"),
    ({"tracker_from_base": [[1, 0, 0, 0], [0, 1, 0, "x"], [0, 0, 1, 0], [0, 0, 0, 1]]},
     "tracker_from_base[1][3]"),
])
def test_check_refuses_a_broken_calibration_before_anything_moves(
        tmp_path: Path, fields: dict, key: str, capsys: pytest.CaptureFixture[str]) -> None:
    cal = calibration(tmp_path, **fields)
    out = tmp_path / "check"
    rc, _, err = run(["check", str(SMALL), "--calibration", str(cal), "--dry-run", "--out", str(out)], capsys)
    assert rc == 2
    line = error_line(err)
    assert str(cal) in line and key in line
    assert not out.exists()  # the mocks were never started, nothing was moved


def test_check_warns_about_a_calibration_from_another_configuration(tmp_path: Path) -> None:
    from robcal.procedure.check.check import calibration_warnings
    from robcal.procedure.outputs.formats import load_calibration

    cfg = load_config(SMALL)
    same = load_calibration(calibration(tmp_path, provenance={"config_sha256": cfg.sha256}))
    def warnings(cal):  # a bare result.json also warns that the drift falls back to the prediction
        return [w for w in calibration_warnings(cfg, cal) if "measurements.csv" not in w]

    assert warnings(same) == []
    other = load_calibration(calibration(tmp_path, provenance={"config_sha256": "f" * 64,
                                                               "config_path": "other.toml"}))
    (w,) = warnings(other)
    assert "another configuration" in w and "other.toml" in w and "ffffffffffff" in w


@pytest.fixture
def listening(tmp_path: Path):
    """A TCP socket that records whether anybody connected, and a copy of the minimal config
    whose tracker URL points at it."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    cfg = tmp_path / "cfg.toml"
    cfg.write_text((DATA / "minimal.toml").read_text()
                   .replace('url = "socket://127.0.0.1:1"', f'url = "socket://127.0.0.1:{port}"'))

    def connected() -> bool:
        srv.settimeout(0.2)
        try:
            conn, _ = srv.accept()
        except TimeoutError:
            return False
        conn.close()
        return True

    yield cfg, connected
    srv.close()


def journal(run_dir: Path, cfg_path: Path, *, provenance: dict | None = None,
            completed: bool = False) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = load_config(cfg_path)
    recs: list[dict] = [{"type": "start", "config_path": str(cfg_path), "config_sha256": cfg.sha256,
                         "devices": {}, **({"provenance": provenance} if provenance else {})},
                        {"type": "step", "seq": 0, "step": {"kind": "note", "text": "x"}}]
    if completed:
        recs.append({"type": "stop", "reason": "completed"})
    (run_dir / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))


def test_run_resume_refuses_a_dry_run_journal_before_connecting(
        tmp_path: Path, listening, capsys: pytest.CaptureFixture[str]) -> None:
    cfg, connected = listening
    journal(tmp_path / "dry", cfg, provenance={"dry_run": True})
    rc, _, err = run(["run", "--resume", str(tmp_path / "dry")], capsys)
    assert rc == 2
    line = error_line(err)
    assert "robcal dry-run" in line and f"--out {tmp_path / 'dry'} --resume" in line
    assert not connected()


def test_run_resume_of_a_completed_run_says_so_before_connecting(
        tmp_path: Path, listening, capsys: pytest.CaptureFixture[str]) -> None:
    cfg, connected = listening
    journal(tmp_path / "done", cfg, completed=True)
    rc, _, err = run(["run", "--resume", str(tmp_path / "done")], capsys)
    assert rc == 2
    assert "already complete" in error_line(err)
    assert not connected()


def test_check_resume_refuses_a_calibration_journal(tmp_path: Path, listening,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    cfg, connected = listening
    journal(tmp_path / "cal", cfg)
    cal = calibration(tmp_path)
    rc, _, err = run(["check", str(cfg), "--calibration", str(cal), "--out", str(tmp_path / "cal"),
                      "--resume"], capsys)
    assert rc == 2
    line = error_line(err)
    assert "robcal run" in line and f"robcal run --resume {tmp_path / 'cal'}" in line
    assert not connected()


def test_dry_run_resume_needs_the_folder(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run(["dry-run", str(SMALL), "--resume"], capsys)
    assert rc == 2
    assert "--out RUN_DIR" in error_line(err)


def test_run_refuses_a_config_with_placeholders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run(["run", str(SITE), "--out", str(tmp_path / "site")], capsys)
    assert rc == 2
    line = error_line(err)
    assert "FILL IN" in line
    for key in ("[tracker.options].url", "[safety].box_min_mm", "[robot.options].listen"):
        assert key in line
    assert "No route" not in line and not (tmp_path / "site").exists()


def test_a_refused_dry_run_leaves_no_output_folder(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    far = tmp_path / "far.toml"
    far.write_text(SMALL.read_text()
                   .replace("box_max_mm = [1500.0, 600.0, 1700.0]", "box_max_mm = [2600.0, 600.0, 1700.0]")
                   .replace("max_step_mm = 800.0", "max_step_mm = 2000.0")
                   .replace("[916.832, 200.0, 1391.0, 180.0, 60.0, 180.0]",
                            "[2500.0, 200.0, 1391.0, 180.0, 60.0, 180.0]"))
    rc, _, err = run(["dry-run", str(far), "--out", str(tmp_path / "b")], capsys)
    assert rc == 2
    assert "not reachable" in error_line(err)
    assert not (tmp_path / "b").exists()


def test_stop_messages_name_the_command_that_resumes(tmp_path: Path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    robot = FakeRobot(cfg.safety, fail_on_move=4)
    hint = f"robcal dry-run {cfg.path} --out {tmp_path / 'r'} --resume"
    with pytest.raises(RunStopped) as info:
        execute(cfg, tmp_path / "r", tracker=FakeTracker(robot), robot=robot, quiet=True, resume_hint=hint)
    assert hint in str(info.value) and "robcal run --resume" not in str(info.value)
    robot = FakeRobot(cfg.safety, fail_on_move=4)
    with pytest.raises(RunStopped) as info:
        execute(cfg, tmp_path / "r2", tracker=FakeTracker(robot), robot=robot, quiet=True)
    assert f"robcal run --resume {tmp_path / 'r2'}" in str(info.value)


def test_report_on_a_dry_run_folder_keeps_the_truth_comparison(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from robcal.procedure.outputs.result import finish_run

    # the fake robot reports no real joints: no kinematic budget (the arm's errors) here
    text = SMALL.read_text()
    start = text.index("[solver.robot_errors]")
    small = tmp_path / "small.toml"
    small.write_text(text[:start] + text[text.index("[mock]", start):])
    cfg = load_config(small)
    robot = FakeRobot(cfg.safety)
    out = tmp_path / "dry"
    outcome = execute(cfg, out, tracker=FakeTracker(robot), robot=robot, quiet=True,
                      extra_provenance={"dry_run": True})
    finish_run(cfg, outcome, extra={"dry_run": {"wall_time_s": 12.5, "base_error_mm": 9.0}})
    rc, _, err = run(["report", str(out)], capsys)
    assert rc == 0, err
    res = json.loads((out / "result.json").read_text())
    dry = res["dry_run"]
    assert dry["wall_time_s"] == 12.5  # kept from the run
    assert dry["base_error_mm"] != 9.0 and "truth_inside_95" in dry  # re-compared with the new solve
    assert "truth" in (out / "report.html").read_text()


def test_a_mock_config_error_is_a_config_error_naming_the_file(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad_mock.toml"
    bad.write_text(SMALL.read_text().replace("[mock.kuka_rsi]", "[mock.kuka_rsi]\nbogus_key = 1", 1))
    rc, _, err = run(["dry-run", str(bad), "--out", str(tmp_path / "out")], capsys)
    assert rc == 2
    line = error_line(err)
    assert line.startswith(f"robcal: error: {bad}") and "[mock.kuka_rsi]" in line and "bogus_key" in line
    assert "did not start" not in line  # refused as a config error, before any mock was started
    assert not (tmp_path / "out").exists()


def test_a_missing_table_is_named_as_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "no_robot.toml"
    text = (DATA / "minimal.toml").read_text()
    start = text.index("[robot]")
    cfg.write_text(text[:start] + text[text.index("[safety]"):])
    rc, _, err = run(["run", str(cfg)], capsys)
    assert rc == 2
    assert f"{cfg}: [robot]: missing" in error_line(err)


def test_driver_option_and_preflight_errors_name_the_file_and_table(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    opt = tmp_path / "opt.toml"
    opt.write_text((DATA / "minimal.toml").read_text().replace('listen = "127.0.0.1:0"',
                                                               'listen = "127.0.0.1:0"\nbogus = 1'))
    rc, _, err = run(["run", str(opt), "--out", str(tmp_path / "a")], capsys)
    assert rc == 2
    line = error_line(err)
    no = opt.read_text().splitlines().index("bogus = 1") + 1
    assert f"{opt}:{no}: [robot.options].bogus: unknown option for driver 'kuka-rsi'" in line
    far = tmp_path / "far.toml"
    far.write_text((DATA / "minimal.toml").read_text().replace("[1400.0, 300.0, 1200.0, 0.0, 90.0, 0.0]",
                                                               "[1900.0, 300.0, 1200.0, 0.0, 90.0, 0.0]"))
    rc, _, err = run(["run", str(far), "--out", str(tmp_path / "b")], capsys)
    assert rc == 2
    line = error_line(err)
    assert line.startswith(f"robcal: error: {far}: pre-flight:") and "sample[2]" in line


def test_a_fault_in_a_dry_run_carries_the_mock_devices_reason(tmp_path: Path) -> None:
    import time

    from robcal.procedure.run.dryrun import explain_mock_stop, mock_stop_reasons

    out = tmp_path / "run"
    journal(out, DATA / "minimal.toml")
    now = time.time()
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now))
    old = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now - 3600))
    (out / "mocks.log").write_text(
        f"{old},100 INFO robcal.mocks.kuka_rsi_controller: mock kuka-rsi: an earlier run - RSI stopped\n"
        f"{stamp},200 INFO robcal.mocks.kuka_rsi_controller: mock kuka-rsi: ready on 127.0.0.1:4000\n"
        f"{stamp},300 INFO robcal.mocks.kuka_rsi_controller: mock kuka-rsi: Command gear torque A3: "
        "following error 0.646° (discontinuous correction) - RSI stopped\n")
    assert mock_stop_reasons(out / "mocks.log", since=now - 1) == [
        "mock kuka-rsi: Command gear torque A3: following error 0.646° (discontinuous correction)"
        " - RSI stopped"]
    err = explain_mock_stop(out, RunStopped("robot move failed at step 6: kuka-rsi: no RSI frame for 1 s"),
                            now - 1)
    assert isinstance(err, RunStopped) and err.exit_code == 3
    assert "no RSI frame for 1 s" in str(err) and "following error 0.646°" in str(err)
    notes = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
    assert notes[-1]["type"] == "note" and "following error 0.646°" in notes[-1]["text"]


def test_a_robot_fault_on_hardware_says_where_to_look_and_what_the_link_showed(tmp_path: Path) -> None:
    from robcal.commands.run import on_hardware
    from robcal.errors import RobotFaultError

    journal(tmp_path, DATA / "minimal.toml")
    with open(tmp_path / "journal.jsonl", "a") as fh:
        stats = {"cycles": 5000, "late_cycles": 7, "missed_cycles": 2, "latency_ms": {"p99": 1.36}}
        fh.write(json.dumps({"type": "link_stats", "robot": stats}) + "\n")
    with pytest.raises(RunStopped) as info, on_hardware(tmp_path):
        try:
            raise RobotFaultError("kuka-rsi: no RSI frame for 1 s")
        except RobotFaultError as exc:
            raise RunStopped("robot move failed at step 6: kuka-rsi: no RSI frame for 1 s") from exc
    text = str(info.value)
    assert "message window" in text and "late cycles 7" in text and "latency p99 1.36 ms" in text
