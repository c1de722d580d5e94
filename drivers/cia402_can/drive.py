"""One CiA 402 drive seen over SDO: its state machine, its set-up and its walk on and off.

The statusword decoding and the controlword bits (CiA 402), the error texts, the typed faults,
and :class:`Drive`: one joint's node with its counts ↔ radians scaling, the SDO set-up written
at connect (mode, heartbeats, position window, software limits, ramps, the PDO mapping), the
state machine walked to Operation enabled and back to Ready to switch on, every step checked.
What concerns the arm as a whole (the one bus, the SYNC reads, the fault that halts every
drive) stays in :mod:`.driver`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import canopen

from robcal.errors import ConfigError, DeviceTimeoutError, RobotFaultError

from .options import Cia402Options

log = logging.getLogger("robcal.drivers.cia402_can.driver")  # the back-end's one logger name

# statusword states (mask, value): CiA 402
STATES = (("fault", 0x4F, 0x08), ("fault_reaction_active", 0x4F, 0x0F), ("switch_on_disabled", 0x4F, 0x40),
          ("ready_to_switch_on", 0x6F, 0x21), ("switched_on", 0x6F, 0x23), ("operation_enabled", 0x6F, 0x27),
          ("quick_stop_active", 0x6F, 0x07), ("not_ready_to_switch_on", 0x4F, 0x00))
#: the drive has a fault: reacting to it (stopping) or stopped in Fault
FAULTED = ("fault", "fault_reaction_active")
SW_TARGET_REACHED = 1 << 10
SW_SETPOINT_ACK = 1 << 12
SW_FOLLOWING_ERROR = 1 << 13
CW_ENABLE = 0x0F
CW_NEW_SETPOINT = 0x10
CW_CHANGE_IMMEDIATELY = 0x20
CW_HALT = 0x100
CW_FAULT_RESET = 0x80

#: CiA 402 error codes the messages name (the rest: canopen's CiA 301 classes)
ERROR_TEXT = {0x8611: "following error", 0x8612: "reference limit (software position limit)",
              0x2310: "continuous over-current", 0x3210: "DC link over-voltage",
              0x4310: "drive temperature", 0x7305: "incremental encoder"}


def state_of(sw: int) -> str:
    for name, mask, value in STATES:
        if sw & mask == value:
            return name
    return f"unknown (statusword 0x{sw:04X})"


def error_text(code: int) -> str:
    if code in ERROR_TEXT:
        return ERROR_TEXT[code]
    return canopen.emcy.EmcyError(code, 0, b"", 0.0).get_desc() or "device specific"


class DriveFaultError(RobotFaultError):
    """A drive reported a fault (EMCY, Fault state or following error); every joint was
    halted. ``joint`` is 1-based, ``node_id`` the drive's, ``code`` the CiA 402 error code."""

    def __init__(self, message: str, *, joint: int, node_id: int, code: int | None) -> None:
        super().__init__(message, code=code, device="cia402-can")
        self.joint = joint
        self.node_id = node_id


class HeartbeatLostError(RobotFaultError):
    """A drive went silent: its heartbeat stopped or it answered no SYNC (power, cable,
    bus-off); every joint was halted."""

    def __init__(self, message: str, *, joint: int, node_id: int) -> None:
        super().__init__(message, device="cia402-can")
        self.joint = joint
        self.node_id = node_id


@dataclass
class Drive:
    """One joint's drive: its node, scaling and the last TPDO1 it sent (statusword, counts)."""

    index: int
    node: canopen.RemoteNode
    counts_per_rev: float
    sign: int
    zero: int
    lo_rad: float
    hi_rad: float
    statusword: int = 0
    counts: int = 0
    t_rx: float = 0.0
    target: int = 0
    last_heartbeat: float = 0.0
    consumer: bool = False

    @property
    def name(self) -> str:
        return f"A{self.index + 1} (node {self.node.id})"

    def to_rad(self, counts: float) -> float:
        return self.sign * (counts - self.zero) * 2 * math.pi / self.counts_per_rev

    def to_counts(self, rad: float) -> int:
        return round(self.zero + self.sign * rad * self.counts_per_rev / (2 * math.pi))

    def per_rad(self) -> float:
        return self.counts_per_rev / (2 * math.pi)

    # ---- SDO ----------------------------------------------------------------------------------
    def sdo(self, what: str, fn: Any) -> Any:
        """``fn()``, an SDO exchange: an abort is a :class:`ConfigError`, silence a timeout."""
        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            raise ConfigError(f"cia402-can: drive {self.name} refused {what}: SDO abort 0x{exc.code:08X} "
                              f"({exc})") from exc
        except canopen.SdoCommunicationError as exc:
            raise DeviceTimeoutError(f"cia402-can: drive {self.name} does not answer SDO ({what}): {exc}; "
                                     "check node id, bitrate and wiring") from exc

    def statusword_sdo(self) -> int:
        return int(self.sdo("reading the statusword", lambda: self.node.sdo[0x6041].raw))

    def controlword_sdo(self, cw: int) -> None:
        self.sdo(f"controlword 0x{cw:04X}", lambda: setattr(self.node.sdo[0x6040], "raw", cw))

    def setup(self, o: Cia402Options) -> None:
        """Pre-operational, then the SDO set-up and the PDO mapping (module docstring of
        :mod:`.driver`), the mode display read back."""
        node = self.node
        node.nmt.state = "PRE-OPERATIONAL"
        sdo = node.sdo

        def write(index: int, sub: int | None, value: int, what: str) -> None:
            var = sdo[index] if sub is None else sdo[index][sub]
            self.sdo(f"{what} (0x{index:04X}) = {value}", lambda: setattr(var, "raw", value))

        write(0x6060, None, 1, "profile-position mode")
        write(0x1017, None, o.heartbeat_ms, "producer heartbeat time")
        if o.heartbeat_consumer:
            self.setup_consumer(o)
        write(0x6067, None, o.position_window_counts, "position window")
        lo, hi = sorted((self.to_counts(self.lo_rad), self.to_counts(self.hi_rad)))
        write(0x607D, 1, lo, "software position limit min")
        write(0x607D, 2, hi, "software position limit max")
        acc = max(1, round(math.radians(o.accel_deg_s2) * self.per_rad()))
        write(0x6083, None, acc, "profile acceleration")
        write(0x6084, None, acc, "profile deceleration")

        def pdos() -> None:
            node.tpdo.read()
            node.rpdo.read()
            for maps in (node.tpdo, node.rpdo):
                for m in maps.map.values():
                    m.clear()
                    m.enabled = False
            t = node.tpdo[1]
            t.add_variable(0x6041)
            t.add_variable(0x6064)
            t.trans_type = 1  # synchronous: sampled on every SYNC
            t.enabled = True
            r = node.rpdo[1]
            r.add_variable(0x6040)
            r.add_variable(0x607A)
            r.trans_type = 255
            r.enabled = True
            node.tpdo.save()
            node.rpdo.save()
        self.sdo("the PDO mapping", pdos)
        mode = self.sdo("reading the mode display", lambda: sdo[0x6061].raw)
        if mode != 1:
            raise ConfigError(f"cia402-can: drive {self.name} shows mode {mode} after 0x6060 = 1 "
                              "(profile position not supported?)")


    def setup_consumer(self, o: Cia402Options) -> None:
        """Consumer heartbeat time 0x1016 sub 1 = the master's node id and the consumer time,
        where the drive's object dictionary offers it, and the abort connection option 0x6007 =
        1 (fault) where offered: the drive then faults and stops on its own when the master's
        heartbeat stops (robcal killed, PC hung, cable pulled). A drive without 0x1016 is
        logged and named in the identity (``heartbeat_consumer``)."""
        od, sdo = self.node.object_dictionary, self.node.sdo
        self.consumer = False
        if 0x1016 not in od or 1 not in getattr(od[0x1016], "subindices", {}):
            log.warning("cia402-can: drive %s: its EDS has no consumer heartbeat time 0x1016: it will "
                        "not stop on its own if robcal dies", self.name)
            return
        value = (o.master_node_id << 16) | o.consumer_ms
        try:
            sdo[0x1016][1].raw = value
        except canopen.SdoAbortedError as exc:
            if exc.code in (0x06020000, 0x06090011):  # object / sub-index does not exist
                log.warning("cia402-can: drive %s has no consumer heartbeat time 0x1016 (SDO abort "
                            "0x%08X): it will not stop on its own if robcal dies", self.name, exc.code)
                return
            raise ConfigError(f"cia402-can: drive {self.name} refused consumer heartbeat time (0x1016:1) "
                              f"= 0x{value:08X}: SDO abort 0x{exc.code:08X} ({exc})") from exc
        except canopen.SdoCommunicationError as exc:
            raise DeviceTimeoutError(f"cia402-can: drive {self.name} does not answer SDO (consumer "
                                     f"heartbeat time): {exc}") from exc
        self.consumer = True
        if 0x6007 in od and od[0x6007].writable:
            try:
                sdo[0x6007].raw = 1  # fault: the drive stops with its fault reaction
            except canopen.SdoAbortedError as exc:
                log.warning("cia402-can: drive %s refused abort connection option 0x6007 = 1: %s "
                            "(its own reaction to a heartbeat event applies)", self.name, exc)

    def enable(self, timeout_s: float) -> None:
        """Walk the state machine to Operation enabled, checking each state (each within
        ``timeout_s``)."""
        state = state_of(self.statusword_sdo())
        if state in ("not_ready_to_switch_on", "fault_reaction_active"):
            # CiA 402: still in its self-test (transition 1 is the drive's own) or stopping on its
            # fault reaction: it takes no controlword until it leaves that state
            self.wait_state(("switch_on_disabled", "fault", "ready_to_switch_on", "switched_on",
                             "operation_enabled", "quick_stop_active"),
                            f"waiting in {state.replace('_', ' ')}", timeout_s)
            state = state_of(self.statusword_sdo())
        if state == "fault":
            code = self.sdo("reading the error code", lambda: self.node.sdo[0x603F].raw)
            log.warning("drive %s in Fault (0x%04X %s): resetting", self.name, code, error_text(code))
            self.controlword_sdo(0x00)
            self.controlword_sdo(CW_FAULT_RESET)
            self.wait_state(("switch_on_disabled",), "fault reset", timeout_s)
        # the current position becomes the target before enabling: no jump
        self.target = int(self.sdo("reading the position", lambda: self.node.sdo[0x6064].raw))
        self.sdo("target = actual", lambda: setattr(self.node.sdo[0x607A], "raw", self.target))
        for cw, want, what in ((0x06, ("ready_to_switch_on",), "shutdown"),
                               (0x07, ("switched_on",), "switch on"),
                               (CW_ENABLE, ("operation_enabled",), "enable operation")):
            self.controlword_sdo(cw)
            self.wait_state(want, what, timeout_s)

    def wait_state(self, want: tuple[str, ...], what: str, timeout_s: float) -> None:
        """Poll the statusword until the drive is in one of ``want``; else a fault naming it."""
        deadline = time.monotonic() + timeout_s
        while True:
            state = state_of(self.statusword_sdo())
            if state in want:
                return
            if time.monotonic() > deadline:
                raise RobotFaultError(f"cia402-can: drive {self.name} did not reach "
                                      f"{want[0].replace('_', ' ')} after {what}: it is in "
                                      f"{state.replace('_', ' ')}", device="cia402-can")
            time.sleep(0.005)

    def disable(self, timeout_s: float) -> None:
        """Halted to standstill (within ``timeout_s``), disable operation, shutdown; disable
        voltage from any other state; a drive in Fault is left in Fault."""
        state = state_of(self.statusword_sdo())
        if state in FAULTED:  # stopping on its fault reaction, then Fault: no command takes it
            return
        if state == "operation_enabled":  # halted: wait for standstill before taking power away
            deadline = time.monotonic() + timeout_s
            while not self.statusword_sdo() & SW_TARGET_REACHED and time.monotonic() < deadline:
                time.sleep(0.005)
            self.controlword_sdo(0x07)  # disable operation: the brakes hold the arm
        self.controlword_sdo(0x06)      # shutdown: Ready to switch on
        state = state_of(self.statusword_sdo())
        if state not in ("ready_to_switch_on", "switch_on_disabled", "fault"):
            self.controlword_sdo(0x00)  # disable voltage: Switch on disabled
            state = state_of(self.statusword_sdo())
        if state not in ("ready_to_switch_on", "switch_on_disabled", "fault"):
            raise RobotFaultError(f"cia402-can: drive {self.name} still in {state.replace('_', ' ')} after "
                                  "shutdown and disable voltage", device="cia402-can")
