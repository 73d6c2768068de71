"""Bi-plane probe geometry in the image frame (mm): element centres, normals, lateral and elevation directions,
and lens parameters of the linear and the convex array.

Image frame: origin at the centre of the linear array's row of elements on the probe face; x lateral along the
linear array (increasing element index), y axial (depth), z = x × y elevational. For every array,
``lateral`` is the unit tangent along increasing element index, ``normals`` the unit facing direction and
``elevation = lateral × normal`` the lens (slice-thickness) direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.config import Config, ConvexArrayConfig, LinearArrayConfig, ProbeConfig, RigConfig


@dataclass(frozen=True)
class ArrayGeometry:
    """One array. Arrays are (n, 3); lengths in mm; directions are unit vectors in the image frame."""

    name: str
    positions_mm: np.ndarray
    normals: np.ndarray
    lateral: np.ndarray
    elevation: np.ndarray
    element_width_mm: float
    elevation_height_mm: float
    elevation_focus_mm: float

    @property
    def n_elements(self) -> int:
        return int(self.positions_mm.shape[0])


def linear_array(cfg: LinearArrayConfig) -> ArrayGeometry:
    n = cfg.n_elements
    pos = np.zeros((n, 3))
    pos[:, 0] = (np.arange(n) - (n - 1) / 2) * cfg.pitch_mm
    ones = np.ones((n, 1))
    return ArrayGeometry(
        "linear", pos, ones * [0.0, 1.0, 0.0], ones * [1.0, 0.0, 0.0], ones * [0.0, 0.0, 1.0],
        cfg.element_width_mm, cfg.elevation_height_mm, cfg.elevation_focus_mm,
    )


def convex_array(cfg: ConvexArrayConfig) -> ArrayGeometry:
    n = cfg.n_elements
    phi = (np.arange(n) - (n - 1) / 2) * cfg.pitch_mm / cfg.radius_mm
    c, s = np.cos(phi), np.sin(phi)
    zero = np.zeros(n)
    normals = np.stack([zero, c, s], axis=1)
    lateral = np.stack([zero, -s, c], axis=1)
    rot = Rotation.from_rotvec(np.deg2rad(cfg.rotation_deg)).as_matrix()
    centre = np.asarray(cfg.centre_mm, float)
    normals = normals @ rot.T
    lateral = lateral @ rot.T
    pos = centre + cfg.radius_mm * normals
    elevation = np.cross(lateral, normals)
    return ArrayGeometry(
        "convex", pos, normals, lateral, elevation,
        cfg.element_width_mm, cfg.elevation_height_mm, cfg.elevation_focus_mm,
    )


def arrays(probe: ProbeConfig) -> tuple[ArrayGeometry, ArrayGeometry]:
    """(linear, convex) geometry; the convex one exists even when ``probe.biplane`` is off."""
    return linear_array(probe.linear), convex_array(probe.convex)


def element_positions(probe: ProbeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(linear_elements_mm (n,3), linear_normals (n,3), convex_elements_mm (m,3), convex_normals (m,3))."""
    lin, cvx = arrays(probe)
    return lin.positions_mm, lin.normals, cvx.positions_mm, cvx.normals


def cad_image_to_tcp_mm(rig: RigConfig | Config) -> np.ndarray:
    """The nominal (CAD) X, image -> TCP, (4, 4) mm, from ``[rig]`` (a RigConfig or a whole Config): the only X
    the pipeline knows before calibrating; the simulated mount error is applied on top of it."""
    rig = getattr(rig, "rig", rig)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rig.cad_image_to_tcp_rotvec, float)).as_matrix()
    T[:3, 3] = rig.cad_image_to_tcp_mm
    return T
