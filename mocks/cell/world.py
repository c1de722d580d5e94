"""The simulated cell: one seeded world every mock device draws from.

A :class:`Cell` holds a robot (nominal kinematics the controller believes in, a "true" arm the
tracker sees, repeatability noise), the true ``tracker_from_base`` and TCP, a reflector, obstacles
and occlusion windows, a laser tracker model (polar noise from a data-sheet spec, held per-instance
systematics, weather error, warm-up, lock states, outliers), a :class:`FaultInjector` and a scaled
:class:`~robcal.mocks.cell.clock.SimClock`. Mocks (GeoCOM/T2SA servers, the RSI controller, ...) run in
their own threads and share one cell; every public method here is thread-safe.

Units: mm, rad, simulated seconds. Poses are ``a_from_b`` (``p_a = R p_b + t``). The tracker frame
is the instrument frame: origin at the tracker head, right-handed, z up (station at 0, no
orientation). Polar values follow GeoCOM: Hz clockwise from the instrument's zero direction, V the
zenith angle, slope distance d, and ``x = d·sinV·sinHz, y = d·sinV·cosHz, z = d·cosV``
(:mod:`robcal.geometry.polar`; ``polar_to_xyz`` and ``xyz_to_polar`` are re-exported here).
Ground truth is read from :attr:`Cell.truth`, never through a device protocol. The model and
the TOML ``[mock]`` table are described in docs/cell.md.

The parts live in their own modules and are re-exported here (``from robcal.mocks.cell.world import
Cell, SimReading, ...`` is the stable API of docs/architecture.md): :mod:`~robcal.mocks.cell.weather`,
:mod:`~robcal.mocks.cell.faults`, :mod:`~robcal.mocks.cell.sim_robot`, :mod:`~robcal.mocks.cell.occlusion`,
:mod:`~robcal.mocks.cell.sim_tracker`, and the ``[mock]`` sub-table readers in
:mod:`~robcal.mocks.cell.config`. This module builds the world from them, in a fixed order of
seeded draws.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal import kinematics as _kin
from robcal.errors import ConfigError
from robcal.geometry import (
    FloatArray,
    Pose,
    kuka_abc_deg_to_matrix,
    polar_to_xyz,
    xyz_to_polar,
)
from robcal.kinematics import Kinematics
from robcal.mocks.cell.clock import SimClock
from robcal.mocks.cell.config import inject_fault, read_obstacle, read_pose, read_tracker_spec
from robcal.mocks.cell.faults import Fault, FaultInjector
from robcal.mocks.cell.kinematics import perturbed
from robcal.mocks.cell.monuments import read_monuments
from robcal.mocks.cell.sim_robot import SimRobot
from robcal.mocks.cell.sim_tracker import (
    REFLECTOR_CONSTANTS_MM,
    SimReading,
    SimTracker,
    TrackerSystematics,
)
from robcal.mocks.cell.weather import Weather, refractivity_ppm
from robcal.tomlcheck import Reader, read_toml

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
    "piper": dict(home_deg=[0.0, 60.0, -60.0, 0.0, 30.0, 0.0],
                  t_mm=[1600.0, 500.0, -300.0], abc_deg=[-160.0, 0.05, -0.03],
                  tcp_mm=[5.0, -3.0, 40.0], facing=[0.0, 0.0, 1.0]),
    "ur5e": dict(home_deg=[0.0, -90.0, 90.0, -90.0, -90.0, 0.0],
                 t_mm=[2200.0, -600.0, -1000.0], abc_deg=[-15.0, 0.04, 0.02],
                 tcp_mm=[6.0, 10.0, 70.0], facing=[0.0, -1.0, 0.0]),
}


def cell_streams(seed: int) -> list[np.random.SeedSequence]:
    """The independent streams a cell of seed ``seed`` draws from, in this order: the true arm,
    the random default geometry, the tracker's systematics, the tracker's noise, the robot's
    repeatability, ``cell.rng`` (the mocks' jitter). ``seed_arm``, ``seed_tracker`` and
    ``seed_noise`` take their part's streams from their own seed's list."""
    return list(np.random.SeedSequence(seed).spawn(6))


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
        # the parts of the cell apart: the same arm measured again with fresh noise, another
        # tracker on the same arm... Each part given its own seed draws what `seed` = that value
        # would give it, so leaving a key out (or giving it the value of `seed`) changes nothing
        #: the seed of each part of the cell (docs/cell.md, "Reproducibility")
        self.seeds = {"arm": r.integer("seed_arm", self.seed, min=0),
                      "tracker": r.integer("seed_tracker", self.seed, min=0),
                      "noise": r.integer("seed_noise", self.seed, min=0)}
        time_scale = r.number("time_scale", 1.0, min=0.0, min_open=True)
        self.clock = SimClock(time_scale)
        geo_ss = cell_streams(self.seed)[1]  # the layout's random defaults stay with `seed`
        arm_ss = cell_streams(self.seeds["arm"])[0]
        sys_ss = cell_streams(self.seeds["tracker"])[2]
        noise_ss, rep_ss, mock_ss = cell_streams(self.seeds["noise"])[3:]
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
        t_fb = read_pose(rt, "tracker_from_base",
                               Pose(kuka_abc_deg_to_matrix(yaw, g_tilt[0], g_tilt[1]), t_rand))
        accept = rt.number("acceptance_half_angle_deg", 30.0, min=0.0, max=90.0, min_open=True)
        reflector = rt.choice("reflector", "RRR1.5", list(REFLECTOR_CONSTANTS_MM))
        static = rt.vector("static_reflector_mm", 3, None)
        rt.done()
        # monuments: the nests in a cell frame, and the tracker perhaps set up anew (mocks/cell/monuments.py)
        self.monuments, t_fb = read_monuments(r.sub("monuments"), t_fb, self.seed)
        self._static_is_nest = False

        # ---- tracker ----------------------------------------------------------------------
        spec = read_tracker_spec(r.sub("tracker"), reflector, where, file)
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
        obstacles = [read_obstacle(o) for o in r.subs("occlusions")]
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
                              self._lock, clock=self.clock)
        self.tracker = SimTracker(self, spec, systematics, obstacles, np.random.default_rng(noise_ss),
                                  self._lock)
        if static is not None:
            self._static_reflector = static
        for fr in fault_specs:
            inject_fault(fr, self.faults)
        self.tracker.start()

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
        doc, _ = read_toml(p, "the cell file")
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
        return self.reflector_pose()[0]

    def reflector_pose(self) -> tuple[FloatArray, FloatArray | None]:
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

    def aim_head(self, direction: ArrayLike) -> None:
        """A mock tracker turned its head to ``direction`` (tracker frame): with monuments, a nest
        within the capture angle is the reflector it now sees (on its stand, facing the tracker);
        turning away from the nests gives the robot's reflector back."""
        with self._lock:
            d = np.asarray(direction, dtype=float)
            nest = None if self.monuments is None else self.monuments.nest_near(d)
            if nest is not None:
                self._static_reflector, self._static_is_nest = nest, True
            elif self._static_is_nest:
                self._static_reflector, self._static_is_nest = None, False

    def bump_monument(self, name: str, offset_mm: ArrayLike) -> None:
        """Inject a fault: knock the nest ``name`` by ``offset_mm`` (cell frame)."""
        if self.monuments is None:
            raise ValueError("this cell has no [mock.monuments]")
        with self._lock:
            self.monuments.bump(name, np.asarray(offset_mm, dtype=float))

    def facing_angle_rad(self, p_tracker_mm: FloatArray, r_tf: FloatArray) -> float:
        """Angle between the reflector's axis and the direction back to the tracker (rad)."""
        axis = r_tf @ self.truth.reflector_facing_flange
        back = -p_tracker_mm / max(float(np.linalg.norm(p_tracker_mm)), 1e-12)
        return math.acos(max(-1.0, min(1.0, float(axis @ back))))

    def true_tcp_tracker_mm(self, joints_rad: ArrayLike) -> FloatArray:
        """Truth-side helper: where the reflector would be at ``joints_rad`` (no repeatability)."""
        f = self.robot.true.fk(joints_rad)
        return self.truth.tracker_from_base.apply(f.apply(self.truth.tcp_mm))

    def __repr__(self) -> str:
        parts = "".join(f", seed_{k}={v}" for k, v in self.seeds.items() if v != self.seed)
        return (f"Cell(seed={self.seed}{parts}, robot={self.robot.nominal.name!r}, "
                f"time_scale={self.clock.time_scale:g})")
