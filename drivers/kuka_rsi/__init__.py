"""KUKA RSI (RobotSensorInterface) back-end: ``driver = "kuka-rsi"``.

Modules: :mod:`.codec` (the wire format, bytes only), :mod:`.options` (the option table),
:mod:`.trajectory` (jerk-limited profiles), :mod:`.planner` (targets → per-cycle corrections →
reply bodies, no sockets), :mod:`.stats` (cycle statistics), :mod:`.realtime` (real-time settings,
kernel timestamps), :mod:`.loop` (the RSI cycle, in a process of its own), :mod:`.driver` (the
:class:`Robot`: UDP endpoint, plans to the loop, readings from it).
Setup on the controller: docs/kuka-rsi.md and configs/kuka/.
"""

from __future__ import annotations

from typing import Any

__all__ = ["KukaRsiOptions", "KukaRsiRobot", "RsiStats"]


def __getattr__(name: str) -> Any:
    # lazy, so that the loop process (robcal.drivers.kuka_rsi.loop) imports neither scipy nor
    # the Robot interface
    if name == "KukaRsiRobot":
        from robcal.drivers.kuka_rsi.driver import KukaRsiRobot

        return KukaRsiRobot
    if name == "KukaRsiOptions":
        from robcal.drivers.kuka_rsi.options import KukaRsiOptions

        return KukaRsiOptions
    if name == "RsiStats":
        from robcal.drivers.kuka_rsi.stats import RsiStats

        return RsiStats
    raise AttributeError(name)
