"""A robot controller behind Modbus TCP registers: a pymodbus server driven by a register profile.

Why one module of ~670 lines: one device, whose register tables, motion, heartbeat watchdog and
fault injection share one state under one lock; its profile reader and codec are
:mod:`.modbus_profile`.

The mock reads the same profile file as the driver (``drivers/modbus/profiles/NAME.toml``, or a
path): the profile is data. It does **not** use the driver's loader or value codec: it reads the
TOML itself (leniently: the driver's loader is the strict one) and packs registers with
``struct`` (:mod:`.modbus_profile`), so a codec bug is not shared by both sides. A new profile
gets a mock for free.

The registers are backed by the one simulated cell (:class:`robcal.mocks.cell.world.Cell`):

- **reads** (FC1-4): the pymodbus simulator's ``action`` hook writes the live state into the
  register block *before* each read is served: pose (``cell.robot.flange_nominal()``, what the
  controller believes), joints, busy, in-position, result, error code and text, sequence
  counters. One request is one instant: a multi-register read is never torn. Encoding rounds to
  the map's steps, so the readings are quantised as on the real controller;
- **writes** (FC5/6/15/16) land in the block; a write covering a trigger starts a move: a rising
  edge on the trigger coil, or a new number in the trigger register (the mailbox protocol:
  ack, then done with the same number). A target the nominal arm cannot reach (inverse
  kinematics, joint limits) is rejected with the profile's ``error_unreachable`` code, an
  unknown command with ``error_unknown_command``. With a coil trigger a new target while moving
  stops the arm, then starts the next move (as the igus/CPR iRC does); with a register trigger
  a new number while moving is taken once the move has finished (done = its number), and
  result and error keep the previous command's values until then (docs/modbus.md, as
  configs/modbus/robcal_mailbox.script does). An FC6 reply is the echo of the request, also
  for a stop the mock then clears;
- **motion** runs on the cell's clock (scaled simulated time): a smooth joint-space profile whose
  duration follows the speed register, the angular speed and the arm's joint speed limits;
  busy while it runs;
- a write to a value the profile does not mark ``writable`` gets exception 02 (illegal address);
  addresses the profile does not declare are not served (02, from pymodbus).

**Faults** (``cell.faults``, target "robot"; counted ones are consumed, windows last
``duration_s`` of simulated time): ``modbus_exception`` (the next request gets exception
``params.code``, default 04; ``params.when = "moving"`` only while a move runs;
``params.after_moves = N``: only once more than N moves have begun, a place in the run that does
not depend on the machine's speed as ``at_s`` does), ``modbus_busy`` (window: each request
answered 06 with probability ``params.rate``, default 0.5), ``modbus_latency`` (window:
``params.ms`` added to every reply), ``modbus_drop`` (the next request, or with
``when = "moving"`` the next one during a move, closes every client connection unanswered),
``kinematics_error`` (the next move is rejected with ``params.code``, default the profile's
``error_unreachable``), ``program_stopped`` (window: the robot program does not run, so a
register trigger is stored but never acknowledged). Options ``latency_ms`` and ``busy_rate`` set
the same behaviour for the whole session.

More link and device faults (counted; with ``when = "moving"`` the first one waits for a
request during a move, the rest follow whatever the arm does): ``modbus_reset`` (each request
is served, then the connection is closed instead of answered), ``modbus_freeze`` (each request
is served and its reply withheld until :meth:`ModbusRobotMock.thaw` or ``params.s``, default
5 s of wall time), ``modbus_die`` (the device process dies: every connection and the listener
close, nothing more is served), ``robot_fault`` (the robot faults on its own during the next
move, ``params.at`` of the way through, default 0.3: result ``params.result``, default 4,
error ``params.code``, default 3). ``received`` logs what robcal wrote: ``("stop", 1)``,
``("trigger", seq)``, ``("heartbeat", n)``.

Heartbeat (docs/modbus.md, as configs/modbus/robcal_mailbox.script does): the watchdog counts
the heartbeat's age in wall time from the mock's start or the last *change* of the value; a
move running while the age exceeds ``timeout_s`` stops (result "stopped", the heartbeat error
code), so a move triggered on a stale heartbeat stops at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
import tomllib
from typing import Any

import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from robcal.errors import UnreachableError
from robcal.geometry import Pose, rotation_angle_rad
from robcal.tomlcheck import Option, Reader, read_options

from .modbus_profile import (
    ANGLE,
    LENGTH,
    SPEED,
    MockProfile,
    MockValue,
    pack,
    profile_text,
    rotation_from_values,
    rotation_to_values,
    unpack,
)

_Val = MockValue  # the name the tests know

log = logging.getLogger(__name__)

_TABLE_OF_FC = {1: "coil", 5: "coil", 15: "coil", 2: "discrete_input", 4: "input",
                3: "holding", 6: "holding", 16: "holding", 22: "holding", 23: "holding"}
_TABLES = ("coil", "discrete_input", "holding", "input")


# ---- the device -------------------------------------------------------------------------------
class ModbusRobotMock:
    """A robot controller serving ``profile`` over Modbus TCP on a real socket.

    ``angular_speed_deg_s`` limits the rotation speed of a move, ``default_speed_mm_s`` is
    used when the speed register is 0; ``device_id`` 0 answers every unit id.
    """

    def __init__(self, cell: Any, profile: str = "robcal-mailbox", *, host: str = "127.0.0.1",
                 port: int = 0, latency_ms: float = 0.0, busy_rate: float = 0.0,
                 angular_speed_deg_s: float = 60.0, default_speed_mm_s: float = 100.0,
                 device_id: int = 0) -> None:
        self.cell = cell
        text, name = profile_text(profile)
        self.profile = MockProfile(text, name)
        self.host, self.port = host, int(port)
        self.latency_s = float(latency_ms) / 1000.0
        self.busy_rate = float(busy_rate)
        self.angular_speed = math.radians(angular_speed_deg_s)
        self.default_speed = float(default_speed_mm_s)
        self.device_id = device_id
        self._lock = threading.RLock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: ModbusTcpServer | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stopped = False
        # controller state
        self._bits: dict[tuple[str, int], bool] = {}
        self._shadow: dict[int, int] = {}  # holding registers as the client wrote them
        self._moving = False
        self.moves_started = 0  # moves begun this session (a fault's params.after_moves)
        self._q0 = self._q1 = cell.robot.joints_rad
        self._t0 = 0.0
        self._duration = 0.0
        self.seq = 0  # the number of the command being executed / last executed
        self.ack = 0
        self.done = 0
        self.result = 0
        self.error = 0
        self.error_text = ""
        self._last_heartbeat: Any = None
        self._heartbeat_wall = time.monotonic()
        self.stats = {"requests": 0, "exceptions": 0, "drops": 0, "moves": 0, "rejected": 0,
                      "preempted": 0, "stopped": 0}
        self.moves: list[dict[str, Any]] = []  # every accepted move (for tests)
        self.received: list[tuple[str, int]] = []  # stop, trigger and heartbeat writes, in order
        self._thaw = threading.Event()
        self._dead = False

    # ---- life cycle ----------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.port

    @property
    def url(self) -> str:
        return f"modbus://{self.host}:{self.port}"

    def start(self) -> ModbusRobotMock:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"modbus-mock-{self.profile.name}",
                                            daemon=True)
            self._thread.start()
            if not self._ready.wait(10.0):
                raise RuntimeError("modbus mock did not start")
            if self._error is not None:
                raise RuntimeError(f"modbus mock failed to start: {self._error}") from self._error
        return self

    def stop(self) -> None:
        if self._stopped or self._loop is None:
            return
        self._stopped = True
        loop = self._loop
        # pymodbus closes every connection it serves first: on a loaded machine that has taken
        # more than 5 s. Wait up to 30 s; past that, say so and leave the daemon thread behind
        # rather than fail the caller (stopping a mock is never the device's fault).
        try:
            fut = asyncio.run_coroutine_threadsafe(self._shutdown(), loop)
        except RuntimeError:  # the loop has ended already
            fut = None
        if fut is not None:
            try:
                fut.result(30.0)
            except TimeoutError:
                log.warning("modbus mock (%s): the server did not shut down within 30 s", self.profile.name)
                fut.cancel()
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(10.0)

    close = stop

    def __enter__(self) -> ModbusRobotMock:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def connections(self) -> int:
        """Client connections the server holds now (for tests: a closed one is gone once the
        server has noticed)."""
        srv = self._server
        return 0 if srv is None else len(srv.active_connections)

    def drop_connections(self) -> int:
        """Close every client connection now (from any thread); returns how many."""
        if self._loop is None:
            return 0
        fut = asyncio.run_coroutine_threadsafe(self._drop(), self._loop)
        return fut.result(5.0)

    async def _drop(self) -> int:
        srv = self._server
        if srv is None:
            return 0
        conns = list(srv.active_connections.values())
        for c in conns:
            with contextlib.suppress(Exception):
                c.close()
        self.stats["drops"] += 1
        return len(conns)

    def thaw(self) -> None:
        """End a ``modbus_freeze``: withheld replies go out (to whoever still listens)."""
        self._thaw.set()

    async def _die(self) -> None:
        self._dead = True
        await self._drop()
        srv = self._server
        if srv is not None and srv.transport is not None:
            srv.transport.close()  # the listener: connecting is refused from now on

    async def _shutdown(self) -> None:
        if self._server is not None:
            await self._server.shutdown()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported by start()
            self._error = exc
            self._ready.set()
        finally:
            loop.close()

    async def _serve(self) -> None:
        device = SimDevice(self.device_id, simdata=self._blocks(), action=self._action)
        self._server = ModbusTcpServer(device, address=(self.host, self.port))
        await self._server.serve_forever(background=True)
        sock = self._server.transport.sockets[0]  # type: ignore[attr-defined,union-attr]
        self.port = int(sock.getsockname()[1])
        self._ready.set()
        log.info("modbus mock (%s) listening on %s", self.profile.name, self.url)
        ticker = asyncio.ensure_future(self._tick())
        try:
            while self._server.transport is not None and not self._stopped:
                await asyncio.sleep(0.05)
        finally:
            ticker.cancel()

    async def _tick(self) -> None:
        """Advance a running move every few ms of wall time, so the arm moves between reads."""
        while True:
            with self._lock:
                self._advance()
            await asyncio.sleep(0.005)

    def _blocks(self) -> tuple[list[SimData], list[SimData], list[SimData], list[SimData]]:
        out: list[list[SimData]] = []
        for table in _TABLES:
            vals = sorted((v for v in self.profile.values.values() if v.table == table),
                          key=lambda v: v.address)
            if table in ("coil", "discrete_input"):
                top = max((v.address for v in vals), default=0)
                out.append([SimData(0, count=top // 16 + 2, datatype=DataType.BITS)])
                continue
            runs: list[list[int]] = []
            for v in vals:
                if runs and v.address <= runs[-1][1]:
                    runs[-1][1] = max(runs[-1][1], v.address + v.count)
                else:
                    runs.append([v.address, v.address + v.count])
            blocks = [SimData(a, count=b - a, datatype=DataType.REGISTERS) for a, b in runs]
            out.append(blocks or [SimData(65000, count=1, datatype=DataType.REGISTERS)])
        return out[0], out[1], out[2], out[3]

    # ---- request handling ------------------------------------------------------------------------

    def _armed(self, f: Any, moving: bool) -> bool:
        """A counted link fault applies to this request: with ``params.when = "moving"`` only
        during a move, with ``params.after_moves = N`` only once more than N moves have begun (a
        place in the run that does not depend on how fast the machine is, unlike ``at_s``)."""
        if f.params.get("when") == "moving" and not moving:
            return False
        return "after_moves" not in f.params or self.moves_started > int(f.params["after_moves"])

    async def _action(self, fc: int, start: int, address: int, count: int, regs: list[int],
                      values: list[int] | list[bool] | None) -> ExcCodes | None:
        table = _TABLE_OF_FC.get(fc)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION
        if fc in (5, 6) and values is None:
            # pymodbus reads the coil / register back after a single write to build the reply:
            # left as written, so the reply is the echo of the request (Modbus spec 6.5, 6.6)
            return None
        if self._dead:
            await self._drop()
            return ExcCodes.DEVICE_FAILURE
        self.stats["requests"] += 1
        faults = self.cell.faults
        latency = self.latency_s
        lat = faults.active("robot", "modbus_latency")
        if lat is not None:
            latency += float(lat.params.get("ms", 50.0)) / 1000.0
        if latency > 0:
            await asyncio.sleep(latency)
        with self._lock:
            self._advance()
            moving = self._moving
        for f in faults.pending("robot", "modbus_drop"):
            if self._armed(f, moving):
                if faults.take("robot", "modbus_drop") is not None:
                    log.info("modbus mock: dropping the connection (fault)")
                    await self._drop()  # closed before any reply: this request stays unanswered
                    return ExcCodes.DEVICE_FAILURE
        for f in faults.pending("robot", "modbus_die"):
            if self._armed(f, moving):
                if faults.take("robot", "modbus_die") is not None:
                    log.info("modbus mock: the device dies (fault)")
                    await self._die()
                    return ExcCodes.DEVICE_FAILURE
        link = None
        for kind in ("modbus_reset", "modbus_freeze"):
            for f in faults.pending("robot", kind):
                if (f.params.get("when") != "moving" or moving or f.taken) and faults.take("robot", kind):
                    link = f
                    break
        if link is not None:  # served first, then the reply is lost
            with self._lock:
                if values is None:
                    self._publish(table, start, address, count, regs)
                    ret = None
                else:
                    ret = self._write(table, start, address, values, regs)
            if link.kind == "modbus_reset":
                await self._drop()
                return ret
            deadline = time.monotonic() + float(link.params.get("s", 5.0))
            while not self._thaw.is_set() and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            return ret
        for f in faults.pending("robot", "modbus_exception"):
            if self._armed(f, moving):
                if faults.take("robot", "modbus_exception") is not None:
                    self.stats["exceptions"] += 1
                    return ExcCodes(int(f.params.get("code", 4)))
        busy = faults.active("robot", "modbus_busy")
        rate = self.busy_rate if busy is None else float(busy.params.get("rate", 0.5))
        if rate > 0 and self.cell.rng.random() < rate:
            self.stats["exceptions"] += 1
            return ExcCodes.DEVICE_BUSY
        with self._lock:
            if values is None:
                self._publish(table, start, address, count, regs)
                return None
            return self._write(table, start, address, values, regs)

    def _values_in(self, table: str, lo: int, hi: int) -> list[MockValue]:
        return [v for v in self.profile.values.values()
                if v.table == table and v.address < hi and v.address + v.count > lo]

    def _write(self, table: str, start: int, address: int, values: list[Any],
               regs: list[int]) -> ExcCodes | None:
        hit = self._values_in(table, address, address + len(values))
        if any(not v.writable for v in hit):
            self.stats["exceptions"] += 1
            return ExcCodes.ILLEGAL_ADDRESS
        if table == "coil":
            for i, b in enumerate(values):
                self._on_coil(address + i, bool(b))
            return None
        # apply to a copy first: the trigger sees the whole request (command + sequence number)
        new = {address + i: int(x) & 0xFFFF for i, x in enumerate(values)}

        def reg(v: MockValue) -> list[int]:
            return [new.get(a, regs[a - start]) for a in range(v.address, v.address + v.count)]

        p = self.profile
        hb = p.values.get(p.heartbeat.get("value", ""))
        if hb is not None and hb in hit:
            beat = int(unpack(hb, reg(hb)))
            self.received.append(("heartbeat", beat))
            if beat != self._last_heartbeat:  # only a change resets the watchdog
                self._last_heartbeat = beat
                self._heartbeat_wall = time.monotonic()
        stop = p.get("stop")
        stop_value = int(p.move.get("stop_value", 1))
        stopping = stop is not None and stop in hit and int(unpack(stop, reg(stop))) == stop_value
        self._store(new, values, address)  # the request as written: an FC6 reply echoes it
        if stopping:
            assert stop is not None
            self.received.append(("stop", stop_value))
            # acted on: the controller clears the stop request (reads show 0, see _publish)
            self._shadow.update({a: 0 for a in range(stop.address, stop.address + stop.count)})
            self._stop_motion()
        trig = p.values.get(p.move.get("trigger_value", ""))
        if p.move.get("trigger") == "register" and trig is not None and trig in hit:
            seq = int(unpack(trig, reg(trig)))
            self.received.append(("trigger", seq))
            if self.cell.faults.active("robot", "program_stopped") is not None:
                return None
            if self._moving:  # taken when the running move has finished (done_seq = its number)
                self._pending = seq if seq != self.seq else None
            elif seq != self.seq:
                self._take(seq)
        return None

    _pending: int | None = None  # a number written while a move ran, not yet taken

    def _take(self, seq: int) -> None:
        """Take the register-triggered command ``seq``: its command code, target and speed as
        the registers hold them now (robcal_mailbox.script reads them when it takes it)."""
        p = self.profile
        cmd = p.get("command")
        code = (int(unpack(cmd, self._written(cmd))) if cmd is not None
                else int(p.move.get("command_linear", 1)))
        self._pending = None
        self.seq = seq
        self._start_move(seq, code)

    def _store(self, new: dict[int, int], values: list[Any], address: int) -> None:
        """What pymodbus stores after this hook: the request's values."""
        for a, x in new.items():
            values[a - address] = x
        self._shadow.update(new)

    def _on_coil(self, address: int, value: bool) -> None:
        p = self.profile
        prev = self._bits.get(("coil", address), False)
        self._bits[("coil", address)] = value
        stop = p.get("stop")
        if stop is not None and stop.table == "coil" and stop.address == address and value:
            self.received.append(("stop", 1))
            self._stop_motion()
            self._bits[("coil", address)] = False
        trig = p.values.get(p.move.get("trigger_value", ""))
        if (p.move.get("trigger") == "coil" and trig is not None and trig.table == "coil"
                and trig.address == address and value and not prev):
            self.seq += 1
            self.received.append(("trigger", self.seq))
            self._start_move(self.seq, int(p.move.get("command_linear", 1)))

    # ---- motion --------------------------------------------------------------------------------
    def _target(self) -> tuple[Pose, float]:
        """The target pose and speed from the holding registers as the client wrote them."""
        p = self.profile
        mrot = p.move.get("rotation", p.rotation)
        vals = [float(unpack(p.values[n], self._written(p.values[n]))) for n in p.move["target"]]
        pos = np.array([x * LENGTH[p.values[n].unit] for x, n in zip(vals[:3], p.move["target"][:3],
                                                                        strict=True)])
        ang = vals[3:] if mrot == "quat_wxyz" else [
            x * ANGLE[p.values[n].unit] for x, n in zip(vals[3:], p.move["target"][3:], strict=True)]
        r = rotation_from_values(mrot, ang)
        speed = self.default_speed
        sv = p.get("speed")
        if sv is not None:
            s = float(unpack(sv, self._written(sv)))
            if s > 0:
                speed = (s * float(p.move.get("max_speed_mm_s", 1000.0)) / 100.0 if sv.unit == "%"
                         else s * SPEED.get(sv.unit, 1.0))
        return Pose(r, pos), speed

    def _written(self, v: MockValue) -> list[int]:
        return [self._shadow.get(a, 0) for a in range(v.address, v.address + v.count)]

    def _start_move(self, seq: int, command: int) -> None:
        p = self.profile
        if self._moving:  # coil trigger: a new target while moving stops, then starts the next
            self._halt()
            self.stats["preempted"] += 1
        self.ack = seq
        unreachable = int(p.move.get("error_unreachable", 1))
        rejected = p.move.get("result_rejected", 2)
        if command != int(p.move.get("command_linear", 1)):
            self.stats["rejected"] += 1
            self._finish(result=int(rejected), error=int(p.move.get("error_unknown_command", unreachable)),
                         text="unknown command", in_position=False)
            log.info("modbus mock: command %d rejected: unknown command %d", seq, command)
            return
        kin = self.cell.faults.take("robot", "kinematics_error")
        try:
            target, speed = self._target()
            if kin is not None:
                raise UnreachableError(f"injected kinematics error {kin.params.get('code', unreachable)}")
            q0 = self.cell.robot.joints_rad
            q1 = self.cell.robot.nominal.ik(target, q0)
        except (UnreachableError, ValueError) as exc:
            self.stats["rejected"] += 1
            code = int(kin.params.get("code", unreachable)) if kin is not None else unreachable
            self._finish(result=int(rejected), error=code, text=str(exc)[:32], in_position=False)
            log.info("modbus mock: move %d rejected: %s", seq, exc)
            return
        start_pose = self.cell.robot.flange_nominal()
        dist = float(np.linalg.norm(target.translation_mm - start_pose.translation_mm))
        ang = rotation_angle_rad(target.rotation @ start_pose.rotation.T)
        qmax = np.asarray(self.cell.robot.nominal.max_joint_speed_rad_s, dtype=float)
        t_joint = float(np.max(np.abs(q1 - q0) / qmax))
        self._duration = max(dist / max(speed, 1e-6), ang / self.angular_speed, t_joint, 0.02) * 1.5
        self._q0, self._q1, self._t0 = q0, q1, self.cell.clock.now()
        self._moving = True
        self.moves_started += 1
        if p.move.get("trigger") != "register":
            # a coil-triggered robot reports its current state; a register mailbox keeps the
            # previous command's result and error until done names the new one (docs/modbus.md)
            self.result, self.error, self.error_text = 0, 0, ""
        self.stats["moves"] += 1
        self.moves.append({"seq": seq, "target_mm": target.translation_mm.tolist(), "speed_mm_s": speed,
                           "t_sim_s": self._t0})

    def _advance(self) -> None:
        if not self._moving:
            return
        hb = self.profile.heartbeat
        if hb and time.monotonic() - self._heartbeat_wall > float(hb.get("timeout_s", 2.0)):
            self._halt()
            self._finish(result=int(self.profile.move.get("result_stopped", 3)),
                         error=int(hb.get("error_code", 0)), text="heartbeat lost", in_position=False)
            return
        s = (self.cell.clock.now() - self._t0) / self._duration
        for f in self.cell.faults.pending("robot", "robot_fault"):
            if s >= float(f.params.get("at", 0.3)) and self.cell.faults.take("robot", "robot_fault"):
                self._halt()
                code = int(f.params.get("code", 3))
                self._finish(result=int(f.params.get("result", 4)), error=code,
                             text="protective stop" if code == 3 else f"fault {code}", in_position=False)
                return
        if s >= 1.0:
            self.cell.robot.set_joints(self._q1)
            self._moving = False
            self._finish(result=int(self.profile.move.get("result_success", 1)), error=0, text="",
                         in_position=True)
            return
        k = s * s * (3.0 - 2.0 * s)
        self.cell.robot.set_joints(self._q0 + (self._q1 - self._q0) * k)

    def _halt(self) -> None:
        self._advance_to_now()
        self._moving = False

    def _advance_to_now(self) -> None:
        s = min((self.cell.clock.now() - self._t0) / max(self._duration, 1e-9), 1.0)
        k = s * s * (3.0 - 2.0 * s)
        self.cell.robot.set_joints(self._q0 + (self._q1 - self._q0) * k)

    def _stop_motion(self) -> None:
        if self._moving:
            self.stats["stopped"] += 1  # a stop request that found a move in progress (for tests)
            self._halt()
            self._finish(result=int(self.profile.move.get("result_stopped", 3)), error=0,
                         text="stopped", in_position=False)

    def _finish(self, *, result: int, error: int, text: str, in_position: bool) -> None:
        self.result, self.error, self.error_text = result, error, text
        self._in_position = in_position
        self.done = self.seq
        if self._pending is not None:  # the number written while the move ran: taken now
            self._take(self._pending)

    _in_position = True

    # ---- the state on the wire ----------------------------------------------------------------
    def _state(self) -> dict[str, float | int | str]:
        """Every robot-side value now, in the profile's units."""
        p = self.profile
        pose = self.cell.robot.flange_nominal()
        out: dict[str, float | int | str] = {}
        for n, x in zip(p.pose[:3], pose.translation_mm, strict=True):
            out[n] = float(x) / LENGTH[p.values[n].unit]
        ang = rotation_to_values(p.rotation, pose.rotation)
        for n, a in zip(p.pose[3:], ang, strict=True):
            out[n] = a if p.rotation == "quat_wxyz" else a / ANGLE[p.values[n].unit]
        for n, q in zip(p.joints, self.cell.robot.joints_rad, strict=False):
            out[n] = float(q) / ANGLE[p.values[n].unit]
        st = p.status
        in_position = int(not self._moving and self._in_position)
        for role, value in (("busy", int(self._moving)), ("in_position", in_position),
                            ("result", self.result), ("error", self.error),
                            ("error_text", self.error_text)):
            if isinstance(st.get(role), str):
                out[st[role]] = value
        for role, value in (("ack", self.ack), ("done", self.done)):
            if isinstance(p.move.get(role), str):
                out[p.move[role]] = value
        for n in p.identity:
            out[n] = float(p.expect.get(n, 1))
        return out

    def _publish(self, table: str, start: int, address: int, count: int, regs: list[int]) -> None:
        state = self._state()
        if table in ("coil", "discrete_input"):
            for name, x in state.items():
                v = self.profile.values[name]
                if v.table == table:
                    self._bits[(table, v.address)] = bool(x)
            for (t, a), b in self._bits.items():
                if t == table and (a // 16 - start) < len(regs):
                    i = a // 16 - start
                    regs[i] = (regs[i] | (1 << (a % 16))) if b else (regs[i] & ~(1 << (a % 16)))
            return
        for name, x in state.items():
            v = self.profile.values[name]
            if v.table != table or v.writable:
                continue
            i = v.address - start
            if 0 <= i and i + v.count <= len(regs):
                regs[i: i + v.count] = pack(v, x)
        stop = self.profile.get("stop")
        if stop is not None and stop.table == table:  # a stop acted on reads back cleared
            i = stop.address - start
            if 0 <= i and i + stop.count <= len(regs):
                regs[i: i + stop.count] = self._written(stop)


#: what each key of ``[mock.modbus]`` takes (the defaults are :class:`ModbusRobotMock`'s)
MODBUS_OPTIONS = {
    "profile": Option("string"), "host": Option("string"), "port": Option("integer", min=0, max=65535),
    "latency_ms": Option("number", min=0.0), "busy_rate": Option("number", min=0.0, max=1.0),
    "angular_speed_deg_s": Option("number", min=0.0, min_open=True),
    "default_speed_mm_s": Option("number", min=0.0, min_open=True),
    "device_id": Option("integer", min=0, max=255),
}


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): a Modbus robot on loopback TCP.
    ``table`` (``[mock.modbus]``) holds the :class:`ModbusRobotMock` options; the profile
    defaults to the driver's (``[robot.options].profile``)."""
    from robcal.mocks.serve import RunningMock

    opts = read_options(Reader(table, request.where, request.file), MODBUS_OPTIONS)
    opts.setdefault("profile", str(request.driver_options.get("profile", "robcal-mailbox")))
    try:
        mock = ModbusRobotMock(cell, **opts)
    except (TypeError, ValueError, KeyError, tomllib.TOMLDecodeError) as exc:
        raise request.error(f"cannot serve profile {opts['profile']!r}: {exc}") from exc
    mock.start()
    return RunningMock(address={"url": mock.url, "profile": mock.profile.name,
                                "controller": "modbus mock"},
                       driver_options={"url": mock.url}, close=mock.stop,
                       text=f"listening on {mock.url} (profile {mock.profile.name})", device=mock)
