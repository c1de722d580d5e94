"""The history's store: one database, many cells, behind one schema (``robcal history``).

A row of ``records`` per calibration or check (what goes in: :mod:`robcal.procedure.history.history`).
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
"""


from __future__ import annotations

import json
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

from robcal.errors import ConfigError, RobcalError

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
