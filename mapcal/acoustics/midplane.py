"""Midplane search and amplitude-based elevation.

:func:`midplane_search` finds the elevational offset that puts the active element in the linear array's midplane
(maximum received amplitude). It only sees a callable ``acquire(offset_mm) -> amplitude``, so the same code
drives the simulation and the real arm: ``acquire`` translates the probe along its elevational axis (image z)
by ``offset_mm`` relative to the start pose and returns :attr:`mapcal.acoustics.segmentation.SegmentationResult.amplitude`
(NaN or <= 0 when there is no arrival). The element's elevation in the start pose is then ``+offset_mm``.

:func:`elevation_from_amplitude` (beyond the paper) estimates |elevation| of a linear-array acquisition from its
amplitude and a lens/beam model; docs/segmentation.md reports what it costs against the search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mapcal.config import MidplaneConfig


@dataclass
class MidplaneResult:
    """``offset_mm``: elevational probe offset (mm, relative to the start) of maximum amplitude, NaN when not
    found; ``sd_mm`` its 1-σ uncertainty from the fit; ``width_mm`` the fitted Gaussian σ of the amplitude
    profile; ``offsets_mm``/``amplitudes``/``stage`` (0 coarse, 1 extension, 2 refinement) every acquisition in
    order; ``message`` why it failed or how it ended."""

    offset_mm: float
    sd_mm: float
    ok: bool
    width_mm: float
    offsets_mm: np.ndarray
    amplitudes: np.ndarray
    stage: np.ndarray
    message: str = ""
    n_acquisitions: int = field(init=False)

    def __post_init__(self):
        self.n_acquisitions = int(self.offsets_mm.size)


def _log_gauss_fit(x: np.ndarray, a: np.ndarray):
    """Weighted LS of log a = b0 + b1 x + b2 x² (weights a², i.e. constant amplitude noise).
    Returns (x0, sd_x0, sigma, ok) with x0 the vertex and sigma the Gaussian σ; ok False if not concave."""
    keep = a > 0
    x, a = x[keep], a[keep]
    if x.size < 3:
        return math.nan, math.nan, math.nan, False
    xc = x.mean()
    X = np.stack([np.ones_like(x), x - xc, (x - xc) ** 2], axis=1)
    w = a**2 / np.max(a**2)
    y = np.log(a)
    XtW = X.T * w
    M = XtW @ X
    try:
        beta = np.linalg.solve(M, XtW @ y)
    except np.linalg.LinAlgError:
        return math.nan, math.nan, math.nan, False
    b1, b2 = beta[1], beta[2]
    if not b2 < 0:
        return math.nan, math.nan, math.nan, False
    x0 = xc - b1 / (2 * b2)
    dof = x.size - 3
    res = y - X @ beta
    s2 = float(np.sum(w * res**2) / dof) if dof > 0 else math.nan
    cov = np.linalg.inv(M) * s2
    g = np.array([0.0, -1.0 / (2 * b2), b1 / (2 * b2**2)])
    sd = math.sqrt(max(float(g @ cov @ g), 0.0)) if dof > 0 else math.nan
    return float(x0), sd, float(math.sqrt(-1.0 / (2 * b2))), True


def _lobe(x: np.ndarray, a: np.ndarray, fraction: float) -> np.ndarray:
    """Indices (sorted by x) of the contiguous run around the maximum with amplitude >= fraction · max."""
    order = np.argsort(x)
    as_ = a[order]
    k = int(np.argmax(as_))
    thr = fraction * as_[k]
    lo = k
    while lo > 0 and as_[lo - 1] >= thr:
        lo -= 1
    hi = k
    while hi < as_.size - 1 and as_[hi + 1] >= thr:
        hi += 1
    return order[lo : hi + 1]


def _window_fit(x, a, centre, window):
    """Log-Gaussian fit to the samples within ±window of ``centre``, accepted if concave with its vertex inside
    the window; else the A²-weighted centroid of those samples. Returns (x0, sd, width, fitted)."""
    sel = (np.abs(x - centre) <= window + 1e-9) & (a > 0)
    x0, sd, width, good = _log_gauss_fit(x[sel], a[sel])
    if good and abs(x0 - centre) <= window:
        return x0, sd, width, True
    w = a[sel] ** 2
    if not np.sum(w) > 0:
        return float(centre), window / math.sqrt(3), window, False
    xc = float(np.sum(w * x[sel]) / np.sum(w))
    return xc, window / math.sqrt(3 * max(int(sel.sum()), 1)), window, False


def _coarse_centre(x, a, fraction, step):
    """Coarse peak: the Gaussian fit to the whole lobe (>= fraction · max; its centre of symmetry, right also for a
    near-field profile with a central dip) if its vertex lies within 2 steps of the maximum sample, else the fit
    to the maximum and its neighbours. Returns (x0, sd, width, fitted)."""
    k = int(np.argmax(a))
    idx = _lobe(x, a, fraction)
    x0, sd, width, good = _log_gauss_fit(x[idx], a[idx])
    if good and abs(x0 - x[k]) <= 2 * step:
        return x0, sd, width, True
    return _window_fit(x, a, float(x[k]), 1.5 * step)


def midplane_search(acquire: Callable[[float], float], span_mm: float | None = None, step_mm: float | None = None, *,
                    refine: bool = True, refine_points: int = 9, fit_fraction: float = 0.3,
                    max_extensions: int = 2, max_acquisitions: int = 80) -> MidplaneResult:
    """Elevational offset (mm, relative to the start) of maximum amplitude.

    1. coarse scan of ``acquire`` at offsets −span/2 … +span/2 in ``step_mm`` steps; if the maximum is at an end,
       the scan is extended by span/2 on that side (at most ``max_extensions`` times);
    2. a Gaussian (parabola in log-amplitude, weights A²) is fitted to the contiguous samples around the maximum
       with amplitude >= ``fit_fraction`` · max (its centre of symmetry, so a near-field profile with a dip at its
       centre still gives its middle); if its vertex is more than two steps from the maximum sample (an
       asymmetric or noisy lobe), the fit to the maximum and its neighbours is used instead;
    3. with ``refine``, ``refine_points`` more acquisitions across the top of the peak (± its half width at half
       maximum, one to two steps) and a fit to every sample there (the A²-weighted centroid if that fit is not
       concave or its vertex leaves the window).

    At most ``max_acquisitions`` calls of ``acquire``. ``ok`` False (offset NaN) when no amplitude was seen; the
    samples are returned either way. ``span_mm`` / ``step_mm`` default to the config's ``[midplane]`` values."""
    defaults = MidplaneConfig()
    span_mm = defaults.span_mm if span_mm is None else span_mm
    step_mm = defaults.step_mm if step_mm is None else step_mm
    if not (span_mm > 0 and step_mm > 0 and step_mm <= span_mm):
        raise ValueError("midplane_search needs span_mm > 0 and 0 < step_mm <= span_mm")
    xs: list[float] = []
    amps: list[float] = []
    stages: list[int] = []

    def take(offsets, stage) -> bool:
        for o in offsets:
            if len(xs) >= max_acquisitions:
                return False
            v = float(acquire(float(o)))
            xs.append(float(o))
            amps.append(v if np.isfinite(v) and v > 0 else 0.0)
            stages.append(stage)
        return True

    def result(offset, sd, ok, width, msg):
        return MidplaneResult(offset, sd, ok, width, np.array(xs), np.array(amps), np.array(stages, int), msg)

    n = int(round(span_mm / step_mm))
    coarse = (np.arange(n + 1) - n / 2) * step_mm
    take(coarse, 0)
    lo, hi = coarse[0], coarse[-1]
    half = max(int(round(0.5 * span_mm / step_mm)), 1)
    for _ in range(max_extensions):  # the maximum at an end of the scan: extend on that side
        x, a = np.array(xs), np.array(amps)
        if not np.any(a > 0):
            new = np.concatenate([lo - step_mm * np.arange(half, 0, -1), hi + step_mm * np.arange(1, half + 1)])
        else:
            xm = x[np.argmax(a)]
            if xm <= lo + 1e-9:
                new = lo - step_mm * np.arange(1, half + 1)
            elif xm >= hi - 1e-9:
                new = hi + step_mm * np.arange(1, half + 1)
            else:
                break
        lo, hi = min(lo, new.min()), max(hi, new.max())
        if not take(new, 1):
            break
    x, a = np.array(xs), np.array(amps)
    if not np.any(a > 0):
        return result(math.nan, math.nan, False, math.nan, "no arrival at any offset of the scan")
    x0, sd, width, good = _coarse_centre(x, a, fit_fraction, step_mm)
    if refine:  # a finer scan across the top of the peak (± its half width at half maximum, 1-2 coarse steps)
        h = float(np.clip(width * math.sqrt(2 * math.log(2)) if good else step_mm, step_mm, 2 * step_mm))
        take(x0 + np.linspace(-h, h, max(refine_points, 3)), 2)
        x, a = np.array(xs), np.array(amps)
        x1, sd1, width1, good1 = _window_fit(x, a, x0, h)
        if good1 or not good:
            x0, sd, width, good = x1, sd1, width1, good1
    if not good:
        return result(x0, sd, True, width, "no concave fit at the peak: the amplitude-weighted centroid")
    if not np.isfinite(sd):
        sd = step_mm / math.sqrt(12)
    return result(x0, sd, True, width, "ok")


# ------------------------------------------------------------------------------------- elevation from amplitude
@dataclass
class ElevationEstimate:
    """|elevation| (mm) per acquisition (n,): ``abs_elevation_mm`` (NaN where the amplitude lies outside the
    model's main lobe, the profile is not monotonic there, or an input is unknown); ``sd_mm`` from the amplitude
    noise (NaN without ``amplitude_sd``); ``ratio`` measured / model in-plane amplitude."""

    abs_elevation_mm: np.ndarray
    sd_mm: np.ndarray
    ratio: np.ndarray


def elevation_from_amplitude(amplitude, lateral_mm, range_mm, model: Callable[[np.ndarray], np.ndarray], *,
                             amplitude_sd=None, z_max_mm: float = 4.0, n_grid: int = 161) -> ElevationEstimate:
    """|z| of linear-array acquisitions from their amplitude and a beam model.

    ``amplitude`` (n,) as :attr:`SegmentationResult.amplitude`; ``lateral_mm``, ``range_mm`` (n,) from the same
    acquisitions; ``model(points (m, 3) mm) -> (m,)`` the predicted amplitude with the same definition (RMS over
    the array's elements), e.g. built on ``envs.acoustics.amplitude_model`` in simulation or on a measured lens
    profile. The source lies on the circle of radius r about the array axis, at (lateral, sqrt(r² − z²), z); the
    estimate inverts A_meas / A_model(z = 0) = A_model(z) / A_model(0) on the main lobe (z from 0 to the first
    minimum). It is blind to the sign of z and only as good as the model's absolute scale (source strength,
    coupling, attenuation): docs/segmentation.md has the numbers."""
    amp = np.atleast_1d(np.asarray(amplitude, float))
    lat = np.broadcast_to(np.asarray(lateral_mm, float), amp.shape)
    rr = np.broadcast_to(np.asarray(range_mm, float), amp.shape)
    n = amp.size
    out, sd, ratio = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    good = np.isfinite(amp) & np.isfinite(lat) & np.isfinite(rr) & (rr > 0) & (amp > 0)
    if not np.any(good):
        return ElevationEstimate(out, sd, ratio)
    gi = np.flatnonzero(good)
    zmax = np.minimum(z_max_mm, 0.95 * rr[gi])
    zg = np.linspace(0.0, 1.0, n_grid)[None, :] * zmax[:, None]  # (m, G)
    pts = np.stack([np.broadcast_to(lat[gi, None], zg.shape), np.sqrt(rr[gi, None] ** 2 - zg**2), zg], axis=-1)
    model_amp = np.asarray(model(pts.reshape(-1, 3)), float).reshape(zg.shape)
    a0 = model_amp[:, 0]
    prof = model_amp / np.maximum(a0[:, None], 1e-300)
    rho = amp[gi] / np.maximum(a0, 1e-300)
    ratio[gi] = rho
    asd = None if amplitude_sd is None else np.broadcast_to(np.asarray(amplitude_sd, float), amp.shape)[gi]
    rising = np.diff(prof, axis=1) >= 0
    end = np.where(rising.any(axis=1), np.argmax(rising, axis=1), n_grid - 1)  # first minimum of the profile
    for j in range(gi.size):  # a 1-D inversion per acquisition on its own profile (n_grid points)
        m = int(end[j]) + 1
        if m < 3:  # not decreasing from the midplane (near field: a central dip) -> ambiguous
            continue
        p, z = prof[j, :m], zg[j, :m]
        if rho[j] >= 1.0:
            est = 0.0
        elif rho[j] < p[-1]:
            continue
        else:
            est = float(np.interp(rho[j], p[::-1], z[::-1]))
        out[gi[j]] = est
        if asd is not None:
            sr = asd[j] / max(a0[j], 1e-300)
            slope = float(abs(np.interp(est, z[1:], np.diff(p) / np.diff(z))))
            curv = float(abs(2 * (p[1] - 1.0) / (z[1] ** 2))) if z[1] > 0 else 0.0
            # near z = 0 the slope vanishes: second-order expansion sd ≈ sqrt(2 σ_ρ / |ρ''|)
            sd[gi[j]] = min(sr / max(slope, 1e-12), math.sqrt(2 * sr / max(curv, 1e-12)))
    return ElevationEstimate(out, sd, ratio)
