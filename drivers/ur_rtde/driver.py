"""The ``ur-rtde`` driver: Universal Robots CB3 / e-Series controllers through ``ur_rtde`` 1.6.5.

Why one module of ~570 lines: one class, the Robot side of one controller session (the
TCP-offset handling, the fault mapping, the stop and its read-back and the stall watchdog share
its state). Beside it: the options (options.py), the link to the worker process (link.py) and
the worker that holds ur_rtde itself (_worker.py).

**Where ur_rtde runs.** ``ur_rtde``'s constructors hold the GIL while they wait for the
controller, with no timeout on the RTDE handshake, so they run in a worker process of their own
(:mod:`._worker`, started per connection) that this driver talks to over a socket pair with a
deadline on every call. A controller that is absent, silent or half-open therefore costs a
bounded wait (``port_timeout_s`` for the TCP pre-check of ports 30004, 29999 and 30003, then
``connect_timeout_s`` for the handshake and script upload) and a clear message, and the
procedure's own threads (Ctrl-C, the tracker, the journal) keep running meanwhile.

**What happens at connect.** Dashboard (29999): version, serial number and model; on e-Series
the robot must be in remote control (:class:`~robcal.errors.RemoteControlError` otherwise, for
every host — ur_rtde itself skips that check for ``localhost``). RTDE (30004): the robot must be
powered, brakes released, not protective- or emergency-stopped; the driver never unlocks,
powers on or releases brakes: that is the operator's decision on the pendant. A program already
running is refused unless ``replace_running_program`` (ur_rtde stops it and uploads its own
control script to port 30003, which *replaces* whatever the robot was running); ur_rtde's own
``rtde_control`` left running by an earlier session (a crash, a lost link) is replaced. Then the TCP:
with ``tcp = "zero"`` (default) the controller's TCP offset is read, set to zero for the
session (so ``actual_TCP_pose`` is the flange, UR's ``tool0``) and restored at :meth:`close`;
with ``tcp = "compose"`` it is left as it is and the flange is computed as
``base_from_tcp · tcp⁻¹``. The identity (journaled) records which, and the user's offset.

**Moves** are sent asynchronously (``moveL``/``moveJ`` with ``asynchronous=True``) and watched
here: the async progress word (done when the operation id has changed and "running" is clear),
``safety_status_bits`` (bit 2 protective stop, bits 5-7 emergency stops), ``runtime_state``
(the control script must be PLAYING), and arrival at the target. So :meth:`stop` works from any
thread (``stopL``/``stopJ``) and every fault is a typed :class:`~robcal.errors.RobotFaultError`
subclass; the run stops resumably. **Every fault during a move** ends with one of the stop
outcomes (:mod:`robcal.drivers.stop_outcome`, docs/robots.md): with the RTDE link alive,
``stopL``/``stopJ`` (not after the controller's own protective/emergency stop or a stopped
program: the arm is already stopping) and the receive interface read back until ``actual_qd``
is zero ("stopped, confirmed"); with the link lost (stalled stream, dropped connection, the
worker gone) the program is stopped through a fresh dashboard connection (``stop``, then
``programState`` read back). :meth:`close` stops the control script, after a fault too (then
through the dashboard). UR's ``moveL`` takes one tool speed; it has no separate
orientation speed, so ``max_angular_speed_rad_s`` of the safety envelope is not enforced by this
back-end (the safety configuration of the controller limits it).

**Readings** are one RTDE sample each: ``timestamp``, ``actual_TCP_pose``, ``actual_q`` read
between two reads of the same timestamp (retried when a packet arrived in between), so pose,
joints and the controller's time belong together. ur_rtde's getters keep returning the last
values after its receive thread died, so every read checks that the controller timestamp
advances: stuck for ``stall_timeout_s`` is a :class:`~robcal.errors.ConnectionLostError`.

Units: UR metres and rotation vectors are converted here only (mm and rotation matrices inside).
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from importlib.util import find_spec
from typing import Any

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
    SettledSample,
)
from robcal.drivers.stop_outcome import STOP_CONFIRMED, STOP_NOT_SENT, STOP_SENT, with_stop_outcome
from robcal.errors import (
    ConfigError,
    ConnectionLostError,
    DeviceTimeoutError,
    EmergencyStopError,
    ProgramStoppedError,
    ProtectiveStopError,
    ProtocolError,
    RemoteControlError,
    RobcalError,
    RobotFaultError,
)
from robcal.geometry import Pose

from .link import WorkerFault, WorkerLink
from .options import UrRtdeOptions

__all__ = ["INSTALL_HINT", "PORTS", "UrRtdeOptions", "UrRtdeRobot", "ur_rtde_available"]

log = logging.getLogger(__name__)

PORTS = {"RTDE": 30004, "dashboard": 29999, "script": 30003}
_PROTECTIVE = 1 << 2
_ESTOPS = (1 << 5) | (1 << 6) | (1 << 7)
_RUNTIME = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
          4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
ARRIVAL_WAIT_S = 0.3
STOP_CONFIRM_S = 1.0  # after a fault: how long the read-back waits for actual_qd = 0 (wall s)
STANDSTILL_RAD_S = 1e-4
PROGRAM_STOP_CAUSE_S = 0.2  # a program seen stopped: how long to look for its safety cause (wall s)
INSTALL_HINT = ("the ur-rtde driver needs the ur_rtde package (pip install 'robcal[ur]'); it has "
                "wheels for CPython 3.11 and 3.12 on x86-64 Linux only, so use one of those "
                "Pythons for a UR robot")


def ur_rtde_available() -> bool:
    return find_spec("rtde_control") is not None and find_spec("rtde_receive") is not None


class UrRtdeRobot(Robot):
    """The ``ur-rtde`` back-end. See the module docstring."""

    name = "ur-rtde"

    def __init__(self, options: UrRtdeOptions, *, envelope: SafetyEnvelope | None = None) -> None:
        super().__init__(envelope)
        if not ur_rtde_available():
            raise ConfigError(f"robot driver 'ur-rtde': {INSTALL_HINT}")
        self.options = options
        self.capabilities = Capabilities(
            cartesian_moves=True, joint_moves=True, streaming=False, native_rotation="ur_rotvec",
            pose_resolution_mm=1e-9, angle_resolution_rad=1e-12, joint_resolution_rad=1e-12,
            measured_pose=True, measured_joints=True, n_joints=6, max_state_rate_hz=500.0)
        self._link: WorkerLink | None = None
        self._tcp_user = Pose.identity()
        self._tcp_zeroed = False
        self._last_t: float | None = None
        self._last_change = 0.0
        self._fault: BaseException | None = None
        self._stop_requested = threading.Event()
        self._moving: str | None = None  # "linear" | "joint" while a move runs
        self._script_stopped = False  # the program was stopped through the dashboard
        self.samples_read = 0

    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot]") -> UrRtdeRobot:
        table = {k: v for k, v in dict(options).items() if k not in ("driver", "name")}
        opts = options_from_table(UrRtdeOptions, table, where=where, driver="ur-rtde", required=("host",))
        return cls(opts, envelope=envelope)

    # ---- connect / close ------------------------------------------------------------------
    def _connect_internal(self) -> dict[str, str]:
        o = self.options
        for what, port in PORTS.items():
            try:
                socket.create_connection((o.host, port), timeout=o.port_timeout_s).close()
            except OSError as exc:
                why = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
                raise ConnectionLostError(
                    f"ur-rtde: no UR controller at {o.host}: its {what} port {port} is not reachable "
                    f"({why} within {o.port_timeout_s:g} s); check the address, the network and that "
                    "the controller is booted") from None
        link = WorkerLink(o.host)
        self._link = link
        self._fault = None
        self._script_stopped = False
        self._last_t = None
        try:
            info = link.call("connect", o.connect_timeout_s, host=o.host, frequency=o.frequency_hz,
                             upper_range=o.upper_range_registers,
                             replace_running_program=o.replace_running_program, tcp_mode=o.tcp)
        except DeviceTimeoutError:
            raise ConnectionLostError(
                f"ur-rtde: the controller at {o.host} accepts connections but did not complete the "
                f"RTDE handshake and control-script start within {o.connect_timeout_s:g} s (is it a UR "
                f"controller? ur_rtde said: {link.last_output()})") from None
        except WorkerFault as exc:
            link.kill()
            self._link = None
            raise self._connect_error(exc, link) from None
        except BaseException:
            link.kill()
            self._link = None
            raise
        self._tcp_user = Pose.from_ur(info["tcp_user"])
        self._tcp_zeroed = bool(info.get("tcp_zeroed"))
        self._sample()  # the stream runs
        tcp_txt = ", ".join(f"{v:.6g}" for v in info["tcp_user"])
        return {
            "controller": f"UR {info['version']}",
            "model": str(info.get("model", "")),
            "serial": str(info.get("serial", "")),
            "tcp_mode": ("flange: TCP offset set to zero for the session, the user's restored at close"
                         if self._tcp_zeroed else "flange computed from the controller's TCP pose and "
                         "its TCP offset"),
            "tcp_user_m_rotvec": f"[{tcp_txt}]",
            "address": o.host,
        }

    def _connect_error(self, exc: WorkerFault, link: WorkerLink) -> Exception:
        host = self.options.host
        msg = str(exc)
        if exc.kind == "remote_off":
            return RemoteControlError(f"ur-rtde: the robot at {host} is in local control: switch the "
                                      "pendant to remote control (e-Series: the icon at the top right)",
                                      device=self.name)
        if exc.kind == "protective_stop":
            return ProtectiveStopError(f"ur-rtde: the robot at {host} is in a protective stop ({msg}): "
                                       "inspect the cause and unlock it on the pendant", device=self.name)
        if exc.kind == "emergency_stop":
            return EmergencyStopError(f"ur-rtde: an emergency stop is active at {host} ({msg}): release "
                                      "it, power on and release the brakes on the pendant", device=self.name)
        if exc.kind == "not_ready":
            return RobotFaultError(f"ur-rtde: the robot at {host} is not ready ({msg}): power it on and "
                                   "release the brakes on the pendant", device=self.name)
        if exc.kind == "program_running":
            return ProgramStoppedError(
                f"ur-rtde: a program is running on the robot at {host} ({msg}); ur_rtde would stop it "
                "and upload its own control script: stop it on the pendant, or set "
                "replace_running_program = true", device=self.name)
        if exc.kind == "script":
            return ProgramStoppedError(
                f"ur-rtde: the controller at {host} did not run ur_rtde's control script ({msg}); it "
                "refuses programs from the network when it is in local control, shows a popup, or a "
                f"safety condition holds: check the pendant. ur_rtde said: {link.last_output()}",
                device=self.name)
        if exc.kind == "dashboard":
            return ConnectionLostError(
                f"ur-rtde: the controller at {host} accepts connections but its dashboard server "
                f"(port 29999) did not answer ({msg}): is it a UR controller, and booted?")
        if exc.kind == "in_use":
            return RobotFaultError(
                f"ur-rtde: the controller at {host} refuses the RTDE input registers ur_rtde needs: "
                "another RTDE client or a fieldbus (EtherNet/IP, PROFINET, Modbus) owns them; free them "
                "or set upper_range_registers = true", device=self.name)
        if exc.kind == "unsupported":
            return ConfigError(f"ur-rtde: {msg}")
        return ConnectionLostError(f"ur-rtde: connecting to {host} failed: {msg}")

    def _close_internal(self) -> None:
        link, self._link = self._link, None
        if link is None:
            return
        restore = self._tcp_user.to_ur() if self._tcp_zeroed else None
        if self._fault is not None:  # the link is gone or stalled: ur_rtde would only wait
            if restore is not None:
                log.warning("ur-rtde: the link to %s was lost, so the TCP offset %s (m, rotation "
                            "vector) was not restored: set it on the pendant", self.options.host, restore)
            link.kill()
            if not self._script_stopped:  # the control script must not outlive the session
                outcome = self._dashboard_stop()
                (log.info if outcome == STOP_CONFIRMED else log.warning)(
                    "ur-rtde close after a fault: dashboard stop: %s", outcome)
            return
        try:
            if not link.dead:
                out = link.call("close", self.options.call_timeout_s, restore_tcp=restore)
                if restore is not None and not out.get("tcp_restored"):
                    log.warning("ur-rtde: could not restore the TCP offset %s on %s (%s): set it on the "
                                "pendant", restore, self.options.host, out.get("error", "script not running"))
        except Exception as exc:
            log.warning("ur-rtde: closing the session on %s: %s", self.options.host, exc)
        finally:
            link.finish()

    # ---- the worker -------------------------------------------------------------------------
    def _call(self, op: str, **args: Any) -> Any:
        return self._on_channel("control", op, watch=self._watch, **args)

    def _on_channel(self, channel: str, op: str, *, watch: Any = None, **args: Any) -> Any:
        """One call on the worker's ``control`` or ``readings`` channel, its failures mapped: no
        answer in time or the worker gone faults the session (a ConnectionLostError, raised now
        and on every later call), an error ur_rtde raised is a ProtocolError."""
        if self._fault is not None:
            raise self._fault
        link = self._link
        if link is None:
            raise ConnectionLostError("ur-rtde: not connected")
        try:
            return getattr(link, channel).call(op, self.options.call_timeout_s, watch=watch, **args)
        except DeviceTimeoutError as exc:
            self._fault = ConnectionLostError(f"ur-rtde: {exc} (the connection to {self.options.host} "
                                              "is considered lost)")
            raise self._fault from None
        except ConnectionLostError as exc:
            self._fault = exc
            raise
        except WorkerFault as exc:
            raise ProtocolError(f"ur-rtde: {op} failed: {exc}") from None

    def _watch(self) -> None:
        """While a control call waits inside ur_rtde: the stream must keep running."""
        self._sample()

    def _sample(self) -> dict[str, Any]:
        s = self._on_channel("readings", "sample")
        now = time.monotonic()
        t = float(s["t"])
        if not s["connected"]:
            self._fault = ConnectionLostError(f"ur-rtde: the RTDE connection to {self.options.host} was "
                                              "lost (ur_rtde reports it disconnected)")
            raise self._fault
        if self._last_t is None or t != self._last_t:
            self._last_t, self._last_change = t, now
        elif now - self._last_change > self.options.stall_timeout_s:
            self._fault = ConnectionLostError(
                f"ur-rtde: the RTDE stream from {self.options.host} stalled: the controller timestamp "
                f"stayed at {t:.3f} s for {now - self._last_change:.2f} s")
            raise self._fault
        self.samples_read += 1
        s["t_mono"] = now
        return s

    def _check_safety(self, s: dict[str, Any], during: str) -> None:
        if (int(s["runtime"]) != 2 or not s["program"]) and not int(s["bits"]) & (_ESTOPS | _PROTECTIVE):
            s = self._cause_of_program_stop(s)
        bits = int(s["bits"])
        host = self.options.host
        if bits & _ESTOPS:
            raise EmergencyStopError(f"ur-rtde: emergency stop at {host} {during} (safety status bits "
                                     f"{bits:#x}); release it and restart on the pendant", device=self.name)
        if bits & _PROTECTIVE:
            raise ProtectiveStopError(f"ur-rtde: protective stop at {host} {during} (safety status bits "
                                      f"{bits:#x}); inspect the cause and unlock it on the pendant, then "
                                      "resume the run", device=self.name)
        if int(s["mode"]) != 7:
            m = int(s["mode"])
            raise RobotFaultError(f"ur-rtde: robot mode {_MODES.get(m, m)} at {host} {during}",
                                  device=self.name)
        if int(s["runtime"]) != 2 or not s["program"]:
            st = _RUNTIME.get(int(s["runtime"]), s["runtime"])
            raise ProgramStoppedError(f"ur-rtde: the control program on {host} is {st} {during} (stopped "
                                      "on the pendant, a runtime error, or another program took over); "
                                      "reconnect to upload it again", device=self.name)

    def _cause_of_program_stop(self, s: dict[str, Any]) -> dict[str, Any]:
        """The program was seen not running with no safety stop in the same sample: the control
        interface (program running) and the receive interface (safety bits, mode) are two RTDE
        streams, so a protective or emergency stop that paused the program can show there a few
        packets later. Read a few more samples (at most ``PROGRAM_STOP_CAUSE_S``) and return the
        first that names a safety stop or a robot mode other than RUNNING, else the last."""
        end = time.monotonic() + PROGRAM_STOP_CAUSE_S
        while time.monotonic() < end:
            time.sleep(0.01)
            try:
                nxt = self._sample()
            except RobcalError:
                break
            s = nxt
            if int(s["bits"]) & (_ESTOPS | _PROTECTIVE) or int(s["mode"]) != 7:
                break
        return s

    def _pose_of(self, s: dict[str, Any]) -> Pose:
        p = Pose.from_ur(s["pose"])
        return p if self._tcp_zeroed else p @ self._tcp_user.inverse()

    # ---- reads -------------------------------------------------------------------------------
    def _read_pose_internal(self) -> PoseSample:
        s = self._sample()
        return PoseSample(self._pose_of(s), t_monotonic_s=s["t_mono"], t_robot_s=float(s["t"]))

    def _read_joints_internal(self) -> JointSample:
        s = self._sample()
        return JointSample(np.asarray(s["q"], dtype=np.float64), t_monotonic_s=s["t_mono"],
                           t_robot_s=float(s["t"]))

    def read_state(self) -> dict[str, Any]:
        """The controller's own values of one RTDE sample, in UR units (``robcal robot read``)."""
        self._require_open()
        s = self._sample()
        return {"timestamp_s": float(s["t"]), "actual_TCP_pose_m_rotvec": [round(v, 7) for v in s["pose"]],
                "safety_status_bits": int(s["bits"]), "runtime_state": _RUNTIME.get(int(s["runtime"])),
                "robot_mode": _MODES.get(int(s["mode"])), "tcp_offset_zeroed": self._tcp_zeroed}

    def _status_of(self, s: dict[str, Any]) -> RobotStatus:
        bits, mode, runtime = int(s["bits"]), int(s["mode"]), int(s["runtime"])
        moving = bool(s["async_running"]) or float(np.max(np.abs(s["qd"]))) > 1e-4
        err = ""
        if runtime != 2:
            err = f"control program {_RUNTIME.get(runtime, runtime)}"
        return RobotStatus(enabled=mode == 7 and runtime == 2, moving=moving, error=bool(err),
                           error_text=err, protective_stop=bool(bits & _PROTECTIVE),
                           emergency_stop=bool(bits & _ESTOPS),
                           mode=f"UR {_MODES.get(mode, mode)}, program {_RUNTIME.get(runtime, runtime)}")

    def _status_internal(self) -> RobotStatus:
        return self._status_of(self._sample())

    # ---- moves -------------------------------------------------------------------------------
    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        cmd = target if self._tcp_zeroed else target @ self._tcp_user
        a = (accel_mm_s2 or self.options.accel_mm_s2) / 1000.0
        self._run_move("linear", "movel", {"pose": cmd.to_ur(), "v": speed_mm_s / 1000.0, "a": a},
                       target, timeout_s)

    def _move_joints_internal(self, q_rad: NDArray[np.float64], speed_rad_s: float,
                              accel_rad_s2: float | None, timeout_s: float) -> None:
        if q_rad.size != 6:
            raise RobotFaultError(f"ur-rtde: expected 6 joint values, got {q_rad.size}", device=self.name)
        a = accel_rad_s2 or self.options.joint_accel_rad_s2
        self._run_move("joint", "movej", {"q": q_rad.tolist(), "v": speed_rad_s, "a": a}, q_rad, timeout_s)

    def _run_move(self, kind: str, op: str, args: dict[str, Any], target: Any, timeout_s: float) -> None:
        s0 = self._sample()
        self._check_safety(s0, "before the move")
        self._stop_requested.clear()
        deadline = time.monotonic() + timeout_s
        self._moving = kind
        try:
            self._watch_move(kind, op, args, s0, deadline, timeout_s)
        except RobcalError as exc:
            with_stop_outcome(exc, self._stop_after_fault(kind, exc))
            raise
        finally:
            self._moving = None
        if self._stop_requested.is_set():
            raise RobotFaultError("ur-rtde: the move was stopped before reaching its target",
                                  device=self.name)
        try:
            self._check_arrival(target)
        except RobcalError as exc:
            with_stop_outcome(exc, self._stop_after_fault(kind, exc))
            raise

    def _watch_move(self, kind: str, op: str, args: dict[str, Any], s0: dict[str, Any], deadline: float,
                    timeout_s: float) -> None:
        if not self._call(op, **args):
            s = self._sample()
            self._check_safety(s, f"when {op} was sent")
            raise RobotFaultError(f"ur-rtde: the controller refused {op} {args} (target "
                                  "unreachable or outside its safety limits? see the pendant's log)",
                                  device=self.name)
        op_id = None
        while True:
            s = self._sample()
            self._check_safety(s, "during the move")
            if op_id is None and s["async_id"] != s0["async_id"]:
                op_id = s["async_id"]
            if op_id is not None and not s["async_running"]:
                break
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"ur-rtde: move not finished within {timeout_s:g} s")
            time.sleep(0.005)

    # ---- the stop after a fault ---------------------------------------------------------------
    def _stop_after_fault(self, kind: str, exc: BaseException) -> str:
        """Stop the arm after ``exc`` ended a move, as far as the link allows; one of the stop
        outcomes (docs/robots.md). Never raises."""
        link = self._link
        if self._fault is not None or link is None or link.dead:
            return self._dashboard_stop()  # the RTDE link is lost: the dashboard is a link of its own
        # the controller's own stop: the arm is stopping already and the script is paused or
        # stopped (stopL would wait for it); else stopL/stopJ through ur_rtde
        own = isinstance(exc, (ProtectiveStopError, EmergencyStopError, ProgramStoppedError)) or (
            type(exc) is RobotFaultError and "robot mode" in str(exc))
        sent = own
        if not own:
            decel = (self.options.stop_decel_mm_s2 / 1000.0 if kind == "linear"
                     else self.options.stop_decel_rad_s2)
            try:
                link.call("stop", self.options.call_timeout_s, kind=kind, decel=decel)
                sent = True
            except DeviceTimeoutError:  # asked, no answer: the link is now considered lost
                self._fault = ConnectionLostError(f"ur-rtde: stop got no answer from {self.options.host}")
                return STOP_SENT
            except Exception as e:
                log.warning("ur-rtde: stop after a fault failed: %s", e)
        if sent and self._standstill():
            return STOP_CONFIRMED
        if own:  # not standing still: stop the program as well
            return self._dashboard_stop()
        return STOP_SENT if sent else self._dashboard_stop()

    def _standstill(self) -> bool:
        """The receive interface reports every joint at rest (``actual_qd``) within
        ``STOP_CONFIRM_S``."""
        end = time.monotonic() + STOP_CONFIRM_S
        while True:
            try:
                s = self._sample()
            except Exception:
                return False
            if not s["async_running"] and float(np.max(np.abs(s["qd"]))) <= STANDSTILL_RAD_S:
                return True
            if time.monotonic() > end:
                return False
            time.sleep(0.01)

    def _dashboard_stop(self) -> str:
        """``stop`` on a fresh dashboard connection (29999), then ``programState`` read back:
        confirmed when the controller says STOPPED. Never raises."""
        o = self.options
        t = min(o.call_timeout_s, 2.0)
        sent = False
        try:
            with socket.create_connection((o.host, PORTS["dashboard"]), timeout=o.port_timeout_s) as sock:
                sock.settimeout(t)
                rd = sock.makefile("r", encoding="utf-8", errors="replace")
                rd.readline()  # the welcome line
                sock.sendall(b"stop\n")
                sent = True
                reply = rd.readline().strip()
                if not reply.lower().startswith("stopped"):
                    log.warning("ur-rtde: dashboard stop answered %r", reply)
                    return STOP_SENT
                self._script_stopped = True
                sock.sendall(b"programState\n")
                state = rd.readline().strip()
                return STOP_CONFIRMED if state.upper().startswith("STOPPED") else STOP_SENT
        except OSError as exc:
            log.warning("ur-rtde: dashboard stop on %s: %s", o.host, exc)
            return STOP_SENT if sent else STOP_NOT_SENT

    def _check_arrival(self, target: Any) -> None:
        """The reading reaches the target. The control and the receive interface are two RTDE
        connections, so the receive side may still show the packet before the one that said
        "done": wait a few cycles (``ARRIVAL_WAIT_S``) before calling it a miss. For the same reason
        a protective or emergency stop that ended the move may show only now: each round checks the
        safety state, so the stop is reported as what it is, not as a miss."""
        o = self.options

        def watch() -> bool:
            self._check_safety(self._sample(), "at the end of the move")
            return False

        self._wait_arrived(target, tol_mm=o.arrive_tol_mm, tol_deg=o.arrive_tol_deg,
                           deadline=time.monotonic() + ARRIVAL_WAIT_S, poll=watch,
                           fail=lambda gap, _: RobotFaultError(f"ur-rtde: the move ended {gap}",
                                                               device=self.name))

    def _stop_internal(self) -> None:
        """stopL/stopJ now (a controlled stop along the path); from any thread."""
        link = self._link
        if link is None or link.dead or self._fault is not None:
            return  # lost: ur_rtde would only wait (a move's fault path used the dashboard)
        self._stop_requested.set()
        kind = self._moving or "linear"
        decel = (self.options.stop_decel_mm_s2 / 1000.0 if kind == "linear"
                 else self.options.stop_decel_rad_s2)
        try:
            link.call("stop", self.options.call_timeout_s, kind=kind, decel=decel)
        except Exception as exc:
            log.warning("ur-rtde: stop failed: %s", exc)

    def wait_settled(self, *, timeout_s: float = 30.0, pos_tol_mm: float = 0.01,
                     ang_tol_rad: float = 2e-5, dwell_s: float = 0.5, n_avg: int = 10,
                     poll_s: float = 0.02) -> SettledSample:
        """The controller's steady flag (``isSteady``), then readings stable for ``dwell_s``."""
        self._require_open()
        deadline = time.monotonic() + timeout_s
        while not self._call("steady"):
            self._check_safety(self._sample(), "while settling")
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"ur-rtde: the robot did not become steady within {timeout_s:g} s")
            time.sleep(poll_s)
        return super().wait_settled(timeout_s=max(0.1, deadline - time.monotonic()), pos_tol_mm=pos_tol_mm,
                                    ang_tol_rad=ang_tol_rad, dwell_s=dwell_s, n_avg=n_avg, poll_s=poll_s)
