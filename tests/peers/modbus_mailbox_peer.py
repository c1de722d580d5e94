"""A robot program serving the robcal-mailbox map, written from docs/modbus.md alone.

What a site engineer would write from the document (as configs/modbus/robcal_mailbox.script
does in URScript): holding registers 128-191 on pyModbusTCP's server, a control cycle that
publishes the flange pose, takes a command when a new number appears in 131, stops on 132 = 1,
and keeps the heartbeat watchdog as docs/modbus.md defines it ("Heartbeat and watchdog"): the
age of register 129 counts from the program's start or from the value's last change, and a move
running while the age exceeds 2 s stops with result 3, error 5. The sequence number's rules
(docs/modbus.md): any change of 131 is a command, 0 included; a number written while a move
runs is taken when that move has finished; result and error are written only when a command
ends (not cleared when it is taken); command codes other than 1 end at once with result 2,
error 6.

It shares **no** code with robcal or robcal's mocks (no robcal import): its own register
layout, int32 packing, motion (a straight line at the speed register's speed, A, B, C
interpolated) and clock (wall time). It logs what it received (``log``: ("stop", 1),
("trigger", seq), ("heartbeat", n)) and what its program did (("stopped", reason)).

Faults the test arms (``arm(kind)``); each fires at the first request served while a move runs:
``exception`` (that request answered with exception 04), ``drop`` (that request's connection
closed unanswered, not served), ``reset`` (from then on every request is served, then its
connection reset instead of answered), ``freeze`` (from then on every request is served and
its reply withheld until ``thaw()``), ``die`` (the device process dies: the program stops where
the arm is, every connection and the listener close, nothing more is served), ``fault`` (not a
request: the robot faults on its own a third of the way through the move, result 4, error 3).

Written against pyModbusTCP 0.3.1's server (``ModbusServer``, ``DataHandler``,
``DataHandler.Return``; its nested ``ModbusService`` request handler).
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

from pyModbusTCP.server import DataBank, DataHandler, ModbusServer

# docs/modbus.md, "robcal-mailbox"
VERSION, HEARTBEAT, COMMAND, SEQ, STOP, ACK, DONE, BUSY, INPOS, RESULT, ERROR, SPEED = range(128, 140)
TARGET, ACTUAL, JOINTS, TEXT = 140, 152, 164, 176
FIRST, LAST = 128, 191
HB_TIMEOUT_S = 2.0  # docs/modbus.md: the robot stops a move when the heartbeat stood still 2 s
R_REACHED, R_REJECTED, R_STOPPED, R_FAULT = 1, 2, 3, 4
E_PROTECTIVE, E_HEARTBEAT, E_COMMAND = 3, 5, 6


def to_regs(n: int) -> list[int]:
    """int32, two's complement, high word first."""
    hi, lo = struct.unpack(">HH", struct.pack(">i", int(n)))
    return [hi, lo]


def from_regs(hi: int, lo: int) -> int:
    return struct.unpack(">i", struct.pack(">HH", hi, lo))[0]


class _Handler(DataHandler):
    def __init__(self, peer: MailboxPeer) -> None:
        super().__init__(data_bank=DataBank(h_regs_size=256))
        self.peer = peer

    def read_h_regs(self, address, count, srv_info):
        return self.peer._serve(lambda: super(_Handler, self).read_h_regs(address, count, srv_info),
                                srv_info, address, count, None)

    def write_h_regs(self, address, words_l, srv_info):
        return self.peer._serve(lambda: super(_Handler, self).write_h_regs(address, words_l, srv_info),
                                srv_info, address, len(words_l), list(words_l))


class _Server(ModbusServer):
    """pyModbusTCP's server, keeping each connection's socket (to reset it) and polling its
    shutdown flag every 20 ms instead of 0.5 s (a test stops it quickly)."""

    class ModbusService(ModbusServer.ModbusService):
        def setup(self) -> None:
            super().setup()
            self.server.peer._sockets[self.request.getpeername()] = self.request

    def _serve(self) -> None:
        try:
            self._evt_running.set()
            self._service.serve_forever(poll_interval=0.02)
        except Exception:
            pass
        finally:
            self._evt_running.clear()


class MailboxPeer:
    """The robot side of robcal-mailbox on ``host``:``port`` (0: a free port)."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0,
                 pose: tuple[float, ...] = (1000.0, 0.0, 1200.0, 0.0, 90.0, 0.0),
                 hb_timeout_s: float = HB_TIMEOUT_S, cycle_s: float = 0.002,
                 time_scale: float = 1.0) -> None:
        self.pose = list(pose)  # mm, deg: x, y, z, A, B, C
        self.time_scale = time_scale  # the arm moves this much faster than the speed register says
        self.hb_timeout_s = hb_timeout_s
        self.cycle_s = cycle_s
        self.log: list[tuple[str, int | str]] = []
        self.changed = threading.Condition()
        self.armed: str | None = None
        self.link_fault: str | None = None  # "reset" / "freeze" once fired
        self._thawed = threading.Event()
        self._sockets: dict[tuple, socket.socket] = {}
        self._dead = False
        self._halt = threading.Event()
        self._hb_seen = time.monotonic()
        self.handler = _Handler(self)
        self.bank = self.handler.data_bank
        self.server = _Server(host=host, port=port, no_block=True, data_hdl=self.handler)
        self._program = threading.Thread(target=self._run, name="mailbox-peer", daemon=True)

    # ---- life cycle ----------------------------------------------------------------------------
    def start(self) -> MailboxPeer:
        self.server.start()
        self.server._service.peer = self
        self.port = self.server._service.server_address[1]
        self._program_ready = threading.Event()
        self._program.start()
        self._program_ready.wait(5.0)
        return self

    @property
    def url(self) -> str:
        return f"modbus://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self._halt.set()
        self._thawed.set()
        self._program.join(2.0)
        self.server.stop()
        for s in list(self._sockets.values()):
            try:
                s.close()
            except OSError:
                pass

    def __enter__(self) -> MailboxPeer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def arm(self, kind: str) -> None:
        assert kind in ("exception", "drop", "reset", "freeze", "die", "fault"), kind
        self.armed = kind

    def thaw(self) -> None:
        self._thawed.set()

    def received(self, what: str) -> list[int | str]:
        with self.changed:
            return [v for k, v in self.log if k == what]

    def _note(self, what: str, value: int | str) -> None:
        with self.changed:
            self.log.append((what, value))
            self.changed.notify_all()

    # ---- registers -------------------------------------------------------------------------------
    def get(self, address: int) -> int:
        return self.bank.get_holding_registers(address, 1)[0]

    def put(self, address: int, *words: int) -> None:
        self.bank.set_holding_registers(address, [w & 0xFFFF for w in words])

    def hb_age_s(self) -> float:
        """How long the heartbeat has stood still, as the program counts it."""
        return time.monotonic() - self._hb_seen

    def busy(self) -> bool:
        return self.get(BUSY) == 1

    # ---- requests (the server's threads) ---------------------------------------------------------
    def _serve(self, serve, srv_info, address: int, count: int, words: list[int] | None):
        if self._dead:
            raise OSError("the device process is gone")
        if not (FIRST <= address and address + count - 1 <= LAST):
            return DataHandler.Return(exp_code=2)  # outside the map
        fire = self.armed if self.armed is not None and self.busy() else None
        if fire in ("exception", "drop", "reset", "freeze", "die"):
            self.armed = None
        if fire == "exception":
            self._note("exception", 4)
            return DataHandler.Return(exp_code=4)
        if fire == "drop":
            self._note("drop", address)
            raise OSError("connection dropped (fault)")
        if fire == "die":
            self._die()
            raise OSError("the device process died (fault)")
        if fire in ("reset", "freeze"):
            self.link_fault = fire
        if words is not None:
            for i, w in enumerate(words):
                a = address + i
                if a == STOP and w == 1:
                    self._note("stop", w)
                elif a == SEQ:
                    self._note("trigger", w)
                elif a == HEARTBEAT:
                    self._note("heartbeat", w)
        answer = serve()
        if self.link_fault == "reset":
            sock = self._sockets.get((srv_info.client.address, srv_info.client.port))
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            raise OSError("connection reset (fault)")
        if self.link_fault == "freeze":
            self._thawed.wait(5.0)
        return answer

    def _die(self) -> None:
        self._note("died", "")
        self._dead = True
        self._halt.set()  # the program is gone with the process: the arm stays where it is
        listener = self.server._service.socket
        try:  # as when the process exits: connecting is refused from now on (a plain close
            listener.shutdown(socket.SHUT_RDWR)  # waits for the server thread's poll to end)
        except OSError:
            pass
        listener.close()
        threading.Thread(target=self.server.stop, daemon=True).start()
        for s in list(self._sockets.values()):
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # ---- the robot program (its own thread, one cycle every cycle_s) ------------------------------
    def _publish(self) -> None:
        regs: list[int] = []
        for i, v in enumerate(self.pose):
            regs += to_regs(round(v * 1000.0) if i < 3 else round(v * 10000.0))
        self.put(ACTUAL, *regs)

    def _target(self) -> list[float]:
        r = self.bank.get_holding_registers(TARGET, 12)
        n = [from_regs(r[2 * i], r[2 * i + 1]) for i in range(6)]
        return [n[i] / 1000.0 if i < 3 else n[i] / 10000.0 for i in range(6)]

    def _run(self) -> None:
        self.put(VERSION, 1)
        self.put(STOP, 0)
        self.put(BUSY, 0)
        self.put(INPOS, 1)
        self.put(JOINTS, *([0] * 12))
        last_seq = self.get(SEQ)  # a number left from an earlier session is not a command
        self.put(ACK, last_seq)
        self.put(DONE, last_seq)
        self._publish()
        last_hb = self.get(HEARTBEAT)
        hb_seen = self._hb_seen = time.monotonic()  # the watchdog counts from the program's start
        self._program_ready.set()
        move = None  # (seq, start pose, target, t0, duration)
        while not self._halt.wait(self.cycle_s):
            now = time.monotonic()
            hb = self.get(HEARTBEAT)
            if hb != last_hb:
                last_hb, hb_seen = hb, now
                self._hb_seen = now
            seq = self.get(SEQ)
            if move is None and seq != last_seq:
                last_seq = seq
                self.put(ACK, seq)
                if self.get(COMMAND) != 1:
                    self._finish(seq, R_REJECTED, E_COMMAND)
                    continue
                target = self._target()
                speed = self.get(SPEED) / 10.0 or 50.0  # 0.1 mm/s; 0: a slow default
                dist = math.dist(self.pose[:3], target[:3])
                self.put(INPOS, 0)
                self.put(BUSY, 1)
                move = (seq, list(self.pose), target, now, max(dist / speed / self.time_scale, 0.02))
                continue
            if move is None:
                if self.get(STOP) == 1:
                    self.put(STOP, 0)  # nothing to stop
                continue
            mseq, p0, p1, t0, duration = move
            s = min((now - t0) / duration, 1.0)
            self.pose = [a + (b - a) * s for a, b in zip(p0, p1, strict=True)]
            self._publish()
            if self.armed == "fault" and s >= 1 / 3:
                self.armed = None
                self._note("stopped", "protective stop")
                self._finish(mseq, R_FAULT, E_PROTECTIVE)
                move = None
            elif self.get(STOP) == 1 or now - hb_seen > self.hb_timeout_s:
                lost = now - hb_seen > self.hb_timeout_s
                self._note("stopped", "heartbeat lost" if lost else "stop")
                self.put(STOP, 0)
                self._finish(mseq, R_STOPPED, E_HEARTBEAT if lost else 0)
                move = None
            elif s >= 1.0:
                self.pose = list(p1)
                self._publish()
                self._finish(mseq, R_REACHED, 0)
                move = None

    def _finish(self, seq: int, result: int, error: int) -> None:
        """docs/modbus.md: result, error, in_position, busy = 0, and done_seq last."""
        self.put(RESULT, result)
        self.put(ERROR, error)
        text = {E_PROTECTIVE: "protective stop", E_HEARTBEAT: "heartbeat lost",
                E_COMMAND: "unknown command"}.get(error, "")
        raw = text.encode().ljust(32, b"\0")
        self.put(TEXT, *(raw[i] << 8 | raw[i + 1] for i in range(0, 32, 2)))
        self.put(INPOS, 1 if result == R_REACHED else 0)
        self.put(BUSY, 0)
        self.put(DONE, seq)
