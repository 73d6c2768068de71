"""The closed-loop (adaptive) protocol (docs/protocol.md, "Adaptive protocol"): after the midplane search a few
warm-up pose groups planned from the CAD X; then, after every group, the joint ML fit of X and the element
(warm-started from the previous estimate, with the gross-error screen), and the next group chosen from a
candidate set by the gain in log det of X's information per second of predicted robot time, among candidates
the visibility model predicts visible with margin; stopped when X's predicted SD is below the target, the pose
budget is spent or no candidate is left.

Frames and units: TCP poses ur_rtde ``[x, y, z, rx, ry, rz]`` (m, rotation vector) in Base; 4x4 transforms mm;
image coordinates mm (x lateral, y axial, z elevation); X = image_to_tcp. Every decision is stored
(``decisions/NNNN.json``) before its group's first motion and the estimates after every group (``estimates.json``),
so that a resumed run replays the stored decisions, recomputes the estimates from the recorded acquisitions and
continues exactly as an uninterrupted run would. Truth is never read here.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.acoustics.midplane import midplane_search
from mapcal.calibration.estimators import ml_start
from mapcal.calibration.fit import check_observations, fit_joint, range_scale_derivative
from mapcal.calibration.geometry import pose_to_transform, transform_to_pose
from mapcal.calibration.model import MeasurementSet, fisher_information, residuals
from mapcal.calibration.observability import predicted_sd
from mapcal.calibration.observations import Observations
from mapcal.calibration.outliers import screen
from mapcal.calibration.synthetic import grid_rotations, random_rotations
from mapcal.config import CalibrationConfig, Config
from mapcal.errors import InputError
from mapcal.probe import cad_image_to_tcp_mm
from mapcal.protocol.acquire import Pipeline, Progress
from mapcal.protocol.dataset import RunDirectory
from mapcal.protocol.hardware import check_workspace
from mapcal.protocol.plan import Plan, _rotvec_near, layout_offsets_mm, path_times
from mapcal.protocol.visibility import predict_visibility

ESTIMATES_FORMAT = "mapcal.estimates/1"
DECISION_FORMAT = "mapcal.decision/1"
MIDPLANE_GROUP = -1  # pose-group id of the midplane rows in the online estimate
CHECK_BATCH = 8  # candidates whose poses go to the backend's check at once, best score first
MAX_CHECKED = 64  # candidates checked per decision at most before "no_candidates"


# ------------------------------------------------------------------------------------------------ estimate
@dataclass(frozen=True)
class Estimate:
    """X (4, 4) mm and the element ``c`` (3,) Base mm from the joint ML fit; ``covariance`` (9, 9) of [delta (rad),
    t_X (mm), c (mm)] (scaled by the reduced chi-square); ``information`` (9, 9) the unscaled Fisher information
    of the rows the fit used (noise-model sigmas)."""

    x: np.ndarray
    c: np.ndarray
    covariance: np.ndarray
    information: np.ndarray
    scale_score: np.ndarray | None = None  # (9,) J^T dr/ds of those rows (the range scale's consider term)
    chi2: float = 1.0  # the fit's reduced chi-square (the covariance's scale against the noise model's)

    @property
    def sd(self):
        return predicted_sd(self.covariance)


def fit_estimate(obs: Observations, cfg: CalibrationConfig, start=None) -> Estimate | None:
    """The joint ML fit of X and the element from ``start`` ((X, c); None: the closed form), after the gross-error
    screen when ``cfg.reject_outliers``; None while the rows do not determine X (too few groups, a degenerate
    motion, or a predicted SD above ``cfg.max_sd_rotation_deg`` / ``max_sd_translation_mm``)."""
    try:
        check_observations(obs, cfg)
        x0, c0 = ml_start(obs, cfg) if start is None else start
        rows = obs
        if cfg.reject_outliers:
            ge = screen(obs, cfg, x0, c0)
            x0, c0, rows = ge.x, ge.c, obs.subset(ge.inlier)
            check_observations(rows, cfg)
        # the SD the next groups can reduce: without the second array's placement (as without the arm's kinematic
        # term: the online rows have no joint readings) and without an unknown range offset (the final fit
        # estimates it from the wavefront offsets, which the online rows do not carry)
        online = cfg.noise.model_copy(update={"biplane_roll_sd_deg": 0.0, "range_offset_sd_mm": 0.0})
        x, c, cov, chi2 = fit_joint(rows, online, x0, c0, robust_loss=cfg.robust_loss, robust_scale=cfg.robust_scale)
    except (InputError, np.linalg.LinAlgError):
        return None
    sd = predicted_sd(cov)
    if not (sd.rotation_deg <= cfg.max_sd_rotation_deg and sd.translation_mm <= cfg.max_sd_translation_mm):
        return None
    ms = MeasurementSet.from_observations(rows, cfg.noise)
    return Estimate(x, c, cov, fisher_information(ms, x, c), scale_scores(ms, x, c).sum(axis=0), float(chi2))


def scale_scores(ms: MeasurementSet, x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, 9) each row's J^T dr/ds: how an unknown common scale s of the ranges and axial positions (the speed of
    sound) pulls the fit (the range scale's consider term, mapcal.calibration.fit.consider_covariance; whitened,
    noise-model weights). Rows with NaN components count 0 there."""
    _, jac = residuals(ms, x, c, jacobian=True)
    dr_ds = range_scale_derivative(ms, x, c)
    return np.einsum("nri,nr->ni", np.nan_to_num(jac), np.nan_to_num(dr_ds))


def x_log_det_cov(information: np.ndarray, scale_score: np.ndarray, scale_sd: float) -> np.ndarray:
    """(...,) log det of X's (6, 6) covariance for the (..., 9, 9) information and (..., 9) scale scores: the
    inverse Schur complement plus the consider term u u^T of the range scale (u = X's part of -H^-1 b times its
    SD; fit.consider_covariance); +inf where the information is singular."""
    schur = _schur(information)
    sign, logdet = np.linalg.slogdet(schur)
    u = -np.linalg.solve(information, scale_score[..., None])[..., :6, 0] * scale_sd
    extra = np.log1p(np.einsum("...i,...ij,...j->...", u, schur, u))
    return np.where(sign > 0, -logdet + extra, np.inf)


def online_observations(acquisitions, midplane_rows) -> Observations:
    """The rows an online estimate uses: every acquisition that found the element and the midplane rows (pose
    group MIDPLANE_GROUP, elevation 0, axial = range), as mapcal.protocol.evaluation.run_observations builds them."""
    ok = [a for a in acquisitions if a.ok]
    rng = np.array([r["range_mm"] for r in midplane_rows], dtype=float)
    image = np.column_stack([[r["lateral_mm"] for r in midplane_rows], rng, np.zeros(len(rng))]).reshape(-1, 3)
    return Observations.build(
        [a.group for a in ok] + [MIDPLANE_GROUP] * len(rng), [a.point for a in ok] + list(range(len(rng))),
        np.array([a.tcp_pose for a in ok] + [r["tcp_pose"] for r in midplane_rows], dtype=float).reshape(-1, 6),
        np.concatenate([np.array([a.image_mm for a in ok], dtype=float).reshape(-1, 3), image]),
        np.concatenate([[a.range_mm for a in ok], rng]), np.r_[np.zeros(len(ok), bool), np.ones(len(rng), bool)])


def _schur(info: np.ndarray) -> np.ndarray:
    """(..., 6, 6) information of X with the element a nuisance: the Schur complement of the (..., 9, 9) one."""
    a, b, d = info[..., :6, :6], info[..., :6, 6:], info[..., 6:, 6:]
    return a - b @ np.linalg.solve(d, np.swapaxes(b, -1, -2))


# ------------------------------------------------------------------------------------------------ candidates
def group_transforms(rotations: np.ndarray, reference_mm: np.ndarray, x: np.ndarray, c: np.ndarray,
                     target_image_mm: np.ndarray, layout_mm: np.ndarray) -> np.ndarray:
    """(C, K, 4, 4) mm TCP targets of C pose groups: orientation ``rotations`` (C, 3, 3), rotations about the axes
    of the image frame X (4, 4) puts at the reference TCP pose ``reference_mm`` (4, 4); point 0 where X predicts the
    element ``c`` (Base, mm) at ``target_image_mm`` (3,); point k translated by ``layout_mm[k]`` (K, 3) along that
    orientation's image axes (a pure translation: the element moves by -layout in the image)."""
    frame = reference_mm[:3, :3] @ x[:3, :3]  # image axes in Base at the reference orientation
    r_tcp = frame @ rotations @ frame.T @ reference_mm[:3, :3]  # (C, 3, 3)
    r_img = r_tcp @ x[:3, :3]  # image axes in Base at each candidate
    t0 = c - r_img @ target_image_mm - r_tcp @ x[:3, 3]  # (C, 3)
    out = np.zeros((len(rotations), len(layout_mm), 4, 4))
    out[..., :3, :3] = r_tcp[:, None]
    out[..., :3, 3] = t0[:, None] + np.einsum("cij,kj->cki", r_img, layout_mm)
    out[..., 3, 3] = 1.0
    return out


def _poses(transforms: np.ndarray, reference_pose: np.ndarray) -> np.ndarray:
    """ur_rtde poses (..., 6) of transforms (..., 4, 4) mm, rotation vectors continuous with the reference's."""
    poses = transform_to_pose(transforms)
    poses[..., 3:] = _rotvec_near(poses[..., 3:], np.asarray(reference_pose, float)[3:])
    return poses


def warmup_rotations(step_deg: float) -> np.ndarray:
    """(13, 3, 3): the reference orientation, then +step about the image x (lateral) and z (elevation) axes (X is
    observable after these three), -step about them, and +-step about y (axial); then those six again at 1.5x the
    step (too few acquisitions found at small turns, e.g. under a poor CAD pose, leave X undetermined)."""
    e = np.radians(step_deg) * np.eye(3)
    turns = [e[0], e[2], -e[0], -e[2], e[1], -e[1]]
    return Rotation.from_rotvec([np.zeros(3), *turns, *(1.5 * t for t in turns)]).as_matrix()


def candidate_rotations(config: Config, seed: int, group: int) -> np.ndarray:
    """(C, 3, 3) candidate orientations, rotations about the estimated image axes at the reference pose: the grid
    Rx·Ry·Rz in ``candidate_step_deg`` steps, and ``random_candidates`` random ones (keyed by (seed, group), so that
    a resumed run draws the same), each turning the image axial axis (the direction from the array to the
    element, along which the element's directivity matters) by at most ``candidate_range_deg`` and turning at most
    ``candidate_axial_range_deg`` in all (a rotation about the axial axis keeps the array on the element's line)."""
    p = config.protocol
    total = max(p.candidate_range_deg, p.candidate_axial_range_deg)
    steps = 2 * int(np.floor(total / p.candidate_step_deg + 1e-9)) + 1
    rng = np.random.default_rng([seed, 17, group])
    rot = grid_rotations(p.candidate_step_deg, steps)
    rot = rot.concatenate([rot, random_rotations(p.random_candidates, total, rng)]) if p.random_candidates else rot
    tilt = np.degrees(np.arccos(np.clip(rot.apply([0.0, 1.0, 0.0])[:, 1], -1.0, 1.0)))  # of the axial axis
    keep = (tilt <= p.candidate_range_deg + 1e-9) & (np.degrees(rot.magnitude()) <= total + 1e-9)
    return rot[keep].as_matrix().reshape(-1, 3, 3)


def candidate_information(transforms: np.ndarray, estimate: Estimate, config: Config):
    """Per candidate group (C, K, 4, 4): the predicted Fisher information (C, 9, 9) of its acquisitions, the
    smallest detection probability of its points (C,) and their range-scale scores (C, 9) (:func:`scale_scores`).

    A point is found when the linear array detects it (probability p_lin: the visibility model with the linear
    array alone); it then gives a bi-plane row when the convex array detects it too (p_both: the model with both
    arrays), else a linear-array row (lateral and range). Its expected information is p_both J_full'J_full +
    (p_lin - p_both) J_lin'J_lin."""
    n_c, n_k = transforms.shape[:2]
    flat = transforms.reshape(-1, 4, 4)
    seg = config.segmentation
    linear = config.model_copy(update={"segmentation": seg.model_copy(update={"biplane": False})})
    p_lin = np.clip(predict_visibility(flat, estimate.x, estimate.c, linear, estimate.covariance).p_visible, 0, 1)
    vis = predict_visibility(flat, estimate.x, estimate.c, config, estimate.covariance)
    img = vis.image_mm
    p_both = np.zeros(len(img))
    if vis.snr2_db is not None and np.isfinite(vis.snr2_db).any():
        p_both = np.minimum(np.clip(vis.p_visible, 0.0, 1.0), p_lin)
    noise = config.calibration.noise
    pose = transform_to_pose(flat)
    group, point = np.repeat(np.arange(n_c), n_k), np.tile(np.arange(n_k), n_c)
    rng = np.hypot(img[:, 1], img[:, 2])
    info, score = np.zeros((n_c, 9, 9)), np.zeros((n_c, 9))
    for image, weight in ((img, p_both), (np.column_stack([img[:, 0], np.full((len(img), 2), np.nan)]),
                                          p_lin - p_both)):
        obs = Observations(group, point, pose, image, rng, np.zeros(len(img), bool))
        ms = MeasurementSet.from_observations(obs, noise)
        _, jac = residuals(ms, estimate.x, estimate.c, jacobian=True)
        weight = np.maximum(weight, 0.0)
        jac = (np.nan_to_num(jac) * np.sqrt(weight)[:, None, None]).reshape(n_c, n_k * 3, 9)
        info += np.einsum("cri,crj->cij", jac, jac)
        score += (scale_scores(ms, estimate.x, estimate.c) * weight[:, None]).reshape(n_c, n_k, 9).sum(axis=1)
    return info, p_lin.reshape(n_c, n_k).min(axis=1), score


def in_workspace(tcp_poses: np.ndarray, backend) -> np.ndarray:
    """(C,) whether every pose of each candidate (C, K, 6) is inside the workspace box (hardware.check_workspace's)."""
    pos = tcp_poses[..., :3]
    return ((pos >= np.asarray(backend.workspace_min_m)) & (pos <= np.asarray(backend.workspace_max_m))).all(axis=(1, 2))


def choose_group(rig, config: Config, estimate: Estimate, reference_pose: np.ndarray, start_pose: np.ndarray,
                 target_image_mm: np.ndarray, seed: int, group: int, dropped: np.ndarray | None = None) -> dict | None:
    """The next pose group: the candidate of the largest log-det gain of X's information per second of predicted
    motion and acquisition time, among those whose every point is predicted visible above
    ``protocol.visibility_margin``, inside the workspace box, not beyond a dropped group (``dropped`` (D, 3): the
    rotation vectors, deg, of the groups that found nothing even after the local search; a candidate whose rotation
    vector reaches within ``candidate_step_deg`` of a dropped one's along its direction is out) and passed by the
    backend's check (reachability, collisions; best candidates first, CHECK_BATCH at a time). Its decision record,
    or None if no candidate is left."""
    proto = config.protocol
    ref_mm = pose_to_transform(reference_pose)
    orientations = candidate_rotations(config, seed, group)
    layout = layout_offsets_mm(proto)
    depths = np.repeat(np.asarray(proto.candidate_depths_mm, float), len(orientations))  # (C,) mm
    rotations = np.tile(orientations, (len(proto.candidate_depths_mm), 1, 1))
    transforms = np.concatenate([group_transforms(orientations, ref_mm, estimate.x, estimate.c,
                                                  target_image_mm + np.array([0.0, d, 0.0]), layout)
                                 for d in proto.candidate_depths_mm])
    poses = _poses(transforms, reference_pose)
    b0 = np.zeros(9) if estimate.scale_score is None else estimate.scale_score
    k = 1.0 / max(estimate.chi2, 1e-12)  # the information at the noise level the data show, as the covariance
    base = x_log_det_cov(k * estimate.information, k * b0, config.calibration.noise.range_scale_sd)
    gain, p_min = layout_gains(config, estimate, transforms, base)
    seconds = path_times(start_pose, poses, proto)
    score = gain / seconds
    eligible = (p_min > proto.visibility_margin) & in_workspace(poses, config.backend) & np.isfinite(score)
    rotvec_deg = Rotation.from_matrix(rotations).as_rotvec(degrees=True)  # (C, 3), about the estimated image axes
    if dropped is not None and len(dropped):
        size = np.linalg.norm(dropped, axis=1)
        reach = rotvec_deg @ (dropped / np.maximum(size, 1e-9)[:, None]).T  # (C, D) along each dropped direction
        eligible &= (reach < size - proto.candidate_step_deg).all(axis=1)
    order = np.flatnonzero(eligible)[np.argsort(-score[eligible], kind="stable")][:MAX_CHECKED]
    for first in range(0, len(order), CHECK_BATCH):
        batch = order[first:first + CHECK_BATCH]
        passed, q = _checked(rig, poses[batch])
        if passed.any():
            k = int(np.flatnonzero(passed)[0])
            i = int(batch[k])
            chosen = dict(tcp=poses[i], transforms=transforms[i], q=None if q is None else q[k], gain=gain[i],
                          time_s=seconds[i], score=score[i], spacing_mm=proto.spacing_mm,
                          elevation_spread_mm=proto.elevation_spread_mm)
            chosen = choose_layout(rig, config, estimate, reference_pose, start_pose, rotations[i],
                                   target_image_mm + np.array([0.0, depths[i], 0.0]), base, chosen)
            return _decision(group, "adaptive", chosen["tcp"], chosen["transforms"], estimate.x, chosen["q"],
                             rotation_deg=float(np.linalg.norm(rotvec_deg[i])), rotvec_deg=rotvec_deg[i].tolist(),
                             depth_offset_mm=float(depths[i]),
                             gain=float(chosen["gain"]), time_s=float(chosen["time_s"]), score=float(chosen["score"]),
                             layout_spacing_mm=float(chosen["spacing_mm"]),
                             layout_elevation_spread_mm=float(chosen["elevation_spread_mm"]),
                             n_candidates=int(len(rotations)), n_eligible=int(eligible.sum()))
    return None


def layout_gains(config: Config, estimate: Estimate, transforms: np.ndarray, base: float):
    """Per candidate group (C, K, 4, 4): the drop in log det of X's covariance its predicted acquisitions give
    (C,) (from ``base``, the current one) and the smallest detection probability of its points (C,) — the score
    choose_group ranks orientations by, shared with choose_layout."""
    info, p_min, score_c = candidate_information(transforms, estimate, config)
    sd_s = config.calibration.noise.range_scale_sd
    b0 = np.zeros(9) if estimate.scale_score is None else estimate.scale_score
    k = 1.0 / max(estimate.chi2, 1e-12)  # the information at the noise level the data show, as the covariance
    gain = base - x_log_det_cov(k * (estimate.information[None] + info), k * (b0[None] + score_c), sd_s)
    return np.where(np.isfinite(gain), gain, -np.inf), p_min


def choose_layout(rig, config: Config, estimate: Estimate, reference_pose: np.ndarray, start_pose: np.ndarray,
                  rotation: np.ndarray, target_image_mm: np.ndarray, base: float, chosen: dict) -> dict:
    """The chosen orientation's virtual phantom: the configured layout (``chosen``) or one scaled by
    ``protocol.layout_spacing_scales`` x ``layout_elevation_scales`` (rotation (3, 3) about the estimated image
    axes, element at ``target_image_mm``), whichever gives the most information per second of robot time among
    those whose every point is predicted visible above the margin, inside the workspace and passed by the backend's
    check. Returns ``chosen`` or the better layout's dict of the same keys."""
    proto = config.protocol
    scales = [(a, b) for a in proto.layout_spacing_scales for b in proto.layout_elevation_scales if (a, b) != (1, 1)]
    if not scales:
        return chosen
    layouts = [layout_offsets_mm(proto.model_copy(update={"spacing_mm": proto.spacing_mm * a,
                                                          "elevation_spread_mm": proto.elevation_spread_mm * b}))
               for a, b in scales]
    ref_mm = pose_to_transform(reference_pose)
    transforms = np.stack([group_transforms(rotation[None], ref_mm, estimate.x, estimate.c, target_image_mm, lay)[0]
                           for lay in layouts])
    poses = _poses(transforms, reference_pose)
    gain, p_min = layout_gains(config, estimate, transforms, base)
    seconds = path_times(start_pose, poses, proto)
    score = gain / seconds
    eligible = (p_min > proto.visibility_margin) & in_workspace(poses, config.backend) & (score > chosen["score"])
    for i in np.flatnonzero(eligible)[np.argsort(-score[eligible], kind="stable")]:
        passed, q = _checked(rig, poses[i][None])
        if passed[0]:
            a, b = scales[i]
            return dict(tcp=poses[i], transforms=transforms[i], q=None if q is None else q[0], gain=gain[i],
                        time_s=seconds[i], score=score[i], spacing_mm=proto.spacing_mm * a,
                        elevation_spread_mm=proto.elevation_spread_mm * b)
    return chosen


def _checked(rig, poses: np.ndarray):
    """(B,) whether every pose of each group (B, K, 6) passes the backend's check, and the joints (B, K, 6) or None."""
    if rig.check is None:
        return np.ones(len(poses), bool), None
    n_b, n_k = poses.shape[:2]
    results = list(rig.check(poses.reshape(-1, 6)))
    if len(results) != n_b * n_k:
        raise ValueError(f"the pose check returned {len(results)} results for {n_b * n_k} poses")
    ok = np.array([r.ok for r in results]).reshape(n_b, n_k).all(axis=1)
    q = None
    if all(r.q is not None for r in results):
        q = np.array([np.asarray(r.q, float) for r in results]).reshape(n_b, n_k, 6)
    return ok, q


def _decision(group: int, kind: str, poses: np.ndarray, transforms: np.ndarray, x: np.ndarray, q, **extra) -> dict:
    """A decision record: the group's TCP poses (K, 6), joints (K, 6) or None, and the Base direction (3,) of the
    estimated image elevation axis at that orientation (the local search's scan direction)."""
    elevation = transforms[0, :3, :3] @ x[:3, 2]
    return {"format": DECISION_FORMAT, "group": int(group), "kind": kind, "tcp_pose": poses.tolist(),
            "q": None if q is None else np.asarray(q).tolist(), "elevation_axis_base": elevation.tolist(), **extra}


WARMUP_ROUNDS = 2  # a second round of warm-up groups at half the step when the first leaves X undetermined


def warmup_decision(config: Config, midplane: dict, group: int, estimate: Estimate | None = None) -> dict:
    """Warm-up group ``group`` (< 13 · WARMUP_ROUNDS) about the element's midplane-search position, planned from the
    CAD X (or from ``estimate``); its virtual phantom ``warmup_spacing_mm`` across (a wrong X turns long
    translations out of the thin imaging slab). Groups 13-25 are the second round: the same turns at half the step
    (under a poor CAD pose the first round's larger turns take the element out of the beam too often)."""
    proto = config.protocol
    n = len(warmup_rotations(proto.warmup_step_deg))
    ref_pose = np.asarray(midplane["corrected_tcp_pose"], float)
    ref_mm = pose_to_transform(ref_pose)
    target = np.asarray(midplane["element_image_mm"], float)
    if estimate is None:
        x = cad_image_to_tcp_mm(config)
        c = (ref_mm @ x @ np.append(target, 1.0))[:3]  # the element in Base, as the CAD X puts it
    else:
        x, c = estimate.x, estimate.c
    rotation = warmup_rotations(proto.warmup_step_deg / 2 ** (group // n))[group % n][None]
    layout = layout_offsets_mm(proto.model_copy(update={"spacing_mm": proto.warmup_spacing_mm}))
    transforms = group_transforms(rotation, ref_mm, x, c, target, layout)[0]
    rotvec = Rotation.from_matrix(rotation[0]).as_rotvec(degrees=True)
    return _decision(group, "warmup", _poses(transforms, ref_pose), transforms, x, None,
                     rotation_deg=float(np.linalg.norm(rotvec)), rotvec_deg=rotvec.tolist(),
                     planned_from="cad" if estimate is None else "estimate")


def midplane_decision(config: Config, midplane: dict, group: int, estimate: Estimate, lateral_mm: float,
                      align: bool = True) -> dict:
    """A midplane re-search (decision kind "midplane"): its start pose (1, 6), turned from the reference orientation
    (the least rotation) so that the estimate has the element facing the array along the image axial axis (no
    slope of its directivity along the scan to bias the amplitude peak), with the element where ``estimate`` puts
    it at the reference search's image position shifted by ``lateral_mm`` along the image lateral axis, elevation
    0; the scan runs along the estimated image elevation axis there (pure translations). ``align`` False: the
    reference orientation."""
    ref_pose = np.asarray(midplane["corrected_tcp_pose"], float)
    ref_mm = pose_to_transform(ref_pose)
    a = np.asarray(config.rig.element_axis, float)
    facing = (ref_mm[:3, :3] @ estimate.x[:3, :3]).T @ (a / np.linalg.norm(a))  # in the image frame, reference pose
    toward = np.array([0.0, np.sign(facing[1]) or -1.0, 0.0])
    rotation = np.eye(3)
    if align:  # the least rotation taking ``toward`` to ``facing``: then rotation^T facing = toward
        rotation = Rotation.align_vectors(facing[None], toward[None])[0].as_matrix()
    target = np.asarray(midplane["element_image_mm"], float) + np.array([lateral_mm, 0.0, 0.0])
    transforms = group_transforms(rotation[None], ref_mm, estimate.x, estimate.c, target, np.zeros((1, 3)))[0]
    rotvec = Rotation.from_matrix(rotation).as_rotvec(degrees=True)
    return _decision(group, "midplane", _poses(transforms, ref_pose), transforms, estimate.x, None,
                     lateral_mm=float(lateral_mm), rotation_deg=float(np.linalg.norm(rotvec)), rotvec_deg=rotvec.tolist())


def midplane_search_budget(config: Config) -> int:
    """The most acquisitions one re-search takes: its scan, two extensions of half the span, the refinement (9) and
    the acquisition at the peak."""
    m = config.midplane
    n = int(round(m.adaptive_span_mm / m.adaptive_step_mm))
    return (n + 1) + 2 * max(int(round(0.5 * n)), 1) + 9 + 1


def local_search_offsets(config: Config) -> np.ndarray:
    """Elevational offsets (mm) of the local search, nearest first: +s, -s, +2s, -2s ... up to the span."""
    p = config.protocol
    n = int(np.floor(p.local_search_span_mm / p.local_search_step_mm + 1e-9))
    steps = np.arange(1, n + 1) * p.local_search_step_mm
    return np.stack([steps, -steps], axis=1).ravel()


# ------------------------------------------------------------------------------------------------ the loop
def _estimate_entry(group: int, est: Estimate, n_acq: int, n_found: int, time_s: float) -> dict:
    sd = est.sd
    return {"group": int(group), "n_acquisitions": int(n_acq), "n_found": int(n_found),
            "image_to_tcp": est.x.tolist(), "element_in_base_mm": est.c.tolist(),
            "covariance": est.covariance[:6, :6].tolist(), "sd_rotation_deg": sd.rotation_deg,
            "sd_translation_mm": sd.translation_mm, "predicted_time_s": float(time_s)}


def stop_reason(estimate: Estimate | None, config: Config, n_acquisitions: int, history: list | None = None
                ) -> str | None:
    """"target_sd" when both worst-direction SDs are below target, "budget" when the next group (with its local
    search) would exceed ``protocol.max_acquisitions``, "plateau" when the estimates so far (``history``: the
    estimates.json entries) project that the rest of the budget cannot shrink the SDs still above target by
    ``protocol.plateau_gain`` (:func:`plateau_gain`), else None."""
    p = config.protocol
    if estimate is not None and estimate.sd.rotation_deg < p.target_sd_deg and estimate.sd.translation_mm < p.target_sd_mm:
        return "target_sd"
    if n_acquisitions + p.n_points + len(local_search_offsets(config)) > p.max_acquisitions:
        return "budget"
    gain = plateau_gain(history or [], config)
    if gain is not None and gain < p.plateau_gain:
        return "plateau"
    return None


def plateau_gain(history: list, config: Config) -> float | None:
    """The largest fraction by which the rest of the budget is projected to shrink an SD of X still above its
    target, from the last ``protocol.plateau_groups`` estimates (estimates.json entries): log SD fitted as a line
    in log acquisitions (SD ∝ n^b; b = −1/2 while every group adds the same information, → 0 when the SD is held
    up by something the new poses do not inform), extrapolated to ``max_acquisitions``. None while there are too
    few estimates or they span less than 20 % more acquisitions (the fit would be noise)."""
    p = config.protocol
    k = p.plateau_groups
    if k < 2 or len(history) < k:
        return None
    last = history[-k:]
    n = np.array([e["n_acquisitions"] for e in last], float)
    if n[-1] < 1.2 * n[0]:
        return None
    sds = np.array([[e["sd_rotation_deg"], e["sd_translation_mm"]] for e in last], float)
    above = sds[-1] >= np.array([p.target_sd_deg, p.target_sd_mm])
    if not above.any():
        return None
    log_n = np.log(n) - np.log(n).mean()
    slope = log_n @ (np.log(sds[:, above]) - np.log(sds[:, above]).mean(axis=0)) / (log_n @ log_n)
    return float(np.max(1.0 - (p.max_acquisitions / n[-1]) ** np.minimum(slope, 0.0)))


def run_adaptive(rig, config: Config, run: RunDirectory, midplane: dict, pipeline: Pipeline, *,
                 progress: bool = True) -> Plan:
    """The adaptive protocol into ``run`` after the midplane search (``midplane``: midplane.json's record); resumes
    from the stored decisions and acquisitions. Writes decisions/, estimates.json and, at the end, plan.json (the
    poses visited, in order). Returns that plan. ``pipeline`` (mapcal.protocol.acquire.Pipeline) takes the
    acquisitions: those whose result decides the next motion (a group's first point, the local and midplane
    searches) are waited for; the group's other points are finished beside the next motions, and every one is on
    disk before the group's refit."""

    proto, cfg = config.protocol, config.calibration
    seed = int(run.run.get("seed") or 0)
    ref_pose = np.asarray(midplane["corrected_tcp_pose"], float)
    target = np.asarray(midplane["element_image_mm"], float)
    cad_rows = midplane.get("cad_axis_rows") or midplane.get("rows") or []  # the searches along the CAD axis
    research, research_rows, n_research = list(config.midplane.adaptive_lateral_mm), [], 0
    n_warmup = len(warmup_rotations(proto.warmup_step_deg)) * WARMUP_ROUNDS
    stored = run.decisions()
    recorded = {a.index: a for a in run.acquisitions(rf=False)}
    offsets = local_search_offsets(config)
    acqs, poses, groups, points, estimates, events, searches = [], [], [], [], [], [], []
    estimate, stop, moved, dropped = None, None, False, []
    bar = Progress(proto.max_acquisitions, len(recorded), sum(a.ok for a in recorded.values()), progress)

    def doc():
        return {"format": ESTIMATES_FORMAT, "mode": "adaptive", "stop_reason": stop, "target_sd_deg": proto.target_sd_deg,
                "target_sd_mm": proto.target_sd_mm, "estimates": estimates, "events": events,
                "midplane_searches": searches}

    def take(group: int, point: int, pose: np.ndarray, wait: bool = True):
        """Acquisition ``len(acqs)`` (recorded, or taken now): the Acquisition, or with ``wait`` False its Future."""
        nonlocal moved
        i = len(acqs)
        if i in recorded:
            acq = recorded[i]
            if (acq.group, acq.point) != (group, point):
                raise InputError(f"acquisition {i} is recorded as group {acq.group}, point {acq.point}, but the stored "
                                 f"decisions make it group {group}, point {point}; the run directory was altered")
        else:
            acq = pipeline.acquire(i, group, point, pose, bar.update)
            acq = pipeline.result(acq) if wait else acq
            moved = True
        acqs.append(acq)
        poses.append(np.asarray(pose, float))
        groups.append(group)
        points.append(point)
        return acq

    def take_group(g: int, decision: dict, group_poses: np.ndarray) -> None:
        """A pose group's acquisitions, with the local search of point 0 when it misses (dropped if that fails)."""
        first = take(g, 0, group_poses[0])
        shift = np.zeros(3)
        if not first.ok and len(offsets):
            axis = np.asarray(decision["elevation_axis_base"], float)
            tried, found, indices = [], None, []
            for j, offset in enumerate(offsets):
                pose = group_poses[0].copy()
                pose[:3] += axis * offset * 1e-3
                indices.append(len(acqs))
                tried.append(float(offset))
                if take(g, proto.n_points + j, pose).ok:
                    found = float(offset)
                    break
            events.append({"kind": "local_search", "group": g, "found": found is not None, "offsets_mm": tried,
                           "found_offset_mm": found, "acquisitions": indices})
            if found is None:
                group_poses = group_poses[:1]  # dropped: no more acquisitions of this group
                dropped.append(decision["rotvec_deg"])
            shift = axis * (found or 0.0) * 1e-3
        for k in range(1, len(group_poses)):
            pose = group_poses[k].copy()
            pose[:3] += shift
            take(g, k, pose, wait=False)
        pipeline.drain()  # the group's acquisitions on disk, before its refit
        acqs[:] = [a.result() if isinstance(a, Future) else a for a in acqs]

    def research_search(g: int, decision: dict) -> dict | None:
        """A midplane re-search (mapcal.acoustics.midplane.midplane_search, its samples recorded as acquisitions of
        group ``g``, points 0, 1, ...) along the decision's elevation axis, then one acquisition at the peak: its
        midplane row (as loop._midplane_row's), or None when the search or that acquisition finds nothing."""
        start = np.asarray(decision["tcp_pose"], float)[0]
        axis = np.asarray(decision["elevation_axis_base"], float)
        first, taken = len(acqs), []

        def at(offset_mm: float):
            pose = start.copy()
            pose[:3] += axis * offset_mm * 1e-3
            taken.append(take(g, len(taken), pose))
            return taken[-1]

        def amplitude(offset_mm: float) -> float:
            acq = at(offset_mm)
            return float(acq.amplitude) if acq.ok else 0.0

        mp = config.midplane
        res = midplane_search(amplitude, mp.adaptive_span_mm,
                              mp.adaptive_step_mm, max_acquisitions=midplane_search_budget(config) - 1)
        peak = at(res.offset_mm) if res.ok else None
        row = None
        if peak is not None and peak.ok:
            row = {"tcp_pose": np.asarray(peak.tcp_pose, float).tolist(), "q": np.asarray(peak.q, float).tolist(),
                   "lateral_mm": float(peak.image_mm[0]), "range_mm": float(peak.range_mm),
                   "search_group": int(g), "search_lateral_mm": float(decision["lateral_mm"]),
                   "offset_gain": None if peak.offset_gain is None else
                   [None if not np.isfinite(v) else float(v) for v in peak.offset_gain]}
        searches.append({"group": g, "lateral_mm": float(decision["lateral_mm"]),
                       "found": row is not None, "offset_mm": None if not res.ok else float(res.offset_mm),
                       "sd_mm": None if not res.ok else float(res.sd_mm), "message": res.message,
                       "acquisitions": list(range(first, len(acqs)))})
        return row

    g = 0
    while True:
        if g < len(stored):
            decision = stored[g]
        else:
            stop = stop_reason(estimate, config, len(acqs), estimates)
            if stop is not None:
                break
            if estimate is None and g < n_warmup:  # warm-up groups until X is first determined
                decision = warmup_decision(config, midplane, g)
            elif estimate is None:
                raise InputError(f"the {n_warmup} warm-up pose groups ({sum(a.ok for a in acqs)} of {len(acqs)} "
                                 "acquisitions found the element) do not determine X; check the CAD pose "
                                 "(rig.cad_image_to_tcp_*) or change protocol.warmup_step_deg (a holder far off its CAD pose "
                                 "needs larger turns, e.g. 5)")
            elif n_research < len(research) and len(acqs) + midplane_search_budget(config) <= proto.max_acquisitions:
                decision = midplane_decision(config, midplane, g, estimate, research[n_research])
                if not _checked(rig, np.asarray(decision["tcp_pose"], float)[None])[0][0]:  # unreachable turned
                    decision = midplane_decision(config, midplane, g, estimate, research[n_research], align=False)
            else:
                n_research = len(research)  # (none left, or no budget for them)
                if not moved and acqs:  # a resumed session: the backend's check starts where the run left off
                    rig.arm.move_l(poses[-1], proto.linear_speed, proto.linear_acceleration)
                    moved = True
                decision = choose_group(rig, config, estimate, ref_pose, poses[-1] if poses else ref_pose, target,
                                        seed, g, np.array(dropped, float).reshape(-1, 3))
                if decision is None:
                    stop = "no_candidates"
                    break
            check_workspace(np.asarray(decision["tcp_pose"]), config.backend)
            run.record_decision(decision)  # before the group's first motion
        group_poses = np.asarray(decision["tcp_pose"], float)
        if decision["kind"] == "midplane":
            n_research += 1
            row = research_search(g, decision)
            research_rows += [row] if row is not None else []
            if n_research == len(research) and len(research_rows) >= 2:
                run.write_json("midplane.json", {**midplane, "cad_axis_rows": cad_rows, "rows": research_rows})
            if n_research < len(research):  # the estimate is refitted once every re-search is done
                run.write_json("estimates.json", doc())
                g += 1
                continue
        else:
            n_research = max(n_research, len(research)) if decision["kind"] == "adaptive" else n_research
            take_group(g, decision, group_poses)
        rows = research_rows if n_research == len(research) and len(research_rows) >= 2 else cad_rows
        new = fit_estimate(online_observations(acqs, rows), cfg,
                           None if estimate is None else (estimate.x, estimate.c))
        estimate = new or estimate
        if new is not None:
            time_s = float(path_times(ref_pose, np.asarray(poses)[None], proto)[0])
            estimates.append(_estimate_entry(g, new, len(acqs), sum(a.ok for a in acqs), time_s))
            rig.recorder.log_estimate(estimates[-1], events)
        run.write_json("estimates.json", doc())
        rig.recorder.log_plan(_plan(poses, groups, points, ref_pose, proto), midplane)
        g += 1
    bar.close()
    run.write_json("estimates.json", doc())
    plan = _plan(poses, groups, points, ref_pose, proto)
    run.write_json("plan.json", plan.to_json())
    return plan


def _plan(poses, groups, points, ref_pose, proto) -> Plan:
    """The visited poses as a Plan (both durations the predicted real-arm time from the reference pose)."""
    pose = np.asarray(poses, float).reshape(-1, 6)
    duration = float(path_times(ref_pose, pose[None], proto)[0]) if len(pose) else 0.0
    return Plan(pose, np.asarray(groups, int), np.asarray(points, int), None, duration, duration)
