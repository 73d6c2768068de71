"""``mapcal budget``: the error budget (mapcal.study.budget) through the study's runner, on local processes or Dask."""

from __future__ import annotations

import os
from pathlib import Path

from mapcal.errors import InputError


def _check(args) -> None:
    if args.seeds < 1:
        raise InputError(f"--seeds must be at least 1 (got {args.seeds})")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1 (got {args.workers})")
    if not 2 <= args.steps <= 9:
        raise InputError(f"--steps must be 2 to 9 (got {args.steps})")
    if args.scheduler and args.workers is not None:
        raise InputError("give either --workers (local processes) or --scheduler (a Dask cluster), not both")


def budget_command(args) -> int:
    from mapcal.cli.run import DEFAULT_SIM_CONFIG
    from mapcal.config import load_config
    from mapcal.study.budget import BUDGET_COLUMNS, budget_config, build_budget_specs, choose_sources, table_text, write_budget

    _check(args)
    path = args.config or (DEFAULT_SIM_CONFIG if DEFAULT_SIM_CONFIG.is_file() else None)
    config = load_config(path)
    if config.backend.arm != "sim" or config.backend.receiver != "sim":
        raise InputError(f"{path}: the budget rehearses in simulation; backend.arm and backend.receiver must be 'sim'")
    sources = choose_sources(config, args.sources)
    config = budget_config(config, args.protocol, args.steps)
    specs = build_budget_specs(config, sources, args.seeds, args.seed)
    out = Path(args.out or "budget-out")
    if args.overwrite:
        for name in ("study.json", "trials.csv"):
            (out / name).unlink(missing_ok=True)
    from mapcal.cli.study import run_timed

    rows, where, load0, wall = run_timed(args, specs, out, columns=BUDGET_COLUMNS)
    proto = config.protocol
    what = (f"{len(specs)} rehearsals: {len(specs) // args.seeds} cells x {args.seeds} seeds ({args.seed}..{args.seed + args.seeds - 1}), "
            f"protocol {proto.mode}" + (f" {proto.steps}^3 orientations x {proto.n_points} points" if proto.mode == "grid" else ""))
    meta = {"command": "mapcal budget " + " ".join(_given(args)), "what": what, "config": str(path), "wall_s": wall,
            "executor": where, "load": f"{load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the end",
            "cpu_count": os.cpu_count()}
    budget = write_budget(out, rows, sources, meta)
    print(table_text(budget), end="")
    print(f"{what} in {wall:.1f} s on {where} -> {out / 'budget.json'}, budget.csv, budget.png, report.html")
    return 0


def _given(args) -> list[str]:
    """The options as given (those away from their defaults)."""
    parts = []
    for flag, value, default in (("--config", args.config, None), ("--seeds", args.seeds, 3), ("--seed", args.seed, 0),
                                 ("--protocol", args.protocol, "grid"), ("--steps", args.steps, 3),
                                 ("--sources", args.sources, None), ("--workers", args.workers, None),
                                 ("--scheduler", args.scheduler, None), ("--out", args.out, None)):
        if value != default:
            parts.append(f"{flag} {value}")
    return parts
