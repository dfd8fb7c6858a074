"""CANopen F/T profile: the shipped EDS, the PDO codec (golden frames, properties) and the
RemoteNode driver against the LocalNode emulator over python-can virtual buses."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import can
import canopen
import numpy as np
import pytest
from can.interfaces import virtual
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError, DriverOptions, Stamped
from ftbridge.drivers.canopen_ft import (
    CALIBRATION_INDEX,
    CONTROL_1_SUB,
    CONTROL_INDEX,
    COUNTS_PER_FORCE_SUB,
    READING_KEYS,
    SAMPLE_COUNTER_KEY,
    STATUS_KEY,
    TPDO_LAYOUT,
    CanOpenFtCodecError,
    CanOpenFtConfig,
    CanOpenFtDriver,
    CanOpenFtReading,
    CanOpenSdoAbortError,
    FtSample,
    FtStatus,
    PdoField,
    PdoFrameLayout,
    SampleAssembler,
    SampleLayout,
    layout_from_pdo_maps,
    load_object_dictionary,
    od_variable,
    tpdo_cob_id,
)
from ftbridge.drivers.netft_codec import (
    FORCE_UNIT_SI,
    TORQUE_UNIT_SI,
    ForceUnit,
    RdtScaling,
    TorqueUnit,
)
from ftbridge.errors import ConfigError
from ftbridge.sim_devices.canopen_ft_emulator import CanOpenFtEmulator, CanOpenFtEmulatorConfig

FloatArray = NDArray[np.float64]
NODE = 5
#: SYNC period of the codec tests and the set window the driver derives from it.
PERIOD_S = 0.002
WINDOW_S = 0.75 * PERIOD_S
deterministic = settings(derandomize=True, deadline=None, max_examples=150)
INT32 = struct.Struct("<l")
UINT32 = struct.Struct("<L")

# --- the shipped EDS -----------------------------------------------------------------------


@pytest.mark.offline
def test_shipped_eds_holds_the_profile_objects() -> None:
    od = load_object_dictionary(NODE)
    for key in READING_KEYS:
        reading = od_variable(od, *key)
        assert (reading.data_type, reading.access_type) == (
            canopen.objectdictionary.INTEGER32,
            "ro",
        )
        assert reading.pdo_mappable
    for key in (STATUS_KEY, SAMPLE_COUNTER_KEY):
        word = od_variable(od, *key)
        assert word.data_type == canopen.objectdictionary.UNSIGNED32
        assert word.pdo_mappable
    for sub in (1, 2):
        assert od_variable(od, CONTROL_INDEX, sub).access_type == "rw"
    calibration_types = {
        0x29: canopen.objectdictionary.UNSIGNED8,
        0x2A: canopen.objectdictionary.UNSIGNED8,
        0x31: canopen.objectdictionary.INTEGER32,
        0x32: canopen.objectdictionary.INTEGER32,
    }
    for sub, data_type in calibration_types.items():
        assert od_variable(od, CALIBRATION_INDEX, sub).data_type == data_type
    assert od_variable(od, 0x1017, 0).access_type == "rw"
    for index in (0x1000, 0x1001, 0x1018, 0x2020, 0x2080, 0x2090):
        assert index in od
    assert od.device_information.nr_of_TXPDO == 4


@pytest.mark.offline
def test_eds_default_tpdos_are_the_profile_layout_every_sync() -> None:
    od = load_object_dictionary(NODE)
    for number, keys in enumerate(TPDO_LAYOUT, 1):
        communication = 0x1800 + number - 1
        mapping = 0x1A00 + number - 1
        assert od_variable(od, communication, 1).default == tpdo_cob_id(number, NODE)
        assert od_variable(od, communication, 2).default == 1
        assert od_variable(od, mapping, 0).default == len(keys)
        for sub, (index, subindex) in enumerate(keys, 1):
            # mapping entry = index << 16 | subindex << 8 | length in bits
            assert od_variable(od, mapping, sub).default == index << 16 | subindex << 8 | 32


@pytest.mark.offline
def test_eds_defaults_decode_to_a_valid_sample_layout() -> None:
    network = canopen.Network()  # no bus: reading maps from the dictionary only subscribes
    node = canopen.RemoteNode(NODE, load_object_dictionary(NODE))
    network.add_node(node)
    maps = node.tpdo.map
    assert maps is not None
    for pdo in maps.values():
        pdo.read(from_od=True)
    layout = layout_from_pdo_maps(maps.values())
    assert [frame.cob_id for frame in layout.frames] == [0x185, 0x285, 0x385, 0x485]
    assert [tuple(f.key for f in frame.fields) for frame in layout.frames] == list(TPDO_LAYOUT)
    assert [frame.size for frame in layout.frames] == [8, 8, 8, 8]


# --- PDO codec -----------------------------------------------------------------------------


def profile_layout() -> SampleLayout:
    frames = []
    for number, keys in enumerate(TPDO_LAYOUT, 1):
        fields = tuple(
            PdoField(key, 4 * k, INT32 if key in READING_KEYS else UINT32)
            for k, key in enumerate(keys)
        )
        frames.append(PdoFrameLayout(tpdo_cob_id(number, NODE), 1, 8, fields))
    return SampleLayout(tuple(frames))


def describe(layout: SampleLayout) -> list[tuple[int, int, int, list[tuple[object, ...]]]]:
    """A layout as plain values (struct.Struct compares by identity)."""
    return [
        (
            frame.cob_id,
            frame.transmission_type,
            frame.size,
            [(f.key, f.byte_offset, f.codec.format) for f in frame.fields],
        )
        for frame in layout.frames
    ]


GOLDEN_SET = [
    (0x185, b"\x40\x42\x0f\x00\xfe\xff\xff\xff"),  # Fx = 1_000_000, Fy = -2
    (0x285, b"\x40\xe2\x01\x00\xff\xff\xff\xff"),  # Fz = 123_456, Tx = -1
    (0x385, b"\x00\x00\x00\x00\xff\xff\xff\x7f"),  # Ty = 0, Tz = 2**31 - 1
    (0x485, b"\x00\x00\x00\xc0\x07\x00\x00\x00"),  # status = 0xC0000000, counter = 7
]
GOLDEN_SAMPLE = FtSample((1_000_000, -2, 123_456, -1, 0, 2**31 - 1), 0xC000_0000, 7)


def encode_set(sample: FtSample) -> list[tuple[int, bytes]]:
    """A sample as the four profile TPDOs (written out with struct, not with the codec)."""
    c = sample.counts
    return [
        (0x185, struct.pack("<ll", c[0], c[1])),
        (0x285, struct.pack("<ll", c[2], c[3])),
        (0x385, struct.pack("<ll", c[4], c[5])),
        (0x485, struct.pack("<LL", sample.status, sample.sample_counter)),
    ]


@pytest.mark.offline
def test_golden_frames_assemble_into_one_sample() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    results = [assembler.push(cob_id, data) for cob_id, data in GOLDEN_SET]
    assert results[:3] == [None, None, None]
    assert results[3] == GOLDEN_SAMPLE
    assert GOLDEN_SAMPLE.status == FtStatus.ERROR | FtStatus.SENSING_RANGE_EXCEEDED
    assert encode_set(GOLDEN_SAMPLE) == GOLDEN_SET
    assert (assembler.complete_sets, assembler.incomplete_sets) == (1, 0)


@pytest.mark.offline
def test_a_lost_frame_makes_the_set_incomplete_not_mixed() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    first = FtSample((1, 2, 3, 4, 5, 6), 0, 10)
    second = FtSample((-1, -2, -3, -4, -5, -6), 0, 11)
    frames = encode_set(first)
    del frames[1]  # TPDO2 of the first set is lost
    out = [assembler.push(c, d) for c, d in [*frames, *encode_set(second)]]
    assert [s for s in out if s is not None] == [second]
    assert (assembler.complete_sets, assembler.incomplete_sets) == (1, 1)


@pytest.mark.offline
def test_a_set_without_its_first_frame_never_completes_with_the_next() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    first = encode_set(FtSample((1, 1, 1, 1, 1, 1), 0, 1))[1:]  # TPDO1 lost
    second = encode_set(FtSample((2, 2, 2, 2, 2, 2), 0, 2))
    out = [assembler.push(c, d) for c, d in [*first, *second]]
    assert [s.sample_counter for s in out if s is not None] == [2]
    assert assembler.incomplete_sets == 1


@pytest.mark.offline
def test_repeated_or_reordered_frames_make_the_set_incomplete() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    frames = encode_set(FtSample((1, 2, 3, 4, 5, 6), 0, 1))
    for cob_id, data in [frames[0], frames[2], frames[1], frames[3]]:
        assert assembler.push(cob_id, data) is None
    repeated = encode_set(FtSample((1, 2, 3, 4, 5, 6), 0, 2))
    for cob_id, data in [repeated[0], repeated[0], repeated[1]]:
        assert assembler.push(cob_id, data) is None
    # A frame that does not follow the last one starts a new set: the reordered set counts
    # as two broken sets (TPDO1, TPDO3 and TPDO2, TPDO4), the repeated TPDO1 as one more;
    # the last set (TPDO1, TPDO2) is still open.
    assert (assembler.complete_sets, assembler.incomplete_sets) == (0, 3)


@pytest.mark.offline
def test_a_sync_closes_the_open_set_and_stray_frames_are_counted() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80)
    frames = encode_set(FtSample((1, 2, 3, 4, 5, 6), 0, 1))
    assert assembler.push(0x80, b"") is None
    for cob_id, data in frames[:3]:
        assembler.push(cob_id, data)
    assembler.push(0x80, b"")
    assert assembler.push(*frames[3]) is None  # TPDO4 after the next SYNC: too late
    assert assembler.push(0x701, b"\x05") is None
    assembler.push(0x80, b"")
    assert (assembler.syncs, assembler.incomplete_sets, assembler.stray_frames) == (3, 2, 1)


@pytest.mark.offline
def test_a_short_frame_is_malformed_and_breaks_its_set() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    frames = encode_set(FtSample((1, 2, 3, 4, 5, 6), 0, 1))
    assembler.push(*frames[0])
    with pytest.raises(CanOpenFtCodecError, match="0x285 has 7 bytes"):
        assembler.push(0x285, frames[1][1][:7])
    for cob_id, data in frames[2:]:
        assert assembler.push(cob_id, data) is None
    assembler.push(*frames[0])
    assert assembler.incomplete_sets == 1


@pytest.mark.offline
def test_sample_layout_rejects_missing_repeated_or_asynchronous_objects() -> None:
    frames = profile_layout().frames
    with pytest.raises(CanOpenFtCodecError, match=r"missing \[0x6010:00, 0x6020:00\]"):
        SampleLayout(frames[:3])
    with pytest.raises(CanOpenFtCodecError, match=r"mapped twice \[0x6000:01, 0x6000:02\]"):
        SampleLayout((*frames, PdoFrameLayout(0x585, 1, 8, frames[0].fields)))
    event_driven = PdoFrameLayout(frames[3].cob_id, 255, 8, frames[3].fields)
    with pytest.raises(CanOpenFtCodecError, match="one synchronous transmission type"):
        SampleLayout((*frames[:3], event_driven))
    with pytest.raises(CanOpenFtCodecError, match="ascending order"):
        SampleLayout((frames[1], frames[0], *frames[2:]))


samples = st.builds(
    FtSample,
    st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 6),
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**32 - 1),
)


def feed(
    assembler: SampleAssembler, sets: list[tuple[FtSample, set[int]]], *, with_syncs: bool
) -> list[FtSample]:
    """Each set one SYNC period after the previous one, its frames 0.1 ms apart, less the
    lost ones; a SYNC before each set if ``with_syncs``. Returns what came out."""
    out = []
    for k, (sample, lost) in enumerate(sets):
        if with_syncs:
            assembler.push(0x80, b"", k * PERIOD_S)
        for position, (cob_id, data) in enumerate(encode_set(sample)):
            if position not in lost:
                out.append(assembler.push(cob_id, data, k * PERIOD_S + 1e-4 * (position + 1)))
    return [s for s in out if s is not None]


lossy_sets = st.lists(st.tuples(samples, st.sets(st.integers(0, 3))), max_size=12)


@pytest.mark.offline
@deterministic
@given(lossy_sets)
def test_sync_frames_separate_sets_exactly(sets: list[tuple[FtSample, set[int]]]) -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80)
    out = feed(assembler, sets, with_syncs=True)
    assembler.push(0x80, b"")  # the next SYNC closes the last set
    assert out == [s for s, lost in sets if not lost]
    assert assembler.incomplete_sets == sum(1 for _, lost in sets if 0 < len(lost) < 4)


@pytest.mark.offline
@deterministic
@given(lossy_sets)
def test_the_time_window_separates_sets_exactly(sets: list[tuple[FtSample, set[int]]]) -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    out = feed(assembler, sets, with_syncs=False)
    assembler.push(*encode_set(GOLDEN_SAMPLE)[0], len(sets) * PERIOD_S)  # the next set opens
    assert out == [s for s, lost in sets if not lost]
    assert assembler.incomplete_sets == sum(1 for _, lost in sets if 0 < len(lost) < 4)


@pytest.mark.offline
def test_the_tail_of_one_set_never_completes_the_head_of_the_next() -> None:
    # TPDO3, TPDO4 of the first SYNC and TPDO1, TPDO2 of the second are lost: the frames
    # left are in order, but a period apart.
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    sets = [(FtSample((1,) * 6, 0, 1), {2, 3}), (FtSample((2,) * 6, 0, 2), {0, 1})]
    assert feed(assembler, sets, with_syncs=False) == []
    assembler.push(*encode_set(GOLDEN_SAMPLE)[0], 2 * PERIOD_S)
    assert assembler.incomplete_sets == 2


@pytest.mark.offline
def test_once_a_sync_is_seen_the_time_window_no_longer_splits_sets() -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=WINDOW_S)
    slow = [(cob_id, data, 0.01 * k) for k, (cob_id, data) in enumerate(GOLDEN_SET)]
    assert [assembler.push(*frame) for frame in slow][3] is None  # 30 ms > the window
    assembler.push(0x80, b"", 1.0)
    assert [assembler.push(c, d, 1.0 + t) for c, d, t in slow][3] == GOLDEN_SAMPLE
    with pytest.raises(ValueError, match="positive"):
        SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=0.0)


@pytest.mark.offline
@deterministic
@given(
    st.lists(
        st.tuples(
            st.sampled_from([0x80, 0x185, 0x285, 0x385, 0x485, 0x705]), st.binary(max_size=8)
        ),
        max_size=40,
    )
)
def test_garbage_frames_are_counted_never_crash(frames: list[tuple[int, bytes]]) -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80)
    emitted = 0
    for cob_id, data in frames:
        with contextlib.suppress(CanOpenFtCodecError):
            emitted += assembler.push(cob_id, data) is not None
    pdo_frames = sum(1 for cob_id, _ in frames if cob_id in (0x185, 0x285, 0x385, 0x485))
    assert assembler.complete_sets == emitted
    # A complete set took four frames, an incomplete one at least one.
    assert 4 * assembler.complete_sets + assembler.incomplete_sets <= pdo_frames
    assert assembler.syncs == sum(1 for cob_id, _ in frames if cob_id == 0x80)
    assert assembler.stray_frames == sum(1 for cob_id, _ in frames if cob_id == 0x705)


# --- configuration -------------------------------------------------------------------------


@pytest.mark.offline
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("node_id", 0),
        ("node_id", 128),
        ("sync_period_s", 0.0),
        ("sync_period_s", math.inf),
        ("heartbeat_ms", -1),
        ("sdo_timeout_s", 0),
        ("channel", ""),
        ("bitrate", 0),
        ("configure_pdos", 1),
        ("counter_rate_hz", 0),
    ],
)
def test_bad_configuration_is_rejected_before_any_io(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"canopen_ft.{field}"):
        CanOpenFtConfig(**{field: value})  # type: ignore[arg-type]


# --- driver against the emulator over virtual buses ------------------------------------


class ConstantSource:
    """A wrench (and a saturation flag) that stays where the test puts it."""

    def __init__(self, wrench: FloatArray, saturated: bool = False) -> None:
        self.wrench = wrench
        self.saturated = saturated

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.wrench.copy(), self.saturated


class RecordingSource:
    """A smooth, deterministic wrench that records every value it hands out, in order."""

    def __init__(self, amplitude: FloatArray, frequency_hz: float) -> None:
        self.amplitude = amplitude
        self.frequency_hz = frequency_hz
        self.handed_out: list[FloatArray] = []

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        phase = 2 * math.pi * self.frequency_hz * t_s + np.arange(6)
        wrench = self.amplitude * np.sin(phase)
        self.handed_out.append(wrench)
        return wrench, False


_channel_numbers = itertools.count()


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> Iterator[str]:
    """A virtual CAN channel of this test alone; no bus may be left on it afterwards."""
    name = f"ftbridge-canopen-{next(_channel_numbers)}-{request.node.name}"
    yield name
    assert name not in virtual.channels, f"a bus was left open on {name}"


@contextlib.contextmanager
def virtual_bus(channel: str, *, echo: bool = False) -> Iterator[can.BusABC]:
    """A bus on ``channel``; ``echo`` returns its own frames too, as the driver wants."""
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=echo) as bus:
        yield bus


@contextlib.contextmanager
def sensor(
    channel: str,
    source: ConstantSource | RecordingSource,
    config: CanOpenFtEmulatorConfig | None = None,
) -> Iterator[CanOpenFtEmulator]:
    with (
        virtual_bus(channel) as bus,
        CanOpenFtEmulator(source, bus, config or CanOpenFtEmulatorConfig(node_id=NODE)) as emu,
    ):
        yield emu


BASE_DRIVER_CONFIG = CanOpenFtConfig(
    node_id=NODE,
    sync_period_s=1 / 500,
    heartbeat_ms=50,
    # Long enough that a loaded test machine does not make the driver reconnect.
    options=DriverOptions(silence_timeout_s=2.0, backoff_initial_s=0.02),
)


def driver_config(**overrides: Any) -> CanOpenFtConfig:
    return dataclasses.replace(BASE_DRIVER_CONFIG, **overrides)


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def next_sample(driver: CanOpenFtDriver) -> Stamped[CanOpenFtReading]:
    sample = driver.recv(timeout_s=2.0)
    assert sample is not None, f"no sample within 2 s: {driver.health()}"
    return sample


def samples_after(
    driver: CanOpenFtDriver, counter: int, count: int
) -> list[Stamped[CanOpenFtReading]]:
    """The next ``count`` samples numbered after ``counter`` (no wrap in these tests)."""
    out: list[Stamped[CanOpenFtReading]] = []
    while len(out) < count:
        sample = next_sample(driver)
        if sample.sequence > counter:
            out.append(sample)
    return out


W0 = np.array([12.5, -3.25, 80.0, 0.5, -0.75, 1.25])


def test_calibration_identity_and_diagnostics_are_read_by_sdo(channel: str) -> None:
    scaling = RdtScaling(250_000, 4_000, ForceUnit.LBF, TorqueUnit.N_MM)
    emulated = CanOpenFtEmulatorConfig(
        node_id=NODE, scaling=scaling, serial_number=0x00AB_CDEF, firmware_version="2.7.1-emu"
    )
    with (
        sensor(channel, ConstantSource(W0), emulated),
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(), bus) as driver,
    ):
        info = driver.device_info
        assert info.scaling == scaling
        assert (info.serial_number, info.firmware_version) == (0x00AB_CDEF, "2.7.1-emu")
        assert (info.vendor_id, info.product_code, info.revision) == (0, 1, 0x0001_0000)
        assert info.tool_transform == (0.0,) * 6
        diagnostics = driver.read_diagnostics()
        assert (diagnostics.temperature_c, diagnostics.supply_v) == (25.0, 24.0)
        assert diagnostics.gages == (0,) * 6
        # The wrench is scaled with what was read: 1 count = 1 lbf / 250000, 1 N*mm / 4000.
        wrench = next_sample(driver).payload.wrench
        resolution = np.array(
            [FORCE_UNIT_SI[ForceUnit.LBF] / 250_000] * 3
            + [TORQUE_UNIT_SI[TorqueUnit.N_MM] / 4_000] * 3
        )
        assert np.all(np.abs(wrench - W0) <= 0.5 * resolution + 1e-12)


def test_pdo_stream_at_500_hz_matches_the_source_with_a_continuous_counter(
    channel: str,
) -> None:
    source = RecordingSource(np.array([40.0, 30.0, 120.0, 2.0, 3.0, 1.5]), frequency_hz=3.0)
    first_counter = 2**32 - 200  # the counter wraps during the run
    emulated = CanOpenFtEmulatorConfig(node_id=NODE, initial_sample_counter=first_counter)
    with (
        sensor(channel, source, emulated) as emulator,
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(sync_period_s=1 / 500), bus) as driver,
    ):
        time.sleep(1.0)
        received = driver.drain()
        health, stats = driver.health(), driver.stats()
        emulator_stats = emulator.stats()
    assert len(received) >= 400
    span_s = (received[-1].host_ns - received[0].host_ns) / 1e9
    rate_hz = (len(received) - 1) / span_s
    print(f"\nCANopen PDO stream at 1/500 s SYNC: {len(received)} samples, {rate_hz:.1f} Hz")
    assert 450 <= rate_hz <= 550
    counters = [s.sequence for s in received]
    assert counters[0] == first_counter
    steps = [(b - a) % 2**32 for a, b in itertools.pairwise(counters)]
    assert counters[-1] < first_counter  # wrapped
    assert health.gaps == sum(step - 1 for step in steps)
    # Continuous on an idle machine. On an overloaded one the emulator may answer so late
    # that the next SYNC falls inside a set (CiA 301: outside the synchronous window): that
    # set is dropped and counted, never lost silently (a virtual bus loses no frame).
    assert health.gaps <= stats.incomplete_sets <= len(received) // 50
    assert (health.malformed, health.reconnects, emulator_stats.frames_dropped) == (0, 0, 0)
    assert stats.syncs_seen >= len(received)  # its own SYNCs, echoed, delimit the sets
    # Quantisation: |measured - true| <= half a count (1e-6 N, 1e-6 N*m at 1e6 counts/unit).
    for sample in received:
        true = source.handed_out[(sample.sequence - first_counter) % 2**32]
        assert np.all(np.abs(sample.payload.wrench - true) <= 0.5e-6 + 1e-12)
        assert sample.payload.healthy


def test_bias_and_clear_bias_by_sdo_write(channel: str) -> None:
    source = ConstantSource(W0.copy())
    with (
        sensor(channel, source) as emulator,
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(), bus) as driver,
    ):
        np.testing.assert_allclose(next_sample(driver).payload.wrench, W0, atol=1e-6)
        driver.bias()
        # bias = the counts of W0 at 1e6 counts per N and per N*m
        bias = (12_500_000, -3_250_000, 80_000_000, 500_000, -750_000, 1_250_000)
        assert emulator.bias_counts == bias
        for sample in samples_after(driver, emulator.sample_counter, 5):
            assert sample.payload.sample.counts == (0,) * 6
        source.wrench = W0 + np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
        moved = samples_after(driver, emulator.sample_counter, 3)
        np.testing.assert_allclose(
            moved[-1].payload.wrench, [1.0, 2.0, 3.0, 0.1, 0.2, 0.3], atol=1e-6
        )
        driver.clear_bias()
        cleared = samples_after(driver, emulator.sample_counter, 3)
        np.testing.assert_allclose(cleared[-1].payload.wrench, source.wrench, atol=1e-6)


def test_saturation_is_flagged_in_the_status_of_each_sample(channel: str) -> None:
    source = ConstantSource(W0.copy())
    with (
        sensor(channel, source) as emulator,
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(), bus) as driver,
    ):
        assert next_sample(driver).payload.healthy
        source.saturated = True
        (flagged,) = samples_after(driver, emulator.sample_counter, 1)
        assert flagged.payload.saturated
        assert not flagged.payload.healthy
        assert flagged.payload.sample.status == FtStatus.SENSING_RANGE_EXCEEDED | FtStatus.ERROR
        source.saturated = False
        source.wrench = np.array([3000.0, 0, 0, 0, 0, 0])  # 3e9 counts: clipped to int32
        (clipped,) = samples_after(driver, emulator.sample_counter, 1)
        assert clipped.payload.saturated
        assert clipped.payload.sample.counts[0] == 2**31 - 1


def test_an_sdo_abort_is_a_driver_error_with_the_abort_code(channel: str) -> None:
    with (
        sensor(channel, ConstantSource(W0)) as emulator,
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(), bus) as driver,
    ):
        emulator.fail_sdo(CONTROL_INDEX, CONTROL_1_SUB, 0x0800_0022)
        with pytest.raises(CanOpenSdoAbortError) as caught:
            driver.bias()
        error = caught.value
        assert isinstance(error, DriverError)
        assert (error.abort_code, error.node_id) == (0x0800_0022, NODE)
        assert "0x7010:01" in str(error)
        assert "0x08000022" in str(error)
        assert "present device state" in str(error)
        assert emulator.bias_counts == (0,) * 6
        emulator.clear_sdo_failures()
        driver.bias()
        assert emulator.bias_counts != (0,) * 6
        assert driver.health().state == "streaming"


def test_an_sdo_abort_while_reading_the_calibration_fails_start(channel: str) -> None:
    with sensor(channel, ConstantSource(W0)) as emulator, virtual_bus(channel) as bus:
        emulator.fail_sdo(CALIBRATION_INDEX, COUNTS_PER_FORCE_SUB, 0x0606_0000)
        driver = CanOpenFtDriver(driver_config(), bus)
        with pytest.raises(CanOpenSdoAbortError, match=r"0x2040:31 \(Counts per force\)") as caught:
            driver.start()
        assert caught.value.abort_code == 0x0606_0000
        assert "hardware error" in str(caught.value)
        driver.close()
        assert emulator.nmt_state == "PRE-OPERATIONAL"
        assert emulator.stats().sdo_aborts == 1


SYNC = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)


def sync_once(sync_bus: can.BusABC, emulator: CanOpenFtEmulator) -> None:
    """One SYNC, and wait until the sensor has answered it (its stats lock is held while it
    sends), so the next SYNC cannot fall inside this set on a loaded machine."""
    answered = emulator.stats().syncs + 1
    sync_bus.send(SYNC)
    assert wait_until(lambda: emulator.stats().syncs >= answered)


def test_incomplete_pdo_sets_are_counted_and_never_mixed(channel: str) -> None:
    with (
        sensor(channel, ConstantSource(W0)) as emulator,
        virtual_bus(channel) as bus,
        virtual_bus(channel) as sync_bus,
        CanOpenFtDriver(driver_config(sync_period_s=None), bus) as driver,
    ):
        sync_once(sync_bus, emulator)
        emulator.drop_next(2, count=3)  # three sets lose their TPDO2
        for _ in range(3):
            sync_once(sync_bus, emulator)
        emulator.drop_next(3)  # a set loses its tail ...
        emulator.drop_next(4)
        sync_once(sync_bus, emulator)
        emulator.drop_next(1)  # ... and the next its head: the frames left are in order
        emulator.drop_next(2)
        sync_once(sync_bus, emulator)
        sync_once(sync_bus, emulator)  # whole again; its SYNC closed the head-less set
        counters = [s.sequence for s in [next_sample(driver), next_sample(driver)]]
        assert counters == [0, 6]
        assert driver.recv(timeout_s=0.05) is None
        stats = driver.stats()
        assert (stats.complete_sets, stats.incomplete_sets, stats.syncs_seen) == (2, 5, 7)
        assert driver.health().gaps == 5
        assert emulator.stats().frames_dropped == 7


def test_external_sync_producer_sets_the_rate(channel: str) -> None:
    with (
        sensor(channel, ConstantSource(W0)),
        virtual_bus(channel) as bus,
        virtual_bus(channel) as sync_bus,
        CanOpenFtDriver(driver_config(sync_period_s=None), bus) as driver,
    ):
        assert driver.recv(timeout_s=0.1) is None  # nobody produces SYNC yet
        task = sync_bus.send_periodic(SYNC, 1 / 250)
        try:
            time.sleep(0.5)
        finally:
            task.stop()
        received = driver.drain()
        stats, health = driver.stats(), driver.health()
    rate_hz = (len(received) - 1) / ((received[-1].host_ns - received[0].host_ns) / 1e9)
    print(f"\nCANopen PDO stream on an external 250 Hz SYNC: {rate_hz:.1f} Hz")
    assert 225 <= rate_hz <= 275
    assert stats.syncs_seen >= len(received) >= 100
    assert health.gaps <= stats.incomplete_sets  # nothing lost unaccounted for
    for sample in received:
        np.testing.assert_allclose(sample.payload.wrench, W0, atol=1e-6)


def test_without_an_echo_of_its_own_sync_the_driver_separates_sets_by_time(
    channel: str,
) -> None:
    with (
        sensor(channel, ConstantSource(W0)),
        virtual_bus(channel) as bus,
        CanOpenFtDriver(driver_config(sync_period_s=1 / 100), bus) as driver,
    ):
        time.sleep(0.3)
        received = driver.drain()
        stats = driver.stats()
    assert stats.syncs_seen == 0
    assert len(received) >= 20
    for sample in received:
        np.testing.assert_allclose(sample.payload.wrench, W0, atol=1e-6)


def test_heartbeat_reports_the_nmt_state(channel: str) -> None:
    with (
        sensor(channel, ConstantSource(W0)) as emulator,
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(heartbeat_ms=20), bus) as driver,
    ):
        assert wait_until(lambda: driver.stats().nmt_state == "OPERATIONAL")
        age_s = driver.stats().heartbeat_age_s
        assert age_s is not None
        assert age_s < 0.2
        assert emulator.nmt_state == "OPERATIONAL"


def test_a_node_reboot_is_detected_and_the_node_reconfigured(channel: str) -> None:
    with (
        sensor(channel, ConstantSource(W0)) as emulator,
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(), bus) as driver,
    ):
        next_sample(driver)
        emulator.power_cycle()
        assert wait_until(lambda: driver.health().reconnects >= 1)
        accepted = driver.health().accepted
        assert wait_until(lambda: driver.health().accepted > accepted + 10)
        assert driver.stats().boot_ups == 1
        assert emulator.nmt_state == "OPERATIONAL"
        assert "boot-up" in (driver.health().last_error or "")


def test_the_nodes_own_layout_is_used_when_not_configuring(channel: str) -> None:
    with (
        sensor(channel, ConstantSource(W0)),
        virtual_bus(channel, echo=True) as bus,
        CanOpenFtDriver(driver_config(configure_pdos=False), bus) as driver,
    ):
        assert describe(driver.layout) == describe(profile_layout())
        np.testing.assert_allclose(next_sample(driver).payload.wrench, W0, atol=1e-6)


def test_close_is_clean_and_shuts_down_only_the_bus_the_driver_opened(channel: str) -> None:
    with sensor(channel, ConstantSource(W0)) as emulator:
        driver = CanOpenFtDriver(driver_config(interface="virtual", channel=channel))
        with driver:
            next_sample(driver)
            assert len(virtual.channels[channel]) == 2
        assert driver.health().state == "closed"
        assert len(virtual.channels[channel]) == 1  # the emulator's bus
        driver.close()
        syncs = emulator.stats().syncs
        time.sleep(0.05)
        assert emulator.stats().syncs == syncs  # no SYNC producer left behind
        assert not [t for t in threading.enumerate() if t.name.startswith("canopen_ft@")]
        with pytest.raises(DriverError, match="closed"):
            driver.start()
