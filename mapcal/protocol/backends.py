"""The small interfaces the protocol, the Gymnasium environment and the midplane search drive.

An ``Arm`` moves the probe and reports where it is, as a UR controller does (ur_rtde conventions: TCP poses
``[x, y, z, rx, ry, rz]`` in metres and rotation vector, Base frame; joints in rad). A ``Receiver`` returns the
channel data of one acquisition from both arrays. The simulated arm and receiver live in ``envs/``; the
physical ones talk to ur_rtde and to a lab's DAQ.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from mapcal.acoustics.channel_data import ChannelData


@runtime_checkable
class Arm(Protocol):
    def move_l(self, tcp_pose: np.ndarray, speed: float = 0.25, acceleration: float = 1.2) -> None:
        """Straight-line move of the TCP to ``tcp_pose`` (m, rotvec), speed m/s, acceleration m/s^2."""

    def move_j(self, q: np.ndarray, speed: float = 1.05, acceleration: float = 1.4) -> None:
        """Joint move to ``q`` (6,) rad, speed rad/s, acceleration rad/s^2."""

    def get_actual_tcp_pose(self) -> np.ndarray:
        """(6,) TCP pose as the controller reports it (m, rotvec, Base frame)."""

    def get_actual_q(self) -> np.ndarray:
        """(6,) joint angles from the encoders, rad."""

    def stop(self) -> None:
        """Stop any motion."""


@runtime_checkable
class Receiver(Protocol):
    def acquire(self) -> ChannelData:
        """One acquisition (n_acq = 1) of both arrays' channel data."""
