"""The Gymnasium environment: the checker passes, seeded rollouts repeat, rendering works headless."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers MapCal/UR5TRUS-v0)


@pytest.fixture(scope="module")
def env():
    e = gym.make("MapCal/UR5TRUS-v0", render_mode="rgb_array", channel_image=True, max_steps=5)
    yield e
    e.close()


@pytest.mark.slow
def test_check_env_passes(env):
    check_env(env.unwrapped, skip_render_check=False)


def _rollout(seed: int, n: int = 6):
    e = gym.make("MapCal/UR5TRUS-v0", max_steps=n)
    obs, info = e.reset(seed=seed)
    e.action_space.seed(seed)
    trace = [np.concatenate([obs["tcp_pose"], obs["amplitude"], obs["linear_mm"], [info["true_elevation_mm"]]])]
    for _ in range(n):
        obs, reward, terminated, truncated, info = e.step(e.action_space.sample())
        trace.append(np.concatenate([obs["tcp_pose"], obs["amplitude"], obs["linear_mm"], [reward]]))
        if terminated or truncated:
            break
    return np.array(trace)


def test_same_seed_same_rollout():
    a, b = _rollout(3), _rollout(3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, _rollout(4))


def test_reward_rises_toward_the_midplane():
    """Stepping along the image elevation axis toward the element raises the reward (truth-based)."""
    e = gym.make("MapCal/UR5TRUS-v0", max_steps=20, start_jitter_mm=0.0, element_jitter_mm=0.0)
    _, info = e.reset(seed=0)
    assert abs(info["true_elevation_mm"]) < 0.05  # home puts the element in the midplane
    inner = e.unwrapped
    # the image z axis is the TCP y axis for the default mount: move +2 mm along it and see the reward fall
    _, r_off, *_ = e.step(np.array([0, 1.0, 0, 0, 0, 0]))
    _, r_off2, *_ = e.step(np.array([0, 1.0, 0, 0, 0, 0]))
    assert r_off2 < r_off < 0
    _, r_back, *_ = e.step(np.array([0, -1.0, 0, 0, 0, 0]))
    assert r_back > r_off2
    assert inner.arm.sim_time_s > 0


def test_render_rgb_array(env):
    env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not a blank image
