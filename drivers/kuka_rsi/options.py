"""Options of the ``kuka-rsi`` driver: one frozen dataclass, validated on construction.

KUKA units (mm, degrees) as the controller's RSI context writes them; the driver converts.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from robcal.drivers.options import check_numbers, positive
from robcal.errors import ConfigError
from robcal.net import parse_hostport


@dataclass(frozen=True)
class KukaRsiOptions:
    """Options of the ``kuka-rsi`` driver (the ``[robot]`` table with ``driver = "kuka-rsi"``).

    Network: ``host``/``port`` to bind (the ethernet XML's ``IP_NUMBER``/``PORT``; port 0 picks a
    free one, see :meth:`KukaRsiRobot.bind`). Protocol: ``sen_type`` (the XML's ``SENTYPE``),
    ``correction`` ("cartesian" → ``RKorr``, "joint" → ``AKorr``), tag names of the correction
    elements, ``stop_element`` (send ``<Stop>``, KUKA SDK style), ``reply_decimals``,
    ``cycle_ms`` (None: from the IPOC step: 4/12 on KR C4, a step of 1 = RSI 2.x at 12 ms).
    Limits: ``corr_limit_mm`` per axis and ``corr_limit_deg`` (rotation angle) of ``RKorr``,
    ``axis_corr_limit_deg`` per axis of ``AKorr``, all relative to the pose at RSI start; they
    must not exceed the RSI context's POSCORR/AXISCORR limits. ``corr_mon_mm`` / ``corr_mon_deg``:
    the context's POSCORRMON MaxTrans (the norm of the translation, mm) and MaxRotAngle (deg),
    beyond which the controller stops RSI (None: not known, only the per-axis limits bound the
    correction); with the limits they are the driver's ``Capabilities.correction_range``, which
    the pre-flight checks every target against. Motion: accelerations and jerks (the speed comes
    with each move), angular speed of Cartesian moves. Arrival: a move returns
    when the profile has been sent and ``RIst``/``AIPos`` are within ``arrive_tol_*`` of the
    target. Timing: ``connect_timeout_s`` for the first frame, ``receive_timeout_s`` of silence
    that means RSI stopped; ``max_late_cycles``: fault when the controller's late count grows by
    more than this (None: leave it to the controller's ``Timeout``). Peers: ``controller``
    (``"HOST"`` or ``"HOST:PORT"``: only this sender is the controller; None: the first peer
    that sends a well-formed frame, then locked); datagrams from anyone else are dropped and
    counted. ``max_malformed_frames``: the session fails after this many malformed frames in a
    row from the controller (each one is dropped, counted and not answered). Real time (the loop
    runs in its own process): ``rt_priority`` (its SCHED_FIFO priority, 0 = leave the scheduler
    alone; refused without CAP_SYS_NICE / an rtprio limit, which is logged), ``cpu`` (pin it),
    ``lock_memory`` (mlockall where the memlock limit allows it). Held cycles: every plan keeps
    each axis slow enough that ``held_cycles`` consecutive late or lost replies (the controller
    holding the last correction) stay within the drives' following tolerance
    ``drive_tolerance_deg`` for axes that brake at ``drive_brake_deg_s2``
    (:mod:`robcal.drivers.kuka_rsi.holds`, docs/kuka-rsi.md "How much hold an axis takes"; the
    defaults are the mock controller's drives; 0 held cycles: no such bound).
    """

    host: str = "0.0.0.0"
    port: int = 49152
    sen_type: str = "ImFree"
    correction: str = "cartesian"
    rkorr_tag: str = "RKorr"
    akorr_tag: str = "AKorr"
    stop_element: bool = True
    reply_decimals: int = 6
    cycle_ms: float | None = positive(None)
    corr_limit_mm: float = positive(500.0)
    corr_limit_deg: float = positive(30.0)
    axis_corr_limit_deg: float = positive(90.0)
    corr_mon_mm: float | None = positive(None)
    corr_mon_deg: float | None = positive(None)
    accel_mm_s2: float = positive(500.0)
    jerk_mm_s3: float = positive(5000.0)
    angular_speed_deg_s: float = positive(20.0)
    angular_accel_deg_s2: float = positive(60.0)
    angular_jerk_deg_s3: float = positive(600.0)
    joint_accel_deg_s2: float = positive(60.0)
    joint_jerk_deg_s3: float = positive(600.0)
    arrive_tol_mm: float = positive(0.01)
    arrive_tol_deg: float = positive(0.005)
    connect_timeout_s: float = positive(10.0)
    receive_timeout_s: float = positive(1.0)
    max_late_cycles: int | None = None
    controller: str | None = None
    max_malformed_frames: int = 5
    rt_priority: int = 70
    cpu: int | None = None
    lock_memory: bool = True
    held_cycles: int = 8
    drive_tolerance_deg: float = positive(0.5)
    drive_brake_deg_s2: float = positive(1000.0)

    def __post_init__(self) -> None:
        if self.correction not in ("cartesian", "joint"):
            raise ValueError(f"correction must be 'cartesian' or 'joint', not {self.correction!r}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port {self.port} outside 0..65535")
        check_numbers(self)
        if not 0 <= self.reply_decimals <= 9:
            raise ValueError("reply_decimals must be 0..9")
        if not 0 <= self.rt_priority <= 99:
            raise ValueError("rt_priority must be 0..99")
        if not (isinstance(self.max_malformed_frames, int) and self.max_malformed_frames >= 1):
            raise ValueError("max_malformed_frames must be a count >= 1")
        if not (isinstance(self.held_cycles, int) and not isinstance(self.held_cycles, bool)
                and 0 <= self.held_cycles <= 100):
            raise ValueError("held_cycles must be a count in 0..100 (consecutive held cycles to absorb)")
        if self.controller is not None:
            controller_address(self.controller)

    @property
    def controller_address(self) -> tuple[str | None, int | None]:
        """(host, port or None) of the configured controller, or (None, None)."""
        if self.controller is None:
            return None, None
        return controller_address(self.controller)


def controller_address(text: str) -> tuple[str, int | None]:
    """``"HOST"``, ``"HOST:PORT"``, ``"[v6]"`` or ``"[v6]:PORT"`` → (host, port or None). The host
    is a numeric IP address (the controller's RSI interface), the port 1..65535; the HOST:PORT
    form is read by :func:`robcal.net.parse_hostport`."""
    t = str(text).strip()
    expected = f"option 'controller' must be HOST or HOST:PORT (a numeric IP address), not {text!r}"
    port: int | None = None
    if t.count(":") == 1 or (t.startswith("[") and not t.endswith("]")):
        try:
            host, port = parse_hostport(t, what="option 'controller'")
        except ConfigError:
            raise ValueError(expected) from None
        if port == 0:
            raise ValueError(f"option 'controller': port 0 is no sender's port (1..65535, or "
                             f"HOST alone for any port), in {text!r}")
    else:
        host = t[1:-1] if t.startswith("[") else t
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"option 'controller' must be a numeric IP address (the RSI interface's), "
                         f"not {host!r}") from None
    return host, port
