"""The Cramer-Rao bound of the source localisation from one array's element delays (what the fits could reach)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import _Line
from .template import Template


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
