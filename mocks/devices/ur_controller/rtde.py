"""The UR mock's RTDE port (30004), served by the shared TCP server with an RTDE package framer.

UR's "Real-Time Data Exchange (RTDE) Guide", protocol version 2: request protocol version ``V``,
controller version ``v``, output recipes ``O`` (frequency + names; unknown or not-yet-existing
names are ``NOT_FOUND``), input recipes ``I`` (ids 1, 2, 3… per connection; a field another
connection writes is ``IN_USE``), start ``S`` / pause ``P``, data ``U`` both ways, text ``M``
from the client. After ``S`` every output recipe is sent at its frequency on the controller's
clock, on the recipe's period grid (:meth:`RtdeServer.publish`). A package that does not follow
the guide closes that client's connection; the others are served on.

The controller (:class:`~robcal.mocks.devices.ur_controller.controller.UrController`) owns the
state; this module reads it (versions, cycle rate, output registers) and writes the inputs a
client sends, under the controller's lock.
"""

from __future__ import annotations

import logging
import math
import re
import struct
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from robcal.mocks.devices._serving import Link
from robcal.mocks.devices.ur_controller.fields import INPUTS, OUTPUTS, TYPE_COUNT, TYPE_FORMATS, zero_of

if TYPE_CHECKING:
    from robcal.mocks.devices.ur_controller.controller import UrController

log = logging.getLogger(__name__)

# RTDE package types (the guide)
V_REQ, V_CTRL, T_MSG, T_DATA, T_OUT, T_IN, T_START, T_PAUSE = (
    ord("V"), ord("v"), ord("M"), ord("U"), ord("O"), ord("I"), ord("S"), ord("P"))


class Recipe:
    __slots__ = ("fmt", "freq", "id", "names", "next_t", "types")

    def __init__(self, rid: int, names: list[str], types: list[str], freq: float = 0.0) -> None:
        self.id = rid
        self.names = names
        self.types = types
        self.fmt = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))
        self.freq = freq
        self.next_t = -math.inf


class RtdeConn:
    """One RTDE client: its recipes and the link (``lock`` orders the packages sent to it)."""

    def __init__(self, cid: int, link: Link) -> None:
        self.id = cid
        self.link = link
        self.lock = threading.Lock()
        self.outputs: list[Recipe] = []
        self.inputs: dict[int, Recipe] = {}
        self.started = False

    @property
    def closed(self) -> bool:
        return self.link.closed

    def send(self, ptype: int, payload: bytes) -> None:
        with self.lock:
            self.send_locked(ptype, payload)

    def send_locked(self, ptype: int, payload: bytes) -> None:
        self.link.send(struct.pack(">HB", len(payload) + 3, ptype) + payload)

    def close(self) -> None:
        self.link.close()


class PackageBuffer:
    """Received bytes → whole RTDE packages (the 3-byte header ``>HB`` size, type included; a
    size below 3 is taken as a bare header, as the guide's packages are never shorter)."""

    overlong = 0  # a package is at most 65535 bytes: never too long

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while len(self._buf) >= 3:
            (size,) = struct.unpack(">H", self._buf[:2])
            size = max(size, 3)
            if len(self._buf) < size:
                break
            out.append(bytes(self._buf[:size]))
            del self._buf[:size]
        return out


class RtdeServer:
    """The RTDE side of the controller, a device of the shared TCP server (one package per
    ``handle``)."""

    def __init__(self, ctl: UrController) -> None:
        self.ctl = ctl
        self.conns: dict[int, RtdeConn] = {}  # id(link) → its connection
        self.owners: dict[str, int] = {}  # input field → connection id
        self.recipe_log: list[dict[str, Any]] = []
        self._next_cid = 1

    # ---- the server's calls ----------------------------------------------------------------
    def connected(self, link: Link) -> None:
        with self.ctl.lock:
            self.conns[id(link)] = RtdeConn(self._next_cid, link)
            self._next_cid += 1

    def disconnected(self, link: Link) -> None:
        with self.ctl.lock:
            conn = self.conns.pop(id(link), None)
            if conn is not None:
                for k in [k for k, v in self.owners.items() if v == conn.id]:
                    del self.owners[k]

    def handle(self, package: bytes, link: Link) -> None:
        conn = self.conns.get(id(link))
        if conn is None:
            return
        ptype = package[2]
        try:
            self.request(conn, ptype, package[3:])
        except (struct.error, ValueError, IndexError, KeyError) as exc:
            # a package that does not follow the guide (too short, bad fields): the controller
            # drops that client; the mock keeps serving everyone else
            log.error("mock UR: malformed RTDE package type %d from client %d (%s); "
                      "connection closed", ptype, conn.id, exc)
            conn.close()

    def started(self) -> list[RtdeConn]:
        """The connections whose output recipes run (call under the controller's lock)."""
        return [c for c in self.conns.values() if c.started]

    def close_all(self) -> None:
        for c in list(self.conns.values()):
            c.close()

    # ---- requests ----------------------------------------------------------------------------
    def request(self, conn: RtdeConn, ptype: int, body: bytes) -> None:
        if ptype == V_REQ:
            (ver,) = struct.unpack(">H", body[:2]) if len(body) >= 2 else (0,)
            conn.send(V_REQ, struct.pack(">B", 1 if ver == 2 else 0))
        elif ptype == V_CTRL:
            conn.send(V_CTRL, struct.pack(">IIII", *self.ctl.versions))
        elif ptype == T_OUT:
            self._setup_outputs(conn, body)
        elif ptype == T_IN:
            self._setup_inputs(conn, body)
        elif ptype == T_START:
            with conn.lock:
                ok = bool(conn.outputs)
                conn.send_locked(T_START, struct.pack(">B", 1 if ok else 0))
                conn.started = ok
        elif ptype == T_PAUSE:
            with conn.lock:
                conn.started = False
                conn.send_locked(T_PAUSE, struct.pack(">B", 1))
        elif ptype == T_DATA:
            self._data_in(conn, body)
        elif ptype == T_MSG:
            log.info("mock UR: RTDE text message from client %d: %r", conn.id, body)
        else:
            log.error("mock UR: RTDE package type %d (%r) is not in the protocol; ignored", ptype,
                      chr(ptype) if 32 <= ptype < 127 else "?")

    @staticmethod
    def _names(raw: bytes) -> list[str]:
        return [n.strip() for n in raw.decode("utf-8", "replace").split(",") if n.strip()]

    def _setup_outputs(self, conn: RtdeConn, body: bytes) -> None:
        ctl = self.ctl
        (freq,) = struct.unpack(">d", body[:8])
        names = self._names(body[8:])
        types = []
        for n in names:
            f = OUTPUTS.get(n)
            types.append(f.type if f is not None and f.available(ctl.major, ctl.minor) else "NOT_FOUND")
        ok = "NOT_FOUND" not in types and names and 0 < freq <= ctl.rate_hz
        with ctl.lock:
            self.recipe_log.append({"conn": conn.id, "kind": "output", "names": names,
                                    "frequency": freq, "ok": bool(ok)})
        rid = 0
        if ok:
            rid = len(conn.outputs) + 1
            conn.outputs.append(Recipe(rid, names, types, freq))
        elif names and "NOT_FOUND" not in types:
            log.error("mock UR: output frequency %g Hz outside (0, %g]", freq, ctl.rate_hz)
        conn.send(T_OUT, struct.pack(">B", rid) + ",".join(types).encode())

    def _setup_inputs(self, conn: RtdeConn, body: bytes) -> None:
        ctl = self.ctl
        names = self._names(body)
        types = []
        with ctl.lock:
            for n in names:
                f = INPUTS.get(n)
                if f is None or not f.available(ctl.major, ctl.minor):
                    types.append("NOT_FOUND")
                elif self.owners.get(n, conn.id) != conn.id:
                    types.append("IN_USE")
                else:
                    types.append(f.type)
            ok = bool(names) and all(t not in ("NOT_FOUND", "IN_USE") for t in types)
            if ok:
                for n in names:
                    self.owners[n] = conn.id
            self.recipe_log.append({"conn": conn.id, "kind": "input", "names": names, "ok": ok,
                                    "types": types})
        rid = 0
        if ok:
            rid = len(conn.inputs) + 1
            conn.inputs[rid] = Recipe(rid, names, types)
        conn.send(T_IN, struct.pack(">B", rid) + ",".join(types).encode())

    def _data_in(self, conn: RtdeConn, body: bytes) -> None:
        if not body:
            return
        rec = conn.inputs.get(body[0])
        if rec is None or len(body) != rec.fmt.size:
            log.error("mock UR: data package for unknown input recipe %d (or %d bytes, expected %s)",
                      body[0], len(body), rec.fmt.size if rec else "?")
            return
        vals = rec.fmt.unpack(body)[1:]
        with self.ctl.lock:
            i = 0
            for n, t in zip(rec.names, rec.types, strict=True):
                k = TYPE_COUNT.get(t, 1)
                self.ctl.inputs[n] = list(vals[i:i + k]) if k > 1 else vals[i]
                i += k

    # ---- output data ---------------------------------------------------------------------------
    def publish(self, conn: RtdeConn, state: dict[str, Any], *, late_s: float) -> None:
        """Send each recipe whose packet is due. A recipe's packets lie on its period grid
        (multiples of ``1 / frequency`` of robot time): a packet goes out when the cycle reaches
        its grid point, or at most ``late_s`` (one punctual iteration) after it. A starved mock,
        later than that, drops the packets it missed and resumes at the next grid point, as a
        controller skips packets and never sends them closer together than the period."""
        ctl = self.ctl
        tol = 1e-6  # s: float drift of the summed cycles
        with conn.lock:
            if not conn.started:
                return
            for r in conn.outputs:
                if ctl.t + tol < r.next_t:
                    continue
                step = 1.0 / r.freq
                k = math.floor((ctl.t + tol) / step)  # the grid point at or before now
                r.next_t = (k + 1) * step
                if ctl.t - k * step >= late_s - tol:
                    continue  # starved past this grid point: its packet is dropped
                vals: list[Any] = [r.id]
                for n in r.names:
                    v = state.get(n)
                    if v is None:
                        v = self._value(n, OUTPUTS[n].type)
                    if isinstance(v, list | tuple | np.ndarray):
                        vals.extend(v)
                    else:
                        vals.append(v)
                conn.send_locked(T_DATA, r.fmt.pack(*vals))
                ctl.packets_sent += 1

    def _value(self, name: str, typ: str) -> Any:
        ctl = self.ctl
        m = re.fullmatch(r"output_(int|double)_register_(\d+)", name)
        if m:
            i = int(m.group(2))
            return ctl.out_int[i] if m.group(1) == "int" else ctl.out_double[i]
        if name in ctl.inputs:
            return ctl.inputs[name]
        return zero_of(typ)
