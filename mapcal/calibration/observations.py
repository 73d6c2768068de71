"""The one observation type: a table of acquisitions that the protocol writes, the CSV reader returns and every
estimator consumes (columns as in ../README.md, "Observations table")."""

from __future__ import annotations

import csv
import dataclasses
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mapcal.errors import InputError
from mapcal.fileio import atomic_write_text, input_file

from .geometry import pose_to_transform

TCP_COLUMNS = ("tcp_x", "tcp_y", "tcp_z", "tcp_rx", "tcp_ry", "tcp_rz")
IMAGE_COLUMNS = ("lateral_mm", "axial_mm", "elevation_mm")
REQUIRED_COLUMNS = ("pose", "point", *TCP_COLUMNS, "lateral_mm")
ALL_COLUMNS = (*REQUIRED_COLUMNS, "axial_mm", "elevation_mm", "range_mm")
MIDPLANE_COLUMN = "midplane"  # optional: 1 for a midplane row, 0 for any other
Q_COLUMNS = tuple(f"q{i}" for i in range(6))  # optional: the arm's joint readings (rad), every row

#: two acquisitions of one pose group may differ in TCP orientation by at most this much (deg); more means
#: the robot did not make a pure translation and the virtual phantom would be wrong.
PURE_TRANSLATION_TOL_DEG = 0.1


@dataclass(frozen=True)
class Observations:
    """Acquisitions, one row each.

    pose:      (n,) int, pose-group id (one probe orientation; rows differ only by robot translations)
    point:     (n,) int, index of the virtual point in its group
    tcp_pose:  (n, 6) ur_rtde TCP pose in Base, metres and rotation vector (rad)
    image_mm:  (n, 3) active point in the image frame (lateral x, axial y, elevation z), mm, NaN if unknown
    range_mm:  (n,) distance from the linear array's axis, sqrt(y^2 + z^2), mm
    midplane_flag: (n,) bool, which rows are midplane rows, or None for a table that does not say (then the
               legacy rule of ``midplane``)
    q:         (n, 6) the arm's joint readings (rad) at each row, or None (a table without them: the CSV file)
    robot:     the arm those readings are of (a mapcal.kinematics.TABLES name), None without ``q``
    wavefront_mm: (n, 2, 3) per row and array (first, second) the wavefront offset, its SD and its derivative by a
               common range scale (mm, mapcal.acoustics.wavefront; NaN where not fitted), or None (a table without
               them: the CSV file)
    wavefront_sensitivity: (first (n, m), second (n, m2) or None) d offset / d(element path), or None
    offset_gain: (n, 3) per row what one range offset of every path does to its segmented position: d(lateral,
               range, 0) (linear-array rows) or d(lateral, axial, elevation) (bi-plane rows) per mm (NaN where not
               known), or None
    """

    pose: np.ndarray
    point: np.ndarray
    tcp_pose: np.ndarray
    image_mm: np.ndarray
    range_mm: np.ndarray
    midplane_flag: np.ndarray | None = None
    q: np.ndarray | None = None
    robot: str | None = None
    wavefront_mm: np.ndarray | None = None
    wavefront_sensitivity: tuple | None = None
    offset_gain: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.pose)
        shapes = {"point": (n,), "tcp_pose": (n, 6), "image_mm": (n, 3), "range_mm": (n,)}
        if self.midplane_flag is not None:
            shapes["midplane_flag"] = (n,)
        if self.q is not None:
            shapes["q"] = (n, 6)
            if self.robot is None:
                raise ValueError("Observations.q needs the robot whose joint readings they are")
        if self.wavefront_mm is not None:
            shapes["wavefront_mm"] = (n, 2, 3)
        if self.offset_gain is not None:
            shapes["offset_gain"] = (n, 3)
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Observations.{name} has shape {np.shape(getattr(self, name))}, expected {shape}")

    @classmethod
    def build(cls, pose, point, tcp_pose, image_mm, range_mm=None, midplane=None, q=None, robot=None) -> "Observations":
        """Build from arrays; ``range_mm`` defaults to sqrt(y^2 + z^2) where both are known; ``midplane`` (n,) bool
        marks the midplane rows (None: the legacy rule, see ``Observations.midplane``); ``q`` (n, 6) rad the joint
        readings of ``robot`` (or None)."""
        image_mm = np.asarray(image_mm, dtype=float).reshape(-1, 3)
        derived = np.hypot(image_mm[:, 1], image_mm[:, 2])
        if range_mm is None:
            range_mm = derived
        else:
            range_mm = np.where(np.isfinite(range_mm), np.asarray(range_mm, dtype=float), derived)
        return cls(
            np.asarray(pose, dtype=int).reshape(-1),
            np.asarray(point, dtype=int).reshape(-1),
            np.asarray(tcp_pose, dtype=float).reshape(-1, 6),
            image_mm,
            range_mm,
            None if midplane is None else np.asarray(midplane, dtype=bool).reshape(-1),
            None if q is None else np.asarray(q, dtype=float).reshape(-1, 6),
            None if q is None else robot,
        )

    def __len__(self) -> int:
        return len(self.pose)

    @property
    def full(self) -> np.ndarray:
        """(n,) bool: rows whose 3-D image position is known (bi-plane rows and midplane rows)."""
        return np.isfinite(self.image_mm).all(axis=1)

    @property
    def is_linear(self) -> bool:
        """True when some rows know only lateral and range (a linear-array or a mixed table)."""
        return not bool(self.full.all())

    @property
    def midplane(self) -> np.ndarray:
        """(n,) bool: midplane rows (the element found in the linear array's midplane), as marked
        (``midplane_flag``, the table's ``midplane`` column); for a table without the mark the legacy rule,
        elevation exactly 0 and axial equal to range."""
        if self.midplane_flag is not None:
            return self.full & self.midplane_flag
        return self.full & (self.image_mm[:, 2] == 0.0) & (self.image_mm[:, 1] == self.range_mm)

    @property
    def tcp_to_base_mm(self) -> np.ndarray:
        """(n, 4, 4) TCP-to-Base transforms ``T_base_tcp`` with the translation in mm."""
        return pose_to_transform(self.tcp_pose)

    def subset(self, mask) -> "Observations":
        flag = None if self.midplane_flag is None else self.midplane_flag[mask]
        q = None if self.q is None else self.q[mask]
        wf = None if self.wavefront_mm is None else self.wavefront_mm[mask]
        sens = None if self.wavefront_sensitivity is None else \
            tuple(None if a is None else a[mask] for a in self.wavefront_sensitivity)
        gain = None if self.offset_gain is None else self.offset_gain[mask]
        return Observations(self.pose[mask], self.point[mask], self.tcp_pose[mask], self.image_mm[mask],
                            self.range_mm[mask], flag, q, self.robot, wf, sens, gain)

    def with_wavefront(self, wavefront_mm, sensitivity=None, offset_gain=None) -> "Observations":
        """A copy with the wavefront offsets (n, 2, 3), their sensitivities and the rows' offset gains (n, 3)
        (see the class docstring)."""
        return dataclasses.replace(self, wavefront_mm=np.asarray(wavefront_mm, float).reshape(len(self), 2, 3),
                                   wavefront_sensitivity=sensitivity,
                                   offset_gain=None if offset_gain is None else np.asarray(offset_gain, float))

    def select_poses(self, pose_ids) -> "Observations":
        return self.subset(np.isin(self.pose, pose_ids))

    def group_ids(self) -> np.ndarray:
        return np.unique(self.pose)


def check_pure_translations(obs: Observations, tol_deg: float = PURE_TRANSLATION_TOL_DEG) -> None:
    """Raise InputError when the rows of a pose group differ in TCP orientation by more than ``tol_deg``."""
    ids, first = np.unique(obs.pose, return_index=True)
    ref = Rotation.from_rotvec(obs.tcp_pose[first[np.searchsorted(ids, obs.pose)], 3:])
    angle = np.degrees((ref.inv() * Rotation.from_rotvec(obs.tcp_pose[:, 3:])).magnitude())
    bad = angle > tol_deg
    if bad.any():
        i = int(np.argmax(angle))
        raise InputError(
            f"pose group {obs.pose[i]} is not a set of pure translations: row {i} is rotated {angle[i]:.3f} deg "
            f"from the group's first row (tolerance {tol_deg} deg); give each orientation its own pose id"
        )


#: largest |value| accepted in an image column (mm) and a TCP rotation-vector component (rad): anything larger is
#: not a measurement (1e300 would overflow the estimators' arithmetic)
MAX_IMAGE_MM = 1e4
MAX_ROTVEC_RAD = 100.0
MAX_ID = 2**53  # pose and point ids are integers of magnitude below 2^53 (exact in float64 and int64)


def _parse_cell(text: str, column: str, row: int) -> float:
    text = text.strip()
    if text == "":
        return np.nan
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"row {row}, column {column!r}: {text!r} is not a number") from None
    if not np.isfinite(value):
        raise InputError(f"row {row}, column {column!r}: {text!r} is not a finite number; leave unknown cells empty")
    return value


def read_observations_csv(path: str | os.PathLike, robot: str | None = None) -> Observations:
    """Read an observations table (docs/formats.md); with ``robot`` (the arm, a mapcal.kinematics name) also its
    joint-reading columns q0-q5 where the table has them. Raises InputError naming the problem."""
    path = input_file(path, "observations file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{str(path)!r} is not a UTF-8 CSV file") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise InputError(f"{str(path)!r} is empty; expected a header row with {', '.join(REQUIRED_COLUMNS)}") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"{str(path)!r} lacks column(s) {', '.join(missing)}; the header must name "
            f"{', '.join(REQUIRED_COLUMNS)} and, as needed, axial_mm, elevation_mm, range_mm"
        )
    index = {c: header.index(c) for c in ALL_COLUMNS if c in header}
    rows = [r for r in reader if any(cell.strip() for cell in r)]
    if not rows:
        raise InputError(f"{str(path)!r} has a header but no rows")
    values = {c: np.full(len(rows), np.nan) for c in ALL_COLUMNS}
    for i, r in enumerate(rows, start=2):
        if len(r) < len(header):
            raise InputError(f"row {i} has {len(r)} cells, the header has {len(header)}")
        for c, j in index.items():
            values[c][i - 2] = _parse_cell(r[j], c, i)
    for c in REQUIRED_COLUMNS:
        empty = np.flatnonzero(np.isnan(values[c]))
        if empty.size:
            raise InputError(f"row {empty[0] + 2}, column {c!r} is empty; it is required in every row")
    for c in ("pose", "point"):
        if np.any(values[c] != np.round(values[c])):
            row = int(np.flatnonzero(values[c] != np.round(values[c]))[0]) + 2
            raise InputError(f"row {row}, column {c!r} must be an integer id")
        if np.any(np.abs(values[c]) >= MAX_ID):
            row = int(np.flatnonzero(np.abs(values[c]) >= MAX_ID)[0]) + 2
            raise InputError(f"row {row}, column {c!r}: id {r_cell(rows, header, row, c)} is too large; ids must be "
                             f"integers of magnitude below 2^53")
    for c in (*IMAGE_COLUMNS, "range_mm"):
        big = np.abs(np.nan_to_num(values[c])) > MAX_IMAGE_MM
        if big.any():
            row = int(np.flatnonzero(big)[0]) + 2
            raise InputError(f"row {row}, column {c!r}: {r_cell(rows, header, row, c)} mm is beyond "
                             f"{MAX_IMAGE_MM:g} mm; image positions are in mm from the probe")
    for c in TCP_COLUMNS[3:]:
        big = np.abs(values[c]) > MAX_ROTVEC_RAD
        if big.any():
            row = int(np.flatnonzero(big)[0]) + 2
            raise InputError(f"row {row}, column {c!r}: {r_cell(rows, header, row, c)} is not a rotation-vector "
                             f"component in radians (|value| <= {MAX_ROTVEC_RAD:g})")
    image = np.stack([values[c] for c in IMAGE_COLUMNS], axis=1)
    partial = np.isnan(image[:, 1:]).any(axis=1)
    no_range = partial & np.isnan(values["range_mm"])
    if no_range.any():
        row = int(np.flatnonzero(no_range)[0]) + 2
        raise InputError(f"row {row}: range_mm is required where axial_mm or elevation_mm is empty")
    half = partial & np.isfinite(image[:, 1:]).any(axis=1)
    image[half, 1:] = np.nan  # a row knows either both axial and elevation or neither
    tcp = np.stack([values[c] for c in TCP_COLUMNS], axis=1)
    if np.any(np.abs(tcp[:, :3]) > 10.0):
        row = int(np.flatnonzero(np.abs(tcp[:, :3]).max(axis=1) > 10.0)[0]) + 2
        raise InputError(f"row {row}: TCP position over 10 m; tcp_x, tcp_y, tcp_z are in metres, not mm")
    midplane = None
    if MIDPLANE_COLUMN in header:
        j = header.index(MIDPLANE_COLUMN)
        cells = [r[j].strip() for r in rows]
        bad = [i for i, cell in enumerate(cells) if cell not in ("0", "1")]
        if bad:
            raise InputError(f"row {bad[0] + 2}, column {MIDPLANE_COLUMN!r}: {cells[bad[0]]!r} must be 1 (a midplane "
                             "row) or 0")
        midplane = np.array([cell == "1" for cell in cells])
        flat = midplane & partial
        if flat.any():
            raise InputError(f"row {int(np.flatnonzero(flat)[0]) + 2}: a midplane row (midplane = 1) needs axial_mm "
                             "and elevation_mm (axial = range, elevation 0)")
    _refuse_duplicates(values, path)
    q = None
    if robot is not None and all(c in header for c in Q_COLUMNS):
        q = np.array([[_parse_cell(r[header.index(c)], c, i) for c in Q_COLUMNS] for i, r in enumerate(rows, start=2)])
        if np.isnan(q).any():
            raise InputError(f"row {int(np.flatnonzero(np.isnan(q).any(axis=1))[0]) + 2}: a q0-q5 cell is empty; "
                             "a table with joint readings has them in every row")
    return Observations.build(values["pose"], values["point"], tcp, image, values["range_mm"], midplane, q, robot)


def r_cell(rows: list, header: list, row: int, column: str) -> str:
    """The text of ``column`` in table row ``row`` (1-based, header = 1), as the user wrote it."""
    return rows[row - 2][header.index(column)].strip()


def _refuse_duplicates(values: dict, path: Path) -> None:
    """InputError for two rows with the same pose, point and values: a copied row would count one measurement
    twice (and shrink the reported SDs by 1/sqrt(2)). A repeated measurement has its own values and is kept."""
    table = np.stack([values[c] for c in ALL_COLUMNS], axis=1)
    _, first, counts = np.unique(np.nan_to_num(table, nan=np.inf), axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = np.sort(first[counts > 1])[0]
        same = np.flatnonzero((np.nan_to_num(table, nan=np.inf) == np.nan_to_num(table[dup], nan=np.inf)).all(axis=1))
        raise InputError(f"{str(path)!r}: rows {same[0] + 2} and {same[1] + 2} are identical (pose "
                         f"{int(values['pose'][dup])}, point {int(values['point'][dup])}, same TCP pose and image "
                         "values); a duplicated row counts one measurement twice: delete the copy")


def observations_to_csv_text(obs: Observations) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["pose", "point", *TCP_COLUMNS, *IMAGE_COLUMNS, "range_mm", MIDPLANE_COLUMN,
                     *(Q_COLUMNS if obs.q is not None else ())])
    midplane = obs.midplane
    for i in range(len(obs)):
        cells = [str(int(obs.pose[i])), str(int(obs.point[i]))]
        cells += [repr(float(v)) for v in obs.tcp_pose[i]]
        cells += ["" if np.isnan(v) else repr(float(v)) for v in (*obs.image_mm[i], obs.range_mm[i])]
        cells.append("1" if midplane[i] else "0")
        cells += [] if obs.q is None else [repr(float(v)) for v in obs.q[i]]
        writer.writerow(cells)
    return out.getvalue()


def write_observations_csv(path: str | os.PathLike, obs: Observations) -> None:
    atomic_write_text(path, observations_to_csv_text(obs))
