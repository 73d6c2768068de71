"""The adaptive protocol (mapcal/protocol/adaptive.py) on the simulated rig: keyed, deterministic decisions, truth
never read, resume after an interruption, the stopping rule, the local search, and the estimates.json format."""

import json
import os
import shutil

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import tomllib  # noqa: E402

from conftest import ROOT  # noqa: E402
from mapcal.cli.rig import make_rig  # noqa: E402
from mapcal.config import config_from_dict  # noqa: E402
from mapcal.errors import InputError  # noqa: E402
from mapcal.probe import cad_image_to_tcp_mm  # noqa: E402
from mapcal.calibration.geometry import pose_to_transform  # noqa: E402
from mapcal.protocol.adaptive import (  # noqa: E402
    Estimate, _poses, candidate_information, candidate_rotations, choose_layout, fit_estimate, group_transforms,
    layout_gains, local_search_offsets, online_observations, plateau_gain, stop_reason, x_log_det_cov)
from mapcal.protocol.plan import layout_offsets_mm, path_times  # noqa: E402
from mapcal.protocol.evaluation import run_observations  # noqa: E402
from mapcal.protocol.visibility import predict_visibility  # noqa: E402
from mapcal.protocol.dataset import RunDirectory  # noqa: E402
from mapcal.protocol.hardware import RigStopped  # noqa: E402
from mapcal.protocol.loop import execute  # noqa: E402

SEED = 3
BUDGET = 90
RESEARCH = {"adaptive_lateral_mm": [-14.0, 14.0], "adaptive_span_mm": 1.0}  # two short re-searches


def sim_config(midplane=None, **protocol):
    """configs/sim.toml with ``protocol`` and ``midplane`` overrides, recording and sequence off, and the encoders
    not quantised (these tests check the protocol's poses to a few um; 2^18 counts per turn move the reported TCP
    by ~7 um RMS)."""
    data = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
    data["simulation"].pop("encoder_counts_per_turn", None)
    data["protocol"].update(protocol)
    data["midplane"].update(midplane or {})
    data["recording"]["enabled"] = False
    data["sequence"] = {"enabled": False}
    return config_from_dict(data)


def new_run(path, config, seed=SEED, *, truth=True, rig=None):
    rig = rig or make_rig(config, seed)
    if not truth:
        rig.truth = None
    run = RunDirectory.create(path, config_toml="", config_json=config.model_dump(mode="json"), plan_json={},
                              backend="sim+sim", seed=seed, truth=rig.truth)
    return run, rig


def decisions(path):
    return [(d["kind"], np.array(d["tcp_pose"]), np.array(d["rotvec_deg"])) for d in RunDirectory.open(path).decisions()]


def assert_same_decisions(a, b, atol=0.0):
    """The same groups chosen in the same order: kinds, rotations (deg) and TCP poses (m, rad) within ``atol``."""
    da, db = decisions(a), decisions(b)
    assert [d[0] for d in da] == [d[0] for d in db]
    for (_, pose_a, rot_a), (_, pose_b, rot_b) in zip(da, db):
        np.testing.assert_allclose(rot_a, rot_b, rtol=0, atol=atol)
        np.testing.assert_allclose(pose_a, pose_b, rtol=0, atol=atol)


def dataset(path):
    acqs = RunDirectory.open(path).acquisitions(rf=False)
    return [(a.index, a.group, a.point, a.ok) for a in acqs], np.array([np.r_[a.tcp_pose, a.image_mm] for a in acqs])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One adaptive run with a 90-acquisition budget (seed 3) and two midplane re-searches."""
    config = sim_config(RESEARCH, max_acquisitions=BUDGET)
    path = tmp_path_factory.mktemp("adaptive") / "ref"
    run, rig = new_run(path, config)
    execute(config, run, rig, progress=False)
    run.unlock()
    return path, config


def test_estimates_json_has_the_documented_format(reference):
    path, config = reference
    doc = json.loads((path / "estimates.json").read_text())
    assert set(doc) == {"format", "mode", "stop_reason", "target_sd_deg", "target_sd_mm", "estimates", "events",
                        "midplane_searches"}
    assert doc["format"] == "mapcal.estimates/1" and doc["mode"] == "adaptive"
    assert doc["stop_reason"] == "budget" and doc["target_sd_deg"] == 0.05 and doc["target_sd_mm"] == 0.05
    keys = {"group", "n_acquisitions", "n_found", "image_to_tcp", "element_in_base_mm", "covariance",
            "sd_rotation_deg", "sd_translation_mm", "predicted_time_s"}
    assert len(doc["estimates"]) >= 3
    for e in doc["estimates"]:
        assert set(e) == keys
        assert np.shape(e["image_to_tcp"]) == (4, 4) and np.shape(e["element_in_base_mm"]) == (3,)
        cov = np.array(e["covariance"])
        assert cov.shape == (6, 6)
        assert e["sd_rotation_deg"] == pytest.approx(np.degrees(np.sqrt(np.linalg.eigvalsh(cov[:3, :3])[-1])))
        assert e["sd_translation_mm"] == pytest.approx(np.sqrt(np.linalg.eigvalsh(cov[3:, 3:])[-1]))
        assert 0 <= e["n_found"] <= e["n_acquisitions"] <= BUDGET
    assert np.all(np.diff([e["predicted_time_s"] for e in doc["estimates"]]) > 0)
    assert np.all(np.diff([e["n_acquisitions"] for e in doc["estimates"]]) > 0)
    # the budget: the next group (with its local search) would not have fitted
    last = doc["estimates"][-1]["n_acquisitions"]
    assert last + config.protocol.n_points + len(local_search_offsets(config)) > BUDGET
    for event in doc["events"]:
        assert event["kind"] == "local_search" and isinstance(event["found"], bool) and event["offsets_mm"]


def test_acquisitions_are_sequential_and_follow_the_stored_decisions(reference):
    path, config = reference
    run = RunDirectory.open(path)
    acqs, stored = run.acquisitions(rf=False), run.decisions()
    assert [a.index for a in acqs] == list(range(len(acqs))) and len(acqs) <= BUDGET
    assert sorted({a.group for a in acqs}) == list(range(len(stored)))
    kinds = [d["kind"] for d in stored]
    first = kinds.index("midplane")
    assert first >= 3 and set(kinds[:first]) == {"warmup"} and kinds[first:first + 2] == ["midplane"] * 2
    assert set(kinds[first + 2:]) == {"adaptive"}
    for a in acqs:
        if stored[a.group]["kind"] != "midplane" and a.point < config.protocol.n_points:  # a planned point (local-search ones are n_points + j)
            planned = np.array(stored[a.group]["tcp_pose"][a.point])
            assert np.linalg.norm(a.tcp_pose[:3] - planned[:3]) < 3e-3  # within a local-search shift (m)
    plan = json.loads((path / "plan.json").read_text())  # the visited poses, stored at the end
    assert plan["n_acquisitions"] == len(acqs) and plan["group"] == [a.group for a in acqs]


def test_midplane_re_searches_replace_the_cad_axis_rows(reference):
    """Once X is estimated: a re-search at each midplane.adaptive_lateral_mm, pure translations along the estimated
    elevation axis stored in its decision (before its motion), recorded as acquisitions; their rows (each at its
    peak acquisition) replace the CAD-axis searches' rows in midplane.json, which keeps those as cad_axis_rows."""
    path, config = reference
    run = RunDirectory.open(path)
    acqs, stored = run.acquisitions(rf=False), run.decisions()
    midplane = json.loads((path / "midplane.json").read_text())
    searches = json.loads((path / "estimates.json").read_text())["midplane_searches"]
    groups = [d["group"] for d in stored if d["kind"] == "midplane"]
    assert [s["group"] for s in searches] == groups and [s["lateral_mm"] for s in searches] == [-14.0, 14.0]
    assert len(midplane["cad_axis_rows"]) == 1 + len(config.midplane.extra_lateral_mm)
    assert len(midplane["rows"]) == 2 and all(s["found"] for s in searches)
    for g, search, row in zip(groups, searches, midplane["rows"]):
        decision = stored[g]
        scan = [a for a in acqs if a.group == g]
        assert [a.index for a in scan] == search["acquisitions"] and [a.point for a in scan] == list(range(len(scan)))
        start, axis = np.array(decision["tcp_pose"][0]), np.array(decision["elevation_axis_base"])
        for a in scan:  # pure translations along the estimated elevation axis (m), at the decision's orientation
            shift = a.tcp_pose[:3] - start[:3]
            assert np.linalg.norm(shift - axis * (shift @ axis)) < 2e-6
            np.testing.assert_allclose(a.tcp_pose[3:], start[3:], atol=1e-6)
        peak = scan[-1]  # the acquisition at the found offset gives the row
        assert peak.ok and row["tcp_pose"] == peak.tcp_pose.tolist() and row["range_mm"] == peak.range_mm
        assert (peak.tcp_pose[:3] - start[:3]) @ axis == pytest.approx(search["offset_mm"] * 1e-3, abs=2e-6)
        assert abs(search["offset_mm"]) < 0.5  # the estimate predicted the midplane well (CAD: 2-5 deg off)
        assert row["lateral_mm"] == pytest.approx(midplane["element_image_mm"][0] + search["lateral_mm"], abs=0.5)
    # the CAD-axis rows are no longer the run's: the observations' midplane rows are the re-searches'
    obs = run_observations(run)
    np.testing.assert_allclose(obs.tcp_pose[obs.midplane], [r["tcp_pose"] for r in midplane["rows"]])


def test_linear_only_points_count_as_visible(reference):
    """A point off the convex array's plane (lateral 5 mm) is found by the linear array alone (a linear-array
    row): its detection probability is the linear array's, and its information that of lateral and range only."""
    path, config = reference
    est = json.loads((path / "estimates.json").read_text())["estimates"][-1]
    x, c = np.array(est["image_to_tcp"]), np.array(est["element_in_base_mm"])
    cov = np.zeros((9, 9))
    cov[:6, :6] = est["covariance"]
    cov[6:, 6:] = np.eye(3) * 0.01
    estimate = Estimate(x, c, cov, np.eye(9))
    midplane = json.loads((path / "midplane.json").read_text())
    ref = pose_to_transform(np.array(midplane["corrected_tcp_pose"]))
    layout = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    transforms = group_transforms(np.eye(3)[None], ref, x, c, np.array(midplane["element_image_mm"]), layout)
    vis = predict_visibility(transforms[0], x, c, config, cov)
    assert vis.p_visible[1] < 0.1 and vis.snr2_db[1] < config.segmentation.min_snr_db  # both arrays: not both
    info, p_min, _ = candidate_information(transforms, estimate, config)
    assert p_min[0] > config.protocol.visibility_margin
    only_first = candidate_information(transforms[:, :1], estimate, config)[0]
    gained = info[0] - only_first[0]
    assert np.trace(gained) > 0 and np.linalg.matrix_rank(gained, tol=1e-9 * np.trace(gained)) <= 2


def test_the_design_criterion_is_the_fits_covariance(reference):
    """The log det the next group is chosen by, for the rows recorded so far, is that of the fit's covariance of X,
    the range scale's consider term included (it dominates X's axial translation at 30 mm depth)."""
    path, config = reference
    run = RunDirectory.open(path)
    midplane = json.loads((path / "midplane.json").read_text())
    obs = online_observations(run.acquisitions(rf=False), midplane["rows"])
    # the criterion carries the scale's consider term, not the system delay's (sim.toml's range_offset_sd_mm: a
    # constant along X's axial translation that no group reduces), so the fit it is compared with has no delay prior
    noise = config.calibration.noise.model_copy(update={"range_offset_sd_mm": 0.0})
    est = fit_estimate(obs, config.calibration.model_copy(update={"noise": noise}))
    k = 1.0 / est.chi2
    sd = config.calibration.noise.range_scale_sd
    assert sd > 0
    assert x_log_det_cov(k * est.information, k * est.scale_score, sd) == pytest.approx(
        np.linalg.slogdet(est.covariance[:6, :6])[1], abs=1e-6)
    assert x_log_det_cov(k * est.information, k * est.scale_score, 0.0) < np.linalg.slogdet(est.covariance[:6, :6])[1] - 0.1


def test_the_layout_is_chosen_by_information_per_second(reference):
    """At a chosen orientation the virtual phantom is the configured one or a scaled one, whichever gives the most
    information per second among the layouts predicted visible; a layout spread beyond the elevational beam is
    never taken, however much it would tell."""
    path, config = reference
    run = RunDirectory.open(path)
    midplane = json.loads((path / "midplane.json").read_text())
    est = fit_estimate(online_observations(run.acquisitions(rf=False), midplane["rows"]), config.calibration)
    ref_pose = np.array(midplane["corrected_tcp_pose"])
    target = np.array(midplane["element_image_mm"])
    k = 1.0 / est.chi2
    base = x_log_det_cov(k * est.information, k * est.scale_score, config.calibration.noise.range_scale_sd)
    proto = config.protocol

    def scored(cfg, spacing_scale, elevation_scale):
        lay = layout_offsets_mm(proto.model_copy(update={"spacing_mm": proto.spacing_mm * spacing_scale,
                                                         "elevation_spread_mm": proto.elevation_spread_mm * elevation_scale}))
        tr = group_transforms(np.eye(3)[None], pose_to_transform(ref_pose), est.x, est.c, target, lay)
        poses = _poses(tr, ref_pose)
        gain, p_min = layout_gains(cfg, est, tr, base)
        return dict(tcp=poses[0], transforms=tr[0], q=None, gain=gain[0], time_s=path_times(ref_pose, poses, proto)[0],
                    score=gain[0] / path_times(ref_pose, poses, proto)[0], spacing_mm=proto.spacing_mm * spacing_scale,
                    elevation_spread_mm=proto.elevation_spread_mm * elevation_scale), p_min[0]

    rig = make_rig(config, SEED)
    configured, p0 = scored(config, 1.0, 1.0)
    assert p0 > proto.visibility_margin
    wide = config.model_copy(update={"protocol": proto.model_copy(update={"layout_spacing_scales": [1.0, 1.5],
                                                                          "layout_elevation_scales": [1.0]})})
    longer, p_long = scored(wide, 1.5, 1.0)
    assert p_long > proto.visibility_margin and longer["score"] > configured["score"]  # the lever arm pays
    got = choose_layout(rig, wide, est, ref_pose, ref_pose, np.eye(3), target, base, configured)
    assert got["spacing_mm"] == pytest.approx(1.5 * proto.spacing_mm)
    assert got["score"] == pytest.approx(longer["score"])
    thick = config.model_copy(update={"protocol": proto.model_copy(update={"layout_spacing_scales": [1.0],
                                                                           "layout_elevation_scales": [1.0, 4.0]})})
    spread, p_spread = scored(thick, 1.0, 4.0)
    assert p_spread < proto.visibility_margin  # 4 mm peak to peak: outside the elevational beam
    assert choose_layout(rig, thick, est, ref_pose, ref_pose, np.eye(3), target, base, configured) is configured


def test_candidates_are_keyed_by_seed_and_group():
    config = sim_config()
    a, b = candidate_rotations(config, 0, 9), candidate_rotations(config, 0, 9)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, candidate_rotations(config, 1, 9)) and not np.allclose(a, candidate_rotations(config, 0, 10))
    angle = np.degrees(np.arccos(np.clip((np.trace(a, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angle.max() <= config.protocol.candidate_range_deg + 1e-6


def test_truth_removed_gives_the_same_decisions(reference, tmp_path):
    """Same seed, no truth record at all (rig.truth None, no truth.json): the same decisions and acquisitions."""
    path, config = reference
    run, rig = new_run(tmp_path / "blind", config, truth=False)
    assert not (run.path / "truth.json").exists() and run.truth is None
    execute(config, run, rig, progress=False)
    assert_same_decisions(run.path, path)  # bitwise
    (ia, xa), (ib, xb) = dataset(path), dataset(run.path)
    assert ia == ib and np.array_equal(xa, xb, equal_nan=True)
    assert json.loads((run.path / "estimates.json").read_text()) == json.loads((path / "estimates.json").read_text())


class _Interrupting:
    """A receiver that raises KeyboardInterrupt (what SIGTERM becomes) once ``n`` acquisitions are recorded."""

    def __init__(self, receiver, run, n):
        self.receiver, self.run, self.n = receiver, run, n

    def acquire(self):
        if len(self.run.completed()) >= self.n:
            raise KeyboardInterrupt("SIGTERM")
        return self.receiver.acquire()


@pytest.mark.parametrize("stop_at", [12, 41])  # inside the warm-up, and after it (the re-searches, the groups)
def test_resume_after_an_interruption_continues_the_same_run(reference, tmp_path, stop_at):
    path, config = reference
    run, rig = new_run(tmp_path / "killed", config)
    rig.receiver = _Interrupting(rig.receiver, run, stop_at)
    with pytest.raises(RigStopped):
        execute(config, run, rig, progress=False)
    run.unlock()
    partial = RunDirectory.open(run.path)
    assert partial.status()["status"] == "stopped" and 0 < len(partial.completed()) < len(dataset(path)[0])
    assert len(partial.decisions()) >= 1
    resumed = RunDirectory.open(run.path)
    resumed.lock()
    execute(config, resumed, make_rig(config, SEED), progress=False)
    # a resumed arm reaches each pose to the IK's tolerance (test_protocol: 1e-9), and a pose differing by 1e-11 can
    # move a segmented position by micrometres: the same groups, their poses equal to far below any physical scale
    assert_same_decisions(run.path, path, atol=1e-6)
    (ia, xa), (ib, xb) = dataset(path), dataset(run.path)
    assert ia == ib  # nothing lost, nothing repeated
    np.testing.assert_allclose(xb[:, :6], xa[:, :6], rtol=0, atol=1e-6)
    np.testing.assert_allclose(xb[:, 6:], xa[:, 6:], rtol=0, atol=0.01, equal_nan=True)
    ea, eb = (json.loads((p / "estimates.json").read_text()) for p in (path, run.path))
    assert [e["group"] for e in ea["estimates"]] == [e["group"] for e in eb["estimates"]]
    assert eb["stop_reason"] == ea["stop_reason"]
    np.testing.assert_allclose([e["image_to_tcp"] for e in eb["estimates"]],
                               [e["image_to_tcp"] for e in ea["estimates"]], atol=1e-3)


def test_a_loose_target_stops_early(tmp_path):
    config = sim_config(target_sd_deg=1.0, target_sd_mm=1.0, max_acquisitions=200)
    run, rig = new_run(tmp_path / "loose", config)
    execute(config, run, rig, progress=False)
    doc = json.loads((run.path / "estimates.json").read_text())
    assert doc["stop_reason"] == "target_sd"
    last = doc["estimates"][-1]
    assert last["sd_rotation_deg"] < 1.0 and last["sd_translation_mm"] < 1.0
    assert len(run.completed()) == last["n_acquisitions"] < 200


def _history(n, sd_rotation_deg, sd_translation_mm):
    return [{"n_acquisitions": int(k), "sd_rotation_deg": float(r), "sd_translation_mm": float(t)}
            for k, r, t in zip(n, sd_rotation_deg, sd_translation_mm)]


def test_a_plateau_above_the_target_stops_the_run_and_steady_progress_does_not():
    """The plateau rule (protocol.plateau_groups, plateau_gain): SDs that still fall as 1/sqrt(n) continue the run;
    a rotation SD held at 0.055 deg (as the default rig's seeds 1, 3, 4 showed from ~120 acquisitions to the
    616-acquisition budget) stops it with "plateau"; an SD already below target does not count."""
    config = sim_config()  # target 0.05 deg / 0.05 mm, budget 625, 10 groups, gain 0.1
    n = 100 + 5 * np.arange(10)
    falling = _history(n, 0.07 * np.sqrt(100 / n), 0.06 * np.sqrt(100 / n))
    gain = plateau_gain(falling, config)
    assert gain == pytest.approx(1 - np.sqrt(n[-1] / 625), rel=1e-6)  # SD ∝ n^-1/2 extrapolated to the budget
    assert stop_reason(None, config, int(n[-1]), falling) is None
    flat = _history(n, np.full(10, 0.055) + 1e-4 * np.sin(n), 0.045 * np.sqrt(100 / n))
    assert plateau_gain(flat, config) < 0.01  # only the rotation is above target; it does not fall
    assert stop_reason(None, config, int(n[-1]), flat) == "plateau"
    assert plateau_gain(flat[:9], config) is None  # fewer estimates than plateau_groups
    assert plateau_gain(_history(n, np.full(10, 0.04), np.full(10, 0.04)), config) is None  # both below target
    rising = _history(n, np.linspace(0.055, 0.06, 10), np.full(10, 0.04))  # an SD that grows is no progress
    assert plateau_gain(rising, config) == 0.0
    off = config.model_copy(update={"protocol": config.protocol.model_copy(update={"plateau_groups": 0})})
    assert stop_reason(None, off, int(n[-1]), flat) is None


def test_a_missed_first_acquisition_gets_a_local_search(reference, tmp_path):
    """The midplane pose moved 2 mm along the elevation axis (a wrong element estimate): group 0's first
    acquisition misses, the elevational scan of point 0 finds the element, and the event is logged."""
    path, _ = reference
    config = sim_config(max_acquisitions=15)
    midplane = json.loads((path / "midplane.json").read_text())
    pose = np.array(midplane["corrected_tcp_pose"])
    from scipy.spatial.transform import Rotation

    axis = Rotation.from_rotvec(pose[3:]).as_matrix() @ cad_image_to_tcp_mm(config)[:3, 2]
    midplane["corrected_tcp_pose"] = np.r_[pose[:3] + axis * 2.0e-3, pose[3:]].tolist()
    run, rig = new_run(tmp_path / "off", config)
    run.write_json("midplane.json", midplane)
    execute(config, run, rig, progress=False)
    doc = json.loads((run.path / "estimates.json").read_text())
    event = next(e for e in doc["events"] if e["group"] == 0)
    assert event["kind"] == "local_search" and event["offsets_mm"][:2] == [0.5, -0.5]
    assert event["found"] and abs(event["found_offset_mm"]) >= 0.5
    acqs = RunDirectory.open(run.path).acquisitions(rf=False)
    assert not acqs[0].ok and acqs[0].point == 0
    scan = [a for a in acqs if a.index in event["acquisitions"]]
    assert [a.point for a in scan] == [config.protocol.n_points + j for j in range(len(scan))] and scan[-1].ok
    rest = [a for a in acqs if a.group == 0 and 0 < a.point < config.protocol.n_points]
    assert len(rest) == config.protocol.n_points - 1  # the group continued, shifted by the found offset


def test_decisions_are_append_only(tmp_path):
    run = RunDirectory.create(tmp_path / "d", config_toml="", config_json={}, plan_json={}, backend="sim", seed=0)
    run.record_decision({"group": 0, "tcp_pose": [[0.0] * 6]})
    with pytest.raises(InputError, match="out of order"):
        run.record_decision({"group": 0, "tcp_pose": []})
    with pytest.raises(InputError, match="out of order"):
        run.record_decision({"group": 2, "tcp_pose": []})
    run.record_decision({"group": 1, "tcp_pose": []})
    assert [d["group"] for d in RunDirectory.open(run.path).decisions()] == [0, 1]
    shutil.move(run.path / "decisions" / "0000.json", tmp_path / "elsewhere.json")
    with pytest.raises(InputError, match="gaps"):
        RunDirectory.open(run.path).decisions()


UR_HOST = "127.0.0.10"  # this file's loopback address (each test file with servers has its own)


@pytest.mark.slow
def test_adaptive_protocol_through_ur_rtde_and_the_virtual_controller(tmp_path):
    """The physical-arm path runs the same closed loop: `mapcal ursim --daq-dir` driven by the ur_rtde client
    through `mapcal run` (no backend check: only the workspace box), 40-acquisition budget."""
    import signal
    import subprocess
    import sys

    from conftest import ENV, run_cli

    daq, cfg = tmp_path / "daq", tmp_path / "ur5.toml"
    cfg.write_text(f'[backend]\narm = "ur_rtde"\nhost = "{UR_HOST}"\nreceiver = "npz_dir"\nnpz_dir = "{daq}"\n'
                   'npz_latest = true\n[protocol]\nmode = "adaptive"\nmax_acquisitions = 40\n'
                   '[recording]\nenabled = false\n[sequence]\nenabled = false\n')
    server = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "ursim", "--host", UR_HOST, "--daq-dir", str(daq),
                               "--config", str(cfg)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        assert "virtual UR controller" in server.stdout.readline()
        code, _, stderr = run_cli("run", "--config", str(cfg), "--out", str(tmp_path / "run"), "--quiet", timeout=300)
        assert code == 0, stderr
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=30)
    run = RunDirectory.open(tmp_path / "run")
    doc = json.loads((run.path / "estimates.json").read_text())
    assert doc["stop_reason"] == "budget" and len(run.decisions()) >= 4
    assert any(d["kind"] == "adaptive" for d in run.decisions())
    indices = [a.index for a in run.acquisitions(rf=False)]
    assert indices == list(range(len(indices))) and len(indices) <= 40
    assert json.loads((run.path / "evaluation.json").read_text())["methods"]["ml"]["rotation_error_deg"] < 1.0
