"""The README's commands on every Python the package declares: the ``ur`` extra installs nothing
where ur-rtde has no wheel (CPython 3.13, non-x86_64), and a failed install stops scripts/test
and scripts/dry-run with pip's error instead of being swallowed."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parent.parent


def _env(python: str, machine: str = "x86_64") -> dict[str, str]:
    return {"python_version": python, "python_full_version": python + ".0", "platform_machine": machine,
            "implementation_name": "cpython", "sys_platform": "linux", "os_name": "posix",
            "platform_system": "Linux", "extra": ""}


def test_ur_extra_is_skipped_where_ur_rtde_has_no_wheel() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    (req,) = [Requirement(r) for r in project["optional-dependencies"]["ur"]]
    assert req.name == "ur-rtde" and str(req.specifier) == "==1.6.5"
    assert req.marker is not None
    assert req.marker.evaluate(_env("3.11")) and req.marker.evaluate(_env("3.12"))
    assert not req.marker.evaluate(_env("3.13"))
    assert not req.marker.evaluate(_env("3.11", "aarch64"))
    assert project["requires-python"] == ">=3.11"


@pytest.mark.parametrize("script", ["scripts/test", "scripts/dry-run"])
def test_install_failures_are_not_hidden(script: str) -> None:
    text = (ROOT / script).read_text()
    assert "|| true" not in text.replace(">/dev/null 2>&1 || true", "")  # only the pip self-upgrade may fail
    assert ". scripts/_pip.sh" in text


def test_a_failed_install_stops_with_pip_s_error(tmp_path: Path) -> None:
    venv = Path(sys.prefix)  # the venv running these tests; the install below fails before touching it
    missing = tmp_path / "no-such-project"
    script = f'set -euo pipefail; . scripts/_pip.sh; pip_install "{venv}" "{missing}"; echo "NOT REACHED"'
    r = subprocess.run(["bash", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={"PATH": "/usr/bin:/bin", "ROBCAL_PYTHON": sys.executable})
    assert r.returncode != 0
    assert "NOT REACHED" not in r.stdout
    assert str(missing) in r.stderr and "failed" in r.stderr


def test_an_interpreter_older_than_declared_is_refused(tmp_path: Path) -> None:
    fake = tmp_path / "python3"
    fake.write_text("#!/bin/sh\nexit 1\n")  # answers "no" to the version check, like a Python 3.10
    fake.chmod(0o755)
    r = subprocess.run(["bash", "-c", ". scripts/_pip.sh; echo NOT REACHED"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60, env={"PATH": "/usr/bin:/bin", "ROBCAL_PYTHON": str(fake)})
    assert r.returncode != 0 and "NOT REACHED" not in r.stdout
    assert ">= 3.11" in r.stderr and "ROBCAL_PYTHON" in r.stderr
