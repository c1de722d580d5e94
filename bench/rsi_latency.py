"""RSI reply latency under load: the mock KRC at 4 ms against the kuka-rsi driver, while it moves.

    .venv/bin/python bench/rsi_latency.py [--duration 60] [--cycle-ms 4] [--no-load] [--json]

Set-up on a 2-core machine: the driver process (its RSI loop thread SCHED_FIFO when permitted)
on CPU 0; the mock controller in its own process (SCHED_FIFO when permitted) and a busy-loop
subprocess (the CPU load) on CPU 1. The driver moves the arm back and forth (±20 mm along base X,
100 mm/s) the whole time. Printed: reply latency percentiles (receive → reply sent, in the
driver), the controller's late count (replies that missed the next frame), cycles the driver
never saw, and the longest garbage collection the loop ran.

Goal (issue 4): 0 late cycles in 100 000 (a 400 s run), p99.9 ≤ 1 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def _rt(prio: int, cpu: int | None):
    def pre() -> None:
        try:
            if cpu is not None:
                os.sched_setaffinity(0, {cpu})
            if prio:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError:
            pass
    return pre


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    ap.add_argument("--cycle-ms", type=int, choices=(4, 12), default=4)
    ap.add_argument("--no-load", action="store_true", help="no busy-loop subprocess")
    ap.add_argument("--rt-priority", type=int, default=80, help="driver loop SCHED_FIFO priority (0: off)")
    ap.add_argument("--mock-rt-priority", type=int, default=70, help="mock SCHED_FIFO priority (0: off)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from robcal.drivers.kuka_rsi import KukaRsiOptions, KukaRsiRobot
    from robcal.geometry import Pose

    ncpu = os.cpu_count() or 1
    drv_cpu, other = (0, 1) if ncpu >= 2 else (None, None)
    if drv_cpu is not None:
        os.sched_setaffinity(0, {drv_cpu})
    robot = KukaRsiRobot(KukaRsiOptions(host="127.0.0.1", port=0, rt_priority=args.rt_priority,
                                        cpu=drv_cpu, receive_timeout_s=1.0, connect_timeout_s=20.0))
    host, port = robot.bind()
    procs: list[subprocess.Popen[bytes]] = []
    load = None
    if not args.no_load:
        load = subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_rt(0, other))
        procs.append(load)
    mock = subprocess.Popen(
        [sys.executable, "-m", "robcal", "mock", "kuka-rsi", "--send-to", f"{host}:{port}",
         "--cycle-ms", str(args.cycle_ms), "--time-scale", "1", "--timeout", "1000000000",
         "--duration", str(args.duration + 30), "--json",
         "--start-joints", "10,-80,100,5,40,-10"],
        stdout=subprocess.PIPE, preexec_fn=_rt(args.mock_rt_priority, other))
    procs.append(mock)
    moves = 0
    try:
        with robot:
            start = robot.read_pose().base_from_flange
            t_end = time.monotonic() + args.duration
            sign = 1.0
            while time.monotonic() < t_end:
                x, y, z, a, b, c = start.to_kuka()
                robot.move_linear(Pose.from_kuka(x + 20.0 * sign, y, z, a, b, c) if sign > 0 else start,
                                  speed_mm_s=100.0, timeout_s=30)
                sign = -sign
                moves += 1
                time.sleep(0.2)
            stats = robot.stats()
            lat = robot.latencies_ms()
    finally:
        robot.close()
        for p in procs:
            if p is not mock:
                p.kill()
        try:
            out, _ = mock.communicate(timeout=40)
        except subprocess.TimeoutExpired:
            mock.kill()
            out, _ = mock.communicate()
        for p in procs:
            p.wait()
    mock_counters = {}
    for line in out.decode().splitlines():
        if line.startswith("{"):
            mock_counters = json.loads(line)
    result = {
        "duration_s": args.duration, "cycle_ms": stats.cycle_ms, "cycles": stats.cycles,
        "moves": moves, "load": not args.no_load,
        "latency_ms": {k: round(v, 4) for k, v in stats.latency_ms.items()},
        "late_cycles_driver_view": stats.late_cycles, "late_cycles_mock": mock_counters.get("late"),
        "missed_cycles": stats.missed_cycles, "stale_frames": stats.stale_frames,
        "replies_over_half_cycle": stats.slow_replies, "max_gc_ms": round(stats.max_gc_ms, 4),
        "over_1ms": int((lat > 1.0).sum()), "mock_state": mock_counters.get("state"),
        "mock_late_sends": mock_counters.get("late_sends"),
        "mock_max_send_lag_ms": mock_counters.get("max_send_lag_ms"),
    }
    if args.json:
        print(json.dumps(result))
    else:
        q = result["latency_ms"]
        print(f"RSI bench: {stats.cycles} cycles at {stats.cycle_ms} ms in {args.duration:g} s, "
              f"{moves} moves, CPU load on the other core: {'yes' if load else 'no'}")
        print(f"reply latency ms: p50 {q['p50']:.3f}  p99 {q['p99']:.3f}  p99.9 {q['p99.9']:.3f}  "
              f"max {q['max']:.3f}  (> 1 ms: {result['over_1ms']})")
        print(f"late cycles (controller count): {result['late_cycles_mock']}  missed: "
              f"{stats.missed_cycles}  stale: {stats.stale_frames}  max gc: {stats.max_gc_ms:.3f} ms")
        print(f"mock: frames sent > half a cycle behind schedule: {result['mock_late_sends']}, "
              f"worst {result['mock_max_send_lag_ms']} ms")
    ok = (result["late_cycles_mock"] == 0 and q_ok(result))
    return 0 if ok else 1


def q_ok(result: dict) -> bool:
    return bool(result["latency_ms"]["p99.9"] <= 1.0)


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
