#!/usr/bin/env python3
"""Modbus TCP link figures: the modbus driver against the Modbus mock in its own process.

    python bench/modbus.py [--profile robcal-mailbox] [--latency-ms 0] [--reads 500] [--moves 20]

The mock (``robcal mock modbus``, a pymodbus server backed by the simulated cell) runs in a
separate process on loopback, so driver and mock do not share the interpreter. Printed:

- round-trip time of one request (the pose block, one FC3/FC4): percentiles over ``--reads``;
- per settled reading (``Robot.wait_settled`` as the procedure calls it after a move: dwell
  0.03 s, 2 readings averaged): wall time and requests;
- requests per pose: all requests of a move (target write and read-back, trigger, status polls
  until done, arrival check) plus its settled reading, over ``--moves`` moves of 20-60 mm.

``--latency-ms`` adds a per-request delay in the mock (a PLC or a slow controller).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np


def start_mock(profile: str, latency_ms: float) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "modbus", "--profile", profile,
                             "--listen", "127.0.0.1:0", "--latency-ms", str(latency_ms)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "listening on" not in line:
        proc.kill()
        raise SystemExit(f"the mock did not start: {line!r}")
    return proc, line.rsplit(" ", 1)[-1].strip()


def pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1000.0
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="robcal-mailbox")
    ap.add_argument("--latency-ms", type=float, default=0.0)
    ap.add_argument("--reads", type=int, default=500)
    ap.add_argument("--moves", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from robcal.drivers.registry import open_robot
    from robcal.geometry import Pose

    proc, url = start_mock(args.profile, args.latency_ms)
    try:
        robot = open_robot("modbus", {"url": url, "profile": args.profile})
        with robot:
            rtt = []
            for _ in range(args.reads):
                t0 = time.perf_counter()
                robot._read_values([robot.profile.pose])  # one request: the pose block
                rtt.append(time.perf_counter() - t0)
            rng = np.random.default_rng(1)
            start = robot.read_pose().base_from_flange
            settle_s, settle_req, pose_req, move_s = [], [], [], []
            for i in range(args.moves):
                step = rng.uniform(20.0, 60.0) * rng.choice([-1.0, 1.0], 3)
                target = Pose(start.rotation, start.translation_mm + (step if i % 2 == 0 else 0.0))
                n0 = robot.link_stats()["requests"]
                t0 = time.perf_counter()
                robot.move_linear(target, speed_mm_s=250.0)
                t1 = time.perf_counter()
                n1 = robot.link_stats()["requests"]
                robot.wait_settled(dwell_s=0.03, n_avg=2, pos_tol_mm=0.005, poll_s=0.02)
                t2 = time.perf_counter()
                n2 = robot.link_stats()["requests"]
                move_s.append(t1 - t0)
                settle_s.append(t2 - t1)
                settle_req.append(n2 - n1)
                pose_req.append(n2 - n0)
            stats = robot.link_stats()
    finally:
        proc.terminate()
        proc.wait(5)
    out = {
        "profile": args.profile, "mock_latency_ms": args.latency_ms,
        "request_rtt_ms": pct(rtt),
        "settled_reading_ms": pct(settle_s), "requests_per_settled_reading": float(np.mean(settle_req)),
        "move_ms": pct(move_s), "requests_per_pose": float(np.mean(pose_req)),
        "busy_retries": stats["busy_retries"], "reconnects": stats["reconnects"],
    }
    if args.json:
        print(json.dumps(out))
        return 0
    r, s, m = out["request_rtt_ms"], out["settled_reading_ms"], out["move_ms"]
    print(f"profile {args.profile}, mock latency {args.latency_ms:g} ms, loopback, mock in its own process")
    print(f"request round trip (pose block, {args.reads} reads): p50 {r['p50']:.2f} ms, p90 {r['p90']:.2f}, "
          f"p99 {r['p99']:.2f}, max {r['max']:.2f}")
    print(f"settled reading (dwell 0.03 s, 2 averaged): p50 {s['p50']:.1f} ms, max {s['max']:.1f} ms, "
          f"{out['requests_per_settled_reading']:.1f} requests")
    print(f"move of 20-60 mm at 250 mm/s (mock at 1×): p50 {m['p50']:.0f} ms")
    print(f"requests per pose (move + settled reading): {out['requests_per_pose']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
