"""Golden T2SA transcripts (tests/golden/t2sa/*.txt) checked against the driver's dialect
(templates and reply patterns) and, independently, against the T2SA mock over TCP."""

from __future__ import annotations

import re
import socket
from pathlib import Path

import numpy as np
import pytest
from test_geocom_standin_cell import real_cell_or_standin

from robcal.drivers.t2sa import Dialect
from robcal.mocks.devices.t2sa_server import T2saServer

GOLDEN = Path(__file__).parent / "golden" / "t2sa"
FILES = sorted(GOLDEN.glob("*.txt"))


def _items(path: Path) -> list[tuple[str, str]]:
    return [(raw.partition(" ")[0], raw.partition(" ")[2]) for raw in path.read_text().splitlines()
            if raw and not raw.startswith("#")]


def _pattern(text: str) -> re.Pattern[str]:
    out = []
    for tok in re.split(r"(<[^>]+>)", text):
        if tok == "<stamp>":
            out.append(r"\d\d/\d\d/\d{4} \d\d:\d\d:\d\d")
        elif tok.startswith("<") and tok.endswith(">"):
            out.append(r"([-+0-9.eE]+)")
        else:
            out.append(re.escape(tok))
    return re.compile("".join(out))


def _example(text: str) -> str:
    return re.sub(r"<([-0-9.]+)>", r"\1", text).replace("<stamp>", "07/25/2025 16:19:47")


def test_golden_files_present() -> None:
    assert len(FILES) >= 2


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_golden_against_driver_dialect(path: Path) -> None:
    d = Dialect.load(extensions=True)  # the golden files include robcal's bridge commands
    made = {d.commands["status"], d.commands["laser_status"], d.commands["laser_on"],
            d.commands["halt"], d.commands["lock_state"],
            d.commands["measure"].format(collection="A", group="ROBCAL", point="P1"),
            d.commands["measure"].format(collection="A", group="ROBCAL", point="P7"),
            d.commands["measure_mode"].format(duration_ms=500),
            d.commands["set_environment"].format(temperature_c=21.5, pressure_hpa=1008.0, humidity_pct=45.0)}
    for tag, text in _items(path):
        if tag == ">" and not any(bad in text for bad in ("BOGUS", ":7", "hot")):
            assert text in made, f"the driver never sends {text!r}"
        elif tag in ("<", "<~"):
            line = _example(text) if tag == "<~" else text
            ack, err = d.replies["ack"].fullmatch(line), d.replies["err"].fullmatch(line)
            assert ack or err, line
            body = (ack or err).group("body")  # type: ignore[union-attr]
            if "Single Point Measurement" in line:
                m = d.replies["point"].fullmatch(body)
                assert m and m.group("name") == "P7" and m.group("valid") == "True"
                assert [float(m.group(k)) for k in "xyz"] == [1500.0, -800.0, 400.0]
            if body == "LOFF":
                assert d.replies["laser_off"].fullmatch(body)
            if ack and int(ack.group("code")) == 300:
                assert 300 in d.codes["ok"]
            if err and int(err.group("code")) == 338:
                assert 338 in d.codes["not_ready"]


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_golden_against_mock(path: Path) -> None:
    cell = real_cell_or_standin(time_scale=500.0)
    with T2saServer(cell) as srv, socket.create_connection(srv.address, timeout=5) as s:
        f = s.makefile("rwb")
        for tag, text in _items(path):
            if tag == "@":
                what, _, arg = text.partition(" ")
                if what == "smr":
                    cell.set_static_reflector(np.array([float(v) for v in arg.split(",")]))
                    assert cell.tracker.search()
                elif what == "laser":
                    srv.mock.laser = arg
            elif tag == ">":
                f.write(text.encode() + b"\r\n")
                f.flush()
            else:
                got = f.readline().decode().rstrip("\r\n")
                if tag == "<":
                    assert got == text
                else:
                    m = _pattern(text).fullmatch(got)
                    assert m, (got, text)
                    want = [float(v) for v in re.findall(r"<([-0-9.]+)>", text)]
                    assert np.allclose([float(v) for v in m.groups()], want, atol=0.5)
