"""Segmentation one acquisition at a time, A/B between two trees (docs/bench/acoustics.md, 2026-12-22).

    python3 scripts/time_one_at_a_time.py write DIR           # the data: bench_acoustics.throughput's 64 sources,
                                                              # clean / sim.toml / all artefacts at 15, 20, 30 dB
    PYTHONPATH=TREE python3 scripts/time_one_at_a_time.py time DIR/sim_toml_20.npz OUT.npz [--reps 10]
    python3 scripts/time_one_at_a_time.py compare A.npz B.npz  # max |difference| of every output field

``time`` segments each acquisition alone (a ChannelData per acquisition, as bench_acoustics.one_vs_batch), ``reps``
passes over all of them, and prints the mean over acquisitions of each one's minimum CPU time (process time), the
machine load and the minimum of 300 ``scipy.fft.rfft`` of 32 × 2048 float32 (to scale to another machine); it
saves the outputs (batch and one at a time) for ``compare``. The mapcal it times is whatever PYTHONPATH names.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

FIELDS = ("lateral_mm", "range_mm", "axial_mm", "elevation_mm", "ok", "is3d", "quality", "sd_lateral_mm",
          "sd_range_mm", "amplitude", "snr_db", "n_elements", "competing_lateral_mm", "competing_range_mm")


def write(out_dir: Path) -> None:
    import tomllib  # noqa: PLC0415

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_acoustics import ALL_ARTEFACTS, FACING_PROBE, SIM_TOML, config_from_dict, synthesize  # noqa: PLC0415

    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)  # bench_acoustics.throughput's sources (its first 64)
    src = np.c_[rng.uniform(-1, 1, 256), rng.uniform(10, 60, 256), rng.uniform(-1, 1, 256)][:64]
    art = tomllib.loads(SIM_TOML.read_text())["acoustics"]
    for name, acoustics in (("clean", {}), ("sim_toml", art), ("all", {**art, **ALL_ARTEFACTS})):
        for snr in (15, 20, 30):
            cfg = config_from_dict({"acquisition": {"snr_db": float(snr)}, "acoustics": acoustics})
            cd = synthesize(src, cfg, np.random.default_rng(1), source_axis_in_image=FACING_PROBE)
            cd.save(out_dir / f"{name}_{snr}.npz")


def _outputs(results) -> dict:
    out = {k: np.concatenate([np.asarray(getattr(r, k), float) for r in results]) for k in FIELDS}
    out["linear_distance_mm"] = np.concatenate([r.linear.distance_mm for r in results])
    out["convex_distance_mm"] = np.concatenate([r.convex.distance_mm for r in results])
    return out


def time_tree(data: Path, out: Path, reps: int) -> None:
    import scipy.fft as sfft  # noqa: PLC0415

    from mapcal.acoustics.channel_data import ChannelData  # noqa: PLC0415
    from mapcal.acoustics.segmentation import segment  # noqa: PLC0415

    cd = ChannelData.load(data)
    singles = [ChannelData(**{**cd.__dict__, "rf": cd.rf[i : i + 1], "rf2": cd.rf2[i : i + 1]})
               for i in range(cd.n_acq)]
    for x in singles:  # compile or load every kernel specialisation first (the retry's too)
        segment(x)
    best = np.full(len(singles), np.inf)
    for _ in range(reps):
        for i, x in enumerate(singles):
            t = time.process_time()
            segment(x)
            best[i] = min(best[i], time.process_time() - t)
    x32 = np.random.default_rng(0).standard_normal((32, 2048)).astype(np.float32)
    ref = np.inf
    for _ in range(300):
        t = time.perf_counter()
        sfft.rfft(x32, axis=-1)
        ref = min(ref, time.perf_counter() - t)
    res = {f"single_{k}": v for k, v in _outputs([segment(x) for x in singles]).items()}
    res.update({f"batch_{k}": v for k, v in _outputs([segment(cd)]).items()})
    np.savez(out, best_s=best, **res)
    import mapcal  # noqa: PLC0415

    print(f"{Path(mapcal.__file__).parents[1]} {data.name}: one at a time {1e3 * best.mean():.3f} ms (mean of the "
          f"per-acquisition minima, {reps} reps, {best.size} acquisitions; median {1e3 * np.median(best):.3f}); "
          f"rfft 32x2048 float32 {1e6 * ref:.0f} us; load {os.getloadavg()[0]:.2f}")


def compare(a: Path, b: Path) -> None:
    A, B = np.load(a), np.load(b)
    worst = 0.0
    for k in A.files:
        if k == "best_s":
            continue
        x, y = A[k], B[k]
        if not np.array_equal(np.isnan(x), np.isnan(y)):
            print(f"{k}: NaN pattern differs")
            worst = np.inf
            continue
        d = float(np.nanmax(np.abs(x - y))) if np.isfinite(x).any() else 0.0
        worst = max(worst, d)
        if d:
            print(f"{k}: max |difference| {d:.3g}")
    print(f"max |difference| over {len(A.files) - 1} fields: {worst:.3g}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("write").add_argument("dir", type=Path)
    t = sub.add_parser("time")
    t.add_argument("data", type=Path)
    t.add_argument("out", type=Path)
    t.add_argument("--reps", type=int, default=10)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    a = p.parse_args()
    if a.cmd == "write":
        write(a.dir)
    elif a.cmd == "time":
        time_tree(a.data, a.out, a.reps)
    else:
        compare(a.a, a.b)


if __name__ == "__main__":
    main()
