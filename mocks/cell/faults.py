"""Faults a test or a config schedules and the mocks honour (:class:`FaultInjector`)."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

from robcal.mocks.cell.clock import SimClock


@dataclass
class Fault:
    """A scheduled fault. ``at_s``: simulated time from which it applies (None = at injection);
    ``duration_s``: a time window ([at_s, at_s + duration_s)) instead of a count of takes;
    ``after_readings``: a counted fault is due only once the simulated tracker has given that many
    good readings as well (a point in the procedure, whatever the machine's load made of the
    time before it: a run's start-up takes wall time, which the cell's clock scales)."""

    id: int
    target: str
    kind: str
    count: int
    at_s: float
    duration_s: float | None
    params: dict[str, Any] = field(default_factory=dict)
    taken: int = 0
    after_readings: int = 0

    @property
    def end_s(self) -> float:
        return math.inf if self.duration_s is None else self.at_s + self.duration_s


class FaultInjector:
    """Faults a test schedules and mocks honour. Thread-safe.

    Two sorts: **counted** (no ``duration_s``): ``take`` consumes one from ``at_s`` on, ``count``
    times in all; **windows** (``duration_s`` given): ``active`` reports them while
    ``at_s <= now < at_s + duration_s``, never consumed. The cell honours target "tracker" kinds
    ``beam_break``, ``no_target`` and ``asleep`` itself; protocol-level kinds (busy, late_reply,
    garble, truncate, bad_crc, disconnect; the robot kinds) are honoured by the mocks, which call
    ``take`` / ``active`` / ``hit``.
    """

    TARGETS = ("tracker", "robot")

    def __init__(self, clock: SimClock) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._faults: list[Fault] = []
        self._next_id = 1
        self.history: list[tuple[float, Fault]] = []  # (t_sim_s, fault) of every take, in order
        #: good readings the simulated tracker has given (``after_readings`` counts against it)
        self.readings = 0

    def inject(self, target: str, kind: str, *, count: int = 1, at_s: float | None = None,
               duration_s: float | None = None, after_readings: int = 0, **params: Any) -> Fault:
        """Schedule a fault; returns it (its ``id`` lets ``cancel`` remove it)."""
        if target not in self.TARGETS:
            raise ValueError(f"fault target must be one of {self.TARGETS}, got {target!r}")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"fault kind must be a non-empty string, got {kind!r}")
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"fault duration_s must be > 0, got {duration_s!r}")
        if duration_s is None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise ValueError(f"fault count must be an integer >= 1, got {count!r}")
        if isinstance(after_readings, bool) or not isinstance(after_readings, int) or after_readings < 0:
            raise ValueError(f"fault after_readings must be an integer >= 0, got {after_readings!r}")
        if after_readings and duration_s is not None:
            raise ValueError("fault after_readings applies to a counted fault, not a window (duration_s)")
        with self._lock:
            f = Fault(self._next_id, target, kind, int(count), self._clock.now() if at_s is None
                      else float(at_s), None if duration_s is None else float(duration_s), dict(params),
                      after_readings=int(after_readings))
            self._next_id += 1
            self._faults.append(f)
            return f

    def take(self, target: str, kind: str) -> Fault | None:
        """Consume one pending counted fault whose ``at_s`` has come (oldest first), or None."""
        now = self._clock.now()
        with self._lock:
            for f in self._faults:
                if (f.target == target and f.kind == kind and f.duration_s is None and f.at_s <= now
                        and self.readings >= f.after_readings):
                    f.count -= 1
                    f.taken += 1
                    if f.count <= 0:
                        self._faults.remove(f)
                    self.history.append((now, f))
                    return f
        return None

    def reading_given(self) -> None:
        """The simulated tracker gave a good reading (what ``after_readings`` counts)."""
        with self._lock:
            self.readings += 1

    def active(self, target: str, kind: str, t_sim_s: float | None = None) -> Fault | None:
        """A window fault in force at ``t_sim_s`` (default now), not consumed; or None."""
        now = self._clock.now() if t_sim_s is None else t_sim_s
        with self._lock:
            self._expire(now)
            for f in self._faults:
                if (f.target == target and f.kind == kind and f.duration_s is not None
                        and f.at_s <= now < f.end_s):
                    return f
        return None

    def overlapping(self, target: str, kind: str, t0_s: float, t1_s: float) -> Fault | None:
        """A window fault overlapping the interval [t0_s, t1_s] of simulated time, or None."""
        with self._lock:
            for f in self._faults:
                if (f.target == target and f.kind == kind and f.duration_s is not None
                        and f.at_s <= t1_s and f.end_s > t0_s):
                    return f
        return None

    def hit(self, target: str, kind: str) -> Fault | None:
        """``active`` or else ``take``: what a mock checks before each operation."""
        return self.active(target, kind) or self.take(target, kind)

    def pending(self, target: str | None = None, kind: str | None = None) -> list[Fault]:
        """Faults not yet used up (counted) or not yet over (windows)."""
        now = self._clock.now()
        with self._lock:
            self._expire(now)
            return [f for f in self._faults if (target is None or f.target == target)
                    and (kind is None or f.kind == kind)]

    def cancel(self, fault: Fault | int) -> bool:
        fid = fault.id if isinstance(fault, Fault) else int(fault)
        with self._lock:
            for f in self._faults:
                if f.id == fid:
                    self._faults.remove(f)
                    return True
        return False

    def clear(self) -> None:
        with self._lock:
            self._faults.clear()

    def _expire(self, now: float) -> None:
        # windows that ended more than a minute of simulated time ago are dropped
        self._faults = [f for f in self._faults if f.end_s + 60.0 > now]


__all__ = ["Fault", "FaultInjector"]
