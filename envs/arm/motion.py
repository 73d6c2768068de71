"""A planned motion of the simulated arm (the set-point profile it samples) and the result of a pose check."""

from __future__ import annotations

from dataclasses import dataclass, field
from envs.scene import collisions

import numpy as np


@dataclass(frozen=True)
class PoseCheck:
    """One pose of :meth:`SimulatedArm.check_poses`: ``q`` (rad) where reachable, contacts at the target."""

    index: int
    reachable: bool
    q: np.ndarray | None
    collisions: tuple[tuple[str, str], ...]
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.reachable and not self.collisions


@dataclass
class Motion:
    """A planned motion sampled at every physics step (index k ends at ``t[k]`` s after the start).

    ``q``/``qd``/``qdd``: joint set-points (rad, rad/s, rad/s²); the first ``n_move`` steps are the profile, the
    rest the settle phase; ``delta``: the transmission offset at each step (rad); ``q_actual``: physical joints
    after each step (filled while it runs); ``knots``: moveL IK knots (path parameter u, q, dq/du)."""

    kind: str
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    n_move: int
    delta: np.ndarray
    target_q: np.ndarray
    target_pose: np.ndarray | None = None
    q_actual: np.ndarray = field(default=None, repr=False)
    knots: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    index: int = 0
    _drive: tuple | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def duration_s(self) -> float:
        """Profile time (without the settle phase), s."""
        return float(self.t[self.n_move - 1]) if self.n_move else 0.0

    @property
    def done(self) -> bool:
        return self.index >= self.n


def _hermite(us: np.ndarray, qs: np.ndarray, dqs: np.ndarray, u: np.ndarray):
    """Cubic Hermite through knots (us (K,), qs (K, 6), dq/du (K, 6)) at u (N,): q, dq/du, d²q/du²."""
    u = np.asarray(u, float)
    i = np.clip(np.searchsorted(us, u, side="right") - 1, 0, len(us) - 2)
    h = (us[i + 1] - us[i])[:, None]
    s = ((u - us[i]) / h[:, 0])[:, None]
    qa, qb, ma, mb = qs[i], qs[i + 1], dqs[i] * h, dqs[i + 1] * h
    s2, s3 = s * s, s * s * s
    q = (2 * s3 - 3 * s2 + 1) * qa + (s3 - 2 * s2 + s) * ma + (-2 * s3 + 3 * s2) * qb + (s3 - s2) * mb
    dq = ((6 * s2 - 6 * s) * (qa - qb) + (3 * s2 - 4 * s + 1) * ma + (3 * s2 - 2 * s) * mb) / h
    d2q = ((12 * s - 6) * (qa - qb) + (6 * s - 4) * ma + (6 * s - 2) * mb) / (h * h)
    return q, dq, d2q
