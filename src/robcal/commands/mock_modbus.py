"""``robcal mock modbus``: a robot controller behind Modbus registers, driven by a profile.

    robcal mock modbus --profile robcal-mailbox --listen 127.0.0.1:5020 [--cell cell.toml]

Serves the profile's map (a shipped name or a profile file) on HOST:PORT with pymodbus, backed
by the simulated cell, until SIGINT (Ctrl-C), SIGTERM or ``--duration`` (``--exit-on-stdin-close``:
also when standard input closes). ``--latency-ms`` and ``--busy-rate`` make
the link slow or busy (exception 06).
"""

from __future__ import annotations

import argparse
import errno
import socket
from typing import Any

from robcal.commands import add_lifetime_options, check_number, serve_until_stopped
from robcal.net import parse_hostport


def register(sub: Any, mock_sub: Any) -> None:
    p = mock_sub.add_parser(
        "modbus", help="mock robot controller serving a Modbus register profile",
        description="A robot controller behind Modbus TCP registers, described by a profile "
        "(docs/modbus.md): moves on its own clock, busy while moving, quantised to the map.")
    p.add_argument("--profile", default="robcal-mailbox",
                   help="a shipped profile name (robcal-mailbox, igus-rebel, ur-modbus) or a file")
    p.add_argument("--listen", default="127.0.0.1:0", metavar="HOST:PORT",
                   help="where to serve (default 127.0.0.1, any free port)")
    p.add_argument("--cell", metavar="FILE", help="simulated cell (TOML with a [mock] table)")
    p.add_argument("--latency-ms", type=float, default=0.0, metavar="MS", help="added to every reply")
    p.add_argument("--busy-rate", type=float, default=0.0, metavar="P",
                   help="answer this fraction of requests with exception 06 (busy)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds")
    add_lifetime_options(p)
    p.set_defaults(func=_mock_modbus)


def _check_free(host: str, port: int, listen: str) -> None:
    """Refuse an address nobody can listen on (in use, not this machine's) before pymodbus
    starts: its own failure is a log line and a RuntimeError from another thread."""
    from robcal.errors import ConfigError

    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            why = ("address already in use" if exc.errno == errno.EADDRINUSE
                   else exc.strerror or str(exc))
            raise ConfigError(f"--listen {listen}: cannot listen there: {why}") from exc


def _mock_modbus(args: argparse.Namespace) -> int:
    from robcal.commands.mock_robot import load_cell
    from robcal.errors import ConfigError
    from robcal.mocks.devices.modbus_server import ModbusRobotMock

    host, port = parse_hostport(args.listen, what="--listen", default_host="127.0.0.1")
    check_number("--latency-ms", args.latency_ms, inclusive=True, unit="ms")
    check_number("--busy-rate", args.busy_rate, inclusive=True, maximum=1.0)
    check_number("--duration", args.duration, unit="s")
    from robcal.drivers.modbus.profile import load_profile

    load_profile(args.profile)  # a profile error is a clear one-line message, file:line
    cell = load_cell(args.cell)
    _check_free(host, port, args.listen)
    try:
        mock = ModbusRobotMock(cell, args.profile, host=host, port=port, latency_ms=args.latency_ms,
                               busy_rate=args.busy_rate)
        mock.start()
    except (OSError, RuntimeError) as exc:
        import contextlib

        with contextlib.suppress(Exception):
            mock.stop()
        cause = exc.__cause__ or exc
        raise ConfigError(f"--listen {args.listen}: the Modbus mock did not start: {cause}") from exc
    with mock:
        print(f"mock modbus ({mock.profile.name}): listening on {mock.url}", flush=True)
        serve_until_stopped(exit_on_stdin_close=args.exit_on_stdin_close, duration_s=args.duration)
    print(f"mock modbus: {mock.stats['requests']} requests, {mock.stats['moves']} moves")
    return 0
