"""The run report, ``report.html``: one self-contained page (figures embedded as PNG) that a researcher reads at
a glance. The calibration X with its uncertainty, a table of accuracy and precision like the paper's Table 1,
the residuals, the pose set, the midplane searches, the protocol (usable fraction; an adaptive run's stop
reason, local searches and convergence) and, in simulation, a rendered frame of the rig.

Evaluation code writes it (``mapcal.protocol.evaluation.report_run``; ``mapcal report RUN_DIR`` regenerates it); it may
read the run's truth record, which only the simulation has.
"""

from __future__ import annotations

import base64
import html
import io

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.calibration.handeye import METHODS as HANDEYE_METHODS
from mapcal.fileio import atomic_write_text
from mapcal.outputs.estimates import STOP_TEXT, Estimates, read_estimates, truth_errors
from mapcal.acoustics.segmentation import pulse_check

LABELS = {"ml": "joint ML (mapcal default)", "paper": "AX=XB, the paper's pipeline", "bxp": "BXp, largest image spread",
          "base-aligned": "base-aligned closed form"}


def label(name: str) -> str:
    if name.startswith("bxp[") and name.endswith("]"):
        return f"BXp, point #{int(name[4:-1]) + 1}"
    return LABELS.get(name, f"AX=XB {name}" if name in HANDEYE_METHODS else name)


def matrix_sd(image_to_tcp: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """(4, 4) first-order SD of every entry of X from the (6, 6) covariance of [rotation vector (rad, left
    perturbation R <- exp(d) R), translation (mm)]: dR = [d]x R, dt = tau. Zero in the last row."""
    R, cov = np.asarray(image_to_tcp)[:3, :3], np.asarray(covariance)
    basis = np.array([np.cross(np.eye(3)[k], R.T).T for k in range(3)])  # d R / d d_k = [e_k]x R, (3, 3, 3)
    sd = np.zeros((4, 4))
    sd[:3, :3] = np.sqrt(np.maximum(np.einsum("kij,kl,lij->ij", basis, cov[:3, :3], basis), 0))
    sd[:3, 3] = np.sqrt(np.maximum(np.diag(cov)[3:], 0))
    return sd


def table1_rows(summary: dict) -> list[dict]:
    """The held-out evaluation as rows (Table 1 of the paper): method, internal and external precision (eq. 17)
    and, in simulation, internal and external accuracy (eq. 16), mm; errors where a method failed."""
    rows = []
    methods = summary["holdout"]["methods"]
    for name, entry in methods.items():
        if name == "bxp" and any(k.startswith("bxp[") for k in methods):
            continue  # the same as its bxp[k] row of the point with the largest spread
        row = {"method": name, "label": label(name), "error": entry.get("error"), "refused": bool(entry.get("refused"))}
        for key in ("internal_precision_mm", "precision_mm", "internal_accuracy_mm", "accuracy_mm",
                    "n_internal_points", "n_points"):
            row[key] = entry.get(key)
        rows.append(row)
    return rows


def outcome(entry: dict) -> str:
    """What a method without a result says: "no result: <reason>" for an observability refusal, else "failed: ..."."""
    return f"{'no result' if entry.get('refused') else 'failed'}: {entry['error']}"


def _num(v, digits: int = 3) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def summary_markdown(summary: dict, result) -> str:
    """Markdown for the recording's results panel: X, its SDs, and the Table-1 rows."""
    X = result.image_to_tcp
    lines = [f"## Calibration ({label(result.method)})", "", "X = image_to_tcp (mm):", "", "```"]
    lines += ["  ".join(f"{v:10.4f}" for v in row) for row in X]
    lines += ["```", ""]
    if result.covariance is not None:
        sd = np.sqrt(np.diag(result.covariance))
        lines.append(f"SD rotation (deg, TCP x y z): {', '.join(f'{v:.3f}' for v in np.degrees(sd[:3]))}  ")
        lines.append(f"SD translation (mm): {', '.join(f'{v:.3f}' for v in sd[3:])}  ")
    lines.append(f"residual RMS {result.residual_rms_mm:.3f} mm, {result.n_acquisitions} acquisitions, "
                 f"{result.n_poses} poses" + (f", {len(result.excluded)} excluded as gross errors" if result.excluded else ""))
    lines += ["", "| method | internal precision | external precision | internal accuracy | external accuracy |",
              "|---|---|---|---|---|"]
    for r in table1_rows(summary):
        if r["error"]:
            lines.append(f"| {r['label']} | {'no result' if r['refused'] else 'failed'} | | | |")
        else:
            lines.append(f"| {r['label']} | {_num(r['internal_precision_mm'])} | {_num(r['precision_mm'])} | "
                         f"{_num(r['internal_accuracy_mm'])} | {_num(r['accuracy_mm'])} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ figures
def _png(fig) -> bytes:  # the figures have fixed margins: constrained layout was half of their time
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pose_figure(obs) -> bytes:
    """PNG of the pose set: TCP positions (mm, Base, about their mean) with each pose's tool z axis, and the
    orientations as rotation vectors relative to the mean orientation (deg), coloured by pose group."""
    plt = _pyplot()
    pose = np.asarray(obs.tcp_pose)
    groups = np.asarray(obs.pose)
    pos = (pose[:, :3] - pose[:, :3].mean(axis=0)) * 1e3
    rot = Rotation.from_rotvec(pose[:, 3:])
    rel = np.degrees((rot.mean().inv() * rot).as_rotvec())
    fig = plt.figure(figsize=(11, 4.8))
    fig.subplots_adjust(left=0.0, right=0.97, bottom=0.04, top=0.92, wspace=0.08)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    z = rot.apply([0.0, 0.0, 1.0]) * 4.0
    ax.scatter(*pos.T, c=groups, cmap="viridis", s=6)
    ax.quiver(*pos.T, *z.T, length=1.0, linewidth=0.4, color="0.4")
    ax.set(title="TCP positions and tool z axes (mm, Base, about the mean)", xlabel="x", ylabel="y", zlabel="z")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    ax.scatter(*rel.T, c=groups, cmap="viridis", s=10)
    ax.set(title="orientations: rotation vector from the mean (deg)", xlabel="rx", ylabel="ry", zlabel="rz")
    return _png(fig)


def midplane_figure(midplane: dict, extra_lateral_mm=()) -> bytes:
    """PNG of every midplane search: received amplitude against elevational offset (mm), and the fitted peak.
    ``extra_lateral_mm``: the lateral offsets of the extra searches (config ``midplane.extra_lateral_mm``)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6), gridspec_kw=dict(left=0.13, right=0.97, bottom=0.15, top=0.91))
    extra = midplane.get("extra", [])
    names = ([f"{v:+g} mm lateral" for v in extra_lateral_mm] if len(extra_lateral_mm) == len(extra)
             else [f"extra search {i + 1}" for i in range(len(extra))])
    searches = [("reference", midplane)] + list(zip(names, extra))
    for name, rec in searches:
        off, amp = np.asarray(rec["offsets_mm"], float), np.asarray(rec["amplitudes"], float)
        order = np.argsort(off)
        line, = ax.plot(off[order], amp[order], ".-", ms=4, label=name)
        if rec.get("ok"):
            ax.axvline(rec["offset_mm"], color=line.get_color(), lw=0.8, ls="--")
    ax.set(xlabel="elevational offset from the search start (mm)", ylabel="amplitude (receiver units)",
           title="midplane searches (dashed: fitted midplane)")
    ax.legend(fontsize=8)
    return _png(fig)


def convergence_figure(est: Estimates, truth: dict | None = None) -> bytes:
    """PNG: X's SD in the worst direction (rotation deg, translation mm) after each refit against the acquisitions
    so far and against the predicted real-arm time so far (log scale), the targets as dashed lines and, with a
    truth record, the estimates' errors against the true X."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharey="row",
                             gridspec_kw=dict(left=0.09, right=0.98, bottom=0.09, top=0.91, wspace=0.06, hspace=0.32))
    err = truth_errors(est, truth)
    xs = (("n_acquisitions", "acquisitions so far"), ("predicted_time_s", "predicted real-arm time so far (s)"))
    rows = (("sd_rotation_deg", "rotation (°)", est.target_sd_deg, 0),
            ("sd_translation_mm", "translation (mm)", est.target_sd_mm, 1))
    for r, (key, name, target, k) in enumerate(rows):
        for c, (xkey, xlabel) in enumerate(xs):
            ax = axes[r, c]
            x, sd = est.column(xkey), est.column(key)
            floor = min(target, float(np.min(sd[sd > 0], initial=target))) / 30  # an error of 0 drawn at the floor
            ax.plot(x, np.maximum(sd, floor), ".-", label="predicted SD (worst direction)")
            if err is not None:
                ax.plot(x, np.maximum(err[k], floor), "x:", color="C3", label="error against truth")
            ax.axhline(target, color="0.3", ls="--", lw=1, label=f"target {target:g}")
            ax.set_yscale("log")
            ax.set(xlabel=xlabel, ylabel=name if c == 0 else None)
            ax.grid(True, which="both", lw=0.3)
            if r == 0 and c == 0:
                ax.legend(fontsize=8)
    fig.suptitle("Convergence of the online estimate of X")
    return _png(fig)


# ---------------------------------------------------------------------------------------------------- HTML
_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1150px;color:#222}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
th{background:#eee}td.l,th.l{text-align:left}pre{background:#f6f6f6;padding:0.6em}
img{max-width:100%;border:1px solid #ddd;margin:4px 0}.note{color:#666;font-size:90%}
"""


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    th = "".join(f'<th class="l">{html.escape(h)}</th>' if i < left else f"<th>{html.escape(h)}</th>"
                 for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>" for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def protocol_html(acquisitions, estimates) -> str:
    """The protocol section: the usable fraction (acquisitions that found the element / all, every mode) and, for
    an adaptive run (``estimates``: mapcal.outputs.estimates.Estimates), the stop reason, the last estimate's SD
    against the target and the local searches."""
    n = len(acquisitions)
    found = sum(1 for a in acquisitions if a.ok)
    frac = f" ({100 * found / n:.1f} %)" if n else ""
    mode = "adaptive" if estimates is not None else "grid"
    parts = ["<h2>Protocol</h2>", f"<p>Mode {mode}. Usable fraction: {found} of {n} acquisitions found the element"
             f"{frac}.</p>"]
    if estimates is None:
        return "".join(parts)
    parts.append(f"<p>Stop reason: {html.escape(str(estimates.stop_reason))} — "
                 f"{html.escape(STOP_TEXT[estimates.stop_reason])}. Targets: {estimates.target_sd_deg:g}° and "
                 f"{estimates.target_sd_mm:g} mm (SD in the worst direction).</p>")
    if estimates.entries:
        last = estimates.entries[-1]
        parts.append(f"<p>{len(estimates.entries)} online estimates; the last, after group {last['group']} and "
                     f"{last['n_acquisitions']} acquisitions ({last['n_found']} found the element), has SD "
                     f"{last['sd_rotation_deg']:.4f}° and {last['sd_translation_mm']:.4f} mm; predicted real-arm time "
                     f"{last['predicted_time_s']:.1f} s.</p>")
    events = estimates.events
    n_found = sum(1 for e in events if e["found"])
    parts.append(f"<p>Local searches (a group whose first acquisition missed): {len(events)}, {n_found} found the "
                 "element.</p>")
    if events:
        parts.append(_table(["group", "found", "offsets (mm)"], [
            [str(e["group"]), "yes" if e["found"] else "no", ", ".join(f"{v:+.2f}" for v in e["offsets_mm"])]
            for e in events]))
    return "".join(parts)


def render_html(run, config, obs, summary: dict, figures: list[tuple[str, bytes]], notes: list[str],
                protocol: str = "") -> str:
    """The report page (str); ``protocol``: the protocol section's HTML (:func:`protocol_html`)."""
    result = summary["results"][summary["default"]]
    X = result.image_to_tcp
    sim = run.truth is not None
    status = run.status() or {}
    info = run.run
    parts = [f"<h1>mapcal run {html.escape(run.path.name)}</h1>",
             f"<p>backend {html.escape(str(info.get('backend')))}, seed {info.get('seed')}, created "
             f"{html.escape(str(info.get('created')))}, status {html.escape(str(status.get('status')))}; "
             f"{status.get('n_completed')} of {info.get('n_planned')} acquisitions recorded, {len(obs)} observation rows "
             f"(with the midplane rows) in {len(obs.group_ids())} pose groups.</p>", protocol]

    parts.append(f"<h2>Calibration X = image_to_tcp ({html.escape(label(result.method))})</h2>")
    if result.covariance is not None:
        sd = matrix_sd(X, result.covariance)
        cells = [[f"{X[i, j]:.5f} ± {sd[i, j]:.5f}" if i < 3 else f"{X[i, j]:.0f}" for j in range(4)] for i in range(4)]
        s = np.sqrt(np.diag(result.covariance))
        unc = (f"<p>One standard deviation, from the fit's covariance (scaled by the reduced χ²): rotation "
               f"{', '.join(f'{v:.3f}' for v in np.degrees(s[:3]))}° about TCP x, y, z; translation "
               f"{', '.join(f'{v:.3f}' for v in s[3:])} mm. Entries of R ± their first-order SD; translation in mm.</p>")
    else:
        cells = [[f"{v:.5f}" for v in row] for row in X]
        unc = "<p class='note'>This method gives no covariance.</p>"
    parts.append(_table(["", "x", "y", "z", "t (mm)"], [[r] + c for r, c in zip(["r1", "r2", "r3", ""], cells)]))
    parts.append(unc)
    parts.append(f"<p>Element in Base: {', '.join(f'{v:.3f}' for v in result.element_in_base_mm)} mm; residual RMS "
                 f"{result.residual_rms_mm:.3f} mm over {result.n_acquisitions} rows, {result.n_poses} poses.</p>")
    if result.inlier is not None:  # the gross-error screen (mapcal.calibration.outliers, docs/estimators.md)
        parts.append(f"<p>Gross-error screen: {len(result.excluded)} of {len(result.inlier)} acquisitions excluded "
                     "before the fit (their localisation is inconsistent with the rigid phantom the others agree on, "
                     "e.g. a later arrival picked instead of the direct wave).</p>")
        if result.excluded:
            parts.append(_table(["pose", "point", "residual (mm)", "χ² / dof", "reason"], [
                [str(e["pose"]), str(e["point"]), f"{e['residual_norm_mm']:.2f}", f"{e['statistic']:.3g} / {e['dof']}",
                 html.escape(e["reason"])] for e in result.excluded]))

    hold = summary["holdout"]
    parts.append("<h2>Accuracy and precision (as the paper's Table 1)</h2>")
    parts.append(f"<p>Each method calibrated on {len(hold['calibration_poses'])} pose groups and evaluated on the "
                 f"other {len(hold['evaluation_poses'])}. Precision (eq. 17): spread of B·X·p in Base; accuracy "
                 "(eq. 16): distance of its mean from the element's true position (simulation only). Internal: the "
                 "rows the method calibrated from (for BXp, that point's rows); external: the held-out poses.</p>")
    header = ["calibration", "internal precision (mm)", "external precision (mm)"]
    if sim:
        header += ["internal accuracy (mm)", "external accuracy (mm)"]
    header += ["3-D points (internal / external)"]
    rows = []
    for r in table1_rows(summary):
        if r["error"]:
            rows.append([html.escape(r["label"]), html.escape(outcome(r))] + [""] * (len(header) - 2))
            continue
        row = [html.escape(r["label"]), _num(r["internal_precision_mm"]), _num(r["precision_mm"])]
        if sim:
            row += [_num(r["internal_accuracy_mm"]), _num(r["accuracy_mm"])]
        rows.append(row + [f"{r['n_internal_points']} / {r['n_points']}"])
    parts.append(_table(header, rows))

    parts.append("<h2>Every estimator on all poses</h2>")
    header = ["method", "residual RMS (mm)"] + (["rotation error (°)", "translation error (mm)", "TRE centre (mm)"] if sim else [])
    rows = []
    for name, entry in summary["methods"].items():
        if "error" in entry:
            rows.append([html.escape(label(name)), html.escape(outcome(entry))] + [""] * (len(header) - 2))
            continue
        row = [html.escape(label(name)), _num(entry["residual_rms_mm"])]
        if sim and "rotation_error_deg" in entry:
            row += [_num(entry["rotation_error_deg"]), _num(entry["translation_error_mm"]), _num(entry["tre_mm"]["centre"])]
        rows.append(row)
    parts.append(_table(header, rows))
    if sim:
        from mapcal.calibration.geometry import transform_error

        rot, t = transform_error(np.asarray(run.truth["cad_image_to_tcp"]), np.asarray(run.truth["image_to_tcp"]))
        parts.append(f"<p class='note'>Simulation: the CAD pose the pipeline starts from is off by {rot:.2f}° and "
                     f"{t:.2f} mm.</p>")

    for title, png in figures:
        parts.append(f"<h2>{html.escape(title)}</h2>{_img(png, title)}")
    for note in notes:
        parts.append(f"<p class='note'>{html.escape(note)}</p>")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>mapcal {html.escape(run.path.name)}</title>"
            f"<style>{_STYLE}</style></head><body>{''.join(parts)}</body></html>\n")


def write_report(run, config, obs, summary: dict, *, rig_frames=None) -> None:
    """Write ``report.html`` into the run directory (atomically). Figures: residuals.png (written before),
    the convergence of an adaptive run's online estimate (estimates.json), the pose set, the midplane searches,
    and the rig's own pictures, ``rig_frames(run, config) -> [(camera, png)]`` (the simulated rig renders itself;
    skipped with a note if offscreen rendering is not available). InputError for a bad estimates.json."""
    figures, notes = [], []
    estimates = read_estimates(run.path)
    acqs = run.acquisitions(rf=False)
    warning = pulse_check.run_warning([a.quality for a in acqs], [a.ok for a in acqs])
    if warning:
        notes.append(warning)
    residuals = run.path / "residuals.png"
    if residuals.is_file():
        figures.append(("Residuals of the default method, per acquisition", residuals.read_bytes()))
    if estimates is not None and estimates.entries:
        figures.append(("Convergence of the online estimate of X", convergence_figure(estimates, run.truth)))
    figures.append(("The pose set", pose_figure(obs)))
    if (run.path / "midplane.json").is_file():
        figures.append(("Midplane searches", midplane_figure(run.read_json("midplane.json"),
                                                             config.midplane.extra_lateral_mm)))
    if rig_frames is not None and run.truth is not None and "mount_error" in run.truth \
            and (run.path / "midplane.json").is_file():
        try:
            for camera, png in rig_frames(run, config):
                figures.append((f"The simulated rig at the midplane pose (camera {camera!r})", png))
        except Exception as exc:  # no offscreen GL here: the rest of the report still stands
            notes.append(f"no rendered frame of the rig: {type(exc).__name__}: {exc}")
    atomic_write_text(run.path / "report.html", render_html(run, config, obs, summary, figures, notes,
                                                            protocol_html(acqs, estimates)))
