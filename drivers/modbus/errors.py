"""The Modbus exception answers as typed errors, and the error of a move the link cut.

An exception code (01, 02, 03, 04, 06, ...) becomes the class of :data:`EXCEPTION_CLASS` (or
:class:`ModbusExceptionError`), whose message the driver writes with the values, the table, the
addresses and the profile of the request.
"""

from __future__ import annotations

from robcal.errors import ConnectionLostError, DeviceError, RobotFaultError

EXCEPTION_TEXT = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                  4: "server device failure", 5: "acknowledge", 6: "server device busy",
                  8: "memory parity error", 10: "gateway path unavailable",
                  11: "gateway target device failed to respond"}


class ModbusExceptionError(DeviceError):
    """The controller answered a request with a Modbus exception. ``code`` is the exception
    code, ``what`` the values and registers of the request, ``profile`` the profile's name."""

    def __init__(self, message: str, *, code: int, what: str = "", profile: str = "") -> None:
        super().__init__(message, code=code, device="modbus")
        self.what = what
        self.profile = profile


class IllegalFunctionError(ModbusExceptionError):
    """01: the controller does not support this function code (a profile error)."""


class IllegalAddressError(ModbusExceptionError):
    """02: an address the controller does not serve, or may not be written (a profile error)."""


class IllegalValueError(ModbusExceptionError):
    """03: the controller refused a value (out of its range)."""


class DeviceFailureError(ModbusExceptionError, RobotFaultError):
    """04: the controller failed to perform the request."""


class DeviceBusyError(ModbusExceptionError):
    """06: still busy after ``busy_retry_s`` of retries."""


class MoveInterruptedError(ConnectionLostError):
    """The link failed while a move was in flight (dropped, reset, no reply, device gone). The
    driver commanded the stop as far as the link allowed and says which of :data:`STOP_OUTCOMES`
    holds; the move is not repeated: resume the run to re-issue it."""


EXCEPTION_CLASS: dict[int, type[ModbusExceptionError]] = {1: IllegalFunctionError, 2: IllegalAddressError,
                                                     3: IllegalValueError, 4: DeviceFailureError,
                                                     6: DeviceBusyError}
