#!/usr/bin/env python3
"""CAN link figures: the cia402-can driver against the six-drive CiA 402 mock.

    python bench/can_bus.py [--bus virtual|udp_multicast] [--moves 20] [--reads 300] [--time-scale 20]

``virtual``: python-can's in-process bus (driver and mock share the interpreter, as in the unit
tests); ``udp_multicast``: the bus between two processes of a dry-run (the mock runs as
``robcal mock serve`` on an interface-local IPv6 group, free port). Printed:

- per reading: one SYNC and the six drives' TPDO1 (statusword + position), percentiles;
- per move: a joint move of 5-20° per joint at 0.5 rad/s (the mock's clock runs ``--time-scale``
  times faster than the wall: the drive time is divided by it), wall time from the first SDO of
  the set-up to every drive at its target, and the SYNC rounds it took;
- per settled reading (``Robot.wait_settled`` as the procedure calls it: dwell 0.03 s, 2
  readings averaged): wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CPR = [2.0**20] * 6


def pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1000.0
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bus", choices=("virtual", "udp_multicast"), default="virtual")
    ap.add_argument("--moves", type=int, default=20)
    ap.add_argument("--reads", type=int, default=300)
    ap.add_argument("--time-scale", type=float, default=20.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from robcal.drivers.registry import open_robot
    from robcal.drivers.robot import SafetyEnvelope

    opts = {"model": "kr16_2", "counts_per_rev": CPR}
    mock = proc = None
    if args.bus == "virtual":
        from robcal.mocks.cell.world import Cell
        from robcal.mocks.devices.can.cia402_arm import Cia402ArmMock, axes_from

        cell = Cell.default(seed=0, robot="kr16_2")
        cell.clock.time_scale = args.time_scale
        mock = Cia402ArmMock(cell, axes_from({}, {}, 6, "bench"),
                             {"interface": "virtual", "channel": "bench"}).start()
        opts.update(interface="virtual", channel="bench")
    else:
        cfg = Path(tempfile.mkdtemp()) / "bench.toml"
        text = (ROOT / "configs" / "kr16_cia402_dryrun.toml").read_text()
        cfg.write_text(text.replace("time_scale = 20.0", f"time_scale = {args.time_scale:g}", 1))
        proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "serve", str(cfg), "--json",
                                 "--loopback"], stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        opts.update(json.loads(proc.stdout.readline())["driver_options"]["robot"])
    robot = open_robot("cia402-can", opts, envelope=SafetyEnvelope(max_joint_speed_rad_s=1.0))
    rng = np.random.default_rng(1)
    try:
        t = time.perf_counter()
        robot.connect()
        connect_s = time.perf_counter() - t
        reads = []
        for _ in range(args.reads):
            t = time.perf_counter()
            robot.read_joints()
            reads.append(time.perf_counter() - t)
        q_home = robot.read_joints().joints_rad
        moves, settles, syncs = [], [], []
        for k in range(args.moves):
            q = q_home + (np.radians(rng.uniform(5, 20, 6)) if k % 2 else 0.0)  # out and back
            s0 = robot.link_stats()["syncs"]
            t = time.perf_counter()
            robot.move_joints(q, speed_rad_s=0.5)
            moves.append(time.perf_counter() - t)
            syncs.append(robot.link_stats()["syncs"] - s0)
            t = time.perf_counter()
            robot.wait_settled(dwell_s=0.03, n_avg=2)
            settles.append(time.perf_counter() - t)
        stats = robot.link_stats()
    finally:
        robot.close()
        if mock is not None:
            mock.stop()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
    out = {"bus": args.bus, "time_scale": args.time_scale, "connect_s": connect_s,
           "read_ms": pct(reads), "move_ms": pct(moves), "settle_ms": pct(settles),
           "syncs_per_move": float(np.mean(syncs)), "link": stats}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"bus {args.bus}, mock clock ×{args.time_scale:g}; connect (NMT, SDO set-up, PDO mapping, "
          f"state machine of 6 drives): {connect_s:.2f} s")
    for key, what in (("read_ms", "reading (SYNC + 6 TPDO)"), ("move_ms", "joint move (5-20° per joint)"),
                      ("settle_ms", "settled reading")):
        p = out[key]
        print(f"{what:32s} p50 {p['p50']:8.2f} ms  p90 {p['p90']:8.2f}  p99 {p['p99']:8.2f}  "
              f"max {p['max']:8.2f}")
    print(f"SYNC rounds per move: {out['syncs_per_move']:.1f}; retries {stats['sync_retries']}, "
          f"set-point re-sends {stats['setpoint_resends']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
