"""One simulated CiA 402 servo drive in profile-position mode, on a :class:`canopen.LocalNode`.

What a drive is, apart from the bus and the arm it is a joint of (:mod:`.cia402_arm`): the
statusword values, the encoder scaling (:class:`Axis`), the trapezoidal profile
(:class:`Trapezoid`) and :class:`MockDrive`: the CiA 402 state machine driven by the
controlword, the set-point handshake, halt, following error and limit faults, the heartbeat
consumer (0x1016) with its abort connection option (0x6007), and its PDOs. It does not import
the driver: the statusword and controlword bits are written here a second time, from CiA 402.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import canopen

log = logging.getLogger("robcal.mocks.devices.can.cia402_arm")  # the mock's one logger name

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

    arm: Any  # the Cia402ArmMock: its lock, cell, flicker and move count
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
