"""KUKA RSI (RobotSensorInterface) back-end: ``driver = "kuka-rsi"``.

Modules: :mod:`.codec` (the wire format, bytes only), :mod:`.trajectory` (jerk-limited
profiles), :mod:`.driver` (the UDP endpoint, the real-time loop and the :class:`Robot`).
Setup on the controller: docs/kuka-rsi.md and configs/kuka/.
"""

from robcal.drivers.kuka_rsi.driver import KukaRsiOptions, KukaRsiRobot, RsiStats

__all__ = ["KukaRsiOptions", "KukaRsiRobot", "RsiStats"]
