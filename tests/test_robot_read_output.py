"""``robcal robot read`` prints a driver's mapped values without losing digits (issue 22 item
17): 1234.567 mm was printed as 1234.57 (``:g``, 6 significant digits)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from robcal.drivers.robot import Capabilities, RobotStatus
from robcal.geometry import Pose


class _Robot:
    capabilities = Capabilities(cartesian_moves=True, joint_moves=False, streaming=False,
                                native_rotation="x", pose_resolution_mm=0.001,
                                angle_resolution_rad=1e-5, joint_resolution_rad=1e-5,
                                measured_pose=True, measured_joints=False)

    def __enter__(self) -> _Robot:
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def read_pose(self) -> Any:
        class _P:
            base_from_flange = Pose(np.eye(3), np.array([1234.567, 0.0, 1000.0]))
        return _P()

    def read_joints(self) -> Any:
        raise NotImplementedError

    def read_pose_and_joints(self) -> Any:  # no joints: robot read falls back to the pose alone
        raise NotImplementedError

    def status(self) -> RobotStatus:
        return RobotStatus(enabled=True, moving=False, error=False)

    def read_state(self) -> dict[str, Any]:
        # a scaled int32 register (1234567 × 0.001) and a float32 pair, as the Modbus codec decodes them
        return {"pose_x": 1234567 * 0.001, "pose_a": float(np.float32(-179.98765)),
                "big": 98765432.1, "map_version": 1, "busy": False}


def test_values_keep_their_digits(monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    import robcal.drivers.registry as registry
    from robcal.cli import main

    monkeypatch.setattr(registry, "open_robot", lambda *a, **k: _Robot())
    assert main(["robot", "read", "--driver", "modbus"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("values: "))
    values = dict(kv.split("=", 1) for kv in line[len("values: "):].split(", "))
    assert values["pose_x"] == "1234.567"  # not 1234.57, not 1234.5670000000002
    assert values["big"] == "98765432.1" and values["map_version"] == "1" and values["busy"] == "False"
    assert math.isclose(float(values["pose_a"]), float(np.float32(-179.98765)), rel_tol=1e-12)
