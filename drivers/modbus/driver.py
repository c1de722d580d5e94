"""The ``modbus`` robot driver: any controller whose register map a profile describes.

Why one module of ~720 lines: one class, whose move protocol (target block, trigger, sequence
counter, busy/arrived), reconnection, heartbeat and interrupted-move rule all share the one
link's state and lock. Around it: the register map and its codec (profile.py, codec.py), the
pose ⇄ values conversion (poses.py), the typed exceptions (errors.py), the options (options.py).

``driver = "modbus"`` with options ``url`` (``modbus://HOST:PORT``, ``HOST:PORT`` or ``HOST``
with the profile's port) and ``profile`` (a shipped name such as ``robcal-mailbox`` or a
profile file, see :mod:`robcal.drivers.modbus.profile` and docs/modbus.md). pymodbus 3.16's
synchronous TCP client does the Modbus; this module only decides what to read and write.

- **Reads**: the pose, the joints and each group the profile declares are read with one request
  each (FC1-4), never torn across two; the status poll of a move or a settle reads status, pose
  and joints in as few requests as the map allows (one for robcal-mailbox).
- **Writes are verified**: the target block goes out in one FC16 and is read back; a mismatch is
  a :class:`~robcal.errors.ProtocolError` naming the register.
- **Exceptions** 01/02/03/04/06 become typed errors that name the value, the table, the
  addresses and the profile (:class:`ModbusExceptionError` and its subclasses); 06 (busy) is
  retried with back-off for ``busy_retry_s`` first.
- **A dropped connection** is re-established with exponential back-off (``reconnect_s`` in
  all). A read is then repeated (reads are idempotent). A move that was in flight is **not**:
  a link failure during a move raises :class:`MoveInterruptedError`, so the runner journals the
  fault and a resume re-issues the move deliberately; an interrupted move is never repeated
  silently nor taken as done.
- **Every fault during a move commands the stop** (:meth:`ModbusRobot._moving`): the stop is
  written (the link re-opened first if needed) and ``busy`` read back, and the error ends with
  one of :data:`STOP_OUTCOMES` ("stopped, confirmed", "stop sent, not confirmed", "could not
  send the stop: …"), keeping its type. ``close`` writes the stop and reads it back too, best
  effort, never raising.
- **Moves**: target block (with speed and command when adjacent), read back, then the trigger:
  a rising edge on a coil (written 0, then 1), or a new sequence number in a register whose
  echo (``ack``, then ``done``) ties the robot's answer to this command. The result and error
  codes are reported with the profile's texts. The move then has to have arrived: the actual
  pose within ``arrive_tol_mm`` / ``arrive_tol_deg`` of the target (default three steps of the
  map's resolution, at least 0.01 mm / 0.001°).
- **Heartbeat**: when the profile has one, the driver writes a changed counter on connect,
  immediately before every trigger, and (a thread) every ``period_s`` while connected: a robot
  program's watchdog counts the age from its own start (docs/modbus.md).
- **Resolution**: ``capabilities`` carries the map's pose resolution (the quantisation the
  solver adds to its noise model as q/√12) and, for a map too coarse for calibration, the
  reason and what to use instead (``calibration_refusal``; ``robcal run`` refuses it, reading
  works).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException

from robcal.drivers.modbus.codec import BIT_TABLES, decode, encode
from robcal.drivers.modbus.profile import (
    ROTATIONS,
    Profile,
    load_profile,
    profile_path,
    read_plan,
)
from robcal.drivers.options import options_from_table
from robcal.drivers.robot import (
    Capabilities,
    JointSample,
    PoseSample,
    Robot,
    RobotStatus,
    SafetyEnvelope,
    pose_gap,
)
from robcal.drivers.stop_outcome import (  # the one vocabulary (docs/robots.md); tests import it here
    STOP_CONFIRMED,
    STOP_NOT_SENT,
    STOP_OUTCOMES,  # noqa: F401
    STOP_SENT,
    with_stop_outcome,
)
from robcal.errors import (
    ConfigError,
    ConnectionLostError,
    DeviceTimeoutError,
    ProtocolError,
    RobcalError,
    RobotFaultError,
)
from robcal.geometry import Pose

from .errors import (
    EXCEPTION_CLASS,
    EXCEPTION_TEXT,
    DeviceBusyError,
    DeviceFailureError,
    IllegalAddressError,
    IllegalFunctionError,
    IllegalValueError,
    ModbusExceptionError,
    MoveInterruptedError,
)
from .options import ModbusOptions, parse_url
from .poses import pose_from, values_of

__all__ = ["EXCEPTION_TEXT", "DeviceBusyError", "DeviceFailureError", "IllegalAddressError",
           "IllegalFunctionError", "IllegalValueError", "ModbusExceptionError", "ModbusOptions",
           "ModbusRobot", "MoveInterruptedError", "parse_url"]

log = logging.getLogger(__name__)

@functools.cache
def _counting(base: type[ModbusTcpClient]) -> type[ModbusTcpClient]:
    """pymodbus's client (whatever ``ModbusTcpClient`` names: tests trace it) calling
    ``on_sent`` for each request that left through the socket: after a failed request this
    tells "sent, no answer" from "never sent"."""

    class Counting(base):  # type: ignore[valid-type,misc]
        on_sent: Any = None

        def send(self, request: bytes, addr: tuple[str, int] | None = None) -> int:
            n = super().send(request, addr)
            if n and self.on_sent is not None:
                self.on_sent()
            return int(n or 0)

    return Counting


def _link_text(exc: BaseException, timeout_s: float) -> str:
    if isinstance(exc, ModbusIOException):
        return f"no reply within {timeout_s:g} s"
    return f"connection closed or reset ({exc})" if str(exc) else "connection closed or reset"


class ModbusRobot(Robot):
    """The ``modbus`` back-end; see the module docstring."""

    name = "modbus"

    def __init__(self, options: ModbusOptions, *, envelope: SafetyEnvelope | None = None,
                 where: str = "[robot.options]") -> None:
        super().__init__(envelope)
        self.options = options
        text, _ = profile_path(options.profile)
        self.profile: Profile = load_profile(options.profile)
        self.profile_sha256 = hashlib.sha256(text.encode()).hexdigest()
        self.host, self.port = parse_url(options.url, self.profile.port, where)
        self.device_id = self.profile.device_id if options.device_id < 0 else options.device_id
        p = self.profile
        self.capabilities = Capabilities(
            cartesian_moves=p.move is not None, joint_moves=False, streaming=False,
            native_rotation=ROTATIONS[p.pose_rotation][1],
            pose_resolution_mm=p.pose_resolution_mm, angle_resolution_rad=p.angle_resolution_rad,
            joint_resolution_rad=p.joint_resolution_rad, measured_pose=True, measured_joints=True,
            n_joints=len(p.joints) or 6, calibration_refusal=p.calibration_refusal())
        self._lock = threading.RLock()
        self._client: ModbusTcpClient | None = None
        self._sent = 0  # requests that left through a socket (see _counting)
        self._hb_lock = threading.Lock()
        self._in_move = False
        self._snapshot: dict[str, Any] | None = None
        self._snap_pose: PoseSample | None = None
        self._snap_joints: JointSample | None = None
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self._hb_count = 0
        self.stats_counts = {"requests": 0, "busy_retries": 0, "reconnects": 0, "moves": 0}
        self._rtt: deque[float] = deque(maxlen=1 << 16)  # request round trips (s), newest
        st = p.status
        self._status_names = tuple(n for n in (st.busy, st.in_position, st.error, st.result,
                                               st.error_text, st.mode, st.enabled) if n)
        mv = p.move
        self._move_names = tuple(n for n in ((mv.ack, mv.done) if mv else ()) if n)

    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot]") -> ModbusRobot:
        table = {k: v for k, v in dict(options).items() if k not in ("driver", "name")}
        opts = options_from_table(ModbusOptions, table, where=where, driver="modbus",
                                  required=("url",))
        return cls(opts, envelope=envelope, where=where)

    # ---- link ---------------------------------------------------------------------------------
    def _open_client(self) -> ModbusTcpClient:
        c = _counting(ModbusTcpClient)(self.host, port=self.port, timeout=self.options.timeout_s,
                                       retries=0, reconnect_delay=0, reconnect_delay_max=0)
        c.on_sent = self._count_sent  # type: ignore[attr-defined]
        if not c.connect():
            c.close()
            raise ConnectionLostError(f"modbus: cannot connect to {self.host}:{self.port} "
                                      f"(profile {self.profile.name})")
        return c

    def _count_sent(self) -> None:
        self._sent += 1

    def _connect_internal(self) -> dict[str, str]:
        self._client = self._open_client()
        ident: dict[str, str] = {"driver": "modbus", "url": f"modbus://{self.host}:{self.port}",
                                 "profile": self.profile.name, "profile_sha256": self.profile_sha256,
                                 "device_id": str(self.device_id)}
        try:
            if self.profile.identity:
                values = self._read_values([self.profile.identity])
                for n in self.profile.identity:
                    ident[n] = f"{values[n]:g}" if isinstance(values[n], float) else str(values[n])
                for n, want in self.profile.expect.items():
                    got = values.get(n)
                    if got is None:
                        got = self._read_values([(n,)])[n]
                    if float(got) != want:
                        raise ConfigError(f"modbus: {self.profile.describe(n)} reads {got}, the profile "
                                          f"expects {want:g}: this controller does not serve this map")
            else:
                self._read_values([self.profile.pose])  # the map answers
            if self.profile.heartbeat is not None:
                # a *changed* value before anything else: a robot program counts the heartbeat's
                # age from its own start (docs/modbus.md), and may hold our last session's value
                hb = self.profile.heartbeat.value
                self._hb_count = int(self._read_values([(hb,)])[hb])
                self._beat()
        except BaseException:
            if self._client is not None:
                self._client.close()
            self._client = None
            raise
        if self.profile.heartbeat is not None:
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat, name="modbus-heartbeat",
                                               daemon=True)
            self._hb_thread.start()
        return ident

    def _close_internal(self) -> None:
        """Stop the heartbeat, write the stop and read it back (best effort: one connection
        attempt, never raises: a close after a fault must not hide the fault), close the link."""
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(2.0)
            self._hb_thread = None
        try:
            if self.profile.move is not None and self.profile.move.stop is not None:
                outcome = self._command_stop(patient=False)
                (log.info if outcome == STOP_CONFIRMED else log.warning)("modbus close: %s", outcome)
        except Exception as exc:  # never over the original error
            log.warning("modbus close: stop failed: %s", exc)
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None

    def _beat(self) -> None:
        """Write the next heartbeat value now (a change the robot program sees)."""
        hb = self.profile.heartbeat
        assert hb is not None
        with self._hb_lock:
            self._hb_count = (self._hb_count + 1) % 65536
            n = self._hb_count
        self._write_values((hb.value,), {hb.value: n}, verify=False)

    def _heartbeat(self) -> None:
        hb = self.profile.heartbeat
        assert hb is not None
        spec = self.profile.values[hb.value]
        while not self._hb_stop.wait(hb.period_s):
            with self._hb_lock:
                self._hb_count = (self._hb_count + 1) % 65536
                n = self._hb_count
            try:
                with self._lock:
                    c = self._client
                    if c is None or not c.connected:
                        continue
                    c.write_register(spec.address, encode(spec, n)[0], device_id=self.device_id)
            except Exception as exc:  # the main path reports link problems
                log.debug("modbus heartbeat: %s", exc)

    def _reconnect(self, cause: BaseException) -> None:
        """Reopen the link with exponential back-off; ConnectionLostError after reconnect_s."""
        deadline = time.monotonic() + self.options.reconnect_s
        delay = 0.05
        log.warning("modbus: link to %s:%d lost (%s); reconnecting", self.host, self.port, cause)
        while True:
            if self._client is not None:
                self._client.close()
                self._client = None
            try:
                self._client = self._open_client()
                self.stats_counts["reconnects"] += 1
                log.info("modbus: reconnected to %s:%d", self.host, self.port)
                return
            except ConnectionLostError:
                if time.monotonic() + delay > deadline:
                    raise ConnectionLostError(
                        f"modbus: link to {self.host}:{self.port} lost ({cause}) and not back within "
                        f"{self.options.reconnect_s:g} s (profile {self.profile.name})") from cause
                time.sleep(delay)
                delay = min(delay * 2.0, 1.0)

    # ---- one request ----------------------------------------------------------------------------
    def _what(self, table: str, address: int, count: int, names: list[str] | tuple[str, ...]) -> str:
        kind = self.profile.table_name(table)
        span = f"{address}" if count == 1 else f"{address}-{address + count - 1}"
        return f"{', '.join(names)} ({kind} {span})"

    def _request(self, op: str, table: str, address: int, arg: Any, names: list[str] | tuple[str, ...],
                 *, idempotent: bool = True) -> Any:
        """One Modbus request with busy retries and reconnects. ``op``: "read" or "write";
        ``arg``: the count (read) or the values (write)."""
        count = arg if op == "read" else len(arg)
        what = self._what(table, address, count, names)
        busy_deadline: float | None = None
        delay = 0.01
        drops = 0
        while True:
            with self._lock:
                try:
                    if self._client is None:
                        raise ConnectionException("not connected")
                    t0 = time.perf_counter()
                    rr = self._call(op, table, address, arg)
                    self._rtt.append(time.perf_counter() - t0)
                    self.stats_counts["requests"] += 1
                except (ConnectionException, ModbusIOException, OSError) as exc:
                    if self._in_move or not idempotent:
                        # the move's fault path commands the stop and says whether it arrived
                        if self._client is not None:
                            self._client.close()
                            self._client = None
                        raise MoveInterruptedError(
                            f"modbus: the link failed during a move ({op} of {what}: "
                            f"{_link_text(exc, self.options.timeout_s)}; profile {self.profile.name}); "
                            "the move is not repeated (resume the run to re-issue it)") from exc
                    drops += 1
                    if drops > 3:  # a peer that accepts and drops again: not a passing glitch
                        raise ConnectionLostError(
                            f"modbus: {op} of {what} failed {drops} times with the link re-established "
                            f"in between ({exc}); profile {self.profile.name}") from exc
                    self._reconnect(exc)
                    continue
            if not rr.isError():
                return rr
            code = int(getattr(rr, "exception_code", 0) or 0)
            if code == 6:
                now = time.monotonic()
                busy_deadline = busy_deadline or now + self.options.busy_retry_s
                if now < busy_deadline:
                    self.stats_counts["busy_retries"] += 1
                    time.sleep(delay)
                    delay = min(delay * 2.0, 0.2)
                    continue
            cls = EXCEPTION_CLASS.get(code, ModbusExceptionError)
            raise cls(f"modbus: exception {code:02d} ({EXCEPTION_TEXT.get(code, 'unknown')}) on {op} "
                      f"of {what}, profile {self.profile.name} ({self.profile.file})",
                      code=code, what=what, profile=self.profile.name)

    def _call(self, op: str, table: str, address: int, arg: Any) -> Any:
        c = self._client
        assert c is not None
        dev = self.device_id
        if op == "read":
            fn = {"coil": c.read_coils, "discrete_input": c.read_discrete_inputs,
                  "holding": c.read_holding_registers, "input": c.read_input_registers}[table]
            return fn(address, count=arg, device_id=dev)
        if table == "coil":
            if len(arg) == 1:
                return c.write_coil(address, bool(arg[0]), device_id=dev)
            return c.write_coils(address, [bool(b) for b in arg], device_id=dev)
        if table != "holding":
            raise ConfigError(f"modbus: cannot write {self.profile.table_name(table)}")
        if len(arg) == 1:
            return c.write_register(address, int(arg[0]), device_id=dev)
        return c.write_registers(address, [int(v) for v in arg], device_id=dev)

    def _command_stop(self, *, confirm: bool = True, patient: bool = True) -> str:
        """Write the stop and (``confirm``) read the robot's state back; one of
        :data:`STOP_OUTCOMES`. Never raises. A link that is down is re-opened (``patient``:
        with back-off for ``reconnect_s``, else one attempt); a request that left the socket
        and got no answer counts as sent."""
        mv = self.profile.move
        if mv is None or mv.stop is None:
            return STOP_NOT_SENT
        spec = self.profile.values[mv.stop]
        regs = encode(spec, mv.stop_value)
        sent = answered = False
        with self._lock:
            for _ in range(3):
                try:
                    self._ensure_link(patient)
                    before = self._sent
                    try:
                        rr = self._call("write", spec.table, spec.address, regs)
                    except (ConnectionException, ModbusIOException, OSError) as exc:
                        sent = sent or self._sent > before
                        log.warning("modbus: stop: %s", _link_text(exc, self.options.timeout_s))
                        self._drop_client()
                        if sent:
                            break
                        continue
                    sent = True
                    answered = not rr.isError()
                    if not answered:
                        log.warning("modbus: stop answered with exception %s",
                                    getattr(rr, "exception_code", "?"))
                    break
                except Exception as exc:  # cannot connect
                    log.warning("modbus: stop: %s", exc)
                    self._drop_client()
                    break
        if not sent:
            return STOP_NOT_SENT
        if not confirm:
            return STOP_SENT
        return STOP_CONFIRMED if self._confirm_stopped() else STOP_SENT

    def _confirm_stopped(self) -> bool:
        """Read busy back until the robot reports standing still (``stop_confirm_s``)."""
        busy = self.profile.status.busy
        if busy is None:
            return False
        deadline = time.monotonic() + self.options.stop_confirm_s
        spec = self.profile.values[busy]
        while True:
            try:
                with self._lock:
                    self._ensure_link(False)
                    rr = self._call("read", spec.table, spec.address, spec.count)
                if rr.isError():
                    return False
                data = rr.bits if spec.table in BIT_TABLES else rr.registers
                if not decode(spec, data[: spec.count]):
                    return True
            except Exception as exc:
                log.warning("modbus: reading the stop back: %s", exc)
                self._drop_client()
                return False
            if time.monotonic() > deadline:
                return False
            time.sleep(self.options.poll_s)

    def _ensure_link(self, patient: bool) -> None:
        if self._client is not None and self._client.connected:
            return
        if patient:
            self._reconnect(ConnectionException("link down"))
        else:
            self._drop_client()
            self._client = self._open_client()

    def _drop_client(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None

    # ---- values ---------------------------------------------------------------------------------
    def _read_values(self, groups: list[tuple[str, ...]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for table, address, count, names in read_plan(self.profile, groups):
            rr = self._request("read", table, address, count, names)
            data = rr.bits if table in BIT_TABLES else rr.registers
            if len(data) < count:
                raise ProtocolError(f"modbus: {self._what(table, address, count, names)}: got "
                                    f"{len(data)} of {count} values")
            for n in names:
                v = self.profile.values[n]
                i = v.address - address
                out[n] = decode(v, data[i: i + v.count])
        return out

    def _write_values(self, names: tuple[str, ...], values: dict[str, Any], *, verify: bool = True,
                      idempotent: bool = True) -> None:
        """Write contiguous values of one table in one request, optionally read back."""
        specs = sorted((self.profile.values[n] for n in names), key=lambda v: v.address)
        table = specs[0].table
        regs: list[int] = []
        for v in specs:
            try:
                regs += encode(v, values[v.name])
            except ValueError as exc:
                raise ConfigError(f"modbus: {self.profile.describe(v.name)}: {exc}") from exc
        address = specs[0].address
        self._request("write", table, address, regs, [v.name for v in specs], idempotent=idempotent)
        if verify:
            rr = self._request("read", table, address, len(regs), [v.name for v in specs])
            back = list(rr.bits[: len(regs)]) if table in BIT_TABLES else list(rr.registers)
            want = [bool(r) for r in regs] if table in BIT_TABLES else regs
            for i, (a, b) in enumerate(zip(want, back, strict=False)):
                if a != b:
                    raise ProtocolError(f"modbus: write not verified: {self.profile.table_name(table)} "
                                        f"{address + i} reads back {b} after writing {a} "
                                        f"({', '.join(v.name for v in specs)}, profile {self.profile.name})")

    # ---- reads ----------------------------------------------------------------------------------
    def _take_snapshot(self) -> dict[str, Any]:
        """Status, pose and joints in as few requests as the map allows (each group whole)."""
        p = self.profile
        groups = [*((n,) for n in self._status_names + self._move_names), p.pose, p.joints]
        values = self._read_values([g for g in groups if g])
        t = time.monotonic()
        self._snap_pose = PoseSample(pose_from(p, values, p.pose, p.pose_rotation), t_monotonic_s=t)
        self._snap_joints = (JointSample(np.array([float(values[n]) * p.factor(n) for n in p.joints]),
                                         t_monotonic_s=t) if p.joints else None)
        self._snapshot = values
        return values

    def _status_from(self, v: dict[str, Any]) -> RobotStatus:
        st = self.profile.status
        code = int(v[st.error]) if st.error else None
        result = int(v[st.result]) if st.result else None
        failed_result = (result is not None and self.profile.move is not None
                         and result not in (0, self.profile.move.result_success))
        text = ""
        if code:
            text = self.profile.error_codes.get(code, f"error code {code}")
        if st.error_text and v.get(st.error_text):
            text = f"{text}: {v[st.error_text]}" if text else str(v[st.error_text])
        if result is not None and failed_result and not text:
            text = self.profile.result_codes.get(result, f"result code {result}")
        return RobotStatus(enabled=bool(v[st.enabled]) if st.enabled else True,
                           moving=bool(v[st.busy]) if st.busy else False,
                           error=bool(code), error_code=code, error_text=text,
                           mode=str(v[st.mode]) if st.mode else "")

    def _status_internal(self) -> RobotStatus:
        return self._status_from(self._take_snapshot())

    def _read_pose_internal(self) -> PoseSample:
        s = self._snap_pose
        if s is not None and time.monotonic() - s.t_monotonic_s < self.options.poll_s:
            self._snap_pose = None  # each snapshot serves one reading
            return s
        values = self._read_values([self.profile.pose])
        return PoseSample(pose_from(self.profile, values, self.profile.pose, self.profile.pose_rotation))

    def _read_joints_internal(self) -> JointSample:
        if not self.profile.joints:
            raise NotImplementedError(f"modbus: profile {self.profile.name} has no joints")
        s = self._snap_joints
        if s is not None and time.monotonic() - s.t_monotonic_s < self.options.poll_s:
            self._snap_joints = None
            return s
        values = self._read_values([self.profile.joints])
        return JointSample(np.array([float(values[n]) * self.profile.factor(n) for n in self.profile.joints]))

    # ---- moves ----------------------------------------------------------------------------------
    def _stop_internal(self) -> None:
        mv = self.profile.move
        if mv is None or mv.stop is None:
            return
        outcome = self._command_stop(confirm=False, patient=False)
        if outcome == STOP_NOT_SENT:
            raise ConnectionLostError(f"modbus: {outcome} (profile {self.profile.name})")

    def _arrive_tolerances(self) -> tuple[float, float]:
        o, c = self.options, self.capabilities
        tol_mm = o.arrive_tol_mm or max(3.0 * c.pose_resolution_mm, 0.01)
        tol_rad = math.radians(o.arrive_tol_deg) if o.arrive_tol_deg else max(3.0 * c.angle_resolution_rad,
                                                                              math.radians(0.001))
        return tol_mm, tol_rad

    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        p = self.profile
        mv = p.move
        assert mv is not None
        values: dict[str, Any] = values_of(self.profile, target, mv.target, mv.rotation)
        if mv.speed is not None:
            sv = p.values[mv.speed]
            values[mv.speed] = (speed_mm_s / mv.max_speed_mm_s * 100.0 if sv.unit == "%"
                                else speed_mm_s / p.factor(mv.speed))
        if mv.command is not None:
            values[mv.command] = mv.command_linear
        trig = p.values[mv.trigger_value]
        with_trigger = (mv.command is not None and mv.command not in mv.block
                        and p.values[mv.command].end == trig.address)
        # 1. the target block (+ speed, command when adjacent), verified
        self._write_values(mv.block, values)
        for extra in (mv.speed, mv.command):
            if extra is not None and extra not in mv.block and not (extra == mv.command and with_trigger):
                self._write_values((extra,), values)
        deadline = time.monotonic() + timeout_s
        self.stats_counts["moves"] += 1
        # 2. the trigger
        if mv.trigger == "register":
            assert mv.done is not None
            before = self._read_values([tuple(n for n in (mv.trigger_value, mv.done, mv.ack) if n)])
            seq = max(int(before[mv.trigger_value]), int(before[mv.done])) % 65535 + 1
            names = (mv.command, mv.trigger_value) if with_trigger else (mv.trigger_value,)
            values[mv.trigger_value] = seq
            if p.heartbeat is not None:
                self._beat()  # fresh for the robot program's watchdog as the move starts
            with self._moving():
                self._write_values(tuple(n for n in names if n), values, verify=False, idempotent=False)
                self._wait_sequence(seq, deadline, timeout_s)
        else:
            self._write_values((mv.trigger_value,), {mv.trigger_value: False}, verify=True)
            if p.heartbeat is not None:
                self._beat()
            with self._moving():
                self._write_values((mv.trigger_value,), {mv.trigger_value: True}, verify=False,
                                   idempotent=False)
                self._wait_flags(target, deadline, timeout_s)
        # 3. arrived?
        tol_mm, tol_rad = self._arrive_tolerances()
        self._wait_arrived(target, tol_mm=tol_mm, tol_deg=math.degrees(tol_rad), deadline=-math.inf,
                           fail=lambda gap, _: RobotFaultError(
                               f"modbus: the move ended {gap} (tolerance {tol_mm:g} mm / "
                               f"{math.degrees(tol_rad):g}°; profile {p.name})", device="modbus"))

    @contextlib.contextmanager
    def _moving(self) -> Iterator[None]:
        """A move in flight: any error (the device's exception, its own fault, a timeout, the
        link) commands the stop, and the error says which of :data:`STOP_OUTCOMES` holds."""
        self._in_move = True
        try:
            yield
        except BaseException as exc:
            self._in_move = False
            # Ctrl-C and the like: one attempt, no back-off (the operator wants out now)
            outcome = self._command_stop(patient=isinstance(exc, Exception))
            if isinstance(exc, RobcalError):
                err: BaseException = exc
            elif isinstance(exc, Exception):
                err = MoveInterruptedError(f"modbus: the move failed ({type(exc).__name__}: {exc}; "
                                           f"profile {self.profile.name}); the move is not repeated")
            else:  # KeyboardInterrupt and the like: stopped, then passed on unchanged
                log.warning("modbus: %s during a move: %s", type(exc).__name__, outcome)
                raise
            with_stop_outcome(err, outcome)
            if err is exc:
                raise
            raise err from exc
        finally:
            self._in_move = False

    def _timeout(self, timeout_s: float, what: str) -> DeviceTimeoutError:
        """The move's fault path (:meth:`_moving`) commands the stop and adds its outcome."""
        return DeviceTimeoutError(f"modbus: {what} within {timeout_s:g} s (profile {self.profile.name})")

    def _wait_sequence(self, seq: int, deadline: float, timeout_s: float) -> None:
        p = self.profile
        mv = p.move
        assert mv is not None and mv.done is not None
        ack_deadline = time.monotonic() + self.options.ack_timeout_s
        acked = mv.ack is None
        while True:
            v = self._take_snapshot()
            if not acked and mv.ack is not None:
                acked = int(v[mv.ack]) == seq or int(v[mv.done]) == seq
            if int(v[mv.done]) == seq:
                break
            now = time.monotonic()
            if not acked and now > ack_deadline:
                raise self._timeout(self.options.ack_timeout_s,
                                    f"the robot program did not acknowledge command {seq} "
                                    f"({p.describe(mv.ack or mv.trigger_value)}; is it running?)")
            if now > deadline:
                raise self._timeout(timeout_s, f"move {seq} did not finish")
            time.sleep(self.options.poll_s)
        st = self._status_from(v)
        result = int(v[p.status.result]) if p.status.result else None
        if st.error or (result is not None and mv.result_success is not None and result != mv.result_success):
            rtext = p.result_codes.get(result, f"result {result}") if result is not None else ""
            raise RobotFaultError(f"modbus: move {seq} failed: {rtext}"
                                  + (f"; {st.error_text}" if st.error_text else "")
                                  + f" (profile {p.name})", code=st.error_code or result, device="modbus")

    def _wait_flags(self, target: Pose, deadline: float, timeout_s: float) -> None:
        """Coil protocol: busy (or not in position) after the edge, then idle at the target."""
        p = self.profile
        st = p.status
        start_deadline = time.monotonic() + self.options.start_timeout_s
        tol_mm, tol_rad = self._arrive_tolerances()
        started = False
        while True:
            v = self._take_snapshot()
            status = self._status_from(v)
            if st.busy is not None:
                busy = bool(v[st.busy])
            else:  # the loader makes sure one of the two flags exists for a coil trigger
                assert st.in_position is not None
                busy = not bool(v[st.in_position])
            if status.error:
                raise RobotFaultError(f"modbus: move refused or failed: error {status.error_code} "
                                      f"({status.error_text}) (profile {p.name})",
                                      code=status.error_code, device="modbus")
            started = started or busy
            pose = self._snap_pose.base_from_flange if self._snap_pose else None
            gap_mm, gap_deg = pose_gap(pose, target) if pose is not None else (math.inf, math.inf)
            at_target = gap_mm <= tol_mm and gap_deg <= math.degrees(tol_rad)
            if not busy and (started or at_target):
                return
            now = time.monotonic()
            if not started and now > start_deadline:
                raise self._timeout(self.options.start_timeout_s, "the move did not start")
            if now > deadline:
                raise self._timeout(timeout_s, "the move did not finish")
            time.sleep(self.options.poll_s)

    # ---- extras --------------------------------------------------------------------------------
    def link_stats(self) -> dict[str, Any]:
        """Requests, busy retries, reconnects and moves since construction, and the round-trip
        time of the requests (ms: p50, p90, p99, max) — the run journals it."""
        rtt = np.array(self._rtt, dtype=float) * 1000.0
        lat = ({k: float(np.percentile(rtt, q)) for k, q in (("p50", 50), ("p90", 90), ("p99", 99))}
               | {"max": float(rtt.max())}) if rtt.size else {}
        return {**self.stats_counts, "latency_ms": lat, "profile": self.profile.name}

    def read_state(self) -> dict[str, Any]:
        """Every value of the pose, joints, status and identity, decoded (robcal robot read)."""
        p = self.profile
        singles = [(n,) for n in (*self._status_names, *self._move_names, *p.identity)]
        return self._read_values([g for g in (p.pose, p.joints, *singles) if g])

