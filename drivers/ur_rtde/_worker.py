"""The process that owns the ``ur_rtde`` objects for one ``ur-rtde`` driver.

Why a process: ``ur_rtde``'s Python constructors (``RTDEControlInterface``,
``RTDEReceiveInterface``) hold the GIL while they block on the controller (the handshake reads
have no timeout), so in the procedure's own process a silent or half-open controller would
freeze every thread, Ctrl-C included. Here they can only freeze this worker, which the driver
kills when its deadline passes.

Protocol: one JSON object per line on each of two sockets (``--fd`` control calls,
``--sample-fd`` readings): a request ``{"id": n, "op":
…, "args": {…}}``, a reply ``{"id": n, "ok": true, "result": …}`` or ``{"id": n, "ok": false,
"kind": …, "error": …}``. Requests are served one after another. This file imports only the
standard library and ``ur_rtde`` (it starts quickly, and runs with ``python -I``); all unit
conversion and fault typing happen in the driver. ur_rtde's own messages (stdout/stderr) go to
the driver's log.
"""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
import traceback
from typing import Any

RECEIVE_FIELDS = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "robot_mode", "safety_mode",
                  "safety_status_bits", "runtime_state"]


class Fault(Exception):
    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class Worker:
    def __init__(self) -> None:
        self.r: Any = None
        self.c: Any = None
        self.d: Any = None
        self.info: dict[str, Any] = {}

    # ---- connect ----------------------------------------------------------------------
    def connect(self, host: str, frequency: float, upper_range: bool, replace_running_program: bool,
                tcp_mode: str) -> dict[str, Any]:
        import dashboard_client
        import rtde_control
        import rtde_receive

        d = dashboard_client.DashboardClient(host)
        try:
            d.connect(2000)
        except Exception as exc:
            raise Fault("dashboard", f"{type(exc).__name__}: {exc}") from exc
        self.d = d
        ver = str(d.polyscopeVersion()).strip()
        nums = [int(v) for v in ver.split(".") if v.isdigit()]
        if len(nums) < 2:
            raise Fault("protocol", f"dashboard PolyscopeVersion reply {ver!r} has no version number")
        major, minor = nums[0], nums[1]
        info: dict[str, Any] = {"version": ver}
        if major >= 10:
            raise Fault("unsupported", f"PolyScope X {info['version']}: the ur-rtde driver supports CB3 "
                        "(3.x) and e-Series (5.x) controllers")
        if major == 5 and minor > 5:
            info["serial"] = d.getSerialNumber()
        info["model"] = d.getRobotModel() if major >= 5 else "CB3"
        if major >= 5 and not d.isInRemoteControl():
            raise Fault("remote_off", "the robot is in local control")
        mode = d.robotmode()
        info["robot_mode"] = mode
        self.r = rtde_receive.RTDEReceiveInterface(host, frequency, RECEIVE_FIELDS, False, upper_range)
        bits = self.r.getSafetyStatusBits()
        if bits & ((1 << 7) | (1 << 6) | (1 << 5)):
            raise Fault("emergency_stop", f"safety status bits {bits:#x}")
        if bits & (1 << 2):
            raise Fault("protective_stop", f"safety status bits {bits:#x}")
        if self.r.getRobotMode() != 7:
            raise Fault("not_ready", f"robot mode {self.r.getRobotMode()} ({mode})")
        if self.r.getRuntimeState() == 2:
            state = str(d.programState())
            if "rtde_control" not in state:  # not ur_rtde's own script left by an earlier session
                if not replace_running_program:
                    raise Fault("program_running", state)
                # stop it here: ur_rtde would ask it to stop through the registers, which a
                # program that is not its control script never reads (a 300 s wait)
                reply = d.stop() if hasattr(d, "stop") else None
                for _ in range(100):
                    if self.r.getRuntimeState() != 2:
                        break
                    time.sleep(0.02)
                else:
                    raise Fault("program_running", f"{state} (dashboard stop: {reply})")
        flags = rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
        # the remote-control check is done above, for every host (ur_rtde skips it for localhost)
        flags |= rtde_control.RTDEControlInterface.FLAG_DISABLE_REMOTE_CONTROL_CHECK
        if upper_range:
            flags |= rtde_control.RTDEControlInterface.FLAG_UPPER_RANGE_REGISTERS
        for attempt in range(6):
            try:
                self.c = rtde_control.RTDEControlInterface(host, frequency, flags)
                break
            except Exception as exc:  # RuntimeError, or logic_error for a script that does not start
                if "already in use" in str(exc):
                    # the controller may not have noticed yet that an earlier session closed
                    if attempt < 5:
                        time.sleep(0.2)
                        continue
                    raise Fault("in_use", str(exc)) from exc
                raise Fault("script", str(exc)) from exc
        if not self.c.isProgramRunning():
            raise Fault("script", "the control script is not running after the upload")
        info["tcp_user"] = list(self.c.getTCPOffset())
        if tcp_mode == "zero":
            if not self.c.setTcp([0.0] * 6):
                raise Fault("script", "setTcp([0, 0, 0, 0, 0, 0]) failed")
            info["tcp_zeroed"] = True
        self.info = info
        return info

    # ---- operations -------------------------------------------------------------------
    def sample(self) -> dict[str, Any]:
        r, c = self.r, self.c
        for _ in range(10):
            t1 = r.getTimestamp()
            pose = r.getActualTCPPose()
            q = r.getActualQ()
            qd = r.getActualQd()
            bits = r.getSafetyStatusBits()
            runtime = r.getRuntimeState()
            mode = r.getRobotMode()
            t2 = r.getTimestamp()
            if t1 == t2:
                break
        else:
            raise Fault("protocol", "no consistent RTDE sample in 10 tries")
        progress = c.getAsyncOperationProgressEx()
        return {"t": t1, "pose": list(pose), "q": list(q), "qd": list(qd), "bits": bits,
                "runtime": runtime, "mode": mode, "async_running": progress.isAsyncOperationRunning(),
                "async_id": progress.operationId(), "connected": bool(r.isConnected() and c.isConnected()),
                "program": bool(c.isProgramRunning())}

    def movel(self, pose: list[float], v: float, a: float) -> bool:
        return bool(self.c.moveL(pose, v, a, True))

    def movej(self, q: list[float], v: float, a: float) -> bool:
        return bool(self.c.moveJ(q, v, a, True))

    def stop(self, kind: str, decel: float) -> bool:
        if kind == "joint":
            self.c.stopJ(decel, False)
        else:
            self.c.stopL(decel, False)
        return True

    def steady(self) -> bool:
        return bool(self.c.isSteady())

    def set_tcp(self, tcp: list[float]) -> bool:
        return bool(self.c.setTcp(tcp))

    def close(self, restore_tcp: list[float] | None) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.c is not None:
            try:
                if restore_tcp is not None and self.c.isProgramRunning():
                    out["tcp_restored"] = bool(self.c.setTcp(restore_tcp))
                self.c.stopScript()
            except Exception as exc:
                out["error"] = str(exc)
        return out


def serve(sock: socket.socket, w: Worker, ops: tuple[str, ...]) -> None:
    """Answer the requests on ``sock`` one after another."""
    rd = sock.makefile("r", encoding="utf-8")
    for line in rd:
        req = json.loads(line)
        op, args = req.get("op"), req.get("args") or {}
        reply: dict[str, Any] = {"id": req.get("id")}
        try:
            fn = getattr(w, op) if op in ops else None
            if fn is None:
                raise Fault("protocol", f"unknown worker operation {op!r}")
            if w.c is None and op not in ("connect", "close"):
                raise Fault("protocol", "not connected")
            reply.update(ok=True, result=fn(**args))
        except Fault as exc:
            reply.update(ok=False, kind=exc.kind, error=str(exc))
        except Exception as exc:
            reply.update(ok=False, kind="error", error=f"{type(exc).__name__}: {exc}",
                         trace=traceback.format_exc(limit=3))
        sock.sendall((json.dumps(reply) + "\n").encode())
        if op == "close":
            break


def main() -> int:
    """Two links: ``--fd`` for the control calls (served in order; some block for a while inside
    ur_rtde, e.g. ``isSteady`` waiting for the script), ``--sample-fd`` for readings, served by
    their own thread so a stalled stream is seen while a control call still waits."""
    fd = int(sys.argv[sys.argv.index("--fd") + 1])
    sfd = int(sys.argv[sys.argv.index("--sample-fd") + 1])
    w = Worker()
    sampler = threading.Thread(target=serve, args=(socket.socket(fileno=sfd), w, ("sample",)),
                               daemon=True, name="sample")
    sampler.start()
    serve(socket.socket(fileno=fd), w, ("connect", "movel", "movej", "stop", "steady", "set_tcp", "close"))
    sys.stdout.flush()
    sys.stderr.flush()
    # skip ur_rtde's destructors (each disconnect sleeps 500 ms); the OS closes the sockets
    import os

    os._exit(0)


if __name__ == "__main__":
    time.sleep(0)
    raise SystemExit(main())
