"""Benchmark of the acoustic chain: synthesis and segmentation throughput on one core, localisation RMSE
against SNR beside the Cramér-Rao bound, midplane-search error and amplitude-elevation error against SNR.

    python scripts/bench_acoustics.py [--quick] [--out bench-out/acoustics.json]

SNR of an acquisition: the synthesis' definition (strongest linear channel's noise-free peak over the per-sample
noise σ), set per position. Prints a table; writes JSON. Throughput is CPU time of this process (one thread),
best of three repeats, so other load on the machine does not count against it; wall time is reported too.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.acoustics import amplitude_model, synthesize  # noqa: E402
from mapcal.config import config_from_dict  # noqa: E402
from mapcal.fileio import atomic_write_json  # noqa: E402
from mapcal.acoustics.midplane import elevation_from_amplitude, midplane_search  # noqa: E402
from mapcal.acoustics.segmentation import localisation_crlb, segment  # noqa: E402

FACING_PROBE = np.array([0.0, -1.0, 0.0])
FOV = np.array([  # depth 10-60 mm, lateral ±15 mm, elevation 0 to ±3 mm
    [0.0, 30.0, 0.0], [5.0, 20.0, 0.3], [-10.0, 50.0, -0.5], [14.0, 12.0, 0.0], [-15.0, 10.0, 1.0],
    [8.0, 60.0, -2.0], [0.0, 40.0, 3.0], [-5.0, 15.0, -2.0], [15.0, 45.0, 1.5], [-12.0, 35.0, -3.0],
])
BIPLANE = np.array([[0.0, 30.0, 0.0], [0.3, 20.0, -0.4], [-0.4, 45.0, 1.0], [0.2, 15.0, 0.8], [0.0, 55.0, -1.5]])
MIDPLANE = np.array([[0.0, 30.0, 0.7], [5.0, 20.0, -1.2], [-8.0, 45.0, 0.3], [10.0, 25.0, 1.8], [0.0, 55.0, -1.0]])


def config_at(snr_db, point, biplane=False):
    probe = {"biplane": biplane}
    base = config_from_dict({"acquisition": {"snr_db": 0.0}, "probe": probe})
    am = amplitude_model(np.atleast_2d(point), base, FACING_PROBE)
    snr0 = 20 * np.log10(am.linear.max() / am.noise_sigma)
    return config_from_dict({"acquisition": {"snr_db": float(snr_db - snr0)}, "probe": probe})


def best_of(fn, repeats=3):
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return min(cpu), min(wall)


def one_vs_batch(cd, repeats=2):
    """CPU time (s) per acquisition segmenting ChannelData ``cd`` one acquisition at a time and as one batch (best
    of ``repeats``; the numba kernels compiled or loaded from their cache beforehand)."""
    n = cd.n_acq
    singles = [type(cd)(**{**cd.__dict__, "rf": cd.rf[i : i + 1], "rf2": cd.rf2[i : i + 1]}) for i in range(n)]
    segment(singles[0])
    cpu_1, _ = best_of(lambda: [segment(x) for x in singles], repeats)
    cpu_b, _ = best_of(lambda: segment(cd), repeats)
    return cpu_1 / n, cpu_b / n


def throughput(n=256, n_single=64):
    """Synthesis and segmentation throughput (one core); segmentation one acquisition at a time beside a batch of
    ``n_single`` for clean data, configs/sim.toml's [acoustics] and all artefacts (+ image sources, shadowing)."""
    import tomllib  # noqa: PLC0415

    cfg = config_from_dict({"acquisition": {"snr_db": 20.0}})
    rng = np.random.default_rng(0)
    src = np.c_[rng.uniform(-1, 1, n), rng.uniform(10, 60, n), rng.uniform(-1, 1, n)]
    t0 = time.process_time()
    segment(synthesize(src[:1], cfg, rng, source_axis_in_image=FACING_PROBE))  # first call: compile / load kernels
    first_call_s = time.process_time() - t0
    cpu_s, wall_s = best_of(lambda: synthesize(src, cfg, np.random.default_rng(1), source_axis_in_image=FACING_PROBE))
    cd = synthesize(src, cfg, np.random.default_rng(1), source_axis_in_image=FACING_PROBE)
    holder = {}
    cpu_g, wall_g = best_of(lambda: holder.setdefault("r", segment(cd)))
    r = segment(cd)
    art = tomllib.loads(SIM_TOML.read_text())["acoustics"]
    single = {}
    for name, acoustics in (("clean", {}), ("sim_toml", art), ("all", {**art, **ALL_ARTEFACTS})):
        c = config_from_dict({"acquisition": {"snr_db": 20.0}, "acoustics": acoustics})
        d = synthesize(src[:n_single], c, np.random.default_rng(1), source_axis_in_image=FACING_PROBE)
        t1, tb = one_vs_batch(d)
        single[name] = {"one_at_a_time_ms": 1e3 * t1, "one_at_a_time_acq_per_s": 1 / t1, "batch_ms": 1e3 * tb,
                        "batch_acq_per_s": 1 / tb}
    return {
        "n_acquisitions": n, "arrays": "linear 128 + convex 128", "n_samples": int(cd.rf.shape[2]),
        "synthesis_acq_per_s": n / cpu_s, "synthesis_acq_per_s_wall": n / wall_s,
        "segmentation_acq_per_s": n / cpu_g, "segmentation_acq_per_s_wall": n / wall_g,
        "detected": float(r.ok.mean()), "bi_plane_3d": float(r.is3d.mean()),
        "first_call_s": first_call_s, "one_at_a_time": single, "n_single": n_single,
    }


def localisation(snrs, n_draws):
    rows = []
    for snr in snrs:
        e_lat, e_rng, b_lat, b_rng, ok_all, slow = [], [], [], [], [], []
        for i, p in enumerate(FOV):
            cfg = config_at(snr, p)
            src = np.repeat(p[None], n_draws, axis=0)
            cd = synthesize(src, cfg, np.random.default_rng(1000 * i + int(snr)), source_axis_in_image=FACING_PROBE)
            r = segment(cd)
            am = amplitude_model(p[None], cfg, FACING_PROBE)
            b = localisation_crlb(p, cd.elements_mm, am.linear, am.noise_sigma, fs=cd.fs, sos=cd.sos, pulse=cd.pulse)
            ok_all.append(r.ok)
            e_lat.append((r.lateral_mm - p[0])[r.ok])
            e_rng.append((r.range_mm - np.hypot(p[1], p[2]))[r.ok])
            b_lat.append(np.full(r.ok.sum(), b.sd_lateral_mm[0]))
            b_rng.append(np.full(r.ok.sum(), b.sd_range_mm[0]))
            slow.append(np.sqrt(np.mean(((r.lateral_mm - p[0])[r.ok]) ** 2)) / b.sd_lateral_mm[0] if r.ok.any()
                        else np.nan)
        e_lat, e_rng, b_lat, b_rng = (np.concatenate(v) for v in (e_lat, e_rng, b_lat, b_rng))
        rmse_l, rmse_r = np.sqrt(np.mean(e_lat**2)), np.sqrt(np.mean(e_rng**2))
        crlb_l, crlb_r = np.sqrt(np.mean(b_lat**2)), np.sqrt(np.mean(b_rng**2))
        rows.append({
            "snr_db": snr, "detected": float(np.concatenate(ok_all).mean()),
            "lateral_rmse_um": 1e3 * rmse_l, "lateral_crlb_um": 1e3 * crlb_l, "lateral_ratio": rmse_l / crlb_l,
            "range_rmse_um": 1e3 * rmse_r, "range_crlb_um": 1e3 * crlb_r, "range_ratio": rmse_r / crlb_r,
            "lateral_max_um": 1e3 * float(np.max(np.abs(e_lat))), "range_max_um": 1e3 * float(np.max(np.abs(e_rng))),
            "worst_position_lateral_ratio": float(np.nanmax(slow)),
        })
    return rows


def biplane(snrs, n_draws):
    rows = []
    for snr in snrs:
        e, bnd, is3d = [], [], []
        for i, p in enumerate(BIPLANE):
            cfg = config_at(snr, p, biplane=True)
            src = np.repeat(p[None], n_draws, axis=0)
            cd = synthesize(src, cfg, np.random.default_rng(500 + 1000 * i + int(snr)),
                            source_axis_in_image=FACING_PROBE)
            r = segment(cd)
            am = amplitude_model(p[None], cfg, FACING_PROBE)
            b = localisation_crlb(p, cd.elements_mm, am.linear, am.noise_sigma, fs=cd.fs, sos=cd.sos,
                                  pulse=cd.pulse, elements2_mm=cd.elements2_mm, amplitude2=am.convex)
            is3d.append(r.is3d)
            e.append((r.position_mm() - p)[r.is3d])
            bnd.append(np.repeat(b.sd_xyz_mm, r.is3d.sum(), axis=0))
        e, bnd = np.concatenate(e), np.concatenate(bnd)
        rmse = np.sqrt(np.mean(e**2, axis=0))
        crlb = np.sqrt(np.mean(bnd**2, axis=0))
        rows.append({
            "snr_db": snr, "bi_plane_3d": float(np.concatenate(is3d).mean()),
            "rmse_xyz_um": (1e3 * rmse).tolist(), "crlb_xyz_um": (1e3 * crlb).tolist(),
            "ratio_xyz": (rmse / crlb).tolist(), "error_3d_rms_um": 1e3 * float(np.sqrt(np.mean(np.sum(e**2, 1)))),
            "error_3d_max_um": 1e3 * float(np.max(np.linalg.norm(e, axis=1))),
        })
    return rows


def midplane(snrs, seeds):
    rows = []
    for snr in snrs:
        errs, fails, n_acq = [], 0, []
        for i, (x0, y0, z0) in enumerate(MIDPLANE):
            cfg = config_at(snr, [x0, y0, 0.0])
            for s in range(seeds):
                rng = np.random.default_rng(10_000 + 100 * i + s)

                def acquire(off, rng=rng, cfg=cfg, x0=x0, y0=y0, z0=z0):
                    cd = synthesize([[x0, y0, z0 - off]], cfg, rng, source_axis_in_image=FACING_PROBE)
                    return segment(cd).amplitude[0]

                res = midplane_search(acquire, span_mm=4.0, step_mm=0.4)
                n_acq.append(res.n_acquisitions)
                if res.ok:
                    errs.append(res.offset_mm - z0)
                else:
                    fails += 1
        errs = np.array(errs)
        rows.append({
            "snr_db": snr, "found": 1 - fails / (len(MIDPLANE) * seeds),
            "rmse_mm": float(np.sqrt(np.mean(errs**2))) if errs.size else None,
            "max_abs_mm": float(np.max(np.abs(errs))) if errs.size else None,
            "within_0_3_mm": float(np.mean(np.abs(errs) <= 0.3)) if errs.size else 0.0,
            "acquisitions_mean": float(np.mean(n_acq)),
        })
    return rows


def amplitude_elevation(snrs, n):
    """|z| from amplitude: true model, model 10 % too strong/weak, disc tilted 3° (unknown to the model)."""
    rows = []
    rng = np.random.default_rng(7)
    src = np.c_[rng.uniform(-10, 10, n), rng.uniform(20, 45, n), rng.uniform(-0.8, 0.8, n)]
    tilt = np.deg2rad(3.0)
    axis_tilted = np.array([0.0, -np.cos(tilt), np.sin(tilt)])
    for snr in snrs:
        cfg = config_from_dict({"acquisition": {"snr_db": float(snr)}, "probe": {"biplane": False}})

        def model(points, cfg=cfg):
            return np.sqrt(np.mean(amplitude_model(points, cfg, FACING_PROBE).linear ** 2, axis=1))

        row = {"snr_db": snr}
        for name, axis, scale in (("true_model", FACING_PROBE, 1.0), ("scale_10pct", FACING_PROBE, 1.1),
                                  ("disc_tilt_3deg", axis_tilted, 1.0)):
            cd = synthesize(src, cfg, np.random.default_rng(int(snr)), source_axis_in_image=axis)
            r = segment(cd)
            est = elevation_from_amplitude(r.amplitude / scale, r.lateral_mm, r.range_mm, model)
            err = est.abs_elevation_mm - np.abs(src[:, 2])
            good = np.isfinite(err)
            near = good & (np.abs(src[:, 2]) < 0.2)
            row[name] = {
                "rmse_mm": float(np.sqrt(np.mean(err[good] ** 2))) if good.any() else None,
                "rmse_near_midplane_mm": float(np.sqrt(np.mean(err[near] ** 2))) if near.any() else None,
                "p95_abs_mm": float(np.percentile(np.abs(err[good]), 95)) if good.any() else None,
                "estimated": float(good.mean()),
            }
        rows.append(row)
    return rows


SIM_TOML = Path(__file__).resolve().parents[1] / "configs" / "sim.toml"
ALL_ARTEFACTS = {"image_sources": True, "shadow_tilt_deg": 8.0}  # beside sim.toml's: every artefact on


def artefacts_bench(n_single: int, n_draws: int):
    """Issue 16: one acquisition at a time beside batches, clean and with configs/sim.toml's [acoustics]; RMSE
    against the bound at 20 dB with and without the artefacts (the bound of this probe's channel gains)."""
    import tomllib  # noqa: PLC0415

    from envs.artefacts import channel_properties  # noqa: PLC0415

    art = tomllib.loads(SIM_TOML.read_text())["acoustics"]
    rows = []
    for name, acoustics in (("clean", {}), ("artefacts", art)):
        cfg = config_from_dict({"acquisition": {"snr_db": 20.0}, "acoustics": acoustics})
        rng = np.random.default_rng(0)
        src = np.c_[rng.uniform(-1, 1, n_single), rng.uniform(10, 60, n_single), rng.uniform(-1, 1, n_single)]
        cd = synthesize(src, cfg, np.random.default_rng(1), source_axis_in_image=FACING_PROBE)
        cpu_1, cpu_b = (t * n_single for t in one_vs_batch(cd))
        p = np.array([3.0, 35.0, 0.4])
        base = config_from_dict({"acquisition": {"snr_db": 0.0}, "probe": {"biplane": False}})
        am0 = amplitude_model(p[None], base, FACING_PROBE)
        snr0 = 20 * np.log10(am0.linear.max() / am0.noise_sigma)
        cfg2 = config_from_dict({"acquisition": {"snr_db": float(20.0 - snr0)}, "probe": {"biplane": False},
                                 "acoustics": acoustics})
        cd2 = synthesize(np.repeat(p[None], n_draws, 0), cfg2, np.random.default_rng(7), source_axis_in_image=FACING_PROBE)
        r = segment(cd2)
        am = amplitude_model(p[None], cfg2, FACING_PROBE)
        gains = channel_properties(128, cfg2.acoustics, 0).gain if acoustics else 1.0
        b = localisation_crlb(p, cd2.elements_mm, am.linear * gains, am.noise_sigma, fs=cd2.fs, sos=cd2.sos,
                              pulse=cd2.pulse)
        lat = np.sqrt(np.mean((r.lateral_mm[r.ok] - p[0]) ** 2))
        rng_ = np.sqrt(np.mean((r.range_mm[r.ok] - np.hypot(p[1], p[2])) ** 2))
        rows.append({"data": name, "one_at_a_time_acq_per_s": n_single / cpu_1, "batch_acq_per_s": n_single / cpu_b,
                     "one_at_a_time_ms": 1e3 * cpu_1 / n_single, "detected_20db": float(r.ok.mean()),
                     "lateral_rmse_um": 1e3 * lat, "lateral_crlb_um": 1e3 * b.sd_lateral_mm[0],
                     "range_rmse_um": 1e3 * rng_, "range_crlb_um": 1e3 * b.sd_range_mm[0]})
    return rows


def fmt(v, nd=1):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer draws (a smoke run)")
    ap.add_argument("--out", default="bench-out/acoustics.json")
    ap.add_argument("--timing", nargs="*", default=[], metavar="LABEL=RUN/timing.json",
                    help="rehearsals' time splits to print side by side (e.g. before=/tmp/r-before/timing.json)")
    ap.add_argument("--only-artefacts", action="store_true", help="only the issue-16 section (artefacts, speed)")
    args = ap.parse_args(argv)
    q = args.quick
    snrs = [10.0, 15.0, 20.0, 25.0, 30.0, 40.0]
    t_start = time.perf_counter()
    art = artefacts_bench(16 if q else 64, 40 if q else 120)
    print("one acquisition at a time beside a batch (both arrays, 2048 samples, one core CPU time; goal >= 500/s):")
    print("  data      | one at a time acq/s (ms) | batch acq/s | 20 dB at (3, 35, 0.4): lateral RMSE / CRLB µm |"
          " range RMSE / CRLB µm")
    for r in art:
        print(f"  {r['data']:9s} | {r['one_at_a_time_acq_per_s']:8.0f} ({r['one_at_a_time_ms']:5.1f})        |"
              f" {r['batch_acq_per_s']:11.0f} | {r['lateral_rmse_um']:6.2f} / {r['lateral_crlb_um']:5.2f} "
              f"({r['lateral_rmse_um'] / r['lateral_crlb_um']:.2f})                 | {r['range_rmse_um']:5.2f} / "
              f"{r['range_crlb_um']:5.2f} ({r['range_rmse_um'] / r['range_crlb_um']:.2f})")
    timings = {}
    for item in args.timing:
        label, _, path = item.partition("=")
        import json  # noqa: PLC0415

        timings[label] = json.loads(Path(path).read_text())
    if timings:
        keys = sorted({k for t in timings.values() for k in t}, key=lambda k: (k == "total", k))
        print("\nrehearsal time split (s): " + " | ".join(timings))
        for k in keys:
            print(f"  {k:26s} " + " | ".join(f"{t.get(k, float('nan')):7.1f}" for t in timings.values()))
    if args.only_artefacts:
        atomic_write_json(args.out, {"artefacts": art, "rehearsal_timing": timings})
        print(f"\nwrote {args.out}")
        return 0
    out = {"artefacts": art, "rehearsal_timing": timings, "machine": {"python": platform.python_version(), "numpy": np.__version__, "cpu": platform.processor(),
                       "threads": 1},
           "throughput": throughput(64 if q else 256)}
    tp = out["throughput"]
    print(f"throughput (one core, {tp['n_acquisitions']} acquisitions, linear + convex, {tp['n_samples']} samples):")
    print(f"  synthesis    {tp['synthesis_acq_per_s']:7.0f} acq/s   (wall {tp['synthesis_acq_per_s_wall']:.0f})")
    print(f"  segmentation {tp['segmentation_acq_per_s']:7.0f} acq/s   (wall {tp['segmentation_acq_per_s_wall']:.0f})"
          f"   goal >= 500")
    print(f"  first segment() call (numba kernels compiled or loaded from the cache): {tp['first_call_s']:.1f} s CPU")
    for name, v in tp["one_at_a_time"].items():
        print(f"  {name:9s} one at a time {v['one_at_a_time_acq_per_s']:5.0f} acq/s ({v['one_at_a_time_ms']:.2f} ms), "
              f"batch of {tp['n_single']} {v['batch_acq_per_s']:5.0f} acq/s ({v['batch_ms']:.2f} ms)   goal >= 500 one at a time")
    out["localisation_linear"] = localisation(snrs, 6 if q else 24)
    print("\nlinear-array localisation over the field of view (RMSE over 10 positions × draws, detected only):")
    print("  SNR dB | detected | lateral RMSE / CRLB µm (ratio) | range RMSE / CRLB µm (ratio) | max lat / range µm")
    for r in out["localisation_linear"]:
        print(f"  {r['snr_db']:6.0f} | {r['detected']:8.2f} | {r['lateral_rmse_um']:7.1f} / {r['lateral_crlb_um']:5.1f}"
              f" ({r['lateral_ratio']:4.2f})      | {r['range_rmse_um']:6.2f} / {r['range_crlb_um']:5.2f} "
              f"({r['range_ratio']:4.2f})      | {r['lateral_max_um']:6.0f} / {r['range_max_um']:5.1f}")
    out["localisation_biplane"] = biplane(snrs, 4 if q else 12)
    print("\nbi-plane 3-D localisation (5 positions near the convex array's plane):")
    print("  SNR dB | 3-D found | RMSE x, y, z µm        | CRLB x, y, z µm        | 3-D RMS / max µm")
    for r in out["localisation_biplane"]:
        e, b = r["rmse_xyz_um"], r["crlb_xyz_um"]
        print(f"  {r['snr_db']:6.0f} | {r['bi_plane_3d']:9.2f} | {e[0]:6.1f} {e[1]:6.2f} {e[2]:6.1f} | "
              f"{b[0]:6.1f} {b[1]:6.2f} {b[2]:6.1f} | {r['error_3d_rms_um']:6.1f} / {r['error_3d_max_um']:6.1f}")
    out["midplane"] = midplane([10.0, 15.0, 20.0, 30.0, 40.0], 2 if q else 6)
    print("\nmidplane search (span 4 mm, step 0.4 mm, refinement; 5 positions × seeds):")
    print("  SNR dB | found | RMSE mm | max |err| mm | within 0.3 mm | acquisitions")
    for r in out["midplane"]:
        print(f"  {r['snr_db']:6.0f} | {r['found']:5.2f} | {fmt(r['rmse_mm'], 3):>7} | {fmt(r['max_abs_mm'], 3):>12} |"
              f" {r['within_0_3_mm']:13.2f} | {r['acquisitions_mean']:5.1f}")
    out["amplitude_elevation"] = amplitude_elevation([10.0, 20.0, 30.0, 40.0], 60 if q else 200)
    print("\n|elevation| from amplitude (|z| < 0.8 mm, depth 20-45 mm): RMSE mm (near midplane |z|<0.2) [share]")
    print("  SNR dB | true model           | model 10 % off       | disc tilted 3°")
    for r in out["amplitude_elevation"]:
        cells = [f"{fmt(r[k]['rmse_mm'], 3)} ({fmt(r[k]['rmse_near_midplane_mm'], 3)}) [{r[k]['estimated']:.2f}]"
                 for k in ("true_model", "scale_10pct", "disc_tilt_3deg")]
        print(f"  {r['snr_db']:6.0f} | " + " | ".join(f"{c:20s}" for c in cells))
    out["elapsed_s"] = time.perf_counter() - t_start
    atomic_write_json(args.out, out)
    print(f"\nwrote {args.out} ({out['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
