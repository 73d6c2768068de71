"""The simulation's noise is keyed by the pose (its group and point in the plan), not by the order the poses are
visited: the plan's travel-time optimiser breaks near-ties in its visiting order differently under a micrometre
change of the rig (the error budget's encoder quantisation reordered seed 7's 135 poses), and with the noise keyed by
acquisition index every pose then drew another pose's noise, so the budget's cells stopped being common random
numbers (the encoder's 24 urad moved X by 0.13 mm RMS over 10 seeds; keyed by pose 0.026 mm)."""

from __future__ import annotations

import numpy as np

from mapcal.calibration.geometry import pose_to_transform_m, transform_m_to_pose
from mapcal.cli.rig import make_rig
from mapcal.config import load_config
from mapcal.protocol.acquire import capture

from conftest import ROOT


def _rf(cap) -> np.ndarray:
    data = cap.data() if callable(cap.data) else cap.data
    return np.asarray(data.rf, dtype=float)


def test_a_pose_draws_the_same_noise_whenever_it_is_visited():
    config = load_config(ROOT / "configs" / "sim.toml")
    first, second = make_rig(config, 3), make_rig(config, 3)
    home = first.arm.get_actual_tcp_pose()
    other = transform_m_to_pose(pose_to_transform_m(home) @ np.array(
        [[1, 0, 0, 0.002], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float))  # 2 mm along the TCP x axis
    a = capture(first, config, 0, 7, 1, home)  # visited first
    capture(second, config, 0, 3, 0, other)
    b = capture(second, config, 1, 7, 1, home)  # visited second: another index, the same pose
    c = capture(second, config, 2, 7, 2, home)  # the same place as another point of the plan: other noise
    np.testing.assert_allclose(b.tcp_pose, a.tcp_pose, atol=1e-9)  # the same repeatability and encoder draws
    # the same noise: equal to the ADC count but where the same signal rounds the other way (4 of 262144 samples)
    assert np.abs(_rf(b) - _rf(a)).max() <= 1.0 and np.mean(_rf(b) != _rf(a)) < 1e-3
    assert np.mean(_rf(c) != _rf(a)) > 0.5  # another point's noise (with the code before, b's was as different)
