"""The RTDE field table of the mock controller: every name a client may subscribe to or write,
its RTDE type, and from which controller version it exists.

Written from Universal Robots' "Real-Time Data Exchange (RTDE) Guide" (the controller's field
list with types; "introduced in" notes for the newer fields). Availability is a pair of minimum
versions, one for CB3 (3.x) and one for e-Series (5.x); ``None`` on a side means the field does
not exist there. A name the reported version does not have is answered ``NOT_FOUND`` in a
recipe, as a real controller does.

The byte layout follows the RTDE types (big-endian): DOUBLE 8, UINT64 8, INT32 4, UINT32 4,
UINT8 1, BOOL 1, VECTOR3D 3×8, VECTOR6D 6×8, VECTOR6INT32 6×4, VECTOR6UINT32 6×4.
"""

from __future__ import annotations

from dataclasses import dataclass

#: struct format of each RTDE type (without the byte-order prefix) and its element count
TYPE_FORMATS: dict[str, str] = {
    "DOUBLE": "d", "UINT64": "Q", "INT32": "i", "UINT32": "I", "UINT8": "B", "BOOL": "?",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}
TYPE_COUNT: dict[str, int] = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}

Since = tuple[tuple[int, int] | None, tuple[int, int] | None]
ALL: Since = ((3, 0), (5, 0))


@dataclass(frozen=True)
class Field:
    name: str
    type: str
    since: Since = ALL

    def available(self, major: int, minor: int) -> bool:
        need = self.since[0] if major <= 3 else self.since[1]
        return need is not None and (major, minor) >= need


def _table(rows: list[tuple[str, str, Since]]) -> dict[str, Field]:
    return {n: Field(n, t, s) for n, t, s in rows}


def _rows(names: str, typ: str, since: Since = ALL) -> list[tuple[str, str, Since]]:
    return [(n, typ, since) for n in names.split()]


_REG_LOW: Since = ((3, 4), (5, 0))
_REG_HIGH: Since = ((3, 9), (5, 3))

def _register_rows(direction: str) -> list[tuple[str, str, Since]]:
    """The general-purpose registers of one direction ("output" or "input"): int and double
    0-47 (0-23 since :data:`_REG_LOW`, 24-47 since :data:`_REG_HIGH`), then bits 64-127."""
    rows: list[tuple[str, str, Since]] = []
    for i in range(48):
        s = _REG_LOW if i < 24 else _REG_HIGH
        rows += [(f"{direction}_int_register_{i}", "INT32", s),
                 (f"{direction}_double_register_{i}", "DOUBLE", s)]
    rows += [(f"{direction}_bit_register_{i}", "BOOL", _REG_LOW) for i in range(64, 128)]
    return rows


_OUT_ROWS = [
    *_rows("timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
           "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
           "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
           "tool_analog_input0 tool_analog_input1 tool_output_current tool_temperature",
           "DOUBLE"),
    *_rows("euromap67_24V_voltage euromap67_24V_current", "DOUBLE"),
    *_rows("tcp_force_scalar", "DOUBLE", ((3, 5), (5, 0))),
    *_rows("target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
           "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
           "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage", "VECTOR6D"),
    ("actual_current_as_torque", "VECTOR6D", (None, (5, 23))),
    ("ft_raw_wrench", "VECTOR6D", (None, (5, 9))),
    ("payload", "DOUBLE", ((3, 11), (5, 5))),
    ("payload_cog", "VECTOR3D", ((3, 11), (5, 5))),
    ("payload_inertia", "VECTOR6D", ((3, 15), (5, 11))),
    *_rows("actual_tool_accelerometer", "VECTOR3D"),
    *_rows("elbow_position elbow_velocity", "VECTOR3D", ((3, 5), (5, 0))),
    *_rows("actual_digital_input_bits actual_digital_output_bits", "UINT64"),
    *_rows("robot_mode safety_mode tool_output_voltage", "INT32"),
    ("safety_status", "INT32", ((3, 10), (5, 4))),
    ("joint_mode", "VECTOR6INT32", ALL),
    *_rows("runtime_state robot_status_bits safety_status_bits analog_io_types "
           "euromap67_input_bits euromap67_output_bits tool_mode tool_analog_input_types", "UINT32"),
    ("script_control_line", "UINT32", ((3, 14), (5, 9))),
    *_rows("output_bit_registers0_to_31 output_bit_registers32_to_63", "UINT32", _REG_LOW),
    *_rows("tool_output_mode tool_digital_output0_mode tool_digital_output1_mode", "UINT8",
           ((3, 15), (5, 0))),
]
_OUT_ROWS += _register_rows("output")

_IN_ROWS = [
    ("speed_slider_mask", "UINT32", ALL),
    ("speed_slider_fraction", "DOUBLE", ALL),
    *_rows("standard_digital_output_mask standard_digital_output configurable_digital_output_mask "
           "configurable_digital_output tool_digital_output_mask tool_digital_output "
           "standard_analog_output_mask standard_analog_output_type", "UINT8"),
    *_rows("standard_analog_output_0 standard_analog_output_1", "DOUBLE"),
    *_rows("input_bit_registers0_to_31 input_bit_registers32_to_63", "UINT32", _REG_LOW),
    ("external_force_torque", "VECTOR6D", ((3, 14), (5, 9))),
]
_IN_ROWS += _register_rows("input")

#: fields a client can subscribe to (outputs: controller → client). The guide lets a client read
#: the input registers back as outputs too.
OUTPUTS: dict[str, Field] = _table(_OUT_ROWS)
#: fields a client can write (inputs: client → controller)
INPUTS: dict[str, Field] = _table(_IN_ROWS)
OUTPUTS.update({k: v for k, v in INPUTS.items() if k.startswith("input_")})


def zero_of(typ: str) -> object:
    n = TYPE_COUNT.get(typ)
    z: object = False if typ == "BOOL" else (0.0 if typ in ("DOUBLE",) or typ.endswith("D") else 0)
    return [z] * n if n else z
