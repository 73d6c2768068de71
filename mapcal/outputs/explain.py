"""``mapcal segment F.npz --explain ACQ``: one acquisition's channel data with every candidate arrival, the chosen
one and why (PNG). The picture to look at when a real recording misbehaves (docs/segmentation.md)."""

from __future__ import annotations

import numpy as np

from mapcal.acoustics import arrivals
from mapcal.acoustics.segmentation import SegmentationConfig, segment
from mapcal.errors import InputError


def _curve(elements_x, lateral, rng):
    return np.sqrt((elements_x - lateral) ** 2 + rng**2)


def _waveforms(ax, one, res, settings, x, n_show: int = 6) -> None:
    """The ``n_show`` strongest linear-array elements' samples around the fitted arrival (each scaled to its peak,
    stacked), with the matched-filter template placed at the fitted arrival time over each: the picture behind
    the pulse check (a ringing pulse, a wrong centre frequency or an overlapping echo shows as a misfit)."""
    from mapcal.acoustics.segmentation.template import _template  # noqa: PLC0415

    cfg = settings or SegmentationConfig()
    f0 = cfg.f0_hz if cfg.f0_hz is not None else one.f0
    pulse = None if one.pulse is None else np.asarray(one.pulse, float)
    tmpl = _template(None if pulse is None else pulse.tobytes(), None if f0 is None else float(f0), one.fs,
                     cfg.fractional_bandwidth)
    c, fs, t0 = one.sos * 1e3, one.fs, float(one.t0[0])
    d = _curve(x, res.lateral_mm[0], res.range_mm[0])  # fitted one-way path per element, mm
    amp = np.nan_to_num(np.asarray(res.linear.element_amplitude[0], float), nan=0.0)
    order = [int(k) for k in np.argsort(amp)[::-1][:n_show] if amp[k] > 0]
    rf = one.rf[0].astype(float)
    pre, post = 20, tmpl.length + 20
    for row, k in enumerate(order):
        arrival = (d[k] / c - t0) * fs  # samples from the first
        start = int(np.floor(arrival - tmpl.ref)) - pre
        idx = np.arange(start, start + pre + post)
        ok = (idx >= 0) & (idx < rf.shape[1])
        seg = np.where(ok, rf[k, np.clip(idx, 0, rf.shape[1] - 1)], np.nan)
        seg = seg - np.nanmedian(rf[k])
        scale = max(np.nanmax(np.abs(seg)), 1e-9)
        t_us = (idx - arrival) / fs * 1e6
        ax.plot(t_us, seg / scale - 2.2 * row, color="0.2", lw=1.0, label="channel data" if row == 0 else None)
        t_h = (np.arange(tmpl.length) - tmpl.ref) / fs * 1e6
        hs = tmpl.h * (amp[k] / scale)  # the template at the element's fitted amplitude
        ax.plot(t_h, hs - 2.2 * row, color="tab:green", lw=1.0, alpha=0.8,
                label="template at the fitted arrival" if row == 0 else None)
        ax.text(t_us[0], -2.2 * row + 0.6, f"element {k}", fontsize=7)
    ax.axvline(0.0, color="lime", lw=0.8)
    ax.set_yticks([])
    ax.set_xlabel("time from the fitted arrival (µs)")
    ax.set_title("strongest elements: samples and template", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)


def explain(data, index: int, settings, path) -> str:
    """Segment acquisition ``index`` of ``data`` (ChannelData), draw it to ``path`` (PNG); returns the reason text."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from scipy.signal import hilbert  # noqa: PLC0415

    if not 0 <= index < data.n_acq:
        raise InputError(f"--explain {index}: the file has acquisitions 0..{data.n_acq - 1}")
    one = type(data)(**{**data.__dict__, "rf": data.rf[index : index + 1],
                        "rf2": None if data.rf2 is None else data.rf2[index : index + 1],
                        "t0": data.t0_per_acq()[index : index + 1]})
    arrivals.RECORDER = []
    try:
        res = segment(one, settings)
        records = list(arrivals.RECORDER)
    finally:
        arrivals.RECORDER = None
    lin = [r for r in records if r["coarse_idx"].size and r["d_earliest"].shape[1] == r["coarse_idx"].size]
    x = np.asarray(data.elements_mm)[:, 0]
    c = data.sos * 1e3
    t0 = float(one.t0[0])
    rf = one.rf[0].astype(float)
    env = np.abs(hilbert(rf - rf.mean(axis=1, keepdims=True), axis=1))
    db = 20 * np.log10(np.maximum(env, 1e-3) / max(env.max(), 1e-3))
    d_axis = c * (t0 + np.arange(rf.shape[1]) / data.fs)
    fig, (ax, wave_ax) = plt.subplots(1, 2, figsize=(13, 7), gridspec_kw={"width_ratios": [2.2, 1]})
    ax.imshow(db.T, aspect="auto", origin="upper", cmap="gray", vmin=-50, vmax=0,
              extent=[-0.5, rf.shape[0] - 0.5, d_axis[-1], d_axis[0]])
    el = np.arange(rf.shape[0])
    lines = []
    for rec in lin[-1:]:
        ci = rec["coarse_idx"]
        pe, ps = rec["pool_earliest"][0], rec["pool_strongest"][0]
        ax.plot(ci[ps], rec["d_strongest"][0][ps], "x", color="tab:red", ms=7, label="strongest peak per channel")
        ax.plot(ci[pe], rec["d_earliest"][0][pe], "o", mfc="none", color="tab:cyan", ms=7,
                label="earliest peak per channel")
        for th, style, name in ((rec["theta_other"][0], "--", "competing arrival"),):
            if rec["competing"][0] and np.all(np.isfinite(th)):
                lat = th[0]
                ax.plot(el, _curve(x, x.mean() + lat, np.sqrt(max(th[1], 0))), style, color="tab:orange", lw=1.5,
                        label=name)
                lines.append(f"competing: lateral {x.mean() + lat:.2f} mm, range {np.sqrt(max(th[1], 0)):.2f} mm")
        why = ("the earliest arrival with a point source's moveout" if rec["earliest_taken"][0]
               else "the strongest-peak fit (the earliest-peak fit was the same arrival or lacked support)")
        if rec["looked_back"][0]:
            why = "a weaker earlier arrival found by the look-back (delay-and-sum) before the detected one"
        lines.insert(0, f"chosen: {why}; support {rec['support'][0]} of {ci.size} coarse elements")
        if rec["no_moveout"][0]:
            lines.append("a no-moveout arrival (feed-through) was removed")
        if len(lin) > 1:
            lines.append(f"re-decided with the coarse search on every element (the {lin[0]['coarse_idx'].size}-element "
                         "subset found no arrival, too little support, or an earlier detection it did not explain)")
        elif lin and lin[0]["unconfirmed"][0]:
            lines.append("one earlier detection inside the aperture, not seen on the elements beside it: taken as "
                         "noise (not re-decided on every element)")
    if res.ok[0]:
        ax.plot(el, _curve(x, res.lateral_mm[0], res.range_mm[0]), "-", color="lime", lw=1.2, label="fitted arrival")
        lines.insert(0, f"arrival: lateral {res.lateral_mm[0]:.3f} mm, range {res.range_mm[0]:.3f} mm, "
                        f"SNR {res.snr_db[0]:.1f} dB, {int(res.n_elements[0])} elements, "
                        f"flags: {arrivals.flag_text(res.quality[0]) or 'none'}")
    else:
        lines.insert(0, "no arrival (no hypothesis passed the fine stages and the acceptance rules)")
    if res.pulse_check is not None:
        lines += res.pulse_check.lines(0)
    if res.ok[0]:
        _waveforms(wave_ax, one, res, settings, x)
    else:
        wave_ax.set_axis_off()
    ax.set_xlabel("linear-array element")
    ax.set_ylabel("one-way path c·t (mm)")
    ax.set_title(f"acquisition {index}: envelope (dB)", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    fig.text(0.01, 0.005, "\n".join(lines), fontsize=8, va="bottom")
    fig.subplots_adjust(bottom=max(0.17, 0.09 + 0.02 * len(lines)))
    from mapcal.fileio import atomic_write_bytes  # noqa: PLC0415
    import io  # noqa: PLC0415

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return "\n".join(lines)
