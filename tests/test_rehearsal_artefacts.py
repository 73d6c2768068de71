"""The default rehearsal (configs/sim.toml, every realistic channel-data artefact on: PZT ringing, reverberation,
post/floor/wall echoes, the holder rim's shadow, feed-through, channel spreads) meets its X goal on 5 seeds:
X against truth within 0.3 mm and 0.2 deg, as the rehearsal's evaluation reports it (issue 16).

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

pytestmark = pytest.mark.slow

SEEDS = (0, 1, 2, 3, 4)
PARALLEL = 2


def _rehearse_all(base) -> dict:
    """Run ``mapcal rehearse --seed N`` for every seed, at most PARALLEL at a time; {seed: (status, stdout, stderr)}."""
    pending, running, done = list(SEEDS), {}, {}
    while pending or running:
        while pending and len(running) < PARALLEL:
            seed = pending.pop(0)
            cmd = [sys.executable, "-m", "mapcal.cli", "rehearse", "--seed", str(seed), "--out", str(base / f"s{seed}"),
                   "--quiet", "--no-recording"]
            running[seed] = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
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
    errors, excluded = {}, {}
    for seed, (code, out, err) in sorted(runs.items()):
        assert code == 0, f"seed {seed}: {err.strip().splitlines()[-1] if err.strip() else out}"
        run = tmp_path / f"s{seed}"
        ml = json.loads((run / "evaluation.json").read_text())["methods"]["ml"]
        errors[seed] = (ml["rotation_error_deg"], ml["translation_error_mm"])
        cal = json.loads((run / "calibration.json").read_text())
        assert len(cal["excluded"]) == cal["n_excluded"] and all(e["reason"] for e in cal["excluded"])
        assert f"{cal['n_excluded']} acquisitions excluded as gross errors" in out  # the count on the summary line
        # evaluation against truth (test side only): every row > 1 mm off the true element position (an echo
        # picked) is excluded, and the screen excludes few good rows
        gross = _gross_rows(run)
        named = {(e["pose"], e["point"]) for e in cal["excluded"]}
        assert gross <= named, (seed, gross - named)
        assert len(named - gross) <= 0.02 * cal["n_acquisitions"], (seed, named - gross)
        excluded[seed] = (len(gross), cal["n_excluded"])
    print(f"\n5 rehearsals in {wall:.0f} s; X errors (deg, mm) {errors}; (gross rows, excluded) {excluded}")
    rot = np.array([e[0] for e in errors.values()])
    t = np.array([e[1] for e in errors.values()])
    assert np.all(rot < 0.2) and np.all(t < 0.3), errors


def _gross_rows(run) -> set:
    """(pose, point) of the observations more than 1 mm (lateral, range) off the truth's element position."""
    truth = json.loads((run / "truth.json").read_text())
    obs = read_observations_csv(run / "observations.csv")
    p = apply(invert(obs.tcp_to_base_mm @ np.array(truth["image_to_tcp"])), np.array(truth["element_in_base_mm"]))
    err = np.hypot(obs.image_mm[:, 0] - p[:, 0], obs.range_mm - np.hypot(p[:, 1], p[:, 2]))
    return {(int(obs.pose[i]), int(obs.point[i])) for i in np.flatnonzero(err > 1.0)}
