"""The ``robcal`` command line.

Each area registers its own sub-commands from a module in :mod:`robcal.commands`; this file only
builds the parser, dispatches, and turns :class:`~robcal.errors.RobcalError` into a one-line
message and a non-zero exit code (never a traceback).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from robcal import __version__
from robcal.errors import RobcalError

# Modules under robcal.commands that provide ``register(sub, mock_sub)``, in the order of the help.
COMMAND_MODULES = ("init", "solve", "tracker", "robot", "run", "export", "compensate", "history",
                   "mock_tracker", "mock_robot", "mock_modbus", "mock_serve", "mock_ur")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="robcal",
        description="Calibrate an industrial robot against a laser tracker "
        "(base frame in the tracker frame, optical TCP, uncertainty).",
    )
    parser.add_argument("--version", action="version", version=f"robcal {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    mock = sub.add_parser("mock", help="run protocol-level mock devices backed by the simulated cell")
    mock_sub = mock.add_subparsers(dest="mock_command", metavar="DEVICE")
    mock.set_defaults(func=lambda args: _missing(mock))
    for name in COMMAND_MODULES:
        importlib.import_module(f"robcal.commands.{name}").register(sub, mock_sub)
    _verbose_everywhere(parser)
    return parser


def _verbose_everywhere(parser: argparse.ArgumentParser) -> None:
    """``-v`` after a sub-command as well as before it (``robcal solve -v ...``): every
    sub-parser gets the option; SUPPRESS keeps the top-level count when it is not given there."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in {id(p): p for p in action.choices.values()}.values():
                if not any("-v" in a.option_strings for a in child._actions):
                    child.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                                       help="more log output")
                _verbose_everywhere(child)


def _missing(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(func(args) or 0)
    except RobcalError as exc:
        print(f"robcal: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:  # a second Ctrl-C, or SIGTERM outside the runner (Terminated)
        print(f"robcal: interrupted ({getattr(exc, 'signal_name', 'SIGINT')})", file=sys.stderr)
        return int(getattr(exc, "exit_code", 130))
    except BrokenPipeError:
        return 0
