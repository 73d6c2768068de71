"""``mapcal rehearse`` and ``mapcal run``: a session of the protocol on a rig from the composition root
(mapcal.cli.rig), then the calibration, the report and the sequence file; ``--geometric``: the fast geometric
rehearsal."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from mapcal.config import load_config
from mapcal.errors import InputError, interrupt_in, interrupt_name
from mapcal.fileio import atomic_write_json, atomic_write_text, output_directory
from mapcal.resources import config_path


DEFAULT_SIM_CONFIG = config_path("sim.toml")  # the checkout's or the installed copy


def _config_text(path) -> str:
    return Path(path).read_text(encoding="utf-8") if path else ""


def rehearse_command(args) -> int:
    """The protocol in simulation (the default config, or --config naming simulated backends)."""
    if args.out:
        output_directory(args.out)  # a new or empty folder: an existing run is never overwritten or mixed into
    if getattr(args, "geometric", False):
        if getattr(args, "igtl", None) is not None:
            raise InputError("--igtl streams the arm's poses, and the geometric rehearsal has no arm; leave out --geometric")
        return geometric_rehearsal(args)
    path = args.config or (DEFAULT_SIM_CONFIG if DEFAULT_SIM_CONFIG.is_file() else None)
    config = load_config(path)
    if config.backend.arm != "sim":
        raise InputError(f"{path}: rehearse runs in simulation; backend.arm is {config.backend.arm!r} (use mapcal run)")
    return _run(config, _config_text(path), args, seed=args.seed)


def run_command(args) -> int:
    """The protocol on whatever backends the config names; --resume continues a run directory."""
    if args.resume:
        config, run = _resume_settings(args)
        return _run(config, None, args, seed=int(run.run.get("seed") or 0), run=run)
    if not args.config:
        raise InputError("mapcal run needs --config F (configs/sim.toml or configs/ur5.toml) or --resume RUN_DIR")
    if args.out:
        output_directory(args.out)
    config = load_config(args.config)
    return _run(config, _config_text(args.config), args, seed=0 if args.seed is None else args.seed)


def _flat(doc, prefix: str = "") -> dict:
    """{"a.b": value} for a nested dict (lists compared whole)."""
    out = {}
    for key, value in doc.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _resume_settings(args):
    """The stored config of the run to resume, after checking that --config and --seed (if given) are the
    stored ones: a resumed run continues with the settings it was made with, so a different one is refused
    (nothing is written before this check)."""
    from mapcal.config import config_from_dict
    from mapcal.protocol.dataset import RunDirectory

    if args.out:
        raise InputError("--out does not go with --resume: a resumed run continues in its own directory")
    run = RunDirectory.open(args.resume)
    if not isinstance(run.config_json, dict):
        raise InputError(f"{args.resume}/config.json is not a config (a JSON object); restore it from a backup")
    config = config_from_dict(run.config_json, f"{args.resume}/config.json")
    stored_seed = run.run.get("seed")
    if args.seed is not None and args.seed != stored_seed:
        raise InputError(f"--seed {args.seed} differs from the run's seed {stored_seed}; a resumed run keeps its seed: "
                         "leave out --seed")
    if args.config:
        stored = _flat(config.model_dump(mode="json"))
        given = _flat(load_config(args.config).model_dump(mode="json"))
        differ = [k for k in stored if stored[k] != given.get(k)]
        if differ:
            more = f" and {len(differ) - 5} more" if len(differ) > 5 else ""
            raise InputError(f"--config {args.config} differs from the run's stored config in {', '.join(differ[:5])}"
                             f"{more}; a resumed run keeps its settings: leave out --config")
    _check_resumable(run, lock=False)
    return config, run


def _check_resumable(run, *, lock: bool = True):
    """Everything a resume reads, checked before it writes anything (no new recording segment, no status
    change): every acquisition file in full, midplane.json, plan.json, recording.json. Then (``lock``) the run's
    lock, held until the process ends. Returns the recorded acquisitions (no channel data) and the midplane record."""
    recorded = run.acquisitions(rf=False)
    midplane = run.read_json("midplane.json") if (run.path / "midplane.json").exists() else None
    for name, doc in (("midplane.json", midplane), ("plan.json", run.plan_json),
                      ("recording.json", run.read_json("recording.json") if (run.path / "recording.json").exists() else {})):
        if not isinstance(doc, (dict, type(None))):
            raise InputError(f"{str(run.path / name)!r} is not a JSON object; restore it from a backup of the run")
    if lock:
        run.lock()  # one process per run directory, from here until this process ends
    return recorded, midplane


def _run(config, config_text, args, *, seed: int, run=None) -> int:
    """A session of the protocol, with the OpenIGTLink stream (--igtl) listening from before anything moves."""
    from mapcal.outputs.igtl import open_streamer

    streamer = open_streamer(config, getattr(args, "igtl", None), getattr(args, "igtl_host", None))
    try:
        return _session(config, config_text, args, seed=seed, run=run, streamer=streamer)
    finally:
        streamer.close()


def _stop_reason(exc: BaseException) -> str | None:
    """Why the run stopped, for its one-line error: the rig's RigStopped message or the interrupting signal;
    None for a SystemError that no signal caused (a bug: it propagates in full)."""
    interrupt = interrupt_in(exc)
    if interrupt is not None:
        return f"interrupted by {interrupt_name(interrupt)}"
    return None if isinstance(exc, SystemError) else str(exc)


def _session(config, config_text, args, *, seed: int, run, streamer) -> int:
    from mapcal.protocol.dataset import RunDirectory
    from mapcal.protocol.evaluation import report_run
    from mapcal.cli.rig import make_rig, rig_frames
    from mapcal.protocol.loop import execute

    t0 = time.perf_counter()
    if getattr(args, "no_recording", False):
        config = config.model_copy(update={"recording": config.recording.model_copy(update={"enabled": False})})
    from mapcal.outputs.recording import check_live_options

    check_live_options(config, getattr(args, "spawn", None), getattr(args, "connect", None))  # before anything moves
    from mapcal.protocol.hardware import RigStopped

    try:
        rig = make_rig(config, seed)
    except (RigStopped, KeyboardInterrupt, SystemError) as exc:  # e.g. no controller: a resumed run is kept as it is
        why = _stop_reason(exc)
        if run is None or why is None:
            raise
        raise InputError(f"{why}; the run is unchanged: resume with mapcal run --resume {run.path}") from None
    if getattr(args, "dry_run", False):
        return _dry_run(config, rig)
    resumed = run is not None
    if run is None:
        _preflight(config, rig)  # every planned pose checked before the first motion
        out = Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
        run = RunDirectory.create(out, config_toml=config_text or "", config_json=config.model_dump(mode="json"),
                                  plan_json={}, backend=f"{config.backend.arm}+{config.backend.receiver}", seed=seed,
                                  truth=rig.truth)
        print(f"run directory: {run.path}", file=sys.stderr)
    else:
        recorded, midplane = _check_resumable(run)  # again, now under the lock
        print(f"resuming {run.path}: {len(recorded)} acquisitions already recorded", file=sys.stderr)
    from mapcal.outputs.fanout import FanOut
    from mapcal.outputs.recording import open_recorder

    rig.recorder = recorder = FanOut(open_recorder(run, config, rig, spawn=getattr(args, "spawn", None),
                                                   connect=getattr(args, "connect", None)), streamer)
    if resumed and recorder.enabled:  # this session's segment also shows what the earlier ones recorded
        recorder.log_recorded(recorded, midplane)
    try:
        try:
            plan = execute(config, run, rig, progress=not getattr(args, "quiet", False))
            t_acq = time.perf_counter() - t0
            logged_acq = recorder.elapsed_s
            t_cal = time.perf_counter()
            summary = report_run(run, config, recorder, rig_frames=rig_frames)
            t_seq = time.perf_counter()
            sequence = write_sequence(run, config)
            t_seq = time.perf_counter() - t_seq
        except (RigStopped, KeyboardInterrupt, SystemError) as exc:
            why = _stop_reason(exc)
            if why is None:
                raise
            raise InputError(f"{why}; everything recorded is kept: resume with mapcal run --resume {run.path}") from None
    finally:
        recorder.close()  # a stopped or interrupted run keeps a complete recording of what it did
        getattr(rig.arm, "close", lambda: None)()  # e.g. ur_rtde's client process
    phases = {**rig.timers, "calibration_and_report": time.perf_counter() - t_cal, "total": time.perf_counter() - t0,
              "logging": recorder.elapsed_s}
    phases["setup_midplane_planning"] = t_acq - sum(rig.timers.values()) - logged_acq
    phases["calibration_and_report"] -= recorder.elapsed_s - logged_acq + t_seq
    phases["sequence_file"] = t_seq
    phases["acquisition"] = t_acq  # the session's start (connect) to its last acquisition on disk
    run.write_json("timing.json", phases)
    run.mark_complete("complete")  # only after the last file of the run
    default = summary["results"][summary["default"]]
    acqs = run.acquisitions(rf=False)
    n_ok = int(sum(a.ok for a in acqs))
    if config.protocol.mode == "adaptive":
        from mapcal.outputs.estimates import STOP_TEXT, read_estimates  # noqa: PLC0415

        estimates = read_estimates(run.path)
        order = f"adaptive: {STOP_TEXT[estimates.stop_reason if estimates else None]}"
    else:
        order = f"grid order {plan.duration_naive_s / 60:.1f} min"
    print(f"{n_ok}/{len(plan.tcp_pose)} acquisitions found the element; acquisition {t_acq:.1f} s, "
          f"total {time.perf_counter() - t0:.1f} s; estimated real-arm motion time "
          f"{plan.duration_optimised_s / 60:.1f} min ({order})")
    from mapcal.acoustics.segmentation.pulse_check import run_warning  # noqa: PLC0415

    warning = run_warning([a.quality for a in acqs], [a.ok for a in acqs])
    if warning:
        print(warning, file=sys.stderr)
    excluded = f", {len(default.excluded)} acquisitions excluded as gross errors" if default.inlier is not None else ""
    print(f"calibration ({default.method}): residual RMS {default.residual_rms_mm:.3f} mm{excluded} -> "
          f"{run.path / 'calibration.json'}")
    if recorder.path is not None:
        print(f"recording {recorder.path} ({recorder.path.stat().st_size / 1e6:.1f} MB), report {run.path / 'report.html'}")
    if sequence is not None:
        print(f"PLUS sequence file {sequence['path']} ({sequence['n_frames']} frames, {sequence['bytes'] / 1e6:.1f} MB): "
              "fCal, or Slicer with Sequences")
    entry = summary["methods"][default.method]
    if "rotation_error_deg" in entry:
        from mapcal.calibration.geometry import transform_error

        cad_rot, cad_t = transform_error(np.asarray(run.truth["cad_image_to_tcp"]), np.asarray(run.truth["image_to_tcp"]))
        print(f"X error against truth: {entry['rotation_error_deg']:.3f} deg, {entry['translation_error_mm']:.3f} mm "
              f"(the CAD pose is off by {cad_rot:.2f} deg, {cad_t:.2f} mm)")
    held = summary["holdout"]["methods"].get(default.method, {})
    if held.get("precision_mm") is not None:
        acc = f", accuracy {held['accuracy_mm']:.3f} mm" if held.get("accuracy_mm") is not None else ""
        print(f"held-out poses ({len(summary['holdout']['evaluation_poses'])}): precision {held['precision_mm']:.3f} mm{acc}")
    elif "error" in held:
        print(f"held-out poses: {'no result' if held.get('refused') else 'failed'}: {held['error']}")
    return 0


def write_sequence(run, config):
    """run.mha (mapcal.outputs.sequence) when ``sequence.enabled``; its summary, or None."""
    if not config.sequence.enabled:
        return None
    from mapcal.outputs.sequence import write_run_sequence

    return write_run_sequence(run, config)


def _preflight(config, rig):
    """The plan around the arm's current pose (start at home) with the element where it is expected, checked
    (capture range, reachability, collisions, workspace box) before anything moves; InputError if it fails.
    The run re-plans around the midplane pose it finds."""
    from mapcal.protocol.loop import plan_run

    return plan_run(rig, config, rig.arm.get_actual_tcp_pose(), np.asarray(config.midplane.expected_element_image_mm))


def _dry_run(config, rig) -> int:
    """Plan and check every target without moving (see _preflight)."""
    plan = _preflight(config, rig)
    print(f"dry run: {len(plan.tcp_pose)} acquisitions in {len(np.unique(plan.group))} orientations, every target "
          f"reachable, collision-free and inside the workspace box; estimated motion time "
          f"{plan.duration_optimised_s / 60:.1f} min optimised, {plan.duration_naive_s / 60:.1f} min in grid order")
    if config.protocol.mode == "adaptive":
        print("protocol.mode = 'adaptive': those are the grid's poses, the envelope of the orientations the adaptive "
              "run chooses from; it checks each pose group again before it moves there, and stops when X's SD is "
              f"below {config.protocol.target_sd_deg:g} deg and {config.protocol.target_sd_mm:g} mm or after "
              f"{config.protocol.max_acquisitions} acquisitions")
    return 0


def geometric_rehearsal(args) -> int:
    """Geometric rehearsal of the 125-pose protocol (no arm, no acoustics): simulate, calibrate, compare."""
    config = load_config(args.config)  # bad input first, before the heavy imports
    out = Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
    output_directory(out)
    from mapcal.calibration.estimators import calibrate
    from mapcal.calibration.geometry import transform_error
    from mapcal.calibration.observations import write_observations_csv
    from mapcal.calibration.synthetic import grid_rotations, simulate
    from mapcal.protocol.plan import layout_offsets_mm
    from scipy.spatial.transform import Rotation

    from envs.scene import random_mount_error
    from mapcal.probe import cad_image_to_tcp_mm

    sim, proto = config.simulation, config.protocol
    rng = np.random.default_rng(args.seed)
    cad = cad_image_to_tcp_mm(config)
    truth = cad @ random_mount_error(rng, sim)  # the simulated rig's convention: true X = CAD . E
    t0 = time.perf_counter()
    reference = Rotation.from_euler("x", 180.0, degrees=True)  # the TCP pointing down, as at home
    offsets = layout_offsets_mm(proto) @ (reference.as_matrix() @ cad[:3, :3]).T  # image axes -> Base, mm
    obs, record = simulate(
        truth, grid_rotations(proto.step_deg, proto.steps), offsets, rng, noise=sim.noise, array=sim.array,
        tcp_noise_mm=sim.repeatability_sd_mm, reference_rotation=reference,
    )
    result = calibrate(obs, config.calibration)
    elapsed = time.perf_counter() - t0
    from mapcal.protocol.dataset import claim_directory

    lock = claim_directory(out)  # created empty and locked: a concurrent rehearsal into it is refused
    atomic_write_text(out / "config.json", config.model_dump_json(indent=2) + "\n")
    write_observations_csv(out / "observations.csv", obs)
    atomic_write_json(out / "truth.json", {"image_to_tcp": record.image_to_tcp.tolist(),
                                           "element_in_base_mm": record.element_in_base_mm.tolist(),
                                           "cad_image_to_tcp": cad.tolist()})
    atomic_write_json(out / "calibration.json", result.to_json(tcp_offset=config.rig.tcp_offset))
    rot_err, t_err = transform_error(result.image_to_tcp, truth)
    cad_rot, cad_t = transform_error(cad, truth)
    print(f"geometric rehearsal: {obs.group_ids().size} poses x {proto.n_points} points, {sim.array} array, "
          f"method {result.method}, {elapsed:.2f} s")
    print(f"X error against truth: {rot_err:.3f} deg, {t_err:.3f} mm   (the CAD pose is off by {cad_rot:.2f} deg, {cad_t:.2f} mm)")
    print(f"run directory: {out}")
    lock.release()
    return 0
