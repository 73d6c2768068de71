"""The real arm's drawing: arm links from joint angles alone (DH kinematics). The simulated rig draws itself
from its MuJoCo state (envs/links.py); the composition root (mapcal.cli.rig) hands either to the recorder."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


class DhLinks:
    """Arm links from joint angles alone (the real arm): DH frames 1..6 by closed-form forward kinematics
    (envs/kinematics.py), each link a capsule from the previous frame's origin to its own."""

    from_state = False  # poses from joint angles (the recorder passes q)

    def __init__(self, robot: str, radius_m: float = 0.035):
        from mapcal.kinematics import dh_link_transforms, fk_dh

        self.robot, self.radius_m, self._fk = robot, radius_m, fk_dh
        links = dh_link_transforms(np.zeros(6), robot)
        # the previous frame's origin in frame i: constant for a DH link (it does not depend on theta_i)
        self._tails = [np.linalg.inv(links[i])[:3, 3] for i in range(6)]
        self.moving = list(range(1, 7))
        self.names = {i: f"link_{i}" for i in self.moving}

    def geometry(self, rr) -> dict[str, list]:
        out = {"base": [("cylinders", rr.Cylinders3D(centers=[[0, 0, 0.04]], radii=[0.05], lengths=[0.08],
                                                     colors=[[130, 140, 150]]))]}
        for i in self.moving:
            tail = self._tails[i - 1]
            length = float(np.linalg.norm(tail))
            if length < 1e-6:
                out[self.names[i]] = [("spheres", rr.Ellipsoids3D(centers=[[0, 0, 0]], half_sizes=[[self.radius_m] * 3],
                                                                 colors=[[160, 170, 180]]))]
                continue
            quat = Rotation.align_vectors([tail / length], [[0.0, 0.0, 1.0]])[0].as_quat()
            out[self.names[i]] = [("capsules", rr.Capsules3D(translations=[[0, 0, 0]], lengths=[length],
                                                             radii=[self.radius_m], quaternions=[quat],
                                                             colors=[[160, 170, 180]]))]
        return out

    def poses(self, q: np.ndarray | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
        frames = self._fk(np.asarray(q, float), self.robot, all_frames=True)[..., 1:, :, :]  # (..., 6, 4, 4)
        quat = Rotation.from_matrix(frames[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(frames.shape[:-2] + (4,))
        return [self.names[i] for i in self.moving], frames[..., :3, 3], quat

    def static_poses(self):
        return ["base"], np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]])
