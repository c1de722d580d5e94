"""The identification's gain over the base + TCP fit, predicted before motion (issue 24).

The prediction (procedure/design/kingain.py) is made from the config alone: the poses, the prior of
``[solver.robot_errors]`` and the design's point σ. It is checked against what the dry-run
measures, on held-out cells: the shipped kinematics config with ``[mock].seed`` values no other
test uses (so the arm's errors, the tracker's and the noise are drawn anew, from the same
distributions the prior states). The measured gain is the dry-run's
(``dry_run.kinematics.base_improvement``: the base + TCP fit's base error over the
identification's, against the simulated truth), computed by the production comparison from the
cell's truth; the cell is the mocks' model (mocks/cell/world.py), driven in-process (no sockets).
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from test_kinematics_coverage import _measure

from robcal.errors import ConfigError
from robcal.kinematics import nominal
from robcal.procedure.design.generate import axis_targets
from robcal.procedure.design.kindesign import design_kinematics
from robcal.procedure.design.reach import reach_filter
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.outputs.compare import truth_comparison as base_tcp_truth
from robcal.procedure.outputs.kinematics import kinematics_section, truth_comparison
from robcal.procedure.outputs.result import noise_model, solve_points
from robcal.procedure.setup.config import load_config, parse_config

SHIPPED = Path(__file__).resolve().parents[1] / "configs" / "kr16_geocom_kinematics_dryrun.toml"
#: held-out mock seeds (no other test uses them)
SEEDS = range(52000, 52024)


def _config():
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["solver"]["monte_carlo"] = 0
    raw["procedure"].pop("verify_generate", None)
    return parse_config(raw, file=str(SHIPPED))


@pytest.mark.slow
@pytest.mark.timeout(900)  # about 0.7 s of CPU per cell
def test_predicted_gain_agrees_with_the_measured_one_on_held_out_cells() -> None:
    cfg = _config()
    designs: dict = {}
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg), designs=designs)
    pred = designs["kinematics"].gain
    assert pred is not None
    measured = {"translation": [], "rotation": []}
    bt_um, id_um = [], []
    for seed in SEEDS:
        points, truth = _measure(cfg, targets, seed)
        cal = solve_points(cfg, points)
        sec = kinematics_section(cfg, points, cal, noise_model(cfg), nominal(cfg.robot.model))
        cmp = truth_comparison(sec, truth, cal, base_tcp_truth(cal, truth.tracker_from_base, truth.tcp_mm))
        for key in measured:
            measured[key].append(cmp["base_improvement"][key])
        bt_um.append(1000 * cmp["base_tcp_fit_vs_model_frame"]["base_error_mm"])
        id_um.append(1000 * cmp["model_frame"]["base_error_mm"])
    n = len(SEEDS)
    print(f"predicted: {pred.text()}")
    print(f"measured over {n} cells: RMS base + TCP fit {np.sqrt(np.mean(np.square(bt_um))):.0f} µm, "
          f"identification {np.sqrt(np.mean(np.square(id_um))):.0f} µm")
    for key, q in (("translation", pred.gain_translation), ("rotation", pred.gain_rotation)):
        g = np.array(measured[key])
        inside = int(np.sum((g >= q["p05"]) & (g <= q["p95"])))
        below = int(np.sum(g < q["p50"]))
        print(f"{key}: predicted median {q['p50']:.1f}× (90 % {q['p05']:.1f}-{q['p95']:.1f}×), measured "
              f"median {np.median(g):.1f}× (range {g.min():.1f}-{g.max():.1f}×); inside the 90 % interval "
              f"{inside}/{n}, below the predicted median {below}/{n}")
        # within the prediction's own spread: the 90 % interval holds ~90 % of the cells, and the
        # predicted median splits them ~half and half (binomial, 1 % level)
        assert inside >= stats.binom.ppf(0.01, n, 0.90), (key, inside, q, g)
        assert stats.binom.ppf(0.005, n, 0.5) <= below <= stats.binom.ppf(0.995, n, 0.5), (key, below, q, g)


def _design(**kw):
    cfg = _config()
    kin = dataclasses.replace(cfg.procedure.kinematics, **kw)
    proc = cfg.procedure
    axes = axis_targets(proc.home, proc.axis_distance_mm)
    common = [t.pose for t in axes] + list(proc.tcp_poses) + list(proc.sample_poses)
    return kin, design_kinematics(kin, proc.home, nominal(kin.model), accept=reach_filter(cfg), common=common)


def test_a_target_stated_as_a_gain_stops_the_design_where_the_expected_gain_reaches_it() -> None:
    kin, full = _design()
    assert full.gain is not None and full.needed is None
    target = 0.5 * min(full.gain.expected)  # below what the full design expects: met earlier
    _, d = _design(target_gain=target)
    assert d.needed is not None and d.needed == len(d.poses) < kin.count
    assert min(d.gain.expected) >= target
    assert "expected gain" in d.summary() and f"{target:g}×" in d.summary()
    # the pre-flight's line and result.json carry the prediction with named units
    pg = d.as_dict()["predicted_gain"]
    assert pg["gain_translation"]["p05"] <= pg["gain_translation"]["p50"] <= pg["gain_translation"]["p95"]
    assert pg["base_tcp_fit_base_error_rms_um"] > pg["identified_base_error_rms_um"] > 0


def test_a_gain_the_poses_cannot_reach_is_refused_before_motion() -> None:
    with pytest.raises(ConfigError, match=r"expected gain 1000×.*not reached.*expected gain"):
        _design(target_gain=1000.0)
