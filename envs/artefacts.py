"""What a real rig's channel data holds besides the clean direct wave (docs/acoustics.md, "Artefacts").

Each artefact is switched in ``[acoustics]`` (mapcal.config.AcousticsConfig); ``envs.acoustics.synthesize`` calls
:func:`arrivals` for the paths of every acquisition and element, :func:`pulse_table` for the element's impulse
response, and :func:`channel_properties` / :func:`feedthrough` for the receiver's per-channel artefacts.
Lengths mm, times s, amplitudes in the model units of envs.acoustics (scaled to counts by the caller).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.signal import hilbert, resample

from mapcal.config import AcousticsConfig, Config
from mapcal.errors import InputError

_OVERSAMPLE = 16  # fine-grid samples per acquisition sample of the pulse table


# ----------------------------------------------------------------------------------------- impulse response
@dataclass(frozen=True)
class PulseTable:
    """The received pulse p(t) on a fine grid ``t_s`` (s, 0 = the arrival instant), envelope peak 1."""

    t_s: np.ndarray
    p: np.ndarray

    @property
    def pre_s(self) -> float:
        return float(-self.t_s[0])

    @property
    def post_s(self) -> float:
        return float(self.t_s[-1])

    def sampled(self, fs: float) -> np.ndarray:
        """The pulse sampled at fs with the arrival instant at index len // 2 (the channel-data convention)."""
        half = int(np.ceil(max(self.pre_s, self.post_s) * fs))
        t = (np.arange(2 * half + 1) - half) / fs
        return np.interp(t, self.t_s, self.p, left=0.0, right=0.0)

    def envelope_lag_s(self) -> float:
        """Envelope peak minus arrival instant (s): > 0 for a ringing element."""
        return float(self.t_s[np.argmax(np.abs(hilbert(self.p)))])


def _gaussian(t, f0, sig_t):
    return np.exp(-0.5 * (t / sig_t) ** 2) * np.cos(2 * np.pi * f0 * t)


@functools.lru_cache(maxsize=8)
def _pulse_table(impulse: str, f0: float, fbw: float, ring_s: float, fs: float, pulse_file: str | None) -> PulseTable:
    dt = 1.0 / (fs * _OVERSAMPLE)
    sig_f = fbw * f0 / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    sig_t = 1.0 / (2 * np.pi * sig_f)
    if impulse == "file":
        from mapcal.fileio import load_npz  # noqa: PLC0415

        data = load_npz(pulse_file, ("pulse", "arrival_index"))
        if "pulse" not in data or "arrival_index" not in data:
            raise InputError(f"acoustics.pulse_file {pulse_file!r}: needs keys 'pulse' and 'arrival_index'")
        p = np.asarray(data["pulse"], float).ravel()
        k0 = float(data["arrival_index"])
        if p.size < 4 or not np.all(np.isfinite(p)) or not 0 <= k0 < p.size:
            raise InputError(f"acoustics.pulse_file {pulse_file!r}: 'pulse' must be finite, >= 4 samples, with "
                             "'arrival_index' inside it")
        fine = resample(p, p.size * _OVERSAMPLE)
        t = (np.arange(fine.size) - k0 * _OVERSAMPLE) * dt
    elif impulse == "pzt":
        # the Gaussian drive filtered by an under-damped resonance at f0: exp(-t/τ)·cos(2π f0 t), t >= 0
        t_d = np.arange(-int(5 * sig_t / dt), int(5 * sig_t / dt) + 1) * dt
        t_h = np.arange(0, int(8 * ring_s / dt) + 1) * dt
        drive = _gaussian(t_d, f0, sig_t)
        res = np.exp(-t_h / ring_s) * np.cos(2 * np.pi * f0 * t_h)
        fine = np.convolve(drive, res)
        t = t_d[0] + np.arange(fine.size) * dt  # 0 = the drive's centre: the arrival instant
    else:
        t = np.arange(-int(4.3 * sig_t / dt), int(4.3 * sig_t / dt) + 1) * dt
        fine = _gaussian(t, f0, sig_t)
    env = np.abs(hilbert(fine))
    keep = env >= 1e-4 * env.max()  # trim to -80 dB of the envelope
    lo, hi = np.argmax(keep), keep.size - np.argmax(keep[::-1])
    return PulseTable(t[lo:hi].copy(), (fine / env.max())[lo:hi].copy())


def pulse_table(config: Config) -> PulseTable:
    a, src = config.acoustics, config.source
    return _pulse_table(a.impulse, src.f0_hz, src.fractional_bandwidth, a.ring_time_s, config.acquisition.fs_hz,
                        a.pulse_file if a.impulse == "file" else None)


# ------------------------------------------------------------------------------------------- later arrivals
@dataclass
class Paths:
    """Every arrival of a chunk: one-way path length ``r_mm`` (k, n, m) and amplitude factor ``gain`` (k, n, m)
    relative to the direct wave's amplitude model (k = 0 is the direct wave; c_mm_s the speed of sound)."""

    r_mm: np.ndarray
    gain: np.ndarray


def arrivals(elements_mm: np.ndarray, src: np.ndarray, axis: np.ndarray, r_direct: np.ndarray,
             cfg: AcousticsConfig, rng: np.random.Generator, c_mm_s: float) -> Paths:
    """Paths of the direct wave and the later arrivals for sources (n, 3) facing ``axis`` (n, 3), elements (m, 3).

    Reverberation probe face <-> element: r + 2k·r_min (k = 1, 2; r_min the distance to the nearest element:
    3x and 5x the range on the array's axis), amplitude g^k. Post: an image source 2·post_offset behind the
    element along its axis. Floor and a side wall: image sources mirrored about planes beyond the element
    (normal along image y and ±x, distance drawn in wall_distance_mm), amplitude wall_gain. Image amplitudes
    are the direct wave's per element times gain·r/r_image (the disc's back lobe is not modelled).
    Shadowing, per ray: where the direction from the disc to an element is more than shadow_tilt_deg off the
    disc's axis (the element tilted away from that part of the array), the holder's rim shadows the direct path
    and its wave is multiplied by shadow_gain; the later arrivals (other paths) are not."""
    n = src.shape[0]
    rs, gs = [r_direct], [np.ones_like(r_direct)]
    if cfg.shadow_tilt_deg > 0:  # the angle at the disc between its axis and the ray to each element (n, m)
        cos_ray = np.einsum("nmk,nk->nm", elements_mm[None] - src[:, None, :], axis) / np.maximum(r_direct, 1e-9)
        tilt = np.degrees(np.arccos(np.clip(cos_ray, -1.0, 1.0)))
        gs[0] = np.where(tilt > cfg.shadow_tilt_deg, cfg.shadow_gain, 1.0) * gs[0]
    if cfg.element_echo_delay_s > 0:  # the element's own reverberation: the same moveout, a fixed delay
        rs.append(r_direct + c_mm_s * cfg.element_echo_delay_s)
        gs.append(np.full_like(r_direct, cfg.element_echo_gain))
    if cfg.reverberation:
        r_min = r_direct.min(axis=1, keepdims=True)
        for k in (1, 2):
            rs.append(r_direct + 2 * k * r_min)
            gs.append(np.full_like(r_direct, cfg.reverberation_gain**k))

    def image(s_img, g):
        diff = s_img[:, None, :] - elements_mm[None]
        r_img = np.sqrt(np.einsum("nmk,nmk->nm", diff, diff))
        rs.append(r_img)
        gs.append(g * r_direct / np.maximum(r_img, 1e-9))

    if cfg.image_sources:
        image(src - 2 * cfg.post_offset_mm * axis, cfg.post_gain)
        lo, hi = cfg.wall_distance_mm
        dist = rng.uniform(lo, hi, (n, 2))
        side = np.where(rng.random(n) < 0.5, -1.0, 1.0)
        floor = src.copy()
        floor[:, 1] += 2 * dist[:, 0]  # beyond the element, away from the probe
        wall = src.copy()
        wall[:, 0] += 2 * side * dist[:, 1]
        image(floor, cfg.wall_gain)
        image(wall, cfg.wall_gain)
    return Paths(np.stack(rs), np.stack(gs))


# ------------------------------------------------------------------------------------------ receiver channels
@dataclass
class ChannelProperties:
    """Fixed per channel (m,): gain (linear, 0 for a dead element), delay (s), DC offset (counts)."""

    gain: np.ndarray
    delay_s: np.ndarray
    dc: np.ndarray


def channel_properties(n_el: int, cfg: AcousticsConfig, array_index: int) -> ChannelProperties:
    """The probe's channel properties, drawn once from ``channel_seed`` (the same on every acquisition)."""
    rng = np.random.default_rng([cfg.channel_seed, array_index])
    gain = 10 ** (rng.standard_normal(n_el) * cfg.gain_spread_db / 20)
    delay = rng.standard_normal(n_el) * cfg.delay_spread_s
    dc = rng.standard_normal(n_el) * cfg.dc_offset_counts
    order = rng.permutation(n_el)
    gain[order[: cfg.dead_elements]] = 0.0
    gain[order[cfg.dead_elements: cfg.dead_elements + cfg.weak_elements]] *= 10 ** (-cfg.weak_db / 20)
    return ChannelProperties(gain, delay, dc)


def feedthrough(cfg: AcousticsConfig, f0_hz: float, fs: float, n_samples: int, t0_s: float) -> np.ndarray:
    """(n_samples,) counts: the pulser's electrical feed-through, a decaying burst from the firing instant
    (t = 0, i.e. sample −t0·fs), identical on every channel (no moveout)."""
    t = t0_s + np.arange(n_samples) / fs
    on = (t >= 0) & (t <= 8 * cfg.feedthrough_ring_s)
    return np.where(on, cfg.feedthrough_counts * np.exp(-np.maximum(t, 0) / cfg.feedthrough_ring_s)
                    * np.sin(2 * np.pi * f0_hz * t), 0.0)
