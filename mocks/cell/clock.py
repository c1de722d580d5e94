"""The simulated clock every mock of a cell shares.

``now()`` is simulated seconds since the clock started: ``time_scale`` simulated seconds pass per
wall-clock second (50 makes a 60 s warm-up last 1.2 s of a test; 1 is real time for soak runs),
plus whatever :meth:`SimClock.advance` added. It is monotonic (``time.monotonic`` underneath, and
never goes back) and thread-safe.
"""

from __future__ import annotations

import threading
import time


class SimClock:
    """Scaled monotonic clock: simulated seconds = wall seconds × ``time_scale`` + advances."""

    def __init__(self, time_scale: float = 1.0) -> None:
        if not (time_scale > 0.0 and time_scale < float("inf")):
            raise ValueError(f"time_scale must be a positive finite number, got {time_scale!r}")
        self._lock = threading.Lock()
        self._scale = float(time_scale)
        self._wall0 = time.monotonic()
        self._sim0 = 0.0  # simulated seconds at _wall0
        self._last = 0.0

    @property
    def time_scale(self) -> float:
        """Simulated seconds per wall second (1 = real time)."""
        return self._scale

    @time_scale.setter
    def time_scale(self, value: float) -> None:
        if not (value > 0.0 and value < float("inf")):
            raise ValueError(f"time_scale must be a positive finite number, got {value!r}")
        with self._lock:
            wall = time.monotonic()
            self._sim0 = self._now_locked(wall)
            self._wall0 = wall
            self._scale = float(value)

    def _now_locked(self, wall: float) -> float:
        t = self._sim0 + (wall - self._wall0) * self._scale
        if t < self._last:  # never go back, whatever the float arithmetic does
            t = self._last
        self._last = t
        return t

    def now(self) -> float:
        """Simulated seconds since the cell started."""
        with self._lock:
            return self._now_locked(time.monotonic())

    def to_wall_s(self, sim_s: float) -> float:
        """Wall seconds that ``sim_s`` simulated seconds take."""
        return max(0.0, float(sim_s)) / self._scale

    def sleep(self, sim_s: float) -> None:
        """Block for ``sim_s`` simulated seconds (``sim_s / time_scale`` wall seconds)."""
        if sim_s > 0:
            time.sleep(sim_s / self._scale)

    def sleep_until(self, t_sim_s: float) -> None:
        """Block until ``now() >= t_sim_s``."""
        while True:
            remaining = t_sim_s - self.now()
            if remaining <= 0:
                return
            time.sleep(remaining / self._scale)

    def advance(self, sim_s: float) -> float:
        """Jump the simulated time forward by ``sim_s`` (tests: skip a warm-up). Returns now()."""
        if sim_s < 0:
            raise ValueError("the simulated clock cannot go back")
        with self._lock:
            self._sim0 += float(sim_s)
            return self._now_locked(time.monotonic())

    def __repr__(self) -> str:
        return f"SimClock(time_scale={self._scale:g}, now={self.now():.3f} s)"
