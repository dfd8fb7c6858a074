"""Recordings to and from the docs/dataset.md layout: ``ftbridge export`` and ``ftbridge import``.

:func:`export_recording` turns the input topics of an MCAP recording into a session folder::

    input/ft       -> ft.csv        t,fx,fy,fz,tx,ty,tz[,temp_c]    every sample
    input/tracker  -> tracker.csv   t,x,y,z,qw,qx,qy,qz             samples with a pose
    input/robot    -> robot.csv     t,x,y,z,qw,qx,qy,qz[,j1..j6]    every sample
    calibration    -> meta.toml     A_T_S, A_F_S, gravity direction (when one is given)

with ``t`` the acquisition time of each sample on the host clock, in seconds, as the
pipeline times it: a record with a device clock (every driver's: ``ft_sequence``, the
tracker's own time, EGM ``tm``) through its stream's clock model
(:class:`~ftbridge.daemon.runtime.clock.StreamClock`), so that records received together (several
in one TCP read, a burst of backlog) keep the times they were measured at; a record without
one at its receive time. Where ``t`` would not ascend (records without a device clock that
share a receive time, a clock model re-acquiring) it is moved 1 ns past the row before and
counted (``ExportSummary.retimed``): no row is dropped for its time. :func:`import_dataset`
does the reverse into the same topics, with ``host_ns`` the ``t`` of each row in whole
nanoseconds. A recording holds more than the layout: what the layout has no column for
(device sequence numbers and clocks, raw counts, status words, ``tm_ms``, EGM sessions,
tracker rows without a pose) is not exported, and import synthesises it: sequence numbers
are the row indices, device times are absent (so the pipeline times samples by ``host_ns``
alone), status words are 0 (tracker: ``ALL_OK`` with a valid 6D status), the EGM ``tm_ms``
is the host time in ms modulo 2**32, the session 0. Nothing is dropped silently: rows and
values the layout cannot hold (a tracker sample without a pose; an optional column present
in only some rows) are counted in the returned summaries.

Round trips:

- ``export(import(D))`` gives back ``D``: the tables bit for bit (``write_dataset`` writes
  17 significant digits, which read back to the same float64) as long as every ``t`` is a
  whole number of nanoseconds (``ImportSummary.t_rounded`` counts the rows that are not,
  moved by less than 0.5 ns), and ``meta.toml`` byte for byte (import keeps its text in
  the recording's metadata). A folder that ``write_dataset`` wrote comes back byte for byte.
- ``import(export(R))`` keeps every value the layout holds: the acquisition times as
  ``host_ns`` (exactly while they are below ``2**52`` ns, about 52 days of host uptime),
  wrenches, temperatures, positions, joints, and quaternions (normalised if their norm was
  off 1 by more than 1e-12, counted).

:class:`RecordingWriter` writes a recording in one go, in the caller's thread, in the
recorder's file layout but with nothing taken from a clock: equal messages give equal
bytes. Import and replay write through it.
"""

from __future__ import annotations

import itertools
from array import array
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Self

import numpy as np
from numpy.typing import NDArray

from ftbridge import __version__
from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.offline.recording_reader import Recording, RecordingError
from ftbridge.daemon.runtime.clock import ClockConfig, stream_clock
from ftbridge.daemon.runtime.recorder import DAEMON_CHANNELS, METADATA_NAME, Channel, start_writer
from ftbridge.daemon.wire.messages import (
    ForceTorqueInput,
    Message,
    RobotInput,
    TrackerInput,
    TrackerPoseStatus,
    device_time_ns,
    encode_protobuf,
)
from ftbridge.daemon.wire.topics import TOPIC_INPUT_FT, TOPIC_INPUT_ROBOT, TOPIC_INPUT_TRACKER
from ftbridge.drivers.emscon_codec import MeasurementStatus, RotationStatus, encode_rotation_status
from ftbridge.errors import DatasetError, FtBridgeError
from ftbridge.estimator.dataset import (
    FT_FILE,
    META_FILE,
    ROBOT_FILE,
    TRACKER_FILE,
    Dataset,
    ForceTorqueTable,
    Meta,
    OnBadRow,
    PoseTable,
    SkippedRow,
    read_dataset,
    write_dataset,
)
from ftbridge.estimator.frames import UNIT_QUATERNION_TOLERANCE

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The recording's metadata key under which import keeps the text of ``meta.toml``.
META_TOML_KEY = "dataset.meta_toml"
#: Input topics in the order that ties in time are written and replayed: poses first.
INPUT_TOPICS = (TOPIC_INPUT_TRACKER, TOPIC_INPUT_ROBOT, TOPIC_INPUT_FT)

_NS_PER_S = 1_000_000_000
_NS_PER_MS = 1_000_000
_UINT32_MODULUS = 2**32
#: A quaternion whose norm is this close to 1 is written unchanged (as PoseTable does).
_EXACTLY_UNIT = 1e-12
#: ``lRotationStatus`` of an imported tracker row: a valid 6D measurement.
_VALID_6D = encode_rotation_status(RotationStatus(status_6d_valid=True))

_NO_POSE = "no pose: tracker status {status}"
_NOT_UNIT = "quaternion norm off 1 by more than 1e-3"


class RecordingWriteError(FtBridgeError):
    """A recording file cannot be created or written; the message names the file."""


# --- writing recordings ----------------------------------------------------------------


class RecordingWriter:
    """Write one MCAP recording synchronously, in the layout of the daemon's recorder.

    Every schema is registered with encoding ``"protobuf"`` and the ``FileDescriptorSet`` of
    ``proto/ftbridge.proto``, every channel with message encoding ``"protobuf"``, and the
    file carries an ``ftbridge`` metadata record, so the reader (and Foxglove) open it as
    they open a recorder's file. Unlike :class:`~ftbridge.daemon.runtime.recorder.Recorder` it takes
    nothing from a clock: chunks close by size only, publish times and metadata are the
    caller's, so the same calls give the same bytes.

    Parameters
    ----------
    path : Path
        The file to create; it must not exist.
    channels : sequence of Channel
        Every topic that will be written (default: the daemon's).
    metadata : mapping of str to str, optional
        The ``ftbridge`` metadata record, beside ``version``.
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.

    Raises
    ------
    RecordingWriteError
        If the file exists or cannot be created.
    """

    def __init__(
        self,
        path: Path,
        *,
        channels: Sequence[Channel] = DAEMON_CHANNELS,
        metadata: Mapping[str, str] | None = None,
        chunk_size: int = 1 << 20,
    ) -> None:
        self.path = path
        try:
            self._stream: BinaryIO = path.open("xb")
        except OSError as err:
            raise RecordingWriteError(f"{path}: cannot create the recording: {err}") from err
        self._types = {channel.topic: channel.message_type for channel in channels}
        self.counts: Counter[str] = Counter()
        try:
            self._writer, ids = start_writer(self._stream, channels, chunk_size)
            self._channel_ids = {
                channel.topic: channel_id for channel, channel_id in zip(channels, ids, strict=True)
            }
            self._sequences = {channel.topic: itertools.count() for channel in channels}
            self._writer.add_metadata(METADATA_NAME, {**(metadata or {}), "version": __version__})
        except BaseException:
            self.discard()
            raise

    def write(
        self,
        topic: str,
        sample: Message,
        *,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Write one message.

        Parameters
        ----------
        topic : str
            One of the writer's channels.
        sample : Message
            Of the channel's message type.
        log_time_ns : int, optional
            Default: the sample's ``host_ns`` (inputs) or ``t_ns`` (outputs).
        publish_time_ns : int, optional
            Default: the log time.
        sequence : int, optional
            Default: the channel's own counter (0, 1, ...).
        """
        expected = self._types.get(topic)
        if expected is None:
            raise ValueError(f"{topic!r} is not a channel of this recording")
        if type(sample) is not expected:
            raise ValueError(f"{topic} holds {expected.__name__}, got {type(sample).__name__}")
        if log_time_ns is None:
            inputs = ForceTorqueInput | TrackerInput | RobotInput
            log_time_ns = sample.host_ns if isinstance(sample, inputs) else sample.t_ns
        count = next(self._sequences[topic])
        try:
            self._writer.add_message(
                channel_id=self._channel_ids[topic],
                log_time=log_time_ns,
                data=encode_protobuf(sample),
                publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                sequence=(count if sequence is None else sequence) & 0xFFFF_FFFF,
            )
        except OSError as err:
            raise RecordingWriteError(f"{self.path}: write failed: {err}") from err
        self.counts[topic] += 1

    def close(self) -> None:
        """Write the summary and footer and close the file."""
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
            self._stream.close()
        except OSError as err:
            self.discard()
            raise RecordingWriteError(f"{self.path}: cannot finish the recording: {err}") from err

    def discard(self) -> None:
        """Close and delete the file (after a failure: no half-written recording is left)."""
        self._stream.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self.discard()


# --- export ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_recording` wrote and what the layout could not hold.

    Attributes
    ----------
    directory : Path
    rows : mapping of str to int
        Data rows written per file (``ft.csv``, ``tracker.csv``, ``robot.csv``).
    skipped : mapping of str to mapping of str to int
        Rows left out per file, by reason (tracker samples without a pose, robot
        quaternions far from unit length).
    values_left_out : mapping of str to int
        Optional columns present in only some rows are not written: ``"ft.csv temp_c"``,
        ``"robot.csv j1..j6"`` -> how many rows had the value.
    normalised : mapping of str to int
        Rows per file whose quaternion was normalised (norm off 1 by more than 1e-12).
    retimed : mapping of str to int
        Rows per file whose time was moved 1 ns past the row before, where it would not
        have ascended.
    """

    directory: Path
    rows: Mapping[str, int]
    skipped: Mapping[str, Mapping[str, int]]
    values_left_out: Mapping[str, int] = field(default_factory=dict)
    normalised: Mapping[str, int] = field(default_factory=dict)
    retimed: Mapping[str, int] = field(default_factory=dict)

    def describe(self) -> str:
        """One line per file: rows written and everything left out."""
        lines = []
        for name, rows in self.rows.items():
            parts = [f"{name}: {rows} rows"]
            parts += [f"{n} skipped ({why})" for why, n in self.skipped.get(name, {}).items()]
            if self.normalised.get(name):
                parts.append(f"{self.normalised[name]} quaternions normalised")
            if self.retimed.get(name):
                parts.append(f"{self.retimed[name]} moved 1 ns to ascend")
            lines.append(", ".join(parts))
        for what, n in self.values_left_out.items():
            lines.append(f"{what}: left out, present in only {n} rows")
        return "\n".join(lines)


class _StreamRows:
    """One stream's rows as they arrive: acquisition times, values, an optional column."""

    def __init__(self, file_name: str, width: int, optional: str, optional_width: int) -> None:
        self.file_name = file_name
        self._width = width
        self._optional = optional
        self._optional_width = optional_width
        self._clock = stream_clock(ClockConfig())  # as the pipeline times this stream
        self.host_ns = array("q")
        self.values = array("d")
        self.extra = array("d")
        self.with_extra = 0  # rows whose optional value fits the column
        self.offered_extra = 0  # rows that carried an optional value
        self.retimed = 0  # rows moved 1 ns past the one before
        self.skipped: Counter[str] = Counter()

    def time(self, host_ns: int, device_time_ns: int | None) -> int:
        """A record's acquisition time on the host clock (every record goes through here,
        in order, so the clock model sees what the pipeline saw)."""
        if device_time_ns is None:
            return host_ns
        return self._clock.update(device_time_ns, host_ns)

    def add(self, t_ns: int, values: Iterable[float], extra: Sequence[float] = ()) -> None:
        """Append a row at ``t_ns``, moved 1 ns past the row before (and counted) if it
        would not ascend."""
        if self.host_ns and t_ns <= self.host_ns[-1]:
            t_ns = self.host_ns[-1] + 1
            self.retimed += 1
        self.host_ns.append(t_ns)
        self.values.extend(values)
        self.offered_extra += bool(extra)
        if extra and len(extra) == self._optional_width:
            self.extra.extend(extra)
            self.with_extra += 1
        else:
            self.extra.extend([np.nan] * self._optional_width)

    def __len__(self) -> int:
        return len(self.host_ns)

    def seconds(self) -> FloatArray:
        # t = host_ns / 1e9, correctly rounded (host_ns < 2**53 converts to float exactly)
        return np.frombuffer(self.host_ns, dtype=np.int64).astype(np.float64) / _NS_PER_S

    def table_values(self) -> FloatArray:
        return np.frombuffer(self.values, dtype=np.float64).reshape(-1, self._width)

    def optional_column(self, left_out: dict[str, int]) -> FloatArray | None:
        """The optional column if every row has it; otherwise None, counted in ``left_out``."""
        if len(self) and self.with_extra == len(self):
            return np.frombuffer(self.extra, dtype=np.float64).reshape(-1, self._optional_width)
        if self.offered_extra:
            left_out[f"{self.file_name} {self._optional}"] = self.offered_extra
        return None


def _recorded_meta_text(recording: Recording) -> str | None:
    for file in recording.files:
        text = file.metadata.get(META_TOML_KEY)
        if text is not None:
            return text
    return None


def _meta_from_calibration(calibration: Calibration) -> Meta:
    return Meta(
        tmac_to_sensor=calibration.A_T_S,
        flange_to_sensor=calibration.A_F_S,
        gravity_in_tracker=calibration.payload.gravity_dir,
    )


def _pose_table(rows: _StreamRows, left_out: dict[str, int]) -> PoseTable | None:
    if not len(rows):
        return None
    values = rows.table_values()
    joints = rows.optional_column(left_out) if rows.file_name == ROBOT_FILE else None
    return PoseTable(rows.seconds(), values[:, :3], values[:, 3:], joints)


def export_recording(
    recording: Path | Sequence[Path], directory: Path, *, calibration: Calibration | None = None
) -> ExportSummary:
    """Write a recording's inputs as a docs/dataset.md session folder.

    Parameters
    ----------
    recording : Path or sequence of Path
        An MCAP file, a folder of them or a list (see
        :class:`~ftbridge.daemon.offline.recording_reader.Recording`).
    directory : Path
        The session folder; created if needed, its layout files replaced.
    calibration : Calibration, optional
        Gives ``meta.toml`` (``A_T_S``, ``A_F_S``, gravity direction). Without one, the
        ``meta.toml`` an import stored in the recording is written back, else the default.

    Returns
    -------
    ExportSummary

    Raises
    ------
    RecordingError
        If the recording cannot be read, or holds no ``input/ft`` samples.
    DatasetError
        If its inputs do not make a dataset (no pose stream, no common time span).
    """
    ft = _StreamRows(FT_FILE, 6, "temp_c", 1)
    tracker = _StreamRows(TRACKER_FILE, 7, "", 0)
    robot = _StreamRows(ROBOT_FILE, 7, "j1..j6", 6)
    normalised: Counter[str] = Counter()
    with Recording(recording) as opened:
        meta_text = _recorded_meta_text(opened)
        for recorded in opened.samples(topics=INPUT_TOPICS):
            sample = recorded.sample
            if isinstance(sample, ForceTorqueInput | TrackerInput | RobotInput):
                device_ns = device_time_ns(sample)
            if isinstance(sample, ForceTorqueInput):
                temp_c = (sample.temp_c,) if sample.HasField("temp_c") else ()
                ft.add(ft.time(sample.host_ns, device_ns), sample.wrench, temp_c)
            elif isinstance(sample, TrackerInput):
                t_ns = tracker.time(sample.host_ns, device_ns)
                if sample.status != TrackerPoseStatus.OK:
                    status = TrackerPoseStatus(sample.status).name.lower()
                    tracker.skipped[_NO_POSE.format(status=status)] += 1
                    continue
                tracker.add(t_ns, (*sample.position, *sample.quaternion_wxyz))
                normalised[TRACKER_FILE] += _off_unit(sample.quaternion_wxyz) > _EXACTLY_UNIT
            elif isinstance(sample, RobotInput):
                t_ns = robot.time(sample.host_ns, device_ns)
                off = _off_unit(sample.quaternion_wxyz)
                if off > UNIT_QUATERNION_TOLERANCE:
                    robot.skipped[_NOT_UNIT] += 1
                    continue
                robot.add(t_ns, (*sample.position, *sample.quaternion_wxyz), sample.joints_deg)
                normalised[ROBOT_FILE] += off > _EXACTLY_UNIT
            else:
                raise RecordingError(
                    f"{recorded.topic} holds {type(sample).__name__}, not an input record"
                )
    if not len(ft):
        raise RecordingError(
            f"{recording}: no {TOPIC_INPUT_FT} samples; export needs the recorded F/T inputs"
        )
    left_out: dict[str, int] = {}
    temp = ft.optional_column(left_out)
    try:
        dataset = Dataset(
            ForceTorqueTable(ft.seconds(), ft.table_values(), None if temp is None else temp[:, 0]),
            _pose_table(tracker, left_out),
            _pose_table(robot, left_out),
            _meta_from_calibration(calibration) if calibration is not None else Meta(),
        )
    except ValueError as err:
        raise DatasetError(f"{recording}: the inputs do not make a dataset: {err}") from err
    write_dataset(dataset, directory)
    if calibration is None and meta_text is not None:
        (directory / META_FILE).write_text(meta_text, encoding="utf-8")
    streams = (ft, tracker, robot)
    return ExportSummary(
        directory=directory,
        rows={s.file_name: len(s) for s in streams if len(s)},
        skipped={s.file_name: dict(s.skipped) for s in streams if s.skipped},
        values_left_out=left_out,
        normalised={name: n for name, n in normalised.items() if n},
        retimed={s.file_name: s.retimed for s in streams if s.retimed},
    )


def _off_unit(q: Sequence[float]) -> float:
    """``| |q| - 1 |``."""
    return abs(float(np.linalg.norm(q)) - 1.0)


# --- import ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_dataset` wrote.

    Attributes
    ----------
    recording : Path
    messages : mapping of str to int
        Messages written per topic.
    t_rounded : mapping of str to int
        Rows per file whose ``t`` was not a whole number of nanoseconds (rounded to one).
    skipped : tuple of SkippedRow
        Rows left out by a lenient read (``on_bad_row="skip"``).
    """

    recording: Path
    messages: Mapping[str, int]
    t_rounded: Mapping[str, int] = field(default_factory=dict)
    skipped: tuple[SkippedRow, ...] = ()

    def describe(self) -> str:
        """One line per topic, then what was rounded or skipped."""
        lines = [f"{topic}: {n} messages" for topic, n in self.messages.items()]
        lines += [f"{name}: {n} t values rounded to whole ns" for name, n in self.t_rounded.items()]
        lines += [str(row) for row in self.skipped]
        return "\n".join(lines)


def host_ns_from_seconds(t: FloatArray) -> tuple[IntArray, int]:
    """Whole nanoseconds whose ``ns / 1e9`` gives back ``t``, and how many rows had none.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Seconds on the host clock.

    Returns
    -------
    host_ns : ndarray of int64, shape (N,)
        ``rint(t * 1e9)``, or the neighbour of it that converts back to ``t`` exactly.
    rounded : int
        Rows whose ``t`` is no whole number of nanoseconds (``host_ns`` is the nearest).
    """
    nearest = np.rint(t * _NS_PER_S).astype(np.int64)
    host_ns = nearest.copy()
    exact = host_ns.astype(np.float64) / _NS_PER_S == t
    # t * 1e9 carries a rounding error of up to t * 1e9 * 2**-53: one ns for long uptimes.
    for step in (-1, 1):
        candidate = nearest + step
        hit = ~exact & (candidate.astype(np.float64) / _NS_PER_S == t)
        host_ns[hit] = candidate[hit]
        exact |= hit
    return host_ns, int(np.count_nonzero(~exact))


@dataclass(frozen=True)
class _ImportStream:
    """One table of the folder: its topic, host times, and how row ``i`` becomes a record."""

    topic: str
    host_ns: IntArray
    record: Callable[[int, int], Message]  # (row, host_ns) -> input record


def _ft_stream(table: ForceTorqueTable, host_ns: IntArray) -> _ImportStream:
    wrench, temp_c = table.wrench, table.temp_c

    def record(i: int, ns: int) -> ForceTorqueInput:
        return ForceTorqueInput(
            host_ns=ns,
            sequence=i,
            device_time_ns=None,
            wrench=tuple(wrench[i].tolist()),
            temp_c=None if temp_c is None else float(temp_c[i]),
        )

    return _ImportStream(TOPIC_INPUT_FT, host_ns, record)


def _tracker_stream(table: PoseTable, host_ns: IntArray) -> _ImportStream:
    xyz, q_wxyz = table.xyz, table.q_wxyz

    def record(i: int, ns: int) -> TrackerInput:
        return TrackerInput(
            host_ns=ns,
            sequence=i,
            device_time_ns=None,
            status=TrackerPoseStatus.OK,
            position=tuple(xyz[i].tolist()),
            quaternion_wxyz=tuple(q_wxyz[i].tolist()),
            measurement_status=MeasurementStatus.ALL_OK,
            rotation_status=_VALID_6D,
        )

    return _ImportStream(TOPIC_INPUT_TRACKER, host_ns, record)


def _robot_stream(table: PoseTable, host_ns: IntArray) -> _ImportStream:
    xyz, q_wxyz, joints = table.xyz, table.q_wxyz, table.joints_deg

    def record(i: int, ns: int) -> RobotInput:
        return RobotInput(
            host_ns=ns,
            sequence=i,
            tm_ms=ns // _NS_PER_MS % _UINT32_MODULUS,
            device_time_ns=None,
            position=tuple(xyz[i].tolist()),
            quaternion_wxyz=tuple(q_wxyz[i].tolist()),
            joints_deg=() if joints is None else tuple(joints[i].tolist()),
        )

    return _ImportStream(TOPIC_INPUT_ROBOT, host_ns, record)


def import_dataset(
    directory: Path, recording: Path, *, on_bad_row: OnBadRow = "raise"
) -> ImportSummary:
    """Write a docs/dataset.md session folder as an MCAP recording of the daemon's input topics.

    Parameters
    ----------
    directory : Path
        The session folder (read with :func:`~ftbridge.estimator.dataset.read_dataset`).
    recording : Path
        The MCAP file to create; it must not exist.
    on_bad_row : {"raise", "skip"}
        As in ``read_dataset``; skipped rows are listed in the summary.

    Returns
    -------
    ImportSummary

    Raises
    ------
    DatasetError
        If the folder is not a valid session (naming file, row and column).
    RecordingWriteError
        If the recording cannot be created.
    """
    dataset = read_dataset(directory, on_bad_row=on_bad_row)
    meta_file = directory / META_FILE
    metadata = {"source": f"import {directory.name}"}
    if meta_file.is_file():
        metadata[META_TOML_KEY] = meta_file.read_text(encoding="utf-8")
    t_rounded: dict[str, int] = {}

    def stream_times(name: str, t: FloatArray) -> IntArray:
        host_ns, t_rounded[name] = host_ns_from_seconds(t)
        return host_ns

    streams = [_ft_stream(dataset.ft, stream_times(FT_FILE, dataset.ft.t))]
    if dataset.tracker is not None:
        times = stream_times(TRACKER_FILE, dataset.tracker.t)
        streams.append(_tracker_stream(dataset.tracker, times))
    if dataset.robot is not None:
        streams.append(_robot_stream(dataset.robot, stream_times(ROBOT_FILE, dataset.robot.t)))
    # One time line: by host time, ties in INPUT_TOPICS order (poses first), then by row.
    stream_of = np.concatenate([np.full(s.host_ns.size, k) for k, s in enumerate(streams)])
    row_of = np.concatenate([np.arange(s.host_ns.size) for s in streams])
    all_ns = np.concatenate([s.host_ns for s in streams])
    rank_of = np.array([INPUT_TOPICS.index(s.topic) for s in streams])[stream_of]
    order = np.lexsort((row_of, rank_of, all_ns))
    with RecordingWriter(recording, metadata=metadata) as writer:
        for k, i, ns in zip(
            stream_of[order].tolist(), row_of[order].tolist(), all_ns[order].tolist(), strict=True
        ):
            writer.write(streams[k].topic, streams[k].record(i, ns))
    return ImportSummary(
        recording=recording,
        messages={s.topic: s.host_ns.size for s in streams},
        t_rounded={name: n for name, n in t_rounded.items() if n},
        skipped=dataset.skipped,
    )
