"""X's kinematic consider term (issue 19; docs/estimators.md "The arm's kinematic error"): the arm's DH residual
after its factory calibration is one unknown error for every pose of a run, so the joint ML carries it as consider
parameters from the recorded joint readings. Over DH errors drawn from the prior, the true X must lie inside the reported 95 %
ellipsoid about 95 % of the time with the term, and far less often without it (synthetic tables, a few seconds)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from envs.arm.dh import perturbed_dh
from conftest import inside_95
from mapcal.calibration.estimators import calibrate
from mapcal.calibration.fit import fit_joint
from mapcal.calibration.geometry import make_transform
from mapcal.calibration.observations import Observations
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm, simulate
from mapcal.config import CalibrationConfig, NoiseModel
from mapcal.kinematics import UR5, fk_dh, fk_dh_perturbed

SD = 1e-4  # the sim.toml prior: 0.1 mm, 0.1 mrad
NOISE = NoiseModel(lateral_mm=0.05, axial_mm=0.05, elevation_mm=0.05, range_mm=0.05, midplane_mm=0.05)
X_TRUE = make_transform(Rotation.from_rotvec([-1.2092] * 3).as_matrix(), [10.0, 0.0, 220.0])


def _config(sd: float) -> CalibrationConfig:
    return CalibrationConfig(noise=NOISE.model_copy(update={"kinematic_dh_sd_m": sd, "kinematic_dh_sd_rad": sd}),
                             reject_outliers=False)


def _table(seed: int) -> Observations:
    """27 orientations x 5 points recorded by a UR5 whose DH table is off by a draw from the prior."""
    rng = np.random.default_rng(seed)
    delta = rng.normal(scale=SD, size=(6, 4))
    obs, _ = simulate(X_TRUE, grid_rotations(5.0, 3), phantom_offsets_mm(), rng, noise=NOISE, dh_delta=delta,
                      element_in_base_mm=(450.0, 100.0, 100.0))
    return obs


def test_the_kinematic_term_makes_the_reported_ellipsoid_cover_the_true_x():
    tables = [_table(seed) for seed in range(40)]
    inside, with_term = inside_95(tables, _config(SD), X_TRUE)
    inside_without, without = inside_95(tables, _config(0.0), X_TRUE)
    print(f"\ninside the 95 % ellipsoid over 40 DH draws: {inside:.0%} with the term, {inside_without:.0%} without")
    assert 0.85 <= inside <= 1.0, with_term  # measured 100 % (40/40; 95 %, 38/40, before the pose-group inflation)
    assert inside_without <= 0.6, without  # measured 48 % (38 % before the inflation): the noise-only covariance misses the arm's error


def test_the_term_vanishes_with_a_zero_prior_or_without_joint_readings():
    obs = _table(0)
    bare = Observations(obs.pose, obs.point, obs.tcp_pose, obs.image_mm, obs.range_mm, obs.midplane_flag)
    x0, c0 = X_TRUE, np.array([450.0, 100.0, 100.0])  # the fit's start only: its covariance is taken at its optimum
    cov_zero = fit_joint(obs, _config(0.0).noise, x0, c0)[2]
    cov_bare = fit_joint(bare, _config(SD).noise, x0, c0)[2]
    cov_term = fit_joint(obs, _config(SD).noise, x0, c0)[2]
    np.testing.assert_allclose(cov_zero, cov_bare, rtol=1e-9, atol=0)
    added = np.linalg.eigvalsh(cov_term - cov_zero)
    assert added.min() > -1e-12 * added.max() and np.sqrt(np.diag(cov_term - cov_zero))[3:6].max() > 0.01  # mm


def test_the_perturbed_kinematics_are_the_simulated_arms():
    rng = np.random.default_rng(3)
    q, delta = rng.uniform(-np.pi, np.pi, size=(5, 6)), rng.normal(scale=1e-3, size=(6, 4))
    np.testing.assert_allclose(fk_dh_perturbed(q, "ur5", delta), fk_dh(q + delta[:, 0], perturbed_dh(UR5, delta)),
                               atol=1e-15)
    np.testing.assert_allclose(fk_dh_perturbed(q, "ur5", np.zeros((6, 4))), fk_dh(q, "ur5"), atol=1e-15)


def test_the_joint_readings_survive_the_observations_table(tmp_path):
    """A run's observations.csv keeps q (columns q0-q5): calibrating the table read back with the arm's name gives
    the same covariance, the kinematic term included; read without it, the term is gone."""
    from mapcal.calibration.observations import read_observations_csv, write_observations_csv

    obs = _table(1)
    write_observations_csv(tmp_path / "obs.csv", obs)
    back = read_observations_csv(tmp_path / "obs.csv", robot="ur5")
    np.testing.assert_array_equal(back.q, obs.q)
    cov, cov_back = (calibrate(o, _config(SD), "ml").covariance for o in (obs, back))
    np.testing.assert_allclose(cov_back, cov, rtol=1e-9)
    assert read_observations_csv(tmp_path / "obs.csv").q is None
