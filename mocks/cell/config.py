"""The cell's TOML ``[mock]`` sub-tables, read through the strict reader (:mod:`robcal.tomlcheck`):
poses, the tracker spec, occlusions and faults. Every error names the file, the table and the
key. The tables are described in docs/cell.md; :class:`robcal.mocks.cell.world.Cell` calls these in a
fixed order (the seeded draws do not depend on which keys are given).
"""

from __future__ import annotations

import math

import numpy as np

from robcal.errors import SolverError
from robcal.geometry import Pose, kuka_abc_deg_to_matrix, quat_wxyz_to_matrix, rotvec_to_matrix
from robcal.mocks.cell.faults import FaultInjector
from robcal.mocks.cell.occlusion import Obstacle
from robcal.mocks.cell.sim_tracker import REFLECTOR_CONSTANTS_MM, TrackerSpec
from robcal.tomlcheck import Reader


def read_pose(rt: Reader, key: str, default: Pose) -> Pose:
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

def read_tracker_spec(tr: Reader | None, reflector: str, where: str, file: str | None) -> TrackerSpec:
    if tr is None:
        tr = Reader({}, f"[{where.strip('[]')}.tracker]", file)
    d = TrackerSpec()
    n = tr.number
    spec = TrackerSpec(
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

def read_obstacle(o: Reader) -> Obstacle:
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
        return Obstacle("sphere", a=c, radius_mm=rad, start_s=start, end_s=end, name=name)
    if kind == "box":
        lo = o.vector("min_mm", 3, None)
        hi = o.vector("max_mm", 3, None)
        if lo is None or hi is None:
            raise o.error("min_mm" if lo is None else "max_mm", "missing (3 numbers, mm, tracker frame)")
        if np.any(hi <= lo):
            raise o.error("max_mm", f"must exceed min_mm {lo.tolist()} on every axis, got {hi.tolist()}")
        o.done()
        return Obstacle("box", a=lo, b=hi, start_s=start, end_s=end, name=name)
    o.done()
    return Obstacle("window", start_s=start, end_s=end, name=name)

def inject_fault(f: Reader, faults: FaultInjector) -> None:
    """One ``[[mock.faults]]`` entry, injected into ``faults``."""
    target = f.choice("target", "", list(FaultInjector.TARGETS))
    if not target:
        raise f.error("target", "missing: expected 'tracker' or 'robot'")
    kind = f.string("kind", "")
    if not kind:
        raise f.error("kind", "missing (e.g. 'beam_break', 'no_target', 'asleep', 'garble', 'drop')")
    count = f.integer("count", 1, min=1)
    at = f.number("at_s", 0.0, min=0.0)
    dur = f.number("duration_s", 0.0, min=0.0)
    after = f.integer("after_readings", 0, min=0)
    if after and dur > 0:
        raise f.error("after_readings", "applies to a counted fault: give count, not duration_s")
    params = f.raw("params", {})
    if not isinstance(params, dict):
        raise f.error("params", f"expected a table of fault parameters, got {params!r}")
    f.done()
    faults.inject(target, kind, count=count, at_s=at, duration_s=dur if dur > 0 else None,
                  after_readings=after, **params)


__all__ = ["inject_fault", "read_obstacle", "read_pose", "read_tracker_spec"]
