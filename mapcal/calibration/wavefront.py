"""The wavefront offsets of a table's rows (mapcal.acoustics.wavefront) pooled into one measurement of each array's
range offset, which the joint ML fits as a measurement of its offset nuisances (docs/estimators.md "Nuisance
parameters": the common offset is otherwise X's axial translation in disguise)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapcal.config import NoiseModel

from .model import NUISANCES
from .observations import Observations

#: fewer rows with a wavefront offset than this: no measurement from that array
MIN_ROWS = 20
#: fewer pose groups than this: a between-group scatter is noise and is not used (here and in
#: fit.group_inflation_covariance)
MIN_GROUPS = 20
#: rows whose offset is this many robust SDs (their own SD times the rows' median pull) from the median are left out
OUTLIER_SIGMAS = 5.0


@dataclass(frozen=True)
class WavefrontMeasurement:
    """One array's pooled offset: ``array`` 0 the first (linear) array, 1 the second; ``value_mm`` the weighted mean
    of its rows' offsets and ``sd_mm`` its 1-σ (the larger of the rows' scatter and the scatter between pose groups,
    plus the channels' delay mismatch); ``scale_mm`` d value / d range_scale; ``n_rows`` rows pooled of
    ``n_candidates``; ``channel_sd_mm`` the part of sd_mm the channel mismatch causes."""

    array: int
    value_mm: float
    sd_mm: float
    scale_mm: float
    n_rows: int
    n_candidates: int
    channel_sd_mm: float

    def coefficients(self) -> np.ndarray:
        """(len(NUISANCES),) d value / d nuisance: the common offset, the linear array's own (first array only),
        the range scale."""
        return np.array([1.0, 1.0 if self.array == 0 else 0.0, self.scale_mm])

    def to_json(self) -> dict:
        return {"array": ["first (linear)", "second"][self.array], "value_mm": self.value_mm, "sd_mm": self.sd_mm,
                "channel_sd_mm": self.channel_sd_mm, "rows": self.n_rows, "candidates": self.n_candidates}


def measurements(obs: Observations, noise: NoiseModel) -> tuple[WavefrontMeasurement, ...]:
    """The pooled wavefront offset of each array whose rows carry at least MIN_ROWS of them (none for a table
    without them). The pool is the inverse-variance mean of the rows' offsets after leaving out those
    OUTLIER_SIGMAS robust SDs from the median; its variance the larger of (Σw)⁻¹·max(1, χ²/dof) and the cluster-
    robust variance by pose group, plus σ_ch²·|Σ w_k s_k|² / (Σw)² for the channels' delay mismatch
    σ_ch = ``noise.channel_delay_sd_mm`` with s_k the rows' sensitivities (m,) (an array whose rows lack them gives
    no measurement while σ_ch > 0)."""
    if obs.wavefront_mm is None:
        return ()
    out = []
    for a in range(2):
        value, sd, scale = obs.wavefront_mm[:, a].T
        cand = np.isfinite(value) & np.isfinite(sd) & (sd > 0) & np.isfinite(scale)
        if cand.sum() < MIN_ROWS:
            continue
        med = np.median(value[cand])
        pull = 1.4826 * np.median(np.abs(value[cand] - med) / sd[cand])
        keep = cand & (np.abs(value - med) <= OUTLIER_SIGMAS * max(pull, 1.0) * np.where(cand, sd, 1.0))
        w = np.where(keep, 1.0 / np.where(keep, sd, 1.0) ** 2, 0.0)
        total = w.sum()
        mean = float((w * np.where(keep, value, 0.0)).sum() / total)
        dev = np.where(keep, value - mean, 0.0)
        n = int(keep.sum())
        chi2 = float((w * dev**2).sum() / max(n - 1, 1))
        var = max(1.0, chi2) / total
        label, inverse = np.unique(obs.pose[keep], return_inverse=True)
        if label.size >= MIN_GROUPS:
            scores = np.zeros(label.size)
            np.add.at(scores, inverse, (w * dev)[keep])
            var = max(var, float((scores**2).sum()) / total**2 * label.size / (label.size - 1))
        var_ch = 0.0
        if noise.channel_delay_sd_mm > 0:
            sens = None if obs.wavefront_sensitivity is None else obs.wavefront_sensitivity[a]
            if sens is None:  # the mismatch's effect cannot be bounded: no measurement
                continue
            var_ch = noise.channel_delay_sd_mm**2 * float(np.sum((w[keep, None] * sens[keep]).sum(axis=0) ** 2)) / total**2
        out.append(WavefrontMeasurement(a, mean, float(np.sqrt(var + var_ch)),
                                        float((w * np.where(keep, scale, 0.0)).sum() / total), n, int(cand.sum()),
                                        float(np.sqrt(var_ch))))
    return tuple(out)


def pseudo_rows(found: tuple[WavefrontMeasurement, ...], free: tuple[int, ...]):
    """The measurements the fit uses with nuisances ``free`` (indices into NUISANCES): all of them when the common
    offset is free, none otherwise (a common offset taken as known, the arrays' difference is the positions' to
    determine: a wavefront offset would set the linear array's own against the known one). Returns (value (k,),
    weight (k,) = 1/sd, coefficients (k, len(NUISANCES)))."""
    use = list(found) if 0 in free else []
    if not use:
        return np.zeros(0), np.zeros(0), np.zeros((0, len(NUISANCES)))
    return (np.array([m.value_mm for m in use]), np.array([1.0 / m.sd_mm for m in use]),
            np.array([m.coefficients() for m in use]))
