"""``mapcal calibrate``: X (image_to_tcp) from a run directory or an observations table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from mapcal.config import load_config
from mapcal.errors import InputError
from mapcal.fileio import atomic_write_json, output_file


def _observations_path(args) -> Path:
    if args.observations and args.run_dir:
        raise InputError("give either a run directory or --observations, not both")
    if args.observations:
        return Path(args.observations)
    if args.run_dir:
        path = Path(args.run_dir) / "observations.csv"
        if not path.is_file():
            raise InputError(f"{str(args.run_dir)!r} is not a run directory: it has no observations.csv")
        return path
    raise InputError("nothing to calibrate: give a run directory or --observations F.csv")


def _with_wavefront(obs, folder: Path, config):
    """The table of a run directory with what its CSV cannot hold, the rows' wavefront offsets and offset gains
    (docs/estimators.md "Nuisance parameters"), when the run's own observations are the same rows; else ``obs``."""
    from mapcal.protocol.dataset import RunDirectory
    from mapcal.protocol.evaluation import run_observations

    full = run_observations(RunDirectory.open(folder), config.rig.arm_model())
    same = len(full) == len(obs) and np.allclose(full.tcp_pose, obs.tcp_pose, atol=1e-9) and \
        np.allclose(np.nan_to_num(full.image_mm), np.nan_to_num(obs.image_mm), atol=1e-4)
    if not same or full.wavefront_mm is None:
        return obs
    return obs.with_wavefront(full.wavefront_mm, full.wavefront_sensitivity, full.offset_gain)


def _tcp_offset(args):
    """The TCP whose poses the rows hold (setTcp pose in the flange frame, m + rotvec): a run directory's
    ``[rig] tcp_offset`` (its config.json), else --config's, else None (unknown: the file then has no ``tcp``)."""
    stored = Path(args.run_dir) / "config.json" if args.run_dir else None
    if stored is not None and stored.is_file():
        from mapcal.config import config_from_dict
        from mapcal.protocol.dataset import _read_json_file

        doc = _read_json_file(stored, "restore it from a backup of the run")
        if not isinstance(doc, dict):
            raise InputError(f"{str(stored)!r} is not a config (a JSON object); restore it from a backup of the run")
        return config_from_dict(doc, str(stored)).rig.tcp_offset
    return load_config(args.config).rig.tcp_offset if args.config else None


def calibrate_command(args) -> int:
    from mapcal.calibration.estimators import METHODS, calibrate
    from mapcal.calibration.observations import read_observations_csv

    if args.method == "list":
        for name, fn in METHODS.items():
            print(f"{name:14s} {(fn.__doc__ or '').strip().splitlines()[0] if fn.__doc__ else ''}")
        print(f"{'bxp[k]':14s} BXp from virtual point k")
        return 0
    if args.out:
        output_file(args.out)
    config = load_config(args.config)
    cfg = config.calibration
    path = _observations_path(args)
    obs = read_observations_csv(path, robot=config.rig.arm_model())  # the arm of its q columns
    if args.run_dir and (Path(args.run_dir) / "run.json").is_file():
        obs = _with_wavefront(obs, Path(args.run_dir), config)
    result = calibrate(obs, cfg, args.method)
    doc = result.to_json(tcp_offset=_tcp_offset(args))
    if args.out:
        atomic_write_json(args.out, doc)
        print(f"wrote {args.out}: method {result.method}, {result.n_poses} poses, {result.n_acquisitions} "
              f"acquisitions{f' ({len(result.excluded)} excluded as gross errors)' if result.inlier is not None else ''}, "
              f"residual RMS {result.residual_rms_mm:.3f} mm", file=sys.stderr)
    else:
        print(json.dumps(doc, indent=2))
    return 0
