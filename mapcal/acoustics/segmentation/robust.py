"""Small batched linear-algebra and robust-statistics helpers, and the Gauss-Newton IRLS fit (Huber, then
rejection) of d_i = |e_i - s| that every stage uses."""

from __future__ import annotations

import numpy as np

from mapcal.config import SegmentationConfig


def _solve(M: np.ndarray, b: np.ndarray, rcond: float = 1e-14) -> tuple[np.ndarray, np.ndarray]:
    """Batched solve of M x = b (…, m, m) with Jacobi scaling; (x, ok), ok False (x = 0) where M is singular."""
    dg = np.abs(np.diagonal(M, axis1=-2, axis2=-1))
    ok = np.all(np.isfinite(M), axis=(-2, -1)) & np.all(dg > 0, axis=-1)
    s = 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0))
    Mn = np.where(ok[..., None, None], M * s[..., :, None] * s[..., None, :], 0.0)
    det = np.linalg.det(Mn)
    ok &= np.isfinite(det) & (np.abs(det) > rcond)
    eye = np.broadcast_to(np.eye(M.shape[-1]), M.shape)
    bn = np.where(ok[..., None], b * s, 0.0)
    x = np.linalg.solve(np.where(ok[..., None, None], Mn, eye), bn[..., None])[..., 0] * s
    return np.where(ok[..., None], x, 0.0), ok


def _inverse(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse with Jacobi scaling; (inv, ok), NaN where singular."""
    m = M.shape[-1]
    dg = np.abs(np.diagonal(M, axis1=-2, axis2=-1))
    s = 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0))
    Mn = M * s[..., :, None] * s[..., None, :]
    finite = np.all(np.isfinite(Mn), axis=(-2, -1))
    Mn = np.where(finite[..., None, None], Mn, np.eye(m))
    det = np.linalg.det(Mn)
    ok = finite & np.all(dg > 0, axis=-1) & (np.abs(det) > 1e-14)
    inv = np.linalg.inv(np.where(ok[..., None, None], Mn, np.eye(m))) * s[..., :, None] * s[..., None, :]
    return np.where(ok[..., None, None], inv, np.nan), ok


def _gather(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """x[a, i, k[a, i, j]] for x (A, n, N) and integer k (A, n, m) (flat indexing; faster than take_along_axis)."""
    A, n, N = x.shape
    base = (np.arange(A * n, dtype=np.int64) * N).reshape(A, n, 1)
    return np.ascontiguousarray(x).reshape(-1)[base + k]


def _abs_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Median of |x| over entries with w > 0, along the last axis (1 where there are none)."""
    a = np.where(w > 0, np.abs(x), np.inf)
    n = np.sum(w > 0, axis=-1)
    srt = np.sort(a, axis=-1)
    i = np.maximum(n - 1, 0) // 2
    j = np.maximum(n, 1) // 2
    m = 0.5 * (np.take_along_axis(srt, i[..., None], -1)[..., 0] + np.take_along_axis(srt, j[..., None], -1)[..., 0])
    return np.where(n > 0, m, 1.0)


def _main_cluster(w: np.ndarray, gap: int) -> np.ndarray:
    """Mask (A, n) of the run of used elements (w > 0, in element order) around the strongest one, bridging gaps
    of at most ``gap`` unused elements. The receiving aperture is one run; an isolated far element is a noise
    pick whose lever arm on the lateral position the robust loss cannot see."""
    used = w > 0
    A, n = used.shape
    c = np.concatenate([np.zeros((A, 1), int), np.cumsum(used, axis=1)], axis=1)
    lo = np.clip(np.arange(n) - gap, 0, n)
    hi = np.clip(np.arange(n) + gap + 1, 0, n)
    bridged = (c[:, hi] - c[:, lo]) > 0  # a used element within ±gap
    start = bridged & ~np.concatenate([np.zeros((A, 1), bool), bridged[:, :-1]], axis=1)
    comp = np.cumsum(start, axis=1) * bridged
    k = np.argmax(w, axis=1)
    return used & (comp == comp[np.arange(A), k][:, None]) & (comp > 0)


def _irls(model, theta, d_meas, w_model, cfg: SegmentationConfig, fixed_scale: bool = False, g_index=None,
          iterations: int | None = None, idx=None):
    """Batched robust Gauss-Newton (Huber, then rejection beyond ``reject_sigmas`` in the last two iterations).

    θ (A, p); d_meas (A, n) mm; w_model (A, n) = 1/σ_d² (0: unused); ``idx`` (n,) the model's element indices
    of the n columns (default all). ``g_index``: a parameter kept >= 0. Only used columns are computed.
    Returns θ, cov (A, p, p) (scaled by max(1, χ²/dof)), w (A, n) final weights, ok (A,)."""
    A, p = theta.shape
    n = d_meas.shape[1]
    iterations = cfg.iterations if iterations is None else iterations
    used = w_model > 0
    m = max(int(used.sum(axis=1).max(initial=0)), 1)
    cols = np.argsort(~used, axis=1, kind="stable")[:, :m]  # used columns first
    el = cols if idx is None else np.asarray(idx)[cols]
    dm = np.take_along_axis(d_meas, cols, 1)
    wm = np.take_along_axis(w_model, cols, 1)
    um = wm > 0
    dm = np.where(um, dm, 0.0)
    sigma = 1.0 / np.sqrt(np.where(um, wm, 1.0))
    ok = np.ones(A, bool)
    n_huber = max(1, iterations - 2)
    ridge = 1e-9 * np.eye(p)
    scale = np.ones(A)
    w = wm
    for it in range(iterations + 1):
        d = model.predict(theta, el)
        r = np.where(um, dm - d, 0.0)
        u = r / sigma
        if not fixed_scale and it in (0, n_huber):
            scale = np.fmax(1.4826 * _abs_median(u, wm), 1.0)
        un = np.abs(u) / scale[:, None]
        if it < n_huber:
            rob = np.where(un <= cfg.huber_k, 1.0, cfg.huber_k / np.maximum(un, 1e-12))
        else:
            rob = (un <= cfg.reject_sigmas).astype(float)
        w = wm * rob
        if it == iterations:
            break
        J = model.jacobian(theta, d, el)
        JWt = np.swapaxes(J * w[..., None], 1, 2)
        M = JWt @ J
        M = M + ridge * np.trace(M, axis1=1, axis2=2)[:, None, None]
        step, good = _solve(M, (JWt @ r[..., None])[..., 0])
        ok &= good
        theta = theta + step
        if g_index is not None:
            theta[:, g_index] = np.maximum(theta[:, g_index], 0.0)
    J = model.jacobian(theta, d, el)
    M = np.swapaxes(J * w[..., None], 1, 2) @ J
    cov, good = _inverse(M)
    n_used = np.sum(w > 0, axis=1)
    chi2 = np.sum(w * r * r, axis=1) / np.maximum(n_used - p, 1)
    cov = cov * np.fmax(chi2, 1.0)[:, None, None]
    w_full = np.zeros((A, n))
    np.put_along_axis(w_full, cols, w, 1)
    return theta, cov, w_full, ok & good & (n_used > p)
