"""Runner + journal + resume with object-level fakes (fast, deterministic)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.errors import ConfigError, SafetyError
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.run.runner import RunStopped
from robcal.procedure.run.session import execute
from robcal.procedure.setup.config import load_config, parse_config
from robcal.procedure.setup.journal import read_journal

DATA = Path(__file__).parent / "procedure_data"
N_POINTS = 4 + 6 + 5 + 6


def _devices(cfg, **kw):
    robot = FakeRobot(cfg.safety, fail_on_move=kw.pop("fail_on_move", None),
                      serial=kw.pop("serial", "R1"))
    return FakeTracker(robot, **kw), robot


def test_full_plan_measures_every_point_and_journals_each_before_the_next_move(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    tracker, robot = _devices(cfg)
    out = execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert len(out.points) == N_POINTS
    assert [p.phase for p in out.points[:4]] == ["home", "x", "y", "z"]
    recs = [json.loads(line) for line in (tmp_path / "run/journal.jsonl").read_text().splitlines()]
    assert recs[0]["type"] == "start" and recs[0]["config_sha256"] == cfg.sha256
    assert recs[-1] == {**recs[-1], "type": "stop", "reason": "completed"}
    # every measurement's response is on disk before the next move is even announced
    measure_seqs = {r["seq"] for r in recs if r["type"] == "step" and r["step"]["kind"] == "measure"}
    for i, r in enumerate(recs):
        if r["type"] == "step" and r["step"]["kind"] == "move":
            earlier_done = {x["seq"] for x in recs[:i] if x["type"] == "done"}
            assert {s for s in measure_seqs if s < r["seq"]} <= earlier_done
    # the measured tracker point is the true reflector (within noise)
    p = out.points[0]
    assert p.tracker["x_mm"] == pytest.approx(p.tracker_mm[0])
    # home (the plan ends at home): the fake's noise is N(0, 0.02² mm²) per axis, so the 3-D
    # error exceeds 6σ = 0.12 mm with probability < 1e-7
    assert np.linalg.norm(p.tracker_mm - tracker.true_point()) < 6 * tracker.sigma_mm


def test_beam_break_is_reacquired_and_remeasured(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    tracker, robot = _devices(cfg, beam_breaks=2)
    out = execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert len(out.points) == N_POINTS
    assert tracker.searches == 1 + 2  # the initial acquisition, then one per beam break
    faults = read_journal(tmp_path / "run/journal.jsonl").faults
    assert [f["error"] for f in faults] == ["BeamBrokenError", "BeamBrokenError"]


def test_beam_break_beyond_retries_stops_resumably(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")  # max_retries = 2 → 3 attempts
    tracker, robot = _devices(cfg, beam_breaks=3)
    with pytest.raises(RunStopped, match="after 3 attempts"):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    tracker2, robot2 = _devices(cfg)
    out = execute(cfg, tmp_path / "run", tracker=tracker2, robot=robot2, resume=True, quiet=True)
    assert len(out.points) == N_POINTS


def test_robot_fault_stops_robot_and_resume_completes_with_replayed_points(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    tracker, robot = _devices(cfg, fail_on_move=9)
    with pytest.raises(RunStopped, match="robot move failed"):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.stops >= 1
    state = read_journal(tmp_path / "run/journal.jsonl")
    done_before = [r["response"] for r in state.records
                   if r["type"] == "done" and r.get("response") and "phase" in r["response"]]
    assert 0 < len(done_before) < N_POINTS

    tracker2, robot2 = _devices(cfg, seed=99)
    out = execute(cfg, tmp_path / "run", tracker=tracker2, robot=robot2, resume=True, quiet=True)
    assert len(out.points) == N_POINTS
    # the points measured before the fault are replayed exactly, not re-measured
    for old, new in zip(done_before, out.points, strict=False):
        assert new.tracker == old["tracker"]
    assert tracker2.calls == N_POINTS - len(done_before)
    labels = [(p.phase, p.index) for p in out.points]
    assert len(set(labels)) == len(labels)  # nothing duplicated


def test_resume_is_refused_for_changed_config_or_other_devices(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    tracker, robot = _devices(cfg, fail_on_move=5)
    with pytest.raises(RunStopped):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    raw = load_config(DATA / "minimal.toml").raw
    raw["procedure"]["axis_distance_mm"] = 250.0
    changed = parse_config(raw, file="changed.toml")
    t, r = _devices(changed)
    with pytest.raises(ConfigError, match="different configuration"):
        execute(changed, tmp_path / "run", tracker=t, robot=r, resume=True, quiet=True)
    t, r = _devices(cfg, serial="OTHER")
    with pytest.raises(ConfigError, match="robot differs"):
        execute(cfg, tmp_path / "run", tracker=t, robot=r, resume=True, quiet=True)
    t, r = _devices(cfg)
    with pytest.raises(ConfigError, match="already holds a run"):
        execute(cfg, tmp_path / "run", tracker=t, robot=r, quiet=True)


def test_target_outside_envelope_is_refused_before_any_motion(tmp_path) -> None:
    raw = load_config(DATA / "minimal.toml").raw
    raw["procedure"]["sample_poses"][2] = [1900.0, 0.0, 1000.0, 0.0, 90.0, 0.0]
    cfg = parse_config(raw, file="bad.toml")
    tracker, robot = _devices(cfg)
    with pytest.raises(SafetyError, match=r"target sample\[2\].*axis x"):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.moves == 0 and not (tmp_path / "run" / "journal.jsonl").exists()


def test_generated_verification_points_are_deterministic_and_inside_region() -> None:
    cfg = load_config(DATA / "minimal.toml")
    a = resolve_targets(cfg.procedure)["verify"]
    b = resolve_targets(cfg.procedure)["verify"]
    assert [t.pose.translation_mm.tolist() for t in a] == [t.pose.translation_mm.tolist() for t in b]
    pts = np.array([t.pose.translation_mm for t in a])
    assert len(pts) == 6
    assert np.all(pts >= [900, -400, 700]) and np.all(pts <= [1500, 400, 1300])
    # spread: no two generated points closer than 150 mm
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(6) * 1e9
    assert d.min() > 150.0


def test_unreachable_target_is_refused_before_motion_with_a_kinematic_model(tmp_path) -> None:
    raw = load_config(DATA / "minimal.toml").raw
    raw["robot"]["model"] = "kr16_2"
    raw["safety"]["box_max_mm"] = [3000.0, 900.0, 1600.0]
    raw["safety"]["max_step_mm"] = 3000.0
    raw["procedure"]["sample_poses"][1] = [2400.0, 0.0, 1000.0, 0.0, 90.0, 0.0]
    cfg = parse_config(raw, file="far.toml")
    tracker, robot = _devices(cfg)
    with pytest.raises(SafetyError, match=r"sample\[1\] is not reachable by a nominal kr16_2"):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.moves == 0


def test_tcp_orientations_too_similar_are_refused(tmp_path) -> None:
    raw = load_config(DATA / "minimal.toml").raw
    raw["procedure"]["tcp_poses"] = [[1100.0 + 50 * i, 0.0, 1000.0, 0.0, 90.0, 0.0] for i in range(6)]
    cfg = parse_config(raw, file="flat.toml")
    tracker, robot = _devices(cfg)
    with pytest.raises(ConfigError, match="do not determine the TCP"):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.moves == 0


class _InterruptingRobot(FakeRobot):
    """Delivers Ctrl-C (SIGINT to this process) in the middle of its n-th move."""

    def __init__(self, *a, interrupt_on_move: int, times: int = 1, **kw):
        super().__init__(*a, **kw)
        self.interrupt_on_move = interrupt_on_move
        self.times = times

    def _move_linear_internal(self, target, speed_mm_s, accel_mm_s2, timeout_s):
        import os
        import signal

        super()._move_linear_internal(target, speed_mm_s, accel_mm_s2, timeout_s)
        if self.moves == self.interrupt_on_move:
            for _ in range(self.times):
                os.kill(os.getpid(), signal.SIGINT)


def test_first_ctrl_c_stops_the_robot_and_ends_resumably(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    robot = _InterruptingRobot(cfg.safety, interrupt_on_move=6)
    tracker = FakeTracker(robot)
    with pytest.raises(RunStopped, match="interrupted by the operator"):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.stops >= 1 and robot.moves == 6  # stopped at once, no further move
    state = read_journal(tmp_path / "run/journal.jsonl")
    assert state.stops[-1]["reason"] == "interrupted" and state.stops[-1]["signal"] == "SIGINT"
    r2 = FakeRobot(cfg.safety)
    out = execute(cfg, tmp_path / "run", tracker=FakeTracker(r2), robot=r2, resume=True, quiet=True)
    assert len(out.points) == N_POINTS


def test_second_ctrl_c_aborts_at_once(tmp_path) -> None:
    cfg = load_config(DATA / "minimal.toml")
    robot = _InterruptingRobot(cfg.safety, interrupt_on_move=6, times=2)
    tracker = FakeTracker(robot)
    with pytest.raises(KeyboardInterrupt):
        execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    assert robot.stops >= 1
    state = read_journal(tmp_path / "run/journal.jsonl")
    assert state.stops[-1]["reason"] == "aborted"


def test_a_point_journaled_after_the_last_checkpoint_is_measured_again_on_resume(tmp_path) -> None:
    """A crash between a measurement's record and its checkpoint: the resume replays what the
    last checkpoint covers and measures that point again (once), with the new reading."""
    cfg = load_config(DATA / "minimal.toml")
    tracker, robot = _devices(cfg)
    full = execute(cfg, tmp_path / "run", tracker=tracker, robot=robot, quiet=True)
    path = tmp_path / "run/journal.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    recs = [json.loads(line) for line in lines]
    measured = [k for k, r in enumerate(recs) if r["type"] == "done" and isinstance(r.get("response"), dict)
                and "phase" in r["response"]]
    cut = measured[9]  # the 10th point's response is on disk, its checkpoint is not
    assert "checkpoint" in [r["type"] for r in recs[cut + 1:cut + 3]]  # written after it
    path.write_text("".join(lines[:cut + 1]))
    label = recs[cut]["response"]["label"]
    tracker2, robot2 = _devices(cfg, seed=1)  # another reading of the same point
    out = execute(cfg, tmp_path / "run", tracker=tracker2, robot=robot2, resume=True, quiet=True)
    labels = [p.label for p in out.points]
    assert labels == [p.label for p in full.points] and labels.count(label) == 1
    # the first 9 are the journaled readings; the 10th is the new one
    for a, b in zip(out.points[:9], full.points[:9], strict=True):
        np.testing.assert_array_equal(a.tracker_mm, b.tracker_mm)
    assert not np.allclose(out.points[9].tracker_mm, full.points[9].tracker_mm, atol=1e-9)
    assert np.linalg.norm(out.points[9].tracker_mm - full.points[9].tracker_mm) < 12 * tracker.sigma_mm
    assert tracker2.calls >= 1
    # on disk: the step was journaled twice, and the run's points use the later reading
    from robcal.procedure.outputs.result import points_from_journal

    again = points_from_journal(path)
    np.testing.assert_array_equal(again[9].tracker_mm, out.points[9].tracker_mm)
