"""``robcal mock kuka-rsi``: run the mock KUKA controller (RSI) against a driver.

    robcal mock kuka-rsi --send-to 127.0.0.1:49152 --cycle-ms 4 [--cell cell.toml]

The mock sends ``<Rob>`` frames to HOST:PORT every cycle and moves the simulated cell's arm by
the corrections it receives; it runs until RSI ends (``Stop``, late-packet Timeout, a limit, an
injected fault), ``--duration`` passes, Ctrl-C or SIGTERM (``--exit-on-stdin-close``: also when
standard input closes). Exit 0 when RSI ended with Stop (or the
duration passed), non-zero when it stopped with an error.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from robcal.commands import StopSignals, add_lifetime_options
from robcal.errors import ConfigError, RobotFaultError
from robcal.net import parse_hostport


def register(sub: Any, mock_sub: Any) -> None:
    p = mock_sub.add_parser(
        "kuka-rsi", help="mock KUKA controller sending RSI frames to a driver",
        description="A KUKA controller running RSI_ON/RSI_MOVECORR: sends <Rob> frames to "
        "--send-to every cycle, applies the replies' corrections to the simulated arm.")
    p.add_argument("--send-to", required=True, metavar="HOST:PORT", help="the driver's address")
    p.add_argument("--cycle-ms", type=int, choices=(4, 12), default=4,
                   help="4 (#IPO_FAST) or 12 (#IPO)")
    p.add_argument("--cell", metavar="FILE", help="simulated cell (TOML with a [mock] table)")
    p.add_argument("--time-scale", type=float, metavar="X",
                   help="robot time per wall time (default: the cell clock's)")
    p.add_argument("--ipoc-step", type=int, metavar="N",
                   help="IPOC increment per frame (default the cycle in ms; 1 = RSI 2.x)")
    p.add_argument("--sen-type", default="ImFree", help="SENTYPE the replies must carry")
    p.add_argument("--timeout", type=int, default=100, metavar="N",
                   help="late packets that stop RSI (ETHERNET Timeout)")
    p.add_argument("--precision", type=int, default=4, help="decimals of the sent values")
    p.add_argument("--mode", choices=("absolute", "relative"), default="absolute")
    p.add_argument("--bind", default="127.0.0.1:0", metavar="HOST:PORT",
                   help="the controller's own address (default 127.0.0.1, any port)")
    p.add_argument("--start-joints", metavar="A1,...,A6",
                   help="put the arm here (degrees) before RSI starts (default: the cell's joints)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds")
    p.add_argument("--rt-priority", type=int, default=60, metavar="N",
                   help="SCHED_FIFO priority of the controller thread where permitted (0: off)")
    p.add_argument("--json", action="store_true", help="print the final counters as JSON")
    p.add_argument("--timing", metavar="FILE.npy",
                   help="write per-cycle timing at the end (numpy int64 rows: IPOC, frame due, frame "
                        "sent, reply deadline, accepted reply's kernel receive stamp or 0; "
                        "CLOCK_REALTIME ns): what bench/rsi_latency.py classifies late cycles with")
    add_lifetime_options(p)
    p.set_defaults(func=_mock_kuka_rsi)


def load_cell(path: str | None) -> Any:
    from robcal.mocks.cell.world import Cell

    return Cell.from_file(path) if path else Cell.default()


def _mock_kuka_rsi(args: argparse.Namespace) -> int:
    from robcal.mocks.devices.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

    try:
        cfg = RsiControllerConfig(cycle_ms=args.cycle_ms, time_scale=args.time_scale,
                                  ipoc_step=args.ipoc_step, sen_type=args.sen_type,
                                  timeout=args.timeout, precision=args.precision, mode=args.mode,
                                  rt_priority=args.rt_priority)
    except ValueError as exc:
        raise ConfigError(f"robcal mock kuka-rsi: {exc}") from exc
    cell = load_cell(args.cell)
    if args.start_joints:
        import numpy as np

        try:
            q = [float(v) for v in args.start_joints.split(",")]
        except ValueError:
            q = []
        if len(q) != cell.robot.nominal.n_joints:
            raise ConfigError(f"--start-joints needs {cell.robot.nominal.n_joints} numbers (degrees)")
        cell.robot.set_joints(np.radians(q))
    send_to = parse_hostport(args.send_to, what="--send-to", default_host="127.0.0.1")
    bind = parse_hostport(args.bind, what="--bind", default_host="127.0.0.1")
    ctl = KukaRsiController(cell, send_to, config=cfg, bind=bind)
    if args.timing:
        ctl.timing = []
    # a controller never pauses: in this dedicated process, no full garbage collections
    # (the loop collects the young generations between cycles)
    import gc

    gc.collect()
    gc.freeze()
    gc.disable()
    t0 = time.monotonic()
    with ctl:
        print(f"mock kuka-rsi: sending to {ctl.send_to[0]}:{ctl.send_to[1]} from "
              f"{ctl.address[0]}:{ctl.address[1]} every {cfg.cycle_ms} ms", flush=True)
        try:
            with StopSignals(exit_on_stdin_close=args.exit_on_stdin_close) as stop:
                while ctl.state == "running" and not stop.event.is_set():
                    if args.duration is not None and time.monotonic() - t0 >= args.duration:
                        break
                    ctl.wait_done(0.1)
        except KeyboardInterrupt:
            pass
        state = ctl.state
    if args.timing:
        import numpy as np

        np.save(args.timing, np.array(ctl.timing, dtype=np.int64).reshape(-1, 5))
    counters = {"state": state, "error": ctl.error_text, "frames_sent": ctl.frames_sent,
                "late": ctl.late_total, "accepted": ctl.replies_accepted,
                "wrong_sen_type": ctl.wrong_sen_type, "late_sends": ctl.late_sends,
                "max_send_lag_ms": round(ctl.max_send_lag_s * 1000.0, 3)}
    print(json.dumps(counters) if args.json else
          f"mock kuka-rsi: {state} after {ctl.frames_sent} frames, {ctl.late_total} late"
          + (f": {ctl.error_text}" if ctl.error_text else ""))
    if state == "error":
        raise RobotFaultError(f"mock kuka-rsi: {ctl.error_text}")
    return 0
