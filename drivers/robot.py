"""The robot-controller interface every back-end implements.

Why one module of ~580 lines: one interface. The Robot base class and the types its methods
take and return (capabilities, status, samples, the safety envelope, the correction range)
are the contract every back-end implements and the procedure relies on.

Back-ends: KUKA RSI (streaming UDP), KUKA via KUKAVARPROXY/EKI handshake programs, Modbus TCP
register maps, UR via ur_rtde, CAN controllers (AgileX PiPER Cartesian targets, CiA 402 drives).

Template method: the public methods check state, limits and the safety envelope *before
anything is sent*, then call the ``_*_internal`` hooks that do the device I/O. Inside robcal the
flange pose is a :class:`~robcal.geometry.Pose` ``base_from_flange`` (mm, rotation matrix);
joints are radians. Vendor units (KUKA mm/deg A-B-C, UR m/rotation vector, register scales)
are converted only inside a back-end.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.device import Device
from robcal.drivers.joint_path import JointMove, move_along_joint_path
from robcal.errors import ConfigError, DeviceTimeoutError, RobotFaultError, SafetyError
from robcal.geometry import Pose, exp_so3, log_so3, rotation_angle_rad

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CorrectionRange:
    """How far a controller that moves the arm by streamed corrections lets them take it from
    where its session started (KUKA RSI: the pose at RSI start, which POSCORR / POSCORRMON refer
    to): ``max_translation_mm`` the norm of the translation, ``max_axis_mm`` each axis's,
    ``max_rotation_rad`` the rotation angle. A target beyond it would stop the controller part
    way (POSCORRMON) or be refused at its move: the pre-flight refuses it before any motion."""

    max_translation_mm: float
    max_axis_mm: float
    max_rotation_rad: float
    source: str = ""  # the options it comes from, for the refusal's text

    def excess(self, start: Pose, target: Pose) -> str:
        """"" when ``target`` (``base_from_flange``) is within range of ``start``, else both
        numbers: the correction it needs and the range."""
        d = target.translation_mm - start.translation_mm
        norm, axis = float(np.linalg.norm(d)), float(np.abs(d).max())
        ang = rotation_angle_rad(target.rotation @ start.rotation.T)
        tol = 1e-9
        if norm <= self.max_translation_mm + tol and axis <= self.max_axis_mm + tol \
                and ang <= self.max_rotation_rad + 1e-12:
            return ""
        return (f"needs a correction of {norm:.1f} mm (largest axis {axis:.1f} mm) and "
                f"{math.degrees(ang):.2f}° from the session's start pose, beyond the controller's "
                f"correction range of {self.max_translation_mm:g} mm (each axis {self.max_axis_mm:g} mm) "
                f"and {math.degrees(self.max_rotation_rad):g}°"
                + (f" ({self.source})" if self.source else ""))


@dataclass(frozen=True)
class Capabilities:
    """What a back-end can do and how fine its numbers are.

    ``native_rotation``: the controller's convention ("kuka_abc_deg", "ur_rotvec", "fanuc_wpr_deg",
    "quat_wxyz", "rpy_xyz_deg"). ``pose_resolution_mm`` / ``angle_resolution_rad`` /
    ``joint_resolution_rad``: the quantum of the readings on the wire. ``measured_pose`` /
    ``measured_joints``: True when the reading comes from encoders (actual), False when it is
    the commanded set-point. ``calibration_refusal``: why the readings are unfit for a
    calibration (too coarse; "" when fit): ``robcal run`` refuses such a robot before it moves,
    reading and moving stay possible. ``pose_from_fk``: for a joint-level controller (CiA 402
    drives), the kinematic model whose forward kinematics of the measured joints is the reported
    pose ("" when the controller reports its own pose). ``joint_space_paths``: a Cartesian move is
    inverse kinematics plus a joint move, so the path between the end points is not a straight
    line (the driver checks points along it against the safety envelope).
    ``correction_range``: for a controller moved by streamed corrections (RSI), how far they may
    take the arm from the session's start pose (:class:`CorrectionRange`); None: no such range
    (the safety box and the joint limits bound the targets).
    line (the driver checks points along it against the safety envelope). ``joint_path_moves``:
    the back-end moves to a Cartesian target along a planned joint path (:meth:`Robot.
    move_joint_path`) though it takes no joint targets (KUKA RSI streaming Cartesian corrections).
    ``standstill_noise_mm`` / ``standstill_noise_rad``: the largest change of the reported pose
    (position mm, rotation angle rad) between two readings of the arm at rest (an encoder
    flickering one count, the controller's rounding); None: one quantum on each of the three
    axes at once, √3 × the resolution. No settle or arrival tolerance may be below
    :meth:`min_pos_tol_mm` / :meth:`min_ang_tol_rad` (the larger of resolution and noise): the
    arm could never hold it (:func:`check_tolerance`).
    """

    cartesian_moves: bool
    joint_moves: bool
    streaming: bool
    native_rotation: str
    pose_resolution_mm: float
    angle_resolution_rad: float
    joint_resolution_rad: float
    measured_pose: bool
    measured_joints: bool
    n_joints: int = 6
    max_state_rate_hz: float = 0.0
    calibration_refusal: str = ""
    pose_from_fk: str = ""
    joint_space_paths: bool = False
    joint_path_moves: bool = False
    standstill_noise_mm: float | None = None
    standstill_noise_rad: float | None = None
    correction_range: CorrectionRange | None = None

    def noise_mm(self) -> float:
        """The declared standstill noise of the position (mm), √3 quanta when not declared."""
        if self.standstill_noise_mm is not None:
            return self.standstill_noise_mm
        return math.sqrt(3.0) * self.pose_resolution_mm

    def noise_rad(self) -> float:
        """The declared standstill noise of the rotation (rad), √3 quanta when not declared."""
        if self.standstill_noise_rad is not None:
            return self.standstill_noise_rad
        return math.sqrt(3.0) * self.angle_resolution_rad

    def min_pos_tol_mm(self) -> float:
        """The least position tolerance (settle, arrival) the arm can hold at rest (mm)."""
        return max(self.pose_resolution_mm, self.noise_mm())

    def min_ang_tol_rad(self) -> float:
        """The least rotation tolerance (settle, arrival) the arm can hold at rest (rad)."""
        return max(self.angle_resolution_rad, self.noise_rad())

    def quantisation_sigma_mm(self, lever_mm: float) -> float:
        """σ per axis (mm) that rounding the reported pose to its resolution adds to a point
        ``lever_mm`` from the flange (the reflector): a uniform error of width q has σ = q/√12;
        a rotation error δθ moves the point by δθ × r, whose per-axis RMS is (2/3)^½·|r|·σ_θ."""
        qp, qa = self.pose_resolution_mm, self.angle_resolution_rad
        return math.sqrt(qp**2 / 12.0 + (2.0 / 3.0) * (lever_mm * qa) ** 2 / 12.0)


def check_tolerance(caps: Capabilities, driver: str, key: str, value: float, *, angle: bool = False,
                    unit: str = "") -> None:
    """Refuse a settle or arrival tolerance below what the driver declares (``key`` names the
    setting as the user wrote it, e.g. ``[procedure.settle].pos_tol_mm``; ``value`` in mm, or
    in rad with ``angle``, shown in ``unit`` "deg" or "rad"): a :class:`ConfigError` with both
    numbers. The arm at rest would never read within it (docs/robots.md)."""
    if angle:
        floor, res, noise = caps.min_ang_tol_rad(), caps.angle_resolution_rad, caps.noise_rad()
        scale = math.degrees(1.0) if unit == "deg" else 1.0
        unit = unit or "rad"
    else:
        floor, res, noise = caps.min_pos_tol_mm(), caps.pose_resolution_mm, caps.noise_mm()
        scale, unit = 1.0, "mm"
    if value >= floor * (1 - 1e-9):
        return
    what = "angle resolution" if angle else "resolution"
    text = (f"{key} = {value * scale:.6g} is below the {driver} driver's declared {what} "
            f"{res * scale:.3g} {unit}")
    if noise > res:
        text += f" and standstill noise {noise * scale:.3g} {unit}"
    raise ConfigError(f"{text}: use at least {floor * scale:.3g} {unit}")


@dataclass(frozen=True)
class RobotStatus:
    enabled: bool
    moving: bool
    error: bool = False
    error_code: int | None = None
    error_text: str = ""
    protective_stop: bool = False
    emergency_stop: bool = False
    mode: str = ""

    @property
    def ok(self) -> bool:
        return self.enabled and not (self.error or self.protective_stop or self.emergency_stop)


@dataclass(frozen=True)
class PoseSample:
    """Flange pose in the base frame, read in one atomic transaction.

    ``t_robot_s``: the controller's own clock if it sends one (RSI IPOC/1000, RTDE timestamp).
    """

    base_from_flange: Pose
    t_monotonic_s: float = field(default_factory=time.monotonic)
    t_host_s: float = field(default_factory=time.time)
    t_robot_s: float | None = None
    measured: bool = True


@dataclass(frozen=True)
class JointSample:
    joints_rad: NDArray[np.float64]
    t_monotonic_s: float = field(default_factory=time.monotonic)
    t_host_s: float = field(default_factory=time.time)
    t_robot_s: float | None = None
    measured: bool = True


@dataclass(frozen=True)
class SettledSample:
    """An averaged standstill reading to pair with a tracker measurement.

    ``pose_spread_mm`` / ``angle_spread_rad`` / ``joint_spread_rad``: the largest deviation of any
    sample from the average during the dwell.
    """

    base_from_flange: Pose
    joints_rad: NDArray[np.float64]
    n_samples: int
    pose_spread_mm: float
    angle_spread_rad: float
    joint_spread_rad: float
    t_start_s: float
    t_end_s: float


@dataclass(frozen=True)
class SafetyEnvelope:
    """Where the flange may go and how fast, in the robot base frame.

    ``box_min_mm`` / ``box_max_mm``: axis-aligned box for the flange origin (base frame, mm).
    A linear move between two points in the box stays in it (the box is convex).
    ``max_step_mm``: the longest single Cartesian move. ``joint_limits_rad``: (n, 2) lower/upper.
    """

    box_min_mm: tuple[float, float, float] = (-3000.0, -3000.0, -1000.0)
    box_max_mm: tuple[float, float, float] = (3000.0, 3000.0, 3000.0)
    max_linear_speed_mm_s: float = 250.0
    max_angular_speed_rad_s: float = 0.5
    max_joint_speed_rad_s: float = 0.5
    max_step_mm: float = 2000.0
    joint_limits_rad: tuple[tuple[float, float], ...] | None = None
    max_joint_accel_rad_s2: float | None = None

    def check_point(self, p_mm: NDArray[np.float64], what: str = "target") -> None:
        p = np.asarray(p_mm, dtype=np.float64).reshape(3)
        lo, hi = np.asarray(self.box_min_mm), np.asarray(self.box_max_mm)
        if not np.all(np.isfinite(p)):
            raise SafetyError(f"{what}: position is not finite: {p}")
        bad = [ax for ax, v, a, b in zip("xyz", p, lo, hi, strict=True) if not a <= v <= b]
        if bad:
            raise SafetyError(
                f"{what}: flange position ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm leaves the safety "
                f"box [{lo.tolist()} .. {hi.tolist()}] mm (base frame) on axis {', '.join(bad)}"
            )

    def check_linear_move(self, start: Pose, target: Pose, speed_mm_s: float) -> None:
        self.check_point(target.translation_mm)
        if not 0 < speed_mm_s <= self.max_linear_speed_mm_s:
            raise SafetyError(
                f"linear speed {speed_mm_s:g} mm/s outside (0, {self.max_linear_speed_mm_s:g}] mm/s"
            )
        step = float(np.linalg.norm(target.translation_mm - start.translation_mm))
        if step > self.max_step_mm:
            raise SafetyError(f"move of {step:.1f} mm exceeds max_step_mm = {self.max_step_mm:g}")

    def check_joints(self, q_rad: NDArray[np.float64], speed_rad_s: float | None = None) -> None:
        q = np.asarray(q_rad, dtype=np.float64).ravel()
        if not np.all(np.isfinite(q)):
            raise SafetyError(f"joint target is not finite: {q}")
        if self.joint_limits_rad is not None:
            if len(self.joint_limits_rad) != q.size:
                raise SafetyError(f"joint target has {q.size} joints, limits have "
                                  f"{len(self.joint_limits_rad)}")
            for i, (v, (a, b)) in enumerate(zip(q, self.joint_limits_rad, strict=True)):
                if not a <= v <= b:
                    raise SafetyError(
                        f"joint A{i + 1} target {np.degrees(v):.2f}° outside its limits "
                        f"[{np.degrees(a):.1f}°, {np.degrees(b):.1f}°]"
                    )
        if speed_rad_s is not None and not 0 < speed_rad_s <= self.max_joint_speed_rad_s:
            raise SafetyError(f"joint speed {speed_rad_s:g} rad/s outside (0, "
                              f"{self.max_joint_speed_rad_s:g}] rad/s")


class Robot(Device[dict[str, str]]):
    """A robot controller. Use as a context manager; :meth:`close` is idempotent.

    Moves block until the controller reports the motion finished (or ``timeout_s`` passes, which
    stops the robot and raises :class:`~robcal.errors.DeviceTimeoutError`). :meth:`stop` may be
    called from another thread (e.g. a Ctrl-C handler) while a move blocks.
    """

    name: str = "abstract"
    capabilities: Capabilities

    device_kind = "robot"

    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot]") -> Self:
        """Build (not connect) the driver from its option table (``[robot.options]``) and the
        safety envelope every move is checked against: an unknown key or a bad value is a
        :class:`~robcal.errors.ConfigError` naming ``where`` and the key
        (:func:`robcal.drivers.options.options_from_table`). The registry
        (:func:`robcal.drivers.registry.open_robot`) builds every robot this way; each registered
        driver implements it."""
        raise NotImplementedError(f"{cls.__name__} is not built from an option table")

    def __init__(self, envelope: SafetyEnvelope | None = None) -> None:
        super().__init__()
        self.envelope = envelope or SafetyEnvelope()
        #: joint speed along straight-line moves (robcal.drivers.path_limits.PathLimiter), set
        #: when the arm's nominal kinematics are known: move_linear lowers its speed to it
        self.path_limit: Any = None
        #: acceleration and jerk of every joint on a joint path (a back-end sets its own)
        self.joint_path_accel_rad_s2 = math.radians(60.0)
        self.joint_path_jerk_rad_s3 = math.radians(600.0)

    def joint_path_dynamics(self) -> tuple[float, float, float | None]:
        """What a joint path of this back-end runs at: every joint's acceleration (rad/s²), jerk
        (rad/s³) and a joint-speed cap of the back-end's own (rad/s; None: only ``[safety]``'s
        and the arm's). The pre-flight plans with the same values the move runs with."""
        return self.joint_path_accel_rad_s2, self.joint_path_jerk_rad_s3, None

    @property
    def device_name(self) -> str:
        return self.name

    # ---- reads ----------------------------------------------------------------------------
    def status(self) -> RobotStatus:
        self._require_open()
        return self._status_internal()

    def read_pose(self) -> PoseSample:
        """Flange pose in the base frame (``base_from_flange``), one atomic read."""
        self._require_open()
        return self._read_pose_internal()

    def read_joints(self) -> JointSample:
        self._require_open()
        return self._read_joints_internal()

    def read_pose_and_joints(self) -> tuple[PoseSample, JointSample]:
        """The flange pose and the joints of one reading (a back-end that samples its drives on
        a SYNC takes both from the same SYNC's PDOs); NotImplementedError when the back-end
        reads no joints."""
        self._require_open()
        return self._read_pose_and_joints_internal()

    # ---- moves ----------------------------------------------------------------------------
    def move_linear(self, target: Pose, *, speed_mm_s: float, accel_mm_s2: float | None = None,
                    timeout_s: float = 120.0) -> None:
        """Straight-line move of the flange to ``target`` (``base_from_flange``)."""
        self._require_open()
        if not self.capabilities.cartesian_moves:
            raise NotImplementedError(f"{self.name}: no Cartesian moves")
        _check_timing(self.name, timeout_s, accel_mm_s2)
        start = self._read_pose_internal().base_from_flange
        self.envelope.check_point(target.translation_mm)
        if self.path_limit is not None:
            q0 = None
            with contextlib.suppress(Exception):  # the IK from the pose when joints are not read
                q = np.asarray(self._read_joints_internal().joints_rad, dtype=np.float64)
                q0 = q if q.size == self.path_limit.kin.n_joints else None
            ps = self.path_limit(start, target, speed_mm_s, accel_mm_s2=accel_mm_s2, q_start=q0,
                                 what=f"{self.name} move to {np.round(target.translation_mm, 1).tolist()} mm")
            if ps.lowered:
                log.info("%s", ps.reason)
            speed_mm_s, accel_mm_s2 = ps.speed_mm_s, ps.accel_mm_s2
        self.envelope.check_linear_move(start, target, speed_mm_s)
        log.info("move_linear to %s mm at %g mm/s", np.round(target.translation_mm, 3), speed_mm_s)
        self._move_linear_internal(target, speed_mm_s, accel_mm_s2, timeout_s)

    def move_joints(self, q_rad: NDArray[np.float64], *, speed_rad_s: float,
                    accel_rad_s2: float | None = None, timeout_s: float = 120.0) -> None:
        self._require_open()
        if not self.capabilities.joint_moves:
            raise NotImplementedError(f"{self.name}: no joint moves")
        _check_timing(self.name, timeout_s, accel_rad_s2)
        q = np.asarray(q_rad, dtype=np.float64).ravel()
        self.envelope.check_joints(q, speed_rad_s)
        self._move_joints_internal(q, speed_rad_s, accel_rad_s2, timeout_s)

    def takes_joint_paths(self) -> bool:
        """Whether :meth:`move_joint_path` moves in joint space: the arm's kinematics are known
        (``path_limit``) and the back-end takes joint targets or declares ``joint_path_moves``."""
        c = self.capabilities
        return self.path_limit is not None and (c.joint_moves or c.joint_path_moves)

    def move_joint_path(self, target: Pose, *, line_speed_mm_s: float, accel_mm_s2: float | None = None,
                        timeout_s: float = 120.0) -> str:
        """Move the flange to ``target`` where no tool path is required: along a synchronous
        jerk-limited joint path (robcal.drivers.joint_path, checked against the joint limits and
        the safety box) when :meth:`takes_joint_paths`, else, or when that path's flange would
        leave the box, along a straight line at ``line_speed_mm_s``. Returns "joint" or "line"."""
        self._require_open()
        _check_timing(self.name, timeout_s, accel_mm_s2)
        if self.takes_joint_paths() and move_along_joint_path(self, target, timeout_s):
            return "joint"
        self.move_linear(target, speed_mm_s=line_speed_mm_s, accel_mm_s2=accel_mm_s2, timeout_s=timeout_s)
        return "line"

    def stop(self) -> None:
        """Stop motion now (controlled stop). Safe to call at any time, from any thread."""
        if self._open:
            self._stop_internal()

    def wait_settled(self, *, timeout_s: float = 30.0, pos_tol_mm: float | None = None,
                     ang_tol_rad: float | None = None, dwell_s: float = 0.5, n_avg: int = 10,
                     poll_s: float | None = None) -> SettledSample:
        """Wait until the controller says not moving and readings stay within tolerance for
        ``dwell_s``; return the average of the last ``n_avg`` readings with their spread.
        Tolerances default to 0.01 mm / 2e-5 rad or the driver's least (:meth:`Capabilities.
        min_pos_tol_mm`), whichever is larger; one below the least is a :class:`ConfigError`.
        ``poll_s``: the pause between readings, by default one state period of a back-end that
        declares ``max_state_rate_hz`` (no idle gap after standstill), else 20 ms."""
        caps = self.capabilities
        if poll_s is None:
            poll_s = min(0.02, 1.0 / caps.max_state_rate_hz) if caps.max_state_rate_hz > 0 else 0.02
        if pos_tol_mm is None:
            pos_tol_mm = max(0.01, caps.min_pos_tol_mm())
        if ang_tol_rad is None:
            ang_tol_rad = max(2e-5, caps.min_ang_tol_rad())
        check_tolerance(caps, self.name, "settle pos_tol_mm", pos_tol_mm)
        check_tolerance(caps, self.name, "settle ang_tol_rad", ang_tol_rad, angle=True)
        self._require_open()
        deadline = time.monotonic() + timeout_s
        window: list[tuple[PoseSample, JointSample]] = []
        window_start = time.monotonic()
        while True:
            now = time.monotonic()
            if now > deadline:
                raise DeviceTimeoutError(f"{self.name}: robot did not settle within {timeout_s:g} s")
            st = self._status_internal()
            if st.error or st.protective_stop or st.emergency_stop:
                raise RobotFaultError(f"{self.name}: robot fault while settling: {st.error_text}",
                                      code=st.error_code, device=self.name)
            sample = self._read_pose_and_joints_internal()
            if st.moving or (window and not _within(window[0], sample, pos_tol_mm, ang_tol_rad)):
                window = []
                window_start = now
            window.append(sample)
            if not st.moving and now - window_start >= dwell_s and len(window) >= min(n_avg, 2):
                return _average(window[-n_avg:], window_start, now)
            time.sleep(poll_s)

    # ---- for back-ends -----------------------------------------------------------------------
    def _arrival_gap(self, target: Pose | NDArray[np.float64]) -> tuple[float, float, str]:
        """How far the robot is from ``target`` now: a :class:`Pose` (``base_from_flange``) is
        compared with a fresh pose reading (distance mm, rotation angle deg), a joint vector
        (rad) with a fresh joint reading (0 mm, the largest joint error deg). Returns
        ``(mm, deg, text)``, ``text`` saying it for an error message."""
        if isinstance(target, Pose):
            dp, da = pose_gap(self._read_pose_internal().base_from_flange, target)
            return dp, da, f"{dp:.4f} mm / {da:.4f}° from its target"
        q = self._read_joints_internal().joints_rad
        dq = float(np.degrees(np.max(np.abs(np.asarray(q, dtype=np.float64) - target))))
        return 0.0, dq, f"{dq:.4f}° from its joint target (largest joint error)"

    def _wait_arrived(self, target: Pose | NDArray[np.float64], *, tol_mm: float, tol_deg: float,
                      deadline: float, fail: Callable[[str, bool], BaseException],
                      poll: Callable[[], bool] | None = None, start_by: float | None = None,
                      poll_s: float = 0.005) -> None:
        """Block until the robot is at ``target`` (see :meth:`_arrival_gap`): within ``tol_mm``
        and ``tol_deg`` (a joint target: every joint within ``tol_deg``).

        Each round first calls ``poll()`` (the driver's fault watch: it raises for a fault, and
        returns True while the controller still reports motion, which keeps the wait going even
        when the reading is close), then reads. ``start_by`` (monotonic s): a controller that
        has never reported motion and is not at the target by then has not taken the move.
        Failing, it raises ``fail(text, no_start)``: ``text`` the last gap (:meth:`_arrival_gap`),
        ``no_start`` True when it was ``start_by`` that passed; the callback stops the robot where
        the driver must. A ``deadline`` already past takes one reading: an arrival check.
        Times are ``time.monotonic()``; ``poll_s`` the pause between rounds."""
        started = False
        while True:
            moving = poll() if poll is not None else False
            started = started or moving
            dp, da, text = self._arrival_gap(target)
            close = dp <= tol_mm and da <= tol_deg
            if close and not moving:
                return
            now = time.monotonic()
            if start_by is not None and not started and not close and now > start_by:
                raise fail(text, True)
            if now > deadline:
                raise fail(text, False)
            time.sleep(poll_s)

    # ---- optional ---------------------------------------------------------------------------
    def check_arrival_tolerances(self, where: str) -> None:
        """Refuse arrival tolerance options (``arrive_tol_mm`` / ``arrive_tol_deg`` of the
        driver's ``options``, where it has them; 0 = the driver's own default) below the
        declared resolution and standstill noise (:func:`check_tolerance`); called by
        :func:`robcal.drivers.registry.open_robot` for every back-end."""
        o = getattr(self, "options", None)
        mm, deg = getattr(o, "arrive_tol_mm", None), getattr(o, "arrive_tol_deg", None)
        if isinstance(mm, (int, float)) and mm > 0:
            check_tolerance(self.capabilities, self.name, f"{where}.arrive_tol_mm", float(mm))
        if isinstance(deg, (int, float)) and deg > 0:
            check_tolerance(self.capabilities, self.name, f"{where}.arrive_tol_deg", math.radians(deg),
                            angle=True, unit="deg")

    def link_stats(self) -> dict[str, Any] | None:
        """Statistics of the link to the controller since connect, JSON-ready, or None when the
        back-end keeps none (the default). Streaming back-ends report at least ``cycles``,
        ``late_cycles``, ``missed_cycles``, ``stale_frames``, ``cycle_ms`` and ``latency_ms``
        (percentiles "p50", "p90", "p99", "p99.9", "max"); the run journals it, ``robcal robot
        move`` prints it. Safe to call at any time, also after close."""
        return None

    # ---- hooks ----------------------------------------------------------------------------
    @abc.abstractmethod
    def _status_internal(self) -> RobotStatus: ...

    @abc.abstractmethod
    def _read_pose_internal(self) -> PoseSample: ...

    @abc.abstractmethod
    def _read_joints_internal(self) -> JointSample: ...

    @abc.abstractmethod
    def _stop_internal(self) -> None: ...

    def _read_pose_and_joints_internal(self) -> tuple[PoseSample, JointSample]:
        """Both of one reading; the default reads them one after the other (a back-end whose pose
        and joints come from one sample overrides it)."""
        return self._read_pose_internal(), self._read_joints_internal()

    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        raise NotImplementedError

    def _move_joints_internal(self, q_rad: NDArray[np.float64], speed_rad_s: float,
                              accel_rad_s2: float | None, timeout_s: float) -> None:
        raise NotImplementedError

    def _move_joint_path_internal(self, move: JointMove, target: Pose, timeout_s: float) -> None:
        """Execute a checked joint path (only for a back-end declaring ``joint_path_moves``)."""
        raise NotImplementedError


def _check_timing(name: str, timeout_s: float, accel: float | None) -> None:
    """A move needs a positive deadline and, if given, a positive acceleration (nothing is sent
    otherwise)."""
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ConfigError(f"{name}: move timeout {timeout_s!r} s: expected a number > 0")
    if accel is not None and not (math.isfinite(accel) and accel > 0):
        raise ConfigError(f"{name}: move acceleration {accel!r}: expected a number > 0")


def pose_gap(a: Pose, b: Pose) -> tuple[float, float]:
    """Distance of the origins (mm) and the angle of the relative rotation (deg) of two poses in
    the same frame."""
    return (float(np.linalg.norm(a.translation_mm - b.translation_mm)),
            math.degrees(rotation_angle_rad(a.rotation.T @ b.rotation)))


def _within(a: tuple[PoseSample, JointSample], b: tuple[PoseSample, JointSample],
            pos_tol_mm: float, ang_tol_rad: float) -> bool:
    pa, pb = a[0].base_from_flange, b[0].base_from_flange
    dp = float(np.linalg.norm(pa.translation_mm - pb.translation_mm))
    da = rotation_angle_rad(pa.rotation.T @ pb.rotation)
    return dp <= pos_tol_mm and da <= ang_tol_rad


def _average(window: list[tuple[PoseSample, JointSample]], t0: float, t1: float) -> SettledSample:
    ref = window[0][0].base_from_flange
    ts = np.array([s[0].base_from_flange.translation_mm for s in window])
    # average rotation: mean of small rotation vectors about the first sample
    dws = np.array([log_so3(ref.rotation.T @ s[0].base_from_flange.rotation) for s in window])
    r_mean = ref.rotation @ exp_so3(dws.mean(axis=0))
    t_mean = ts.mean(axis=0)
    qs = np.array([s[1].joints_rad for s in window])
    q_mean = qs.mean(axis=0)
    return SettledSample(
        base_from_flange=Pose(r_mean, t_mean),
        joints_rad=q_mean,
        n_samples=len(window),
        pose_spread_mm=float(np.linalg.norm(ts - t_mean, axis=1).max()),
        angle_spread_rad=float(np.linalg.norm(dws - dws.mean(axis=0), axis=1).max()),
        joint_spread_rad=float(np.abs(qs - q_mean).max()),
        t_start_s=t0,
        t_end_s=t1,
    )
