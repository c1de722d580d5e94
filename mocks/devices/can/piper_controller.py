"""The AgileX PiPER's onboard controller on a python-can bus, moving the simulated arm.

The frames (AgileX piper_sdk, protocol V2; standard 11-bit ids, 8 data bytes, integers
big-endian):

- in: **0x150** motion control 1 (byte 0: 0x01 emergency stop, 0x02 resume); **0x151** mode
  control (byte 0 control mode, 0x01 = CAN command; byte 1 move mode 0x00 MOVE P, 0x01 MOVE J,
  0x02 MOVE L; byte 2 speed 0..100 %); **0x152/0x153/0x154** Cartesian target X, Y / Z, RX /
  RY, RZ (int32, 0.001 mm and 0.001°), the move starts when 0x154 arrives; **0x155/0x156/0x157**
  joint targets J1..J6 (int32, 0.001°), the move starts on 0x157; **0x471** motor enable
  (byte 0 motor 1..6 or 7 = all, byte 1 0x01 disable, 0x02 enable);
- out, every ``feedback_ms`` of wall time: **0x2A1** status (control mode, arm status, move
  mode, teach status, motion status 0x00 arrived / 0x01 moving, trajectory number, error code
  u16), **0x2A2–0x2A4** the flange pose (X, Y / Z, RX / RY, RZ), **0x2A5–0x2A7** the joints;
  every 10th cycle **0x261–0x266** each joint driver's low-speed report (voltage u16 0.1 V,
  driver / motor temperature, status bits with bit 6 = enabled, current u16).

The Euler angles RX, RY, RZ follow ``euler``: ``extrinsic_xyz`` (R = Rz(RZ)·Ry(RY)·Rx(RX), the
convention of piper_sdk's forward-kinematics helper) or ``intrinsic_xyz`` (R = Rx·Ry·Rz); which
one the real controller uses is not documented, so the mock can play either. Motion: a
smooth joint-space profile on the cell's clock (MOVE L interpolates the pose), at the speed
percentage of ``full_speed_deg_s`` per joint. The mock reads the frames with ``struct`` and
does not import the driver.

**Faults** (``cell.faults``, target "robot"): ``piper_fault`` (params ``status`` the arm status
code, default 0x07 collision; ``when = "moving"``): the arm stops, status and error code stay
set until a resume (0x150 0x02); ``can_drop`` (counted: the next frames into the mock are
lost); ``bus_off`` (window: nothing in, nothing out). ``control_log`` records the emergency
stop, resume and motor enable/disable frames that arrived (and whether the arm was moving).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from typing import Any

import can
import numpy as np
from scipy.spatial.transform import Rotation

from robcal.geometry import Pose
from robcal.tomlcheck import Option, Reader, read_options

log = logging.getLogger(__name__)

EULER = {"extrinsic_xyz": "xyz", "intrinsic_xyz": "XYZ"}
ARM_STATUS_NORMAL, ARM_STATUS_ESTOP, ARM_STATUS_NO_SOLUTION, ARM_STATUS_LIMIT = 0x00, 0x01, 0x02, 0x04


def pose_to_values(pose: Pose, euler: str) -> list[int]:
    """X, Y, Z (0.001 mm), RX, RY, RZ (0.001°) as the controller reports them."""
    rx, ry, rz = Rotation.from_matrix(pose.rotation).as_euler(EULER[euler], degrees=True)
    return [round(v * 1000.0) for v in (*pose.translation_mm, rx, ry, rz)]


def values_to_pose(v: list[int], euler: str) -> Pose:
    r = Rotation.from_euler(EULER[euler], [x / 1000.0 for x in v[3:]], degrees=True).as_matrix()
    return Pose(r, np.array([x / 1000.0 for x in v[:3]]))


class PiperMock:
    """The PiPER controller: a python-can bus, a receive thread and a feedback/motion thread."""

    def __init__(self, cell: Any, bus: dict[str, Any], *, euler: str = "extrinsic_xyz",
                 feedback_ms: float = 5.0, full_speed_deg_s: float = 180.0) -> None:
        if euler not in EULER:
            raise ValueError(f"euler must be one of {', '.join(EULER)}, not {euler!r}")
        self.cell = cell
        self.bus_kwargs = dict(bus)
        self.euler = euler
        self.feedback_s = feedback_ms / 1000.0
        self.full_speed = math.radians(full_speed_deg_s)
        self.lock = threading.RLock()
        self.ctrl_mode = 0x00
        self.move_mode = 0x01
        self.speed_pct = 50
        self.enabled = False
        self.arm_status = ARM_STATUS_NORMAL
        self.err_code = 0
        self.trajectory = 0
        self._cart = [0] * 6
        self._joint = [0] * 6
        self._plan: tuple[Any, float, float] | None = None  # (path(s) -> q, t0, duration)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._error: BaseException | None = None
        self.bus: can.BusABC | None = None
        self.dropped = 0
        self.received = 0
        #: the control frames taken, in order: ("estop" | "resume" | "enable" | "disable", moving)
        self.control_log: list[tuple[str, bool]] = []

    # ---- life cycle ----------------------------------------------------------------------
    def start(self) -> PiperMock:
        self.bus = can.Bus(**self.bus_kwargs)
        for target, name in ((self._rx_loop, "piper-rx"), (self._tick_loop, "piper-tick")):
            t = threading.Thread(target=self._guard, args=(target,), name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self.bus is not None:
            self.bus.shutdown()

    def __enter__(self) -> PiperMock:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def check(self) -> None:
        if self._error is not None:
            raise self._error

    def _guard(self, fn: Any) -> None:
        try:
            fn()
        except BaseException as exc:  # stored, re-raised by check()
            if not self._stop.is_set():
                log.exception("PiPER mock failed")
                self._error = exc

    # ---- receive -------------------------------------------------------------------------
    def _off(self) -> bool:
        return self.cell.faults.active("robot", "bus_off") is not None

    def _rx_loop(self) -> None:
        assert self.bus is not None
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None or msg.is_extended_id or msg.is_remote_frame or len(msg.data) != 8:
                continue
            if self._off() or self.cell.faults.take("robot", "can_drop") is not None:
                self.dropped += 1
                continue
            self.received += 1
            with self.lock:
                self._on_frame(msg.arbitration_id, bytes(msg.data))

    def _on_frame(self, can_id: int, d: bytes) -> None:
        if can_id == 0x150 and d[0] in (0x01, 0x02):
            self.control_log.append(("estop" if d[0] == 0x01 else "resume", self._plan is not None))
        elif can_id == 0x471 and d[0] in (7, 0xFF) and d[1] in (0x01, 0x02):
            self.control_log.append(("enable" if d[1] == 0x02 else "disable", self._plan is not None))
        if can_id == 0x150:
            if d[0] == 0x01:
                self._plan = None
                self.arm_status = ARM_STATUS_ESTOP
            elif d[0] == 0x02:
                self.arm_status, self.err_code = ARM_STATUS_NORMAL, 0
        elif can_id == 0x151:
            self.ctrl_mode, self.move_mode, self.speed_pct = d[0], d[1], max(1, min(100, d[2]))
        elif can_id == 0x471:
            if d[0] in (7, 0xFF):
                self.enabled = d[1] == 0x02
        elif 0x152 <= can_id <= 0x154:
            k = 2 * (can_id - 0x152)
            self._cart[k:k + 2] = struct.unpack(">ii", d)
            if can_id == 0x154:
                self._start_cartesian()
        elif 0x155 <= can_id <= 0x157:
            k = 2 * (can_id - 0x155)
            self._joint[k:k + 2] = struct.unpack(">ii", d)
            if can_id == 0x157:
                self._start(np.radians(np.array(self._joint) / 1000.0), None)

    def _ready(self) -> bool:
        return self.ctrl_mode == 0x01 and self.enabled and self.arm_status == ARM_STATUS_NORMAL

    def _start_cartesian(self) -> None:
        target = values_to_pose(self._cart, self.euler)
        kin = self.cell.robot.nominal
        try:
            q = kin.ik(target, self.cell.robot.joints_rad)
        except Exception:
            self.arm_status = ARM_STATUS_NO_SOLUTION
            return
        self._start(q, target if self.move_mode == 0x02 else None)

    def _start(self, q1: np.ndarray, line_to: Pose | None) -> None:
        if not self._ready():
            return
        kin = self.cell.robot.nominal
        if not kin.within_limits(q1):
            self.arm_status = ARM_STATUS_LIMIT
            return
        q0 = self.cell.robot.joints_rad
        speed = self.full_speed * self.speed_pct / 100.0
        duration = max(float(np.abs(q1 - q0).max()) / speed * 1.5, 1e-3)  # smoothstep peak = 1.5×
        if line_to is None:
            def path(s: float) -> np.ndarray:
                return q0 + s * (q1 - q0)
        else:
            p0 = kin.fk(q0)
            rv = Rotation.from_matrix(p0.rotation.T @ line_to.rotation).as_rotvec()

            def path(s: float) -> np.ndarray:
                r = p0.rotation @ Rotation.from_rotvec(s * rv).as_matrix()
                t = p0.translation_mm + s * (line_to.translation_mm - p0.translation_mm)
                return kin.ik(Pose(r, t), self.cell.robot.joints_rad) if s < 1.0 else q1
        self.trajectory = (self.trajectory + 1) % 256
        self._plan = (path, self.cell.clock.now(), duration)

    # ---- motion and feedback ------------------------------------------------------------------
    def _tick_loop(self) -> None:
        n = 0
        while not self._stop.wait(self.feedback_s):
            with self.lock:
                self._advance()
                frames = self._feedback()
                if n % 10 == 0:  # the drivers' low-speed reports: 24.0 V, 35/30 °C, enabled bit, 0 A
                    frames += [(0x261 + j, struct.pack(">HhbBH", 240, 35, 30, 0x40 if self.enabled else 0, 0))
                               for j in range(6)]
            n += 1
            if self._off():
                continue
            assert self.bus is not None
            for can_id, data in frames:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _advance(self) -> None:
        if self._plan is None:
            return
        f = self.cell.faults
        pending = f.pending("robot", "piper_fault")
        if pending and f.take("robot", "piper_fault") is not None:
            self._plan = None
            self.arm_status = int(pending[0].params.get("status", 0x07))
            self.err_code = int(pending[0].params.get("code", 0))
            return
        path, t0, duration = self._plan
        s = min((self.cell.clock.now() - t0) / duration, 1.0)
        smooth = s * s * (3.0 - 2.0 * s)
        try:
            self.cell.robot.set_joints(path(smooth))
        except Exception:
            self._plan = None
            self.arm_status = ARM_STATUS_LIMIT
            return
        if s >= 1.0:
            self._plan = None

    def _feedback(self) -> list[tuple[int, bytes]]:
        q = self.cell.robot.joints_rad
        pose = self.cell.robot.flange_nominal()
        pv = pose_to_values(pose, self.euler)
        jv = [round(math.degrees(v) * 1000.0) for v in q]
        status = struct.pack(">BBBBBBH", self.ctrl_mode, self.arm_status, self.move_mode, 0,
                             0x01 if self._plan is not None else 0x00, self.trajectory, self.err_code)
        frames = [(0x2A1, status)]
        frames += [(0x2A2 + k, struct.pack(">ii", pv[2 * k], pv[2 * k + 1])) for k in range(3)]
        frames += [(0x2A5 + k, struct.pack(">ii", jv[2 * k], jv[2 * k + 1])) for k in range(3)]
        return frames


#: what each key of ``[mock.piper_can]`` takes
PIPER_OPTIONS = {"euler": Option("string"), "feedback_ms": Option("number", min=0.0, min_open=True),
                 "full_speed_deg_s": Option("number", min=0.0, min_open=True)}


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory: the PiPER controller on the driver's bus, or for a dry-run
    (``request.loopback``) on a host-local udp_multicast bus (as the CiA 402 mock)."""
    from robcal.mocks.devices.can.cia402_arm import LOOPBACK_GROUP, free_udp_port
    from robcal.mocks.serve import RunningMock

    own = read_options(Reader(table, request.where, request.file), PIPER_OPTIONS)
    opts = request.driver_options
    overrides: dict[str, Any] = {}
    if request.loopback:
        port = free_udp_port()
        bus: dict[str, Any] = {"interface": "udp_multicast", "channel": LOOPBACK_GROUP, "port": port}
        overrides = {"interface": "udp_multicast", "channel": LOOPBACK_GROUP, "bus": {"port": port}}
    else:
        bus = {"interface": opts.get("interface", "virtual"), "channel": opts.get("channel", "robcal"),
               **opts.get("bus", {})}
    euler = own.get("euler", str(opts.get("euler", "extrinsic_xyz")))
    feedback_ms = own.get("feedback_ms", 5.0)
    full_speed = own.get("full_speed_deg_s", 180.0)
    try:
        mock = PiperMock(cell, bus, euler=euler, feedback_ms=feedback_ms,
                         full_speed_deg_s=full_speed).start()
    except (TypeError, ValueError) as exc:
        raise request.error(str(exc)) from exc
    address = {"interface": bus["interface"], "channel": bus["channel"], "controller": "PiPER (mock)"}
    return RunningMock(address=address, driver_options=overrides, close=mock.stop, check=mock.check,
                       text=f"PiPER controller on {bus['interface']} {bus['channel']}", device=mock)
