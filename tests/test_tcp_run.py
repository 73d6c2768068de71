"""`mapcal run` driving a configured TCP (``[rig] tcp_offset``) instead of the flange: through the unmodified ur_rtde
client and `mapcal ursim --daq-dir` (real sockets, the real MuJoCo arm), the same rig run once with the flange and
once with a TCP 50 mm down the probe and turned gives the same X once both are in the flange frame; calibration.json
names the TCP. A controller whose active TCP is not the configured one ends the run before any motion (exit 2).

Loopback address of this file's own: 127.0.0.14."""

import json
import signal
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapcal.calibration.geometry import (covariance_to_flange, image_to_flange_mm, invert, pose_to_transform_mm,
                                         retarget_image_to_tcp, transform_error)
from mapcal.config import Config, load_config
from mapcal.probe import cad_image_to_tcp_mm

from conftest import ENV, ROOT, run_cli

HOST = "127.0.0.14"
TCP = (0.0, 0.0, 0.05, 0.1, -0.2, 0.3)  # 50 mm down the probe's shaft (flange z), turned 0.37 rad


def rig_section(tcp) -> str:
    """``[rig]`` of the same physical probe with X stated for the TCP ``tcp``: the CAD X is ``inv(TCP) · CAD``."""
    cad = retarget_image_to_tcp(cad_image_to_tcp_mm(Config()), [0.0] * 6, tcp)
    rotvec = Rotation.from_matrix(cad[:3, :3]).as_rotvec()
    return (f"[rig]\ntcp_offset = {[float(v) for v in tcp]}\ncad_image_to_tcp_mm = {cad[:3, 3].tolist()}\n"
            f"cad_image_to_tcp_rotvec = {rotvec.tolist()}\n")


def write_config(folder, name: str, tcp) -> "Path":  # noqa: F821
    """`mapcal run` through ur_rtde: grid, 8 orientations x 4 points, one short midplane search, 0.05 s settle."""
    cfg = folder / name
    cfg.write_text(f'[backend]\narm = "ur_rtde"\nhost = "{HOST}"\nreceiver = "npz_dir"\nnpz_dir = "{folder / "daq"}"\n'
                   'npz_latest = true\n[protocol]\nmode = "grid"\nsteps = 2\nn_points = 4\nsettle_time_s = 0.05\n'
                   '[midplane]\nextra_lateral_mm = []\nspan_mm = 4.0\n[sequence]\nenabled = false\n'
                   '[recording]\nenabled = false\n'
                   '[calibration]\nmax_sd_rotation_deg = 5.0\nmax_sd_translation_mm = 5.0\n' + rig_section(tcp))
    return cfg


def run_through_ursim(folder, tcp, report: bool):
    """A fresh `mapcal ursim --daq-dir` (seed 0, its installation TCP the flange: the same rig every time) and the
    protocol with ``[rig] tcp_offset = tcp`` as `mapcal run` drives it (mapcal.protocol.loop.execute, then, with
    ``report``, the calibration and report, mapcal.protocol.evaluation.report_run; else only calibration.json, from
    the default estimator, to save the report's ~15 s); returns the run directory."""
    from mapcal.calibration.estimators import calibrate
    from mapcal.cli.rig import make_rig
    from mapcal.protocol.dataset import RunDirectory
    from mapcal.protocol.evaluation import report_run, run_observations
    from mapcal.protocol.loop import execute

    folder.mkdir()
    ursim_cfg = write_config(folder, "ursim.toml", (0.0,) * 6)
    cfg = write_config(folder, "run.toml", tcp)
    config = load_config(cfg)
    server = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "ursim", "--host", HOST, "--config", str(ursim_cfg),
                               "--daq-dir", str(folder / "daq"), "--seed", "0"], cwd=ROOT, env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        first = server.stdout.readline()
        assert "virtual UR controller" in first, first + server.stdout.read()
        rig = make_rig(config, 0)
        run = RunDirectory.create(folder / "run", config_toml=cfg.read_text(), config_json=config.model_dump(mode="json"),
                                  plan_json={}, backend="ur_rtde+npz_dir", seed=0, truth=rig.truth)
        try:
            execute(config, run, rig, progress=False)
        finally:
            rig.arm.close()
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=30)
    if report:
        report_run(run, config)
    else:
        result = calibrate(run_observations(run), config.calibration)
        run.write_json("calibration.json", result.to_json(tcp_offset=config.rig.tcp_offset))
    return run.path


def _read(run, name):
    return json.loads((run / name).read_text())


@pytest.mark.slow  # real processes and servers
def test_a_run_driving_a_tcp_gives_the_flange_runs_x_in_the_flange_frame(tmp_path):
    """The same seeded rig, run with the flange and with TCP: each acquisition's pose is FK(q) · its TCP (so the
    run recorded that TCP's poses); each planned image pose (plan target · CAD X) is the same in both runs; X
    stated for the TCP, converted with calibration.json's ``tcp`` record, agrees with the flange run's X."""
    from mapcal.kinematics import fk_dh
    from mapcal.protocol.dataset import RunDirectory

    runs = {"flange": run_through_ursim(tmp_path / "flange", (0.0,) * 6, report=False),
            "tcp": run_through_ursim(tmp_path / "tcp", TCP, report=True)}
    cal = {k: _read(r, "calibration.json") for k, r in runs.items()}
    offsets = {"flange": (0.0,) * 6, "tcp": TCP}
    image_in_base = {}
    for kind, run in runs.items():
        doc, offset = cal[kind], np.asarray(offsets[kind])
        assert doc["tcp"]["frame"] == kind and doc["tcp"]["tcp_offset"] == list(offset)
        x = np.asarray(doc["image_to_tcp"])
        np.testing.assert_allclose(doc["tcp"]["image_to_flange"], image_to_flange_mm(x, offset), atol=1e-9)
        np.testing.assert_allclose(doc["tcp"]["covariance_flange"], covariance_to_flange(doc["covariance"], offset),
                                   atol=1e-15)
        acqs = RunDirectory.open(run).acquisitions(rf=False)
        tcp = pose_to_transform_mm(np.array([a.tcp_pose for a in acqs]))
        fk = fk_dh(np.array([a.q for a in acqs]), "ur5")
        fk[:, :3, 3] *= 1e3
        assert np.abs(fk @ pose_to_transform_mm(offset) - tcp).max() < 1e-3  # poses of the TCP set, to 1 um
        plan = _read(run, "plan.json")
        cad = cad_image_to_tcp_mm(load_config(run.parent / "run.toml"))
        image = pose_to_transform_mm(np.asarray(plan["tcp_pose"])) @ cad
        image_in_base[kind] = {(g, p): m for g, p, m in zip(plan["group"], plan["point"], image)}
        truth = _read(run, "truth.json")  # the run's truth, for its own TCP
        rot, t = transform_error(x, np.asarray(truth["image_to_tcp"]))
        print(f"{kind}: X against truth {rot:.4f} deg, {t:.4f} mm")
        assert rot < 3 * np.linalg.norm(doc["sd_rotation_deg"]) and t < 3 * np.linalg.norm(doc["sd_translation_mm"])
    a, b = image_in_base["flange"], image_in_base["tcp"]
    assert a.keys() == b.keys() and len(a) == 32
    worst = max(transform_error(a[k], b[k]) for k in a)
    assert worst[0] < 0.01 and worst[1] < 0.05, worst  # deg, mm: the midplane pose each plan is built around
    x_flange = np.asarray(cal["flange"]["tcp"]["image_to_flange"])
    x_tcp = np.asarray(cal["tcp"]["tcp"]["image_to_flange"])
    rot, t = transform_error(x_tcp, x_flange)
    sd_rot = np.hypot(np.asarray(cal["flange"]["sd_rotation_deg"]), np.asarray(cal["tcp"]["sd_rotation_deg"]))
    sd_t = np.hypot(np.asarray(cal["flange"]["sd_translation_mm"]), np.asarray(cal["tcp"]["sd_translation_mm"]))
    print(f"flange vs tcp X (flange frame): {rot:.4f} deg, {t:.4f} mm; combined SD {np.linalg.norm(sd_rot):.4f} deg, "
          f"{np.linalg.norm(sd_t):.4f} mm")
    assert rot < 3 * np.linalg.norm(sd_rot) and t < 3 * np.linalg.norm(sd_t), (rot, t)
    # without the conversion they differ by the TCP itself: the test tells the frames apart
    assert transform_error(np.asarray(cal["tcp"]["image_to_tcp"]), x_flange)[1] > 40.0


@pytest.mark.slow
def test_a_controller_with_another_active_tcp_ends_the_run_before_any_motion(tmp_path):
    """The controller keeps its installation's TCP whatever setTcp says (getTCPOffset reads it back): `mapcal run`
    exits 2 with one line naming both TCPs, and the arm has not moved."""
    from envs.ursim import VirtualController

    (tmp_path / "daq").mkdir()
    cfg = write_config(tmp_path, "run.toml", TCP)
    installed = [0.0, 0.0, 0.1, 0.0, 0.0, 0.0]
    vc = VirtualController(load_config(cfg), host=HOST)
    real_set_tcp = vc.controller.set_tcp
    vc.controller.set_tcp = lambda offset: real_set_tcp(installed)  # the installation's TCP stays active
    with vc:
        q0 = vc.controller.arm.get_actual_q().copy()
        code, _, stderr = run_cli("run", "--config", cfg, "--out", tmp_path / "run", "--quiet", timeout=120)
        q1 = vc.controller.arm.get_actual_q().copy()
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1, stderr
    assert lines[0].startswith(f"error: the UR controller at {HOST} reports TCP offset [0.0, 0.0, 0.1, 0.0, 0.0, 0.0] "
                               f"(getTCPOffset) after setTcp({list(TCP)}) (rig.tcp_offset)"), lines[0]
    assert np.abs(q1 - q0).max() < 1e-9
    assert not (tmp_path / "run" / "acquisitions").exists()


def test_the_tcp_record_converts_x_and_its_covariance_to_the_flange_frame():
    """calibration.json's ``tcp``: X in the flange frame is TCP · X; its covariance is the TCP-frame one turned by
    the TCP's rotation (checked by propagating samples); a zero offset is "flange" and leaves X as it is."""
    from mapcal.calibration.fit import tcp_record

    rng = np.random.default_rng(0)
    x = pose_to_transform_mm([0.01, 0.0, 0.22, -1.2, -1.2, -1.2])
    a = rng.normal(size=(6, 6)) * [0.01, 0.01, 0.01, 0.5, 0.5, 0.5]
    cov = a @ a.T
    rec = tcp_record(x, cov, TCP)
    assert rec["frame"] == "tcp" and rec["tcp_offset"] == list(TCP)
    np.testing.assert_allclose(rec["image_to_flange"], pose_to_transform_mm(TCP) @ x, atol=1e-12)
    steps = rng.multivariate_normal(np.zeros(6), cov, size=20000)  # X perturbed as the fit's covariance says
    xs = np.repeat(x[None], len(steps), axis=0)
    xs[:, :3, :3] = Rotation.from_rotvec(steps[:, :3]).as_matrix() @ x[:3, :3]
    xs[:, :3, 3] += steps[:, 3:]
    flange = image_to_flange_mm(xs, TCP)
    f0 = np.asarray(rec["image_to_flange"])
    d = np.column_stack([(Rotation.from_matrix(flange[:, :3, :3]) * Rotation.from_matrix(f0[:3, :3]).inv()).as_rotvec(),
                         flange[:, :3, 3] - f0[:3, 3]])
    np.testing.assert_allclose(np.cov(d.T), rec["covariance_flange"], atol=0.05 * np.abs(cov).max())
    flat = tcp_record(x, None, (0.0,) * 6)
    assert flat["frame"] == "flange" and "covariance_flange" not in flat
    np.testing.assert_allclose(flat["image_to_flange"], x, atol=1e-12)
    back = retarget_image_to_tcp(np.asarray(rec["image_to_flange"]), (0.0,) * 6, TCP)
    np.testing.assert_allclose(back, x, atol=1e-9)
    np.testing.assert_allclose(invert(pose_to_transform_mm(TCP)) @ f0, x, atol=1e-9)
