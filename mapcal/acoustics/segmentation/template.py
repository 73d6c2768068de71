"""The matched-filter template: the received pulse (given, or a Gaussian-windowed tone burst) and its spectra."""

from __future__ import annotations

from dataclasses import dataclass
import functools

import numpy as np
import scipy.fft as sfft

from mapcal.errors import InputError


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
