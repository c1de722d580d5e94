"""The modbus driver and the Modbus mock on the wire, against the request/response examples of
the Modbus specification (tests/golden/modbus/spec_examples.txt): the driver's requests and the
mock's replies, byte for byte, each inside a well-formed MBAP header (protocol id 0, length =
unit id + PDU)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient

from robcal.drivers.modbus import driver as modbus_driver
from robcal.drivers.modbus.driver import IllegalAddressError, ModbusRobot
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.modbus_server import ModbusRobotMock

GOLDEN = Path(__file__).parent / "golden" / "modbus" / "spec_examples.txt"

PROFILE = """[profile]
name = "spec-examples"
[defaults]
type = "uint16"
[values.r2]
address = 1
writable = true
[values.r3]
address = 2
writable = true
[values.x]
address = 107
unit = "mm"
writable = true
[values.y]
address = 108
unit = "mm"
writable = true
[values.z]
address = 109
unit = "mm"
writable = true
[values.a]
address = 110
unit = "deg"
writable = true
[values.b]
address = 111
unit = "deg"
writable = true
[values.c]
address = 112
unit = "deg"
writable = true
[pose]
values = ["x", "y", "z", "a", "b", "c"]
"""


def golden() -> dict[tuple[str, str], bytes]:
    out = {}
    for line in GOLDEN.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, direction, *hexes = line.split()
            out[(name, direction)] = bytes.fromhex("".join(hexes))
    return out


def test_requests_and_replies_match_the_specification(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    g = golden()
    frames: list[tuple[bool, bytes]] = []

    class Traced(ModbusTcpClient):
        def __init__(self, *args: object, **kw: object) -> None:
            def trace(sending: bool, data: bytes) -> bytes:
                frames.append((sending, bytes(data)))
                return data
            super().__init__(*args, trace_packet=trace, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(modbus_driver, "ModbusTcpClient", Traced)
    path = tmp_path / "spec.toml"
    path.write_text(PROFILE)
    with ModbusRobotMock(Cell.default(seed=1), str(path)) as mock:
        robot = ModbusRobot.from_options({"url": mock.url, "profile": str(path)})
        with robot:
            frames.clear()
            robot._write_values(("r2", "r3"), {"r2": 0x000A, "r3": 0x0102}, verify=False)
            robot._write_values(("x", "y", "z"), {"x": 555, "y": 0, "z": 100}, verify=False)
            got = robot._read_values([("x", "y", "z")])
            assert got == {"x": 555, "y": 0, "z": 100}
            with pytest.raises(IllegalAddressError):
                robot._request("read", "holding", 300, 1, ["nothing"])

    pdus, tids = [], []
    for sending, adu in frames:
        tid, proto = int.from_bytes(adu[0:2], "big"), adu[2:4]
        length, unit = int.from_bytes(adu[4:6], "big"), adu[6]
        assert proto == b"\x00\x00" and length == len(adu) - 6 and unit == 1, adu.hex()
        tids.append(tid)
        pdus.append((">" if sending else "<", adu[7:]))
    # four transactions, each request answered before the next; the server copies the request's
    # transaction identifier into its response (Modbus TCP implementation guide, MBAP header), and
    # the client gives each request its own
    assert [sending for sending, _ in frames] == [True, False] * 4
    assert tids[1::2] == tids[0::2] and len(set(tids[0::2])) == 4, tids
    assert (">", g[("fc16", ">")]) == pdus[0]
    assert ("<", g[("fc16", "<")]) == pdus[1]
    assert (">", g[("fc03", ">")]) == pdus[4]
    assert ("<", g[("fc03", "<")]) == pdus[5]
    assert ("<", g[("exc02", "<")]) == pdus[7]
