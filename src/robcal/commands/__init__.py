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


#: The help of ``--exit-on-stdin-close``, the same on every mock command.
EXIT_ON_STDIN_CLOSE_HELP = ("also stop when standard input closes (end of file): for a parent process "
                            "that holds the mock's stdin pipe (tests, robcal dry-run). Without it the "
                            "mock serves until SIGINT (Ctrl-C) or SIGTERM, whatever its stdin is")


def add_lifetime_options(p: Any) -> None:
    """The options every ``robcal mock`` command shares about when it stops."""
    p.add_argument("--exit-on-stdin-close", action="store_true", help=EXIT_ON_STDIN_CLOSE_HELP)


class StopSignals:
    """A stop event set by SIGTERM (and SIGINT, when the caller asks), or by the end of standard
    input with ``exit_on_stdin_close``; the previous signal handlers come back on exit. Without
    ``exit_on_stdin_close`` standard input is never read: a mock started with stdin closed
    (``</dev/null``, a background job, a service manager) serves until a signal."""

    def __init__(self, *, exit_on_stdin_close: bool = False, sigint: bool = False) -> None:
        import threading

        self.event = threading.Event()
        self._exit_on_stdin_close = exit_on_stdin_close
        self._sigint = sigint
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        import signal
        import sys
        import threading

        sigs = [signal.SIGTERM] + ([signal.SIGINT] if self._sigint else [])
        if threading.current_thread() is threading.main_thread():
            for sig in sigs:
                self._previous[sig] = signal.signal(sig, lambda *_: self.event.set())
        if self._exit_on_stdin_close:
            def watch_stdin() -> None:  # the parent's pipe closed → stop
                try:
                    while sys.stdin.read(1024):
                        pass
                except (OSError, ValueError, AttributeError):
                    pass
                self.event.set()

            threading.Thread(target=watch_stdin, daemon=True, name="stdin-watch").start()
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def serve_until_stopped(*, exit_on_stdin_close: bool = False, duration_s: float | None = None,
                        check: Any = None) -> None:
    """Block while a mock serves: until Ctrl-C, SIGTERM, ``duration_s`` wall seconds, or (with
    ``exit_on_stdin_close``) the end of standard input. ``check()`` runs every 0.2 s (a serving
    thread's failure re-raised)."""
    import time

    t0 = time.monotonic()
    with StopSignals(exit_on_stdin_close=exit_on_stdin_close) as stop:
        try:
            while not stop.event.wait(0.2):
                if check is not None:
                    check()
                if duration_s is not None and time.monotonic() - t0 >= duration_s:
                    return
        except KeyboardInterrupt:
            pass
