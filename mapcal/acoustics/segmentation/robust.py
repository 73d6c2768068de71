"""The aperture's main cluster and the Gauss-Newton IRLS fit (Huber, then rejection) of d_i = |e_i - s| that every
stage uses (both compiled: kernels)."""

from __future__ import annotations

import functools

import numpy as np

from mapcal.config import SegmentationConfig

from . import kernels


def _main_cluster(w: np.ndarray, gap: int) -> np.ndarray:
    """Mask (A, n) of the run of used elements (w > 0, in element order) around the strongest one, bridging gaps
    of at most ``gap`` unused elements (compiled: ``kernels.main_cluster``). The receiving aperture is one run; an
    isolated far element is a noise pick whose lever arm on the lateral position the robust loss cannot see."""
    return kernels.main_cluster(np.asarray(w, float), int(gap))


@functools.lru_cache(maxsize=8)
def _columns(n: int) -> np.ndarray:
    """Element indices 0 .. n−1 (int64, writable: the compiled fit has one signature; never written to)."""
    return np.arange(n, dtype=np.int64)


def _irls(model, theta, d_meas, w_model, cfg: SegmentationConfig, fixed_scale: bool = False, g_index=None,
          iterations: int | None = None, idx=None):
    """Batched robust Gauss-Newton (Huber, then rejection beyond ``reject_sigmas`` in the last two iterations;
    the compiled ``kernels.irls``).

    θ (A, p); d_meas (A, n) mm; w_model (A, n) = 1/σ_d² (0: unused); ``idx`` (n,) the model's element indices
    of the n columns (default all). ``g_index``: a parameter kept >= 0. Only used columns are computed.
    Returns θ, cov (A, p, p) (scaled by max(1, χ²/dof)), w (A, n) final weights, ok (A,)."""
    iterations = cfg.iterations if iterations is None else iterations
    idx = _columns(d_meas.shape[1]) if idx is None else np.array(idx, np.int64)  # writable: one compiled signature
    return kernels.irls(np.ascontiguousarray(theta, float), np.asarray(d_meas, float), np.asarray(w_model, float),
                        model.E, idx, int(iterations), float(cfg.huber_k), float(cfg.reject_sigmas), bool(fixed_scale),
                        -1 if g_index is None else int(g_index))
