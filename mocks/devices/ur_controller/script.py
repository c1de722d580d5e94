"""The UR mock's script port (30003) and the control script it emulates.

**The port** (:class:`ScriptPort`, a device of the shared line server): a received
``def NAME():`` … ``end`` program (the final ``end`` at column 0) replaces the running one, as a
real controller's does; one line outside a program is a statement (logged, not emulated); text
that never completes a program within ``MAX_PROGRAM_CHARS`` is not a program and closes the
connection (memory stays bounded).

**The control script** (:class:`ControlScript`): the program ``rtde_control`` — the script
``ur_rtde`` uploads — is checked against the protocol this mock emulates (:mod:`.contract`) and
then *emulated*: its main loop reads the command id from ``input_int_register_0`` (+ the injected
offset), runs the command, writes the ready/done handshake to ``output_int_register_0``, results
to ``output_int_register_1`` and ``output_double_register_0..5`` and the async progress word to
``output_int_register_2``. The commands served are those of :data:`.contract.COMMANDS`; any other
id is logged as an error and stops the program (a URScript runtime error), never a silent
success.

The controller (:class:`~robcal.mocks.devices.ur_controller.controller.UrController`) owns the
state (program state, the arm, the move); both classes act on it under its lock.
"""

from __future__ import annotations

import logging
import re
from typing import TYPE_CHECKING, Any

import numpy as np

from robcal.errors import UnreachableError
from robcal.geometry import Pose
from robcal.mocks.devices._serving import Link
from robcal.mocks.devices.ur_controller import contract
from robcal.mocks.devices.ur_controller.states import (
    ROBOT_MODE_RUNNING,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    SAFETY_BIT_ESTOP,
    SAFETY_BIT_PROTECTIVE,
)

if TYPE_CHECKING:
    from robcal.mocks.devices.ur_controller.controller import UrController

log = logging.getLogger(__name__)

#: Bounds on what a client may send without an end: a control script is tens of kB. More is
#: garbage, and the connection is closed (memory stays bounded).
MAX_PROGRAM_CHARS = 4_000_000


_PROGRAM_HEAD = re.compile(r"(def|sec)\s+\w+\s*\(")
_PROGRAM_END = re.compile(r"end[ \t]*")


class _Pending:
    """The lines of a program not yet ended, and their length."""

    __slots__ = ("lines", "size")

    def __init__(self, first: str) -> None:
        self.lines = [first]
        self.size = len(first) + 1


class ScriptPort:
    """The script port's side of the line protocol: per connection, a ``def NAME():`` (or
    ``sec``) line opens a program that the next ``end`` at column 0 closes; any other line is one
    statement. Leading white space before a program or statement is not part of it."""

    def __init__(self, ctl: UrController) -> None:
        self.ctl = ctl
        self._pending: dict[int, _Pending] = {}  # id(link) → the program it is sending

    def disconnected(self, link: Link) -> None:
        self._pending.pop(id(link), None)

    def handle(self, raw: bytes, link: Link) -> None:
        line = raw.decode("utf-8", "replace")
        pending = self._pending.get(id(link))
        if pending is None:
            text = line.lstrip()
            if not text:
                return
            if _PROGRAM_HEAD.match(text):
                self._pending[id(link)] = _Pending(text)
                return
            program = text  # a statement
        else:
            pending.lines.append(line)
            pending.size += len(line) + 1
            if pending.size > MAX_PROGRAM_CHARS:  # no program end in sight: not a program
                log.error("mock UR: %d characters on the script port without a complete "
                          "program; connection closed", pending.size)
                del self._pending[id(link)]
                link.close()
                return
            if not _PROGRAM_END.fullmatch(line):
                return
            del self._pending[id(link)]
            program = "\n".join(pending.lines) + "\n"
        if not self.ctl.script.receive(program):
            link.close()


class ControlScript:
    """The programs the controller receives, and the emulated ``rtde_control`` running."""

    def __init__(self, ctl: UrController) -> None:
        self.ctl = ctl
        self.reg_offset_int = 0
        self.reg_offset_float = 0
        self.executing_cmd = False
        self.blocked: str | None = None  # "move" | "stop": the script waits inside movel/stopl
        self._async_wr = 0
        self._async_id = 0
        self._program_start_at: float | None = None
        self._pending_program: tuple[str, str] | None = None
        # logs for tests and the contract
        self.command_log: list[int] = []
        self.unknown_commands: list[int] = []
        self.contract_problems: list[str] = []
        self.scripts: list[dict[str, Any]] = []
        self.last_program = ""

    # ---- programs --------------------------------------------------------------------------
    def receive(self, text: str) -> bool:
        """A program (or statement) from the script port; False: close that connection."""
        ctl = self.ctl
        m = re.match(r"\s*def\s+(\w+)\s*\(\s*\)\s*:", text)
        name = m.group(1) if m else "<statement>"
        with ctl.lock:
            rec: dict[str, Any] = {"name": name, "bytes": len(text.encode()), "t": ctl.t,
                                   "accepted": False}
            self.last_program = text
            self.scripts.append(rec)
            fault = ctl.cell.faults.hit("robot", "refuse_script")
            if fault is not None or not ctl.remote_control:
                why = "injected fault" if fault is not None else "the robot is in local control"
                log.error("mock UR: program %s refused (%s)", name, why)
                rec["refused"] = why
                return not (fault is not None and fault.params.get("variant") == "close")
            if m is None:
                log.error("mock UR: a script statement outside a program is not emulated: %r", text[:80])
                return True
            if name == "rtde_control":
                problems = contract.check_control_script(text)
                rec["contract_problems"] = problems
                if problems:
                    self.contract_problems.extend(problems)
                    for p in problems:
                        log.error("mock UR: control script contract: %s", p)
                    if ctl.config.strict_contract:
                        return True
            else:
                log.error("mock UR: program %s is not emulated (only ur_rtde's rtde_control); "
                          "it runs, doing nothing, until it is stopped", name)
            rec["accepted"] = True
            # a new program replaces the running one
            ctl.halt_motion()
            ctl.move = None
            ctl.end_program(RUNTIME_STOPPED, f"replaced by {name}")
            self._pending_program = (name, text)
            self._program_start_at = ctl.t + ctl.config.program_start_s
        return True

    def start_program(self, name: str, text: str) -> None:
        ctl = self.ctl
        if ctl.safety_bits & ((1 << SAFETY_BIT_PROTECTIVE) | (1 << SAFETY_BIT_ESTOP)) \
                or ctl.robot_mode != ROBOT_MODE_RUNNING:
            log.error("mock UR: program %s cannot start: robot not ready (safety bits %#x, mode %d)",
                      name, ctl.safety_bits, ctl.robot_mode)
            return
        ctl.program_name = name
        ctl.loaded_program = f"/programs/{name}.urp"
        if name != "rtde_control":
            ctl.program_kind = "other"
            ctl.runtime_state = RUNTIME_PLAYING
            return
        offs = contract.register_offsets(text)
        self.reg_offset_int = offs.get("int", 0)
        self.reg_offset_float = offs.get("float", 0)
        ctl.program_kind = "rtde_control"
        self.executing_cmd = False
        self.blocked = None
        self._async_wr = 0
        self._async_id = 0
        self.signal_async(-1)  # reset_async_progress()
        self.ready()
        ctl.runtime_state = RUNTIME_PLAYING
        log.info("mock UR: control script running (register offsets int %d, float %d)",
                 self.reg_offset_int, self.reg_offset_float)

    def ended(self) -> None:
        """The program ended or paused: the script waits in no move and runs no command."""
        self.blocked = None
        self.executing_cmd = False

    # ---- registers -----------------------------------------------------------------------------
    def _in_int(self, i: int) -> int:
        return int(self.ctl.inputs.get(f"input_int_register_{i + self.reg_offset_int}", 0))

    def _in_double(self, i: int) -> float:
        return float(self.ctl.inputs.get(f"input_double_register_{i + self.reg_offset_float}", 0.0))

    def _in_doubles(self, i: int, n: int = 6) -> list[float]:
        return [self._in_double(i + k) for k in range(n)]

    def _set_out_int(self, i: int, v: int) -> None:
        self.ctl.out_int[i + self.reg_offset_int] = int(v)

    def _set_out_doubles(self, i: int, vals: Any) -> None:
        for k, v in enumerate(vals):
            self.ctl.out_double[i + k + self.reg_offset_float] = float(v)

    def ready(self) -> None:
        self._set_out_int(0, 1)

    def done(self) -> None:
        self._set_out_int(0, 2)

    def signal_async(self, value: int) -> None:
        self._async_wr = 0 if self._async_wr >= 127 else self._async_wr + 1
        if value == 0:
            self._async_id = 0 if self._async_id >= 127 else self._async_id + 1
        reg = self._async_wr * 65536 + self._async_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._set_out_int(2, reg)

    # ---- the main loop, one controller cycle ---------------------------------------------------
    def tick(self) -> None:
        ctl = self.ctl
        if self._pending_program is not None and self._program_start_at is not None \
                and ctl.t >= self._program_start_at:
            name, text = self._pending_program
            self._pending_program = None
            self.start_program(name, text)
        if ctl.runtime_state != RUNTIME_PLAYING or ctl.program_kind != "rtde_control":
            return
        if self.blocked is not None:
            return  # inside a sync movel/movej/stopl
        cmd = self._in_int(0)
        if cmd in contract.REALTIME:
            self._unknown(cmd)
        elif cmd == 0:
            self.executing_cmd = False
            self.ready()
        elif not self.executing_cmd:
            self.executing_cmd = True
            self.command_log.append(cmd)
            self._process(cmd)

    def _unknown(self, cmd: int) -> None:
        self.unknown_commands.append(cmd)
        self.ctl.runtime_error(f"command {cmd} is not emulated by this mock "
                               f"(it serves {sorted(contract.COMMANDS)})")

    def _process(self, cmd: int) -> None:
        ctl = self.ctl
        if cmd not in contract.COMMANDS:
            self._unknown(cmd)
            return
        name = contract.COMMANDS[cmd][0]
        log.debug("mock UR: command %d (%s)", cmd, name)
        if cmd in (1, 2, 3, 4):
            ctl.start_move(name, self._in_doubles(0), self._in_double(6), self._in_double(7),
                           self._in_int(1) == 1)
            if ctl.runtime_state != RUNTIME_PLAYING or self.blocked is not None:
                return
        elif cmd in (33, 34):
            decel, is_async = self._in_double(0), self._in_int(1) == 1
            m = ctl.move
            if m is not None:
                if m.is_async:
                    self.signal_async(-1)
                    m.is_async = False
                m.profile.stop(m.t, max(decel, 1e-3))
                if is_async:
                    self.signal_async(0)
                    m.is_async = True
                else:
                    self.blocked = "stop"
                    return
        elif cmd == 29:
            ctl.tcp_offset = np.array(self._in_doubles(0))
        elif cmd == 17:
            ctl.payload_kg = self._in_double(0)
        elif cmd == 40:
            self._set_out_doubles(0, ctl.tcp_offset)
        elif cmd == 43:
            self._set_out_doubles(0, ctl.tcp_pose(ctl.cell.robot.joints_rad))
        elif cmd == 44:
            q, tcp = self._in_doubles(0), self._in_doubles(6)
            self._set_out_doubles(0, (ctl.kin.fk(q) @ Pose.from_ur(tcp)).to_ur())
        elif cmd in (46, 30):
            try:
                flange = Pose.from_ur(self._in_doubles(0)) @ Pose.from_ur(ctl.tcp_offset).inverse()
                seed = self._in_doubles(6) if cmd == 30 else ctl.cell.robot.joints_rad
                self._set_out_doubles(0, ctl.kin.ik(flange, seed))
            except UnreachableError as exc:
                ctl.runtime_error(f"get_inverse_kin: {exc}")
                return
        elif cmd == 47:
            steady = ctl.move is None and float(np.max(np.abs(ctl.qd))) < 1e-4
            self._set_out_int(1, 1 if steady else 0)
        elif cmd == 31:
            ctl.protective_stop("protective_stop() from the script")
        elif cmd == 255:
            log.info("mock UR: stop script received")
            ctl.halt_motion()
            ctl.move = None
            ctl.end_program(RUNTIME_STOPPED, "stop script")
            return
        if ctl.runtime_state == RUNTIME_PLAYING:
            self.done()
