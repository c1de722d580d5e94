"""The cell as a world: what the tracker sees, beam breaks (obstacles, windows, the arm, a
reflector facing away), lock states, repeatability, seeded reproducibility, and a base rotated
120-180° from the tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest
from waiting import wait_until

from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell

POSE_B = np.radians([25.0, -80.0, 95.0, 0.0, 10.0, 0.0])  # a second pose of the KR 16-2


def _advance(cell: Cell, s: float) -> None:
    cell.clock.advance(s)


def test_sphere_obstacle_breaks_the_beam_and_the_lock_recovers() -> None:
    probe = Cell.default(seed=1)
    probe.robot.set_joints(POSE_B)
    p_b = probe.reflector_true_tracker_mm()
    cell = Cell.from_table({
        "seed": 1, "robot": {"model": "kr16_2"},
        "truth": {"tracker_from_base": {"translation_mm": [3300.0, 1100.0, -1400.0],
                                        "kuka_abc_deg": [-160.0, 0.05, -0.03]},
                  "tcp_mm": [12.0, -8.0, 95.0]},
        "occlusions": [{"kind": "sphere", "name": "column", "center_mm": (0.5 * p_b).tolist(),
                        "radius_mm": 40.0}],
        "tracker": {"prediction_grace_s": 0.3, "relock_s": 0.5},
    })
    tr = cell.tracker
    assert tr.lock_state() == "locked" and tr.measure(1.0).status == "ok"
    cell.robot.set_joints(POSE_B)  # the reflector moves behind the sphere
    assert tr.lock_state() == "prediction"
    r = tr.measure(1.0)
    assert r.status == "beam_broken" and "column" in r.message and math.isnan(r.distance_mm)
    _advance(cell, 0.5)
    assert tr.lock_state() == "none"
    assert not tr.search()
    cell.robot.set_joints(cell.robot.home_joints_rad)
    tr.lock_state()  # the beam is back: the auto-lock starts counting
    _advance(cell, 0.6)
    assert tr.lock_state() == "locked"
    assert tr.measure(1.0).status == "beam_broken"  # it started before the re-lock
    _advance(cell, 1.0)
    assert tr.measure(1.0).status == "ok"


def test_box_obstacle_and_time_window() -> None:
    cell = Cell.default(seed=2)
    p = cell.reflector_true_tracker_mm()
    box = {"kind": "box", "min_mm": (0.5 * p - 30.0).tolist(), "max_mm": (0.5 * p + 30.0).tolist(),
           "start_s": 5.0, "end_s": 8.0}
    window = {"kind": "window", "start_s": 20.0, "end_s": 21.0}
    d = Cell.default(seed=2)
    table = {"seed": 2, "truth": {"tracker_from_base": {
        "translation_mm": d.truth.tracker_from_base.translation_mm.tolist(),
        "rotvec_rad": list(Pose(d.truth.tracker_from_base.rotation).to_ur()[3:])},
        "tcp_mm": d.truth.tcp_mm.tolist()}, "occlusions": [box, window]}
    cell = Cell.from_table(table)
    tr = cell.tracker
    assert tr.measure(1.0).status == "ok"
    _advance(cell, 5.5)  # inside the box's time span
    assert tr.measure(0.2).status == "beam_broken"
    _advance(cell, 3.0)  # box gone; relock
    tr.lock_state()
    _advance(cell, 1.0)
    assert tr.measure(0.2).status == "ok"
    assert tr.measure(1.0).status == "beam_broken"  # [8.5, 9.5] began before the re-lock at 9.0
    _advance(cell, 20.2 - cell.clock.now())
    r = tr.measure(0.1)
    assert r.status == "beam_broken" and "window" in r.message
    _advance(cell, 5.0)
    tr.lock_state()
    _advance(cell, 1.0)
    assert tr.measure(0.3).status == "ok"
    # a long measurement whose interval overlaps a window is broken too
    cell2 = Cell.from_table({**table, "occlusions": [{"kind": "window", "start_s": 1.0, "end_s": 1.5}]})
    _advance(cell2, 3.0)
    assert cell2.tracker.measure(2.5).status == "beam_broken"  # [0.5, 3.0] overlaps [1, 1.5]
    assert cell2.tracker.measure(1.0).status == "ok"


def test_reflector_facing_away_breaks_the_beam() -> None:
    cell = Cell.default(seed=3)
    home = cell.robot.home_joints_rad
    cell.robot.set_joints(home + np.radians([0, 0, 0, 0, 15, 0]))  # tilted 15°: inside ±30°
    assert cell.tracker.measure(1.0).status == "ok"
    cell.robot.set_joints(home + np.radians([0, 0, 0, 0, 60, 0]))  # 60°: outside
    r = cell.tracker.measure(1.0)
    assert r.status == "beam_broken" and "faces away" in r.message
    _advance(cell, 1.0)
    assert cell.tracker.lock_state() == "none"
    # turning about the reflector's own axis (A6) changes nothing
    cell.robot.set_joints(home + np.radians([0, 0, 0, 0, 0, 120]))
    assert cell.tracker.search() and cell.tracker.measure(1.0).status == "ok"


def test_the_arm_itself_can_block_the_beam() -> None:
    for radius, blocked in ((0.0, False), (120.0, True)):
        cell = Cell.from_table({"seed": 4, "robot": {"link_radius_mm": radius}})
        behind = cell.truth.tracker_from_base.apply([-900.0, 0.0, 400.0])  # behind the base column
        cell.set_static_reflector(behind)
        assert cell.tracker.search() is (not blocked)
        r = cell.tracker.measure(1.0)
        assert (r.status == "beam_broken") is blocked, r
        if blocked:
            assert "robot arm" in r.message


def test_beam_break_no_target_asleep_faults() -> None:
    cell = Cell.default(seed=5)
    tr, faults = cell.tracker, cell.faults
    faults.inject("tracker", "beam_break", duration_s=2.0)
    r = tr.measure(0.5)
    assert r.status == "beam_broken" and tr.lock_state() == "none"
    _advance(cell, 2.1)
    tr.lock_state()
    _advance(cell, 0.6)
    assert tr.lock_state() == "locked" and tr.measure(0.05).status == "ok"
    # one no_target: that measurement fails, the tracker stays unlocked until a search
    faults.inject("tracker", "no_target")
    assert tr.measure(0.5).status == "no_target"
    assert tr.lock_state() == "none" and tr.measure(0.5).status == "no_target"
    p = cell.reflector_true_tracker_mm()
    assert tr.search(near_xyz_mm=p + np.array([0, 0, 200.0]), radius_mm=50.0) is False
    assert tr.search(near_xyz_mm=p + np.array([0, 0, 20.0]), radius_mm=50.0)
    assert tr.measure(0.5).status == "ok"
    faults.inject("tracker", "asleep")
    assert tr.measure(0.5).status == "not_ready"
    # scheduled in the future: nothing until then
    faults.inject("tracker", "beam_break", at_s=cell.clock.now() + 10.0)
    tr.lock_state()
    _advance(cell, 1.0)
    assert tr.lock_state() == "locked"
    _advance(cell, 1.0)
    assert tr.measure(0.5).status == "ok"
    _advance(cell, 10.0)
    assert tr.measure(0.5).status == "beam_broken"


def test_repeatability_applies_at_rest_not_per_read() -> None:
    cell = Cell.default(seed=6)
    robot = cell.robot
    a = robot.flange_true()
    b = robot.flange_true()
    np.testing.assert_array_equal(a.translation_mm, b.translation_mm)  # no jitter at rest
    robot.set_joints(robot.joints_rad)  # the same joints again: still the same rest position
    np.testing.assert_array_equal(robot.flange_true().translation_mm, a.translation_mm)
    home = robot.home_joints_rad
    pts = []
    for _ in range(600):
        robot.set_joints(POSE_B)
        robot.set_joints(home)
        pts.append(robot.flange_true().translation_mm)
    spread = np.array(pts) - robot.true.fk(home).translation_mm
    sigma = robot.repeatability_sigma_mm
    assert sigma == pytest.approx(0.04 / 3.62)
    ratio = (spread**2).mean(axis=0) / sigma**2
    assert np.all(np.abs(ratio - 1.0) < 4.5 * math.sqrt(2.0 / len(pts))), ratio
    assert np.all(np.abs(spread.mean(axis=0)) < 4.5 * sigma / math.sqrt(len(pts)))


def _measure_set(cell: Cell, rng: np.random.Generator, n: int):
    home = cell.robot.home_joints_rad
    b_nom, b_true, l_meas = [], [], []
    while len(l_meas) < n:
        q = home + np.radians(rng.uniform(-1, 1, 6) * [20, 15, 15, 20, 15, 90])
        cell.robot.set_joints(q)
        if not cell.tracker.search():
            continue
        r = cell.tracker.measure(1.0)
        if r.status != "ok":
            continue
        b_nom.append(cell.robot.flange_nominal().apply(cell.truth.tcp_mm))
        b_true.append(cell.robot.flange_true().apply(cell.truth.tcp_mm))
        l_meas.append(r.xyz_mm)
    return np.array(b_nom), np.array(b_true), np.array(l_meas)


def _kabsch(b: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cb, cl = b.mean(axis=0), pts.mean(axis=0)
    u, _, vt = np.linalg.svd((b - cb).T @ (pts - cl))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cl - r @ cb


@pytest.mark.parametrize("yaw_deg", [120.0, 150.0, 180.0])
def test_tracker_sees_tracker_from_base_true_flange_true_tcp(yaw_deg: float) -> None:
    # the base turned 120-180° from the tracker, which stands ~3.5 m in front of the robot
    t = np.array([3500.0 * math.cos(math.radians(yaw_deg + 180.0)),
                  3500.0 * math.sin(math.radians(yaw_deg + 180.0)), -1300.0])
    cell = Cell.from_table({"seed": 7, "truth": {
        "tracker_from_base": {"translation_mm": t.tolist(), "kuka_abc_deg": [yaw_deg, 0.02, -0.01]},
        "tcp_mm": [10.0, 5.0, 100.0]}})
    rng = np.random.default_rng(0)
    b_nom, b_true, l_meas = _measure_set(cell, rng, 16)
    truth = cell.truth.tracker_from_base
    # true arm: the points are the truth through the tracker noise only (a few µm)
    res_true = l_meas - truth.apply(b_true)
    assert np.sqrt((res_true**2).sum(axis=1).mean()) < 0.03
    # a rigid fit from the controller's (nominal) points recovers the pose to the arm's error
    r, tt = _kabsch(b_nom, l_meas)
    ang = math.degrees(np.linalg.norm(Pose(r @ truth.rotation.T).to_ur()[3:]))
    assert ang < 0.05
    assert np.linalg.norm(tt - truth.translation_mm) < 3.0
    res = l_meas - (b_nom @ r.T + tt)
    rms = float(np.sqrt((res**2).sum(axis=1).mean()))
    assert 0.03 < rms < 1.5, rms  # the uncalibrated arm shows, by a few tenths of a mm
    a = truth.to_kuka()[3]
    assert math.remainder(a - yaw_deg, 360.0) == pytest.approx(0.0, abs=1e-9)


def _trace(cell: Cell) -> list:
    out = []
    for q in (cell.robot.home_joints_rad, POSE_B, cell.robot.home_joints_rad):
        cell.robot.set_joints(q)
        r = cell.tracker.measure(1.0)
        out.append(repr((r.status, r.hz_rad, r.v_rad, r.distance_mm, r.outlier)))
    return out


def test_seeded_reproducibility() -> None:
    table = {"seed": 42, "tracker": {"outlier_rate": 0.3}}
    a, b, c = Cell.from_table(table), Cell.from_table(table), Cell.from_table({**table, "seed": 43})
    for x, y in ((a, b),):
        assert x.truth.tracker_from_base.matrix.tolist() == y.truth.tracker_from_base.matrix.tolist()
        assert x.truth.tcp_mm.tolist() == y.truth.tcp_mm.tolist()
        assert x.truth.tracker_systematics == y.truth.tracker_systematics
        q = x.robot.home_joints_rad
        assert x.robot.true.fk(q).matrix.tolist() == y.robot.true.fk(q).matrix.tolist()
    ta, tb = _trace(a), _trace(b)
    assert ta == tb
    assert a.rng.random() == b.rng.random()
    # another seed, another world
    assert c.truth.tracker_from_base.matrix.tolist() != a.truth.tracker_from_base.matrix.tolist()
    assert c.truth.tracker_systematics != a.truth.tracker_systematics
    assert _trace(c) != ta
    # giving one truth key does not reshuffle the others (independent streams)
    d = Cell.from_table({**table, "truth": {"tcp_mm": [1.0, 2.0, 3.0]}})
    assert d.truth.tracker_systematics == a.truth.tracker_systematics
    q = a.robot.home_joints_rad
    assert d.robot.true.fk(q).matrix.tolist() == a.robot.true.fk(q).matrix.tolist()


def test_ur5e_cell_works_end_to_end() -> None:
    cell = Cell.default(seed=8, robot="ur5e")
    assert cell.robot.nominal.name == "ur5e" and cell.tracker.lock_state() == "locked"
    rng = np.random.default_rng(1)
    _, b_true, l_meas = _measure_set(cell, rng, 8)
    res_true = l_meas - cell.truth.tracker_from_base.apply(b_true)
    assert np.sqrt((res_true**2).sum(axis=1).mean()) < 0.03
    target = cell.robot.flange_nominal()
    q = cell.robot.move_to(Pose(target.rotation, target.translation_mm + np.array([50.0, 0.0, -30.0])))
    np.testing.assert_allclose(cell.robot.flange_nominal().translation_mm,
                               target.translation_mm + np.array([50.0, 0.0, -30.0]), atol=1e-6)
    np.testing.assert_allclose(cell.robot.joints_rad, q)


def test_mocks_in_threads_share_one_cell() -> None:
    import threading

    cell = Cell.default(seed=9, time_scale=50)
    stop = threading.Event()
    errors: list[BaseException] = []
    statuses: list[str] = []

    rounds = [0] * 4

    def run(j: int, fn) -> None:
        try:
            while not stop.is_set():
                fn()
                rounds[j] += 1
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    home = cell.robot.home_joints_rad
    rng = np.random.default_rng(0)
    jobs = [lambda: statuses.append(cell.tracker.measure(0.01).status),
            lambda: cell.tracker.lock_state(),
            lambda: cell.robot.set_joints(home + np.radians(rng.uniform(-2, 2, 6))),
            lambda: cell.faults.hit("tracker", "garble")]
    threads = [threading.Thread(target=run, args=(i, j)) for i, j in enumerate(jobs)]
    for t in threads:
        t.start()
    try:  # side by side until every job has run 20 times (a count, not a time)
        wait_until(lambda: min(rounds) >= 20 or errors, "20 rounds of every job")
    finally:
        stop.set()
    for t in threads:
        t.join(5.0)
    assert not errors, errors
    assert statuses and set(statuses) <= {"ok", "beam_broken", "no_target"}
