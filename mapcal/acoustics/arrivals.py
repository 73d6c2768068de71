"""Candidate arrivals of the active element, and the choice among them (docs/segmentation.md, "Which arrival").

A real recording holds more than the direct wave: reverberation between the probe face and the element, echoes
off the post, the tank floor and walls (each with a point source's moveout, later than the direct one), the
pulser's feed-through at the trigger (no moveout) and, at some poses, a later arrival stronger than the direct
one. The segmenter therefore takes the EARLIEST arrival that a point source's moveout fits across enough
elements, not the strongest. Used by mapcal.segmentation's coarse stage (mapcal.acoustics.segmentation; hooks marked ``# arrivals:``).

Shapes: A acquisitions, nc coarse elements, m decimated lags. Powers are |z|² of the decimated matched filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# quality flags (bits of SegmentationResult.quality)
COMPETING = 1  # a second arrival fits a point source too (its position: competing_*_mm)
CLIPPED = 2  # samples at int16 full scale in the acquisition
NO_MOVEOUT = 4  # an arrival at the same time on most channels (feed-through) was removed
PULSE_MISMATCH = 8  # the data do not match the configured pulse (onset reference unreliable)
FLAG_NAMES = {COMPETING: "competing", CLIPPED: "clipped", NO_MOVEOUT: "feedthrough", PULSE_MISMATCH: "pulse_mismatch"}

RECORDER: list | None = None  # set to [] to collect each coarse decision (``mapcal segment --explain``)

_LOOK_BACK_MM = (1.5, 16.0)  # look-back: earlier ranges searched before the taken arrival (~1-11 µs in water)
_LOOK_BACK_LATERAL_MM = 2.5  # look-back: lateral offsets searched (±, 0.5 mm steps)
_LOOK_BACK_POWER = 3.5  # look-back: mean over the aperture of the best of 3 lags' power / noise (noise alone: 1.8)
_LOOK_BACK_CLIP = 6.0  # ... each element's ratio clipped at this
_NO_MOVEOUT_FRACTION = 0.7  # share of live coarse channels above threshold at one lag: no moveout (the lags,
# widened by two template lengths, are removed: mapcal.acoustics.segmentation.kernels.coarse_peaks)
_MIN_SUPPORT = 3  # coarse elements an earlier arrival needs to be taken (else: retried on every element; the
# earliest RANSAC hypothesis too: mapcal.acoustics.segmentation.kernels.ransac_line)
_SUPPORT_FRACTION = 0.3  # ... and this share of the competing arrival's support (a 2x stronger echo reaches
# further across the aperture than the direct wave)


def flag_text(q: int) -> str:
    """'competing+clipped' etc.; '' for 0."""
    return "+".join(name for bit, name in FLAG_NAMES.items() if int(q) & bit)


@dataclass
class Choice:
    """The coarse hypothesis taken per acquisition and the one it beat: θ = (l, r²) (A, 2), ok (A,),
    ``competing`` (A,) whether a different arrival also fits, its θ ``theta_other`` (A, 2); supports (A,)."""

    theta: np.ndarray
    ok: np.ndarray
    competing: np.ndarray
    theta_other: np.ndarray
    support: np.ndarray
    support_other: np.ndarray
    earliest_taken: np.ndarray
    ambiguous: np.ndarray  # an earlier arrival fits but with too little support in the subset: retry on all elements
    inliers: np.ndarray | None = None  # (A, nc) the taken hypothesis's supporting coarse elements
    looked_back: np.ndarray | None = None  # (A,) the look-back moved the pick to an earlier, weaker arrival
    lone: np.ndarray | None = None  # (A,) coarse index of a lone earlier detection, the only cause of ambiguous; −1
    unconfirmed: np.ndarray | None = None  # (A,) that lone detection not seen beside it: noise, not re-decided


def choose(line, d_s, strength_s, d_e, strength_e, idx, u_s, u_e, tol_mm: float, cfg) -> Choice:
    """The coarse hypotheses fitted by RANSAC (draws u_s, u_e) to each channel's strongest peak (s: paths d_s,
    strengths (A, nc), 0 where not detected) and to its earliest (e) on the coarse elements idx, and the choice
    between them: the earlier one (smaller mean predicted path on the elements either supports) when it has at
    least 3 and 30 % of the other's supporting elements; the other is reported as competing when both fit and
    they differ. When both fit the same arrival, the set with more support gives the better start. Ambiguous
    (retried on every element): an earlier arrival rejected for support, too few subset elements to judge, or an
    earlier detection inside the taken arrival's aperture that it does not explain. (Compiled:
    mapcal.acoustics.segmentation.kernels.coarse_line, ransac_line, choose_arrival.)"""
    from mapcal.acoustics.segmentation import kernels  # noqa: PLC0415 (the segmentation package imports this module)

    par = np.array([2, cfg.min_range_mm, tol_mm, _MIN_SUPPORT, _SUPPORT_FRACTION, cfg.huber_k, cfg.reject_sigmas],
                   float)
    theta_e, ok_e, inl_e, theta_s, ok_s, inl_s, take_e, competing, support, support_other, ambiguous, lone = \
        kernels.coarse_line(line.a[idx], d_s, strength_s, d_e, strength_e, u_s, u_e, line.E, idx, par)
    t = take_e[:, None]
    return Choice(np.where(t, theta_e, theta_s), ok_e | ok_s, competing, np.where(t, theta_s, theta_e), support,
                  support_other, take_e, ambiguous, np.where(t, inl_e, inl_s), lone=lone,
                  unconfirmed=np.zeros(lone.shape, bool))


def confirm_lone(choice: Choice, line, ch, rf, t0, noise, detect_db: float) -> None:
    """An acquisition that is ambiguous only through ONE earlier detection inside the taken arrival's aperture
    (``choice.lone``) is re-decided on every element only if the elements beside it (two each side) see it too:
    decimated matched-filter power at the detection level within two pitches' moveout (plus 3 lags) of its lag.
    A direct wave spans neighbouring elements; detection noise does not (at 10 dB, noise crosses the level once in
    ~20 000 lags: a one-element false alarm before the arrival in ~10-20 % of acquisitions, each a full re-decision
    before). Clears ``ambiguous`` and sets ``unconfirmed`` in place where not confirmed (compiled:
    mapcal.acoustics.segmentation.kernels.confirm_lone). rf (A, n, S) the array's data, t0 (A,) s, noise (A,) the
    coarse noise (fine |z|² units)."""
    from mapcal.acoustics.segmentation import kernels  # noqa: PLC0415

    q = np.flatnonzero(choice.ok & (choice.lone >= 0))
    if not q.size:
        return
    el = ch.coarse_idx[choice.lone[q]]
    rows = el[:, None] + np.array([-2, -1, 1, 2])
    rows = np.where((rows >= 0) & (rows < line.n), rows, -1).astype(np.int64)
    lag = ch.decimated_lag(ch.earliest[0][q, choice.lone[q]], t0[q])
    pitch = float(np.min(np.abs(np.diff(line.a)))) if line.n > 1 else 0.0
    half = np.ceil(2 * pitch / (ch.dec * ch.c / ch.fs)) + 3
    thr = 10 ** (detect_db / 10) * noise[q] / (2.0 / ch.dec) ** 2  # coarse_detect's threshold, decimated |z|²
    seen = kernels.confirm_lone(rf[q], rows, np.ascontiguousarray(lag, float), ch.band[0], ch.H_band,
                                np.ascontiguousarray(thr, float), float(half))
    choice.ambiguous[q[~seen]] = False
    choice.unconfirmed[q[~seen]] = True


def look_back(choice: Choice, line, ch, min_range_mm: float, enabled: bool = True) -> None:
    """Delay-and-sum before the taken arrival: a direct wave too weak for the per-channel detection (element
    tilted away, path shadowed) while its echo is detected. For ranges 1.5-16 mm shorter and lateral positions within
    ±2.5 mm, the mean over the taken arrival's supporting elements of the decimated power at the predicted
    lags (best of 3 neighbours, over the noise level, clipped at 6), on curves that stay >= 1 mm before the
    taken one; the earliest range where it reaches 3.5 (noise alone: 1.8 ± 0.6 for 5 elements) replaces the pick (in place), the original becomes the competing arrival."""
    pw, noise, t0 = ch.power
    A, nc, m = pw.shape
    if not enabled:
        choice.looked_back = np.zeros(A, bool)
        _record(choice, ch)
        return
    W = choice.inliers
    n = W.sum(axis=1)
    l, r = choice.theta[:, 0], np.sqrt(np.maximum(choice.theta[:, 1], 0.0))
    step = 0.5 * ch.dec * ch.c / ch.fs
    dr = np.arange(_LOOK_BACK_MM[0], _LOOK_BACK_MM[1] + step, step)
    dl = np.arange(-_LOOK_BACK_LATERAL_MM, _LOOK_BACK_LATERAL_MM + 1e-9, 0.5)
    r2 = r[:, None] - dr  # (A, K) candidate ranges
    l2 = l[:, None] + dl  # (A, L) candidate lateral positions (an image source sits off the direct one's line)
    a = line.a[ch.coarse_idx]
    d = np.sqrt((a - l2[:, :, None, None]) ** 2 + np.maximum(r2, 0.0)[:, None, :, None] ** 2)  # (A, L, K, nc)
    k = np.rint(ch.decimated_lag(d, t0)).astype(np.int64)
    base = ((np.arange(A)[:, None] * nc + np.arange(nc)) * m)[:, None, None, :]
    flat = pw.reshape(-1)
    best = np.zeros(d.shape, np.float32)
    for o in (-1, 0, 1):
        np.maximum(best, flat[base + np.clip(k + o, 0, m - 1)], out=best)
    # per-element power over noise, clipped (one strong element must not carry the mean), and only where the
    # candidate curve stays >= 1 mm before the taken arrival on every supporting element (no crossing)
    ratio = np.minimum(best / noise[:, None, None, None], _LOOK_BACK_CLIP)
    stat = np.einsum("alkn,an->alk", ratio, W.astype(np.float32)) / np.maximum(n, 1)[:, None, None]
    d_taken = np.sqrt((a - l[:, None]) ** 2 + r[:, None] ** 2)[:, None, None, :]
    apart = np.all((d_taken - d >= _LOOK_BACK_MM[0] - 0.5) | ~W[:, None, None, :], axis=-1)
    hit = (stat >= _LOOK_BACK_POWER) & apart & (r2 >= min_range_mm)[:, None, :] & ((n >= _MIN_SUPPORT) & choice.ok)[:, None, None]
    hit_k = hit.any(axis=1)  # (A, K)
    found = hit_k.any(axis=1)
    j = dr.size - 1 - np.argmax(hit_k[:, ::-1], axis=1)  # the earliest (largest dr) hit
    rows = np.arange(A)
    i = np.argmax(np.where(hit[rows, :, j], stat[rows, :, j], -1.0), axis=1)
    theta_new = np.stack([l2[rows, i], np.maximum(r - dr[j], 0.0) ** 2], axis=1)
    choice.theta_other = np.where(found[:, None], choice.theta, choice.theta_other)
    choice.competing = choice.competing | found
    choice.theta = np.where(found[:, None], theta_new, choice.theta)
    choice.looked_back = found
    _record(choice, ch)


def _record(choice: Choice, ch) -> None:
    if RECORDER is not None:
        RECORDER.append(dict(coarse_idx=ch.coarse_idx, theta=choice.theta.copy(), theta_other=choice.theta_other.copy(),
                             competing=choice.competing.copy(), earliest_taken=choice.earliest_taken.copy(),
                             looked_back=choice.looked_back.copy(), ambiguous=choice.ambiguous.copy(),
                             unconfirmed=choice.unconfirmed.copy(), support=choice.support.copy(),
                             support_other=choice.support_other.copy(), d_earliest=ch.earliest[0].copy(),
                             pool_earliest=ch.earliest[1] > 0, no_moveout=ch.earliest[2].copy(),
                             d_strongest=ch.strongest[0].copy(), pool_strongest=ch.strongest[1] > 0))


def quality(choice: Choice, no_moveout: np.ndarray, rf: np.ndarray) -> np.ndarray:
    """(A,) int quality flags of one array's coarse stage (bits COMPETING, CLIPPED, NO_MOVEOUT)."""
    from mapcal.acoustics.segmentation import kernels  # noqa: PLC0415

    q = np.where(choice.competing, COMPETING, 0) | np.where(no_moveout, NO_MOVEOUT, 0)
    if rf.dtype == np.int16:
        q = q | np.where(kernels.clipped(rf), CLIPPED, 0)
    return q.astype(np.int64)
