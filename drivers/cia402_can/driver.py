"""The ``cia402-can`` robot driver: an arm whose joints are CiA 402 drives on one CAN bus.

Three modules: :mod:`.options` (the options table and the arm's model), :mod:`.drive` (one
drive over SDO: the state machine, the typed faults, its set-up and its walk on and off) and
this one. Why this one is ~670 lines: one class, the Robot side of six drives that share one
bus, one SYNC clock and one fault path (a fault on any drive halts all of them: the watchdog,
the halt and its read-back, the reads and the moves all run through that one path).

The bus is python-can's (``interface``, ``channel``, ``bitrate`` and any further
:func:`can.Bus` keyword in ``[robot.options.bus]``); CANopen is the ``canopen`` package's
(NMT, SDO, PDO, SYNC, EMCY, heartbeat): this module writes no CAN frame by hand. Each joint
is one drive in **profile-position mode** (0x6060 = 1); the arm's kinematic model (``model``,
a name robcal knows, or DH parameters) turns a Cartesian target into joints (inverse
kinematics nearest the current joints) and the measured joints into the pose (forward
kinematics): :attr:`Capabilities.pose_from_fk` says so.

Connect, per drive: NMT pre-operational; SDO set-up (producer heartbeat 0x1017, mode 0x6060,
position window 0x6067, software limits 0x607D from the joint limits, acceleration and
deceleration 0x6083/0x6084); the PDO mapping (RPDO1 = controlword 0x6040 + target 0x607A, on
event; TPDO1 = statusword 0x6041 + position actual 0x6064, on every SYNC; every other PDO
off), written through SDO and read back by canopen; NMT start; then the state machine walked
explicitly and checked at each step: fault reset (bit 7 edge) if in Fault, shutdown (0x06)
→ Ready to switch on, switch on (0x07) → Switched on, enable operation (0x0F) → Operation
enabled.

- **Reads** send one SYNC and wait for every drive's TPDO1 sampled on it: the joints of one
  instant. A missing answer (a dropped frame) is asked for again; a drive silent three times is
  a :class:`HeartbeatLostError` (and every joint is halted).
- **Moves**: the joints are time-synchronised (every drive's profile velocity and
  acceleration scaled so all arrive together, at most the requested joint speed); per drive
  the target and the set-point handshake go out by RPDO (bit 4 rising with bit 5 "change set
  immediately"; set-point acknowledge SW bit 12, then bit 4 cleared), re-sent if a drive does
  not acknowledge within ``ack_timeout_s``; the move ends when every drive reports target
  reached (SW bit 10) and its position is within the position window of its target.
- **Faults stop every joint**: an EMCY frame (its code and the CiA 301 text), a drive in Fault
  (0x603F read for the code), following error (SW bit 13), or a heartbeat missing for
  ``heartbeat_timeout_ms`` halt all drives at once (controlword bit 8 by RPDO to each, back to
  back) and raise :class:`DriveFaultError` / :class:`HeartbeatLostError` on the call in
  progress and on every later one. A new connection (a resumed run) resets the fault. The error
  ends with one of the stop outcomes (:mod:`robcal.drivers.stop_outcome`, docs/robots.md): the
  halt's RPDOs are unacknowledged frames, so it is "stopped, confirmed" only when a SYNC read
  back shows every drive in Fault or halted at standstill (SW bit 10) within ``STOP_CONFIRM_S``;
  "stop sent, not confirmed" when a drive stays silent or moving; "could not send the stop" when
  the bus refused the frames. A move timeout halts every joint the same way and its
  :class:`~robcal.errors.DeviceTimeoutError` ends with the outcome of the same read-back.
- **Stop** is the same halt on all drives. **Close** leaves every drive it can still reach
  halted, disabled (Ready to switch on / Switch on disabled; a drive in Fault stays so) and NMT
  pre-operational, after a fault too; what fails is recorded in ``close_report``, not raised.
- **The drives watch the master**: robcal produces a heartbeat (0x700 + ``master_node_id``) and
  each drive whose object dictionary offers 0x1016 consumes it, with 0x6007 = 1 (fault) where
  offered: robcal dead, the drives fault and stop on their own.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from numpy.typing import NDArray

from robcal.drivers.options import options_from_table
from robcal.drivers.robot import (
    Capabilities,
    JointSample,
    PoseSample,
    Robot,
    RobotStatus,
    SafetyEnvelope,
)
from robcal.drivers.stop_outcome import (
    STOP_CONFIRMED,
    STOP_NOT_SENT,
    STOP_SENT,
    outcome_of,
    with_stop_outcome,
)
from robcal.errors import ConfigError, ConnectionLostError, DeviceTimeoutError, RobotFaultError, SafetyError
from robcal.geometry import Pose

from .drive import (
    CW_CHANGE_IMMEDIATELY,
    CW_ENABLE,
    CW_HALT,
    CW_NEW_SETPOINT,
    FAULTED,
    SW_FOLLOWING_ERROR,
    SW_SETPOINT_ACK,
    SW_TARGET_REACHED,
    Drive,
    DriveFaultError,
    HeartbeatLostError,
    error_text,
    state_of,
)
from .options import LISTS, Cia402Options, kinematics_from, numbers

__all__ = ["Cia402Options", "Cia402Robot", "Drive", "DriveFaultError", "HeartbeatLostError",
           "error_text", "kinematics_from", "state_of"]

log = logging.getLogger(__name__)

GENERIC_EDS = "cia402_generic.eds"
STOP_CONFIRM_S = 1.0  # after a fault: how long SYNC reads wait for every drive halted (wall s)


class Cia402Robot(Robot):
    """The ``cia402-can`` back-end; see the module docstring."""

    name = "cia402-can"

    def __init__(self, options: Cia402Options, *, envelope: SafetyEnvelope | None = None) -> None:
        super().__init__(envelope)
        self.options = o = options
        self.kin = kinematics_from(o)
        n = self.kin.n_joints
        self.node_ids = numbers(o.node_ids if o.node_ids is not None else list(range(1, n + 1)), n,
                                 "node_ids", kind=int)
        if len(set(self.node_ids)) != n or not all(1 <= i <= 127 for i in self.node_ids):
            raise ConfigError(f"option 'node_ids' must be {n} different ids 1..127, got {self.node_ids}")
        if o.heartbeat_consumer and o.master_node_id in self.node_ids:
            raise ConfigError(f"option 'master_node_id' = {o.master_node_id} is a drive's node id "
                              f"({self.node_ids}); the master's heartbeat needs an id of its own")
        self.cpr = numbers(o.counts_per_rev, n, "counts_per_rev")
        if not all(c > 0 for c in self.cpr):
            raise ConfigError("option 'counts_per_rev': every value must be > 0")
        self.signs = numbers(o.sign if o.sign is not None else [1] * n, n, "sign", kind=int)
        if not all(s in (1, -1) for s in self.signs):
            raise ConfigError(f"option 'sign' must hold 1 or -1 per joint, got {self.signs}")
        self.zeros = numbers(o.zero_counts if o.zero_counts is not None else [0] * n, n, "zero_counts",
                              kind=int)
        if o.joint_limits_deg is not None:
            if not isinstance(o.joint_limits_deg, list) or len(o.joint_limits_deg) != n:
                raise ConfigError(f"option 'joint_limits_deg' must be {n} [min, max] pairs")
            lim = np.radians(np.array([numbers(p, 2, "joint_limits_deg") for p in o.joint_limits_deg]))
        else:
            lim = np.array(self.kin.joint_limits_rad)
        if np.any(lim[:, 0] >= lim[:, 1]):
            raise ConfigError("option 'joint_limits_deg': each minimum must be below its maximum")
        self.limits_rad = lim
        res = float(min(2 * math.pi / c for c in self.cpr))
        reach = float(np.linalg.norm(self.kin.fk(self.kin.home_joints_rad).translation_mm)) or 1000.0
        self.capabilities = Capabilities(
            cartesian_moves=True, joint_moves=True, streaming=False, native_rotation="joints",
            pose_resolution_mm=max(2 * math.pi / c for c in self.cpr) * reach,
            angle_resolution_rad=max(2 * math.pi / c for c in self.cpr),
            joint_resolution_rad=res, measured_pose=True, measured_joints=True, n_joints=n,
            pose_from_fk=self.kin.name, joint_space_paths=True,
            # an encoder at rest may flicker one count: on every joint at once, each at the
            # arm's reach (a bound: the levers of the joints are at most the reach)
            standstill_noise_mm=sum(2 * math.pi / c for c in self.cpr) * reach,
            standstill_noise_rad=sum(2 * math.pi / c for c in self.cpr))
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._fault: RobotFaultError | None = None
        self._halt_sent = False  # the halt after the fault went out on the bus
        self._halt_tried = threading.Event()  # ... and that was tried
        self._network: canopen.Network | None = None
        self._joints: list[Drive] = []
        self._watchdog: threading.Thread | None = None
        self._closing = threading.Event()
        self._stats = {"moves": 0, "syncs": 0, "sync_retries": 0, "setpoint_resends": 0, "emcy": 0}
        self._producer: Any = None
        #: what close() could not do, one line per drive and step (also logged): a failure while
        #: making the drives safe is recorded, never raised over the error that ended the session
        self.close_report: list[str] = []

    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot.options]") -> Cia402Robot:
        types: dict[str, tuple[type, ...]] = {k: (list,) for k in LISTS}
        types["bus"] = (dict,)
        o = options_from_table(Cia402Options, options, where=where, driver="cia402-can", types=types)
        if o.eds and not Path(o.eds).is_file():  # refused now, not as a FileNotFoundError at connect
            raise ConfigError(f"{where}: option 'eds': no such file {o.eds!r} (the drives' EDS; "
                              "leave it out for the generic CiA 402 one)")
        try:
            return cls(o, envelope=envelope)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from exc

    # ---- life cycle ---------------------------------------------------------------------------
    def _bus_kwargs(self) -> dict[str, Any]:
        o = self.options
        kw: dict[str, Any] = {"interface": o.interface, "channel": o.channel, "bitrate": o.bitrate}
        kw.update(o.bus or {})
        return kw

    def _connect_internal(self) -> dict[str, str]:
        o = self.options
        eds = o.eds or str(resources.files("robcal.drivers.cia402_can").joinpath(GENERIC_EDS))
        net = canopen.Network()
        # canopen's notifier blocks up to NOTIFIER_CYCLE (1 s by default) per receive, and
        # disconnect waits for it: a close that ends within 50 ms, not a second
        net.NOTIFIER_CYCLE = 0.05
        try:
            net.connect(**self._bus_kwargs())
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ConnectionLostError(f"cia402-can: cannot open the CAN bus {o.interface} {o.channel!r}: "
                                      f"{exc}") from exc
        self._network = net
        self._fault = None
        self._closing.clear()
        self.close_report = []
        try:
            if o.heartbeat_consumer:  # the master's heartbeat, consumed by every drive (0x1016)
                self._producer = net.send_periodic(0x700 + o.master_node_id, [0x05],
                                                   o.master_period_ms / 1000.0)
            self._joints = []
            for i, nid in enumerate(self.node_ids):
                try:
                    node = canopen.RemoteNode(nid, eds)
                except (OSError, ValueError, KeyError) as exc:  # unreadable or malformed EDS
                    raise ConfigError(f"cia402-can: option 'eds' {eds!r}: cannot load the EDS: "
                                      f"{getattr(exc, 'strerror', None) or exc}") from exc
                node.sdo.RESPONSE_TIMEOUT = o.sdo_timeout_s
                node.sdo.MAX_RETRIES = 2
                net.add_node(node)
                self._joints.append(Drive(i, node, self.cpr[i], self.signs[i], self.zeros[i],
                                           float(self.limits_rad[i, 0]), float(self.limits_rad[i, 1])))
            for j in self._joints:
                self._setup(j)
            for j in self._joints:
                j.node.nmt.state = "OPERATIONAL"
            time.sleep(0.01)
            for j in self._joints:
                j.enable(self.options.state_timeout_s)
            self._watchdog = threading.Thread(target=self._watch, name="cia402-heartbeat", daemon=True)
            self._watchdog.start()
            q = self._read_joints_internal().joints_rad
        except BaseException:
            self._shutdown_network()
            raise
        consumers = [str(j.node.id) for j in self._joints if j.consumer]
        return {"driver": "cia402-can", "bus": f"{o.interface} {o.channel}", "model": self.kin.name,
                "node_ids": ",".join(str(i) for i in self.node_ids),
                "heartbeat_consumer": ",".join(consumers) or "none",
                "joints_deg": ",".join(f"{v:.3f}" for v in np.degrees(q))}

    def _setup(self, j: Drive) -> None:
        """The drive's SDO set-up (:meth:`Drive.setup`), then this robot listening to it."""
        j.setup(self.options)
        node = j.node
        node.tpdo[1].add_callback(lambda m, j=j: self._on_tpdo(j, m))
        node.nmt.add_heartbeat_callback(lambda state, j=j: self._on_heartbeat(j, state))
        node.emcy.add_callback(lambda err, j=j: self._on_emcy(j, err))
        j.last_heartbeat = time.monotonic()

    def _producer_stop(self) -> None:
        """Stop the master's heartbeat (close; a test's dying master)."""
        task, self._producer = self._producer, None
        if task is not None:
            try:
                task.stop()
            except Exception:  # pragma: no cover - the bus is going anyway
                log.exception("stopping the master heartbeat")

    def _shutdown_network(self) -> None:
        self._closing.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=1.0)
        self._watchdog = None
        self._producer_stop()
        net, self._network = self._network, None
        if net is not None:
            try:
                net.disconnect()
            except Exception:  # pragma: no cover - the bus is going anyway
                log.exception("CAN bus shutdown")

    def _close_internal(self) -> None:
        if self._network is not None:
            self._closing.set()  # no new fault from here: the watchdog and callbacks stand down
            self._make_safe()
        self._shutdown_network()

    def _make_safe(self) -> None:
        """Leave every drive it can still reach in its safe state, after a fault too, per drive
        and best effort: halt (controlword bit 8), wait for standstill, disable operation (0x07:
        the drive stops and the brakes hold) and shutdown (0x06: Ready to switch on, power
        stage off), or disable voltage (0x00: Switch on disabled) from any other state; a drive
        in Fault stays in Fault (it is already without torque; the next connect reads and resets
        it). Then its heartbeat consumer off (a clean stop of the master is no heartbeat event)
        and NMT pre-operational (no PDO moves it). A drive silent for the heartbeat timeout is
        not reachable: it is named in :attr:`close_report`, and its own consumer stops it when
        the master's heartbeat ends. Every failed step is recorded there and logged, not raised."""
        o = self.options
        timeout = (o.heartbeat_timeout_ms or max(5 * o.heartbeat_ms, 500)) / 1000.0
        now = time.monotonic()

        def note(j: Drive, what: str, exc: BaseException | str) -> None:
            line = f"{j.name}: {what}: {exc}"
            self.close_report.append(line)
            log.warning("cia402-can: closing: %s", line)

        reach: list[Drive] = []
        for j in self._joints:
            if now - j.last_heartbeat > timeout:
                note(j, "not reachable", f"no heartbeat for {now - j.last_heartbeat:.1f} s; left to "
                     "its own heartbeat consumer" if j.consumer else
                     f"no heartbeat for {now - j.last_heartbeat:.1f} s")
            else:
                reach.append(j)
        for j in reach:  # halt first, back to back: every joint stops at once
            try:
                self._rpdo(j, CW_ENABLE | CW_CHANGE_IMMEDIATELY | CW_HALT, j.target)
            except Exception as exc:
                note(j, "halt", exc)
        disabled: list[Drive] = []
        for j in reach:
            try:
                j.disable(self.options.state_timeout_s)
                disabled.append(j)
            except Exception as exc:
                note(j, "disable", exc)
        for j in disabled:
            if j.consumer:
                try:
                    j.node.sdo[0x1016][1].raw = 0
                except Exception as exc:
                    note(j, "heartbeat consumer off", exc)
        for j in self._joints:
            try:
                j.node.nmt.state = "PRE-OPERATIONAL"
            except Exception as exc:
                note(j, "NMT pre-operational", exc)

    # ---- bus events ------------------------------------------------------------------------------
    def _on_tpdo(self, j: Drive, m: Any) -> None:
        with self._cond:
            j.statusword = int(m.map[0].raw)
            j.counts = int(m.map[1].raw)
            j.t_rx = time.monotonic()
            self._cond.notify_all()

    def _on_heartbeat(self, j: Drive, state: int) -> None:
        j.last_heartbeat = time.monotonic()
        if state == 0 and self._fault is None and not self._closing.is_set():  # boot-up: it reset
            self._set_fault(HeartbeatLostError(f"cia402-can: drive {j.name} rebooted (boot-up message); "
                                               "every joint halted", joint=j.index + 1, node_id=j.node.id))

    def _on_emcy(self, j: Drive, err: Any) -> None:
        if err.code == 0:
            return
        self._stats["emcy"] += 1
        self._set_fault(DriveFaultError(
            f"cia402-can: drive {j.name} EMCY 0x{err.code:04X} ({error_text(err.code)}, error register "
            f"0x{err.register:02X}); every joint halted", joint=j.index + 1, node_id=j.node.id,
            code=err.code))

    def _watch(self) -> None:
        o = self.options
        timeout = (o.heartbeat_timeout_ms or max(5 * o.heartbeat_ms, 500)) / 1000.0
        period = min(0.02, timeout / 4)
        last = time.monotonic()
        suspects: set[int] = set()
        while not self._closing.wait(period):
            now = time.monotonic()
            starved, last = now - last > period + 0.1, now
            if starved:  # this process did not run for a while: let the bus thread catch up first
                suspects.clear()
                continue
            for j in self._joints:
                if now - j.last_heartbeat <= timeout:
                    suspects.discard(j.index)
                elif j.index not in suspects:  # silent on two consecutive looks: lost
                    suspects.add(j.index)
                elif self._fault is None:
                    self._set_fault(HeartbeatLostError(
                        f"cia402-can: no heartbeat from drive {j.name} for {timeout * 1000:.0f} ms "
                        "(power, cable, bus-off?); every joint halted", joint=j.index + 1, node_id=j.node.id))

    def _set_fault(self, exc: RobotFaultError) -> None:
        with self._cond:
            if self._fault is not None:
                return
            self._fault = exc
            self._halt_sent = False
            self._halt_tried.clear()
            self._cond.notify_all()
        log.error("%s", exc)
        try:
            self._halt_all()
            self._halt_sent = True
        except Exception:  # the fault is what is reported
            log.exception("halt after a fault")
        finally:
            self._halt_tried.set()

    def _raise_fault(self) -> None:
        f = self._fault
        if f is not None:
            if outcome_of(f) is None:  # the first time it is raised: on the caller's thread
                with_stop_outcome(f, self._halt_outcome())
            raise f

    def _halt_outcome(self) -> str:
        """Whether the halt after the fault holds: SYNC read-backs until every drive answers in
        Fault or halted at standstill (target reached, SW bit 10), for ``STOP_CONFIRM_S``."""
        with self._cond:  # the fault's thread is sending it (under this lock: wait releases it)
            end = time.monotonic() + STOP_CONFIRM_S
            while not self._halt_tried.is_set() and time.monotonic() < end:
                self._cond.wait(0.02)
        if not self._halt_sent or self._network is None:
            return STOP_NOT_SENT
        return self._confirm_halt()

    def _halt_and_confirm(self) -> str:
        """Halt every drive (a move timeout, no fault) and read back whether it holds."""
        try:
            self._halt_all()
        except Exception:
            log.exception("halt after a move timeout")
            return STOP_NOT_SENT
        return self._confirm_halt()

    def _confirm_halt(self) -> str:
        """SYNC read-backs until every drive answers in Fault or halted at standstill (target
        reached, SW bit 10), for ``STOP_CONFIRM_S``: confirmed, else sent."""
        if self._network is None:
            return STOP_SENT
        end = time.monotonic() + STOP_CONFIRM_S
        while True:
            with self._cond:
                t0 = time.monotonic()
                try:
                    self._network.sync.transmit()
                except Exception:
                    return STOP_SENT
                deadline = t0 + self.options.pdo_timeout_s
                while not all(j.t_rx >= t0 for j in self._joints):
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if all(j.t_rx >= t0 and (state_of(j.statusword) == "fault"
                                         or j.statusword & SW_TARGET_REACHED) for j in self._joints):
                    return STOP_CONFIRMED
            if time.monotonic() > end:
                return STOP_SENT
            time.sleep(0.01)

    # ---- PDO I/O ------------------------------------------------------------------------------------
    def _rpdo(self, j: Drive, cw: int, target: int) -> None:
        with self._lock:
            r = j.node.rpdo[1]
            r.map[0].raw = cw
            r.map[1].raw = target
            r.transmit()

    def _halt_all(self) -> None:
        """Controlword bit 8 (halt) to every drive, back to back, holding each one's target."""
        with self._lock:
            for j in self._joints:
                self._rpdo(j, CW_ENABLE | CW_CHANGE_IMMEDIATELY | CW_HALT, j.target)

    def _snapshot(self) -> tuple[list[int], list[int], float]:
        """One SYNC, every drive's TPDO1 sampled on it: (statuswords, counts, host time)."""
        assert self._network is not None
        for _attempt in range(3):
            with self._cond:
                t0 = time.monotonic()
                self._network.sync.transmit()
                self._stats["syncs"] += 1
                deadline = t0 + self.options.pdo_timeout_s
                while not all(j.t_rx >= t0 for j in self._joints):
                    left = deadline - time.monotonic()
                    if left <= 0 or self._fault is not None:
                        break
                    self._cond.wait(left)
                self._raise_fault()
                if all(j.t_rx >= t0 for j in self._joints):
                    return [j.statusword for j in self._joints], [j.counts for j in self._joints], t0
            self._stats["sync_retries"] += 1
        missing = [j for j in self._joints if j.t_rx < t0]
        self._set_fault(HeartbeatLostError(
            f"cia402-can: no TPDO after SYNC from drive {', '.join(j.name for j in missing)} within "
            f"{self.options.pdo_timeout_s:g} s (three SYNCs): power, cable, bus-off?; every joint halted",
            joint=missing[0].index + 1, node_id=missing[0].node.id))
        self._raise_fault()
        raise AssertionError("unreachable")  # pragma: no cover

    def _check_words(self, sws: list[int]) -> None:
        for j, sw in zip(self._joints, sws, strict=True):
            if state_of(sw) in FAULTED or sw & SW_FOLLOWING_ERROR:
                try:
                    code = int(j.node.sdo[0x603F].raw)
                except Exception:
                    code = None
                text = error_text(code) if code else ("following error" if sw & SW_FOLLOWING_ERROR
                                                      else "fault")
                self._set_fault(DriveFaultError(
                    f"cia402-can: drive {j.name} in {state_of(sw).replace('_', ' ')} "
                    f"(statusword 0x{sw:04X}, error 0x{code or 0:04X} {text}); every joint halted",
                    joint=j.index + 1, node_id=j.node.id, code=code))
                self._raise_fault()
            if state_of(sw) != "operation_enabled":
                self._halt_all()
                raise RobotFaultError(f"cia402-can: drive {j.name} left operation enabled (now "
                                      f"{state_of(sw).replace('_', ' ')}); every joint halted",
                                      device=self.name)

    # ---- reads ------------------------------------------------------------------------------------
    def _status_internal(self) -> RobotStatus:
        if self._fault is not None:
            return RobotStatus(enabled=False, moving=False, error=True, error_code=self._fault.code,
                               error_text=str(self._fault), mode="fault")
        sws, _, _ = self._snapshot()
        states = [state_of(s) for s in sws]
        enabled = all(s == "operation_enabled" for s in states)
        moving = not all(s & SW_TARGET_REACHED for s in sws)
        err = any(s in FAULTED for s in states)
        return RobotStatus(enabled=enabled, moving=moving and enabled, error=err,
                           error_text="; ".join(f"{j.name}: {s}" for j, s in
                                                zip(self._joints, states, strict=True)
                                                if s != "operation_enabled"), mode="profile position")

    def _joints_of(self, counts: list[int]) -> NDArray[np.float64]:
        return np.array([j.to_rad(c) for j, c in zip(self._joints, counts, strict=True)])

    def _read_joints_internal(self) -> JointSample:
        _, counts, t0 = self._snapshot()
        return JointSample(self._joints_of(counts), t_monotonic_s=t0)

    def _read_pose_internal(self) -> PoseSample:
        return self._read_pose_and_joints_internal()[0]

    def _read_pose_and_joints_internal(self) -> tuple[PoseSample, JointSample]:
        """One SYNC: the joints from its TPDOs and the pose through the arm's kinematics from the
        same counts."""
        js = self._read_joints_internal()
        return PoseSample(self.kin.fk(js.joints_rad), t_monotonic_s=js.t_monotonic_s), js

    def read_state(self) -> dict[str, Any]:
        """Per drive: state, statusword, position counts (for ``robcal robot read``)."""
        self._require_open()
        sws, counts, _ = self._snapshot()
        return {j.name: {"state": state_of(s), "statusword": f"0x{s:04X}", "counts": c}
                for j, s, c in zip(self._joints, sws, counts, strict=True)}

    def link_stats(self) -> dict[str, Any]:
        return dict(self._stats)

    # ---- moves --------------------------------------------------------------------------------------
    def _check_limits(self, q: NDArray[np.float64], what: str) -> None:
        for i, v in enumerate(q):
            lo, hi = self.limits_rad[i]
            if not lo <= v <= hi:
                raise SafetyError(f"cia402-can: {what}: joint A{i + 1} {math.degrees(v):.3f}° outside its "
                                  f"limits [{math.degrees(lo):.1f}°, {math.degrees(hi):.1f}°]")

    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        self._raise_fault()
        q0 = self._read_joints_internal().joints_rad
        start = self.kin.fk(q0)
        try:
            q1 = self.kin.ik(target, q0)
        except Exception as exc:
            raise SafetyError(f"cia402-can: target not reachable by the {self.kin.name} model: "
                              f"{exc}") from exc
        self._check_limits(q1, "inverse kinematics of the target")
        # the joint move's path is not straight: check points along it against the envelope
        for s in np.linspace(0.0, 1.0, 21)[1:-1]:
            self.envelope.check_point(self.kin.fk(q0 + s * (q1 - q0)).translation_mm,
                                      what=f"the joint-space path at {s:.0%}")
        dist = float(np.linalg.norm(target.translation_mm - start.translation_mm))
        ang = float(np.linalg.norm(_rotvec(start.rotation.T @ target.rotation)))
        duration = max(dist / speed_mm_s, ang / self.envelope.max_angular_speed_rad_s, 1e-3)
        speed = float(np.abs(q1 - q0).max()) / duration
        speed = min(max(speed, 1e-4), self.envelope.max_joint_speed_rad_s, *self._joint_speed_caps())
        self._move(q1, speed, timeout_s)

    def _joint_speed_caps(self) -> list[float]:
        caps = [float(v) for v in self.kin.max_joint_speed_rad_s if v > 0]
        return caps or [math.inf]

    def _move_joints_internal(self, q_rad: NDArray[np.float64], speed_rad_s: float,
                              accel_rad_s2: float | None, timeout_s: float) -> None:
        self._raise_fault()
        self._check_limits(q_rad, "joint target")
        self._move(q_rad, min(speed_rad_s, *self._joint_speed_caps()), timeout_s, accel_rad_s2)

    def _move(self, q1: NDArray[np.float64], speed: float, timeout_s: float,
              accel_rad_s2: float | None = None) -> None:
        o = self.options
        _, counts0, _ = self._snapshot()
        q0 = self._joints_of(counts0)
        dq = np.abs(q1 - q0)
        acc = accel_rad_s2 or math.radians(o.accel_deg_s2)
        big = float(dq.max())
        targets = [j.to_counts(float(v)) for j, v in zip(self._joints, q1, strict=True)]
        for j, t in zip(self._joints, targets, strict=True):
            j.target = t
        self._stats["moves"] += 1
        if big < 1e-12:
            return
        for j, d in zip(self._joints, dq, strict=True):
            share = max(float(d) / big, 1e-3)  # time-synchronised: every joint's profile scaled
            v = max(1, round(speed * share * j.per_rad()))
            a = max(1, round(acc * share * j.per_rad()))
            j.sdo("profile velocity", lambda j=j, v=v: setattr(j.node.sdo[0x6081], "raw", v))
            j.sdo("profile acceleration", lambda j=j, a=a: setattr(j.node.sdo[0x6083], "raw", a))
            j.sdo("profile deceleration", lambda j=j, a=a: setattr(j.node.sdo[0x6084], "raw", a))
        expected = big / speed + speed / acc
        deadline = time.monotonic() + timeout_s
        cw = CW_ENABLE | CW_CHANGE_IMMEDIATELY
        for j, t in zip(self._joints, targets, strict=True):
            self._rpdo(j, cw, t)
        for j, t in zip(self._joints, targets, strict=True):
            self._rpdo(j, cw | CW_NEW_SETPOINT, t)
        acked = [False] * len(self._joints)
        sent = time.monotonic()
        while not all(acked):
            sws, _, _ = self._snapshot()
            self._check_words(sws)
            for i, sw in enumerate(sws):
                acked[i] = acked[i] or bool(sw & SW_SETPOINT_ACK)
            if all(acked):
                break
            now = time.monotonic()
            if now > deadline:
                late = [j.name for j, a in zip(self._joints, acked, strict=True) if not a]
                raise with_stop_outcome(DeviceTimeoutError(
                    f"cia402-can: set-point not acknowledged by drive {', '.join(late)}; every joint "
                    "halted"), self._halt_and_confirm())
            if now - sent > o.ack_timeout_s:  # a lost RPDO: the edge again
                for j, t, a in zip(self._joints, targets, acked, strict=True):
                    if not a:
                        self._stats["setpoint_resends"] += 1
                        self._rpdo(j, cw, t)
                        self._rpdo(j, cw | CW_NEW_SETPOINT, t)
                sent = now
            time.sleep(o.poll_s / 4)
        for j, t in zip(self._joints, targets, strict=True):
            self._rpdo(j, cw, t)
        log.debug("move of %.4f rad at %.4f rad/s, expected %.2f s (drive time)", big, speed, expected)
        sent = time.monotonic()
        while True:
            sws, counts, _ = self._snapshot()
            self._check_words(sws)
            reached = all(sw & SW_TARGET_REACHED for sw in sws)
            acks = any(sw & SW_SETPOINT_ACK for sw in sws)
            if reached and not acks and all(abs(c - t) <= o.position_window_counts
                                            for c, t in zip(counts, targets, strict=True)):
                return
            now = time.monotonic()
            if now > deadline:
                raise with_stop_outcome(DeviceTimeoutError(
                    f"cia402-can: the move did not finish within {timeout_s:g} s; every joint halted"),
                    self._halt_and_confirm())
            if acks and now - sent > o.ack_timeout_s:  # a lost falling edge of bit 4: again
                for j, t, sw in zip(self._joints, targets, sws, strict=True):
                    if sw & SW_SETPOINT_ACK:
                        self._stats["setpoint_resends"] += 1
                        self._rpdo(j, cw, t)
                sent = now
            time.sleep(o.poll_s)

    def _stop_internal(self) -> None:
        if self._network is not None:
            self._halt_all()


def _rotvec(r: NDArray[np.float64]) -> NDArray[np.float64]:
    from robcal.geometry import log_so3

    return np.asarray(log_so3(r))
