"""The gross-error screen of the joint fit (docs/estimators.md, "Gross errors").

An acquisition whose localisation is grossly wrong (the segmenter took a later arrival, e.g. the post echo,
where the direct wave was lost) lands millimetres off the rigid virtual phantom that every other acquisition
agrees on. The screen finds such rows before the final fit and its covariance:

1. a robust M-estimate (Cauchy loss, IRLS) of X and the element from the closed-form start, first in the
   configured noise model's sigmas, then again in the scatter the data show: per measurement kind (lateral,
   axial, range, elevation, midplane) the robust scale 1.4826·MAD of its whitened residuals;
2. each row's statistic t = sum over its measured coordinates of (residual / scale)^2, which for a good row is
   chi-square with d = 2 (linear-array row) or 3 (bi-plane or midplane row) degrees of freedom; a row with
   t above the chi-square (1 - ``cfg.outlier_alpha``) quantile is excluded;
3. the plain ML fit (linear loss, the configured noise model) on the remaining rows, and again 2-3 with the
   residuals of that fit and the remaining rows' RMS per kind as the scales (their scatter, tails included: the
   bi-plane elevation's errors are heavy-tailed, and a MAD scale flagged good 3-D rows 0.1 mm off) until the set
   of excluded rows no longer changes.

Pure functions of the observations; no start from truth (the start is the caller's closed form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri  # the chi-square quantile without importing scipy.stats (1 s per process)

from mapcal.config import CalibrationConfig, NoiseModel

from .model import MeasurementSet, residuals
from .observations import Observations

#: measurement kinds whose scatter is estimated separately (slot-wise, see ``_kinds``)
KINDS = ("lateral_mm", "axial_mm", "range_mm", "elevation_mm", "midplane_mm")
MIN_ROWS_PER_KIND = 10  # fewer rows of a kind: its scale stays the noise model's (factor 1)
MAX_ROUNDS = 6
MAD_TO_SD = 1.4826
MIN_SCALE = 1e-3  # of the noise model's sigma: no measurement is more precise (noise-free data stay inliers)


@dataclass
class GrossErrors:
    """Outcome of the screen over n rows: ``inlier`` (n,) bool, ``statistic`` (n,) t, ``dof`` (n,) d,
    ``threshold`` (n,) the chi-square quantile each row was tested against, ``residual_mm`` (n, 3) at the fit the
    test used (NaN in unused slots), ``scale`` the data's scatter per kind as a factor on the noise model's sigma,
    ``x`` (4, 4) mm and ``c`` (3,) mm the inlier fit the screen ended on."""

    inlier: np.ndarray
    statistic: np.ndarray
    dof: np.ndarray
    threshold: np.ndarray
    residual_mm: np.ndarray
    scale: dict
    x: np.ndarray
    c: np.ndarray
    alpha: float

    @property
    def excluded(self) -> np.ndarray:
        return np.flatnonzero(~self.inlier)

    def records(self, obs: Observations) -> list[dict]:
        """One dict per excluded row: pose group, point, the row's statistic and residual, and the reason."""
        out = []
        for i in self.excluded:
            res = self.residual_mm[i]
            norm = float(np.sqrt(np.nansum(res**2)))
            out.append({
                "pose": int(obs.pose[i]), "point": int(obs.point[i]), "midplane": bool(obs.midplane[i]),
                "residual_mm": [None if np.isnan(v) else float(v) for v in res], "residual_norm_mm": norm,
                "statistic": float(self.statistic[i]), "dof": int(self.dof[i]), "threshold": float(self.threshold[i]),
                "reason": (f"{norm:.2f} mm off the rigid phantom the other acquisitions agree on: chi-square "
                           f"{self.statistic[i]:.3g} on {self.dof[i]} dof in the data's scatter, above the "
                           f"{1 - self.alpha:.4g} quantile {self.threshold[i]:.3g} (gross error, e.g. a later arrival "
                           "picked instead of the direct wave)"),
            })
        return out


def _kinds(ms: MeasurementSet, obs: Observations) -> np.ndarray:
    """(n, 3) index into KINDS of each residual slot, -1 where unused."""
    full, mid = obs.full, obs.midplane
    kind = np.full(ms.weight.shape, -1)
    kind[:, 0] = 0
    kind[:, 1] = np.where(ms.uses_range, 2, 1)
    kind[:, 2] = np.where(full, np.where(mid, 4, 3), -1)
    return np.where(ms.weight > 0, kind, -1)


def _scales(res: np.ndarray, kind: np.ndarray, rows: np.ndarray, robust: bool = True) -> np.ndarray:
    """(len(KINDS),) scale of the whitened residuals of each kind over ``rows`` (1 with too few): robust
    (1.4826·MAD, for rows that may hold gross errors) or their RMS (for rows already screened: the scatter they
    have, tails included; the bi-plane elevation's errors are heavy-tailed, RMS ~2x the MAD's estimate)."""
    out = np.ones(len(KINDS))
    for k in range(len(KINDS)):
        r = res[rows][kind[rows] == k]
        if r.size >= MIN_ROWS_PER_KIND:
            value = MAD_TO_SD * float(np.median(np.abs(r))) if robust else float(np.sqrt(np.mean(r**2)))
            out[k] = max(value, MIN_SCALE)
    return out


def _scaled(noise: NoiseModel, scale: np.ndarray) -> NoiseModel:
    return NoiseModel(**{name: getattr(noise, name) * float(s) for name, s in zip(KINDS, scale)})


def screen(obs: Observations, cfg: CalibrationConfig, x0: np.ndarray, c0: np.ndarray) -> GrossErrors:
    """The gross-error screen (module docstring) from the start X ``x0`` (mm) and element ``c0`` (Base, mm)."""
    from .fit import fit_joint  # noqa: PLC0415 (fit imports this module)

    noise = cfg.noise
    ms = MeasurementSet.from_observations(obs, noise)
    kind = _kinds(ms, obs)
    used = kind >= 0
    dof = used.sum(axis=1)
    threshold = chdtri(np.maximum(dof, 1), cfg.outlier_alpha)  # chi2.ppf(1 - alpha, dof)
    every = np.ones(len(obs), bool)

    # 1. robust start: Cauchy in the noise model's sigmas, then in the data's scatter
    x, c, _, _ = fit_joint(obs, noise, x0, c0, robust_loss="cauchy", robust_scale=cfg.robust_scale)
    res, _ = residuals(ms, x, c)
    scale = _scales(res, kind, every)
    x, c, _, _ = fit_joint(obs, _scaled(noise, scale), x, c, robust_loss="cauchy", robust_scale=cfg.robust_scale)
    inlier = every
    for round_ in range(MAX_ROUNDS):
        res, _ = residuals(ms, x, c)
        # first round: every row, the MAD (robust to a minority of gross errors); then the inliers' RMS
        scale = _scales(res, kind, inlier, robust=round_ == 0)
        z = np.where(used, res / scale[np.maximum(kind, 0)], 0.0)
        stat = (z**2).sum(axis=1)
        new = stat <= threshold
        if round_ > 0 and np.array_equal(new, inlier):
            break
        inlier = new
        # 3. the plain ML fit on the inliers, from the robust estimate
        x, c, _, _ = fit_joint(obs.subset(inlier), noise, x, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        res_mm = np.where(used, res / ms.weight, np.nan)
    return GrossErrors(inlier, stat, dof, threshold, res_mm, dict(zip(KINDS, scale.tolist())), x, c, cfg.outlier_alpha)
