"""The Modbus driver's value codec against golden register images and by round trips."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robcal.drivers.modbus.codec import SIGNEDNESS, WORD_ORDERS, ValueSpec, decode, encode

GOLDEN = Path(__file__).parent / "golden" / "modbus" / "registers.txt"


def golden_rows() -> list[tuple[str, str, str, float, float, list[int]]]:
    rows = []
    for line in GOLDEN.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        t, order, sign, scale, value, *regs = line.split()
        rows.append((t, order, sign, float(scale), float(value), [int(r, 16) for r in regs]))
    return rows


@pytest.mark.parametrize("row", golden_rows(), ids=lambda r: f"{r[0]}-{r[1]}-{r[4]:g}")
def test_golden_registers(row: tuple) -> None:
    t, order, sign, scale, value, regs = row
    spec = ValueSpec("v", "holding", 0, t, order, sign, scale)
    assert encode(spec, value) == regs
    got = decode(spec, regs)
    if t == "float32":
        assert got == pytest.approx(value, rel=1e-7)
    else:
        assert got == pytest.approx(value, abs=1e-9)


def test_out_of_range_is_refused_with_the_value_name() -> None:
    spec = ValueSpec("tx", "holding", 0, "int16", scale=0.1, unit="mm")
    with pytest.raises(ValueError, match=r"tx.*outside int16"):
        encode(spec, 4000.0)
    with pytest.raises(ValueError, match="not a finite"):
        encode(spec, math.nan)
    u = ValueSpec("speed", "holding", 0, "uint16")
    with pytest.raises(ValueError, match="outside uint16"):
        encode(u, -1)


def test_strings_and_bits() -> None:
    spec = ValueSpec("text", "holding", 0, "string", length=4)
    regs = encode(spec, "AB C")
    assert regs == [0x4142, 0x2043, 0, 0]
    assert decode(spec, regs) == "AB C"
    coil = ValueSpec("go", "coil", 5, "bool")
    assert encode(coil, True) == [1] and decode(coil, [True]) is True


@settings(max_examples=200, deadline=None)
@given(raw=st.integers(-(2**31) + 1, 2**31 - 1), order=st.sampled_from(WORD_ORDERS),
       sign=st.sampled_from(SIGNEDNESS))
def test_int32_round_trip(raw: int, order: str, sign: str) -> None:
    spec = ValueSpec("v", "holding", 0, "int32", order, sign, 0.001)
    regs = encode(spec, raw * 0.001)
    assert len(regs) == 2 and all(0 <= r <= 0xFFFF for r in regs)
    assert round(decode(spec, regs) / 0.001) == raw  # type: ignore[operator]


@settings(max_examples=100, deadline=None)
@given(raw=st.integers(-32767, 32767), sign=st.sampled_from(SIGNEDNESS))
def test_int16_round_trip(raw: int, sign: str) -> None:
    spec = ValueSpec("v", "holding", 0, "int16", "ABCD", sign, 1.0)
    assert decode(spec, encode(spec, raw)) == raw


def test_sign_magnitude_differs_from_twos_complement() -> None:
    a = ValueSpec("v", "holding", 0, "int16", signedness="sign_magnitude")
    b = ValueSpec("v", "holding", 0, "int16")
    assert encode(a, -1) == [0x8001] and encode(b, -1) == [0xFFFF]
    assert decode(a, [0xFFFF]) == -32767


def test_quantum() -> None:
    assert ValueSpec("v", "holding", 0, "int32", scale=0.01).quantum() == 0.01
    q = ValueSpec("v", "holding", 0, "float32").quantum(2000.0)
    assert 1e-4 < q < 2.5e-4  # float32 spacing near 2 m in mm
