"""The default rehearsal (configs/sim.toml: the adaptive protocol, every realistic channel-data artefact on: PZT
ringing, reverberation, post/floor/wall echoes, the holder rim's shadow, feed-through, channel spreads; and the rig's
error sources: the arm's DH residual, the encoders, a 20 ns delay, the probe's tolerances) on 5 seeds: every run
completes, excludes its gross errors and stops on its own rule, and X's reported covariance covers the truth (at
least 4 of 5 inside the 95 % ellipsoid). Without the rig's error sources (conftest.without_rig_sources, the rig
issues 16 and 17 set their goals on) the same seeds meet those goals: X against truth within 0.3 mm and 0.2 deg,
as the rehearsal's evaluation reports it; at least 95 % of the acquisitions find the element; the ML's error over
the seeds within 1.3x the SD it reports. With the mount 10 mm and 10 deg off its CAD pose the adaptive run meets
that X goal too (the grid run beside it: scripts/bench_protocol.py).

Where the element is tilted away, the holder's rim shadows the direct wave and the post echo is the stronger
arrival; an acquisition whose localisation is then an echo (> 1 mm off the truth, checked here against
truth.json) must be excluded by the calibration's gross-error screen (docs/estimators.md). The five rehearsals run as
subprocesses two at a time: 8 min measured on the shared 2-core machine, before the segmenter's speed-up
(segmentation was ~40 % of a rehearsal); no rerun recording (it does not change the calibration)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ENV, ROOT, without_rig_sources
from scipy.stats import chi2

from mapcal.calibration.geometry import apply, invert
from mapcal.calibration.metrics import mahalanobis_d2
from mapcal.calibration.observations import read_observations_csv
from mapcal.protocol.dataset import RunDirectory

pytestmark = pytest.mark.slow

SEEDS = (0, 1, 2, 3, 4)
PARALLEL = 2


def _rehearse_all(base, jobs=None) -> dict:
    """Run ``mapcal rehearse --seed N [--config F]`` for every job (name, seed, config or None; default: SEEDS with
    the default config) into ``base / name``, at most PARALLEL at a time; {name: (status, stdout, stderr)}."""
    pending = list(jobs or [(f"s{seed}", seed, None) for seed in SEEDS])
    running, done = {}, {}
    while pending or running:
        while pending and len(running) < PARALLEL:
            name, seed, config = pending.pop(0)
            cmd = [sys.executable, "-m", "mapcal.cli", "rehearse", "--seed", str(seed), "--out", str(base / name),
                   "--quiet", "--no-recording", *(["--config", str(config)] if config else [])]
            running[name] = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                             text=True)
        for seed, proc in list(running.items()):
            if proc.poll() is not None:
                out, err = proc.communicate()
                done[seed] = (proc.returncode, out, err)
                del running[seed]
        time.sleep(0.5)
    return done


def _five_seeds(tmp_path, config=None) -> tuple[np.ndarray, np.ndarray, tuple[float, float], dict, np.ndarray]:
    """The 5 rehearsals (SEEDS) with ``config`` (None: the default), each checked (exit 0, gross rows excluded, the
    stop); X's rotation (deg) and translation (mm) errors per seed, the error / reported SD ratios, the share of
    acquisitions that found the element per seed and the d² of X's error under its reported covariance."""
    t0 = time.perf_counter()
    runs = _rehearse_all(tmp_path, [(f"s{seed}", seed, config) for seed in SEEDS])
    wall = time.perf_counter() - t0
    errors, excluded, found, sds, stops, d2 = {}, {}, {}, {}, {}, {}
    for name, (code, out, err) in sorted(runs.items()):
        seed = int(name[1:])
        assert code == 0, f"seed {seed}: {err.strip().splitlines()[-1] if err.strip() else out}"
        run = tmp_path / name
        ml = json.loads((run / "evaluation.json").read_text())["methods"]["ml"]
        errors[seed] = (ml["rotation_error_deg"], ml["translation_error_mm"])
        found[seed] = _found_fraction(run)
        cal = json.loads((run / "calibration.json").read_text())
        cov = np.asarray(cal["covariance"])
        sds[seed] = (np.degrees(np.sqrt(np.trace(cov[:3, :3]))), np.sqrt(np.trace(cov[3:, 3:])))  # RMS over axes
        truth_x = np.asarray(json.loads((run / "truth.json").read_text())["image_to_tcp"])
        d2[seed] = mahalanobis_d2(np.asarray(cal["image_to_tcp"]), truth_x, cov)
        assert len(cal["excluded"]) == cal["n_excluded"] and all(e["reason"] for e in cal["excluded"])
        assert f"{cal['n_excluded']} acquisitions excluded as gross errors" in out  # the count on the summary line
        # evaluation against truth (test side only): every row > 1 mm off the true element position (an echo
        # picked) is excluded, and the screen excludes few good rows
        gross = _gross_rows(run)
        named = {(e["pose"], e["point"]) for e in cal["excluded"]}
        assert gross <= named, (seed, gross - named)
        assert len(named - gross) <= 0.02 * cal["n_acquisitions"], (seed, named - gross)
        excluded[seed] = (len(gross), cal["n_excluded"])
        # the run stops when it is done, not at the budget: on the target, or on a plateau (before the rule seeds 1,
        # 3 and 4 ran to the 616-acquisition budget; seed 4's rotation SD stayed at 0.054-0.057 deg from 121 on)
        stops[seed] = (json.loads((run / "estimates.json").read_text())["stop_reason"], cal["n_acquisitions"])
        assert stops[seed][0] in ("target_sd", "plateau") and stops[seed][1] < 300, (seed, stops[seed])
    print(f"\n5 rehearsals in {wall:.0f} s; X errors (deg, mm) {errors}; reported SDs {sds}; found {found}; "
          f"(gross rows, excluded) {excluded}; (stop reason, acquisitions) {stops}; d2 {d2}")
    rot = np.array([e[0] for e in errors.values()])
    t = np.array([e[1] for e in errors.values()])
    sd_rot, sd_t = np.array([v[0] for v in sds.values()]), np.array([v[1] for v in sds.values()])
    ratio = (np.sqrt(np.mean(rot**2) / np.mean(sd_rot**2)), np.sqrt(np.mean(t**2) / np.mean(sd_t**2)))
    print(f"error / reported SD over the seeds: rotation {ratio[0]:.2f}, translation {ratio[1]:.2f}")
    return rot, t, ratio, found, np.array(list(d2.values()))


def test_default_rehearsal_with_its_error_sources_completes_and_its_covariance_covers_the_truth(tmp_path):
    """The default rig with its error sources on (the arm's DH residual among them): every run completes, excludes
    its gross errors and stops on its own rule (checked per seed in _five_seeds), and the truth is inside X's
    reported 95 % ellipsoid in at least 4 of the 5 seeds (if the coverage is 95 %, 5 seeds show 4 or more with
    probability 0.977). Issue 19's X goal (0.5 mm, 0.3 deg) is measured over 20 seeds by scripts/bench_coverage.py
    (docs/simulation.md "Error sources"; on 2026-12-22 seeds 1 and 5 missed it, 0.376 deg and 0.584 mm): not
    asserted here. Measured (2026-12-22): d² 5.1, 17.4, 1.3, 6.3, 11.5; found 96.2-100 %; error / reported SD 1.75
    (rotation), 0.90 (translation)."""
    _, _, _, _, d2 = _five_seeds(tmp_path)
    assert np.sum(d2 <= chi2.ppf(0.95, 6)) >= 4, d2


def test_default_rehearsal_without_the_rig_sources_meets_issue_16s_goal(tmp_path):
    """Without the rig's error sources (the rig on which issues 16 and 17 set their goals): 95 % of the
    acquisitions find the element, X within 0.3 mm and 0.2 deg, the error within 1.3x the reported SD."""
    config = tmp_path / "no-sources.toml"
    config.write_text(without_rig_sources((ROOT / "configs" / "sim.toml").read_text()))
    rot, t, ratio, found, _ = _five_seeds(tmp_path, config)
    assert min(found.values()) >= 0.95, found
    assert np.all(rot < 0.2) and np.all(t < 0.3), (rot, t)
    # the stopping rule is honest: RMS error over the seeds within 1.3x the RMS of the SDs the ML reported
    # (measured 0.62 and 1.15 with the noise keyed by pose, 0.63 and 0.95 with it keyed by acquisition index; with a
    # 3-deg warm-up the seeds of then gave 1.28 and 1.38: five seeds are few)
    assert ratio[0] <= 1.3 and ratio[1] <= 1.3, ratio


def test_adaptive_runs_meet_the_x_goal_with_the_mount_10_mm_and_10_deg_off(tmp_path):
    """The CAD pose 10 mm and 10 deg off (a poor 3-D-printed holder; the warm-up turns 5 deg, as docs/protocol.md
    says such a holder needs), the rig's other error sources off, seeds 0-4: at least 4 of the 5 adaptive runs
    start (scripts/bench_protocol.py measured 9 of 10 seeds: the warm-up is planned from the CAD X, and a seed
    whose warm-up groups find the element too rarely stops with the one-line reason), and every run that starts
    meets issue 16's X goal. (Seed 0 alone was this test until the simulation's noise was keyed by pose; with that
    noise its warm-up found the element in 32 of 74 acquisitions, too few.) The grid run on such a rig is measured
    beside it by scripts/bench_protocol.py, not here."""
    text = without_rig_sources((ROOT / "configs" / "sim.toml").read_text())
    text = text.replace("mount_error_mm = [2.0, 5.0]", "mount_error_mm = [10.0, 10.0]")
    text = text.replace("mount_error_deg = [2.0, 5.0]", "mount_error_deg = [10.0, 10.0]")
    text = text.replace("warmup_step_deg = 4.0 ", "warmup_step_deg = 5.0 ")  # such a holder needs 5 (docs/protocol.md)
    assert text.count("[10.0, 10.0]") == 2 and "warmup_step_deg = 5.0" in text
    adaptive = tmp_path / "adaptive.toml"
    adaptive.write_text(text)
    runs = _rehearse_all(tmp_path, [(f"m{seed}", seed, adaptive) for seed in SEEDS])
    started, errors = [], {}
    for name, (code, out, err) in sorted(runs.items()):
        last = err.strip().splitlines()[-1] if err.strip() else out
        if code:
            assert code == 2 and "warm-up pose groups" in last and "do not determine X" in last, (name, code, last)
            continue
        started.append(name)
        ml = json.loads((tmp_path / name / "evaluation.json").read_text())["methods"]["ml"]
        errors[name] = (ml["rotation_error_deg"], ml["translation_error_mm"], _found_fraction(tmp_path / name))
    print(f"\nmount 10 mm / 10 deg: started {started}; X error (deg, mm), found {errors}")
    assert len(started) >= 4, runs
    assert all(rot < 0.2 and t < 0.3 for rot, t, _ in errors.values()), errors


def _found_fraction(run) -> float:
    """Acquisitions that found the element / all acquisitions of the run."""
    acqs = RunDirectory.open(run).acquisitions(rf=False)
    return sum(a.ok for a in acqs) / len(acqs)


def _gross_rows(run) -> set:
    """(pose, point) of the observations more than 1 mm (lateral, range) off the truth's element position."""
    truth = json.loads((run / "truth.json").read_text())
    obs = read_observations_csv(run / "observations.csv")
    p = apply(invert(obs.tcp_to_base_mm @ np.array(truth["image_to_tcp"])), np.array(truth["element_in_base_mm"]))
    err = np.hypot(obs.image_mm[:, 0] - p[:, 0], obs.range_mm - np.hypot(p[:, 1], p[:, 2]))
    return {(int(obs.pose[i]), int(obs.point[i])) for i in np.flatnonzero(err > 1.0)}
