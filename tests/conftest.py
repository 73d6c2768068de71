"""Shared test helpers: the checkout's root, the environment for subprocesses, and the one CLI runner.

Subprocesses import mapcal from this checkout (``PYTHONPATH`` = the repository root first) and render
headless (``MUJOCO_GL=egl`` unless set). Import the helpers with ``from conftest import ROOT, ENV, run_cli``.
"""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# one BLAS thread, as the CLI uses (mapcal.cli._one_blas_thread), before any test module imports numpy
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
       "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


#: the slowest test files, slowest first (each file's summed test time, fresh clone on 2 workers, 2026-12-22). The
#: suite runs on pytest-xdist workers taking whole files in collection order (scripts/test.sh: ``--dist
#: loadfile --no-loadscope-reorder``); started first, no long file is left running alone at the end.
SLOWEST_FIRST = (
    "test_rehearsal_artefacts.py", "test_protocol.py", "test_recording.py", "test_faults.py", "test_wheel.py",
    "test_adaptive.py", "test_study.py", "test_report.py", "test_pipeline.py", "test_bad_input.py", "test_budget.py",
    "test_segmentation.py", "test_wavefront.py", "test_cli_calibrate.py", "test_run_lock.py", "test_tcp_run.py", "test_observability.py",
    "test_ursim.py", "test_igtl.py", "test_calibration.py", "test_artefacts.py",
)


def pytest_collection_modifyitems(items) -> None:
    """Collect the SLOWEST_FIRST files first, in that order (stable: tests keep their order within a file)."""
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def inside_95(tables, cfg, truth_x) -> tuple[float, list[float]]:
    """The share of ``tables`` (Observations) whose ml X has the truth ``truth_x`` (4, 4) inside the reported 95 %
    ellipsoid (d² <= the χ²(6) 0.95 quantile) under the calibration settings ``cfg``, and each table's d²."""
    from scipy.stats import chi2  # noqa: PLC0415

    from mapcal.calibration.estimators import calibrate  # noqa: PLC0415
    from mapcal.calibration.metrics import mahalanobis_d2  # noqa: PLC0415

    d2 = []
    for obs in tables:
        r = calibrate(obs, cfg, "ml")
        d2.append(mahalanobis_d2(r.image_to_tcp, truth_x, r.covariance))
    return sum(v <= chi2.ppf(0.95, 6) for v in d2) / len(d2), d2


#: configs/sim.toml's noise priors without the rig sources' (the range-scale term, which the thermometer needs)
_NOISE_WITHOUT_SOURCES = "noise = { range_scale_sd = 0.0012 }"


def without_rig_sources(text: str) -> str:
    """configs/sim.toml's text (or a copy of it) with the rig's error sources of docs/simulation.md "Error sources"
    turned off (the arm's DH residual, the encoders, the system delay, the probe's tolerances; not the thermometer)
    and the calibration's priors for them removed: the rig before those sources were on by default, on which
    issue 16's X goal (0.3 mm, 0.2 deg) is specified."""
    import re  # noqa: PLC0415

    from mapcal.study.budget import SOURCES  # noqa: PLC0415

    for name, keys in SOURCES.items():
        if name == "thermometer":
            continue
        for key, off in keys.items():
            text, n = re.subn(rf"^{key} = [^\n]*$", f"# {key} off" if off is None else f"{key} = {off!r}", text,
                              count=1, flags=re.M)
            assert n == 1, key
    text, n = re.subn(r"^noise = \{[^\n]*\}$", _NOISE_WITHOUT_SOURCES, text, count=1, flags=re.M)
    assert n == 1
    return text


def run_cli(*args, cwd=ROOT, env=None, timeout=600) -> tuple[int, str, str]:
    """Run ``python -m mapcal.cli ARGS`` to the end; (exit status, stdout, stderr)."""
    proc = subprocess.run([sys.executable, "-m", "mapcal.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env or ENV, timeout=timeout)
    return proc.returncode, proc.stdout, proc.stderr


def shared_run(tmp_path_factory, name: str, *args, timeout=1200) -> tuple[Path, int, str, str]:
    """``mapcal ARGS --out DIR`` run once per test session, by whichever pytest-xdist worker asks first (the others
    wait on a lock for it), for tests that only read DIR: (DIR, exit status, stdout, stderr)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # this session's, shared by its workers (without xdist: the session's own)
    out, done = base / f"shared-{name}", base / f"shared-{name}.json"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_file():
            done.write_text(json.dumps(run_cli(*args, "--out", out, timeout=timeout)))
    code, stdout, stderr = json.loads(done.read_text())
    return out, code, stdout, stderr


@pytest.fixture(scope="session")
def grid_rehearsal(tmp_path_factory) -> tuple[Path, str]:
    """The default rehearsal (configs/sim.toml, its rerun recording on) with the paper's 125-pose grid
    (protocol.mode = "grid"), run once per session (tests/test_protocol.py and test_recording.py read it):
    (run directory, stdout)."""
    cfg = tmp_path_factory.getbasetemp() / "grid.toml"
    cfg.write_text((ROOT / "configs" / "sim.toml").read_text().replace('mode = "adaptive"', 'mode = "grid"'))
    out, code, stdout, stderr = shared_run(tmp_path_factory, "grid", "rehearse", "--config", cfg, "--quiet")
    assert code == 0, stderr
    return out, stdout


@pytest.fixture
def client():
    """A ur_rtde client in its own process (envs.ursim.ClientProcess, 30 s per call), closed after the test."""
    from envs.ursim import ClientProcess  # noqa: PLC0415 (only the tests that talk to a controller need it)

    cl = ClientProcess(timeout_s=30)
    try:
        yield cl
    finally:
        cl.close()
