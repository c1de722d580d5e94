"""``robcal tracker measure``: one stationary measurement from a tracker at a URL."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from robcal.commands import check_number, parse_kv_options


def register(sub: Any, mock_sub: Any) -> None:
    from robcal.drivers.registry import names

    p = sub.add_parser("tracker", help="talk to a laser tracker (or a GeoCOM total station)")
    tsub = p.add_subparsers(dest="tracker_command", metavar="ACTION")
    p.set_defaults(func=lambda args: (p.print_help(sys.stderr), 2)[1])
    m = tsub.add_parser("measure", help="take one stationary measurement and print it")
    m.add_argument("--url", required=True,
                   help="pyserial URL: socket://HOST:PORT, /dev/ttyUSB0[?baudrate=N], rfc2217://..., spy://...")
    m.add_argument("--dialect", required=True, choices=names("tracker"))
    m.add_argument("--duration", type=float, default=None,
                   help="measurement time, s (default: the driver's, 1 s, where the instrument takes one)")
    m.add_argument("--timeout", type=float, default=30.0, help="per-request timeout, wall s (default 30)")
    m.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra driver option (repeatable), e.g. --option crc=off; values parsed as JSON "
                        "when possible")
    m.add_argument("--json", action="store_true", help="print the measurement as JSON")
    m.set_defaults(func=_measure)


def _measure(args: argparse.Namespace) -> int:
    from robcal.drivers.registry import open_tracker

    if args.duration is not None:
        check_number("--duration", args.duration, inclusive=True, unit="s")
    check_number("--timeout", args.timeout, unit="s")
    options: dict[str, Any] = {"url": args.url, "timeout_s": args.timeout, **parse_kv_options(args.option)}
    tracker = open_tracker(args.dialect, options, where=f"--dialect {args.dialect}")
    with tracker:
        ident = tracker.identity
        if args.duration is None:
            m = tracker.measure(timeout_s=args.timeout)
        else:
            m = tracker.measure(duration_s=args.duration, timeout_s=args.timeout)
    if args.json:
        doc = m.to_json()
        doc["dialect"] = args.dialect
        # duration_s: the measurement time the driver sent (null: none sent, the instrument's
        # own); requested_duration_s: --duration (null when not given)
        doc["requested_duration_s"] = args.duration
        doc["instrument"] = {"model": ident.model, "serial": ident.serial, "firmware": ident.firmware,
                             "url": ident.url}
        print(json.dumps(doc))
    else:
        x, y, z = (float(v) for v in m.xyz_mm)
        print(f"x_mm={x:.4f} y_mm={y:.4f} z_mm={z:.4f} status={m.status}"
              + (f" warnings={','.join(m.warnings)}" if m.warnings else ""))
    return 0
