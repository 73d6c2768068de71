"""The error budget (``mapcal budget``): X's error and the TRE at the image centre of whole simulated rehearsals with
every error source of ``[simulation]`` on, none on (the floor: robot repeatability and segmentation noise, always
there), each source alone and each source off. Every cell runs the same rig seeds (common random numbers: a source
turned off still draws its numbers, as zeros), so that the differences between cells are the sources, not the draws.
The trials run through the study's runner (``run_study``: local processes or Dask, resumable)."""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import numpy as np

from mapcal.config import config_from_dict
from mapcal.errors import InputError

#: each source: the [simulation] keys it sets, with the value that turns it off
SOURCES = {
    "kinematics": {"dh_error_m": 0.0, "dh_error_rad": 0.0},
    "encoder": {"encoder_counts_per_turn": None},
    "delay": {"system_delay_s": 0.0},
    "pitch": {"pitch_error": 0.0},
    "elements": {"element_position_error_mm": 0.0},
    "convex": {"convex_placement_error_mm": 0.0, "convex_placement_error_deg": 0.0},
    "centre": {"element_centre_offset_mm": 0.0},
    "thermometer": {"water_temperature_error_c": 0.0},
}
BUDGET_METRICS = ("rotation_error_deg", "translation_error_mm", "tre_centre_mm")
#: each metric's error vector, three trials.csv columns: X's rotation error as a rotation vector (deg, TCP frame,
#: X = exp(e)·truth), its translation error (mm, TCP frame), the image centre's displacement (mm, TCP frame)
ERROR_VECTORS = {"rotation_error_deg": ("err_rx_deg", "err_ry_deg", "err_rz_deg"),
                 "translation_error_mm": ("err_tx_mm", "err_ty_mm", "err_tz_mm"),
                 "tre_centre_mm": ("tre_x_mm", "tre_y_mm", "tre_z_mm")}
BUDGET_COLUMNS = ("study", "cell_id", "repeat", "seed", "on", "method", "ok", *BUDGET_METRICS,
                  *(c for cols in ERROR_VECTORS.values() for c in cols), "error")


def active_sources(config) -> list[str]:
    """The SOURCES the config has on (any of its keys away from its off value), in SOURCES order."""
    sim = config.simulation
    return [name for name, keys in SOURCES.items() if any(getattr(sim, k) != off for k, off in keys.items())]


def choose_sources(config, names: str | None) -> list[str]:
    """``--sources a,b``: those (each must be a SOURCES name the config has on); None: every source it has on."""
    on = active_sources(config)
    if names is None:
        if not on:
            raise InputError("the config turns no error source on ([simulation] keys of docs/simulation.md "
                             "'Error sources'); give a config with some on")
        return on
    chosen = [n.strip() for n in names.split(",") if n.strip()]
    for n in chosen:
        if n not in SOURCES:
            raise InputError(f"--sources: unknown source {n!r}; choose from {', '.join(SOURCES)}")
        if n not in on:
            raise InputError(f"--sources: {n!r} is off in the config ({', '.join(SOURCES[n])}); turn it on there")
    if not chosen or len(set(chosen)) != len(chosen):
        raise InputError(f"--sources must name distinct sources, got {names!r}")
    return chosen


def cells(sources: list[str]) -> list[tuple[str, tuple[str, ...]]]:
    """(label, sources on) of every cell: all, none, each alone, each off."""
    return [("all", tuple(sources)), ("none", ()), *((f"{s} alone", (s,)) for s in sources),
            *((f"{s} off", tuple(t for t in sources if t != s)) for s in sources)]


def budget_config(config, protocol: str = "grid", steps: int | None = None):
    """The config every cell starts from: ``protocol.mode`` (and ``steps``) as asked, no recording, no sequence file."""
    proto = {"mode": protocol, **({"steps": steps} if steps is not None and protocol == "grid" else {})}
    return config.model_copy(update={
        "protocol": config.protocol.model_copy(update=proto),
        "recording": config.recording.model_copy(update={"enabled": False}),
        "sequence": config.sequence.model_copy(update={"enabled": False})})


def build_budget_specs(config, sources: list[str], seeds: int, seed: int = 0) -> list[dict]:
    """One spec per distinct set of sources on (with two sources "a off" is "b alone": run once) and seed: the rig
    seed ``seed + repeat`` is the same in every cell."""
    if seeds < 1:
        raise InputError(f"--seeds must be at least 1 (got {seeds})")
    full = config.model_dump(mode="json")
    distinct = dict.fromkeys(on for _, on in cells(sources))
    return [{"study": "budget", "cell_id": i, "repeat": r, "seed": seed + r, "on": ",".join(on),
             "sources": ",".join(sources), "config": config.study.model_dump(mode="json"), "full_config": full}
            for i, on in enumerate(distinct) for r in range(seeds)]


def cell_config(full: dict, sources: list[str], on: list[str]):
    """The config of a cell: each of ``sources`` not ``on`` turned off in [simulation]."""
    config = config_from_dict(full, "budget config")
    off = {k: v for s in sources if s not in on for k, v in SOURCES[s].items()}
    return config.model_copy(update={"simulation": config.simulation.model_copy(update=off)})


def budget_trial(spec: dict, _cfg=None) -> list[dict]:
    """A whole rehearsal with the cell's config and seed (the rig of ``mapcal rehearse``: midplane search,
    protocol, segmentation) in a temporary run directory, calibrated with the default method on every pose; X's
    error and the TRE at the image centre against the rig's truth (no held-out split, no report: those are the
    rehearsal's, not the budget's)."""
    from mapcal.calibration.estimators import calibrate
    from mapcal.calibration.geometry import apply, transform_error
    from mapcal.calibration.metrics import image_targets_mm, x_error_vector
    from mapcal.cli.rig import make_rig
    from mapcal.protocol.dataset import RunDirectory
    from mapcal.protocol.evaluation import run_observations
    from mapcal.protocol.hardware import RigStopped
    from mapcal.protocol.loop import execute

    on = [s for s in spec["on"].split(",") if s]
    config = cell_config(spec["full_config"], spec["sources"].split(","), on)
    seed = int(spec["seed"])
    with tempfile.TemporaryDirectory(prefix="mapcal-budget-") as tmp:
        try:
            rig = make_rig(config, seed)
            try:
                run = RunDirectory.create(Path(tmp) / "run", config_toml="", config_json=config.model_dump(mode="json"),
                                          plan_json={}, backend="sim+sim", seed=seed, truth=rig.truth)
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    execute(config, run, rig, progress=False)
                result = calibrate(run_observations(run), config.calibration)
            finally:
                getattr(rig.arm, "close", lambda: None)()
        except (InputError, RigStopped) as exc:
            return [{"method": config.calibration.method, "ok": False, "error": str(exc)}]
    truth = np.asarray(rig.truth["image_to_tcp"])
    rot, t = transform_error(result.image_to_tcp, truth)
    centre = image_targets_mm()["centre"]
    vectors = {"rotation_error_deg": np.degrees(x_error_vector(result.image_to_tcp, truth)[:3]),
               "translation_error_mm": result.image_to_tcp[:3, 3] - truth[:3, 3],
               "tre_centre_mm": apply(result.image_to_tcp, centre) - apply(truth, centre)}
    return [{"method": result.method, "ok": True, "rotation_error_deg": rot, "translation_error_mm": t,
             "tre_centre_mm": float(np.linalg.norm(vectors["tre_centre_mm"])),
             **{c: float(v) for m, cols in ERROR_VECTORS.items() for c, v in zip(cols, vectors[m])}}]


# ------------------------------------------------------------------------------------------------ the table
def _error_vectors(rows: list[dict], metric: str) -> dict[int, np.ndarray]:
    """seed -> (3,) error vector of ``metric`` of the finished rows (those written before the vectors: none)."""
    out = {}
    for r in rows:
        if str(r.get("ok")) in ("True", "1", "true"):
            try:
                v = np.array([float(r[c]) for c in ERROR_VECTORS[metric]])
            except (KeyError, TypeError, ValueError):
                continue
            if np.all(np.isfinite(v)):
                out[int(r["seed"])] = v
    return out


def _paired_ms(a: dict, b: dict) -> tuple[float, int]:
    """Mean over the seeds both have of |a - b|^2, and how many seeds that is."""
    common = sorted(set(a) & set(b))
    if not common:
        return float("nan"), 0
    return float(np.mean([np.sum((a[k] - b[k]) ** 2) for k in common])), len(common)


def budget_table(rows: list[dict], sources: list[str]) -> dict:
    """The budget from trial rows (CSV strings or numbers; one per set of sources ``on`` and seed).

    Per cell: the RMS over seeds of each metric and its mean square; and the **paired** variance, the mean square
    over seeds of the change in the error vector (ERROR_VECTORS) that the cell's sources make on the same seed (common
    random numbers): "s alone" against "none" (what s adds), "all" against "none", "s off" against "all" (what
    turning s off removes). The paired values do not carry the floor's draws (the unpaired excess, alone minus
    none in mean squares, carries 2·e_floor·Δ, which averages to zero only over many seeds). The additivity check per
    metric, both ways: Σ over sources of the alone value against the all value, and their ratio. ``share``: the
    TRE's paired value over the all value (unpaired where the rows have no vectors)."""
    vectors = {m: {",".join(on): _error_vectors([r for r in rows if r["on"] == ",".join(on)], m)
                   for _, on in cells(sources)} for m in BUDGET_METRICS}
    everything = ",".join(sources)
    table = []
    for label, on in cells(sources):
        cell_rows = [r for r in rows if r["on"] == ",".join(on)]
        mine = [r for r in cell_rows if str(r.get("ok")) in ("True", "1", "true")]
        ms = {m: float(np.mean([float(r[m]) ** 2 for r in mine])) if mine else float("nan") for m in BUDGET_METRICS}
        reference, other = ("", ",".join(on)) if not label.endswith(" off") else (",".join(on), everything)
        paired = {m: _paired_ms(vectors[m][other], vectors[m][reference]) for m in BUDGET_METRICS}
        table.append({"cell": label, "on": list(on), "n": len(mine), "n_failed": len(cell_rows) - len(mine),
                      **{f"rms_{m}": float(np.sqrt(v)) for m, v in ms.items()}, **{f"ms_{m}": v for m, v in ms.items()},
                      **{f"paired_ms_{m}": v for m, (v, _) in paired.items()},
                      "n_paired": paired["tre_centre_mm"][1]})
    by = {t["cell"]: t for t in table}
    additivity, paired_additivity = {}, {}
    for m in BUDGET_METRICS:
        floor, total = by["none"][f"ms_{m}"], by["all"][f"ms_{m}"] - by["none"][f"ms_{m}"]
        parts = sum(by[f"{s} alone"][f"ms_{m}"] - floor for s in sources)
        additivity[m] = {"sum_alone_minus_floor": parts, "all_minus_floor": total,
                         "ratio": parts / total if total > 0 else float("nan")}
        parts, total = sum(by[f"{s} alone"][f"paired_ms_{m}"] for s in sources), by["all"][f"paired_ms_{m}"]
        paired_additivity[m] = {"sum_alone": parts, "all": total, "ratio": parts / total if total > 0 else float("nan")}
    unpaired_total = additivity["tre_centre_mm"]["all_minus_floor"]
    paired_total = by["all"]["paired_ms_tre_centre_mm"]
    for t in table:
        if np.isfinite(paired_total) and paired_total > 0:
            t["share"] = t["paired_ms_tre_centre_mm"] / paired_total
        elif t["cell"].endswith(" alone"):
            t["share"] = (t["ms_tre_centre_mm"] - by["none"]["ms_tre_centre_mm"]) / unpaired_total \
                if unpaired_total > 0 else float("nan")
        elif t["cell"].endswith(" off"):
            t["share"] = (by["all"]["ms_tre_centre_mm"] - t["ms_tre_centre_mm"]) / unpaired_total \
                if unpaired_total > 0 else float("nan")
        else:
            t["share"] = 1.0 if t["cell"] == "all" else 0.0
    return {"sources": sources, "rows": table, "additivity": additivity, "paired_additivity": paired_additivity}


def table_text(budget: dict) -> str:
    """The budget as a Markdown table, then the additivity checks (paired, then unpaired)."""
    lines = ["| cell | seeds | rotation RMS (deg) | translation RMS (mm) | TRE centre RMS (mm) | paired change of X "
             "rotation / translation / TRE centre, RMS | share of the TRE's paired variance |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for t in budget["rows"]:
        fail = f" ({t['n_failed']} failed)" if t["n_failed"] else ""
        paired = " / ".join(f"{np.sqrt(t[f'paired_ms_{m}']):.4f}" for m in BUDGET_METRICS)
        lines.append(f"| {t['cell']} | {t['n']}{fail} | {t['rms_rotation_error_deg']:.4f} | {t['rms_translation_error_mm']:.4f} "
                     f"| {t['rms_tre_centre_mm']:.4f} | {paired} | {100 * t['share']:.0f}% |")
    lines.append("")
    for m, a in budget.get("paired_additivity", {}).items():
        lines.append(f"additivity ({m}, paired, mean squares): sum over sources alone of |alone - none|^2 = "
                     f"{a['sum_alone']:.4g}, |all - none|^2 = {a['all']:.4g}, ratio {a['ratio']:.3f}")
    for m, a in budget["additivity"].items():
        lines.append(f"additivity ({m}, unpaired, mean squares): sum over sources alone of (alone - none) = "
                     f"{a['sum_alone_minus_floor']:.4g}, all - none = {a['all_minus_floor']:.4g}, ratio {a['ratio']:.3f}")
    return "\n".join(lines) + "\n"


def budget_figure(path, budget: dict) -> None:
    """Bar chart (PNG): the RMS of each metric per cell (black: all and none, red: alone, blue: off; dashed: the
    floor)."""
    from .report import _plt, _save

    plt = _plt()
    rows = budget["rows"]
    labels = [t["cell"] for t in rows]
    colours = ["k" if t["cell"] in ("all", "none") else ("tab:red" if t["cell"].endswith("alone") else "tab:blue")
               for t in rows]
    titles = ("X rotation error RMS (deg)", "X translation error RMS (mm)", "TRE at the image centre RMS (mm)")
    fig, axes = plt.subplots(1, 3, figsize=(14, 0.35 * len(rows) + 1.8), sharey=True, constrained_layout=True)
    for ax, m, title in zip(axes, BUDGET_METRICS, titles):
        ax.barh(range(len(rows)), [t[f"rms_{m}"] for t in rows], color=colours)
        ax.axvline(rows[1][f"rms_{m}"], color="grey", ls="--", lw=1)  # the floor (none)
        ax.set(title=title)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(rows)), labels)
    axes[0].invert_yaxis()
    ratio = budget.get("paired_additivity", {}).get("tre_centre_mm", {}).get("ratio", float("nan"))
    kind = "paired"
    if not np.isfinite(ratio):
        ratio, kind = budget["additivity"]["tre_centre_mm"]["ratio"], "unpaired"
    fig.suptitle(f"error budget: red = the source alone (with the floor), blue = all but the source; "
                 f"additivity ratio (TRE^2, {kind}) {ratio:.2f}")
    _save(fig, Path(path))


def write_budget(out, rows: list[dict], sources: list[str], meta: dict) -> dict:
    """budget.json (table, additivity, run metadata), budget.csv (the table), budget.md, budget.png and report.html
    in ``out``, each written atomically; returns the budget."""
    import csv

    from mapcal.fileio import atomic_write_json, atomic_write_text

    out = Path(out)
    budget = {"format": "mapcal.budget/1", **budget_table(rows, sources), "meta": meta}
    atomic_write_json(out / "budget.json", budget)
    buf = io.StringIO()
    fields = ("cell", "on", "n", "n_failed", *(f"rms_{m}" for m in BUDGET_METRICS),
              *(f"paired_ms_{m}" for m in BUDGET_METRICS), "n_paired", "share")
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    writer.writerows({**t, "on": " ".join(t["on"])} for t in budget["rows"])
    atomic_write_text(out / "budget.csv", buf.getvalue())
    text = table_text(budget)
    atomic_write_text(out / "budget.md", text)
    budget_figure(out / "budget.png", budget)
    import html

    atomic_write_text(out / "report.html", "<!doctype html><meta charset='utf-8'><title>mapcal error budget</title>"
                      f"<h1>Error budget</h1><p>{html.escape(meta.get('command', ''))}: {html.escape(meta.get('what', ''))}</p>"
                      f"<img src='budget.png' style='max-width:100%'><pre>{html.escape(text)}</pre>\n")
    return budget
