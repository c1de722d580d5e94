"""A protocol-level mock of a Universal Robots controller (CB3 3.x, e-Series 5.x).

It listens where a real controller does, on the controller's fixed ports of its own loopback
address (``127.0.0.N``, so several mocks run side by side):

- **RTDE, 30004** (UR's "Real-Time Data Exchange (RTDE) Guide", protocol version 2): request
  protocol version ``V``, controller version ``v``, output recipes ``O`` (frequency + names;
  unknown or not-yet-existing names are ``NOT_FOUND``), input recipes ``I`` (ids 1, 2, 3… per
  connection; a field another connection writes is ``IN_USE``), start ``S`` / pause ``P``,
  data ``U`` both ways, text ``M`` from the client. After ``S`` every output recipe is sent at
  its frequency on the controller's clock (at most 125 Hz on CB3, 500 Hz on e-Series), on the
  recipe's period grid: a starved mock drops the packets it missed, never sends them closer
  together than the period; replies always precede data, nothing is sent unprompted.
- **Dashboard, 29999**: a welcome line, then one reply line per command line (``PolyscopeVersion``,
  ``get serial number``, ``get robot model``, ``is in remote control``, ``running``,
  ``programState``, ``isProgramSaved``, ``get loaded program`` — all three name the loaded
  program by one path, ``/programs/NAME.urp``; ``No program loaded`` / ``STOPPED`` before
  any —, ``robotmode``, ``safetystatus``, ``safetymode``, ``stop``, ``play``, ``pause``,
  ``unlock protective stop``, ``close safety popup``, ``power on``, ``brake release``,
  ``quit``…; anything else "could not understand").
- **Script, 30003** (the secondary/real-time client port): a received ``def NAME():`` … ``end``
  program replaces the running one (a real controller does the same). The program
  ``rtde_control`` — the control script ``ur_rtde`` uploads — is checked against the protocol
  this mock emulates (:mod:`.contract`) and then *emulated*: its main loop reads the command
  id from ``input_int_register_0`` (+ the injected offset), runs the command, writes the
  ready/done handshake to ``output_int_register_0``, results to ``output_int_register_1`` and
  ``output_double_register_0..5`` and the async progress word to ``output_int_register_2``.
  The commands served are those of :data:`.contract.COMMANDS`; any other id is logged as an
  error and stops the program (a URScript runtime error), never a silent success.

**The arm** is the simulated cell's (docs/cell.md): joints move on the mock's clock along UR's
trapezoidal profiles (:mod:`.motion`); ``actual_q`` are the cell's joints, ``actual_TCP_pose``
comes from the *nominal* model (what a factory-calibrated controller believes) composed with the
active TCP offset, while the tracker mock sees the cell's true arm. Units on the wire are UR's
(m, rad, rotation vectors); the cell works in mm.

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

Why one module of ~1200 lines: it is one controller. The RTDE, dashboard and script servers and
the emulated control-script registers all read and write one state (robot and safety mode,
program state, the move in progress, the arm) under one lock; the version tables, the script
contract and the motion profile already live in fields.py, contract.py and motion.py. The two
line protocols (the dashboard, the tests' JSON side channel) are served by the shared
:class:`~robcal.mocks._serving.TcpLineServer` on the sockets bound here; RTDE (binary packages)
and the script port (whole programs, up to ``MAX_PROGRAM_CHARS``, not lines of at most
``MAX_LINE_BYTES``) keep their own receive loops.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import logging
import math
import os
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.errors import ConfigError, UnreachableError
from robcal.geometry import Pose, exp_so3, log_so3
from robcal.mocks._serving import Link, SocketLink, TcpLineServer
from robcal.mocks.ur_controller import contract
from robcal.mocks.ur_controller.fields import INPUTS, OUTPUTS, TYPE_COUNT, TYPE_FORMATS, zero_of
from robcal.mocks.ur_controller.motion import ROTATION_LEVER_M, Profile

log = logging.getLogger(__name__)

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003
#: Bounds on what a client may send without an end: a control script is tens of kB; a dashboard
#: command a few bytes (a line is at most mocks/_serving.py's MAX_LINE_BYTES). More is garbage,
#: and the connection is closed (memory stays bounded).
MAX_PROGRAM_CHARS = 4_000_000

# RTDE package types (the guide)
V_REQ, V_CTRL, T_MSG, T_DATA, T_OUT, T_IN, T_START, T_PAUSE = (
    ord("V"), ord("v"), ord("M"), ord("U"), ord("O"), ord("I"), ord("S"), ord("P"))

# RTDE enumerations (the guide)
RUNTIME_STOPPING, RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSING, RUNTIME_PAUSED = 0, 1, 2, 3, 4
ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING = 3, 7
SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP, SAFETY_MODE_ROBOT_EMERGENCY_STOP = 1, 3, 7
SAFETY_BIT_NORMAL, SAFETY_BIT_PROTECTIVE, SAFETY_BIT_ROBOT_ESTOP, SAFETY_BIT_ESTOP = 0, 2, 6, 7

_ROBOT_MODE_NAMES = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
_SAFETY_NAMES = {1: "NORMAL", 3: "PROTECTIVE_STOP", 7: "ROBOT_EMERGENCY_STOP"}
_RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED"}


def parse_version(text: str) -> tuple[int, int, int, int]:
    """"5.11" or "5.11.1.108318" → (major, minor, bugfix, build); CB3 3.x and e-Series 5.x."""
    parts = str(text).strip().split(".")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        nums = []
    if not 2 <= len(nums) <= 4:
        raise ValueError(f"version must look like 5.11 or 5.11.1.108318, not {text!r}")
    nums += [0] * (4 - len(nums))
    if nums[0] not in (3, 5):
        raise ValueError(f"version {text!r}: the mock serves CB3 (3.x) and e-Series (5.x) controllers")
    return nums[0], nums[1], nums[2], nums[3]


@dataclass(frozen=True)
class UrControllerConfig:
    """The ``[mock.ur_rtde]`` table.

    ``version``: what the controller reports (3.15, 5.11, 5.23, or a full a.b.c.d). ``host``: the
    loopback address to listen on, or ``"auto"`` (the first 127.0.0.N, N ≥ 2, whose three ports
    are free). ``time_scale``: robot seconds per wall second (default: the cell clock's, at most
    8). ``rate_hz``: the controller cycle (default 125 on CB3, 500 on e-Series; a wall-clock
    cycle is never shorter than 2 ms: with a time scale, one packet carries several robot
    cycles). ``start_joints_deg``: put the arm there first. ``strict_contract``: refuse a control
    script that differs from the protocol the mock emulates. ``control_port``: a JSON-lines side
    channel for tests on the mock's address (0 = none): ``{"op": "state"}``, ``{"op": "fault",
    "kind": …}``, ``{"op": "clear", "kind": …}`` (ends the robot faults of that kind: a stall
    window lasts until a test clears it, not for a time the test must wait out).
    ``program_start_s``: robot time a received program takes to start.
    """

    version: str = "5.11.1.108318"
    host: str = "127.0.0.1"
    time_scale: float | None = None
    rate_hz: float | None = None
    serial_number: str = "20185500570"
    robot_model: str = "UR5"
    remote_control: bool = True
    strict_contract: bool = True
    start_joints_deg: tuple[float, ...] | None = None
    control_port: int = 0
    program_start_s: float = 0.05
    rtde_port: int = RTDE_PORT
    dashboard_port: int = DASHBOARD_PORT
    script_port: int = SCRIPT_PORT

    def __post_init__(self) -> None:
        parse_version(self.version)
        if self.time_scale is not None and not (0 < self.time_scale <= 100):
            raise ValueError("time_scale must be in (0, 100]")
        if self.rate_hz is not None and not 1 <= self.rate_hz <= 500:
            raise ValueError("rate_hz must be 1..500")
        if not self.serial_number.isdigit():
            raise ValueError("serial_number must be digits only (as a real controller reports it)")

    @property
    def versions(self) -> tuple[int, int, int, int]:
        return parse_version(self.version)

    @staticmethod
    def from_table(table: dict[str, Any], *, where: str = "[mock.ur_rtde]") -> UrControllerConfig:
        fields = {f.name for f in dataclasses.fields(UrControllerConfig)}
        kw: dict[str, Any] = {}
        for key, value in table.items():
            if key not in fields:
                raise ConfigError(f"{where}: unknown key {key!r}; known: {', '.join(sorted(fields))}")
            if key == "start_joints_deg":
                value = tuple(float(v) for v in value)
            if key == "version" and isinstance(value, float):
                value = repr(value)
            kw[key] = value
        try:
            return UrControllerConfig(**kw)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from exc


# =============================================================================================
# RTDE connections
# =============================================================================================
class _Recipe:
    __slots__ = ("fmt", "freq", "id", "names", "next_t", "types")

    def __init__(self, rid: int, names: list[str], types: list[str], freq: float = 0.0) -> None:
        self.id = rid
        self.names = names
        self.types = types
        self.fmt = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))
        self.freq = freq
        self.next_t = -math.inf


class _RtdeConn:
    """One RTDE client: its recipes and the link (``lock`` orders the packages sent to it)."""

    def __init__(self, cid: int, sock: socket.socket) -> None:
        self.id = cid
        self.link = SocketLink(sock)
        self.lock = threading.Lock()
        self.outputs: list[_Recipe] = []
        self.inputs: dict[int, _Recipe] = {}
        self.started = False

    @property
    def closed(self) -> bool:
        return self.link.closed

    def send(self, ptype: int, payload: bytes) -> None:
        with self.lock:
            self.send_locked(ptype, payload)

    def send_locked(self, ptype: int, payload: bytes) -> None:
        self.link.send(struct.pack(">HB", len(payload) + 3, ptype) + payload)

    def close(self) -> None:
        self.link.close()


class _ControlProtocol:
    """The tests' side channel (``control_port``): one JSON request per line, one JSON reply."""

    def __init__(self, controller: UrController) -> None:
        self.controller = controller

    def handle(self, line: bytes, link: Link) -> None:
        try:
            out = self.controller._control(json.loads(line))
        except Exception as exc:
            out = {"error": repr(exc)}
        link.send(json.dumps(out).encode() + b"\n")


class _DashboardProtocol:
    """The dashboard server's side of the line protocol, served by the shared
    :class:`~robcal.mocks._serving.TcpLineServer`: a welcome line, then one reply line per
    command line; ``quit`` closes the connection after its reply."""

    def __init__(self, controller: UrController) -> None:
        self.controller = controller

    def connected(self, link: Link) -> None:
        link.send(b"Connected: Universal Robots Dashboard Server\n")

    def handle(self, line: bytes, link: Link) -> None:
        reply, close = self.controller._dashboard(line.decode("utf-8", "replace").strip())
        link.send(reply.encode() + b"\n")
        if close:
            link.close()


def _recv_exact(sock: socket.socket, n: int, stopping: threading.Event) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        if stopping.is_set():
            return None
        try:
            chunk = sock.recv(n - len(buf))
        except TimeoutError:
            continue
        except OSError:
            return None
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


# =============================================================================================
# Motion state
# =============================================================================================
class _Move:
    """One movej/movel in progress (units: rad, m)."""

    def __init__(self, kind: str, q0: NDArray[np.float64], profile: Profile, *,
                 q1: NDArray[np.float64] | None = None, p0: Pose | None = None,
                 p1: Pose | None = None, is_async: bool) -> None:
        self.kind = kind  # "joint" | "linear"
        self.q0 = q0
        self.q1 = q1
        self.p0 = p0
        self.p1 = p1
        self.profile = profile
        self.t = 0.0
        self.is_async = is_async
        if kind == "linear":
            assert p0 is not None and p1 is not None
            self.dp = p1.translation_mm - p0.translation_mm
            self.dr = log_so3(p0.rotation.T @ p1.rotation)

        self.full = profile.length  # the planned path; a stop ends it earlier

    @property
    def done(self) -> bool:
        return self.t >= self.profile.duration

    def tcp_at(self, s: float) -> Pose:
        assert self.p0 is not None
        return Pose(self.p0.rotation @ exp_so3(s * self.dr), self.p0.translation_mm + s * self.dp)


# =============================================================================================
# The controller
# =============================================================================================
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
        self._lock = threading.RLock()
        self.stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._rtde: list[_RtdeConn] = []
        self._line_servers: dict[str, TcpLineServer] = {}  # "dashboard", "control"
        self._owners: dict[str, int] = {}  # input field → connection id
        self._next_cid = 1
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
        self._program_start_at: float | None = None
        self._pending_program: tuple[str, str] | None = None
        self.tcp_offset = np.zeros(6)
        self.payload_kg = 0.0
        self.inputs: dict[str, Any] = {n: zero_of(f.type) for n, f in INPUTS.items()}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.move: _Move | None = None
        self._stop_profile_decel: float | None = None
        self.q_prev = np.array(cell.robot.joints_rad)
        self.qd = np.zeros(6)
        if cfg.start_joints_deg is not None:
            cell.robot.set_joints(np.radians(cfg.start_joints_deg))
            self.q_prev = np.array(cell.robot.joints_rad)
        # emulated control script state
        self.reg_offset_int = 0
        self.reg_offset_float = 0
        self.executing_cmd = False
        self._blocked: str | None = None  # "move" | "stop": the script waits inside movel/stopl
        self._async_wr = 0
        self._async_id = 0
        # logs for tests and the contract
        self.recipe_log: list[dict[str, Any]] = []
        self.command_log: list[int] = []
        self.unknown_commands: list[int] = []
        self.contract_problems: list[str] = []
        self.scripts: list[dict[str, Any]] = []
        self.dashboard_log: list[str] = []
        self.packets_sent = 0
        self.errors: list[str] = []  # URScript runtime errors (the program stopped)
        self._thread_errors: list[str] = []  # the mock itself failed
        self.stalled = False
        self._control_port = 0
        self.last_program = ""
        self.moves_started = 0
        self._stall_until = -math.inf

    # ---- life cycle ---------------------------------------------------------------------
    @property
    def thread_errors(self) -> list[str]:
        """What failed in the mock's own threads (the line servers' included)."""
        return self._thread_errors + [f"{name}: {e!r}" for name, srv in self._line_servers.items()
                                      for e in srv.errors]

    @property
    def addresses(self) -> dict[str, Any]:
        cfg = self.config
        out: dict[str, Any] = {"host": self.host, "rtde": cfg.rtde_port, "dashboard": cfg.dashboard_port,
                               "script": cfg.script_port, "version": ".".join(map(str, self.versions))}
        if self._control_port:
            out["control"] = self._control_port
        return out

    def start(self) -> UrController:
        if self._listeners:
            return self
        cfg = self.config
        ports = [cfg.rtde_port, cfg.dashboard_port, cfg.script_port]
        if cfg.host == "auto":
            self.host, socks = _bind_auto(ports)
        else:
            socks = [_bind(cfg.host, p) for p in ports]
        self._listeners = socks
        self._control_port = 0
        # the line protocols on the shared line server (mocks/_serving.py), RTDE and programs here
        servers = {"dashboard": TcpLineServer(_DashboardProtocol(self), listener=socks[1],
                                              name="mock-ur-dashboard", overlong="close")}
        if cfg.control_port:
            ctl = _bind(self.host, cfg.control_port if cfg.control_port > 0 else 0)
            self._control_port = ctl.getsockname()[1]
            self._listeners.append(ctl)
            servers["control"] = TcpLineServer(_ControlProtocol(self), listener=ctl, name="mock-ur-control")
        self._line_servers = servers
        for srv in servers.values():
            srv.start()
        for sock, handler in ((socks[0], self._serve_rtde), (socks[2], self._serve_script)):
            self._spawn(self._accept_loop, sock, handler, name=f"accept-{sock.getsockname()[1]}")
        self._spawn(self._loop, name="cycle")
        log.info("mock UR %s on %s (RTDE %d, dashboard %d, script %d), %g Hz, time scale %g",
                 self.addresses["version"], self.host, *ports, self.rate_hz, self.time_scale)
        return self

    def close(self) -> None:
        if self.stopping.is_set():
            return
        self.stopping.set()
        for s in self._listeners:
            with contextlib.suppress(OSError):
                s.close()
        with self._lock:
            conns = list(self._rtde)
        for c in conns:
            c.close()
        for srv in self._line_servers.values():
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

    def _accept_loop(self, sock: socket.socket, handler: Any) -> None:
        sock.settimeout(0.1)
        while not self.stopping.is_set():
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.1)
            self._spawn(handler, conn, name=f"conn-{sock.getsockname()[1]}")

    # ---- RTDE -----------------------------------------------------------------------------
    def _serve_rtde(self, sock: socket.socket) -> None:
        with self._lock:
            conn = _RtdeConn(self._next_cid, sock)
            self._next_cid += 1
            self._rtde.append(conn)
        try:
            while not self.stopping.is_set() and not conn.closed:
                head = _recv_exact(sock, 3, self.stopping)
                if head is None:
                    return
                size, ptype = struct.unpack(">HB", head)
                body = _recv_exact(sock, size - 3, self.stopping) if size > 3 else b""
                if body is None:
                    return
                try:
                    self._rtde_request(conn, ptype, body)
                except (struct.error, ValueError, IndexError, KeyError) as exc:
                    # a package that does not follow the guide (too short, bad fields): the
                    # controller drops that client; the mock keeps serving everyone else
                    log.error("mock UR: malformed RTDE package type %d from client %d (%s); "
                              "connection closed", ptype, conn.id, exc)
                    return
        finally:
            conn.close()
            with self._lock:
                if conn in self._rtde:
                    self._rtde.remove(conn)
                for k in [k for k, v in self._owners.items() if v == conn.id]:
                    del self._owners[k]

    def _rtde_request(self, conn: _RtdeConn, ptype: int, body: bytes) -> None:
        if ptype == V_REQ:
            (ver,) = struct.unpack(">H", body[:2]) if len(body) >= 2 else (0,)
            conn.send(V_REQ, struct.pack(">B", 1 if ver == 2 else 0))
        elif ptype == V_CTRL:
            conn.send(V_CTRL, struct.pack(">IIII", *self.versions))
        elif ptype == T_OUT:
            self._setup_outputs(conn, body)
        elif ptype == T_IN:
            self._setup_inputs(conn, body)
        elif ptype == T_START:
            with conn.lock:
                ok = bool(conn.outputs)
                conn.send_locked(T_START, struct.pack(">B", 1 if ok else 0))
                conn.started = ok
        elif ptype == T_PAUSE:
            with conn.lock:
                conn.started = False
                conn.send_locked(T_PAUSE, struct.pack(">B", 1))
        elif ptype == T_DATA:
            self._data_in(conn, body)
        elif ptype == T_MSG:
            log.info("mock UR: RTDE text message from client %d: %r", conn.id, body)
        else:
            log.error("mock UR: RTDE package type %d (%r) is not in the protocol; ignored", ptype,
                      chr(ptype) if 32 <= ptype < 127 else "?")

    def _names(self, raw: bytes) -> list[str]:
        return [n.strip() for n in raw.decode("utf-8", "replace").split(",") if n.strip()]

    def _setup_outputs(self, conn: _RtdeConn, body: bytes) -> None:
        (freq,) = struct.unpack(">d", body[:8])
        names = self._names(body[8:])
        types = []
        for n in names:
            f = OUTPUTS.get(n)
            types.append(f.type if f is not None and f.available(self.major, self.minor) else "NOT_FOUND")
        ok = "NOT_FOUND" not in types and names and 0 < freq <= self.rate_hz
        with self._lock:
            self.recipe_log.append({"conn": conn.id, "kind": "output", "names": names,
                                    "frequency": freq, "ok": bool(ok)})
        rid = 0
        if ok:
            rid = len(conn.outputs) + 1
            conn.outputs.append(_Recipe(rid, names, types, freq))
        elif names and "NOT_FOUND" not in types:
            log.error("mock UR: output frequency %g Hz outside (0, %g]", freq, self.rate_hz)
        conn.send(T_OUT, struct.pack(">B", rid) + ",".join(types).encode())

    def _setup_inputs(self, conn: _RtdeConn, body: bytes) -> None:
        names = self._names(body)
        types = []
        with self._lock:
            for n in names:
                f = INPUTS.get(n)
                if f is None or not f.available(self.major, self.minor):
                    types.append("NOT_FOUND")
                elif self._owners.get(n, conn.id) != conn.id:
                    types.append("IN_USE")
                else:
                    types.append(f.type)
            ok = bool(names) and all(t not in ("NOT_FOUND", "IN_USE") for t in types)
            if ok:
                for n in names:
                    self._owners[n] = conn.id
            self.recipe_log.append({"conn": conn.id, "kind": "input", "names": names, "ok": ok,
                                    "types": types})
        rid = 0
        if ok:
            rid = len(conn.inputs) + 1
            conn.inputs[rid] = _Recipe(rid, names, types)
        conn.send(T_IN, struct.pack(">B", rid) + ",".join(types).encode())

    def _data_in(self, conn: _RtdeConn, body: bytes) -> None:
        if not body:
            return
        rec = conn.inputs.get(body[0])
        if rec is None or len(body) != rec.fmt.size:
            log.error("mock UR: data package for unknown input recipe %d (or %d bytes, expected %s)",
                      body[0], len(body), rec.fmt.size if rec else "?")
            return
        vals = rec.fmt.unpack(body)[1:]
        with self._lock:
            i = 0
            for n, t in zip(rec.names, rec.types, strict=True):
                k = TYPE_COUNT.get(t, 1)
                self.inputs[n] = list(vals[i:i + k]) if k > 1 else vals[i]
                i += k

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
        with self._lock:
            self._faults_tick()
            head = self._until_protective_stop(dt)
            if head is not None:  # the stop falls inside this step: move up to its instant, stop there
                self._motion_tick(head)
                self.t += head
                self._faults_tick()
            rest = dt - (head or 0.0)
            self._motion_tick(rest)
            self.t += rest
            self._script_tick()
            q = self.cell.robot.joints_rad
            self.qd = (q - self.q_prev) / dt
            self.q_prev = q
            stalled = (self.cell.faults.active("robot", "stall") is not None
                       or self.t < self._stall_until)
            if stalled != self.stalled:
                log.warning("mock UR: data stream %s", "stalled" if stalled else "resumed")
                self.stalled = stalled
            conns = [c for c in self._rtde if c.started]
            state = self._state() if conns and not stalled else None
        if state is not None:
            for c in conns:
                self._publish(c, state, late_s=normal_cycles * robot_dt)

    def _publish(self, conn: _RtdeConn, state: dict[str, Any], *, late_s: float) -> None:
        """Send each recipe whose packet is due. A recipe's packets lie on its period grid
        (multiples of ``1 / frequency`` of robot time): a packet goes out when the cycle reaches
        its grid point, or at most ``late_s`` (one punctual iteration) after it. A starved mock,
        later than that, drops the packets it missed and resumes at the next grid point, as a
        controller skips packets and never sends them closer together than the period."""
        tol = 1e-6  # s: float drift of the summed cycles
        with conn.lock:
            if not conn.started:
                return
            for r in conn.outputs:
                if self.t + tol < r.next_t:
                    continue
                step = 1.0 / r.freq
                k = math.floor((self.t + tol) / step)  # the grid point at or before now
                r.next_t = (k + 1) * step
                if self.t - k * step >= late_s - tol:
                    continue  # starved past this grid point: its packet is dropped
                vals: list[Any] = [r.id]
                for n in r.names:
                    v = state.get(n)
                    if v is None:
                        v = self._value(n, OUTPUTS[n].type)
                    if isinstance(v, list | tuple | np.ndarray):
                        vals.extend(v)
                    else:
                        vals.append(v)
                conn.send_locked(T_DATA, r.fmt.pack(*vals))
                self.packets_sent += 1

    def _value(self, name: str, typ: str) -> Any:
        m = re.fullmatch(r"output_(int|double)_register_(\d+)", name)
        if m:
            i = int(m.group(2))
            return self.out_int[i] if m.group(1) == "int" else self.out_double[i]
        if name in self.inputs:
            return self.inputs[name]
        return zero_of(typ)

    def _state(self) -> dict[str, Any]:
        q = self.cell.robot.joints_rad
        tcp = self._tcp_pose(q)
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

    def _tcp_pose(self, q: NDArray[np.float64]) -> list[float]:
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

    def _until_protective_stop(self, dt: float) -> float | None:
        """Robot time from now to a due ``protective_stop``'s ``after_move_s`` into the current
        move, when that instant falls inside the next ``dt``: a step of several cycles (the time
        scale, or a starved iteration on a loaded machine) must not carry the move past it, or
        even to its end, unstopped."""
        m = self.move
        if m is None or self.safety_bits & (1 << SAFETY_BIT_PROTECTIVE):
            return None
        pending = [f for f in self.cell.faults.pending("robot", "protective_stop") if f.duration_s is None]
        if not pending or self.moves_started < int(pending[0].params.get("after_moves", 0)):
            return None
        head = float(pending[0].params.get("after_move_s", 0.0)) - m.t
        return head if 0.0 < head < dt else None

    def _faults_tick(self) -> None:
        faults = self.cell.faults
        m = self.move
        if m is not None and not self.safety_bits & (1 << SAFETY_BIT_PROTECTIVE):
            pending = faults.pending("robot", "protective_stop")
            if pending and m.t >= float(pending[0].params.get("after_move_s", 0.0)) \
                    and self._take("protective_stop") is not None:
                self._protective_stop("injected fault")
        f = self._take("stall")
        if f is not None:  # a counted stall: no data packets for for_s of robot time
            self._stall_until = self.t + float(f.params.get("for_s", 3.0))
        if self._take("emergency_stop") is not None:
            log.warning("mock UR: emergency stop")
            self._halt_motion(decel_factor=20.0)
            self.safety_bits = (1 << SAFETY_BIT_ROBOT_ESTOP) | (1 << SAFETY_BIT_ESTOP)
            self.safety_mode = SAFETY_MODE_ROBOT_EMERGENCY_STOP
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self._end_program(RUNTIME_STOPPED, "emergency stop")
        if self.runtime_state == RUNTIME_PLAYING and self._take("program_stop") is not None:
            log.warning("mock UR: program stopped (as from the pendant)")
            self._halt_motion()
            self._end_program(RUNTIME_STOPPED, "program stopped")
        if self._take("disconnect") is not None:
            log.warning("mock UR: dropping every RTDE and dashboard connection")
            for c in list(self._rtde):
                c.close()
            if "dashboard" in self._line_servers:
                self._line_servers["dashboard"].close_connections()
        if self.remote_control and faults.hit("robot", "remote_off") is not None:
            log.warning("mock UR: the pendant switched to local control")
            self.remote_control = False

    def _protective_stop(self, why: str) -> None:
        log.warning("mock UR: protective stop (%s)", why)
        self._halt_motion(decel_factor=10.0)
        self.safety_bits = 1 << SAFETY_BIT_PROTECTIVE
        self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
        if self.runtime_state == RUNTIME_PLAYING:
            self.runtime_state = RUNTIME_PAUSED

    def _halt_motion(self, decel_factor: float = 1.0) -> None:
        m = self.move
        if m is not None:
            self._stop_profile_decel = None
            ph = m.profile.phases[0]
            m.profile.stop(m.t, max(ph.acc, 1e-6) * decel_factor)

    def _end_program(self, state: int, why: str) -> None:
        if self.runtime_state in (RUNTIME_PLAYING, RUNTIME_PAUSED):
            log.info("mock UR: program %s ends: %s", self.program_name, why)
        self.runtime_state = state
        self.program_kind = "" if state == RUNTIME_STOPPED else self.program_kind
        self._blocked = None
        self.executing_cmd = False

    # ---- motion ---------------------------------------------------------------------------
    def _motion_tick(self, dt: float) -> None:
        m = self.move
        if m is None:
            return
        m.t += dt
        d, _ = m.profile.at(m.t)
        s = 1.0 if m.full <= 0 else min(1.0, d / m.full)
        robot = self.cell.robot
        try:
            if m.kind == "joint":
                assert m.q1 is not None
                robot.set_joints(m.q0 + s * (m.q1 - m.q0))
            else:
                tcp = m.tcp_at(s)
                flange = tcp @ Pose.from_ur(self.tcp_offset).inverse()
                q = self.kin.ik(flange, robot.joints_rad)
                # a joint faster than its limit: the straight line passes close to a singularity
                # (a real controller stops with "joint speed limit"); 1.5× the limit over this step
                limit = 1.5 * np.asarray(self.kin.max_joint_speed_rad_s) * dt + 0.02
                if np.any(np.abs(q - robot.joints_rad) > limit):
                    raise UnreachableError("the linear path passes close to a singularity (a joint "
                                           "would exceed its speed limit)")
                robot.set_joints(q)
        except UnreachableError as exc:
            self._runtime_error(f"{m.kind} move: {exc}")
            self.move = None
            return
        if m.done:
            self.move = None
            self._move_finished(m)

    def _start_move(self, kind: str, target: list[float], v: float, a: float, is_async: bool) -> None:
        q0 = self.cell.robot.joints_rad
        if self.move is not None:
            self._kill_async_move()
        if not (v > 0 and a > 0):
            self._runtime_error(f"move with speed {v} and acceleration {a}")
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
                move = _Move("joint", q0, prof, q1=q1, is_async=is_async)
            else:
                p0 = Pose.from_ur(self._tcp_pose(q0))
                p1 = (self.kin.fk(target) @ Pose.from_ur(self.tcp_offset) if kind == "movel_fk"
                      else Pose.from_ur(target))
                flange1 = p1 @ Pose.from_ur(self.tcp_offset).inverse()
                self.kin.ik(flange1, q0)  # the target itself must be reachable
                lin = float(np.linalg.norm(p1.translation_mm - p0.translation_mm)) / 1000.0
                rot = float(np.linalg.norm(log_so3(p0.rotation.T @ p1.rotation)))
                prof = Profile(max(lin, rot * ROTATION_LEVER_M), v, a)
                move = _Move("linear", q0, prof, p0=p0, p1=p1, is_async=is_async)
        except UnreachableError as exc:
            self._runtime_error(f"{kind}: {exc}")
            return
        self.move = move
        self.moves_started += 1
        if is_async:
            self._signal_async(0)
        else:
            self._blocked = "move"

    def _move_finished(self, m: _Move) -> None:
        if self.runtime_state != RUNTIME_PLAYING:
            return  # a paused or stopped program stays inside its movel: no done, no progress
        if m.is_async:
            self._signal_async(-1)
        if self._blocked in ("move", "stop"):
            self._blocked = None
            self._done()

    def _kill_async_move(self) -> None:
        if self.move is not None and self.move.is_async:
            self._signal_async(-1)
        self.move = None

    def _runtime_error(self, text: str) -> None:
        log.error("mock UR: runtime error in %s: %s", self.program_name, text)
        self.errors.append(text)
        self.move = None
        self._end_program(RUNTIME_STOPPED, f"runtime error: {text}")

    # ---- the emulated control script ------------------------------------------------------
    def _in_int(self, i: int) -> int:
        return int(self.inputs.get(f"input_int_register_{i + self.reg_offset_int}", 0))

    def _in_double(self, i: int) -> float:
        return float(self.inputs.get(f"input_double_register_{i + self.reg_offset_float}", 0.0))

    def _in_doubles(self, i: int, n: int = 6) -> list[float]:
        return [self._in_double(i + k) for k in range(n)]

    def _set_out_int(self, i: int, v: int) -> None:
        self.out_int[i + self.reg_offset_int] = int(v)

    def _set_out_doubles(self, i: int, vals: Any) -> None:
        for k, v in enumerate(vals):
            self.out_double[i + k + self.reg_offset_float] = float(v)

    def _ready(self) -> None:
        self._set_out_int(0, 1)

    def _done(self) -> None:
        self._set_out_int(0, 2)

    def _signal_async(self, value: int) -> None:
        self._async_wr = 0 if self._async_wr >= 127 else self._async_wr + 1
        if value == 0:
            self._async_id = 0 if self._async_id >= 127 else self._async_id + 1
        reg = self._async_wr * 65536 + self._async_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._set_out_int(2, reg)

    def _script_tick(self) -> None:
        if self._pending_program is not None and self._program_start_at is not None \
                and self.t >= self._program_start_at:
            name, text = self._pending_program
            self._pending_program = None
            self._start_program(name, text)
        if self.runtime_state != RUNTIME_PLAYING or self.program_kind != "rtde_control":
            return
        if self._blocked is not None:
            return  # inside a sync movel/movej/stopl
        cmd = self._in_int(0)
        if cmd in contract.REALTIME:
            self._unknown(cmd)
        elif cmd == 0:
            self.executing_cmd = False
            self._ready()
        elif not self.executing_cmd:
            self.executing_cmd = True
            self.command_log.append(cmd)
            self._process(cmd)

    def _unknown(self, cmd: int) -> None:
        self.unknown_commands.append(cmd)
        self._runtime_error(f"command {cmd} is not emulated by this mock "
                            f"(it serves {sorted(contract.COMMANDS)})")

    def _process(self, cmd: int) -> None:
        if cmd not in contract.COMMANDS:
            self._unknown(cmd)
            return
        name = contract.COMMANDS[cmd][0]
        log.debug("mock UR: command %d (%s)", cmd, name)
        if cmd in (1, 2, 3, 4):
            self._start_move(name, self._in_doubles(0), self._in_double(6), self._in_double(7),
                             self._in_int(1) == 1)
            if self.runtime_state != RUNTIME_PLAYING or self._blocked is not None:
                return
        elif cmd in (33, 34):
            decel, is_async = self._in_double(0), self._in_int(1) == 1
            m = self.move
            if m is not None:
                if m.is_async:
                    self._signal_async(-1)
                    m.is_async = False
                m.profile.stop(m.t, max(decel, 1e-3))
                if is_async:
                    self._signal_async(0)
                    m.is_async = True
                else:
                    self._blocked = "stop"
                    return
        elif cmd == 29:
            self.tcp_offset = np.array(self._in_doubles(0))
        elif cmd == 17:
            self.payload_kg = self._in_double(0)
        elif cmd == 40:
            self._set_out_doubles(0, self.tcp_offset)
        elif cmd == 43:
            self._set_out_doubles(0, self._tcp_pose(self.cell.robot.joints_rad))
        elif cmd == 44:
            q, tcp = self._in_doubles(0), self._in_doubles(6)
            self._set_out_doubles(0, (self.kin.fk(q) @ Pose.from_ur(tcp)).to_ur())
        elif cmd in (46, 30):
            try:
                flange = Pose.from_ur(self._in_doubles(0)) @ Pose.from_ur(self.tcp_offset).inverse()
                seed = self._in_doubles(6) if cmd == 30 else self.cell.robot.joints_rad
                self._set_out_doubles(0, self.kin.ik(flange, seed))
            except UnreachableError as exc:
                self._runtime_error(f"get_inverse_kin: {exc}")
                return
        elif cmd == 47:
            steady = self.move is None and float(np.max(np.abs(self.qd))) < 1e-4
            self._set_out_int(1, 1 if steady else 0)
        elif cmd == 31:
            self._protective_stop("protective_stop() from the script")
        elif cmd == 255:
            log.info("mock UR: stop script received")
            self._halt_motion()
            self.move = None
            self._end_program(RUNTIME_STOPPED, "stop script")
            return
        if self.runtime_state == RUNTIME_PLAYING:
            self._done()

    # ---- programs (script port) -----------------------------------------------------------
    def _serve_script(self, sock: socket.socket) -> None:
        buf = ""
        try:
            while not self.stopping.is_set():
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                buf += data.decode("utf-8", "replace")
                if len(buf) > MAX_PROGRAM_CHARS:  # no program end in sight: not a program
                    log.error("mock UR: %d characters on the script port without a complete "
                              "program; connection closed", len(buf))
                    return
                while True:
                    prog, buf = _take_program(buf)
                    if prog is None:
                        break
                    if not self._receive_program(prog, sock):
                        return
        finally:
            with contextlib.suppress(OSError):
                sock.close()

    def _receive_program(self, text: str, sock: socket.socket) -> bool:
        m = re.match(r"\s*def\s+(\w+)\s*\(\s*\)\s*:", text)
        name = m.group(1) if m else "<statement>"
        with self._lock:
            rec: dict[str, Any] = {"name": name, "bytes": len(text.encode()), "t": self.t,
                                   "accepted": False}
            self.last_program = text
            self.scripts.append(rec)
            fault = self.cell.faults.hit("robot", "refuse_script")
            if fault is not None or not self.remote_control:
                why = "injected fault" if fault is not None else "the robot is in local control"
                log.error("mock UR: program %s refused (%s)", name, why)
                rec["refused"] = why
                return not (fault is not None and fault.params.get("variant") == "close")
            if m is None:
                log.error("mock UR: a script statement outside a program is not emulated: %r", text[:80])
                return True
            if name == "rtde_control":
                problems = contract.check_control_script(text)
                rec["contract_problems"] = problems
                if problems:
                    self.contract_problems.extend(problems)
                    for p in problems:
                        log.error("mock UR: control script contract: %s", p)
                    if self.config.strict_contract:
                        return True
            else:
                log.error("mock UR: program %s is not emulated (only ur_rtde's rtde_control); "
                          "it runs, doing nothing, until it is stopped", name)
            rec["accepted"] = True
            # a new program replaces the running one
            self._halt_motion()
            self.move = None
            self._end_program(RUNTIME_STOPPED, f"replaced by {name}")
            self._pending_program = (name, text)
            self._program_start_at = self.t + self.config.program_start_s
        return True

    def _start_program(self, name: str, text: str) -> None:
        if self.safety_bits & ((1 << SAFETY_BIT_PROTECTIVE) | (1 << SAFETY_BIT_ESTOP)) \
                or self.robot_mode != ROBOT_MODE_RUNNING:
            log.error("mock UR: program %s cannot start: robot not ready (safety bits %#x, mode %d)",
                      name, self.safety_bits, self.robot_mode)
            return
        self.program_name = name
        self.loaded_program = f"/programs/{name}.urp"
        if name != "rtde_control":
            self.program_kind = "other"
            self.runtime_state = RUNTIME_PLAYING
            return
        offs = contract.register_offsets(text)
        self.reg_offset_int = offs.get("int", 0)
        self.reg_offset_float = offs.get("float", 0)
        self.program_kind = "rtde_control"
        self.executing_cmd = False
        self._blocked = None
        self._async_wr = 0
        self._async_id = 0
        self._signal_async(-1)  # reset_async_progress()
        self._ready()
        self.runtime_state = RUNTIME_PLAYING
        log.info("mock UR: control script running (register offsets int %d, float %d)",
                 self.reg_offset_int, self.reg_offset_float)

    # ---- dashboard ------------------------------------------------------------------------
    def _dashboard(self, cmd: str) -> tuple[str, bool]:
        with self._lock:
            self.dashboard_log.append(cmd)
            v = self.versions
            running = self.runtime_state == RUNTIME_PLAYING
            low = cmd.lower()
            if low == "polyscopeversion":
                return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Jan 01 2024)", False
            if low == "get serial number":
                return self.config.serial_number, False
            if low == "get robot model":
                return self.config.robot_model, False
            if low == "is in remote control":
                return ("true" if self.remote_control else "false"), False
            if low == "running":
                return f"Program running: {'true' if running else 'false'}", False
            loaded = self.loaded_program
            if low == "programstate":
                state = _RUNTIME_NAMES.get(self.runtime_state, "STOPPED")
                return (f"{state} {loaded}" if loaded else "STOPPED"), False
            if low == "isprogramsaved":
                # the mock's programs are never edited on its pendant: always saved
                return (f"true {loaded}" if loaded else "false"), False
            if low == "robotmode":
                return f"Robotmode: {_ROBOT_MODE_NAMES.get(self.robot_mode, 'RUNNING')}", False
            if low in ("safetystatus", "safetymode"):
                return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: " \
                       f"{_SAFETY_NAMES.get(self.safety_mode, 'NORMAL')}", False
            if low == "get loaded program":
                return (f"Loaded program: {loaded}" if loaded else "No program loaded"), False
            if low == "stop":
                self._halt_motion()
                self.move = None
                self._end_program(RUNTIME_STOPPED, "dashboard stop")
                return "Stopped", False
            if low == "pause":
                if running:
                    self._halt_motion()
                    self.runtime_state = RUNTIME_PAUSED
                    return "Pausing program", False
                return "Failed to execute: pause", False
            if low == "play":
                if self.runtime_state == RUNTIME_PAUSED and not self.safety_bits & 0b10000100:
                    self.runtime_state = RUNTIME_PLAYING
                    return "Starting program", False
                return "Failed to execute: play", False
            if low == "unlock protective stop":
                if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
                    self.safety_mode = SAFETY_MODE_NORMAL
                    self.safety_bits = 1 << SAFETY_BIT_NORMAL
                    return "Protective stop releasing", False
                return "Cannot unlock protective stop until 5s after occurrence. Always inspect " \
                       "cause of protective stop before unlocking", False
            if low == "close safety popup":
                return "closing safety popup", False
            if low == "close popup":
                return "closing popup", False
            if low == "power on":
                if self.robot_mode == ROBOT_MODE_POWER_OFF and not self.safety_bits & (1 << SAFETY_BIT_ESTOP):
                    self.robot_mode = 5
                return "Powering on", False
            if low == "brake release":
                if self.robot_mode == 5:
                    self.robot_mode = ROBOT_MODE_RUNNING
                return "Brake releasing", False
            if low == "quit":
                return "Disconnected", True
            return f"could not understand: '{cmd}'", False

    # ---- side channel (tests) -------------------------------------------------------------
    def _control(self, req: dict[str, Any]) -> dict[str, Any]:
        op = req.get("op")
        if op == "state":
            with self._lock:
                return {"t": self.t, "runtime_state": self.runtime_state,
                        "safety_status_bits": self.safety_bits, "robot_mode": self.robot_mode,
                        "tcp_offset": self.tcp_offset.tolist(), "joints": self.cell.robot.joints_rad.tolist(),
                        "recipes": self.recipe_log, "commands": self.command_log,
                        "unknown_commands": self.unknown_commands,
                        "contract_problems": self.contract_problems,
                        "scripts": self.scripts, "dashboard": self.dashboard_log,
                        "register_offsets": [self.reg_offset_int, self.reg_offset_float],
                        "packets_sent": self.packets_sent, "errors": self.errors,
                        "thread_errors": self.thread_errors,
                        "connections": len(self._rtde), "rate_hz": self.rate_hz,
                        "time_scale": self.time_scale, "remote_control": self.remote_control,
                        "stalled": self.stalled, "program_name": self.program_name,
                        "cpu_s": time.process_time()}
        if op == "program":
            with self._lock:
                return {"text": self.last_program}
        if op == "fault":
            params = {k: v for k, v in req.items() if k not in ("op", "kind", "count", "duration_s", "at_s")}
            self.cell.faults.inject("robot", str(req["kind"]), count=int(req.get("count", 1)),
                                    duration_s=req.get("duration_s"), at_s=req.get("at_s"), **params)
            return {"ok": True}
        if op == "clear":
            kind = str(req["kind"])
            with self._lock:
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
    cfg = UrControllerConfig.from_table(table, where=request.where)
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


# =============================================================================================
# helpers
# =============================================================================================
def _take_program(buf: str) -> tuple[str | None, str]:
    """A complete ``def NAME():`` … ``end`` program (the final ``end`` at column 0) or one
    statement line from the front of ``buf``; (None, buf) while incomplete."""
    stripped = buf.lstrip()
    if not stripped:
        return None, ""
    if re.match(r"(def|sec)\s+\w+\s*\(", stripped):
        m = re.search(r"\nend[ \t]*(?:\n|$)", stripped)
        if m is None or (m.end() == len(stripped) and not stripped.endswith("\n")):
            return None, buf
        return stripped[: m.end()], stripped[m.end():]
    if "\n" not in stripped:
        return None, buf
    line, rest = stripped.split("\n", 1)
    return line, rest


def _bind(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
    except OSError as exc:
        s.close()
        raise OSError(exc.errno, f"mock UR: cannot listen on {host}:{port}: {exc.strerror}") from exc
    s.listen(8)
    return s


def _auto_range() -> tuple[int, int]:
    """The N of 127.0.0.N that ``host = "auto"`` may take: 2..254, or ``ROBCAL_MOCK_UR_HOSTS``
    ("LO-HI", e.g. one half of the range per parallel test worker, so that a driver of one
    worker that reconnects after its mock ended never reaches another worker's new mock)."""
    text = os.environ.get("ROBCAL_MOCK_UR_HOSTS", "")
    try:
        lo, hi = (int(v) for v in text.split("-")) if text else (2, 254)
    except ValueError:
        raise ValueError(f"ROBCAL_MOCK_UR_HOSTS={text!r}: expected LO-HI within 2-254") from None
    if not 2 <= lo <= hi <= 254:
        raise ValueError(f"ROBCAL_MOCK_UR_HOSTS={text!r}: expected LO-HI within 2-254")
    return lo, hi


def _bind_auto(ports: list[int]) -> tuple[str, list[socket.socket]]:
    """The first 127.0.0.N (N in :func:`_auto_range`, from a random start, so that a new mock
    rarely takes the address a mock just left) where every port binds."""
    lo, hi = _auto_range()
    n = hi - lo + 1
    start = int.from_bytes(os.urandom(2), "little") % n
    for k in range(n):
        host = f"127.0.0.{lo + (start + k) % n}"
        socks: list[socket.socket] = []
        try:
            for p in ports:
                socks.append(_bind(host, p))
            return host, socks
        except OSError as exc:
            for s in socks:
                s.close()
            if exc.errno not in (errno.EADDRINUSE, errno.EACCES):
                raise
    raise OSError(errno.EADDRINUSE, "mock UR: no free 127.0.0.N with ports "
                  f"{', '.join(map(str, ports))}")
