"""Benchmark of the simulated UR5 (envs/arm.py): IK solve time and simulated seconds per wall second.

- IK: median / p90 time of ``inverse_kinematics`` from home to each of the 125 protocol poses (image frame at
  home turned about its x, y, z axes, −10…10° in 5° steps, about the image origin), and the worst residual.
- Motion: the protocol's motions at the default speeds — moveL to each protocol pose in grid order, and at each
  the 5-point virtual phantom (pure Base translations, 10 mm tetrahedron) and back — with MuJoCo dynamics,
  collision checks, settle phase and readback; real-time factor = simulated s / wall s. Also moveJ home→pose.
  Run at the scene's physics step (2 ms) and, for comparison, at 4 ms. Goal: >= 50x real time.

    python scripts/bench_rig.py [--out bench-out/rig.json] [--poses 125]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs.arm import SimulatedArm  # noqa: E402
from envs.scene import build_scene  # noqa: E402
from mapcal.calibration.geometry import pose_to_transform, pose_to_transform_m, rotation_angle_deg, transform_to_pose  # noqa: E402
from mapcal.calibration.synthetic import grid_rotations, phantom_offsets_mm  # noqa: E402
from mapcal.config import Config  # noqa: E402

GOAL_REALTIME = 50.0


def protocol_poses(arm: SimulatedArm) -> np.ndarray:
    X = arm.scene.cad_image_to_tcp_mm
    image_home = pose_to_transform(arm.forward_kinematics(arm.scene.home_q)) @ X
    rots = grid_rotations().as_matrix()
    image = np.repeat(image_home[None], len(rots), axis=0)
    image[:, :3, :3] = image_home[:3, :3] @ rots
    return transform_to_pose(image @ np.linalg.inv(X))


def bench_ik(arm: SimulatedArm, poses: np.ndarray) -> dict:
    home = np.asarray(arm.scene.home_q)
    for p in poses[:10]:  # warm-up
        arm.inverse_kinematics(p, home)
    times, res_m, res_rad = [], [], []
    for p in poses:
        t0 = time.perf_counter()
        q = arm.inverse_kinematics(p, home)
        times.append(time.perf_counter() - t0)
        A = pose_to_transform_m(arm.forward_kinematics(q))
        B = pose_to_transform_m(p)
        res_m.append(np.linalg.norm(A[:3, 3] - B[:3, 3]))
        res_rad.append(np.radians(rotation_angle_deg(A[:3, :3], B[:3, :3])))
    t = np.array(times) * 1e3
    return {"n": len(poses), "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
            "max_ms": float(t.max()), "max_residual_m": float(max(res_m)), "max_residual_rad": float(max(res_rad))}


def bench_motion(config: Config, scene, poses: np.ndarray, timestep: float | None) -> dict:
    arm = SimulatedArm(scene, config, np.random.default_rng(0), timestep=timestep)
    offsets_m = phantom_offsets_mm(5, 10.0) * 1e-3
    n_move_l = n_move_j = 0
    plan_s = 0.0
    worst_mm = worst_deg = 0.0
    sim0, wall = arm.sim_time_s, 0.0  # wall: motions and readback only, not the truth comparison

    def timed_move_l(target) -> None:
        nonlocal wall, plan_s, n_move_l
        t0 = time.perf_counter()
        arm.start_move_l(target)
        t1 = time.perf_counter()
        arm.advance(np.inf)
        arm.get_actual_tcp_pose()
        wall += time.perf_counter() - t0
        plan_s += t1 - t0
        n_move_l += 1

    for pose in poses:
        timed_move_l(pose)
        for off in list(offsets_m[1:]) + [offsets_m[0]]:  # the virtual phantom and back
            target = pose.copy()
            target[:3] += off
            timed_move_l(target)
            A = pose_to_transform_m(arm.true_tcp_pose())
            B = pose_to_transform_m(target)
            worst_mm = max(worst_mm, 1e3 * np.linalg.norm(A[:3, 3] - B[:3, 3]))
            worst_deg = max(worst_deg, float(rotation_angle_deg(A[:3, :3], B[:3, :3])))
    wall_l, sim_l = wall, arm.sim_time_s - sim0
    # moveJ between home and every 5th pose's joints
    qs = [arm.inverse_kinematics(p, scene.home_q) for p in poses[::5]]
    sim0, wall0 = arm.sim_time_s, time.perf_counter()
    for q in qs:
        arm.move_j(q)
        arm.move_j(scene.home_q)
        n_move_j += 2
    wall_j, sim_j = time.perf_counter() - wall0, arm.sim_time_s - sim0
    return {
        "timestep_s": arm.dt,
        "movel": {"n": n_move_l, "sim_s": sim_l, "wall_s": wall_l, "realtime_factor": sim_l / wall_l,
                  "planning_wall_share": plan_s / wall_l, "mean_sim_s_per_move": sim_l / n_move_l},
        "movej": {"n": n_move_j, "sim_s": sim_j, "wall_s": wall_j, "realtime_factor": sim_j / wall_j},
        "settled_error_max_mm": worst_mm, "settled_error_max_deg": worst_deg,
        "settle_time_s": config.simulation.settle_time_s,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench-out/rig.json")
    parser.add_argument("--poses", type=int, default=125, help="protocol poses to visit (grid order)")
    args = parser.parse_args(argv)

    # truth-side errors off so the settled error measures tracking alone; they cost nothing at run time
    config = Config(simulation=Config().simulation.model_copy(update={"robot_repeatability_mm": 0.0}))
    scene = build_scene(config)
    arm = SimulatedArm(scene, config, np.random.default_rng(0))
    poses = protocol_poses(arm)[: args.poses]
    ik = bench_ik(arm, protocol_poses(arm))
    runs = [bench_motion(config, scene, poses, dt) for dt in (None, 0.004)]

    lines = [
        "| measure | value |", "|---|---|",
        f"| IK home → protocol pose, median | {ik['median_ms']:.3f} ms "
        f"(p90 {ik['p90_ms']:.3f}, max {ik['max_ms']:.3f}) |",
        f"| IK worst residual (125 poses) | {ik['max_residual_m']:.1e} m / {ik['max_residual_rad']:.1e} rad |",
    ]
    for r in runs:
        dt = f"{r['timestep_s'] * 1e3:g} ms step"
        lines += [
            f"| moveL protocol + phantom, {dt} | {r['movel']['realtime_factor']:.0f}x real time "
            f"({r['movel']['n']} moves, {r['movel']['sim_s']:.1f} s simulated in {r['movel']['wall_s']:.2f} s; "
            f"planning {100 * r['movel']['planning_wall_share']:.0f}% of wall) |",
            f"| moveJ home ↔ pose, {dt} | {r['movej']['realtime_factor']:.0f}x real time ({r['movej']['n']} moves) |",
            f"| settled TCP error after {r['settle_time_s'] * 1e3:g} ms, {dt} | "
            f"{r['settled_error_max_mm'] * 1e3:.1f} µm / "
            f"{r['settled_error_max_deg'] * 3600:.2f}\" (max) |",
        ]
    goal_ok = runs[0]["movel"]["realtime_factor"] >= GOAL_REALTIME
    lines.append(f"| goal ≥ {GOAL_REALTIME:g}x real time at the scene's step | {'met' if goal_ok else 'NOT met'} |")
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "ik": ik, "motion": runs, "goal_realtime_factor": GOAL_REALTIME, "goal_met": goal_ok,
        "machine": {"python": platform.python_version(), "mujoco": mujoco.__version__, "cpus": os.cpu_count(),
                    "processor": platform.processor() or platform.machine()},
    }, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
