"""Sub-commands of the ``robcal`` CLI: each module defines ``register(sub, mock_sub)``."""

from __future__ import annotations

import json
import math
from typing import Any

from robcal.errors import ConfigError


def parse_kv_options(pairs: list[str]) -> dict[str, Any]:
    """``--option KEY=VALUE`` pairs → a driver option table (VALUE read as JSON when it is JSON,
    else kept as a string)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"--option {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def check_number(option: str, value: float | None, *, minimum: float = 0.0, inclusive: bool = False,
                 maximum: float | None = None, unit: str = "") -> None:
    """Refuse a command-line number outside its range (or NaN/inf) with a one-line error naming
    the option. ``None`` (option not given) passes."""
    if value is None:
        return
    ok = math.isfinite(value) and (value >= minimum if inclusive else value > minimum)
    if ok and maximum is not None:
        ok = value <= maximum
    if not ok:
        lo = f">= {minimum:g}" if inclusive else f"> {minimum:g}"
        hi = f" and at most {maximum:g}" if maximum is not None else ""
        raise ConfigError(f"{option} {value:g}: expected a number {lo}{hi}{(' ' + unit) if unit else ''}")


def serve_until_stopped() -> None:
    """Block while a mock serves: until Ctrl-C, SIGTERM, or (when standard input is a pipe) the
    pipe closes, so a mock started by a parent process (``robcal dry-run``) ends with it."""
    import signal
    import sys
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def watch_stdin() -> None:  # parent gone (pipe closed) → stop
        try:
            while sys.stdin.read(1024):
                pass
        except (OSError, ValueError):
            pass
        stop.set()

    if not sys.stdin.isatty():
        threading.Thread(target=watch_stdin, daemon=True, name="stdin-watch").start()
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
