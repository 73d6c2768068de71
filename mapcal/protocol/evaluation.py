"""Calibration and report at the end of a run: every estimator, accuracy and precision on held-out poses,
the error against truth in simulation, and a PNG of the residuals. Truth is read here and nowhere upstream."""

from __future__ import annotations

import numpy as np

from mapcal.calibration.estimators import METHODS, calibrate
from mapcal.calibration.geometry import transform_error
from mapcal.calibration.metrics import (accuracy, mahalanobis_d2, precision, reconstruct_in_base,
                                       target_registration_error)
from mapcal.calibration.observations import Observations, write_observations_csv
from mapcal.config import Config
from mapcal.protocol.dataset import RunDirectory
from mapcal.errors import InputError, Unobservable


def holdout_split(obs: Observations, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pose-group ids for calibration and for evaluation (a seeded random split, paper: 60/60 of 125). The groups
    with a midplane row always stay in the calibration half: a linear-array calibration needs one."""
    ids = obs.group_ids()
    keep = np.unique(obs.pose[obs.midplane])
    perm = np.random.default_rng([seed, 7]).permutation(np.setdiff1d(ids, keep))
    n_eval = min(int(round(len(ids) * fraction)), len(perm))
    return np.sort(np.concatenate([keep, perm[n_eval:]])), np.sort(perm[:n_eval])


def evaluate(obs: Observations, config: Config, truth: dict | None, seed: int) -> dict:
    """Every method on all poses (with errors against truth where known), and the default and the paper's
    pipeline calibrated on one half of the poses and evaluated on the other (paper eq. 16-17)."""
    cfg = config.calibration
    truth_x = np.asarray(truth["image_to_tcp"]) if truth else None
    truth_c = np.asarray(truth["element_in_base_mm"]) if truth else None
    methods, results = {}, {}
    for name in METHODS:
        try:
            result = calibrate(obs, cfg, name)
        except InputError as exc:  # an Unobservable refusal shows as "no result: <reason>"
            methods[name] = {"error": str(exc), "refused": isinstance(exc, Unobservable)}
            continue
        results[name] = result
        entry = {"image_to_tcp": result.image_to_tcp.tolist(), "residual_rms_mm": result.residual_rms_mm}
        if truth_x is not None:
            rot, t = transform_error(result.image_to_tcp, truth_x)
            entry.update(rotation_error_deg=rot, translation_error_mm=t,
                         tre_mm=target_registration_error(result.image_to_tcp, truth_x))
            if result.covariance is not None:  # where the truth lies in the reported covariance (issue 19)
                entry["error_d2"] = mahalanobis_d2(result.image_to_tcp, truth_x, result.covariance)
        methods[name] = entry
    if cfg.method not in results:
        entry = methods[cfg.method]
        raise InputError(f"the default method {cfg.method!r} {'gave no result' if entry['refused'] else 'failed'}: "
                         f"{entry['error']}")
    cal_ids, eval_ids = holdout_split(obs, cfg.holdout_fraction, seed)
    held = obs.select_poses(eval_ids)
    held_full = held.subset(held.full)
    cal = obs.select_poses(cal_ids)
    cal_full = cal.subset(cal.full)
    split = {"calibration_poses": cal_ids.tolist(), "evaluation_poses": eval_ids.tolist(), "methods": {}}
    points = [int(k) for k in np.unique(cal.point)]
    for name in dict.fromkeys([cfg.method, "paper", "bxp", *(f"bxp[{k}]" for k in points)]):
        # external: the held-out poses; internal: the rows the method calibrated from (Table 1 of the paper)
        try:
            result = calibrate(cal, cfg, name)
        except InputError as exc:
            split["methods"][name] = {"error": str(exc), "refused": isinstance(exc, Unobservable)}
            continue
        x = result.image_to_tcp
        if result.method.startswith("bxp["):  # BXp's internal rows: its point's
            internal = cal_full.subset(cal_full.point == int(result.method[4:-1]))
        else:
            internal = cal_full
        entry = {}
        for prefix, rows in (("", held_full), ("internal_", internal)):
            pts = reconstruct_in_base(rows, x)
            pts = pts[np.isfinite(pts).all(axis=1)]
            entry[f"n_{prefix}points"] = int(len(pts))
            entry[f"{prefix}precision_mm"] = precision(pts) if len(pts) else None
            if truth_c is not None:
                entry[f"{prefix}accuracy_mm"] = accuracy(pts, truth_c) if len(pts) else None
        split["methods"][name] = entry
    return {"default": cfg.method, "methods": methods, "holdout": split, "results": results}


def residual_figure(path, obs: Observations, result, title: str) -> None:
    """PNG of the default method's per-acquisition residuals (mm) by slot, and their histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = result.residuals_mm
    labels = ("lateral", "axial / range", "elevation")
    # fixed margins: matplotlib's constrained layout measures every label's extent and was half of the figure's time
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), gridspec_kw=dict(left=0.075, right=0.985, bottom=0.08, top=0.89,
                                                                      wspace=0.3, hspace=0.42))
    for k in range(3):
        r = res[:, k]
        used = np.isfinite(r)
        axes[0, k].plot(np.flatnonzero(used), r[used], ".", ms=2)
        axes[0, k].set(title=f"{labels[k]} residual", xlabel="acquisition", ylabel="mm")
        axes[1, k].hist(r[used], bins=40)
        axes[1, k].set(xlabel="mm", ylabel="count",
                       title=f"RMS {np.sqrt(np.mean(r[used] ** 2)):.3f} mm (n={used.sum()})" if used.any() else "unused")
    fig.suptitle(title)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_observations(run: RunDirectory, robot: str | None = None) -> Observations:
    """The run's observations table: every acquisition that found the element, plus the midplane rows the
    midplane searches left (``midplane.json``), as one more pose group (they are pure translations of the
    reference pose) with elevation 0 and axial = range. With ``robot`` (the arm, a mapcal.kinematics name) the
    rows carry their joint readings (for X's kinematic consider term; a midplane row without them: none do)."""
    obs = run.observations(robot=robot)
    if not (run.path / "midplane.json").exists():
        return obs
    rows = run.read_json("midplane.json").get("rows") or []
    if not rows:
        return obs
    from mapcal.protocol.plan import Plan

    group = int(Plan.from_json(run.read_json("plan.json")).group.max()) + 1  # after every planned orientation
    rng = np.array([r["range_mm"] for r in rows])
    image = np.column_stack([[r["lateral_mm"] for r in rows], rng, np.zeros(len(rows))])
    q = None
    if robot is not None and all(r.get("q") is not None for r in rows):
        q = np.concatenate([obs.q.reshape(-1, 6), [r["q"] for r in rows]])
    out = Observations.build(
        np.concatenate([obs.pose, np.full(len(rows), group)]), np.concatenate([obs.point, np.arange(len(rows))]),
        np.concatenate([obs.tcp_pose, [r["tcp_pose"] for r in rows]]), np.concatenate([obs.image_mm, image]),
        np.concatenate([obs.range_mm, rng]), np.concatenate([obs.midplane, np.ones(len(rows), bool)]), q, robot)
    if obs.wavefront_mm is None:
        return out
    sens = tuple(None if a is None else np.vstack([a, np.zeros((len(rows), a.shape[1]))])
                 for a in obs.wavefront_sensitivity)  # the midplane rows have no wavefront offset
    row_gain = np.array([[np.nan if v is None else v for v in (r.get("offset_gain") or [None] * 3)] for r in rows],
                        float).reshape(-1, 3)  # a midplane row recorded before they were stored: none
    gain = None if obs.offset_gain is None else np.vstack([obs.offset_gain, row_gain])
    return out.with_wavefront(np.concatenate([obs.wavefront_mm, np.full((len(rows), 2, 3), np.nan)]), sens, gain)


def report_run(run: RunDirectory, config: Config, recorder=None, *, rig_frames=None) -> dict:
    """Calibrate a completed run, write observations.csv, calibration.json, evaluation.json, residuals.png and
    report.html, and log the calibration (and, in simulation, the truth) to ``recorder``; returns the summary
    (with ``results`` holding the CalibrationResult objects). ``rig_frames(run, config)``: the rig's rendered
    pictures for the report (the simulated rig's; None: none)."""
    from mapcal.outputs.report import write_report

    obs = run_observations(run, config.rig.arm_model())
    write_observations_csv(run.path / "observations.csv", obs)
    if len(obs) == 0:
        raise InputError("no acquisition found the element: nothing to calibrate (check the element and SNR)")
    summary = evaluate(obs, config, run.truth, int(run.run.get("seed") or 0))
    default = summary["results"][summary["default"]]
    index = {(a.group, a.point): a.index for a in run.acquisitions(rf=False) if a.ok}
    for entry in default.excluded:  # name the excluded rows by acquisition file (a midplane row by its search)
        key = "midplane_search" if entry["midplane"] else "acquisition"
        entry[key] = entry["point"] if entry["midplane"] else index.get((entry["pose"], entry["point"]))
    run.write_json("calibration.json", default.to_json(tcp_offset=config.rig.tcp_offset))  # the TCP the run drove
    run.write_json("evaluation.json", {k: v for k, v in summary.items() if k != "results"})
    residual_figure(run.path / "residuals.png", obs, default, f"{run.path.name}: {default.method} residuals")
    if recorder is not None:
        ok_index = [a.index for a in run.acquisitions(rf=False) if a.ok]  # observation rows, before the midplane rows
        recorder.log_calibration(default, summary, obs, ok_index)
        if run.truth is not None:
            recorder.log_truth(run.truth)  # simulation only: truth is read here, in evaluation code
    write_report(run, config, obs, summary, rig_frames=rig_frames)
    return summary
