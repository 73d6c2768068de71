"""The versioned run directory (docs/run-directory.md): everything one protocol run acquires, written so that a
kill at any moment leaves a consistent directory that ``mapcal run --resume`` continues without repeating or
losing an acquisition.

Every file is written atomically (a temporary file in the same folder, fsync, rename; :mod:`mapcal.fileio`), so
a reader sees either the whole file or no file. Each acquisition is its own file ``acquisitions/NNNNNN.npz``
(plain arrays, no pickle) and is never overwritten: the set of files present *is* the set of completed
acquisitions. Temporary files are hidden (their names start with ``.``) and are never counted.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import math
import os
import re
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mapcal import __version__
from mapcal.errors import InputError
from mapcal.fileio import atomic_save_npz, atomic_write_json, atomic_write_text, load_npz

if TYPE_CHECKING:  # imported where it is used (the table's module is not needed to record a run)
    from mapcal.calibration.observations import Observations

RUN_FORMAT = "mapcal.run/1"
RUN_FORMAT_VERSION = 1
ACQUISITIONS_DIR = "acquisitions"
DECISIONS_DIR = "decisions"  # the adaptive protocol's decisions, one file per pose group (docs/run-directory.md)
STATUSES = ("running", "complete", "stopped")

#: files that :meth:`RunDirectory.create` writes once and nobody rewrites (write_json refuses them, except an
#: empty plan.json, which can be filled in once)
_RECORD_FILES = ("run.json", "config.toml", "config.json", "plan.json", "truth.json", "status.json")
_ACQ_NAME = re.compile(r"^(\d{6,})\.npz$")
_DECISION_NAME = re.compile(r"^(\d{4,})\.json$")
_SCALAR_INT = ("index", "group", "point")
_SCALAR_FLOAT = ("range_mm", "amplitude", "snr_db", "time_s")
_VECTORS = {"tcp_pose": 6, "q": 6, "image_mm": 3}
_REQUIRED_KEYS = (*_SCALAR_INT, *_VECTORS, *_SCALAR_FLOAT, "ok")
_OPTIONAL_ARRAYS = ("rf", "rf2", "thumbnail", "wavefront_mm", "wavefront_sensitivity", "wavefront_sensitivity2",
                    "offset_gain")
_FILE_KEYS = (*_REQUIRED_KEYS, *_OPTIONAL_ARRAYS, "quality")  # what an acquisition file may hold; nothing else is read


LOCK_NAME = ".lock"


_HELD: dict[str, list] = {}  # real path of a locked folder -> [descriptor, holders in this process]


class DirectoryLock:
    """An exclusive ``fcntl.flock`` on ``FOLDER/.lock``, which holds the owner's pid. The operating system releases
    it when the process ends, however it ends (a kill included), so a stale lock never blocks a resume. It keeps
    other *processes* out; within one process (library use, tests calling the CLI's main) it is shared."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / LOCK_NAME
        self.key = os.path.realpath(folder)
        if self.key in _HELD:
            _HELD[self.key][1] += 1
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)  # not inherited by child processes (PEP 446)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _lock_owner(fd)
            os.close(fd)
            raise InputError(f"{str(folder)!r} is in use by another mapcal process (pid {pid}); wait for it to end "
                             "(one process per run directory)") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD[self.key] = [fd, 1]

    def release(self) -> None:
        key, self.key = self.key, None
        entry = _HELD.get(key) if key is not None else None
        if entry is not None:
            entry[1] -= 1
            if entry[1] == 0:
                os.close(entry[0])  # closing the descriptor releases the flock
                del _HELD[key]


def _lock_owner(fd: int) -> str:
    """The pid the lock holder wrote (it writes it right after locking: wait a moment for it)."""
    import time

    for _ in range(50):
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        if text:
            return text
        time.sleep(0.01)
    return "unknown"


def claim_directory(path) -> DirectoryLock:
    """Create ``path`` (or take an empty one), lock it and check, under the lock, that it holds nothing but the
    lock file; InputError otherwise. The lock is held until released or until the process ends."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{str(path)!r} exists and is not a directory; choose another output directory")

    def refuse_if_used():
        if path.is_dir() and any(p.name != LOCK_NAME for p in path.iterdir()):
            hint = (f"; to continue that run use --resume {str(path)!r}" if (path / "run.json").is_file()
                    else "; choose a new or empty output directory")
            raise InputError(f"refusing to write a run into non-empty directory {str(path)!r}{hint}")

    refuse_if_used()  # before anything is created in it
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output directory {str(path)!r}: {exc.strerror}") from None
    lock = DirectoryLock(path)
    try:
        refuse_if_used()  # again under the lock: another process may have claimed it in between
    except InputError:
        lock.release()
        raise
    return lock


def acquisition_filename(index: int) -> str:
    """``acquisitions/`` file name of acquisition ``index``: zero-padded to six digits (more if needed)."""
    return f"{int(index):06d}.npz"


def decision_filename(group: int) -> str:
    """``decisions/`` file name of pose group ``group``: zero-padded to four digits (more if needed)."""
    return f"{int(group):04d}.json"


def _frozen_array(value, name: str, shape: tuple[int, ...] | None, dtype=float) -> np.ndarray:
    a = np.array(value, dtype=dtype, copy=True)
    if shape is not None and a.shape != shape:
        raise InputError(f"Acquisition.{name} has shape {a.shape}, expected {shape}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class Acquisition:
    """One acquisition of the protocol.

    index:     position in the plan, 0-based; the acquisition's file is ``acquisitions/{index:06d}.npz``
    group:     pose-group id (one probe orientation; the observations table's ``pose``)
    point:     index of the virtual point in its group
    tcp_pose:  (6,) TCP pose as reported by the arm after the move: x, y, z (m), rotation vector (rad), Base
    q:         (6,) joint angles (rad) as reported by the arm
    image_mm:  (3,) segmented active point in the image frame: lateral, axial, elevation (mm), NaN where unknown
    range_mm:  distance from the linear array's axis sqrt(axial^2 + elevation^2) (mm), NaN where unknown
    amplitude: peak amplitude of the arrival (receiver units); snr_db: its signal-to-noise ratio (dB)
    ok:        False where segmentation found no arrival (the row is kept but left out of the observations)
    time_s:    robot (or simulation) time stamp of the acquisition (s)
    rf, rf2:   optional raw channel data of the first / second array, (n_elements, n_samples), int16 or float
    thumbnail: optional (n_rows, n_elements) uint8 image of the first array's channel data (element x range,
               mapcal.outputs.sequence.thumbnail), the frame image of the run's PLUS sequence file
    quality:   segmentation's quality flags (bits of mapcal.acoustics.arrivals, e.g. PULSE_MISMATCH); 0 in files
               recorded before it was stored
    wavefront_mm: optional (2, 3) per array (first, second): the wavefront offset, its SD and its derivative by a
               common range scale (mm; mapcal.acoustics.wavefront), NaN where not fitted; None in older files
    wavefront_sensitivity, wavefront_sensitivity2: optional (n_elements,) d offset / d(element path) of each array
    offset_gain: optional (3,) what one range offset of every path does to image_mm / range_mm: d(lateral, range, 0)
               or, for a bi-plane row, d(lateral, axial, elevation) per mm of offset (mapcal.acoustics.wavefront)
    """

    index: int
    group: int
    point: int
    tcp_pose: np.ndarray
    q: np.ndarray
    image_mm: np.ndarray
    range_mm: float
    amplitude: float
    snr_db: float
    ok: bool
    time_s: float
    rf: np.ndarray | None = None
    rf2: np.ndarray | None = None
    thumbnail: np.ndarray | None = None
    quality: int = 0
    wavefront_mm: np.ndarray | None = None
    wavefront_sensitivity: np.ndarray | None = None
    wavefront_sensitivity2: np.ndarray | None = None
    offset_gain: np.ndarray | None = None

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        for name in _SCALAR_INT:
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or np.asarray(value).ndim != 0 or int(value) != value:
                raise InputError(f"Acquisition.{name} must be an integer, got {value!r}")
            put(name, int(value))
        if self.index < 0:
            raise InputError(f"Acquisition.index must be >= 0, got {self.index}")
        for name, n in _VECTORS.items():
            put(name, _frozen_array(getattr(self, name), name, (n,)))
        for name in _SCALAR_FLOAT:
            put(name, float(getattr(self, name)))
        if np.asarray(self.ok).ndim != 0:
            raise InputError(f"Acquisition.ok must be a bool, got {self.ok!r}")
        put("ok", bool(self.ok))
        if isinstance(self.quality, (bool, np.bool_)) or np.asarray(self.quality).ndim != 0 \
                or int(self.quality) != self.quality or self.quality < 0:
            raise InputError(f"Acquisition.quality must be a non-negative integer, got {self.quality!r}")
        put("quality", int(self.quality))
        for name in ("rf", "rf2"):
            value = getattr(self, name)
            if value is None:
                continue
            a = np.asarray(value)
            if a.dtype.kind not in "iuf":
                raise InputError(f"Acquisition.{name} must be an int16 or float array, got dtype {a.dtype}")
            if a.ndim != 2:
                raise InputError(f"Acquisition.{name} must have shape (n_elements, n_samples), got {a.shape}")
            put(name, _frozen_array(a, name, None, dtype=a.dtype))
        if self.thumbnail is not None:
            a = np.asarray(self.thumbnail)
            if a.dtype != np.uint8 or a.ndim != 2:
                raise InputError(f"Acquisition.thumbnail must be a 2-D uint8 image, got {a.dtype} {a.shape}")
            put("thumbnail", _frozen_array(a, "thumbnail", None, dtype=np.uint8))
        if self.wavefront_mm is not None:
            put("wavefront_mm", _frozen_array(self.wavefront_mm, "wavefront_mm", (2, 3)))
        if self.offset_gain is not None:
            put("offset_gain", _frozen_array(self.offset_gain, "offset_gain", (3,)))
        for name in ("wavefront_sensitivity", "wavefront_sensitivity2"):
            if getattr(self, name) is not None:
                a = np.asarray(getattr(self, name))
                if a.ndim != 1 or a.dtype.kind != "f":
                    raise InputError(f"Acquisition.{name} must be a 1-D float array, got {a.dtype} {a.shape}")
                put(name, _frozen_array(a, name, None, dtype=a.dtype))
        if not (np.all(np.isfinite(self.tcp_pose)) and np.all(np.isfinite(self.q)) and math.isfinite(self.time_s)):
            raise InputError(f"acquisition {self.index}: tcp_pose, q and time_s must be finite")
        if np.any(np.isinf(self.image_mm)) or math.isinf(self.range_mm):
            raise InputError(f"acquisition {self.index}: image_mm and range_mm are finite or NaN (unknown), not inf")
        if self.ok:
            known = np.isfinite(self.image_mm)
            if not known[0]:
                raise InputError(f"acquisition {self.index} is ok but its lateral_mm is unknown")
            if known[1] != known[2]:
                raise InputError(f"acquisition {self.index}: image_mm knows axial or elevation but not both; "
                                 "give both or neither (and range_mm)")
            if not known[1] and not math.isfinite(self.range_mm):
                raise InputError(f"acquisition {self.index} is ok but knows neither axial/elevation nor range_mm")

    def __eq__(self, other):
        if not isinstance(other, Acquisition):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a is None or b is None:
                if a is not b:
                    return False
            elif isinstance(a, np.ndarray):
                if a.dtype != b.dtype or a.shape != b.shape:
                    return False
                if not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
                    return False
            elif isinstance(a, float):
                if not (a == b or (math.isnan(a) and math.isnan(b))):
                    return False
            elif a != b:
                return False
        return True

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays of this acquisition's NPZ file (docs/run-directory.md)."""
        out = {name: np.asarray(getattr(self, name), dtype=np.int64) for name in _SCALAR_INT}
        out.update({name: np.asarray(getattr(self, name), dtype=float) for name in (*_VECTORS, *_SCALAR_FLOAT)})
        out["ok"] = np.asarray(self.ok, dtype=bool)
        out["quality"] = np.asarray(self.quality, dtype=np.int64)
        out.update({name: getattr(self, name) for name in _OPTIONAL_ARRAYS if getattr(self, name) is not None})
        return out

    @classmethod
    def from_arrays(cls, data: dict, source: str = "acquisition") -> "Acquisition":
        """Build from the arrays of an acquisition file; InputError naming ``source`` if anything is wrong."""
        missing = [k for k in _REQUIRED_KEYS if k not in data]
        if missing:
            raise InputError(f"{source} lacks array(s) {', '.join(missing)}; it is not a complete mapcal acquisition "
                             "file (delete it to acquire that index again)")
        kw = {}
        try:
            for k in (*_SCALAR_INT, *_SCALAR_FLOAT, "ok"):
                v = np.asarray(data[k])
                if v.ndim != 0:
                    raise InputError(f"{k!r} must be a scalar, got shape {v.shape}")
                kw[k] = v.item()
            for k in _VECTORS:
                kw[k] = data[k]
            for k in _OPTIONAL_ARRAYS:
                kw[k] = data.get(k)
            if "quality" in data:
                kw["quality"] = np.asarray(data["quality"]).item()
            return cls(**kw)
        except (ValueError, TypeError) as exc:
            raise InputError(f"{source} is not a valid mapcal acquisition: {exc}") from None


def _stack(vectors: list) -> np.ndarray | None:
    """(n, m) of n equally long vectors, or None when any is missing or they differ in length."""
    if any(v is None for v in vectors) or len({len(v) for v in vectors}) != 1:
        return None
    return np.array(vectors, dtype=float)


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def _jsonable(obj):
    """Plain-JSON version of ``obj``: numpy arrays and scalars become lists and numbers, tuples lists, paths
    strings, and non-finite floats null (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "iub" or (obj.dtype.kind == "f" and np.isfinite(obj).all()):
            return obj.tolist()  # plain numbers already: no walk over every element
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def _read_json_file(path: Path, what: str):
    if path.is_dir():
        raise InputError(f"{str(path)!r} is a directory, not a JSON file; {what or 'restore the file'}")
    if not path.is_file():
        raise InputError(f"{str(path)!r} does not exist; {what}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{str(path)!r} cannot be read ({exc.strerror})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{str(path)!r} is not valid JSON ({exc}); restore it from a backup of the run") from None


def _check_json_name(name: str) -> str:
    if not isinstance(name, str) or not name.endswith(".json") or name.startswith(".") or Path(name).name != name:
        raise InputError(f"run-directory JSON names are plain file names ending in .json, got {name!r}")
    return name


def _n_planned(plan_json, n_planned: int | None) -> int | None:
    """``n_planned`` if given, else what the plan says: its ``n_planned`` or ``n_acquisitions`` (mapcal.protocol.plan), or
    the length of its ``acquisitions`` list; None if it says nothing."""
    if n_planned is None and isinstance(plan_json, dict):
        for key in ("n_planned", "n_acquisitions"):
            if isinstance(plan_json.get(key), int):
                n_planned = plan_json[key]
                break
        else:
            if isinstance(plan_json.get("acquisitions"), list):
                n_planned = len(plan_json["acquisitions"])
    if n_planned is not None and (isinstance(n_planned, bool) or int(n_planned) != n_planned or n_planned < 0):
        raise InputError(f"n_planned must be a non-negative integer, got {n_planned!r}")
    return None if n_planned is None else int(n_planned)


class RunDirectory:
    """A run directory: ``create`` a new one, ``open`` one to resume or analyse it (docs/run-directory.md)."""

    def __init__(self, path: Path, run: dict, plan_json: dict, config_json: dict, truth: dict | None):
        self.path = Path(path)
        self.run = run
        self.plan_json = plan_json
        self.config_json = config_json
        self.truth = truth
        self._lock: DirectoryLock | None = None
        # acquisitions read without their channel data, by file name: ((st_mtime_ns, st_size), Acquisition); a
        # recorded file is never rewritten (``record`` refuses), so a report reads each once, not once per table
        self._headers: dict[str, tuple[tuple[int, int], Acquisition]] = {}

    def lock(self) -> None:
        """Take this run directory's lock (``.lock``; held until :meth:`unlock` or the end of the process) before
        writing to it; InputError naming the other process's pid if another process holds it. ``create`` locks."""
        if self._lock is None:
            self._lock = DirectoryLock(self.path)

    def unlock(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __repr__(self) -> str:
        return f"RunDirectory({str(self.path)!r}, n_planned={self.n_planned}, completed={len(self.completed())})"

    # -- creating and opening -------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path, *, config_toml: str, config_json: dict, plan_json: dict, backend: str, seed: int | None,
               truth: dict | None = None, n_planned: int | None = None) -> "RunDirectory":
        """Make a new run directory at ``path`` (created with its parents; an existing one must be empty).

        ``n_planned`` defaults to the plan's ``n_planned`` or ``n_acquisitions`` or ``len(acquisitions)``; when
        known, :meth:`record` refuses indices outside ``range(n_planned)``. ``plan_json`` may be ``{}`` when the
        plan is made later (``write_json("plan.json", plan)`` then stores it once). ``truth`` (simulation only)
        goes to truth.json. run.json is written last, so a directory without it is an interrupted ``create``."""
        path = Path(path)
        config_json, plan_json = _jsonable(config_json), _jsonable(plan_json)
        n_planned = _n_planned(plan_json, n_planned)
        seed = None if seed is None else int(seed)
        run = {
            "format": RUN_FORMAT,
            "version": RUN_FORMAT_VERSION,
            "created": _utc_now(),
            "backend": str(backend),
            "seed": seed,
            "mapcal_version": __version__,
            "n_planned": n_planned,
        }
        truth = None if truth is None else _jsonable(truth)
        lock = claim_directory(path)  # new or empty, and locked for the life of this process
        (path / ACQUISITIONS_DIR).mkdir(parents=True, exist_ok=True)
        atomic_write_text(path / "config.toml", config_toml)
        atomic_write_json(path / "config.json", config_json)
        atomic_write_json(path / "plan.json", plan_json)
        if truth is not None:
            atomic_write_json(path / "truth.json", truth)
        self = cls(path, run, plan_json, config_json, truth)
        self._lock = lock
        self.mark_complete("running", "created")
        atomic_write_json(path / "run.json", run)
        return self

    @classmethod
    def open(cls, path) -> "RunDirectory":
        """Open an existing run directory (for ``--resume`` or analysis). InputError, saying what to do, for a
        missing directory, a directory that is not a run, a newer or unknown format, corrupt JSON, or an
        acquisition file that cannot be read (e.g. half copied)."""
        path = Path(path)
        if not path.exists():
            raise InputError(f"run directory {str(path)!r} does not exist")
        if not path.is_dir():
            raise InputError(f"{str(path)!r} is not a directory; give the run directory")
        if not (path / "run.json").is_file():
            hint = ("; it looks like a run whose creation was interrupted: delete it and start again"
                    if (path / "config.toml").is_file() or (path / ACQUISITIONS_DIR).is_dir() else "")
            raise InputError(f"{str(path)!r} is not a mapcal run directory (it has no run.json){hint}")
        run = _read_json_file(path / "run.json", "")
        fmt = run.get("format") if isinstance(run, dict) else None
        match = re.fullmatch(r"mapcal\.run/(\d+)", fmt) if isinstance(fmt, str) else None
        if match is None:
            raise InputError(f"{str(path / 'run.json')!r} has format {fmt!r}, not {RUN_FORMAT!r}; "
                             f"{str(path)!r} is not a mapcal run directory")
        version = int(match.group(1))
        if version > RUN_FORMAT_VERSION:
            raise InputError(f"{str(path)!r} was written by a newer mapcal (format {fmt}, this mapcal {__version__} "
                             f"reads {RUN_FORMAT}); upgrade mapcal to open it")
        if version < 1 or run.get("version", version) != version:
            raise InputError(f"{str(path / 'run.json')!r}: format {fmt!r} and version {run.get('version')!r} "
                             "disagree; the file was edited or damaged")
        for key in ("n_planned", "seed"):
            value = run.get(key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                raise InputError(f"{str(path / 'run.json')!r}: {key} must be a non-negative integer or null, got "
                                 f"{value!r}; the file was edited or damaged")
        need = "the run directory is incomplete; restore the file from a backup of the run"
        config_json = _read_json_file(path / "config.json", need)
        plan_json = _read_json_file(path / "plan.json", need)
        truth = _read_json_file(path / "truth.json", "") if (path / "truth.json").is_file() else None
        self = cls(path, run, plan_json, config_json, truth)
        for i, file in self._files():
            self._peek(i, file)
        return self

    # -- acquisitions ---------------------------------------------------------------------------------------------
    @property
    def n_planned(self) -> int | None:
        """Number of planned acquisitions (indices 0 .. n_planned - 1), or None while the plan is unknown."""
        n = self.run.get("n_planned")
        return _n_planned(self.plan_json, None) if n is None else n

    def _files(self) -> list[tuple[int, Path]]:
        """(index, path) of every acquisition file, sorted; hidden (temporary) files are skipped and any other
        file is an error, so that nothing in acquisitions/ is silently ignored."""
        folder = self.path / ACQUISITIONS_DIR
        if not folder.is_dir():
            return []
        out = []
        for entry in folder.iterdir():
            if entry.name.startswith("."):
                continue  # temporary files of atomic writes (and OS litter such as .DS_Store)
            m = _ACQ_NAME.match(entry.name)
            if m is None or entry.name != acquisition_filename(int(m.group(1))) or not entry.is_file():
                raise InputError(f"unexpected {str(entry)!r} in the run's {ACQUISITIONS_DIR}/ folder; acquisition "
                                 "files are named NNNNNN.npz (the index, six digits): move anything else elsewhere")
            out.append((int(m.group(1)), entry))
        return sorted(out)

    def _peek(self, index: int, file: Path) -> None:
        """Cheap check that an acquisition file is a whole NPZ holding its own index (reads only the zip
        directory and the small arrays)."""
        try:
            with np.load(file, allow_pickle=False) as z:
                missing = [k for k in _REQUIRED_KEYS if k not in z.files]
                stored = z["index"] if "index" in z.files else None
                if stored is not None:
                    stored = stored.item()
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
            raise InputError(f"acquisition file {str(file)!r} is damaged or incomplete ({exc}); restore it from the "
                             f"original run, or delete it to acquire index {index} again on --resume") from None
        if missing:
            raise InputError(f"acquisition file {str(file)!r} lacks array(s) {', '.join(missing)}; restore it, or "
                             f"delete it to acquire index {index} again on --resume")
        if stored != index:
            raise InputError(f"acquisition file {str(file)!r} holds acquisition {stored}, not {index}; files of "
                             "acquisitions/ must not be renamed")

    def discard_temporary_files(self) -> list[Path]:
        """Delete the hidden temporary files that kills left in acquisitions/ (never counted; they only take
        space) and return their paths. Call it only while no other process writes to this run (``--resume``)."""
        folder = self.path / ACQUISITIONS_DIR
        if not folder.is_dir():
            return []
        stale = sorted(p for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith((".tmp", ".staged")))
        for p in stale:
            p.unlink(missing_ok=True)
        return stale

    def completed(self) -> np.ndarray:
        """Sorted indices of the acquisitions recorded so far (the files present; temporary files never count)."""
        return np.array([i for i, _ in self._files()], dtype=int)

    def missing(self) -> np.ndarray:
        """Sorted planned indices not yet recorded: what a resumed run still has to acquire."""
        if self.n_planned is None:
            raise InputError("this run's n_planned is unknown (run.json); cannot tell which acquisitions are missing")
        return np.setdiff1d(np.arange(self.n_planned), self.completed())

    def record(self, acq: Acquisition) -> None:
        """Write one acquisition atomically to ``acquisitions/NNNNNN.npz``. Refuses (InputError) an index that is
        already recorded: a file, once there, is never overwritten."""
        if not isinstance(acq, Acquisition):
            raise TypeError(f"record() takes an Acquisition, got {type(acq).__name__}")
        n = self.n_planned
        if n is not None and acq.index >= n:
            raise InputError(f"acquisition index {acq.index} is outside the plan (n_planned = {n})")
        folder = self.path / ACQUISITIONS_DIR
        final = folder / acquisition_filename(acq.index)
        refused = InputError(f"acquisition {acq.index} is already recorded in {str(final)!r}; a run never repeats "
                             "or overwrites an acquisition (resume from completed())")
        if final.exists():
            raise refused
        # Written completely under a hidden name first, then hard-linked into place: link() never replaces an
        # existing file, so even two processes resuming the same run cannot overwrite each other's acquisition.
        staged = folder / f".{final.name}.{os.getpid()}.staged"
        atomic_save_npz(staged, **acq.to_arrays())
        try:
            try:
                os.link(staged, final)
            except FileExistsError:
                raise refused from None
            except OSError:  # file system without hard links: the existence check above has to do
                if final.exists():
                    raise refused from None
                os.replace(staged, final)
        finally:
            staged.unlink(missing_ok=True)

    def load(self, index: int, *, rf: bool = True) -> Acquisition:
        """Acquisition ``index`` (InputError if it is not recorded or its file is damaged)."""
        file = self.path / ACQUISITIONS_DIR / acquisition_filename(index)
        if not file.is_file():
            raise InputError(f"acquisition {index} is not recorded in {str(self.path)!r}")
        return self._load(int(index), file, rf)

    def _load(self, index: int, file: Path, rf: bool) -> Acquisition:
        source = f"acquisition file {str(file)!r}"
        if rf:
            data = load_npz(file, _FILE_KEYS)  # reads and CRC-checks every array; InputError names the file
        else:
            try:
                with np.load(file, allow_pickle=False) as z:
                    data = {k: z[k] for k in z.files if k in _FILE_KEYS and k not in ("rf", "rf2")}
            except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
                raise InputError(f"{source} is damaged or incomplete ({exc}); restore it from the original run, "
                                 f"or delete it to acquire index {index} again on --resume") from None
        acq = Acquisition.from_arrays(data, source)
        if acq.index != index:
            raise InputError(f"{source} holds acquisition {acq.index}, not {index}; files of acquisitions/ must not "
                             "be renamed")
        return acq

    def acquisitions(self, *, rf: bool = True) -> list[Acquisition]:
        """Every recorded acquisition, sorted by index. ``rf=False`` skips reading the channel data (fast; each
        file is read once per RunDirectory, again only if it changed). A damaged file raises InputError naming
        it; nothing is skipped."""
        if rf:
            return [self._load(i, file, rf) for i, file in self._files()]
        out = []
        for i, file in self._files():
            st = file.stat()
            stamp = (st.st_mtime_ns, st.st_size)
            hit = self._headers.get(file.name)
            if hit is None or hit[0] != stamp:
                hit = self._headers[file.name] = (stamp, self._load(i, file, rf))
            out.append(hit[1])
        return out

    def observations(self, include_failed: bool = False, robot: str | None = None) -> Observations:
        """The observations table (docs/formats.md) of the ok acquisitions, in index order: pose = group, point,
        TCP pose, image_mm (NaN where unknown), range_mm; with ``robot`` (the arm's mapcal.kinematics name) also
        the joint readings q. ``include_failed`` also keeps the rows without an arrival (all-NaN image; not valid
        for the CSV table)."""
        from mapcal.calibration.observations import Observations  # scipy: only when needed

        rows = [a for a in self.acquisitions(rf=False) if a.ok or include_failed]
        obs = Observations.build(
            [a.group for a in rows], [a.point for a in rows],
            np.array([a.tcp_pose for a in rows], dtype=float).reshape(-1, 6),
            np.array([a.image_mm for a in rows], dtype=float).reshape(-1, 3),
            np.array([a.range_mm for a in rows], dtype=float),
            np.zeros(len(rows), bool),  # acquisitions are bi-plane or linear-array rows; midplane rows come from midplane.json
            None if robot is None else np.array([a.q for a in rows], dtype=float).reshape(-1, 6), robot,
        )
        if not rows or any(a.wavefront_mm is None for a in rows):  # a run recorded before they were stored
            return obs
        gain = None if any(a.offset_gain is None for a in rows) else np.array([a.offset_gain for a in rows])
        return obs.with_wavefront(np.array([a.wavefront_mm for a in rows]),
                                  (_stack([a.wavefront_sensitivity for a in rows]),
                                   _stack([a.wavefront_sensitivity2 for a in rows])), gain)

    def export_observations(self, path=None) -> Path:
        """Write observations.csv (docs/formats.md) of the ok acquisitions atomically, by default into the run
        directory (where ``mapcal calibrate RUN_DIR`` reads it). Returns its path."""
        obs = self.observations()
        if len(obs) == 0:
            raise InputError(f"run {str(self.path)!r} has no successful acquisition ({len(self.completed())} "
                             "recorded); there is no observations table to write")
        from mapcal.calibration.observations import write_observations_csv

        path = self.path / "observations.csv" if path is None else Path(path)
        write_observations_csv(path, obs)
        return path

    # -- decisions (adaptive protocol) ----------------------------------------------------------------------------
    def record_decision(self, doc: dict) -> Path:
        """Write the next decision ``decisions/NNNN.json`` (NNNN = ``doc["group"]``, four digits or more) atomically,
        before the group's first motion. Append-only: a decision, once stored, is never rewritten, and the groups
        are numbered 0, 1, 2, ... without gaps (InputError otherwise)."""
        group = doc.get("group") if isinstance(doc, dict) else None
        if isinstance(group, bool) or not isinstance(group, int) or group < 0:
            raise InputError(f"a decision needs a non-negative integer 'group', got {group!r}")
        n = len(self._decision_files())
        if group != n:
            raise InputError(f"decision for group {group} out of order: {n} decisions are stored (decisions/ is "
                             "append-only and numbered without gaps)")
        folder = self.path / DECISIONS_DIR
        folder.mkdir(exist_ok=True)
        path = folder / decision_filename(group)
        atomic_write_json(path, _jsonable(doc))
        return path

    def _decision_files(self) -> list[Path]:
        folder = self.path / DECISIONS_DIR
        if not folder.is_dir():
            return []
        files = []
        for entry in folder.iterdir():
            if entry.name.startswith("."):
                continue  # temporary files of atomic writes
            m = _DECISION_NAME.match(entry.name)
            if m is None or entry.name != decision_filename(int(m.group(1))):
                raise InputError(f"unexpected {str(entry)!r} in the run's {DECISIONS_DIR}/ folder; decision files are "
                                 "named NNNN.json (the group, four digits): move anything else elsewhere")
            files.append((int(m.group(1)), entry))
        files.sort()
        if [i for i, _ in files] != list(range(len(files))):
            raise InputError(f"{str(folder)!r} has gaps (groups {[i for i, _ in files]}); a decision file was removed: "
                             "restore it from a backup of the run")
        return [f for _, f in files]

    def decisions(self) -> list[dict]:
        """The stored decisions of the adaptive protocol, in group order (empty for a grid run)."""
        out = []
        for file in self._decision_files():
            doc = _read_json_file(file, "")
            if not isinstance(doc, dict) or doc.get("group") != len(out):
                raise InputError(f"{str(file)!r} is not decision {len(out)}; restore it from a backup of the run")
            out.append(doc)
        return out

    # -- other files ----------------------------------------------------------------------------------------------
    def write_json(self, name: str, obj) -> Path:
        """Write ``name`` (e.g. calibration.json, midplane.json, report.json) atomically into the run directory.
        NumPy arrays/scalars are converted; NaN and infinity become null. plan.json can be written once, if
        ``create`` was given an empty plan; the other files ``create`` writes are refused (they record how the
        run was made)."""
        if _check_json_name(name) == "plan.json":
            return self._set_plan(_jsonable(obj))
        if name in _RECORD_FILES:
            raise InputError(f"{name} is written once by RunDirectory.create (status.json by mark_complete)")
        path = self.path / name
        atomic_write_json(path, _jsonable(obj))
        return path

    def _set_plan(self, plan: dict) -> Path:
        """Store the plan of a run created with an empty one (the protocol plans after the midplane search).
        A plan, once stored, is fixed: acquisition indices refer to it. run.json's n_planned follows it."""
        path = self.path / "plan.json"
        current = _read_json_file(path, "") if path.is_file() else {}
        if current == plan:
            return path
        if current:
            raise InputError(f"{str(path)!r} already holds this run's plan; a run's plan cannot change once set "
                             "(its acquisitions are numbered by it): start a new run for a new plan")
        n = _n_planned(plan, None)
        if n is not None:
            if self.run.get("n_planned") not in (None, n):
                raise InputError(f"the plan has {n} acquisitions but the run was created for {self.run['n_planned']}")
            done = self.completed()
            if done.size and done[-1] >= n:
                raise InputError(f"the plan has {n} acquisitions but acquisition {done[-1]} is already recorded")
        atomic_write_json(path, plan)
        self.plan_json = plan
        if n is not None and self.run.get("n_planned") != n:
            self.run = {**self.run, "n_planned": n}
            atomic_write_json(self.path / "run.json", self.run)
        return path

    def read_json(self, name: str):
        """Read a JSON file of the run directory; InputError if it is missing or not valid JSON."""
        return _read_json_file(self.path / _check_json_name(name), f"run {str(self.path)!r} has no {name} yet")

    def status(self) -> dict | None:
        """The last status.json (``status``, ``message``, ``updated``, ``n_completed``, ``n_planned``) or None."""
        path = self.path / "status.json"
        return _read_json_file(path, "") if path.is_file() else None

    def mark_complete(self, status: str, message: str = "") -> None:
        """Write status.json: "running" (acquiring; left as is by a kill), "complete", or "stopped" (protective
        stop, lost connection, user interrupt...) with a message the CLI shows with the resume command."""
        if status not in STATUSES:
            raise InputError(f"status must be one of {', '.join(STATUSES)}, got {status!r}")
        atomic_write_json(self.path / "status.json", {
            "status": status,
            "message": str(message),
            "updated": _utc_now(),
            "n_completed": int(len(self.completed())),
            "n_planned": self.n_planned,
        })
