"""The range offset read from the wavefront's curvature (mapcal.acoustics.wavefront, mapcal.calibration.wavefront;
docs/estimators.md "Nuisance parameters"): a system delay the pipeline does not know, which no set of image
positions tells from X's axial translation, is measured from the arrival's moveout across each array, pooled over
the acquisitions with an honest SD (the rows' scatter and the channels' delay mismatch), and fitted by the joint ML
as a measurement of its offset nuisance."""

from __future__ import annotations

import numpy as np
import pytest

from envs.acoustics import synthesize
from mapcal.acoustics.segmentation import segment
from mapcal.acoustics.wavefront import fit_offsets, wavefront_offsets
from mapcal.calibration.observations import Observations
from mapcal.calibration.wavefront import measurements
from mapcal.config import NoiseModel, config_from_dict
from mapcal.medium import speed_of_sound

DELAY_S = 0.5e-6


def _linear_geometry(n_el: int = 128, pitch: float = 0.3) -> np.ndarray:
    return (np.arange(n_el) - (n_el - 1) / 2) * pitch


def test_the_fit_recovers_an_offset_exactly_and_states_its_sensitivities():
    x_el = _linear_geometry()
    rng = np.random.default_rng(0)
    n = 40
    x, r = rng.uniform(-8, 8, n), rng.uniform(20, 60, n)
    true = np.sqrt((x[:, None] - x_el) ** 2 + r[:, None] ** 2)
    aperture = np.abs(x[:, None] - x_el) < 0.4 * r[:, None]  # the elements that see the element, ~30-60
    dist = np.where(aperture, true + 0.741, np.nan)
    zero = np.zeros_like(x_el)
    o, sd, sens, scale, gain = fit_offsets(dist, x_el, zero, np.zeros(dist.shape), x, r + 0.741)
    np.testing.assert_allclose(o, 0.741, atol=1e-7)
    # a path error common to every element is an offset one for one; elements outside the fit do not count
    np.testing.assert_allclose(sens.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(sens[~aperture] == 0)
    # d o / d s for every path scaled by (1 + s), against a finite difference (about twice the depth)
    o2 = fit_offsets(dist * (1 + 1e-6), x_el, zero, np.zeros(dist.shape), x, r + 0.741)[0]
    np.testing.assert_allclose(scale, (o2 - o) / 1e-6, rtol=1e-3)
    assert np.all((scale / r > 1.8) & (scale / r < 2.3))
    # the fit without o: an offset moves the range one for one (to within the aperture's curvature) and the
    # lateral position where the aperture is not symmetric about the element
    assert np.all(np.abs(gain[:, 1] - 1) < 0.05)
    k = np.arange(len(x_el))
    at = np.full(3, x_el[64])  # the element in front of element 64, seen by 64 -+ 15, by 49..69 and by 59..79
    seen = np.array([np.abs(k - 64) <= 15, (k >= 49) & (k <= 69), (k >= 59) & (k <= 79)])
    d3 = np.where(seen, np.sqrt((at[:, None] - x_el) ** 2 + 35.0**2), np.nan)
    g3 = fit_offsets(d3, x_el, zero, np.zeros(d3.shape), at, np.full(3, 35.0))[4]
    assert abs(g3[0, 0]) < 1e-9  # a symmetric aperture: the lateral position stays
    assert g3[1, 0] > 0.03 and abs(g3[1, 0] + g3[2, 0]) < 1e-9  # away from the side that sees it, mirrored
    # too few elements: no offset
    few = np.where(np.arange(len(x_el)) < 5, true, np.nan)
    assert np.isnan(fit_offsets(few, x_el, zero, np.zeros(few.shape), x, r)[0]).all()


def _channel_data(delay_s: float, extra: dict | None = None, n: int = 240, seed: int = 0):
    config = config_from_dict({"acquisition": {"snr_db": 20.0}, "simulation": {"system_delay_s": delay_s},
                               **(extra or {})}, "test")
    rng = np.random.default_rng(seed)
    src = np.column_stack([rng.uniform(-12, 12, n), rng.uniform(20, 55, n), rng.uniform(-0.4, 0.4, n)])
    cd = synthesize(src, config, np.random.default_rng(seed + 1))
    seg = segment(cd, config.segmentation)
    return seg, wavefront_offsets(seg, cd.elements_mm, cd.elements2_mm), config


def _table(seg, wf) -> Observations:
    """The rows as an observations table (one pose group per acquisition: only the wavefront matters here)."""
    ok = seg.ok
    n = int(ok.sum())
    obs = Observations.build(np.arange(n), np.zeros(n), np.zeros((n, 6)), seg.position_mm()[ok], seg.range_mm[ok],
                             np.zeros(n, bool))
    return obs.with_wavefront(np.stack([wf.offset_mm, wf.sd_mm, wf.scale_mm], axis=2)[ok],
                              tuple(None if s is None else s[ok] for s in wf.sensitivity))


def test_a_system_delay_moves_the_wavefront_offset_one_for_one_and_the_pool_recovers_it():
    offset = DELAY_S * speed_of_sound(config_from_dict({}, "t").medium) * 1e3  # 0.741 mm
    seg0, wf0, _ = _channel_data(0.0)
    seg1, wf1, _ = _channel_data(DELAY_S)
    both = np.isfinite(wf0.offset_mm[:, 0]) & np.isfinite(wf1.offset_mm[:, 0])
    assert both.sum() > 200
    diff = wf1.offset_mm[both, 0] - wf0.offset_mm[both, 0]  # the same noise draws: the delay's effect alone
    assert abs(diff.mean() - offset) < 3 * diff.std() / np.sqrt(both.sum())
    # what the row-level segmentation reports moves by the same amount, which the positions alone cannot tell
    assert abs(np.nanmedian(seg1.range_mm - seg0.range_mm) - offset) < 0.01
    # pooled (no channel mismatch in this simulator, none assumed): within 3 SD, and the SD a few hundredths of a mm
    found = measurements(_table(seg1, wf1), NoiseModel(channel_delay_sd_mm=0.0))
    linear = next(m for m in found if m.array == 0)
    assert abs(linear.value_mm - offset) < 3 * linear.sd_mm
    assert linear.sd_mm < 0.05 and linear.n_rows > 200


def test_the_channels_delay_mismatch_is_in_the_pooled_sd():
    """A scanner's channels differ by 1-2 ns: the same path pattern in every acquisition, which biases every row's
    offset alike and does not average away. The pool's SD must cover it."""
    seg, wf, _ = _channel_data(0.0, {"acoustics": {"delay_spread_s": 2e-9}}, n=400)
    obs = _table(seg, wf)
    ignored = next(m for m in measurements(obs, NoiseModel(channel_delay_sd_mm=0.0)) if m.array == 0)
    honest = next(m for m in measurements(obs, NoiseModel(channel_delay_sd_mm=0.003)) if m.array == 0)  # 2 ns
    assert abs(ignored.value_mm) > 3 * ignored.sd_mm  # measured: 0.16 mm against an SD of 0.027 mm
    assert abs(honest.value_mm) < 3 * honest.sd_mm
    assert honest.channel_sd_mm > 0.02 and honest.value_mm == ignored.value_mm
    # a table without sensitivities cannot bound the mismatch: no measurement while one is assumed
    bare = Observations.build(obs.pose, obs.point, obs.tcp_pose, obs.image_mm, obs.range_mm, obs.midplane
                              ).with_wavefront(obs.wavefront_mm, None)
    assert measurements(bare, NoiseModel(channel_delay_sd_mm=0.003)) == ()
    assert len(measurements(bare, NoiseModel(channel_delay_sd_mm=0.0))) == 2


@pytest.mark.parametrize("missing", [True, False])
def test_acquisitions_store_the_wavefront_and_the_table_carries_it(tmp_path, missing):
    from mapcal.protocol.dataset import Acquisition, RunDirectory

    run = RunDirectory.create(tmp_path / "run", config_toml="", config_json={}, plan_json={}, backend="test", seed=0)
    wf = np.array([[0.7, 0.3, 80.0], [np.nan, np.nan, np.nan]])
    for i in range(3):
        extra = {} if missing and i == 1 else {"wavefront_mm": wf + i, "wavefront_sensitivity": np.full(4, 0.25,
                                                                                                       np.float32)}
        run.record(Acquisition(index=i, group=i, point=0, tcp_pose=np.zeros(6), q=np.zeros(6),
                               image_mm=np.array([1.0, np.nan, np.nan]), range_mm=30.0, amplitude=1.0, snr_db=20.0,
                               ok=True, time_s=float(i), **extra))
    again = RunDirectory.open(tmp_path / "run")
    obs = again.observations()
    if missing:  # a run recorded partly before the offsets were stored: the table has none
        assert obs.wavefront_mm is None
        return
    assert again.load(2).wavefront_mm.tolist()[0] == [2.7, 2.3, 82.0]
    np.testing.assert_array_equal(obs.wavefront_mm[:, 0, 0], [0.7, 1.7, 2.7])
    assert obs.wavefront_sensitivity[0].shape == (3, 4) and obs.wavefront_sensitivity[1] is None
    assert obs.subset(np.array([True, False, True])).wavefront_mm.shape == (2, 2, 3)


def _rehearse(config, seed: int, folder) -> tuple:
    """A whole simulated rehearsal (the budget's cell: midplane searches, the grid, channel data, segmentation)
    in ``folder``; its observations table and the rig's truth."""
    import contextlib
    import io

    from mapcal.cli.rig import make_rig
    from mapcal.protocol.dataset import RunDirectory
    from mapcal.protocol.evaluation import run_observations
    from mapcal.protocol.loop import execute

    rig = make_rig(config, seed)
    run = RunDirectory.create(folder, config_toml="", config_json=config.model_dump(mode="json"), plan_json={},
                              backend="sim+sim", seed=seed, truth=rig.truth)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        execute(config, run, rig, progress=False)
    return run_observations(run), rig.truth


def test_an_unknown_half_microsecond_delay_is_recovered_and_x_stays_as_good(tmp_path):
    """Issue 19's must-hold: with an unknown system delay of 0.5 us (0.741 mm of every path) the range-offset
    nuisance recovers it within 3 of its own SDs and X's translation error stays within 1.3x of the no-delay
    run's. configs/sim.toml's rig without its other error sources (conftest.without_rig_sources: its artefacts, the
    channels' 2 ns delay spread, the water 1 C off) on the 3^3 grid of the error budget's cells, seeds 0-7, the delay unknown to the pipeline (prior SD 1 mm).
    Measured (2026-12-22, the pool's row in the data's units, the noise keyed by pose): X translation RMS 0.094 mm
    without the delay, 0.099 mm with it (1.05x); every offset within 1.9 SD. The code before (no wavefront offsets,
    no gains, the offset taken as known): 0.102 and 0.174 mm (1.72x). (Seeds 0-15: 0.98x and 1.59x.)"""
    import dataclasses

    from mapcal.calibration.estimators import calibrate
    from mapcal.calibration.geometry import transform_error
    from mapcal.config import load_config
    from mapcal.study.budget import budget_config

    from conftest import ROOT, without_rig_sources

    (tmp_path / "rig.toml").write_text(without_rig_sources((ROOT / "configs" / "sim.toml").read_text()))
    base = budget_config(load_config(tmp_path / "rig.toml"), "grid", 3)
    unknown = base.calibration.model_copy(update={"noise": base.calibration.noise.model_copy(
        update={"range_offset_sd_mm": 1.0})})
    error = {(d, how): [] for d in (0.0, DELAY_S) for how in ("unknown", "before")}
    for seed in range(8):
        for delay in (0.0, DELAY_S):
            config = base.model_copy(update={"simulation": base.simulation.model_copy(
                update={"system_delay_s": delay})})
            obs, truth = _rehearse(config, seed, tmp_path / f"{seed}-{delay:g}")
            assert obs.wavefront_mm is not None and obs.offset_gain is not None
            before = dataclasses.replace(obs, wavefront_mm=None, wavefront_sensitivity=None, offset_gain=None)
            for how, rows, cal in (("unknown", obs, unknown), ("before", before, base.calibration)):
                result = calibrate(rows, cal)
                error[delay, how].append(transform_error(result.image_to_tcp, np.asarray(truth["image_to_tcp"]))[1])
                if how == "unknown" and delay:
                    offset = next(n for n in result.nuisance if n["name"] == "range_offset_mm")
                    assert offset["estimated"] and offset["wavefront"], offset
                    assert abs(offset["value"] - truth["range_offset_mm"]) < 3 * offset["sd"], (seed, offset)

    def rms(key):
        return float(np.sqrt(np.mean(np.square(error[key]))))

    assert rms((DELAY_S, "unknown")) <= 1.3 * rms((0.0, "unknown")), error
    assert rms((DELAY_S, "before")) >= 1.4 * rms((0.0, "before")), error  # what the delay did to the code before


def test_calibrate_run_dir_uses_the_runs_wavefront_offsets(tmp_path, capsys):
    """``mapcal calibrate RUN_DIR`` reads observations.csv, which cannot hold the wavefront offsets: it takes them
    from the run's acquisitions while the table's rows are the run's, and so answers as the run's own calibration;
    a table edited since (a row removed) is calibrated from its positions alone, which with a delay unknown to 1 mm
    do not determine X (exit 2, the reason)."""
    import json

    from mapcal.calibration.estimators import calibrate
    from mapcal.calibration.observations import write_observations_csv
    from mapcal.cli import main
    from mapcal.config import load_config
    from mapcal.study.budget import budget_config

    from conftest import ROOT, without_rig_sources

    text = without_rig_sources((ROOT / "configs" / "sim.toml").read_text(encoding="utf-8"))
    text = text.replace("noise = { range_scale_sd = 0.0012 }", "noise = { range_scale_sd = 0.0012, range_offset_sd_mm = 1.0 }")
    assert "range_offset_sd_mm = 1.0" in text
    (tmp_path / "unknown.toml").write_text(text, encoding="utf-8")
    base = budget_config(load_config(tmp_path / "unknown.toml"), "grid", 3)
    config = base.model_copy(update={"simulation": base.simulation.model_copy(update={"system_delay_s": DELAY_S})})
    obs, _ = _rehearse(config, 1, tmp_path / "run")
    write_observations_csv(tmp_path / "run" / "observations.csv", obs)
    direct = next(n for n in calibrate(obs, config.calibration).nuisance if n["name"] == "range_offset_mm")
    assert main(["calibrate", str(tmp_path / "run"), "--config", str(tmp_path / "unknown.toml")]) == 0
    doc = json.loads(capsys.readouterr().out)
    offset = next(n for n in doc["nuisance"] if n["name"] == "range_offset_mm")
    assert offset["value"] == pytest.approx(direct["value"], abs=1e-9) and offset["wavefront"]
    write_observations_csv(tmp_path / "run" / "observations.csv", obs.subset(np.arange(len(obs)) > 0))
    assert main(["calibrate", str(tmp_path / "run"), "--config", str(tmp_path / "unknown.toml")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not determined" in err and err.count("\n") == 1


def test_the_noise_models_scale_does_not_change_how_much_the_wavefront_counts(tmp_path):
    """The data rows are whitened by the noise model and the covariance is scaled by their reduced chi-square, so the
    model's overall scale must not matter; the wavefront measurements have absolute SDs. The same run (0.5 us
    delay, estimated with a 1 mm prior) calibrated with the default noise model and with every SD in it x10 gives
    the same X, the same offset and the same covariance (measured: offset 0.913 +- 0.104 mm both ways, truth
    0.741 mm). Before, the wavefront row was whitened by its SD alone and so counted 1 / chi2 times too much, and
    x10 changed the offset's SD from 0.124 to 0.208 mm and X's z translation SD from 0.098 to 0.343 mm. And a prior of
    0.03 mm, better than the wavefront's ~0.1 mm, keeps the offset a consider term under either scale (before it was
    "estimated" under both: the data's chi-square made the wavefront look ~6x better than it is)."""
    from mapcal.calibration.estimators import calibrate
    from mapcal.config import load_config
    from mapcal.study.budget import budget_config

    from conftest import ROOT, without_rig_sources

    (tmp_path / "rig.toml").write_text(without_rig_sources((ROOT / "configs" / "sim.toml").read_text()))
    base = budget_config(load_config(tmp_path / "rig.toml"), "grid", 3)
    config = base.model_copy(update={"simulation": base.simulation.model_copy(update={"system_delay_s": DELAY_S})})
    obs, _ = _rehearse(config, 2, tmp_path / "run")
    noise = config.calibration.noise
    slots = ("lateral_mm", "axial_mm", "elevation_mm", "range_mm", "midplane_mm")
    results = {}
    for prior in (1.0, 0.03):
        for scale in (1.0, 10.0):
            scaled = noise.model_copy(update={"range_offset_sd_mm": prior,
                                              **{k: getattr(noise, k) * scale for k in slots}})
            results[prior, scale] = calibrate(obs, config.calibration.model_copy(update={"noise": scaled}))

    def offset(r):
        return next(n for n in r.nuisance if n["name"] == "range_offset_mm")

    a, b = results[1.0, 1.0], results[1.0, 10.0]
    assert offset(a)["estimated"] and offset(b)["estimated"]
    assert offset(a)["value"] == pytest.approx(offset(b)["value"], abs=2e-3)
    assert offset(a)["sd"] == pytest.approx(offset(b)["sd"], rel=0.02)
    np.testing.assert_allclose(a.image_to_tcp[:3, 3], b.image_to_tcp[:3, 3], atol=2e-3)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=0.05, atol=1e-4 * np.abs(a.covariance).max())
    for scale in (1.0, 10.0):
        kept = offset(results[0.03, scale])
        assert not kept["estimated"] and "no better than its prior" in kept["why"], kept
