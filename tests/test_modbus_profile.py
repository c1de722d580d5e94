"""Modbus register profiles: the shipped ones load, bad ones are refused with file:line."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from robcal.drivers.modbus.profile import (
    load_profile,
    parse_profile,
    profile_path,
    read_plan,
    shipped_profiles,
)
from robcal.errors import ConfigError


def test_the_three_profiles_ship() -> None:
    assert {"robcal-mailbox", "igus-rebel", "ur-modbus"} <= set(shipped_profiles())


def test_mailbox_reads_state_in_one_request_and_is_fit_for_calibration() -> None:
    p = load_profile("robcal-mailbox")
    plan = read_plan(p, [p.pose, p.joints, ("busy", "in_position", "result", "error_code", "done_seq")])
    assert len(plan) == 1 and plan[0][0] == "holding" and plan[0][2] <= 125
    assert p.calibration_refusal() == ""
    assert p.pose_resolution_mm == pytest.approx(0.001)
    assert p.move is not None and p.move.trigger == "register" and p.move.done == "done_seq"


def test_igus_low_word_first_and_hundredths() -> None:
    p = load_profile("igus-rebel")
    x = p.values["x"]
    assert (x.table, x.address, x.type, x.word_order, x.scale, x.unit) == (
        "input", 130, "int32", "CDAB", 0.01, "mm")
    assert p.values["a"].unit == "deg" and p.values["a"].scale == 0.01
    assert p.error_codes[22] == "target out of range" and p.error_codes[23] == "wrist singularity"
    assert p.move is not None and p.move.trigger == "coil"
    assert p.calibration_refusal() == ""


def test_ur_modbus_is_read_only_and_refused_for_calibration() -> None:
    p = load_profile("ur-modbus")
    assert p.read_only and p.move is None
    assert p.pose_rotation == "rotvec"
    why = p.calibration_refusal()
    assert "too coarse for calibration" in why and "ur-rtde" in why and "robot read" in why


def write(tmp_path: Path, text: str) -> str:
    f = tmp_path / "p.toml"
    f.write_text(text)
    return str(f)


BASE = """[profile]
name = "t"
[defaults]
type = "int32"
[values.x]
address = 0
unit = "mm"
[values.y]
address = 2
unit = "mm"
[values.z]
address = 4
unit = "mm"
[values.a]
address = 6
unit = "deg"
[values.b]
address = 8
unit = "deg"
[values.c]
address = 10
unit = "deg"
[pose]
values = ["x", "y", "z", "a", "b", "c"]
"""


def test_minimal_profile_loads(tmp_path: Path) -> None:
    p = load_profile(write(tmp_path, BASE))
    assert p.name == "t" and p.pose_rotation == "abc"


def error_of(tmp_path: Path, text: str) -> str:
    with pytest.raises(ConfigError) as ei:
        load_profile(write(tmp_path, text))
    return str(ei.value)


def line_no(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_overlap_refused_with_file_and_line(tmp_path: Path) -> None:
    text = BASE.replace("address = 2\n", "address = 1\n")
    msg = error_of(tmp_path, text)
    assert re.match(rf".*p\.toml:{line_no(text, 'address = 1')}: \[values\.y\]\.address: ", msg)
    assert "overlaps 'x'" in msg


def test_unknown_type_refused(tmp_path: Path) -> None:
    text = BASE.replace('[values.c]\naddress = 10', '[values.c]\naddress = 10\ntype = "int24"')
    msg = error_of(tmp_path, text)
    assert f"p.toml:{line_no(text, 'int24')}: [values.c].type: expected one of" in msg


def test_unknown_key_unit_and_word_order_refused(tmp_path: Path) -> None:
    assert "unknown key" in error_of(tmp_path, BASE.replace("[values.x]\n", "[values.x]\nadress = 3\n"))
    assert "unknown unit 'inch'" in error_of(tmp_path, BASE.replace('unit = "mm"', 'unit = "inch"', 1))
    bad_order = BASE.replace("[defaults]\n", "[defaults]\nword_order = \"ACBD\"\n")
    assert "word_order" in error_of(tmp_path, bad_order)


def test_pose_that_does_not_fit_one_read_refused(tmp_path: Path) -> None:
    text = BASE.replace("[values.c]\naddress = 10", "[values.c]\naddress = 200")
    msg = error_of(tmp_path, text)
    assert "[pose].values" in msg and "one read request holds at most 125" in msg


def test_a_string_longer_than_one_read_refused(tmp_path: Path) -> None:
    text = BASE + '[values.text]\naddress = 300\ntype = "string"\nlength = 126\n'
    assert "126 registers do not fit one read request (at most 125)" in error_of(tmp_path, text)


def test_pose_across_tables_refused(tmp_path: Path) -> None:
    text = BASE.replace("[values.c]\naddress = 10", '[values.c]\ntable = "input"\naddress = 10')
    assert "span several tables" in error_of(tmp_path, text)


def test_undeclared_value_in_a_group_refused(tmp_path: Path) -> None:
    text = BASE.replace('"c"]', '"q"]')
    assert "value 'q' is not declared" in error_of(tmp_path, text)


def test_target_block_with_a_gap_refused(tmp_path: Path) -> None:
    targets = "".join(f'[values.t{n}]\naddress = {100 + 2 * i + (2 if i > 2 else 0)}\n'
                      f'unit = "{"mm" if i < 3 else "deg"}"\nwritable = true\n'
                      for i, n in enumerate("xyzabc"))
    text = BASE + targets + ('[values.go]\ntable = "coil"\naddress = 1\nwritable = true\n'
                             '[values.busy]\ntable = "discrete_input"\naddress = 1\n'
                             '[status]\nbusy = "busy"\n'
                             '[move]\ntarget = ["tx", "ty", "tz", "ta", "tb", "tc"]\n'
                             'trigger = "coil"\ntrigger_value = "go"\n')
    assert "leave gaps" in error_of(tmp_path, text)
    fixed = text.replace("address = 108", "address = 106").replace("address = 110", "address = 108")
    fixed = fixed.replace("address = 112", "address = 110")
    move = load_profile(write(tmp_path, fixed)).move
    assert move is not None  # the gap closed, the same [move] loads as written
    assert move.target == ("tx", "ty", "tz", "ta", "tb", "tc")
    assert (move.trigger, move.trigger_value) == ("coil", "go")
    assert move.block[:6] == move.target  # one contiguous FC16 block now


def test_read_only_table_cannot_be_written(tmp_path: Path) -> None:
    text = BASE.replace("[values.x]\n", '[values.x]\ntable = "input"\nwritable = true\n')
    assert "read-only in Modbus" in error_of(tmp_path, text)


def test_read_plan_never_splits_a_group(tmp_path: Path) -> None:
    text = BASE.replace('name = "t"', 'name = "t"\nmerge_gap = 200')
    for n, a in zip("xyzabc", (118, 120, 122, 124, 126, 128), strict=True):
        old = f"[values.{n}]\naddress = {2 * 'xyzabc'.index(n)}\n"
        text = text.replace(old, f"[values.{n}]\naddress = {a}\n")
    text += '[values.s]\naddress = 0\ntype = "uint16"\n'
    p = load_profile(write(tmp_path, text))
    assert p.values["c"].address == 128
    plan = read_plan(p, [("s",), p.pose])
    assert plan == [("holding", 0, 1, ["s"]), ("holding", 118, 12, list(p.pose))]
    near = read_plan(p, [("s",), ("x", "y")])
    assert near == [("holding", 0, 122, ["s", "x", "y"])]


def test_unknown_shipped_profile_names_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="robcal-mailbox"):
        profile_path("kuka-magic")


def test_parse_error_names_the_file() -> None:
    with pytest.raises(ConfigError, match=r"x\.toml: not valid TOML"):
        parse_profile("[profile\n", file="x.toml")


def test_shipped_modbus_configs_load() -> None:
    from robcal.procedure.setup.config import load_config, placeholders

    root = Path(__file__).resolve().parents[1] / "configs"
    dry = load_config(root / "kr16_modbus_dryrun.toml")
    assert dry.robot.driver == "modbus" and dry.robot.options["profile"] == "robcal-mailbox"
    site = root / "kr16_modbus_site.toml"
    assert load_config(site).robot.driver == "modbus"
    assert any("[robot.options].url" in p for p in placeholders(site))


TEXT = '[values.t]\naddress = 20\ntype = "string"\nlength = 2\nunit = "text"\n'


def test_string_byte_order_defaults_to_high_byte_first_and_igus_is_low_first(tmp_path: Path) -> None:
    """igus's manual gives its strings least significant byte first: the profile says so with
    the string's ``byte_order``; without it a string is high byte first, as before."""
    from robcal.drivers.modbus.codec import decode, encode

    plain = load_profile(write(tmp_path, BASE + TEXT)).values["t"]
    assert plain.byte_order == "high_first"
    assert encode(plain, "AB") == [0x4142, 0] and decode(plain, [0x4142, 0x4300]) == "ABC"
    low = load_profile(write(tmp_path, BASE + TEXT + 'byte_order = "low_first"\n')).values["t"]
    assert low.byte_order == "low_first"
    assert encode(low, "ABC") == [0x4241, 0x0043] and decode(low, [0x4241, 0x0043]) == "ABC"
    igus = load_profile("igus-rebel").values["error_text"]
    assert igus.type == "string" and igus.byte_order == "low_first"


def test_byte_order_is_for_strings_only(tmp_path: Path) -> None:
    on_int = BASE.replace('[values.x]\n', '[values.x]\nbyte_order = "low_first"\n')
    assert "byte_order" in error_of(tmp_path, on_int)
    assert "byte_order" in error_of(tmp_path, BASE + TEXT + 'byte_order = "middle"\n')
