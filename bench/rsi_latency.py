"""RSI on a busy PC: the mock KRC at 4 ms against the kuka-rsi driver while it moves, with all but
one core busy and the procedure's own work running in the driver's process.

    .venv/bin/python bench/rsi_latency.py [--cycles 100000] [--duration S] [--cycle-ms 4] [--busy N]
                                          [--no-rt] [--no-work] [--no-trace] [--json]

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
and the load average during the run. ``--no-rt``: what a PC without the privileges of
docs/kuka-rsi.md gives: CAP_SYS_NICE and CAP_IPC_LOCK leave the capability bounding set of the
programs started after the samplers (even as root), RLIMIT_RTPRIO 0, RLIMIT_MEMLOCK 8 MiB; the
loop and the mock ask for SCHED_FIFO and locked memory as usual and are refused.

Why a cycle was late (``--no-trace`` turns this off). Three instruments run beside the bench,
each writing its own per-cycle record: the loop's trace ring (per reply: IPOC, kernel receive
stamp, loop awake, reply sent; and after the reply its own run delay, i.e. the time it was
runnable but waiting for a CPU, from /proc/thread-self/schedstat, and its context switches);
the mock's timing (``robcal mock kuka-rsi --timing``: per frame when it was due, when it left,
the deadline and the accepted reply's kernel stamp); and one *stall sampler* per CPU, a process
pinned to that CPU at SCHED_FIFO 90 that wakes every 1 ms and records the time and that CPU's
steal counter (/proc/stat, 10 ms resolution). A sampler that could not run for > 1 ms was
kept off its CPU by something above every guest task: the hypervisor not running that vCPU (or
a long interrupt); both samplers at once = the whole VM stalled. Every late cycle (and every
reply over 1 ms) is classified, first match wins:

- ``hypervisor``: a sampler gap or steal accrued in the window (frame sent → deadline);
- ``mock``: the mock itself sent the frame > 1 ms behind its schedule (a starved mock);
- ``run-queue``: the loop waited > 0.5 ms on a run queue in that cycle (guest-side
  scheduling: fixable by priority, IRQ threads, another core);
- ``compute``: the loop used > 1 ms of CPU time in that cycle (the reply path too slow; CPU
  time, so a stall while it ran does not count);
- ``unexplained``.

The samplers cost each CPU ~5 % (mostly reading /proc/stat); they run above the loop so that
they can see stalls. The per-late-cycle detail, the loop's trace and the samples are kept in the
folder printed at the end.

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
    from robcal.procedure.setup.journal import Journal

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


# ---- instruments ---------------------------------------------------------------------------
SAMPLER_PRIORITY = 90
GAP_NS = 2_000_000  # a sampler interval above this (nominal ~1.06 ms): the CPU was not ours


def _sampler_main(cpu: int, out: str, rows: int) -> None:
    """A stall sampler: pinned to ``cpu``, SCHED_FIFO 90, every 1 ms (time, steal of that CPU in
    ticks, own run delay ns) until SIGTERM; then np.save(out)."""
    import signal

    os.sched_setaffinity(0, {cpu})
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(SAMPLER_PRIORITY))
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    data = np.zeros((rows, 3), np.int64)
    fd = os.open("/proc/stat", os.O_RDONLY)
    sfd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
    key = f"cpu{cpu} ".encode()
    i = 0
    while not stop[0] and i < rows:
        t = time.time_ns()
        b = os.pread(fd, 16384, 0)
        j = b.find(key)
        steal = int(b[j:b.find(b"\n", j)].split()[8])
        data[i] = (t, steal, int(os.pread(sfd, 128, 0).split()[1]))
        i += 1
        time.sleep(0.001)
    np.save(out, data[:i])


def _start_samplers(folder: Path, duration: float) -> list[tuple[subprocess.Popen[bytes], Path]]:
    rows = int((duration + 180) * 1000)
    out = []
    for cpu in sorted(os.sched_getaffinity(0)):
        path = folder / f"sampler{cpu}.npy"
        out.append((subprocess.Popen([sys.executable, __file__, "--_sampler", str(cpu), str(path),
                                      str(rows)]), path))
    return out


def _stop_samplers(samplers: list[tuple[subprocess.Popen[bytes], Path]]) -> list[np.ndarray]:
    data = []
    for proc, path in samplers:
        proc.terminate()
        proc.wait(30)
        data.append(np.load(path) if path.exists() else np.zeros((0, 3), np.int64))
    return data


class _Evidence:
    """Intervals (CLOCK_REALTIME ns) in which each CPU was not available to the guest (sampler
    gaps), and the times its steal counter ticked."""

    def __init__(self, samplers: list[np.ndarray]) -> None:
        self.gaps: list[tuple[np.ndarray, np.ndarray]] = []  # per CPU: (start, end) of each gap
        self.steal_t: list[np.ndarray] = []  # per CPU: sample times at which steal grew
        self.steal_ms: list[float] = []
        tick_ms = 1000.0 / os.sysconf("SC_CLK_TCK")
        for d in samplers:
            if d.shape[0] < 2:
                self.gaps.append((np.zeros(0, np.int64), np.zeros(0, np.int64)))
                self.steal_t.append(np.zeros(0, np.int64))
                self.steal_ms.append(0.0)
                continue
            t = d[:, 0]
            iv = np.diff(t)
            k = np.nonzero(iv > GAP_NS)[0]
            self.gaps.append((t[k] + 1_000_000, t[k + 1]))
            ds = np.diff(d[:, 1])
            self.steal_t.append(t[1:][ds > 0])
            self.steal_ms.append(float(d[-1, 1] - d[0, 1]) * tick_ms)
        self.tick_ns = int(tick_ms * 1e6)

    def gap_cpus(self, t0: int, t1: int) -> set[int]:
        """The CPUs (by index) that had a gap overlapping [t0, t1]."""
        return {i for i, (starts, ends) in enumerate(self.gaps) if np.any((starts < t1) & (ends > t0))}

    def steal(self, t0: int, t1: int) -> bool:
        """Steal ticked on some CPU within one tick of [t0, t1] (its resolution)."""
        return bool(any(np.any((st >= t0) & (st <= t1 + self.tick_ns)) for st in self.steal_t))

    def whole_vm_stalls(self) -> tuple[int, float]:
        """Gaps of one CPU that overlap a gap of every other: (count, longest ms)."""
        if len(self.gaps) < 2:
            return 0, 0.0
        s0, e0 = self.gaps[0]
        n, worst = 0, 0.0
        for a, b in zip(s0, e0, strict=True):
            if all(np.any((s < b) & (e > a)) for s, e in self.gaps[1:]):
                n += 1
                worst = max(worst, (b - a) / 1e6)
        return n, worst


CLASSES = ("hypervisor", "mock", "run-queue", "compute", "unexplained")


def _classify(mock_t: np.ndarray, trace: np.ndarray, ev: _Evidence) -> dict[str, object]:
    """Why each late cycle (mock: no reply accepted by the deadline) and each reply over 1 ms
    was so; first matching class wins (module docstring)."""
    from robcal.drivers.kuka_rsi.loop import (
        T_CPU,
        T_EXEC_NS,
        T_IPOC,
        T_PARSED_NS,
        T_RUN_DELAY_NS,
        T_RX_NS,
        T_SEND_NS,
        T_SENT_NS,
        T_WAKE_NS,
    )

    trace = trace[np.argsort(trace[:, T_IPOC], kind="stable")]
    ipocs = trace[:, T_IPOC]
    rd_delta = np.diff(trace[:, T_RUN_DELAY_NS], prepend=trace[0, T_RUN_DELAY_NS]) if len(trace) else ipocs
    ex_delta = np.diff(trace[:, T_EXEC_NS], prepend=trace[0, T_EXEC_NS]) if len(trace) else ipocs
    accepted = np.nonzero(mock_t[:, 4] > 0)[0]
    first = int(accepted[0]) if accepted.size else len(mock_t)
    late_rows = [i for i in range(first, len(mock_t)) if mock_t[i, 4] == 0]
    counts = dict.fromkeys(CLASSES, 0)
    flags = {"cpu_gap": 0, "loop_cpu_gap": 0, "loop_wait_in_gap": 0, "both_cpus_gap": 0, "steal_tick": 0,
             "mock_late_send": 0,
             "run_queue": 0, "compute": 0, "not_answered": 0}
    detail = []
    for i in late_rows:
        ipoc, due, sent, deadline, _ = (int(v) for v in mock_t[i])
        t0 = sent or due
        j = int(np.searchsorted(ipocs, ipoc))  # the driver's reply to it, or the next one
        answered = bool(j < len(ipocs) and ipocs[j] == ipoc)
        rd = int(rd_delta[j]) if j < len(ipocs) else 0
        comp = int(trace[j, T_SENT_NS] - trace[j, T_WAKE_NS]) if j < len(ipocs) else 0
        cpu = int(ex_delta[j]) if j < len(ipocs) else 0  # the loop's CPU time since the last reply
        t1 = max(deadline, int(trace[j, T_SENT_NS])) if j < len(ipocs) else deadline
        gapped = ev.gap_cpus(t0, t1)
        ncpu = len(gapped)
        loop_cpu = int(trace[j, T_CPU]) if j < len(ipocs) else -1
        st = ev.steal(t0, t1)
        mock_late = sent - due > 1_000_000
        wait_gap = j < len(ipocs) and rd > 0 and bool(
            ev.gap_cpus(int(trace[j, T_WAKE_NS]) - rd, int(trace[j, T_WAKE_NS])))
        f = {"cpu_gap": ncpu >= 1, "loop_cpu_gap": loop_cpu in gapped, "loop_wait_in_gap": wait_gap,
             "both_cpus_gap": ncpu >= 2,
             "steal_tick": st,
             "mock_late_send": mock_late, "run_queue": rd > 500_000, "compute": cpu > 1_000_000,
             "not_answered": not answered}
        for k, v in f.items():
            flags[k] += int(v)
        cls = ("hypervisor" if ncpu or st else "mock" if mock_late else "run-queue" if f["run_queue"]
               else "compute" if f["compute"] else "unexplained")
        counts[cls] += 1
        detail.append({"ipoc": ipoc, "class": cls, "mock_send_lag_ms": round((sent - due) / 1e6, 3),
                       "answered": answered, "cpus_gapped": sorted(gapped), "loop_cpu": loop_cpu, "steal": st,
                       "loop_run_delay_ms": round(rd / 1e6, 3), "loop_compute_ms": round(comp / 1e6, 3),
                       "loop_cpu_ms": round(cpu / 1e6, 3),
                       "reply_after_deadline_ms": round((int(trace[j, T_SENT_NS]) - deadline) / 1e6, 3)
                       if answered else None})
    # replies over 1 ms (the p99.9 goal): same evidence in [kernel receive stamp, reply sent]
    slow = dict.fromkeys(("hypervisor", "run-queue", "compute", "unexplained"), 0)
    if len(trace):
        lat = trace[:, T_SENT_NS] - trace[:, T_RX_NS]
        for j in np.nonzero((lat > 1_000_000) & (trace[:, T_RX_NS] > 0))[0]:
            t0, t1 = int(trace[j, T_RX_NS]), int(trace[j, T_SENT_NS])
            comp = int(ex_delta[j])  # CPU time: a stall while running does not count
            cls = ("hypervisor" if ev.gap_cpus(t0, t1) or ev.steal(t0, t1) else
                   "run-queue" if rd_delta[j] > 500_000 else "compute" if comp > 1_000_000
                   else "unexplained")
            slow[cls] += 1
    split = {}
    if len(trace):
        ok = trace[:, T_RX_NS] > 0
        wake = (trace[ok, T_WAKE_NS] - trace[ok, T_RX_NS]) / 1e6
        parts = {"wake_ms": wake, "drain_parse_ms": (trace[:, T_PARSED_NS] - trace[:, T_WAKE_NS]) / 1e6,
                 "answer_ms": (trace[:, T_SEND_NS] - trace[:, T_PARSED_NS]) / 1e6,
                 "sendto_ms": (trace[:, T_SENT_NS] - trace[:, T_SEND_NS]) / 1e6}
        split = {k: [round(float(q), 4) for q in np.percentile(v, [50, 99, 99.9])] for k, v in parts.items()}
    # every cycle in which the loop waited > 1 ms on a run queue: did a CPU stall overlap the wait?
    long_waits = in_gap = 0
    for j in np.nonzero(rd_delta > 1_000_000)[0]:
        long_waits += 1
        tw = int(trace[j, T_WAKE_NS])
        in_gap += int(bool(ev.gap_cpus(tw - int(rd_delta[j]), tw)))
    return {"late": len(late_rows), "late_by_class": counts, "late_flags": flags,
            "loop_waits_over_1ms": long_waits, "loop_waits_over_1ms_during_a_cpu_stall": in_gap,
            "reply_split_p50_p99_p999": split,
            "slow_replies_over_1ms_by_class": slow, "late_detail": detail,
            "loop_run_delay_ms_total": round(float(trace[-1, T_RUN_DELAY_NS] - trace[0, T_RUN_DELAY_NS])
                                             / 1e6, 1) if len(trace) else None,
            "loop_cpu_ms_per_cycle": round(float(np.median(ex_delta)) / 1e6, 4) if len(trace) else None}


def _drop_rt_privileges() -> list[str]:
    """Make the programs this process starts from now on unprivileged as on a PC without the
    grants of docs/kuka-rsi.md: CAP_SYS_NICE and CAP_IPC_LOCK leave the capability bounding set
    (so not even root gets them back at exec), RLIMIT_RTPRIO 0 and RLIMIT_MEMLOCK 8 MiB (the
    usual defaults). The loop and the mock then ask for SCHED_FIFO and are refused."""
    import ctypes
    import resource

    libc = ctypes.CDLL(None, use_errno=True)
    done = []
    for name, cap in (("CAP_SYS_NICE", 23), ("CAP_IPC_LOCK", 14)):
        if libc.prctl(24, cap, 0, 0, 0) == 0:  # PR_CAPBSET_DROP
            done.append(name)
    with contextlib.suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (8 << 20, 8 << 20))
    return done


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=100_000, help="cycles to measure (default 100 000)")
    ap.add_argument("--duration", type=float, default=None,
                    help="seconds instead (default: until --cycles, at most 2x their time)")
    ap.add_argument("--cycle-ms", type=int, choices=(4, 12), default=4)
    ap.add_argument("--busy", type=int, default=max(1, (os.cpu_count() or 2) - 1),
                    help="busy processes (default: cores - 1)")
    ap.add_argument("--no-work", action="store_true", help="no journal/solver/report threads")
    ap.add_argument("--no-rt", action="store_true",
                    help="without the real-time privileges (asked for and refused)")
    ap.add_argument("--no-trace", action="store_true", help="no stall samplers, no classification")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--_sampler", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    max_s = args.duration if args.duration is not None else 2 * args.cycles * args.cycle_ms / 1000.0
    if args._sampler:
        _sampler_main(int(args._sampler[0]), args._sampler[1], int(args._sampler[2]))
        return 0
    trace_dir = Path(tempfile.mkdtemp(prefix="rsi-bench-"))
    samplers = [] if args.no_trace else _start_samplers(trace_dir, max_s)
    mock_timing = trace_dir / "mock_timing.npy"

    from robcal.drivers.kuka_rsi import KukaRsiOptions, KukaRsiRobot
    from robcal.geometry import Pose

    # --no-rt: the same settings, but asked for without the privileges (they are refused)
    dropped = _drop_rt_privileges() if args.no_rt else []
    robot = KukaRsiRobot(KukaRsiOptions(host="127.0.0.1", port=0, rt_priority=70,
                                        lock_memory=True, receive_timeout_s=1.0,
                                        connect_timeout_s=30.0))
    host, port = robot.bind()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    mock = subprocess.Popen(
        [sys.executable, "-m", "robcal", "mock", "kuka-rsi", "--send-to", f"{host}:{port}",
         "--cycle-ms", str(args.cycle_ms), "--time-scale", "1", "--timeout", "1000000000",
         "--duration", str(max_s + 60), "--json", "--rt-priority", "60",
         "--start-joints", "10,-80,100,5,40,-10"]
        + ([] if args.no_trace else ["--timing", str(mock_timing)]), stdout=subprocess.PIPE)
    stop = threading.Event()
    counts = {"journal": 0, "solve": 0, "report": 0}
    moves = 0
    trace = None
    elapsed = 0.0
    load0 = os.getloadavg()
    load_seen = [load0[0]]

    def watch_load() -> None:
        while not stop.wait(5.0):
            load_seen.append(os.getloadavg()[0])

    threading.Thread(target=watch_load, daemon=True).start()
    steal0 = _steal_ms()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            with robot:
                threads = [] if args.no_work else _procedure_work(stop, Path(tmp), counts)
                start = robot.read_pose().base_from_flange
                c0 = robot.stats().cycles
                t0 = time.monotonic()
                t_end = t0 + max_s
                sign = 1.0
                while time.monotonic() < t_end and (args.duration is not None
                                                    or robot.stats().cycles - c0 < args.cycles):
                    x, y, z, a, b, c = start.to_kuka()
                    target = Pose.from_kuka(x + 20.0 * sign, y, z, a, b, c) if sign > 0 else start
                    robot.move_linear(target, speed_mm_s=100.0, timeout_s=60)
                    sign = -sign
                    moves += 1
                stats = robot.stats()
                elapsed = time.monotonic() - t0
                lat = robot.latencies_ms()
                from robcal.drivers.kuka_rsi.loop import TRACE_ROWS
                from robcal.drivers.kuka_rsi.stats import ring_in_order

                sh = robot._shared  # the loop's own per-cycle trace (bench-only access)
                trace = ring_in_order(sh.trace.copy(), int(stats.cycles)) if sh is not None else None
                assert trace is None or trace.shape[0] <= TRACE_ROWS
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
    cls: dict[str, object] | None = None
    if samplers:
        ev = _Evidence(_stop_samplers(samplers))
        if mock_timing.exists() and trace is not None:
            cls = _classify(np.load(mock_timing), trace, ev)
            n_vm, worst_vm = ev.whole_vm_stalls()
            cls["cpu_gaps"] = [len(g[0]) for g in ev.gaps]
            cls["cpu_gap_ms_total"] = [round(float((g[1] - g[0]).sum()) / 1e6, 1) for g in ev.gaps]
            cls["cpu_gap_ms_max"] = [round(float((g[1] - g[0]).max(initial=0)) / 1e6, 2) for g in ev.gaps]
            cls["whole_vm_stalls"] = n_vm
            cls["whole_vm_stall_ms_max"] = round(worst_vm, 2)
            cls["steal_ms_per_cpu"] = [round(v, 1) for v in ev.steal_ms]
    steal = _steal_ms() - steal0
    mock_counters: dict[str, object] = {}
    for line in out.decode().splitlines():
        if line.startswith("{"):
            mock_counters = json.loads(line)
    result = {
        "duration_s": round(elapsed, 1), "cycle_ms": stats.cycle_ms, "cycles": stats.cycles,
        "cycles_measured": stats.cycles - c0, "moves": moves, "busy_processes": args.busy,
        "procedure_work": counts,
        "real_time": {"privileges_dropped": dropped, "rt_priority": stats.rt_priority,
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
        "load_avg_1min_max": round(max(load_seen), 2),
        "classification": cls,
    }
    (trace_dir / "result.json").write_text(json.dumps(result, indent=1))
    if trace is not None:
        np.save(trace_dir / "loop_trace.npy", trace)
    ok = result["late_replies_controller"] == 0 and result["latency_ms"]["p99.9"] <= 1.0
    if args.json:
        print(json.dumps(result))
    else:
        q = result["latency_ms"]
        print(f"RSI bench: {stats.cycles} cycles at {stats.cycle_ms} ms in {elapsed:.0f} s, {moves} "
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
        print(f"load average (1 min) max during the run: {result['load_avg_1min_max']}")
        if cls is not None:
            print(f"stall samplers (SCHED_FIFO {SAMPLER_PRIORITY}, one per CPU, 1 ms): gaps > 1 ms per CPU "
                  f"{cls['cpu_gaps']} (total {cls['cpu_gap_ms_total']} ms, longest {cls['cpu_gap_ms_max']} "
                  f"ms); whole-VM stalls (all CPUs at once) {cls['whole_vm_stalls']}, longest "
                  f"{cls['whole_vm_stall_ms_max']} ms; steal per CPU {cls['steal_ms_per_cpu']} ms")
            print(f"loop: run delay (runnable, waiting for a CPU) {cls['loop_run_delay_ms_total']} ms in "
                  f"total; CPU per cycle (median) {cls['loop_cpu_ms_per_cycle']} ms")
            sp = cls["reply_split_p50_p99_p999"]
            print(f"reply path (p50/p99/p99.9 ms): kernel stamp → loop awake {sp.get('wake_ms')}; drain "
                  f"+ parse {sp.get('drain_parse_ms')}; answer {sp.get('answer_ms')}; sendto "
                  f"{sp.get('sendto_ms')}")
            print(f"cycles in which the loop waited > 1 ms on a run queue: {cls['loop_waits_over_1ms']}, "
                  f"of which during a CPU stall: {cls['loop_waits_over_1ms_during_a_cpu_stall']}")
            print(f"late cycles by cause ({cls['late']}): {cls['late_by_class']}")
            print(f"  evidence among them: {cls['late_flags']}")
            print(f"replies > 1 ms by cause: {cls['slow_replies_over_1ms_by_class']}")
            for d in cls["late_detail"][:12]:  # type: ignore[index]
                print(f"  late IPOC {d['ipoc']}: {d['class']}; mock send lag {d['mock_send_lag_ms']} ms, "
                      f"CPUs gapped {d['cpus_gapped']} (loop on {d['loop_cpu']}), steal {d['steal']}, "
                      f"loop run delay {d['loop_run_delay_ms']} ms, awake → sent {d['loop_compute_ms']} "
                      f"ms (CPU {d['loop_cpu_ms']} ms), answered {d['answered']}, reply vs deadline "
                      f"{d['reply_after_deadline_ms']} ms")
        print(f"full result (per late cycle): {trace_dir / 'result.json'}")
        print("goal (0 late, p99.9 <= 1 ms):", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
