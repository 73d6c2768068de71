"""Active-element segmentation: one-way channel data -> source position, amplitude and SNR per acquisition.

Stages (docs/segmentation.md), each vectorised over a chunk of acquisitions:

1. coarse: matched filter + envelope (decimated analytic signal) on a subset of elements, envelope peak per
   element inside the range gate, RANSAC of the linearised hyperbola d_i² − a_i² = −2 a_i l + (l² + r²);
2. fine, on every element, in a short window around the prediction (time gate): matched filter, envelope peak
   with log-parabolic (Gaussian) interpolation; RANSAC on the picks; robust fit; re-picks in a narrow gate;
3. phase: each element's carrier phase read at the fitted arrival (first the main-lobe core, then the whole
   aperture, inverted side-lobe pulses allowed); kept only if it agrees with the unambiguous envelope fit;
4. bi-plane: the second array's picks (started on the linear array's circle of solutions) and the linear array's
   are fitted jointly for the 3-D position.

The fits are batched Gauss-Newton IRLS (Huber, then rejection) of d_i = |e_i − s| = c·t_i, weighted by each
element's time-delay variance from its SNR. Frames and units: image frame (mm), x lateral along the linear
array, y axial, z = x × y elevation; times s, ``sos`` m/s; amplitudes in the input's sample units (envelope peak
of the received pulse).
"""

from __future__ import annotations

import csv
import functools
import io
import sys
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import scipy.fft as sfft

from mapcal import arrivals
from mapcal.config import SegmentationConfig, load_config
from mapcal.errors import InputError

_COARSE_BLOCK = 4  # acquisitions per coarse FFT block (keeps the transform in cache)
_FINE_BLOCK = 16  # acquisitions per fine-window FFT block
_COARSE_BAND = 0.99  # share of the template energy kept by the decimated coarse matched filter
CSV_COLUMNS = ("acq", "lateral_mm", "axial_mm", "elevation_mm", "range_mm", "amplitude", "snr_db", "ok")
EXTRA_COLUMNS = ("sd_lateral_mm", "sd_axial_mm", "sd_elevation_mm", "sd_range_mm", "n_elements", "snr2_db",
                 "quality", "competing_lateral_mm", "competing_range_mm")


# ----------------------------------------------------------------------------------------------- settings
# ------------------------------------------------------------------------------------------------ results
@dataclass
class ArrayArrivals:
    """One array's detail, per acquisition (n_acq,) or per element (n_acq, n_el): ``distance_mm`` fitted one-way
    path c·(t − t_fire) per element (NaN where unused), ``element_amplitude`` envelope peak per element (input
    units), ``noise_sd`` per-sample noise σ, ``amplitude``/``snr_db`` summary, ``ok``, ``n_used`` elements in the
    final fit, ``params``/``cov`` of the fit (linear: (l, r²) along the array axis; second array: the joint 3-D
    position (x, y, z))."""

    distance_mm: np.ndarray
    element_amplitude: np.ndarray
    noise_sd: np.ndarray
    amplitude: np.ndarray
    snr_db: np.ndarray
    ok: np.ndarray
    n_used: np.ndarray
    params: np.ndarray
    cov: np.ndarray


@dataclass
class SegmentationResult:
    """One entry per acquisition (n_acq,); mm in the image frame; NaN where unknown.

    ``range_mm`` = distance from the linear array's axis = sqrt(y² + z²). ``axial_mm``/``elevation_mm`` only
    for bi-plane fits (both arrays saw the source, ``is3d``). ``amplitude``: RMS over the linear array's
    elements of the received envelope peak (noise-debiased, input sample units); ``snr_db``: strongest linear
    channel's peak over the per-sample noise σ (the synthesis' SNR definition). ``sd_*``: 1-σ from the fit."""

    lateral_mm: np.ndarray
    axial_mm: np.ndarray
    elevation_mm: np.ndarray
    range_mm: np.ndarray
    amplitude: np.ndarray
    snr_db: np.ndarray
    ok: np.ndarray
    is3d: np.ndarray
    sd_lateral_mm: np.ndarray
    sd_axial_mm: np.ndarray
    sd_elevation_mm: np.ndarray
    sd_range_mm: np.ndarray
    n_elements: np.ndarray
    linear: ArrayArrivals
    convex: ArrayArrivals | None = None
    quality: np.ndarray | None = None  # (n_acq,) int flags, mapcal.arrivals (COMPETING, CLIPPED, NO_MOVEOUT, ...)
    competing_lateral_mm: np.ndarray | None = None  # the other arrival that fits a point source (coarse), or NaN
    competing_range_mm: np.ndarray | None = None

    @property
    def n_acq(self) -> int:
        return int(self.ok.shape[0])

    def position_mm(self) -> np.ndarray:
        """(n_acq, 3) [lateral, axial, elevation]; NaN where not known."""
        return np.stack([self.lateral_mm, self.axial_mm, self.elevation_mm], axis=1)


# ----------------------------------------------------------------------------------------------- template
@dataclass
class Template:
    """Matched-filter template h (peak envelope 1, zero mean), reference index ``ref`` (the arrival instant),
    and derived constants: ``e2`` = Σh², ``d2`` = Σh'² (per sample²), ``f_bar`` mean frequency (cycles/sample),
    a phase table (δ -> arg R(δ), |R(δ)|) of the analytic autocorrelation for |δ| < half a period."""

    h: np.ndarray
    ref: float
    e2: float
    d2: float
    d2_env: float
    f_bar: float
    tab_delta: np.ndarray
    tab_phase: np.ndarray
    tab_mag: np.ndarray

    @property
    def length(self) -> int:
        return int(self.h.size)

    @classmethod
    def build(cls, pulse: np.ndarray | None, f0_hz: float | None, fs: float, fractional_bandwidth: float = 0.6):
        if pulse is not None:
            h = np.asarray(pulse, float).ravel()
            ref = float(h.size // 2)  # channel-data contract: the pulse peaks at index n // 2
        else:
            if f0_hz is None or not 0 < f0_hz < fs / 2:
                raise InputError(f"need 'pulse' or a centre frequency 'f0' below fs/2 = {fs / 2:g} Hz; add 'f0' "
                                 "to the NPZ or set segmentation.f0_hz")
            sig_f = fractional_bandwidth * f0_hz / (2 * np.sqrt(2 * np.log(2)))
            sig_t = 1.0 / (2 * np.pi * sig_f)
            half = int(np.ceil(4.3 * sig_t * fs))
            t = np.arange(-half, half + 1) / fs
            h = np.exp(-0.5 * (t / sig_t) ** 2) * np.cos(2 * np.pi * f0_hz * t)
            ref = float(half)
        h = h - h.mean()
        n = int(sfft.next_fast_len(16 * max(h.size, 16)))
        H = sfft.rfft(h, n)
        ana = sfft.ifft(np.concatenate([H[:1], 2 * H[1:], np.zeros(n - H.size)]))
        env_max = float(np.abs(ana).max())
        if not env_max > 0:
            raise InputError("'pulse' is all zeros (or constant); give the emitted waveform sampled at fs")
        h, H = h / env_max, H / env_max
        p = np.abs(H) ** 2
        p[1:] *= 2
        f = np.arange(H.size) / n  # cycles per sample
        e2 = float(np.sum(h * h))
        f_bar = float(np.sum(p * f) / np.sum(p))
        d2 = float(np.sum(p * (2 * np.pi * f) ** 2) / n)
        d2_env = float(np.sum(p * (2 * np.pi * (f - f_bar)) ** 2) / n)
        if not 0.01 < f_bar < 0.49:
            raise InputError(f"the pulse's mean frequency is {f_bar * fs:g} Hz, not between 0.01·fs and 0.49·fs")
        period = 1.0 / f_bar
        delta = np.linspace(-0.5 * period, 0.5 * period, 241)
        z = (np.exp(2j * np.pi * np.outer(delta, f)) @ p) / n  # analytic autocorrelation R(δ)
        phase = np.unwrap(np.angle(z))
        phase -= np.interp(0.0, delta, phase)
        keep = np.ones(delta.size, bool)
        dp = np.diff(phase)
        if np.any(dp <= 0):  # keep the monotonic part around 0
            i0 = delta.size // 2
            lo = i0
            while lo > 0 and dp[lo - 1] > 0:
                lo -= 1
            hi = i0
            while hi < dp.size and dp[hi] > 0:
                hi += 1
            keep[:] = False
            keep[lo : hi + 1] = True
        return cls(h, ref, e2, d2, d2_env, f_bar, delta[keep], phase[keep], np.abs(z[keep]) / e2)

    def spectrum(self, n: int) -> np.ndarray:
        return sfft.rfft(self.h, n)

    def delay_from_phase(self, phase: np.ndarray) -> np.ndarray:
        """δ (samples) with arg R(δ) = phase (rad, wrapped to the table's range)."""
        lo, hi = self.tab_phase[0], self.tab_phase[-1]
        ph = (phase + np.pi) % (2 * np.pi) - np.pi
        return np.interp(np.clip(ph, lo, hi), self.tab_phase, self.tab_delta)

    def mag_at(self, delta: np.ndarray) -> np.ndarray:
        return np.interp(delta, self.tab_delta, self.tab_mag, left=self.tab_mag[0], right=self.tab_mag[-1])


@functools.lru_cache(maxsize=8)
def _template(pulse_bytes: bytes | None, f0_hz: float | None, fs: float, fractional_bandwidth: float) -> Template:
    """Template.build, cached (a run segments one acquisition at a time with the same pulse)."""
    pulse = None if pulse_bytes is None else np.frombuffer(pulse_bytes, dtype=float)
    return Template.build(pulse, f0_hz, fs, fractional_bandwidth)


# ----------------------------------------------------------------------------------------------- geometry
class _Line:
    """The linear array's axis: centre c, unit direction u (increasing element index) and the perpendicular
    frame n1 (towards +y), n2 = u × n1. A source is s = c + l·u + r·(cos ψ·n1 + sin ψ·n2); the array measures
    (l, r) only, through θ = (l, g = r²). ``a`` (n,) are the element coordinates along u."""

    def __init__(self, elements: np.ndarray):
        e = np.asarray(elements, float)
        self.elements = e
        self.centre = e.mean(axis=0)
        _, sv, vt = np.linalg.svd(e - self.centre, full_matrices=False)
        if sv[0] <= 0 or (sv.size > 1 and sv[1] > 1e-6 * max(1.0, sv[0])):
            raise InputError("'elements_mm' must lie on one line (the linear array's element centres, mm)")
        u = vt[0]
        if u @ (e[-1] - e[0]) < 0:
            u = -u
        y = np.array([0.0, 1.0, 0.0]) if abs(u[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
        n1 = y - (y @ u) * u
        n1 /= np.linalg.norm(n1)
        self.u, self.n1, self.n2 = u, n1, np.cross(u, n1)
        self.a = (e - self.centre) @ u
        self.n = e.shape[0]

    def predict(self, theta: np.ndarray, idx=None) -> np.ndarray:
        a = self.a if idx is None else self.a[idx]
        d2 = (a - theta[..., :1]) ** 2 + np.maximum(theta[..., 1:2], 0.0)
        return np.sqrt(np.maximum(d2, 1e-12))

    def jacobian(self, theta: np.ndarray, d: np.ndarray, idx=None) -> np.ndarray:
        a = self.a if idx is None else self.a[idx]
        return np.stack([(theta[..., :1] - a) / d, 0.5 / d], axis=-1)

    def point(self, l, r, psi) -> np.ndarray:
        l, r, psi = (np.asarray(v, float)[..., None] for v in (l, r, psi))
        return self.centre + l * self.u + r * (np.cos(psi) * self.n1 + np.sin(psi) * self.n2)

    def coords(self, pts: np.ndarray):
        """(l, r) of points (…, 3)."""
        rel = pts - self.centre
        l = rel @ self.u
        return l, np.linalg.norm(rel - l[..., None] * self.u, axis=-1)


class _Points:
    """Elements anywhere in 3-D (both arrays together); θ = s (…, 3), d_i = |e_i − s|."""

    def __init__(self, elements: np.ndarray):
        self.elements = np.asarray(elements, float)
        self.n = self.elements.shape[0]

    def predict(self, theta: np.ndarray, idx=None) -> np.ndarray:
        e = self.elements if idx is None else self.elements[idx]
        diff = theta[..., None, :] - e
        return np.sqrt(np.maximum(np.sum(diff * diff, axis=-1), 1e-12))

    def jacobian(self, theta: np.ndarray, d: np.ndarray, idx=None) -> np.ndarray:
        e = self.elements if idx is None else self.elements[idx]
        return (theta[..., None, :] - e) / d[..., None]


# ------------------------------------------------------------------------------------------------ helpers
def _solve(M: np.ndarray, b: np.ndarray, rcond: float = 1e-14) -> tuple[np.ndarray, np.ndarray]:
    """Batched solve of M x = b (…, m, m) with Jacobi scaling; (x, ok), ok False (x = 0) where M is singular."""
    dg = np.abs(np.diagonal(M, axis1=-2, axis2=-1))
    ok = np.all(np.isfinite(M), axis=(-2, -1)) & np.all(dg > 0, axis=-1)
    s = 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0))
    Mn = np.where(ok[..., None, None], M * s[..., :, None] * s[..., None, :], 0.0)
    det = np.linalg.det(Mn)
    ok &= np.isfinite(det) & (np.abs(det) > rcond)
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    bn = np.where(ok[..., None], b * s, 0.0)
    x = np.linalg.solve(np.where(ok[..., None, None], Mn, eye), bn[..., None])[..., 0] * s
    return np.where(ok[..., None], x, 0.0), ok


def _inverse(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse with Jacobi scaling; (inv, ok), NaN where singular."""
    m = M.shape[-1]
    dg = np.abs(np.diagonal(M, axis1=-2, axis2=-1))
    s = 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0))
    Mn = M * s[..., :, None] * s[..., None, :]
    finite = np.all(np.isfinite(Mn), axis=(-2, -1))
    Mn = np.where(finite[..., None, None], Mn, np.eye(m))
    det = np.linalg.det(Mn)
    ok = finite & np.all(dg > 0, axis=-1) & (np.abs(det) > 1e-14)
    inv = np.linalg.inv(np.where(ok[..., None, None], Mn, np.eye(m))) * s[..., :, None] * s[..., None, :]
    return np.where(ok[..., None, None], inv, np.nan), ok


def _gather(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """x[a, i, k[a, i, j]] for x (A, n, N) and integer k (A, n, m) (flat indexing; faster than take_along_axis)."""
    A, n, N = x.shape
    base = (np.arange(A * n, dtype=np.int64) * N).reshape(A, n, 1)
    return np.ascontiguousarray(x).reshape(-1)[base + k]


def _abs_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Median of |x| over entries with w > 0, along the last axis (1 where there are none)."""
    a = np.where(w > 0, np.abs(x), np.inf)
    n = np.sum(w > 0, axis=-1)
    srt = np.sort(a, axis=-1)
    i = np.maximum(n - 1, 0) // 2
    j = np.maximum(n, 1) // 2
    m = 0.5 * (np.take_along_axis(srt, i[..., None], -1)[..., 0] + np.take_along_axis(srt, j[..., None], -1)[..., 0])
    return np.where(n > 0, m, 1.0)


def _main_cluster(w: np.ndarray, gap: int) -> np.ndarray:
    """Mask (A, n) of the run of used elements (w > 0, in element order) around the strongest one, bridging gaps
    of at most ``gap`` unused elements. The receiving aperture is one run; an isolated far element is a noise
    pick whose lever arm on the lateral position the robust loss cannot see."""
    used = w > 0
    A, n = used.shape
    c = np.concatenate([np.zeros((A, 1), int), np.cumsum(used, axis=1)], axis=1)
    lo = np.clip(np.arange(n) - gap, 0, n)
    hi = np.clip(np.arange(n) + gap + 1, 0, n)
    bridged = (c[:, hi] - c[:, lo]) > 0  # a used element within ±gap
    start = bridged & ~np.concatenate([np.zeros((A, 1), bool), bridged[:, :-1]], axis=1)
    comp = np.cumsum(start, axis=1) * bridged
    k = np.argmax(w, axis=1)
    return used & (comp == comp[np.arange(A), k][:, None]) & (comp > 0)


def _irls(model, theta, d_meas, w_model, cfg: SegmentationConfig, fixed_scale: bool = False, g_index=None,
          iterations: int | None = None, idx=None):
    """Batched robust Gauss-Newton (Huber, then rejection beyond ``reject_sigmas`` in the last two iterations).

    θ (A, p); d_meas (A, n) mm; w_model (A, n) = 1/σ_d² (0: unused); ``idx`` (n,) the model's element indices
    of the n columns (default all). ``g_index``: a parameter kept >= 0. Only used columns are computed.
    Returns θ, cov (A, p, p) (scaled by max(1, χ²/dof)), w (A, n) final weights, ok (A,)."""
    A, p = theta.shape
    n = d_meas.shape[1]
    iterations = cfg.iterations if iterations is None else iterations
    used = w_model > 0
    m = max(int(used.sum(axis=1).max(initial=0)), 1)
    cols = np.argsort(~used, axis=1, kind="stable")[:, :m]  # used columns first
    el = cols if idx is None else np.asarray(idx)[cols]
    dm = np.take_along_axis(d_meas, cols, 1)
    wm = np.take_along_axis(w_model, cols, 1)
    um = wm > 0
    dm = np.where(um, dm, 0.0)
    sigma = 1.0 / np.sqrt(np.where(um, wm, 1.0))
    ok = np.ones(A, bool)
    n_huber = max(1, iterations - 2)
    ridge = 1e-9 * np.eye(p)
    scale = np.ones(A)
    w = wm
    for it in range(iterations + 1):
        d = model.predict(theta, el)
        r = np.where(um, dm - d, 0.0)
        u = r / sigma
        if not fixed_scale and it in (0, n_huber):
            scale = np.fmax(1.4826 * _abs_median(u, wm), 1.0)
        un = np.abs(u) / scale[:, None]
        if it < n_huber:
            rob = np.where(un <= cfg.huber_k, 1.0, cfg.huber_k / np.maximum(un, 1e-12))
        else:
            rob = (un <= cfg.reject_sigmas).astype(float)
        w = wm * rob
        if it == iterations:
            break
        J = model.jacobian(theta, d, el)
        JWt = np.swapaxes(J * w[..., None], 1, 2)
        M = JWt @ J
        M = M + ridge * np.trace(M, axis1=1, axis2=2)[:, None, None]
        step, good = _solve(M, (JWt @ r[..., None])[..., 0])
        ok &= good
        theta = theta + step
        if g_index is not None:
            theta[:, g_index] = np.maximum(theta[:, g_index], 0.0)
    J = model.jacobian(theta, d, el)
    M = np.swapaxes(J * w[..., None], 1, 2) @ J
    cov, good = _inverse(M)
    n_used = np.sum(w > 0, axis=1)
    chi2 = np.sum(w * r * r, axis=1) / np.maximum(n_used - p, 1)
    cov = cov * np.fmax(chi2, 1.0)[:, None, None]
    w_full = np.zeros((A, n))
    np.put_along_axis(w_full, cols, w, 1)
    return theta, cov, w_full, ok & good & (n_used > p)


# ------------------------------------------------------------------------------------------------ one array
class _Channels:
    """Matched filtering of one array's channel data (A, n, S): coarse detection on a subset of elements and
    gated fine delay/amplitude measurements on every element."""

    def __init__(self, n_el: int, tmpl: Template, fs: float, n_samples: int, c_mm_s: float,
                 cfg: SegmentationConfig, max_distance_mm: float, n_coarse: int):
        self.tmpl, self.fs, self.S, self.c, self.cfg = tmpl, fs, n_samples, c_mm_s, cfg
        nc = min(n_el, n_coarse)
        self.coarse_idx = np.unique(np.round(np.linspace(0, n_el - 1, nc)).astype(int))
        self.max_distance_mm = max_distance_mm
        # coarse band: the contiguous rfft bins that hold _COARSE_BAND of |H|², inverse-transformed at reduced length
        Hs = tmpl.spectrum(n_samples)
        p = np.abs(Hs) ** 2
        order = np.argsort(p)[::-1]
        cum = np.cumsum(p[order]) / p.sum()
        need = order[: int(np.searchsorted(cum, _COARSE_BAND)) + 1]
        lo, hi = int(need.min()), int(need.max()) + 1
        m = min(int(sfft.next_fast_len(max(hi - lo, 8))), Hs.size)
        lo = max(0, min(lo - (m - (hi - lo)) // 2, Hs.size - m))
        self.band = (lo, lo + m)
        self.band_fraction = float(p[lo : lo + m].sum() / p.sum())
        self.H_band = np.conj(Hs[lo : lo + m]).astype(np.complex64)
        self.dec = n_samples / m  # full-rate samples per decimated sample
        # fine window of N samples: template + gate on both sides
        L = tmpl.length
        self.N = min(int(sfft.next_fast_len(L + 2 * cfg.gate_samples + 4, real=True)), n_samples)
        Hn = tmpl.spectrum(self.N)
        wgt = np.full(Hn.size, 2.0)  # analytic signal: positive frequencies doubled
        wgt[0] = 1.0
        if self.N % 2 == 0:
            wgt[-1] = 1.0
        self.H_fine = (np.conj(Hn) * wgt).astype(np.complex64)

    def distance(self, lag, t0):
        """One-way path (mm) of a template-start lag (samples from sample 0)."""
        return self.c * (t0[:, None] + (lag + self.tmpl.ref) / self.fs)

    def detect(self, rf: np.ndarray, t0: np.ndarray):
        """Coarse envelope peaks of the subset: distances d_c (A, nc) mm, detection strength (A, nc) (peak power
        over noise where above ``detect_db``, else 0), noise power of the fine |z| (A,), coarse SNR (dB) of the
        strongest subset channel (A,)."""
        cfg, tmpl, fs, c = self.cfg, self.tmpl, self.fs, self.c
        lo, hi = self.band
        A = rf.shape[0]
        pw = np.empty((A, self.coarse_idx.size, hi - lo), np.float32)
        for i0 in range(0, A, _COARSE_BLOCK):  # matched filter in cache-sized blocks of acquisitions
            x = rf[i0 : i0 + _COARSE_BLOCK, self.coarse_idx, :].astype(np.float32)
            X = sfft.rfft(x, axis=-1)
            z = sfft.ifft(X[..., lo:hi] * self.H_band, axis=-1, overwrite_x=True)
            p = pw[i0 : i0 + _COARSE_BLOCK]
            np.square(z.real, out=p)
            p += z.imag**2
        scale = (2.0 / self.dec) ** 2  # decimated |z|² -> fine-window |z|²
        m = pw.shape[-1]
        # range gate (a slice of decimated lags): distance = c (t0 + (lag + ref)/fs)
        lag_lo = ((cfg.min_range_mm / c - t0) * fs - tmpl.ref) / self.dec
        lag_hi = ((self.max_distance_mm / c - t0) * fs - tmpl.ref) / self.dec
        k_lo = int(np.clip(np.ceil(lag_lo.min()), 1, m - 2))
        k_hi = int(np.clip(np.floor(lag_hi.max()), k_lo, m - 2))
        # arrivals: the last template length of lags wraps around to the record's start (circular correlation:
        # the feed-through would reappear there)
        k_hi = max(k_lo, min(k_hi, int(np.floor((self.S - tmpl.length) / self.dec)) - 1))
        seg = pw[..., k_lo : k_hi + 1]
        if np.ptp(t0) > 0:  # per-acquisition gates differ: mask the rest
            kk_ = np.arange(k_lo, k_hi + 1)
            g = (kk_ >= lag_lo[:, None]) & (kk_ <= lag_hi[:, None])
            seg = np.where(g[:, None, :], seg, -1.0)
        # arrivals: noise from the median power (robust to echoes and feed-through), no-moveout lags removed,
        # the earliest peak per channel beside the strongest (mapcal.arrivals)
        noise = arrivals.noise_power(pw) * scale / self.band_fraction
        floor = 2 * tmpl.e2 * (1 / 12 if rf.dtype.kind in "iu" else 1e-24 * float(pw.max(initial=1e-30)) * scale)
        noise = np.maximum(noise, floor)  # at least the quantisation noise
        thr = 10 ** (cfg.detect_db / 10) * noise / scale
        above = pw >= thr[:, None, None].astype(np.float32)
        live = np.any(pw[..., ::8] > 0, axis=-1)
        w = int(np.ceil(2 * tmpl.length / self.dec)) + 1
        flat = arrivals.no_moveout_mask(above, live, w)
        no_moveout = flat[:, k_lo : k_hi + 1].any(axis=1)
        if no_moveout.any():
            pw = np.where(flat[:, None, :], np.float32(0.0), pw)
            above &= ~flat[:, None, :]
            seg = np.where(flat[:, None, k_lo : k_hi + 1], -1.0, seg)
        k = np.argmax(seg, axis=-1) + k_lo  # (A, nc) strongest
        k_e, found_e = arrivals.earliest_peaks(pw, above, k_lo, k_hi, w)

        def refine(k):
            kk = k[..., None]
            y0, ym, yp = (np.take_along_axis(pw, kk + o, -1)[..., 0].astype(np.float64) for o in (0, -1, 1))
            lm, l0, lp = (np.log(np.maximum(v, 1e-30)) for v in (ym, y0, yp))
            den = lm - 2 * l0 + lp
            frac = np.clip(np.where(den < 0, 0.5 * (lm - lp) / np.where(den < 0, den, -1.0), 0.0), -0.5, 0.5)
            return (k + frac) * self.dec, y0 * scale

        lag, y0 = refine(k)
        lag_e, y0_e = refine(k_e)
        ratio = y0 / noise[:, None]
        pool = ratio >= 10 ** (cfg.detect_db / 10)
        ratio_e = y0_e / noise[:, None]
        pool_e = found_e & (ratio_e >= 10 ** (cfg.detect_db / 10))
        peak_amp = np.sqrt(y0.max(axis=1)) / tmpl.e2
        snr = 20 * np.log10(np.maximum(peak_amp, 1e-30) / np.sqrt(noise / (2 * tmpl.e2)))
        self.earliest = (self.distance(lag_e, t0), np.where(pool_e, ratio_e, 0.0), no_moveout)
        return self.distance(lag, t0), np.where(pool, ratio, 0.0), noise, snr

    def windows(self, rf: np.ndarray, t0: np.ndarray, d_pred: np.ndarray):
        """Analytic matched-filter output z (A, n, N) and its power |z|² on windows around the predicted arrivals
        d_pred (A, n) mm; window starts s0 (A, n), predicted lag kp in window samples, whether the window holds it."""
        tmpl, fs, c, N, S = self.tmpl, self.fs, self.c, self.N, self.S
        G = self.cfg.gate_samples
        kp_abs = (d_pred / c - t0[:, None]) * fs - tmpl.ref  # predicted template-start lag (samples)
        finite = np.isfinite(kp_abs)
        kp_abs = np.where(finite, kp_abs, -1e9)
        s0 = np.clip(np.floor(kp_abs).astype(np.int64) - G - 1, 0, S - N)
        A, n = s0.shape
        z = np.empty((A, n, N), np.complex64)
        env = np.empty((A, n, N), np.float32)
        Z = np.zeros((min(A, _FINE_BLOCK), n, N), np.complex64)
        nh = self.H_fine.size
        for i0 in range(0, A, _FINE_BLOCK):
            sl = slice(i0, i0 + _FINE_BLOCK)
            win = _gather(rf[sl], s0[sl, :, None] + np.arange(N)).astype(np.float32)
            Zb = Z[: win.shape[0]]
            np.multiply(sfft.rfft(win, axis=-1), self.H_fine, out=Zb[..., :nh])
            zb = sfft.ifft(Zb, axis=-1)
            z[sl] = zb
            e = env[sl]
            np.square(zb.real, out=e)
            e += zb.imag**2
        kp = kp_abs - s0
        inside = finite & (kp >= 1) & (kp <= N - tmpl.length - 1)
        return z, env, s0, kp, inside

    def pick_envelope(self, env, kp, inside, gate: float):
        """Per element: template-start lag (window samples) at the envelope maximum within ±gate of kp, refined by
        a parabola through log|z|² (exact for a Gaussian envelope); amplitude (input units); usable (bool)."""
        tmpl, N = self.tmpl, self.N
        hi = N - tmpl.length - 1
        g = int(np.floor(gate + 0.5))
        k0 = np.rint(kp).astype(np.int64)
        offs = np.arange(-g - 1, g + 2)
        ks = k0[..., None] + offs  # gate plus one guard lag on each side
        e = _gather(env, np.clip(ks, 0, N - 1))
        valid = (ks >= 1) & (ks <= hi) & (np.abs(ks - kp[..., None]) <= gate + 0.5)
        valid[..., 0] = valid[..., -1] = False
        j = np.argmax(np.where(valid, e, -1.0), axis=-1)[..., None]
        e0, em, ep = (np.take_along_axis(e, j + o, -1)[..., 0] for o in (0, -1, 1))
        lm, l0, lp = (np.log(np.maximum(v, 1e-30)) for v in (em, e0, ep))
        den = lm - 2 * l0 + lp
        frac = np.clip(np.where(den < 0, 0.5 * (lm - lp) / np.where(den < 0, den, -1.0), 0.0), -1.0, 1.0)
        peak = np.exp(0.5 * (l0 - 0.25 * (lm - lp) * frac))
        lag = (k0 + offs[j[..., 0]]) + frac
        amp = peak / tmpl.e2
        return lag, amp, inside & np.any(valid, axis=-1) & (amp > 0)

    def pick_phase(self, z, kp, inside, flip: bool):
        """Per element: template-start lag from the carrier phase at the lag nearest the reference kp (the fitted
        arrival), with an inverted pulse (phase + π) allowed when nearer if ``flip``; amplitude; usable."""
        tmpl, N = self.tmpl, self.N
        kn = np.rint(np.clip(kp, 0, N - tmpl.length)).astype(np.int64)
        zn = _gather(z, kn[..., None])[..., 0]
        ph = np.angle(zn)
        delta = tmpl.delay_from_phase(ph)
        if flip:  # an inverted pulse (a directivity side lobe): take it when nearer kp
            delta_n = tmpl.delay_from_phase(ph - np.pi)
            delta = np.where(np.abs(kn - delta_n - kp) < np.abs(kn - delta - kp), delta_n, delta)
        lag = kn - delta
        amp = np.abs(zn) / (tmpl.e2 * tmpl.mag_at(delta))
        return lag, amp, inside & (amp > 0)

    def weights(self, amp, noise, usable, min_snr_db: float, phase: bool):
        """1/σ_d² (mm⁻²) per element from its amplitude and the noise (CRLB of the phase or of the envelope
        delay), 0 below ``min_snr_db`` (matched-filter output SNR A·sqrt(Σh²)/σ)."""
        tmpl = self.tmpl
        sig2 = noise[:, None] / (2 * tmpl.e2)  # per-sample noise variance
        d2 = tmpl.d2 if phase else tmpl.d2_env
        var_d = sig2 / np.maximum(amp**2 * d2, 1e-300) * (self.c / self.fs) ** 2
        snr_mf = amp * np.sqrt(tmpl.e2 / sig2)
        keep = usable & (snr_mf >= 10 ** (min_snr_db / 20))
        return np.where(keep, 1.0 / np.where(keep, var_d, 1.0), 0.0)

    def summary(self, amp, usable, noise):
        """Array amplitude (RMS over elements, noise-debiased), strongest channel's SNR (dB), noise σ."""
        sig = np.sqrt(noise / (2 * self.tmpl.e2))
        n = np.sum(usable, axis=1)
        a2 = np.where(usable, amp**2 - 2 * sig[:, None] ** 2 / self.tmpl.e2, 0.0)
        amplitude = np.where(n > 0, np.sqrt(np.maximum(a2.sum(1) / np.maximum(n, 1), 0.0)), np.nan)
        peak = np.where(usable, amp, 0.0).max(axis=1)
        snr = np.where(n > 0, 20 * np.log10(np.maximum(peak, 1e-30) / sig), np.nan)
        return amplitude, snr, sig


# ------------------------------------------------------------------------------------------------ the fits
def _ransac_line(line: _Line, idx, d_c, strength, cfg, rng, tol_mm, min_score: int = 3, earliest: bool = False):
    """Linear array: RANSAC over element pairs of the linearised model d² − a² = −2 a l + (l² + r²), then
    least squares + Gauss-Newton on the consensus set. Returns θ = (l, r²) (A, 2) and ok (A,)."""
    A, nc = d_c.shape
    K = cfg.ransac_hypotheses
    a = line.a[idx]
    pool = strength > 0
    npool = pool.sum(axis=1)
    order = np.argsort(~pool, axis=1, kind="stable")  # pool members first
    m = np.maximum(npool, 2)[:, None]
    i = np.minimum((rng.random((A, K)) * m).astype(int), m - 1)
    j = np.minimum((rng.random((A, K)) * (m - 1)).astype(int), m - 2)
    j = j + (j >= i)
    ei = np.take_along_axis(order, i, 1)
    ej = np.take_along_axis(order, j, 1)
    ai, aj = a[ei], a[ej]
    di, dj = np.take_along_axis(d_c, ei, 1), np.take_along_axis(d_c, ej, 1)
    bi, bj = di**2 - ai**2, dj**2 - aj**2
    da = ai - aj
    sep = np.abs(da) > 1e-9
    l = np.where(sep, -(bi - bj) / (2 * np.where(sep, da, 1.0)), 0.0)
    g = bi + 2 * ai * l - l**2
    valid = sep & (npool[:, None] >= max(min_score, 2)) & (g >= cfg.min_range_mm**2)
    theta = np.stack([l, np.maximum(g, 0.0)], axis=-1)  # (A, K, 2)
    pred = np.sqrt((a - theta[..., :1]) ** 2 + theta[..., 1:2])  # (A, K, nc)
    inl = (np.abs(pred - d_c[:, None, :]) < tol_mm) & pool[:, None, :]
    tie = np.log1p(np.sum(inl * strength[:, None, :], axis=-1)) / np.log1p(np.sum(strength, axis=-1) + 1)[:, None]
    score = np.where(valid, inl.sum(-1) + 0.5 * tie, -1)  # most inliers; ties: the stronger set
    best = np.argmax(score, axis=1)
    if earliest:  # arrivals: the earliest hypothesis with enough support, not the best-supported one
        best = arrivals.earliest_hypothesis(inl.sum(-1), valid, pred, pool, best, inl)
    rows = np.arange(A)
    W = inl[rows, best].astype(float)
    theta0 = theta[rows, best]
    theta1, _, w1, ok1 = _irls(line, theta0, d_c, W, cfg, True, 1, iterations=4, idx=idx)
    ok1 &= np.all(np.isfinite(theta1), axis=1)
    ok = score[rows, best] >= min_score
    return np.where(ok1[:, None], theta1, theta0), ok, W > 0


def _ransac_circle(line: _Line, theta_line, elements, d_c, strength, tol_mm, n_cand: int = 8):
    """Second array given the linear array's (l, r): the source is on the circle s(ψ) about the linear axis.
    The sphere |s − e| = d of each of the ``n_cand`` strongest detections (strength (A, n) > 0) cuts the circle
    in ≤ 2 points (candidate ψ); the candidate with the largest consensus, refined by Gauss-Newton in ψ on its
    inliers, gives the 3-D start (A, 3), ok (A,) and the consensus set (A, n)."""
    A, n = d_c.shape
    pool = strength > 0
    l = theta_line[:, 0]
    r = np.sqrt(np.maximum(theta_line[:, 1], 1e-12))
    kc = min(n_cand, n)
    top = np.argpartition(-strength, kc - 1, axis=1)[:, :kc] if kc < n else np.broadcast_to(np.arange(n), (A, n))
    rel = elements - line.centre
    el, e1, e2 = rel @ line.u, rel @ line.n1, rel @ line.n2
    rho, alpha = np.hypot(e1, e2), np.arctan2(e2, e1)
    dt = np.take_along_axis(d_c, top, 1)
    K = ((l[:, None] - el[top]) ** 2 + r[:, None] ** 2 + rho[top] ** 2 - dt**2) / (
        2 * r[:, None] * np.maximum(rho[top], 1e-9))
    reach = np.take_along_axis(pool, top, 1) & (np.abs(K) <= 1.0 + tol_mm / np.maximum(r[:, None], 1e-9))
    acs = np.arccos(np.clip(K, -1.0, 1.0))
    psi = np.concatenate([alpha[top] + acs, alpha[top] - acs], axis=1)  # (A, 2 kc)
    cand_ok = np.concatenate([reach, reach], axis=1)
    pts = line.point(l[:, None], r[:, None], psi)  # (A, C, 3)
    d2 = np.sum(pts**2, -1)[..., None] + np.sum(elements**2, -1) - 2 * pts @ elements.T
    dd = np.sqrt(np.maximum(d2, 0.0))
    inl = (np.abs(dd - d_c[:, None, :]) < tol_mm) & pool[:, None, :]
    score = np.where(cand_ok, inl.sum(-1), -1)
    best = np.argmax(score, axis=1)
    rows = np.arange(A)
    ps = psi[rows, best]
    W = inl[rows, best]
    for _ in range(4):  # Gauss-Newton in ψ on the consensus set
        p3 = line.point(l, r, ps)
        diff = p3[:, None, :] - elements[None]
        d = np.sqrt(np.sum(diff**2, -1))
        ds = r[:, None] * (-np.sin(ps)[:, None] * line.n1 + np.cos(ps)[:, None] * line.n2)
        jac = (diff @ ds[..., None])[..., 0] / np.maximum(d, 1e-9)
        res = np.where(W, d_c - d, 0.0)
        num = np.sum(W * jac * res, axis=1)
        den = np.sum(W * jac * jac, axis=1)
        ps = ps + np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    ok = score[rows, best] >= 3
    return line.point(l, r, ps), ok, W


def _consistent(theta, theta_ref, cov_ref, n_sigmas: float) -> np.ndarray:
    """(A,) whether θ lies within n_sigmas (Mahalanobis) of θ_ref under cov_ref."""
    diff = theta - theta_ref
    inv, good = _inverse(cov_ref)
    m2 = np.einsum("ai,aij,aj->a", diff, np.where(good[:, None, None], inv, 0.0), diff)
    return good & np.isfinite(m2) & (m2 <= n_sigmas**2)


def _span(w: np.ndarray, margin: int) -> np.ndarray:
    """(A, n) mask of the element index range of w > 0, widened by ``margin`` on both sides."""
    A, n = w.shape
    has = w > 0
    first = np.where(has.any(1), np.argmax(has, axis=1), n)
    last = np.where(has.any(1), n - 1 - np.argmax(has[:, ::-1], axis=1), -1)
    idx = np.arange(n)
    return (idx >= (first - margin)[:, None]) & (idx <= (last + margin)[:, None])


class _ArrayFit:
    """The fine stages of one array, shared by the linear array (model = the line, θ = (l, r²)) and the second
    array (model = both arrays' elements, θ = s; the linear array's measurements ride along in ``d_other``)."""

    def __init__(self, ch: _Channels, model, predict, ransac, cfg, rf, t0, noise, d_other=None, w_other=None):
        self.ch, self.model, self.predict, self.ransac, self.cfg = ch, model, predict, ransac, cfg
        self.rf, self.t0, self.noise = rf, t0, noise
        self.d_other, self.w_other = d_other, w_other
        self.g_index = 1 if isinstance(model, _Line) else None

    def _kp(self, theta, s0):
        ch = self.ch
        return (self.predict(theta) / ch.c - self.t0[:, None]) * ch.fs - ch.tmpl.ref - s0

    def _fit(self, theta, d, w, iterations=None):
        if self.d_other is not None:
            d, w = np.concatenate([self.d_other, d], axis=1), np.concatenate([self.w_other, w], axis=1)
        theta, cov, wf, ok = _irls(self.model, theta, d, w, self.cfg, g_index=self.g_index, iterations=iterations)
        return theta, cov, wf[:, -d.shape[1] + (0 if self.d_other is None else self.d_other.shape[1]) :], ok

    def run(self, theta0, ok0):
        ch, cfg, t0, noise = self.ch, self.cfg, self.t0, self.noise
        n = self.rf.shape[1]
        # 1. wide gate around the coarse prediction: envelope maxima, RANSAC on all picks, robust fit
        z, env, s0, kp, inside = ch.windows(self.rf, t0, self.predict(theta0))
        lag, amp, usable = ch.pick_envelope(env, kp, inside, cfg.gate_samples)
        w = ch.weights(amp, noise, usable, cfg.element_snr_db, False) * ok0[:, None]
        d = ch.distance(s0 + lag, t0)
        theta_r, ok_r, inl = self.ransac(d, w)
        w = w * _main_cluster(w * inl, cfg.aperture_gap)
        theta1, _, w1, ok1 = self._fit(theta_r, d, w)
        ok1 &= ok_r & ok0
        # 2. windows re-centred where the fit moved the arrivals by more than half the gate
        kp1 = self._kp(theta1, s0)
        moved = ok1 & np.any((np.abs(kp1 - kp) > cfg.gate_samples / 2) & _span(w1, 2 * cfg.aperture_gap), axis=1)
        if np.any(moved):
            z2, env2, s02, _, ins2 = ch.windows(self.rf[moved], t0[moved], self.predict(theta1[moved]))
            z[moved], env[moved], s0[moved], inside[moved] = z2, env2, s02, ins2
            kp1 = self._kp(theta1, s0)
        # 3. narrow gate around the fit: envelope picks of weaker elements too, robust refit (twice: the
        #    aperture grows as the fit improves)
        theta2, w2, ok2 = theta1, w1, ok1
        for _ in range(2):
            kp1 = self._kp(theta2, s0)
            in1 = inside & (kp1 >= 1) & (kp1 <= ch.N - ch.tmpl.length - 1)
            lag, amp, usable = ch.pick_envelope(env, kp1, in1, cfg.narrow_gate_samples)
            w = ch.weights(amp, noise, usable, cfg.narrow_snr_db, False) * ok1[:, None]
            w = w * _main_cluster(w * _span(w2, cfg.aperture_grow), cfg.aperture_gap)
            d_env = ch.distance(s0 + lag, t0)
            theta2, cov2, w2, ok2 = self._fit(theta2, d_env, w, iterations=min(cfg.iterations, 3))
            ok2 &= ok1
        # 4. phase passes: every element read at the fitted arrival (carrier phase), refit. The first pass reads
        #    only the main-lobe core (amplitude within core_db of the strongest, around it: upright pulses); the
        #    later ones the whole aperture, inverted side-lobe pulses allowed (polarity_flip).
        theta, cov, wf, ok3, d = theta2, cov2, w2, ok2, d_env
        amp_p, us_p = amp, usable
        if cfg.subsample == "phase":
            span = _span(w2, cfg.aperture_grow)
            a_env = np.where(w2 > 0, amp, 0.0)
            core = (a_env >= a_env.max(axis=1, keepdims=True) * 10 ** (-cfg.core_db / 20)) & (w2 > 0)
            core &= _main_cluster(np.where(core, a_env, 0.0), cfg.aperture_gap)  # arrivals: bridge dead/weak elements
            # the phase lattice is unambiguous only if the envelope fit predicts each core arrival to a fraction
            # of a period (phase_pin_periods)
            J = self.model.jacobian(theta2, np.maximum(self.model.predict(theta2), 1e-9))
            J = J[:, -n:] if self.d_other is not None else J
            sd_k = np.sqrt(np.maximum(np.einsum("anp,apq,anq->an", J, np.nan_to_num(cov2), J), 0)) * ch.fs / ch.c
            pin = np.all(np.where(core, sd_k, 0.0) <= cfg.phase_pin_periods / ch.tmpl.f_bar, axis=1)
            for i in range(cfg.phase_passes):
                kp3 = self._kp(theta, s0)
                in3 = inside & (kp3 >= 1) & (kp3 <= ch.N - ch.tmpl.length - 1)
                first = i == 0 and cfg.phase_passes > 1
                lag_p, amp_p, us_p = ch.pick_phase(z, kp3, in3, cfg.polarity_flip and not first)
                w3 = ch.weights(amp_p, noise, us_p, cfg.phase_snr_db, True) * (core if first else span)
                w3 = w3 * _main_cluster(w3, cfg.aperture_gap) * ok2[:, None]
                d = ch.distance(s0 + lag_p, t0)
                theta, cov, wf, ok3 = self._fit(theta, d, w3, iterations=min(cfg.iterations, 3))
            # a phase fit that disagrees with the (unambiguous) envelope fit has slipped cycles: keep the latter
            env = ~_consistent(theta, theta2, cov2, cfg.consistency_sigmas) | ~ok3 | ~pin
            theta = np.where(env[:, None], theta2, theta)
            cov = np.where(env[:, None, None], cov2, cov)
            wf = np.where(env[:, None], w2, wf)
            d = np.where(env[:, None], d_env, d)
            ok3 = np.where(env, ok2, ok3)
        return dict(theta=theta, cov=cov, w=wf, d=d, ok=ok3 & ok2, amp=amp_p, usable=us_p)


def _linear_part(lin: _Channels, line: _Line, rf, t0, rng, cfg) -> dict:
    """The linear array's stages for a chunk of acquisitions; a dict of per-acquisition arrays."""
    tol = cfg.consensus_samples * lin.c / lin.fs
    tol_fine = cfg.fine_consensus_samples * lin.c / lin.fs
    d_c, strength, noise, snr_c = lin.detect(rf, t0)
    # arrivals: hypotheses from each channel's strongest and earliest peak; the earliest consistent one is taken
    theta_s, ok_s, inl_s = _ransac_line(line, lin.coarse_idx, d_c, strength, cfg, rng, tol, 2)
    d_e, strength_e, no_moveout = lin.earliest
    theta_e, ok_e, inl_e = _ransac_line(line, lin.coarse_idx, d_e, strength_e, cfg, rng, tol, 2, earliest=True)
    choice = arrivals.choose(line, theta_e, ok_e, inl_e, theta_s, ok_s, inl_s, lin.coarse_idx, tol, d_e,
                             strength_e > 0)
    theta_c, ok_c = choice.theta, choice.ok
    all_el = np.arange(line.n)
    fit = _ArrayFit(lin, line, line.predict, lambda d, w: _ransac_line(line, all_el, d, w, cfg, rng, tol_fine),
                    cfg, rf, t0, noise).run(theta_c, ok_c)
    theta, cov, wf, d2 = fit["theta"], fit["cov"], fit["w"], fit["d"]
    n_used = np.sum(wf > 0, axis=1)
    amplitude, snr, sig = lin.summary(fit["amp"], fit["usable"], noise)
    snr = np.where(np.isfinite(snr), snr, snr_c)
    r = np.sqrt(np.maximum(theta[:, 1], 0.0))
    sd_l = np.sqrt(np.abs(cov[:, 0, 0]))
    sd_r = np.sqrt(np.abs(cov[:, 1, 1])) / np.maximum(2 * r, 1e-9)
    ok = (fit["ok"] & (n_used >= cfg.min_elements) & (snr >= cfg.min_snr_db) & (np.fmax(sd_l, sd_r) <= cfg.max_sd_mm)
          & (r >= cfg.min_range_mm) & (r <= cfg.max_range_mm) & np.all(np.isfinite(theta), axis=1))
    return dict(theta=theta, cov=cov, ok=ok, n_used=n_used, amplitude=np.where(ok_c, amplitude, np.nan), snr_db=snr,
                noise_sd=sig, dist=np.where(wf > 0, d2, np.nan), amp=np.where(fit["usable"], fit["amp"], np.nan),
                w=wf, d=d2, quality=arrivals.quality(choice, no_moveout, rf) * ok,
                competing=np.where((choice.competing & ok)[:, None], choice.theta_other, np.nan),
                ambiguous=choice.ambiguous)


def _segment_chunk(lin: _Channels, line: _Line, rf, t0, rng, cfg, cvx: _Channels | None, rf2, elements2,
                   lin_full: _Channels | None = None, full_cfg=None):
    """All stages for a chunk of acquisitions; returns a dict of per-acquisition arrays. ``lin_full``: retry the
    linear array's acquisitions without an arrival with the coarse search on every element."""
    out = _linear_part(lin, line, rf, t0, rng, cfg)
    again = np.flatnonzero(~out["ok"] | out.pop("ambiguous"))  # arrivals: an under-supported earlier arrival too
    if lin_full is not None and again.size:
        p2 = _linear_part(lin_full, line, rf[again], t0[again], rng, full_cfg)
        p2.pop("ambiguous")
        take = again[p2["ok"]]
        for k in out:
            out[k][take] = p2[k][p2["ok"]]
    theta, ok, wf, d2 = out["theta"], out["ok"], out.pop("w"), out.pop("d")
    if cvx is None:
        return out
    tol = cfg.consensus_samples * lin.c / lin.fs
    tol_fine = cfg.fine_consensus_samples * lin.c / lin.fs
    # second array: circle-constrained coarse start, then the same fine stages in a joint 3-D fit
    d_c2, strength2, noise2, snr_c2 = cvx.detect(rf2, t0)
    d_c2, strength2 = cvx.earliest[0], cvx.earliest[1]  # arrivals: each channel's earliest peak, not its strongest
    s_c, okc2, _ = _ransac_circle(line, theta, elements2[cvx.coarse_idx], d_c2, strength2, tol, 16)
    okc2 &= ok
    e2 = _Points(elements2)
    pts = _Points(np.concatenate([line.elements, elements2]))
    fit2 = _ArrayFit(cvx, pts, e2.predict, lambda d, w: _ransac_circle(line, theta, elements2, d, w, tol_fine), cfg,
                     rf2, t0, noise2, d2, wf).run(s_c, okc2)
    s, cov3, wf3, dc2 = fit2["theta"], fit2["cov"], fit2["w"], fit2["d"]
    n2 = np.sum(wf3 > 0, axis=1)
    amp_c, snr2, sig2 = cvx.summary(fit2["amp"], fit2["usable"], noise2)
    snr2 = np.where(np.isfinite(snr2), snr2, snr_c2)
    sd3 = np.sqrt(np.abs(np.diagonal(cov3, axis1=1, axis2=2))).max(axis=1)
    is3d = (okc2 & fit2["ok"] & (n2 >= cfg.min_elements) & (sd3 <= cfg.max_sd_mm) & (snr2 >= cfg.min_snr_db)
            & np.all(np.isfinite(s), axis=1))
    out.update(s=s, cov3=cov3, is3d=is3d, n_used2=n2, amplitude2=np.where(okc2, amp_c, np.nan), snr2_db=snr2,
               noise2_sd=sig2, dist2=np.where(wf3 > 0, dc2, np.nan),
               amp2=np.where(fit2["usable"], fit2["amp"], np.nan), n_used3=out["n_used"] + n2)
    return out


# -------------------------------------------------------------------------------------------------- input
def _get(cd, key):
    if isinstance(cd, Mapping):
        return cd.get(key)
    return getattr(cd, key, None)


def _validate(cd, source: str = "channel data") -> None:
    """InputError (one line) for bad channel data (mapcal.channel_data's checks plus segmentation's needs)."""
    from mapcal.channel_data import _check  # noqa: PLC0415

    d = {k: _get(cd, k) for k in ("rf", "fs", "t0", "sos", "elements_mm", "rf2", "elements2_mm", "f0", "pulse")}
    _check(d, source)
    rf = np.asarray(d["rf"])
    if rf.dtype.kind == "f" and not np.all(np.isfinite(rf)):
        raise InputError(f"{source}: 'rf' contains NaN or infinite values")
    if rf.shape[2] < 32:
        raise InputError(f"{source}: 'rf' has {rf.shape[2]} samples per channel; segmentation needs at least 32")
    if d.get("rf2") is not None and np.asarray(d["rf2"]).shape[2] < 32:
        raise InputError(f"{source}: 'rf2' has fewer than 32 samples per channel; segmentation needs at least 32")
    if not np.all(np.isfinite(np.asarray(d["t0"], float))):
        raise InputError(f"{source}: 't0' must be finite (s)")


# --------------------------------------------------------------------------------------------- public API
def segment(channel_data, config: SegmentationConfig | None = None) -> SegmentationResult:
    """Source position per acquisition from channel data (a ChannelData or a mapping of the NPZ keys).

    Linear array: lateral_mm and range_mm. Bi-plane (rf2 present and both arrays see the source): the 3-D
    position (lateral, axial, elevation). ok False (positions NaN) where no arrival is found. InputError for bad
    input."""
    cfg = config or SegmentationConfig()
    _validate(channel_data)
    rf = np.asarray(_get(channel_data, "rf"))
    A = rf.shape[0]
    fs = float(np.asarray(_get(channel_data, "fs")))
    t0 = np.broadcast_to(np.asarray(_get(channel_data, "t0"), float), (A,)).astype(float)
    c = float(np.asarray(_get(channel_data, "sos"))) * 1e3  # mm/s
    f0 = cfg.f0_hz if cfg.f0_hz is not None else _get(channel_data, "f0")
    pulse = _get(channel_data, "pulse")
    tmpl = _template(None if pulse is None else np.asarray(pulse, float).tobytes(), None if f0 is None else float(f0),
                     fs, cfg.fractional_bandwidth)
    line = _Line(np.asarray(_get(channel_data, "elements_mm"), float))
    half = float(np.max(np.abs(line.a)))
    rf2 = _get(channel_data, "rf2") if cfg.biplane else None
    el2 = None if rf2 is None else np.asarray(_get(channel_data, "elements2_mm"), float)
    rf2 = None if rf2 is None else np.asarray(rf2)

    def processors(c_cfg):
        lin = _Channels(line.n, tmpl, fs, rf.shape[2], c, c_cfg, np.hypot(cfg.max_range_mm, 2 * half),
                        c_cfg.coarse_elements)
        if rf2 is None:
            return lin, None
        far = float(np.max(np.linalg.norm(el2 - line.centre, axis=1)))
        return lin, _Channels(el2.shape[0], tmpl, fs, rf2.shape[2], c, c_cfg, cfg.max_range_mm + far + half,
                              c_cfg.coarse_elements2)

    lin, cvx = processors(cfg)
    # retry of the acquisitions without an arrival: the coarse search on every element (a small receiving
    # aperture at short range or a weak signal can leave too few detections in the subset)
    full_cfg = cfg.model_copy(update={"coarse_elements": line.n})
    retry = cfg.retry_all_elements and lin.coarse_idx.size < line.n
    lin_f = processors(full_cfg)[0] if retry else None
    rng = np.random.default_rng(cfg.seed)
    parts = []
    for i0 in range(0, A, cfg.chunk):
        sl = slice(i0, min(A, i0 + cfg.chunk))  # a view, not a copy
        parts.append(_segment_chunk(lin, line, rf[sl], t0[sl], rng, cfg, cvx, None if rf2 is None else rf2[sl], el2,
                                    lin_f, full_cfg))
    r = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _assemble(line, r)


def _assemble(line: _Line, r: dict) -> SegmentationResult:
    A = r["ok"].shape[0]
    nan = np.full(A, np.nan)
    ok = r["ok"]
    th, cov = r["theta"], r["cov"]
    ux = line.u[0]
    lateral = line.centre[0] + th[:, 0] * ux
    rng_ = np.sqrt(np.maximum(th[:, 1], 0.0))
    sd_lat = np.sqrt(np.maximum(cov[:, 0, 0], 0)) * abs(ux)
    sd_rng = np.sqrt(np.maximum(cov[:, 1, 1], 0)) / np.maximum(2 * rng_, 1e-9)
    axial, elev, sd_ax, sd_el = nan.copy(), nan.copy(), nan.copy(), nan.copy()
    is3d = np.zeros(A, bool)
    n_el = r["n_used"]
    linear = ArrayArrivals(r["dist"], r["amp"], r["noise_sd"], r["amplitude"], r["snr_db"], ok, r["n_used"], th, cov)
    convex = None
    if "s" in r:
        use = r["is3d"] & ok
        s, c3 = r["s"], r["cov3"]
        is3d = use
        lateral = np.where(use, s[:, 0], lateral)
        axial = np.where(use, s[:, 1], axial)
        elev = np.where(use, s[:, 2], elev)
        _, dist = line.coords(s)
        rng_ = np.where(use, dist, rng_)
        sd = np.sqrt(np.maximum(np.diagonal(c3, axis1=1, axis2=2), 0))
        sd_lat = np.where(use, sd[:, 0], sd_lat)
        sd_ax = np.where(use, sd[:, 1], sd_ax)
        sd_el = np.where(use, sd[:, 2], sd_el)
        rel = s - line.centre
        perp = rel - (rel @ line.u)[:, None] * line.u
        gr = perp / np.maximum(np.linalg.norm(perp, axis=1, keepdims=True), 1e-9)
        sd_rng = np.where(use, np.sqrt(np.maximum(np.einsum("ai,aij,aj->a", gr, c3, gr), 0)), sd_rng)
        n_el = np.where(use, r["n_used3"], n_el)
        convex = ArrayArrivals(r["dist2"], r["amp2"], r["noise2_sd"], np.where(use, r["amplitude2"], np.nan),
                               np.where(use, r["snr2_db"], np.nan), use, r["n_used2"], s, c3)

    def mask(v):
        return np.where(ok, v, np.nan)

    r["amplitude"], r["snr_db"] = mask(r["amplitude"]), mask(r["snr_db"])
    linear.amplitude, linear.snr_db = r["amplitude"], r["snr_db"]

    return SegmentationResult(
        lateral_mm=mask(lateral), axial_mm=mask(axial), elevation_mm=mask(elev), range_mm=mask(rng_),
        amplitude=r["amplitude"], snr_db=r["snr_db"], ok=ok.copy(), is3d=is3d,
        sd_lateral_mm=mask(sd_lat), sd_axial_mm=mask(sd_ax), sd_elevation_mm=mask(sd_el), sd_range_mm=mask(sd_rng),
        n_elements=np.where(ok, n_el, 0), linear=linear, convex=convex, quality=r["quality"],
        competing_lateral_mm=line.centre[0] + r["competing"][:, 0] * ux,
        competing_range_mm=np.sqrt(np.maximum(r["competing"][:, 1], 0.0)))


# ------------------------------------------------------------------------------------------ Cramér-Rao bound
@dataclass
class LocalisationCRLB:
    """Cramér-Rao bound per source (n,): ``cov_2d`` (n, 2, 2) on (lateral, range) from the linear array alone;
    ``cov_3d`` (n, 3, 3) on (x, y, z) from both arrays (None without a second array); sd_* in mm;
    ``sd_delay_s`` (n, n_el) per-element time-delay bound of the linear array."""

    cov_2d: np.ndarray
    cov_3d: np.ndarray | None
    sd_lateral_mm: np.ndarray
    sd_range_mm: np.ndarray
    sd_xyz_mm: np.ndarray | None
    sd_delay_s: np.ndarray


def delay_fisher(amplitude, noise_sd: float, fs: float, pulse=None, f0_hz=None, fractional_bandwidth=0.6):
    """Fisher information (s⁻²) of one element's arrival time: (A/σ)²·Σ_n h'(t_n)² for the known waveform A·h
    (envelope peak A, white noise σ per sample at fs). Unknown amplitude costs nothing (Σ h h' = 0)."""
    tmpl = Template.build(None if pulse is None else np.asarray(pulse), f0_hz, fs, fractional_bandwidth)
    return (np.asarray(amplitude, float) / noise_sd) ** 2 * tmpl.d2 * fs**2


def localisation_crlb(source_mm, elements_mm, amplitude, noise_sd: float, *, fs: float, sos: float, pulse=None,
                      f0_hz=None, fractional_bandwidth: float = 0.6, elements2_mm=None, amplitude2=None
                      ) -> LocalisationCRLB:
    """Cramér-Rao bound on the source position for the one-way model d_i = |e_i − s| = c·t_i.

    source_mm (n, 3) or (3,) image frame; elements_mm (n_el, 3) linear array; amplitude (n, n_el) noise-free
    envelope peaks (e.g. ``envs.acoustics.amplitude_model(...).linear``); noise_sd per-sample σ; fs Hz; sos m/s.
    Per element σ_t = 1/sqrt(I_t), I_t = (A/σ)² Σ h'(t_n)² (= (2π β_rms)²·E/σ² for the pulse energy E), then
    F = Σ_i J_iᵀ J_i / (c σ_t,i)² with J the Jacobian of d_i in (lateral, range) resp. (x, y, z)."""
    src = np.atleast_2d(np.asarray(source_mm, float))
    c = sos * 1e3
    e = np.asarray(elements_mm, float)
    I_t = delay_fisher(np.atleast_2d(amplitude), noise_sd, fs, pulse, f0_hz, fractional_bandwidth)
    w = I_t / c**2  # 1/σ_d² (mm⁻²)
    line = _Line(e)
    along, r = line.coords(src)
    a = line.a
    d = np.sqrt((a[None, :] - along[:, None]) ** 2 + r[:, None] ** 2)
    J = np.stack([(along[:, None] - a[None, :]) / d, r[:, None] / d], axis=-1)  # ∂d/∂(lateral, range)
    F = np.einsum("nip,ni,niq->npq", J, w, J)
    cov2 = np.linalg.pinv(F)
    cov3 = sd3 = None
    if elements2_mm is not None and amplitude2 is not None:
        e2 = np.asarray(elements2_mm, float)
        w2 = delay_fisher(np.atleast_2d(amplitude2), noise_sd, fs, pulse, f0_hz, fractional_bandwidth) / c**2
        ee = np.concatenate([e, e2])
        ww = np.concatenate([w, w2], axis=1)
        diff = src[:, None, :] - ee[None]
        J3 = diff / np.linalg.norm(diff, axis=-1, keepdims=True)
        cov3 = np.linalg.pinv(np.einsum("nip,ni,niq->npq", J3, ww, J3))
        sd3 = np.sqrt(np.diagonal(cov3, axis1=1, axis2=2))
    return LocalisationCRLB(cov2, cov3, np.sqrt(cov2[:, 0, 0]), np.sqrt(cov2[:, 1, 1]), sd3,
                            1.0 / np.sqrt(np.maximum(I_t, 1e-300)))


# -------------------------------------------------------------------------------------------------- CLI glue
def load_settings(path: str | None) -> SegmentationConfig:
    """The ``[segmentation]`` section of a TOML config (defaults for missing keys); InputError on bad keys."""
    return load_config(path).segmentation


def _fmt(v: float, nd: int = 4) -> str:
    return "" if not np.isfinite(v) else f"{v:.{nd}f}"


def result_to_csv(result: SegmentationResult) -> str:
    """CSV text: acq, lateral_mm, axial_mm, elevation_mm, range_mm, amplitude, snr_db, ok, then extras."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS + EXTRA_COLUMNS)
    snr2 = result.convex.snr_db if result.convex is not None else np.full(result.n_acq, np.nan)
    for i in range(result.n_acq):
        ok = bool(result.ok[i])
        w.writerow([i, _fmt(result.lateral_mm[i]), _fmt(result.axial_mm[i]), _fmt(result.elevation_mm[i]),
                    _fmt(result.range_mm[i]), _fmt(result.amplitude[i], 3), _fmt(result.snr_db[i], 2), int(ok),
                    _fmt(result.sd_lateral_mm[i], 5), _fmt(result.sd_axial_mm[i], 5),
                    _fmt(result.sd_elevation_mm[i], 5), _fmt(result.sd_range_mm[i], 5),
                    int(result.n_elements[i]), _fmt(snr2[i], 2), arrivals.flag_text(result.quality[i]),
                    _fmt(result.competing_lateral_mm[i]), _fmt(result.competing_range_mm[i])])
    return buf.getvalue()


def segment_command(args) -> int:
    """``mapcal segment F.npz [--out F.csv] [--config F.toml]``: CSV of positions per acquisition."""
    from mapcal.channel_data import ChannelData  # noqa: PLC0415
    from mapcal.fileio import atomic_write_text  # noqa: PLC0415

    from mapcal.fileio import output_file  # noqa: PLC0415

    if getattr(args, "out", None):
        output_file(args.out)
    settings = load_settings(getattr(args, "config", None))
    data = ChannelData.load(args.npz)
    result = segment(data, settings)
    text = result_to_csv(result)
    if getattr(args, "out", None):
        atomic_write_text(args.out, text)
        n_ok = int(result.ok.sum())
        print(f"segment: {n_ok}/{result.n_acq} acquisitions with an arrival -> {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0
