"""Closed-form UR forward kinematics from the standard DH tables (metres, radians).

Frames: the DH base frame, which is the UR controller's Base frame (the one ur_rtde reports poses in), and the DH
tool-flange frame (the ur_rtde TCP with a zero TCP offset). Standard DH: each link contributes
``Rz(theta_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DH:
    """A standard DH table (UR's published "DH parameters for calculations of kinematics and dynamics")."""

    name: str
    a: tuple[float, ...]
    d: tuple[float, ...]
    alpha: tuple[float, ...]


_HALF_PI = np.pi / 2
UR5 = DH("ur5", a=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0),
         d=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
         alpha=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0))
UR5E = DH("ur5e", a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
          d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
          alpha=(_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0))
TABLES = {"ur5": UR5, "ur5e": UR5E}


def dh_table(robot: str | DH) -> DH:
    return robot if isinstance(robot, DH) else TABLES[robot]


def dh_link_transforms(q: np.ndarray, robot: str | DH = "ur5") -> np.ndarray:
    """Per-link DH transforms, shape (..., 6, 4, 4): ``T[..., i]`` maps frame i+1 coordinates to frame i."""
    t = dh_table(robot)
    return _links(np.asarray(q, dtype=float), np.asarray(t.a), np.asarray(t.d), np.asarray(t.alpha))


def _links(q: np.ndarray, a: np.ndarray, d: np.ndarray, al: np.ndarray) -> np.ndarray:
    """Per-link DH transforms (..., 6, 4, 4) for joint angles and DH columns broadcastable to (..., 6)."""
    q, a, d, al = np.broadcast_arrays(q, a, d, al)
    ct, st = np.cos(q), np.sin(q)
    ca, sa = np.cos(al), np.sin(al)
    T = np.zeros(q.shape + (4, 4))
    T[..., 0, 0] = ct
    T[..., 0, 1] = -st * ca
    T[..., 0, 2] = st * sa
    T[..., 0, 3] = a * ct
    T[..., 1, 0] = st
    T[..., 1, 1] = ct * ca
    T[..., 1, 2] = -ct * sa
    T[..., 1, 3] = a * st
    T[..., 2, 1] = sa
    T[..., 2, 2] = ca
    T[..., 2, 3] = d
    T[..., 3, 3] = 1.0
    return T


def fk_dh(q: np.ndarray, robot: str | DH = "ur5", all_frames: bool = False) -> np.ndarray:
    """Flange pose(s) in the Base frame, (..., 4, 4), metres, for joint angles ``q`` (..., 6) in radians.

    Vectorised over leading axes. With ``all_frames`` returns (..., 7, 4, 4): DH frames 0 (Base) to 6 (flange).
    """
    return _chain(dh_link_transforms(q, robot), all_frames)


def _chain(links: np.ndarray, all_frames: bool = False) -> np.ndarray:
    out = [np.broadcast_to(np.eye(4), links.shape[:-3] + (4, 4))]
    for i in range(6):
        out.append(out[-1] @ links[..., i, :, :])
    return np.stack(out, axis=-3) if all_frames else out[-1]


def fk_dh_perturbed(q: np.ndarray, robot: str | DH, delta: np.ndarray) -> np.ndarray:
    """Flange pose(s) (..., 4, 4), metres, of an arm whose DH table is off by ``delta`` (..., 6, 4) = [δθ (rad),
    δd (m), δa (m), δα (rad)] per joint, for joint readings ``q`` (..., 6) rad (broadcast against delta's leading
    axes): fk_dh(q + δθ) with a + δa, d + δd, α + δα (the simulated arm's physical kinematics)."""
    t = dh_table(robot)
    delta = np.asarray(delta, dtype=float)
    links = _links(np.asarray(q, dtype=float) + delta[..., 0], np.add(t.a, delta[..., 2]), np.add(t.d, delta[..., 1]),
                   np.add(t.alpha, delta[..., 3]))
    return _chain(links)
