"""A protocol-level T2SA server (NRK SpatialAnalyzer's ASCII interface) backed by the cell.

Implemented from the public T2SA grammar (after lsst-ts/ts_lasertracker's client and mock),
sharing no code with ``robcal.drivers.t2sa``. Lines are CR/LF-terminated; answers are
``ACK-ddd <body>`` / ``ERR-ddd <text>``; unsolicited ``EVT-ddd <text>`` lines are sent between
answers (laser warmed up, beam broken, and every ``event_every``-th answer a heartbeat).

Commands: ``?STAT``, ``?LSTA``, ``!LST:0|1|2``, ``!MEAS_SINGLE_POINT:<collection>;<group>;<point>``,
``!HALT``, ``!CLERCL``, ``SET_POWER_LOCK:0|1`` and the bridge set-up commands ``!SET_ENV:T;P;RH``
(°C, hPa, %), ``!SET_SMR:<reflector>``, ``!FIND:x;y;z;r`` (mm), ``!MOVEXYZ:x;y;z`` (mm),
``?LOCK``, ``!MODE:STAT;<ms>``. A measurement runs in the background for the configured time on
the cell clock; any command but ``!HALT`` meanwhile is ``ERR-201`` (busy). The laser starts
``LOFF`` (unless ``laser="LON"``) and warms up for ``warmup_s`` simulated seconds after ``!LST:1``;
measuring before that is ``ERR-338``.

Codes: 300 OK, 200 rejected / unknown / malformed, 201 busy, 305 measurement failed (beam
broken), 306 target not found, 338 instrument not ready (warming up, asleep).

Faults (``cell.faults``, target "tracker"): beam_break / no_target / asleep through the cell's
measurement (and ``asleep`` also answers every command 338); busy (ERR-201), late_reply
(``delay_s``, default 30 simulated s), garble, truncate (``keep`` characters), bad_crc (T2SA has
no CRC: treated as garble), disconnect (the connection is closed instead of answering).
"""

from __future__ import annotations

import datetime as _dt
import logging
import re
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from robcal.mocks.devices._serving import Link, TcpLineServer, sim_sleep
from robcal.tomlcheck import Reader

log = logging.getLogger(__name__)

TARGET = "tracker"
_CMD = re.compile(r"(?P<name>[!?]?[A-Z0-9_]+)(?::(?P<args>[^\r\n]*))?")
_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


class _Err(Exception):
    def __init__(self, code: int, text: str) -> None:
        super().__init__(text)
        self.code = code
        self.text = text


def _nums(args: str | None, n: int) -> list[float]:
    parts = (args or "").split(";")
    if len(parts) != n or not all(_NUM.fullmatch(p) for p in parts):
        raise _Err(200, f"Expected {n} numbers separated by ';', got {args!r}")
    return [float(p) for p in parts]


class T2saMock:
    """The T2SA server logic; serve it with :class:`T2saServer`."""

    def __init__(self, cell: Any, *, laser: str = "LOFF", warmup_s: float = 60.0,
                 default_measure_s: float = 1.0, slew_rad_s: float = 3.0, event_every: int = 0,
                 stopping: threading.Event | None = None) -> None:
        if laser not in ("LOFF", "LON"):
            raise ValueError("laser must be 'LOFF' or 'LON'")
        self.cell = cell
        self.laser = laser
        self.warmup_s = warmup_s
        self.measure_s = default_measure_s
        self.slew_rad_s = slew_rad_s
        self.event_every = event_every
        self.stopping = stopping or threading.Event()
        self.transcript: list[tuple[float, str, str]] = []
        self._warm_since: float | None = None
        self._lock = threading.RLock()
        self._worker: threading.Thread | None = None
        self._measuring = threading.Event()  # set while a measurement runs, cleared before its answer
        self._halted = threading.Event()
        self._replies = 0
        self._pending_events: list[str] = []

    # ---- I/O --------------------------------------------------------------------------------
    def _write(self, link: Link, text: str, *, faults: bool = True,
               before_send: Callable[[], None] | None = None) -> None:
        data = (text + "\r\n").encode("latin-1")
        f = self.cell.faults
        if faults:
            late = f.take(TARGET, "late_reply")
            if late is not None:
                sim_sleep(self.cell, float(late.params.get("delay_s", 30.0)), self.stopping)
            if f.take(TARGET, "garble") is not None or f.take(TARGET, "bad_crc") is not None:
                cut = max(1, len(text) // 3)
                data = (text[:cut] + "#\xff~" + text[cut + 2:] + "\r\n").encode("latin-1")
            trunc = f.take(TARGET, "truncate")
            if trunc is not None:
                keep = int(trunc.params.get("keep", len(text) // 2))
                data = (text[:keep] + "\r\n").encode("latin-1")
        with self._lock:
            self.transcript.append((self.cell.clock.now(), "tx", data.decode("latin-1").rstrip("\r\n")))
        if before_send is not None:
            before_send()
        link.send(data)

    def _answer(self, link: Link, text: str, *, before_send: Callable[[], None] | None = None) -> None:
        """Events due first, then the answer (counted for the heartbeat); ``before_send`` runs
        just before the answer's bytes go out (after any late_reply delay)."""
        with self._lock:
            events, self._pending_events = self._pending_events, []
            self._replies += 1
            beat = self.event_every and self._replies % self.event_every == 0
        for ev in events:
            self._write(link, ev, faults=False)
        if beat:
            self._write(link, f"EVT-111 Heartbeat t={self.cell.clock.now():.3f}", faults=False)
        self._write(link, text, before_send=before_send)

    def handle(self, line: bytes, link: Link) -> None:
        text = line.decode("latin-1").strip("\r\n")
        if not text.strip():
            return
        with self._lock:
            self.transcript.append((self.cell.clock.now(), "rx", text))
        faults = self.cell.faults
        if faults.take(TARGET, "disconnect") is not None:
            link.close()
            return
        self._update_laser()
        try:
            if faults.take(TARGET, "busy") is not None:
                raise _Err(201, "Command rejected. SA is busy.")
            if faults.active(TARGET, "asleep") is not None:
                raise _Err(338, "Instrument not ready: asleep")
            m = _CMD.fullmatch(text)
            if m is None:
                raise _Err(200, f"Unsupported command {text!r}")
            name, args = m.group("name"), m.group("args")
            if name == "!HALT":
                self._halted.set()
                self._answer(link, "ACK-300 READY")
                return
            if self._measuring.is_set():
                raise _Err(201, "Command rejected. SA is busy.")
            handler = self._handlers().get(name)
            if handler is None:
                raise _Err(200, f"Unsupported command {text!r}")
            body = handler(args, link)
            if body is not None:
                self._answer(link, f"ACK-300 {body}")
        except _Err as exc:
            self._answer(link, f"ERR-{exc.code} {exc.text}")

    def _handlers(self) -> dict[str, Any]:
        return {
            "?STAT": lambda a, link: "Instrument is connected",
            "?LSTA": self._lsta,
            "!LST": self._lst,
            "!MEAS_SINGLE_POINT": self._measure,
            "!CLERCL": lambda a, link: "READY",
            "SET_POWER_LOCK": self._power_lock,
            "!SET_ENV": self._set_env,
            "!SET_SMR": self._set_smr,
            "!FIND": self._find,
            "!MOVEXYZ": self._move,
            "?LOCK": self._lock_state,
            "!MODE": self._mode,
        }

    # ---- laser ------------------------------------------------------------------------------
    def _update_laser(self) -> None:
        with self._lock:
            if self.laser == "WARM" and self._warm_since is not None \
                    and self.cell.clock.now() - self._warm_since >= self.warmup_s:
                self.laser = "LON"
                self._pending_events.append("EVT-104 Laser warmed up")

    def _lsta(self, args: str | None, link: Link) -> str:
        if self.laser == "WARM":
            assert self._warm_since is not None
            left = max(0.0, self.warmup_s - (self.cell.clock.now() - self._warm_since))
            return f"WARM, {left:.2f} seconds"
        return self.laser

    def _lst(self, args: str | None, link: Link) -> str:
        if args == "0":
            self.laser = "LOFF"
            return "Tracker Interface Stopped: True"
        if args == "1":
            if self.laser == "LOFF":
                self.laser, self._warm_since = "WARM", self.cell.clock.now()
            return "Tracker Interface Started: True"
        if args == "2":
            self.laser = "LOFF"
            return "Tracker Interface Shut Down: True"
        raise _Err(200, f"Invalid input argument: {args}.")

    def _power_lock(self, args: str | None, link: Link) -> str:
        if args not in ("0", "1"):
            raise _Err(200, f"Invalid input argument: {args}.")
        return "READY"

    # ---- set-up ------------------------------------------------------------------------------
    def _set_env(self, args: str | None, link: Link) -> str:
        t, p, rh = _nums(args, 3)
        try:
            self.cell.tracker.set_environment(t, p, rh)
        except ValueError as exc:
            raise _Err(200, str(exc)) from None
        return "READY"

    def _set_smr(self, args: str | None, link: Link) -> str:
        if not args:
            raise _Err(200, "Expected a reflector name")
        setter = getattr(self.cell.tracker, "set_reflector", None)
        if setter is not None:
            try:
                setter(args)
            except ValueError as exc:
                raise _Err(306, str(exc)) from None
        return "READY"

    def _find(self, args: str | None, link: Link) -> str:
        x, y, z, r = _nums(args, 4)
        if not self._ready():
            raise _Err(338, f"Instrument not ready: laser {self.laser}")
        self._aim(np.array([x, y, z]))
        sim_sleep(self.cell, 1.5, self.stopping)
        if not self.cell.tracker.search(near_xyz_mm=np.array([x, y, z]), radius_mm=r):
            raise _Err(306, "Target not found")
        return "Target found"

    def _move(self, args: str | None, link: Link) -> str:
        x, y, z = _nums(args, 3)
        self._aim(np.array([x, y, z]))
        sim_sleep(self.cell, 0.5, self.stopping)
        return "READY"

    def _aim(self, xyz: np.ndarray) -> None:
        """The head turns towards ``xyz``: with monuments, a nest there comes into view."""
        aim = getattr(self.cell, "aim_head", None)
        if aim is not None and np.linalg.norm(xyz) > 0:
            aim(xyz)

    def _lock_state(self, args: str | None, link: Link) -> str:
        return {"locked": "LOCKED", "prediction": "PREDICTION"}.get(self.cell.tracker.lock_state(), "NONE")

    def _mode(self, args: str | None, link: Link) -> str:
        parts = (args or "").split(";")
        if len(parts) != 2 or parts[0] != "STAT" or not parts[1].isdigit():
            raise _Err(200, f"Expected STAT;<ms>, got {args!r}")
        self.measure_s = int(parts[1]) / 1000.0
        return "READY"

    def _ready(self) -> bool:
        return self.laser == "LON"

    # ---- measuring ---------------------------------------------------------------------------
    def _measure(self, args: str | None, link: Link) -> None:
        parts = (args or "").split(";")
        if len(parts) != 3 or not all(parts):
            raise _Err(200, f"Expected <collection>;<group>;<point>, got {args!r}")
        if not self._ready():
            raise _Err(338, f"T2SA not ready: Laser status {self.laser}. Should be 'LON'.")
        point = parts[2]
        self._halted.clear()
        duration = self.measure_s
        self._measuring.set()
        self._worker = threading.Thread(target=self._run_measurement, args=(link, point, duration),
                                        name="t2sa-mock-measure", daemon=True)
        self._worker.start()
        return None

    def _run_measurement(self, link: Link, point: str, duration: float) -> None:
        # Busy until the answer goes out, idle from then on: the flag is cleared just before the
        # answer's bytes are sent (not when this thread ends), so a client's next command, sent as
        # soon as it has read the answer, is never refused as busy because this thread had not yet
        # finished (a race that a loaded machine shows).
        try:
            try:
                reply = self._measurement_reply(point, duration)
            except Exception:
                log.exception("t2sa mock: measurement failed")
                reply = f"ERR-305 Measurement of {point} failed"
            if reply is not None:
                self._answer(link, reply, before_send=self._measuring.clear)
        finally:
            self._measuring.clear()

    def _measurement_reply(self, point: str, duration: float) -> str | None:
        sim_sleep(self.cell, duration, self.stopping)
        if self.stopping.is_set():
            return None
        if self._halted.is_set():
            return f"ERR-305 Measurement of {point} halted"
        r = self.cell.tracker.measure(duration)
        if r.status == "ok":
            stamp = _dt.datetime.now(_dt.UTC).strftime("%m/%d/%Y %H:%M:%S")
            x, y, z = (float(v) for v in r.xyz_mm)
            return (f"ACK-300 Single Point Measurement {point} result "
                    f"{x:.6f},{y:.6f},{z:.6f} {stamp} True")
        if r.status == "not_ready":
            return f"ERR-338 Instrument not ready: {getattr(r, 'message', '')}".rstrip()
        if r.status == "no_target":
            return f"ERR-306 Target not found for {point}"
        with self._lock:
            self._pending_events.append("EVT-343 Beam broken")
        return f"ERR-305 Measurement of {point} failed: beam broken"

    def join(self, timeout: float = 5.0) -> None:
        w = self._worker
        if w is not None:
            w.join(timeout)


class T2saServer(TcpLineServer):
    """The T2SA mock on TCP (127.0.0.1, port 0 unless given). ``.mock`` is the server logic."""

    def __init__(self, cell: Any, *, host: str = "127.0.0.1", port: int = 0, **options: Any) -> None:
        mock = T2saMock(cell, **options)
        super().__init__(mock, host=host, port=port, name="t2sa-mock")
        mock.stopping = self.stopping
        self.mock = mock

    def _stop(self) -> None:
        super()._stop()
        self.mock.join()

    @classmethod
    def from_table(cls, cell: Any, table: dict[str, Any], *, where: str = "[mock.t2sa]",
                   file: str | None = None, laser: str = "LOFF") -> T2saServer:
        """From a ``[mock.t2sa]`` table through the strict reader: an unknown key or a value of
        the wrong type is a ConfigError naming the table and the key. ``laser``: the default of
        the table's ``laser`` key."""
        r = Reader(table, where, file)
        host = r.string("host", "127.0.0.1")
        port = r.integer("port", 0, min=0)
        options = {
            "laser": r.choice("laser", laser, ("LOFF", "LON")),
            "warmup_s": r.number("warmup_s", 60.0, min=0.0),
            "default_measure_s": r.number("default_measure_s", 1.0, min=0.0, min_open=True),
            "slew_rad_s": r.number("slew_rad_s", 3.0, min=0.0, min_open=True),
            "event_every": r.integer("event_every", 0, min=0),
        }
        r.done()
        return cls(cell, host=host, port=port, **options)


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): a T2SA tracker on loopback TCP;
    ``table`` (``[mock.t2sa]``) holds the :class:`T2saMock` options (and host/port). Started on
    its own from the command line, the laser is on (warmed up) unless the table says otherwise."""
    from robcal.mocks.serve import RunningMock

    srv = T2saServer.from_table(cell, table, where=request.where, file=request.file,
                                laser="LON" if request.standalone else "LOFF")
    srv.start()
    return RunningMock(address={"url": srv.url}, driver_options={"url": srv.url}, close=srv.stop,
                       text=srv.url, check=srv.check, device=srv)
