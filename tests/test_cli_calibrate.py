"""`mapcal calibrate` through the installed console script: good input gives the docs/formats.md JSON, every
kind of bad input exit status 2 and a one-line message."""

import json

import numpy as np
import pytest

from mapcal.calibration.geometry import transform_error
from mapcal.calibration.observations import Observations, observations_to_csv_text, write_observations_csv
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, random_image_to_tcp, simulate
from mapcal.config import NoiseModel

from conftest import run_cli

pytestmark = pytest.mark.slow  # every test runs the command line in a subprocess


@pytest.fixture(scope="module")
def dataset():
    rng = np.random.default_rng(11)
    x = random_image_to_tcp(rng)
    return simulate(x, grid_rotations(), phantom_offsets_mm(), rng, noise=NoiseModel())


def _bad(tmp_path, text, name="obs.csv"):
    path = tmp_path / name
    path.write_text(text)
    code, out, err = run_cli("calibrate", "--observations", str(path))
    assert code == 2, (code, err)
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    return err


def test_calibrate_writes_the_interface_json(tmp_path, dataset):
    obs, truth = dataset
    write_observations_csv(tmp_path / "obs.csv", obs)
    code, _, err = run_cli("calibrate", "--observations", str(tmp_path / "obs.csv"), "--out", str(tmp_path / "cal.json"))
    assert code == 0, err
    doc = json.loads((tmp_path / "cal.json").read_text())
    assert doc["format"] == "mapcal.calibration/1" and doc["method"] == "ml"
    assert doc["n_acquisitions"] == 625 and doc["n_poses"] == 125
    x = np.array(doc["image_to_tcp"])
    assert x.shape == (4, 4) and np.allclose(x[3], [0, 0, 0, 1])
    rot, t = transform_error(x, truth.image_to_tcp)
    assert rot < 1.0 and t < 1.0
    assert np.array(doc["covariance"]).shape == (6, 6)
    assert 0.3 < doc["residual_rms_mm"] < 0.7
    assert np.linalg.norm(np.array(doc["element_in_base_mm"]) - truth.element_in_base_mm) < 1.0


def test_calibrate_states_the_tcp_its_rows_are_of(tmp_path, dataset):
    """A run directory's calibration names the TCP of its config.json (X also in the flange frame), --config's
    likewise; a bare table without --config has no ``tcp`` (the frame is unknown)."""
    from mapcal.calibration.geometry import image_to_flange_mm
    from mapcal.config import Config, RigConfig

    obs, _ = dataset
    tcp = [0.0, 0.0, 0.05, 0.1, -0.2, 0.3]
    run = tmp_path / "run"
    run.mkdir()
    write_observations_csv(run / "observations.csv", obs)
    (run / "config.json").write_text(json.dumps(Config(rig=RigConfig(tcp_offset=tcp)).model_dump(mode="json")))
    (tmp_path / "flange.toml").write_text("[rig]\ntcp_offset = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n")
    docs = {}
    for name, args in (("run", [run]), ("config", ["--observations", run / "observations.csv", "--config",
                                                     tmp_path / "flange.toml"]),
                       ("bare", ["--observations", run / "observations.csv"])):
        code, out, err = run_cli("calibrate", *args)
        assert code == 0, err
        docs[name] = json.loads(out)
    rec = docs["run"]["tcp"]
    assert rec["frame"] == "tcp" and rec["tcp_offset"] == tcp
    np.testing.assert_allclose(rec["image_to_flange"], image_to_flange_mm(np.array(docs["run"]["image_to_tcp"]), tcp))
    assert docs["config"]["tcp"]["frame"] == "flange" and "tcp" not in docs["bare"]


def test_calibrate_columns_in_any_order_and_extra_columns(tmp_path, dataset):
    obs, truth = dataset
    lines = observations_to_csv_text(obs).splitlines()
    header = lines[0].split(",")
    order = list(reversed(range(len(header))))
    text = "\n".join(",".join([*(row.split(",")[i] for i in order), "x"]) for row in lines)
    text = text.replace(",x\n", ",comment\n", 1)
    (tmp_path / "obs.csv").write_text(text + "\n")
    code, out, err = run_cli("calibrate", "--observations", str(tmp_path / "obs.csv"), "--method", "base-aligned")
    assert code == 0, err
    assert json.loads(out)["method"] == "base-aligned"


def test_missing_column(tmp_path, dataset):
    text = observations_to_csv_text(dataset[0]).replace("tcp_rz", "tcp_rzz", 1)
    assert "tcp_rz" in _bad(tmp_path, text)


def test_non_numeric_cell(tmp_path, dataset):
    lines = observations_to_csv_text(dataset[0]).splitlines()
    cells = lines[5].split(",")
    cells[2] = "abc"
    lines[5] = ",".join(cells)
    err = _bad(tmp_path, "\n".join(lines))
    assert "row 6" in err and "tcp_x" in err and "abc" in err


def test_nan_cell(tmp_path, dataset):
    lines = observations_to_csv_text(dataset[0]).splitlines()
    cells = lines[3].split(",")
    cells[8] = "nan"
    lines[3] = ",".join(cells)
    assert "not a finite number" in _bad(tmp_path, "\n".join(lines))


def test_group_that_is_not_pure_translations(tmp_path, dataset):
    obs = dataset[0]
    tcp = obs.tcp_pose.copy()
    tcp[7, 3] += np.radians(1.0)
    err = _bad(tmp_path, observations_to_csv_text(Observations.build(obs.pose, obs.point, tcp, obs.image_mm)))
    assert "pure translations" in err and "tolerance 0.1 deg" in err


def test_too_few_poses(tmp_path, dataset):
    obs = dataset[0].select_poses([0, 1])
    assert "at least 3" in _bad(tmp_path, observations_to_csv_text(obs))


def test_degenerate_motion_names_the_dof(tmp_path):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    x = random_image_to_tcp(rng)
    about_z = Rotation.from_euler("z", np.linspace(-20, 20, 9)[:, None], degrees=True)
    obs, _ = simulate(x, about_z, phantom_offsets_mm(), rng)
    err = _bad(tmp_path, observations_to_csv_text(obs))
    assert "one axis" in err and "translation along that axis is unobservable" in err


def test_linear_table_without_midplane(tmp_path):
    rng = np.random.default_rng(3)
    obs, _ = simulate(random_image_to_tcp(rng), grid_rotations(), phantom_offsets_mm(), rng, array="linear")
    image = obs.image_mm.copy()
    image[obs.midplane, 1:] = np.nan
    err = _bad(tmp_path, observations_to_csv_text(Observations.build(obs.pose, obs.point, obs.tcp_pose, image, obs.range_mm)))
    assert "midplane" in err


def test_missing_file_and_unknown_method(tmp_path, dataset):
    code, _, err = run_cli("calibrate", "--observations", str(tmp_path / "nope.csv"))
    assert code == 2 and "does not exist" in err
    write_observations_csv(tmp_path / "obs.csv", dataset[0])
    code, _, err = run_cli("calibrate", "--observations", str(tmp_path / "obs.csv"), "--method", "magic")
    assert code == 2 and "unknown method 'magic'" in err


def test_bad_config(tmp_path, dataset):
    write_observations_csv(tmp_path / "obs.csv", dataset[0])
    (tmp_path / "c.toml").write_text("[calibration.noise]\nlateral_mm = -1\n")
    code, _, err = run_cli("calibrate", "--observations", str(tmp_path / "obs.csv"), "--config", str(tmp_path / "c.toml"))
    assert code == 2 and "calibration.noise.lateral_mm" in err and "greater than 0" in err
    (tmp_path / "c.toml").write_text("[calibration]\nmethd = 'ml'\n")
    code, _, err = run_cli("calibrate", "--observations", str(tmp_path / "obs.csv"), "--config", str(tmp_path / "c.toml"))
    assert code == 2 and "unknown key 'calibration.methd'" in err


@pytest.mark.parametrize("user_value, expected", [(None, 1), ("2", 2)])
def test_the_cli_uses_one_blas_thread_unless_the_user_chose(user_value, expected):
    """mapcal's many small linear-algebra problems run on one BLAS thread (a multi-threaded BLAS on a busy machine
    was 20-30x slower on the paper-code estimator's SVDs); OPENBLAS_NUM_THREADS set by the user wins."""
    import subprocess
    import sys

    from conftest import ENV

    env = {k: v for k, v in ENV.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if user_value is not None:
        env["OPENBLAS_NUM_THREADS"] = user_value
    code = ("import numpy, mapcal.cli as c; c._one_blas_thread(); from threadpoolctl import threadpool_info; "
            "print(max(i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert int(out.strip()) == expected
