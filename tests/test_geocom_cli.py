"""``robcal tracker measure`` against ``robcal mock tracker``, both in subprocesses, for both
dialects (the URL is read from the mock's first output line)."""

from __future__ import annotations

import json
import selectors
import signal
import subprocess
import sys
import time

import pytest


def _first_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sel.select(timeout=deadline - time.monotonic()):
            return proc.stdout.readline().strip()
    raise AssertionError("the mock printed no URL in time")


def _sigint_default() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("dialect", ["geocom", "t2sa"])
def test_cli_measure_against_cli_mock(dialect: str) -> None:
    mock = subprocess.Popen(
        [sys.executable, "-m", "robcal", "mock", "tracker", "--dialect", dialect, "--listen", "127.0.0.1:0",
         "--smr", "1250.5,-2100.25,480.0", "--time-scale", "200"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # as a terminal's Ctrl-C finds it: SIGINT at its default disposition whatever shell started
        # pytest (a non-interactive shell's background job inherits SIGINT ignored, and Python
        # keeps an inherited SIG_IGN)
        preexec_fn=_sigint_default)
    try:
        url = _first_line(mock, 30.0)
        assert url.startswith("socket://127.0.0.1:")
        out = subprocess.run([sys.executable, "-m", "robcal", "tracker", "measure", "--url", url,
                              "--dialect", dialect, "--json", "--timeout", "5"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        doc = json.loads(out.stdout)
        assert doc["status"] == "ok"
        assert abs(doc["x_mm"] - 1250.5) < 0.5 and abs(doc["y_mm"] + 2100.25) < 0.5
        assert abs(doc["z_mm"] - 480.0) < 0.5
    finally:
        mock.send_signal(signal.SIGINT)
        try:
            rc = mock.wait(10)
        except subprocess.TimeoutExpired:
            mock.kill()
            raise
    assert rc == 0


def test_cli_errors_are_one_line() -> None:
    out = subprocess.run([sys.executable, "-m", "robcal", "tracker", "measure", "--url",
                          "socket://127.0.0.1:1?bogus=1", "--dialect", "geocom"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.startswith("robcal: error:") and "bogus" in out.stderr
    assert "Traceback" not in out.stderr
