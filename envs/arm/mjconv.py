"""Fast MuJoCo conversions between rotation matrices, quaternions and rotation vectors for the physics loop
(mju_* calls on single items; the general, vectorised ones are mapcal.calibration.geometry's)."""

from __future__ import annotations

import math

import mujoco
import numpy as np


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a 3x3 rotation matrix (fast, exact up to π)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).ravel())
    if quat[0] < 0:
        quat = -quat
    v = quat[1:]
    s = math.sqrt(v @ v)
    return v * (2.0 * math.atan2(s, quat[0]) / s) if s > 1e-300 else 2.0 * v


def _rigid(pos, quat) -> np.ndarray:
    T = np.eye(4)
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, float))
    T[:3, :3] = mat.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _pos_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
    return T[:3, 3].copy(), quat
