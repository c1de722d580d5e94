"""``robcal solve`` refuses CSV input that would give a wrong result silently: rows with more
fields than the header (decimal commas, thousands separators), a degenerate tracker side, and
the other robcal format's file. Each error is one line naming the file and line."""

from __future__ import annotations

from pathlib import Path

import pytest

from robcal.cli import main

ROOT = Path(__file__).resolve().parent.parent
PAIRS = ROOT / "configs" / "examples" / "paper_table1_pairs.csv"
MEAS = ROOT / "configs" / "examples" / "example_measurements.csv"


def error(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    rc = main(args)
    _, err = capsys.readouterr()
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("robcal: error: "), err
    return lines[0]


def data_lines(path: Path) -> tuple[list[str], list[str]]:
    lines = path.read_text().splitlines()
    head = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if ln and not ln.startswith("#")]
    return head, body


def test_decimal_comma_file_is_refused_naming_the_line(tmp_path: Path, capsys) -> None:
    _, body = data_lines(PAIRS)
    header, rows = body[0], body[1:]
    # the same numbers written with decimal commas and ';'-free: "1555,4806,..." (what a German
    # spreadsheet export with ',' as separator does to "1555.4806")
    conv = [",".join(f.replace(".", ",") for f in row.split(",")[1:]) for row in rows]
    p = tmp_path / "comma.csv"
    p.write_text("\n".join([header.partition(",")[2], *conv]) + "\n")
    line = error(["solve", "--pairs", str(p)], capsys)
    assert f"{p}:2:" in line and "12 fields, the header has 6" in line and "decimal commas" in line


def test_a_thousands_separator_shifting_the_columns_is_refused(tmp_path: Path, capsys) -> None:
    _, body = data_lines(PAIRS)
    rows = body[1:]
    fields = rows[4].split(",")
    fields[1] = '1,409.4'  # unquoted: one more field on line 6 of the data
    rows[4] = ",".join(fields)
    p = tmp_path / "thousands.csv"
    p.write_text("\n".join([body[0], *rows]) + "\n")
    line = error(["solve", "--pairs", str(p)], capsys)
    assert f"{p}:6:" in line and "8 fields, the header has 7" in line and "1,409.4" in line


def test_identical_tracker_points_are_degenerate(tmp_path: Path, capsys) -> None:
    _, body = data_lines(PAIRS)
    rows = [",".join([*r.split(",")[:4], "100.0", "200.0", "300.0"]) for r in body[1:]]
    p = tmp_path / "same.csv"
    p.write_text("\n".join([body[0], *rows]) + "\n")
    line = error(["solve", "--pairs", str(p)], capsys)
    assert "tracker points" in line and "coincide" in line


def test_a_measurements_file_given_as_pairs_is_refused(capsys) -> None:
    line = error(["solve", "--pairs", str(MEAS)], capsys)
    assert str(MEAS) in line and "--measurements" in line


def test_a_pairs_file_given_as_measurements_says_so(capsys) -> None:
    line = error(["solve", "--measurements", str(PAIRS)], capsys)
    assert str(PAIRS) in line and "--pairs" in line


def test_a_nul_byte_is_an_error_naming_the_line(tmp_path: Path, capsys) -> None:
    _, body = data_lines(PAIRS)
    rows = body[1:]
    rows[2] = rows[2].replace(",", ",\x00", 1)
    p = tmp_path / "nul.csv"
    p.write_text("\n".join([body[0], *rows]) + "\n")
    line = error(["solve", "--pairs", str(p)], capsys)
    assert f"{p}:4:" in line
