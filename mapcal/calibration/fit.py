"""What every estimator shares: the result type (``CalibrationResult``), the input checks, the joint
maximum-likelihood fit (``fit_joint``), the observability gate (``_result``) and the per-pose registration
(``registrable``, ``image_poses``). The estimators themselves and their registry are in estimators.py."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.config import CalibrationConfig, NoiseModel
from mapcal.errors import InputError
from mapcal.kinematics import fk_dh, fk_dh_perturbed

from .geometry import apply, covariance_to_flange, image_to_flange_mm
from .invariants import recover_rolls
from .model import NUISANCES, MeasurementSet, nuisance_jacobian, predict, residuals, update
from .observability import fisher_covariance, inverse_information, require_observable
from .observations import Observations, check_pure_translations
from .registration import pose_groups, register_partial, register_points, roll_from_midplane, roll_transform
from .wavefront import MIN_GROUPS, pseudo_rows

MIN_POSE_GROUPS = 3


@dataclass
class CalibrationResult:
    """image_to_tcp (4, 4) mm; element_in_base_mm (3,); covariance (6, 6) of [rotation vector (rad, TCP frame,
    left perturbation), translation (mm)] or None; residuals_mm (n, 3) per row and slot (NaN where unused)."""

    method: str
    image_to_tcp: np.ndarray
    element_in_base_mm: np.ndarray
    residuals_mm: np.ndarray
    n_acquisitions: int
    n_poses: int
    covariance: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    excluded: list[dict] = field(default_factory=list)  # rows the gross-error screen excluded (outliers.py)
    inlier: np.ndarray | None = None  # (n,) bool: the rows of residuals_mm the fit used (None: all)
    nuisance: list[dict] = field(default_factory=list)  # ml: each nuisance parameter's value, SD, and why

    @property
    def residual_rms_mm(self) -> float:
        """RMS residual (mm) over the rows the fit used (the excluded rows' residuals are in residuals_mm too)."""
        res = self.residuals_mm if self.inlier is None else self.residuals_mm[self.inlier]
        return float(np.sqrt(np.nanmean(res**2)))

    def to_json(self, tcp_offset=None) -> dict:
        """The calibration file (docs/formats.md "Calibration file"); ``tcp_offset`` (6,) m + rotvec, the setTcp
        pose of the TCP whose poses the rows hold, adds the ``tcp`` record (:func:`tcp_record`); None: unknown."""
        out = {
            "format": "mapcal.calibration/1",
            "image_to_tcp": self.image_to_tcp.tolist(),
            "method": self.method,
            "n_acquisitions": self.n_acquisitions,
            "n_poses": self.n_poses,
            "element_in_base_mm": self.element_in_base_mm.tolist(),
            "residual_rms_mm": self.residual_rms_mm,
        }
        if self.covariance is not None:
            out["covariance"] = self.covariance.tolist()
            sd = np.sqrt(np.diag(self.covariance))
            out["sd_rotation_deg"] = np.degrees(sd[:3]).tolist()
            out["sd_translation_mm"] = sd[3:].tolist()
        if self.inlier is not None:
            out["n_excluded"] = len(self.excluded)
            out["excluded"] = self.excluded
        if self.nuisance:
            out["nuisance"] = self.nuisance
        if self.notes:
            out["notes"] = self.notes
        if tcp_offset is not None:
            out["tcp"] = tcp_record(self.image_to_tcp, self.covariance, tcp_offset)
        return out


def tcp_record(image_to_tcp: np.ndarray, covariance: np.ndarray | None, tcp_offset) -> dict:
    """The TCP X is stated relative to: ``frame`` "flange" (a zero TCP offset) or "tcp", the ``tcp_offset`` (m,
    rotvec, flange frame, ur_rtde setTcp), and X in the flange frame (``image_to_flange``, 4x4 mm, and its
    ``covariance_flange`` when X has a covariance)."""
    offset = [float(v) for v in tcp_offset]
    out = {"frame": "tcp" if any(offset) else "flange", "tcp_offset": offset,
           "image_to_flange": image_to_flange_mm(image_to_tcp, offset).tolist()}
    if covariance is not None:
        out["covariance_flange"] = covariance_to_flange(covariance, offset).tolist()
    return out


# ------------------------------------------------------------------------------------------------ checks
def check_observations(obs: Observations, cfg: CalibrationConfig) -> None:
    """Raise InputError for input that no estimator can calibrate from, naming the problem."""
    check_pure_translations(obs, cfg.pure_translation_tol_deg)
    n_groups = len(obs.group_ids())
    if n_groups < MIN_POSE_GROUPS:
        raise InputError(f"{n_groups} pose group(s); calibration needs at least {MIN_POSE_GROUPS} probe orientations")
    if obs.is_linear and not obs.full.any():
        raise InputError(
            "linear-array table without a midplane row: X's rotation about the array (image x) axis is "
            "unobservable; add the midplane acquisition (elevation_mm = 0, axial_mm = range_mm)"
        )
    groups = pose_groups(obs)
    rot = Rotation.from_matrix(groups.tcp_to_base[:, :3, :3])
    rel = (rot[0].inv() * rot).as_rotvec()  # relative rotations, TCP frame of group 0
    sv = np.linalg.svd(rel, compute_uv=False)
    if sv[0] < np.radians(0.5):
        raise InputError(
            "all pose groups have the same orientation: X's translation is unobservable; rotate the probe "
            "between pose groups (about at least two axes)"
        )
    if sv[1] < 0.02 * sv[0]:
        axis = np.linalg.svd(rel)[2][0]
        raise InputError(
            "degenerate motion: every rotation is about one axis (TCP frame direction "
            f"[{axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f}]), so X's translation along that axis is unobservable; "
            "add rotations about a second axis"
        )


# ------------------------------------------------------------------------------------------ joint fit
@dataclass
class JointFit:
    """A joint ML fit: X (4, 4) mm, the element c (3,) mm, the NUISANCES' values (3,) (0 where not estimated), the
    (9 + k, 9 + k) covariance of [delta, t_X, c, the estimated nuisances in NUISANCES order] and the reduced
    chi-square."""

    x: np.ndarray
    c: np.ndarray
    nuisance: np.ndarray
    cov: np.ndarray
    chi2: float


def fit_joint(obs: Observations, noise: NoiseModel, image_to_tcp: np.ndarray, element_mm: np.ndarray,
              **options) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """:func:`fit_joint_nuisance` without nuisances: X, c, the (9, 9) covariance and the reduced chi-square."""
    fit = fit_joint_nuisance(obs, noise, image_to_tcp, element_mm, **options)
    return fit.x, fit.c, fit.cov, fit.chi2


def fit_joint_nuisance(
    obs: Observations,
    noise: NoiseModel,
    image_to_tcp: np.ndarray,
    element_mm: np.ndarray,
    *,
    nuisance: tuple[int, ...] = (),
    robust_loss: str = "linear",
    robust_scale: float = 3.0,
    fix_x: bool = False,
    max_iterations: int = 100,
    group_inflation: bool = False,
    wavefront: tuple = (),
) -> JointFit:
    """Levenberg-Marquardt on the whitened measurement model (model.py), from the given start (nuisances from 0).

    ``nuisance``: indices into model.NUISANCES estimated with X and c. The covariance is the inverse information
    (from the noise model, scaled by the reduced chi-square). With ``noise.range_scale_sd`` (range scale not
    estimated) and ``noise.range_offset_sd_mm`` (offsets not estimated) it also holds what an unknown common scale or
    offset of the ranges and axial positions does to the fit (consider parameters: :func:`consider_covariance`).
    ``robust_loss`` reweights residuals (IRLS) beyond ``robust_scale`` sigmas; the covariance is then the
    M-estimator sandwich with the weights the fit converged to (an outlier counts as much as its weight) and the
    chi-square is weighted by them. ``fix_x`` fits only c (and the nuisances). ``group_inflation``: the noise part
    of the covariance is inflated wherever the residuals scatter more between pose groups than the rows'
    independence predicts (:func:`group_inflation_covariance`). ``wavefront``: pooled wavefront offsets
    (mapcal.calibration.wavefront.measurements), fitted as measurements of the free offset nuisances (one extra row
    of residuals). A direction the data leave free gets a huge
    variance (observability.inverse_information), which the estimators' observability gate refuses.
    """
    ms = MeasurementSet.from_observations(obs, noise)
    nuisance = tuple(sorted(nuisance))
    free = np.r_[np.arange(6 if fix_x else 0, 9), 9 + np.asarray(nuisance, int)].astype(int)
    x, c, nu = image_to_tcp.copy(), np.asarray(element_mm, dtype=float).copy(), np.zeros(len(NUISANCES))

    def weights(res):
        if robust_loss == "linear":
            return np.ones_like(res)
        z = np.abs(res) / robust_scale
        if robust_loss == "huber":
            return np.where(z <= 1, 1.0, 1.0 / np.maximum(z, 1e-12))
        if robust_loss == "soft_l1":
            return 1.0 / np.sqrt(1 + z**2)
        if robust_loss == "cauchy":
            return 1.0 / (1 + z**2)
        raise ValueError(f"unknown robust loss {robust_loss!r}")

    def robust_cost(res):
        z2 = (res / robust_scale) ** 2
        rho = {
            "linear": z2,
            "huber": np.where(z2 <= 1, z2, 2 * np.sqrt(z2) - 1),
            "soft_l1": 2 * (np.sqrt(1 + z2) - 1),
            "cauchy": np.log1p(z2),
        }[robust_loss]
        return float(rho.sum())

    wf_value, wf_inverse_sd, wf_coef = pseudo_rows(wavefront, nuisance)
    extra = len(wf_value) > 0  # one extra row: slot k the k-th wavefront measurement (at most 2 <= 3 slots)
    used = ms.weight > 0
    if extra:
        used = np.vstack([used, np.arange(3) < len(wf_value)])

    def data_chi2(res) -> float:
        """The data rows' reduced chi-square (their robust weights; the wavefront row left out)."""
        w = np.where(ms.weight > 0, weights(res[:len(ms.weight)]), 0.0)
        return max(float((w * res[:len(ms.weight)] ** 2).sum()) / max(float(w.sum()) - len(free), 1.0), 1e-300)

    # The wavefront row's SD is absolute; the data rows are whitened by the noise model, whose scale the covariance
    # takes from their reduced chi-square. The row is whitened in the data's units (weight sqrt(chi2_data) / sd),
    # so that after that scaling its variance is its own: weighted 1 / sd it would count 1 / chi2_data times too
    # much (the default noise model, 0.5 mm, is ~5x the segmentation's scatter: chi2_data ~ 0.03).
    wf_weight = wf_inverse_sd.copy()

    def evaluate(x, c, nu):
        res, jac = residuals(ms, x, c, jacobian=True, nuisance=nu if nuisance else None)
        if nuisance:
            jac = np.concatenate([jac, nuisance_jacobian(ms, x, c)], axis=2)
        if extra:
            row, row_jac = np.zeros((1, 3)), np.zeros((1, 3, jac.shape[2]))
            k = len(wf_value)
            row[0, :k] = wf_weight * (wf_coef @ nu - wf_value)
            row_jac[0, :k, 9:] = wf_weight[:, None] * wf_coef
            res, jac = np.vstack([res, row]), np.concatenate([jac, row_jac])
        return res, jac

    def extend(derivative, wavefront_part=None):
        """A consider derivative (n, 3[, m]) with the extra row: ``wavefront_part`` (k[, m]) or zeros."""
        if not extra:
            return derivative
        row = np.zeros((1, *derivative.shape[1:]))
        if wavefront_part is not None:
            row[0, :len(wf_value)] = wavefront_part
        return np.concatenate([derivative, row])

    def levenberg_marquardt(x, c, nu):
        lam = 1e-6
        res, jac = evaluate(x, c, nu)
        cost = robust_cost(res)
        for _ in range(max_iterations):
            w = np.sqrt(weights(res))
            j = (jac * w[..., None]).reshape(-1, jac.shape[2])[:, free]
            r = (res * w).ravel()
            h, g = j.T @ j, j.T @ r
            damp = lam * np.diag(np.maximum(np.diag(h), 1e-12))
            try:
                delta = -np.linalg.solve(h + damp, g)
            except np.linalg.LinAlgError:
                raise InputError("the calibration is unobservable from this pose set (singular normal equations)") from None
            step = np.zeros(9 + len(NUISANCES))
            step[free] = delta
            x_new, c_new = update(x, c, step[:9])
            nu_new = nu + step[9:]
            res_new, jac_new = evaluate(x_new, c_new, nu_new)
            cost_new = robust_cost(res_new)
            if cost_new <= cost:
                x, c, nu, res, jac = x_new, c_new, nu_new, res_new, jac_new
                converged = cost - cost_new <= 1e-12 * max(cost, 1e-30) or np.abs(step).max() < 1e-12
                cost = cost_new
                lam = max(lam * 0.2, 1e-12)
                if converged:
                    break
            else:
                lam *= 10.0
                if lam > 1e12:
                    break
        return x, c, nu, res, jac

    if extra:  # the data's chi-square at the start, then at the solution until the row's weight settles
        wf_weight = wf_inverse_sd * np.sqrt(data_chi2(evaluate(x, c, nu)[0]))
    x, c, nu, res, jac = levenberg_marquardt(x, c, nu)
    for _ in range(4 if extra else 0):
        settled = wf_inverse_sd * np.sqrt(data_chi2(res))
        if np.allclose(settled, wf_weight, rtol=0.02):
            break
        wf_weight = settled
        x, c, nu, res, jac = levenberg_marquardt(x, c, nu)
    w = np.where(used, weights(res), 0.0).ravel()  # the weights the fit converged to (1: linear loss)
    j = jac.reshape(-1, jac.shape[2])[:, free]
    n_used = int(used.sum())
    chi2 = data_chi2(res) if extra else float((w * res.ravel() ** 2).sum() / max(float(w.sum()) - j.shape[1], 1.0))
    size = 9 + len(nuisance)
    keep = np.r_[np.arange(9), 9 + np.asarray(nuisance, int)].astype(int)  # rows of the returned covariance
    at = np.searchsorted(keep, free)  # where the free parameters sit in it
    cov = np.zeros((size, size))
    h_inv = inverse_information((j * w[:, None]).T @ j)[0]
    if robust_loss == "linear":
        cov[np.ix_(at, at)] = h_inv * max(chi2, 1e-300)
    else:  # M-estimator sandwich: H^-1 (sum (w r)^2 J^T J) H^-1, H = J^T W J; outliers count by their weight
        meat = (j * ((w * res.ravel()) ** 2)[:, None]).T @ j
        cov[np.ix_(at, at)] = h_inv @ meat @ h_inv * n_used / max(n_used - j.shape[1], 1)
    if group_inflation:
        groups = np.where(obs.midplane, -1, obs.pose)
        groups = np.r_[groups, min(groups.min(initial=0), -1) - 1] if extra else groups  # the extra row its own group
        cov[np.ix_(at, at)] += group_inflation_covariance(j, w * res.ravel(), h_inv, groups, cov[np.ix_(at, at)])
    if noise.range_scale_sd > 0 and 2 not in nuisance:
        cov[np.ix_(at, at)] += consider_covariance(j, w, h_inv, extend(range_scale_derivative(ms, x, c),
                                                                       -wf_weight * wf_coef[:, 2]),
                                                   noise.range_scale_sd)
    if noise.range_offset_sd_mm > 0 and 0 not in nuisance:  # an unknown system delay: the common offset
        cov[np.ix_(at, at)] += consider_covariance(j, w, h_inv, extend(nuisance_jacobian(ms, x, c)[..., 0],
                                                                       -wf_weight * wf_coef[:, 0]),
                                                   noise.range_offset_sd_mm)
    if noise.biplane_roll_sd_deg > 0:  # the second array's placement: one unknown roll of every 3-D row
        cov[np.ix_(at, at)] += consider_covariance(j, w, h_inv, extend(biplane_roll_derivative(ms, x, c)),
                                                   np.deg2rad(noise.biplane_roll_sd_deg))
    if has_kinematics(obs, noise):  # the arm's DH residual: the same unknown error at every pose
        derivative, sd = kinematic_derivative(obs, ms, x, c, noise)
        cov[np.ix_(at, at)] += consider_covariance(j, w, h_inv, extend(derivative), sd)
    return JointFit(x, c, nu, cov, chi2)


def group_inflation_covariance(jac: np.ndarray, wres: np.ndarray, h_inv: np.ndarray, groups: np.ndarray,
                               cov_noise: np.ndarray, min_groups: int = MIN_GROUPS) -> np.ndarray:
    """(k, k) positive semi-definite addition to the noise covariance ``cov_noise`` (k, k): the part of the
    cluster-robust covariance by pose group, H⁻¹ (Σ_g s_g s_gᵀ) H⁻¹ · G/(G−1) with s_g = Σ_{rows of g} Jᵀ w r, that
    exceeds ``cov_noise`` (its positive eigen-directions). An error the acquisitions of one pose group share (one
    probe orientation: a localisation bias that depends on how the element faces the arrays) averages over groups,
    not rows; the independent-row covariance then is too small in the directions it pulls, and this adds what the
    residuals show. jac (3n, k) whitened Jacobian, wres (3n,) weighted whitened residuals, groups (n,) a label per
    row (the midplane rows one group). Zero with fewer than ``min_groups`` groups: a cluster-robust estimate from a
    few groups is noise (a 32-acquisition grid of 8 orientations and its midplane row, 9 groups: the worst rotation
    SD inflated from 0.95° to 1.33°, past the 1° observability gate)."""
    label, inverse = np.unique(groups, return_inverse=True)
    if label.size < min_groups:
        return np.zeros_like(cov_noise)
    k = jac.shape[1]
    scores = np.zeros((label.size, k))
    np.add.at(scores, np.repeat(inverse, 3), jac * wres[:, None])
    cluster = h_inv @ (scores.T @ scores) @ h_inv * label.size / (label.size - 1)
    value, vector = np.linalg.eigh(cluster - cov_noise)
    return (vector * np.maximum(value, 0.0)) @ vector.T


def has_kinematics(obs: Observations, noise: NoiseModel) -> bool:
    """True when X's covariance includes the arm's kinematic error: a DH prior SD is set and every row has its
    joint readings."""
    return (noise.kinematic_dh_sd_m > 0 or noise.kinematic_dh_sd_rad > 0) and obs.q is not None \
        and bool(np.isfinite(obs.q).all())


#: the DH error's parameters per joint, in mapcal.kinematics.fk_dh_perturbed's order, and whether each is an angle
DH_PARAMETERS = ("theta_rad", "d_m", "a_m", "alpha_rad")
_DH_IS_ANGLE = np.array([True, False, False, True])


def kinematic_derivative(obs: Observations, ms: MeasurementSet, x, c, noise: NoiseModel,
                         step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3, 24) d(whitened residual)/d(DH error) at every row's joint readings ``obs.q``, and the (24,) prior SDs
    (noise.kinematic_dh_sd_rad / _m), parameters ordered joint-major as DH_PARAMETERS. An error δ moves the true TCP
    to Δ(q, δ)·B with Δ = fk_dh_perturbed(q, δ)·fk_dh(q)⁻¹ (Base frame; the TCP offset cancels), so the measurement is
    the model at ΔB and the residual moves by -(res(ΔB) - res(B)): forward differences of ``step`` (m or rad),
    batched over the 24 parameters."""
    n = len(obs)
    delta = (np.eye(24) * step).reshape(24, 1, 6, 4)
    error = fk_dh_perturbed(obs.q[None], obs.robot, delta) @ np.linalg.inv(fk_dh(obs.q, obs.robot))  # (24, n, 4, 4) m
    error[..., :3, 3] *= 1e3
    moved = error @ obs.tcp_to_base_mm  # (24, n, 4, 4) mm
    big = MeasurementSet(np.tile(ms.value, (24, 1)), np.tile(ms.weight, (24, 1)), np.tile(ms.uses_range, 24),
                         moved[..., :3, :3].reshape(-1, 3, 3), moved[..., :3, 3].reshape(-1, 3))  # 24 copies, moved
    res0, _ = residuals(ms, x, c)
    res1, _ = residuals(big, x, c)
    derivative = -(res1.reshape(24, n, 3) - res0) / step
    sd = np.where(np.tile(_DH_IS_ANGLE, 6), noise.kinematic_dh_sd_rad, noise.kinematic_dh_sd_m)
    return np.moveaxis(derivative, 0, -1), sd


def consider_covariance(jac_w: np.ndarray, w: np.ndarray, h_inv: np.ndarray, derivative: np.ndarray,
                        sd) -> np.ndarray:
    """Covariance (k, k) of the fitted parameters caused by unknown parameters u ~ N(0, diag(sd²)) that are not
    estimated (consider parameters): S diag(sd²) S^T with the solution's sensitivity S = d(theta)/du = -H^-1 J^T W
    dr/du (H^-1 the inverse information, J the whitened Jacobian (3n, k), W the weights (3n,), ``derivative`` dr/du
    (n, 3) for one parameter or (n, 3, m) for m; ``sd`` a scalar or (m,))."""
    d = derivative.reshape(jac_w.shape[0], -1)
    sens = -h_inv @ (jac_w * w[:, None]).T @ d * np.asarray(sd, dtype=float)
    return sens @ sens.T


def range_scale_derivative(ms: MeasurementSet, x, c) -> np.ndarray:
    """(n, 3) d(whitened residual)/ds for a common scale (1 + s) of the slot-1 measurements (range, axial): a
    measurement (1 + s)·model moves its residual by -w·model·ds; 0 in the other slots."""
    p, _ = predict(ms, x, c)
    model = np.where(ms.uses_range, np.hypot(p[:, 1], p[:, 2]), p[:, 1])
    dr_ds = np.zeros_like(ms.weight)
    dr_ds[:, 1] = -ms.weight[:, 1] * model
    return dr_ds


def biplane_roll_derivative(ms: MeasurementSet, x, c) -> np.ndarray:
    """(n, 3) d(whitened residual)/dε for one unknown rotation ε (rad) of every bi-plane row's measured (axial,
    elevation) about the image lateral axis: measured (y, z) → (y − ε z, z + ε y), so the residual (model minus
    measurement) moves by w·(z, −y) (the model's y, z); 0 on the linear-array and midplane rows."""
    p, _ = predict(ms, x, c)
    threed = ~ms.uses_range
    d = np.zeros_like(ms.weight)
    d[threed, 1] = ms.weight[threed, 1] * p[threed, 2]
    d[threed, 2] = -ms.weight[threed, 2] * p[threed, 1]
    return d


def unwhitened_residuals(obs: Observations, noise: NoiseModel, x, c, nuisance=None) -> np.ndarray:
    """Residuals (n, 3) in mm (model minus measurement), NaN in unused slots; ``nuisance`` (3,) as in model.residuals."""
    ms = MeasurementSet.from_observations(obs, noise)
    res, _ = residuals(ms, x, c, nuisance=nuisance)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ms.weight > 0, res / ms.weight, np.nan)


def fit_element(obs: Observations, noise: NoiseModel, image_to_tcp: np.ndarray) -> np.ndarray:
    """The element position (Base, mm) that best fits the rows given X (linear start, then the model)."""
    b = obs.tcp_to_base_mm
    full = obs.full
    p = np.where(full[:, None], obs.image_mm, np.column_stack([obs.image_mm[:, 0], obs.range_mm, np.zeros(len(obs))]))
    start = apply(b @ image_to_tcp, p).mean(axis=0)
    _, c, _, _ = fit_joint(obs, noise, image_to_tcp, start, fix_x=True)
    return c


def _departure(rows: Observations, cfg: CalibrationConfig, x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(6,) [rotation vector (rad, TCP frame), translation (mm)] of X relative to the joint ML fit of ``rows``
    started at X itself (what those rows say X is; zero if that fit fails)."""
    try:
        best, _, _, _ = fit_joint(rows, cfg.noise, x, c, robust_loss=cfg.robust_loss, robust_scale=cfg.robust_scale)
    except InputError:
        return np.zeros(6)
    return np.concatenate([Rotation.from_matrix(x[:3, :3] @ best[:3, :3].T).as_rotvec(), x[:3, 3] - best[:3, 3]])


def _result(method, obs, cfg, x, c=None, cov=None, notes=(), *, used=None, why=""):
    """The result of an estimator, or Unobservable when the predicted SD of X is above the configured limit.

    ``cov`` (6, 6) is the estimator's own covariance of X. Without one (an estimator that is not efficient) the
    prediction is its mean squared error to first order: the Fisher bound of the rows it used (``used``, default
    all of ``obs``; observability.fisher_covariance) plus ``d d^T``, d its departure from the joint ML fit of those
    rows started at its own X (what the data say X is). ``why`` is the refusal's hint."""
    c = fit_element(obs, cfg.noise, x) if c is None else c
    if cov is None:
        rows = obs if used is None else used
        d = _departure(rows, cfg, x, c)
        cov = fisher_covariance(rows, cfg.noise, x, c) + np.outer(d, d)
        rot_deg, t_mm = np.degrees(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]))
        notes = [*notes, "covariance: Cramér-Rao bound of the rows this estimator uses (scaled by their reduced "
                 f"chi-square at its X) plus its departure from their joint fit ({rot_deg:.3g}°, {t_mm:.3g} mm)"]
        why = why or f"its X is {rot_deg:.2g}° and {t_mm:.2g} mm from the joint fit of the rows it uses (ml)"
    require_observable(cov, cfg, method, why)
    return CalibrationResult(
        method, x, c, unwhitened_residuals(obs, cfg.noise, x, c), len(obs), len(obs.group_ids()), cov, list(notes)
    )


# ----------------------------------------------------------------------------------- pose recovery
def registrable(obs: Observations) -> Observations:
    """The pose groups that per-pose registration can use: at least 3 rows with non-collinear phantom points
    (bi-plane) or 4 with non-coplanar ones (linear array or mixed). Groups where acquisitions found no
    element are dropped here; the joint ML fit uses every row regardless. InputError if fewer than 3 remain."""
    g = pose_groups(obs)
    centred = np.where(g.mask[..., None], g.phantom_mm - g.phantom_mm.sum(1, keepdims=True) / g.mask.sum(1)[:, None, None], 0.0)
    sv = np.linalg.svd(centred, compute_uv=False)
    sv = np.pad(sv, ((0, 0), (0, 3 - sv.shape[1])))  # groups of 1 or 2 points: the missing values are 0
    count = g.mask.sum(axis=1)
    if obs.is_linear:
        ok = (count >= 4) & (sv[:, 2] > 1e-3 * np.maximum(sv[:, 0], 1e-12))
    else:
        ok = (count >= 3) & (sv[:, 1] > 1e-3 * np.maximum(sv[:, 0], 1e-12))
    keep = g.ids[ok]
    sub = obs.select_poses(keep)
    if len(keep) < MIN_POSE_GROUPS or (sub.is_linear and not sub.full.any()):
        raise InputError(
            f"only {len(keep)} of {len(g.ids)} pose groups have enough acquisitions for per-pose registration "
            f"(3 non-collinear bi-plane or 4 non-coplanar linear-array points, one group with a 3-D row); "
            "use the joint fit (--method ml), which needs no per-pose registration"
        )
    return sub


def image_poses(obs: Observations, cfg: CalibrationConfig, pairing: str = "star"):
    """Full image poses per pose group: (groups, image_to_phantom (G, 4, 4) mm).

    Bi-plane: Arun registration of each group. Linear array (or mixed): partial registration, the roll of the
    midplane group from its midplane rows (``_midplane_roll``), every other roll from screw invariants
    (``pairing`` "star" or the paper's "chain"). Only the ``registrable`` groups are used.
    """
    obs = registrable(obs)
    g = pose_groups(obs)
    weights = g.mask.astype(float)
    if not obs.is_linear:
        return g, register_points(g.take(obs.image_mm), g.phantom_mm, weights, ids=g.ids)
    partial, _ = register_partial(
        g.take(obs.image_mm[:, 0]), g.take(obs.range_mm), g.phantom_mm, weights,
        sigma_lateral_mm=cfg.noise.lateral_mm, sigma_range_mm=cfg.noise.range_mm, ids=g.ids,
    )
    ref, ref_roll = _midplane_roll(obs, g, partial)
    rolls = recover_rolls(partial, g.tcp_to_base, ref, ref_roll, pairing=pairing)
    return g, partial @ roll_transform(rolls)


def _midplane_roll(obs: Observations, g, partial: np.ndarray) -> tuple[int, float]:
    """The reference group and the roll (rad) its 3-D rows give its partial pose (paper eq. 23): the group with
    the most midplane rows; without a midplane row among ``g``'s groups (a mixed table, whose midplane group has
    too few rows to register), the first group with a bi-plane row."""
    rows = obs.midplane if obs.midplane.any() else obs.full
    mid = g.take(rows.astype(float), fill=0.0) > 0
    ref = int(np.argmax(mid.sum(axis=1))) if obs.midplane.any() else int(np.flatnonzero(mid.any(axis=1))[0])
    k = np.flatnonzero(mid[ref])
    roll = roll_from_midplane(np.repeat(partial[ref][None], len(k), 0), g.take(obs.image_mm)[ref, k], g.phantom_mm[ref, k])
    return ref, float(np.angle(np.exp(1j * roll).mean()))


# -------------------------------------------------------------------------------------------- methods
