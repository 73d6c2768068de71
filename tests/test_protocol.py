"""The protocol end to end on the simulated rig: rehearsal accuracy, kill-and-resume, bad configs, receivers."""

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mapcal.calibration.observations import read_observations_csv
from mapcal.protocol.dataset import RunDirectory
from mapcal.errors import InputError
from mapcal.protocol.hardware import NpzDirectoryReceiver, RigStopped, check_workspace
from mapcal.config import BackendConfig

from conftest import ENV, ROOT, run_cli as mapcal
SMALL = """
[protocol]
mode = "grid"
steps = 2
"""  # 8 orientations x 5 points = 40 acquisitions


@pytest.mark.slow
def test_rehearsal_runs_the_whole_protocol(grid_rehearsal):
    """The default rehearsal with the paper's grid (the adaptive one: test_adaptive.py)."""
    out, stdout = grid_rehearsal
    run = RunDirectory.open(out)
    acqs = run.acquisitions()
    assert len(acqs) == 625 and [a.index for a in acqs] == list(range(625))
    assert len({a.group for a in acqs}) == 125
    assert json.loads((out / "midplane.json").read_text())["ok"]
    assert (out / "residuals.png").stat().st_size > 10_000
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["format"] == "mapcal.calibration/1" and doc["method"] == "ml"
    obs = read_observations_csv(out / "observations.csv")
    # every acquisition that found the element, plus the midplane rows of the three midplane searches
    assert len(obs) == sum(a.ok for a in acqs) + 3 and sum(a.ok for a in acqs) > 250
    assert obs.midplane.sum() == 3
    assert "X error against truth" in stdout


@pytest.mark.slow
def test_rehearsal_error_against_truth(grid_rehearsal):
    """Default (realistic) conditions: the X error against truth is below 0.3 mm and 0.2 deg."""
    out, _ = grid_rehearsal
    ev = json.loads((out / "evaluation.json").read_text())
    ml = ev["methods"]["ml"]
    assert ml["translation_error_mm"] < 0.3 and ml["rotation_error_deg"] < 0.2, ml
    sd = json.loads((out / "calibration.json").read_text())["sd_rotation_deg"]
    assert ml["rotation_error_deg"] < 3 * np.linalg.norm(sd)  # the reported uncertainty covers the error
    # and the CAD pose the pipeline started from is visibly wrong
    truth = json.loads((out / "truth.json").read_text())
    from mapcal.calibration.geometry import transform_error

    cad_rot, cad_t = transform_error(np.array(truth["cad_image_to_tcp"]), np.array(truth["image_to_tcp"]))
    assert cad_rot > 1.5 and cad_t > 1.5


def _dataset(run_dir):
    return [(a.index, a.group, a.point, a.ok) for a in RunDirectory.open(run_dir).acquisitions()], \
        np.array([np.concatenate([a.tcp_pose, a.image_mm]) for a in RunDirectory.open(run_dir).acquisitions()])


@pytest.mark.slow
def test_kill_and_resume_gives_the_same_dataset(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    full, killed = tmp_path / "full", tmp_path / "killed"
    assert mapcal("run", "--config", str(cfg), "--out", str(full), "--quiet", "--seed", "5")[0] == 0
    proc = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "run", "--config", str(cfg), "--out", str(killed),
                             "--quiet", "--seed", "5"], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    target = int(np.random.default_rng().integers(3, 36))
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        folder = killed / "acquisitions"
        if folder.is_dir() and len(list(folder.glob("*.npz"))) >= target:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(RunDirectory.open(killed).completed())
    assert 0 < n_before < 40
    code, _, stderr = mapcal("run", "--resume", str(killed), "--quiet")
    assert code == 0, stderr
    ids_full, values_full = _dataset(full)
    ids_resumed, values_resumed = _dataset(killed)
    assert ids_full == ids_resumed  # nothing lost, nothing repeated
    # the same poses, to the IK's convergence tolerance (1e-10 m / 1e-9 rad); the same noise draws, so the same
    # measurements, except that a pose differing by 1e-11 can flip one int16 sample of the synthesised data and
    # move a segmented position by a few micrometres (segmentation noise: ~100 um)
    np.testing.assert_allclose(values_resumed[:, :6], values_full[:, :6], rtol=0, atol=1e-9)
    np.testing.assert_allclose(values_resumed[:, 6:], values_full[:, 6:], rtol=0, atol=0.01, equal_nan=True)


@pytest.mark.parametrize("text, message", [
    ("[protocol]\nstpes = 3\n", "unknown key 'protocol.stpes'"),
    ("[protocol]\nmode = 'grid'\nsteps = 'five'\n", "protocol.steps"),
    ("[protocol]\nstep_deg = -5\n", "greater than 0"),
    ("[protocol]\nstep_deg = 30\nsteps = 3\ncapture_lateral_mm = 100\ncapture_depth_min_mm = 0\n"
     "capture_depth_max_mm = 500\ncapture_elevation_mm = 20\n", "unreachable"),
    ("[protocol]\nspacing_mm = 60\n", "capture range"),
])
def test_bad_config_exits_2_without_motion(tmp_path, text, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = tmp_path / "run"
    code, _, stderr = mapcal("run", "--config", str(cfg), "--out", str(out), "--quiet")
    assert code == 2, stderr
    assert stderr.startswith("error: ") and message in stderr and "Traceback" not in stderr
    assert not out.exists()  # refused before the run directory, and before any motion


@pytest.mark.slow
def test_the_runs_segmentation_settings_reach_the_segmenter(tmp_path):
    """[segmentation] in the run's config is what the protocol segments with: a range gate that ends before the
    element (5 mm; it sits ~30 mm from the arrays) leaves the midplane search without a signal."""
    cfg = tmp_path / "gate.toml"
    cfg.write_text(SMALL + "[segmentation]\nmax_range_mm = 5.0\n")
    code, _, stderr = mapcal("rehearse", "--config", str(cfg), "--out", str(tmp_path / "run"), "--quiet",
                             "--no-recording")
    assert code == 2 and "midplane search found no signal" in stderr, stderr


@pytest.mark.slow
def test_geometric_rehearsal(tmp_path):
    code, stdout, stderr = mapcal("rehearse", "--geometric", "--out", str(tmp_path / "geo"))
    assert code == 0, stderr
    assert "X error against truth" in stdout and (tmp_path / "geo" / "calibration.json").is_file()


def test_dry_run_moves_nothing(tmp_path):
    code, stdout, stderr = mapcal("run", "--config", str(ROOT / "configs" / "sim.toml"), "--dry-run")
    assert code == 0, stderr
    assert "625 acquisitions in 125 orientations" in stdout and "min optimised" in stdout


def _mount_10_config(tmp_path, midplane: str = ""):
    """configs/sim.toml with the holder 10 mm and 10 deg off its CAD pose (and ``midplane`` lines in [midplane]), the
    rig's other error sources off (conftest.without_rig_sources: the rig these seeds' cases were found on; with
    the error sources on, seed 7's extra search sees the element)."""
    from mapcal.config import load_config

    from conftest import without_rig_sources

    text = without_rig_sources((ROOT / "configs" / "sim.toml").read_text())
    text = text.replace("mount_error_mm = [2.0, 5.0]", "mount_error_mm = [10.0, 10.0]")
    text = text.replace("mount_error_deg = [2.0, 5.0]", "mount_error_deg = [10.0, 10.0]")
    assert text.count("[10.0, 10.0]") == 2
    text = text.replace("[midplane]\n", "[midplane]\n" + midplane, 1)
    path = tmp_path / f"mount10-{len(midplane)}.toml"
    path.write_text(text)
    return load_config(path)


def _find_midplane(tmp_path, config, seed: int):
    """The rig of ``seed`` and find_midplane's (record, reference pose, element image position) from home."""
    from mapcal.cli.rig import make_rig
    from mapcal.protocol.acquire import Pipeline
    from mapcal.protocol.loop import find_midplane, reference_pose

    rig = make_rig(config, seed)
    run = RunDirectory.create(tmp_path / f"run-{seed}-{len(config.midplane.find_tilts_deg)}", config_toml="",
                              config_json=config.model_dump(mode="json"), plan_json={}, backend="sim+sim", seed=seed,
                              truth=rig.truth)
    pipeline = Pipeline(rig, config, run, threaded=False)
    try:
        return rig, find_midplane(rig, config, reference_pose(rig, config), pipeline)
    finally:
        pipeline.close()


def test_an_extra_midplane_search_that_sees_nothing_is_recorded_and_skipped(tmp_path):
    """Seed 7 of the holder 10 mm / 10 deg off: the extra search at one lateral offset sees no arrival; it is
    recorded (ok false, its scan kept, no pose) and gives no midplane row, and the run goes on with the others."""
    _, (record, _, _) = _find_midplane(tmp_path, _mount_10_config(tmp_path), 7)
    ok = [e["ok"] for e in record["extra"]]
    assert len(ok) == 2 and ok.count(False) == 1 and len(record["rows"]) == 1 + ok.count(True)
    missed = record["extra"][ok.index(False)]
    assert missed["tcp_pose"] is None and len(missed["offsets_mm"]) == len(missed["amplitudes"]) >= 13


def test_a_holder_far_off_its_cad_pose_is_found_by_turning_the_probe(tmp_path):
    """Seed 3 of a holder 10 mm / 10 deg off its CAD pose: the home search's scan (6 mm) sees no arrival (the element
    in the beam's plane but its disc turned away); the probe turned 5 deg about the element's expected position
    and scanned over 12 mm finds it, and the corrected pose has the element in the true midplane. With
    ``find_tilts_deg = []`` and the home span the search fails as before, with the one-line reason."""
    from mapcal.protocol.loop import NoSignal

    rig, (record, pose, element) = _find_midplane(tmp_path, _mount_10_config(tmp_path), 3)
    assert record["ok"] and [f["found"] for f in record["find"]] == [False] * (len(record["find"]) - 1) + [True]
    assert len(record["find"]) >= 2 and record["find"][-1]["tilt_deg"] != [0.0, 0.0]
    from mapcal.calibration.geometry import pose_to_transform_m

    tcp_to_base_mm = pose_to_transform_m(pose)
    tcp_to_base_mm[:3, 3] *= 1e3
    image_to_base = tcp_to_base_mm @ np.asarray(rig.truth["image_to_tcp"])
    true_image = np.linalg.inv(image_to_base) @ np.r_[rig.truth["element_in_base_mm"], 1.0]
    # at the corrected pose the element is in the true midplane, where the search saw it (the range to within the
    # water's speed-of-sound error: +-1 C is 0.2 %, 0.06 mm at 30 mm)
    assert abs(true_image[2]) < 0.3 and abs(true_image[0] - element[0]) < 0.1 and abs(true_image[1] - element[1]) < 0.2
    with pytest.raises(NoSignal, match="midplane search found no signal from the element"):
        _find_midplane(tmp_path, _mount_10_config(tmp_path, "find_tilts_deg = []\nfind_span_mm = 6.0\n"), 3)


def test_workspace_box_refuses_targets():
    box = BackendConfig(workspace_min_m=(0.2, -0.4, 0.1), workspace_max_m=(0.8, 0.4, 0.7))
    check_workspace(np.array([[0.5, 0.0, 0.3, 3.14, 0, 0]]), box)
    with pytest.raises(InputError, match="outside the workspace box"):
        check_workspace(np.array([[0.5, 0.0, 0.3, 3.14, 0, 0], [0.9, 0.0, 0.3, 3.14, 0, 0]]), box)


def test_npz_directory_receiver_reads_what_another_program_writes(tmp_path):
    from mapcal.config import Config
    from envs.acoustics import synthesize

    data = synthesize(np.array([[0.0, 30.0, 0.0]]), Config(), np.random.default_rng(0))
    receiver = NpzDirectoryReceiver(tmp_path, timeout_s=5.0)

    def writer():
        for k in range(3):
            time.sleep(0.05)
            data.save(tmp_path / f"acq_{k:04d}.npz")

    thread = threading.Thread(target=writer)
    thread.start()
    got = [receiver.acquire() for _ in range(3)]
    thread.join()
    assert all(np.array_equal(g.rf, data.rf) for g in got)
    with pytest.raises(RigStopped, match="no channel data arrived"):
        NpzDirectoryReceiver(tmp_path, timeout_s=0.1).acquire()


def test_physical_arm_without_a_controller_exits_2(tmp_path):
    """The real ur_rtde client, a real socket, nobody listening: a clear error, exit status 2, nothing written."""
    cfg = tmp_path / "ur5.toml"
    text = (ROOT / "configs" / "ur5.toml").read_text().replace('npz_dir = "daq-out"', f'npz_dir = "{tmp_path}"')
    cfg.write_text(text.replace('host = "127.0.0.1"', 'host = "127.0.0.9"'))  # loopback, nobody listens there
    code, _, stderr = mapcal("run", "--config", str(cfg), "--out", str(tmp_path / "run"), timeout=120)
    assert code == 2, stderr
    assert "error: cannot connect to the UR controller at 127.0.0.9" in stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_protective_stop_mid_run_keeps_the_data_and_resumes(tmp_path):
    """A protective stop raised by the simulated arm in the middle of the acquisitions ends the run cleanly
    (status 'stopped', everything recorded kept); a resume then completes it with nothing lost or repeated."""
    from mapcal.cli.run import _preflight
    from mapcal.config import config_from_dict
    from mapcal.cli.rig import make_rig
    from mapcal.protocol.loop import execute
    from envs.arm import ProtectiveStop

    config = config_from_dict({"protocol": {"mode": "grid", "steps": 2}})
    rig = make_rig(config, seed=1)
    _preflight(config, rig)
    run = RunDirectory.create(tmp_path / "run", config_toml="", config_json=config.model_dump(mode="json"),
                              plan_json={}, backend="sim+sim", seed=1, truth=rig.truth)
    real_move = rig.arm.move_l
    calls = {"n": 0}

    def move_with_fault(*args, **kw):  # the fault switch: the 12th acquisition motion hits something
        if run.read_json("plan.json"):  # the plan is made: these are acquisition motions
            calls["n"] += 1
        if calls["n"] == 12:
            rig.arm.protective_stopped = True
            raise ProtectiveStop("contact: probe and tank wall")
        return real_move(*args, **kw)

    rig.arm.move_l = move_with_fault
    with pytest.raises(RigStopped, match="protective stop"):
        execute(config, run, rig, progress=False)
    assert run.status()["status"] == "stopped"
    kept = run.completed()
    assert 0 < len(kept) < 40
    run = RunDirectory.open(tmp_path / "run")
    execute(config, run, make_rig(config, seed=1), progress=False)
    assert run.completed().tolist() == list(range(40))
    # 'complete' only once the calibration and the report exist (the CLI writes it after them)
    assert run.status()["status"] == "running" and "calibrating" in run.status()["message"]


def test_a_signal_that_lands_inside_a_compiled_kernel_is_still_a_clean_stop(tmp_path, monkeypatch, capsys):
    """SIGHUP while numba's compiled segmenter runs Python (its _numba_unpickle) surfaces as a SystemError
    raised from the KeyboardInterrupt (seen in CI: a traceback and exit 1). It must end the rehearsal as any
    interrupt does: exit 2, the one-line resume hint, status 'stopped', the acquisitions recorded before it kept."""
    import signal

    import mapcal.protocol.acquire as acquire
    from mapcal.cli import main

    real_segment, calls = acquire.segment, {"n": 0}

    def segment_interrupted_at_the_fourth(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 4:
            try:
                raise KeyboardInterrupt("SIGHUP")
            except KeyboardInterrupt as ki:  # the chain numba's dispatcher builds
                raise SystemError("CPUDispatcher(<function coarse_detect>) returned a result with an exception set") from ki
        return real_segment(*args, **kw)

    monkeypatch.setattr(acquire, "segment", segment_interrupted_at_the_fourth)
    cfg = tmp_path / "small.toml"
    cfg.write_text("[protocol]\nmode = 'grid'\nsteps = 2\n[sequence]\nenabled = false\n")
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        code = main(["rehearse", "--config", str(cfg), "--out", str(tmp_path / "run"), "--quiet", "--no-recording"])
    finally:
        for s, h in handlers.items():  # main installs its stop handlers in this process
            signal.signal(s, h)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2, err
    assert err[-1] == (f"error: interrupted by SIGHUP; the arm was stopped; everything recorded is kept: resume with "
                       f"mapcal run --resume {tmp_path / 'run'}"), err
    assert not any("Traceback" in line for line in err)
    run = RunDirectory.open(tmp_path / "run")
    assert run.status()["status"] == "stopped"
    assert len(run.completed()) == 3  # the fourth never reached the disk; a resume takes it again
    # a SystemError that no signal caused is a bug and is not dressed up as a stop
    from mapcal.errors import interrupt_in

    assert interrupt_in(SystemError("bad")) is None


HOST = "127.0.0.3"  # a loopback address of its own: a `mapcal ursim` or tests/test_ursim.py on 127.0.0.1 can't interfere


@contextlib.contextmanager
def virtual_controller(tmp_path, *options, rig: str = ""):
    """`mapcal ursim --daq-dir` in its own process, with a config for `mapcal run` through ur_rtde (steps = 2,
    40 acquisitions, ``rig``: TOML of a [rig] section); yields the config path and stops the controller with
    SIGINT (it must exit 0)."""
    daq = tmp_path / "daq"
    cfg = tmp_path / "ur5.toml"
    cfg.write_text(f'[backend]\narm = "ur_rtde"\nhost = "{HOST}"\nreceiver = "npz_dir"\nnpz_dir = "{daq}"\n'
                   'npz_latest = true\n[protocol]\nmode = "grid"\nsteps = 2\n' + rig)
    server = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "ursim", "--host", HOST, "--daq-dir", str(daq),
                               "--config", str(cfg), *options], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "virtual UR controller" in server.stdout.readline()
        yield cfg
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=30)
    assert server.returncode == 0


def dashboard(command: str) -> str:
    with socket.create_connection((HOST, 29999), timeout=5) as s:
        f = s.makefile("rw", newline="\n")
        f.readline()
        f.write(command + "\n")
        f.flush()
        return f.readline().strip()


@pytest.mark.slow
def test_protocol_through_ur_rtde_and_the_virtual_controller(tmp_path):
    """The physical-arm code path end to end: `mapcal ursim --daq-dir` (the MuJoCo arm behind RTDE, dashboard
    and script ports, plus a DAQ that writes one frame per settled motion) driven by the unmodified ur_rtde
    client through `mapcal run`; it calibrates like the direct simulated backend (8-orientation protocol)."""
    with virtual_controller(tmp_path) as cfg:
        code, stdout, stderr = mapcal("run", "--config", str(cfg), "--out", str(tmp_path / "run"), "--quiet", timeout=240)
        assert code == 0, stderr
    ev = json.loads((tmp_path / "run" / "evaluation.json").read_text())["methods"]["ml"]
    assert ev["rotation_error_deg"] < 0.3 and ev["translation_error_mm"] < 0.5, ev
    assert len(RunDirectory.open(tmp_path / "run").completed()) == 40


@pytest.mark.slow
def test_protective_stop_and_dropped_connection_through_ur_rtde_then_resume(tmp_path):
    """Posing as e-Series 5.11: a protective stop halfway through motion 90 (an acquisition move; the midplane
    searches take about 70) and a dropped connection in motion 100 each end `mapcal run` with exit status 2
    and a message that names the cause; after the stop is cleared on the dashboard, `--resume` continues where
    the run ended, and the third session completes it with every acquisition recorded once, at its planned
    pose, and a calibration as accurate as an uninterrupted one."""
    run_dir = tmp_path / "run"
    with virtual_controller(tmp_path, "--controller-version", "5.11.8", "--fault", "protective_stop@90",
                            "--fault", "drop_connection@100", rig='[rig]\nrobot = "ur5e"\n') as cfg:  # the run's home: the UR5e's
        code, _, stderr = mapcal("run", "--config", str(cfg), "--out", str(run_dir), "--quiet", timeout=240)
        assert code == 2 and "error: the robot is protective-stopped" in stderr, stderr
        assert f"resume with mapcal run --resume {run_dir}" in stderr
        first = RunDirectory.open(run_dir)
        assert first.status()["status"] == "stopped"
        kept = {i: first.load(i, rf=False) for i in first.completed()}
        assert 0 < len(kept) < 40

        code, _, stderr = mapcal("run", "--config", str(cfg), "--resume", str(run_dir), "--quiet", timeout=60)
        assert code == 2 and "protective-stopped" in stderr and "unlock protective stop" in stderr, stderr
        assert dashboard("unlock protective stop") == "Protective stop releasing"

        code, _, stderr = mapcal("run", "--config", str(cfg), "--resume", str(run_dir), "--quiet", timeout=240)
        assert code == 2 and f"error: lost the connection to the UR controller at {HOST}" in stderr, stderr
        second = RunDirectory.open(run_dir)
        assert len(kept) < len(second.completed()) < 40

        code, _, stderr = mapcal("run", "--config", str(cfg), "--resume", str(run_dir), "--quiet", timeout=240)
        assert code == 0, stderr
    run = RunDirectory.open(run_dir)
    assert run.completed().tolist() == list(range(40)) and run.status()["status"] == "complete"
    for i, acq in kept.items():  # what the first session recorded is untouched
        assert run.load(i, rf=False) == acq
    plan = np.asarray(run.read_json("plan.json")["tcp_pose"])
    tcp = np.array([a.tcp_pose for a in run.acquisitions(rf=False)])
    assert np.abs(tcp[:, :3] - plan[:, :3]).max() < 1e-4  # each at its own planned pose (0.1 mm)
    ev = json.loads((run_dir / "evaluation.json").read_text())["methods"]["ml"]
    assert ev["rotation_error_deg"] < 0.3 and ev["translation_error_mm"] < 0.5, ev
