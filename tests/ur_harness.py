"""Test helpers for the UR mock and driver: the mock in its own process, a side-channel client,
and ur_rtde client code run in a child process with a hard timeout (ur_rtde's constructors hold
the GIL while they block, so a hung one could not be interrupted inside the test process)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import pytest

HAVE_UR_RTDE = find_spec("rtde_control") is not None
needs_ur_rtde = pytest.mark.skipif(
    not HAVE_UR_RTDE,
    reason="ur_rtde is not installed (the 'ur' extra: wheels exist for CPython 3.11/3.12 on x86-64 "
           "Linux only)")


class MockUr:
    """``robcal mock ur`` in a child process on a free 127.0.0.N, with the test side channel."""

    def __init__(self, *args: str, cell: str | Path | None = None, log: Path | None = None) -> None:
        cmd = [sys.executable, "-m", "robcal", "-v", "mock", "ur", "--host", "auto", "--json",
               "--control-port", "-1", "--exit-on-stdin-close", *args]
        if cell is not None:
            cmd += ["--cell", str(cell)]
        self._log = open(log, "w") if log else subprocess.DEVNULL
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line:
            self.stop()
            raise RuntimeError("the mock UR did not start")
        self.addresses = json.loads(line)
        self.host: str = self.addresses["host"]
        self._ctl = socket.create_connection((self.host, self.addresses["control"]), timeout=10)
        self._rd = self._ctl.makefile("r")

    def control(self, op: str, **kw: Any) -> dict[str, Any]:
        self._ctl.sendall(json.dumps({"op": op, **kw}).encode() + b"\n")
        return json.loads(self._rd.readline())

    def state(self) -> dict[str, Any]:
        return self.control("state")

    def fault(self, kind: str, **kw: Any) -> None:
        assert self.control("fault", kind=kind, **kw) == {"ok": True}

    def stop(self) -> None:
        try:
            self._ctl.close()
        except (AttributeError, OSError):
            pass
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if hasattr(self._log, "close"):
            self._log.close()

    def __enter__(self) -> MockUr:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_client(code: str, host: str, timeout: float = 60.0) -> dict[str, Any]:
    """Run ur_rtde client ``code`` (with ``H`` = the mock's host, ``out`` a dict to fill) in a
    child process; return ``out``, or {"exception": "..."} if the code raised."""
    prog = ("import json, sys, time\nimport rtde_control, rtde_receive, dashboard_client\n"
            f"H = {host!r}\nout = {{}}\ntry:\n" + textwrap.indent(textwrap.dedent(code), "    ")
            + "\nexcept Exception as exc:\n    out['exception'] = f'{type(exc).__name__}: {exc}'\n"
            "print('RESULT ' + json.dumps(out), flush=True)\n"
            "__import__('os')._exit(0)  # skip ur_rtde's 500 ms disconnect sleeps\n")
    r = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ))
    for line in r.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])  # type: ignore[no-any-return]
    raise AssertionError(f"client failed (rc {r.returncode}): {r.stdout[-1000:]} {r.stderr[-2000:]}")
