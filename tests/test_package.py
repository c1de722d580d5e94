"""The installed package has the layout the user asked for and a working console script."""

from __future__ import annotations

import importlib
import importlib.util
import os
import shutil
import subprocess
import sys


def test_subpackages_live_under_robcal() -> None:
    for name in ("robcal.solver", "robcal.drivers", "robcal.procedure", "robcal.mocks"):
        assert importlib.import_module(name).__name__ == name


def test_no_generic_top_level_names_installed() -> None:
    for generic in ("solver", "drivers", "procedure", "mocks"):
        spec = importlib.util.find_spec(generic)
        assert spec is None or "site-packages" not in (spec.origin or ""), generic


def test_console_script_help_from_other_directory(tmp_path) -> None:
    exe = shutil.which("robcal") or os.path.join(os.path.dirname(sys.executable), "robcal")
    out = subprocess.run([exe, "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "laser tracker" in out.stdout
    out = subprocess.run([sys.executable, "-m", "robcal", "--version"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("robcal "), out.stderr


def test_unknown_driver_is_a_clear_error() -> None:
    import pytest

    from robcal.drivers.registry import resolve
    from robcal.errors import ConfigError

    with pytest.raises(ConfigError, match=r"unknown robot driver 'kuka-foo'; known: .*kuka-rsi"):
        resolve("robot", "kuka-foo")


def test_planned_robot_driver_is_a_clear_error() -> None:
    import pytest

    from robcal.drivers.registry import resolve
    from robcal.errors import ConfigError

    with pytest.raises(ConfigError, match=r"'kuka-kvp' is designed .* not implemented"):
        resolve("robot", "kuka-kvp")
