"""The recording's files (run.rrd, run-resume-N.rrd), viewer addresses and the native viewer (``mapcal view``)."""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
from pathlib import Path

from mapcal.config import VIEWER_PORT, grpc_url
from mapcal.errors import InputError

_SEGMENT = re.compile(r"^run(?:-resume-(\d+))?\.rrd$")


def segment_files(run_dir) -> list[Path]:
    """The run's recording files in session order: run.rrd, run-resume-1.rrd, run-resume-2.rrd, ..."""
    found = []
    for p in Path(run_dir).iterdir():
        m = _SEGMENT.match(p.name)
        if m and p.is_file():
            found.append((int(m.group(1) or 0), p))
    return [p for _, p in sorted(found)]


def next_segment(run_dir) -> Path:
    """The file the next session writes: run.rrd for the first, else run-resume-N.rrd (N one past the last)."""
    files = segment_files(run_dir)
    if not files:
        return Path(run_dir) / "run.rrd"
    last = _SEGMENT.match(files[-1].name).group(1)
    return Path(run_dir) / f"run-resume-{int(last or 0) + 1}.rrd"


def viewer_executable() -> str | None:
    """Path of the rerun viewer binary that ships with rerun-sdk (or one on PATH), or None."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def has_display() -> bool:
    """Whether a native viewer window can open here (Linux needs X11 or Wayland)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def viewer_command(files, *, port: int | None = None) -> list[str]:
    """The command that opens a native viewer on ``files`` (its own server bound to 127.0.0.1). InputError
    when there is no viewer binary."""
    exe = viewer_executable()
    if exe is None:
        raise InputError("no rerun viewer found (the `rerun` binary ships with rerun-sdk: pip install rerun-sdk)")
    cmd = [exe, "--bind", "127.0.0.1"]
    if port is not None:
        cmd += ["--port", str(port)]
    return cmd + [str(f) for f in files]


def require_display(what: str) -> None:
    if not has_display():
        raise InputError(f"{what} needs a display, and there is none here (DISPLAY and WAYLAND_DISPLAY are unset); "
                         "open the run's .rrd files on a machine with one (mapcal view RUN_DIR), or stream to a "
                         "viewer there with --connect HOST:PORT")


def _host_port(url: str) -> tuple[str, int]:
    host, port = re.fullmatch(r"rerun(?:\+https?)?://(.+):(\d+)/proxy", url).groups()
    return host.strip("[]"), int(port)


def listening(host: str, port: int, timeout_s: float = 0.5) -> bool:
    """Whether something accepts TCP connections at host:port."""
    import socket

    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def check_live_options(config, spawn: bool | None, connect: str | None) -> None:
    """InputError for live-viewer options that cannot work: --spawn without a display, a bad --connect address
    or no viewer listening there, either with the recording switched off."""
    spawn = config.recording.spawn if spawn is None else spawn
    connect = config.recording.connect if connect is None else connect
    if (spawn or connect) and not config.recording.enabled:
        raise InputError("--spawn/--connect stream the recording, but it is switched off (recording.enabled = false "
                         "or --no-recording)")
    if connect:
        try:
            host, port = _host_port(grpc_url(connect))
        except ValueError as exc:
            raise InputError(f"--connect: {exc}") from None
        if not listening(host, port):
            raise InputError(f"--connect: no rerun viewer listens at {host}:{port}; start one there (rerun --bind "
                             f"127.0.0.1 --port {port}) or leave out --connect")
    if spawn and not listening("127.0.0.1", VIEWER_PORT):
        require_display("--spawn")


def spawn_viewer(port: int = VIEWER_PORT, timeout_s: float = 10.0) -> str:
    """Start a native viewer listening on 127.0.0.1:``port`` (unless one already listens there) and return its
    gRPC URL. InputError when there is no display or no viewer binary."""
    import subprocess

    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if listening("127.0.0.1", port):
        return url
    require_display("--spawn")
    cmd = viewer_command([], port=port) + ["--expect-data-soon"]
    subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if listening("127.0.0.1", port, 0.2):
            return url
        time.sleep(0.1)
    raise InputError(f"the rerun viewer did not start listening on 127.0.0.1:{port} within {timeout_s:.0f} s")
