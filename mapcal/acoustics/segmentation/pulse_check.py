"""Does the configured pulse (the matched-filter template) match the data? (docs/segmentation.md, "Pulse check")

The sub-sample delay is referenced to the template's onset (``Template.ref``). When the recorded pulse differs
from the template (a ringing PZT recorded, a Gaussian assumed; a wrong ``f0``; a pulse measured on another
element) the delays carry a bias and the fit itself cannot tell. This check reads the raw channel data around the
FITTED arrival on the few strongest linear-array elements (time-domain dot products only) and measures:

* ``rho``: normalised correlation between the data and the analytic template at the fitted lag, noise-debiased
  (1 for a matched pulse; the shape's mismatch lowers it);
* ``f_ratio``: the data's own centre frequency over the template's, both from the lag-1 autocorrelation
  (cos 2πf = r1 / r0, the data's r0 debiased by the noise);
* ``lag_s``: the data's energy centroid minus the template's, at the fitted lag (s; > 0: the data's energy comes
  later). Reported only: the data alone do not show where their onset is, so this is not the onset bias.

An acquisition whose checked elements carry enough signal (``snr_db`` >= ``_MIN_SNR_DB``) and fails one of the
limits gets ``arrivals.PULSE_MISMATCH``. The limits are set from the statistics' spread on matched data
(docs/segmentation.md gives the measured distributions). Shapes: A acquisitions, n elements, S samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
from numba import njit

from mapcal.acoustics import arrivals

from .template import Template

N_ELEMENTS = 8  # strongest linear-array elements checked per acquisition
# limits (docs/segmentation.md, "Pulse check", gives the distributions they come from): a statistic fails when
# it is off by more than its tolerance AND by more than Z noise SDs (the SD from the measured SNR)
Z = 5.0
RHO_TOL = 0.02  # 1 - rho (shape tolerance: attenuation reshapes the pulse by < 0.005 over 10-60 mm)
F_RATIO_TOL = 0.08  # |f_data / f_template - 1| (matched data at 20 dB: within 0.045, with image sources 0.068)
_MIN_SNR_DB = 15.0  # mean matched-filter power SNR of the checked elements below which nothing is judged
_MOST = 0.5  # share of the checked acquisitions that must mismatch for the dataset warning


@dataclass
class PulseCheck:
    """Per acquisition (n_acq,): ``rho`` normalised correlation, ``f_ratio`` data / template centre frequency,
    ``centre_hz`` the data's centre frequency (the template's mean frequency times f_ratio), ``lag_s`` energy
    centroid of the data minus the template's (s), ``snr_db`` mean matched-filter power SNR of the checked
    elements, ``checked`` (enough signal to judge), ``mismatch``, the limits ``rho_min`` and ``f_tol`` (on
    |f_ratio − 1|; both widen with the noise). NaN where not run (no arrival). ``configured_hz`` the template's
    mean frequency; ``configured`` says where the template came from (for the warning)."""

    rho: np.ndarray
    f_ratio: np.ndarray
    centre_hz: np.ndarray
    lag_s: np.ndarray
    snr_db: np.ndarray
    checked: np.ndarray
    mismatch: np.ndarray
    configured_hz: float
    configured: str
    rho_min: np.ndarray
    f_tol: np.ndarray

    def lines(self, i: int) -> list[str]:
        """Text for ``mapcal segment --explain``: acquisition i's figures and the limits."""
        if not np.isfinite(self.snr_db[i]):
            return ["pulse check: not run (no arrival, or no element's window inside the record)"]
        verdict = ("MISMATCH (quality flag pulse_mismatch)" if self.mismatch[i] else "matches") if self.checked[i] \
            else f"not judged (SNR {self.snr_db[i]:.1f} dB < {_MIN_SNR_DB:g} dB)"
        return [f"pulse check against {self.configured}: {verdict}",
                f"  correlation {self.rho[i]:.3f} (limit {self.rho_min[i]:.3f}); centre frequency "
                f"{self.centre_hz[i] / 1e6:.2f} MHz vs the template's {self.configured_hz / 1e6:.2f} MHz "
                f"(ratio {self.f_ratio[i]:.3f}, limit 1 ± {self.f_tol[i]:.3f})",
                f"  energy lag {self.lag_s[i] * 1e9:+.1f} ns (data after template), SNR {self.snr_db[i]:.1f} dB "
                f"on the {N_ELEMENTS} strongest elements"]


@dataclass(frozen=True)
class _Ref:
    """Template constants on a window of Lw = L + 2m samples (the template, m samples of margin each side), for
    J sub-sample shifts δ = j/J: columns of ``F`` (J, Lw, 2) are the shifted template h and its quadrature hq
    (Hilbert transform)."""

    F: np.ndarray
    e2: np.ndarray  # (J,) (Σh² + Σhq²) / 2
    n_all: np.ndarray  # (J,) Σh² + Σhq²: noise bias of |<x, h + i hq>|² per σ²
    centroid: np.ndarray  # (J,) its energy centroid over the inner window (window samples)
    m: int
    L: int
    f: float  # template lag-1 frequency (cycles / sample)
    tab: np.ndarray  # (3, J): n_all, e2, centroid (the kernel's table)


_J = 16  # sub-sample shifts tabulated
_CACHE: dict[int, tuple[Template, _Ref]] = {}


def _ref(tmpl: Template) -> _Ref:
    """The template's _Ref, cached by identity (segmentation's templates are cached too)."""
    hit = _CACHE.get(id(tmpl))
    if hit is not None and hit[0] is tmpl:
        return hit[1]
    if len(_CACHE) > 8:
        _CACHE.clear()
    h = tmpl.h
    L = h.size
    m = max(L // 2, 4)
    Lw = L + 2 * m
    N = int(sfft.next_fast_len(Lw + 2 * L))
    buf = np.zeros(N)
    buf[L + m : L + m + L] = h
    H = sfft.fft(buf)
    fq = sfft.fftfreq(N)
    ana = sfft.ifft(np.where(fq > 0, 2.0, np.where(fq == 0, 1.0, 0.0)) * H[None, :]
                    * np.exp(-2j * np.pi * fq[None, :] * (np.arange(_J) / _J)[:, None]), axis=-1)[:, L : L + Lw]
    hs, hqs = ana.real, ana.imag  # (J, Lw)
    pos = np.arange(Lw, dtype=float)
    F = np.stack([hs, hqs], axis=-1)
    nrm = np.einsum("jlf,jlf->jf", F, F)
    inner = hs[:, m : m + L] ** 2
    f = float(np.arccos(np.clip((h[:-1] @ h[1:]) / (h @ h), -1, 1)) / (2 * np.pi))
    e2, n_all, cen = 0.5 * (nrm[:, 0] + nrm[:, 1]), nrm[:, 0] + nrm[:, 1], inner @ pos[m : m + L] / inner.sum(1)
    r = _Ref(np.ascontiguousarray(F), e2, n_all, cen, m, L, f, np.stack([n_all, e2, cen]))
    _CACHE[id(tmpl)] = (tmpl, r)
    return r


def check(rf: np.ndarray, t0: np.ndarray, fs: float, c_mm_s: float, tmpl: Template, dist_mm: np.ndarray,
          element_amplitude: np.ndarray, noise_sd: np.ndarray, ok: np.ndarray, configured: str = "") -> PulseCheck:
    """The pulse check of acquisitions (A,): ``rf`` (A, n, S) the linear array's raw data, ``t0`` (A,) s,
    ``dist_mm`` (A, n) fitted one-way paths (NaN unused), ``element_amplitude`` (A, n), ``noise_sd`` (A,) σ per
    sample (input units), ``ok`` (A,). Pure: reads only the windows of the N_ELEMENTS strongest elements whose
    window is inside the record and not clipped (int16 full scale)."""
    R = _ref(tmpl)
    out = np.empty((rf.shape[0], 6))
    clip = 32767.0 if rf.dtype == np.int16 else np.inf  # int16 full scale: clipped windows are skipped
    par = np.array([fs, c_mm_s, tmpl.ref, R.f, RHO_TOL, Z, R.m, R.L, min(N_ELEMENTS, rf.shape[1]), F_RATIO_TOL, clip],
                   float)
    _kernel(rf, np.asarray(t0, float), dist_mm, element_amplitude, np.asarray(noise_sd, float), ok, R.F, R.tab, par,
            out)  # few arguments: numba's dispatch costs ~1 us per argument
    rho, f_ratio, lag_smp, snr, rho_min, f_tol = out.T
    judged = ok & (snr >= _MIN_SNR_DB)
    mismatch = judged & ((rho < rho_min) | (np.abs(f_ratio - 1) > f_tol))
    f_tmpl = tmpl.f_bar * fs
    return PulseCheck(rho, f_ratio, f_ratio * f_tmpl, lag_smp / fs, snr, judged, mismatch, f_tmpl, configured, rho_min,
                      f_tol)


@njit(cache=True, nogil=True, error_model="numpy")
def _kernel(rf, t0, dist, amp, noise_sd, ok, F, tab, par, out):
    """Per acquisition a, into out[a] = (rho, f_ratio, lag (samples), SNR (dB), rho limit, f_ratio tolerance); NaN
    where no arrival
    or no usable element. The K strongest elements with a fitted path; each one's window of Lw samples from
    the fitted template-start lag − m, DC removed, against the template shifted by the nearest of J fractions.
    tab (3, J): _Ref.n_all, e2, centroid; par: fs, c, ref, f, RHO_TOL, Z, m, L, K, F_RATIO_TOL, clip level."""
    fs, c, ref, f_t, rho_tol, z, f_tol, clip = par[0], par[1], par[2], par[3], par[4], par[5], par[9], par[10]
    m, L, K = int(par[6]), int(par[7]), int(par[8])
    n_all, e2, cen = tab[0], tab[1], tab[2]
    A, n, S = rf.shape
    J, Lw = F.shape[0], F.shape[1]
    taken = np.zeros(n, np.bool_)
    x = np.empty(Lw)
    for a in range(A):
        out[a, :] = np.nan
        if not ok[a]:
            continue
        taken[:] = False
        s2 = noise_sd[a] ** 2
        num = sig = r1 = e2s = p_sum = p_pos = 0.0
        used = 0
        while used < K:
            best, kb = 0.0, -1
            for i in range(n):
                v = amp[a, i]
                if not taken[i] and np.isfinite(dist[a, i]) and v > best:
                    best, kb = v, i
            if kb < 0:
                break
            taken[kb] = True
            lag = (dist[a, kb] / c - t0[a]) * fs - ref  # template-start lag (samples)
            fl = np.floor(lag)
            j = int(np.rint((lag - fl) * J))
            k0 = int(fl) - m + (1 if j == J else 0)
            j = j % J
            if k0 < 0 or k0 + Lw > S:
                continue
            mean = 0.0
            clipped = False
            for t in range(Lw):
                x[t] = rf[a, kb, k0 + t]
                mean += x[t]
                clipped |= x[t] >= clip or x[t] <= -clip - 1
            if clipped:  # a clipped pulse is not the pulse's shape: take the next element
                continue
            mean /= Lw
            yr = yq = 0.0
            for t in range(Lw):
                x[t] -= mean
                yr += x[t] * F[j, t, 0]
                yq += x[t] * F[j, t, 1]
            num += yr * yr + yq * yq - s2 * n_all[j]
            e_in = 0.0
            for t in range(m, m + L):
                e_in += x[t] * x[t]
                p_sum += x[t] * x[t] - s2
                p_pos += (x[t] * x[t] - s2) * (t - cen[j])
                if t + 1 < m + L:
                    r1 += x[t] * x[t + 1]
            sig += e_in - L * s2
            e2s += e2[j]
            used += 1
        if used == 0:
            continue
        e2m = e2s / used
        out[a, 0] = np.sqrt(max(num, 0.0) / (e2m * sig))
        out[a, 1] = np.arccos(min(max(r1 / sig, -1.0), 1.0)) / (2 * np.pi * f_t)
        out[a, 2] = p_pos / p_sum
        snr_lin = max(num, 1e-300) / (e2m * s2)  # summed over the used elements (power, matched filter)
        out[a, 3] = 10 * np.log10(snr_lin / used)
        # noise SDs (second order: the first-order terms of numerator and denominator cancel, so the spread falls
        # as 1/SNR; measured on matched data from 10 to 30 dB, docs/segmentation.md)
        sd = np.sqrt(2.0 * L * used) / snr_lin
        out[a, 4] = 1 - max(rho_tol, z * sd / 2)
        out[a, 5] = max(f_tol, z * sd / (2 * np.pi * f_t * max(np.sin(2 * np.pi * f_t), 0.1)))


def apply(result, rf, t0, fs, c_mm_s, tmpl, has_pulse: bool, f0_hz, cfg) -> None:
    """Run :func:`check` on a SegmentationResult's linear array and set PULSE_MISMATCH in ``result.quality``
    (``has_pulse``: the template is the file's ``pulse``, else a Gaussian at ``f0_hz``; ``cfg`` the
    SegmentationConfig)."""
    if has_pulse:
        configured = "the NPZ's 'pulse'"
    else:
        where = "[segmentation] f0_hz" if cfg.f0_hz is not None else "the NPZ's 'f0'"
        configured = f"a Gaussian at {float(f0_hz) / 1e6:.2f} MHz ({where}, fractional_bandwidth " \
                     f"{cfg.fractional_bandwidth:g})"
    lin = result.linear
    pc = check(rf, t0, fs, c_mm_s, tmpl, lin.distance_mm, lin.element_amplitude, np.asarray(lin.noise_sd), result.ok,
               configured)
    result.pulse_check = pc
    result.quality = np.asarray(result.quality) | np.where(pc.mismatch, arrivals.PULSE_MISMATCH, 0)


def dataset_warning(result) -> str | None:
    """One line when most judged acquisitions mismatch (else None): measured vs configured, and what to fix."""
    pc = getattr(result, "pulse_check", None)
    if pc is None or not pc.checked.any():
        return None
    n, bad = int(pc.checked.sum()), int(pc.mismatch.sum())
    if bad <= _MOST * n:
        return None
    sel = pc.checked
    f = float(np.median(pc.centre_hz[sel]))
    rho = float(np.median(pc.rho[sel]))
    off = abs(f / pc.configured_hz - 1) > F_RATIO_TOL
    if "'pulse'" in pc.configured:
        fix = ("replace the NPZ's 'pulse' by the pulse recorded on this element (arrival instant at index len // 2)"
               f"{f', or remove it and set [segmentation] f0_hz = {f / 1e6:.2f}e6' if off else ''}")
    elif "f0_hz" in pc.configured:
        fix = (f"set [segmentation] f0_hz = {f / 1e6:.2f}e6" if off else
               "add the element's recorded 'pulse' to the NPZ (its shape is not the Gaussian template's)")
    else:
        fix = (f"correct the NPZ's 'f0' (or set [segmentation] f0_hz = {f / 1e6:.2f}e6)" if off else
               "add the element's recorded 'pulse' to the NPZ (its shape is not the Gaussian template's)")
    return (f"warning: the data do not match the configured pulse in {bad}/{n} acquisitions (quality "
            f"pulse_mismatch; the arrival times may be biased): template {pc.configured}, data centre frequency "
            f"{f / 1e6:.2f} MHz against the template's {pc.configured_hz / 1e6:.2f} MHz, correlation {rho:.3f} (matched data: >= {1 - RHO_TOL:g}); {fix}")


def run_warning(qualities, ok) -> str | None:
    """A run's line (``mapcal run``/``rehearse`` summary and report) when most acquisitions with an arrival carry
    PULSE_MISMATCH (``qualities``, ``ok`` per recorded acquisition), else None."""
    q = np.asarray(qualities, np.int64)[np.asarray(ok, bool)]
    bad = int(np.count_nonzero(q & arrivals.PULSE_MISMATCH))
    if q.size == 0 or bad <= _MOST * q.size:
        return None
    return (f"warning: {bad}/{q.size} acquisitions failed the pulse check (quality pulse_mismatch): the channel data "
            "do not match the configured pulse (the receiver's NPZ 'pulse', else its 'f0' or [segmentation] f0_hz), "
            "so the ranges may be biased; `mapcal segment --explain ACQ` on the channel data names the measured "
            "centre frequency (docs/segmentation.md, \"Pulse check\")")
