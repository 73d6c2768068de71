"""The simulated physical arm's DH error: a perturbed DH table and the MuJoCo model carrying it."""

from __future__ import annotations

from envs.scene import Scene

import mujoco
import numpy as np

from mapcal.kinematics import DH, dh_link_transforms, fk_dh

from .mjconv import _pos_quat, _rigid


def _link_constant(d: float, a: float, alpha: float, theta: float = 0.0) -> np.ndarray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha), metres."""
    return dh_link_transforms(np.full(6, theta), DH("link", a=(a,) * 6, d=(d,) * 6, alpha=(alpha,) * 6))[0]


def perturbed_dh(table: DH, delta: np.ndarray) -> DH:
    """The DH table with ``delta`` (6, 4) = [δθ, δd, δa, δα] per joint added (δθ is returned separately)."""
    return DH(f"{table.name}-perturbed",
              a=tuple(np.add(table.a, delta[:, 2])), d=tuple(np.add(table.d, delta[:, 1])),
              alpha=tuple(np.add(table.alpha, delta[:, 3])))


def _perturb_model(model: mujoco.MjModel, scene: Scene, table: DH, delta: np.ndarray) -> None:
    """Apply a DH perturbation (see module doc) to ``model`` in place, in the Base (= world) frame."""
    data = mujoco.MjData(model)
    qadr = scene.qpos_adr
    data.qpos[qadr] = scene.home_q
    mujoco.mj_kinematics(model, data)
    frames = fk_dh(scene.home_q, table, all_frames=True)  # (7, 4, 4): DH frames 0 (Base) .. 6 (flange)
    joint_bodies = [model.joint(n).bodyid[0] for n in scene.joint_names]
    for i, b in enumerate(joint_bodies):
        X_b = np.eye(4)
        X_b[:3, :3] = data.xmat[b].reshape(3, 3)
        X_b[:3, 3] = data.xpos[b]
        F = np.linalg.inv(X_b) @ frames[i + 1]  # DH frame i in body b (constant)
        C = _link_constant(table.d[i], table.a[i], table.alpha[i])
        Cp = _link_constant(table.d[i] + delta[i, 1], table.a[i] + delta[i, 2], table.alpha[i] + delta[i, 3],
                            delta[i, 0])
        G = F @ np.linalg.inv(C) @ Cp @ np.linalg.inv(F)  # the error expressed in body b
        for c in np.flatnonzero(model.body_parentid == b):
            if c == b:
                continue
            model.body_pos[c], model.body_quat[c] = _pos_quat(G @ _rigid(model.body_pos[c], model.body_quat[c]))
        if i == len(joint_bodies) - 1:  # the flange and tool sites sit on the last link
            for s in np.flatnonzero(model.site_bodyid == b):
                model.site_pos[s], model.site_quat[s] = _pos_quat(G @ _rigid(model.site_pos[s], model.site_quat[s]))
                model.site_sameframe[s] = 0  # the compiler's "same orientation as the body" shortcut no longer holds
