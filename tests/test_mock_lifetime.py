"""Issue 22 item 13: a mock serves until SIGINT/SIGTERM whatever its standard input is (closed
in a script's background job, under a service manager, ``</dev/null``); ``--exit-on-stdin-close``
makes it end with its parent's pipe (tests, the dry-run's own child). Start-up failures are one
line and exit 2, not tracebacks."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from robcal.cli import main

ROOT = Path(__file__).resolve().parent.parent


def _start_ur(*extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "robcal", "mock", "ur", "--host", "auto", "--json",
                             *extra], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _first_line(proc: subprocess.Popen[str]) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, proc.stderr.read() if proc.stderr else ""
    return line


def test_mock_ur_with_stdin_from_dev_null_serves_until_sigterm() -> None:
    proc = _start_ur()
    try:
        _first_line(proc)
        # its input is at EOF from the start: it must not end on that (a negative wait: it can
        # only fail if the mock ends, never by the machine being slow)
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(timeout=1.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_mock_ur_exit_on_stdin_close_ends_with_its_input() -> None:
    proc = _start_ur("--exit-on-stdin-close")
    try:
        _first_line(proc)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("command", [["serve", "configs/kr16_geocom_dryrun.toml"], ["ur"],
                                     ["tracker", "--dialect", "geocom"], ["modbus"],
                                     ["kuka-rsi", "--send-to", "127.0.0.1:9"]])
def test_every_mock_command_offers_the_option(command: list[str]) -> None:
    from robcal.cli import build_parser

    args = build_parser().parse_args(["mock", *command, "--exit-on-stdin-close"])
    assert args.exit_on_stdin_close is True


def test_mock_modbus_on_a_port_in_use_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["mock", "modbus", "--listen", f"127.0.0.1:{port}", "--duration", "0.5"]) == 2
    err = capsys.readouterr().err
    assert f"--listen 127.0.0.1:{port}" in err and "in use" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_mock_serve_cia402_without_loopback_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    cfg = ROOT / "configs" / "kr16_cia402_dryrun.toml"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        pytest.skip("this machine has SocketCAN: the mock may start")
    except (OSError, AttributeError):
        pass
    assert main(["mock", "serve", str(cfg), "--json"]) == 2
    err = capsys.readouterr().err
    assert "cia402" in err and "--loopback" in err and "Traceback" not in err, err
