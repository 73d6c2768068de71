"""Observability, one mechanism for every estimator: the predicted SD of X (from the covariance an estimator
reports, or the Fisher information of the rows it uses; estimators._result) and the refusal, Unobservable with a
one-line reason, when that SD is above the configured limit (``CalibrationConfig.max_sd_rotation_deg``,
``max_sd_translation_mm``). ``inverse_information`` is also the Cramér-Rao bound's and the joint fit's inverse."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapcal.config import CalibrationConfig, NoiseModel
from mapcal.errors import Unobservable

from .model import NUISANCES, MeasurementSet, fisher_information, nuisance_jacobian, residuals
from .observations import Observations

#: eigenvalues of the (Jacobi-scaled) information below this fraction of the largest carry no information: their
#: directions get this fraction's inverse as variance (finite, far above any limit) instead of a LinAlgError
RANK_TOL = 1e-15


def inverse_information(info: np.ndarray) -> tuple[np.ndarray, bool]:
    """Covariance (k, k) = inverse of an information matrix (k, k), and whether it is rank-deficient.

    Inverted by eigen-decomposition after Jacobi scaling (the mm and rad columns differ by ~1e3); directions
    without information get a huge but finite variance, so that a predicted SD, not an exception, says so."""
    diag = np.diag(info)
    d = np.sqrt(np.where(diag > 0, diag, 1.0))  # a parameter with no information at all keeps its own scale
    lam, vec = np.linalg.eigh(info / d[:, None] / d[None, :])
    floor = RANK_TOL * max(lam[-1], 1e-300)
    deficient = bool(lam[0] <= floor)
    cov = (vec / np.maximum(lam, floor)) @ vec.T
    return cov / d[:, None] / d[None, :], deficient


@dataclass(frozen=True)
class PredictedSD:
    """SD of X's rotation (deg) and translation (mm) along their worst-determined directions (unit vectors,
    TCP frame), from the (6, 6) covariance of [rotation vector (rad), translation (mm)]."""

    rotation_deg: float
    translation_mm: float
    rotation_axis: np.ndarray
    translation_axis: np.ndarray

    @classmethod
    def from_covariance(cls, cov: np.ndarray) -> "PredictedSD":
        lr, vr = np.linalg.eigh(cov[:3, :3])
        lt, vt = np.linalg.eigh(cov[3:6, 3:6])
        return cls(float(np.degrees(np.sqrt(max(lr[-1], 0.0)))), float(np.sqrt(max(lt[-1], 0.0))), vr[:, -1], vt[:, -1])


def predicted_sd(cov: np.ndarray) -> PredictedSD:
    """The predicted SD of X from its (6, 6) covariance (or the (9, 9) one with the element, whose X block is used)."""
    return PredictedSD.from_covariance(np.asarray(cov)[:6, :6])


def fisher_covariance(obs: Observations, noise: NoiseModel, image_to_tcp: np.ndarray, element_mm) -> np.ndarray:
    """(6, 6) covariance bound of X (the element a nuisance parameter) from the Fisher information of ``obs`` under
    the noise model at the given X (mm) and element position (Base, mm), scaled by the reduced chi-square of the
    rows' residuals there (as the joint fit scales its covariance): what an estimator using these rows can at
    best reach, with the noise the rows show (a badly fitting X shows as a larger SD)."""
    ms = MeasurementSet.from_observations(obs, noise)
    element_mm = np.asarray(element_mm, float)
    res, _ = residuals(ms, image_to_tcp, element_mm)
    chi2 = float((res**2).sum()) / max(int((ms.weight > 0).sum()) - 9, 1)
    return inverse_information(fisher_information(ms, image_to_tcp, element_mm))[0][:6, :6] * max(chi2, 1e-300)


def _direction(v: np.ndarray) -> str:
    v = v * np.sign(v[np.argmax(np.abs(v))])
    return f"[{v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}]"


def _sd(value: float, unit: str) -> str:
    return f"{value:.3g}{unit}" if value < 1e4 else f"unbounded ({value:.1e}{unit})"


def require_observable(cov: np.ndarray, cfg: CalibrationConfig, method: str, why: str = "") -> PredictedSD:
    """Raise Unobservable (one line: which part of X, its predicted SD, the limit, the ``why`` hint) when the
    predicted SD from ``cov`` (6, 6) is above the configured limit; else return the predicted SD."""
    sd = predicted_sd(cov)
    parts = []
    if not sd.rotation_deg <= cfg.max_sd_rotation_deg:
        parts.append(f"rotation (predicted SD {_sd(sd.rotation_deg, '°')} about TCP axis {_direction(sd.rotation_axis)}, "
                     f"limit {cfg.max_sd_rotation_deg:g}°)")
    if not sd.translation_mm <= cfg.max_sd_translation_mm:
        parts.append(f"translation (predicted SD {_sd(sd.translation_mm, ' mm')} along TCP {_direction(sd.translation_axis)}, "
                     f"limit {cfg.max_sd_translation_mm:g} mm)")
    if parts:
        raise Unobservable(f"{method}: X's {' and '.join(parts)} {'is' if len(parts) == 1 else 'are'} not determined" + (f": {why}" if why else ""))
    return sd


_PARAMETERS = ("X's rotation x (TCP)", "X's rotation y (TCP)", "X's rotation z (TCP)", "X's translation x (TCP)", "X's translation y (TCP)",
               "X's translation z (TCP)", "the element's x", "the element's y", "the element's z")


def choose_nuisances(obs: Observations, cfg: CalibrationConfig, image_to_tcp, element_mm,
                     wavefront=()) -> tuple[tuple[int, ...], dict[int, str]]:
    """Which NUISANCES the joint fit estimates (``cfg.nuisance``), and for each one the data could hold, why.

    At the given X and element (the fit's start), the nuisances are tried in NUISANCES order: an ``auto`` one is
    estimated when, with it and those already chosen free, the Fisher information is not rank-deficient, its
    |correlation| with every other parameter is at most ``cfg.nuisance.max_correlation`` and X's predicted SD
    (scaled by the rows' reduced chi-square) still passes the observability gate. One the rows do not touch (no
    range rows: no linear-array offset) is not listed. ``wavefront``: pooled wavefront offsets
    (mapcal.calibration.wavefront), which the information includes as measurements of the offsets."""
    ms = MeasurementSet.from_observations(obs, cfg.noise)
    res, jac = residuals(ms, image_to_tcp, element_mm, jacobian=True)
    jac = np.concatenate([jac, nuisance_jacobian(ms, image_to_tcp, element_mm)], axis=2).reshape(-1, 9 + len(NUISANCES))
    chi2 = max(float((res**2).sum()) / max(int((ms.weight > 0).sum()) - 9, 1), 1e-300)
    # absolute units: the data rows' information scaled by their reduced chi-square (the noise model's scale), the
    # wavefront measurements' by their own SDs (absolute), used while the common offset is free
    jac = jac / np.sqrt(chi2)
    n_rows = jac.shape[0]
    if wavefront:  # d(measurement residual)/d nuisance (wavefront.pseudo_rows)
        rows = np.zeros((len(wavefront), 9 + len(NUISANCES)))
        rows[:, 9:] = [m.coefficients() / m.sd_mm for m in wavefront]
        jac = np.vstack([jac, rows])
    setting = {0: cfg.nuisance.range_offset, 1: cfg.nuisance.range_offset, 2: cfg.nuisance.range_scale}
    # a linear-array offset beyond the bi-plane rows' needs both kinds of rows
    both = bool(np.any(ms.uses_range) and np.any(~ms.uses_range))
    prior = {0: cfg.noise.range_offset_sd_mm, 1: 0.0, 2: cfg.noise.range_scale_sd}
    chosen, why = [], {}
    for k in range(len(NUISANCES)):
        if not np.any(jac[:, 9 + k]) or (k == 1 and not both):
            continue
        if setting[k] != "auto":
            why[k] = f"{'estimated' if setting[k] == 'estimate' else 'fixed'} as configured ({setting[k]!r})"
            if setting[k] == "estimate":
                chosen.append(k)
            continue
        if k != 1 and prior[k] == 0:
            why[k] = "fixed: known (its prior SD in calibration.noise is 0)"
            continue
        cols = np.r_[np.arange(9), 9 + np.asarray(chosen + [k], int)]
        j_k = jac[:, cols] if 0 in chosen + [k] else jac[:n_rows, cols]
        cov, deficient = inverse_information(j_k.T @ j_k)
        sd = np.sqrt(np.diag(cov))
        corr = np.abs(cov[-1, :-1]) / (sd[-1] * sd[:-1])
        worst = int(np.argmax(corr))
        other = _PARAMETERS[worst] if worst < 9 else NUISANCES[chosen[worst - 9]]
        x_sd = predicted_sd(cov)
        if deficient or corr[worst] > cfg.nuisance.max_correlation:
            why[k] = (f"fixed: not determined by these data (|correlation| {corr[worst]:.4f} with {other}, limit "
                      f"{cfg.nuisance.max_correlation:g}{'; information rank-deficient' if deficient else ''})")
        elif 0 < prior[k] <= sd[-1]:
            why[k] = (f"fixed: the data determine it (SD {sd[-1]:.3g}) no better than its prior SD "
                      f"{prior[k]:.3g}, which X's covariance includes")
        elif not (x_sd.rotation_deg <= cfg.max_sd_rotation_deg and x_sd.translation_mm <= cfg.max_sd_translation_mm):
            why[k] = (f"fixed: with it free X's predicted SD ({x_sd.rotation_deg:.3g}°, {x_sd.translation_mm:.3g} mm) "
                      "would fail the observability gate")
        else:
            chosen.append(k)
            why[k] = f"estimated: determined by these data (largest |correlation| {corr[worst]:.3f}, with {other})"
    return tuple(sorted(chosen)), why
