"""Property tests of the GeoCOM codecs (driver codec and the mock's parser, separately)."""

from __future__ import annotations

import math
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from test_geocom_standin_cell import StandinCell

from robcal.drivers.geocom import codec
from robcal.drivers.geocom.catalogue import RPCS, Field, Kind
from robcal.errors import ProtocolError
from robcal.mocks.devices.geocom_server import GeoComMock, crc16


def value_for(f: Field) -> st.SearchStrategy[Any]:
    if f.kind is Kind.BOOL:
        return st.booleans()
    if f.kind is Kind.SHORT:
        return st.integers(-32768, 32767)
    if f.kind in (Kind.LONG, Kind.ENUM):
        if f.enum is not None:
            return st.sampled_from(list(f.enum))
        return st.integers(-(2**31), 2**31 - 1)
    if f.kind is Kind.UNSIGNED:
        return st.integers(0, 2**32 - 1)
    if f.kind is Kind.DOUBLE:
        return st.floats(-1e6, 1e6, allow_nan=False)
    if f.kind is Kind.STRING:
        return st.text(st.characters(min_codepoint=1, max_codepoint=255), max_size=40)
    return st.integers(0, 255)


def same(f: Field, a: Any, b: Any) -> bool:
    if f.kind is Kind.DOUBLE:
        return math.isclose(a, b, rel_tol=0, abs_tol=1e-12 * max(1.0, abs(a)))
    if f.kind is Kind.BOOL:
        return bool(a) == bool(b)
    return a == b


@st.composite
def request(draw: Any) -> tuple[Any, list[Any], int, bool]:
    rpc = draw(st.sampled_from(RPCS))
    values = [draw(value_for(f)) for f in rpc.params]
    return rpc, values, draw(st.integers(1, 32767)), draw(st.booleans())


@settings(max_examples=300, deadline=None)
@given(request())
def test_request_round_trip(req: tuple[Any, list[Any], int, bool]) -> None:
    rpc, values, trid, crc = req
    line = codec.encode_request(rpc, values, trid=trid, crc=crc)
    back = codec.decode_request(line)
    assert (back.rpc, back.trid) == (rpc.number, trid)
    assert codec.request_crc_ok(back) is (True if crc else None)
    parsed = [codec.parse_value(f, t) for f, t in zip(rpc.params, back.values, strict=True)]
    assert all(same(f, a, b) for f, a, b in zip(rpc.params, values, parsed, strict=True))
    # the mock's CRC (bitwise, separate code) agrees with the driver's (table)
    text = line.decode().rstrip("\r\n")
    assert crc16(text) == codec.crc16_arc(text)


@st.composite
def reply(draw: Any) -> tuple[Any, list[Any], int, int, bool]:
    rpc = draw(st.sampled_from([r for r in RPCS if r.reply]))
    values = [draw(value_for(f)) for f in rpc.reply]
    return rpc, values, draw(st.integers(-32768, 32767)), draw(st.sampled_from([0, 1283, 1284])), \
        draw(st.booleans())


@settings(max_examples=300, deadline=None)
@given(reply())
def test_reply_round_trip(rep: tuple[Any, list[Any], int, int, bool]) -> None:
    rpc, values, trid, rc, crc = rep
    tokens = [codec.format_value(f, v) for f, v in zip(rpc.reply, values, strict=True)]
    line = codec.encode_reply(0, trid, rc, tokens, crc=crc)
    back = codec.decode_reply(line)
    assert (back.com_rc, back.trid, back.rc) == (0, trid, rc)
    assert back.crc_ok is (True if crc else None)
    vals = codec.decode_values(rpc, back)
    assert vals is not None
    assert all(same(f, a, b) for f, a, b in zip(rpc.reply, values, vals, strict=True))


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200), st.sampled_from(RPCS))
def test_arbitrary_bytes_never_crash_the_decoder(data: bytes, rpc: Any) -> None:
    for line in (data, b"%R1P," + data, b"%R1P,0,1:0," + data):
        try:
            r = codec.decode_reply(line)
            codec.decode_values(rpc, r)
        except ProtocolError:
            pass
    try:
        codec.decode_request(data)
    except ProtocolError:
        pass


class _Sink:
    closed = False

    def __init__(self) -> None:
        self.out: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.out.append(data)

    def close(self) -> None:
        self.closed = True


_MOCK = GeoComMock(StandinCell(time_scale=1e6))


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=120),
                 st.builds(lambda rpc, rest: b"%R1Q," + str(rpc.number).encode() + b",3:" + rest,
                           st.sampled_from(RPCS), st.binary(max_size=60))))
def test_arbitrary_bytes_never_crash_the_mock(line: bytes) -> None:
    sink = _Sink()
    _MOCK.handle(line.replace(b"\n", b""), sink)
    for out in sink.out:
        assert out.startswith(b"%R1P,") and out.endswith(b"\r\n")
