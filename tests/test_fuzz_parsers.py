"""Property-based fuzzing of every parser robcal runs on outside input (tests/fuzz_targets.py):
random bytes and mutations of valid inputs either parse or raise one of robcal's typed errors.
Bounded to seconds; bench/fuzz.py runs the same targets for >= 100 000 inputs each."""

from __future__ import annotations

import json

import pytest
from fuzz_targets import Target, check, targets
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

TARGETS = {t.name: t for t in targets()}
#: examples per target (the slow parsers get fewer)
EXAMPLES = {"cell_config": 40, "run_config": 80, "modbus_profile": 60}


@st.composite
def mutated(draw: st.DrawFn, target: Target) -> bytes:
    """A seed with a few random edits (flip, insert, delete, truncate, splice), or raw bytes."""
    if not target.seeds or draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=512))
    data = bytearray(draw(st.sampled_from(target.seeds)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.integers(0, 5))
        pos = draw(st.integers(0, len(data)))
        if op == 0 and data:
            i = min(pos, len(data) - 1)
            data[i] = draw(st.integers(0, 255))
        elif op == 1:
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == 2:
            del data[pos: pos + draw(st.integers(1, 64))]
        elif op == 3:
            del data[pos:]
        elif op == 4:
            data[pos:pos] = draw(st.sampled_from([b"\x00", b"\xff\xfe", b"NaN", b"1e999", b"-0", b"[[[[",
                                                  b"\r\n", b'"', b"=", b"<!ENTITY x 'y'>", b"\\u0000",
                                                  b"99999999999999999999", b",", b";", b"\n[x]\n"]))
        else:
            other = draw(st.sampled_from(target.seeds))
            data[pos:] = other[draw(st.integers(0, len(other))):]
    return bytes(data)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_parser_raises_only_typed_errors(name: str) -> None:
    target = TARGETS[name]

    @settings(max_examples=EXAMPLES.get(name, 150), deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=mutated(target))
    def prop(data: bytes) -> None:
        exc = check(target, data)
        assert exc is None, f"{name}: {type(exc).__name__}: {exc} on {data[:300]!r}"

    prop()


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_seeds_are_valid_inputs(name: str) -> None:
    """The seeds are real inputs: each parses without error (so the mutations start from valid
    ground, and a parser that refuses everything would fail here)."""
    target = TARGETS[name]
    assert target.seeds
    for seed in target.seeds:
        if name in ("geocom_reply", "t2sa_reply", "rsi_frame"):
            assert check(target, seed) is None  # some golden replies are errors on purpose
        else:
            target.run(seed)


def test_journal_torn_last_line_is_ignored_and_only_that(tmp_path) -> None:
    from robcal.errors import InputFileError
    from robcal.procedure.setup.journal import read_journal

    good = [{"type": "start", "config_path": "c.toml", "devices": {}},
            {"type": "step", "seq": 0, "step": {"kind": "note"}},
            {"type": "done", "seq": 0, "response": {"x": 1.5}}]
    text = "".join(json.dumps(r) + "\n" for r in good)
    last = json.dumps({"type": "done", "seq": 1, "response": {"ü": "☃"}})
    for cut in range(1, len(last.encode())):  # every torn prefix of the last record, bytewise
        p = tmp_path / "j.jsonl"
        p.write_bytes(text.encode() + last.encode()[:cut])
        st_ = read_journal(p)
        assert len(st_.records) == 3 and st_.responses[0] == {"x": 1.5}
    p.write_bytes(text.encode() + b'{"type": "done", "seq": "x"}\n' + last.encode())
    with pytest.raises(InputFileError, match=r"line 4: a 'done' record needs 'seq' \(integer\)"):
        read_journal(p)
    p.write_bytes(text.encode() + b"[" * 100_000 + b"\n" + last.encode())
    with pytest.raises(InputFileError, match="line 4"):
        read_journal(p)


def test_a_megabyte_without_terminator_is_a_protocol_error_not_memory() -> None:
    import socket
    import threading

    from robcal.drivers.transport import MAX_LINE_BYTES, LineStream
    from robcal.errors import ProtocolError

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    done = threading.Event()

    def flood() -> None:
        conn, _ = srv.accept()
        with conn:
            conn.recv(16)  # the client's request, then a megabyte without a terminator
            conn.sendall(b"x" * 1_000_000 + b"\r\n%R1P,0,0:0\r\n")
            done.wait(10)

    t = threading.Thread(target=flood)
    t.start()
    try:
        with LineStream(f"socket://127.0.0.1:{srv.getsockname()[1]}") as s:
            s.write(b"%R1Q,0:\r\n")
            with pytest.raises(ProtocolError, match="without a line terminator"):
                s.read_line(timeout_s=10.0)
            assert len(s.pending()) <= MAX_LINE_BYTES
    finally:
        done.set()
        t.join(10)
        srv.close()


def test_inputs_the_fuzzer_found() -> None:
    """Regression inputs from bench/fuzz.py runs (each once escaped as an untyped exception)."""
    t = TARGETS["t2sa_dialect_file"]
    for data in (b"[t2sa.replies]\npoint.r ='i)'\n", b"[t2sa.names]\ngroup = 3\n", b'terminator = 10\n'):
        assert check(t, data) is None, data
