"""``robcal mock ur``: run the mock Universal Robots controller in this process.

    robcal mock ur --host 127.0.0.2 --version 5.11 [--cell cell.toml] [--time-scale 4]

It listens on the controller's fixed ports of HOST (RTDE 30004, dashboard 29999, script 30003),
prints one line with its addresses (JSON with ``--json``) and serves until SIGINT or SIGTERM
(with ``--exit-on-stdin-close`` also until standard input closes). The arm is the simulated cell's
(``--cell``: a TOML file with a ``[mock]`` table; default: a UR5e test cell). Each mock needs a
loopback address of its own (127.0.0.N): ``--host auto`` takes the first free one.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from robcal.commands import add_lifetime_options, serve_until_stopped
from robcal.errors import ConfigError


def register(sub: Any, mock_sub: Any) -> None:
    p = mock_sub.add_parser(
        "ur", help="mock Universal Robots controller (RTDE, dashboard, script port)",
        description="A UR controller on HOST's ports 30004 (RTDE), 29999 (dashboard) and 30003 "
        "(script): serves ur_rtde's control script protocol, moves the simulated cell's arm.")
    p.add_argument("--host", default="127.0.0.2",
                   help="loopback address to listen on (127.0.0.N, or 'auto'; default 127.0.0.2)")
    p.add_argument("--version", default="5.11.1.108318",
                   help="controller version to report: 3.15 (CB3), 5.11, 5.23, or a.b.c.d")
    p.add_argument("--cell", metavar="FILE", help="simulated cell (TOML with a [mock] table)")
    p.add_argument("--time-scale", type=float, metavar="X", help="robot seconds per wall second")
    p.add_argument("--local-control", action="store_true",
                   help="start with the pendant in local control (remote control off)")
    p.add_argument("--control-port", type=int, default=0, metavar="N",
                   help="a JSON-lines test side channel on HOST:N (state, fault injection)")
    p.add_argument("--json", action="store_true", help="print the addresses as one JSON line")
    add_lifetime_options(p)
    p.set_defaults(func=_mock_ur)


def _mock_ur(args: argparse.Namespace) -> int:
    from robcal.mocks.cell.world import Cell
    from robcal.mocks.devices.ur_controller import UrController, UrControllerConfig

    try:
        cfg = UrControllerConfig(version=args.version, host=args.host, time_scale=args.time_scale,
                                 remote_control=not args.local_control,
                                 control_port=args.control_port)
    except ValueError as exc:
        raise ConfigError(f"robcal mock ur: {exc}") from exc
    cell = Cell.from_file(args.cell) if args.cell else Cell.default(robot="ur5e")
    if cell.robot.nominal.name != "ur5e":
        raise ConfigError(f"robcal mock ur: the cell's robot is {cell.robot.nominal.name!r}, not a UR")
    ctl = UrController(cell, cfg)
    try:
        ctl.start()
    except OSError as exc:
        raise ConfigError(f"robcal mock ur: {exc}") from exc
    with ctl:
        a = ctl.addresses
        print(json.dumps(a) if args.json else
              f"mock UR {a['version']} on {a['host']}: RTDE {a['rtde']}, dashboard {a['dashboard']}, "
              f"script {a['script']}" + (f", control {a['control']}" if "control" in a else ""),
              flush=True)
        serve_until_stopped(exit_on_stdin_close=args.exit_on_stdin_close)
    return 0
