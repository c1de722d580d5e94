"""Golden GeoCOM transcripts (tests/golden/geocom/*.txt), checked independently against the
driver's codec and against the mock instrument over TCP."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import numpy as np
import pytest
from test_geocom_standin_cell import real_cell_or_standin

from robcal.drivers.geocom import codec
from robcal.mocks.devices.geocom_server import GeoComServer

GOLDEN = Path(__file__).parent / "golden" / "geocom"
FILES = sorted(GOLDEN.glob("*.txt"))


def _items(path: Path) -> list[tuple[str, str]]:
    out = []
    for raw in path.read_text().splitlines():
        if not raw or raw.startswith("#"):
            continue
        tag, _, rest = raw.partition(" ")
        out.append((tag, rest))
    return out


def _crc_arc(text: str) -> int:  # a third, independent CRC-16/ARC for the checker itself
    crc = 0
    for b in text.encode():
        for i in range(8):
            mix = (crc ^ (b >> i)) & 1
            crc = (crc >> 1) ^ (0xA001 if mix else 0)
    return crc


def _close(got: str, want: str) -> bool:
    g_head, _, g_body = got.partition(":")
    w_head, _, w_body = want.partition(":")
    if g_head.split(",")[:3] != w_head.split(",")[:3]:
        return False
    gv, wv = g_body.split(","), w_body.split(",")
    if len(gv) != len(wv) or gv[0] != wv[0]:
        return False
    return all(math.isclose(float(a), float(b), abs_tol=1e-3) for a, b in zip(gv[1:], wv[1:], strict=True))


def test_golden_files_present() -> None:
    assert len(FILES) >= 3


def _driver_accepts(text: str) -> bool | None:
    """Whether the driver's codec parses ``text`` as a well-formed, catalogued request; if so,
    re-encoding the parsed values must give the line back exactly."""
    try:
        req = codec.decode_request(text)
        spec = codec.CATALOGUE[req.rpc]
        if req.trid is None or req.trid > 32767:
            return None  # valid, but never sent by the driver (it always uses TrIds 1..32767)
        if len(req.values) != len(spec.params):
            return False
        vals = [codec.parse_value(f, t) for f, t in zip(spec.params, req.values, strict=True)]
    except (codec.ProtocolError, KeyError):
        return False
    if codec.request_crc_ok(req) is False:
        return False
    again = codec.encode_request(spec, vals, trid=req.trid, crc=req.crc is not None, terminator=b"")
    assert again.decode() == text
    return True


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_golden_against_driver_codec(path: Path) -> None:
    last_ok = None
    for tag, text in _items(path):
        if tag == "=":
            line, value = text.rsplit(" ", 1)
            assert codec.crc16_arc(line) == int(value)
        elif tag == ">":
            last_ok = _driver_accepts(text)
        elif tag in ("<", "<~"):
            rep = codec.decode_reply(text)
            assert rep.crc_ok in (None, True)
            # a request the codec rejects is one the instrument rejects too
            if last_ok is False:
                assert rep.com_rc != 0 or rep.rc == 2, (text, "driver codec accepted less")
            if rep.com_rc == 0 and rep.rc in codec.DATA_CODES and rep.tokens:
                # the only data reply in the files is the manual's 2108 example
                vals = codec.decode_values(2108, rep)
                assert vals == (0.7853981634, 1.5707963268, 4.250413)
            assert codec.encode_reply(rep.com_rc, rep.trid, rep.rc, rep.tokens,
                                      crc=rep.crc is not None, terminator=b"").decode() == text


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_golden_against_mock(path: Path) -> None:
    cell = real_cell_or_standin(time_scale=500.0)
    with GeoComServer(cell) as srv, socket.create_connection(srv.address, timeout=5) as s:
        f = s.makefile("rwb")
        for tag, text in _items(path):
            if tag == "@":
                what, _, arg = text.partition(" ")
                if what == "smr":
                    cell.set_static_reflector(np.array([float(v) for v in arg.split(",")]))
                    srv.mock._aim_at_reflector()
                else:
                    cell.faults.inject("tracker", what)
            elif tag == ">":
                f.write(text.encode() + b"\r\n")
                f.flush()
            elif tag in ("<", "<~"):
                got = f.readline().decode().rstrip("\r\n")
                if tag == "<":
                    assert got == text
                else:
                    assert _close(got, text), (got, text)
                head = got.split(":")[0].split(",")
                if len(head) == 4:  # CRC'd: check it with the checker's own CRC
                    assert _crc_arc(",".join(head[:3]) + ":" + got.split(":", 1)[1]) == int(head[3])
