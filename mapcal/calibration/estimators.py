"""Estimators of X = image_to_tcp (mm). Every estimator has one signature,
``estimator(obs: Observations, cfg: CalibrationConfig) -> CalibrationResult``, and is listed in ``METHODS``.

- ``ml``: joint maximum-likelihood fit of X and the element position to every acquisition (default);
- ``base-aligned``: closed form from the virtual phantom's Base-aligned axes;
- ``paper``: the paper's pipeline with eq. 14 as printed (per-pose registration, invariant roll recovery by
  consecutive pairs, Tsai-Lenz AX=XB over all pairs);
- ``paper-code``: the authors' published code (paper_code.py: rolls fitted jointly over all pose pairs, then
  their AX=XB least squares over all pairs), started from mapcal's star estimate;
- ``tsai``, ``park``, ``daniilidis``, ``horaud``, ``andreff``: per-pose registration (star invariant recovery
  for linear arrays), then that AX=XB solver over all pose pairs;
- ``bxp``: the paper's BXp baseline from the virtual point with the largest image spread (``bxp[k]``: point k;
  ``bxp_per_point`` gives every point).

Every estimator predicts the SD of X (its own covariance, or the Fisher bound of the rows it uses plus its
departure from their joint fit, ``_result``) and raises
``Unobservable`` with a one-line reason instead of returning X when that SD is above
``cfg.max_sd_rotation_deg`` / ``cfg.max_sd_translation_mm`` (observability.py).
"""

from __future__ import annotations

import re

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.config import CalibrationConfig, NoiseModel
from mapcal.errors import InputError, Unobservable

from .fit import (  # noqa: F401 (re-exported: callers import them from here)
    MIN_POSE_GROUPS, CalibrationResult, check_observations, fit_joint, fit_joint_nuisance, unwhitened_residuals, fit_element, _departure, _result, registrable, image_poses, _midplane_roll,
)
from . import wavefront
from .geometry import make_transform
from .handeye import METHODS as HANDEYE_METHODS  # the AX=XB solvers, named once in handeye.py
from .model import NUISANCES
from .observability import choose_nuisances, require_observable
from .observations import Observations, check_pure_translations
from .outliers import screen
from .paper_code import paper_code
from .registration import pose_groups, register_partial, register_points, roll_transform

def _base_aligned_solution(obs: Observations, cfg: CalibrationConfig):
    """X and c from the Base-aligned virtual phantom (closed form), from the ``registrable`` groups."""
    obs = registrable(obs)
    g = pose_groups(obs)
    rot_b = g.tcp_to_base[:, :3, :3]
    weights = g.mask.astype(float)
    if not obs.is_linear:
        a = register_points(g.take(obs.image_mm), g.phantom_mm, weights, ids=g.ids)
        rot_x = Rotation.from_matrix(np.swapaxes(rot_b, 1, 2) @ a[:, :3, :3]).mean().as_matrix()
    else:
        a, axis = register_partial(
            g.take(obs.image_mm[:, 0]), g.take(obs.range_mm), g.phantom_mm, weights,
            sigma_lateral_mm=cfg.noise.lateral_mm, sigma_range_mm=cfg.noise.range_mm, ids=g.ids,
        )
        x_axis = np.einsum("gji,gj->i", rot_b, axis)  # mean of R_B^T u over groups
        x_axis /= np.linalg.norm(x_axis)
        ref, roll = _midplane_roll(obs, g, a)
        a_ref = a[ref] @ roll_transform(roll)
        y_ref = rot_b[ref].T @ a_ref[:3, 1]
        y_axis = y_ref - (y_ref @ x_axis) * x_axis
        y_axis /= np.linalg.norm(y_axis)
        rot_x = np.column_stack([x_axis, y_axis, np.cross(x_axis, y_axis)])
    # translation: R_B t_X - c = A_t - t_B for every group (A* has the same translation as A)
    lhs = np.concatenate([rot_b, -np.broadcast_to(np.eye(3), rot_b.shape)], axis=2).reshape(-1, 6)
    rhs = (a[:, :3, 3] - g.tcp_to_base[:, :3, 3]).reshape(-1)
    sol = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return make_transform(rot_x, sol[:3]), sol[3:]


def base_aligned(obs: Observations, cfg: CalibrationConfig) -> CalibrationResult:
    """Closed form: X's rotation from R_A = R_B R_X averaged on SO(3), then a linear solve for t_X and c."""
    check_observations(obs, cfg)
    x, c = _base_aligned_solution(obs, cfg)
    return _result("base-aligned", obs, cfg, x, c, used=registrable(obs))


def ml_start(obs: Observations, cfg: CalibrationConfig) -> tuple[np.ndarray, np.ndarray]:
    """The joint ML's start (X (4, 4) mm, element (3,) mm in Base): the Base-aligned closed form, or with too few
    registrable groups the linear BXp closed form over every row."""
    try:
        return _base_aligned_solution(obs, cfg)
    except InputError:
        return _linear_closed_form(_as_in_plane(obs))


def joint_ml(obs: Observations, cfg: CalibrationConfig) -> CalibrationResult:
    """Joint maximum-likelihood fit of X and the element to every acquisition, with X's 6x6 covariance."""
    check_observations(obs, cfg)
    x0, c0 = ml_start(obs, cfg)
    notes, rows, inlier, excluded = [], obs, None, []
    if cfg.reject_outliers:  # the gross-error screen (outliers.py): robust fit, chi-square test, refit on the rest
        ge = screen(obs, cfg, x0, c0)
        inlier, excluded = ge.inlier, ge.records(obs)
        x0, c0 = ge.x, ge.c
        if excluded:
            rows = obs.subset(inlier)
            check_observations(rows, cfg)
        notes.append(f"gross-error screen: {len(excluded)} of {len(obs)} acquisitions excluded (chi-square test at "
                     f"alpha {cfg.outlier_alpha:g} in the data's robust scatter)")
    found = wavefront.measurements(rows, cfg.noise) if cfg.wavefront else ()
    free, why = choose_nuisances(rows, cfg, x0, c0, found)
    fit = fit_joint_nuisance(rows, cfg.noise, x0, c0, nuisance=free, robust_loss=cfg.robust_loss,
                             group_inflation=cfg.group_inflation, wavefront=found,
                             robust_scale=cfg.robust_scale)
    x, c, chi2 = fit.x, fit.c, fit.chi2
    notes.append(f"reduced chi-square {chi2:.3f} (1 when the noise model is right); covariance scaled by it")
    result = _result("ml", rows, cfg, x, c, fit.cov[:6, :6], notes)
    result.nuisance = _nuisance_records(fit, free, why, cfg, found)
    if free:
        result.residuals_mm = unwhitened_residuals(rows, cfg.noise, x, c, fit.nuisance)
    if inlier is not None:  # residuals of every row at the final X (the excluded rows' show how far off they are)
        result.residuals_mm = unwhitened_residuals(obs, cfg.noise, x, c, fit.nuisance)
        result.inlier, result.excluded = inlier, excluded
    return result


def _nuisance_records(fit, free: tuple[int, ...], why: dict[int, str], cfg: CalibrationConfig,
                      found=()) -> list[dict]:
    """The calibration file's entry per nuisance the data could hold: name, estimated or fixed, value and SD (a
    fixed one: 0 and its prior SD, which X's covariance includes as a consider parameter), why, and for the
    offsets the wavefront measurements the fit used (``wavefront``: mapcal.calibration.wavefront; only while the
    common offset is estimated)."""
    prior = {0: cfg.noise.range_offset_sd_mm, 1: 0.0, 2: cfg.noise.range_scale_sd}
    out = []
    for k, reason in why.items():
        if k in free:
            i = 9 + free.index(k)
            value, sd = float(fit.nuisance[k]), float(np.sqrt(fit.cov[i, i]))
        else:
            value, sd = 0.0, float(prior[k])
        record = {"name": NUISANCES[k], "estimated": k in free, "value": value, "sd": sd, "why": reason}
        if k < 2 and found and 0 in free:  # the measurements the fit used (wavefront.pseudo_rows)
            record["wavefront"] = [m.to_json() for m in found if m.coefficients()[k] != 0]
        out.append(record)
    return out


def _handeye_method(name: str, pairing: str = "star", label: str | None = None):
    def estimator(obs: Observations, cfg: CalibrationConfig) -> CalibrationResult:
        check_observations(obs, cfg)
        from . import handeye

        groups, a = image_poses(obs, cfg, pairing)
        x = handeye.solve_handeye_poses(groups.tcp_to_base, a, name, pairs="all")
        return _result(label or name, obs, cfg, x, used=registrable(obs))

    estimator.__name__ = label or name
    estimator.__doc__ = (
        "The paper's eq. 14 as printed (Zhang et al. 2018): rolls from consecutive pose pairs, then Tsai-Lenz."
        if pairing == "chain"
        else f"Per-pose registration (rolls from invariants), then {name} AX=XB over all pose pairs."
    )
    return estimator


def _as_in_plane(obs: Observations) -> Observations:
    """The paper's BXp assumption for linear-array rows: the point is in the midplane (elevation 0). Every row
    of the result is a 3-D row (none marked midplane: BXp's isotropic model uses axial, not range)."""
    image = obs.image_mm.copy()
    partial = ~obs.full
    image[partial, 1], image[partial, 2] = obs.range_mm[partial], 0.0
    return Observations.build(obs.pose, obs.point, obs.tcp_pose, image, obs.range_mm, np.zeros(len(obs), bool))


def _linear_closed_form(rows: Observations) -> tuple[np.ndarray, np.ndarray]:
    """X (mm) and c from ``R_B R_X p + R_B t_X - c = -t_B`` solved linearly in (vec R_X, t_X, c) over rows with
    3-D image points, then R_X projected onto SO(3) and t_X, c solved again."""
    b = rows.tcp_to_base_mm
    p, rb = rows.image_mm, b[:, :3, :3]
    ones = -np.broadcast_to(np.eye(3), rb.shape)
    lhs = np.concatenate([np.einsum("nij,nk->nijk", rb, p).reshape(len(p), 3, 9), rb, ones], axis=2).reshape(-1, 15)
    sol = np.linalg.lstsq(lhs, -b[:, :3, 3].reshape(-1), rcond=None)[0]  # R_X row-major
    u, _, vt = np.linalg.svd(sol[:9].reshape(3, 3))
    rot = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    lhs_t = np.concatenate([rb, ones], axis=2).reshape(-1, 6)
    rhs_t = (-b[:, :3, 3] - np.einsum("nij,jk,nk->ni", rb, rot, p)).reshape(-1)
    t = np.linalg.lstsq(lhs_t, rhs_t, rcond=None)[0]
    return make_transform(rot, t[:3]), t[3:]


BXP_MIN_ROWS = 4


def bxp_rows(obs: Observations, point: int) -> Observations:
    """The rows BXp uses for one virtual point, all 3-D: its rows with a measured 3-D position (bi-plane and
    midplane rows) when it has at least ``BXP_MIN_ROWS``, else every row with linear-array rows taken as in-plane
    (the paper's assumption; where the point barely moves in the image, that assumption's elevation error alone
    turns X by many degrees)."""
    rows = obs.subset(obs.point == point)
    measured = rows.subset(rows.full)
    if len(measured) >= BXP_MIN_ROWS:
        return Observations.build(measured.pose, measured.point, measured.tcp_pose, measured.image_mm,
                                  measured.range_mm, np.zeros(len(measured), bool))
    return _as_in_plane(rows)


def image_spread_mm(rows: Observations) -> float:
    """RMS distance (mm) of the rows' image positions (n, 3) from their mean: how much the point moves in the
    image across pose groups, which is what determines X's rotation in BXp."""
    p = rows.image_mm
    return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))) if len(p) else 0.0


def _flipped_starts(x0: np.ndarray, centre_mm: np.ndarray) -> list[np.ndarray]:
    """``x0`` and ``x0`` turned by 180° about each image axis through ``centre_mm`` (the point's mean image
    position, which keeps its TCP position): where the point barely moves in the image, the linear start can
    land in the mirror minimum, and the refinement keeps the start with the smallest chi-square."""
    out = [x0]
    for axis in np.eye(3):
        rot = x0[:3, :3] @ Rotation.from_rotvec(np.pi * axis).as_matrix()
        out.append(make_transform(rot, x0[:3, 3] + x0[:3, :3] @ centre_mm - rot @ centre_mm))
    return out


def bxp_point(obs: Observations, cfg: CalibrationConfig, point: int) -> CalibrationResult:
    """BXp (paper eq. 1) from the acquisitions of one virtual point (``bxp_rows``): X and that point's Base position.

    Linear start (R_B R_X p + R_B t_X - c = -t_B is linear in vec R_X, t_X, c), projection onto SO(3), then the
    isotropic least-squares refinement, whose covariance (scaled by the residuals) is the predicted SD the
    observability gate checks. Unobservable when that SD is above the configured limit.
    """
    rows = bxp_rows(obs, point)
    if len(rows) < BXP_MIN_ROWS:
        raise InputError(f"virtual point {point} has {len(rows)} acquisitions; BXp needs at least {BXP_MIN_ROWS}")
    x0, c0 = _linear_closed_form(rows)
    iso = NoiseModel(lateral_mm=1.0, axial_mm=1.0, elevation_mm=1.0, range_mm=1.0, midplane_mm=1.0)
    x, c, cov, _ = min((fit_joint(rows, iso, start, c0) for start in _flipped_starts(x0, rows.image_mm.mean(axis=0))),
                       key=lambda fit: fit[3])
    cov = cov[:6, :6]
    mine = obs.point == point
    in_plane = 0 if (obs.full & mine).sum() >= BXP_MIN_ROWS else int((~obs.full & mine).sum())
    spread = image_spread_mm(rows)
    why = (f"virtual point {point} barely moves in the image across pose groups (RMS spread {spread:.2g} mm over "
           f"{len(rows)} rows; bxp takes the point with the largest spread, ml every point)")
    notes = [f"virtual point {point}: RMS image spread {spread:.3g} mm; covariance from its residuals"]
    if in_plane:  # the assumption's error is not in the residuals: add BXp's departure from the joint fit of its rows
        d = _departure(obs.subset(mine), cfg, x, c)
        cov = cov + np.outer(d, d)
        rot_deg, t_mm = np.degrees(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]))
        notes.append(f"linear-array rows taken as in-plane (paper assumption): {in_plane} of {len(rows)}; covariance "
                     f"plus the departure from the joint fit of the point's rows ({rot_deg:.3g}°, {t_mm:.3g} mm)")
        why = (f"virtual point {point}'s {in_plane} linear-array rows taken as in-plane put X {rot_deg:.2g}° and "
               f"{t_mm:.2g} mm from the joint fit of its rows (RMS image spread {spread:.2g} mm; ml uses every point)")
    name = f"bxp[{point}]"
    require_observable(cov, cfg, name, why)
    return CalibrationResult(
        name, x, c, unwhitened_residuals(rows, iso, x, c), len(rows), len(rows.group_ids()), cov, notes,
    )


def bxp_best_point(obs: Observations) -> int:
    """The virtual point with the largest image spread over the rows BXp would use (``image_spread_mm``)."""
    points = [int(k) for k in np.unique(obs.point)]
    spread = [image_spread_mm(r) if len(r := bxp_rows(obs, k)) >= BXP_MIN_ROWS else -1.0 for k in points]
    return points[int(np.argmax(spread))]


def bxp_per_point(obs: Observations, cfg: CalibrationConfig) -> dict[int, CalibrationResult | Unobservable]:
    """BXp for every virtual point: its result, or the Unobservable refusal."""
    check_pure_translations(obs, cfg.pure_translation_tol_deg)
    out = {}
    for k in np.unique(obs.point):
        try:
            out[int(k)] = bxp_point(obs, cfg, int(k))
        except Unobservable as exc:
            out[int(k)] = exc
    return out


def bxp(obs: Observations, cfg: CalibrationConfig) -> CalibrationResult:
    """The paper's BXp baseline from the virtual point with the largest image spread (``bxp[k]``: point k)."""
    check_pure_translations(obs, cfg.pure_translation_tol_deg)
    return bxp_point(obs, cfg, bxp_best_point(obs))


METHODS = {
    "ml": joint_ml,
    "base-aligned": base_aligned,
    "paper": _handeye_method("tsai", pairing="chain", label="paper"),
    "paper-code": paper_code,
    **{name: _handeye_method(name) for name in HANDEYE_METHODS},
    "bxp": bxp,
}
DEFAULT_METHOD = "ml"


def calibrate(obs: Observations, cfg: CalibrationConfig, method: str | None = None) -> CalibrationResult:
    """X by ``method`` (a METHODS name, or ``bxp[k]``: BXp from virtual point k). InputError for unusable input,
    Unobservable (an InputError) when the method's predicted SD of X is above the configured limit."""
    method = method or cfg.method
    if (m := re.fullmatch(r"bxp\[(\d+)\]", method)) is not None:
        check_pure_translations(obs, cfg.pure_translation_tol_deg)
        if int(m[1]) not in obs.point:
            raise InputError(f"{method}: the table has no virtual point {m[1]} (points {sorted(set(obs.point.tolist()))})")
        return bxp_point(obs, cfg, int(m[1]))
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    return METHODS[method](obs, cfg)
