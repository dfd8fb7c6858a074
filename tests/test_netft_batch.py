"""A pulled Net F/T driver's batch read (``NetFtDriver.drain`` with the compiled core) against
the Python path it twins: the same samples and the same counters from the same datagrams.

The test plays the box's RDT port itself -- a UDP socket on loopback that the driver
connects to (the emulator serves the calibration over HTTP) -- so that it decides every
datagram: records in order, a gap, a duplicate, a late one, the counter's wrap, a buffered
datagram, malformed and truncated ones, a backlog larger than the queue, and a refused
port, which makes the driver reconnect.
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from ftbridge import sample_core
from ftbridge.drivers import udp_socket
from ftbridge.drivers.base import DriverHealth, DriverOptions, SequenceTracker, Stamped
from ftbridge.drivers.netft import _BUILDERS, NetFtConfig, NetFtDriver, NetFtReading
from ftbridge.drivers.netft_codec import (
    SEQUENCE_MODULUS,
    RdtRecord,
    encode_rdt_datagram,
)
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig

pytestmark = pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON)

LOOPBACK = "127.0.0.1"
STRIDE = 7  # the emulator's 7000 Hz internal rate over its 1000 Hz RDT rate
OPTIONS = DriverOptions(silence_timeout_s=5.0, backoff_initial_s=0.02, backoff_max_s=0.2)
CORES: tuple[sample_core.CoreName, ...] = ("python", "compiled")


class Zero:
    def wrench_at(self, t_s: float) -> tuple[np.ndarray[Any, Any], bool]:
        return np.zeros(6), False


@pytest.fixture
def emulator() -> Iterator[NetFtEmulator]:
    """The calibration's HTTP pages (the records come from the test's own socket)."""
    with NetFtEmulator(Zero(), NetFtEmulatorConfig(host=LOOPBACK)) as box:
        yield box


class Box:
    """The box's RDT port, played by the test: learns the driver's address from its start
    request and sends it whatever datagrams the test wants."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, port))
        self.client: Any = None

    @property
    def port(self) -> int:
        port: int = self.sock.getsockname()[1]
        return port

    def await_request(self) -> None:
        assert select.select([self.sock], [], [], 5.0)[0], "no start request within 5 s"
        _, self.client = self.sock.recvfrom(64)

    def send(self, datagrams: list[bytes]) -> None:
        for datagram in datagrams:
            self.sock.sendto(datagram, self.client)

    def close(self) -> None:
        self.sock.close()


def record(ft_sequence: int, rdt_sequence: int = 1, status: int = 0) -> RdtRecord:
    """A record whose counts follow from its sequence (so each one is told apart)."""
    counts = tuple(int((ft_sequence * (k + 3) + k * 1_000_003) % 2**31) - 2**30 for k in range(6))
    return RdtRecord(rdt_sequence, ft_sequence % SEQUENCE_MODULUS, status, counts)  # type: ignore[arg-type]


def one(ft_sequence: int) -> bytes:
    return encode_rdt_datagram([record(ft_sequence)])


def start(
    stack: ExitStack,
    emulator: NetFtEmulator,
    box: Box,
    core: sample_core.CoreName,
    options: DriverOptions = OPTIONS,
) -> NetFtDriver:
    config = NetFtConfig(
        host=LOOPBACK, rdt_port=box.port, http_port=emulator.http_address[1], options=options
    )
    with sample_core.using(core):
        driver = NetFtDriver(config)
    if core == "compiled":
        # else a batch read that quietly fell back to the receive step would pass as one
        stack.callback(_check_batches_taken, _count_batches(driver))
    driver.start(receive_thread=False)
    stack.callback(driver.close)
    box.await_request()
    return driver


def _count_batches(driver: NetFtDriver) -> list[int]:
    """Count the batches the driver hands over (the compiled read's path) in the list."""
    taken = [0]
    hand_over = driver._hand_over

    def counted(*args: Any) -> list[Stamped[NetFtReading]]:
        taken[0] += 1
        return hand_over(*args)

    driver._hand_over = counted  # type: ignore[method-assign,assignment]
    return taken


def _check_batches_taken(taken: list[int]) -> None:
    assert taken[0] > 0, "the compiled core's batch read never ran"


def drain_until(
    driver: NetFtDriver, done: Callable[[DriverHealth], bool], timeout_s: float = 5.0
) -> list[Stamped[NetFtReading]]:
    samples: list[Stamped[NetFtReading]] = []
    deadline = time.monotonic() + timeout_s
    while not done(driver.health()):
        assert time.monotonic() < deadline, driver.health()
        fd = driver.fileno()
        if fd is not None:
            select.select([fd], [], [], 0.05)
        else:
            time.sleep(0.01)
        samples += driver.drain()
    return samples


def seen(samples: list[Stamped[NetFtReading]]) -> list[tuple[Any, ...]]:
    """What a sample says, but its host stamp (the kernel's, of its own datagram)."""
    return [
        (s.sequence, s.device_time_ns, s.payload.record, s.payload.wrench.tobytes())
        for s in samples
    ]


def counters(health: DriverHealth) -> tuple[int, ...]:
    return (
        health.received,
        health.accepted,
        health.gaps,
        health.duplicates,
        health.reordered,
        health.resyncs,
        health.malformed,
        health.dropped,
        health.kernel_dropped,
    )


TOP = SEQUENCE_MODULUS - 3 * STRIDE  # the script wraps after three records


def run_script(driver: NetFtDriver, box: Box) -> list[Stamped[NetFtReading]]:
    """The first record alone (the sequence check's reference), then the script at once."""
    box.send([one(TOP - STRIDE)])
    samples = drain_until(driver, lambda h: h.received == 1)
    box.send(script())
    return samples + drain_until(driver, lambda h: h.received + h.malformed >= 18)


def script() -> list[bytes]:
    """Every case of the sequence check and the decode, in one stream."""
    top = TOP
    datagrams = [one(top + STRIDE * k) for k in range(6)]  # in order across the wrap
    last = (top + 5 * STRIDE) % SEQUENCE_MODULUS
    datagrams += [one(last + 3 * STRIDE)]  # a gap of two records
    datagrams += [one(last + 3 * STRIDE)]  # its duplicate
    datagrams += [one(last + STRIDE)]  # late: one of the two missing
    datagrams += [b"garbage", one(last + 4 * STRIDE)[:-1], b"\x00" * 37]  # malformed
    datagrams += [
        encode_rdt_datagram([record(last + (4 + k) * STRIDE) for k in range(3)])
    ]  # buffered: three records in one datagram
    datagrams += [one(last + 7 * STRIDE)]  # in order after it
    datagrams += [one(last + 7 * STRIDE + SEQUENCE_MODULUS // 4 + STRIDE)]  # a jump: resync
    return datagrams


@pytest.mark.parametrize("core", CORES)
def test_every_case_of_the_stream_is_counted(
    emulator: NetFtEmulator, core: sample_core.CoreName
) -> None:
    with ExitStack() as stack:
        box = Box()
        stack.callback(box.close)
        driver = start(stack, emulator, box, core)
        sent_ns = time.monotonic_ns()
        samples = run_script(driver, box)
        read_ns = time.monotonic_ns()
        health = driver.health()
    stamps = [s.host_ns for s in samples]
    assert stamps == sorted(stamps)
    assert sent_ns - 50_000 <= stamps[0]
    assert stamps[-1] <= read_ns + 50_000
    # received, accepted, gaps, duplicates, reordered, resyncs, malformed, dropped, kernel
    assert counters(health) == (15, 13, 2, 1, 1, 1, 3, 0, 0)
    assert health.last_sample_age_s is not None
    assert health.rate_hz > 0
    # t_device = unwrapped counter / 7000 Hz, the first number its own unwrapped value
    unwrapped = [TOP + STRIDE * k for k in range(-1, 6)] + [TOP + STRIDE * k for k in range(8, 12)]
    assert [s.device_time_ns for s in samples[:11]] == [u * 10**9 // 7000 for u in unwrapped]


def test_both_cores_give_the_same_samples_from_the_same_datagrams(
    emulator: NetFtEmulator,
) -> None:
    got = {}
    for core in CORES:
        with ExitStack() as stack:
            box = Box()
            stack.callback(box.close)
            driver = start(stack, emulator, box, core)
            samples = run_script(driver, box)
            got[core] = (seen(samples), counters(driver.health()))
    assert got["compiled"] == got["python"]
    assert [s[0] for s in got["python"][0]][:4] == [TOP + STRIDE * k for k in range(-1, 3)]


def test_a_backlog_larger_than_the_queue_keeps_the_newest_with_either_core(
    emulator: NetFtEmulator,
) -> None:
    options = replace(OPTIONS, queue_size=4, drain_batch=64)
    got = {}
    for core in CORES:
        with ExitStack() as stack:
            box = Box()
            stack.callback(box.close)
            driver = start(stack, emulator, box, core, options)
            box.send([one(1000 + STRIDE * k) for k in range(10)])
            # every datagram is queued on loopback by the time sendto returns
            samples = driver.drain()
            health = driver.health()
            got[core] = (seen(samples), counters(health), health.queued)
    assert got["compiled"] == got["python"]
    sequences = [s[0] for s in got["python"][0]]
    assert sequences == [1000 + STRIDE * k for k in range(6, 10)]
    assert got["python"][1] == (10, 10, 0, 0, 0, 0, 0, 6, 0)


def test_a_batch_stops_at_drain_batch_and_the_next_drain_reads_on(
    emulator: NetFtEmulator,
) -> None:
    options = replace(OPTIONS, drain_batch=3)
    for core in CORES:
        with ExitStack() as stack:
            box = Box()
            stack.callback(box.close)
            driver = start(stack, emulator, box, core, options)
            box.send([one(STRIDE * k) for k in range(8)])
            sizes = [len(driver.drain()) for _ in range(4)]
            assert sizes == [3, 3, 2, 0], core
            assert driver.health().gaps == 0


@pytest.mark.parametrize("core", CORES)
def test_a_refused_port_makes_either_core_reconnect(
    emulator: NetFtEmulator, core: sample_core.CoreName
) -> None:
    with ExitStack() as stack:
        box = Box()
        port = box.port
        driver = start(stack, emulator, box, core)
        box.send([one(STRIDE * k) for k in range(3)])
        assert len(drain_until(driver, lambda h: h.accepted >= 3)) == 3
        box.close()
        driver.bias()  # a request to a closed port: the kernel answers "refused"
        drain_until(driver, lambda h: h.state == "reconnecting" or h.reconnects > 0)
        assert "ConnectionRefusedError" in str(driver.health().last_error), core
        back = Box(port)  # the box is back
        stack.callback(back.close)
        # the driver reopens (with backoff) until its start request is heard
        drain_until(driver, lambda h: bool(select.select([back.sock], [], [], 0)[0]))
        back.await_request()
        drain_until(driver, lambda h: h.reconnects >= 1 and h.state == "streaming")
        back.send([one(STRIDE * (k + 100)) for k in range(3)])
        samples = drain_until(driver, lambda h: h.accepted >= 6)
        assert [s.sequence for s in samples] == [STRIDE * (k + 100) for k in range(3)]


# --- the compiled read itself -----------------------------------------------------------


def _batch() -> Any:
    with sample_core.using("compiled"):
        core = sample_core.compiled()
    assert core is not None
    return udp_socket.compiled_receive_batch(core)


SCALE = np.array([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])


@pytest.fixture
def udp_pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    """A receiving socket as the UDP drivers configure it (the smallest buffer they take)
    and a sender connected to it, on loopback."""
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as receiver,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender,
    ):
        udp_socket.configure_receive(receiver, 4096)
        receiver.bind((LOOPBACK, 0))
        receiver.setblocking(False)
        sender.connect(receiver.getsockname())
        yield receiver, sender


def test_the_batch_decodes_as_the_reference_and_keeps_other_datagrams_raw(
    udp_pair: tuple[socket.socket, socket.socket],
) -> None:
    receiver, sender = udp_pair
    batch = _batch()
    buffer = bytearray(65536)
    drops = udp_socket.KernelDrops()
    tracker = SequenceTracker(SEQUENCE_MODULUS)  # no reference yet: nothing is in order
    args = (buffer, drops, SCALE, _BUILDERS, tracker, None)
    assert batch(receiver.fileno(), *args, 0, 64) == ([], None, 0, 0)  # nothing waiting
    assert batch(receiver.fileno(), buffer, drops, [1.0] * 5, *args[3:], 0, 64) is None
    rng = np.random.default_rng(3)
    datagrams = [one(int(q)) for q in rng.integers(0, 2**32, 5)] + [b"x" * 35, b"y" * 72]
    sent_ns = time.monotonic_ns()
    for datagram in datagrams:
        sender.send(datagram)
    select.select([receiver], [], [], 5.0)
    items, error, in_order, newest = batch(receiver.fileno(), *args, 0, 64)
    read_ns = time.monotonic_ns()
    assert error is None
    assert in_order == 0
    assert newest == items[-1][0]
    assert len(items) == len(datagrams)
    for (host_ns, sequence, payload), datagram in zip(items, datagrams, strict=True):
        assert sent_ns - 50_000 <= host_ns <= read_ns + 50_000
        if len(datagram) != 36:
            assert sequence is None
            assert payload == datagram
            continue
        (expected,) = struct.iter_unpack(">IIIiiiiii", datagram)
        rdt_sequence, ft_sequence, status, *counts = expected
        assert payload.record == RdtRecord(rdt_sequence, ft_sequence, status, tuple(counts))
        assert sequence == expected[1]
        reference = np.array(expected[3:], dtype=np.float64) * SCALE
        assert payload.wrench.tobytes() == reference.tobytes()
    stamps = [item[0] for item in items]
    assert stamps == sorted(stamps)
    # never before the newest stamp given so far
    sender.send(one(1))
    select.select([receiver], [], [], 5.0)
    later = read_ns + 10**9
    (item,), *_ = batch(receiver.fileno(), *args, later, 64)
    assert item[0] == later


def test_the_kernels_drops_are_counted_as_by_the_reference(
    udp_pair: tuple[socket.socket, socket.socket],
) -> None:
    receiver, sender = udp_pair
    batch = _batch()
    buffer = bytearray(65536)
    drops = udp_socket.KernelDrops()
    args = (buffer, drops, SCALE, _BUILDERS, SequenceTracker(SEQUENCE_MODULUS), None, 0)
    for k in range(400):  # a burst into a buffer of a few datagrams
        sender.send(one(k))
    items, *_ = batch(receiver.fileno(), *args, 1000)
    assert 0 < len(items) < 400
    sender.send(b"after")  # the count rides on the next datagram delivered
    select.select([receiver], [], [], 5.0)
    (last,), *_ = batch(receiver.fileno(), *args, 1000)
    assert last[2] == b"after"
    assert drops.total == 400 - len(items)


def test_a_wall_clock_step_refuses_the_stamp_as_the_reference(
    udp_pair: tuple[socket.socket, socket.socket],
) -> None:
    receiver, sender = udp_pair
    batch = _batch()
    watch = udp_socket._WALL_CLOCK  # the process's: put back as found afterwards
    offset, steps = watch._offset_ns, watch.steps
    try:
        watch._offset_ns = (offset or 0) + 2 * 10**9  # as if the clock stepped
        sender.send(one(5))
        select.select([receiver], [], [], 5.0)
        before_ns = time.monotonic_ns()
        (item,), *_ = batch(
            receiver.fileno(),
            bytearray(65536),
            udp_socket.KernelDrops(),
            SCALE,
            _BUILDERS,
            SequenceTracker(SEQUENCE_MODULUS),
            None,
            0,
            64,
        )
        assert item[0] >= before_ns  # stamped when read, not by the kernel
        assert watch.steps == steps + 1
    finally:
        watch._offset_ns, watch.steps = offset, steps


def test_a_closed_socket_is_an_error_returned_not_raised() -> None:
    batch = _batch()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.close()
    items, error, _, _ = batch(
        sock.fileno(),
        bytearray(64),
        udp_socket.KernelDrops(),
        SCALE,
        _BUILDERS,
        SequenceTracker(SEQUENCE_MODULUS),
        None,
        0,
        64,
    )
    assert items == []
    assert isinstance(error, OSError)
    assert error.errno == errno.EBADF


def test_the_records_in_order_are_taken_as_the_tracker_takes_them(
    udp_pair: tuple[socket.socket, socket.socket],
) -> None:
    receiver, sender = udp_pair
    batch = _batch()
    compiled, python = (
        SequenceTracker(SEQUENCE_MODULUS, stride=3),
        SequenceTracker(SEQUENCE_MODULUS, stride=3),
    )
    first = SEQUENCE_MODULUS - 6
    for tracker in (compiled, python):
        tracker.accept(first)
    # in order across the wrap, then a gap: the gap and what follows are left to Python
    sequences = [(first + 3 * k) % SEQUENCE_MODULUS for k in range(1, 6)] + [30, 33]
    for q in sequences:
        sender.send(one(q))
    select.select([receiver], [], [], 5.0)
    buffer, drops = bytearray(65536), udp_socket.KernelDrops()
    items, error, in_order, _ = batch(
        receiver.fileno(), buffer, drops, SCALE, _BUILDERS, compiled, 7000, 0, 64
    )
    assert error is None
    assert in_order == 5
    assert len(items) == 7
    unwrapped = [python.accept(q) for q in sequences[:5]]
    for sample, q, u in zip(items[:5], sequences, unwrapped, strict=False):
        assert isinstance(sample, Stamped)
        assert u is not None
        assert (sample.sequence, sample.device_time_ns) == (q, u * 10**9 // 7000)
        assert sample.payload.record == record(q)
    assert [item[1] for item in items[5:]] == [30, 33]
    assert vars(compiled) == vars(python)
