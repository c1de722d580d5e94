"""The ``cia402-can`` robot driver: an arm whose joints are CiA 402 drives on one CAN bus.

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

Why one module of ~730 lines: one class, the Robot side of six drives that share one bus, one
SYNC clock and one fault path (a fault on any drive halts all of them); the options, the
state-machine decoding and the typed faults at its top are what that class needs.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from numpy.typing import NDArray

from robcal.drivers.options import check_numbers, non_negative, options_from_table, positive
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
from robcal.kinematics import Kinematics, nominal

log = logging.getLogger(__name__)

GENERIC_EDS = "cia402_generic.eds"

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
STOP_CONFIRM_S = 1.0  # after a fault: how long SYNC reads wait for every drive halted (wall s)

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


_LISTS = ("node_ids", "counts_per_rev", "sign", "zero_counts", "joint_limits_deg", "dh_a_mm",
          "dh_alpha_deg", "dh_d_mm", "dh_theta_deg")


@dataclass(frozen=True)
class Cia402Options:
    """Options of ``driver = "cia402-can"`` (docs/can.md has the table with units)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    bus: dict[str, Any] | None = None
    model: str = ""
    dh_a_mm: list[float] | None = None
    dh_alpha_deg: list[float] | None = None
    dh_d_mm: list[float] | None = None
    dh_theta_deg: list[float] | None = None
    node_ids: list[int] | None = None
    counts_per_rev: list[float] | None = None
    sign: list[int] | None = None
    zero_counts: list[int] | None = None
    joint_limits_deg: list[list[float]] | None = None
    max_joint_speed_deg_s: float = non_negative(0.0)
    accel_deg_s2: float = positive(90.0)
    eds: str = ""
    heartbeat_ms: int = 50
    heartbeat_timeout_ms: int = non_negative(0)
    heartbeat_consumer: bool = True
    master_node_id: int = 127
    master_heartbeat_ms: int = non_negative(0)
    consumer_heartbeat_ms: int = non_negative(0)
    sdo_timeout_s: float = positive(0.5)
    pdo_timeout_s: float = positive(0.3)
    state_timeout_s: float = positive(2.0)
    ack_timeout_s: float = positive(0.2)
    poll_s: float = positive(0.01)
    position_window_counts: int = non_negative(20)

    def __post_init__(self) -> None:
        if not self.model and self.dh_a_mm is None:
            raise ValueError("option 'model' (a robot model robcal knows) or the DH parameters "
                             "dh_a_mm, dh_alpha_deg, dh_d_mm, dh_theta_deg are required")
        if self.counts_per_rev is None:
            raise ValueError("option 'counts_per_rev' is required (encoder counts per joint "
                             "revolution, one per joint, gear included)")
        check_numbers(self)
        if not 1 <= self.heartbeat_ms <= 65535:
            raise ValueError(f"heartbeat_ms must be 1..65535, not {self.heartbeat_ms}")
        if self.bitrate <= 0:
            raise ValueError(f"bitrate must be > 0, not {self.bitrate}")
        if not 1 <= self.master_node_id <= 127:
            raise ValueError(f"master_node_id must be 1..127, not {self.master_node_id}")
        if self.master_heartbeat_ms > 65535 or self.consumer_heartbeat_ms > 65535:
            raise ValueError("master_heartbeat_ms and consumer_heartbeat_ms must be at most 65535")

    @property
    def master_period_ms(self) -> int:
        """The master's producer heartbeat period (ms)."""
        return self.master_heartbeat_ms or self.heartbeat_ms

    @property
    def consumer_ms(self) -> int:
        """The consumer heartbeat time written to each drive (ms): the master silent this long
        is a heartbeat event there (default 10 periods, at least 1 s: a busy PC must not trip
        it)."""
        return self.consumer_heartbeat_ms or max(10 * self.master_period_ms, 1000)


def _numbers(v: Any, n: int, key: str, *, kind: type = float) -> list[Any]:
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"option {key!r} must be a list of {n} numbers, got {v!r}")
    if kind is int and not all(float(x).is_integer() for x in v):
        raise ConfigError(f"option {key!r} must be a list of {n} integers, got {v!r}")
    return [kind(x) for x in v]


def kinematics_from(o: Cia402Options) -> Kinematics:
    """The arm's model: ``model`` by name, or the DH parameters (standard DH, mm and degrees;
    joint limits then required)."""
    if o.dh_a_mm is None:
        try:
            return nominal(o.model)
        except ValueError as exc:
            raise ConfigError(f"option 'model': {exc}") from exc
    n = len(o.dh_a_mm)
    a = _numbers(o.dh_a_mm, n, "dh_a_mm")
    alpha = np.radians(_numbers(o.dh_alpha_deg, n, "dh_alpha_deg"))
    d = _numbers(o.dh_d_mm, n, "dh_d_mm")
    theta = np.radians(_numbers(o.dh_theta_deg, n, "dh_theta_deg"))
    if o.joint_limits_deg is None or o.max_joint_speed_deg_s <= 0:
        raise ConfigError("a DH model needs 'joint_limits_deg' and 'max_joint_speed_deg_s'")
    lim = np.radians(np.array([_numbers(p, 2, "joint_limits_deg") for p in o.joint_limits_deg]))
    return Kinematics.from_dh(o.model or "dh", a, list(alpha), d, list(theta), lim,
                              np.full(n, math.radians(o.max_joint_speed_deg_s)))


@dataclass
class _Joint:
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


class Cia402Robot(Robot):
    """The ``cia402-can`` back-end; see the module docstring."""

    name = "cia402-can"

    def __init__(self, options: Cia402Options, *, envelope: SafetyEnvelope | None = None) -> None:
        super().__init__(envelope)
        self.options = o = options
        self.kin = kinematics_from(o)
        n = self.kin.n_joints
        self.node_ids = _numbers(o.node_ids if o.node_ids is not None else list(range(1, n + 1)), n,
                                 "node_ids", kind=int)
        if len(set(self.node_ids)) != n or not all(1 <= i <= 127 for i in self.node_ids):
            raise ConfigError(f"option 'node_ids' must be {n} different ids 1..127, got {self.node_ids}")
        if o.heartbeat_consumer and o.master_node_id in self.node_ids:
            raise ConfigError(f"option 'master_node_id' = {o.master_node_id} is a drive's node id "
                              f"({self.node_ids}); the master's heartbeat needs an id of its own")
        self.cpr = _numbers(o.counts_per_rev, n, "counts_per_rev")
        if not all(c > 0 for c in self.cpr):
            raise ConfigError("option 'counts_per_rev': every value must be > 0")
        self.signs = _numbers(o.sign if o.sign is not None else [1] * n, n, "sign", kind=int)
        if not all(s in (1, -1) for s in self.signs):
            raise ConfigError(f"option 'sign' must hold 1 or -1 per joint, got {self.signs}")
        self.zeros = _numbers(o.zero_counts if o.zero_counts is not None else [0] * n, n, "zero_counts",
                              kind=int)
        if o.joint_limits_deg is not None:
            if not isinstance(o.joint_limits_deg, list) or len(o.joint_limits_deg) != n:
                raise ConfigError(f"option 'joint_limits_deg' must be {n} [min, max] pairs")
            lim = np.radians(np.array([_numbers(p, 2, "joint_limits_deg") for p in o.joint_limits_deg]))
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
        self._joints: list[_Joint] = []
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
        types: dict[str, tuple[type, ...]] = {k: (list,) for k in _LISTS}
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
                self._joints.append(_Joint(i, node, self.cpr[i], self.signs[i], self.zeros[i],
                                           float(self.limits_rad[i, 0]), float(self.limits_rad[i, 1])))
            for j in self._joints:
                self._setup(j)
            for j in self._joints:
                j.node.nmt.state = "OPERATIONAL"
            time.sleep(0.01)
            for j in self._joints:
                self._enable(j)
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

    def _sdo(self, j: _Joint, what: str, fn: Any) -> Any:
        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            raise ConfigError(f"cia402-can: drive {j.name} refused {what}: SDO abort 0x{exc.code:08X} "
                              f"({exc})") from exc
        except canopen.SdoCommunicationError as exc:
            raise DeviceTimeoutError(f"cia402-can: drive {j.name} does not answer SDO ({what}): {exc}; "
                                     "check node id, bitrate and wiring") from exc

    def _setup(self, j: _Joint) -> None:
        o, node = self.options, j.node
        node.nmt.state = "PRE-OPERATIONAL"
        sdo = node.sdo

        def write(index: int, sub: int | None, value: int, what: str) -> None:
            var = sdo[index] if sub is None else sdo[index][sub]
            self._sdo(j, f"{what} (0x{index:04X}) = {value}", lambda: setattr(var, "raw", value))

        write(0x6060, None, 1, "profile-position mode")
        write(0x1017, None, o.heartbeat_ms, "producer heartbeat time")
        if o.heartbeat_consumer:
            self._setup_consumer(j)
        write(0x6067, None, o.position_window_counts, "position window")
        lo, hi = sorted((j.to_counts(j.lo_rad), j.to_counts(j.hi_rad)))
        write(0x607D, 1, lo, "software position limit min")
        write(0x607D, 2, hi, "software position limit max")
        acc = max(1, round(math.radians(o.accel_deg_s2) * j.per_rad()))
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
        self._sdo(j, "the PDO mapping", pdos)
        mode = self._sdo(j, "reading the mode display", lambda: sdo[0x6061].raw)
        if mode != 1:
            raise ConfigError(f"cia402-can: drive {j.name} shows mode {mode} after 0x6060 = 1 "
                              "(profile position not supported?)")
        node.tpdo[1].add_callback(lambda m, j=j: self._on_tpdo(j, m))
        node.nmt.add_heartbeat_callback(lambda state, j=j: self._on_heartbeat(j, state))
        node.emcy.add_callback(lambda err, j=j: self._on_emcy(j, err))
        j.last_heartbeat = time.monotonic()

    def _setup_consumer(self, j: _Joint) -> None:
        """Consumer heartbeat time 0x1016 sub 1 = the master's node id and the consumer time,
        where the drive's object dictionary offers it, and the abort connection option 0x6007 =
        1 (fault) where offered: the drive then faults and stops on its own when the master's
        heartbeat stops (robcal killed, PC hung, cable pulled). A drive without 0x1016 is
        logged and named in the identity (``heartbeat_consumer``)."""
        o, od, sdo = self.options, j.node.object_dictionary, j.node.sdo
        j.consumer = False
        if 0x1016 not in od or 1 not in getattr(od[0x1016], "subindices", {}):
            log.warning("cia402-can: drive %s: its EDS has no consumer heartbeat time 0x1016: it will "
                        "not stop on its own if robcal dies", j.name)
            return
        value = (o.master_node_id << 16) | o.consumer_ms
        try:
            sdo[0x1016][1].raw = value
        except canopen.SdoAbortedError as exc:
            if exc.code in (0x06020000, 0x06090011):  # object / sub-index does not exist
                log.warning("cia402-can: drive %s has no consumer heartbeat time 0x1016 (SDO abort "
                            "0x%08X): it will not stop on its own if robcal dies", j.name, exc.code)
                return
            raise ConfigError(f"cia402-can: drive {j.name} refused consumer heartbeat time (0x1016:1) "
                              f"= 0x{value:08X}: SDO abort 0x{exc.code:08X} ({exc})") from exc
        except canopen.SdoCommunicationError as exc:
            raise DeviceTimeoutError(f"cia402-can: drive {j.name} does not answer SDO (consumer "
                                     f"heartbeat time): {exc}") from exc
        j.consumer = True
        if 0x6007 in od and od[0x6007].writable:
            try:
                sdo[0x6007].raw = 1  # fault: the drive stops with its fault reaction
            except canopen.SdoAbortedError as exc:
                log.warning("cia402-can: drive %s refused abort connection option 0x6007 = 1: %s "
                            "(its own reaction to a heartbeat event applies)", j.name, exc)

    def _producer_stop(self) -> None:
        """Stop the master's heartbeat (close; a test's dying master)."""
        task, self._producer = self._producer, None
        if task is not None:
            try:
                task.stop()
            except Exception:  # pragma: no cover - the bus is going anyway
                log.exception("stopping the master heartbeat")

    def _enable(self, j: _Joint) -> None:
        """Walk the state machine to Operation enabled, checking each state."""
        state = state_of(self._statusword(j))
        if state in ("not_ready_to_switch_on", "fault_reaction_active"):
            # CiA 402: still in its self-test (transition 1 is the drive's own) or stopping on its
            # fault reaction: it takes no controlword until it leaves that state
            self._wait_state(j, ("switch_on_disabled", "fault", "ready_to_switch_on", "switched_on",
                                 "operation_enabled", "quick_stop_active"),
                             f"waiting in {state.replace('_', ' ')}")
            state = state_of(self._statusword(j))
        if state == "fault":
            code = self._sdo(j, "reading the error code", lambda: j.node.sdo[0x603F].raw)
            log.warning("drive %s in Fault (0x%04X %s): resetting", j.name, code, error_text(code))
            self._controlword_sdo(j, 0x00)
            self._controlword_sdo(j, CW_FAULT_RESET)
            self._wait_state(j, ("switch_on_disabled",), "fault reset")
        # the current position becomes the target before enabling: no jump
        j.target = int(self._sdo(j, "reading the position", lambda: j.node.sdo[0x6064].raw))
        self._sdo(j, "target = actual", lambda: setattr(j.node.sdo[0x607A], "raw", j.target))
        for cw, want, what in ((0x06, ("ready_to_switch_on",), "shutdown"),
                               (0x07, ("switched_on",), "switch on"),
                               (CW_ENABLE, ("operation_enabled",), "enable operation")):
            self._controlword_sdo(j, cw)
            self._wait_state(j, want, what)

    def _statusword(self, j: _Joint) -> int:
        return int(self._sdo(j, "reading the statusword", lambda: j.node.sdo[0x6041].raw))

    def _controlword_sdo(self, j: _Joint, cw: int) -> None:
        self._sdo(j, f"controlword 0x{cw:04X}", lambda: setattr(j.node.sdo[0x6040], "raw", cw))

    def _wait_state(self, j: _Joint, want: tuple[str, ...], what: str) -> None:
        deadline = time.monotonic() + self.options.state_timeout_s
        while True:
            state = state_of(self._statusword(j))
            if state in want:
                return
            if time.monotonic() > deadline:
                raise RobotFaultError(f"cia402-can: drive {j.name} did not reach {want[0].replace('_', ' ')} "
                                      f"after {what}: it is in {state.replace('_', ' ')}", device=self.name)
            time.sleep(0.005)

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

        def note(j: _Joint, what: str, exc: BaseException | str) -> None:
            line = f"{j.name}: {what}: {exc}"
            self.close_report.append(line)
            log.warning("cia402-can: closing: %s", line)

        reach: list[_Joint] = []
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
        disabled: list[_Joint] = []
        for j in reach:
            try:
                self._disable(j)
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

    def _disable(self, j: _Joint) -> None:
        state = state_of(self._statusword(j))
        if state in FAULTED:  # stopping on its fault reaction, then Fault: no command takes it
            return
        if state == "operation_enabled":  # halted: wait for standstill before taking power away
            deadline = time.monotonic() + self.options.state_timeout_s
            while not self._statusword(j) & SW_TARGET_REACHED and time.monotonic() < deadline:
                time.sleep(0.005)
            self._controlword_sdo(j, 0x07)  # disable operation: the brakes hold the arm
        self._controlword_sdo(j, 0x06)      # shutdown: Ready to switch on
        state = state_of(self._statusword(j))
        if state not in ("ready_to_switch_on", "switch_on_disabled", "fault"):
            self._controlword_sdo(j, 0x00)  # disable voltage: Switch on disabled
            state = state_of(self._statusword(j))
        if state not in ("ready_to_switch_on", "switch_on_disabled", "fault"):
            raise RobotFaultError(f"cia402-can: drive {j.name} still in {state.replace('_', ' ')} after "
                                  "shutdown and disable voltage", device=self.name)

    # ---- bus events ------------------------------------------------------------------------------
    def _on_tpdo(self, j: _Joint, m: Any) -> None:
        with self._cond:
            j.statusword = int(m.map[0].raw)
            j.counts = int(m.map[1].raw)
            j.t_rx = time.monotonic()
            self._cond.notify_all()

    def _on_heartbeat(self, j: _Joint, state: int) -> None:
        j.last_heartbeat = time.monotonic()
        if state == 0 and self._fault is None and not self._closing.is_set():  # boot-up: it reset
            self._set_fault(HeartbeatLostError(f"cia402-can: drive {j.name} rebooted (boot-up message); "
                                               "every joint halted", joint=j.index + 1, node_id=j.node.id))

    def _on_emcy(self, j: _Joint, err: Any) -> None:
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
    def _rpdo(self, j: _Joint, cw: int, target: int) -> None:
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
            self._sdo(j, "profile velocity", lambda j=j, v=v: setattr(j.node.sdo[0x6081], "raw", v))
            self._sdo(j, "profile acceleration", lambda j=j, a=a: setattr(j.node.sdo[0x6083], "raw", a))
            self._sdo(j, "profile deceleration", lambda j=j, a=a: setattr(j.node.sdo[0x6084], "raw", a))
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
