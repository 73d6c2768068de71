"""Compile the segmenter's numba kernels once into their on-disk cache (``__pycache__`` next to
mapcal/acoustics/segmentation/kernels.py, or ``NUMBA_CACHE_DIR``).

A fresh checkout has no cache, so every process that segments first compiles the kernels (~1–2 min of CPU each);
the test suite starts many such processes at once (two pytest workers and the rehearsals they spawn). Run before
the suite (scripts/test.sh), it compiles them once and every later process loads them in a few seconds. It
segments simulated acquisitions of the default rig (configs/sim.toml: bi-plane, every artefact on) and of a
linear-only probe, in view and out of view, one at a time and in a batch, so every kernel a run calls is compiled.

    python3 scripts/warm_kernels.py
"""

from __future__ import annotations

import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from envs.acoustics import synthesize  # noqa: E402
from mapcal.acoustics.segmentation import segment  # noqa: E402
from mapcal.config import config_from_dict  # noqa: E402

#: image-frame sources (mm): in view at several depths, one near enough to clip, and one out of view
SOURCES = np.array([[0.0, 30.0, 0.0], [-10.0, 50.0, -0.5], [14.0, 12.0, 1.0], [0.0, 8.0, 0.0], [60.0, 30.0, 0.0]])
FACING_PROBE = np.array([0.0, -1.0, 0.0])


def main() -> None:
    t0 = time.perf_counter()
    sim = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
    for probe in ({}, {"biplane": False}):
        cfg = config_from_dict({**sim, "probe": {**sim.get("probe", {}), **probe}})
        rng = np.random.default_rng(0)
        segment(synthesize(SOURCES, cfg, rng, source_axis_in_image=FACING_PROBE), cfg.segmentation)
        for source in SOURCES:
            segment(synthesize(source[None], cfg, rng, source_axis_in_image=FACING_PROBE), cfg.segmentation)
    print(f"segmentation kernels compiled or loaded from the cache in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
