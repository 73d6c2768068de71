"""Benchmark of every calibration method against truth, OpenCV and the Cramér-Rao bound, in one process.

For bi-plane and linear-array data, segmentation noise 0.25 / 0.5 / 1 mm and virtual phantoms of 5 / 10 / 15 mm
(125-pose grid, 5 virtual points, midplane detection 0.3 mm): X rotation and translation error (mean ± SD over
the trials), TRE at the image centre, time per solve, and each method's RMS error as a ratio to the bound.

    python scripts/bench_calibration.py [--trials 30] [--out bench-out/calibration.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration import handeye
from mapcal.calibration.crlb import cramer_rao_bound
from mapcal.calibration.estimators import bxp_point, calibrate, image_poses
from mapcal.calibration.metrics import target_registration_error
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, random_image_to_tcp, simulate
from mapcal.config import CalibrationConfig, NoiseModel

ARRAYS = ("biplane", "linear")
NOISES_MM = (0.25, 0.5, 1.0)
PHANTOMS_MM = (5.0, 10.0, 15.0)


def _errors(estimate, truth):
    rot = np.degrees(Rotation.from_matrix(estimate[:3, :3] @ truth[:3, :3].T).magnitude())
    return rot, float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])), target_registration_error(estimate, truth)["centre"]


def run_condition(args):
    array, sigma, phantom, trials, seed = args
    noise = NoiseModel(lateral_mm=sigma, axial_mm=sigma, elevation_mm=sigma, range_mm=sigma, midplane_mm=0.3)
    # a benchmark measures errors: the observability gate refuses only an X the data leave undetermined
    cfg = CalibrationConfig(noise=noise, max_sd_rotation_deg=180.0, max_sd_translation_mm=1000.0)
    rows: dict[str, list] = {}
    bound = None
    for trial in range(trials):
        rng = np.random.default_rng([seed, trial])
        x_true = random_image_to_tcp(rng)
        obs, truth = simulate(x_true, grid_rotations(), phantom_offsets_mm(5, phantom), rng, noise=noise, array=array)
        if bound is None:
            b = cramer_rao_bound(obs, noise, x_true, truth.element_in_base_mm)
            bound = (b.rotation_rms_deg, b.translation_rms_mm)

        def record(name, fn, extra_s=0.0):
            """Run one estimator; ``extra_s`` adds shared set-up time (pose recovery) to its solve time."""
            t0 = time.perf_counter()
            try:
                est = fn()
                if not np.all(np.isfinite(est)):
                    raise ValueError("non-finite result")
                errors = _errors(est, x_true)
            except Exception as exc:  # a solver that fails on a trial is reported, not hidden
                rows.setdefault(name, []).append((np.nan, np.nan, np.nan, time.perf_counter() - t0))
                rows.setdefault(name + ":failures", []).append(repr(exc)[:80])
                return
            rows.setdefault(name, []).append((*errors, time.perf_counter() - t0 + extra_s))

        record("joint ML (mapcal default)", lambda: calibrate(obs, cfg, "ml").image_to_tcp)
        record("base-aligned", lambda: calibrate(obs, cfg, "base-aligned").image_to_tcp)
        record("BXp point 1 (paper baseline)", lambda: bxp_point(obs, cfg, 0).image_to_tcp)
        t0 = time.perf_counter()
        groups, a_paper = image_poses(obs, cfg, "chain")
        t_paper_poses = time.perf_counter() - t0
        record("paper pipeline (Arun/invariants chain + Tsai)",
               lambda: handeye.solve_handeye_poses(groups.tcp_to_base, a_paper, "tsai"), t_paper_poses)
        t0 = time.perf_counter()
        groups, a = image_poses(obs, cfg, "star")
        t_poses = time.perf_counter() - t0
        for method in handeye.METHODS:
            record(f"AX=XB {method} (mapcal)", lambda m=method: handeye.solve_handeye_poses(groups.tcp_to_base, a, m), t_poses)
            record(f"AX=XB {method} (OpenCV)", lambda m=method: handeye.opencv_handeye(groups.tcp_to_base, a, m), t_poses)
    summary = {}
    for name, vals in rows.items():
        if name.endswith(":failures"):
            continue
        v = np.array(vals, dtype=float)
        ok = np.isfinite(v[:, 0])
        rot_rms = float(np.sqrt(np.mean(v[ok, 0] ** 2))) if ok.any() else float("nan")
        t_rms = float(np.sqrt(np.mean(v[ok, 1] ** 2))) if ok.any() else float("nan")
        summary[name] = {
            "rot_deg_mean": float(np.nanmean(v[:, 0])), "rot_deg_sd": float(np.nanstd(v[:, 0])),
            "trans_mm_mean": float(np.nanmean(v[:, 1])), "trans_mm_sd": float(np.nanstd(v[:, 1])),
            "tre_centre_mm_mean": float(np.nanmean(v[:, 2])), "time_ms": float(np.median(v[:, 3]) * 1e3),
            "rot_rms_deg": rot_rms, "trans_rms_mm": t_rms,
            "ratio_rot_to_bound": rot_rms / bound[0], "ratio_trans_to_bound": t_rms / bound[1],
            "failures": int((~ok).sum()),
        }
    return {"array": array, "noise_mm": sigma, "phantom_mm": phantom, "trials": trials,
            "bound_rot_deg": bound[0], "bound_trans_mm": bound[1], "methods": summary}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", default="bench-out/calibration.json")
    args = parser.parse_args()
    jobs = [(a, s, p, args.trials, args.seed) for a in ARRAYS for s in NOISES_MM for p in PHANTOMS_MM]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_condition, jobs))
    wall = time.perf_counter() - t0
    lines = []
    for res in results:
        lines.append(f"\n### {res['array']}, noise {res['noise_mm']} mm, phantom {res['phantom_mm']} mm "
                     f"({res['trials']} trials) — Cramér–Rao bound {res['bound_rot_deg']:.3f}° / {res['bound_trans_mm']:.3f} mm\n")
        lines.append("| method | rotation (°) mean ± SD | translation (mm) mean ± SD | TRE centre (mm) | RMS ÷ bound (rot / trans) | time (ms) |")
        lines.append("|---|---|---|---|---|---|")
        for name, m in res["methods"].items():
            fail = f" ({m['failures']} failed)" if m["failures"] else ""
            lines.append(f"| {name}{fail} | {m['rot_deg_mean']:.3f} ± {m['rot_deg_sd']:.3f} | {m['trans_mm_mean']:.3f} ± "
                         f"{m['trans_mm_sd']:.3f} | {m['tre_centre_mm_mean']:.3f} | {m['ratio_rot_to_bound']:.2f} / "
                         f"{m['ratio_trans_to_bound']:.2f} | {m['time_ms']:.1f} |")
    # headline goals
    goals = []
    for res in results:
        ml = res["methods"]["joint ML (mapcal default)"]
        paper = res["methods"]["paper pipeline (Arun/invariants chain + Tsai)"]
        goals.append({"array": res["array"], "noise_mm": res["noise_mm"], "phantom_mm": res["phantom_mm"],
                      "ml_ratio_rot": ml["ratio_rot_to_bound"], "ml_ratio_trans": ml["ratio_trans_to_bound"],
                      "paper_over_ml_rot": paper["rot_deg_mean"] / ml["rot_deg_mean"]})
    lines.append("\n### Goals: joint ML RMS ÷ bound, and the paper pipeline's mean rotation error ÷ the joint ML's\n")
    lines.append("| array | noise (mm) | phantom (mm) | ML ÷ bound (rot / trans) | paper ÷ ML (rotation) |")
    lines.append("|---|---|---|---|---|")
    for g in goals:
        lines.append(f"| {g['array']} | {g['noise_mm']} | {g['phantom_mm']} | {g['ml_ratio_rot']:.2f} / {g['ml_ratio_trans']:.2f} | {g['paper_over_ml_rot']:.1f}× |")
    text = "\n".join(lines)
    print(text)
    print(f"\nwall time {wall:.0f} s on {args.workers} worker(s)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"results": results, "goals": goals, "wall_s": wall}, indent=2))
    out.with_suffix(".md").write_text(text + "\n")


if __name__ == "__main__":
    main()
