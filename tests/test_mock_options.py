"""The mocks' option tables go through the strict reader: a typo is a ConfigError naming the
table and the key, not a TypeError from a constructor."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from robcal.errors import ConfigError
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.geocom_server import GeoComServer
from robcal.mocks.devices.t2sa_server import T2saServer


@pytest.mark.parametrize(("cls", "where"), [(GeoComServer, "[mock.geocom]"), (T2saServer, "[mock.t2sa]")])
def test_unknown_key_names_table_and_key(cls: type, where: str) -> None:
    head = re.escape(f"cell.toml: {where}.slew_rad_sec: unknown key (known keys here: ")
    pattern = f"^{head}.*slew_rad_s"
    with pytest.raises(ConfigError, match=pattern):
        cls.from_table(Cell.default(), {"slew_rad_sec": 2.0}, where=where, file="cell.toml")


def test_wrong_types_and_ranges_are_config_errors() -> None:
    cell = Cell.default()
    with pytest.raises(ConfigError, match=r"\[mock\.geocom\]\.crc_supported: expected true or false"):
        GeoComServer.from_table(cell, {"crc_supported": "yes"})
    with pytest.raises(ConfigError, match=r"geocom\]\.firmware: expected a list of 3 finite integers"):
        GeoComServer.from_table(cell, {"firmware": [7, 0]})
    with pytest.raises(ConfigError, match=r"\[mock\.t2sa\]\.laser: expected one of 'LOFF', 'LON'"):
        T2saServer.from_table(cell, {"laser": "ON"})
    with pytest.raises(ConfigError, match=r"\[mock\.t2sa\]\.slew_rad_s: expected a number > 0"):
        T2saServer.from_table(cell, {"slew_rad_s": 0.0})


def test_known_keys_reach_the_mock() -> None:
    srv = GeoComServer.from_table(Cell.default(), {"name": "TM30", "firmware": [3, 1, 4], "port": 0})
    assert (srv.mock.name, srv.mock.firmware) == ("TM30", (3, 1, 4))
    t = T2saServer.from_table(Cell.default(), {"warmup_s": 5}, laser="LON")
    assert (t.mock.laser, t.mock.warmup_s) == ("LON", 5.0)


# ---- every mock of the registry, through its factory -----------------------------------------
# (driver, its cell's robot, the driver options the run hands the mock, a bad value, the message)
REFUSALS = {
    "geocom": ("kr16_2", {}, "slew_rad_s = 0.0", r"\.slew_rad_s: expected a number > 0, got 0\.0"),
    "t2sa": ("kr16_2", {}, 'laser = "ON"', r"\.laser: expected one of 'LOFF', 'LON', got 'ON'"),
    "kuka-rsi": ("kr16_2", {"listen": "127.0.0.1:0"}, "precision = 12",
                 r"\.precision: expected an integer in \[0, 9\], got 12"),
    "ur-rtde": ("ur5e", {}, "rate_hz = 600", r"\.rate_hz: expected a number in \[1, 500\], got 600"),
    "modbus": ("kr16_2", {}, "busy_rate = 2", r"\.busy_rate: expected a number in \[0, 1\], got 2"),
    "cia402-can": ("kr16_2", {"interface": "virtual", "channel": "unused"}, "node_ids = [1, 2]",
                   r"\.node_ids: expected a list of 6 integers in \[1, 127\], got \[1, 2\]"),
    "piper-can": ("piper", {"interface": "virtual", "channel": "unused"}, 'feedback_ms = "fast"',
                  r"\.feedback_ms: expected a finite number > 0, got 'fast'"),
}


def test_every_registered_mock_has_its_refusals_here() -> None:
    from robcal.mocks.serve import MOCK_ROBOTS, MOCK_TRACKERS

    assert set(REFUSALS) == {*MOCK_TRACKERS, *MOCK_ROBOTS}


def _refusal(tmp_path: Path, driver: str, line: str) -> str:
    """The factory's error for the table ``[mock.<name>]`` holding only ``line`` (line 2 of its
    file); nothing is started."""
    import tomllib

    from robcal.mocks.serve import MockRequest, mock_factory, table_name
    from robcal.tomlcheck import remember_source

    robot, driver_options, _, _ = REFUSALS[driver]
    name = table_name(driver)
    file = str(tmp_path / "cell.toml")
    remember_source(file, f"[mock.{name}]\n{line}\n")
    kind = "tracker" if driver in ("geocom", "t2sa") else "robot"
    request = MockRequest(driver=driver, where=f"[mock.{name}]", file=file,
                          driver_options=dict(driver_options))
    with pytest.raises(ConfigError) as ei:
        mock_factory(kind, driver)(Cell.default(robot=robot), tomllib.loads(line), request).close()
    return str(ei.value)


@pytest.mark.parametrize("driver", sorted(REFUSALS))
def test_each_mock_refuses_an_unknown_key_naming_file_line_and_every_known_key(
        tmp_path: Path, driver: str) -> None:
    name = driver.replace("-", "_")
    msg = _refusal(tmp_path, driver, "bogus_key = 1")
    head = f"{tmp_path / 'cell.toml'}:2: [mock.{name}].bogus_key: unknown key (known keys here: "
    assert msg.startswith(head), msg
    bad_key = REFUSALS[driver][2].split(" = ")[0]
    known = msg[len(head):].rstrip(")").split(", ")
    assert bad_key in known and "bogus_key" not in known and known == sorted(known), msg


@pytest.mark.parametrize("driver", sorted(REFUSALS))
def test_each_mock_refuses_a_bad_value_saying_what_was_expected(tmp_path: Path, driver: str) -> None:
    _, _, line, expected = REFUSALS[driver]
    name = driver.replace("-", "_")
    msg = _refusal(tmp_path, driver, line)
    assert re.match(re.escape(f"{tmp_path / 'cell.toml'}:2: [mock.{name}]") + expected + "$", msg), msg


def test_a_check_across_fields_names_the_file_and_table(tmp_path: Path) -> None:
    """What the reader cannot see key by key (the dataclass's own check) still names the file
    and the table, once."""
    msg = _refusal(tmp_path, "kuka-rsi", "cycle_ms = 5")
    assert msg == (f"{tmp_path / 'cell.toml'}:1: [mock.kuka_rsi]: cycle_ms must be 4 (#IPO_FAST) "
                   "or 12 (#IPO), not 5"), msg


def test_a_version_written_as_a_number_is_read_as_its_text() -> None:
    from robcal.mocks.devices.ur_controller import UrControllerConfig

    assert UrControllerConfig.from_table({"version": 5.11}).version == "5.11"
    assert UrControllerConfig.from_table({"start_joints_deg": [0, -90, 90, -90, -90, 0]}).start_joints_deg \
        == (0.0, -90.0, 90.0, -90.0, -90.0, 0.0)
