"""MCAP recorder: every input sample and every output, written on its own thread.

The pipeline hands messages to :meth:`Recorder.record`, which never blocks: it puts them
on a bounded queue (:class:`~ftbridge.drivers.base.SampleQueue`; when the writer falls
behind, the oldest are dropped and counted). The writer thread encodes them as protobuf
and writes one MCAP channel per topic, log time = the sample's host time (``host_ns`` of
an input, ``t_ns`` of an output, or what the caller passes), publish time = the host time
of the ``record`` call.

Files are zstd-chunked MCAP that Foxglove opens as they are: each schema is registered
with encoding ``"protobuf"``, its full protobuf name and the serialized
``FileDescriptorSet`` of ``proto/ftbridge.proto``; each channel with message encoding
``"protobuf"``. Each file is self-contained (header, schemas, channels, an ``ftbridge``
metadata record) and they rotate by size and/or age into numbered files of one session::

    <dir>/<prefix>_<UTC start of the session>_<index>.mcap
    e.g. /var/lib/ftbridge/rec/ftbridge_20250314T101500.123Z_0000.mcap

Crash tolerance: the chunk in progress is closed and everything written is handed to the
operating system every ``flush_interval_s`` (and whenever a chunk reaches ``chunk_size``),
so a ``kill -9`` loses at most the last ``flush_interval_s`` (and the writer's
:data:`BATCH_INTERVAL_S` before it takes the queue) plus the queue, and leaves a
file whose earlier chunks are intact (no summary or footer;
:mod:`ftbridge.daemon.offline.recording_reader` reads and recovers it). A failed write (a full
disk, a vanished directory: any ``OSError``) stops recording with ``state = "failed"`` and
the error in :meth:`Recorder.status`; the caller carries on and later messages are
counted as dropped.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple, Protocol, Self

from mcap.writer import CompressionType, Writer

from ftbridge import __version__
from ftbridge.daemon.wire.messages import (
    FILE_DESCRIPTOR_SET,
    ForceTorqueInput,
    Message,
    RecorderStatus,
    RobotInput,
    SensorPose,
    Status,
    TrackerInput,
    WrenchSample,
    encode_protobuf,
    schema_name,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_INPUT_FT,
    TOPIC_INPUT_ROBOT,
    TOPIC_INPUT_TRACKER,
    TOPIC_POSE_SENSOR,
    TOPIC_STATUS,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)
from ftbridge.drivers.base import SampleQueue
from ftbridge.errors import ConfigError, FtBridgeError

#: Schema and message encoding of every channel (MCAP's well-known name for protobuf).
PROTOBUF_ENCODING = "protobuf"
#: Name of the metadata record each file carries.
METADATA_NAME = "ftbridge"
FILE_SUFFIX = ".mcap"

_NS_PER_S = 1_000_000_000
#: The writer thread takes what has queued at most this often. Woken for every message
#: instead (under the daemon's SCHED_FIFO it runs at once for each), the wake-ups cost more
#: than the writing: bench/recorder_wakeups.py, the daemon's messages at 1000 Hz, measured
#: 223 against 141 us of CPU per sample under SCHED_FIFO, 185 against 149 under the normal
#: scheduler (medians of three).
BATCH_INTERVAL_S = 0.02


class RecorderError(FtBridgeError):
    """The recorder cannot start: its directory or first file cannot be created."""


@dataclass(frozen=True, slots=True)
class Channel:
    """One recorded topic.

    Attributes
    ----------
    topic : str
        The MCAP topic.
    message_type : type
        The message class (one of :data:`ftbridge.daemon.wire.messages.MESSAGE_TYPES`).
    metadata : mapping of str to str
        Stored with the channel (e.g. ``{"device": "netft"}``).
    """

    topic: str
    message_type: type[Message]
    metadata: Mapping[str, str] = field(default_factory=dict)


#: The daemon's channels: every input stream and every output.
DAEMON_CHANNELS = (
    Channel(TOPIC_INPUT_FT, ForceTorqueInput),
    Channel(TOPIC_INPUT_TRACKER, TrackerInput),
    Channel(TOPIC_INPUT_ROBOT, RobotInput),
    Channel(TOPIC_WRENCH_RAW, WrenchSample),
    Channel(TOPIC_WRENCH_FILTERED, WrenchSample),
    Channel(TOPIC_WRENCH_COMPENSATED, WrenchSample),
    Channel(TOPIC_POSE_SENSOR, SensorPose),
    Channel(TOPIC_STATUS, Status),
)


@dataclass(frozen=True, slots=True)
class RecorderOptions:
    """``[record]``: where and how recordings are written, validated before any I/O.

    Parameters
    ----------
    dir : Path
        Folder of the recordings (created if missing).
    prefix : str
        First part of every file name.
    max_file_bytes : int or None
        Start a new file once the current one holds this many bytes (None: no limit).
    max_file_duration_s : float or None
        Start a new file once the current one is this old (None: no limit).
    flush_interval_s : float
        Longest time a message waits in memory before it is handed to the operating
        system: the most a ``kill -9`` loses (plus the queue).
    chunk_size : int
        Uncompressed bytes after which a chunk is closed even before the flush interval.
    queue_size : int
        Messages held for the writer; beyond it the oldest are dropped and counted.
    """

    dir: Path
    prefix: str = "ftbridge"
    max_file_bytes: int | None = 1 << 30
    max_file_duration_s: float | None = 3600.0
    flush_interval_s: float = 0.5
    chunk_size: int = 1 << 20
    queue_size: int = 1 << 16

    def __post_init__(self) -> None:
        if not isinstance(self.dir, Path):
            raise ConfigError(f"record.dir must be a path, got {self.dir!r}")
        if not self.prefix or any(c in self.prefix for c in "/\\_ \0"):
            raise ConfigError(
                f"record.prefix must be non-empty, without '/', '\\', '_' or spaces, "
                f"got {self.prefix!r}"
            )
        for name in ("chunk_size", "queue_size"):
            _check_positive_int(getattr(self, name), f"record.{name}")
        if self.max_file_bytes is not None:
            _check_positive_int(self.max_file_bytes, "record.max_file_bytes")
        for name in ("flush_interval_s", "max_file_duration_s"):
            value = getattr(self, name)
            if value is None and name == "max_file_duration_s":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"record.{name} must be a number, got {value!r}")
            if not 0 < value < math.inf:
                raise ConfigError(f"record.{name} must be positive and finite, got {value!r}")


def _check_positive_int(value: object, key: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{key} must be an integer >= 1, got {value!r}")


class WritableFile(Protocol):
    """What the recorder needs of a file opened for writing."""

    def write(self, data: bytes, /) -> int: ...
    def flush(self) -> None: ...
    def tell(self) -> int: ...
    def close(self) -> None: ...


FileOpener = Callable[[Path], WritableFile]


def open_new_file(path: Path) -> WritableFile:
    """Open a new file for writing; fails if it exists (a recording is never overwritten)."""
    return open(path, "xb")


def session_name(utc_ns: int) -> str:
    """The UTC time stamp that names a session's files: ``20250314T101500.123Z``."""
    seconds, nanoseconds = divmod(utc_ns, _NS_PER_S)
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(seconds))
    return f"{stamp}.{nanoseconds // 1_000_000:03d}Z"


def file_name(prefix: str, session: str, index: int) -> str:
    """The name of file ``index`` of a session."""
    return f"{prefix}_{session}_{index:04d}{FILE_SUFFIX}"


class _Item(NamedTuple):
    channel: int
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    sample: Message


def _log_time_ns(sample: Message) -> int:
    if isinstance(sample, ForceTorqueInput | TrackerInput | RobotInput):
        return sample.host_ns
    return sample.t_ns


def start_writer(
    stream: Any, channels: Sequence[Channel], chunk_size: int
) -> tuple[Writer, list[int]]:
    """An MCAP writer on ``stream`` (zstd chunks) with one protobuf schema per message type
    (the whole FileDescriptorSet, as Foxglove reads it) and ``channels`` registered.

    Returns
    -------
    writer : Writer
    channel_ids : list of int
        The id of each channel, in the order given.
    """
    writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"ftbridge {__version__}")
    schema_ids: dict[type[Message], int] = {}
    for channel in channels:
        if channel.message_type not in schema_ids:
            schema_ids[channel.message_type] = writer.register_schema(
                name=schema_name(channel.message_type),
                encoding=PROTOBUF_ENCODING,
                data=FILE_DESCRIPTOR_SET,
            )
    channel_ids = [
        writer.register_channel(
            topic=channel.topic,
            message_encoding=PROTOBUF_ENCODING,
            schema_id=schema_ids[channel.message_type],
            metadata=dict(channel.metadata),
        )
        for channel in channels
    ]
    return writer, channel_ids


class _McapFile:
    """One open MCAP file with every schema and channel registered."""

    def __init__(
        self,
        stream: WritableFile,
        channels: Sequence[Channel],
        metadata: Mapping[str, str],
        chunk_size: int,
    ) -> None:
        self.opened_ns = time.monotonic_ns()
        self._stream = stream
        # The mcap package types its output as IO[Any]; it uses write, tell and flush only.
        stream_any: Any = stream
        self._writer, self._channel_ids = start_writer(stream_any, channels, chunk_size)
        self._writer.add_metadata(METADATA_NAME, dict(metadata))

    def write(self, item: _Item) -> None:
        self._writer.add_message(
            channel_id=self._channel_ids[item.channel],
            log_time=item.log_time_ns,
            data=encode_protobuf(item.sample),
            publish_time=item.publish_time_ns,
            sequence=item.sequence,
        )

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the operating system."""
        self._writer.flush()  # type: ignore[no-untyped-call]

    def size(self) -> int:
        return self._stream.tell()

    def finish(self) -> int:
        """Write the summary and footer and close the file; returns its size in bytes."""
        self._writer.finish()  # type: ignore[no-untyped-call]
        size = self._stream.tell()
        self._stream.close()
        return size

    def abandon(self) -> None:
        """Close the file after a failure, keeping what reached it."""
        # The buffered tail is lost with the failure that stopped the recording.
        with contextlib.suppress(OSError):
            self._stream.close()


class Recorder:
    """Record messages to rotating MCAP files on a writer thread.

    Parameters
    ----------
    options : RecorderOptions
    channels : sequence of Channel
        Every topic that will be recorded; each file registers all of them.
    metadata : mapping of str to str, optional
        Stored in each file's ``ftbridge`` metadata record (cell, calibration id, ...),
        beside ``session``, ``file_index`` and ``version``.
    open_file : callable, optional
        Opens a new file for writing (default :func:`open_new_file`); a test can wrap the
        file to inject faults.

    Examples
    --------
    >>> with Recorder(RecorderOptions(Path("rec")), DAEMON_CHANNELS) as recorder:
    ...     recorder.record(TOPIC_INPUT_FT, ft_input)  # doctest: +SKIP
    """

    def __init__(
        self,
        options: RecorderOptions,
        channels: Sequence[Channel],
        *,
        metadata: Mapping[str, str] | None = None,
        open_file: FileOpener = open_new_file,
    ) -> None:
        if not channels:
            raise ValueError("a recorder needs at least one channel")
        topics = [channel.topic for channel in channels]
        if len(set(topics)) != len(topics):
            raise ValueError(f"channel topics must be unique, got {topics}")
        for channel in channels:
            schema_name(channel.message_type)  # raises ValueError for a foreign type
        self._options = options
        self._channels = tuple(channels)
        self._channel_index = {channel.topic: index for index, channel in enumerate(channels)}
        self._metadata = dict(metadata or {})
        self._open_file = open_file
        self._sequences = [itertools.count() for _ in channels]
        self._queue: SampleQueue[_Item] = SampleQueue(options.queue_size)
        self._lifecycle_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = ""
        self._file: _McapFile | None = None
        self._file_index = -1
        # Updated by the writer thread under _stats_lock.
        self._state = "off"
        self._error: str | None = None
        self._current_path: str | None = None
        self._files = 0
        self._written = 0
        self._pending = 0  # written to the MCAP writer since the last flush
        self._dropped = 0  # not counting the queue's own drops
        self._finished_bytes = 0
        self._current_bytes = 0

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> Self:
        """Create the folder and the first file in the caller's thread, then start the
        writer thread (idempotent while running).

        Raises
        ------
        RecorderError
            If the folder or the first file cannot be created.
        """
        with self._lifecycle_lock:
            if self._stop.is_set():
                raise RecorderError("the recorder is closed; create a new one")
            if self._thread is not None:
                return self
            self._session = session_name(time.time_ns())
            try:
                self._options.dir.mkdir(parents=True, exist_ok=True)
                self._open_next_file()
            except OSError as err:
                raise RecorderError(
                    f"cannot start recording in {self._options.dir}: {err}"
                ) from err
            with self._stats_lock:
                self._state = "recording"
            thread = threading.Thread(target=self._thread_main, name="mcap-recorder", daemon=True)
            self._thread = thread
            thread.start()
        return self

    def close(self) -> None:
        """Write what is queued, finish the file and stop the thread (idempotent)."""
        with self._lifecycle_lock:
            if self._stop.is_set():
                return
            self._stop.set()
        self._queue.close()
        thread = self._thread
        if thread is not None:
            thread.join()
        late = len(self._queue.drain())  # queued while the thread was finishing
        with self._stats_lock:
            self._dropped += late
            if self._state != "failed":
                self._state = "closed"
            self._current_path = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- producer side -----------------------------------------------------------------

    def record(self, topic: str, sample: Message, *, log_time_ns: int | None = None) -> bool:
        """Queue one message for writing, without blocking.

        Parameters
        ----------
        topic : str
            One of the recorder's channels.
        sample : Message
            Of the channel's message type.
        log_time_ns : int, optional
            The message's log time; default the sample's ``host_ns`` (inputs) or ``t_ns``
            (outputs).

        Returns
        -------
        bool
            True if queued; False if the recorder is not recording (not started, failed or
            closed), in which case the message is counted as dropped.
        """
        try:
            index = self._channel_index[topic]
        except KeyError:
            raise ValueError(f"{topic!r} is not a channel of this recorder") from None
        expected = self._channels[index].message_type
        if type(sample) is not expected:
            raise ValueError(f"{topic} records {expected.__name__}, got {type(sample).__name__}")
        if self._state != "recording":
            with self._stats_lock:
                self._dropped += 1
            return False
        log_time = _log_time_ns(sample) if log_time_ns is None else log_time_ns
        sequence = next(self._sequences[index]) & 0xFFFF_FFFF  # MCAP's uint32 sequence
        self._queue.put_many((_Item(index, log_time, time.monotonic_ns(), sequence, sample),))
        return True

    def status(self) -> RecorderStatus:
        """A snapshot of the recorder's state and counters."""
        with self._stats_lock:
            return RecorderStatus(
                state=self._state,
                file=self._current_path,
                files=self._files,
                written=self._written,
                dropped=self._dropped + self._queue.dropped,
                bytes_written=self._finished_bytes + self._current_bytes,
                error=self._error,
            )

    # --- writer thread -----------------------------------------------------------------

    def _open_next_file(self) -> None:
        self._file_index += 1
        path = self._options.dir / file_name(self._options.prefix, self._session, self._file_index)
        stream = self._open_file(path)
        metadata = {
            **self._metadata,
            "session": self._session,
            "file_index": str(self._file_index),
            "version": __version__,
        }
        try:
            self._file = _McapFile(stream, self._channels, metadata, self._options.chunk_size)
        except BaseException:
            stream.close()
            raise
        with self._stats_lock:
            self._files += 1
            self._current_path = str(path)
            self._current_bytes = 0

    def _thread_main(self) -> None:
        try:
            self._run()
        except BaseException as err:  # a bug: stop recording visibly, then let it propagate
            self._stop_writing(f"{type(err).__name__}: {err}", unwritten=0)
            raise

    def _run(self) -> None:
        interval_ns = int(self._options.flush_interval_s * _NS_PER_S)
        next_flush_ns = time.monotonic_ns() + interval_ns
        while True:
            self._stop.wait(BATCH_INTERVAL_S)
            wait_s = max(0, next_flush_ns - time.monotonic_ns()) / _NS_PER_S
            first = self._queue.get(wait_s)
            batch = self._queue.drain()
            if first is not None:
                batch.insert(0, first)
            if self._file is None:  # failed: what still arrives is lost
                with self._stats_lock:
                    self._dropped += len(batch)
            else:
                next_flush_ns = self._write_batch(batch, next_flush_ns, interval_ns)
            if self._stop.is_set() and not batch:
                break
        if self._file is not None:
            try:
                self._finish_file()
            except OSError as err:
                self._stop_writing(f"{type(err).__name__}: {err}", unwritten=0)

    def _write_batch(self, batch: list[_Item], next_flush_ns: int, interval_ns: int) -> int:
        """Write a batch, rotating as the file fills or ages and flushing when due; returns
        the time of the next flush."""
        done = 0
        try:
            for item in batch:
                assert self._file is not None
                self._file.write(item)
                self._pending += 1
                done += 1
                if self._too_big():
                    self._rotate()
            now_ns = time.monotonic_ns()
            if now_ns >= next_flush_ns:
                self._flush()
                next_flush_ns = now_ns + interval_ns
            if self._too_old(now_ns):
                self._rotate()
        except OSError as err:
            self._stop_writing(f"{type(err).__name__}: {err}", unwritten=len(batch) - done)
        return next_flush_ns

    def _flush(self) -> None:
        assert self._file is not None
        self._file.flush()
        size = self._file.size()
        with self._stats_lock:
            self._written += self._pending
            self._current_bytes = size
        self._pending = 0

    def _too_big(self) -> bool:
        # The size grows chunk by chunk: a file ends up to one chunk beyond the limit.
        assert self._file is not None
        limit = self._options.max_file_bytes
        return limit is not None and self._file.size() >= limit

    def _too_old(self, now_ns: int) -> bool:
        assert self._file is not None
        limit_s = self._options.max_file_duration_s
        return limit_s is not None and now_ns - self._file.opened_ns >= limit_s * _NS_PER_S

    def _rotate(self) -> None:
        self._finish_file()
        self._open_next_file()

    def _finish_file(self) -> None:
        assert self._file is not None
        size = self._file.finish()
        self._file = None
        with self._stats_lock:
            self._written += self._pending
            self._finished_bytes += size
            self._current_bytes = 0
            self._current_path = None
        self._pending = 0

    def _stop_writing(self, error: str, unwritten: int) -> None:
        """Give up on the file after a failure: the batch's unwritten messages and those not
        flushed yet count as lost."""
        if self._file is not None:
            self._file.abandon()
            self._file = None
        with self._stats_lock:
            self._dropped += self._pending + unwritten
            self._state = "failed"
            self._error = error
        self._pending = 0
