"""RSI trajectories: ruckig (what the driver uses) against the hand-written double-S profile and
cubic stop ramp robcal had before (kept below as the reference, verbatim but renamed).

    .venv/bin/python bench/rsi_trajectory.py [--json]

Printed: rest-to-rest duration and the largest difference between the two profiles' samples,
time to plan (and sample) a move, and a stop requested while accelerating: its length, the
acceleration step in its first cycle and the largest jerk (from the sampled positions at the
4 ms cycle). The decision and these figures are in docs/kuka-rsi.md.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

DT = 0.004


# ---- the reference: robcal's hand-written profile before ruckig -------------------------------
@dataclass(frozen=True)
class SCurve:
    """Rest-to-rest double-S profile over ``distance`` with limits ``v``, ``a``, ``j``.

    ``tj``: duration of each jerk phase, ``ta``: acceleration phase (including its two jerk
    phases), ``tv``: constant-velocity phase. Total duration ``2·ta + tv``.
    """

    distance: float
    v: float
    a: float
    j: float
    tj: float
    ta: float
    tv: float

    @property
    def duration(self) -> float:
        return 2.0 * self.ta + self.tv

    @staticmethod
    def plan(distance: float, v_max: float, a_max: float, j_max: float) -> SCurve:
        if distance < 0 or not all(x > 0 and math.isfinite(x) for x in (v_max, a_max, j_max)):
            raise ValueError(f"bad profile: distance {distance}, v {v_max}, a {a_max}, j {j_max}")
        if distance == 0:
            return SCurve(0.0, v_max, a_max, j_max, 0.0, 0.0, 0.0)
        # Acceleration phase reaching v_max.
        if v_max * j_max >= a_max * a_max:
            tj = a_max / j_max
            ta = tj + v_max / a_max
        else:
            tj = math.sqrt(v_max / j_max)
            ta = 2.0 * tj
        tv = distance / v_max - ta
        if tv >= 0:
            return SCurve(distance, v_max, a_max, j_max, tj, ta, tv)
        # No cruise: v_max is not reached.
        tj = a_max / j_max
        delta = a_max**4 / j_max**2 + 4.0 * a_max * distance
        ta = (a_max * a_max / j_max + math.sqrt(delta)) / (2.0 * a_max)
        if ta < 2.0 * tj:  # a_max not reached either: pure jerk phases
            tj = (distance / (2.0 * j_max)) ** (1.0 / 3.0)
            ta = 2.0 * tj
        return SCurve(distance, v_max, a_max, j_max, tj, ta, 0.0)

    def _accel_half(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Position, velocity, acceleration of the acceleration phase at 0 <= t <= ta."""
        j, tj, ta = self.j, self.tj, self.ta
        alim = j * tj
        p = np.empty_like(t)
        v = np.empty_like(t)
        acc = np.empty_like(t)
        m1 = t < tj
        m3 = t >= ta - tj
        m2 = ~m1 & ~m3
        t1 = t[m1]
        p[m1], v[m1], acc[m1] = j * t1**3 / 6.0, j * t1**2 / 2.0, j * t1
        t2 = t[m2]
        p[m2] = alim / 6.0 * (3.0 * t2**2 - 3.0 * tj * t2 + tj * tj)
        v[m2] = alim * (t2 - tj / 2.0)
        acc[m2] = alim
        vlim = alim * (ta - tj)
        t3 = ta - t[m3]
        p[m3] = vlim * ta / 2.0 - vlim * t3 + j * t3**3 / 6.0
        v[m3] = vlim - j * t3**2 / 2.0
        acc[m3] = j * t3
        return p, v, acc

    def sample(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """``(s, ds/dt, d²s/dt²)`` at times ``t`` (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        if self.distance == 0:
            z = np.zeros_like(t)
            return z, z, z
        ta, tv = self.ta, self.tv
        vlim = self.j * self.tj * (ta - self.tj)
        s = np.empty_like(t)
        v = np.empty_like(t)
        acc = np.empty_like(t)
        ma = t < ta
        md = t > ta + tv
        mc = ~ma & ~md
        s[ma], v[ma], acc[ma] = self._accel_half(t[ma])
        pa = vlim * ta / 2.0
        s[mc] = pa + vlim * (t[mc] - ta)
        v[mc] = vlim
        acc[mc] = 0.0
        pd, vd, ad = self._accel_half(self.duration - t[md])
        s[md] = self.distance - pd
        v[md] = vd
        acc[md] = -ad
        return s, v, acc


def _ref_sample_times(duration_s: float, dt_s: float) -> NDArray[np.float64]:
    """Cycle times ``dt, 2·dt, ...`` up to and including the first one at or after the end."""
    n = max(1, math.ceil(duration_s / dt_s - 1e-9))
    return np.arange(1, n + 1, dtype=np.float64) * dt_s


def ref_unit_profile(lengths: NDArray[np.float64], v: NDArray[np.float64], a: NDArray[np.float64],
                 j: NDArray[np.float64]) -> SCurve:
    """The profile of ``s`` in [0, 1] for path components of the given lengths and limits.

    ``lengths[i]`` is the distance component i covers for s: 0 → 1 (mm, rad...), and v/a/j its
    limits in the same unit per second; components with zero length impose nothing.
    """
    lengths = np.abs(np.asarray(lengths, dtype=np.float64))
    active = lengths > 1e-12
    if not active.any():
        return SCurve.plan(0.0, 1.0, 1.0, 1.0)
    vs = float(np.min(np.asarray(v)[active] / lengths[active]))
    as_ = float(np.min(np.asarray(a)[active] / lengths[active]))
    js = float(np.min(np.asarray(j)[active] / lengths[active]))
    return SCurve.plan(1.0, vs, as_, js)


def ref_smooth_stop(c0: NDArray[np.float64], v0: NDArray[np.float64], a_max: NDArray[np.float64],
                dt_s: float) -> NDArray[np.float64]:
    """Samples bringing a point moving at ``v0`` (per second) from ``c0`` to rest.

    Velocity ramps down as ``v0·(1 − 3u² + 2u³)``, ``u = t/T`` (continuous velocity and
    acceleration, peak deceleration ``1.5·|v0|/T``), with ``T`` so that no component exceeds its
    ``a_max``. Returns an (n, k) array; the last row is the rest point.
    """
    c0 = np.asarray(c0, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    t_need = float(np.max(1.5 * np.abs(v0) / np.asarray(a_max, dtype=np.float64)))
    if t_need < dt_s:
        return c0[None, :] + v0[None, :] * dt_s * 0.5
    t = _ref_sample_times(t_need, dt_s)
    u = np.clip(t / t_need, 0.0, 1.0)
    w = t_need * (u - u**3 + 0.5 * u**4)
    return c0[None, :] + w[:, None] * v0[None, :]


# ---- the measurement -----------------------------------------------------------------------------
def _per_call_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def _stop_figures(rows: NDArray[np.float64], v0: float, a0: float) -> dict[str, float]:
    pre = np.array([-2 * v0 * DT + 2 * a0 * DT * DT, -v0 * DT + 0.5 * a0 * DT * DT, 0.0])
    x = np.concatenate([pre, rows])
    acc = np.diff(x, 2) / DT**2
    jerk = np.diff(acc) / DT
    return {"stop_ms": round(len(rows) * DT * 1000.0, 1), "stop_mm": round(float(rows[-1]), 3),
            "first_accel_step_mm_s2": round(float(acc[1] - acc[0]), 1),
            "max_abs_accel_mm_s2": round(float(np.abs(acc).max()), 1),
            "max_abs_jerk_mm_s3": round(float(np.abs(jerk).max()), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from robcal.drivers.kuka_rsi import trajectory as rk

    # 300 mm and 0.3 rad at 400 mm/s, 4000 mm/s², 40 000 mm/s³ (the dry-run's linear limits)
    lengths = np.array([300.0, 0.3])
    v, a, j = np.array([400.0, 1.0]), np.array([4000.0, 2.6]), np.array([40000.0, 26.0])
    ref, new = ref_unit_profile(lengths, v, a, j), rk.unit_profile(lengths, v, a, j)
    t = rk.sample_times(new.duration, DT)
    diff_mm = float(np.max(np.abs(ref.sample(t)[0] - new.sample(t)[0]))) * 300.0
    out: dict[str, object] = {
        "duration_s": {"hand_written": ref.duration, "ruckig": new.duration},
        "max_sample_difference_mm": diff_mm,
        "plan_us": {"hand_written": _per_call_us(lambda: ref_unit_profile(lengths, v, a, j), 200),
                    "ruckig": _per_call_us(lambda: rk.unit_profile(lengths, v, a, j), 200)},
        "plan_and_sample_us": {
            "hand_written": _per_call_us(lambda: ref_unit_profile(lengths, v, a, j).sample(t), 50),
            "ruckig": _per_call_us(lambda: rk.unit_profile(lengths, v, a, j).sample(t), 50)},
    }
    v0, a0 = 200.0, 3000.0  # stop requested while accelerating
    ref_rows = ref_smooth_stop(np.zeros(1), np.array([v0]), np.array([4000.0]), DT)[:, 0]
    stopper = rk.Stopper(np.array([4000.0]), np.array([40000.0]))
    new_rows = stopper.rows(np.zeros(1), np.array([v0]), np.array([a0]), DT)[:, 0]
    out["stop_while_accelerating"] = {"hand_written": _stop_figures(ref_rows, v0, a0),
                                      "ruckig": _stop_figures(new_rows, v0, a0)}
    out["stop_plan_us_ruckig"] = _per_call_us(
        lambda: stopper.rows(np.zeros(1), np.array([v0]), np.array([a0]), DT), 100)
    if args.json:
        print(json.dumps(out))
    else:
        for k, val in out.items():
            print(f"{k}: {val}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
