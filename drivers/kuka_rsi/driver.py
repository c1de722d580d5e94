"""KUKA RSI driver: the PC side of the RSI UDP exchange, moving the arm by absolute corrections.

The robot controller (KRC) is the UDP client: every cycle (4 ms with ``#IPO_FAST``, 12 ms with
``#IPO``) it sends a ``<Rob Type="KUKA">`` frame to the address in its ethernet config XML and
expects a ``<Sen Type="...">`` reply echoing the frame's ``<IPOC>`` before its next cycle. This
driver binds that address and answers every frame from a dedicated real-time thread:

- the newest datagram is answered, stale ones in the socket buffer are drained and counted;
- the IPOC is found by a bytes search and the reply is a preformatted body plus the IPOC digits
  (the bodies of a whole move are formatted before the move starts);
- the full frame is parsed with defusedxml *after* the reply is sent (no DTD, no entities);
- garbage collection is kept off the cycle: ``gc.freeze()`` + ``gc.disable()`` while connected,
  a young-generation collection right after a reply every 64 cycles, never a full one; the
  interpreter's thread switch interval is lowered (0.5 ms) so another thread cannot hold the
  GIL for a whole cycle; SCHED_FIFO and a CPU mask when ``rt_priority`` / ``cpu`` are set;
- an exception in the loop is stored and raised on the next public call, then the driver stays
  faulted (moves refused, reads allowed) until it is closed and connected again.

**Corrections.** The RSI context applies the correction as ``#ABSOLUTE``: every reply carries
the total offset from the pose at RSI start (the first frame the driver sees). Cartesian mode
sends ``RKorr`` (POSCORR, ``RefCorrSys`` = Base): commanded pose = ``(R_corr · R_start,
t_start + d)`` with ``R_corr = Rz(A)·Ry(B)·Rx(C)``, rotation about the base axes through the
flange point. Joint mode sends ``AKorr`` (AXISCORR): commanded axes = start axes + correction.
Moves follow a jerk-limited double-S profile at the controller's cycle (from the IPOC step), so
no reply differs from the previous one by more than the speed limit allows; targets whose
correction would leave the configured correction limits are refused before anything changes.
While idle the driver keeps sending the last correction (and the RECEIVE elements should be
``HOLDON="1"``, so a late reply also holds it; with ``HOLDON="0"`` one lost packet resets an
absolute correction to 0, a jump back to the start pose). :meth:`close` ramps any motion down
and sends ``<Stop>1</Stop>`` (an RSI ``Stop`` object in ExitMoveCorr mode ends ``RSI_MOVECORR``).

**Readings.** ``RIst`` is the flange pose in the base frame when the KRL program runs with
``$TOOL = $NULLFRAME`` (and ``$BASE = $NULLFRAME`` for the robot root frame), which is the setup
this driver documents (docs/kuka-rsi.md); ``AIPos`` are the axis angles. Both are actual values.

KUKA mm / degrees / A-B-C are converted only in this package (:mod:`.planner` for corrections).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import select
import socket
import threading
import time
from array import array
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.kuka_rsi import planner
from robcal.drivers.kuka_rsi.codec import (
    ReplyTemplate,
    RobFrame,
    extract_ipoc,
    looks_like_rob,
    parse_rob,
)
from robcal.drivers.kuka_rsi.options import KukaRsiOptions, parse_hostport
from robcal.drivers.kuka_rsi.planner import PathLimits, Plan
from robcal.drivers.kuka_rsi.realtime import SO_TIMESTAMPNS, kernel_stamp_ns, realtime_enter, realtime_exit
from robcal.drivers.kuka_rsi.stats import LAT_RING, RsiStats, latency_percentiles, ring_in_order
from robcal.drivers.options import options_from_table
from robcal.drivers.robot import (
    Capabilities,
    JointSample,
    PoseSample,
    Robot,
    RobotStatus,
    SafetyEnvelope,
)
from robcal.errors import (
    ConnectionLostError,
    DeviceTimeoutError,
    ProtocolError,
    RobcalError,
    RobotFaultError,
    SafetyError,
)
from robcal.geometry import Pose, rotation_angle_rad

log = logging.getLogger(__name__)

_GC_EVERY = 64  # cycles between young-generation collections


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
        )
        elements = (("Stop",) if o.stop_element else ()) + (("RKorr",) if cart else ("AKorr",))
        self._template = ReplyTemplate(o.sen_type, elements, decimals=o.reply_decimals,
                                       rkorr_tag=o.rkorr_tag, akorr_tag=o.akorr_tag)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._reset_session()

    # ---- construction from a config table ---------------------------------------------------
    @classmethod
    def from_options(cls, options: dict[str, Any], *, envelope: SafetyEnvelope | None = None,
                     where: str = "[robot]") -> KukaRsiRobot:
        """Build from a config table; unknown keys, wrong types and bad values are a ConfigError
        naming ``where`` and the key. ``listen = "HOST:PORT"`` is accepted for host + port."""
        table = {k: v for k, v in dict(options).items() if k not in ("driver", "name")}
        if "listen" in table:
            table["host"], table["port"] = parse_hostport(table.pop("listen"), f"{where} listen")
        opts = options_from_table(KukaRsiOptions, table, where=where, driver="kuka-rsi",
                                  types={"cycle_ms": (int, float), "cpu": (int,),
                                         "max_late_cycles": (int,)},
                                  extra_known=("listen",))
        return cls(opts, envelope=envelope)

    # ---- session state ------------------------------------------------------------------------
    def _reset_session(self) -> None:
        z = np.zeros(6)
        self._error: BaseException | None = None
        self._error_reported = False
        self._session_over = False  # the controller stopped sending (after Stop or a fault)
        self._stop_requested = False
        self._finish_requested = False
        self._running = False
        self._frame: RobFrame | None = None
        self._frame_t = 0.0
        self._first_frame = threading.Event()
        self._start_frame: RobFrame | None = None
        self._start_pose: Pose | None = None
        self._start_axes_deg: NDArray[np.float64] | None = None
        self._ipoc_steps: list[int] = []
        self._ipoc_step = 0
        self._cycle_s: float | None = None
        self._plan: Plan | None = None
        self._pending: Plan | None = None
        self._hold_state = z.copy()
        self._hold_body = self._template.body()
        self._hold_stop_body = self._template.body(stop=True)
        self._peer: tuple[str, int] | None = None
        # statistics (written by the loop only)
        self._n_cycles = 0
        self._missed = 0
        self._stale = 0
        self._slow = 0
        self._late = 0
        self._delay_prev = 0
        self._delay_d: int | None = None
        self._lat = array("q", bytes(8 * LAT_RING))
        self._lat_max_ns = 0
        self._gc_max_ns = 0
        self._prev_gc: tuple[bool, float] | None = None

    # ---- lifecycle ----------------------------------------------------------------------------
    def bind(self) -> tuple[str, int]:
        """Bind the UDP socket (idempotent) and return the bound (host, port), so a caller can
        tell a controller (or mock) where to send before :meth:`connect` waits for frames."""
        if self._sock is None:
            o = self.options
            family = socket.AF_INET6 if ":" in o.host else socket.AF_INET
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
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

    def _connect_internal(self) -> dict[str, str]:
        self._reset_session()
        host, port = self.bind()
        realtime_enter(self.options.switch_interval_s)
        self._prev_gc = (True, 0.0)  # marks "entered"; the state lives in _RT_STATE
        self._running = True
        self._thread = threading.Thread(target=self._loop, name=f"kuka-rsi-{port}", daemon=True)
        self._thread.start()
        try:
            self._await_start()
        except BaseException:
            self._shutdown_loop()
            raise
        assert self._start_frame is not None and self._start_pose is not None
        x, y, z, a, b, c = self._start_frame.cart["RIst"]
        return {
            "driver": "kuka-rsi",
            "listen": f"{host}:{port}",
            "peer": f"{self._peer[0]}:{self._peer[1]}" if self._peer else "",
            "rob_type": self._start_frame.rob_type,
            "sen_type": self.options.sen_type,
            "correction": self.options.correction,
            "cycle_ms": f"{(self._cycle_s or 0) * 1000:g}",
            "ipoc_step": str(self._ipoc_step),
            "start_pose_kuka": f"{x:.4f},{y:.4f},{z:.4f},{a:.4f},{b:.4f},{c:.4f}",
        }

    def _await_start(self) -> None:
        o = self.options
        deadline = time.monotonic() + o.connect_timeout_s
        host, port = self.bind()
        while self._start_frame is None or self._cycle_s is None:
            self._raise_loop_error()
            if time.monotonic() > deadline:
                what = ("no RSI frame" if not self._first_frame.is_set()
                        else "no RSI frame with RIst and AIPos, or no IPOC step")
                raise DeviceTimeoutError(
                    f"kuka-rsi: {what} on UDP {host}:{port} within {o.connect_timeout_s:g} s "
                    "(is RSI_ON running, and do IP_NUMBER/PORT in the ethernet XML point here?)")
            time.sleep(0.002)

    def _close_internal(self) -> None:
        try:
            if self._thread is not None and self._thread.is_alive() and not self._session_over:
                # ramp down, then <Stop>1</Stop> until the controller stops sending
                self._stop_requested = True
                self._finish_requested = True
                deadline = time.monotonic() + 5.0 + self.options.receive_timeout_s
                while (self._thread.is_alive() and not self._session_over
                       and time.monotonic() < deadline):
                    time.sleep(0.005)
        finally:
            self._shutdown_loop()

    def _shutdown_loop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._prev_gc is not None:
            self._prev_gc = None
            realtime_exit()

    # ---- errors from the loop ------------------------------------------------------------
    def _fail(self, exc: BaseException) -> None:
        """Loop side: record the first error and bring the robot to a stop."""
        if self._error is None:
            self._error = exc
            log.error("kuka-rsi: %s", exc)
        self._pending = None
        self._stop_requested = True
        self._finish_requested = True

    def _raise_loop_error(self) -> None:
        err = self._error
        if err is None:
            return
        if not self._error_reported:
            self._error_reported = True
            raise err
        # already reported once: reads go on, motion is refused (see _check_can_move)

    def _check_can_move(self) -> None:
        self._raise_loop_error()
        if self._error is not None:
            raise RobotFaultError(f"kuka-rsi: driver faulted earlier ({self._error}); close and "
                                  "connect again", device=self.name) from self._error
        if self._session_over or self._finish_requested:
            raise RobotFaultError("kuka-rsi: the RSI session has ended (Stop sent)", device=self.name)

    # ---- the real-time loop ---------------------------------------------------------------
    def _loop(self) -> None:
        o = self.options
        try:
            if o.cpu is not None:
                os.sched_setaffinity(0, {o.cpu})
            if o.rt_priority > 0:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(o.rt_priority))
        except (OSError, AttributeError) as exc:
            log.warning("kuka-rsi: real-time scheduling not available (%s); running unprivileged",
                        exc)
        try:
            self._loop_body()
        except BaseException as exc:  # stored, raised on the next public call
            if isinstance(exc, RobcalError):
                self._fail(exc)
            else:
                err = ConnectionLostError(f"kuka-rsi: real-time loop crashed: {exc!r}")
                err.__cause__ = exc
                self._fail(err)
            self._session_over = True

    def _loop_body(self) -> None:
        sock = self._sock
        assert sock is not None
        o = self.options
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        buf_a = bytearray(65536)
        buf_b = bytearray(65536)
        mv_a, mv_b = memoryview(buf_a), memoryview(buf_b)
        last_ipoc: int | None = None
        last_rx = 0.0
        started = False
        lat = self._lat
        ring = LAT_RING
        perf = time.perf_counter_ns
        dontwait = socket.MSG_DONTWAIT
        template = self._template
        slow_ns = 10**9  # until the cycle is known
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            use_ts = True
        except OSError:
            use_ts = False
        gc_count = 0
        while self._running:
            events = poller.poll(50)
            if not events:
                if started and time.monotonic() - last_rx > o.receive_timeout_s:
                    if self._finish_requested:
                        self._session_over = True  # the controller left MOVECORR after Stop
                        return
                    d = self._delay_d
                    raise RobotFaultError(
                        f"kuka-rsi: no RSI frame for {o.receive_timeout_s:g} s: the controller "
                        f"stopped RSI (late-packet Timeout, E-stop, program stop); last IPOC "
                        f"{last_ipoc}, controller late count {d}", device=self.name)
                continue
            n, anc, _fl, peer = sock.recvmsg_into([mv_a], 64)
            t0 = perf()
            # drain: answer only the newest datagram
            while True:
                try:
                    n2, anc2, _fl, peer2 = sock.recvmsg_into([mv_b], 64, dontwait)
                except BlockingIOError:
                    break
                mv_a, mv_b = mv_b, mv_a
                buf_a, buf_b = buf_b, buf_a
                n, peer, anc = n2, peer2, anc2
                self._stale += 1
            t_arrival = kernel_stamp_ns(anc) if use_ts else 0
            last_rx = time.monotonic()
            ipoc = extract_ipoc(buf_a, n)
            if ipoc is None:
                self._fail(ProtocolError(f"kuka-rsi: RSI frame from {peer[0]}:{peer[1]} without a "
                                         "readable <IPOC>; not answered", raw=bytes(buf_a[:n])))
                continue
            if last_ipoc is not None and ipoc <= last_ipoc:
                self._stale += 1  # duplicate or reordered: already answered a newer cycle
                continue
            # ---- the reply ----
            if self._finish_requested and self._plan is None and self._pending is None:
                body = self._hold_stop_body if o.stop_element else self._hold_body
            else:
                plan = self._plan
                if plan is None and self._pending is not None:
                    plan = self._plan = self._pending
                    self._pending = None
                if plan is not None:
                    body = plan.bodies[plan.index]
                    plan.index += 1
                else:
                    body = self._hold_body
            sock.sendto(template.reply(body, ipoc), peer)
            t1 = perf()
            # ---- off the reply path ----
            # latency from the kernel's arrival stamp (includes waking up and the GIL), else
            # from the return of recvmsg
            dt_ns = time.time_ns() - t_arrival if t_arrival else t1 - t0
            lat[self._n_cycles % ring] = dt_ns
            self._n_cycles += 1
            if dt_ns > self._lat_max_ns:
                self._lat_max_ns = dt_ns
            if dt_ns > slow_ns:
                self._slow += 1
            if last_ipoc is not None:
                step = ipoc - last_ipoc
                if self._ipoc_step:
                    if step > self._ipoc_step:
                        self._missed += step // self._ipoc_step - 1
                elif len(self._ipoc_steps) < 8:
                    self._ipoc_steps.append(step)
                    if len(self._ipoc_steps) >= 3:
                        self._set_cycle(min(self._ipoc_steps))
                        slow_ns = int(self._cycle_s * 0.5e9)  # type: ignore[operator]
            last_ipoc = ipoc
            self._peer = peer
            started = True
            plan = self._plan
            if plan is not None and plan.index >= len(plan.bodies):
                self._hold_state = plan.final_state
                self._hold_body = plan.bodies[-1]
                self._hold_stop_body = template.body(stop=True, **self._korr_kwargs(plan.final_state))
                self._plan = None
                plan.done.set()
            self._after_reply(bytes(buf_a[:n]), peer)
            if self._stop_requested:
                self._pending = None
                self._begin_stop()
            gc_count += 1
            if gc_count >= _GC_EVERY:
                gc_count = 0
                g0 = perf()
                gc.collect(1)
                g = perf() - g0
                if g > self._gc_max_ns:
                    self._gc_max_ns = g

    def _set_cycle(self, step: int) -> None:
        self._ipoc_step = step
        if self.options.cycle_ms is not None:
            self._cycle_s = self.options.cycle_ms / 1000.0
        elif step == 1:
            self._cycle_s = 0.012  # RSI 2.x: IPOC counts cycles of 12 ms
        else:
            self._cycle_s = step / 1000.0  # KR C4: IPOC in ms

    def _after_reply(self, data: bytes, peer: tuple[str, int]) -> None:
        """Full parse of the frame just answered (defusedxml), statistics, start pose."""
        if not looks_like_rob(data):
            self._fail(ProtocolError("kuka-rsi: malformed RSI frame (not a <Rob>...</Rob> "
                                     "document)", raw=data))
            return
        try:
            frame = parse_rob(data)
        except ProtocolError as exc:
            self._fail(exc)
            return
        self._frame = frame
        self._frame_t = time.monotonic()
        self._first_frame.set()
        if frame.delay is not None:
            d = frame.delay
            if d > self._delay_prev:
                self._late += d - self._delay_prev
            self._delay_prev = d
            self._delay_d = d
            mx = self.options.max_late_cycles
            if mx is not None and self._late > mx and self._error is None:
                self._fail(RobotFaultError(
                    f"kuka-rsi: the controller counted {self._late} late replies (limit "
                    f"max_late_cycles = {mx})", device=self.name))
        if self._start_frame is None and "RIst" in frame.cart and "AIPos" in frame.axes:
            self._start_frame = frame
            self._start_pose = Pose.from_kuka(*frame.cart["RIst"])
            self._start_axes_deg = np.array(frame.axes["AIPos"][:6], dtype=np.float64)

    def _korr_kwargs(self, state: NDArray[np.float64]) -> dict[str, tuple[float, ...]]:
        return planner.korr_kwargs(state, self.options.correction)

    def _bodies(self, states: NDArray[np.float64]) -> list[bytes]:
        return planner.bodies_of(self._template, states, self.options.correction)

    def _begin_stop(self) -> None:
        """Loop side: replace the running plan by a smooth ramp to rest (or just finish)."""
        self._stop_requested = False
        plan = self._plan
        if plan is None:
            return
        i = plan.index  # bodies sent; states[i-1] is on the wire
        if i >= len(plan.bodies):
            return
        cur = plan.states[i - 1] if i >= 1 else plan.states[0]
        prev = plan.states[i - 2] if i >= 2 else self._hold_state
        dt = self._cycle_s or 0.004
        o = self.options
        if o.correction == "cartesian":
            amax = np.array([o.accel_mm_s2] * 3 + [math.radians(o.angular_accel_deg_s2)] * 3)
        else:
            amax = np.full(6, math.radians(o.joint_accel_deg_s2))
        states = planner.stop_states(cur, prev, amax, dt)
        stop = Plan(self._bodies(states), states, "stop", None)
        plan.interrupted = True
        plan.done.set()
        self._plan = stop

    # ---- reads ------------------------------------------------------------------------------
    def _latest(self) -> RobFrame:
        self._raise_loop_error()
        f = self._frame
        if f is None:
            raise ConnectionLostError("kuka-rsi: no RSI frame received yet")
        return f

    def _read_pose_internal(self) -> PoseSample:
        f = self._latest()
        if "RIst" not in f.cart:
            raise ProtocolError("kuka-rsi: the controller sends no <RIst> (add DEF_RIst to SEND)",
                                raw=f.raw)
        return PoseSample(Pose.from_kuka(*f.cart["RIst"]), t_monotonic_s=self._frame_t,
                          t_robot_s=f.ipoc / 1000.0 if self._ipoc_step != 1 else None,
                          measured=True)

    def _read_joints_internal(self) -> JointSample:
        f = self._latest()
        if "AIPos" not in f.axes:
            raise ProtocolError("kuka-rsi: the controller sends no <AIPos> (add DEF_AIPos to SEND)",
                                raw=f.raw)
        return JointSample(np.radians(np.array(f.axes["AIPos"][:6], dtype=np.float64)),
                           t_monotonic_s=self._frame_t,
                           t_robot_s=f.ipoc / 1000.0 if self._ipoc_step != 1 else None,
                           measured=True)

    def _status_internal(self) -> RobotStatus:
        err = self._error
        if err is not None and not self._error_reported:
            self._raise_loop_error()
        moving = self._plan is not None or self._pending is not None
        alive = self._thread is not None and self._thread.is_alive() and not self._session_over
        return RobotStatus(
            enabled=alive and err is None,
            moving=moving,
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
        n = min(self._n_cycles, LAT_RING)
        pct = latency_percentiles(np.frombuffer(self._lat, dtype=np.int64)[:n], self._lat_max_ns)
        return RsiStats(cycles=self._n_cycles, late_cycles=self._late, missed_cycles=self._missed,
                        stale_frames=self._stale, slow_replies=self._slow,
                        cycle_ms=None if self._cycle_s is None else self._cycle_s * 1000.0,
                        latency_ms=pct, max_gc_ms=self._gc_max_ns / 1e6, delay_d=self._delay_d)


    def latencies_ms(self) -> NDArray[np.float64]:
        """The reply latencies (ms) of the last cycles (up to 2**18), oldest first."""
        return ring_in_order(np.frombuffer(self._lat, dtype=np.int64), self._n_cycles) / 1e6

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
        kw = self._korr_kwargs(self._hold_state)
        return next(iter(kw.values()))

    # ---- moves ------------------------------------------------------------------------------
    def _cartesian_state(self, pose: Pose) -> NDArray[np.float64]:
        return planner.cartesian_state(self.start_pose, pose)

    def _check_cart_limits(self, state: NDArray[np.float64]) -> None:
        planner.check_cart_limits(state, self.options.corr_limit_mm, self.options.corr_limit_deg)

    def _move_linear_internal(self, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
                              timeout_s: float) -> None:
        self._check_can_move()
        o = self.options
        s1 = self._cartesian_state(target)
        self._check_cart_limits(s1)
        ang_speed = min(math.radians(o.angular_speed_deg_s), self.envelope.max_angular_speed_rad_s)
        acc = accel_mm_s2 or o.accel_mm_s2
        limits = PathLimits(speed=(speed_mm_s, ang_speed),
                            accel=(acc, math.radians(o.angular_accel_deg_s2)),
                            jerk=(max(o.jerk_mm_s3, acc), math.radians(o.angular_jerk_deg_s3)))
        states = planner.linear_states(self.start_pose, self._hold_state.copy(), target, limits,
                                       self._cycle_s or 0.004)
        for st in states[:: max(1, states.shape[0] // 50)]:
            self._check_cart_limits(st)  # the path stays inside (straight line, convex limits)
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
        limits = PathLimits(speed=(speed_rad_s,) * 6, accel=(acc,) * 6,
                            jerk=(max(math.radians(o.joint_jerk_deg_s3), acc),) * 6)
        states = planner.joint_states(self._hold_state.copy(), s1, limits, self._cycle_s or 0.004)
        self._run_plan(states, q_rad.copy(), timeout_s)


    def _run_plan(self, states: NDArray[np.float64], target: Any, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        plan = Plan(self._bodies(states), states, "move", target)
        if self._plan is not None or self._pending is not None:
            raise RobotFaultError("kuka-rsi: a move is already running", device=self.name)
        self._pending = plan
        while not plan.done.wait(0.01):
            self._check_running(plan)
            if time.monotonic() > deadline:
                self.stop()
                raise DeviceTimeoutError(f"kuka-rsi: move not finished within {timeout_s:g} s")
        self._check_running(plan)
        if plan.interrupted:
            self._wait_plan_end(deadline)
            self._check_can_move()
            raise RobotFaultError("kuka-rsi: move stopped before reaching its target",
                                  device=self.name)
        self._wait_arrival(target, deadline)

    def _check_running(self, plan: Plan) -> None:
        self._raise_loop_error()
        if self._error is not None or self._session_over:
            self._check_can_move()

    def _wait_plan_end(self, deadline: float) -> None:
        while self._plan is not None or self._pending is not None:
            self._raise_loop_error()
            if self._session_over or time.monotonic() > deadline:
                return
            time.sleep(0.005)

    def _wait_arrival(self, target: Any, deadline: float) -> None:
        o = self.options
        while True:
            self._check_can_move()
            if isinstance(target, Pose):
                p = self._read_pose_internal().base_from_flange
                dp = float(np.linalg.norm(p.translation_mm - target.translation_mm))
                da = math.degrees(rotation_angle_rad(p.rotation.T @ target.rotation))
                if dp <= o.arrive_tol_mm and da <= o.arrive_tol_deg:
                    return
                what = f"{dp:.4f} mm / {da:.4f}° from the target"
            else:
                q = self._read_joints_internal().joints_rad
                dq = float(np.degrees(np.max(np.abs(q - target))))
                if dq <= o.arrive_tol_deg:
                    return
                what = f"{dq:.4f}° from the target"
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"kuka-rsi: the correction was applied but the robot "
                                         f"reports {what} (limits clamped by the RSI context?)")
            time.sleep(0.005)

    def _stop_internal(self) -> None:
        """Ramp the running move down to rest along its path; the correction then holds."""
        if self._thread is None or not self._thread.is_alive():
            return
        if self._pending is not None:
            self._pending = None  # never started
        self._stop_requested = True
        deadline = time.monotonic() + 5.0
        while (self._stop_requested or self._plan is not None) and time.monotonic() < deadline:
            if self._session_over:
                return
            time.sleep(0.002)
