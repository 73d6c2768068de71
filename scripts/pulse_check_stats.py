"""The pulse check's statistics on matched and mismatched data across the field of view, and its cost.

    PYTHONPATH=. python3 scripts/pulse_check_stats.py            # distributions (docs/segmentation.md, "Pulse check")
    PYTHONPATH=. python3 scripts/pulse_check_stats.py --cost     # CPU per acquisition, one at a time and in a batch
    PYTHONPATH=. python3 scripts/pulse_check_stats.py --false-alarms   # matched data, 400 acquisitions per row

Run with one BLAS thread (OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1) for the cost figures.
"""

from __future__ import annotations

import argparse
import time
import tomllib
from pathlib import Path

import numpy as np

from envs.acoustics import amplitude_model, received_pulse, synthesize
from mapcal.acoustics.segmentation import SegmentationConfig, pulse_check, segment
from mapcal.acoustics.segmentation.template import _template
from mapcal.config import config_from_dict

ROOT = Path(__file__).resolve().parents[1]
SIM = tomllib.loads((ROOT / "configs" / "sim.toml").read_text())
HEADROOM = SIM["acquisition"]["full_scale_headroom_db"]
FACING = np.array([0.0, -1.0, 0.0])
CLEAN = {"impulse": "gaussian", "reverberation": False, "feedthrough_counts": 0.0, "gain_spread_db": 0.0,
         "delay_spread_s": 0.0, "dead_elements": 0, "weak_elements": 0, "dc_offset_counts": 0.0}
REALISTIC = {**SIM["acoustics"], "image_sources": True, "shadow_tilt_deg": 8.0}
FOV = np.array([[0.0, 30.0, 0.0], [5.0, 20.0, 0.3], [-10.0, 50.0, -0.5], [14.0, 12.0, 0.0], [-15.0, 10.0, 1.0],
                [8.0, 60.0, -2.0], [0.0, 40.0, 2.0], [-5.0, 15.0, -2.0], [15.0, 45.0, 1.5], [-12.0, 35.0, -1.0]])
OTHER_PULSE = received_pulse(config_from_dict({"acoustics": {"impulse": "pzt", "ring_time_s": 2e-7}}))


def data(snr_db, p, acoustics, n, seed, pulse="matched"):
    acq = {"full_scale_headroom_db": HEADROOM}
    am = amplitude_model(p[None], config_from_dict({"acquisition": {"snr_db": 0.0, **acq}}), FACING)
    cfg = config_from_dict({"acquisition": {"snr_db": snr_db - 20 * np.log10(am.linear.max() / am.noise_sigma), **acq},
                            "acoustics": acoustics})
    cd = synthesize(np.repeat(p[None], n, 0), cfg, np.random.default_rng(seed), source_axis_in_image=FACING)
    if not (isinstance(pulse, str) and pulse == "matched"):
        cd.pulse = pulse
    return cd


CASES = {  # name: (acoustics, pulse in the file, segmentation settings)
    "matched, no artefacts": (CLEAN, "matched", None),
    "matched, configs/sim.toml artefacts": (SIM["acoustics"], "matched", None),
    "matched, + image sources and shadowing": (REALISTIC, "matched", None),
    "MISMATCH: PZT data, Gaussian template (no pulse)": (SIM["acoustics"], None, None),
    "MISMATCH: f0_hz 30 % low (no pulse)": (CLEAN, None, SegmentationConfig(f0_hz=7e6)),
    "MISMATCH: f0_hz 20 % high (no pulse)": (CLEAN, None, SegmentationConfig(f0_hz=12e6)),
    "MISMATCH: another element's pulse": (CLEAN, OTHER_PULSE, None),
}


def stats(n: int) -> None:
    pct = (0, 1, 50, 99, 100)
    for snr in (20.0, 30.0):
        for name, (ac, pulse, seg) in CASES.items():
            rows = []
            for i, p in enumerate(FOV):
                r = segment(data(snr, p, ac, n, i, pulse), seg)
                pc = r.pulse_check
                rows.append(np.stack([pc.rho, pc.rho_min, pc.f_ratio, pc.lag_s * 1e9,
                                      (r.range_mm - np.hypot(p[1], p[2])) * 1e3, pc.mismatch, pc.checked, r.ok], 1))
            o = np.concatenate(rows)
            ok = o[:, 7] > 0

            def q(v):
                return " ".join(f"{x:7.3f}" for x in np.nanpercentile(v[ok], pct))

            print(f"{snr:.0f} dB  {name}: flagged {int(o[:, 5].sum())}/{int(ok.sum())} (judged {int(o[:, 6].sum())})")
            print(f"   rho       {q(o[:, 0])}   (min, 1 %, median, 99 %, max)")
            print(f"   rho limit {q(o[:, 1])}")
            print(f"   f ratio   {q(o[:, 2])}")
            print(f"   lag ns    {q(o[:, 3])}")
            print(f"   range err {q(o[:, 4])} um")


def false_alarms() -> None:
    for snr in (20.0, 30.0, 12.0):
        for name, ac in (("no artefacts", CLEAN), ("configs/sim.toml artefacts", SIM["acoustics"])):
            flagged = judged = found = 0
            worst = 0.0
            for i, p in enumerate(FOV):
                r = segment(data(snr, p, ac, 40, 100 + i))
                pc = r.pulse_check
                flagged += int(pc.mismatch.sum())
                judged += int(pc.checked.sum())
                found += int(r.ok.sum())
                worst = max(worst, float(np.nanmax((1 - pc.rho) / (1 - pc.rho_min))),
                            float(np.nanmax(np.abs(pc.f_ratio - 1) / pc.f_tol)))
            print(f"{snr:.0f} dB, matched, {name}: flagged {flagged}/{judged} judged ({found} with an arrival); "
                  f"largest share of a limit used: {worst:.2f} (1 = at the limit)", flush=True)


def cost() -> None:
    p = np.array([3.0, 30.0, 0.5])
    cd = data(20.0, p, SIM["acoustics"], 64, 0)
    r = segment(cd)
    tm = _template(np.asarray(cd.pulse, float).tobytes(), float(cd.f0), cd.fs, 0.6)
    t0 = np.broadcast_to(np.asarray(cd.t0, float), (64,)).astype(float)
    lin = r.linear
    args = (cd.fs, cd.sos * 1e3, tm)

    def one(i):
        s = slice(i, i + 1)
        return pulse_check.check(cd.rf[s], t0[s], *args, lin.distance_mm[s], lin.element_amplitude[s],
                                 np.asarray(lin.noise_sd)[s], r.ok[s])

    for i in range(64):
        one(i)  # compiled on first use
    best = np.inf
    for _ in range(5):
        c0 = time.process_time()
        for _ in range(20):
            for i in range(64):
                one(i)
        best = min(best, (time.process_time() - c0) / 1280)
    c0 = time.process_time()
    for _ in range(50):
        pulse_check.check(cd.rf, t0, *args, lin.distance_mm, lin.element_amplitude, np.asarray(lin.noise_sd), r.ok)
    batch = (time.process_time() - c0) / (50 * 64)
    # what segment() pays: apply() on one-acquisition results (check + flags + the template's description)
    singles = [(type(cd)(**{**cd.__dict__, "rf": cd.rf[i : i + 1], "rf2": None, "elements2_mm": None}), i) for i in range(16)]
    res = [(segment(x), x, i) for x, i in singles]
    cfg = SegmentationConfig()
    c0 = time.process_time()
    for _ in range(80):
        for rr, x, i in res:
            rr.quality = rr.quality & ~pulse_check.arrivals.PULSE_MISMATCH
            pulse_check.apply(rr, x.rf, t0[i : i + 1], cd.fs, cd.sos * 1e3, tm, True, cd.f0, cfg)
    full = (time.process_time() - c0) / (80 * 16)
    print(f"rf {cd.rf.shape} {cd.rf.dtype}, template {tm.length} samples, {pulse_check.N_ELEMENTS} elements checked")
    print(f"pulse check, one acquisition at a time: {best * 1e6:.1f} us CPU per acquisition (best of 5 x 1280)")
    print(f"pulse check, batch of 64: {batch * 1e6:.1f} us CPU per acquisition")
    print(f"pulse_check.apply (what segment() adds), one acquisition at a time: {full * 1e6:.1f} us CPU")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cost", action="store_true", help="time the check instead")
    ap.add_argument("--false-alarms", action="store_true", help="matched data only, 400 acquisitions per row")
    ap.add_argument("-n", type=int, default=8, help="acquisitions per field-of-view position (default 8)")
    a = ap.parse_args()
    cost() if a.cost else false_alarms() if a.false_alarms else stats(a.n)
