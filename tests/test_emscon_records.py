"""The tracker driver's per-record path against the general decoder it shortcuts.

``EmsconDriver`` reads a continuous probe result's records in place
(``ReplyStream.next_probe_packet``), through the compiled twin ``probe_samples``
(``ftbridge.sample_core``) or the Python ``fast_tracker_sample``, and leaves every other
record to :func:`tracker_sample`. Here both cores decode the same seeded streams, cut at
random places as TCP delivers them, and must give what the general decoder
(:func:`decode_reply`, then :func:`tracker_sample` per record) gives: every sample's status,
pose, position and record bit for bit, every counter. The streams hold every kind of record
the fast paths refuse (hidden LEDs, each rotation error flag, a bad measurement or packet
status, a non-unit quaternion, NaN and infinite numbers), several records per packet, a
time regression and a gap, other packets between, each length unit, and a malformed packet.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import struct
from typing import Any

import numpy as np
import pytest

from ftbridge import sample_core
from ftbridge.drivers import emscon
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.emscon import (
    EmsconConfig,
    EmsconDriver,
    EmsconStats,
    PoseStatus,
    ReceivedTrackerSample,
    TrackerSample,
    fast_tracker_sample,
    tracker_sample,
)
from ftbridge.drivers.emscon_codec import (
    METRES_PER_LENGTH_UNIT,
    PROBE_MEAS_VALUE_T,
    CommandCode,
    ContinuousProbeResult,
    EmsconCodecError,
    ErrorResponse,
    LengthUnit,
    MeasMode,
    MeasurementStatus,
    ProbeMeasValue,
    ReplyMessage,
    ResultStatus,
    SystemStatusChange,
    SystemStatusChangeCode,
    UnhandledPacket,
    decode_reply,
    encode_reply,
    probe_records_at,
)
from ftbridge.estimator.frames import UNIT_QUATERNION_TOLERANCE

pytestmark = pytest.mark.offline

NS_PER_S = 1_000_000_000
PERIOD_MS = 4
CORES: tuple[sample_core.CoreName, ...] = (
    ("python", "compiled") if sample_core.available() else ("python",)
)

#: lRotationStatus words: 6D valid; valid with each error flag; hidden LEDs; not valid;
#: valid with the bits above the deciding ones set (they do not decide).
ROTATIONS = (1, 1 | 2, 1 | 4, 4, 1 | 8, 1 | 16, 1 | 32, 1 | 64, 0, 1 | 0x1F00)


def record(rng: np.random.Generator, k: int, **change: Any) -> ProbeMeasValue:
    """The ``k``-th record (4 ms apart) with a random unit quaternion and position."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    t_us = 1_700_000_000_000_000 + k * PERIOD_MS * 1000
    fields: dict[str, Any] = {
        "status": MeasurementStatus.ALL_OK,
        "trigger_status": 0,
        "rotation_status": 1,
        "time_s": t_us // 1_000_000,
        "time_us": t_us % 1_000_000,
        "position": tuple(rng.normal(size=3) * 3.0),
        "position_std_dev": tuple(rng.random(3) * 1e-5),
        "position_std_dev_total": float(rng.random() * 1e-5),
        "position_covariance": tuple(rng.normal(size=3) * 1e-11),
        "quaternion_wxyz": tuple(q),
        "rotation_angles": tuple(rng.normal(size=3)),
        "rotation_angle_std_dev": tuple(rng.random(3) * 1e-4),
        "rotation_angle_std_dev_total": float(rng.random() * 1e-4),
        "rotation_angle_covariance": tuple(rng.normal(size=3) * 1e-9),
    }
    fields.update(change)
    return ProbeMeasValue(**{k: _plain(v) for k, v in fields.items()})


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return tuple(float(v) for v in value)
    return float(value) if isinstance(value, np.floating) else value


def odd_record(rng: np.random.Generator, k: int) -> ProbeMeasValue:
    """A record of a random kind, the common one half of the time."""
    base = record(rng, k)
    q = base.quaternion_wxyz
    kind = int(rng.integers(0, 20))
    odd: dict[int, dict[str, Any]] = {
        1: {"rotation_status": int(rng.choice(ROTATIONS))},
        2: {"status": MeasurementStatus.SPEED_EXCEEDED},
        3: {"status": MeasurementStatus.PRISM_ERROR},
        4: {"status": MeasurementStatus.SPEED_WARNING},
        5: {"quaternion_wxyz": tuple(1.01 * c for c in q)},  # not unit
        6: {"quaternion_wxyz": tuple((1.0 + 0.5 * UNIT_QUATERNION_TOLERANCE) * c for c in q)},
        7: {"position": (math.nan, 0.0, 1.0)},
        8: {"position": (0.0, math.inf, 1.0)},
        9: {"quaternion_wxyz": (math.nan, 0.0, 0.0, 1.0)},
        10: {"quaternion_wxyz": (0.0, 0.0, 0.0, 0.0)},
        11: {"rotation_status": 1 | 4},  # hidden LEDs
    }
    return record(rng, k, **odd[kind]) if kind in odd else base


def packet(values: tuple[ProbeMeasValue, ...], status: int = ResultStatus.ALL_OK) -> bytes:
    return encode_reply(
        ContinuousProbeResult(
            status, MeasMode.SIX_D_CONTINUOUS_TIME, False, 1, 0, 0, 0, 0, 20.0, 1013.0, 50.0, values
        )
    )


def stream(seed: int, packets: int = 120) -> bytes:
    """Packets of 0 to 4 records, some with a bad packet status, other packets between,
    one time regression and one gap of three records."""
    rng = np.random.default_rng(seed)
    out: list[bytes] = []
    k = 0
    regressed = skipped = False
    for i in range(packets):
        n = int(rng.choice((1, 1, 1, 2, 4, 0)))
        values = []
        for _ in range(n):
            if i >= packets // 3 and not regressed:
                k, regressed = k - 1, True  # the tracker's clock did not advance
            elif i >= packets // 2 and not skipped:
                k, skipped = k + 3, True  # three records the tracker never sent
            values.append(odd_record(rng, k))
            k += 1
        status = ResultStatus.ALL_OK if rng.random() < 0.9 else int(rng.integers(1, 40))
        out.append(packet(tuple(values), status))
        if rng.random() < 0.1:
            other: ReplyMessage = (
                SystemStatusChange(SystemStatusChangeCode.TEMPERATURE_RANGE_CHANGED)
                if rng.random() < 0.5
                else ErrorResponse(CommandCode.GET_SYSTEM_STATUS, ResultStatus.SERVER_BUSY)
            )
            out.append(encode_reply(other))
        if rng.random() < 0.05:
            out.append(encode_reply(UnhandledPacket(packet_type=42, body=b"\x01\x02\x03\x04")))
    return b"".join(out)


def common_stream(seed: int, packets: int = 200) -> bytes:
    """What a measuring tracker sends: packets of one or two usable records, with its clock
    going back once (two records not after the newest: two regressions) and one gap of
    two records, and a status change between two packets."""
    rng = np.random.default_rng(seed)
    out: list[bytes] = []
    k = 0
    for i in range(packets):
        if i == packets // 3:
            k -= 2  # the tracker's clock went back
        if i == packets // 2:
            k += 2  # two records the tracker never sent
        n = int(rng.choice((1, 1, 2)))
        out.append(packet(tuple(record(rng, k + j) for j in range(n))))
        k += n
        if i == packets // 4:
            out.append(
                encode_reply(SystemStatusChange(SystemStatusChangeCode.TEMPERATURE_RANGE_CHANGED))
            )
    return b"".join(out)


def cut(data: bytes, seed: int) -> list[bytes]:
    """The bytes in chunks as recv returns them: a record split anywhere, several packets
    in one chunk."""
    rng = np.random.default_rng(seed)
    cuts = sorted({int(c) for c in rng.integers(1, len(data), size=len(data) // 150)})
    return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]


def driver_run(
    core: sample_core.CoreName, chunks: list[bytes], length_unit: LengthUnit
) -> tuple[list[Stamped[TrackerSample]], EmsconStats, int]:
    """Samples, counters and malformed chunks of the driver decoding the chunks."""
    with sample_core.using(core):
        driver = EmsconDriver(EmsconConfig("127.0.0.1", length_unit=length_unit))
    assert (driver._core_samples is not None) == (core == "compiled")
    samples: list[Stamped[TrackerSample]] = []
    for i, chunk in enumerate(chunks):
        samples += driver._process([(chunk, i)], queue=False)[1]
    return samples, driver.stats(), driver.health().malformed


def reference_run(
    data: bytes, length_unit: LengthUnit
) -> tuple[list[tuple[TrackerSample, int]], dict[str, int]]:
    """The general decoder: every packet through decode_reply, every record through
    tracker_sample, the counters by their documented rules."""
    period_ns = PERIOD_MS * 1_000_000
    view = memoryview(data)
    out: list[tuple[TrackerSample, int]] = []
    counts = dict.fromkeys(
        ("records", "pose_ok", "not_enough_leds", "pose_invalid", "record_gaps"), 0
    )
    counts |= {"time_regressions": 0, "unhandled_packets": 0, "error_responses": 0}
    last_ns = None
    while view:
        message, used = decode_reply(view)
        assert message is not None
        view = view[used:]
        if isinstance(message, UnhandledPacket):
            counts["unhandled_packets"] += 1
        if isinstance(message, ErrorResponse):
            counts["error_responses"] += 1
        if not isinstance(message, ContinuousProbeResult):
            continue
        for value in message.values:
            sample = tracker_sample(value, length_unit=length_unit, packet_status=message.status)
            device_ns = value.time_s * NS_PER_S + value.time_us * 1000
            counts["records"] += 1
            counts[
                {"ok": "pose_ok", "invalid": "pose_invalid"}.get(sample.status, sample.status)
            ] += 1
            if last_ns is not None and device_ns <= last_ns:
                counts["time_regressions"] += 1
            else:
                if last_ns is not None:
                    step = device_ns - last_ns
                    counts["record_gaps"] += max(0, (step + period_ns // 2) // period_ns - 1)
                last_ns = device_ns
            out.append((sample, device_ns))
    return out, counts


def record_bytes(value: ProbeMeasValue | None) -> bytes | None:
    """The record's numbers exactly (NaN included), in layout order."""
    if value is None:
        return None
    numbers: list[Any] = []
    for item in (
        value.status,
        value.trigger_status,
        value.rotation_status,
        value.time_s,
        value.time_us,
        value.position,
        value.position_std_dev,
        value.position_std_dev_total,
        value.position_covariance,
        value.quaternion_wxyz,
        value.rotation_angles,
        value.rotation_angle_std_dev,
        value.rotation_angle_std_dev_total,
        value.rotation_angle_covariance,
    ):
        numbers += item if isinstance(item, tuple) else [item]
    return PROBE_MEAS_VALUE_T.pack(*numbers)


def array_bits(array: Any) -> tuple[Any, ...] | None:
    if array is None:
        return None
    assert type(array) is np.ndarray
    return (
        array.shape,
        array.dtype,
        array.flags.writeable,
        array.flags.c_contiguous,
        array.tobytes(),
    )


def sample_bits(sample: TrackerSample) -> tuple[Any, ...]:
    assert type(sample.record) in (ProbeMeasValue, type(None))
    return (
        sample.status,
        array_bits(sample.A_LT_T),
        array_bits(sample.position_m),
        record_bytes(sample.record),
    )


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize(
    ("seed", "length_unit"),
    [(1, LengthUnit.METRE), (2, LengthUnit.MILLIMETRE), (3, LengthUnit.INCH)]
    + [(10 + i, unit) for i, unit in enumerate(LengthUnit)],
)
def test_the_records_decode_as_the_general_decoder_however_the_stream_is_cut(
    core: sample_core.CoreName, seed: int, length_unit: LengthUnit
) -> None:
    data = stream(seed)
    expected, counts = reference_run(data, length_unit)
    kinds = {s.status for s, _ in expected}
    assert kinds == {PoseStatus.OK, PoseStatus.NOT_ENOUGH_LEDS, PoseStatus.INVALID}
    samples, stats, malformed = driver_run(core, cut(data, seed), length_unit)
    assert malformed == 0
    assert [sample_bits(s.payload) for s in samples] == [sample_bits(s) for s, _ in expected]
    assert [s.device_time_ns for s in samples] == [t for _, t in expected]
    assert [s.sequence for s in samples] == list(range(len(expected)))
    assert {name: getattr(stats, name) for name in counts} == counts
    assert stats.time_regressions >= 1
    assert stats.record_gaps >= 3
    assert stats.status_changes > 0
    assert stats.unexpected_packets == 0


class ChunkFed(EmsconDriver):
    """The driver, pulled, reading ``chunks`` in turn where its socket would give them (a
    source below the device: no session is set up)."""

    def __init__(self, chunks: list[bytes | OSError], length_unit: LengthUnit) -> None:
        super().__init__(EmsconConfig("127.0.0.1", length_unit=length_unit))
        self.chunks = list(chunks)
        self.whole_chunks = 0  # those the compiled chunk decoding took

    def _open_transport(self) -> None:
        core_batch = self._core_batch
        if core_batch is not None:

            def counted(*args: Any) -> Any:
                got = core_batch(*args)
                self.whole_chunks += got is not None
                return got

            self._core_batch = counted

    def _read_raw(self, timeout_s: float) -> bytes | None:
        if not self.chunks:
            return None
        chunk = self.chunks.pop(0)
        if isinstance(chunk, OSError):  # the connection failed here
            raise chunk
        return chunk

    def _close_transport(self) -> None:
        pass


def drained(
    core: sample_core.CoreName, chunks: list[bytes | OSError], length_unit: LengthUnit
) -> tuple[list[Stamped[TrackerSample]], ChunkFed]:
    """Every sample ``drain`` gives of the chunks, and the driver."""
    with sample_core.using(core):
        driver = ChunkFed(chunks, length_unit)
    driver.start(receive_thread=False)
    samples: list[Stamped[TrackerSample]] = []
    try:
        while driver.chunks:
            samples += driver.drain()
        samples += driver.drain()
    finally:
        driver.close()
    return samples, driver


def packets_of(data: bytes) -> list[bytes]:
    """The stream's packets, one by one."""
    out = []
    view = memoryview(data)
    while view:
        used = decode_reply(view)[1]
        out.append(bytes(view[:used]))
        view = view[used:]
    return out


def grouped(packets: list[bytes], seed: int) -> list[bytes]:
    """The packets in chunks of one to five whole packets (a reader that fell behind)."""
    rng = np.random.default_rng(seed)
    out, at = [], 0
    while at < len(packets):
        n = int(rng.integers(1, 6))
        out.append(b"".join(packets[at : at + n]))
        at += n
    return out


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("chunking", ["packets", "grouped", "cut"])
@pytest.mark.parametrize(
    ("kind", "seed", "length_unit"),
    [
        ("common", 20, LengthUnit.METRE),
        ("mixed", 21, LengthUnit.METRE),
        ("mixed", 22, LengthUnit.MILLIMETRE),
    ],
)
def test_drain_gives_the_general_decoders_samples_and_counters_however_chunks_come(
    core: sample_core.CoreName, chunking: str, kind: str, seed: int, length_unit: LengthUnit
) -> None:
    """What ``drain`` hands over, whole chunks decoded at once by the compiled core or
    through the receive step, is what the general decoder gives, and the driver's counters
    and sequence check are as after the receive step's reading of every chunk."""
    data = common_stream(seed) if kind == "common" else stream(seed, packets=300)
    expected, counts = reference_run(data, length_unit)
    chunks: list[bytes | OSError] = list(
        {
            "packets": packets_of(data),
            "grouped": grouped(packets_of(data), seed),
            "cut": cut(data, seed),
        }[chunking]
    )
    samples, driver = drained(core, chunks, length_unit)
    assert [sample_bits(s.payload) for s in samples] == [sample_bits(s) for s, _ in expected]
    assert [s.device_time_ns for s in samples] == [t for _, t in expected]
    assert [s.sequence for s in samples] == list(range(len(expected)))
    stats = driver.stats()
    assert {name: getattr(stats, name) for name in counts} == counts
    health = driver.health()
    assert (health.received, health.accepted) == (len(expected), len(expected))
    assert (health.duplicates, health.reordered, health.malformed) == (0, 0, 0)
    assert health.gaps == counts["record_gaps"]  # the tracker's own: none in the numbering
    hosts = [s.host_ns for s in samples]
    assert hosts == sorted(hosts)
    # the stream continues in order after it, whichever path read it
    assert driver._tracker.accept(len(expected)) is not None
    assert driver._tracker.gaps == 0
    if kind == "common":
        assert stats.record_gaps == 2
        assert stats.time_regressions == 2
    if core == "compiled" and kind == "common" and chunking != "cut":
        # every chunk but the first (its number has no reference yet) and the status change
        assert driver.whole_chunks >= len(chunks) - 2
    elif core == "compiled" and chunking != "cut":
        # the chunks whose packets are all of usable records, after the first (its number
        # has no reference yet): the compiled decoding took them
        assert driver.whole_chunks >= 10
    else:
        assert driver.whole_chunks <= len(chunks) // 20


def driver_state(driver: ChunkFed) -> dict[str, Any]:
    """Everything of the driver a read moves, but its clocks' readings."""
    health = dataclasses.asdict(driver.health())
    for name in ("rate_hz", "last_sample_age_s", "state"):
        health.pop(name)
    return {
        "stats": driver.stats(),
        "health": health,
        "tracker": dict(vars(driver._tracker)),
        "driver": (driver._emitted, driver._last_record_ns, driver._beam_broken),
        "error": (driver._last_error, driver._failure, driver._reopen_at_ns is None),
    }


@pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON)
@pytest.mark.parametrize("chunking", ["packets", "grouped", "cut"])
def test_drain_leaves_the_driver_as_the_python_core_does_through_beam_breaks_and_a_failure(
    chunking: str,
) -> None:
    """The compiled chunk decoding against the Python core's receive step, both through
    ``drain``, on a measuring stream with beam breaks (the tracker's not-ready and ready)
    and a connection that fails before its end: the same samples and the same driver."""
    rng = np.random.default_rng(30)
    data, k = [], 0
    for i in range(150):
        n = int(rng.choice((1, 1, 2)))
        data.append(packet(tuple(record(rng, k + j) for j in range(n))))
        k += n
        if i % 50 == 20:  # the beam breaks, and comes back a few records later
            data.append(
                encode_reply(SystemStatusChange(SystemStatusChangeCode.MEAS_STATUS_NOT_READY))
            )
            k += 5
        if i % 50 == 22:
            data.append(encode_reply(SystemStatusChange(SystemStatusChangeCode.MEAS_STATUS_READY)))
    chunks: list[bytes | OSError] = list(
        {"packets": data, "grouped": grouped(data, 31), "cut": cut(b"".join(data), 31)}[chunking]
    )
    chunks.insert(len(chunks) * 4 // 5, OSError("the tracker went away"))
    runs = {core: drained(core, chunks, LengthUnit.MILLIMETRE) for core in ("python", "compiled")}
    (python_samples, python_driver), (samples, driver) = runs["python"], runs["compiled"]
    assert [(s.sequence, s.device_time_ns, sample_bits(s.payload)) for s in samples] == [
        (s.sequence, s.device_time_ns, sample_bits(s.payload)) for s in python_samples
    ]
    assert driver_state(driver) == driver_state(python_driver)
    assert driver.stats().beam_breaks == 3
    assert driver._last_error == "OSError: the tracker went away"
    assert sum(s.payload.status == PoseStatus.BEAM_BROKEN for s in samples) == 3
    if chunking != "cut":
        assert driver.whole_chunks > len(chunks) // 2


@pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON)
def test_a_failure_in_the_compiled_chunk_decoding_ends_the_stream_as_in_a_receive_step() -> None:
    """An error raised while a chunk is decoded in the caller's thread fails the stream
    (state ``failed``, no descriptor to wait on) and reads nothing more, as an error in the
    receive step does; the caller gets no samples and no exception."""

    class FailingDecoder(ChunkFed):
        def _open_transport(self) -> None:
            def broken(*_args: Any) -> Any:
                raise RuntimeError("the decoder broke")

            self._core_batch = broken

    with sample_core.using("compiled"):
        driver = FailingDecoder(list(packets_of(common_stream(40, packets=5))), LengthUnit.METRE)
    driver.start(receive_thread=False)
    try:
        assert driver.drain() == []
        assert driver.health().state == "failed"
        assert driver._failure == "RuntimeError: the decoder broke"
        assert driver.fileno() is None
        left = len(driver.chunks)
        assert driver.drain() == []
        assert len(driver.chunks) == left  # nothing read after the failure
    finally:
        driver.close()


@pytest.mark.parametrize("core", CORES)
def test_a_malformed_packet_is_counted_and_its_chunk_dropped_with_either_core(
    core: sample_core.CoreName,
) -> None:
    rng = np.random.default_rng(5)
    good = packet((record(rng, 0), record(rng, 1)))
    # lPacketSize one record short of lNumberOfResults' layout
    bad = bytearray(packet((record(rng, 2), record(rng, 3))))
    struct.pack_into("<i", bad, 0, len(bad) - PROBE_MEAS_VALUE_T.size)
    samples, stats, malformed = driver_run(
        core, [good, bytes(bad[: len(bad) - PROBE_MEAS_VALUE_T.size])], LengthUnit.METRE
    )
    assert malformed == 1
    assert len(samples) == 2
    assert stats.records == 2


@pytest.mark.parametrize("core", CORES)
def test_a_negative_record_count_with_a_size_to_match_is_malformed_not_a_step_back(
    core: sample_core.CoreName,
) -> None:
    # lNumberOfResults -17 and lPacketSize 68 - 17 * 212 agree with the layout, and the
    # size is negative: read as a packet, it would send the reader 3536 bytes back (over
    # and over, or before the buffer's start)
    rng = np.random.default_rng(8)
    empty = packet(())
    bad = bytearray(empty)
    struct.pack_into("<i", bad, 0, len(empty) - 17 * PROBE_MEAS_VALUE_T.size)
    struct.pack_into("<i", bad, 12, -17)
    assert probe_records_at(bytes(bad), 0) is None
    good = packet((record(rng, 0), record(rng, 1)))
    # (after it the session is set up again: nothing more of this connection is read)
    samples, stats, malformed = driver_run(core, [good, empty * 52 + bytes(bad)], LengthUnit.METRE)
    assert malformed == 1
    assert len(samples) == 2
    assert stats.records == 2


def test_probe_records_at_finds_only_whole_well_sized_packets() -> None:
    rng = np.random.default_rng(6)
    data = packet((record(rng, 0), record(rng, 1)))
    assert probe_records_at(data, 0) == (len(data), ResultStatus.ALL_OK, 2)
    assert probe_records_at(b"xx" + data, 2) == (len(data), ResultStatus.ALL_OK, 2)
    assert probe_records_at(data[:-1], 0) is None  # not all there yet
    assert probe_records_at(data[:60], 0) is None
    assert probe_records_at(encode_reply(UnhandledPacket(5 + 37, b"\0" * 80)), 0) is None
    wrong = bytearray(data)
    struct.pack_into("<i", wrong, 12, 3)  # lNumberOfResults says 3
    assert probe_records_at(bytes(wrong), 0) is None
    with pytest.raises(EmsconCodecError):
        decode_reply(bytes(wrong))  # and the general decoder rejects it


@pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON)
def test_the_compiled_twin_gives_the_python_samples_or_none() -> None:
    with sample_core.using("compiled"):
        core = sample_core.compiled()
    assert core is not None
    rng = np.random.default_rng(7)
    for unit in LengthUnit:
        scale = METRES_PER_LENGTH_UNIT[unit]
        for i in range(300):
            values = tuple(odd_record(rng, 4 * i + j) for j in range(int(rng.integers(0, 4))))
            status = ResultStatus.ALL_OK if i % 10 else ResultStatus.SERVER_BUSY
            data = b"\x07" * 3 + packet(values, status)
            args = (3 + 68, len(values), status, scale, UNIT_QUATERNION_TOLERANCE)
            got = core.probe_samples(data, *args, ReceivedTrackerSample, PoseStatus.OK)
            python = [fast_tracker_sample(v, scale, status) for v in values]
            if status != ResultStatus.ALL_OK or any(s is None for s in python):
                assert got is None
                continue
            assert got is not None
            assert [(sample_bits(s), t) for s, t in got] == [
                (sample_bits(s), v.time_s * NS_PER_S + v.time_us * 1000)
                for s, v in zip(python, values, strict=True)
                if s is not None
            ]
            assert all(s.record == v for (s, _), v in zip(got, values, strict=True))
        # what it does not read is left to the Python path
        data = packet((record(rng, 0),))
        other = (scale, UNIT_QUATERNION_TOLERANCE, ReceivedTrackerSample, PoseStatus.OK)
        assert core.probe_samples(bytearray(data), 68, 1, 0, *other) is None
        assert core.probe_samples(data, 69, 1, 0, *other) is None  # runs past the end
        assert core.probe_samples(data, 68, 2, 0, *other) is None
        assert core.probe_samples(data, -1, 1, 0, *other) is None
        assert core.probe_samples(data, 68, 0, 0, *other) == []


def test_the_fast_python_path_agrees_with_tracker_sample_where_it_answers() -> None:
    rng = np.random.default_rng(8)
    answered = 0
    for unit in LengthUnit:
        scale = METRES_PER_LENGTH_UNIT[unit]
        for i in range(400):
            value = odd_record(rng, i)
            status = ResultStatus.ALL_OK if i % 7 else ResultStatus.NOT_IMPLEMENTED
            fast = fast_tracker_sample(value, scale, status)
            reference = tracker_sample(value, length_unit=unit, packet_status=status)
            if fast is None:
                assert reference.status != PoseStatus.OK or status != ResultStatus.ALL_OK
                continue
            answered += 1
            assert sample_bits(fast) == sample_bits(reference)
            assert fast.record is value
    assert answered > 200


def test_a_received_sample_decodes_its_record_when_read_and_behaves_as_a_tracker_sample() -> None:
    rng = np.random.default_rng(9)
    value = record(rng, 0, status=0)  # an int, as decoded (its repr is compared)
    raw = packet((value,))[68:]
    pose, position = np.eye(4), np.zeros(3)
    sample = ReceivedTrackerSample(PoseStatus.OK, pose, position, None, raw)
    assert isinstance(sample, TrackerSample)
    assert sample.record == value
    assert sample.record is sample.record  # decoded once, then kept
    assert sample.pose_available
    with pytest.raises(dataclasses.FrozenInstanceError):
        sample.status = PoseStatus.INVALID  # type: ignore[misc]
    with pytest.raises(AttributeError):
        _ = sample.no_such_field
    fresh = ReceivedTrackerSample(PoseStatus.OK, pose, position, None, raw)
    changed = dataclasses.replace(fresh, status=PoseStatus.INVALID)
    assert changed.status == PoseStatus.INVALID
    assert changed.record == value
    assert changed.A_LT_T is pose
    assert copy.copy(fresh).record == value
    assert repr(fresh).endswith(f"record={value!r})")


def test_the_compiled_twin_decides_a_record_by_the_python_path_s_constants() -> None:
    # probe_samples has them as numbers (rotation & 0x7f == 1; statuses 2 and 3 bad): a
    # change on either side must show here, not as two paths that drift apart
    assert emscon._ROTATION_DECIDING == 0x7F
    assert emscon._ROTATION_USABLE == 1
    assert {int(s) for s in emscon._BAD_MEASUREMENT} == {2, 3}
    assert int(ResultStatus.ALL_OK) == 0
