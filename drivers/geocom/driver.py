"""GeoComTracker: a Leica GeoCOM instrument (robotic total station) behind the Tracker API.

Why one module of ~510 lines: one class, the Tracker side of one GeoCOM link: the request
discipline (one request in flight, TrId, CRC, retries), the handshake and the measurement all
run through the same exchange; the wire format is .codec, the RPCs .catalogue, the return
codes .codes.

Link discipline (GeoCOM manual §2.2, App. B-2):

* on connect: open the stream, send a lone LF, flush whatever the instrument had queued, then
  ``COM_NullProc`` with retries; negotiate the CRC (``crc = "auto"``) and the double precision
  (``COM_SetDoublePrecision`` then ``COM_GetDoublePrecision``);
* exactly one request in flight; every request carries a transaction id (1..``trid_max``);
  a reply whose TrId differs (a late answer to a request that already timed out) is logged and
  discarded, and reading continues until the deadline: the link resynchronises by itself;
* a reply that does not decode (garbled, truncated, CRC mismatch) or a ``3101`` (the
  instrument saw a bad CRC) is retried ``retries`` times with a fresh TrId after flushing;
* busy codes are retried ``busy_retries`` times with a back-off, then :class:`BusyError`;
* ``3108``/``3109`` (asleep/off): one wake-up (a lone LF) and one retry, then
  :class:`NotReadyError`;
* a dropped link: with ``reconnect = true`` one re-open (LF + flush) and one retry of the
  request, then :class:`ConnectionLostError`.

Measurement: ``TMC_DoMeasure(DEF_DIST)`` then ``TMC_GetSimpleMea(waitTime)``. GetSimpleMea
returns the raw Hz, V and slope distance, which do not depend on the station, orientation and
height settings an operator may have left on the instrument (``TMC_GetCoordinate`` does); the
driver converts to the tracker frame itself: x = d·sinV·sinHz (E), y = d·sinV·cosHz (N),
z = d·cosV (H). Return codes 1283/1284 are accepted as warnings; 1285/1288/1289 (angles only)
and every other code raise. The stored distance is cleared (``TMC_DoMeasure(CLEAR)``) after it
was read, so a later read can never return it again.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.geocom import codes
from robcal.drivers.geocom.catalogue import (
    BY_NAME,
    CATALOGUE,
    DATA_CODES,
    AtrMode,
    Family,
    IncMode,
    LockStatus,
    MeasurePrg,
    OnOff,
    PosMode,
    PrismType,
    Rpc,
    UserMeasPrg,
)
from robcal.drivers.geocom.codec import Reply, decode_reply, decode_values, encode_request
from robcal.drivers.options import check_numbers, non_negative, options_from_table, positive
from robcal.drivers.tracker import (
    Environment,
    LockState,
    Measurement,
    Reflector,
    Tracker,
    TrackerIdentity,
)
from robcal.drivers.transport import LineStream
from robcal.errors import (
    BusyError,
    ConfigError,
    ConnectionLostError,
    DeviceTimeoutError,
    LicenceError,
    NoTargetError,
    NotReadyError,
    ProtocolError,
    RobcalError,
)
from robcal.geometry import polar_to_xyz, xyz_to_polar

log = logging.getLogger(__name__)

#: Wavelength used when the instrument does not report one (m); only ever written back.
DEFAULT_LAMBDA_M = 6.58e-7


@dataclass(frozen=True)
class GeoComOptions:
    """The ``[tracker]`` options of ``driver = "geocom"``. Times in wall seconds unless named."""

    url: str
    baudrate: int = 19200
    timeout_s: float = positive(15.0)          # per request, on top of any instrument waitTime
    connect_timeout_s: float = positive(3.0)   # per COM_NullProc attempt during connect
    connect_attempts: int = non_negative(3)
    crc: str = "auto"                          # "auto" | "on" | "off"
    precision: int = 15                        # decimals requested with COM_SetDoublePrecision
    trid_max: int = 32767                      # TrIds run 1..trid_max (geocompy: instruments overflow above)
    family: str = "TPS1200"                    # oldest RPC family the instrument supports
    prism: str = "ROUND"                       # BAP_PRISMTYPE member set on connect
    meas_prg: str = ""                         # BAP_USER_MEASPRG member set on connect ("" = leave)
    atr: bool = True                           # AUS_SetUserAtrState on connect
    lock: bool = False                         # AUS_SetUserLockState on connect; LockIn after search
    inc_mode: str = "AUTO_INC"                 # TMC_INCLINE_PRG for measurements
    wait_ms: int = non_negative(5000)          # TMC_GetSimpleMea waitTime (instrument ms)
    search_window_rad: float = positive(0.05)  # AUT_FineAdjust window when no guess is given
    fine_adjust: bool = True                   # AUT_FineAdjust before each measurement (ATR on, LOCK off)
    fine_adjust_window_rad: float = positive(0.01)
    retries: int = non_negative(2)             # re-sends after an undecodable / bad-CRC reply
    busy_retries: int = non_negative(3)
    busy_backoff_s: float = non_negative(0.2)
    reconnect: bool = True
    terminator: str = "\r\n"

    def __post_init__(self) -> None:
        check_numbers(self)

    @classmethod
    def from_table(cls, options: dict[str, Any], *, where: str = "[tracker]") -> GeoComOptions:
        table = dict(options)
        if isinstance(table.get("crc"), bool):
            table["crc"] = "on" if table["crc"] else "off"
        opts = options_from_table(cls, table, where=where, driver="geocom", required=("url",),
                                  types={"url": (str,)})
        opts._validate(where)
        return opts

    def _validate(self, where: str) -> None:
        def bad(key: str, why: str) -> ConfigError:
            return ConfigError(f"{where}: option {key!r} {why}")

        if self.crc not in ("auto", "on", "off"):
            raise bad("crc", f"must be 'auto', 'on' or 'off', got {self.crc!r}")
        if not 0 <= self.precision <= 15:
            raise bad("precision", "must be 0..15")
        if self.precision < 10:
            log.warning("%s: precision %d < 10 decimals loses accuracy on radians", where,
                        self.precision)
        if not 1 <= self.trid_max <= 32767:
            raise bad("trid_max", "must be 1..32767")
        if self.family not in Family.__members__:
            raise bad("family", f"must be one of {', '.join(Family.__members__)}")
        if _prism(self.prism) is None:
            raise bad("prism", f"must be one of {', '.join(_PRISM_NAMES)}")
        if self.meas_prg and self.meas_prg not in UserMeasPrg.__members__:
            raise bad("meas_prg", f"must be one of {', '.join(UserMeasPrg.__members__)}")
        if self.inc_mode not in IncMode.__members__:
            raise bad("inc_mode", f"must be one of {', '.join(IncMode.__members__)}")
        if self.terminator not in ("\r\n", "\n", "\r"):
            raise bad("terminator", "must be CR/LF, LF or CR")


_PRISM_NAMES = {"ROUND": PrismType.ROUND, "MINI": PrismType.MINI, "TAPE": PrismType.TAPE,
                "360": PrismType.P360, "360_MINI": PrismType.P360_MINI,
                "MINI_ZERO": PrismType.MINI_ZERO, "USER": PrismType.USER,
                "NDS_TAPE": PrismType.NDS_TAPE}


def _prism(name: str) -> PrismType | None:
    return _PRISM_NAMES.get(name.upper())


class GeoComTracker(Tracker):
    """A GeoCOM instrument over any pyserial URL. Build with :meth:`from_options`."""

    dialect = "geocom"

    def __init__(self, options: GeoComOptions) -> None:
        super().__init__()
        self.options = options
        self._stream = LineStream(options.url, baudrate=options.baudrate)
        self._term = options.terminator.encode("ascii")
        self._lock = threading.Lock()  # one request in flight
        self._trid = 0
        self._crc = False  # the first NullProc goes without; _negotiate_crc decides
        self._precision = 15
        self._family = Family[options.family]
        self._inc = IncMode[options.inc_mode]
        self._environment: Environment | None = None
        self._ppm: float | None = None
        self.prism_constant_mm: float | None = None
        self.stale_replies = 0  # replies discarded for a TrId mismatch (diagnostics)

    @classmethod
    def from_options(cls, options: dict[str, Any], *, where: str = "[tracker]") -> GeoComTracker:
        return cls(GeoComOptions.from_table(options, where=where))

    # ---- the exchange ----------------------------------------------------------------------
    def _next_trid(self) -> int:
        self._trid = self._trid % self.options.trid_max + 1
        return self._trid

    def call(self, rpc: Rpc | str | int, *values: object, timeout_s: float | None = None,
             extra_wait_s: float = 0.0) -> tuple[Reply, tuple[object, ...] | None]:
        """Send one RPC, return its reply and typed values. Raises a typed error for every
        non-data return code (data codes: 0 and the warnings 1283/1284)."""
        reply, vals = self.call_raw(rpc, *values, timeout_s=timeout_s, extra_wait_s=extra_wait_s)
        if reply.rc not in DATA_CODES:
            spec = self._spec(rpc)
            raise codes.error_for(reply.rc, rpc=spec.name)
        return reply, vals

    def _spec(self, rpc: Rpc | str | int) -> Rpc:
        if isinstance(rpc, Rpc):
            return rpc
        return BY_NAME[rpc] if isinstance(rpc, str) else CATALOGUE[rpc]

    def call_raw(self, rpc: Rpc | str | int, *values: object, timeout_s: float | None = None,
                 extra_wait_s: float = 0.0) -> tuple[Reply, tuple[object, ...] | None]:
        """Like :meth:`call` but returns any procedure return code (RC) to the caller; only
        communication-level failures raise."""
        spec = self._spec(rpc)
        if spec.min_family > self._family:
            raise LicenceError(f"geocom: {spec.name} needs {spec.min_family.name} or newer "
                               f"(configured family {self._family.name})", code=3081, device="geocom")
        timeout = (timeout_s if timeout_s is not None else self.options.timeout_s) + extra_wait_s
        with self._lock:
            return self._exchange(spec, values, timeout)

    def _exchange(self, spec: Rpc, values: tuple[object, ...], timeout: float,
                  ) -> tuple[Reply, tuple[object, ...] | None]:
        protocol_left = self.options.retries
        busy_left = self.options.busy_retries
        woke = False
        reconnected = False
        backoff = self.options.busy_backoff_s
        while True:
            try:
                reply = self._once(spec, values, timeout)
                vals = decode_values(spec, reply) if reply.com_rc == 0 else None
            except ProtocolError as exc:
                if protocol_left > 0 and spec.retry_safe:
                    protocol_left -= 1
                    log.warning("geocom: %s: %s; retrying", spec.name, exc)
                    self._stream.flush_input()
                    continue
                raise
            except ConnectionLostError:
                if self.options.reconnect and not reconnected and spec.retry_safe:
                    reconnected = True
                    log.warning("geocom: link lost during %s; reconnecting once", spec.name)
                    self._reopen()
                    continue
                raise
            code = reply.com_rc or reply.rc
            if code in codes.CHECKSUM and code != 3110 and protocol_left > 0:
                protocol_left -= 1
                log.warning("geocom: %s: checksum error %d; retrying", spec.name, code)
                self._stream.flush_input()
                continue
            if code in codes.BUSY and busy_left > 0:
                busy_left -= 1
                log.info("geocom: %s busy (%d); retrying in %.2f s", spec.name, code, backoff)
                time.sleep(backoff)
                backoff *= 2
                continue
            if code in (3108, 3109) and not woke:
                woke = True
                log.info("geocom: instrument asleep (%d); waking", code)
                self._stream.write(b"\n")
                continue
            if reply.com_rc != 0:
                raise codes.error_for(reply.com_rc, rpc=spec.name)
            return reply, vals

    def _once(self, spec: Rpc, values: tuple[object, ...], timeout: float) -> Reply:
        trid = self._next_trid()
        line = encode_request(spec, values, trid=trid, crc=self._crc, precision=self._precision,
                              terminator=self._term)
        self._stream.write(line)
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeoutError(f"geocom: no reply to {spec.name} (TrId {trid}) within "
                                         f"{timeout:.3g} s")
            raw = self._stream.read_line(self._term, remaining)
            text = raw.decode("ascii", "replace")
            if not text.strip():
                continue  # wake-up noise / empty lines
            start = text.rfind("%R1P,")
            if start > 0:  # a truncated line ran into this one: keep the last frame
                log.warning("geocom: dropped %r before a reply", text[:start])
                raw = raw[start:]
            reply = decode_reply(raw)
            if reply.trid != trid:
                self.stale_replies += 1
                log.warning("geocom: discarding reply with TrId %d while waiting for %d: %r",
                            reply.trid, trid, reply.raw)
                continue
            if self._crc and reply.crc_ok is not True and reply.com_rc == 0:
                raise ProtocolError(f"geocom: {spec.name}: reply CRC "
                                    f"{'missing' if reply.crc is None else 'mismatch'}",
                                    raw=reply.raw)
            if reply.crc_ok is False:
                raise ProtocolError(f"geocom: {spec.name}: reply CRC mismatch", raw=reply.raw)
            return reply

    def _reopen(self) -> None:
        self._stream.reopen()
        self._stream.write(b"\n")
        self._stream.flush_input()

    # ---- lifecycle -------------------------------------------------------------------------
    def _connect_internal(self) -> TrackerIdentity:
        opts = self.options
        self._stream.open()
        try:
            self._stream.write(b"\n")
            self._stream.flush_input()
            self._handshake()
            self._negotiate_crc()
            ident = self._identify()
            self._negotiate_precision()
            self._configure()
        except BaseException:
            self._stream.close()
            raise
        log.info("geocom connected: %s (crc %s, precision %d)", ident, self._crc, self._precision)
        del opts
        return ident

    def _handshake(self) -> None:
        last: Exception | None = None
        for _ in range(max(1, self.options.connect_attempts)):
            try:
                self.call("COM_NullProc", timeout_s=self.options.connect_timeout_s)
                return
            except (DeviceTimeoutError, ProtocolError, NotReadyError) as exc:
                last = exc
                self._stream.write(b"\n")
                self._stream.flush_input()
        raise ConnectionLostError(f"geocom: no GeoCOM answer on {self.options.url} after "
                                  f"{self.options.connect_attempts} attempts ({last})") from last

    def _negotiate_crc(self) -> None:
        if self.options.crc == "off":
            self._crc = False
            return
        self._crc = True
        try:
            self.call("COM_NullProc", timeout_s=self.options.connect_timeout_s)
        except (ProtocolError, DeviceTimeoutError) as exc:
            if self.options.crc == "on":
                raise ProtocolError(f"geocom: crc = 'on' but the instrument does not answer CRC "
                                    f"requests ({exc})") from exc
            log.info("geocom: instrument does not speak the CRC option (%s); CRC off", exc)
            self._crc = False
            self._stream.flush_input()

    def _identify(self) -> TrackerIdentity:
        _, ver = self.call("COM_GetSWVersion")
        firmware = ".".join(str(int(v)) for v in ver) if ver else ""  # type: ignore[call-overload]
        model, serial = "", ""
        try:
            _, name = self.call("CSV_GetInstrumentName")
            model = str(name[0]) if name else ""
            _, no = self.call("CSV_GetInstrumentNo")
            serial = str(no[0]) if no else ""
        except LicenceError:
            pass
        return TrackerIdentity(dialect="geocom", model=model, serial=serial,
                               firmware=f"GeoCOM {firmware}", url=self.options.url)

    def _negotiate_precision(self) -> None:
        want = self.options.precision
        try:
            self.call("COM_SetDoublePrecision", want)
        except LicenceError:
            log.warning("geocom: COM_SetDoublePrecision unavailable")
        _, got = self.call("COM_GetDoublePrecision")
        self._precision = int(got[0]) if got else want  # type: ignore[call-overload]
        if self._precision != want:
            log.warning("geocom: instrument keeps %d decimals (asked for %d)", self._precision, want)

    def _configure(self) -> None:
        opts = self.options
        prism = _prism(opts.prism)
        assert prism is not None
        self.call("BAP_SetPrismType", prism)
        self._read_prism_constant()
        if opts.meas_prg:
            self.call("BAP_SetMeasPrg", UserMeasPrg[opts.meas_prg])
        self.call("AUS_SetUserAtrState", OnOff.ON if opts.atr else OnOff.OFF)
        self.call("AUS_SetUserLockState", OnOff.ON if opts.lock else OnOff.OFF)

    def _read_prism_constant(self) -> None:
        _, const = self.call("TMC_GetPrismCorr")
        self.prism_constant_mm = float(const[0]) * 1000.0 if const else None  # type: ignore[arg-type]

    def _close_internal(self) -> None:
        self._stream.close()

    # ---- set-up ----------------------------------------------------------------------------
    def _set_environment_internal(self, env: Environment) -> None:
        """TMC_GetAtmCorr (to keep the wavelength), TMC_SetAtmCorr with the weather, then
        TMC_GetAtmPpm to record the ppm the instrument derived (TPS1200+)."""
        _, cur = self.call("TMC_GetAtmCorr")
        lam = float(cur[0]) if cur else DEFAULT_LAMBDA_M  # type: ignore[arg-type]
        wet = wet_bulb_c(env.temperature_c, env.humidity_pct)
        self.call("TMC_SetAtmCorr", lam, float(env.pressure_hpa), float(env.temperature_c), wet)
        self._environment = env
        self._ppm = None
        if self._family >= Family.TPS1200:
            try:
                _, ppm = self.call("TMC_GetAtmPpm")
                self._ppm = float(ppm[0]) if ppm else None  # type: ignore[arg-type]
            except LicenceError:
                pass

    def _set_reflector_internal(self, reflector: Reflector) -> None:
        prism = _prism(reflector.name) or _prism(self.options.prism)
        assert prism is not None
        self.call("BAP_SetPrismType", prism)
        self._read_prism_constant()

    # ---- pointing --------------------------------------------------------------------------
    def _point_to_internal(self, xyz_mm: NDArray[np.float64]) -> None:
        hz, v, _ = xyz_to_polar(xyz_mm)
        self.call("AUT_MakePositioning", hz, v, PosMode.NORMAL, AtrMode.POSITION, False)

    def _search_internal(self, near_xyz_mm: NDArray[np.float64] | None, radius_mm: float) -> None:
        window = self.options.search_window_rad
        if near_xyz_mm is not None:
            hz, v, d = xyz_to_polar(near_xyz_mm)
            window = min(max(2.0 * radius_mm / d, 0.002), 0.5)
            self.call("AUT_MakePositioning", hz, v, PosMode.NORMAL, AtrMode.POSITION, False)
        try:
            self.call("AUT_FineAdjust", window, window, False)
        except NoTargetError:
            log.info("geocom: nothing in the %.3f rad window; searching a wider one", window)
            self.call("AUT_Search", 3 * window, 3 * window, False)
            self.call("AUT_FineAdjust", window, window, False)
        if self.options.lock:
            self.call("AUT_LockIn")

    def _lock_state_internal(self) -> LockState:
        _, st = self.call("MOT_ReadLockStatus")
        status = st[0] if st else None
        return {LockStatus.LOCKED_IN: LockState.LOCKED, LockStatus.PREDICTION: LockState.PREDICTION,
                LockStatus.LOCKED_OUT: LockState.NONE}.get(status, LockState.UNKNOWN)  # type: ignore[arg-type]

    # ---- measuring -------------------------------------------------------------------------
    def _measure_internal(self, duration_s: float, timeout_s: float) -> Measurement:
        lock = LockState.UNKNOWN
        if self.options.lock:
            lock = self._lock_state_internal()
            if lock is not LockState.LOCKED:
                raise codes.error_for(1799, rpc="MOT_ReadLockStatus")
        elif self.options.atr and self.options.fine_adjust:
            w = self.options.fine_adjust_window_rad
            self.call("AUT_FineAdjust", w, w, False)
        wait_ms = max(self.options.wait_ms, math.ceil(duration_s * 1000.0))
        self.call("TMC_DoMeasure", MeasurePrg.DEF_DIST, self._inc)
        reply, vals = self.call_raw("TMC_GetSimpleMea", wait_ms, self._inc,
                                    timeout_s=min(timeout_s, self.options.timeout_s),
                                    extra_wait_s=wait_ms / 1000.0)
        try:
            self.call("TMC_DoMeasure", MeasurePrg.CLEAR, self._inc)
        except RobcalError as exc:  # the point is read; failing to clear is not fatal
            log.warning("geocom: could not clear the stored distance: %s", exc)
        if reply.rc not in DATA_CODES:
            raise codes.error_for(reply.rc, rpc="TMC_GetSimpleMea")
        if vals is None:
            raise ProtocolError("geocom: TMC_GetSimpleMea returned no values", raw=reply.raw)
        hz, v, d_m = (float(x) for x in vals)  # type: ignore[arg-type]
        if not d_m > 0.0:
            raise NoTargetError(f"geocom: TMC_GetSimpleMea returned distance {d_m} m with RC "
                                f"{reply.rc}", code=reply.rc, device="geocom")
        d_mm = d_m * 1000.0
        warn = tuple(f"{c} {codes.name(c)}" for c in (reply.rc,) if c in codes.WARNING_CODES)
        return Measurement(
            xyz_mm=polar_to_xyz(hz, v, d_mm), hz_rad=hz, v_rad=v, distance_mm=d_mm,
            # None: GeoCOM sends no measurement time; the EDM program (BAP_SetMeasPrg) sets it, and
            # duration_s only raised TMC_GetSimpleMea's longest wait (wait_ms)
            face=2 if v > math.pi else 1, duration_s=None,
            environment=self._environment, lock=lock, status="ok" if not warn else "warning",
            warnings=warn)

    def _abort_internal(self) -> None:
        try:
            self.call("TMC_DoMeasure", MeasurePrg.STOP, self._inc, timeout_s=2.0)
        except RobcalError as exc:
            log.warning("geocom: abort: %s", exc)

    @property
    def crc_enabled(self) -> bool:
        return self._crc

    @property
    def precision(self) -> int:
        return self._precision

    @property
    def ppm(self) -> float | None:
        """The atmospheric ppm the instrument reported after the last set_environment."""
        return self._ppm


def wet_bulb_c(temp_c: float, rh_pct: float) -> float:
    """Wet-bulb temperature (°C) from dry temperature and relative humidity (Stull 2011,
    valid for RH 5-99 %, T -20..50 °C; good to ±0.3 °C)."""
    rh = min(max(rh_pct, 5.0), 99.0)
    t = temp_c
    return (t * math.atan(0.151977 * math.sqrt(rh + 8.313659)) + math.atan(t + rh)
            - math.atan(rh - 1.676331) + 0.00391838 * rh ** 1.5 * math.atan(0.023101 * rh)
            - 4.686035)


__all__ = ["BusyError", "GeoComOptions", "GeoComTracker", "wet_bulb_c"]
