"""Every file robcal reads goes through one helper (robcal.tomlcheck.read_text / read_toml): a
missing file, one that is not UTF-8 text and (for TOML) one that is not TOML are one-line errors
naming the file and what it was to be, never a traceback."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from robcal.drivers.modbus.profile import load_profile
from robcal.drivers.t2sa import Dialect
from robcal.errors import ConfigError, InputFileError
from robcal.mocks.cell.world import Cell
from robcal.procedure.outputs.formats import load_calibration
from robcal.procedure.setup.config import load_config

# (reader, the error it raises, what the message calls the file, whether it is TOML)
READERS: dict[str, tuple[Callable[[Path], Any], type[Exception], str, bool]] = {
    "cell": (Cell.from_file, ConfigError, "the cell file", True),
    "config": (load_config, ConfigError, "the run configuration", True),
    "calibration": (load_calibration, InputFileError, "the calibration (a robcal result.json)", False),
    "t2sa dialect": (Dialect.from_file, ConfigError, "the T2SA dialect file", True),
    "modbus profile": (lambda p: load_profile(str(p)), ConfigError, "the Modbus profile", True),
}


@pytest.mark.parametrize("name", sorted(READERS))
def test_a_missing_file_is_named(tmp_path: Path, name: str) -> None:
    read, error, what, _ = READERS[name]
    missing = tmp_path / "missing.toml"
    with pytest.raises(error) as ei:
        read(missing)
    assert str(ei.value) == f"{missing}: cannot read {what}: No such file or directory"


@pytest.mark.parametrize("name", sorted(READERS))
def test_a_file_that_is_not_utf8_is_named(tmp_path: Path, name: str) -> None:
    read, error, what, _ = READERS[name]
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"# caf\xe9\n")
    with pytest.raises(error) as ei:
        read(bad)
    assert str(ei.value) == f"{bad}: not UTF-8 text at byte 5 (expected {what})"


@pytest.mark.parametrize("name", sorted(n for n, r in READERS.items() if r[3]))
def test_a_file_that_is_not_toml_is_named_with_its_line(tmp_path: Path, name: str) -> None:
    read, error, _, _ = READERS[name]
    bad = tmp_path / "bad.toml"
    bad.write_text("a = 1\n[table\n", encoding="utf-8")
    with pytest.raises(error, match=r"^" + str(bad).replace(".", r"\.") + r": not valid TOML: .*line 2"):
        read(bad)
