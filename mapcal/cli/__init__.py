"""The ``mapcal`` command line: one module per command (rehearse and run: run.py, calibrate.py, ursim.py,
segment.py, study.py, budget.py, view.py, report.py, export.py); this module parses and dispatches. The rig is built by
the composition root, rig.py.

Exit status: 0 success; 2 bad input, a stopped or interrupted run (one ``error: ...`` line on stderr, no
traceback); 1 anything else. ``run`` and ``rehearse`` treat SIGTERM and SIGHUP like Ctrl-C: the arm is stopped,
the run marked ``stopped`` and its recording closed, and the message says how to resume.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys

from mapcal import __version__
from mapcal.config import DEFAULT_VIEWER
from mapcal.errors import MapcalError, interrupt_in, interrupt_name, plain_numbers

DESCRIPTION = """\
Calibrate a robot-held ultrasound probe (X = image_to_tcp) with one active element that pure robot
translations turn into a multi-point phantom. Start with `mapcal rehearse` (the whole protocol on a simulated
UR5, a minute or two on a 2-core machine), then `mapcal view` / the run's report.html; on the physical arm, `mapcal run`."""

EXAMPLES = """\
examples:
  mapcal rehearse --out runs/first               the protocol in simulation: calibration.json and report.html
  mapcal run --config configs/ur5.toml           the protocol on the physical arm the config names
  mapcal run --resume runs/first                 continue an interrupted run
  mapcal calibrate runs/first --method list      the estimators; then --method NAME [--out F.json]
  mapcal calibrate --observations obs.csv        X from an observations table
  mapcal ursim --daq-dir /tmp/daq                a virtual UR controller (ur_rtde talks to it) with a DAQ folder
  mapcal segment frame.npz --out frame.csv       active-point positions from channel data
  mapcal study --quick                           the paper's simulation study (Figs 7-8, Table 1)
  mapcal budget --seeds 5                        the error budget: which error source costs what
  mapcal view runs/first                         open the run's rerun recording
  mapcal report runs/first                       calibrate and evaluate a run again, rewrite report.html
  mapcal export runs/first --format plus --out x.xml   the calibration for PLUS (also slicer, json, plus-sequence)

`mapcal COMMAND --help` lists a command's options."""


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line errors: ``error: mapcal run: argument --seed: ...`` and exit 2."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def _seed(text: str) -> int:
    """--seed: a non-negative integer (numpy's generators take no negative seeds)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {value}")
    return value


def _controller_version(text: str) -> str:
    """--controller-version: 1 to 4 dot-separated numbers whose major is 3 (CB3) or 5 (e-Series)."""
    if not re.fullmatch(r"\d{1,6}(\.\d{1,6}){0,3}", text) or text.split(".")[0] not in ("3", "5"):
        raise argparse.ArgumentTypeError(f"must be a UR software version like 3.15.7 (CB3) or 5.11.8 (e-Series), "
                                         f"got {text!r}")
    return text


def _default_mujoco_gl() -> None:
    """Without a display, MuJoCo's default (GLFW) cannot open a context and prints an error; take EGL (headless)
    unless the user chose MUJOCO_GL. Runs before anything imports mujoco or dm_control."""
    if "MUJOCO_GL" not in os.environ and sys.platform.startswith("linux") and not os.environ.get("DISPLAY") \
            and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _one_blas_thread() -> None:
    """mapcal's linear algebra is many small problems, for which a multi-threaded BLAS only adds overhead, and on a
    busy machine a lot of it (a 6480 x 80 SVD: 0.09 s on one thread, 2-3 s on two threads at load 6). Unless the
    user set one of ``BLAS_THREAD_VARIABLES``, use one BLAS thread: through the environment for libraries not yet
    loaded and for child processes, and through threadpoolctl for those already loaded."""
    if any(v in os.environ for v in BLAS_THREAD_VARIABLES):
        return
    for v in BLAS_THREAD_VARIABLES:
        os.environ[v] = "1"
    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1, user_api="blas")


def _cmd(module: str, function: str):
    """The handler of a command: ``function`` of ``mapcal.cli.<module>``, imported when the command runs (so
    ``mapcal --help`` and a bad option stay fast)."""
    def run(args) -> int:
        import importlib

        return getattr(importlib.import_module(f"mapcal.cli.{module}"), function)(args)

    return run


def _add_igtl_options(p) -> None:
    """--igtl [PORT] / --igtl-host for the commands that run the protocol (mapcal.outputs.igtl)."""
    p.add_argument("--igtl", nargs="?", const="", default=None, metavar="PORT",
                   help="stream the probe and image poses over OpenIGTLink while the run goes (a server on "
                        "127.0.0.1:PORT, default igtl.port = 18944; connect Slicer's OpenIGTLinkIF as a client)")
    p.add_argument("--igtl-host", metavar="HOST", help="listen on HOST instead of 127.0.0.1 (with --igtl)")


def _add_live_options(p) -> None:
    """--spawn / --connect / --no-recording for the commands that run the protocol."""
    p.add_argument("--spawn", action="store_true", default=None,
                   help=f"also start a rerun viewer ({DEFAULT_VIEWER}) and stream the run to it live")
    p.add_argument("--connect", nargs="?", const=DEFAULT_VIEWER, default=None, metavar="ADDR",
                   help="also stream the run live to a rerun viewer at ADDR (HOST:PORT or rerun+http://HOST:PORT/proxy; "
                        f"default {DEFAULT_VIEWER})")
    p.add_argument("--no-recording", action="store_true", help="write no rerun recording (run.rrd)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mapcal", description=DESCRIPTION, epilog=EXAMPLES,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"mapcal {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("rehearse", help="the protocol in simulation (default config: adaptive), then calibration and report")
    p.add_argument("--config", help="TOML config (default: configs/sim.toml)")
    p.add_argument("--out", help="run directory to write (default: runs/<timestamp>)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the run's random generator (default 0)")
    p.add_argument("--dry-run", action="store_true", help="plan and check every pose, move nothing")
    p.add_argument("--geometric", action="store_true", help="fast geometric rehearsal: no arm, no acoustics")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_live_options(p)
    _add_igtl_options(p)
    p.set_defaults(func=_cmd("run", "rehearse_command"))

    p = sub.add_parser("run", help="the protocol on the backends the config names (simulated or physical arm)")
    p.add_argument("--config", help="TOML config (configs/sim.toml, configs/ur5.toml, ...)")
    p.add_argument("--out", help="run directory to write (default: runs/<timestamp>)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue an interrupted run with its stored config and seed "
                   "(a --config or --seed that differs from them is refused)")
    p.add_argument("--seed", type=_seed, default=None, help="seed of the run's random generator (default 0)")
    p.add_argument("--dry-run", action="store_true", help="plan and check every pose, move nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_live_options(p)
    _add_igtl_options(p)
    p.set_defaults(func=_cmd("run", "run_command"))

    p = sub.add_parser("calibrate", help="calibration X (image_to_tcp) from a run or an observations table")
    p.add_argument("run_dir", nargs="?", help="a run directory (its observations.csv is used)")
    p.add_argument("--observations", help="observations table (CSV, see README)")
    p.add_argument("--method", help="estimator (default: the most accurate, 'ml'); 'list' prints them all")
    p.add_argument("--out", help="calibration JSON to write (default: print to stdout)")
    p.add_argument("--config", help="TOML config with a [calibration] section (noise model, robust loss)")
    p.set_defaults(func=_cmd("calibrate", "calibrate_command"))

    p = sub.add_parser("ursim", help="a virtual UR controller on loopback (RTDE, dashboard, script ports), backed by the simulated arm")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)")
    p.add_argument("--controller-version", default="3.15.7", type=_controller_version,
                   help="software version to pose as: 3.x = CB3 (125 Hz), 5.x = e-Series (500 Hz); default 3.15.7")
    p.add_argument("--config", help="mapcal config (TOML) for the simulated rig")
    p.add_argument("--daq-dir", help="also emulate the DAQ: write one channel-data NPZ per settled motion here")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the simulated rig (mount error, noise)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@N",
                   help="inject a fault halfway through the N-th motion (1-based); KIND: protective_stop, "
                        "emergency_stop, drop_connection (refuses reconnects for 1 s), restart; repeatable")
    p.set_defaults(func=_cmd("ursim", "ursim_command"))

    p = sub.add_parser("segment", help="active-point positions from channel data (NPZ)")
    p.add_argument("npz", help="channel data file (see README, 'Channel data')")
    p.add_argument("--out", help="CSV to write (default: stdout)")
    p.add_argument("--config", help="TOML config with segmentation settings")
    p.add_argument("--explain", type=int, metavar="ACQ", help="draw acquisition ACQ's channel data with every "
                   "candidate arrival, the chosen one and why, as a PNG (--png, default explain-ACQ.png)")
    p.add_argument("--png", help="PNG to write with --explain")
    p.set_defaults(func=_cmd("segment", "segment_command"))

    p = sub.add_parser("study", help="the paper's simulation study (Figs 7-8, a Table 1 analogue) with mapcal's estimators "
                       "and the Cramér-Rao bound on the same data")
    p.add_argument("--quick", action="store_true", help="fewer repeats and a coarser Fig. 7 grid (under 2 min on 2 cores)")
    p.add_argument("--mode", choices=("geometric", "acoustic"), default="geometric",
                   help="geometric: the paper's figures (default); acoustic: a few cells through synthesised channel data")
    p.add_argument("--repeats", type=int, help="draws per cell (default: [study] repeats, 20; --quick: quick_repeats)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of every trial's generator (default 0)")
    p.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDR", help="run the trials on a Dask cluster: tcp://HOST:PORT")
    p.add_argument("--scheduler-timeout", type=float, default=10.0, help="seconds to wait for the scheduler (default 10)")
    p.add_argument("--out", help="output folder (default study-out/); an unfinished run there resumes")
    p.add_argument("--overwrite", action="store_true", help="discard a study with other settings in --out")
    p.add_argument("--config", help="TOML config with a [study] section (default: configs/sim.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd("study", "study_command"))

    p = sub.add_parser("budget", help="the error budget: X's error and TRE with every error source on, none, each alone, "
                       "each off (rehearsals over seeds)")
    p.add_argument("--config", help="TOML config whose [simulation] turns the error sources on (default: configs/sim.toml)")
    p.add_argument("--sources", metavar="A,B", help="the sources to budget (default: every one the config has on): "
                   "kinematics, encoder, delay, pitch, elements, convex, centre, thermometer")
    p.add_argument("--seeds", type=int, default=3, help="rig seeds per cell, the same in every cell (default 3)")
    p.add_argument("--seed", type=_seed, default=0, help="the first rig seed (default 0)")
    p.add_argument("--protocol", choices=("grid", "adaptive"), default="grid",
                   help="each rehearsal's protocol.mode (default grid: the paper's fixed plan, far cheaper than adaptive)")
    p.add_argument("--steps", type=int, default=3, help="grid: orientations per axis, steps^3 of them (default 3: 27 x "
                   "protocol.n_points acquisitions, a fifth of the paper's 125-pose grid, to keep the budget affordable)")
    p.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDR", help="run the rehearsals on a Dask cluster: tcp://HOST:PORT")
    p.add_argument("--scheduler-timeout", type=float, default=10.0, help="seconds to wait for the scheduler (default 10)")
    p.add_argument("--out", help="output folder (default budget-out/); an unfinished budget there resumes")
    p.add_argument("--overwrite", action="store_true", help="discard a budget with other settings in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd("budget", "budget_command"))

    p = sub.add_parser("view", help="open a run's rerun recording (run.rrd and any resumed sessions) in the viewer")
    p.add_argument("run_dir", help="a run directory")
    p.add_argument("--print", action="store_true", help="print the viewer command instead of running it")
    p.set_defaults(func=_cmd("view", "view_command"))

    p = sub.add_parser("report", help="calibrate and evaluate a run again and rewrite its report.html")
    p.add_argument("run_dir", help="a run directory")
    p.set_defaults(func=_cmd("report", "report_command"))

    p = sub.add_parser("export", help="the calibration for PLUS, 3D Slicer or scripts; a run as a PLUS sequence file")
    p.add_argument("source", help="a calibration file (mapcal.calibration/1) or a run directory (its calibration.json)")
    p.add_argument("--format", metavar="FORMAT",
                   help="plus (device-set fragment, .xml), slicer (ITK transform, .tfm), json (4x4), plus-sequence "
                        "(the run's frames and poses, .mha; SOURCE is a run directory)")
    p.add_argument("--out", help="file to write (default: print; plus-sequence: RUN_DIR/run.mha)")
    p.add_argument("--pixel-spacing-mm", nargs="+", metavar="MM", help="PLUS image pixel spacing: SX [SY] (default: "
                   "the thumbnail's, from the probe pitch and the sampling: 0.3 x 0.296 mm)")
    p.add_argument("--image-size", nargs="+", metavar="PX", help="PLUS image width and height in pixels (default: the "
                   "thumbnail's, 128 x 256)")
    p.add_argument("--image-origin-mm", nargs="+", metavar="MM", help="X Y of the MF top-left pixel's centre in "
                   "mapcal's image frame (default: the thumbnail's; with your own size or spacing: centred "
                   "laterally, first row at the probe face)")
    p.add_argument("--orientation", default="MF", help="PLUS UltrasoundImageOrientation of mapcal's image axes: "
                   "MF (default: +x, increasing element index, to the marked side; +y far), UF, MN, UN")
    p.add_argument("--image-frame", default="mapcal", help="slicer/json: mapcal (image mm, default) or plus "
                   "(PLUS's image pixels)")
    p.add_argument("--config", help="TOML config whose probe and acquisition set the default image geometry")
    p.set_defaults(func=_cmd("export", "export_command"))
    return parser


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _stop_on_signals() -> None:
    """Ctrl-C, SIGTERM and SIGHUP raise KeyboardInterrupt("SIGINT"/"SIGTERM"/"SIGHUP") in the main thread; the
    first one only: the stop and its clean-up (stop the arm, mark the run, close the recording) then run to the end."""
    def handler(signum, frame):  # noqa: ARG001
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for s in STOP_SIGNALS:
        signal.signal(s, handler)


def main(argv: list[str] | None = None) -> int:
    _default_mujoco_gl()
    _one_blas_thread()
    args = build_parser().parse_args(argv)
    if args.command in ("run", "rehearse"):
        _stop_on_signals()
    try:
        return int(args.func(args) or 0)
    except MapcalError as exc:  # InputError, RigStopped (the rig stopped the run: connection, protective stop, data)
        print(f"error: {plain_numbers(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:  # not a file-system error (sockets...): a bug or a crash, reported in full
            raise
        print(f"error: {exc.strerror or exc}: {exc.filename!s}", file=sys.stderr)  # e.g. a full disk
        return 2
    except (KeyboardInterrupt, SystemError) as exc:  # SystemError: a signal that landed inside compiled code
        interrupt = interrupt_in(exc)
        if interrupt is None:
            raise
        print(f"error: interrupted by {interrupt_name(interrupt)}; everything written so far is kept", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
