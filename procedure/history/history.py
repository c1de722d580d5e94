"""The calibration and check history: one database, many cells (``robcal history``).

Every calibration (``result.json``) and every check (``check.json``) becomes one row of
``records`` with its provenance (configuration hash, device identities, robcal version, the
calibration it was checked against) and its figures (verification RMSE and maximum, mean
error, base and TCP change, ISO 9283 AP/RP). A row's ``uid`` is the SHA-256 of the file it came
from, so recording the same file twice (a retry, a re-import) stores it once.

Back-ends, chosen by URL (docs/check.md):

- ``sqlite:///PATH`` or a plain path: an embedded SQLite file, no server. WAL journal and an
  immediate write lock with a 60 s busy timeout, so several processes on one machine (cells
  checked in parallel) can write without losing a row.
- ``postgresql://USER@HOST/DB`` (any libpq URL): a plant's server shared by many cells, through
  psycopg 3 (extra ``robcal[postgres]``).

The DB-API drivers are used directly (``sqlite3``, ``psycopg``): the SQL is small and the same
for both except for the identity column, placeholders and the migration lock. The schema is
versioned (``robcal_schema.version``); :data:`MIGRATIONS` upgrades an older database in one
transaction under a lock (``BEGIN IMMEDIATE`` / ``pg_advisory_xact_lock``), so two processes
opening a new database at once create it once. A database newer than this robcal is refused.

Why one module of ~620 lines: one store with two back-ends (SQLite and PostgreSQL) behind one
schema and its migrations, plus the functions that turn a run folder or a check.json into a
row; splitting the dialect from the schema would spread each table's definition over two files.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import re
import sqlite3
import time
import urllib.parse
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robcal import __version__
from robcal.errors import ConfigError, InputFileError, RobcalError

ENV_URL = "ROBCAL_HISTORY_DB"
DEFAULT_NAME = "history.sqlite"
_PG_LOCK_KEY = 0x726F6263616C  # "robcal": serialises migrations across processes


class HistoryError(RobcalError):
    """The history database cannot be opened or written; the message names the URL."""


# ---- schema --------------------------------------------------------------------------------------
# Each migration is a list of statements; {id}, {real}, {bool} are filled per back-end. Never edit
# a released migration: append one.
MIGRATIONS: list[list[str]] = [
    # 1: what a check measured before drift and ISO 9283 (the CSV drift log's columns)
    [
        """CREATE TABLE records (
            id {id},
            uid TEXT NOT NULL UNIQUE,
            kind TEXT NOT NULL,
            cell TEXT NOT NULL,
            utc TEXT NOT NULL,
            robcal_version TEXT,
            config_path TEXT,
            config_sha256 TEXT,
            calibration_sha256 TEXT,
            run_dir TEXT,
            devices TEXT,
            simulated {bool},
            passed {bool},
            verdict TEXT,
            n_points INTEGER,
            rmse_mm {real},
            max_error_mm {real},
            mean_dx_mm {real},
            mean_dy_mm {real},
            mean_dz_mm {real},
            tolerance_mm {real},
            data TEXT)""",
        "CREATE INDEX records_cell_utc ON records (cell, utc)",
    ],
    # 2: drift since the calibration (cell frame), ISO 9283, where a row came from
    [
        "ALTER TABLE records ADD COLUMN source TEXT",
        "ALTER TABLE records ADD COLUMN moved TEXT",
        "ALTER TABLE records ADD COLUMN base_shift_mm {real}",
        "ALTER TABLE records ADD COLUMN base_rot_arcsec {real}",
        "ALTER TABLE records ADD COLUMN tcp_shift_mm {real}",
        "ALTER TABLE records ADD COLUMN ap_mm {real}",
        "ALTER TABLE records ADD COLUMN rp_mm {real}",
        "ALTER TABLE records ADD COLUMN exit_code INTEGER",
    ],
]
SCHEMA_VERSION = len(MIGRATIONS)

COLUMNS = ("uid", "kind", "cell", "utc", "robcal_version", "config_path", "config_sha256",
           "calibration_sha256", "run_dir", "devices", "simulated", "passed", "verdict", "n_points",
           "rmse_mm", "max_error_mm", "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm",
           "data", "source", "moved", "base_shift_mm", "base_rot_arcsec", "tcp_shift_mm", "ap_mm",
           "rp_mm", "exit_code")
BOOL_COLUMNS = ("simulated", "passed")


@dataclass(frozen=True)
class _Dialect:
    name: str
    types: dict[str, str]
    placeholder: str


_SQLITE = _Dialect("sqlite", {"id": "INTEGER PRIMARY KEY AUTOINCREMENT", "real": "REAL",
                              "bool": "INTEGER"}, "?")
_PG = _Dialect("postgresql", {"id": "BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY",
                              "real": "DOUBLE PRECISION", "bool": "BOOLEAN"}, "%s")


def default_url(near: str | Path | None = None) -> str:
    """``$ROBCAL_HISTORY_DB``, else ``history.sqlite`` beside the run folders (``near``'s parent,
    i.e. ``runs/history.sqlite`` for the default run folders)."""
    env = os.environ.get(ENV_URL, "").strip()
    if env:
        return env
    base = Path(near).resolve().parent if near is not None else Path("runs")
    return str(base / DEFAULT_NAME)


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")
_SECRET_KEYS = ("password", "sslpassword", "passfile")
URL_FORMS = "a path, sqlite:///ABS/PATH, sqlite:REL/PATH or postgresql://USER@HOST/DB"


def parse_url(url: str) -> tuple[str, str]:
    """``--db URL`` → (``"sqlite"``, the file's path) or (``"postgresql"``, the URL), before
    anything opens it; anything else is a :class:`ConfigError` naming the forms:

    - a plain path (``runs/history.sqlite``), ``sqlite:REL/PATH`` (relative to the working folder),
      ``sqlite:///ABS/PATH`` (absolute; ``sqlite:////ABS/PATH`` too);
    - ``postgresql://…`` or ``postgres://…`` (a libpq URL).

    Refused: another scheme (``mysql://``), a libpq keyword string (``host=… dbname=…``: write it
    as a URL), ``sqlite://NAME`` (a host part: SQLite has none; today's meaning would be
    ``/NAME``), a SQLite URL with no path."""
    shown = describe_url(url)
    u = url.strip()
    if not u:
        raise ConfigError(f"--db {url!r}: empty; expected {URL_FORMS}")
    m = _SCHEME.match(u)
    if m and len(m.group(1)) > 1:  # a one-letter "scheme" would be a Windows drive
        scheme = m.group(1).lower()
        if scheme in ("postgresql", "postgres"):
            if not u[len(scheme) + 1:].startswith("//"):
                raise ConfigError(f"--db {shown!r}: expected postgresql://USER@HOST/DB")
            return "postgresql", u
        if scheme != "sqlite":
            raise ConfigError(f"--db {shown!r}: unknown scheme {scheme + '://'!r}; expected {URL_FORMS}")
        rest = u[len("sqlite:"):]
        if rest.startswith("//"):
            path = rest[2:]
            if not path.startswith("/"):
                raise ConfigError(f"--db {shown!r}: sqlite:// with a host part ({path.split('/')[0]!r});"
                                  f" expected sqlite:///ABS/PATH or sqlite:REL/PATH")
            path = "/" + path.lstrip("/")
        else:
            path = rest
        if not path.strip("/"):
            raise ConfigError(f"--db {shown!r}: no file path; expected {URL_FORMS}")
        return "sqlite", path
    if re.match(r"^\w+\s*=", u):
        raise ConfigError(f"--db {shown!r}: a libpq keyword string is not accepted; write it as a URL "
                          "(postgresql://USER@HOST:PORT/DB?sslmode=…)")
    return "sqlite", u


def check_url(url: str, *, write: bool = True) -> tuple[str, str]:
    """:func:`parse_url`, and for a SQLite file that will be written: its folder can be made
    and written (checked before a run or check starts, so a finished check never fails to be
    stored for it). Errors name the URL (exit 2)."""
    kind, target = parse_url(url)
    if kind != "sqlite" or not write:
        return kind, target
    shown = describe_url(url)
    p = Path(target)
    if p.is_dir():
        raise ConfigError(f"--db {shown!r}: {p} is a folder; expected a database file")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"--db {shown!r}: {parent} is not a folder (a regular file is in the path)")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ConfigError(f"--db {shown!r}: {p if p.exists() else parent} is not writable")
    return kind, target


def describe_url(url: str) -> str:
    """The URL without a password (the userinfo's, and ``password=`` in the query string), for
    messages."""
    out = url
    if "://" in out and "@" in out.split("://", 1)[1].split("/", 1)[0]:
        scheme, rest = out.split("://", 1)
        netloc, sep, tail = rest.partition("/")
        cred, host = netloc.rsplit("@", 1)
        out = f"{scheme}://{cred.split(':', 1)[0]}@{host}{sep}{tail}"
    keys = "|".join(_SECRET_KEYS)
    out = re.sub(rf"(?i)([?&]({keys})=)[^&#]*", r"\1***", out)
    return re.sub(rf"(?i)(\b({keys})\s*=\s*)('[^']*'|\S+)", r"\1***", out)


class History:
    """One open history database. Use as a context manager or call :meth:`close`."""

    def __init__(self, url: str, *, migrate: bool = True, target_version: int | None = None,
                 readonly: bool = False) -> None:
        """``readonly``: for reading (``robcal history``): never creates, migrates or writes (a
        SQLite file opened ``mode=ro``, a PostgreSQL session READ ONLY), so a reader never waits
        behind a writer; a database that does not exist is an error."""
        self.url = url
        self._where = describe_url(url)
        self.readonly = readonly
        kind, target = parse_url(url)
        if kind == "postgresql":
            self.dialect = _PG
            try:
                import psycopg
            except ImportError as exc:
                raise HistoryError(f"{self._where}: PostgreSQL needs psycopg (pip install "
                                   "'robcal[postgres]')") from exc
            try:
                self._conn: Any = psycopg.connect(url, autocommit=True, connect_timeout=10)
                if readonly:
                    self._conn.execute("SET SESSION CHARACTERISTICS AS TRANSACTION READ ONLY")
            except psycopg.Error as exc:
                raise HistoryError(f"{self._where}: cannot connect: "
                                   f"{describe_url(_one_line(exc))}") from exc
            self._errors: tuple[type[BaseException], ...] = (psycopg.Error,)
        else:
            self.dialect = _SQLITE
            path = Path(target)
            try:
                if readonly:
                    if not path.is_file():
                        raise HistoryError(f"{self._where}: no such history database"
                                           + (" (a folder)" if path.is_dir() else ""))
                    uri = "file:" + urllib.parse.quote(str(path.resolve())) + "?mode=ro"
                    self._conn = sqlite3.connect(uri, uri=True, timeout=60.0, isolation_level=None)
                    self._conn.execute("PRAGMA busy_timeout = 60000")
                else:
                    check_url(url)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    self._conn = sqlite3.connect(path, timeout=60.0, isolation_level=None)
                    self._conn.execute("PRAGMA busy_timeout = 60000")
                    self._wal()
            except sqlite3.Error as exc:
                raise HistoryError(f"{self._where}: cannot open: {exc}") from exc
            except OSError as exc:
                raise HistoryError(f"{self._where}: cannot open: {exc.strerror or exc}") from exc
            self._errors = (sqlite3.Error,)
        if readonly:
            self._check_readable()
        elif migrate:
            self.migrate(target_version)

    def _check_readable(self) -> None:
        """A reader's schema check, without a write transaction."""
        try:
            rows = self._query("SELECT version FROM robcal_schema")
        except HistoryError as exc:
            self.close()
            raise HistoryError(f"{self._where}: not a robcal history database ({exc})") from None
        current = _schema_version(rows[0][0] if rows else 0, self._where)
        if current > SCHEMA_VERSION:
            self.close()
            raise HistoryError(f"{self._where}: schema version {current} was written by a newer "
                               f"robcal (this one knows up to {SCHEMA_VERSION}); upgrade robcal")

    def _wal(self, timeout_s: float = 60.0) -> None:
        """WAL journal (persistent in the file): readers never block the writer; a second writer
        waits for the lock. Switching modes ignores the busy timeout, so processes opening a new
        file at once retry here (bounded)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self._conn.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                    self._conn.execute("PRAGMA journal_mode = WAL")
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    # ---- plumbing ------------------------------------------------------------------------------
    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> History:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _sql(self, sql: str) -> str:
        return sql.replace("?", self.dialect.placeholder) if self.dialect is _PG else sql

    @contextmanager
    def _write(self) -> Iterator[Any]:
        """One write transaction holding the database's write lock until it commits."""
        cur = self._conn.cursor()
        try:
            if self.dialect is _SQLITE:
                cur.execute("BEGIN IMMEDIATE")
            else:
                cur.execute("BEGIN")
            yield cur
            cur.execute("COMMIT")
        except BaseException as exc:
            try:
                cur.execute("ROLLBACK")
            except self._errors:
                pass
            if isinstance(exc, self._errors):
                raise HistoryError(f"{self._where}: {_one_line(exc)}") from exc
            raise
        finally:
            cur.close()

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        cur = self._conn.cursor()
        try:
            cur.execute(self._sql(sql), tuple(params))
            return list(cur.fetchall())
        except self._errors as exc:
            raise HistoryError(f"{self._where}: {_one_line(exc)}") from exc
        finally:
            cur.close()

    # ---- schema --------------------------------------------------------------------------------
    def version(self) -> int:
        try:
            rows = self._query("SELECT version FROM robcal_schema")
        except HistoryError:  # no schema table yet (autocommit: nothing to roll back)
            return 0
        return _schema_version(rows[0][0], self._where) if rows else 0

    def migrate(self, target: int | None = None) -> int:
        """Bring the schema to ``target`` (default the newest); returns the version reached."""
        target = SCHEMA_VERSION if target is None else target
        self.__dict__.pop("_cols", None)
        with self._write() as cur:
            if self.dialect is _PG:
                cur.execute("SELECT pg_advisory_xact_lock(%s)", (_PG_LOCK_KEY,))
            cur.execute("CREATE TABLE IF NOT EXISTS robcal_schema (version INTEGER NOT NULL)")
            cur.execute("SELECT version FROM robcal_schema")
            row = cur.fetchone()
            current = _schema_version(row[0], self._where) if row else 0
            if row is None:
                cur.execute("INSERT INTO robcal_schema (version) VALUES (0)")
            if current > SCHEMA_VERSION:
                raise HistoryError(f"{self._where}: schema version {current} was written by a newer "
                                   f"robcal (this one knows up to {SCHEMA_VERSION}); upgrade robcal")
            for v in range(current, target):
                for stmt in MIGRATIONS[v]:
                    cur.execute(stmt.format(**self.dialect.types))
            if target > current:
                cur.execute(self._sql("UPDATE robcal_schema SET version = ?"), (target,))
        return max(current, target)

    # ---- rows ----------------------------------------------------------------------------------
    def add(self, record: dict[str, Any]) -> bool:
        """Store one record; False when a record with its uid is already there."""
        return self.add_many([record]) == 1

    def add_many(self, records: Iterable[dict[str, Any]]) -> int:
        """Store records in one transaction; returns how many were new."""
        cols = [c for c in COLUMNS if c in self._columns()]
        sql = self._sql(f"INSERT INTO records ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))}) "
                        "ON CONFLICT (uid) DO NOTHING")
        n = 0
        with self._write() as cur:
            for rec in records:
                missing = [k for k in ("uid", "kind", "cell", "utc") if not rec.get(k)]
                if missing:
                    raise ConfigError(f"history record without {', '.join(missing)}")
                cur.execute(sql, tuple(_to_db(c, rec.get(c), self.dialect) for c in cols))
                n += max(cur.rowcount, 0)
        return n

    def _columns(self) -> set[str]:
        if not hasattr(self, "_cols"):
            if self.dialect is _SQLITE:
                rows = self._query("PRAGMA table_info(records)")
                self._cols = {r[1] for r in rows}
            else:
                rows = self._query("SELECT column_name FROM information_schema.columns "
                                   "WHERE table_name = 'records' AND table_schema = current_schema()")
                self._cols = {r[0] for r in rows}
        return self._cols

    def rows(self, *, cell: str | None = None, since: str | None = None, kind: str | None = None,
             limit: int | None = None) -> list[dict[str, Any]]:
        """Records, oldest first, optionally of one cell, from a UTC date/time on, of one kind."""
        cols = [c for c in COLUMNS if c in self._columns()]
        where, params = [], []
        if cell:
            where.append("cell = ?")
            params.append(cell)
        if since:
            where.append("utc >= ?")
            params.append(since)
        if kind:
            where.append("kind = ?")
            params.append(kind)
        sql = f"SELECT id, {', '.join(cols)} FROM records"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY utc, id"
        if limit:
            sql += f" LIMIT {int(limit)}"
        out = []
        for r in self._query(sql, params):
            d = dict(zip(["id", *cols], r, strict=True))
            for c in BOOL_COLUMNS:
                if d.get(c) is not None:
                    d[c] = bool(d[c])
            out.append(d)
        return out

    def count(self) -> int:
        return int(self._query("SELECT COUNT(*) FROM records")[0][0])

    def cells(self) -> list[str]:
        return [r[0] for r in self._query("SELECT DISTINCT cell FROM records ORDER BY cell")]


def _schema_version(v: Any, where: str) -> int:
    """``robcal_schema.version`` as an int, or a one-line error (a hand-edited or foreign table)."""
    if isinstance(v, bool) or not isinstance(v, int):
        try:
            if isinstance(v, str) and v.strip().lstrip("-").isdigit():
                return int(v)
        except ValueError:
            pass
        raise HistoryError(f"{where}: robcal_schema.version is {v!r:.40}, not an integer: not a "
                           "database robcal wrote (or it was edited)")
    return v


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _to_db(col: str, v: Any, dialect: _Dialect) -> Any:
    if v is None:
        return None
    if col in BOOL_COLUMNS:
        return bool(v) if dialect is _PG else int(bool(v))
    if col in ("devices", "data") and not isinstance(v, str):
        return json.dumps(v, sort_keys=True, allow_nan=False)
    return v


# ---- records from robcal's files -----------------------------------------------------------------
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _mean_xyz(errors: Any) -> list[float | None]:
    if not errors:
        return [None, None, None]
    n = len(errors)
    return [sum(float(e[k]) for e in errors) / n for k in range(3)]


def record_from_result(path: str | Path, *, cell: str | None = None) -> dict[str, Any]:
    """The history record of a calibration's ``result.json``."""
    p = Path(path)
    res = _load_json(p)
    v = res.get("verification") or {}
    prov = res.get("provenance") or {}
    dx, dy, dz = _mean_xyz(v.get("errors_xyz_mm"))
    keep = ("tracker_from_base", "tcp_mm", "covariance", "uncertainty", "cell_from_base",
            "tracker_from_base_kuka", "dry_run")
    summary = {k: res[k] for k in keep if k in res}
    summary["verification"] = {k: val for k, val in v.items() if k != "errors_xyz_mm"}
    cf = res.get("cell_frame")
    if isinstance(cf, dict):
        keys = ("located", "cell_from_base", "cell_from_base_covariance", "warnings")
        summary["cell_frame"] = {k: cf.get(k) for k in keys}
    return {
        "uid": "calibration:" + _sha256(p), "kind": "calibration", "source": "run",
        "cell": cell or (res.get("cell") if isinstance(res.get("cell"), str) else None) or res.get("name")
        or p.parent.name,
        "utc": res.get("created_utc") or _utc_now(), "robcal_version": res.get("robcal_version"),
        "config_path": prov.get("config_path"), "config_sha256": prov.get("config_sha256"),
        "calibration_sha256": _sha256(p), "run_dir": str(p.parent.resolve()),
        "devices": prov.get("devices") or res.get("devices"), "simulated": "dry_run" in res,
        "passed": v.get("passed") if v.get("n_points") else None,
        "verdict": ("verification " + ("passed" if v.get("passed") else "failed")) if v.get("n_points")
        else "not verified",
        "n_points": v.get("n_points"), "rmse_mm": v.get("rmse_mm"), "max_error_mm": v.get("max_error_mm"),
        "mean_dx_mm": dx, "mean_dy_mm": dy, "mean_dz_mm": dz, "tolerance_mm": v.get("tolerance_mm"),
        "data": summary, "exit_code": 0,
    }


def record_from_check(path: str | Path, *, cell: str | None = None) -> dict[str, Any]:
    """The history record of a check's ``check.json``."""
    p = Path(path)
    res = _load_json(p)
    c = res.get("check") or {}
    if not c:
        raise InputFileError(f"{p}: no 'check': expected a robcal check.json")
    mean = c.get("mean_error_xyz_mm") or [None, None, None]
    drift = res.get("drift") or {}
    iso = res.get("iso9283") or {}
    data = {k: res[k] for k in ("drift", "iso9283", "tracker_location") if k in res}
    data["check"] = {k: v for k, v in c.items() if k not in ("errors_xyz_mm", "labels")}
    return {
        "uid": "check:" + _sha256(p), "kind": "check", "source": "check",
        "cell": cell or res.get("cell") or res.get("name") or Path(res.get("config", "check")).stem,
        "utc": res.get("utc") or _utc_now(), "robcal_version": res.get("robcal_version"),
        "config_path": res.get("config"), "config_sha256": res.get("config_sha256"),
        "calibration_sha256": c.get("calibration_sha256"), "run_dir": str(p.parent.resolve()),
        "devices": res.get("devices"), "simulated": bool(res.get("simulated")),
        "passed": c.get("passed"), "verdict": res.get("verdict") or c.get("verdict"),
        "n_points": c.get("n_points"), "rmse_mm": c.get("rmse_mm"), "max_error_mm": c.get("max_error_mm"),
        "mean_dx_mm": mean[0], "mean_dy_mm": mean[1], "mean_dz_mm": mean[2],
        "tolerance_mm": c.get("tolerance_mm"),
        "moved": drift.get("verdict_short"), "base_shift_mm": drift.get("translation_mm"),
        "base_rot_arcsec": drift.get("rotation_arcsec"), "tcp_shift_mm": drift.get("tcp_change_mm"),
        "ap_mm": iso.get("ap_mm"), "rp_mm": iso.get("rp_mm"), "exit_code": res.get("exit_code"),
        "data": data,
    }


def record_from_file(path: str | Path, *, cell: str | None = None) -> dict[str, Any]:
    """A run folder (its check.json or result.json) or either file."""
    p = Path(path)
    if p.is_dir():
        for name, fn in (("check.json", record_from_check), ("result.json", record_from_result)):
            if (p / name).exists():
                return fn(p / name, cell=cell)
        raise InputFileError(f"{p}: neither check.json nor result.json in this folder")
    if p.name == "check.json" or "check" in _load_json(p):
        return record_from_check(p, cell=cell)
    return record_from_result(p, cell=cell)


def _load_json(p: Path) -> dict[str, Any]:
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{p}: line {exc.lineno}: not JSON ({exc.msg})") from exc
    if not isinstance(data, dict):
        raise InputFileError(f"{p}: expected a JSON object")
    return data


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# ---- the CSV drift log of earlier checks ---------------------------------------------------------
CSV_HEADER = ("utc", "config", "calibration_sha256", "n_points", "rmse_mm", "max_error_mm",
              "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm", "passed")


def records_from_csv(path: str | Path, *, cell: str | None = None) -> list[dict[str, Any]]:
    """The rows of a ``robcal check --history FILE.csv`` drift log as records (uid: the file
    line's hash, so importing the same log twice adds nothing)."""
    p = Path(path)
    try:
        fh = open(p, newline="", encoding="utf-8")
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    out = []
    try:
        with fh:
            out = _csv_rows(p, fh, cell)
    except UnicodeDecodeError as exc:
        raise InputFileError(f"{p}: not UTF-8 text (byte {exc.start}): expected a robcal check "
                             "--history drift log") from None
    return out


_CSV_NUMBERS = ("rmse_mm", "max_error_mm", "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm")
_CSV_NONNEGATIVE = ("rmse_mm", "max_error_mm", "tolerance_mm")


def _csv_rows(p: Path, fh: Any, cell: str | None) -> list[dict[str, Any]]:
    out = []
    reader = csv.reader(fh)
    head = next(reader, None)
    if head is None or tuple(h.strip() for h in head) != CSV_HEADER:
        raise InputFileError(f"{p}: line 1: expected the header {','.join(CSV_HEADER)}")
    for line_no, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != len(CSV_HEADER):
            raise InputFileError(f"{p}: line {line_no}: expected {len(CSV_HEADER)} fields, "
                                 f"got {len(row)}")
        d = dict(zip(CSV_HEADER, row, strict=True))
        nums = {}
        for k in _CSV_NUMBERS:
            try:
                nums[k] = float(d[k])
            except ValueError:
                raise InputFileError(f"{p}: line {line_no}: not a number (column {k}: "
                                     f"{d[k]!r:.40})") from None
            if not math.isfinite(nums[k]) or (k in _CSV_NONNEGATIVE and nums[k] < 0):
                raise InputFileError(f"{p}: line {line_no}: column {k}: expected a finite"
                                     f"{' non-negative' if k in _CSV_NONNEGATIVE else ''} number, "
                                     f"got {d[k]!r:.40}")
        try:
            n_points = int(d["n_points"])
        except ValueError:
            raise InputFileError(f"{p}: line {line_no}: column n_points: expected a whole number, "
                                 f"got {d['n_points']!r:.40}") from None
        if n_points < 0:
            raise InputFileError(f"{p}: line {line_no}: column n_points: expected a count (0 or "
                                 f"more), got {n_points}")
        if d["passed"] not in ("yes", "no"):
            raise InputFileError(f"{p}: line {line_no}: column passed: expected yes or no, "
                                 f"got {d['passed']!r}")
        utc = d["utc"].strip()
        try:
            time.strptime(utc, "%Y-%m-%dT%H:%M:%SZ")
        except ValueError as exc:
            raise InputFileError(f"{p}: line {line_no}: column utc: expected "
                                 f"YYYY-MM-DDTHH:MM:SSZ, got {utc!r}") from exc
        passed = d["passed"] == "yes"
        out.append({
            "uid": "csv:" + hashlib.sha256(",".join(row).encode()).hexdigest(), "kind": "check",
            "source": f"csv-import {p.name}", "cell": cell or Path(d["config"]).stem, "utc": utc,
            "config_path": d["config"], "calibration_sha256": d["calibration_sha256"],
            "n_points": n_points, "passed": passed, **nums,
            "verdict": "holds" if passed else "recalibrate", "exit_code": 0 if passed else 4,
        })
    return out


def record_quietly(url: str, path: str | Path, *, cell: str | None = None) -> tuple[bool, str]:
    """Record a finished run or check; a database problem is reported, never fatal (the run's
    files are already written). Returns (stored, message)."""
    try:
        rec = record_from_file(path, cell=cell)
        with History(url) as db:
            new = db.add(rec)
        return True, (f"history: {'recorded in' if new else 'already in'} {describe_url(url)}")
    except RobcalError as exc:
        return False, f"history: not recorded: {exc}"


def normalise_since(s: str) -> str:
    """``--since`` DATE (YYYY-MM-DD) or DATE-TIME (…THH:MM[:SS][Z]) → the stored UTC form."""
    t = s.strip()
    full = "%Y-%m-%dT%H:%M:%SZ"
    for fmt, out in (("%Y-%m-%d", "%Y-%m-%dT00:00:00Z"), ("%Y-%m-%dT%H:%M", "%Y-%m-%dT%H:%M:00Z"),
                     ("%Y-%m-%dT%H:%M:%S", full), (full, full)):
        try:
            return time.strftime(out, time.strptime(t, fmt))
        except ValueError:
            continue
    raise ConfigError(f"--since {s!r}: expected YYYY-MM-DD or YYYY-MM-DDTHH:MM[:SS] (UTC)")


# ---- control chart ----------------------------------------------------------------------------
EWMA_LAMBDA = 0.2
EWMA_L = 3.0
EWMA_BASELINE = 10


@dataclass(frozen=True)
class Ewma:
    """An EWMA control chart of a series (Montgomery, *Introduction to Statistical Quality
    Control*, ch. 9): ``z_i = λ x_i + (1 − λ) z_{i−1}``, ``z_0 = μ0``, limits
    ``μ0 ± L σ √(λ/(2−λ) · (1 − (1−λ)^{2i}))``. μ0 and σ (mean moving range / 1.128) come from the
    first ``baseline`` values (the period after the calibration, taken as in control). σ = 0
    (identical baseline values, e.g. a cell whose checks repeat to the printed digit) gives no
    control limits (NaN) and nothing out of control, and ``note`` says so: a zero-width band
    would mark every later rounding difference."""

    z: list[float]
    lower: list[float]
    upper: list[float]
    center: float
    sigma: float
    out_of_control: list[bool]
    #: why there are no limits (a zero spread), else ""
    note: str = ""


def ewma(x: Sequence[float], *, lam: float = EWMA_LAMBDA, L: float = EWMA_L,
         baseline: int = EWMA_BASELINE) -> Ewma:
    vals = [float(v) for v in x]
    if not vals:
        return Ewma([], [], [], float("nan"), float("nan"), [])
    base = vals[:max(2, min(baseline, len(vals)))]
    mu = sum(base) / len(base)
    mr = [abs(b - a) for a, b in itertools.pairwise(base)]
    sigma = (sum(mr) / len(mr)) / 1.128 if mr else 0.0
    if not sigma > 0.0:  # identical baseline values (or one): no spread, so no control limits
        z, prev = [], mu
        for v in vals:
            prev = lam * v + (1 - lam) * prev
            z.append(prev)
        nan = float("nan")
        why = ("no control limits: the baseline checks have no spread (σ = 0)" if mr else
               "no control limits: one check gives no spread")
        return Ewma(z, [nan] * len(vals), [nan] * len(vals), mu, 0.0, [False] * len(vals), why)
    z, lo, hi, out = [], [], [], []
    prev = mu
    for i, v in enumerate(vals, start=1):
        prev = lam * v + (1 - lam) * prev
        w = L * sigma * (lam / (2 - lam) * (1 - (1 - lam) ** (2 * i))) ** 0.5
        z.append(prev)
        lo.append(mu - w)
        hi.append(mu + w)
        out.append(not (mu - w <= prev <= mu + w))
    return Ewma(z, lo, hi, mu, sigma, out)


# ---- a run that stopped: a subscriber to the runner's records ------------------------------------
class StopRecorder:
    """Records a run or check that a device fault (or the operator) stopped, so an unattended
    check that never finished still shows in the history (exit code 3 for a device fault, 130 /
    143 when SIGINT / SIGTERM interrupted it).

    A subscriber to the runner's records (``execute(..., subscribers=[StopRecorder(...)])``): it
    counts the faults (beam breaks, retries) and, on a ``stop`` record that is not ``completed``,
    writes one record with the journal's provenance. A finished run is recorded from its output
    file instead (:func:`record_quietly`), which also carries the figures."""

    def __init__(self, url: str, *, kind: str, cell: str, out_dir: str | Path) -> None:
        self.url, self.kind, self.cell, self.out_dir = url, kind, cell, Path(out_dir)
        self.faults: list[dict[str, Any]] = []
        self.message: str | None = None
        self.stored = False

    def __call__(self, record: dict[str, Any]) -> None:
        kind = record.get("type")
        if kind == "fault":
            self.faults.append({k: record.get(k) for k in ("seq", "during", "error", "message")})
        elif kind == "stop" and record.get("reason") in ("stopped", "interrupted", "aborted"):
            self.stored, self.message = self.store(record)

    def store(self, stop: dict[str, Any]) -> tuple[bool, str]:
        start: dict[str, Any] = {}
        jpath = self.out_dir / "journal.jsonl"
        try:
            from robcal.procedure.setup.journal import read_journal

            start = dict(read_journal(jpath).start or {})
        except (RobcalError, OSError):
            pass
        reason = stop.get("reason")
        interrupted = reason in ("interrupted", "aborted")
        sig = str(stop.get("signal") or "SIGINT")
        exit_code = int(stop.get("exit_code") or 130) if interrupted else 3
        utc = _utc_now()
        msg = str(stop.get("message") or reason)
        if reason == "interrupted":
            verdict = f"interrupted ({sig}): the robot was stopped; resumable"
        elif reason == "aborted":
            verdict = f"aborted ({sig} twice): stopped at once; resumable"
        else:
            verdict = f"device fault: {msg}"
        rec = {
            "uid": "stop:" + hashlib.sha256(f"{self.out_dir.resolve()}|{utc}|{msg}".encode()).hexdigest(),
            "kind": self.kind, "cell": self.cell, "utc": utc, "source": "stopped",
            "robcal_version": __version__, "config_path": start.get("config_path"),
            "config_sha256": start.get("config_sha256"), "run_dir": str(self.out_dir.resolve()),
            "devices": start.get("devices"), "passed": None, "exit_code": exit_code,
            "verdict": verdict[:500],
            "data": {"stop": {k: stop.get(k) for k in ("reason", "signal", "message")},
                     "faults": self.faults[-50:],
                     "resumable": True},
        }
        try:
            with History(self.url) as db:
                db.add(rec)
        except RobcalError as exc:
            return False, f"history: the stop was not recorded: {exc}"
        return True, f"history: the stop was recorded in {describe_url(self.url)}"
