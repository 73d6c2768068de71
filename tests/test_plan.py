"""The protocol plan (mapcal/protocol/plan.py): geometry of the 125 x N acquisitions, capture range, reachability, visiting
order and its duration estimate, JSON round trip."""

import json
import math
import os
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mapcal.calibration.geometry import apply, pose_to_transform, rotation_angle_deg  # noqa: E402
from mapcal.calibration.synthetic import grid_rotations  # noqa: E402
from mapcal.config import Config, ProtocolConfig, config_from_dict  # noqa: E402
from mapcal.errors import InputError  # noqa: E402
from mapcal.protocol.plan import (  # noqa: E402
    MOVEL_ANGULAR_PER_LINEAR,
    Plan,
    _two_opt,
    build_plan,
    estimate_duration,
    layout_offsets_mm,
)

X_CAD = np.array([[0.0, 1.0, 0.0, 10.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 220.0], [0, 0, 0, 1.0]])  # RigConfig
HOME = np.array([0.46, 0.0, 0.34, -math.pi, 0.0, 0.0])  # the simulated arm's home TCP pose (m, rotvec)
PIVOT = apply(X_CAD, np.array([0.0, 30.0, 0.0]))  # element at image (0, 30, 0) mm, in TCP mm
PROTO = ProtocolConfig()


def plan_grid(plan: Plan, a: np.ndarray) -> np.ndarray:
    """Per-acquisition values (n, ...) rearranged to grid order (groups, points, ...)."""
    out = np.empty((plan.group.max() + 1, plan.point.max() + 1, *a.shape[1:]))
    out[plan.group, plan.point] = a
    return out


def transforms(plan: Plan) -> np.ndarray:
    """The TCP poses as 4x4 mm transforms in grid order (groups, points, 4, 4)."""
    return plan_grid(plan, pose_to_transform(plan.tcp_pose))


@pytest.fixture(scope="module")
def plan():
    return build_plan(PROTO, HOME, PIVOT, X_CAD)


# -------------------------------------------------------------------------------------------------- geometry
def test_default_size_and_structure(plan):
    assert plan.tcp_pose.shape == (625, 6) and plan.q is None
    assert sorted(np.bincount(plan.group)) == [5] * 125
    for g in range(125):  # every group visited as one block, points in the fixed order from point 0
        idx = np.flatnonzero(plan.group == g)
        assert np.array_equal(idx, np.arange(idx[0], idx[0] + 5))
        assert np.array_equal(plan.point[idx], np.arange(5))
    assert np.array_equal(np.sort(plan.order), np.arange(125))


def test_pure_translations_along_each_orientations_image_axes(plan):
    """Within a group only the position changes; by default the translations follow each orientation's CAD
    image axes (the points stay in its imaging slab)."""
    T = transforms(plan)  # (125, 5, 4, 4) mm
    ang = rotation_angle_deg(T[:, :1, :3, :3], T[:, :, :3, :3])
    assert ang.max() < 1e-9
    d = T[:, :, :3, 3] - T[:, :1, :3, 3]
    r_img = T[:, 0, :3, :3] @ X_CAD[:3, :3]  # (G, 3, 3) CAD image axes in Base
    in_image = np.einsum("gji,gkj->gki", r_img, d)
    assert np.allclose(in_image, layout_offsets_mm(PROTO)[None], atol=1e-9)


def test_same_base_vectors_when_asked():
    """translations_follow_orientation = false: the paper's layout, the same Base vectors for every group,
    the slab in the reference image frame's axes mapped to Base once."""
    proto = PROTO.model_copy(update={"translations_follow_orientation": False})
    T = transforms(build_plan(proto, HOME, PIVOT, X_CAD))
    d = T[:, :, :3, 3] - T[:, :1, :3, 3]
    assert np.abs(d - d[:1]).max() < 1e-9
    r_img = pose_to_transform(HOME)[:3, :3] @ X_CAD[:3, :3]
    assert np.allclose(d[0], layout_offsets_mm(PROTO) @ r_img.T, atol=1e-9)


def test_rotvec_continuous_with_reference(plan):
    """Poses near 180° keep the reference's rotation-vector sign: the reference orientation's point 0 is the
    reference pose itself, component by component (a runner can find it by comparing poses)."""
    assert np.linalg.norm(plan.tcp_pose[:, 3:] - HOME[3:], axis=1).max() < 1.0
    assert np.array_equal(plan.tcp_pose[0], HOME) or np.abs(plan.tcp_pose[0] - HOME).max() < 1e-12


@pytest.mark.parametrize("frame", ["image", "tcp", "base"])
def test_rotation_grid_about_pivot(frame):
    plan = build_plan(PROTO.model_copy(update={"rotation_frame": frame}), HOME, PIVOT, X_CAD)
    T = transforms(plan)[:, 0]
    ref = pose_to_transform(HOME)
    centre = apply(ref, PIVOT)
    assert np.abs(apply(T, PIVOT) - centre).max() < 1e-8  # the pivot stays put in Base at every point 0
    r_frame = {"image": ref[:3, :3] @ X_CAD[:3, :3], "tcp": ref[:3, :3], "base": np.eye(3)}[frame]
    rel = r_frame.T @ T[:, :3, :3] @ ref[:3, :3].T @ r_frame  # rotation in the frame's axes
    assert np.abs(rel - grid_rotations(5.0, 5).as_matrix()).max() < 1e-12
    if frame == "image":  # the CAD image frame turned about its own axes, composed like grid_rotations
        img = T[:, :3, :3] @ X_CAD[:3, :3]
        assert np.abs(img - ref[:3, :3] @ X_CAD[:3, :3] @ grid_rotations().as_matrix()).max() < 1e-12


def test_slab_layout():
    off = layout_offsets_mm(PROTO)
    assert off.shape == (5, 3) and not off[0].any()
    assert np.linalg.matrix_rank(off[1:] - off[0], tol=1e-6) == 3  # non-coplanar
    assert np.ptp(off[:, 2]) == pytest.approx(PROTO.elevation_spread_mm)
    assert np.abs(off[:, :2]).max() == pytest.approx(PROTO.spacing_mm / 2)
    for n in (4, 9, 50):
        off = layout_offsets_mm(PROTO.model_copy(update={"n_points": n}))
        assert off.shape == (n, 3) and np.linalg.matrix_rank(off[1:], tol=1e-6) == 3
        assert len(np.unique(off.round(9), axis=0)) == n
    assert layout_offsets_mm(PROTO.model_copy(update={"layout": "tetrahedron"})).shape == (5, 3)
    with pytest.raises(InputError, match="protocol.layout"):
        layout_offsets_mm(PROTO.model_copy(update={"layout": "grid"}))  # grid needs an even n_points


# ---------------------------------------------------------------------------------------------- capture range
def test_capture_range_default_passes(plan):
    img = plan.predicted_image_mm
    assert np.abs(img[:, 2]).max() <= PROTO.capture_elevation_mm
    assert np.abs(img[:, 0]).max() <= PROTO.capture_lateral_mm
    assert np.allclose(img[plan.point == 0], [0.0, 30.0, 0.0], atol=1e-9)  # point 0: the element at the pivot


def test_capture_range_absurd_spacing_fails():
    with pytest.raises(InputError, match=r"acquisition 1 \(orientation 0, point 1\) leaves the capture range.*"
                                         r"protocol\.capture_lateral_mm = 15"):
        build_plan(PROTO.model_copy(update={"spacing_mm": 100.0}), HOME, PIVOT, X_CAD)
    with pytest.raises(InputError, match=r"\|elevation\| .* > protocol\.capture_elevation_mm = 1\.5"):
        build_plan(PROTO.model_copy(update={"layout": "tetrahedron"}), HOME, PIVOT, X_CAD)
    with pytest.raises(InputError, match=r"depth .* < protocol\.capture_depth_min_mm"):
        build_plan(PROTO, HOME, apply(X_CAD, np.array([0.0, 3.0, 0.0])), X_CAD)


# ----------------------------------------------------------------------------------------------- reachability
def fake_check(bad=()):
    calls = []

    def check(poses):
        calls.append(np.array(poses))
        return [SimpleNamespace(ok=i not in bad, reason="IK stopped 3 mm away" if i in bad else "", q=None)
                for i in range(len(poses))]
    return check, calls


def test_fake_check_unreachable():
    check, calls = fake_check({37, 100})
    with pytest.raises(InputError, match=r"acquisition 37 \(orientation 7, point 2\) is unreachable: IK stopped "
                                         r"3 mm away \(1 more poses fail\)"):
        build_plan(PROTO, HOME, PIVOT, X_CAD, check)
    assert len(calls) == 1 and calls[0].shape == (625, 6)
    check, calls = fake_check()
    plan = build_plan(PROTO, HOME, PIVOT, X_CAD, check)
    assert len(calls) == 1 and plan.q is None  # no joints from the check: moveL estimate


@pytest.fixture(scope="module")
def sim_arm():
    from envs.arm import SimulatedArm
    from envs.scene import build_scene
    cfg = Config()
    return SimulatedArm(build_scene(cfg), cfg)


def test_simulated_arm_check(sim_arm):
    home = sim_arm.forward_kinematics(sim_arm.scene.home_q)
    x_cad = sim_arm.scene.cad_image_to_tcp_mm
    pivot = apply(x_cad, np.array([0.0, 30.0, 0.0]))
    plan = build_plan(PROTO, home, pivot, x_cad, sim_arm.check_poses)
    assert plan.q.shape == (625, 6)
    assert np.abs(sim_arm.forward_kinematics(plan.q) - plan.tcp_pose)[:, :3].max() < 1e-8
    assert plan.duration_optimised_s <= plan.duration_naive_s
    # large rotations put the forearm into the tank wall: refused before any motion
    wide = PROTO.model_copy(update={"step_deg": 15.0, "spacing_mm": 2.0, "elevation_spread_mm": 0.2})
    with pytest.raises(InputError, match=r"acquisition \d+ \(orientation \d+, point \d+\) is unreachable: contact"):
        build_plan(wide, home, pivot, x_cad, sim_arm.check_poses)


def test_estimate_matches_simulated_controller(sim_arm):
    """Leg times equal the simulated UR's moveJ/moveL profile times (to one physics step)."""
    home = sim_arm.forward_kinematics(sim_arm.scene.home_q)
    x_cad = sim_arm.scene.cad_image_to_tcp_mm
    plan = build_plan(PROTO, home, apply(x_cad, np.array([0.0, 30.0, 0.0])), x_cad, sim_arm.check_poses)
    movel = PROTO.model_copy(update={"settle_time_s": 0.0, "motion": "movel"})
    none = movel.model_copy(update={"motion": "movej"})
    for i in range(0, 120, 3):
        legs = slice(i, i + 2)
        sim_arm.reset(plan.q[i])
        tj = sim_arm.plan_move_j(plan.q[i + 1], PROTO.joint_speed, PROTO.joint_acceleration).duration_s
        sim_arm.reset(plan.q[i])
        tl = sim_arm.plan_move_l(plan.tcp_pose[i + 1], PROTO.linear_speed, PROTO.linear_acceleration).duration_s
        assert estimate_duration(plan.tcp_pose[legs], plan.q[legs], none) == pytest.approx(tj, abs=sim_arm.dt)
        assert estimate_duration(plan.tcp_pose[legs], plan.q[legs], movel) == pytest.approx(tl, abs=sim_arm.dt)
    sim_arm.reset()


# ---------------------------------------------------------------------------------------------------- timing
def test_estimate_duration_closed_form():
    from envs.arm import MOVEL_ANGULAR_PER_LINEAR as ARM_RULE, trapezoid
    assert MOVEL_ANGULAR_PER_LINEAR == ARM_RULE
    p = PROTO
    a = np.array([0.4, 0.0, 0.3, 0.0, 0.0, 0.0])
    b = a + [0.01, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert estimate_duration([a, b], None, p) == pytest.approx(trapezoid(0.01, 0.25, 1.2)[0] + 2 * p.settle_time_s)
    c = a.copy()
    c[3:] = Rotation.from_euler("z", 0.5).as_rotvec()
    assert estimate_duration([a, c], None, p) == pytest.approx(trapezoid(0.5, 1.0, 4.8)[0] + 2 * p.settle_time_s)
    far = a + [2.0, 0, 0, 0, 0, 0]  # long enough to cruise
    assert estimate_duration([a, far], None, p) == pytest.approx(trapezoid(2.0, 0.25, 1.2)[0] + 2 * p.settle_time_s)
    q = np.zeros((2, 6))
    q[1] = [0.1, -1.0, 0.3, 0, 0, 0]
    assert estimate_duration([a, b], q, p) == estimate_duration([a, b], None, p)  # default: moveL
    for motion in ("movej", "auto"):
        pj = p.model_copy(update={"motion": motion})
        assert estimate_duration([a, b], q, pj) == pytest.approx(trapezoid(1.0, 1.05, 1.4)[0] + 2 * p.settle_time_s)
    auto = p.model_copy(update={"motion": "auto"})
    assert estimate_duration([a, b], None, auto) == estimate_duration([a, b], None, p)  # auto without joints: moveL
    assert estimate_duration([a, b], None, p, start_pose=far) == pytest.approx(
        estimate_duration([far, a, b], None, p) - p.settle_time_s)
    with pytest.raises(InputError, match="movej"):
        estimate_duration([a, b], None, p.model_copy(update={"motion": "movej"}))


def test_order_optimised_not_slower(plan):
    order = plan.order
    assert np.array_equal(np.sort(order), np.arange(125))
    assert plan.duration_optimised_s <= plan.duration_naive_s
    assert plan.duration_optimised_s == pytest.approx(estimate_duration(plan.tcp_pose, None, PROTO, start_pose=HOME))
    grid = plan_grid(plan, plan.tcp_pose).reshape(-1, 6)
    assert plan.duration_naive_s == pytest.approx(estimate_duration(grid, None, PROTO, start_pose=HOME))
    assert order[0] == 62  # starts at the reference orientation (no approach move)
    assert plan.duration_optimised_s < plan.duration_naive_s - 5.0  # removes the grid's wrap-around jumps


def test_two_opt_asymmetric_local_optimum():
    rng = np.random.default_rng(3)
    n = 12
    w = rng.uniform(1, 10, size=(n, n))
    tour = _two_opt(np.arange(n), w)
    assert tour[0] == 0 and tour[-1] == n - 1 and np.array_equal(np.sort(tour), np.arange(n))

    def cost(t):
        return w[t[:-1], t[1:]].sum()
    assert cost(tour) <= cost(np.arange(n))
    for i in range(1, n - 2):  # brute force: no single reversal improves
        for j in range(i + 1, n - 1):
            t = tour.copy()
            t[i:j + 1] = t[i:j + 1][::-1]
            assert cost(t) >= cost(tour) - 1e-9


# ------------------------------------------------------------------------------------------------ json, config
@pytest.mark.parametrize("with_q", [False, True])
def test_json_round_trip_exact(plan, with_q):
    if with_q:
        plan = Plan(plan.tcp_pose, plan.group, plan.point, np.random.default_rng(0).normal(size=(625, 6)),
                    plan.duration_naive_s, plan.duration_optimised_s, plan.predicted_image_mm)
    back = Plan.from_json(json.loads(json.dumps(plan.to_json())))
    for name in ("tcp_pose", "group", "point", "q", "predicted_image_mm"):
        a, b = getattr(plan, name), getattr(back, name)
        assert (a is None and b is None) or (np.array_equal(a, b) and a.dtype == b.dtype)
    assert back.duration_naive_s == plan.duration_naive_s and back.duration_optimised_s == plan.duration_optimised_s
    with pytest.raises(InputError, match="not a plan"):
        Plan.from_json({"format": "something else"})
    with pytest.raises(InputError, match="malformed"):
        Plan.from_json({"format": "mapcal.plan/1", "tcp_pose": [[0.0] * 6]})


def test_protocol_config_fields():
    with pytest.raises(InputError, match="capture_depth_min_mm"):
        config_from_dict({"protocol": {"capture_depth_min_mm": 70.0}})
    with pytest.raises(InputError, match="rotation_frame"):
        config_from_dict({"protocol": {"rotation_frame": "flange"}})
    with pytest.raises(InputError, match="joint_speed"):
        config_from_dict({"protocol": {"joint_speed": 4.0}})  # above 180°/s
    assert Config().protocol.layout == "slab"


@pytest.mark.parametrize("frame", ["image", "base"])
def test_the_planned_image_poses_do_not_depend_on_the_tcp_driven(frame):
    """The same probe driven by the flange or by a TCP 50 mm down its shaft and turned (its CAD X and reference pose
    re-expressed for that TCP): every acquisition's image pose (target · CAD X) is the same to 1e-9 mm / deg."""
    from mapcal.calibration.geometry import pose_to_transform_mm, retarget_image_to_tcp, transform_error, transform_mm_to_pose

    tcp = [0.0, 0.0, 0.05, 0.1, -0.2, 0.3]
    proto = PROTO.model_copy(update={"rotation_frame": frame})
    x_tcp = retarget_image_to_tcp(X_CAD, [0.0] * 6, tcp)
    home_tcp = transform_mm_to_pose(pose_to_transform_mm(HOME) @ pose_to_transform_mm(tcp))
    image = {}
    for name, x, home in (("flange", X_CAD, HOME), ("tcp", x_tcp, home_tcp)):
        pivot = apply(x, np.array([0.0, 30.0, 0.0]))
        plan = build_plan(proto, home, pivot, x)
        image[name] = plan_grid(plan, pose_to_transform_mm(plan.tcp_pose) @ x)
    a, b = image["flange"].reshape(-1, 4, 4), image["tcp"].reshape(-1, 4, 4)
    worst = np.max([transform_error(p, q) for p, q in zip(a, b)], axis=0)
    assert worst[0] < 1e-9 and worst[1] < 1e-9, worst
