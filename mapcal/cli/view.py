"""``mapcal view RUN_DIR``: open every recording of a run in one native rerun viewer."""

from __future__ import annotations

from pathlib import Path

from mapcal.errors import InputError
from mapcal.outputs.recording import require_display, segment_files, viewer_command


def view_command(args) -> int:
    """``mapcal view RUN_DIR``: open every recording of a run in one native viewer (``--print``: print the
    command instead)."""
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run directory {str(run_dir)!r} does not exist" if not run_dir.exists()
                         else f"{str(run_dir)!r} is not a directory; give the run directory")
    files = segment_files(run_dir)
    if not files:
        raise InputError(f"{str(run_dir)!r} has no rerun recording (run.rrd): it was run with "
                         "recording.enabled = false, is not a run directory, or was made by an older mapcal")
    cmd = viewer_command(files)
    if args.print:
        import shlex

        print(shlex.join(cmd))
        return 0
    require_display("mapcal view")
    import subprocess

    return subprocess.call(cmd)
