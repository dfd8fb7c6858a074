"""Net F/T CAN driver against the emulator on python-can's ``virtual`` bus; the emulated box.

The other transports (socketcand, SLCAN) are in test_socketcand.py and test_slcan.py, which
reuse the helpers here. Besides conftest.py's thread and socket check, every test must
leave no python-can virtual channel open. Wall-time bounds are generous sanity checks
(this runs on a loaded 2-core machine).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from typing import Any

import can
import can.interfaces.virtual
import numpy as np
import pytest
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError, DriverOptions, Stamped
from ftbridge.drivers.netft_can import (
    CAN_ERR_BUSOFF,
    CanBusConfig,
    NetFtCanConfig,
    NetFtCanDriver,
    NetFtCanReading,
    counts_per_si_unit,
    frame_from_message,
    frame_to_message,
    reply_id_filters,
)
from ftbridge.drivers.netft_can_codec import (
    CanFrame,
    NetFtCanCodecError,
    ReplyKind,
    decode_reply,
)
from ftbridge.drivers.netft_codec import (
    FORCE_UNIT_SI,
    TORQUE_UNIT_SI,
    ForceUnit,
    RdtScaling,
    TorqueUnit,
)
from ftbridge.errors import ConfigError
from ftbridge.sim_devices.netft_can_emulator import (
    NetFtCanDevice,
    NetFtCanEmulator,
    NetFtCanEmulatorConfig,
)

FloatArray = NDArray[np.float64]
BASE = 0x100
# Long data: counts per N and per N*m as on a box with cfgcpf = cfgcpt = 1e6 in N and N-m;
# short data on a coarser scale, different for force and torque so a swap shows.
LONG_SCALE = (1_000_000.0, 2_000_000.0)
SHORT_SCALE = (100.0, 1_000.0)
SCALE = {ReplyKind.LONG: LONG_SCALE, ReplyKind.SHORT: SHORT_SCALE}
FAST = DriverOptions(silence_timeout_s=0.3, backoff_initial_s=0.02, backoff_max_s=0.2)
# A silence restart reopens the bus, and one in the middle of a reply aborts it: for replies
# slower than FAST's silence timeout, and where a loaded host's stall must not cause one.
PATIENT = DriverOptions(silence_timeout_s=2.0, backoff_initial_s=0.02, backoff_max_s=0.2)
REQUEST = {ReplyKind.LONG: b"\x01", ReplyKind.SHORT: b"\x02"}


class SineSource:
    """A deterministic wrench: each channel a sine of its own amplitude and frequency."""

    amplitude = np.array([4.0, -2.5, 3.0, 0.4, -0.3, 0.25])
    frequency_hz = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.amplitude * np.sin(2 * np.pi * self.frequency_hz * t_s + 0.3), False


class ConstantSource:
    """A constant wrench, optionally saturated."""

    def __init__(self, wrench: list[float], saturated: bool = False) -> None:
        self.wrench = np.asarray(wrench, dtype=np.float64)
        self.saturated = saturated

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.wrench, self.saturated


@contextlib.contextmanager
def virtual_channels_unchanged() -> Iterator[None]:
    """Fail if the block leaves a python-can virtual channel open (as python-can's own
    suite checks)."""
    before = set(can.interfaces.virtual.channels)
    yield
    left = set(can.interfaces.virtual.channels) - before
    assert not left, f"virtual channels left open: {left}"


@pytest.fixture(autouse=True)
def no_virtual_channel_left() -> Iterator[None]:
    with virtual_channels_unchanged():
        yield


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as resources:
        yield resources


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> str:
    """A virtual channel of this test's own."""
    return f"netft-can:{request.node.nodeid}"


def open_virtual(stack: ExitStack, channel: str) -> can.BusABC:
    return stack.enter_context(can.Bus(interface="virtual", channel=channel))


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def driver_config(bus: CanBusConfig | None, **overrides: Any) -> NetFtCanConfig:
    settings: dict[str, Any] = {
        "base_id": BASE,
        "counts_per_force": LONG_SCALE[0],
        "counts_per_torque": LONG_SCALE[1],
        "short_counts_per_force": SHORT_SCALE[0],
        "short_counts_per_torque": SHORT_SCALE[1],
        "bus": bus,
        # Long enough that a loaded host's scheduling stalls are not taken for lost replies.
        "reply_timeout_s": 0.2,
        "options": FAST,
    }
    settings.update(overrides)
    return NetFtCanConfig(**settings)


def emulator_config(**overrides: Any) -> NetFtCanEmulatorConfig:
    settings: dict[str, Any] = {
        "base_id": BASE,
        "counts_per_force": LONG_SCALE[0],
        "counts_per_torque": LONG_SCALE[1],
        "short_counts_per_force": SHORT_SCALE[0],
        "short_counts_per_torque": SHORT_SCALE[1],
    }
    settings.update(overrides)
    return NetFtCanEmulatorConfig(**settings)


def start_emulator(
    stack: ExitStack, channel: str, source: Any, **overrides: Any
) -> NetFtCanEmulator:
    bus = open_virtual(stack, channel)
    return stack.enter_context(NetFtCanEmulator(source, bus, emulator_config(**overrides)))


def collect(driver: NetFtCanDriver, duration_s: float) -> list[Stamped[NetFtCanReading]]:
    """Every sample that arrives within ``duration_s`` after the first one."""
    first = driver.recv(timeout_s=3.0)
    assert first is not None, driver.health()
    samples = [first]
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    return samples


def assert_tracks_source(
    samples: list[Stamped[NetFtCanReading]],
    emulator: NetFtCanEmulator,
    source: SineSource,
    kind: ReplyKind,
) -> None:
    """Every wrench equals the source at its sample time within half a count."""
    cpf, cpt = SCALE[kind]
    half_count = 0.5 / np.array([cpf] * 3 + [cpt] * 3)
    for sample in samples:
        assert sample.payload.sample.kind is kind
        t_s = emulator.sample_time_s(sample.sequence, kind)
        expected, _ = source.wrench_at(t_s)
        error = np.abs(sample.payload.wrench - expected)
        assert np.all(error <= half_count * (1 + 1e-9) + 1e-12), (t_s, error)


def check_readings_track_the_source(
    driver: NetFtCanDriver,
    emulator: NetFtCanEmulator,
    source: SineSource,
    kind: ReplyKind,
    rate_hz: float,
) -> float:
    """Read for ~1 s, check every wrench and the accounting; return the measured rate."""
    started = time.monotonic()
    samples = collect(driver, 1.0)
    rate = len(samples) / (time.monotonic() - started)
    health, stats = driver.health(), driver.stats()
    # A floor far below the poll rate, for a loaded host; a stall per reply (say a 40 ms
    # Nagle delay) would still fail it.
    assert rate >= 0.1 * rate_hz, (rate, health, stats)
    assert_tracks_source(samples, emulator, source, kind)
    assert all(s.payload.healthy for s in samples)
    device_ns = np.array([s.device_time_ns for s in samples])
    assert np.all(np.diff(device_ns) > 0)  # one device sample per reply, never twice
    assert (health.duplicates, health.reordered, health.resyncs, health.malformed) == (0,) * 4
    assert stats.aborted == 0  # the driver never cuts its own reply short
    # Only a reply given up on (a stall longer than the reply timeout) leaves frames that
    # arrive out of turn: at most its four.
    assert stats.out_of_order + stats.unsolicited + stats.stale <= 4 * stats.timed_out, stats
    assert stats.requests >= len(samples)
    return rate


def check_bias(driver: NetFtCanDriver, emulator: NetFtCanEmulator, wrench: FloatArray) -> None:
    """With a constant source: the reading is the source, then zero after a bias."""
    before = driver.recv(timeout_s=3.0)
    assert before is not None
    np.testing.assert_allclose(before.payload.wrench, wrench, atol=1e-6)
    driver.bias()
    assert wait_until(lambda: np.array_equal(emulator.bias_wrench, wrench))
    time.sleep(0.1)  # samples already on their way before the bias
    driver.drain()
    after = [driver.recv(timeout_s=1.0) for _ in range(5)]
    assert all(s is not None and np.all(s.payload.sample.counts == (0,) * 6) for s in after)
    assert driver.stats().bias_requests == 1


# --- configuration ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        {"base_id": 0x7FA},
        {"base_id": -1},
        {"base_id": True},
        {"counts_per_force": 0.0},
        {"counts_per_torque": float("nan")},
        {"poll_rate_hz": 0},
        {"reply_timeout_s": -1.0},
        {"reply": ReplyKind.SHORT, "short_counts_per_force": None},
        {"short_counts_per_torque": 0.0},
        {"sample_counter_rate_hz": 0},
        {"sample_counter_rate_hz": 7000.0},
        {"filter_reply_ids": 1},
        {"options": {}},
    ],
)
def test_bad_driver_config_raises_config_error(overrides: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        driver_config(CanBusConfig("virtual", "x"), **overrides)


@pytest.mark.parametrize(
    ("interface", "channel", "kwargs"),
    [
        ("no_such_interface", "x", {}),
        ("udp_multicast", "239.0.0.1", {}),
        ("virtual", "", {}),
        ("virtual", "x", {"can_filters": []}),
        ("virtual", "x", {"channel": "y"}),
    ],
)
def test_bad_bus_config_raises_config_error(
    interface: str, channel: str, kwargs: dict[str, Any]
) -> None:
    with pytest.raises(ConfigError):
        CanBusConfig(interface, channel, kwargs)


def test_bus_kwargs_are_copied_and_read_only() -> None:
    kwargs: dict[str, Any] = {"bitrate": 500_000}
    config = CanBusConfig("virtual", "x", kwargs)
    kwargs["bitrate"] = 1
    assert config.kwargs == {"bitrate": 500_000}
    with pytest.raises(TypeError):
        config.kwargs["bitrate"] = 2  # type: ignore[index]


def test_the_driver_takes_exactly_one_bus(stack: ExitStack, channel: str) -> None:
    with pytest.raises(ConfigError):
        NetFtCanDriver(driver_config(None))
    lent = open_virtual(stack, channel)
    with pytest.raises(ConfigError):
        NetFtCanDriver(driver_config(CanBusConfig("virtual", channel)), bus=lent)


def test_sample_stride_is_counter_rate_over_poll_rate() -> None:
    bus = CanBusConfig("virtual", "x")
    assert driver_config(bus, poll_rate_hz=1000.0).sample_stride() == 7
    assert driver_config(bus, poll_rate_hz=500.0).sample_stride() == 14
    assert driver_config(bus, poll_rate_hz=9000.0).sample_stride() == 1


def test_counts_per_si_unit_converts_the_ethernet_scaling() -> None:
    n_and_n_m = RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M)
    assert counts_per_si_unit(n_and_n_m) == pytest.approx((1e6, 1e6))
    cpf, cpt = counts_per_si_unit(RdtScaling(2000, 500, ForceUnit.LBF, TorqueUnit.LBF_IN))
    # 2000 counts per lbf = 2000 / 4.448... counts per N
    assert cpf == pytest.approx(2000 / FORCE_UNIT_SI[ForceUnit.LBF])
    assert cpt == pytest.approx(500 / TORQUE_UNIT_SI[TorqueUnit.LBF_IN])


# --- python-can edge -------------------------------------------------------------------


def test_frames_convert_to_and_from_python_can_messages() -> None:
    frame = CanFrame(0x101, b"\x01\x02\x03\x04\x05\x06\x07\x08")
    message = frame_to_message(frame)
    assert (message.arbitration_id, message.is_extended_id, message.dlc) == (0x101, False, 8)
    assert frame_from_message(message) == frame
    assert frame_from_message(can.Message(arbitration_id=0x101, is_extended_id=True)) is None
    remote = can.Message(arbitration_id=0x101, is_extended_id=False, is_remote_frame=True)
    assert frame_from_message(remote) is None
    error = can.Message(arbitration_id=0x40, is_extended_id=False, is_error_frame=True)
    assert frame_from_message(error) is None
    fd = can.Message(arbitration_id=0x101, is_extended_id=False, is_fd=True, data=bytes(12))
    with pytest.raises(NetFtCanCodecError):
        frame_from_message(fd)


def test_reply_filters_pass_the_base_id_and_the_six_reply_ids() -> None:
    filters = reply_id_filters(0x200)
    assert [f["can_id"] for f in filters] == list(range(0x200, 0x207))
    assert all(f["can_mask"] == 0x7FF and f.get("extended") is False for f in filters)


# --- the emulated box (no bus) ---------------------------------------------------------

W = [1.0, -2.0, 3.0, 0.1, -0.2, 0.3]


def make_device(source: Any = None, **overrides: Any) -> NetFtCanDevice:
    settings: dict[str, Any] = {"internal_rate_hz": 1000, "initial_sample_number": 5}
    config = emulator_config(**(settings | overrides))
    return NetFtCanDevice(config, source or ConstantSource(W), power_up_s=0.0)


def request(kind_code: bytes) -> CanFrame:
    return CanFrame(BASE, kind_code)


def test_device_answers_long_data_with_four_golden_frames() -> None:
    device = make_device()
    device.handle(request(b"\x01"), 0.0125)  # sample 5 + floor(12.5) = 17
    # Fx = 1e6, Tx = 2e5 | Fy = -2e6, Ty = -4e5 | Fz = 3e6, Tz = 6e5 | status 0, sample 17
    assert device.due(0.0125) == [
        CanFrame(0x101, b"\x40\x42\x0f\x00\x40\x0d\x03\x00"),
        CanFrame(0x102, b"\x80\x7b\xe1\xff\x80\xe5\xf9\xff"),
        CanFrame(0x103, b"\xc0\xc6\x2d\x00\xc0\x27\x09\x00"),
        CanFrame(0x104, b"\x00\x00\x00\x00\x11\x00\x00\x00"),
    ]
    assert device.next_due_s() is None
    assert (device.requests, device.replies_started, device.frames_sent) == (1, 1, 4)


def test_device_answers_short_data_with_two_golden_frames() -> None:
    device = make_device()
    device.handle(request(b"\x02"), 0.0125)
    # Fx = 100, Tx = 100, Fy = -200, Ty = -200 | Fz = 300, Tz = 300, status 0, sample 17
    assert device.due(1.0) == [
        CanFrame(0x105, b"\x64\x00\x64\x00\x38\xff\x38\xff"),
        CanFrame(0x106, b"\x2c\x01\x2c\x01\x00\x00\x11\x00"),
    ]


def test_device_paces_reply_frames_and_a_new_request_aborts_the_rest() -> None:
    device = make_device(reply_latency_s=0.010, frame_interval_s=0.005)
    device.handle(request(b"\x01"), 1.0)
    assert device.due(1.009) == []
    assert device.next_due_s() == pytest.approx(1.010)
    assert [f.arbitration_id for f in device.due(1.0151)] == [0x101, 0x102]
    device.handle(request(b"\x02"), 1.016)  # aborts frames 3 and 4
    assert device.replies_aborted == 1
    assert [f.arbitration_id for f in device.due(2.0)] == [0x105, 0x106]
    assert device.frames_sent == 4


def test_device_bias_is_subtracted_from_later_replies() -> None:
    device = make_device()
    device.handle(request(b"\x04"), 0.5)
    np.testing.assert_array_equal(device.bias_wrench, W)
    device.handle(request(b"\x01"), 0.6)
    sample = decode_reply(BASE, device.due(0.6))
    assert sample.counts == (0,) * 6
    assert device.requests == 2


def test_device_latches_saturation_in_both_status_words() -> None:
    source = ConstantSource(W, saturated=True)
    device = make_device(source)
    device.handle(request(b"\x01"), 0.1)
    assert decode_reply(BASE, device.due(0.1)).status == 0x8002_0000
    source.saturated = False
    device.handle(request(b"\x02"), 0.2)
    assert decode_reply(BASE, device.due(0.2)).status == 0x8002  # latched, upper 16 bits


def test_device_clips_counts_out_of_range_and_flags_saturation() -> None:
    device = make_device(ConstantSource([5000.0, 0, 0, 0, 0, -5000.0]))
    device.handle(request(b"\x01"), 0.1)
    sample = decode_reply(BASE, device.due(0.1))
    assert sample.counts == (2**31 - 1, 0, 0, 0, 0, -(2**31))
    assert sample.status == 0x8002_0000


def test_device_counts_malformed_requests_and_ignores_other_ids() -> None:
    device = make_device()
    for frame in (CanFrame(BASE, b"\x01\x00"), CanFrame(BASE, b"\x09"), CanFrame(BASE, b"")):
        device.handle(frame, 0.1)
    device.handle(CanFrame(BASE + 1, b"\x01"), 0.1)
    device.handle(CanFrame(BASE - 1, b"\x01"), 0.1)
    assert (device.malformed_requests, device.requests, device.due(1.0)) == (3, 0, [])


def test_device_sample_numbers_unwrap_to_device_times() -> None:
    device = make_device(initial_sample_number=2**32 - 3)
    assert device.sample_index(0.0101) == 2**32 + 7
    assert device.unwrap(7, ReplyKind.LONG, 0.0101) == 2**32 + 7
    assert device.unwrap(2**16 - 1, ReplyKind.SHORT, 0.0101) == 2**32 - 1
    assert device.sample_time_s(2**32 + 7) == pytest.approx(0.010)


# --- driver on a virtual bus -----------------------------------------------------------


@pytest.mark.parametrize("kind", [ReplyKind.LONG, ReplyKind.SHORT])
def test_polling_at_1000_hz_reads_the_source_within_quantisation(
    stack: ExitStack, channel: str, kind: ReplyKind
) -> None:
    source = SineSource()
    # The sample number wraps (2**32 and 2**16 alike) a third of a second in.
    emulator = start_emulator(stack, channel, source, initial_sample_number=2**32 - 2000)
    config = driver_config(
        CanBusConfig("virtual", channel), reply=kind, poll_rate_hz=1000.0, options=PATIENT
    )
    driver = stack.enter_context(NetFtCanDriver(config))
    check_readings_track_the_source(driver, emulator, source, kind, 1000.0)
    assert emulator.stats().replies_aborted == 0


def test_a_lent_bus_is_read_but_not_shut_down(stack: ExitStack, channel: str) -> None:
    source = SineSource()
    emulator = start_emulator(stack, channel, source)
    lent = open_virtual(stack, channel)
    with NetFtCanDriver(driver_config(None, poll_rate_hz=500.0), bus=lent) as driver:
        assert_tracks_source(collect(driver, 0.3), emulator, source, ReplyKind.LONG)
    lent.send(can.Message(arbitration_id=0x7FF))  # still open


def test_bias_makes_later_readings_relative(stack: ExitStack, channel: str) -> None:
    wrench = np.array([1.5, -2.0, 30.0, 0.25, -0.5, 0.125])
    emulator = start_emulator(stack, channel, ConstantSource(list(wrench)))
    config = driver_config(CanBusConfig("virtual", channel), poll_rate_hz=200.0)
    driver = stack.enter_context(NetFtCanDriver(config))
    check_bias(driver, emulator, wrench)
    assert driver.stats().aborted == 0  # the bias went out between replies
    assert emulator.stats().replies_aborted == 0


def test_a_bias_not_sent_in_time_is_withdrawn(stack: ExitStack, channel: str) -> None:
    # Each reply takes 0.5 s: a bias asked for meanwhile waits for the next slot.
    emulator = start_emulator(stack, channel, ConstantSource(W), reply_latency_s=0.5)
    config = driver_config(
        CanBusConfig("virtual", channel), poll_rate_hz=2.0, reply_timeout_s=1.0, options=PATIENT
    )
    driver = stack.enter_context(NetFtCanDriver(config))
    with pytest.raises(DriverError, match="not sent"):
        driver.bias(timeout_s=0.1)
    assert driver.recv(timeout_s=3.0) is not None
    assert driver.recv(timeout_s=3.0) is not None  # slots came and went
    assert driver.stats().bias_requests == 0
    np.testing.assert_array_equal(emulator.bias_wrench, np.zeros(6))


def test_bias_needs_a_connected_driver() -> None:
    driver = NetFtCanDriver(driver_config(CanBusConfig("virtual", "unused")))
    with pytest.raises(DriverError):
        driver.bias()


def test_start_fails_with_a_driver_error_when_the_bus_cannot_open() -> None:
    bus = CanBusConfig("slcan", "/nonexistent/tty", {"sleep_after_open": 0})
    with pytest.raises(DriverError, match="cannot open"):
        NetFtCanDriver(driver_config(bus)).start()


def first_frame(bus: can.BusABC, arbitration_id: int, data: bytes | None = None) -> can.Message:
    """The next frame with this ID (and data) seen on ``bus``."""
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        message = bus.recv(0.1)
        if (
            message is not None
            and message.arbitration_id == arbitration_id
            and (data is None or bytes(message.data) == data)
        ):
            return message
    raise AssertionError(f"no frame {arbitration_id:#x} seen")


@pytest.mark.parametrize("foreign", [ReplyKind.LONG, ReplyKind.SHORT])
def test_a_request_from_another_node_aborts_the_reply_in_progress(
    stack: ExitStack, channel: str, foreign: ReplyKind
) -> None:
    # Replies take 150 ms, so the other node's request lands in the middle of one.
    emulator = start_emulator(stack, channel, SineSource(), frame_interval_s=0.05)
    other_node = open_virtual(stack, channel)
    config = driver_config(
        CanBusConfig("virtual", channel), poll_rate_hz=5.0, reply_timeout_s=1.0, options=PATIENT
    )
    driver = stack.enter_context(NetFtCanDriver(config))
    first_frame(other_node, BASE + 1)
    other_node.send(can.Message(arbitration_id=BASE, data=REQUEST[foreign], is_extended_id=False))
    assert wait_until(lambda: driver.stats().aborted == 1)
    if foreign is ReplyKind.LONG:  # its reply is a sample like any other
        assert wait_until(lambda: driver.health().accepted >= 1)
    else:  # the other kind is someone else's: dropped
        assert wait_until(lambda: driver.stats().foreign_replies == 1)
    time.sleep(0.5)
    assert driver.stats().aborted == 1  # the driver itself never cuts a reply short
    assert emulator.stats().replies_aborted == 1
    assert driver.health().malformed == 0


def test_malformed_frames_are_counted(stack: ExitStack, channel: str) -> None:
    # The first reply frame comes 50 ms after the request: time to slip a bad one in.
    emulator = start_emulator(stack, channel, SineSource(), reply_latency_s=0.05)
    other_node = open_virtual(stack, channel)
    config = driver_config(
        CanBusConfig("virtual", channel), poll_rate_hz=5.0, reply_timeout_s=0.5, options=PATIENT
    )
    driver = stack.enter_context(NetFtCanDriver(config))
    first_frame(other_node, BASE, b"\x01")
    for message in (
        can.Message(arbitration_id=BASE + 1, data=b"\x00\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=BASE, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=BASE + 2, data=bytes(12), is_fd=True, is_extended_id=False),
    ):
        other_node.send(message)
    assert wait_until(lambda: driver.health().malformed == 3)
    # The short frame broke the pending reply: its four real frames come unsolicited.
    assert wait_until(lambda: driver.stats().unsolicited == 4)
    assert wait_until(lambda: driver.health().accepted >= 2)  # later replies are fine
    assert emulator.stats().malformed_requests == 1
    assert driver.stats().unsolicited == 4


class RefusingBus(can.interfaces.virtual.VirtualBus):
    """A virtual bus whose transmit queue is always full: a fault below the device."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("transmit queue full")


def test_frames_the_bus_refuses_are_counted(stack: ExitStack, channel: str) -> None:
    bus = stack.enter_context(RefusingBus(channel=channel))
    emulator = stack.enter_context(NetFtCanEmulator(SineSource(), bus, emulator_config()))
    requester = open_virtual(stack, channel)
    requester.send(can.Message(arbitration_id=BASE, data=b"\x01", is_extended_id=False))
    assert wait_until(lambda: emulator.stats().send_errors == 4)
    assert emulator.stats().frames_sent == 4  # produced: the box tried to send each
    assert requester.recv(timeout=0.05) is None  # none went out


def test_replies_that_come_too_late_time_out(stack: ExitStack, channel: str) -> None:
    emulator = start_emulator(stack, channel, SineSource(), reply_latency_s=1.0)
    config = driver_config(
        CanBusConfig("virtual", channel), poll_rate_hz=50.0, reply_timeout_s=0.02
    )
    driver = stack.enter_context(NetFtCanDriver(config))
    assert wait_until(lambda: driver.stats().timed_out >= 10)
    assert driver.recv(timeout_s=0.0) is None
    # Each request aborted the one before it before its reply began.
    assert emulator.stats().frames_sent == 0
    assert emulator.stats().replies_aborted >= 9


@pytest.mark.parametrize("filter_reply_ids", [True, False])
def test_error_frames_are_counted_and_bus_off_reopens_the_bus(
    stack: ExitStack, channel: str, filter_reply_ids: bool
) -> None:
    start_emulator(stack, channel, SineSource())
    other_node = open_virtual(stack, channel)
    config = driver_config(
        CanBusConfig("virtual", channel), poll_rate_hz=200.0, filter_reply_ids=filter_reply_ids
    )
    driver = stack.enter_context(NetFtCanDriver(config))
    assert driver.recv(timeout_s=3.0) is not None
    protocol_violation = 0x08  # CAN_ERR_PROT
    other_node.send(can.Message(arbitration_id=protocol_violation, is_error_frame=True))
    if not filter_reply_ids:
        assert wait_until(lambda: driver.stats().error_frames == 1)
    other_node.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True))
    if filter_reply_ids:  # python-can's software filter drops error frames on this bus
        time.sleep(0.3)
        assert (driver.stats().error_frames, driver.health().reconnects) == (0, 0)
        return
    assert wait_until(lambda: driver.health().reconnects >= 1)
    assert (driver.stats().error_frames, driver.stats().bus_off) == (2, 1)
    assert "bus off" in (driver.health().last_error or "")
    driver.drain()
    assert driver.recv(timeout_s=3.0) is not None  # polling goes on over the reopened bus
