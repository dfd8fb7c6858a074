"""Faults seen by the pipeline: sensor faults reach the outputs as flags and the status as
counts; a stalled pipeline stops the watchdog's pings.

A Net F/T emulator on loopback whose source saturates on demand; the production driver
reads it; the pipeline (uncalibrated: raw and filtered outputs only) publishes into a list.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from ftbridge.daemon.runtime.pipeline import Pipeline, PipelineSettings
from ftbridge.daemon.runtime.sd_notify import SdNotifier, Watchdog
from ftbridge.daemon.wire.messages import Flag, Message, WrenchSample
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_FILTERED, TOPIC_WRENCH_RAW
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig


class SaturatingSource:
    """A constant wrench that saturates while ``saturated`` is set."""

    def __init__(self) -> None:
        self.saturated = threading.Event()

    def wrench_at(self, t_s: float) -> tuple[NDArray[np.float64], bool]:
        return np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]), self.saturated.is_set()


class ListSink:
    def __init__(self) -> None:
        self.raw: list[WrenchSample] = []

    def wants(self, topic: str) -> bool:
        return True

    def publish(self, topic: str, sample: Message) -> None:
        if topic == TOPIC_WRENCH_RAW:
            assert isinstance(sample, WrenchSample)
            self.raw.append(sample)


@pytest.fixture
def rig() -> Iterator[tuple[SaturatingSource, NetFtDriver, NetFtEmulator]]:
    source = SaturatingSource()
    with NetFtEmulator(source, NetFtEmulatorConfig(host="127.0.0.1")) as emulator:
        host, rdt_port = emulator.rdt_address
        _, http_port = emulator.http_address
        with NetFtDriver(NetFtConfig(host, rdt_port=rdt_port, http_port=http_port)) as driver:
            yield source, driver, emulator


def run_for(pipeline: Pipeline, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pipeline.turn(timeout_s=0.02)


def test_saturation_and_a_faulted_status_word_are_flagged_and_counted(
    rig: tuple[SaturatingSource, NetFtDriver, NetFtEmulator],
) -> None:
    source, driver, _ = rig
    sink = ListSink()
    pipeline = Pipeline(ft=driver, tracker=None, robot=None, calibration=None, sink=sink)
    run_for(pipeline, 0.3)
    clean = len(sink.raw)
    source.saturated.set()
    run_for(pipeline, 0.3)
    source.saturated.clear()
    driver.reset_threshold_latch()  # the device latches saturation until told otherwise
    time.sleep(0.1)
    run_for(pipeline, 0.3)

    flagged = [s for s in sink.raw if Flag.SENSOR_SATURATED in s.flags]
    faulted = [s for s in sink.raw if Flag.SENSOR_FAULT in s.flags]
    assert clean > 100
    saturated_or_fault = {Flag.SENSOR_SATURATED, Flag.SENSOR_FAULT}
    assert not any(saturated_or_fault.intersection(s.flags) for s in sink.raw[:clean])
    assert len(flagged) > 100
    assert faulted == flagged  # the saturation bit comes with the error summary bit
    assert not saturated_or_fault.intersection(sink.raw[-1].flags)  # recovered
    counts = pipeline.status().pipeline
    assert counts is not None
    assert counts.sensor_saturated == len(flagged)
    assert counts.sensor_fault == len(faulted)
    assert counts.processed == len(sink.raw) == counts.uncalibrated


def test_a_stalled_pipeline_stops_the_watchdog_pings_and_a_recovered_one_resumes_them(
    rig: tuple[SaturatingSource, NetFtDriver, NetFtEmulator], tmp_path: Path
) -> None:
    _, driver, _ = rig
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as manager:
        manager.bind(str(tmp_path / "notify"))
        manager.settimeout(0.0)
        environ = {"WATCHDOG_USEC": "100000", "WATCHDOG_PID": str(os.getpid())}
        notifier = SdNotifier.from_environment({"NOTIFY_SOCKET": str(tmp_path / "notify")})
        watchdog = Watchdog.from_environment(notifier, environ)
        pipeline = Pipeline(
            ft=driver,
            tracker=None,
            robot=None,
            calibration=None,
            sink=ListSink(),
            on_turn=watchdog.kick,
        )
        stop = threading.Event()
        worker = threading.Thread(target=pipeline.run, args=(stop,))
        worker.start()
        try:

            def pings_within(seconds: float) -> int:
                time.sleep(seconds)
                count = 0
                while True:
                    try:
                        count += manager.recv(64) == b"WATCHDOG=1"
                    except BlockingIOError:
                        return count

            assert pings_within(0.5) >= 4  # every 50 ms while the loop turns
            # A stall inside the loop (here: its lock held elsewhere, as a hung call would).
            with pipeline._lock:
                pings_within(0.06)  # at most the ping of the turn already under way
                assert pings_within(0.4) == 0
            assert pings_within(0.5) >= 4
        finally:
            stop.set()
            worker.join()


def test_a_wall_clock_step_moves_utc_only_and_is_counted(
    rig: tuple[SaturatingSource, NetFtDriver, NetFtEmulator],
) -> None:
    _, driver, _ = rig
    step_ns = [0]

    def wall_clock_ns() -> int:  # the host's wall clock, which NTP may step
        return time.time_ns() + step_ns[0]

    sink = ListSink()
    pipeline = Pipeline(
        ft=driver,
        tracker=None,
        robot=None,
        calibration=None,
        sink=sink,
        settings=PipelineSettings(status_period_s=0.05),
        utc_clock_ns=wall_clock_ns,
    )
    run_for(pipeline, 0.3)
    step_ns[0] = 3600 * 10**9  # an hour forward
    run_for(pipeline, 0.3)

    t = np.array([s.t_ns for s in sink.raw])
    offsets = np.array([s.utc_ns for s in sink.raw]) - t
    assert np.all(np.diff(t) > 0)  # the time base never notices
    jumps = np.flatnonzero(np.abs(np.diff(offsets)) > 1_000_000)
    assert len(jumps) == 1
    assert offsets[jumps[0] + 1] - offsets[jumps[0]] == pytest.approx(3600e9, abs=1e6)
    counts = pipeline.status().pipeline
    assert counts is not None
    assert counts.clock_steps == 1


def test_lost_sensor_records_flag_the_next_sample_as_an_input_gap(
    rig: tuple[SaturatingSource, NetFtDriver, NetFtEmulator],
) -> None:
    _, driver, emulator = rig
    sink = ListSink()
    pipeline = Pipeline(ft=driver, tracker=None, robot=None, calibration=None, sink=sink)
    run_for(pipeline, 0.3)
    before = len(sink.raw)
    emulator.skip_next(5)
    run_for(pipeline, 0.3)

    flagged = [k for k, s in enumerate(sink.raw) if Flag.INPUT_GAP in s.flags]
    counts = pipeline.status().pipeline
    assert counts is not None
    assert counts.input_gaps == len(flagged) >= 1
    assert any(k >= before for k in flagged)  # the skipped records, at least
    assert driver.health().gaps >= 5


class RampSource:
    """Every channel rises at ``SLOPE`` units per second of device time."""

    SLOPE = 10.0

    def __init__(self) -> None:
        self._t0: float | None = None

    def wrench_at(self, t_s: float) -> tuple[NDArray[np.float64], bool]:
        if self._t0 is None:
            self._t0 = t_s
        return np.full(6, self.SLOPE * (t_s - self._t0)), False


class RawAndFilteredSink:
    def __init__(self) -> None:
        self.samples: dict[str, dict[int, WrenchSample]] = {
            TOPIC_WRENCH_RAW: {},
            TOPIC_WRENCH_FILTERED: {},
        }

    def wants(self, topic: str) -> bool:
        return topic in self.samples

    def publish(self, topic: str, sample: Message) -> None:
        if topic in self.samples:
            assert isinstance(sample, WrenchSample)
            self.samples[topic][sample.seq] = sample


def test_the_filter_predicts_over_lost_sensor_records() -> None:
    # The default (paper's) filter follows a ramp without error once settled: its slow pole
    # (0.45 s) has decayed after 3 s. 40 lost records are 0.4 units of ramp: a filter that
    # took them for one period would lag by 0.39; predicted over, it does not lag.
    source = RampSource()
    sink = RawAndFilteredSink()
    with NetFtEmulator(source, NetFtEmulatorConfig(host="127.0.0.1")) as emulator:
        host, rdt_port = emulator.rdt_address
        _, http_port = emulator.http_address
        with NetFtDriver(NetFtConfig(host, rdt_port=rdt_port, http_port=http_port)) as driver:
            pipeline = Pipeline(ft=driver, tracker=None, robot=None, calibration=None, sink=sink)
            run_for(pipeline, 3.0)
            settled = len(sink.samples[TOPIC_WRENCH_RAW])
            emulator.skip_next(40)
            run_for(pipeline, 0.3)

    raw, filtered = sink.samples[TOPIC_WRENCH_RAW], sink.samples[TOPIC_WRENCH_FILTERED]
    gaps = [seq for seq, s in raw.items() if seq >= settled and Flag.INPUT_GAP in s.flags]
    assert gaps
    ours = [seq for seq in gaps if raw[seq].force[0] - raw[seq - 1].force[0] > 0.39]
    assert ours  # the 40 skipped records, at least
    for seq in gaps:
        error = np.subtract(
            [*filtered[seq].force, *filtered[seq].torque], [*raw[seq].force, *raw[seq].torque]
        )
        assert np.abs(error).max() < 0.02, (seq, error)
