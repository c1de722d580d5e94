"""Register values ⇄ numbers for one value of a Modbus profile (the driver side).

A value occupies one register (int16, uint16), two (int32, uint32, float32), ``length``
registers (string, two ASCII bytes each, high byte first unless the value's ``byte_order`` is
``low_first``) or one bit (coil, discrete input).
Inside a register the bytes are big-endian (the Modbus rule); 32-bit values come in one of four
orders of their bytes A (most significant) … D:

- ``ABCD``: high word first (pymodbus ``word_order="big"``), e.g. Techman floats;
- ``CDAB``: low word first (``word_order="little"``), e.g. igus/CPR iRC int32, Kinova Gen3;
- ``BADC`` / ``DCBA``: the same with the bytes of each register swapped (some PLCs).

The arithmetic is pymodbus's ``convert_to_registers`` / ``convert_from_registers``; the two
byte-swapped orders swap the bytes of each register around it. Negative integers are two's
complement, or **sign-magnitude** (bit 15, or bit 31, is the sign; Niryo's convention) where
the profile says so. A scaled value is ``raw × scale`` in the value's unit; encoding rounds to
the nearest raw step and refuses a value that does not fit the type.

The mock (robcal.mocks.devices.modbus_server) has its own struct-based codec, so a bug here is not
shared with it; both are checked against the same golden registers (tests/golden/modbus).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymodbus.client import ModbusTcpClient

TYPES = ("int16", "uint16", "int32", "uint32", "float32", "string", "bool")
BYTE_ORDERS = ("high_first", "low_first")  # of a string's two characters in each register
WORD_ORDERS = ("ABCD", "CDAB", "BADC", "DCBA")
SIGNEDNESS = ("twos_complement", "sign_magnitude")
BIT_TABLES = ("coil", "discrete_input")
REGISTER_TABLES = ("holding", "input")
TABLES = (*BIT_TABLES, *REGISTER_TABLES)

_DT = ModbusTcpClient.DATATYPE
_PYMODBUS_TYPE = {"int16": _DT.INT16, "uint16": _DT.UINT16, "int32": _DT.INT32,
                  "uint32": _DT.UINT32, "float32": _DT.FLOAT32}
_BITS = {"int16": 16, "uint16": 16, "int32": 32, "uint32": 32}


@dataclass(frozen=True)
class ValueSpec:
    """Where and how one value sits in the map (see docs/modbus.md for every field)."""

    name: str
    table: str
    address: int
    type: str
    word_order: str = "ABCD"
    signedness: str = "twos_complement"
    scale: float = 1.0
    unit: str = ""
    length: int = 1  # registers of a string
    writable: bool = False
    byte_order: str = "high_first"  # a string's characters: "high_first" or "low_first" in each register

    @property
    def count(self) -> int:
        """Registers (or bits) the value occupies."""
        if self.type == "string":
            return self.length
        if self.type in ("int32", "uint32", "float32"):
            return 2
        return 1

    @property
    def end(self) -> int:
        """One past the last address."""
        return self.address + self.count

    @property
    def signed(self) -> bool:
        return self.type in ("int16", "int32")

    def raw_range(self) -> tuple[int, int]:
        bits = _BITS[self.type]
        if not self.signed:
            return 0, (1 << bits) - 1
        if self.signedness == "sign_magnitude":
            return -((1 << (bits - 1)) - 1), (1 << (bits - 1)) - 1
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1

    def quantum(self, magnitude: float = 0.0) -> float:
        """The smallest step of the value in its unit: ``scale`` for integers; for float32 the
        spacing of float32 numbers at ``magnitude`` (times ``scale``)."""
        if self.type == "float32":
            m = max(abs(magnitude), 1e-30)
            return abs(self.scale) * 2.0 ** (math.floor(math.log2(m)) - 23)
        return abs(self.scale)


def _swap_bytes(regs: list[int]) -> list[int]:
    return [((r & 0xFF) << 8) | (r >> 8) for r in regs]


def _pymodbus_order(order: str) -> str:
    return "big" if order in ("ABCD", "BADC") else "little"


def decode(spec: ValueSpec, regs: list[int] | list[bool]) -> float | int | str | bool:
    """The value from its registers (or bit), scaled into the value's unit."""
    if spec.type == "bool" or spec.table in BIT_TABLES:
        if spec.table in BIT_TABLES:
            return bool(regs[0])
        return bool(int(regs[0]))
    words = [int(r) & 0xFFFF for r in regs[: spec.count]]
    if len(words) != spec.count:
        raise ValueError(f"{spec.name}: expected {spec.count} registers, got {len(words)}")
    if spec.type == "string":
        text = b"".join(w.to_bytes(2, "little" if spec.byte_order == "low_first" else "big")
                        for w in words)
        return text.rstrip(b"\x00 ").decode("ascii", errors="replace")
    if spec.word_order in ("BADC", "DCBA"):
        words = _swap_bytes(words)
    order = _pymodbus_order(spec.word_order)
    if spec.type == "float32":
        raw_f = float(ModbusTcpClient.convert_from_registers(words, _DT.FLOAT32, word_order=order))
        return raw_f * spec.scale
    if spec.signed and spec.signedness == "sign_magnitude":
        u = int(ModbusTcpClient.convert_from_registers(
            words, _DT.UINT16 if spec.type == "int16" else _DT.UINT32, word_order=order))
        top = 1 << (_BITS[spec.type] - 1)
        raw = -(u & (top - 1)) if u & top else u
    else:
        raw = int(ModbusTcpClient.convert_from_registers(words, _PYMODBUS_TYPE[spec.type],
                                                         word_order=order))
    return raw * spec.scale if spec.scale != 1.0 else raw


def encode(spec: ValueSpec, value: float | int | str | bool) -> list[int]:
    """The registers of ``value`` (in the value's unit). ValueError when it does not fit."""
    if spec.type == "bool" or spec.table in BIT_TABLES:
        return [1 if value else 0]
    if spec.type == "string":
        data = str(value).encode("ascii", errors="replace")[: 2 * spec.length]
        data = data.ljust(2 * spec.length, b"\x00")
        little = spec.byte_order == "low_first"
        return [int.from_bytes(data[i: i + 2], "little" if little else "big") for i in range(0, len(data), 2)]
    order = _pymodbus_order(spec.word_order)
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{spec.name}: {value!r} is not a finite number")
    if spec.type == "float32":
        words = ModbusTcpClient.convert_to_registers(v / spec.scale, _DT.FLOAT32, word_order=order)
    else:
        raw = round(v / spec.scale)
        lo, hi = spec.raw_range()
        if not lo <= raw <= hi:
            raise ValueError(f"{spec.name}: {value!r} {spec.unit} is raw {raw}, outside {spec.type} "
                             f"[{lo}, {hi}] (scale {spec.scale:g})")
        if spec.signed and spec.signedness == "sign_magnitude":
            bits = _BITS[spec.type]
            u = (abs(raw) | (1 << (bits - 1))) if raw < 0 else raw
            words = ModbusTcpClient.convert_to_registers(
                u, _DT.UINT16 if bits == 16 else _DT.UINT32, word_order=order)
        else:
            words = ModbusTcpClient.convert_to_registers(raw, _PYMODBUS_TYPE[spec.type],
                                                         word_order=order)
    words = [int(w) for w in words]
    if spec.word_order in ("BADC", "DCBA"):
        words = _swap_bytes(words)
    return words
