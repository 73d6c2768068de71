"""The range offset read from the wavefront's curvature (docs/estimators.md "Nuisance parameters").

Every range the segmentation reports is c·(t − t_fire), so an unknown system delay d makes every range c·d long,
which no set of image positions can tell from X's translation along the image axial axis. The arrival's
*moveout* across the aperture does not need the time origin: the per-element path lengths of one acquisition,
``distance_mm`` (n, m) (``SegmentationResult.linear`` / ``.convex``), fit |p − e_i| + o with the element
positions e_i known, and the fitted o is the offset of that array's time origin (plus twice a common range scale
times the depth, ``scale_mm``). One acquisition determines o poorly (0.3–0.5 mm at 20 dB: the hyperbola's curvature
against its apex), hundreds of them to a few hundredths of a mm were the channels matched; the calibration pools
them (mapcal.calibration.wavefront).

What limits it is a per-element path error of the same pattern in every acquisition, i.e. the channels' delay
mismatch (a real array's 1–2 ns): ``sensitivity`` (n, m) holds d o / d(element i's path) per acquisition, from
which the calibration adds that error's covariance (``calibration.noise.channel_delay_sd_mm``).

A delay is not only a range offset: the segmentation's hyperbola fit, given the wrong time origin, also moves the
lateral position wherever the receiving aperture is not symmetric about the element (0.1 mm RMS for 0.74 mm at 20
dB). ``offset_gain`` says, per acquisition, what one offset of every path does to the segmented position; the
joint ML's model applies it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: fewer elements than this in an acquisition's fit: no wavefront offset (three unknowns and a curvature to see)
MIN_ELEMENTS = 8


@dataclass(frozen=True)
class Wavefront:
    """Per acquisition (n,) and array, index 0 the first (linear) array, 1 the second: ``offset_mm`` (n, 2) the
    fitted offset o (mm, NaN where not fitted), ``sd_mm`` (n, 2) its 1-σ (the fit's covariance scaled by
    χ²/dof), ``scale_mm`` (n, 2) d o / d s for a common scale (1 + s) of every path (mm), ``sensitivity``
    the first array's (n, m) and the second's (n, m2) or None: d o / d(element i's path), 0 where unused;
    ``offset_gain`` (n, 3) what one offset of every path does to the segmented position: d(lateral, range, 0)/d o
    of the first array's fit, or for a bi-plane row d(lateral, axial, elevation)/d o of the joint fit (NaN where
    not fitted)."""

    offset_mm: np.ndarray
    sd_mm: np.ndarray
    scale_mm: np.ndarray
    sensitivity: tuple[np.ndarray, np.ndarray | None]
    offset_gain: np.ndarray


def _plane(elements_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An orthonormal basis (u, v, n) of the elements' best-fit plane (n its normal); for elements on a line, u
    along it (v, n any perpendicular pair)."""
    centred = elements_mm - elements_mm.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=True)
    return vt[0], vt[1], vt[2]


def fit_offsets(distance_mm: np.ndarray, u_el: np.ndarray, v_el: np.ndarray, a_el: np.ndarray, u0: np.ndarray,
                v0: np.ndarray, weight: np.ndarray | None = None, gain_weight: np.ndarray | None = None,
                iterations: int = 5):
    """Weighted Gauss-Newton fit of d_i = sqrt(a_i + (u − u_i)² + (v − v_i)²) + o per acquisition.

    distance_mm (n, m) (NaN: unused), element coordinates u_el, v_el (m,) and a_el (n, m) the squared distance
    out of the (u, v) plane, start (u0, v0) (n,), ``weight`` (n, m) relative inverse variances (None: equal; the
    segmentation's own: amplitude²). Returns o (n,), its SD (n,) (scaled by the weighted χ²/dof), the sensitivity
    (n, m) d o / d d_i, d o / d s for d_i → (1 + s) d_i (n,), and ``gain`` (n, 2): what a path offset of every
    element does to the fit with o held at 0 and weights ``gain_weight`` (None: ``weight``), d(u, v)/d o (the
    segmentation's own fit: a time-origin error moves the lateral position where the receiving aperture is not
    symmetric about it); NaN where fewer than MIN_ELEMENTS."""
    used = np.isfinite(distance_mm)
    d = np.where(used, distance_mm, 0.0)
    def relative(w):
        w = used.astype(float) if w is None else np.where(used, np.nan_to_num(w), 0.0)
        return w / np.maximum(w.max(axis=1, keepdims=True), 1e-300)

    wt = relative(weight)
    wg = wt if gain_weight is None else relative(gain_weight)
    u, v, o = u0.astype(float).copy(), v0.astype(float).copy(), np.zeros(len(u0))
    good = (used.sum(axis=1) >= MIN_ELEMENTS) & np.isfinite(u) & np.isfinite(v)
    u, v = np.where(good, u, 0.0), np.where(good, v, 1.0)
    eye = np.eye(3)
    for _ in range(iterations):
        du, dv = u[:, None] - u_el, v[:, None] - v_el
        r = np.sqrt(a_el + du**2 + dv**2)
        jac = np.stack([du / r, dv / r, np.ones_like(r)], axis=2) * used[..., None]
        h = np.einsum("nmi,nm,nmj->nij", jac, wt, jac) + np.where(good, 0.0, 1.0)[:, None, None] * eye
        g = np.einsum("nmi,nm->ni", jac, wt * np.where(used, d - r - o[:, None], 0.0))
        step = np.linalg.solve(h, g[..., None])[..., 0]
        u, v, o = u + step[:, 0], v + step[:, 1], o + step[:, 2]
    r = np.sqrt(a_el + (u[:, None] - u_el) ** 2 + (v[:, None] - v_el) ** 2)
    res = np.where(used, d - r - o[:, None], 0.0)
    jac = np.stack([(u[:, None] - u_el) / r, (v[:, None] - v_el) / r, np.ones_like(r)], axis=2) * used[..., None]
    pad = np.where(good, 0.0, 1.0)[:, None, None]
    h_inv = np.linalg.inv(np.einsum("nmi,nm,nmj->nij", jac, wt, jac) + pad * eye)
    sensitivity = np.einsum("nj,nmj->nm", h_inv[:, 2], jac) * wt  # row o of (JᵀWJ)⁻¹JᵀW
    dof = np.maximum(used.sum(axis=1) - 3, 1)
    chi2 = (wt * res**2).sum(axis=1) / dof
    sd = np.sqrt(h_inv[:, 2, 2] * chi2)  # relative weights: the weighted residual scatter sets their scale
    sd = np.where(chi2 > 0, sd, np.nan)
    scale = (sensitivity * d).sum(axis=1)
    two = jac[..., :2]  # the fit without o: d(u, v)/d(common path offset) = (JᵀWJ)⁻¹JᵀW 1
    gain = np.linalg.solve(np.einsum("nmi,nm,nmj->nij", two, wg, two) + pad[:, :, :2] * np.eye(2),
                           np.einsum("nmi,nm->ni", two, wg)[..., None])[..., 0]
    nan = ~good
    return (np.where(nan, np.nan, o), np.where(nan, np.nan, sd), np.where(nan[:, None], 0.0, sensitivity),
            np.where(nan, np.nan, scale), np.where(nan[:, None], np.nan, gain))


def wavefront_offsets(seg, elements_mm: np.ndarray, elements2_mm: np.ndarray | None = None) -> Wavefront:
    """The wavefront offsets of a SegmentationResult ``seg`` (n acquisitions) whose first array has elements
    ``elements_mm`` (m, 3) on a line and, for a bi-plane result, second array ``elements2_mm`` (m2, 3) (image
    frame, mm). The first array's fit is in (along the line, distance from it), started at the segmented lateral
    and range; the second's in its elements' plane, started at the segmented 3-D position, whose offset from that
    plane stays fixed. The offsets weight the elements equally: the curvature is in the aperture's edges, and an
    amplitude² weighting, the optimum for independent noise, makes the pool more sensitive to the channels' delay
    mismatch (2 ns over 400 acquisitions: 0.21 mm of SD against 0.16 mm). The gains use the segmentation's own
    weights, amplitude² (its fit is what they describe)."""
    elements_mm = np.asarray(elements_mm, float)
    n = seg.n_acq
    offset, sd, scale = (np.full((n, 2), np.nan) for _ in range(3))
    line_u = _plane(elements_mm)[0]
    line_u = line_u if line_u[0] >= 0 else -line_u  # the image lateral axis
    centre = elements_mm.mean(axis=0)
    along = (elements_mm - centre) @ line_u
    o, s, sens1, k, gain = fit_offsets(seg.linear.distance_mm, along, np.zeros_like(along),
                                       np.zeros((n, len(along))), (seg.lateral_mm - centre[0]) / line_u[0],
                                       seg.range_mm, None, seg.linear.element_amplitude ** 2)
    offset[:, 0], sd[:, 0], scale[:, 0] = o, s, k
    gain[:, 0] *= line_u[0]  # along the line -> image lateral
    sens2 = None
    if elements2_mm is not None and seg.convex is not None:
        e2 = np.asarray(elements2_mm, float)
        pu, pv, pn = _plane(e2)
        p = seg.position_mm()
        known = seg.is3d & np.isfinite(p).all(axis=1)
        p = np.where(known[:, None], p, 0.0)
        a = (((p[:, None, :] - e2[None]) @ pn) ** 2) * known[:, None]
        dist2 = np.where(known[:, None], seg.convex.distance_mm, np.nan)
        o, s, sens2, k, _ = fit_offsets(dist2, e2 @ pu, e2 @ pv, a, p @ pu, p @ pv)
        offset[:, 1], sd[:, 1], scale[:, 1] = o, s, k
        gain3 = _joint_gain(p, known, seg, elements_mm, e2)
        gain = np.concatenate([gain, np.zeros((n, 1))], axis=1)
        gain[known] = gain3[known]
    else:
        gain = np.concatenate([gain, np.zeros((n, 1))], axis=1)
    return Wavefront(offset, sd, scale, (sens1, sens2), gain)


def _joint_gain(p: np.ndarray, known: np.ndarray, seg, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """(n, 3) d(lateral, axial, elevation)/d(offset) of the bi-plane fit: the 3-D point fitted to both arrays'
    paths |p − e_i|, each weighted by amplitude² / the array's noise² (the segmentation's weights), when every path
    is one offset longer; 0 where not ``known``."""
    elements = np.concatenate([e1, e2])
    dist = np.concatenate([seg.linear.distance_mm, seg.convex.distance_mm], axis=1)
    amp = np.concatenate([seg.linear.element_amplitude / seg.linear.noise_sd[:, None],
                          seg.convex.element_amplitude / seg.convex.noise_sd[:, None]], axis=1)
    used = np.isfinite(dist) & known[:, None]
    wt = np.where(used, np.nan_to_num(amp) ** 2, 0.0)
    diff = p[:, None, :] - elements[None]
    jac = diff / np.maximum(np.linalg.norm(diff, axis=2, keepdims=True), 1e-9)
    h = np.einsum("nmi,nm,nmj->nij", jac, wt, jac) + np.where(known, 0.0, 1.0)[:, None, None] * np.eye(3)
    return np.where(known[:, None], np.linalg.solve(h, np.einsum("nmi,nm->ni", jac, wt)[..., None])[..., 0], 0.0)
