"""Waiting in tests on a condition, never on the wall clock: ``wait_until`` polls ``cond`` until
it holds and fails only if it never does within a generous deadline (30 s: a loaded 2-core
machine running three pytest-xdist workers beside end-to-end runs still gets there in time; a
condition that is never reached costs the deadline once). No assertion here bounds how long
anything took."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

DEADLINE_S = 30.0


def wait_until(cond: Callable[[], T], what: str = "the condition", *, timeout_s: float = DEADLINE_S,
               poll_s: float = 0.01) -> T:
    """Return the first truthy ``cond()``; fail naming ``what`` if none comes within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} was not reached within {timeout_s:g} s")
        time.sleep(poll_s)
