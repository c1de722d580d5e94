"""``robcal robot``: drive a real robot controller from the command line.

    robcal robot move --driver kuka-rsi --listen 0.0.0.0:49152 --pose 900,0,1200,180,0,180 --json
    robcal robot move --driver ur-rtde --option host=192.168.1.20 --pose-convention ur_rotvec_mm_rad \
        --pose=-491.9,-133.3,487.9,2.2214,2.2214,0
    robcal robot read --driver ur-rtde --option host=192.168.1.20

``move`` waits for the controller (for RSI: its frames on HOST:PORT), moves the flange in a
straight line to the pose (base frame, KUKA convention: X, Y, Z in mm, A, B, C in degrees),
prints the reached pose and the cycle statistics, and closes the link (RSI: ``<Stop>1</Stop>``
ends ``RSI_MOVECORR``). A device fault exits 3, bad input 2, each with a one-line message.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from robcal.commands import check_number, parse_kv_options
from robcal.errors import ConfigError


def register(sub: Any, mock_sub: Any) -> None:
    p = sub.add_parser("robot", help="move and read a robot controller")
    rsub = p.add_subparsers(dest="robot_command", metavar="ACTION")
    p.set_defaults(func=lambda args: _usage(p))
    m = rsub.add_parser(
        "move", help="move the flange to a pose (base frame, KUKA mm/deg)",
        description="Wait for the controller, move the flange along a straight line to POSE "
        "(base frame; X,Y,Z mm and A,B,C degrees, KUKA R = Rz(A)·Ry(B)·Rx(C)), print the reached "
        "pose and the cycle statistics.")
    m.add_argument("--driver", default="kuka-rsi", help="robot driver (default kuka-rsi)")
    m.add_argument("--listen", metavar="HOST:PORT",
                   help="RSI: the address in the ethernet XML (IP_NUMBER:PORT) to bind")
    m.add_argument("--pose", required=True, metavar="X,Y,Z,A,B,C", help="target flange pose")
    m.add_argument("--pose-convention", choices=POSE_CONVENTIONS, default="kuka_abc_deg",
                   help="how --pose and the printed pose read: kuka_abc_deg (X,Y,Z mm, A,B,C deg; "
                        "default) or ur_rotvec_mm_rad (X,Y,Z mm, rx,ry,rz rotation vector in rad)")
    m.add_argument("--speed", type=float, default=50.0, metavar="MM_S",
                   help="linear speed, mm/s (default 50; at most 250, the default safety "
                        "envelope's max_linear_speed_mm_s: a faster move is refused, not slowed)")
    m.add_argument("--accel", type=float, metavar="MM_S2", help="linear acceleration, mm/s²")
    m.add_argument("--angular-speed", type=float, metavar="DEG_S", help="angular speed, deg/s")
    m.add_argument("--corr-limit-mm", type=float, metavar="MM",
                   help="RSI: largest correction per axis from the pose at RSI start")
    m.add_argument("--corr-limit-deg", type=float, metavar="DEG",
                   help="RSI: largest rotation of the correction")
    m.add_argument("--cycle-ms", type=float, help="RSI: cycle (default: from the IPOC step)")
    m.add_argument("--sen-type", help="RSI: the SENTYPE of the ethernet XML (default ImFree)")
    m.add_argument("--connect-timeout", type=float, metavar="S", help="wait this long for the controller")
    m.add_argument("--rt-priority", type=int, metavar="N", help="RSI: SCHED_FIFO priority of the loop")
    m.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="any other driver option (repeatable; VALUE parsed as JSON if it can be)")
    m.add_argument("--timeout", type=float, default=120.0, metavar="S", help="move timeout")
    m.add_argument("--json", action="store_true", help="print one JSON object")
    m.set_defaults(func=_move)
    r = rsub.add_parser(
        "read", help="read the flange pose, joints and status once",
        description="Connect, read the flange pose (base frame, KUKA X,Y,Z mm and A,B,C deg), the "
        "joints (deg) and the status, print them and close. Nothing moves. A driver that reads a "
        "register map (modbus) also prints every mapped value.")
    r.add_argument("--driver", default="kuka-rsi", help="robot driver (default kuka-rsi)")
    r.add_argument("--listen", metavar="HOST:PORT", help="RSI: the address to bind")
    r.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a driver option (repeatable), e.g. url=modbus://10.0.0.5:502, "
                        "profile=robcal-mailbox")
    r.add_argument("--pose-convention", choices=POSE_CONVENTIONS, default="kuka_abc_deg",
                   help="how the pose is printed (see robot move)")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=_read)


POSE_CONVENTIONS = ("kuka_abc_deg", "ur_rotvec_mm_rad")


def _to_pose(vals: list[float], convention: str) -> Any:
    from robcal.geometry import Pose

    if convention == "ur_rotvec_mm_rad":
        return Pose.from_ur([v / 1000.0 for v in vals[:3]] + vals[3:])
    return Pose.from_kuka(*vals)


def _from_pose(pose: Any, convention: str) -> list[float]:
    if convention == "ur_rotvec_mm_rad":
        ur = pose.to_ur()
        return [round(v * 1000.0, 4) for v in ur[:3]] + [round(v, 6) for v in ur[3:]]
    return [round(v, 4) for v in pose.to_kuka()]


def _pose_text(vals: list[float], convention: str) -> str:
    if convention == "ur_rotvec_mm_rad":
        return "X {:.4f} Y {:.4f} Z {:.4f} mm  rx {:.6f} ry {:.6f} rz {:.6f} rad".format(*vals)
    return "X {:.4f} Y {:.4f} Z {:.4f} mm  A {:.4f} B {:.4f} C {:.4f} deg".format(*vals)


def _value_text(v: Any) -> str:
    """A decoded value as read: a float with every digit it carries (repr precision, rounded to
    15 significant digits so that a scaled register, 1234567 × 0.001, prints as 1234.567, not
    1234.57 nor 1234.5670000000002)."""
    if isinstance(v, float) and math.isfinite(v):
        return repr(float(f"{v:.15g}"))
    return str(v)


def _usage(p: argparse.ArgumentParser) -> int:
    p.print_help(sys.stderr)
    return 2


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{what} must be {n} comma-separated numbers, not {text!r}")
    return vals


def _options(args: argparse.Namespace) -> dict[str, Any]:
    opts = parse_kv_options(args.option)
    if args.listen:
        opts["listen"] = args.listen
    flags = {"accel_mm_s2": args.accel, "angular_speed_deg_s": args.angular_speed,
             "corr_limit_mm": args.corr_limit_mm, "corr_limit_deg": args.corr_limit_deg,
             "cycle_ms": args.cycle_ms, "sen_type": args.sen_type,
             "connect_timeout_s": args.connect_timeout, "rt_priority": args.rt_priority}
    opts.update({k: v for k, v in flags.items() if v is not None})
    return opts


def _move(args: argparse.Namespace) -> int:
    from robcal.drivers.registry import open_robot
    from robcal.drivers.robot import SafetyEnvelope

    # every argument is checked before the driver waits for a controller
    x, y, z, a, b, c = _floats(args.pose, 6, "--pose")
    check_number("--speed", args.speed, maximum=SafetyEnvelope().max_linear_speed_mm_s, unit="mm/s")
    check_number("--timeout", args.timeout, unit="s")
    for option, value, unit in (("--accel", args.accel, "mm/s²"),
                                ("--angular-speed", args.angular_speed, "deg/s"),
                                ("--corr-limit-mm", args.corr_limit_mm, "mm"),
                                ("--corr-limit-deg", args.corr_limit_deg, "deg"),
                                ("--cycle-ms", args.cycle_ms, "ms"),
                                ("--connect-timeout", args.connect_timeout, "s")):
        check_number(option, value, unit=unit)
    target = _to_pose([x, y, z, a, b, c], args.pose_convention)
    robot = open_robot(args.driver, _options(args), where="robcal robot move")
    with robot:
        robot.move_linear(target, speed_mm_s=args.speed, timeout_s=args.timeout)
        # the settle tolerances come from the driver: never below its declared resolution and
        # standstill noise (a one-count encoder flicker would never settle), at least 2 µm / 20 µrad
        caps = robot.capabilities
        reached = robot.wait_settled(timeout_s=10.0, pos_tol_mm=max(0.002, caps.min_pos_tol_mm()),
                                     ang_tol_rad=max(2e-5, caps.min_ang_tol_rad()), dwell_s=0.2,
                                     n_avg=10, poll_s=0.01).base_from_flange
        stats = robot.link_stats()
    pose = _from_pose(reached, args.pose_convention)
    out: dict[str, Any] = {"pose": pose}
    streaming = stats is not None and "cycles" in stats
    if streaming:
        assert stats is not None
        out.update({k: stats[k] for k in ("cycles", "late_cycles", "missed_cycles", "stale_frames",
                                          "cycle_ms")})
        out["latency_ms"] = {k: round(v, 4) for k, v in stats["latency_ms"].items()}
    elif stats is not None:  # a request/response link (modbus): its own counters
        out["link"] = stats
    if args.json:
        print(json.dumps(out))
    else:
        print("reached " + _pose_text(pose, args.pose_convention))
        if not streaming and stats is not None:
            print("link: " + ", ".join(f"{k} {v}" for k, v in stats.items() if not isinstance(v, dict)))
        if streaming:
            lat = out["latency_ms"]
            print(f"cycles {out['cycles']}  late {out['late_cycles']}  missed {out['missed_cycles']}  "
                  f"latency ms p50 {lat['p50']:.3f} p99 {lat['p99']:.3f} p99.9 {lat['p99.9']:.3f} "
                  f"max {lat['max']:.3f}")
    return 0


def _read(args: argparse.Namespace) -> int:
    from robcal.drivers.registry import open_robot

    opts = parse_kv_options(args.option)
    if args.listen:
        opts["listen"] = args.listen
    robot = open_robot(args.driver, opts, where="robcal robot read")
    with robot:
        try:  # both from one reading (a CAN arm: one SYNC's PDOs), not two
            pose_sample, joint_sample = robot.read_pose_and_joints()
            joints: list[float] | None = [round(math.degrees(q), 4) for q in joint_sample.joints_rad]
        except NotImplementedError:
            pose_sample, joints = robot.read_pose(), None
        pose = pose_sample.base_from_flange
        status = robot.status()
        raw = robot.read_state() if hasattr(robot, "read_state") else None
        caps = robot.capabilities
    out: dict[str, Any] = {
        "pose": _from_pose(pose, args.pose_convention), "joints_deg": joints,
        "status": {"enabled": status.enabled, "moving": status.moving, "error": status.error,
                   "error_code": status.error_code, "error_text": status.error_text},
        "resolution": {"pose_mm": caps.pose_resolution_mm,
                       "angle_deg": math.degrees(caps.angle_resolution_rad)},
        "calibration_refusal": caps.calibration_refusal,
    }
    if raw is not None:
        out["values"] = raw
    if args.json:
        print(json.dumps(out))
        return 0
    print("pose " + _pose_text(out["pose"], args.pose_convention))
    if joints is not None:
        print("joints " + " ".join(f"{q:.4f}" for q in joints) + " deg")
    st = out["status"]
    print(f"status: {'moving' if st['moving'] else 'idle'}"
          + (f", error {st['error_code']}: {st['error_text']}" if st["error"] else ""))
    print(f"resolution {caps.pose_resolution_mm:g} mm, {out['resolution']['angle_deg']:g} deg")
    if caps.calibration_refusal:
        print(f"note: {caps.calibration_refusal}")
    if raw is not None:
        print("values: " + ", ".join(f"{k}={_value_text(v)}" for k, v in raw.items()))
    return 0
