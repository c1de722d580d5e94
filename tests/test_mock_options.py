"""The mocks' option tables go through the strict reader: a typo is a ConfigError naming the
table and the key, not a TypeError from a constructor."""

from __future__ import annotations

import re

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
