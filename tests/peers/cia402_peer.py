"""CiA 402 servo drives on raw CAN frames, written from CiA 301 and CiA 402 alone.

What a drive vendor's firmware engineer would write from the two documents: python-can frames
in and out (python-can's ``virtual`` bus), **no** ``canopen`` import, no EDS, no import of
robcal or of robcal's mocks. Its own object dictionary, SDO server, NMT slave, PDOs, clock.

CiA 301 (application layer), per node ``n``:

- **NMT** (COB-ID 0x000, ``[cs, node]``, node 0 = all): 0x01 start, 0x02 stop, 0x80 enter
  pre-operational, 0x81 reset node (the whole dictionary back to its defaults, the drive back to
  Not ready to switch on), 0x82 reset communication (0x1000-0x1FFF back to defaults). After a
  reset (and at power-on) the node sends its **boot-up** message (0x700 + n, ``00``) and is
  pre-operational. SDO in pre-operational and operational; PDO only in operational; in stopped
  only NMT and the heartbeat.
- **Heartbeat producer** 0x1017 (ms, 0 = off): 0x700 + n with the NMT state byte (0x04
  stopped, 0x05 operational, 0x7F pre-operational).
- **Heartbeat consumer** 0x1016 (sub 1: producer node id << 16 | time ms; the same node id in
  two entries is refused, 0x06040043): monitoring starts with the producer's first heartbeat; a
  heartbeat missing for the time is a heartbeat event: EMCY 0x8130 (error register bit 4), the
  communication error behaviour 0x1029:1 (0: operational → pre-operational, 1: no change, 2:
  stopped) and the drive's abort connection option code 0x6007 (CiA 402: 0 none, 1 Fault, 2
  disable voltage, 3 quick stop). Monitoring restarts with the next heartbeat.
  ``Cia402Peer(consumer=False)`` builds drives without 0x1016 (an SDO to it aborts 0x06020000).
- **SDO server** 0x600 + n → 0x580 + n: expedited and segmented download and upload (toggle
  bit checked, 0x05030000), aborts: 0x06020000 object does not exist, 0x06090011 sub-index
  does not exist, 0x06010001 write only, 0x06010002 read only, 0x06070012/13 length too high /
  low, 0x06090030 value range, 0x06040041 not mappable, 0x06040042 mapping too long, 0x08000022
  not in the present state (a PDO's parameters while it is valid), 0x05040001 unknown command
  (block transfer is not offered).
- **PDO**: RPDO1-4 (0x1400-0x1403 COB-ID / transmission type, 0x1600-0x1603 mapping) and TPDO1-4
  (0x1800-0x1803 COB-ID / type / inhibit time / event timer, 0x1A00-0x1A03 mapping) as CiA 301
  sets them: the mapping is changed with the PDO invalid (COB-ID bit 31) and sub 0 = 0, then the
  entries, then sub 0 = their number (checked: mappable, at most 64 bits); a valid PDO's CAN-ID
  is not changed (0x06090030). RPDO types 0-240 act on the next SYNC, 254/255 at once; TPDO types
  1-240 go every n-th SYNC, 0 on a SYNC after a change, 254/255 on a statusword change (inhibit
  time) and on the event timer. An RPDO shorter than its mapping is not processed (EMCY 0x8210).
- **SYNC** 0x080; **EMCY** 0x80 + n (code, error register 0x1001, five zero bytes; ``0000`` when
  a fault is reset).

CiA 402 (drive profile):

- controlword 0x6040 / statusword 0x6041 state machine: Not ready to switch on (a few ms after
  power-on or reset) → Switch on disabled; shutdown (x110) → Ready to switch on; switch on
  (0111) → Switched on; enable operation (1111) → Operation enabled (from Ready to switch on as
  transitions 3 + 4); disable operation (0111) → Switched on; disable voltage (xx0x) → Switch on
  disabled; quick stop (x01x) → Quick stop active, which stops on 0x6085 and goes to Switch on
  disabled (quick stop option code 0x605A = 2; 5-8 stay, and enable operation returns);
  a fault → Fault reaction active (the stop on 0x6085) → Fault; fault reset (bit 7 rising) →
  Switch on disabled (EMCY 0000). Statusword bits: 0-3, 4 voltage enabled, 5 quick stop (0 =
  active), 6 switch on disabled, 9 remote, 10 target reached, 11 internal limit active, 12
  set-point acknowledge, 13 following error.
- modes of operation 0x6060 / display 0x6061: profile position (1) only (0 = none; others abort
  0x06090030).
- profile position: a rising edge of bit 4 with bit 12 clear takes 0x607A (bit 6 relative) as
  the set-point and sets bit 12 until bit 4 falls; bit 5 (change set immediately) applies it at
  once, without it a set-point arriving during a move is queued until the move ends; a
  trapezoid from 0x6081 / 0x6083 / 0x6084 on the peer's own clock (``time_scale`` × wall time),
  landing on the count; bit 10 target reached when at rest within the position window 0x6067
  for 0x6068 ms, or at rest after halt; bit 8 halt stops on 0x6084 (halt option code 0x605D =
  1) and stays in Operation enabled, its release resumes the set-point; software position
  limits 0x607D clamp a set-point (bit 11 internal limit active); following error window /
  time 0x6065 / 0x6066 are stored (the driver does not write them) and never exceeded: the
  motion is ideal, position actual = position demand.

``log`` records what arrived and what it did, in order: ``("nmt", node, command, old, new)``,
``("controlword", node, cw, old_state, new_state)``, ``("halt", node)`` (bit 8 rising),
``("0x1016", node, value)``, ``("heartbeat_event", node, producer)``, ``("fault", node, code)``,
``("boot", node)``. ``self_test_s``: how long a drive stays Not ready to switch on after
power-on or reset (transition 1 is the drive's own). Faults the test arms: ``arm_fault(node,
code, at_fraction)`` (the drive faults when that share of its current move is done),
``fault(node, code)`` now, ``silence(node)`` (the drive loses its power: no frame in or out,
no motion; logged ``("silent", node)``), ``bus_off()`` (the wire fails: no frame in or out, the
drives go on by themselves; logged ``("bus_off",)``).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

# ---- CiA 301 constants ------------------------------------------------------------------------
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
NMT_NAMES = {0x01: "start", 0x02: "stop", 0x80: "pre-operational", 0x81: "reset node",
             0x82: "reset communication"}
STATE_NAMES = {NMT_STOPPED: "stopped", NMT_OPERATIONAL: "operational", NMT_PRE_OPERATIONAL: "pre-operational"}

ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_MAP_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_TOO_LONG = 0x06070012
ABORT_TOO_SHORT = 0x06070013
ABORT_NO_SUB = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_STATE = 0x08000022

EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210

# data types: struct format ("" = visible string)
U8, I8, U16, I16, U32, I32, STR = "<B", "<b", "<H", "<h", "<I", "<i", ""

# ---- CiA 402 constants ------------------------------------------------------------------------
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON = "not ready to switch on", "switch on disabled", \
    "ready to switch on", "switched on"
ENABLED, QUICK_STOP, FAULT_REACTION, FAULT = "operation enabled", "quick stop active", \
    "fault reaction active", "fault"
STATE_BITS = {NOT_READY: 0x0000, SWITCH_ON_DISABLED: 0x0040, READY: 0x0021, SWITCHED_ON: 0x0023,
              ENABLED: 0x0027, QUICK_STOP: 0x0007, FAULT_REACTION: 0x000F, FAULT: 0x0008}
PP = 1


@dataclass
class Entry:
    fmt: str
    access: str                # "ro", "rw", "wo", "const"
    value: Any
    mappable: bool = False
    default: Any = None

    def __post_init__(self) -> None:
        self.default = self.value

    @property
    def bits(self) -> int:
        return 8 * struct.calcsize(self.fmt) if self.fmt else 0

    def encode(self) -> bytes:
        if not self.fmt:
            return str(self.value).encode("latin-1")
        return struct.pack(self.fmt, int(self.value))


def _dictionary(node: int, *, consumer: bool) -> dict[tuple[int, int], Entry]:
    """The object dictionary (CiA 301 communication area, CiA 402 profile area)."""
    od: dict[tuple[int, int], Entry] = {
        (0x1000, 0): Entry(U32, "ro", 0x00020192),            # CiA 402, servo drive
        (0x1001, 0): Entry(U8, "ro", 0, mappable=True),
        (0x1008, 0): Entry(STR, "const", "peer CiA 402 drive (tests/peers/cia402_peer.py)"),
        (0x1014, 0): Entry(U32, "rw", 0x80 + node),
        (0x1017, 0): Entry(U16, "rw", 0),
        (0x1018, 0): Entry(U8, "ro", 4),
        (0x1018, 1): Entry(U32, "ro", 0), (0x1018, 2): Entry(U32, "ro", 0x402),
        (0x1018, 3): Entry(U32, "ro", 0x00010000), (0x1018, 4): Entry(U32, "ro", node),
        (0x1029, 0): Entry(U8, "ro", 1), (0x1029, 1): Entry(U8, "rw", 0),
        (0x2000, 0): Entry(STR, "rw", "axis"),                 # manufacturer area: a label
        (0x603F, 0): Entry(U16, "ro", 0, mappable=True),
        (0x6007, 0): Entry(I16, "rw", 1),
        (0x6040, 0): Entry(U16, "rw", 0, mappable=True),
        (0x6041, 0): Entry(U16, "ro", 0, mappable=True),
        (0x605A, 0): Entry(I16, "rw", 2), (0x605D, 0): Entry(I16, "rw", 1),
        (0x605E, 0): Entry(I16, "rw", 2),
        (0x6060, 0): Entry(I8, "rw", 0, mappable=True), (0x6061, 0): Entry(I8, "ro", 0, mappable=True),
        (0x6062, 0): Entry(I32, "ro", 0, mappable=True), (0x6064, 0): Entry(I32, "ro", 0, mappable=True),
        (0x6065, 0): Entry(U32, "rw", 100_000), (0x6066, 0): Entry(U16, "rw", 10),
        (0x6067, 0): Entry(U32, "rw", 10), (0x6068, 0): Entry(U16, "rw", 0),
        (0x606C, 0): Entry(I32, "ro", 0, mappable=True),
        (0x607A, 0): Entry(I32, "rw", 0, mappable=True),
        (0x607D, 0): Entry(U8, "ro", 2),
        (0x607D, 1): Entry(I32, "rw", -2**31), (0x607D, 2): Entry(I32, "rw", 2**31 - 1),
        (0x6081, 0): Entry(U32, "rw", 100_000, mappable=True),
        (0x6083, 0): Entry(U32, "rw", 1_000_000), (0x6084, 0): Entry(U32, "rw", 1_000_000),
        (0x6085, 0): Entry(U32, "rw", 10_000_000),
        (0x6502, 0): Entry(U32, "ro", 0x1),                    # profile position
    }
    if consumer:
        od[(0x1016, 0)] = Entry(U8, "ro", 1)
        od[(0x1016, 1)] = Entry(U32, "rw", 0)
    for k in range(4):   # CiA 301 pre-defined connection set: PDO1 of each direction valid
        od[(0x1400 + k, 0)] = Entry(U8, "ro", 2)
        od[(0x1400 + k, 1)] = Entry(U32, "rw", (0x200 + 0x100 * k + node) | (0 if k == 0 else 1 << 31))
        od[(0x1400 + k, 2)] = Entry(U8, "rw", 255)
        od[(0x1800 + k, 0)] = Entry(U8, "ro", 5)
        od[(0x1800 + k, 1)] = Entry(U32, "rw", (0x180 + 0x100 * k + node) | (1 << 30)
                                    | (0 if k == 0 else 1 << 31))
        od[(0x1800 + k, 2)] = Entry(U8, "rw", 255)
        od[(0x1800 + k, 3)] = Entry(U16, "rw", 0)
        od[(0x1800 + k, 5)] = Entry(U16, "rw", 0)
        for base in (0x1600, 0x1A00):
            od[(base + k, 0)] = Entry(U8, "rw", 0)
            for s in range(1, 9):
                od[(base + k, s)] = Entry(U32, "rw", 0)
    od[(0x1600, 0)].value = od[(0x1600, 0)].default = 1        # RPDO1: controlword
    od[(0x1600, 1)].value = od[(0x1600, 1)].default = 0x60400010
    od[(0x1A00, 0)].value = od[(0x1A00, 0)].default = 1        # TPDO1: statusword
    od[(0x1A00, 1)].value = od[(0x1A00, 1)].default = 0x60410010
    return od


@dataclass
class _Transfer:
    upload: bool
    index: int
    sub: int
    data: bytearray
    toggle: int = 0
    size: int | None = None


@dataclass
class Drive:
    """One CiA 402 drive; all its state is guarded by the peer's lock."""

    peer: Cia402Peer
    node: int
    consumer: bool
    od: dict[tuple[int, int], Entry] = field(init=False)
    nmt: int = NMT_BOOT
    state: str = NOT_READY
    ready_at: float = 0.0
    cw: int = 0
    pos: float = 0.0
    vel: float = 0.0
    setpoint: int = 0
    queued: int | None = None
    ack: bool = False
    limit_active: bool = False
    following: bool = False
    in_window_since: float | None = None
    move_from: float = 0.0
    transfer: _Transfer | None = None
    sync_count: int = 0
    rpdo_buffer: dict[int, bytes] = field(default_factory=dict)
    tpdo_last: dict[int, tuple[float, bytes]] = field(default_factory=dict)
    hb_next: float = 0.0
    hb_last: dict[int, float] = field(default_factory=dict)   # producer -> last heartbeat (wall)
    armed: tuple[int, float] | None = None

    def __post_init__(self) -> None:
        self.od = _dictionary(self.node, consumer=self.consumer)

    # ---- dictionary ---------------------------------------------------------------------
    def get(self, index: int, sub: int = 0) -> int:
        self._refresh(index)
        return int(self.od[(index, sub)].value)

    def _refresh(self, index: int) -> None:
        od = self.od
        if index == 0x6041:
            od[(0x6041, 0)].value = self.statusword()
        elif index in (0x6064, 0x6062):
            od[(0x6064, 0)].value = od[(0x6062, 0)].value = round(self.pos)
        elif index == 0x606C:
            od[(0x606C, 0)].value = round(self.vel)
        elif index == 0x6061:
            od[(0x6061, 0)].value = od[(0x6060, 0)].value

    def statusword(self) -> int:
        sw = STATE_BITS[self.state] | 0x0200                                  # bit 9 remote
        if self.state not in (NOT_READY, SWITCH_ON_DISABLED):
            sw |= 0x0010                                                      # voltage enabled
        if self.state == ENABLED and self.get_raw(0x6061) == PP:
            if self.ack:
                sw |= 0x1000
            if self.target_reached():
                sw |= 0x0400
            if self.following:
                sw |= 0x2000
        if self.limit_active:
            sw |= 0x0800
        return sw

    def get_raw(self, index: int, sub: int = 0) -> int:
        return int(self.od[(index, sub)].value) if index != 0x6061 else int(self.od[(0x6060, 0)].value)

    def target_reached(self) -> bool:
        if self.vel != 0.0:
            return False
        if self.cw & 0x100:
            return True                       # halted: at rest
        if self.queued is not None or abs(self.setpoint - self.pos) > self.get_raw(0x6067):
            return False
        window_ms = self.get_raw(0x6068)
        return window_ms == 0 or (self.in_window_since is not None
                                  and self.peer.now() - self.in_window_since >= window_ms / 1000.0)

    def read(self, index: int, sub: int) -> bytes | int:
        """The bytes of an object, or an abort code."""
        if (index, sub) not in self.od:
            return ABORT_NO_SUB if any(i == index for i, _ in self.od) else ABORT_NO_OBJECT
        e = self.od[(index, sub)]
        if e.access == "wo":
            return ABORT_WRITE_ONLY
        self._refresh(index)
        return e.encode()

    def write(self, index: int, sub: int, data: bytes) -> int:
        """Write an object from SDO; 0 or an abort code."""
        if (index, sub) not in self.od:
            return ABORT_NO_SUB if any(i == index for i, _ in self.od) else ABORT_NO_OBJECT
        e = self.od[(index, sub)]
        if e.access in ("ro", "const"):
            return ABORT_READ_ONLY
        if e.fmt:
            n = struct.calcsize(e.fmt)
            if len(data) != n:
                return ABORT_TOO_LONG if len(data) > n else ABORT_TOO_SHORT
            value = struct.unpack(e.fmt, data)[0]
        else:
            value = bytes(data).decode("latin-1")
        code = self._check(index, sub, value)
        if code:
            return code
        self._store(index, sub, value)
        return 0

    def _check(self, index: int, sub: int, value: Any) -> int:
        od = self.od
        if index == 0x6060 and value not in (0, PP):
            return ABORT_RANGE
        if 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            valid = not od[(index, 1)].value & (1 << 31)
            if sub == 1 and valid and not value & (1 << 31) and \
                    (value & 0x7FF) != (od[(index, 1)].value & 0x7FF):
                return ABORT_RANGE        # a valid PDO's CAN-ID is not changed
            if sub == 3 and valid:
                return ABORT_STATE        # inhibit time only while the PDO is invalid
            if sub == 2 and (241 <= value <= 253 if index < 0x1800 else 241 <= value <= 251):
                return ABORT_RANGE        # reserved transmission types
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            com = index - 0x200
            if not od[(com, 1)].value & (1 << 31):
                return ABORT_STATE        # mapping only while the PDO is invalid
            if sub >= 1 and od[(index, 0)].value != 0:
                return ABORT_STATE        # entries only while sub 0 is 0
            if sub == 0:
                if value > 8:
                    return ABORT_RANGE
                total = 0
                for s in range(1, value + 1):
                    m = od[(index, s)].value
                    key, bits = (m >> 16, (m >> 8) & 0xFF), m & 0xFF
                    if key not in self.od or not self.od[key].mappable or self.od[key].bits != bits:
                        return ABORT_NOT_MAPPABLE
                    if index < 0x1A00 and self.od[key].access in ("ro", "const"):
                        return ABORT_NOT_MAPPABLE
                    total += bits
                if total > 64:
                    return ABORT_MAP_LENGTH
        if index == 0x1016 and sub >= 1:
            nid, ms = (value >> 16) & 0xFF, value & 0xFFFF
            for (i, s), e in od.items():
                if i == 0x1016 and s >= 1 and s != sub and e.value & 0xFFFF and nid and ms \
                        and (e.value >> 16) & 0xFF == nid:
                    return ABORT_INCOMPATIBLE
        return 0

    def _store(self, index: int, sub: int, value: Any) -> None:
        self.od[(index, sub)].value = value
        if index == 0x6040:
            self.controlword(int(value))
        elif index == 0x1016:
            self.peer.record("0x1016", self.node, int(value))
            self.hb_last.clear()          # monitoring restarts with the producer's next heartbeat
        elif index == 0x1017:
            self.hb_next = time.monotonic()

    # ---- CiA 402 state machine ------------------------------------------------------------
    def controlword(self, cw: int) -> None:
        old_cw, self.cw = self.cw, cw
        old = st = self.state
        if cw & 0x80:
            if not old_cw & 0x80 and st == FAULT:                  # 15: fault reset
                self.state = SWITCH_ON_DISABLED
                self.od[(0x603F, 0)].value = 0
                self.od[(0x1001, 0)].value = 0
                self.following = self.limit_active = False
                self.peer.emcy(self, 0x0000)
        elif st in (NOT_READY, FAULT_REACTION, FAULT):
            pass
        elif cw & 0x02 == 0:                                       # disable voltage: 7, 9, 10, 12
            if st != SWITCH_ON_DISABLED:
                self._leave_enabled()
                self.state = SWITCH_ON_DISABLED
        elif cw & 0x06 == 0x02:                                    # quick stop: 7, 10, 11
            if st == ENABLED:
                self.state = QUICK_STOP
            elif st in (READY, SWITCHED_ON):
                self.state = SWITCH_ON_DISABLED
        elif cw & 0x07 == 0x06:                                    # shutdown: 2, 6, 8
            if st in (SWITCH_ON_DISABLED, SWITCHED_ON, ENABLED):
                self._leave_enabled()
                self.state = READY
        elif cw & 0x0F == 0x07:                                    # switch on: 3; disable op.: 5
            if st in (READY, ENABLED):
                self._leave_enabled()
                self.state = SWITCHED_ON
        elif cw & 0x0F == 0x0F:                                    # enable operation: 3+4, 4, 16
            if st in (READY, SWITCHED_ON) or (st == QUICK_STOP and 5 <= self.get_raw(0x605A) <= 8):
                if st != QUICK_STOP:
                    self.setpoint, self.queued, self.ack = round(self.pos), None, False
                self.state = ENABLED
        self.peer.record("controlword", self.node, cw, old, self.state)
        if self.state == ENABLED and self.get_raw(0x6060) == PP:
            if cw & 0x100 and not old_cw & 0x100:
                self.peer.record("halt", self.node)
            if cw & 0x10 and not old_cw & 0x10 and not self.ack:
                self._new_setpoint(cw)
            elif not cw & 0x10:
                self.ack = False

    def _leave_enabled(self) -> None:
        """Power stage off or brake: the motor stands (CiA 402: disable operation and below)."""
        self.vel, self.queued, self.ack = 0.0, None, False
        self.setpoint = round(self.pos)

    def _new_setpoint(self, cw: int) -> None:
        target = self.get_raw(0x607A)
        if cw & 0x40:
            target += self.setpoint
        lo, hi = self.get_raw(0x607D, 1), self.get_raw(0x607D, 2)
        self.limit_active = not lo <= target <= hi
        target = min(max(target, lo), hi)
        self.ack = True
        if cw & 0x20 or (self.vel == 0.0 and self.queued is None):
            self.setpoint, self.queued, self.move_from = target, None, self.pos
            self.in_window_since = None
        else:
            self.queued = target

    def fault(self, code: int) -> None:
        if self.state in (FAULT, FAULT_REACTION):
            return
        self.od[(0x603F, 0)].value = code
        reg = 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}.get(code >> 12, 0)
        reg |= 0x10 if code >> 8 == 0x81 else 0x20 if code >> 8 == 0x86 else 0
        self.od[(0x1001, 0)].value = reg
        self.following = self.following or code == 0x8611
        self.ack, self.queued = False, None
        self.state = FAULT_REACTION                  # stop on the quick stop ramp, then Fault
        self.peer.record("fault", self.node, code)
        self.peer.emcy(self, code)

    # ---- motion -----------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """One step of the trapezoid on the drive's clock."""
        stopping = self.state in (QUICK_STOP, FAULT_REACTION) or (self.state == ENABLED and self.cw & 0x100)
        if self.state not in (ENABLED, QUICK_STOP, FAULT_REACTION):
            self.vel = 0.0
            return
        if stopping:
            d = max(float(self.get_raw(0x6085 if self.state != ENABLED else 0x6084)), 1.0)
            v = max(abs(self.vel) - d * dt, 0.0)
            self.pos += math.copysign(v, self.vel) * dt if v else 0.0
            self.vel = math.copysign(v, self.vel) if v else 0.0
            if v == 0.0:
                self.pos = float(round(self.pos))
                if self.state == FAULT_REACTION:
                    self.state = FAULT
                elif self.state == QUICK_STOP and not 5 <= self.get_raw(0x605A) <= 8:
                    self.state = SWITCH_ON_DISABLED      # 12: quick stop option code 0-4
                    self._leave_enabled()
            return
        s = self.setpoint - self.pos
        vmax = max(float(self.get_raw(0x6081)), 1.0)
        a = max(float(self.get_raw(0x6083)), 1.0)
        d = max(float(self.get_raw(0x6084)), 1.0)
        if s == 0.0 and self.vel == 0.0:
            if self.queued is not None:
                self.setpoint, self.queued, self.move_from = self.queued, None, self.pos
            elif self.in_window_since is None:
                self.in_window_since = self.peer.now()
            return
        self.in_window_since = None
        if self.vel * s < 0:                           # moving away: brake first
            v = max(abs(self.vel) - d * dt, 0.0)
            self.vel = math.copysign(v, self.vel)
        else:
            v = min(vmax, abs(self.vel) + a * dt, math.sqrt(2 * d * abs(s)))
            self.vel = math.copysign(v, s)
        step = self.vel * dt
        if step and step * s > 0 and abs(step) >= abs(s):
            self.pos, self.vel = float(self.setpoint), 0.0    # lands on the count
        else:
            self.pos += step
        if self.armed is not None:
            code, share = self.armed
            total = abs(self.setpoint - self.move_from)
            if total and abs(self.pos - self.move_from) >= share * total:
                self.armed = None
                self.fault(code)


class Cia402Peer:
    """``len(counts)`` CiA 402 drives (node ids ``node_ids``) on a python-can bus."""

    def __init__(self, bus: dict[str, Any], node_ids: list[int] | None = None, *,
                 counts: list[int] | None = None, consumer: bool | set[int] = True,
                 time_scale: float = 1.0, tick_s: float = 0.004, self_test_s: float = 0.005) -> None:
        ids = node_ids or [1, 2, 3, 4, 5, 6]
        self.bus_kwargs = bus
        self.time_scale, self.tick_s, self.self_test_s = time_scale, tick_s, self_test_s
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self.log: list[tuple[Any, ...]] = []
        self.changed = threading.Condition(self._lock)
        self.drives = [Drive(self, n, consumer if isinstance(consumer, bool) else n in consumer)
                       for n in ids]
        for d, c in zip(self.drives, counts or [0] * len(ids), strict=True):
            d.pos = float(c)
            d.setpoint = c
        self._by_id = {d.node: d for d in self.drives}
        self._bus: can.BusABC | None = None
        self._threads: list[threading.Thread] = []
        self._silent: set[int] = set()  # drives without power (silence())
        self._off = False  # the wire failed (bus_off())

    # ---- life ------------------------------------------------------------------------------------
    def start(self) -> Cia402Peer:
        self._bus = can.Bus(**self.bus_kwargs)
        for d in self.drives:
            self._boot(d)
        for fn in (self._rx, self._tick):
            t = threading.Thread(target=fn, name=f"cia402-peer-{fn.__name__}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        if self._bus is not None:
            self._bus.shutdown()

    def __enter__(self) -> Cia402Peer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def now(self) -> float:
        """The drives' clock: wall seconds since start times ``time_scale``."""
        return (time.monotonic() - self._t0) * self.time_scale

    def record(self, *event: Any) -> None:
        with self._lock:
            self.log.append(event)
            self.changed.notify_all()

    def events(self, kind: str, node: int | None = None) -> list[tuple[Any, ...]]:
        with self._lock:
            return [e for e in self.log if e[0] == kind and (node is None or e[1] == node)]

    def drive(self, node: int) -> Drive:
        return self._by_id[node]

    # ---- faults the test arms --------------------------------------------------------------------
    def arm_fault(self, node: int, code: int, at_fraction: float = 0.3) -> None:
        with self._lock:
            self._by_id[node].armed = (code, at_fraction)

    def fault(self, node: int, code: int) -> None:
        with self._lock:
            self._by_id[node].fault(code)

    def silence(self, node: int) -> None:
        """The drive loses its power: from now on it neither sends nor takes a frame, nor moves."""
        with self._lock:
            self._silent.add(node)
            self.log.append(("silent", node))

    def bus_off(self) -> None:
        """The wire fails: no frame reaches the drives, none leaves them; they go on by themselves."""
        with self._lock:
            self._off = True
            self.log.append(("bus_off",))

    # ---- frames ----------------------------------------------------------------------------------
    def _send(self, cob: int, data: bytes) -> None:
        if self._bus is None or self._off or (cob >= 0x080 and cob & 0x7F in self._silent):
            return
        with self._send_lock:
            try:
                self._bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
            except can.CanError:
                pass

    def emcy(self, d: Drive, code: int) -> None:
        cob = d.get_raw(0x1014)
        if cob & (1 << 31) or d.nmt == NMT_STOPPED:
            return
        self._send(cob & 0x7FF, struct.pack("<HB5x", code, d.get_raw(0x1001)))

    def _boot(self, d: Drive, *, communication_only: bool = False) -> None:
        """Power-on / reset: defaults, boot-up message, pre-operational."""
        for (index, _), e in d.od.items():
            if not communication_only or index < 0x2000:
                e.value = e.default
        d.transfer, d.hb_last, d.rpdo_buffer, d.tpdo_last = None, {}, {}, {}
        if not communication_only:
            d.state, d.cw, d.vel, d.ack, d.queued = NOT_READY, 0, 0.0, False, None
            d.setpoint = round(d.pos)
            d.ready_at = time.monotonic() + self.self_test_s
        d.nmt = NMT_BOOT
        self._send(0x700 + d.node, bytes([NMT_BOOT]))
        self.record("boot", d.node)
        d.nmt = NMT_PRE_OPERATIONAL
        d.hb_next = time.monotonic()

    def _rx(self) -> None:
        assert self._bus is not None
        while not self._stop.is_set():
            try:
                m = self._bus.recv(0.05)
            except can.CanError:
                continue
            if m is None or m.is_error_frame or m.is_remote_frame or m.is_extended_id or self._off:
                continue
            with self._lock:
                self._frame(m.arbitration_id, bytes(m.data))

    def _frame(self, cob: int, data: bytes) -> None:
        live = [d for d in self.drives if d.node not in self._silent]
        if cob == 0x000:
            if len(data) >= 2:
                for d in live:
                    if data[1] in (0, d.node):
                        self._nmt(d, data[0])
            return
        if cob == 0x080:
            for d in live:
                self._sync(d)
            return
        if 0x700 < cob <= 0x77F:
            for d in live:
                if any((d.get_raw(0x1016, s) >> 16) & 0xFF == cob - 0x700
                       for s in range(1, 2) if (0x1016, s) in d.od):
                    d.hb_last[cob - 0x700] = time.monotonic()
            return
        for d in live:
            if cob == 0x600 + d.node:
                if d.nmt in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL) and len(data) == 8:
                    self._sdo(d, data)
                return
            if d.nmt == NMT_OPERATIONAL:
                for k in range(4):
                    c = d.get_raw(0x1400 + k, 1)
                    if not c & (1 << 31) and c & 0x7FF == cob:
                        if d.get_raw(0x1400 + k, 2) <= 240:
                            d.rpdo_buffer[k] = data        # synchronous: acts on the next SYNC
                        else:
                            self._apply_rpdo(d, k, data)

    # ---- NMT, SYNC, PDO --------------------------------------------------------------------------
    def _nmt(self, d: Drive, cs: int) -> None:
        old = STATE_NAMES.get(d.nmt, "boot")
        if cs == 0x01:
            d.nmt = NMT_OPERATIONAL
        elif cs == 0x02:
            d.nmt = NMT_STOPPED
            d.transfer = None
        elif cs == 0x80:
            d.nmt = NMT_PRE_OPERATIONAL
        elif cs in (0x81, 0x82):
            self._boot(d, communication_only=cs == 0x82)
        else:
            return
        self.record("nmt", d.node, NMT_NAMES[cs], old, STATE_NAMES[d.nmt])

    def _apply_rpdo(self, d: Drive, k: int, data: bytes) -> None:
        entries = [d.get_raw(0x1600 + k, s) for s in range(1, d.get_raw(0x1600 + k, 0) + 1)]
        need = sum(m & 0xFF for m in entries) // 8
        if len(data) < need:
            self.emcy(d, EMCY_PDO_LENGTH)
            return
        offset, hooks = 0, []
        for m in entries:       # every mapped object first, then their effects (in map order)
            index, sub, n = m >> 16, (m >> 8) & 0xFF, (m & 0xFF) // 8
            e = d.od[(index, sub)]
            e.value = struct.unpack(e.fmt, data[offset:offset + n])[0]
            offset += n
            hooks.append((index, sub, e.value))
        for index, _sub, value in hooks:
            if index == 0x6040:
                d.controlword(int(value))

    def _tpdo_data(self, d: Drive, k: int) -> bytes:
        out = b""
        for s in range(1, d.get_raw(0x1A00 + k, 0) + 1):
            m = d.get_raw(0x1A00 + k, s)
            index, sub = m >> 16, (m >> 8) & 0xFF
            d._refresh(index)
            out += d.od[(index, sub)].encode()
        return out

    def _sync(self, d: Drive) -> None:
        if d.nmt != NMT_OPERATIONAL:
            return
        d.sync_count += 1
        for k, data in sorted(d.rpdo_buffer.items()):
            self._apply_rpdo(d, k, data)
        d.rpdo_buffer.clear()
        for k in range(4):
            c, tt = d.get_raw(0x1800 + k, 1), d.get_raw(0x1800 + k, 2)
            if c & (1 << 31) or tt > 240:
                continue
            data = self._tpdo_data(d, k)
            if tt == 0 and d.tpdo_last.get(k, (0.0, b""))[1] == data:
                continue
            if tt == 0 or d.sync_count % tt == 0:
                d.tpdo_last[k] = (time.monotonic(), data)
                self._send(c & 0x7FF, data)

    def _event_pdos(self, d: Drive, now: float) -> None:
        for k in range(4):
            c, tt = d.get_raw(0x1800 + k, 1), d.get_raw(0x1800 + k, 2)
            if c & (1 << 31) or tt < 254:
                continue
            data = self._tpdo_data(d, k)
            last_t, last = d.tpdo_last.get(k, (-1e9, b""))
            inhibit = d.get_raw(0x1800 + k, 3) / 10_000.0     # 100 µs units
            timer = d.get_raw(0x1800 + k, 5) / 1000.0
            if (data != last and now - last_t >= inhibit) or (timer and now - last_t >= timer):
                d.tpdo_last[k] = (now, data)
                self._send(c & 0x7FF, data)

    # ---- the drives' cycle --------------------------------------------------------------------------
    def _tick(self) -> None:
        last = self.now()
        while not self._stop.wait(self.tick_s):
            with self._lock:
                t = self.now()
                dt, last = t - last, t
                wall = time.monotonic()
                for d in self.drives:
                    if d.node in self._silent:
                        continue
                    if d.state == NOT_READY and wall >= d.ready_at:
                        d.state = SWITCH_ON_DISABLED            # 1: self-test done
                    d.advance(dt)
                    period = d.get_raw(0x1017) / 1000.0
                    if period and wall >= d.hb_next:
                        d.hb_next = wall + period
                        self._send(0x700 + d.node, bytes([d.nmt]))
                    self._consume(d, wall)
                    if d.nmt == NMT_OPERATIONAL:
                        self._event_pdos(d, wall)
                self.changed.notify_all()

    def _consume(self, d: Drive, wall: float) -> None:
        for s in range(1, 2):
            if (0x1016, s) not in d.od:
                return
            v = d.get_raw(0x1016, s)
            nid, ms = (v >> 16) & 0xFF, v & 0xFFFF
            last = d.hb_last.get(nid)
            if not nid or not ms or last is None or wall - last <= ms / 1000.0:
                continue
            del d.hb_last[nid]                       # monitoring restarts with the next heartbeat
            self.record("heartbeat_event", d.node, nid)
            option = d.get_raw(0x6007)
            if option == 1:
                d.fault(EMCY_HEARTBEAT)              # EMCY 0x8130 with the fault
            else:
                d.od[(0x1001, 0)].value |= 0x11
                self.emcy(d, EMCY_HEARTBEAT)
                if option == 2:
                    d.controlword(0x00)
                elif option == 3:
                    d.controlword(0x02)
            behaviour = d.get_raw(0x1029, 1)
            if behaviour == 0 and d.nmt == NMT_OPERATIONAL:
                self._nmt(d, 0x80)
            elif behaviour == 2:
                self._nmt(d, 0x02)

    # ---- SDO server ---------------------------------------------------------------------------------
    def _sdo(self, d: Drive, req: bytes) -> None:
        ccs = req[0] >> 5
        index, sub = struct.unpack_from("<HB", req, 1)

        def reply(b: bytes) -> None:
            self._send(0x580 + d.node, b.ljust(8, b"\0"))

        def abort(code: int, i: int = index, s: int = sub) -> None:
            d.transfer = None
            reply(struct.pack("<BHBI", 0x80, i, s, code))

        if ccs == 4:                                             # the client aborts
            d.transfer = None
            return
        if ccs == 1:                                             # initiate download
            e, s_ind, n = req[0] & 0x02, req[0] & 0x01, (req[0] >> 2) & 0x03
            if e:
                code = d.write(index, sub, req[4:8 - n] if s_ind else req[4:8])
                if code:
                    abort(code)
                else:
                    d.transfer = None
                    reply(struct.pack("<BHB", 0x60, index, sub))
                return
            if (index, sub) not in d.od:
                abort(ABORT_NO_SUB if any(i == index for i, _ in d.od) else ABORT_NO_OBJECT)
                return
            size = struct.unpack_from("<I", req, 4)[0] if s_ind else None
            d.transfer = _Transfer(False, index, sub, bytearray(), 0, size)
            reply(struct.pack("<BHB", 0x60, index, sub))
            return
        if ccs == 2:                                             # initiate upload
            data = d.read(index, sub)
            if isinstance(data, int):
                abort(data)
                return
            if len(data) <= 4:
                d.transfer = None
                reply(struct.pack("<BHB", 0x43 | ((4 - len(data)) << 2), index, sub) + data)
            else:
                d.transfer = _Transfer(True, index, sub, bytearray(data), 0, len(data))
                reply(struct.pack("<BHBI", 0x41, index, sub, len(data)))
            return
        t = d.transfer
        if ccs in (0, 3) and t is not None:
            toggle = (req[0] >> 4) & 1
            if toggle != t.toggle:
                abort(ABORT_TOGGLE, t.index, t.sub)
                return
            if ccs == 3 and t.upload:                            # upload segment
                chunk, t.data = bytes(t.data[:7]), t.data[7:]
                last = not t.data
                reply(bytes([(toggle << 4) | ((7 - len(chunk)) << 1) | int(last)]) + chunk)
                t.toggle ^= 1
                if last:
                    d.transfer = None
                return
            if ccs == 0 and not t.upload:                        # download segment
                n, last = (req[0] >> 1) & 0x07, req[0] & 0x01
                t.data += req[1:8 - n]
                t.toggle ^= 1
                if last:
                    if t.size is not None and t.size != len(t.data):
                        abort(ABORT_LENGTH, t.index, t.sub)
                        return
                    code = d.write(t.index, t.sub, bytes(t.data))
                    if code:
                        abort(code, t.index, t.sub)
                        return
                    d.transfer = None
                reply(bytes([0x20 | (toggle << 4)]))
                return
        abort(ABORT_COMMAND, *(struct.unpack_from("<HB", req, 1)))
