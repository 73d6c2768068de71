"""Gymnasium environment ``MapCal/UR5TRUS-v0``: the midplane-search task on the simulated rig.

The agent moves the probe by small TCP-frame displacements until the active element lies in the linear
array's midplane (elevation 0). It drives the same ``Arm`` / ``Receiver`` backends the protocol uses.

- action: ``Box(-1, 1, (6,))``, scaled to at most ``max_step_mm`` per translation axis and ``max_step_deg``
  per rotation axis, applied in the TCP frame;
- observation (``Dict``): ``tcp_pose`` (6,) m / rotvec as the controller reports it; ``amplitude`` (2,)
  received amplitude of the linear and convex arrays (0 where no arrival); ``linear_mm`` (2,) segmented
  lateral and range (0 where no arrival); ``biplane_mm`` (3,) segmented 3-D position (0 where unknown);
  ``found`` (2,) 1 where each array found the element; optionally ``channels`` (uint8 image, elements x
  decimated samples, of the linear array's envelope);
- reward: ``-|elevation| / 1 mm`` each step (truth, simulation only), ``+10`` on success, ``-10`` on a
  protective stop; terminated on success (``|elevation| < success_mm``) or a protective stop; truncated after
  ``max_steps``;
- ``reset(seed=...)`` randomises the element position (``element_jitter_mm``) and the probe's start
  (``start_jitter_mm`` along each image axis), so equal seeds give identical rollouts.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from mapcal.calibration.geometry import pose_to_transform_m, transform_m_to_pose
from mapcal.config import Config
from mapcal.acoustics.segmentation import segment

from .arm import ProtectiveStop, SimulatedArm
from .receiver import SimulatedReceiver
from .scene import build_scene, render

CHANNEL_IMAGE_SAMPLES = 256


class UR5TRUSEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        config: Config | None = None,
        render_mode: str | None = None,
        *,
        channel_image: bool = False,
        max_steps: int = 60,
        max_step_mm: float = 1.0,
        max_step_deg: float = 0.5,
        success_mm: float = 0.1,
        element_jitter_mm: float = 2.0,
        start_jitter_mm: float = 3.0,
        width: int = 480,
        height: int = 360,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.config = config or Config()
        self.render_mode = render_mode
        self.channel_image = channel_image
        self.max_steps, self.success_mm = max_steps, success_mm
        self.max_step_mm, self.max_step_deg = max_step_mm, max_step_deg
        self.element_jitter_mm, self.start_jitter_mm = element_jitter_mm, start_jitter_mm
        self.width, self.height = width, height
        self.scene = build_scene(self.config)
        self.arm: SimulatedArm | None = None
        self.receiver: SimulatedReceiver | None = None
        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        obs = {
            "tcp_pose": spaces.Box(-10.0, 10.0, shape=(6,), dtype=np.float64),
            "amplitude": spaces.Box(0.0, 1e6, shape=(2,), dtype=np.float64),  # input sample units (int16 counts)
            "linear_mm": spaces.Box(-1e3, 1e3, shape=(2,), dtype=np.float64),
            "biplane_mm": spaces.Box(-1e3, 1e3, shape=(3,), dtype=np.float64),
            "found": spaces.MultiBinary(2),
        }
        if channel_image:
            n_el = self.config.probe.linear.n_elements
            obs["channels"] = spaces.Box(0, 255, shape=(n_el, CHANNEL_IMAGE_SAMPLES), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs)
        self._steps = 0

    # ------------------------------------------------------------------------------------------- hooks
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng_arm, rng_rx = self.np_random.spawn(2)
        self.arm = SimulatedArm(self.scene, self.config, rng_arm)
        self.receiver = SimulatedReceiver(self.arm, self.config, rng_rx)
        # randomise the element on its post, then the probe's start around home
        body = self.arm.model.site_bodyid[self.arm.model.site(self.scene.element_site).id]
        self.arm.model.body_pos[body] += self.np_random.uniform(-1, 1, 3) * self.element_jitter_mm * 1e-3
        self.arm.reset()
        image_to_base = self.arm.true_image_to_base_mm()
        offset_image = self.np_random.uniform(-1, 1, 3) * self.start_jitter_mm
        start = pose_to_transform_m(self.arm.get_actual_tcp_pose())
        start[:3, 3] += image_to_base[:3, :3] @ offset_image * 1e-3
        self.arm.move_l(transform_m_to_pose(start))
        self._steps = 0
        observation, _ = self._observe()
        return observation, self._info()

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        current = pose_to_transform_m(self.arm.get_actual_tcp_pose())
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(np.radians(action[3:] * self.max_step_deg)).as_matrix()
        delta[:3, 3] = action[:3] * self.max_step_mm * 1e-3
        self._steps += 1
        stopped = False
        try:
            self.arm.move_l(transform_m_to_pose(current @ delta))
        except ProtectiveStop:
            stopped = True
        observation, _ = self._observe()
        elevation = abs(self._true_elevation_mm())
        success = elevation < self.success_mm and not stopped
        reward = -elevation + (10.0 if success else 0.0) - (10.0 if stopped else 0.0)
        terminated = bool(success or stopped)
        truncated = bool(self._steps >= self.max_steps and not terminated)
        return observation, float(reward), terminated, truncated, self._info(protective_stop=stopped)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render(self.scene, self.arm.data, self.width, self.height)

    def close(self):
        self.arm = self.receiver = None

    # ---------------------------------------------------------------------------------------- helpers
    def _true_elevation_mm(self) -> float:
        position, _ = self.receiver.element_in_image_mm()
        return float(position[2])

    def _info(self, **extra) -> dict:
        return {"true_elevation_mm": self._true_elevation_mm(), "sim_time_s": self.arm.sim_time_s, **extra}

    def _observe(self):
        data = self.receiver.acquire()
        seg = segment(data)
        ok_lin = bool(seg.ok[0])
        ok_3d = bool(seg.is3d[0])
        obs = {
            "tcp_pose": self.arm.get_actual_tcp_pose().astype(np.float64),
            "amplitude": np.array([seg.amplitude[0] if ok_lin else 0.0,
                                   seg.convex.amplitude[0] if seg.convex is not None and ok_3d else 0.0]),
            "linear_mm": np.nan_to_num(np.array([seg.lateral_mm[0], seg.range_mm[0]])),
            "biplane_mm": np.nan_to_num(seg.position_mm()[0]) if ok_3d else np.zeros(3),
            "found": np.array([ok_lin, ok_3d], dtype=np.int8),
        }
        obs["amplitude"] = np.maximum(np.nan_to_num(obs["amplitude"]), 0.0)
        if self.channel_image:
            env = np.abs(data.rf[0].astype(np.float32))
            n = env.shape[1] // CHANNEL_IMAGE_SAMPLES
            dec = env[:, : n * CHANNEL_IMAGE_SAMPLES].reshape(env.shape[0], CHANNEL_IMAGE_SAMPLES, n).max(axis=2)
            obs["channels"] = np.clip(dec / max(dec.max(), 1.0) * 255.0, 0, 255).astype(np.uint8)
        return obs, seg
