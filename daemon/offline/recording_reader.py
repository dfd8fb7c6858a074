"""Read recordings back: one MCAP file or a rotated set, as typed samples in log-time order.

:class:`Recording` opens the files, :meth:`Recording.samples` yields every message as a
:class:`RecordedSample` holding the decoded message dataclass, in log-time order across
all files (ties keep the order of writing). Replay and export are built on it.

A file the recorder finished has a summary (chunk index, schemas, channels, statistics),
and is read through it. A file left behind by a crash (``kill -9``, power loss) has none:
:func:`recover` reads its records from the start up to the first one that is cut short or
corrupt (every chunk is checked against its CRC) and writes what it holds to a new,
finished file; :class:`Recording` does that by itself, into a scratch folder, for each
unfinished file it is given, and reports what it recovered in :attr:`Recording.files`.
"""

from __future__ import annotations

import heapq
import io
import re
import struct
import tempfile
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Self

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, McapRecord, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from ftbridge import __version__
from ftbridge.daemon.runtime.recorder import FILE_SUFFIX, METADATA_NAME, PROTOBUF_ENCODING, Channel
from ftbridge.daemon.wire.messages import (
    Message,
    MessageDecodeError,
    decode_protobuf,
    message_type_for_schema,
)
from ftbridge.errors import DatasetError

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length of the body
_FOOTER_LENGTH = 1 + 8 + 20  # opcode, length, summary start, summary offset start, crc
#: Errors of a record whose bytes are all there but do not parse (a corrupt tail).
_CORRUPT_RECORD_ERRORS = (McapError, ValueError, struct.error, zstandard.ZstdError)
#: A rotated file's name: prefix, session stamp, index.
_ROTATED_NAME = re.compile(r"^(?P<stem>.+_[0-9T.]+Z)_\d{4,}" + re.escape(FILE_SUFFIX) + "$")


class RecordingError(DatasetError):
    """A recording cannot be read: missing, not MCAP, or holding messages ftbridge does not
    know; the message names the file (and topic)."""


@dataclass(frozen=True, slots=True)
class RecordedSample:
    """One recorded message.

    Attributes
    ----------
    topic : str
    log_time_ns : int
        The message's log time: the sample's host time.
    publish_time_ns : int
        When the message was handed to the recorder (host monotonic clock).
    sequence : int
        The recorder's per-channel counter (uint32); a jump reveals dropped messages.
    sample : Message
        The decoded message.
    """

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    sample: Message


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What :func:`recover` found in a file.

    Attributes
    ----------
    messages : int
        Messages recovered.
    complete : bool
        True if the data section ended properly (the file was finished after all).
    valid_bytes : int
        Length of the intact part of the source.
    stop_reason : str
        Why reading stopped (``"end of data"`` for a finished file).
    """

    messages: int
    complete: bool
    valid_bytes: int
    stop_reason: str


@dataclass(frozen=True, slots=True)
class RecordingFile:
    """One file of a recording.

    Attributes
    ----------
    path : Path
        The file as given.
    finished : bool
        True if the recorder finished it; False if it was recovered after a crash.
    channels : tuple of Channel
    metadata : mapping of str to str
        The file's ``ftbridge`` metadata record (``session``, ``file_index``, ...).
    message_count : int
    start_ns, end_ns : int or None
        Log times of the first and last message (None for an empty file).
    recovery : RecoveryReport or None
        For a recovered file, what recovery found.
    """

    path: Path
    finished: bool
    channels: tuple[Channel, ...]
    metadata: Mapping[str, str]
    message_count: int
    start_ns: int | None
    end_ns: int | None
    recovery: RecoveryReport | None = None


def recording_files(paths: Path | Sequence[Path]) -> list[Path]:
    """The MCAP files a path names: a file itself, or every ``*.mcap`` in a folder in name
    order (the recorder's names sort by session and index)."""
    given = [paths] if isinstance(paths, Path) else list(paths)
    files: list[Path] = []
    for path in given:
        if path.is_dir():
            found = sorted(path.glob(f"*{FILE_SUFFIX}"))
            if not found:
                raise RecordingError(f"{path}: no {FILE_SUFFIX} files in this folder")
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            raise RecordingError(f"{path}: no such file or folder")
    return files


def session_files(path: Path) -> list[Path]:
    """A file and the other files of its rotated set (same prefix and session), in order;
    just the file if its name is not a recorder's."""
    match = _ROTATED_NAME.match(path.name)
    if match is None:
        return [path]
    return sorted(
        sibling
        for sibling in path.parent.iterdir()
        if (other := _ROTATED_NAME.match(sibling.name)) and other["stem"] == match["stem"]
    )


def is_finished(path: Path) -> bool:
    """True if the file ends with an MCAP footer and magic (the writer finished it)."""
    try:
        with path.open("rb") as file:
            size = file.seek(0, io.SEEK_END)
            if size < 2 * len(_MAGIC) + _FOOTER_LENGTH:
                return False
            file.seek(size - len(_MAGIC) - _FOOTER_LENGTH)
            tail = file.read()
    except OSError as err:
        raise RecordingError(f"{path}: cannot read: {err}") from err
    return tail[0] == Opcode.FOOTER and tail.endswith(_MAGIC)


# --- recovery --------------------------------------------------------------------------


@dataclass
class _ScanState:
    valid_bytes: int = len(_MAGIC)
    complete: bool = False
    stop_reason: str = "end of file"


def _intact_records(file: BinaryIO, size: int, state: _ScanState) -> Iterator[McapRecord]:
    """Schema, channel, message and metadata records of a file, in file order, up to the
    first record that is cut short or corrupt."""
    if file.read(len(_MAGIC)) != _MAGIC:
        raise RecordingError(f"{getattr(file, 'name', 'file')}: not an MCAP file")
    offset = len(_MAGIC)
    while True:
        head = file.read(_RECORD_HEADER.size)
        if not head:
            return
        if len(head) < _RECORD_HEADER.size:
            state.stop_reason = f"record header cut short at byte {offset}"
            return
        opcode, length = _RECORD_HEADER.unpack(head)
        if length > size - offset - _RECORD_HEADER.size:
            state.stop_reason = f"record at byte {offset} cut short"
            return
        body = file.read(length)
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            state.valid_bytes, state.complete, state.stop_reason = offset, True, "end of data"
            return
        try:
            records = _parse(opcode, body)
        except _CORRUPT_RECORD_ERRORS as err:
            state.stop_reason = f"record at byte {offset} is corrupt: {err}"
            return
        offset += _RECORD_HEADER.size + length
        state.valid_bytes = offset
        yield from records


def _parse(opcode: int, body: bytes) -> list[McapRecord]:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        return breakup_chunk(Chunk.read(stream), validate_crc=True)
    if opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if opcode == Opcode.CHANNEL:
        return [McapChannel.read(stream)]
    if opcode == Opcode.MESSAGE:
        return [McapMessage.read(stream, len(body))]
    if opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    return []  # header, indexes and records this reader does not need


def recover(source: Path, target: Path) -> RecoveryReport:
    """Copy the intact part of a possibly unfinished MCAP file into a new finished one.

    Parameters
    ----------
    source : Path
        The file to recover (e.g. left behind by a crash).
    target : Path
        The finished copy to write; must not exist.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    RecordingError
        If ``source`` cannot be read or is not MCAP, or ``target`` cannot be written.
    """
    state = _ScanState()
    messages = 0
    try:
        with source.open("rb") as file, target.open("xb") as out:
            size = file.seek(0, io.SEEK_END)
            file.seek(0)
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"ftbridge {__version__} (recovered)")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for record in _intact_records(file, size, state):
                if isinstance(record, Schema):
                    schema_ids[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, McapChannel):
                    channel_ids[record.id] = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        schema_ids.get(record.schema_id, 0),
                        record.metadata,
                    )
                elif isinstance(record, McapMessage) and record.channel_id in channel_ids:
                    writer.add_message(
                        channel_ids[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
            writer.finish()  # type: ignore[no-untyped-call]
    except OSError as err:
        raise RecordingError(f"cannot recover {source} into {target}: {err}") from err
    return RecoveryReport(messages, state.complete, state.valid_bytes, state.stop_reason)


# --- reading ---------------------------------------------------------------------------


class Recording:
    """A recording opened for reading: one MCAP file, a folder of them, or a list.

    Parameters
    ----------
    paths : Path or sequence of Path
        Files and folders (see :func:`recording_files`).
    scratch_dir : Path, optional
        Where unfinished files are recovered to, the copies kept there. Default: a
        temporary folder, removed on :meth:`close`.

    Examples
    --------
    >>> with Recording(Path("rec")) as recording:  # doctest: +SKIP
    ...     for recorded in recording.samples(topics={"input/ft"}):
    ...         print(recorded.log_time_ns, recorded.sample)
    """

    def __init__(self, paths: Path | Sequence[Path], *, scratch_dir: Path | None = None) -> None:
        self._paths = recording_files(paths)
        self._scratch_dir = scratch_dir
        self._scratch: tempfile.TemporaryDirectory[str] | None = None
        self._readable: list[Path] = []
        self._files: list[RecordingFile] = []

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> None:
        """Read every file's summary, recovering unfinished files first."""
        if self._files:
            return
        try:
            for path in self._paths:
                readable, recovery = path, None
                if not is_finished(path):
                    readable = self._scratch_path(path)
                    recovery = recover(path, readable)
                self._readable.append(readable)
                self._files.append(_describe(path, readable, recovery))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Remove the temporary recovered copies (idempotent)."""
        if self._scratch is not None:
            self._scratch.cleanup()
            self._scratch = None
        self._readable.clear()
        self._files.clear()

    @property
    def files(self) -> tuple[RecordingFile, ...]:
        """Every file, in the order given."""
        self._require_open()
        return tuple(self._files)

    @property
    def channels(self) -> dict[str, Channel]:
        """Every topic and its channel, over all files.

        Raises
        ------
        RecordingError
            If a topic has different message types in different files.
        """
        self._require_open()
        channels: dict[str, Channel] = {}
        for file in self._files:
            for channel in file.channels:
                known = channels.setdefault(channel.topic, channel)
                if known.message_type is not channel.message_type:
                    raise RecordingError(
                        f"{file.path}: topic {channel.topic} holds "
                        f"{channel.message_type.__name__}, earlier files "
                        f"{known.message_type.__name__}"
                    )
        return channels

    def samples(self, topics: Collection[str] | None = None) -> Iterator[RecordedSample]:
        """Every message (of ``topics``, default all) in log-time order over all files.

        Raises
        ------
        RecordingError
            If a message does not decode as its schema says.
        """
        self._require_open()
        wanted = None if topics is None else set(topics)
        # Files follow one another in time; only those whose time ranges overlap (the
        # hand-over at a rotation) need merging.
        order = sorted(
            range(len(self._files)),
            key=lambda i: (self._files[i].start_ns is None, self._files[i].start_ns or 0, i),
        )
        group: list[int] = []
        group_end: int | None = None
        for index in order:
            file = self._files[index]
            if group and (file.start_ns is None or group_end is None or file.start_ns > group_end):
                yield from self._merged(group, wanted)
                group, group_end = [], None
            group.append(index)
            if file.end_ns is not None:
                group_end = file.end_ns if group_end is None else max(group_end, file.end_ns)
        if group:
            yield from self._merged(group, wanted)

    def _merged(self, indices: list[int], topics: set[str] | None) -> Iterator[RecordedSample]:
        streams = [self._file_samples(i, topics) for i in indices]
        if len(streams) == 1:
            return streams[0]
        return heapq.merge(*streams, key=lambda recorded: recorded.log_time_ns)

    def _file_samples(self, index: int, topics: set[str] | None) -> Iterator[RecordedSample]:
        path, readable = self._files[index].path, self._readable[index]
        types: dict[int, type[Message]] = {}
        with readable.open("rb") as file:
            reader = SeekingReader(file)
            for schema, channel, message in reader.iter_messages(
                topics=None if topics is None else sorted(topics), log_time_order=True
            ):
                message_type = types.get(channel.id)
                if message_type is None:
                    message_type = types[channel.id] = _message_type(path, schema, channel)
                try:
                    sample = decode_protobuf(message_type, message.data)
                except MessageDecodeError as err:
                    raise RecordingError(
                        f"{path}: {channel.topic} at log time {message.log_time}: {err}"
                    ) from err
                yield RecordedSample(
                    channel.topic, message.log_time, message.publish_time, message.sequence, sample
                )

    def _scratch_path(self, path: Path) -> Path:
        if self._scratch_dir is not None:
            self._scratch_dir.mkdir(parents=True, exist_ok=True)
            root = self._scratch_dir
        else:
            if self._scratch is None:
                self._scratch = tempfile.TemporaryDirectory(prefix="ftbridge-recovered-")
            root = Path(self._scratch.name)
        return root / f"{len(self._readable):04d}-{path.name}"

    def _require_open(self) -> None:
        if not self._files:
            raise RuntimeError("the recording is not open: use 'with Recording(...)' or open()")


def _message_type(path: Path, schema: Schema | None, channel: McapChannel) -> type[Message]:
    if (
        schema is None
        or schema.encoding != PROTOBUF_ENCODING
        or channel.message_encoding != PROTOBUF_ENCODING
    ):
        raise RecordingError(
            f"{path}: topic {channel.topic} is not protobuf-encoded with a schema "
            f"(message encoding {channel.message_encoding!r})"
        )
    try:
        return message_type_for_schema(schema.name)
    except MessageDecodeError as err:
        raise RecordingError(f"{path}: topic {channel.topic}: {err}") from err


def _describe(path: Path, readable: Path, recovery: RecoveryReport | None) -> RecordingFile:
    try:
        with readable.open("rb") as file:
            reader = SeekingReader(file)
            summary = reader.get_summary()
            metadata: dict[str, str] = {}
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata.update(record.metadata)
    except (OSError, McapError) as err:
        raise RecordingError(f"{path}: cannot read the summary: {err}") from err
    if summary is None:
        raise RecordingError(f"{path}: the file has no summary")
    channels = tuple(
        Channel(
            topic=channel.topic,
            message_type=_message_type(path, summary.schemas.get(channel.schema_id), channel),
            metadata=dict(channel.metadata),
        )
        for channel in summary.channels.values()
    )
    statistics = summary.statistics
    count = 0 if statistics is None else statistics.message_count
    return RecordingFile(
        path=path,
        finished=recovery is None,
        channels=channels,
        metadata=metadata,
        message_count=count,
        start_ns=None if statistics is None or count == 0 else statistics.message_start_time,
        end_ns=None if statistics is None or count == 0 else statistics.message_end_time,
        recovery=recovery,
    )


def read_recording(
    paths: Path | Sequence[Path], *, topics: Collection[str] | None = None
) -> Iterator[RecordedSample]:
    """Every message of a recording in log-time order (see :class:`Recording`)."""
    with Recording(paths) as recording:
        yield from recording.samples(topics)
