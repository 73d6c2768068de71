"""The wheel is a real install: built from this checkout, installed with its dependencies into a fresh venv
(mapcal itself only from the wheel: no editable install, no system site-packages, no PYTHONPATH); then, from an
empty folder, the segmenter and its compiler import, a dry run plans and checks every pose on the simulated arm
(the packaged MuJoCo models and default config) and a geometric rehearsal writes a calibration.

No acoustic rehearsal here: its first run in a new install compiles the segmenter's numba kernels (about 2 min of
CPU, more than the rest of this test) and reads no file that the ones above do not; the in-tree suite runs it."""

import os
import shutil
import subprocess
import sys
import zipfile

import pytest

from conftest import ROOT

pytestmark = pytest.mark.slow
TINY = "[protocol]\nmode = 'grid'\nsteps = 2\nn_points = 4\n[recording]\nenabled = false\n[sequence]\nenabled = false\n"


def test_wheel_installs_into_a_fresh_venv_and_rehearses_from_another_folder(tmp_path):
    # nothing of this checkout may leak in: no PYTHONPATH (an egg-info on it would make pip skip mapcal), and the
    # wheel built from a clean copy of the tree (an in-tree build/ keeps files of earlier builds)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "egl")
    source, wheels = tmp_path / "source", tmp_path / "wheels"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", "runs",
                                                                ".pytest_cache", ".hypothesis", "*-out"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(source), "-w", str(wheels)],
                   env=env, check=True, timeout=300)
    (wheel,) = wheels.glob("mapcal-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in ("ur5.xml", "ur5e.xml", "probe.xml", "scene.xml"):
        assert f"mapcal/_data/assets/ur5/{name}" in names
    assert {"mapcal/_data/configs/sim.toml", "mapcal/_data/configs/ur5.toml", "envs/scene.py"} <= names

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], env=env, check=True, timeout=120)
    py = venv / "bin" / "python"
    # dependencies from the package index as usual (no .pyc compilation: it is most of the install time)
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-compile",
                    str(wheel)], env=env, check=True, timeout=900)

    work = tmp_path / "elsewhere"
    work.mkdir()
    (work / "tiny.toml").write_text(TINY)
    where = subprocess.run([str(py), "-c", "import mapcal, mapcal.resources as r; print(mapcal.__file__); "
                            "print(r.config_path('sim.toml')); print(r.asset_path('scene.xml'))"],
                           cwd=work, env=env, capture_output=True, text=True, check=True, timeout=120).stdout.split()
    assert all(str(venv) in w for w in where), where  # mapcal, its config and its models all from the venv
    assert all(os.path.isfile(w) for w in where[1:])

    subprocess.run([str(py), "-c", "import numba, rocket_fft, mapcal.acoustics.segmentation"], cwd=work, env=env,
                   check=True, timeout=120)
    mapcal = str(venv / "bin" / "mapcal")
    proc = subprocess.run([mapcal, "run", "--config", "tiny.toml", "--dry-run"], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "dry run: 32 acquisitions in 8 orientations" in proc.stdout, proc.stderr
    proc = subprocess.run([mapcal, "rehearse", "--geometric", "--config", "tiny.toml", "--out", "run"], cwd=work,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (work / "run" / "calibration.json").is_file() and (work / "run" / "observations.csv").is_file()
