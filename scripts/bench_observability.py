"""Predicted SD against actual X error, per estimator, over seeded synthetic draws (the observability gate opened).

    PYTHONPATH=$PWD python3 scripts/bench_observability.py biplane 20 [ml,bxp,...]

125-pose grid (±10°, 5° steps), 5 virtual points (10 mm tetrahedron), σ = 0.5 mm, a random X per draw. For each
estimator: the RMS rotation error (deg) over the draws against the mean predicted SD sqrt(trace) of its
rotation covariance, and the same for translation (mm); "ratio" = error / predicted (1: the prediction is right,
above 1: it is optimistic).
"""

import sys

import numpy as np

from mapcal.calibration.estimators import calibrate
from mapcal.calibration.geometry import transform_error
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, random_image_to_tcp, simulate
from mapcal.config import CalibrationConfig, NoiseModel
from mapcal.errors import InputError

array, n = sys.argv[1], int(sys.argv[2])
methods = sys.argv[3].split(",") if len(sys.argv) > 3 else ["ml", "base-aligned", "paper", "tsai", "park", "andreff", "bxp"]
noise = NoiseModel(lateral_mm=0.5, axial_mm=0.5, elevation_mm=0.5, range_mm=0.5, midplane_mm=0.3)
cfg = CalibrationConfig(noise=noise, max_sd_rotation_deg=180, max_sd_translation_mm=1000)
rows = {m: [] for m in methods}
for seed in range(n):
    rng = np.random.default_rng([seed, 13])
    x = random_image_to_tcp(rng)
    obs, _ = simulate(x, grid_rotations(), phantom_offsets_mm(5, 10.0), rng, noise=noise, array=array)
    for m in methods:
        try:
            r = calibrate(obs, cfg, m)
        except InputError:
            rows[m].append((np.nan,) * 4)
            continue
        rot, t = transform_error(r.image_to_tcp, x)
        c = r.covariance
        rows[m].append((rot, t, np.degrees(np.sqrt(np.trace(c[:3, :3]))), np.sqrt(np.trace(c[3:, 3:]))))
print(f"{array}, 125-pose grid, 5 points (10 mm tetrahedron), sigma 0.5 mm, {n} draws")
print("| method | RMS rotation error (°) | predicted SD (°) | ratio | RMS translation error (mm) | predicted SD (mm) | ratio | failed |")
print("|---|---|---|---|---|---|---|---|")
for m in methods:
    a = np.array(rows[m])
    ok = np.isfinite(a[:, 0])
    if not ok.any():
        print(f"| {m} | | | | | | | {n} |")
        continue
    a = a[ok]
    er, et = np.sqrt(np.mean(a[:, 0] ** 2)), np.sqrt(np.mean(a[:, 1] ** 2))
    sr, st = a[:, 2].mean(), a[:, 3].mean()
    print(f"| {m} | {er:.4f} | {sr:.4f} | {er / sr:.2f} | {et:.4f} | {st:.4f} | {et / st:.2f} | {int((~ok).sum())} |")
