"""The simulated laser tracker: polar noise from a data-sheet spec, held per-instance
systematics, weather error, warm-up, lock states, occlusion and outliers (:class:`SimTracker`).

Units mm, rad, simulated seconds; polar values in Leica's convention (:mod:`robcal.geometry.polar`).
The tracker belongs to a :class:`~robcal.mocks.cell.world.Cell` and shares its lock, clock and faults;
it sees the cell through :class:`CellView` (the cell's public methods) and imports nothing of it.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from robcal.geometry import FloatArray, polar_to_xyz, xyz_to_polar
from robcal.mocks.cell.clock import SimClock
from robcal.mocks.cell.faults import FaultInjector
from robcal.mocks.cell.occlusion import Obstacle, segment_segment_distance
from robcal.mocks.cell.sim_robot import SimRobot
from robcal.mocks.cell.weather import Weather, refractivity_ppm

log = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi

#: ADM/additive constant of each reflector type (mm): the tracker reports the reflector centre
#: when the configured reflector is the one in the beam; otherwise the distance is off by
#: (true constant − configured constant). From Leica's LMF simulator reflector list.
REFLECTOR_CONSTANTS_MM: dict[str, float] = {
    "RRR1.5": 0.0, "RRR0.875": 0.0, "RRR0.5": 0.0, "BRR1.5": 0.0, "BRR0.5": 0.0,
    "TBR0.5": 5.3, "RFI0.5": 5.3, "CatEye75": 59.114, "SuperCatEye1.5": 26.1,
}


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
class TrackerSpec:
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


class CellView(Protocol):
    """What the tracker sees of the cell that holds it: only the cell's public members
    (:class:`robcal.mocks.cell.world.Cell` is one), so this module imports nothing of the world."""

    @property
    def clock(self) -> SimClock: ...
    @property
    def faults(self) -> FaultInjector: ...
    @property
    def truth(self) -> Any: ...  # its CellTruth
    @property
    def robot(self) -> SimRobot: ...

    def reflector_pose(self) -> tuple[FloatArray, FloatArray | None]: ...
    def reflector_true_tracker_mm(self) -> FloatArray: ...
    def facing_angle_rad(self, p_tracker_mm: FloatArray, r_tf: FloatArray) -> float: ...


class SimTracker:
    """The laser tracker: polar noise, held systematics, weather, warm-up, lock states, faults."""

    def __init__(self, cell: CellView, spec: TrackerSpec, systematics: TrackerSystematics,
                 obstacles: Sequence[Obstacle], rng: np.random.Generator,
                 lock: threading.RLock) -> None:
        self._cell = cell
        self.spec = spec
        self._sys = systematics
        self._obstacles = list(obstacles)
        self._rng = rng
        self._lock = lock  # the cell's: the tracker and the robot move under one lock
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
        #: readings ("ok") whose interval saw the arm (with the reflector on it) move: a driver
        #: that measured before the arm stood still (logged as a warning each time)
        self.readings_while_moving = 0

    def start(self) -> None:
        """Initial lock (called once the cell is fully built)."""
        with self._lock:
            now = self._cell.clock.now()
            vis, _ = self._visible(now)
            if self.spec.start_locked and vis:
                self._state = "locked"
                self._point_at(self._cell.reflector_true_tracker_mm())
            self._started = True

    def time_dependent_terms(self) -> list[str]:
        """The parts of the reading model that depend on the cell clock's time of a reading
        (which follows the wall clock): with any of them, two runs of one seed measure
        different values (docs/cell.md, "Reproducibility"). Empty: a reading is a function of the
        true point and the noise draw alone."""
        s = self.spec
        out = []
        if s.settle_tau_s > 0 and s.warm_noise_factor != 1.0:
            out.append(f"noise × {s.warm_noise_factor:g} settling with {s.settle_tau_s:g} s after warm-up")
        if s.settle_tau_s > 0 and s.warm_drift_um != 0.0:
            out.append(f"a {s.warm_drift_um:g} µm distance drift settling with {s.settle_tau_s:g} s")
        if s.temp_drift_c_per_h != 0.0:
            out.append(f"the air temperature drifting {s.temp_drift_c_per_h:g} °C/h")
        if any(ob.start_s > 0 or math.isfinite(ob.end_s) for ob in self._obstacles):
            out.append("occlusions in time windows")
        return out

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
        p, r_tf = cell.reflector_pose() if pose is None else pose
        d = float(np.linalg.norm(p))
        if not self.spec.min_range_m * 1000.0 <= d <= self.spec.max_range_m * 1000.0:
            return False, (f"reflector at {d / 1000.0:.3f} m, outside the range "
                           f"[{self.spec.min_range_m:g}, {self.spec.max_range_m:g}] m")
        for i, ob in enumerate(self._obstacles):
            if ob.kind != "window" and ob.start_s <= now and ob.end_s > t0 and ob.blocks(p):
                return False, f"beam blocked by obstacle {ob.name or i + 1} ({ob.kind})"
        if r_tf is not None:  # on the robot (a reflector on a stand faces the tracker)
            off = cell.facing_angle_rad(p, r_tf)
            half = cell.truth.acceptance_half_angle_rad
            if off > half:
                return False, (f"reflector faces away: {math.degrees(off):.1f}° off the beam, "
                               f"acceptance ±{math.degrees(half):.0f}°")
        rad = cell.robot.link_radius_mm
        if rad > 0:
            t_fb = cell.truth.tracker_from_base
            for i, (a, b) in enumerate(cell.robot.link_segments_base_mm()):
                if segment_segment_distance(np.zeros(3), p, t_fb.apply(a), t_fb.apply(b)) < rad:
                    return False, f"beam blocked by the robot arm (link {i + 1})"
        return True, ""

    def _update(self, now: float, t0: float | None = None,
                hard_reason: str | None = None) -> tuple[bool, str, FloatArray]:
        """Advance the lock state machine to ``now``; returns (visible, reason, true reflector)."""
        pose = self._cell.reflector_pose()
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
            pose = self._cell.reflector_pose()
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
            if status == "ok" and self._cell.robot.last_moved_s > t0 and self._on_robot():
                self.readings_while_moving += 1
                log.warning("mock tracker: a reading over t = %.3f..%.3f s while the arm moved (last at "
                            "%.3f s): the reflector was not at rest", t0, now, self._cell.robot.last_moved_s)
            if status == "ok":
                faults.reading_given()
            return self._reading(now, float(duration_s), status, msg, z, u, p)

    def _on_robot(self) -> bool:
        return self._cell.reflector_pose()[1] is not None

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


__all__ = ["REFLECTOR_CONSTANTS_MM", "SimReading", "SimTracker", "TrackerSpec", "TrackerSystematics"]
