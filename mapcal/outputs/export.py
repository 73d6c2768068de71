"""The calibration in other tools' formats: a PLUS device-set fragment, a Slicer/ITK transform file, plain JSON
(``mapcal export``; conventions and their sources in docs/export.md).

Frames. mapcal's image frame is in mm with its origin at the centre of the linear array's element row
(docs/formats.md). PLUS's Image frame is in pixels: (0, 0) is the centre of the first (top-left) pixel of the
MF-oriented image, x along columns, y along rows, z = x × y. PLUS's Probe frame is here the robot's TCP (the robot
is the tracker), so PLUS's ImageToProbe = image_to_tcp · A, where A (:func:`pixel_to_image_mm`) maps pixels to
mapcal image mm: the first pixel's position, the pixel spacing and the orientation's flips.

Slicer works in RAS and reads ITK transform files, which are LPS and hold the resampling transform (from the
parent). mapcal's TCP and image coordinates are taken as RAS in Slicer, so the file holds
LPS(inverse(M)) = F · M⁻¹ · F with F = diag(-1, -1, 1, 1), and Slicer shows M (ToParent) after loading it.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapcal import __version__
from mapcal.errors import InputError

CALIBRATION_FORMAT = "mapcal.calibration/1"
EXPORT_FORMAT = "mapcal.export/1"
ORIENTATIONS = ("MF", "MN", "UF", "UN")
FORMATS = ("plus", "slicer", "json", "plus-sequence")
#: RAS <-> LPS: x and y change sign (the same matrix both ways)
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


# ------------------------------------------------------------------------------------------------ geometry
@dataclass(frozen=True)
class ImageGeometry:
    """A 2-D image in mapcal's image plane (z = 0): ``width`` columns along image x (lateral), ``height`` rows
    along image y (depth); ``spacing_mm`` (column, row) pitch; ``origin_mm`` (x, y) of the centre of the pixel
    with the smallest x and y (the top-left pixel of the MF-oriented image)."""

    width: int
    height: int
    spacing_mm: tuple[float, float]
    origin_mm: tuple[float, float]


def thumbnail_geometry(config) -> ImageGeometry:
    """Where the thumbnail mapcal writes (mapcal.outputs.sequence.thumbnail: column i = linear-array element i, row j =
    samples [j·d, (j+1)·d) of the channel data, d = ``sequence.decimation``) lies in the image plane: columns at
    the element positions (pitch apart, centred on x = 0), row j at the range of its centre sample
    (t0 + (j·d + (d-1)/2)/fs)·c with c the speed of sound the pipeline assumes."""
    from mapcal.medium import speed_of_sound

    acq, lin, d = config.acquisition, config.probe.linear, config.sequence.decimation
    c_mm_s = speed_of_sound(config.medium) * 1e3
    return ImageGeometry(
        width=lin.n_elements, height=-(-acq.n_samples // d),
        spacing_mm=(float(lin.pitch_mm), d / acq.fs_hz * c_mm_s),
        origin_mm=(-(lin.n_elements - 1) / 2 * lin.pitch_mm, (acq.trigger_delay_s + (d - 1) / 2 / acq.fs_hz) * c_mm_s),
    )


def check_orientation(orientation: str) -> str:
    code = str(orientation).upper()
    if code not in ORIENTATIONS:
        raise InputError(f"--orientation must be one of {', '.join(ORIENTATIONS)} (PLUS's UltrasoundImageOrientation of "
                         f"2-D B-mode images), got {orientation!r}")
    return code


def pixel_to_image_mm(geometry: ImageGeometry, orientation: str = "MF") -> np.ndarray:
    """(4, 4) map from PLUS Image pixels (u, v, w) to mapcal image mm. ``orientation`` says where the PLUS image's
    x and y axes point in mapcal's image frame: M = +x (increasing element index), U = -x, F = +y (deeper),
    N = -y. A flipped axis starts at the far edge, so pixel (0, 0) is the image's first pixel either way; z = x × y
    (1 mm per unit: the image lies at z = 0; the unit keeps the matrix invertible)."""
    code = check_orientation(orientation)
    su, sv = (1.0 if code[0] == "M" else -1.0), (1.0 if code[1] == "F" else -1.0)
    (sx, sy), (x0, y0) = geometry.spacing_mm, geometry.origin_mm
    A = np.eye(4)
    A[0, 0], A[1, 1], A[2, 2] = su * sx, sv * sy, su * sv
    A[0, 3] = x0 if su > 0 else x0 + (geometry.width - 1) * sx
    A[1, 3] = y0 if sv > 0 else y0 + (geometry.height - 1) * sy
    return A


def plus_image_to_probe_mm(image_to_tcp, pixel_spacing_mm, image_size_px, orientation="MF", origin_mm=None) -> np.ndarray:
    """PLUS's ImageToProbe (4, 4): PLUS Image pixels -> TCP mm, = image_to_tcp (mm) · :func:`pixel_to_image_mm`.
    ``pixel_spacing_mm`` (sx, sy) or one number; ``image_size_px`` (width, height); ``origin_mm`` (x, y) of the
    MF top-left pixel's centre in mapcal's image frame, by default centred laterally with the first row at the
    probe face: (-(width - 1)/2·sx, 0)."""
    sx, sy = np.broadcast_to(np.asarray(pixel_spacing_mm, float), (2,))
    width, height = (int(v) for v in image_size_px)
    origin = (-(width - 1) / 2 * sx, 0.0) if origin_mm is None else tuple(float(v) for v in origin_mm)
    geometry = ImageGeometry(width, height, (float(sx), float(sy)), origin)
    return np.asarray(image_to_tcp, float) @ pixel_to_image_mm(geometry, orientation)


# --------------------------------------------------------------------------------------------------- PLUS
def _matrix_text(M: np.ndarray, indent: str) -> str:
    """Row-major 4x4 with every float's repr (the shortest text that reads back to the same float64)."""
    return "\n".join(indent + " ".join(repr(float(v)) for v in row) for row in np.asarray(M, float))


def _comment(text: str) -> str:
    return "<!-- " + text.replace("--", "- -") + " -->"


def to_plus_xml(image_to_probe: np.ndarray, *, error_mm: float | None, date: str, notes=()) -> str:
    """A PLUS device-set fragment: ``<CoordinateDefinitions>`` holding ``<Transform From="Image" To="Probe"
    Matrix=… Error=… Date=…/>`` (Matrix row-major, pixels -> mm; Error the residual RMS in mm; Date ISO), with
    ``notes`` (the frame and pixel assumptions) as XML comments."""
    error = "" if error_mm is None else f' Error="{float(error_mm)!r}"'
    lines = ['<?xml version="1.0" encoding="utf-8"?>',
             _comment(f"mapcal {__version__} calibration for PLUS: paste the Transform element into the "
                      "CoordinateDefinitions element of your device set configuration"),
             "<CoordinateDefinitions>"]
    lines += ["  " + _comment(n) for n in notes]
    lines += ['  <Transform From="Image" To="Probe"', '    Matrix="', _matrix_text(image_to_probe, "      ") + '"',
              f'   {error} Date="{date}" />', "</CoordinateDefinitions>", ""]
    return "\n".join(lines)


def plus_notes(geometry: ImageGeometry, orientation: str, source: str) -> list[str]:
    """The assumptions behind a PLUS ImageToProbe, one sentence each (XML comments and the README)."""
    (sx, sy), (x0, y0) = geometry.spacing_mm, geometry.origin_mm
    return [
        f"source: {source}",
        "From Image: PLUS's image frame in pixels; (0, 0) is the centre of the first (top-left) pixel of the "
        "MF-oriented image, x along the columns, y along the rows, z = x cross y.",
        "To Probe: the robot's TCP frame (mm); the robot is the tracker, and its TCP takes the place of the probe's "
        "marker. Reference = the robot's Base frame.",
        f"Image assumed: {geometry.width} x {geometry.height} pixels, pixel spacing {sx!r} mm (columns) x {sy!r} mm "
        f"(rows); the MF top-left pixel centre at x = {x0!r} mm, y = {y0!r} mm, z = 0 in mapcal's image frame "
        "(origin at the centre of the linear array's element row, x along increasing element index, y depth).",
        f"Orientation {orientation}: the image x axis runs along mapcal +x (M) or -x (U), the image y axis along "
        "+y, deeper (F), or -y (N); mapcal takes its +x (increasing element index) as the transducer's marked side.",
        "Matrix maps Image pixels to Probe mm (it holds the pixel spacing); Error is the calibration's residual "
        "RMS in mm; Date the calibration file's date.",
    ]


# ------------------------------------------------------------------------------------------------- Slicer
def itk_file_matrix(to_parent_ras: np.ndarray) -> np.ndarray:
    """The (4, 4) an ITK transform file must hold for Slicer to show ``to_parent_ras`` as the node's ToParent:
    the resampling transform (the inverse) in LPS, F · M⁻¹ · F."""
    return LPS_FROM_RAS @ np.linalg.inv(np.asarray(to_parent_ras, float)) @ LPS_FROM_RAS


def to_itk_transform(to_parent_ras: np.ndarray) -> str:
    """Text of an ITK transform file (.tfm, ``#Insight Transform File V1.0``, AffineTransform_double_3_3: the 3x3
    matrix row-major, then the translation; centre 0) that Slicer loads as ``to_parent_ras``."""
    T = itk_file_matrix(to_parent_ras)
    params = " ".join(repr(float(v)) for v in [*T[:3, :3].ravel(), *T[:3, 3]])
    return ("#Insight Transform File V1.0\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
            f"Parameters: {params}\nFixedParameters: 0 0 0\n")


# ----------------------------------------------------------------------------------------- calibration file
@dataclass(frozen=True)
class Calibration:
    """A calibration file (docs/formats.md "Calibration file"): X (4, 4, mm), the residual RMS (mm, or None),
    its date (ISO, from the file's modification time), and where it came from."""

    image_to_tcp: np.ndarray
    residual_rms_mm: float | None
    date: str
    path: Path
    run_dir: Path | None
    doc: dict


def _rigid(value, source: str) -> np.ndarray:
    try:
        X = np.array(value, dtype=float)
    except (TypeError, ValueError):
        X = None
    if X is None or X.shape != (4, 4) or not np.isfinite(X).all():
        raise InputError(f"{source}: image_to_tcp must be a 4x4 matrix of finite numbers")
    R = X[:3, :3]
    if not np.allclose(X[3], [0, 0, 0, 1]) or np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise InputError(f"{source}: image_to_tcp is not a rigid transform (rotation and translation, last row "
                         "0 0 0 1)")
    return X


def read_calibration(path) -> Calibration:
    """A calibration file, or a run directory's calibration.json; InputError (one line) for a missing file, a
    file that is not JSON or not a mapcal calibration, or a matrix that is not rigid."""
    path = Path(path)
    run_dir = None
    if path.is_dir():
        run_dir, path = path, path / "calibration.json"
        if not path.is_file():
            raise InputError(f"{str(run_dir)!r} has no calibration.json (a run directory before its calibration, or "
                             "not a run): run mapcal report RUN_DIR, or give a calibration file")
    if not path.is_file():
        raise InputError(f"{str(path)!r} does not exist; give a calibration file (mapcal calibrate ... --out F.json) "
                         "or a run directory")
    source = repr(str(path))
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{source} is not a calibration file: not valid JSON ({exc})") from None
    fmt = doc.get("format") if isinstance(doc, dict) else None
    if fmt != CALIBRATION_FORMAT:
        raise InputError(f"{source} is not a mapcal calibration file (format {fmt!r}, expected {CALIBRATION_FORMAT!r})")
    X = _rigid(doc.get("image_to_tcp"), source)
    rms = doc.get("residual_rms_mm")
    if rms is not None and (isinstance(rms, bool) or not isinstance(rms, (int, float)) or not math.isfinite(rms)):
        raise InputError(f"{source}: residual_rms_mm must be a number (mm) or null, got {rms!r}")
    date = _dt.datetime.fromtimestamp(os.stat(path).st_mtime, _dt.timezone.utc).date().isoformat()
    return Calibration(X, None if rms is None else float(rms), date, path, run_dir, doc)
