"""Channel-data artefacts of a real rig (envs.artefacts, [acoustics]) and a segmenter that is not fooled by them
(mapcal.arrivals): the earliest arrival consistent with a point source's moveout, not the strongest.

SNR of an acquisition = the synthesis' definition of the DIRECT wave (strongest linear channel's noise-free
peak over the noise σ); each test position gets the noise that gives it the SNR named in the test."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import hilbert

from envs.acoustics import amplitude_model, synthesize
from envs.artefacts import channel_properties, pulse_table
from mapcal.acoustics import arrivals
from mapcal.config import config_from_dict
from mapcal.errors import InputError
from mapcal.acoustics.segmentation import localisation_crlb, segment

ROOT = Path(__file__).resolve().parents[1]
SIM = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
# the rehearsal's artefacts (image sources and shadowing on, as configs/sim.toml has them)
REALISTIC = {**SIM["acoustics"], "image_sources": True, "shadow_tilt_deg": 8.0}
HEADROOM = SIM["acquisition"]["full_scale_headroom_db"]
FACING_PROBE = np.array([0.0, -1.0, 0.0])
# field of view: depth 10-60 mm, lateral ±15 mm, elevation 0 to ±2 mm
FOV = np.array([
    [0.0, 30.0, 0.0], [5.0, 20.0, 0.3], [-10.0, 50.0, -0.5], [14.0, 12.0, 0.0], [-15.0, 10.0, 1.0],
    [8.0, 60.0, -2.0], [0.0, 40.0, 2.0], [-5.0, 15.0, -2.0], [15.0, 45.0, 1.5], [-12.0, 35.0, -1.0],
])


def _pick(*keys):
    return {k: REALISTIC[k] for k in keys}


ALONE = {
    "pzt_impulse": _pick("impulse", "ring_time_s"),
    "reverberation": _pick("reverberation", "reverberation_gain"),
    "element_echo": {"element_echo_delay_s": 4e-6, "element_echo_gain": 1.5},
    "image_sources": _pick("image_sources", "post_gain", "wall_gain"),
    "shadowing": {"image_sources": True, "post_gain": 1.0, "shadow_tilt_deg": 20.0, "shadow_gain": 0.5},
    "feedthrough": _pick("feedthrough_counts", "feedthrough_ring_s") if "feedthrough_ring_s" in REALISTIC
    else _pick("feedthrough_counts"),
    "channels": _pick("gain_spread_db", "delay_spread_s", "dead_elements", "weak_elements", "dc_offset_counts"),
    "all": REALISTIC,
}


def config_at(snr_db: float, point, acoustics: dict, biplane: bool = True):
    """Config whose noise gives ``point`` (facing the probe) the direct-wave SNR ``snr_db``."""
    acq = {"full_scale_headroom_db": HEADROOM}
    base = config_from_dict({"acquisition": {"snr_db": 0.0, **acq}, "probe": {"biplane": biplane}})
    am = amplitude_model(np.atleast_2d(point), base, FACING_PROBE)
    snr0 = 20 * np.log10(am.linear.max() / am.noise_sigma)
    return config_from_dict({"acquisition": {"snr_db": snr_db - snr0, **acq}, "probe": {"biplane": biplane},
                             "acoustics": acoustics})


def fov_errors(snr_db: float, acoustics: dict, n: int = 8, seed: int = 0):
    lat, rng_, ok = [], [], []
    for i, p in enumerate(FOV):
        cfg = config_at(snr_db, p, acoustics)
        src = np.repeat(p[None], n, axis=0)
        r = segment(synthesize(src, cfg, np.random.default_rng(seed + i), source_axis_in_image=FACING_PROBE))
        ok.append(r.ok)
        lat.append(r.lateral_mm - p[0])
        rng_.append(r.range_mm - np.hypot(p[1], p[2]))
    return np.concatenate(lat), np.concatenate(rng_), np.concatenate(ok)


# ------------------------------------------------------------------------------------------------ simulator
def test_pzt_pulse_rings_and_its_envelope_lags_the_onset():
    cfg = config_from_dict({"acoustics": {"impulse": "pzt", "ring_time_s": 1e-7}})
    tab = pulse_table(cfg)
    assert tab.post_s > 3 * tab.pre_s  # the ring: a long tail after the arrival
    assert 20e-9 < tab.envelope_lag_s() < 200e-9  # envelope peak after the onset
    gauss = pulse_table(config_from_dict({}))
    assert abs(gauss.envelope_lag_s()) < 2e-9
    # the data carry that pulse: the envelope of a noise-free channel peaks that much after the true arrival
    cfg = config_from_dict({"acquisition": {"snr_db": None}, "probe": {"biplane": False},
                            "acoustics": {"impulse": "pzt", "ring_time_s": 1e-7}})
    src = np.array([[0.0, 30.0, 0.0]])
    cd = synthesize(src, cfg, np.random.default_rng(0), source_axis_in_image=FACING_PROBE)
    ch = 64
    env = np.abs(hilbert(cd.rf[0, ch].astype(float)))
    t_true = np.linalg.norm(cd.elements_mm[ch] - src[0]) / (cd.sos * 1e3)
    lag = np.argmax(env) / cd.fs - t_true
    assert lag == pytest.approx(tab.envelope_lag_s(), abs=15e-9)
    p = cd.pulse
    assert p.size % 2 == 1 and np.argmax(np.abs(hilbert(p))) > p.size // 2  # arrival at n // 2, peak after it


def test_measured_pulse_from_a_file(tmp_path):
    pulse = np.r_[np.zeros(3), np.sin(2 * np.pi * 0.25 * np.arange(20)) * np.exp(-np.arange(20) / 6.0)]
    np.savez(tmp_path / "p.npz", pulse=pulse, arrival_index=np.array(3.0))
    cfg = config_from_dict({"acoustics": {"impulse": "file", "pulse_file": str(tmp_path / "p.npz")}})
    tab = pulse_table(cfg)
    assert tab.pre_s < 5 / 40e6 and tab.post_s > 10 / 40e6
    with pytest.raises(InputError, match="pulse_file"):
        config_from_dict({"acoustics": {"impulse": "file"}})
    np.savez(tmp_path / "bad.npz", pulse=pulse)
    with pytest.raises(InputError, match="arrival_index"):
        pulse_table(config_from_dict({"acoustics": {"impulse": "file", "pulse_file": str(tmp_path / "bad.npz")}}))


def test_feedthrough_has_no_moveout_and_channels_are_fixed():
    a = {"feedthrough_counts": 3000.0, "dead_elements": 3, "weak_elements": 2, "gain_spread_db": 1.0,
         "dc_offset_counts": 50.0}
    cfg = config_from_dict({"acquisition": {"snr_db": None}, "probe": {"biplane": False}, "acoustics": a})
    cd = synthesize(np.array([[60.0, 30.0, 0.0]]), cfg, np.random.default_rng(0), source_axis_in_image=FACING_PROBE)
    rf = cd.rf[0].astype(float)
    dc = channel_properties(128, cfg.acoustics, 0).dc
    early = rf[:, :40] - dc[:, None]
    assert np.abs(early).max() > 2500 and np.allclose(early, early[0], atol=1.5)  # the same burst on every channel
    ch = channel_properties(128, cfg.acoustics, 0)
    assert (ch.gain == 0).sum() == 3 and np.allclose(ch.gain, channel_properties(128, cfg.acoustics, 0).gain)
    assert not np.allclose(ch.gain, channel_properties(128, cfg.acoustics, 1).gain)  # per array


def test_near_sources_clip_at_int16_full_scale():
    cfg = config_from_dict({"acquisition": {"snr_db": 20.0, "full_scale_headroom_db": 0.0},
                            "probe": {"biplane": False}, "acoustics": REALISTIC})
    cd = synthesize(np.array([[0.0, 12.0, 0.0]]), cfg, np.random.default_rng(1), source_axis_in_image=FACING_PROBE)
    assert cd.rf.max() == 32767
    r = segment(cd)
    assert r.ok[0] and r.quality[0] & arrivals.CLIPPED
    assert abs(r.range_mm[0] - 12.0) < 0.05 and abs(r.lateral_mm[0]) < 0.05


# ------------------------------------------------------------------------------------------------ segmenter
@pytest.mark.parametrize("name", list(ALONE))
@pytest.mark.parametrize("snr_db, limit_mm", [(30.0, 0.050), (20.0, 0.150)])
def test_each_artefact_and_all_across_the_field_of_view(name, snr_db, limit_mm):
    lat, rng_, ok = fov_errors(snr_db, ALONE[name])
    assert ok.mean() >= 0.95, f"{name}: only {ok.mean():.0%} found"
    lat, rng_ = lat[ok], rng_[ok]
    assert np.sqrt(np.mean(lat**2)) < limit_mm and np.sqrt(np.mean(rng_**2)) < limit_mm
    assert np.max(np.abs(lat)) < 2 * limit_mm and np.max(np.abs(rng_)) < 2 * limit_mm, (name, lat, rng_)


@pytest.mark.parametrize("name", ["feedthrough", "all"])
def test_no_arrival_without_a_source(name):
    cfg = config_from_dict({"acquisition": {"snr_db": 20.0, "full_scale_headroom_db": HEADROOM},
                            "acoustics": ALONE[name]})
    away = np.array([[60.0, 30.0, 0.0], [0.0, 30.0, 15.0], [0.0, 400.0, 0.0], [-80.0, 20.0, 0.0]])
    r = segment(synthesize(np.repeat(away, 3, axis=0), cfg, np.random.default_rng(3),
                           source_axis_in_image=FACING_PROBE))
    assert not r.ok.any() and not r.is3d.any()


@pytest.mark.parametrize("delay_us", [2.0, 4.0, 7.0, 10.0])
@pytest.mark.parametrize("gain", [1.0, 1.5, 2.0])
@pytest.mark.parametrize("kind", ["same_moveout", "image_source"])
def test_a_later_stronger_arrival_never_captures_the_pick(delay_us, gain, kind):
    c_mm_us = 1.4824
    if kind == "same_moveout":
        a = {"element_echo_delay_s": delay_us * 1e-6, "element_echo_gain": gain}
    else:  # the post's image source 2·offset behind the element: its own (deeper) moveout
        a = {"image_sources": True, "post_offset_mm": 0.5 * c_mm_us * delay_us, "post_gain": gain, "wall_gain": 0.0}
    errs = []
    for i, p in enumerate(FOV[[0, 1, 2, 3, 6, 9]]):
        cfg = config_at(20.0, p, a)
        src = np.repeat(p[None], 4, axis=0)
        r = segment(synthesize(src, cfg, np.random.default_rng(40 + i), source_axis_in_image=FACING_PROBE))
        assert r.ok.all(), (p, r.ok)
        errs.append(np.abs(r.range_mm - np.hypot(p[1], p[2])))
    assert np.max(errs) < 0.1  # a capture would be >= c·2 µs = 3 mm off


def test_competing_arrival_is_reported():
    a = {"element_echo_delay_s": 5e-6, "element_echo_gain": 2.0}
    p = np.array([0.0, 30.0, 0.0])
    cfg = config_at(25.0, p, a)
    r = segment(synthesize(np.repeat(p[None], 4, 0), cfg, np.random.default_rng(5), source_axis_in_image=FACING_PROBE))
    assert r.ok.all() and np.all(r.quality & arrivals.COMPETING)
    assert np.allclose(r.competing_range_mm, 30.0 + 1.4824 * 5.0, atol=0.3)
    assert np.allclose(r.range_mm, 30.0, atol=0.02)
    assert arrivals.flag_text(arrivals.COMPETING | arrivals.CLIPPED) == "competing+clipped"


def _linear_records(cd):
    """The coarse decisions of segment(cd) for the linear array: one per pass (the second: the retry on every
    element), with the result."""
    arrivals.RECORDER = []
    try:
        r = segment(cd)
        return [x for x in arrivals.RECORDER if x["coarse_idx"].size == 32 or x["coarse_idx"].size == 128], r
    finally:
        arrivals.RECORDER = None


@pytest.mark.parametrize("spread", [0, 2])
def test_a_lone_earlier_detection_is_re_decided_only_if_the_elements_beside_it_see_it(spread):
    """An earlier burst on ONE coarse element inside the aperture (what detection noise gives in 10-20 % of
    acquisitions) is not re-decided on every element; the same burst on that element and the two beside it on each
    side (an arrival spans neighbouring elements) is. Either way the direct wave stays the pick."""
    p = np.array([2.0, 30.0, 0.0])
    cfg = config_at(30.0, p, {}, biplane=False)
    cd = synthesize(p[None], cfg, np.random.default_rng(11), source_axis_in_image=FACING_PROBE)
    (first,), ref = _linear_records(cd)
    assert first["support"][0] >= 8 and not first["ambiguous"][0]
    el = int(first["coarse_idx"][16])  # a coarse element in the middle of the arrival's aperture
    shift = int(round(12.0 / (cd.sos * 1e3) * cd.fs))  # 12 mm earlier
    rf = cd.rf.astype(np.int32)
    rows = np.arange(el - spread, el + spread + 1)
    rf[0, rows, :-shift] += (0.3 * rf[0, rows, shift:]).astype(np.int32)  # a weaker copy, 12 mm early
    burst = type(cd)(**{**cd.__dict__, "rf": np.clip(rf, -32768, 32767).astype(np.int16)})
    recs, r = _linear_records(burst)
    i16 = 16
    assert recs[0]["pool_earliest"][0][i16]  # the burst is detected on its coarse element ...
    d_direct = np.hypot(cd.elements_mm[el, 0] - p[0], p[1])
    assert recs[0]["d_earliest"][0][i16] == pytest.approx(d_direct - 12.0, abs=0.5)
    assert recs[0]["pool_earliest"][0].sum() >= 8  # ... and the direct wave on the others
    if spread == 0:
        assert len(recs) == 1 and recs[0]["unconfirmed"][0] and not recs[0]["ambiguous"][0]
    else:
        assert len(recs) == 2 and recs[1]["coarse_idx"].size == 128 and not recs[0]["unconfirmed"][0]
    assert r.ok[0] and abs(r.range_mm[0] - ref.range_mm[0]) < 0.01 and abs(r.lateral_mm[0] - ref.lateral_mm[0]) < 0.01


def test_rmse_within_1_5x_the_cramer_rao_bound_with_artefacts():
    p = np.array([3.0, 35.0, 0.4])
    cfg = config_at(20.0, p, REALISTIC, biplane=False)
    src = np.repeat(p[None], 120, axis=0)
    cd = synthesize(src, cfg, np.random.default_rng(7), source_axis_in_image=FACING_PROBE)
    r = segment(cd)
    am = amplitude_model(p[None], cfg, FACING_PROBE)
    gains = channel_properties(128, cfg.acoustics, 0).gain  # the bound of THIS probe's channels
    bound = localisation_crlb(p, cd.elements_mm, am.linear * gains, am.noise_sigma, fs=cd.fs, sos=cd.sos,
                              pulse=cd.pulse)
    assert r.ok.mean() >= 0.95
    rmse_lat = np.sqrt(np.mean((r.lateral_mm[r.ok] - p[0]) ** 2))
    rmse_rng = np.sqrt(np.mean((r.range_mm[r.ok] - np.hypot(p[1], p[2])) ** 2))
    assert rmse_lat <= 1.5 * bound.sd_lateral_mm[0], (rmse_lat, bound.sd_lateral_mm[0])
    assert rmse_rng <= 1.5 * bound.sd_range_mm[0], (rmse_rng, bound.sd_range_mm[0])


def test_segment_explain_draws_the_candidates(tmp_path, capsys):
    from mapcal.cli import main

    cfg = config_from_dict({"acquisition": {"full_scale_headroom_db": HEADROOM},
                            "acoustics": {**REALISTIC, "element_echo_delay_s": 5e-6, "element_echo_gain": 2.0}})
    cd = synthesize(np.array([[3.0, 30.0, 0.2]]), cfg, np.random.default_rng(0), source_axis_in_image=FACING_PROBE)
    cd.save(tmp_path / "a.npz")
    png = tmp_path / "x.png"
    assert main(["segment", str(tmp_path / "a.npz"), "--explain", "0", "--png", str(png)]) == 0
    err = capsys.readouterr().err
    head = png.read_bytes()
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert int.from_bytes(head[16:20], "big") >= 1400  # two panels: the envelope image and the waveforms
    assert "earliest arrival" in err and "competing: lateral" in err and "range 37.4" in err
    assert main(["segment", str(tmp_path / "a.npz"), "--explain", "5", "--png", str(tmp_path / "y.png")]) == 2
    assert "acquisitions 0..0" in capsys.readouterr().err
