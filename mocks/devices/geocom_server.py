"""A protocol-level Leica GeoCOM instrument (robotic total station) backed by the simulated cell.

Why one module of ~760 lines: it is one instrument. The RPC table, its handlers, the EDM and
ATR state machines and the fault hooks all read and write the same instrument state under one
lock, and the table is easier to check against the manual in one place; the parts that are not
the instrument (the line servers, the pacing) are already in :mod:`robcal.mocks.devices._serving`.

It shares no code with ``robcal.drivers``: the line grammar, the CRC and the value formats are
implemented here a second time from the documents (TPS1200 GeoCOM
manual), and both sides are checked against ``tests/golden/geocom/``.

Behaviour (after the manual):

* strict syntax: no blanks, every parameter present; a line that is not GeoCOM is answered
  ``%R1P,3094,0:0``; wrong parameter count or malformed numbers ``<strict_code>`` (3080) in
  RC_COM; an unknown RPC 3081 in RC_COM; out-of-range values RC 2 (IVPARAM);
* TrId echoed (0 when absent; above 32767 as the signed 16-bit overflow, as geocompy observed);
* CRC-16/ARC checked when a request carries one (3101 on mismatch) and then emitted in the
  reply; ``crc_supported=False`` answers such requests 3110;
* doubles printed with the COM_SetDoublePrecision decimals (default ``precision``);
* EDM: ``TMC_DoMeasure`` starts a measurement that takes the program's time on the cell's
  clock; a second start while it runs is 1293 TMC_BUSY; ``TMC_GetSimpleMea`` waits at most
  ``waitTime`` for it and answers 1285 (angles, distance 0) if it is not done;
  the distance stays valid until the next DoMeasure or CLEAR;
* values present on warnings and angle-only codes (1283, 1284, 1285); ``values_on_error``
  zero-fills them on hard errors (1292) or omits them;
* ATR / lock state machine: AUS user states, AUT_FineAdjust / AUT_Search / AUT_LockIn,
  MOT_ReadLockStatus following the cell's lock state; slewing at ``slew_rad_s`` on the cell
  clock.

Faults, taken from ``cell.faults`` for target ``"tracker"`` (never through the protocol):

=============  ==================================================================================
beam_break     the EDM result (or LockIn) fails: 1285 with angles and no distance; lock → out
no_target      ATR calls answer 8710 AUT_NO_TARGET, the EDM 1292 TMC_DIST_ERROR
busy           the request is answered 1293 TMC_BUSY (TMC RPCs) or 13 SYSBUSY
late_reply     the reply is held back ``delay_s`` simulated seconds (default 30)
garble         the reply line is corrupted so that it still looks valid: one digit of a value
               is changed (``mode="digit"``, default; only the CRC can tell), or junk bytes
               are inserted (``mode="junk"``, not valid GeoCOM)
truncate       the reply line is cut (at ``keep`` characters, default half, always at least one
               character short), terminator kept
bad_crc        a CRC'd reply carries a wrong CRC; without CRC the request is answered 3101
disconnect     the connection is closed instead of replying (a pty line loses the reply)
asleep         the instrument sleeps: the next request wakes it and is answered 3108; while a
               time-window fault is active every request is answered 3108
=============  ==================================================================================
"""

from __future__ import annotations

import logging
import math
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robcal.geometry import atmospheric_ppm, polar_to_xyz, xyz_to_polar
from robcal.mocks.devices._serving import Link, PtyLineServer, TcpLineServer, sim_sleep
from robcal.tomlcheck import Reader

log = logging.getLogger(__name__)

TARGET = "tracker"


# ---- CRC-16/ARC, bit by bit (the driver uses a table: independent on purpose) -------------------
def crc16(text: str) -> int:
    crc = 0
    for byte in text.encode("latin-1"):
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


_REQ = re.compile(r"%R1Q,(?P<rpc>[0-9]+)(?:,(?P<trid>[0-9]+)(?:,(?P<crc>[0-9]+))?)?:(?P<params>.*)")
_NUM = re.compile(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")
_INT = re.compile(r"-?(?:0[xX][0-9a-fA-F]+|[0-9]+)")


class _BadRequest(Exception):
    """Malformed request: answered with ``code`` in RC_COM."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class _Rc(Exception):
    """A procedure return code (RC) with optional values to send along."""

    def __init__(self, rc: int, values: list[str] | None = None) -> None:
        super().__init__(rc)
        self.rc = rc
        self.values = values or []


def _as_int(tok: str) -> int:
    if not _INT.fullmatch(tok):
        raise _BadRequest(3080)
    neg = tok.startswith("-")
    body = tok.lstrip("-")
    v = int(body, 16) if body.lower().startswith("0x") else int(body)
    return -v if neg else v


def _as_float(tok: str) -> float:
    if not _NUM.fullmatch(tok):
        raise _BadRequest(3080)
    v = float(tok)
    if not math.isfinite(v):
        raise _BadRequest(3080)
    return v


def _as_bool(tok: str) -> bool:
    if tok not in ("0", "1"):
        raise _BadRequest(3080)
    return tok == "1"


def _angle_between(hz1: float, v1: float, hz2: float, v2: float) -> float:
    a = polar_to_xyz(hz1, v1, 1.0)
    b = polar_to_xyz(hz2, v2, 1.0)
    return float(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def _change_a_digit(body: bytes) -> bytes:
    """The reply with one digit of its last value changed (the line still parses: a corrupted
    transmission only the CRC reveals). A reply without a digit after the ':' is returned with
    its return code's last digit changed."""
    colon = body.find(b":")
    idx = [i for i in range(colon + 1, len(body)) if chr(body[i]).isdigit()]
    i = idx[-1] if idx else colon - 1
    d = body[i] - ord("0")
    return body[:i] + bytes([ord("0") + (d + 5) % 10]) + body[i + 1:]


def _rh_from_wet_bulb(t_c: float, tw_c: float, p_hpa: float) -> float:
    """Relative humidity (%) from a psychrometer (Magnus saturation pressure, γ = 6.6e-4/K)."""
    def es(t: float) -> float:
        return 6.112 * math.exp(17.62 * t / (243.12 + t))

    e = es(tw_c) - 6.6e-4 * (1 + 0.00115 * tw_c) * p_hpa * (t_c - tw_c)
    return max(0.0, min(100.0, 100.0 * e / es(t_c)))


#: Leica prism constants (mm) by BAP_PRISMTYPE.
PRISM_CONSTANT_MM = {0: 0.0, 1: 17.5, 2: 34.4, 3: 23.1, 4: 0.0, 5: 0.0, 6: 0.0, 7: 30.0, 8: 0.0,
                     9: 0.0, 10: 34.4}
#: EDM time per BAP_USER_MEASPRG (simulated s).
EDM_TIME_S = {0: 1.5, 1: 0.8, 2: 1.5, 3: 1.5, 4: 0.3, 5: 0.15, 6: 0.3, 7: 3.0, 8: 3.0, 9: 3.0,
              10: 0.3, 11: 2.4}


@dataclass
class _Edm:
    started_at: float | None = None
    done_at: float = 0.0
    duration_s: float = 0.0
    result: tuple[int, float, float, float] | None = None  # rc, hz, v, d_m


@dataclass
class GeoComState:
    """The instrument's settings and state (shared by every connection)."""

    precision: int = 7
    atr: bool = True
    lock_mode: bool = False
    locked: bool = False
    hz: float = 0.0
    v: float = math.pi / 2
    aimed: bool = False
    prism: int = 0
    meas_prg: int = 0
    incline_switch: bool = True
    lam_m: float = 6.58e-7
    pressure_hpa: float = 1013.25
    dry_c: float = 20.0
    wet_c: float = 13.8
    ppm_direct: float | None = None
    asleep: bool = False
    edm: _Edm = field(default_factory=_Edm)


class GeoComMock:
    """The GeoCOM instrument logic; serve it with :class:`GeoComServer` (TCP) or
    :class:`GeoComPtyServer` (a pseudo-terminal). ``cell`` is a :class:`robcal.mocks.cell.world.Cell`
    (or anything with the same API)."""

    def __init__(self, cell: Any, *, precision: int = 7, crc_supported: bool = True,
                 values_on_error: bool = True, strict_code: int = 3080, aut_licence: bool = True,
                 name: str = "TS60", serial: int = 1907113, geocom_version: tuple[int, int, int] = (1, 60, 0),
                 firmware: tuple[int, int, int] = (7, 0, 2), edm_time_scale: float = 1.0,
                 slew_rad_s: float = 1.5, atr_field_rad: float = 0.016, edm_beam_rad: float = 0.003,
                 signed_trid_wrap: bool = True, stopping: threading.Event | None = None) -> None:
        self.cell = cell
        self.crc_supported = crc_supported
        self.values_on_error = values_on_error
        self.strict_code = strict_code
        self.aut_licence = aut_licence
        self.name = name
        self.serial = serial
        self.geocom_version = geocom_version
        self.firmware = firmware
        self.edm_time_scale = edm_time_scale
        self.slew_rad_s = slew_rad_s
        self.atr_field_rad = atr_field_rad
        self.edm_beam_rad = edm_beam_rad
        self.signed_trid_wrap = signed_trid_wrap
        self.stopping = stopping or threading.Event()
        self.state = GeoComState(precision=precision)
        self.transcript: list[tuple[float, str, str]] = []
        #: (fault kind, reply as it would have been, reply as sent) for every garble/truncate
        self.faults_applied: list[tuple[str, bytes, bytes]] = []
        self._lock = threading.Lock()
        self._aim_at_reflector()
        self._handlers: dict[int, tuple[str, Callable[..., list[str]]]] = {
            0: ("", lambda: []),
            107: ("l", self._set_precision),
            108: ("", lambda: [str(self.state.precision)]),
            110: ("", lambda: [str(v) for v in self.geocom_version]),
            5034: ("", lambda: [str(v) for v in self.firmware]),
            5003: ("", lambda: [str(self.serial)]),
            5004: ("", lambda: [self._string(self.name)]),
            5011: ("", lambda: [str(round(self.cell.tracker.environment.temperature_c))
                                if hasattr(self.cell.tracker.environment, "temperature_c") else "20"]),
            2028: ("dddd", self._set_atm),
            2029: ("", lambda: [self._d(self.state.lam_m), self._d(self.state.pressure_hpa),
                                self._d(self.state.dry_c), self._d(self.state.wet_c)]),
            2148: ("d", self._set_ppm),
            2151: ("", lambda: [self._d(self._ppm())]),
            17008: ("l", self._set_prism),
            17009: ("", lambda: [str(self.state.prism)]),
            2023: ("", lambda: [self._d(PRISM_CONSTANT_MM[self.state.prism] / 1000.0)]),
            17019: ("l", self._set_meas_prg),
            17018: ("", lambda: [str(self.state.meas_prg)]),
            18005: ("l", self._set_atr),
            18006: ("", lambda: [str(int(self.state.atr))]),
            18007: ("l", self._set_lock_mode),
            18008: ("", lambda: [str(int(self.state.lock_mode))]),
            2006: ("l", self._set_incline),
            2007: ("", lambda: [str(int(self.state.incline_switch))]),
            9027: ("ddllb", self._make_positioning),
            9037: ("ddb", self._fine_adjust),
            9029: ("ddb", self._search),
            9013: ("", self._lock_in),
            6021: ("", self._lock_status),
            2008: ("ll", self._do_measure),
            2108: ("ll", self._simple_mea),
            2082: ("ll", self._coordinate),
            2107: ("l", self._angle5),
            2026: ("", lambda: ["1" if self.state.v > math.pi else "0"]),
        }

    # ---- formatting -----------------------------------------------------------------------
    def _d(self, value: float) -> str:
        return f"{value:.{self.state.precision}f}"

    @staticmethod
    def _string(value: str) -> str:
        return '"' + "".join(ch if 32 <= ord(ch) < 127 and ch not in '"\\' else f"\\x{ord(ch):02X}"
                             for ch in value) + '"'

    # ---- the line loop --------------------------------------------------------------------
    def handle(self, line: bytes, link: Link) -> None:
        """One received line (terminator stripped)."""
        text = line.decode("latin-1")
        if text.startswith("\n"):
            text = text[1:]
        if text == "" or text.strip("\r\n") == "":
            return  # a lone LF clears the receive buffer; nothing to answer
        now = self.cell.clock.now()
        self.transcript.append((now, "rx", text))
        if not self._lock.acquire(blocking=False):  # another client's long operation is running
            m = _REQ.fullmatch(text)
            trid = int(m.group("trid")) if m and m.group("trid") else 0
            self._send(link, self._reply(0, trid, 13, [], m is not None and bool(m.group("crc"))))
            return
        try:
            self._handle_locked(text, link)
        finally:
            self._lock.release()

    def _handle_locked(self, text: str, link: Link) -> None:
        faults = self.cell.faults
        m = _REQ.fullmatch(text)
        if m is None:
            self._send(link, self._reply(3094, 0, 0, [], False))
            return
        rpc = int(m.group("rpc"))
        trid = int(m.group("trid")) if m.group("trid") is not None else 0
        has_crc = m.group("crc") is not None
        if self.signed_trid_wrap and trid > 32767:
            trid = (trid + 32768) % 65536 - 32768
        # the instrument's own state first: asleep / connection
        if faults.take(TARGET, "disconnect") is not None:
            log.info("geocom mock: fault disconnect")
            link.close()
            return
        if self.state.asleep or faults.take(TARGET, "asleep") is not None:
            self.state.asleep = False
            sim_sleep(self.cell, 0.5, self.stopping)  # waking up
            self._send(link, self._reply(3108, trid, 0, [], has_crc and self.crc_supported))
            return
        if faults.active(TARGET, "asleep") is not None:
            self._send(link, self._reply(3108, trid, 0, [], has_crc and self.crc_supported))
            return
        if has_crc:
            if not self.crc_supported:
                self._send(link, self._reply(3110, trid, 0, [], False))
                return
            start, end = m.span("crc")
            if crc16(text[: start - 1] + text[end:]) != int(m.group("crc")):
                self._send(link, self._reply(3101, trid, 0, [], True))
                return
        bad_crc = faults.take(TARGET, "bad_crc")
        if bad_crc is not None and not has_crc:
            self._send(link, self._reply(3101, trid, 0, [], False))
            return
        if " " in text or "\t" in text:
            self._send(link, self._reply(self.strict_code, trid, 0, [], has_crc))
            return
        entry = self._handlers.get(rpc)
        if entry is None:
            self._send(link, self._reply(3081, trid, 0, [], has_crc))
            return
        if faults.take(TARGET, "busy") is not None:
            self._send(link, self._reply(0, trid, 1293 if 2000 <= rpc < 3000 else 13, [], has_crc))
            return
        kinds, fn = entry
        params = m.group("params")
        tokens = params.split(",") if params != "" else []
        try:
            if len(tokens) != len(kinds):
                raise _BadRequest(self.strict_code)
            args = [_as_float(t) if k == "d" else _as_bool(t) if k == "b" else _as_int(t)
                    for k, t in zip(kinds, tokens, strict=True)]
            if rpc in (9027, 9037, 9029, 9013) and not self.aut_licence:
                raise _Rc(27)
            rc, values = 0, fn(*args)
        except _BadRequest as exc:
            self._send(link, self._reply(exc.code, trid, 0, [], has_crc))
            return
        except _Rc as exc:
            rc, values = exc.rc, exc.values
        reply = self._reply(0, trid, rc, values, has_crc, corrupt_crc=bad_crc is not None)
        late = faults.take(TARGET, "late_reply")
        if late is not None:
            delay = float(getattr(late, "params", {}).get("delay_s", 30.0))
            log.info("geocom mock: holding the reply %.3g s (late_reply)", delay)
            sim_sleep(self.cell, delay, self.stopping)
        garble = faults.take(TARGET, "garble")
        if garble is not None:
            before = reply
            body = reply[:-2]
            if getattr(garble, "params", {}).get("mode", "digit") == "junk":
                cut = max(1, len(body) // 3)
                reply = body[:cut] + b"#\xff~" + body[cut + 2:] + b"\r\n"
            else:
                reply = _change_a_digit(body) + b"\r\n"
            self.faults_applied.append(("garble", before, reply))
        trunc = faults.take(TARGET, "truncate")
        if trunc is not None:
            before = reply
            body = reply[:-2]
            keep = int(getattr(trunc, "params", {}).get("keep", len(body) // 2))
            reply = body[:max(0, min(keep, len(body) - 1))] + b"\r\n"
            self.faults_applied.append(("truncate", before, reply))
        self._send(link, reply)

    def _send(self, link: Link, data: bytes) -> None:
        self.transcript.append((self.cell.clock.now(), "tx", data.decode("latin-1").rstrip("\r\n")))
        link.send(data)

    def _reply(self, com_rc: int, trid: int, rc: int, values: list[str], crc: bool,
               corrupt_crc: bool = False) -> bytes:
        body = ":" + ",".join([str(rc), *values])
        head = f"%R1P,{com_rc},{trid}"
        if crc:
            c = crc16(head + body)
            if corrupt_crc:
                c = (c + 1) % 65536
            head += f",{c}"
        return (head + body + "\r\n").encode("latin-1")

    # ---- truth helpers --------------------------------------------------------------------
    def _reflector(self) -> np.ndarray | None:
        try:
            p = np.asarray(self.cell.reflector_true_tracker_mm(), dtype=float).reshape(3)
        except Exception:  # no reflector in the cell
            return None
        return p if np.all(np.isfinite(p)) and np.linalg.norm(p) > 0 else None

    def _aim_at_reflector(self) -> None:
        p = self._reflector()
        if p is not None:
            self.state.hz, self.state.v, _ = xyz_to_polar(p)
            self.state.aimed = True

    def _offset_rad(self) -> float:
        p = self._reflector()
        if p is None:
            return math.inf
        hz, v, _ = xyz_to_polar(p)
        return _angle_between(self.state.hz, self.state.v, hz, v)

    def _fault(self, kind: str) -> Any:
        f = self.cell.faults.take(TARGET, kind)
        return f if f is not None else self.cell.faults.active(TARGET, kind)

    def _slew_to(self, hz: float, v: float) -> None:
        dhz = abs((hz - self.state.hz + math.pi) % (2 * math.pi) - math.pi)
        dv = abs(v - self.state.v)
        sim_sleep(self.cell, max(dhz, dv) / self.slew_rad_s + 0.2, self.stopping)
        self.state.hz, self.state.v = hz % (2 * math.pi), v

    def _track(self) -> None:
        """While locked, the head follows the reflector (as long as the cell says locked)."""
        if self.state.locked:
            st = self.cell.tracker.lock_state()
            if st == "locked":
                self._aim_at_reflector()
            elif st == "none":
                self.state.locked = False
                self.state.aimed = False
        elif self.state.aimed and self._offset_rad() > 1e-6:
            self.state.aimed = False  # the reflector moved away from the cross-hair

    def _atr_find(self, half_window_rad: float) -> bool:
        """ATR: is the reflector visible within the window around the head direction?"""
        if self._fault("no_target") is not None:
            return False
        p = self._reflector()
        if p is None or self._offset_rad() > max(half_window_rad, self.atr_field_rad):
            return False
        try:
            return bool(self.cell.tracker.search(near_xyz_mm=p, radius_mm=50.0))
        except TypeError:
            return bool(self.cell.tracker.search(p, 50.0))

    # ---- RPCs -----------------------------------------------------------------------------
    def _set_precision(self, n: int) -> list[str]:
        if not 0 <= n <= 15:
            raise _Rc(2)
        self.state.precision = n
        return []

    def _set_atm(self, lam: float, p: float, dry: float, wet: float) -> list[str]:
        if not (400.0 <= p <= 1200.0 and -40.0 <= dry <= 70.0 and wet <= dry + 1e-9 and lam > 0):
            raise _Rc(2)
        st = self.state
        st.lam_m, st.pressure_hpa, st.dry_c, st.wet_c, st.ppm_direct = lam, p, dry, wet, None
        self.cell.tracker.set_environment(dry, p, _rh_from_wet_bulb(dry, wet, p))
        return []

    def _set_ppm(self, ppm: float) -> list[str]:
        if not -1000.0 <= ppm <= 1000.0:
            raise _Rc(2)
        self.state.ppm_direct = ppm
        return []

    def _ppm(self) -> float:
        st = self.state
        if st.ppm_direct is not None:
            return st.ppm_direct
        return atmospheric_ppm(st.dry_c, st.pressure_hpa, _rh_from_wet_bulb(st.dry_c, st.wet_c,
                                                                                st.pressure_hpa))

    def _set_prism(self, prism: int) -> list[str]:
        if prism not in PRISM_CONSTANT_MM or prism in (4, 5, 6):
            raise _Rc(2)
        self.state.prism = prism
        return []

    def _set_meas_prg(self, prg: int) -> list[str]:
        if prg not in EDM_TIME_S:
            raise _Rc(2)
        self.state.meas_prg = prg
        return []

    def _set_atr(self, on: int) -> list[str]:
        if on not in (0, 1):
            raise _Rc(2)
        self.state.atr = bool(on)
        return []

    def _set_lock_mode(self, on: int) -> list[str]:
        if on not in (0, 1):
            raise _Rc(2)
        self.state.lock_mode = bool(on)
        if not on:
            self.state.locked = False
        return []

    def _set_incline(self, on: int) -> list[str]:
        if on not in (0, 1):
            raise _Rc(2)
        self.state.incline_switch = bool(on)
        return []

    def _make_positioning(self, hz: float, v: float, pos_mode: int, atr_mode: int, _d: bool) -> list[str]:
        if pos_mode not in (0, 1) or atr_mode not in (0, 1) or not 0 <= v <= 2 * math.pi:
            raise _Rc(2)
        self.state.locked = False
        self._slew_to(hz, v)
        self.state.aimed = False
        aim = getattr(self.cell, "aim_head", None)
        if aim is not None:  # with monuments, pointing at a nest brings its reflector into view
            aim(polar_to_xyz(hz, v, 1000.0))
        if atr_mode == 1:
            if not self.state.atr:
                raise _Rc(8714)
            if not self._atr_find(self.atr_field_rad):
                raise _Rc(8710)
            sim_sleep(self.cell, 0.5, self.stopping)
            self._aim_at_reflector()
        return []

    def _fine_adjust(self, whz: float, wv: float, _d: bool) -> list[str]:
        if whz <= 0 or wv <= 0:
            raise _Rc(2)
        if not self.state.atr:
            raise _Rc(8714)
        self._track()
        sim_sleep(self.cell, 1.0, self.stopping)
        if not self._atr_find(max(whz, wv) / 2):
            raise _Rc(8710)
        self._aim_at_reflector()
        return []

    def _search(self, hz_area: float, v_area: float, _d: bool) -> list[str]:
        if hz_area <= 0 or v_area <= 0:
            raise _Rc(2)
        sim_sleep(self.cell, 2.0 + 10.0 * hz_area * v_area, self.stopping)
        if not self._atr_find(max(hz_area, v_area) / 2):
            raise _Rc(8710)
        p = self._reflector()
        assert p is not None
        hz, v, _ = xyz_to_polar(p)
        self.state.hz, self.state.v = hz, v + 0.3 * self.atr_field_rad  # near, not on, the target
        self.state.aimed = False
        return []

    def _lock_in(self) -> list[str]:
        if not self.state.lock_mode:
            raise _Rc(8714)
        self._track()
        if not self.state.aimed:
            raise _Rc(8725)
        if self._fault("beam_break") is not None or self._fault("no_target") is not None:
            raise _Rc(8710)
        self.state.locked = True
        return []

    def _lock_status(self) -> list[str]:
        if not self.state.locked:
            return ["0"]
        if self._fault("beam_break") is not None:
            self.state.locked = self.state.aimed = False
            return ["0"]
        st = self.cell.tracker.lock_state()
        self._track()
        return ["1" if st == "locked" else "2" if st == "prediction" else "0"]

    def _edm_running(self) -> bool:
        e = self.state.edm
        return e.started_at is not None and e.result is None and self.cell.clock.now() < e.done_at

    def _do_measure(self, cmd: int, mode: int) -> list[str]:
        if mode not in (0, 1, 2) or cmd not in (0, 1, 3, 4, 6, 8, 10, 11):
            raise _Rc(2)
        if cmd in (0, 3):  # STOP / CLEAR
            self.state.edm = _Edm()
            return []
        if self._edm_running():
            raise _Rc(1293)
        self._track()
        duration = EDM_TIME_S[self.state.meas_prg] * self.edm_time_scale
        now = self.cell.clock.now()
        self.state.edm = _Edm(started_at=now, done_at=now + duration, duration_s=duration)
        return []

    def _edm_result(self) -> tuple[int, float, float, float]:
        """(rc, Hz, V, d_m) of the finished EDM measurement, computed once."""
        e = self.state.edm
        if e.result is not None:
            return e.result
        st = self.state
        if self._fault("beam_break") is not None:
            st.locked = st.aimed = False
            e.result = (1285, st.hz, st.v, 0.0)
            return e.result
        if self._fault("no_target") is not None:
            e.result = (1292, st.hz, st.v, 0.0)
            return e.result
        self._track()
        if not st.aimed and self._offset_rad() > self.edm_beam_rad:
            e.result = (1292, st.hz, st.v, 0.0)  # nothing in the beam
            return e.result
        reading = self.cell.tracker.measure(e.duration_s)
        status = getattr(reading, "status", "ok")
        if status == "beam_broken":
            st.locked = st.aimed = False
            e.result = (1285, st.hz, st.v, 0.0)
            return e.result
        if status == "no_target":
            e.result = (1292, st.hz, st.v, 0.0)
            return e.result
        hz, v, d_mm = xyz_to_polar(np.asarray(reading.xyz_mm, dtype=float))
        d_mm += PRISM_CONSTANT_MM[st.prism] - PRISM_CONSTANT_MM[0]
        if st.ppm_direct is not None:  # a ppm set directly overrides the weather-derived one
            d_mm *= 1.0 + (st.ppm_direct - self._ppm_weather()) * 1e-6
        if not st.aimed:
            hz, v = st.hz, st.v  # the cross-hair, not the reflector centre
        rc = 0
        if status == "not_ready" or not self._warm():
            rc = 1284  # accuracy not guaranteed (warming up); values present
        elif not st.incline_switch:
            rc = 1283  # not fully corrected; values present
        e.result = (rc, hz, v, d_mm / 1000.0)
        return e.result

    def _ppm_weather(self) -> float:
        st = self.state
        return atmospheric_ppm(st.dry_c, st.pressure_hpa,
                                 _rh_from_wet_bulb(st.dry_c, st.wet_c, st.pressure_hpa))

    def _warm(self) -> bool:
        try:
            return bool(self.cell.tracker.warmed_up())
        except AttributeError:
            return True

    def _wait_edm(self, wait_ms: int) -> tuple[int, float, float, float]:
        if wait_ms < 0:
            raise _Rc(2)
        e = self.state.edm
        if e.started_at is None:
            self._track()
            return (1285, self.state.hz, self.state.v, 0.0)
        left = e.done_at - self.cell.clock.now()
        if left > 0:
            sim_sleep(self.cell, min(left, wait_ms / 1000.0), self.stopping)
        if self.cell.clock.now() < e.done_at:
            return (1285, self.state.hz, self.state.v, 0.0)
        return self._edm_result()

    def _values_for(self, rc: int, values: list[str]) -> list[str]:
        if rc in (0, 1283, 1284, 1285, 1288, 1289) or self.values_on_error:
            return values
        return []

    def _simple_mea(self, wait_ms: int, mode: int) -> list[str]:
        if mode not in (0, 1, 2):
            raise _Rc(2)
        rc, hz, v, d = self._wait_edm(wait_ms)
        values = [self._d(hz), self._d(v), self._d(d)]
        if rc:
            raise _Rc(rc, self._values_for(rc, values))
        return values

    def _coordinate(self, wait_ms: int, mode: int) -> list[str]:
        if mode not in (0, 1, 2):
            raise _Rc(2)
        rc, hz, v, d = self._wait_edm(wait_ms)
        e, n, h = d * math.sin(v) * math.sin(hz), d * math.sin(v) * math.cos(hz), d * math.cos(v)
        t_ms = str(int(self.cell.clock.now() * 1000) % 2**31)
        values = [self._d(e), self._d(n), self._d(h), t_ms, self._d(e), self._d(n), self._d(h), t_ms]
        if rc == 1285:
            raise _Rc(rc, self._values_for(1292, ["0"] * 8))  # no coordinates without a distance
        if rc:
            raise _Rc(rc, self._values_for(rc, values))
        return values

    def _angle5(self, mode: int) -> list[str]:
        if mode not in (0, 1, 2):
            raise _Rc(2)
        self._track()
        return [self._d(self.state.hz), self._d(self.state.v)]


def _read_geocom_options(r: Reader) -> dict[str, Any]:
    """The :class:`GeoComMock` keyword options of a ``[mock.geocom]`` table (defaults: the
    constructor's)."""
    def triple(key: str, default: tuple[int, int, int]) -> tuple[int, int, int]:
        v = r.vector(key, 3, default, what="integers",
                     check=lambda a: None if all(x == int(x) >= 0 for x in a) else "expected integers >= 0")
        assert v is not None
        a, b, c = (int(x) for x in v)
        return a, b, c

    return {
        "precision": r.integer("precision", 7, min=0),
        "crc_supported": r.boolean("crc_supported", True),
        "values_on_error": r.boolean("values_on_error", True),
        "strict_code": r.integer("strict_code", 3080, min=0),
        "aut_licence": r.boolean("aut_licence", True),
        "name": r.string("name", "TS60"),
        "serial": r.integer("serial", 1907113, min=0),
        "geocom_version": triple("geocom_version", (1, 60, 0)),
        "firmware": triple("firmware", (7, 0, 2)),
        "edm_time_scale": r.number("edm_time_scale", 1.0, min=0.0, min_open=True),
        "slew_rad_s": r.number("slew_rad_s", 1.5, min=0.0, min_open=True),
        "atr_field_rad": r.number("atr_field_rad", 0.016, min=0.0, min_open=True),
        "edm_beam_rad": r.number("edm_beam_rad", 0.003, min=0.0, min_open=True),
        "signed_trid_wrap": r.boolean("signed_trid_wrap", True),
    }


class GeoComServer(TcpLineServer):
    """The GeoCOM mock on TCP (127.0.0.1, port 0 unless given). ``.mock`` is the instrument."""

    def __init__(self, cell: Any, *, host: str = "127.0.0.1", port: int = 0, **options: Any) -> None:
        mock = GeoComMock(cell, **options)
        super().__init__(mock, host=host, port=port, name="geocom-mock")
        mock.stopping = self.stopping
        self.mock = mock

    @classmethod
    def from_table(cls, cell: Any, table: dict[str, Any], *, where: str = "[mock.geocom]",
                   file: str | None = None) -> GeoComServer:
        """From a ``[mock.geocom]`` table through the strict reader: an unknown key or a value
        of the wrong type is a ConfigError naming the table and the key."""
        r = Reader(table, where, file)
        host = r.string("host", "127.0.0.1")
        port = r.integer("port", 0, min=0)
        options = _read_geocom_options(r)
        r.done()
        return cls(cell, host=host, port=port, **options)


class GeoComPtyServer(PtyLineServer):
    """The GeoCOM mock on a pseudo-terminal; ``url`` is the slave device path. Bytes are paced
    at ``baudrate`` (10 bits per byte) on the cell's clock."""

    def __init__(self, cell: Any, *, baudrate: int = 19200, **options: Any) -> None:
        mock = GeoComMock(cell, **options)
        super().__init__(mock, cell, baudrate=baudrate, name="geocom-pty")
        mock.stopping = self.stopping
        self.mock = mock


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): a GeoCOM instrument on loopback
    TCP; ``table`` (``[mock.geocom]``) holds the :class:`GeoComMock` options (and host/port)."""
    from robcal.mocks.serve import RunningMock

    srv = GeoComServer.from_table(cell, table, where=request.where, file=request.file)
    srv.start()
    return RunningMock(address={"url": srv.url}, driver_options={"url": srv.url}, close=srv.stop,
                       text=srv.url, check=srv.check, device=srv)
