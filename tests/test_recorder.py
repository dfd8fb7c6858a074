"""The MCAP recorder and the recording reader, on real files in tmp_path.

Faults are injected below the recorder through its ``open_file`` seam: a file object that
fails like a full disk, or that is slow like a stalled one. The crash test kills a child
process that is recording with SIGKILL and reads what it left behind.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from message_builders import make
from test_messages import fresh_message_class, plain_from_descriptor

from ftbridge.daemon.offline.recording_reader import (
    RecordedSample,
    Recording,
    RecordingError,
    is_finished,
    read_recording,
    recover,
    session_files,
)
from ftbridge.daemon.runtime.recorder import (
    DAEMON_CHANNELS,
    Channel,
    Recorder,
    RecorderError,
    RecorderOptions,
    WritableFile,
)
from ftbridge.daemon.wire.messages import (
    FILE_DESCRIPTOR_SET,
    Flag,
    ForceTorqueInput,
    Message,
    PoseSource,
    RecorderStatus,
    RobotInput,
    SensorPose,
    Status,
    StreamStatus,
    TrackerInput,
    TrackerPoseStatus,
    WrenchSample,
    encode_json,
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
from ftbridge.errors import ConfigError

MS = 1_000_000
T0 = 5_000_000_000_000  # a host monotonic time, ns


def stream_of_messages(
    seconds: float, rng: np.random.Generator
) -> Iterator[tuple[str, Message, int]]:
    """(topic, message, log time) of a daemon's traffic, in log-time order: F/T at 1 kHz,
    tracker and robot at 250 Hz, three wrenches and a pose per F/T sample, status at 1 Hz.
    Values are noisy, as a real recording's are (compression depends on it)."""
    gravity = np.array([0.3, -0.2, -24.5, 0.8, 1.1, 0.0])
    for i in range(int(seconds * 1000)):
        t = T0 + i * MS
        raw = gravity + rng.normal(0.0, [0.05, 0.05, 0.05, 0.003, 0.003, 0.003])
        counts = tuple(int(c) for c in np.round(raw * 1e6))  # 1e6 counts per N or N*m
        wrench = tuple(raw.tolist())
        yield TOPIC_INPUT_FT, make(ForceTorqueInput, t, i, i * MS, wrench, counts), t
        if i % 4 == 0:
            position = tuple((np.array([1.2, 0.3, 0.8]) + rng.normal(0, 1e-5, 3)).tolist())
            quaternion = (0.9238795, 0.0, 0.3826834, rng.normal(0, 1e-6))
            yield (
                TOPIC_INPUT_TRACKER,
                make(
                    TrackerInput,
                    t + 1,
                    i // 4,
                    t,
                    TrackerPoseStatus.OK,
                    position,
                    quaternion,
                    0,
                    0x41,
                ),
                t + 1,
            )
            joints = tuple(rng.normal(0, 30, 6).tolist())
            yield (
                TOPIC_INPUT_ROBOT,
                make(RobotInput, t + 2, i // 4, i, i * MS, position, quaternion, joints),
                t + 2,
            )
        for topic, offset in (
            (TOPIC_WRENCH_RAW, 0.0),
            (TOPIC_WRENCH_FILTERED, 0.01),
            (TOPIC_WRENCH_COMPENSATED, 24.5),
        ):
            force = tuple((raw[:3] + np.array([0.0, 0.0, offset])).tolist())
            yield (
                topic,
                make(
                    WrenchSample, i, t, t + 10**18, "sensor", force, wrench[3:], PoseSource.TRACKER
                ),
                t + 3,
            )
        yield (
            TOPIC_POSE_SENSOR,
            make(SensorPose, i, t, t + 10**18, "tracker", position, quaternion, PoseSource.TRACKER),
            t + 4,
        )
        if i % 1000 == 0:
            yield TOPIC_STATUS, status_message(t), t + 5


def status_message(t: int) -> Status:
    stream = make(StreamStatus, "ft", "streaming", 1000.0, 0.0005, 9, 9, 0, 0, 0, 0, 0, 0, 1, 0)
    recorder = make(RecorderStatus, "recording", "/rec/f.mcap", 1, 100, 0, 4096)
    return make(
        Status, t, t + 10**18, "running", PoseSource.TRACKER, "cal-1", "kf-1", (stream,), recorder
    )


def bare_status(t: int) -> Status:
    """A status without streams or recorder."""
    status = status_message(t)
    status.ClearField("streams")
    status.ClearField("recorder")
    return status


def every_kind_of_message() -> list[tuple[str, Message, int]]:
    """One message of every kind, with optional fields both set and unset."""
    q = (1.0, 0.0, 0.0, 0.0)
    return [
        (TOPIC_INPUT_FT, make(ForceTorqueInput, T0, 1, None, (1.0, 2.0, 3.0, 0.1, 0.2, 0.3)), T0),
        (
            TOPIC_INPUT_FT,
            make(ForceTorqueInput, T0 + 1, 2, 7, (0.0,) * 6, (1, -2, 3, -4, 5, -6), 0x40, 31.5),
            T0 + 1,
        ),
        (
            TOPIC_INPUT_TRACKER,
            make(TrackerInput, T0 + 2, 3, 9, TrackerPoseStatus.OK, (1.0, 2.0, 3.0), q),
            T0 + 20,
        ),
        (
            TOPIC_INPUT_TRACKER,
            make(TrackerInput, T0 + 3, 4, None, TrackerPoseStatus.BEAM_BROKEN),
            T0 + 3,
        ),
        (
            TOPIC_INPUT_ROBOT,
            make(RobotInput, T0 + 4, 5, 6, 6 * MS, (0.1, 0.2, 0.3), q, (9.0,) * 6),
            0,
        ),
        (
            TOPIC_WRENCH_RAW,
            make(
                WrenchSample, 1, T0, 1, "sensor", (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), PoseSource.NONE
            ),
            T0 + 5,
        ),
        (
            TOPIC_WRENCH_FILTERED,
            make(
                WrenchSample,
                1,
                T0,
                1,
                "sensor",
                (1.0, 2.0, 3.0),
                (4.0, 5.0, 6.0),
                PoseSource.ROBOT,
                frozenset({Flag.POSE_STALE, Flag.FILTER_SETTLING}),
            ),
            T0 + 6,
        ),
        (
            TOPIC_WRENCH_COMPENSATED,
            make(WrenchSample, 1, T0, 1, "sensor", (0.0,) * 3, (0.0,) * 3, PoseSource.TRACKER),
            T0 + 7,
        ),
        (
            TOPIC_POSE_SENSOR,
            make(SensorPose, 1, T0, 1, "tracker", (1.0, 2.0, 3.0), q, PoseSource.TRACKER),
            T0 + 8,
        ),
        (TOPIC_STATUS, status_message(T0), T0 + 9),
        (TOPIC_STATUS, bare_status(T0), T0 + 10),
    ]


def options(tmp_path: Path, **changes: Any) -> RecorderOptions:
    return replace(RecorderOptions(tmp_path / "rec", flush_interval_s=0.05), **changes)


def record_all(recorder: Recorder, traffic: list[tuple[str, Message, int]]) -> None:
    for topic, message, log_time in traffic:
        assert recorder.record(topic, message, log_time_ns=log_time)


def expected_order(traffic: list[tuple[str, Message, int]]) -> list[tuple[str, int, Message]]:
    # log-time order; ties keep the order of recording
    return [(t, log, m) for t, m, log in sorted(traffic, key=lambda item: item[2])]


def as_tuples(samples: Iterator[RecordedSample]) -> list[tuple[str, int, Message]]:
    return [(s.topic, s.log_time_ns, s.sample) for s in samples]


def input_sequences(samples: Iterable[RecordedSample]) -> list[int]:
    """The device sequence numbers of recorded input samples."""
    sequences = []
    for recorded in samples:
        assert isinstance(recorded.sample, ForceTorqueInput | TrackerInput | RobotInput)
        sequences.append(recorded.sample.sequence)
    return sequences


# --- round trip ------------------------------------------------------------------------


def test_every_message_kind_round_trips_through_a_file_in_log_time_order(tmp_path: Path) -> None:
    traffic = every_kind_of_message()
    shuffled = [traffic[i] for i in np.random.default_rng(7).permutation(len(traffic))]
    with Recorder(options(tmp_path), DAEMON_CHANNELS) as recorder:
        record_all(recorder, shuffled)
    status = recorder.status()
    assert (status.state, status.written, status.dropped, status.files) == (
        "closed",
        len(traffic),
        0,
        1,
    )
    assert as_tuples(read_recording(tmp_path / "rec")) == expected_order(traffic)


def test_default_log_time_is_the_samples_own_time_and_sequences_count_per_channel(
    tmp_path: Path,
) -> None:
    wrench = make(WrenchSample, 0, T0 + 50, 0, "sensor", (0.0,) * 3, (0.0,) * 3, PoseSource.NONE)
    with Recorder(options(tmp_path), DAEMON_CHANNELS) as recorder:
        before = time.monotonic_ns()
        for i in range(3):
            recorder.record(TOPIC_INPUT_FT, make(ForceTorqueInput, T0 + i, i, None, (0.0,) * 6))
        recorder.record(TOPIC_WRENCH_RAW, wrench)
        after = time.monotonic_ns()
    recorded = list(read_recording(tmp_path / "rec"))
    assert [(s.topic, s.log_time_ns, s.sequence) for s in recorded] == [
        (TOPIC_INPUT_FT, T0, 0),
        (TOPIC_INPUT_FT, T0 + 1, 1),
        (TOPIC_INPUT_FT, T0 + 2, 2),
        (TOPIC_WRENCH_RAW, T0 + 50, 0),
    ]
    assert all(before <= s.publish_time_ns <= after for s in recorded)


def test_files_carry_protobuf_schemas_a_viewer_decodes_from_the_file_alone(
    tmp_path: Path,
) -> None:
    traffic = every_kind_of_message()
    channels = [replace(DAEMON_CHANNELS[0], metadata={"device": "netft"}), *DAEMON_CHANNELS[1:]]
    with Recorder(options(tmp_path), channels, metadata={"cell": "cell7"}) as recorder:
        record_all(recorder, traffic)
    (path,) = (tmp_path / "rec").iterdir()
    with path.open("rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
            c.topic: "protobuf" for c in DAEMON_CHANNELS
        }
        assert all(s.encoding == "protobuf" for s in summary.schemas.values())
        assert all(s.data == FILE_DESCRIPTOR_SET for s in summary.schemas.values())
        ft_channel = next(c for c in summary.channels.values() if c.topic == TOPIC_INPUT_FT)
        assert ft_channel.metadata == {"device": "netft"}
        chunks = {chunk.compression for chunk in summary.chunk_indexes}
        assert chunks == {"zstd"}
        decoded = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None
            parsed = fresh_message_class(schema.data, schema.name).FromString(message.data)
            decoded[(channel.topic, message.log_time)] = plain_from_descriptor(parsed)
    with Recording(path) as recording:
        assert recording.files[0].metadata["cell"] == "cell7"
        assert recording.files[0].metadata["file_index"] == "0"
        assert recording.channels[TOPIC_INPUT_FT].metadata == {"device": "netft"}
    assert decoded == {
        (topic, log_time): json.loads(encode_json(message)) for topic, message, log_time in traffic
    }


# --- rotation --------------------------------------------------------------------------


def test_rotation_by_size_gives_several_self_contained_readable_files(tmp_path: Path) -> None:
    traffic = list(stream_of_messages(0.6, np.random.default_rng(1)))
    opts = options(tmp_path, max_file_bytes=40_000, chunk_size=8192)
    with Recorder(opts, DAEMON_CHANNELS) as recorder:
        record_all(recorder, traffic)
    assert recorder.status().written == len(traffic)
    files = sorted((tmp_path / "rec").iterdir())
    assert len(files) >= 3
    assert recorder.status().files == len(files)
    assert session_files(files[1]) == files
    in_files = []
    for path in files:
        assert is_finished(path)
        with Recording(path) as recording:  # each file alone: all schemas and channels
            assert set(recording.channels) == {c.topic for c in DAEMON_CHANNELS}
            in_files.extend(as_tuples(recording.samples()))
    assert sorted(in_files, key=lambda item: item[1]) == expected_order(traffic)
    assert as_tuples(read_recording(tmp_path / "rec")) == expected_order(traffic)
    topics = {TOPIC_INPUT_TRACKER, TOPIC_INPUT_ROBOT}
    assert as_tuples(read_recording(files, topics=topics)) == [
        item for item in expected_order(traffic) if item[0] in topics
    ]


def test_rotation_by_duration(tmp_path: Path) -> None:
    opts = options(tmp_path, max_file_duration_s=0.15, max_file_bytes=None)
    sent = 0
    with Recorder(opts, DAEMON_CHANNELS) as recorder:
        deadline = time.monotonic() + 0.7
        while time.monotonic() < deadline:
            recorder.record(
                TOPIC_INPUT_FT, make(ForceTorqueInput, T0 + sent, sent, None, (0.0,) * 6)
            )
            sent += 1
            time.sleep(0.002)
    files = sorted((tmp_path / "rec").iterdir())
    assert 3 <= len(files) <= 6
    with Recording(tmp_path / "rec") as recording:
        assert [f.metadata["file_index"] for f in recording.files] == [
            str(i) for i in range(len(files))
        ]
        assert input_sequences(recording.samples()) == list(range(sent))


# --- crash tolerance -------------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path

    from ftbridge.daemon.wire.messages import (
        ForceTorqueInput,
        RobotInput,
        TrackerInput,
        TrackerPoseStatus,
    )
    from ftbridge.daemon.runtime.recorder import DAEMON_CHANNELS, Recorder, RecorderOptions

    recorder = Recorder(RecorderOptions(Path(sys.argv[1])), DAEMON_CHANNELS).start()
    print("ready", flush=True)
    start, q, i = time.monotonic_ns(), (1.0, 0.0, 0.0, 0.0), 0
    while True:  # 1000 Hz F/T, 250 Hz tracker and robot, until killed
        while time.monotonic_ns() < start + i * 1_000_000:
            time.sleep(0.0002)
        now = time.monotonic_ns()
        wrench = (0.0, 0.0, 9.8, 0.0, 0.0, 0.0)
        recorder.record("input/ft", ForceTorqueInput(host_ns=now, sequence=i, wrench=wrench))
        if i % 4 == 0:
            p, j = (1.0, 2.0, 3.0), i // 4
            ok = TrackerPoseStatus.OK
            record = TrackerInput(host_ns=now, sequence=j, status=ok, position=p, quaternion_wxyz=q)
            recorder.record("input/tracker", record)
            recorder.record(
                "input/robot",
                RobotInput(host_ns=now, sequence=j, tm_ms=i, position=p, quaternion_wxyz=q),
            )
        i += 1
    """
)


def test_a_kill_9_loses_at_most_the_last_second(tmp_path: Path) -> None:
    folder = tmp_path / "rec"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(folder)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(2.5)
        killed_ns = time.monotonic_ns()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    (path,) = folder.iterdir()
    assert not is_finished(path)
    with Recording(folder, scratch_dir=tmp_path / "scratch") as recording:
        (file,) = recording.files
        assert not file.finished
        assert file.recovery is not None
        assert not file.recovery.complete
        for topic in (TOPIC_INPUT_FT, TOPIC_INPUT_TRACKER, TOPIC_INPUT_ROBOT):
            samples = list(recording.samples({topic}))
            # nothing missing before the last message kept ...
            assert input_sequences(samples) == list(range(len(samples)))
            # ... and the last message kept is less than a second old at the kill
            assert killed_ns - samples[-1].log_time_ns < 1_000_000_000
        assert len(list(recording.samples({TOPIC_INPUT_FT}))) > 1000
    # the recovered copy stays in the scratch folder given, finished
    (recovered,) = (tmp_path / "scratch").iterdir()
    assert is_finished(recovered)


def test_recover_keeps_exactly_the_intact_chunks_of_a_cut_file(tmp_path: Path) -> None:
    traffic = list(stream_of_messages(0.3, np.random.default_rng(2)))
    with Recorder(options(tmp_path, chunk_size=4096), DAEMON_CHANNELS) as recorder:
        record_all(recorder, traffic)
    (path,) = (tmp_path / "rec").iterdir()
    data = path.read_bytes()
    full = as_tuples(read_recording(path))
    whole = recover(path, tmp_path / "whole.mcap")
    assert whole.complete
    assert whole.messages == len(full)
    end = whole.valid_bytes  # the end of the data section: summary and footer follow
    previous = 0
    for cut in (60, end // 5, end // 2, end - 10):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        report = recover(cut_path, tmp_path / f"recovered{cut}.mcap")
        assert not report.complete
        assert report.valid_bytes <= cut
        recovered = as_tuples(read_recording(tmp_path / f"recovered{cut}.mcap"))
        # written in log-time order, so the intact chunks are a prefix in that order too
        assert recovered == full[: len(recovered)]
        assert report.messages == len(recovered) >= previous
        previous = len(recovered)
    assert previous > len(full) // 2


def test_a_corrupt_chunk_stops_recovery_there(tmp_path: Path) -> None:
    traffic = list(stream_of_messages(0.2, np.random.default_rng(3)))
    with Recorder(options(tmp_path, chunk_size=4096), DAEMON_CHANNELS) as recorder:
        record_all(recorder, traffic)
    (path,) = (tmp_path / "rec").iterdir()
    with path.open("rb") as file:
        summary = make_reader(file).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) > 4
    chunk = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
    data = bytearray(path.read_bytes())
    inside = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[inside : inside + 16] = bytes(16)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data[: len(data) - 100]))  # and unfinished
    report = recover(damaged, tmp_path / "salvaged.mcap")
    assert "corrupt" in report.stop_reason
    assert report.valid_bytes == chunk.chunk_start_offset
    full = as_tuples(read_recording(path))
    salvaged = as_tuples(read_recording(tmp_path / "salvaged.mcap"))
    assert 0 < len(salvaged) < len(full)
    assert salvaged == full[: len(salvaged)]


# --- faults below the recorder ---------------------------------------------------------


class FullDisk:
    """A real file that fails with ENOSPC once ``capacity`` bytes were written, after
    writing what still fits, as a full disk does."""

    def __init__(self, path: Path, capacity: int) -> None:
        self._file = path.open("xb")
        self._room = capacity

    def write(self, data: bytes, /) -> int:
        if len(data) > self._room:
            self._file.write(data[: self._room])
            self._room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._room -= len(data)
        return self._file.write(data)

    def flush(self) -> None:
        self._file.flush()

    def tell(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


class StalledDisk(FullDisk):
    """A file whose writes take ``delay_s`` each, as a disk that stalls."""

    def __init__(self, path: Path, delay_s: float) -> None:
        super().__init__(path, capacity=1 << 40)
        self._delay_s = delay_s

    def write(self, data: bytes, /) -> int:
        time.sleep(self._delay_s)
        return super().write(data)


def test_a_full_disk_stops_recording_with_an_error_and_the_caller_carries_on(
    tmp_path: Path,
) -> None:
    def open_file(path: Path) -> WritableFile:
        return FullDisk(path, capacity=60_000)

    opts = options(tmp_path, chunk_size=4096)
    recorder = Recorder(opts, DAEMON_CHANNELS, open_file=open_file).start()
    sent, accepted_after_failure = 0, 0
    deadline = time.monotonic() + 10.0
    while recorder.status().state == "recording" and time.monotonic() < deadline:
        recorder.record(TOPIC_INPUT_FT, make(ForceTorqueInput, T0 + sent, sent, None, (1.0,) * 6))
        sent += 1
        if sent % 10 == 0:  # about 10 kHz, so that flushes happen before the disk is full
            time.sleep(0.001)
    for _ in range(100):  # the caller keeps going: nothing raises, messages are refused
        accepted_after_failure += recorder.record(
            TOPIC_INPUT_FT, make(ForceTorqueInput, T0 + sent, sent, None, (1.0,) * 6)
        )
        sent += 1
    recorder.close()
    status = recorder.status()
    assert status.state == "failed"
    assert status.error is not None
    assert "No space left on device" in status.error
    assert accepted_after_failure == 0
    assert status.written + status.dropped == sent
    assert status.written > 0
    assert status.dropped >= 100
    # what reached the disk before the failure reads back, nothing missing before its end
    sequences = input_sequences(read_recording(tmp_path / "rec"))
    assert status.written <= len(sequences) == sequences[-1] + 1
    assert sequences == list(range(len(sequences)))


def test_a_stalled_disk_never_blocks_the_caller_and_overflow_is_counted(tmp_path: Path) -> None:
    def open_file(path: Path) -> WritableFile:
        return StalledDisk(path, delay_s=0.1)

    recorder = Recorder(
        options(tmp_path, queue_size=64), DAEMON_CHANNELS, open_file=open_file
    ).start()
    sent, slowest_s = 3000, 0.0
    for i in range(sent):
        started = time.perf_counter()
        recorder.record(TOPIC_INPUT_FT, make(ForceTorqueInput, T0 + i, i, None, (1.0,) * 6))
        slowest_s = max(slowest_s, time.perf_counter() - started)
    recorder.close()
    status = recorder.status()
    assert slowest_s < 0.05  # a write takes 0.1 s: record() never waited for one
    assert status.dropped > 0
    assert status.written + status.dropped == sent
    recorded = input_sequences(read_recording(tmp_path / "rec"))
    assert len(recorded) == status.written
    assert recorded[-1] == sent - 1  # the oldest were dropped, the newest kept


def test_start_fails_in_the_callers_thread_when_the_folder_cannot_be_made(
    tmp_path: Path,
) -> None:
    (tmp_path / "rec").write_text("a file, not a folder")
    recorder = Recorder(options(tmp_path), DAEMON_CHANNELS)
    with pytest.raises(RecorderError, match="cannot start recording"):
        recorder.start()
    recorder.close()
    assert recorder.status().state == "closed"


def test_record_checks_its_arguments_and_refuses_when_not_recording(tmp_path: Path) -> None:
    recorder = Recorder(options(tmp_path), [Channel(TOPIC_INPUT_FT, ForceTorqueInput)])
    sample = make(ForceTorqueInput, T0, 0, None, (0.0,) * 6)
    assert not recorder.record(TOPIC_INPUT_FT, sample)  # not started
    assert recorder.status().state == "off"
    with recorder:
        with pytest.raises(ValueError, match="not a channel"):
            recorder.record(TOPIC_WRENCH_RAW, sample)
        with pytest.raises(ValueError, match="records ForceTorqueInput"):
            recorder.record(TOPIC_INPUT_FT, status_message(T0))
        assert recorder.record(TOPIC_INPUT_FT, sample)
    assert not recorder.record(TOPIC_INPUT_FT, sample)  # closed
    status = recorder.status()
    assert (status.state, status.written, status.dropped) == ("closed", 1, 2)
    assert not status.HasField("file")
    with pytest.raises(RecorderError, match="closed"):
        recorder.start()


def test_recorder_rejects_bad_channels() -> None:
    with pytest.raises(ValueError, match="unique"):
        Recorder(RecorderOptions(Path("x")), [DAEMON_CHANNELS[0], DAEMON_CHANNELS[0]])
    with pytest.raises(ValueError, match="at least one"):
        Recorder(RecorderOptions(Path("x")), [])
    with pytest.raises(ValueError, match="not an ftbridge message type"):
        Recorder(RecorderOptions(Path("x")), [Channel("s", StreamStatus)])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"prefix": "a_b"}, "record.prefix"),
        ({"prefix": ""}, "record.prefix"),
        ({"max_file_bytes": 0}, "record.max_file_bytes"),
        ({"max_file_duration_s": -1.0}, "record.max_file_duration_s"),
        ({"flush_interval_s": float("inf")}, "record.flush_interval_s"),
        ({"flush_interval_s": None}, "record.flush_interval_s"),
        ({"chunk_size": True}, "record.chunk_size"),
        ({"queue_size": 1.5}, "record.queue_size"),
        ({"dir": "rec"}, "record.dir"),
    ],
)
def test_options_are_validated_before_any_io(changes: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        replace(RecorderOptions(Path("rec")), **changes)


# --- the reader's own errors -----------------------------------------------------------


def test_reader_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        Recording(tmp_path / "missing.mcap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match=r"no \.mcap files"):
        Recording(tmp_path / "empty")
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_bytes(b"hello, this is not a recording at all" * 4)
    with pytest.raises(RecordingError, match="not an MCAP file"), Recording(not_mcap):
        pass
    with pytest.raises(RuntimeError, match="not open"):
        Recording(not_mcap).files  # noqa: B018 -- the property is what is tested


# --- what a recording costs ------------------------------------------------------------


def test_a_minute_of_daemon_traffic_stays_small_and_the_writer_keeps_up(tmp_path: Path) -> None:
    """5 s of 1 kHz F/T, 250 Hz tracker and robot, 3 wrenches and a pose per F/T sample and
    1 Hz status (5500 messages/s), written as fast as the writer goes. Measured on the
    development machine: 16 MB per minute, about 45000 messages/s."""
    traffic = list(stream_of_messages(5.0, np.random.default_rng(4)))
    started = time.perf_counter()
    with Recorder(options(tmp_path, queue_size=len(traffic)), DAEMON_CHANNELS) as recorder:
        record_all(recorder, traffic)
    elapsed_s = time.perf_counter() - started
    status = recorder.status()
    assert status.written == len(traffic)
    assert status.dropped == 0
    mb_per_minute = status.bytes_written * 60 / 5.0 / 1e6
    assert 5.0 < mb_per_minute < 30.0
    assert len(traffic) / elapsed_s > 5500  # faster than the traffic arrives
