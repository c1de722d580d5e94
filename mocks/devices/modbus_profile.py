"""The Modbus mock's side of a register profile: the TOML read leniently, and its own codec.

The mock reads the same profile file as the driver but **not** through the driver's loader or
value codec (``robcal.drivers.modbus.profile`` / ``.codec``): it reads the TOML itself (the
driver's loader is the strict one) and packs registers with ``struct``, so a codec bug is never
shared by both sides; both are checked against the same golden registers (tests/golden/modbus).
This second codec is deliberate.
"""

from __future__ import annotations

import importlib.util
import math
import struct
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import (
    kuka_abc_deg_to_matrix,
    matrix_to_kuka_abc_deg,
    matrix_to_quat_wxyz,
    matrix_to_rotvec,
    quat_wxyz_to_matrix,
    rotvec_to_matrix,
)

#: the profile's units, as factors to mm, rad and mm/s
LENGTH = {"mm": 1.0, "m": 1000.0, "um": 1e-3}
ANGLE = {"deg": math.pi / 180.0, "rad": 1.0, "mrad": 1e-3, "urad": 1e-6}
SPEED = {"mm/s": 1.0, "m/s": 1000.0}


@dataclass(frozen=True)
class MockValue:
    """One value of the profile as the mock reads it (no checks: the driver's loader checks)."""

    name: str
    table: str
    address: int
    type: str
    order: str
    sign: str
    scale: float
    unit: str
    length: int
    writable: bool
    byte_order: str = "high_first"  # a string's two characters per register: or "low_first"

    @property
    def count(self) -> int:
        if self.type == "string":
            return self.length
        return 2 if self.type in ("int32", "uint32", "float32") else 1

    @property
    def bits(self) -> bool:
        return self.table in ("coil", "discrete_input")


# ---- the mock's own codec (struct) ------------------------------------------------------------
_STRUCT = {"int16": ">h", "uint16": ">H", "int32": ">i", "uint32": ">I", "float32": ">f"}


def pack(v: MockValue, x: float | int | str) -> list[int]:
    """Registers of ``x`` (in the value's unit): round to the step, big-endian bytes, then the
    profile's word/byte order. Values out of range saturate (a controller clamps)."""
    if v.type == "string":
        data = str(x).encode("ascii", "replace")[: 2 * v.length].ljust(2 * v.length, b"\0")
        hi, lo = (1, 0) if v.byte_order == "low_first" else (0, 1)
        return [data[i + hi] << 8 | data[i + lo] for i in range(0, len(data), 2)]
    if v.type == "float32":
        raw = struct.pack(">f", float(x) / v.scale)
    else:
        n = round(float(x) / v.scale)
        bits = 16 if v.type.endswith("16") else 32
        if v.type.startswith("u"):
            n = min(max(n, 0), (1 << bits) - 1)
            raw = struct.pack(_STRUCT[v.type], n)
        elif v.sign == "sign_magnitude":
            m = min(abs(n), (1 << (bits - 1)) - 1)
            raw = struct.pack(">H" if bits == 16 else ">I", m | ((1 << (bits - 1)) if n < 0 else 0))
        else:
            n = min(max(n, -(1 << (bits - 1))), (1 << (bits - 1)) - 1)
            raw = struct.pack(_STRUCT[v.type], n)
    return _order(raw, v.order)


def unpack(v: MockValue, regs: list[int]) -> float | int | str:
    if v.type == "string":
        fmt = "<H" if v.byte_order == "low_first" else ">H"
        return b"".join(struct.pack(fmt, r) for r in regs).rstrip(b"\0 ").decode("ascii", "replace")
    raw = _unorder(regs, v.order)
    if v.type == "float32":
        return struct.unpack(">f", raw)[0] * v.scale
    if v.sign == "sign_magnitude" and not v.type.startswith("u"):
        (u,) = struct.unpack(">H" if len(raw) == 2 else ">I", raw)
        top = 1 << (8 * len(raw) - 1)
        n = -(u & (top - 1)) if u & top else u
    else:
        (n,) = struct.unpack(_STRUCT[v.type], raw)
    return n * v.scale


def _order(raw: bytes, order: str) -> list[int]:
    if len(raw) == 4:
        a, b, c, d = raw
        raw = bytes({"ABCD": (a, b, c, d), "CDAB": (c, d, a, b), "BADC": (b, a, d, c),
                     "DCBA": (d, c, b, a)}[order])
    elif order in ("BADC", "DCBA"):
        raw = raw[::-1]
    return [raw[i] << 8 | raw[i + 1] for i in range(0, len(raw), 2)]


def _unorder(regs: list[int], order: str) -> bytes:
    raw = b"".join(struct.pack(">H", r & 0xFFFF) for r in regs)
    if len(raw) == 4:
        p, q, r, s = raw
        # each order is its own inverse except CDAB/DCBA pairs, which are too
        return bytes({"ABCD": (p, q, r, s), "CDAB": (r, s, p, q), "BADC": (q, p, s, r),
                      "DCBA": (s, r, q, p)}[order])
    return raw[::-1] if order in ("BADC", "DCBA") else raw


# ---- the profile, read leniently ---------------------------------------------------------------
def profile_text(name_or_path: str) -> tuple[str, str]:
    """The TOML text of a shipped profile (by name) or a profile file, and its name for messages."""
    p = Path(name_or_path)
    if name_or_path.endswith(".toml") or p.exists():
        return p.read_text(encoding="utf-8"), str(p)
    # the shipped profiles are package data next to the driver: located, never imported
    spec = importlib.util.find_spec("robcal.drivers.modbus")
    folders = list(spec.submodule_search_locations or []) if spec is not None else []
    for folder in folders:
        f = Path(folder) / "profiles" / f"{name_or_path}.toml"
        if f.is_file():
            return f.read_text(encoding="utf-8"), name_or_path
    raise ConfigError(f"modbus mock: unknown profile {name_or_path!r}")


class MockProfile:
    """What the mock needs from a profile (the driver's loader does the strict validation)."""

    def __init__(self, text: str, name: str) -> None:
        d = tomllib.loads(text)
        self.name = str(d.get("profile", {}).get("name", name))
        df = d.get("defaults", {})
        self.values: dict[str, MockValue] = {}
        for n, t in d.get("values", {}).items():
            table = t.get("table", df.get("table", "holding"))
            bits = table in ("coil", "discrete_input")
            self.values[n] = MockValue(n, table, int(t["address"]),
                                  "bool" if bits else t.get("type", df.get("type", "int16")),
                                  t.get("word_order", df.get("word_order", "ABCD")),
                                  t.get("signedness", df.get("signedness", "twos_complement")),
                                  float(t.get("scale", 1.0)), t.get("unit", ""), int(t.get("length", 1)),
                                  bool(t.get("writable", False)), t.get("byte_order", "high_first"))
        self.pose = list(d["pose"]["values"])
        self.rotation = d["pose"].get("rotation", "abc")
        self.joints = list(d.get("joints", {}).get("values", []))
        self.status = dict(d.get("status", {}))
        self.move = dict(d.get("move", {}))
        self.heartbeat = dict(d.get("heartbeat", {}))
        ident = d.get("identity", {})
        self.identity = list(ident.get("values", []))
        self.expect = dict(ident.get("expect", {}))

    def get(self, role: str) -> MockValue | None:
        n = self.status.get(role) if role in self.status else self.move.get(role)
        return self.values.get(n) if isinstance(n, str) else None


def rotation_to_values(rotation: str, r: np.ndarray) -> list[float]:
    """The rotation matrix in the profile's convention, radians (quaternion: components)."""
    if rotation in ("abc", "rpy", "wpr"):
        a, b, c = (math.radians(x) for x in matrix_to_kuka_abc_deg(r))  # C = 0 at B = ±90°
        return [a, b, c] if rotation == "abc" else [c, b, a]  # A, B, C / roll, pitch, yaw
    if rotation == "rotvec":
        return [float(x) for x in matrix_to_rotvec(r)]
    return [float(x) for x in matrix_to_quat_wxyz(r)]


def rotation_from_values(rotation: str, v: list[float]) -> np.ndarray:
    if rotation == "abc":
        return kuka_abc_deg_to_matrix(*(math.degrees(x) for x in v))
    if rotation in ("rpy", "wpr"):
        return kuka_abc_deg_to_matrix(math.degrees(v[2]), math.degrees(v[1]), math.degrees(v[0]))
    if rotation == "rotvec":
        return rotvec_to_matrix(v)
    q = np.asarray(v, dtype=np.float64)
    return quat_wxyz_to_matrix(q / np.linalg.norm(q))  # registers round: normalise, as scipy did
