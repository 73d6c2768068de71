"""Rigid-body geometry: ur_rtde poses, 4x4 transforms and screw invariants.

Conventions (see README, "Frames and units"). Names say the unit of a transform's translation: ``_m``
(metres, the robot side) or ``_mm`` (mm, the image side); ``pose_to_transform`` / ``transform_to_pose`` take it
as ``translation_scale``.
- a ur_rtde pose is ``[x, y, z, rx, ry, rz]``: metres and a rotation vector (rad) in the Base frame;
- every 4x4 transform here is homogeneous and, unless a name says otherwise, its translation is in mm.

All functions accept a single item or a stack along the leading axes and are vectorised.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

M_TO_MM = 1000.0


def pose_to_transform(pose: np.ndarray, *, translation_scale: float = M_TO_MM) -> np.ndarray:
    """ur_rtde poses ``(..., 6)`` [m, rad rotvec] -> transforms ``(..., 4, 4)`` (translation in mm by default)."""
    pose = np.array(pose, dtype=float)  # a copy: scipy's Rotation refuses read-only buffers (frozen arrays)
    if pose.shape[-1] != 6:
        raise ValueError(f"a pose has 6 components [x, y, z, rx, ry, rz], got shape {pose.shape}")
    lead = pose.shape[:-1]
    flat = pose.reshape(-1, 6)
    out = np.zeros((flat.shape[0], 4, 4))
    out[:, :3, :3] = Rotation.from_rotvec(flat[:, 3:]).as_matrix()
    out[:, :3, 3] = flat[:, :3] * translation_scale
    out[:, 3, 3] = 1.0
    return out.reshape(*lead, 4, 4)


def transform_to_pose(transform: np.ndarray, *, translation_scale: float = M_TO_MM) -> np.ndarray:
    """Transforms ``(..., 4, 4)`` (translation in mm by default) -> ur_rtde poses ``(..., 6)`` [m, rad rotvec]."""
    transform = np.asarray(transform, dtype=float)
    lead = transform.shape[:-2]
    flat = transform.reshape(-1, 4, 4)
    rotvec = Rotation.from_matrix(flat[:, :3, :3]).as_rotvec()
    out = np.concatenate([flat[:, :3, 3] / translation_scale, rotvec], axis=1)
    return out.reshape(*lead, 6)


def pose_to_transform_m(pose: np.ndarray) -> np.ndarray:
    """ur_rtde poses ``(..., 6)`` [m, rad rotvec] -> transforms ``(..., 4, 4)`` with the translation in metres."""
    return pose_to_transform(pose, translation_scale=1.0)


def pose_to_transform_mm(pose: np.ndarray) -> np.ndarray:
    """ur_rtde poses ``(..., 6)`` [m, rad rotvec] -> transforms ``(..., 4, 4)`` with the translation in mm."""
    return pose_to_transform(pose, translation_scale=M_TO_MM)


def transform_m_to_pose(transform: np.ndarray) -> np.ndarray:
    """Transforms ``(..., 4, 4)`` in metres -> ur_rtde poses ``(..., 6)`` [m, rad rotvec]."""
    return transform_to_pose(transform, translation_scale=1.0)


def transform_mm_to_pose(transform: np.ndarray) -> np.ndarray:
    """Transforms ``(..., 4, 4)`` in mm -> ur_rtde poses ``(..., 6)`` [m, rad rotvec]."""
    return transform_to_pose(transform, translation_scale=M_TO_MM)


def transform_mm_to_m(transform: np.ndarray) -> np.ndarray:
    """A copy of transforms ``(..., 4, 4)`` with the translation in mm rescaled to metres."""
    out = np.array(transform, dtype=float)
    out[..., :3, 3] *= 1e-3
    return out


def transform_m_to_mm(transform: np.ndarray) -> np.ndarray:
    """A copy of transforms ``(..., 4, 4)`` with the translation in metres rescaled to mm."""
    out = np.array(transform, dtype=float)
    out[..., :3, 3] *= M_TO_MM
    return out


def rotvec_to_transform(rotvec: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """One 4x4 from a rotation vector (3,) rad and a translation (3,), kept in the unit it is given in."""
    return make_transform(Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix(), translation)


def image_to_flange_mm(image_to_tcp_mm: np.ndarray, tcp_offset) -> np.ndarray:
    """X re-expressed in the tool-flange frame: ``tcp_in_flange · image_to_tcp`` (..., 4, 4) mm, where ``tcp_offset``
    is the ur_rtde setTcp pose of the TCP the image_to_tcp refers to, in the flange frame (6,) m + rotvec."""
    return pose_to_transform_mm(np.asarray(tcp_offset, dtype=float)) @ np.asarray(image_to_tcp_mm, dtype=float)


def retarget_image_to_tcp(image_to_tcp_mm: np.ndarray, from_offset, to_offset) -> np.ndarray:
    """X relative to the TCP ``from_offset`` -> relative to the TCP ``to_offset`` (both setTcp poses in the flange
    frame, m + rotvec): ``inv(tcp_to) · tcp_from · X`` (..., 4, 4) mm."""
    return invert(pose_to_transform_mm(np.asarray(to_offset, dtype=float))) @ image_to_flange_mm(image_to_tcp_mm, from_offset)


def covariance_to_flange(covariance: np.ndarray, tcp_offset) -> np.ndarray:
    """X's (6, 6) covariance of [rotation vector (rad, left perturbation), translation (mm)] in the TCP frame, as
    the covariance of ``image_to_flange_mm(X, tcp_offset)`` in the flange frame: ``B C Bᵀ``, B = diag(R, R), R the
    TCP's rotation in the flange frame (a left perturbation and a translation step both turn with it)."""
    rot = Rotation.from_rotvec(np.asarray(tcp_offset, dtype=float)[3:]).as_matrix()
    b = np.zeros((6, 6))
    b[:3, :3] = b[3:, 3:] = rot
    return b @ np.asarray(covariance, dtype=float) @ b.T


def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` scalar first (MuJoCo's order)."""
    rotation = np.asarray(rotation, dtype=float)
    return Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_quat(scalar_first=True).reshape(*rotation.shape[:-2], 4)


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` and translations ``(..., 3)`` -> transforms ``(..., 4, 4)``."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    lead = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros((*lead, 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``."""
    transform = np.asarray(transform, dtype=float)
    rot_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    return make_transform(rot_t, -np.einsum("...ij,...j->...i", rot_t, transform[..., :3, 3]))


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply transforms ``(..., 4, 4)`` to points ``(..., 3)`` (broadcast)."""
    transform = np.asarray(transform, dtype=float)
    return np.einsum("...ij,...j->...i", transform[..., :3, :3], points) + transform[..., :3, 3]


def vec_to_transform(vec: np.ndarray) -> np.ndarray:
    """``(..., 6)`` [rotation vector (rad), translation (mm)] -> transforms ``(..., 4, 4)``."""
    vec = np.asarray(vec, dtype=float)
    lead = vec.shape[:-1]
    rot = Rotation.from_rotvec(vec.reshape(-1, 6)[:, :3]).as_matrix().reshape(*lead, 3, 3)
    return make_transform(rot, vec[..., 3:])


def transform_to_vec(transform: np.ndarray) -> np.ndarray:
    """Transforms ``(..., 4, 4)`` -> ``(..., 6)`` [rotation vector (rad), translation]."""
    transform = np.asarray(transform, dtype=float)
    lead = transform.shape[:-2]
    rotvec = Rotation.from_matrix(transform.reshape(-1, 4, 4)[:, :3, :3]).as_rotvec().reshape(*lead, 3)
    return np.concatenate([rotvec, transform[..., :3, 3]], axis=-1)


def screw_invariants(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Screw invariants (paper eq. 10-12) of relative motions ``(..., 4, 4)``.

    Returns ``theta`` (rad, in [0, pi]) and ``d`` (translation along the screw axis, the transform's
    translation unit). The angle comes from the rotation vector rather than ``arccos((tr R - 1)/2)``, so it
    keeps full precision at small angles; ``d = t . n`` with ``n`` the unit rotation axis. Both are
    unchanged under conjugation ``Y H Y^-1``. At ``theta = 0`` the axis is undefined and ``d = |t|``.
    """
    transform = np.asarray(transform, dtype=float)
    lead = transform.shape[:-2]
    rotvec = Rotation.from_matrix(transform.reshape(-1, 4, 4)[:, :3, :3]).as_rotvec().reshape(*lead, 3)
    theta = np.linalg.norm(rotvec, axis=-1)
    t = transform[..., :3, 3]
    safe = theta > 1e-12
    axis = np.where(safe[..., None], rotvec / np.where(safe, theta, 1.0)[..., None], 0.0)
    d = np.where(safe, np.einsum("...i,...i->...", t, axis), np.linalg.norm(t, axis=-1))
    return theta, d


def rotation_angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Angle (deg) of ``rot_a^T rot_b`` for rotation matrices ``(..., 3, 3)``."""
    rel = np.einsum("...ji,...jk->...ik", rot_a, rot_b)
    lead = rel.shape[:-2]
    return np.degrees(Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude()).reshape(lead)


def transform_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error in the transforms' unit) of one estimate against truth."""
    return float(rotation_angle_deg(truth[:3, :3], estimate[:3, :3])), float(
        np.linalg.norm(estimate[:3, 3] - truth[:3, 3])
    )


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``(..., 3, 3)`` of vectors ``(..., 3)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out
