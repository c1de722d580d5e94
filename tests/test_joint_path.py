"""Joint paths between calibration poses (drivers/joint_path.py): synchronous, within every joint's
limits, the flange's swept path checked against the safety box; the RSI driver streams one in
Cartesian mode and the mock controller's joints follow it; the pre-flight plans the same paths;
the targets of a phase are visited in a short joint-time tour (procedure/design/tour.py)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from kuka_rsi_rig import DT
from kuka_rsi_rig import rig as _rig

from robcal.drivers.joint_path import (
    JointLimits,
    SweepOutsideError,
    joint_path_limits,
    path_duration,
    plan_joint_move,
)
from robcal.drivers.path_limits import PathLimiter
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import SafetyError
from robcal.geometry import Pose
from robcal.kinematics import nominal
from robcal.procedure.design.reach import reach_filter
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.design.tour import order
from robcal.procedure.run.plans import full_calibration
from robcal.procedure.run.preflight import joint_speed_findings, joint_tour, path_limiter, simulate
from robcal.procedure.setup.config import load_config
from robcal.procedure.setup.steps import Move

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "configs" / "kr16_geocom_dryrun.toml"
KIN = nominal("kr16_2")
V = math.radians(27.0)
LIMITS = JointLimits.of(V, math.radians(150.0), math.radians(1500.0), 6)


def _q(*deg: float) -> np.ndarray:
    return np.radians(np.array(deg, dtype=float))


def test_every_joint_starts_and_stops_together_within_its_limits() -> None:
    q0 = _q(0.0, -90.0, 90.0, 0.0, 30.0, 0.0)
    q1 = _q(20.0, -80.0, 95.0, 30.0, 40.0, -45.0)
    jm = plan_joint_move(KIN, q0, KIN.fk(q1), LIMITS)
    assert np.allclose(jm.q_end, q1, atol=1e-6)
    # A6 turns farthest: at its speed limit, alone it needs 45°/27°/s plus the ramps
    assert jm.duration_s > math.radians(45.0) / V
    t = np.arange(0.0, jm.duration_s + 1e-3, 1e-3)
    q = jm.joints_at(t)
    qd = np.diff(q, axis=0) / 1e-3
    assert np.abs(qd).max(axis=0).max() <= V * 1.001
    frac = (q - q0) / (q1 - q0)  # synchronous: every joint the same share of its way at all times
    assert np.ptp(frac, axis=1).max() < 1e-9
    assert np.allclose(q[-1], q1) and np.allclose(q[0], q0)
    assert path_duration(q0, q1, LIMITS) == pytest.approx(jm.duration_s)


def test_a_joint_path_bulging_out_of_the_box_is_refused_as_a_sweep() -> None:
    qa, qb = _q(-30.0, -90.0, 90.0, 0.0, 30.0, 0.0), _q(30.0, -90.0, 90.0, 0.0, 30.0, 0.0)
    pa, pb = KIN.fk(qa).translation_mm, KIN.fk(qb).translation_mm
    # a box holding both ends, open in y and z: the A1 arc swings beyond both ends in x
    lo = np.minimum(pa, pb) - np.array([5.0, 2000.0, 2000.0])
    hi = np.maximum(pa, pb) + np.array([5.0, 2000.0, 2000.0])
    env = SafetyEnvelope(box_min_mm=tuple(lo), box_max_mm=tuple(hi), max_step_mm=5000.0)
    with pytest.raises(SweepOutsideError, match="joint path"):
        plan_joint_move(KIN, qa, KIN.fk(qb), LIMITS, envelope=env, what="test move")
    pad = np.array([300.0, 0.0, 0.0])
    wide = SafetyEnvelope(box_min_mm=tuple(lo - pad), box_max_mm=tuple(hi + pad))
    assert plan_joint_move(KIN, qa, KIN.fk(qb), LIMITS, envelope=wide).duration_s > 0


def test_a_target_outside_the_envelope_s_joint_limits_is_refused() -> None:
    q0 = _q(0.0, -90.0, 90.0, 0.0, 30.0, 0.0)
    q1 = _q(40.0, -90.0, 90.0, 0.0, 30.0, 0.0)
    limits = tuple((-math.radians(30.0), math.radians(30.0)) if i == 0 else (-6.0, 6.0) for i in range(6))
    env = SafetyEnvelope(joint_limits_rad=limits)
    with pytest.raises(SafetyError, match="A1"):
        plan_joint_move(KIN, q0, KIN.fk(q1), LIMITS, envelope=env)


def test_the_limits_keep_a_margin_under_safety_and_the_arm() -> None:
    env = SafetyEnvelope(max_joint_speed_rad_s=math.radians(30.0), max_joint_accel_rad_s2=math.radians(100.0))
    jl = joint_path_limits(KIN, env, math.radians(150.0), math.radians(1500.0))
    assert max(jl.speed) == pytest.approx(0.9 * math.radians(30.0))
    assert jl.accel[0] == pytest.approx(0.9 * math.radians(100.0))


def test_tour_order_finds_the_short_way_along_a_line() -> None:
    x = np.array([5.0, 1.0, 4.0, 2.0, 3.0])  # nodes on a line, visited from 0 towards 6
    d = np.abs(x[:, None] - x[None, :])
    o = order(d, np.abs(x - 0.0), np.abs(x - 6.0))
    assert [float(x[k]) for k in o] == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_the_shipped_plan_tours_its_phases_and_saves_joint_time() -> None:
    cfg = load_config(SHIPPED)
    jp = (math.radians(150.0), math.radians(1500.0), None)
    plain = resolve_targets(cfg.procedure, accept=reach_filter(cfg))
    toured = resolve_targets(cfg.procedure, accept=reach_filter(cfg), tour=joint_tour(cfg, jp))
    jl = joint_path_limits(KIN, cfg.safety, *jp)

    def time_of(targets) -> float:
        q, total = KIN.ik(cfg.procedure.home, KIN.home_joints_rad), 0.0
        for ph in ("tcp", "sample", "verify"):
            for t in targets[ph]:
                q1 = KIN.ik(t.pose, q)
                total += path_duration(q, q1, jl)
                q = q1
        return total

    for ph in ("tcp", "sample", "verify"):  # the same targets, each with its own index
        assert sorted(t.index for t in toured[ph]) == [t.index for t in plain[ph]]
        assert {t.label: t.pose.translation_mm.tolist() for t in toured[ph]} == \
            {t.label: t.pose.translation_mm.tolist() for t in plain[ph]}
    assert time_of(toured) < 0.8 * time_of(plain)


def test_preflight_plans_joint_moves_and_walks_only_the_lines() -> None:
    cfg = load_config(SHIPPED)
    jp = (math.radians(150.0), math.radians(1500.0), None)
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg), tour=joint_tour(cfg, jp))
    run = simulate(full_calibration(cfg, targets))
    lines = [m for m in run.moves if m.path == "line"]
    assert [m.label for m in lines] == ["x[0]", "y[0]", "z[0]"]  # the axis moves stay straight
    (f,) = joint_speed_findings(cfg, run.moves, path_limiter(cfg), jp)
    assert f.code == "joint_speed" and "of 3 straight-line moves" in f.message
    walked_as_lines = joint_speed_findings(cfg, run.moves, path_limiter(cfg), None)
    assert f"of {len(run.moves) - 1} straight-line moves" in walked_as_lines[0].message


def test_preflight_sends_a_joint_path_leaving_the_box_straight() -> None:
    cfg = load_config(SHIPPED)
    qa, qb = _q(-30.0, -90.0, 90.0, 0.0, 30.0, 0.0), _q(30.0, -90.0, 90.0, 0.0, 30.0, 0.0)
    pa, pb = KIN.fk(qa), KIN.fk(qb)
    lo = np.minimum(pa.translation_mm, pb.translation_mm) - np.array([5.0, 2000.0, 2000.0])
    hi = np.maximum(pa.translation_mm, pb.translation_mm) + np.array([5.0, 2000.0, 2000.0])
    cfg = replace(cfg, safety=replace(cfg.safety, box_min_mm=tuple(lo), box_max_mm=tuple(hi),
                                      max_step_mm=5000.0))
    moves = [Move(pa, "a", path="joint"), Move(pb, "b", path="joint")]
    limiter = PathLimiter(KIN, max_joint_speed_rad_s=cfg.safety.max_joint_speed_rad_s,
                          max_angular_speed_rad_s=cfg.safety.max_angular_speed_rad_s)
    found = joint_speed_findings(cfg, moves, limiter, (math.radians(150.0), math.radians(1500.0)))
    assert found[0].code == "joint_path_outside"
    assert "a → b" in found[0].message


def test_rsi_cartesian_streams_a_joint_path_the_controller_follows() -> None:
    r = _rig()
    try:
        robot = r.robot
        kin = nominal("kr16_2")
        robot.path_limit = PathLimiter(kin, max_joint_speed_rad_s=math.radians(30.0),
                                       max_angular_speed_rad_s=1.0)
        robot.joint_path_accel_rad_s2 = math.radians(150.0)
        robot.joint_path_jerk_rad_s3 = math.radians(1500.0)
        assert robot.takes_joint_paths()
        q0 = robot.read_joints().joints_rad
        q1 = q0 + np.radians([8.0, 3.0, -4.0, 20.0, 6.0, -25.0])
        target = kin.fk(q1)
        n0 = len(r.ctl.history)
        assert robot.move_joint_path(target, line_speed_mm_s=100.0, timeout_s=60.0) == "joint"
        p = robot.read_pose().base_from_flange
        assert np.linalg.norm(p.translation_mm - target.translation_mm) < 0.02
        q = np.array([h.q_act_rad for h in r.ctl.history[n0:]])
        assert np.allclose(q[-1], q1, atol=math.radians(0.01))
        qd = np.abs(np.diff(q, axis=0)) / DT
        assert qd.max() <= math.radians(30.0) * 1.02  # within [safety] on every joint, every cycle
        frac = (q - q0) / (q1 - q0)  # the joints move together along the joint line
        moving = (frac[:, 5] > 0.05) & (frac[:, 5] < 0.95)
        assert moving.sum() > 20 and np.ptp(frac[moving], axis=1).max() < 0.05
        # the flange leaves the straight line (a joint path, not a line)
        a, b = kin.fk(q0).translation_mm, target.translation_mm
        pts = np.array([kin.fk(qk).translation_mm for qk in q[moving]])
        u = (b - a) / np.linalg.norm(b - a)
        off = np.linalg.norm((pts - a) - ((pts - a) @ u)[:, None] * u, axis=1)
        assert off.max() > 1.0
    finally:
        r.close()


def test_a_robot_without_kinematics_goes_straight() -> None:
    r = _rig()
    try:
        robot = r.robot
        assert not robot.takes_joint_paths()
        start = robot.read_pose().base_from_flange
        target = Pose(start.rotation, start.translation_mm + np.array([20.0, 0.0, 0.0]))
        assert robot.move_joint_path(target, line_speed_mm_s=100.0, timeout_s=60.0) == "line"
        p = robot.read_pose().base_from_flange
        assert np.linalg.norm(p.translation_mm - target.translation_mm) < 0.02
    finally:
        r.close()


@pytest.mark.parametrize("model", ["kr16_2", "ur5e"])
def test_forward_kinematics_of_a_sampled_path_is_each_sample_s(model: str) -> None:
    kin = nominal(model)
    qs = np.random.default_rng(3).uniform(-2.0, 2.0, (17, kin.n_joints))
    each = np.array([kin.fk(q).matrix for q in qs])
    assert np.allclose(kin.fk_matrices(qs), each, atol=1e-9)


def test_the_paper_design_stops_at_the_paper_s_uncertainty_or_says_how_short() -> None:
    from robcal.procedure.design.design import DESIGN_KEYS, design_to_paper, paper_procedure, predicted_sigmas
    from robcal.procedure.design.generate import axis_targets, generate_positions

    cfg = load_config(ROOT / "configs" / "kr16_geocom_generated_dryrun.toml")
    proc, accept = cfg.procedure, reach_filter(cfg)
    common = [t.pose for t in axis_targets(proc.home, proc.axis_distance_mm)]
    common += generate_positions(proc.sample_generate, proc.home.rotation, phase="sample", accept=accept)
    pd = design_to_paper(proc, proc.tcp_generate, common, accept=accept)
    guess = np.array([0.0, 0.0, 100.0])
    ref = predicted_sigmas(paper_procedure(proc), guess, 0.02)
    got = predicted_sigmas(common + pd.poses, guess, 0.02)
    assert pd.reached and all(got[k] <= ref[k] for k in DESIGN_KEYS)
    fewer = predicted_sigmas(common + pd.poses[:-1], guess, 0.02)
    assert any(fewer[k] > ref[k] for k in DESIGN_KEYS)  # the fewest that reach it (greedy)
    short = design_to_paper(proc, replace(proc.tcp_generate, count=3), common, accept=accept)
    assert not short.reached and "short of the paper-style σ" in short.sentence()
