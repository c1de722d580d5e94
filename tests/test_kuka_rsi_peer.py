"""Issue 21 for kuka-rsi: the driver, unchanged, against a KUKA controller written from KUKA's
description of the RSI exchange (tests/peers/rsi_peer.py: standard library only, no robcal code,
in a process of its own). The happy path in both correction modes; the fault paths are in
tests/test_fault_contract.py (mock and peer)."""

from __future__ import annotations

import numpy as np
import pytest
from kuka_rsi_rig import offset
from rsi_peer_rig import PeerRig

from robcal.drivers.robot import pose_gap
from robcal.geometry import Pose


@pytest.fixture
def made(tmp_path):
    rigs: list[PeerRig] = []

    def make(**kw) -> PeerRig:
        r = PeerRig(tmp_path, **kw)
        rigs.append(r)
        return r
    try:
        yield make
    finally:
        for r in rigs:
            r.close()


def test_a_cartesian_move_lands_and_close_ends_rsi_with_stop(made) -> None:
    rig = made()
    robot = rig.robot
    started = rig.events("started")[0]
    start = robot.read_pose().base_from_flange
    np.testing.assert_allclose(start.to_kuka(), started["start_pose"], atol=1e-4)  # RIst as sent
    assert robot.stats().cycle_ms == pytest.approx(12.0)  # from the IPOC step (ms)
    target = offset(start, dx=40.0, dy=-15.0, dz=10.0)
    robot.move_linear(target, speed_mm_s=50.0)
    here = robot.read_pose().base_from_flange
    assert np.linalg.norm(here.translation_mm - target.translation_mm) <= 0.01  # arrive_tol_mm
    robot.close()
    # the peer's own account: Stop arrived with the correction at the target, and RSI ended
    stop = rig.events("stop")
    assert len(stop) == 1, rig.events()[-5:]
    np.testing.assert_allclose(stop[0]["correction"][:3], [40.0, -15.0, 10.0], atol=1e-3)
    np.testing.assert_allclose(stop[0]["correction"][3:], [0.0, 0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(stop[0]["pose"][:3], target.translation_mm, atol=1e-3)
    assert not rig.events("after_end")  # nothing more once RSI was over


def test_a_rotation_composes_about_the_base_axes_as_the_peer_reads_it(made) -> None:
    rig = made()
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    turn = Pose.from_kuka(0, 0, 0, 3.0, -2.0, 1.5).rotation  # R = Rz(A)·Ry(B)·Rx(C)
    target = Pose(turn @ start.rotation, start.translation_mm + np.array([5.0, 0.0, 0.0]))
    robot.move_linear(target, speed_mm_s=50.0)
    here = robot.read_pose().base_from_flange
    assert pose_gap(here, target)[1] <= 0.005  # arrive_tol_deg
    robot.close()
    np.testing.assert_allclose(rig.events("stop")[0]["correction"][3:], [3.0, -2.0, 1.5], atol=1e-3)


def test_a_joint_move_lands_on_the_axes(made) -> None:
    rig = made(correction="joint")
    robot = rig.robot
    q0 = robot.read_joints().joints_rad
    np.testing.assert_allclose(np.degrees(q0), rig.events("started")[0]["start_axes"], atol=1e-4)
    q1 = q0 + np.radians([4.0, -3.0, 2.0, 5.0, -4.0, 6.0])
    robot.move_joints(q1, speed_rad_s=0.3)
    assert np.degrees(np.max(np.abs(robot.read_joints().joints_rad - q1))) <= 0.005  # arrive_tol_deg
    robot.close()
    np.testing.assert_allclose(rig.events("stop")[0]["correction"], [4.0, -3.0, 2.0, 5.0, -4.0, 6.0],
                               atol=1e-3)


def test_the_peers_share_no_code_with_robcal_and_the_rsi_peer_only_the_standard_library() -> None:
    """A peer is independent only while it imports nothing of robcal or its mocks (issue 21)."""
    import ast
    import sys
    from pathlib import Path

    def imports(path: Path) -> set[str]:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and not n.level}
        return {n.split(".")[0] for n in names}
    peers = sorted((Path(__file__).parent / "peers").glob("*_peer.py"))
    assert len(peers) >= 3, peers
    for p in peers:
        assert not imports(p) & {"robcal", "mocks", "drivers", "procedure", "solver"}, p.name
    rsi = imports(Path(__file__).parent / "peers" / "rsi_peer.py") - {"__future__"}
    assert rsi and rsi <= set(sys.stdlib_module_names), rsi - set(sys.stdlib_module_names)
