"""X's covariance with errors a pose group shares (issue 19; docs/estimators.md "Errors a pose group shares"): the
acquisitions of one probe orientation share a localisation bias (how the element faces the arrays), so the
independent-row covariance is too small; the ml estimator inflates it by the pose groups' cluster-robust scatter.
Synthetic tables, a few seconds."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from conftest import inside_95
from mapcal.calibration.estimators import calibrate
from mapcal.calibration.geometry import make_transform
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, simulate
from mapcal.config import CalibrationConfig, NoiseModel

NOISE = NoiseModel(lateral_mm=0.05, axial_mm=0.05, elevation_mm=0.05, range_mm=0.05, midplane_mm=0.05)
X_TRUE = make_transform(Rotation.from_rotvec([-1.2092] * 3).as_matrix(), [10.0, 0.0, 220.0])
SHARED_MM = 0.1  # SD per axis of the bias the acquisitions of one pose group share (twice the rows' own noise)


def _config(inflate: bool) -> CalibrationConfig:
    return CalibrationConfig(noise=NOISE, reject_outliers=False, group_inflation=inflate)


def _table(seed: int, shared_mm: float):
    """27 orientations x 5 points; each group's image positions off by one draw of SD ``shared_mm`` per axis."""
    rng = np.random.default_rng(seed)
    obs, _ = simulate(X_TRUE, grid_rotations(5.0, 3), phantom_offsets_mm(), rng, noise=NOISE)
    bias = rng.normal(scale=shared_mm, size=(obs.pose.max() + 1, 3))
    return dataclasses.replace(obs, image_mm=obs.image_mm + bias[obs.pose])


def test_a_bias_shared_by_each_pose_group_is_covered_with_the_inflation():
    tables = [_table(seed, SHARED_MM) for seed in range(40)]
    inside, with_it = inside_95(tables, _config(True), X_TRUE)
    inside_without, without = inside_95(tables, _config(False), X_TRUE)
    print(f"\ninside the 95 % ellipsoid over 40 tables: {inside:.0%} with the inflation, {inside_without:.0%} without")
    assert 0.85 <= inside <= 1.0, with_it
    assert inside_without <= 0.6, without


def test_independent_rows_are_left_nearly_alone():
    """Without a shared error the inflation adds only the cluster estimate's own noise (27 groups for 9 parameters):
    measured over 20 tables, each axis's SD up by a median factor of 1.05-1.28 and at most 2.35 in one table; it
    never shrinks the covariance and the estimate itself does not change."""
    ratios = []
    for seed in range(20):
        obs = _table(seed, 0.0)
        r0, r1 = calibrate(obs, _config(False), "ml"), calibrate(obs, _config(True), "ml")
        np.testing.assert_array_equal(r0.image_to_tcp, r1.image_to_tcp)
        added = np.linalg.eigvalsh(r1.covariance - r0.covariance)
        assert added.min() >= -1e-12 * np.abs(r0.covariance).max()
        ratios.append(np.sqrt(np.diag(r1.covariance) / np.diag(r0.covariance)))
    ratios = np.array(ratios)
    assert np.median(ratios, axis=0).max() <= 1.35 and ratios.max() <= 2.5, ratios
