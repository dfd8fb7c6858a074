"""Leica emScon driver against the emulated tracker over loopback, and the emulator itself.

Everything runs over real TCP sockets on 127.0.0.1 with OS-chosen ports; the autouse leak
check in conftest.py fails any test that leaves a thread or a socket behind. Wall-time
bounds are generous sanity checks only (this runs on a loaded 2-core machine).
"""

from __future__ import annotations

import itertools
import math
import socket
import struct
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError, DriverOptions, Stamped
from ftbridge.drivers.emscon import (
    EmsconConfig,
    EmsconDriver,
    PoseStatus,
    ReplyStream,
    TrackerSample,
    tracker_sample,
)
from ftbridge.drivers.emscon_codec import (
    AngleUnit,
    CommandAnswer,
    CommandCode,
    CommandMessage,
    ContinuousProbeResult,
    EmsconCodecError,
    ErrorResponse,
    LengthUnit,
    MeasMode,
    MeasurementStatus,
    OtherCommand,
    ProbeMeasValue,
    ReplyMessage,
    ResultStatus,
    RotationStatus,
    SetContinuousTimeModeParams,
    SetMeasurementMode,
    SetUnits,
    StartMeasurement,
    StopMeasurement,
    SystemStatusChange,
    SystemStatusChangeCode,
    TemperatureUnit,
    UnhandledPacket,
    encode_command,
    encode_reply,
    encode_rotation_status,
)
from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import exp_so3, make_transform, matrix_to_quat_wxyz
from ftbridge.sim_devices.emscon_emulator import (
    MULTI_CONNECTIONS_NOT_ALLOWED,
    ROTATION_NOT_ENOUGH_LEDS,
    ROTATION_OK,
    EmsconEmulator,
    EmsconEmulatorConfig,
    TrackerMeasurementSource,
    TrackerSession,
)

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"
FAST = DriverOptions(
    silence_timeout_s=0.3, poll_interval_s=0.02, backoff_initial_s=0.02, backoff_max_s=0.2
)
PERIOD_MS = 4
PERIOD_NS = PERIOD_MS * 1_000_000
NOMINAL_HZ = 1000 / PERIOD_MS
#: Pose agreement expected from a float64 round trip (matrix -> quaternion -> matrix, and a
#: length unit there and back).
POSE_ATOL = 1e-12

Interval = tuple[float, float]


class TurningProbe:
    """A T-Mac turning slowly about a fixed axis while its origin drifts on a circle.

    Intervals are in seconds after ``origin_s``: the beam is broken during ``beam_breaks``
    and the LEDs are hidden from the camera during ``hidden_leds``.
    """

    axis = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    turn_rate_rad_s = 0.4

    def __init__(
        self,
        origin_s: float,
        beam_breaks: Sequence[Interval] = (),
        hidden_leds: Sequence[Interval] = (),
    ) -> None:
        self.origin_s = origin_s
        self.beam_breaks = beam_breaks
        self.hidden_leds = hidden_leds

    def elapsed_s(self, t_s: float) -> float:
        return t_s - self.origin_s

    def pose(self, t_s: float) -> FloatArray:
        u = self.elapsed_s(t_s)
        rotation = exp_so3(self.axis * (0.3 + self.turn_rate_rad_s * u))
        position = [1.5 + 0.2 * math.cos(0.5 * u), -0.8 + 0.2 * math.sin(0.5 * u), 0.3 + 0.05 * u]
        return make_transform(rotation, position)

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        u = self.elapsed_s(t_s)
        if any(a <= u < b for a, b in self.beam_breaks):
            return None, ROTATION_OK
        hidden = any(a <= u < b for a, b in self.hidden_leds)
        return self.pose(t_s), ROTATION_NOT_ENOUGH_LEDS if hidden else ROTATION_OK


class FixedProbe:
    """A T-Mac that does not move."""

    def __init__(self, A_LT_T: FloatArray, rotation: RotationStatus = ROTATION_OK) -> None:
        self.A_LT_T = A_LT_T
        self.rotation = rotation

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        return self.A_LT_T, self.rotation


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def collect(driver: EmsconDriver, duration_s: float) -> list[Stamped[TrackerSample]]:
    samples = []
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    return samples


def collect_count(
    driver: EmsconDriver, count: int, timeout_s: float = 20.0
) -> list[Stamped[TrackerSample]]:
    """The next ``count`` samples, however long the machine takes (up to ``timeout_s``)."""
    samples: list[Stamped[TrackerSample]] = []
    deadline = time.monotonic() + timeout_s
    while len(samples) < count and time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    assert len(samples) == count, f"{len(samples)} of {count} samples in {timeout_s} s"
    return samples


def records(samples: list[Stamped[TrackerSample]]) -> list[Stamped[TrackerSample]]:
    return [s for s in samples if s.payload.status != PoseStatus.BEAM_BROKEN]


def device_s(sample: Stamped[TrackerSample]) -> float:
    assert sample.device_time_ns is not None
    return sample.device_time_ns / 1e9


def assert_poses_match(samples: list[Stamped[TrackerSample]], source: TurningProbe) -> None:
    """Every usable pose equals the source's at the record's tracker time."""
    for sample in samples:
        pose = sample.payload.A_LT_T
        assert pose is not None, sample.payload.status
        np.testing.assert_allclose(pose, source.pose(device_s(sample)), rtol=0, atol=POSE_ATOL)


def resumed(driver: EmsconDriver, after_s: float) -> bool:
    """True once a record taken after ``after_s`` (tracker time) is received."""
    return any(s.device_time_ns is not None and device_s(s) > after_s for s in collect(driver, 0.1))


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as resources:
        yield resources


def start_emulator(
    stack: ExitStack, source: TrackerMeasurementSource, **config: Any
) -> EmsconEmulator:
    emulator = EmsconEmulator(source, EmsconEmulatorConfig(host=LOOPBACK, **config))
    return stack.enter_context(emulator)


def driver_config(emulator: EmsconEmulator, **overrides: Any) -> EmsconConfig:
    config = EmsconConfig(
        host=LOOPBACK, port=emulator.address[1], time_separation_ms=PERIOD_MS, options=FAST
    )
    return replace(config, **overrides)


def start_driver(stack: ExitStack, emulator: EmsconEmulator, **overrides: Any) -> EmsconDriver:
    return stack.enter_context(EmsconDriver(driver_config(emulator, **overrides)))


# --- streaming -------------------------------------------------------------------------------


def test_streams_one_record_per_period_with_the_source_pose_on_the_tracker_clock(
    stack: ExitStack,
) -> None:
    # What the stream carries, not how fast the host delivers it (that is the machine's
    # load: the rates are measured by the benchmarks).
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    samples = collect_count(driver, int(NOMINAL_HZ))
    health, stats = driver.health(), driver.stats()

    assert {s.payload.status for s in samples} == {PoseStatus.OK}
    assert_poses_match(samples, source)
    host_s = np.array([s.host_ns for s in samples]) / 1e9
    device_ns = np.array([s.device_time_ns for s in samples])
    assert np.all(np.diff(device_ns) == PERIOD_NS)  # monotonic, one record per period
    latency_s = host_s - device_ns / 1e9  # both clocks are the host's monotonic clock
    assert np.all(latency_s >= -1e-6)  # nothing arrives before it was measured
    first = samples[0].sequence
    assert [s.sequence for s in samples] == list(range(first, first + len(samples)))
    assert stats.records >= len(samples)
    assert stats.pose_ok == stats.records
    assert (stats.record_gaps, stats.time_regressions, stats.beam_breaks) == (0, 0, 0)
    assert (health.state, health.malformed, health.reconnects) == ("streaming", 0, 0)


@pytest.mark.parametrize(
    ("length_unit", "results_per_packet", "chunk_bytes"),
    [(LengthUnit.MILLIMETRE, 3, 50), (LengthUnit.INCH, 5, 37)],
    ids=["mm-3-per-packet-50-byte-pieces", "inch-5-per-packet-37-byte-pieces"],
)
def test_poses_are_in_metres_whatever_the_unit_and_however_packets_are_cut(
    stack: ExitStack, length_unit: LengthUnit, results_per_packet: int, chunk_bytes: int
) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(
        stack, source, results_per_packet=results_per_packet, chunk_bytes=chunk_bytes
    )
    driver = start_driver(stack, emulator, length_unit=length_unit)
    samples = collect_count(driver, int(0.5 * NOMINAL_HZ))
    assert_poses_match(samples, source)
    device_ns = np.array([s.device_time_ns for s in samples])
    assert np.all(np.diff(device_ns) == PERIOD_NS)
    assert emulator.session.settings.length_unit == length_unit
    assert driver.health().malformed == 0


def test_a_beam_break_is_one_event_then_expected_silence_then_recovery(stack: ExitStack) -> None:
    # The break is longer than the silence timeout: it must not look like a dead link.
    source = TurningProbe(time.monotonic(), beam_breaks=[(0.3, 0.8)], hidden_leds=[(1.0, 1.1)])
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    samples: list[Stamped[TrackerSample]] = []
    states_during_break = set()
    while source.elapsed_s(time.monotonic()) < 1.3:
        sample = driver.recv(timeout_s=0.02)
        if sample is not None:
            samples.append(sample)
        if 0.45 < source.elapsed_s(time.monotonic()) < 0.75:
            states_during_break.add(driver.health().state)

    events = [i for i, s in enumerate(samples) if s.payload.status == PoseStatus.BEAM_BROKEN]
    assert len(events) == 1
    event = samples[events[0]]
    assert event.device_time_ns is None
    assert event.payload.A_LT_T is None
    assert event.payload.position_m is None
    before = [source.elapsed_s(device_s(s)) for s in samples[: events[0]]]
    after = [source.elapsed_s(device_s(s)) for s in samples[events[0] + 1 :]]
    assert max(before) < 0.3
    assert 0.8 <= min(after) < 0.8 + PERIOD_MS / 1000 + 1e-6
    assert states_during_break == {"paused"}

    hidden = [s for s in records(samples) if 1.0 <= source.elapsed_s(device_s(s)) < 1.1]
    assert len(hidden) >= 20
    for sample in hidden:
        assert sample.payload.status == PoseStatus.NOT_ENOUGH_LEDS
        assert sample.payload.A_LT_T is None
        assert sample.payload.position_m is not None
        expected = source.pose(device_s(sample))[:3, 3]
        np.testing.assert_allclose(sample.payload.position_m, expected, rtol=0, atol=POSE_ATOL)
    assert_poses_match([s for s in records(samples) if s not in hidden], source)

    stats, health = driver.stats(), driver.health()
    assert (stats.beam_breaks, stats.beam_broken, stats.error_responses) == (1, False, 1)
    assert stats.last_error_status == ResultStatus.MEASUREMENT_STATUS_NOT_READY
    assert stats.not_enough_leds == len(hidden)
    assert stats.record_gaps == 0  # the break is not counted as lost records
    assert (health.reconnects, health.malformed) == (0, 0)
    assert emulator.stats().beam_breaks == 1


# --- faults ----------------------------------------------------------------------------------


def test_a_stalled_tracker_is_detected_by_silence_and_the_stream_resumes(
    stack: ExitStack,
) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    last_before = collect(driver, 0.3)[-1]
    stalled_at_s = time.monotonic()
    emulator.stall()
    assert wait_until(lambda: driver.health().reconnects >= 1)
    detected_after_s = time.monotonic() - stalled_at_s
    assert detected_after_s >= FAST.silence_timeout_s
    assert wait_until(lambda: resumed(driver, stalled_at_s))
    fresh = [s for s in collect(driver, 0.2) if device_s(s) > stalled_at_s]
    assert len(fresh) >= 20
    assert_poses_match(fresh, source)
    assert fresh[0].sequence > last_before.sequence
    stats = emulator.stats()
    # the old connection is gone before the new one arrives: not refused as a second client
    assert (stats.connections_accepted, stats.connections_refused) == (2, 0)
    assert driver.health().last_error is None
    assert driver.health().state == "streaming"


def test_a_dropped_connection_is_reopened(stack: ExitStack) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    collect(driver, 0.2)
    dropped_at_s = time.monotonic()
    emulator.drop_connection()
    assert wait_until(lambda: driver.health().reconnects >= 1)
    assert wait_until(lambda: resumed(driver, dropped_at_s))
    health = driver.health()
    assert health.last_error is not None
    assert "reset" in health.last_error or "closed" in health.last_error
    assert emulator.stats().connections_accepted == 2


@pytest.mark.parametrize(
    "garbage",
    [
        struct.pack("<ii", 7, 5),  # lPacketSize below the header's own size
        struct.pack("<iiiii", 20, 1, 49, 0, 0),  # an ErrorResponseT is 16 bytes, not 20
    ],
    ids=["absurd-size", "wrong-layout"],
)
def test_malformed_bytes_are_counted_and_the_connection_is_reset(
    stack: ExitStack, garbage: bytes
) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    collect(driver, 0.2)
    injected_at_s = time.monotonic()
    emulator.inject_bytes(garbage)
    assert wait_until(lambda: driver.health().reconnects >= 1)
    assert wait_until(lambda: resumed(driver, injected_at_s))
    health = driver.health()
    assert health.malformed == 1
    assert health.last_error is not None
    assert "framing lost" in health.last_error
    assert emulator.stats().connections_accepted == 2
    assert_poses_match(records(collect(driver, 0.1)), source)


def test_a_packet_of_an_unmodelled_type_is_skipped_in_step(stack: ExitStack) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    collect(driver, 0.1)
    emulator.inject_bytes(encode_reply(UnhandledPacket(packet_type=42, body=bytes(range(12)))))
    samples = collect_count(driver, int(0.3 * NOMINAL_HZ))
    assert_poses_match(samples, source)
    assert np.all(np.diff([s.device_time_ns for s in samples]) == PERIOD_NS)
    assert driver.stats().unhandled_packets == 1
    health = driver.health()
    assert (health.malformed, health.reconnects) == (0, 0)


def test_a_configuration_change_on_the_tracker_sets_the_session_up_again(
    stack: ExitStack,
) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    collect(driver, 0.1)
    changed_at_s = time.monotonic()
    emulator.inject_bytes(encode_reply(SystemStatusChange(SystemStatusChangeCode.UNITS_CHANGED)))
    assert wait_until(lambda: driver.health().reconnects >= 1)
    assert wait_until(lambda: resumed(driver, changed_at_s))
    health = driver.health()
    assert health.last_error is not None
    assert "UNITS_CHANGED" in health.last_error
    assert health.malformed == 0
    assert emulator.stats().connections_accepted == 2


def test_records_the_tracker_skipped_are_counted_as_gaps(stack: ExitStack) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    samples = collect(driver, 0.1)
    emulator.skip_next(5)
    samples += collect(driver, 0.2)
    steps = np.diff([s.device_time_ns for s in samples])
    assert sorted(set(steps.tolist())) == [PERIOD_NS, 6 * PERIOD_NS]
    assert driver.stats().record_gaps == 5
    assert emulator.stats().results_skipped == 5
    assert driver.health().gaps == 5  # the status shows what the tracker never sent


def test_out_of_place_packets_are_counted_and_streaming_goes_on(stack: ExitStack) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    collect(driver, 0.1)
    stale = replace(RESULT_PACKET, values=(probe_value(time_s=0),))  # long before now
    emulator.inject_bytes(encode_reply(stale))
    emulator.inject_bytes(encode_reply(CommandAnswer(CommandCode.STOP_MEASUREMENT, 0)))
    samples = collect(driver, 0.3)
    old = [s for s in samples if s.device_time_ns == 250_000]
    assert len(old) == 1  # delivered as it came, flagged only in the counters
    assert_poses_match([s for s in samples if s not in old], source)
    stats, health = driver.stats(), driver.health()
    assert (stats.time_regressions, stats.unexpected_packets, stats.record_gaps) == (1, 1, 0)
    assert (health.malformed, health.reconnects) == (0, 0)


@pytest.mark.parametrize(
    ("command", "name", "status"),
    [
        (CommandCode.SET_UNITS, "ES_C_SetUnits", ResultStatus.WRONG_PARAMETER_1),
        (
            CommandCode.SET_MEASUREMENT_MODE,
            "ES_C_SetMeasurementMode",
            ResultStatus.SIX_D_MODE_NOT_ALLOWED,
        ),
        (
            CommandCode.SET_CONTINUOUS_TIME_MODE_PARAMS,
            "ES_C_SetContinuousTimeModeParams",
            ResultStatus.WRONG_PARAMETER_2,
        ),
        (
            CommandCode.START_MEASUREMENT,
            "ES_C_StartMeasurement",
            ResultStatus.NO_ACTIVE_MEASUREMENT_PROBE,
        ),
    ],
)
def test_a_failed_command_raises_a_driver_error_naming_the_command_and_status(
    stack: ExitStack, command: int, name: str, status: ResultStatus
) -> None:
    emulator = start_emulator(stack, TurningProbe(time.monotonic()))
    emulator.reject_command(command, status)
    driver = EmsconDriver(driver_config(emulator))
    stack.callback(driver.close)
    with pytest.raises(DriverError, match=rf"{name} failed with status {status} \({status.name}\)"):
        driver.start()
    assert not emulator.measuring
    assert wait_until(lambda: emulator.stats().rejected_commands == 1)


def test_the_driver_initialises_a_tracker_that_is_not_and_only_then(stack: ExitStack) -> None:
    emulator = start_emulator(stack, TurningProbe(time.monotonic()), initialized=False)
    driver = start_driver(stack, emulator)
    collect(driver, 0.1)
    assert emulator.session.initialized
    assert driver.stats().initializations == 1
    driver.close()
    again = start_driver(stack, emulator)
    collect(again, 0.1)
    assert again.stats().initializations == 0


def test_no_answer_within_the_timeout_raises(stack: ExitStack) -> None:
    emulator = start_emulator(stack, TurningProbe(time.monotonic()))
    emulator.stall()
    driver = EmsconDriver(driver_config(emulator, io_timeout_s=0.2))
    stack.callback(driver.close)
    began_s = time.monotonic()
    with pytest.raises(DriverError, match=r"no answer to ES_C_GetSystemStatus within 0.2 s"):
        driver.start()
    assert 0.2 <= time.monotonic() - began_s < 1.0


def test_an_unreachable_tracker_raises() -> None:
    with socket.socket() as probe:
        probe.bind((LOOPBACK, 0))
        port = probe.getsockname()[1]  # nobody listens here once the socket is closed
    driver = EmsconDriver(EmsconConfig(host=LOOPBACK, port=port, options=FAST))
    with pytest.raises(DriverError, match="cannot connect"):
        driver.start()
    driver.close()


def test_a_second_client_is_refused_and_the_first_keeps_streaming(stack: ExitStack) -> None:
    source = TurningProbe(time.monotonic())
    emulator = start_emulator(stack, source)
    first = start_driver(stack, emulator)
    collect(first, 0.1)
    second = EmsconDriver(driver_config(emulator))
    stack.callback(second.close)
    refused_at_s = time.monotonic()
    with pytest.raises(
        DriverError, match=r"ES_C_GetSystemStatus failed with status 10011 \(MULTI_CONNECTIONS"
    ):
        second.start()
    assert wait_until(lambda: resumed(first, refused_at_s))
    stats = emulator.stats()
    assert (stats.connections_accepted, stats.connections_refused) == (1, 1)
    assert first.health().reconnects == 0


def test_close_is_idempotent_and_stops_the_measurement(stack: ExitStack) -> None:
    emulator = start_emulator(stack, TurningProbe(time.monotonic()))
    driver = EmsconDriver(driver_config(emulator)).start()
    assert emulator.measuring
    driver.close()
    driver.close()
    assert driver.health().state == "closed"
    assert wait_until(lambda: not emulator.measuring)
    with pytest.raises(DriverError, match="closed"):
        driver.start()


@pytest.mark.offline
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("host", ""),
        ("port", 0),
        ("port", 70000),
        ("time_separation_ms", 0),
        ("time_separation_ms", 2.5),
        ("length_unit", 9),
        ("io_timeout_s", 0.0),
        ("options", None),
    ],
)
def test_bad_config_is_rejected_before_any_io(field: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=f"emscon.{field}"):
        replace(EmsconConfig(host=LOOPBACK), **{field: value})


# --- records to samples (pure) ---------------------------------------------------------------


def probe_value(
    *,
    position: tuple[float, float, float] = (1.0, -2.0, 0.5),
    quaternion: tuple[float, float, float, float] = (0.5, 0.5, -0.5, 0.5),
    rotation: RotationStatus = ROTATION_OK,
    status: int = MeasurementStatus.ALL_OK,
    time_s: int = 100,
) -> ProbeMeasValue:
    return ProbeMeasValue(
        status=status,
        trigger_status=0,
        rotation_status=encode_rotation_status(rotation),
        time_s=time_s,
        time_us=250,
        position=position,
        position_std_dev=(0.0, 0.0, 0.0),
        position_std_dev_total=0.0,
        position_covariance=(0.0, 0.0, 0.0),
        quaternion_wxyz=quaternion,
        rotation_angles=(0.0, 0.0, 0.0),
        rotation_angle_std_dev=(0.0, 0.0, 0.0),
        rotation_angle_std_dev_total=0.0,
        rotation_angle_covariance=(0.0, 0.0, 0.0),
    )


@pytest.mark.offline
def test_a_good_record_gives_the_pose_from_position_and_quaternion() -> None:
    # q = (w, x, y, z) = (1, 1, -1, 1) / 2 in
    # R = [[1 - 2(y2 + z2), 2(xy - wz), 2(xz + wy)],
    #      [2(xy + wz), 1 - 2(x2 + z2), 2(yz - wx)],
    #      [2(xz - wy), 2(yz + wx), 1 - 2(x2 + y2)]]
    # gives R = [[0, -1, 0], [0, 0, -1], [1, 0, 0]].
    sample = tracker_sample(probe_value(), length_unit=LengthUnit.METRE)
    assert sample.status == PoseStatus.OK
    assert sample.pose_available
    expected = make_transform([[0, -1, 0], [0, 0, -1], [1, 0, 0]], [1.0, -2.0, 0.5])
    assert sample.A_LT_T is not None
    np.testing.assert_allclose(sample.A_LT_T, expected, atol=1e-15)


@pytest.mark.offline
def test_a_record_in_millimetres_gives_metres() -> None:
    value = probe_value(position=(1000.0, -2000.0, 500.0))
    sample = tracker_sample(value, length_unit=LengthUnit.MILLIMETRE)
    assert sample.A_LT_T is not None
    assert sample.position_m is not None
    np.testing.assert_allclose(sample.position_m, [1.0, -2.0, 0.5], rtol=1e-15)
    np.testing.assert_allclose(sample.A_LT_T[:3, 3], [1.0, -2.0, 0.5], rtol=1e-15)


@pytest.mark.offline
@pytest.mark.parametrize(
    ("value", "packet_status", "expected"),
    [
        (probe_value(rotation=ROTATION_NOT_ENOUGH_LEDS), 0, PoseStatus.NOT_ENOUGH_LEDS),
        (probe_value(rotation=RotationStatus()), 0, PoseStatus.INVALID),
        (
            probe_value(rotation=RotationStatus(status_6d_valid=True, rms_too_high=True)),
            0,
            PoseStatus.INVALID,
        ),
        (probe_value(quaternion=(0.0, 0.0, 0.0, 0.0)), 0, PoseStatus.INVALID),
        (probe_value(quaternion=(math.nan, 0.0, 0.0, 1.0)), 0, PoseStatus.INVALID),
        (probe_value(status=MeasurementStatus.SPEED_EXCEEDED), 0, PoseStatus.INVALID),
        (probe_value(position=(math.inf, 0.0, 0.0)), 0, PoseStatus.INVALID),
        (probe_value(), ResultStatus.BAD_6D_RESULT, PoseStatus.INVALID),
    ],
    ids=[
        "not-enough-leds",
        "6d-not-valid",
        "rms-too-high",
        "zero-quaternion",
        "nan-quaternion",
        "speed-exceeded",
        "infinite-position",
        "bad-packet-status",
    ],
)
def test_a_record_without_a_usable_orientation_gives_no_pose(
    value: ProbeMeasValue, packet_status: int, expected: PoseStatus
) -> None:
    sample = tracker_sample(value, length_unit=LengthUnit.METRE, packet_status=packet_status)
    assert sample.status == expected
    assert sample.A_LT_T is None
    assert not sample.pose_available
    assert sample.record is value
    assert sample.position_m is not None


@pytest.mark.offline
def test_a_speed_warning_still_gives_the_pose() -> None:
    sample = tracker_sample(
        probe_value(status=MeasurementStatus.SPEED_WARNING), length_unit=LengthUnit.METRE
    )
    assert sample.status == PoseStatus.OK


# --- the reply stream (pure) -----------------------------------------------------------------

RESULT_PACKET = ContinuousProbeResult(
    status=0,
    measurement_mode=MeasMode.SIX_D_CONTINUOUS_TIME,
    is_try_mode=False,
    internal_probe_id=3,
    field_number=0,
    tip_status=0,
    internal_tip_adapter_id=0,
    tip_adapter_interface=0,
    temperature=20.5,
    pressure=1001.0,
    humidity=40.0,
    values=(probe_value(), probe_value(rotation=ROTATION_NOT_ENOUGH_LEDS)),
)
STREAM_MESSAGES: list[ReplyMessage] = [
    CommandAnswer(CommandCode.SET_UNITS, ResultStatus.ALL_OK),
    SystemStatusChange(SystemStatusChangeCode.UNITS_CHANGED),
    RESULT_PACKET,
    ErrorResponse(CommandCode.START_MEASUREMENT, ResultStatus.MEASUREMENT_STATUS_NOT_READY),
    UnhandledPacket(packet_type=42, body=b"\x01\x02\x03\x04"),
]
STREAM_BYTES = b"".join(encode_reply(m) for m in STREAM_MESSAGES)


def drain_stream(stream: ReplyStream) -> list[ReplyMessage]:
    messages = []
    while (message := stream.next_message()) is not None:
        messages.append(message)
    return messages


@pytest.mark.offline
@settings(derandomize=True, deadline=None, max_examples=200)
@given(st.lists(st.integers(0, len(STREAM_BYTES)), max_size=12))
def test_the_reply_stream_decodes_the_same_packets_however_the_bytes_are_cut(
    cuts: list[int],
) -> None:
    stream = ReplyStream()
    messages = []
    bounds = [0, *sorted(cuts), len(STREAM_BYTES)]
    for start, end in itertools.pairwise(bounds):
        stream.feed(STREAM_BYTES[start:end])
        messages += drain_stream(stream)
    assert messages == STREAM_MESSAGES
    assert stream.pending_bytes == 0


@pytest.mark.offline
def test_the_reply_stream_keeps_what_follows_the_packet_it_was_asked_for() -> None:
    stream = ReplyStream()
    stream.feed(STREAM_BYTES[:-3])
    assert stream.next_message() == STREAM_MESSAGES[0]
    assert stream.pending_bytes == len(STREAM_BYTES) - len(encode_reply(STREAM_MESSAGES[0])) - 3
    assert drain_stream(stream) == STREAM_MESSAGES[1:-1]
    stream.feed(STREAM_BYTES[-3:])
    assert drain_stream(stream) == STREAM_MESSAGES[-1:]


@pytest.mark.offline
def test_the_reply_stream_drops_its_buffer_when_the_framing_is_lost() -> None:
    stream = ReplyStream()
    stream.feed(encode_reply(STREAM_MESSAGES[0]) + struct.pack("<ii", 3, 0) + STREAM_BYTES)
    assert stream.next_message() == STREAM_MESSAGES[0]
    with pytest.raises(EmsconCodecError, match="lPacketSize 3"):
        stream.next_message()
    assert stream.pending_bytes == 0
    assert stream.next_message() is None


# --- the emulator over a raw client ----------------------------------------------------------


class RawClient:
    """A minimal emScon client: commands out, replies in, no driver logic."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.sock = socket.create_connection(address, timeout=2.0)
        self.stream = ReplyStream()

    def close(self) -> None:
        self.sock.close()

    def read(self) -> ReplyMessage:
        while (message := self.stream.next_message()) is None:
            chunk = self.sock.recv(65536)
            assert chunk, "the emulator closed the connection"
            self.stream.feed(chunk)
        return message

    def command(self, command: CommandMessage) -> tuple[int, list[ReplyMessage]]:
        """Send ``command``; its answer's status and whatever came before the answer."""
        self.sock.sendall(encode_command(command))
        before: list[ReplyMessage] = []
        while not isinstance(reply := self.read(), CommandAnswer):
            before.append(reply)
        return reply.status, before

    def read_results(self, count: int) -> list[ProbeMeasValue]:
        values: list[ProbeMeasValue] = []
        while len(values) < count:
            reply = self.read()
            if isinstance(reply, ContinuousProbeResult):
                values += reply.values
        return values


def raw_client(stack: ExitStack, emulator: EmsconEmulator) -> RawClient:
    client = RawClient(emulator.address)
    stack.callback(client.close)
    return client


def start_6d(client: RawClient, separation_ms: int = PERIOD_MS, points: int = 0) -> None:
    assert client.command(SetMeasurementMode(MeasMode.SIX_D_CONTINUOUS_TIME))[0] == 0
    assert client.command(SetContinuousTimeModeParams(separation_ms, points))[0] == 0
    assert client.command(StartMeasurement())[0] == 0


def test_the_emulator_reports_in_the_units_set_and_its_angles_are_fixed_axis_xyz(
    stack: ExitStack,
) -> None:
    rx, ry, rz = 0.1, -0.2, 0.3
    # R = Rz(rz) Ry(ry) Rx(rx)
    rotation = (
        exp_so3(np.array([0.0, 0.0, rz]))
        @ exp_so3(np.array([0.0, ry, 0.0]))
        @ exp_so3(np.array([rx, 0.0, 0.0]))
    )
    A_LT_T = make_transform(rotation, [1.25, -0.5, 2.0])
    emulator = start_emulator(stack, FixedProbe(A_LT_T), temperature_c=20.0)
    client = raw_client(stack, emulator)

    status, _ = client.command(SetUnits(angle_unit=AngleUnit.RADIAN))
    assert status == ResultStatus.ALL_OK
    start_6d(client)
    in_metres = client.read_results(1)[0]
    assert client.command(StopMeasurement())[0] == 0
    status, _ = client.command(
        SetUnits(
            length_unit=LengthUnit.MILLIMETRE,
            angle_unit=AngleUnit.DEGREE,
            temperature_unit=TemperatureUnit.FAHRENHEIT,
        )
    )
    assert status == ResultStatus.ALL_OK
    assert client.command(StartMeasurement())[0] == 0
    reply = client.read()
    while not isinstance(reply, ContinuousProbeResult):
        reply = client.read()
    in_millimetres = reply.values[0]

    np.testing.assert_allclose(in_metres.position, [1.25, -0.5, 2.0], rtol=1e-15)
    np.testing.assert_allclose(in_metres.rotation_angles, [rx, ry, rz], rtol=1e-12)
    np.testing.assert_allclose(in_metres.quaternion_wxyz, matrix_to_quat_wxyz(rotation))
    np.testing.assert_allclose(in_millimetres.position, [1250.0, -500.0, 2000.0], rtol=1e-15)
    np.testing.assert_allclose(in_millimetres.rotation_angles, np.degrees([rx, ry, rz]), rtol=1e-12)
    np.testing.assert_allclose(in_millimetres.position_std_dev, [0.01] * 3, rtol=1e-12)
    assert reply.temperature == pytest.approx(68.0)  # 20 C
    assert in_millimetres.quaternion_wxyz == in_metres.quaternion_wxyz
    assert in_metres.rotation_flags.pose_usable


def test_the_emulator_answers_what_it_does_not_model_or_cannot_do(stack: ExitStack) -> None:
    emulator = start_emulator(stack, FixedProbe(np.eye(4)))
    client = raw_client(stack, emulator)
    assert client.command(OtherCommand(200))[0] == ResultStatus.NOT_IMPLEMENTED  # not a command
    # ES_C_GetTrackerDiagnostics: in the header, not modelled
    assert client.command(OtherCommand(88))[0] == ResultStatus.NOT_IMPLEMENTED
    # ES_C_GetUnits with a parameter it does not take
    assert client.command(OtherCommand(6, b"\0" * 4))[0] == ResultStatus.WRONG_PARAMETER
    assert (
        client.command(SetMeasurementMode(MeasMode.SIX_D_GRID))[0] == ResultStatus.NOT_IMPLEMENTED
    )
    assert client.command(SetUnits(length_unit=17))[0] == ResultStatus.WRONG_PARAMETER_1
    assert client.command(SetUnits(angle_unit=5))[0] == ResultStatus.WRONG_PARAMETER_2
    assert client.command(SetContinuousTimeModeParams(0))[0] == ResultStatus.WRONG_PARAMETER_1
    assert (
        client.command(SetContinuousTimeModeParams(4, use_region=True))[0]
        == ResultStatus.NOT_IMPLEMENTED
    )
    start_6d(client)
    assert client.command(StartMeasurement())[0] == ResultStatus.SERVER_BUSY
    stats = emulator.stats()
    assert (stats.commands, stats.unknown_commands, stats.not_implemented) == (12, 1, 1)


def test_the_emulator_stops_after_the_number_of_points(stack: ExitStack) -> None:
    emulator = start_emulator(stack, FixedProbe(np.eye(4)), results_per_packet=2)
    client = raw_client(stack, emulator)
    start_6d(client, separation_ms=2, points=5)
    replies = [client.read() for _ in range(4)]  # packets of 2, 2 and 1, then the event
    results = [r for r in replies if isinstance(r, ContinuousProbeResult)]
    assert [len(r.values) for r in results] == [2, 2, 1]
    assert replies[-1] == SystemStatusChange(SystemStatusChangeCode.MEASUREMENT_COUNT_REACHED)
    times = [v.time_s * 1_000_000 + v.time_us for r in results for v in r.values]
    assert np.all(np.diff(times) == 2000)
    assert not emulator.measuring


def test_the_emulator_sends_no_orientation_without_enough_leds(stack: ExitStack) -> None:
    emulator = start_emulator(stack, FixedProbe(np.eye(4), ROTATION_NOT_ENOUGH_LEDS))
    client = raw_client(stack, emulator)
    start_6d(client)
    value = client.read_results(1)[0]
    assert value.rotation_flags == ROTATION_NOT_ENOUGH_LEDS
    assert value.quaternion_wxyz == (0.0, 0.0, 0.0, 0.0)


def test_the_emulator_refuses_a_second_client_with_its_first_answer(stack: ExitStack) -> None:
    emulator = start_emulator(stack, FixedProbe(np.eye(4)))
    first = raw_client(stack, emulator)
    assert first.command(SetUnits())[0] == ResultStatus.ALL_OK
    second = raw_client(stack, emulator)
    assert second.command(SetUnits())[0] == MULTI_CONNECTIONS_NOT_ALLOWED
    assert second.sock.recv(16) == b""  # and then it is disconnected
    assert first.command(SetUnits())[0] == ResultStatus.ALL_OK


def test_the_emulator_closes_a_connection_whose_framing_is_lost(stack: ExitStack) -> None:
    emulator = start_emulator(stack, FixedProbe(np.eye(4)))
    client = raw_client(stack, emulator)
    client.sock.sendall(struct.pack("<ii", 2, 0))
    assert client.sock.recv(16) == b""
    assert emulator.stats().malformed_commands == 1
    assert raw_client(stack, emulator).command(SetUnits())[0] == ResultStatus.ALL_OK


class LookaheadProbe(TurningProbe):
    """The turning probe, able to tell records ahead (as the virtual cell's world is)."""

    def __init__(self, origin_s: float, **intervals: Sequence[Interval]) -> None:
        super().__init__(origin_s, **intervals)
        self.calls = 0

    def tracker_measurements(
        self, t_s: Sequence[float]
    ) -> list[tuple[FloatArray | None, RotationStatus]]:
        self.calls += 1
        return [self.tracker_measurement(t) for t in t_s]


def _session_packets(source: TrackerMeasurementSource, skip_at: int) -> list[Any]:
    session = TrackerSession(EmsconEmulatorConfig(results_per_packet=4), source)
    session.handle(SetMeasurementMode(MeasMode.SIX_D_CONTINUOUS_TIME), 0.0)
    session.handle(SetContinuousTimeModeParams(1), 0.0)
    session.handle(StartMeasurement(), 0.0)
    packets: list[Any] = []
    for step in range(1, 400):
        if step == skip_at:
            session.skip_next(5)
        packets += session.due(step * 0.005)
    return packets


@pytest.mark.offline
def test_records_measured_ahead_are_the_records_measured_one_by_one() -> None:
    breaks = {"beam_breaks": [(0.6, 0.7)], "hidden_leds": [(1.2, 1.3)]}
    ahead = LookaheadProbe(0.0, **breaks)
    plain = _session_packets(TurningProbe(0.0, **breaks), skip_at=100)
    packets = _session_packets(ahead, skip_at=100)
    assert packets == plain
    assert len(packets) > 400  # records, beam-state events and the skipped ones all in
    assert 0 < ahead.calls < 2000 / 16  # asked for many records at a time, not one by one


class OneAtATimeProbe(LookaheadProbe):
    """Answers only the first of the stamps asked for (as the world does while a commanded
    motion runs: its future is not decided yet)."""

    def __init__(self, origin_s: float) -> None:
        super().__init__(origin_s)
        self.stamps_asked = 0

    def tracker_measurements(
        self, t_s: Sequence[float]
    ) -> list[tuple[FloatArray | None, RotationStatus]]:
        self.calls += 1
        self.stamps_asked += len(t_s)
        return [self.tracker_measurement(t_s[0])]


@pytest.mark.offline
def test_a_source_answering_one_record_at_a_time_is_not_asked_for_many() -> None:
    one = OneAtATimeProbe(0.0)
    packets = _session_packets(one, skip_at=100)
    assert packets == _session_packets(TurningProbe(0.0), skip_at=100)
    # 32 the first time, then two at a time (not 32 each time) once it answered one
    assert one.stamps_asked == 32 + 2 * (one.calls - 1)
