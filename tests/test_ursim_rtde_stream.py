"""RTDE output as a real controller streams it: a second, independent RTDE client (a raw recorder written here with
socket + struct, UR's example recipe of 31 standard outputs at 125 Hz plus a 50 Hz recipe) records while ur_rtde
moves the arm, with and without a CPU hog spinning on the second core. Each packet is one control cycle's state,
stamped with that cycle's controller time: strictly increasing, on the recipe's grid, median step its period,
and the joint positions of consecutive packets differ as the reported joint speeds say over the stamps' step.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import socket  # noqa: E402
import struct  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("rtde_control")

from envs.ursim import VirtualController  # noqa: E402
from mapcal.config import Config, SimulationConfig  # noqa: E402

pytestmark = pytest.mark.slow  # end-to-end: real processes and sockets

HOST = "127.0.0.12"
EXACT = SimulationConfig(robot_repeatability_mm=0.0, encoder_noise_rad=0.0, dh_error_m=0.0, dh_error_rad=0.0)
# UR's example recording recipe (RTDE client library, record_configuration.xml) with the types UR documents
RECORD = {"timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
          "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
          "actual_current": "VECTOR6D", "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D",
          "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
          "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D",
          "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32",
          "safety_mode": "INT32", "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE",
          "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE",
          "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D",
          "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32"}
SLOW = {"timestamp": "DOUBLE", "actual_q": "VECTOR6D", "runtime_state": "UINT32"}
FMT = {"DOUBLE": "d", "UINT64": "Q", "UINT32": "I", "INT32": "i", "VECTOR6D": "6d", "VECTOR3D": "3d",
       "VECTOR6INT32": "6i"}
WIDTH = {"VECTOR6D": 6, "VECTOR3D": 3, "VECTOR6INT32": 6}


class Recorder:
    """A raw RTDE v2 client: handshake, output recipes, start; a thread reads packets into ``packets``
    (recipe id, controller time at receipt, {name: value})."""

    def __init__(self, host: str, recipes: list[tuple[float, dict]], clock):
        self.sock = socket.create_connection((host, 30004), timeout=5)
        self.buf = b""
        self.clock = clock
        self.packets: list[tuple[int, float, dict]] = []
        self.stop = threading.Event()
        assert self.request(86, struct.pack(">H", 2)) == b"\x01"  # protocol version 2 accepted
        major = struct.unpack(">IIII", self.request(118))[0]
        assert major == 5
        self.recipes = {}
        for freq, fields in recipes:
            reply = self.request(79, struct.pack(">d", freq) + ",".join(fields).encode())
            rid, types = reply[0], reply[1:].decode().split(",")
            assert rid > 0 and types == list(fields.values()), types  # the types UR documents
            self.recipes[rid] = (list(fields), list(fields.values()), struct.Struct(">" + "".join(FMT[t] for t in types)))
        assert self.request(83) == b"\x01"  # started
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _message(self) -> tuple[int, bytes]:
        while len(self.buf) < 3 or len(self.buf) < struct.unpack_from(">H", self.buf)[0]:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("RTDE server closed the connection")
            self.buf += data
        size, typ = struct.unpack_from(">HB", self.buf)
        payload, self.buf = self.buf[3:size], self.buf[size:]
        return typ, payload

    def request(self, typ: int, payload: bytes = b"") -> bytes:
        self.sock.sendall(struct.pack(">HB", 3 + len(payload), typ) + payload)
        while True:
            rtyp, reply = self._message()
            if rtyp == typ:
                return reply

    def _read(self) -> None:
        while not self.stop.is_set():
            try:
                typ, payload = self._message()
            except (OSError, ConnectionError):
                return
            if typ == 85:
                names, types, st = self.recipes[payload[0]]
                flat, values = st.unpack(payload[1:]), {}
                for name, t in zip(names, types):
                    n = WIDTH.get(t, 1)
                    values[name], flat = (flat[:n] if n > 1 else flat[0]), flat[n:]
                self.packets.append((payload[0], self.clock(), values))

    def close(self) -> None:
        self.stop.set()
        self.sock.close()
        self.thread.join(timeout=2)


def stamps(packets, rid) -> np.ndarray:
    return np.array([v["timestamp"] for r, _, v in packets if r == rid])


def stream_figures(ts: np.ndarray) -> dict:
    """Median and min step, max gap (s), repeated stamps of one recipe's timestamps."""
    d = np.diff(ts)
    return {"packets": len(ts), "median_step_s": float(np.median(d)), "min_step_s": float(d.min()),
            "max_gap_s": float(d.max()), "repeats": int(np.sum(d == 0)), "reordered": int(np.sum(d < 0))}


@pytest.fixture
def cpu_hog(request):
    """A subprocess spinning in a busy loop on the second core (when there is one) for the test's duration."""
    if not request.param:
        yield None
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(proc.pid, {cpus[-1]})
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=5)


@pytest.mark.parametrize("cpu_hog", [False, True], ids=["quiet", "hog"], indirect=True)
def test_a_second_rtde_client_records_one_cycle_per_packet_on_the_controller_clock(cpu_hog, client):
    with VirtualController(Config(simulation=EXACT), host=HOST, controller_version="5.11.8") as vc:
        c = vc.controller
        client.new("r", "rtde_receive.RTDEReceiveInterface", HOST)
        client.new("c", "rtde_control.RTDEControlInterface", HOST)
        rec = Recorder(HOST, [(125.0, RECORD), (50.0, SLOW)], c.now)
        try:
            q0 = np.array(client.call("r", "getActualQ"))
            q1 = q0 + np.array([0.25, -0.1, 0.1, 0.05, 0.1, -0.2])
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:  # ur_rtde moves the arm back and forth meanwhile
                for q in (q1, q0):
                    assert client.call("c", "moveJ", q.tolist(), 1.05, 1.4) is True
            stamp_ur = client.call("r", "getTimestamp")
            now = c.now()
            client.call("c", "stopScript")
            client.delete("c")
            client.delete("r")
        finally:
            rec.close()
        overruns = c.stats.overruns
    # ur_rtde's stream is on the same clock (the controller's, seconds since it started: a few here, against
    # ~1e4 s since boot or ~1.8e9 s since the epoch); its last state may be a few cycles old on a loaded machine
    assert now - 1.0 < stamp_ur <= now
    fast, slow = stamps(rec.packets, 1), stamps(rec.packets, 2)
    figures = {"125 Hz": stream_figures(fast), "50 Hz": stream_figures(slow)}
    print(f"\nrecorder ({'hog' if cpu_hog else 'quiet'}): {figures}; physics overruns {overruns}")
    for ts, period in ((fast, 0.008), (slow, 0.02)):
        d = np.diff(ts)
        assert np.all(d > 0)  # strictly increasing: never repeated, never reordered
        assert np.abs(ts / period - np.round(ts / period)).max() < 1e-6  # on the recipe's grid of cycles
        assert abs(np.median(d) - period) < 1e-9
    # skipping is the exception: most cycles arrive (72 % seen on a loaded machine, the test's own reader
    # starved; a controller that streamed at half the rate would give at most 50 %)
    assert len(fast) > 0.6 * 125 * (fast[-1] - fast[0])
    lag = np.array([t - v["timestamp"] for r, t, v in rec.packets if r == 1])
    assert lag.min() > -1e-9 and np.median(lag) < 0.2  # on the controller clock: never ahead of it, not stale

    # each packet is its cycle's state: the joints moved as the packets' joint speeds say over the stamps' step
    q = np.array([v["actual_q"] for r, _, v in rec.packets if r == 1])
    qd = np.array([v["actual_qd"] for r, _, v in rec.packets if r == 1])
    assert np.ptp(q[:, 0]) > 0.2  # the arm moved
    moving = np.abs(qd[1:, 0]) > 0.3
    fd = np.diff(q, axis=0) / np.diff(fast)[:, None]
    err = np.abs(fd - 0.5 * (qd[1:] + qd[:-1]))[moving]
    assert moving.sum() > 100 and np.percentile(err, 95) < 0.01, np.percentile(err, [50, 95, 100])


class _SetTcpProgram:
    """A program whose every cycle sets the TCP (as the control script does on setTcp)."""

    def __init__(self, tcp):
        self.tcp = tcp

    def step(self, controller) -> bool:
        controller.set_tcp(self.tcp)
        return True


def test_a_late_tick_publishes_every_cycle_a_stream_needs_each_with_its_own_state():
    """The physics thread woken 3 cycles late runs them one by one and publishes each cycle on an output grid, stamped
    with its controller time; the idle arm's cycles keep its state; a TCP set by the program in the last cycle shows
    in that cycle's TCP pose only (it protective-stopped with a TypeError once); a tick with no new cycle does
    nothing."""
    from envs.ursim.controller import SAFETY_NORMAL, Controller

    c = Controller(Config(simulation=EXACT))
    c.add_output_grid(1)
    c.tick(1)
    c.tick(400)  # at rest for over 0.5 s: idle, the arm's fields are reused
    pose = c.snapshot().actual_TCP_pose
    tcp = [0.01, -0.02, 0.15, 0.1, -0.05, 0.2]
    assert c.run_program(_SetTcpProgram(tcp))
    c.tick(403)
    snaps = [c.snapshot_at(k) for k in (401, 402, 403)]
    assert c.safety_mode == SAFETY_NORMAL and all(s is not None for s in snaps)
    assert [s.timestamp for s in snaps] == [k * c.tick_s for k in (401, 402, 403)]
    assert snaps[0].actual_TCP_pose == snaps[1].actual_TCP_pose == pose
    np.testing.assert_allclose(snaps[2].actual_TCP_pose, c.arm.forward_kinematics(np.array(snaps[2].actual_q)))
    assert np.abs(np.subtract(snaps[2].actual_TCP_pose, pose)).max() > 0.01
    c.tick(403)
    assert c.snapshot() is snaps[2]
