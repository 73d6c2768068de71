"""The recorders: :class:`NullRecorder` (records nothing), :class:`Recorder` (one rerun segment of a run,
optionally streamed live) and ``open_recorder``."""

from __future__ import annotations

import re
import sys
import time
import uuid
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration.geometry import invert, pose_to_transform_m
from mapcal.config import grpc_url

from .images import _image_transform, _rgba, arrival_samples, envelope_image, image_overlays
from .links import DhLinks
from .viewer import check_live_options, next_segment, segment_files, spawn_viewer

APPLICATION_ID = "mapcal"
ACQUISITION = "acquisition"
MIDPLANE = "midplane_sample"
ROBOT_TIME = "robot_time"
_ARRAYS = ("linear", "convex")


def blueprint():
    """The default layout: the 3-D rig; the two arrays' channel data; midplane amplitude, per-acquisition
    amplitude and residual plots; the results text."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="rig (Base frame, m)"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="channels/linear", name="linear array: element x sample"),
                rrb.Spatial2DView(origin="channels/convex", name="convex array: element x sample"),
            ),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="plots/midplane", contents="$origin/amplitude",
                                       name="midplane search: amplitude"),
                    rrb.TimeSeriesView(origin="plots/midplane", contents="$origin/offset_mm",
                                       name="midplane search: offset (mm)"),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="plots/acquisition/amplitude", name="amplitude"),
                    rrb.TimeSeriesView(origin="plots/acquisition/snr_db", name="SNR (dB)"),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="plots/residuals", name="residuals (mm)"),
                    rrb.TimeSeriesView(origin="plots/estimate", name="online estimate: SD of X"),
                ),
                rrb.TextDocumentView(origin="results/summary", name="calibration"),
            ),
            column_shares=[2.2, 1.6, 1.2],
        ),
        rrb.TimePanel(timeline=ACQUISITION),
        collapse_panels=False,
    )


# -------------------------------------------------------------------------------------------- recorders
class NullRecorder:
    """A recorder that records nothing (recording disabled, dry runs, tests of the protocol alone)."""

    enabled = False
    path = None
    elapsed_s = 0.0

    def log_midplane_sample(self, arm, offset_mm, amplitude, data, seg) -> None:
        pass

    def log_plan(self, plan, midplane) -> None:
        pass

    def log_acquisition(self, acq, data, seg, arm=None) -> None:
        pass

    def log_recorded(self, acquisitions, midplane=None) -> None:
        pass

    def log_calibration(self, result, summary, obs, acquisition_index) -> None:
        pass

    def log_estimate(self, entry: dict, events: list) -> None:
        pass

    def log_truth(self, truth) -> None:
        pass

    def close(self) -> None:
        pass


def _timed(method):
    def wrapper(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return method(self, *args, **kwargs)
        finally:
            self.elapsed_s += time.perf_counter() - t0

    wrapper.__name__, wrapper.__doc__ = method.__name__, method.__doc__
    return wrapper


class _Queue:
    """Rows waiting for ``send_columns``, per (entity, timeline): one sequence value and robot time per row and,
    per field, one value per row (fixed-size fields, or a variable-length batch for the names in ``ragged``)."""

    ragged = ("positions", "strips")
    listed = ("buffer", "format")  # image blobs and formats: one object per row

    def __init__(self):
        self.rows: dict = {}
        self.n = 0

    def _entry(self, entity, timeline, archetype, fields) -> dict:
        r = self.rows.get((entity, timeline))
        if r is None:
            r = self.rows[(entity, timeline)] = {"archetype": archetype, "seq": [], "t": [], "fields": {k: [] for k in fields}}
        return r

    def add(self, entity: str, timeline: str | None, seq: int, t: float, archetype, **fields) -> None:
        """One row."""
        r = self._entry(entity, timeline, archetype, fields)
        r["seq"].append(seq)
        r["t"].append(t)
        for k, v in fields.items():
            r["fields"][k].append(v if k in self.ragged or k in self.listed else np.atleast_1d(v)[None])
        self.n = max(self.n, len(r["t"]))

    def add_rows(self, entity: str, timeline: str | None, seq, t, archetype, **fields) -> None:
        """k rows of fixed-size fields at once: ``seq``, ``t`` (k,), each field (k, ...)."""
        r = self._entry(entity, timeline, archetype, fields)
        r["seq"].extend(seq)
        r["t"].extend(t)
        for k, v in fields.items():
            r["fields"][k].append(v)
        self.n = max(self.n, len(r["t"]))

    def send(self, rr, rec, sim_time: bool) -> None:
        for (entity, timeline), r in self.rows.items():
            t = np.asarray(r["t"], float)
            index = [rr.TimeColumn(ROBOT_TIME, duration=t) if sim_time else rr.TimeColumn(ROBOT_TIME, timestamp=t)]
            if timeline is not None:
                index.append(rr.TimeColumn(timeline, sequence=np.asarray(r["seq"], np.int64)))
            lengths, data = None, {}
            for k, values in r["fields"].items():
                if k in self.ragged:
                    lengths = [len(v) for v in values]
                    data[k] = np.concatenate(values) if k == "positions" else [s for row in values for s in row]
                else:
                    data[k] = values if k in self.listed else np.concatenate(values)
            columns = r["archetype"].columns(**data)
            rec.send_columns(entity, indexes=index, columns=columns.partition(lengths) if lengths else columns)
        self.rows, self.n = {}, 0


class Recorder:
    """Logs one session of a run to ``path`` (and any live viewer) through its own RecordingStream.

    ``links``: a :class:`MujocoLinks` (simulation) or :class:`DhLinks` (real arm); ``sim_time``: robot_time
    is simulated seconds (a duration), else the arm's wall-clock time stamps. Per-acquisition data is queued
    and sent as columns at most ``FLUSH_S`` apart (or every ``FLUSH_ROWS`` rows): far cheaper than one log
    call per item, and a live viewer still follows the run."""

    enabled = True
    FLUSH_S = 1.0
    FLUSH_ROWS = 256
    CLOSE_TIMEOUT_S = 30.0

    def __init__(self, path, config, links, *, recording_id: str, sim_time: bool, live_urls=()):
        import rerun as rr

        from mapcal.probe import cad_image_to_tcp_mm

        t0 = time.perf_counter()
        self.rr, self.config, self.links, self.path = rr, config, links, Path(path)
        self.cfg = config.recording
        self.sim_time = sim_time
        self.elapsed_s = 0.0
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=True)
        sinks = [rr.FileSink(str(self.path))] + [rr.GrpcSink(url) for url in live_urls]
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.cad = cad_image_to_tcp_mm(config)
        self._queue, self._sent_at = _Queue(), time.monotonic()
        self._motion: list[tuple[np.ndarray, np.ndarray]] = []  # (robot times (k,), joints (k, 6)) to send
        self._states: dict[str, list] = {}  # timeline -> [(seq, t, link positions, link quaternions, TCP pose)]
        self._midplane_k = 0
        self._group = None
        self._phantom: dict[int, np.ndarray] = {}
        self._tcp_by_group: dict[int, list] = {}  # TCP positions (m) of every logged acquisition, per pose group
        self._chosen: list[np.ndarray] = []  # TCP positions (m) of the groups the online estimates followed
        self._events_seen = 0
        self._motion_seen = None
        self._closed = False
        names = self.links.poses(None if links.from_state else np.zeros(6))[0]
        self._pose_entities = [f"world/rig/{name}" for name in names] + ["world/tcp"]
        self._log_static()
        self.elapsed_s += time.perf_counter() - t0

    def _robot_time(self, arm) -> float:
        return float(getattr(arm, "sim_time_s", time.time()))

    def _flush(self, force: bool = False) -> None:
        q = self._queue
        pending = q.rows or self._states or self._motion
        if pending and (force or q.n >= self.FLUSH_ROWS or time.monotonic() - self._sent_at > self.FLUSH_S):
            for timeline, rows in self._states.items():
                seq, t, pos, quat, tcp = (list(x) for x in zip(*rows))
                tcp = np.array(tcp)
                pos = np.concatenate([np.array(pos), tcp[:, None, :3]], axis=1)
                quat = np.concatenate([np.array(quat), Rotation.from_rotvec(tcp[:, 3:]).as_quat()[:, None]], axis=1)
                self._queue_poses(timeline, seq, t, pos, quat)
            self._states = {}
            if self._motion:
                t = np.concatenate([m[0] for m in self._motion])
                pos, quat = self.links.frames(np.concatenate([m[1] for m in self._motion]))
                self._queue_poses(None, np.zeros(len(t), int), t, pos, quat)
                self._motion = []
            q.send(self.rr, self.rec, self.sim_time)
            self._sent_at = time.monotonic()

    # -- static content
    def _log_static(self) -> None:
        rr, rec = self.rr, self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for body, parts in self.links.geometry(rr).items():
            for kind, archetype in parts:
                rec.log(f"world/rig/{body}/{kind}", archetype, static=True)
        names, pos, quat = self.links.static_poses()
        for name, p, q in zip(names, pos, quat):
            rec.log(f"world/rig/{name}", rr.Transform3D(translation=p, quaternion=q), static=True)
        rec.log("world/tcp", rr.TransformAxes3D(0.03), static=True)
        if not self.links.from_state:  # no probe model on the real arm: its shaft, flange to the image
            flange = invert(pose_to_transform_m(self.config.rig.tcp_offset))[:3, 3]  # in the TCP frame, m
            tip = self.cad[:3, 3] * 1e-3 - flange
            quat = Rotation.align_vectors([tip / np.linalg.norm(tip)], [[0.0, 0.0, 1.0]])[0].as_quat()
            rec.log("world/tcp/probe", rr.Capsules3D(translations=[flange], lengths=[np.linalg.norm(tip)],
                                                     radii=[0.011], quaternions=[quat], colors=[[60, 60, 70]]), static=True)
        rec.log("world/tcp/cad_image", _image_transform(rr, self.cad), static=True)
        rec.log("world/tcp/image", _image_transform(rr, self.cad), static=True)
        overlays = image_overlays(self.config)
        colors = {"linear": [80, 200, 255], "convex": [255, 170, 60]}
        for name, (strips, elements) in overlays.items():
            if name == "convex" and not self.config.probe.biplane:
                continue
            rec.log(f"world/tcp/image/fov_{name}", rr.LineStrips3D(strips, colors=colors[name],
                                                                     radii=rr.Radius.ui_points(1.0)), static=True)
            rec.log(f"world/tcp/image/elements_{name}", rr.Points3D(elements, colors=colors[name],
                                                                      radii=rr.Radius.ui_points(1.5)), static=True)
        rec.log("world/tcp/cad_image/fov_linear", rr.LineStrips3D(overlays["linear"][0], colors=[150, 150, 150],
                                                                   radii=rr.Radius.ui_points(0.75)), static=True)
        # styles once, static; the queued rows carry only the data
        for name in _ARRAYS:
            rec.log(f"channels/{name}/picks", rr.Points2D.from_fields(colors=[255, 60, 60], radii=rr.Radius.ui_points(2.0)),
                    static=True)
            rec.log(f"channels/{name}/fit", rr.LineStrips2D.from_fields(colors=[60, 255, 120],
                                                                        radii=rr.Radius.ui_points(1.0)), static=True)
        rec.log("world/tcp/image/arrival", rr.Points3D.from_fields(colors=[255, 60, 60], radii=rr.Radius.ui_points(5)),
                static=True)
        rec.log("world/tcp/image/arrival_arc", rr.LineStrips3D.from_fields(colors=[255, 60, 60],
                                                                           radii=rr.Radius.ui_points(1.5)), static=True)
        rec.log("world/phantom", rr.Points3D.from_fields(colors=[255, 220, 0], radii=rr.Radius.ui_points(3)), static=True)
        for name, label in (("lateral", "lateral"), ("axial", "axial / range"), ("elevation", "elevation")):
            rec.log(f"plots/residuals/{name}", rr.SeriesPoints(names=label, marker_sizes=2), static=True)
        for name, label in (("sd_rotation_deg", "SD rotation (deg, worst direction)"),
                            ("sd_translation_mm", "SD translation (mm, worst direction)")):
            rec.log(f"plots/estimate/{name}", rr.SeriesLines(names=label), static=True)
        rec.log("world/tcp/estimate/fov_linear", rr.LineStrips3D(image_overlays(self.config)["linear"][0],
                                                                 colors=[255, 0, 255], radii=rr.Radius.ui_points(1.0)),
                static=True)

    # -- robot state
    def _queue_poses(self, timeline, seq, t, pos: np.ndarray, quat: np.ndarray) -> None:
        """Every moving link and then the TCP at k instants: ``pos`` (k, n, 3) m, ``quat`` (k, n, 4) xyzw, Base."""
        for j, entity in enumerate(self._pose_entities):
            self._queue.add_rows(entity, timeline, seq, t, self.rr.Transform3D, translation=pos[:, j], quaternion=quat[:, j])

    def _log_state(self, timeline: str, seq: int, t: float, tcp_pose, q) -> None:
        """The links (MuJoCo state, or DH kinematics of the reported joints ``q``) and the reported TCP pose
        (m, rotation vector; converted with the others at send time)."""
        _, pos, quat = self.links.poses(None if self.links.from_state else q)
        self._states.setdefault(timeline, []).append((seq, t, pos, quat, np.array(tcp_pose, float)))

    def _log_motion(self, arm) -> None:
        """Simulation: the arm's last motion, sampled at ``recording.motion_hz`` of simulated time, on the
        robot_time timeline only (links and TCP from the MuJoCo joints)."""
        mo = getattr(arm, "last_motion", None)
        if self.cfg.motion_hz <= 0 or mo is None or mo is self._motion_seen or not self.links.from_state:
            return
        self._motion_seen = mo
        n = int(mo.index)
        if n < 2:
            return
        step = max(1, int(round(1.0 / (self.cfg.motion_hz * (mo.t[1] - mo.t[0])))))
        k = np.arange(step - 1, n - 1, step)  # the settled end is logged with the acquisition itself
        k = k[np.isfinite(mo.q_actual[k]).all(axis=1)]
        if k.size:  # kinematics at send time, for every queued frame at once
            self._motion.append((arm.sim_time_s - mo.t[n - 1] + mo.t[k], mo.q_actual[k]))

    # -- channel data and arrivals
    def _log_channels(self, timeline: str, seq: int, t: float, data, seg) -> None:
        rr, add = self.rr, self._queue.add
        t0 = float(np.asarray(data.t0_per_acq()[0]))
        dec = self.cfg.decimation
        arrays = [("linear", data.rf, data.elements_mm, seg.linear)]
        if data.rf2 is not None:
            arrays.append(("convex", data.rf2, data.elements2_mm, seg.convex))
        source = seg.position_mm()[0]
        for name, rf, elements, arrivals in arrays:
            if self.cfg.channel_data:
                img = envelope_image(rf[0], dec, self.cfg.range_db)
                fmt = rr.components.ImageFormat(width=img.shape[1], height=img.shape[0], color_model="L",
                                                channel_datatype="U8")
                add(f"channels/{name}/image", timeline, seq, t, rr.Image, buffer=img.reshape(-1), format=fmt)
            picks, fit = np.zeros((0, 2)), []
            if arrivals is not None and bool(np.asarray(arrivals.ok)[0]):
                d = np.asarray(arrivals.distance_mm)[0]
                used = np.isfinite(d)
                picks = np.column_stack([arrival_samples(d[used], data.sos, t0, data.fs) / dec, np.flatnonzero(used) + 0.5])
                if np.isfinite(source).all():  # the 3-D point: both arrays' arrival curves
                    dist = np.linalg.norm(np.asarray(elements, float) - source, axis=1)
                elif name == "linear" and np.isfinite(seg.range_mm[0]):  # linear array alone: lateral and range
                    dist = np.hypot(np.asarray(elements, float)[:, 0] - seg.lateral_mm[0], seg.range_mm[0])
                else:
                    dist = None
                if dist is not None:
                    fit = [np.column_stack([arrival_samples(dist, data.sos, t0, data.fs) / dec, np.arange(len(dist)) + 0.5])]
            add(f"channels/{name}/picks", timeline, seq, t, rr.Points2D, positions=picks)
            add(f"channels/{name}/fit", timeline, seq, t, rr.LineStrips2D, strips=fit)

    def _log_arrival(self, timeline: str, seq: int, t: float, ok: bool, position_mm, range_mm: float) -> None:
        """The segmented element in the image frame (mm): the 3-D point, or for the linear array alone the arc
        of positions at its lateral and range (elevation unknown)."""
        rr, add = self.rr, self._queue.add
        p = np.asarray(position_mm, float)
        point, arc = np.zeros((0, 3)), []
        if ok and np.isfinite(p).all():
            point = p[None]
        elif ok and np.isfinite(range_mm):
            a = np.radians(np.linspace(-8, 8, 17))
            arc = [np.column_stack([np.full_like(a, p[0]), range_mm * np.cos(a), range_mm * np.sin(a)])]
        add("world/tcp/image/arrival", timeline, seq, t, rr.Points3D, positions=point)
        add("world/tcp/image/arrival_arc", timeline, seq, t, rr.LineStrips3D, strips=arc)

    # -- protocol edges
    @_timed
    def log_midplane_sample(self, arm, offset_mm: float, amplitude: float, data, seg) -> None:
        """One sample of a midplane search: elevational offset (mm) from the search's start, the received
        amplitude (receiver units; 0 where no arrival), the arm's state and the channel data."""
        k, t = self._midplane_k, self._robot_time(arm)
        self._midplane_k += 1
        self._log_motion(arm)
        self._log_state(MIDPLANE, k, t, arm.get_actual_tcp_pose(), arm.get_actual_q())
        add = self._queue.add
        add("plots/midplane/amplitude", MIDPLANE, k, t, self.rr.Scalars, scalars=float(amplitude))
        add("plots/midplane/offset_mm", MIDPLANE, k, t, self.rr.Scalars, scalars=float(offset_mm))
        self._log_channels(MIDPLANE, k, t, data, seg)
        self._log_arrival(MIDPLANE, k, t, bool(seg.ok[0]), seg.position_mm()[0], float(seg.range_mm[0]))
        self._flush()

    @_timed
    def log_plan(self, plan, midplane: dict) -> None:
        """The planned pose set (TCP positions and the image axial axis at each, static) and, per pose group,
        the virtual phantom: the element's estimated Base position (CAD X at the midplane pose) minus the
        group's translations from its first point (m)."""
        rr, rec = self.rr, self.rec
        self._flush(force=True)  # the midplane searches
        T = pose_to_transform_m(plan.tcp_pose)  # (n, 4, 4), m
        axial = np.einsum("nij,j->ni", T[:, :3, :3], self.cad[:3, 1]) * 0.015
        group = np.asarray(plan.group)
        hue = (group * 0.618) % 1.0
        colors = _rgba(np.column_stack([0.3 + 0.7 * hue, np.full(len(group), 0.5), 1.0 - 0.7 * hue]))
        rec.log("world/plan/tcp", rr.Points3D(T[:, :3, 3], colors=colors, radii=rr.Radius.ui_points(2)), static=True)
        rec.log("world/plan/axial", rr.Arrows3D(origins=T[:, :3, 3], vectors=axial, colors=colors,
                                                radii=rr.Radius.ui_points(0.5)), static=True)
        ref = pose_to_transform_m(np.asarray(midplane["corrected_tcp_pose"], float))
        ref[:3, 3] *= 1e3
        element = (ref @ self.cad @ np.append(midplane["element_image_mm"], 1.0))[:3] * 1e-3
        for g in np.unique(group):
            idx = np.flatnonzero(group == g)
            self._phantom[int(g)] = element - (T[idx, :3, 3] - T[idx[0], :3, 3])

    @_timed
    def log_acquisition(self, acq, data, seg, arm=None) -> None:
        """One acquisition: the arm's state (and, in simulation, its motion there), the channel data of both
        arrays with the picked arrivals and the fitted arrival curve, the segmented point, amplitude and SNR."""
        i, t = acq.index, acq.time_s
        if arm is not None:
            self._log_motion(arm)
        self._log_state(ACQUISITION, i, t, acq.tcp_pose, acq.q)
        rr, add = self.rr, self._queue.add
        if acq.group != self._group and acq.group in self._phantom:
            add("world/phantom", ACQUISITION, i, t, rr.Points3D, positions=self._phantom[acq.group])
        self._group = acq.group
        self._tcp_by_group.setdefault(int(acq.group), []).append(np.asarray(acq.tcp_pose, float)[:3])
        add("plots/acquisition/amplitude", ACQUISITION, i, t, rr.Scalars,
            scalars=acq.amplitude if np.isfinite(acq.amplitude) else 0.0)
        add("plots/acquisition/snr_db", ACQUISITION, i, t, rr.Scalars, scalars=acq.snr_db if np.isfinite(acq.snr_db) else 0.0)
        self._log_channels(ACQUISITION, i, t, data, seg)
        self._log_arrival(ACQUISITION, i, t, acq.ok, acq.image_mm, acq.range_mm)
        self._flush()

    @_timed
    def log_recorded(self, acquisitions, midplane: dict | None = None) -> None:
        """A resumed session: what earlier sessions recorded, from the run directory (the acquisitions' poses,
        segmented points, amplitudes and SNRs; the midplane searches' amplitudes), so this segment alone shows
        the whole run. Their channel data stays in the earlier segments. (An adaptive run's earlier estimates:
        ``log_estimate`` for each entry of estimates.json, after this.)"""
        rr, add = self.rr, self._queue.add
        for acq in acquisitions:
            i, t = acq.index, acq.time_s
            self._tcp_by_group.setdefault(int(acq.group), []).append(np.asarray(acq.tcp_pose, float)[:3])
            self._log_state(ACQUISITION, i, t, acq.tcp_pose, acq.q)
            add("plots/acquisition/amplitude", ACQUISITION, i, t, rr.Scalars,
                scalars=acq.amplitude if np.isfinite(acq.amplitude) else 0.0)
            add("plots/acquisition/snr_db", ACQUISITION, i, t, rr.Scalars,
                scalars=acq.snr_db if np.isfinite(acq.snr_db) else 0.0)
            self._log_arrival(ACQUISITION, i, t, acq.ok, acq.image_mm, acq.range_mm)
        if midplane:
            searches = [midplane, *midplane.get("extra", [])]
            amp = np.concatenate([np.asarray(m["amplitudes"], float) for m in searches])
            off = np.concatenate([np.asarray(m["offsets_mm"], float) for m in searches])
            index = [rr.TimeColumn(MIDPLANE, sequence=np.arange(len(amp)))]
            self.rec.send_columns("plots/midplane/amplitude", indexes=index, columns=rr.Scalars.columns(scalars=amp))
            self.rec.send_columns("plots/midplane/offset_mm", indexes=index, columns=rr.Scalars.columns(scalars=off))
        self._flush(force=True)

    # -- evaluation edges
    @_timed
    def log_calibration(self, result, summary: dict, obs, acquisition_index) -> None:
        """The calibration: the image frame placed by the calibrated X (static, so every step shows the image
        plane through X), the element's estimate, every acquisition's point reconstructed in Base, the
        per-acquisition residuals as series (mm) and the accuracy/precision scalars (mm)."""
        from mapcal.calibration.metrics import reconstruct_in_base
        from mapcal.outputs.report import summary_markdown

        rr, rec = self.rr, self.rec
        self._flush(force=True)
        rec.log("world/tcp/image", _image_transform(rr, result.image_to_tcp), static=True)
        rec.log("world/element/estimate", rr.Points3D([result.element_in_base_mm * 1e-3], colors=[255, 0, 255],
                                                      radii=rr.Radius.ui_points(6), labels=["element (calibrated)"]),
                static=True)
        pts = reconstruct_in_base(obs.subset(obs.full), result.image_to_tcp) * 1e-3
        rec.log("world/reconstructed", rr.Points3D(pts, colors=[255, 120, 255], radii=rr.Radius.ui_points(1.5)), static=True)
        index = np.asarray(acquisition_index, int)
        res = np.asarray(result.residuals_mm)[: len(index)]
        for k, name in enumerate(("lateral", "axial", "elevation")):
            used = np.isfinite(res[:, k])
            rec.send_columns(f"plots/residuals/{name}", indexes=[rr.TimeColumn(ACQUISITION, sequence=index[used])],
                             columns=rr.Scalars.columns(scalars=res[used, k]))
        for name, entry in summary["holdout"]["methods"].items():
            for key in ("precision_mm", "accuracy_mm", "internal_precision_mm", "internal_accuracy_mm"):
                if entry.get(key) is not None:
                    rec.log(f"results/{_entity_name(name)}/{key}", rr.Scalars(float(entry[key])), static=True)
        rec.log("results/summary", rr.TextDocument(summary_markdown(summary, result), media_type="text/markdown"),
                static=True)

    @_timed
    def log_estimate(self, entry: dict, events: list) -> None:
        """One online estimate of the adaptive protocol (an entry of estimates.json, mapcal.outputs.estimates) at
        acquisition index ``n_acquisitions - 1`` (the last acquisition it used): X's SDs in the worst direction as
        series (plots/estimate), the image frame placed by the estimated X (world/tcp/estimate, with the linear
        array's field of view), the element's estimate, and markers on the TCP positions of every pose group the
        estimates followed so far (world/chosen: the group just refitted is this entry's ``group``). ``events``:
        the run's local searches so far (estimates.json ``events``); the new ones go to the log (log/protocol)."""
        rr, rec = self.rr, self.rec
        self._flush(force=True)  # the acquisitions first, so the estimate follows them on the timelines
        i = int(entry["n_acquisitions"]) - 1
        rec.set_time(ACQUISITION, sequence=max(i, 0))
        for name in ("sd_rotation_deg", "sd_translation_mm"):
            rec.log(f"plots/estimate/{name}", rr.Scalars(float(entry[name])))
        rec.log("world/tcp/estimate", _image_transform(rr, np.asarray(entry["image_to_tcp"], float)))
        rec.log("world/element/online", rr.Points3D([np.asarray(entry["element_in_base_mm"], float) * 1e-3],
                                                    colors=[255, 0, 255], radii=rr.Radius.ui_points(4),
                                                    labels=["element (online estimate)"]))
        tcp = self._tcp_by_group.get(int(entry["group"]), [])
        if tcp:
            self._chosen.append(np.array(tcp))
        if self._chosen:
            rec.log("world/chosen", rr.Points3D(np.concatenate(self._chosen), colors=[255, 0, 255],
                                                radii=rr.Radius.ui_points(4)))
        for ev in events[self._events_seen:]:
            offsets = ", ".join(f"{v:+.2f}" for v in ev.get("offsets_mm", []))
            rec.log("log/protocol", rr.TextLog(f"group {ev.get('group')}: local search "
                                               f"{'found' if ev.get('found') else 'did not find'} the element "
                                               f"(offsets {offsets} mm)", level="INFO" if ev.get("found") else "WARN"))
        self._events_seen = max(self._events_seen, len(events))
        rec.reset_time()

    @_timed
    def log_truth(self, truth: dict) -> None:
        """Simulation truth, for evaluation only: the true image frame on the TCP (its image plane outline)
        and the element's true Base position."""
        rr, rec = self.rr, self.rec
        rec.log("world/tcp/true_image", _image_transform(rr, np.asarray(truth["image_to_tcp"])), static=True)
        rec.log("world/tcp/true_image/fov_linear", rr.LineStrips3D(image_overlays(self.config)["linear"][0],
                                                                   colors=[60, 255, 120], radii=rr.Radius.ui_points(1.0)),
                static=True)
        rec.log("world/truth/element", rr.Points3D([np.asarray(truth["element_in_base_mm"]) * 1e-3], colors=[60, 255, 120],
                                                   radii=rr.Radius.ui_points(6), labels=["element (truth)"]), static=True)

    def close(self) -> None:
        """Send what is queued, flush and close every sink (the file gets its footer)."""
        if self._closed:
            return
        self._closed = True
        t0 = time.perf_counter()
        self._flush(force=True)
        try:
            self.rec.flush(timeout_sec=self.CLOSE_TIMEOUT_S)
        except RuntimeError as exc:  # a live viewer went away: the file is complete, the stream is not
            print(f"warning: the live viewer did not take the whole recording ({exc}); {self.path} has it all",
                  file=sys.stderr)
        self.rec.disconnect()
        self.elapsed_s += time.perf_counter() - t0


def _entity_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name)


# --------------------------------------------------------------------------------------------------- open
def open_recorder(run, config, rig, *, spawn: bool | None = None, connect: str | None = None):
    """The recorder of this session of ``run``: a new segment file (run.rrd, then run-resume-N.rrd on each
    resume; every segment of a run shares one recording id, kept in recording.json), plus a viewer spawned on
    127.0.0.1 (``spawn``) and/or a viewer at ``connect``. A NullRecorder if ``recording.enabled`` is false."""
    cfg = config.recording
    spawn = cfg.spawn if spawn is None else spawn
    connect = cfg.connect if connect is None else connect
    check_live_options(config, spawn, connect)
    if not cfg.enabled:
        return NullRecorder()
    urls = [grpc_url(connect)] if connect else []
    if spawn:
        urls.append(spawn_viewer())
    urls = list(dict.fromkeys(urls))  # --spawn and --connect to the same viewer: one sink
    meta_path = run.path / "recording.json"
    meta = run.read_json("recording.json") if meta_path.is_file() else {}
    recording_id = meta.get("recording_id") or str(uuid.uuid4())
    path = next_segment(run.path)
    run.write_json("recording.json", {"format": "mapcal.recording/1", "application_id": APPLICATION_ID,
                                      "recording_id": recording_id,
                                      "segments": [p.name for p in segment_files(run.path)] + [path.name]})
    links = rig.links() if getattr(rig, "links", None) else DhLinks(config.rig.arm_model())  # the rig draws itself
    return Recorder(path, config, links, recording_id=recording_id,
                    sim_time=hasattr(rig.arm, "sim_time_s"), live_urls=urls)
