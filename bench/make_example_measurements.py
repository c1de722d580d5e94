#!/usr/bin/env python3
"""Write configs/examples/example_measurements.csv from a seeded synthetic cell (reproducible).

The cell: a robot whose base sits 150° about z from the tracker axes, about 2.7 m away (close to
the paper's set-up); a reflector 60-110 mm off the flange; a tracker with range σ 5 µm and angle
σ 5 µrad, plus 15 µm isotropic robot repeatability. One sample point carries a 0.8 mm gross error
(a reflector not seated) to show the gross-error test. Flange poses are generated directly in
the base frame (no kinematics needed). Run:  python bench/make_example_measurements.py [OUT.csv]

Solve it with the matching noise model:
    robcal solve --measurements configs/examples/example_measurements.csv \
        --range-sigma-mm 0.005 --angle-sigma-urad 5 --sigma-mm 0.015 --tolerance-mm 0.1
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

SEED = 20180808
TRUE_ROTVEC = np.radians(150.0) * np.array([0.003, -0.002, 1.0]) / np.linalg.norm([0.003, -0.002, 1.0])
TRUE_T_MM = np.array([2067.8, -1609.1, 763.5])  # base origin in the tracker frame
TRUE_TCP_MM = np.array([-12.46, -60.71, 72.97])  # reflector in the flange frame
RANGE_SIGMA_MM = 0.005
ANGLE_SIGMA_RAD = 5e-6
ROBOT_SIGMA_MM = 0.015


def flange_poses(rng: np.random.Generator) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(phase, rotation base_from_flange, flange origin mm in base)."""
    home_r = Rotation.from_euler("ZYX", [0.0, 90.0, 0.0], degrees=True)  # tool pointing down-ish
    home_p = np.array([1500.0, -900.0, 700.0])
    out: list[tuple[str, np.ndarray, np.ndarray]] = []
    out.append(("home", home_r.as_matrix(), home_p))
    for j, ph in enumerate("xyz"):
        d = np.zeros(3)
        d[j] = 200.0
        out.append((ph, home_r.as_matrix(), home_p + d))
        out.append(("home", home_r.as_matrix(), home_p))
    # five pairs: mainly a joint-1 rotation (about base z) plus a joint-6 turn
    for k in range(5):
        centre = home_p + rng.uniform([-300, -300, -200], [300, 300, 200])
        for sgn in (-1.0, 1.0):
            rz = Rotation.from_rotvec([0.0, 0.0, sgn * np.radians(25.0)])
            r6 = Rotation.from_rotvec(home_r.apply([1.0, 0.0, 0.0]) * sgn * np.radians(40.0 + 10 * k))
            tilt = Rotation.from_rotvec(rng.normal(0, np.radians(12.0), 3))
            r = rz * tilt * r6 * home_r
            out.append(("tcp", r.as_matrix(), rz.apply(centre)))
    for _ in range(8):
        r = Rotation.from_rotvec(rng.normal(0, np.radians(8.0), 3)) * home_r
        out.append(("sample", r.as_matrix(), home_p + rng.uniform([-400, -400, -300], [400, 400, 300])))
    for _ in range(10):
        r = Rotation.from_rotvec(rng.normal(0, np.radians(15.0), 3)) * home_r
        out.append(("verify", r.as_matrix(), home_p + rng.uniform([-500, -500, -350], [500, 500, 350])))
    return out


def tracker_noise(rng: np.random.Generator, p: np.ndarray) -> np.ndarray:
    """Spherical tracker noise at p (tracker frame): range, horizontal and vertical angle."""
    r = np.linalg.norm(p)
    hz = np.arctan2(p[1], p[0]) + rng.normal(0, ANGLE_SIGMA_RAD)
    v = np.arccos(p[2] / r) + rng.normal(0, ANGLE_SIGMA_RAD)
    r = r + rng.normal(0, RANGE_SIGMA_MM)
    return np.array([r * np.sin(v) * np.cos(hz), r * np.sin(v) * np.sin(hz), r * np.cos(v)])


def main(out_path: str) -> None:
    rng = np.random.default_rng(SEED)
    rot = Rotation.from_rotvec(TRUE_ROTVEC).as_matrix()
    rows = []
    gross_done = False
    for phase, r_e, p_e in flange_poses(rng):
        b = r_e @ TRUE_TCP_MM + p_e + rng.normal(0, ROBOT_SIGMA_MM, 3)  # where the reflector truly is
        y = tracker_noise(rng, rot @ b + TRUE_T_MM)
        if phase == "sample" and not gross_done:
            y = y + np.array([0.5, -0.4, 0.5])  # reflector not seated: 0.8 mm gross error
            gross_done = True
        q = Rotation.from_matrix(r_e).as_quat()  # x, y, z, w
        q = np.array([q[3], q[0], q[1], q[2]])
        if q[0] < 0:
            q = -q
        rows.append((phase, *p_e, *q, *y))
    rv = " ".join(f"{v:.9f}" for v in TRUE_ROTVEC)
    tt = " ".join(f"{v:.3f}" for v in TRUE_T_MM)
    tcp = " ".join(f"{v:.3f}" for v in TRUE_TCP_MM)
    lines = [
        f"# Synthetic run from bench/make_example_measurements.py (seed {SEED}); regenerate with it.",
        "# robot_*: flange pose base_from_flange as the controller reports it (mm, unit quaternion w,x,y,z);",
        "# tracker_*: reflector centre in the tracker frame (mm).",
        f"# Truth: tracker_from_base rotation vector ({rv}) rad,",
        f"# translation ({tt}) mm; TCP ({tcp}) mm; the first sample point has a 0.8 mm gross error.",
        "phase,robot_x,robot_y,robot_z,robot_qw,robot_qx,robot_qy,robot_qz,tracker_x,tracker_y,tracker_z",
    ]
    for row in rows:
        lines.append(
            row[0]
            + ","
            + ",".join(f"{v:.4f}" for v in row[1:4])
            + ","
            + ",".join(f"{v:.10f}" for v in row[4:8])
            + ","
            + ",".join(f"{v:.4f}" for v in row[8:11])
        )
    Path(out_path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {len(rows)} measurements to {out_path}")


if __name__ == "__main__":
    here = Path(__file__).resolve().parent.parent
    main(
        sys.argv[1] if len(sys.argv) > 1 else str(here / "configs" / "examples" / "example_measurements.csv")
    )
