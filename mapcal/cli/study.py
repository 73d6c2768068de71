"""``mapcal study``: build the sweep, pick the executor (processes, or a Dask cluster), run, write the outputs."""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

from mapcal.errors import InputError
from mapcal.fileio import atomic_write_json

from mapcal.study.runner import build_specs, run_study

SCHEDULER = re.compile(r"^(tcp|tls|inproc|ucx)://[^\s/:]+(:\d{1,5})?$")


def dask_executor(address: str, timeout_s: float):
    """(executor, client) for a Dask scheduler at ``address`` (``tcp://host:port``); InputError if unreachable."""
    if not SCHEDULER.match(address):
        raise InputError(f"--scheduler {address!r} is not a Dask scheduler address; give tcp://HOST:PORT "
                         "(e.g. tcp://127.0.0.1:8786)")
    try:
        from distributed import Client
    except ImportError:
        raise InputError("--scheduler needs dask.distributed: pip install 'mapcal[study]'") from None
    try:
        client = Client(address, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler at {address} within {timeout_s:g} s "
                         f"({type(exc).__name__}); start one (dask scheduler) or check the address") from None
    return client.get_executor(), client


def run_timed(args, specs: list[dict], out: Path, columns=None) -> tuple[list[dict], str, float, float]:
    """Run ``specs`` through the study's runner on ``args.scheduler`` (Dask) or ``args.workers`` local processes,
    resumable in ``out``; (rows, where they ran, the load average at the start, wall time s)."""
    client = None
    if args.scheduler:
        executor, client = dask_executor(args.scheduler, args.scheduler_timeout)
        where = f"Dask scheduler {args.scheduler}"
    else:
        executor, where = None, f"{args.workers or os.cpu_count()} local worker process(es)"
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    try:
        options = {} if columns is None else {"columns": columns}
        rows = run_study(specs, executor, out_dir=out, workers=args.workers, progress=not args.quiet, **options)
    finally:
        if client is not None:
            executor.shutdown(wait=False)
            client.close()
    return rows, where, load0, time.perf_counter() - t0


def _check(args) -> None:
    if args.repeats is not None and args.repeats < 1:
        raise InputError(f"--repeats must be at least 1 (got {args.repeats})")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1 (got {args.workers})")
    if args.scheduler and args.workers is not None:
        raise InputError("give either --workers (local processes) or --scheduler (a Dask cluster), not both")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _command_line(args) -> str:
    """The command as given (the options that differ from their defaults)."""
    parts = ["mapcal study"] + (["--quick"] if args.quick else []) + ([f"--mode {args.mode}"] if args.mode != "geometric" else [])
    for flag, value in (("--repeats", args.repeats), ("--seed", args.seed or None), ("--workers", args.workers),
                        ("--scheduler", args.scheduler), ("--config", args.config), ("--out", args.out)):
        if value is not None:
            parts.append(f"{flag} {value}")
    return " ".join(parts)


def study_command(args) -> int:
    from mapcal.cli.run import DEFAULT_SIM_CONFIG
    from mapcal.config import load_config

    _check(args)
    path = args.config or (DEFAULT_SIM_CONFIG if DEFAULT_SIM_CONFIG.is_file() else None)
    config = load_config(path)
    specs = build_specs(config, mode=args.mode, quick=args.quick, repeats=args.repeats, seed=args.seed)
    out = Path(args.out or "study-out")
    if args.overwrite:
        for name in ("study.json", "trials.csv", "run.json"):
            (out / name).unlink(missing_ok=True)
    rows, where, load0, wall = run_timed(args, specs, out)
    previous = _read_json(out / "run.json")
    repeats = sorted({s["repeat"] for s in specs})
    meta = {"command": _command_line(args),
            "n_trials": len(specs), "seed": args.seed, "repeats": len(repeats), "wall_s": wall, "executor": where,
            "load": f"{load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the end", "mode": args.mode,
            "quick": bool(args.quick), "cpu_count": os.cpu_count(),
            "fingerprint": _read_json(out / "study.json").get("fingerprint")}
    if previous.get("fingerprint") == meta["fingerprint"]:  # a resumed sweep: the time of every session
        meta["wall_s_sessions"] = [*previous.get("wall_s_sessions", [previous.get("wall_s", 0.0)]), wall]
        meta["wall_s"] = float(sum(meta["wall_s_sessions"]))
        if wall < 0.05 * meta["wall_s"]:  # this session only re-wrote the outputs: report the one that ran
            meta.update({k: previous[k] for k in ("command", "executor", "load") if k in previous})
    from mapcal.study.report import write_outputs

    written = write_outputs(out, rows, config.study, meta)
    atomic_write_json(out / "run.json", meta)
    print(f"{len(specs)} trials ({len(rows)} rows) in {wall:.1f} s on {where} -> {out / 'trials.csv'}")
    for name, p in written.items():
        print(f"  {name}: {p}")
    return 0
