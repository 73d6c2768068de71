"""The run directory (mapcal.protocol.dataset): round trips, refusals, damaged files, and resuming after a SIGKILL."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mapcal import __version__
from mapcal.calibration.observations import read_observations_csv
from mapcal.protocol.dataset import RUN_FORMAT, Acquisition, RunDirectory
from mapcal.errors import InputError

CONFIG_TOML = '# my rig\n[protocol]\nn_points = 5  # five virtual points\n'
CONFIG_JSON = {"protocol": {"n_points": 5, "step_deg": 10.0}, "backend": {"arm": "sim"}}
N_PLANNED = 40
PLAN_JSON = {"n_planned": N_PLANNED, "acquisitions": [{"index": i, "group": i // 5, "point": i % 5}
                                                      for i in range(N_PLANNED)]}
TRUTH = {"image_to_tcp": np.eye(4).tolist(), "element_in_base_mm": [400.0, 0.0, 100.0]}


def make_acquisition(i: int, rf_shape=(16, 64)) -> Acquisition:
    """A deterministic acquisition for index ``i``: bi-plane, linear, midplane and failed rows in turn, full
    float64 precision, channel data on some."""
    rng = np.random.default_rng(1000 + i)
    kind = i % 4
    lateral, axial, elevation = rng.uniform(-20, 20), rng.uniform(10, 60), rng.uniform(-3, 3)
    if kind == 0:  # bi-plane
        image, rng_mm, ok = [lateral, axial, elevation], float(np.hypot(axial, elevation)), True
    elif kind == 1:  # linear: lateral and range only
        image, rng_mm, ok = [lateral, np.nan, np.nan], float(np.hypot(axial, elevation)), True
    elif kind == 2:  # midplane
        image, rng_mm, ok = [lateral, axial, 0.0], axial, True
    else:  # no arrival found
        image, rng_mm, ok = [np.nan, np.nan, np.nan], np.nan, False
    tcp = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.normal(size=3)])
    rf = rf2 = None
    if i % 3 == 0:
        rf = rng.integers(-2000, 2000, size=rf_shape, dtype=np.int16)
        rf2 = rng.normal(size=(rf_shape[0] // 2, rf_shape[1])).astype(np.float32) if i % 2 == 0 else None
    return Acquisition(index=i, group=i // 5, point=i % 5, tcp_pose=tcp, q=rng.uniform(-np.pi, np.pi, 6),
                       image_mm=np.array(image), range_mm=rng_mm, amplitude=float(rng.exponential()) if ok else np.nan,
                       snr_db=float(rng.uniform(5, 40)) if ok else np.nan, ok=ok, time_s=0.1 * i + rng.uniform(), rf=rf, rf2=rf2)


def new_run(path, truth=TRUTH) -> RunDirectory:
    return RunDirectory.create(path, config_toml=CONFIG_TOML, config_json=CONFIG_JSON, plan_json=PLAN_JSON,
                               backend="sim", seed=7, truth=truth)


def one_line_input_error(fn, *match):
    with pytest.raises(InputError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg
    for m in match:
        assert m in msg, msg
    return msg


def assert_same_observations(a, b):
    for name in ("pose", "point", "tcp_pose", "image_mm", "range_mm"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype.kind == y.dtype.kind and x.shape == y.shape, name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


# -- create / open ------------------------------------------------------------------------------------------------
def test_create_open_round_trip(tmp_path):
    created = new_run(tmp_path / "runs" / "r1")
    path = created.path
    assert sorted(p.name for p in path.iterdir()) == [".lock", "acquisitions", "config.json", "config.toml", "plan.json",
                                                     "run.json", "status.json", "truth.json"]
    assert (path / "config.toml").read_text() == CONFIG_TOML
    run = json.loads((path / "run.json").read_text())
    assert run["format"] == RUN_FORMAT == "mapcal.run/1" and run["version"] == 1
    assert run["backend"] == "sim" and run["seed"] == 7 and run["n_planned"] == N_PLANNED
    assert run["mapcal_version"] == __version__ and run["created"].endswith("Z")
    opened = RunDirectory.open(str(path))
    assert opened.run == created.run == run
    assert opened.config_json == CONFIG_JSON and opened.plan_json == PLAN_JSON and opened.truth == TRUTH
    assert opened.status()["status"] == "running" and opened.completed().size == 0
    assert opened.completed().dtype.kind == "i"


def test_create_without_truth_and_numpy_inputs(tmp_path):
    rd = RunDirectory.create(tmp_path / "r", config_toml="", config_json={"a": np.float64(1.5), "b": (1, 2)},
                             plan_json={"targets": np.zeros((2, 3))}, backend="ur_rtde", seed=None)
    assert not (rd.path / "truth.json").exists() and rd.truth is None
    assert rd.n_planned is None  # unknown from this plan: record() then does not bound indices
    opened = RunDirectory.open(rd.path)
    assert opened.truth is None and opened.run["seed"] is None
    assert opened.config_json == {"a": 1.5, "b": [1, 2]} and opened.plan_json == {"targets": [[0.0] * 3] * 2}
    with pytest.raises(ValueError):
        opened.missing()


def test_create_in_an_existing_empty_directory(tmp_path):
    (tmp_path / "empty").mkdir()
    assert new_run(tmp_path / "empty").completed().size == 0


def test_refuses_a_non_empty_directory(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "notes.txt").write_text("mine")
    one_line_input_error(lambda: new_run(tmp_path / "d"), "non-empty", "choose a new")
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["notes.txt"]
    new_run(tmp_path / "r")
    one_line_input_error(lambda: new_run(tmp_path / "r"), "--resume")
    (tmp_path / "f").write_text("")
    one_line_input_error(lambda: new_run(tmp_path / "f"), "not a directory")


def test_open_refuses_what_is_not_a_run(tmp_path):
    one_line_input_error(lambda: RunDirectory.open(tmp_path / "nope"), "does not exist")
    (tmp_path / "file").write_text("x")
    one_line_input_error(lambda: RunDirectory.open(tmp_path / "file"), "not a directory")
    (tmp_path / "plain").mkdir()
    one_line_input_error(lambda: RunDirectory.open(tmp_path / "plain"), "not a mapcal run directory", "run.json")

    rd = new_run(tmp_path / "r")
    run_json = rd.path / "run.json"
    original = run_json.read_text()

    def with_run(obj_or_text):
        run_json.write_text(obj_or_text if isinstance(obj_or_text, str) else json.dumps(obj_or_text))
        return lambda: RunDirectory.open(rd.path)

    one_line_input_error(with_run({**rd.run, "format": "mapcal.calibration/1"}), "not a mapcal run directory")
    one_line_input_error(with_run({**rd.run, "format": "mapcal.run/2", "version": 2}), "newer mapcal", "upgrade")
    one_line_input_error(with_run({**rd.run, "version": 3}), "disagree")
    one_line_input_error(with_run([1, 2]), "not a mapcal run directory")
    one_line_input_error(with_run(original[: len(original) // 2]), "run.json", "not valid JSON")
    run_json.write_text(original)
    RunDirectory.open(rd.path)

    plan = (rd.path / "plan.json").read_text()
    (rd.path / "plan.json").write_text(plan[:-5])
    one_line_input_error(lambda: RunDirectory.open(rd.path), "plan.json", "not valid JSON")
    (rd.path / "plan.json").unlink()
    one_line_input_error(lambda: RunDirectory.open(rd.path), "plan.json", "does not exist")


def test_an_interrupted_create_is_recognised(tmp_path):
    rd = new_run(tmp_path / "r")
    (rd.path / "run.json").unlink()  # create writes run.json last: this is what a kill inside create leaves
    one_line_input_error(lambda: RunDirectory.open(rd.path), "interrupted", "delete it")


# -- acquisitions -------------------------------------------------------------------------------------------------
def test_record_acquisitions_observations_round_trip_exact(tmp_path):
    rd = new_run(tmp_path / "r")
    written = [make_acquisition(i) for i in range(12)]
    for acq in written:
        rd.record(acq)
    back = RunDirectory.open(rd.path).acquisitions()
    assert back == written  # exact: float64 bits, NaN where NaN, rf dtypes and shapes
    for a, b in zip(written, back):
        for name in ("rf", "rf2"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None and y is None) or (x.dtype == y.dtype and np.array_equal(x, y))
        assert np.array_equal(a.tcp_pose, b.tcp_pose) and a.time_s == b.time_s
    without_rf = rd.acquisitions(rf=False)
    assert all(a.rf is None and a.rf2 is None for a in without_rf)
    assert rd.load(3) == written[3]

    obs = rd.observations()
    ok = [a for a in written if a.ok]
    assert len(obs) == len(ok) == 9
    assert np.array_equal(obs.pose, [a.group for a in ok]) and np.array_equal(obs.point, [a.point for a in ok])
    assert np.array_equal(obs.tcp_pose, [a.tcp_pose for a in ok])
    assert np.array_equal(obs.image_mm, [a.image_mm for a in ok], equal_nan=True)
    assert np.array_equal(obs.range_mm, [a.range_mm for a in ok])
    # acquisitions are bi-plane or linear-array rows (a run's midplane rows come from midplane.json): rows with
    # elevation exactly 0 and axial = range are not taken for midplane rows
    assert obs.is_linear and not obs.midplane.any() and sum(a.image_mm[2] == 0 for a in ok) == 3
    assert len(rd.observations(include_failed=True)) == 12


def test_acquisition_files_are_plain_npz(tmp_path):
    rd = new_run(tmp_path / "r")
    rd.record(make_acquisition(0))
    with np.load(rd.path / "acquisitions" / "000000.npz", allow_pickle=False) as z:
        assert set(z.files) == {"index", "group", "point", "tcp_pose", "q", "image_mm", "range_mm", "amplitude",
                                "snr_db", "ok", "time_s", "rf", "rf2", "quality"}
        assert z["rf"].dtype == np.int16 and z["ok"].dtype == bool and z["index"].shape == ()


def test_completed_after_some_records(tmp_path):
    rd = new_run(tmp_path / "r")
    for i in (5, 0, 17, 3):
        rd.record(make_acquisition(i))
    assert rd.completed().tolist() == [0, 3, 5, 17]
    assert RunDirectory.open(rd.path).completed().tolist() == [0, 3, 5, 17]
    assert rd.missing().tolist() == sorted(set(range(N_PLANNED)) - {0, 3, 5, 17})
    assert [a.index for a in rd.acquisitions()] == [0, 3, 5, 17]


def test_refuses_a_duplicate_index(tmp_path):
    rd = new_run(tmp_path / "r")
    rd.record(make_acquisition(4))
    file = rd.path / "acquisitions" / "000004.npz"
    before = file.read_bytes()
    other = make_acquisition(8)
    duplicate = Acquisition(**{**other.__dict__, "index": 4})
    one_line_input_error(lambda: rd.record(duplicate), "already recorded", "000004.npz")
    one_line_input_error(lambda: RunDirectory.open(rd.path).record(make_acquisition(4)), "already recorded")
    assert file.read_bytes() == before
    assert sorted(os.listdir(rd.path / "acquisitions")) == ["000004.npz"]  # no staged file left behind


def test_refuses_an_index_outside_the_plan_and_malformed_acquisitions(tmp_path):
    rd = new_run(tmp_path / "r")
    base = make_acquisition(0).__dict__
    with pytest.raises(ValueError, match="outside the plan"):
        rd.record(Acquisition(**{**base, "index": N_PLANNED}))
    bad = [
        {"index": -1}, {"group": 1.5}, {"tcp_pose": np.zeros(7)}, {"q": np.zeros((2, 3))},
        {"image_mm": [np.nan, 1.0, 2.0], "ok": True}, {"image_mm": [1.0, 2.0, np.nan], "ok": True},
        {"image_mm": [1.0, np.nan, np.nan], "range_mm": np.nan, "ok": True}, {"tcp_pose": [np.nan] * 6},
        {"image_mm": [1.0, np.inf, 0.0]}, {"rf": np.zeros(5, np.int16)}, {"rf": np.array([["a"]])},
    ]
    for change in bad:
        with pytest.raises(ValueError):
            Acquisition(**{**base, **change})
    acq = make_acquisition(0)
    with pytest.raises(ValueError):
        acq.tcp_pose[0] = 1.0  # frozen: the arrays are read-only copies
    assert rd.completed().size == 0


def test_temporary_files_are_never_counted(tmp_path):
    rd = new_run(tmp_path / "r")
    rd.record(make_acquisition(0))
    folder = rd.path / "acquisitions"
    good = (folder / "000000.npz").read_bytes()
    # what a kill inside atomic_save_npz or record() can leave: hidden temp files, whole or half written
    (folder / ".000001.npz.abc123.tmp").write_bytes(good[:100])
    (folder / ".000002.npz.999999999.staged").write_bytes(good)
    (folder / ".DS_Store").write_bytes(b"\0")
    opened = RunDirectory.open(rd.path)
    assert opened.completed().tolist() == [0] and len(opened.acquisitions()) == 1
    opened.record(make_acquisition(1))
    opened.record(make_acquisition(2))
    assert opened.completed().tolist() == [0, 1, 2]
    removed = opened.discard_temporary_files()
    assert [p.name for p in removed] == [".000001.npz.abc123.tmp", ".000002.npz.999999999.staged"]
    assert sorted(os.listdir(folder)) == [".DS_Store", "000000.npz", "000001.npz", "000002.npz"]


def test_a_half_copied_acquisition_file_is_an_error_naming_it(tmp_path):
    rd = new_run(tmp_path / "r")
    for i in range(4):
        rd.record(make_acquisition(i))
    file = rd.path / "acquisitions" / "000003.npz"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    one_line_input_error(lambda: RunDirectory.open(rd.path), "000003.npz", "delete it")
    one_line_input_error(lambda: rd.acquisitions(), "000003.npz")
    one_line_input_error(lambda: rd.observations(), "000003.npz")
    file.write_bytes(b"")
    one_line_input_error(lambda: RunDirectory.open(rd.path), "000003.npz")


def test_a_file_damaged_after_it_was_read_is_still_an_error(tmp_path):
    """Reading without the channel data keeps what it read (a report reads the table several times); a file that
    changes afterwards is read again, so damage is never hidden by what was read before."""
    rd = new_run(tmp_path / "r")
    for i in range(3):
        rd.record(make_acquisition(i))
    first = rd.acquisitions(rf=False)
    assert [a.index for a in first] == [0, 1, 2] and rd.acquisitions(rf=False)[1] is first[1]
    file = rd.path / "acquisitions" / "000001.npz"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    one_line_input_error(lambda: rd.acquisitions(rf=False), "000001.npz")
    one_line_input_error(lambda: rd.observations(), "000001.npz")


def test_damaged_channel_data_is_an_error_naming_the_file(tmp_path):
    rd = new_run(tmp_path / "r")
    rd.record(make_acquisition(0, rf_shape=(32, 512)))
    file = rd.path / "acquisitions" / "000000.npz"
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the rf array: the zip's CRC-32 catches it on reading
    file.write_bytes(bytes(data))
    one_line_input_error(lambda: RunDirectory.open(rd.path).acquisitions(), "000000.npz", "CRC")


def test_foreign_and_renamed_files_are_errors(tmp_path):
    rd = new_run(tmp_path / "r")
    rd.record(make_acquisition(0))
    folder = rd.path / "acquisitions"
    os.rename(folder / "000000.npz", folder / "000009.npz")
    one_line_input_error(lambda: RunDirectory.open(rd.path), "000009.npz", "holds acquisition 0")
    one_line_input_error(lambda: rd.acquisitions(), "000009.npz", "holds acquisition 0")
    os.rename(folder / "000009.npz", folder / "000000.npz")
    for name in ("1.npz", "0000001.npz", "000001.npz.bak", "notes.txt"):
        (folder / name).write_bytes(b"x")
        one_line_input_error(lambda: RunDirectory.open(rd.path), name, "unexpected")
        one_line_input_error(lambda: rd.completed(), name)
        (folder / name).unlink()
    np.savez(folder / "000001.npz", index=np.int64(1))
    one_line_input_error(lambda: RunDirectory.open(rd.path), "000001.npz", "lacks")
    one_line_input_error(lambda: rd.acquisitions(), "000001.npz", "lacks")
    (folder / "000001.npz").unlink()
    np.savez(folder / "000001.npz", **{**make_acquisition(1).to_arrays(), "tcp_pose": np.zeros(5)})
    one_line_input_error(lambda: rd.acquisitions(), "000001.npz", "tcp_pose")


# -- observations table -------------------------------------------------------------------------------------------
def test_observations_equal_their_csv_round_trip(tmp_path):
    rd = new_run(tmp_path / "r")
    for i in range(N_PLANNED):
        rd.record(make_acquisition(i))
    path = rd.export_observations()
    assert path == rd.path / "observations.csv"
    assert_same_observations(read_observations_csv(path), rd.observations())
    elsewhere = rd.export_observations(tmp_path / "out" / "obs.csv")
    assert elsewhere.read_text() == path.read_text()
    assert not [p for p in rd.path.iterdir() if p.name.startswith(".") and p.name != ".lock"]


def test_export_without_a_successful_acquisition(tmp_path):
    rd = new_run(tmp_path / "r")
    one_line_input_error(lambda: rd.export_observations(), "no successful acquisition")
    rd.record(make_acquisition(3))  # a failed one
    one_line_input_error(lambda: rd.export_observations(), "no successful acquisition", "1 recorded")
    assert not (rd.path / "observations.csv").exists()


# -- other files --------------------------------------------------------------------------------------------------
def test_write_and_read_json(tmp_path):
    rd = new_run(tmp_path / "r")
    doc = {"format": "mapcal.calibration/1", "image_to_tcp": np.eye(4), "n": np.int64(3), "rms": np.float32(0.5),
           "covariance": None, "bad": float("nan"), "ok": np.bool_(True)}
    assert rd.write_json("calibration.json", doc) == rd.path / "calibration.json"
    back = RunDirectory.open(rd.path).read_json("calibration.json")
    assert back == {"format": "mapcal.calibration/1", "image_to_tcp": np.eye(4).tolist(), "n": 3, "rms": 0.5,
                    "covariance": None, "bad": None, "ok": True}
    json.loads((rd.path / "calibration.json").read_text(), parse_constant=lambda c: pytest.fail(c))  # strict JSON
    rd.write_json("calibration.json", {"v": 2})
    assert rd.read_json("calibration.json") == {"v": 2}
    one_line_input_error(lambda: rd.read_json("report.json"), "report.json", "no report.json")
    (rd.path / "midplane.json").write_text("{")
    one_line_input_error(lambda: rd.read_json("midplane.json"), "midplane.json", "not valid JSON")
    for name in ("run.json", "plan.json", "config.json", "truth.json", "status.json", "../x.json", "a/b.json", "x.txt"):
        with pytest.raises(ValueError):
            rd.write_json(name, {})
    assert rd.read_json("plan.json") == PLAN_JSON


def test_a_plan_made_after_creation_is_stored_once(tmp_path):
    # the protocol creates the run, searches the midplane, then plans: plan.json starts empty
    rd = RunDirectory.create(tmp_path / "r", config_toml="", config_json={}, plan_json={}, backend="sim", seed=1)
    assert rd.n_planned is None and RunDirectory.open(rd.path).plan_json == {}
    rd.record(make_acquisition(0))
    plan = {"format": "mapcal.plan/1", "n_acquisitions": 12, "tcp_pose": np.zeros((12, 6))}
    with pytest.raises(ValueError, match="already recorded"):
        rd.write_json("plan.json", {**plan, "n_acquisitions": 0})
    rd.write_json("plan.json", plan)
    assert rd.n_planned == 12 and rd.missing().tolist() == list(range(1, 12))
    opened = RunDirectory.open(rd.path)
    assert opened.run["n_planned"] == 12 and opened.plan_json["tcp_pose"] == [[0.0] * 6] * 12
    opened.write_json("plan.json", plan)  # the same plan again (a resume) is fine
    with pytest.raises(ValueError, match="cannot change"):
        opened.write_json("plan.json", {**plan, "n_acquisitions": 13})
    with pytest.raises(ValueError, match="outside the plan"):
        opened.record(make_acquisition(12))


def test_mark_complete(tmp_path):
    rd = new_run(tmp_path / "r")
    rd.record(make_acquisition(0))
    rd.mark_complete("stopped", "protective stop at acquisition 1")
    status = RunDirectory.open(rd.path).status()
    assert status["status"] == "stopped" and status["message"] == "protective stop at acquisition 1"
    assert status["n_completed"] == 1 and status["n_planned"] == N_PLANNED
    rd.mark_complete("complete")
    assert rd.status()["status"] == "complete" and rd.status()["message"] == ""
    with pytest.raises(ValueError):
        rd.mark_complete("done")


# -- kill at a random moment, then resume -------------------------------------------------------------------------
WRITER = """
import sys
sys.path.insert(0, {tests!r})
from test_dataset import make_acquisition
from mapcal.protocol.dataset import RunDirectory
rd = RunDirectory.open({run!r})
for i in rd.missing():
    rd.record(make_acquisition(int(i), rf_shape=(64, 1024)))
"""


def _files(rd):
    return sorted(os.listdir(rd.path / "acquisitions"))


@pytest.mark.slow
def test_sigkill_at_a_random_moment_then_resume(tmp_path):
    n = 150
    rd = RunDirectory.create(tmp_path / "r", config_toml=CONFIG_TOML, config_json=CONFIG_JSON, plan_json={},
                             backend="sim", seed=1, n_planned=n)
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(tests=str(Path(__file__).parent), run=str(rd.path)))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    chooser = random.Random()  # a different moment every run; the asserts hold for any
    for _ in range(3):  # kill, resume in a new process, kill again ...
        before = len(rd.completed())
        proc = subprocess.Popen([sys.executable, str(script)], env=env, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        wanted = before + chooser.randint(1, 4)
        while len(RunDirectory.open(rd.path).completed()) < wanted and proc.poll() is None:
            assert time.monotonic() < deadline, "the writer made no progress"
            time.sleep(0.002)
        time.sleep(chooser.uniform(0, 0.03))  # a random moment: between files, inside a write, before a rename
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        err = proc.stderr.read().decode()
        proc.stderr.close()
        assert proc.returncode in (-signal.SIGKILL, 0), err
        assert proc.returncode == -signal.SIGKILL, "the writer finished before it was killed; test is too slow to kill"

        reopened = RunDirectory.open(rd.path)  # every completed file readable, or open raises
        done = reopened.completed()
        assert done.tolist() == list(range(done.size)), "a gap: the writer writes in index order"
        assert done.size >= wanted
        assert reopened.acquisitions() == [make_acquisition(i, rf_shape=(64, 1024)) for i in done]

    for i in rd.missing():  # continue from completed() in this process
        rd.record(make_acquisition(int(i), rf_shape=(64, 1024)))
    final = RunDirectory.open(rd.path)
    assert final.completed().tolist() == list(range(n)) and final.missing().size == 0
    assert final.acquisitions() == [make_acquisition(i, rf_shape=(64, 1024)) for i in range(n)]
    assert len([f for f in _files(rd) if not f.startswith(".")]) == n
    assert_same_observations(read_observations_csv(final.export_observations()), final.observations())


def test_a_stop_signal_inside_the_npz_writer_is_the_stop_not_a_crash(tmp_path, monkeypatch):
    """A signal (mapcal.cli turns it into KeyboardInterrupt) that lands inside numpy's zip writer reached the run as
    zipfile's "Can't close the ZIP file while there is an open writing handle" ValueError, a traceback and exit 1
    (tests/test_faults.py's SIGHUP, CI 2026-12-22): atomic_save_npz lets the KeyboardInterrupt through, nothing is
    written, and the dropped archive raises nothing later."""
    import zipfile

    from mapcal.fileio import atomic_save_npz

    def interrupted(*args, **kwargs):  # where the CI's signal landed: while zipfile opened a member for writing
        raise KeyboardInterrupt("SIGHUP")

    monkeypatch.setattr(zipfile, "_get_compressor", interrupted)
    with pytest.raises(KeyboardInterrupt, match="SIGHUP"):
        atomic_save_npz(tmp_path / "a.npz", x=np.zeros(3), y=np.ones(2))
    assert list(tmp_path.iterdir()) == []
