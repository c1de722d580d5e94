"""An unknown key in any section of a run configuration is refused the same way (issue 22 item
17): the file, the key's line, the table and key, and the complete list of the keys that table
takes — also in the newer sections ([procedure.kinematics], [check], [cell], [mock.modbus], the
Modbus / UR / CAN driver options), which used to name neither the line nor every valid key."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from robcal.errors import ConfigError
from robcal.procedure.setup.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def fields(path: str) -> list[str]:
    module, _, name = path.partition(":")
    import importlib

    return [f.name for f in dataclasses.fields(getattr(importlib.import_module(module), name))]


MONUMENTS = ["", "[cell.monuments]", "M1 = [0.0, 0.0, 0.0]", "M2 = [1000.0, 0.0, 0.0]",
             "M3 = [0.0, 1000.0, 0.0]"]

PIPER = ["[robot.options]", 'interface = "virtual"', 'channel = "unused"']

# (config, section, lines to add at the end when the config has no such section, the complete
# list of keys the section takes)
CASES = [
    ("kr16_geocom_kinematics_dryrun.toml", "procedure.kinematics", None,
     ["count", "info_threshold", "poses", "region_max_mm", "region_min_mm", "seed", "target_base_arcsec",
      "target_base_mm", "target_gain", "tilt_deg", "turn_deg"]),
    ("kr16_modbus_dryrun.toml", "check", ["[check]"], ["alpha", "iso9283"]),
    ("kr16_modbus_dryrun.toml", "check.iso9283", ["[check.iso9283]"],
     ["centre", "cube_side_mm", "cycles"]),
    ("kr16_modbus_dryrun.toml", "cell", ["[cell]", *MONUMENTS],
     ["base_in_cell_approx", "monument_sigma_mm", "monuments", "search_radius_mm"]),
    ("kr16_modbus_dryrun.toml", "safety", None,
     ["box_max_mm", "box_min_mm", "joint_limits_deg", "max_angular_speed_deg_s",
      "max_joint_accel_deg_s2", "max_joint_speed_deg_s", "max_linear_speed_mm_s", "max_step_mm"]),
    ("kr16_modbus_dryrun.toml", "mock.modbus", None,
     ["angular_speed_deg_s", "busy_rate", "default_speed_mm_s", "device_id", "host", "latency_ms",
      "port", "profile"]),
    ("kr16_modbus_dryrun.toml", "robot.options", None, fields("robcal.drivers.modbus.driver:ModbusOptions")),
    ("ur5e_t2sa_dryrun.toml", "robot.options", None, fields("robcal.drivers.ur_rtde.driver:UrRtdeOptions")),
    ("kr16_cia402_dryrun.toml", "robot.options", None,
     fields("robcal.drivers.cia402_can.driver:Cia402Options")),
    ("kr16_cia402_dryrun.toml", "robot.options#piper", PIPER,
     fields("robcal.drivers.piper_can.driver:PiperOptions")),
]


def with_unknown_key(tmp_path: Path, name: str, section: str, add: list[str] | None) -> tuple[Path, int]:
    lines = (CONFIGS / name).read_text().splitlines()
    if section == "robot.options#piper":  # the CiA 402 cell's arm played by a PiPER driver
        start = lines.index("[robot.options]")
        end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("["))
        lines[start:end] = PIPER
        lines[lines.index('driver = "cia402-can"')] = 'driver = "piper-can"'
        section = "robot.options"
    header = next((i for i, x in enumerate(lines) if re.match(rf"\[{re.escape(section)}\]", x)), None)
    if header is None:
        assert add is not None
        lines += ["", *add]
        header = len(lines) - len(add)
    lines.insert(header + 1, "bogus_key = 1")
    path = tmp_path / f"{section}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path, header + 2  # 1-based line of the bogus key


def refusal(path: Path) -> str:
    """Everything a dry-run checks before the first move: the configuration, the drivers'
    options, the mocks' tables."""
    from robcal.mocks.serve import start_all
    from robcal.procedure.run.session import refuse_devices

    with pytest.raises(ConfigError) as exc:
        cfg = load_config(path)
        refuse_devices(cfg)
        ms = start_all(cfg.mock, tracker_driver=cfg.tracker.driver, robot_driver=cfg.robot.driver,
                       tracker_options=dict(cfg.tracker.options),
                       robot_options=dict(cfg.robot.options), file=cfg.path, loopback=True)
        ms.close()
    return str(exc.value)


@pytest.mark.parametrize(("name", "section", "add", "known"), CASES,
                         ids=[f"{c[1]}-{c[0]}" for c in CASES])
def test_an_unknown_key_is_named_with_its_file_line_and_every_known_key(
        tmp_path: Path, name: str, section: str, add: list[str] | None, known: list[str]) -> None:
    path, line = with_unknown_key(tmp_path, name, section, add)
    msg = refusal(path)
    table = section.split("#")[0]
    head = f"{path}:{line}: [{table}].bogus_key: unknown "
    assert msg.startswith(head), msg
    listed = re.search(r"\(known keys here: ([^)]*)\)$", msg)
    assert listed, msg
    assert listed.group(1).split(", ") == sorted(known), msg
