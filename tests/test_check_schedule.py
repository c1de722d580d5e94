"""The shipped scheduling files: the systemd units and the docs' cron line call robcal with
options it accepts."""

from __future__ import annotations

import configparser
import re
import shlex
from pathlib import Path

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
    assert args.calibration == "/var/lib/robcal/cell3/result.json" and args.quiet
    assert "SuccessExitStatus" not in svc["Service"]  # 4 (recalibrate) must show as a failed unit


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
