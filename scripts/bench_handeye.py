"""Benchmark mapcal's hand-eye solvers against OpenCV's ``cv2.calibrateHandEye``, method by method.

Data: ``--poses`` of the 125-pose grid (rotations about x, y, z of a reference frame, -10..10 deg in 5 deg
steps, turning about a point ~180 mm in front of the TCP), image poses with 0.1 deg / 0.2 mm noise; all pose
pairs. Ours is timed from absolute poses (``solve_handeye_poses``: relative motions included); OpenCV's call is
timed alone, with its input lists prepared beforehand. Median of ``--runs`` runs each, interleaved, in one
process. Writes a JSON report (``--out``) and prints a table.

    python scripts/bench_handeye.py [--poses 60] [--runs 30] [--out bench-out/handeye.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration import handeye
from mapcal.calibration.geometry import invert, make_transform, transform_error

CV_FLAGS = {"tsai": "CALIB_HAND_EYE_TSAI", "park": "CALIB_HAND_EYE_PARK", "horaud": "CALIB_HAND_EYE_HORAUD",
            "andreff": "CALIB_HAND_EYE_ANDREFF", "daniilidis": "CALIB_HAND_EYE_DANIILIDIS"}


def grid_data(n_poses: int, rng: np.random.Generator, rot_noise_deg: float = 0.1, trans_noise_mm: float = 0.2):
    """(tcp_to_base (n, 4, 4), image_to_phantom (n, 4, 4), X (4, 4)), all mm."""
    ang = np.arange(-10.0, 10.1, 5.0)
    ax, ay, az = np.meshgrid(ang, ang, ang, indexing="ij")
    rot = Rotation.from_euler("XYZ", np.stack([ax.ravel(), ay.ravel(), az.ravel()], 1), degrees=True).as_matrix()
    reference = make_transform(Rotation.from_euler("xyz", [180, 0, 30], degrees=True).as_matrix(), [450, -80, 320])
    pivot = make_transform(np.eye(3), [0.0, 10.0, 180.0])
    b = reference @ pivot @ make_transform(rot, np.zeros(3)) @ invert(pivot)
    b[:, :3, 3] += rng.normal(scale=2.0, size=(len(b), 3))
    b = b[rng.choice(len(b), n_poses, replace=False)]
    x = make_transform(Rotation.from_euler("xyz", [92, -3, 88], degrees=True).as_matrix(), [12.0, -35.0, 160.0])
    phantom_inv = invert(make_transform(Rotation.from_euler("z", 70, degrees=True).as_matrix(), [430, -60, 150]))
    noise = make_transform(
        Rotation.from_rotvec(rng.normal(scale=np.radians(rot_noise_deg), size=(n_poses, 3))).as_matrix(),
        rng.normal(scale=trans_noise_mm, size=(n_poses, 3)),
    )
    return b, phantom_inv @ b @ x @ noise, x


def timed_ms(fn, runs: int) -> list[float]:
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=60)
    parser.add_argument("--runs", type=int, default=30, help="timed runs per method and implementation (>= 20)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench-out/handeye.json"))
    args = parser.parse_args(argv)
    if args.runs < 20:
        parser.error("--runs must be at least 20")
    import cv2

    rng = np.random.default_rng(args.seed)
    b, a, x = grid_data(args.poses, rng)
    target2cam = invert(a)
    cv_args = (list(b[:, :3, :3]), list(b[:, :3, 3]), list(target2cam[:, :3, :3]), list(target2cam[:, :3, 3]))
    n_pairs = len(handeye.pose_pairs(args.poses))

    rows = []
    for method in handeye.METHODS:
        flag = getattr(cv2, CV_FLAGS[method])

        def ours():
            return handeye.solve_handeye_poses(b, a, method)

        def opencv():
            return cv2.calibrateHandEye(*cv_args, method=flag)

        x_ours, (rot_cv, t_cv) = ours(), opencv()  # warm-up, and the estimates
        x_cv = make_transform(rot_cv, np.ravel(t_cv))
        t_ours, t_cv_ms = [], []
        for _ in range(args.runs):  # interleaved, so that load on the machine hits both alike
            t_ours += timed_ms(ours, 1)
            t_cv_ms += timed_ms(opencv, 1)
        ours_ms, cv_ms = float(np.median(t_ours)), float(np.median(t_cv_ms))
        rows.append({
            "method": method,
            "ours_ms": ours_ms,
            "opencv_ms": cv_ms,
            "ratio_ours_over_opencv": ours_ms / cv_ms,
            "ours_error_deg_mm": list(transform_error(x_ours, x)),
            "opencv_error_deg_mm": list(transform_error(x_cv, x)),
        })

    report = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "poses": args.poses,
        "pairs": n_pairs,
        "runs": args.runs,
        "seed": args.seed,
        "noise": {"rotation_deg": 0.1, "translation_mm": 0.2},
        "timing": "median wall-clock ms of one solve; ours from absolute poses (relative motions included), "
                  "OpenCV's calibrateHandEye call alone",
        "versions": {"python": platform.python_version(), "numpy": np.__version__,
                     "scipy": __import__("scipy").__version__, "opencv": cv2.__version__},
        "cpus": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")

    print(f"hand-eye: {args.poses} grid poses, {n_pairs} pairs, median of {args.runs} runs, {os.cpu_count()} CPUs")
    print(f"{'method':<11} {'ours ms':>8} {'OpenCV ms':>10} {'ours/OpenCV':>12}   {'ours err deg/mm':>16} "
          f"{'OpenCV err deg/mm':>18}")
    for r in rows:
        eo, ec = r["ours_error_deg_mm"], r["opencv_error_deg_mm"]
        print(f"{r['method']:<11} {r['ours_ms']:8.2f} {r['opencv_ms']:10.2f} {r['ratio_ours_over_opencv']:12.2f}   "
              f"{eo[0]:7.3f} / {eo[1]:6.3f} {ec[0]:8.3f} / {ec[1]:7.3f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
