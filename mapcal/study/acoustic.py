"""The study's acoustic mode: the rehearsal's geometry, every image measurement from synthesised channel data.

Covers the measurement chain (envs/acoustics.py: delays, spreading, attenuation, directivity, lens profile,
noise, int16 sampling; mapcal/segmentation.py) on the geometric rehearsal's poses (CAD X with a seeded mount
error, the configured steps^3 grid and slab phantom, one midplane row at the centre orientation placed by a
search off by ``simulation.noise.midplane_mm``). Not covered: the arm's motion and encoder errors, the midplane search itself
(its error is drawn), temperature error. Acquisitions without an arrival are dropped, as a run drops them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration.estimators import calibrate
from mapcal.calibration.geometry import make_transform
from mapcal.calibration.observations import Observations
from mapcal.calibration.synthetic import grid_rotations, simulate
from mapcal.config import NoiseModel, StudyConfig, config_from_dict

from .trials import Scorer, _attempt, _bound_row, _truth_noise, split_poses, trial_rngs

ACOUSTIC_METHODS = ("paper", "tsai", "base-aligned", "ml")
#: spread (mm) of the element's image position at each orientation's first point: the protocol turns the probe about
#: the element's estimated position, so it stays near where it was expected, off by the mount error's effect
TARGET_SPREAD_MM = (2.0, 2.0, 0.5)
CHUNK = 64  # acquisitions synthesised and segmented together (bounds memory: 64 x 128 x 2048 int16 = 32 MB)


def _segment_all(image_mm: np.ndarray, axis_in_image: np.ndarray, config, rng):
    """Segmented (lateral, axial, elevation, range, ok, is3d) per acquisition from synthesised channel data."""
    from envs.acoustics import synthesize
    from mapcal.acoustics.segmentation import segment

    parts = []
    for i in range(0, len(image_mm), CHUNK):
        sl = slice(i, i + CHUNK)
        seg = segment(synthesize(image_mm[sl], config, rng, source_axis_in_image=axis_in_image[sl]), config.segmentation)
        parts.append(np.column_stack([seg.lateral_mm, seg.axial_mm, seg.elevation_mm, seg.range_mm, seg.ok, seg.is3d]))
    return np.vstack(parts)


def acoustic_trial(spec: dict, cfg: StudyConfig) -> list[dict]:
    """Calibrate from segmented channel data; score against truth; the bound for Gaussian errors of the size the
    segmentation made here (truth-side RMS per axis)."""
    from envs.scene import random_mount_error
    from mapcal.protocol.plan import layout_offsets_mm

    rng, bound_rng = trial_rngs(spec)
    config = config_from_dict(spec["full_config"], "study config")
    biplane = spec["array"] == "biplane"
    config = config.model_copy(update={
        "acquisition": config.acquisition.model_copy(update={"snr_db": float(spec["snr_db"])}),
        "probe": config.probe.model_copy(update={"biplane": biplane})})
    rig, proto = config.rig, config.protocol
    cad = make_transform(Rotation.from_rotvec(rig.cad_image_to_tcp_rotvec).as_matrix(), rig.cad_image_to_tcp_mm)
    x_true = cad @ random_mount_error(rng, config.simulation)
    reference = Rotation.from_euler("x", 180.0, degrees=True)  # the TCP pointing down, as at home
    offsets = layout_offsets_mm(proto) @ (reference.as_matrix() @ cad[:3, :3]).T
    centre = (proto.steps**3 - 1) // 2  # the reference orientation, where the midplane search runs
    obs0, truth = simulate(x_true, grid_rotations(proto.step_deg, proto.steps), offsets, rng,
                           noise=_truth_noise(config.simulation.noise.midplane_mm), array="linear",
                           reference_rotation=reference, target_image_mm=config.midplane.expected_element_image_mm,
                           target_spread_mm=TARGET_SPREAD_MM, midplane=(centre, 0))
    image_rot = obs0.tcp_to_base_mm[:, :3, :3] @ x_true[:3, :3]  # image axes in Base, per acquisition
    axis = np.asarray(rig.element_axis, float) / np.linalg.norm(rig.element_axis)
    m = _segment_all(truth.image_mm, np.einsum("nji,j->ni", image_rot, axis), config, rng)
    lat, ax, el, rng_mm, ok, is3d = m.T
    ok, is3d = ok > 0, (is3d > 0) & biplane
    image = np.column_stack([lat, np.where(is3d, ax, np.nan), np.where(is3d, el, np.nan)])
    mid = obs0.midplane
    image[mid] = np.column_stack([lat[mid], rng_mm[mid], np.zeros(mid.sum())])  # the midplane row
    obs = Observations.build(obs0.pose, obs0.point, obs0.tcp_pose, image, rng_mm, mid).subset(ok)
    p_true = truth.image_mm[ok]
    err = {"lateral": lat[ok] - p_true[:, 0], "range": rng_mm[ok] - np.hypot(p_true[:, 1], p_true[:, 2])}
    three_d = is3d[ok]
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in err.items()}
    rms3 = {k: float(np.sqrt(np.mean((image[ok][three_d, i] - p_true[three_d, i]) ** 2))) if three_d.any() else rms["range"]
            for i, k in ((1, "axial"), (2, "elevation"))}
    groups = obs0.group_ids().size
    cal, ev = split_poses(rng, groups, groups - groups // 2, groups // 2, keep=centre)
    obs_cal = obs.select_poses(cal)
    sel = np.isin(obs0.pose, ev) & (obs0.point == 0)
    score = Scorer(x_true, truth.element_in_base_mm, obs0.tcp_to_base_mm[sel], truth.image_mm[sel])
    ccfg = config.calibration
    rows = [_attempt(name, lambda name=name: calibrate(obs_cal, ccfg, name).image_to_tcp, score) for name in ACOUSTIC_METHODS]
    floor = cfg.noise_floor_mm
    measured = NoiseModel(lateral_mm=max(rms["lateral"], floor), axial_mm=max(rms3["axial"], floor),
                          elevation_mm=max(rms3["elevation"], floor), range_mm=max(rms["range"], floor),
                          midplane_mm=config.simulation.noise.midplane_mm)
    rows.append(_bound_row(obs_cal, measured, score, bound_rng, cfg.bound_draws))
    extra = {"n_rows": int(len(obs)), "n_3d_rows": int(three_d.sum()), "segmentation_rms_mm": float(np.hypot(rms["lateral"], rms["range"]) / np.sqrt(2))}
    return [{**r, **extra} for r in rows]
