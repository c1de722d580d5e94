"""Six CiA 402 servo drives on one CAN bus: the joints of the simulated arm.

Each drive is a :class:`canopen.LocalNode` with the object dictionary of the shipped EDS file
(``mocks/devices/can/cia402_drive.eds``): canopen's SDO server answers the driver's reads and writes
(aborts included: a write to a read-only object is ``0x06010002``), its NMT slave follows the
NMT commands and produces the heartbeat at the period the driver writes to 0x1017, its PDO
maps are the ones the driver configures through SDO (re-read from the object dictionary on
each NMT start), its EMCY producer reports faults. What is written here is the *drive*: the
CiA 402 state machine driven by the controlword (0x6040), the statusword (0x6041), and
profile-position mode (0x6060 = 1) with its handshake: a rising edge of controlword bit 4 takes
the target (0x607A; bit 6 relative), acknowledged by statusword bit 12 until bit 4 falls; a
trapezoidal profile from the profile velocity / acceleration / deceleration (0x6081/83/84) on
the cell's clock; bit 10 target reached (within the position window 0x6067); bit 8 halts with
the deceleration; bit 13 following error; targets outside the software limits (0x607D) fault.

Positions are encoder counts; the arm's joint *i* is ``sign_i · (counts_i − zero_i) · 2π /
counts_per_rev_i`` (rad). The six positions move the one simulated arm
(``cell.robot.set_joints``). The mock does not import the driver: it speaks CANopen through
canopen's own node classes and the bus through python-can.

**Faults** (``cell.faults``, target "robot"): ``drive_fault`` (params ``joint`` 1-based, default
1; ``code`` the CiA 402 error code, default 0x8611 following error; ``when = "moving"`` only
while a move runs; ``after_moves = N`` not before the arm's N-th move, an event rather than a
time): the drive enters Fault, stops, sets 0x603F and sends an EMCY; ``heartbeat_lost``
(params ``joint``, ``when``, ``after_moves``): the drive goes silent (no heartbeat, PDO or SDO
answer) for the rest of the session; ``can_drop`` (counted: the next ``count`` frames the
mock would receive are lost; a window with ``params.rate`` drops that fraction of them);
``bus_off`` (window): the mock's CAN controller is off the bus for ``duration_s``: nothing in,
nothing out, heartbeats included.

**Heartbeat consumer** (CiA 301 0x1016, in the EDS): an entry (producer node id << 16 | time ms)
the driver writes is monitored from the producer's first heartbeat on; a heartbeat missing for
longer than the time is a heartbeat event: EMCY 0x8130 and the reaction of the abort connection
option code 0x6007 (0 none, 1 Fault, 2 disable voltage, 3 quick stop). ``flicker_counts``: an
encoder at rest reports its position plus 0 or that many counts (per read, the cell's RNG).

Why one module of ~620 lines: six drives and the arm they make share one object dictionary
layout, one bus and one cell; the trapezoid and the per-drive state machine are small classes
here because nothing else uses them.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import canopen
import numpy as np

from robcal.tomlcheck import Option, Reader, read_options

log = logging.getLogger(__name__)

EDS_NAME = "cia402_drive.eds"

# statusword values (CiA 402; mask 0x6F / 0x4F)
SW_SWITCH_ON_DISABLED = 0x0040
SW_READY_TO_SWITCH_ON = 0x0021
SW_SWITCHED_ON = 0x0023
SW_OPERATION_ENABLED = 0x0027
SW_QUICK_STOP_ACTIVE = 0x0007
SW_FAULT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_LIMIT_ACTIVE = 0x0800
SW_SETPOINT_ACK = 0x1000
SW_FOLLOWING_ERROR = 0x2000

STATE_WORDS = {"switch_on_disabled": SW_SWITCH_ON_DISABLED, "ready_to_switch_on": SW_READY_TO_SWITCH_ON,
               "switched_on": SW_SWITCHED_ON, "operation_enabled": SW_OPERATION_ENABLED,
               "quick_stop_active": SW_QUICK_STOP_ACTIVE, "fault": SW_FAULT}

ERR_FOLLOWING = 0x8611
ERR_LIMIT = 0x8612
#: CiA 301 emergency code of a heartbeat event (a consumed heartbeat missed its time)
ERR_HEARTBEAT = 0x8130


def eds_path() -> Path:
    """The shipped EDS file of the simulated drive."""
    return Path(str(resources.files("robcal.mocks.devices.can").joinpath(EDS_NAME)))


@dataclass
class Trapezoid:
    """A 1-D trapezoidal move from ``p0`` to ``p1`` (counts) starting at ``t0`` (simulated s)
    with peak speed ``v``, acceleration ``a`` and deceleration ``d`` (counts/s, counts/s²)."""

    p0: float
    p1: float
    t0: float
    v: float
    a: float
    d: float
    ta: float = 0.0
    tc: float = 0.0
    td: float = 0.0

    def __post_init__(self) -> None:
        dist = abs(self.p1 - self.p0)
        v = max(self.v, 1e-9)
        if dist <= v * v / (2 * self.a) + v * v / (2 * self.d):
            v = math.sqrt(2 * dist * self.a * self.d / (self.a + self.d))
        self.v = v
        self.ta, self.td = v / self.a, v / self.d
        self.tc = max(0.0, (dist - v * self.ta / 2 - v * self.td / 2) / v) if v > 0 else 0.0

    @property
    def duration(self) -> float:
        return self.ta + self.tc + self.td

    def at(self, t: float) -> tuple[float, float]:
        """(position, speed) at simulated time ``t``."""
        s = 1.0 if self.p1 >= self.p0 else -1.0
        u = t - self.t0
        if u <= 0:
            return self.p0, 0.0
        if u < self.ta:
            return self.p0 + s * self.a * u * u / 2, s * self.a * u
        x_a = self.v * self.ta / 2
        if u < self.ta + self.tc:
            return self.p0 + s * (x_a + self.v * (u - self.ta)), s * self.v
        w = u - self.ta - self.tc
        if w < self.td:
            return self.p0 + s * (x_a + self.v * self.tc + self.v * w - self.d * w * w / 2), \
                s * (self.v - self.d * w)
        return self.p1, 0.0


class _MockNetwork(canopen.Network):
    """canopen's network with the mock's bus faults: frames the mock would receive can be lost
    (``can_drop``) and nothing passes while its controller is bus-off (``bus_off``)."""

    def __init__(self, cell: Any) -> None:
        super().__init__()
        self.cell = cell
        self.dropped = 0

    def _off(self) -> bool:
        return self.cell.faults.active("robot", "bus_off") is not None

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        faults = self.cell.faults
        if self._off() or faults.take("robot", "can_drop") is not None:
            self.dropped += 1
            return
        window = faults.active("robot", "can_drop")
        if window is not None and self.cell.rng.random() < float(window.params.get("rate", 0.5)):
            self.dropped += 1
            return
        super().notify(can_id, data, timestamp)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if self._off():
            return
        super().send_message(can_id, data, remote)


@dataclass
class Axis:
    """The scaling of one joint: node id, encoder counts per joint revolution, sign, zero."""

    node_id: int
    counts_per_rev: float
    sign: int = 1
    zero_counts: int = 0

    def to_rad(self, counts: float) -> float:
        return self.sign * (counts - self.zero_counts) * 2 * math.pi / self.counts_per_rev

    def to_counts(self, rad: float) -> float:
        return self.zero_counts + self.sign * rad * self.counts_per_rev / (2 * math.pi)


@dataclass
class MockDrive:
    """One CiA 402 drive in profile-position mode on a :class:`canopen.LocalNode`."""

    arm: Cia402ArmMock
    index: int
    axis: Axis
    node: canopen.LocalNode = field(init=False)
    state: str = "switch_on_disabled"
    controlword: int = 0
    mode: int = 0
    position: float = 0.0
    speed: float = 0.0
    profile: Trapezoid | None = None
    setpoint_ack: bool = False
    following_error: bool = False
    limit_active: bool = False
    error_code: int = 0
    dead: bool = False
    sync_count: int = 0
    #: heartbeat consumer (0x1016): subindex -> (producer node id, time ms); the last heartbeat
    #: of each producer (monotonic s, None until the first one: CiA 301 starts monitoring then)
    consumer: dict[int, tuple[int, int]] = field(default_factory=dict)
    consumer_last: dict[int, float | None] = field(default_factory=dict)
    #: set on a heartbeat event (a consumed heartbeat missed its time): for tests to wait on
    consumer_timeout: threading.Event = field(default_factory=threading.Event)
    heartbeat_events: int = 0

    def __post_init__(self) -> None:
        self.node = canopen.LocalNode(self.axis.node_id, str(eds_path()))
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self._rpdo_subs: list[tuple[int, Any]] = []
        self._consumer_subs: list[tuple[int, Any]] = []

    # ---- object dictionary ---------------------------------------------------------------
    def _on_read(self, *, index: int, subindex: int, od: Any) -> int | None:
        with self.arm.lock:
            if index == 0x6041:
                return self.statusword()
            if index == 0x6064:
                return round(self.position) + self.arm.flicker(self)
            if index == 0x6062:
                return round(self.position)
            if index == 0x606C:
                return round(self.speed)
            if index == 0x6061:
                return self.mode
            if index == 0x603F:
                return self.error_code
            if index == 0x1001:
                return 0x01 if self.state == "fault" else 0x00
        return None

    def _on_write(self, *, index: int, subindex: int, od: Any, data: bytes) -> None:
        with self.arm.lock:
            if index == 0x6040:
                self._controlword(int.from_bytes(data, "little"))
            elif index == 0x6060:
                self.mode = int.from_bytes(data, "little", signed=True)
            elif index == 0x1016 and subindex >= 1:
                v = int.from_bytes(data, "little")
                nid, ms = (v >> 16) & 0xFF, v & 0xFFFF
                if nid and ms and 1 <= nid <= 127:
                    self.consumer[subindex] = (nid, ms)
                else:
                    self.consumer.pop(subindex, None)  # node id or time 0: the entry is unused
                self._subscribe_consumer()

    # ---- heartbeat consumer (CiA 301 0x1016) ---------------------------------------------
    def _subscribe_consumer(self) -> None:
        net = self.node.network
        for cob, cb in self._consumer_subs:
            net.unsubscribe(cob, cb)
        self._consumer_subs = []
        self.consumer_last = {}
        for nid in sorted({nid for nid, _ in self.consumer.values()}):
            self.consumer_last[nid] = None

            def on_heartbeat(can_id: int, data: bytes, timestamp: float, nid: int = nid) -> None:
                if not self.dead and len(data) >= 1:
                    self.consumer_last[nid] = time.monotonic()
            net.subscribe(0x700 + nid, on_heartbeat)
            self._consumer_subs.append((0x700 + nid, on_heartbeat))

    def check_consumer(self, now: float) -> None:
        """A heartbeat event when a monitored producer (seen at least once) has been silent for
        longer than its consumer time: an EMCY 0x8130 and the drive's reaction by its abort
        connection option code 0x6007 (CiA 402: 0 none, 1 fault, 2 disable voltage, 3 quick
        stop). Monitoring of that producer restarts with its next heartbeat."""
        if self.dead:
            return
        for nid, ms in self.consumer.values():
            last = self.consumer_last.get(nid)
            if last is None or now - last <= ms / 1000.0:
                continue
            self.consumer_last[nid] = None
            self.heartbeat_events += 1
            log.warning("mock drive %d: no heartbeat from node %d for %d ms: heartbeat event",
                        self.axis.node_id, nid, ms)
            self._abort_connection()
            self.consumer_timeout.set()

    def _abort_connection(self) -> None:
        try:
            option = self.raw(0x6007)
        except KeyError:
            option = 1
        if option == 1 or self.state == "fault":
            if self.state != "fault":
                self.fault(ERR_HEARTBEAT)
            return
        self.node.emcy.send(ERR_HEARTBEAT, 0x11)
        if option == 2:
            self._set_state("switch_on_disabled")
        elif option == 3 and self.state == "operation_enabled":
            self._halt(self.arm.cell.clock.now())
            self._set_state("quick_stop_active")

    def raw(self, index: int, subindex: int = 0) -> int:
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        return int(obj.decode_raw(self.node.get_data(index, subindex)))

    def statusword(self) -> int:
        sw = STATE_WORDS[self.state] | SW_REMOTE
        if self.state != "switch_on_disabled":
            sw |= SW_VOLTAGE_ENABLED
        if self.state == "operation_enabled":
            if self.setpoint_ack:
                sw |= SW_SETPOINT_ACK
            if self.profile is None and self.speed == 0.0:
                target = self.raw(0x607A)
                halted = bool(self.controlword & 0x100)
                if halted or abs(target - self.position) <= self.raw(0x6067):
                    sw |= SW_TARGET_REACHED
        if self.following_error:
            sw |= SW_FOLLOWING_ERROR
        if self.limit_active:
            sw |= SW_LIMIT_ACTIVE
        return sw

    # ---- state machine --------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        old, self.controlword = self.controlword, cw
        st = self.state
        if st == "fault":
            if cw & 0x80 and not old & 0x80:  # fault reset: rising edge of bit 7
                self.state = "switch_on_disabled"
                self.error_code = 0
                self.following_error = self.limit_active = False
                self.node.emcy.reset()
            return
        if cw & 0x82 == 0x00:  # disable voltage
            self._set_state("switch_on_disabled")
        elif cw & 0x86 == 0x02:  # quick stop
            self._set_state("quick_stop_active" if st == "operation_enabled" else "switch_on_disabled")
        elif cw & 0x87 == 0x06:  # shutdown
            if st in ("switch_on_disabled", "switched_on", "operation_enabled", "ready_to_switch_on"):
                self._set_state("ready_to_switch_on")
        elif cw & 0x8F == 0x07:  # switch on / disable operation
            if st in ("ready_to_switch_on", "operation_enabled", "switched_on"):
                self._set_state("switched_on")
        elif cw & 0x8F == 0x0F:  # enable operation
            if st in ("switched_on", "ready_to_switch_on", "operation_enabled") or (
                    st == "quick_stop_active" and 5 <= self.raw(0x605A) <= 8):  # 16: codes 5-8 only
                self._set_state("operation_enabled")
        if self.state != "operation_enabled" or self.mode != 1:
            return
        now = self.arm.cell.clock.now()
        if cw & 0x100 and not old & 0x100:
            self._halt(now)
        if cw & 0x10 and not old & 0x10:
            self._new_setpoint(cw, now)
        elif not cw & 0x10:
            self.setpoint_ack = False

    def _set_state(self, new: str) -> None:
        if new != "operation_enabled" and self.state == "operation_enabled":
            self.profile, self.speed = None, 0.0  # the motor stops (brake) leaving operation
        self.state = new

    def _new_setpoint(self, cw: int, now: float) -> None:
        target = self.raw(0x607A)
        if cw & 0x40:
            target = round(self.position) + target
        lo, hi = self.raw(0x607D, 1), self.raw(0x607D, 2)
        if not lo <= target <= hi:
            self.limit_active = True
            self.fault(ERR_LIMIT)
            return
        self.setpoint_ack = True
        if self.index == 0:
            self.arm.moves += 1
        if cw & 0x100:
            return  # halted: taken, not started
        self._advance(now)
        v = max(float(self.raw(0x6081)), 1.0)
        self.profile = Trapezoid(self.position, float(target), now, v, max(float(self.raw(0x6083)), 1.0),
                                 max(float(self.raw(0x6084)), 1.0))

    def _halt(self, now: float) -> None:
        self._advance(now)
        if self.speed == 0.0:
            self.profile = None
            return
        d = max(float(self.raw(0x6084)), 1.0)
        stop = self.position + math.copysign(self.speed * self.speed / (2 * d), self.speed)
        # at full speed now (an acceleration too large to matter), then the deceleration
        self.profile = Trapezoid(self.position, stop, now, abs(self.speed), 1e12, d)

    def fault(self, code: int) -> None:
        """Enter Fault: the motor stops, 0x603F holds ``code``, an EMCY goes out."""
        self.profile, self.speed = None, 0.0
        self.state = "fault"
        self.error_code = code
        self.following_error = self.following_error or code == ERR_FOLLOWING
        self.setpoint_ack = False
        comm = 0x10 if code >> 8 == 0x81 else 0  # error register bit 4: communication error
        self.node.emcy.send(code, 0x01 | comm | (0x20 if code >> 8 == 0x86 else 0))

    def _advance(self, now: float) -> None:
        if self.profile is None:
            return
        self.position, self.speed = self.profile.at(now)
        if now >= self.profile.t0 + self.profile.duration:
            self.position, self.speed, self.profile = self.profile.p1, 0.0, None
        self.position = float(round(self.position))

    @property
    def moving(self) -> bool:
        return self.profile is not None

    # ---- bus --------------------------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt)

    def stop_heartbeat(self) -> None:
        self._heartbeat_task = getattr(self.node.nmt, "_send_task", None)  # canopen's producer
        self.node.nmt.stop_heartbeat()

    @property
    def heartbeat_period_s(self) -> float | None:
        """The period the drive produces its heartbeat at, None when it produces none (tests)."""
        task = getattr(self.node.nmt, "_send_task", None)
        return None if task is None else float(task.period)

    @property
    def heartbeat_silent(self) -> bool:
        """No heartbeat producer runs and the stopped one has sent its last frame (python-can's
        cyclic task returns from ``stop()`` before its thread does; for tests)."""
        thread = getattr(getattr(self, "_heartbeat_task", None), "thread", None)
        return self.heartbeat_period_s is None and (thread is None or not thread.is_alive())

    def detach(self) -> None:
        self.stop_heartbeat()
        net = self.node.network
        for cob, cb in self._rpdo_subs:
            net.unsubscribe(cob, cb)
        self._rpdo_subs = []
        for cob, cb in self._consumer_subs:
            net.unsubscribe(cob, cb)
        self._consumer_subs = []
        net.unsubscribe(0, self._on_nmt)
        self.node.tpdo.stop()
        self.node.remove_network()

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.dead or len(data) < 2 or data[1] not in (0, self.axis.node_id):
            return
        if data[0] == 0x01:  # start: the PDO configuration the driver wrote takes effect
            self._load_pdos()

    def _load_pdos(self) -> None:
        net = self.node.network
        for cob, cb in self._rpdo_subs:
            net.unsubscribe(cob, cb)
        self._rpdo_subs = []
        self.node.rpdo.read(from_od=False)
        self.node.tpdo.read(from_od=False)
        for m in self.node.rpdo.map.values():
            if m.enabled and m.cob_id:
                cb = self._rpdo_handler(m)
                net.subscribe(m.cob_id, cb)
                self._rpdo_subs.append((m.cob_id, cb))

    def _rpdo_handler(self, m: Any) -> Any:
        def on_message(can_id: int, data: bytes, timestamp: float) -> None:
            if self.dead or self.node.nmt.state != "OPERATIONAL":
                return
            offset, parts = 0, []
            for var in m.map:
                n = len(var.od) // 8
                if offset + n > len(data):
                    return
                parts.append((var.index, var.subindex, bytes(data[offset:offset + n])))
                offset += n
            # the PDO's objects arrive together (CiA 301): the controlword acts last, on the
            # target that came with it in the same frame
            for index, subindex, part in sorted(parts, key=lambda p: p[0] == 0x6040):
                self.node.set_data(index, subindex, part)
        return on_message

    def on_sync(self) -> None:
        if self.dead or self.node.nmt.state != "OPERATIONAL":
            return
        self.sync_count += 1
        for m in self.node.tpdo.map.values():
            if m.enabled and m.trans_type is not None and 1 <= m.trans_type <= 240 \
                    and self.sync_count % m.trans_type == 0:
                self._send_tpdo(m)

    def send_event_pdos(self, now: float) -> None:
        if self.dead or self.node.nmt.state != "OPERATIONAL":
            return
        for m in self.node.tpdo.map.values():
            timer = m.event_timer or 0
            if m.enabled and m.trans_type in (254, 255) and timer > 0:
                last = getattr(m, "_robcal_last", -1e9)
                if now - last >= timer / 1000.0:
                    m._robcal_last = now
                    self._send_tpdo(m)

    def _send_tpdo(self, m: Any) -> None:
        data = bytearray()
        for var in m.map:
            data += self.node.get_data(var.index, var.subindex)
        self.node.network.send_message(m.cob_id, bytes(data))

    def go_silent(self) -> None:
        """The drive stops talking (power or cable lost): no heartbeat, PDO or SDO."""
        self.dead = True
        self.profile, self.speed = None, 0.0
        self.detach()


class Cia402ArmMock:
    """Six (or ``len(axes)``) CiA 402 drives on one python-can bus, moving the cell's arm.

    ``bus``: the keyword arguments of :func:`can.Bus` (``interface``, ``channel``, ``bitrate``,
    ``port`` for ``udp_multicast``, ...). ``tick_s``: wall seconds between updates of the
    profiles and the arm.
    """

    def __init__(self, cell: Any, axes: list[Axis], bus: dict[str, Any], *, tick_s: float = 0.002) -> None:
        n = cell.robot.nominal.n_joints
        if len(axes) != n:
            raise ValueError(f"{len(axes)} drives for a {n}-joint arm")
        if len({a.node_id for a in axes}) != n:
            raise ValueError("node ids must differ")
        self.cell = cell
        self.axes = axes
        self.bus_kwargs = dict(bus)
        self.tick_s = tick_s
        self.lock = threading.RLock()
        self.network = _MockNetwork(cell)
        self.drives = [MockDrive(self, i, a) for i, a in enumerate(axes)]
        q = cell.robot.joints_rad
        for d, a, qi in zip(self.drives, axes, q, strict=True):
            d.position = float(round(a.to_counts(float(qi))))
            d.node.data_store.setdefault(0x607A, {})[0] = int(d.position).to_bytes(4, "little", signed=True)
            limits = cell.robot.nominal.joint_limits_rad[d.index]
            lo, hi = sorted((a.to_counts(float(limits[0])), a.to_counts(float(limits[1]))))
            d.node.data_store.setdefault(0x607D, {}).update(
                {1: math.ceil(lo).to_bytes(4, "little", signed=True),
                 2: math.floor(hi).to_bytes(4, "little", signed=True)})
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._bus_was_off = False
        #: set-points the arm has taken (joint 1's), for faults that wait for the N-th move
        self.moves = 0
        #: encoder flicker at standstill: a drive at rest reports its position plus 0 or this
        #: many counts (drawn per read from the cell's RNG), as a real encoder sitting on a count
        #: edge does; ``flickers`` counts the reads that were off by it
        self.flicker_counts = 0
        self.flickers = 0

    def flicker(self, d: MockDrive) -> int:
        """The flicker of drive ``d``'s position actual now (0 while it moves)."""
        if not self.flicker_counts or d.moving or d.speed != 0.0:
            return 0
        if self.cell.rng.random() < 0.5:
            return 0
        self.flickers += 1
        return int(self.flicker_counts)

    def start(self) -> Cia402ArmMock:
        self.network.connect(**self.bus_kwargs)
        for d in self.drives:
            d.attach(self.network)
        self.network.subscribe(0x80, self._on_sync)
        self._thread = threading.Thread(target=self._run, name="cia402-mock", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for d in self.drives:
            if not d.dead:
                try:
                    d.detach()
                except Exception:  # pragma: no cover - shutting down anyway
                    pass
        try:
            self.network.disconnect()
        except Exception:  # pragma: no cover
            pass

    def __enter__(self) -> Cia402ArmMock:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def check(self) -> None:
        if self._error is not None:
            raise self._error

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            self._update(self.cell.clock.now())
            for d in self.drives:
                d.on_sync()

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.tick_s):
                with self.lock:
                    now = self.cell.clock.now()
                    self._faults()
                    self._update(now)
                    wall = time.monotonic()
                    for d in self.drives:
                        d.check_consumer(wall)
                    for d in self.drives:
                        d.send_event_pdos(now)
        except BaseException as exc:  # stored, re-raised by check()
            log.exception("CiA 402 mock failed")
            self._error = exc

    def _joint_of(self, fault: Any) -> MockDrive:
        j = int(fault.params.get("joint", 1))
        if not 1 <= j <= len(self.drives):
            raise ValueError(f"fault {fault.kind}: joint {j} outside 1..{len(self.drives)}")
        return self.drives[j - 1]

    def _faults(self) -> None:
        faults = self.cell.faults
        moving = any(d.moving for d in self.drives)
        for kind in ("drive_fault", "heartbeat_lost"):
            pending = faults.pending("robot", kind)
            if not pending or (pending[0].params.get("when") == "moving" and not moving) \
                    or int(pending[0].params.get("after_moves", 0)) > self.moves:
                continue
            f = faults.take("robot", kind)
            if f is None:
                continue
            d = self._joint_of(f)
            if kind == "drive_fault":
                d.fault(int(f.params.get("code", ERR_FOLLOWING)))
            elif not d.dead:
                d.go_silent()
        off = faults.active("robot", "bus_off") is not None
        if off != self._bus_was_off:
            self._bus_was_off = off
            for d in self.drives:
                if d.dead:
                    continue
                if off:
                    d.stop_heartbeat()
                else:
                    d.node.nmt.start_heartbeat(d.raw(0x1017))

    def _update(self, now: float) -> None:
        for d in self.drives:
            d._advance(now)
            if d.state == "quick_stop_active" and not d.moving and not 5 <= d.raw(0x605A) <= 8:
                d.state = "switch_on_disabled"  # CiA 402 transition 12: quick stop option code 0-4
        q = np.array([a.to_rad(d.position) for a, d in zip(self.axes, self.drives, strict=True)])
        try:
            self.cell.robot.set_joints(q)
        except Exception:
            # the arm left its mechanical range: every drive still moving runs into its stop
            for d in self.drives:
                if d.moving:
                    d.limit_active = True
                    d.fault(ERR_LIMIT)

    # ---- introspection for tests -------------------------------------------------------------
    @property
    def dropped_frames(self) -> int:
        return self.network.dropped


def mock_options(n: int) -> dict[str, Option]:
    """What each key of ``[mock.cia402_can]`` takes, for an arm of ``n`` joints (the drives'
    scaling defaults to the driver's, :func:`axes_from`)."""
    return {"node_ids": Option("integers", min=1, max=127, length=n),
            "counts_per_rev": Option("numbers", min=0.0, min_open=True, length=n),
            "sign": Option("integers", min=-1, max=1, length=n),
            "zero_counts": Option("integers", length=n),
            "tick_ms": Option("number", min=0.0, min_open=True),
            "flicker_counts": Option("integer", min=0)}


def free_udp_port() -> int:
    """A UDP port free on the IPv6 loopback a moment ago (for a udp_multicast bus)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        return int(s.getsockname()[1])


#: the interface-local IPv6 multicast group of a dry-run's bus: scope ff01 never leaves the host
#: (RFC 4291 §2.7), so the bus between the mock process and the driver is loopback-only
LOOPBACK_GROUP = "ff01::7262:6361:6c"


def axes_from(table: dict[str, Any], driver: dict[str, Any], n: int, where: str) -> list[Axis]:
    """The drives' scaling: ``[mock.cia402_can]`` keys, else the driver's (the drives are wired as
    the robot's config says), else node ids 1..n and 2^20 counts per revolution."""
    def get(key: str, default: list[Any]) -> list[Any]:
        v = table.get(key, driver.get(key, default))
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"{f'{where}: ' if where else ''}{key} must be a list of {n} values, "
                             f"got {v!r}")
        return v
    ids = get("node_ids", list(range(1, n + 1)))
    cpr = get("counts_per_rev", [2.0**20] * n)
    sign = get("sign", [1] * n)
    zero = get("zero_counts", [0] * n)
    return [Axis(int(i), float(c), int(s), int(z)) for i, c, s, z in zip(ids, cpr, sign, zero, strict=True)]


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): the arm's drives on the bus the
    driver's options name, or, for a dry-run (``request.loopback``), on a ``udp_multicast`` bus
    in the interface-local group :data:`LOOPBACK_GROUP` on a free port (the overrides point the
    driver at it)."""
    from robcal.mocks.serve import RunningMock

    n = cell.robot.nominal.n_joints
    own = read_options(Reader(table, request.where, request.file), mock_options(n))
    opts = request.driver_options
    scaling = {k: list(v) for k, v in own.items()
               if k in ("node_ids", "counts_per_rev", "sign", "zero_counts")}
    try:  # the driver's scaling where the table has none; request.error names the file and table
        axes = axes_from(scaling, opts, n, "")
    except (TypeError, ValueError) as exc:
        raise request.error(str(exc)) from exc
    if any(a.sign not in (1, -1) for a in axes):
        raise request.error(f"sign must hold 1 or -1 per joint, got {[a.sign for a in axes]}")
    tick_ms = float(own.get("tick_ms", 2.0))
    flicker = int(own.get("flicker_counts", 0))
    overrides: dict[str, Any] = {}
    if request.loopback:
        port = free_udp_port()
        bus = {"interface": "udp_multicast", "channel": LOOPBACK_GROUP, "port": port}
        overrides = {"interface": "udp_multicast", "channel": LOOPBACK_GROUP, "bus": {"port": port}}
    else:
        bus = {"interface": opts.get("interface", "virtual"), "channel": opts.get("channel", "robcal")}
        if opts.get("bitrate"):
            bus["bitrate"] = opts["bitrate"]
        bus.update(opts.get("bus", {}))
    mock = Cia402ArmMock(cell, axes, bus, tick_s=tick_ms / 1000.0)
    mock.flicker_counts = flicker
    mock.start()
    ids = ", ".join(str(a.node_id) for a in axes)
    address = {"interface": bus["interface"], "channel": bus["channel"],
               "node_ids": [a.node_id for a in axes],
               "controller": "CiA 402 drives (mock)"}
    if "port" in bus:
        address["port"] = bus["port"]
    return RunningMock(address=address, driver_options=overrides, close=mock.stop, check=mock.check,
                       text=f"CiA 402 drives {ids} on {bus['interface']} {bus['channel']}"
                            + (f" port {bus['port']}" if "port" in bus else ""), device=mock)
