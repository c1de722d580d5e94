"""``robcal init``: commission a new cell, writing a site configuration from the live devices.

    robcal init --robot ur-rtde --option host=192.168.1.20 --model ur5e \
        --tracker socket://192.168.1.30:700 --dialect t2sa --tool 0,0,70 --out site.toml
    robcal init --dry-run tests/procedure_data/ur_small.toml --out site.toml --yes
    robcal init --dry-run tests/procedure_data/modbus_small.toml --kinematics 12 --out site.toml --yes

The logic is :mod:`robcal.procedure.commission`; this module parses the options, opens the
devices (a dry-run: the mocks of CONFIG, started the way ``robcal dry-run`` starts them), asks
the operator before anything moves, and writes the file.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from robcal.commands import check_number, parse_kv_options
from robcal.errors import ConfigError

POSE_CONVENTIONS = ("kuka_abc_deg", "fanuc_wpr_deg", "ur_rotvec_mm_rad", "quat_wxyz")
NATIVE = {"kuka_abc_deg": "kuka_abc_deg", "ur_rotvec": "ur_rotvec_mm_rad", "fanuc_wpr_deg": "fanuc_wpr_deg",
          "quat_wxyz": "quat_wxyz"}


def register(sub: Any, mock_sub: Any) -> None:
    from robcal.commands.run import terminable

    p = sub.add_parser(
        "init", help="commission a new cell: write a site configuration from the live robot and tracker",
        description="Connect to the robot and the tracker, read the robot's current pose as home, "
        "measure the reflector there, locate the tracker with three short axis moves (after a "
        "yes), set the safety box, design the whole procedure around home, check every target "
        "(reach, joint limits and speeds, box, the tracker's range and line of sight) and write a "
        "commented configuration that robcal run takes as it is. docs/procedure.md, "
        "'Commissioning a new cell'.")
    p.add_argument("--out", required=True, metavar="SITE_TOML", help="the configuration to write")
    p.add_argument("--dry-run", metavar="CONFIG",
                   help="against the mocks of CONFIG (its [mock] cell, drivers and solver settings)")
    p.add_argument("--robot", metavar="DRIVER", help="robot driver (robcal.drivers registry name)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="robot driver option (repeatable; VALUE parsed as JSON if it can be)")
    p.add_argument("--tracker", metavar="URL", help="the tracker's URL (socket://HOST:PORT, ...)")
    p.add_argument("--dialect", help="tracker driver (geocom, t2sa, ...)")
    p.add_argument("--tracker-option", action="append", default=[], metavar="KEY=VALUE",
                   help="tracker driver option (repeatable)")
    p.add_argument("--model", help="the arm's nominal kinematics (kr16_2, ur5e, ...)")
    p.add_argument("--tool", metavar="X,Y,Z", help="the reflector on the flange, roughly (mm, flange "
                   "frame; default 0,0,100)")
    p.add_argument("--facing", metavar="X,Y,Z",
                   help="the reflector's axis in the flange frame as mounted (default: it faces the "
                        "tracker at home)")
    p.add_argument("--box", metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="the safety box for the flange (base frame, mm); default: --box-size around home")
    p.add_argument("--box-size", type=float, default=700.0, metavar="MM",
                   help="side of the default box around home (default 700), clipped to what the arm reaches")
    p.add_argument("--speed", type=float, metavar="MM_S", help="the run's linear speed")
    p.add_argument("--max-speed", type=float, metavar="MM_S", help="[safety].max_linear_speed_mm_s")
    p.add_argument("--max-joint-speed", type=float, metavar="DEG_S", help="[safety].max_joint_speed_deg_s")
    p.add_argument("--max-step", type=float, metavar="MM",
                   help="[safety].max_step_mm (default: the box's diagonal)")
    p.add_argument("--low-speed", type=float, default=50.0, metavar="MM_S",
                   help="speed of init's own moves (locate, sight check; default 50)")
    p.add_argument("--acceptance-deg", type=float, default=30.0,
                   help="the reflector's acceptance half-angle (default 30)")
    p.add_argument("--range-m", default="0.5,40", metavar="MIN,MAX",
                   help="the tracker's range, m (default 0.5,40)")
    p.add_argument("--tcp-poses", type=int, default=10, metavar="N", help="TCP poses to design (default 10)")
    p.add_argument("--samples", type=int, default=5, metavar="N", help="sample points (default 5)")
    p.add_argument("--verify", type=int, default=10, metavar="N", help="verification points (default 10)")
    p.add_argument("--kinematics", type=int, default=0, metavar="N",
                   help="also design N poses for the kinematic identification ([procedure.kinematics]: "
                        "the arm's geometric errors with the base and the TCP; default 0, none)")
    p.add_argument("--seed", type=int, default=1, help="seed of the design (default 1)")
    p.add_argument("--pose-convention", choices=POSE_CONVENTIONS,
                   help="how poses are written (default: the controller's own)")
    p.add_argument("--name", help="[run].name (default: the file's stem)")
    p.add_argument("--check-sight", action="store_true",
                   help="visit every target at --low-speed and measure it once, replacing the unseen")
    p.add_argument("--yes", action="store_true", help="answer yes to every prompt (non-interactive)")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.set_defaults(func=terminable(_init))


def make_ask(yes: bool) -> Any:
    def ask(question: str) -> bool:
        if yes:
            print(f"{question} yes (--yes)", flush=True)
            return True
        print(f"{question} [y/N] ", end="", flush=True)
        try:
            answer = input()
        except EOFError:
            answer = ""
        return answer.strip().lower() in ("y", "yes")

    return ask


def _numbers(option: str, text: str | None, n: int) -> list[float] | None:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(v == v and abs(v) != float("inf") for v in vals):
        raise ConfigError(f"{option} {text!r}: expected {n} comma-separated numbers")
    return vals


def _settings(args: argparse.Namespace, cfg: Any) -> Any:
    import numpy as np

    from robcal.procedure.commission.commission import Settings

    for opt, v in (("--box-size", args.box_size), ("--low-speed", args.low_speed),
                   ("--acceptance-deg", args.acceptance_deg), ("--speed", args.speed),
                   ("--max-speed", args.max_speed), ("--max-joint-speed", args.max_joint_speed),
                   ("--max-step", args.max_step)):
        check_number(opt, v)
    for opt, n in (("--tcp-poses", args.tcp_poses), ("--samples", args.samples)):
        if n < 3:
            raise ConfigError(f"{opt} {n}: expected at least 3")
    for opt, n in (("--verify", args.verify), ("--kinematics", args.kinematics)):
        if n < 0:
            raise ConfigError(f"{opt} {n}: expected 0 or more")
    rng = _numbers("--range-m", args.range_m, 2)
    assert rng is not None
    if not 0 <= rng[0] < rng[1]:
        raise ConfigError(f"--range-m {args.range_m!r}: expected MIN < MAX, both >= 0")
    asked = {k for k, v in (("name", args.name), ("model", args.model), ("speed", args.speed),
                            ("max_linear_speed", args.max_speed), ("max_joint_speed", args.max_joint_speed),
                            ("max_step", args.max_step), ("pose_convention", args.pose_convention))
             if v is not None}
    tool = _numbers("--tool", args.tool, 3)
    facing = _numbers("--facing", args.facing, 3)
    if facing is not None and sum(v * v for v in facing) < 1e-12:
        raise ConfigError(f"--facing {args.facing!r}: expected a non-zero direction")
    box = _numbers("--box", args.box, 6)
    box_t = None
    if box is not None:
        box_t = (np.array(box[:3]), np.array(box[3:]))
        if np.any(box_t[0] >= box_t[1]):
            raise ConfigError(f"--box {args.box!r}: expected each minimum below its maximum")
    base = cfg.raw if cfg is not None else {}
    model = args.model or (cfg.robot.model if cfg is not None else None)
    if not model:
        raise ConfigError("robcal init: give --model (the arm's nominal kinematics: kr16_2, ur5e, piper)")
    from robcal.kinematics import MODELS

    if model not in MODELS:
        raise ConfigError(f"--model {model!r}: expected one of {', '.join(sorted(MODELS))}")
    safety = cfg.safety if cfg is not None else None
    import math

    return Settings(
        tracker_driver=cfg.tracker.driver if cfg is not None else args.dialect,
        tracker_options=dict(cfg.tracker.options) if cfg is not None else {
            "url": args.tracker, **parse_kv_options(args.tracker_option)},
        robot_driver=cfg.robot.driver if cfg is not None else args.robot,
        robot_options=dict(cfg.robot.options) if cfg is not None else parse_kv_options(args.option),
        model=model,
        pose_convention=args.pose_convention or (cfg.procedure.pose_convention if cfg is not None else ""),
        tcp_guess_mm=np.array(tool if tool is not None else [0.0, 0.0, 100.0]),
        tcp_why="asked" if tool is not None else "default",
        facing_flange=None if facing is None else np.array(facing),
        box=box_t, box_size_mm=args.box_size,
        speed_mm_s=args.speed or (cfg.robot.speed_mm_s if cfg is not None else 250.0),
        max_linear_speed_mm_s=args.max_speed or (safety.max_linear_speed_mm_s if safety else 500.0),
        max_joint_speed_deg_s=args.max_joint_speed or (
            math.degrees(safety.max_joint_speed_rad_s) if safety else 30.0),
        max_step_mm=args.max_step, low_speed_mm_s=args.low_speed,
        acceptance_deg=args.acceptance_deg, range_m=(rng[0], rng[1]),
        n_tcp=args.tcp_poses, n_sample=args.samples, n_verify=args.verify, n_kinematics=args.kinematics,
        seed=args.seed,
        check_sight=args.check_sight, name=args.name or Path(args.out).stem, asked=asked, base=base,
        base_why=f"asked: from {args.dry_run}" if cfg is not None else "default",
        mock=cfg.mock if cfg is not None else None,
        source=f"the mocks of {args.dry_run}" if cfg is not None else "the live devices")


def _init(args: argparse.Namespace) -> int:
    import contextlib

    from robcal.drivers.registry import open_robot, open_tracker
    from robcal.procedure.commission.commission import commission
    from robcal.procedure.run.dryrun import mocked
    from robcal.procedure.run.session import build_devices, refuse_devices
    from robcal.procedure.setup.config import load_config

    out = Path(args.out)
    if out.exists() and not args.force:
        raise ConfigError(f"--out {out}: exists; choose another file or give --force")
    cfg = None
    if args.dry_run:
        cfg = load_config(args.dry_run)
        if cfg.mock is None:
            raise ConfigError(f"{args.dry_run}: --dry-run needs a config with a [mock] table "
                              "(the simulated cell)")
    else:
        missing = [o for o, v in (("--robot", args.robot), ("--tracker", args.tracker),
                                  ("--dialect", args.dialect)) if not v]
        if missing:
            raise ConfigError(f"robcal init: give {', '.join(missing)} (or --dry-run CONFIG for the mocks)")
    s = _settings(args, cfg)
    journal = out.with_name(out.stem + ".init.jsonl")
    ask = make_ask(args.yes)
    with contextlib.ExitStack() as stack:
        if cfg is not None:
            refuse_devices(cfg)  # a config its drivers refuse starts no mock
            logs = stack.enter_context(tempfile.TemporaryDirectory(prefix="robcal-init-"))
            live, _ = stack.enter_context(mocked(cfg, logs))()
            tracker, robot = build_devices(live)
        else:
            tracker = open_tracker(s.tracker_driver, dict(s.tracker_options),
                                   where=f"--dialect {args.dialect}")
            robot = open_robot(s.robot_driver, dict(s.robot_options), where=f"--robot {args.robot}")
        if not s.pose_convention:
            s.pose_convention = NATIVE.get(robot.capabilities.native_rotation, "kuka_abc_deg")
        done = commission(s, tracker, robot, ask, journal_path=str(journal), out_name=str(out))
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    tmp.write_text(done.text, encoding="utf-8")
    os.replace(tmp, out)
    for line in done.lines:
        print(line)
    print(f"wrote {out} (journal: {journal})")
    nxt = f"robcal dry-run {out}" if cfg is not None else f"robcal run {out}"
    print(f"next: {nxt}")
    sys.stdout.flush()
    return 0
