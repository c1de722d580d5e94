"""The GeoCOM RPCs robcal uses, declared as data.

Each :class:`Rpc` names its number, its C name, the request parameters and the reply values
(after the return code) with their wire type and unit, and the oldest instrument family that
has it. The codec (:mod:`robcal.drivers.geocom.codec`) is driven entirely by this table; the
driver never formats or splits a line by hand.

Sources: Leica TPS1200 GeoCOM Reference Manual v1.10/1.20, cross-checked with dmpack's
``dm_geocom_api.f90`` and geocompy 1.0.0 (docs/references.md).
Units on the wire: m, rad, hPa, °C, ms for ``waitTime``, s for AUT timeouts.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Kind(enum.Enum):
    """Wire types (manual Table 3-1)."""

    BOOL = "bool"        # 0 / 1
    SHORT = "short"      # decimal (hex 0x.. accepted on input)
    LONG = "long"
    UNSIGNED = "unsigned"
    DOUBLE = "double"    # decimal, exponent allowed on input
    ENUM = "enum"        # integer, C declaration order
    STRING = "string"    # "quoted", non-printables as \xHH
    BYTE = "byte"        # 'hh' (two hex digits in single quotes)


class Family(enum.IntEnum):
    """Instrument families in firmware order; ``Rpc.min_family`` gates availability."""

    TPS1000 = 1000
    TPS1100 = 1100
    TPS1200 = 1200
    VIVA = 1300
    CAPTIVATE = 1400


# ---- enumerations (kept distinct: four "measurement program" numberings exist) ---------------
class IncMode(enum.IntEnum):
    """TMC_INCLINE_PRG."""

    MEA_INC = 0
    AUTO_INC = 1
    PLANE_INC = 2


class MeasurePrg(enum.IntEnum):
    """TMC_MEASURE_PRG (argument of TMC_DoMeasure 2008)."""

    STOP = 0
    DEF_DIST = 1
    CLEAR = 3
    SIGNAL = 4
    DO_MEASURE = 6
    RTRK_DIST = 8
    RED_TRK_DIST = 10
    FREQUENCY = 11


class UserMeasPrg(enum.IntEnum):
    """BAP_USER_MEASPRG (BAP_SetMeasPrg 17019)."""

    SINGLE_REF_STANDARD = 0
    SINGLE_REF_FAST = 1
    SINGLE_REF_VISIBLE = 2
    SINGLE_RLESS_VISIBLE = 3
    CONT_REF_STANDARD = 4
    CONT_REF_FAST = 5
    CONT_RLESS_VISIBLE = 6
    AVG_REF_STANDARD = 7
    AVG_REF_VISIBLE = 8
    AVG_RLESS_VISIBLE = 9
    CONT_REF_SYNCHRO = 10
    SINGLE_REF_PRECISE = 11


class PrismType(enum.IntEnum):
    """BAP_PRISMTYPE (BAP_SetPrismType 17008)."""

    ROUND = 0
    MINI = 1
    TAPE = 2
    P360 = 3
    USER1 = 4
    USER2 = 5
    USER3 = 6
    P360_MINI = 7
    MINI_ZERO = 8
    USER = 9
    NDS_TAPE = 10


class PosMode(enum.IntEnum):
    """AUT_POSMODE."""

    NORMAL = 0
    PRECISE = 1


class AtrMode(enum.IntEnum):
    """AUT_ATRMODE."""

    POSITION = 0
    TARGET = 1


class LockStatus(enum.IntEnum):
    """MOT_LOCK_STATUS (MOT_ReadLockStatus 6021)."""

    LOCKED_OUT = 0
    LOCKED_IN = 1
    PREDICTION = 2


class OnOff(enum.IntEnum):
    OFF = 0
    ON = 1


@dataclass(frozen=True)
class Field:
    """One parameter or reply value: name, wire type, unit ("" when dimensionless)."""

    name: str
    kind: Kind
    unit: str = ""
    enum: type[enum.IntEnum] | None = None


@dataclass(frozen=True)
class Rpc:
    """One remote procedure: ``params`` are sent (all of them, in order; the ASCII protocol
    applies no defaults), ``reply`` are the values after the return code.

    ``retry_safe``: re-sending it after a lost or corrupted reply cannot change the outcome
    (true for every query and for the idempotent set/start calls used here).
    ``long_running``: the instrument may take seconds before answering (motion, search, EDM).
    """

    number: int
    name: str
    params: tuple[Field, ...] = ()
    reply: tuple[Field, ...] = ()
    min_family: Family = Family.TPS1100
    retry_safe: bool = True
    long_running: bool = False


def _f(name: str, kind: Kind, unit: str = "", en: type[enum.IntEnum] | None = None) -> Field:
    return Field(name, kind, unit, en)


_D, _L, _S, _E, _B, _STR = Kind.DOUBLE, Kind.LONG, Kind.SHORT, Kind.ENUM, Kind.BOOL, Kind.STRING
_DUMMY = _f("bDummy", _B)  # reserved, always FALSE, must be sent

RPCS: tuple[Rpc, ...] = (
    Rpc(0, "COM_NullProc", min_family=Family.TPS1000),
    Rpc(107, "COM_SetDoublePrecision", (_f("nDigits", _S),), min_family=Family.TPS1000),
    Rpc(108, "COM_GetDoublePrecision", (), (_f("nDigits", _S),), min_family=Family.TPS1000),
    Rpc(110, "COM_GetSWVersion", (), (_f("release", _S), _f("version", _S), _f("subversion", _S)),
        min_family=Family.TPS1000),
    Rpc(5003, "CSV_GetInstrumentNo", (), (_f("serial", _L),), min_family=Family.TPS1000),
    Rpc(5004, "CSV_GetInstrumentName", (), (_f("name", _STR),), min_family=Family.TPS1000),
    Rpc(5011, "CSV_GetIntTemp", (), (_f("temp", _L, "degC"),)),
    Rpc(2028, "TMC_SetAtmCorr", (_f("lambda", _D, "m"), _f("pressure", _D, "hPa"),
                                  _f("dryTemp", _D, "degC"), _f("wetTemp", _D, "degC"))),
    Rpc(2029, "TMC_GetAtmCorr", (), (_f("lambda", _D, "m"), _f("pressure", _D, "hPa"),
                                      _f("dryTemp", _D, "degC"), _f("wetTemp", _D, "degC"))),
    Rpc(2148, "TMC_SetAtmPpm", (_f("ppm", _D, "ppm"),), min_family=Family.TPS1200),
    Rpc(2151, "TMC_GetAtmPpm", (), (_f("ppm", _D, "ppm"),), min_family=Family.TPS1200),
    Rpc(17008, "BAP_SetPrismType", (_f("prism", _E, en=PrismType),)),
    Rpc(17009, "BAP_GetPrismType", (), (_f("prism", _E, en=PrismType),)),
    Rpc(2023, "TMC_GetPrismCorr", (), (_f("constant", _D, "m"),)),
    Rpc(17019, "BAP_SetMeasPrg", (_f("program", _E, en=UserMeasPrg),)),
    Rpc(17018, "BAP_GetMeasPrg", (), (_f("program", _E, en=UserMeasPrg),)),
    Rpc(18005, "AUS_SetUserAtrState", (_f("on", _E, en=OnOff),)),
    Rpc(18006, "AUS_GetUserAtrState", (), (_f("on", _E, en=OnOff),)),
    Rpc(18007, "AUS_SetUserLockState", (_f("on", _E, en=OnOff),)),
    Rpc(18008, "AUS_GetUserLockState", (), (_f("on", _E, en=OnOff),)),
    Rpc(9027, "AUT_MakePositioning", (_f("Hz", _D, "rad"), _f("V", _D, "rad"),
                                       _f("posMode", _E, en=PosMode), _f("atrMode", _E, en=AtrMode),
                                       _DUMMY), long_running=True),
    Rpc(9037, "AUT_FineAdjust", (_f("searchHz", _D, "rad"), _f("searchV", _D, "rad"), _DUMMY),
        long_running=True),
    Rpc(9029, "AUT_Search", (_f("HzArea", _D, "rad"), _f("VArea", _D, "rad"), _DUMMY),
        long_running=True),
    Rpc(9013, "AUT_LockIn", (), (), long_running=True),
    Rpc(6021, "MOT_ReadLockStatus", (), (_f("status", _E, en=LockStatus),)),
    Rpc(2008, "TMC_DoMeasure", (_f("command", _E, en=MeasurePrg), _f("mode", _E, en=IncMode))),
    Rpc(2108, "TMC_GetSimpleMea", (_f("waitTime", _L, "ms"), _f("mode", _E, en=IncMode)),
        (_f("Hz", _D, "rad"), _f("V", _D, "rad"), _f("slopeDistance", _D, "m")), long_running=True),
    Rpc(2082, "TMC_GetCoordinate", (_f("waitTime", _L, "ms"), _f("mode", _E, en=IncMode)),
        (_f("E", _D, "m"), _f("N", _D, "m"), _f("H", _D, "m"), _f("coordTime", _L, "ms"),
         _f("E_cont", _D, "m"), _f("N_cont", _D, "m"), _f("H_cont", _D, "m"),
         _f("coordContTime", _L, "ms")), long_running=True),
    Rpc(2107, "TMC_GetAngle5", (_f("mode", _E, en=IncMode),), (_f("Hz", _D, "rad"), _f("V", _D, "rad"))),
    Rpc(2026, "TMC_GetFace", (), (_f("face", _E),)),
    Rpc(2006, "TMC_SetInclineSwitch", (_f("on", _E, en=OnOff),)),
    Rpc(2007, "TMC_GetInclineSwitch", (), (_f("on", _E, en=OnOff),)),
)

CATALOGUE: dict[int, Rpc] = {r.number: r for r in RPCS}
BY_NAME: dict[str, Rpc] = {r.name: r for r in RPCS}

#: Return codes whose reply carries the full value list (warnings included).
DATA_CODES = frozenset({0, 1283, 1284})
