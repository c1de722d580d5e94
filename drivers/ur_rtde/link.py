"""The link to the ur_rtde worker process: the process, and its two JSON-lines channels.

:class:`WorkerLink` starts :mod:`._worker` (the process that holds ur_rtde, whose constructors
may block with the GIL held) on two socket pairs: control calls and readings, each a
:class:`Channel` with one call at a time and a deadline on every call. A call that gets no
answer in time kills the worker (a :class:`~robcal.errors.DeviceTimeoutError`), a worker gone is
a :class:`~robcal.errors.ConnectionLostError` with its last output; what ur_rtde itself raised
comes back as a :class:`WorkerFault` for the driver to map.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from robcal.errors import ConnectionLostError, DeviceTimeoutError, ProtocolError

log = logging.getLogger("robcal.drivers.ur_rtde.driver")  # the back-end's one logger name


class Channel:
    """One JSON-lines socket to the worker; one call at a time (thread-safe)."""

    def __init__(self, sock: socket.socket, link: WorkerLink) -> None:
        self.sock = sock
        self.link = link
        self.lock = threading.Lock()
        self._next = 1
        self._buf = b""

    def call(self, op: str, timeout_s: float, watch: Any = None, **args: Any) -> Any:
        """Send one request and wait for its reply. ``watch`` is called every 0.1 s while
        waiting (it may raise, abandoning the call: the driver is then faulted)."""
        link = self.link
        with self.lock:
            if link.dead:
                raise ConnectionLostError("ur-rtde: the ur_rtde worker is gone")
            rid = self._next
            self._next += 1
            try:
                self.sock.sendall(json.dumps({"id": rid, "op": op, "args": args}).encode() + b"\n")
                deadline = time.monotonic() + timeout_s
                while b"\n" not in self._buf:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise TimeoutError
                    self.sock.settimeout(min(left, 0.1) if watch is not None else left)
                    try:
                        chunk = self.sock.recv(65536)
                    except TimeoutError:
                        if watch is not None and time.monotonic() < deadline:
                            watch()
                            continue
                        raise
                    if not chunk:
                        raise ConnectionResetError("worker closed the link")
                    self._buf += chunk
            except TimeoutError:
                link.kill()
                raise DeviceTimeoutError(f"ur-rtde: {op} got no answer within {timeout_s:g} s") from None
            except OSError as exc:
                link.kill()
                raise ConnectionLostError(f"ur-rtde: the ur_rtde worker died during {op} ({exc}); "
                                          f"its last output: {link.last_output()}") from exc
            line, _, self._buf = self._buf.partition(b"\n")
        reply = json.loads(line)
        if reply.get("id") != rid:
            raise ProtocolError(f"ur-rtde: worker answered request {reply.get('id')}, not {rid}")
        if reply.get("ok"):
            return reply.get("result")
        raise WorkerFault(str(reply.get("kind")), str(reply.get("error")))


class WorkerLink:
    """The worker process and its two channels: control calls and readings."""

    def __init__(self, host: str) -> None:
        here, there = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        s_here, s_there = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self.dead = False
        self.log_tail: deque[str] = deque(maxlen=40)
        worker = Path(__file__).with_name("_worker.py")
        fds = (there.fileno(), s_there.fileno())
        self.proc = subprocess.Popen(
            [sys.executable, "-I", str(worker), "--fd", str(fds[0]), "--sample-fd", str(fds[1])],
            pass_fds=fds, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
        there.close()
        s_there.close()
        self.control = Channel(here, self)
        self.readings = Channel(s_here, self)
        self._reader = threading.Thread(target=self._drain, daemon=True, name=f"ur-rtde-log-{host}")
        self._reader.start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip()
            if line:
                self.log_tail.append(line)
                log.debug("ur_rtde: %s", line)

    def call(self, op: str, timeout_s: float, **args: Any) -> Any:
        return self.control.call(op, timeout_s, **args)

    def last_output(self) -> str:
        lines = [ln for ln in self.log_tail if ln.strip()]
        return " | ".join(lines[-3:]) if lines else "(nothing)"

    def kill(self) -> None:
        self.dead = True
        if self.proc.poll() is None:
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5)
        for ch in (self.control, self.readings):
            with contextlib.suppress(OSError):
                ch.sock.close()

    def finish(self, timeout_s: float = 5.0) -> None:
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pass
        self.kill()


class WorkerFault(Exception):
    """The worker ran the call and ur_rtde raised: ``kind`` names what (the driver maps it)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
