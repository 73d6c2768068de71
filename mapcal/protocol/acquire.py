"""One acquisition of any protocol (grid or adaptive): move and acquire (capture), then segment, write it atomically
and log it (finish), serially or in the pipeline beside the next motions; and the acquisitions' progress bar.
TCP poses are ur_rtde poses (m, rotation vector rad) in Base."""

from __future__ import annotations

import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np
from tqdm import tqdm

from mapcal.acoustics.segmentation import segment
from mapcal.acoustics.wavefront import wavefront_offsets
from mapcal.config import Config
from mapcal.outputs.sequence import thumbnail
from mapcal.protocol.dataset import Acquisition, RunDirectory


@dataclass
class Capture:
    """One acquisition's raw record, as captured after its move: the reported TCP pose (6,) m, rotvec, Base and
    joints (6,) rad, the channel data (or its loader: a receiver's ``capture()``) and the time it was taken (s:
    simulated, else Unix)."""

    index: int
    group: int
    point: int
    tcp_pose: np.ndarray
    q: np.ndarray
    data: object
    time_s: float


def capture(rig, config: Config, index: int, group: int, point: int, tcp_pose: np.ndarray) -> Capture:
    """Move to ``tcp_pose`` (m, rotvec) and acquire: acquisition ``index``'s raw record.
    ``rig``: a mapcal.protocol.loop.Rig (its arm, receiver and timers)."""
    proto = config.protocol
    if rig.reseed is not None:  # the simulation's noise keyed by the pose, not by when it is visited
        rig.reseed(int(group), int(point))
    t0 = time.perf_counter()
    rig.arm.move_l(np.asarray(tcp_pose, dtype=float), proto.linear_speed, proto.linear_acceleration)
    tcp, q = rig.arm.get_actual_tcp_pose(), rig.arm.get_actual_q()
    t1 = time.perf_counter()
    take = getattr(rig.receiver, "capture", None)  # a receiver whose data is loaded later, beside the next motion
    data = take() if take is not None else rig.receiver.acquire()
    rig.timers["motion"] += t1 - t0
    rig.timers["acoustics"] += time.perf_counter() - t1
    return Capture(index, int(group), int(point), tcp, q, data, float(getattr(rig.arm, "sim_time_s", time.time())))


def finish(rig, config: Config, run: RunDirectory, cap: Capture, arm=None) -> Acquisition:
    """Segment ``cap``, write it atomically into ``run`` and log it (``arm``: the recorder's source of the
    simulated motion, None in the pipeline's worker, which never touches the arm); returns the acquisition."""
    t0 = time.perf_counter()
    data = cap.data() if callable(cap.data) else cap.data
    seg = segment(data, config.segmentation)
    wf = wavefront_offsets(seg, data.elements_mm, data.elements2_mm)
    t1 = time.perf_counter()
    acq = Acquisition(
        index=cap.index, group=cap.group, point=cap.point, tcp_pose=cap.tcp_pose, q=cap.q,
        image_mm=seg.position_mm()[0], range_mm=float(seg.range_mm[0]), amplitude=float(seg.amplitude[0]),
        snr_db=float(seg.snr_db[0]), ok=bool(seg.ok[0]), time_s=cap.time_s, quality=int(seg.quality[0]),
        rf=data.rf[0] if config.backend.save_raw else None,
        rf2=data.rf2[0] if config.backend.save_raw and data.rf2 is not None else None,
        thumbnail=thumbnail(data.rf[0], config.sequence.decimation, config.sequence.range_db)
        if config.sequence.thumbnails else None,
        wavefront_mm=np.stack([wf.offset_mm[0], wf.sd_mm[0], wf.scale_mm[0]], axis=1),
        wavefront_sensitivity=wf.sensitivity[0][0].astype(np.float32),
        wavefront_sensitivity2=None if wf.sensitivity[1] is None else wf.sensitivity[1][0].astype(np.float32),
        offset_gain=wf.offset_gain[0],
    )
    run.record(acq)
    rig.timers["segmentation"] += t1 - t0
    rig.timers["recording"] += time.perf_counter() - t1
    rig.recorder.log_acquisition(acq, data, seg, arm)
    return acq


@dataclass(frozen=True)
class ArmState:
    """The arm's report at one moment, read like the arm: TCP pose (6,) m, rotvec, Base; joints (6,) rad; time s."""

    tcp_pose: np.ndarray
    q: np.ndarray
    sim_time_s: float

    def get_actual_tcp_pose(self) -> np.ndarray:
        return self.tcp_pose

    def get_actual_q(self) -> np.ndarray:
        return self.q


class Pipeline:
    """Captured acquisitions finished (:func:`finish`: segmented, written, logged) beside the next motions by one
    worker thread, in capture order, at most ``depth`` waiting; ``threaded`` False: each at once in the caller's
    thread (the serial path). An acquisition counts once it is on disk: ``acquire``'s ``on_done`` then runs in the
    caller's thread, in capture order. A worker's error is raised in the caller's thread by the next ``acquire``,
    ``result`` or ``drain``, as the serial path raises it."""

    def __init__(self, rig, config: Config, run: RunDirectory, threaded: bool, depth: int = 2):
        self.rig, self.config, self.run, self.depth = rig, config, run, depth
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mapcal-finish") if threaded else None
        self._pending: deque = deque()  # (future, callback) in capture order

    def acquire(self, index: int, group: int, point: int, tcp_pose: np.ndarray,
                on_done: Callable[[Acquisition], None] | None = None) -> Future:
        """Move, acquire and queue acquisition ``index``; its Future (the Acquisition once it is on disk)."""
        while len(self._pending) >= self.depth:
            self._finish_first()
        cap = capture(self.rig, self.config, index, group, point, tcp_pose)
        if self._pool is None:
            fut = Future()
            fut.set_result(finish(self.rig, self.config, self.run, cap, self.rig.arm))
        else:
            fut = self._pool.submit(finish, self.rig, self.config, self.run, cap)
        self._pending.append((fut, on_done))
        while self._pending and self._pending[0][0].done():
            self._finish_first()
        return fut

    def beside(self, fn: Callable, *args) -> None:
        """Run ``fn(*args)`` in the worker after what is queued (serial path: now), e.g. logging a midplane
        sample; its errors are raised as a finished acquisition's are."""
        while len(self._pending) >= self.depth:
            self._finish_first()
        if self._pool is None:
            fn(*args)
            return
        self._pending.append((self._pool.submit(fn, *args), None))

    def arm_state(self):
        """The arm for a logger that runs later (``beside``): the arm itself on the serial path, else what it
        reports now (:class:`ArmState`); the worker never talks to the arm."""
        arm = self.rig.arm
        if self._pool is None:
            return arm
        return ArmState(arm.get_actual_tcp_pose(), arm.get_actual_q(), float(getattr(arm, "sim_time_s", time.time())))

    def _finish_first(self) -> None:
        fut, on_done = self._pending.popleft()
        acq = fut.result()
        if on_done is not None:
            on_done(acq)

    def result(self, fut: Future) -> Acquisition:
        """The acquisition of ``fut`` once it (and every one captured before it) is on disk."""
        while any(f is fut for f, _ in self._pending):
            self._finish_first()
        return fut.result()

    def drain(self) -> None:
        """Wait until every captured acquisition is on disk (raises the first worker error)."""
        while self._pending:
            self._finish_first()

    def salvage(self) -> None:
        """On a stop: write what is captured to disk; the worker's errors are dropped (the stop is the error
        reported; an acquisition that did not reach the disk is taken again on resume)."""
        while self._pending:
            try:
                self._finish_first()
            except Exception:  # noqa: BLE001, S112 - see the docstring
                continue

    def close(self) -> None:
        self.salvage()
        if self._pool is not None:
            self._pool.shutdown(wait=True)


class Progress:
    """The acquisitions' progress bar (stderr): found / taken and the median SNR of the last 50."""

    def __init__(self, total: int, initial: int, n_ok: int, progress: bool):
        self.bar = tqdm(total=total, initial=initial, desc="acquisitions", unit="acq", disable=not progress,
                        file=sys.stderr, dynamic_ncols=True)
        self.n_ok, self.snr = n_ok, []

    def update(self, acq: Acquisition) -> None:
        self.n_ok += acq.ok
        if np.isfinite(acq.snr_db):
            self.snr.append(acq.snr_db)
        snr = f"{np.median(self.snr[-50:]):.1f}" if self.snr else "-"
        self.bar.set_postfix(found=f"{self.n_ok}/{self.bar.n + 1}", snr_db=snr, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
