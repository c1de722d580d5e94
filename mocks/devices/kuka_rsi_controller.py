"""A protocol-level mock of a KUKA robot controller running an RSI context.

Why one module of ~790 lines beside :mod:`.kuka_rsi_servo`: one device, whose frames, replies,
schedule and faults share each cycle's state, and whose wire format must stay apart from the
driver's codec.

It is what the KRC does once ``RSI_ON(#ABSOLUTE, #IPO_FAST)`` and ``RSI_MOVECORR()`` run: a UDP
*client* that sends a ``<Rob Type="KUKA">`` frame every cycle to the sensor's address, from a
monotonic clock, never waiting for replies, and applies the corrections it gets back to the
arm of a :class:`robcal.mocks.cell.world.Cell` (so the tracker mock sees the true arm while ``RIst``
reports the nominal kinematics, as a real controller does).

Timing. Robot time advances one cycle (``cycle_ms``, 4 or 12) per frame; ``IPOC`` advances by
``ipoc_step`` per frame (the cycle in ms on KR C4 / RSI 3.x-4.x; 1 for RSI 2.x). Frames leave
every ``cycle_ms / time_scale`` wall milliseconds: ``time_scale`` is robot time per wall time
(default: the cell clock's ``time_scale``, capped so a frame leaves at most every 4 ms of wall
time: a Python driver cannot answer much faster), e.g. ``cycle_ms = 12, time_scale = 3`` sends a frame
every 4 ms wall with IPOC += 12, a 3× fast dry run whose robot dynamics are those of 12 ms.

Per cycle k: send frame k; accept the first ``<Sen>`` reply whose ``Type`` equals ``sen_type``
and whose ``IPOC`` equals frame k's, if it *arrived* before frame k+1 is due (the kernel's
receive stamp, SO_TIMESTAMPNS, not the time the mock got round to reading it); otherwise the
cycle is *late*: the late count grows (``Delay D``, total or consecutive), each RECEIVE element
follows its ``HOLDON`` (1: last value again, 0: zero) and at ``timeout`` late cycles RSI stops:
no more frames, state ``"error"`` ("RSI stopped: execution error").

Corrections. ``RKorr`` (POSCORR, base frame: commanded flange pose = ``(R(A,B,C)·R_start,
t_start + XYZ)``, nominal IK seeded with the previous command) and ``AKorr`` (AXISCORR: start
axes + correction), ``#ABSOLUTE`` (offset from the pose at RSI start) or ``#RELATIVE``
(increments, accumulated). POSCORR/AXISCORR limits clamp; POSCORRMON/AXISCORRMON stop RSI when
the requested correction exceeds them. ``<Stop>1</Stop>`` ends RSI_MOVECORR (state
``"finished"``). The axes follow the command through a ``lag_cycles`` delay and a rate- and
acceleration-limited servo; a following error above ``following_error_deg`` is the controller's
"1073 Command gear torque A<n>" (a discontinuous command): state ``"error"``, the arm stops.

Faults (``cell.faults``, target ``"robot"``; each :meth:`take` consumes one frame's worth, and
a time-window fault from :meth:`active` applies to every frame in the window):
``drop`` (frame not sent), ``delay`` (frame sent ``delay_ms`` later, default 1.5 cycles),
``duplicate`` (sent twice), ``reorder`` (held back and sent after the next frame),
``malformed`` (cut in half: broken XML, no IPOC; ``variant="attr"`` breaks an attribute but
keeps the IPOC; ``variant="entity"`` adds a DTD with an entity declaration), ``missing_ipoc``
(well-formed, no ``<IPOC>``), ``controller_stop`` (the controller stops RSI now: no more
frames, state ``"error"``), ``lose_reply`` (this cycle's reply is lost on the way back: the
cycle is late, the correction held). Wrong ``Sen Type`` replies are not accepted (counted in
``wrong_sen_type``) and so count as late.

Clock. The controller thread runs at SCHED_FIFO ``rt_priority`` where the PC allows it. When
it could not send a frame on time (a starved process: more than 1/16 cycle behind its
schedule), the schedule slips: that frame's reply is due a full period after it left, and the
next frame then, never in a burst, so the driver always has a whole cycle to answer and a slow
mock stretches robot time instead of blaming the driver.

The loop runs cycle by cycle in named steps (:class:`_CycleLoop`); the arm's dynamics, the
corrections' monitors and limits, are :mod:`robcal.mocks.devices.kuka_rsi_servo`.

This module encodes and parses the wire format itself: it must not import robcal.drivers.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import select
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from defusedxml.ElementTree import fromstring as _safe_fromstring
from numpy.typing import NDArray

from robcal.errors import ConfigError
from robcal.geometry import Pose, matrix_to_kuka_abc_deg
from robcal.mocks.devices.kuka_rsi_servo import RsiServo
from robcal.tomlcheck import Option, Reader, build_options, dataclass_options

log = logging.getLogger(__name__)

_SEND_ELEMENTS = ("RIst", "RSol", "AIPos", "ASPos", "Delay")
_KNOWN_SEND = ("RIst", "RSol", "AIPos", "ASPos", "EIPos", "ESPos", "MACur", "Delay")


@dataclass(frozen=True)
class RsiControllerConfig:
    """The controller side: RSI context, ethernet XML and robot dynamics, in one table.

    Mirrors the ETHERNET object (``sen_type``, ``send_elements`` in order, ``precision``,
    ``timeout``), POSCORR/POSCORRMON (mm, deg), AXISCORR/AXISCORRMON (deg, relative to the axes
    at RSI start), ``RSI_ON`` arguments (``mode``, ``cycle_ms``) and the RECEIVE elements'
    ``holdon``. Dynamics: ``max_joint_accel_deg_s2``, ``following_error_deg``, ``lag_cycles``;
    the axis speed limit is the nominal kinematics' ``max_joint_speed_rad_s``.
    ``start_joints_deg``: put the arm there when RSI starts (the BCO move; default: where the
    cell's arm is). Keep it away from singularities (A5 = 0 on a KUKA): a Cartesian correction
    there makes A4/A6 jump, which the servo answers with the gear-torque fault, as a real KRC
    would refuse it.
    """

    cycle_ms: int = 4
    time_scale: float | None = None
    ipoc_step: int | None = None
    ipoc_start: int = 123456784
    send_elements: tuple[str, ...] = _SEND_ELEMENTS
    precision: int = 4
    rob_type: str = "KUKA"
    type_attr: str = "Type"
    sen_type: str = "ImFree"
    rkorr_tag: str = "RKorr"
    akorr_tag: str = "AKorr"
    holdon_rkorr: bool = True
    holdon_akorr: bool = True
    mode: str = "absolute"
    timeout: int = 100
    delay_counts: str = "total"
    count_late_before_first_reply: bool = False
    short_first_frame: bool = False
    poscorr_limit_mm: float = 500.0
    poscorr_max_rot_deg: float = 30.0
    poscorrmon_max_trans_mm: float = 600.0
    poscorrmon_max_rot_deg: float = 35.0
    axiscorr_limit_deg: float = 90.0
    axiscorrmon_max_deg: float = 95.0
    max_joint_accel_deg_s2: float = 1000.0
    following_error_deg: float = 0.5
    lag_cycles: int = 1
    start_joints_deg: tuple[float, ...] | None = None
    rt_priority: int = 60

    def __post_init__(self) -> None:
        if self.cycle_ms not in (4, 12):
            raise ValueError(f"cycle_ms must be 4 (#IPO_FAST) or 12 (#IPO), not {self.cycle_ms!r}")
        if self.time_scale is not None and not self.time_scale > 0:
            raise ValueError("time_scale must be positive")
        if self.mode not in ("absolute", "relative"):
            raise ValueError(f"mode must be 'absolute' or 'relative', not {self.mode!r}")
        if self.delay_counts not in ("total", "consecutive"):
            raise ValueError("delay_counts must be 'total' or 'consecutive'")
        bad = [e for e in self.send_elements if e not in _KNOWN_SEND]
        if bad:
            raise ValueError(f"unknown send elements {bad}; known: {', '.join(_KNOWN_SEND)}")
        if not 0 <= self.precision <= 9:
            raise ValueError("precision must be 0..9")
        if not 0 <= self.rt_priority <= 99:
            raise ValueError("rt_priority must be 0..99")
        if self.timeout < 1 or self.lag_cycles < 0:
            raise ValueError("timeout must be >= 1 and lag_cycles >= 0")

    @staticmethod
    def from_table(table: dict[str, Any], *, where: str = "[mock.kuka_rsi]",
                   file: str | None = None) -> RsiControllerConfig:
        """The ``[mock.kuka_rsi]`` table through the strict reader (:data:`RSI_OPTIONS`)."""
        return build_options(RsiControllerConfig, Reader(table, where, file), RSI_OPTIONS)


#: what each key of ``[mock.kuka_rsi]`` takes (the kinds from the fields; the bounds here, the
#: checks across fields in ``__post_init__``)
RSI_OPTIONS = dataclass_options(
    RsiControllerConfig,
    time_scale=Option("number", min=0.0, min_open=True),
    ipoc_step=Option("integer", min=1),
    precision=Option("integer", min=0, max=9),
    mode=Option("choice", choices=("absolute", "relative")),
    timeout=Option("integer", min=1),
    delay_counts=Option("choice", choices=("total", "consecutive")),
    max_joint_accel_deg_s2=Option("number", min=0.0, min_open=True),
    following_error_deg=Option("number", min=0.0, min_open=True),
    lag_cycles=Option("integer", min=0),
    rt_priority=Option("integer", min=0, max=99),
)


@dataclass
class _Reply:
    stop: bool
    rkorr: tuple[float, ...] | None
    akorr: tuple[float, ...] | None


@dataclass
class CycleRecord:
    """One cycle as the controller saw it (KUKA units), kept when ``record=True``."""

    ipoc: int
    accepted: bool
    rkorr: tuple[float, ...] | None
    akorr: tuple[float, ...] | None
    stop: bool = False
    q_act_rad: NDArray[np.float64] = field(default_factory=lambda: np.zeros(6))


_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux value


def _kernel_stamp_ns(anc: list[tuple[int, int, bytes]]) -> int:
    """The kernel's receive time (CLOCK_REALTIME ns) of a datagram, from SO_TIMESTAMPNS, or 0."""
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack_from("qq", data)
            return int(sec * 1_000_000_000 + nsec)
    return 0


def _fmt(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    return "0." + "0" * decimals if s.startswith("-") and float(s) == 0.0 else s


class KukaRsiController:
    """The mock controller. ``send_to`` is the sensor's (driver's) ``(host, port)``.

    Start with :meth:`start` (or as a context manager), end with :meth:`close` (idempotent).
    ``state``: "idle", "running", "finished" (Stop received), "error" (``error_text`` says why),
    "closed".
    """

    def __init__(self, cell: Any, send_to: tuple[str, int], *, config: RsiControllerConfig | None = None,
                 bind: tuple[str, int] = ("127.0.0.1", 0), record: bool = False) -> None:
        self.cell = cell
        self.config = config or RsiControllerConfig()
        self.send_to = (send_to[0], int(send_to[1]))
        self._bind = bind
        self.record = record
        self.history: list[CycleRecord] = []
        self.state = "idle"
        self.error_text = ""
        self.late_count = 0
        self.late_total = 0
        #: runs of consecutive late cycles: run length -> how many (what a planner must absorb)
        self.late_runs: dict[int, int] = {}
        self._late_run = 0
        self.frames_sent = 0
        self.cycles = 0
        self.replies_accepted = 0
        self.replies_ignored = 0
        self.wrong_sen_type = 0
        self.clamped = 0
        self.max_send_lag_s = 0.0  # how far behind its schedule the mock sent a frame (wall s)
        self.late_sends = 0  # frames sent more than half a period behind schedule
        # per-cycle timing when a list (``timing = []`` before start): (IPOC, due, frame sent,
        # reply deadline, accepted reply's kernel receive stamp or 0), CLOCK_REALTIME ns
        self.timing: list[tuple[int, int, int, int, int]] | None = None
        self.ipoc = self.config.ipoc_start
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop_evt = threading.Event()
        self._done_evt = threading.Event()
        self._armed: list[tuple[Any, str, int, dict[str, Any], threading.Event]] = []
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    # ---- lifecycle --------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        """The controller's own UDP (host, port), the source of its frames."""
        if self._sock is None:
            self._open_socket()
        assert self._sock is not None
        h, p = self._sock.getsockname()[:2]
        return h, p

    def _open_socket(self) -> None:
        family = socket.AF_INET6 if ":" in self._bind[0] else socket.AF_INET
        s = socket.socket(family, socket.SOCK_DGRAM)
        s.bind(self._bind)
        try:
            s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            log.warning("mock kuka-rsi: no kernel receive timestamps; replies judged by read time")
        self._sock = s

    def start(self) -> KukaRsiController:
        if self._thread is not None:
            return self
        if self._sock is None:
            self._open_socket()
        self.state = "running"
        # another thread of this process (a tracker mock, a test) must hand over the GIL quickly
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        self._thread = threading.Thread(target=self._run, name="mock-kuka-rsi", daemon=True)
        self._thread.start()
        return self

    def late_runs_text(self) -> str:
        """``late cycles 12 in 9 runs (1×7, 2×1, 3×1), longest 3`` (or ``no late cycles``)."""
        runs = dict(self.late_runs)
        if self._late_run:
            runs[self._late_run] = runs.get(self._late_run, 0) + 1
        if not runs:
            return "no late cycles"
        total = sum(k * n for k, n in runs.items())
        parts = ", ".join(f"{k}×{runs[k]}" for k in sorted(runs))
        return (f"late cycles {total} in {sum(runs.values())} runs ({parts}), longest {max(runs)} "
                "consecutive")

    def close(self) -> None:
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
            log.info("mock kuka-rsi: %s", self.late_runs_text())
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self.state in ("running", "idle"):
            self.state = "closed"
        self._done_evt.set()

    stop = close

    def __enter__(self) -> KukaRsiController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_for(self, predicate: Any, timeout: float = 10.0) -> bool:
        """Wait (on the controller's cycles, not on a clock) until ``predicate(self)`` is true
        after some cycle; False when RSI ended or ``timeout`` passed first. Tests trigger
        faults this way: at a point of the motion, not after a guessed number of seconds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self):
                if self._done_evt.is_set() or self.state != "running":
                    return bool(predicate(self))
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
            return True

    def inject_when(self, predicate: Any, kind: str, *, count: int = 1, **params: Any) -> threading.Event:
        """Inject the fault ``kind`` (target ``robot``, ``count`` frames) from the controller's
        own thread, before the first frame after a cycle at which ``predicate(self)`` holds: at
        an exact cycle of the motion, whatever the load on the test's thread (a test thread
        woken by :meth:`wait_for` may inject some cycles later). Returns an event set once
        injected. Needs ``cell.faults``."""
        fired = threading.Event()
        with self._cond:
            self._armed.append((predicate, kind, count, params, fired))
        return fired

    def _fire_armed(self) -> None:
        with self._cond:
            keep = []
            for predicate, kind, count, params, fired in self._armed:
                if predicate(self):
                    self.cell.faults.inject("robot", kind, count=count, **params)
                    fired.set()
                else:
                    keep.append((predicate, kind, count, params, fired))
            self._armed = keep

    def wait_cycles(self, n: int, timeout: float = 10.0) -> bool:
        """Wait until ``n`` more controller cycles have passed."""
        target = self.cycles + n
        return self.wait_for(lambda ctl: ctl.cycles >= target, timeout)

    def commanded(self) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """The correction the controller applied in each recorded cycle (KUKA units, RKorr or
        AKorr): the reply's value when one arrived in time, else the held previous one (HOLDON),
        so a late cycle shows as a repeated row; and per cycle whether a reply was accepted.
        Needs ``record=True``."""
        rows: list[tuple[float, ...]] = []
        last: tuple[float, ...] = (0.0,) * 6
        with self._cond:
            hist = list(self.history)
        cart = any(h.rkorr is not None for h in hist)
        holds = self.config.holdon_rkorr if cart else self.config.holdon_akorr
        for h in hist:
            val = h.rkorr if cart else h.akorr
            if h.accepted and val is not None:
                last = tuple(val)
            elif not holds:
                last = (0.0,) * 6
            rows.append(last)
        accepted = np.array([h.accepted for h in hist], dtype=bool)
        return np.array(rows, dtype=np.float64).reshape(-1, 6), accepted

    def wait_done(self, timeout: float) -> str:
        """Wait until RSI ended ("finished" or "error"); returns the state."""
        self._done_evt.wait(timeout)
        return self.state

    # ---- encoding -----------------------------------------------------------------------------
    def _frame(self, ipoc: int, pose_act: Pose, pose_cmd: Pose, q_act: NDArray[np.float64],
               q_cmd: NDArray[np.float64], *, with_ipoc: bool = True) -> bytes:
        c = self.config
        d = c.precision
        parts = [f'<Rob {c.type_attr}="{c.rob_type}">']
        for name in c.send_elements:
            if name in ("RIst", "RSol"):
                pose = pose_act if name == "RIst" else pose_cmd
                x, y, z = pose.translation_mm
                a, b, cc = matrix_to_kuka_abc_deg(pose.rotation)
                vals = (x, y, z, a, b, cc)
                attrs = " ".join(f'{k}="{_fmt(v, d)}"' for k, v in zip("XYZABC", vals, strict=True))
                parts.append(f"<{name} {attrs}/>")
            elif name in ("AIPos", "ASPos", "MACur"):
                q = q_act if name != "ASPos" else q_cmd
                vals6 = np.degrees(q) if name != "MACur" else np.zeros(6)
                attrs = " ".join(f'A{i + 1}="{_fmt(float(v), d)}"' for i, v in enumerate(vals6))
                parts.append(f"<{name} {attrs}/>")
            elif name in ("EIPos", "ESPos"):
                attrs = " ".join(f'E{i + 1}="{_fmt(0.0, d)}"' for i in range(6))
                parts.append(f"<{name} {attrs}/>")
            elif name == "Delay":
                parts.append(f'<Delay D="{self.late_count}"/>')
        if with_ipoc:
            parts.append(f"<IPOC>{ipoc}</IPOC>")
        parts.append("</Rob>")
        return "".join(parts).encode("ascii")

    # ---- reply parsing ---------------------------------------------------------------------
    def _parse_reply(self, data: bytes, want_ipoc: int) -> _Reply | None:
        c = self.config
        try:
            root = _safe_fromstring(data, forbid_dtd=True, forbid_entities=True, forbid_external=True)
        except Exception:
            self.replies_ignored += 1
            return None
        if root.tag != "Sen":
            self.replies_ignored += 1
            return None
        if root.get("Type") != c.sen_type:
            self.wrong_sen_type += 1
            return None
        ipoc_el = root.find("IPOC")
        text = (ipoc_el.text or "").strip() if ipoc_el is not None else ""
        if not text.isdigit() or int(text) != want_ipoc:
            self.replies_ignored += 1
            return None
        stop = False
        rk = ak = None
        for el in root:
            if el.tag == "Stop":
                stop = (el.text or "").strip() in ("1", "TRUE", "true", "True")
            elif el.tag in (c.rkorr_tag, c.akorr_tag):
                keys = ("X", "Y", "Z", "A", "B", "C") if el.tag == c.rkorr_tag else tuple(
                    f"A{i}" for i in range(1, 7))
                try:
                    vals = tuple(float(el.get(k, "0")) for k in keys)
                except ValueError:
                    self.replies_ignored += 1
                    return None
                if not all(math.isfinite(v) for v in vals):
                    self.replies_ignored += 1
                    return None
                if el.tag == c.rkorr_tag:
                    rk = vals
                else:
                    ak = vals
        return _Reply(stop, rk, ak)

    # ---- the controller loop ---------------------------------------------------------------
    def _fail(self, text: str) -> None:
        log.info("mock kuka-rsi: %s", text)
        self.error_text = text
        self.state = "error"

    def _run(self) -> None:
        prio = self.config.rt_priority
        if prio > 0:
            try:  # this thread only (Linux: the calling thread's policy)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            except (OSError, AttributeError) as exc:
                log.info("mock kuka-rsi: no real-time priority (%s); its frames may leave late "
                         "on a busy PC (that stretches robot time, it does not blame the driver)", exc)
                _short_fair_slice()
        try:
            self._run_body()
        except Exception as exc:  # a mock bug must show up, not hang the driver silently
            log.exception("mock kuka-rsi crashed")
            self._fail(f"mock controller crashed: {exc!r}")
        finally:
            self._done_evt.set()

    def _run_body(self) -> None:
        _CycleLoop(self).run()


@dataclass
class _Cycle:
    """One cycle's frame and times (CLOCK_REALTIME ns): ``due0`` when it was due, ``deadline``
    by when its reply must arrive, ``t_sent`` when the frame left, ``t_acc`` the accepted
    reply's receive stamp."""

    ipoc: int
    frame: bytes
    lose_reply: bool
    due0: int = 0
    deadline: int = 0
    counted: bool = False  # already counted as a late send
    delayed: bool = False  # the network delays the frame (a fault)
    t_sent: int = 0
    t_acc: int = 0
    accepted: _Reply | None = None


class _CycleLoop:
    """The controller's loop for one RSI run, cycle by cycle: :meth:`_frame_out` (frame k with
    its faults), :meth:`_send` (the schedule and the network's faults), :meth:`_await_reply`
    (this cycle's reply until the next frame is due, judged by its kernel receive stamp),
    :meth:`_accept` or :meth:`_late` (the arm advanced, :class:`RsiServo`).

    Schedule (wall clock, ns): frame k is due at ``t_due``; its reply must *arrive* before
    ``t_due + period``. A frame the mock could only send late (a starved process) slips the
    schedule: the next frame is due a full period after this one left, never in a burst, so the
    driver always gets a whole period to answer."""

    def __init__(self, ctl: KukaRsiController) -> None:
        self.ctl = ctl
        c = self.c = ctl.config
        cell = ctl.cell
        self.kin = cell.robot.nominal
        assert ctl._sock is not None
        self.sock = ctl._sock
        self.poller = select.poll()
        self.poller.register(self.sock.fileno(), select.POLLIN)
        if c.time_scale is not None:
            self.time_scale = c.time_scale
        else:  # the cell's clock, but never a frame more often than every 4 ms of wall time
            cell_scale = float(getattr(getattr(cell, "clock", None), "time_scale", 1.0) or 1.0)
            self.time_scale = min(cell_scale, c.cycle_ms / 4.0)
        dt = c.cycle_ms / 1000.0  # robot seconds per cycle
        period = dt / self.time_scale  # wall seconds per frame
        self.step = c.ipoc_step if c.ipoc_step is not None else c.cycle_ms
        self.servo = RsiServo(c, self.kin, cell.robot, dt, ctl._fail)
        self.have_reply = False
        self.held: bytes | None = None  # a frame held back for "reorder"
        self.deferred: list[tuple[int, bytes]] = []
        self.faults = getattr(cell, "faults", None)
        self.period_ns = int(period * 1e9)
        # a frame that left more than 1/16 cycle behind its schedule starts its cycle when it
        # left: the driver is never charged for the mock's own lateness (a real KRC sends on time)
        self.slip_ns = self.period_ns // 16
        self.t_due = 0
        self.first = True
        self.buf = bytearray(65536)
        self.ready: tuple[int, bytes] | None = None  # the next frame, built while waiting

    def take(self, kind: str) -> Any:
        if self.faults is None:
            return None
        f = self.faults.take("robot", kind)
        if f is None:
            f = self.faults.active("robot", kind)
        return f

    def run(self) -> None:
        ctl = self.ctl
        self.t_due = time.time_ns()
        while not ctl._stop_evt.is_set() and ctl.state == "running":
            if ctl._armed:
                ctl._fire_armed()
            ipoc = ctl.ipoc
            prebuilt, self.ready = self.ready, None
            if self.take("controller_stop") is not None:
                ctl._fail("RSI stopped by the controller (fault injection: controller_stop)")
                break
            frame = self._frame_out(ipoc, prebuilt)
            self.first = False
            cyc = _Cycle(ipoc, frame, self.take("lose_reply") is not None)
            self._send(cyc)
            ctl.frames_sent += 1
            self._await_reply(cyc)
            if ctl.state != "running":
                break
            if cyc.accepted is None:
                self._late(cyc)
            if ctl.timing is not None:
                ctl.timing.append((ipoc, cyc.due0, cyc.t_sent, cyc.deadline, cyc.t_acc))
            ctl.cycles += 1
            ctl.ipoc = ipoc + self.step
            self.t_due = cyc.deadline
        ctl._done_evt.set()
        with ctl._cond:
            ctl._cond.notify_all()

    def _frame_out(self, ipoc: int, prebuilt: tuple[int, bytes] | None) -> bytes:
        """Frame k as it leaves: the first one short (a fault of some controllers), without its
        IPOC, or cut / broken (``malformed``)."""
        c, ctl, s = self.c, self.ctl, self.servo
        if self.first and c.short_first_frame:
            return f'<Rob {c.type_attr}="{c.rob_type}"><IPOC>{ipoc}</IPOC></Rob>'.encode()
        if self.take("missing_ipoc") is not None:
            return ctl._frame(ipoc, s.pose_act, s.pose_cmd, s.q_act, s.q_cmd, with_ipoc=False)
        if prebuilt is not None and prebuilt[0] == ipoc:
            frame = prebuilt[1]
        else:
            frame = ctl._frame(ipoc, s.pose_act, s.pose_cmd, s.q_act, s.q_cmd)
        f = self.take("malformed")
        if f is not None:
            variant = getattr(f, "params", {}).get("variant")
            if variant == "attr":
                frame = frame.replace(b'Y="', b'Y=', 1)
            elif variant == "entity":  # well-formed, IPOC intact, but with a DTD
                dtd = b'<!DOCTYPE Rob [<!ENTITY e "x">]>'
                frame = dtd + frame.replace(b"</Rob>", b"<U>&e;</U></Rob>")
            else:
                frame = frame[: len(frame) // 2]
        return frame

    def _send(self, cyc: _Cycle) -> None:
        """Schedule this cycle (a late send slips it) and queue the frame as the network's faults
        have it: dropped, delayed, held back, duplicated."""
        ctl, c, frame = self.ctl, self.c, cyc.frame
        now = time.time_ns()
        cyc.due0 = self.t_due
        lag_ns = now - self.t_due
        if lag_ns > ctl.max_send_lag_s * 1e9:
            ctl.max_send_lag_s = lag_ns / 1e9
        cyc.counted = lag_ns > self.period_ns // 2
        if cyc.counted:
            ctl.late_sends += 1
        if lag_ns > self.slip_ns:
            self.t_due = now  # slip: this cycle starts now, its reply gets a full period
        cyc.deadline = self.t_due + self.period_ns
        out: list[tuple[int, bytes]] = []
        if self.take("drop") is None:
            f = self.take("delay")
            if f is not None:  # the network delays the frame; the controller's clock does not
                cyc.delayed = True
                ms = float(getattr(f, "params", {}).get("delay_ms", 1.5 * c.cycle_ms / self.time_scale))
                out.append((now + int(ms * 1e6), frame))
            elif self.take("reorder") is not None and self.held is None:
                self.held = frame
            else:
                out.append((now, frame))
                if self.take("duplicate") is not None:
                    out.append((now, frame))
                if self.held is not None and frame is not self.held:
                    out.append((now, self.held))
                    self.held = None
        self.deferred.extend(out)
        self.deferred.sort(key=lambda x: x[0])

    def _send_due(self, cyc: _Cycle) -> None:
        """Send every queued datagram whose time has come; the frame leaving late (the mock held
        up between building and sending it) starts its cycle when it left."""
        ctl = self.ctl
        now = time.time_ns()
        while self.deferred and self.deferred[0][0] <= now:
            _, data = self.deferred.pop(0)
            try:
                self.sock.sendto(data, ctl.send_to)
            except OSError:
                pass  # nobody listening yet: the same as a lost datagram
            if data is cyc.frame:
                cyc.t_sent = time.time_ns()
            if data is cyc.frame and not cyc.delayed and cyc.t_sent - self.t_due > self.slip_ns:
                # the driver gets a full period from when the frame left
                if not cyc.counted and cyc.t_sent - cyc.due0 > self.period_ns // 2:
                    ctl.late_sends += 1
                self.t_due = cyc.t_sent
                cyc.deadline = cyc.t_sent + self.period_ns
            now = time.time_ns()

    def _await_reply(self, cyc: _Cycle) -> None:
        """Wait for this cycle's reply until the next frame is due, sending what is queued."""
        ctl = self.ctl
        while True:
            self._send_due(cyc)
            now = time.time_ns()
            remaining = cyc.deadline - now
            if remaining > 0:
                wake = min(remaining, self.deferred[0][0] - now) if self.deferred else remaining
                # poll() counts whole milliseconds, rounded up (2.3 ms → 3 ms): the frame
                # would leave up to 1 ms late every cycle. Poll whole ms, sleep the rest.
                if wake >= 1_000_000:
                    if not self.poller.poll(wake // 1_000_000):
                        continue
                else:
                    time.sleep(max(0, wake) / 1e9)
                    continue
            # read what is there (at the deadline too: a starved mock still reads replies
            # that arrived in time, and judges them by their kernel receive stamp)
            self._read_replies(cyc)
            if remaining <= 0 or ctl.state != "running":
                return

    def _read_replies(self, cyc: _Cycle) -> None:
        ctl, buf = self.ctl, self.buf
        while True:
            try:
                n, anc, _fl, _peer = self.sock.recvmsg_into([buf], 64, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            t_arr = _kernel_stamp_ns(anc) or time.time_ns()
            if cyc.accepted is not None or t_arr > cyc.deadline or cyc.lose_reply:
                ctl.replies_ignored += 1
                continue
            reply = ctl._parse_reply(bytes(buf[:n]), cyc.ipoc)
            if reply is None:
                continue
            cyc.accepted = reply
            cyc.t_acc = t_arr
            self._accept(cyc, reply)
            if ctl.state != "running":
                return
            # the arm's state for the next frame is known now: build it before the deadline,
            # so that it leaves on time (a KRC's frames do)
            s, nxt = self.servo, cyc.ipoc + self.step
            self.ready = (nxt, ctl._frame(nxt, s.pose_act, s.pose_cmd, s.q_act, s.q_cmd))
            if ctl.cycles % 64 == 0 and not gc.isenabled():
                gc.collect(1)  # the process owner disabled gc (robcal mock kuka-rsi does)

    def _apply(self, reply: _Reply | None) -> None:
        ctl = self.ctl
        self.servo.apply(reply)
        ctl.clamped = self.servo.clamped
        if self.servo.finished:
            ctl.state = "finished"

    def _accept(self, cyc: _Cycle, reply: _Reply) -> None:
        """This cycle's reply, in time: the arm advances with it."""
        ctl = self.ctl
        self.have_reply = True
        ctl.replies_accepted += 1
        if self.c.delay_counts == "consecutive":
            ctl.late_count = 0
        if ctl._late_run:
            ctl.late_runs[ctl._late_run] = ctl.late_runs.get(ctl._late_run, 0) + 1
            ctl._late_run = 0
        with ctl._cond:
            self._apply(reply)
            if ctl.record:
                ctl.history.append(CycleRecord(cyc.ipoc, True, reply.rkorr, reply.akorr,
                                               reply.stop, self.servo.q_act.copy()))
            ctl._cond.notify_all()

    def _late(self, cyc: _Cycle) -> None:
        """No reply in time: the late count grows, the arm advances on HOLDON, and at
        ``timeout`` late cycles RSI stops."""
        ctl, c = self.ctl, self.c
        if self.have_reply or c.count_late_before_first_reply:
            ctl.late_count += 1
            ctl.late_total += 1
            ctl._late_run += 1
        with ctl._cond:
            self._apply(None)
            if ctl.record:
                ctl.history.append(CycleRecord(cyc.ipoc, False, None, None, False, self.servo.q_act.copy()))
            ctl._cond.notify_all()
        if ctl.late_count >= c.timeout and ctl.state == "running":
            ctl._fail(f"RSI stopped: execution error, {ctl.late_count} late packets "
                      f"(Timeout {c.timeout})")


def _short_fair_slice(slice_ns: int = 100_000) -> bool:
    """Where SCHED_FIFO is refused: ask the fair scheduler for its shortest time slice
    (``sched_setattr`` sched_runtime, Linux >= 6.12, no privilege needed), so that the
    controller thread preempts CPU-bound programs when its timer fires."""
    import ctypes
    import struct

    nr = {"x86_64": 314, "aarch64": 274}.get(os.uname().machine)
    if nr is None:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        raw = struct.pack("IIQiIQQQII", 56, 0, 0, 0, 0, slice_ns, 0, 0, 0, 0)  # struct sched_attr
        attr = ctypes.create_string_buffer(raw, 56)
        return int(libc.syscall(nr, 0, attr, 0)) == 0
    except (OSError, AttributeError):
        return False


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): a KUKA controller running RSI
    that sends to the address the driver listens on (``[robot.options].listen``; with
    ``request.loopback``, or a port 0 there, a free loopback port it reports back)."""
    from robcal.mocks.serve import RunningMock, free_udp_address, parse_hostport

    listen = request.driver_options.get("listen")
    if request.loopback or (listen is not None and parse_hostport(listen, "listen")[1] == 0):
        listen = free_udp_address()
    if listen is None:
        raise ConfigError("the kuka-rsi mock controller needs the driver's address "
                          "(--robot-address HOST:PORT)")
    rcfg = RsiControllerConfig.from_table(table, where=request.where, file=request.file)
    ctl = KukaRsiController(cell, parse_hostport(listen, "--robot-address"), config=rcfg)
    ctl.start()
    return RunningMock(address={"listen": listen, "controller": "kuka-rsi mock"},
                       driver_options={"listen": listen}, close=ctl.close,
                       text=f"sending to {listen}", device=ctl)
