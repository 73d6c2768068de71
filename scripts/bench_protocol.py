"""Grid against adaptive protocol, side by side on the same rig seeds: usable fraction, acquisitions, predicted
real-arm time (motion + settle, the same model for both: mapcal.protocol.plan.estimate_duration over the
recorded poses in the order they were taken, from the midplane pose), X error against truth and its ratio to the
Cramér-Rao bound of the run's own rows, and the time the adaptive run needed to first reach the grid run's X
accuracy (from its estimates.json). Goal (issue 17): the adaptive run reaches the grid's X accuracy in at most
one third of the grid's real-arm time. Third mode, "adaptive to grid SD": the adaptive run of each seed asked for
the accuracy that seed's grid run gave (``protocol.target_sd_deg`` / ``target_sd_mm`` = the grid's worst-direction
SDs; everything else the default, the plateau stop included): its arm time over the grid's, and its RMS error
beside the grid's, read the goal directly.

    python scripts/bench_protocol.py [--seeds 10] [--workers 2] [--out bench-out/protocol.json] [--keep DIR]

Rigs: the default config (configs/sim.toml: mount 2-5 mm, 2-5 deg off CAD) and the same with the mount
10 mm / 10 deg off (and the 5-deg warm-up docs/protocol.md gives for such a holder). Every rehearsal is ``mapcal rehearse --seed N --no-recording`` in its own process.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapcal.calibration.crlb import cramer_rao_bound  # noqa: E402
from mapcal.calibration.model import MeasurementSet, residuals  # noqa: E402
from mapcal.calibration.observations import read_observations_csv  # noqa: E402
from mapcal.config import load_config  # noqa: E402
from mapcal.errors import Unobservable  # noqa: E402
from mapcal.protocol.dataset import RunDirectory  # noqa: E402
from mapcal.protocol.plan import estimate_duration  # noqa: E402

RIGS = {"default": {}, "mount 10 mm / 10°": {"simulation": {"mount_error_mm": [10.0, 10.0],
                                                            "mount_error_deg": [10.0, 10.0]},
                                             # such a holder needs the larger warm-up turns (docs/protocol.md)
                                             "protocol": {"warmup_step_deg": 5.0}}}
MODES = ("grid", "adaptive")
TO_GRID = "adaptive to grid SD"  # the adaptive run with the seed's grid SDs as its targets (after the grid run)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def config_text(overrides: dict) -> str:
    """configs/sim.toml with ``overrides`` ({section: {key: value}}) applied, as TOML text (flat sections)."""
    doc = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
    for section, values in overrides.items():
        doc.setdefault(section, {}).update(values)
    lines = []
    for section, values in doc.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial.transform import Rotation
    return float(np.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()))


def measure(run_dir: Path) -> dict:
    """The figures of one finished rehearsal (evaluation code: reads the truth record)."""
    run = RunDirectory.open(run_dir)
    config = load_config(run_dir / "config.toml")
    truth = json.loads((run_dir / "truth.json").read_text())
    x_true, c_true = np.asarray(truth["image_to_tcp"]), np.asarray(truth["element_in_base_mm"])
    acqs = sorted(run.acquisitions(rf=False), key=lambda a: a.index)
    poses = np.array([a.tcp_pose for a in acqs])
    midplane = json.loads((run_dir / "midplane.json").read_text())
    start = np.asarray(midplane["corrected_tcp_pose"])

    def arm_time_s(n: int) -> float:  # the first n acquisitions, in the order they were taken
        return float(estimate_duration(poses[:n], None, config.protocol, start_pose=start))

    arm_time = arm_time_s(len(poses))
    ml = json.loads((run_dir / "evaluation.json").read_text())["methods"]["ml"]
    cal = json.loads((run_dir / "calibration.json").read_text())
    obs = read_observations_csv(run_dir / "observations.csv")
    excluded = {(e["pose"], e["point"], e["midplane"]) for e in cal.get("excluded", [])}
    keep = np.array([(int(p), int(k), bool(m)) not in excluded for p, k, m in zip(obs.pose, obs.point, obs.midplane)])
    obs = obs.subset(keep)  # the rows the ML used
    noise = config.calibration.noise
    res, _ = residuals(MeasurementSet.from_observations(obs, noise), np.asarray(cal["image_to_tcp"]),
                       np.asarray(cal["element_in_base_mm"]))
    used = MeasurementSet.from_observations(obs, noise).weight > 0
    chi2 = float((res[used] ** 2).sum() / max(int(used.sum()) - 9, 1))  # the noise level the data show
    try:  # the bound at the truth for the run's own rows, at the noise level the data show (as the ML's SD)
        bound = cramer_rao_bound(obs, noise, x_true, c_true)
        crlb = (bound.rotation_rms_deg * np.sqrt(chi2), bound.translation_rms_mm * np.sqrt(chi2))
    except Unobservable:
        crlb = (float("nan"), float("nan"))
    cov = np.asarray(cal["covariance"]) if "covariance" in cal else np.full((6, 6), np.nan)
    out = {"n_acquisitions": len(acqs), "n_found": int(sum(a.ok for a in acqs)),
           "usable_fraction": float(np.mean([a.ok for a in acqs])) if acqs else 0.0,
           "arm_time_s": float(arm_time),
           "rotation_error_deg": ml["rotation_error_deg"], "translation_error_mm": ml["translation_error_mm"],
           "crlb_rotation_deg": crlb[0], "crlb_translation_mm": crlb[1],
           "sd_rotation_rms_deg": float(np.degrees(np.sqrt(np.trace(cov[:3, :3])))),
           "sd_translation_rms_mm": float(np.sqrt(np.trace(cov[3:, 3:]))),
           "sd_rotation_worst_deg": float(np.degrees(np.sqrt(np.linalg.eigvalsh(cov[:3, :3])[-1]))),
           "sd_translation_worst_mm": float(np.sqrt(np.linalg.eigvalsh(cov[3:, 3:])[-1]))}
    est_path = run_dir / "estimates.json"
    if est_path.exists():  # the adaptive run's sequence of estimates, each against truth
        est = json.loads(est_path.read_text())
        out["stop_reason"] = est.get("stop_reason")
        out["trace"] = [(arm_time_s(e["n_acquisitions"]), e["n_acquisitions"],
                         rotation_error_deg(np.asarray(e["image_to_tcp"]), x_true),
                         float(np.linalg.norm(np.asarray(e["image_to_tcp"])[:3, 3] - x_true[:3, 3])),
                         e["sd_rotation_deg"], e["sd_translation_mm"])
                        for e in est["estimates"]]
    return out


def sd_reach_s(trace, rot_deg: float, trans_mm: float) -> float:
    """The first predicted arm time (s) from which the run's own SD of X (worst direction) stays within
    (rot_deg, trans_mm); inf if it never does."""
    ok = [(e[4] <= rot_deg and e[5] <= trans_mm) for e in trace]
    for i in range(len(trace)):
        if all(ok[i:]):
            return float(trace[i][0])
    return float("inf")


def error_reach_fraction(traces: list, grid_time_s: list, rot_rms: float, trans_rms: float) -> float:
    """The smallest fraction f of each seed's grid arm time from which the adaptive estimates' RMS error over the
    seeds (each seed's last estimate taken within f times that seed's grid time) stays within the grid's RMS
    errors; inf if never."""
    fractions = np.linspace(0.0, 1.5, 151)
    ok = []
    for f in fractions:
        rot, tra = [], []
        for trace, t_grid in zip(traces, grid_time_s):
            taken = [e for e in trace if e[0] <= f * t_grid]
            rot.append(taken[-1][2] if taken else np.inf)
            tra.append(taken[-1][3] if taken else np.inf)
        ok.append(_rms(rot, finite=False) <= rot_rms and _rms(tra, finite=False) <= trans_rms)
    for i in range(len(fractions)):
        if all(ok[i:]):
            return float(fractions[i])
    return float("inf")


def rehearse(job) -> tuple:
    rig, mode, seed, cfg_path, out = job
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mapcal.cli", "rehearse", "--config", str(cfg_path), "--seed",
                           str(seed), "--out", str(out), "--quiet", "--no-recording"], cwd=ROOT, capture_output=True,
                          text=True, env={**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"})
    wall = time.perf_counter() - t0
    if proc.returncode:
        last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
        return rig, mode, seed, {"failed": last, "wall_s": wall}
    return rig, mode, seed, {**measure(out), "wall_s": wall}


def _rms(values, finite: bool = True) -> float:
    v = np.asarray([x for x in values if np.isfinite(x) or not finite], float)
    return float(np.sqrt(np.mean(v**2))) if len(v) else float("nan")


def summarise(results: dict, seeds) -> tuple[str, dict]:
    lines = ["| rig | mode | usable fraction | acquisitions | arm time (s) | X error rot / trans (RMS over seeds) "
             "| error / CRLB (rot, trans) | error / reported SD (rot, trans) | failed |", "|---" * 9 + "|"]
    summary = {}
    for rig in RIGS:
        for mode in MODES + (TO_GRID,):
            rows = [results[(rig, mode, s)] for s in seeds
                    if (rig, mode, s) in results and "failed" not in results[(rig, mode, s)]]
            failed = sum("failed" in results.get((rig, mode, s), {}) for s in seeds)
            if not rows:
                lines.append(f"| {rig} | {mode} | - | - | - | - | - | - | {failed} |")
                continue
            med = {k: float(np.median([r[k] for r in rows])) for k in ("usable_fraction", "n_acquisitions", "arm_time_s")}
            rot, tra = _rms([r["rotation_error_deg"] for r in rows]), _rms([r["translation_error_mm"] for r in rows])
            crlb = (_rms([r["crlb_rotation_deg"] for r in rows]), _rms([r["crlb_translation_mm"] for r in rows]))
            sd = (_rms([r["sd_rotation_rms_deg"] for r in rows]), _rms([r["sd_translation_rms_mm"] for r in rows]))
            summary[(rig, mode)] = {**med, "rotation_error_rms_deg": rot, "translation_error_rms_mm": tra,
                                    "error_over_crlb": (rot / crlb[0], tra / crlb[1]),
                                    "error_over_sd": (rot / sd[0], tra / sd[1]), "failed": failed}
            lines.append(f"| {rig} | {mode} | {med['usable_fraction']:.1%} | {med['n_acquisitions']:.0f} | "
                         f"{med['arm_time_s']:.0f} | {rot:.3f}° / {tra:.3f} mm | {rot / crlb[0]:.2f}, {tra / crlb[1]:.2f} "
                         f"| {rot / sd[0]:.2f}, {tra / sd[1]:.2f} | {failed} |")
    lines += ["", "| rig | adaptive / grid arm time (medians) | adaptive / grid X error (RMS rot, trans) | arm time for "
              "the adaptive run's SD to reach the grid run's (worst direction), / grid time (median over seeds) | arm "
              "time for the adaptive runs' RMS error to reach the grid runs', / grid time | adaptive asked for the "
              "grid's SD: arm time / grid's (median over seeds), RMS error / grid's (rot, trans) | goal (<= 1/3) |",
              "|---|---|---|---|---|---|---|"]
    for rig in RIGS:
        g, a = summary.get((rig, "grid")), summary.get((rig, "adaptive"))
        if not g or not a:
            lines.append(f"| {rig} | - | - | - | - | - | not measured |")
            continue
        reach, traces, grid_t = [], [], []
        for s in seeds:
            rg, ra = results[(rig, "grid", s)], results[(rig, "adaptive", s)]
            if "failed" in rg or "failed" in ra or "trace" not in ra:
                continue
            reach.append(sd_reach_s(ra["trace"], rg["sd_rotation_worst_deg"], rg["sd_translation_worst_mm"])
                         / rg["arm_time_s"])
            traces.append(ra["trace"])
            grid_t.append(rg["arm_time_s"])
        sd_med = float(np.median(reach)) if reach else float("nan")
        err_f = error_reach_fraction(traces, grid_t, g["rotation_error_rms_deg"], g["translation_error_rms_mm"])
        summary[(rig, "sd_reach_fraction")] = sd_med
        summary[(rig, "error_reach_fraction")] = err_f
        # the adaptive run asked for the grid's SD, on the seeds where both ran: arm time and error beside the grid's
        both = [s for s in seeds if "failed" not in results[(rig, "grid", s)]
                and "failed" not in results.get((rig, TO_GRID, s), {"failed": "not run"})]
        to_grid = "-"
        met = max(sd_med, err_f) <= 1 / 3
        if both:
            t_ratio = float(np.median([results[(rig, TO_GRID, s)]["arm_time_s"] / results[(rig, "grid", s)]["arm_time_s"]
                                       for s in both]))
            e_ratio = [_rms([results[(rig, TO_GRID, s)][k] for s in both]) / _rms([results[(rig, "grid", s)][k]
                                                                                  for s in both])
                       for k in ("rotation_error_deg", "translation_error_mm")]
            summary[(rig, "to_grid")] = {"arm_time_ratio": t_ratio, "error_ratio": e_ratio, "seeds": both}
            to_grid = f"{t_ratio:.2f}, {e_ratio[0]:.2f} / {e_ratio[1]:.2f} ({len(both)} seeds)"
            met = met or (t_ratio <= 1 / 3 and max(e_ratio) <= 1.0)
        lines.append(f"| {rig} | {a['arm_time_s'] / g['arm_time_s']:.2f} | "
                     f"{a['rotation_error_rms_deg'] / g['rotation_error_rms_deg']:.2f}, "
                     f"{a['translation_error_rms_mm'] / g['translation_error_rms_mm']:.2f} | {sd_med:.2f} | "
                     f"{err_f:.2f} | {to_grid} | {'met' if met else 'NOT met'} |")
    return "\n".join(lines), {f"{k[0]}|{k[1]}": v for k, v in summary.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="bench-out/protocol.json")
    parser.add_argument("--keep", help="keep the run directories under DIR")
    args = parser.parse_args()
    seeds = list(range(args.seeds))
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        jobs = []
        for i, (rig, over) in enumerate(RIGS.items()):
            for mode in MODES:
                cfg = base / f"rig{i}-{mode}.toml"
                cfg.write_text(config_text({**over, "protocol": {**over.get("protocol", {}), "mode": mode}}))
                jobs += [(rig, mode, s, cfg, base / f"rig{i}-{mode}-s{s}") for s in seeds]
        t0 = time.perf_counter()
        results = {}
        with ThreadPoolExecutor(args.workers) as pool:
            for rig, mode, seed, res in tqdm(pool.map(rehearse, jobs), total=len(jobs), desc="rehearsals"):
                results[(rig, mode, seed)] = res
            # then each seed's adaptive run asked for the accuracy its grid run gave
            later = []
            for i, (rig, over) in enumerate(RIGS.items()):
                for s in seeds:
                    g = results[(rig, "grid", s)]
                    if "failed" in g:
                        continue
                    cfg = base / f"rig{i}-to-grid-s{s}.toml"
                    cfg.write_text(config_text({**over, "protocol": {
                        **over.get("protocol", {}), "mode": "adaptive",
                        "target_sd_deg": g["sd_rotation_worst_deg"], "target_sd_mm": g["sd_translation_worst_mm"]}}))
                    later.append((rig, TO_GRID, s, cfg, base / f"rig{i}-to-grid-s{s}"))
            for rig, mode, seed, res in tqdm(pool.map(rehearse, later), total=len(later), desc="to the grid's SD"):
                results[(rig, mode, seed)] = res
            jobs += later
        wall = time.perf_counter() - t0
    table, summary = summarise(results, seeds)
    print(table)
    print(f"\n{len(jobs)} rehearsals in {wall:.0f} s on {args.workers} workers")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"summary": summary, "runs": {f"{k[0]}|{k[1]}|{k[2]}": v for k, v in results.items()},
                               "wall_s": wall}, indent=1))


if __name__ == "__main__":
    main()
