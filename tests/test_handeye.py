"""Hand-eye (AX = XB) solvers: exact recovery, agreement with OpenCV, robustness, errors, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mapcal.calibration import handeye as he
from mapcal.calibration.geometry import invert, make_transform, screw_invariants, transform_error
from mapcal.errors import InputError

EXACT = 1e-9  # rad and mm
MATCH = 1e-6  # rad and mm

# ------------------------------------------------------------------------------------------ synthetic data
PHANTOM_TO_BASE_INV = invert(
    make_transform(Rotation.from_euler("xyz", [5, -10, 70], degrees=True).as_matrix(), [430.0, -60.0, 150.0])
)  # T_const: the phantom frame is fixed in Base
REFERENCE = make_transform(Rotation.from_euler("xyz", [180, 0, 30], degrees=True).as_matrix(), [450.0, -80.0, 320.0])


def grid_orientations() -> np.ndarray:
    """The 125-pose protocol: rotations about x, y, z of a reference frame, -10..10 deg in 5 deg steps."""
    ang = np.arange(-10.0, 10.1, 5.0)
    ax, ay, az = np.meshgrid(ang, ang, ang, indexing="ij")
    euler = np.stack([ax.ravel(), ay.ravel(), az.ravel()], axis=1)
    return Rotation.from_euler("XYZ", euler, degrees=True).as_matrix()


def grid_poses(pivot_mm=(0.0, 10.0, 180.0), rng=None, jitter_mm=0.0) -> np.ndarray:
    """tcp_to_base (125, 4, 4): the grid orientations about a pivot point given in TCP coordinates (so the TCP
    translates as it turns, as when the probe looks at a fixed phantom); ``pivot_mm=0``: rotations about the TCP."""
    p = np.broadcast_to(np.asarray(pivot_mm, dtype=float), (3,))
    out = REFERENCE @ make_transform(np.eye(3), p) @ make_transform(grid_orientations(), np.zeros(3))
    out = out @ make_transform(np.eye(3), -p)
    if rng is not None and jitter_mm:
        out[:, :3, 3] += rng.normal(scale=jitter_mm, size=(len(out), 3))
    return out


def random_poses(n: int, rng, max_deg: float = 180.0) -> np.ndarray:
    if max_deg >= 180.0:
        rot = Rotation.random(n, random_state=rng)
    else:
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        rot = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_deg, (n, 1))))
    return REFERENCE @ make_transform(rot.as_matrix(), rng.uniform(-300, 300, (n, 3)))


def half_turn_poses(rng, n_random: int = 6) -> np.ndarray:
    """Orientations whose pairs include many exact 180-degree motions (about 9 axes), plus random poses."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1]], dtype=float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rots = np.concatenate([np.eye(3)[None], Rotation.from_rotvec(np.pi * axes).as_matrix(),
                           Rotation.random(n_random, random_state=rng).as_matrix()])
    return make_transform(rots, rng.uniform(-300, 300, (len(rots), 3)))


def small_x(rng) -> np.ndarray:
    """X a few degrees / a few mm from the identity."""
    return make_transform(Rotation.from_rotvec(rng.normal(scale=np.radians(3), size=3)).as_matrix(),
                          rng.normal(scale=3.0, size=3))


def large_x(rng) -> np.ndarray:
    """X with a uniformly random rotation and a translation of up to 200 mm per axis."""
    return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-200, 200, 3))


def images(tcp_to_base, x, rng=None, rot_deg=0.0, trans_mm=0.0) -> np.ndarray:
    """image_to_phantom = T_const @ tcp_to_base @ X, optionally perturbed in the image frame."""
    a = PHANTOM_TO_BASE_INV @ tcp_to_base @ x
    if rng is not None:
        noise = make_transform(
            Rotation.from_rotvec(rng.normal(scale=np.radians(rot_deg), size=(len(a), 3))).as_matrix(),
            rng.normal(scale=trans_mm, size=(len(a), 3)),
        )
        a = a @ noise
    return a


def err(estimate, truth) -> tuple[float, float]:
    """(rotation error rad, translation error mm)."""
    deg, mm = transform_error(estimate, truth)
    return float(np.radians(deg)), mm


def opencv_pairs(tcp_to_base, image_to_phantom, method: str) -> np.ndarray:
    """The pairs cv2.calibrateHandEye uses: (j, i) for i < j (its Hg[j]^-1 Hg[i]); for Tsai only those with
    0.3 <= 2 sin(theta/2) <= 1.7 on both sides (OpenCV >= 4.10)."""
    pairs = he.pose_pairs(len(tcp_to_base))[:, ::-1]
    if method == "tsai":
        tcp, img = he.relative_motions(tcp_to_base, image_to_phantom, pairs)
        keep = np.ones(len(pairs), dtype=bool)
        for motion in (tcp, img):
            p = 2 * np.sin(Rotation.from_matrix(motion[:, :3, :3]).magnitude() / 2)
            keep &= (p >= 0.3) & (p <= 1.7)
        pairs = pairs[keep]
    return pairs


# --------------------------------------------------------------------------------------- pairs, motions
def test_pose_pairs():
    allp = he.pose_pairs(5)
    assert allp.shape == (10, 2) and np.all(allp[:, 0] < allp[:, 1])
    assert len({tuple(p) for p in allp}) == 10
    np.testing.assert_array_equal(he.pose_pairs(4, "consecutive"), [[0, 1], [1, 2], [2, 3]])
    assert he.pose_pairs(1).shape == (0, 2)
    with pytest.raises(InputError, match="pairing"):
        he.pose_pairs(4, "star")


def test_relative_motions_convention():
    rng = np.random.default_rng(0)
    b, x = random_poses(6, rng), large_x(rng)
    pairs = he.pose_pairs(6)
    tcp, img = he.relative_motions(b, images(b, x), pairs)
    np.testing.assert_allclose(tcp[3], invert(b[pairs[3, 0]]) @ b[pairs[3, 1]], atol=1e-12)
    np.testing.assert_allclose(tcp @ x, x @ img, atol=1e-9)


# ------------------------------------------------------------------------------------ noise-free recovery
POSE_SETS = {
    "grid": lambda rng: grid_poses(),
    "grid-about-tcp": lambda rng: grid_poses(pivot_mm=0.0),  # TCP motions are pure rotations
    "random": lambda rng: random_poses(30, rng),
}


@pytest.mark.parametrize("poses", sorted(POSE_SETS))
@pytest.mark.parametrize("x_kind", ["small", "large"])
def test_noise_free_recovery(poses, x_kind):
    rng = np.random.default_rng(7)
    b = POSE_SETS[poses](rng)
    x = small_x(rng) if x_kind == "small" else large_x(rng)
    a = images(b, x)
    for method in he.METHODS:
        rot, trans = err(he.solve_handeye_poses(b, a, method), x)
        assert rot < EXACT and trans < EXACT, (method, rot, trans)


@pytest.mark.parametrize("method", he.METHODS)
def test_noise_free_recovery_x_half_turn(method):
    """theta_X = 180 deg exactly (Tsai's tan(theta/2) parameter is infinite there)."""
    rng = np.random.default_rng(3)
    b = grid_poses()[rng.choice(125, 40, replace=False)]
    x = make_transform(Rotation.from_rotvec(np.pi * np.array([0.6, 0.0, 0.8])).as_matrix(), [30.0, -5.0, 120.0])
    rot, trans = err(he.solve_handeye_poses(b, images(b, x), method), x)
    assert rot < EXACT and trans < EXACT


# ------------------------------------------------------------------------------------- agreement with OpenCV
@pytest.fixture(scope="module")
def noisy_sets():
    """Noisy data (0.1 deg / 0.2 mm per image pose): 60 of the grid poses and 25 random poses within 60 deg."""
    rng = np.random.default_rng(2024)
    out = []
    for b in (grid_poses(rng=rng, jitter_mm=2.0)[rng.choice(125, 60, replace=False)], random_poses(25, rng, 60.0)):
        for x in (large_x(rng), small_x(rng)):
            out.append((b, x, images(b, x, rng, 0.1, 0.2)))
    return out


@pytest.mark.parametrize("method", he.METHODS)
def test_matches_opencv_on_its_pairs(method, noisy_sets):
    pytest.importorskip("cv2")
    for b, x, a in noisy_sets:
        ours = he.solve_handeye_poses(b, a, method, pairs=opencv_pairs(b, a, method))
        cv = he.opencv_handeye(b, a, method)
        rot, trans = err(ours, cv)
        assert rot < MATCH and trans < MATCH, (rot, trans)
        assert max(err(ours, x)) < 5.0  # and both are sensible estimates (deg-level, mm-level)


def test_tsai_default_pairs_rotation_is_opencvs(noisy_sets):
    """With all pairs (ours i < j, OpenCV j > i) Tsai's rotation step keeps the same large motions as OpenCV's
    and is direction-invariant, so the rotations agree; the translation (ours from all pairs) differs by noise."""
    pytest.importorskip("cv2")
    for b, x, a in noisy_sets:
        ours, cv = he.solve_handeye_poses(b, a, "tsai"), he.opencv_handeye(b, a, "tsai")
        assert err(ours, cv)[0] < MATCH
        assert abs(err(ours, x)[1] - err(cv, x)[1]) < 0.5


@pytest.fixture(scope="module")
def half_turn_trials():
    rng = np.random.default_rng(11)
    trials = []
    for _ in range(50):
        b = half_turn_poses(rng)
        x = large_x(rng)
        trials.append((b, x, images(b, x, rng, 0.1, 0.2)))
    return trials


@pytest.mark.parametrize("method", ["park", "horaud", "daniilidis"])
def test_half_turns_at_least_as_accurate_as_opencv(method, half_turn_trials):
    """Motions of exactly 180 deg: quaternion / log signs are ambiguous, OpenCV takes them as they come.

    Same pairs as OpenCV; ours decides the signs from a sign-free rotation. Median error over 50 seeds. (Tsai
    and Andreff need no such test: OpenCV's Tsai drops motions beyond ~116 deg, Andreff has no signs; fed
    OpenCV's pairs, both match OpenCV on these data too.)"""
    pytest.importorskip("cv2")
    ours, cv = [], []
    for b, x, a in half_turn_trials:
        ours.append(err(he.solve_handeye_poses(b, a, method, pairs=opencv_pairs(b, a, method)), x))
        with np.errstate(invalid="ignore"):
            estimate = he.opencv_handeye(b, a, method)
        cv.append(err(estimate, x) if np.all(np.isfinite(estimate)) else (np.inf, np.inf))
    ours_med, cv_med = np.median(ours, axis=0), np.median(cv, axis=0)
    assert ours_med[0] <= cv_med[0], (ours_med, cv_med)
    if method == "daniilidis":  # OpenCV's breaks down (median ~0.1 rad / ~100 mm); ours does not
        assert ours_med[1] <= cv_med[1], (ours_med, cv_med)
    else:  # translation: the same least squares, differing only through R_X: equal within the noise
        assert ours_med[1] <= 1.05 * cv_med[1], (ours_med, cv_med)
    ours = np.array(ours)
    assert ours[:, 0].max() < np.radians(0.5) and ours[:, 1].max() < 2.0  # never a sign-flip blow-up


def test_tsai_on_small_motions_where_opencv_gives_up():
    """+-4 deg grid (2 deg steps): every motion is below OpenCV's Tsai cut (2 sin(theta/2) >= 0.3, ~17 deg),
    so OpenCV returns the identity; ours uses the small motions and is as accurate as Park."""
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(5)
    rot = Rotation.from_rotvec(Rotation.from_matrix(grid_orientations()).as_rotvec() * 0.4).as_matrix()
    b = REFERENCE @ make_transform(rot, rng.normal(scale=20.0, size=(125, 3)))
    x = large_x(rng)
    a = images(b, x, rng, 0.05, 0.1)
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    level = logging.getLogLevel() if logging else None
    if logging:  # silence "Hand-eye calibration failed! Not enough informative motions"
        logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        cv = he.opencv_handeye(b, a, "tsai")
    finally:
        if logging:
            logging.setLogLevel(level)
    np.testing.assert_allclose(cv, np.eye(4))  # OpenCV's Tsai gave up
    ours = err(he.solve_handeye_poses(b, a, "tsai"), x)
    park = err(he.solve_handeye_poses(b, a, "park"), x)
    assert err(cv, x)[0] > 10 * ours[0]
    assert ours[0] < 2 * park[0] and ours[1] < 2 * park[1] + 0.5
    assert ours[0] < np.radians(0.5) and ours[1] < 3.0


# ------------------------------------------------------------------------------------------- robustness
def test_small_motions_all_methods():
    """Consecutive grid pairs: 5-20 deg motions, noisy; every method stays near the truth."""
    rng = np.random.default_rng(8)
    b = grid_poses(rng=rng, jitter_mm=2.0)
    x = large_x(rng)
    a = images(b, x, rng, 0.1, 0.2)
    for method in he.METHODS:
        for pairs in ("consecutive", "all"):
            rot, trans = err(he.solve_handeye_poses(b, a, method, pairs=pairs), x)
            assert rot < np.radians(2.0) and trans < 10.0, (method, pairs, rot, trans)


def test_half_turns_noise_free_exact():
    rng = np.random.default_rng(12)
    for _ in range(5):
        b, x = half_turn_poses(rng), large_x(rng)
        a = images(b, x)
        for method in he.METHODS:
            rot, trans = err(he.solve_handeye_poses(b, a, method), x)
            assert rot < EXACT and trans < EXACT, (method, rot, trans)


def test_near_zero_rotation_pairs():
    """Repeated poses and pure translations (zero-rotation motions) neither break nor bias the solvers."""
    rng = np.random.default_rng(9)
    b = grid_poses()[rng.choice(125, 20, replace=False)]
    shifted = b.copy()
    shifted[:, :3, 3] += rng.normal(scale=30.0, size=(20, 3))  # same orientation, translated
    b = np.concatenate([b, b[:5], shifted])
    x = large_x(rng)
    for method in he.METHODS:
        rot, trans = err(he.solve_handeye_poses(b, images(b, x), method), x)
        assert rot < EXACT and trans < EXACT, method
        noisy = he.solve_handeye_poses(b, images(b, x, rng, 0.1, 0.2), method)
        assert np.all(np.isfinite(noisy)) and max(err(noisy, x)) < 5.0, method


# ------------------------------------------------------------------------------------------------ errors
def _motions_about(axis, n=6, rng=None):
    rng = rng or np.random.default_rng(0)
    angles = np.radians(rng.uniform(5, 40, n))
    rot = Rotation.from_rotvec(np.outer(angles, axis)).as_matrix()
    return make_transform(rot, rng.uniform(-50, 50, (n, 3)))


@pytest.mark.parametrize("method", he.METHODS)
def test_error_too_few_motions(method):
    rng = np.random.default_rng(1)
    tcp = _motions_about([0.0, 0.0, 1.0], n=1, rng=rng)
    x = large_x(rng)
    with pytest.raises(InputError, match="at least 2 motions"):
        he.solve_handeye(tcp, invert(x) @ tcp @ x, method)
    with pytest.raises(InputError, match="at least 2 motions"):
        he.solve_handeye(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), method)
    b = random_poses(1, rng)
    with pytest.raises(InputError, match="at least 2 motions"):
        he.solve_handeye_poses(b, images(b, x), method)


@pytest.mark.parametrize("method", he.METHODS)
def test_error_parallel_axes(method):
    rng = np.random.default_rng(2)
    tcp = _motions_about([0.0, 0.6, 0.8], rng=rng)
    x = large_x(rng)
    with pytest.raises(InputError, match="all rotations are about one axis; X's translation along it is unobservable"):
        he.solve_handeye(tcp, invert(x) @ tcp @ x, method)


@pytest.mark.parametrize("method", he.METHODS)
def test_error_no_rotation(method):
    rng = np.random.default_rng(3)
    tcp = make_transform(np.repeat(np.eye(3)[None], 5, axis=0), rng.uniform(-50, 50, (5, 3)))
    with pytest.raises(InputError, match="no motion rotates"):
        he.solve_handeye(tcp, tcp, method)


def test_error_bad_inputs():
    rng = np.random.default_rng(4)
    tcp = _motions_about([0.0, 0.0, 1.0], rng=rng)
    with pytest.raises(InputError, match="unknown hand-eye method"):
        he.solve_handeye(tcp, tcp, "shah")
    with pytest.raises(InputError, match="pair up"):
        he.solve_handeye(tcp, tcp[:-1], "park")
    with pytest.raises(InputError, match=r"\(N, 4, 4\)"):
        he.solve_handeye(tcp[:, :3], tcp[:, :3], "park")
    b = random_poses(4, rng)
    with pytest.raises(InputError, match="poses"):
        he.relative_motions(b, b[:3], he.pose_pairs(3))
    with pytest.raises(InputError, match="pair indices"):
        he.relative_motions(b, b, np.array([[0, 4]]))


def test_error_messages_are_one_line():
    rng = np.random.default_rng(2)
    tcp = _motions_about([1.0, 0.0, 0.0], rng=rng)
    with pytest.raises(InputError) as info:
        he.solve_handeye(tcp, tcp, "tsai")
    assert "\n" not in str(info.value)


# -------------------------------------------------------------------------------------------- properties
rotvecs = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: 1e-3 < np.linalg.norm(v)).map(np.array)
angles = st.one_of(st.floats(0.0, np.pi), st.sampled_from([0.0, np.pi, np.pi - 1e-7, 1e-7]))
translations = st.tuples(*[st.floats(-300.0, 300.0)] * 3).map(np.array)
seeds = st.integers(0, 2**32 - 1)


def _x(axis, angle, t):
    return make_transform(Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix(), t)


@settings(max_examples=40, deadline=None)
@given(axis=rotvecs, angle=angles, t=translations, seed=seeds)
def test_property_noise_free_recovery_any_x(axis, angle, t, seed):
    """Any X, including rotations of exactly 0 and 180 deg, is recovered from noise-free motions."""
    rng = np.random.default_rng(seed)
    x = _x(axis, angle, t)
    b = random_poses(12, rng, max_deg=90.0)
    a = images(b, x)
    for method in he.METHODS:
        rot, trans = err(he.solve_handeye_poses(b, a, method), x)
        assert rot < EXACT and trans < EXACT, (method, rot, trans)


@settings(max_examples=30, deadline=None)
@given(axis=rotvecs, angle=angles, t=translations, seed=seeds)
def test_property_screw_invariants_conjugation(axis, angle, t, seed):
    """tcp_motion = X image_motion X^-1: both have the same screw angle and pitch translation."""
    rng = np.random.default_rng(seed)
    b = random_poses(8, rng)
    tcp, img = he.relative_motions(b, images(b, _x(axis, angle, t)), he.pose_pairs(8))
    th_a, d_a = screw_invariants(tcp)
    th_b, d_b = screw_invariants(img)
    np.testing.assert_allclose(th_a, th_b, atol=1e-9)
    far = (th_a > 1e-3) & (th_a < np.pi - 1e-3)  # the axis (hence the sign of d) is well defined
    np.testing.assert_allclose(d_a[far], d_b[far], atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(g=st.tuples(rotvecs, translations), h=st.tuples(rotvecs, translations), seed=seeds)
def test_property_base_and_phantom_frame_invariance(g, h, seed):
    """Moving the Base or the phantom frame changes no motion, hence no estimate (noisy data)."""
    rng = np.random.default_rng(seed)
    b = grid_poses(rng=rng, jitter_mm=2.0)[rng.choice(125, 15, replace=False)]
    a = images(b, large_x(rng), rng, 0.1, 0.2)
    gt = make_transform(Rotation.from_rotvec(g[0] * 3).as_matrix(), g[1])
    ht = make_transform(Rotation.from_rotvec(h[0] * 3).as_matrix(), h[1])
    for method in he.METHODS:
        ref = he.solve_handeye_poses(b, a, method)
        moved = he.solve_handeye_poses(gt @ b, ht @ a, method)
        assert max(err(moved, ref)) < 1e-7, method


@settings(max_examples=25, deadline=None)
@given(y=st.tuples(rotvecs, translations), seed=seeds)
def test_property_tcp_frame_equivariance(y, seed):
    """Redefining the TCP (tcp_to_base @ Y) turns X into Y^-1 X exactly, noise or not, for the bi-invariant
    methods (Park, Horaud, Andreff); Tsai's and Daniilidis' linearisations are not bi-invariant."""
    rng = np.random.default_rng(seed)
    b = grid_poses(rng=rng, jitter_mm=2.0)[rng.choice(125, 15, replace=False)]
    a = images(b, large_x(rng), rng, 0.1, 0.2)
    yt = make_transform(Rotation.from_rotvec(y[0] * 3).as_matrix(), y[1])
    for method in ("park", "horaud", "andreff"):
        ref = he.solve_handeye_poses(b, a, method)
        moved = he.solve_handeye_poses(b @ yt, a, method)
        assert max(err(moved, invert(yt) @ ref)) < 1e-7, method
