"""What the recording draws that is not the rig: channel-data images, arrival positions, the arrays' fields of
view in the image frame."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


# ------------------------------------------------------------------------------------------------ helpers
def _rgba(c) -> np.ndarray:
    return (np.clip(np.asarray(c, float), 0, 1) * 255).round().astype(np.uint8)


def envelope_image(rf: np.ndarray, decimation: int, range_db: float) -> np.ndarray:
    """(n_elements, ceil(n_samples / decimation)) uint8 of one array's channel data: the maximum of |rf| over
    each block of ``decimation`` samples, in dB below full scale (int16: 32767; float: the data's peak),
    ``range_db`` below it black."""
    rf = np.asarray(rf)
    n_el, n_s = rf.shape
    pad = (-n_s) % decimation
    if rf.dtype == np.int16:
        key = (rf.shape, decimation)
        if key not in _SCRATCH:  # reused work arrays: this runs for every acquisition of both arrays
            _SCRATCH[key] = (np.zeros((n_el, n_s + pad), np.int16), np.empty((n_el, (n_s + pad) // decimation), np.uint16))
        work, block = _SCRATCH[key]
        np.abs(rf, out=work[:, :n_s])
        mag = work.view(np.uint16)  # |-32768| wraps to 32768 as uint16
    else:
        mag = np.abs(rf.astype(np.float32))
        if pad:
            mag = np.concatenate([mag, np.zeros((n_el, pad), mag.dtype)], axis=1)
        block = np.empty((n_el, mag.shape[1] // decimation), np.float32)
    np.copyto(block, mag[:, 0::decimation])
    for k in range(1, decimation):  # strided maxima: much faster than a reduction over a short last axis
        np.maximum(block, mag[:, k::decimation], out=block)
    if rf.dtype == np.int16:
        return _db_table(range_db)[block]
    full = float(block.max()) or 1.0
    with np.errstate(divide="ignore"):
        db = 20 * np.log10(block / full)
    return (np.clip(1 + db / range_db, 0, 1) * 255).astype(np.uint8)


_SCRATCH: dict = {}
_TABLES: dict[float, np.ndarray] = {}


def _db_table(range_db: float) -> np.ndarray:
    """uint8 grey level of every |int16| value 0..32768 (dB below 32767, ``range_db`` below it black)."""
    table = _TABLES.get(range_db)
    if table is None:
        with np.errstate(divide="ignore"):
            db = 20 * np.log10(np.arange(65536) / 32767.0)
        table = (np.clip(1 + db / range_db, 0, 1) * 255).astype(np.uint8)
        _TABLES[range_db] = table
    return table


def arrival_samples(distance_mm: np.ndarray, sos_m_s: float, t0_s: float, fs_hz: float) -> np.ndarray:
    """Sample index (float) of each one-way path ``distance_mm`` (any shape): (d / c - t0) fs."""
    return (np.asarray(distance_mm, float) / (sos_m_s * 1e3) - t0_s) * fs_hz


# ----------------------------------------------------------------------------------------- image geometry
def image_overlays(config) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Field-of-view outlines (list of (k, 3) strips, mm, image frame) and element centres (n, 3) mm of both
    arrays: the linear array's image plane (z = 0) to the full sampled depth, the convex array's sector."""
    from mapcal.medium import speed_of_sound
    from mapcal.probe import arrays

    acq = config.acquisition
    depth = (acq.trigger_delay_s + acq.n_samples / acq.fs_hz) * speed_of_sound(config.medium) * 1e3
    lin, cvx = arrays(config.probe)
    half = (lin.positions_mm[:, 0].max() - lin.positions_mm[:, 0].min() + lin.element_width_mm) / 2
    plane = np.array([[-half, 0, 0], [half, 0, 0], [half, depth, 0], [-half, depth, 0], [-half, 0, 0]])
    c = config.probe.convex
    phi = np.linspace(-1, 1, 33) * ((c.n_elements - 1) / 2 * c.pitch_mm / c.radius_mm)
    rot = Rotation.from_rotvec(np.deg2rad(c.rotation_deg)).as_matrix()
    normals = np.stack([np.zeros_like(phi), np.cos(phi), np.sin(phi)], axis=1) @ rot.T
    centre = np.asarray(c.centre_mm, float)
    inner, outer = centre + c.radius_mm * normals, centre + (c.radius_mm + depth) * normals
    sector = np.concatenate([inner, outer[::-1], inner[:1]])
    return {"linear": ([plane], lin.positions_mm), "convex": ([sector], cvx.positions_mm)}


def _image_transform(rr, image_to_tcp_mm: np.ndarray):
    """Transform3D of the image frame (mm) in the TCP frame (m): X's rotation, translation in m, scale 1e-3."""
    X = np.asarray(image_to_tcp_mm, float)
    return rr.Transform3D(translation=X[:3, 3] * 1e-3, mat3x3=X[:3, :3], scale=1e-3)
