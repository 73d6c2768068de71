"""A run as a PLUS sequence file (``run.mha``, a MetaImage with PLUS's per-frame fields; docs/export.md), which
fCal and 3D Slicer (Sequences) replay: one frame per acquisition, in index order.

Frame image: the linear array's thumbnail (:func:`thumbnail`: element × range, uint8), which every acquisition
file keeps (``sequence.thumbnails``) or which is made from its channel data (``backend.save_raw``). Per frame:
``ProbeToReferenceTransform`` (the TCP in the robot's Base frame, mm), ``ImageToProbeTransform`` and
``ImageToReferenceTransform`` (PLUS's Image frame in pixels; only once the run has a calibration), each with its
``...TransformStatus``, ``Timestamp`` and ``UnfilteredTimestamp`` (s since the first acquisition),
``ImageStatus`` (INVALID where the acquisition kept no image), ``FrameNumber`` (the acquisition index) and
``ElementStatus`` (mapcal's own field: OK where segmentation found the element, else INVALID).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from mapcal.calibration.geometry import pose_to_transform
from mapcal.errors import InputError
from mapcal.outputs.export import check_orientation, pixel_to_image_mm, read_calibration, thumbnail_geometry
from mapcal.fileio import atomic_write_bytes

MIN_FRAME_STEP_S = 0.002  # Slicer keys frames by their time stamp to 3 decimals


def thumbnail(rf: np.ndarray, decimation: int, range_db: float) -> np.ndarray:
    """(ceil(n_samples / decimation), n_elements) uint8 image of one array's channel data ``rf`` (n_elements,
    n_samples): column i = element i, row j = the maximum of |rf| over samples [j·d, (j+1)·d), in dB below full
    scale (``range_db`` below is black; mapcal.outputs.recording.envelope_image). Rows run with range, columns with the
    lateral position, so the element's arrival curve has its apex at its lateral position and range."""
    from mapcal.outputs.recording import envelope_image

    return np.ascontiguousarray(envelope_image(rf, decimation, range_db).T)


def transform_text(M: np.ndarray) -> str:
    """A 4x4 as PLUS writes it: 16 numbers, row-major (each float's repr: exact on reading back)."""
    return " ".join(repr(float(v)) for v in np.asarray(M, float).ravel())


def replay_times(time_s) -> np.ndarray:
    """Frame time stamps (s) from the first acquisition, index order, each at least MIN_FRAME_STEP_S after the
    one before: where the clock goes back (a resumed simulated run restarts its clock) the rest of the frames
    is shifted to follow one median step later."""
    t = np.asarray(time_s, float) - float(time_s[0]) if len(time_s) else np.zeros(0)
    steps = np.diff(t)
    step = float(np.median(steps[steps > 0])) if (steps > 0).any() else 1.0
    for k in range(1, len(t)):
        if t[k] < t[k - 1] + MIN_FRAME_STEP_S:
            t[k:] += t[k - 1] + max(step, MIN_FRAME_STEP_S) - t[k]
    return np.round(t, 6)


def metaimage_header(width: int, height: int, frame_fields: list[list[tuple[str, str]]], *,
                     compressed_size: int | None = None) -> str:
    """The header of a PLUS sequence metafile of uint8 frames (width × height, ElementSpacing 1: pixels, the
    images MF-oriented), with ``frame_fields[k]`` as ``Seq_Frame%04d_<name> = <value>``; ElementDataFile last."""
    lines = ["ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
             "BinaryDataByteOrderMSB = False", "CenterOfRotation = 0 0 0",
             f"CompressedData = {'True' if compressed_size is not None else 'False'}"]
    if compressed_size is not None:
        lines.append(f"CompressedDataSize = {compressed_size}")
    lines += [f"DimSize = {width} {height} {len(frame_fields)}", "ElementNumberOfChannels = 1",
              "ElementSpacing = 1 1 1", "ElementType = MET_UCHAR", "Kinds = domain domain list", "Offset = 0 0 0",
              "TransformMatrix = 1 0 0 0 1 0 0 0 1", "UltrasoundImageOrientation = MF",
              "UltrasoundImageType = BRIGHTNESS"]
    for k, fields in enumerate(frame_fields):
        lines += [f"Seq_Frame{k:04d}_{name} = {value}" for name, value in fields]
    lines.append("ElementDataFile = LOCAL")
    return "\n".join(lines) + "\n"


def write_sequence_mha(path, images: np.ndarray, frame_fields: list[list[tuple[str, str]]], *,
                       compress: bool = True) -> int:
    """Write ``images`` (n_frames, height, width) uint8, MF-oriented, and their frame fields as one .mha file,
    atomically; returns its size in bytes."""
    images = np.ascontiguousarray(images, dtype=np.uint8)
    if images.ndim != 3 or images.shape[0] != len(frame_fields) or images.shape[0] == 0:
        raise ValueError(f"images must be (n_frames, height, width) with one field list per frame, got {images.shape} "
                         f"and {len(frame_fields)}")
    data = images.tobytes()
    if compress:
        data = zlib.compress(data, 1)  # the noise in the thumbnails barely compresses further at higher levels
    header = metaimage_header(images.shape[2], images.shape[1], frame_fields,
                              compressed_size=len(data) if compress else None)
    blob = header.encode("ascii") + data
    atomic_write_bytes(path, blob)
    return len(blob)


def run_frames(run, config, orientation: str = "MF"):
    """The sequence of a run directory: (images (n, H, W) uint8 MF-oriented, frame fields, number of frames with
    an image). ``orientation`` as in mapcal.outputs.export.pixel_to_image_mm: the thumbnails are flipped to PLUS's MF
    image and ImageToProbe follows."""
    geometry = thumbnail_geometry(config)
    code = check_orientation(orientation)
    cal = read_calibration(run.path) if (run.path / "calibration.json").is_file() else None
    image_to_probe = None if cal is None else cal.image_to_tcp @ pixel_to_image_mm(geometry, code)
    acqs = run.acquisitions(rf=False)
    if not acqs:
        raise InputError(f"run {str(run.path)!r} has no acquisition yet: there is no sequence to write")
    images = np.zeros((len(acqs), geometry.height, geometry.width), np.uint8)
    times = replay_times([a.time_s for a in acqs])
    fields, n_images = [], 0
    for k, acq in enumerate(acqs):
        img = acq.thumbnail
        if img is None:
            rf = run.load(acq.index, rf=True).rf  # a run with backend.save_raw keeps the channel data
            if rf is not None:
                img = thumbnail(rf, config.sequence.decimation, config.sequence.range_db)
        if img is not None:
            if img.shape != images.shape[1:]:
                raise InputError(f"acquisition {acq.index}'s thumbnail is {img.shape[1]} x {img.shape[0]} pixels, not "
                                 f"{geometry.width} x {geometry.height} as the run's config says")
            img = img[:, ::-1] if code[0] == "U" else img  # PLUS's Image x runs to the marked side (-x for U)
            images[k] = img[::-1] if code[1] == "N" else img
            n_images += 1
        probe_to_reference = pose_to_transform(np.array(acq.tcp_pose))  # TCP in Base, mm (a writable copy for scipy)
        f = [("FrameNumber", str(acq.index)),
             ("ProbeToReferenceTransform", transform_text(probe_to_reference)), ("ProbeToReferenceTransformStatus", "OK")]
        if image_to_probe is not None:
            f += [("ImageToProbeTransform", transform_text(image_to_probe)), ("ImageToProbeTransformStatus", "OK"),
                  ("ImageToReferenceTransform", transform_text(probe_to_reference @ image_to_probe)),
                  ("ImageToReferenceTransformStatus", "OK")]
        f += [("Timestamp", repr(float(times[k]))), ("UnfilteredTimestamp", repr(float(times[k]))),
              ("ImageStatus", "OK" if img is not None else "INVALID"), ("ElementStatus", "OK" if acq.ok else "INVALID")]
        fields.append(f)
    return images, fields, n_images


def write_run_sequence(run, config, path=None, *, orientation: str = "MF") -> dict:
    """Write the run's sequence file (default ``run.mha`` in the run directory); returns path, frames, frames
    with an image, whether it holds the calibration, and the size in bytes."""
    path = Path(path) if path is not None else run.path / "run.mha"
    images, fields, n_images = run_frames(run, config, orientation)
    size = write_sequence_mha(path, images, fields, compress=config.sequence.compress)
    calibrated = any(name == "ImageToProbeTransform" for name, _ in fields[0])
    return {"path": path, "n_frames": len(fields), "n_images": n_images, "calibrated": calibrated, "bytes": size}
