"""The mock UR controller's motion does not depend on how its clock cut a move into ticks: the
controller advances a wall-clock-dependent dt each iteration, and a tracker may look at the arm
any number of times while it moves; the rest positions (joints) and the true flange there (with
the cell's repeatability draw) come out the same. Driven tick by tick, no sockets, no threads."""

from __future__ import annotations

import numpy as np

from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.ur_controller.config import UrControllerConfig
from robcal.mocks.devices.ur_controller.controller import UrController


def _rests(ticks: list[float], looks: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    """A movel, a movej and a movel, each ticked through by ``ticks`` (robot s, cycled) until it
    ends; ``looks``: the reflector is looked at after every tick (a tracker following the arm).
    Returns, at each rest, (joints rad, true reflector centre in the tracker frame mm)."""
    c = UrController(Cell.default(seed=3, robot="ur5e"), UrControllerConfig(host="auto"))
    cell = c.cell
    q_home = cell.robot.joints_rad
    p0 = c.tcp_pose(q_home)
    moves = [("movel", [p0[0] + 0.08, p0[1] - 0.03, p0[2] + 0.05, *p0[3:]]),
             ("movej", list(q_home + np.radians([10.0, -5.0, 8.0, 4.0, -6.0, 12.0]))),
             ("movel", [p0[0] - 0.04, p0[1] + 0.06, p0[2] - 0.02, *p0[3:]])]
    out = []
    for kind, target in moves:
        c.start_move(kind, target, 0.25 if kind == "movel" else 1.0, 1.2, is_async=False)
        assert c.move is not None and not c.errors, c.errors
        i = 0
        while c.move is not None:
            c._motion_tick(ticks[i % len(ticks)])
            i += 1
            assert i < 100_000
            if looks:
                cell.reflector_pose()
        assert not c.errors, c.errors
        out.append((cell.robot.joints_rad, cell.reflector_true_tracker_mm()))
    return out


def test_rest_positions_do_not_depend_on_the_ticks_or_on_looks_while_moving() -> None:
    punctual = _rests([0.002], looks=False)
    rng = np.random.default_rng(11)
    starved = _rests(list(0.002 * rng.integers(1, 40, 57)), looks=True)  # iterations of 1..39 cycles
    assert len(punctual) == len(starved) == 3
    for (qa, pa), (qb, pb) in zip(punctual, starved, strict=True):
        np.testing.assert_array_equal(qa, qb)
        np.testing.assert_array_equal(pa, pb)
    # the three rest positions differ, each with its own repeatability draw
    assert len({tuple(p.round(6)) for _, p in punctual}) == 3


def test_the_shipped_dry_runs_have_no_clock_dependent_tracker_terms() -> None:
    """A reading that depends on the clock's time (which follows the wall clock) differs between
    two runs of one seed: the shipped dry-runs keep such terms off; the cells for real-time runs
    may have them, and the check names them."""
    import tomllib
    from pathlib import Path

    from robcal.mocks.serve import build_cell

    root = Path(__file__).resolve().parents[1]
    small = root / "tests" / "procedure_data" / "ur_small.toml"
    dry_runs = [*sorted((root / "configs").glob("*_dryrun.toml")), small]
    assert len(dry_runs) >= 6
    for path in dry_runs:
        with path.open("rb") as f:
            assert build_cell(tomllib.load(f)["mock"]).tracker.time_dependent_terms() == [], path.name
    with (root / "configs/cells/kr16_paper_cell.toml").open("rb") as f:
        terms = build_cell(tomllib.load(f)["mock"]).tracker.time_dependent_terms()
    assert len(terms) == 3 and any("drift" in t for t in terms), terms


def test_a_reading_while_the_arm_moves_is_counted_and_one_at_rest_is_not() -> None:
    cell = Cell.default(seed=3, robot="ur5e")
    robot, tracker = cell.robot, cell.tracker
    assert tracker.measure(0.5).ok and tracker.readings_while_moving == 0  # never moved
    q = robot.joints_rad
    robot.set_joints(q + np.radians([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]), moving=True)
    assert tracker.measure(0.5).ok and tracker.readings_while_moving == 1
    robot.set_joints(q + np.radians([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))  # comes to rest there
    cell.clock.advance(0.2)
    assert tracker.measure(0.5).ok and tracker.readings_while_moving == 2  # moved 0.2 s into it
    cell.clock.advance(1.0)
    robot.set_joints(robot.joints_rad)  # the same joints again: no motion
    assert tracker.measure(0.5).ok and tracker.readings_while_moving == 2


#: a straight line near a wrist singularity, from a UR5e dry-run (`robcal init` from home
#: (0, -85, 80, -85, -90, 0)°, tcp[4] → tcp[5]): the joints at its start and on its target
_NEAR_SINGULAR_START = [-0.29846328400246813, -1.2465497633745097, 0.9641733412285874,
                        -0.23984065366819224, -0.5336827272411746, -1.316988918154665]
_NEAR_SINGULAR_END = [0.0022165159379210486, -1.4950187379504083, 2.047941564888584,
                      -2.59873793112782, -2.673513072582645, -0.3063976192788328]


def test_a_starved_iteration_does_not_change_the_branch_a_linear_move_ends_in() -> None:
    """At time scale 100 an iteration 20 ms late advances 2 s of robot time (the whole move
    here): the arm must still follow the line, not jump to the IK branch nearest its start."""
    ends = []
    for ticks in ([0.002], [0.2], [2.0], [5.0], list(0.002 * np.random.default_rng(5).integers(1, 1500, 23))):
        c = UrController(Cell.default(seed=3, robot="ur5e"), UrControllerConfig(host="auto"))
        c.cell.robot.set_joints(_NEAR_SINGULAR_START)
        c.start_move("movel", c.tcp_pose(np.array(_NEAR_SINGULAR_END)), 0.25, 1.2, is_async=False)
        i = 0
        while c.move is not None and i < 100_000:
            c._motion_tick(ticks[i % len(ticks)])
            i += 1
        assert c.move is None and not c.errors, c.errors
        ends.append(c.cell.robot.joints_rad)
    for q in ends:
        np.testing.assert_array_equal(q, ends[0])
    np.testing.assert_allclose(ends[0], _NEAR_SINGULAR_END, atol=1e-6)  # the branch along the line
