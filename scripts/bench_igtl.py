"""The OpenIGTLink stream and the sequence file, measured (README "Using the calibration in PLUS, 3D Slicer and
OpenIGTLink"): how fast the streamer sends to a pyigtl client on loopback, and a default rehearsal with --igtl
(what a client receives, the run's time with and without the stream, the size of run.mha).

    python scripts/bench_igtl.py [--poses 2000] [--no-rehearsal]     # writes bench-out/igtl.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyigtl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mapcal.config import Config  # noqa: E402
from mapcal.outputs.export import pixel_to_image_mm, thumbnail_geometry  # noqa: E402
from mapcal.fileio import atomic_write_json  # noqa: E402
from mapcal.outputs.igtl import IgtlStreamer  # noqa: E402


class Counter(dict):
    def __init__(self):
        super().__init__()
        self.n, self.first, self.last, self.lock = {}, None, None, threading.Lock()

    def __setitem__(self, name, message):
        with self.lock:
            self.n[name] = self.n.get(name, 0) + 1
            self.first = self.first or time.perf_counter()
            self.last = time.perf_counter()
        super().__setitem__(name, message)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client(port):
    c = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    c.incoming_messages = counter = Counter()
    return c, counter


def throughput(n: int, with_image: bool) -> dict:
    config, rng = Config(), np.random.default_rng(0)
    port = free_port()
    streamer = IgtlStreamer("127.0.0.1", port, np.eye(4), pixel_to_image_mm(thumbnail_geometry(config)),
                            send_image=with_image, sequence_cfg=config.sequence)
    c, got = client(port)
    while streamer.server.n_clients() == 0:
        time.sleep(0.01)
    image = rng.integers(0, 256, (256, 128), dtype=np.uint8)
    poses = np.column_stack([rng.uniform(0.3, 0.6, (n, 3)), rng.uniform(-1, 1, (n, 3))])
    t0 = time.perf_counter()
    for pose in poses:
        streamer.send_pose(pose, image)
        time.sleep(0.002)  # a pose every 2 ms at most: 500 Hz, far above the protocol's rate
    sent_s = streamer.elapsed_s
    deadline = time.monotonic() + 10
    while got.n.get("ProbeToReference", 0) < n and time.monotonic() < deadline:
        time.sleep(0.01)
    wall = time.perf_counter() - t0
    c.stop()
    streamer.close()
    return {"poses": n, "image": with_image, "received_probe": got.n.get("ProbeToReference", 0),
            "received_images": got.n.get("Image", 0), "send_pose_us": sent_s / n * 1e6,
            "poses_per_s": got.n.get("ProbeToReference", 0) / wall}


def rehearsal(out: Path, igtl: bool) -> dict:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    port = free_port()
    c, got = client(port) if igtl else (None, None)
    args = [sys.executable, "-m", "mapcal.cli", "rehearse", "--out", str(out), "--quiet"] + (["--igtl", str(port)] if igtl else [])
    t0 = time.perf_counter()
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(proc.stderr)
    time.sleep(0.5)
    result = {"wall_s": wall, "timing": json.loads((out / "timing.json").read_text())}
    mha = out / "run.mha"
    if mha.is_file():
        result["run_mha_mb"] = mha.stat().st_size / 1e6
    acq_bytes = sum(f.stat().st_size for f in (out / "acquisitions").iterdir())
    result["acquisitions_mb"] = acq_bytes / 1e6
    if igtl:
        c.stop()
        mid = json.loads((out / "midplane.json").read_text())
        n_mid = sum(len(m["offsets_mm"]) for m in [mid, *mid["extra"]])
        n_acq = len(list((out / "acquisitions").iterdir()))
        result.update({"received": dict(got.n), "expected_transforms_each": n_mid + n_acq + 1,
                       "expected_images": n_mid + n_acq, "stream_s": got.last - got.first,
                       "messages_per_s": sum(got.n.values()) / (got.last - got.first),
                       "poses_per_s": got.n.get("ProbeToReference", 0) / (got.last - got.first)})
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=2000)
    parser.add_argument("--no-rehearsal", action="store_true")
    args = parser.parse_args()
    out = {"throughput": [throughput(args.poses, False), throughput(args.poses, True)]}
    for row in out["throughput"]:
        print(f"streamer, {'with' if row['image'] else 'without'} IMAGE: {row['send_pose_us']:.0f} us per pose to send, "
              f"{row['received_probe']}/{row['poses']} poses received, {row['poses_per_s']:.0f} poses/s")
    if not args.no_rehearsal:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            out["rehearsal_igtl"] = r = rehearsal(Path(tmp) / "igtl", True)
            out["rehearsal_plain"] = p = rehearsal(Path(tmp) / "plain", False)
        print(f"rehearsal --igtl: {r['received']} (expected {r['expected_transforms_each']} transforms each, "
              f"{r['expected_images']} images) over {r['stream_s']:.1f} s: {r['messages_per_s']:.0f} messages/s, "
              f"{r['poses_per_s']:.0f} poses/s; wall {r['wall_s']:.1f} s against {p['wall_s']:.1f} s without")
        print(f"run.mha {r['run_mha_mb']:.1f} MB, acquisitions/ {r['acquisitions_mb']:.1f} MB; sequence file written in "
              f"{r['timing']['sequence_file']:.2f} s")
    atomic_write_json(ROOT / "bench-out" / "igtl.json", out)


if __name__ == "__main__":
    main()
