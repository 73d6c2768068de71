"""The rerun recording (mapcal.outputs.recording): run.rrd read back (entities, rows per timeline), the full rehearsal's
size, resumed sessions, the real arm's DH links, channel-data images and arrivals, and `mapcal view`."""

import json
import signal
import subprocess
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from mapcal.config import Config
from mapcal.protocol.dataset import RunDirectory
from mapcal.outputs.recording import (ACQUISITION, MIDPLANE, ROBOT_TIME, DhLinks, Recorder, arrival_samples, envelope_image,
                              grpc_url, next_segment, segment_files)

from conftest import ENV, ROOT, run_cli as mapcal
SMALL = "[protocol]\nmode = 'grid'\nsteps = 2\n"  # 8 orientations x 5 points = 40 acquisitions
ARM_LINKS = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")


def read_rrd(path) -> tuple[dict, list]:
    """{entity: {timeline or 'static': rows}} of a recording file, and its stores (recordings, blueprints)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a killed session's file has no footer: read as a stream
        reader = RrdReader(path)
        rows = defaultdict(lambda: defaultdict(int))
        for chunk in reader.stream():
            for timeline in chunk.timeline_names or ["static"]:
                rows[chunk.entity_path.lstrip("/")][timeline] += chunk.num_rows
        return rows, [reader.recordings(), reader.blueprints()]


def n_midplane_samples(run_dir) -> int:
    mid = json.loads((Path(run_dir) / "midplane.json").read_text())
    return sum(len(m["offsets_mm"]) for m in [mid, *mid["extra"]])


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recording")
    cfg = tmp / "small.toml"
    cfg.write_text(SMALL)
    out = tmp / "run"
    code, _, stderr = mapcal("rehearse", "--config", str(cfg), "--out", str(out), "--quiet")
    assert code == 0, stderr
    return out


@pytest.mark.slow
def test_run_rrd_holds_the_rig_channel_data_and_calibration(small_run):
    rows, (recordings, blueprints) = read_rrd(small_run / "run.rrd")
    assert len(recordings) == 1 and len(blueprints) == 1  # the default layout travels with the file
    meta = json.loads((small_run / "recording.json").read_text())
    assert recordings[0].recording_id == meta["recording_id"] and meta["segments"] == ["run.rrd"]
    n_acq = 40
    n_mid = n_midplane_samples(small_run)
    acqs = RunDirectory.open(small_run).acquisitions(rf=False)
    assert len(acqs) == n_acq and n_mid > 20
    # the 3-D rig: every arm link and the probe from the MuJoCo state, at every acquisition and midplane sample,
    # and the motion between them on robot_time
    for link in ARM_LINKS:
        entity = f"world/rig/{link}"
        assert rows[entity][ACQUISITION] == n_acq and rows[entity][MIDPLANE] == n_mid, entity
        assert rows[entity][ROBOT_TIME] > 2 * (n_acq + n_mid), entity
        assert rows[f"{entity}/{link}/cylinders"]["static"] == 1
    for part in ("probe_mount/boxes", "probe_probe/cylinders", "probe_head/boxes", "probe_head/spheres"):
        assert rows[f"world/rig/wrist_3_link/{part}"]["static"] == 1, part  # clamped to wrist 3: moves with it
    assert rows["world/rig/element_stand/cylinders"]["static"] == 1 and rows["world/rig/tank/boxes"]["static"] == 1
    assert not [e for e in rows if e.startswith("world/rig/") and e.count("/") == 2 and e.split("/")[2] not in
                ARM_LINKS and rows[e].get(ACQUISITION)]  # nothing else moves
    assert rows["world/tcp"][ACQUISITION] == n_acq
    for static in ("world/tcp/image", "world/tcp/image/fov_linear", "world/tcp/image/fov_convex",
                   "world/tcp/image/elements_linear", "world/tcp/image/elements_convex", "world/plan/tcp",
                   "world/element/estimate", "world/reconstructed", "results/summary", "results/ml/precision_mm"):
        assert rows[static]["static"] >= 1, static
    assert rows["world/tcp/image"]["static"] == 2  # the CAD X at the start, the calibrated X at the end
    assert rows["world/phantom"][ACQUISITION] == 8  # one virtual phantom per pose group
    # channel data of both arrays with the arrivals, one row per acquisition and per midplane sample
    for array in ("linear", "convex"):
        for part in ("image", "picks", "fit"):
            entity = f"channels/{array}/{part}"
            assert rows[entity][ACQUISITION] == n_acq and rows[entity][MIDPLANE] == n_mid, entity
    assert rows["world/tcp/image/arrival"][ACQUISITION] == n_acq
    assert rows["plots/midplane/amplitude"][MIDPLANE] == n_mid
    assert rows["plots/acquisition/snr_db"][ACQUISITION] == n_acq
    # residuals: one row per acquisition that found the element (lateral), per 3-D one (elevation)
    assert rows["plots/residuals/lateral"][ACQUISITION] == sum(a.ok for a in acqs)
    assert rows["plots/residuals/elevation"][ACQUISITION] == sum(a.ok and np.isfinite(a.image_mm[2]) for a in acqs)
    # simulation truth, logged by evaluation code
    assert rows["world/truth/element"]["static"] == 1 and rows["world/tcp/true_image"]["static"] == 1
    assert subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(small_run / "run.rrd")],
                          capture_output=True, timeout=120).returncode == 0


@pytest.mark.slow
def test_channel_images_are_decimated_uint8(small_run):
    from rerun.chunk import RrdReader

    cfg = Config()
    for chunk in RrdReader(small_run / "run.rrd").stream():
        if chunk.entity_path == "/channels/linear/image":
            fmt = chunk.to_record_batch().column("Image:format")[0][0].as_py()
            blob = chunk.to_record_batch().column("Image:buffer")[0][0].as_py()
            break
    assert (fmt["height"], fmt["width"]) == (cfg.probe.linear.n_elements, cfg.acquisition.n_samples // cfg.recording.decimation)
    assert len(blob) == fmt["width"] * fmt["height"]  # one byte per pixel


@pytest.mark.slow
def test_link_poses_are_the_mujoco_bodies(small_run):
    """The logged wrist-3 pose at an acquisition, and the probe head's windows placed by it, are the MuJoCo
    bodies' and geoms': at the reported joints up to the unmeasured repeatability offset of the physical
    (simulated) joints (RP 0.1 mm)."""
    from rerun.chunk import RrdReader
    from scipy.spatial.transform import Rotation

    from envs.scene import build_scene

    run = RunDirectory.open(small_run)
    acq = run.load(7, rf=False)
    for chunk in RrdReader(small_run / "run.rrd").stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/world/rig/wrist_3_link" and ACQUISITION in chunk.timeline_names:
            index = batch.column(ACQUISITION).to_pylist()
            if 7 in index:
                logged = np.array(batch.column("Transform3D:translation")[index.index(7)].as_py()[0])
                quat = np.array(batch.column("Transform3D:quaternion")[index.index(7)].as_py()[0])
        if chunk.entity_path == "/world/rig/wrist_3_link/probe_head/boxes":
            centres = np.array(batch.column("Boxes3D:centers")[0].as_py())
    scene = build_scene(Config(), np.asarray(run.truth["mount_error"]))
    data = scene.make_data(acq.q)
    assert np.linalg.norm(logged - data.body("ur5/wrist_3_link").xpos) < 0.2e-3
    windows = data.geom_xpos[[scene.model.geom("ur5/probe/linear_window").id, scene.model.geom("ur5/probe/convex_window").id]]
    placed = logged + Rotation.from_quat(quat).apply(centres)
    assert min(np.linalg.norm(placed - windows[0], axis=1)) < 0.3e-3
    assert min(np.linalg.norm(placed - windows[1], axis=1)) < 0.3e-3


@pytest.mark.slow
@pytest.mark.parametrize("dh_error", [0.0, 0.002])
def test_motion_frames_are_the_mujoco_kinematics(dh_error):
    """The motion between acquisitions comes from the physical arm's DH chain: the same link and flange poses
    as MuJoCo's kinematics of that arm (here with and without a DH error of the simulated arm)."""
    import mujoco
    from scipy.spatial.transform import Rotation

    from envs.arm import SimulatedArm
    from envs.links import sim_arm_links
    from envs.scene import build_scene

    base = Config()
    config = base.model_copy(update={"simulation": base.simulation.model_copy(
        update={"dh_error_m": dh_error, "dh_error_rad": dh_error})})
    scene = build_scene(config)
    arm = SimulatedArm(scene, config, np.random.default_rng(3))
    links = sim_arm_links(arm)  # the simulated rig's own drawing, as the composition root hands it over
    q = np.array(config.rig.home_q) + np.random.default_rng(0).normal(scale=0.3, size=(5, 6))
    pos, quat = links.frames(q)
    data = mujoco.MjData(arm.model)
    for k in range(len(q)):
        data.qpos[scene.qpos_adr] = q[k]
        mujoco.mj_kinematics(arm.model, data)
        flange = data.site(scene.flange_site)
        np.testing.assert_allclose(pos[k], np.vstack([data.xpos[links.moving], flange.xpos]), atol=1e-12)
        R = Rotation.from_quat(quat[k]).as_matrix()
        np.testing.assert_allclose(R[:-1], data.xmat[links.moving].reshape(-1, 3, 3), atol=1e-12)
        np.testing.assert_allclose(R[-1], flange.xmat.reshape(3, 3), atol=1e-12)  # zero TCP offset


@pytest.mark.slow
def test_resume_writes_a_new_segment_and_keeps_the_first(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "run", "--config", str(cfg), "--out", str(run_dir),
                             "--quiet"], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        folder = run_dir / "acquisitions"
        if folder.is_dir() and len(list(folder.glob("*.npz"))) >= 20:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = (run_dir / "run.rrd").read_bytes()
    n_before = len(RunDirectory.open(run_dir).completed())
    assert 0 < n_before < 40
    code, _, stderr = mapcal("run", "--resume", str(run_dir), "--quiet")
    assert code == 0, stderr
    assert [p.name for p in segment_files(run_dir)] == ["run.rrd", "run-resume-1.rrd"]
    assert (run_dir / "run.rrd").read_bytes() == first  # the killed session's recording is untouched
    meta = json.loads((run_dir / "recording.json").read_text())
    assert meta["segments"] == ["run.rrd", "run-resume-1.rrd"]
    killed, (rec0, _) = read_rrd(run_dir / "run.rrd")  # no footer (killed), still readable as a stream
    resumed, (rec1, _) = read_rrd(run_dir / "run-resume-1.rrd")
    assert rec0[0].recording_id == rec1[0].recording_id == meta["recording_id"]  # one recording in the viewer
    assert killed["plots/midplane/amplitude"][MIDPLANE] == n_midplane_samples(run_dir)
    # the resumed segment has the channel data of its own acquisitions, and every acquisition's pose
    assert resumed["channels/linear/image"][ACQUISITION] == 40 - n_before
    assert resumed["world/tcp"][ACQUISITION] == 40 and resumed["plots/acquisition/amplitude"][ACQUISITION] == 40
    assert resumed["results/summary"]["static"] == 1
    assert next_segment(run_dir).name == "run-resume-2.rrd"
    code, stdout, _ = mapcal("view", str(run_dir), "--print")
    assert code == 0 and stdout.split()[-2:] == [str(run_dir / "run.rrd"), str(run_dir / "run-resume-1.rrd")]


@pytest.mark.slow
def test_real_arm_links_from_joint_angles_and_no_truth(tmp_path):
    """The physical arm has no MuJoCo state: links from DH kinematics of the reported joints; robot_time is
    the wall clock; nothing of the simulation's truth is logged."""
    from envs.acoustics import synthesize
    from mapcal.kinematics import fk_dh
    from rerun.chunk import RrdReader

    from mapcal.protocol.dataset import Acquisition
    from mapcal.acoustics.segmentation import segment

    config = Config()
    rec = Recorder(tmp_path / "run.rrd", config, DhLinks("ur5"), recording_id="3f0c8a52-6d4e-4a3c-9b7e-2d1f0a9c8b71",
                   sim_time=False)
    data = synthesize(np.array([[1.0, 30.0, 0.2]]), config, np.random.default_rng(0))
    seg = segment(data)
    q = np.array(config.rig.home_q)
    for i in range(3):
        acq = Acquisition(index=i, group=0, point=i, tcp_pose=[0.5, 0.0, 0.3, 3.14, 0.0, 0.0], q=q + 0.01 * i,
                          image_mm=seg.position_mm()[0], range_mm=float(seg.range_mm[0]), amplitude=1.0, snr_db=20.0,
                          ok=bool(seg.ok[0]), time_s=1.75e9 + i)
        rec.log_acquisition(acq, data, seg)
    rec.close()
    rows, _ = read_rrd(tmp_path / "run.rrd")
    for k in range(1, 7):
        assert rows[f"world/rig/link_{k}"][ACQUISITION] == 3 and rows[f"world/rig/link_{k}/capsules"]["static"] == 1
    assert rows["channels/linear/image"][ACQUISITION] == 3 and rows["channels/convex/picks"][ACQUISITION] == 3
    assert not [e for e in rows if "truth" in e or "true_" in e]
    logged, stamps = [], []  # the rows may come in several chunks (sent at most Recorder.FLUSH_S apart)
    for chunk in RrdReader(tmp_path / "run.rrd").stream():
        if chunk.entity_path == "/world/rig/link_6" and ACQUISITION in chunk.timeline_names:
            batch = chunk.to_record_batch()
            logged += [v[0] for v in batch.column("Transform3D:translation").to_pylist()]
            stamps += batch.column(ROBOT_TIME).to_pylist()
    np.testing.assert_allclose(logged, fk_dh(q + 0.01 * np.arange(3)[:, None], "ur5")[:, :3, 3], atol=1e-6)
    assert stamps[0].timestamp() == pytest.approx(1.75e9)  # a timestamp timeline, not a duration


def test_log_estimate_records_the_sds_the_estimated_frame_and_the_chosen_poses(tmp_path):
    """log_estimate (the adaptive protocol calls it after each group): X's SDs as series on the acquisition
    timeline at the group's last acquisition, the estimated image frame as a transform, markers on the refitted
    groups' TCP positions, each new local search once in the log; NullRecorder takes the same call."""
    from envs.acoustics import synthesize
    from rerun.chunk import RrdReader

    from mapcal.acoustics.segmentation import segment
    from mapcal.outputs.recording import NullRecorder
    from mapcal.protocol.dataset import Acquisition
    from mapcal.probe import cad_image_to_tcp_mm

    config = Config()
    rec = Recorder(tmp_path / "run.rrd", config, DhLinks("ur5"), recording_id="5b1d2e3f-4a5b-4c6d-8e7f-0a1b2c3d4e5f",
                   sim_time=False)
    data = synthesize(np.array([[1.0, 30.0, 0.2]]), config, np.random.default_rng(0))
    seg = segment(data)
    q = np.array(config.rig.home_q)
    x = cad_image_to_tcp_mm(config)
    events = []
    sds = []
    for g in range(3):
        for p in range(2):
            i = 2 * g + p
            acq = Acquisition(index=i, group=g, point=p, tcp_pose=[0.5 + 0.01 * i, 0.0, 0.3, 3.14, 0.0, 0.0],
                              q=q, image_mm=seg.position_mm()[0], range_mm=float(seg.range_mm[0]), amplitude=1.0,
                              snr_db=20.0, ok=bool(seg.ok[0]), time_s=1.75e9 + i)
            rec.log_acquisition(acq, data, seg)
        if g == 1:
            events.append({"kind": "local_search", "group": 1, "found": True, "offsets_mm": [-0.5, 0.5]})
        x_g = x.copy()
        x_g[:3, 3] += g  # the estimate moves: 1 mm per group along each axis
        sds.append((1.0 / (g + 1), 2.0 / (g + 1)))
        entry = {"group": g, "n_acquisitions": 2 * g + 2, "n_found": 2 * g + 2, "image_to_tcp": x_g.tolist(),
                 "element_in_base_mm": [500.0, 0.0, 120.0], "covariance": np.eye(6).tolist(),
                 "sd_rotation_deg": sds[-1][0], "sd_translation_mm": sds[-1][1], "predicted_time_s": 3.0 * g}
        rec.log_estimate(entry, events)
        NullRecorder().log_estimate(entry, events)
    rec.close()
    rows, _ = read_rrd(tmp_path / "run.rrd")
    assert rows["plots/estimate/sd_rotation_deg"][ACQUISITION] == 3
    assert rows["world/tcp/estimate"][ACQUISITION] == 3 and rows["world/chosen"][ACQUISITION] == 3
    assert rows["log/protocol"][ACQUISITION] == 1  # the one local search, logged once
    columns = {"plots/estimate/sd_translation_mm": "Scalars:scalars", "world/tcp/estimate": "Transform3D:translation",
               "world/chosen": "Points3D:positions"}
    got = defaultdict(list)  # entity -> [(acquisition index, value)], over every chunk
    for chunk in RrdReader(tmp_path / "run.rrd").stream():
        path = chunk.entity_path.lstrip("/")
        if path in columns and ACQUISITION in chunk.timeline_names:
            batch = chunk.to_record_batch()
            got[path] += zip(batch.column(ACQUISITION).to_pylist(), batch.column(columns[path]).to_pylist())
    seq, sd = zip(*sorted(got["plots/estimate/sd_translation_mm"]))
    assert seq == (1, 3, 5)  # each group's last acquisition
    np.testing.assert_allclose([v[0] for v in sd], [s[1] for s in sds])
    t = np.array([v[0] for _, v in sorted(got["world/tcp/estimate"])])
    np.testing.assert_allclose(t, (x[:3, 3] + np.arange(3)[:, None]) * 1e-3, atol=1e-9)  # mm -> m
    assert [len(v) for _, v in sorted(got["world/chosen"])] == [2, 4, 6]  # each refitted group's 2 TCPs, accumulated


def test_envelope_image_and_arrivals_land_on_the_signal():
    """The channel image is max |rf| per block in dB below full scale; the drawn arrival of each used element
    sits on that row's brightest column."""
    from envs.acoustics import synthesize

    from mapcal.acoustics.segmentation import segment

    rf = np.array([[0, 32767, -32768, 3, 327, -3277, 0, 0, 1]], dtype=np.int16)
    img = envelope_image(rf, 4, 40.0)
    expect = np.clip(1 + 20 * np.log10(np.maximum([32768, 3277, 1], 1e-9) / 32767) / 40, 0, 1) * 255
    np.testing.assert_array_equal(img[0], expect.astype(np.uint8))
    config = Config()
    data = synthesize(np.array([[-3.0, 28.0, 0.1]]), config, np.random.default_rng(1))
    seg = segment(data)
    assert seg.ok[0]
    image = envelope_image(data.rf[0], 4, 50.0)
    d = seg.linear.distance_mm[0]
    used = np.flatnonzero(np.isfinite(d))
    cols = arrival_samples(d[used], data.sos, float(data.t0_per_acq()[0]), data.fs) / 4
    brightest = image[used].argmax(axis=1)
    assert np.median(np.abs(brightest + 0.5 - cols)) <= 1.0 and len(used) > 20


def test_viewer_addresses():
    assert grpc_url("127.0.0.1:9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert grpc_url("9000") == "rerun+http://127.0.0.1:9000/proxy"
    assert grpc_url("rerun+http://lab-pc:9876/proxy") == "rerun+http://lab-pc:9876/proxy"
    for bad in ("nonsense", "host:0", "http://host:9876", "host:99999"):
        with pytest.raises(ValueError, match="not a viewer address"):
            grpc_url(bad)


def _one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    return lines[0]


@pytest.mark.slow
def test_view_bad_input_exits_2(tmp_path, small_run):
    code, _, stderr = mapcal("view", str(tmp_path / "nowhere"))
    assert code == 2 and "does not exist" in _one_error_line(stderr)
    (tmp_path / "empty").mkdir()
    code, _, stderr = mapcal("view", str(tmp_path / "empty"))
    assert code == 2 and "has no rerun recording" in _one_error_line(stderr)
    headless = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    code, _, stderr = mapcal("view", str(small_run), env=headless)
    assert code == 2 and "needs a display" in _one_error_line(stderr)
    code, stdout, _ = mapcal("view", str(small_run), "--print")
    cmd = stdout.split()
    assert code == 0 and Path(cmd[0]).name == "rerun" and cmd[1:3] == ["--bind", "127.0.0.1"]
    assert cmd[3:] == [str(small_run / "run.rrd")]


@pytest.mark.slow
def test_spawn_without_a_display_and_bad_recording_config_exit_2_before_anything_moves(tmp_path):
    headless = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = tmp_path / "run"
    code, _, stderr = mapcal("rehearse", "--out", str(out), "--spawn", env=headless)
    assert code == 2 and "--spawn needs a display" in _one_error_line(stderr) and not out.exists()
    for text, key in (("[recording]\nconnect = 'somewhere'\n", "recording.connect"),
                      ("[recording]\ndecimation = 0\n", "recording.decimation")):
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text)
        code, _, stderr = mapcal("rehearse", "--config", str(cfg), "--out", str(out))
        assert code == 2 and key in _one_error_line(stderr) and not out.exists()
    code, _, stderr = mapcal("rehearse", "--out", str(out), "--connect", "nowhere:0")
    assert code == 2 and "not a viewer address" in _one_error_line(stderr)


@pytest.mark.slow
def test_connect_streams_the_run_live(tmp_path):
    """--connect: a live receiver (the rerun binary saving what it is sent, bound to 127.0.0.1) gets the run as
    it happens, the same rows as run.rrd; with nobody listening the run is refused before anything moves."""
    import socket

    from mapcal.outputs.recording import viewer_executable

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, cfg = tmp_path / "run", tmp_path / "small.toml"
    cfg.write_text(SMALL)
    code, _, stderr = mapcal("rehearse", "--config", str(cfg), "--out", str(out), "--connect", f"127.0.0.1:{port}")
    assert code == 2 and "no rerun viewer listens" in _one_error_line(stderr) and not out.exists()
    live = tmp_path / "live.rrd"
    server = subprocess.Popen([viewer_executable(), "--bind", "127.0.0.1", "--port", str(port), "--save", str(live)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        code, _, stderr = mapcal("rehearse", "--config", str(cfg), "--out", str(out), "--quiet", "--connect",
                                 f"127.0.0.1:{port}")
        assert code == 0, stderr
        time.sleep(1.0)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    streamed, _ = read_rrd(live)
    saved, _ = read_rrd(out / "run.rrd")
    for entity in ("channels/linear/image", "world/rig/wrist_3_link", "plots/residuals/lateral"):
        assert streamed[entity][ACQUISITION] == saved[entity][ACQUISITION] > 0, entity
    assert streamed["results/summary"]["static"] == 1


@pytest.mark.slow
def test_no_recording_writes_no_rrd(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "run"
    code, _, stderr = mapcal("rehearse", "--config", str(cfg), "--out", str(out), "--quiet", "--no-recording")
    assert code == 0, stderr
    assert not segment_files(out) and not (out / "recording.json").exists() and (out / "report.html").is_file()
    code, _, stderr = mapcal("view", str(out))
    assert code == 2 and "has no rerun recording" in _one_error_line(stderr)


@pytest.mark.slow
def test_full_rehearsal_recording_is_complete_and_under_200_mb(grid_rehearsal):
    """The default rehearsal's recording with the paper's grid (the run tests/test_protocol.py checks: last in this
    file, so that the worker running test_protocol.py has usually made it by now)."""
    out, stdout = grid_rehearsal
    size = (out / "run.rrd").stat().st_size
    assert size < 200e6, size
    rows, _ = read_rrd(out / "run.rrd")
    assert rows["channels/linear/image"][ACQUISITION] == 625 and rows["channels/convex/image"][ACQUISITION] == 625
    assert rows["channels/linear/image"][MIDPLANE] == n_midplane_samples(out)
    assert rows["world/rig/wrist_3_link"][ACQUISITION] == 625
    assert rows["world/phantom"][ACQUISITION] == 125
    assert "recording" in stdout and (out / "report.html").is_file()
    timing = json.loads((out / "timing.json").read_text())
    assert 0 < timing["logging"] < timing["total"]
