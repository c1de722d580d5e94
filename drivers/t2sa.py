"""T2saTracker: a laser tracker behind New River Kinematics' T2SA ASCII interface (TCP).

Why one module of ~520 lines: one protocol. The dialect (the site's data) is read, checked and
used to parse by the same class that the tracker's exchange consults on every reply; the
options and the reply type are what that exchange needs.

T2SA (New River Kinematics' SpatialAnalyzer ASCII interface, as used by the Rubin Observatory's
``lsst-ts/ts_lasertracker`` client and mock; docs/trackers.md) is a line protocol: ``!NAME:a;b``
runs an action, ``?NAME`` queries; the answer is ``ACK-ddd <body>`` or ``ERR-ddd <text>``,
CR/LF-terminated; success is 300 (104, 106, 111 informational); 201 busy, 338 not ready,
305 measurement failed, ... A single point arrives as
``ACK-300 Single Point Measurement <name> result <x>,<y>,<z> <date> <time> <True|False>`` (mm).
Unsolicited ``EVT-ddd <text>`` lines may arrive between replies; they are recorded in
:attr:`T2saTracker.events` and never taken for a reply.

Everything site-specific is data, in a *dialect* (:data:`DEFAULT_DIALECT`, overridable from a
TOML file given as ``dialect_file``): the command templates (``str.format`` fields named in
:data:`COMMAND_FIELDS`), the reply regular expressions and which codes mean what. A site whose
T2SA template uses other command names, or a bridge speaking the same ACK/ERR grammar, is a
configuration change. Commands set to ``""`` are unsupported and the matching Tracker method
raises ``NotImplementedError``.

The default dialect is stock T2SA only (status, laser, single point, halt, clear errors): a stock
server leaves an unknown command unanswered, so nothing robcal invented is sent unless asked
for. robcal's own bridge commands (:data:`ROBCAL_EXTENSIONS`: measurement time, environment,
reflector, search, pointing, lock state; robcal's mock speaks them) are opt-in with the option
``extensions = true``. A command that is refused or not answered raises an error naming the
command line and the dialect key that sends it (``commands.<key>``), so it can be blanked or
changed in a dialect file.
"""

from __future__ import annotations

import copy
import logging
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.options import check_numbers, non_negative, options_from_table, positive
from robcal.drivers.tracker import (
    Environment,
    LockState,
    Measurement,
    Reflector,
    Tracker,
    TrackerCapabilities,
    TrackerIdentity,
)
from robcal.drivers.transport import LineStream
from robcal.errors import (
    BeamBrokenError,
    BusyError,
    ConfigError,
    DeviceTimeoutError,
    LicenceError,
    NoTargetError,
    NotReadyError,
    ProtocolError,
    RobcalError,
    TrackerError,
)
from robcal.tomlcheck import read_toml

log = logging.getLogger(__name__)

#: robcal's bridge commands (not stock T2SA; robcal's mock speaks them): opt-in with the
#: option ``extensions = true``.
ROBCAL_EXTENSIONS: dict[str, str] = {
    "measure_mode": "!MODE:STAT;{duration_ms}",
    "set_environment": "!SET_ENV:{temperature_c:.2f};{pressure_hpa:.2f};{humidity_pct:.1f}",
    "set_reflector": "!SET_SMR:{name}",
    "search": "!FIND:{x_mm:.4f};{y_mm:.4f};{z_mm:.4f};{radius_mm:.2f}",
    "point_to": "!MOVEXYZ:{x_mm:.4f};{y_mm:.4f};{z_mm:.4f}",
    "lock_state": "?LOCK",
}

#: Stock T2SA: the commands SpatialAnalyzer's interface answers. The measurement time is SA's
#: single-point profile's (set up in SA), so ``measure_mode`` is empty here.
DEFAULT_DIALECT: dict[str, Any] = {
    "terminator": "\r\n",
    "commands": {
        "status": "?STAT",
        "laser_status": "?LSTA",
        "laser_on": "!LST:1",
        "measure": "!MEAS_SINGLE_POINT:{collection};{group};{point}",
        "halt": "!HALT",
        "clear_errors": "!CLERCL",
        **{name: "" for name in ROBCAL_EXTENSIONS},
    },
    "replies": {
        "ack": r"ACK-(?P<code>\d{3})(?: (?P<body>.*))?",
        "err": r"ERR-(?P<code>\d{3})(?: (?P<body>.*))?",
        "event": r"EVT-(?P<code>\d{3})(?: (?P<body>.*))?",
        "point": (r"Single Point Measurement (?P<name>\S+) result "
                  r"(?P<x>[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?),"
                  r"(?P<y>[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?),"
                  r"(?P<z>[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?) "
                  r"(?P<date>\S+) (?P<time>\S+) (?P<valid>True|False)"),
        "ready": r"Instrument is connected",
        "laser_on": r"LON",
        "laser_warming": r"WARM, (?P<seconds>\d+(?:\.\d+)?) seconds",
        "laser_off": r"LOFF",
        "lock": r"(?P<state>LOCKED|PREDICTION|NONE)",
        # an ERR whose code is in no class but whose text says the instrument is not ready
        # (e.g. "ERR-200 T2SA not ready: Laser status WARM") is a NotReadyError too
        "not_ready": r"(?i).*\bnot ready\b.*",
    },
    "codes": {
        "ok": [300, 104, 106, 111],
        "busy": [201],
        "not_ready": [338, 341, 323],
        "no_target": [306, 342],
        "beam": [305, 343],
        "licence": [],
    },
    "names": {"collection": "A", "group": "ROBCAL", "point_prefix": "P"},
}

#: Fields each command template may use.
COMMAND_FIELDS: dict[str, tuple[str, ...]] = {
    "status": (), "laser_status": (), "laser_on": (), "halt": (), "clear_errors": (),
    "measure": ("collection", "group", "point"), "measure_mode": ("duration_ms",),
    "set_environment": ("temperature_c", "pressure_hpa", "humidity_pct"),
    "set_reflector": ("name",), "search": ("x_mm", "y_mm", "z_mm", "radius_mm"),
    "point_to": ("x_mm", "y_mm", "z_mm"), "lock_state": (),
}
REPLY_GROUPS: dict[str, tuple[str, ...]] = {
    "ack": ("code",), "err": ("code",), "event": ("code",), "point": ("x", "y", "z", "valid"),
    "ready": (), "laser_on": (), "laser_warming": ("seconds",), "laser_off": (), "lock": ("state",),
    "not_ready": (),
}


@dataclass(frozen=True)
class Dialect:
    """A validated T2SA dialect: command templates, compiled reply patterns, code classes."""

    terminator: bytes
    commands: dict[str, str]
    replies: dict[str, re.Pattern[str]]
    codes: dict[str, frozenset[int]]
    names: dict[str, str]

    @classmethod
    def load(cls, overrides: dict[str, Any] | None = None, *, where: str = "T2SA dialect",
             extensions: bool = False) -> Dialect:
        """The default dialect (with robcal's :data:`ROBCAL_EXTENSIONS` if ``extensions``) with
        ``overrides`` (the same tables, partial) applied."""
        d = copy.deepcopy(DEFAULT_DIALECT)
        if extensions:
            d["commands"].update(ROBCAL_EXTENSIONS)
        for key, value in (overrides or {}).items():
            if key not in d:
                raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(d)})")
            if isinstance(d[key], dict):
                if not isinstance(value, dict):
                    raise ConfigError(f"{where}: [{key}] must be a table")
                for sub, v in value.items():
                    if sub not in d[key]:
                        raise ConfigError(f"{where}: unknown key {key}.{sub} "
                                          f"(known: {', '.join(d[key])})")
                    d[key][sub] = v
            else:
                d[key] = value
        for table in ("replies", "names"):
            for sub, v in d[table].items():
                if not isinstance(v, str):
                    raise ConfigError(f"{where}: {table}.{sub} must be a string, not {type(v).__name__}")
        if not isinstance(d["terminator"], str) or d["terminator"] not in ("\r\n", "\n", "\r"):
            raise ConfigError(f"{where}: terminator must be CR/LF, LF or CR")
        for name, tmpl in d["commands"].items():
            if not isinstance(tmpl, str):
                raise ConfigError(f"{where}: commands.{name} must be a string")
            try:
                tmpl.format(**{f: _sample(f) for f in COMMAND_FIELDS[name]})
            except (KeyError, IndexError, ValueError) as exc:
                raise ConfigError(f"{where}: commands.{name} = {tmpl!r}: bad template field "
                                  f"({exc}); allowed: {', '.join(COMMAND_FIELDS[name]) or 'none'}") from None
        replies = {}
        for name, pattern in d["replies"].items():
            try:
                rx = re.compile(pattern)
            except re.error as exc:
                raise ConfigError(f"{where}: replies.{name}: bad regular expression: {exc}") from None
            missing = set(REPLY_GROUPS[name]) - set(rx.groupindex)
            if missing:
                raise ConfigError(f"{where}: replies.{name} must have the named groups "
                                  f"{', '.join(sorted(missing))}")
            replies[name] = rx
        codes = {}
        for name, values in d["codes"].items():
            if not isinstance(values, list) or not all(isinstance(v, int) for v in values):
                raise ConfigError(f"{where}: codes.{name} must be a list of integers")
            codes[name] = frozenset(values)
        return cls(d["terminator"].encode(), dict(d["commands"]), replies, codes, dict(d["names"]))

    def parse(self, raw: str) -> T2saReply | tuple[int, str]:
        """One received line: a reply (``ACK``/``ERR``), or an unsolicited event as
        ``(code, text)``. Anything else is a :class:`ProtocolError`."""
        if len(raw) > MAX_LINE_CHARS:
            raise ProtocolError(f"t2sa: a line of {len(raw)} characters (at most {MAX_LINE_CHARS})",
                                raw=raw[:200])
        m = self.replies["event"].fullmatch(raw)
        if m:
            return int(m.group("code")), m.group("body") or ""
        for kind in ("ack", "err"):
            m = self.replies[kind].fullmatch(raw)
            if m:
                return T2saReply(kind == "ack", int(m.group("code")), m.group("body") or "", raw)
        raise ProtocolError(f"t2sa: unexpected line {raw[:200]!r}", raw=raw[:200])

    def point(self, body: str) -> tuple[str, NDArray[np.float64], bool] | None:
        """A single-point result body: (point name, xyz mm, valid flag), or None when the body is
        not a single-point result. Non-finite coordinates are a :class:`ProtocolError`."""
        m = self.replies["point"].fullmatch(body)
        if not m:
            return None
        try:
            xyz = np.array([float(m.group("x")), float(m.group("y")), float(m.group("z"))])
        except ValueError:
            raise ProtocolError(f"t2sa: coordinates are not numbers: {body[:200]!r}",
                                raw=body[:200]) from None
        if not np.all(np.isfinite(xyz)):
            raise ProtocolError(f"t2sa: non-finite coordinates {body[:200]!r}", raw=body[:200])
        name = m.group("name") if "name" in m.re.groupindex else ""
        return name or "", xyz, m.group("valid") == "True"

    @classmethod
    def from_file(cls, path: str | Path, *, extensions: bool = False) -> Dialect:
        doc, _ = read_toml(path, "the T2SA dialect file")
        return cls.load(doc.get("t2sa", doc), where=str(Path(path)), extensions=extensions)


#: The longest reply line taken (characters); a point result is under 100.
MAX_LINE_CHARS = 4096


def _sample(field_name: str) -> Any:
    return "X" if field_name in ("collection", "group", "point", "name") else 1


@dataclass(frozen=True)
class T2saOptions:
    """The ``[tracker]`` options of ``driver = "t2sa"``. Times in wall seconds."""

    url: str
    timeout_s: float = positive(10.0)          # per command, on top of a measurement's duration
    dialect_file: str = ""                     # TOML file overriding parts of DEFAULT_DIALECT
    extensions: bool = False                   # also send robcal's bridge commands (ROBCAL_EXTENSIONS)
    warmup_timeout_s: float = positive(600.0)  # how long connect() waits for the laser to warm up
    poll_s: float = positive(0.5)              # status polling interval while warming up
    busy_retries: int = non_negative(3)
    busy_backoff_s: float = non_negative(0.2)
    reconnect: bool = True

    def __post_init__(self) -> None:
        check_numbers(self)

    @classmethod
    def from_table(cls, options: dict[str, Any], *, where: str = "[tracker]") -> T2saOptions:
        return options_from_table(cls, dict(options), where=where, driver="t2sa", required=("url",),
                                  types={"url": (str,)})


@dataclass(frozen=True)
class T2saReply:
    ok: bool
    code: int
    body: str
    raw: str


class T2saTracker(Tracker):
    """A T2SA server (SpatialAnalyzer's ASCII front end, or a bridge) over a pyserial URL."""

    dialect = "t2sa"

    def __init__(self, options: T2saOptions, dialect: Dialect | None = None) -> None:
        super().__init__()
        self.options = options
        ext = options.extensions
        self.spec = dialect or (Dialect.from_file(options.dialect_file, extensions=ext)
                                if options.dialect_file else Dialect.load(extensions=ext))
        self._stream = LineStream(options.url)
        self._lock = threading.Lock()
        self._point_no = 0
        self._environment: Environment | None = None
        self.events: list[tuple[int, str]] = []
        self.stale_replies = 0

    @classmethod
    def from_options(cls, options: dict[str, Any], *, where: str = "[tracker]") -> T2saTracker:
        return cls(T2saOptions.from_table(options, where=where))

    @property
    def capabilities(self) -> TrackerCapabilities:
        """What the configured dialect's command set allows."""
        has = {k for k, v in self.spec.commands.items() if v}
        return TrackerCapabilities(
            set_environment="set_environment" in has, set_reflector="set_reflector" in has,
            point_to="point_to" in has, search="search" in has, lock_state="lock_state" in has,
            search_needs_guess=True)

    # ---- the exchange ----------------------------------------------------------------------
    def command(self, name: str, /, *, timeout_s: float | None = None,
                accept: Any = None, **values: Any) -> T2saReply:
        """Send the dialect's command ``name`` and return its (successful) reply; raise the
        typed error for an ``ERR-ddd`` or a non-OK ``ACK`` code."""
        template = self.spec.commands.get(name, "")
        if not template:
            raise NotImplementedError(f"t2sa: this dialect has no {name!r} command")
        line = template.format(**values)
        timeout = timeout_s if timeout_s is not None else self.options.timeout_s
        busy_left, backoff, reconnected = self.options.busy_retries, self.options.busy_backoff_s, False
        resend = name != "measure"  # every other command is idempotent: one re-send on garbage
        with self._lock:
            while True:
                try:
                    reply = self._exchange(line, timeout, accept, key=name)
                except ProtocolError as exc:
                    if not resend:
                        raise
                    resend = False
                    log.warning("t2sa: %s; sending %r again", exc, line)
                    continue
                except ConnectionError:
                    if not self.options.reconnect or reconnected:
                        raise
                    reconnected = True
                    log.warning("t2sa: link lost during %s; reconnecting once", line)
                    self._stream.reopen()
                    continue
                if not reply.ok and reply.code in self.spec.codes["busy"] and busy_left > 0:
                    busy_left -= 1
                    time.sleep(backoff)
                    backoff *= 2
                    continue
                break
        if not reply.ok or reply.code not in self.spec.codes["ok"]:
            raise self._error(reply, line, name)
        return reply

    def _exchange(self, line: str, timeout: float, accept: Any = None, *, key: str = "") -> T2saReply:
        term = self.spec.terminator
        self._stream.flush_input()  # a late answer to an earlier, timed-out command goes here
        self._stream.write(line.encode("ascii", "replace") + term)
        deadline = time.monotonic() + timeout
        unanswered = f"t2sa: no reply to {line!r} within {timeout:.3g} s"
        if key == "measure":
            n = self.spec.names
            unanswered += (f" (dialect key commands.measure; a measurement the server leaves "
                           f"unanswered usually names a collection, group or point it does not "
                           f"accept: check names.collection ({n['collection']!r}), names.group "
                           f"({n['group']!r}) and names.point_prefix ({n['point_prefix']!r}) in a "
                           f"dialect file against the SA job, and timeout_s against the "
                           f"single-point profile's measurement time)")
        elif key:
            unanswered += (f" (dialect key commands.{key}; a server that does not know a command "
                           f"leaves it unanswered: blank commands.{key} in a dialect file"
                           + (" or set extensions = false" if key in ROBCAL_EXTENSIONS else "") + ")")
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeoutError(unanswered)
            try:
                raw = self._stream.read_line(term, remaining).decode("ascii", "replace")
            except DeviceTimeoutError:
                raise DeviceTimeoutError(unanswered) from None
            if not raw.strip():
                continue
            try:
                parsed = self.spec.parse(raw)
            except ProtocolError as exc:
                raise ProtocolError(f"t2sa: unexpected line in reply to {line!r}: {raw[:200]!r}",
                                    raw=exc.raw) from None
            if isinstance(parsed, tuple):
                self.events.append(parsed)
                log.info("t2sa event %d: %s", *parsed)
                continue
            if accept is not None and not accept(parsed):
                self.stale_replies += 1
                log.warning("t2sa: discarding %r (not the answer to %r)", raw, line)
                continue
            return parsed

    def _error(self, reply: T2saReply, line: str, key: str = "") -> RobcalError:
        text = f"t2sa: {line!r}{f' (dialect key commands.{key})' if key else ''} answered {reply.raw!r}"
        c, codes = reply.code, self.spec.codes
        if c in codes["busy"]:
            return BusyError(text, code=c, device="t2sa")
        if c in codes["not_ready"]:
            return NotReadyError(text, code=c, device="t2sa")
        if not reply.ok and c not in codes["no_target"] | codes["beam"] | codes["licence"] \
                and self.spec.replies["not_ready"].fullmatch(reply.body):
            return NotReadyError(text, code=c, device="t2sa")
        if c in codes["no_target"]:
            return NoTargetError(text, code=c, device="t2sa")
        if c in codes["beam"]:
            return BeamBrokenError(text, code=c, device="t2sa")
        if c in codes["licence"]:
            return LicenceError(text, code=c, device="t2sa")
        return TrackerError(text, code=c, device="t2sa")

    # ---- lifecycle -------------------------------------------------------------------------
    def _connect_internal(self) -> TrackerIdentity:
        self._stream.open()
        try:
            self._wait_ready()
        except BaseException:
            self._stream.close()
            raise
        return TrackerIdentity(dialect="t2sa", model="T2SA", url=self.options.url)

    def _wait_ready(self) -> None:
        """?STAT until "connected"; laser on and warmed up (?LSTA / !LST:1) within the limit."""
        deadline = time.monotonic() + self.options.warmup_timeout_s
        switched_on = False
        while True:
            try:
                reply = self.command("status")
                if not self.spec.replies["ready"].search(reply.body):
                    raise NotReadyError(f"t2sa: status {reply.body!r}", code=reply.code, device="t2sa")
                if not self.spec.commands.get("laser_status"):
                    return
                lsta = self.command("laser_status").body
                if self.spec.replies["laser_on"].fullmatch(lsta):
                    return
                if self.spec.replies["laser_off"].fullmatch(lsta) and not switched_on:
                    self.command("laser_on")
                    switched_on = True
                elif not (self.spec.replies["laser_warming"].fullmatch(lsta)
                          or self.spec.replies["laser_off"].fullmatch(lsta)):
                    raise ProtocolError(f"t2sa: unexpected laser status {lsta!r}", raw=lsta)
            except (NotReadyError, BusyError):
                if time.monotonic() > deadline:
                    raise
            if time.monotonic() > deadline:
                raise NotReadyError(f"t2sa: laser not ready after {self.options.warmup_timeout_s} s",
                                    device="t2sa")
            time.sleep(self.options.poll_s)

    def _close_internal(self) -> None:
        self._stream.close()

    # ---- set-up and pointing ---------------------------------------------------------------
    def _set_environment_internal(self, env: Environment) -> None:
        self.command("set_environment", temperature_c=env.temperature_c, pressure_hpa=env.pressure_hpa,
                     humidity_pct=env.humidity_pct)
        self._environment = env

    def _set_reflector_internal(self, reflector: Reflector) -> None:
        self.command("set_reflector", name=reflector.name)

    def _point_to_internal(self, xyz_mm: NDArray[np.float64]) -> None:
        x, y, z = (float(c) for c in xyz_mm)
        self.command("point_to", x_mm=x, y_mm=y, z_mm=z)

    def _search_internal(self, near_xyz_mm: NDArray[np.float64] | None, radius_mm: float) -> None:
        if near_xyz_mm is None:
            raise NotImplementedError("t2sa: search needs a guess (near_xyz_mm)")
        x, y, z = (float(c) for c in near_xyz_mm)
        self.command("search", x_mm=x, y_mm=y, z_mm=z, radius_mm=radius_mm, timeout_s=self.options.timeout_s)

    def _lock_state_internal(self) -> LockState:
        if not self.spec.commands.get("lock_state"):
            return LockState.UNKNOWN
        body = self.command("lock_state").body
        m = self.spec.replies["lock"].fullmatch(body)
        if not m:
            raise ProtocolError(f"t2sa: unexpected lock state {body!r}", raw=body)
        return {"LOCKED": LockState.LOCKED, "PREDICTION": LockState.PREDICTION}.get(m.group("state"),
                                                                                    LockState.NONE)

    # ---- measuring -------------------------------------------------------------------------
    def _measure_internal(self, duration_s: float, timeout_s: float) -> Measurement:
        if self.spec.commands.get("measure_mode"):
            self.command("measure_mode", duration_ms=round(duration_s * 1000.0))
        try:
            return self._measure_once(duration_s, timeout_s)
        except ProtocolError as exc:  # a corrupted result line: measure again, under a new name
            log.warning("t2sa: %s; measuring again", exc)
            return self._measure_once(duration_s, timeout_s)

    def _measure_once(self, duration_s: float, timeout_s: float) -> Measurement:
        self._point_no += 1
        names = self.spec.names
        name = f"{names['point_prefix']}{self._point_no}"
        point_rx = self.spec.replies["point"]

        def ours(r: T2saReply) -> bool:  # a late result for an earlier point is not this one
            pm = point_rx.fullmatch(r.body) if r.ok else None
            return pm is None or "name" not in pm.re.groupindex or pm.group("name") == name

        reply = self.command("measure", collection=names["collection"], group=names["group"], point=name,
                             timeout_s=min(timeout_s, self.options.timeout_s) + duration_s, accept=ours)
        result = self.spec.point(reply.body)
        if result is None:
            raise ProtocolError(f"t2sa: not a single-point result: {reply.body[:200]!r}", raw=reply.raw)
        _, xyz, valid = result
        if not valid:
            raise BeamBrokenError(f"t2sa: point {name} flagged invalid: {reply.body!r}", device="t2sa")
        # the measurement time robcal sent (measure_mode), or None: stock T2SA measures for
        # the SA single-point profile's time, which robcal neither sets nor knows
        sent = duration_s if self.spec.commands.get("measure_mode") else None
        return Measurement(xyz_mm=xyz, duration_s=sent, environment=self._environment,
                           status="ok")

    def _abort_internal(self) -> None:
        try:
            self.command("halt", timeout_s=2.0)
        except (RobcalError, NotImplementedError) as exc:
            log.warning("t2sa: halt: %s", exc)


__all__ = ["DEFAULT_DIALECT", "Dialect", "T2saOptions", "T2saTracker"]
