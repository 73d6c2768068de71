"""Simulated UR5 (envs/arm/): IK, UR-like motion profiles, protective stop, readback errors, determinism."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from envs.arm import (  # noqa: E402
    MOVEL_ANGULAR_PER_LINEAR,
    MotionLimitError,
    ProtectiveStop,
    SimulatedArm,
    UnreachableError,
    trapezoid,
)
from mapcal.kinematics import fk_dh  # noqa: E402
from envs.scene import build_scene  # noqa: E402
from mapcal.calibration.geometry import pose_to_transform, pose_to_transform_m, rotation_angle_deg, transform_m_to_pose, transform_to_pose  # noqa: E402
from mapcal.calibration.synthetic import grid_rotations  # noqa: E402
from mapcal.config import Config, SimulationConfig  # noqa: E402
from mapcal.errors import InputError  # noqa: E402

EXACT = SimulationConfig(robot_repeatability_mm=0.0, encoder_noise_rad=0.0, dh_error_m=0.0, dh_error_rad=0.0)


def make_arm(seed=0, **sim):
    cfg = Config(simulation=EXACT.model_copy(update=sim))
    return SimulatedArm(build_scene(cfg), cfg, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def arm():
    return make_arm()


def protocol_poses(arm):
    """The 125 protocol TCP poses: the image frame at home turned about its own x, y, z axes (−10…10°)."""
    X = arm.scene.cad_image_to_tcp_mm
    image_home = pose_to_transform(arm.forward_kinematics(arm.scene.home_q)) @ X
    rots = grid_rotations().as_matrix()
    image = np.repeat(image_home[None], len(rots), axis=0)
    image[:, :3, :3] = image_home[:3, :3] @ rots
    return transform_to_pose(image @ np.linalg.inv(X))


def pose_error(pose_a, pose_b):
    """(translation m, rotation rad) between two ur_rtde poses."""
    A, B = pose_to_transform_m(pose_a), pose_to_transform_m(pose_b)
    return np.linalg.norm(A[:3, 3] - B[:3, 3]), np.radians(rotation_angle_deg(A[:3, :3], B[:3, :3]))


def ik_error(arm, q, pose):
    return pose_error(arm.forward_kinematics(q), pose)


# ------------------------------------------------------------------------------------------------------ IK
def test_ik_random_reachable_poses(arm):
    rng = np.random.default_rng(1)
    home = np.asarray(arm.scene.home_q)
    for _ in range(30):
        pose = arm.forward_kinematics(home + rng.uniform(-0.6, 0.6, 6))
        q = arm.inverse_kinematics(pose, home)
        ep, er = ik_error(arm, q, pose)
        assert ep < 1e-9 and er < 1e-9


def test_ik_all_protocol_poses_nearest_branch_and_collision_free(arm):
    poses = protocol_poses(arm)
    checks = arm.check_poses(poses)
    assert len(checks) == 125
    for c, pose in zip(checks, poses):
        assert c.reachable, c.reason
        ep, er = ik_error(arm, c.q, pose)
        assert ep < 1e-9 and er < 1e-9
        assert np.abs(c.q - arm.scene.home_q).max() < 0.6  # seeded from home: the same arm configuration
        assert c.ok, c.reason


def test_unreachable_pose_raises(arm):
    pose = arm.get_actual_tcp_pose().copy()
    pose[0] += 1.2  # 1.2 m further out: beyond the UR5's 850 mm reach
    with pytest.raises(UnreachableError, match="unreachable") as exc:
        arm.inverse_kinematics(pose)
    assert isinstance(exc.value, InputError)
    with pytest.raises(UnreachableError):
        arm.move_l(pose)
    check = arm.check_poses(pose[None])[0]
    assert not check.reachable and not check.ok


def test_check_poses_finds_contact_at_target(arm):
    pose = arm.get_actual_tcp_pose().copy()
    pose[0] -= 0.19  # probe shaft inside the tank's -x wall
    check = arm.check_poses(pose[None])[0]
    assert check.reachable and not check.ok
    assert any("tank_wall_nx" in a + b for a, b in check.collisions)


# --------------------------------------------------------------------------------------------------- motions
def test_move_j_reaches_target_and_respects_profile():
    arm = make_arm()
    home = np.asarray(arm.scene.home_q)
    target = home + np.array([0.3, -0.2, 0.1, 0.2, -0.3, 0.5])
    t0 = arm.sim_time_s
    mo = arm.move_j(target, speed=0.8, acceleration=1.4)
    assert arm.sim_time_s - t0 == pytest.approx(mo.t[-1], abs=1e-12)
    assert arm.sim_time_s - t0 == pytest.approx(mo.duration_s + arm.sim.settle_time_s, abs=arm.dt)
    assert np.abs(arm.get_actual_q() - target).max() < np.radians(0.001)
    ep, er = pose_error(arm.true_tcp_pose(), arm.forward_kinematics(target))
    assert ep < 1e-4 and np.degrees(er) < 0.01
    # synchronised trapezoid: the longest-travel joint runs at the speed limit of the profile
    assert np.abs(mo.qd).max() == pytest.approx(0.8, rel=1e-9)
    assert np.abs(mo.qdd).max() <= 1.4 * (1 + 1e-9)
    finite = np.diff(mo.q[: mo.n_move], axis=0) / arm.dt
    assert np.abs(finite).max() <= 0.8 * (1 + 1e-6)
    actual = np.diff(mo.q_actual, axis=0) / arm.dt  # the physical arm follows the profile
    assert np.abs(actual).max() <= 0.8 * 1.02
    ratio = (mo.q[: mo.n_move] - home) / (target - home)  # every joint on the same normalised profile
    assert np.allclose(ratio, ratio[:, :1], atol=1e-12)


def test_move_l_reaches_target_straight_line_and_respects_profile():
    arm = make_arm()
    poses = protocol_poses(arm)
    for pose in (poses[0], poses[62], poses[124]):
        mo = arm.move_l(pose, speed=0.25, acceleration=1.2)
        ep, er = pose_error(arm.true_tcp_pose(), pose)
        assert ep < 1e-4 and np.degrees(er) < 0.01
        ep, er = pose_error(arm.get_actual_tcp_pose(), pose)
        assert ep < 1e-4 and np.degrees(er) < 0.01
        # the commanded TCP path: straight, within the tool speed / acceleration (and 4x for the rotation)
        T = fk_dh(mo.q[: mo.n_move], arm.dh) @ arm.scene.tcp_in_flange
        p = T[:, :3, 3]
        start, end = p[0], pose_to_transform_m(pose)[:3, 3]
        axis = (end - start) / np.linalg.norm(end - start)
        off_line = np.linalg.norm(np.cross(p - start, axis), axis=1)
        assert off_line.max() < 2e-6
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / arm.dt
        assert v.max() <= 0.25 * (1 + 1e-3)
        acc = np.abs(np.diff(v)) / arm.dt
        assert acc.max() <= 1.2 * 1.05
        dR = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
        w = np.radians(rotation_angle_deg(np.eye(3), dR)) / arm.dt
        assert w.max() <= MOVEL_ANGULAR_PER_LINEAR * 0.25 * (1 + 1e-3)
        assert np.abs(mo.qd).max() <= np.pi
    # a pure rotation runs the orientation trapezoid: 4 rad/s and 4.8 rad/s² for the defaults
    T = pose_to_transform_m(arm.get_actual_tcp_pose())
    Rz = pose_to_transform_m([0, 0, 0, 0, 0, np.radians(40)])
    target = transform_m_to_pose(T @ Rz)
    mo = arm.move_l(target)
    assert mo.duration_s == pytest.approx(trapezoid(np.radians(40), 1.0, 4.8)[0], abs=arm.dt)
    assert pose_error(arm.true_tcp_pose(), target)[0] < 1e-4


def test_speed_limits_refused():
    arm = make_arm()
    with pytest.raises(MotionLimitError, match="speed"):
        arm.move_j(arm.scene.home_q, speed=4.0)
    with pytest.raises(MotionLimitError, match="acceleration"):
        arm.move_j(arm.scene.home_q, acceleration=50.0)
    with pytest.raises(MotionLimitError, match="speed"):
        arm.move_l(arm.get_actual_tcp_pose(), speed=3.5)
    # a fast 60° turn about the TCP z axis needs the wrist above 180°/s: refused before moving
    T = pose_to_transform_m(arm.get_actual_tcp_pose())
    Rz = pose_to_transform_m([0, 0, 0, 0, 0, np.radians(60)])
    t0, q0 = arm.sim_time_s, arm.true_q()
    with pytest.raises(MotionLimitError, match="180°/s"):
        arm.move_l(transform_m_to_pose(T @ Rz), speed=3.0, acceleration=150.0)
    assert arm.sim_time_s == t0 and np.array_equal(arm.true_q(), q0)


def test_motion_into_tank_wall_protective_stop():
    arm = make_arm()
    start = arm.get_actual_tcp_pose()
    target = start.copy()
    target[0] -= 0.25  # towards the tank's -x wall, probe in the water
    with pytest.raises(ProtectiveStop) as exc:
        arm.move_l(target, speed=0.1)
    stop = exc.value
    assert any("tank_wall" in a + b and "probe" in a + b for a, b in stop.pairs)
    assert arm.protective_stopped and not arm.is_moving
    assert start[0] - 0.25 + 0.01 < arm.true_tcp_pose()[0] < start[0]  # stopped on the way
    with pytest.raises(ProtectiveStop):
        arm.move_l(start)
    arm.unlock_protective_stop()
    arm.move_l(start)  # backing out along the way it came
    assert pose_error(arm.true_tcp_pose(), start)[0] < 1e-4


def test_async_motion_and_stop():
    arm = make_arm()
    home = np.asarray(arm.scene.home_q)
    delta = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.8])  # swing in the tank, turn the probe about its axis
    arm.start_move_j(home + delta)
    assert arm.is_moving
    arm.advance(0.4)
    assert arm.is_moving and arm.sim_time_s == pytest.approx(0.4)
    arm.stop()
    arm.advance(np.inf)
    assert not arm.is_moving
    progress = (arm.get_actual_q() - home)[[0, 5]] / delta[[0, 5]]
    assert np.all((0.1 < progress) & (progress < 0.9)) and np.ptp(progress) < 1e-3
    assert np.abs(arm.get_actual_qd()).max() < 1e-3


# ------------------------------------------------------------------------------------------------- readback
def test_exact_arm_reports_truth():
    arm = make_arm(seed=3)
    rng = np.random.default_rng(2)
    for _ in range(3):
        arm.move_j(np.asarray(arm.scene.home_q) + rng.uniform(-0.2, 0.2, 6))
        ep, er = pose_error(arm.get_actual_tcp_pose(), arm.true_tcp_pose())
        assert ep < 1e-9 and er < 1e-9
        assert np.abs(arm.get_actual_q() - arm.true_q()).max() < 1e-12
    assert np.allclose(arm.true_image_to_tcp_mm(), arm.scene.true_image_to_tcp_mm, atol=1e-9)


def _position_jacobian_norm(arm, q, eps=1e-7):
    """Frobenius norm of d(TCP position)/dq (m/rad) of the nominal model at q."""
    p0 = arm.forward_kinematics(q)[:3]
    J = np.stack([(arm.forward_kinematics(q + eps * e)[:3] - p0) / eps for e in np.eye(6)], axis=1)
    return np.linalg.norm(J)


def test_encoder_noise_gives_expected_error():
    sigma = 1e-4
    arm = make_arm(seed=4, encoder_noise_rad=sigma)
    q = arm.get_actual_q()
    assert not np.array_equal(q, arm.true_q())
    assert np.array_equal(q, arm.get_actual_q())  # one sample per physics step: reads agree
    errs = []
    for _ in range(300):
        arm.wait(arm.dt)
        errs.append(arm.get_actual_tcp_pose()[:3] - arm.true_tcp_pose()[:3])
    rms = np.sqrt(np.mean(np.square(errs)))  # per axis
    expected = sigma * _position_jacobian_norm(arm, arm.true_q()) / np.sqrt(3)
    assert 0.8 * expected < rms < 1.25 * expected
    assert np.std(np.array(errs) / sigma) > 0  # noisy, not a bias


def test_dh_error_gives_expected_error_and_physical_model_is_perturbed_dh():
    sigma_m, sigma_rad = 5e-4, 5e-4
    errs, preds = [], []
    for seed in range(8):
        arm = make_arm(seed=seed, dh_error_m=sigma_m, dh_error_rad=sigma_rad)
        q = arm.true_q()
        assert np.allclose(arm.true_flange_in_base(), arm.true_fk(q), atol=1e-12)
        assert np.allclose(arm.true_image_to_tcp_mm(), arm.scene.true_image_to_tcp_mm, atol=1e-9)  # mount unchanged
        errs.append(np.linalg.norm(arm.get_actual_tcp_pose()[:3] - arm.true_tcp_pose()[:3]))
    # expected order: 24 parameters, lengths 0.5 mm and angles 0.5 mrad on levers up to ~0.8 m -> ~1-3 mm
    rms = np.sqrt(np.mean(np.square(errs)))
    assert 0.3e-3 < rms < 6e-3
    # the controller's own view is consistent: reported = nominal FK of the encoders
    assert np.allclose(arm.get_actual_tcp_pose(), arm.forward_kinematics(arm.get_actual_q()))


def test_repeatability_is_unmeasured_translation():
    rp_mm = 0.36  # ISO 9283 RP; per-axis SD = RP / 3.616 = 0.1 mm
    sigma_mm = rp_mm / 3.616
    arm = make_arm(seed=5, robot_repeatability_mm=rp_mm)
    poses = protocol_poses(arm)
    d_pos, d_rot = [], []
    for pose in poses[::4]:
        arm.move_l(pose)
        ep = arm.true_tcp_pose()[:3] - arm.get_actual_tcp_pose()[:3]
        d_pos.append(ep)
        d_rot.append(pose_error(arm.true_tcp_pose(), arm.get_actual_tcp_pose())[1])
        assert pose_error(arm.get_actual_tcp_pose(), pose)[0] < 1e-5  # the encoders say "on target"
    sd = np.std(np.array(d_pos) * 1e3, axis=0)
    assert np.all((0.4 * sigma_mm < sd) & (sd < 1.8 * sigma_mm))
    assert max(d_rot) < 1e-5  # pure translation


def test_determinism_same_seed():
    def run(seed):
        arm = make_arm(seed=seed, encoder_noise_rad=1e-4, dh_error_m=1e-4, dh_error_rad=1e-4,
                       robot_repeatability_mm=0.1)
        out = []
        for pose in protocol_poses(arm)[:6]:
            arm.move_l(pose)
            out.append(np.concatenate([arm.get_actual_tcp_pose(), arm.true_tcp_pose(), arm.get_actual_q()]))
        out.append([arm.sim_time_s])
        return np.concatenate(out)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
