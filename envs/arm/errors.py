"""What the simulated arm refuses or stops with: an unreachable pose, a motion over the limits, a protective stop."""

from __future__ import annotations

import numpy as np

from mapcal.errors import InputError, MapcalError


class UnreachableError(InputError):
    """A TCP pose (or a moveL path) that the arm's inverse kinematics cannot reach."""


class MotionLimitError(InputError):
    """A motion refused before it starts: speed/acceleration out of range, or joints that would exceed 180°/s."""


class ProtectiveStop(MapcalError, RuntimeError):
    """The arm touched something during a motion and stopped, as the real arm's protective stop would.

    ``pairs``: geom-name pairs in contact; ``sim_time_s``: when; ``q``: encoder joints where it stopped (rad).
    Further motions are refused until :meth:`SimulatedArm.unlock_protective_stop`."""

    def __init__(self, message: str, pairs=(), sim_time_s: float = float("nan"), q=None):
        super().__init__(message)
        self.pairs = tuple(pairs)
        self.sim_time_s = sim_time_s
        self.q = None if q is None else np.array(q)
