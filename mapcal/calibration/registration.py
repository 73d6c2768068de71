"""Pose recovery for pose groups: the image pose ``image_to_phantom`` (A, paper eq. 3) of each group.

The virtual phantom of a group is minus the robot's Base-frame translations, so the phantom frame has the Base
axes: ``phantom_mm[k] = -(t_k - t_0)`` with ``t_k`` the TCP position (mm) of the group's k-th acquisition.
Every function is vectorised over groups: arrays are ``(G, K, ...)`` with a ``(G, K)`` weight mask, so groups
with fewer acquisitions are padded with weight 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.errors import InputError

from .geometry import apply, invert, make_transform, skew
from .observations import Observations


@dataclass(frozen=True)
class PoseGroups:
    """Acquisitions arranged by pose group (padded).

    ids:          (G,) group ids, sorted
    rows:         (G, K) row index into the Observations, -1 where padded
    mask:         (G, K) bool, True where a row exists
    tcp_to_base:  (G, 4, 4) T_base_tcp of each group's reference (first) acquisition, mm
    phantom_mm:   (G, K, 3) virtual phantom points in the phantom frame (Base axes), mm
    """

    ids: np.ndarray
    rows: np.ndarray
    mask: np.ndarray
    tcp_to_base: np.ndarray
    phantom_mm: np.ndarray

    def take(self, values: np.ndarray, fill=np.nan) -> np.ndarray:
        """Arrange per-row ``values (n, ...)`` as ``(G, K, ...)``."""
        out = np.asarray(values)[np.maximum(self.rows, 0)].astype(float)
        out[~self.mask] = fill
        return out


def pose_groups(obs: Observations) -> PoseGroups:
    ids, inverse, counts = np.unique(obs.pose, return_inverse=True, return_counts=True)
    order = np.lexsort((obs.point, inverse))
    slot = np.empty(len(obs), dtype=int)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot[order] = np.arange(len(obs)) - np.repeat(starts, counts)
    rows = np.full((len(ids), counts.max()), -1)
    rows[inverse, slot] = np.arange(len(obs))
    mask = rows >= 0
    tcp_to_base = obs.tcp_to_base_mm
    ref = tcp_to_base[rows[:, 0]]
    t = tcp_to_base[np.maximum(rows, 0), :3, 3]
    phantom = -(t - ref[:, None, :3, 3])
    phantom[~mask] = 0.0
    return PoseGroups(ids, rows, mask, ref, phantom)


def _check_points(points: np.ndarray, mask: np.ndarray, ids, what: str) -> None:
    count = mask.sum(axis=1)
    if (count < 3).any():
        g = int(np.flatnonzero(count < 3)[0])
        raise InputError(f"pose group {ids[g]} has {count[g]} {what}; registration needs at least 3")
    centred = np.where(mask[..., None], points - _wmean(points, mask)[:, None], 0.0)
    sv = np.linalg.svd(centred, compute_uv=False)
    flat = sv[:, 1] < 1e-6 * np.maximum(sv[:, 0], 1e-12) + 1e-9
    if flat.any():
        g = int(np.flatnonzero(flat)[0])
        raise InputError(f"pose group {ids[g]}: its {what} are collinear, so the rotation about their line is undetermined")


def _wmean(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    w = weights.astype(float)
    points = np.where(w[..., None] > 0, points, 0.0)  # padding holds NaN (PoseGroups.take): 0 * NaN is NaN
    return np.einsum("gk,gki->gi", w, points) / w.sum(axis=1, keepdims=True)


def register_points(image_mm: np.ndarray, phantom_mm: np.ndarray, weights: np.ndarray, ids=None) -> np.ndarray:
    """Least-squares rigid registration (Arun/Umeyama) per group: ``image_to_phantom`` ``(G, 4, 4)``.

    image_mm, phantom_mm: (G, K, 3) corresponding points; weights: (G, K), 0 for padding.
    Raises InputError for fewer than 3 points or collinear points.
    """
    ids = np.arange(len(image_mm)) if ids is None else ids
    mask = weights > 0
    _check_points(phantom_mm, mask, ids, "phantom points")
    _check_points(image_mm, mask, ids, "image points")
    w = np.where(mask, weights, 0.0)
    mi, mp = _wmean(image_mm, w), _wmean(phantom_mm, w)
    ci = np.where(mask[..., None], image_mm - mi[:, None], 0.0)
    cp = np.where(mask[..., None], phantom_mm - mp[:, None], 0.0)
    cov = np.einsum("gk,gki,gkj->gij", w, cp, ci)
    u, _, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    d = np.ones((len(cov), 3))
    d[:, 2] = sign
    rot = np.einsum("gij,gj,gjk->gik", u, d, vt)
    return make_transform(rot, mp - np.einsum("gij,gj->gi", rot, mi))


def _line_frame(direction: np.ndarray, origin: np.ndarray, phantom_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A frame with x along ``direction`` at ``origin`` whose y axis points to the phantom centroid."""
    u = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    towards = _wmean(phantom_mm, mask) - origin
    y = towards - np.einsum("gi,gi->g", towards, u)[:, None] * u
    small = np.linalg.norm(y, axis=1) < 1e-9
    if small.any():  # centroid on the line: any perpendicular will do
        alt = np.where(np.abs(u[:, :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
        y[small] = np.cross(u[small], alt[small])
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    return make_transform(np.stack([u, y, np.cross(u, y)], axis=-1), origin)


def register_partial(
    lateral_mm: np.ndarray,
    range_mm: np.ndarray,
    phantom_mm: np.ndarray,
    weights: np.ndarray,
    *,
    sigma_lateral_mm: float = 1.0,
    sigma_range_mm: float = 1.0,
    iterations: int = 30,
    ids=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear-array partial registration with unknown elevations (paper eq. 4-6).

    Each point is known only by its lateral position and its range from the array axis, so the image x-axis is
    a line in the phantom frame and the rotation about it is free. Returns ``partial_image_to_phantom``
    ``(G, 4, 4)`` (A*; its y axis is chosen towards the phantom centroid) and ``axis`` ``(G, 3)``, the phantom-
    frame direction of the image x-axis about which A* is undetermined: the true A is ``A* @ Rx(r)``.

    Closed-form start (x_k = u.(P_k - o) and |P_k - o|^2 = x_k^2 + D_k^2 are linear in u, u.o and o), then a
    batched Levenberg-Marquardt refinement of the weighted residuals.
    """
    ids = np.arange(len(phantom_mm)) if ids is None else ids
    mask = weights > 0
    count = mask.sum(axis=1)
    if (count < 4).any():
        g = int(np.flatnonzero(count < 4)[0])
        raise InputError(f"pose group {ids[g]} has {count[g]} linear-array points; partial registration needs at least 4")
    _check_points(phantom_mm, mask, ids, "phantom points")
    x, rho, P = np.where(mask, lateral_mm, 0.0), np.where(mask, range_mm, 0.0), phantom_mm
    m = mask.astype(float)
    # closed form: [P_k, -1] [u; s] = x_k, then  -2 (P_k - Pbar).o = (x^2+D^2 - mean) - (|P|^2 - mean), u.o = s
    M1 = np.concatenate([P, -np.ones_like(x)[..., None]], axis=-1) * m[..., None]
    us = _batched_lstsq(M1, x * m)
    u = us[:, :3] / np.linalg.norm(us[:, :3], axis=1, keepdims=True)
    s = us[:, 3] / np.linalg.norm(us[:, :3], axis=1)
    q = x**2 + rho**2 - np.einsum("gki,gki->gk", P, P)
    qbar = (q * m).sum(1, keepdims=True) / m.sum(1, keepdims=True)
    Pbar = _wmean(P, m)
    M2 = np.concatenate([-2.0 * (P - Pbar[:, None]) * m[..., None], u[:, None, :]], axis=1)
    r2 = np.concatenate([(q - qbar) * m, s[:, None]], axis=1)
    o = _batched_lstsq(M2, r2)
    # Levenberg-Marquardt on (rotation of u, o): 6 parameters, the rotation about u is in the null space
    wl, wr = m / sigma_lateral_mm, m / sigma_range_mm
    lam = np.full(len(P), 1e-3)
    for _ in range(iterations):
        res, jac = _partial_residuals(u, o, P, x, rho, wl, wr)
        h = np.einsum("gri,grj->gij", jac, jac)
        grad = np.einsum("gri,gr->gi", jac, res)
        cost = np.einsum("gr,gr->g", res, res)
        diag = np.einsum("gii->gi", h)
        # Marquardt damping plus a tiny ridge for the null direction (rotation about u itself)
        damp = lam[:, None] * diag + 1e-9 * diag.mean(axis=1, keepdims=True) + 1e-300
        step = -np.linalg.solve(h + damp[:, :, None] * np.eye(6), grad[..., None])[..., 0]
        u_new = u + np.cross(step[:, :3], u)
        u_new /= np.linalg.norm(u_new, axis=1, keepdims=True)
        o_new = o + step[:, 3:]
        new_cost = np.einsum("gr,gr->g", *[_partial_residuals(u_new, o_new, P, x, rho, wl, wr)[0]] * 2)
        better = new_cost <= cost
        u, o = np.where(better[:, None], u_new, u), np.where(better[:, None], o_new, o)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        if np.all(np.abs(step).max(axis=1) < 1e-13):
            break
    return _line_frame(u, o, P, mask), u


def _partial_residuals(u, o, P, x, rho, wl, wr):
    """Weighted residuals (G, 2K) and Jacobian (G, 2K, 6) w.r.t. [rotation of u (3), origin (3)]."""
    w = P - o[:, None]
    a = np.einsum("gki,gi->gk", w, u)
    v = w - a[..., None] * u[:, None]
    r = np.linalg.norm(v, axis=-1)
    vhat = v / np.maximum(r, 1e-12)[..., None]
    res = np.concatenate([wl * (a - x), wr * (r - rho)], axis=1)
    du = -skew(u)  # du = dphi x u = -[u]x dphi
    ja = np.concatenate([np.einsum("gki,gij->gkj", w, du), -np.broadcast_to(u[:, None], w.shape)], axis=-1)
    jr = np.concatenate([np.einsum("gki,gij->gkj", -a[..., None] * vhat, du), -vhat], axis=-1)
    jac = np.concatenate([wl[..., None] * ja, wr[..., None] * jr], axis=1)
    return res, jac


def _batched_lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares solutions of ``a[g] x = b[g]`` for ``a (G, m, n)``, ``b (G, m)`` via pseudo-inverse."""
    return np.einsum("gij,gj->gi", np.linalg.pinv(a), b)


def roll_from_midplane(partial_image_to_phantom: np.ndarray, image_mm: np.ndarray, phantom_mm: np.ndarray) -> np.ndarray:
    """Roll ``r`` (rad) about the image x-axis that makes ``A* @ Rx(r)`` map a midplane point to its phantom
    point (paper eq. 23). Arrays: ``(G, 4, 4)``, ``(G, 3)`` with elevation 0, ``(G, 3)``."""
    q = apply(invert(partial_image_to_phantom), phantom_mm)
    return np.arctan2(q[:, 2], q[:, 1]) - np.arctan2(image_mm[:, 2], image_mm[:, 1])


def roll_transform(roll: np.ndarray) -> np.ndarray:
    """Rotations ``Rx(roll)`` about the image x-axis as transforms ``(..., 4, 4)``."""
    roll = np.asarray(roll, dtype=float)
    rot = Rotation.from_rotvec(roll.reshape(-1, 1) * np.array([1.0, 0.0, 0.0])).as_matrix()
    return make_transform(rot.reshape(*roll.shape, 3, 3), np.zeros((*roll.shape, 3)))
