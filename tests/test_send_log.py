"""The send log of the emulated Net F/T and the latency join the benchmarks build on; the
sensor counter the pipeline publishes with each wrench (``sensor_seq``)."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from sim_process import FTBRIDGE, SimLauncher

from ftbridge.daemon.config import Config
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.runtime.transports import build_ft_driver
from ftbridge.daemon.wire.messages import Message, WrenchSample
from ftbridge.drivers.base import DriverOptions, Stamped
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver, NetFtReading
from ftbridge.drivers.netft_codec import RdtRecord, encode_rdt_datagram
from ftbridge.estimator.payload import gravity_wrench
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig
from ftbridge.sim_devices.send_log import RdtSendLog, join_latencies, read_send_log

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"


def record(rdt: int, ft: int) -> RdtRecord:
    return RdtRecord(rdt, ft, 0, (1, 2, 3, 4, 5, 6))


def test_every_record_of_a_buffered_datagram_gets_its_send_time(tmp_path: Path) -> None:
    log = RdtSendLog()
    log.stamp(encode_rdt_datagram([record(1, 700)]))
    log.stamp(encode_rdt_datagram([record(2, 707), record(3, 714), record(4, 721)]))
    assert len(log) == 2
    records = log.records()
    assert records["ft_sequence"].tolist() == [700, 707, 714, 721]
    assert records["rdt_sequence"].tolist() == [1, 2, 3, 4]
    send = records["send_ns"]
    assert send[0] <= send[1] == send[2] == send[3]

    assert log.write(tmp_path / "send.npz") == 4
    back = read_send_log(tmp_path / "send.npz")
    for name in ("ft_sequence", "rdt_sequence", "send_ns"):
        np.testing.assert_array_equal(back[name], records[name])


def test_a_file_that_is_not_a_send_log_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.npz"
    np.savez(path, ft_sequence=np.arange(3))
    with pytest.raises(ValueError, match="not a send log"):
        read_send_log(path)
    np.savez(path, ft_sequence=np.arange(3), rdt_sequence=np.arange(3), send_ns=np.arange(2))
    with pytest.raises(ValueError, match="differ in length"):
        read_send_log(path)


def test_latencies_join_each_sent_record_with_its_first_receipt() -> None:
    sent = np.array([10, 11, 12, 13, 14])
    send_ns = np.array([100, 200, 300, 400, 500])
    # 13 is lost, 11 arrives twice (the first receipt counts), the order is shuffled, and a
    # sample that was never in the sent set (before the window) is ignored.
    got = np.array([12, 11, 9, 10, 11, 14])
    got_ns = np.array([350, 260, 50, 130, 900, 520])
    received, latency = join_latencies(sent, send_ns, got, got_ns)
    assert received.tolist() == [True, True, True, False, True]
    assert latency.tolist() == [30, 60, 50, -1, 20]


def test_latencies_need_unique_sent_counters() -> None:
    with pytest.raises(ValueError, match="unique"):
        join_latencies(np.array([1, 1]), np.array([0, 1]), np.array([1]), np.array([2]))


class ConstantSource:
    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]), False


@pytest.mark.parametrize("mode", ["realtime", "buffered"])
def test_the_driver_receives_every_logged_record_after_its_send_time(mode: str) -> None:
    config = NetFtEmulatorConfig(host=LOOPBACK, rdt_rate_hz=1000, rdt_buffer_size=5)
    with NetFtEmulator(ConstantSource(), config) as emulator:
        log = emulator.log_sends()
        driver_config = NetFtConfig(
            LOOPBACK,
            rdt_port=emulator.rdt_address[1],
            http_port=emulator.http_address[1],
            mode=mode,  # type: ignore[arg-type]
            options=DriverOptions(poll_interval_s=0.01),
        )
        samples: list[Stamped[NetFtReading]] = []
        with NetFtDriver(driver_config) as driver:
            deadline = time.monotonic() + 10.0
            while len(samples) < 200 and time.monotonic() < deadline:
                sample = driver.recv(timeout_s=0.1)
                if sample is not None:
                    samples.append(sample)
    assert len(samples) >= 200
    records = log.records()
    assert records["ft_sequence"].size >= len(samples)
    received, latency = join_latencies(
        records["ft_sequence"],
        records["send_ns"],
        np.array([s.sequence for s in samples]),
        np.array([s.host_ns for s in samples]),
    )
    # Every sample the driver got is in the log, and was stamped before it was received:
    # the emulator and the driver read the same host-wide monotonic clock.
    assert received.sum() == len(samples)
    assert (latency[received] > 0).all()
    if mode == "buffered":
        assert np.unique(records["send_ns"]).size <= records["send_ns"].size // 5 + 1


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_ftbridge_sim_writes_the_send_log_when_it_stops(tmp_path: Path) -> None:
    launcher = SimLauncher()
    try:
        sim = launcher.start("--send-log", str(tmp_path / "send.npz"))
        host, rdt = sim.address(r"netft rdt udp://([\d.]+):(\d+)")
        _, http = sim.address(r"http://([\d.]+):(\d+)")
        samples: list[int] = []
        with NetFtDriver(NetFtConfig(host, rdt_port=rdt, http_port=http)) as driver:
            while len(samples) < 300:
                sample = driver.recv(timeout_s=5.0)
                assert sample is not None
                samples.append(sample.sequence)
        sim.stop()
    finally:
        launcher.close()
    log = read_send_log(tmp_path / "send.npz")
    assert set(samples) <= set(log["ft_sequence"].tolist())
    assert (np.diff(log["send_ns"]) >= 0).all()


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_the_truth_log_is_the_load_the_sensor_reported(tmp_path: Path) -> None:
    """What ``--truth-log`` says loaded the sensor at each record, plus the sensor's zero
    offsets, is what the record the driver received carries, up to the sensor's noise (the
    scenario's 0.3 N and 0.03 N*m standard deviation); its gravity part is the paper's model
    at the world's pose of the record's time."""
    launcher = SimLauncher()
    try:
        sim = launcher.start("--start-at", "96", "--truth-log", str(tmp_path / "truth.npz"))
        host, rdt = sim.address(r"netft rdt udp://([\d.]+):(\d+)")
        _, http = sim.address(r"http://([\d.]+):(\d+)")
        received: dict[int, NDArray[np.float64]] = {}
        with NetFtDriver(NetFtConfig(host, rdt_port=rdt, http_port=http)) as driver:
            while len(received) < 2000:
                sample = driver.recv(timeout_s=5.0)
                assert sample is not None
                received[sample.sequence] = sample.payload.wrench
        sim.stop()
    finally:
        launcher.close()
    with np.load(tmp_path / "truth.npz") as data:
        truth = {name: data[name] for name in data.files}
    index = {int(f): i for i, f in enumerate(truth["ft_sequence"].tolist())}
    rows = [index[f] for f in received]
    payload = sim.world.truth.payload
    offsets = np.concatenate([payload.F0_N, payload.M0_Nm])
    load = truth["gravity"][rows] + truth["inertial"][rows] + truth["external"][rows]
    residual = np.array(list(received.values())) - load - offsets
    np.testing.assert_allclose(np.mean(residual, axis=0), 0.0, atol=0.05)
    np.testing.assert_allclose(np.std(residual, axis=0), [0.3] * 3 + [0.03] * 3, rtol=0.15)
    i = rows[len(rows) // 2]
    t_world = truth["t_ns"][i] / 1e9 - sim.world.start_s
    R = sim.world.true_sensor_pose(t_world)[:3, :3]
    np.testing.assert_allclose(truth["gravity"][i], gravity_wrench(payload, R), atol=1e-6)


def test_ftbridge_sim_refuses_a_send_log_in_a_missing_folder(tmp_path: Path) -> None:
    result = subprocess.run(
        [FTBRIDGE, "sim", "--duration", "1", "--send-log", str(tmp_path / "no" / "send.npz")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 1
    assert "--send-log" in result.stderr
    assert "does not exist" in result.stderr


class ListSink:
    def __init__(self) -> None:
        self.published: list[tuple[str, Message]] = []

    def wants(self, topic: str) -> bool:
        return True

    def publish(self, topic: str, sample: Message) -> None:
        self.published.append((topic, sample))


def test_the_pipeline_publishes_the_sensor_counter_with_each_wrench() -> None:
    sink = ListSink()
    pipeline = Pipeline(
        ft=build_ft_driver(Config()), tracker=None, robot=None, calibration=None, sink=sink
    )
    wrench = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    sequences = [4_294_967_290, 4_294_967_297 % 2**32, 12]  # wraps, then a gap
    for k, sequence in enumerate(sequences):
        reading = NetFtReading(RdtRecord(k + 1, sequence, 0, (0,) * 6), wrench)
        pipeline.process_ft_sample(Stamped(10**9 + k * 10**6, sequence, None, reading))
    samples = [s for _, s in sink.published if isinstance(s, WrenchSample)]
    assert len(samples) == 2 * len(sequences)  # raw and filtered: no calibration
    assert [s.sensor_seq for s in samples] == [q for q in sequences for _ in range(2)]
    assert [s.seq for s in samples] == [0, 0, 1, 1, 2, 2]
