"""Safe, atomic file I/O: every write goes to a temporary file in the same folder and is renamed into place,
so a reader (or a resumed run) never sees half a file. NPZ files are read with ``allow_pickle=False``, only the
keys asked for, and each member's declared size is checked before it is inflated.

File modes: every file written here gets the mode an ordinary ``open()`` would give it (0666 minus the umask,
0644 with the usual umask 022), the same as the files other libraries write into a run (run.rrd, residuals.png).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

from mapcal.errors import InputError


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open(path, "w") gives; mkstemp alone would give 0600


def input_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` as a Path if it is a readable regular file; InputError naming what is wrong otherwise (missing,
    a directory, below something that is not a directory, unreadable)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {str(path)!r} is a directory; give a file")
    if not path.exists():
        below = next((p for p in path.parents if p.exists()), None)
        if below is not None and not below.is_dir():
            raise InputError(f"{what} {str(path)!r} does not exist: {str(below)!r} is a file, not a directory")
        raise InputError(f"{what} {str(path)!r} does not exist")
    if not path.is_file():
        raise InputError(f"{what} {str(path)!r} is not a regular file")
    if not os.access(path, os.R_OK):
        raise InputError(f"{what} {str(path)!r} is not readable (permissions)")
    return path


def run_directory_of(path: str | os.PathLike) -> Path | None:
    """The mapcal run directory (a folder with run.json) that ``path`` lies in or is, else None."""
    p = Path(os.path.abspath(path))
    for folder in (p, *p.parents):
        if (folder / "run.json").is_file():
            return folder
    return None


def output_file(path: str | os.PathLike, what: str = "--out") -> Path:
    """Check, before any work, that a single output file can be written at ``path``; InputError otherwise.

    The rule (docs/run-directory.md, "What mapcal never overwrites"): an output file may replace an existing
    regular file the user named, but never lies inside a mapcal run directory (a run's files are the run's
    own), is never a directory, and its folder must exist or be creatable and writable."""
    path = Path(path)
    if str(path) == "" or path.name in ("", ".", ".."):
        raise InputError(f"{what} {str(path)!r} is not a file name")
    if path.is_dir():
        raise InputError(f"{what} {str(path)!r} is an existing directory; give a file name")
    if path.exists() and not path.is_file():
        raise InputError(f"{what} {str(path)!r} exists and is not a regular file")
    run = run_directory_of(path.parent)
    if run is not None:
        raise InputError(f"{what} {str(path)!r} lies inside the run directory {str(run)!r}; a run's files are "
                         "written only by the run itself: write this file elsewhere")
    _writable_folder(path.parent, what, path)
    return path


def _writable_folder(folder: Path, what: str, target: Path) -> None:
    """The nearest existing ancestor of ``folder`` is a writable directory (``folder`` itself may be created)."""
    existing = next((p for p in (folder, *folder.parents) if p.exists()), Path("."))
    if not existing.is_dir():
        raise InputError(f"{what} {str(target)!r} cannot be written: {str(existing)!r} is a file, not a directory")
    try:  # the real test (permissions, read-only or special file systems, root): create a file there
        fd, probe = tempfile.mkstemp(dir=existing, prefix=".mapcal-probe.", suffix=".tmp")
    except OSError as exc:
        raise InputError(f"{what} {str(target)!r} cannot be written: no file can be created in {str(existing)!r} "
                         f"({exc.strerror})") from None
    os.close(fd)
    os.unlink(probe)


def output_folder(path: str | os.PathLike, what: str) -> Path:
    """A folder to write files into (it may exist and hold files, or be created): not a file, not below a file,
    writable; InputError otherwise."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{what} {str(path)!r} is a file, not a directory")
    _writable_folder(path, what, path)
    return path


def output_directory(path: str | os.PathLike, what: str = "--out") -> Path:
    """Check, before any work, that ``path`` can become a new run directory: it does not exist or is an empty
    directory, and it can be created; InputError otherwise (an existing run is never overwritten or mixed into)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{what} {str(path)!r} exists and is not a directory; choose a new output directory")
    if path.is_dir() and any(p.name != ".lock" for p in path.iterdir()):
        hint = (f"; to continue that run use mapcal run --resume {str(path)}" if (path / "run.json").is_file()
                else "; choose a new or empty output directory")
        raise InputError(f"refusing to write into non-empty directory {str(path)!r}{hint}")
    inside = run_directory_of(path.parent)
    if inside is not None:
        raise InputError(f"{what} {str(path)!r} lies inside the run directory {str(inside)!r}; choose a folder "
                         "outside any run")
    _writable_folder(path if path.is_dir() else path.parent, what, path)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename), mode as open() would give it."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable across a power cut (where the platform allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def atomic_save_npz(path: str | os.PathLike, **arrays) -> None:
    """Save arrays to an ``.npz`` atomically; object arrays are refused."""
    for name, value in arrays.items():
        if np.asarray(value).dtype == object:
            raise ValueError(f"refusing to save object array {name!r}: mapcal files never hold pickled objects")
    buf = io.BytesIO()
    archive = zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED, allowZip64=True)  # what np.savez writes
    try:
        for name, value in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
        archive.close()
    except BaseException:
        # a stop signal (KeyboardInterrupt) that lands while zipfile opens a member leaves the archive marked as
        # being written, and its close (np.savez's, or the garbage collector's) then raises a ValueError that hides
        # the stop: the in-memory archive is dropped instead; nothing was written to disk
        archive.fp = None
        raise
    atomic_write_bytes(path, buf.getvalue())


#: largest uncompressed size of one NPZ member that mapcal inflates (bytes); larger members are refused before
#: any of their data is read (an 8 MB file can declare a 6 GiB member)
MAX_NPZ_MEMBER_BYTES = 4 << 30


def _member_size(z: zipfile.ZipFile, info: zipfile.ZipInfo, source: str, limit: int) -> None:
    """Refuse a member whose declared size (zip directory, and the .npy header's shape x dtype) exceeds ``limit``."""
    if info.file_size > limit:
        raise InputError(f"{source}: array {info.filename[:-4]!r} would take {info.file_size / 2**20:.0f} MiB "
                         f"unpacked, over the {limit / 2**20:.0f} MiB limit of one array")
    with z.open(info) as f:
        try:
            version = np.lib.format.read_magic(f)
            shape, _, dtype = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                               else np.lib.format.read_array_header_2_0(f))
        except ValueError as exc:
            raise InputError(f"{source}: array {info.filename[:-4]!r} is not a NumPy array ({exc})") from None
    if dtype.hasobject:
        raise InputError(f"{source}: array {info.filename[:-4]!r} holds Python objects (pickled); mapcal reads "
                         "plain numeric arrays only")
    n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if n_bytes > limit:
        raise InputError(f"{source}: array {info.filename[:-4]!r} declares shape {tuple(shape)} of {dtype} "
                         f"({n_bytes / 2**20:.0f} MiB), over the {limit / 2**20:.0f} MiB limit of one array")


def load_npz(path: str | os.PathLike, keys=None, *, limit: int = MAX_NPZ_MEMBER_BYTES) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` (``keys``: only those, where present; None: all), read with ``allow_pickle=False``
    after checking every wanted member's declared size against ``limit``; InputError names what is wrong."""
    path = input_file(path)
    source = repr(str(path))
    if not zipfile.is_zipfile(path):
        raise InputError(f"{source} is not an NPZ file (an NPZ is a zip archive of .npy arrays; save it with numpy.savez)")
    try:
        with zipfile.ZipFile(path) as z:
            members = {i.filename[:-4]: i for i in z.infolist() if i.filename.endswith(".npy")}
            wanted = list(members) if keys is None else [k for k in keys if k in members]
            for k in wanted:
                _member_size(z, members[k], source, limit)
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in wanted}
    except InputError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise InputError(f"{source} holds pickled objects; save plain numeric arrays only") from None
        raise InputError(f"{source} is not a readable NPZ file: {exc}") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise InputError(f"{source} is not a readable NPZ file: {exc}") from None
