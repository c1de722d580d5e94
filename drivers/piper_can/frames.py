"""The PiPER's CAN frames as AgileX's piper_sdk (protocol V2) lays them out: the constant
control frames, the target codecs (big-endian int32 in 0.001 mm and 0.001°), the status texts
and bits, and the listener that decodes the feedback for :mod:`robcal.drivers.piper_can.driver`
(whole cycles only). Tested byte for byte against piper_sdk's own encoder
(tests/test_piper_peer.py)."""

from __future__ import annotations

import math
import struct
import threading
import time

import can
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from robcal.geometry import Pose

EULER = {"extrinsic_xyz": "xyz", "intrinsic_xyz": "XYZ"}

#: arm status codes (0x2A1 byte 1), piper_sdk's texts
ARM_STATUS = {0x00: "normal", 0x01: "emergency stop", 0x02: "no inverse-kinematics solution",
              0x03: "singularity", 0x04: "target angle beyond a limit", 0x05: "joint communication error",
              0x06: "joint brake not released", 0x07: "collision", 0x08: "over-speed while teaching",
              0x09: "joint status abnormal", 0x0A: "other error", 0x0B: "teach record",
              0x0C: "teach execution", 0x0D: "teach pause", 0x0E: "controller over-temperature",
              0x0F: "release resistor over-temperature"}
MOVE_P, MOVE_J, MOVE_L = 0x00, 0x01, 0x02
ESTOP = bytes([0x01, 0, 0, 0, 0, 0, 0, 0])           # 0x150: emergency stop
RESUME = bytes([0x02, 0, 0, 0, 0, 0, 0, 0])          # 0x150: resume = reset (piper_sdk's ResetPiper)
MOTORS_ON = bytes([0x07, 0x02, 0, 0, 0, 0, 0, 0])    # 0x471: all motors enabled
MOTORS_OFF = bytes([0x07, 0x01, 0, 0, 0, 0, 0, 0])   # 0x471: all motors disabled
#: 0x261-0x266 byte 5, piper_sdk's FOC_Status bits: enabled, and the ones that stop a move. Not
#: bits 4 and 7: collision / stall protection since the protocol revision of 2024-07-25 (piper_sdk's
#: note), sensor and homing status before it (set on a healthy arm); a collision shows in the arm
#: status (0x07) anyway
FOC_ENABLED = 1 << 6
FOC_FAULTS = {1 << 2: "over-current", 1 << 5: "driver error"}


def err_text(err: int) -> str:
    """0x2A1's error code as piper_sdk's ErrStatus reads it: bits 8-13 joint 1-6 beyond its angle
    limit, bits 0-5 joint 1-6 communication error."""
    parts = [f"joint {j + 1} beyond its angle limit" for j in range(6) if err >> (8 + j) & 1]
    parts += [f"joint {j + 1} communication error" for j in range(6) if err >> j & 1]
    return "; ".join(parts) or f"error code {err}"


def encode_pose(pose: Pose, euler: str) -> list[bytes]:
    """The payloads of 0x152, 0x153, 0x154 for ``pose`` (base_from_flange, mm)."""
    rx, ry, rz = Rotation.from_matrix(pose.rotation).as_euler(EULER[euler], degrees=True)
    v = [round(x * 1000.0) for x in (*pose.translation_mm, rx, ry, rz)]
    return [struct.pack(">ii", v[0], v[1]), struct.pack(">ii", v[2], v[3]), struct.pack(">ii", v[4], v[5])]


def decode_pose(payloads: list[bytes], euler: str) -> Pose:
    v = [x for p in payloads for x in struct.unpack(">ii", p)]
    r = Rotation.from_euler(EULER[euler], [x / 1000.0 for x in v[3:]], degrees=True).as_matrix()
    return Pose(r, np.array([x / 1000.0 for x in v[:3]]))


def encode_joints(q_rad: NDArray[np.float64]) -> list[bytes]:
    v = [round(math.degrees(x) * 1000.0) for x in q_rad]
    return [struct.pack(">ii", v[0], v[1]), struct.pack(">ii", v[2], v[3]), struct.pack(">ii", v[4], v[5])]


class Feedback(can.Listener):
    """Decodes the feedback frames; a triple (pose or joints) is complete when its three frames
    arrived in order within one cycle."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.status: tuple[int, ...] | None = None
        self.t_status = 0.0
        self.pose: tuple[list[bytes], float] | None = None
        self.joints: tuple[list[bytes], float] | None = None
        self._partial: dict[int, list[bytes]] = {0x2A2: [], 0x2A5: []}
        #: joint (1-6) → (0x261-0x266 byte 5, the driver status bits; time received)
        self.drivers: dict[int, tuple[int, float]] = {}

    def on_message_received(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        if msg.is_extended_id or len(msg.data) != 8 or not (0x2A1 <= cid <= 0x2A7 or 0x261 <= cid <= 0x266):
            return
        data = bytes(msg.data)
        now = time.monotonic()
        with self.cond:
            if cid <= 0x266:
                self.drivers[cid - 0x260] = (data[5], now)
            elif cid == 0x2A1:
                self.status = struct.unpack(">BBBBBBH", data)
                self.t_status = now
            else:
                base = 0x2A2 if cid <= 0x2A4 else 0x2A5
                part = self._partial[base]
                k = cid - base
                if k == 0:
                    part[:] = [data]
                elif len(part) == k:
                    part.append(data)
                    if k == 2:
                        if base == 0x2A2:
                            self.pose = (list(part), now)
                        else:
                            self.joints = (list(part), now)
                        part.clear()
                else:
                    part.clear()  # a frame of this cycle was lost: wait for the next cycle
            self.cond.notify_all()
