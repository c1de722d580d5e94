"""The RSI cycle: one process of its own, answering every frame of the locked controller.

Why one module of ~620 lines: the loop process imports only this module (and the codec,
ruckig, numpy), so everything it runs is here: the shared-memory layout, the per-cycle state
machine and the process entry point.

The loop runs in a child process (``python -m robcal.drivers.kuka_rsi.loop``) started by
:class:`~robcal.drivers.kuka_rsi.driver.KukaRsiRobot` at connect, so it never shares a GIL with
the procedure, the solver, the journal or the report. In the child: SCHED_FIFO at
``rt_priority`` and ``mlockall`` where the PC allows it (a clear warning where it does not),
garbage collection frozen and disabled (young generations collected between cycles), nothing
but numpy, ruckig and the codec imported.

Per wake-up the loop drains the socket and classifies every datagram:

- **from a stranger** (not the locked controller; the lock is the configured ``controller``
  address, or the first peer that sends a well-formed frame): dropped and counted
  (``strangers``). It never reaches the IPOC bookkeeping, the reply, the receive timeout or
  the fault logic;
- **malformed** (no readable IPOC, not well-formed XML, a DTD or entity declaration, a
  non-numeric value): dropped, counted (``malformed_frames``), never answered; the session
  fails after ``max_malformed_frames`` in a row from the controller, never on the first;
- **stale** (an IPOC at or below the last one answered, or an older frame of the same drain):
  counted, not answered;
- the newest good frame is answered.

**Which sample the controller holds.** The controller applies a reply only if it arrives before
its next cycle; otherwise it counts the cycle late (``<Delay D>``) and, with ``HOLDON="1"``,
keeps the last applied correction. The next frame tells the loop what happened: ``D`` grew by
more than the number of cycles it never saw (an IPOC gap) ⇒ its last reply was late. The
playback then continues from the sample the controller actually holds: the sample it did not
apply is sent again, i.e. the rest of the motion is re-planned from the held state (position,
and the trajectory's velocity and acceleration there) and stays within its limits, instead of
advancing and commanding a step twice the speed (what robcal did before, and what real drives
answer with "Command gear torque"). A move is done when the controller has *applied* its last
sample.

**Stops.** A stop request, a driver-side fault (malformed frames, ``max_late_cycles``) or the
parent going away replaces the playback by a jerk-limited stop from the held state
(:class:`~robcal.drivers.kuka_rsi.trajectory.Stopper`, the configured acceleration and jerk per
component); after a fault, and on close, ``<Stop>1</Stop>`` follows once the arm is at rest
(the parent hears ``stop_sent`` with the first reply that carries it).

Shared memory (:class:`Shared`) holds the newest frame (seqlock), the counters, the latency ring
and the plan rows; a pipe carries the few commands and events.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import mmap
import os
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.kuka_rsi.codec import FrameChecker, ReplyTemplate, RobFrame, extract_ipoc, parse_rob
from robcal.drivers.kuka_rsi.realtime import SO_TIMESTAMPNS, SchedProbe, apply_realtime, kernel_stamp_ns
from robcal.drivers.kuka_rsi.stats import LAT_RING
from robcal.drivers.kuka_rsi.trajectory import Stopper
from robcal.errors import ProtocolError

FRAME_MAX = 8192  # bytes of the newest frame kept for the parent (a KRC frame is < 1 kB)
PLAN_ROWS = 1 << 16  # samples of one plan (262 s at 4 ms, 786 s at 12 ms)
# per-cycle timing trace (a ring, row = cycle % TRACE_ROWS; 524 s at 4 ms), int64 columns:
TRACE_ROWS = 1 << 17
(T_IPOC, T_RX_NS, T_WAKE_NS, T_SENT_NS, T_RUN_DELAY_NS, T_EXEC_NS, T_NVCSW, T_NIVCSW, T_PARSED_NS,
 T_SEND_NS, T_CPU) = range(11)
TRACE_FIELDS = 12
_GC_EVERY = 64

# counters (int64) in shared memory
(C_SEQ, C_IPOC, C_T_MONO_NS, C_LEN, C_CYCLES, C_LATE, C_MISSED, C_STALE, C_SLOW, C_STRANGERS,
 C_MALFORMED, C_MALFORMED_RUN, C_LAT_MAX_NS, C_GC_MAX_NS, C_DELAY, C_CYCLE_NS, C_IPOC_STEP,
 C_HELD, C_STATE, C_RT, C_MLOCK) = range(21)
N_COUNTERS = 32
STATE_WAITING, STATE_RUNNING, STATE_OVER = 0, 1, 2


class Shared:
    """Views on one shared block: counters, the newest frame, the latency ring, the plan."""

    _OFF_FRAME = N_COUNTERS * 8
    _OFF_LAT = _OFF_FRAME + FRAME_MAX
    _OFF_PLAN = _OFF_LAT + LAT_RING * 8
    _OFF_TRACE = _OFF_PLAN + PLAN_ROWS * 6 * 8
    SIZE = _OFF_TRACE + TRACE_ROWS * TRACE_FIELDS * 8

    def __init__(self, raw: Any) -> None:
        self.raw = raw
        buf = memoryview(raw).cast("B")
        self.counters: NDArray[np.int64] = np.frombuffer(buf, np.int64, N_COUNTERS, 0)
        self.frame: NDArray[np.uint8] = np.frombuffer(buf, np.uint8, FRAME_MAX, self._OFF_FRAME)
        self.lat: NDArray[np.int64] = np.frombuffer(buf, np.int64, LAT_RING, self._OFF_LAT)
        self.plan: NDArray[np.float64] = np.frombuffer(
            buf, np.float64, PLAN_ROWS * 6, self._OFF_PLAN).reshape(PLAN_ROWS, 6)
        # per cycle: IPOC, kernel receive stamp, loop awake, reply sent (CLOCK_REALTIME ns), the
        # loop's own scheduler figures after the reply (run delay = time spent runnable but
        # waiting for a CPU, CPU time, voluntary/involuntary context switches; cumulative),
        # the socket drained and parsed, the reply about to be sent, the CPU it ran on
        self.trace: NDArray[np.int64] = np.frombuffer(
            buf, np.int64, TRACE_ROWS * TRACE_FIELDS, self._OFF_TRACE).reshape(TRACE_ROWS, TRACE_FIELDS)

    def publish_frame(self, data: memoryview | bytes, n: int, ipoc: int, t_mono_ns: int) -> None:
        c = self.counters
        n = min(n, FRAME_MAX)
        c[C_SEQ] += 1  # odd: writing
        self.frame[:n] = np.frombuffer(data, np.uint8, n)
        c[C_LEN] = n
        c[C_IPOC] = ipoc
        c[C_T_MONO_NS] = t_mono_ns
        c[C_SEQ] += 1

    def read_frame(self) -> tuple[bytes, int, int] | None:
        """(frame bytes, IPOC, time.monotonic_ns() of its arrival), or None before the first."""
        c = self.counters
        # the writer may be preempted in the middle of a write (a loop without real-time
        # priority on a busy PC: milliseconds): spin briefly, then yield, for up to ~0.5 s
        for i in range(6000):
            s1 = int(c[C_SEQ])
            if s1 == 0:
                return None
            if s1 % 2:
                if i >= 1000:
                    time.sleep(0.0001)
                continue
            n = int(c[C_LEN])
            data = self.frame[:n].tobytes()
            ipoc, t = int(c[C_IPOC]), int(c[C_T_MONO_NS])
            if int(c[C_SEQ]) == s1:
                return data, ipoc, t
        return None


@dataclass(frozen=True)
class LoopConfig:
    """What the child needs (picklable). Limits in KUKA units per component and second."""

    correction: str
    sen_type: str
    elements: tuple[str, ...]
    reply_decimals: int
    rkorr_tag: str
    akorr_tag: str
    stop_element: bool
    cycle_ms: float | None
    receive_timeout_s: float
    max_late_cycles: int | None
    max_malformed_frames: int
    controller_host: str | None
    controller_port: int | None
    stop_accel: tuple[float, ...]
    stop_jerk: tuple[float, ...]
    rt_priority: int
    cpu: int | None
    lock_memory: bool


class _Playback:
    __slots__ = ("applied", "id", "kind", "n", "rows", "start")

    def __init__(self, rows: NDArray[np.float64], plan_id: int, kind: str,
                 start: NDArray[np.float64]) -> None:
        self.rows = rows
        self.n = rows.shape[0]
        self.id = plan_id
        self.kind = kind  # "move" or "stop"
        self.applied = -1  # the last sample the controller applied
        self.start = start.copy()  # the row held when the plan began


class RsiLoop:
    """The per-cycle logic. :meth:`run` is the child's main loop; the logic is in
    :meth:`on_datagrams`, :meth:`on_command` and :meth:`tick`, so it can also be driven
    directly."""

    def __init__(self, sock: socket.socket, cmd: Any, evt: Any, shared: Shared,
                 cfg: LoopConfig) -> None:
        self.sock = sock
        self.cmd = cmd
        self.evt = evt
        self.sh = shared
        self.cfg = cfg
        self.template = ReplyTemplate(cfg.sen_type, cfg.elements, decimals=cfg.reply_decimals,
                                      rkorr_tag=cfg.rkorr_tag, akorr_tag=cfg.akorr_tag)
        self.cart = cfg.correction == "cartesian"
        self.stopper = Stopper(np.array(cfg.stop_accel), np.array(cfg.stop_jerk))
        self.peer: tuple[str, int] | None = None
        self.last_ipoc: int | None = None
        self.last_rx = 0.0
        self.delay_prev: int | None = None
        self.ipoc_step = 0
        self.ipoc_steps: list[int] = []
        self.dt = (cfg.cycle_ms or 4.0) / 1000.0
        self.hold_row = np.zeros(6)
        self.hold_body = self._body(self.hold_row)
        self.plan: _Playback | None = None
        self.sent: tuple[_Playback, int] | None = None  # the plan sample in the last reply
        self.finishing = False
        self.faulted = False
        self.over = False
        self.quit = False
        self.start_sent = False
        self.stop_announced = False  # "stop_sent" told the parent (the first <Stop>1</Stop> left)
        self.stranger_seen: set[tuple[str, int]] = set()
        # local statistics, published after each reply
        self.cycles = self.late = self.missed = self.stale = self.slow = 0
        self.strangers = self.malformed = self.malformed_run = self.held = 0
        self.lat_max = self.gc_max = 0
        self.slow_ns = 10**9
        self.gc_count = 0
        self.probe = SchedProbe()
        self.checker = FrameChecker()
        self._bodies: tuple[tuple[_Playback, int, bytes], ...] = ()
        self._t_wake = self._t_parsed = 0

    # ---- events to the parent ---------------------------------------------------------------
    def _event(self, *msg: Any) -> None:
        try:
            self.evt.send(msg)
        except (OSError, ValueError):
            pass  # the parent is gone: the loop finishes on its own

    def _log(self, level: str, text: str) -> None:
        self._event("log", level, text)

    def _fault(self, kind: str, text: str) -> None:
        """A driver-side fault: report it, stop within the limits, then send Stop."""
        if not self.faulted:
            self.faulted = True
            self._event("error", kind, text)
        self.request_stop()
        self.finishing = True

    # ---- replies ------------------------------------------------------------------------------
    def _body(self, row: NDArray[np.float64], stop: bool = False) -> bytes:
        vals = tuple(float(v) for v in row)
        if self.cart:
            return self.template.body(stop=stop, rkorr=vals)
        return self.template.body(stop=stop, akorr=vals)

    def _next_body(self) -> bytes:
        plan = self.plan
        while plan is not None:
            nxt = plan.applied + 1
            if nxt < plan.n:
                self.sent = (plan, nxt)
                for p, i, b in self._bodies:  # formatted after the last reply, as a rule
                    if p is plan and i == nxt:
                        return b
                return self._body(plan.rows[nxt])
            # the controller applied the last sample: the plan is complete
            self.hold_row = plan.rows[plan.n - 1].copy()
            self.hold_body = self._body(self.hold_row)
            done_id = plan.id
            self.plan = plan = None
            self._event("rest", done_id, self.hold_row.tolist(), self.finishing)
        self.sent = None
        if self.finishing:
            return self._body(self.hold_row, stop=self.cfg.stop_element)
        return self.hold_body

    def _prepare_bodies(self) -> None:
        """Off the reply path: keep the body just sent (a late reply sends it again) and format
        the next sample's, so that the next reply is only the IPOC appended."""
        sent = self.sent
        if sent is None:
            self._bodies = ()
            return
        plan, idx = sent
        keep = [(p, i, b) for p, i, b in self._bodies if p is plan and i in (idx, idx + 1)]
        have = {i for _p, i, _b in keep}
        for i in (idx, idx + 1):
            if i < plan.n and i not in have:
                keep.append((plan, i, self._body(plan.rows[i])))
        self._bodies = tuple(keep)

    def request_stop(self) -> None:
        """Replace a running move by a jerk-limited stop. It starts from the sample in flight
        (the last one sent, applied unless the next frame says otherwise), which becomes row 0
        of the stop: if that reply turns out late, row 0 is sent again, as for any plan."""
        plan = self.plan
        if plan is None or plan.kind == "stop":
            return
        self._event("interrupted", plan.id)
        sent = self.sent
        j = sent[1] if sent is not None and sent[0] is plan else plan.applied
        if j < 0:  # nothing of it sent yet: the arm is at rest where it was
            self.plan = None
            self._event("rest", plan.id, self.hold_row.tolist(), self.finishing)
            return
        rows, dt = plan.rows, self.dt
        p = rows[j]
        prev = rows[j - 1] if j >= 1 else plan.start
        nxt = rows[j + 1] if j + 1 < plan.n else p
        v = (nxt - prev) / (2.0 * dt)
        a = (nxt - 2.0 * p + prev) / (dt * dt)
        try:
            ramp = self.stopper.rows(p, v, a, dt)
        except Exception as exc:  # never lose the loop over a stop: hold where it is
            self._log("error", f"kuka-rsi: stop profile failed ({exc!r}); holding")
            ramp = p[None, :].copy()
        stop = _Playback(np.vstack([p[None, :], ramp]), -1, "stop",
                         plan.start if j == 0 else rows[j - 1])
        if sent is not None and sent[0] is plan:
            self.sent = (stop, 0)  # the reply in flight carried row 0 of the stop
        else:
            stop.applied = 0  # row 0 is what the controller holds
        self.plan = stop

    # ---- datagrams ----------------------------------------------------------------------------
    def _malformed(self, peer: tuple[str, int], why: str) -> None:
        self.malformed += 1
        if self.peer is not None and peer == self.peer:
            self.malformed_run += 1
            if self.malformed == 1 or self.malformed_run == 1:
                self._log("warning", f"kuka-rsi: malformed RSI frame from the controller "
                                     f"{peer[0]}:{peer[1]} dropped, not answered: {why}")
            mx = self.cfg.max_malformed_frames
            if self.malformed_run >= mx:
                self._fault("protocol", f"kuka-rsi: {self.malformed_run} malformed RSI frames in a "
                                        f"row from the controller (limit max_malformed_frames = {mx});"
                                        f" last: {why}")
        elif self.malformed == 1:
            self._log("warning", f"kuka-rsi: malformed datagram from {peer[0]}:{peer[1]} dropped: {why}")

    def _stranger(self, peer: tuple[str, int]) -> None:
        self.strangers += 1
        if peer not in self.stranger_seen and len(self.stranger_seen) < 64:
            self.stranger_seen.add(peer)
            lock = f"{self.peer[0]}:{self.peer[1]}" if self.peer else f"{self.cfg.controller_host}"
            self._log("warning", f"kuka-rsi: datagrams from {peer[0]}:{peer[1]} are dropped (the "
                                 f"session is locked to the controller {lock})")

    def _accepts_as_controller(self, peer: tuple[str, int]) -> bool:
        cfg = self.cfg
        if cfg.controller_host is not None and peer[0] != cfg.controller_host:
            return False
        return not (cfg.controller_port is not None and peer[1] != cfg.controller_port)

    def on_datagrams(self) -> None:
        """Drain the socket; answer the newest good frame of the controller."""
        sock = self.sock
        self._t_wake = time.time_ns()
        best: tuple[Any, int, list[Any], int, int] | None = None
        while True:
            try:
                n, anc, _fl, peer = sock.recvmsg_into([self._mv], 64, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            peer = (peer[0], peer[1])
            if self.peer is not None:
                if peer != self.peer:
                    self._stranger(peer)
                    continue
            elif not self._accepts_as_controller(peer):
                self._stranger(peer)
                continue
            buf = self._buf
            ipoc = extract_ipoc(buf, n)
            if ipoc is None:
                self._malformed(peer, "no readable <IPOC>")
                continue
            try:
                data = bytes(buf[:n])
                delay, frame = self.checker.check(data)  # the full parse unless the shape is known
            except ProtocolError as exc:
                self._malformed(peer, str(exc))
                continue
            if self.peer is None:
                self.peer = peer
                self._event("peer", peer[0], peer[1])
            self.malformed_run = 0
            if self.last_ipoc is not None and ipoc <= self.last_ipoc:
                self.stale += 1  # duplicate or reordered: a newer cycle was answered already
                continue
            if best is not None:
                self.stale += 1  # drained: a newer frame is waiting
            best = (data, delay, frame, n, anc, ipoc, time.monotonic_ns())
        if best is not None:
            self._t_parsed = time.time_ns()
            self._answer(*best)

    def _answer(self, data: bytes, d: int | None, frame: RobFrame | None, n: int, anc: list[Any], ipoc: int,
                t_mono: int) -> None:
        t_arrival = kernel_stamp_ns(anc)
        t0 = time.perf_counter_ns()
        # what became of the last reply: D grew by more than the cycles never seen ⇒ late
        gap = 0
        if self.last_ipoc is not None and self.ipoc_step:
            gap = max(0, (ipoc - self.last_ipoc) // self.ipoc_step - 1)
        late_prev = False
        if d is not None and self.delay_prev is not None:
            if d > self.delay_prev:
                self.late += d - self.delay_prev
            late_prev = d - self.delay_prev > gap
        if d is not None:
            self.delay_prev = d
        sent = self.sent
        if sent is not None:
            plan, idx = sent
            if late_prev:
                self.held += 1  # the controller holds the previous sample: send this one again
            elif plan is self.plan:
                plan.applied = idx
            elif plan.kind == "move" and self.plan is None:
                pass  # a move dropped before it started: nothing of it was applied
        body = self._next_body()
        assert self.peer is not None
        t_send = time.time_ns()
        self.sock.sendto(self.template.reply(body, ipoc), self.peer)
        t_sent = time.time_ns()
        # ---- off the reply path ----
        if self.finishing and self.sent is None and self.cfg.stop_element and not self.stop_announced:
            self.stop_announced = True  # that reply carried <Stop>1</Stop> (the arm at rest)
            self._event("stop_sent", ipoc)
        dt_ns = t_sent - t_arrival if t_arrival else time.perf_counter_ns() - t0
        sh = self.sh
        sh.lat[self.cycles % LAT_RING] = dt_ns
        sh.trace[self.cycles % TRACE_ROWS] = (ipoc, t_arrival, self._t_wake, t_sent, *self.probe.read(),
                                              self._t_parsed, t_send, self.probe.cpu(), 0)
        self.cycles += 1
        if dt_ns > self.lat_max:
            self.lat_max = dt_ns
        if dt_ns > self.slow_ns:
            self.slow += 1
        if self.last_ipoc is not None:
            step = ipoc - self.last_ipoc
            if self.ipoc_step:
                self.missed += gap
            elif len(self.ipoc_steps) < 8:
                self.ipoc_steps.append(step)
                if len(self.ipoc_steps) >= 3:
                    self._set_cycle(min(self.ipoc_steps))
        self.last_ipoc = ipoc
        self.last_rx = time.monotonic()
        sh.publish_frame(data, n, ipoc, t_mono)
        if not self.start_sent:
            if frame is None:
                frame = parse_rob(data)
            if "RIst" in frame.cart and "AIPos" in frame.axes:
                self.start_sent = True
                self._event("start", data)
        self._prepare_bodies()
        self.checker.learn()
        c = sh.counters
        c[C_CYCLES], c[C_LATE], c[C_MISSED], c[C_STALE] = self.cycles, self.late, self.missed, self.stale
        c[C_SLOW], c[C_STRANGERS], c[C_MALFORMED] = self.slow, self.strangers, self.malformed
        c[C_MALFORMED_RUN], c[C_LAT_MAX_NS], c[C_HELD] = self.malformed_run, self.lat_max, self.held
        c[C_DELAY] = -1 if d is None else d
        c[C_STATE] = STATE_RUNNING
        mx = self.cfg.max_late_cycles
        if mx is not None and self.late > mx:
            self._fault("fault", f"kuka-rsi: the controller counted {self.late} late replies (limit "
                                 f"max_late_cycles = {mx})")
        self.gc_count += 1
        if self.gc_count >= _GC_EVERY:
            self.gc_count = 0
            g0 = time.perf_counter_ns()
            gc.collect(1)
            g = time.perf_counter_ns() - g0
            if g > self.gc_max:
                self.gc_max = g
                c[C_GC_MAX_NS] = g

    def _set_cycle(self, step: int) -> None:
        self.ipoc_step = step
        if self.cfg.cycle_ms is not None:
            self.dt = self.cfg.cycle_ms / 1000.0
        elif step == 1:
            self.dt = 0.012  # RSI 2.x: IPOC counts cycles of 12 ms
        else:
            self.dt = step / 1000.0  # KR C4: IPOC in ms
        self.slow_ns = int(self.dt * 0.5e9)
        c = self.sh.counters
        c[C_IPOC_STEP] = step
        c[C_CYCLE_NS] = round(self.dt * 1e9)

    # ---- commands -----------------------------------------------------------------------------
    def on_command(self) -> None:
        while True:
            try:
                if not self.cmd.poll():
                    return
                msg = self.cmd.recv()
            except (EOFError, OSError):
                # the parent is gone: stop within the limits, send Stop, end with the session
                self.request_stop()
                self.finishing = True
                self.cmd = None
                return
            self.handle(msg)

    def handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "plan":
            _, plan_id, n, plan_kind = msg
            if self.plan is not None or self.finishing or self.faulted or self.over:
                self._event("rejected", plan_id)
                return
            rows = self.sh.plan[:n]
            self.plan = _Playback(rows, plan_id, plan_kind, self.hold_row)
        elif kind == "stop":
            self.request_stop()
        elif kind == "finish":
            self.request_stop()
            self.finishing = True
        elif kind == "quit":
            self.quit = True

    # ---- the main loop ------------------------------------------------------------------------
    def tick_timeout(self) -> None:
        if self.last_rx and not self.over and time.monotonic() - self.last_rx > self.cfg.receive_timeout_s:
            self.over = True
            self.sh.counters[C_STATE] = STATE_OVER
            if not self.finishing:
                d = self.delay_prev
                self._event("error", "fault",
                            f"kuka-rsi: no RSI frame for {self.cfg.receive_timeout_s:g} s: the controller "
                            f"stopped RSI (late-packet Timeout, E-stop, program stop); last IPOC "
                            f"{self.last_ipoc}, controller late count {d} (session totals: "
                            f"{self.strangers} stranger, {self.malformed} malformed, {self.stale} "
                            "stale datagrams)")
            self._event("over", self.finishing)

    def run(self) -> None:
        self._buf = bytearray(65536)
        self._mv = memoryview(self._buf)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            pass
        poller = select.poll()
        sfd = self.sock.fileno()
        poller.register(sfd, select.POLLIN)
        cfd = self.cmd.fileno()
        poller.register(cfd, select.POLLIN)
        while not self.quit:
            events = poller.poll(50)
            for fd, _ev in events:
                try:
                    if fd == sfd and not self.over:
                        self.on_datagrams()
                    elif fd == cfd:
                        self.on_command()
                        if self.cmd is None:
                            poller.unregister(cfd)
                            cfd = -1
                except Exception as exc:  # a bug in one cycle: stop within the limits, then Stop
                    self._fault("lost", f"kuka-rsi: real-time loop error: {exc!r}")
            self.tick_timeout()
            if self.over and self.cmd is None:
                return  # the parent is gone and the session has ended


def start_process(sock: socket.socket, cfg: LoopConfig) -> tuple[subprocess.Popen[bytes], Any, Any,
                                                                   Shared]:
    """Start the loop process: ``python -m robcal.drivers.kuka_rsi.loop`` with the socket, two
    pipes and a memfd of shared memory passed as file descriptors (independent of the caller's
    ``__main__``, unlike multiprocessing's spawn). Returns (process, command connection, event
    connection, shared memory)."""
    shm_fd = os.memfd_create("robcal-rsi", 0)
    os.ftruncate(shm_fd, Shared.SIZE)
    shared = Shared(mmap.mmap(shm_fd, Shared.SIZE))
    cmd_r, cmd_w = os.pipe()
    evt_r, evt_w = os.pipe()
    spec = {"config": dataclasses.asdict(cfg), "sock": sock.fileno(), "family": int(sock.family),
            "cmd": cmd_r, "evt": evt_w, "shm": shm_fd}
    try:
        proc = subprocess.Popen([sys.executable, "-m", "robcal.drivers.kuka_rsi.loop", json.dumps(spec)],
                                pass_fds=(sock.fileno(), cmd_r, evt_w, shm_fd), stdin=subprocess.DEVNULL)
    finally:
        for fd in (cmd_r, evt_w, shm_fd):
            os.close(fd)
    return proc, Connection(cmd_w, readable=False), Connection(evt_r, writable=False), shared


def child_main(spec: dict[str, Any]) -> None:
    """Entry point of the loop process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it sends stop/finish
    cfg = LoopConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in spec["config"].items()})
    sock = socket.socket(spec["family"], socket.SOCK_DGRAM, fileno=spec["sock"])
    cmd = Connection(spec["cmd"], writable=False)
    evt = Connection(spec["evt"], readable=False)
    shared = Shared(mmap.mmap(spec["shm"], Shared.SIZE))
    notes, fifo, locked = apply_realtime(cfg.rt_priority, cfg.cpu, cfg.lock_memory)
    shared.counters[C_RT] = cfg.rt_priority if fifo else 0
    shared.counters[C_MLOCK] = int(locked)
    gc.collect()
    gc.freeze()
    gc.disable()
    loop = RsiLoop(sock, cmd, evt, shared, cfg)
    for note in notes:
        loop._log("warning", f"kuka-rsi: {note}")
    loop._event("ready", fifo, locked)
    try:
        loop.run()
    except BaseException as exc:  # a bug must show up in the parent, not hang it
        loop._event("error", "lost", f"kuka-rsi: real-time loop crashed: {exc!r}")
        loop._event("over", False)
        raise


if __name__ == "__main__":
    child_main(json.loads(sys.argv[1]))
