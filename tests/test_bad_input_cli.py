"""Bad command-line input: a one-line error naming the option, file or key, before any device is
opened or waited for; never a traceback (``robcal.cli.main`` lets anything but a RobcalError
through, so an unexpected exception fails these tests)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robcal.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
PAIRS = ROOT / "configs" / "examples" / "paper_table1_pairs.csv"


def run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(args)
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("robcal: error: "), err
    return lines[0]


def test_verbose_works_after_the_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(["solve", "-v", "--pairs", str(PAIRS)], capsys)
    assert rc == 0, err
    assert "3D RMSE 0.6728 mm" in out
    assert build_parser().parse_args(["solve", "--pairs", "x", "-vv"]).verbose == 2
    assert build_parser().parse_args(["-v", "solve", "--pairs", "x"]).verbose == 1
    assert build_parser().parse_args(["mock", "tracker", "--dialect", "geocom", "-v"]).verbose == 1


@pytest.mark.parametrize("args, names", [
    (["--duration", "-1"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--timeout", "0"], "--timeout"),
])
def test_tracker_measure_arguments_checked_before_connecting(args: list[str], names: str,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    # port 1 on loopback refuses: if the driver tried to connect the error would be about that
    rc, _, err = run(["tracker", "measure", "--url", "socket://127.0.0.1:1", "--dialect", "geocom",
                      *args], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert names in line and "refused" not in line


@pytest.mark.parametrize("url", ["socket://127.0.0.1", "socket://127.0.0.1:99999", "socket://127.0.0.1:abc",
                                 "socket://:5000"])
def test_tracker_url_without_a_valid_port(url: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run(["tracker", "measure", "--url", url, "--dialect", "geocom"], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert url in line and "HOST:PORT" in line
    assert "NoneType" not in line and "debug|info" not in line


def test_report_on_a_journal_without_config_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "journal.jsonl").write_text('{"type":"start"}\n')
    rc, _, err = run(["report", str(tmp_path)], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert "journal.jsonl" in line and "config_path" in line


@pytest.mark.parametrize("args, name", [
    (["--timeout", "-1"], "--timeout"),
    (["--timeout", "0"], "--timeout"),
    (["--speed", "1000"], "--speed"),
    (["--speed", "0"], "--speed"),
    (["--speed", "nan"], "--speed"),
    (["--accel", "-5"], "--accel"),
    (["--connect-timeout", "0"], "--connect-timeout"),
])
@pytest.mark.timeout(100)  # waiting for a controller would take the 120 s connect timeout: a hang guard
def test_robot_move_arguments_checked_before_waiting_for_a_controller(
        args: list[str], name: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run(["robot", "move", "--listen", "127.0.0.1:0", "--pose", "900,0,1200,180,0,180",
                      "--connect-timeout", "120", *args], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert name in line


def test_robot_move_help_tells_the_speed_limit_truly(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["robot", "move", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "capped" not in out
    assert "at most 250" in out and "refused" in out


def test_check_with_a_non_numeric_tcp(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = tmp_path / "result.json"
    cal.write_text(json.dumps({"tracker_from_base": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                     [0, 0, 0, 1]], "tcp_mm": "abc"}))
    rc, _, err = run(["check", str(ROOT / "configs" / "kr16_geocom_dryrun.toml"), "--calibration", str(cal),
                      "--dry-run", "--out", str(tmp_path / "out")], capsys)
    assert rc == 2
    line = one_line_error(err)
    assert str(cal) in line and "tcp_mm" in line
    assert not (tmp_path / "out").exists()
