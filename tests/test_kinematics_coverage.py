"""Is the identification's uncertainty honest in both frames when the prior is wrong? (issue 24)

Every simulated cell here differs from what the solver is told, on the arm's side and on the
tracker's: the arm's errors 2× or 0.5× ``[solver.robot_errors]`` (joint offsets and links alike
or mixed), or with errors the prior does not list (axis tilts, gear ratios), and the tracker's
noise 2× or 0.5× ``[solver.noise]``, its systematics 3× or the repeatability 2×. The
procedure is the shipped kinematics dry-run's (paper procedure + 30 designed poses; the
verification points are not measured: no fit uses them). The solve, the identification and the
self-check are the production code; the cell is the mocks' model (mocks/cell/world.py), driven
in-process (no sockets; the dry-run tests cover the devices).

Each frame's 95 % region is tested against its own truth: the model frame against the drawn arm
re-expressed in the identified model (``reexpress``: the redundant errors absorbed into the
frames), the nominal frame against the drawn base and TCP (the nominal first joint's and
flange's). d² is computed here from the truth and the covariance result.json reports, with the
region it reports (9·F(9, ν_eff)). Coverage must be ≥ 93 % in each frame, over ≥ 100 cells
each; the negative control, the same covariances without the self-checks (as stated, χ²₉
region), must fall below it.

The model frame is counted over the cells that have a model-frame truth: an arm with gear-ratio
errors is no arm of the identified parametrisation (the re-expression leaves 0.1-0.4 mm over the
joint range), so "the identified model's base frame" of that arm does not exist; those 15 cells
count in the nominal frame (the drawn base is defined for every arm) and their model-frame
result is printed (measured: 3 of 15 inside). Axis tilts are in the parametrisation (the prior
gives them σ 0): those cells count in both frames.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from robcal.kinematics import nominal
from robcal.mocks.serve import build_cell
from robcal.procedure.design.reach import reach_filter
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.outputs.kinematics import kinematics_section
from robcal.procedure.outputs.result import noise_model, solve_points
from robcal.procedure.setup.config import RunConfig, load_config, parse_config
from robcal.procedure.setup.steps import MeasuredPoint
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


_TARGETS: dict[str, dict[str, Any]] = {}


def _targets(cfg: RunConfig) -> dict[str, Any]:
    """The designed poses, the same in every cell (and every world: the design reads
    [procedure], [safety], [solver] and the robot's nominal model, never [mock]); designed once
    per distinct configuration outside [mock] (about 1 s of CPU each)."""
    key = json.dumps({k: v for k, v in cfg.raw.items() if k != "mock"}, sort_keys=True, default=str)
    if key not in _TARGETS:
        _TARGETS[key] = resolve_targets(cfg.procedure, accept=reach_filter(cfg))
    return _TARGETS[key]


def _cells(world: int) -> list[dict[str, Any]]:
    _name, n, robot, tracker = WORLDS[world]
    cfg = _config(robot, tracker)
    targets = _targets(cfg)
    out = []
    for s in range(n):
        points, truth = _measure(cfg, targets, SEED0 + 1000 * world + s)
        cal = solve_points(cfg, points)
        sec = kinematics_section(cfg, points, cal, noise_model(cfg), nominal(cfg.robot.model))
        red = [nm for nm, why in sec["fixed"].items() if why == "redundant"]
        tr = reexpress(truth.robot_nominal, truth.robot_true, truth.tracker_from_base, truth.tcp_mm, red,
                       samples=100)
        row = {"claimed": (sec["uncertainty"]["coverage_claimed"],
                           sec["uncertainty_nominal_frame"]["coverage_claimed"]),
               # a model-frame truth exists only when the identified parametrisation reproduces the
               # drawn arm (a gear-ratio error is outside it: the re-expression leaves 0.1-0.4 mm)
               "model_truth": tr.rms_mm < 1e-3}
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


def _count(rows: list[dict[str, Any]]) -> dict[str, tuple[int, int]]:
    """(inside, cells) per frame and for the negative control; the model frame over the cells
    that have a model-frame truth."""
    with_truth = [r for r in rows if r["model_truth"]]
    got = {"model": (sum(r["model"] for r in with_truth), len(with_truth)),
           "nominal": (sum(r["nominal"] for r in rows), len(rows)),
           "model_stated": (sum(r["model_stated"] for r in with_truth), len(with_truth)),
           "nominal_stated": (sum(r["nominal_stated"] for r in rows), len(rows))}
    for key, (v, n) in got.items():
        print(f"{key}: {_interval(v, n)}")
    print(f"coverage claimed (ν_eff ≥ 3) in both frames: {sum(all(r['claimed']) for r in rows)}/{len(rows)}")
    return got


@pytest.mark.slow
@pytest.mark.timeout(1800)  # about 0.7 s of CPU per cell; the wall time follows the machine's load
def test_identification_regions_cover_the_truth_in_both_frames_when_the_prior_is_wrong(worlds) -> None:
    rows = [c for cells in worlds for c in cells]
    got = _count(rows)
    for frame in ("model", "nominal"):
        v, n = got[frame]
        assert n >= 100
        assert v >= 0.93 * n, (frame, _interval(v, n))
    # the negative control: the same covariances without the self-checks (as stated) fail the bound
    assert min(v / n for v, n in (got["model_stated"], got["nominal_stated"])) < 0.93, got
    # every cell claims coverage (ν_eff ≥ 3): the regions tested are the ones the result states
    assert all(all(r["claimed"]) for r in rows)
