"""``paper-code``: the pipeline of the authors' published simulation code (github.com/hzhang61/us_calibration,
folder ``multiActivePoints_AXXB_simulation``), as opposed to ``paper``, the paper's eq. 14 as printed.

What the code does, and what this module does the same way:

- rolls (``funRecoverA_2invariants.m``): every roll ``v_i`` about the image x-axis is fitted JOINTLY, by one
  ``lsqnonlin`` over all ordered pose pairs ``i != j``, with the midplane pose's full pose fixed. Per pair the
  residuals are ``theta_B - theta_A`` (rad) and ``d_B - d_A`` (mm), unweighted, of the relative motions
  ``A_ij = F_i^-1 F_j`` (``F = partial @ Rx(v)``, image_to_phantom) and ``B_ij = T_i^-1 T_j`` (T_base_tcp).
  A pair and its reverse have the same invariants, so the unordered pairs used here give the same minimiser;
- X (``solveAXXB.m``, ``funAXXB.m``): ``lsqnonlin`` of ``A_ij Y = Y B_ij`` over all ordered pairs, with
  ``Y = X^-1`` (tcp_to_image), residuals the ZYX Euler angles (deg, ``decompose_rotation_d.m``) of
  ``R_{AY} R_{YB}^T`` and the translation difference ``t_{AY} - t_{YB}`` (mm), unweighted.

What differs, because a real calibration has no truth: the code starts the roll fit at the true roll offsets
(``initV2 = [0 x(2:eposes)]``, ``x`` from ``partA * inv(subA)``), each per-pose registration
(``funRecoverPartialA.m``, ``funRecoverPartialA_OneMidPlane.m``: lateral, range and a free elevation per point)
at the true pose, and the AX=XB fit at 5 random points; here the partial poses and the midplane pose's roll
are mapcal's (``registration.register_partial``, paper eq. 23, as for ``paper``), the rolls start at mapcal's
star estimate (``invariants.recover_rolls``) and X at Tsai-Lenz over all pairs. The
code's ``param_extract2.m`` sets ``d = |t|`` below 0.07 rad; here ``d = t . n`` at every angle
(``geometry.screw_invariants``). Solver: ``scipy.optimize.least_squares`` (trust-region reflective, as
``lsqnonlin``'s default). No code of the authors' is copied.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .geometry import invert, make_transform, screw_invariants
from .handeye import pose_pairs, solve_handeye_poses
from .registration import roll_transform

FD_STEP_RAD = 1e-7


def _roll_residuals(partial_i, partial_j, rolls_i, rolls_j, theta_b, d_b) -> np.ndarray:
    """(P, 2) invariant mismatches [theta_B - theta_A (rad), d_B - d_A (mm)] of pairs with the given rolls."""
    motion = invert(partial_i @ roll_transform(rolls_i)) @ partial_j @ roll_transform(rolls_j)
    theta_a, d_a = screw_invariants(motion)
    return np.stack([theta_b - theta_a, d_b - d_a], axis=-1)


def joint_rolls(partial_image_to_phantom: np.ndarray, tcp_to_base: np.ndarray, reference: int,
                reference_roll: float, start_rolls: np.ndarray) -> np.ndarray:
    """Rolls ``(G,)`` (rad) of partial poses ``(G, 4, 4)`` fitted jointly over all pose pairs (the authors'
    ``funRecoverA_2invariants.m``); pose ``reference`` keeps ``reference_roll``; the others start at
    ``start_rolls (G,)``. ``tcp_to_base``: (G, 4, 4) T_base_tcp, mm."""
    n = len(partial_image_to_phantom)
    pairs = pose_pairs(n, "all")
    i, j = pairs[:, 0], pairs[:, 1]
    theta_b, d_b = screw_invariants(invert(tcp_to_base[i]) @ tcp_to_base[j])
    free = np.delete(np.arange(n), reference)
    column = np.full(n, -1)
    column[free] = np.arange(len(free))
    pi, pj = partial_image_to_phantom[i], partial_image_to_phantom[j]

    def full(v):
        rolls = np.full(n, float(reference_roll))
        rolls[free] = v
        return rolls

    def fun(v):
        r = full(v)
        return _roll_residuals(pi, pj, r[i], r[j], theta_b, d_b).ravel()

    def jac(v):
        # each pair depends on two rolls only: forward differences pair by pair (3 evaluations, not G)
        r = full(v)
        base = _roll_residuals(pi, pj, r[i], r[j], theta_b, d_b)
        d_i = (_roll_residuals(pi, pj, r[i] + FD_STEP_RAD, r[j], theta_b, d_b) - base) / FD_STEP_RAD
        d_j = (_roll_residuals(pi, pj, r[i], r[j] + FD_STEP_RAD, theta_b, d_b) - base) / FD_STEP_RAD
        out = np.zeros((len(pairs), 2, len(free)))
        rows = np.arange(len(pairs))
        for cols, deriv in ((column[i], d_i), (column[j], d_j)):
            ok = cols >= 0
            out[rows[ok], :, cols[ok]] = deriv[ok]
        return out.reshape(-1, len(free))

    start = np.asarray(start_rolls, dtype=float)[free]
    sol = least_squares(fun, start, jac=jac, method="trf")
    return np.angle(np.exp(1j * full(sol.x)))


def _axxb_residuals(tcp_to_image: np.ndarray, image_motions: np.ndarray, tcp_motions: np.ndarray) -> np.ndarray:
    """(P, 6) residuals of ``A Y = Y B``: ZYX Euler angles (deg) of ``R_AY R_YB^T`` as [x, y, z], then
    ``t_AY - t_YB`` (mm)."""
    ay, yb = image_motions @ tcp_to_image, tcp_to_image @ tcp_motions
    rel = ay[:, :3, :3] @ np.swapaxes(yb[:, :3, :3], 1, 2)
    euler = Rotation.from_matrix(rel).as_euler("ZYX", degrees=True)[:, ::-1]
    return np.concatenate([euler, ay[:, :3, 3] - yb[:, :3, 3]], axis=1)


def authors_axxb(tcp_to_base: np.ndarray, image_to_phantom: np.ndarray, start_image_to_tcp: np.ndarray) -> np.ndarray:
    """X = image_to_tcp (4, 4), mm, minimising the authors' ``funAXXB.m`` cost over all ordered pose pairs
    from ``start_image_to_tcp``. Poses ``(G, 4, 4)``: T_base_tcp and image_to_phantom, mm."""
    n = len(tcp_to_base)
    i, j = np.nonzero(~np.eye(n, dtype=bool))  # ordered pairs i != j, as the code loops
    image_motions = invert(image_to_phantom[i]) @ image_to_phantom[j]
    tcp_motions = invert(tcp_to_base[i]) @ tcp_to_base[j]
    y0 = invert(start_image_to_tcp)

    def tcp_to_image(v):
        return make_transform(Rotation.from_rotvec(v[:3]).as_matrix() @ y0[:3, :3], y0[:3, 3] + v[3:])

    sol = least_squares(lambda v: _axxb_residuals(tcp_to_image(v), image_motions, tcp_motions).ravel(),
                        np.zeros(6), method="trf")
    return invert(tcp_to_image(sol.x))


def paper_code_poses(obs, cfg, roll_start: Callable | None = None):
    """(groups, image_to_phantom (G, 4, 4)) with the linear array's rolls from the all-pairs joint fit.

    ``roll_start(groups (registration.PoseGroups), partial (G, 4, 4)) -> (G,)`` replaces the star start (evaluation code only:
    the study uses it to measure what a start at the true rolls changes)."""
    from . import fit as est
    from .registration import pose_groups, register_partial
    from .invariants import recover_rolls

    if not obs.is_linear:
        return est.image_poses(obs, cfg)
    obs = est.registrable(obs)
    g = pose_groups(obs)
    partial, _ = register_partial(
        g.take(obs.image_mm[:, 0]), g.take(obs.range_mm), g.phantom_mm, g.mask.astype(float),
        sigma_lateral_mm=cfg.noise.lateral_mm, sigma_range_mm=cfg.noise.range_mm, ids=g.ids,
    )
    ref, ref_roll = est._midplane_roll(obs, g, partial)
    if roll_start is None:
        start = recover_rolls(partial, g.tcp_to_base, ref, ref_roll, pairing="star")
    else:
        start = np.asarray(roll_start(g, partial), dtype=float)
    rolls = joint_rolls(partial, g.tcp_to_base, ref, ref_roll, start)
    return g, partial @ roll_transform(rolls)


def paper_code(obs, cfg, roll_start: Callable | None = None):
    """The authors' code (github hzhang61/us_calibration): all-pairs joint roll fit, their AX=XB fit.

    Through the estimators' observability gate (estimators._result): Unobservable above the configured SD."""
    from . import fit as est

    est.check_observations(obs, cfg)
    groups, a = paper_code_poses(obs, cfg, roll_start)
    x0 = solve_handeye_poses(groups.tcp_to_base, a, "tsai", pairs="all")
    x = authors_axxb(groups.tcp_to_base, a, x0)
    return est._result("paper-code", obs, cfg, x, used=est.registrable(obs))
