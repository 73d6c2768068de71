"""``mapcal report RUN_DIR``: calibrate and evaluate a run again and rewrite its report; of a budget folder
(``mapcal budget --out DIR``): its table, chart and report.html again from its trials.csv."""

from __future__ import annotations

from mapcal.cli.rig import rig_frames
from mapcal.cli.run import write_sequence
from mapcal.config import config_from_dict
from mapcal.protocol.dataset import RunDirectory
from mapcal.protocol.evaluation import report_run


def report_command(args) -> int:
    """``mapcal report RUN_DIR``: calibrate and evaluate a run again and rewrite its report.html (and
    calibration.json, evaluation.json, residuals.png, which come out the same, and run.mha)."""
    from pathlib import Path

    if (Path(args.run_dir) / "budget.json").is_file():
        return _budget_report(Path(args.run_dir))

    run = RunDirectory.open(args.run_dir)
    config = config_from_dict(run.config_json, f"{args.run_dir}/config.json")
    run.lock()
    report_run(run, config, rig_frames=rig_frames)
    write_sequence(run, config)
    print(f"wrote {run.path / 'report.html'}")
    return 0


def _budget_report(folder) -> int:
    """The budget's table, chart and report.html again from the trials its folder holds."""
    import json

    from mapcal.study.budget import write_budget
    from mapcal.study.runner import read_trials_csv

    budget = json.loads((folder / "budget.json").read_text(encoding="utf-8"))
    write_budget(folder, read_trials_csv(folder / "trials.csv"), budget["sources"], budget.get("meta", {}))
    print(f"wrote {folder / 'report.html'}")
    return 0
