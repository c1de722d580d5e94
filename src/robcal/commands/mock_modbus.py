"""``robcal mock modbus``: a robot controller behind Modbus registers, driven by a profile.

    robcal mock modbus --profile robcal-mailbox --listen 127.0.0.1:5020 [--cell cell.toml]

Serves the profile's map (a shipped name or a profile file) on HOST:PORT with pymodbus, backed
by the simulated cell, until Ctrl-C or ``--duration``. ``--latency-ms`` and ``--busy-rate`` make
the link slow or busy (exception 06).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from robcal.commands import check_number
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
    p.set_defaults(func=_mock_modbus)


def _mock_modbus(args: argparse.Namespace) -> int:
    from robcal.commands.mock_robot import load_cell
    from robcal.errors import ConfigError
    from robcal.mocks.modbus_server import ModbusRobotMock

    host, port = parse_hostport(args.listen, what="--listen", default_host="127.0.0.1")
    check_number("--latency-ms", args.latency_ms, inclusive=True, unit="ms")
    check_number("--busy-rate", args.busy_rate, inclusive=True, maximum=1.0)
    check_number("--duration", args.duration, unit="s")
    from robcal.drivers.modbus.profile import load_profile

    load_profile(args.profile)  # a profile error is a clear one-line message, file:line
    cell = load_cell(args.cell)
    try:
        mock = ModbusRobotMock(cell, args.profile, host=host, port=port, latency_ms=args.latency_ms,
                               busy_rate=args.busy_rate)
    except OSError as exc:
        raise ConfigError(f"--listen {args.listen}: {exc}") from exc
    t0 = time.monotonic()
    with mock:
        print(f"mock modbus ({mock.profile.name}): listening on {mock.url}", flush=True)
        try:
            while args.duration is None or time.monotonic() - t0 < args.duration:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
    print(f"mock modbus: {mock.stats['requests']} requests, {mock.stats['moves']} moves")
    return 0
