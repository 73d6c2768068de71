"""What segmentation returns (per-array arrivals, the result of a chunk of acquisitions) and its CSV form
(``mapcal segment``'s output; the columns are documented with the file formats)."""

from __future__ import annotations

from dataclasses import dataclass
import csv
import io

import numpy as np

from mapcal.acoustics import arrivals
from mapcal.config import SegmentationConfig, load_config


CSV_COLUMNS = ("acq", "lateral_mm", "axial_mm", "elevation_mm", "range_mm", "amplitude", "snr_db", "ok")
EXTRA_COLUMNS = ("sd_lateral_mm", "sd_axial_mm", "sd_elevation_mm", "sd_range_mm", "n_elements", "snr2_db",
                 "quality", "competing_lateral_mm", "competing_range_mm")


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
    quality: np.ndarray | None = None  # (n_acq,) int flags, mapcal.acoustics.arrivals (COMPETING, CLIPPED, ...)
    competing_lateral_mm: np.ndarray | None = None  # the other arrival that fits a point source (coarse), or NaN
    competing_range_mm: np.ndarray | None = None
    pulse_check: object | None = None  # pulse_check.PulseCheck: does the configured pulse match the data?

    @property
    def n_acq(self) -> int:
        return int(self.ok.shape[0])

    def position_mm(self) -> np.ndarray:
        """(n_acq, 3) [lateral, axial, elevation]; NaN where not known."""
        return np.stack([self.lateral_mm, self.axial_mm, self.elevation_mm], axis=1)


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
