"""Golden RSI frames (tests/golden/rsi) checked against the driver's codec and, separately, the
mock controller's encoder and reply parser. The two share no code; the test reads values out of
the golden files with its own regular expression."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from robcal.drivers.kuka_rsi.codec import ReplyTemplate, extract_delay, extract_ipoc, parse_rob
from robcal.errors import ProtocolError
from robcal.geometry import Pose
from robcal.mocks.devices.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

pytestmark = pytest.mark.timeout(10)

GOLDEN = Path(__file__).parent / "golden" / "rsi"
_ATTR = re.compile(r'<(\w+)((?:\s+\w+="[^"]*")+)\s*/>')
_KV = re.compile(r'(\w+)="([^"]*)"')


def golden(name: str) -> bytes:
    return (GOLDEN / name).read_bytes()


def values(frame: bytes) -> dict[str, dict[str, float]]:
    """Element → {attribute: float}, by regex (independent of both codecs)."""
    out = {}
    for tag, attrs in _ATTR.findall(frame.decode()):
        out[tag] = {k: float(v) for k, v in _KV.findall(attrs)}
    return out


def ipoc_of(frame: bytes) -> int:
    return int(re.search(rb"<IPOC>(\d+)</IPOC>", frame).group(1))


def transcript():
    lines = (GOLDEN / "transcript_kr_c4_4ms.txt").read_text().splitlines()
    return [(ln[0], ln[2:].encode()) for ln in lines if ln[:2] in ("> ", "< ")]


# ---- driver side ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["rob_reference_example.xml", "rob_kr_c4_full.xml",
                                  "rob_ros1_simulator_upper_type.xml"])
def test_driver_parses_golden_rob_frames(name):
    data = golden(name)
    f = parse_rob(data)
    v = values(data)
    assert f.ipoc == ipoc_of(data) == extract_ipoc(data) == extract_ipoc(bytearray(data), len(data))
    assert f.rob_type == "KUKA"
    assert f.delay == int(v["Delay"]["D"]) == extract_delay(data)
    assert f.cart["RIst"] == tuple(v["RIst"][k] for k in "XYZABC")
    assert f.axes["AIPos"] == tuple(v["AIPos"][f"A{i}"] for i in range(1, 7))


def test_driver_refuses_entities_and_handles_short_first_frame():
    with pytest.raises(ProtocolError, match="refused"):
        parse_rob(golden("rob_hostile_entities.xml"))
    f = parse_rob(golden("rob_rsi2_short_first.xml"))
    assert f.ipoc == 123456784 and not f.cart and f.delay is None
    for bad in (b"<Rob><IPOC>12a</IPOC></Rob>", b"<Rob Type='KUKA'><RIst X='1'/>",
                b"<Sen><IPOC>1</IPOC></Sen>",
                b'<Rob><RIst X="a" Y="0" Z="0" A="0" B="0" C="0"/><IPOC>1</IPOC></Rob>'):
        with pytest.raises(ProtocolError):
            parse_rob(bad)
    assert extract_ipoc(b"<Rob><IPOC>-4</IPOC></Rob>") is None
    assert extract_ipoc(b"<Rob><RIst X='1'/>") is None


def test_driver_templates_reproduce_golden_replies():
    t = ReplyTemplate("ImFree", ("Stop", "RKorr"))
    assert t.reply(t.body(), 123456784) == golden("sen_rkorr_zero.xml")
    rk = (12.5, -3.25, 0.125, 1.0, -0.5, 0.25)
    assert t.reply(t.body(rkorr=rk), 4012) == golden("sen_rkorr_move.xml")
    assert t.reply(t.body(stop=True, rkorr=rk), 4024) == golden("sen_stop.xml")
    k = ReplyTemplate("KROSHU", ("Stop", "AKorr"), akorr_tag="AK")
    ak = (1.5, -2.0, -0.0, 0.0, 3.1415926, -0.1)
    assert k.reply(k.body(akorr=ak), 123456784) == golden("sen_kroshu_ak.xml")


def test_driver_side_of_the_transcript():
    t = ReplyTemplate("ImFree", ("Stop", "RKorr"))
    last_rob = None
    for direction, frame in transcript():
        if direction == ">":
            f = parse_rob(frame)
            assert f.ipoc == extract_ipoc(frame) == ipoc_of(frame)
            last_rob = f
        else:
            v = values(frame)["RKorr"]
            stop = b"<Stop>1</Stop>" in frame
            body = t.body(stop=stop, rkorr=tuple(v[k] for k in "XYZABC"))
            assert last_rob is not None
            assert t.reply(body, last_rob.ipoc) == frame


# ---- mock side --------------------------------------------------------------------------
def _mock(**cfg) -> KukaRsiController:
    return KukaRsiController(None, ("127.0.0.1", 9), config=RsiControllerConfig(**cfg))


def _encode(ctl: KukaRsiController, frame: bytes) -> bytes:
    v = values(frame)
    pose = Pose.from_kuka(*(v["RIst"][k] for k in "XYZABC"))
    sol = Pose.from_kuka(*(v.get("RSol", v["RIst"])[k] for k in "XYZABC"))
    q = np.radians([v["AIPos"][f"A{i}"] for i in range(1, 7)])
    qs = np.radians([v.get("ASPos", v["AIPos"])[f"A{i}"] for i in range(1, 7)])
    ctl.late_count = int(v["Delay"]["D"])
    return ctl._frame(ipoc_of(frame), pose, sol, q, qs)


def _same_modulo_180(a: bytes, b: bytes) -> bool:
    """A = ±180° (and C) are the same angle; the encoder may pick either sign."""
    return a.replace(b'"-180.', b'"180.') == b.replace(b'"-180.', b'"180.')


def test_mock_encodes_golden_rob_frames():
    full = golden("rob_kr_c4_full.xml")
    assert _encode(_mock(), full) == full
    ref = golden("rob_reference_example.xml")
    assert _same_modulo_180(_encode(_mock(send_elements=("RIst", "AIPos", "Delay")), ref), ref)
    ros = golden("rob_ros1_simulator_upper_type.xml")
    assert _same_modulo_180(_encode(_mock(type_attr="TYPE", precision=1), ros), ros)


def test_mock_parses_golden_replies():
    ctl = _mock()
    r = ctl._parse_reply(golden("sen_rkorr_move.xml"), 4012)
    assert r is not None and not r.stop and r.rkorr == (12.5, -3.25, 0.125, 1.0, -0.5, 0.25)
    assert ctl._parse_reply(golden("sen_rkorr_move.xml"), 4016) is None  # not this cycle's IPOC
    r = ctl._parse_reply(golden("sen_stop.xml"), 4024)
    assert r is not None and r.stop
    k = _mock(sen_type="KROSHU", akorr_tag="AK")
    r = k._parse_reply(golden("sen_kroshu_ak.xml"), 123456784)
    assert r is not None and r.akorr is not None and math.isclose(r.akorr[4], 3.141593)
    assert ctl._parse_reply(golden("sen_kroshu_ak.xml"), 123456784) is None
    assert ctl.wrong_sen_type == 1


def test_mock_side_of_the_transcript():
    ctl = _mock(send_elements=("RIst", "AIPos", "Delay"))
    last_ipoc = None
    for direction, frame in transcript():
        if direction == ">":
            assert _same_modulo_180(_encode(ctl, frame), frame)
            last_ipoc = ipoc_of(frame)
        else:
            r = ctl._parse_reply(frame, last_ipoc)
            assert r is not None and r.rkorr == tuple(values(frame)["RKorr"][k] for k in "XYZABC")
