"""``mapcal export``: the calibration for PLUS, 3D Slicer or scripts, and a run as a PLUS sequence file. Parses
the options and calls mapcal.outputs.export / mapcal.outputs.sequence."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from mapcal.config import Config, config_from_dict, load_config
from mapcal.errors import InputError
from mapcal.fileio import atomic_write_text, output_file
from mapcal.outputs.export import (EXPORT_FORMAT, FORMATS, ImageGeometry, check_orientation, pixel_to_image_mm,
                                   plus_notes, read_calibration, thumbnail_geometry, to_itk_transform, to_plus_xml)
from mapcal.outputs.sequence import write_run_sequence
from mapcal.protocol.dataset import RunDirectory, _read_json_file


def _numbers(values, n: tuple[int, ...], option: str, kind=float, lo=None, hi=None) -> list | None:
    """``values`` (strings from argparse) as ``kind``: a count in ``n``, each in [lo, hi] (lo excluded for
    floats); InputError naming ``option`` and the range otherwise."""
    if values is None:
        return None
    rng = f"in ({lo}, {hi}]" if kind is float else f"in [{lo}, {hi}]"
    what = f"{option} takes {' or '.join(map(str, n))} {'number' if kind is float else 'integer'}(s) {rng}"
    if len(values) not in n:
        raise InputError(f"{what}, got {len(values)}")
    try:
        out = [kind(v) for v in values]
    except ValueError:
        raise InputError(f"{what}, got {' '.join(values)!r}") from None
    ok = (lambda v: math.isfinite(v) and lo < v <= hi) if kind is float else (lambda v: lo <= v <= hi)
    if lo is not None and not all(ok(v) for v in out):
        raise InputError(f"{what}, got {' '.join(values)}")
    return out


def _geometry(args, config) -> ImageGeometry:
    """The PLUS image from the options; every one left out takes the thumbnail's value (thumbnail_geometry), except
    the origin, which is centred laterally at the probe face once the size or spacing is the user's own."""
    thumb = thumbnail_geometry(config)
    spacing = _numbers(args.pixel_spacing_mm, (1, 2), "--pixel-spacing-mm", float, 0, 10)
    size = _numbers(args.image_size, (2,), "--image-size", int, 1, 65535)
    origin = _numbers(args.image_origin_mm, (2,), "--image-origin-mm", float, -1000, 1000)
    sx, sy = (spacing * 2)[:2] if spacing else thumb.spacing_mm
    width, height = size if size else (thumb.width, thumb.height)
    if origin is None:
        origin = thumb.origin_mm if not (spacing or size) else (-(width - 1) / 2 * sx, 0.0)
    return ImageGeometry(int(width), int(height), (float(sx), float(sy)), (float(origin[0]), float(origin[1])))


def _config_for(args, calibration_run: Path | None):
    """The config that sets the default image geometry: --config, else the run's config.json, else the defaults."""
    if args.config:
        return load_config(args.config)
    if calibration_run is not None and (calibration_run / "config.json").is_file():
        doc = _read_json_file(calibration_run / "config.json", "")
        if not isinstance(doc, dict):
            raise InputError(f"{str(calibration_run / 'config.json')!r} is not a config (a JSON object); restore it "
                             "from a backup of the run, or give --config F.toml")
        return config_from_dict(doc, f"{calibration_run}/config.json")
    return Config()


def _write(out, text: str, what: str) -> None:
    if out:  # output_file() was checked before any work
        atomic_write_text(out, text)
        print(f"wrote {out}: {what}", file=sys.stderr)
    else:
        print(text, end="")


def _check_suffix(out, suffixes: tuple[str, ...], fmt: str) -> None:
    if out and not str(out).lower().endswith(suffixes):
        raise InputError(f"--format {fmt} writes a {' or '.join(suffixes)} file; give --out NAME{suffixes[0]}")


def export_command(args) -> int:
    """``mapcal export SOURCE --format plus|slicer|json|plus-sequence``."""
    if args.format is None:
        raise InputError(f"give --format: one of {', '.join(FORMATS)}")
    fmt = str(args.format).lower()
    if fmt not in FORMATS:
        raise InputError(f"unknown --format {args.format!r}; choose one of {', '.join(FORMATS)}")
    orientation = check_orientation(args.orientation)
    frame = str(args.image_frame).lower()
    if frame not in ("mapcal", "plus"):
        raise InputError(f"--image-frame must be mapcal (mm, origin at the element row) or plus (PLUS's pixels), "
                         f"got {args.image_frame!r}")
    if fmt == "plus-sequence":
        return sequence_command(args, orientation)
    _check_suffix(args.out, {"plus": (".xml",), "slicer": (".tfm", ".txt"), "json": (".json",)}[fmt], fmt)
    if args.out:
        output_file(args.out)
    cal = read_calibration(args.source)
    geometry = _geometry(args, _config_for(args, cal.run_dir))
    image_to_probe = cal.image_to_tcp @ pixel_to_image_mm(geometry, orientation)
    notes = plus_notes(geometry, orientation, str(cal.path))
    if fmt == "plus":
        _write(args.out, to_plus_xml(image_to_probe, error_mm=cal.residual_rms_mm, date=cal.date, notes=notes),
               "PLUS CoordinateDefinitions with the ImageToProbe transform (Image in pixels, Probe = TCP, mm)")
        return 0
    M = image_to_probe if frame == "plus" else cal.image_to_tcp
    if fmt == "slicer":
        _write(args.out, to_itk_transform(M), "ITK transform (LPS, resampling); Slicer shows "
               + ("PLUS's ImageToProbe (pixels -> TCP mm)" if frame == "plus" else "image_to_tcp (image mm -> TCP mm)"))
        return 0
    doc = {"format": EXPORT_FORMAT, "from": "plus_image" if frame == "plus" else "image", "to": "tcp",
           "units": "pixels -> mm" if frame == "plus" else "mm", "matrix": M.tolist(),
           "residual_rms_mm": cal.residual_rms_mm, "date": cal.date, "source": str(cal.path),
           "method": cal.doc.get("method")}
    if frame == "plus":
        doc.update({"orientation": orientation, "image_size_px": [geometry.width, geometry.height],
                    "pixel_spacing_mm": list(geometry.spacing_mm), "first_pixel_in_image_mm": list(geometry.origin_mm)})
    _write(args.out, json.dumps(doc, indent=2) + "\n", f"JSON 4x4 ({doc['from']} -> tcp, {doc['units']})")
    return 0


def sequence_command(args, orientation: str) -> int:
    """``mapcal export RUN_DIR --format plus-sequence [--out F.mha] [--orientation XY]``."""
    for name in ("pixel_spacing_mm", "image_size", "image_origin_mm", "config"):
        if getattr(args, name, None) is not None:
            raise InputError(f"--{name.replace('_', '-')} does not apply to --format plus-sequence: its frames are the "
                             "run's thumbnails, whose geometry the run's config fixes")
    if args.out and not str(args.out).lower().endswith(".mha"):
        raise InputError("--format plus-sequence writes a .mha file (PLUS sequence metafile); give --out NAME.mha")
    source = Path(args.source)
    if not source.is_dir():
        raise InputError(f"--format plus-sequence needs a run directory, and {str(source)!r} is "
                         f"{'a file' if source.exists() else 'missing'}")
    run = RunDirectory.open(source)
    out = args.out
    if out and Path(out).resolve() == (run.path / "run.mha").resolve():
        out = None  # the run's own run.mha, the default
    if out:
        output_file(out)
    config = config_from_dict(run.config_json, f"{source}/config.json")
    if out is None:
        run.lock()  # RUN_DIR/run.mha is the run's own file: not while another process writes the run
    info = write_run_sequence(run, config, out, orientation=orientation)
    print(f"wrote {info['path']}: {info['n_frames']} frames ({info['n_images']} with an image), "
          f"{'with' if info['calibrated'] else 'without'} the calibration, {info['bytes'] / 1e6:.1f} MB", file=sys.stderr)
    return 0
