"""Modbus register profiles: a robot's register map as data (strict TOML, file:line errors).

Why one module of ~600 lines: one file format. Its data classes and the strict loader with its
load-time checks (overlaps, request sizes, blocks, units) describe the same profile; the value
codec is codec.py.

A profile names every value it uses (``[values.NAME]``: table, address, type, word order,
signedness, scale, unit) and then says what the values mean: the actual flange pose and its
rotation convention (``[pose]``), the joints (``[joints]``), the status flags and codes
(``[status]``, ``[codes.*]``), the move protocol (``[move]``: the target block written with one
FC16, then a trigger), the heartbeat (``[heartbeat]``) and the identity registers
(``[identity]``). docs/modbus.md documents every key; ``drivers/modbus/profiles/*.toml`` are the
shipped profiles.

Refused when loaded, with the file, line and key: unknown keys, types, tables, word orders or
units; overlapping values in one table; a value named by a group that is not declared; a
group that must be read (pose, joints, status) or written (the target block) in one request but
does not fit one (125 registers / 2000 bits per read, 123 registers per write, one table,
contiguous for a write); a writable value in a read-only table.

The resolution of the pose (``pose_resolution_mm``, ``angle_resolution_rad``) comes from the
values' scales; :meth:`Profile.calibration_refusal` says why a profile is too coarse for
calibration (and what to use instead), though it stays usable for reading.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from robcal.drivers.modbus.codec import (
    BIT_TABLES,
    BYTE_ORDERS,
    SIGNEDNESS,
    TABLES,
    TYPES,
    WORD_ORDERS,
    ValueSpec,
)
from robcal.errors import ConfigError
from robcal.tomlcheck import Reader, parse_toml, read_text

#: unit → (kind, factor to robcal's internal unit: mm, rad, mm/s, s)
UNITS: dict[str, tuple[str, float]] = {
    "mm": ("length", 1.0), "m": ("length", 1000.0), "um": ("length", 1e-3),
    "deg": ("angle", math.pi / 180.0), "rad": ("angle", 1.0), "mrad": ("angle", 1e-3),
    "urad": ("angle", 1e-6),
    "mm/s": ("speed", 1.0), "m/s": ("speed", 1000.0), "%": ("percent", 1.0),
    "s": ("time", 1.0), "ms": ("time", 1e-3),
    "": ("none", 1.0), "code": ("none", 1.0), "count": ("none", 1.0), "text": ("none", 1.0),
    "bool": ("none", 1.0),
}

#: rotation conventions of a pose block → (value count, robcal.drivers.robot native_rotation name)
ROTATIONS: dict[str, tuple[int, str]] = {
    "abc": (3, "kuka_abc_deg"),      # R = Rz(A)·Ry(B)·Rx(C), values A, B, C (KUKA, igus/CPR)
    "rpy": (3, "rpy_xyz_deg"),       # R = Rz(yaw)·Ry(pitch)·Rx(roll), values roll, pitch, yaw
    "wpr": (3, "fanuc_wpr_deg"),     # R = Rz(R)·Ry(P)·Rx(W), values W, P, R (FANUC)
    "rotvec": (3, "ur_rotvec"),      # rotation vector rx, ry, rz (UR)
    "quat_wxyz": (4, "quat_wxyz"),   # unit quaternion w, x, y, z (unitless values)
}

MAX_READ_REGISTERS = 125  # Modbus application protocol: FC3/FC4
MAX_READ_BITS = 2000  # FC1/FC2
MAX_WRITE_REGISTERS = 123  # FC16

#: Readings coarser than this (quantisation σ of the reflector, mm, at CAL_LEVER_MM from the
#: flange) are refused for calibration: they would dominate a tracker's few µm.
CAL_MAX_SIGMA_MM = 0.02
CAL_LEVER_MM = 200.0

_TABLE_NAMES = {"coil": "coils", "discrete_input": "discrete inputs", "holding": "holding registers",
                "input": "input registers"}


@dataclass(frozen=True)
class MoveSpec:
    """The move protocol: ``target`` values (one FC16 block), then the trigger.

    ``trigger = "coil"``: a rising edge (write 0, then 1) on the coil ``trigger_value``;
    ``trigger = "register"``: write a new sequence number into ``trigger_value``; the robot
    echoes it in ``ack`` when it takes the command and in ``done`` when it has finished, so a
    reply to an older command is never taken for this one. ``command`` / ``command_linear``:
    a move-type register written with the block. ``speed``: written with the block when it is
    part of it, else before it (FC6/FC16). ``stop`` / ``stop_value``: the stop command.
    ``result_success`` / ``result_rejected`` / ``result_stopped``: the result codes of a move
    that reached its target / was refused / was stopped before it;
    ``error_unreachable``: the error code the controller reports for a target it cannot reach,
    ``error_unknown_command``: for a command it does not know (the mock uses both).
    ``max_speed_mm_s``: 100 % for a speed given in percent.
    """

    target: tuple[str, ...]
    rotation: str
    trigger: str
    trigger_value: str
    ack: str | None = None
    done: str | None = None
    command: str | None = None
    command_linear: int = 1
    speed: str | None = None
    max_speed_mm_s: float = 1000.0
    stop: str | None = None
    stop_value: int = 1
    result_success: int | None = None
    result_rejected: int | None = None
    result_stopped: int | None = None
    error_unreachable: int | None = None
    error_unknown_command: int | None = None
    block: tuple[str, ...] = ()  # target (+ command, speed when adjacent): one FC16


@dataclass(frozen=True)
class StatusSpec:
    busy: str | None = None
    in_position: str | None = None
    error: str | None = None
    result: str | None = None
    error_text: str | None = None
    mode: str | None = None
    enabled: str | None = None


@dataclass(frozen=True)
class HeartbeatSpec:
    """robcal writes an incrementing counter into ``value`` every ``period_s``; the robot side
    stops a move when it stands still for ``timeout_s`` and reports ``error_code``."""

    value: str
    period_s: float
    timeout_s: float
    error_code: int | None = None


@dataclass(frozen=True)
class Profile:
    name: str
    title: str
    source: str
    file: str
    read_only: bool
    port: int
    device_id: int
    values: dict[str, ValueSpec]
    pose: tuple[str, ...]
    pose_rotation: str
    joints: tuple[str, ...]
    status: StatusSpec
    move: MoveSpec | None
    heartbeat: HeartbeatSpec | None
    identity: tuple[str, ...]
    expect: dict[str, float]
    error_codes: dict[int, str]
    result_codes: dict[int, str]
    use_instead: str
    max_read_registers: int = MAX_READ_REGISTERS
    max_read_bits: int = MAX_READ_BITS
    max_write_registers: int = MAX_WRITE_REGISTERS
    merge_gap: int = 0
    notes: tuple[str, ...] = field(default=())

    # ---- units and resolution ----------------------------------------------------------------
    def factor(self, name: str) -> float:
        """Multiply a decoded value by this to get robcal's unit (mm, rad, mm/s, s)."""
        return UNITS[self.values[name].unit][1]

    @property
    def pose_resolution_mm(self) -> float:
        """The coarsest step of the pose's x, y, z (mm)."""
        return max(self.values[n].quantum(3000.0) * self.factor(n) for n in self.pose[:3])

    @property
    def angle_resolution_rad(self) -> float:
        """The coarsest step of the pose's rotation values (rad; a quaternion's step is taken as
        twice the component step, the angle it turns by)."""
        rot = self.pose[3:]
        if self.pose_rotation == "quat_wxyz":
            return max(2.0 * self.values[n].quantum(1.0) for n in rot)
        return max(self.values[n].quantum(math.pi) * self.factor(n) for n in rot)

    @property
    def joint_resolution_rad(self) -> float:
        if not self.joints:
            return 0.0
        return max(self.values[n].quantum(math.pi) * self.factor(n) for n in self.joints)

    def quantisation_sigma_mm(self, lever_mm: float = CAL_LEVER_MM) -> float:
        """σ per axis (mm) that rounding the pose to its steps adds to a point ``lever_mm`` from
        the flange: q/√12 for the position, (2/3)^½ · lever · q_angle/√12 for the rotation."""
        qp, qa = self.pose_resolution_mm, self.angle_resolution_rad
        return math.sqrt(qp**2 / 12.0 + (2.0 / 3.0) * (lever_mm * qa) ** 2 / 12.0)

    def calibration_refusal(self) -> str:
        """Why this profile's readings are unfit for calibration ("" when they are fit)."""
        s = self.quantisation_sigma_mm()
        if s <= CAL_MAX_SIGMA_MM:
            return ""
        return (f"Modbus profile {self.name!r}: the pose resolution ({self.pose_resolution_mm:g} mm, "
                f"{self.angle_resolution_rad * 1000:g} mrad) is too coarse for calibration (it adds "
                f"σ {s * 1000:.0f} µm at {CAL_LEVER_MM:g} mm from the flange, more than "
                f"{CAL_MAX_SIGMA_MM * 1000:.0f} µm); it is usable for reading "
                f"(robcal robot read). Use instead: {self.use_instead or 'a finer register map'}")

    def table_name(self, table: str) -> str:
        return _TABLE_NAMES[table]

    def describe(self, name: str) -> str:
        """``'x' (input register 130, profile igus-rebel)`` for messages."""
        v = self.values[name]
        kind = _TABLE_NAMES[v.table][:-1]
        span = f"{v.address}" if v.count == 1 else f"{v.address}-{v.end - 1}"
        return f"{name!r} ({kind} {span}, profile {self.name})"


# ---- loading -----------------------------------------------------------------------------------
def shipped_profiles() -> list[str]:
    """Names of the profiles shipped with robcal."""
    root = resources.files("robcal.drivers.modbus") / "profiles"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def profile_path(name_or_path: str) -> tuple[str, str]:
    """(the file's text, its display name) for a shipped profile name or a file path."""
    p = Path(name_or_path)
    if name_or_path.endswith(".toml") or p.exists():
        return read_text(p, "the Modbus profile"), str(p)
    res = resources.files("robcal.drivers.modbus") / "profiles" / f"{name_or_path}.toml"
    if not res.is_file():
        raise ConfigError(f"unknown Modbus profile {name_or_path!r}: not a file, and not one of the "
                          f"shipped profiles ({', '.join(shipped_profiles())})")
    return res.read_text(encoding="utf-8"), f"profiles/{name_or_path}.toml"


def load_profile(name_or_path: str) -> Profile:
    """A shipped profile by name (``robcal-mailbox``) or a profile file by path."""
    text, file = profile_path(name_or_path)
    return parse_profile(text, file=file)


def parse_profile(text: str, *, file: str = "<profile>") -> Profile:
    data = parse_toml(text, file)
    top = Reader(data, "", file, text)
    pr = top.sub("profile", required=True)
    assert pr is not None
    name = pr.string("name", "")
    if not name:
        raise pr.error("name", "missing (the profile's name)")
    access = pr.choice("access", "read-write", ("read-write", "read-only"))
    read_only = access == "read-only"
    port = pr.integer("port", 502, min=1)
    device_id = pr.integer("device_id", 1, min=0)
    if port > 65535:
        raise pr.error("port", f"expected 1..65535, got {port}")
    if device_id > 255:
        raise pr.error("device_id", f"expected 0..255, got {device_id}")
    title = pr.string("title", name)
    source = pr.string("source", "")
    use_instead = pr.string("use_instead", "")
    max_regs = pr.integer("max_read_registers", MAX_READ_REGISTERS, min=1)
    max_bits = pr.integer("max_read_bits", MAX_READ_BITS, min=1)
    max_write = pr.integer("max_write_registers", MAX_WRITE_REGISTERS, min=1)
    for key, v, cap in (("max_read_registers", max_regs, MAX_READ_REGISTERS),
                        ("max_read_bits", max_bits, MAX_READ_BITS),
                        ("max_write_registers", max_write, MAX_WRITE_REGISTERS)):
        if v > cap:
            raise pr.error(key, f"expected at most {cap} (the Modbus limit), got {v}")
    merge_gap = pr.integer("merge_gap", 0, min=0)
    notes_raw = pr.raw("notes", [])
    if not isinstance(notes_raw, list) or not all(isinstance(n, str) for n in notes_raw):
        raise pr.error("notes", "expected a list of strings")
    pr.done()

    defaults = top.sub("defaults") or Reader({}, "[defaults]", file, text)
    d_table = defaults.choice("table", "holding", TABLES)
    d_order = defaults.choice("word_order", "ABCD", WORD_ORDERS)
    d_sign = defaults.choice("signedness", "twos_complement", SIGNEDNESS)
    d_type = defaults.choice("type", "int16", TYPES)
    defaults.done()

    vt = top.sub("values", required=True)
    assert vt is not None
    values: dict[str, ValueSpec] = {}
    for vname in list(vt.table):
        r = vt.sub(vname)
        assert r is not None
        table = r.choice("table", d_table, TABLES)
        if not r.has("address"):
            raise r.error("address", "missing (the value's first address, from 0)")
        address = r.integer("address", 0, min=0)
        if address > 65535:
            raise r.error("address", f"expected 0..65535, got {address}")
        vtype = r.choice("type", "bool" if table in BIT_TABLES else d_type, TYPES)
        if table in BIT_TABLES and vtype != "bool":
            raise r.error("type", f"a {table} holds one bit: expected 'bool', got {vtype!r}")
        if table not in BIT_TABLES and vtype == "bool":
            raise r.error("type", "'bool' is for coils and discrete inputs; a register flag is "
                                  "'uint16' (0 or 1)")
        order = r.choice("word_order", d_order, WORD_ORDERS)
        sign = r.choice("signedness", d_sign, SIGNEDNESS)
        if sign == "sign_magnitude" and vtype not in ("int16", "int32"):
            raise r.error("signedness", f"sign-magnitude applies to int16/int32, not {vtype}")
        scale = r.number("scale", 1.0)
        if scale == 0.0:
            raise r.error("scale", "expected a non-zero number")
        unit = r.string("unit", "")
        if unit not in UNITS:
            raise r.error("unit", f"unknown unit {unit!r} (known: {', '.join(repr(u) for u in UNITS)})")
        length = r.integer("length", 1, min=1) if vtype == "string" else 1
        if vtype != "string" and r.has("length"):
            raise r.error("length", "only a 'string' value has a length (in registers)")
        if vtype != "string" and r.has("byte_order"):
            raise r.error("byte_order", "only a 'string' value has a byte order (word_order is for "
                                        "32-bit values)")
        byte_order = (r.choice("byte_order", "high_first", BYTE_ORDERS) if vtype == "string"
                      else "high_first")
        writable = r.boolean("writable", False)
        if writable and table in ("input", "discrete_input"):
            raise r.error("writable", f"{_TABLE_NAMES[table]} are read-only in Modbus")
        r.done()
        values[vname] = ValueSpec(vname, table, address, vtype, order, sign, scale, unit, length,
                                  writable, byte_order)
    _check_overlaps(vt, values)
    for v in values.values():
        limit = max_bits if v.table in BIT_TABLES else max_regs
        if v.count > limit:
            r = vt.sub(v.name)
            assert r is not None
            raise r.error("length", f"{v.count} registers do not fit one read request (at most {limit})")

    def names(rd: Reader, key: str, *, n: int | None = None, required: bool = False) -> tuple[str, ...]:
        v = rd.raw(key, None)
        if v is None:
            if required:
                raise rd.error(key, "missing (a list of value names)")
            return ()
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise rd.error(key, f"expected a list of value names, got {v!r}")
        if n is not None and len(v) != n:
            raise rd.error(key, f"expected {n} value names, got {len(v)}")
        for x in v:
            if x not in values:
                raise rd.error(key, f"value {x!r} is not declared in [values]")
        return tuple(v)

    def one(rd: Reader, key: str, *, required: bool = False) -> str | None:
        if not rd.has(key):
            if required:
                raise rd.error(key, "missing (a value name)")
            rd.raw(key)
            return None
        v = rd.string(key, "")
        if v not in values:
            raise rd.error(key, f"value {v!r} is not declared in [values]")
        return v

    ps = top.sub("pose", required=True)
    assert ps is not None
    rot = ps.choice("rotation", "abc", tuple(ROTATIONS))
    pose = names(ps, "values", n=3 + ROTATIONS[rot][0], required=True)
    ps.done()
    _check_units(ps, "values", pose, values, rot)
    _check_block(ps, "values", pose, values, max_regs, max_bits, "read")

    js = top.sub("joints")
    joints: tuple[str, ...] = ()
    if js is not None:
        joints = names(js, "values", required=True)
        js.done()
        for j in joints:
            if UNITS[values[j].unit][0] != "angle":
                raise js.error("values", f"joint {j!r} has unit {values[j].unit!r}; expected an angle "
                                         "unit (deg, rad, mrad, urad)")
        _check_block(js, "values", joints, values, max_regs, max_bits, "read")

    st = top.sub("status") or Reader({}, "[status]", file, text)
    status = StatusSpec(busy=one(st, "busy"), in_position=one(st, "in_position"),
                        error=one(st, "error"), result=one(st, "result"),
                        error_text=one(st, "error_text"), mode=one(st, "mode"),
                        enabled=one(st, "enabled"))
    st.done()

    move = None
    mv = top.sub("move")
    if mv is not None:
        if read_only:
            raise mv.error(None, "a read-only profile ([profile].access) has no [move] table")
        target = names(mv, "target", n=len(pose), required=True)
        mrot = mv.choice("rotation", rot, tuple(ROTATIONS))
        if ROTATIONS[mrot][0] != ROTATIONS[rot][0]:
            raise mv.error("rotation", f"{mrot!r} needs {ROTATIONS[mrot][0]} values, the target has "
                                       f"{len(target) - 3}")
        _check_units(mv, "target", target, values, mrot)
        trigger = mv.choice("trigger", "", ("coil", "register"))
        if not trigger:
            raise mv.error("trigger", "missing: expected 'coil' (rising edge) or 'register' (a new "
                                      "sequence number)")
        trig = one(mv, "trigger_value", required=True)
        assert trig is not None
        move = MoveSpec(
            target=target, rotation=mrot, trigger=trigger, trigger_value=trig,
            ack=one(mv, "ack"), done=one(mv, "done"), command=one(mv, "command"),
            command_linear=mv.integer("command_linear", 1, min=0),
            speed=one(mv, "speed"), max_speed_mm_s=mv.number("max_speed_mm_s", 1000.0, min=0.0,
                                                             min_open=True),
            stop=one(mv, "stop"), stop_value=mv.integer("stop_value", 1, min=0),
            result_success=mv.integer("result_success", 1, min=0) if mv.has("result_success") else None,
            result_rejected=(mv.integer("result_rejected", 0, min=0) if mv.has("result_rejected")
                             else None),
            result_stopped=mv.integer("result_stopped", 0, min=0) if mv.has("result_stopped") else None,
            error_unreachable=(mv.integer("error_unreachable", 0, min=0)
                               if mv.has("error_unreachable") else None),
            error_unknown_command=(mv.integer("error_unknown_command", 0, min=0)
                                   if mv.has("error_unknown_command") else None),
        )
        mv.done()
        tv = values[trig]
        if trigger == "coil" and tv.table != "coil":
            raise mv.error("trigger_value", f"a coil trigger needs a coil; {trig!r} is in the "
                                            f"{_TABLE_NAMES[tv.table]}")
        if trigger == "register" and tv.table != "holding":
            raise mv.error("trigger_value", f"a register trigger needs a holding register; {trig!r} "
                                            f"is in the {_TABLE_NAMES[tv.table]}")
        if trigger == "register" and move.done is None:
            raise mv.error("done", "a register trigger needs 'done' (the register where the robot "
                                   "echoes the finished sequence number)")
        if trigger == "coil" and status.busy is None and status.in_position is None:
            raise mv.error("trigger", "a coil trigger needs [status].busy or [status].in_position "
                                      "to know when the move has finished")
        block = list(target)
        for extra in (move.command, move.speed):
            if extra is not None and _adjacent(values, block, extra):
                block.append(extra)
        _check_block(mv, "target", tuple(block), values, max_write, max_write, "write")
        move = dataclasses.replace(move, block=tuple(sorted(block, key=lambda n: values[n].address)))
        for key in ("trigger_value", "stop", "command", "speed"):
            n = getattr(move, key)
            if n is not None:
                _check_writable(mv, key, n, values)
        for n in target:
            _check_writable(mv, "target", n, values)
        if move.speed is not None and UNITS[values[move.speed].unit][0] not in ("speed", "percent"):
            raise mv.error("speed", f"{move.speed!r} has unit {values[move.speed].unit!r}; expected "
                                    "mm/s, m/s or %")

    heartbeat = None
    hb = top.sub("heartbeat")
    if hb is not None:
        hv = one(hb, "value", required=True)
        assert hv is not None
        heartbeat = HeartbeatSpec(hv, hb.number("period_s", 0.5, min=0.0, min_open=True),
                                  hb.number("timeout_s", 2.0, min=0.0, min_open=True),
                                  hb.integer("error_code", 0, min=0) if hb.has("error_code") else None)
        hb.done()
        _check_writable(hb, "value", hv, values)
        if heartbeat.timeout_s <= heartbeat.period_s:
            raise hb.error("timeout_s", f"expected more than period_s ({heartbeat.period_s:g})")

    ident = top.sub("identity") or Reader({}, "[identity]", file, text)
    identity = names(ident, "values")
    ex = ident.raw("expect", {})
    if not isinstance(ex, dict):
        raise ident.error("expect", "expected a table {value = number}")
    expect: dict[str, float] = {}
    for k, v in ex.items():
        if k not in values:
            raise ident.error("expect", f"value {k!r} is not declared in [values]")
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ident.error("expect", f"{k}: expected a number, got {v!r}")
        expect[k] = float(v)
    ident.done()

    codes = top.sub("codes") or Reader({}, "[codes]", file, text)
    error_codes = _codes(codes, "error")
    result_codes = _codes(codes, "result")
    codes.done()
    top.done()

    return Profile(name=name, title=title, source=source, file=file, read_only=read_only, port=port,
                   device_id=device_id, values=values, pose=pose, pose_rotation=rot, joints=joints,
                   status=status, move=move, heartbeat=heartbeat, identity=identity, expect=expect,
                   error_codes=error_codes, result_codes=result_codes, use_instead=use_instead,
                   max_read_registers=max_regs, max_read_bits=max_bits, max_write_registers=max_write,
                   merge_gap=merge_gap, notes=tuple(notes_raw))


def _codes(codes: Reader, key: str) -> dict[int, str]:
    t = codes.sub(key)
    if t is None:
        return {}
    out: dict[int, str] = {}
    for k in list(t.table):
        if not k.isdigit():
            raise t.error(k, "expected a code number as the key (e.g. \"22\" = \"text\")")
        out[int(k)] = t.string(k, "")
    t.done()
    return out


def _check_overlaps(vt: Reader, values: dict[str, ValueSpec]) -> None:
    by_table: dict[str, list[ValueSpec]] = {}
    for v in values.values():
        by_table.setdefault(v.table, []).append(v)
    for table, vs in by_table.items():
        vs.sort(key=lambda v: (v.address, v.end))
        for a, b in itertools.pairwise(vs):
            if b.address < a.end:
                r = vt.sub(b.name)
                assert r is not None
                raise r.error("address", f"{b.name!r} ({_TABLE_NAMES[table]} {b.address}-{b.end - 1}) "
                                         f"overlaps {a.name!r} ({a.address}-{a.end - 1})")


def _check_units(rd: Reader, key: str, names: tuple[str, ...], values: dict[str, ValueSpec],
                 rotation: str) -> None:
    for n in names[:3]:
        if UNITS[values[n].unit][0] != "length":
            raise rd.error(key, f"{n!r} has unit {values[n].unit!r}; a position needs mm, m or um")
    want = "none" if rotation == "quat_wxyz" else "angle"
    for n in names[3:]:
        if UNITS[values[n].unit][0] != want:
            what = "no unit (a quaternion component)" if want == "none" else "an angle unit"
            raise rd.error(key, f"{n!r} has unit {values[n].unit!r}; the {rotation!r} rotation needs "
                                f"{what}")


def _check_block(rd: Reader, key: str, names: tuple[str, ...], values: dict[str, ValueSpec],
                 max_regs: int, max_bits: int, what: str) -> None:
    """The values must be one request: one table, within the size limit; a write also contiguous."""
    tables = {values[n].table for n in names}
    if len(tables) > 1:
        raise rd.error(key, f"{', '.join(names)} span several tables ({', '.join(sorted(tables))}); "
                            f"they must be {'read' if what == 'read' else 'written'} in one request")
    table = tables.pop()
    lo = min(values[n].address for n in names)
    hi = max(values[n].end for n in names)
    limit = max_bits if table in BIT_TABLES else max_regs
    unit = "bits" if table in BIT_TABLES else "registers"
    if hi - lo > limit:
        raise rd.error(key, f"{', '.join(names)} span {hi - lo} {unit} ({lo}-{hi - 1}); one "
                            f"{what} request holds at most {limit}")
    if what == "write":
        if table != "holding":
            raise rd.error(key, f"the target block must be holding registers, not {_TABLE_NAMES[table]}")
        covered = sum(values[n].count for n in names)
        if covered != hi - lo:
            raise rd.error(key, f"{', '.join(names)} leave gaps in {lo}-{hi - 1}; one FC16 write needs "
                                "a contiguous block")


def _adjacent(values: dict[str, ValueSpec], block: list[str], extra: str) -> bool:
    """Whether ``extra`` extends the block's contiguous range in the same table."""
    e = values[extra]
    table = values[block[0]].table
    lo = min(values[n].address for n in block)
    hi = max(values[n].end for n in block)
    return e.table == table and (e.address == hi or e.end == lo)


def _check_writable(rd: Reader, key: str, name: str, values: dict[str, ValueSpec]) -> None:
    v = values[name]
    if v.table in ("input", "discrete_input"):
        raise rd.error(key, f"{name!r} is in the {_TABLE_NAMES[v.table]}, which cannot be written")


def read_plan(profile: Profile, groups: list[tuple[str, ...]] | list[list[str]]
              ) -> list[tuple[str, int, int, list[str]]]:
    """Requests that read every value of ``groups``: (table, address, count, value names) each.

    A group's values of one table stay in one request (the pose, the joints: never torn);
    groups of one table are merged into one request while it stays within the size limit and
    the gap between them is at most ``merge_gap`` addresses.
    """
    units: dict[str, list[tuple[int, int, list[str]]]] = {}
    seen: set[str] = set()
    for group in groups:
        by_table: dict[str, list[str]] = {}
        for n in group:
            if n not in seen:
                seen.add(n)
                by_table.setdefault(profile.values[n].table, []).append(n)
        for table, names in by_table.items():
            lo = min(profile.values[n].address for n in names)
            hi = max(profile.values[n].end for n in names)
            units.setdefault(table, []).append((lo, hi, names))
    out: list[tuple[str, int, int, list[str]]] = []
    for table in TABLES:
        limit = profile.max_read_bits if table in BIT_TABLES else profile.max_read_registers
        cur: tuple[int, int, list[str]] | None = None
        for lo, hi, names in sorted(units.get(table, [])):
            if cur is not None and lo - cur[1] <= profile.merge_gap and max(hi, cur[1]) - cur[0] <= limit:
                cur = (cur[0], max(hi, cur[1]), cur[2] + names)
                continue
            if cur is not None:
                out.append((table, cur[0], cur[1] - cur[0], cur[2]))
            cur = (lo, hi, list(names))
        if cur is not None:
            out.append((table, cur[0], cur[1] - cur[0], cur[2]))
    return out
