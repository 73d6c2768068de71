"""Recovery of the linear array's 1-DOF rolls from screw invariants (paper eq. 13-14).

A partial pose ``A*_i`` (image_to_phantom, mm) is right for ``A_i = A*_i @ Rx(r_i)`` with one unknown roll
``r_i`` about the image x-axis. With one fully known pose ``A_k`` (the midplane pose), the relative motion
``A_k^-1 A_i`` must have the screw invariants (theta, d) of the robot's ``B_k^-1 B_i``. That is one equation
pair in one angle per pose: the angle is searched globally on a grid, every local minimum is refined, and
where two minima fit equally well the tie is broken by pairs with the other poses already recovered.
"""

from __future__ import annotations

import numpy as np

from .geometry import invert, screw_invariants
from .registration import roll_transform

GRID_POINTS = 720
#: the length (mm) that puts the d mismatch on the scale of the theta mismatch (rad) in the objective
LEVER_MM = 30.0


def _cost(ref_to_partial: np.ndarray, theta_b: np.ndarray, d_b: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Invariant mismatch for relative partial motions ``(..., 4, 4)`` and rolls ``(..., R)`` -> ``(..., R)``."""
    motion = ref_to_partial[..., None, :, :] @ roll_transform(roll)
    theta_a, d_a = screw_invariants(motion)
    return (theta_a - theta_b[..., None]) ** 2 + ((d_a - d_b[..., None]) / LEVER_MM) ** 2


def _grid_refine(ref_to_partial, theta_b, d_b, centre, half_width, levels=8, points=33):
    """Vectorised refinement of rolls ``centre (..., R)`` within ``+-half_width``: ``levels`` nested grids of
    ``points`` rolls, each spanning two steps of the previous one (final step ``half_width * (2/(points-1))**levels``;
    one cost evaluation per level, where a golden-section search needs two per step)."""
    best = centre
    offsets = np.linspace(-1.0, 1.0, points)
    width = half_width
    for _ in range(levels):
        trial = best[..., None] + width * offsets  # (..., R, points)
        cost = _cost(ref_to_partial[..., None, :, :], theta_b[..., None], d_b[..., None], trial)
        best = np.take_along_axis(trial, np.argmin(cost, axis=-1)[..., None], -1)[..., 0]
        width = 2 * width / (points - 1)
    return best, _cost(ref_to_partial, theta_b, d_b, best)


def _candidates(ref_to_partial, theta_b, d_b, n_keep=4):
    """Global search: rolls ``(..., n_keep)`` at the refined local minima, best first, and their costs."""
    grid = np.linspace(-np.pi, np.pi, GRID_POINTS, endpoint=False)
    cost = _cost(ref_to_partial, theta_b, d_b, np.broadcast_to(grid, (*theta_b.shape, GRID_POINTS)))
    is_min = (cost <= np.roll(cost, 1, axis=-1)) & (cost <= np.roll(cost, -1, axis=-1))
    ranked = np.argsort(np.where(is_min, cost, np.inf), axis=-1)[..., :n_keep]
    start = grid[ranked]
    roll, c = _grid_refine(ref_to_partial, theta_b, d_b, start, 2 * np.pi / GRID_POINTS)
    valid = np.take_along_axis(is_min, ranked, axis=-1)
    c = np.where(valid, c, np.inf)
    order = np.argsort(c, axis=-1)
    return np.take_along_axis(roll, order, -1), np.take_along_axis(c, order, -1)


def recover_rolls(
    partial_image_to_phantom: np.ndarray,
    tcp_to_base: np.ndarray,
    reference: int,
    reference_roll: float,
    *,
    pairing: str = "star",
) -> np.ndarray:
    """Rolls ``(G,)`` (rad) that complete the partial poses ``(G, 4, 4)`` given pose ``reference``'s roll.

    tcp_to_base: (G, 4, 4) T_base_tcp of each pose group, mm.
    pairing "star" (mapcal): every pose against the reference, ties broken against the other poses.
    pairing "chain" (the paper's eq. 14): consecutive pairs i, i+1 outward from the reference, each taking
    the global minimum given its neighbour.
    """
    n = len(partial_image_to_phantom)
    rolls = np.full(n, np.nan)
    rolls[reference] = reference_roll
    full_ref = partial_image_to_phantom[reference] @ roll_transform(reference_roll)
    if pairing == "chain":
        order = [(i, i - 1) for i in range(reference + 1, n)] + [(i, i + 1) for i in range(reference - 1, -1, -1)]
        for i, j in order:
            full_j = partial_image_to_phantom[j] @ roll_transform(rolls[j])
            theta_b, d_b = screw_invariants(invert(tcp_to_base[j]) @ tcp_to_base[i])
            cand, _ = _candidates(invert(full_j) @ partial_image_to_phantom[i], np.asarray(theta_b), np.asarray(d_b))
            rolls[i] = cand[0]
        return rolls
    if pairing != "star":
        raise ValueError(f"pairing must be 'star' or 'chain', not {pairing!r}")
    theta_b, d_b = screw_invariants(invert(tcp_to_base[reference]) @ tcp_to_base)
    cand, cost = _candidates(invert(full_ref) @ partial_image_to_phantom, theta_b, d_b)
    best = cand[:, 0]
    # ambiguous: a second minimum nearly as good (or the motion so small that the invariants barely change)
    ambiguous = (cost[:, 1] < 4.0 * cost[:, 0] + 1e-10) & (np.abs(np.angle(np.exp(1j * (cand[:, 1] - best)))) > 1e-3)
    ambiguous[reference] = False
    settled = ~ambiguous
    settled_full = partial_image_to_phantom[settled] @ roll_transform(np.where(settled, best, 0.0)[settled])
    for i in np.flatnonzero(ambiguous):
        theta_s, d_s = screw_invariants(invert(tcp_to_base[settled]) @ tcp_to_base[i])
        rel = invert(settled_full) @ partial_image_to_phantom[i]  # (S, 4, 4)
        total = _cost(rel, theta_s, d_s, np.broadcast_to(cand[i, :2], (len(rel), 2))).sum(axis=0)
        best[i] = cand[i, int(np.argmin(total))]
    best[reference] = reference_roll
    return best
