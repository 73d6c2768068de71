"""The simulated UR5/UR5e (a package: simulated.py holds :class:`SimulatedArm`; limits.py, errors.py,
motion.py, dh.py, mjconv.py what it is built from; the trapezoid timing it shares with the planner is
mapcal.motion)."""

from mapcal.motion import MOVEL_ANGULAR_PER_LINEAR, sample_trapezoid, trapezoid

from .dh import perturbed_dh
from .errors import MotionLimitError, ProtectiveStop, UnreachableError
from .limits import (FF_INERTIA_SAMPLE_S, JOINT_ACCEL_LIMIT, JOINT_SPEED_LIMIT, PATH_TOL_M, PATH_TOL_RAD,
                     STOPJ_DECELERATION, TOOL_ACCEL_LIMIT, TOOL_SPEED_LIMIT)
from .motion import Motion, PoseCheck
from .simulated import SimulatedArm

__all__ = ["FF_INERTIA_SAMPLE_S", "JOINT_ACCEL_LIMIT", "JOINT_SPEED_LIMIT", "MOVEL_ANGULAR_PER_LINEAR", "PATH_TOL_M",
           "PATH_TOL_RAD", "STOPJ_DECELERATION", "TOOL_ACCEL_LIMIT", "TOOL_SPEED_LIMIT", "Motion", "MotionLimitError",
           "PoseCheck", "ProtectiveStop", "SimulatedArm", "UnreachableError", "perturbed_dh", "sample_trapezoid",
           "trapezoid"]
