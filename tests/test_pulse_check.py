"""The pulse check (mapcal.acoustics.segmentation.pulse_check): data whose pulse is not the configured one are
flagged PULSE_MISMATCH and ``mapcal segment`` warns once; matched data across the field of view never are.

SNR of an acquisition = the synthesis' definition of the direct wave (strongest linear channel's noise-free peak
over the noise σ); each position gets the noise that gives it the SNR named in the test."""

from __future__ import annotations

import csv
import io
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from envs.acoustics import amplitude_model, received_pulse, synthesize
from mapcal.acoustics import arrivals
from mapcal.acoustics.segmentation import SegmentationConfig, pulse_check, segment
from mapcal.cli import main
from mapcal.config import config_from_dict
from mapcal.outputs.explain import explain
from mapcal.protocol.dataset import Acquisition

ROOT = Path(__file__).resolve().parents[1]
SIM = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
HEADROOM = SIM["acquisition"]["full_scale_headroom_db"]
FACING_PROBE = np.array([0.0, -1.0, 0.0])
# the simulator without artefacts: a Gaussian pulse, clean channels
CLEAN = {"impulse": "gaussian", "reverberation": False, "feedthrough_counts": 0.0, "gain_spread_db": 0.0,
         "delay_spread_s": 0.0, "dead_elements": 0, "weak_elements": 0, "dc_offset_counts": 0.0}
# field of view: depth 10-60 mm, lateral ±15 mm, elevation 0 to ±2 mm
FOV = np.array([
    [0.0, 30.0, 0.0], [5.0, 20.0, 0.3], [-10.0, 50.0, -0.5], [14.0, 12.0, 0.0], [-15.0, 10.0, 1.0],
    [8.0, 60.0, -2.0], [0.0, 40.0, 2.0], [-5.0, 15.0, -2.0], [15.0, 45.0, 1.5], [-12.0, 35.0, -1.0],
])


def config_at(snr_db: float, point, acoustics: dict, f0_hz: float = 10e6):
    """Config whose noise gives ``point`` (facing the probe) the direct-wave SNR ``snr_db``; pulse at f0_hz."""
    acq = {"full_scale_headroom_db": HEADROOM}
    base = config_from_dict({"acquisition": {"snr_db": 0.0, **acq}, "source": {"f0_hz": f0_hz}})
    am = amplitude_model(np.atleast_2d(point), base, FACING_PROBE)
    snr0 = 20 * np.log10(am.linear.max() / am.noise_sigma)
    return config_from_dict({"acquisition": {"snr_db": snr_db - snr0, **acq}, "acoustics": acoustics,
                             "source": {"f0_hz": f0_hz}})


def data_at(snr_db, point, acoustics, n=4, seed=0, pulse="matched", f0_hz=10e6):
    """Channel data of ``n`` acquisitions at ``point``; pulse 'matched' (the synthesis' own), None (removed) or an
    array (another pulse)."""
    cd = synthesize(np.repeat(np.atleast_2d(point), n, axis=0), config_at(snr_db, point, acoustics, f0_hz),
                    np.random.default_rng(seed), source_axis_in_image=FACING_PROBE)
    if not (isinstance(pulse, str) and pulse == "matched"):
        cd.pulse = pulse
    return cd


def flagged(res) -> np.ndarray:
    return (res.quality & arrivals.PULSE_MISMATCH) > 0


def suggested_f0(line: str) -> float:
    """The f0_hz value the warning tells the user to set."""
    m = re.search(r"set \[segmentation\] f0_hz = ([0-9.]+e6)", line)
    assert m, line
    return float(m.group(1))


def read_csv(path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(Path(path).read_text())))


@pytest.mark.parametrize("acoustics", [CLEAN, SIM["acoustics"]], ids=["clean", "sim.toml"])
def test_matched_pulse_is_never_flagged_across_the_field_of_view_at_20_db(acoustics):
    """Clean data: never flagged. configs/sim.toml's artefacts include floor and wall echoes at random distances:
    where one overlaps the direct wave on the checked elements the waveform there is not the pulse, and that
    acquisition may be flagged (3 of 40 here, the side-wall echo within half a microsecond of the direct wave);
    the dataset's warning never fires."""
    n_flagged, n = 0, 0
    for i, p in enumerate(FOV):
        res = segment(data_at(20.0, p, acoustics, seed=i))
        pc = res.pulse_check
        assert res.ok.all() and pc.checked.all(), p  # the check judged every acquisition
        if not acoustics.get("image_sources"):
            assert not flagged(res).any(), (p, pc.rho, pc.rho_min, pc.f_ratio)
            assert np.all(pc.rho > 0.98) and np.all(np.abs(pc.f_ratio - 1) < 0.05), p
        n_flagged, n = n_flagged + int(flagged(res).sum()), n + res.n_acq
        assert np.median(pc.rho) > 0.98 and np.all(np.abs(pc.f_ratio - 1) < 0.05), p
        assert pulse_check.dataset_warning(res) is None
    assert n_flagged <= 0.1 * n, (n_flagged, n)


@pytest.mark.parametrize("point", FOV[[0, 4, 5]].tolist())
def test_wrong_f0_is_flagged(point):
    # Gaussian data at 10 MHz without a 'pulse'; the template at 7 MHz (f0_hz 30 % low)
    res = segment(data_at(20.0, point, CLEAN, pulse=None), SegmentationConfig(f0_hz=7e6))
    pc = res.pulse_check
    assert res.ok.all() and flagged(res).all()
    assert np.all(np.abs(pc.centre_hz - 10e6) < 0.6e6)  # the data's own centre frequency, not the template's
    assert abs(pc.configured_hz - 7e6) < 0.1e6
    line = pulse_check.dataset_warning(res)
    assert "7.00 MHz" in line and abs(suggested_f0(line) - 10e6) < 0.6e6
    # the same template on data at its frequency: matched
    matched = segment(data_at(20.0, point, CLEAN, pulse=None, f0_hz=7e6), SegmentationConfig(f0_hz=7e6))
    assert matched.pulse_check.checked.all() and not flagged(matched).any()


def test_gaussian_template_on_ringing_pzt_data_is_flagged_and_biased():
    # the ringing element of configs/sim.toml recorded, its 'pulse' left out: the file's f0 makes a Gaussian
    # template, the envelope peak lags the onset and the ranges come out ~0.1 mm long
    point = np.array([3.0, 30.0, 0.5])
    res = segment(data_at(30.0, point, SIM["acoustics"], n=6, pulse=None))
    assert res.ok.all() and flagged(res).all()
    assert np.all(res.range_mm - np.hypot(30.0, 0.5) > 0.05)  # what the flag warns about
    line = pulse_check.dataset_warning(res)
    assert "add the element's recorded 'pulse'" in line
    matched = segment(data_at(30.0, point, SIM["acoustics"], n=6))
    assert not flagged(matched).any() and np.all(np.abs(matched.range_mm - np.hypot(30.0, 0.5)) < 0.01)


def test_pulse_from_another_element_is_flagged():
    # Gaussian (well-damped) element recorded; the NPZ carries the ringing PZT's pulse
    point = np.array([-4.0, 25.0, 0.0])
    other = received_pulse(config_from_dict({"acoustics": {"impulse": "pzt", "ring_time_s": 2e-7}}))
    res = segment(data_at(25.0, point, CLEAN, n=6, pulse=other))
    assert flagged(res).all()
    assert "replace the NPZ's 'pulse'" in pulse_check.dataset_warning(res)


def test_clipped_windows_are_left_out():
    # a near source at int16 full scale (no headroom): the clipped elements are skipped, not called a mismatch
    cfg = config_from_dict({"acquisition": {"snr_db": 20.0, "full_scale_headroom_db": 0.0}, "acoustics": SIM["acoustics"]})
    cd = synthesize(np.array([[0.0, 12.0, 0.0]] * 3), cfg, np.random.default_rng(1), source_axis_in_image=FACING_PROBE)
    assert cd.rf.max() == 32767
    res = segment(cd)
    assert res.ok.all() and np.all(res.quality & arrivals.CLIPPED)
    assert res.pulse_check.checked.all() and not flagged(res).any()


def test_segment_command_warns_once_and_exits_0(tmp_path, capsys):
    point = np.array([2.0, 30.0, 0.3])
    data_at(25.0, point, SIM["acoustics"], n=8, pulse=None).save(tmp_path / "nopulse.npz")
    data_at(25.0, point, SIM["acoustics"], n=8).save(tmp_path / "matched.npz")
    (tmp_path / "f0.toml").write_text("[segmentation]\nf0_hz = 13e6\n")
    assert main(["segment", str(tmp_path / "matched.npz"), "--out", str(tmp_path / "m.csv")]) == 0
    assert "warning" not in capsys.readouterr().err
    assert all("pulse_mismatch" not in r["quality"] for r in read_csv(tmp_path / "m.csv"))
    assert main(["segment", str(tmp_path / "nopulse.npz"), "--config", str(tmp_path / "f0.toml"),
                 "--out", str(tmp_path / "w.csv")]) == 0
    err = capsys.readouterr().err
    warn = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(warn) == 1 and "8/8 acquisitions" in warn[0] and "13.00 MHz" in warn[0]
    assert abs(suggested_f0(warn[0]) - 10e6) < 0.6e6
    assert all("pulse_mismatch" in r["quality"] for r in read_csv(tmp_path / "w.csv"))
    # --explain shows the check's figures for one acquisition
    assert main(["segment", str(tmp_path / "nopulse.npz"), "--config", str(tmp_path / "f0.toml"), "--explain", "2",
                 "--png", str(tmp_path / "e.png")]) == 0
    err = capsys.readouterr().err
    assert "pulse check against a Gaussian at 13.00 MHz" in err and "MISMATCH" in err and "correlation" in err
    assert (tmp_path / "e.png").stat().st_size > 1000


def test_explain_reports_a_matched_pulse(tmp_path):
    cd = data_at(25.0, np.array([0.0, 35.0, 0.0]), SIM["acoustics"], n=2)
    text = explain(cd, 1, SegmentationConfig(), tmp_path / "e.png")
    assert "pulse check against the NPZ's 'pulse': matches" in text and "centre frequency" in text


def test_run_warning_counts_the_recorded_flags():
    ok = [True] * 10 + [False] * 5
    q = [arrivals.PULSE_MISMATCH | arrivals.COMPETING] * 6 + [0] * 4 + [arrivals.PULSE_MISMATCH] * 5
    line = pulse_check.run_warning(q, ok)
    assert line is not None and "6/10 acquisitions" in line
    assert pulse_check.run_warning([arrivals.PULSE_MISMATCH] * 5 + [0] * 5, [True] * 10) is None  # half: not most
    assert pulse_check.run_warning([], []) is None
    acq = Acquisition(index=0, group=0, point=0, tcp_pose=np.zeros(6), q=np.zeros(6), image_mm=np.array([1.0, 2.0, 3.0]),
                      range_mm=3.6, amplitude=1.0, snr_db=20.0, ok=True, time_s=0.0, quality=arrivals.PULSE_MISMATCH)
    arrays = acq.to_arrays()
    assert Acquisition.from_arrays(arrays).quality == arrivals.PULSE_MISMATCH
    assert Acquisition.from_arrays({k: v for k, v in arrays.items() if k != "quality"}).quality == 0  # older runs
