"""The options of ``driver = "cia402-can"`` and the arm's kinematic model they name.

:class:`Cia402Options` is the ``[robot.options]`` table (docs/can.md has it with units), checked
when read; :func:`kinematics_from` turns its ``model`` (a name robcal knows) or its DH parameters
into the :class:`~robcal.kinematics.Kinematics` the driver moves by.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.drivers.options import check_numbers, non_negative, positive
from robcal.errors import ConfigError
from robcal.kinematics import Kinematics, nominal

#: the options that are lists (one value per joint, or the DH columns)
LISTS = ("node_ids", "counts_per_rev", "sign", "zero_counts", "joint_limits_deg", "dh_a_mm",
         "dh_alpha_deg", "dh_d_mm", "dh_theta_deg")


@dataclass(frozen=True)
class Cia402Options:
    """Options of ``driver = "cia402-can"`` (docs/can.md has the table with units)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    bus: dict[str, Any] | None = None
    model: str = ""
    dh_a_mm: list[float] | None = None
    dh_alpha_deg: list[float] | None = None
    dh_d_mm: list[float] | None = None
    dh_theta_deg: list[float] | None = None
    node_ids: list[int] | None = None
    counts_per_rev: list[float] | None = None
    sign: list[int] | None = None
    zero_counts: list[int] | None = None
    joint_limits_deg: list[list[float]] | None = None
    max_joint_speed_deg_s: float = non_negative(0.0)
    accel_deg_s2: float = positive(90.0)
    eds: str = ""
    heartbeat_ms: int = 50
    heartbeat_timeout_ms: int = non_negative(0)
    heartbeat_consumer: bool = True
    master_node_id: int = 127
    master_heartbeat_ms: int = non_negative(0)
    consumer_heartbeat_ms: int = non_negative(0)
    sdo_timeout_s: float = positive(0.5)
    pdo_timeout_s: float = positive(0.3)
    state_timeout_s: float = positive(2.0)
    ack_timeout_s: float = positive(0.2)
    poll_s: float = positive(0.01)
    position_window_counts: int = non_negative(20)

    def __post_init__(self) -> None:
        if not self.model and self.dh_a_mm is None:
            raise ValueError("option 'model' (a robot model robcal knows) or the DH parameters "
                             "dh_a_mm, dh_alpha_deg, dh_d_mm, dh_theta_deg are required")
        if self.counts_per_rev is None:
            raise ValueError("option 'counts_per_rev' is required (encoder counts per joint "
                             "revolution, one per joint, gear included)")
        check_numbers(self)
        if not 1 <= self.heartbeat_ms <= 65535:
            raise ValueError(f"heartbeat_ms must be 1..65535, not {self.heartbeat_ms}")
        if self.bitrate <= 0:
            raise ValueError(f"bitrate must be > 0, not {self.bitrate}")
        if not 1 <= self.master_node_id <= 127:
            raise ValueError(f"master_node_id must be 1..127, not {self.master_node_id}")
        if self.master_heartbeat_ms > 65535 or self.consumer_heartbeat_ms > 65535:
            raise ValueError("master_heartbeat_ms and consumer_heartbeat_ms must be at most 65535")

    @property
    def master_period_ms(self) -> int:
        """The master's producer heartbeat period (ms)."""
        return self.master_heartbeat_ms or self.heartbeat_ms

    @property
    def consumer_ms(self) -> int:
        """The consumer heartbeat time written to each drive (ms): the master silent this long
        is a heartbeat event there (default 10 periods, at least 1 s: a busy PC must not trip
        it)."""
        return self.consumer_heartbeat_ms or max(10 * self.master_period_ms, 1000)


def numbers(v: Any, n: int, key: str, *, kind: type = float) -> list[Any]:
    if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"option {key!r} must be a list of {n} numbers, got {v!r}")
    if kind is int and not all(float(x).is_integer() for x in v):
        raise ConfigError(f"option {key!r} must be a list of {n} integers, got {v!r}")
    return [kind(x) for x in v]


def kinematics_from(o: Cia402Options) -> Kinematics:
    """The arm's model: ``model`` by name, or the DH parameters (standard DH, mm and degrees;
    joint limits then required)."""
    if o.dh_a_mm is None:
        try:
            return nominal(o.model)
        except ValueError as exc:
            raise ConfigError(f"option 'model': {exc}") from exc
    n = len(o.dh_a_mm)
    a = numbers(o.dh_a_mm, n, "dh_a_mm")
    alpha = np.radians(numbers(o.dh_alpha_deg, n, "dh_alpha_deg"))
    d = numbers(o.dh_d_mm, n, "dh_d_mm")
    theta = np.radians(numbers(o.dh_theta_deg, n, "dh_theta_deg"))
    if o.joint_limits_deg is None or o.max_joint_speed_deg_s <= 0:
        raise ConfigError("a DH model needs 'joint_limits_deg' and 'max_joint_speed_deg_s'")
    lim = np.radians(np.array([numbers(p, 2, "joint_limits_deg") for p in o.joint_limits_deg]))
    return Kinematics.from_dh(o.model or "dh", a, list(alpha), d, list(theta), lim,
                              np.full(n, math.radians(o.max_joint_speed_deg_s)))
