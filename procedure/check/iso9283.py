"""ISO 9283 pose accuracy (AP) and pose repeatability (RP), position part, from a check's
``iso`` measurements (plans.iso9283_plan: the cube's poses P1…P5, ``cycles`` times).

Per pose j, over its n cycles, with the measured reflector positions x_i (tracker frame) and the
commanded position x_c (the commanded flange pose through the stored calibration and TCP):

- AP_j = |x̄ − x_c| (ISO 9283 §7.2.1, position part), with its components;
- RP_j = l̄ + 3 S_l, l_i = |x_i − x̄|, S_l = √(Σ (l_i − l̄)² / (n − 1)) (§7.2.2).

The tracker's own contribution: its noise alone (``[solver.noise]`` without the robot's
repeatability) makes a perfectly repeatable arm show RP_tracker ≈ 3.62 σ (σ per axis; the
mean plus 3 standard deviations of σ·χ₃), reported next to each RP. When RP_tracker reaches
half the measured RP the tracker cannot resolve the arm's repeatability, and the check warns.
AP contains the calibration's own error (base and TCP) and the arm's kinematic error at the
pose: it is the accuracy *in the calibrated frame*. Orientation AP/RP need a 6-DoF probe and are
not reported.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from robcal.geometry import Pose
from robcal.procedure.outputs.result import tracker_noise
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import MeasuredPoint

# E[χ₃] + 3·sd(χ₃): the RP of isotropic Gaussian noise of σ = 1 per axis
_CHI3_MEAN = 2.0 * math.sqrt(2.0 / math.pi)
RP_PER_SIGMA = _CHI3_MEAN + 3.0 * math.sqrt(3.0 - _CHI3_MEAN ** 2)
RESOLVE_FRACTION = 0.5


def evaluate_iso9283(cfg: RunConfig, points: list[MeasuredPoint], calibration: dict[str, Any],
                     commanded: list[Pose]) -> dict[str, Any] | None:
    iso = cfg.check.iso9283
    pts = [p for p in points if p.phase == "iso"]
    if iso is None or not pts:
        return None
    tfb = Pose.from_matrix(np.asarray(calibration["tracker_from_base"], dtype=float))
    tcp = np.asarray(calibration["tcp_mm"], dtype=float)
    noise = tracker_noise(cfg)
    poses, warnings = [], []
    for j, cmd in enumerate(commanded, start=1):
        x = np.array([p.tracker_mm for p in pts if p.index == j]).reshape(-1, 3)
        n = len(x)
        if n < 2:
            warnings.append(f"P{j}: {n} measurement(s); AP/RP need at least 2 cycles")
            continue
        xc = tfb.apply(cmd.apply(tcp))
        mean = x.mean(axis=0)
        l_i = np.linalg.norm(x - mean, axis=1)
        s_l = float(np.sqrt(((l_i - l_i.mean()) ** 2).sum() / (n - 1)))
        rp = float(l_i.mean() + 3.0 * s_l)
        entry: dict[str, Any] = {
            "pose": f"P{j}", "n": n, "commanded_tracker_mm": xc.tolist(), "mean_tracker_mm": mean.tolist(),
            "ap_mm": float(np.linalg.norm(mean - xc)), "ap_xyz_mm": (mean - xc).tolist(),
            "rp_mm": rp, "l_mean_mm": float(l_i.mean()), "s_l_mm": s_l,
        }
        if noise is not None:
            sigma = float(np.sqrt(np.trace(noise.covariance(mean)) / 3.0))
            entry["tracker_sigma_mm"] = sigma
            entry["rp_tracker_mm"] = RP_PER_SIGMA * sigma
            if RP_PER_SIGMA * sigma >= RESOLVE_FRACTION * rp:
                warnings.append(f"P{j}: the tracker's own noise gives RP ≈ {RP_PER_SIGMA * sigma:.4f} mm "
                                f"of the measured {rp:.4f} mm: it cannot resolve the arm's repeatability")
        poses.append(entry)
    if not poses:
        return {"cycles": iso.cycles, "poses": [], "warnings": warnings}
    out: dict[str, Any] = {
        "standard": "ISO 9283:1998 §7.2, position part; cube side "
                    f"{iso.cube_side_mm:g} mm, {iso.cycles} cycles",
        "cycles": iso.cycles, "cube_side_mm": iso.cube_side_mm, "poses": poses,
        "ap_mm": max(p["ap_mm"] for p in poses), "rp_mm": max(p["rp_mm"] for p in poses),
        "ap_mean_mm": float(np.mean([p["ap_mm"] for p in poses])),
        "rp_mean_mm": float(np.mean([p["rp_mm"] for p in poses])),
        "rp_tracker_mm": max((p.get("rp_tracker_mm", 0.0) for p in poses), default=None) if noise else None,
        "warnings": warnings,
        "note": "AP in the calibrated frame (includes the calibration's and the arm's kinematic error); "
                "overall AP and RP are the worst pose's",
    }
    return out


def iso_lines(iso: dict[str, Any] | None) -> list[str]:
    if not iso or not iso.get("poses"):
        return [] if not iso else [f"ISO 9283: {w}" for w in iso.get("warnings", [])]
    per = ", ".join(f"{p['pose']} {p['ap_mm']:.3f}/{p['rp_mm']:.3f}" for p in iso["poses"])
    tr = f", tracker alone RP ≈ {iso['rp_tracker_mm']:.4f} mm" if iso.get("rp_tracker_mm") else ""
    lines = [f"ISO 9283 ({iso['cycles']} cycles): AP {iso['ap_mm']:.4f} mm, RP {iso['rp_mm']:.4f} mm "
             f"(worst pose){tr}; AP/RP per pose {per} mm"]
    lines += [f"ISO 9283 warning: {w}" for w in iso.get("warnings", [])]
    return lines
