"""A throw-away PostgreSQL server for the history tests and benches: initdb into a temporary
folder, listen on a Unix socket in that folder only (no TCP port to collide on), trust auth.

``ROBCAL_TEST_PG_URL`` points the tests at an existing server instead. As root, the server runs
as the ``postgres`` user (the server refuses to run as root) through ``runuser``. ``start()``
returns None and a reason when no server can be started (no binaries, no unprivileged user).
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path


@dataclass
class PgServer:
    url: str                  # of the maintenance database "postgres"
    data_dir: Path | None     # None: an external server
    _bindir: Path | None = None
    _prefix: tuple[str, ...] = ()

    def new_database(self) -> str:
        """A fresh empty database; returns its URL."""
        import psycopg

        name = "robcal_" + uuid.uuid4().hex[:12]
        with psycopg.connect(self.url, autocommit=True) as c:
            c.execute(f'CREATE DATABASE "{name}"')
        return _with_db(self.url, name)

    def stop(self) -> None:
        if self.data_dir is None or self._bindir is None:
            return
        subprocess.run([*self._prefix, str(self._bindir / "pg_ctl"), "-D", str(self.data_dir / "data"),
                        "-m", "immediate", "-w", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(self.data_dir, ignore_errors=True)


def _with_db(url: str, name: str) -> str:
    base, sep, query = url.partition("?")
    head, _, _ = base.rpartition("/")
    return f"{head}/{name}{sep}{query}"


def find_bindir() -> Path | None:
    env = os.environ.get("ROBCAL_PG_BIN")
    cands = [env] if env else []
    cands += sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)
    which = shutil.which("initdb")
    if which:
        cands.append(str(Path(which).parent))
    for c in cands:
        if c and (Path(c) / "initdb").exists() and (Path(c) / "pg_ctl").exists():
            return Path(c)
    return None


def start() -> tuple[PgServer | None, str]:
    ext = os.environ.get("ROBCAL_TEST_PG_URL")
    if ext:
        return PgServer(ext, None), ""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return None, "psycopg is not installed (pip install 'robcal[postgres]')"
    bindir = find_bindir()
    if bindir is None:
        return None, ("no PostgreSQL server binaries (initdb, pg_ctl) under /usr/lib/postgresql/*/bin "
                      "or on PATH")
    prefix: tuple[str, ...] = ()
    owner = None
    if os.geteuid() == 0:
        try:
            owner = pwd.getpwnam("postgres")
        except KeyError:
            return None, "running as root and there is no 'postgres' user to run the server as"
        runuser = shutil.which("runuser")
        if runuser is None:
            return None, "running as root and runuser is missing"
        prefix = (runuser, "-u", "postgres", "--")
    tmp = Path(tempfile.mkdtemp(prefix="robcal-pg-"))
    if owner is not None:
        os.chown(tmp, owner.pw_uid, owner.pw_gid)
    data, log = tmp / "data", tmp / "server.log"
    try:
        subprocess.run([*prefix, str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust",
                        "-E", "UTF8", "--no-sync"], check=True, capture_output=True, timeout=120)
        opts = f"-c listen_addresses='' -k {tmp} -c fsync=off -c max_connections=60"
        subprocess.run([*prefix, str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-o", opts,
                        "-w", "-t", "60", "start"], check=True, capture_output=True, timeout=90)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
        out = getattr(exc, "stderr", b"") or b""
        tail = log.read_text(errors="replace")[-500:] if log.exists() else ""
        shutil.rmtree(tmp, ignore_errors=True)
        return None, f"the PostgreSQL server did not start: {out.decode(errors='replace')[-300:]} {tail}"
    return PgServer(f"postgresql://postgres@/postgres?host={tmp}", tmp, bindir, prefix), ""
