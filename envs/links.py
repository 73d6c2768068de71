"""The simulated rig's drawing for the recording: its MuJoCo bodies, posed from the live state or (for the
motion between acquisitions) from the physical arm's DH chain. The composition root (mapcal.cli.rig) builds it
and hands it to the recorder (mapcal.outputs.recording), which knows nothing of MuJoCo."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration.geometry import make_transform
from mapcal.kinematics import fk_dh

_PRIMITIVES = {2: "spheres", 3: "capsules", 5: "cylinders", 6: "boxes", 0: "planes"}


def _rgba(c) -> np.ndarray:
    return (np.clip(np.asarray(c, float), 0, 1) * 255).round().astype(np.uint8)


class MujocoLinks:
    """Rig bodies from a MuJoCo state (simulation). Bodies welded together move as one: each weld group (an arm
    link with whatever is clamped to it, the probe on wrist 3) is one moving frame whose pose (Base, m) is read
    from ``data``; every body's visual geoms (groups 0-2) are logged once, in its group's frame.

    For the motion between acquisitions, poses at many joint vectors at once come from the physical arm's DH
    chain (``dh`` with joint offsets ``dtheta``, rad): each group sits at a fixed pose in its joint's DH frame,
    read from the state once. ``tcp_in_flange`` (4x4, m) places the TCP on the flange site."""

    from_state = True  # poses from the live MuJoCo state (the recorder passes no q)

    def __init__(self, model, data, qpos_adr, flange_site: str, tcp_in_flange: np.ndarray, dh, dtheta=None):
        self.model, self.data, self.qpos_adr = model, data, np.asarray(qpos_adr)
        self._fk, self._dh = fk_dh, dh
        self._dtheta = np.zeros(6) if dtheta is None else np.asarray(dtheta, float)
        visual = [g for g in range(model.ngeom) if model.geom_group[g] <= 2 and model.geom_type[g] in _PRIMITIVES]
        self._geoms = visual
        self.moving = sorted({int(model.body_weldid[model.geom_bodyid[g]]) for g in visual} - {0})

        def name(b: int) -> str:
            parts = (model.body(b).name or "world").split("/")
            return "_".join(p for p in (parts[1:] if len(parts) > 1 else parts) if p)  # without the robot prefix

        self.names = {b: name(b) for b in range(model.nbody)}
        # each moving group's fixed pose in the DH frame of the arm joint that turns it, and the TCP's in frame 6
        F = self._chain(data.qpos[self.qpos_adr])[0]
        joint_of = {int(model.jnt_qposadr[j]): j for j in range(model.njnt)}
        order = {int(joint_of[int(a)]): i for i, a in enumerate(self.qpos_adr)}  # joint id -> arm joint index
        self._frame, offsets = [], []
        for b in self.moving:
            j = order[int(model.body_jntadr[b])]
            self._frame.append(j + 1)
            offsets.append(np.linalg.inv(F[j + 1]) @ make_transform(data.xmat[b].reshape(3, 3), data.xpos[b]))
        site = model.site(flange_site).id
        tcp = make_transform(data.site_xmat[site].reshape(3, 3), data.site_xpos[site]) @ np.asarray(tcp_in_flange, float)
        self._frame.append(6)
        offsets.append(np.linalg.inv(F[6]) @ tcp)
        self._offsets = np.array(offsets)

    def _chain(self, q) -> np.ndarray:
        """DH frames 0..6 of the physical arm, (k, 7, 4, 4), for arm joints q (k, 6) rad."""
        return self._fk(np.atleast_2d(q) + self._dtheta, self._dh, all_frames=True)

    def geometry(self, rr) -> dict[str, list]:
        """{entity below world/rig: [(kind, archetype)]}: each body's visual geoms in its weld group's frame
        (m), under ``<group>/<body>``, or in the world frame under ``<body>`` for what is welded to the world."""
        m, d = self.model, self.data
        groups: dict[tuple[str, str], list[int]] = {}
        for g in self._geoms:
            body = int(m.geom_bodyid[g])
            root = int(m.body_weldid[body])
            key = (self.names[body] if root == 0 else f"{self.names[root]}/{self.names[body]}",
                   _PRIMITIVES[int(m.geom_type[g])])
            groups.setdefault(key, []).append(g)
        out: dict[str, list] = {}
        for (entity, kind), gs in groups.items():
            root = int(m.body_weldid[m.geom_bodyid[gs[0]]])
            R0, p0 = d.xmat[root].reshape(3, 3), d.xpos[root]
            rot = Rotation.from_matrix(R0.T @ d.geom_xmat[gs].reshape(-1, 3, 3))
            pos, quat, size = (d.geom_xpos[gs] - p0) @ R0, rot.as_quat(), m.geom_size[gs]
            rgba = np.array([m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g] for g in gs])
            colors = _rgba(rgba)
            fill = "transparentfillmajorwireframe" if rgba[:, 3].min() < 0.5 else "solid"
            if kind == "boxes":
                arch = rr.Boxes3D(centers=pos, half_sizes=size, quaternions=quat, colors=colors, fill_mode=fill)
            elif kind == "planes":
                half = np.column_stack([size[:, 0], size[:, 1], np.full(len(gs), 1e-4)])
                arch = rr.Boxes3D(centers=pos, half_sizes=half, quaternions=quat, colors=colors, fill_mode="majorwireframe")
            elif kind == "cylinders":
                arch = rr.Cylinders3D(centers=pos, radii=size[:, 0], lengths=2 * size[:, 1], quaternions=quat,
                                      colors=colors, fill_mode=fill)
            elif kind == "capsules":  # rerun's capsule starts at its origin and runs along +z
                arch = rr.Capsules3D(translations=pos - rot.apply([0.0, 0.0, 1.0]) * size[:, 1:2], radii=size[:, 0],
                                     lengths=2 * size[:, 1], quaternions=quat, colors=colors)
            else:
                arch = rr.Ellipsoids3D(centers=pos, half_sizes=np.repeat(size[:, :1], 3, axis=1), quaternions=quat,
                                       colors=colors, fill_mode=fill)
            out.setdefault(entity, []).append((kind, arch))
        return out

    def poses(self, q: np.ndarray | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
        """Names, positions (n, 3) m and quaternions (n, 4) xyzw, Base frame, of the moving groups, from the
        live state."""
        return ([self.names[b] for b in self.moving], self.data.xpos[self.moving].copy(),
                np.roll(self.data.xquat[self.moving], -1, axis=-1))  # quaternions wxyz -> xyzw

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For arm joints ``q`` (k, 6) rad: positions (k, n + 1, 3) m and quaternions (k, n + 1, 4) xyzw of the
        moving groups and then the TCP, Base frame."""
        T = self._chain(q)[:, self._frame] @ self._offsets  # (k, n + 1, 4, 4)
        quat = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(T.shape[:2] + (4,))
        return T[..., :3, 3], quat

    def static_poses(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """Entities with a fixed pose: none (what is welded to the world is logged in the world frame)."""
        return [], np.zeros((0, 3)), np.zeros((0, 4))


def sim_arm_links(arm) -> MujocoLinks:
    """The drawing of a :class:`envs.arm.SimulatedArm`: its MuJoCo bodies, moved between acquisitions by the
    simulated physical arm's own DH chain (its DH error included)."""
    from envs.arm import perturbed_dh

    return MujocoLinks(arm.model, arm.data, arm.scene.qpos_adr, arm.scene.flange_site, arm.scene.tcp_in_flange,
                       perturbed_dh(arm.dh, arm.true_dh_delta), arm.true_dh_delta[:, 0])
