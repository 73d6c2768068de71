"""The protocol loop: rig → midplane search → plan → acquisition loop → run directory → calibration.

``protocol.mode = "grid"`` plans every pose once (mapcal.protocol.plan); ``"adaptive"`` (mapcal.protocol.adaptive)
chooses each pose group from the estimate of X so far. The same code drives the simulated rig and the physical
one; the config's ``[backend]`` section is the only switch. Randomness is keyed by (seed, acquisition index), so a resumed run draws exactly what an uninterrupted
one would have drawn.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from mapcal.acoustics.midplane import midplane_search
from mapcal.acoustics.segmentation import segment
from mapcal.acoustics.wavefront import wavefront_offsets
from mapcal.calibration.geometry import apply, pose_to_transform_m, transform_m_to_pose
from mapcal.config import Config
from mapcal.errors import InputError, interrupt_in, interrupt_name
from mapcal.outputs.recording import NullRecorder
from mapcal.probe import arrays, cad_image_to_tcp_mm
from mapcal.protocol.backends import Arm, Receiver
from mapcal.protocol.acquire import Pipeline, Progress
from mapcal.protocol.dataset import RunDirectory
from mapcal.protocol.hardware import RigStopped, check_workspace
from mapcal.protocol.plan import Plan, build_plan


@dataclass
class Rig:
    """The backends of one run. ``check`` validates TCP targets (reachability, collisions) before any motion;
    ``reseed(group, point)`` keys the simulation's noise by the pose; ``truth`` is the simulation's truth record;
    ``recorder`` logs the run to rerun (mapcal.outputs.recording; a NullRecorder records nothing)."""

    arm: Arm
    receiver: Receiver
    kind: str
    check: Callable | None = None
    reseed: Callable[[int, int], None] | None = None
    truth: dict | None = None
    stop_errors: tuple = (RigStopped,)
    timers: dict = field(default_factory=lambda: dict.fromkeys(("motion", "acoustics", "segmentation", "recording"), 0.0))
    recorder: object = field(default_factory=NullRecorder)
    links: Callable[[], object] | None = None


def _measure(receiver: Receiver, config: Config):
    """One acquisition and its segmentation with the run's ``[segmentation]`` settings."""
    data = receiver.acquire()
    return data, segment(data, config.segmentation)


def reference_pose(rig: Rig, config: Config) -> np.ndarray:
    """Move to home (joint move) and return the TCP pose the controller reports there."""
    rig.arm.move_j(np.asarray(config.rig.home_q), config.protocol.joint_speed, config.protocol.joint_acceleration)
    return rig.arm.get_actual_tcp_pose()


class NoSignal(InputError):
    """A midplane scan that saw no arrival at any offset."""


def _search_at(rig: Rig, config: Config, start: np.ndarray, pipeline: Pipeline, span_mm: float | None = None,
               step_mm: float | None = None) -> tuple[dict, np.ndarray, object]:
    """One midplane search along the CAD image elevation axis from ``start`` (4x4, m) (``span_mm`` / ``step_mm``:
    the scan, default ``[midplane]``'s); its samples are logged beside the next motions (``pipeline``). Returns its
    record, the corrected pose (4x4, m) and the segmentation there. NoSignal (an InputError) when no arrival is
    seen anywhere in the scan."""
    cad = cad_image_to_tcp_mm(config)
    proto = config.protocol
    axis = start[:3, :3] @ cad[:3, 2]  # image elevation axis in Base
    span_mm = config.midplane.span_mm if span_mm is None else span_mm
    step_mm = config.midplane.step_mm if step_mm is None else step_mm

    def target(offset_mm: float) -> np.ndarray:
        return _along(start, axis, offset_mm)

    def acquire(offset_mm: float) -> float:
        rig.arm.move_l(transform_m_to_pose(target(offset_mm)), proto.linear_speed, proto.linear_acceleration)
        data, seg = _measure(rig.receiver, config)
        amplitude = float(seg.amplitude[0]) if seg.ok[0] else 0.0
        pipeline.beside(rig.recorder.log_midplane_sample, pipeline.arm_state(), offset_mm, amplitude, data, seg)
        return amplitude

    result = midplane_search(acquire, span_mm, step_mm)
    record = {
        "ok": bool(result.ok), "offset_mm": result.offset_mm, "sd_mm": result.sd_mm, "width_mm": result.width_mm,
        "offsets_mm": result.offsets_mm.tolist(), "amplitudes": result.amplitudes.tolist(),
        "stage": result.stage.tolist(), "message": result.message,
        "start_tcp_pose": transform_m_to_pose(start).tolist(),
    }
    if not result.ok:
        error = NoSignal(f"midplane search found no signal from the element ({result.message}); check that the "
                         "element is in front of the linear array at the home pose")
        error.record = record
        raise error
    corrected = target(result.offset_mm)
    rig.arm.move_l(transform_m_to_pose(corrected), proto.linear_speed, proto.linear_acceleration)
    _, seg = _measure(rig.receiver, config)
    if not seg.ok[0]:
        raise InputError("no arrival at the midplane pose; the element is out of the arrays' range")
    return record, corrected, seg


def _along(pose: np.ndarray, axis: np.ndarray, offset_mm: float) -> np.ndarray:
    """``pose`` (4x4, m) translated by ``offset_mm`` along the unit vector ``axis`` (Base)."""
    out = pose.copy()
    out[:3, 3] += axis * offset_mm * 1e-3
    return out


def find_tilts(config: Config) -> np.ndarray:
    """(k, 2) probe tilts (deg; about the CAD image lateral, elevation axes) the first search tries after the home
    orientation sees nothing, nearest first: every pair from {0, ±t} for t in ``midplane.find_tilts_deg`` but (0, 0)."""
    steps = np.unique(np.r_[0.0, np.asarray(config.midplane.find_tilts_deg, float),
                            -np.asarray(config.midplane.find_tilts_deg, float)])
    pairs = np.array([(a, b) for a in steps for b in steps if a or b]).reshape(-1, 2)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0], np.hypot(pairs[:, 0], pairs[:, 1])))]


def _tilted(pose: np.ndarray, config: Config, tilt_deg: np.ndarray) -> np.ndarray:
    """``pose`` (4x4, m) turned by ``tilt_deg`` (about the CAD image lateral and elevation axes, deg) about the point
    where the element is expected (``midplane.expected_element_image_mm`` in the CAD image): a pure rotation of
    the probe about the element's expected position."""
    cad = cad_image_to_tcp_mm(config)
    rot = Rotation.from_rotvec(np.deg2rad(tilt_deg[0]) * cad[:3, 0] + np.deg2rad(tilt_deg[1]) * cad[:3, 2]).as_matrix()
    pivot = apply(cad, np.asarray(config.midplane.expected_element_image_mm, float)) * 1e-3  # TCP frame, m
    turn = np.eye(4)
    turn[:3, :3] = rot
    turn[:3, 3] = pivot - rot @ pivot
    return pose @ turn


def _first_search(rig: Rig, config: Config, start: np.ndarray, pipeline: Pipeline, progress: bool = True):
    """The first midplane search, at ``start`` (4x4, m; home), widened when that scan sees nothing (a holder far off
    its CAD pose: the element outside the thin elevational beam, or its disc turned away from the arrays): the scan
    over ``midplane.find_span_mm`` at home, then at each of ``find_tilts`` (the probe turned about the element's
    expected position), nearest first, until one sees the element (a progress bar on stderr unless not
    ``progress``). Returns _search_at's triple, the record listing what was tried (``find``); NoSignal when none
    does."""
    try:
        record, corrected, seg = _search_at(rig, config, start, pipeline)
        record["find"] = []
        return record, corrected, seg
    except NoSignal as first:
        mp = config.midplane
        if not mp.find_tilts_deg and mp.find_span_mm <= mp.span_mm:
            raise
        message = str(first)
    tried = []
    candidates = np.r_[[[0.0, 0.0]], find_tilts(config)]
    bar = tqdm(candidates, desc="no arrival at home: finding the element", unit="tilt", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    for tilt in bar:
        bar.set_postfix(tilt_deg=f"{tilt[0]:+g},{tilt[1]:+g}", refresh=False)
        pose = _tilted(start, config, tilt)
        axis = pose[:3, :3] @ cad_image_to_tcp_mm(config)[:3, 2]
        try:  # the scan's ends inside the workspace box, else the next tilt
            check_workspace(np.array([transform_m_to_pose(_along(pose, axis, o * mp.find_span_mm))
                                      for o in (-0.5, 0.5)]), config.backend)
        except InputError as e:
            tried.append({"tilt_deg": tilt.tolist(), "found": False, "skipped": str(e)})
            continue
        checked = list(rig.check(np.array([transform_m_to_pose(pose)]))) if rig.check is not None else []
        if checked and not checked[0].ok:  # unreachable or in contact: the next tilt
            tried.append({"tilt_deg": tilt.tolist(), "found": False, "skipped": checked[0].reason or "pose check"})
            continue
        try:
            record, corrected, seg = _search_at(rig, config, pose, pipeline, mp.find_span_mm, mp.find_step_mm)
        except NoSignal:
            tried.append({"tilt_deg": tilt.tolist(), "found": False})
            continue
        record["find"] = tried + [{"tilt_deg": tilt.tolist(), "found": True}]
        bar.close()
        return record, corrected, seg
    bar.close()
    raise NoSignal(f"{message}; nor over {mp.find_span_mm:g} mm at {len(tried)} probe tilts up to "
                   f"{max(mp.find_tilts_deg, default=0):g} deg (midplane.find_tilts_deg)")


def _shift_lateral(pose: np.ndarray, config: Config, shift_mm: float) -> np.ndarray:
    """``pose`` (4x4, m) translated by ``shift_mm`` along the CAD image lateral axis (a pure translation)."""
    return _along(pose, pose[:3, :3] @ cad_image_to_tcp_mm(config)[:3, 0], shift_mm)


def find_midplane(rig: Rig, config: Config, start_pose: np.ndarray, pipeline: Pipeline,
                  progress: bool = True) -> tuple[dict, np.ndarray, np.ndarray]:
    """The midplane search at ``start_pose`` (m, rotvec); for a bi-plane probe the element is then centred
    laterally on the second array's plane (it sees the element only near there) by a pure translation.

    Returns the record for midplane.json, the reference TCP pose (m, rotvec) and the element's image position
    there (lateral, range, 0) in mm. ``midplane.extra_lateral_mm`` adds searches at those lateral offsets, whose
    midplane rows join the observations (beyond the paper, which needs one). InputError on no signal.
    ``pipeline``: where the samples are logged."""
    record, corrected, seg = _first_search(rig, config, pose_to_transform_m(start_pose), pipeline, progress)
    record["lateral_shift_mm"] = 0.0
    if config.probe.biplane:
        shift = float(seg.lateral_mm[0]) - float(config.probe.convex.centre_mm[0])
        record["lateral_shift_mm"] = shift
        corrected = _shift_lateral(corrected, config, shift)
        rig.arm.move_l(transform_m_to_pose(corrected), config.protocol.linear_speed,
                       config.protocol.linear_acceleration)
        _, seg = _measure(rig.receiver, config)
        if not seg.ok[0]:  # the CAD lateral axis leaves the true image plane (a tilted holder): search again there
            try:
                again, corrected, seg = _search_at(rig, config, corrected, pipeline)
            except NoSignal:
                raise InputError("no arrival after centring the element on the second array's plane") from None
            record["recentred"] = {k: again[k] for k in ("offset_mm", "sd_mm", "offsets_mm", "amplitudes")}
    element_image = np.array([seg.lateral_mm[0], seg.range_mm[0], 0.0])
    record["corrected_tcp_pose"] = transform_m_to_pose(corrected).tolist()
    record["element_image_mm"] = element_image.tolist()
    rows = [_midplane_row(rig, seg, config)]
    extra = []
    for offset in config.midplane.extra_lateral_mm:  # one that sees nothing (a holder far off) is recorded, no row
        try:
            rec, pose, seg = _search_at(rig, config, _shift_lateral(corrected, config, -offset), pipeline)
        except NoSignal as e:
            extra.append({**e.record, "tcp_pose": None})
            continue
        extra.append({**rec, "tcp_pose": transform_m_to_pose(pose).tolist()})
        rows.append(_midplane_row(rig, seg, config))
    record["extra"] = extra
    record["rows"] = rows
    return record, np.asarray(record["corrected_tcp_pose"]), element_image


def _midplane_row(rig: Rig, seg, config: Config) -> dict:
    """A midplane observation where a search left the arm: the element is in the midplane (elevation 0), with
    what a range offset does to its lateral and range (``offset_gain``, mapcal.acoustics.wavefront)."""
    linear, _ = arrays(config.probe)
    gain = wavefront_offsets(seg, linear.positions_mm).offset_gain[0]
    return {"tcp_pose": rig.arm.get_actual_tcp_pose().tolist(), "q": rig.arm.get_actual_q().tolist(),
            "lateral_mm": float(seg.lateral_mm[0]), "range_mm": float(seg.range_mm[0]),
            "offset_gain": [None if not np.isfinite(v) else float(v) for v in gain]}


def plan_run(rig: Rig, config: Config, corrected_pose: np.ndarray, element_image_mm: np.ndarray) -> Plan:
    """The protocol plan around the midplane pose, checked (workspace, reachability, collisions) before any
    acquisition motion."""
    cad = cad_image_to_tcp_mm(config)
    pivot_in_tcp_mm = apply(cad, element_image_mm)
    plan = build_plan(config.protocol, corrected_pose, pivot_in_tcp_mm, cad, check=rig.check)
    check_workspace(plan.tcp_pose, config.backend)
    return plan


def acquire_all(rig: Rig, config: Config, run: RunDirectory, plan: Plan, pipeline: Pipeline, *,
                progress: bool = True) -> None:
    """Acquire every planned acquisition not yet in ``run``, each written atomically (through ``pipeline``)."""
    done = set(run.completed().tolist())
    pending = [i for i in range(len(plan.tcp_pose)) if i not in done]
    n_ok = sum(1 for a in run.acquisitions(rf=False) if a.ok) if done else 0
    bar = Progress(len(plan.tcp_pose), len(done), n_ok, progress)
    for i in pending:
        pipeline.acquire(i, int(plan.group[i]), int(plan.point[i]), plan.tcp_pose[i], bar.update)
    pipeline.drain()
    bar.close()


def execute(config: Config, run: RunDirectory, rig: Rig, *, progress: bool = True) -> Plan:
    """Run (or resume) the protocol into ``run``: the midplane search and the plan are made once and stored;
    then every missing acquisition. A stop of the rig, Ctrl-C, SIGTERM or SIGHUP stops the arm and ends the run
    with status 'stopped' and RigStopped. The status stays 'running' at the end: the caller marks the run
    'complete' once its last file is written."""
    run.discard_temporary_files()
    run.mark_complete("running")
    pipeline = Pipeline(rig, config, run, threaded=config.protocol.pipeline and rig.kind == "ur_rtde")
    try:
        if (run.path / "midplane.json").exists():
            midplane = run.read_json("midplane.json")
        else:
            start = reference_pose(rig, config)
            midplane, corrected, element = find_midplane(rig, config, start, pipeline, progress)
            pipeline.drain()  # the searches' samples logged
            run.write_json("midplane.json", midplane)
        plan_doc = run.read_json("plan.json") if (run.path / "plan.json").exists() else None
        if config.protocol.mode == "adaptive":  # the closed loop; it stores the plan it made at its end
            from mapcal.protocol.adaptive import run_adaptive

            plan = Plan.from_json(plan_doc) if plan_doc else run_adaptive(rig, config, run, midplane, pipeline,
                                                                        progress=progress)
        elif plan_doc:
            plan = Plan.from_json(plan_doc)
        else:
            plan = plan_run(rig, config, np.asarray(midplane["corrected_tcp_pose"]), np.asarray(midplane["element_image_mm"]))
            run.write_json("plan.json", plan.to_json())
        if config.protocol.mode == "grid":
            rig.recorder.log_plan(plan, midplane)
            acquire_all(rig, config, run, plan, pipeline, progress=progress)
    except rig.stop_errors as exc:
        message = str(exc) if isinstance(exc, RigStopped) else f"protective stop: {exc}"
        rig.arm.stop()
        pipeline.salvage()  # what is captured goes to disk before the run says it stopped
        run.mark_complete("stopped", message)
        raise RigStopped(message) from None
    except (KeyboardInterrupt, SystemError) as exc:  # Ctrl-C, and SIGTERM / SIGHUP (mapcal.cli turns them into this)
        interrupt = interrupt_in(exc)
        if interrupt is None:  # a SystemError of its own: a bug, reported in full
            raise
        rig.arm.stop()  # first: the arm may be moving
        pipeline.salvage()
        message = f"interrupted by {interrupt_name(interrupt)}; the arm was stopped"
        run.mark_complete("stopped", message)
        raise RigStopped(message) from None
    except InputError as exc:  # e.g. no signal in the midplane search: the run says why it stopped
        rig.arm.stop()
        pipeline.salvage()
        run.mark_complete("stopped", str(exc))
        raise
    finally:
        pipeline.close()
    # 'complete' is written by the caller after the calibration and the report (the run's last files)
    run.mark_complete("running", "every acquisition recorded; calibrating")
    return plan
