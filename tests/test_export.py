"""mapcal export: the PLUS fragment, the Slicer/ITK transform file and JSON read back to 1e-9; the PLUS image
geometry; the sequence file read back with SimpleITK; bad input exits 2 with one line."""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial.transform import Rotation

from mapcal.cli import main
from mapcal.config import Config
from mapcal.protocol.dataset import Acquisition, RunDirectory
from mapcal.outputs.export import (LPS_FROM_RAS, ImageGeometry, itk_file_matrix, pixel_to_image_mm, plus_image_to_probe_mm,
                           thumbnail_geometry)
from mapcal.outputs.sequence import replay_times, thumbnail

RNG = np.random.default_rng(9)


def random_x(rng=RNG) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    X[:3, 3] = rng.uniform(-250, 250, 3)
    return X


@pytest.fixture
def calibration(tmp_path):
    X = random_x()
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"format": "mapcal.calibration/1", "image_to_tcp": X.tolist(), "method": "ml",
                                "n_acquisitions": 300, "n_poses": 126, "element_in_base_mm": [500.0, 0.0, 120.0],
                                "residual_rms_mm": 0.08731294021}))
    return path, X


def export(*args) -> int:
    return main(["export", *map(str, args)])


def parse_plus(path) -> tuple[np.ndarray, dict]:
    root = ET.parse(path).getroot()
    assert root.tag == "CoordinateDefinitions"
    (tf,) = root.findall("Transform")
    return np.array(tf.get("Matrix").split(), dtype=float).reshape(4, 4), tf.attrib


# --------------------------------------------------------------------------------------------------- geometry
def test_thumbnail_geometry_follows_the_probe_and_the_sampling():
    g = thumbnail_geometry(Config())
    assert (g.width, g.height) == (128, 256)  # 128 elements; 2048 samples / 8
    c = 1482.3  # m/s, water at 20 C (Marczak)
    assert g.spacing_mm[0] == 0.3 and g.spacing_mm[1] == pytest.approx(8 / 40e6 * c * 1e3, rel=1e-4)
    assert g.origin_mm[0] == pytest.approx(-127 / 2 * 0.3) and g.origin_mm[1] == pytest.approx(3.5 / 40e6 * c * 1e3, rel=1e-4)


def test_plus_image_to_probe_maps_pixels_to_tcp_mm_in_every_orientation():
    X = random_x()
    g = ImageGeometry(200, 300, (0.2, 0.25), (-19.9, 1.5))
    u, v = 37, 211  # an MF pixel
    p_image = np.array([-19.9 + u * 0.2, 1.5 + v * 0.25, 0.0, 1.0])
    MF = plus_image_to_probe_mm(X, (0.2, 0.25), (200, 300), "MF", (-19.9, 1.5))
    np.testing.assert_allclose(MF @ [u, v, 0, 1], X @ p_image, atol=1e-12)
    same_pixel = {"MF": (u, v), "UF": (199 - u, v), "MN": (u, 299 - v), "UN": (199 - u, 299 - v)}
    for code, (uu, vv) in same_pixel.items():
        A = pixel_to_image_mm(g, code)
        np.testing.assert_allclose(A @ [uu, vv, 0, 1], p_image, atol=1e-12)
        assert np.linalg.det(A[:3, :3]) > 0  # z = x cross y: a right-handed image frame
        first = A @ [0, 0, 0, 1]  # the first pixel is a corner of the image
        assert first[0] in (pytest.approx(-19.9), pytest.approx(-19.9 + 199 * 0.2))
    # default origin: centred laterally, the first row at the probe face
    np.testing.assert_allclose(plus_image_to_probe_mm(np.eye(4), 0.5, (101, 50)) @ [50, 0, 0, 1], [0, 0, 0, 1], atol=1e-12)


# ------------------------------------------------------------------------------------------------------ PLUS
def test_plus_fragment_reads_back_to_1e9(tmp_path, calibration):
    path, X = calibration
    out = tmp_path / "ImageToProbe.xml"
    assert export(path, "--format", "plus", "--out", out) == 0
    M, attrib = parse_plus(out)
    expected = X @ pixel_to_image_mm(thumbnail_geometry(Config()), "MF")
    assert np.abs(M - expected).max() < 1e-9
    assert (attrib["From"], attrib["To"]) == ("Image", "Probe")
    assert float(attrib["Error"]) == 0.08731294021
    import datetime

    assert datetime.date.fromisoformat(attrib["Date"])
    text = out.read_text()
    assert "pixel spacing 0.3 mm (columns) x 0.29647" in text and "TCP" in text and "MF" in text
    # user geometry and orientation
    out2 = tmp_path / "uf.xml"
    assert export(path, "--format", "plus", "--out", out2, "--pixel-spacing-mm", "0.2", "--image-size", "640", "480",
                  "--orientation", "UF") == 0
    M2, _ = parse_plus(out2)
    expected2 = plus_image_to_probe_mm(X, 0.2, (640, 480), "UF", (-639 / 2 * 0.2, 0.0))
    assert np.abs(M2 - expected2).max() < 1e-9
    np.testing.assert_allclose(M2 @ [639, 0, 0, 1], X @ [-63.9, 0, 0, 1], atol=1e-9)  # U: the last column at -x


def test_run_directory_is_accepted(tmp_path, calibration):
    path, X = calibration
    run = tmp_path / "run"
    run.mkdir()
    (run / "calibration.json").write_text(path.read_text())
    out = tmp_path / "x.json"
    assert export(run, "--format", "json", "--out", out) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "mapcal.export/1" and (doc["from"], doc["to"], doc["units"]) == ("image", "tcp", "mm")
    assert np.array_equal(np.array(doc["matrix"]), X)
    assert export(run, "--format", "json", "--out", out, "--image-frame", "plus") == 0
    doc = json.loads(out.read_text())
    assert doc["from"] == "plus_image" and doc["image_size_px"] == [128, 256]
    assert np.abs(np.array(doc["matrix"]) - X @ pixel_to_image_mm(thumbnail_geometry(Config()))).max() < 1e-9


# ---------------------------------------------------------------------------------------------------- Slicer
def test_slicer_transform_reads_back_with_simpleitk(tmp_path, calibration):
    path, X = calibration
    out = tmp_path / "ImageToProbe.tfm"
    assert export(path, "--format", "slicer", "--out", out) == 0
    t = sitk.AffineTransform(sitk.ReadTransform(str(out)))
    stored = np.eye(4)
    stored[:3, :3] = np.array(t.GetMatrix()).reshape(3, 3)
    stored[:3, 3] = t.GetTranslation()
    assert t.GetCenter() == (0.0, 0.0, 0.0)
    assert np.abs(stored - itk_file_matrix(X)).max() < 1e-9
    # what Slicer does on loading: the file is LPS and from the parent; ToParent (RAS) = inverse(RAS(file))
    to_parent = np.linalg.inv(LPS_FROM_RAS @ stored @ LPS_FROM_RAS)
    assert np.abs(to_parent - X).max() < 1e-9
    # ITK's own point mapping agrees: the file maps a Probe (LPS) point to the image (LPS) point that lands on it
    p_image = np.array([3.0, 41.0, -0.5])
    p_tcp = (X @ np.append(p_image, 1))[:3]
    lps = np.array([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(np.array(t.TransformPoint((p_tcp * lps).tolist())) * lps, p_image, atol=1e-9)
    # the PLUS image frame (pixels) on request
    assert export(path, "--format", "slicer", "--out", out, "--image-frame", "plus") == 0
    t = sitk.AffineTransform(sitk.ReadTransform(str(out)))
    stored[:3, :3], stored[:3, 3] = np.array(t.GetMatrix()).reshape(3, 3), t.GetTranslation()
    expected = X @ pixel_to_image_mm(thumbnail_geometry(Config()))
    assert np.abs(np.linalg.inv(LPS_FROM_RAS @ stored @ LPS_FROM_RAS) - expected).max() < 1e-9


# ------------------------------------------------------------------------------------------------ bad input
def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_bad_input_exits_2_with_one_line(tmp_path, calibration, capsys):
    path, X = calibration
    capsys.readouterr()
    not_json = tmp_path / "bad.json"
    not_json.write_text("{nope")
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": "mapcal.run/1"}))
    skew = tmp_path / "skew.json"
    Y = X.copy()
    Y[0, 0] += 0.1
    skew.write_text(json.dumps({"format": "mapcal.calibration/1", "image_to_tcp": Y.tolist(), "residual_rms_mm": 0.1}))
    (tmp_path / "empty_run").mkdir()
    cases = [
        ([tmp_path / "missing.json", "--format", "plus"], "does not exist"),
        ([not_json, "--format", "plus"], "not valid JSON"),
        ([other, "--format", "plus"], "is not a mapcal calibration file"),
        ([skew, "--format", "slicer"], "not a rigid transform"),
        ([tmp_path / "empty_run", "--format", "json"], "has no calibration.json"),
        ([path, "--format", "vtk"], "unknown --format 'vtk'"),
        ([path], "give --format"),
        ([path, "--format", "plus", "--orientation", "FM"], "--orientation must be one of MF, MN, UF, UN"),
        ([path, "--format", "plus", "--pixel-spacing-mm", "0"], "--pixel-spacing-mm takes 1 or 2 number(s) in (0, 10]"),
        ([path, "--format", "plus", "--pixel-spacing-mm", "abc"], "--pixel-spacing-mm"),
        ([path, "--format", "plus", "--pixel-spacing-mm", "0.1", "0.2", "0.3"], "got 3"),
        ([path, "--format", "plus", "--image-size", "0", "480"], "--image-size takes 2 integer(s) in [1, 65535]"),
        ([path, "--format", "plus", "--image-size", "64.5", "480"], "--image-size"),
        ([path, "--format", "plus", "--image-origin-mm", "nan", "0"], "--image-origin-mm"),
        ([path, "--format", "slicer", "--out", tmp_path / "x.h5"], "writes a .tfm or .txt file"),
        ([path, "--format", "json", "--image-frame", "lps"], "--image-frame must be mapcal"),
        ([path, "--format", "plus-sequence"], "needs a run directory"),
    ]
    for args, message in cases:
        assert export(*args) == 2, args
        line = one_error_line(capsys)
        assert message in line, (args, line)
    assert not (tmp_path / "x.h5").exists()


# ------------------------------------------------------------------------------------------- sequence file
def synthetic_run(tmp_path, n=7, calibrated=True):
    """A run directory with n acquisitions: thumbnails, one without (but with channel data), one with neither,
    one that found no element, and a clock that restarts (a resumed session)."""
    config = Config()
    g = thumbnail_geometry(config)
    run = RunDirectory.create(tmp_path / "run", config_toml="", config_json=config.model_dump(mode="json"),
                              plan_json={"n_acquisitions": n}, backend="sim", seed=0)
    rng = np.random.default_rng(3)
    times = [10.0, 10.5, 11.0, 11.5, 0.2, 0.7, 1.2][:n]
    expected = []
    for i in range(n):
        pose = np.concatenate([rng.uniform(0.3, 0.6, 3), Rotation.random(random_state=rng).as_rotvec()])
        thumb = rng.integers(0, 256, (g.height, g.width), dtype=np.uint8) if i not in (2, 3) else None
        rf = (rng.normal(0, 300, (128, 2048))).astype(np.int16) if i == 2 else None
        ok = i != 5
        acq = Acquisition(index=i, group=i // 3, point=i % 3, tcp_pose=pose, q=np.zeros(6),
                          image_mm=np.array([1.0, 30.0, 0.0]) if ok else np.full(3, np.nan), range_mm=30.0 if ok else np.nan,
                          amplitude=1.0, snr_db=20.0, ok=ok, time_s=times[i], rf=rf, thumbnail=thumb)
        run.record(acq)
        expected.append(thumbnail(rf, 8, config.sequence.range_db) if rf is not None else thumb)
    X = random_x(rng)
    if calibrated:
        run.write_json("calibration.json", {"format": "mapcal.calibration/1", "image_to_tcp": X.tolist(),
                                            "residual_rms_mm": 0.05})
    return run, X, expected


def frame_matrix(img, k, name) -> np.ndarray:
    return np.array(img.GetMetaData(f"Seq_Frame{k:04d}_{name}Transform").split(), dtype=float).reshape(4, 4)


def test_sequence_file_reads_back_with_simpleitk(tmp_path):
    from mapcal.calibration.geometry import pose_to_transform

    run, X, expected = synthetic_run(tmp_path)
    assert export(run.path, "--format", "plus-sequence") == 0
    img = sitk.ReadImage(str(run.path / "run.mha"))
    assert img.GetSize() == (128, 256, 7) and img.GetSpacing() == (1.0, 1.0, 1.0)
    assert img.GetMetaData("UltrasoundImageOrientation") == "MF" and img.GetMetaData("UltrasoundImageType") == "BRIGHTNESS"
    pixels = sitk.GetArrayFromImage(img)
    image_to_probe = X @ pixel_to_image_mm(thumbnail_geometry(Config()))
    acqs = run.acquisitions(rf=False)
    for k, acq in enumerate(acqs):
        probe = frame_matrix(img, k, "ProbeToReference")
        assert np.abs(probe - pose_to_transform(np.array(acq.tcp_pose))).max() < 1e-9
        assert np.abs(frame_matrix(img, k, "ImageToProbe") - image_to_probe).max() < 1e-9
        assert np.abs(frame_matrix(img, k, "ImageToReference") - probe @ image_to_probe).max() < 1e-9
        assert img.GetMetaData(f"Seq_Frame{k:04d}_ProbeToReferenceTransformStatus") == "OK"
        has_image = expected[k] is not None
        assert img.GetMetaData(f"Seq_Frame{k:04d}_ImageStatus") == ("OK" if has_image else "INVALID")
        assert img.GetMetaData(f"Seq_Frame{k:04d}_ElementStatus") == ("OK" if acq.ok else "INVALID")
        assert np.array_equal(pixels[k], expected[k] if has_image else np.zeros((256, 128), np.uint8))
    stamps = [float(img.GetMetaData(f"Seq_Frame{k:04d}_Timestamp")) for k in range(7)]
    assert stamps[:4] == [0.0, 0.5, 1.0, 1.5] and np.all(np.diff(stamps) > 0.002)  # the restarted clock follows on
    np.testing.assert_allclose(np.diff(stamps)[4:], 0.5)


def test_sequence_orientation_flips_the_pixels_not_the_geometry(tmp_path):
    run, X, expected = synthetic_run(tmp_path, n=2)
    out = tmp_path / "un.mha"
    assert export(run.path, "--format", "plus-sequence", "--orientation", "UN", "--out", out) == 0
    img = sitk.ReadImage(str(out))
    flipped = sitk.GetArrayFromImage(img)[0]
    assert np.array_equal(flipped, expected[0][::-1, ::-1])
    M = frame_matrix(img, 0, "ImageToProbe")
    # the same stored thumbnail pixel (row 10, column 20) lands on the same TCP point either way
    MF = X @ pixel_to_image_mm(thumbnail_geometry(Config()))
    np.testing.assert_allclose(M @ [127 - 20, 255 - 10, 0, 1], MF @ [20, 10, 0, 1], atol=1e-9)


def test_uncalibrated_run_has_no_image_to_probe(tmp_path):
    run, _, _ = synthetic_run(tmp_path, n=3, calibrated=False)
    assert export(run.path, "--format", "plus-sequence", "--out", tmp_path / "s.mha") == 0
    img = sitk.ReadImage(str(tmp_path / "s.mha"))
    assert img.GetSize()[2] == 3 and not img.HasMetaDataKey("Seq_Frame0000_ImageToProbeTransform")


def test_replay_times():
    assert replay_times([5.0, 5.0, 6.0]).tolist() == [0.0, 1.0, 2.0]  # a repeated stamp: one median step later
    assert replay_times([1.0, 2.0, 0.0, 1.0]).tolist() == [0.0, 1.0, 2.0, 3.0]
