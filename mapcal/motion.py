"""Motion timing of a UR controller, shared by the planner's estimate (mapcal.protocol.plan) and the simulated
arm (envs.arm), so the two cannot drift apart: time-optimal trapezoids and the moveL orientation rule.
Distances in m or rad, speeds per s, accelerations per s²."""

from __future__ import annotations

import math

import numpy as np

# moveL: the orientation gets its own trapezoid with ω = 4·v (rad/s per m/s) and ω̇ = 4·a; the longer of the two
# sets the time (UR forum, forum.universal-robots.com/t/movel-tool-angular-speed/15912; not in UR's manuals)
MOVEL_ANGULAR_PER_LINEAR = 4.0


def trapezoid(distance: float, speed: float, accel: float) -> tuple[float, float, float]:
    """Time-optimal trapezoid (triangle if short) over ``distance`` >= 0: (duration, accel time, peak speed)."""
    if distance <= 0.0:
        return 0.0, 0.0, 0.0
    ta = speed / accel
    if accel * ta * ta >= distance:  # never reaches cruise speed
        ta = math.sqrt(distance / accel)
        return 2.0 * ta, ta, accel * ta
    return 2.0 * ta + (distance - accel * ta * ta) / speed, ta, speed


def trapezoid_time(distance, speed: float, accel: float) -> np.ndarray:
    """The duration of :func:`trapezoid` (s), vectorised over ``distance`` >= 0 (any shape)."""
    d = np.maximum(np.asarray(distance, dtype=float), 0.0)
    d_ramp = speed * speed / accel  # distance of accelerating to speed and back
    return np.where(d < d_ramp, 2.0 * np.sqrt(d / accel), d / speed + speed / accel)


def sample_trapezoid(t: np.ndarray, distance: float, accel: float, duration: float, ta: float, vpeak: float):
    """Position, speed and acceleration of a :func:`trapezoid` profile at times ``t`` (clipped to [0, T])."""
    t = np.clip(np.asarray(t, float), 0.0, duration)
    tb = duration - t
    s = np.where(t < ta, 0.5 * accel * t * t,
                 np.where(tb < ta, distance - 0.5 * accel * tb * tb, 0.5 * accel * ta * ta + vpeak * (t - ta)))
    sd = np.where(t < ta, accel * t, np.where(tb < ta, accel * tb, vpeak))
    sdd = np.where(t < ta, accel, np.where(tb < ta, -accel, 0.0))
    sdd = np.where(t >= duration, 0.0, sdd)
    return s, sd, sdd
