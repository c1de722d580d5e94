"""RSI on a busy PC: the mock KRC at 4 ms against the kuka-rsi driver while it moves, with all but
one core busy and the procedure's own work running in the driver's process.

    .venv/bin/python bench/rsi_latency.py [--duration 400] [--cycle-ms 4] [--busy N] [--no-rt] [--json]

Set-up, as on a site PC: N-1 busy processes (``--busy``, default cores - 1; plain ``while True``
loops, unpinned, normal priority: "unrelated programs"); the mock controller in its own process
(``robcal mock kuka-rsi``); in this process the driver (its RSI loop in a process of its own,
SCHED_FIFO + mlockall where permitted), moving the arm back and forth (±20 mm along base X,
100 mm/s) the whole time, and three threads doing what a run does besides moving: appending
fsynced journal records (10 per second), solving the example measurements (``robcal solve``)
and rendering a report figure (matplotlib), each in a loop.

Printed: the controller's late count (replies that *arrived* after the next frame was due, by the
mock's kernel receive stamps), cycles the driver never saw or held, reply latency percentiles
(kernel receive stamp → reply sent, in the loop process), what real-time settings the loop got,
and the load average during the run. ``--no-rt``: the loop and the mock without real-time
priority or locked memory (what a PC without the privileges of docs/kuka-rsi.md gives).

Goal (issue 9): 0 late replies in 100 000 cycles (400 s at 4 ms), p99.9 ≤ 1 ms. Exit 0 when met.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "examples" / "example_measurements.csv"


def _procedure_work(stop: threading.Event, folder: Path, counts: dict[str, int]) -> list[threading.Thread]:
    """Journal fsyncs, the solver and a report figure, each in a loop in this process."""
    from robcal.procedure.journal import Journal

    def journal() -> None:
        with Journal(folder / "journal.jsonl") as j:
            while not stop.wait(0.1):
                j.append({"type": "bench", "n": counts["journal"], "payload": list(range(50))})
                counts["journal"] += 1

    def solver() -> None:
        from robcal.cli import main

        while not stop.is_set():
            with contextlib.redirect_stdout(io.StringIO()):
                main(["solve", "--measurements", str(EXAMPLE), "--json"])
            counts["solve"] += 1

    def report() -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rng = np.random.default_rng(0)
        while not stop.is_set():
            fig, ax = plt.subplots(figsize=(6, 4))
            ax.plot(rng.normal(size=(200, 3)))
            fig.savefig(folder / "fig.png", dpi=100)
            plt.close(fig)
            counts["report"] += 1

    threads = [threading.Thread(target=f, name=f"bench-{f.__name__}", daemon=True)
               for f in (journal, solver, report)]
    for t in threads:
        t.start()
    return threads


def _steal_ms() -> float:
    """Hypervisor steal time of all CPUs so far (ms; /proc/stat, Linux guests), or nan."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return float(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=400.0, help="seconds (default 400: 100 000 cycles)")
    ap.add_argument("--cycle-ms", type=int, choices=(4, 12), default=4)
    ap.add_argument("--busy", type=int, default=max(1, (os.cpu_count() or 2) - 1),
                    help="busy processes (default: cores - 1)")
    ap.add_argument("--no-work", action="store_true", help="no journal/solver/report threads")
    ap.add_argument("--no-rt", action="store_true", help="no real-time priority, no locked memory")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from robcal.drivers.kuka_rsi import KukaRsiOptions, KukaRsiRobot
    from robcal.geometry import Pose

    rt = 0 if args.no_rt else 70
    robot = KukaRsiRobot(KukaRsiOptions(host="127.0.0.1", port=0, rt_priority=rt,
                                        lock_memory=not args.no_rt, receive_timeout_s=1.0,
                                        connect_timeout_s=30.0))
    host, port = robot.bind()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    mock = subprocess.Popen(
        [sys.executable, "-m", "robcal", "mock", "kuka-rsi", "--send-to", f"{host}:{port}",
         "--cycle-ms", str(args.cycle_ms), "--time-scale", "1", "--timeout", "1000000000",
         "--duration", str(args.duration + 60), "--json", "--rt-priority", "0" if args.no_rt else "60",
         "--start-joints", "10,-80,100,5,40,-10"], stdout=subprocess.PIPE)
    stop = threading.Event()
    counts = {"journal": 0, "solve": 0, "report": 0}
    moves = 0
    load0 = os.getloadavg()
    steal0 = _steal_ms()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            with robot:
                threads = [] if args.no_work else _procedure_work(stop, Path(tmp), counts)
                start = robot.read_pose().base_from_flange
                c0 = robot.stats().cycles
                t_end = time.monotonic() + args.duration
                sign = 1.0
                while time.monotonic() < t_end:
                    x, y, z, a, b, c = start.to_kuka()
                    target = Pose.from_kuka(x + 20.0 * sign, y, z, a, b, c) if sign > 0 else start
                    robot.move_linear(target, speed_mm_s=100.0, timeout_s=60)
                    sign = -sign
                    moves += 1
                stats = robot.stats()
                lat = robot.latencies_ms()
                stop.set()
                for t in threads:
                    t.join(30)
        finally:
            stop.set()
            robot.close()
            for p in busy:
                p.kill()
            try:
                out, _ = mock.communicate(timeout=90)
            except subprocess.TimeoutExpired:
                mock.kill()
                out, _ = mock.communicate()
            for p in busy:
                p.wait()
    load1 = os.getloadavg()
    steal = _steal_ms() - steal0
    mock_counters: dict[str, object] = {}
    for line in out.decode().splitlines():
        if line.startswith("{"):
            mock_counters = json.loads(line)
    result = {
        "duration_s": args.duration, "cycle_ms": stats.cycle_ms, "cycles": stats.cycles,
        "cycles_measured": stats.cycles - c0, "moves": moves, "busy_processes": args.busy,
        "procedure_work": counts, "real_time": {"rt_priority": stats.rt_priority,
                                                "memory_locked": stats.memory_locked},
        "load_avg_start_end": [round(load0[0], 2), round(load1[0], 2)],
        "hypervisor_steal_ms": round(steal, 1),
        "late_replies_controller": mock_counters.get("late"),
        "late_cycles_driver_view": stats.late_cycles, "missed_cycles": stats.missed_cycles,
        "held_cycles": stats.held_cycles, "stale_frames": stats.stale_frames,
        "latency_ms": {k: round(v, 4) for k, v in stats.latency_ms.items()},
        "over_1ms": int((lat > 1.0).sum()), "replies_over_half_cycle": stats.slow_replies,
        "max_gc_ms": round(stats.max_gc_ms, 4), "mock_state": mock_counters.get("state"),
        "mock_late_sends": mock_counters.get("late_sends"),
        "mock_max_send_lag_ms": mock_counters.get("max_send_lag_ms"),
    }
    ok = result["late_replies_controller"] == 0 and result["latency_ms"]["p99.9"] <= 1.0
    if args.json:
        print(json.dumps(result))
    else:
        q = result["latency_ms"]
        print(f"RSI bench: {stats.cycles} cycles at {stats.cycle_ms} ms in {args.duration:g} s, {moves} "
              f"moves; {args.busy} busy process(es); procedure work {counts}; load average "
              f"{result['load_avg_start_end'][0]} → {result['load_avg_start_end'][1]}, hypervisor steal "
              f"{result['hypervisor_steal_ms']:g} ms")
        print(f"loop real time: SCHED_FIFO {stats.rt_priority or 'refused/off'}, memory locked: "
              f"{stats.memory_locked}")
        print(f"late replies (controller count): {result['late_replies_controller']}  held: "
              f"{stats.held_cycles}  missed: {stats.missed_cycles}  stale: {stats.stale_frames}")
        print(f"reply latency ms: p50 {q['p50']:.3f}  p99 {q['p99']:.3f}  p99.9 {q['p99.9']:.3f}  "
              f"max {q['max']:.3f}  (> 1 ms: {result['over_1ms']})")
        print(f"mock: frames sent > half a cycle behind schedule: {result['mock_late_sends']}, "
              f"worst {result['mock_max_send_lag_ms']} ms")
        print("goal (0 late, p99.9 <= 1 ms):", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
