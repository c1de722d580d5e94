"""Pure GeoCOM ASCII codec: lines in, typed values out, no I/O.

Grammar (TPS1200 GeoCOM manual §2.3.1, §3.2.1; CRC layout from geocompy):

    request  [<LF>]%R1Q,<RPC>[,<TrId>[,<CRC>]]:[<P0>][,<P1>,...]<Term>
    reply    %R1P,<RC_COM>[,<TrId>[,<CRC>]]:<RC>[,<V0>,<V1>,...]<Term>

No blanks anywhere. The CRC is CRC-16/ARC (reflected 0xA001, init 0, no final XOR) over the
line *without* the ``,<CRC>`` field and without the terminator, written in decimal.

Every function raises :class:`~robcal.errors.ProtocolError` (with the raw line) on input that
does not follow the grammar; nothing else escapes, whatever the bytes.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

from robcal.drivers.geocom.catalogue import CATALOGUE, DATA_CODES, Field, Kind, Rpc
from robcal.errors import ProtocolError

TERMINATOR = b"\r\n"

# ---- CRC-16/ARC (table driven) ------------------------------------------------------------


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_arc(data: bytes | str) -> int:
    """CRC-16/ARC of ``data`` (check value of b"123456789" is 0xBB3D)."""
    if isinstance(data, str):
        data = data.encode("ascii")
    crc = 0
    for b in data:
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ b) & 0xFF]
    return crc


# ---- values -----------------------------------------------------------------------------------
_INT_RE = re.compile(r"-?(?:0[xX][0-9A-Fa-f]+|\d+)\Z")
_DOUBLE_RE = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\Z")
_BYTE_RE = re.compile(r"'([0-9A-Fa-f]{2})'\Z")
_INT_LIMITS = {Kind.SHORT: (-32768, 32767), Kind.LONG: (-(2**31), 2**31 - 1),
               Kind.UNSIGNED: (0, 2**32 - 1), Kind.ENUM: (-(2**31), 2**31 - 1)}


def format_double(value: float, precision: int) -> str:
    """``value`` with at most ``precision`` decimals, trailing zeros dropped (``1.5``, ``0.0``)."""
    if not math.isfinite(value):
        raise ValueError(f"GeoCOM cannot carry a non-finite double ({value!r})")
    text = f"{value:.{precision}f}"
    if "." in text:
        text = text.rstrip("0")
        if text.endswith("."):
            text += "0"
    if text in ("-0.0", "-0"):
        text = "0.0" if "." in text else "0"
    return text


def _escape_string(value: str) -> str:
    out = []
    for ch in value:
        code = ord(ch)
        if ch in '"\\' or code < 0x20 or code > 0x7E:
            if code > 0xFF:
                raise ValueError(f"GeoCOM strings are 8-bit: {ch!r} cannot be sent")
            out.append(f"\\x{code:02X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _unescape_string(token: str, raw: str) -> str:
    if len(token) < 2 or token[0] != '"' or token[-1] != '"':
        raise ProtocolError(f"GeoCOM: expected a quoted string, got {token!r}", raw=raw)
    body, out, i = token[1:-1], [], 0
    while i < len(body):
        ch = body[i]
        if ch == "\\":
            m = re.match(r"\\x([0-9A-Fa-f]{2})", body[i:])
            if not m:
                raise ProtocolError(f"GeoCOM: bad escape in string {token!r}", raw=raw)
            out.append(chr(int(m.group(1), 16)))
            i += 4
        elif ch == '"':
            raise ProtocolError(f"GeoCOM: unescaped quote in string {token!r}", raw=raw)
        else:
            out.append(ch)
            i += 1
    return "".join(out)


def format_value(field: Field, value: object, precision: int = 15) -> str:
    """One parameter in its wire form."""
    kind = field.kind
    if kind is Kind.BOOL:
        if value not in (0, 1, False, True):
            raise ValueError(f"{field.name}: boolean expected, got {value!r}")
        return "1" if value else "0"
    if kind in _INT_LIMITS:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{field.name}: integer expected, got {value!r}")
        lo, hi = _INT_LIMITS[kind]
        if not lo <= int(value) <= hi:
            raise ValueError(f"{field.name}: {value} outside {kind.value} range")
        return str(int(value))
    if kind is Kind.DOUBLE:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{field.name}: number expected, got {value!r}")
        return format_double(float(value), precision)
    if kind is Kind.STRING:
        if not isinstance(value, str):
            raise ValueError(f"{field.name}: string expected, got {value!r}")
        return _escape_string(value)
    if kind is Kind.BYTE:
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
            raise ValueError(f"{field.name}: byte 0..255 expected, got {value!r}")
        return f"'{value:02X}'"
    raise AssertionError(kind)


def parse_value(field: Field, token: str, raw: str = "") -> object:
    """One value from its wire form; :class:`ProtocolError` if it is not of the field's type."""
    kind = field.kind
    raw = raw or token
    if kind is Kind.BOOL:
        if token not in ("0", "1"):
            raise ProtocolError(f"GeoCOM: {field.name}: boolean expected, got {token!r}", raw=raw)
        return token == "1"
    if kind in _INT_LIMITS:
        if not _INT_RE.match(token):
            raise ProtocolError(f"GeoCOM: {field.name}: integer expected, got {token!r}", raw=raw)
        neg = token.startswith("-")
        body = token[1:] if neg else token
        value = int(body, 16) if body[:2] in ("0x", "0X") else int(body)
        value = -value if neg else value
        lo, hi = _INT_LIMITS[kind]
        if not lo <= value <= hi:
            raise ProtocolError(f"GeoCOM: {field.name}: {value} outside {kind.value} range", raw=raw)
        if field.enum is not None:
            try:
                return field.enum(value)
            except ValueError:
                return value  # a newer firmware's member: keep the number
        return value
    if kind is Kind.DOUBLE:
        if not _DOUBLE_RE.match(token):
            raise ProtocolError(f"GeoCOM: {field.name}: number expected, got {token!r}", raw=raw)
        value_f = float(token)
        if not math.isfinite(value_f):
            raise ProtocolError(f"GeoCOM: {field.name}: non-finite number {token!r}", raw=raw)
        return value_f
    if kind is Kind.STRING:
        return _unescape_string(token, raw)
    if kind is Kind.BYTE:
        m = _BYTE_RE.match(token)
        if not m:
            raise ProtocolError(f"GeoCOM: {field.name}: byte 'hh' expected, got {token!r}", raw=raw)
        return int(m.group(1), 16)
    raise AssertionError(kind)


def split_values(text: str, raw: str = "") -> list[str]:
    """Split a parameter list at commas outside double-quoted strings."""
    if text == "":
        return []
    tokens, cur, in_str, i = [], [], False, 0
    while i < len(text):
        ch = text[i]
        if in_str:
            cur.append(ch)
            if ch == "\\":
                cur.append(text[i + 1: i + 4])
                i += 4
                continue
            if ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
            cur.append(ch)
        elif ch == ",":
            tokens.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
        i += 1
    if in_str:
        raise ProtocolError("GeoCOM: unterminated string", raw=raw or text)
    tokens.append("".join(cur))
    return tokens


# ---- lines ------------------------------------------------------------------------------------
_REQUEST_RE = re.compile(r"%R1Q,(\d+)(?:,(\d+)(?:,(\d+))?)?:(.*)\Z", re.DOTALL)
_REPLY_RE = re.compile(r"%R1P,(\d+)(?:,(-?\d+)(?:,(\d+))?)?:(\d+)(?:,(.*))?\Z", re.DOTALL)
_PRINTABLE_RE = re.compile(r"[\x20-\x7E]*\Z")


@dataclass(frozen=True)
class Request:
    rpc: int
    trid: int | None
    crc: int | None
    values: tuple[str, ...]
    raw: str


@dataclass(frozen=True)
class Reply:
    """A decoded reply header plus its raw value tokens (see :func:`decode_values`)."""

    com_rc: int
    trid: int
    crc: int | None
    rc: int
    tokens: tuple[str, ...]
    raw: str
    crc_ok: bool | None  # None: the reply carried no CRC


def _text(line: bytes | str) -> str:
    if isinstance(line, bytes):
        try:
            line = line.decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolError("GeoCOM: non-ASCII bytes in line", raw=line) from None
    if line.endswith("\r\n"):
        line = line[:-2]
    if not _PRINTABLE_RE.match(line):
        raise ProtocolError("GeoCOM: control characters in line", raw=line)
    return line


def _without_crc(line: str, m: re.Match[str]) -> str:
    start, end = m.span(3)
    return line[: start - 1] + line[end:]


def encode_request(rpc: Rpc | int, values: Sequence[object] = (), *, trid: int | None = None,
                   crc: bool = False, precision: int = 15, leading_lf: bool = False,
                   terminator: bytes = TERMINATOR) -> bytes:
    """The request line for ``rpc`` with ``values`` (in catalogue order, all of them)."""
    spec = CATALOGUE[rpc] if isinstance(rpc, int) else rpc
    if len(values) != len(spec.params):
        raise ValueError(f"{spec.name} takes {len(spec.params)} parameters, got {len(values)}")
    if crc and trid is None:
        raise ValueError("a CRC needs a transaction id")
    params = ",".join(format_value(f, v, precision) for f, v in zip(spec.params, values, strict=True))
    head = f"%R1Q,{spec.number}" + ("" if trid is None else f",{trid}")
    line = f"{head}:{params}"
    if crc:
        line = f"{head},{crc16_arc(line)}:{params}"
    return (b"\n" if leading_lf else b"") + line.encode("ascii") + terminator


def decode_request(line: bytes | str) -> Request:
    """Parse a request line (for transcripts and tests; the mock has its own parser)."""
    if isinstance(line, bytes) and line.startswith(b"\n"):
        line = line[1:]
    elif isinstance(line, str) and line.startswith("\n"):
        line = line[1:]
    text = _text(line)
    m = _REQUEST_RE.match(text)
    if not m:
        raise ProtocolError("GeoCOM: not a request line", raw=text)
    rpc_s, trid_s, crc_s, params = m.groups()
    return Request(int(rpc_s), None if trid_s is None else int(trid_s),
                   None if crc_s is None else int(crc_s), tuple(split_values(params, text)), text)


def request_crc_ok(req: Request) -> bool | None:
    if req.crc is None:
        return None
    m = _REQUEST_RE.match(req.raw)
    assert m is not None
    return crc16_arc(_without_crc(req.raw, m)) == req.crc


def encode_reply(com_rc: int, trid: int, rc: int, tokens: Sequence[str] = (), *, crc: bool = False,
                 terminator: bytes = TERMINATOR) -> bytes:
    """A reply line from already formatted value tokens (tests and transcripts)."""
    body = ",".join([str(rc), *tokens])
    head = f"%R1P,{com_rc},{trid}"
    line = f"{head}:{body}"
    if crc:
        line = f"{head},{crc16_arc(line)}:{body}"
    return line.encode("ascii") + terminator


def decode_reply(line: bytes | str) -> Reply:
    """Parse a reply line; the CRC, if present, is checked (``crc_ok``), not enforced."""
    text = _text(line)
    m = _REPLY_RE.match(text)
    if not m:
        raise ProtocolError("GeoCOM: not a reply line", raw=text)
    com_s, trid_s, crc_s, rc_s, values = m.groups()
    crc_ok: bool | None = None
    crc_v = None
    if crc_s is not None:
        crc_v = int(crc_s)
        crc_ok = crc16_arc(_without_crc(text, m)) == crc_v
    tokens = tuple(split_values(values, text)) if values is not None else ()
    return Reply(int(com_s), 0 if trid_s is None else int(trid_s), crc_v, int(rc_s), tokens, text,
                 crc_ok)


def decode_values(rpc: Rpc | int, reply: Reply) -> tuple[object, ...] | None:
    """The typed reply values, or None when the reply carries none.

    With a data-carrying return code (0, 1283, 1284) the values must match the catalogue
    exactly. With other codes a reply may carry no values or the full list (the manual is
    unclear whether values are omitted or zero-filled on errors: both are accepted).
    """
    spec = CATALOGUE[rpc] if isinstance(rpc, int) else rpc
    n = len(spec.reply)
    if not reply.tokens:
        if n and reply.rc in DATA_CODES and reply.com_rc == 0:
            raise ProtocolError(f"GeoCOM: {spec.name} reply without its {n} values", raw=reply.raw)
        return None
    if len(reply.tokens) != n:
        raise ProtocolError(f"GeoCOM: {spec.name} reply has {len(reply.tokens)} values, expected {n}",
                            raw=reply.raw)
    return tuple(parse_value(f, t, reply.raw) for f, t in zip(spec.reply, reply.tokens, strict=True))
