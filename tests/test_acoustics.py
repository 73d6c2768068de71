"""One-way channel-data synthesis (envs.acoustics), probe geometry, medium and the channel-data NPZ."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import hilbert

from envs.acoustics import (
    _response,
    amplitude_model,
    gaussian_sigma_f,
    lens_gain,
    piston_directivity,
    reference_pulse,
    synthesize,
)
from mapcal.acoustics.channel_data import ChannelData
from mapcal.config import Config, MediumConfig, config_from_dict
from mapcal.errors import InputError
from mapcal.medium import speed_of_sound, water_speed_of_sound
from mapcal.probe import arrays, element_positions


def make_config(**sections) -> Config:
    return config_from_dict(sections)


NOISELESS = {"acquisition": {"snr_db": None}}


def arrival_times(rf: np.ndarray, fs: float, t0: float) -> tuple[np.ndarray, np.ndarray]:
    """Envelope-peak times (s) per channel, refined by a parabola through the log envelope (exact for a
    Gaussian envelope), and the refined envelope peaks."""
    env = np.abs(hilbert(rf.astype(float), axis=-1))
    k = np.clip(env.argmax(axis=-1), 1, rf.shape[-1] - 2)
    idx = np.arange(env.shape[0])
    ym, y0, yp = (np.log(np.maximum(env[idx, k + j], 1e-3)) for j in (-1, 0, 1))
    curv = ym - 2 * y0 + yp
    frac = np.where(curv < 0, 0.5 * (ym - yp) / np.where(curv < 0, curv, -1.0), 0.0)
    return t0 + (k + frac) / fs, np.exp(y0 - 0.25 * (ym - yp) * frac)


# ------------------------------------------------------------------------------------------ geometry, medium
def test_element_positions_follow_the_image_frame():
    lin, lin_n, cvx, cvx_n = element_positions(Config().probe)
    assert lin.shape == lin_n.shape == (128, 3) and cvx.shape == cvx_n.shape == (128, 3)
    assert np.allclose(lin[[0, -1], 0], [-19.05, 19.05]) and np.allclose(lin[:, 1:], 0)
    assert np.allclose(np.diff(lin[:, 0]), 0.3) and np.allclose(lin_n, [0, 1, 0])
    lgeo, cgeo = arrays(Config().probe)
    assert np.allclose(lgeo.elevation, [0, 0, 1])
    # convex: on a 10 mm arc in the y–z plane, facing outwards, elevation along ±x
    centre = np.array(Config().probe.convex.centre_mm)
    assert np.allclose(np.linalg.norm(cvx - centre, axis=1), 10.0)
    assert np.allclose(cvx[:, 0], centre[0]) and np.allclose((cvx - centre) / 10.0, cvx_n)
    assert np.allclose(np.abs(cgeo.elevation[:, 0]), 1.0)
    assert np.all(np.diff(cvx[:, 2]) > 0)  # increasing index towards +z
    arc = np.linalg.norm(np.diff(cvx, axis=0), axis=1)
    assert np.allclose(arc, 0.2, rtol=1e-3)


def test_speed_of_sound():
    assert water_speed_of_sound(20.0) == pytest.approx(1482.38, abs=0.05)
    assert water_speed_of_sound(21.0) - water_speed_of_sound(20.0) == pytest.approx(3.0, abs=0.15)
    assert speed_of_sound(MediumConfig(kind="tissue")) == 1540.0
    assert speed_of_sound(MediumConfig(speed_of_sound_m_s=1500.0)) == 1500.0
    with pytest.raises(InputError, match="temperature_c"):
        config_from_dict({"medium": {"temperature_c": 120}})


def test_piston_first_null_near_10_degrees():
    lam = water_speed_of_sound(20.0) * 1e3 / 10e6  # mm
    ka = 2 * np.pi * 0.5 / lam
    theta = np.deg2rad(np.linspace(0, 20, 20001))
    d = piston_directivity(np.sin(theta), ka)
    null = np.rad2deg(theta[np.argmax(d < 0)])  # first sign change
    assert null == pytest.approx(np.rad2deg(np.arcsin(3.8317 / ka)), abs=0.01)
    assert 10.0 < null < 10.8  # the half-angle from the disc's axis, not the full cone


# ------------------------------------------------------------------------------------------------ arrivals
@pytest.mark.parametrize("src", [(0.4, 30.0, 0.2), (-0.6, 45.0, -3.0)])
def test_arrivals_at_analytic_delays(src):
    # little headroom so that int16 rounding does not blur the weaker convex-array channels
    cfg = make_config(acquisition={"snr_db": None, "trigger_delay_s": 2e-6, "full_scale_headroom_db": 6.0})
    cd = synthesize(np.array([src]), cfg, np.random.default_rng(0))
    c_mm_s = cd.sos * 1e3
    for rf, el in ((cd.rf[0], cd.elements_mm), (cd.rf2[0], cd.elements2_mm)):
        t, peak = arrival_times(rf, cd.fs, cd.t0)
        use = peak > 0.2 * peak.max()
        assert use.sum() >= 8
        t_true = np.linalg.norm(el - np.array(src), axis=1) / c_mm_s
        err_samples = (t - t_true)[use] * cd.fs
        assert np.max(np.abs(err_samples)) < 0.05, err_samples


def test_peak_amplitude_matches_amplitude_model():
    cfg = make_config(**NOISELESS)
    src = np.array([[2.0, 28.0, 0.3], [-4.0, 40.0, -1.0]])
    cd = synthesize(src, cfg, np.random.default_rng(1))
    amp = amplitude_model(src, cfg)
    for rf, a in ((cd.rf, amp.linear), (cd.rf2, amp.convex)):
        for i in range(len(src)):
            _, env = arrival_times(rf[i], cd.fs, cd.t0)
            strong = a[i] > 0.3 * a[i].max()
            assert np.allclose(env[strong], a[i][strong], rtol=0.02, atol=2.0)


def test_sos_mismatch_scales_range():
    """Ranges from arrival times × an assumed speed scale by c_assumed / c_true."""
    src = np.array([[1.0, 35.0, 0.0]])
    for medium, c_true in (({"kind": "water", "temperature_c": 20.0}, 1482.38), ({"kind": "tissue"}, 1540.0)):
        cfg = make_config(medium=medium, **NOISELESS)
        cd = synthesize(src, cfg, np.random.default_rng(0))
        assert cd.sos == pytest.approx(c_true, abs=0.05)
        t, peak = arrival_times(cd.rf[0], cd.fs, cd.t0)
        use = peak > 0.2 * peak.max()
        r_true = np.linalg.norm(cd.elements_mm - src, axis=1)[use]
        for c_assumed in (1482.38, 1540.0, 1600.0):
            ratio = t[use] * c_assumed * 1e3 / r_true
            assert np.allclose(ratio, c_assumed / c_true, atol=2e-4)
    # a warmer tank is faster: arrivals earlier by the Marczak ratio
    t20 = arrival_times(synthesize(src, make_config(**NOISELESS), np.random.default_rng(0)).rf[0, 63:65], 40e6, 0.0)[0]
    cfg30 = make_config(medium={"temperature_c": 30.0}, **NOISELESS)
    t30 = arrival_times(synthesize(src, cfg30, np.random.default_rng(0)).rf[0, 63:65], 40e6, 0.0)[0]
    assert np.allclose(t20 / t30, water_speed_of_sound(30) / water_speed_of_sound(20), atol=1e-4)


# ------------------------------------------------------------------------------------------ elevation beam
def _rayleigh_elevation(y_mm, z_mm, cfg: Config, nx=7, nz=300):
    """Independent check: direct Rayleigh–Huygens sum exp(jkR)/R over the lens-focused w × h element at the
    origin, the lens as the exact path compensation sqrt(F² + ξ²) − F (no Fresnel approximation)."""
    lin = cfg.probe.linear
    k = 2 * np.pi / (speed_of_sound(cfg.medium) * 1e3 / cfg.source.f0_hz)
    w, h, f = lin.element_width_mm, lin.elevation_height_mm, lin.elevation_focus_mm
    xs = ((np.arange(nx) + 0.5) / nx - 0.5) * w
    zs = ((np.arange(nz) + 0.5) / nz - 0.5) * h
    x, zeta = np.meshgrid(xs, zs, indexing="ij")
    lens = np.sqrt(f**2 + zeta**2) - f
    r = np.sqrt(x[..., None] ** 2 + y_mm**2 + (z_mm - zeta[..., None]) ** 2)
    return np.abs((np.exp(1j * k * (r - lens[..., None])) / r).sum(axis=(0, 1)))


def _minus6db_width(z, g):
    above = np.nonzero(g >= 0.5 * g.max())[0]
    i0, i1 = above[0], above[-1]
    half = 0.5 * g.max()
    right = np.interp(half, [g[i1 + 1], g[i1]], [z[i1 + 1], z[i1]])
    return right - np.interp(half, [g[i0 - 1], g[i0]], [z[i0 - 1], z[i0]])


@pytest.mark.parametrize("depth, rtol", [(25.0, 0.01), (10.0, 0.03), (40.0, 0.01)])
def test_elevation_width_matches_rayleigh_sum(depth, rtol):
    cfg = make_config(source={"directivity": False}, medium={"attenuation_db_cm_mhz": 0.0},
                      probe={"biplane": False, "linear": {"n_elements": 3}})
    z = np.linspace(-4, 4, 641)
    model = amplitude_model(np.c_[np.zeros_like(z), np.full_like(z, depth), z], cfg).linear[:, 1]
    ref = _rayleigh_elevation(depth, z, cfg)
    w_model, w_ref = _minus6db_width(z, model), _minus6db_width(z, ref)
    assert w_model == pytest.approx(w_ref, rel=rtol)
    if depth == 25.0:  # at the focus: Fraunhofer sinc, −6 dB full width 1.207·λF/h
        lam = speed_of_sound(cfg.medium) * 1e3 / cfg.source.f0_hz
        assert w_model == pytest.approx(1.2067 * lam * 25.0 / 4.0, rel=0.01)
    else:
        assert w_model > 1.5 * 1.2067 * 0.148 * 25.0 / 4.0  # thicker away from the focus


def test_lens_gain_matches_fresnel_quadrature():
    lam, h, f = 0.1482, 4.0, 25.0
    xi = np.linspace(-h / 2, h / 2, 40001)
    k = 2 * np.pi / lam
    for d in (3.0, 10.0, 24.9999, 25.0, 31.0, 80.0, 1e4):
        for zeta in (0.0, 0.4, 1.5, 6.0):
            num = abs(np.trapezoid(np.exp(1j * k * ((zeta - xi) ** 2 / (2 * d) - xi**2 / (2 * f))), xi)) / h
            assert lens_gain(d, zeta, h, f, lam) == pytest.approx(num, abs=2e-5)


def test_amplitude_peaks_in_the_midplane():
    cfg = make_config()
    z = np.linspace(-3, 3, 121)
    amp = amplitude_model(np.c_[np.full_like(z, 1.0), np.full_like(z, 30.0), z], cfg).linear_peak
    assert z[np.argmax(amp)] == pytest.approx(0.0, abs=1e-9)
    main = np.abs(z) < 0.5
    assert np.allclose(amp, amp[::-1], rtol=1e-9)
    assert np.all(np.diff(amp[main & (z >= 0)]) < 0)


# ----------------------------------------------------------------------------------------- pulse, SNR
def test_pulse_bandwidth_and_attenuation_in_the_frequency_domain():
    cfg = Config()
    fs = 400e6
    sig_f = gaussian_sigma_f(10e6, 0.6)
    t = np.arange(-4096, 4096) / fs
    pulse = np.exp(-0.5 * (t * 2 * np.pi * sig_f) ** 2) * np.cos(2 * np.pi * 10e6 * t)
    f = np.fft.rfftfreq(t.size, 1 / fs)
    spec = np.abs(np.fft.rfft(pulse))
    band = f[spec >= 0.5 * spec.max()]
    assert (band.max() - band.min()) / 10e6 == pytest.approx(0.6, abs=0.01)
    assert len(reference_pulse(cfg)) % 2 == 1 and reference_pulse(cfg).max() == pytest.approx(1.0)
    # tissue, 50 mm: model amplitude ratio vs numerically applying exp(-alpha(f) r) to the spectrum
    src = np.array([[0.0, 50.0, 0.0]])
    for medium in ({"kind": "tissue"}, {"kind": "water", "attenuation_db_cm_mhz": 0.05}):
        lossy = make_config(medium=medium, **NOISELESS)
        lossless = make_config(medium={**medium, "attenuation_db_cm_mhz": 0.0}, **NOISELESS)
        geo = arrays(lossy.probe)[0]
        axis = np.array([[0.0, -1.0, 0.0]])
        ratio = _response(geo, src, axis, lossy).amp[0, 63] / _response(geo, src, axis, lossless).amp[0, 63]
        a0 = lossy.medium.attenuation_db_cm_mhz or 0.5
        y = 1.0 if medium["kind"] == "tissue" else 2.0
        r_mm = np.linalg.norm(src[0] - arrays(lossy.probe)[0].positions_mm[63])
        h_att = np.exp(-a0 / (20 / np.log(10)) * (r_mm / 10) * (f / 1e6) ** y)
        received = np.fft.irfft(np.fft.rfft(pulse) * h_att, n=t.size)
        assert ratio == pytest.approx(np.abs(hilbert(received)).max(), rel=2e-3)


@pytest.mark.parametrize("snr_db, fast", [(20.0, True), (40.0, True), (20.0, False)])
def test_snr_is_what_was_asked(snr_db, fast):
    ref = np.array([[0.0, 30.0, 0.0]] * 8)
    clean = synthesize(ref, make_config(**NOISELESS), np.random.default_rng(0))
    cfg = make_config(acquisition={"snr_db": snr_db, "fast_noise": fast})
    noisy = synthesize(ref, cfg, np.random.default_rng(7))
    noise = noisy.rf.astype(float) - clean.rf
    _, env = arrival_times(clean.rf[0], clean.fs, clean.t0)
    measured = 20 * np.log10(env.max() / noise.std())
    assert measured == pytest.approx(snr_db, abs=0.1)
    assert amplitude_model(ref, cfg).noise_sigma == pytest.approx(noise.std(), rel=0.01)
    n = noise.reshape(-1, noise.shape[-1])
    lag1 = np.mean(n[:, 1:] * n[:, :-1]) / n.var()
    assert abs(lag1) < 0.01  # white
    assert abs(np.mean(n**4) / n.var() ** 2 - 3.0) < 0.05  # Gaussian kurtosis
    assert noise[:, :, :].mean() == pytest.approx(0.0, abs=0.05 * noise.std())


def test_seeded_generator_reproduces():
    src = np.array([[0.0, 30.0, 0.5]])
    a = synthesize(src, Config(), np.random.default_rng(3))
    b = synthesize(src, Config(), np.random.default_rng(3))
    c = synthesize(src, Config(), np.random.default_rng(4))
    assert np.array_equal(a.rf, b.rf) and np.array_equal(a.rf2, b.rf2) and not np.array_equal(a.rf, c.rf)


def test_monoplane_has_no_second_array():
    cd = synthesize(np.array([[0.0, 30.0, 0.0]]), make_config(probe={"biplane": False}), np.random.default_rng(0))
    assert cd.rf2 is None and cd.elements2_mm is None and cd.rf.dtype == np.int16


# ------------------------------------------------------------------------------------------------- NPZ
@pytest.fixture()
def channel_data():
    src = np.array([[0.0, 30.0, 0.0], [2.0, 25.0, -0.5]])
    return synthesize(src, Config(), np.random.default_rng(0))


def test_npz_round_trip(tmp_path, channel_data):
    path = tmp_path / "cd.npz"
    channel_data.save(path)
    back = ChannelData.load(path)
    assert back.rf.dtype == np.int16 and back.rf.shape == (2, 128, 2048)
    for key in ("rf", "elements_mm", "rf2", "elements2_mm", "pulse"):
        assert np.array_equal(getattr(back, key), getattr(channel_data, key))
    for key in ("fs", "t0", "sos", "f0"):
        assert getattr(back, key) == getattr(channel_data, key)
    with np.load(path, allow_pickle=False) as raw:
        assert set(raw.files) == {"rf", "fs", "t0", "sos", "elements_mm", "rf2", "elements2_mm", "f0", "pulse"}


def _write(path, arrays, **kw):
    np.savez(path, **arrays, **kw)
    return path


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.pop("sos"), "missing key"),
        (lambda d: d.update(elements_mm=d["elements_mm"][:, :2]), "elements_mm"),
        (lambda d: d.update(rf=d["rf"][0]), "'rf' must have shape"),
        (lambda d: d.update(t0=np.zeros(5)), "'t0'"),
        (lambda d: d.update(rf=np.where(d["rf"] > 0, np.nan, d["rf"].astype(float))), "NaN"),
        (lambda d: d.update(fs=np.float64("nan")), "NaN"),
        (lambda d: d.update(rf=np.zeros_like(d["rf"])), "all zeros"),
        (lambda d: d.pop("elements2_mm"), "come together"),
        (lambda d: d.update(rf2=d["rf2"][:1]), "'rf2'"),
        (lambda d: d.update(sos=np.float64(1.54)), "m/s"),
    ],
)
def test_bad_npz_raises_input_error(tmp_path, channel_data, change, message):
    d = channel_data.to_arrays()
    change(d)
    path = _write(tmp_path / "bad.npz", d)
    with pytest.raises(InputError, match=message) as exc:
        ChannelData.load(path)
    assert "\n" not in str(exc.value)


def test_pickled_npz_is_refused(tmp_path, channel_data):
    d = channel_data.to_arrays()
    d["rf"] = np.array([d["rf"], "x"], dtype=object)
    path = tmp_path / "pickled.npz"
    np.savez(path, **d, allow_pickle=True)
    with pytest.raises(InputError, match="pickled"):
        ChannelData.load(path)
    with pytest.raises(InputError, match="missing"):
        ChannelData.load(_write(tmp_path / "empty.npz", {"other": np.zeros(3)}))


@settings(max_examples=200, deadline=None)
@given(
    d=st.floats(0.5, 500.0), zeta=st.floats(-20.0, 20.0),
    h=st.floats(0.5, 10.0), f=st.floats(5.0, 100.0), lam=st.floats(0.05, 0.5),
)
def test_lens_gain_bounded_and_symmetric(d, zeta, h, f, lam):
    g = lens_gain(d, zeta, h, f, lam)
    assert 0.0 <= g <= 1.0 + 1e-9
    assert g == pytest.approx(lens_gain(d, -zeta, h, f, lam), abs=1e-9)
