"""Vectorised hand-eye (AX = XB) solvers for X = image_to_tcp (4x4, translation in mm).

Convention. ``tcp_to_base[i]`` is T_base_tcp (maps TCP coordinates to Base) and ``image_to_phantom[i]`` is A_i
(maps image coordinates to the phantom frame, which is fixed in Base), both ``(N, 4, 4)`` with mm translations.
The truth relation is ``image_to_phantom[i] = T_const @ tcp_to_base[i] @ X``. A pose pair ``(i, j)`` gives

    tcp_motion_ij   = inv(tcp_to_base[i]) @ tcp_to_base[j]          (TCP frame i <- TCP frame j)
    image_motion_ij = inv(image_to_phantom[i]) @ image_to_phantom[j] (image frame i <- image frame j)

and every solver here solves ``tcp_motion @ X = X @ image_motion`` in the least-squares sense of its method:

- ``tsai``: Tsai-Lenz, modified Rodrigues parameters ``2 sin(theta/2) n`` (scipy quaternions), linear least
  squares for ``tan(theta_X/2) n_X``;
- ``park``: Park-Martin, log map (scipy rotation vectors), ``R_X = (M^T M)^-1/2 M^T`` (SVD polar factor);
- ``horaud``: Horaud-Dornaika, quaternion eigenvector of ``sum (Q(q_tcp) - W(q_img))^T (Q(q_tcp) - W(q_img))``;
- ``andreff``: Andreff, Kronecker linear system for ``vec(R_X)`` and ``t_X`` together, then orthogonalised;
- ``daniilidis``: Daniilidis, dual quaternions, null space of the stacked 6x8 blocks (SVD, after a tree QR).

``tsai``, ``park`` and ``horaud`` then solve ``(R_tcp - I) t_X = R_X t_img - t_tcp`` over all pairs.

Tsai's rotation step uses only motions of at least ~17 deg (``TSAI_MIN_MRP``; Tsai-Lenz' advice and OpenCV's
cut) unless too few of them span two axes, when it uses them all (OpenCV's Tsai then fails).

Robustness. Quaternions are taken with a non-negative scalar part on both sides, which makes the pair signs
consistent except for motions near 180 deg; when any pair rotates by more than about 150 deg, a sign-free
rotation (the null vector of ``sum (I - R_tcp (x) R_img)``) decides the sign of each such pair (and the branch
of its rotation vector for ``park``). Pairs rotating less than ``MIN_ROTATION_RAD`` on either side carry no
rotation information; ``tsai``, ``park`` and ``horaud`` skip them in the rotation step (the others keep them:
their translation rows still constrain R_X), and the translation least squares weights every pair by its
rotation automatically. Fewer than 2 motions, no rotating motion or all rotation axes parallel raise
``InputError``.

Degenerate linear systems are handled rather than returned as garbage: Tsai's ``tan(theta_X/2)`` is infinite
for theta_X = 180 deg (then X Q is solved for, Q = 90 deg about X's axis); Andreff's linear system leaves the
scale of ``vec(R_X)`` free when the TCP does not translate or all motions turn about one common point (then
R_X comes from the homogeneous rotation rows and t_X from the translation least squares).

``opencv_handeye`` wraps ``cv2.calibrateHandEye`` with the same inputs (tests and benchmarks only). OpenCV
builds the motions of the reversed pairs ``(j, i)``, ``i < j`` (its ``Hg[j]^-1 Hg[i]``); its Tsai (since the
2024 fix, opencv/opencv#24897; 5.1.0 here) keeps only pairs with ``0.3 <= 2 sin(theta/2) <= 1.7`` on both
sides, for rotation and translation (ours has no upper cut, its signs being right there, and its translation
uses all pairs); it takes quaternion signs as ``w >= 0`` without the near-180-deg check. Fed those same
pairs, every method here reproduces OpenCV's result to ~1e-11 (rad, mm) on data without 180-deg motions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration.geometry import invert, make_transform, skew
from mapcal.errors import InputError

METHODS = ("tsai", "park", "daniilidis", "horaud", "andreff")

MIN_ROTATION_RAD = np.deg2rad(0.01)
"""Pairs rotating less than this (rad) on either side are skipped in the rotation step of tsai/park/horaud."""

PARALLEL_AXIS_TOL = 1e-3
"""The TCP rotation axes count as parallel when ``sqrt(lambda_2 / lambda_1)`` of ``sum v v^T`` (``v = sin(theta/2) n``,
about the axes' angular spread in rad) is below this."""

TSAI_MIN_MRP = 0.3
"""Tsai's rotation step uses the pairs with ``2 sin(theta/2) >= TSAI_MIN_MRP`` (theta >= ~17.2 deg) on both sides,
OpenCV's cut, when they span two axes; otherwise every rotating pair. Its translation step uses all pairs."""

_NEAR_PI_COS_HALF = 0.25  # |cos(theta/2)| below this (theta > ~151 deg): quaternion sign checked
_TSAI_SINGULAR = 1e-6  # eigenvalue ratio of Tsai's normal matrix below this: theta_X within ~0.1 deg of 180 deg
_ANDREFF_MIN_DET = 1e-3  # det of Andreff's linear R_X below this: its scale is unobservable (no TCP translation)
_ANDREFF_RCOND = 1e-9  # eigenvalue ratio of Andreff's (scaled) normal matrix below this: a free scale


# ------------------------------------------------------------------------------------------ pairs, motions
def pose_pairs(n_poses: int, kind: str = "all") -> np.ndarray:
    """Index pairs ``(P, 2)`` with ``i < j`` of ``n_poses`` poses: ``"all"`` (P = n(n-1)/2, row-major order) or
    ``"consecutive"`` (``(i, i+1)``)."""
    n = int(n_poses)
    if kind == "all":
        i, j = np.triu_indices(max(n, 0), k=1)
        return np.stack([i, j], axis=1).astype(np.intp)
    if kind == "consecutive":
        i = np.arange(max(n - 1, 0), dtype=np.intp)
        return np.stack([i, i + 1], axis=1)
    raise InputError(f"unknown pose pairing {kind!r}; use 'all' or 'consecutive'")


def _transforms(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"{name} must be a stack of 4x4 transforms (N, 4, 4), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or infinite values")
    return arr


def relative_motions(tcp_to_base, image_to_phantom, pairs) -> tuple[np.ndarray, np.ndarray]:
    """Motions of pose pairs ``(P, 2)``: ``(tcp_motions, image_motions)``, each ``(P, 4, 4)``, mm.

    ``tcp_motions[p] = inv(tcp_to_base[i]) @ tcp_to_base[j]`` and ``image_motions[p] = inv(image_to_phantom[i])
    @ image_to_phantom[j]`` for ``(i, j) = pairs[p]``; they satisfy ``tcp_motion @ X = X @ image_motion``.
    """
    b = _transforms(tcp_to_base, "tcp_to_base")
    a = _transforms(image_to_phantom, "image_to_phantom")
    if len(a) != len(b):
        raise InputError(f"tcp_to_base has {len(b)} poses but image_to_phantom has {len(a)}")
    pairs = np.asarray(pairs)
    if pairs.size == 0:
        pairs = pairs.reshape(0, 2)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or not np.issubdtype(pairs.dtype, np.integer):
        raise InputError(f"pairs must be integer index pairs (P, 2), got shape {pairs.shape} ({pairs.dtype})")
    if pairs.size and (pairs.min() < 0 or pairs.max() >= len(b)):
        raise InputError(f"pair indices must lie in [0, {len(b) - 1}]")
    i, j = pairs[:, 0], pairs[:, 1]
    return invert(b)[i] @ b[j], invert(a)[i] @ a[j]


# ------------------------------------------------------------------------------------------------ helpers
def _kron_rows(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """``I9 - kron(R_a, R_b)`` per pair ``(P, 9, 9)``: times row-major ``vec(R)`` it is ``vec(R - R_a R R_b^T)``."""
    n = len(rot_a)
    return np.eye(9) - np.einsum("pij,pkl->pikjl", rot_a, rot_b).reshape(n, 9, 9)


def _nearest_rotation(m: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to a 3x3 matrix, reflection excluded."""
    u, _, vt = np.linalg.svd(m)
    if np.linalg.det(u @ vt) < 0:
        u = u * np.array([1.0, 1.0, -1.0])
    return u @ vt


def _kron_rotation(rows: np.ndarray) -> np.ndarray:
    """Sign-free rotation from the homogeneous rows ``(P, 9, 9)`` of ``_kron_rows``: their null vector,
    reshaped (row-major), sign-fixed to det > 0 and orthogonalised."""
    flat = rows.reshape(-1, 9)
    m = np.linalg.eigh(flat.T @ flat)[1][:, 0].reshape(3, 3)
    return _nearest_rotation(-m if np.linalg.det(m) < 0 else m)


class _Motions:
    """Validated motions split into rotations/translations with canonical (w >= 0) scipy quaternions
    ``(x, y, z, w)``; ``image_quats`` also converts the image side and makes near-180-deg pair signs agree."""

    def __init__(self, tcp_motions, image_motions, *, image_quats: bool):
        ta = _transforms(tcp_motions, "tcp_motions")
        tb = _transforms(image_motions, "image_motions")
        if len(ta) != len(tb):
            raise InputError(f"{len(ta)} tcp motions but {len(tb)} image motions; they must pair up")
        if len(ta) < 2:
            raise InputError(f"AX=XB needs at least 2 motions (pose pairs), got {len(ta)}")
        self.rot_a, self.t_a = ta[:, :3, :3], ta[:, :3, 3]
        self.rot_b, self.t_b = tb[:, :3, :3], tb[:, :3, 3]
        self.rotations_a = Rotation.from_matrix(self.rot_a)
        self.qa = self.rotations_a.as_quat(canonical=True)
        sin2_tol = np.sin(MIN_ROTATION_RAD / 2) ** 2
        va = self.qa[:, :3]
        self.rotating = np.einsum("pi,pi->p", va, va) > sin2_tol
        self._check_axes(va[self.rotating])
        self.flipped = np.zeros(len(ta), dtype=bool)
        if not image_quats:
            return
        self.rotations_b = Rotation.from_matrix(self.rot_b)
        self.qb = qb = self.rotations_b.as_quat(canonical=True)
        self.rotating &= np.einsum("pi,pi->p", qb[:, :3], qb[:, :3]) > sin2_tol
        near = (self.qa[:, 3] < _NEAR_PI_COS_HALF) | (qb[:, 3] < _NEAR_PI_COS_HALF)
        if near.any():  # w ~ 0 on one side: the sign of q (and branch of the log) is decided by the data
            seed = _kron_rotation(_kron_rows(self.rot_a, self.rot_b))
            self.flipped = near & (np.einsum("pi,ij,pj->p", va, seed, qb[:, :3]) < 0)
            qb[self.flipped] *= -1.0

    @staticmethod
    def _check_axes(v: np.ndarray) -> None:
        if len(v) == 0:
            raise InputError(
                f"no motion rotates by more than {np.degrees(MIN_ROTATION_RAD):g} deg; X's rotation is unobservable"
            )
        if not _axes_spread(v):
            raise InputError(
                "all rotations are about one axis; X's translation along it is unobservable "
                "(add motions about a second axis)"
            )


def _axes_spread(v: np.ndarray) -> bool:
    """Whether vectors ``(P, 3)`` along rotation axes (any length, any sign) span more than one direction."""
    if len(v) < 2:
        return False
    lam = np.linalg.eigvalsh(v.T @ v)
    return bool(lam[1] > (PARALLEL_AXIS_TOL**2) * lam[2])


def _translation(m: _Motions, rot_x: np.ndarray) -> np.ndarray:
    """Least squares ``(R_a - I) t_X = R_X t_b - t_a`` over all pairs (3x3 normal equations of the stacked
    rows; ``R_a - I`` is formed per pair, which keeps full precision for small rotations)."""
    c = (m.rot_a - np.eye(3)).reshape(-1, 3)
    d = (m.t_b @ rot_x.T - m.t_a).reshape(-1)
    return np.linalg.solve(c.T @ c, c.T @ d)


# ------------------------------------------------------------------------------------------------ methods
def _tsai(m: _Motions) -> np.ndarray:
    pa, pb = 2.0 * m.qa[:, :3], 2.0 * m.qb[:, :3]
    # Tsai-Lenz want large motions: small ones add errors-in-variables bias that grows with tan(theta_X/2)
    keep = m.rotating & (np.linalg.norm(pa, axis=1) >= TSAI_MIN_MRP) & (np.linalg.norm(pb, axis=1) >= TSAI_MIN_MRP)
    if not _axes_spread(pa[keep]):  # too few large motions (small-motion data sets): use every rotating pair
        keep = m.rotating
    pa, pb = pa[keep], pb[keep]
    rot_x = _tsai_rotation(pa, pb)
    if rot_x is None:  # theta_X ~ 180 deg: tan(theta_X/2) n_X blows up; solve for X Q with Q = 90 deg about n_X
        lhs, _ = _tsai_normal(pa, pb)
        q = Rotation.from_rotvec(0.5 * np.pi * np.linalg.eigh(lhs)[1][:, 0]).as_matrix()
        rot_xq = _tsai_rotation(pa, pb @ q)  # image motions conjugated: Q^T B Q has axis Q^T p_b
        if rot_xq is None:
            raise InputError("tsai: the motions do not determine X's rotation (singular system)")
        rot_x = rot_xq @ q.T
    return make_transform(rot_x, _translation(m, rot_x))


def _tsai_normal(pa, pb):
    s, d = pa + pb, pb - pa
    lhs = np.einsum("pi,pi->", s, s) * np.eye(3) - s.T @ s  # sum skew(s)^T skew(s)
    rhs = np.cross(d, s).sum(axis=0)  # sum skew(s)^T d
    return lhs, rhs


def _tsai_rotation(pa, pb):
    lhs, rhs = _tsai_normal(pa, pb)
    lam, vec = np.linalg.eigh(lhs)
    if lam[0] <= _TSAI_SINGULAR * lam[2]:
        return None
    x = vec @ ((vec.T @ rhs) / lam)  # tan(theta_X / 2) n_X
    return Rotation.from_quat(np.append(x, 1.0)).as_matrix()


def _park(m: _Motions) -> np.ndarray:
    a, b = m.rotations_a.as_rotvec(), m.rotations_b.as_rotvec()
    if m.flipped.any():  # the other branch of the log: angle theta - 2 pi about the same axis
        f = m.flipped
        b[f] *= 1.0 - 2.0 * np.pi / np.linalg.norm(b[f], axis=1, keepdims=True)
    w = m.rotating[:, None]
    rot_x = _nearest_rotation((a * w).T @ (b * w))  # polar factor of M^T = sum a b^T
    return make_transform(rot_x, _translation(m, rot_x))


def _horaud(m: _Motions) -> np.ndarray:
    # (w, x, y, z) order: Q(a) - W(b) = (a0 - b0) I + [[0, -(av - bv)^T], [av - bv, skew(av + bv)]]
    w = m.rotating[:, None]
    qa, qb = m.qa * w, m.qb * w
    av, bv = qa[:, :3], qb[:, :3]
    d = np.zeros((len(qa), 4, 4))
    d[:, 0, 1:] = bv - av
    d[:, 1:, 0] = av - bv
    d[:, 1:, 1:] = skew(av + bv)
    d[:, (0, 1, 2, 3), (0, 1, 2, 3)] += (qa[:, 3] - qb[:, 3])[:, None]
    d = d.reshape(-1, 4)
    q = np.linalg.eigh(d.T @ d)[1][:, 0]  # smallest eigenvalue, (w, x, y, z)
    rot_x = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
    return make_transform(rot_x, _translation(m, rot_x))


def _andreff(m: _Motions) -> np.ndarray:
    # unknowns z = [vec(R_X) row-major (9), t_X (3)]; per pair the 12 rows
    #   (I9 - R_a (x) R_b) vec(R_X) = 0,   (I3 (x) t_b^T) vec(R_X) + (I3 - R_a) t_X = t_a
    n = len(m.rot_a)
    rows = np.zeros((n, 12, 12))
    rows[:, :9, :9] = _kron_rows(m.rot_a, m.rot_b)
    for i in range(3):  # I3 (x) t_b^T: row i holds t_b in columns 3i..3i+2
        rows[:, 9 + i, 3 * i : 3 * i + 3] = m.t_b
    rows[:, 9:, 9:] = np.eye(3) - m.rot_a
    rows = rows.reshape(-1, 12)
    lhs = rows.T @ rows
    rhs = np.einsum("pji,pj->i", rows.reshape(n, 12, 12)[:, 9:, :], m.t_a)
    scale = 1.0 / np.sqrt(np.diag(lhs))  # Jacobi scaling: the mm and unitless columns differ by ~1e3
    lam, vec = np.linalg.eigh(lhs * scale[:, None] * scale[None, :])
    if lam[0] > _ANDREFF_RCOND * lam[-1]:
        def solve(v):
            return scale * (vec @ ((vec.T @ (v * scale)) / lam))

        z = solve(rhs)
        # one step of iterative refinement on the stacked rows: the normal equations square the condition
        # number (1e3-1e4 for few, small motions), the refined solution is as exact as an SVD solve
        res = -(rows @ z)
        res[9::12] += m.t_a[:, 0]
        res[10::12] += m.t_a[:, 1]
        res[11::12] += m.t_a[:, 2]
        z = z + solve(rows.T @ res)
        r = z[:9].reshape(3, 3)
        det = np.linalg.det(r)
        if abs(det) > _ANDREFF_MIN_DET:
            return make_transform(_nearest_rotation(r if det > 0 else -r), z[9:])
    # The scale of vec(R_X) is unobservable in the linear system when the TCP does not translate (solution ~ 0)
    # or all motions turn about one common point (a free scale): R_X from the homogeneous rotation rows alone,
    # t_X from the translation least squares.
    rot_x = _kron_rotation(rows.reshape(n, 12, 12)[:, :9, :9])
    return make_transform(rot_x, _translation(m, rot_x))


def _tall_r(a: np.ndarray, block: int = 128) -> np.ndarray:
    """R factor (n, n) of a tall matrix (m, n) by a tree of batched QRs of ``block``-row slices: the same
    singular values and right singular vectors as ``a``, without the Gram matrix's squared condition number
    and without the multi-threaded LAPACK QR of the whole matrix (slow on a loaded machine)."""
    n = a.shape[1]
    while a.shape[0] > 2 * block:
        pad = (-a.shape[0]) % block
        if pad:
            a = np.concatenate([a, np.zeros((pad, n))])
        a = np.linalg.qr(a.reshape(-1, block, n), mode="r").reshape(-1, n)
    return np.linalg.qr(a, mode="r")


def _dual_vector(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Vector part of the dual quaternion part ``0.5 (0, t) q`` for quaternions q (x, y, z, w)."""
    return 0.5 * (q[:, 3:] * t + np.cross(t, q[:, :3]))


def _daniilidis(m: _Motions) -> np.ndarray:
    a, b = m.qa[:, :3], m.qb[:, :3]
    ad, bd = _dual_vector(m.qa, m.t_a), _dual_vector(m.qb, m.t_b)
    t = np.zeros((len(a), 6, 8))
    t[:, :3, 0] = t[:, 3:, 4] = a - b
    t[:, :3, 1:4] = t[:, 3:, 5:] = skew(a + b)
    t[:, 3:, 0] = ad - bd
    t[:, 3:, 1:4] = skew(ad + bd)
    v = np.linalg.svd(_tall_r(t.reshape(-1, 8)))[2]  # right singular vectors of T, by descending value
    v7, v8 = v[6], v[7]
    u1, w1, u2, w2 = v7[:4], v7[4:], v8[:4], v8[4:]
    # q = l1 v7 + l2 v8 with q_real . q_dual = 0:  c2 l1^2 + c1 l1 l2 + c0 l2^2 = 0
    c2, c1, c0 = u1 @ w1, u1 @ w2 + u2 @ w1, u2 @ w2
    sq = np.sqrt(max(c1 * c1 - 4.0 * c2 * c0, 0.0))
    h = -0.5 * (c1 + np.copysign(sq, c1))
    roots = [(h, c2), (c0, h)]  # homogeneous (l1, l2) of s = l1 / l2 = h / c2 and c0 / h
    # Daniilidis picks the root with the larger |s u1 + u2|^2 (l2 = 1), i.e. |l1 u1 + l2 u2|^2 / l2^2
    norms = [float(np.sum((l1 * u1 + l2 * u2) ** 2)) for l1, l2 in roots]
    first = norms[0] * roots[1][1] ** 2 >= norms[1] * roots[0][1] ** 2
    (l1, l2), nrm = (roots[0], norms[0]) if first else (roots[1], norms[1])
    if not nrm > 0:
        raise InputError("daniilidis: the motions do not determine X (degenerate dual-quaternion null space)")
    dq = (l1 * v7 + l2 * v8) / np.sqrt(nrm)
    w, vec, wd, vecd = dq[0], dq[1:4], dq[4], dq[5:]
    rot_x = Rotation.from_quat(np.append(vec, w)).as_matrix()
    t_x = 2.0 * (w * vecd - wd * vec + np.cross(vec, vecd))  # vector part of 2 q_dual q*
    return make_transform(rot_x, t_x)


_SOLVERS = {"tsai": _tsai, "park": _park, "daniilidis": _daniilidis, "horaud": _horaud, "andreff": _andreff}


# -------------------------------------------------------------------------------------------------- API
def solve_handeye(tcp_motions, image_motions, method: str) -> np.ndarray:
    """X = image_to_tcp ``(4, 4)`` (mm) from motion pairs ``(P, 4, 4)`` with ``tcp_motion @ X = X @ image_motion``.

    ``method`` is one of ``METHODS``. Raises ``InputError`` for fewer than 2 motions, no rotating motion or all
    rotation axes parallel.
    """
    if method not in _SOLVERS:
        raise InputError(f"unknown hand-eye method {method!r}; choose one of {', '.join(METHODS)}")
    m = _Motions(tcp_motions, image_motions, image_quats=method != "andreff")
    return _SOLVERS[method](m)


def solve_handeye_poses(tcp_to_base, image_to_phantom, method: str, pairs="all") -> np.ndarray:
    """X = image_to_tcp ``(4, 4)`` (mm) from absolute poses ``(N, 4, 4)`` (see the module docstring).

    ``pairs`` is a kind for ``pose_pairs`` (``"all"``, ``"consecutive"``) or explicit index pairs ``(P, 2)``.
    """
    if isinstance(pairs, str):
        pairs = pose_pairs(len(np.asarray(tcp_to_base)), pairs)
    tcp, image = relative_motions(tcp_to_base, image_to_phantom, pairs)
    return solve_handeye(tcp, image, method)


def opencv_handeye(tcp_to_base, image_to_phantom, method: str) -> np.ndarray:
    """X = image_to_tcp ``(4, 4)`` (mm) from ``cv2.calibrateHandEye`` (tests and benchmarks only).

    Mapping: gripper2base = ``tcp_to_base``, target2cam = ``inv(image_to_phantom)``, cam2gripper = X. OpenCV
    logs an error and returns the identity when its Tsai keeps fewer than 2 pairs.
    """
    import cv2  # lazily: OpenCV is a test/benchmark dependency only

    flags = {
        "tsai": cv2.CALIB_HAND_EYE_TSAI,
        "park": cv2.CALIB_HAND_EYE_PARK,
        "horaud": cv2.CALIB_HAND_EYE_HORAUD,
        "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
        "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
    }
    if method not in flags:
        raise InputError(f"unknown hand-eye method {method!r}; choose one of {', '.join(METHODS)}")
    b = _transforms(tcp_to_base, "tcp_to_base")
    target2cam = invert(_transforms(image_to_phantom, "image_to_phantom"))
    rot, t = cv2.calibrateHandEye(
        list(b[:, :3, :3]), list(b[:, :3, 3]), list(target2cam[:, :3, :3]), list(target2cam[:, :3, 3]),
        method=flags[method],
    )
    return make_transform(rot, np.ravel(t))
