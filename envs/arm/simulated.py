"""Simulated UR5/UR5e (truth side): the arm the pipeline drives in rehearsal, behaving like the real controller.

Frames and units: the MuJoCo world is the controller's Base frame (metres, radians). ur_rtde poses are
``[x, y, z, rx, ry, rz]``, metres and a rotation vector (rad), in Base. TCP = flange · ``RigConfig.tcp_offset``
(ur_rtde ``setTcp``). 4x4 transforms are metres unless the name ends in ``_mm``.

Two kinematic models, which is how an arm's own calibration error is simulated:

- the controller's NOMINAL model (``scene.model``, never modified; equal to ``mapcal.kinematics.fk_dh`` with the
  published DH table): inverse kinematics, moveL path planning and the reported TCP pose use only this;
- the PHYSICAL model: a copy of ``scene.model`` whose fixed link transforms carry a seeded DH perturbation
  (SD ``dh_error_m`` on a and d, ``dh_error_rad`` on the joint zero offsets θ and on α). MuJoCo simulates this
  arm, so its dynamics, collisions, the probe's image site and every ``true_*`` accessor are the physical arm.
  Link i's error is the constant ``E_i = C_i⁻¹ · Rz(δθ) Tz(d+δd) Tx(a+δa) Rx(α+δα)`` (C_i the nominal link
  constant) inserted at DH frame i, i.e. applied to the bodies (and, on the last link, the sites) that hang
  from joint i's body; then physical FK(q) = fk_dh(q + δθ, perturbed table) exactly.

Encoders read the physical joint angles, plus white noise (``encoder_noise_rad``, redrawn once per physics step
that passes, so reads between steps agree; quantised to ``encoder_counts_per_turn``), minus an unmeasured per-motion transmission offset that models
``robot_repeatability_mm`` (ISO 9283 RP, σ = RP / 3.616): after each motion the true TCP sits ``N(0, σ²)`` per
axis (pure translation) away
from where the encoders say it is. The reported TCP pose is nominal FK of the encoder reading.

Motions are synchronous (``move_j``, ``move_l``) or started and stepped (``start_move_j``/``start_move_l`` then
``advance``; ``stop`` decelerates) for a controller emulator. The set-point profile is sampled at every physics
step and fed to the model's position servos (kp, kv), with gravity compensated by the model (``gravcomp``) and
the controller's feed-forward added through the set-point: ctrl = q_ref + [(kv + b)·q̇_ref + M·q̈_ref] / kp.
(Without it the kv = 400 N·m·s/rad servo lags ~8 mrad at 0.4 rad/s and is still ~0.2 mm off after a 50 ms
settle.) Contacts (``scene.collisions``) are checked after every physics step: :class:`ProtectiveStop`."""

from __future__ import annotations

from envs.scene import Scene, collisions
import copy
import math

from scipy.spatial.transform import Rotation
import mujoco
import numpy as np

from mapcal.calibration.geometry import pose_to_transform_m, transform_m_to_pose
from mapcal.config import Config
from mapcal.kinematics import DH, dh_table, fk_dh
from mapcal.motion import MOVEL_ANGULAR_PER_LINEAR, sample_trapezoid, trapezoid

from .dh import _perturb_model, perturbed_dh
from .errors import MotionLimitError, ProtectiveStop, UnreachableError
from .limits import FF_INERTIA_SAMPLE_S, JOINT_ACCEL_LIMIT, JOINT_SPEED_LIMIT, PATH_TOL_M, PATH_TOL_RAD, STOPJ_DECELERATION, TOOL_ACCEL_LIMIT, TOOL_SPEED_LIMIT
from .mjconv import _rotvec
from .motion import Motion, PoseCheck, _hermite


def _fast_index(idx):
    """A slice for contiguous ascending indices (cheaper in the physics loop), else the index array."""
    idx = np.asarray(idx, int)
    return slice(int(idx[0]), int(idx[-1]) + 1) if np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))) else idx


class SimulatedArm:
    """A simulated UR arm on ``scene`` (see module doc). ``rng`` seeds the DH error, encoder noise and
    repeatability (independent child streams); ``timestep`` overrides the physics step (s)."""

    def __init__(self, scene: Scene, config: Config | None = None, rng: np.random.Generator | None = None, *,
                 timestep: float | None = None):
        self.scene = scene
        self.config = Config() if config is None else config
        self.rig, self.sim = self.config.rig, self.config.simulation
        rng = np.random.default_rng(0) if rng is None else rng
        rng_dh, self._rng_encoder, self._rng_repeat = rng.spawn(3)
        self.dh: DH = dh_table(scene.robot)
        self.nominal_model = scene.model  # the controller's model; never modified
        self._ik_data = mujoco.MjData(self.nominal_model)

        # physical arm: a perturbed copy
        s = self.sim
        self.true_dh_delta = np.column_stack([
            rng_dh.normal(scale=s.dh_error_rad, size=6), rng_dh.normal(scale=s.dh_error_m, size=6),
            rng_dh.normal(scale=s.dh_error_m, size=6), rng_dh.normal(scale=s.dh_error_rad, size=6)])
        self.model = copy.deepcopy(scene.model)
        if timestep is not None:
            self.model.opt.timestep = float(timestep)
        if np.any(self.true_dh_delta):
            _perturb_model(self.model, scene, self.dh, self.true_dh_delta)
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)

        m = self.model
        self._qadr = _fast_index(scene.qpos_adr)
        self._dof = scene.dof_adr
        self._act = _fast_index([m.actuator(n).id for n in scene.actuator_names])
        self._site = m.site(scene.flange_site).id
        jid = [m.joint(n).id for n in scene.joint_names]
        limited = m.jnt_limited[jid] > 0
        self._lo = np.where(limited, m.jnt_range[jid, 0], -2 * np.pi)  # rad; UR joints: ±360°
        self._hi = np.where(limited, m.jnt_range[jid, 1], 2 * np.pi)
        try:
            lim = scene.limits()
            self.joint_speed_limit = np.asarray(lim["joint_speed_limit"], float)  # rad/s
            self.joint_accel_limit = np.asarray(lim["joint_accel_limit"], float)  # rad/s²
        except KeyError:  # a robot model without the custom numerics
            self.joint_speed_limit = np.full(6, JOINT_SPEED_LIMIT)
            self.joint_accel_limit = np.full(6, JOINT_ACCEL_LIMIT)
        # servo feed-forward: the position actuators' kp, kv and the joint damping b, per arm joint
        kp = m.actuator_gainprm[self._act, 0]
        kv = -m.actuator_biasprm[self._act, 2]
        self._inv_kp = 1.0 / kp
        self._ff_vel = (kv + m.dof_damping[self._dof]) / kp
        self._dyn_data = mujoco.MjData(self.model)  # scratch for the feed-forward's inertia matrix
        dof_fast = _fast_index(self._dof)
        self._dof_block = (dof_fast, dof_fast) if isinstance(dof_fast, slice) else np.ix_(self._dof, self._dof)
        self._eye6 = np.eye(6)

        self._T_ft = np.asarray(scene.tcp_in_flange, float)  # TCP in flange, metres
        self._T_tf = np.linalg.inv(self._T_ft)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._check_nominal_model()

        #: after each motion has settled, put the physical joints exactly at the servo set-point (the settling
        #: residual is about 1 um); the protocol sets it so that a resumed run repeats an uninterrupted one exactly
        self.snap_settled = False
        self._nstep = 0
        self._motion: Motion | None = None
        self.last_motion: Motion | None = None
        self._sample_key = -1
        self._sample_q = None
        self.protective_stopped = False
        self._ignored: set = set()
        self.reset()

    # ------------------------------------------------------------------------------------- state, time
    @property
    def sim_time_s(self) -> float:
        """Simulated seconds since construction."""
        return self._nstep * self.dt

    @property
    def is_moving(self) -> bool:
        """True while a started motion (profile or settle phase) has steps left."""
        return self._motion is not None and not self._motion.done

    def set_tcp(self, tcp_offset) -> None:
        """ur_rtde ``setTcp``: the TCP's pose in the flange frame, ``[x, y, z, rx, ry, rz]`` (m, rotvec)."""
        offset = np.asarray(tcp_offset, dtype=float)
        self._T_ft = pose_to_transform_m(offset)
        self._T_tf = np.linalg.inv(self._T_ft)

    def reseed(self, rng: np.random.Generator) -> None:
        """Replace the encoder-noise and repeatability streams (the protocol keys them by the pose, group and point, so
        a resumed run draws the same errors as an uninterrupted one). The DH error stays as built."""
        self._rng_encoder, self._rng_repeat = rng.spawn(2)

    def reset(self, q: np.ndarray | None = None) -> None:
        """Put the arm at rest at joints ``q`` (rad; default home) without simulating; clears any motion and
        protective stop. Simulated time keeps running from where it was."""
        q = np.asarray(self.scene.home_q if q is None else q, float)
        d = self.data
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        d.qfrc_applied[:] = 0.0
        d.qpos[self._qadr] = q
        d.ctrl[self._act] = q
        mujoco.mj_forward(self.model, d)
        self._q_ref = q.copy()
        self._delta = np.zeros(6)
        self._motion = None
        self.protective_stopped = False
        self._sample_key = -1

    def _check_nominal_model(self) -> None:
        """The scene's arm must be the DH model with world = Base: compare with closed-form FK."""
        rng = np.random.default_rng(12345)
        d = self._ik_data
        for q in (np.asarray(self.scene.home_q, float), rng.uniform(-np.pi, np.pi, 6)):
            d.qpos[self._qadr] = q
            mujoco.mj_kinematics(self.nominal_model, d)
            T = fk_dh(q, self.dh)
            err = max(np.abs(d.site_xpos[self._site] - T[:3, 3]).max(),
                      np.abs(d.site_xmat[self._site].reshape(3, 3) - T[:3, :3]).max())
            if err > 1e-9:
                raise RuntimeError(f"the scene's arm model differs from the {self.dh.name} DH table by {err:.3g} "
                                   "(world must be the Base frame and the flange site the DH flange)")

    # ---------------------------------------------------------------------------------------- readback
    def _reading(self) -> np.ndarray:
        """The encoder sample of the current physics step (rad)."""
        if self._sample_key != self._nstep:
            q = self.data.qpos[self._qadr] - self._delta
            if self.sim.encoder_noise_rad > 0:
                q = q + self._rng_encoder.normal(scale=self.sim.encoder_noise_rad, size=6)
            if self.sim.encoder_counts_per_turn:  # the encoder's resolution
                lsb = 2 * np.pi / self.sim.encoder_counts_per_turn
                q = np.round(q / lsb) * lsb
            self._sample_q = q
            self._sample_key = self._nstep
        return self._sample_q.copy()

    def get_actual_q(self) -> np.ndarray:
        """Joint encoder readings (rad), like ur_rtde ``getActualQ``."""
        return self._reading()

    def get_actual_qd(self) -> np.ndarray:
        """Joint speeds (rad/s)."""
        return self.data.qvel[self._dof].copy()

    def get_target_q(self) -> np.ndarray:
        """The controller's current joint set-point (rad), like ``getTargetQ``."""
        return self._q_ref.copy()

    def get_actual_tcp_pose(self) -> np.ndarray:
        """TCP pose as the controller reports it (``getActualTCPPose``): nominal FK of the encoder readings,
        ur_rtde pose (m, rotvec) in Base."""
        return self.forward_kinematics(self._reading())

    def forward_kinematics(self, q: np.ndarray | None = None) -> np.ndarray:
        """Nominal (controller) FK: TCP pose(s) (..., 6) in Base, m + rotvec, for joints (..., 6) (default:
        the encoder reading), like ``getForwardKinematics``."""
        q = self._reading() if q is None else np.asarray(q, float)
        return transform_m_to_pose(self.tcp_transforms(q))

    def tcp_transforms(self, q: np.ndarray) -> np.ndarray:
        """Nominal (controller) FK as transforms: TCP in Base (..., 4, 4), metres, for joints (..., 6) rad."""
        return fk_dh(np.asarray(q, float), self.dh) @ self._T_ft

    def stop(self, deceleration: float = STOPJ_DECELERATION) -> None:
        """Decelerate a started motion to rest in joint space at ``deceleration`` (rad/s², ``stopJ``), then
        settle; nothing to do when the arm is at rest. Call :meth:`advance` to run it."""
        mo = self._motion
        if mo is None or mo.done or mo.index >= mo.n_move:
            return
        if not 0 < deceleration <= JOINT_ACCEL_LIMIT:
            raise MotionLimitError(f"stop deceleration must be in (0, {JOINT_ACCEL_LIMIT}] rad/s², got {deceleration}")
        k = mo.index - 1
        q0 = mo.q[k] if k >= 0 else self._q_ref
        v0 = mo.qd[k] if k >= 0 else np.zeros(6)
        T = float(np.abs(v0).max()) / deceleration
        n = max(int(math.ceil(T / self.dt - 1e-9)), 0)
        t = np.minimum(np.arange(1, n + 1) * self.dt, T)[:, None]
        if n:
            q = q0 + v0 * t - 0.5 * (v0 / T) * t * t
            qd = v0 * (1 - t / T)
            qdd = np.broadcast_to(-v0 / T, q.shape).copy()
            qdd[-1] = 0.0
        else:
            q, qd, qdd = np.empty((0, 6)), np.empty((0, 6)), np.empty((0, 6))
        delta = self._delta.copy()
        self._motion = self._with_settle("stop", q, qd, qdd, q[-1] if n else q0, delta, delta, np.ones(n))
        self.last_motion = self._motion

    # -------------------------------------------------------------------------------------- truth (eval)
    def true_q(self) -> np.ndarray:
        """TRUTH: physical joint angles (rad). Evaluation only."""
        return self.data.qpos[self._qadr].copy()

    def true_flange_in_base(self) -> np.ndarray:
        """TRUTH: physical flange pose in Base, 4x4 m. Evaluation only."""
        return self.scene.site_pose(self.data, self.scene.flange_site)

    def true_tcp_pose(self) -> np.ndarray:
        """TRUTH: physical TCP pose in Base, ur_rtde pose (m, rotvec). Evaluation only."""
        return transform_m_to_pose(self.true_flange_in_base() @ self._T_ft)

    def true_image_to_base_mm(self) -> np.ndarray:
        """TRUTH: the image frame in Base, 4x4 mm. Evaluation only."""
        T = self.scene.site_pose(self.data, self.scene.image_site)
        T[:3, 3] *= 1e3
        return T

    def true_image_to_tcp_mm(self) -> np.ndarray:
        """TRUTH: the image frame in the physical TCP frame, 4x4 mm (= scene.true_image_to_tcp_mm)."""
        T_tcp = self.true_flange_in_base() @ self._T_ft
        T = np.linalg.inv(T_tcp) @ self.scene.site_pose(self.data, self.scene.image_site)
        T[:3, 3] *= 1e3
        return T

    def true_element_in_base_mm(self) -> np.ndarray:
        """TRUTH: the PZT element centre in Base, mm. Evaluation only."""
        return self.data.site(self.scene.element_site).xpos * 1e3

    def true_fk(self, q: np.ndarray) -> np.ndarray:
        """TRUTH: physical flange pose(s) (..., 4, 4) m for physical joints q, closed form (perturbed DH)."""
        q = np.asarray(q, float)
        return fk_dh(q + self.true_dh_delta[:, 0], perturbed_dh(self.dh, self.true_dh_delta))

    # ------------------------------------------------------------------------------ inverse kinematics
    def inverse_kinematics(self, tcp_pose: np.ndarray, q_seed: np.ndarray | None = None, *,
                           tol_m: float = 1e-10, tol_rad: float = 1e-9, max_iter: int = 100) -> np.ndarray:
        """Joints q (6,) rad that put the TCP at ``tcp_pose`` (ur_rtde pose in Base, m + rotvec) in the
        nominal model: damped least squares on ``mj_jacSite`` from ``q_seed`` (default: the current set-point),
        so it converges to the nearest branch. Raises :class:`UnreachableError`."""
        T = pose_to_transform_m(np.asarray(tcp_pose, float))
        seed = self._q_ref if q_seed is None else np.asarray(q_seed, float)
        return self._ik(T @ self._T_tf, seed, tol_m, tol_rad, max_iter, tcp_pose)

    def _ik(self, T_flange: np.ndarray, seed: np.ndarray, tol_m=1e-10, tol_rad=1e-9, max_iter=100,
            pose_for_msg=None) -> np.ndarray:
        m, d = self.nominal_model, self._ik_data
        sid, qadr, dof = self._site, self._qadr, self._dof
        jacp, jacr = self._jacp, self._jacr
        p_t, R_t = T_flange[:3, 3], T_flange[:3, :3]
        q = np.minimum(np.maximum(np.array(seed, float), self._lo), self._hi)
        J = np.empty((6, 6))
        e = np.empty(6)
        best = np.inf
        stall = 0
        for _ in range(max_iter):
            d.qpos[qadr] = q
            mujoco.mj_kinematics(m, d)
            e[:3] = p_t - d.site_xpos[sid]
            e[3:] = _rotvec(R_t @ d.site_xmat[sid].reshape(3, 3).T)
            ep, er = math.sqrt(e[:3] @ e[:3]), math.sqrt(e[3:] @ e[3:])
            if ep <= tol_m and er <= tol_rad:
                return q
            err = ep + er
            if err < 0.999 * best:
                best, stall = err, 0
            else:
                stall += 1
                if stall > 15:
                    break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            J[:3], J[3:] = jacp[:, dof], jacr[:, dof]
            lam2 = (1e-2 * min(1.0, err)) ** 2
            dq = np.linalg.solve(J.T @ J + lam2 * self._eye6, J.T @ e)
            step = np.abs(dq).max()
            if step > 0.3:
                dq *= 0.3 / step
            q = np.minimum(np.maximum(q + dq, self._lo), self._hi)
        pose = transform_m_to_pose(T_flange @ self._T_ft) if pose_for_msg is None else pose_for_msg
        raise UnreachableError(
            f"TCP pose {np.array2string(np.asarray(pose), precision=4, separator=', ')} (m, rotvec) is unreachable "
            f"for the {self.dh.name.upper()} from joints {np.array2string(seed, precision=3, separator=', ')}: "
            f"IK stopped {ep * 1e3:.3g} mm / {math.degrees(er):.3g}° away; move the pose into the workspace")

    def check_poses(self, tcp_poses: np.ndarray, q_seed: np.ndarray | None = None, *, chain: bool = False
                    ) -> list[PoseCheck]:
        """Reachability and contacts at the target (nominal model, ``scene.collisions``) of poses (N, 6)
        (ur_rtde, Base). Each IK starts at ``q_seed`` (default: the current set-point), or at the previous
        solution with ``chain``."""
        poses = np.atleast_2d(np.asarray(tcp_poses, float))
        seed = self._q_ref.copy() if q_seed is None else np.asarray(q_seed, float)
        out = []
        m, d = self.nominal_model, self._ik_data
        for i, pose in enumerate(poses):
            try:
                q = self.inverse_kinematics(pose, seed)
            except UnreachableError as exc:
                out.append(PoseCheck(i, False, None, (), str(exc)))
                continue
            d.qpos[self._qadr] = q
            mujoco.mj_fwdPosition(m, d)
            pairs = tuple(collisions(m, d, self.scene))
            out.append(PoseCheck(i, True, q, pairs, f"contact: {pairs}" if pairs else ""))
            if chain:
                seed = q
        return out

    def _tcp_jacobian(self, q: np.ndarray) -> np.ndarray:
        """6x6 Jacobian (world linear at the TCP point; world angular) of the nominal model at q."""
        m, d = self.nominal_model, self._ik_data
        d.qpos[self._qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._site)
        R = d.site_xmat[self._site].reshape(3, 3)
        r = R @ self._T_ft[:3, 3]  # flange → TCP, Base
        jp, jr = self._jacp[:, self._dof], self._jacr[:, self._dof]
        skew_r = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        return np.vstack([jp - skew_r @ jr, jr])  # v_tcp = v_flange + ω × r

    # ------------------------------------------------------------------------------------------ motions
    def _check_ready(self) -> None:
        if self.protective_stopped:
            raise ProtectiveStop("the arm is in a protective stop; call unlock_protective_stop() first")
        if self.is_moving:
            raise MotionLimitError("a motion is still running; advance() it to the end or stop() it first")

    def _repeatability_offset(self, q_target: np.ndarray) -> np.ndarray:
        """A new transmission offset (rad) that moves the true TCP by N(0, σ²) per axis (no rotation) at q."""
        sigma = self.sim.repeatability_sd_mm * 1e-3
        if sigma <= 0:
            return np.zeros(6)
        dp = self._rng_repeat.normal(scale=sigma, size=3)
        J = self._tcp_jacobian(q_target)
        return np.linalg.lstsq(J, np.concatenate([dp, np.zeros(3)]), rcond=1e-8)[0]

    def _with_settle(self, kind, q, qd, qdd, target_q, delta0, delta1, progress, **extra) -> Motion:
        n_settle = int(round(self.sim.settle_time_s / self.dt))
        n_move = len(q)
        target_q = np.asarray(target_q, float)
        q = np.vstack([q, np.broadcast_to(target_q, (n_settle, 6))])
        zeros = np.zeros((n_settle, 6))
        qd, qdd = np.vstack([qd, zeros]), np.vstack([qdd, zeros])
        p = np.concatenate([progress, np.ones(n_settle)])
        delta = delta0 + p[:, None] * (delta1 - delta0)
        t = np.arange(1, len(q) + 1) * self.dt
        return Motion(kind, t, q, qd, qdd, n_move, delta, target_q, q_actual=np.full((len(q), 6), np.nan), **extra)

    def plan_move_j(self, q: np.ndarray, speed: float = 1.05, acceleration: float = 1.4) -> Motion:
        """A synchronised trapezoidal joint motion from the current set-point to ``q`` (rad): the joint with
        the longest travel runs the trapezoid (``speed`` rad/s, ``acceleration`` rad/s²), the others scale."""
        q1 = np.asarray(q, float)
        if q1.shape != (6,) or not np.all(np.isfinite(q1)):
            raise MotionLimitError(f"moveJ needs 6 finite joint angles (rad), got {q!r}")
        vmax, amax = float(self.joint_speed_limit.min()), float(self.joint_accel_limit.min())
        if not 0 < speed <= vmax:
            raise MotionLimitError(f"moveJ speed {speed} rad/s is outside (0, {vmax:.4g}] (180°/s)")
        if not 0 < acceleration <= amax:
            raise MotionLimitError(f"moveJ acceleration {acceleration} rad/s² is outside (0, {amax:g}]")
        if np.any(q1 < self._lo) or np.any(q1 > self._hi):
            raise UnreachableError(f"moveJ target {np.array2string(q1, precision=4)} is outside the joint limits "
                                   f"±{math.degrees(self._hi.max()):.0f}°")
        q0 = self._q_ref.copy()
        dq = q1 - q0
        dist = float(np.abs(dq).max())
        T, ta, vp = trapezoid(dist, speed, acceleration)
        n = int(math.ceil(T / self.dt - 1e-9)) if dist > 0 else 0
        t = np.minimum(np.arange(1, n + 1) * self.dt, T)
        s, sd, sdd = sample_trapezoid(t, dist, acceleration, T, ta, vp)
        u = s / dist if dist > 0 else s
        scale = dq / dist if dist > 0 else dq
        qs = q0 + u[:, None] * dq
        if n:
            qs[-1] = q1
        delta1 = self._repeatability_offset(q1)
        return self._with_settle("movej", qs, sd[:, None] * scale, sdd[:, None] * scale, q1,
                                 self._delta.copy(), delta1, u)

    def plan_move_l(self, tcp_pose: np.ndarray, speed: float = 0.25, acceleration: float = 1.2) -> Motion:
        """A straight-line TCP motion (Base frame) from the current set-point to ``tcp_pose`` (ur_rtde pose):
        trapezoid on the translation (``speed`` m/s, ``acceleration`` m/s²) and one on the rotation angle
        (×4 rad/s per m/s), the longer sets the time; orientation by slerp. Joint set-points come from IK
        knots (refined until cubic Hermite joint interpolation stays within 1 µm / 1 µrad of the line)."""
        pose1 = np.asarray(tcp_pose, float)
        if pose1.shape != (6,) or not np.all(np.isfinite(pose1)):
            raise MotionLimitError(f"moveL needs a 6-element pose [x, y, z, rx, ry, rz], got {tcp_pose!r}")
        if not 0 < speed <= TOOL_SPEED_LIMIT:
            raise MotionLimitError(f"moveL speed {speed} m/s is outside (0, {TOOL_SPEED_LIMIT}]")
        if not 0 < acceleration <= TOOL_ACCEL_LIMIT:
            raise MotionLimitError(f"moveL acceleration {acceleration} m/s² is outside (0, {TOOL_ACCEL_LIMIT}]")
        q0 = self._q_ref.copy()
        T0 = fk_dh(q0, self.dh) @ self._T_ft
        T1 = pose_to_transform_m(pose1)
        q1 = self._ik(T1 @ self._T_tf, q0, pose_for_msg=pose1)
        dp = T1[:3, 3] - T0[:3, 3]
        w = _rotvec(T0[:3, :3].T @ T1[:3, :3])  # body-frame rotation vector of the move
        L, theta = float(np.linalg.norm(dp)), float(np.linalg.norm(w))
        k = MOVEL_ANGULAR_PER_LINEAR
        lin, rot = trapezoid(L, speed, acceleration), trapezoid(theta, k * speed, k * acceleration)
        if lin[0] >= rot[0]:
            (T, ta, vp), dist, acc = lin, L, acceleration
        else:
            (T, ta, vp), dist, acc = rot, theta, k * acceleration

        def line(u):
            """Target flange transforms (N, 4, 4) at path parameters u."""
            u = np.asarray(u, float)
            out = np.empty((len(u), 4, 4))
            out[:, :3, :3] = T0[:3, :3] @ Rotation.from_rotvec(u[:, None] * w).as_matrix()
            out[:, :3, 3] = T0[:3, 3] + u[:, None] * dp
            out[:, 3] = (0, 0, 0, 1)
            return out @ self._T_tf

        twist = np.concatenate([dp, T0[:3, :3] @ w])  # TCP velocity along the line per unit u (Base)
        us, qs, dqs = self._line_knots(line, twist, q0, q1, pose1)
        n = int(math.ceil(T / self.dt - 1e-9)) if dist > 0 else 0
        t = np.minimum(np.arange(1, n + 1) * self.dt, T)
        s, sd, sdd = sample_trapezoid(t, dist, acc, T, ta, vp)
        scale = 1.0 / dist if dist > 0 else 0.0
        u, ud, udd = s * scale, sd * scale, sdd * scale
        q_sp, dq_du, d2q_du2 = _hermite(us, qs, dqs, u)
        if n:
            q_sp[-1] = q1
        qd = dq_du * ud[:, None]
        qdd = d2q_du2 * (ud * ud)[:, None] + dq_du * udd[:, None]
        speeds = np.abs(qd).max(axis=0) if n else np.zeros(6)
        over = speeds > self.joint_speed_limit * (1 + 1e-9)
        if np.any(over):
            j = int(np.argmax(speeds / self.joint_speed_limit))
            raise MotionLimitError(
                f"moveL to {np.array2string(pose1, precision=4, separator=', ')} would drive "
                f"{self.scene.joint_names[j].split('/')[-1]} at {math.degrees(speeds[j]):.0f}°/s (limit "
                f"{math.degrees(self.joint_speed_limit[j]):.0f}°/s; near a singularity?): "
                "lower the speed or use moveJ")
        delta1 = self._repeatability_offset(q1)
        return self._with_settle("movel", q_sp, qd, qdd, q1, self._delta.copy(), delta1, u,
                                 target_pose=pose1, knots=(us, qs, dqs))

    def _line_knots(self, line, twist, q0, q1, pose1, max_depth: int = 12):
        """IK knots (u, q, dq/du) along a Cartesian line, dq/du = J⁻¹·twist, refined until cubic Hermite
        interpolation between neighbours stays within PATH_TOL of the line (checked at s = 1/4, 1/2, 3/4 of
        each segment with the closed-form FK)."""
        probe_s = np.array([0.25, 0.5, 0.75])
        def slope(q):
            J = self._tcp_jacobian(q)
            try:
                return np.linalg.solve(J, twist)
            except np.linalg.LinAlgError:  # singular: the knot check then decides
                return np.linalg.lstsq(J, twist, rcond=1e-10)[0]

        us, qs, dqs, ok = [0.0, 1.0], [q0, q1], [slope(q0), slope(q1)], [False]
        for _ in range(max_depth):
            todo = [i for i, good in enumerate(ok) if not good]
            if not todo:
                break
            u_chk = np.concatenate([us[i] + probe_s * (us[i + 1] - us[i]) for i in todo])
            q_chk = _hermite(np.array(us), np.array(qs), np.array(dqs), u_chk)[0]
            target = line(u_chk)
            got = fk_dh(q_chk, self.dh)
            ep = np.linalg.norm(got[:, :3, 3] - target[:, :3, 3], axis=1)
            Rerr = np.einsum("nji,njk->nik", target[:, :3, :3], got[:, :3, :3])
            er = 0.5 * np.linalg.norm(np.stack([Rerr[:, 2, 1] - Rerr[:, 1, 2], Rerr[:, 0, 2] - Rerr[:, 2, 0],
                                                Rerr[:, 1, 0] - Rerr[:, 0, 1]], axis=1), axis=1)
            bad = ((ep > PATH_TOL_M) | (er > PATH_TOL_RAD)).reshape(len(todo), 3).any(axis=1)
            new_us, new_qs, new_dqs, new_ok = [us[0]], [qs[0]], [dqs[0]], []
            j = 0
            for i in range(len(ok)):
                if ok[i]:
                    new_ok.append(True)
                else:
                    if not bad[j]:
                        new_ok.append(True)
                    else:
                        um = 0.5 * (us[i] + us[i + 1])
                        q_lin = q_chk[3 * j + 1]
                        qm = self._ik(line([um])[0], q_lin, pose_for_msg=pose1)
                        if np.abs(qm - q_lin).max() > 0.5:
                            raise UnreachableError(
                                f"the straight line to TCP pose {np.array2string(pose1, precision=4, separator=', ')}"
                                " passes through a singularity or a change of arm configuration; use moveJ or split it")
                        new_us.append(um)
                        new_qs.append(qm)
                        new_dqs.append(slope(qm))
                        new_ok += [False, False]
                    j += 1
                new_us.append(us[i + 1])
                new_qs.append(qs[i + 1])
                new_dqs.append(dqs[i + 1])
            us, qs, dqs, ok = new_us, new_qs, new_dqs, new_ok
        if not all(ok):
            raise UnreachableError(f"the straight line to TCP pose {np.array2string(pose1, precision=4)} "
                                   "could not be followed in joint space (singularity?); use moveJ")
        return np.array(us), np.array(qs), np.array(dqs)

    def start_move_j(self, q: np.ndarray, speed: float = 1.05, acceleration: float = 1.4) -> Motion:
        """Plan a moveJ and start it (run it with :meth:`advance`)."""
        self._check_ready()
        self._start(self.plan_move_j(q, speed, acceleration))
        return self._motion

    def start_move_l(self, tcp_pose: np.ndarray, speed: float = 0.25, acceleration: float = 1.2) -> Motion:
        """Plan a moveL and start it (run it with :meth:`advance`)."""
        self._check_ready()
        self._start(self.plan_move_l(tcp_pose, speed, acceleration))
        return self._motion

    # ------------------------------------------------------------------------------- servoJ / speedJ
    def _set_point_velocity(self) -> np.ndarray:
        mo = self._motion
        return mo.qd[mo.index - 1].copy() if mo is not None and not mo.done and mo.index > 0 else np.zeros(6)

    def _replace(self, kind: str, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, target: np.ndarray) -> Motion:
        """Start a streamed motion in place of whatever runs (no braking in between; a servo/speed stream)."""
        if self.protective_stopped:
            raise ProtectiveStop("the arm is in a protective stop; call unlock_protective_stop() first")
        if np.any(target < self._lo) or np.any(target > self._hi):
            raise UnreachableError(f"{kind} target {np.array2string(target, precision=4)} is outside the joint "
                                   f"limits ±{math.degrees(self._hi.max()):.0f}°")
        delta = self._delta.copy()
        motion = self._with_settle(kind, q, qd, qdd, target, delta, delta, np.ones(len(q)))
        if self._motion is None or self._motion.done:
            self._start(motion)
        else:  # contacts already tolerated stay tolerated
            self._motion = self.last_motion = motion
        return motion

    def start_servo_j(self, q: np.ndarray, time_s: float) -> Motion:
        """servoJ: reach joint target ``q`` (rad) ``time_s`` s from now on a straight joint-space segment from
        the current set-point, then hold it. A step the joint speed limits can't make in ``time_s`` takes longer
        (the arm follows as fast as it may, as a servo loop that lags)."""
        q1 = np.asarray(q, float)
        if q1.shape != (6,) or not np.all(np.isfinite(q1)) or not time_s > 0:
            raise MotionLimitError(f"servoJ needs 6 finite joint angles (rad) and a time > 0 s, got {q!r}, {time_s!r}")
        q0 = self._q_ref.copy()
        time_s = max(float(time_s), float(np.max(np.abs(q1 - q0) / self.joint_speed_limit)))
        velocity = (q1 - q0) / time_s
        n = max(int(math.ceil(time_s / self.dt - 1e-9)), 1)
        u = np.minimum(np.arange(1, n + 1) * self.dt / time_s, 1.0)[:, None]
        qs = q0 + u * (q1 - q0)
        qd = np.broadcast_to(velocity, qs.shape).copy()
        qd[-1] = 0.0
        return self._replace("servoj", qs, qd, np.zeros_like(qs), q1)

    def start_speed_j(self, qd: np.ndarray, acceleration: float, horizon_s: float) -> Motion:
        """speedJ: from the current set-point velocity, reach joint velocities ``qd`` (rad/s) at
        ``acceleration`` (rad/s², the joint with the largest change sets the time) and keep them until
        ``horizon_s`` s from now (the controller extends the horizon while speedJ is on); then stop and hold."""
        v1 = np.asarray(qd, float)
        if v1.shape != (6,) or not np.all(np.isfinite(v1)) or not 0 < acceleration <= JOINT_ACCEL_LIMIT:
            raise MotionLimitError(f"speedJ needs 6 finite joint speeds (rad/s) and an acceleration in "
                                   f"(0, {JOINT_ACCEL_LIMIT}] rad/s², got {qd!r}, {acceleration!r}")
        if np.any(np.abs(v1) > self.joint_speed_limit):
            raise MotionLimitError(f"speedJ speeds {np.array2string(v1, precision=3)} rad/s exceed the joint speed limit")
        v0 = self._set_point_velocity()
        t_ramp = float(np.abs(v1 - v0).max()) / acceleration
        t_stop = float(np.abs(v1).max()) / STOPJ_DECELERATION  # past the horizon: a stopj, unless extended
        t_end = max(horizon_s, t_ramp)
        n = max(int(math.ceil((t_end + t_stop) / self.dt - 1e-9)), 1)
        t = (np.arange(1, n + 1) * self.dt)[:, None]
        ramp = np.minimum(t / t_ramp, 1.0) if t_ramp > 0 else np.ones_like(t)
        brake = np.clip((t_end + t_stop - t) / t_stop, 0.0, 1.0) if t_stop > 0 else np.ones_like(t)
        v = (v0 + ramp * (v1 - v0)) * brake
        qs = self._q_ref + np.cumsum(v, axis=0) * self.dt
        qdd = np.gradient(v, self.dt, axis=0) if n > 1 else np.zeros_like(v)
        return self._replace("speedj", qs, v, qdd, qs[-1])

    def move_j(self, q: np.ndarray, speed: float = 1.05, acceleration: float = 1.4) -> Motion:
        """moveJ to joints ``q`` (rad) and settle; blocks in simulated time. Returns the executed motion."""
        mo = self.start_move_j(q, speed, acceleration)
        self.advance(np.inf)
        return mo

    def move_l(self, tcp_pose: np.ndarray, speed: float = 0.25, acceleration: float = 1.2) -> Motion:
        """moveL to ``tcp_pose`` (ur_rtde pose, Base) and settle; blocks in simulated time."""
        mo = self.start_move_l(tcp_pose, speed, acceleration)
        self.advance(np.inf)
        return mo

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass (runs any started motion; otherwise holds position)."""
        self.advance(seconds, hold=True)

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop (dashboard ``unlock protective stop``)."""
        self.protective_stopped = False

    def _start(self, motion: Motion) -> None:
        self._motion = motion
        self.last_motion = motion
        self._ignored = set(collisions(self.model, self.data, self.scene)) if self.data.ncon else set()

    # ---------------------------------------------------------------------------------------- physics
    def advance(self, seconds: float, *, hold: bool = False) -> bool:
        """Simulate up to ``seconds`` (the rest of the started motion if inf). With ``hold`` also let time pass
        at rest after the motion. Returns True when no motion is left. Raises :class:`ProtectiveStop`."""
        m, d = self.model, self.data
        n_req = math.inf if math.isinf(seconds) else int(round(seconds / self.dt))
        done_steps = 0
        mo = self._motion
        if mo is not None and not mo.done:
            k0 = mo.index
            k1 = mo.n if math.isinf(n_req) else min(mo.n, k0 + n_req)
            ctrl = self._drive(mo)
            qact = mo.q_actual
            step = mujoco.mj_step
            n0 = self._nstep
            act, qadr = self._act, self._qadr
            for k in range(k0, k1):
                d.ctrl[act] = ctrl[k]
                step(m, d)
                qact[k] = d.qpos[qadr]
                if d.ncon:
                    self._nstep = n0 + k + 1 - k0
                    mo.index = k + 1
                    self._check_contacts(mo, k)
            self._nstep = n0 + k1 - k0
            done_steps = k1 - k0
            mo.index = k1
            self._q_ref = mo.q[k1 - 1].copy()
            self._delta = mo.delta[k1 - 1].copy()
            if mo.done:
                self._motion = None
                if self.snap_settled:  # drop the micrometre settling residual: the state no longer depends on the path
                    d.qpos[qadr] = self._q_ref + self._delta
                    d.qvel[:] = 0.0
                    d.qacc[:] = 0.0
        if hold and not math.isinf(n_req) and n_req > done_steps:
            d.ctrl[self._act] = self._q_ref + self._delta
            d.qfrc_applied[:] = 0.0
            for _ in range(n_req - done_steps):
                mujoco.mj_step(m, d)
            self._nstep += n_req - done_steps
        mujoco.mj_forward(m, d)  # mj_step leaves positions-dependent quantities one step behind qpos
        return self._motion is None

    def _drive(self, mo: Motion) -> np.ndarray:
        """Per-step servo set-points of a motion, computed once (rad): ctrl = q_ref + δ + [(kv + b)·q̇_ref +
        M(q_ref)·q̈_ref] / kp, the controller's velocity and inertia feed-forward through the position servo.
        M comes from the physical model at samples every FF_INERTIA_SAMPLE_S of the profile, interpolated."""
        if mo._drive is None:
            ctrl = mo.q + mo.delta + mo.qd * self._ff_vel
            n = mo.n_move
            if n and np.any(mo.qdd[:n]):
                n_samples = max(2, int(math.ceil(n * self.dt / FF_INERTIA_SAMPLE_S)) + 1)
                k_s = np.unique(np.linspace(0, n - 1, n_samples).round().astype(int))
                m, d = self.model, self._dyn_data
                Ms = np.empty((len(k_s), 6, 6))
                full = np.zeros((m.nv, m.nv))
                for j, k in enumerate(k_s):
                    d.qpos[self._qadr] = mo.q[k] + mo.delta[k]
                    mujoco.mj_kinematics(m, d)
                    mujoco.mj_comPos(m, d)
                    mujoco.mj_makeM(m, d)
                    mujoco.mj_fullM(m, d, full)
                    Ms[j] = full[self._dof_block]
                steps = np.arange(n)
                seg = np.clip(np.searchsorted(k_s, steps, side="right") - 1, 0, max(len(k_s) - 2, 0))
                if len(k_s) > 1:
                    w = ((steps - k_s[seg]) / (k_s[seg + 1] - k_s[seg]))[:, None, None]
                    M = (1 - w) * Ms[seg] + w * Ms[np.minimum(seg + 1, len(k_s) - 1)]
                else:
                    M = np.broadcast_to(Ms[0], (n, 6, 6))
                ctrl[:n] += np.einsum("nij,nj->ni", M, mo.qdd[:n]) * self._inv_kp
            mo._drive = np.ascontiguousarray(ctrl)
        return mo._drive

    def _check_contacts(self, mo: Motion, k: int) -> None:
        pairs = set(collisions(self.model, self.data, self.scene))
        self._ignored &= pairs  # contacts present at the start are tolerated until they clear
        new = sorted(pairs - self._ignored)
        if not new:
            return
        d = self.data
        self._delta = mo.delta[k].copy()
        d.qvel[:] = 0.0
        d.qfrc_applied[:] = 0.0
        q_now = d.qpos[self._qadr].copy()
        d.ctrl[self._act] = q_now
        mujoco.mj_forward(self.model, d)
        self._q_ref = q_now - self._delta
        self._motion = None
        self.protective_stopped = True
        t = self.sim_time_s
        raise ProtectiveStop(f"protective stop at t = {t:.3f} s: contact {', '.join(' / '.join(p) for p in new)}",
                             new, t, self._reading())
