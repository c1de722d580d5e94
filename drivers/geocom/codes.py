"""GeoCOM return codes and their mapping to robcal's typed errors.

Sources: the TPS1200 GeoCOM manual and geocompy's ``gctypes.py`` (docs/references.md).
The manual's errata (AUT_LockIn listing 517, AUT_FineAdjust listing 8716) are accepted as
documented: both values map to the error the manual meant.
"""

from __future__ import annotations

from robcal.errors import (
    BeamBrokenError,
    BusyError,
    DeviceTimeoutError,
    LicenceError,
    NoTargetError,
    NotReadyError,
    ProtocolError,
    RobcalError,
    TrackerError,
)

NAMES: dict[int, str] = {
    0: "OK", 1: "UNDEFINED", 2: "IVPARAM", 3: "IVRESULT", 4: "FATAL", 5: "NOT_IMPL", 6: "TIME_OUT",
    7: "SET_INCOMPL", 8: "ABORT", 9: "NOMEMORY", 10: "NOTINIT", 12: "SHUT_DOWN", 13: "SYSBUSY",
    14: "HWFAILURE", 16: "LOW_POWER", 18: "BATT_EMPTY", 21: "OUT_OF_TEMP", 22: "INSTRUMENT_TILT",
    25: "SLEEP_MODE", 26: "NOTOK", 27: "NA", 28: "OVERFLOW", 29: "STOPPED",
    512: "ATA_NOT_READY", 513: "ATA_NO_RESULT", 514: "ATA_SEVERAL_TARGETS", 515: "ATA_BIG_SPOT",
    516: "ATA_BACKGROUND", 517: "ATA_NO_TARGETS", 518: "ATA_NOT_ACCURAT", 519: "ATA_SPOT_ON_EDGE",
    522: "ATA_BLOOMING", 523: "ATA_NOT_BUSY", 524: "ATA_STRANGE_LIGHT",
    769: "EDM_COMERR", 770: "EDM_NOSIGNAL", 775: "EDM_TIMEOUT", 776: "EDM_FLUKT_ERR", 786: "EDM_BUSY",
    818: "EDM_DISTRANGE_ERR", 819: "EDM_SIGNTONOISE_ERR", 820: "EDM_NOISEHIGH_ERR",
    823: "EDM_MULTRG_ERR", 829: "EDM_DIST_TOO_SHORT",
    1283: "TMC_NO_FULL_CORRECTION", 1284: "TMC_ACCURACY_GUARANTEE", 1285: "TMC_ANGLE_OK",
    1288: "TMC_ANGLE_NO_FULL_CORRECTION", 1289: "TMC_ANGLE_ACCURACY_GUARANTEE",
    1290: "TMC_ANGLE_ERROR", 1291: "TMC_DIST_PPM", 1292: "TMC_DIST_ERROR", 1293: "TMC_BUSY",
    1294: "TMC_SIGNAL_ERROR",
    1792: "MOT_UNREADY", 1793: "MOT_BUSY", 1799: "MOT_NOT_LOCK", 1806: "MOT_TIMEOUT",
    1807: "MOT_HZ_TIMEOUT", 1808: "MOT_V_TIMEOUT",
    3072: "COM_ERO", 3073: "COM_CANT_ENCODE", 3074: "COM_CANT_DECODE", 3075: "COM_CANT_SEND",
    3076: "COM_CANT_RECV", 3077: "COM_TIMEDOUT", 3078: "COM_WRONG_FORMAT", 3079: "COM_VER_MISMATCH",
    3080: "COM_CANT_DECODE_REQ", 3081: "COM_PROC_UNAVAIL", 3082: "COM_CANT_ENCODE_REP",
    3083: "COM_SYSTEM_ERR", 3085: "COM_FAILED", 3086: "COM_NO_BINARY", 3087: "COM_INTR",
    3090: "COM_REQUIRES_8DBITS", 3093: "COM_TR_ID_MISMATCH", 3094: "COM_NOT_GEOCOM",
    3100: "COM_OVERRUN", 3101: "COM_SRVR_RX_CHECKSUM_ERROR", 3102: "COM_CLNT_RX_CHECKSUM_ERROR",
    3105: "COM_NO_PARTNER", 3107: "COM_CONS_REQ", 3108: "COM_SRVR_IS_SLEEPING",
    3109: "COM_SRVR_IS_OFF", 3110: "COM_NO_CHECKSUM",
    8704: "AUT_TIMEOUT", 8705: "AUT_DETENT_ERROR", 8706: "AUT_ANGLE_ERROR", 8707: "AUT_MOTOR_ERROR",
    8708: "AUT_INCACC", 8709: "AUT_DEV_ERROR", 8710: "AUT_NO_TARGET", 8711: "AUT_MULTIPLE_TARGETS",
    8712: "AUT_BAD_ENVIRONMENT", 8713: "AUT_DETECTOR_ERROR", 8714: "AUT_NOT_ENABLED",
    8715: "AUT_CALACC", 8716: "AUT_ACCURACY", 8717: "AUT_DIST_STARTED", 8720: "AUT_NO_WORKING_AREA",
    8722: "AUT_NO_DATA", 8725: "AUT_NO_LOCK",
}

#: Warnings carried with an accepted point as flags in ``Measurement.warnings``.
WARNING_CODES = frozenset({1283, 1284})

NO_TARGET = frozenset({513, 514, 517, 8710, 8711, 8712, 8725, 1292, 770, 1294})
BEAM = frozenset({1285, 1288, 1289, 1799})
BUSY = frozenset({13, 786, 1293, 1793, 3107})
TIMEOUT = frozenset({6, 775, 1806, 1807, 1808, 3077, 8704})
NOT_READY = frozenset({10, 12, 16, 18, 21, 22, 25, 512, 1792, 3108, 3109})
LICENCE = frozenset({5, 27, 3081, 8714})
CHECKSUM = frozenset({3101, 3102, 3110})
#: Communication-layer codes that mean "the request line was not understood".
BAD_REQUEST = frozenset({3072, 3073, 3074, 3078, 3079, 3080, 3082, 3090, 3094, 3093})


def name(code: int) -> str:
    return NAMES.get(code, f"GRC_{code}")


def error_for(code: int, *, rpc: str, device: str = "geocom") -> RobcalError:
    """The typed error for a non-OK GeoCOM return code ``code`` answered to ``rpc``."""
    text = f"{device}: {rpc} returned {code} ({name(code)})"
    if code in NO_TARGET:
        return NoTargetError(text, code=code, device=device)
    if code in BEAM:
        return BeamBrokenError(text + ": angles only, no valid distance", code=code, device=device)
    if code in BUSY:
        return BusyError(text, code=code, device=device)
    if code in TIMEOUT:
        err = DeviceTimeoutError(text)
        err.code = code  # type: ignore[attr-defined]
        return err
    if code in NOT_READY:
        return NotReadyError(text, code=code, device=device)
    if code in LICENCE:
        return LicenceError(text + " (licence, firmware or ATR/LOCK setting missing)", code=code,
                            device=device)
    if code in CHECKSUM or code in BAD_REQUEST:
        return ProtocolError(text)
    return TrackerError(text, code=code, device=device)
