"""Byte streams for line-oriented instruments, opened from pyserial URLs.

Every tracker link is opened with :func:`serial.serial_for_url`, so a test, a lab serial port
and a wire log are only different URLs:

===============================  ==========================================================
``/dev/ttyUSB0``                 a serial device (``?baudrate=19200`` may be appended)
``socket://127.0.0.1:5501``      TCP (a mock, a WLAN instrument, a serial-to-LAN bridge)
``rfc2217://host:port``          a remote serial port (RFC 2217)
``loop://``                      in-memory loop-back (unit tests)
``spy://<url>?file=wire.log``    any of the above, with a wire log
===============================  ==========================================================

URL options that neither pyserial's handler nor this module understands are a
:class:`~robcal.errors.ConfigError` (never silently ignored). Reads are deadline based: the
reader collects bytes until the terminator and raises
:class:`~robcal.errors.DeviceTimeoutError` when the deadline passes; it never decides "the
reply is complete" from silence.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
import urllib.parse
import warnings
from types import TracebackType

import serial

from robcal.errors import ConfigError, ConnectionLostError, DeviceTimeoutError, ProtocolError

log = logging.getLogger(__name__)

#: Query options accepted on a plain device path (``/dev/ttyUSB0?baudrate=115200``).
DEVICE_OPTIONS = ("baudrate",)

#: Query options pyserial's URL handlers understand, per scheme (checked before opening, so an
#: unknown option is always a ConfigError naming the URL; pyserial 3.5's own loop:// message
#: formatting is broken).
URL_OPTIONS: dict[str, frozenset[str]] = {
    "socket": frozenset({"logging"}),
    "loop": frozenset({"logging"}),
    "rfc2217": frozenset({"logging", "ign_set_control", "poll_modem", "timeout"}),
    "spy": frozenset({"file", "color", "raw", "all"}),
}

#: Read chunk while waiting for a terminator (bytes).
_CHUNK = 4096

#: The longest line a reader keeps waiting for (bytes): an instrument's reply is a few hundred
#: bytes; a stream of bytes without a terminator is dropped with a ProtocolError instead of
#: growing the buffer without bound.
MAX_LINE_BYTES = 65536


def split_device_options(url: str) -> tuple[str, dict[str, int]]:
    """Split ``/dev/ttyUSB0?baudrate=9600`` into the device path and its options.

    URLs with a scheme (``socket://`` ...) are returned unchanged: their options belong to
    pyserial's handler, which rejects unknown ones itself.
    """
    if "://" in url:
        check_url_options(url)
        return url, {}
    if "?" not in url:
        return url, {}
    path, _, query = url.partition("?")
    options: dict[str, int] = {}
    for key, values in urllib.parse.parse_qs(query, keep_blank_values=True).items():
        if key not in DEVICE_OPTIONS:
            raise ConfigError(f"{url!r}: unknown option {key!r} for a serial device "
                              f"(expected {path}[?baudrate=N])")
        try:
            options[key] = int(values[-1])
        except ValueError:
            raise ConfigError(f"{url!r}: option {key!r} must be an integer") from None
    return path, options


def check_url_options(url: str) -> None:
    """Raise :class:`ConfigError` for an unknown scheme or query option in ``url``."""
    scheme, _, rest = url.partition("://")
    if scheme not in URL_OPTIONS:
        raise ConfigError(f"{url!r}: unknown URL scheme {scheme!r} (known: "
                          f"{', '.join(s + '://' for s in URL_OPTIONS)}, or a device path)")
    body, _, query = rest.partition("?")
    for key in urllib.parse.parse_qs(query, keep_blank_values=True):
        if key not in URL_OPTIONS[scheme]:
            raise ConfigError(f"{url!r}: unknown option {key!r} for {scheme}:// (known: "
                              f"{', '.join(sorted(URL_OPTIONS[scheme]))})")
    if scheme == "spy" and "://" in body:
        check_url_options(body)
    if scheme in ("socket", "rfc2217"):
        check_host_port(url, body)


def check_host_port(url: str, body: str) -> None:
    """``HOST:PORT`` of a network URL: a host and a port 1..65535 (pyserial's own messages for
    a missing or out-of-range port are internal errors, not advice)."""
    host, sep, port = body.rstrip("/").rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"{url!r}: expected {url.partition('://')[0]}://HOST:PORT with a port "
                          "1..65535 (e.g. socket://192.168.0.10:1212)")


class LineStream:
    """A byte stream with a terminator-based, deadline-based line reader.

    ``url`` is any pyserial URL (see the module docstring). ``baudrate`` applies to serial
    devices (ignored by ``socket://``). The stream is opened by :meth:`open` (or the context
    manager); :meth:`close` may be called any number of times.
    """

    def __init__(self, url: str, *, baudrate: int = 19200, write_timeout_s: float = 5.0) -> None:
        self.url = url
        self.baudrate = baudrate
        self.write_timeout_s = write_timeout_s
        self._port: serial.SerialBase | None = None
        self._buffer = bytearray()

    # ---- lifecycle ---------------------------------------------------------------------
    def open(self) -> LineStream:
        """Open (or re-open) the stream and discard anything already buffered."""
        if self._port is not None:
            return self
        path, options = split_device_options(self.url)
        baudrate = options.get("baudrate", self.baudrate)
        try:
            port = serial.serial_for_url(path, baudrate=baudrate, timeout=0.1,
                                         write_timeout=self.write_timeout_s)
        except ValueError as exc:  # pyserial: unknown scheme
            raise ConfigError(f"tracker URL {self.url!r}: {exc}") from exc
        except serial.SerialException as exc:
            text = str(exc)
            if "expected a string in the form" in text or "unknown option" in text:
                raise ConfigError(f"tracker URL {self.url!r}: {text}") from exc
            raise ConnectionLostError(f"cannot open {self.url!r}: {text}") from exc
        self._port = port
        self.flush_input()
        log.debug("opened %s", self.url)
        return self

    def close(self, *, reconnecting: bool = False) -> None:
        """Close the stream. Safe to call any number of times.

        pyserial's ``socket://`` handler sleeps 0.3 s after closing its socket, "in case of quick
        reconnects, give the server some time": only :meth:`reopen` reconnects at once, so a
        final close shuts the socket itself and skips that pause (0.3 s off every session's end).
        """
        port, self._port = self._port, None
        self._buffer.clear()
        if port is None:
            return
        # pyserial's socket:// handler (serial.urlhandler.protocol_socket) keeps its socket here
        sock = getattr(port, "_socket", None) if type(port).__module__.endswith("protocol_socket") else None
        if not reconnecting and sock is not None and getattr(port, "is_open", False):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                sock.close()
            port._socket = None
            port.is_open = False
            return
        try:
            port.close()
        except (OSError, serial.SerialException):  # already gone
            pass

    def reopen(self) -> None:
        """Close and open again (after a dropped link); flushes both ways."""
        self.close(reconnecting=True)
        self.open()

    def __enter__(self) -> LineStream:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_port", None) is not None:
            warnings.warn(f"LineStream({self.url!r}) garbage-collected while open", ResourceWarning,
                          stacklevel=1)
            self.close()

    def _require(self) -> serial.SerialBase:
        if self._port is None:
            raise ConnectionLostError(f"{self.url}: stream is not open")
        return self._port

    # ---- I/O -----------------------------------------------------------------------------
    def flush_input(self) -> int:
        """Discard every byte received so far (the OS buffer and ours); returns how many."""
        port = self._require()
        dropped = len(self._buffer)
        self._buffer.clear()
        try:
            waiting = port.in_waiting
            if waiting:
                dropped += len(port.read(waiting))
            port.reset_input_buffer()
        except (OSError, serial.SerialException) as exc:
            raise ConnectionLostError(f"{self.url}: link lost while flushing: {exc}") from exc
        if dropped:
            log.debug("%s: flushed %d stale bytes", self.url, dropped)
        return dropped

    def write(self, data: bytes) -> None:
        port = self._require()
        try:
            port.write(data)
            port.flush()
        except serial.SerialTimeoutException as exc:
            raise DeviceTimeoutError(f"{self.url}: write timed out") from exc
        except (OSError, serial.SerialException) as exc:
            raise ConnectionLostError(f"{self.url}: link lost while writing: {exc}") from exc

    def read_line(self, terminator: bytes = b"\r\n", timeout_s: float = 5.0) -> bytes:
        """The next line without its terminator, waiting at most ``timeout_s`` (wall seconds).

        Raises :class:`DeviceTimeoutError` when no complete line arrived in time (the partial
        bytes stay buffered), :class:`ConnectionLostError` when the peer closed the link,
        :class:`ProtocolError` when more than MAX_LINE_BYTES arrive without a terminator.
        """
        port = self._require()
        if not terminator:
            raise ValueError("terminator must not be empty")
        deadline = time.monotonic() + timeout_s
        while True:
            idx = self._buffer.find(terminator)
            if idx >= 0:
                line = bytes(self._buffer[:idx])
                del self._buffer[: idx + len(terminator)]
                return line
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeoutError(
                    f"{self.url}: no reply within {timeout_s:.3g} s"
                    + (f" (partial: {bytes(self._buffer)[:80]!r})" if self._buffer else ""))
            try:
                port.timeout = min(remaining, 0.5)
                waiting = port.in_waiting
                chunk = port.read(max(1, min(waiting, _CHUNK)))
                if chunk and len(chunk) < _CHUNK:
                    # socket:// reports in_waiting as 0/1: take whatever else has arrived at once
                    # instead of one byte per call (a flood costs one read per chunk, not per byte)
                    port.timeout = 0
                    chunk += port.read(_CHUNK - len(chunk))
            except (OSError, serial.SerialException) as exc:
                raise ConnectionLostError(f"{self.url}: link lost while reading: {exc}") from exc
            if chunk:
                self._buffer += chunk
                if len(self._buffer) > MAX_LINE_BYTES and self._buffer.find(terminator) < 0:
                    head = bytes(self._buffer[:80])
                    n = len(self._buffer)
                    self._buffer.clear()
                    raise ProtocolError(f"{self.url}: {n} bytes without a line terminator (at most "
                                        f"{MAX_LINE_BYTES}); dropped", raw=head)

    def pending(self) -> bytes:
        """Bytes received but not yet returned as a line (diagnostics)."""
        return bytes(self._buffer)
