"""Backends for the physical rig: the UR arm through ur_rtde, and a lab DAQ that writes NPZ files.

Both implement the interfaces of ``mapcal.protocol.backends``. Safety checks happen before any motion: every target
must lie in the configured workspace box, and a protective or emergency stop reported by the controller ends
the run with ``RigStopped`` (the protocol keeps everything recorded so far and tells the user to resume).
"""

from __future__ import annotations

import atexit
import functools
import importlib.util
import json
import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.acoustics.channel_data import ChannelData
from mapcal.config import BackendConfig, RigConfig
from mapcal.errors import InputError, RigStopped  # RigStopped: re-exported


WATCH_S = 0.02  # s between the watchdog's looks at the ur_rtde process while it works on a request
LOST_S = 2.0  # s without a new RTDE state package (or an answer) before the connection counts as lost
CONNECT_TIMEOUT_S = 30.0  # ur_rtde's handshake, script upload and start (it waits up to 5 s for each step)
REQUEST_TIMEOUT_S = 3.0  # a state read or a stop command
CLOSE_S = 3.0
TCP_TOL_M, TCP_TOL_RAD = 1e-6, 1e-6  # the TCP read back (getTCPOffset) must be the one set, to these
PROBE_S = 0.5  # s between the watchdog's looks at the RTDE port while ur_rtde connects
RTDE_PORT = 30004


def _timeout_s(distance: float, speed: float, acceleration: float) -> float:
    """A generous bound on a trapezoidal move's duration (distance in m or rad): 3x the profile, plus 10 s."""
    return 10.0 + 3.0 * (distance / max(speed, 1e-6) + speed / max(acceleration, 1e-6))


def check_tcp_offset(active, configured, host: str) -> None:
    """InputError (one line) when the controller's TCP ``active`` (getTCPOffset after setTcp, m + rotvec, flange
    frame) is not ``configured`` (``[rig] tcp_offset``): the run would record poses of another TCP than the one
    X is stated relative to."""
    a, c = np.asarray(active, dtype=float).ravel(), np.asarray(configured, dtype=float)
    ok = a.shape == (6,) and bool(np.isfinite(a).all())
    if ok:
        angle = (Rotation.from_rotvec(a[3:]).inv() * Rotation.from_rotvec(c[3:])).magnitude()
        ok = np.linalg.norm(a[:3] - c[:3]) <= TCP_TOL_M and angle <= TCP_TOL_RAD
    if not ok:
        raise InputError(f"the UR controller at {host} reports TCP offset {np.round(a, 6).tolist()} (getTCPOffset) "
                         f"after setTcp({np.round(c, 6).tolist()}) (rig.tcp_offset): another TCP is active (an "
                         "installation or another client overriding it?); nothing moved")


def check_workspace(tcp_poses: np.ndarray, backend: BackendConfig) -> None:
    """InputError naming the first TCP target (m, Base) outside the workspace box."""
    pos = np.asarray(tcp_poses, dtype=float).reshape(-1, 6)[:, :3]
    lo, hi = np.asarray(backend.workspace_min_m), np.asarray(backend.workspace_max_m)
    bad = np.flatnonzero(((pos < lo) | (pos > hi)).any(axis=1))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"TCP target {i} at {np.round(pos[i], 4).tolist()} m lies outside the workspace box "
            f"[{list(lo)}, {list(hi)}] m (backend.workspace_min_m / workspace_max_m); nothing moved"
        )


class _Worker:
    """The ur_rtde client process (mapcal.protocol.rtde_worker) and its watchdog: every request waits with a deadline,
    and a dead, silent or stuck child becomes ``RigStopped("lost the connection to the UR controller at
    HOST")`` (the child is then killed). Messages are JSON (``send_bytes``), never pickles."""

    def __init__(self, host: str):
        import sys
        import tempfile
        from multiprocessing.connection import Connection

        self.host = host
        ours, theirs = socket.socketpair()
        self.log = tempfile.TemporaryFile()  # ur_rtde's console output; read back only to explain an abort
        package_root = str(Path(__file__).resolve().parents[2])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
        with theirs:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "mapcal.protocol.rtde_worker", str(theirs.fileno()), host, str(os.getpid())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log, env=env)
        self.conn = Connection(ours.detach())
        self.next_id = 0
        self.alive_at = 0.0  # CLOCK_MONOTONIC of the newest sign of life the child reported
        self.watch = False  # the heartbeat counts once connected
        self.dead = False

    @property
    def lost(self) -> str:
        return f"lost the connection to the UR controller at {self.host}"

    def request(self, op: str, timeout_s: float, **kw):
        """Send ``op`` and return the child's ``ok`` value; RigStopped for an error reply, a dead or silent
        child (no sign of life for ``LOST_S``), or no answer within ``timeout_s``."""
        if self.dead:
            raise RigStopped(self.lost)
        self.next_id += 1
        rid = self.next_id
        try:
            self.conn.send_bytes(json.dumps({"id": rid, "op": op, **kw}).encode())
        except OSError:
            self.kill()
            raise RigStopped(self.lost) from None
        deadline = time.monotonic() + timeout_s
        next_probe = time.monotonic() + PROBE_S
        self.alive_at = max(self.alive_at, time.monotonic())
        while True:
            try:
                ready = self.conn.poll(WATCH_S)
                reply = json.loads(self.conn.recv_bytes()) if ready else None
            except (EOFError, OSError, ValueError):  # the child is gone (or garbled its output: kill it below)
                reply = None
                self._wait(1.0)
            if reply is not None:
                if reply.get("id") == rid:
                    break
                if "alive" in reply:
                    self.alive_at = max(self.alive_at, float(reply["alive"]))
            now = time.monotonic()
            if ready and reply is None and self.proc.poll() is None:
                self.proc.kill()
            if self.proc.poll() is not None:
                code, why = self.proc.returncode, self._last_words()
                self.kill()
                if not self.watch:
                    raise RigStopped(f"cannot connect to the UR controller at {self.host}: the ur_rtde client "
                                     f"process ended with status {code}{why}")
                aborted = f" (the ur_rtde client aborted with signal {-code}{why})" if code < 0 else ""
                raise RigStopped(self.lost + aborted)
            if self.watch and now - self.alive_at > LOST_S:
                self._wait(1.0)  # a child that is dying (an abort writing its core) ends within this: say so
                if self.proc.poll() is not None:
                    continue
                self.kill()
                raise RigStopped(f"{self.lost}: no state from it for {LOST_S:g} s")
            if not self.watch and now > next_probe:  # connecting: ur_rtde's handshake starves the heartbeat
                problem = self._probe()
                if problem:
                    self.kill()
                    raise RigStopped(f"cannot connect to the UR controller at {self.host}: {problem}")
                next_probe = time.monotonic() + PROBE_S
            if now > deadline:
                self.kill()
                raise RigStopped(f"{self.lost}: no answer to {op} within {timeout_s:g} s")
        if "error" in reply:
            if reply["error"] == "lost":
                self.kill()
            raise RigStopped(reply["message"])
        return reply["ok"]

    def _last_words(self) -> str:
        """For an error message: ": " and the child's C++ exception text (its ``what():`` line) or its last line."""
        try:
            self.log.seek(0, os.SEEK_END)
            self.log.seek(max(0, self.log.tell() - 8192))
            lines = [ln.strip() for ln in self.log.read().decode("utf-8", "replace").splitlines() if ln.strip()]
        except (OSError, ValueError):
            return ""
        what = [ln for ln in lines if "what():" in ln]
        return f": {(what or lines[-1:] or [''])[0][:300]}" if lines else ""

    def _probe(self) -> str:
        """Why the controller's RTDE port refuses a connection; an empty string if it accepts (closed at once)."""
        try:
            socket.create_connection((self.host, RTDE_PORT), timeout=PROBE_S).close()
        except OSError as exc:
            return f"RTDE port {RTDE_PORT}: {exc.strerror or exc}"
        return ""

    def kill(self) -> None:
        """End the child now (SIGKILL): nothing it does can be trusted any more."""
        self.dead = True
        if self.proc.poll() is None:
            self.proc.kill()
        self._wait(5.0)
        self.conn.close()
        self.log.close()

    def _wait(self, timeout_s: float) -> None:
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass

    def close(self) -> None:
        """Disconnect ur_rtde in the child and let it exit; kill it if it does not within CLOSE_S."""
        if not self.dead:
            try:
                self.request("close", CLOSE_S)
            except RigStopped:
                pass
            self._wait(CLOSE_S)
        self.kill()


class RtdeArm:
    """The UR arm through the unmodified ur_rtde client (``RTDEControlInterface`` / ``RTDEReceiveInterface``),
    which runs in a child process (mapcal.protocol.rtde_worker): this process never blocks in ur_rtde, and ur_rtde's
    own aborts cannot take the run down. A controller that dies, goes silent or stops answering ends the run
    with ``RigStopped`` within ``LOST_S`` (moves: within their planned duration's bound, ``_timeout_s``).
    ``settle_s``: the wait after every moveL before its pose is read and the data acquired (vibration)."""

    def __init__(self, backend: BackendConfig, rig: RigConfig, settle_s: float = 0.0):
        if importlib.util.find_spec("rtde_control") is None:  # pragma: no cover - ur-rtde is a dependency
            raise InputError("ur_rtde is not installed; pip install ur-rtde")
        self.backend = backend
        self.settle_s = float(settle_s)
        self._worker = _Worker(backend.host)
        self._settled = None  # the state the last move ended in (its reply), until the next command
        atexit.register(self.close)  # also when the run ends before the protocol closes the arm
        try:
            active = self._worker.request("connect", CONNECT_TIMEOUT_S, tcp_offset=[float(v) for v in rig.tcp_offset])
            check_tcp_offset(active["tcp_offset"], rig.tcp_offset, backend.host)
            self.tcp_offset = np.asarray(active["tcp_offset"], dtype=float)  # the TCP the poses are of
        except BaseException:
            self.close()
            raise
        self._worker.watch = True

    def _move(self, kind: str, target, speed: float, acceleration: float, distance: float, settle_s: float = 0.0):
        timeout_s = _timeout_s(distance, speed, acceleration)
        self._settled = None
        self._settled = self._worker.request(
            "move", timeout_s + settle_s + 5.0, kind=kind, target=[float(v) for v in target], speed=float(speed),
            acceleration=float(acceleration), limit_s=timeout_s, settle_s=settle_s)

    def move_l(self, tcp_pose, speed: float = 0.25, acceleration: float = 1.2) -> None:
        """Linear move to ``tcp_pose`` (m, rotvec, Base) at ``speed`` m/s and ``acceleration`` m/s²."""
        check_workspace(tcp_pose, self.backend)
        distance = float(np.linalg.norm(np.subtract(np.asarray(tcp_pose, float)[:3], self.get_actual_tcp_pose()[:3])))
        self._move("moveL", tcp_pose, speed, acceleration, distance, self.settle_s)

    def move_j(self, q, speed: float = 1.05, acceleration: float = 1.4) -> None:
        """Joint move to ``q`` (rad) at ``speed`` rad/s and ``acceleration`` rad/s²."""
        distance = float(np.abs(np.subtract(q, self.get_actual_q())).max())
        self._move("moveJ", q, speed, acceleration, distance)

    def _state(self) -> dict:
        """The robot's state: the one the last move ended in (read after its settle wait; the arm holds it until
        the next command, and the next move checks the robot's safety state first), else a fresh read."""
        return self._settled or self._worker.request("state", REQUEST_TIMEOUT_S)

    def get_actual_tcp_pose(self) -> np.ndarray:
        return np.asarray(self._state()["tcp"], dtype=float)

    def get_actual_q(self) -> np.ndarray:
        return np.asarray(self._state()["q"], dtype=float)

    def stop(self) -> None:
        """Decelerate the arm (stopL), also in the middle of a move; nothing to do when the connection is lost."""
        self._settled = None
        if self._worker.dead:
            return
        try:
            self._worker.request("stop", REQUEST_TIMEOUT_S)
        except RigStopped:
            pass

    def close(self) -> None:
        self._worker.close()
        atexit.unregister(self.close)


class NpzDirectoryReceiver:
    """Channel data written by another program (a lab's DAQ) into a folder, one NPZ per acquisition in the
    docs/formats.md format. ``acquire`` returns the next file in name order that appears after the previous one
    (the writer should write to a temporary name and rename, as mapcal does); it waits ``timeout_s``."""

    def __init__(self, folder: str | Path, timeout_s: float = 10.0, poll_s: float = 0.02, latest: bool = False):
        self.latest = latest
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"receiver folder {str(self.folder)!r} does not exist (backend.npz_dir)")
        self.timeout_s, self.poll_s = timeout_s, poll_s
        self._seen = {p.name for p in self.folder.glob("*.npz")}

    def acquire(self) -> ChannelData:
        return self.capture()()

    def capture(self) -> Callable[[], ChannelData]:
        """Wait for the acquisition's file (the DAQ has captured it) and return its loader: the pipeline loads
        it beside the next motion (mapcal.protocol.acquire)."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            new = sorted(p for p in self.folder.glob("*.npz") if p.name not in self._seen)
            if new:
                pick = new[-1] if self.latest else new[0]
                self._seen.update(p.name for p in (new if self.latest else new[:1]))
                return functools.partial(ChannelData.load, pick)
            if time.monotonic() > deadline:
                raise RigStopped(f"no channel data arrived in {str(self.folder)!r} within {self.timeout_s:g} s")
            time.sleep(self.poll_s)
