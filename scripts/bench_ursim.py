"""Benchmark the virtual UR controller (envs/ursim) with the unmodified ur_rtde client.

Per controller version (CB3 3.15.7 -> 125 Hz, e-Series 5.11.8 -> 500 Hz):
- RTDE streaming: packages/s achieved over ``--stream-s`` seconds and the jitter of the send intervals
  (server-side send timestamps, one RTDEReceiveInterface connected);
- moveL latency: wall time of a blocking ``RTDEControlInterface.moveL`` (measured in the client process)
  minus the simulated duration of the same motion on a direct SimulatedArm (profile + settle), i.e. what the
  RTDE / script handshake adds.

Then the default protocol of configs/ur5.toml, side by side in one run: `mapcal run --config configs/ur5.toml`
through the unmodified ur_rtde client against a fresh `mapcal ursim --daq-dir --seed S` (real time: the arm moves
in lockstep with wall time), once serial (``protocol.pipeline = false``: each acquisition segmented, written and
logged before the next move) and once pipelined (the default), and `mapcal rehearse --seed S` on the direct
simulated backend (the same simulated rig: mount error, robot errors, water temperature). Reported: wall times,
X's error against truth, and for both runs through ur_rtde the protocol's wall time (timing.json
``acquisition``: session start to the last acquisition on disk) over what its motions needed: the planned
profiles of every motion the controller ran (midplane searches included), the simulated arm's settling after
each, the protocol's settle wait after each moveL (protocol.settle_time_s) and the DAQ's capture time (the
controller's totals, printed when `mapcal ursim` stops).

    python scripts/bench_ursim.py                    # tables + bench-out/ursim.json (about 15 min)
    python scripts/bench_ursim.py --mode grid --steps 3    # a shorter grid (27 orientations x 5 points)
    python scripts/bench_ursim.py --mode both        # the grid and the adaptive protocol side by side
    python scripts/bench_ursim.py --skip-protocol    # streaming and moveL only (about 30 s)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from envs.arm import SimulatedArm  # noqa: E402
from envs.scene import build_scene  # noqa: E402
from envs.ursim import ClientProcess, VirtualController  # noqa: E402
from mapcal.config import Config, SimulationConfig  # noqa: E402

EXACT = SimulationConfig(robot_repeatability_mm=0.0, encoder_noise_rad=0.0, dh_error_m=0.0, dh_error_rad=0.0)
# targets relative to the start (home) pose, m: up out of the element's way, then a square above it
TARGETS = [np.array(d) for d in ([0, 0, 0.04], [0, 0.03, 0.04], [-0.03, 0.03, 0.04], [-0.03, -0.03, 0.04],
                                 [0, -0.03, 0.04], [0, 0, 0.04])]


def bench_version(version: str, stream_s: float, n_moves: int, host: str) -> dict:
    cfg = Config(simulation=EXACT)
    out = {"controller_version": version}
    with VirtualController(cfg, host=host, controller_version=version) as vc, ClientProcess(timeout_s=60) as cl:
        vc.rtde.keep_send_times = True
        cl.new("r", "rtde_receive.RTDEReceiveInterface", host)
        time.sleep(stream_s)
        t = np.array(vc.rtde.send_times[0])
        t = t[(t > t[0] + 0.2)]  # skip the start-up
        dt = np.diff(t) * 1e3
        out["stream"] = {"target_hz": 125.0 if vc.controller.version[0] <= 3 else 500.0,
                         "achieved_hz": float((len(t) - 1) / (t[-1] - t[0])),
                         "interval_mean_ms": float(dt.mean()), "interval_sd_ms": float(dt.std()),
                         "interval_p99_ms": float(np.percentile(dt, 99)), "interval_max_ms": float(dt.max()),
                         "packages": int(len(t))}
        out["physics"] = {"ticks": vc.controller.stats.ticks, "overruns": vc.controller.stats.overruns}
        cl.new("c", "rtde_control.RTDEControlInterface", host)

        # the same moves on a direct SimulatedArm (same config, same start)
        direct = SimulatedArm(build_scene(cfg), cfg, np.random.default_rng(0))
        rows = []
        p_start = np.array(cl.call("r", "getActualTCPPose"))
        for i in range(n_moves):
            target = p_start.copy()
            target[:3] += TARGETS[i % len(TARGETS)]
            direct.reset(np.array(cl.call("r", "getActualQ")))
            t0 = time.perf_counter()
            mo = direct.move_l(target, 0.25, 1.2)
            direct_wall = time.perf_counter() - t0
            sim_s = mo.n * direct.dt
            ok, wall = cl.timed("c", "moveL", target.tolist(), 0.25, 1.2)
            assert ok, "moveL failed"
            got = np.array(cl.call("r", "getActualTCPPose"))
            rows.append({"sim_motion_s": sim_s, "direct_compute_s": direct_wall, "client_wall_s": wall,
                         "overhead_ms": (wall - sim_s) * 1e3, "error_mm": float(np.linalg.norm(got[:3] - target[:3]) * 1e3)})
        ov = np.array([r["overhead_ms"] for r in rows])
        out["movel"] = {"n": n_moves, "overhead_ms_mean": float(ov.mean()), "overhead_ms_sd": float(ov.std()),
                        "overhead_ms_max": float(ov.max()),
                        "sim_motion_s_mean": float(np.mean([r["sim_motion_s"] for r in rows])),
                        "direct_compute_ms_mean": float(np.mean([r["direct_compute_s"] for r in rows]) * 1e3),
                        "max_error_mm": float(max(r["error_mm"] for r in rows)), "moves": rows}
        cl.call("c", "stopScript")
    return out


ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _mapcal(*args) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mapcal.cli", *args, "--quiet"], cwd=ROOT, env=ENV,
                          capture_output=True, text=True)
    if proc.returncode:
        sys.exit(f"mapcal {' '.join(args)} failed:\n{proc.stderr}")
    return time.perf_counter() - t0


def _result(run: Path, wall_s: float) -> dict:
    ev = json.loads((run / "evaluation.json").read_text())
    plan = json.loads((run / "plan.json").read_text())
    ml = ev["methods"]["ml"]
    cal = json.loads((run / "calibration.json").read_text())  # the estimate's own SDs, per axis
    return {"wall_s": wall_s, "n_acquisitions": plan["n_acquisitions"],
            "planned_motion_s": plan["duration_optimised_s"],
            "rotation_error_deg": ml["rotation_error_deg"], "translation_error_mm": ml["translation_error_mm"],
            "sd_rotation_deg": float(np.linalg.norm(cal["sd_rotation_deg"])),
            "sd_translation_mm": float(np.linalg.norm(cal["sd_translation_mm"]))}


URSIM_TOTALS = re.compile(r"ursim: stopped after (\d+) motions \((\d+) moveL; ([\d.]+) s of planned profiles, "
                          r"([\d.]+) s of arm settling\), (\d+) DAQ frames \(([\d.]+) s of capture\)")


def _through_ur_rtde(tmp: Path, seed: int, host: str, pipeline: bool, protocol: str) -> dict:
    """`mapcal run --config configs/ur5.toml` (``protocol.pipeline`` as given, plus the ``protocol`` TOML lines)
    against a fresh `mapcal ursim --daq-dir --seed S`; its result, and the ratio of the protocol's wall time to
    the motions it needed."""
    name = "pipeline" if pipeline else "serial"
    cfg = tmp / f"{name}.toml"
    extra = f"pipeline = {str(pipeline).lower()}\n{protocol}"
    text = (ROOT / "configs" / "ur5.toml").read_text()
    for key in re.findall(r"^(\w+) =", extra, flags=re.M):  # the given keys replace the file's
        text = re.sub(rf"^{key} = .*\n", "", text, flags=re.M)
    cfg.write_text(text.replace('npz_dir = "daq-out"', f'npz_dir = "{tmp / (name + "-daq")}"')
                   .replace('host = "127.0.0.1"', f'host = "{host}"').replace("[protocol]\n", "[protocol]\n" + extra))
    server = subprocess.Popen([sys.executable, "-m", "mapcal.cli", "ursim", "--config", str(cfg), "--daq-dir",
                               str(tmp / (name + "-daq")), "--seed", str(seed), "--host", host], cwd=ROOT, env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "virtual UR controller" in server.stdout.readline()
        out = _result(tmp / name, _mapcal("run", "--config", str(cfg), "--out", str(tmp / name)))
    finally:
        server.send_signal(signal.SIGINT)
        log = server.communicate(timeout=30)[0]
    m = URSIM_TOTALS.search(log)
    assert m, log
    motions, linear, profile_s, arm_settle_s, frames, capture_s = (f(v) for f, v in zip((int, int, float, float, int, float), m.groups()))
    settle_s = linear * json.loads((tmp / name / "config.json").read_text())["protocol"]["settle_time_s"]
    timing = json.loads((tmp / name / "timing.json").read_text())
    needed = profile_s + arm_settle_s + settle_s + capture_s
    return {**out, "pipeline": pipeline, "motions": motions, "moveL": linear, "profile_s": profile_s,
            "arm_settle_s": arm_settle_s, "settle_wait_s": settle_s, "daq_frames": frames, "capture_s": capture_s,
            "needed_s": needed, "protocol_wall_s": timing["acquisition"],
            "ratio": timing["acquisition"] / needed, "timing": timing}


def bench_protocol(seed: int, host: str, protocol: str = "") -> dict:
    """The protocol of configs/ur5.toml (with the ``protocol`` TOML lines of its [protocol] section) through
    ur_rtde + ursim, serial and pipelined, and directly on the simulated backend."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        serial = _through_ur_rtde(tmp, seed, host, False, protocol)
        piped = _through_ur_rtde(tmp, seed, host, True, protocol)
        (tmp / "direct.toml").write_text(f"[protocol]\n{protocol}")
        direct = _result(tmp / "direct", _mapcal("rehearse", "--config", str(tmp / "direct.toml"), "--seed", str(seed),
                                                 "--out", str(tmp / "direct")))
    return {"seed": seed, "protocol": protocol, "serial": serial, "ur_rtde": piped, "direct": direct,
            "wall_ratio": piped["wall_s"] / direct["wall_s"],
            "wall_over_planned_motion": piped["wall_s"] / piped["planned_motion_s"]}


def print_protocol(protocol: dict, keys: str, seed: int) -> None:
    """The tables of one :func:`bench_protocol` result (``keys``: its [protocol] lines)."""
    print(f"\nprotocol of configs/ur5.toml ({' '.join(keys.split())}), seed {seed} | acquisitions | wall s | planned motion s | "
          "X error deg (its SD) | X error mm (its SD) |")
    print("|---|---|---|---|---|---|")
    for name in ("serial", "ur_rtde", "direct"):
        r = protocol[name]
        print(f"| {name} | {r['n_acquisitions']} | {r['wall_s']:.1f} | {r['planned_motion_s']:.1f} | "
              f"{r['rotation_error_deg']:.3f} ({r['sd_rotation_deg']:.3f}) | "
              f"{r['translation_error_mm']:.3f} ({r['sd_translation_mm']:.3f}) |")
    print("\nthrough ur_rtde | motions | profiles s | arm settling s | settle waits s | capture s | needed s "
          "| protocol wall s | wall / needed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in ("serial", "ur_rtde"):
        r = protocol[name]
        print(f"| {'pipeline' if r['pipeline'] else 'serial'} | {r['motions']} | {r['profile_s']:.1f} | "
              f"{r['arm_settle_s']:.1f} | {r['settle_wait_s']:.1f} | {r['capture_s']:.1f} | {r['needed_s']:.1f} | "
              f"{r['protocol_wall_s']:.1f} | {r['ratio']:.3f} |")
    print(f"wall time through ur_rtde (pipeline) / direct: {protocol['wall_ratio']:.1f}; "
          f"/ planned robot motion time: {protocol['wall_over_planned_motion']:.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stream-s", type=float, default=3.0)
    ap.add_argument("--moves", type=int, default=6)
    ap.add_argument("--out", default="bench-out/ursim.json")
    ap.add_argument("--host", default="127.0.0.2", help="loopback address for the controller (default 127.0.0.2, "
                    "so that the benchmark does not meet a test suite or a `mapcal ursim` on 127.0.0.1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated rig for the protocol comparison")
    ap.add_argument("--skip-protocol", action="store_true", help="skip the full protocol runs (about 15 min)")
    ap.add_argument("--mode", choices=("adaptive", "grid", "both"), default="adaptive", help="protocol.mode (default: "
                    "adaptive, configs/ur5.toml's; grid: its 125-pose plan of steps = 5; both: grid, then adaptive, "
                    "each serial and pipelined, in one run)")
    ap.add_argument("--steps", type=int, help="a shorter grid: protocol.steps (steps**3 orientations)")
    ap.add_argument("--max-acquisitions", type=int, help="a shorter adaptive protocol: protocol.max_acquisitions")
    args = ap.parse_args(argv)
    results = [bench_version(v, args.stream_s, args.moves, args.host) for v in ("3.15.7", "5.11.8")]
    print(f"{'version':>8} {'target Hz':>9} {'achieved':>9} {'dt sd ms':>9} {'dt p99':>8} {'dt max':>8} "
          f"{'moveL s':>8} {'overhead ms':>12} {'(sd)':>6} {'err mm':>7}")
    for r in results:
        s, m = r["stream"], r["movel"]
        print(f"{r['controller_version']:>8} {s['target_hz']:9.0f} {s['achieved_hz']:9.2f} {s['interval_sd_ms']:9.3f} "
              f"{s['interval_p99_ms']:8.3f} {s['interval_max_ms']:8.3f} {m['sim_motion_s_mean']:8.3f} "
              f"{m['overhead_ms_mean']:12.1f} {m['overhead_ms_sd']:6.1f} {m['max_error_mm']:7.4f}")
    protocols = {}
    modes = () if args.skip_protocol else ("grid", "adaptive") if args.mode == "both" else (args.mode,)
    for mode in modes:
        keys = f'mode = "{mode}"\n' + (f"steps = {args.steps}\n" if args.steps else "") + (
            f"max_acquisitions = {args.max_acquisitions}\n" if args.max_acquisitions else "")
        protocols[mode] = protocol = bench_protocol(args.seed, args.host, keys)
        print_protocol(protocol, keys, args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # "protocol": the one mode's (null with --skip-protocol or --mode both); "protocols": every mode's, by mode
    out.write_text(json.dumps({"results": results, "protocol": protocols.get(args.mode), "protocols": protocols},
                              indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
