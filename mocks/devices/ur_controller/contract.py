"""What the mock expects of the control script a client uploads (the *private* command protocol
of ``ur_rtde``'s ``rtde_control.script``), checked against the script actually received.

The register protocol is not UR's: it is defined by the URScript program ``ur_rtde`` uploads to
port 30003 (``def rtde_control():`` … ``end``). The mock emulates that program instead of
interpreting URScript, so it must know that the program it emulates is the one the client sent.
:func:`check_control_script` reads the uploaded text and reports every difference from the
protocol the mock implements: the register-offset injection lines, the handshake values
(``output_int_register_0`` = 1 ready, 2 done), the async progress register, the real-time
command list, and for each command the mock serves, its id, its first ``textmsg`` and the
argument registers it reads. A different ``ur_rtde`` release that renumbers a command or moves
an argument makes the list non-empty; the mock then refuses to run the script (``strict``) and
the contract tests fail, loudly, instead of the mock quietly serving the wrong protocol.
"""

from __future__ import annotations

import re

#: command id → (the name the mock uses, what the command's block must contain)
COMMANDS: dict[int, tuple[str, tuple[str, ...]]] = {
    1: ("movej", ('textmsg("movej")', "q_from_input_float_registers(0)", "read_input_float_reg(6)",
                  "read_input_float_reg(7)", "read_input_integer_reg(1)")),
    2: ("movej_ik", ('textmsg("movej_ik")', "pose_from_input_float_registers(0)",
                     "read_input_float_reg(6)", "read_input_float_reg(7)", "read_input_integer_reg(1)")),
    3: ("movel", ('textmsg("movel")', "pose_from_input_float_registers(0)", "read_input_float_reg(6)",
                  "read_input_float_reg(7)", "read_input_integer_reg(1)")),
    4: ("movel_fk", ('textmsg("movel_fk")', "q_from_input_float_registers(0)",
                     "read_input_float_reg(6)", "read_input_float_reg(7)", "read_input_integer_reg(1)")),
    17: ("set_payload", ('textmsg("set_payload")', "read_input_float_reg(0)")),
    29: ("set_tcp", ('textmsg("set_tcp")', "pose_from_input_float_registers(0)", "set_tcp(pose)")),
    30: ("get_inverse_kin_args", ('textmsg("get_inverse_kin_args")', "pose_from_input_float_registers(0)",
                                  "q_from_input_float_registers(6)", "q_to_output_float_registers(0, q)")),
    31: ("protective_stop", ('textmsg("protective_stop")',)),
    33: ("stopl", ('exec_stopl_stopj(cmd, "stopl',)),
    34: ("stopj", ('exec_stopl_stopj(cmd, "stopj',)),
    40: ("get_tcp_offset", ('textmsg("get_tcp_offset")', "pose_to_output_float_registers(0, tcp_offset)")),
    43: ("get_forward_kinematics_default", ('textmsg("get_forward_kinematics_default")',
                                            "pose_to_output_float_registers(0, forward_kin)")),
    44: ("get_forward_kinematics_args", ('textmsg("get_forward_kinematics_args")',
                                         "q_from_input_float_registers(0)",
                                         "pose_from_input_float_registers(6)",
                                         "pose_to_output_float_registers(0, forward_kin)")),
    46: ("get_inverse_kin_default", ('textmsg("get_inverse_kin_default")',
                                     "pose_from_input_float_registers(0)",
                                     "q_to_output_float_registers(0, q)")),
    47: ("is_steady", ('textmsg("is_steady")', "write_output_integer_reg(1, 1)",
                      "write_output_integer_reg(1, 0)")),
    255: ("stop_script", ('textmsg("Received stop script!")',)),
}

#: commands the script answers at once without the ready/done handshake (its main loop)
REALTIME = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})

#: text that must appear anywhere in the script, with what it means
GLOBAL_REQUIREMENTS: tuple[tuple[str, str], ...] = (
    ("def signal_ready():\n        write_output_integer_reg(0, 1)", "ready = 1 in output_int_register_0"),
    ("def signal_done_with_cmd():\n        write_output_integer_reg(0, 2)",
     "done = 2 in output_int_register_0"),
    ("write_output_integer_reg(2, reg_value)", "async progress word in output_int_register_2"),
    ("cmd = read_input_integer_reg(0)", "command id in input_int_register_0"),
    ("stop_thrd = run stop_thread()", "async stopl/stopj run in a thread"),
    ("move_thrd = run move_thread()", "async moves run in a thread"),
)

_OFFSET = re.compile(r"global reg_offset_(float|int) = # (?:float|int) register offset\n\s*(\d+)")
_REALTIME_LINE = re.compile(r"if (cmd == \d+(?: or cmd == \d+)*):\n\s*# for realtime commands")


def register_offsets(script: str) -> dict[str, int]:
    """The injected register offsets ({"float": n, "int": n}) found in ``script``."""
    return {kind: int(n) for kind, n in _OFFSET.findall(script)}


def command_block(script: str, cmd: int) -> str | None:
    """The text of the ``process_cmd`` branch for ``cmd`` (up to the next branch), or None."""
    m = re.search(rf"\n(\s*)(?:el)?if cmd == {cmd}:[^\n]*\n", script)
    if m is None:
        return None
    indent = m.group(1)
    nxt = re.compile(rf"\n{re.escape(indent)}(?:elif cmd == \d+|end\b|else:)")
    n = nxt.search(script, m.end() - 1)
    return script[m.end(): n.start() if n else len(script)]


def check_control_script(script: str) -> list[str]:
    """Differences between ``script`` and the protocol the mock implements (empty: it matches)."""
    problems: list[str] = []
    if not script.lstrip().startswith("def rtde_control():"):
        problems.append("the program is not 'def rtde_control():'")
    offs = register_offsets(script)
    for kind in ("float", "int"):
        if kind not in offs:
            problems.append(f"no '# {kind} register offset' injection line followed by a number")
    for text, meaning in GLOBAL_REQUIREMENTS:
        if text not in script:
            problems.append(f"missing {text!r} ({meaning})")
    m = _REALTIME_LINE.search(script)
    if m is None:
        problems.append("the main loop's real-time command list was not found")
    else:
        found = {int(v) for v in re.findall(r"cmd == (\d+)", m.group(1))}
        if found != REALTIME:
            problems.append(f"real-time commands are {sorted(found)}, the mock expects {sorted(REALTIME)}")
    for cmd, (name, needs) in COMMANDS.items():
        block = command_block(script, cmd)
        if block is None:
            problems.append(f"command {cmd} ({name}) has no branch in process_cmd")
            continue
        for text in needs:
            if text not in block:
                problems.append(f"command {cmd} ({name}): its branch lacks {text!r}")
    return problems
