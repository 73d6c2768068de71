"""``mapcal report RUN_DIR``: calibrate and evaluate a run again and rewrite its report."""

from __future__ import annotations

from mapcal.cli.rig import rig_frames
from mapcal.cli.run import write_sequence
from mapcal.config import config_from_dict
from mapcal.protocol.dataset import RunDirectory
from mapcal.protocol.evaluation import report_run


def report_command(args) -> int:
    """``mapcal report RUN_DIR``: calibrate and evaluate a run again and rewrite its report.html (and
    calibration.json, evaluation.json, residuals.png, which come out the same, and run.mha)."""
    from mapcal.config import config_from_dict
    from mapcal.protocol.dataset import RunDirectory
    from mapcal.cli.rig import rig_frames
    from mapcal.protocol.evaluation import report_run

    run = RunDirectory.open(args.run_dir)
    config = config_from_dict(run.config_json, f"{args.run_dir}/config.json")
    run.lock()
    report_run(run, config, rig_frames=rig_frames)
    write_sequence(run, config)
    print(f"wrote {run.path / 'report.html'}")
    return 0
