"""The measurement model shared by the joint maximum-likelihood fit and the Cramér-Rao bound.

Unknowns: X = image_to_tcp (4x4, mm) and the element position ``c`` in Base (mm). The element's image position
at acquisition n is ``p_n = X^-1 T_base_tcp(n)^-1 c``. Each row contributes up to three whitened residuals:

- slot 0, lateral: ``(p_x - lateral) / sigma_lateral``;
- slot 1: bi-plane rows ``(p_y - axial) / sigma_axial``; linear-array and midplane rows
  ``(sqrt(p_y^2 + p_z^2) - range) / sigma_range``;
- slot 2: bi-plane rows ``(p_z - elevation) / sigma_elevation``; midplane rows ``p_z / sigma_midplane``;
  linear-array rows have none (weight 0).

Perturbations: X's rotation is updated on the left, ``R_X <- exp(delta) R_X`` with ``delta`` a rotation vector
in the TCP frame (rad), then X's translation (mm), then ``c`` (mm): 9 parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.config import NoiseModel

from .geometry import make_transform, skew
from .observations import Observations


@dataclass(frozen=True)
class MeasurementSet:
    """Observations arranged for the model: measurements (n, 3), weights (n, 3) = 1/sigma (0 = unused),
    which rows use range in slot 1 (n,), the TCP rotations (n, 3, 3) and positions (n, 3, mm), and ``offset_gain``
    (n, 3): what a range offset does to each slot (the rows' Observations.offset_gain where measured: the lateral
    position moves too where the receiving aperture is not symmetric; else 0, 1, 0)."""

    value: np.ndarray
    weight: np.ndarray
    uses_range: np.ndarray
    rot_tcp: np.ndarray
    t_tcp_mm: np.ndarray
    offset_gain: np.ndarray | None = None

    @classmethod
    def from_observations(cls, obs: Observations, noise: NoiseModel) -> "MeasurementSet":
        n = len(obs)
        full, midplane = obs.full, obs.midplane
        uses_range = ~full | midplane  # linear-array and midplane rows measure range
        value = np.zeros((n, 3))
        weight = np.zeros((n, 3))
        value[:, 0] = obs.image_mm[:, 0]
        weight[:, 0] = 1.0 / noise.lateral_mm
        value[:, 1] = np.where(uses_range, obs.range_mm, obs.image_mm[:, 1])
        weight[:, 1] = np.where(uses_range, 1.0 / noise.range_mm, 1.0 / noise.axial_mm)
        value[:, 2] = np.where(full, obs.image_mm[:, 2], 0.0)
        sigma_z = np.where(midplane, noise.midplane_mm, noise.elevation_mm)
        weight[:, 2] = np.where(full, 1.0 / sigma_z, 0.0)
        b = obs.tcp_to_base_mm
        gain = np.tile([0.0, 1.0, 0.0], (n, 1))
        if obs.offset_gain is not None:
            measured = np.isfinite(obs.offset_gain).all(axis=1) & ~midplane  # a midplane row: its lateral only
            gain[measured] = obs.offset_gain[measured]
            gain[~full, 2] = 0.0
            lateral_only = np.isfinite(obs.offset_gain[:, 0]) & midplane
            gain[lateral_only, 0] = obs.offset_gain[lateral_only, 0]
        return cls(np.nan_to_num(value), weight, uses_range, b[:, :3, :3], b[:, :3, 3], gain)

    @property
    def gain(self) -> np.ndarray:
        """(n, 3) offset_gain, defaulting to [0, 1, 0] per row."""
        return np.tile([0.0, 1.0, 0.0], (len(self.value), 1)) if self.offset_gain is None else self.offset_gain


def predict(ms: MeasurementSet, image_to_tcp: np.ndarray, element_mm: np.ndarray):
    """Predicted image positions p (n, 3) and the element in TCP q (n, 3), mm."""
    rx, tx = image_to_tcp[:3, :3], image_to_tcp[:3, 3]
    q = np.einsum("nji,nj->ni", ms.rot_tcp, element_mm - ms.t_tcp_mm)
    p = (q - tx) @ rx
    return p, q


#: the joint fit's optional nuisance parameters, in this order: a slot-1 measurement (range or axial) is modelled as
#: (1 + range_scale)·model + g·range_offset_mm, plus g·range_offset_linear_mm on the linear array's range rows (that
#: array's offset beyond the bi-plane rows'), the lateral and elevation ones as model + g_lateral·(the same
#: offsets) and model + g_elevation·range_offset_mm, with the row's offset_gain (g_lateral, g, g_elevation) (default
#: (0, 1, 0)); a system delay d makes range_offset_mm = c·d (c: the assumed speed)
NUISANCES = ("range_offset_mm", "range_offset_linear_mm", "range_scale")


def nuisance_jacobian(ms: MeasurementSet, image_to_tcp, element_mm) -> np.ndarray:
    """(n, 3, 3) d(whitened residual)/d[NUISANCES]: the scale in slot 1, the offsets through the rows' gains."""
    p, _ = predict(ms, image_to_tcp, element_mm)
    jac = np.zeros((len(p), 3, len(NUISANCES)))
    w, g = ms.weight[:, 1], ms.gain
    jac[:, 0, 0] = ms.weight[:, 0] * g[:, 0]  # the lateral position moves too (an asymmetric aperture)
    jac[:, 0, 1] = np.where(ms.uses_range, ms.weight[:, 0] * g[:, 0], 0.0)
    jac[:, 1, 0] = w * g[:, 1]
    jac[:, 2, 0] = ms.weight[:, 2] * g[:, 2]
    jac[:, 1, 1] = np.where(ms.uses_range, w * g[:, 1], 0.0)
    jac[:, 1, 2] = w * np.where(ms.uses_range, np.hypot(p[:, 1], p[:, 2]), p[:, 1])
    return jac


def residuals(ms: MeasurementSet, image_to_tcp, element_mm, *, jacobian: bool = False, nuisance=None):
    """Whitened residuals (n, 3) and, if asked, their Jacobian (n, 3, 9) w.r.t. [delta, t_X, c]; ``nuisance``
    (3,) the NUISANCES' values (None: 0)."""
    rx, tx = image_to_tcp[:3, :3], image_to_tcp[:3, 3]
    p, q = predict(ms, image_to_tcp, element_mm)
    rho = np.hypot(p[:, 1], p[:, 2])
    model = np.stack([p[:, 0], np.where(ms.uses_range, rho, p[:, 1]), p[:, 2]], axis=1)
    scale = 1.0
    if nuisance is not None:
        scale, g = 1.0 + nuisance[2], ms.gain
        model[:, 0] = model[:, 0] + g[:, 0] * (nuisance[0] + np.where(ms.uses_range, nuisance[1], 0.0))
        model[:, 2] = model[:, 2] + g[:, 2] * nuisance[0]
        model[:, 1] = model[:, 1] * scale + g[:, 1] * (nuisance[0] + np.where(ms.uses_range, nuisance[1], 0.0))
    res = ms.weight * (model - ms.value)
    if not jacobian:
        return res, None
    dp = np.empty((len(p), 3, 9))
    dp[:, :, 0:3] = np.einsum("ji,njk->nik", rx, skew(q - tx))  # R_X^T [q - t]x
    dp[:, :, 3:6] = -rx.T
    dp[:, :, 6:9] = np.einsum("ji,nkj->nik", rx, ms.rot_tcp)  # R_X^T R_B^T
    safe = np.maximum(rho, 1e-12)
    drho = (p[:, 1, None] * dp[:, 1] + p[:, 2, None] * dp[:, 2]) / safe[:, None]
    jac = dp.copy()
    jac[:, 1] = np.where(ms.uses_range[:, None], drho, dp[:, 1]) * scale
    return res, jac * ms.weight[..., None]


def update(image_to_tcp: np.ndarray, element_mm: np.ndarray, step: np.ndarray):
    """Apply a 9-parameter step [delta (rad, TCP frame), dt_X (mm), dc (mm)]."""
    rot = Rotation.from_rotvec(step[:3]).as_matrix() @ image_to_tcp[:3, :3]
    return make_transform(rot, image_to_tcp[:3, 3] + step[3:6]), element_mm + step[6:9]


def fisher_information(ms: MeasurementSet, image_to_tcp, element_mm) -> np.ndarray:
    """(9, 9) Fisher information of [delta, t_X, c] for Gaussian noise with the MeasurementSet's sigmas."""
    _, jac = residuals(ms, image_to_tcp, element_mm, jacobian=True)
    j = jac.reshape(-1, 9)
    return j.T @ j
