"""``mapcal segment F.npz``: active-point positions from channel data, as CSV."""

from __future__ import annotations

import sys

from mapcal.acoustics.channel_data import ChannelData
from mapcal.acoustics.segmentation import load_settings, pulse_check, result_to_csv, segment
from mapcal.fileio import atomic_write_text, output_file


def segment_command(args) -> int:
    """``mapcal segment F.npz [--out F.csv] [--config F.toml]``: CSV of positions per acquisition."""
    if getattr(args, "out", None):
        output_file(args.out)
    settings = load_settings(getattr(args, "config", None))
    data = ChannelData.load(args.npz)
    if getattr(args, "explain", None) is not None:
        from mapcal.outputs.explain import explain  # noqa: PLC0415

        png = args.png or f"explain-{args.explain}.png"
        output_file(png)
        print(explain(data, args.explain, settings, png), file=sys.stderr)
        print(f"segment: acquisition {args.explain} explained -> {png}", file=sys.stderr)
        return 0
    result = segment(data, settings)
    warning = pulse_check.dataset_warning(result)
    if warning:
        print(f"segment: {warning}", file=sys.stderr)
    text = result_to_csv(result)
    if getattr(args, "out", None):
        atomic_write_text(args.out, text)
        n_ok = int(result.ok.sum())
        print(f"segment: {n_ok}/{result.n_acq} acquisitions with an arrival -> {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0
