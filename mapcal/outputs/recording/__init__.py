"""The run's rerun recording (a package: recorder.py, viewer.py, images.py, links.py): the 3-D rig, both arrays' channel data with the detected arrivals, the midplane
search and the calibration, in ``run.rrd`` of the run directory (docs/run-directory.md), optionally streamed
live to a viewer.

The protocol calls a :class:`Recorder` at its edges (``log_midplane_sample``, ``log_plan``,
``log_acquisition``); evaluation code calls ``log_calibration`` and, in simulation only, ``log_truth``.
:class:`NullRecorder` does nothing. Each recorder owns an explicit ``rr.RecordingStream``, never the global one.

Frames and units: ``world`` is the robot's Base frame in metres (rig links, TCP, plan, phantom);
``world/tcp/image`` is the image frame in millimetres (a Transform3D with scale 1e-3, placed by X =
``image_to_tcp``: the CAD X during the run, the calibrated X once calibrated). A channel-data image has one row
per element and one column per ``recording.decimation`` samples (the maximum of |rf| over the block, in dB
below full scale); arrivals are drawn on it in the same pixel coordinates.

Timelines: ``acquisition`` (sequence: plan index), ``midplane_sample`` (sequence over every midplane search),
``robot_time`` (simulated seconds, or the real arm's wall-clock timestamp).
"""

from mapcal.config import DEFAULT_VIEWER, grpc_url

from .images import arrival_samples, envelope_image, image_overlays
from .links import DhLinks
from .recorder import ACQUISITION, APPLICATION_ID, MIDPLANE, ROBOT_TIME, NullRecorder, Recorder, blueprint, open_recorder
from .viewer import (check_live_options, has_display, listening, next_segment, require_display, segment_files,
                     spawn_viewer, viewer_command, viewer_executable)

__all__ = ["ACQUISITION", "APPLICATION_ID", "DEFAULT_VIEWER", "MIDPLANE", "ROBOT_TIME", "DhLinks", "NullRecorder",
           "Recorder", "arrival_samples", "blueprint", "check_live_options", "envelope_image", "grpc_url",
           "has_display", "image_overlays", "listening", "next_segment", "open_recorder", "require_display",
           "segment_files", "spawn_viewer", "viewer_command", "viewer_executable"]
