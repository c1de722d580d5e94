"""KUKA RSI (RobotSensorInterface) back-end: ``driver = "kuka-rsi"``.

Modules: :mod:`.codec` (the wire format, bytes only), :mod:`.options` (the option table),
:mod:`.trajectory` (jerk-limited profiles), :mod:`.planner` (targets → per-cycle corrections →
reply bodies, no sockets), :mod:`.stats` (cycle statistics), :mod:`.realtime` (process-wide
real-time settings, kernel timestamps), :mod:`.driver` (the UDP endpoint, the real-time loop
and the :class:`Robot`).
Setup on the controller: docs/kuka-rsi.md and configs/kuka/.
"""

from robcal.drivers.kuka_rsi.driver import KukaRsiRobot
from robcal.drivers.kuka_rsi.options import KukaRsiOptions
from robcal.drivers.kuka_rsi.stats import RsiStats

__all__ = ["KukaRsiOptions", "KukaRsiRobot", "RsiStats"]
