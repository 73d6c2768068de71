"""Calibration quality: accuracy and precision (paper eq. 16-17), internal/external precision (Table 1) and
target registration error. Points are reconstructed in Base, mm: ``T_base_tcp · image_to_tcp · p_image``."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .geometry import apply
from .observations import Observations


def reconstruct_in_base(obs: Observations, image_to_tcp: np.ndarray) -> np.ndarray:
    """(n, 3) Base positions (mm) of the rows' 3-D image points (rows without a 3-D point give NaN)."""
    return apply(obs.tcp_to_base_mm @ image_to_tcp, obs.image_mm)


def accuracy(points_in_base_mm: np.ndarray, truth_mm: np.ndarray) -> float:
    """Paper eq. 16: ``|| mean_i (B_i X p_i - c) ||`` (mm). ``truth_mm`` is (3,) or (n, 3)."""
    pts = points_in_base_mm[np.isfinite(points_in_base_mm).all(axis=1)]
    truth = np.broadcast_to(truth_mm, points_in_base_mm.shape)[np.isfinite(points_in_base_mm).all(axis=1)]
    return float(np.linalg.norm((pts - truth).mean(axis=0)))


def precision(points_in_base_mm: np.ndarray) -> float:
    """Paper eq. 17: ``|| sqrt(mean_i (B_i X p_i - mean)^2) ||`` (mm), the per-axis RMS spread's norm."""
    pts = points_in_base_mm[np.isfinite(points_in_base_mm).all(axis=1)]
    return float(np.linalg.norm(np.sqrt(((pts - pts.mean(axis=0)) ** 2).mean(axis=0))))


def point_precision(obs: Observations, image_to_tcp: np.ndarray) -> dict[int, float]:
    """Precision (eq. 17) per virtual point. With the calibration's points this is Table 1's internal
    precision; with a point not used for calibration, its external precision."""
    pts = reconstruct_in_base(obs, image_to_tcp)
    return {int(k): precision(pts[obs.point == k]) for k in np.unique(obs.point)}


def image_targets_mm(half_width_mm: float = 19.2, depth_mm: float = 60.0) -> dict[str, np.ndarray]:
    """Image-frame targets (mm): the image centre and the four corners of a ``2·half_width x depth`` image."""
    return {
        "centre": np.array([0.0, depth_mm / 2, 0.0]),
        "top_left": np.array([-half_width_mm, 0.0, 0.0]),
        "top_right": np.array([half_width_mm, 0.0, 0.0]),
        "bottom_left": np.array([-half_width_mm, depth_mm, 0.0]),
        "bottom_right": np.array([half_width_mm, depth_mm, 0.0]),
    }


def target_registration_error(estimate: np.ndarray, truth: np.ndarray, targets: dict[str, np.ndarray] | None = None) -> dict[str, float]:
    """TRE (mm) of an estimated image_to_tcp against the truth at image targets: ``|X_est p - X_true p|``."""
    targets = image_targets_mm() if targets is None else targets
    return {name: float(np.linalg.norm(apply(estimate, p) - apply(truth, p))) for name, p in targets.items()}


def x_error_vector(image_to_tcp: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(6,) error of X in its covariance's convention: [rotation vector (rad, TCP frame, left: X = exp(e) truth),
    translation (mm)]."""
    rot = Rotation.from_matrix(image_to_tcp[:3, :3] @ truth[:3, :3].T).as_rotvec()
    return np.concatenate([rot, image_to_tcp[:3, 3] - truth[:3, 3]])


def mahalanobis_d2(image_to_tcp: np.ndarray, truth: np.ndarray, covariance: np.ndarray) -> float:
    """Squared Mahalanobis distance of X's error (x_error_vector) under its reported (6, 6) covariance: inside the
    95 % ellipsoid when at most chi2(6) 0.95 = 12.59."""
    e = x_error_vector(image_to_tcp, truth)
    return float(e @ np.linalg.solve(covariance, e))
