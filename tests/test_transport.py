"""drivers/transport.py: pyserial URLs, strict options, deadline-based read_line, flushes."""

from __future__ import annotations

import os
import socket
import threading
import tty
from pathlib import Path

import pytest
from waiting import wait_until

from robcal.drivers.transport import LineStream, split_device_options
from robcal.errors import ConfigError, ConnectionLostError, DeviceTimeoutError


def test_loop_read_line_and_partial_line() -> None:
    with LineStream("loop://") as s:
        s.write(b"%R1P,0,1:0\r\n%R1P,0,2")
        assert s.read_line(b"\r\n", 1.0) == b"%R1P,0,1:0"
        # the timeout it honoured, as the transport reports it (its measured wait is no test's)
        with pytest.raises(DeviceTimeoutError, match=r"no reply within 0\.15 s \(partial"):
            s.read_line(b"\r\n", 0.15)
        s.write(b":0\r\n")
        assert s.read_line(b"\r\n", 1.0) == b"%R1P,0,2:0"


def test_flush_discards_stale_bytes() -> None:
    with LineStream("loop://") as s:
        s.write(b"stale\r\nhalf")
        assert s.flush_input() == len(b"stale\r\nhalf")
        s.write(b"fresh\n")
        assert s.read_line(b"\n", 1.0) == b"fresh"


def test_spy_logs_a_serial_device(tmp_path: Path) -> None:
    """spy:// wraps a device path (pyserial 3.5's spy subclasses the platform port)."""
    log = tmp_path / "wire.log"
    master, slave = os.openpty()
    tty.setraw(master)
    try:
        with LineStream(f"spy://{os.ttyname(slave)}?file={log}", baudrate=115200) as s:
            s.write(b"%R1Q,0:\r\n")
            assert os.read(master, 100) == b"%R1Q,0:\r\n"
            os.write(master, b"%R1P,0,0:0\r\n")
            assert s.read_line(b"\r\n", 2.0) == b"%R1P,0,0:0"
    finally:
        os.close(master)
        os.close(slave)
    text = log.read_text()

    def hexbytes(direction: str) -> str:
        # a read may arrive in several pieces under load: join every logged chunk of a direction
        rows = [line.split(None, 3)[3][:49] for line in text.splitlines()
                if line.split()[1:2] == [direction] and len(line.split(None, 3)) == 4]
        return " ".join(" ".join(r.split()) for r in rows)

    assert "25 52 31 51" in hexbytes("TX") and "25 52 31 50" in hexbytes("RX")  # "%R1Q", "%R1P"


@pytest.mark.parametrize("url", ["socket://127.0.0.1:9?colour=red", "loop://?speed=1",
                                 "/dev/ttyUSB0?baud=9600", "nosuch://x"])
def test_unknown_url_options_are_errors(url: str) -> None:
    with pytest.raises(ConfigError):
        LineStream(url).open()


def test_device_options() -> None:
    assert split_device_options("/dev/ttyUSB0?baudrate=115200") == ("/dev/ttyUSB0", {"baudrate": 115200})
    assert split_device_options("socket://h:1") == ("socket://h:1", {})
    with pytest.raises(ConfigError):
        split_device_options("/dev/ttyUSB0?baudrate=fast")


def test_unreachable_is_connection_lost() -> None:
    # a port held bound but not listening refuses connections, and nobody else can take it
    # while the test runs (probing a free port and closing it again would race other tests)
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        with pytest.raises(ConnectionLostError):
            LineStream(f"socket://127.0.0.1:{port}").open()


def test_peer_closing_is_connection_lost_and_reopen_works() -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    port = srv.getsockname()[1]
    accepted: list[socket.socket] = []

    def accept(n: int) -> None:
        for _ in range(n):
            c, _ = srv.accept()
            accepted.append(c)

    t = threading.Thread(target=accept, args=(2,))
    t.start()
    s = LineStream(f"socket://127.0.0.1:{port}").open()
    try:
        wait_until(lambda: accepted, "the connection accepted", poll_s=0.005)
        accepted[0].close()
        with pytest.raises(ConnectionLostError):
            s.read_line(b"\n", 2.0)
        s.reopen()
        t.join(2)
        accepted[1].sendall(b"again\n")
        assert s.read_line(b"\n", 2.0) == b"again"
    finally:
        s.close()
        s.close()
        for c in accepted:
            c.close()
        srv.close()
        t.join(2)


def test_close_ends_the_socket_and_the_stream_opens_again() -> None:
    """A final close shuts the socket itself (not through pyserial's close, which pauses for a
    quick reconnect): the peer reads end-of-stream, and the stream can be opened again."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(2)
        srv.settimeout(2.0)
        s = LineStream(f"socket://127.0.0.1:{srv.getsockname()[1]}").open()
        first, _ = srv.accept()
        with first:
            first.settimeout(2.0)
            s.close()
            assert first.recv(16) == b""  # the peer sees the connection end
        s.close()  # idempotent
        s.open()
        second, _ = srv.accept()
        with second:
            second.sendall(b"back\n")
            assert s.read_line(b"\n", 2.0) == b"back"
        s.close()


def test_closed_stream() -> None:
    s = LineStream("loop://")
    with pytest.raises(ConnectionLostError):
        s.read_line()
