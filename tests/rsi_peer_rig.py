"""The kuka-rsi driver, unchanged, against tests/peers/rsi_peer.py: a KUKA controller running RSI
written from KUKA's description of the exchange, in a process of its own (so it can die), with its
own log (JSON lines) as the evidence of what arrived.

As at a cell: the driver listens first (its loop process up), then the controller starts RSI.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from kuka_rsi_rig import options
from waiting import wait_until

from robcal.drivers.kuka_rsi import KukaRsiOptions, KukaRsiRobot

PEER = Path(__file__).parent / "peers" / "rsi_peer.py"
_n = itertools.count()


class PeerRig:
    """``robot`` connected to a fresh peer process; ``events()`` reads the peer's log."""

    def __init__(self, folder: Path, *, opts: KukaRsiOptions | None = None, correction: str = "cartesian",
                 fault: str | None = None, after_mm: float = 2.0, count: int = 1, timeout: int = 100) -> None:
        self.robot = KukaRsiRobot(opts or options(correction=correction))
        host, port = self.robot.bind()
        self.log_path = Path(folder) / f"rsi-peer-{next(_n)}.jsonl"
        errors: list[BaseException] = []

        def connect() -> None:
            try:
                self.robot.connect()
            except BaseException as exc:
                errors.append(exc)
        t = threading.Thread(target=connect, daemon=True)
        t.start()
        self.proc: subprocess.Popen[bytes] | None = None
        try:
            wait_until(lambda: self.robot._ready.is_set() or not t.is_alive(), "the RSI loop listening")
            cmd = [sys.executable, str(PEER), "--send-to", f"{host}:{port}", "--log", str(self.log_path),
                   "--correction", correction, "--timeout", str(timeout)]
            if fault is not None:
                cmd += ["--fault", fault, "--after-mm", str(after_mm), "--count", str(count)]
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
            t.join(60.0)
            if errors:
                raise errors[0]
            assert not t.is_alive(), "connect to the RSI peer did not return"
        except BaseException:
            self.close()
            raise

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        if not self.log_path.exists():
            return []
        out = []
        for line in self.log_path.read_text(encoding="utf-8").splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue  # a line cut by the process's death
            if kind is None or e["event"] == kind:
                out.append(e)
        return out

    def stop_arrived(self) -> bool:
        """The peer's log shows ``<Stop>1</Stop>`` arriving (during RSI or after it ended)."""
        return bool(self.events("stop")) or any(e["stop"] for e in self.events("after_end"))

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self) -> None:
        try:
            self.robot.close()
        finally:
            p = self.proc
            if p is not None:
                try:
                    assert p.stdin is not None
                    p.stdin.close()
                except (OSError, BrokenPipeError):
                    pass
                try:
                    p.wait(10.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
