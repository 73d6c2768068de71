"""The study's outputs from trials.csv: PNGs in the style of the paper's Figs 7-8, fig8.md/.csv, table1.md/.csv,
acoustic.md and summary.md, which says claim by claim whether the paper's statements reproduce with eq. 14 as
printed (``paper``), with the authors' all-pairs fit (``paper-code``), with neither, and under which
segmentation-error distribution. Every number and verdict is computed from trials.csv here."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from mapcal.fileio import atomic_write_bytes, atomic_write_text

LABELS = {
    "bxp": "BXp (paper)",
    "paper": "paper: eq. 14 as printed + Tsai",
    "paper-code": "paper-code: the authors' all-pairs fit",
    "paper-code-truth": "paper-code started at the true rolls",
    "tsai": "AX=XB Tsai, star invariants",
    "base-aligned": "mapcal base-aligned",
    "ml": "mapcal joint ML",
    "ml-misspecified": "mapcal joint ML, U[0, s) mean not modelled",
    "bound": "Cramér–Rao bound",
}
COLOURS = {"bxp": "tab:grey", "paper": "tab:red", "paper-code": "tab:purple", "paper-code-truth": "tab:pink",
           "tsai": "tab:orange", "base-aligned": "tab:green", "ml": "tab:blue", "ml-misspecified": "tab:cyan",
           "bound": "black"}
DIST = {"normal": "N(0, s)", "uniform": "U[0, s)"}
#: the paper's Table 1 (experiment), internal / external precision (mm)
PAPER_TABLE1 = {("biplane", "bxp[0]"): (0.77, 2.55), ("biplane", "bxp[1]"): (0.68, 1.56),
                ("biplane", "bxp[2]"): (0.79, 3.59), ("biplane", "bxp[3]"): (0.66, 2.60),
                ("biplane", "paper"): (0.60, 0.67), ("linear", "paper"): (0.93, 0.98),
                ("biplane", "paper-code"): (0.60, 0.67), ("linear", "paper-code"): (0.93, 0.98)}


# --------------------------------------------------------------------------------------------- aggregation
def _num(text: str) -> float:
    return float(text) if text not in ("", None) else np.nan


def _dist(row: dict) -> str:
    return row.get("distribution") or "normal"  # trials.csv written before the column existed: N(0, s)


class Table:
    """trials.csv rows (strings) with mean / SD over repeats of a metric for a method and cell filter.

    ``distribution`` selects the segmentation-error distribution; cells without segmentation error (run once,
    the distribution does not matter there) match every distribution."""

    def __init__(self, rows: list[dict]):
        self.rows = rows
        self._by: dict[tuple[str, str], list[dict]] = {}
        for r in rows:
            self._by.setdefault((r["study"], r["method"]), []).append(r)

    def values(self, study: str, method: str, metric: str, array: str | None = None, distribution: str | None = None,
               **cell) -> np.ndarray:
        out = []
        for r in self._by.get((study, method), ()):
            if array is not None and r["array"] != array:
                continue
            if distribution is not None and _dist(r) != distribution and _num(r["seg_mm"]) > 0:
                continue
            if all(abs(_num(r[k]) - v) < 1e-9 for k, v in cell.items()):
                out.append(_num(r[metric]) if r["ok"] == "1" else np.nan)
        return np.asarray(out, float)

    def stat(self, *args, **kw) -> tuple[float, float, int, int]:
        """(mean, SD, successful repeats, failed repeats)."""
        v = self.values(*args, **kw)
        ok = np.isfinite(v)
        if not ok.any():
            return np.nan, np.nan, 0, int(v.size)
        return float(v[ok].mean()), float(v[ok].std()), int(ok.sum()), int((~ok).sum())

    def mean(self, *args, **kw) -> float:
        return self.stat(*args, **kw)[0]

    def levels(self, study: str, column: str) -> list[float]:
        return sorted({_num(r[column]) for r in self.rows if r["study"] == study})

    def distributions(self, study: str | None = None) -> list[str]:
        """The distributions with segmentation-error rows, N(0, s) first."""
        found = {_dist(r) for r in self.rows if (study is None or r["study"] == study) and r["study"] in ("fig7", "fig8")
                 and _num(r["seg_mm"]) > 0}
        return [d for d in ("normal", "uniform") if d in found]

    def methods(self, study: str) -> set[str]:
        return {m for s, m in self._by if s == study}

    def errors(self, study: str, method: str) -> list[str]:
        return sorted({r["error"] for r in self.rows if r["study"] == study and r["method"] == method and r["ok"] != "1"})


def _fmt(x: float, nd: int = 3) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{nd}f}"


# ------------------------------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _plt().close(fig)
    atomic_write_bytes(path, buf.getvalue())


def figure7(t: Table, path: Path, dist: str = "normal") -> None:
    """Fig. 7 style: (a) accuracy, (b) precision against segmentation error, one colour per out-of-plane error;
    solid: BXp (paper, mean ± SD); dashed: mapcal joint ML; dotted: the bound."""
    plt = _plt()
    seg, oop = t.levels("fig7", "seg_mm"), t.levels("fig7", "oop_mm")
    shown = [o for o in oop if o in (0.0, 1.0, 2.0, 3.0, 4.0)] or oop
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    for ax, metric, title in zip(axes, ("accuracy_mm", "precision_mm"), ("(a) accuracy (eq. 16)", "(b) precision (eq. 17)")):
        for i, o in enumerate(shown):
            colour = cmap(i / max(len(shown) - 1, 1))
            for method, style in (("bxp", "-"), ("ml", "--"), ("bound", ":")):
                stats = [t.stat("fig7", method, metric, distribution=dist, seg_mm=s, oop_mm=o) for s in seg]
                m, sd = np.array([x[0] for x in stats]), np.array([x[1] for x in stats])
                label = f"{LABELS[method]}, out-of-plane {o:g} mm" if method == "bxp" else None
                if method == "bxp":
                    ax.errorbar(seg, m, sd, color=colour, ls=style, marker="o", ms=3, capsize=2, label=label)
                else:
                    ax.plot(seg, m, color=colour, ls=style, lw=1.2)
        ax.plot([], [], "k--", label=LABELS["ml"])
        ax.plot([], [], "k:", label=LABELS["bound"])
        ax.set(title=title, xlabel="segmentation error SD (mm)", ylabel="mm")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left")
    fig.suptitle(f"BXp calibration against segmentation and out-of-plane error (paper Fig. 7), segmentation error {DIST[dist]}, "
                 "same data for every method")
    _save(fig, path)


def figure7_maps(t: Table, path: Path, dist: str = "normal") -> None:
    """Heat-maps of Fig. 7's cell means: accuracy and precision of BXp, mapcal joint ML and the bound."""
    plt = _plt()
    seg, oop = t.levels("fig7", "seg_mm"), t.levels("fig7", "oop_mm")
    methods = ("bxp", "ml", "bound")
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5), constrained_layout=True)
    for row, metric in enumerate(("accuracy_mm", "precision_mm")):
        grids = [np.array([[t.mean("fig7", m, metric, distribution=dist, seg_mm=s, oop_mm=o) for s in seg] for o in oop])
                 for m in methods]
        vmax = np.nanmax(grids[0]) if np.isfinite(grids[0]).any() else 1.0
        for col, (m, g) in enumerate(zip(methods, grids)):
            ax = axes[row, col]
            im = ax.imshow(g, origin="lower", cmap="magma_r", vmin=0, vmax=vmax, aspect="auto",
                           extent=(-0.5, len(seg) - 0.5, -0.5, len(oop) - 0.5))
            for i in range(len(oop)):
                for j in range(len(seg)):
                    ax.text(j, i, _fmt(g[i, j], 2), ha="center", va="center", fontsize=6,
                            color="white" if g[i, j] > 0.6 * vmax else "black")
            ax.set_xticks(range(len(seg)), [f"{s:g}" for s in seg], fontsize=7)
            ax.set_yticks(range(len(oop)), [f"{o:g}" for o in oop], fontsize=7)
            ax.set(title=f"{LABELS[m]}: {metric[:-3]} (mm)", xlabel="segmentation error (mm)", ylabel="out-of-plane error (mm)")
        fig.colorbar(im, ax=axes[row], shrink=0.8)
    _save(fig, path)


def _mm(t: Table, scale: float) -> float:
    """The phantom size (mm) of a Fig. 8 scale."""
    sizes = [_num(r["phantom_mm"]) for r in t.rows if r["study"] == "fig8" and abs(_num(r["scale"]) - scale) < 1e-9]
    return sizes[0] if sizes else np.nan


def _phantoms(t: Table):
    return [(int(n), s) for n in t.levels("fig8", "n_points") for s in t.levels("fig8", "scale")]


def figure8(t: Table, path: Path, dist: str = "normal") -> None:
    """Fig. 8 style: (a, b) accuracy and precision with segmentation error, (c, d) with out-of-plane error, for
    every phantom (points x scale); colour = method, solid o = the smaller error, dashed s = the larger; grey:
    BXp at the same error (Fig. 7's cell); dotted: 1 mm. ``dist``: the segmentation errors' distribution."""
    plt = _plt()
    phantoms = _phantoms(t)
    mags = sorted({max(_num(r["seg_mm"]), _num(r["oop_mm"])) for r in t.rows if r["study"] == "fig8"})
    x = np.arange(len(phantoms))
    fig, axes = plt.subplots(2, 2, figsize=(14, 9), constrained_layout=True, sharex=True)
    panels = [("seg", "accuracy_mm", "(a) accuracy, segmentation error"), ("seg", "precision_mm", "(b) precision, segmentation error"),
              ("oop", "accuracy_mm", "(c) accuracy, out-of-plane error"), ("oop", "precision_mm", "(d) precision, out-of-plane error")]
    for ax, (kind, metric, title) in zip(axes.ravel(), panels):
        for k, e in enumerate(mags):
            err = {"seg_mm": e, "oop_mm": 0.0} if kind == "seg" else {"seg_mm": 0.0, "oop_mm": e}
            style, marker = ("-", "o") if k == 0 else ("--", "s")
            for method in ("paper", "paper-code", "tsai", "ml", "bound"):
                stats = [t.stat("fig8", method, metric, distribution=dist, n_points=n, scale=s, **err) for n, s in phantoms]
                m, sd = np.array([v[0] for v in stats]), np.array([v[1] for v in stats])
                lbl = f"{LABELS[method]}, {e:g} mm"
                if method == "paper":
                    ax.errorbar(x + 0.05 * k, m, sd, color=COLOURS[method], ls=style, marker=marker, ms=4, capsize=2, label=lbl)
                else:
                    ax.plot(x + 0.05 * k, m, color=COLOURS[method], ls=style, marker=marker, ms=4, label=lbl)
            bxp = t.mean("fig7", "bxp", metric, distribution=dist, **err)
            if np.isfinite(bxp):
                ax.axhline(bxp, color="grey", ls=style, lw=1.5, label=f"BXp (Fig. 7 cell), {e:g} mm")
        ax.axhline(1.0, color="k", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set(title=title, ylabel="mm")
        ax.grid(alpha=0.3, which="both")
    for ax in axes[1]:
        ax.set_xticks(x, [f"{n} pts\n{_mm(t, s):g} mm" for n, s in phantoms], fontsize=8)
    axes[0, 1].legend(fontsize=6, ncol=2, loc="upper right")
    fig.suptitle(f"AX=XB with a linear array against phantom size and points (paper Fig. 8), segmentation error {DIST[dist]}; "
                 "every method on the same data")
    _save(fig, path)


# ------------------------------------------------------------------------------------------------ tables
def table1(t: Table) -> tuple[str, str]:
    """(markdown, csv) of the Table 1 analogue: internal / external precision, X errors, per array and method."""
    lines = ["| array | method | internal precision (mm) | external precision (mm) | X rotation error (°) | "
             "X translation error (mm) | paper's experiment (internal / external) | failed |", "|---|---|---|---|---|---|---|---|"]
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["array", "method", "internal_precision_mm", "internal_sd", "external_precision_mm", "external_sd",
                "rotation_error_deg", "translation_error_mm", "n", "failed"])
    for array in ("biplane", "linear"):
        methods = ["bxp[0]", "bxp[1]", "bxp[2]", "bxp[3]"] if array == "biplane" else []
        for method in [*methods, "paper", "paper-code", "tsai", "base-aligned", "ml", "bound"]:
            i = t.stat("table1", method, "internal_precision_mm", array=array)
            e = t.stat("table1", method, "external_precision_mm", array=array)
            r = t.stat("table1", method, "rotation_error_deg", array=array)
            tr = t.stat("table1", method, "translation_error_mm", array=array)
            if i[2] + i[3] == 0:
                continue
            ref = PAPER_TABLE1.get((array, method))
            label = LABELS.get(method, f"BXp point #{int(method[4:-1]) + 1}" if method.startswith("bxp[") else method)
            lines.append(f"| {'dual (bi-plane)' if array == 'biplane' else 'mono (linear)'} | {label} | {_fmt(i[0])} ± {_fmt(i[1])} | "
                         f"{_fmt(e[0])} ± {_fmt(e[1])} | {_fmt(r[0], 2)} | {_fmt(tr[0], 2)} | "
                         f"{f'{ref[0]:.2f} / {ref[1]:.2f}' if ref else ''} | {i[3]} |")
            w.writerow([array, method, i[0], i[1], e[0], e[1], r[0], tr[0], i[2], i[3]])
    return "\n".join(lines) + "\n", out.getvalue()


def acoustic_table(t: Table) -> str:
    lines = ["| array | SNR (dB) | method | X rotation error (°) | X translation error (mm) | accuracy (mm) | "
             "precision (mm) | rows with an arrival | 3-D rows | segmentation RMS (mm) | failed |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    arrays = sorted({r["array"] for r in t.rows if r["study"] == "acoustic"})
    for array in arrays:
        for snr in t.levels("acoustic", "snr_db"):
            for method in ("paper", "paper-code", "tsai", "base-aligned", "ml", "bound"):
                s = [t.stat("acoustic", method, m, array=array, snr_db=snr) for m in
                     ("rotation_error_deg", "translation_error_mm", "accuracy_mm", "precision_mm", "n_rows", "n_3d_rows",
                      "segmentation_rms_mm")]
                if s[0][2] + s[0][3] == 0:
                    continue
                n_rows = t.stat("acoustic", "bound", "n_rows", array=array, snr_db=snr)[0]
                n3 = t.stat("acoustic", "bound", "n_3d_rows", array=array, snr_db=snr)[0]
                seg = t.stat("acoustic", "bound", "segmentation_rms_mm", array=array, snr_db=snr)[0]
                lines.append(f"| {array} | {snr:g} | {LABELS[method]} | {_fmt(s[0][0])} ± {_fmt(s[0][1])} | {_fmt(s[1][0])} | "
                             f"{_fmt(s[2][0])} | {_fmt(s[3][0])} | {_fmt(n_rows, 0)} | {_fmt(n3, 0)} | {_fmt(seg, 3)} | {s[0][3]} |")
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------------------------- claims
#: the pipelines whose verdicts say whether a claim reproduces, and mapcal's estimators, whose say whether the
#: claim's condition holds on the same data
PIPELINES = ("paper", "paper-code")
FIG8_CLAIM_METHODS = ("paper", "paper-code", "tsai", "ml")


def _verdict(ok: bool | None, method: str = "paper") -> str:
    """A paper pipeline (or BXp) *reproduces* a claim or not; for mapcal's estimators the claim's condition holds or not."""
    if ok is None:
        return "**not testable**"
    if method in (*PIPELINES, "bxp"):
        return "**reproduces**" if ok else "**does not reproduce**"
    return "holds" if ok else "does not hold"


class Claim:
    """One claim of the paper: its number, title, test description, detail lines and verdicts per
    (method, distribution) (True, False or None: not testable)."""

    def __init__(self, number: int, short: str, title: str):
        self.number, self.short, self.title = number, short, title
        self.lines: list[str] = []
        self.verdicts: dict[tuple[str, str], bool | None] = {}

    def add(self, method: str, dist: str, ok: bool | None, text: str, verdict_text: str | None = None) -> None:
        self.verdicts[(method, dist)] = ok
        self.lines.append(f"- {DIST[dist]}, *{LABELS[method]}*: {verdict_text or _verdict(ok, method)} — {text}")


def fig8_claims(t: Table, metric: str = "accuracy_mm") -> list[Claim]:
    phantoms = _phantoms(t)
    mags = sorted({_num(r["seg_mm"]) for r in t.rows if r["study"] == "fig8"} - {0.0})
    if not phantoms or not mags:
        return []
    small, large = mags[0], mags[-1]
    n_max, s_max = max(n for n, _ in phantoms), max(s for _, s in phantoms)
    methods = [m for m in FIG8_CLAIM_METHODS if m in t.methods("fig8")]
    c1 = Claim(1, f"Fig. 8: submillimetre for every phantom at {small:g} mm segmentation error",
               f"\"all phantom conditions met submillimeter accuracy when the segmentation error was {small:g} mm\" "
               "(where a pipeline has no result for a phantom, the claim is tested on the others and that is said)")
    c2 = Claim(2, f"Fig. 8: at {large:g} mm, submillimetre needs a {_mm(t, s_max):g} mm phantom or {n_max} points",
               f"\"when the segmentation error was {large:g} mm, achieving submillimeter accuracy required either the "
               f"phantom size to be 15 mm × 15 mm or the number of points to be 12\" (tested: submillimetre exactly in "
               f"the {n_max}-point or {_mm(t, s_max):g} mm phantoms that have a result)")
    c3 = Claim(3, f"Fig. 8: AX=XB beats BXp with {n_max} points and {_mm(t, s_max):g} mm, and not below",
               f"\"when more than 12 points were used with a phantom size of >15 mm, the accuracy of AX=XB was superior "
               f"to BXp\" (tested at the grid's largest phantom, {n_max} points and {_mm(t, s_max):g} mm, against Fig. 7's "
               "BXp cell with the same error and distribution; the paper implies AX=XB is not better below that)")
    c4 = Claim(4, "Fig. 8: out-of-plane error matters less than segmentation error, independently of the phantom",
               "\"the effect of the out-of-plane error was smaller than the segmentation error and was independent from "
               "the phantom configuration\" (independent: max/min of the mean accuracy over the phantoms ≤ 2)")

    def acc(method, n, s, dist, seg=0.0, oop=0.0):
        return t.mean("fig8", method, metric, distribution=dist, n_points=n, scale=s, seg_mm=seg, oop_mm=oop)

    def cells(method, dist, seg):
        return ", ".join(f"{n} pts/{_mm(t, s):g} mm {_fmt(acc(method, n, s, dist, seg))}" for n, s in phantoms)

    for dist in t.distributions("fig8"):
        for method in methods:
            vals = {(n, s): acc(method, n, s, dist, small) for n, s in phantoms}
            ran = [v for v in vals.values() if np.isfinite(v)]
            missing = sorted({f"{n}-point" for (n, s), v in vals.items() if not np.isfinite(v)})
            ok = all(v < 1 for v in ran) if ran else None
            note = f" (no result for the {', '.join(missing)} phantoms)" if missing and ran else ""
            c1.add(method, dist, ok, f"mean accuracy at {small:g} mm: {cells(method, dist, small)}{note}.")

            sub = {k for k in vals if np.isfinite(acc(method, *k, dist, large)) and acc(method, *k, dist, large) < 1}
            runs = {k for k in vals if np.isfinite(acc(method, *k, dist, large))}
            expected = {(n, s) for n, s in runs if n == n_max or s == s_max}
            listed = ", ".join(f"{n} pts/{_mm(t, s):g} mm" for n, s in sorted(sub)) or "none"
            c2.add(method, dist, (sub == expected) if runs else None,
                   f"submillimetre at {large:g} mm: {listed}. Means: {cells(method, dist, large)}.")

            parts, ok_big, ok_small, testable = [], True, True, True
            for e in mags:
                bxp = t.mean("fig7", "bxp", metric, distribution=dist, seg_mm=e, oop_mm=0.0)
                big = acc(method, n_max, s_max, dist, e)
                testable &= bool(np.isfinite(bxp) and np.isfinite(big))
                better = [(n, s) for n, s in phantoms if (n, s) != (n_max, s_max) and acc(method, n, s, dist, e) < bxp]
                ok_big &= bool(big < bxp)
                ok_small &= not better
                parts.append(f"at {e:g} mm: AX=XB {_fmt(big)} against BXp {_fmt(bxp)} mm; smaller phantoms beating BXp: "
                             f"{', '.join(f'{n}/{_mm(t, s):g}' for n, s in better) or 'none'}")
            c3.add(method, dist, (ok_big and ok_small) if testable else None, "; ".join(parts) + ".")

            smaller, spread = True, []
            for e in mags:
                o = np.array([acc(method, n, s, dist, 0.0, e) for n, s in phantoms])
                sg = np.array([acc(method, n, s, dist, e, 0.0) for n, s in phantoms])
                ok = np.isfinite(o) & np.isfinite(sg)
                smaller &= bool(ok.any() and np.all(o[ok] < sg[ok]))
                fin = o[np.isfinite(o)]
                spread.append((e, fin.min() if fin.size else np.nan, fin.max() if fin.size else np.nan))
            indep = all(np.isfinite(lo) and hi <= 2 * lo for _, lo, hi in spread)
            text = "; ".join(f"out-of-plane {e:g} mm: {_fmt(lo)}–{_fmt(hi)} mm over the phantoms" for e, lo, hi in spread)
            c4.add(method, dist, smaller and indep, text + ".", f"smaller than segmentation error {_verdict(smaller, method)}, "
                   f"independent of the phantom {_verdict(indep, method)}")
    return [c1, c2, c3, c4]


def fig7_claims(t: Table, metric: str = "accuracy_mm") -> list[Claim]:
    seg, oop = t.levels("fig7", "seg_mm"), t.levels("fig7", "oop_mm")
    if len(seg) < 2 or len(oop) < 2:
        return []
    top = max(oop)
    c5 = Claim(5, f"Fig. 7: {top:g} mm out-of-plane error gives about 1 mm accuracy and precision",
               f"\"{top:g} mm of out-of-plane error resulting in around 1-mm accuracy and precision\" (BXp, no "
               "segmentation error, so one result for both distributions; \"around\": 0.5–2 mm)")
    c6 = Claim(6, "Fig. 7: the error grows linearly with out-of-plane error",
               "\"the out-of-plane error caused the calibration error to increase linearly for small segmentation "
               "errors\" (BXp accuracy against out-of-plane error at zero segmentation error; linear: R² ≥ 0.95)")
    c7 = Claim(7, "Fig. 7: segmentation error matters more than out-of-plane error",
               "\"segmentation error had a more significant effect on the calibration error compared with the "
               "out-of-plane error\" (BXp accuracy, each error alone at the same magnitude)")
    c8 = Claim(8, "Fig. 7: accuracy and precision are similar",
               "\"the calibration accuracy and precision metrics show similar trends and error values\" (BXp over the "
               "grid's cells with errors: correlation ≥ 0.9 and precision / accuracy within 0.5–2)")
    for dist in t.distributions("fig7"):
        a = t.mean("fig7", "bxp", metric, distribution=dist, seg_mm=0.0, oop_mm=top)
        p = t.mean("fig7", "bxp", "precision_mm", distribution=dist, seg_mm=0.0, oop_mm=top)
        ml_a = t.mean("fig7", "ml", "accuracy_mm", distribution=dist, seg_mm=0.0, oop_mm=top)
        ml_p = t.mean("fig7", "ml", "precision_mm", distribution=dist, seg_mm=0.0, oop_mm=top)
        c5.add("bxp", dist, bool(0.5 <= a <= 2 and 0.5 <= p <= 2), f"accuracy {_fmt(a)} mm, precision {_fmt(p)} mm "
               f"(mapcal joint ML on the same data: {_fmt(ml_a)} / {_fmt(ml_p)} mm).")
        acc0 = np.array([t.mean("fig7", "bxp", metric, distribution=dist, seg_mm=0.0, oop_mm=o) for o in oop])
        fit = np.polyfit(oop, acc0, 1)
        r2 = 1 - np.sum((np.polyval(fit, oop) - acc0) ** 2) / max(np.sum((acc0 - acc0.mean()) ** 2), 1e-30)
        c6.add("bxp", dist, bool(r2 >= 0.95), f"R² = {r2:.3f}, slope {fit[0]:.3f} mm/mm.")
        mags = [e for e in seg if e > 0 and e in oop]
        pairs = [(e, t.mean("fig7", "bxp", metric, distribution=dist, seg_mm=e, oop_mm=0.0),
                  t.mean("fig7", "bxp", metric, distribution=dist, seg_mm=0.0, oop_mm=e)) for e in mags]
        c7.add("bxp", dist, all(s > o for _, s, o in pairs),
               "; ".join(f"{e:g} mm: segmentation {_fmt(s)}, out-of-plane {_fmt(o)}" for e, s, o in pairs) + ".")
        acc = np.array([t.mean("fig7", "bxp", metric, distribution=dist, seg_mm=s, oop_mm=o) for s in seg for o in oop])
        prec = np.array([t.mean("fig7", "bxp", "precision_mm", distribution=dist, seg_mm=s, oop_mm=o) for s in seg for o in oop])
        ok = np.isfinite(acc) & np.isfinite(prec) & (acc > 0)
        ratio = prec[ok] / acc[ok]
        corr = float(np.corrcoef(acc[ok], prec[ok])[0, 1]) if ok.sum() > 2 else np.nan
        c8.add("bxp", dist, bool(corr >= 0.9 and ratio.min() >= 0.5 and ratio.max() <= 2),
               f"correlation {corr:.3f}, precision / accuracy {ratio.min():.2f}–{ratio.max():.2f} (median {np.median(ratio):.2f}).")
    return [c5, c6, c7, c8]


def table1_claims(t: Table) -> list[Claim]:
    """Table 1's statements, tested on the simulation analogue (internal / external precision, mm; N(0, s) only)."""
    def st(method, metric, array="biplane"):
        return t.mean("table1", method, metric, array=array)

    bxp_int = [st(f"bxp[{k}]", "internal_precision_mm") for k in range(4)]
    bxp_ext = [st(f"bxp[{k}]", "external_precision_mm") for k in range(4)]
    c9 = Claim(9, "Table 1: AX=XB's external precision beats BXp's",
               "\"the BXp formulation could recover an X that minimized the internal precision well, whereas the "
               "external precision was not as good as the AX=XB formulation\"")
    c10 = Claim(10, "Table 1: the mono array is slightly worse than dual, but submillimetre",
                "the mono array's AX=XB precision \"was slightly worse compared with the AX=XB calibration using a US "
                "probe with two arrays\" but \"still in the submillimeter range\"")
    for method in [m for m in ("paper", "paper-code", "ml") if m in t.methods("table1")]:
        ext = st(method, "external_precision_mm")
        ok = all(i < e for i, e in zip(bxp_int, bxp_ext)) and all(ext < e for e in bxp_ext)
        c9.add(method, "normal", ok, f"BXp internal {', '.join(_fmt(v) for v in bxp_int)}, external "
               f"{', '.join(_fmt(v) for v in bxp_ext)}; AX=XB external {_fmt(ext)} mm.")
        dual, mono = st(method, "external_precision_mm"), st(method, "external_precision_mm", "linear")
        c10.add(method, "normal", bool(dual <= mono < 1.0), f"external precision dual {_fmt(dual)}, mono {_fmt(mono)} mm "
                f"(X rotation error dual {_fmt(st(method, 'rotation_error_deg'), 2)}°, mono "
                f"{_fmt(st(method, 'rotation_error_deg', 'linear'), 2)}°).")
    return [c9, c10]


def all_claims(t: Table, metric: str = "accuracy_mm") -> list[Claim]:
    studies = {r["study"] for r in t.rows}
    return [*(fig8_claims(t, metric) if "fig8" in studies else []), *(fig7_claims(t, metric) if "fig7" in studies else []),
            *(table1_claims(t) if "table1" in studies else [])]


def claim_sections(claims: list[Claim]) -> list[str]:
    out = []
    for c in claims:
        out += [f"### Claim {c.number}: {c.title}\n", *c.lines, ""]
    return out


def _short(ok: bool | None) -> str:
    return {True: "reproduces", False: "does not", None: "n/a"}[ok]


def _by_dist(c: Claim, method: str, dists: list[str]) -> str:
    got = [(d, c.verdicts[(method, d)]) for d in dists if (method, d) in c.verdicts]
    if not got:
        return "—"
    if len({ok for _, ok in got}) == 1 and len(got) == len(dists) and len(dists) > 1:
        return f"{_short(got[0][1])} (both)"
    return ", ".join(f"{DIST[d]}: {_short(ok)}" for d, ok in got)


def verdicts(t: Table, claims: list[Claim]) -> list[str]:
    """The verdict table and the claim-by-claim sentences (what reproduces with eq. 14 as printed, with the
    authors' all-pairs fit, with neither, and what depends on the noise distribution); README quotes them."""
    dists = t.distributions() or ["normal"]
    lines = ["| # | the paper says | eq. 14 as printed (`paper`) | the authors' all-pairs fit (`paper-code`) | BXp | "
             "mapcal joint ML (`ml`) |", "|---|---|---|---|---|---|"]
    groups: dict[str, list[str]] = {"printed": [], "code": [], "neither": [], "bxp": [], "bxp-not": []}
    depends = []
    for c in claims:
        ml = _by_dist(c, "ml", dists).replace("reproduces", "holds").replace("does not", "does not hold")
        lines.append(f"| {c.number} | {c.short} | {_by_dist(c, 'paper', dists)} | {_by_dist(c, 'paper-code', dists)} | "
                     f"{_by_dist(c, 'bxp', dists)} | {ml} |")
        what = c.short[c.short.index(":") + 2:] if ":" in c.short else c.short
        yes = {m: [d for d in dists if c.verdicts.get((m, d))] for m in ("paper", "paper-code", "bxp")}

        def ref(ds=()):
            tested = {d for d in dists if any(k[1] == d for k in c.verdicts)}
            only = f"; with {', '.join(DIST[d] for d in ds)} only" if ds and set(ds) != tested else ""
            return f"{c.number} ({what}{only})"

        if any(("bxp", d) in c.verdicts for d in dists):
            (groups["bxp"] if yes["bxp"] else groups["bxp-not"]).append(ref(yes["bxp"]))
        elif yes["paper"]:
            groups["printed"].append(ref(yes["paper"]))
        elif yes["paper-code"]:
            groups["code"].append(ref(yes["paper-code"]))
        else:
            groups["neither"].append(ref())
        for m in ("paper", "paper-code", "bxp"):
            vals = [c.verdicts[(m, d)] for d in dists if (m, d) in c.verdicts]
            if len(vals) > 1 and len(set(vals)) > 1:
                depends.append(f"{c.number} with {'BXp' if m == 'bxp' else f'`{m}`'} ("
                               + ", ".join(f"{DIST[d]}: {_short(c.verdicts[(m, d)])}" for d in dists) + ")")
    text = lambda key: "; ".join(groups[key]) or "none"
    return [*lines, "",
            f"- Reproduces with eq. 14 as printed: {text('printed')}.",
            f"- Reproduces with the authors' all-pairs fit, not with eq. 14 as printed: {text('code')}.",
            f"- Reproduces with neither: {text('neither')}.",
            f"- BXp claims (no roll recovery involved), reproduced: {text('bxp')}; not reproduced: {text('bxp-not')}.",
            f"- Depends on the segmentation-error distribution: {'; '.join(depends) or 'none'}.",
            *truth_start(t), ""]


def truth_start(t: Table) -> list[str]:
    """What starting the authors' roll fit at the true rolls changes (evaluation-only row ``paper-code-truth``)."""
    cells = sorted({(_dist(r), int(_num(r["n_points"])), _num(r["scale"]), _num(r["seg_mm"])) for r in t.rows
                    if r["study"] == "fig8" and r["method"] == "paper-code-truth"})
    diffs, rel = [], []
    for d, n, s, e in cells:
        kw = dict(distribution=d, n_points=n, scale=s, seg_mm=e, oop_mm=0.0)
        a, b = t.values("fig8", "paper-code-truth", "accuracy_mm", **kw), t.values("fig8", "paper-code", "accuracy_mm", **kw)
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.any():
            diffs.append(float(np.abs(a[ok] - b[ok]).mean()))
            rel.append(float(np.abs(a[ok].mean() - b[ok].mean()) / b[ok].mean()))
    if not diffs:
        return []
    return [f"- Starting `paper-code`'s roll fit at the true rolls, as the authors' code does (evaluation-only row "
            f"`paper-code-truth`), changes a draw's accuracy by {np.mean(diffs):.4f} mm on average (at most "
            f"{np.max(diffs):.4f} mm in a cell's mean over its draws) and a cell's mean accuracy by at most "
            f"{100 * np.max(rel):.1f}% over the {len(diffs)} Fig. 8 cells with segmentation error."]


def fig8_table(t: Table) -> tuple[str, str]:
    """(markdown, csv): every Fig. 8 cell's mean accuracy (eq. 16, mm) per method and distribution; BXp is Fig. 7's
    cell with the same error (one point in the midplane at every pose)."""
    methods = ["paper", "paper-code", "paper-code-truth", "tsai", "bxp", "ml", "ml-misspecified", "bound"]
    head = ["distribution", "error", "mm", "points", "phantom_mm", *methods]
    lines = ["| segmentation error | error | mm | phantom | " + " | ".join(
        "BXp (Fig. 7 cell)" if m == "bxp" else f"`{m}`" for m in methods) + " |", "|---" * (4 + len(methods)) + "|"]
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(head)
    phantoms = _phantoms(t)
    mags = sorted({max(_num(r["seg_mm"]), _num(r["oop_mm"])) for r in t.rows if r["study"] == "fig8"})
    for dist in t.distributions("fig8"):
        for kind in ("seg", "oop"):
            if kind == "oop" and dist != t.distributions("fig8")[0]:
                continue  # without segmentation error the distribution does not matter: one row
            for e in mags:
                err = {"seg_mm": e, "oop_mm": 0.0} if kind == "seg" else {"seg_mm": 0.0, "oop_mm": e}
                for n, s in phantoms:
                    vals = [t.mean("fig7", "bxp", "accuracy_mm", distribution=dist, **err) if m == "bxp" else
                            t.mean("fig8", m, "accuracy_mm", distribution=dist, n_points=n, scale=s, **err) for m in methods]
                    if not any(np.isfinite(v) for v in vals):
                        continue
                    label = DIST[dist] if kind == "seg" else "none"
                    lines.append(f"| {label} | {'segmentation' if kind == 'seg' else 'out-of-plane'} | {e:g} | "
                                 f"{n} pts × {_mm(t, s):g} mm | " + " | ".join(_fmt(v) if np.isfinite(v) else "" for v in vals) + " |")
                    w.writerow([dist if kind == "seg" else "", kind, e, n, _mm(t, s), *vals])
    return "\n".join(lines) + "\n", out.getvalue()


def beyond(t: Table) -> list[str]:
    """How far mapcal's estimators go past the paper's pipelines on the same data, and how near the bound."""
    out = []
    fig8 = [r for r in t.rows if r["study"] == "fig8"]
    for dist in t.distributions("fig8"):
        cells = sorted({(int(_num(r["n_points"])), _num(r["scale"]), _num(r["seg_mm"]), _num(r["oop_mm"])) for r in fig8
                        if _dist(r) == dist or _num(r["seg_mm"]) == 0})
        ratios = {m: [] for m in ("paper", "paper-code", "tsai")}
        bound, n_ml_sub = [], 0
        for n, s, sg, o in cells:
            kw = dict(distribution=dist, n_points=n, scale=s, seg_mm=sg, oop_mm=o)
            ml = t.mean("fig8", "ml", "accuracy_mm", **kw)
            n_ml_sub += bool(ml < 1)
            for m in ratios:
                ratios[m].append(t.mean("fig8", m, "accuracy_mm", **kw) / ml)
            if sg > 0 and dist == "normal":  # with error-free lateral and range the first-order bound is not a bound
                bound.append(ml / t.mean("fig8", "bound", "accuracy_mm", **kw))
        r = {m: np.array(v) for m, v in ratios.items()}
        text = "; ".join(f"`{m}`'s {np.nanmin(v):.1f}–{np.nanmax(v):.0f}× (median {np.nanmedian(v):.1f}×)" for m, v in r.items()
                         if np.isfinite(v).any())
        line = (f"- Fig. 8, segmentation error {DIST[dist]} ({len(cells)} cells, with the out-of-plane ones): mapcal's joint ML "
                f"is submillimetre in {n_ml_sub} of {len(cells)}; mean accuracy relative to the ML's: {text}")
        if np.isfinite(bound).any():
            b = np.array(bound)
            line += (f"; in the cells with segmentation error the ML's accuracy is {np.nanmin(b):.2f}–{np.nanmax(b):.2f}× the "
                     f"bound's (median {np.nanmedian(b):.2f})")
        out.append(line + ".")
        if dist == "uniform" and "ml-misspecified" in t.methods("fig8"):
            mis = [t.mean("fig8", "ml-misspecified", "accuracy_mm", distribution=dist, n_points=n, scale=s, seg_mm=sg, oop_mm=o)
                   for n, s, sg, o in cells if sg > 0]
            out.append(f"- With U[0, s) errors and the mean s/2 not modelled, the joint ML's mean accuracy is "
                       f"{np.nanmin(mis):.3f}–{np.nanmax(mis):.3f} mm over the segmentation cells: the bias, not the spread, "
                       "then limits it (and every pipeline that does not model the mean).")
    for method in ("paper", "paper-code", "tsai", "base-aligned", "ml"):
        failed = sorted({(int(_num(r["n_points"])), _num(r["phantom_mm"])) for r in fig8 if r["method"] == method and r["ok"] != "1"})
        if failed:
            n_failed = sum(1 for r in fig8 if r["method"] == method and r["ok"] != "1")
            where = ", ".join(f"{n} points × {mm:g} mm" for n, mm in failed)
            first = t.errors("fig8", method)[0].split(" (")[0]
            out.append(f"- {LABELS[method]}: no result in {n_failed} draws ({where}): \"{first}\".")
    for dist in t.distributions("fig7"):
        seg, oop = t.levels("fig7", "seg_mm"), t.levels("fig7", "oop_mm")
        kw = lambda s, o: dict(distribution=dist, seg_mm=s, oop_mm=o)
        gain = [t.mean("fig7", "bxp", "accuracy_mm", **kw(s, o)) / t.mean("fig7", "ml", "accuracy_mm", **kw(s, o))
                for s in seg for o in oop if s > 0 or o > 0]
        line = (f"- Fig. 7, segmentation error {DIST[dist]}: on the same one-point data, BXp's mean accuracy is "
                f"{np.nanmin(gain):.2f}–{np.nanmax(gain):.2f}× the joint ML's (median {np.nanmedian(gain):.2f}; the ML weights "
                "lateral/axial and elevation by their SDs, BXp treats them alike)")
        if dist == "normal" and "bound" in t.methods("fig7"):
            bnd = [t.mean("fig7", "ml", "accuracy_mm", **kw(s, o)) / t.mean("fig7", "bound", "accuracy_mm", **kw(s, o))
                   for s in seg for o in oop if s > 0 and o > 0]
            line += f"; with both errors present the ML's is {np.nanmin(bnd):.2f}–{np.nanmax(bnd):.2f}× the bound's (median {np.nanmedian(bnd):.2f})"
        out.append(line + ".")
    return out


# ------------------------------------------------------------------------------------------------- writer
CHOICES = """\
## What was simulated, and the choices where the paper is silent

- Poses, phantom and errors follow the paper's Sec. 3.2/4.1 and, where it is silent, its authors' published
  simulation code (github.com/hzhang61/us_calibration, `main_AXXB_2d_Simulation_JMI.m`): the phantom's orientation
  in the image has XYZ Euler angles ~ N(0, {rot:g}°) per pose, its first point lies in the image midplane at a
  lateral position U({l0:g}, {l1:g}) mm and a depth U({d0:g}, {d1:g}) mm (the code: |N(0, 10)| and 100 + |N(0, 20)|);
  the phantom is layers of a {sp:g} mm square, 4 points a layer (4 points: planar; 8: a cube; 12: three layers),
  times the scale. X is random per draw (any rotation, translation U(±150) mm per axis); no tracking error.
- {n} poses per draw; {nc} random ones calibrate (the midplane pose always among them), {ne} others evaluate.
- Accuracy (eq. 16) and precision (eq. 17) are computed on the evaluation poses' first point from its error-free
  image position, as the authors' code does (with noisy points the precision would be the noise itself, not
  the ~1 mm the paper reports at 4 mm out-of-plane error). `accuracy_abs_mm` in trials.csv is the code's variant.
- Segmentation errors: {dist}. The paper's text says N(0, s); its authors' code draws U[0, s)
  (`MagErrorSeg*rand`), whose mean is s/2 and SD s/√12. Cells without segmentation error are run once.
- Fig. 7 (BXp): one point, in the midplane at every pose; segmentation error on lateral and axial,
  out-of-plane error N(0, o) on elevation, added to the 3-D image point (the paper's additive model).
- Fig. 8 (AX=XB, linear array): segmentation error on lateral and range (the image-plane measurements) of every
  acquisition; out-of-plane error = the midplane search's error: the first pose's first point is placed at
  elevation N(0, o) and reported at 0 (the code: the assumed elevation of that point is off by N(0, o)). Each
  error alone, as the paper's Fig. 8 panels.
- Two versions of the paper's AX=XB pipeline run on the same data, both after the same per-pose partial
  registration (eq. 3-6) and the midplane pose's roll (eq. 23), neither started from the truth:
  `paper` is eq. 14 as printed: every roll from the invariants of consecutive pose pairs, one global 1-D search
  each along the chain, then Tsai-Lenz over all pairs; `paper-code` is the authors' published code
  (`funRecoverA_2invariants.m`, `solveAXXB.m`): all rolls fitted jointly to the invariants of all pose pairs,
  then their AX=XB least squares over all pairs, started from mapcal's star estimate and Tsai-Lenz
  (mapcal/calibration/paper_code.py says what else differs). The authors' code starts its roll fit at the true
  rolls; the evaluation-only row `paper-code-truth` does the same, to measure what that start changes.
  `tsai` is mapcal's star invariants (every roll against the midplane pose, ties broken by the others), then
  Tsai-Lenz.
- A planar phantom (4 points) leaves the linear array's partial registration with a two-fold mirror
  ambiguity (lateral and range are the same for the array's axis and its mirror image in the phantom's
  plane), so per-pose registration refuses it: `paper`, `paper-code`, `tsai` and `base-aligned` have no result
  there (the authors' code starts each registration at the true pose, `initV` from `subA`, which no calibration
  can do); the joint ML needs no per-pose registration.
- The estimators' noise model is the cell's error SDs (floored at {floor:g} mm for an error-free axis); with
  U[0, s) errors the joint ML (`ml`) is given the mean s/2 (subtracted from its input) and the SD s/√12;
  `ml-misspecified` is the same fit on the raw data. The Cramér–Rao bound row (Gaussian errors only) scores
  {draws} X errors drawn from the bound's covariance: what an efficient unbiased estimator would score on the
  same data. With U[0, s) errors there is no bound row: the data's support depends on X, the bound's regularity
  conditions fail, and an estimator can beat the Gaussian bound of the same variance. Where one error is 0 (or
  much smaller than the other) the bound is the first-order (Fisher) bound of a nearly singular problem:
  error-free lateral and axial positions of points in the midplane still pin X to second order, which the bound
  ignores, so there the ML can score below it. The ML-to-bound ratios above leave the error-free cells out.
- Table 1 analogue (Gaussian errors): the experiment's grid ({steps}³ poses, ±{half:g}° in {step:g}° steps), 5 virtual points
  (a {t1sp:g} mm tetrahedron), segmentation SD {t1n:g} mm on every axis, midplane detection {t1m:g} mm; points
  1-4 calibrate, point 5 is external; precision from the measured (noisy) bi-plane points, as in an experiment;
  the mono-array calibration is scored on the dual array's 3-D points of the same draw.
"""

VERDICT_INTRO = ("Verdicts with the paper's eq. 16 accuracy (the norm of the mean error), generated from trials.csv "
                 "by mapcal/study/report.py. A pipeline *reproduces* a claim or not; for mapcal's joint ML the claim's "
                 "condition *holds* or not. N(0, s): the segmentation error the paper states; U[0, s): the one its "
                 "authors' code draws.\n")


def verdict_text(t: Table) -> str:
    """The "What reproduces" section's text for trials ``t``: the introduction, the verdict table, the sentences."""
    return "\n".join([VERDICT_INTRO, *verdicts(t, all_claims(t))])


def verdict_block(summary: str) -> str:
    """The "What reproduces" section of a summary.md (without its heading): the words README quotes."""
    start = summary.index("## What reproduces\n") + len("## What reproduces\n")
    return summary[start:summary.index("\n## ", start)].strip() + "\n"


def write_outputs(out: Path, rows: list[dict], study_cfg, meta: dict) -> dict:
    """Write the PNGs, fig8.md/.csv, table1.md/.csv, acoustic.md and summary.md for ``rows``; returns the paths
    written. Every number and verdict in summary.md is computed here from ``rows`` (trials.csv)."""
    t = Table(rows)
    studies = {r["study"] for r in rows}
    written = {}
    if "fig7" in studies:
        figure7(t, out / "fig7.png")
        figure7_maps(t, out / "fig7_maps.png")
        written["fig7"] = out / "fig7.png"
        if "uniform" in t.distributions("fig7"):
            figure7(t, out / "fig7_uniform.png", "uniform")
    if "fig8" in studies:
        figure8(t, out / "fig8.png")
        written["fig8"] = out / "fig8.png"
        if "uniform" in t.distributions("fig8"):
            figure8(t, out / "fig8_uniform.png", "uniform")
    text = ["# The paper's simulation study, reproduced\n",
            f"`{meta.get('command', 'mapcal study')}` — {meta.get('n_trials')} trials, seed {meta.get('seed')}, "
            f"{meta.get('repeats')} repeats per cell; wall time {meta.get('wall_s', float('nan')):.1f} s on "
            f"{meta.get('executor')} (load average {meta.get('load', '?')}).\n"]
    if "fig7" in studies or "fig8" in studies:
        claims = all_claims(t)
        text += ["## What reproduces\n", verdict_text(t),
                 "## The paper's claims in detail\n", *claim_sections(claims),
                 "## The same claims with the authors' code's accuracy (the norm of the mean |error| per axis)\n",
                 *verdicts(t, all_claims(t, "accuracy_abs_mm"))[:-1], "",
                 *claim_sections(all_claims(t, "accuracy_abs_mm")),
                 "## Beyond the paper\n", *beyond(t), ""]
    if "fig8" in studies:
        md, cs = fig8_table(t)
        atomic_write_text(out / "fig8.md", "# Fig. 8 cells: mean accuracy (eq. 16, mm)\n\n" + md)
        atomic_write_text(out / "fig8.csv", cs)
        written["fig8_table"] = out / "fig8.md"
        text += ["## Fig. 8, cell by cell\n", "Mean accuracy (eq. 16, mm) over the draws of each cell; BXp is Fig. 7's cell "
                 "with the same error (one point in the midplane at every pose); empty: no result or not run.\n", md]
    if "table1" in studies:
        md, cs = table1(t)
        atomic_write_text(out / "table1.md", "# Table 1 analogue (simulation)\n\n" + md)
        atomic_write_text(out / "table1.csv", cs)
        written["table1"] = out / "table1.md"
        text += ["## Table 1 analogue: dual against mono array, BXp per point against AX=XB against joint ML\n",
                 "Internal precision: eq. 17 on the calibration points' measured 3-D positions (per point, then averaged); "
                 "external: on the fifth point. Mean ± SD over the repeats.\n", md]
    if "acoustic" in studies:
        md = acoustic_table(t)
        atomic_write_text(out / "acoustic.md", "# Acoustic mode\n\n" + md)
        written["acoustic"] = out / "acoustic.md"
        text += ["## Acoustic mode (extra)\n", "Every image measurement from synthesised channel data and mapcal's "
                 "segmentation, on the geometric rehearsal's poses (mapcal/study/acoustic.py says what is covered); "
                 "the bound uses the segmentation's own RMS error per axis.\n", md]
    c = study_cfg
    (l0, l1), (d0, d1) = c.lateral_range_mm, c.depth_range_mm
    text.append(CHOICES.format(rot=c.rotation_sd_deg, l0=l0, l1=l1, d0=d0, d1=d1, sp=c.spacing_mm, n=c.n_poses,
                               nc=c.n_calibration, ne=c.n_evaluation, floor=c.noise_floor_mm, draws=c.bound_draws,
                               dist=" and ".join(DIST[d] for d in c.segmentation_distribution),
                               steps=c.table1_steps, half=c.table1_step_deg * (c.table1_steps - 1) / 2, step=c.table1_step_deg,
                               t1sp=c.table1_spacing_mm, t1n=c.table1_noise_mm, t1m=c.table1_midplane_mm))
    atomic_write_text(out / "summary.md", "\n".join(text))
    written["summary"] = out / "summary.md"
    return written
