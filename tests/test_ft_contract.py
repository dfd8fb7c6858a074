"""The contract between the F/T drivers and the pipeline (``FtReading``), and the daemon's
wiring of each F/T transport.

Each test here stood for a defect that the pipeline's untyped reads (``getattr`` with a
default) hid: Net F/T CAN saturation never flagged, no reading carrying a temperature (so
per-kelvin drift never corrected online), ``calibration_source = "tcp"`` unable to start,
and the daemon's CANopen bus not echoing the driver's own SYNC. Real drivers against the
emulators, on python-can virtual buses and loopback sockets.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import can
import numpy as np
import pytest
from analyze_case import warming, with_effects
from can.interfaces import virtual
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config, parse_config
from ftbridge.daemon.offline.analysis_report import advice
from ftbridge.daemon.offline.interchange import import_dataset
from ftbridge.daemon.offline.replay import run_replay
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.runtime.transports import build_ft_driver
from ftbridge.daemon.wire.messages import Flag, Message, WrenchSample, force_torque_input
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED, TOPIC_WRENCH_RAW
from ftbridge.drivers.base import DriverOptions, FtReading, Stamped
from ftbridge.drivers.canopen_ft import (
    TEMPERATURE_KEY,
    CanOpenFtConfig,
    CanOpenFtDriver,
    CanOpenFtReading,
    FtSample,
    FtStatus,
)
from ftbridge.drivers.netft import NetFtDriver, NetFtReading
from ftbridge.drivers.netft_can import (
    CanBusConfig,
    NetFtCanConfig,
    NetFtCanDriver,
    NetFtCanReading,
)
from ftbridge.drivers.netft_can_codec import NetFtCanSample, ReplyKind
from ftbridge.drivers.netft_codec import RdtRecord, RdtStatus
from ftbridge.errors import ConfigError
from ftbridge.estimator.analysis import FoundEffect
from ftbridge.estimator.dataset import write_dataset
from ftbridge.sim_devices.canopen_ft_emulator import CanOpenFtEmulator, CanOpenFtEmulatorConfig
from ftbridge.sim_devices.netft_can_emulator import NetFtCanEmulator, NetFtCanEmulatorConfig
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
COUNTS = (100, -200, 300, -4, 5, -6)
WRENCH = np.array([1.5, -2.5, 3.5, 0.04, 0.05, -0.06])
W0 = np.array([12.5, -3.25, 80.0, 0.5, -0.75, 1.25])
#: Status words with the saturation bit of each transport (and the error summary bit).
RDT_SATURATED = int(RdtStatus.SATURATION | RdtStatus.ERROR)
CANOPEN_SATURATED = int(FtStatus.SENSING_RANGE_EXCEEDED | FtStatus.ERROR)
_channels = itertools.count()


class ConstantSource:
    """A constant wrench, saturated or not, at a temperature the test sets."""

    def __init__(self, wrench: FloatArray, saturated: bool = False, temp_c: float = 25.0):
        self.wrench = wrench
        self.saturated = saturated
        self.temp_c = temp_c

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return self.wrench.copy(), self.saturated

    def temperature_at(self, t_s: float) -> float:
        return self.temp_c


class ListSink:
    """The pipeline's outputs, by topic."""

    def __init__(self) -> None:
        self.samples: dict[str, list[WrenchSample]] = {}

    def wants(self, topic: str) -> bool:
        return True

    def publish(self, topic: str, sample: Message) -> None:
        if isinstance(sample, WrenchSample):
            self.samples.setdefault(topic, []).append(sample)


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> Iterator[str]:
    """A virtual CAN channel of this test alone; no bus may be left on it afterwards."""
    name = f"ftbridge-contract-{next(_channels)}-{request.node.name}"
    yield name
    assert name not in virtual.channels, f"a bus was left open on {name}"


# --- the contract ------------------------------------------------------------------------


@pytest.mark.offline
def test_every_ft_reading_gives_wrench_counts_status_saturation_and_temperature() -> None:
    # Typed as the protocol: mypy checks that each reading type provides all of it.
    clean: list[FtReading] = [
        NetFtReading(RdtRecord(7, 1234, 0, COUNTS), WRENCH),
        NetFtCanReading(NetFtCanSample(ReplyKind.LONG, COUNTS, 0, 1234), WRENCH),
        NetFtCanReading(NetFtCanSample(ReplyKind.SHORT, COUNTS, 0, 1234), WRENCH),
        CanOpenFtReading(FtSample(COUNTS, 0, 1234), WRENCH, temp_c=31.5),
    ]
    saturated: list[FtReading] = [
        NetFtReading(RdtRecord(7, 1234, RDT_SATURATED, COUNTS), WRENCH),
        NetFtCanReading(NetFtCanSample(ReplyKind.LONG, COUNTS, RDT_SATURATED, 1234), WRENCH),
        # the short reply carries the upper 16 bits of the status word
        NetFtCanReading(NetFtCanSample(ReplyKind.SHORT, COUNTS, RDT_SATURATED >> 16, 1), WRENCH),
        CanOpenFtReading(FtSample(COUNTS, CANOPEN_SATURATED, 1234), WRENCH),
    ]
    for reading in clean:
        assert reading.wrench is WRENCH
        assert reading.counts == COUNTS
        assert (reading.status, reading.healthy, reading.saturated) == (0, True, False)
    for reading in saturated:
        assert reading.saturated
        assert not reading.healthy
    # Only the CANopen profile reports a temperature (0x2080 sub 7).
    assert [r.temp_c for r in clean] == [None, None, None, 31.5]


@pytest.mark.offline
def test_the_record_of_a_reading_keeps_its_temperature() -> None:
    reading = CanOpenFtReading(FtSample(COUNTS, 0, 1234), WRENCH, temp_c=31.5)
    record = force_torque_input(Stamped(10**12, 1234, None, reading))
    assert record.temp_c == 31.5
    assert tuple(record.counts) == COUNTS


# --- defect 1: Net F/T CAN saturation ----------------------------------------------------


def test_net_ft_can_saturation_reaches_the_outputs_as_a_flag(channel: str) -> None:
    source = ConstantSource(W0, saturated=True)
    scale = 1_000_000.0
    with (
        can.Bus(interface="virtual", channel=channel) as bus,
        NetFtCanEmulator(
            source, bus, NetFtCanEmulatorConfig(counts_per_force=scale, counts_per_torque=scale)
        ),
        NetFtCanDriver(
            NetFtCanConfig(
                base_id=0x100,
                counts_per_force=scale,
                counts_per_torque=scale,
                bus=CanBusConfig("virtual", channel),
                reply_timeout_s=0.2,
                options=DriverOptions(silence_timeout_s=2.0),
            )
        ) as driver,
    ):
        sink = ListSink()
        pipeline = Pipeline(ft=driver, tracker=None, robot=None, calibration=None, sink=sink)

        def twenty_published() -> bool:
            pipeline.turn(0.05)
            return len(sink.samples[TOPIC_WRENCH_RAW]) >= 20

        assert wait_until(twenty_published)
    raw = sink.samples[TOPIC_WRENCH_RAW]
    assert all(Flag.SENSOR_SATURATED in s.flags for s in raw)
    counts = pipeline.status().pipeline
    assert counts is not None
    assert counts.sensor_saturated == counts.processed == len(raw)


# --- defect 2: the sensor temperature ----------------------------------------------------


@pytest.fixture
def canopen_rig(
    channel: str,
) -> Iterator[tuple[ConstantSource, CanOpenFtEmulator, CanOpenFtDriver]]:
    source = ConstantSource(W0, temp_c=27.25)
    with (
        can.Bus(interface="virtual", channel=channel) as sensor_bus,
        CanOpenFtEmulator(
            source, sensor_bus, CanOpenFtEmulatorConfig(node_id=5), temperature=source
        ) as emulator,
        can.Bus(interface="virtual", channel=channel, receive_own_messages=True) as bus,
        CanOpenFtDriver(
            CanOpenFtConfig(
                node_id=5,
                sync_period_s=0.002,
                temperature_period_s=0.05,
                options=DriverOptions(silence_timeout_s=2.0),
            ),
            bus,
        ) as driver,
    ):
        yield source, emulator, driver


def next_reading(driver: CanOpenFtDriver) -> CanOpenFtReading:
    sample = driver.recv(timeout_s=2.0)
    assert sample is not None, driver.health()
    return sample.payload


def test_canopen_readings_carry_the_sensor_temperature(
    canopen_rig: tuple[ConstantSource, CanOpenFtEmulator, CanOpenFtDriver],
) -> None:
    source, _, driver = canopen_rig
    assert next_reading(driver).temp_c == 27.25  # read at open, before the first sample
    source.temp_c = 31.5
    assert wait_until(lambda: next_reading(driver).temp_c == 31.5)
    assert driver.stats().temperature_c == 31.5
    assert driver.stats().temperature_failures == 0


def test_a_failed_temperature_read_leaves_readings_without_one_and_is_counted(
    canopen_rig: tuple[ConstantSource, CanOpenFtEmulator, CanOpenFtDriver],
) -> None:
    _, emulator, driver = canopen_rig
    assert next_reading(driver).temp_c == 27.25
    emulator.fail_sdo(*TEMPERATURE_KEY, 0x0800_0000)  # "general error"
    assert wait_until(lambda: next_reading(driver).temp_c is None)
    assert driver.stats().temperature_failures >= 1
    assert driver.health().state == "streaming"  # the samples go on
    emulator.clear_sdo_failures()
    assert wait_until(lambda: next_reading(driver).temp_c == 27.25)


def _per_kelvin_session(tmp_path: Path, per_K: FloatArray) -> tuple[World, Path]:
    """A 3 s session of the paper's cell, its sensor warming 22 -> 30 degC (tau 2 s) with a
    per-kelvin drift of the zero offsets, imported as a recording (ft.csv has temp_c)."""
    scenario = warming(with_effects(load_scenario("paper"), {"bias_drift": {"per_K": per_K}}))
    scenario = dataclasses.replace(
        scenario,
        sensor=dataclasses.replace(
            scenario.sensor,
            temperature=dataclasses.replace(scenario.sensor.temperature, tau_s=2.0),
        ),
    )
    world = World(scenario, seed=3, start_s=0.0)
    write_dataset(world.sample_dataset(end_s=3.0), tmp_path / "session")
    import_dataset(tmp_path / "session", tmp_path / "session.mcap")
    return world, tmp_path / "session.mcap"


@pytest.mark.offline
def test_the_pipeline_corrects_a_per_kelvin_drift_with_the_readings_temperature(
    tmp_path: Path,
) -> None:
    per_K = np.array([2.0, -1.0, 0.5, 0.0, 0.0, 0.0])  # N/K: 16 N on Fx over the warm-up
    world, recording = _per_kelvin_session(tmp_path, per_K)
    truth = world.truth
    drift = {"bias_drift": {"rate": per_K.tolist(), "per": "K", "temp_ref_c": 22.0}}
    calibration = Calibration(
        payload=truth.payload,
        A_F_S=truth.A_F_S,
        A_LT_B=truth.A_LT_B,
        A_T_S=truth.A_T_S,
        effects=drift,
    )
    sink = ListSink()
    run_replay(
        recording,
        config=Config(),
        calibration=calibration,
        out_mcap=tmp_path / "replayed.mcap",
        sink=sink,
    )
    compensated = sink.samples[TOPIC_WRENCH_COMPENSATED]
    t0 = compensated[0].t_ns
    settled = [s for s in compensated if s.t_ns - t0 >= 500_000_000]
    force = np.array([s.force for s in settled])
    # Uncorrected, the drift would leave over 8 N on Fx here (4 K by t = 0.5 s).
    assert np.linalg.norm(force, axis=1).max() < 0.3


@pytest.mark.offline
def test_the_report_promises_a_temperature_correction_only_where_a_sensor_reports_one() -> None:
    per_kelvin = FoundEffect(
        name="bias_drift",
        params={"rate": [0.2, 0, 0, 0, 0, 0], "per": "K", "temp_ref_c": 22.0},
        std={},
        cv_gain=0.5,
        delta_bic=-100.0,
    )
    text = advice(per_kelvin, 0.1)
    assert "CANopen" in text
    assert "Net F/T" in text  # named as not reporting a temperature
    assert not text.endswith("the daemon corrects the offsets by temperature.")


# --- defect 3: the Net F/T calibration over TCP ------------------------------------------


def test_the_tcp_calibration_source_starts_from_the_daemon_configuration() -> None:
    with NetFtEmulator(ConstantSource(W0), NetFtEmulatorConfig(rdt_rate_hz=500)) as emulator:
        host, rdt_port = emulator.rdt_address
        _, tcp_port = emulator.tcp_address
        config = parse_config(
            f"""
            [sensor]
            transport = "netft"
            [netft]
            host = "{host}"
            rdt_port = {rdt_port}
            tcp_port = {tcp_port}
            http_port = 9  # never asked: the calibration comes over TCP
            calibration_source = "tcp"
            ft_sequence_stride = 14
            """
        )
        with cast(NetFtDriver, build_ft_driver(config)) as driver:
            sample = driver.recv(timeout_s=2.0)
            assert sample is not None, driver.health()
            assert driver.calinfo is not None
            assert driver.settings is None
            np.testing.assert_allclose(sample.payload.wrench, W0, atol=1e-5)


@pytest.mark.offline
def test_the_tcp_calibration_source_without_a_stride_is_refused_at_load() -> None:
    with pytest.raises(ConfigError, match=r"netft: .*ft_sequence_stride"):
        parse_config('[netft]\ncalibration_source = "tcp"\n')


# --- defect 4: the daemon's CANopen bus --------------------------------------------------


def test_the_daemons_canopen_bus_bounds_each_set_by_its_own_sync(channel: str) -> None:
    config = parse_config(
        f"""
        [sensor]
        transport = "canopen"
        [can]
        interface = "virtual"
        channel = "{channel}"
        node_id = 3
        """
    )
    with (
        can.Bus(interface="virtual", channel=channel) as sensor_bus,
        CanOpenFtEmulator(
            ConstantSource(W0), sensor_bus, CanOpenFtEmulatorConfig(node_id=3)
        ) as emulator,
    ):
        driver: Any = build_ft_driver(config)
        assert isinstance(driver, CanOpenFtDriver)
        with driver:
            for _ in range(5):
                next_reading(driver)
            assert driver.stats().syncs_seen > 0
            # A node reboot reopens the transport: the bus comes back with it.
            emulator.power_cycle()
            assert wait_until(lambda: driver.health().reconnects >= 1)
            next_reading(driver)
