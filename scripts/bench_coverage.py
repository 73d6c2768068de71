"""Coverage of the ML's reported covariance over rehearsal seeds (issue 19): per seed X's error against truth, its
squared Mahalanobis distance d² under the reported 6x6 covariance (inside the 95 % ellipsoid when d² <= 12.59, the
chi2(6) quantile), and the same without the kinematic consider term and with the arm's true DH error taken out of
the recorded poses (what is left: the probe, the noise, the delay); then the coverage with its 95 % binomial
(Clopper-Pearson) interval.

    python scripts/bench_coverage.py --seeds 20 --out bench-out/coverage [--config configs/sim.toml] [--first 0]

Each seed is ``mapcal rehearse --seed N --no-recording`` into OUT/sN, one at a time (a run directory that already
holds evaluation.json is reused, so an interrupted bench resumes); its observations are then calibrated again here
with this checkout's code and the config's [calibration]. Truth is read here only (evaluation code). Writes
OUT/coverage.csv and OUT/coverage.json and prints a Markdown table.
"""

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import beta, chi2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapcal.calibration.estimators import calibrate  # noqa: E402
from mapcal.calibration.geometry import pose_to_transform, transform_to_pose  # noqa: E402
from mapcal.calibration.metrics import mahalanobis_d2, x_error_vector  # noqa: E402
from mapcal.calibration.observations import Observations  # noqa: E402
from mapcal.config import load_config  # noqa: E402
from mapcal.kinematics import fk_dh, fk_dh_perturbed  # noqa: E402
from mapcal.protocol.dataset import RunDirectory  # noqa: E402
from mapcal.protocol.evaluation import run_observations  # noqa: E402

LIMIT = float(chi2.ppf(0.95, 6))  # 12.59


def rehearse(seed: int, run: Path, config: Path) -> float:
    """Run the rehearsal of ``seed`` into ``run`` unless it is there; its wall time (s), 0 if reused."""
    if (run / "evaluation.json").is_file():
        return 0.0
    if run.exists():
        raise SystemExit(f"{run} exists without evaluation.json (an interrupted rehearsal): delete it and rerun")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mapcal.cli", "rehearse", "--seed", str(seed), "--out", str(run),
                           "--quiet", "--no-recording", "--config", str(config)], cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
                          capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"seed {seed}: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.stdout}")
    return time.perf_counter() - t0


def fitted(obs: Observations, cfg, truth_x: np.ndarray) -> tuple[np.ndarray, float]:
    """(error (6,), d² under the reported covariance, that covariance) of the ml calibration of ``obs`` with ``cfg``."""
    result = calibrate(obs, cfg, "ml")
    return (x_error_vector(result.image_to_tcp, truth_x), mahalanobis_d2(result.image_to_tcp, truth_x, result.covariance),
            result.covariance)


def true_poses(obs: Observations, dh_delta: np.ndarray) -> Observations:
    """``obs`` with each recorded TCP pose replaced by where the arm with DH error ``dh_delta`` really was
    (fk_dh_perturbed(q)·fk_dh(q)⁻¹ applied in Base): the kinematic error taken out (evaluation only)."""
    error = fk_dh_perturbed(obs.q, obs.robot, dh_delta) @ np.linalg.inv(fk_dh(obs.q, obs.robot))
    error[:, :3, 3] *= 1e3
    b = error @ pose_to_transform(obs.tcp_pose)
    pose = transform_to_pose(b)
    return Observations(obs.pose, obs.point, pose, obs.image_mm, obs.range_mm, obs.midplane_flag, obs.q, obs.robot)


def evaluate_seed(seed: int, run: Path, config) -> dict:
    rd = RunDirectory.open(run)
    truth = rd.truth
    truth_x = np.asarray(truth["image_to_tcp"])
    obs = run_observations(rd, config.rig.arm_model())
    cfg = config.calibration
    e, d2, cov = fitted(obs, cfg, truth_x)
    no_kin = cfg.model_copy(update={"noise": cfg.noise.model_copy(update={"kinematic_dh_sd_m": 0.0,
                                                                          "kinematic_dh_sd_rad": 0.0})})
    _, d2_no_kin, _ = fitted(obs, no_kin, truth_x)
    e_true, d2_true, _ = fitted(true_poses(obs, np.asarray(truth["dh_delta"])), no_kin, truth_x)
    ml = json.loads((run / "evaluation.json").read_text())["methods"]["ml"]
    sd = np.sqrt(np.diag(cov))
    return {"seed": seed, "n_rows": len(obs), "rotation_error_deg": float(np.degrees(np.linalg.norm(e[:3]))),
            "translation_error_mm": float(np.linalg.norm(e[3:])),
            "run_rotation_error_deg": ml["rotation_error_deg"], "run_translation_error_mm": ml["translation_error_mm"],
            "sd_rotation_deg_rms": float(np.degrees(np.sqrt(np.sum(sd[:3] ** 2)))),
            "sd_translation_mm_rms": float(np.sqrt(np.sum(sd[3:] ** 2))), "d2": d2, "inside": d2 <= LIMIT,
            "d2_without_kinematic_term": d2_no_kin,
            "true_poses_rotation_error_deg": float(np.degrees(np.linalg.norm(e_true[:3]))),
            "true_poses_translation_error_mm": float(np.linalg.norm(e_true[3:])), "true_poses_d2": d2_true}


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    a = (1 - level) / 2
    return (float(beta.ppf(a, k, n - k + 1)) if k else 0.0, float(beta.ppf(1 - a, k + 1, n - k)) if k < n else 1.0)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="number of seeds")
    parser.add_argument("--first", type=int, default=0, help="first seed")
    parser.add_argument("--config", default=str(ROOT / "configs" / "sim.toml"))
    parser.add_argument("--out", default="bench-out/coverage")
    args = parser.parse_args()
    config, out = load_config(args.config), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        wall = rehearse(seed, out / f"s{seed}", Path(args.config))
        rows.append({**evaluate_seed(seed, out / f"s{seed}", config), "rehearsal_wall_s": wall})
        r = rows[-1]
        print(f"seed {seed}: {r['rotation_error_deg']:.3f} deg, {r['translation_error_mm']:.3f} mm, d2 {r['d2']:.2f}",
              file=sys.stderr, flush=True)
    with open(out / "coverage.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    n = len(rows)
    summary = {}
    for key, name in (("d2", "reported covariance"), ("d2_without_kinematic_term", "without the kinematic term"),
                      ("true_poses_d2", "true poses, no kinematic term")):
        k = sum(r[key] <= LIMIT for r in rows)
        summary[name] = {"inside": k, "n": n, "coverage": k / n, "interval_95": clopper_pearson(k, n)}
    rot, t = np.array([r["rotation_error_deg"] for r in rows]), np.array([r["translation_error_mm"] for r in rows])
    summary["max_rotation_error_deg"], summary["max_translation_error_mm"] = float(rot.max()), float(t.max())
    (out / "coverage.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=2, default=bool))
    print("| seed | rotation error (deg) | translation error (mm) | reported SD (deg, mm; RMS over axes) | d² | inside | "
          "d² without kinematic term | true poses: error (deg, mm), d² |\n|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['rotation_error_deg']:.3f} | {r['translation_error_mm']:.3f} | "
              f"{r['sd_rotation_deg_rms']:.3f}, {r['sd_translation_mm_rms']:.3f} | {r['d2']:.2f} | "
              f"{'yes' if r['inside'] else 'no'} | {r['d2_without_kinematic_term']:.1f} | "
              f"{r['true_poses_rotation_error_deg']:.3f}, {r['true_poses_translation_error_mm']:.3f}, "
              f"{r['true_poses_d2']:.2f} |")
    print(f"\nX error max {rot.max():.3f} deg, {t.max():.3f} mm over {n} seeds (chi2(6) 95 %: d² <= {LIMIT:.2f})")
    for name, s in summary.items():
        if isinstance(s, dict):
            lo, hi = s["interval_95"]
            print(f"coverage, {name}: {s['inside']}/{n} = {s['coverage']:.0%} (95 % interval {lo:.0%}-{hi:.0%})")


if __name__ == "__main__":
    main()
