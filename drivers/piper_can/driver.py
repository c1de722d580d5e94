"""The ``piper-can`` robot driver: the AgileX PiPER's own controller over CAN.

The PiPER plans its moves itself; robcal sends targets and reads feedback (AgileX piper_sdk,
protocol V2; python-can carries the frames, whose 8-byte payloads
:mod:`robcal.drivers.piper_can.frames` packs with ``struct``: big-endian int32 in 0.001 mm and
0.001°):

- connect: the bus (``interface``, ``channel``, ``bitrate``, ``[robot.options.bus]``), a
  ``can.Notifier`` decoding the feedback (0x2A1 status, 0x2A2–0x2A4 pose, 0x2A5–0x2A7 joints,
  0x261–0x266 the drivers' status bits); the reset (0x150 0x02) only when the arm reports an
  emergency stop, a fault or teach mode (piper_sdk's ``ResetPiper``: the arm loses power and
  falls, so never sent to an arm that may be holding a pose); motors enabled (0x471 7 0x02) and
  every driver's enable bit read back (piper_sdk's ``EnablePiper``); CAN command mode (0x151);
- reads: the pose is one feedback cycle's three frames (0x2A2, 0x2A3, 0x2A4 in order after the
  call), never a mix of two cycles; the joints likewise;
- moves: 0x151 (CAN mode, MOVE L or MOVE J, speed %), then the three target frames; done when
  ``motion_status`` went to "moving" and back to "arrived" (or the arm was already there) and
  the reported pose is within ``arrive_tol_mm`` / ``arrive_tol_deg``;
- faults: an arm status other than normal (e-stop, no solution, limit, collision, …), or during a
  move a driver (0x261–0x266) reporting itself disabled, a driver error or over-current (the arm
  status can still read normal then), is a :class:`PiperFaultError`;
  feedback older than ``feedback_timeout_s`` is a :class:`~robcal.errors.ConnectionLostError`;
  stop is the emergency stop frame (0x150 0x01).
  Every fault during a move (the arm refusing the target, the move not taken, a send refused by
  the bus, the feedback gone silent, the arm's own fault, a move timeout) sends the emergency
  stop and reads the feedback back: the error ends with "stopped, confirmed" when a status frame
  after the stop shows the arm out of normal (stopped, or in its own fault) and its joints stand
  still over three feedback cycles (within ``STANDSTILL_COUNTS``), "stop sent, not confirmed"
  when no such feedback comes within ``STOP_CONFIRM_S``, "could not send the stop" when the bus
  refused the frame (:mod:`robcal.drivers.stop_outcome`, docs/robots.md). Close after a fault
  sends the emergency stop again and disables the motors (0x471 7 0x01); the next connect
  finds the arm stopped, resets and enables it.

**The Euler convention** of RX, RY, RZ is not documented by AgileX; ``euler`` chooses
``extrinsic_xyz`` (R = Rz(RZ)·Ry(RY)·Rx(RX), the convention of piper_sdk's forward-kinematics
helper; default) or ``intrinsic_xyz`` (R = Rx·Ry·Rz). A wrong choice is made visible at
connect and after every move: with ``model`` (default ``piper``) the reported pose is compared
with the model's forward kinematics of the reported joints; a rotation that disagrees by more
than ``check_tol_deg`` while the other convention agrees is a
:class:`~robcal.errors.ConfigError` that names the convention to use (the run stops at the
first pose that tells them apart: a rotation about one axis only reads the same in both).
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from robcal.drivers.options import check_numbers, options_from_table, positive
from robcal.drivers.piper_can.frames import (
    ARM_STATUS,
    ESTOP,
    EULER,
    FOC_ENABLED,
    FOC_FAULTS,
    MOTORS_OFF,
    MOTORS_ON,
    MOVE_J,
    MOVE_L,
    RESUME,
    Feedback,
    decode_pose,
    encode_joints,
    encode_pose,
    err_text,
)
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
from robcal.errors import ConfigError, ConnectionLostError, DeviceTimeoutError, RobcalError, RobotFaultError
from robcal.geometry import Pose, rotation_angle_rad
from robcal.kinematics import nominal

log = logging.getLogger(__name__)

STOP_CONFIRM_S = 1.0  # after a fault: how long the feedback is read for the arm at rest (wall s)
STANDSTILL_COUNTS = 2  # joint feedback counts (0.001°) between cycles that still mean "at rest"
ENABLE_TIMEOUT_S = 2.0  # connect: how long the drivers' enable bits are waited for (0.1 s between enables)


class PiperFaultError(RobotFaultError):
    """The PiPER reports an arm status other than normal (``code``: the status byte)."""


@dataclass(frozen=True)
class PiperOptions:
    """Options of ``driver = "piper-can"`` (docs/can.md)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    bus: dict[str, Any] | None = None
    euler: str = "extrinsic_xyz"
    model: str = "piper"
    check_tol_deg: float = positive(0.5)
    full_speed_mm_s: float = positive(200.0)
    full_speed_deg_s: float = positive(180.0)
    feedback_timeout_s: float = positive(0.5)
    start_timeout_s: float = positive(0.5)
    arrive_tol_mm: float = positive(0.01)
    arrive_tol_deg: float = positive(0.01)
    poll_s: float = positive(0.005)

    def __post_init__(self) -> None:
        if self.euler not in EULER:
            raise ValueError(f"option 'euler' must be one of {', '.join(EULER)}, not {self.euler!r}")
        check_numbers(self)


class PiperRobot(Robot):
    """The ``piper-can`` back-end; see the module docstring."""

    name = "piper-can"

    def __init__(self, options: PiperOptions, *, envelope: SafetyEnvelope | None = None) -> None:
        super().__init__(envelope)
        self.options = options
        try:
            self.kin = nominal(options.model) if options.model else None
        except ValueError as exc:
            raise ConfigError(f"option 'model': {exc}") from exc
        self.capabilities = Capabilities(
            cartesian_moves=True, joint_moves=True, streaming=False,
            native_rotation=f"euler_{options.euler}_deg", pose_resolution_mm=0.001,
            angle_resolution_rad=math.radians(0.001), joint_resolution_rad=math.radians(0.001),
            measured_pose=True, measured_joints=True, n_joints=6)
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._fb = Feedback()
        self._stats = {"moves": 0, "frames_sent": 0}
        self._faulted = False  # a fault during a move this session: close disables the motors

    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot.options]") -> PiperRobot:
        o = options_from_table(PiperOptions, options, where=where, driver="piper-can",
                               types={"bus": (dict,)})
        try:
            return cls(o, envelope=envelope)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from exc

    # ---- life cycle ---------------------------------------------------------------------------
    def _connect_internal(self) -> dict[str, str]:
        o = self.options
        kw: dict[str, Any] = {"interface": o.interface, "channel": o.channel, "bitrate": o.bitrate,
                              **(o.bus or {})}
        try:
            self._bus = can.Bus(**kw)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ConnectionLostError(f"piper-can: cannot open the CAN bus {o.interface} {o.channel!r}: "
                                      f"{exc}") from exc
        self._fb = Feedback()
        self._faulted = False
        self._notifier = can.Notifier(self._bus, [self._fb], timeout=0.05)
        try:
            st = self._wait_feedback(time.monotonic() - 1.0, max(1.0, o.feedback_timeout_s))
            if st[1] != 0x00 or st[0] == 0x02:
                # the reset drops the arm (piper_sdk's ResetPiper): only for one already stopped
                log.info("piper-can: the arm reports %s: reset (0x150 0x02), then enable",
                         ARM_STATUS.get(st[1], f"status 0x{st[1]:02X}") if st[1] else "teach mode")
                self._send(0x150, RESUME)
            self._enable()
            self._mode(MOVE_J, 10)
            q = self._read_joints_internal().joints_rad
            pose = self._read_pose_internal().base_from_flange
            self._check_convention(q, pose)
        except BaseException:
            self._shutdown()
            raise
        return {"driver": "piper-can", "bus": f"{o.interface} {o.channel}", "euler": o.euler,
                "joints_deg": ",".join(f"{v:.3f}" for v in np.degrees(q))}

    def _check_convention(self, q: NDArray[np.float64], reported: Pose) -> None:
        """The reported pose against FK of the reported joints: a wrong Euler convention shows
        as a rotation mismatch that the other convention removes."""
        if self.kin is None:
            return
        fk = self.kin.fk(q)
        dp = float(np.linalg.norm(fk.translation_mm - reported.translation_mm))
        da = math.degrees(rotation_angle_rad(fk.rotation.T @ reported.rotation))
        if da <= self.options.check_tol_deg:
            if dp > 2.0:
                log.warning("piper-can: reported position %.2f mm from the %s model's FK", dp, self.kin.name)
            return
        payloads = encode_pose(reported, self.options.euler)
        better = []
        for name in EULER:
            alt = decode_pose(payloads, name)
            if math.degrees(rotation_angle_rad(fk.rotation.T @ alt.rotation)) <= self.options.check_tol_deg:
                better.append(name)
        hint = (f"with euler = {better[0]!r} it agrees: set [robot.options].euler" if better
                else "no supported convention agrees: check the model and the joint zero positions")
        raise ConfigError(f"piper-can: the reported flange rotation differs by {da:.2f}° from the "
                          f"{self.kin.name} model's forward kinematics of the reported joints with "
                          f"euler = {self.options.euler!r}; {hint}")

    def _shutdown(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def _close_internal(self) -> None:
        """After a fault: the emergency stop once more and the motors disabled, where the bus
        still takes frames (never raises)."""
        try:
            if self._faulted and self._bus is not None:
                self._send(0x150, ESTOP)
                self._send(0x471, MOTORS_OFF)
        except ConnectionLostError as exc:
            log.warning("piper-can: close after a fault could not disable the motors: %s", exc)
        finally:
            self._shutdown()

    # ---- frames ---------------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> None:
        if self._bus is None:
            raise ConnectionLostError(f"piper-can: sending 0x{can_id:03X} failed: the bus is closed")
        try:
            self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        except can.CanError as exc:
            raise ConnectionLostError(f"piper-can: sending 0x{can_id:03X} failed: {exc}") from exc
        self._stats["frames_sent"] += 1

    def _enable(self) -> None:
        """All motors enabled (0x471 7 0x02), read back as piper_sdk's EnablePiper does: every
        driver's enable bit (0x261-0x266) after the enable, the enable sent again every 0.1 s, for
        ``ENABLE_TIMEOUT_S``."""
        t0 = last = time.monotonic()
        self._send(0x471, MOTORS_ON)
        while True:
            with self._fb.cond:
                off = [j for j in range(1, 7) if not (j in self._fb.drivers and self._fb.drivers[j][1] >= t0
                                                      and self._fb.drivers[j][0] & FOC_ENABLED)]
                if not off:
                    return
                now = time.monotonic()
                if now - t0 > ENABLE_TIMEOUT_S:
                    joints = ", ".join(map(str, off))
                    raise PiperFaultError(f"piper-can: the drivers of joint(s) {joints} did not report "
                                          f"enabled within {ENABLE_TIMEOUT_S:g} s of the enable (0x471)",
                                          device=self.name)
                self._fb.cond.wait(0.02)
            if time.monotonic() - last >= 0.1:
                self._send(0x471, MOTORS_ON)
                last = time.monotonic()

    def _driver_fault(self, after: float) -> PiperFaultError | None:
        """The drivers' own reports (0x261-0x266) received after ``after``: one disabled, or with a
        fault bit (:data:`FOC_FAULTS`), is a fault (the arm status may still read normal)."""
        with self._fb.cond:
            bits = {j: b for j, (b, t) in sorted(self._fb.drivers.items()) if t >= after}
        bad = [f"joint {j}: " + ", ".join([*([] if b & FOC_ENABLED else ["disabled"]),
                                             *(text for bit, text in FOC_FAULTS.items() if b & bit)])
               for j, b in bits.items() if not b & FOC_ENABLED or any(b & bit for bit in FOC_FAULTS)]
        if not bad:
            return None
        return PiperFaultError(f"piper-can: the arm's drivers report {'; '.join(bad)}", device=self.name)

    def _mode(self, move_mode: int, speed_pct: int) -> None:
        self._send(0x151, bytes([0x01, move_mode, max(1, min(100, speed_pct)), 0, 0, 0, 0, 0]))

    def _wait_feedback(self, after: float, timeout_s: float) -> tuple[int, ...]:
        deadline = time.monotonic() + timeout_s
        with self._fb.cond:
            while self._fb.status is None or self._fb.t_status < after:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConnectionLostError(f"piper-can: no status frame (0x2A1) for {timeout_s:g} s: "
                                              "is the arm powered, the bitrate right?")
                self._fb.cond.wait(left)
            return self._fb.status

    def _triple(self, which: str) -> tuple[list[bytes], float]:
        t0 = time.monotonic()
        deadline = t0 + self.options.feedback_timeout_s
        with self._fb.cond:
            while True:
                got = getattr(self._fb, which)
                if got is not None and got[1] >= t0:
                    return got  # type: ignore[no-any-return]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConnectionLostError(f"piper-can: no complete {which} feedback for "
                                              f"{self.options.feedback_timeout_s:g} s")
                self._fb.cond.wait(left)

    # ---- reads -----------------------------------------------------------------------------------
    def _status_internal(self) -> RobotStatus:
        st = self._wait_feedback(time.monotonic(), self.options.feedback_timeout_s)
        ctrl, arm, mode, _teach, motion, _traj, err = st
        bad = arm not in (0x00, 0x0B, 0x0C, 0x0D)
        return RobotStatus(enabled=ctrl == 0x01 and not bad, moving=motion == 0x01, error=bad,
                           error_code=arm if bad else None,
                           error_text=f"{ARM_STATUS.get(arm, f'status 0x{arm:02X}')} ({err_text(err)})"
                           if bad else "", emergency_stop=arm == 0x01, mode=f"move mode {mode}")

    def _read_pose_internal(self) -> PoseSample:
        payloads, t = self._triple("pose")
        return PoseSample(decode_pose(payloads, self.options.euler), t_monotonic_s=t)

    def _read_joints_internal(self) -> JointSample:
        payloads, t = self._triple("joints")
        v = [x for p in payloads for x in struct.unpack(">ii", p)]
        return JointSample(np.radians(np.array(v) / 1000.0), t_monotonic_s=t)

    def link_stats(self) -> dict[str, Any]:
        return dict(self._stats)

    # ---- moves -------------------------------------------------------------------------------------
    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        pct = math.ceil(100.0 * speed_mm_s / self.options.full_speed_mm_s)
        self._raise_status()
        with self._stop_on_fault():
            self._mode(MOVE_L, pct)
            for cid, data in zip((0x152, 0x153, 0x154), encode_pose(target, self.options.euler),
                                 strict=True):
                self._send(cid, data)
            self._wait_arrival(target, timeout_s)
        self._check_convention(self._read_joints_internal().joints_rad,
                               self._read_pose_internal().base_from_flange)

    def _move_joints_internal(self, q_rad: NDArray[np.float64], speed_rad_s: float,
                              accel_rad_s2: float | None, timeout_s: float) -> None:
        pct = math.ceil(100.0 * math.degrees(speed_rad_s) / self.options.full_speed_deg_s)
        self._raise_status()
        with self._stop_on_fault():
            self._mode(MOVE_J, pct)
            for cid, data in zip((0x155, 0x156, 0x157), encode_joints(q_rad), strict=True):
                self._send(cid, data)
            self._wait_arrival(q_rad, timeout_s)
        self._check_convention(self._read_joints_internal().joints_rad,
                               self._read_pose_internal().base_from_flange)

    @contextlib.contextmanager
    def _stop_on_fault(self) -> Iterator[None]:
        """A fault from the first frame of a move to its arrival: the emergency stop, read back;
        the error ends with the outcome."""
        try:
            yield
        except RobcalError as exc:
            if outcome_of(exc) is None:
                with_stop_outcome(exc, self._stop_and_confirm())
            raise

    def _stop_and_confirm(self) -> str:
        """The emergency stop, then the feedback read for the arm at rest (see the module
        docstring): one of the stop outcomes."""
        self._faulted = True
        t0 = time.monotonic()
        try:
            self._send(0x150, ESTOP)
        except ConnectionLostError as exc:
            log.error("%s", exc)
            return STOP_NOT_SENT
        return STOP_CONFIRMED if self._at_rest_after(t0) else STOP_SENT

    def _at_rest_after(self, t0: float) -> bool:
        """A status frame after ``t0`` with the arm status out of normal, and three joint
        feedback cycles after it within ``STANDSTILL_COUNTS`` of each other, within
        ``STOP_CONFIRM_S``."""
        deadline = t0 + STOP_CONFIRM_S
        prev: tuple[int, ...] | None = None
        t_prev = t0
        still = 0
        with self._fb.cond:
            while True:
                st, j = self._fb.status, self._fb.joints
                stopped = st is not None and self._fb.t_status > t0 and st[1] != 0x00
                if stopped and j is not None and j[1] > t_prev:
                    counts = tuple(x for p in j[0] for x in struct.unpack(">ii", p))
                    if prev is not None and max(abs(a - b) for a, b in zip(counts, prev, strict=True)) \
                            <= STANDSTILL_COUNTS:
                        still += 1
                    else:
                        still = 0
                    prev, t_prev = counts, j[1]
                    if still >= 3:
                        return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._fb.cond.wait(left)

    def _raise_status(self) -> None:
        st = self._status_internal()
        if st.error:
            raise PiperFaultError(f"piper-can: {st.error_text}", code=st.error_code, device=self.name)

    def _wait_arrival(self, target: Pose | NDArray[np.float64], timeout_s: float) -> None:
        """"arrived": not moving and within ``arrive_tol_*`` of the target; an arm that shows no
        motion and is not there after ``start_timeout_s`` has not taken the move."""
        o = self.options
        self._stats["moves"] += 1
        t0 = time.monotonic()

        def moving() -> bool:
            st = self._status_internal()
            if st.error:
                raise PiperFaultError(f"piper-can: {st.error_text}", code=st.error_code, device=self.name)
            bad = self._driver_fault(t0)
            if bad is not None:
                raise bad
            return st.moving

        def fail(_gap: str, no_start: bool) -> DeviceTimeoutError:
            if no_start:
                return DeviceTimeoutError("piper-can: the arm did not start the move (is it in CAN "
                                          "command mode, enabled, the target reachable?)")
            return DeviceTimeoutError(f"piper-can: the move did not finish within {timeout_s:g} s")

        self._wait_arrived(target, tol_mm=o.arrive_tol_mm, tol_deg=o.arrive_tol_deg, deadline=t0 + timeout_s,
                           start_by=t0 + o.start_timeout_s, poll=moving, fail=fail, poll_s=o.poll_s)

    def _stop_internal(self) -> None:
        if self._bus is not None:
            self._send(0x150, ESTOP)
