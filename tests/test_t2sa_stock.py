"""The T2SA driver's default dialect against a *stock* T2SA server: a small independent one
written here from the public protocol (the lsst-ts/ts_lasertracker mock's behaviour), which
answers only SpatialAnalyzer's own commands and leaves anything else unanswered, as the real
interface does. robcal's bridge commands are opt-in; an unanswered or refused command is an
error naming the command line and the dialect key that sends it."""

from __future__ import annotations

import re
import socket
import threading
from collections.abc import Iterator

import pytest

from robcal.cli import main
from robcal.drivers.registry import open_tracker
from robcal.errors import DeviceTimeoutError, NotReadyError, TrackerError

POINT = (1234.5, -678.25, 90.125)


class StockT2sa:
    """One client at a time; CR/LF lines; ``ACK-300``/``ERR-ddd``; unknown commands ignored."""

    def __init__(self, *, refuse_measure: bool = False, measure_reply: str | None = None,
                 answer_measure: bool = True) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.sock.settimeout(0.2)
        self.url = f"socket://127.0.0.1:{self.sock.getsockname()[1]}"
        self.received: list[str] = []
        self.refuse_measure = refuse_measure
        self.measure_reply = measure_reply  # a fixed answer to every measurement
        self.answer_measure = answer_measure
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="stock-t2sa")
        self._thread.start()

    def _answer(self, line: str) -> str | None:
        if line == "?STAT":
            return "ACK-300 Instrument is connected"
        if line == "?LSTA":
            return "ACK-300 LON"
        if line.startswith("!LST:"):
            return "ACK-300 Tracker Interface Started: True"
        m = re.fullmatch(r"!MEAS_SINGLE_POINT:(\w+);(\w+);(\w+)", line)
        if m:
            if not self.answer_measure:
                return None
            if self.measure_reply is not None:
                return self.measure_reply
            if self.refuse_measure:
                return "ERR-305 Measurement of point failed"
            x, y, z = POINT
            return (f"ACK-300 Single Point Measurement {m.group(3)} result {x},{y},{z} "
                    "07/25/2025 16:19:47 True")
        if line in ("!HALT", "!CLERCL"):
            return "ACK-300 READY"
        return None  # not a command this server knows: no answer at all

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            with conn:
                conn.settimeout(0.2)
                buf = b""
                while not self._stop.is_set():
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    if not data:
                        break
                    buf += data
                    while b"\r\n" in buf:
                        raw, buf = buf.split(b"\r\n", 1)
                        line = raw.decode("ascii", "replace")
                        self.received.append(line)
                        reply = self._answer(line)
                        if reply is not None:
                            conn.sendall(reply.encode() + b"\r\n")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


@pytest.fixture
def stock() -> Iterator[StockT2sa]:
    srv = StockT2sa()
    yield srv
    srv.close()


def test_default_dialect_measures_against_a_stock_server(stock: StockT2sa) -> None:
    with open_tracker("t2sa", {"url": stock.url, "timeout_s": 60.0}) as tr:
        m = tr.measure(duration_s=1.0)
    # no command waited for an answer that never comes: none the stock server leaves unanswered
    # was sent (checked below), so no wait on the 60 s timeout
    assert tuple(m.xyz_mm) == POINT
    assert not any(line.startswith(("!MODE", "!SET_", "!FIND", "!MOVEXYZ", "?LOCK"))
                   for line in stock.received), stock.received


def test_an_unanswered_extension_names_the_command_and_its_dialect_key(stock: StockT2sa) -> None:
    with open_tracker("t2sa", {"url": stock.url, "timeout_s": 0.5, "extensions": True}) as tr:
        with pytest.raises(DeviceTimeoutError) as info:
            tr.measure(duration_s=1.0, timeout_s=0.5)
    text = str(info.value)
    assert "within 0.5 s" in text  # the driver's 0.5 s, not the transport's 30 s default
    assert "'!MODE:STAT;1000'" in text and "commands.measure_mode" in text


def test_a_refused_command_names_its_dialect_key() -> None:
    srv = StockT2sa(refuse_measure=True)
    try:
        with open_tracker("t2sa", {"url": srv.url, "timeout_s": 2.0}) as tr, \
                pytest.raises(TrackerError) as info:
            tr.measure(duration_s=0.1)
    finally:
        srv.close()
    text = str(info.value)
    assert "!MEAS_SINGLE_POINT:A;ROBCAL;P1" in text and "commands.measure" in text and "ERR-305" in text


def test_an_unanswered_measurement_names_the_point_name_options_not_blanking_measure() -> None:
    """A server that leaves the measurement unanswered most likely refuses the collection,
    group or point name (a stock SA answers its own command): the hint names the dialect
    file's point-name options, never "blank commands.measure" (that makes measuring impossible)."""
    srv = StockT2sa(answer_measure=False)
    try:
        with open_tracker("t2sa", {"url": srv.url, "timeout_s": 0.3}) as tr, \
                pytest.raises(DeviceTimeoutError) as info:
            tr.measure(duration_s=0.0, timeout_s=0.3)
    finally:
        srv.close()
    text = str(info.value)
    assert "!MEAS_SINGLE_POINT:A;ROBCAL;P1" in text and "commands.measure" in text
    assert "blank commands.measure" not in text
    for key in ("names.collection", "names.group", "names.point_prefix"):
        assert key in text, text


def test_not_ready_in_the_text_of_another_code_is_the_typed_not_ready_error() -> None:
    srv = StockT2sa(measure_reply="ERR-200 T2SA not ready: Laser status WARM")
    try:
        with open_tracker("t2sa", {"url": srv.url, "timeout_s": 2.0}) as tr, \
                pytest.raises(NotReadyError) as info:
            tr.measure(duration_s=0.1)
    finally:
        srv.close()
    assert info.value.code == 200 and "Laser status WARM" in str(info.value)


@pytest.mark.parametrize(("args", "requested"), [([], None), (["--duration", "2.5"], 2.5)])
def test_json_reports_no_duration_when_none_was_sent(stock: StockT2sa, args: list[str],
                                                     requested: float | None,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """Stock T2SA: the measurement time is SA's profile's, robcal sends none; the JSON says so
    (null) instead of a made-up 1.0, and reports what was asked for on the command line."""
    import json

    rc = main(["tracker", "measure", "--url", stock.url, "--dialect", "t2sa", "--json", *args])
    out = capsys.readouterr().out
    assert rc == 0
    doc = json.loads(out)
    assert doc["duration_s"] is None
    assert doc["requested_duration_s"] == requested
    assert (doc["x_mm"], doc["y_mm"], doc["z_mm"]) == POINT
