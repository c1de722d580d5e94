"""The one error hierarchy of robcal.

Every error robcal raises on purpose derives from :class:`RobcalError`, and where a builtin
exception fits, also from that builtin (so ``except TimeoutError`` keeps working). The command
line prints ``str(error)`` of a :class:`RobcalError` and exits non-zero: messages must name the
file, line, field or device and what was expected.

Exit codes (``exit_code``, the same for every command): 2 bad input (configuration, option,
data file, a target outside the safety envelope), 3 a device fault (a device answered with an
error, did not answer, dropped its link or broke its protocol: :class:`DeviceError` and its
robot and tracker faults, :class:`DeviceTimeoutError`, :class:`ConnectionLostError`,
:class:`ProtocolError`); ``robcal check`` adds 4 (recalibrate); an interrupted command exits
128 + the signal: 130 for Ctrl-C (SIGINT), 143 for SIGTERM.
"""


from __future__ import annotations

#: a device fault: the exit code of every error a device caused (not the input)
EXIT_DEVICE_FAULT = 3


class Terminated(KeyboardInterrupt):
    """SIGTERM, delivered as an interrupt to the main thread (a scheduler or systemd stopping a
    run or check): handled like Ctrl-C, exit 143 instead of 130."""

    signal_name = "SIGTERM"
    exit_code = 143


class RobcalError(Exception):
    """Root of every robcal error."""

    exit_code = 2


class ConfigError(RobcalError, ValueError):
    """A configuration file or option is wrong; the message names the file and key."""


class InputFileError(RobcalError, ValueError):
    """A data file (CSV, journal) is malformed; the message names the file, line and column."""


class SolverError(RobcalError, ValueError):
    """The numerical problem cannot be solved as posed."""


class DegenerateGeometryError(SolverError):
    """The measured geometry does not determine the unknowns (too few, collinear, too similar)."""


class SafetyError(RobcalError):
    """A motion target or speed lies outside the configured safety envelope; nothing was sent."""


class DeviceError(RobcalError):
    """The device answered with an error code. ``code`` is the device's own number."""

    exit_code = EXIT_DEVICE_FAULT

    def __init__(self, message: str, *, code: int | None = None, device: str = "") -> None:
        super().__init__(message)
        self.code = code
        self.device = device


class DeviceTimeoutError(RobcalError, TimeoutError):
    """The device did not answer within the deadline."""

    exit_code = EXIT_DEVICE_FAULT


class ConnectionLostError(RobcalError, ConnectionError):
    """The link to the device dropped or could not be opened."""

    exit_code = EXIT_DEVICE_FAULT


class ProtocolError(RobcalError):
    """Bytes on the wire did not follow the protocol. ``raw`` holds the offending frame."""

    exit_code = EXIT_DEVICE_FAULT

    def __init__(self, message: str, *, raw: bytes | str | None = None) -> None:
        super().__init__(message)
        self.raw = raw


class RobotFaultError(DeviceError):
    """The robot controller reports a fault or stop (e-stop, protective stop, RSI stopped)."""


class TrackerError(DeviceError):
    """Base of tracker-side measurement errors."""


class NoTargetError(TrackerError):
    """No reflector found or locked."""


class BeamBrokenError(TrackerError):
    """The beam was interrupted during the measurement; no point was taken."""


class BusyError(TrackerError):
    """The instrument is busy with another operation."""


class NotReadyError(TrackerError):
    """The instrument is not ready (warming up, asleep, not initialised)."""


class LicenceError(TrackerError):
    """The instrument lacks the licence or firmware for the requested function."""


class UnreachableError(SafetyError):
    """A pose cannot be reached by the arm (outside the workspace or joint limits)."""


class ProtectiveStopError(RobotFaultError):
    """The controller is in a protective stop (a collision, a safety limit, a stop input). The
    operator inspects the cause and unlocks it on the pendant; robcal never unlocks it."""


class EmergencyStopError(RobotFaultError):
    """An emergency stop is active (the arm is powered off)."""


class ProgramStoppedError(RobotFaultError):
    """The controller program robcal drives through stopped or paused (stopped on the pendant,
    a runtime error, or another program started)."""


class RemoteControlError(RobotFaultError):
    """The controller is in local control: it refuses commands from the network until the
    pendant is switched to remote control."""
