"""Observability (issue 13): every estimator predicts the SD of X and refuses, with a one-line reason, above the
configured limit; BXp's point choice and covariance; the midplane column; the held-out split; the midplane roll
reference; the robust-loss covariance.

tests/data/rehearsal_seed0_*: the default rehearsal (`mapcal rehearse --seed 0`, default configs/sim.toml) at
commit 20fba1d: its observations.csv (rewritten with the midplane column), its truth, and its ml calibration."""

import json
import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapcal.calibration.estimators import METHODS, bxp_rows, calibrate, image_poses, image_spread_mm
from mapcal.calibration.geometry import transform_error
from mapcal.calibration.observability import inverse_information, predicted_sd, require_observable
from mapcal.calibration.observations import (Observations, observations_to_csv_text, read_observations_csv,
                                             write_observations_csv)
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, random_image_to_tcp, simulate
from mapcal.config import CalibrationConfig, NoiseModel, config_from_dict
from mapcal.errors import InputError, Unobservable
from mapcal.protocol.evaluation import evaluate, holdout_split

from conftest import ROOT, run_cli, without_rig_sources
DATA = ROOT / "tests" / "data"
REHEARSAL_CSV = DATA / "rehearsal_seed0_observations.csv"
# configs/sim.toml's calibration settings as the stored table's rehearsal had them (before the rig's error sources
# and their priors were on by default)
CFG = config_from_dict(tomllib.loads(without_rig_sources((ROOT / "configs" / "sim.toml").read_text()))).calibration
# the table predates the nuisance parameters (issue 19): its checks are of X and the screen, with them fixed
CFG = CFG.model_copy(update={"nuisance": CFG.nuisance.model_copy(update={"range_offset": "fixed", "range_scale": "fixed"})})
LOOSE = CFG.model_copy(update={"max_sd_rotation_deg": 180.0, "max_sd_translation_mm": 1000.0})


@pytest.fixture(scope="module")
def rehearsal():
    truth = json.loads((DATA / "rehearsal_seed0_truth.json").read_text())
    return read_observations_csv(REHEARSAL_CSV), truth


def x_error(x, truth_x) -> np.ndarray:
    """[rotation vector (rad, TCP frame, left perturbation), translation (mm)] of x against the truth."""
    rot = Rotation.from_matrix(x[:3, :3] @ truth_x[:3, :3].T).as_rotvec()
    return np.concatenate([rot, x[:3, 3] - truth_x[:3, 3]])


# ------------------------------------------------------------------------------------- the default rehearsal
def test_bxp_refuses_on_the_default_rehearsal(rehearsal):
    obs, _ = rehearsal
    for method in ("bxp", "bxp[0]"):
        with pytest.raises(Unobservable, match="barely moves in the image across pose groups") as exc:
            calibrate(obs, CFG, method)
        assert "\n" not in str(exc.value) and "not determined" in str(exc.value)
    assert str(exc.value).startswith("bxp[0]: X's rotation (predicted SD ")


def test_bxp_best_spread_point_is_within_3_sd_of_the_truth(rehearsal):
    obs, truth = rehearsal
    spread = {k: image_spread_mm(bxp_rows(obs, k)) for k in range(5)}
    best = max(spread, key=spread.get)
    assert spread[best] > 2 * spread[0]  # the plan pivots about point 0: it barely moves
    result = calibrate(obs, LOOSE, "bxp")  # the gate opened: the estimate and its predicted SD
    assert result.method == f"bxp[{best}]" and result.covariance is not None
    sd = predicted_sd(result.covariance)
    rot_deg, t_mm = transform_error(result.image_to_tcp, np.array(truth["image_to_tcp"]))
    assert rot_deg <= 3 * sd.rotation_deg and t_mm <= 3 * sd.translation_mm, (rot_deg, t_mm, sd)
    assert sd.rotation_deg > CFG.max_sd_rotation_deg  # which is why the default gate refuses it


def test_ml_on_the_default_rehearsal_is_unchanged_and_not_refused(rehearsal):
    obs, truth = rehearsal
    before = truth["ml_before"]
    # without the gross-error screen, and without the pose-group inflation (which the stored result predates)
    plain = calibrate(obs, CFG.model_copy(update={"reject_outliers": False, "group_inflation": False}), "ml")
    sd = np.sqrt(np.diag(plain.covariance))
    assert np.all(np.abs(x_error(plain.image_to_tcp, np.array(before["image_to_tcp"]))) <= sd)
    assert np.allclose(np.degrees(sd[:3]), before["sd_rotation_deg"], rtol=0.05)
    inflated = calibrate(obs, CFG.model_copy(update={"reject_outliers": False}), "ml")
    np.testing.assert_array_equal(inflated.image_to_tcp, plain.image_to_tcp)  # the estimate is the same
    assert np.all(np.linalg.eigvalsh(inflated.covariance - plain.covariance) >= -1e-12 * np.abs(plain.covariance).max())
    result = calibrate(obs, CFG, "ml")  # the screen drops a few 0.2-0.4 mm tail rows: X moves by less than its SD
    assert len(result.excluded) <= 0.03 * len(obs)
    assert np.all(np.abs(x_error(result.image_to_tcp, plain.image_to_tcp)) <= sd)
    worst = predicted_sd(result.covariance)
    rot_deg, t_mm = transform_error(result.image_to_tcp, np.array(truth["image_to_tcp"]))
    assert rot_deg <= 3 * worst.rotation_deg and t_mm <= 3 * worst.translation_mm


@pytest.mark.slow
def test_no_estimator_returns_a_silent_large_error(rehearsal):
    """On the rehearsal every estimator either refuses or returns X within 4 of its predicted SDs of the truth."""
    obs, truth = rehearsal
    outcomes = {}
    for method in [*METHODS, *(f"bxp[{k}]" for k in range(5))]:
        try:
            result = calibrate(obs, CFG, method)
        except Unobservable as exc:
            outcomes[method] = str(exc)
            continue
        sd = predicted_sd(result.covariance)
        rot_deg, t_mm = transform_error(result.image_to_tcp, np.array(truth["image_to_tcp"]))
        assert sd.rotation_deg <= CFG.max_sd_rotation_deg and sd.translation_mm <= CFG.max_sd_translation_mm
        assert rot_deg <= 4 * sd.rotation_deg and t_mm <= 4 * sd.translation_mm, method
        outcomes[method] = "ok"
    assert outcomes["ml"] == "ok" and outcomes["bxp"] != "ok"


@pytest.mark.slow
def test_evaluation_shows_a_refusal_as_no_result(rehearsal):
    obs, truth = rehearsal
    config = config_from_dict({})
    summary = evaluate(obs, config, truth, seed=0)
    bxp = summary["methods"]["bxp"]
    assert bxp["refused"] and "barely moves" in bxp["error"] and "rotation_error_deg" not in bxp
    assert "error" not in summary["methods"]["ml"] and summary["holdout"]["methods"]["ml"]["accuracy_mm"] < 0.5

    from mapcal.outputs.report import outcome

    assert outcome(bxp) == f"no result: {bxp['error']}"


# ----------------------------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize("method, name, hint", [
    ("bxp", "bxp[2]", "virtual point 2 barely moves in the image across pose groups"),
    ("bxp[0]", "bxp[0]", "virtual point 0 barely moves in the image across pose groups"),
    ("paper", "paper", "from the joint fit of the rows it uses"),
])
@pytest.mark.slow
def test_cli_refusal_is_exit_2_and_one_line(method, name, hint):
    code, out, err = run_cli("calibrate", "--observations", str(REHEARSAL_CSV), "--method", method)
    assert code == 2 and out == ""
    assert err.startswith(f"error: {name}: X's ") and err.count("\n") == 1 and "Traceback" not in err
    assert ("is not determined" in err or "are not determined" in err) and hint in err


@pytest.mark.slow
def test_cli_gate_is_configurable(tmp_path):
    cfg = tmp_path / "loose.toml"
    cfg.write_text("[calibration]\nmax_sd_rotation_deg = 30.0\nmax_sd_translation_mm = 10.0\n")
    code, out, err = run_cli("calibrate", "--observations", str(REHEARSAL_CSV), "--method", "bxp", "--config", str(cfg))
    assert code == 0, err
    doc = json.loads(out)
    assert doc["method"] == "bxp[2]" and max(doc["sd_rotation_deg"]) > 1.0 and len(doc["covariance"]) == 6
    cfg.write_text("[calibration]\nmax_sd_rotation_deg = 0\n")
    code, _, err = run_cli("calibrate", "--observations", str(REHEARSAL_CSV), "--config", str(cfg))
    assert code == 2 and "max_sd_rotation_deg" in err and err.count("\n") == 1


# ----------------------------------------------------------------------------------------- the mechanism
def test_singular_information_is_an_unbounded_sd_and_a_refusal():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 9))
    a[:, 2] = 0.0  # no information about the third rotation component
    cov, deficient = inverse_information(a.T @ a)
    assert deficient and np.isfinite(cov).all()
    with pytest.raises(Unobservable, match=r"rotation \(predicted SD unbounded"):
        require_observable(cov[:6, :6], CFG, "test")
    full, deficient = inverse_information(rng.normal(size=(20, 9)).T @ rng.normal(size=(20, 9)) + 30 * np.eye(9))
    assert not deficient


# ---------------------------------------------------------------------------------------- the midplane column
def test_midplane_column_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    obs, _ = simulate(random_image_to_tcp(rng), grid_rotations(5.0, 2), phantom_offsets_mm(), rng,
                      noise=NoiseModel(), array="linear", midplane=(1, 0))
    image = obs.image_mm.copy()
    image[3] = [1.0, 30.0, 0.0]  # a 3-D row with elevation exactly 0 and axial = range that is NOT a midplane row
    flags = obs.midplane.copy()
    obs = Observations.build(obs.pose, obs.point, obs.tcp_pose, image, np.where(np.arange(len(obs)) == 3, 30.0, obs.range_mm), flags)
    assert obs.midplane.sum() == 1 and not obs.midplane[3]
    write_observations_csv(tmp_path / "obs.csv", obs)
    text = (tmp_path / "obs.csv").read_text()
    assert text.splitlines()[0].endswith(",range_mm,midplane") and sum(line.endswith(",1") for line in text.splitlines()) == 1
    back = read_observations_csv(tmp_path / "obs.csv")
    assert np.array_equal(back.midplane, obs.midplane) and np.array_equal(back.image_mm, obs.image_mm, equal_nan=True)
    # a legacy table (no column): elevation exactly 0 and axial = range is a midplane row
    legacy = "\n".join(",".join(line.split(",")[:-1]) for line in text.splitlines()) + "\n"
    (tmp_path / "legacy.csv").write_text(legacy)
    old = read_observations_csv(tmp_path / "legacy.csv")
    assert old.midplane_flag is None and old.midplane.sum() == 2 and old.midplane[3]
    assert observations_to_csv_text(old).splitlines()[1].split(",")[-1] in ("0", "1")  # written back with it


@pytest.mark.parametrize("cell, message", [("2", "must be 1"), ("", "must be 1"), ("yes", "must be 1")])
def test_midplane_column_bad_cells(tmp_path, cell, message):
    lines = REHEARSAL_CSV.read_text().splitlines()
    lines[5] = ",".join([*lines[5].split(",")[:-1], cell])
    (tmp_path / "bad.csv").write_text("\n".join(lines) + "\n")
    code, _, err = run_cli("calibrate", "--observations", str(tmp_path / "bad.csv"))
    assert code == 2 and message in err and "row 6" in err and err.count("\n") == 1


def test_midplane_flag_on_a_linear_row_is_refused(tmp_path):
    lines = REHEARSAL_CSV.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if ",,," in line)  # a linear-array row (axial, elevation empty)
    lines[i] = ",".join([*lines[i].split(",")[:-1], "1"])
    (tmp_path / "bad.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=f"row {i + 1}: a midplane row"):
        read_observations_csv(tmp_path / "bad.csv")


# ------------------------------------------------------------------------------- split and roll reference
def _linear_run_table(seed: int) -> tuple[Observations, dict]:
    """A linear-array run's table: 27 orientations x 5 points, and the midplane rows as one more pose group."""
    rng = np.random.default_rng(seed)
    x = random_image_to_tcp(rng)
    obs, truth = simulate(x, grid_rotations(5.0, 3), phantom_offsets_mm(), rng, noise=NoiseModel(), array="linear",
                          midplane=(13, 0))
    mid = obs.midplane
    pose = np.where(mid, 27, obs.pose)  # the midplane row in its own group, as a run has it
    return (Observations.build(pose, obs.point, obs.tcp_pose, obs.image_mm, obs.range_mm, mid),
            {"image_to_tcp": truth.image_to_tcp.tolist(), "element_in_base_mm": truth.element_in_base_mm.tolist()})


def test_holdout_split_keeps_the_midplane_group():
    obs, _ = _linear_run_table(0)
    ids = obs.group_ids()
    for seed in range(40):
        cal, ev = holdout_split(obs, 0.5, seed)
        assert 27 in cal and 27 not in ev
        assert len(ev) == 14 and np.array_equal(np.union1d(cal, ev), ids) and not np.intersect1d(cal, ev).size
    # the plain permutation of every group (the old split) drops it for about half the seeds
    dropped = [27 in np.random.default_rng([s, 7]).permutation(ids)[:14] for s in range(40)]
    assert 10 < sum(dropped) < 30


def test_linear_run_keeps_the_joint_fit_in_the_split():
    """Seeds where a plain permutation would hold the midplane group out: the calibration half still has it, and
    the joint fit calibrates from it (the gate opened: 14 linear-array groups leave X's rotation SD near 1°)."""
    config = config_from_dict({"calibration": {"max_sd_rotation_deg": 180.0, "max_sd_translation_mm": 1000.0}})
    obs, truth = _linear_run_table(1)
    ids = obs.group_ids()
    seeds = [s for s in range(20) if 27 in np.random.default_rng([s, 7]).permutation(ids)[:14]][:3]
    assert len(seeds) == 3
    for seed in seeds:
        split = evaluate(obs, config, truth, seed)["holdout"]
        assert 27 in split["calibration_poses"]
        assert "error" not in split["methods"]["ml"] and split["methods"]["ml"]["n_internal_points"] == 1


def test_roll_reference_is_the_midplane_group():
    rng = np.random.default_rng(4)
    x = random_image_to_tcp(rng)
    obs, truth = simulate(x, grid_rotations(5.0, 3), phantom_offsets_mm(), rng, noise=NoiseModel(), array="linear",
                          midplane=(9, 0))
    image = obs.image_mm.copy()
    image[1] = truth.image_mm[1] + [0.0, 0.0, 3.0]  # group 0 gets a bi-plane row (3 mm off in elevation)
    obs = Observations.build(obs.pose, obs.point, obs.tcp_pose, image, obs.range_mm, obs.midplane)
    from mapcal.calibration.estimators import _midplane_roll, registrable
    from mapcal.calibration.registration import pose_groups, register_partial

    sub = registrable(obs)
    g = pose_groups(sub)
    partial, _ = register_partial(g.take(sub.image_mm[:, 0]), g.take(sub.range_mm), g.phantom_mm,
                                  g.mask.astype(float), sigma_lateral_mm=0.5, sigma_range_mm=0.5, ids=g.ids)
    ref, _ = _midplane_roll(sub, g, partial)
    assert g.ids[ref] == 9  # not group 0, the first group with a 3-D row
    groups, poses = image_poses(obs, CalibrationConfig(noise=NoiseModel()))
    assert poses.shape == (27, 4, 4)


# -------------------------------------------------------------------------------------------- robust loss
@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_covariance_matches_the_empirical_sd_with_outliers(loss):
    """10% of rows get 10 mm errors; over 24 draws the reported SD of X (mean over draws) is within a factor
    1.6 of the empirical RMS error per component (the unweighted Jacobian and a chi-square over the outliers,
    the old covariance, reported 4-6 times the empirical SD)."""
    noise = NoiseModel(lateral_mm=0.5, axial_mm=0.5, elevation_mm=0.5, range_mm=0.5, midplane_mm=0.3)
    cfg = CalibrationConfig(noise=noise, robust_loss=loss, robust_scale=3.0)
    x = random_image_to_tcp(np.random.default_rng(5))
    errors, sds = [], []
    for seed in range(24):
        rng = np.random.default_rng(seed)
        obs, _ = simulate(x, grid_rotations(), phantom_offsets_mm(), rng, noise=noise)
        image = obs.image_mm.copy()
        bad = rng.random(len(obs)) < 0.1
        image[bad] += rng.normal(scale=10.0, size=(bad.sum(), 3))
        result = calibrate(Observations.build(obs.pose, obs.point, obs.tcp_pose, image, midplane=obs.midplane), cfg, "ml")
        errors.append(x_error(result.image_to_tcp, x))
        sds.append(np.sqrt(np.diag(result.covariance)))
    ratio = np.mean(sds, axis=0) / np.sqrt(np.mean(np.square(errors), axis=0))
    assert np.all((ratio > 1 / 1.6) & (ratio < 1.6)), ratio


def test_a_refused_default_method_stops_the_evaluation_with_its_reason(rehearsal):
    obs, truth = rehearsal
    config = config_from_dict({"calibration": {"method": "bxp"}})
    with pytest.raises(InputError, match=r"the default method 'bxp' gave no result: bxp\[2\]: X's rotation"):
        evaluate(obs, config, truth, seed=0)
