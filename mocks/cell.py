"""The simulated cell: one seeded world every mock device draws from.

A :class:`Cell` holds a robot (nominal kinematics the controller believes in, a "true" arm the
tracker sees, repeatability noise), the true ``tracker_from_base`` and TCP, a reflector, obstacles
and occlusion windows, a laser tracker model (polar noise from a data-sheet spec, held per-instance
systematics, weather error, warm-up, lock states, outliers), a :class:`FaultInjector` and a scaled
:class:`~robcal.mocks.clock.SimClock`. Mocks (GeoCOM/T2SA servers, the RSI controller, ...) run in
their own threads and share one cell; every public method here is thread-safe.

Units: mm, rad, simulated seconds. Poses are ``a_from_b`` (``p_a = R p_b + t``). The tracker frame
is the instrument frame: origin at the tracker head, right-handed, z up (station at 0, no
orientation). Polar values follow GeoCOM: Hz clockwise from the instrument's zero direction, V the
zenith angle, slope distance d, and ``x = d·sinV·sinHz, y = d·sinV·cosHz, z = d·cosV``
(:mod:`robcal.geometry.polar`; ``polar_to_xyz`` and ``xyz_to_polar`` are re-exported here).
Ground truth is read from :attr:`Cell.truth`, never through a device protocol. The model and
the TOML ``[mock]`` table are described in docs/cell.md.
"""

from __future__ import annotations

import itertools
import math
import threading
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal import geometry
from robcal import kinematics as _kin
from robcal.errors import ConfigError, SolverError, UnreachableError
from robcal.geometry import (
    FloatArray,
    Pose,
    kuka_abc_deg_to_matrix,
    polar_to_xyz,
    quat_wxyz_to_matrix,
    rotvec_to_matrix,
    xyz_to_polar,
)
from robcal.kinematics import Kinematics
from robcal.mocks.clock import SimClock
from robcal.mocks.kinematics import perturbed
from robcal.tomlcheck import Reader

__all__ = [
    "REFLECTOR_CONSTANTS_MM",
    "Cell",
    "CellTruth",
    "Fault",
    "FaultInjector",
    "SimReading",
    "SimRobot",
    "SimTracker",
    "TrackerSystematics",
    "Weather",
    "polar_to_xyz",
    "refractivity_ppm",
    "xyz_to_polar",
]

_TWO_PI = 2.0 * math.pi


# =============================================================================================
# Weather
# =============================================================================================
@dataclass(frozen=True)
class Weather:
    """Air state: °C, hPa, % relative humidity."""

    temp_c: float = 20.0
    pressure_hpa: float = 1013.25
    humidity_pct: float = 50.0

    @property
    def temperature_c(self) -> float:
        """Alias of ``temp_c`` (the drivers' ``Environment`` spelling)."""
        return self.temp_c


def refractivity_ppm(w: Weather) -> float:
    """Group refractivity N (ppm) of this air for the distance meter
    (:func:`robcal.geometry.refractivity_ppm`, Leica's formula)."""
    return geometry.refractivity_ppm(w.temp_c, w.pressure_hpa, w.humidity_pct)


# =============================================================================================
# Reflectors
# =============================================================================================
#: ADM/additive constant of each reflector type (mm): the tracker reports the reflector centre
#: when the configured reflector is the one in the beam; otherwise the distance is off by
#: (true constant − configured constant). From Leica's LMF simulator reflector list.
REFLECTOR_CONSTANTS_MM: dict[str, float] = {
    "RRR1.5": 0.0, "RRR0.875": 0.0, "RRR0.5": 0.0, "BRR1.5": 0.0, "BRR0.5": 0.0,
    "TBR0.5": 5.3, "RFI0.5": 5.3, "CatEye75": 59.114, "SuperCatEye1.5": 26.1,
}


# =============================================================================================
# Faults
# =============================================================================================
@dataclass
class Fault:
    """A scheduled fault. ``at_s``: simulated time from which it applies (None = at injection);
    ``duration_s``: a time window ([at_s, at_s + duration_s)) instead of a count of takes."""

    id: int
    target: str
    kind: str
    count: int
    at_s: float
    duration_s: float | None
    params: dict[str, Any] = field(default_factory=dict)
    taken: int = 0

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

    def inject(self, target: str, kind: str, *, count: int = 1, at_s: float | None = None,
               duration_s: float | None = None, **params: Any) -> Fault:
        """Schedule a fault; returns it (its ``id`` lets ``cancel`` remove it)."""
        if target not in self.TARGETS:
            raise ValueError(f"fault target must be one of {self.TARGETS}, got {target!r}")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"fault kind must be a non-empty string, got {kind!r}")
        if duration_s is not None and not duration_s > 0:
            raise ValueError(f"fault duration_s must be > 0, got {duration_s!r}")
        if duration_s is None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise ValueError(f"fault count must be an integer >= 1, got {count!r}")
        with self._lock:
            f = Fault(self._next_id, target, kind, int(count), self._clock.now() if at_s is None
                      else float(at_s), None if duration_s is None else float(duration_s), dict(params))
            self._next_id += 1
            self._faults.append(f)
            return f

    def take(self, target: str, kind: str) -> Fault | None:
        """Consume one pending counted fault whose ``at_s`` has come (oldest first), or None."""
        now = self._clock.now()
        with self._lock:
            for f in self._faults:
                if f.target == target and f.kind == kind and f.duration_s is None and f.at_s <= now:
                    f.count -= 1
                    f.taken += 1
                    if f.count <= 0:
                        self._faults.remove(f)
                    self.history.append((now, f))
                    return f
        return None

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


# =============================================================================================
# The robot
# =============================================================================================
class SimRobot:
    """The arm: joints the mock controller sets, nominal and true flange poses (base frame)."""

    def __init__(self, nominal: Kinematics, true: Kinematics, home_joints_rad: FloatArray,
                 repeatability_mm: float, link_radius_mm: float, rng: np.random.Generator,
                 lock: threading.RLock) -> None:
        self.nominal = nominal
        self.true = true
        self._home = np.array(home_joints_rad, dtype=np.float64)
        self._home.setflags(write=False)
        self.repeatability_mm = float(repeatability_mm)
        #: per-axis σ of the rest-position scatter: ISO 9283 RP = mean + 3·std of the 3-D
        #: distance; for an isotropic Gaussian that is 3.62 σ per axis.
        self.repeatability_sigma_mm = self.repeatability_mm / 3.62
        self.link_radius_mm = float(link_radius_mm)
        self._rng = rng
        self._lock = lock
        self._q = np.array(self._home)
        self._rest_offset_mm: FloatArray | None = None
        if not nominal.within_limits(self._q):
            raise ConfigError("home joints outside the limits: "
                              + "; ".join(nominal.limit_violations(self._q)))

    @property
    def home_joints_rad(self) -> FloatArray:
        return np.array(self._home)

    @property
    def joints_rad(self) -> FloatArray:
        """Current actual joints (rad), a copy."""
        with self._lock:
            return np.array(self._q)

    def set_joints(self, q_rad: ArrayLike) -> None:
        """The mock controller moves the arm to ``q_rad`` (rad). Outside the limits: UnreachableError."""
        q = np.asarray(q_rad, dtype=np.float64).reshape(-1)
        if q.shape != (self.nominal.n_joints,) or not np.all(np.isfinite(q)):
            raise ValueError(f"set_joints: expected {self.nominal.n_joints} finite joint values (rad), "
                             f"got {q_rad!r}")
        if not self.nominal.within_limits(q):
            raise UnreachableError(f"set_joints: {'; '.join(self.nominal.limit_violations(q))}")
        with self._lock:
            if not np.array_equal(q, self._q):
                self._q = q.copy()
                self._rest_offset_mm = None  # a new rest position: a new repeatability draw

    def move_to(self, base_from_flange: Pose) -> FloatArray:
        """Convenience for tests and the dry run: nominal IK from the current joints, then set."""
        q = self.nominal.ik(base_from_flange, self.joints_rad)
        self.set_joints(q)
        return q

    def flange_nominal(self) -> Pose:
        """base_from_flange as the controller reports it (nominal model, current joints)."""
        return self.nominal.fk(self.joints_rad)

    def flange_true(self) -> Pose:
        """base_from_flange of the real arm (true model + this rest position's repeatability)."""
        with self._lock:
            q = np.array(self._q)
            if self._rest_offset_mm is None:
                self._rest_offset_mm = self._rng.normal(0.0, 1.0, 3) * self.repeatability_sigma_mm
            off = self._rest_offset_mm
        p = self.true.fk(q)
        return Pose(p.rotation, p.translation_mm + off)

    def link_segments_base_mm(self) -> list[tuple[FloatArray, FloatArray]]:
        """The arm's bulky links as segments in the base frame (true arm): base column to wrist."""
        pts = self.true.joint_positions_mm(self.joints_rad)
        chain = [np.zeros(3), *pts[: _WRIST_INDEX.get(self.nominal.name, 3) + 1]]
        return [(a, b) for a, b in itertools.pairwise(chain)
                if float(np.linalg.norm(b - a)) > 1e-6]


#: index of the first wrist joint per model: links up to there can block the beam
_WRIST_INDEX = {"kr16_2": 3, "ur5e": 3}


# =============================================================================================
# The tracker
# =============================================================================================
@dataclass(frozen=True)
class TrackerSystematics:
    """Per-instance systematic errors, drawn once per cell and held.

    Applied to the true polar values (face I): ``ΔHz = c / sinV + i · cotV + e_c·cosHz + e_s·sinHz``
    (collimation c, trunnion-axis tilt i, first-order azimuth encoder eccentricity e_c, e_s),
    ``ΔV = v_index``, ``Δd = range_offset + range_scale·d``.
    """

    range_offset_mm: float = 0.0
    range_scale_ppm: float = 0.0
    v_index_rad: float = 0.0
    collimation_rad: float = 0.0
    trunnion_tilt_rad: float = 0.0
    hz_ecc_cos_rad: float = 0.0
    hz_ecc_sin_rad: float = 0.0

    def errors(self, hz_rad: float, v_rad: float, distance_mm: float) -> tuple[float, float, float]:
        """(ΔHz rad, ΔV rad, Δd mm) at a true direction and distance."""
        sv = max(abs(math.sin(v_rad)), 1e-6)
        dhz = (self.collimation_rad / sv + self.trunnion_tilt_rad * math.cos(v_rad) / sv
               + self.hz_ecc_cos_rad * math.cos(hz_rad) + self.hz_ecc_sin_rad * math.sin(hz_rad))
        return dhz, self.v_index_rad, self.range_offset_mm + self.range_scale_ppm * 1e-6 * distance_mm


@dataclass(frozen=True)
class SimReading:
    """One simulated stationary measurement.

    ``xyz_mm`` (tracker frame) and the polar values agree through :func:`polar_to_xyz`. When
    ``status`` is not "ok" the distance and ``xyz_mm`` are NaN; the angles are where the head
    points (the last locked direction). ``sigma_range_mm``, ``sigma_angle_rad`` (transverse, i.e.
    V; Hz is ``sigma_hz_rad`` = σ_angle / sinV) are the 1σ the model used. ``outlier`` is the
    truth-side flag of a gross error added to this reading (tests only; a device never says so).
    """

    hz_rad: float
    v_rad: float
    distance_mm: float
    xyz_mm: FloatArray
    sigma_range_mm: float
    sigma_angle_rad: float
    status: str
    t_sim_s: float
    duration_s: float
    outlier: bool = False
    sigma_hz_rad: float = float("nan")
    face: int = 1
    weather: Weather | None = None
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass(frozen=True)
class _TrackerSpec:
    range_sigma_um: float = 5.0
    range_sigma_um_per_m: float = 0.15
    transverse_sigma_um: float = 7.5
    transverse_sigma_um_per_m: float = 3.0
    base_measurement_s: float = 1.0
    noise_floor_ratio: float = 0.5
    noise_max_ratio: float = 4.0
    systematics_scale: float = 1.0
    range_offset_sigma_um: float = 2.5
    range_scale_sigma_ppm: float = 0.15
    v_index_sigma_urad: float = 2.0
    axis_error_sigma_urad: float = 1.5
    true_temp_c: float = 20.0
    true_pressure_hpa: float = 1013.25
    true_humidity_pct: float = 50.0
    temp_drift_c_per_h: float = 0.0
    configured_temp_c: float = 20.0
    configured_pressure_hpa: float = 1013.25
    configured_humidity_pct: float = 50.0
    reflector: str = "RRR1.5"
    warm_up_s: float = 0.0
    settle_tau_s: float = 0.0
    warm_noise_factor: float = 1.0
    warm_drift_um: float = 0.0
    outlier_rate: float = 0.0
    outlier_mm: float = 0.1
    prediction_grace_s: float = 0.3
    relock_s: float = 0.5
    auto_relock: bool = True
    start_locked: bool = True
    min_range_m: float = 0.5
    max_range_m: float = 60.0


@dataclass(frozen=True)
class _Obstacle:
    kind: str  # "sphere" | "box" | "window"
    a: FloatArray | None = None  # sphere centre / box min (mm, tracker frame)
    b: FloatArray | None = None  # box max
    radius_mm: float = 0.0
    start_s: float = 0.0
    end_s: float = math.inf
    name: str = ""

    def blocks(self, p_mm: FloatArray) -> bool:
        """Does the beam from the tracker origin to ``p_mm`` pass through this obstacle?"""
        if self.kind == "sphere":
            assert self.a is not None
            return _segment_point_distance(np.zeros(3), p_mm, self.a) < self.radius_mm
        if self.kind == "box":
            assert self.a is not None and self.b is not None
            return _segment_hits_box(p_mm, self.a, self.b)
        return False


def _segment_point_distance(a: FloatArray, b: FloatArray, c: FloatArray) -> float:
    ab = b - a
    den = float(ab @ ab)
    s = 0.0 if den == 0 else min(1.0, max(0.0, float((c - a) @ ab) / den))
    return float(np.linalg.norm(a + s * ab - c))


def _segment_segment_distance(p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray) -> float:
    """Shortest distance between segments [p0, p1] and [q0, q1] (sampled exactly enough here)."""
    u, v, w = p1 - p0, q1 - q0, p0 - q0
    a, b, c, d, e = float(u @ u), float(u @ v), float(v @ v), float(u @ w), float(v @ w)
    den = a * c - b * b
    s = 0.0 if den < 1e-12 else min(1.0, max(0.0, (b * e - c * d) / den))
    t = 0.0 if c < 1e-12 else min(1.0, max(0.0, (b * s + e) / c))
    s = 0.0 if a < 1e-12 else min(1.0, max(0.0, (b * t - d) / a))
    return float(np.linalg.norm((p0 + s * u) - (q0 + t * v)))


def _segment_hits_box(p: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    """Slab test for the segment from the origin to p against an axis-aligned box."""
    t0, t1 = 0.0, 1.0
    for k in range(3):
        if abs(p[k]) < 1e-12:
            if not lo[k] <= 0.0 <= hi[k]:
                return False
            continue
        a, b = lo[k] / p[k], hi[k] / p[k]
        if a > b:
            a, b = b, a
        t0, t1 = max(t0, a), min(t1, b)
        if t0 > t1:
            return False
    return True


class SimTracker:
    """The laser tracker: polar noise, held systematics, weather, warm-up, lock states, faults."""

    def __init__(self, cell: Cell, spec: _TrackerSpec, systematics: TrackerSystematics,
                 obstacles: Sequence[_Obstacle], rng: np.random.Generator) -> None:
        self._cell = cell
        self.spec = spec
        self._sys = systematics
        self._obstacles = list(obstacles)
        self._rng = rng
        self._lock = cell._lock
        self._env = Weather(spec.configured_temp_c, spec.configured_pressure_hpa,
                            spec.configured_humidity_pct)
        self._reflector = spec.reflector
        self._state = "none"  # "locked" | "none"
        self._lost_since: float | None = None
        self._lost_reason = "no_target"
        self._visible_since: float | None = None
        self._last_dir: tuple[float, float] = (0.0, math.pi / 2)
        self._locked_at = -math.inf  # when the automatic re-lock caught the reflector again
        self._started = False

    def _start(self) -> None:
        """Initial lock (called once the cell is fully built)."""
        with self._lock:
            now = self._cell.clock.now()
            vis, _ = self._visible(now)
            if self.spec.start_locked and vis:
                self._state = "locked"
                self._point_at(self._cell.reflector_true_tracker_mm())
            self._started = True

    # ---- configuration --------------------------------------------------------------------
    @property
    def systematics(self) -> TrackerSystematics:
        return self._sys

    @property
    def environment(self) -> Weather:
        """The weather configured on the instrument (what it corrects distances for)."""
        with self._lock:
            return self._env

    def set_environment(self, temp_c: float, pressure_hpa: float, humidity_pct: float = 50.0) -> None:
        vals = (temp_c, pressure_hpa, humidity_pct)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in vals):
            raise ValueError(f"set_environment: values must be finite numbers, got {vals}")
        if not (-40 <= temp_c <= 70 and 400 <= pressure_hpa <= 1200 and 0 <= humidity_pct <= 100):
            raise ValueError(f"set_environment: T {temp_c} °C, P {pressure_hpa} hPa, RH {humidity_pct} % "
                             "outside [-40, 70] °C, [400, 1200] hPa, [0, 100] %")
        with self._lock:
            self._env = Weather(float(temp_c), float(pressure_hpa), float(humidity_pct))

    @property
    def reflector(self) -> str:
        """The reflector type the instrument is set up for."""
        with self._lock:
            return self._reflector

    def set_reflector(self, name: str) -> None:
        if name not in REFLECTOR_CONSTANTS_MM:
            raise ValueError(f"unknown reflector {name!r}; known: {', '.join(REFLECTOR_CONSTANTS_MM)}")
        with self._lock:
            self._reflector = name

    def true_weather(self, t_sim_s: float | None = None) -> Weather:
        """The real air state at ``t_sim_s`` (default now): truth-side."""
        t = self._cell.clock.now() if t_sim_s is None else t_sim_s
        s = self.spec
        return Weather(s.true_temp_c + s.temp_drift_c_per_h * t / 3600.0, s.true_pressure_hpa,
                       s.true_humidity_pct)

    def weather_ppm(self, t_sim_s: float | None = None) -> float:
        """Distance error (ppm) from configured vs true weather: d_meas = d·(1 + ppm·10⁻⁶)."""
        with self._lock:
            env = self._env
        return refractivity_ppm(self.true_weather(t_sim_s)) - refractivity_ppm(env)

    # ---- warm-up ----------------------------------------------------------------------------
    def warmed_up(self) -> bool:
        return self._cell.clock.now() >= self.spec.warm_up_s

    def _settle(self, now: float) -> float:
        """1 just after warm-up, decaying to 0 with settle_tau_s."""
        s = self.spec
        if s.settle_tau_s <= 0:
            return 0.0
        return math.exp(-max(0.0, now - s.warm_up_s) / s.settle_tau_s)

    # ---- noise model ------------------------------------------------------------------------
    def sigmas(self, distance_mm: float, v_rad: float, duration_s: float,
               t_sim_s: float | None = None) -> tuple[float, float, float]:
        """(σ_range mm, σ_transverse-angle rad (= σ_V), σ_Hz rad) for a stationary measurement.

        Spec: σ_r = a_r + b_r·d, σ_t = a_t + b_t·d (µm, d in m) hold at ``base_measurement_s``;
        a measurement of T seconds scales them by ``clip(sqrt(base/T), floor_ratio, max_ratio)``,
        and by the warm-up factor just after warm-up.
        """
        s = self.spec
        d_m = distance_mm / 1000.0
        t = max(float(duration_s), 1e-6)
        k = min(max(math.sqrt(s.base_measurement_s / t), s.noise_floor_ratio), s.noise_max_ratio)
        now = self._cell.clock.now() if t_sim_s is None else t_sim_s
        k *= 1.0 + (s.warm_noise_factor - 1.0) * self._settle(now)
        sr = (s.range_sigma_um + s.range_sigma_um_per_m * d_m) * 1e-3 * k
        st = (s.transverse_sigma_um + s.transverse_sigma_um_per_m * d_m) * 1e-3 * k
        sa = st / max(distance_mm, 1e-9)
        sh = sa / max(abs(math.sin(v_rad)), 1e-6)
        return sr, sa, sh

    def expected_bias(self, xyz_true_mm: ArrayLike,
                      t_sim_s: float | None = None) -> tuple[float, float, float]:
        """Truth-side: the mean (ΔHz rad, ΔV rad, Δd mm) of readings of a point now: the held
        systematics, the weather error, the reflector-constant error and the warm-up drift."""
        hz, v, d = xyz_to_polar(xyz_true_mm)
        now = self._cell.clock.now() if t_sim_s is None else t_sim_s
        dhz, dv, dd = self._sys.errors(hz, v, d)
        with self._lock:
            refl = self._reflector
        dd += self.weather_ppm(now) * 1e-6 * d
        dd += REFLECTOR_CONSTANTS_MM[self._cell.truth.reflector] - REFLECTOR_CONSTANTS_MM[refl]
        settle = self._settle(now)
        dd += self.spec.warm_drift_um * 1e-3 * settle
        dv += self.spec.warm_drift_um * 1e-6 * settle * 0.5  # a little index drift too (rad)
        return dhz, dv, dd

    # ---- visibility and lock ------------------------------------------------------------------
    def _visible(self, now: float, t0: float | None = None,
                 pose: tuple[FloatArray, FloatArray | None] | None = None) -> tuple[bool, str]:
        """Can the beam reach the reflector at ``now`` (and over [t0, now] for windows)?"""
        t0 = now if t0 is None else t0
        cell = self._cell
        faults = cell.faults
        if faults.overlapping("tracker", "asleep", t0, now):
            return False, "asleep"
        if faults.overlapping("tracker", "no_target", t0, now):
            return False, "no_target"
        if faults.overlapping("tracker", "beam_break", t0, now):
            return False, "beam_break"
        for i, ob in enumerate(self._obstacles):
            if ob.kind == "window" and ob.start_s <= now and ob.end_s > t0:
                return False, f"occlusion window {ob.name or i + 1} ({ob.start_s:g}..{ob.end_s:g} s)"
        p, r_tf = cell._reflector_pose() if pose is None else pose
        d = float(np.linalg.norm(p))
        if not self.spec.min_range_m * 1000.0 <= d <= self.spec.max_range_m * 1000.0:
            return False, (f"reflector at {d / 1000.0:.3f} m, outside the range "
                           f"[{self.spec.min_range_m:g}, {self.spec.max_range_m:g}] m")
        for i, ob in enumerate(self._obstacles):
            if ob.kind != "window" and ob.start_s <= now and ob.end_s > t0 and ob.blocks(p):
                return False, f"beam blocked by obstacle {ob.name or i + 1} ({ob.kind})"
        if r_tf is not None:  # on the robot (a reflector on a stand faces the tracker)
            off = cell._facing_angle_rad(p, r_tf)
            half = cell.truth.acceptance_half_angle_rad
            if off > half:
                return False, (f"reflector faces away: {math.degrees(off):.1f}° off the beam, "
                               f"acceptance ±{math.degrees(half):.0f}°")
        rad = cell.robot.link_radius_mm
        if rad > 0:
            t_fb = cell.truth.tracker_from_base
            for i, (a, b) in enumerate(cell.robot.link_segments_base_mm()):
                if _segment_segment_distance(np.zeros(3), p, t_fb.apply(a), t_fb.apply(b)) < rad:
                    return False, f"beam blocked by the robot arm (link {i + 1})"
        return True, ""

    def _update(self, now: float, t0: float | None = None,
                hard_reason: str | None = None) -> tuple[bool, str, FloatArray]:
        """Advance the lock state machine to ``now``; returns (visible, reason, true reflector)."""
        pose = self._cell._reflector_pose()
        p = pose[0]
        vis, why = self._visible(now, t0, pose)
        if hard_reason is not None:
            vis, why = False, hard_reason
        if not vis and why in ("no_target", "asleep") and self._state == "locked":
            self._state, self._lost_since, self._lost_reason = "none", None, why
        if (self._state == "locked" and vis and self._lost_since is not None
                and now - self._lost_since > self.spec.prediction_grace_s):
            # lost at the last look and nobody looked during the grace time: count it as lost
            # (conservative), then re-acquire as from "none"
            self._state, self._lost_since, self._visible_since = "none", None, None
        if self._state == "locked":
            if vis:
                self._lost_since = None
                self._point_at(p)
            else:
                if self._lost_since is None:
                    self._lost_since = now
                    self._lost_reason = why
                if why == "beam_break" or now - self._lost_since > self.spec.prediction_grace_s:
                    self._state = "none"
                    self._lost_since = None
                    self._visible_since = None
        if self._state == "none":
            if vis and self.spec.auto_relock and self._lost_reason not in ("no_target",):
                if self._visible_since is None:
                    self._visible_since = now
                if now - self._visible_since >= self.spec.relock_s:
                    self._state = "locked"
                    self._locked_at = self._visible_since + self.spec.relock_s
                    self._visible_since = None
                    self._point_at(p)
            elif not vis:
                self._visible_since = None
        return vis, why, p

    def _point_at(self, p: FloatArray) -> None:
        hz, v, _ = xyz_to_polar(p)
        self._last_dir = (hz, v)

    def lock_state(self) -> str:
        """"locked", "prediction" (lost less than prediction_grace_s ago) or "none"."""
        with self._lock:
            now = self._cell.clock.now()
            self._update(now)
            if self._state == "locked":
                return "prediction" if self._lost_since is not None else "locked"
            return "none"

    def search(self, near_xyz_mm: ArrayLike | None = None, radius_mm: float = 50.0) -> bool:
        """Look for the reflector (within ``radius_mm`` of ``near_xyz_mm`` if given) and lock on."""
        with self._lock:
            now = self._cell.clock.now()
            if self._cell.faults.take("tracker", "no_target") is not None:
                self._state, self._lost_reason = "none", "no_target"
                return False
            pose = self._cell._reflector_pose()
            p = pose[0]
            vis, _ = self._visible(now, None, pose)
            near_ok = near_xyz_mm is None or float(
                np.linalg.norm(p - np.asarray(near_xyz_mm, dtype=np.float64).reshape(3))) <= radius_mm
            if vis and near_ok:
                self._state, self._lost_since, self._visible_since = "locked", None, None
                self._locked_at = -math.inf  # an explicit search: measurements start afresh
                self._lost_reason = ""
                self._point_at(p)
                return True
            self._state, self._lost_since, self._lost_reason = "none", None, "search failed"
            self._visible_since = None
            return False

    # ---- measure ----------------------------------------------------------------------------
    def measure(self, duration_s: float = 1.0, *, wait: bool = False) -> SimReading:
        """A stationary measurement of ``duration_s`` simulated seconds ending now.

        Does not block unless ``wait`` (then it sleeps ``duration_s`` on the cell clock first);
        the mock decides the timing. Status, in order of precedence: "not_ready" (warming up,
        asleep), "no_target" (no lock, no_target fault), "beam_broken" (beam_break fault, an
        occlusion during the interval, lock lost or in prediction), else "ok".
        """
        if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"measure: duration_s must be a finite number >= 0, got {duration_s!r}")
        if wait:
            self._cell.clock.sleep(duration_s)
        faults = self._cell.faults
        with self._lock:
            now = self._cell.clock.now()
            t0 = now - float(duration_s)
            # one draw of fixed size per reading, whatever the outcome: reproducible sequences
            z = self._rng.standard_normal(6)
            u = self._rng.random(2)
            status, msg = "ok", ""
            p: FloatArray | None = None
            if now < self.spec.warm_up_s:
                status, msg = "not_ready", f"warming up until t = {self.spec.warm_up_s:g} s"
            elif faults.take("tracker", "asleep") is not None:
                status, msg = "not_ready", "asleep (injected)"
                self._update(now, t0, "asleep")
            else:
                hard = None
                if faults.take("tracker", "no_target") is not None:
                    hard = "no_target"
                elif faults.take("tracker", "beam_break") is not None:
                    hard = "beam_break"
                vis, why, p = self._update(now, t0, hard)
                if why == "asleep":
                    status, msg = "not_ready", "asleep (injected)"
                elif why == "no_target":
                    status, msg = "no_target", "no target (injected)"
                elif not vis:
                    status, msg = "beam_broken", why
                elif self._state != "locked" or self._lost_since is not None:
                    status = ("no_target" if self._lost_reason in ("no_target", "", "search failed")
                              else "beam_broken")
                    msg = "not locked" + (f" (lost: {self._lost_reason})" if self._lost_reason else "")
                elif self._locked_at > t0:
                    status, msg = "beam_broken", (f"lock re-acquired at t = {self._locked_at:.3f} s, "
                                                  "during the measurement")
            return self._reading(now, float(duration_s), status, msg, z, u, p)

    def _reading(self, now: float, duration: float, status: str, msg: str, z: FloatArray,
                 u: FloatArray, p: FloatArray | None = None) -> SimReading:
        env = self._env
        if status != "ok":
            hz, v = self._last_dir
            nan = float("nan")
            return SimReading(hz, v, nan, np.full(3, nan), nan, nan, status, now, duration,
                              weather=env, message=msg)
        if p is None:
            p = self._cell.reflector_true_tracker_mm()
        hz0, v0, d0 = xyz_to_polar(p)
        dhz, dv, dd = self.expected_bias(p, now)
        sr, sa, sh = self.sigmas(d0, v0, duration, now)
        hz = hz0 + dhz + sh * z[0]
        v = v0 + dv + sa * z[1]
        d = d0 + dd + sr * z[2]
        xyz = polar_to_xyz(hz, v, d)
        outlier = bool(u[0] < self.spec.outlier_rate)
        if outlier:
            direction = z[3:6] / max(float(np.linalg.norm(z[3:6])), 1e-12)
            xyz = xyz + direction * self.spec.outlier_mm * (1.0 + 2.0 * float(u[1]))
            hz, v, d = xyz_to_polar(xyz)
            xyz = polar_to_xyz(hz, v, d)
        hz = float(hz % _TWO_PI)
        v, d = float(v), float(d)
        self._last_dir = (hz, v)
        return SimReading(hz, v, d, xyz, sr, sa, "ok", now, duration, outlier, sigma_hz_rad=sh,
                          weather=env)


# =============================================================================================
# Truth and the cell
# =============================================================================================
@dataclass(frozen=True)
class CellTruth:
    """Ground truth of a cell (tests and the dry run read truth only from here)."""

    tracker_from_base: Pose
    tcp_mm: FloatArray
    reflector_facing_flange: FloatArray  # unit vector, flange frame
    acceptance_half_angle_rad: float
    reflector: str
    robot_nominal: Kinematics
    robot_true: Kinematics
    tracker_systematics: TrackerSystematics
    true_weather_at_start: Weather
    seed: int


_ROBOT_DEFAULTS = {
    # home, tracker_from_base (translation mm, KUKA A B C deg), tcp mm, facing (flange frame)
    "kr16_2": dict(home_deg=[0.0, -90.0, 90.0, 0.0, 0.0, 0.0],
                   t_mm=[3300.0, 1100.0, -1400.0], abc_deg=[-160.0, 0.05, -0.03],
                   tcp_mm=[12.0, -8.0, 95.0], facing=[0.0, 0.0, 1.0]),
    "ur5e": dict(home_deg=[0.0, -90.0, 90.0, -90.0, -90.0, 0.0],
                 t_mm=[2200.0, -600.0, -1000.0], abc_deg=[-15.0, 0.04, 0.02],
                 tcp_mm=[6.0, 10.0, 70.0], facing=[0.0, -1.0, 0.0]),
}


def _facing_yaw_deg(base_from_flange_home: Pose, tcp_mm: FloatArray, facing_flange: FloatArray,
                    t_mm: FloatArray) -> float:
    """Yaw (deg, about z) of a base at ``t_mm`` (tracker frame) that turns the home reflector
    towards the tracker."""
    h = base_from_flange_home.rotation @ facing_flange
    p_h = base_from_flange_home.apply(tcp_mm)
    if math.hypot(h[0], h[1]) < 0.3:  # the reflector looks up or down at home: face the base
        return math.degrees(math.atan2(-t_mm[1], -t_mm[0]))
    yaw = math.atan2(-t_mm[1], -t_mm[0]) - math.atan2(h[1], h[0])
    for _ in range(5):
        c, s_ = math.cos(yaw), math.sin(yaw)
        r = t_mm[:2] + np.array([c * p_h[0] - s_ * p_h[1], s_ * p_h[0] + c * p_h[1]])
        yaw = math.atan2(-r[1], -r[0]) - math.atan2(h[1], h[0])
    return math.degrees(math.remainder(yaw, 2.0 * math.pi))


class Cell:
    """The simulated world. Build with :meth:`from_table`, :meth:`from_file` or :meth:`default`."""

    def __init__(self, table: dict[str, Any] | None = None, *, where: str = "[mock]",
                 file: str | None = None) -> None:
        self._lock = threading.RLock()
        r = Reader({} if table is None else table, where, file)
        self.source = file
        self.seed = r.integer("seed", 0, min=0)
        time_scale = r.number("time_scale", 1.0, min=0.0, min_open=True)
        self.clock = SimClock(time_scale)
        ss = np.random.SeedSequence(self.seed)
        arm_ss, geo_ss, sys_ss, noise_ss, rep_ss, mock_ss = ss.spawn(6)
        #: for mocks that need randomness (jitter, garbling); independent of the cell's own draws
        self.rng = np.random.default_rng(mock_ss)
        self.faults = FaultInjector(self.clock)
        self._static_reflector: FloatArray | None = None

        # ---- robot ------------------------------------------------------------------------
        rr = r.sub("robot") or Reader({}, f"[{where.strip('[]')}.robot]", file)
        model = rr.choice("model", "kr16_2", sorted(_kin.MODELS))
        nominal = _kin.nominal(model)
        dfl = _ROBOT_DEFAULTS[model]
        home_deg = rr.vector("home_joints_deg", nominal.n_joints, dfl["home_deg"], what="angles (deg)")
        assert home_deg is not None
        home = np.radians(home_deg)
        if not nominal.within_limits(home):
            raise rr.error("home_joints_deg", "outside the joint limits: "
                           + "; ".join(nominal.limit_violations(home)))
        joint_off = rr.number("joint_offset_sigma_deg", 0.01, min=0.0, max=1.0)
        link_err = rr.number("link_error_sigma_mm", 0.1, min=0.0, max=10.0)
        tilt = rr.number("axis_tilt_sigma_deg", 0.0, min=0.0, max=1.0)
        gear = rr.number("gear_ratio_sigma_ppm", 0.0, min=0.0, max=10000.0)
        rep = rr.number("repeatability_mm", _kin.REPEATABILITY_MM[model], min=0.0, max=5.0)
        link_radius = rr.number("link_radius_mm", 0.0, min=0.0, max=500.0)
        rr.done()
        nominal = nominal.with_home(home)
        true = perturbed(nominal, np.random.default_rng(arm_ss),
                         joint_offset_sigma_rad=math.radians(joint_off),
                         link_error_sigma_mm=link_err, axis_tilt_sigma_rad=math.radians(tilt),
                         gear_ratio_sigma=gear * 1e-6)

        # ---- truth ------------------------------------------------------------------------
        geo = np.random.default_rng(geo_ss)
        rt = r.sub("truth") or Reader({}, f"[{where.strip('[]')}.truth]", file)
        # random defaults are drawn whatever the config says, so one key given does not shift
        # the draws of the others
        g_dist, g_bearing = geo.uniform(3000.0, 6000.0), geo.uniform(-math.pi, math.pi)
        g_z, g_jitter = geo.uniform(-1500.0, -500.0), geo.uniform(-10.0, 10.0)
        g_tilt = geo.normal(0.0, 0.05, 2)
        tcp_rand = np.array([geo.uniform(-30, 30), geo.uniform(-30, 30), geo.uniform(60, 160)])
        tcp = rt.vector("tcp_mm", 3, None)
        tcp = tcp_rand if tcp is None else tcp
        facing = rt.vector("reflector_facing", 3, dfl["facing"], check=lambda a: None if float(
            np.linalg.norm(a)) > 1e-9 else "expected a non-zero direction (flange frame)")
        assert facing is not None
        facing = facing / float(np.linalg.norm(facing))
        t_rand = np.array([g_dist * math.cos(g_bearing), g_dist * math.sin(g_bearing), g_z])
        yaw = _facing_yaw_deg(nominal.fk(home), tcp, facing, t_rand) + g_jitter
        t_fb = self._read_pose(rt, "tracker_from_base",
                               Pose(kuka_abc_deg_to_matrix(yaw, g_tilt[0], g_tilt[1]), t_rand))
        accept = rt.number("acceptance_half_angle_deg", 30.0, min=0.0, max=90.0, min_open=True)
        reflector = rt.choice("reflector", "RRR1.5", list(REFLECTOR_CONSTANTS_MM))
        static = rt.vector("static_reflector_mm", 3, None)
        rt.done()

        # ---- tracker ----------------------------------------------------------------------
        spec = self._read_tracker(r.sub("tracker"), reflector, where, file)
        srng = np.random.default_rng(sys_ss)
        k = spec.systematics_scale
        zs = srng.standard_normal(7)
        systematics = TrackerSystematics(
            range_offset_mm=k * spec.range_offset_sigma_um * 1e-3 * zs[0],
            range_scale_ppm=k * spec.range_scale_sigma_ppm * zs[1],
            v_index_rad=k * spec.v_index_sigma_urad * 1e-6 * zs[2],
            collimation_rad=k * spec.axis_error_sigma_urad * 1e-6 * zs[3],
            trunnion_tilt_rad=k * spec.axis_error_sigma_urad * 1e-6 * zs[4],
            hz_ecc_cos_rad=k * spec.axis_error_sigma_urad * 1e-6 * zs[5],
            hz_ecc_sin_rad=k * spec.axis_error_sigma_urad * 1e-6 * zs[6],
        )
        obstacles = [self._read_obstacle(o) for o in r.subs("occlusions")]
        fault_specs = r.subs("faults")
        r.done()

        self.truth = CellTruth(
            tracker_from_base=t_fb, tcp_mm=tcp, reflector_facing_flange=facing,
            acceptance_half_angle_rad=math.radians(accept), reflector=reflector,
            robot_nominal=nominal, robot_true=true, tracker_systematics=systematics,
            true_weather_at_start=Weather(spec.true_temp_c, spec.true_pressure_hpa,
                                          spec.true_humidity_pct),
            seed=self.seed,
        )
        for a in (self.truth.tcp_mm, self.truth.reflector_facing_flange):
            a.setflags(write=False)
        self.robot = SimRobot(nominal, true, home, rep, link_radius, np.random.default_rng(rep_ss),
                              self._lock)
        self.tracker = SimTracker(self, spec, systematics, obstacles, np.random.default_rng(noise_ss))
        if static is not None:
            self._static_reflector = static
        for fr in fault_specs:
            self._read_fault(fr)
        self.tracker._start()

    # ---- constructors -----------------------------------------------------------------------
    @classmethod
    def from_table(cls, toml_table: dict[str, Any], *, where: str = "[mock]",
                   file: str | None = None) -> Cell:
        """A cell from the contents of a ``[mock]`` table (strictly validated: ConfigError)."""
        return cls(toml_table, where=where, file=file)

    @classmethod
    def from_file(cls, path: str | Path) -> Cell:
        """A cell from a TOML file with a ``[mock]`` table."""
        p = Path(path)
        try:
            with p.open("rb") as fh:
                doc = tomllib.load(fh)
        except OSError as e:
            raise ConfigError(f"{p}: cannot read the cell file: {e.strerror or e}") from e
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from e
        if "mock" not in doc:
            raise ConfigError(f"{p}: no [mock] table (the simulated cell is described there)")
        return cls(doc["mock"], where="[mock]", file=str(p))

    @classmethod
    def default(cls, seed: int = 0, robot: str = "kr16_2", *, time_scale: float = 1.0,
                **tracker: Any) -> Cell:
        """A sensible cell for tests: the model's default geometry (stated, not random), the
        AT500-class tracker spec, tracker ready and locked at start, no outliers. Extra keyword
        arguments go into ``[mock.tracker]`` (e.g. ``outlier_rate=0.01``, ``warm_up_s=60``)."""
        if robot not in _ROBOT_DEFAULTS:
            raise ConfigError(f"Cell.default: unknown robot {robot!r}; known: {', '.join(_ROBOT_DEFAULTS)}")
        d = _ROBOT_DEFAULTS[robot]
        table: dict[str, Any] = {
            "seed": seed, "time_scale": time_scale,
            "robot": {"model": robot},
            "truth": {"tracker_from_base": {"translation_mm": list(d["t_mm"]),
                                            "kuka_abc_deg": list(d["abc_deg"])},
                      "tcp_mm": list(d["tcp_mm"]), "reflector_facing": list(d["facing"])},
        }
        if tracker:
            table["tracker"] = dict(tracker)
        return cls(table, where="Cell.default")

    # ---- world ------------------------------------------------------------------------------
    def reflector_true_tracker_mm(self) -> FloatArray:
        """True reflector centre now, tracker frame (mm)."""
        return self._reflector_pose()[0]

    def _reflector_pose(self) -> tuple[FloatArray, FloatArray | None]:
        """(true reflector centre, tracker frame mm; rotation tracker_from_flange or None when the
        reflector is on a stand)."""
        with self._lock:
            if self._static_reflector is not None:
                return np.array(self._static_reflector), None
            flange = self.robot.flange_true()
        t_fb = self.truth.tracker_from_base
        p = t_fb.apply(flange.apply(self.truth.tcp_mm))
        return p, t_fb.rotation @ flange.rotation

    def set_static_reflector(self, xyz_mm: ArrayLike | None) -> None:
        """Put a reflector on a stand at ``xyz_mm`` (tracker frame), facing the tracker; None puts
        it back on the robot."""
        with self._lock:
            if xyz_mm is None:
                self._static_reflector = None
                return
            p = np.asarray(xyz_mm, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(p)):
                raise ValueError(f"set_static_reflector: not finite: {xyz_mm!r}")
            self._static_reflector = p

    def _facing_angle_rad(self, p_tracker_mm: FloatArray, r_tf: FloatArray) -> float:
        """Angle between the reflector's axis and the direction back to the tracker (rad)."""
        axis = r_tf @ self.truth.reflector_facing_flange
        back = -p_tracker_mm / max(float(np.linalg.norm(p_tracker_mm)), 1e-12)
        return math.acos(max(-1.0, min(1.0, float(axis @ back))))

    def true_tcp_tracker_mm(self, joints_rad: ArrayLike) -> FloatArray:
        """Truth-side helper: where the reflector would be at ``joints_rad`` (no repeatability)."""
        f = self.robot.true.fk(joints_rad)
        return self.truth.tracker_from_base.apply(f.apply(self.truth.tcp_mm))

    def __repr__(self) -> str:
        return (f"Cell(seed={self.seed}, robot={self.robot.nominal.name!r}, "
                f"time_scale={self.clock.time_scale:g})")

    # ---- TOML readers ------------------------------------------------------------------------
    @staticmethod
    def _read_pose(rt: Reader, key: str, default: Pose) -> Pose:
        tr = rt.sub(key)
        if tr is None:
            return default
        t = tr.vector("translation_mm", 3, None)
        if t is None:
            raise tr.error("translation_mm", "missing (3 numbers, mm, the base origin in the tracker frame)")
        forms = [k for k in ("kuka_abc_deg", "rotvec_rad", "rotvec_deg", "quat_wxyz") if tr.has(k)]
        if len(forms) != 1:
            raise tr.error(None, "give exactly one rotation: kuka_abc_deg, rotvec_rad, rotvec_deg or "
                           f"quat_wxyz (got {', '.join(forms) or 'none'})")
        form = forms[0]
        try:
            if form == "quat_wxyz":
                q = tr.vector(form, 4, None)
                assert q is not None
                rot = quat_wxyz_to_matrix(q)
            else:
                v = tr.vector(form, 3, None)
                assert v is not None
                if form == "kuka_abc_deg":
                    rot = kuka_abc_deg_to_matrix(*v)
                elif form == "rotvec_rad":
                    rot = rotvec_to_matrix(v)
                else:
                    rot = rotvec_to_matrix(np.radians(v))
        except SolverError as e:
            raise tr.error(form, str(e)) from e
        tr.done()
        return Pose(rot, t)

    @staticmethod
    def _read_tracker(tr: Reader | None, reflector: str, where: str, file: str | None) -> _TrackerSpec:
        if tr is None:
            tr = Reader({}, f"[{where.strip('[]')}.tracker]", file)
        d = _TrackerSpec()
        n = tr.number
        spec = _TrackerSpec(
            range_sigma_um=n("range_sigma_um", d.range_sigma_um, min=0.0),
            range_sigma_um_per_m=n("range_sigma_um_per_m", d.range_sigma_um_per_m, min=0.0),
            transverse_sigma_um=n("transverse_sigma_um", d.transverse_sigma_um, min=0.0),
            transverse_sigma_um_per_m=n("transverse_sigma_um_per_m", d.transverse_sigma_um_per_m, min=0.0),
            base_measurement_s=n("base_measurement_s", d.base_measurement_s, min=0.0, min_open=True),
            noise_floor_ratio=n("noise_floor_ratio", d.noise_floor_ratio, min=0.0, max=1.0),
            noise_max_ratio=n("noise_max_ratio", d.noise_max_ratio, min=1.0),
            systematics_scale=n("systematics_scale", d.systematics_scale, min=0.0),
            range_offset_sigma_um=n("range_offset_sigma_um", d.range_offset_sigma_um, min=0.0),
            range_scale_sigma_ppm=n("range_scale_sigma_ppm", d.range_scale_sigma_ppm, min=0.0),
            v_index_sigma_urad=n("v_index_sigma_urad", d.v_index_sigma_urad, min=0.0),
            axis_error_sigma_urad=n("axis_error_sigma_urad", d.axis_error_sigma_urad, min=0.0),
            true_temp_c=n("true_temp_c", d.true_temp_c, min=-40.0, max=70.0),
            true_pressure_hpa=n("true_pressure_hpa", d.true_pressure_hpa, min=400.0, max=1200.0),
            true_humidity_pct=n("true_humidity_pct", d.true_humidity_pct, min=0.0, max=100.0),
            temp_drift_c_per_h=n("temp_drift_c_per_h", d.temp_drift_c_per_h, min=-20.0, max=20.0),
            configured_temp_c=n("configured_temp_c", d.configured_temp_c, min=-40.0, max=70.0),
            configured_pressure_hpa=n("configured_pressure_hpa", d.configured_pressure_hpa, min=400.0,
                                      max=1200.0),
            configured_humidity_pct=n("configured_humidity_pct", d.configured_humidity_pct, min=0.0,
                                      max=100.0),
            reflector=tr.choice("configured_reflector", reflector, list(REFLECTOR_CONSTANTS_MM)),
            warm_up_s=n("warm_up_s", d.warm_up_s, min=0.0),
            settle_tau_s=n("settle_tau_s", d.settle_tau_s, min=0.0),
            warm_noise_factor=n("warm_noise_factor", d.warm_noise_factor, min=1.0),
            warm_drift_um=n("warm_drift_um", d.warm_drift_um),
            outlier_rate=n("outlier_rate", d.outlier_rate, min=0.0, max=1.0),
            outlier_mm=n("outlier_mm", d.outlier_mm, min=0.0),
            prediction_grace_s=n("prediction_grace_s", d.prediction_grace_s, min=0.0),
            relock_s=n("relock_s", d.relock_s, min=0.0),
            auto_relock=tr.boolean("auto_relock", d.auto_relock),
            start_locked=tr.boolean("start_locked", d.start_locked),
            min_range_m=n("min_range_m", d.min_range_m, min=0.0),
            max_range_m=n("max_range_m", d.max_range_m, min=0.0, min_open=True),
        )
        tr.done()
        if spec.min_range_m >= spec.max_range_m:
            raise tr.error("min_range_m", f"must be below max_range_m ({spec.max_range_m:g} m), "
                           f"got {spec.min_range_m:g}")
        return spec

    @staticmethod
    def _read_obstacle(o: Reader) -> _Obstacle:
        kind = o.choice("kind", "", ["sphere", "box", "window"])
        if not kind:
            raise o.error("kind", "missing: expected 'sphere', 'box' or 'window'")
        name = o.string("name", "")
        start = o.number("start_s", 0.0, min=0.0)
        end = o.number("end_s", math.inf if kind != "window" else None, min=0.0)
        if end <= start:
            raise o.error("end_s", f"must be after start_s ({start:g} s), got {end:g}")
        if kind == "sphere":
            c = o.vector("center_mm", 3, None)
            if c is None:
                raise o.error("center_mm", "missing (3 numbers, mm, tracker frame)")
            rad = o.number("radius_mm", None, min=0.0, min_open=True)
            o.done()
            return _Obstacle("sphere", a=c, radius_mm=rad, start_s=start, end_s=end, name=name)
        if kind == "box":
            lo = o.vector("min_mm", 3, None)
            hi = o.vector("max_mm", 3, None)
            if lo is None or hi is None:
                raise o.error("min_mm" if lo is None else "max_mm", "missing (3 numbers, mm, tracker frame)")
            if np.any(hi <= lo):
                raise o.error("max_mm", f"must exceed min_mm {lo.tolist()} on every axis, got {hi.tolist()}")
            o.done()
            return _Obstacle("box", a=lo, b=hi, start_s=start, end_s=end, name=name)
        o.done()
        return _Obstacle("window", start_s=start, end_s=end, name=name)

    def _read_fault(self, f: Reader) -> None:
        target = f.choice("target", "", list(FaultInjector.TARGETS))
        if not target:
            raise f.error("target", "missing: expected 'tracker' or 'robot'")
        kind = f.string("kind", "")
        if not kind:
            raise f.error("kind", "missing (e.g. 'beam_break', 'no_target', 'asleep', 'garble', 'drop')")
        count = f.integer("count", 1, min=1)
        at = f.number("at_s", 0.0, min=0.0)
        dur = f.number("duration_s", 0.0, min=0.0)
        params = f.raw("params", {})
        if not isinstance(params, dict):
            raise f.error("params", f"expected a table of fault parameters, got {params!r}")
        f.done()
        self.faults.inject(target, kind, count=count, at_s=at, duration_s=dur if dur > 0 else None,
                           **params)
