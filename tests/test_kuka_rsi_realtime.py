"""The RSI loop's scheduler helpers: the per-cycle probe (run delay, CPU time, context switches)
and the fair-scheduler slice it asks for where SCHED_FIFO is refused. Each check runs in a child
process, so the test process keeps its own scheduling."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(30)

LINUX = sys.platform.startswith("linux") and Path("/proc/thread-self/schedstat").exists()


def _child(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not LINUX, reason="needs Linux schedstat")
def test_probe_counts_cpu_time_run_delay_and_switches():
    """The child pins itself to one CPU and reads the kernel's figures itself around each probe
    read; a forked spinner on the same CPU then makes it wait for the CPU (run delay) and
    preempts it (involuntary switches) while it spins 50 ms of CPU time."""
    r = _child(
        "import json, os, resource, time\n"
        "from robcal.drivers.kuka_rsi.realtime import SchedProbe\n"
        "def kernel():\n"
        "    with open('/proc/thread-self/schedstat') as f: ex, rd = map(int, f.read().split()[:2])\n"
        "    u = resource.getrusage(resource.RUSAGE_THREAD)\n"
        "    return rd, ex, u.ru_nvcsw, u.ru_nivcsw\n"
        "cpu = max(os.sched_getaffinity(0)); os.sched_setaffinity(0, {cpu})\n"
        "p = SchedProbe(); k0 = kernel(); a = p.read(); k1 = kernel()\n"
        "t0 = time.monotonic(); pid = os.fork()\n"
        "if pid == 0:  # a spinner that ends itself, should this child die before killing it\n"
        "    while time.monotonic() - t0 < 2.0: pass\n"
        "    os._exit(0)\n"
        "t = time.process_time()\n"
        "while time.process_time() - t < 0.05: pass\n"
        "os.kill(pid, 9); os.waitpid(pid, 0)\n"
        "for _ in range(20): time.sleep(0.001)\n"
        "k2 = kernel(); b = p.read(); k3 = kernel()\n"
        "print(json.dumps({'k': [k0, k1, k2, k3], 'a': a, 'b': b, 'cpu': p.cpu(), 'pinned': cpu}))\n")
    k0, k1, k2, k3 = r["k"]
    for lo, got, hi in ((k0, r["a"], k1), (k2, r["b"], k3)):  # the kernel's own figures, in order
        assert all(x <= y <= z for x, y, z in zip(lo, got, hi, strict=True)), (lo, got, hi)
    (rd0, ex0, vol0, inv0), (rd1, ex1, vol1, inv1) = r["a"], r["b"]
    assert ex1 - ex0 >= 40_000_000  # ≥ 40 ms of the 50 ms spin counted as CPU time (ns)
    assert vol1 - vol0 >= 20  # each sleep is a voluntary switch
    # sharing one CPU with the spinner, it waited about as long as it ran (~50 ms): ≥ 20 ms
    assert rd1 - rd0 >= 20_000_000, rd1 - rd0
    assert inv1 - inv0 >= 1  # the spinner preempted it
    assert r["cpu"] == r["pinned"]


@pytest.mark.skipif(not LINUX, reason="needs Linux sched_setattr")
def test_fair_slice_is_what_the_kernel_then_reports():
    r = _child(
        "import json\n"
        "from robcal.drivers.kuka_rsi.realtime import FAIR_SLICE_NS, set_fair_slice\n"
        "ok = set_fair_slice()\n"
        "line = [ln for ln in open('/proc/thread-self/sched') if ln.startswith('se.slice')]\n"
        "print(json.dumps({'ok': ok, 'want': FAIR_SLICE_NS,"
        " 'slice': int(line[0].split(':')[1]) if line else None}))\n")
    if r["slice"] is None:
        pytest.skip("this kernel does not report se.slice")
    if not r["ok"]:
        pytest.skip("this kernel refuses a fair-scheduler slice (before Linux 6.12)")
    assert r["slice"] == r["want"]


def test_a_reader_waits_for_a_writer_preempted_mid_write(mocker):
    """The loop publishes the newest frame under a sequence lock; a loop without real-time
    priority can be preempted in the middle of a write for milliseconds. The reader then waits
    (it yields once its spin is used up) instead of reporting that there is no frame."""
    import mmap

    from robcal.drivers.kuka_rsi import loop

    sh = loop.Shared(mmap.mmap(-1, loop.Shared.SIZE))
    sh.publish_frame(b"<Rob>old</Rob>", 14, 1, 0)
    c = sh.counters
    c[loop.C_SEQ] += 1  # a write begins ... and the writer is preempted here
    sh.frame[:14] = memoryview(b"<Rob>new</Rob>")
    yields = []

    def writer_resumes(_s):  # the first time the reader yields the CPU, the writer finishes
        if not yields:
            c[loop.C_IPOC] = 2
            c[loop.C_SEQ] += 1
        yields.append(_s)

    mocker.patch.object(loop.time, "sleep", side_effect=writer_resumes)
    got = sh.read_frame()
    assert got is not None and got[0] == b"<Rob>new</Rob>" and got[1] == 2
    assert len(yields) == 1  # it spun, yielded once, then read the completed write
