"""Geometric simulation of a MAP-phantom calibration data set (evaluation and tests only).

Everything here knows the truth; estimators never import it. A data set is a list of TCP poses (pose groups of
pure Base-frame translations), the image measurement of the element at each, and the ``SyntheticTruth``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.config import HOME_Q, NoiseModel
from mapcal.kinematics import fk_dh, fk_dh_perturbed

from .geometry import apply, invert, make_transform, transform_to_pose
from .observations import Observations


@dataclass(frozen=True)
class SyntheticTruth:
    image_to_tcp: np.ndarray  # (4, 4), mm
    element_in_base_mm: np.ndarray  # (3,)
    image_mm: np.ndarray  # (n, 3) noise-free image positions of the element at each acquisition


def grid_rotations(step_deg: float = 5.0, steps: int = 5) -> Rotation:
    """``steps**3`` orientations: rotations about x, y and z of a reference frame, centred on 0 in
    ``step_deg`` steps (the paper's 125-pose protocol for the defaults). Composed as Rx·Ry·Rz."""
    angles = (np.arange(steps) - (steps - 1) / 2) * step_deg
    ax, ay, az = np.meshgrid(angles, angles, angles, indexing="ij")
    return Rotation.from_euler("XYZ", np.stack([ax.ravel(), ay.ravel(), az.ravel()], axis=1), degrees=True)


def random_rotations(n: int, max_deg: float, rng: np.random.Generator) -> Rotation:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_deg, size=(n, 1))))


def phantom_offsets_mm(n_points: int = 5, spacing_mm: float = 10.0, layout: str = "tetrahedron") -> np.ndarray:
    """Robot translations (Base frame, mm) that make the virtual phantom, ``(n_points, 3)``; row 0 is zero.

    ``tetrahedron``: the centre and the vertices of a regular tetrahedron whose edges are ``spacing_mm``
    (5 points, non-coplanar). ``grid``: the paper's planar layout, 2 x (n/2) points at ``spacing_mm``.
    """
    if layout == "tetrahedron":
        if n_points != 5:
            raise ValueError("the tetrahedron layout has 5 points")
        v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
        v *= spacing_mm / np.linalg.norm(v[0] - v[1])
        return np.vstack([np.zeros(3), v])
    if layout == "grid":
        if n_points % 2:
            raise ValueError("the grid layout needs an even number of points")
        i, j = np.divmod(np.arange(n_points), 2)
        return np.stack([j * spacing_mm, i * spacing_mm, np.zeros(n_points)], axis=1)
    raise ValueError(f"unknown phantom layout {layout!r}")


def random_image_to_tcp(rng: np.random.Generator, max_deg: float = 180.0, max_mm: float = 150.0) -> np.ndarray:
    rot = random_rotations(1, max_deg, rng).as_matrix()[0]
    return make_transform(rot, rng.uniform(-max_mm, max_mm, size=3))


def simulate(
    image_to_tcp: np.ndarray,
    rotations: Rotation,
    offsets_mm: np.ndarray,
    rng: np.random.Generator,
    *,
    noise: NoiseModel | None = None,
    array: str = "biplane",
    target_image_mm=(0.0, 30.0, 0.0),
    target_spread_mm=(5.0, 5.0, 1.5),
    element_in_base_mm=(400.0, 100.0, 50.0),
    reference_rotation: Rotation | None = None,
    midplane: tuple[int, int] = (0, 0),
    tcp_noise_mm: float = 0.0,
    tcp_noise_deg: float = 0.0,
    dh_delta: np.ndarray | None = None,
    robot: str = "ur5",
) -> tuple[Observations, SyntheticTruth]:
    """Simulate ``len(rotations)`` pose groups of ``len(offsets_mm)`` acquisitions each.

    At group g the TCP orientation is ``reference_rotation * rotations[g]`` and the position puts the element
    at a random image point around ``target_image_mm`` (spread ``target_spread_mm``) for the group's first
    acquisition. ``noise`` adds Gaussian measurement noise (None: noise-free). ``array`` is "biplane" (lateral,
    axial, elevation) or "linear" (lateral, range; the acquisition ``midplane = (group, point)`` is placed in
    the midplane and reported with elevation 0). ``tcp_noise_mm`` / ``tcp_noise_deg`` (SD per axis) perturb the recorded TCP pose (robot error).
    ``dh_delta`` (6, 4): the arm (``robot``, the TCP at its flange) has this DH error
    (mapcal.kinematics.fk_dh_perturbed): the table records the joint readings q that put the nominal arm at each
    planned pose and that pose, while the image sees the element from the pose the perturbed arm reaches at q.
    """
    if array not in ("biplane", "linear"):
        raise ValueError(f"array must be 'biplane' or 'linear', not {array!r}")
    ref = reference_rotation or Rotation.from_euler("x", 180.0, degrees=True)
    rot_tcp = (ref * rotations).as_matrix()  # (G, 3, 3) TCP orientation in Base
    n_groups, n_points = len(rot_tcp), len(offsets_mm)
    c = np.asarray(element_in_base_mm, dtype=float)
    target = np.asarray(target_image_mm) + rng.uniform(-1, 1, size=(n_groups, 3)) * np.asarray(target_spread_mm)
    x_p = apply(image_to_tcp, target)  # (G, 3): the first acquisition's element position in TCP, mm
    t_group = c - np.einsum("gij,gj->gi", rot_tcp, x_p)  # Base-frame TCP position of each group, mm
    t = t_group[:, None, :] + np.asarray(offsets_mm)[None, :, :]  # (G, K, 3)
    tcp_to_base = make_transform(np.repeat(rot_tcp[:, None], n_points, axis=1), t)  # (G, K, 4, 4)
    p_true = apply(invert(tcp_to_base @ image_to_tcp), c)  # (G, K, 3)
    midplane_error = 0.0
    if array == "linear":
        # the midplane search moved group g0 along the image's elevation axis until point k0 was in plane;
        # it is off by the midplane detection error
        g0, k0 = midplane
        midplane_error = 0.0 if noise is None else float(rng.normal(scale=noise.midplane_mm))
        elevation_axis = rot_tcp[g0] @ image_to_tcp[:3, 2]
        t[g0] += (p_true[g0, k0, 2] - midplane_error) * elevation_axis
        tcp_to_base = make_transform(np.repeat(rot_tcp[:, None], n_points, axis=1), t)
        p_true = apply(invert(tcp_to_base @ image_to_tcp), c)
    pose_id = np.repeat(np.arange(n_groups), n_points)
    point_id = np.tile(np.arange(n_points), n_groups)
    p_true = p_true.reshape(-1, 3)
    recorded = tcp_to_base.reshape(-1, 4, 4).copy()
    q = None
    if dh_delta is not None:
        q = joint_readings(recorded, robot)
        error = fk_dh_perturbed(q, robot, dh_delta) @ invert(fk_dh(q, robot))  # Base frame, m
        error[:, :3, 3] *= 1e3
        p_true = apply(invert(error @ recorded @ image_to_tcp), c)
    if tcp_noise_mm or tcp_noise_deg:
        drot = Rotation.from_rotvec(rng.normal(scale=np.radians(tcp_noise_deg), size=(len(recorded), 3)))
        recorded[:, :3, :3] = drot.as_matrix() @ recorded[:, :3, :3]
        recorded[:, :3, 3] += rng.normal(scale=tcp_noise_mm, size=(len(recorded), 3))
    tcp_pose = transform_to_pose(recorded)
    meas = p_true.copy()
    rng_mm = np.hypot(p_true[:, 1], p_true[:, 2])
    if noise is not None:
        meas[:, 0] += rng.normal(scale=noise.lateral_mm, size=len(meas))
        meas[:, 1] += rng.normal(scale=noise.axial_mm, size=len(meas))
        meas[:, 2] += rng.normal(scale=noise.elevation_mm, size=len(meas))
        rng_mm = rng_mm + rng.normal(scale=noise.range_mm, size=len(meas))
    if array == "linear":
        meas[:, 1:] = np.nan
        i0 = midplane[0] * n_points + midplane[1]
        meas[i0, 1], meas[i0, 2] = rng_mm[i0], 0.0  # the midplane row: elevation reported as 0
        obs = Observations.build(pose_id, point_id, tcp_pose, meas, rng_mm, midplane=np.arange(len(meas)) == i0, q=q,
                                 robot=robot)
    else:
        obs = Observations.build(pose_id, point_id, tcp_pose, meas, midplane=np.zeros(len(meas), bool), q=q,
                                 robot=robot)
    return obs, SyntheticTruth(np.asarray(image_to_tcp, dtype=float), c, p_true)


def joint_readings(tcp_to_base_mm: np.ndarray, robot: str = "ur5", iterations: int = 30) -> np.ndarray:
    """(n, 6) joint angles (rad) that put the nominal arm's flange at each pose (n, 4, 4) mm: Newton steps on
    fk_dh from the arm's home (the branch nearest it); ValueError if a pose is not reached to 1e-9 m."""
    target = np.asarray(tcp_to_base_mm, dtype=float)
    q = np.tile(np.asarray(HOME_Q[robot]), (len(target), 1))
    h = 1e-7

    def pose_error(f):  # (..., 6): position (m), rotation vector (rad), target relative to f
        rot = Rotation.from_matrix((target[:, :3, :3] @ np.swapaxes(f[..., :3, :3], -1, -2)).reshape(-1, 3, 3))
        return np.concatenate([target[:, :3, 3] / 1e3 - f[..., :3, 3], rot.as_rotvec().reshape(f.shape[:-2] + (3,))], -1)

    for _ in range(iterations):
        err = pose_error(fk_dh(q, robot))
        if np.abs(err).max() < 1e-12:
            break
        moved = fk_dh(q[:, None, :] + h * np.eye(6), robot)  # (n, 6, 4, 4)
        jac = (err[:, None, :] - np.stack([pose_error(moved[:, k]) for k in range(6)], axis=1)) / h  # (n, 6 q, 6)
        q = q + np.linalg.solve(np.swapaxes(jac, 1, 2), err[..., None])[..., 0]
    if np.abs(pose_error(fk_dh(q, robot))).max() > 1e-9:
        raise ValueError(f"the {robot} cannot reach every pose (inverse kinematics did not converge)")
    return q
