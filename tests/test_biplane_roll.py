"""The second array's placement as a consider term (issue 19; docs/estimators.md "The probe's second array"): a
roll of the convex array in the probe head turns every bi-plane (3-D) position about the image lateral axis by one
unknown angle, which more acquisitions do not average away. Over rolls drawn from the prior the true X must lie
inside the reported 95 % ellipsoid about 95 % of the time with the term, and far less often without it
(synthetic tables, a few seconds)."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from conftest import inside_95
from mapcal.calibration.estimators import calibrate
from mapcal.calibration.geometry import make_transform
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, simulate
from mapcal.config import CalibrationConfig, NoiseModel

SD_DEG = 0.2  # large beside the noise's share of X's rotation SD (~0.05 deg here): the roll dominates
NOISE = NoiseModel(lateral_mm=0.05, axial_mm=0.05, elevation_mm=0.05, range_mm=0.05, midplane_mm=0.05)
X_TRUE = make_transform(Rotation.from_rotvec([-1.2092] * 3).as_matrix(), [10.0, 0.0, 220.0])


def _config(sd_deg: float) -> CalibrationConfig:
    return CalibrationConfig(noise=NOISE.model_copy(update={"biplane_roll_sd_deg": sd_deg}), reject_outliers=False)


def _table(seed: int):
    """27 orientations x 5 points, one midplane row per group, every bi-plane row's (axial, elevation) turned about
    the lateral axis by one roll drawn from the prior."""
    rng = np.random.default_rng(seed)
    obs, _ = simulate(X_TRUE, grid_rotations(5.0, 3), phantom_offsets_mm(), rng, noise=NOISE)
    roll = np.deg2rad(rng.normal(scale=SD_DEG))
    image = obs.image_mm.copy()
    threed = obs.full & ~obs.midplane
    y, z = image[threed, 1].copy(), image[threed, 2].copy()
    image[threed, 1], image[threed, 2] = y - roll * z, z + roll * y
    return dataclasses.replace(obs, image_mm=image)


def test_the_roll_term_makes_the_reported_ellipsoid_cover_the_true_x():
    tables = [_table(seed) for seed in range(40)]
    inside, with_term = inside_95(tables, _config(SD_DEG), X_TRUE)
    inside_without, without = inside_95(tables, _config(0.0), X_TRUE)
    print(f"\ninside the 95 % ellipsoid over 40 roll draws: {inside:.0%} with the term, {inside_without:.0%} without")
    assert 0.85 <= inside <= 1.0, with_term  # measured 92 % (37/40; 88 % before the pose-group inflation)
    assert inside_without <= 0.6, without  # measured 42 % (40 % before the inflation): the noise-only covariance misses the common roll


def test_the_term_adds_variance_to_the_rotation_about_the_lateral_axis_only_where_there_are_3d_rows():
    obs = _table(0)
    base = calibrate(obs, _config(0.0), "ml").covariance
    term = calibrate(obs, _config(SD_DEG), "ml").covariance
    added = np.linalg.eigvalsh(term - base)
    assert added.min() > -1e-9 * added.max() and added.max() > 0
    linear, _ = simulate(X_TRUE, grid_rotations(5.0, 3), phantom_offsets_mm(), np.random.default_rng(0), noise=NOISE,
                         array="linear", midplane=(0, 0))
    assert not (linear.full & ~linear.midplane).any()  # linear-array rows and one midplane row: no 3-D row
    a = calibrate(linear, _config(0.0), "ml").covariance
    b = calibrate(linear, _config(SD_DEG), "ml").covariance
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
