"""The ur-rtde driver against the mock UR controller: move and settle times, the RTDE sample rate
the driver sees, and the mock's CPU use.

    .venv/bin/python bench/ur_rtde.py [--moves 20] [--version 5.11] [--json]

The mock runs in its own process (``robcal mock ur --host auto``) at real time (time scale 1),
the driver in this one (ur_rtde in the driver's worker process). Printed:

- connect: pre-check, dashboard, RTDE handshake, control-script upload, TCP set to zero;
- per move: ``move_linear`` of 50 mm at 250 mm/s, 1.2 m/s² (the profile alone takes 0.35 s),
  wall time from the call to its return (arrival checked);
- per settled reading: ``wait_settled`` as the dry-run config asks for it (dwell 0.03 s, 2
  samples), after each move;
- the sample rate: distinct controller timestamps per second that ``read_pose`` returns when
  polled as fast as it can, and the reads per second;
- the mock's CPU (its process time over wall time, % of one core) idle and while serving one
  driver session (a control and a receive connection, at the version's rate: 500 Hz on
  e-Series, 125 Hz on CB3).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time

import numpy as np


class Mock:
    def __init__(self, version: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "ur", "--host", "auto",
                                      "--json", "--control-port", "-1", "--version", version,
                                      "--time-scale", "1", "--exit-on-stdin-close"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)
        assert self.proc.stdout is not None
        self.addr = json.loads(self.proc.stdout.readline())
        self.host = self.addr["host"]
        self.ctl = socket.create_connection((self.host, self.addr["control"]), timeout=10)
        self.rd = self.ctl.makefile("r")

    def state(self) -> dict:
        self.ctl.sendall(b'{"op": "state"}\n')
        return json.loads(self.rd.readline())

    def cpu(self, seconds: float) -> float:
        a, t0 = self.state()["cpu_s"], time.monotonic()
        time.sleep(seconds)
        b, t1 = self.state()["cpu_s"], time.monotonic()
        return 100.0 * (b - a) / (t1 - t0)

    def close(self) -> None:
        self.ctl.close()
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(10)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=20)
    ap.add_argument("--version", default="5.11")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from robcal.drivers.registry import open_robot
    from robcal.geometry import Pose

    mock = Mock(args.version)
    out: dict = {"version": args.version}
    try:
        out["mock_cpu_idle_pct"] = round(mock.cpu(2.0), 1)
        robot = open_robot("ur-rtde", {"host": mock.host})
        t0 = time.monotonic()
        robot.connect()
        out["connect_s"] = round(time.monotonic() - t0, 3)
        try:
            out["mock_cpu_serving_pct"] = round(mock.cpu(4.0), 1)
            start = robot.read_pose().base_from_flange
            moves, settles = [], []
            for i in range(args.moves):
                d = np.array([0.0, 50.0, 0.0]) if i % 2 == 0 else np.zeros(3)
                target = Pose(start.rotation, start.translation_mm + d)
                t = time.monotonic()
                robot.move_linear(target, speed_mm_s=250.0, accel_mm_s2=1200.0)
                moves.append(time.monotonic() - t)
                t = time.monotonic()
                robot.wait_settled(dwell_s=0.03, n_avg=2, pos_tol_mm=0.005, ang_tol_rad=1e-5)
                settles.append(time.monotonic() - t)
            out["move_s"] = {"median": round(float(np.median(moves)), 4),
                             "p90": round(float(np.percentile(moves, 90)), 4), "max": round(max(moves), 4)}
            out["settled_reading_s"] = {"median": round(float(np.median(settles)), 4),
                                        "p90": round(float(np.percentile(settles, 90)), 4),
                                        "max": round(max(settles), 4)}
            stamps, n, t0 = set(), 0, time.monotonic()
            while time.monotonic() - t0 < 3.0:
                stamps.add(robot.read_pose().t_robot_s)
                n += 1
            dt = time.monotonic() - t0
            out["distinct_samples_per_s"] = round(len(stamps) / dt, 1)
            out["reads_per_s"] = round(n / dt, 1)
            st = mock.state()
            out["mock_rate_hz"] = st["rate_hz"]
            p0, t0 = st["packets_sent"], time.monotonic()
            time.sleep(2.0)
            sent = mock.state()["packets_sent"] - p0
            out["mock_packets_per_s"] = round(sent / (time.monotonic() - t0), 1)
        finally:
            robot.close()
    finally:
        mock.close()
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"mock UR {args.version} at {out['mock_rate_hz']:g} Hz, real time")
    print(f"connect (pre-check, dashboard, RTDE, script upload, TCP zeroed): {out['connect_s']:.3f} s")
    m, s = out["move_s"], out["settled_reading_s"]
    print(f"move_linear 50 mm at 250 mm/s ({args.moves} moves): median {m['median']:.3f} s, p90 "
          f"{m['p90']:.3f} s, max {m['max']:.3f} s (the profile alone: 0.35 s)")
    print(f"settled reading (dwell 0.03 s, 2 samples): median {s['median']:.3f} s, p90 {s['p90']:.3f} s, "
          f"max {s['max']:.3f} s")
    print(f"RTDE samples the driver sees: {out['distinct_samples_per_s']:.1f} distinct timestamps/s "
          f"({out['reads_per_s']:.0f} reads/s); the mock sent {out['mock_packets_per_s']:.0f} packets/s "
          "on its two connections")
    print(f"mock CPU: {out['mock_cpu_idle_pct']:.1f} % of a core idle, {out['mock_cpu_serving_pct']:.1f} % "
          "serving one driver session")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
