"""The default rehearsal (configs/sim.toml: the adaptive protocol, every realistic channel-data artefact on: PZT
ringing, reverberation, post/floor/wall echoes, the holder rim's shadow, feed-through, channel spreads) meets its
X goal on 5 seeds: X against truth within 0.3 mm and 0.2 deg, as the rehearsal's evaluation reports it (issue 16);
at least 95 % of its acquisitions find the element, and the ML's error over the seeds stays within 1.3x the SD it
reports (issue 17). With the mount 10 mm and 10 deg off its CAD pose the adaptive run meets the same X goal (the
grid run beside it: scripts/bench_protocol.py).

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

from conftest import ENV, ROOT
from mapcal.calibration.geometry import apply, invert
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


def test_default_rehearsal_with_artefacts_meets_the_x_goal_on_5_seeds(tmp_path):
    t0 = time.perf_counter()
    runs = _rehearse_all(tmp_path)
    wall = time.perf_counter() - t0
    errors, excluded, found, sds, stops = {}, {}, {}, {}, {}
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
          f"(gross rows, excluded) {excluded}; (stop reason, acquisitions) {stops}")
    rot = np.array([e[0] for e in errors.values()])
    t = np.array([e[1] for e in errors.values()])
    assert np.all(rot < 0.2) and np.all(t < 0.3), errors
    assert min(found.values()) >= 0.95, found
    # the stopping rule is honest: RMS error over the seeds within 1.3x the RMS of the SDs the ML reported
    # (measured 0.99 and 0.99; with a 3-deg warm-up the same seeds gave 1.28 and 1.38: five seeds are few)
    sd_rot, sd_t = np.array([v[0] for v in sds.values()]), np.array([v[1] for v in sds.values()])
    ratio = (np.sqrt(np.mean(rot**2) / np.mean(sd_rot**2)), np.sqrt(np.mean(t**2) / np.mean(sd_t**2)))
    print(f"error / reported SD over the seeds: rotation {ratio[0]:.2f}, translation {ratio[1]:.2f}")
    assert ratio[0] <= 1.3 and ratio[1] <= 1.3, ratio


def test_adaptive_run_meets_the_x_goal_with_the_mount_10_mm_and_10_deg_off(tmp_path):
    """The CAD pose 10 mm and 10 deg off (a poor 3-D-printed holder; the warm-up turns 5 deg, as docs/protocol.md
    says such a holder needs): the adaptive run completes and meets the X goal. (The grid run on such a rig, its
    usable fraction and X error, is measured beside it by scripts/bench_protocol.py, not here.)"""
    text = (ROOT / "configs" / "sim.toml").read_text()
    text = text.replace("mount_error_mm = [2.0, 5.0]", "mount_error_mm = [10.0, 10.0]")
    text = text.replace("mount_error_deg = [2.0, 5.0]", "mount_error_deg = [10.0, 10.0]")
    text = text.replace("warmup_step_deg = 4.0 ", "warmup_step_deg = 5.0 ")  # such a holder needs 5 (docs/protocol.md)
    assert text.count("[10.0, 10.0]") == 2 and "warmup_step_deg = 5.0" in text
    adaptive = tmp_path / "adaptive.toml"
    adaptive.write_text(text)
    code, out, err = _rehearse_all(tmp_path, [("adaptive", 0, adaptive)])["adaptive"]
    assert code == 0, err.strip().splitlines()[-1] if err.strip() else out
    ml = json.loads((tmp_path / "adaptive" / "evaluation.json").read_text())["methods"]["ml"]
    print(f"\nmount 10 mm / 10 deg, seed 0: adaptive found {_found_fraction(tmp_path / 'adaptive'):.1%}, X error "
          f"{ml['rotation_error_deg']:.3f} deg, {ml['translation_error_mm']:.3f} mm")
    assert ml["rotation_error_deg"] < 0.2 and ml["translation_error_mm"] < 0.3, ml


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
