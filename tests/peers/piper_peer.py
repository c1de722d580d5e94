"""The AgileX PiPER's controller as AgileX's own ``piper_sdk`` describes it, on a python-can bus.

Written from piper_sdk 0.6.2 (PyPI ``piper-sdk``: protocol V2, the CAN protocol as its
``C_PiperParserV2`` and its message classes implement it). It imports nothing from robcal, its
``piper-can`` driver or its PiPER mock; its codec, units, limits and kinematics are piper_sdk's.

**Codec, both ways piper_sdk's.** In (host → arm, 0x150, 0x151, 0x152–0x157, 0x471): each frame's
fields are read in the order piper_sdk's ``EncodeMessage`` writes them (with piper_sdk's byte
helpers), put into piper_sdk's own message object (whose constructor checks each value's range)
and encoded again by ``EncodeMessage``: a frame whose 8 bytes differ from what piper_sdk sends
for the same values, or with a value out of range, is logged ``("rejected", id, why)`` and
ignored. 0x151 and 0x155–0x157, which piper_sdk's ``DecodeMessage`` also reads, must decode to
the same values there. Out (arm → host, every ``feedback_ms``): 0x2A1 status, 0x2A2–0x2A4 the
end pose, 0x2A5–0x2A7 the joints, and every ``low_speed_every``-th cycle 0x261–0x266 (each
driver's voltage, temperatures, status bits, current), packed with piper_sdk's
``ConvertToList_*`` helpers in the order its ``DecodeMessage`` reads them; every frame is read
back by ``DecodeMessage`` before it is sent, a mismatch is the peer's own error (``check()``).

**The arm.** Joints in 0.001° (piper_sdk's unit) within piper_sdk's joint limits (its
``C_PiperParamManager``, rad: J1 ±2.6179, J2 0..3.14, J3 −2.967..0, J4 ±1.745, J5 ±1.22, J6
±2.09439); the end pose from piper_sdk's forward kinematics (``C_PiperForwardKinematics``, the 2°
offset DH; RX, RY, RZ as its matrix-to-Euler extracts them, R = Rz·Ry·Rx). Motion: each joint
steps toward its target at most ``full_speed_deg_s`` × the 0x151 speed % per second of the
peer's clock (``time_scale`` × wall time). A Cartesian target (MOVE P or MOVE L) is solved for
joints by Gauss-Newton on piper_sdk's FK and approached the same way (no straight line: the
peer judges what arrives and what stops, not the path's shape). A target is taken when the
last of its three frames arrives (0x154, 0x157: piper_sdk sends them in order), only in CAN
command mode (0x151 byte 0 = 0x01) with every motor enabled and the arm status normal.

**What the frames do (piper_sdk's texts).** 0x150 byte 0 = 0x01 emergency stop: arm status
0x01, the motion ends. 0x150 byte 0 = 0x02 resume, piper_sdk's ``ResetPiper``: "the robot will
immediately lose power and fall down, clearing all errors and internal flags": errors cleared,
every motor disabled; a reset that arrives with the motors enabled and the arm not stopped is
logged ``("fell",)``: a real arm holding a pose would drop. 0x471 motor 1–6 one driver, 7 or
0xFF all (7 in piper_sdk's ``EnableArm``/``EnablePiper``, 0xFF "all joint motors" in its message
class): 0x02 enable, 0x01 disable; a disabled motor does not move.

**Faults the test injects:** :meth:`press_estop` (the arm's own stop), :meth:`joint_fault`
(collision: arm status 0x07, the driver's collision bit; ``driver_error``: arm status 0x09
joint status abnormal, the driver's error bit), :meth:`disable` (drivers disabled by the arm:
their enable bit off, arm status still normal), :meth:`silence` (neither sends nor takes a
frame), :meth:`die` (gone); ``drop_next`` (the next n frames in are lost), ``refuse_enable``
(joints whose drivers stay disabled). :attr:`log` records
every control frame taken — ``("estop", moving)``, ``("reset", enabled, moving)``,
``("enable" | "disable", motor, moving)``, ``("mode", ctrl, move, pct)``, ``("target", kind,
values)`` — and the faults, in order.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, ClassVar

import can
import numpy as np
from piper_sdk import C_PiperForwardKinematics
from piper_sdk.piper_msgs.msg_v2 import (
    ArmMsgJointCtrl,
    ArmMsgMotionCtrl_1,
    ArmMsgMotionCtrl_2,
    ArmMsgMotionCtrlCartesian,
    ArmMsgMotorEnableDisableConfig,
    ArmMsgType,
    PiperMessage,
)
from piper_sdk.piper_param.piper_param_manager import C_PiperParamManager
from piper_sdk.protocol.protocol_v2 import C_PiperParserV2
from scipy.spatial.transform import Rotation

#: piper_sdk's joint limits (its parameter manager, rad; the JointCtrl table), here in 0.001°
JOINT_LIMITS = [tuple(round(math.degrees(v) * 1000) for v in C_PiperParamManager().GetJointLimitParam(j))
                for j in ("j1", "j2", "j3", "j4", "j5", "j6")]
NORMAL, ESTOP, LIMIT, COLLISION, JOINT_ABNORMAL = 0x00, 0x01, 0x04, 0x07, 0x09
#: 0x261–0x266 byte 5 (piper_sdk's FOC_Status)
FOC_COLLISION, FOC_ERROR, FOC_ENABLED = 1 << 4, 1 << 5, 1 << 6


class PiperPeer:
    """One PiPER controller on ``bus`` (python-can keyword arguments)."""

    def __init__(self, bus: dict[str, Any], *, joints_mdeg: list[int] | None = None, feedback_ms: float = 5.0,
                 low_speed_every: int = 4, full_speed_deg_s: float = 180.0, time_scale: float = 1.0,
                 enabled: bool = False, estop_sink_deg_s: float = 0.0) -> None:
        self.bus_kwargs = dict(bus)
        self.feedback_s = feedback_ms / 1000.0
        self.low_speed_every = low_speed_every
        self.full_speed = full_speed_deg_s * 1000.0  # 0.001°/s
        self.time_scale = time_scale
        #: after an emergency stop J2 sinks at this speed (piper_sdk's demo: the stopped arm may
        #: "descend slowly"); 0 = it holds still
        self.estop_sink = estop_sink_deg_s * 1000.0
        self.parser = C_PiperParserV2()
        self.fk = C_PiperForwardKinematics()
        self.q = [float(v) for v in (joints_mdeg or [0, 30_000, -40_000, 0, 20_000, 0])]
        self.target: list[float] | None = None
        self.enabled = [enabled] * 6
        self.foc_extra = [0] * 6
        self.ctrl_mode, self.move_mode, self.speed_pct = 0x00, 0x01, 50
        self.arm_status, self.err_code = NORMAL, 0
        self.drop_next = 0
        #: joints (1-6) whose drivers do not enable (a faulty drive)
        self.refuse_enable: set[int] = set()
        self.log: list[tuple[Any, ...]] = []
        self._cart: dict[int, tuple[int, int]] = {}
        self._joint: dict[int, tuple[int, int]] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._silent = False
        self._error: BaseException | None = None
        self._threads: list[threading.Thread] = []
        self._bus: can.BusABC | None = None
        self._rx_msg = PiperMessage()
        self._tx_msg = PiperMessage()
        self._t_last = 0.0

    # ---- life cycle --------------------------------------------------------------------------------
    def start(self) -> PiperPeer:
        self._bus = can.Bus(**self.bus_kwargs)
        self._t_last = self.now()
        for fn in (self._rx, self._tick):
            t = threading.Thread(target=self._guard, args=(fn,), name=f"piper-peer-{fn.__name__}",
                                 daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(2.0)
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def now(self) -> float:
        return time.monotonic() * self.time_scale

    def check(self) -> None:
        if self._error is not None:
            raise self._error

    def _guard(self, fn: Any) -> None:
        try:
            fn()
        except BaseException as exc:  # kept for check()
            self._error = exc

    def _event(self, *event: Any) -> None:
        with self._lock:
            self.log.append(event)

    def events(self, kind: str) -> list[tuple[Any, ...]]:
        with self._lock:
            return [e for e in self.log if e[0] == kind]

    @property
    def moving(self) -> bool:
        return self.target is not None

    # ---- faults ------------------------------------------------------------------------------------
    def press_estop(self) -> None:
        with self._lock:
            self.target, self.arm_status = None, ESTOP
            self.log.append(("fault", "estop", None))

    def joint_fault(self, joint: int, kind: str = "collision") -> None:
        """Joint ``joint`` (1–6): ``collision`` or ``driver_error``; the arm stops."""
        with self._lock:
            self.target = None
            if kind == "collision":
                self.arm_status, self.foc_extra[joint - 1] = COLLISION, FOC_COLLISION
            else:
                self.arm_status, self.foc_extra[joint - 1] = JOINT_ABNORMAL, FOC_ERROR
            self.log.append(("fault", kind, joint))

    def disable(self, joints: list[int] | None = None) -> None:
        """Drivers disabled by the arm itself (arm status stays normal, as piper_sdk has no status for it)."""
        with self._lock:
            for j in joints or range(1, 7):
                self.enabled[j - 1] = False
            self.target = None
            self.log.append(("fault", "disabled", tuple(joints or range(1, 7))))

    def silence(self) -> None:
        with self._lock:
            self._silent = True
            self.log.append(("fault", "silent", None))

    def die(self) -> None:
        self._event("fault", "died", None)
        self.stop()

    # ---- frames in ---------------------------------------------------------------------------------
    def _rx(self) -> None:
        while not self._stop.is_set():
            bus = self._bus
            if bus is None:
                return
            msg = bus.recv(timeout=0.05)
            if msg is None or msg.is_extended_id or msg.is_remote_frame:
                continue
            with self._lock:
                if self._silent:
                    continue
                if self.drop_next > 0:
                    self.drop_next -= 1
                    self.log.append(("lost", msg.arbitration_id))
                    continue
                self._take(msg)

    def _u8(self, d: bytes, i: int) -> int:
        return self.parser.ConvertToNegative_8bit(self.parser.ConvertBytesToInt(d, i, i + 1), False)

    def _i32(self, d: bytes, i: int) -> int:
        return self.parser.ConvertToNegative_32bit(self.parser.ConvertBytesToInt(d, i, i + 4))

    def _decode(self, cid: int, d: bytes) -> tuple[Any, Any]:
        """(piper_sdk's message type, its message object) for a frame; ValueError if piper_sdk's
        constructor refuses a value."""
        T = ArmMsgType
        if cid == 0x150:
            return T.PiperMsgMotionCtrl_1, ArmMsgMotionCtrl_1(self._u8(d, 0), self._u8(d, 1), self._u8(d, 2))
        if cid == 0x151:
            return T.PiperMsgMotionCtrl_2, ArmMsgMotionCtrl_2(*(self._u8(d, i) for i in range(6)))
        if cid == 0x152:
            return T.PiperMsgMotionCtrlCartesian_1, ArmMsgMotionCtrlCartesian(X_axis=self._i32(d, 0),
                                                                             Y_axis=self._i32(d, 4))
        if cid == 0x153:
            return T.PiperMsgMotionCtrlCartesian_2, ArmMsgMotionCtrlCartesian(Z_axis=self._i32(d, 0),
                                                                             RX_axis=self._i32(d, 4))
        if cid == 0x154:
            return T.PiperMsgMotionCtrlCartesian_3, ArmMsgMotionCtrlCartesian(RY_axis=self._i32(d, 0),
                                                                             RZ_axis=self._i32(d, 4))
        if cid == 0x155:
            return T.PiperMsgJointCtrl_12, ArmMsgJointCtrl(joint_1=self._i32(d, 0), joint_2=self._i32(d, 4))
        if cid == 0x156:
            return T.PiperMsgJointCtrl_34, ArmMsgJointCtrl(joint_3=self._i32(d, 0), joint_4=self._i32(d, 4))
        if cid == 0x157:
            return T.PiperMsgJointCtrl_56, ArmMsgJointCtrl(joint_5=self._i32(d, 0), joint_6=self._i32(d, 4))
        if cid == 0x471:
            return T.PiperMsgMotorEnableDisableConfig, ArmMsgMotorEnableDisableConfig(self._u8(d, 0),
                                                                                     self._u8(d, 1))
        raise KeyError(cid)

    #: the PiperMessage attribute of each of piper_sdk's message types
    _FIELD: ClassVar[dict[Any, str]] = {
        ArmMsgType.PiperMsgMotionCtrl_1: "arm_motion_ctrl_1",
        ArmMsgType.PiperMsgMotionCtrl_2: "arm_motion_ctrl_2",
        ArmMsgType.PiperMsgMotorEnableDisableConfig: "arm_motor_enable",
        **{getattr(ArmMsgType, f"PiperMsgMotionCtrlCartesian_{k}"): "arm_motion_ctrl_cartesian"
           for k in (1, 2, 3)},
        **{getattr(ArmMsgType, f"PiperMsgJointCtrl_{k}"): "arm_joint_ctrl" for k in ("12", "34", "56")}}

    def _take(self, frame: can.Message) -> None:
        cid, d = frame.arbitration_id, bytes(frame.data)
        if not (0x150 <= cid <= 0x157 or cid == 0x471):
            return  # not a frame robcal's driver has business sending; the arm ignores it here
        try:
            if len(d) != 8:
                raise ValueError(f"{len(d)} data bytes, piper_sdk sends 8")
            mtype, obj = self._decode(cid, d)
            self._tx_msg.type_ = mtype
            setattr(self._tx_msg, self._FIELD[mtype], obj)
            again = can.Message()
            self.parser.EncodeMessage(self._tx_msg, again)
            if again.arbitration_id != cid or bytes(again.data) != d:
                raise ValueError(f"piper_sdk encodes these values as {bytes(again.data).hex()}, "
                                 f"got {d.hex()}")
            if cid == 0x151 or 0x155 <= cid <= 0x157:  # piper_sdk's own decoder reads these too
                self.parser.DecodeMessage(frame, self._rx_msg)
                k = cid - 0x155
                names = (("ctrl_mode", "move_mode", "move_spd_rate_ctrl", "mit_mode", "residence_time")
                         if cid == 0x151 else (f"joint_{2 * k + 1}", f"joint_{2 * k + 2}"))
                theirs = self._rx_msg.arm_motion_ctrl_2 if cid == 0x151 else self._rx_msg.arm_joint_ctrl
                for k, v in ((n, getattr(obj, n)) for n in names):
                    if getattr(theirs, k) != v:
                        raise ValueError(f"piper_sdk's DecodeMessage reads {k} = {getattr(theirs, k)}, "
                                         f"not {v}")
        except ValueError as exc:
            self.log.append(("rejected", cid, str(exc)))
            return
        self._apply(cid, obj)

    def _apply(self, cid: int, m: Any) -> None:
        if cid == 0x150:
            if m.emergency_stop == 0x01:
                self.log.append(("estop", self.moving))
                self.target, self.arm_status = None, ESTOP
            elif m.emergency_stop == 0x02:
                self.log.append(("reset", all(self.enabled), self.moving))
                if any(self.enabled) and self.arm_status != ESTOP:
                    self.log.append(("fell",))
                self.target, self.arm_status, self.err_code = None, NORMAL, 0
                self.enabled, self.foc_extra = [False] * 6, [0] * 6
        elif cid == 0x151:
            self.ctrl_mode, self.move_mode, self.speed_pct = m.ctrl_mode, m.move_mode, m.move_spd_rate_ctrl
            self.log.append(("mode", m.ctrl_mode, m.move_mode, m.move_spd_rate_ctrl))
        elif cid == 0x471:
            on = m.enable_flag == 0x02
            motors = range(6) if m.motor_num in (7, 0xFF) else [m.motor_num - 1]
            for i in motors:
                self.enabled[i] = on and i + 1 not in self.refuse_enable
            self.log.append(("enable" if on else "disable", m.motor_num, self.moving))
            if not on:
                self.target = None
        elif cid <= 0x154:
            k = cid - 0x152
            pair = [(m.X_axis, m.Y_axis), (m.Z_axis, m.RX_axis), (m.RY_axis, m.RZ_axis)][k]
            self._cart[k] = pair
            if k == 2 and len(self._cart) == 3:
                pose = [v for i in range(3) for v in self._cart[i]]
                self._cart.clear()
                self.log.append(("target", "pose", tuple(pose)))
                self._start(self._ik(pose))
        else:
            k = cid - 0x155
            self._joint[k] = (getattr(m, f"joint_{2 * k + 1}"), getattr(m, f"joint_{2 * k + 2}"))
            if k == 2 and len(self._joint) == 3:
                q = [v for i in range(3) for v in self._joint[i]]
                self._joint.clear()
                self.log.append(("target", "joints", tuple(q)))
                self._start([float(v) for v in q])

    def _start(self, q: list[float] | None) -> None:
        if self.ctrl_mode != 0x01 or not all(self.enabled) or self.arm_status != NORMAL:
            self.log.append(("ignored", "not in CAN mode, enabled and normal"))
            return
        if q is None:
            self.arm_status = 0x02  # no solution
            return
        over = [i for i, (v, (lo, hi)) in enumerate(zip(q, JOINT_LIMITS, strict=True)) if not lo <= v <= hi]
        if over:
            self.arm_status = LIMIT
            self.err_code = sum(1 << (8 + i) for i in over)  # piper_sdk's ErrStatus: angle-limit bits
            return
        self.target = q

    # ---- kinematics (piper_sdk's FK) -------------------------------------------------------------------
    def pose(self, q_mdeg: list[float] | None = None) -> list[float]:
        """[X, Y, Z mm, RX, RY, RZ °] of piper_sdk's FK."""
        q = self.q if q_mdeg is None else q_mdeg
        return list(self.fk.CalFK([math.radians(v / 1000.0) for v in q])[5])

    def _ik(self, target: list[int]) -> list[float] | None:
        want_p = np.array(target[:3]) / 1000.0
        want_r = Rotation.from_euler("xyz", np.array(target[3:]) / 1000.0, degrees=True)

        def err(q: np.ndarray) -> np.ndarray:
            p = self.pose(list(q))
            rot = (want_r * Rotation.from_euler("xyz", p[3:], degrees=True).inv()).as_rotvec()
            return np.concatenate([want_p - np.array(p[:3]), 100.0 * rot])  # 100 mm per rad

        q = np.array(self.q)
        for _ in range(50):
            e = err(q)
            if np.linalg.norm(e[:3]) < 1e-4 and np.linalg.norm(e[3:]) < 1e-4:
                return [float(v) for v in q]
            jac = np.empty((6, 6))
            for i in range(6):
                dq = np.zeros(6)
                dq[i] = 1.0  # 0.001°
                jac[:, i] = (e - err(q + dq)) / 1.0
            q = q + np.linalg.lstsq(jac, e, rcond=1e-9)[0]
        return None

    # ---- motion and frames out ---------------------------------------------------------------------------
    def _tick(self) -> None:
        n = 0
        while not self._stop.wait(self.feedback_s):
            with self._lock:
                self._advance()
                frames = self._feedback(n % self.low_speed_every == 0)
                silent = self._silent
            n += 1
            bus = self._bus
            if silent or bus is None:
                continue
            for cid, data in frames:
                bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def _advance(self) -> None:
        now = self.now()
        dt, self._t_last = now - self._t_last, now
        if self.arm_status == ESTOP and self.estop_sink and any(self.enabled):
            self.q[1] = max(float(JOINT_LIMITS[1][0]), self.q[1] - self.estop_sink * dt)
        if self.target is None or not all(self.enabled):
            return
        step = self.full_speed * self.speed_pct / 100.0 * dt
        self.q = [t if abs(t - v) <= step else v + math.copysign(step, t - v)
                  for v, t in zip(self.q, self.target, strict=True)]
        if self.q == self.target:
            self.target = None

    def _feedback(self, low_speed: bool) -> list[tuple[int, bytes]]:
        p = self.parser
        pose = [round(v * 1000.0) for v in self.pose()]
        q = [round(v) for v in self.q]
        status = (self.ctrl_mode, self.arm_status, self.move_mode, 0, 0x01 if self.moving else 0x00, 0)
        head = [b for v in status for b in p.ConvertToList_8bit(v, False)]
        err = p.ConvertToList_16bit(self.err_code, False)
        frames = [(0x2A1, bytes(head + err), (*status, self.err_code))]
        for base, v in ((0x2A2, pose), (0x2A5, q)):
            for k in range(3):
                a, b = v[2 * k], v[2 * k + 1]
                frames.append((base + k, bytes(p.ConvertToList_32bit(a) + p.ConvertToList_32bit(b)), (a, b)))
        if low_speed:
            for j in range(6):
                foc = (FOC_ENABLED if self.enabled[j] else 0) | self.foc_extra[j]
                values = (240, 35, 30, foc, 0)  # 24.0 V, 35 °C driver, 30 °C motor, status, 0 A
                data = (p.ConvertToList_16bit(240, False) + p.ConvertToList_16bit(35)
                        + p.ConvertToList_8bit(30) + p.ConvertToList_8bit(foc, False)
                        + p.ConvertToList_16bit(0, False))
                frames.append((0x261 + j, bytes(data), values))
        out = []
        for cid, data, values in frames:
            self._read_back(cid, data, values)
            out.append((cid, data))
        return out

    def _read_back(self, cid: int, data: bytes, values: tuple[int, ...]) -> None:
        """piper_sdk's DecodeMessage reads ``data`` back to ``values`` (else the peer is wrong)."""
        m = self._rx_msg
        if not self.parser.DecodeMessage(can.Message(arbitration_id=cid, data=data), m):
            raise AssertionError(f"piper_sdk does not decode 0x{cid:03X}")
        if cid == 0x2A1:
            s = m.arm_status_msgs
            got: tuple[int, ...] = (s.ctrl_mode, s.arm_status, s.mode_feed, s.teach_status, s.motion_status,
                                    s.trajectory_num, s.err_code)
        elif 0x2A2 <= cid <= 0x2A4:
            names = [("X_axis", "Y_axis"), ("Z_axis", "RX_axis"), ("RY_axis", "RZ_axis")][cid - 0x2A2]
            got = tuple(getattr(m.arm_end_pose, n) for n in names)
        elif 0x2A5 <= cid <= 0x2A7:
            k = cid - 0x2A5
            j = m.arm_joint_feedback
            got = (getattr(j, f"joint_{2 * k + 1}"), getattr(j, f"joint_{2 * k + 2}"))
        else:
            f = getattr(m, f"arm_low_spd_feedback_{cid - 0x260}")
            got = (f.vol, f.foc_temp, f.motor_temp, f.foc_status_code, f.bus_current)
        if tuple(int(v) for v in got) != values:
            raise AssertionError(f"0x{cid:03X}: piper_sdk reads {got}, the peer meant {values}")
