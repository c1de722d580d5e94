"""A KUKA robot controller running RSI, written from KUKA's public description of RSI's Ethernet
exchange alone.

What a controller engineer would write from the KUKA.RobotSensorInterface manual (KUKA, RSI 3.x
and 4.x: the ETHERNET object, its XML configuration file and the exchange it describes) and
KUKA's own open-source sensor-side library (github.com/kroshu/kuka-external-control-sdk, which
builds and parses the same datagrams): **no** import of robcal or of robcal's mocks, only the
standard library (``socket``, ``xml.etree``). It runs as a process of its own, so that a test can
let it die; it writes what it received and did to a log file (JSON lines), its own account.

The exchange, as the manual describes it:

- The controller is the UDP client. Once RSI runs (``RSI_ON`` then ``RSI_MOVECORR``) it sends a
  datagram every cycle (4 ms with ``#IPO_FAST``, 12 ms with ``#IPO``) to the sensor's address
  (``IP_NUMBER`` / ``PORT`` of the configuration file), never waiting for an answer:
  ``<Rob Type="KUKA">`` with the configured SEND elements, here ``<RIst X= Y= Z= A= B= C=/>``
  (the actual Cartesian pose, mm and degrees), ``<AIPos A1= … A6=/>`` (the actual axes,
  degrees), ``<Delay D=""/>`` (the late packets counted) and ``<IPOC>`` (the controller's time
  stamp, in ms: it grows by the cycle time).
- The sensor answers each datagram with ``<Sen Type="SENTYPE">``, the RECEIVE elements (here
  ``<Stop>``, ``<RKorr X= Y= Z= A= B= C=/>`` or ``<AKorr A1= … A6=/>``) and the same
  ``<IPOC>``, within the cycle. An answer that does not arrive before the next datagram is due
  is a late packet: counted (``Delay``), the RECEIVE elements keep their last value (``HOLDON``
  = 1), and when the late packets reach the ETHERNET object's ``Timeout`` RSI stops (no more
  datagrams; the robot stops).
- ``#ABSOLUTE`` corrections: the commanded pose is the pose at RSI start corrected by the total
  ``RKorr`` (translation added in the base frame, the rotation Rz(A)·Ry(B)·Rx(C) applied about
  the base axes) or, with ``AKorr``, the axes at RSI start plus the correction.
- ``<Stop>1</Stop>`` (a RECEIVE element wired to a STOP object, mode ExitMoveCorr) ends
  ``RSI_MOVECORR``: the controller stops sending.

This peer's arm is ideal: it is where it was commanded one cycle earlier (``RIst`` of the next
datagram); with ``RKorr`` it has no kinematics, so ``AIPos`` stays at the start axes. A reply
counts when it is in the socket at the deadline (no kernel time stamps: a peer that is itself
late accepts a reply that came in while it was held up, and its schedule slips instead of
sending a burst).

Faults (``--fault KIND --after-mm X [--count N]``), fired by the peer itself when the applied
correction has moved ``X`` mm (or degrees, with AKorr) from the start, at that cycle:
``freeze`` (no more datagrams; the process stays and logs whatever still arrives), ``malformed``
(the next N datagrams cut in half: no readable XML, no IPOC), ``lose`` (the next N replies are
discarded: late packets), ``rsi_stop`` (the controller stops RSI on its own, as an E-stop, a
correction monitor or a program stop does: no more datagrams), ``die`` (the process kills
itself with SIGKILL: no clean-up, nothing more sent or logged).

Log events (one JSON object per line, flushed at once): ``started``, ``first_reply``, ``late``,
``ignored`` (a datagram that is no answer to the current cycle), ``fault``, ``stop`` (Stop = 1
arrived: the correction and pose then), ``rsi_stopped`` (why), ``after_end`` (a datagram that
arrived after RSI ended), ``exit``.

Usage: ``python rsi_peer.py --send-to HOST:PORT --log FILE [--cycle-ms 12] [--correction
cartesian|joint] [--timeout 100] [--fault KIND --after-mm X --count N]``; it ends when its stdin
closes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import sys
import threading
import time
import xml.etree.ElementTree as ET

CART = ("X", "Y", "Z", "A", "B", "C")
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")


# ---- KUKA A, B, C: R = Rz(A) · Ry(B) · Rx(C), degrees --------------------------------------------
def abc_to_matrix(a: float, b: float, c: float) -> list[list[float]]:
    ca, sa = math.cos(math.radians(a)), math.sin(math.radians(a))
    cb, sb = math.cos(math.radians(b)), math.sin(math.radians(b))
    cc, sc = math.cos(math.radians(c)), math.sin(math.radians(c))
    return [[ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
            [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
            [-sb, cb * sc, cb * cc]]


def matrix_to_abc(r: list[list[float]]) -> tuple[float, float, float]:
    b = math.atan2(-r[2][0], math.hypot(r[0][0], r[1][0]))
    a = math.atan2(r[1][0], r[0][0])
    c = math.atan2(r[2][1], r[2][2])
    return math.degrees(a), math.degrees(b), math.degrees(c)


def matmul(p: list[list[float]], q: list[list[float]]) -> list[list[float]]:
    return [[sum(p[i][k] * q[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


class RsiPeer:
    """The controller side of one RSI session (see the module docstring)."""

    def __init__(self, send_to: tuple[str, int], log_path: str, *, cycle_ms: int = 12,
                 correction: str = "cartesian", sen_type: str = "ImFree", timeout: int = 100,
                 start_pose: tuple[float, ...] = (1200.0, 100.0, 900.0, 170.0, 10.0, 175.0),
                 start_axes: tuple[float, ...] = (10.0, -80.0, 100.0, 5.0, 40.0, -10.0),
                 ipoc_start: int = 4_000_000, precision: int = 4, fault: str | None = None,
                 after_mm: float = 2.0, count: int = 1) -> None:
        if cycle_ms not in (4, 12):
            raise ValueError("cycle_ms: 4 (#IPO_FAST) or 12 (#IPO)")
        self.send_to = send_to
        self.period = cycle_ms / 1000.0
        self.step = cycle_ms  # IPOC in ms
        self.correction = correction
        self.sen_type = sen_type
        self.timeout = timeout
        self.start_pose = tuple(float(v) for v in start_pose)
        self.start_axes = tuple(float(v) for v in start_axes)
        self.ipoc = ipoc_start
        self.precision = precision
        self.fault, self.after, self.count = fault, after_mm, count
        self.corr = [0.0] * 6  # the correction held (HOLDON = 1)
        self.late = 0
        self.replied = False
        self.malformed_left = self.lose_left = 0
        self.ended = threading.Event()
        self._log = open(log_path, "a", buffering=1, encoding="utf-8")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))

    def note(self, event: str, **kw: object) -> None:
        self._log.write(json.dumps({"event": event, "t": time.monotonic(), **kw}) + "\n")

    # ---- the arm -------------------------------------------------------------------------------
    def pose(self) -> tuple[float, ...]:
        x, y, z, a, b, c = self.start_pose
        if self.correction != "cartesian":
            return self.start_pose
        dx, dy, dz, da, db, dc = self.corr
        r = matmul(abc_to_matrix(da, db, dc), abc_to_matrix(a, b, c))
        return (x + dx, y + dy, z + dz, *matrix_to_abc(r))

    def axes(self) -> tuple[float, ...]:
        if self.correction == "cartesian":
            return self.start_axes
        return tuple(q + d for q, d in zip(self.start_axes, self.corr, strict=True))

    def moved(self) -> float:
        if self.correction == "cartesian":
            return math.sqrt(sum(v * v for v in self.corr[:3]))
        return max(abs(v) for v in self.corr)

    # ---- datagrams -----------------------------------------------------------------------------
    def datagram(self) -> bytes:
        f = f"{{:.{self.precision}f}}"
        rist = " ".join(f'{k}="{f.format(v)}"' for k, v in zip(CART, self.pose(), strict=True))
        aipos = " ".join(f'{k}="{f.format(v)}"' for k, v in zip(AXES, self.axes(), strict=True))
        text = (f'<Rob Type="KUKA"><RIst {rist}/><AIPos {aipos}/><Delay D="{self.late}"/>'
                f"<IPOC>{self.ipoc}</IPOC></Rob>")
        return text.encode("ascii")

    def parse(self, data: bytes) -> tuple[int, bool, list[float] | None] | str:
        """(IPOC, Stop, correction or None) of a ``<Sen>`` answer, or why it is none."""
        try:
            root = ET.fromstring(data)
        except ET.ParseError as exc:
            return f"not XML: {exc}"
        if root.tag != "Sen" or root.get("Type") != self.sen_type:
            return f"root <{root.tag} Type={root.get('Type')!r}>"
        ipoc = root.findtext("IPOC", "").strip()
        if not ipoc.isdigit():
            return "no IPOC"
        stop = root.findtext("Stop", "0").strip() == "1"
        tag, keys = ("RKorr", CART) if self.correction == "cartesian" else ("AKorr", AXES)
        el = root.find(tag)
        corr = None
        if el is not None:
            try:
                corr = [float(el.get(k, "0")) for k in keys]
            except ValueError:
                return f"<{tag}> not numbers"
        return int(ipoc), stop, corr

    # ---- the cycle -----------------------------------------------------------------------------
    def run(self) -> None:
        self.note("started", ipoc=self.ipoc, cycle_ms=self.step, correction=self.correction,
                  start_pose=self.start_pose, start_axes=self.start_axes, timeout=self.timeout)
        due = time.monotonic()
        end = None
        while not self.ended.is_set():
            if self.fault and self.moved() >= self.after:
                kind, self.fault = self.fault, None
                self.note("fault", kind=kind, ipoc=self.ipoc, correction=self.corr)
                if kind == "die":
                    os.kill(os.getpid(), signal.SIGKILL)
                elif kind in ("freeze", "rsi_stop"):
                    end = kind
                    if kind == "rsi_stop":
                        self.note("rsi_stopped", reason="stopped by the controller", ipoc=self.ipoc)
                    break
                elif kind == "malformed":
                    self.malformed_left = self.count
                elif kind == "lose":
                    self.lose_left = self.count
            data = self.datagram()
            if self.malformed_left:
                self.malformed_left -= 1
                data = data[: len(data) // 2]
            self.sock.sendto(data, self.send_to)
            deadline = max(due, time.monotonic()) + self.period  # a late peer slips, never bursts
            answer = self.collect(deadline)
            if answer is not None and self.lose_left:
                self.lose_left -= 1
                self.note("ignored", ipoc=self.ipoc, why="lost on the way (fault)")
                answer = None
            if answer is None:
                self.late += 1
                self.note("late", ipoc=self.ipoc, late=self.late)
                if self.late >= self.timeout:
                    end = "timeout"
                    self.note("rsi_stopped", reason=f"{self.late} late packets (Timeout {self.timeout})",
                              ipoc=self.ipoc)
                    break
            else:
                stop, corr = answer
                if not self.replied:
                    self.replied = True
                    self.note("first_reply", ipoc=self.ipoc)
                if corr is not None:
                    self.corr = corr
                if stop:
                    end = "stop"
                    self.note("stop", ipoc=self.ipoc, correction=self.corr, pose=self.pose(),
                              axes=self.axes(), late=self.late)
                    break
            self.ipoc += self.step
            due = deadline
        if end is not None:
            self.linger()

    def collect(self, deadline: float) -> tuple[bool, list[float] | None] | None:
        """The answer to the current datagram, read until ``deadline`` (and what is waiting then)."""
        answer = None
        while True:
            left = deadline - time.monotonic()
            if left > 0:
                self.sock.settimeout(left)
            else:
                self.sock.setblocking(False)
            try:
                data, _ = self.sock.recvfrom(65536)
            except (BlockingIOError, TimeoutError):
                return answer
            got = self.parse(data)
            if isinstance(got, str):
                self.note("ignored", ipoc=self.ipoc, why=got)
            elif got[0] != self.ipoc or answer is not None:
                self.note("ignored", ipoc=self.ipoc, why=f"IPOC {got[0]}")
            else:
                answer = got[1], got[2]

    def linger(self) -> None:
        """RSI is over: nothing more is sent; whatever still arrives is logged."""
        self.sock.settimeout(0.05)
        while not self.ended.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            got = self.parse(data)
            self.note("after_end", stop=not isinstance(got, str) and got[1],
                      ipoc=None if isinstance(got, str) else got[0])

    def close(self) -> None:
        self.note("exit")
        self._log.close()
        self.sock.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="a KUKA controller running RSI (test peer)")
    ap.add_argument("--send-to", required=True, help="the sensor's HOST:PORT")
    ap.add_argument("--log", required=True)
    ap.add_argument("--cycle-ms", type=int, default=12)
    ap.add_argument("--correction", choices=("cartesian", "joint"), default="cartesian")
    ap.add_argument("--sen-type", default="ImFree")
    ap.add_argument("--timeout", type=int, default=100)
    ap.add_argument("--fault", choices=("freeze", "malformed", "lose", "rsi_stop", "die"))
    ap.add_argument("--after-mm", type=float, default=2.0)
    ap.add_argument("--count", type=int, default=1)
    a = ap.parse_args(argv)
    host, port = a.send_to.rsplit(":", 1)
    peer = RsiPeer((host, int(port)), a.log, cycle_ms=a.cycle_ms, correction=a.correction,
                   sen_type=a.sen_type, timeout=a.timeout, fault=a.fault, after_mm=a.after_mm,
                   count=a.count)

    def watch_stdin() -> None:
        sys.stdin.read()
        peer.ended.set()
    threading.Thread(target=watch_stdin, daemon=True).start()
    try:
        peer.run()
    finally:
        peer.close()


if __name__ == "__main__":
    main()
