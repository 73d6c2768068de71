"""The composition root: the one place that builds a rig, simulated (envs/) or physical (ur_rtde and a DAQ
folder), and hands it to the protocol; the rig brings its own drawing (``Rig.links``, the rendered rig of the
report). Only the command line (and scripts) import this module, so the protocol, the outputs and the
simulation never import each other."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mapcal.calibration.geometry import retarget_image_to_tcp
from mapcal.config import Config
from mapcal.errors import InputError
from mapcal.medium import speed_of_sound
from mapcal.probe import cad_image_to_tcp_mm
from mapcal.protocol.hardware import NpzDirectoryReceiver, RigStopped, RtdeArm
from mapcal.protocol.loop import Rig


def make_rig(config: Config, seed: int) -> Rig:
    """Backends from ``config.backend`` (simulation: scene with a seeded mount error, arm, receiver)."""
    b = config.backend
    if b.arm == "sim":
        from envs.arm import SimulatedArm
        from envs.receiver import SimulatedReceiver
        from envs.scene import build_scene, random_mount_error

        rng_mount, rng_arm, rng_water = np.random.default_rng([seed, 0]).spawn(3)
        scene = build_scene(config, random_mount_error(rng_mount, config.simulation))
        arm = SimulatedArm(scene, config, rng_arm)
        arm.snap_settled = True  # a resumed run then repeats an uninterrupted one exactly
        error_c = config.simulation.water_temperature_error_c
        water_c = config.medium.temperature_c + float(rng_water.uniform(-error_c, error_c))
        from envs.probe_errors import draw_probe_errors

        probe_errors = draw_probe_errors(config, np.random.default_rng([seed, 4]))
        if b.receiver == "sim":
            receiver = SimulatedReceiver(arm, config, np.random.default_rng([seed, 1]), true_temperature_c=water_c,
                                         probe_errors=probe_errors)
        else:
            receiver = NpzDirectoryReceiver(_npz_dir(config), b.receiver_timeout_s, latest=b.npz_latest)

        def reseed(group: int, point: int) -> None:
            # keyed by the pose (its group and point), not the acquisition index: a plan visited in another order
            # (the travel-time optimiser breaks near-ties differently under a um change) draws the same errors
            arm.reseed(np.random.default_rng([seed, 2, group, point]))
            if isinstance(receiver, SimulatedReceiver):
                receiver.rng = np.random.default_rng([seed, 3, group, point])

        truth = {
            "image_to_tcp": arm.true_image_to_tcp_mm().tolist(),
            "element_in_base_mm": arm.true_element_in_base_mm().tolist(),
            "cad_image_to_tcp": cad_image_to_tcp_mm(config).tolist(),
            "tcp_offset": list(config.rig.tcp_offset),  # the TCP both X's are relative to (m, rotvec, flange frame)
            "mount_error": scene.mount_error_mm.tolist(),
            "dh_delta": arm.true_dh_delta.tolist(),
            "water_temperature_c": water_c,
            # the nuisances the calibration may estimate (calibration.json "nuisance"), true values
            "range_offset_mm": config.simulation.system_delay_s * speed_of_sound(config.medium) * 1e3,  # c assumed
            "range_scale": speed_of_sound(config.medium) / speed_of_sound(config.medium.model_copy(
                update={"temperature_c": water_c})) - 1.0,
            "system_delay_s": config.simulation.system_delay_s,
            **probe_errors.truth(config),
        }
        from envs.arm import ProtectiveStop
        from envs.links import sim_arm_links

        return Rig(arm, receiver, "sim", check=arm.check_poses, reseed=reseed, truth=truth,
                   stop_errors=(RigStopped, ProtectiveStop), links=lambda: sim_arm_links(arm))
    if b.receiver == "sim":
        raise InputError("backend.receiver = 'sim' needs backend.arm = 'sim'; the physical arm needs 'npz_dir'")
    receiver = NpzDirectoryReceiver(_npz_dir(config), b.receiver_timeout_s, latest=b.npz_latest)
    arm = RtdeArm(b, config.rig, settle_s=config.protocol.settle_time_s)
    truth_file = Path(_npz_dir(config)) / "truth.json"  # published by `mapcal ursim --daq-dir` (simulation only)
    truth = truth_in_tcp(json.loads(truth_file.read_text()), arm.tcp_offset) if truth_file.is_file() else None
    return Rig(arm, receiver, "ur_rtde", truth=truth)


def truth_in_tcp(truth: dict, tcp_offset) -> dict:
    """The simulation's truth record with its X's (``image_to_tcp``, ``cad_image_to_tcp``, 4x4 mm) relative to the
    TCP ``tcp_offset`` (m, rotvec, flange frame) the run drives: ``mapcal ursim --daq-dir`` states them for the
    TCP the controller started with (``truth["tcp_offset"]``; zero when absent)."""
    start = truth.get("tcp_offset", [0.0] * 6)
    out = {**truth, "tcp_offset": [float(v) for v in tcp_offset]}
    for key in ("image_to_tcp", "cad_image_to_tcp"):
        if key in truth:
            out[key] = retarget_image_to_tcp(np.asarray(truth[key], float), start, tcp_offset).tolist()
    return out


def _npz_dir(config: Config) -> str:
    if not config.backend.npz_dir:
        raise InputError("backend.receiver = 'npz_dir' needs backend.npz_dir, the folder the DAQ writes into")
    return config.backend.npz_dir


def simulated_rig_with_daq(config: Config, folder: str | Path, seed: int):
    """The simulated arm (seeded mount error, errors, water temperature, as ``mapcal rehearse`` builds it) and
    a FolderDaq on it (``mapcal ursim --daq-dir``); the truth record is written into ``folder``."""
    from envs.ursim.daq import FolderDaq

    sim_config = config.model_copy(update={"backend": config.backend.model_copy(update={"arm": "sim", "receiver": "sim"})})
    rig = make_rig(sim_config, seed)
    daq = FolderDaq(rig.receiver, folder, seed)
    daq.publish_truth(rig.truth)
    return rig.arm, daq


def robot_links(rig: Rig, config: Config):
    """The drawing the recorder gets for ``rig``: the rig's own (``rig.links``), else the arm from DH kinematics."""
    from mapcal.outputs.recording import DhLinks

    return rig.links() if rig.links is not None else DhLinks(config.rig.arm_model())


def rig_frames(run, config: Config):
    """The report's rendered rig (simulation only): PNGs of the MuJoCo scene at the run's first midplane pose."""
    from envs.scene import rig_frames as render_rig_frames

    return render_rig_frames(run, config)
