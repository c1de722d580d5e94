"""Six CiA 402 servo drives on one CAN bus: the joints of the simulated arm.

Each drive is a :class:`canopen.LocalNode` with the object dictionary of the shipped EDS file
(``mocks/devices/can/cia402_drive.eds``): canopen's SDO server answers the driver's reads and writes
(aborts included: a write to a read-only object is ``0x06010002``), its NMT slave follows the
NMT commands and produces the heartbeat at the period the driver writes to 0x1017, its PDO
maps are the ones the driver configures through SDO (re-read from the object dictionary on
each NMT start), its EMCY producer reports faults. What is written in :mod:`.cia402_drive` is
the *drive*: the CiA 402 state machine driven by the controlword (0x6040), the statusword (0x6041), and
profile-position mode (0x6060 = 1) with its handshake: a rising edge of controlword bit 4 takes
the target (0x607A; bit 6 relative), acknowledged by statusword bit 12 until bit 4 falls; a
trapezoidal profile from the profile velocity / acceleration / deceleration (0x6081/83/84) on
the cell's clock; bit 10 target reached (within the position window 0x6067); bit 8 halts with
the deceleration; bit 13 following error; targets outside the software limits (0x607D) fault.

Positions are encoder counts; the arm's joint *i* is ``sign_i · (counts_i − zero_i) · 2π /
counts_per_rev_i`` (rad). The six positions move the one simulated arm
(``cell.robot.set_joints``): that, the bus (with its faults) and the drives' common clock are
this module. The mock does not import the driver: it speaks CANopen through canopen's own
node classes and the bus through python-can.

**Faults** (``cell.faults``, target "robot"): ``drive_fault`` (params ``joint`` 1-based, default
1; ``code`` the CiA 402 error code, default 0x8611 following error; ``when = "moving"`` only
while a move runs; ``after_moves = N`` not before the arm's N-th move, an event rather than a
time): the drive enters Fault, stops, sets 0x603F and sends an EMCY; ``heartbeat_lost``
(params ``joint``, ``when``, ``after_moves``): the drive goes silent (no heartbeat, PDO or SDO
answer) for the rest of the session; ``can_drop`` (counted: the next ``count`` frames the
mock would receive are lost; a window with ``params.rate`` drops that fraction of them);
``bus_off`` (window): the mock's CAN controller is off the bus for ``duration_s``: nothing in,
nothing out, heartbeats included.

**Heartbeat consumer** (CiA 301 0x1016, in the EDS): an entry (producer node id << 16 | time ms)
the driver writes is monitored from the producer's first heartbeat on; a heartbeat missing for
longer than the time is a heartbeat event: EMCY 0x8130 and the reaction of the abort connection
option code 0x6007 (0 none, 1 Fault, 2 disable voltage, 3 quick stop). ``flicker_counts``: an
encoder at rest reports its position plus 0 or that many counts (per read, the cell's RNG).
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from typing import Any

import canopen
import numpy as np

from robcal.tomlcheck import Option, Reader, read_options

from .cia402_drive import (
    EDS_NAME,
    ERR_FOLLOWING,
    ERR_HEARTBEAT,
    ERR_LIMIT,
    STATE_WORDS,
    Axis,
    MockDrive,
    Trapezoid,
    eds_path,
)

__all__ = ["EDS_NAME", "ERR_FOLLOWING", "ERR_HEARTBEAT", "ERR_LIMIT", "LOOPBACK_GROUP", "STATE_WORDS",
           "Axis", "Cia402ArmMock", "MockDrive", "Trapezoid", "axes_from", "eds_path", "free_udp_port",
           "mock_options", "start_mock"]

log = logging.getLogger(__name__)

class _MockNetwork(canopen.Network):
    """canopen's network with the mock's bus faults: frames the mock would receive can be lost
    (``can_drop``) and nothing passes while its controller is bus-off (``bus_off``)."""

    #: canopen's notifier waits this long per receive (its default 1 s is also how long
    #: ``disconnect`` waits for the reader to notice): a mock that stops within a tick
    NOTIFIER_CYCLE = 0.05

    def __init__(self, cell: Any) -> None:
        super().__init__()
        self.cell = cell
        self.dropped = 0

    def _off(self) -> bool:
        return self.cell.faults.active("robot", "bus_off") is not None

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        faults = self.cell.faults
        if self._off() or faults.take("robot", "can_drop") is not None:
            self.dropped += 1
            return
        window = faults.active("robot", "can_drop")
        if window is not None and self.cell.rng.random() < float(window.params.get("rate", 0.5)):
            self.dropped += 1
            return
        super().notify(can_id, data, timestamp)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if self._off():
            return
        super().send_message(can_id, data, remote)


class Cia402ArmMock:
    """Six (or ``len(axes)``) CiA 402 drives on one python-can bus, moving the cell's arm.

    ``bus``: the keyword arguments of :func:`can.Bus` (``interface``, ``channel``, ``bitrate``,
    ``port`` for ``udp_multicast``, ...). ``tick_s``: wall seconds between updates of the
    profiles and the arm.
    """

    def __init__(self, cell: Any, axes: list[Axis], bus: dict[str, Any], *, tick_s: float = 0.002) -> None:
        n = cell.robot.nominal.n_joints
        if len(axes) != n:
            raise ValueError(f"{len(axes)} drives for a {n}-joint arm")
        if len({a.node_id for a in axes}) != n:
            raise ValueError("node ids must differ")
        self.cell = cell
        self.axes = axes
        self.bus_kwargs = dict(bus)
        self.tick_s = tick_s
        self.lock = threading.RLock()
        self.network = _MockNetwork(cell)
        self.drives = [MockDrive(self, i, a) for i, a in enumerate(axes)]
        q = cell.robot.joints_rad
        for d, a, qi in zip(self.drives, axes, q, strict=True):
            d.position = float(round(a.to_counts(float(qi))))
            d.node.data_store.setdefault(0x607A, {})[0] = int(d.position).to_bytes(4, "little", signed=True)
            limits = cell.robot.nominal.joint_limits_rad[d.index]
            lo, hi = sorted((a.to_counts(float(limits[0])), a.to_counts(float(limits[1]))))
            d.node.data_store.setdefault(0x607D, {}).update(
                {1: math.ceil(lo).to_bytes(4, "little", signed=True),
                 2: math.floor(hi).to_bytes(4, "little", signed=True)})
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._bus_was_off = False
        #: set-points the arm has taken (joint 1's), for faults that wait for the N-th move
        self.moves = 0
        #: encoder flicker at standstill: a drive at rest reports its position plus 0 or this
        #: many counts (drawn per read from the cell's RNG), as a real encoder sitting on a count
        #: edge does; ``flickers`` counts the reads that were off by it
        self.flicker_counts = 0
        self.flickers = 0

    def flicker(self, d: MockDrive) -> int:
        """The flicker of drive ``d``'s position actual now (0 while it moves)."""
        if not self.flicker_counts or d.moving or d.speed != 0.0:
            return 0
        if self.cell.rng.random() < 0.5:
            return 0
        self.flickers += 1
        return int(self.flicker_counts)

    def start(self) -> Cia402ArmMock:
        self.network.connect(**self.bus_kwargs)
        for d in self.drives:
            d.attach(self.network)
        self.network.subscribe(0x80, self._on_sync)
        self._thread = threading.Thread(target=self._run, name="cia402-mock", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for d in self.drives:
            if not d.dead:
                try:
                    d.detach()
                except Exception:  # pragma: no cover - shutting down anyway
                    pass
        try:
            self.network.disconnect()
        except Exception:  # pragma: no cover
            pass

    def __enter__(self) -> Cia402ArmMock:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def check(self) -> None:
        if self._error is not None:
            raise self._error

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            self._update(self.cell.clock.now())
            for d in self.drives:
                d.on_sync()

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.tick_s):
                with self.lock:
                    now = self.cell.clock.now()
                    self._faults()
                    self._update(now)
                    wall = time.monotonic()
                    for d in self.drives:
                        d.check_consumer(wall)
                    for d in self.drives:
                        d.send_event_pdos(now)
        except BaseException as exc:  # stored, re-raised by check()
            log.exception("CiA 402 mock failed")
            self._error = exc

    def _joint_of(self, fault: Any) -> MockDrive:
        j = int(fault.params.get("joint", 1))
        if not 1 <= j <= len(self.drives):
            raise ValueError(f"fault {fault.kind}: joint {j} outside 1..{len(self.drives)}")
        return self.drives[j - 1]

    def _faults(self) -> None:
        faults = self.cell.faults
        moving = any(d.moving for d in self.drives)
        for kind in ("drive_fault", "heartbeat_lost"):
            pending = faults.pending("robot", kind)
            if not pending or (pending[0].params.get("when") == "moving" and not moving) \
                    or int(pending[0].params.get("after_moves", 0)) > self.moves:
                continue
            f = faults.take("robot", kind)
            if f is None:
                continue
            d = self._joint_of(f)
            if kind == "drive_fault":
                d.fault(int(f.params.get("code", ERR_FOLLOWING)))
            elif not d.dead:
                d.go_silent()
        off = faults.active("robot", "bus_off") is not None
        if off != self._bus_was_off:
            self._bus_was_off = off
            for d in self.drives:
                if d.dead:
                    continue
                if off:
                    d.stop_heartbeat()
                else:
                    d.node.nmt.start_heartbeat(d.raw(0x1017))

    def _update(self, now: float) -> None:
        for d in self.drives:
            d._advance(now)
            if d.state == "quick_stop_active" and not d.moving and not 5 <= d.raw(0x605A) <= 8:
                d.state = "switch_on_disabled"  # CiA 402 transition 12: quick stop option code 0-4
        q = np.array([a.to_rad(d.position) for a, d in zip(self.axes, self.drives, strict=True)])
        try:
            self.cell.robot.set_joints(q)
        except Exception:
            # the arm left its mechanical range: every drive still moving runs into its stop
            for d in self.drives:
                if d.moving:
                    d.limit_active = True
                    d.fault(ERR_LIMIT)

    # ---- introspection for tests -------------------------------------------------------------
    @property
    def dropped_frames(self) -> int:
        return self.network.dropped


def mock_options(n: int) -> dict[str, Option]:
    """What each key of ``[mock.cia402_can]`` takes, for an arm of ``n`` joints (the drives'
    scaling defaults to the driver's, :func:`axes_from`)."""
    return {"node_ids": Option("integers", min=1, max=127, length=n),
            "counts_per_rev": Option("numbers", min=0.0, min_open=True, length=n),
            "sign": Option("integers", min=-1, max=1, length=n),
            "zero_counts": Option("integers", length=n),
            "tick_ms": Option("number", min=0.0, min_open=True),
            "flicker_counts": Option("integer", min=0)}


def free_udp_port() -> int:
    """A UDP port free on the IPv6 loopback a moment ago (for a udp_multicast bus)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        return int(s.getsockname()[1])


#: the interface-local IPv6 multicast group of a dry-run's bus: scope ff01 never leaves the host
#: (RFC 4291 §2.7), so the bus between the mock process and the driver is loopback-only
LOOPBACK_GROUP = "ff01::7262:6361:6c"


def axes_from(table: dict[str, Any], driver: dict[str, Any], n: int, where: str) -> list[Axis]:
    """The drives' scaling: ``[mock.cia402_can]`` keys, else the driver's (the drives are wired as
    the robot's config says), else node ids 1..n and 2^20 counts per revolution."""
    def get(key: str, default: list[Any]) -> list[Any]:
        v = table.get(key, driver.get(key, default))
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"{f'{where}: ' if where else ''}{key} must be a list of {n} values, "
                             f"got {v!r}")
        return v
    ids = get("node_ids", list(range(1, n + 1)))
    cpr = get("counts_per_rev", [2.0**20] * n)
    sign = get("sign", [1] * n)
    zero = get("zero_counts", [0] * n)
    return [Axis(int(i), float(c), int(s), int(z)) for i, c, s, z in zip(ids, cpr, sign, zero, strict=True)]


def start_mock(cell: Any, table: dict[str, Any], request: Any) -> Any:
    """The mock registry's factory (:mod:`robcal.mocks.serve`): the arm's drives on the bus the
    driver's options name, or, for a dry-run (``request.loopback``), on a ``udp_multicast`` bus
    in the interface-local group :data:`LOOPBACK_GROUP` on a free port (the overrides point the
    driver at it)."""
    from robcal.mocks.serve import RunningMock

    n = cell.robot.nominal.n_joints
    own = read_options(Reader(table, request.where, request.file), mock_options(n))
    opts = request.driver_options
    scaling = {k: list(v) for k, v in own.items()
               if k in ("node_ids", "counts_per_rev", "sign", "zero_counts")}
    try:  # the driver's scaling where the table has none; request.error names the file and table
        axes = axes_from(scaling, opts, n, "")
    except (TypeError, ValueError) as exc:
        raise request.error(str(exc)) from exc
    if any(a.sign not in (1, -1) for a in axes):
        raise request.error(f"sign must hold 1 or -1 per joint, got {[a.sign for a in axes]}")
    tick_ms = float(own.get("tick_ms", 2.0))
    flicker = int(own.get("flicker_counts", 0))
    overrides: dict[str, Any] = {}
    if request.loopback:
        port = free_udp_port()
        bus = {"interface": "udp_multicast", "channel": LOOPBACK_GROUP, "port": port}
        overrides = {"interface": "udp_multicast", "channel": LOOPBACK_GROUP, "bus": {"port": port}}
    else:
        bus = {"interface": opts.get("interface", "virtual"), "channel": opts.get("channel", "robcal")}
        if opts.get("bitrate"):
            bus["bitrate"] = opts["bitrate"]
        bus.update(opts.get("bus", {}))
    mock = Cia402ArmMock(cell, axes, bus, tick_s=tick_ms / 1000.0)
    mock.flicker_counts = flicker
    mock.start()
    ids = ", ".join(str(a.node_id) for a in axes)
    address = {"interface": bus["interface"], "channel": bus["channel"],
               "node_ids": [a.node_id for a in axes],
               "controller": "CiA 402 drives (mock)"}
    if "port" in bus:
        address["port"] = bus["port"]
    return RunningMock(address=address, driver_options=overrides, close=mock.stop, check=mock.check,
                       text=f"CiA 402 drives {ids} on {bus['interface']} {bus['channel']}"
                            + (f" port {bus['port']}" if "port" in bus else ""), device=mock)
