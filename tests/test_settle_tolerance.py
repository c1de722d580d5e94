"""Tolerances follow the declared resolution (issue 21): no settle or arrival tolerance below
what a driver's Capabilities declare (resolution and standstill noise), for every back-end; a
config asking for less is refused naming the key and both numbers; ``robcal robot move`` takes
its settle tolerance from the driver, so a one-count encoder flicker never fails a landed move."""

from __future__ import annotations

import itertools
import math
import re
import time
from pathlib import Path

import pytest

from robcal.cli import main
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import Capabilities, check_tolerance
from robcal.errors import ConfigError
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.can.cia402_arm import Cia402ArmMock, axes_from
from robcal.procedure.run.session import build_devices, refuse_devices
from robcal.procedure.setup.config import load_config

ROOT = Path(__file__).resolve().parents[1]
_channels = itertools.count()
CPR = [2.0**20] * 6


def options(channel: str) -> dict:
    return {"interface": "virtual", "channel": channel, "model": "kr16_2", "counts_per_rev": CPR,
            "heartbeat_ms": 20}


def cli_options(channel: str) -> list[str]:
    out: list[str] = []
    for k, v in options(channel).items():
        out += ["--option", f"{k}={v!r}".replace(" ", "") if isinstance(v, list) else f"{k}={v}"]
    return out


@pytest.fixture
def rig():
    cell = Cell.default(seed=0, robot="kr16_2")
    cell.clock.time_scale = 20.0
    channel = f"tol{next(_channels)}-{time.monotonic_ns()}"
    mock = Cia402ArmMock(cell, axes_from({}, {}, 6, "t"),
                         {"interface": "virtual", "channel": channel}).start()
    try:
        yield cell, mock, channel
    finally:
        mock.stop()


def test_robot_move_lands_despite_a_one_count_flicker_at_standstill(rig, capsys) -> None:
    cell, mock, channel = rig
    mock.flicker_counts = 1                       # every drive's encoder toggles one count at rest
    x, y, z, a, b, c = cell.robot.flange_nominal().to_kuka()
    rc = main(["robot", "move", "--driver", "cia402-can", *cli_options(channel),
               "--pose", f"{x + 20},{y},{z - 10},{a},{b},{c}", "--speed", "100", "--json"])
    _, err = capsys.readouterr()
    assert rc == 0, err
    assert mock.flickers > 0                      # the reads did see the flicker


def test_the_cia402_driver_declares_its_one_count_resolution_and_flicker() -> None:
    caps = open_robot("cia402-can", options("unused")).capabilities
    assert caps.pose_resolution_mm == pytest.approx(0.0103, abs=5e-5)
    assert caps.standstill_noise_mm == pytest.approx(6 * caps.pose_resolution_mm)
    assert caps.min_ang_tol_rad() == pytest.approx(6 * 2 * math.pi / 2**20)


def _config(tmp_path: Path, src: str, **settle: float) -> Path:
    text = (ROOT / src).read_text()
    for key, value in settle.items():
        text, n = re.subn(rf"(?m)^{key} = [0-9.]+[^\n]*", f"{key} = {value}", text)
        assert n == 1, key
    p = tmp_path / "cfg.toml"
    p.write_text(text)
    return p


def test_a_settle_tolerance_below_the_resolution_is_refused_with_both_numbers(tmp_path: Path) -> None:
    cfg = load_config(_config(tmp_path, "configs/kr16_cia402_dryrun.toml", pos_tol_mm=0.005))
    _, robot = build_devices(cfg)
    with pytest.raises(ConfigError) as ei:
        refuse_devices(cfg, robot)
    msg = str(ei.value)
    assert "[procedure.settle].pos_tol_mm = 0.005 is below the cia402-can driver's declared resolution " \
           "0.0103 mm" in msg, msg
    assert "standstill noise 0.0615 mm" in msg and str(cfg.path) in msg


def test_an_angle_tolerance_below_the_noise_is_refused_in_degrees(tmp_path: Path) -> None:
    cfg = load_config(_config(tmp_path, "configs/kr16_cia402_dryrun.toml", ang_tol_deg=0.0005))
    _, robot = build_devices(cfg)
    with pytest.raises(ConfigError, match=r"\[procedure.settle\].ang_tol_deg = 0.0005 is below the "
                                          r"cia402-can driver's declared angle resolution 0.000343 deg"):
        refuse_devices(cfg, robot)


@pytest.mark.parametrize("src", ["configs/kr16_cia402_dryrun.toml", "configs/kr16_geocom_dryrun.toml",
                                 "configs/kr16_modbus_dryrun.toml", "configs/ur5e_t2sa_dryrun.toml",
                                 "tests/procedure_data/cia402_small.toml",
                                 "tests/procedure_data/modbus_small.toml",
                                 "tests/procedure_data/dryrun_small.toml"])
def test_the_shipped_configs_hold_the_rule(src: str) -> None:
    cfg = load_config(ROOT / src)
    try:
        _, robot = build_devices(cfg)
    except ConfigError as exc:  # a driver whose extra is not installed (ur_rtde)
        pytest.skip(str(exc))
    caps, st = robot.capabilities, cfg.procedure.settle
    # the rule, read here from what the driver declares: tolerances at or above its floor
    assert caps.calibration_refusal in (None, "")
    assert st.pos_tol_mm >= caps.min_pos_tol_mm() * (1 - 1e-9), (st.pos_tol_mm, caps.min_pos_tol_mm())
    assert st.ang_tol_rad >= caps.min_ang_tol_rad() * (1 - 1e-9), (st.ang_tol_rad, caps.min_ang_tol_rad())
    refuse_devices(cfg, robot)  # and the run's own refusal agrees: it raises nothing


def test_an_arrival_tolerance_below_the_resolution_is_refused_for_any_back_end() -> None:
    with pytest.raises(ConfigError, match=r"\[robot.options\].arrive_tol_mm = 0.0005 is below the "
                                          r"piper-can driver's declared resolution 0.001 mm"):
        open_robot("piper-can", {"interface": "virtual", "channel": "unused", "arrive_tol_mm": 0.0005},
                   where="[robot.options]")


def test_check_tolerance_defaults_the_noise_to_one_quantum_per_axis() -> None:
    caps = Capabilities(cartesian_moves=True, joint_moves=False, streaming=False, native_rotation="x",
                        pose_resolution_mm=0.01, angle_resolution_rad=1e-5, joint_resolution_rad=1e-5,
                        measured_pose=True, measured_joints=True)
    assert caps.min_pos_tol_mm() == pytest.approx(0.01 * math.sqrt(3))
    check_tolerance(caps, "x", "k", 0.0174)
    with pytest.raises(ConfigError, match=r"k = 0\.017 is below the x driver's declared resolution 0\.01 mm"):
        check_tolerance(caps, "x", "k", 0.017)
