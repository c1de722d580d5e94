"""Is the identification's uncertainty honest in both frames when the prior is wrong? (issue 24)

Every simulated cell here differs from what the solver is told, on the arm's side and on the
tracker's: the arm's errors 2× or 0.5× ``[solver.robot_errors]`` (joint offsets and links alike
or mixed), or with errors the prior does not list (axis tilts, gear ratios), and the tracker's
noise 2× or 0.5× ``[solver.noise]``, its systematics 3× or the repeatability 2×. The
procedure is the shipped kinematics dry-run's (paper procedure + 30 designed poses; the
verification points are not measured: no fit uses them). The solve, the identification and the
self-check are the production code; the cell is the mocks' model (mocks/cell.py), driven
in-process (no sockets; the dry-run tests cover the devices).

Each frame's 95 % region is tested against its own truth: the model frame against the drawn arm
re-expressed in the identified model (``reexpress``: the redundant errors absorbed into the
frames), the nominal frame against the drawn base and TCP (the nominal first joint's and
flange's). d² is computed here from the truth and the covariance result.json reports, with the
region it reports (9·F(9, ν_eff)). Coverage must be ≥ 93 % in each frame; the negative control,
the same covariances without the self-check's scales (as stated), must fall below it.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from robcal.mocks.serve import build_cell
from robcal.procedure.config import RunConfig, load_config, parse_config
from robcal.procedure.kinematics import kinematics_section
from robcal.procedure.plans import resolve_targets
from robcal.procedure.result import noise_model, solve_points
from robcal.procedure.session import reach_filter
from robcal.procedure.steps import MeasuredPoint
from robcal.solver.identify import reexpress

SHIPPED = Path(__file__).resolve().parents[1] / "configs" / "kr16_geocom_kinematics_dryrun.toml"

_NOISE_2X = {"range_sigma_um": 10.0, "range_sigma_um_per_m": 0.3, "transverse_sigma_um": 15.0,
             "transverse_sigma_um_per_m": 6.0}
_NOISE_HALF = {"range_sigma_um": 2.5, "range_sigma_um_per_m": 0.075, "transverse_sigma_um": 3.75,
               "transverse_sigma_um_per_m": 1.5}
#: (name, cells, [mock.robot] overrides, [mock.tracker] overrides): the solver's prior and noise
#: model are the shipped config's (0.01°, 0.1 mm, no tilts; 6 µm, 5 µrad, repeatability 11 µm)
WORLDS: list[tuple[str, int, dict[str, float], dict[str, float]]] = [
    ("arm 2x, tracker noise 0.5x", 20, {"joint_offset_sigma_deg": 0.02, "link_error_sigma_mm": 0.2},
     _NOISE_HALF),
    ("arm 0.5x, tracker noise 2x", 20, {"joint_offset_sigma_deg": 0.005, "link_error_sigma_mm": 0.05},
     _NOISE_2X),
    ("offsets 2x, links 0.5x, tracker noise 2x", 15,
     {"joint_offset_sigma_deg": 0.02, "link_error_sigma_mm": 0.05}, _NOISE_2X),
    ("offsets 0.5x, links 2x, tracker noise 0.5x", 15,
     {"joint_offset_sigma_deg": 0.005, "link_error_sigma_mm": 0.2}, _NOISE_HALF),
    ("axis tilts 0.01 deg (not in the prior), tracker systematics 3x", 15,
     {"axis_tilt_sigma_deg": 0.01}, {"systematics_scale": 3.0}),
    ("gear ratios 100 ppm (not in the prior), arm 2x, tracker noise 2x", 15,
     {"gear_ratio_sigma_ppm": 100.0, "joint_offset_sigma_deg": 0.02, "link_error_sigma_mm": 0.2}, _NOISE_2X),
    ("arm 1.5x, repeatability 2x, tracker systematics 3x", 15,
     {"joint_offset_sigma_deg": 0.015, "link_error_sigma_mm": 0.15, "repeatability_mm": 0.08},
     {"systematics_scale": 3.0}),
]
#: mock seeds no other test uses: world k uses SEED0 + 1000 k ...
SEED0 = 61000


def _config(robot: dict[str, float], tracker: dict[str, float]) -> RunConfig:
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["solver"]["monte_carlo"] = 0
    raw["procedure"].pop("verify_generate", None)
    raw["mock"]["robot"].update(robot)
    raw["mock"].setdefault("tracker", {}).update(tracker)
    return parse_config(raw, file="kinematics-coverage-world")


def _measure(cfg: RunConfig, targets: dict[str, Any], seed: int) -> tuple[list[MeasuredPoint], Any]:
    mock = copy.deepcopy(cfg.mock)
    mock["seed"] = seed
    cell = build_cell(mock)
    points = []
    for phase in ("axis", "tcp", "sample", "kinematics"):
        for t in targets.get(phase, []):
            q = cell.robot.move_to(t.pose)
            cell.clock.advance(2.0)
            r = cell.tracker.measure(cfg.tracker.measure_duration_s)
            assert r.status == "ok", r.message
            points.append(MeasuredPoint(t.phase, t.index, t.label, 0, cell.robot.flange_nominal(),
                                        np.asarray(q), np.asarray(r.xyz_mm), {}, {}))
    return points, cell.truth


def _d2(section: dict[str, Any], truth_tfb: Any, truth_tcp: Any, cov: Any) -> float:
    """The truth's squared Mahalanobis distance from the identification's base and TCP."""
    m = np.asarray(section["tracker_from_base"]["matrix"])
    e = np.concatenate([
        Rotation.from_matrix(truth_tfb.rotation @ m[:3, :3].T).as_rotvec(),  # R_true = exp(δθ) R̂
        truth_tfb.translation_mm - m[:3, 3], np.asarray(truth_tcp) - np.asarray(section["tcp_mm"])])
    return float(e @ np.linalg.solve(np.asarray(cov), e))


def _cells(world: int) -> list[dict[str, Any]]:
    _name, n, robot, tracker = WORLDS[world]
    cfg = _config(robot, tracker)
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg))  # the same poses in every cell
    out = []
    for s in range(n):
        points, truth = _measure(cfg, targets, SEED0 + 1000 * world + s)
        cal = solve_points(cfg, points)
        sec = kinematics_section(cfg, points, cal, noise_model(cfg), design=False)
        red = [nm for nm, why in sec["fixed"].items() if why == "redundant"]
        tr = reexpress(truth.robot_nominal, truth.robot_true, truth.tracker_from_base, truth.tcp_mm, red,
                       samples=100)
        row = {"claimed": (sec["uncertainty"]["coverage_claimed"],
                           sec["uncertainty_nominal_frame"]["coverage_claimed"])}
        for frame, t_fb, tcp, key, ukey in (
                ("model", tr.tracker_from_base, tr.tcp_mm, "covariance_base_tcp", "uncertainty"),
                ("nominal", truth.tracker_from_base, truth.tcp_mm, "covariance_base_tcp_nominal_frame",
                 "uncertainty_nominal_frame")):
            d2 = _d2(sec, t_fb, tcp, sec[key])
            row[frame] = d2 <= sec[ukey]["region_d2_95"]
            # the negative control: the same covariance without the self-check, its χ²₉ region
            row[frame + "_stated"] = _d2(sec, t_fb, tcp, sec[key + "_as_stated"]) <= stats.chi2.ppf(0.95, 9)
        out.append(row)
    return out


def _interval(k: int, n: int) -> str:
    lo = stats.beta.ppf(0.025, k, n - k + 1) if k else 0.0
    hi = stats.beta.ppf(0.975, k + 1, n - k) if k < n else 1.0
    return f"{k}/{n} = {100 * k / n:.1f} % (95 % Clopper-Pearson {100 * lo:.1f}-{100 * hi:.1f} %)"


@pytest.fixture(scope="module")
def worlds() -> list[list[dict[str, Any]]]:
    out = []
    for k, (name, n, _robot, _tracker) in enumerate(WORLDS):
        cells = _cells(k)
        out.append(cells)
        print(f"{name}: model frame {sum(c['model'] for c in cells)}/{n}, nominal frame "
              f"{sum(c['nominal'] for c in cells)}/{n}; as stated "
              f"{sum(c['model_stated'] for c in cells)}/{n}, "
              f"{sum(c['nominal_stated'] for c in cells)}/{n}")
    return out


def _count(rows: list[dict[str, Any]]) -> dict[str, int]:
    got = {key: sum(r[key] for r in rows) for key in ("model", "nominal", "model_stated", "nominal_stated")}
    for key, v in got.items():
        print(f"{key}: {_interval(v, len(rows))}")
    print(f"coverage claimed (ν_eff ≥ 3): {sum(all(r['claimed']) for r in rows)}/{len(rows)}")
    return got


#: the worlds whose arm errors are the prior's shape at another size (2×, 0.5×, 1.5×), the
#: tracker's noise, repeatability or systematics wrong too
SCALED = (0, 1, 6)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # about 0.6 s of CPU per cell; the wall time follows the machine's load
def test_nominal_frame_region_covers_the_drawn_truth_when_the_arm_is_scaled(worlds) -> None:
    """The issue's failure (the arm 2× the prior: the nominal-frame region missed the drawn base)
    is fixed by the self-check's prior scale; without it (as stated) the same cells fail."""
    rows = [c for k in SCALED for c in worlds[k]]
    n = len(rows)
    got = _count(rows)
    assert got["nominal"] >= 0.93 * n, _interval(got["nominal"], n)
    assert got["nominal_stated"] < 0.93 * n, _interval(got["nominal_stated"], n)  # the negative control


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.xfail(strict=True, reason=(
    "measured (issue 24): over the 115 cells the model frame covers 66 % and the nominal frame 85 %; "
    "the tracker's systematic errors (not in [solver.noise]) bias the model frame's base and TCP beyond "
    "its noise-sized region (~90 % in the scaled worlds), errors outside the model (axis tilts, gear "
    "ratios) leave it at 0/15, and a prior of the wrong shape (offsets 2x, links 0.5x) is beyond one "
    "prior scale (nominal frame 12/15); docs/solver.md"))
def test_both_frames_cover_the_truth_in_every_world(worlds) -> None:
    rows = [c for cells in worlds for c in cells]
    n = len(rows)
    assert n >= 100
    got = _count(rows)
    assert got["model"] >= 0.93 * n, _interval(got["model"], n)
    assert got["nominal"] >= 0.93 * n, _interval(got["nominal"], n)
    # the negative control: without the self-check's widening the same bound fails in a frame
    assert min(got["model_stated"], got["nominal_stated"]) < 0.93 * n, got
