"""The run configuration: strict, clear errors naming file, key and expectation."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from robcal.errors import ConfigError
from robcal.procedure.setup.config import load_config, parse_config

DATA = Path(__file__).parent / "procedure_data"


def _minimal() -> dict:
    return tomllib.loads((DATA / "minimal.toml").read_text())


def test_minimal_config_loads_with_units_converted() -> None:
    cfg = load_config(DATA / "minimal.toml")
    assert cfg.name == "minimal"
    assert cfg.tracker.driver == "geocom" and cfg.tracker.options == {"url": "socket://127.0.0.1:1"}
    # KUKA A=0, B=90, C=0: the flange z axis points along base +X
    np.testing.assert_allclose(cfg.procedure.home.rotation[:, 2], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(cfg.procedure.home.translation_mm, [1200.0, 0.0, 1000.0])
    assert len(cfg.procedure.tcp_poses) == 6 and len(cfg.procedure.sample_poses) == 5
    assert cfg.procedure.verify_generate is not None and cfg.procedure.verify_generate.count == 6
    assert cfg.safety.max_linear_speed_mm_s == 250.0
    assert math.isclose(cfg.solver.noise.sigma_mm, 0.02)
    assert len(cfg.sha256) == 64


def test_hash_ignores_layout_but_not_values(tmp_path: Path) -> None:
    text = (DATA / "minimal.toml").read_text()
    a = tmp_path / "a.toml"
    a.write_text("# a comment\n" + text)
    b = tmp_path / "b.toml"
    b.write_text(text.replace("axis_distance_mm = 300.0", "axis_distance_mm = 301.0"))
    base = load_config(DATA / "minimal.toml").sha256
    assert load_config(a).sha256 == base
    assert load_config(b).sha256 != base


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["safety"].update(max_step=3),
         r"\[safety\]\.max_step: unknown key \(known keys here: .*max_step_mm"),
        (lambda d: d["procedure"].update(axis_distance_mm="far"),
         r"\[procedure\]\.axis_distance_mm: expected a finite number > 0, got 'far'"),
        (lambda d: d["procedure"].update(axis_distance_mm=-5.0),
         r"\[procedure\]\.axis_distance_mm: expected a number > 0"),
        (lambda d: d["procedure"]["tcp_poses"].__setitem__(1, [1, 2, 3]),
         r"\[procedure\]\.tcp_poses\[1\]: expected a list of 6 finite numbers"),
        (lambda d: d["solver"].update(method="magic"),
         r"\[solver\]\.method: expected one of 'optimal', 'cayley', 'kabsch', got 'magic'"),
        (lambda d: d.pop("robot"), r"cell\.toml: \[robot\]: missing \(a table is required\)"),
        (lambda d: d["robot"].update(speed_mm_s=900.0), r"\[robot\]\.speed_mm_s: expected <= \[safety\]"),
        (lambda d: d.update(extra={}), r"cell\.toml: extra: unknown key"),
        (lambda d: d["procedure"].pop("sample_poses"), r"sample_poses .* or sample_generate"),
    ],
)
def test_bad_values_name_file_key_and_expectation(mutate, message) -> None:
    d = _minimal()
    mutate(d)
    with pytest.raises(ConfigError, match=message) as err:
        parse_config(d, file="cell.toml")
    assert str(err.value).startswith("cell.toml")


def test_unreadable_and_invalid_toml_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\ndriver = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_config(bad)


def test_hash_leaves_out_only_the_scheduled_mock_faults() -> None:
    d = _minimal()
    d["mock"] = {"seed": 1}
    base = parse_config(d).sha256
    d["mock"]["faults"] = [{"target": "robot", "kind": "controller_stop", "at_s": 5.0}]
    assert parse_config(d).sha256 == base
    d["mock"]["seed"] = 2
    assert parse_config(d).sha256 != base
