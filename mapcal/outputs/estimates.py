"""The adaptive protocol's sequence of online estimates, ``estimates.json`` in the run directory (format
``mapcal.estimates/1``, docs/recording.md): its reader and validation (the report draws it:
mapcal.outputs.report.convergence_figure).

One entry per refit (after a pose group): the estimate X = ``image_to_tcp`` (4x4, mm), the element in Base (mm),
the (6, 6) covariance of [rotation vector (rad), translation (mm)], its SD in the worst direction
(``sd_rotation_deg``, ``sd_translation_mm``), the acquisitions so far and how many found the element, and the
predicted real-arm time so far (s). ``events`` lists the local searches (a group whose first acquisition missed).
A grid run has no estimates.json.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapcal.errors import InputError

FORMAT = "mapcal.estimates/1"
FILENAME = "estimates.json"
STOP_REASONS = (None, "target_sd", "budget", "plateau", "no_candidates")
STOP_TEXT = {None: "not stopped (the run was interrupted, or is still under way)",
             "target_sd": "the predicted SD of X reached the target", "budget": "the pose budget was spent",
             "plateau": "the SD of X stopped shrinking: the rest of the budget was projected to reduce it by less "
                        "than protocol.plateau_gain (what holds it up is not informed by more poses of this kind)",
             "no_candidates": "no candidate pose was predicted visible any more"}
_ENTRY_KEYS = {"group": int, "n_acquisitions": int, "n_found": int, "image_to_tcp": (4, 4),
               "element_in_base_mm": (3,), "covariance": (6, 6), "sd_rotation_deg": float,
               "sd_translation_mm": float, "predicted_time_s": float}


@dataclass(frozen=True)
class Estimates:
    """estimates.json, checked: ``entries`` and ``events`` as in the file (lists of dicts; matrices as arrays)."""

    mode: str
    stop_reason: str | None
    target_sd_deg: float
    target_sd_mm: float
    entries: list[dict]
    events: list[dict]

    def column(self, key: str) -> np.ndarray:
        """One scalar field of every entry, (n,)."""
        return np.array([e[key] for e in self.entries], float)


def _number(value, where: str, kind=float):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not isinstance(value, int)):
        raise InputError(f"{where} must be {'an integer' if kind is int else 'a number'}, got {value!r}")
    if not math.isfinite(value):
        raise InputError(f"{where} must be finite, got {value!r}")
    return kind(value)


def _array(value, where: str, shape: tuple) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where} must be a {'x'.join(map(str, shape))} list of numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(f"{where} must be a finite {'x'.join(map(str, shape))} list of numbers, got shape "
                         f"{a.shape}")
    return a


def parse_estimates(doc, source: str = FILENAME) -> Estimates:
    """The checked content of an estimates.json document; InputError (one line, naming the key) otherwise."""
    if not isinstance(doc, dict):
        raise InputError(f"{source}: must be a JSON object")
    if doc.get("format") != FORMAT:
        raise InputError(f"{source}: 'format' must be {FORMAT!r}, got {doc.get('format')!r}")
    for key in ("mode", "stop_reason", "target_sd_deg", "target_sd_mm", "estimates", "events"):
        if key not in doc:
            raise InputError(f"{source}: missing key {key!r}")
    if doc["mode"] != "adaptive":
        raise InputError(f"{source}: 'mode' must be 'adaptive', got {doc['mode']!r}")
    if doc["stop_reason"] not in STOP_REASONS:
        raise InputError(f"{source}: 'stop_reason' must be one of {', '.join(map(str, STOP_REASONS))}, got "
                         f"{doc['stop_reason']!r}")
    targets = [_number(doc[k], f"{source}: {k!r}") for k in ("target_sd_deg", "target_sd_mm")]
    if min(targets) <= 0:
        raise InputError(f"{source}: 'target_sd_deg' and 'target_sd_mm' must be > 0")
    if not isinstance(doc["estimates"], list) or not isinstance(doc["events"], list):
        raise InputError(f"{source}: 'estimates' and 'events' must be lists")
    entries = []
    for i, e in enumerate(doc["estimates"]):
        where = f"{source}: estimates[{i}]"
        if not isinstance(e, dict):
            raise InputError(f"{where} must be an object")
        out = {}
        for key, kind in _ENTRY_KEYS.items():
            if key not in e:
                raise InputError(f"{where}: missing key {key!r}")
            out[key] = (_array(e[key], f"{where}.{key}", kind) if isinstance(kind, tuple)
                        else _number(e[key], f"{where}.{key}", kind))
        if not 0 <= out["n_found"] <= out["n_acquisitions"]:
            raise InputError(f"{where}: needs 0 <= n_found <= n_acquisitions, got {out['n_found']} of "
                             f"{out['n_acquisitions']}")
        if min(out["sd_rotation_deg"], out["sd_translation_mm"], out["predicted_time_s"]) < 0:
            raise InputError(f"{where}: sd_rotation_deg, sd_translation_mm and predicted_time_s must be >= 0")
        if entries and out["n_acquisitions"] < entries[-1]["n_acquisitions"]:
            raise InputError(f"{where}.n_acquisitions decreases ({out['n_acquisitions']} after "
                             f"{entries[-1]['n_acquisitions']})")
        entries.append(out)
    events = []
    for i, ev in enumerate(doc["events"]):
        where = f"{source}: events[{i}]"
        if not isinstance(ev, dict) or ev.get("kind") != "local_search":
            raise InputError(f"{where} must be an object with kind 'local_search'")
        if not isinstance(ev.get("found"), bool):
            raise InputError(f"{where}.found must be true or false")
        offsets = ev.get("offsets_mm")
        if not isinstance(offsets, list):
            raise InputError(f"{where}.offsets_mm must be a list of numbers (mm)")
        events.append({"kind": "local_search", "group": _number(ev.get("group"), f"{where}.group", int),
                       "found": ev["found"], "offsets_mm": [_number(v, f"{where}.offsets_mm") for v in offsets]})
    return Estimates("adaptive", doc["stop_reason"], targets[0], targets[1], entries, events)


def read_estimates(run_path) -> Estimates | None:
    """The run directory's estimates.json, checked; None when it has none (a grid run)."""
    path = Path(run_path) / FILENAME
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not readable JSON ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    return parse_estimates(doc, str(path))


def truth_errors(est: Estimates, truth: dict | None) -> tuple[np.ndarray, np.ndarray] | None:
    """EVALUATION (reads the truth record): (rotation error deg (n,), translation error mm (n,)) of each estimate's
    X against the true X; None without truth."""
    if truth is None or "image_to_tcp" not in truth:
        return None
    from mapcal.calibration.geometry import transform_error  # noqa: PLC0415

    true_x = np.asarray(truth["image_to_tcp"], float)
    err = np.array([transform_error(e["image_to_tcp"], true_x) for e in est.entries]).reshape(-1, 2)
    return err[:, 0], err[:, 1]
