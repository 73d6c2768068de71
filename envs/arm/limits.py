"""The UR controller's motion limits the simulated arm enforces (rad, m, s), and its tolerances."""

from __future__ import annotations

import math


# ur_rtde's argument checks (rtde_control_interface.cpp); the joint limits are read from the model if present
JOINT_SPEED_LIMIT = math.pi  # rad/s (180°/s)
JOINT_ACCEL_LIMIT = 40.0  # rad/s²
TOOL_SPEED_LIMIT = 3.0  # m/s
TOOL_ACCEL_LIMIT = 150.0  # m/s²
STOPJ_DECELERATION = 2.0  # rad/s², ur_rtde stopJ default
PATH_TOL_M = 1e-6  # moveL: the joint-space (cubic Hermite) path between IK knots stays this close to the line
PATH_TOL_RAD = 1e-6
FF_INERTIA_SAMPLE_S = 0.05  # the inertia feed-forward evaluates M(q) this often along a profile (s)
