"""Sweeps: the trial specs of each study, and ``run_study``, which maps trials through any
``concurrent.futures.Executor`` and keeps ``trials.csv`` (every row of every finished trial, sorted by trial key,
rewritten atomically as trials finish) so that an interrupted sweep resumes where it stopped."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import time
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from pathlib import Path

from mapcal.config import Config
from mapcal.errors import InputError
from mapcal.fileio import atomic_write_json, atomic_write_text

from .dispatch import trial
from .trials import METRICS, SWEEPS

KEY_COLUMNS = ("study", "cell_id", "repeat", "seed")
PARAM_COLUMNS = ("distribution", "array", "n_points", "scale", "phantom_mm", "seg_mm", "oop_mm", "snr_db")
CSV_COLUMNS = (*KEY_COLUMNS, *PARAM_COLUMNS, "method", "ok", *METRICS, "n_rows", "n_3d_rows",
               "segmentation_rms_mm", "error")
FLUSH_S = 2.0  # rewrite trials.csv at most this often while trials finish


# ------------------------------------------------------------------------------------------------ specs
def build_specs(config: Config, *, mode: str = "geometric", quick: bool = False, repeats: int | None = None,
                seed: int = 0, sweeps=None) -> list[dict]:
    """Trial specs (plain dicts, picklable) for ``mode`` "geometric" (fig7, fig8, table1) or "acoustic".
    ``repeats`` overrides the config's (``quick``: ``quick_repeats``, the coarse Fig 7 grid, one acoustic draw)."""
    cfg = config.study
    if mode not in ("geometric", "acoustic"):
        raise InputError(f"--mode must be 'geometric' or 'acoustic', not {mode!r}")
    chosen = sweeps or (("fig7", "fig8", "table1") if mode == "geometric" else ("acoustic",))
    if repeats is None:
        repeats = (1 if quick else cfg.acoustic_repeats) if mode == "acoustic" else (cfg.quick_repeats if quick else cfg.repeats)
    base = {"seed": int(seed), "config": cfg.model_dump(mode="json")}
    fig7_errors = cfg.quick_fig7_errors_mm if quick else cfg.fig7_errors_mm
    # the distribution is the outermost dimension; cells without segmentation error (where it does not matter) are
    # run once, under the first distribution
    first = cfg.segmentation_distribution[0]
    cells: dict[str, list[dict]] = {
        "fig7": [{"distribution": d, "seg_mm": s, "oop_mm": o} for d in cfg.segmentation_distribution
                 for s in fig7_errors for o in fig7_errors if d == first or s > 0],
        "fig8": [{"distribution": d, "n_points": n, "scale": sc, "phantom_mm": cfg.spacing_mm * sc,
                  "seg_mm": e if kind == "seg" else 0.0, "oop_mm": e if kind == "oop" else 0.0}
                 for d in cfg.segmentation_distribution for kind in ("seg", "oop") for e in cfg.fig8_errors_mm
                 for n in cfg.fig8_points for sc in cfg.fig8_scales if d == first or (kind == "seg" and e > 0)],
        "table1": [{"distribution": "normal", "phantom_mm": cfg.table1_spacing_mm, "seg_mm": cfg.table1_noise_mm,
                    "oop_mm": cfg.table1_midplane_mm}],
        "acoustic": [{"array": a, "snr_db": snr} for a in cfg.acoustic_arrays for snr in cfg.acoustic_snr_db],
    }
    specs = []
    for name in chosen:
        if name not in SWEEPS:
            raise InputError(f"unknown sweep {name!r}; choose from {', '.join(SWEEPS)}")
        extra = {"full_config": config.model_dump(mode="json")} if name == "acoustic" else {}
        for cell_id, cell in enumerate(cells[name]):
            specs += [{"study": name, "cell_id": cell_id, "repeat": r, **cell, **base, **extra} for r in range(repeats)]
    return specs


def spec_key(spec_or_row: dict) -> tuple[int, int, int, int]:
    """Sort key of a trial (or of one of its CSV rows): sweep, cell, repeat, seed."""
    return (SWEEPS.index(spec_or_row["study"]), int(spec_or_row["cell_id"]), int(spec_or_row["repeat"]),
            int(spec_or_row["seed"]))


def fingerprint(specs: list[dict]) -> str:
    """A hash of every spec: a resumed sweep must be the same sweep."""
    return hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------- CSV
def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return format(value, ".10g")
    return str(value)


def format_rows(rows: list[dict], columns=CSV_COLUMNS) -> list[dict]:
    """Rows as CSV cells (strings), every column present."""
    return [{c: _cell(r.get(c)) for c in columns} for r in rows]


def csv_text(rows_by_key: dict, columns=CSV_COLUMNS) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for key in sorted(rows_by_key):
        writer.writerows(rows_by_key[key])
    return out.getvalue()


def read_trials_csv(path) -> list[dict]:
    """trials.csv as a list of rows (dicts of strings)."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# ------------------------------------------------------------------------------------------------- runner
def _limit_worker_blas() -> None:  # ProcessPoolExecutor initializer (module level: picklable)
    from .dispatch import _single_threaded_blas

    _single_threaded_blas()


def default_executor(workers: int | None = None) -> Executor:
    """Worker processes (forkserver: no fork of a process that has threads), one BLAS thread each."""
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["mapcal.study.dispatch"])
    return ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1, mp_context=ctx, initializer=_limit_worker_blas)


def run_study(specs: list[dict], executor: Executor | None = None, *, out_dir=None, workers: int | None = None,
              progress: bool = True, columns=CSV_COLUMNS) -> list[dict]:
    """Run every spec through ``executor`` (default: ``default_executor(workers)``, shut down afterwards) and
    return all rows (dicts of CSV strings) sorted by trial key. With ``out_dir``: trials.csv is rewritten
    atomically as trials finish, and trials already in a trials.csv of the same sweep (study.json's
    fingerprint) are not run again. ``columns``: those of trials.csv (the error budget has its own)."""
    out = Path(out_dir) if out_dir is not None else None
    done: dict[tuple, list[dict]] = {}
    if out is not None:
        done = _resume(out, specs, columns)
    todo = [s for s in specs if spec_key(s) not in done]
    own = executor is None
    executor = executor or default_executor(workers)
    last = time.monotonic()
    try:
        futures = [executor.submit(trial, s) for s in todo]
        bar = _progress(len(specs), len(specs) - len(todo), progress)
        try:
            for fut in as_completed(futures):
                result = fut.result()
                done[tuple(result["key"])] = format_rows(result["rows"], columns)
                bar.update(1)
                if out is not None and time.monotonic() - last > FLUSH_S:
                    atomic_write_text(out / "trials.csv", csv_text(done, columns))
                    last = time.monotonic()
        finally:
            bar.close()
            if out is not None:
                atomic_write_text(out / "trials.csv", csv_text(done, columns))  # everything finished so far is kept
            for fut in futures:
                fut.cancel()
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    return [row for key in sorted(done) for row in done[key]]


def _resume(out: Path, specs: list[dict], columns=CSV_COLUMNS) -> dict:
    """Rows of trials already done in ``out`` for this very sweep; writes study.json for a new one."""
    out.mkdir(parents=True, exist_ok=True)
    meta, csv_path = out / "study.json", out / "trials.csv"
    fp = fingerprint(specs)
    if meta.is_file() and csv_path.is_file():
        old = json.loads(meta.read_text(encoding="utf-8"))
        if old.get("fingerprint") == fp:
            wanted = {spec_key(s) for s in specs}
            done: dict[tuple, list[dict]] = {}
            for row in read_trials_csv(csv_path):
                key = spec_key(row)
                if key in wanted:
                    done.setdefault(key, []).append({c: row.get(c, "") for c in columns})
            return done
        raise InputError(f"{str(out)!r} holds a study with other settings (fingerprint {old.get('fingerprint')}, "
                         f"this one {fp}); give another --out or add --overwrite")
    atomic_write_json(meta, {"format": "mapcal.study/1", "fingerprint": fp, "n_trials": len(specs)})
    return {}


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="trials", unit="trial", disable=not enabled, smoothing=0.05)
