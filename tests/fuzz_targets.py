"""Every parser robcal runs on input from outside (tracker replies, RSI frames, Modbus profiles
and registers, the journal, configs, result.json, the CSV inputs), as a fuzz target: bytes in, and either a
result or one of robcal's typed errors (:class:`~robcal.errors.RobcalError`) out. Anything else
escaping is a bug. Used by the property tests (tests/test_fuzz_parsers.py, seconds) and by the
long runs of bench/fuzz.py (>= 100 000 inputs per target).

Each target has seeds: valid inputs taken from the shipped configs, the golden transcripts and
the examples in the docs, which the fuzzers mutate.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robcal.errors import RobcalError

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden"

#: Exceptions a parser may raise on bad input: robcal's typed errors only.
EXPECTED: tuple[type[BaseException], ...] = (RobcalError,)


@dataclass
class Target:
    name: str
    run: Callable[[bytes], object]
    seeds: list[bytes] = field(default_factory=list)


_TMP = Path(tempfile.mkdtemp(prefix="robcal-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))


def _file(name: str, data: bytes) -> Path:
    p = _TMP / f"{os.getpid()}-{name}"
    p.write_bytes(data)
    return p


def _golden_lines(folder: str, tags: tuple[str, ...]) -> list[bytes]:
    out = []
    for path in sorted((GOLDEN / folder).glob("*.txt")):
        for raw in path.read_text().splitlines():
            tag, _, text = raw.partition(" ")
            if tag in tags:
                out.append(text.encode())
    return out


# ---- trackers ------------------------------------------------------------------------------

def geocom_reply(data: bytes) -> object:
    """A GeoCOM reply line, then its values for the RPC the first byte picks."""
    from robcal.drivers.geocom.catalogue import CATALOGUE
    from robcal.drivers.geocom.codec import decode_reply, decode_values

    reply = decode_reply(data)
    rpcs = sorted(CATALOGUE)
    rpc = rpcs[data[0] % len(rpcs)] if data else rpcs[0]
    return decode_values(rpc, reply)


def t2sa_reply(data: bytes) -> object:
    """A T2SA line as the driver reads it (ASCII with replacement), then a point result."""
    from robcal.drivers.t2sa import Dialect, T2saReply

    spec = _t2sa_dialect()
    parsed = spec.parse(data.decode("ascii", "replace"))
    if isinstance(parsed, T2saReply):
        return spec.point(parsed.body)
    assert isinstance(spec, Dialect)
    return parsed


_DIALECT: list[object] = []


def _t2sa_dialect():  # type: ignore[no-untyped-def]
    from robcal.drivers.t2sa import Dialect

    if not _DIALECT:
        _DIALECT.append(Dialect.load(extensions=True))
    return _DIALECT[0]


def t2sa_dialect_file(data: bytes) -> object:
    from robcal.drivers.t2sa import Dialect

    return Dialect.from_file(_file("dialect.toml", data))


# ---- robots --------------------------------------------------------------------------------

def rsi_frame(data: bytes) -> object:
    """A datagram on the RSI port: the reply path's byte checks, then the full parse."""
    from robcal.drivers.kuka_rsi.codec import extract_delay, extract_ipoc, looks_like_rob, parse_rob

    extract_ipoc(data)
    extract_delay(data)
    looks_like_rob(data)
    return parse_rob(data)


def modbus_profile(data: bytes) -> object:
    from robcal.drivers.modbus.profile import parse_profile

    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None  # the profile loader reads text files; bytes are checked by its caller
    return parse_profile(text, file="fuzz.toml")


def modbus_registers(data: bytes) -> object:
    """Register words as a device may send them, decoded by every value of the shipped
    profiles: a number, text or a flag comes out (never an exception)."""
    from robcal.drivers.modbus.codec import decode

    words = [int.from_bytes(data[i:i + 2], "big") for i in range(0, len(data) - 1, 2)] or [0]
    out = []
    for spec in _modbus_values():
        regs = (words * (spec.count // len(words) + 1))[: spec.count]
        v = decode(spec, regs)
        assert isinstance(v, (int, float, str, bool)), (spec.name, v)
        out.append(v)
    return out


_VALUES: list[object] = []


def _modbus_values():  # type: ignore[no-untyped-def]
    from robcal.drivers.modbus.profile import load_profile, shipped_profiles

    if not _VALUES:
        for name in shipped_profiles():
            _VALUES.extend(load_profile(name).values.values())
    return _VALUES


class _Sink:
    """A socket stand-in for the mock's RTDE connection: replies are dropped."""

    def sendall(self, data: bytes) -> None:
        pass

    def close(self) -> None:
        pass

    def shutdown(self, how: int) -> None:
        pass


_UR: list[object] = []


def ur_rtde_packets(data: bytes) -> object:
    """RTDE packets as a client (or a stranger) sends them to the UR mock: every package is
    handled or refused the way the mock's connection loop does (a malformed one closes that
    client); nothing else may escape."""
    import struct

    from robcal.mocks.ur_controller import controller as urc

    if not _UR:
        from robcal.mocks.cell import Cell

        _UR.append(urc.UrController(Cell.default(seed=0, robot="ur5e")))
    ctl = _UR[0]
    conn = urc._RtdeConn(1, _Sink())  # type: ignore[arg-type]
    i = 0
    while i + 3 <= len(data) and not conn.closed:
        size, ptype = struct.unpack(">HB", data[i:i + 3])
        body = data[i + 3:i + max(size, 3)]
        i += max(size, 3)
        try:
            ctl._rtde_request(conn, ptype, body)  # type: ignore[attr-defined]
        except (struct.error, ValueError, IndexError, KeyError):
            conn.close()  # what the mock's loop does with a malformed package
    return conn


# ---- files ---------------------------------------------------------------------------------

def journal(data: bytes) -> object:
    from robcal.procedure.setup.journal import read_journal

    return read_journal(_file("journal.jsonl", data))


def run_config(data: bytes) -> object:
    from robcal.procedure.setup.config import load_config

    return load_config(_file("config.toml", data))


def cell_config(data: bytes) -> object:
    """The [mock] table of a dry-run config: the simulated cell's strict reader."""
    import tomllib

    from robcal.mocks.cell import Cell

    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None  # the TOML layer itself is covered by run_config
    table = doc.get("mock", doc)
    if not isinstance(table, dict):
        return None
    return Cell.from_table(table, where="[mock]")


def csv_pairs(data: bytes) -> object:
    from robcal.procedure.outputs.formats import read_pairs

    return read_pairs(str(_file("pairs.csv", data)))


def csv_measurements(data: bytes) -> object:
    from robcal.procedure.outputs.formats import read_measurements

    return read_measurements(str(_file("measurements.csv", data)))


def csv_history(data: bytes) -> object:
    """A ``robcal check --history`` drift log, as ``robcal history --import-csv`` reads it."""
    from robcal.procedure.history.history import records_from_csv

    return records_from_csv(_file("drift.csv", data))


_DRIFT_LOG = (b"utc,config,calibration_sha256,n_points,rmse_mm,max_error_mm,mean_dx_mm,mean_dy_mm,"
              b"mean_dz_mm,tolerance_mm,passed\n"
              b"2026-01-01T02:30:00Z,configs/kr16_geocom_site.toml,0123456789abcdef,6,0.10000,0.20000,"
              b"0.01000,-0.02000,0.00500,0.5,yes\n")


def calibration(data: bytes) -> object:
    from robcal.procedure.outputs.formats import load_calibration

    return load_calibration(_file("result.json", data))


def export_result(data: bytes) -> object:
    """``robcal export``'s strict reading of a result.json, then every format rendered."""
    from robcal.procedure.outputs.exports import FORMATS, load_result, render

    res, sha, _ = load_result(_file("result.json", data))
    return [render(res, fmt, sha256=sha, force=True) for fmt in FORMATS]


def export_names(data: bytes) -> object:
    """``--base-link`` / ``--flange-link`` (two lines of text): refused, or a ROS export whose
    URDF parses and whose shell script names exactly those frames."""
    import json
    import shlex

    import defusedxml.ElementTree as DET

    from robcal.procedure.outputs.exports import ExportOptions, render

    base, _, flange = data.decode("utf-8", "replace").partition("\n")
    files = render(json.loads(_calibration_seed()), "ros",
                   options=ExportOptions(base_link=base, flange_link=flange))
    DET.fromstring(files["robcal_frames.urdf.xacro"])
    for line in files["robcal_static_tf.sh"].splitlines():
        if line.startswith("ros2 "):
            args = shlex.split(line)
            assert args[-1] == "&" and args[args.index("--frame-id") + 1] in (base, flange, "base_link")
    return files


# ---- seeds ---------------------------------------------------------------------------------

def _read(*paths: Path) -> list[bytes]:
    return [p.read_bytes() for p in paths if p.exists()]


def _journal_seed() -> bytes:
    import json

    recs = [{"type": "start", "config_path": "c.toml", "config_sha256": "ab" * 32, "devices": {}},
            {"type": "step", "seq": 0, "step": {"kind": "move", "label": "home"}},
            {"type": "done", "seq": 0, "response": None},
            {"type": "checkpoint", "seq": 0, "name": "home"},
            {"type": "fault", "seq": 1, "during": "measure", "error": "BeamBrokenError"},
            {"type": "stop", "reason": "completed"}]
    text = "".join(json.dumps(r) + "\n" for r in recs)
    return (text + '{"type":"done","seq":1,"resp').encode()  # a torn last line, as after a crash


def _calibration_seed() -> bytes:
    import json

    m = np.eye(4)
    m[:3, 3] = [4000.0, 1450.0, 620.0]
    return json.dumps({"tracker_from_base": m.tolist(), "tcp_mm": [11.9, -7.9, 95.4],
                       "provenance": {"config_sha256": "ab" * 32}}).encode()


def targets() -> list[Target]:
    configs = [*sorted((ROOT / "configs").glob("*.toml")),
               *sorted((ROOT / "tests" / "procedure_data").glob("*.toml"))]
    cells = sorted((ROOT / "configs" / "cells").glob("*.toml"))
    profiles = sorted((ROOT / "drivers" / "modbus" / "profiles").glob("*.toml"))
    rsi = sorted((GOLDEN / "rsi").glob("rob_*.xml"))
    return [
        Target("geocom_reply", geocom_reply,
               [*_golden_lines("geocom", ("<", "<~")),
                b"%R1P,0,0:0,0.785398163397448,1.570796326794897,4.250413", b"%R1P,0,5,12345:0"]),
        Target("t2sa_reply", t2sa_reply,
               [*_golden_lines("t2sa", ("<", "<~")),
                b"ACK-300 Single Point Measurement P7 result 1500.0,-800.0,400.0 07/25/2025 16:19:47 True",
                b"EVT-104 Laser warmed up"]),
        Target("t2sa_dialect_file", t2sa_dialect_file,
               [b'[t2sa.commands]\nmeasure_mode = ""\n[t2sa.names]\ngroup = "CELL1"\n',
                b"[t2sa.replies]\npoint = 'Single Point Measurement (?P<name>\\S+) result (?P<x>\\S+),"
                b"(?P<y>\\S+),(?P<z>\\S+) (?P<date>\\S+) (?P<time>\\S+) (?P<valid>True|False)'\n"]),
        Target("rsi_frame", rsi_frame, _read(*rsi)),
        Target("modbus_profile", modbus_profile, _read(*profiles)),
        Target("modbus_registers", modbus_registers,
               [bytes(range(32)), b"\xff" * 32, b"\x7f\xc0\x00\x00" * 8]),
        Target("journal", journal, [_journal_seed()]),
        Target("run_config", run_config, _read(*configs)),
        Target("cell_config", cell_config, _read(*cells)),
        Target("calibration", calibration, [_calibration_seed()]),
        Target("export_result", export_result, [_calibration_seed()]),
        Target("export_names", export_names, [b"base_link\ntool0", b"cell_1/base_link\narm/tool0"]),
        Target("ur_rtde_packets", ur_rtde_packets,
               [b"\x00\x05V\x00\x02", b"\x00\x03v",
                b"\x00\x22O" + bytes.fromhex("407f400000000000") + b"timestamp,actual_q,actual_TCP_pose"[:22]
                + b"\x00\x03S",
                b"\x00\x1bIinput_double_register_24\x00\x05U\x01\x00"]),
        Target("csv_pairs", csv_pairs, _read(ROOT / "configs" / "examples" / "paper_table1_pairs.csv")),
        Target("csv_measurements", csv_measurements,
               _read(ROOT / "configs" / "examples" / "example_measurements.csv")),
        Target("csv_history", csv_history, [_DRIFT_LOG]),
    ]


def check(target: Target, data: bytes) -> BaseException | None:
    """Run ``target`` on ``data``: None when it returned or raised a typed error, else the
    unexpected exception."""
    try:
        target.run(data)
    except EXPECTED:
        return None
    except RecursionError as exc:  # reported like any other unhandled exception
        return exc
    except Exception as exc:
        return exc
    return None
