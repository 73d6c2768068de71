"""Faults on the physical-arm path: the controller dies under `mapcal run`, `mapcal run` is sent SIGTERM, Ctrl-C or
SIGHUP, and the virtual controller meets hostile traffic. Real processes, the real ur_rtde client, real sockets.

Loopback addresses of this file's own (no other test or engineer uses them): 127.0.0.4 (controller kills),
127.0.0.5 (SIGTERM on the physical path), 127.0.0.6 (hostile traffic).
"""

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from mapcal.protocol.dataset import RunDirectory

pytestmark = pytest.mark.slow  # end-to-end: real processes, servers and runs

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
EXIT_WITHIN_S = 10.0  # 'within seconds' (docs/ursim.md): a hang would reach the 30 s timeout; 5 s was too
# tight on a loaded CI machine (5.3 s measured there for a frozen controller: 2 s of silence, then the shutdown)


def config(tmp_path, host, recording=False, n_points=5) -> Path:
    """`mapcal run` through ur_rtde to `mapcal ursim --daq-dir` at ``host``: 8 orientations x ``n_points``
    acquisitions (40 by default), one midplane search."""
    cfg = tmp_path / "ur5.toml"
    cfg.write_text(f'[backend]\narm = "ur_rtde"\nhost = "{host}"\nreceiver = "npz_dir"\nnpz_dir = "{tmp_path / "daq"}"\n'
                   'npz_latest = true\n[protocol]\nmode = "grid"\nsteps = 2\n'
                   f'n_points = {n_points}\n[midplane]\nextra_lateral_mm = []\n'
                   f'[recording]\nenabled = {"true" if recording else "false"}\n[sequence]\nenabled = false\n'
                   # one midplane search leaves X's rotation about 1.2° uncertain: the run's calibration must not be
                   # refused by the observability gate (1° by default), since these tests are about faults
                   '[calibration]\nmax_sd_rotation_deg = 5.0\nmax_sd_translation_mm = 5.0\n')
    return cfg


class Ursim:
    """`mapcal ursim --daq-dir` in its own process; its stdout (the controller's log) is collected by a thread."""

    def __init__(self, cfg: Path, host: str, *options):
        self.proc = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "ursim", "--host", host, "--config", str(cfg),
                                      "--daq-dir", str(cfg.parent / "daq"), *options], cwd=ROOT, env=ENV,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        first = self.proc.stdout.readline()
        assert "virtual UR controller" in first, first + self.proc.stdout.read()
        self._reader = threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")), daemon=True)
        self._reader.start()

    def stop(self, sig=signal.SIGINT) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        code = self.proc.wait(timeout=30)
        self._reader.join(timeout=5)
        return code

    @property
    def log(self) -> str:
        return "".join(self.lines)


@contextlib.contextmanager
def ursim(cfg, host, *options):
    server = Ursim(cfg, host, *options)
    try:
        yield server
    finally:
        server.stop()


def run_process(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mapcal.cli", "run", *args, "--quiet"], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def n_done(run_dir: Path) -> int:
    folder = run_dir / "acquisitions"
    return len([p for p in folder.glob("*.npz") if not p.name.startswith(".")]) if folder.is_dir() else 0


def wait_until(pred, timeout_s, proc=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def has_child(proc: subprocess.Popen) -> bool:
    """Whether ``proc`` has started a process (`mapcal run`: its ur_rtde client, mapcal.protocol.rtde_worker)."""
    try:
        return bool(Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split())
    except OSError:
        return False


def status(run_dir: Path) -> str:
    return json.loads((run_dir / "status.json").read_text())["status"]


def assert_stopped_with_hint(code, stderr, run_dir):
    """Exit 2; stderr is the session's first line ("run directory: ..." / "resuming ...") and one `error:` line
    ending in the resume hint: no traceback, no ur_rtde abort."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert code == 2, stderr
    assert [line.startswith("error: ") for line in lines] in ([True], [False, True]), stderr
    assert len(lines) == 1 or lines[0].startswith(("run directory: ", "resuming ")), stderr
    assert lines[-1].endswith(f"resume with mapcal run --resume {run_dir}"), stderr
    assert status(run_dir) == "stopped"


@pytest.mark.slow
def test_controller_killed_during_run_always_exits_2_then_resumes(tmp_path):
    """20 kills of `mapcal ursim` under `mapcal run` (10 SIGKILL, 10 SIGINT, seeded random order and moments: in
    the midplane search, during ur_rtde's connect and script upload, mid-move, between moves): every time exit
    status 2 within seconds with one `error:` line ending in the resume hint and status `stopped`; a final resume
    completes the run with every planned acquisition exactly once."""
    host = "127.0.0.4"
    n_acq = 56  # 20 sessions record ~40 (the pipeline captures up to 2 ahead of disk): the plan must outlast them
    cfg = config(tmp_path, host, n_points=n_acq // 8)
    run_dir = tmp_path / "run"
    rng = np.random.default_rng(14)
    kills = rng.permutation([signal.SIGKILL] * 10 + [signal.SIGINT] * 10)
    connect_phase = set(rng.choice(np.arange(2, 20), size=3, replace=False).tolist())  # kills while connecting
    seen = []
    for k, sig in enumerate(kills):
        server = Ursim(cfg, host)
        before = n_done(run_dir)
        proc = run_process(*(["--config", str(cfg), "--out", str(run_dir)] if k == 0 else ["--resume", str(run_dir)]))
        try:
            if k == 0:  # in the midplane search (the run directory exists, the arm moves)
                assert wait_until(lambda: (run_dir / "run.json").is_file(), 60, proc)
                time.sleep(rng.uniform(0.5, 3.0))
                phase = "midplane"
            elif k == 1:  # right after the midplane search has been stored
                assert wait_until(lambda: (run_dir / "midplane.json").is_file(), 120, proc), proc.communicate()
                time.sleep(rng.uniform(0.0, 0.5))
                phase = "after midplane"
            elif k in connect_phase:  # ur_rtde's handshake, script upload, first commands
                assert wait_until(lambda: has_child(proc), 60, proc), proc.communicate()  # its ur_rtde process
                time.sleep(rng.uniform(0.0, 1.0))
                phase = "connect"
            else:  # once this session has recorded an acquisition: mid-move, settling, or between commands
                assert wait_until(lambda: n_done(run_dir) > before, 60, proc), proc.communicate()
                time.sleep(rng.uniform(0.0, 1.0))
                phase = "acquiring"
            assert proc.poll() is None, proc.communicate()  # the run was still going when the controller died
            t_kill = time.monotonic()
            server.proc.send_signal(sig)
            _, stderr = proc.communicate(timeout=30)
            elapsed = time.monotonic() - t_kill
        finally:
            if proc.poll() is None:
                proc.kill()
            server.stop(signal.SIGKILL)
        seen.append((signal.Signals(sig).name, phase, round(elapsed, 2), stderr.strip().split("error: ")[-1][:80]))
        assert elapsed < EXIT_WITHIN_S, seen
        assert_stopped_with_hint(proc.returncode, stderr, run_dir)
        assert "lost the connection to the UR controller at 127.0.0.4" in stderr or phase == "connect", stderr
    assert 0 < n_done(run_dir) < n_acq, seen
    with ursim(cfg, host):
        proc = run_process("--resume", str(run_dir))
        _, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr
    run = RunDirectory.open(run_dir)
    assert run.completed().tolist() == list(range(n_acq)) and status(run_dir) == "complete"
    assert [a.index for a in run.acquisitions(rf=False)] == list(range(n_acq))  # each once, in plan order
    plan = np.asarray(run.read_json("plan.json")["tcp_pose"])
    tcp = np.array([a.tcp_pose for a in run.acquisitions(rf=False)])
    assert np.abs(tcp[:, :3] - plan[:, :3]).max() < 1e-4  # each at its own planned pose (0.1 mm)
    print(seen)


def test_sigterm_stops_the_physical_arm_and_leaves_a_resumable_run(tmp_path):
    """SIGTERM to `mapcal run` through ur_rtde in the middle of the acquisitions: the controller's log shows the
    stopL the run sent, the recording is closed (it has its footer), the run is `stopped` with the resume hint
    (exit 2), and a resume completes it."""
    host = "127.0.0.5"
    cfg = config(tmp_path, host, recording=True)
    run_dir = tmp_path / "run"
    with ursim(cfg, host) as server:
        proc = run_process("--config", str(cfg), "--out", str(run_dir))
        assert wait_until(lambda: n_done(run_dir) >= 3, 120, proc), proc.communicate()
        n_log = len(server.lines)
        proc.send_signal(signal.SIGTERM)
        t = time.monotonic()
        _, stderr = proc.communicate(timeout=30)
        assert time.monotonic() - t < EXIT_WITHIN_S
        assert_stopped_with_hint(proc.returncode, stderr, run_dir)
        assert "interrupted by SIGTERM" in stderr
        assert wait_until(lambda: "stopL(2) from the client" in "".join(server.lines[n_log:]), 5), server.log
        n_stopped = n_done(run_dir)
        assert 3 <= n_stopped < 40
        from rerun.chunk import RrdReader

        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a file without its footer warns
            assert sum(1 for _ in RrdReader(run_dir / "run.rrd").stream()) > 0

        proc = run_process("--resume", str(run_dir))
        _, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr
    assert RunDirectory.open(run_dir).completed().tolist() == list(range(40)) and status(run_dir) == "complete"


def test_a_frozen_controller_is_a_lost_connection(tmp_path):
    """A controller that keeps its connections open but goes silent (SIGSTOP: no more state packages, no answers)
    in the middle of a move: ur_rtde would wait on it; `mapcal run` ends within seconds with the resume hint."""
    host = "127.0.0.5"
    cfg = config(tmp_path, host)
    run_dir = tmp_path / "run"
    server = Ursim(cfg, host)
    try:
        proc = run_process("--config", str(cfg), "--out", str(run_dir))
        assert wait_until(lambda: (run_dir / "run.json").is_file(), 60, proc), proc.communicate()
        time.sleep(1.0)  # the midplane search: moving
        server.proc.send_signal(signal.SIGSTOP)
        t = time.monotonic()
        _, stderr = proc.communicate(timeout=30)
        assert time.monotonic() - t < EXIT_WITHIN_S
        assert_stopped_with_hint(proc.returncode, stderr, run_dir)
        assert f"lost the connection to the UR controller at {host}" in stderr
    finally:
        server.proc.send_signal(signal.SIGCONT)
        server.stop(signal.SIGKILL)


def test_an_aborting_ur_rtde_client_cannot_take_the_run_down(tmp_path):
    """ur_rtde aborting (SIGABRT, as its uncaught boost::system::system_error does) in the middle of a move:
    `mapcal run` ends with exit 2, one `error:` line and the resume hint; the controller saw the arm stop."""
    host = "127.0.0.5"
    cfg = config(tmp_path, host)
    run_dir = tmp_path / "run"
    with ursim(cfg, host):
        proc = run_process("--config", str(cfg), "--out", str(run_dir))
        assert wait_until(lambda: (run_dir / "run.json").is_file() and has_child(proc), 60, proc), proc.communicate()
        time.sleep(1.0)  # the midplane search: moving
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        child = next(int(c) for c in children if b"rtde_worker" in Path(f"/proc/{c}/cmdline").read_bytes())
        os.kill(child, signal.SIGABRT)
        t = time.monotonic()
        _, stderr = proc.communicate(timeout=30)
        assert time.monotonic() - t < EXIT_WITHIN_S
    assert_stopped_with_hint(proc.returncode, stderr, run_dir)
    assert f"lost the connection to the UR controller at {host}" in stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP])
def test_ctrl_c_and_sighup_stop_a_rehearsal_with_the_resume_hint(tmp_path, sig):
    """Ctrl-C and SIGHUP to `mapcal rehearse` (the simulated arm) in the middle of the acquisitions: exit 2, one
    `error:` line naming the signal and how to resume, status `stopped`, the recording closed with its footer."""
    cfg = tmp_path / "small.toml"
    cfg.write_text("[protocol]\nmode = 'grid'\nsteps = 2\n[sequence]\nenabled = false\n")
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "rehearse", "--config", str(cfg), "--out",
                             str(run_dir), "--quiet"], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert wait_until(lambda: n_done(run_dir) >= 2, 180, proc), proc.communicate()
    proc.send_signal(sig)
    t = time.monotonic()
    _, stderr = proc.communicate(timeout=30)
    assert time.monotonic() - t < EXIT_WITHIN_S
    assert_stopped_with_hint(proc.returncode, stderr, run_dir)
    name = "Ctrl-C" if sig == signal.SIGINT else "SIGHUP"
    assert f"interrupted by {'SIGINT' if sig == signal.SIGINT else name}" in stderr, stderr
    assert 2 <= n_done(run_dir) < 40
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert sum(1 for _ in RrdReader(run_dir / "run.rrd").stream()) > 0


def _rtde_timestamps(host, n=2, dt=0.5):
    """The controller clock as the unmodified ur_rtde receive interface sees it, ``n`` readings ``dt`` apart."""
    from envs.ursim import ClientProcess

    with ClientProcess(timeout_s=20) as cl:
        cl.new("r", "rtde_receive.RTDEReceiveInterface", host)
        out = []
        for _ in range(n):
            out.append(cl.call("r", "getTimestamp"))
            time.sleep(dt)
        return out


def _dashboard(host, command):
    with socket.create_connection((host, 29999), timeout=5) as s:
        f = s.makefile("rw", newline="\n")
        f.readline()
        f.write(command + "\n")
        f.flush()
        return f.readline().strip()


def test_hostile_script_and_endless_line_leave_the_controller_running(tmp_path):
    """The 57-byte script with an out-of-range register offset (to the secondary port) and 20 MiB without a newline
    (to the dashboard): the controller stays responsive, its clock advances, and `mapcal run` then completes."""
    host = "127.0.0.6"
    cfg = config(tmp_path, host)
    script = b"def rtde_control():\n  global reg_offset_int = 100000\nend\n"
    assert len(script) == 57
    with ursim(cfg, host) as server:
        with socket.create_connection((host, 30002), timeout=5) as s:
            s.sendall(script)
        assert wait_until(lambda: "refused: reg_offset_int = 100000" in server.log, 5), server.log
        t0, t1 = _rtde_timestamps(host)
        assert 0.3 < t1 - t0 < 1.5  # the clock runs
        assert _dashboard(host, "robotmode") == "Robotmode: RUNNING"
        assert _dashboard(host, "safetystatus") == "Safetystatus: NORMAL"

        t = time.monotonic()
        with socket.create_connection((host, 29999), timeout=10) as s:
            chunk = b"x" * (1 << 20)
            with contextlib.suppress(OSError):  # the controller closes the connection after 64 KiB
                for _ in range(20):
                    s.sendall(chunk)
        assert time.monotonic() - t < 5.0
        assert wait_until(lambda: "without a newline" in server.log, 5), server.log
        t0, t1 = _rtde_timestamps(host)
        assert 0.3 < t1 - t0 < 1.5
        assert _dashboard(host, "robotmode") == "Robotmode: RUNNING"

        proc = run_process("--config", str(cfg), "--out", str(tmp_path / "run"))
        _, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr
    assert RunDirectory.open(tmp_path / "run").completed().tolist() == list(range(40))


def test_an_exception_in_the_physics_loop_is_a_protective_stop():
    """Whatever goes wrong inside a tick (here the arm raising IndexError) protective-stops the controller with a
    message naming it; the physics thread lives on and the clock advances."""
    from envs.ursim.controller import SAFETY_PROTECTIVE_STOP, Controller

    c = Controller()
    c.start()
    try:
        def broken(*args, **kw):
            raise IndexError("list index out of range")

        c.arm.advance = broken
        c.request_motions([("movej", c.arm.get_actual_q() + 0.1, 1.0, 1.0)])
        assert wait_until(lambda: c.snapshot().safety_mode == SAFETY_PROTECTIVE_STOP, 2)
        assert any("controller fault: IndexError" in text for _, text in c.text_messages)
        t0 = c.snapshot().timestamp
        time.sleep(0.2)
        assert c.snapshot().timestamp > t0 + 0.1 and c._thread.is_alive()
        assert c.snapshot().safety_status_bits & (1 << 2)  # what ur_rtde reads as a protective stop
    finally:
        c.stop()


def test_lines_are_bounded_and_scanned_once():
    """read_lines: 20 MiB without a newline ends the connection after 64 KiB, in well under a second; lines split
    across chunks and many lines in one chunk come out whole."""
    from envs.ursim.lines import LineTooLong, read_lines

    a, b = socket.socketpair()
    stop = threading.Event()
    try:
        a.sendall(b"one\ntw")
        a.sendall(b"o\r\n" + b"x\n" * 1000 + b"last\n")
        lines = []
        gen = read_lines(b, stop)
        while len(lines) < 1003:
            lines.append(next(gen))
        assert lines[:2] == ["one", "two\r"] and lines[2:1002] == ["x"] * 1000 and lines[1002] == "last"

        def flood():
            with contextlib.suppress(OSError):
                for _ in range(20):
                    a.sendall(b"y" * (1 << 20))

        t = time.monotonic()
        threading.Thread(target=flood, daemon=True).start()
        with pytest.raises(LineTooLong, match="without a newline"):
            next(gen)
        assert time.monotonic() - t < 1.0
    finally:
        a.close()
        b.close()


def test_an_idle_controller_sleeps(tmp_path):
    """`mapcal ursim` with nothing to do uses little CPU (it was 0.6 of a core in every second): under 0.2 in the
    quietest of four 1-s windows (on a loaded machine its start-up can run into the first)."""
    cfg = tmp_path / "empty.toml"
    cfg.write_text("")
    with ursim(cfg, "127.0.0.6") as server:
        time.sleep(1.5)  # start-up, then the arm has been at rest for longer than IDLE_AFTER_S
        stat = Path(f"/proc/{server.proc.pid}/stat")
        cpu = lambda: sum(int(v) for v in stat.read_text().rsplit(")", 1)[1].split()[11:13]) / os.sysconf("SC_CLK_TCK")  # noqa: E731
        loads = []
        for _ in range(4):
            c0, t0 = cpu(), time.monotonic()
            time.sleep(1.0)
            loads.append((cpu() - c0) / (time.monotonic() - t0))
    assert min(loads) < 0.2, loads
