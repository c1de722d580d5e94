"""A protocol-level mock of a Universal Robots controller (CB3 3.x, e-Series 5.x).

Why one module of ~540 lines: the controller itself, the one state every port's module reads and
writes (the program, the motion, the safety status, the faults on the cell's clock); each
protocol is a module of its own beside it.

It listens where a real controller does, on the controller's fixed ports of its own loopback
address (``127.0.0.N``, so several mocks run side by side), every port served by the shared TCP
server (:mod:`robcal.mocks.devices._serving`), one module per protocol:

- **RTDE, 30004** (:mod:`.rtde`): recipes, start/pause, data both ways; output recipes sent at
  their frequency on the controller's clock (at most 125 Hz on CB3, 500 Hz on e-Series), on the
  recipe's period grid: a starved mock drops the packets it missed, never sends them closer
  together than the period; replies always precede data, nothing is sent unprompted.
- **Dashboard, 29999** (:mod:`.dashboard`): a welcome line, then one reply line per command.
- **Script, 30003** (:mod:`.script`): a received program replaces the running one; ur_rtde's
  ``rtde_control`` is checked against :mod:`.contract` and emulated.
- **A JSON-lines side channel** for tests (``control_port``, :class:`ControlChannel`).

This module holds the state they all read and write under one lock (robot and safety mode,
program state, the move in progress, the arm), the controller cycle, the faults and the motion
(:mod:`.motion`: the profiles and the move).

**The arm** is the simulated cell's (docs/cell.md): joints move on the mock's clock along UR's
trapezoidal profiles; ``actual_q`` are the cell's joints, ``actual_TCP_pose`` comes from the
*nominal* model (what a factory-calibrated controller believes) composed with the active TCP
offset, while the tracker mock sees the cell's true arm. Units on the wire are UR's (m, rad,
rotation vectors); the cell works in mm.

**Faults** (``cell.faults``, target ``"robot"``; a counted fault with ``after_moves = N``
waits until the controller has started N moves, an event rather than a time):
``protective_stop`` (during a move, ``after_move_s`` of robot time into it: the arm
stops, ``safety_status_bits`` bit 2, the program pauses inside its move), ``emergency_stop``
(bits 6 and 7, power off, program stopped), ``program_stop`` (the operator stops the program),
``stall`` (no data packets: in a time window given by ``duration_s``, or counted, for
``for_s`` seconds of robot time), ``disconnect`` (every RTDE and dashboard connection is
closed), ``refuse_script`` (a program upload is ignored; ``variant = "close"``: the script port
closes the connection), ``remote_off`` (the pendant switched to local control: the dashboard
says so and uploads are refused). Counted faults are consumed when they apply.

The mock never imports robcal.drivers: it is written from the protocol documents.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.errors import UnreachableError
from robcal.geometry import Pose, log_so3
from robcal.mocks.devices._serving import Link, TcpLineServer
from robcal.mocks.devices.ur_controller.config import UrControllerConfig, bind, bind_auto
from robcal.mocks.devices.ur_controller.dashboard import Dashboard
from robcal.mocks.devices.ur_controller.fields import INPUTS, zero_of
from robcal.mocks.devices.ur_controller.motion import ROTATION_LEVER_M, Move, Profile
from robcal.mocks.devices.ur_controller.rtde import PackageBuffer, RtdeServer
from robcal.mocks.devices.ur_controller.script import ControlScript, ScriptPort
from robcal.mocks.devices.ur_controller.states import (
    ROBOT_MODE_POWER_OFF,
    ROBOT_MODE_RUNNING,
    RUNTIME_PAUSED,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    SAFETY_BIT_ESTOP,
    SAFETY_BIT_NORMAL,
    SAFETY_BIT_PROTECTIVE,
    SAFETY_BIT_ROBOT_ESTOP,
    SAFETY_MODE_NORMAL,
    SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_MODE_ROBOT_EMERGENCY_STOP,
)

log = logging.getLogger(__name__)


class ControlChannel:
    """The tests' side channel (``control_port``): one JSON request per line, one JSON reply."""

    def __init__(self, controller: UrController) -> None:
        self.controller = controller

    def handle(self, line: bytes, link: Link) -> None:
        try:
            out = self.controller.control(json.loads(line))
        except Exception as exc:
            out = {"error": repr(exc)}
        link.send(json.dumps(out).encode() + b"\n")


class UrController:
    """The mock controller. ``start()`` binds its ports and starts its clock; ``close()``."""

    def __init__(self, cell: Any, config: UrControllerConfig | None = None) -> None:
        self.cell = cell
        self.config = cfg = config or UrControllerConfig()
        self.versions = cfg.versions
        self.major, self.minor = self.versions[0], self.versions[1]
        self.rate_hz = float(cfg.rate_hz or (125.0 if self.major <= 3 else 500.0))
        cell_scale = float(getattr(cell.clock, "time_scale", 1.0))
        self.time_scale = float(cfg.time_scale if cfg.time_scale is not None else min(cell_scale, 8.0))
        self.kin = cell.robot.nominal
        self.lock = threading.RLock()
        self.stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: dict[str, TcpLineServer] = {}  # "rtde", "dashboard", "script", "control"
        self.rtde = RtdeServer(self)
        self.dashboard = Dashboard(self)
        self.script = ControlScript(self)
        self.host = cfg.host
        # controller state (UR units: m, rad)
        self.t = 0.0
        self.runtime_state = RUNTIME_STOPPED
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_MODE_NORMAL
        self.safety_bits = 1 << SAFETY_BIT_NORMAL
        self.remote_control = cfg.remote_control
        self.program_name = "<unnamed>"
        self.loaded_program: str | None = None  # the path every dashboard reply names it by
        self.program_kind = ""  # "rtde_control" while the emulated control script runs
        self.tcp_offset = np.zeros(6)
        self.payload_kg = 0.0
        self.inputs: dict[str, Any] = {n: zero_of(f.type) for n, f in INPUTS.items()}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.move: Move | None = None
        self._stop_profile_decel: float | None = None
        self.q_prev = np.array(cell.robot.joints_rad)
        self.qd = np.zeros(6)
        if cfg.start_joints_deg is not None:
            cell.robot.set_joints(np.radians(cfg.start_joints_deg))
            self.q_prev = np.array(cell.robot.joints_rad)
        self.packets_sent = 0
        self.errors: list[str] = []  # URScript runtime errors (the program stopped)
        self._thread_errors: list[str] = []  # the mock itself failed
        self.stalled = False
        self._control_port = 0
        self.moves_started = 0
        self._stall_until = -math.inf

    # ---- life cycle ---------------------------------------------------------------------
    @property
    def thread_errors(self) -> list[str]:
        """What failed in the mock's own threads (its servers' included)."""
        return self._thread_errors + [f"{name}: {e!r}" for name, srv in self._servers.items()
                                      for e in srv.errors]

    @property
    def addresses(self) -> dict[str, Any]:
        cfg = self.config
        out: dict[str, Any] = {"host": self.host, "rtde": cfg.rtde_port, "dashboard": cfg.dashboard_port,
                               "script": cfg.script_port, "version": ".".join(map(str, self.versions))}
        if self._control_port:
            out["control"] = self._control_port
        return out

    @property
    def dashboard_log(self) -> list[str]:
        return self.dashboard.log

    def start(self) -> UrController:
        if self._servers:
            return self
        cfg = self.config
        ports = [cfg.rtde_port, cfg.dashboard_port, cfg.script_port]
        if cfg.host == "auto":
            self.host, socks = bind_auto(ports)
        else:
            socks = [bind(cfg.host, p) for p in ports]
        self._control_port = 0
        servers = {
            "rtde": TcpLineServer(self.rtde, listener=socks[0], name="mock-ur-rtde", framer=PackageBuffer),
            "dashboard": TcpLineServer(self.dashboard, listener=socks[1], name="mock-ur-dashboard",
                                       overlong="close"),
            "script": TcpLineServer(ScriptPort(self), listener=socks[2], name="mock-ur-script",
                                    overlong="close"),
        }
        if cfg.control_port:
            ctl = bind(self.host, cfg.control_port if cfg.control_port > 0 else 0)
            self._control_port = ctl.getsockname()[1]
            servers["control"] = TcpLineServer(ControlChannel(self), listener=ctl, name="mock-ur-control")
        self._servers = servers
        for srv in servers.values():
            srv.start()
        self._spawn(self._loop, name="cycle")
        log.info("mock UR %s on %s (RTDE %d, dashboard %d, script %d), %g Hz, time scale %g",
                 self.addresses["version"], self.host, *ports, self.rate_hz, self.time_scale)
        return self

    def close(self) -> None:
        if self.stopping.is_set():
            return
        self.stopping.set()
        for srv in self._servers.values():
            with contextlib.suppress(RuntimeError):  # a failed thread: reported by thread_errors
                srv.stop()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(3.0)

    def __enter__(self) -> UrController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _spawn(self, target: Any, *args: Any, name: str) -> None:
        def run() -> None:
            try:
                target(*args)
            except Exception as exc:
                if not self.stopping.is_set():
                    log.exception("mock UR: %s failed", name)
                    self._thread_errors.append(f"{name}: {exc!r}")

        t = threading.Thread(target=run, name=f"mock-ur-{name}", daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()]
        self._threads.append(t)
        t.start()

    # ---- the cycle ------------------------------------------------------------------------
    def _loop(self) -> None:
        """The controller cycle. Robot time follows the wall clock (× the time scale) in whole
        cycles of ``1 / rate_hz``; an iteration runs at most every 2 ms of wall time, so with a
        time scale, or when this process was starved, one iteration advances several cycles and
        its packets carry the newest state (the guide: a client may miss packets, never get stale
        ones)."""
        robot_dt = 1.0 / self.rate_hz
        wall_per_cycle = robot_dt / self.time_scale
        period = max(wall_per_cycle, 0.002)
        normal = max(1, round(period / wall_per_cycle))  # cycles a punctual iteration advances
        t0 = time.monotonic()
        cycles = 0
        while not self.stopping.is_set():
            due = int((time.monotonic() - t0) / wall_per_cycle)
            n = due - cycles
            if n <= 0:
                time.sleep(max(0.0, t0 + (cycles + 1) * wall_per_cycle - time.monotonic()))
                continue
            cycles = due
            self._cycle(n, normal_cycles=normal)
            time.sleep(max(0.0, t0 + cycles * wall_per_cycle + period - time.monotonic()))

    def _cycle(self, n: int, *, normal_cycles: int = 1) -> None:
        """Advance ``n`` controller cycles at once and send the packets that are due.
        ``normal_cycles`` is what a punctual iteration advances (1, or more with a time scale);
        an iteration advancing more was starved, and the packets it missed are dropped."""
        robot_dt = 1.0 / self.rate_hz
        dt = n * robot_dt
        with self.lock:
            self._faults_tick()
            # an armed protective stop falls due inside this advance: move up to it, look again
            # (with a time scale one iteration advances many cycles; a short move could otherwise
            # start and end between two looks and the fault never land)
            due = self._protective_stop_due_in()
            if due is not None and 0.0 < due < dt:
                self._motion_tick(due)
                self._faults_tick()
                self._motion_tick(dt - due)
            else:
                self._motion_tick(dt)
            self.t += dt
            self.script.tick()
            q = self.cell.robot.joints_rad
            self.qd = (q - self.q_prev) / dt
            self.q_prev = q
            stalled = (self.cell.faults.active("robot", "stall") is not None
                       or self.t < self._stall_until)
            if stalled != self.stalled:
                log.warning("mock UR: data stream %s", "stalled" if stalled else "resumed")
                self.stalled = stalled
            conns = self.rtde.started()
            state = self._state() if conns and not stalled else None
        if state is not None:
            for c in conns:
                self.rtde.publish(c, state, late_s=normal_cycles * robot_dt)

    def _state(self) -> dict[str, Any]:
        q = self.cell.robot.joints_rad
        tcp = self.tcp_pose(q)
        target_q = q if self.move is None or self.move.q1 is None else self.move.q1
        playing = self.runtime_state == RUNTIME_PLAYING
        return {
            "timestamp": self.t, "actual_q": q.tolist(), "target_q": np.asarray(target_q).tolist(),
            "actual_qd": self.qd.tolist(), "target_qd": self.qd.tolist(),
            "actual_TCP_pose": tcp, "target_TCP_pose": tcp,
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode, "safety_status_bits": self.safety_bits,
            "runtime_state": self.runtime_state,
            "robot_status_bits": (1 if self.robot_mode != ROBOT_MODE_POWER_OFF else 0)
                                 | (2 if playing else 0),
            "speed_scaling": 1.0, "target_speed_fraction": 1.0, "payload": self.payload_kg,
            "joint_mode": [253 if self.robot_mode == ROBOT_MODE_POWER_OFF else 255] * 6,
            "joint_temperatures": [30.0] * 6, "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
        }

    def tcp_pose(self, q: NDArray[np.float64]) -> list[float]:
        flange = self.kin.fk(q)
        return (flange @ Pose.from_ur(self.tcp_offset)).to_ur()

    # ---- faults ---------------------------------------------------------------------------
    def _take(self, kind: str) -> Any:
        """A pending counted fault of ``kind`` that is due: its ``at_s`` (cell time) has come and,
        with ``after_moves = N``, the controller has started N moves (an event, not a time)."""
        faults = self.cell.faults
        pending = [f for f in faults.pending("robot", kind) if f.duration_s is None]
        if not pending or self.moves_started < int(pending[0].params.get("after_moves", 0)):
            return None
        return faults.take("robot", kind)

    def _protective_stop_due_in(self) -> float | None:
        """Robot time (s) until a pending protective stop falls due in the current move, or None."""
        m = self.move
        if m is None or self.safety_bits & (1 << SAFETY_BIT_PROTECTIVE):
            return None
        pending = [f for f in self.cell.faults.pending("robot", "protective_stop") if f.duration_s is None]
        if not pending or self.moves_started < int(pending[0].params.get("after_moves", 0)):
            return None
        return float(pending[0].params.get("after_move_s", 0.0)) - m.t

    def _faults_tick(self) -> None:
        faults = self.cell.faults
        m = self.move
        if m is not None and not self.safety_bits & (1 << SAFETY_BIT_PROTECTIVE):
            pending = faults.pending("robot", "protective_stop")
            if pending and m.t >= float(pending[0].params.get("after_move_s", 0.0)) \
                    and self._take("protective_stop") is not None:
                self.protective_stop("injected fault")
        f = self._take("stall")
        if f is not None:  # a counted stall: no data packets for for_s of robot time
            self._stall_until = self.t + float(f.params.get("for_s", 3.0))
        if self._take("emergency_stop") is not None:
            log.warning("mock UR: emergency stop")
            self.halt_motion(decel_factor=20.0)
            self.safety_bits = (1 << SAFETY_BIT_ROBOT_ESTOP) | (1 << SAFETY_BIT_ESTOP)
            self.safety_mode = SAFETY_MODE_ROBOT_EMERGENCY_STOP
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.end_program(RUNTIME_STOPPED, "emergency stop")
        if self.runtime_state == RUNTIME_PLAYING and self._take("program_stop") is not None:
            log.warning("mock UR: program stopped (as from the pendant)")
            self.halt_motion()
            self.end_program(RUNTIME_STOPPED, "program stopped")
        if self._take("disconnect") is not None:
            log.warning("mock UR: dropping every RTDE and dashboard connection")
            for name in ("rtde", "dashboard"):
                if name in self._servers:
                    self._servers[name].close_connections()
        if self.remote_control and faults.hit("robot", "remote_off") is not None:
            log.warning("mock UR: the pendant switched to local control")
            self.remote_control = False

    def protective_stop(self, why: str) -> None:
        log.warning("mock UR: protective stop (%s)", why)
        self.halt_motion(decel_factor=10.0)
        self.safety_bits = 1 << SAFETY_BIT_PROTECTIVE
        self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
        if self.runtime_state == RUNTIME_PLAYING:
            self.runtime_state = RUNTIME_PAUSED

    def halt_motion(self, decel_factor: float = 1.0) -> None:
        m = self.move
        if m is not None:
            self._stop_profile_decel = None
            ph = m.profile.phases[0]
            m.profile.stop(m.t, max(ph.acc, 1e-6) * decel_factor)

    def end_program(self, state: int, why: str) -> None:
        if self.runtime_state in (RUNTIME_PLAYING, RUNTIME_PAUSED):
            log.info("mock UR: program %s ends: %s", self.program_name, why)
        self.runtime_state = state
        self.program_kind = "" if state == RUNTIME_STOPPED else self.program_kind
        self.script.ended()

    # ---- motion ---------------------------------------------------------------------------
    def _motion_tick(self, dt: float) -> None:
        """Advance the move in progress by ``dt`` of robot time. The arm is on a path
        (``set_joints(moving=True)``) until the move ends; where it ends does not depend on how
        the move was cut into ticks (an iteration's dt follows the wall clock): a joint move ends
        on its target, a linear move follows its joint grid (:meth:`Move.joints_at`; seeded from the
        joints of the tick before, a tick of 0.2 s at time scale 100 and 250 mm/s spans 50 mm,
        and near a wrist singularity the IK then took another branch in one run than in the
        next)."""
        m = self.move
        robot = self.cell.robot
        if m is None:
            if robot.moving:  # a move dropped mid-path (runtime error, replaced): it rests there
                robot.set_joints(robot.joints_rad)
            return
        m.t += dt
        d, _ = m.profile.at(m.t)
        moving = not m.done
        on_target = m.done and m.profile.length == m.full  # not ended early by a stop
        s = 1.0 if m.full <= 0 or on_target else min(1.0, d / m.full)
        try:
            if m.kind == "joint":
                assert m.q1 is not None
                robot.set_joints(m.q1 if on_target else m.q0 + s * (m.q1 - m.q0), moving=moving)
            else:
                q = m.joints_at(s, self.kin, Pose.from_ur(self.tcp_offset).inverse())
                # a joint faster than its limit: the straight line passes close to a singularity
                # (a real controller stops with "joint speed limit"); 1.5× the limit over this step
                limit = 1.5 * np.asarray(self.kin.max_joint_speed_rad_s) * dt + 0.02
                if np.any(np.abs(q - robot.joints_rad) > limit):
                    raise UnreachableError("the linear path passes close to a singularity (a joint "
                                           "would exceed its speed limit)")
                robot.set_joints(q, moving=moving)
        except UnreachableError as exc:
            self.runtime_error(f"{m.kind} move: {exc}")
            self.move = None
            return
        if m.done:
            self.move = None
            self._move_finished(m)

    def start_move(self, kind: str, target: list[float], v: float, a: float, is_async: bool) -> None:
        q0 = self.cell.robot.joints_rad
        if self.move is not None:
            self._kill_async_move()
        if not (v > 0 and a > 0):
            self.runtime_error(f"move with speed {v} and acceleration {a}")
            return
        try:
            if kind in ("movej", "movej_ik"):
                if kind == "movej_ik":
                    flange = Pose.from_ur(target) @ Pose.from_ur(self.tcp_offset).inverse()
                    q1 = self.kin.ik(flange, q0)
                else:
                    q1 = np.asarray(target, dtype=np.float64)
                if not self.kin.within_limits(q1):
                    raise UnreachableError("; ".join(self.kin.limit_violations(q1)))
                prof = Profile(float(np.max(np.abs(q1 - q0))), v, a)
                move = Move("joint", q0, prof, q1=q1, is_async=is_async)
            else:
                p0 = Pose.from_ur(self.tcp_pose(q0))
                p1 = (self.kin.fk(target) @ Pose.from_ur(self.tcp_offset) if kind == "movel_fk"
                      else Pose.from_ur(target))
                flange1 = p1 @ Pose.from_ur(self.tcp_offset).inverse()
                self.kin.ik(flange1, q0)  # the target itself must be reachable
                lin = float(np.linalg.norm(p1.translation_mm - p0.translation_mm)) / 1000.0
                rot = float(np.linalg.norm(log_so3(p0.rotation.T @ p1.rotation)))
                prof = Profile(max(lin, rot * ROTATION_LEVER_M), v, a)
                move = Move("linear", q0, prof, p0=p0, p1=p1, is_async=is_async)
        except UnreachableError as exc:
            self.runtime_error(f"{kind}: {exc}")
            return
        self.move = move
        self.moves_started += 1
        if is_async:
            self.script.signal_async(0)
        else:
            self.script.blocked = "move"

    def _move_finished(self, m: Move) -> None:
        if self.runtime_state != RUNTIME_PLAYING:
            return  # a paused or stopped program stays inside its movel: no done, no progress
        if m.is_async:
            self.script.signal_async(-1)
        if self.script.blocked in ("move", "stop"):
            self.script.blocked = None
            self.script.done()

    def _kill_async_move(self) -> None:
        if self.move is not None and self.move.is_async:
            self.script.signal_async(-1)
        self.move = None

    def runtime_error(self, text: str) -> None:
        log.error("mock UR: runtime error in %s: %s", self.program_name, text)
        self.errors.append(text)
        self.move = None
        self.end_program(RUNTIME_STOPPED, f"runtime error: {text}")

    # ---- side channel (tests) -------------------------------------------------------------
    def control(self, req: dict[str, Any]) -> dict[str, Any]:
        op = req.get("op")
        if op == "state":
            with self.lock:
                return {"t": self.t, "runtime_state": self.runtime_state,
                        "safety_status_bits": self.safety_bits, "robot_mode": self.robot_mode,
                        "tcp_offset": self.tcp_offset.tolist(), "joints": self.cell.robot.joints_rad.tolist(),
                        "recipes": self.rtde.recipe_log, "commands": self.script.command_log,
                        "unknown_commands": self.script.unknown_commands,
                        "contract_problems": self.script.contract_problems,
                        "scripts": self.script.scripts, "dashboard": self.dashboard.log,
                        "register_offsets": [self.script.reg_offset_int, self.script.reg_offset_float],
                        "packets_sent": self.packets_sent, "errors": self.errors,
                        "thread_errors": self.thread_errors,
                        "connections": len(self.rtde.conns), "rate_hz": self.rate_hz,
                        "time_scale": self.time_scale, "remote_control": self.remote_control,
                        "stalled": self.stalled, "program_name": self.program_name,
                        "cpu_s": time.process_time()}
        if op == "program":
            with self.lock:
                return {"text": self.script.last_program}
        if op == "fault":
            params = {k: v for k, v in req.items() if k not in ("op", "kind", "count", "duration_s", "at_s")}
            self.cell.faults.inject("robot", str(req["kind"]), count=int(req.get("count", 1)),
                                    duration_s=req.get("duration_s"), at_s=req.get("at_s"), **params)
            return {"ok": True}
        if op == "clear":
            kind = str(req["kind"])
            with self.lock:
                n = sum(self.cell.faults.cancel(f) for f in self.cell.faults.pending("robot", kind))
                if kind == "stall":
                    self._stall_until = -math.inf
            return {"ok": True, "cleared": n}
        return {"error": f"unknown op {op!r}"}


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): a UR controller on its own
    loopback address (``[mock.ur_rtde].host``, default ``"auto"``: the first free 127.0.0.N);
    the driver is pointed at it with the override ``{"host": ...}``."""
    from robcal.mocks.serve import RunningMock

    table = dict(table)
    table.setdefault("host", "auto")
    if request.loopback:
        table["host"] = "auto"
    cfg = UrControllerConfig.from_table(table, where=request.where, file=request.file)
    if cell.robot.nominal.name != "ur5e":
        raise request.error(f"the cell's robot is {cell.robot.nominal.name!r}; the UR mock needs a UR "
                            "arm ([mock.robot].model = \"ur5e\")")
    ctl = UrController(cell, cfg)
    try:
        ctl.start()
    except OSError as exc:
        raise request.error(str(exc)) from exc
    a = ctl.addresses

    def check() -> None:
        if ctl.thread_errors:
            raise RuntimeError(f"mock UR: {ctl.thread_errors[0]}")

    return RunningMock(address=a, driver_options={"host": ctl.host}, close=ctl.close,
                       text=f"UR {a['version']} on {ctl.host} (RTDE {a['rtde']}, dashboard "
                            f"{a['dashboard']}, script {a['script']})", check=check, device=ctl)
