"""Net F/T driver against the emulator over loopback, and the driver base it is built on.

Everything runs on 127.0.0.1 with OS-chosen ports; the autouse leak check in conftest.py
fails any test that leaves a thread or a socket behind. Wall-time bounds are generous
sanity checks only (this runs on a loaded 2-core machine).
"""

from __future__ import annotations

import gc
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.drivers.base import (
    Backoff,
    DriverError,
    DriverOptions,
    SampleQueue,
    SequenceTracker,
    Stamped,
)
from ftbridge.drivers.netft import (
    NetFtConfig,
    NetFtDriver,
    NetFtReading,
    fetch_calibration,
    fetch_calinfo,
    fetch_settings,
)
from ftbridge.drivers.netft_codec import (
    SEQUENCE_MODULUS,
    ForceUnit,
    RdtCommand,
    RdtRecord,
    RdtRequest,
    RdtScaling,
    RdtStatus,
    TorqueUnit,
    decode_rdt_datagram,
    encode_rdt_datagram,
    encode_rdt_request,
    si_to_counts,
)
from ftbridge.errors import ConfigError
from ftbridge.sim_devices.cell import VirtualCell
from ftbridge.sim_devices.netft_emulator import (
    NetFtEmulator,
    NetFtEmulatorConfig,
    RdtStream,
    WrenchSource,
)
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"
# Non-SI units and different counts per force and torque, so a swapped or missing
# conversion shows.
LBF_SCALING = RdtScaling(2000, 500, ForceUnit.LBF, TorqueUnit.LBF_IN)
FAST = DriverOptions(silence_timeout_s=0.2, backoff_initial_s=0.02, backoff_max_s=0.2)


class SineSource:
    """A deterministic wrench: each channel a sine of its own amplitude and frequency."""

    amplitude = np.array([40.0, -25.0, 300.0, 4.0, -6.0, 2.5])
    frequency_hz = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.amplitude * np.sin(2 * np.pi * self.frequency_hz * t_s + 0.3), False


class SwitchableSource:
    """A constant wrench with a saturation flag the test switches."""

    def __init__(self, wrench: list[float]) -> None:
        self.wrench = np.asarray(wrench, dtype=np.float64)
        self.saturated = threading.Event()

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.wrench, self.saturated.is_set()


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def collect(driver: NetFtDriver, duration_s: float) -> list[Stamped[NetFtReading]]:
    samples = []
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    return samples


def settle(driver: NetFtDriver, timeout_s: float = 3.0) -> list[Stamped[NetFtReading]]:
    """Drain until nothing new has arrived for 0.1 s (the stream must have been stopped)."""
    samples: list[Stamped[NetFtReading]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.1)
        more = driver.drain()
        if not more:
            return samples
        samples += more
    raise AssertionError(f"samples still arriving after {timeout_s} s")


def stop_and_collect_the_rest(
    driver: NetFtDriver, emulator: NetFtEmulator
) -> list[Stamped[NetFtReading]]:
    driver.stop_streaming()
    assert wait_until(lambda: emulator.client is None)
    return settle(driver)


def assert_every_loss_is_counted(
    samples: list[Stamped[NetFtReading]], driver: NetFtDriver, stride: int
) -> NDArray[np.int64]:
    """Every record the driver accepted is in ``samples``; the records missing between them
    (a loaded machine may lose some) are exactly the gaps the driver counted, and
    ``rdt_sequence`` agrees with ``ft_sequence`` about them. Returns the step, in records,
    between consecutive samples (1 where none is missing).

    A starved test process may leave the stream silent for the driver's silence timeout; the
    driver then asks the box to start again, which restarts ``rdt_sequence`` at 1 while
    ``ft_sequence`` runs on. Such a restart (``rdt_sequence`` going down) must be one the
    driver counted in ``reconnects``; between restarts the two counters agree."""
    ft = np.array([s.sequence for s in samples], dtype=np.int64)
    rdt = np.array([s.payload.record.rdt_sequence for s in samples], dtype=np.int64)
    ft_steps = np.diff(ft) % SEQUENCE_MODULUS
    assert np.all(ft_steps % stride == 0)
    steps: NDArray[np.int64] = ft_steps // stride
    assert np.all(steps >= 1)
    rdt_steps = np.diff(rdt)
    restarted = rdt_steps < 1
    health = driver.health()
    assert int(np.sum(restarted)) <= health.reconnects
    assert np.array_equal(rdt_steps[~restarted], steps[~restarted])
    assert health.dropped == 0
    assert health.accepted == len(samples)
    assert health.gaps == int(np.sum(steps - 1))
    return steps


def driver_config(emulator: NetFtEmulator, **overrides: Any) -> NetFtConfig:
    config = NetFtConfig(
        host=LOOPBACK,
        rdt_port=emulator.rdt_address[1],
        http_port=emulator.http_address[1],
        tcp_port=emulator.tcp_address[1],
        options=FAST,
    )
    return replace(config, **overrides)


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as resources:
        yield resources


def start_emulator(stack: ExitStack, source: WrenchSource, **config: Any) -> NetFtEmulator:
    return stack.enter_context(NetFtEmulator(source, NetFtEmulatorConfig(host=LOOPBACK, **config)))


def start_driver(stack: ExitStack, emulator: NetFtEmulator, **overrides: Any) -> NetFtDriver:
    return stack.enter_context(NetFtDriver(driver_config(emulator, **overrides)))


def assert_matches_source(
    samples: list[Stamped[NetFtReading]],
    emulator: NetFtEmulator,
    source: SineSource,
    scaling: RdtScaling,
) -> None:
    """Every wrench equals the source at its sample time within half a count."""
    for sample in samples:
        t_s = emulator.sample_time_s(sample.sequence)
        expected, _ = source.wrench_at(t_s)
        error = np.abs(sample.payload.wrench - expected)
        assert np.all(error <= 0.5 * scaling.si_per_count * (1 + 1e-9) + 1e-12), (t_s, error)


# --- decoding ----------------------------------------------------------------------------


_INT32 = st.integers(-(2**31), 2**31 - 1)
_UINT32 = st.integers(0, 2**32 - 1)


@settings(max_examples=200, deadline=None)
@given(
    records=st.lists(
        st.tuples(_UINT32, _UINT32, _UINT32, st.tuples(*[_INT32] * 6)), min_size=1, max_size=3
    ),
    cpf=st.integers(1, 10**7),
    cpt=st.integers(1, 10**7),
)
def test_a_datagram_decodes_to_its_records_and_their_scaled_counts(
    records: list[tuple[int, int, int, tuple[int, ...]]], cpf: int, cpt: int
) -> None:
    """The one-record path of real-time mode and the general one both give each record and
    counts * si_per_count, bit for bit (replays stay byte-identical)."""
    driver = NetFtDriver(NetFtConfig("127.0.0.1", ft_sequence_stride=1, calibration_source="tcp"))
    scaling = RdtScaling(cpf, cpt, ForceUnit.N, TorqueUnit.N_M)
    driver._scaling = scaling
    expected = [RdtRecord(a, b, c, d) for a, b, c, d in records]  # type: ignore[arg-type]
    decoded = driver._decode(encode_rdt_datagram(expected))
    assert [d.sequence for d in decoded] == [r.ft_sequence for r in expected]
    assert [d.payload.record for d in decoded] == expected
    for d, record in zip(decoded, expected, strict=True):
        want = np.array(record.counts, dtype=np.float64) * scaling.si_per_count
        assert d.payload.wrench.tobytes() == want.tobytes()


# --- SequenceTracker, SampleQueue, Backoff ---------------------------------------------------


def test_tracker_counts_gaps_and_drops_duplicates_and_late_samples() -> None:
    tracker = SequenceTracker(2**32)
    verdicts = [tracker.accept(s) for s in (10, 11, 11, 14, 12, 15, 3)]
    assert verdicts == [10, 11, None, 14, None, 15, None]
    assert (tracker.gaps, tracker.duplicates, tracker.reordered) == (2, 1, 2)


def test_tracker_tells_a_repeat_of_an_older_sample_from_a_late_one() -> None:
    tracker = SequenceTracker(2**32)
    for s in (1, 2, 3, 5):
        tracker.accept(s)
    assert tracker.accept(2) is None  # seen before: a duplicate
    assert tracker.accept(4) is None  # never seen: late
    assert tracker.accept(4) is None  # and now seen: a duplicate
    assert (tracker.gaps, tracker.duplicates, tracker.reordered) == (1, 2, 1)


def test_tracker_wraps_around_the_modulus() -> None:
    tracker = SequenceTracker(2**32, stride=7)
    first = 2**32 - 14
    assert tracker.accept(first) == first
    assert tracker.accept(2**32 - 7) == first + 7
    assert tracker.accept(0) == first + 14
    assert tracker.accept(14) == first + 28  # one sample (7) missing
    assert tracker.gaps == 1
    assert tracker.accept(2**32 - 7) is None  # from before the wrap: a duplicate
    assert tracker.duplicates == 1


def test_tracker_resyncs_on_a_counter_restart_and_on_a_huge_jump() -> None:
    tracker = SequenceTracker(2**16, resync_after=3)
    for s in range(1000, 1010):
        tracker.accept(s)
    restarted = [tracker.accept(s) for s in range(6)]
    assert restarted[:3] == [None, None, None]
    assert restarted[3] == 1010  # the unwrapped counter moves on by one stride
    assert restarted[4:] == [1011, 1012]
    assert (tracker.reordered, tracker.resyncs, tracker.gaps) == (3, 1, 0)
    assert tracker.accept(5 + 2**14 + 1) == 1013  # beyond max_jump (modulus / 4)
    assert (tracker.resyncs, tracker.gaps) == (2, 0)


@settings(derandomize=True, deadline=None, max_examples=100)
@given(
    start=st.integers(0, 2**32 - 1),
    stride=st.sampled_from([1, 7]),
    kept=st.lists(st.booleans(), min_size=2, max_size=300),
)
def test_tracker_gaps_equal_the_samples_lost_between_received_ones(
    start: int, stride: int, kept: list[bool]
) -> None:
    tracker = SequenceTracker(2**32, stride=stride)
    received = [i for i, keep in enumerate(kept) if keep]
    for i in received:
        assert tracker.accept((start + i * stride) % 2**32) is not None
    lost_between = received[-1] - received[0] + 1 - len(received) if received else 0
    assert tracker.gaps == lost_between
    assert tracker.duplicates == tracker.reordered == 0


def test_queue_drops_the_oldest_and_counts() -> None:
    queue: SampleQueue[int] = SampleQueue(3)
    assert queue.put_many([1, 2]) == 0
    assert queue.put_many([3, 4, 5]) == 2
    assert queue.drain() == [3, 4, 5]
    assert queue.dropped == 2
    assert queue.get(timeout_s=0.01) is None


def test_backoff_doubles_up_to_its_cap_and_resets() -> None:
    backoff = Backoff(0.1, 0.5)
    assert [backoff.next_delay_s() for _ in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    backoff.reset()
    assert backoff.next_delay_s() == 0.1


# --- the emulator's state machine, on a hand-driven clock ------------------------------------


def test_a_finite_buffered_request_ends_with_a_short_datagram() -> None:
    config = NetFtEmulatorConfig(rdt_rate_hz=1000, rdt_buffer_size=10)
    stream = RdtStream(config, SineSource(), power_up_s=100.0)
    client = (LOOPBACK, 5000)
    stream.handle(RdtRequest(RdtCommand.START_BUFFERED, 25), client, now_s=100.0)
    first_due = stream.next_due_s()
    assert first_due is not None
    assert first_due == pytest.approx(100.0 + (1 + 9 * 7) / 7000)  # the 10th record's sample
    assert stream.due(first_due - 1e-4) == (client, [])  # nine records wait in the buffer
    datagrams = []
    for step in range(100):  # the server loop wakes about every millisecond
        datagrams += stream.due(first_due + step * 1e-3)[1]
    batches = [decode_rdt_datagram(d) for d in datagrams]
    assert [len(b) for b in batches] == [10, 10, 5]
    records = [r for b in batches for r in b]
    assert [r.rdt_sequence for r in records] == list(range(1, 26))
    assert np.all(np.diff([r.ft_sequence for r in records]) == 7)
    assert stream.client is None  # sample_count reached: the stream stopped
    assert stream.next_due_s() is None
    assert stream.late_records == 0


def test_a_late_sender_skips_records_instead_of_bursting() -> None:
    config = NetFtEmulatorConfig(rdt_rate_hz=1000, max_burst_s=0.01)
    stream = RdtStream(config, SineSource(), power_up_s=0.0)
    stream.handle(RdtRequest(RdtCommand.START_REALTIME, 500), (LOOPBACK, 5000), now_s=0.0)
    _, datagrams = stream.due(0.2)  # 200 records due at once
    records = [decode_rdt_datagram(d)[0] for d in datagrams]
    assert len(records) == 10
    assert records[0].rdt_sequence == 191  # the oldest 190 are lost, not sent late
    assert stream.late_records == 190
    _, rest = stream.due(10.0)
    assert stream.late_records == 190 + 290
    assert len(rest) == 10  # 500 records in all, then the stream stops
    assert stream.client is None


@pytest.mark.parametrize(("command", "first_records"), [
    (RdtCommand.START_REALTIME, 100),
    (RdtCommand.START_BUFFERED, 100),  # three to a datagram: one record left in the buffer
    (RdtCommand.START_BUFFERED, 101),  # two left
])  # fmt: skip
@pytest.mark.parametrize("late_samples", [0, 1, 2, 3, 4, 5, 6, 7, 10, 2100])
def test_a_restart_counts_what_the_clients_sequence_check_counts(
    command: RdtCommand, first_records: int, late_samples: int
) -> None:
    # A sender starved when the client's start request came again (its silence timeout)
    # restarts the stream without the records it owed, and the new stream starts off the old
    # one's grid: the client sees an ft_sequence step, rounded to records, and the box must
    # count exactly the records that step skips -- on either side of the rounding (a restart
    # 0 to 10 internal samples after the last record fell due) and after a long stall.
    config = NetFtEmulatorConfig(rdt_rate_hz=1000, rdt_buffer_size=3)
    stream = RdtStream(config, SineSource(), power_up_s=0.0)
    client = (LOOPBACK, 5000)
    stream.handle(RdtRequest(command), client, now_s=1.0)
    records = []
    for k in range(1, first_records):  # the server loop wakes every millisecond
        records += [r for d in stream.due(1.0 + k * 1e-3)[1] for r in decode_rdt_datagram(d)]
    # the last wake-up just as the last record falls due (ft_sequence 7001 + 7 k): a restart
    # up to six internal samples later starts the new stream before the next one was due
    last_due_s = (7001 + 7 * (first_records - 1) + 0.5) / 7000
    records += [r for d in stream.due(last_due_s)[1] for r in decode_rdt_datagram(d)]
    restart_s = last_due_s + late_samples / 7000
    stream.handle(RdtRequest(command), client, now_s=restart_s)
    for k in range(1, 101):
        records += [r for d in stream.due(restart_s + k * 1e-3)[1] for r in decode_rdt_datagram(d)]
    tracker = SequenceTracker(SEQUENCE_MODULUS, stride=7)
    for record in records:
        assert tracker.accept(record.ft_sequence) is not None
    assert stream.restart_lost_records == tracker.gaps
    assert stream.late_records == 0  # a restart's loss is not a late sender's


def test_a_start_from_another_client_charges_it_nothing() -> None:
    stream = RdtStream(NetFtEmulatorConfig(rdt_rate_hz=1000), SineSource(), power_up_s=0.0)
    stream.handle(RdtRequest(RdtCommand.START_REALTIME), (LOOPBACK, 5000), now_s=1.0)
    stream.due(1.05)
    stream.handle(RdtRequest(RdtCommand.START_REALTIME), (LOOPBACK, 5001), now_s=1.2)
    assert stream.client == (LOOPBACK, 5001)
    assert stream.restart_lost_records == 0  # the first client's stream ended; none was owed


def test_multi_unit_requests_are_ignored_and_counted() -> None:
    stream = RdtStream(NetFtEmulatorConfig(), SineSource(), power_up_s=0.0)
    stream.handle(RdtRequest(RdtCommand.START_MULTI_UNIT), (LOOPBACK, 5000), now_s=1.0)
    assert stream.client is None
    assert stream.ignored_requests == 1


# --- configuration is validated before any I/O ----------------------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        {"host": ""},
        {"rdt_port": 0},
        {"http_port": 70000},
        {"calibration_source": "ftp"},
        {"mode": "burst"},
        {"ft_sequence_stride": 0},
        {"calibration_source": "tcp"},  # READCALINFO has no rates: the stride is required
        {"io_timeout_s": 0.0},
    ],
)
def test_bad_driver_config_raises_config_error(overrides: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        NetFtConfig(**{"host": LOOPBACK, **overrides})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "overrides",
    [{"queue_size": 0}, {"poll_interval_s": -1.0}, {"backoff_max_s": 0.01}, {"drain_batch": 1.5}],
)
def test_bad_driver_options_raise_config_error(overrides: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        DriverOptions(**overrides)  # type: ignore[arg-type]


def test_emulator_rejects_a_rate_that_does_not_divide_the_internal_rate() -> None:
    with pytest.raises(ValueError, match="divide"):
        NetFtEmulatorConfig(rdt_rate_hz=3000)


# --- calibration is read from the device -----------------------------------------------------


def test_calibration_is_read_over_http(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource(), scaling=LBF_SCALING, rdt_buffer_size=4)
    host, port = emulator.http_address
    settings_ = fetch_settings(host, port)
    calibration = fetch_calibration(host, port)
    assert settings_ == emulator.config.settings()
    assert settings_.scaling == LBF_SCALING
    assert settings_.rdt_buffer_size == 4
    assert calibration == emulator.config.calibration()


def test_calibration_is_read_over_tcp(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource(), scaling=LBF_SCALING)
    host, port = emulator.tcp_address
    assert fetch_calinfo(host, port).scaling == LBF_SCALING
    assert fetch_calinfo(host, port).scaling == LBF_SCALING
    assert emulator.stats().calinfo_requests == 2


def test_calibration_reads_fail_with_driver_errors(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    host, http_port = emulator.http_address
    _, tcp_port = emulator.tcp_address
    with pytest.raises(DriverError, match="READCALINFO"):
        fetch_calinfo(host, http_port, timeout_s=0.3)  # an HTTP server never answers it
    with pytest.raises(DriverError, match="failed"):
        fetch_settings(host, tcp_port, timeout_s=0.3)  # the command port never answers GET
    closed = socket.socket()
    closed.bind((LOOPBACK, 0))
    port = closed.getsockname()[1]
    closed.close()
    with pytest.raises(DriverError, match="READCALINFO"):
        fetch_calinfo(LOOPBACK, port, timeout_s=1.0)
    with pytest.raises(DriverError, match="failed"):
        fetch_settings(LOOPBACK, port, timeout_s=1.0)


def test_driver_refuses_to_start_without_a_device(stack: ExitStack) -> None:
    closed = socket.socket()
    closed.bind((LOOPBACK, 0))
    port = closed.getsockname()[1]
    closed.close()
    driver = NetFtDriver(NetFtConfig(host=LOOPBACK, http_port=port, io_timeout_s=1.0))
    with pytest.raises(DriverError):
        driver.start()
    with pytest.raises(DriverError, match="start"):
        _ = driver.scaling
    driver.close()


# --- streaming -------------------------------------------------------------------------------


def test_realtime_streaming_at_1000_hz_matches_the_source(stack: ExitStack) -> None:
    source = SineSource()
    emulator = start_emulator(stack, source, scaling=LBF_SCALING, rdt_rate_hz=1000)
    driver = start_driver(stack, emulator)
    samples = collect(driver, 1.0)
    health = driver.health()
    assert health.state == "streaming"
    assert 500 <= health.rate_hz <= 1500
    samples += stop_and_collect_the_rest(driver, emulator)
    assert driver.scaling == LBF_SCALING  # read from the device, not assumed
    assert 500 <= len(samples) <= 1500
    steps = assert_every_loss_is_counted(samples, driver, stride=7)  # 7000 Hz box, 1000 Hz
    assert samples[0].payload.record.rdt_sequence >= 1
    assert all(s.payload.healthy for s in samples)
    device_ns = np.array([s.device_time_ns for s in samples])
    np.testing.assert_allclose(np.diff(device_ns), 1e6 * steps, atol=1)  # 7 / 7000 Hz = 1 ms
    assert np.all(np.diff([s.host_ns for s in samples]) >= 0)
    assert_matches_source(samples, emulator, source, LBF_SCALING)
    health = driver.health()
    assert (health.duplicates, health.reordered, health.malformed, health.dropped) == (0,) * 4


def test_streaming_with_the_calibration_read_over_tcp(stack: ExitStack) -> None:
    source = SineSource()
    emulator = start_emulator(stack, source, scaling=LBF_SCALING, rdt_rate_hz=500)
    driver = start_driver(stack, emulator, calibration_source="tcp", ft_sequence_stride=14)
    samples = collect(driver, 0.4) + stop_and_collect_the_rest(driver, emulator)
    assert driver.calinfo is not None
    assert driver.scaling == LBF_SCALING
    assert driver.settings is None
    assert len(samples) >= 50
    assert all(s.device_time_ns is None for s in samples)  # no rate from READCALINFO
    assert_matches_source(samples, emulator, source, LBF_SCALING)
    assert_every_loss_is_counted(samples, driver, stride=14)


def test_buffered_streaming_delivers_every_record_of_each_datagram(stack: ExitStack) -> None:
    source = SineSource()
    emulator = start_emulator(stack, source, rdt_rate_hz=1000, rdt_buffer_size=10)
    driver = start_driver(stack, emulator, mode="buffered")
    samples = collect(driver, 0.6) + stop_and_collect_the_rest(driver, emulator)
    assert len(samples) >= 200
    assert_every_loss_is_counted(samples, driver, stride=7)
    # Records that came in one datagram carry one host stamp: one distinct stamp per 10.
    assert len({s.host_ns for s in samples}) == len(samples) // 10
    stats = emulator.stats()
    assert stats.records_sent == 10 * stats.datagrams_sent
    assert_matches_source(samples, emulator, source, emulator.config.scaling)


def test_ft_sequence_wraps_without_gaps(stack: ExitStack) -> None:
    # The box's counter wraps 0.3 s after it starts.
    emulator = start_emulator(stack, SineSource(), initial_ft_sequence=2**32 - 2100)
    driver = start_driver(stack, emulator)
    samples = collect(driver, 0.6) + stop_and_collect_the_rest(driver, emulator)
    sequences = [s.sequence for s in samples]
    assert min(sequences) < 1000 < 2**32 - 1000 < max(sequences)  # the wrap was crossed
    assert np.all(np.diff([s.device_time_ns for s in samples]) > 0)  # unwrapped clock
    assert_every_loss_is_counted(samples, driver, stride=7)  # no phantom gap at the wrap
    health = driver.health()
    assert (health.reordered, health.resyncs) == (0, 0)


def test_streaming_at_7000_hz_accounts_for_every_record(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource(), rdt_rate_hz=7000)
    driver = start_driver(stack, emulator)
    samples = collect(driver, 1.0) + stop_and_collect_the_rest(driver, emulator)
    assert len(samples) >= 1000  # sanity only: a loaded machine may be slow
    assert_every_loss_is_counted(samples, driver, stride=1)
    # Every record produced between the first and the last one received was delivered or
    # is counted as a gap (losses before the first or after the last cannot be seen).
    health = driver.health()
    first, last = samples[0].payload.record, samples[-1].payload.record
    assert last.rdt_sequence - first.rdt_sequence + 1 == health.accepted + health.gaps
    stats = emulator.stats()
    produced = stats.records_sent + stats.late_records
    assert last.rdt_sequence <= produced <= last.rdt_sequence + 1000


# --- commands --------------------------------------------------------------------------------


def test_bias_only_on_request_then_readings_are_relative(stack: ExitStack) -> None:
    source = SwitchableSource([12.0, -3.0, 50.0, 1.5, -0.5, 0.25])
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    before = collect(driver, 0.2)
    assert before
    for sample in before:  # no bias at start
        np.testing.assert_allclose(sample.payload.wrench, source.wrench, atol=1e-6)
    assert emulator.bias_counts == (0, 0, 0, 0, 0, 0)
    driver.bias()
    zero = (0, 0, 0, 0, 0, 0)
    assert wait_until(lambda: any(s.payload.record.counts == zero for s in driver.drain()))
    assert emulator.bias_counts == si_to_counts(source.wrench, emulator.config.scaling)
    after = collect(driver, 0.2)
    assert after
    assert all(s.payload.record.counts == zero for s in after)
    assert all(np.all(s.payload.wrench == 0.0) for s in after)


def test_a_cell_started_late_in_its_world_has_its_readings_ready(stack: ExitStack) -> None:
    # The world's reading table is built in time order from t = 0; a cell started 96 s
    # into its world must have built it before it serves, or the first start request
    # waits for it (0.2 s at t = 96, past a client's silence timeout on a loaded machine).
    world = World(load_scenario("paper"), seed=7, start_s=time.monotonic() - 96.0)
    assert world.readings_ready_s < 1.0
    started_s = world.now()
    stack.enter_context(VirtualCell(world))
    assert world.readings_ready_s >= started_s


def test_datagrams_the_kernel_refuses_are_counted(stack: ExitStack) -> None:
    # An extended start request naming port 0: every send fails (EINVAL), none silently.
    emulator = start_emulator(stack, SineSource())
    client = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
    client.connect(emulator.rdt_address)
    client.send(encode_rdt_request(RdtRequest(RdtCommand.START_REALTIME, 20, (LOOPBACK, 0))))
    assert wait_until(lambda: emulator.stats().refused_records == 20)
    assert emulator.stats().records_sent == 20


def test_stop_then_start_streaming(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = start_driver(stack, emulator)
    assert collect(driver, 0.1)
    driver.stop_streaming()
    assert wait_until(lambda: emulator.client is None)
    time.sleep(0.02)
    driver.drain()
    assert collect(driver, 0.4) == []  # silence, and no restart: it was asked for
    assert driver.health().state == "paused"
    assert driver.health().reconnects == 0
    driver.start_streaming()
    assert collect(driver, 0.2)
    assert driver.health().state == "streaming"


def test_saturation_is_latched_until_the_latch_is_reset(stack: ExitStack) -> None:
    source = SwitchableSource([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    emulator = start_emulator(stack, source)
    driver = start_driver(stack, emulator)
    assert all(s.payload.healthy for s in collect(driver, 0.1))
    source.saturated.set()
    assert wait_until(lambda: any(not s.payload.healthy for s in driver.drain()))
    source.saturated.clear()
    time.sleep(0.05)
    driver.drain()
    latched = collect(driver, 0.1)
    assert latched
    assert all(s.payload.record.status & RdtStatus.SATURATION for s in latched)
    assert all(s.payload.record.status & RdtStatus.ERROR for s in latched)
    driver.reset_threshold_latch()
    assert wait_until(lambda: any(s.payload.healthy for s in driver.drain()))


# --- accounting of faults --------------------------------------------------------------------


def test_skipped_records_are_counted_as_gaps(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = start_driver(stack, emulator)
    samples = collect(driver, 0.1)
    emulator.skip_next(5)
    assert wait_until(lambda: emulator.stats().records_skipped == 5)
    samples += collect(driver, 0.1)
    assert driver.health().state == "streaming"
    samples += stop_and_collect_the_rest(driver, emulator)
    steps = assert_every_loss_is_counted(samples, driver, stride=7)
    assert np.any(steps >= 6)  # the five skipped records, all at once
    assert driver.health().gaps >= 5


def test_duplicated_and_late_records_are_counted_and_dropped(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = start_driver(stack, emulator)
    samples = collect(driver, 0.1)
    emulator.duplicate_next(3)
    assert wait_until(lambda: driver.health().duplicates == 3)
    samples += collect(driver, 0.1)
    newest = samples[-1].payload.record
    late = replace(newest, ft_sequence=(newest.ft_sequence - 7 * 500) % SEQUENCE_MODULUS)
    emulator.inject_datagram(encode_rdt_datagram([late]))
    assert wait_until(lambda: driver.health().reordered == 1)
    samples += collect(driver, 0.1) + stop_and_collect_the_rest(driver, emulator)
    assert_every_loss_is_counted(samples, driver, stride=7)  # neither copy nor the late one
    health = driver.health()
    assert health.received == health.accepted + health.duplicates + health.reordered
    assert health.accepted == len(samples)


def test_malformed_datagrams_are_counted_and_skipped(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = start_driver(stack, emulator)
    assert collect(driver, 0.1)
    record = RdtRecord(1, 1, 0, (0, 0, 0, 0, 0, 0))
    for garbage in (b"garbage", encode_rdt_datagram([record])[:-1], b"\x00" * 37, b""):
        emulator.inject_datagram(garbage)
    assert wait_until(lambda: driver.health().malformed == 4)
    assert collect(driver, 0.1)
    assert driver.health().state == "streaming"


def test_a_slow_consumer_loses_the_oldest_samples_not_the_newest(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource(), rdt_rate_hz=1000)
    driver = start_driver(stack, emulator, options=replace(FAST, queue_size=50))
    time.sleep(0.5)  # the consumer does not read
    backlog = driver.drain()
    health = driver.health()
    assert len(backlog) == 50
    assert health.dropped >= 250
    assert health.accepted == health.dropped + len(backlog)
    # What is left is the newest 50 ms, not half a second of lag.
    newest_age_s = (time.monotonic_ns() - backlog[-1].host_ns) / 1e9
    assert newest_age_s < 0.1
    assert (backlog[-1].host_ns - backlog[0].host_ns) / 1e9 < 0.1


# --- reconnect -------------------------------------------------------------------------------


def test_silence_makes_the_driver_send_the_start_command_again(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = start_driver(stack, emulator)
    assert collect(driver, 0.1)
    # Someone else stops the box (as a power cycle forgets its client).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.sendto(encode_rdt_request(RdtRequest(RdtCommand.STOP)), emulator.rdt_address)
    assert wait_until(lambda: driver.health().reconnects >= 1, timeout_s=2.0)
    driver.drain()
    assert collect(driver, 0.2)
    assert driver.health().state == "streaming"
    assert emulator.stats().requests >= 3  # start, the other's stop, start again


def test_driver_reconnects_after_the_device_restarts(stack: ExitStack) -> None:
    source = SineSource()
    first = NetFtEmulator(source, NetFtEmulatorConfig(host=LOOPBACK))
    first.start()
    addresses = first.rdt_address, first.http_address, first.tcp_address
    driver = start_driver(stack, first)
    try:
        assert collect(driver, 0.1)
    finally:
        first.close()
    assert wait_until(lambda: driver.health().state == "reconnecting", timeout_s=2.0)
    assert driver.health().last_error is not None
    rdt, http, tcp = (port for _, port in addresses)
    restarted = start_emulator(
        stack, source, rdt_port=rdt, http_port=http, tcp_port=tcp, initial_ft_sequence=10**6
    )
    assert wait_until(lambda: restarted.client is not None, timeout_s=3.0)
    driver.drain()
    samples = collect(driver, 0.2)
    assert samples
    assert driver.health().reconnects >= 1
    assert_matches_source(samples, restarted, source, restarted.config.scaling)


def test_close_is_prompt_while_reconnecting(stack: ExitStack) -> None:
    emulator = NetFtEmulator(SineSource(), NetFtEmulatorConfig(host=LOOPBACK))
    emulator.start()
    options = replace(FAST, backoff_initial_s=5.0, backoff_max_s=5.0)
    driver = NetFtDriver(driver_config(emulator, options=options))
    driver.start()
    emulator.close()
    assert wait_until(lambda: driver.health().state == "reconnecting", timeout_s=2.0)
    began = time.monotonic()
    driver.close()
    assert time.monotonic() - began < 1.0


# --- lifecycle -------------------------------------------------------------------------------


def test_close_is_idempotent_and_final(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = NetFtDriver(driver_config(emulator))
    with driver:
        assert collect(driver, 0.05)
        assert wait_until(lambda: emulator.client is not None)
    assert driver.health().state == "closed"
    driver.close()
    with pytest.raises(DriverError, match="closed"):
        driver.start()
    with pytest.raises(DriverError, match="not connected"):
        driver.bias()
    assert wait_until(lambda: emulator.client is None)  # close sent the stop command


def test_recv_returns_none_at_once_on_a_closed_empty_driver(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = NetFtDriver(driver_config(emulator))
    driver.start()
    driver.close()
    driver.drain()
    began = time.monotonic()
    assert driver.recv(timeout_s=None) is None
    assert time.monotonic() - began < 0.5


def release_and_wait_for_finaliser(holder: list[NetFtDriver]) -> bool:
    """Drop the only reference to a started driver; True once its finaliser has run.

    The finaliser runs in whichever thread drops the last reference; the receive thread
    ends only after it (the warning's ``source`` may keep the object itself alive).
    """
    (receiver,) = [t for t in threading.enumerate() if t.name.endswith("-rx")]
    holder.clear()

    def finalised() -> bool:
        gc.collect()
        return not receiver.is_alive()

    return wait_until(finalised, timeout_s=2.0)


def test_an_unclosed_driver_warns_when_collected(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    holder = [NetFtDriver(driver_config(emulator))]
    holder[0].start()
    with pytest.warns(ResourceWarning, match="never closed"):
        finalised = release_and_wait_for_finaliser(holder)
    assert finalised
    assert wait_until(lambda: emulator.client is None)  # the finaliser closed it


def test_without_a_receive_thread_the_consumer_reads_every_record(stack: ExitStack) -> None:
    emulator = start_emulator(stack, SineSource())
    driver = NetFtDriver(driver_config(emulator)).start(receive_thread=False)
    stack.callback(driver.close)
    receive_thread = f"{driver.health().name}-rx"
    assert all(t.name != receive_thread for t in threading.enumerate())
    samples = [s for s in (driver.recv(timeout_s=0.05) for _ in range(300)) if s is not None]
    samples += driver.drain()
    assert len(samples) > 250  # read in this thread, as the daemon's pipeline does
    samples += stop_and_collect_the_rest(driver, emulator)
    assert_every_loss_is_counted(samples, driver, stride=7)


def test_a_pull_mode_drain_of_more_than_the_queue_holds_drops_and_counts_the_oldest(
    stack: ExitStack,
) -> None:
    """A drain hands the samples it reads straight to its caller (no queue between them),
    but a step that brings more than ``queue_size`` still keeps only the newest and counts
    the others as dropped, as the queue always did."""
    emulator = start_emulator(stack, SineSource())
    options = replace(FAST, queue_size=4, drain_batch=64)
    driver = NetFtDriver(driver_config(emulator, options=options)).start(receive_thread=False)
    stack.callback(driver.close)
    samples: list[Stamped[NetFtReading]] = []
    deadline = time.monotonic() + 10.0
    while driver.health().dropped == 0 and time.monotonic() < deadline:
        time.sleep(0.05)  # a backlog of datagrams for the next drain to read at once
        batch = driver.drain()
        assert len(batch) <= options.queue_size
        samples += batch
    health = driver.health()
    assert health.dropped > 0
    assert health.queued == 0
    assert health.accepted == len(samples) + health.dropped
    sequences = [s.sequence for s in samples]
    assert sequences == sorted(sequences)  # oldest first, the newest kept
