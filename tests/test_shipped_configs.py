"""The shipped configs that add to the KUKA RSI dry-run (the generated poses, the kinematic
identification) run end to end as shipped (tests/test_dryrun_e2e.py; the kinematics one in its busy
run, tests/test_kuka_rsi_busy_kinematics.py); their [robot] link and [mock.kuka_rsi] controller are
the shipped RSI dry-run's (tests/test_kuka_rsi_busy_e2e.py), and their speed limits no looser.
tests/cli_runs.through_modbus (the same file with the robot through Modbus, for a test of what does
not depend on the robot's link) must swap only the link and the cell's clock."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RSI = ROOT / "configs" / "kr16_geocom_dryrun.toml"
SWAPPED = ["kr16_geocom_generated_dryrun.toml", "kr16_geocom_kinematics_dryrun.toml"]


def _load(path: Path) -> dict:
    with open(path, "rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize("name", SWAPPED)
def test_the_rsi_parts_of_a_config_run_through_modbus_are_the_busy_tested_ones(name: str) -> None:
    ref, cfg = _load(RSI), _load(ROOT / "configs" / name)
    assert cfg["robot"]["driver"] == ref["robot"]["driver"] == "kuka-rsi"
    assert cfg["robot"]["options"] == ref["robot"]["options"]
    assert cfg["mock"]["kuka_rsi"] == ref["mock"]["kuka_rsi"]
    assert cfg["mock"]["robot"] == ref["mock"]["robot"] and cfg["mock"]["truth"] == ref["mock"]["truth"]
    # the speed limits RSI needs (a held cycle absorbed) are not looser than the tested file's
    assert cfg["safety"].get("max_joint_speed_deg_s", 30.0) <= 50.0


def test_through_modbus_swaps_only_the_link(tmp_path: Path) -> None:
    from cli_runs import THROUGH_MODBUS_TIME_SCALE, through_modbus

    for name in SWAPPED:
        src = _load(ROOT / "configs" / name)
        out = _load(through_modbus(tmp_path, ROOT / "configs" / name, name))
        assert out["robot"]["driver"] == "modbus" and out["robot"]["options"]["profile"] == "robcal-mailbox"
        assert "kuka_rsi" not in out["mock"] and "modbus" in out["mock"]
        for key in ("run", "tracker", "safety", "procedure", "solver"):
            assert out[key] == src[key], key
        assert {k: v for k, v in out["robot"].items() if k not in ("driver", "options")} == \
            {k: v for k, v in src["robot"].items() if k not in ("driver", "options")}
        # and the cell's clock, to the Modbus mock's fastest (a faster wall clock, the same cell)
        assert out["mock"]["time_scale"] == THROUGH_MODBUS_TIME_SCALE > src["mock"]["time_scale"]
        assert {k: v for k, v in out["mock"].items() if k not in ("modbus", "time_scale")} == \
            {k: v for k, v in src["mock"].items() if k not in ("kuka_rsi", "time_scale")}
