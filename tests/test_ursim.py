"""The virtual UR controller (envs/ursim) driven by the unmodified PyPI ur_rtde client.

ur_rtde always uses the standard ports on the host, so every test starts its own VirtualController on
127.0.0.1:29999/30001-30004 and stops it (the fixture), and the client runs in a child process
(envs.ursim.ClientProcess): ur_rtde's Python constructors hold the GIL while they handshake.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import socket  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

pytest.importorskip("rtde_control")

from envs.ursim import VirtualController  # noqa: E402
from envs.ursim.client_worker import ClientError  # noqa: E402
from envs.ursim.server import DEFAULT_PORTS  # noqa: E402
from mapcal.config import Config, SimulationConfig  # noqa: E402

pytestmark = pytest.mark.slow  # end-to-end: real processes, servers and runs

HOST = "127.0.0.1"
EXACT = SimulationConfig(robot_repeatability_mm=0.0, encoder_noise_rad=0.0, dh_error_m=0.0, dh_error_rad=0.0)
VERSIONS = {"cb3": "3.15.7", "eseries": "5.11.8"}
POS_TOL_M = 1e-4  # 0.1 mm
ANG_TOL_RAD = np.deg2rad(0.01)


def rot_err(p, q) -> float:
    """Angle (rad) between the rotations of two ur_rtde poses (robust near π)."""
    Ra, Rb = Rotation.from_rotvec(p[3:6]), Rotation.from_rotvec(q[3:6])
    return float((Ra.inv() * Rb).magnitude())


def assert_pose_close(p, q):
    p, q = np.asarray(p, float), np.asarray(q, float)
    assert np.linalg.norm(p[:3] - q[:3]) < POS_TOL_M, (p, q)
    assert rot_err(p, q) < ANG_TOL_RAD, (p, q)


@pytest.fixture(params=list(VERSIONS), ids=list(VERSIONS))
def vc(request):
    v = VirtualController(Config(simulation=EXACT), host=HOST, controller_version=VERSIONS[request.param])
    v.start()
    try:
        yield v
    finally:
        v.stop()


def connect(cl):
    cl.new("r", "rtde_receive.RTDEReceiveInterface", HOST)
    cl.new("c", "rtde_control.RTDEControlInterface", HOST)


def wait_for(pred, timeout_s=10.0, dt=0.02):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(dt)
    return False


def test_receive_connects_and_streams(vc, client):
    vc.rtde.keep_send_times = True
    client.new("r", "rtde_receive.RTDEReceiveInterface", HOST)
    arm = vc.controller.arm
    assert client.call("r", "isConnected")
    np.testing.assert_allclose(client.call("r", "getActualQ"), arm.get_actual_q(), atol=1e-9)
    assert_pose_close(client.call("r", "getActualTCPPose"), arm.get_actual_tcp_pose())
    assert client.call("r", "getRobotMode") == 7  # RUNNING
    assert client.call("r", "getSafetyMode") == 1  # NORMAL
    assert client.call("r", "getRuntimeState") == 1  # STOPPED: no program yet
    t0 = client.call("r", "getTimestamp")
    time.sleep(1.0)
    assert 0.8 < client.call("r", "getTimestamp") - t0 < 1.3  # controller time follows wall time
    times = np.array(vc.rtde.send_times[0])
    rate = (len(times) - 1) / (times[-1] - times[0])
    expected = 125.0 if vc.controller.version[0] <= 3 else 500.0
    assert abs(rate - expected) / expected < 0.05, rate


def test_move_sync_and_async(vc, client):
    connect(client)
    arm = vc.controller.arm
    assert client.call("c", "isProgramRunning")
    q0 = np.array(client.call("r", "getActualQ"))

    # moveJ, blocking
    q1 = q0 + np.array([0.25, -0.1, 0.1, 0.05, 0.1, -0.2])
    assert client.call("c", "moveJ", q1.tolist(), 1.05, 1.4) is True
    np.testing.assert_allclose(client.call("r", "getActualQ"), q1, atol=ANG_TOL_RAD)
    assert_pose_close(client.call("r", "getActualTCPPose"), arm.get_actual_tcp_pose())

    # moveL, blocking
    p1 = np.array(client.call("r", "getActualTCPPose"))
    p2 = p1 + np.array([0.03, -0.02, 0.04, 0, 0, 0])
    assert client.call("c", "moveL", p2.tolist(), 0.25, 1.2) is True
    assert_pose_close(client.call("r", "getActualTCPPose"), p2)
    assert_pose_close(client.call("r", "getActualTCPPose"), arm.get_actual_tcp_pose())

    # moveJ async: returns at once, progress reports running, then the target is reached
    t = time.monotonic()
    assert client.call("c", "moveJ", q0.tolist(), 1.05, 1.4, True) is True
    assert time.monotonic() - t < 0.3
    assert client.call("c", "getAsyncOperationProgress") >= 0
    assert wait_for(lambda: client.call("c", "getAsyncOperationProgress") < 0, 10)
    np.testing.assert_allclose(client.call("r", "getActualQ"), q0, atol=ANG_TOL_RAD)

    # moveL async
    p0 = np.array(client.call("r", "getActualTCPPose"))
    p3 = p0 + np.array([0.0, 0.05, -0.03, 0, 0, 0])
    assert client.call("c", "moveL", p3.tolist(), 0.25, 1.2, True) is True
    assert client.call("c", "getAsyncOperationProgress") >= 0
    assert wait_for(lambda: client.call("c", "getAsyncOperationProgress") < 0, 10)
    assert_pose_close(client.call("r", "getActualTCPPose"), p3)
    assert_pose_close(client.call("r", "getActualTCPPose"), arm.get_actual_tcp_pose())

    # kinematics answered through the output registers
    assert_pose_close(client.call("c", "getForwardKinematics"), arm.get_actual_tcp_pose())
    q_ik = client.call("c", "getInverseKinematics", p0.tolist())
    assert_pose_close(arm.forward_kinematics(np.array(q_ik)), p0)

    # stopScript ends the program
    client.call("c", "stopScript")
    assert not client.call("c", "isProgramRunning")
    assert client.call("r", "getRuntimeState") == 1


def test_servo_j_stream_and_speed_j(vc, client):
    """servoJ: a 125 Hz stream of joint targets (a 0.2 rad sine on the wrist-3 joint, then its last target held)
    is tracked and the arm ends at the last target; speedJ: the joint turns at the commanded speed until speedStop, the others
    stay put."""
    connect(client)
    q0 = np.array(client.call("r", "getActualQ"))
    seen = []
    t0 = time.monotonic()
    for k in range(166):  # one second, one period, then 0.3 s holding the last target
        q = q0.copy()
        q[5] += 0.2 * np.sin(2 * np.pi * min(k, 125) / 125)
        client.call("c", "servoJ", q.tolist(), 0.0, 0.0, 0.008, 0.1, 300)
        seen.append(client.call("r", "getActualQ")[5] - q0[5])
        time.sleep(max(0.0, t0 + (k + 1) * 0.008 - time.monotonic()))
    assert max(seen) > 0.17 and min(seen) < -0.17, (max(seen), min(seen))  # it followed the sine
    client.call("c", "servoStop", 10.0)
    time.sleep(0.5)
    q_end = np.array(client.call("r", "getActualQ"))
    assert np.abs(q_end - q).max() < 2e-3, q_end - q  # at the last target (2 mrad)

    qd = [0.0, 0.0, 0.0, 0.0, 0.0, 0.3]
    dropped = vc.controller.stats.dropped_s  # wall time the physics thread could not keep up with (a busy machine)
    t_start = time.monotonic()
    client.call("c", "speedJ", qd, 1.0, 0.008)
    t_started = time.monotonic()  # the controller got speedJ between t_start and t_started
    time.sleep(1.0)
    q_mid = np.array(client.call("r", "getActualQ"))
    assert abs(client.call("r", "getActualQd")[5] - 0.3) < 0.01  # cruising at the commanded speed
    t_stop = time.monotonic()
    client.call("c", "speedStop", 5.0)
    t_stopped = time.monotonic()  # ... and speedStop between t_stop and t_stopped
    time.sleep(0.5)
    q_stop = np.array(client.call("r", "getActualQ"))
    moved = q_stop - q_end
    # 0.3 rad/s from speedJ to speedStop, less the ramp-up (0.3 s at 1 rad/s²: 0.045 rad), plus the stop
    # (0.06 s at 5 rad/s²: 0.009 rad); the cruise lasted between the calls' bracketing times (a loaded machine
    # delays a call by tens of ms), less the wall time the physics thread dropped; 5 mrad for the cycles
    lag = vc.controller.stats.dropped_s - dropped
    cruise = np.array([t_stop - t_started, t_stopped - t_start]) - lag
    lo, hi = 0.3 * cruise - 0.045 + 0.009
    assert lo - 0.005 < moved[5] < hi + 0.005 and np.abs(moved[:5]).max() < 1e-3, (moved, lo, hi)
    assert np.abs(client.call("r", "getActualQd")).max() < 1e-3 and q_stop[5] > q_mid[5]


def test_protective_stop_mid_move(vc, client):
    connect(client)
    q0 = np.array(client.call("r", "getActualQ"))
    q1 = q0 + np.array([0.5, 0, 0, 0, 0, 0])  # 1.2 s, triangular profile; at 0.38 rad the probe meets the tank
    vc.controller.schedule_fault("protective_stop", vc.controller.motions_started + 1)  # halfway: after 0.25 rad
    try:
        ok = client.call("c", "moveJ", q1.tolist(), 1.05, 1.4)
    except ClientError:
        ok = False
    assert ok is False
    # the receive interface's stream may be one period behind the control interface's: allow for it
    assert wait_for(lambda: client.call("r", "isProtectiveStopped"), 0.5)
    q_stop = np.array(client.call("r", "getActualQ"))
    assert 0.05 < q_stop[0] - q0[0] < 0.35  # halted part-way (0.25 rad and braking; less on a busy machine)
    assert not client.call("c", "moveJ", q0.tolist())  # refused while stopped

    # recover as on a real robot: dashboard unlock, re-upload the control script
    client.new("d", "dashboard_client.DashboardClient", HOST)
    client.call("d", "connect")
    assert "PROTECTIVE_STOP" in client.call("d", "safetystatus")
    client.call("d", "unlockProtectiveStop")
    assert wait_for(lambda: not client.call("r", "isProtectiveStopped"), 2)
    assert client.call("c", "reuploadScript")
    assert wait_for(lambda: client.call("c", "isProgramRunning"), 5)
    assert client.call("c", "moveJ", q0.tolist()) is True
    np.testing.assert_allclose(client.call("r", "getActualQ"), q0, atol=ANG_TOL_RAD)


def test_emergency_stop(vc, client):
    connect(client)
    vc.controller.inject("emergency_stop")
    assert wait_for(lambda: client.call("r", "isEmergencyStopped"), 2)
    assert client.call("r", "getSafetyMode") == 7  # ROBOT_EMERGENCY_STOP
    assert client.call("c", "moveJ", client.call("r", "getActualQ")) is False


def test_dropped_connection_is_detected(vc, client):
    connect(client)
    assert client.call("r", "isConnected") and client.call("c", "isConnected")
    vc.controller.inject("drop_connection", refuse_s=5.0)
    assert wait_for(lambda: not client.call("r", "isConnected"), 4)
    assert wait_for(lambda: not client.call("c", "isConnected"), 4)


def _dashboard(cmds):
    with socket.create_connection((HOST, DEFAULT_PORTS["dashboard"]), timeout=2) as s:
        f = s.makefile("rw", newline="\n")
        out = [f.readline().rstrip("\n")]
        for cmd in cmds:
            f.write(cmd + "\n")
            f.flush()
            out.append(f.readline().rstrip("\n"))
        return out


def test_dashboard_answers(vc):
    ans = _dashboard(["robotmode", "safetystatus", "safetymode", "programState", "PolyscopeVersion",
                      "get serial number", "stop", "is in remote control", "running", "power off", "robotmode",
                      "power on", "brake release", "robotmode", "frobnicate"])
    assert ans[0] == "Connected: Universal Robots Dashboard Server"
    assert ans[1] == "Robotmode: RUNNING"
    assert ans[2] == "Safetystatus: NORMAL" and ans[3] == "Safetymode: NORMAL"
    assert ans[4].startswith("STOPPED")
    assert ans[5].startswith(f"URSoftware {vc.controller.version[0]}.{vc.controller.version[1]}.")
    assert ans[6].isdigit()
    assert ans[7] == "Stopped"  # also with no program running: ur_rtde's reconnect relies on it
    assert ans[8] == "true" and ans[9] == "Program running: false"
    assert ans[10] == "Powering off" and ans[11] == "Robotmode: POWER_OFF"
    assert ans[12] == "Powering on" and ans[13] == "Brake releasing" and ans[14] == "Robotmode: RUNNING"
    assert ans[15].startswith("could not understand")


def test_ports_released_after_stop():
    for _ in range(2):
        v = VirtualController(Config(simulation=EXACT), host=HOST).start()
        with socket.create_connection((HOST, DEFAULT_PORTS["rtde"]), timeout=2):
            pass
        v.stop()
        assert threading.active_count() < 10
    for port in DEFAULT_PORTS.values():
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((HOST, port))
