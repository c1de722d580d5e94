"""KUKA RSI driver: the PC side of the RSI UDP exchange, moving the arm by absolute corrections.

Why one module of ~750 lines: it is one class, the Robot side of one state machine (life cycle
of the loop process, its events, readings, moves); the pieces that stand alone (options,
planning, statistics, the loop, the codec) are modules of their own.

The robot controller (KRC) is the UDP client: every cycle (4 ms with ``#IPO_FAST``, 12 ms with
``#IPO``) it sends a ``<Rob Type="KUKA">`` frame to the address in its ethernet config XML and
expects a ``<Sen Type="...">`` reply echoing the frame's ``<IPOC>`` before its next cycle. This
driver binds that address; the frames are answered by :mod:`.loop`, which runs in a process of
its own (at real-time priority where the PC allows it), so the procedure, the solver and the
report in this process never delay a reply. This module is the :class:`Robot` side: it plans
moves (:mod:`.planner`), hands their samples to the loop through shared memory, and reads the
newest frame and the cycle statistics from there.

**Corrections.** The RSI context applies the correction as ``#ABSOLUTE``: every reply carries
the total offset from the pose at RSI start (the first frame with RIst and AIPos). Cartesian
mode sends ``RKorr`` (POSCORR, ``RefCorrSys`` = Base): commanded pose = ``(R_corr · R_start,
t_start + d)`` with ``R_corr = Rz(A)·Ry(B)·Rx(C)``, rotation about the base axes through the
flange point. Joint mode sends ``AKorr`` (AXISCORR): commanded axes = start axes + correction.
Moves follow a jerk-limited profile at the controller's cycle (from the IPOC step); targets
whose correction would leave the configured correction limits are refused before anything
changes. While idle the loop keeps sending the last correction (the RECEIVE elements must be
``HOLDON="1"``). A late or missed cycle re-plans the rest of the move from the sample the
controller holds (:mod:`.loop`). :meth:`close` stops any motion within the limits and sends
``<Stop>1</Stop>`` (an RSI ``Stop`` object in ExitMoveCorr mode ends ``RSI_MOVECORR``).

**Errors.** A fault of the loop (no frame for ``receive_timeout_s``, too many malformed frames
in a row, ``max_late_cycles``) is raised by the next public call; the loop brings the arm to rest
within the limits and then sends Stop, and the error ends with one of the stop outcomes
(:mod:`robcal.drivers.stop_outcome`, docs/robots.md): "stopped, confirmed" when Stop left and
the controller's frames then ended (RSI_MOVECORR over: the only read-back RSI has), "stop sent,
not confirmed" when Stop left and frames kept coming, "could not send the stop" when the frames
had stopped first (a reply is the only way to send anything: the controller's own stop or fault,
a lost link; the KRC's late-packet Timeout stops RSI on its own, which this PC cannot see). A
move timeout stops the move within the limits (no Stop: the session goes on) and is confirmed
when the controller has applied the stop's last sample. After a fault the driver stays faulted
(moves refused, reads allowed) until it is closed and connected again.

**Readings.** ``RIst`` is the flange pose in the base frame when the KRL program runs with
``$TOOL = $NULLFRAME`` (and ``$BASE = $NULLFRAME`` for the robot root frame), which is the setup
this driver documents (docs/kuka-rsi.md); ``AIPos`` are the axis angles. Both are actual values.

KUKA mm / degrees / A-B-C are converted only in this package (:mod:`.planner` for corrections).
"""

from __future__ import annotations

import itertools
import logging
import math
import socket
import subprocess
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.joint_path import JointMove
from robcal.drivers.kuka_rsi import planner
from robcal.drivers.kuka_rsi.codec import RobFrame, parse_rob
from robcal.drivers.kuka_rsi.holds import HoldLimits, hold_limits
from robcal.drivers.kuka_rsi.loop import (
    C_CYCLE_NS,
    C_CYCLES,
    C_DELAY,
    C_GC_MAX_NS,
    C_HELD,
    C_IPOC_STEP,
    C_LAT_MAX_NS,
    C_LATE,
    C_MALFORMED,
    C_MISSED,
    C_MLOCK,
    C_RT,
    C_SLOW,
    C_STALE,
    C_STRANGERS,
    PLAN_ROWS,
    LoopConfig,
    Shared,
    start_process,
)
from robcal.drivers.kuka_rsi.options import KukaRsiOptions
from robcal.drivers.kuka_rsi.planner import PathLimits
from robcal.drivers.kuka_rsi.stats import LAT_RING, RsiStats, latency_percentiles, ring_in_order
from robcal.drivers.kuka_rsi.trajectory import sample_times
from robcal.drivers.options import options_from_table
from robcal.drivers.robot import (
    Capabilities,
    CorrectionRange,
    JointSample,
    PoseSample,
    Robot,
    RobotStatus,
    SafetyEnvelope,
)
from robcal.drivers.stop_outcome import STOP_CONFIRMED, STOP_NOT_SENT, STOP_SENT, with_stop_outcome
from robcal.errors import (
    ConnectionLostError,
    DeviceTimeoutError,
    ProtocolError,
    RobotFaultError,
    SafetyError,
)
from robcal.geometry import Pose, log_so3
from robcal.net import parse_hostport

log = logging.getLogger(__name__)

#: joint moves keep this fraction of the held-cycle speed (as PathLimiter keeps its MARGIN)
HOLD_MARGIN = 0.9
#: how long the loop process may take to start (Python, numpy, ruckig) before connect gives up;
#: connect_timeout_s (the controller's first frame) counts from then
LOOP_START_TIMEOUT_S = 60.0

_ERRORS = {"protocol": ProtocolError, "fault": RobotFaultError, "lost": ConnectionLostError}


class _Move:
    __slots__ = ("done", "id", "interrupted", "rejected", "target")

    def __init__(self, plan_id: int, target: Any) -> None:
        self.id = plan_id
        self.target = target
        self.done = threading.Event()
        self.interrupted = False
        self.rejected = False


class KukaRsiRobot(Robot):
    """The ``kuka-rsi`` back-end. See the module docstring for the model.

    Typical use::

        robot = KukaRsiRobot(KukaRsiOptions(host="192.168.1.10", port=49152))
        with robot:                      # waits for the controller's first frames
            robot.move_linear(target, speed_mm_s=50)
            sample = robot.wait_settled()
    """

    name = "kuka-rsi"

    def __init__(self, options: KukaRsiOptions | None = None, *,
                 envelope: SafetyEnvelope | None = None) -> None:
        super().__init__(envelope)
        self.options = options or KukaRsiOptions()
        o = self.options
        cart = o.correction == "cartesian"
        self.capabilities = Capabilities(
            cartesian_moves=cart, joint_moves=not cart, streaming=True,
            native_rotation="kuka_abc_deg",
            pose_resolution_mm=1e-4, angle_resolution_rad=math.radians(1e-4),
            joint_resolution_rad=math.radians(1e-4),
            measured_pose=True, measured_joints=True, n_joints=6, max_state_rate_hz=250.0,
            correction_range=CorrectionRange(
                max_translation_mm=min(o.corr_mon_mm or math.inf, math.sqrt(3.0) * o.corr_limit_mm),
                max_axis_mm=o.corr_limit_mm,
                max_rotation_rad=math.radians(min(o.corr_mon_deg or o.corr_limit_deg, o.corr_limit_deg)),
                source="kuka-rsi corr_limit_mm/corr_limit_deg (POSCORR)"
                       + (", corr_mon_mm/corr_mon_deg (POSCORRMON)" if o.corr_mon_mm or o.corr_mon_deg
                          else ""))
            if cart else None,
            joint_path_moves=cart,
        )
        self.joint_path_accel_rad_s2 = math.radians(o.joint_accel_deg_s2)
        self.joint_path_jerk_rad_s3 = math.radians(o.joint_jerk_deg_s3)
        self._elements = (("Stop",) if o.stop_element else ()) + (("RKorr",) if cart else ("AKorr",))
        self._sock: socket.socket | None = None
        self._proc: Any = None
        self._ids = itertools.count(1)
        self._reset_session()

    # ---- construction from a config table ---------------------------------------------------
    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot]") -> KukaRsiRobot:
        """Build from a config table; unknown keys, wrong types and bad values are a ConfigError
        naming ``where`` and the key. ``listen = "HOST:PORT"`` is accepted for host + port."""
        table = {k: v for k, v in dict(options).items() if k not in ("driver", "name")}
        if "listen" in table:
            table["host"], table["port"] = parse_hostport(
                table.pop("listen"), what=f"{where}: option 'listen'", default_host="0.0.0.0")
        opts = options_from_table(KukaRsiOptions, table, where=where, driver="kuka-rsi",
                                  types={"cycle_ms": (int, float), "cpu": (int,),
                                         "max_late_cycles": (int,), "controller": (str,)},
                                  extra_known=("listen",))
        return cls(opts, envelope=envelope)

    # ---- session state ------------------------------------------------------------------------
    def _reset_session(self) -> None:
        self._error: BaseException | None = None
        self._error_reported = False
        self._session_over = False  # the controller stopped sending (after Stop or a fault)
        self._finish_requested = False
        self._stop_sent = False  # the loop sent <Stop>1</Stop> (event "stop_sent")
        self._shared: Shared | None = None
        self._cmd: Any = None
        self._evt: Any = None
        self._evt_thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._started = threading.Event()
        self._over = threading.Event()
        self._start_frame: RobFrame | None = None
        self._start_pose: Pose | None = None
        self._start_axes_deg: NDArray[np.float64] | None = None
        self._hold_state = np.zeros(6)
        self._current: _Move | None = None
        self._peer: tuple[str, int] | None = None
        self._realtime = (False, False)
        self._frame_cache: tuple[int, RobFrame, float] | None = None

    # ---- lifecycle ----------------------------------------------------------------------------
    def bind(self) -> tuple[str, int]:
        """Bind the UDP socket (idempotent) and return the bound (host, port), so a caller can
        tell a controller (or mock) where to send before :meth:`connect` waits for frames."""
        if self._sock is None:
            o = self.options
            family = socket.AF_INET6 if ":" in o.host else socket.AF_INET
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                # room for a burst of strangers without the kernel dropping controller frames
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
                sock.bind((o.host, o.port))
            except OSError as exc:
                sock.close()
                raise ConnectionLostError(f"kuka-rsi: cannot bind UDP {o.host}:{o.port}: {exc}") from exc
            self._sock = sock
        addr = self._sock.getsockname()
        return addr[0], addr[1]

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port); binds if needed."""
        return self.bind()

    def _loop_config(self) -> LoopConfig:
        o = self.options
        host, port = o.controller_address
        if o.correction == "cartesian":
            acc = (o.accel_mm_s2,) * 3 + (o.angular_accel_deg_s2,) * 3
            jerk = (max(o.jerk_mm_s3, o.accel_mm_s2),) * 3 + (o.angular_jerk_deg_s3,) * 3
        else:
            acc = (o.joint_accel_deg_s2,) * 6
            jerk = (o.joint_jerk_deg_s3,) * 6
        return LoopConfig(
            correction=o.correction, sen_type=o.sen_type, elements=self._elements,
            reply_decimals=o.reply_decimals, rkorr_tag=o.rkorr_tag, akorr_tag=o.akorr_tag,
            stop_element=o.stop_element, cycle_ms=o.cycle_ms, receive_timeout_s=o.receive_timeout_s,
            max_late_cycles=o.max_late_cycles, max_malformed_frames=o.max_malformed_frames,
            controller_host=host, controller_port=port, stop_accel=acc, stop_jerk=jerk,
            rt_priority=o.rt_priority, cpu=o.cpu, lock_memory=o.lock_memory)

    def _connect_internal(self) -> dict[str, str]:
        self._reset_session()
        host, port = self.bind()
        assert self._sock is not None
        self._proc, self._cmd, self._evt, self._shared = start_process(self._sock, self._loop_config())
        log.info("kuka-rsi: waiting for the controller's frames on UDP %s:%d", host, port)
        self._evt_thread = threading.Thread(target=self._events, name=f"kuka-rsi-events-{port}",
                                            daemon=True)
        self._evt_thread.start()
        try:
            self._await_start()
        except BaseException:
            self._shutdown_loop()
            raise
        self._note_cycle()
        assert self._start_frame is not None
        x, y, z, a, b, c = self._start_frame.cart["RIst"]
        return {
            "driver": "kuka-rsi",
            "listen": f"{host}:{port}",
            "peer": f"{self._peer[0]}:{self._peer[1]}" if self._peer else "",
            "rob_type": self._start_frame.rob_type,
            "sen_type": self.options.sen_type,
            "correction": self.options.correction,
            "cycle_ms": f"{self._cycle_s() * 1000:g}",
            "ipoc_step": str(int(self._shared.counters[C_IPOC_STEP])),
            "start_pose_kuka": f"{x:.4f},{y:.4f},{z:.4f},{a:.4f},{b:.4f},{c:.4f}",
        }

    def _cycle_s(self) -> float:
        sh = self._shared
        ns = int(sh.counters[C_CYCLE_NS]) if sh is not None else 0
        return ns / 1e9 if ns else (self.options.cycle_ms or 4.0) / 1000.0

    def _await_start(self) -> None:
        o = self.options
        # connect_timeout_s is for the controller's frames: it counts from the loop process being
        # up (its Python start and imports take seconds on a loaded PC), which has its own bound
        t0 = time.monotonic()
        deadline: float | None = None
        host, port = self.bind()
        sh = self._shared
        assert sh is not None
        while not (self._started.is_set() and sh.counters[C_CYCLE_NS] > 0):
            self._raise_loop_error()
            if self._over.is_set():
                self._raise_loop_error()
                raise ConnectionLostError("kuka-rsi: the RSI loop process ended during connect")
            now = time.monotonic()
            if deadline is None:
                if self._ready.is_set():
                    deadline = now + o.connect_timeout_s
                elif now - t0 > max(LOOP_START_TIMEOUT_S, o.connect_timeout_s):
                    raise DeviceTimeoutError(f"kuka-rsi: the RSI loop process did not start within "
                                             f"{now - t0:.0f} s (a PC too busy to start a process?)")
            elif now > deadline:
                what = ("no RSI frame" if sh.read_frame() is None
                        else "no RSI frame with RIst and AIPos, or no IPOC step")
                raise DeviceTimeoutError(
                    f"kuka-rsi: {what} on UDP {host}:{port} within {o.connect_timeout_s:g} s "
                    "(is RSI_ON running, and do IP_NUMBER/PORT in the ethernet XML point here?)")
            self._started.wait(0.005)

    def _send(self, *msg: Any) -> bool:
        try:
            if self._cmd is not None:
                self._cmd.send(msg)
                return True
        except (OSError, ValueError):
            pass
        return False

    def _close_internal(self) -> None:
        try:
            if self._proc is not None and self._proc.poll() is None and not self._over.is_set():
                # stop within the limits, then <Stop>1</Stop> until the controller stops sending
                self._finish_requested = True
                if self._send("finish"):
                    self._over.wait(5.0 + self.options.receive_timeout_s)
        finally:
            self._shutdown_loop()

    def _shutdown_loop(self) -> None:
        proc = self._proc
        if proc is not None:
            self._send("quit")
            try:
                proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            self._proc = None
        if self._cmd is not None:
            try:
                self._cmd.close()
            except OSError:
                pass
        self._cmd = None
        # the event listener ends on the pipe's EOF (the process has gone); close after it
        if self._evt_thread is not None:
            self._evt_thread.join(timeout=2.0)
            self._evt_thread = None
        if self._evt is not None:
            try:
                self._evt.close()
            except OSError:
                pass
        self._evt = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # ---- events from the loop process ------------------------------------------------------
    def _events(self) -> None:
        evt = self._evt
        while True:
            try:
                msg = evt.recv()
            except (EOFError, OSError, ValueError, TypeError):
                break
            try:
                self._on_event(msg)
            except Exception:  # a bad event must not kill the listener
                log.exception("kuka-rsi: event %r", msg[:1])
        if not self._over.is_set() and self._open and self._error is None:
            self._error = ConnectionLostError("kuka-rsi: the RSI loop process ended unexpectedly")
        self._session_over = True
        self._over.set()
        cur = self._current
        if cur is not None:
            cur.interrupted = True
            cur.done.set()

    def _on_event(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "log":
            log.log(logging.getLevelName(msg[1].upper()), "%s", msg[2])
        elif kind == "ready":
            self._realtime = (bool(msg[1]), bool(msg[2]))
            self._ready.set()
        elif kind == "peer":
            self._peer = (msg[1], int(msg[2]))
            log.info("kuka-rsi: session locked to the controller %s:%s", msg[1], msg[2])
        elif kind == "start":
            frame = parse_rob(msg[1])
            self._start_frame = frame
            self._start_pose = Pose.from_kuka(*frame.cart["RIst"])
            self._start_axes_deg = np.array(frame.axes["AIPos"][:6], dtype=np.float64)
            self._started.set()
        elif kind == "error":
            if self._error is None:
                err = _ERRORS.get(msg[1], RobotFaultError)(msg[2])
                self._error = err
                log.error("%s", msg[2])
        elif kind == "interrupted":
            cur = self._current
            if cur is not None and cur.id == msg[1]:
                cur.interrupted = True
        elif kind == "rest":
            self._hold_state = self._state_of_row(np.asarray(msg[2], dtype=np.float64))
            cur = self._current
            if cur is not None:
                self._current = None
                cur.done.set()
        elif kind == "rejected":
            cur = self._current
            if cur is not None and cur.id == msg[1]:
                self._current = None
                cur.rejected = True
                cur.done.set()
        elif kind == "stop_sent":
            self._stop_sent = True
        elif kind == "over":
            self._session_over = True
            self._over.set()

    def _state_of_row(self, row: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.options.correction == "cartesian":
            return planner.state_of_kuka_row(row)
        return np.radians(row)

    # ---- errors from the loop ------------------------------------------------------------
    def _raise_loop_error(self) -> None:
        err = self._error
        if err is None:
            return
        if not self._error_reported:
            self._error_reported = True
            with_stop_outcome(err, self._outcome_after_fault())
            raise err
        # already reported once: reads go on, motion is refused (see _check_can_move)

    def _outcome_after_fault(self) -> str:
        """After a loop fault: wait (bounded) for the loop's stop within the limits, its Stop and
        the end of the controller's frames; which of the stop outcomes holds."""
        proc = self._proc
        if not self._over.is_set() and proc is not None and proc.poll() is None:
            self._over.wait(5.0 + self.options.receive_timeout_s)
        if not self._stop_sent:
            return STOP_NOT_SENT  # the frames had ended: no reply left to carry it
        return STOP_CONFIRMED if self._over.is_set() else STOP_SENT

    def _check_can_move(self) -> None:
        self._raise_loop_error()
        if self._error is not None:
            raise RobotFaultError(f"kuka-rsi: driver faulted earlier ({self._error}); close and "
                                  "connect again", device=self.name) from self._error
        if self._session_over or self._finish_requested:
            raise RobotFaultError("kuka-rsi: the RSI session has ended (Stop sent)", device=self.name)

    # ---- reads ------------------------------------------------------------------------------
    def _latest(self) -> tuple[RobFrame, float]:
        self._raise_loop_error()
        sh = self._shared
        got = sh.read_frame() if sh is not None else None
        if got is None:
            raise ConnectionLostError("kuka-rsi: no RSI frame received yet")
        data, ipoc, t_ns = got
        cache = self._frame_cache
        if cache is not None and cache[0] == ipoc:
            return cache[1], cache[2]
        frame = parse_rob(data)
        self._frame_cache = (ipoc, frame, t_ns / 1e9)
        return frame, t_ns / 1e9

    def _robot_time(self, f: RobFrame) -> float | None:
        sh = self._shared
        step = int(sh.counters[C_IPOC_STEP]) if sh is not None else 0
        return f.ipoc / 1000.0 if step != 1 else None

    def _read_pose_internal(self) -> PoseSample:
        f, t = self._latest()
        if "RIst" not in f.cart:
            raise ProtocolError("kuka-rsi: the controller sends no <RIst> (add DEF_RIst to SEND)",
                                raw=f.raw)
        return PoseSample(Pose.from_kuka(*f.cart["RIst"]), t_monotonic_s=t,
                          t_robot_s=self._robot_time(f), measured=True)

    def _read_joints_internal(self) -> JointSample:
        f, t = self._latest()
        if "AIPos" not in f.axes:
            raise ProtocolError("kuka-rsi: the controller sends no <AIPos> (add DEF_AIPos to SEND)",
                                raw=f.raw)
        return JointSample(np.radians(np.array(f.axes["AIPos"][:6], dtype=np.float64)),
                           t_monotonic_s=t, t_robot_s=self._robot_time(f), measured=True)

    def _status_internal(self) -> RobotStatus:
        err = self._error
        if err is not None and not self._error_reported:
            self._raise_loop_error()
        alive = self._proc is not None and self._proc.poll() is None and not self._session_over
        return RobotStatus(
            enabled=alive and err is None,
            moving=self._current is not None,
            error=err is not None,
            error_code=getattr(err, "code", None),
            error_text=str(err) if err is not None else "",
            mode=f"RSI {self.options.correction}" + (" (stopped)" if self._session_over else ""),
        )

    # ---- statistics ---------------------------------------------------------------------
    def link_stats(self) -> dict[str, Any]:
        """The Robot interface's link statistics: :meth:`stats` as a dict."""
        return self.stats().as_dict()

    def stats(self) -> RsiStats:
        """Cycle statistics (see :class:`RsiStats`). Safe to call at any time."""
        sh = self._shared
        if sh is None:
            return RsiStats(0, 0, 0, 0, 0, None, latency_percentiles(np.zeros(0, np.int64), 0), 0.0,
                            None)
        c = sh.counters.copy()
        n = min(int(c[C_CYCLES]), LAT_RING)
        pct = latency_percentiles(sh.lat[:n].copy(), int(c[C_LAT_MAX_NS]))
        cyc = int(c[C_CYCLE_NS])
        return RsiStats(cycles=int(c[C_CYCLES]), late_cycles=int(c[C_LATE]),
                        missed_cycles=int(c[C_MISSED]), stale_frames=int(c[C_STALE]),
                        slow_replies=int(c[C_SLOW]), cycle_ms=cyc / 1e6 if cyc else None,
                        latency_ms=pct, max_gc_ms=int(c[C_GC_MAX_NS]) / 1e6,
                        delay_d=None if c[C_DELAY] < 0 else int(c[C_DELAY]),
                        strangers=int(c[C_STRANGERS]), malformed_frames=int(c[C_MALFORMED]),
                        held_cycles=int(c[C_HELD]), rt_priority=int(c[C_RT]),
                        memory_locked=bool(c[C_MLOCK]))

    def latencies_ms(self) -> NDArray[np.float64]:
        """The reply latencies (ms) of the last cycles (up to 2**18), oldest first."""
        sh = self._shared
        if sh is None:
            return np.zeros(0)
        return ring_in_order(sh.lat.copy(), int(sh.counters[C_CYCLES])) / 1e6

    @property
    def start_pose(self) -> Pose:
        """``base_from_flange`` at RSI start: what absolute Cartesian corrections refer to."""
        self._require_open()
        assert self._start_pose is not None
        return self._start_pose

    @property
    def start_joints_rad(self) -> NDArray[np.float64]:
        """Axis angles at RSI start: what absolute axis corrections refer to."""
        self._require_open()
        assert self._start_axes_deg is not None
        return np.radians(self._start_axes_deg)

    def correction(self) -> tuple[float, ...]:
        """The correction currently held (KUKA units: X Y Z mm, A B C deg, or A1..A6 deg)."""
        kw = planner.korr_kwargs(self._hold_state, self.options.correction)
        return next(iter(kw.values()))

    # ---- moves ------------------------------------------------------------------------------
    def hold_limits(self) -> HoldLimits:
        """The joint speed and acceleration every plan keeps to, so that ``held_cycles``
        consecutive held cycles stay within the drives' tolerance (:mod:`.holds`): at the
        controller's cycle once connected, before that (the pre-flight's plan) at ``cycle_ms`` or
        the 12 ms of #IPO. Not the tightest bound for every k (8 held cycles of 4 ms allow less
        than of 12 ms): a controller running another cycle than planned is named at connect
        (:meth:`_note_cycle`)."""
        o = self.options
        cycle = self._cycle_s() if self._shared is not None else self._planned_cycle_s()
        return hold_limits(cycle, o.held_cycles, o.drive_tolerance_deg, o.drive_brake_deg_s2)

    def _planned_cycle_s(self) -> float:
        return (self.options.cycle_ms or 12.0) / 1000.0

    def _note_cycle(self) -> None:
        """Connected: when the controller's cycle gives other held-cycle limits than the cycle the
        pre-flight planned with, say so (the driver keeps to the controller's; the pre-flight's
        joint-path times and tour were planned at the other speed)."""
        o = self.options
        if not o.held_cycles:
            return
        planned = hold_limits(self._planned_cycle_s(), o.held_cycles, o.drive_tolerance_deg,
                              o.drive_brake_deg_s2)
        now = self.hold_limits()
        if now == planned:
            return
        ms = self._cycle_s() * 1000.0
        log.warning("kuka-rsi: the controller runs %g ms cycles; the pre-flight planned at %g ms "
                    "(held-cycle joint speed %.1f°/s), the moves keep to %.1f°/s at %g ms; set "
                    "cycle_ms = %g in [robot.options] so that the pre-flight plans what runs", ms,
                    self._planned_cycle_s() * 1000.0, HOLD_MARGIN * math.degrees(planned.joint_speed_rad_s),
                    HOLD_MARGIN * math.degrees(now.joint_speed_rad_s), ms, ms)

    def joint_path_dynamics(self) -> tuple[float, float, float | None]:
        """A joint path keeps to :meth:`hold_limits` too: its acceleration at most the held-cycle
        limit, every joint's speed at most ``HOLD_MARGIN`` of it."""
        acc, jerk, _ = super().joint_path_dynamics()
        if self.options.held_cycles == 0:
            return acc, jerk, None
        h = self.hold_limits()
        return min(acc, h.joint_accel_rad_s2), jerk, HOLD_MARGIN * h.joint_speed_rad_s

    @property
    def path_limit(self) -> Any:
        """The joint-speed limiter of straight-line moves (set by the session), capped by
        :meth:`hold_limits`: every Cartesian plan keeps its joints within both."""
        base = self.__dict__.get("_path_limit_base")
        if base is None or self.options.held_cycles == 0:
            return base
        h = self.hold_limits()
        key = (id(base), h.joint_speed_rad_s, h.joint_accel_rad_s2)
        cached = self.__dict__.get("_path_limit_capped")
        if cached is None or cached[0] != key:
            cached = (key, base.capped(h.joint_speed_rad_s, h.joint_accel_rad_s2, why=h.reason))
            self.__dict__["_path_limit_capped"] = cached
        return cached[1]

    @path_limit.setter
    def path_limit(self, value: Any) -> None:
        self.__dict__["_path_limit_base"] = value
        self.__dict__["_path_limit_capped"] = None

    def linear_limits(self, speed_mm_s: float, accel_mm_s2: float | None = None) -> PathLimits:
        """The limits a linear move at ``speed_mm_s`` is timed with ([linear mm, angular rad]
        per second): the move's speed and acceleration, the configured jerk and angular limits."""
        o = self.options
        ang_speed = min(math.radians(o.angular_speed_deg_s), self.envelope.max_angular_speed_rad_s)
        acc = accel_mm_s2 or o.accel_mm_s2
        return PathLimits(speed=(speed_mm_s, ang_speed),
                          accel=(acc, math.radians(o.angular_accel_deg_s2)),
                          jerk=(max(o.jerk_mm_s3, acc), math.radians(o.angular_jerk_deg_s3)))

    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        self._check_can_move()
        o = self.options
        s1 = planner.cartesian_state(self.start_pose, target)
        planner.check_cart_limits(s1, o.corr_limit_mm, o.corr_limit_deg)
        rng = self.capabilities.correction_range
        if rng is not None and (why := rng.excess(self.start_pose, target)):
            raise SafetyError(f"kuka-rsi: the target {why}")  # POSCORRMON would stop RSI on the way
        states = planner.linear_states(self.start_pose, self._hold_state.copy(), target,
                                       self.linear_limits(speed_mm_s, accel_mm_s2), self._cycle_s())
        for st in states[:: max(1, states.shape[0] // 50)]:
            # the path stays inside (straight line, convex limits)
            planner.check_cart_limits(st, o.corr_limit_mm, o.corr_limit_deg)
        self._run_plan(states, target, timeout_s)

    def _move_joints_internal(self, q_rad: NDArray[np.float64], speed_rad_s: float,
                              accel_rad_s2: float | None, timeout_s: float) -> None:
        self._check_can_move()
        o = self.options
        if q_rad.size != 6:
            raise SafetyError(f"kuka-rsi: expected 6 joint values, got {q_rad.size}")
        s1 = q_rad - self.start_joints_rad
        planner.check_axis_limits(s1, o.axis_corr_limit_deg)
        acc = accel_rad_s2 or math.radians(o.joint_accel_deg_s2)
        if o.held_cycles:  # held cycles stay within the drives' tolerance (.holds)
            h = self.hold_limits()
            if speed_rad_s > HOLD_MARGIN * h.joint_speed_rad_s or acc > h.joint_accel_rad_s2:
                log.info("kuka-rsi: joint move at %.3g rad/s, %.3g rad/s² lowered: %s", speed_rad_s, acc,
                         h.reason)
            speed_rad_s = min(speed_rad_s, HOLD_MARGIN * h.joint_speed_rad_s)
            acc = min(acc, h.joint_accel_rad_s2)
        limits = PathLimits(speed=(speed_rad_s,) * 6, accel=(acc,) * 6,
                            jerk=(max(math.radians(o.joint_jerk_deg_s3), acc),) * 6)
        states = planner.joint_states(self._hold_state.copy(), s1, limits, self._cycle_s())
        self._run_plan(states, q_rad.copy(), timeout_s)

    def _move_joint_path_internal(self, move: JointMove, target: Pose, timeout_s: float) -> None:
        """A joint path in Cartesian mode: every cycle's correction is the nominal forward
        kinematics of the path's joints (the controller's inverse kinematics turns it back into
        those joints); the small gap between the correction held and the path's start (within
        the arrival tolerance) is blended out along the move, the last state is the target's."""
        self._check_can_move()
        o = self.options
        kin = self.path_limit.kin
        planner.check_cart_limits(planner.cartesian_state(self.start_pose, target), o.corr_limit_mm,
                                  o.corr_limit_deg)
        t = sample_times(move.duration_s, self._cycle_s())
        s = move.s_at(t)
        qs = move.q_start[None, :] + s[:, None] * (move.q_end - move.q_start)[None, :]
        start = self.start_pose
        ms = kin.fk_matrices(qs)
        states = np.empty((ms.shape[0], 6))
        states[:, :3] = ms[:, :3, 3] - start.translation_mm
        states[:, 3:] = log_so3(ms[:, :3, :3] @ start.rotation.T)
        gap = self._hold_state - planner.cartesian_state(start, kin.fk(move.q_start))
        states += (1.0 - s)[:, None] * gap[None, :]
        states[-1] = planner.cartesian_state(self.start_pose, target)
        for st in states[:: max(1, states.shape[0] // 50)]:
            planner.check_cart_limits(st, o.corr_limit_mm, o.corr_limit_deg)
        self._run_plan(states, target, timeout_s)

    def _run_plan(self, states: NDArray[np.float64], target: Any, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        rows = planner.to_kuka_rows(states, self.options.correction)
        if rows.shape[0] > PLAN_ROWS:
            raise SafetyError(f"kuka-rsi: the move needs {rows.shape[0]} cycles, more than one plan "
                              f"holds ({PLAN_ROWS}); split it or move faster")
        if self._current is not None:
            raise RobotFaultError("kuka-rsi: a move is already running", device=self.name)
        sh = self._shared
        assert sh is not None
        sh.plan[: rows.shape[0]] = rows
        move = _Move(next(self._ids), target)
        self._current = move
        if not self._send("plan", move.id, rows.shape[0], "move"):
            self._current = None
            self._check_can_move()
            raise RobotFaultError("kuka-rsi: the RSI loop is not running", device=self.name)
        while not move.done.wait(0.01):
            self._raise_loop_error()
            if time.monotonic() > deadline:
                outcome = self._stop_move(move)
                self._raise_loop_error()
                raise with_stop_outcome(DeviceTimeoutError(
                    f"kuka-rsi: move not finished within {timeout_s:g} s"), outcome)
        self._raise_loop_error()
        if move.rejected:
            self._check_can_move()
            raise RobotFaultError("kuka-rsi: the RSI loop refused the move", device=self.name)
        if move.interrupted:
            self._check_can_move()
            raise RobotFaultError("kuka-rsi: move stopped before reaching its target",
                                  device=self.name)
        self._wait_arrival(target, deadline)

    def _wait_arrival(self, target: Any, deadline: float) -> None:
        o = self.options

        def check() -> bool:
            self._check_can_move()
            return False

        def fail(gap: str, _no_start: bool) -> BaseException:
            # the plan is complete: the controller applied its last sample and holds it
            return with_stop_outcome(DeviceTimeoutError(
                f"kuka-rsi: the correction was applied but the robot reports {gap} (limits "
                "clamped by the RSI context?)"), STOP_CONFIRMED)

        self._wait_arrived(target, tol_mm=o.arrive_tol_mm, tol_deg=o.arrive_tol_deg, deadline=deadline,
                           poll=check, fail=fail)

    def _stop_internal(self) -> None:
        """Stop the running move within the limits along its path; the correction then holds."""
        if self._proc is None or self._session_over:
            return
        cur = self._current
        if cur is None:
            return
        self._stop_move(cur)

    def _stop_move(self, cur: _Move) -> str:
        """Stop ``cur`` within the limits along its path: confirmed when the loop reports the
        controller applied the stop's last sample (``rest``), sent when the request reached the
        loop but no rest came within 5 s or the session ended, not sent when the loop is gone."""
        if self._proc is None or self._session_over or not self._send("stop"):
            return STOP_NOT_SENT
        cur.done.wait(5.0)
        return STOP_CONFIRMED if cur.done.is_set() and not self._session_over else STOP_SENT
