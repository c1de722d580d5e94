"""``robcal mock serve CONFIG``: start the configuration's mocks, print their addresses."""

from __future__ import annotations

import argparse
import gc
import json
from typing import Any

from robcal.commands import add_lifetime_options, serve_until_stopped


def register(sub: Any, mock_sub: Any) -> None:
    p = mock_sub.add_parser(
        "serve", help="start every mock a run configuration needs (one simulated cell)",
        description="Start the tracker and robot mocks the CONFIG's [tracker] and [robot] "
        "drivers need, on loopback, sharing the simulated cell of its [mock] table; print their "
        "addresses (one JSON line with --json) and serve until SIGINT/SIGTERM (or, with "
        "--exit-on-stdin-close, until standard input closes).")
    p.add_argument("config", help="a run configuration with a [mock] table")
    p.add_argument("--robot-address", metavar="HOST:PORT",
                   help="where the robot driver listens (RSI: the mock controller sends there); "
                        "default: [robot.options].listen of the config")
    p.add_argument("--loopback", action="store_true",
                   help="choose free loopback addresses for what the mocks must know of the drivers "
                        "(a dry-run); the JSON line's driver_options say which")
    p.add_argument("--json", action="store_true", help="print the addresses as one JSON line")
    add_lifetime_options(p)
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    from robcal.errors import ConfigError
    from robcal.mocks.serve import start_all
    from robcal.procedure.setup.config import load_config

    cfg = load_config(args.config)
    if cfg.mock is None:
        raise ConfigError(f"{cfg.path}: no [mock] table: nothing to simulate")
    robot_options = dict(cfg.robot.options)
    if args.robot_address:
        robot_options["listen"] = args.robot_address
    # a controller mock runs a hard real-time loop: no full collections in this process
    gc.collect()
    gc.freeze()
    gc.disable()
    with start_all(cfg.mock, tracker_driver=cfg.tracker.driver, robot_driver=cfg.robot.driver,
                   tracker_options=dict(cfg.tracker.options), robot_options=robot_options,
                   file=cfg.path, loopback=args.loopback) as mocks:
        if args.json:
            print(json.dumps(mocks.to_json()), flush=True)
        else:
            print(f"tracker ({cfg.tracker.driver}) mock: {mocks.texts['tracker']}")
            print(f"robot ({cfg.robot.driver}) mock: {mocks.texts['robot']}", flush=True)
        serve_until_stopped(exit_on_stdin_close=args.exit_on_stdin_close)
    return 0
