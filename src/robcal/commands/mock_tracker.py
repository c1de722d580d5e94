"""``robcal mock tracker``: serve a mock tracker (any in the mock registry) backed by the simulated
cell."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from robcal.commands import add_lifetime_options, serve_until_stopped
from robcal.errors import ConfigError
from robcal.net import parse_hostport


def register(sub: Any, mock_sub: Any) -> None:
    from robcal.mocks.serve import MOCK_TRACKERS

    p = mock_sub.add_parser("tracker", help="a mock tracker on TCP ("
                            + " or ".join(n.upper() for n in sorted(MOCK_TRACKERS)) + ")")
    p.add_argument("--dialect", required=True, choices=sorted(MOCK_TRACKERS))
    p.add_argument("--listen", default="127.0.0.1:0", metavar="HOST:PORT",
                   help="address to listen on (default 127.0.0.1:0, any free port)")
    p.add_argument("--smr", metavar="X,Y,Z", help="a static reflector at X,Y,Z (mm, tracker frame)")
    p.add_argument("--cell", metavar="FILE", help="a TOML file with a [mock] table (default: Cell.default())")
    p.add_argument("--seed", type=int, default=0, help="seed of the default cell")
    p.add_argument("--time-scale", type=float, default=None,
                   help="simulated seconds per wall second (default: the cell's, 1 for the default cell)")
    add_lifetime_options(p)
    p.set_defaults(func=_serve)


def _xyz(text: str) -> list[float]:
    parts = text.split(",")
    try:
        xyz = [float(v) for v in parts]
    except ValueError:
        xyz = []
    if len(xyz) != 3:
        raise ConfigError(f"--smr {text!r}: expected three numbers X,Y,Z in mm")
    return xyz


def _serve(args: argparse.Namespace) -> int:
    import numpy as np

    from robcal.mocks.cell.world import Cell

    host, port = parse_hostport(args.listen, what="--listen")
    if args.time_scale is not None and not args.time_scale > 0:
        raise ConfigError("--time-scale must be > 0")
    if args.cell:
        cell = Cell.from_file(args.cell)
        if args.time_scale is not None:
            cell.clock.time_scale = args.time_scale
    else:
        cell = Cell.default(seed=args.seed, time_scale=args.time_scale or 1.0)
    if args.smr:
        cell.set_static_reflector(np.array(_xyz(args.smr)))
        cell.tracker.search()
    from robcal.mocks.serve import MockRequest, mock_factory

    factory = mock_factory("tracker", args.dialect)
    try:
        server = factory(cell, {"host": host, "port": port},
                         MockRequest(driver=args.dialect, where="robcal mock tracker", standalone=True))
    except OSError as exc:
        raise ConfigError(f"--listen {args.listen}: cannot listen there: {exc.strerror or exc}") from exc
    try:
        url = server.driver_options["url"]
        print(url, flush=True)
        print(f"robcal: {args.dialect} mock tracker serving on {url} (Ctrl-C stops)",
              file=sys.stderr, flush=True)
        serve_until_stopped(exit_on_stdin_close=args.exit_on_stdin_close, check=server.check)
    finally:
        server.close()
    return 0
