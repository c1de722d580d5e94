"""Cycle statistics of an RSI session: what the loop counts and how it is reported."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

LAT_RING = 1 << 18  # latency samples kept (about 17 min at 4 ms)


@dataclass(frozen=True)
class RsiStats:
    """Cycle statistics since connect.

    ``cycles``: frames answered. ``late_cycles``: the controller's own late count (growth of
    ``<Delay D>``; the authority on whether replies arrived in time). ``missed_cycles``: IPOC
    values this driver did not answer (lost on the way, or drained because a newer frame was
    already waiting). ``stale_frames``: frames not answered because a newer one was waiting
    (drained), or an older/equal IPOC arrived (duplicate, reordered).
    ``latency_ms``: percentiles of the reply latency on this host, from the kernel's receive
    timestamp of the datagram (SO_TIMESTAMPNS: includes waking up the loop process) to the
    reply handed to the kernel (p50, p90, p99, p99.9, max). ``slow_replies``: replies that took
    longer than half a cycle. ``max_gc_ms``: the longest young-generation collection the loop
    ran. ``strangers``: datagrams from senders other than the locked controller (dropped).
    ``malformed_frames``: datagrams without a readable IPOC, not well-formed, with a DTD/entity
    or non-numeric values (dropped, not answered). ``held_cycles``: cycles the controller held
    the previous correction (a late or lost reply) after which the rest of the motion was
    re-planned from the held sample. ``rt_priority``: the SCHED_FIFO priority the loop got (0:
    none); ``memory_locked``: mlockall succeeded.
    """

    cycles: int
    late_cycles: int
    missed_cycles: int
    stale_frames: int
    slow_replies: int
    cycle_ms: float | None
    latency_ms: dict[str, float]
    max_gc_ms: float
    delay_d: int | None
    strangers: int = 0
    malformed_frames: int = 0
    held_cycles: int = 0
    rt_priority: int = 0
    memory_locked: bool = False

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

def latency_percentiles(lat_ns: NDArray[np.int64], max_ns: int) -> dict[str, float]:
    """p50/p90/p99/p99.9 of the kept samples and the all-time max, in ms."""
    if lat_ns.size == 0:
        return {"p50": 0.0, "p90": 0.0, "p99": 0.0, "p99.9": 0.0, "max": 0.0}
    q = np.percentile(lat_ns / 1e6, [50, 90, 99, 99.9])
    return {"p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "p99.9": float(q[3]),
            "max": max_ns / 1e6}


def ring_in_order(ring: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """The samples of a ring buffer written ``n`` times, oldest first."""
    size = ring.size
    if n <= size:
        return ring[:n].copy()
    k = n % size
    return np.concatenate([ring[k:], ring[:k]])
