"""Process-wide real-time settings for the RSI loop and kernel receive timestamps.

While an RSI session runs: garbage collection frozen and disabled (young-generation collections
are run by the loop between cycles), a short interpreter switch interval; the loop asks for
SCHED_FIFO and a CPU mask when configured.
"""

from __future__ import annotations

import gc
import socket
import struct
import sys
import threading
from typing import Any

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux value (SO_TIMESTAMPNS_OLD)


_RT_LOCK = threading.Lock()
_RT_STATE: dict[str, Any] = {"users": 0, "gc_enabled": True, "interval": 0.005}


def realtime_enter(switch_interval_s: float) -> None:
    """Process-wide settings while any RSI driver is connected (reference-counted): gc frozen
    and disabled, a short interpreter switch interval."""
    with _RT_LOCK:
        if _RT_STATE["users"] == 0:
            _RT_STATE["gc_enabled"] = gc.isenabled()
            _RT_STATE["interval"] = sys.getswitchinterval()
            gc.collect()
            gc.freeze()
            gc.disable()
        _RT_STATE["users"] += 1
        sys.setswitchinterval(min(switch_interval_s, sys.getswitchinterval()))


def realtime_exit() -> None:
    with _RT_LOCK:
        _RT_STATE["users"] -= 1
        if _RT_STATE["users"] == 0:
            sys.setswitchinterval(_RT_STATE["interval"])
            gc.unfreeze()
            if _RT_STATE["gc_enabled"]:
                gc.enable()


def kernel_stamp_ns(anc: list[tuple[int, int, bytes]]) -> int:
    """The kernel's receive time (CLOCK_REALTIME, ns) from SO_TIMESTAMPNS ancillary data, or 0."""
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack_from("qq", data)
            return sec * 1_000_000_000 + nsec
    return 0

