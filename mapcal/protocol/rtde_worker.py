"""The ur_rtde client in a child process of its own, driven by :class:`mapcal.protocol.hardware.RtdeArm`.

ur_rtde can block for good (a ``moveL`` whose connection drops while the command is sent) or abort the
interpreter (an uncaught ``boost::system::system_error`` when the controller closes the connection). Here it can
take only this process down: the parent never calls ur_rtde, it sends requests and waits with deadlines.

Started as ``python -m mapcal.protocol.rtde_worker FD HOST PARENT_PID`` (not through ``multiprocessing``, which would
import the user's main script again); FD is one end of a socket pair, framed as a
``multiprocessing.connection.Connection``, one JSON object per message (``send_bytes``; no pickle):
request ``{"id": N, "op": OP, ...}``, reply ``{"id": N, "ok": VALUE}`` or ``{"id": N, "error": KIND, "message":
TEXT}`` with KIND ``connect`` (could not connect), ``stopped`` (protective/emergency stop, program ended,
refused or overlong move), ``lost`` (the connection to the controller is gone). Ops:

- ``connect {tcp_offset}``: receive and control interfaces, ``setTcp``; ``ok`` is ``{"tcp_offset": [6]}``, the
  controller's TCP read back with ``getTCPOffset`` (the parent checks it is the one set);
- ``move {kind: "moveL"|"moveJ", target, speed, acceleration, limit_s, settle_s}``: an asynchronous ur_rtde
  move polled every ``POLL_S`` until it ends, checking the robot's state; ``ok`` is the settled state (as ``state``
  gives it, read after the settle wait and a fresh package);
- ``state``: ``{"tcp": [6], "q": [6]}`` (m + rotvec, rad);
- ``stop``: ``stopL(2.0)`` (also accepted while a move runs: the move then ends ``stopped``);
- ``close``: disconnect both interfaces; the process then exits.

Liveness: while a request runs, a thread sends ``{"alive": T}`` (T: ``time.monotonic()``, the system-wide
CLOCK_MONOTONIC) every ``HEARTBEAT_S`` in which the receive stream has moved on (new timestamp, both interfaces
connected). The parent treats no sign of life within its limit as a lost connection, so a call stuck inside
ur_rtde is noticed within that limit. When the parent dies the worker stops the arm and exits. The module
imports only the standard library and ur_rtde.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from multiprocessing.connection import Connection

POLL_S = 0.004  # s between state polls during a move (the RTDE stream is 125 or 500 Hz)
HEARTBEAT_S = 0.05
STOP_DECELERATION = 2.0  # m/s² for stopL


class Stopped(Exception):
    """Ends a request with ``{"error": kind, "message": ...}``."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class Worker:
    def __init__(self, conn, host: str, parent_pid: int):
        self.conn, self.host, self.parent_pid = conn, host, parent_pid
        self.receive = self.control = None
        self.pending: list[dict] = []  # requests read during a move
        self.busy = False  # a request is being worked on (the heartbeat runs)
        self._send_lock = threading.Lock()

    # ------------------------------------------------------------------------------------ messages
    def send(self, msg: dict) -> None:
        with self._send_lock:
            self.conn.send_bytes(json.dumps(msg).encode())

    def recv(self) -> dict:
        return json.loads(self.conn.recv_bytes().decode())

    def serve(self) -> None:
        while True:
            if self.pending:
                req = self.pending.pop(0)
            else:
                try:
                    if not self.conn.poll(0.2):
                        if os.getppid() != self.parent_pid:
                            break
                        continue
                    req = self.recv()
                except (EOFError, OSError):
                    break
            if req.get("op") == "close":
                self.disconnect()
                self.send({"id": req["id"], "ok": None})
                return
            self.busy = True
            try:
                self.send({"id": req["id"], "ok": self.handle(req)})
            except Stopped as exc:
                self.send({"id": req["id"], "error": exc.kind, "message": str(exc)})
            except (EOFError, OSError):
                break
            finally:
                self.busy = False
        self.stop_arm()  # the parent is gone: leave the arm at rest

    def handle(self, req: dict):
        op = req["op"]
        if op == "connect":
            return self.connect(req["tcp_offset"])
        if op == "move":
            return self.move(req)
        if op == "state":
            self.check_state()
            return self.state()
        if op == "stop":
            self.stop_arm()
            return None
        raise Stopped("stopped", f"unknown request {op!r}")

    # ------------------------------------------------------------------------------------- ur_rtde
    @property
    def lost(self) -> str:
        return f"lost the connection to the UR controller at {self.host}"

    def connect(self, tcp_offset) -> dict:
        import rtde_control
        import rtde_receive

        try:
            self.receive = rtde_receive.RTDEReceiveInterface(self.host)
        except RuntimeError as exc:
            raise Stopped("connect", f"cannot connect to the UR controller at {self.host}: {exc}") from None
        self.check_state()  # a stopped robot cannot start the control script: say why instead
        try:
            self.control = rtde_control.RTDEControlInterface(self.host)
        except RuntimeError as exc:
            raise Stopped("connect", f"cannot connect to the UR controller at {self.host}: {exc}") from None
        try:
            self.control.setTcp([float(v) for v in tcp_offset])
            active = [float(v) for v in self.control.getTCPOffset()]
        except RuntimeError as exc:
            raise Stopped("connect", f"cannot set the TCP on the UR controller at {self.host}: {exc}") from None
        threading.Thread(target=self.heartbeat, name="rtde-heartbeat", daemon=True).start()
        return {"tcp_offset": active}

    def heartbeat(self) -> None:
        r, c, last = self.receive, self.control, None
        while True:
            try:
                ts = r.getTimestamp()
                if ts != last and r.isConnected() and c.isConnected() and self.busy:
                    self.send({"alive": time.monotonic()})
                last = ts
            except (RuntimeError, OSError, AttributeError):  # disconnected, or the parent is gone
                return
            time.sleep(HEARTBEAT_S)

    def check_safety(self) -> None:
        """Stopped if the receive stream reports an emergency or protective stop."""
        if self.receive.isEmergencyStopped():
            raise Stopped("stopped", "the robot is emergency-stopped")
        if self.receive.isProtectiveStopped():
            raise Stopped("stopped", "the robot is protective-stopped (collision or limit); clear it on the "
                          "pendant (or the dashboard's 'unlock protective stop')")

    def check_state(self) -> None:
        """Stopped if the robot is stopped, its control script has ended, or a connection is lost."""
        r, c = self.receive, self.control
        try:
            self.check_safety()
            if not r.isConnected() or (c is not None and not c.isConnected()):
                raise Stopped("lost", self.lost)
            if c is not None and not c.isProgramRunning():
                # A stop ends the script too, and the control interface's own stream may show that a package
                # before the receive stream shows the stop: let the receive stream catch up, then name the cause.
                self.fresh_state(r.getTimestamp(), periods=4, timeout_s=0.5)
                self.check_safety()
                raise Stopped("stopped", "the ur_rtde control script is no longer running on the controller "
                              "(program stopped on the pendant or the dashboard?)")
        except RuntimeError as exc:
            raise Stopped("lost", f"{self.lost}: {exc}") from None

    def interrupted(self) -> bool:
        """A stop request (or the parent's death) arrived while a move runs; other requests wait."""
        if os.getppid() != self.parent_pid:
            return True
        while self.conn.poll(0):
            req = self.recv()
            self.pending.append(req)
            if req.get("op") in ("stop", "close"):
                return True
        return False

    def move(self, req: dict) -> None:
        what, target = req["kind"], [float(v) for v in req["target"]]
        speed, acceleration = float(req["speed"]), float(req["acceleration"])
        start = self.control.moveL if what == "moveL" else self.control.moveJ
        self.check_state()
        try:
            ok = start(target, speed, acceleration, True)
        except RuntimeError as exc:
            self.check_state()
            raise Stopped("stopped", f"{what} failed: {exc}") from None
        if ok is False:
            self.check_state()
            raise Stopped("stopped", f"{what} was refused by the controller (unreachable target or a joint limit?)")
        deadline = time.monotonic() + float(req["limit_s"])
        while True:
            self.check_state()
            if self.control.getAsyncOperationProgress() < 0:  # the script's move thread has ended
                break
            if self.interrupted():
                self.stop_arm()
                raise Stopped("stopped", f"{what} was interrupted; the arm was stopped")
            if time.monotonic() > deadline:
                self.stop_arm()
                raise Stopped("stopped", f"{what} did not finish within {req['timeout_s']:.0f} s; the arm was stopped")
            time.sleep(POLL_S)
        end = self.timestamp()
        if req.get("settle_s", 0) > 0:  # the stream moves on during the wait: fresh_state then returns at once
            time.sleep(float(req["settle_s"]))
        self.fresh_state(end)
        self.check_state()
        return self.state()

    def state(self) -> dict:
        try:
            return {"tcp": list(self.receive.getActualTCPPose()), "q": list(self.receive.getActualQ())}
        except RuntimeError as exc:
            raise Stopped("lost", f"{self.lost}: {exc}") from None

    def timestamp(self) -> float:
        """The receive stream's newest package time (controller clock, s)."""
        try:
            return self.receive.getTimestamp()
        except RuntimeError as exc:
            raise Stopped("lost", f"{self.lost}: {exc}") from None

    def fresh_state(self, start: float, periods: int = 3, timeout_s: float = 1.0) -> None:
        """Wait until the receive stream has moved on ``periods`` packages past ``start`` (its timestamp at the end
        of a motion), so the pose read next is the settled one (the two interfaces' streams can lag each other by
        a package)."""
        try:
            deadline = time.monotonic() + timeout_s
            while self.receive.getTimestamp() < start + periods * 0.008 and time.monotonic() < deadline:
                time.sleep(0.002)
        except RuntimeError as exc:
            raise Stopped("lost", f"{self.lost}: {exc}") from None

    def stop_arm(self) -> None:
        if self.control is None:
            return
        try:
            if self.control.isConnected():
                self.control.stopL(STOP_DECELERATION)
        except RuntimeError:
            pass

    def disconnect(self) -> None:
        for iface in (self.control, self.receive):
            if iface is not None:
                try:
                    iface.disconnect()
                except RuntimeError:
                    pass
        self.control = self.receive = None


def main(argv: list[str]) -> None:
    """``FD HOST PARENT_PID``. Ctrl-C and SIGHUP are ignored: a terminal sends them to the whole process group,
    and the parent handles them by asking this process to stop the arm. SIGTERM stops the arm and ends the
    process. stdout and stderr (ur_rtde's console output, an abort's) are what the parent made them: a log file."""
    fd, host, parent_pid = int(argv[0]), argv[1], int(argv[2])
    for s in (signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit)
    worker = Worker(Connection(fd), host, parent_pid)
    try:
        worker.serve()
    finally:
        worker.stop_arm()
        worker.disconnect()


def _exit(signum, frame):  # noqa: ARG001
    raise SystemExit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
