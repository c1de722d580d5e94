"""The UR mock's dashboard server (port 29999), a device of the shared line server.

A welcome line, then one reply line per command line (``PolyscopeVersion``, ``get serial
number``, ``get robot model``, ``is in remote control``, ``running``, ``programState``,
``isProgramSaved``, ``get loaded program`` — all three name the loaded program by one path,
``/programs/NAME.urp``; ``No program loaded`` / ``STOPPED`` before any —, ``robotmode``,
``safetystatus``, ``safetymode``, ``stop``, ``play``, ``pause``, ``unlock protective stop``,
``close safety popup``, ``power on``, ``brake release``, ``quit``…; anything else "could not
understand"). ``quit`` closes the connection after its reply.

The controller (:class:`~robcal.mocks.devices.ur_controller.controller.UrController`) owns the
state; the commands read and change it under its lock.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from robcal.mocks.devices._serving import Link
from robcal.mocks.devices.ur_controller.states import (
    ROBOT_MODE_IDLE,
    ROBOT_MODE_NAMES,
    ROBOT_MODE_POWER_OFF,
    ROBOT_MODE_RUNNING,
    RUNTIME_NAMES,
    RUNTIME_PAUSED,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    SAFETY_BIT_ESTOP,
    SAFETY_BIT_NORMAL,
    SAFETY_MODE_NORMAL,
    SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_NAMES,
)

if TYPE_CHECKING:
    from robcal.mocks.devices.ur_controller.controller import UrController


class Dashboard:
    """The dashboard's side of the line protocol."""

    def __init__(self, ctl: UrController) -> None:
        self.ctl = ctl
        self.log: list[str] = []

    def connected(self, link: Link) -> None:
        link.send(b"Connected: Universal Robots Dashboard Server\n")

    def handle(self, line: bytes, link: Link) -> None:
        reply, close = self.command(line.decode("utf-8", "replace").strip())
        link.send(reply.encode() + b"\n")
        if close:
            link.close()

    def command(self, cmd: str) -> tuple[str, bool]:
        """(the reply line, close the connection after it)."""
        ctl = self.ctl
        with ctl.lock:
            self.log.append(cmd)
            low = cmd.lower()
            reply = self._query(low)
            if reply is not None:
                return reply, False
            if low == "quit":
                return "Disconnected", True
            reply = self._act(low)
            if reply is not None:
                return reply, False
            return f"could not understand: '{cmd}'", False

    def _query(self, low: str) -> str | None:
        """The commands that only read the state."""
        ctl = self.ctl
        v = ctl.versions
        running = ctl.runtime_state == RUNTIME_PLAYING
        loaded = ctl.loaded_program
        if low == "polyscopeversion":
            return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Jan 01 2024)"
        if low == "get serial number":
            return ctl.config.serial_number
        if low == "get robot model":
            return ctl.config.robot_model
        if low == "is in remote control":
            return "true" if ctl.remote_control else "false"
        if low == "running":
            return f"Program running: {'true' if running else 'false'}"
        if low == "programstate":
            state = RUNTIME_NAMES.get(ctl.runtime_state, "STOPPED")
            return f"{state} {loaded}" if loaded else "STOPPED"
        if low == "isprogramsaved":
            # the mock's programs are never edited on its pendant: always saved
            return f"true {loaded}" if loaded else "false"
        if low == "robotmode":
            return f"Robotmode: {ROBOT_MODE_NAMES.get(ctl.robot_mode, 'RUNNING')}"
        if low in ("safetystatus", "safetymode"):
            return f"{'Safetystatus' if low == 'safetystatus' else 'Safetymode'}: " \
                   f"{SAFETY_NAMES.get(ctl.safety_mode, 'NORMAL')}"
        if low == "get loaded program":
            return f"Loaded program: {loaded}" if loaded else "No program loaded"
        return None

    def _act(self, low: str) -> str | None:
        """The commands that change the state."""
        ctl = self.ctl
        if low == "stop":
            ctl.halt_motion()
            ctl.move = None
            ctl.end_program(RUNTIME_STOPPED, "dashboard stop")
            return "Stopped"
        if low == "pause":
            if ctl.runtime_state == RUNTIME_PLAYING:
                ctl.halt_motion()
                ctl.runtime_state = RUNTIME_PAUSED
                return "Pausing program"
            return "Failed to execute: pause"
        if low == "play":
            if ctl.runtime_state == RUNTIME_PAUSED and not ctl.safety_bits & 0b10000100:
                ctl.runtime_state = RUNTIME_PLAYING
                return "Starting program"
            return "Failed to execute: play"
        if low == "unlock protective stop":
            if ctl.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
                ctl.safety_mode = SAFETY_MODE_NORMAL
                ctl.safety_bits = 1 << SAFETY_BIT_NORMAL
                return "Protective stop releasing"
            return "Cannot unlock protective stop until 5s after occurrence. Always inspect " \
                   "cause of protective stop before unlocking"
        if low == "close safety popup":
            return "closing safety popup"
        if low == "close popup":
            return "closing popup"
        if low == "power on":
            if ctl.robot_mode == ROBOT_MODE_POWER_OFF and not ctl.safety_bits & (1 << SAFETY_BIT_ESTOP):
                ctl.robot_mode = ROBOT_MODE_IDLE
            return "Powering on"
        if low == "brake release":
            if ctl.robot_mode == ROBOT_MODE_IDLE:
                ctl.robot_mode = ROBOT_MODE_RUNNING
            return "Brake releasing"
        return None
