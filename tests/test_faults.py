"""Datagram faults injected below the device, and what the drivers make of them.

:class:`~ftbridge.sim_devices.faults.DatagramFaults` sits in the emulators' send path: the
unit tests pin its behaviour; the cross-process tests run ``ftbridge sim --fault ...`` in
its own process and the production driver here, and set what the sim says it injected
against what the driver counted.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator

import pytest
from sim_process import SimLauncher, SimProcess, netft_records_lost

from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.sim_devices.faults import DatagramFaults, FaultRates, parse_fault_spec


def test_no_rates_change_nothing() -> None:
    faults = DatagramFaults(FaultRates(), seed=1)
    assert [faults.apply(bytes([k])) for k in range(100)] == [[bytes([k])] for k in range(100)]
    assert faults.counts().datagrams == 100


def test_each_fault_kind_does_what_it_says_and_is_counted() -> None:
    stream = [k.to_bytes(4, "big") for k in range(20_000)]
    rates = FaultRates(loss=0.02, duplicate=0.02, reorder=0.02, truncate=0.02)
    faults = DatagramFaults(rates, seed=7)
    wire = [out for d in stream for out in faults.apply(d)]
    counts = faults.counts()
    values = [int.from_bytes(w, "big") for w in wire if len(w) == 4]
    late = sum(1 for a, b in itertools.pairwise(values) if b < a)
    assert sum(1 for w in wire if len(w) < 4) == counts.truncate
    assert len(values) - len(set(values)) == counts.duplicate
    assert late == counts.reorder
    assert len(wire) == len(stream) - counts.loss + counts.duplicate
    for kind in ("loss", "duplicate", "reorder", "truncate"):
        assert 300 < getattr(counts, kind) < 500, kind  # 2 % of 20000, within noise


def test_corruption_flips_one_bit_of_the_datagram() -> None:
    stream = [bytes(8) for _ in range(5000)]
    faults = DatagramFaults(FaultRates(corrupt=0.05), seed=2)
    wire = [out for d in stream for out in faults.apply(d)]
    flipped = [sum(bin(b).count("1") for b in w) for w in wire]
    assert len(wire) == len(stream)
    assert set(flipped) == {0, 1}
    assert sum(flipped) == faults.counts().corrupt > 150


def test_the_same_seed_gives_the_same_faults() -> None:
    rates = FaultRates(loss=0.1, reorder=0.1, corrupt=0.1)
    runs = [DatagramFaults(rates, seed=3) for _ in range(2)]
    wires = [[out for k in range(500) for out in f.apply(k.to_bytes(2, "big"))] for f in runs]
    assert wires[0] == wires[1]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("tracker:loss=0.1", "STREAM one of netft, egm"),
        ("netft", "STREAM one of"),
        ("netft:lose=0.1", "'lose=0.1' is not KIND=P"),
        ("netft:loss=x", "loss='x' is not a number"),
        ("netft:loss=1.5", "loss must be a probability"),
        ("netft:loss=0.6,duplicate=0.6", "add up to 1.2"),
    ],
)
def test_bad_fault_specs_name_what_is_wrong(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_fault_spec(spec)


def test_a_fault_spec_parses_into_rates() -> None:
    assert parse_fault_spec("egm:loss=0.01,truncate=0.002") == (
        "egm",
        FaultRates(loss=0.01, truncate=0.002),
    )


@pytest.fixture
def start_sim() -> Iterator[Callable[..., SimProcess]]:
    launcher = SimLauncher()
    yield launcher.start
    launcher.close()


def stream_netft(sim: SimProcess, seconds: float) -> dict[str, int]:
    host, rdt_port = sim.address(r"netft rdt udp://([\d.]+):(\d+)")
    _, http_port = sim.address(r"http://([\d.]+):(\d+)")
    with NetFtDriver(NetFtConfig(host, rdt_port=rdt_port, http_port=http_port)) as driver:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            driver.drain()
            time.sleep(0.01)
        health = driver.health()
    return {
        "received": health.received,
        "accepted": health.accepted,
        "gaps": health.gaps,
        "duplicates": health.duplicates,
        "reordered": health.reordered,
        "malformed": health.malformed,
        "resyncs": health.resyncs,
    }


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_netft_faults_from_another_process_are_each_counted_by_the_driver(
    start_sim: Callable[..., SimProcess],
) -> None:
    sim = start_sim("--fault", "netft:loss=0.01,duplicate=0.01,reorder=0.01,truncate=0.01")
    seen = stream_netft(sim, 6.0)
    stats = sim.stop()
    injected = {k: int(v) for k, v in stats["faults-netft"].items()}
    lost_by_box = netft_records_lost(stats["netft"])  # a starved emulator loses records
    assert injected["datagrams"] > 5000
    assert seen["duplicates"] == injected["duplicate"]
    assert seen["malformed"] == injected["truncate"]
    # A datagram held back arrives right after its successor: late, dropped, counted.
    assert seen["reordered"] == injected["reorder"]
    # What never reached the consumer: lost, truncated, or overtaken; a loss right at the
    # start or end of the stream is invisible to a sequence counter (at most one each).
    expected_gaps = injected["loss"] + injected["truncate"] + injected["reorder"] + lost_by_box
    assert expected_gaps - 2 <= seen["gaps"] <= expected_gaps + 0.002 * seen["received"]
    assert seen["resyncs"] == 0


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_corrupted_netft_datagrams_never_stop_the_stream(
    start_sim: Callable[..., SimProcess],
) -> None:
    # RDT has no checksum: a flipped bit in a force value is undetectable (on a real link
    # the UDP checksum catches transmission errors); one in a sequence number shows as a
    # gap, a resync or a late record. The stream must go on whatever the bit.
    sim = start_sim("--fault", "netft:corrupt=0.02")
    seen = stream_netft(sim, 4.0)
    injected = {k: int(v) for k, v in sim.stop()["faults-netft"].items()}
    assert injected["corrupt"] > 40
    assert seen["accepted"] > 0.95 * injected["datagrams"]
    assert seen["resyncs"] <= injected["corrupt"]
