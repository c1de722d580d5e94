"""A stand-in for ``robcal.mocks.cell.world.Cell`` with just the API the tracker mocks use.

Used only until the real cell lands (then the tests switch to ``Cell.default()``): a static
reflector, polar noise, a scaled clock and the ``faults`` contract of docs/architecture.md.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np


def real_cell_or_standin(seed: int = 0, time_scale: float = 200.0) -> Any:
    """``Cell.default()`` with a fast clock if the cell exists, else the stand-in."""
    try:
        from robcal.mocks.cell.world import Cell  # type: ignore[import-not-found]
    except ImportError:
        return StandinCell(seed=seed, time_scale=time_scale)
    return Cell.default(seed=seed, time_scale=time_scale)


class StandinClock:
    def __init__(self, time_scale: float) -> None:
        self.time_scale = time_scale
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.time_scale

    def sleep(self, sim_s: float) -> None:
        if sim_s > 0:
            time.sleep(sim_s / self.time_scale)


@dataclass
class StandinFault:
    target: str
    kind: str
    count: int = 1
    at_s: float | None = None
    duration_s: float | None = None
    params: dict[str, Any] = field(default_factory=dict)


class StandinFaults:
    def __init__(self, clock: StandinClock) -> None:
        self._clock = clock
        self._faults: list[StandinFault] = []
        self._lock = threading.Lock()
        self.taken: list[str] = []

    def inject(self, target: str, kind: str, *, count: int = 1, at_s: float | None = None,
               duration_s: float | None = None, **params: Any) -> StandinFault:
        f = StandinFault(target, kind, count, at_s, duration_s, params)
        with self._lock:
            self._faults.append(f)
        return f

    def take(self, target: str, kind: str) -> StandinFault | None:
        now = self._clock.now()
        with self._lock:
            for f in self._faults:
                if (f.target, f.kind) == (target, kind) and f.duration_s is None and f.count > 0 \
                        and (f.at_s is None or f.at_s <= now):
                    f.count -= 1
                    if f.count == 0:
                        self._faults.remove(f)
                    self.taken.append(kind)
                    return f
        return None

    def active(self, target: str, kind: str) -> StandinFault | None:
        now = self._clock.now()
        with self._lock:
            for f in self._faults:
                if (f.target, f.kind) == (target, kind) and f.duration_s is not None:
                    start = f.at_s if f.at_s is not None else 0.0
                    if start <= now < start + f.duration_s:
                        return f
        return None


class StandinTracker:
    def __init__(self, cell: StandinCell) -> None:
        self._cell = cell
        self.environment = SimpleNamespace(temperature_c=20.0, pressure_hpa=1013.25, humidity_pct=50.0)
        self.sigma_range_mm = 0.010
        self.sigma_angle_rad = 2e-6

    def measure(self, duration_s: float) -> Any:
        p = self._cell.reflector_true_tracker_mm()
        x, y, z = p
        d = float(np.linalg.norm(p))
        az = math.atan2(y, x)
        el = math.asin(z / d)
        rng = self._cell.rng
        d += rng.normal(0, self.sigma_range_mm)
        az += rng.normal(0, self.sigma_angle_rad)
        el += rng.normal(0, self.sigma_angle_rad)
        xyz = np.array([d * math.cos(el) * math.cos(az), d * math.cos(el) * math.sin(az), d * math.sin(el)])
        return SimpleNamespace(hz_rad=az, v_rad=math.pi / 2 - el, distance_mm=d, xyz_mm=xyz,
                               sigma_range_mm=self.sigma_range_mm, sigma_angle_rad=self.sigma_angle_rad,
                               status="ok", t_sim_s=self._cell.clock.now(), duration_s=duration_s,
                               outlier=False)

    def lock_state(self) -> str:
        return "locked"

    def search(self, near_xyz_mm: Any = None, radius_mm: float = 50.0) -> bool:
        return True

    def set_environment(self, temp_c: float, pressure_hpa: float, humidity_pct: float) -> None:
        self.environment = SimpleNamespace(temperature_c=temp_c, pressure_hpa=pressure_hpa,
                                           humidity_pct=humidity_pct)

    def warmed_up(self) -> bool:
        return True


class StandinCell:
    def __init__(self, seed: int = 0, time_scale: float = 200.0) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.clock = StandinClock(time_scale)
        self.faults = StandinFaults(self.clock)
        self.tracker = StandinTracker(self)
        self._reflector = np.array([1200.0, 2500.0, 300.0])

    def reflector_true_tracker_mm(self) -> np.ndarray:
        return self._reflector.copy()

    def set_static_reflector(self, xyz_mm: Any) -> None:
        self._reflector = np.asarray(xyz_mm, dtype=float).reshape(3)


def test_standin_faults_are_consumed() -> None:
    cell = StandinCell()
    cell.faults.inject("tracker", "busy", count=2)
    assert cell.faults.take("tracker", "busy") is not None
    assert cell.faults.take("tracker", "busy") is not None
    assert cell.faults.take("tracker", "busy") is None
