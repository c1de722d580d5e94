"""Shared plumbing for the line-protocol mock instruments: a threaded TCP server and a
pseudo-terminal "serial port", both handing complete lines to a device object.

A device implements :class:`LineDevice`: ``handle(line, link)`` is called for every received
line (terminator stripped) and answers through ``link.send(...)``; a device that speaks first
(a welcome line) also has ``connected(link)``, called once per new client connection. The
servers know nothing about the protocol. Simulated waits go through the cell's clock
(``cell.clock.sleep``), sliced so that :meth:`stop` is never held up by a long simulated
operation.

``TcpLineServer`` binds 127.0.0.1 port 0 by default (or serves a ``listener`` socket already
bound, for a device on fixed ports), sets ``ready`` once listening, exposes ``url``
(``socket://127.0.0.1:<port>``) and ``address``, and ``close_connections()`` (a dropped link);
a line longer than ``MAX_LINE_BYTES`` is dropped, or with ``overlong="close"`` ends the
connection (after the complete lines before it). A binary protocol brings its own ``framer``
(the UR mock's RTDE port). ``PtyLineServer`` exposes the slave device path as ``url`` and paces
every byte it writes (and reads) at 10 bits per byte of the configured baud rate, on the cell's
clock. Both are context managers; ``stop()`` may be called any number of times.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
import tty
import warnings
from collections.abc import Callable
from types import TracebackType
from typing import Any, Protocol

log = logging.getLogger(__name__)

#: Longest wall-clock slice of a simulated wait (s): bounds how long stop() can take.
_SLICE_WALL_S = 0.05

#: A received line longer than this (bytes) is dropped whole, as an instrument's input buffer
#: would overflow: garbage without a terminator never grows the mock's memory.
MAX_LINE_BYTES = 8192

#: Client connections served side by side; more are accepted and closed at once (an instrument
#: has a few sockets, and a flood of connections must not cost a thread each).
MAX_CONNECTIONS = 8


class Link(Protocol):
    """What a device sees of its client connection."""

    def send(self, data: bytes) -> None: ...

    def close(self) -> None: ...

    @property
    def closed(self) -> bool: ...


class LineDevice(Protocol):
    def handle(self, line: bytes, link: Link) -> None: ...


class Framer(Protocol):
    """Received bytes → complete frames (:class:`LineBuffer`: lines; a binary protocol brings its
    own, e.g. the UR mock's RTDE packages). ``overlong``: frames dropped as too long since the
    server last looked (the server resets it)."""

    overlong: int

    def feed(self, data: bytes) -> list[bytes]: ...


def sim_sleep(cell: Any, sim_s: float, stopping: threading.Event | None = None) -> None:
    """Wait ``sim_s`` simulated seconds on the cell clock, in slices, unless stopping."""
    if sim_s <= 0:
        return
    scale = float(getattr(cell.clock, "time_scale", 1.0)) or 1.0
    slice_sim = _SLICE_WALL_S * scale
    end = cell.clock.now() + sim_s
    while not (stopping is not None and stopping.is_set()):
        left = end - cell.clock.now()
        if left <= 0:
            return
        cell.clock.sleep(min(left, slice_sim))


class _Server:
    """Common life cycle: a serving thread, a ready event, stop(), context manager."""

    kind = "server"

    def __init__(self, device: LineDevice, *, name: str) -> None:
        self.device = device
        self.name = name
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._errors: list[BaseException] = []
        self._started = False
        self._stopped = False

    @property
    def url(self) -> str:
        raise NotImplementedError

    def start(self) -> _Server:
        if not self._started:
            self._started = True
            self._start()
            if not self.ready.wait(5.0):
                raise RuntimeError(f"{self.name}: did not become ready")
        return self

    def _start(self) -> None:
        raise NotImplementedError

    def _spawn(self, target: Any, *args: Any, name: str) -> threading.Thread:
        def run() -> None:
            try:
                target(*args)
            except BaseException as exc:  # stored, re-raised by check()/stop()
                if not self.stopping.is_set():
                    log.exception("%s: %s failed", self.name, name)
                    self._errors.append(exc)

        t = threading.Thread(target=run, name=f"{self.name}-{name}", daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()]  # finished clients cost nothing
        self._threads.append(t)
        t.start()
        return t

    @property
    def errors(self) -> list[BaseException]:
        """What the serving threads raised (they stop; check() re-raises the first)."""
        return list(self._errors)

    def check(self) -> None:
        """Re-raise the first exception a serving thread hit (rule: never fail silently)."""
        if self._errors:
            raise RuntimeError(f"{self.name}: serving thread failed") from self._errors[0]

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.stopping.set()
        self._stop()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(5.0)
        self.check()

    def _stop(self) -> None:
        pass

    def __enter__(self) -> Any:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def __del__(self) -> None:
        if getattr(self, "_started", False) and not getattr(self, "_stopped", True):
            warnings.warn(f"{self.name} garbage-collected while serving", ResourceWarning, stacklevel=1)


class SocketLink:
    """One client connection of a mock: ``send`` (a failed send closes it), ``close`` (shut down
    both ways, then closed; idempotent), ``closed``."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._closed = False
        self._wlock = threading.Lock()

    def send(self, data: bytes) -> None:
        if self._closed:
            return
        with self._wlock:
            try:
                self._sock.sendall(data)
            except OSError:
                self.close()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
            self._sock.close()

    @property
    def closed(self) -> bool:
        return self._closed


class LineBuffer:
    """Received bytes → complete lines (LF-terminated, a trailing CR dropped), at most
    :data:`MAX_LINE_BYTES` each: a longer line is dropped whole (counted in ``overlong``),
    including the rest of it that arrives later, up to its terminator."""

    def __init__(self, max_line: int = MAX_LINE_BYTES) -> None:
        self.max_line = max_line
        self.overlong = 0
        self._buf = bytearray()
        self._skipping = False

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        lines = []
        while True:
            idx = self._buf.find(b"\n")
            if idx < 0:
                if len(self._buf) > self.max_line:
                    if not self._skipping:
                        self.overlong += 1
                        log.warning("mock: dropping a line longer than %d bytes", self.max_line)
                    self._skipping = True
                    self._buf.clear()
                return lines
            line = bytes(self._buf[:idx])
            del self._buf[: idx + 1]
            if self._skipping or len(line) > self.max_line:
                if not self._skipping:
                    self.overlong += 1
                self._skipping = False
                continue
            if line.endswith(b"\r"):
                line = line[:-1]
            lines.append(line)


class TcpLineServer(_Server):
    """Serve ``device`` on TCP; one thread per client connection, clients one after another
    or side by side (the device serialises them). The device gets one call per received frame:
    a line by default; ``framer`` makes a fresh framer per connection for a protocol whose frames
    are not lines (:class:`Framer`). A device with ``disconnected(link)`` hears of every ended
    connection (to drop what it kept for it)."""

    kind = "tcp"

    def __init__(self, device: LineDevice, *, host: str = "127.0.0.1", port: int = 0,
                 name: str = "mock", listener: socket.socket | None = None,
                 overlong: str = "drop", framer: Callable[[], Framer] = LineBuffer) -> None:
        super().__init__(device, name=name)
        if overlong not in ("drop", "close"):
            raise ValueError(f"overlong must be 'drop' or 'close', not {overlong!r}")
        self._host = host
        self._port = port
        self._listener = listener
        self._overlong = overlong
        self._framer = framer
        self._sock: socket.socket | None = None
        self._links: list[SocketLink] = []
        self._links_lock = threading.Lock()
        self.refused_connections = 0
        self.accepted_connections = 0  # served (refused ones not counted)
        self.overlong_lines = 0

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError(f"{self.name}: not started")
        host, port = self._sock.getsockname()[:2]
        return host, port

    @property
    def url(self) -> str:
        host, port = self.address
        return f"socket://{host}:{port}"

    @property
    def connections(self) -> int:
        with self._links_lock:
            return len(self._links)

    def close_connections(self) -> None:
        """Drop every client connection now (the listener stays): a device's "disconnect"."""
        with self._links_lock:
            links = list(self._links)
        for link in links:
            link.close()

    def _start(self) -> None:
        sock = self._listener
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self._host, self._port))
            sock.listen(4)
        sock.settimeout(0.1)
        self._sock = sock
        self._spawn(self._accept_loop, name="accept")
        self.ready.set()

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self.stopping.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._links_lock:
                full = len(self._links) >= MAX_CONNECTIONS
            if full:
                self.refused_connections += 1
                with contextlib.suppress(OSError):
                    conn.close()
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.1)
            link = SocketLink(conn)
            with self._links_lock:
                self._links.append(link)
                self.accepted_connections += 1
            self._spawn(self._serve, conn, link, name="conn")

    def _serve(self, conn: socket.socket, link: SocketLink) -> None:
        buffer = self._framer()
        try:
            connected = getattr(self.device, "connected", None)
            if connected is not None:
                connected(link)
            while not self.stopping.is_set() and not link.closed:
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                lines = buffer.feed(data)
                overlong, buffer.overlong = buffer.overlong, 0
                self.overlong_lines += overlong
                for line in lines:
                    if self.stopping.is_set() or link.closed:
                        return
                    self.device.handle(line, link)
                if overlong and self._overlong == "close":
                    what = (f"a line longer than {buffer.max_line} bytes"
                            if isinstance(buffer, LineBuffer) else "an overlong frame")
                    log.error("%s: %s; connection closed", self.name, what)
                    return
        finally:
            link.close()
            with self._links_lock:
                if link in self._links:
                    self._links.remove(link)
            disconnected = getattr(self.device, "disconnected", None)
            if disconnected is not None:
                disconnected(link)

    def _stop(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self.close_connections()


class _PtyLink:
    """The master side of a pty, writing at the line's baud rate (10 bits per byte)."""

    def __init__(self, server: PtyLineServer) -> None:
        self._server = server
        self.hangups = 0

    def send(self, data: bytes) -> None:
        srv = self._server
        chunk = 8
        for i in range(0, len(data), chunk):
            if srv.stopping.is_set():
                return
            part = data[i: i + chunk]
            with contextlib.suppress(OSError):
                os.write(srv.master_fd, part)
            srv.wire_wait(len(part))

    def close(self) -> None:
        """A serial line cannot be hung up by the instrument: the reply is simply lost."""
        self.hangups += 1

    @property
    def closed(self) -> bool:
        return False


class PtyLineServer(_Server):
    """Serve ``device`` on a pseudo-terminal: clients open ``url`` (the slave path) as a serial
    port. ``cell`` supplies the clock for the byte timing (10 bits/byte at ``baudrate``)."""

    kind = "pty"

    def __init__(self, device: LineDevice, cell: Any, *, baudrate: int = 19200,
                 name: str = "mock-pty") -> None:
        super().__init__(device, name=name)
        self.cell = cell
        self.baudrate = baudrate
        self.master_fd = -1
        self._slave_fd = -1
        self._path = ""
        self.bytes_out = 0

    @property
    def url(self) -> str:
        return self._path

    @property
    def address(self) -> str:
        return self._path

    def wire_wait(self, nbytes: int) -> None:
        """Simulated time ``nbytes`` take on the line."""
        sim_sleep(self.cell, nbytes * 10.0 / self.baudrate, self.stopping)

    def _start(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        self.master_fd, self._slave_fd = master, slave  # keep the slave open: no EIO on hang-up
        self._path = os.ttyname(slave)
        self._spawn(self._serve, name="pty")
        self.ready.set()

    def _serve(self) -> None:
        link = _PtyLink(self)
        buffer = LineBuffer()
        while not self.stopping.is_set():
            r, _, _ = select.select([self.master_fd], [], [], 0.1)
            if not r:
                continue
            try:
                data = os.read(self.master_fd, 4096)
            except OSError:
                if self.stopping.is_set():
                    return
                time.sleep(0.01)
                continue
            if not data:
                continue
            for line in buffer.feed(data):
                self.wire_wait(len(line) + 2)
                self.device.handle(line, link)

    def _stop(self) -> None:
        for t in self._threads:
            t.join(2.0)
        for fd in (self.master_fd, self._slave_fd):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master_fd = self._slave_fd = -1
