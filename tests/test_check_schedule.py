"""The shipped scheduling files: the systemd units and the docs' cron line call robcal with
options it accepts."""

from __future__ import annotations

import configparser
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from robcal.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "configs" / "systemd"


def unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read_string((UNITS / name).read_text())
    return cp


def test_service_runs_a_valid_check_command():
    svc = unit("robcal-check@.service")
    assert svc["Service"]["Type"] == "oneshot"
    argv = shlex.split(svc["Service"]["ExecStart"].replace("%i", "cell3"))
    assert Path(argv[0]).name == "robcal"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "check" and args.config == "/etc/robcal/cell3.toml"
    assert args.quiet and args.out is None
    assert "SuccessExitStatus" not in svc["Service"]  # 4 (recalibrate) must show as a failed unit
    # the calibration is a whole run folder (its measurements.csv is the drift's reference), kept
    # under the cell's state directory, where the history (the calibration's and the checks') is
    cal = Path(args.calibration)
    cell = Path(svc["Service"]["WorkingDirectory"].replace("%i", "cell3"))
    assert cal.name == "result.json" and cal.parent != cell and cal.parent.parent == cell
    assert cell == Path("/var/lib/robcal/cell3")
    env = dict(x.split("=", 1) for x in shlex.split(svc["Service"]["Environment"].replace("%i", "cell3")))
    assert Path(env["ROBCAL_HISTORY_DB"]) == cell / "history.sqlite"
    # robcal run --out CELL/calibration records beside its folder: the same database
    from robcal.procedure.history.history import DEFAULT_NAME
    assert cal.parent.parent / DEFAULT_NAME == Path(env["ROBCAL_HISTORY_DB"])
    # an RSI cell's real-time loop needs these (docs/kuka-rsi.md)
    assert svc["Service"]["LimitRTPRIO"] == "80" and svc["Service"]["LimitMEMLOCK"] == "infinity"
    rsi = (ROOT / "docs" / "kuka-rsi.md").read_text()
    assert "LimitRTPRIO=80" in rsi and "LimitMEMLOCK=infinity" in rsi
    assert svc["Service"]["User"] == "robcal" and argv[0] == "/opt/robcal/bin/robcal"


def test_the_install_is_documented():
    """What the unit assumes (a venv at /opt/robcal, a robcal system user, the config under
    /etc/robcal and the calibration's folder under /var/lib/robcal) is spelled out in the docs."""
    text = (ROOT / "docs" / "check.md").read_text()
    section = text.split("### Installing the units", 1)[1].split("\n## ", 1)[0]
    for needle in ("python3 -m venv /opt/robcal", "useradd --system", " robcal",
                   "/etc/robcal/cell3.toml", "/var/lib/robcal/cell3/calibration",
                   "robcal run /etc/robcal/cell3.toml --out /var/lib/robcal/cell3/calibration",
                   "/etc/systemd/system/", "systemctl enable --now robcal-check@cell3.timer"):
        assert needle in section, needle


def test_units_pass_systemd_analyze_verify(tmp_path):
    """``systemd-analyze verify`` of an instance, under a root where /opt/robcal/bin/robcal
    exists (the one thing it checks that only the install provides)."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    units = tmp_path / "etc" / "systemd" / "system"
    units.mkdir(parents=True)
    for f in UNITS.iterdir():
        shutil.copy(f, units / f.name)
    exe = tmp_path / "opt" / "robcal" / "bin" / "robcal"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    for sysdir in ("lib/systemd/system", "usr/lib/systemd/system"):  # sysinit.target & co.
        if Path("/", sysdir).is_dir() and not (tmp_path / sysdir).exists():
            shutil.copytree(Path("/", sysdir), tmp_path / sysdir, symlinks=True)
    proc = subprocess.run([tool, "verify", "--man=no", f"--root={tmp_path}",
                           "robcal-check@cell3.service", "robcal-check@cell3.timer"],
                          capture_output=True, text=True, timeout=120)
    ours = [ln for ln in proc.stderr.splitlines() if "robcal-check" in ln]
    assert proc.returncode == 0 and not ours, proc.stderr


def test_timer_is_nightly_and_catches_up():
    t = unit("robcal-check@.timer")
    assert re.fullmatch(r"\*-\*-\* \d\d:\d\d:\d\d", t["Timer"]["OnCalendar"])
    assert t["Timer"]["Persistent"] == "true" and t["Install"]["WantedBy"] == "timers.target"


def test_cron_line_in_the_docs_is_a_valid_check_command():
    text = (ROOT / "docs" / "check.md").read_text()
    line = next(x.strip() for x in text.splitlines() if re.match(r"\s+\d+ \d+ \* \* \*\s+robcal ", x))
    cmd = line.split(None, 5)[5].split(">>")[0]
    args = build_parser().parse_args(shlex.split(cmd)[1:])
    assert args.command == "check" and args.db.startswith("postgresql://")
