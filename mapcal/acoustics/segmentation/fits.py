"""The fits of a chunk: RANSAC of the picks (line or circle of solutions), the robust per-array fit, and the
linear / bi-plane pipeline of one chunk."""

from __future__ import annotations

import functools

import numpy as np

from mapcal.acoustics import arrivals

from . import kernels
from .channels import _Channels
from .geometry import _Line, _Points


@functools.lru_cache(maxsize=16)
def _draws(seed: int, hypotheses: int, stage: int) -> np.ndarray:
    """(2, K) uniform draws of RANSAC stage ``stage`` (0, 1, 2: the linear array's strongest-peak, earliest-peak
    and fine RANSAC; 3-5: the same in the retry), the same for every acquisition: an acquisition's result does
    not depend on the others in its batch. They are the draws one acquisition alone took from
    ``default_rng(seed)`` before (stage s: draws 2s and 2s+1 of K each)."""
    u = np.random.default_rng(seed).random((2 * (stage + 1), hypotheses))[2 * stage :]
    u.flags.writeable = False
    return u


_MEMO: dict = {}  # _memo's cache


def _memo(name: str, cfg, ch: _Channels, build):
    """``build()``'s array for the SegmentationConfig ``cfg`` and the channel constants of ``ch`` (template,
    speed of sound, sampling rate), built once per run (read-only by convention): the settings packed for the
    compiled calls do not change between acquisitions."""
    key = (name, id(cfg), id(ch.tmpl), ch.c, ch.fs)
    hit = _MEMO.get(key)
    if hit is not None and hit[0] is cfg and hit[1] is ch.tmpl:
        return hit[2]
    if len(_MEMO) > 64:
        _MEMO.clear()
    value = build()
    _MEMO[key] = (cfg, ch.tmpl, value)
    return value


def _ransac_circle(line: _Line, theta_line, elements, d_c, strength, tol_mm, n_cand: int = 8):
    """Second array given the linear array's (l, r): the source is on the circle s(ψ) about the linear axis.
    The sphere |s − e| = d of each of the ``n_cand`` strongest detections (strength (A, n) > 0) cuts the circle
    in ≤ 2 points (candidate ψ); the candidate with the largest consensus, refined by Gauss-Newton in ψ on its
    inliers (``kernels.ransac_circle``), gives the 3-D start (A, 3), ok (A,) and the consensus set (A, n)."""
    A, n = d_c.shape
    kc = min(n_cand, n)
    top = np.argpartition(-strength, kc - 1, axis=1)[:, :kc] if kc < n else np.broadcast_to(np.arange(n), (A, n))
    r = np.sqrt(np.maximum(theta_line[:, 1], 1e-12))
    s, score, W = kernels.ransac_circle(line.frame, np.ascontiguousarray(theta_line[:, 0]), r,
                                        np.ascontiguousarray(elements, dtype=float), np.asarray(d_c, float),
                                        strength > 0, np.ascontiguousarray(top), tol_mm)
    return s, score >= 3, W


@functools.lru_cache(maxsize=8)
def _both_arrays(linear_bytes: bytes, second_bytes: bytes) -> _Points:
    """Both arrays' element centres (n + n2, 3) mm as one ``_Points`` (cached as pipeline._line; read-only)."""
    return _Points(np.concatenate([np.frombuffer(b, dtype=float).reshape(-1, 3) for b in (linear_bytes, second_bytes)]))


class _ArrayFit:
    """The fine stages of one array, shared by the linear array (model = the line, θ = (l, r²)) and the second
    array (model = both arrays' elements, θ = s; the linear array's measurements ride along in ``d_other``)."""

    def __init__(self, ch: _Channels, model, ransac, cfg, rf, t0, noise, d_other=None, w_other=None):
        self.ch, self.model, self.ransac, self.cfg = ch, model, ransac, cfg
        self.rf, self.t0, self.noise = rf, t0, noise
        self.d_other, self.w_other = d_other, w_other
        self.g_index = 1 if isinstance(model, _Line) else None
        self.line_ransac = None  # the line's fine RANSAC: (element coordinates, draws, tolerance mm) (compiled)

    def _par(self) -> tuple[np.ndarray, np.ndarray]:
        """The compiled fine stage's settings: ``kernels.wide_fit``'s and ``kernels.fine_fit``'s par (floats)."""
        ch, cfg, tmpl = self.ch, self.cfg, self.ch.tmpl
        g = -1 if self.g_index is None else self.g_index
        it3 = min(cfg.iterations, 3)
        wide = np.array([cfg.iterations, cfg.huber_k, cfg.reject_sigmas, g, cfg.aperture_gap, ch.c, ch.fs, tmpl.ref,
                         cfg.gate_samples], float)
        fine = np.array([ch.c, ch.fs, tmpl.ref, tmpl.length, it3, cfg.huber_k, cfg.reject_sigmas, g,
                         cfg.narrow_gate_samples, 10 ** (cfg.narrow_snr_db / 20), cfg.aperture_grow, cfg.aperture_gap,
                         tmpl.e2, tmpl.d2_env, tmpl.d2, cfg.subsample == "phase", cfg.phase_passes, cfg.polarity_flip,
                         10 ** (cfg.phase_snr_db / 20), cfg.core_gap, 10 ** (-cfg.core_db / 20),
                         cfg.phase_pin_periods / tmpl.f_bar, cfg.consistency_sigmas**2], float)
        return wide, fine

    def run(self, theta0, ok0):
        ch, cfg, t0, noise = self.ch, self.cfg, self.t0, self.noise
        A, n = self.rf.shape[:2]
        d_o = np.zeros((A, 0)) if self.d_other is None else np.ascontiguousarray(self.d_other, dtype=float)
        w_o = np.zeros((A, 0)) if self.w_other is None else np.ascontiguousarray(self.w_other, dtype=float)
        par_wide, par_fine = _memo("par" + str(self.g_index), cfg, ch, self._par)
        # 1. wide gate around the coarse prediction: envelope maxima, RANSAC on all picks, robust fit on the
        #    consensus set's main cluster (kernels.wide_fit)
        E = np.ascontiguousarray(self.model.E[-n:])  # the n elements of this array (their paths: kernels.predict_paths)
        z, s0, kp, inside = ch.windows(self.rf, t0, theta0, E)
        if self.line_ransac is not None:  # the line: picks, RANSAC and fit in one compiled call
            tmpl = ch.tmpl
            a, u, tol = self.line_ransac
            env, rs = _memo("line" + str(tol), cfg, ch, lambda: (
                np.array([cfg.gate_samples, ch.c, ch.fs, tmpl.ref, tmpl.length, tmpl.e2, tmpl.d2_env,
                          10 ** (cfg.element_snr_db / 20)], float),
                np.array([3, cfg.min_range_mm, tol, arrivals._MIN_SUPPORT, arrivals._SUPPORT_FRACTION, cfg.huber_k,
                          cfg.reject_sigmas], float)))
            theta1, w1, ok1, moved = kernels.wide_stage_line(z, s0, t0, np.ascontiguousarray(theta0, float), E, inside,
                                                             ok0, noise, env, a, u, rs, kp, par_wide)
        else:
            d, amp, usable, w = ch.pick_envelope(z, s0, t0, theta0, E, inside, cfg.gate_samples, noise,
                                                 cfg.element_snr_db, ok0)
            theta_r, ok_r, inl = self.ransac(d, w)
            theta1, w1, ok1, moved = kernels.wide_fit(d, w, inl, np.ascontiguousarray(theta_r, float), ok_r, ok0,
                                                      d_o, w_o, self.model.E, E, t0, s0, kp, par_wide)
        # 2. windows re-centred where the fit moved the arrivals by more than half the gate
        if moved.any():
            z2, s02, _, ins2 = ch.windows(self.rf[moved], t0[moved], theta1[moved], E)
            z[moved], s0[moved], inside[moved] = z2, s02, ins2
        # 3. narrow gate around the fit: envelope picks of weaker elements too, robust refit (twice: the
        #    aperture grows as the fit improves)
        # 4. phase passes: every element read at the fitted arrival (carrier phase), refit. The first pass reads
        #    only the main-lobe core (amplitude within core_db of the strongest, around it: upright pulses); the
        #    later ones the whole aperture, inverted side-lobe pulses allowed (polarity_flip).
        #    core: the strongest elements' main cluster (arrivals: it bridges a dead or weak channel, core_gap,
        #    not a directivity null: the side-lobe elements beyond one slip the first pass's cycles); the phase
        #    lattice is unambiguous only if the envelope fit predicts each core arrival to a fraction of a
        #    period (phase_pin_periods; kernels.phase_setup). A phase fit that disagrees with the (unambiguous)
        #    envelope fit has slipped cycles: the latter is kept (kernels.fine_fit).
        tmpl = ch.tmpl
        theta, cov, wf, d, ok, amp_p, us_p = kernels.fine_fit(z, s0, t0, theta1, w1, ok1, E, inside, noise, d_o, w_o,
                                                              self.model.E, par_fine, tmpl.tab_phase,
                                                              tmpl.tab_delta, tmpl.tab_mag)
        return dict(theta=theta, cov=cov, w=wf, d=d, ok=ok, amp=amp_p, usable=us_p)


def _linear_part(lin: _Channels, line: _Line, rf, t0, stage: int, cfg, prior=None) -> dict:
    """The linear array's stages for a chunk of acquisitions; a dict of per-acquisition arrays. ``stage``: the
    first of its three RANSAC stages (``_draws``); ``prior``: coarse powers already computed (``_Channels.detect``)."""
    tol = cfg.consensus_samples * lin.c / lin.fs
    tol_fine = cfg.fine_consensus_samples * lin.c / lin.fs
    d_c, strength, noise, snr_c = lin.detect(rf, t0, prior)
    # arrivals: hypotheses from each channel's strongest and earliest peak; the earliest consistent one is taken
    d_e, strength_e, no_moveout = lin.earliest
    choice = arrivals.choose(line, d_c, strength, d_e, strength_e, lin.coarse_idx,
                             _draws(cfg.seed, cfg.ransac_hypotheses, stage),
                             _draws(cfg.seed, cfg.ransac_hypotheses, stage + 1), tol, cfg)
    if lin.keep_raw:  # a retry on every element follows: a lone earlier detection must be seen beside it first
        arrivals.confirm_lone(choice, line, lin, rf, t0, noise, cfg.detect_db)
    arrivals.look_back(choice, line, lin, cfg.min_range_mm, cfg.look_back)  # a weak direct wave before the taken one
    theta_c, ok_c = choice.theta, choice.ok
    fit = _ArrayFit(lin, line, None, cfg, rf, t0, noise)
    fit.line_ransac = (line.a, _draws(cfg.seed, cfg.ransac_hypotheses, stage + 2), tol_fine)
    fit = fit.run(theta_c, ok_c)
    theta, cov, wf, d2 = fit["theta"], fit["cov"], fit["w"], fit["d"]
    n_used, amplitude, snr, sig, ok, dist, amp = kernels.array_result(theta, cov, wf, d2, fit["amp"], fit["usable"],
                                                                      noise, snr_c, fit["ok"], ok_c, lin.tmpl.e2,
                                                                      _memo("limits", cfg, lin, lambda: _limits(cfg)))
    return dict(theta=theta, cov=cov, ok=ok, n_used=n_used, amplitude=amplitude, snr_db=snr, noise_sd=sig, dist=dist,
                amp=amp, w=wf, d=d2, quality=arrivals.quality(choice, no_moveout, rf) * ok,
                competing=np.where((choice.competing & ok)[:, None], choice.theta_other, np.nan),
                ambiguous=choice.ambiguous)


def _limits(cfg) -> np.ndarray:
    """``kernels.array_result``'s acceptance limits from the SegmentationConfig."""
    return np.array([cfg.min_elements, cfg.min_snr_db, cfg.max_sd_mm, cfg.min_range_mm, cfg.max_range_mm], float)


def _segment_chunk(lin: _Channels, line: _Line, rf, t0, cfg, cvx: _Channels | None, rf2, elements2,
                   lin_full: _Channels | None = None):
    """All stages for a chunk of acquisitions; returns a dict of per-acquisition arrays. ``lin_full``: retry the
    linear array's acquisitions without an arrival with the coarse search on every element."""
    lin.keep_raw = lin_full is not None
    out = _linear_part(lin, line, rf, t0, 0, cfg)
    again = np.flatnonzero(~out["ok"] | out.pop("ambiguous"))  # arrivals: an under-supported earlier arrival too
    if lin_full is not None and again.size:  # the subset's coarse powers are reused: only the other elements
        p2 = _linear_part(lin_full, line, rf[again], t0[again], 3, cfg, (lin.raw_power[again], lin.coarse_idx))
        p2.pop("ambiguous")
        take = again[p2["ok"]]
        for k in out:
            out[k][take] = p2[k][p2["ok"]]
    theta, ok, wf, d2 = out["theta"], out["ok"], out.pop("w"), out.pop("d")
    if cvx is None:
        return out
    tol = cfg.consensus_samples * lin.c / lin.fs
    tol_fine = cfg.fine_consensus_samples * lin.c / lin.fs
    # second array: circle-constrained coarse start, then the same fine stages in a joint 3-D fit
    d_c2, strength2, noise2, snr_c2 = cvx.detect(rf2, t0)
    d_c2, strength2 = cvx.earliest[0], cvx.earliest[1]  # arrivals: each channel's earliest peak, not its strongest
    s_c, okc2, _ = _ransac_circle(line, theta, elements2[cvx.coarse_idx], d_c2, strength2, tol, 16)
    okc2 &= ok
    pts = _both_arrays(line.elements.tobytes(), np.ascontiguousarray(elements2, float).tobytes())
    fit2 = _ArrayFit(cvx, pts, lambda d, w: _ransac_circle(line, theta, elements2, d, w, tol_fine), cfg,
                     rf2, t0, noise2, d2, wf).run(s_c, okc2)
    s, cov3, wf3, dc2 = fit2["theta"], fit2["cov"], fit2["w"], fit2["d"]
    n2, amp_c, snr2, sig2, is3d, dist2, amp2 = kernels.array_result(s, cov3, wf3, dc2, fit2["amp"], fit2["usable"],
                                                                    noise2, snr_c2, fit2["ok"], okc2, cvx.tmpl.e2,
                                                                    _memo("limits", cfg, cvx, lambda: _limits(cfg)))
    out.update(s=s, cov3=cov3, is3d=is3d, n_used2=n2, amplitude2=amp_c, snr2_db=snr2, noise2_sd=sig2, dist2=dist2,
               amp2=amp2, n_used3=out["n_used"] + n2)
    return out
