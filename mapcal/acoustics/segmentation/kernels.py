"""Compiled (numba) kernels for the per-acquisition work between the FFTs: the coarse stage (noise level,
no-moveout removal, picks), the arrival choice, RANSAC with its fit, the fine envelope and phase passes (picks with
their aperture masks), the robust Gauss-Newton fit of one-way paths, summaries. Each loops over acquisitions in
compiled code, so one acquisition costs what its share of a batch costs (issue 16: one at a time as fast as in
batches). A kernel that calls another is compiled with it (its cache entry holds both): fusing saves Python
calls per acquisition and costs compile time once.

Shapes: A acquisitions, n elements (columns), p parameters (2: the linear array's θ = (l, r²), mm and mm²;
3: a 3-D position s, mm). Distances mm. Compiled on first use and cached on disk (numba's ``cache=True``:
``NUMBA_CACHE_DIR``, else ``__pycache__`` next to this file, else the user's cache directory); where none is
writable each process compiles in memory.
"""

from __future__ import annotations

import numpy as np
import rocket_fft  # noqa: F401  (registers scipy.fft in compiled code: the FFTs inside the kernels)
import scipy.fft
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_OPTS = dict(nogil=True, error_model="numpy")


def _kernel(**opts):
    """njit with the on-disk cache, or without it where numba finds no writable cache location (a read-only
    install: then each process compiles on first use)."""

    def wrap(f):
        try:
            return njit(cache=True, **_OPTS, **opts)(f)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            return njit(cache=False, **_OPTS, **opts)(f)

    return wrap


@_kernel()
def _residuals(theta, E, el, dm, m, r, J):
    """Residuals r[j] = dm[j] − d_j and ∂d_j/∂θ into J[j] (j < m) of the elements el (m,): p = 2: the line,
    E[k, 0] = element coordinate a along the array, θ = (l, g = r²), d = sqrt((a − l)² + g); p = 3: point
    elements E[k] (3,), θ = s, d = |s − e|. d is clamped at 1e-6 mm."""
    if theta.shape[0] == 2:
        l, g = theta[0], max(theta[1], 0.0)
        for j in range(m):
            da = l - E[el[j], 0]
            d = np.sqrt(max(da * da + g, 1e-12))
            r[j] = dm[j] - d
            J[j, 0] = da / d
            J[j, 1] = 0.5 / d
    else:
        for j in range(m):
            k = el[j]
            x, y, z = theta[0] - E[k, 0], theta[1] - E[k, 1], theta[2] - E[k, 2]
            d = np.sqrt(max(x * x + y * y + z * z, 1e-12))
            r[j] = dm[j] - d
            J[j, 0] = x / d
            J[j, 1] = y / d
            J[j, 2] = z / d


@_kernel()
def predict_paths(theta, E):
    """One-way paths (A, n) mm of θ (A, p) to the n elements of the table E: p = 2, the line (E (n, 1) element
    coordinates a, θ = (l, r²): sqrt((a − l)² + max(r², 0))); p = 3, points (E (n, 3), θ = s: |s − e|); at
    least 1e-6 mm (geometry._Line.predict, _Points.predict)."""
    A, p = theta.shape
    n = E.shape[0]
    out = np.empty((A, n))
    for q in range(A):
        if p == 2:
            l, g = theta[q, 0], max(theta[q, 1], 0.0)
            for i in range(n):
                out[q, i] = np.sqrt(max((E[i, 0] - l) ** 2 + g, 1e-12))
        else:
            for i in range(n):
                x, y, z = theta[q, 0] - E[i, 0], theta[q, 1] - E[i, 1], theta[q, 2] - E[i, 2]
                out[q, i] = np.sqrt(max(x * x + y * y + z * z, 1e-12))
    return out


@_kernel()
def _lu_det(M, p):
    """In-place LU with partial pivoting of M (p, p); returns (det, perm)."""
    perm = np.arange(p)
    det = 1.0
    for c in range(p):
        piv = c
        for r in range(c + 1, p):
            if abs(M[r, c]) > abs(M[piv, c]):
                piv = r
        if piv != c:
            for q in range(p):
                M[c, q], M[piv, q] = M[piv, q], M[c, q]
            perm[c], perm[piv] = perm[piv], perm[c]
            det = -det
        det *= M[c, c]
        if M[c, c] == 0.0:
            return 0.0, perm
        for r in range(c + 1, p):
            f = M[r, c] / M[c, c]
            M[r, c] = f
            for q in range(c + 1, p):
                M[r, q] -= f * M[c, q]
    return det, perm


@_kernel()
def _lu_solve(LU, perm, b, p):
    """x with (P⁻¹ L U) x = b for the factors of ``_lu_det``."""
    x = np.empty(p)
    for r in range(p):
        x[r] = b[perm[r]]
    for r in range(p):
        for q in range(r):
            x[r] -= LU[r, q] * x[q]
    for r in range(p - 1, -1, -1):
        for q in range(r + 1, p):
            x[r] -= LU[r, q] * x[q]
        x[r] /= LU[r, r]
    return x


@_kernel()
def _scaled(M, p):
    """Jacobi scaling of M (p, p): (M / sqrt(|m_ii| |m_jj|), s, ok) with s = 1/sqrt|m_ii| (1 where m_ii = 0);
    ok False where M has a non-finite entry or a zero diagonal."""
    s = np.empty(p)
    ok = True
    for r in range(p):
        dg = abs(M[r, r])
        ok = ok and dg > 0
        s[r] = 1.0 / np.sqrt(dg) if dg > 0 else 1.0
    Mn = np.empty((p, p))
    for r in range(p):
        for q in range(p):
            ok = ok and np.isfinite(M[r, q])
            Mn[r, q] = M[r, q] * s[r] * s[q]
    return Mn, s, ok


@_kernel()
def solve_small(M, b, p, rcond):
    """x with M x = b (p ≤ 3) after Jacobi scaling; (x, ok), x = 0 where M is singular (|det| ≤ rcond scaled)."""
    Mn, s, ok = _scaled(M, p)
    x = np.zeros(p)
    if not ok:
        return x, False
    det, perm = _lu_det(Mn, p)
    if not (np.isfinite(det) and abs(det) > rcond):
        return x, False
    bn = np.empty(p)
    for r in range(p):
        bn[r] = b[r] * s[r]
    y = _lu_solve(Mn, perm, bn, p)
    for r in range(p):
        x[r] = y[r] * s[r]
    return x, True


@_kernel()
def inverse_small(M, p):
    """M⁻¹ (p ≤ 3) after Jacobi scaling; (inv, ok), NaN where singular (scaled |det| ≤ 1e-14)."""
    Mn, s, ok = _scaled(M, p)
    inv = np.full((p, p), np.nan)
    if not ok:
        return inv, False
    det, perm = _lu_det(Mn, p)
    if not abs(det) > 1e-14:
        return inv, False
    e = np.zeros(p)
    for q in range(p):
        e[:] = 0.0
        e[q] = 1.0
        col = _lu_solve(Mn, perm, e, p)
        for r in range(p):
            inv[r, q] = col[r] * s[r] * s[q]
    return inv, True


@_kernel()
def _kth(v, n, k):
    """The k-th smallest of v[:n] (quickselect, Hoare partition; v reordered so that v[k:n] >= v[k]). Sorting
    (np.sort, np.median) costs seconds more to compile."""
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = v[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while v[i] < pivot:
                i += 1
            while v[j] > pivot:
                j -= 1
            if i <= j:
                v[i], v[j] = v[j], v[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return v[k]


@_kernel()
def _middle(v, m):
    """The two middle values of v[:m] (m ≥ 1; equal for odd m), v reordered (``_kth``)."""
    h = m // 2
    if m % 2 == 1:
        x = _kth(v, m, h)
        return x, x
    a = _kth(v, m, h - 1)
    b = v[h]
    for i in range(h + 1, m):
        b = min(b, v[i])
    return a, b


@_kernel()
def irls(theta0, d_meas, w_model, E, idx, iterations, huber_k, reject_sigmas, fixed_scale, g_index):
    """Robust Gauss-Newton of d_i = model(θ, element idx[i]) per acquisition (``_residuals``): Huber weights (scale
    1.4826·median|u|, at least 1, re-estimated at the first and the first rejection iteration unless
    ``fixed_scale``), then rejection of |u| > ``reject_sigmas`` in the last two iterations; u = residual·sqrt(w).

    θ0 (A, p); d_meas (A, n) mm; w_model (A, n) = 1/σ_d² (0: unused); E (n_model, p or 1); idx (n,) int.
    ``g_index`` ≥ 0: that parameter is kept ≥ 0. Returns θ (A, p), cov (A, p, p) (scaled by max(1, χ²/dof)),
    final weights w (A, n), ok (A,)."""
    A, p = theta0.shape
    n = d_meas.shape[1]
    n_huber = max(1, iterations - 2)
    theta_out = theta0.copy()
    cov_out = np.full((A, p, p), np.nan)
    w_out = np.zeros((A, n))
    ok_out = np.zeros(A, np.bool_)
    cols = np.empty(n, np.int64)
    el = np.empty(n, np.int64)
    dm = np.empty(n)
    wm = np.empty(n)
    sq = np.empty(n)
    r = np.empty(n)
    w = np.empty(n)
    J = np.empty((n, p))
    au = np.empty(n)
    for a in range(A):
        m = 0
        for i in range(n):
            if w_model[a, i] > 0:
                cols[m] = i
                el[m] = idx[i]
                dm[m] = d_meas[a, i]
                wm[m] = w_model[a, i]
                sq[m] = np.sqrt(w_model[a, i])  # 1/σ
                m += 1
        theta = theta_out[a]
        ok = True
        scale = 1.0
        for it in range(iterations + 1):
            _residuals(theta, E, el, dm, m, r, J)
            if not fixed_scale and (it == 0 or it == n_huber):
                if m > 0:
                    for j in range(m):
                        au[j] = abs(r[j] * sq[j])
                    lo, hi = _middle(au, m)
                    scale = max(1.4826 * (0.5 * (lo + hi)), 1.0)
                else:
                    scale = 1.4826
            for j in range(m):
                un = abs(r[j] * sq[j]) / scale
                if it < n_huber:
                    rob = 1.0 if un <= huber_k else huber_k / max(un, 1e-12)
                else:
                    rob = 1.0 if un <= reject_sigmas else 0.0
                w[j] = wm[j] * rob
            if it == iterations:
                break
            M = np.zeros((p, p))
            b = np.zeros(p)
            for j in range(m):
                for q in range(p):
                    b[q] += J[j, q] * w[j] * r[j]
                    for t in range(p):
                        M[q, t] += J[j, q] * w[j] * J[j, t]
            tr = 0.0
            for q in range(p):
                tr += M[q, q]
            for q in range(p):
                M[q, q] += 1e-9 * tr
            step, good = solve_small(M, b, p, 1e-14)
            ok = ok and good
            for q in range(p):
                theta[q] += step[q]
            if g_index >= 0:
                theta[g_index] = max(theta[g_index], 0.0)
        M = np.zeros((p, p))
        n_used = 0
        chi2 = 0.0
        for j in range(m):
            if w[j] > 0:
                n_used += 1
            chi2 += w[j] * r[j] * r[j]
            for q in range(p):
                for t in range(p):
                    M[q, t] += J[j, q] * w[j] * J[j, t]
            w_out[a, cols[j]] = w[j]
        inv, good = inverse_small(M, p)
        chi2 /= max(n_used - p, 1)
        f = max(chi2, 1.0)
        for q in range(p):
            for t in range(p):
                cov_out[a, q, t] = inv[q, t] * f
        ok_out[a] = ok and good and n_used > p
    return theta_out, cov_out, w_out, ok_out


@_kernel()
def ransac_line(a, d_c, strength, u, min_score, min_range_mm, tol_mm, earliest, min_support, support_fraction):
    """RANSAC hypotheses of the linear array's linearised model d² − a² = −2 a l + (l² + r²) from element pairs.

    a (nc,) element coordinates along the array (mm); d_c (A, nc) picked paths (mm); strength (A, nc) (> 0: a
    detection); u (2, K) uniform draws choosing each hypothesis' pair among the detections (the same for every
    acquisition, so an acquisition's result does not depend on its batch). The best hypothesis has the most
    inliers (|pred − d| < tol_mm; ties: the stronger set); with ``earliest`` (mapcal.acoustics.arrivals), the
    earliest one with ≥ max(min_support, support_fraction·most) inliers sharing ≤ 1 with the best. Returns its
    θ = (l, r²) (A, 2), score (A,) and inliers (A, nc)."""
    A, nc = d_c.shape
    K = u.shape[1]
    theta_out = np.zeros((A, 2))
    score_out = np.full(A, -1.0)
    inl_out = np.zeros((A, nc), np.bool_)
    order = np.empty(nc, np.int64)
    th = np.empty((K, 2))
    valid = np.empty(K, np.bool_)
    cnt = np.empty(K, np.int64)
    score = np.empty(K)
    mean_d = np.empty(K)
    inl = np.empty((K, nc), np.bool_)
    for ac in range(A):
        npool = 0
        s_all = 0.0
        for c in range(nc):
            if strength[ac, c] > 0:
                order[npool] = c
                npool += 1
                s_all += strength[ac, c]
        q = npool
        for c in range(nc):
            if not strength[ac, c] > 0:
                order[q] = c
                q += 1
        m = max(npool, 2)
        den_tie = np.log1p(s_all + 1)
        for k in range(K):
            i = min(int(u[0, k] * m), m - 1)
            j = min(int(u[1, k] * (m - 1)), m - 2)
            if j >= i:
                j += 1
            ei, ej = order[i], order[j]
            ai, aj = a[ei], a[ej]
            bi = d_c[ac, ei] ** 2 - ai**2
            bj = d_c[ac, ej] ** 2 - aj**2
            da = ai - aj
            sep = abs(da) > 1e-9
            l = -(bi - bj) / (2 * da) if sep else 0.0
            g = bi + 2 * ai * l - l**2
            valid[k] = sep and npool >= max(min_score, 2) and g >= min_range_mm**2
            th[k, 0] = l
            th[k, 1] = max(g, 0.0)
            n_in = 0
            s_in = 0.0
            sd = 0.0
            for c in range(nc):
                pred = np.sqrt((a[c] - l) ** 2 + th[k, 1])
                pool = strength[ac, c] > 0
                hit = pool and abs(pred - d_c[ac, c]) < tol_mm
                inl[k, c] = hit
                if hit:
                    n_in += 1
                    s_in += strength[ac, c]
                if pool:
                    sd += pred
            cnt[k] = n_in
            mean_d[k] = sd / max(npool, 1)
            score[k] = n_in + 0.5 * np.log1p(s_in) / den_tie if valid[k] else -1.0
        best = np.argmax(score)
        if earliest:
            top = 0
            for k in range(K):
                if valid[k] and cnt[k] > top:
                    top = cnt[k]
            need = max(min_support, support_fraction * top)
            pick, low = -1, np.inf
            for k in range(K):
                if not (valid[k] and cnt[k] >= need):
                    continue
                shared = 0
                for c in range(nc):
                    if inl[k, c] and inl[best, c]:
                        shared += 1
                if (shared <= 1 or k == best) and mean_d[k] < low:
                    pick, low = k, mean_d[k]
            if pick >= 0:
                best = pick
        theta_out[ac, 0] = th[best, 0]
        theta_out[ac, 1] = th[best, 1]
        score_out[ac] = score[best]
        inl_out[ac] = inl[best]
    return theta_out, score_out, inl_out


@_kernel()
def ransac_line_fit(a, d_c, strength, u, min_score, min_range_mm, tol_mm, earliest, min_support, support_fraction,
                    E, idx, iterations, huber_k, reject_sigmas, fixed_scale, g_index):
    """``ransac_line``, then ``irls`` on each consensus set (the model's elements idx (nc,) of the element table
    E (n, 1); iterations .. g_index as ``irls``, passed in so that it compiles once for both callers); the refined
    θ where finite and the fit succeeded, else the hypothesis. Returns θ (A, 2), ok (A,) (score ≥ min_score)
    and the consensus set (A, nc)."""
    theta0, score, W = ransac_line(a, d_c, strength, u, min_score, min_range_mm, tol_mm, earliest, min_support,
                                   support_fraction)
    theta1, _, _, ok1 = irls(theta0, d_c, W.astype(np.float64), E, idx, iterations, huber_k, reject_sigmas,
                             fixed_scale, g_index)
    A = theta0.shape[0]
    ok = np.empty(A, np.bool_)
    for q in range(A):
        if ok1[q] and np.isfinite(theta1[q, 0]) and np.isfinite(theta1[q, 1]):
            theta0[q, 0], theta0[q, 1] = theta1[q, 0], theta1[q, 1]
        ok[q] = score[q] >= min_score
    return theta0, ok, W


@_kernel()
def main_cluster(w, gap):
    """(A, n) mask of the run of used elements (w > 0, element order) around the strongest one, gaps of at most
    ``gap`` unused elements bridged. The receiving aperture is one run; an isolated far element is a noise pick
    whose lever arm on the lateral position the robust loss cannot see."""
    A, n = w.shape
    out = np.zeros((A, n), np.bool_)
    comp = np.zeros(n, np.int64)
    for a in range(A):
        k = 0
        for i in range(n):
            if w[a, i] > w[a, k]:
                k = i
        # bridged[i]: a used element within ±gap; components: runs of bridged lags
        cur = 0
        prev = False
        for i in range(n):
            br = False
            for t in range(max(0, i - gap), min(n, i + gap + 1)):
                if w[a, t] > 0:
                    br = True
                    break
            if br and not prev:
                cur += 1
            comp[i] = cur if br else 0
            prev = br
        if comp[k] > 0:
            for i in range(n):
                out[a, i] = w[a, i] > 0 and comp[i] == comp[k]
    return out


@_kernel()
def noise_power(pw, stride):
    """(A,) noise power of |z|² (A, nc, m) float32: per channel the median over every ``stride``-th lag / ln 2
    (exact for complex Gaussian noise, robust to the few lags holding arrivals), median over the live channels
    (median > 0); 0 where none is live."""
    A, nc, m = pw.shape
    out = np.zeros(A)
    med = np.empty(nc)
    buf = np.empty((m + stride - 1) // stride)
    ln2 = np.log(2.0)
    for a in range(A):
        n_live = 0
        for c in range(nc):
            q = 0
            for k in range(0, m, stride):
                buf[q] = pw[a, c, k]
                q += 1
            lo, hi = _middle(buf, q)
            v = np.float64(np.float32(lo) + np.float32(hi)) / 2  # np.median of float32: the sum in float32
            if v > 0:
                med[n_live] = v / ln2
                n_live += 1
        if n_live:
            lo, hi = _middle(med, n_live)
            out[a] = (lo + hi) / 2
    return out


@_kernel()
def _refine_log(pw, a, c, k):
    """Sub-lag peak of pw[a, c] at lag k: parabola through log(pw) at k−1, k, k+1 (offset clipped to ±0.5);
    (k + offset, pw at k) in float64."""
    y0 = np.float64(pw[a, c, k])
    lm = np.log(max(np.float64(pw[a, c, k - 1]), 1e-30))
    l0 = np.log(max(y0, 1e-30))
    lp = np.log(max(np.float64(pw[a, c, k + 1]), 1e-30))
    den = lm - 2 * l0 + lp
    frac = min(max(0.5 * (lm - lp) / den, -0.5), 0.5) if den < 0 else 0.0
    return k + frac, y0


@_kernel()
def coarse_peaks(pw, thr, lag_lo, lag_hi, k_wrap, width, no_moveout_fraction):
    """Coarse arrivals of one array per acquisition, from the decimated matched-filter power pw (A, nc, m)
    float32 and the detection threshold thr (A,) (same units).

    Range gate: lags ceil(lag_lo[a]) .. floor(lag_hi[a]) (decimated template-start lags), within 1 .. m−2 and
    before ``k_wrap`` (circular correlation wraps the record's start there). No moveout (mapcal.acoustics.arrivals):
    lags where ≥ ``no_moveout_fraction`` of the live channels are above thr, widened by ``width`` lags; when one
    lies in the gate, pw is zeroed there (in place) and those lags are skipped. Per channel: the strongest lag in
    the gate and the earliest peak (first local maximum, within ``width`` lags, after the first lag above thr),
    each refined by a log-parabola. Returns (lag_s, y_s, lag_e, y_e, found_e) (A, nc) (lags in decimated samples,
    y = pw at the peak) and no_moveout (A,)."""
    A, nc, m = pw.shape
    lag_s = np.zeros((A, nc))
    y_s = np.zeros((A, nc))
    lag_e = np.zeros((A, nc))
    y_e = np.zeros((A, nc))
    found_e = np.zeros((A, nc), np.bool_)
    no_moveout = np.zeros(A, np.bool_)
    cnt = np.zeros(m, np.int64)
    flat0 = np.zeros(m, np.bool_)
    flat = np.zeros(m, np.bool_)
    for a in range(A):
        k_lo = min(max(int(np.ceil(lag_lo[a])), 1), m - 2)
        k_hi = min(max(int(np.floor(lag_hi[a])), k_lo), m - 2)
        k_hi = max(k_lo, min(k_hi, k_wrap))
        t = np.float32(thr[a])
        n_live = 0
        cnt[:] = 0
        for c in range(nc):
            live = False
            for k in range(0, m, 8):
                if pw[a, c, k] > 0:
                    live = True
                    break
            n_live += live
            for k in range(m):
                if pw[a, c, k] >= t:
                    cnt[k] += 1
        any_flat = False
        for k in range(m):
            flat0[k] = cnt[k] / max(n_live, 1) >= no_moveout_fraction
            any_flat = any_flat or flat0[k]
        # flat[k]: a flat0 lag within ±width (one pass each way: the distance to the nearest flat0 lag)
        last = -(1 << 40)
        for k in range(m):
            if flat0[k]:
                last = k
            flat[k] = flat0[k] or (width > 0 and any_flat and k - last <= width)
        if width > 0 and any_flat:
            nxt = 1 << 40
            for k in range(m - 1, -1, -1):
                if flat0[k]:
                    nxt = k
                flat[k] = flat[k] or nxt - k <= width
        nm = False
        for k in range(k_lo, k_hi + 1):
            nm = nm or flat[k]
        no_moveout[a] = nm
        if nm:
            for c in range(nc):
                for k in range(m):
                    if flat[k]:
                        pw[a, c, k] = 0.0
        for c in range(nc):
            ks, best = k_lo, np.float32(-2.0)
            first = -1
            for k in range(k_lo, k_hi + 1):
                v = np.float32(-1.0) if (nm and flat[k]) else pw[a, c, k]
                if v > best:
                    ks, best = k, v
                if first < 0 and pw[a, c, k] >= t:
                    first = k
            lag_s[a, c], y_s[a, c] = _refine_log(pw, a, c, ks)
            found_e[a, c] = first >= 0
            f0 = max(first, 0)
            j = width
            for o in range(width):
                kk = min(f0 + o, m - 1)
                if pw[a, c, min(kk + 1, m - 1)] < pw[a, c, kk]:
                    j = o
                    break
            ke = min(max(f0 + j, 1), m - 2)
            lag_e[a, c], y_e[a, c] = _refine_log(pw, a, c, ke)
    return lag_s, y_s, lag_e, y_e, found_e, no_moveout


@_kernel()
def coarse_detect(pw, t0, geom, gate, scale, int_data, detect_ratio, k_wrap, width, no_moveout_fraction):
    """The coarse stage of one array after the matched filter, fused (one call per chunk): noise level
    (``noise_power``, every 4th lag), its floor, the detection threshold, ``coarse_peaks`` (pw (A, nc, m) float32,
    the decimated |z|², zeroed in place at no-moveout lags) and the picks as paths.

    t0 (A,) s; geom = (c mm/s, fs Hz, template ref, decimation); gate = (min, max) one-way path (mm); scale =
    ((2/decimation)², band fraction, Σh²) (decimated -> fine |z|², the band's share of the template energy);
    ``int_data``: the noise floor is int quantisation (else 1e-24 of the largest power); detect_ratio the
    detection threshold (linear power ratio). Returns (d_s, strength_s, d_e, strength_e) (A, nc) (mm; power
    over noise where detected, else 0), no_moveout (A,), noise (A,) (fine |z|² units) and the strongest
    channel's coarse SNR (A,) dB."""
    A, nc, m = pw.shape
    c, fs, ref, dec = geom[0], geom[1], geom[2], geom[3]
    sc, band_fraction, e2 = scale[0], scale[1], scale[2]
    if int_data:
        floor = 2 * e2 * (1.0 / 12)  # the quantisation noise
    else:
        top = np.float32(1e-30)
        for a in range(A):
            for i in range(nc):
                for k in range(m):
                    top = max(top, pw[a, i, k])
        floor = 2 * e2 * (1e-24 * np.float64(top) * sc)
    noise = noise_power(pw, 4) * sc / band_fraction
    thr = np.empty(A)
    lag_lo = np.empty(A)
    lag_hi = np.empty(A)
    for a in range(A):
        noise[a] = max(noise[a], floor)
        thr[a] = detect_ratio * noise[a] / sc
        lag_lo[a] = ((gate[0] / c - t0[a]) * fs - ref) / dec
        lag_hi[a] = ((gate[1] / c - t0[a]) * fs - ref) / dec
    k, y0, k_e, y0_e, found_e, no_moveout = coarse_peaks(pw, thr, lag_lo, lag_hi, k_wrap, width, no_moveout_fraction)
    d_s = np.empty((A, nc))
    d_e = np.empty((A, nc))
    st_s = np.zeros((A, nc))
    st_e = np.zeros((A, nc))
    snr = np.empty(A)
    for a in range(A):
        best = -np.inf
        for i in range(nc):
            ys, ye = y0[a, i] * sc, y0_e[a, i] * sc
            best = max(best, ys)
            d_s[a, i] = c * (t0[a] + (k[a, i] * dec + ref) / fs)
            d_e[a, i] = c * (t0[a] + (k_e[a, i] * dec + ref) / fs)
            r = ys / noise[a]
            if r >= detect_ratio:
                st_s[a, i] = r
            r = ye / noise[a]
            if found_e[a, i] and r >= detect_ratio:
                st_e[a, i] = r
        peak_amp = np.sqrt(best) / e2
        snr[a] = 20 * np.log10(max(peak_amp, 1e-30) / np.sqrt(noise[a] / (2 * e2)))
    return d_s, st_s, d_e, st_e, no_moveout, noise, snr


@_kernel()
def _dot3(x, y, z, M, i):
    """x·M[i, 0] + y·M[i, 1] + z·M[i, 2] for M (k, 3), summed in that order as np.sum sums a 3-vector (no
    temporary array)."""
    return x * M[i, 0] + y * M[i, 1] + z * M[i, 2]


@_kernel()
def _circle_point(frame, l, r, psi, out):
    """out (3,) = c + l·u + r·(cos ψ·n1 + sin ψ·n2), frame (4, 3) = (c, u, n1, n2) of the linear array's axis."""
    cs, sn = np.cos(psi), np.sin(psi)
    for q in range(3):
        out[q] = frame[0, q] + l * frame[1, q] + r * (cs * frame[2, q] + sn * frame[3, q])


@_kernel()
def ransac_circle(frame, l, r, elements, d_c, pool, top, tol_mm):
    """Second array's start on the circle of solutions of the linear array's (l, r) (A,) mm: the sphere
    |s − e| = d of each candidate element top (A, kc) cuts the circle s(ψ) in ≤ 2 points; the point with the
    most inliers (|d_pred − d| < tol_mm among the detections ``pool`` (A, n)), refined by 4 Gauss-Newton steps in
    ψ on them. frame (4, 3) = (c, u, n1, n2); elements (n, 3) mm; d_c (A, n) mm. Returns s (A, 3), best score
    (A,) (-1: no candidate) and the inliers (A, n)."""
    A, n = d_c.shape
    kc = top.shape[1]
    s_out = np.zeros((A, 3))
    score_out = np.full(A, -1)
    inl_out = np.zeros((A, n), np.bool_)
    el = np.empty(n)
    rho = np.empty(n)
    alpha = np.empty(n)
    e2n = np.empty(n)
    for i in range(n):  # scalar arithmetic throughout: a 3-vector temporary in these loops is an allocation
        r0, r1, r2 = elements[i, 0] - frame[0, 0], elements[i, 1] - frame[0, 1], elements[i, 2] - frame[0, 2]
        el[i] = _dot3(r0, r1, r2, frame, 1)
        a1, a2 = _dot3(r0, r1, r2, frame, 2), _dot3(r0, r1, r2, frame, 3)
        rho[i] = np.hypot(a1, a2)
        alpha[i] = np.arctan2(a2, a1)
        e2n[i] = _dot3(elements[i, 0], elements[i, 1], elements[i, 2], elements, i)
    psi = np.empty(2 * kc)
    cand = np.empty(2 * kc, np.bool_)
    p = np.empty(3)
    ds = np.empty(3)
    for a in range(A):
        la, ra = l[a], r[a]
        for j in range(kc):
            t = top[a, j]
            K = ((la - el[t]) ** 2 + ra**2 + rho[t] ** 2 - d_c[a, t] ** 2) / (2 * ra * max(rho[t], 1e-9))
            cand[j] = cand[kc + j] = pool[a, t] and abs(K) <= 1.0 + tol_mm / max(ra, 1e-9)
            acs = np.arccos(min(max(K, -1.0), 1.0))
            psi[j] = alpha[t] + acs
            psi[kc + j] = alpha[t] - acs
        best, best_score = 0, -1
        for j in range(2 * kc):
            _circle_point(frame, la, ra, psi[j], p)
            p2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
            cnt = 0
            for i in range(n):
                if pool[a, i]:
                    d2 = p2 + e2n[i] - 2 * _dot3(p[0], p[1], p[2], elements, i)
                    if abs(np.sqrt(max(d2, 0.0)) - d_c[a, i]) < tol_mm:
                        cnt += 1
            sc = cnt if cand[j] else -1
            if sc > best_score:
                best, best_score = j, sc
        _circle_point(frame, la, ra, psi[best], p)
        p2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
        for i in range(n):
            if pool[a, i]:
                d2 = p2 + e2n[i] - 2 * _dot3(p[0], p[1], p[2], elements, i)
                inl_out[a, i] = abs(np.sqrt(max(d2, 0.0)) - d_c[a, i]) < tol_mm
        ps = psi[best]
        for _ in range(4):  # Gauss-Newton in ψ on the consensus set
            _circle_point(frame, la, ra, ps, p)
            for q in range(3):
                ds[q] = ra * (-np.sin(ps) * frame[2, q] + np.cos(ps) * frame[3, q])
            num, den = 0.0, 0.0
            for i in range(n):
                if inl_out[a, i]:
                    x, y, z = p[0] - elements[i, 0], p[1] - elements[i, 1], p[2] - elements[i, 2]
                    d = np.sqrt(x * x + y * y + z * z)
                    jac = (x * ds[0] + y * ds[1] + z * ds[2]) / max(d, 1e-9)
                    num += jac * (d_c[a, i] - d)
                    den += jac * jac
            if den > 0:
                ps += num / den
        _circle_point(frame, la, ra, ps, p)
        s_out[a] = p
        score_out[a] = best_score
    return s_out, score_out, inl_out


@_kernel()
def _interp(x, xp, fp):
    """np.interp(x, xp, fp) for a scalar x and increasing xp (end values outside), by bisection."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    t = (x - xp[lo]) / (xp[hi] - xp[lo])
    return fp[lo] + t * (fp[hi] - fp[lo])


@_kernel()
def span(w, margin):
    """(A, n) mask of the element index range of w > 0, widened by ``margin`` on both sides (none: all False)."""
    A, n = w.shape
    out = np.zeros((A, n), np.bool_)
    for a in range(A):
        first, last = n, -1
        for i in range(n):
            if w[a, i] > 0:
                first = min(first, i)
                last = i
        for i in range(max(0, first - margin), min(n, last + margin + 1)):
            out[a, i] = True
    return out


@_kernel()
def phase_setup(w, amp, theta, cov, E, grow, gap, core_ratio, fs, c, pin_limit):
    """The phase passes' element sets from the envelope fit (θ (A, p), cov (A, p, p), final weights w (A, n),
    envelope amplitudes amp (A, n); E the n elements' table as ``predict_paths``): ``span`` (the used range
    widened by ``grow``), the core (used elements within core_ratio of the strongest amplitude, their main
    cluster bridging ``gap``) and pin (A,): every core element's predicted arrival SD (samples, from cov with
    NaN as 0) ≤ pin_limit (the phase lattice is unambiguous)."""
    A, n = w.shape
    p = theta.shape[1]
    sp = span(w, grow)
    a_env = np.zeros((A, n))
    core = np.zeros((A, n), np.bool_)
    pin = np.ones(A, np.bool_)
    C = np.empty((p, p))
    J = np.empty(p)
    for q in range(A):
        mx = 0.0
        for i in range(n):
            if w[q, i] > 0:
                a_env[q, i] = amp[q, i]
            mx = max(mx, a_env[q, i])
        for i in range(n):
            core[q, i] = a_env[q, i] >= mx * core_ratio and w[q, i] > 0
            if not core[q, i]:
                a_env[q, i] = 0.0
    mc = main_cluster(a_env, gap)
    for q in range(A):
        for r in range(p):
            for t in range(p):
                v = cov[q, r, t]
                C[r, t] = 0.0 if np.isnan(v) else min(max(v, -1.7976931348623157e308), 1.7976931348623157e308)
        for i in range(n):
            core[q, i] = core[q, i] and mc[q, i]
            if not core[q, i]:
                continue
            if p == 2:
                d = max(np.sqrt(max((E[i, 0] - theta[q, 0]) ** 2 + max(theta[q, 1], 0.0), 1e-12)), 1e-9)
                J[0], J[1] = (theta[q, 0] - E[i, 0]) / d, 0.5 / d
            else:
                x, y, z = theta[q, 0] - E[i, 0], theta[q, 1] - E[i, 1], theta[q, 2] - E[i, 2]
                d = max(np.sqrt(max(x * x + y * y + z * z, 1e-12)), 1e-9)
                J[0], J[1], J[2] = x / d, y / d, z / d
            v = 0.0
            for r in range(p):
                for t in range(p):
                    v += J[r] * C[r, t] * J[t]
            if not np.sqrt(max(v, 0.0)) * fs / c <= pin_limit:
                pin[q] = False
    return sp, core, pin


@_kernel()
def mahalanobis2(diff, cov):
    """(A,) diffᵀ cov⁻¹ diff for diff (A, p) and cov (A, p, p) (Jacobi-scaled inverse); NaN where singular."""
    A, p = diff.shape
    out = np.full(A, np.nan)
    for a in range(A):
        inv, ok = inverse_small(cov[a], p)
        if ok:
            s = 0.0
            for q in range(p):
                for t in range(p):
                    s += diff[a, q] * inv[q, t] * diff[a, t]
            out[a] = s
    return out


@_kernel()
def _window_lag(d_pred, t0, s0, c, fs, ref):
    """Template-start lag (window samples) of a one-way path d_pred (mm) in a window starting at sample s0."""
    return (d_pred / c - t0) * fs - ref - s0


@_kernel()
def _weight(amp, sig2, e2, d2, mm_per_sample, min_snr):
    """1/σ_d² (mm⁻²) of an element of amplitude amp under per-sample noise variance sig2: σ_d = σ/(amp·sqrt(d2))
    samples (the delay CRLB, d2 = Σh'²); 0 below the matched-filter SNR amp·sqrt(Σh²)/σ = min_snr (linear)."""
    if amp * np.sqrt(e2 / sig2) >= min_snr:
        return 1.0 / (sig2 / max(amp * amp * d2, 1e-300) * mm_per_sample**2)
    return 0.0


@_kernel()
def _power(z, a, i, k):
    """|z[a, i, k]|² in float32 (re² + im², as NumPy squares a complex64 window)."""
    v = z[a, i, k]
    return v.real * v.real + v.imag * v.imag


@_kernel()
def envelope_picks(z, s0, t0, d_pred, inside, ok, gate, geom, noise, e2, d2, min_snr):
    """Envelope picks of one array's elements around the predicted paths d_pred (A, n) mm.

    z (A, n, N) complex64 analytic matched-filter output on windows starting at samples s0 (A, n); per element
    the maximum of |z|² (float32) within ±gate of the predicted lag (lags 1 .. N − L − 1), refined by a parabola
    through log|z|².
    geom = (c mm/s, fs Hz, template reference index, L template length); noise (A,) noise power of |z|;
    e2 = Σh², d2 = Σh'² (envelope); min_snr linear; ok (A,) False: weights 0. Returns the one-way path (A, n) mm
    (NaN where none), amplitude (A, n) (input units), usable (A, n) and the weight 1/σ_d² (A, n) mm⁻²."""
    A, n, N = z.shape
    c, fs, ref, L = geom[0], geom[1], geom[2], int(geom[3])
    hi = N - L - 1
    g = int(np.floor(gate + 0.5))
    dist = np.full((A, n), np.nan)
    amp = np.zeros((A, n))
    usable = np.zeros((A, n), np.bool_)
    w = np.zeros((A, n))
    tiny = np.float32(1e-30)
    half = np.float32(0.5)
    for a in range(A):
        sig2 = noise[a] / (2 * e2)
        for i in range(n):
            x = _window_lag(d_pred[a, i], t0[a], s0[a, i], c, fs, ref)
            if not (inside[a, i] and np.isfinite(x) and x >= 1 and x <= hi):
                continue
            k0 = int(np.rint(x))
            jb = -1
            eb = np.float32(-1.0)
            for o in range(-g, g + 1):
                k = k0 + o
                if k >= 1 and k <= hi and abs(k - x) <= gate + 0.5:
                    e = _power(z, a, i, k)
                    if jb < 0 or e > eb:
                        jb, eb = k, e
            if jb < 0:
                continue
            lm = np.log(max(_power(z, a, i, jb - 1), tiny))
            l0 = np.log(max(eb, tiny))
            lp = np.log(max(_power(z, a, i, jb + 1), tiny))
            den = lm - 2 * l0 + lp
            frac = np.float32(0.0)
            if den < 0:
                frac = min(max(half * (lm - lp) / den, np.float32(-1.0)), np.float32(1.0))
            pk = np.float64(np.exp(half * (l0 - np.float32(0.25) * (lm - lp) * frac))) / e2
            if not pk > 0:
                continue
            dist[a, i] = c * (t0[a] + ((s0[a, i] + (jb + np.float64(frac))) + ref) / fs)
            amp[a, i] = pk
            usable[a, i] = True
            if ok[a]:
                w[a, i] = _weight(pk, sig2, e2, d2, c / fs, min_snr)
    return dist, amp, usable, w


@_kernel()
def phase_picks(z, s0, t0, d_pred, inside, ok, flip, geom, tab_phase, tab_delta, tab_mag, noise, e2, d2, min_snr):
    """Carrier-phase picks of one array's elements at the predicted paths d_pred (A, n) mm.

    z (A, n, N) complex64 analytic matched-filter output on windows starting at s0 (A, n); per element (predicted
    lag within 1 .. N − L − 1) the lag kn nearest the prediction, δ with arg R(δ) = arg z[kn] (the template's
    phase table tab_phase -> tab_delta), the inverted pulse (phase − π) taken where nearer if ``flip``; amplitude
    |z| / (Σh²·|R(δ)|). geom, noise, e2, d2 (= Σh'², phase), min_snr, ok as ``envelope_picks``. Returns the
    one-way path (A, n) mm (NaN where none), amplitude, usable, weight 1/σ_d² (A, n) mm⁻²."""
    A, n, N = z.shape
    c, fs, ref, L = geom[0], geom[1], geom[2], int(geom[3])
    dist = np.full((A, n), np.nan)
    amp = np.zeros((A, n))
    usable = np.zeros((A, n), np.bool_)
    w = np.zeros((A, n))
    pi32 = np.float32(np.pi)
    two_pi32 = np.float32(2 * np.pi)
    lo, hi = tab_phase[0], tab_phase[-1]
    for a in range(A):
        sig2 = noise[a] / (2 * e2)
        for i in range(n):
            x = _window_lag(d_pred[a, i], t0[a], s0[a, i], c, fs, ref)
            if not (inside[a, i] and np.isfinite(x) and x >= 1 and x <= N - L - 1):
                continue
            kn = int(np.rint(min(max(x, 0.0), N - L)))
            zn = z[a, i, kn]
            ph = np.float32(np.arctan2(zn.imag, zn.real))
            u = (ph + pi32) % two_pi32 - pi32
            delta = _interp(min(max(np.float64(u), lo), hi), tab_phase, tab_delta)
            if flip:  # an inverted pulse (a directivity side lobe): take it when nearer the prediction
                u = (ph - pi32 + pi32) % two_pi32 - pi32
                delta_n = _interp(min(max(np.float64(u), lo), hi), tab_phase, tab_delta)
                if abs(kn - delta_n - x) < abs(kn - delta - x):
                    delta = delta_n
            pk = np.float64(np.abs(zn)) / (e2 * _interp(delta, tab_delta, tab_mag))
            if not pk > 0:
                continue
            dist[a, i] = c * (t0[a] + ((s0[a, i] + (kn - delta)) + ref) / fs)
            amp[a, i] = pk
            usable[a, i] = True
            if ok[a]:
                w[a, i] = _weight(pk, sig2, e2, d2, c / fs, min_snr)
    return dist, amp, usable, w


@_kernel()
def kept(w, keep):
    """A copy of the weights w (A, n) with 0 where ``keep`` (A, n) is False."""
    A, n = w.shape
    out = np.zeros((A, n))
    for a in range(A):
        for i in range(n):
            if keep[a, i]:
                out[a, i] = w[a, i]
    return out


@_kernel()
def envelope_pass(z, s0, t0, theta, E, inside, ok, gate, geom, noise, e2, d2, min_snr, w_prev, grow, gap, masked):
    """``envelope_picks`` at the paths of θ (A, p) to the elements E (``predict_paths``); with ``masked`` the
    weights are kept only on the main cluster (``main_cluster``, bridging ``gap``) of the elements inside the
    used range of w_prev (A, n) widened by ``grow`` (``span``). Returns as ``envelope_picks``."""
    d_pred = predict_paths(theta, E)
    dist, amp, usable, w = envelope_picks(z, s0, t0, d_pred, inside, ok, gate, geom, noise, e2, d2, min_snr)
    if masked:
        w = kept(w, main_cluster(kept(w, span(w_prev, grow)), gap))
    return dist, amp, usable, w


@_kernel()
def phase_pass(z, s0, t0, theta, E, inside, ok, flip, geom, tab_phase, tab_delta, tab_mag, noise, e2, d2, min_snr,
               keep, gap):
    """``phase_picks`` at the paths of θ (A, p) to the elements E (``predict_paths``), the weights kept only on
    the elements ``keep`` (A, n) and then on their main cluster (``main_cluster``, bridging ``gap``). Returns as
    ``phase_picks``."""
    d_pred = predict_paths(theta, E)
    dist, amp, usable, w = phase_picks(z, s0, t0, d_pred, inside, ok, flip, geom, tab_phase, tab_delta, tab_mag,
                                       noise, e2, d2, min_snr)
    w = kept(w, keep)
    return dist, amp, usable, kept(w, main_cluster(w, gap))


@_kernel()
def array_summary(amp, usable, noise, e2):
    """One array's summary per acquisition from its element amplitudes amp (A, n) (usable (A, n)) and noise power
    (A,): RMS amplitude over the usable elements (noise-debiased; NaN where none), the strongest one's SNR (dB;
    NaN where none) and the per-sample noise σ."""
    A, n = amp.shape
    amplitude = np.full(A, np.nan)
    snr = np.full(A, np.nan)
    sig = np.empty(A)
    for a in range(A):
        sig[a] = np.sqrt(noise[a] / (2 * e2))
        cnt, tot, peak = 0, 0.0, 0.0
        for i in range(n):
            if usable[a, i]:
                cnt += 1
                tot += amp[a, i] ** 2 - 2 * sig[a] ** 2 / e2
                peak = max(peak, amp[a, i])
        if cnt > 0:
            amplitude[a] = np.sqrt(max(tot / cnt, 0.0))
            snr[a] = 20 * np.log10(max(peak, 1e-30) / sig[a])
    return amplitude, snr, sig


@_kernel()
def clipped(rf):
    """(A,) whether acquisition a of the int16 channel data rf (A, n, S) reaches full scale (32767 or −32768)."""
    A, n, S = rf.shape
    out = np.zeros(A, np.bool_)
    for a in range(A):
        hi, lo = rf[a, 0, 0], rf[a, 0, 0]
        for i in range(n):
            for k in range(S):
                v = rf[a, i, k]
                hi = max(hi, v)
                lo = min(lo, v)
        out[a] = hi >= 32767 or lo <= -32768
    return out


@_kernel()
def choose_arrival(a, theta_e, ok_e, inl_e, theta_s, ok_s, inl_s, tol_mm, d_e, pool_e, min_support,
                   support_fraction):
    """mapcal.acoustics.arrivals.choose per acquisition: between the hypothesis fitted to each channel's earliest
    peak (e) and to its strongest (s), θ = (l, r²) (A, 2), ok (A,), inliers (A, nc) on the coarse elements at
    coordinates a (nc,) mm. Returns take_e, competing, support, support_other, ambiguous (A,) and lone (A,): the
    coarse index of the one earlier detection inside the taken arrival's aperture where that alone makes the
    acquisition ambiguous, else −1 (``confirm_lone`` checks it on the neighbouring elements)."""
    A, nc = inl_e.shape
    take = np.zeros(A, np.bool_)
    competing = np.zeros(A, np.bool_)
    support = np.zeros(A, np.int64)
    support_o = np.zeros(A, np.int64)
    ambiguous = np.zeros(A, np.bool_)
    lone = np.full(A, -1, np.int64)
    for q in range(A):
        ne, ns, nu = 0, 0, 0
        diff, n_same = 0.0, 0
        for i in range(nc):
            ne += inl_e[q, i]
            ns += inl_s[q, i]
            if inl_e[q, i] or inl_s[q, i]:
                de = np.sqrt(max((a[i] - theta_e[q, 0]) ** 2 + max(theta_e[q, 1], 0.0), 1e-12))
                ds = np.sqrt(max((a[i] - theta_s[q, 0]) ** 2 + max(theta_s[q, 1], 0.0), 1e-12))
                nu += 1
                diff += de - ds
                n_same += abs(de - ds) < tol_mm
        nu = max(nu, 1)
        diff /= nu
        both = ok_e[q] and ok_s[q]
        same = n_same >= 0.5 * nu
        e_earlier = diff < 0
        enough_e = ne >= max(min_support, support_fraction * ns)
        enough_s = ns >= max(min_support, support_fraction * ne)
        if both and not same:
            t = enough_e if e_earlier else not enough_s
        else:
            t = ne >= ns if both else ok_e[q]
        take[q] = t
        competing[q] = both and not same and enough_e and enough_s
        support[q] = ne if t else ns
        support_o[q] = ns if t else ne
        amb = (both and not same and e_earlier and not t) or support[q] < min_support
        # an earlier detection inside the taken arrival's aperture that it does not explain
        th = theta_e[q] if t else theta_s[q]
        inl = inl_e[q] if t else inl_s[q]
        n_in = 0
        for i in range(nc):
            n_in += inl[i]
        seen = 0
        n_early, i_early = 0, -1
        for i in range(nc):
            seen += inl[i]
            inside = (seen > 0 and seen < n_in) or inl[i]
            if inside and pool_e[q, i]:
                d_taken = np.sqrt(max((a[i] - th[0]) ** 2 + max(th[1], 0.0), 1e-12))
                if d_e[q, i] < d_taken - tol_mm:
                    n_early += 1
                    i_early = i
        if n_early == 1 and not amb:
            lone[q] = i_early
        ambiguous[q] = amb or n_early > 0
    return take, competing, support, support_o, ambiguous, lone


@_kernel()
def gather_windows(rf, s0, N):
    """Windows rf[a, i, s0[a, i] : s0[a, i] + N] (A, n, N) as float32, for rf (A, n, S) of any real dtype and
    window starts s0 (A, n) within 0 .. S − N."""
    A, n = s0.shape
    out = np.empty((A, n, N), np.float32)
    for a in range(A):
        for i in range(n):
            k = s0[a, i]
            for j in range(N):
                out[a, i, j] = rf[a, i, k + j]
    return out


@_kernel()
def joint_irls(theta0, d, w, d_other, w_other, E, iterations, huber_k, reject_sigmas, g_index):
    """``irls`` of one array's measurements d, w (A, n) with another array's d_other, w_other (A, n_o) in front
    (n_o = 0: none), model elements E (n_o + n, p or 1) in that order; the final weights of the n columns only.
    Returns θ, cov, w (A, n), ok as ``irls``."""
    A, n = d.shape
    n_o = d_other.shape[1]
    idx = np.arange(n_o + n)
    if n_o == 0:
        theta, cov, wf, ok = irls(theta0, d, w, E, idx, iterations, huber_k, reject_sigmas, False, g_index)
        return theta, cov, wf, ok
    d_all = np.empty((A, n_o + n))
    w_all = np.empty((A, n_o + n))
    for a in range(A):
        for i in range(n_o):
            d_all[a, i], w_all[a, i] = d_other[a, i], w_other[a, i]
        for i in range(n):
            d_all[a, n_o + i], w_all[a, n_o + i] = d[a, i], w[a, i]
    theta, cov, wf, ok = irls(theta0, d_all, w_all, E, idx, iterations, huber_k, reject_sigmas, False, g_index)
    return theta, cov, np.ascontiguousarray(wf[:, n_o:]), ok


@_kernel()
def wide_fit(d, w, inl, theta_r, ok_r, ok0, d_other, w_other, Em, E, t0, s0, kp, par):
    """The fine stage's first fit (fits._ArrayFit.run, step 1-2): the weights w (A, n) kept on the main cluster
    of the RANSAC consensus set inl (bridging gap), ``joint_irls`` from the RANSAC θ_r, and which acquisitions'
    fitted arrivals moved by more than half the gate from the window's prediction kp (A, n) (window lags) on the
    used range widened by 2 gap. par = (iterations, huber_k, reject_sigmas, g_index, gap, c, fs, ref, gate).
    Returns θ1, w1, ok1 (& ok_r & ok0), moved (A,)."""
    A, n = d.shape
    iterations, huber_k, reject_sigmas, g_index = int(par[0]), par[1], par[2], int(par[3])
    gap, c, fs, ref, gate = int(par[4]), par[5], par[6], par[7], par[8]
    wi = np.empty((A, n))
    for a in range(A):
        for i in range(n):
            wi[a, i] = w[a, i] * inl[a, i]
    mc = main_cluster(wi, gap)
    wm = np.empty((A, n))
    for a in range(A):
        for i in range(n):
            wm[a, i] = w[a, i] * mc[a, i]
    theta1, _, w1, ok1 = joint_irls(theta_r, d, wm, d_other, w_other, Em, iterations, huber_k, reject_sigmas, g_index)
    dp = predict_paths(theta1, E)
    sp = span(w1, 2 * gap)
    moved = np.zeros(A, np.bool_)
    for a in range(A):
        ok1[a] = ok1[a] and ok_r[a] and ok0[a]
        if not ok1[a]:
            continue
        for i in range(n):
            kp1 = (dp[a, i] / c - t0[a]) * fs - ref - s0[a, i]
            if abs(kp1 - kp[a, i]) > gate / 2 and sp[a, i]:
                moved[a] = True
    return theta1, w1, ok1, moved


@_kernel()
def fine_fit(z, s0, t0, theta1, w1, ok1, E, inside, noise, d_other, w_other, Em, par, tab_phase, tab_delta,
             tab_mag):
    """The fine stage after the first fit (fits._ArrayFit.run, steps 3-4): two narrow-gate envelope passes, each
    refitted; then (``phase``) the phase passes from the envelope fit's core and span (``phase_setup``), each
    refitted, kept only where consistent with the envelope fit and pinned. par: see fits._ArrayFit._par.
    Returns θ, cov, w, d (A, n), ok, amp, usable as fits._ArrayFit.run."""
    A, n = w1.shape
    c, fs = par[0], par[1]
    geom = par[0:4]  # c, fs, template reference, template length
    it3, huber_k, reject_sigmas, g_index = int(par[4]), par[5], par[6], int(par[7])
    narrow_gate, narrow_snr, grow, gap = par[8], par[9], int(par[10]), int(par[11])
    e2, d2_env, d2 = par[12], par[13], par[14]
    phase, phase_passes, flip, phase_snr = par[15] > 0, int(par[16]), par[17] > 0, par[18]
    core_gap, core_ratio, pin_limit, consistency2 = int(par[19]), par[20], par[21], par[22]
    theta2, w2, ok2 = theta1, w1, ok1
    p = theta1.shape[1]
    cov2 = np.empty((A, p, p))
    d_env = np.empty((A, n))
    amp = np.empty((A, n))
    usable = np.empty((A, n), np.bool_)
    for _ in range(2):
        d_env, amp, usable, w = envelope_pass(z, s0, t0, theta2, E, inside, ok1, narrow_gate, geom, noise, e2,
                                              d2_env, narrow_snr, w2, grow, gap, True)
        theta2, cov2, w2, ok2 = joint_irls(theta2, d_env, w, d_other, w_other, Em, it3, huber_k, reject_sigmas,
                                           g_index)
        for a in range(A):
            ok2[a] = ok2[a] and ok1[a]
    if not phase:
        ok = ok2.copy()
        return theta2, cov2, w2, d_env, ok, amp, usable
    sp, core, pin = phase_setup(w2, amp, theta2, cov2, E, grow, core_gap, core_ratio, fs, c, pin_limit)
    theta, cov, wf, ok3, d = theta2, cov2, w2, ok2, d_env
    amp_p, us_p = amp, usable
    for i in range(phase_passes):
        first = i == 0 and phase_passes > 1
        d, amp_p, us_p, w3 = phase_pass(z, s0, t0, theta, E, inside, ok2, flip and not first, geom, tab_phase,
                                        tab_delta, tab_mag, noise, e2, d2, phase_snr, core if first else sp, gap)
        theta, cov, wf, ok3 = joint_irls(theta, d, w3, d_other, w_other, Em, it3, huber_k, reject_sigmas, g_index)
    m2 = mahalanobis2(theta - theta2, cov2)
    theta_o, cov_o, w_o, d_o = theta.copy(), cov.copy(), wf.copy(), d.copy()
    ok = np.empty(A, np.bool_)
    for a in range(A):
        env = not (np.isfinite(m2[a]) and m2[a] <= consistency2) or not ok3[a] or not pin[a]
        if env:
            theta_o[a] = theta2[a]
            cov_o[a] = cov2[a]
            w_o[a] = w2[a]
            d_o[a] = d_env[a]
        ok[a] = (ok2[a] if env else ok3[a]) and ok2[a]
    return theta_o, cov_o, w_o, d_o, ok, amp_p, us_p


@intrinsic
def _fma32(typingctx, a, b, c):
    """a·b + c in float32 with one rounding (LLVM's fma)."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        f = ir.FloatType()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f, [f, f, f]), "llvm.fma.f32")
        return builder.call(fn, args)

    return sig, codegen


@_kernel()
def _cmul(x, h):
    """x·h of two complex64 as NumPy's SIMD loop computes it on this machine (measured: re = fma(a, c, −b·d),
    im = fma(a, d, b·c)), so the compiled matched filter is bitwise the NumPy one it replaces."""
    return np.complex64(complex(_fma32(x.real, h.real, -(x.imag * h.imag)), _fma32(x.real, h.imag, x.imag * h.real)))


@_kernel()
def coarse_power(rf, rows, cols, lo, H_band, pw, block):
    """The decimated matched filter of the coarse subset: pw[a, cols[j]] = |ifft(rfft(rf[a, rows[j]])[lo : lo + m]
    · H_band)|² (float32, re² + im² as NumPy squares a complex64 array) for rf (A, n, S) any real dtype (cast to
    float32), H_band (m,) complex64 and pw (A, nc, m) float32; the transforms (scipy.fft in compiled code,
    rocket-fft) on ``block`` acquisitions at a time (a cache-sized block) — the same transforms, in the same
    precision, as scipy.fft on the block in NumPy (channels._Channels.detect)."""
    A, S = rf.shape[0], rf.shape[2]
    k = rows.shape[0]
    m = H_band.shape[0]
    for i0 in range(0, A, block):
        b = min(block, A - i0)
        x = np.empty((b, k, S), np.float32)
        for a in range(b):
            for j in range(k):
                r = rows[j]
                for t in range(S):
                    x[a, j, t] = rf[i0 + a, r, t]
        X = scipy.fft.rfft(x, axis=-1)
        y = np.empty((b, k, m), np.complex64)
        for a in range(b):
            for j in range(k):
                for t in range(m):
                    y[a, j, t] = _cmul(X[a, j, lo + t], H_band[t])
        z = scipy.fft.ifft(y, axis=-1, overwrite_x=True)
        for a in range(b):
            for j in range(k):
                c = cols[j]
                for t in range(m):
                    v = z[a, j, t]
                    pw[i0 + a, c, t] = v.real * v.real + v.imag * v.imag


@_kernel()
def confirm_lone(rf, rows, lag, lo, H_band, thr, half):
    """Whether a lone earlier coarse detection is seen on the elements beside it (fits._confirm_lone): for each
    acquisition a with rows[a] (A, k) ≥ 0 (the detecting element's neighbours in rf (A, n, S); −1: none), their
    decimated matched-filter power (``coarse_power``, the same transforms) reaches thr[a] (pw units) at a lag
    within ±half of lag[a] (decimated lags). Returns (A,) bool, False where rows[a] is all −1."""
    A, k = rows.shape
    m = H_band.shape[0]
    out = np.zeros(A, np.bool_)
    for a in range(A):
        nr = 0
        for j in range(k):
            nr += rows[a, j] >= 0
        if nr == 0:
            continue
        r = np.empty(nr, np.int64)
        nr = 0
        for j in range(k):
            if rows[a, j] >= 0:
                r[nr] = rows[a, j]
                nr += 1
        pw = np.empty((1, nr, m), np.float32)
        coarse_power(rf[a : a + 1], r, np.arange(nr), lo, H_band, pw, 1)
        k0 = max(int(np.floor(lag[a] - half)), 0)
        k1 = min(int(np.ceil(lag[a] + half)), m - 1)
        t = np.float32(thr[a])
        for j in range(nr):
            for kk in range(k0, k1 + 1):
                if pw[0, j, kk] >= t:
                    out[a] = True
    return out


@_kernel()
def windows(rf, theta, E, t0, geom, G, N, H_fine, block):
    """Fine windows of N samples around the one-way paths d_pred (A, n) mm of θ (A, p) to the elements E
    (``predict_paths``) in rf (A, n, S)
    (channels._Channels.windows): the predicted template-start lag kp_abs (samples; −1e9 where not finite), the
    window start s0 = clip(floor(kp_abs) − G − 1, 0, S − N), kp = kp_abs − s0, whether the window holds the
    template (kp in 1 .. N − L − 1), and the windows' analytic matched-filter output z = ifft(rfft(window) ·
    H_fine, N) (A, n, N) complex64 (H_fine (N // 2 + 1,) complex64 the conjugate template spectrum with the positive
    frequencies doubled; the windows ``gather_windows``, float32; the transforms on ``block`` acquisitions at a
    time, scipy.fft in compiled code). geom = (c mm/s, fs Hz, template reference, L). Returns s0 (int64), kp,
    inside, z."""
    d_pred = predict_paths(theta, E)
    A, n = d_pred.shape
    S = rf.shape[2]
    c, fs, ref, L = geom[0], geom[1], geom[2], geom[3]
    s0 = np.empty((A, n), np.int64)
    kp = np.empty((A, n))
    inside = np.empty((A, n), np.bool_)
    for a in range(A):
        for i in range(n):
            x = (d_pred[a, i] / c - t0[a]) * fs - ref
            finite = np.isfinite(x)
            if not finite:
                x = -1e9
            s = min(max(np.int64(np.floor(x)) - G - 1, 0), S - N)
            s0[a, i] = s
            kp[a, i] = x - s
            inside[a, i] = finite and kp[a, i] >= 1 and kp[a, i] <= N - L - 1
    win = gather_windows(rf, s0, N)
    nh = H_fine.shape[0]
    if A <= block:  # one block (one acquisition at a time): no copy
        return s0, kp, inside, _analytic(win, H_fine, N, nh)
    z = np.empty((A, n, N), np.complex64)
    for i0 in range(0, A, block):
        z[i0 : i0 + block] = _analytic(np.ascontiguousarray(win[i0 : i0 + block]), H_fine, N, nh)
    return s0, kp, inside, z


@_kernel()
def _analytic(win, H_fine, N, nh):
    """ifft(rfft(win) · H_fine, n = N) along the last axis (complex64) for win (b, n, N) float32."""
    b, n = win.shape[0], win.shape[1]
    X = scipy.fft.rfft(win, axis=-1)
    y = np.zeros((b, n, N), np.complex64)  # the one-sided product, zero-padded to N (as ifft(·, n=N) pads)
    for a in range(b):
        for i in range(n):
            for t in range(nh):
                y[a, i, t] = _cmul(X[a, i, t], H_fine[t])
    return scipy.fft.ifft(y, axis=-1, overwrite_x=True)


@_kernel()
def array_result(theta, cov, wf, d, amp, usable, noise, snr_c, ok_fit, ok_c, e2, par):
    """One array's per-acquisition result after its fine stage (fits._linear_part, _segment_chunk): elements used
    (wf > 0), ``array_summary`` (the amplitude NaN where ok_c (A,) is False; the SNR the coarse snr_c where
    none), and whether the fit is accepted: ok_fit and ok_c, at least min_elements, SNR >= min_snr_db, finite θ,
    and for the line (p = 2: θ = (l, r²)) max(sd_l, sd_r) <= max_sd_mm (NaN ignored) and min_range_mm <= r <=
    max_range_mm, for a point (p = 3) every coordinate's SD <= max_sd_mm. par = (min_elements, min_snr_db,
    max_sd_mm, min_range_mm, max_range_mm). Returns n_used, amplitude, snr, noise σ, ok (A,) and the paths and
    amplitudes with NaN where unused / not usable (A, n)."""
    A, n = wf.shape
    p = theta.shape[1]
    min_el, min_snr, max_sd, r_lo, r_hi = par[0], par[1], par[2], par[3], par[4]
    amplitude, snr, sig = array_summary(amp, usable, noise, e2)
    n_used = np.zeros(A, np.int64)
    ok = np.empty(A, np.bool_)
    dist = np.full((A, n), np.nan)
    amp_out = np.full((A, n), np.nan)
    for a in range(A):
        for i in range(n):
            if wf[a, i] > 0:
                n_used[a] += 1
                dist[a, i] = d[a, i]
            if usable[a, i]:
                amp_out[a, i] = amp[a, i]
        if not np.isfinite(snr[a]):
            snr[a] = snr_c[a]
        if not ok_c[a]:
            amplitude[a] = np.nan
        good = ok_fit[a] and n_used[a] >= min_el and snr[a] >= min_snr
        for q in range(p):
            good = good and np.isfinite(theta[a, q])
        if p == 2:
            r = np.sqrt(max(theta[a, 1], 0.0))
            sd_l = np.sqrt(abs(cov[a, 0, 0]))
            sd_r = np.sqrt(abs(cov[a, 1, 1])) / max(2 * r, 1e-9)
            sd = sd_r if np.isnan(sd_l) else (sd_l if np.isnan(sd_r) else max(sd_l, sd_r))
            good = good and sd <= max_sd and r >= r_lo and r <= r_hi
        else:
            for q in range(p):
                good = good and np.sqrt(abs(cov[a, q, q])) <= max_sd
        ok[a] = good and ok_c[a]
    return n_used, amplitude, snr, sig, ok, dist, amp_out


@_kernel()
def _pos(v):
    """max(v, 0) with NaN kept (np.maximum(v, 0.0))."""
    return v if (v > 0 or np.isnan(v)) else 0.0


@_kernel()
def line_coordinates(theta, cov, competing, centre_x, ux):
    """The linear array's lateral position (image x, mm) and range from θ = (l, r²) (A, 2) and cov (A, 2, 2) on the
    array axis with centre x ``centre_x`` and direction x-component ``ux`` (pipeline._assemble): lateral, range,
    their SDs, and the competing arrival's θ (A, 2) as lateral and range (NaN stays NaN)."""
    A = theta.shape[0]
    lateral, rng, sd_lat, sd_rng = np.empty(A), np.empty(A), np.empty(A), np.empty(A)
    c_lat, c_rng = np.empty(A), np.empty(A)
    for a in range(A):
        lateral[a] = centre_x + theta[a, 0] * ux
        rng[a] = np.sqrt(_pos(theta[a, 1]))
        sd_lat[a] = np.sqrt(_pos(cov[a, 0, 0])) * abs(ux)
        two_r = 2 * rng[a]
        sd_rng[a] = np.sqrt(_pos(cov[a, 1, 1])) / (two_r if (two_r > 1e-9 or np.isnan(two_r)) else 1e-9)
        c_lat[a] = centre_x + competing[a, 0] * ux
        c_rng[a] = np.sqrt(_pos(competing[a, 1]))
    return lateral, rng, sd_lat, sd_rng, c_lat, c_rng


@_kernel()
def wide_stage_line(z, s0, t0, theta0, E, inside, ok0, noise, env, a, u, ransac, kp, par):
    """The linear array's fine stage up to its first fit (fits._ArrayFit.run steps 1-2) in one call: the wide-gate
    envelope picks (``envelope_pass``; env = (gate, c, fs, ref, L, e2, d2_env, min_snr)), RANSAC of the line on all
    elements with its consensus fit (``ransac_line_fit``; a (n,) element coordinates, u the draws, ransac =
    (min_score, min_range_mm, tol_mm, min_support, support_fraction, huber_k, reject_sigmas)) and ``wide_fit``
    (par). Returns θ1, w1, ok1, moved (A,)."""
    A, n = inside.shape
    d, _, _, w = envelope_pass(z, s0, t0, theta0, E, inside, ok0, env[0], env[1:5], noise, env[5], env[6], env[7],
                               np.zeros((A, n)), 0, 0, False)
    idx = np.arange(n)
    theta_r, ok_r, inl = ransac_line_fit(a, d, w, u, int(ransac[0]), ransac[1], ransac[2], False, int(ransac[3]),
                                         ransac[4], E, idx, 4, ransac[5], ransac[6], True, 1)
    empty = np.zeros((A, 0))
    return wide_fit(d, w, inl, theta_r, ok_r, ok0, empty, empty, E, E, t0, s0, kp, par)


@_kernel()
def coarse_line(a, d_s, st_s, d_e, st_e, u_s, u_e, E, idx, par):
    """The linear array's coarse hypotheses and their choice in one call (fits._linear_part, arrivals.choose):
    ``ransac_line_fit`` on each channel's strongest (d_s, st_s) and earliest (d_e, st_e) peak (A, nc) with the
    draws u_s, u_e, then ``choose_arrival``. a (nc,) the coarse elements' coordinates, idx (nc,) their indices
    in E (n, 1). par = (min_score, min_range_mm, tol_mm, min_support, support_fraction, huber_k, reject_sigmas).
    Returns θ_e, ok_e, inl_e, θ_s, ok_s, inl_s, take_e, competing, support, support_other, ambiguous, lone."""
    ms, r_min, tol, n_sup, f_sup, hk, rej = int(par[0]), par[1], par[2], int(par[3]), par[4], par[5], par[6]
    theta_s, ok_s, inl_s = ransac_line_fit(a, d_s, st_s, u_s, ms, r_min, tol, False, n_sup, f_sup, E, idx, 4, hk, rej,
                                           True, 1)
    theta_e, ok_e, inl_e = ransac_line_fit(a, d_e, st_e, u_e, ms, r_min, tol, True, n_sup, f_sup, E, idx, 4, hk, rej,
                                           True, 1)
    A, nc = d_e.shape
    pool_e = np.empty((A, nc), np.bool_)
    for q in range(A):
        for i in range(nc):
            pool_e[q, i] = st_e[q, i] > 0
    take, competing, support, support_o, ambiguous, lone = choose_arrival(a, theta_e, ok_e, inl_e, theta_s, ok_s,
                                                                          inl_s, tol, d_e, pool_e, n_sup, f_sup)
    return theta_e, ok_e, inl_e, theta_s, ok_s, inl_s, take, competing, support, support_o, ambiguous, lone


@_kernel()
def perpendicular(rel, l, u):
    """The component of rel (A, 3) perpendicular to the unit axis u (3,) given l = rel · u (A,): its norm (A,)
    (np.linalg.norm's order: (x² + y²) + z²) and unit vector (A, 3) (the norm clamped at 1e-9) (pipeline._assemble)."""
    A = rel.shape[0]
    dist = np.empty(A)
    g = np.empty((A, 3))
    for a in range(A):
        p0, p1, p2 = rel[a, 0] - l[a] * u[0], rel[a, 1] - l[a] * u[1], rel[a, 2] - l[a] * u[2]
        d = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        dist[a] = d
        m = d if (d > 1e-9 or np.isnan(d)) else 1e-9
        g[a, 0], g[a, 1], g[a, 2] = p0 / m, p1 / m, p2 / m
    return dist, g


@_kernel()
def assemble(theta, cov, competing, centre_x, ux, ok, amplitude, snr, n_used, s, c3, is3d, dist3, var_r3, amp2,
             snr2, n_used3):
    """The result's per-acquisition columns (pipeline._assemble): ``line_coordinates`` of the linear fit, replaced
    where both arrays saw the element (is3d and ok; s (A, 3), or (A, 0) for the linear array alone) by the 3-D
    position s, its range dist3 and SDs (sqrt of c3's diagonal and of var_r3, negatives 0); NaN where not ok.
    Returns the (10, A) columns (lateral, axial, elevation, range, amplitude, snr, sd_lateral, sd_axial,
    sd_elevation, sd_range), n_elements (0 where not ok), use (A,), the second array's amplitude and SNR (NaN
    where not use), and the competing arrival's lateral and range."""
    A = theta.shape[0]
    lateral, rng, sd_lat, sd_rng, c_lat, c_rng = line_coordinates(theta, cov, competing, centre_x, ux)
    out = np.full((10, A), np.nan)
    n_el = np.zeros(A, np.int64)
    use = np.zeros(A, np.bool_)
    a2, s2 = np.full(A, np.nan), np.full(A, np.nan)
    has3 = s.shape[1] == 3
    nan = np.nan
    for a in range(A):
        u3 = has3 and is3d[a] and ok[a]
        use[a] = u3
        col = (lateral[a], nan, nan, rng[a], sd_lat[a], nan, nan, sd_rng[a])
        ne = n_used[a]
        if u3:
            col = (s[a, 0], s[a, 1], s[a, 2], dist3[a], np.sqrt(_pos(c3[a, 0, 0])), np.sqrt(_pos(c3[a, 1, 1])),
                   np.sqrt(_pos(c3[a, 2, 2])), np.sqrt(_pos(var_r3[a])))
            ne = n_used3[a]
            a2[a], s2[a] = amp2[a], snr2[a]
        if ok[a]:
            out[0, a], out[1, a], out[2, a], out[3, a] = col[0], col[1], col[2], col[3]
            out[4, a], out[5, a] = amplitude[a], snr[a]
            out[6, a], out[7, a], out[8, a], out[9, a] = col[4], col[5], col[6], col[7]
            n_el[a] = ne
    return out, n_el, use, a2, s2, c_lat, c_rng
