"""The seams a new driver plugs into: the driver registry, the mock registry, the optional
interface members (robot link statistics, tracker capabilities)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.drivers import registry
from robcal.drivers.robot import Robot
from robcal.drivers.tracker import Tracker, TrackerCapabilities
from robcal.errors import ConfigError
from robcal.mocks import serve
from robcal.mocks.cell.world import Cell

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "procedure_data" / "dryrun_small.toml"


def test_resolve_refuses_a_registered_class_of_the_wrong_kind(monkeypatch: pytest.MonkeyPatch) -> None:
    # a tracker class registered as a robot is a clear error, not a failure at first use
    monkeypatch.setitem(registry.ROBOTS, "wrong", "robcal.drivers.geocom:GeoComTracker")
    with pytest.raises(ConfigError, match=r"robot driver 'wrong' is registered as "
                                          r"'robcal.drivers.geocom:GeoComTracker', which is not a "
                                          r"robcal.drivers.robot.Robot subclass"):
        registry.resolve("robot", "wrong")
    monkeypatch.setitem(registry.TRACKERS, "missing-class", "robcal.drivers.geocom:NoSuchClass")
    with pytest.raises(ConfigError, match=r"not a robcal\.drivers\.tracker\.Tracker subclass"):
        registry.resolve("tracker", "missing-class")
    assert issubclass(registry.resolve("robot", "kuka-rsi"), Robot)
    assert issubclass(registry.resolve("tracker", "t2sa"), Tracker)


def test_cli_choices_come_from_the_registries(monkeypatch: pytest.MonkeyPatch) -> None:
    from robcal.cli import build_parser

    monkeypatch.setitem(registry.TRACKERS, "newdialect", "robcal.drivers.t2sa:T2saTracker")
    monkeypatch.setitem(serve.MOCK_TRACKERS, "newdialect", "robcal.mocks.devices.t2sa_server:start_mock")
    parser = build_parser()
    args = parser.parse_args(["tracker", "measure", "--url", "loop://", "--dialect", "newdialect"])
    assert args.dialect == "newdialect"
    args = parser.parse_args(["mock", "tracker", "--dialect", "newdialect"])
    assert args.dialect == "newdialect"
    with pytest.raises(SystemExit):
        parser.parse_args(["tracker", "measure", "--url", "loop://", "--dialect", "nosuch"])


def test_mock_sub_tables_come_from_the_mock_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    mock = {"seed": 3, "geocom": {"precision": 9}, "new_robot": {"speed": 1}}
    cell_table, devices = serve.split_mock_table(mock)
    assert "new_robot" in cell_table and set(devices) == {"geocom"}
    monkeypatch.setitem(serve.MOCK_ROBOTS, "new-robot", f"{__name__}:fake_robot_mock")
    cell_table, devices = serve.split_mock_table(mock)
    assert cell_table == {"seed": 3} and devices == {"geocom": {"precision": 9}, "new_robot": {"speed": 1}}


STARTED: list[dict[str, Any]] = []


def fake_robot_mock(cell: Cell, table: dict[str, Any], request: serve.MockRequest) -> serve.RunningMock:
    """A registered robot mock as a new driver would add one (a process-local stand-in)."""
    STARTED.append({"cell": cell, "table": table, "request": request})
    closed: list[bool] = []
    return serve.RunningMock(address={"host": "127.0.0.5"}, driver_options={"host": "127.0.0.5"},
                             close=lambda: closed.append(True), text="on 127.0.0.5", device=closed)


def test_a_registered_mock_gets_its_table_and_the_run_needs_and_returns_driver_options(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(serve.MOCK_ROBOTS, "new-robot", f"{__name__}:fake_robot_mock")
    STARTED.clear()
    mock = {"seed": 1, "new_robot": {"speed": 2.5}}
    with serve.start_all(mock, tracker_driver="geocom", robot_driver="new-robot",
                         robot_options={"port": 30004}, file="x.toml", loopback=True) as ms:
        (got,) = STARTED
        assert got["cell"] is ms.cell and got["table"] == {"speed": 2.5}
        req = got["request"]
        assert (req.driver, req.where, req.file, req.driver_options, req.loopback) == (
            "new-robot", "[mock.new_robot]", "x.toml", {"port": 30004}, True)
        line = ms.to_json()
        assert line["robot"] == {"host": "127.0.0.5"}
        assert line["driver_options"]["robot"] == {"host": "127.0.0.5"}
        assert line["driver_options"]["tracker"]["url"].startswith("socket://127.0.0.1:")
        assert ms.texts["robot"] == "on 127.0.0.5"
    with pytest.raises(ConfigError, match=r"\[robot\].driver 'kuka-kvp': no mock for it"):
        serve.start_all({"seed": 1}, tracker_driver="geocom", robot_driver="kuka-kvp")


def test_mock_serve_loopback_chooses_the_rsi_address_and_says_so() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "serve", str(SMALL), "--json",
                             "--loopback", "--exit-on-stdin-close"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        line = json.loads(proc.stdout.readline())
        listen = line["driver_options"]["robot"]["listen"]
        host, _, port = listen.rpartition(":")
        assert host == "127.0.0.1" and int(port) > 0 and port != "49152"
        assert line["robot"]["listen"] == listen
        assert line["driver_options"]["tracker"] == {"url": line["tracker"]["url"]}
        proc.stdin.close()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_link_stats_is_none_unless_a_back_end_keeps_them() -> None:
    robot = FakeRobot()
    assert robot.link_stats() is None


def test_tracker_capabilities_follow_the_hooks_a_driver_implements() -> None:
    caps = FakeTracker(FakeRobot()).capabilities
    assert caps.search and not caps.set_environment and not caps.set_reflector
    from robcal.drivers.geocom import GeoComTracker

    geocom = GeoComTracker.from_options({"url": "loop://"}).capabilities
    assert geocom.set_environment and geocom.set_reflector and geocom.search and geocom.lock_state


def test_t2sa_capabilities_follow_the_dialect_command_set() -> None:
    from robcal.drivers.t2sa import T2saTracker

    tr = T2saTracker.from_options({"url": "loop://"})
    caps = tr.capabilities
    assert isinstance(caps, TrackerCapabilities) and caps.search_needs_guess
    assert caps.set_environment == bool(tr.spec.commands.get("set_environment"))
