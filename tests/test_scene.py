"""The simulated rig's models and scene: MJCF vs closed-form DH, compile/step, collisions, sites, rendering."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import itertools  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mapcal.kinematics import fk_dh  # noqa: E402
from envs.scene import ROBOT_FILES, build_scene, collisions, render  # noqa: E402
from mapcal.calibration.geometry import pose_to_transform_m, rotvec_to_transform  # noqa: E402
from mapcal.config import Config, RigConfig  # noqa: E402

UR5E_HOME = (2.847593, -1.624783, 2.009746, -1.955759, -1.570796, -1.864796)


def _config(robot: str, **rig) -> Config:
    if robot == "ur5e":
        rig.setdefault("home_q", UR5E_HOME)
    return Config(rig=RigConfig(robot=robot, **rig))


@pytest.fixture(scope="module")
def ur5_scene():
    return build_scene(Config())


def _site_T(data, name):
    T = np.eye(4)
    T[:3, :3] = data.site(name).xmat.reshape(3, 3)
    T[:3, 3] = data.site(name).xpos
    return T


@pytest.mark.parametrize("robot", ["ur5", "ur5e"])
def test_mjcf_flange_matches_closed_form_dh(robot):
    rng = np.random.default_rng(7)
    q = rng.uniform(-2 * np.pi, 2 * np.pi, size=(200, 6))
    T_dh = fk_dh(q, robot)
    assert T_dh.shape == (200, 4, 4)
    for model in (mujoco.MjModel.from_xml_path(str(ROBOT_FILES[robot])), None):
        if model is None:  # the same inside the composed scene (probe attached, nested names)
            scene = build_scene(_config(robot))
            model, site, adr = scene.model, scene.flange_site, scene.qpos_adr
        else:
            site, adr = "flange", np.arange(6)
        data = mujoco.MjData(model)
        err = 0.0
        for qi, Ti in zip(q, T_dh):
            data.qpos[adr] = qi
            mujoco.mj_kinematics(model, data)
            err = max(err, np.abs(_site_T(data, site) - Ti).max())
        assert err < 1e-9, err


def test_dh_zero_pose_is_urs_documented_zero():
    # all joints zero: flange at (a2 + a3, -(d4 + d6), d1 - d5) in Base
    T = fk_dh(np.zeros(6), "ur5")
    np.testing.assert_allclose(T[:3, 3], [-0.81725, -0.19145, 0.089159 - 0.09465], atol=1e-12)
    assert fk_dh(np.zeros((3, 2, 6)), "ur5e", all_frames=True).shape == (3, 2, 7, 4, 4)


MOUNT_ERROR = rotvec_to_transform(np.deg2rad([2.0, -3.0, 1.5]), [3.0, -2.0, 4.0])  # mm


@pytest.mark.parametrize("robot,mount_error", [("ur5", None), ("ur5e", None), ("ur5", MOUNT_ERROR)])
def test_scene_compiles_and_steps_without_warnings(robot, mount_error):
    scene = build_scene(_config(robot), mount_error)
    model = scene.model
    data = scene.make_data()
    assert collisions(model, data) == []
    for _ in range(int(round(1.0 / model.opt.timestep))):
        mujoco.mj_step(model, data)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    assert np.abs(data.qpos[scene.qpos_adr] - scene.home_q).max() < 1e-4  # holds home under gravity
    assert collisions(model, data) == []
    lim = scene.limits()
    np.testing.assert_allclose(lim["joint_speed_limit"], np.pi)
    assert lim["joint_accel_limit"].shape == (6,)


def test_true_image_to_tcp_is_cad_times_mount_error():
    tcp = (0.001, -0.002, 0.01, 0.0, 0.0, 0.3)
    scene = build_scene(_config("ur5", tcp_offset=tcp), MOUNT_ERROR)
    data = scene.make_data()
    T_tcp = _site_T(data, scene.flange_site) @ pose_to_transform_m(tcp)
    T = np.linalg.inv(T_tcp) @ _site_T(data, scene.image_site)
    T[:3, 3] *= 1e3
    np.testing.assert_allclose(T, scene.cad_image_to_tcp_mm @ MOUNT_ERROR, atol=1e-9)
    np.testing.assert_allclose(scene.true_image_to_tcp_mm, scene.cad_image_to_tcp_mm @ MOUNT_ERROR, atol=1e-12)
    np.testing.assert_allclose(scene.tcp_pose(data), T_tcp, atol=1e-12)


def test_element_site_where_config_says():
    for rig in ({}, {"element_m": (0.45, 0.05, 0.15), "element_axis": (-1.0, 1.0, 0.0)}):
        cfg = _config("ur5", **rig)
        scene = build_scene(cfg)
        data = scene.make_data()
        T = _site_T(data, scene.element_site)
        np.testing.assert_allclose(T[:3, 3], cfg.rig.element_m, atol=1e-12)
        axis = np.asarray(cfg.rig.element_axis) / np.linalg.norm(cfg.rig.element_axis)
        np.testing.assert_allclose(T[:3, 2], axis, atol=1e-12)


def test_home_puts_element_30mm_axial_in_image_plane(ur5_scene):
    data = ur5_scene.make_data()
    p = np.linalg.inv(_site_T(data, ur5_scene.image_site)) @ np.r_[data.site(ur5_scene.element_site).xpos, 1]
    np.testing.assert_allclose(p[:3] * 1e3, [0.0, 30.0, 0.0], atol=0.05)
    shaft = _site_T(data, ur5_scene.flange_site)[:3, 2]
    np.testing.assert_allclose(shaft, [0, 0, -1], atol=1e-5)  # probe hangs straight down


def _ik_image(scene, data, target, iters=60):
    """Damped least squares on the image site (test helper)."""
    m, sid, dof, adr = scene.model, scene.model.site(scene.image_site).id, scene.dof_adr, scene.qpos_adr
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        R = data.site_xmat[sid].reshape(3, 3)
        e = np.r_[target[:3, 3] - data.site_xpos[sid], Rotation.from_matrix(target[:3, :3] @ R.T).as_rotvec()]
        if np.abs(e).max() < 1e-10:
            break
        mujoco.mj_jacSite(m, data, jp, jr, sid)
        J = np.r_[jp, jr][:, dof]
        data.qpos[adr] += J.T @ np.linalg.solve(J @ J.T + 1e-9 * np.eye(6), e)
    mujoco.mj_forward(m, data)
    return np.abs(e).max()


def test_rotations_about_image_origin_are_collision_free(ur5_scene):
    home = ur5_scene.make_data()
    T0 = _site_T(home, ur5_scene.image_site)
    for angles in itertools.product((-10.0, 0.0, 10.0), repeat=3):
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        data = ur5_scene.make_data()
        assert _ik_image(ur5_scene, data, T) < 1e-8
        assert collisions(ur5_scene.model, data) == [], angles


def test_driving_probe_into_tank_wall_is_detected(ur5_scene):
    model = ur5_scene.model
    data = ur5_scene.make_data()
    pan = model.actuator(ur5_scene.actuator_names[0]).id
    hit = []
    for k in range(1500):  # swing the shoulder pan towards +y: the probe meets the +y wall
        data.ctrl[pan] = ur5_scene.home_q[0] + min(k * 0.002, 1.0) * 0.8
        mujoco.mj_step(model, data)
        hit = collisions(model, data)
        if hit:
            break
    assert any("tank_wall" in a + b and "/probe/" in a + b for a, b in hit), hit
    assert [w.number for w in data.warning] == [0] * len(data.warning)


def test_render_headless(ur5_scene):
    data = ur5_scene.make_data()
    img = render(ur5_scene, data, 160, 120)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    assert render(ur5_scene, data, 160, 120, camera="tank").std() > 3
