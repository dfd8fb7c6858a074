"""Read and write the dataset interchange layout of docs/dataset.md: one folder per session.

========================  =====================================================================
file                      columns
========================  =====================================================================
``ft.csv`` (required)     ``t,fx,fy,fz,tx,ty,tz`` and optional ``temp_c``
``tracker.csv``           ``t,x,y,z,qw,qx,qy,qz`` (T-Mac pose in the tracker frame)
``robot.csv``             ``t,x,y,z,qw,qx,qy,qz`` and optional ``j1..j6`` (deg) (flange in base)
``meta.toml``             ``[frames]``: ``tmac_to_sensor``, ``flange_to_sensor``,
                          ``gravity_in_tracker``; ``[ft]``: ``frame``, ``moment_point``
========================  =====================================================================

At least one of ``tracker.csv`` and ``robot.csv`` must exist. Columns may come in any order;
they are written in the order above. Rules enforced on reading, each failure a
:class:`~ftbridge.errors.DatasetError` naming the file, the line number (the header is line 1),
the 1-based data row (line minus one) and the column:

- every row has one field per header column, each a decimal number (``1``, ``-2.5e-3``); no
  NaN, no infinity, no empty lines;
- ``t`` ascends strictly within each file. Equal ``t`` *within* a file is rejected even in a
  static-pose table: such a table has one averaged row per pose, and pose ``k`` carries the
  same ``t`` in every file, so it is the files' ``t`` columns that are equal, not consecutive
  rows (see :func:`ftbridge.estimator.dwell.static_poses`);
- quaternions have unit norm within :data:`~ftbridge.estimator.frames.UNIT_QUATERNION_TOLERANCE`
  and are normalised (rows already unit to 1e-12 are kept bit for bit, so that a write/read
  round trip is exact);
- the time spans of all the files have a common part.

With ``on_bad_row="skip"`` a bad data row is left out instead and recorded in
:attr:`Dataset.skipped` (file, line, row, column, reason), so that nothing is dropped silently;
errors that concern a whole file (header, ``meta.toml``, time overlap) always raise.

Parsing is vectorised (``numpy.loadtxt`` over the whole file); when that fails the file is
bisected to find the bad lines. A clean 1e6-row ``ft.csv`` (134 MB) reads in about 2 s.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import DatasetError
from ftbridge.estimator.frames import (
    UNIT_QUATERNION_TOLERANCE,
    check_transform,
    pose_from_xyz_quat,
    pose_to_xyz_quat,
)
from ftbridge.estimator.wrench_frames import (
    MAX_POSE_GAP_S,
    WrenchFrame,
    pose_gap_s,
    sensor_rotations,
    wrench_in_sensor_frame,
)
from ftbridge.schema import FiniteTable, SchemaError, Table, validate

FloatArray = NDArray[np.float64]

FT_FILE = "ft.csv"
TRACKER_FILE = "tracker.csv"
ROBOT_FILE = "robot.csv"
META_FILE = "meta.toml"

FT_COLUMNS = ("t", "fx", "fy", "fz", "tx", "ty", "tz")
TEMPERATURE_COLUMN = "temp_c"
POSE_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz")
JOINT_COLUMNS = ("j1", "j2", "j3", "j4", "j5", "j6")
_QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")

#: Nominal direction of gravity in the tracker frame when ``meta.toml`` does not give one.
DEFAULT_GRAVITY_IN_TRACKER = (0.0, 0.0, -1.0)

#: A unit vector or quaternion whose norm is this close to 1 is stored unchanged.
_EXACTLY_UNIT = 1e-12

#: Rows formatted per string operation when writing (bounds the memory of a write).
_WRITE_CHUNK_ROWS = 65536

#: A field that is a plain decimal number (used only to name the bad column of a bad row).
_NUMBER = re.compile(
    r"[ \t]*[+-]?(?:\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?|inf|infinity|nan)[ \t]*",
    re.ASCII | re.IGNORECASE,
)

OnBadRow = Literal["raise", "skip"]


# --------------------------------------------------------------------------------------------
# Typed tables
# --------------------------------------------------------------------------------------------


def _frozen_array(value: ArrayLike, name: str, shape: tuple[int | None, ...]) -> FloatArray:
    """``value`` as a read-only float64 array of ``shape`` (None: any length) with finite
    entries."""
    a = np.array(value, dtype=np.float64)
    if a.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, a.shape, strict=True)
    ):
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinity")
    a.flags.writeable = False
    return a


def _check_time(t: FloatArray, name: str) -> None:
    if t.size == 0:
        raise ValueError(f"{name}: a table needs at least one row")
    out_of_order = t[1:] <= t[:-1]  # compared, not subtracted: no overflow near 1e308
    if np.any(out_of_order):
        i = int(np.argmax(out_of_order)) + 1
        raise ValueError(f"{name}: t must ascend strictly, but t[{i}] = {t[i]!r} <= {t[i - 1]!r}")


def _check_rows(name: str, n_rows: int, **arrays: FloatArray | None) -> None:
    for key, a in arrays.items():
        if a is not None and a.shape[0] != n_rows:
            raise ValueError(f"{name}: {key} has {a.shape[0]} rows, t has {n_rows}")


def _normalised(v: FloatArray, name: str) -> FloatArray:
    """Rows of ``v`` scaled to unit norm; rows already unit to 1e-12 are returned unchanged.

    Raises ``ValueError`` for a row whose norm is off 1 by more than the unit tolerance.
    """
    with np.errstate(over="ignore"):  # a huge component gives an infinite norm: rejected
        norm = np.linalg.norm(v, axis=-1, keepdims=True)
    off = np.abs(norm - 1.0)
    if np.any(off > UNIT_QUATERNION_TOLERANCE):
        worst = float(off.max())
        raise ValueError(f"{name} is not of unit length (|norm - 1| = {worst:.3g} > 1e-3)")
    # v <- v / |v|, only where |v| differs from 1 by more than rounding
    return np.asarray(np.where(off > _EXACTLY_UNIT, v / norm, v), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ForceTorqueTable:
    """The raw wrench stream of ``ft.csv``, in the sensor frame S.

    Parameters
    ----------
    t : array_like, shape (N,)
        Host-clock time stamps (s), strictly ascending.
    wrench : array_like, shape (N, 6)
        ``(fx, fy, fz, tx, ty, tz)`` in N and N*m.
    temp_c : array_like, shape (N,), optional
        Sensor temperature (degrees Celsius).
    """

    t: FloatArray
    wrench: FloatArray
    temp_c: FloatArray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", _frozen_array(self.t, "ft.t", (None,)))
        object.__setattr__(self, "wrench", _frozen_array(self.wrench, "ft.wrench", (None, 6)))
        if self.temp_c is not None:
            object.__setattr__(self, "temp_c", _frozen_array(self.temp_c, "ft.temp_c", (None,)))
        _check_time(self.t, "ft")
        _check_rows("ft", self.t.size, wrench=self.wrench, temp_c=self.temp_c)

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True, eq=False)
class PoseTable:
    """A pose stream: ``tracker.csv`` (T-Mac in the tracker frame, ``A_LT_T``) or
    ``robot.csv`` (flange in the robot base frame, ``A_B_F``).

    Parameters
    ----------
    t : array_like, shape (N,)
        Host-clock time stamps (s), strictly ascending.
    xyz : array_like, shape (N, 3)
        Positions in metres.
    q_wxyz : array_like, shape (N, 4)
        Unit quaternions, scalar first; normalised on construction (norm within 1e-3 of 1).
    joints_deg : array_like, shape (N, 6), optional
        Joint angles ``j1..j6`` in degrees (``robot.csv`` only).
    """

    t: FloatArray
    xyz: FloatArray
    q_wxyz: FloatArray
    joints_deg: FloatArray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", _frozen_array(self.t, "pose.t", (None,)))
        object.__setattr__(self, "xyz", _frozen_array(self.xyz, "pose.xyz", (None, 3)))
        q = _normalised(_frozen_array(self.q_wxyz, "pose.q_wxyz", (None, 4)), "pose.q_wxyz")
        object.__setattr__(self, "q_wxyz", _frozen_array(q, "pose.q_wxyz", (None, 4)))
        if self.joints_deg is not None:
            joints = _frozen_array(self.joints_deg, "pose.joints_deg", (None, 6))
            object.__setattr__(self, "joints_deg", joints)
        _check_time(self.t, "pose")
        _check_rows(
            "pose", self.t.size, xyz=self.xyz, q_wxyz=self.q_wxyz, joints_deg=self.joints_deg
        )

    def __len__(self) -> int:
        return int(self.t.size)

    def transforms(self) -> FloatArray:
        """The poses as homogeneous transforms.

        Returns
        -------
        ndarray, shape (N, 4, 4)
        """
        return pose_from_xyz_quat(self.xyz, self.q_wxyz)


def _optional_transform(value: ArrayLike | None, name: str) -> FloatArray | None:
    if value is None:
        return None
    A = check_transform(value, name)
    if A.shape != (4, 4):
        raise ValueError(f"{name} must be one (4, 4) transform, got shape {A.shape}")
    A = A.copy()
    A.flags.writeable = False
    return A


@dataclass(frozen=True, eq=False)
class Meta:
    """Known transforms and hints of ``meta.toml``.

    Parameters
    ----------
    tmac_to_sensor : array_like, shape (4, 4), optional
        ``A_T_S``: the sensor frame in the T-Mac frame (pre-calibrated).
    flange_to_sensor : array_like, shape (4, 4), optional
        ``A_F_S``: the sensor frame in the flange frame, if known (identity: ``robot.csv``
        already gives the sensor frame).
    gravity_in_tracker : array_like, shape (3,)
        Nominal unit direction of gravity in the tracker frame.

    Notes
    -----
    The file stores a transform as position and quaternion. A transform read from the file
    is built from them; writing it converts back, which reproduces the matrix to within a few
    units in the last place (1e-16), not bit for bit. Everything else round-trips exactly.
    """

    tmac_to_sensor: FloatArray | None = None
    flange_to_sensor: FloatArray | None = None
    gravity_in_tracker: FloatArray = field(
        default_factory=lambda: np.array(DEFAULT_GRAVITY_IN_TRACKER)
    )

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "tmac_to_sensor", _optional_transform(self.tmac_to_sensor, "tmac_to_sensor")
        )
        object.__setattr__(
            self,
            "flange_to_sensor",
            _optional_transform(self.flange_to_sensor, "flange_to_sensor"),
        )
        g = _frozen_array(self.gravity_in_tracker, "gravity_in_tracker", (3,))
        g = _frozen_array(_normalised(g, "gravity_in_tracker"), "gravity_in_tracker", (3,))
        object.__setattr__(self, "gravity_in_tracker", g)


@dataclass(frozen=True)
class RecordedWrench(FiniteTable):
    """How ``ft.csv`` gives the wrench: the ``[ft]`` section of ``meta.toml``.

    Parameters
    ----------
    frame : {"sensor", "base", "tracker"}
        The axes the wrench is expressed in: the sensor's (the default), the robot base's
        (turned with ``robot.csv`` and ``flange_to_sensor``) or the tracker's (with
        ``tracker.csv`` and ``tmac_to_sensor``).
    moment_point : tuple of 3 float
        The point the moments are taken about, in the sensor frame (m); the sensor origin
        by default.
    """

    frame: WrenchFrame = "sensor"
    moment_point: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SkippedRow:
    """A data row left out in lenient reading, or the first bad row of a strict read.

    ``line`` is the line number in the file (the header is line 1); ``row`` the 1-based
    data row (``line - 1``); ``column`` the offending column, or None when the row as a whole
    is malformed (empty, wrong number of fields).
    """

    file: str
    line: int
    row: int
    column: str | None
    reason: str

    def __str__(self) -> str:
        return self.describe(self.file)

    def describe(self, file: str) -> str:
        """The row's location and reason, naming the file as ``file`` (e.g. its full path)."""
        where = f"{file}: line {self.line} (data row {self.row})"
        if self.column is not None:
            where += f", column '{self.column}'"
        return f"{where}: {self.reason}"


def _time_span_problem(spans: dict[str, tuple[float, float]]) -> str | None:
    """A message when the files' time spans ``[t_first, t_last]`` have no common part."""
    start = max(a for a, _ in spans.values())
    end = min(b for _, b in spans.values())
    if start <= end:
        return None
    covers = ", ".join(f"{name} covers [{a!r}, {b!r}] s" for name, (a, b) in spans.items())
    return f"the streams have no time in common: {covers}"


@dataclass(frozen=True, eq=False)
class Dataset:
    """One session: the wrench stream, at least one pose stream, meta data, skipped rows.

    Parameters
    ----------
    ft : ForceTorqueTable
    tracker : PoseTable, optional
        T-Mac poses ``A_LT_T``; carries no joint angles.
    robot : PoseTable, optional
        Flange poses ``A_B_F``.
    meta : Meta
    skipped : tuple of SkippedRow
        Rows left out by a lenient read, in file order, file by file; then the rows of
        ``ft.csv`` without a pose (outside the pose stream, or in a gap of it) when its
        wrench had to be turned into the sensor frame.
    ft_recorded_frame : {"sensor", "base", "tracker"}
        The frame ``ft.csv`` gave the wrench in (``[ft] frame``); ``ft`` holds it in S
        about the sensor origin whatever that was.
    """

    ft: ForceTorqueTable
    tracker: PoseTable | None = None
    robot: PoseTable | None = None
    meta: Meta = field(default_factory=Meta)
    skipped: tuple[SkippedRow, ...] = ()
    ft_recorded_frame: WrenchFrame = "sensor"

    def __post_init__(self) -> None:
        if self.tracker is None and self.robot is None:
            raise ValueError("a dataset needs a tracker or a robot pose stream (or both)")
        if self.tracker is not None and self.tracker.joints_deg is not None:
            raise ValueError("the tracker stream carries no joint angles")
        problem = _time_span_problem(self.time_spans())
        if problem is not None:
            raise ValueError(problem)
        object.__setattr__(self, "skipped", tuple(self.skipped))

    def time_spans(self) -> dict[str, tuple[float, float]]:
        """``{file name: (first t, last t)}`` of every stream present."""
        tables: dict[str, ForceTorqueTable | PoseTable | None] = {
            FT_FILE: self.ft,
            TRACKER_FILE: self.tracker,
            ROBOT_FILE: self.robot,
        }
        return {
            name: (float(table.t[0]), float(table.t[-1]))
            for name, table in tables.items()
            if table is not None
        }

    def skipped_by_file(self) -> dict[str, int]:
        """Number of skipped rows per file name (files without skipped rows are absent)."""
        return dict(Counter(row.file for row in self.skipped))


# --------------------------------------------------------------------------------------------
# CSV parsing
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _TableSpec:
    file_name: str
    required: tuple[str, ...]
    optional_groups: tuple[tuple[str, ...], ...]


_FT_SPEC = _TableSpec(FT_FILE, FT_COLUMNS, ((TEMPERATURE_COLUMN,),))
_TRACKER_SPEC = _TableSpec(TRACKER_FILE, POSE_COLUMNS, ())
_ROBOT_SPEC = _TableSpec(ROBOT_FILE, POSE_COLUMNS, (JOINT_COLUMNS,))


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DatasetError(f"{path}: cannot be read ({err.strerror or err})") from err
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise DatasetError(f"{path}: not UTF-8 text (bad byte at offset {err.start})") from None
    return text.replace("\r\n", "\n")


def _parse_header(path: Path, header: str, spec: _TableSpec) -> list[str]:
    names = [name.strip() for name in header.split(",")]
    where = f"{path}: line 1 (header)"
    if header.strip() == "":
        raise DatasetError(f"{where}: empty; expected the columns {','.join(spec.required)}")
    allowed = set(spec.required).union(*spec.optional_groups)
    for position, name in enumerate(names, start=1):
        if name not in allowed:
            raise DatasetError(
                f"{where}, column {position} '{name}': unknown column; "
                f"allowed are {', '.join(sorted(allowed))}"
            )
    duplicates = sorted(name for name, count in Counter(names).items() if count > 1)
    if duplicates:
        raise DatasetError(f"{where}: duplicate columns {', '.join(duplicates)}")
    missing = [name for name in spec.required if name not in names]
    if missing:
        raise DatasetError(f"{where}: missing required columns {', '.join(missing)}")
    for group in spec.optional_groups:
        present = [name for name in group if name in names]
        if present and len(present) != len(group):
            absent = [name for name in group if name not in names]
            raise DatasetError(
                f"{where}: columns {', '.join(group)} come all together or not at all; "
                f"missing {', '.join(absent)}"
            )
    return names


def _loadtxt(lines: list[str], n_columns: int) -> FloatArray | None:
    """Parse lines of comma-separated numbers in one go; None when any line is bad."""
    if not any(line.strip() for line in lines):
        return None  # nothing but blank lines (which loadtxt would warn about)
    try:
        values = np.loadtxt(lines, delimiter=",", comments=None, dtype=np.float64, ndmin=2)
    except ValueError:
        return None
    # loadtxt passes over empty lines; a row count that differs means the block is not clean.
    if values.shape != (len(lines), n_columns):
        return None
    return np.asarray(values, dtype=np.float64)


def _diagnose(line: str, names: list[str]) -> tuple[str | None, str]:
    """Column (or None) and reason of a line that does not parse."""
    if line.strip() == "":
        return None, "empty line"
    fields = line.split(",")
    if len(fields) != len(names):
        return None, f"expected {len(names)} comma-separated fields, found {len(fields)}"
    for name, text in zip(names, fields, strict=True):
        if _NUMBER.fullmatch(text) is None:
            shown = text if len(text) <= 40 else text[:37] + "..."
            return name, f"not a number: {shown!r}"
    return None, "the fields cannot be read as numbers"


def _parse_lines(
    lines: list[str], names: list[str]
) -> tuple[FloatArray, dict[int, tuple[str | None, str]]]:
    """Values (bad rows left NaN) and ``{row index: (column, reason)}`` of the bad rows.

    Parses everything at once; if that fails, bisects the plausible lines (right number of
    commas, not blank) down to the lines that do not parse on their own.
    """
    n = len(lines)
    n_columns = len(names)
    values = _loadtxt(lines, n_columns)
    if values is not None:
        return values, {}
    values = np.full((n, n_columns), np.nan)
    bad: set[int] = set()
    candidates: list[int] = []
    for i, line in enumerate(lines):
        if line.count(",") != n_columns - 1 or line.strip() == "":
            bad.add(i)
        else:
            candidates.append(i)
    stack = [(0, len(candidates))]
    while stack:
        start, stop = stack.pop()
        if start == stop:
            continue
        rows = candidates[start:stop]
        block = _loadtxt([lines[i] for i in rows], n_columns)
        if block is not None:
            values[rows] = block
        elif stop - start == 1:
            bad.add(rows[0])
        else:
            middle = (start + stop) // 2
            stack.extend([(middle, stop), (start, middle)])
    return values, {i: _diagnose(lines[i], names) for i in sorted(bad)}


def _check_values(
    values: FloatArray, names: list[str], bad: dict[int, tuple[str | None, str]]
) -> None:
    """Add to ``bad`` the rows with NaN/inf, non-unit quaternions or a ``t`` out of order.

    Each row is judged only if it passed the checks before; ``t`` must exceed the largest
    ``t`` of the good rows above it.
    """
    good = np.ones(values.shape[0], dtype=bool)
    good[list(bad)] = False
    finite = np.isfinite(values)
    for i in np.flatnonzero(good & ~finite.all(axis=1)):
        column = int(np.argmin(finite[i]))
        kind = "NaN" if math.isnan(values[i, column]) else "infinity"
        bad[int(i)] = names[column], f"{kind} is not allowed"
        good[i] = False
    if "qw" in names:
        q = values[:, [names.index(c) for c in _QUATERNION_COLUMNS]]
        with np.errstate(over="ignore"):  # a huge component gives an infinite norm: rejected
            norm = np.linalg.norm(q, axis=1)
        for i in np.flatnonzero(good & (np.abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE)):
            bad[int(i)] = (
                ",".join(_QUATERNION_COLUMNS),
                f"quaternion norm {norm[i]:.9g} is not 1 (tolerance 1e-3)",
            )
            good[i] = False
    rows = np.flatnonzero(good)
    t = values[rows, names.index("t")]
    if t.size > 1:
        # row r is in order iff t_r > max(t of the good rows above r)
        earlier_max = np.maximum.accumulate(t)[:-1]
        for k in np.flatnonzero(t[1:] <= earlier_max):
            bad[int(rows[k + 1])] = (
                "t",
                f"t = {float(t[k + 1])!r} does not exceed the t = {float(earlier_max[k])!r} "
                "of an earlier row (rows must ascend strictly)",
            )


def _read_table(
    path: Path, spec: _TableSpec, on_bad_row: OnBadRow
) -> tuple[dict[str, FloatArray], list[SkippedRow]]:
    """Columns ``{name: (N,) array}`` of the good rows and the skipped rows of one CSV file."""
    text = _read_text(path)
    header, _, body = text.partition("\n")
    names = _parse_header(path, header, spec)
    lines = body.split("\n")
    if lines[-1] == "":
        lines.pop()  # the newline that ends the last row
    if not lines:
        raise DatasetError(f"{path}: no data rows after the header")
    values, bad = _parse_lines(lines, names)
    _check_values(values, names, bad)
    skipped = [
        SkippedRow(spec.file_name, i + 2, i + 1, column, reason)
        for i, (column, reason) in sorted(bad.items())
    ]
    if skipped and on_bad_row == "raise":
        more = f" ({len(skipped) - 1} more bad rows follow)" if len(skipped) > 1 else ""
        raise DatasetError(f"{skipped[0].describe(str(path))}{more}")
    if len(skipped) == len(lines):
        raise DatasetError(f"{path}: none of the {len(lines)} data rows is valid")
    keep = np.ones(len(lines), dtype=bool)
    keep[list(bad)] = False
    kept = values[keep]
    return {name: kept[:, j] for j, name in enumerate(names)}, skipped


def _read_ft(path: Path, on_bad_row: OnBadRow) -> tuple[ForceTorqueTable, list[SkippedRow]]:
    columns, skipped = _read_table(path, _FT_SPEC, on_bad_row)
    wrench = np.stack([columns[c] for c in FT_COLUMNS[1:]], axis=1)
    return ForceTorqueTable(columns["t"], wrench, columns.get(TEMPERATURE_COLUMN)), skipped


def _read_pose(
    path: Path, spec: _TableSpec, on_bad_row: OnBadRow
) -> tuple[PoseTable, list[SkippedRow]]:
    columns, skipped = _read_table(path, spec, on_bad_row)
    xyz = np.stack([columns[c] for c in ("x", "y", "z")], axis=1)
    q = np.stack([columns[c] for c in _QUATERNION_COLUMNS], axis=1)
    joints = None
    if JOINT_COLUMNS[0] in columns:
        joints = np.stack([columns[c] for c in JOINT_COLUMNS], axis=1)
    return PoseTable(columns["t"], xyz, q, joints), skipped


# --------------------------------------------------------------------------------------------
# meta.toml
# --------------------------------------------------------------------------------------------

_TRANSFORM_KEYS = ("tmac_to_sensor", "flange_to_sensor")


@dataclass(frozen=True)
class _PoseEntry(FiniteTable):
    """A transform of ``[frames]``: ``{ xyz = [3 numbers], quat_wxyz = [4] }``."""

    xyz: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        q = _normalised(np.array(self.quat_wxyz), "quat_wxyz")  # raises unless unit
        object.__setattr__(self, "quat_wxyz", tuple(q.tolist()))

    def transform(self) -> FloatArray:
        """The transform ``(4, 4)``."""
        return pose_from_xyz_quat(self.xyz, self.quat_wxyz)


@dataclass(frozen=True)
class _FramesSection(FiniteTable):
    """``[frames]`` of ``meta.toml``: the file's form of :class:`Meta`."""

    tmac_to_sensor: _PoseEntry | None = None
    flange_to_sensor: _PoseEntry | None = None
    gravity_in_tracker: tuple[float, float, float] = DEFAULT_GRAVITY_IN_TRACKER

    def __post_init__(self) -> None:
        _normalised(np.array(self.gravity_in_tracker), "gravity_in_tracker")  # unit or raise

    def meta(self) -> Meta:
        """The frames as :class:`Meta` (transforms as matrices)."""
        A_T_S, A_F_S = (
            None if entry is None else entry.transform()
            for entry in (self.tmac_to_sensor, self.flange_to_sensor)
        )
        return Meta(A_T_S, A_F_S, np.array(self.gravity_in_tracker))


@dataclass(frozen=True)
class _MetaFile(Table):
    """``meta.toml``: ``[frames]`` and ``[ft]``."""

    frames: _FramesSection = field(default_factory=_FramesSection)
    ft: RecordedWrench = field(default_factory=RecordedWrench)


def _read_meta(path: Path) -> tuple[Meta, RecordedWrench]:
    text = _read_text(path)
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise DatasetError(f"{path}: invalid TOML: {err}") from None
    try:
        file = validate(_MetaFile, document)
    except SchemaError as err:
        lines = [str(p) for p in err.problems]
        shown = lines[0] if len(lines) == 1 else "invalid meta.toml:\n  " + "\n  ".join(lines)
        raise DatasetError(f"{path}: {shown}") from None
    return file.frames.meta(), file.ft


def _turned_to_sensor_frame(
    folder: Path,
    ft: ForceTorqueTable,
    ft_skipped: list[SkippedRow],
    recorded: RecordedWrench,
    meta: Meta,
    poses: dict[str, PoseTable],
) -> tuple[ForceTorqueTable, list[SkippedRow]]:
    """``ft.csv``'s wrench in S about the sensor origin (:mod:`.wrench_frames`), and the
    rows outside the pose stream's span, which cannot be turned."""
    gaps = np.zeros(len(ft))
    if recorded.frame == "sensor":
        R_X_S, inside = np.broadcast_to(np.eye(3), (len(ft), 3, 3)), np.ones(len(ft), bool)
    else:
        file, key = (ROBOT_FILE, "flange_to_sensor")
        if recorded.frame == "tracker":
            file, key = (TRACKER_FILE, "tmac_to_sensor")
        table, A_P_S = poses.get(file), getattr(meta, key)
        if table is None or A_P_S is None:
            raise DatasetError(
                f"{folder}: ft.frame = {recorded.frame!r} needs {file} and "
                f"[frames] {key} in {META_FILE}, to turn the wrench into the sensor frame"
            )
        R_X_S, inside = sensor_rotations(
            ft.t, table.t, table.transforms()[:, :3, :3], A_P_S[:3, :3]
        )
        gaps = pose_gap_s(ft.t, table.t)
    wrench = wrench_in_sensor_frame(ft.wrench[inside], R_X_S, recorded.moment_point)
    temp = None if ft.temp_c is None else ft.temp_c[inside]
    # the file lines of the rows read (the skipped ones are not in the table)
    bad = {row.row - 1 for row in ft_skipped}
    lines = [i for i in range(len(ft) + len(ft_skipped)) if i not in bad]
    outside = [
        SkippedRow(
            FT_FILE,
            lines[k] + 2,
            lines[k] + 1,
            "t",
            f"no {recorded.frame} pose at t = {float(ft.t[k])!r} to turn the wrench into "
            "the sensor frame ("
            + (
                "outside the pose stream's span"
                if np.isinf(gaps[k])
                else f"in a pose gap of {gaps[k]:.3g} s, longer than {MAX_POSE_GAP_S} s"
            )
            + ")",
        )
        for k in np.flatnonzero(~inside)
    ]
    if not inside.any():
        raise DatasetError(f"{folder}: no row of {FT_FILE} lies within the pose stream's span")
    return ForceTorqueTable(ft.t[inside], wrench, temp), outside


def _toml_list(v: FloatArray) -> str:
    # repr gives the shortest string that reads back to the same float, and is valid TOML.
    return "[" + ", ".join(repr(float(x)) for x in v) + "]"


def _format_meta(meta: Meta) -> str:
    lines = ["[frames]"]
    for key in _TRANSFORM_KEYS:
        A = getattr(meta, key)
        if A is not None:
            xyz, q = pose_to_xyz_quat(A)
            lines.append(f"{key} = {{ xyz = {_toml_list(xyz)}, quat_wxyz = {_toml_list(q)} }}")
    lines.append(f"gravity_in_tracker = {_toml_list(meta.gravity_in_tracker)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


def read_dataset(path: str | os.PathLike[str], *, on_bad_row: OnBadRow = "raise") -> Dataset:
    """Read a session folder in the docs/dataset.md layout.

    Parameters
    ----------
    path : path-like
        The session folder.
    on_bad_row : {"raise", "skip"}
        ``"raise"``: the first bad data row raises. ``"skip"``: bad rows are left out and
        listed in :attr:`Dataset.skipped`.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Naming the file, line, data row and column of what is wrong.
    """
    if on_bad_row not in ("raise", "skip"):
        raise ValueError(f"on_bad_row must be 'raise' or 'skip', got {on_bad_row!r}")
    folder = Path(path)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder")
    if not (folder / FT_FILE).is_file():
        raise DatasetError(f"{folder}: {FT_FILE} is missing; it is required")
    ft, skipped = _read_ft(folder / FT_FILE, on_bad_row)
    poses: dict[str, PoseTable] = {}
    for spec in (_TRACKER_SPEC, _ROBOT_SPEC):
        file = folder / spec.file_name
        if file.is_file():
            poses[spec.file_name], more = _read_pose(file, spec, on_bad_row)
            skipped += more
    if not poses:
        raise DatasetError(f"{folder}: neither {TRACKER_FILE} nor {ROBOT_FILE} exists; need one")
    meta, recorded = (
        _read_meta(folder / META_FILE)
        if (folder / META_FILE).is_file()
        else (Meta(), RecordedWrench())
    )
    tracker, robot = poses.get(TRACKER_FILE), poses.get(ROBOT_FILE)
    spans = {FT_FILE: (float(ft.t[0]), float(ft.t[-1]))}
    spans |= {name: (float(table.t[0]), float(table.t[-1])) for name, table in poses.items()}
    problem = _time_span_problem(spans)
    if problem is not None:
        raise DatasetError(f"{folder}: {problem}")
    if recorded.frame != "sensor" or any(v != 0.0 for v in recorded.moment_point):
        ft_skipped = [row for row in skipped if row.file == FT_FILE]
        ft, outside = _turned_to_sensor_frame(folder, ft, ft_skipped, recorded, meta, poses)
        skipped += outside
    return Dataset(ft, tracker, robot, meta, tuple(skipped), recorded.frame)


def _write_csv(path: Path, names: tuple[str, ...], columns: list[FloatArray]) -> None:
    table = np.column_stack(columns)
    # %.17g: 17 significant digits read back to the same float64, bit for bit
    row_format = ",".join(["%.17g"] * len(names)) + "\n"
    with path.open("w", encoding="utf-8", newline="\n") as out:
        out.write(",".join(names) + "\n")
        for start in range(0, table.shape[0], _WRITE_CHUNK_ROWS):
            chunk = table[start : start + _WRITE_CHUNK_ROWS]
            out.write((row_format * chunk.shape[0]) % tuple(chunk.ravel().tolist()))


def _write_pose(path: Path, table: PoseTable) -> None:
    names: tuple[str, ...] = POSE_COLUMNS
    columns = [table.t[:, None], table.xyz, table.q_wxyz]
    if table.joints_deg is not None:
        names += JOINT_COLUMNS
        columns.append(table.joints_deg)
    _write_csv(path, names, columns)


def write_dataset(dataset: Dataset, path: str | os.PathLike[str]) -> None:
    """Write ``dataset`` as a session folder in the docs/dataset.md layout.

    The folder is created if needed. The layout's files in it (``ft.csv``, ``tracker.csv``,
    ``robot.csv``, ``meta.toml``) are replaced, and a pose file the dataset does not have is
    removed, so that reading the folder gives back ``dataset`` (its ``skipped`` record aside);
    other files are left alone. Numbers are written with 17 significant digits.

    Parameters
    ----------
    dataset : Dataset
    path : path-like
        The session folder.
    """
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    ft = dataset.ft
    ft_names: tuple[str, ...] = FT_COLUMNS
    ft_columns = [ft.t[:, None], ft.wrench]
    if ft.temp_c is not None:
        ft_names += (TEMPERATURE_COLUMN,)
        ft_columns.append(ft.temp_c[:, None])
    _write_csv(folder / FT_FILE, ft_names, ft_columns)
    for name, table in ((TRACKER_FILE, dataset.tracker), (ROBOT_FILE, dataset.robot)):
        if table is None:
            (folder / name).unlink(missing_ok=True)
        else:
            _write_pose(folder / name, table)
    (folder / META_FILE).write_text(_format_meta(dataset.meta), encoding="utf-8")
