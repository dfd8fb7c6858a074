"""The UDP drivers count what the kernel drops: nothing sent vanishes uncounted.

A driver that is not reading (started without a receive thread, and not asked) lets a
tiny receive buffer overflow under a burst from a sender on 127.0.0.1; once it reads
again, every datagram sent is either received or in ``health().kernel_dropped``. The
kernel tells the count with the next datagram it delivers, so a few more follow the burst,
read one by one.
"""

from __future__ import annotations

import socket
import struct
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from typing import Any

import numpy as np
import pytest

from ftbridge.drivers import udp_socket
from ftbridge.drivers.base import DriverBase, DriverOptions
from ftbridge.drivers.egm import EgmConfig, EgmDriver
from ftbridge.drivers.egm_codec import (
    CartesianPose,
    EgmRobotMessage,
    MeasuredForceLayout,
    encode_robot,
)
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.drivers.netft_codec import RdtRecord, encode_rdt_datagram
from ftbridge.drivers.udp_socket import (
    SO_RXQ_OVFL,
    SO_TIMESTAMPNS,
    KernelDrops,
    WallClockWatch,
    configure_receive,
)
from ftbridge.errors import ConfigError
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig

LOOPBACK = "127.0.0.1"
NS = 1_000_000_000
#: The smallest buffer the drivers accept; Linux grants twice that, a few datagrams.
TINY_BUFFER = 4096
BURST = 400
AFTER = 5
#: Long silence and poll timeouts: the paused driver must not restart or reopen meanwhile.
PATIENT = DriverOptions(silence_timeout_s=30.0)


class ConstantSource:
    def wrench_at(self, t_s: float) -> tuple[Any, bool]:
        return np.zeros(6), False


def rdt_datagram(sequence: int) -> bytes:
    return encode_rdt_datagram([RdtRecord(sequence, sequence, 0, (0, 0, 0, 0, 0, 0))])


def egm_datagram(sequence: int) -> bytes:
    message = EgmRobotMessage(
        seqno=sequence, tm_ms=4 * sequence, flange_pose=CartesianPose((0.5, 0.0, 0.4), (1, 0, 0, 0))
    )
    return encode_robot(message, MeasuredForceLayout.FC_ACTIVE)


def netft_case(stack: ExitStack) -> tuple[DriverBase[Any, Any], Callable[[bytes], None]]:
    """A Net F/T driver whose RDT 'box' is a plain socket of the test (the emulator serves
    only the calibration pages); sends go from that socket to the driver."""
    emulator = stack.enter_context(
        NetFtEmulator(ConstantSource(), NetFtEmulatorConfig(host=LOOPBACK))
    )
    box = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
    box.bind((LOOPBACK, 0))
    box.settimeout(10.0)
    driver = NetFtDriver(
        NetFtConfig(
            LOOPBACK,
            rdt_port=box.getsockname()[1],
            http_port=emulator.http_address[1],
            tcp_port=emulator.tcp_address[1],
            receive_buffer_bytes=TINY_BUFFER,
            options=PATIENT,
        )
    )
    stack.enter_context(driver.start(receive_thread=False))
    _, address = box.recvfrom(64)  # the driver's start request: where it listens

    def send(datagram: bytes) -> None:
        box.sendto(datagram, address)

    return driver, send


def egm_case(stack: ExitStack) -> tuple[DriverBase[Any, Any], Callable[[bytes], None]]:
    """An EGM driver and a 'controller' socket of the test on loopback."""
    driver = EgmDriver(
        EgmConfig(
            host=LOOPBACK,
            port=0,
            controller_host=LOOPBACK,
            receive_buffer_bytes=TINY_BUFFER,
            options=PATIENT,
        )
    )
    stack.enter_context(driver.start(receive_thread=False))
    controller = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
    controller.bind((LOOPBACK, 0))

    def send(datagram: bytes) -> None:
        controller.sendto(datagram, driver.address)

    return driver, send


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as resources:
        yield resources


@pytest.mark.parametrize(
    ("case", "datagram"),
    [(netft_case, rdt_datagram), (egm_case, egm_datagram)],
    ids=["netft", "egm"],
)
def test_every_datagram_sent_is_received_or_counted_as_dropped_by_the_kernel(
    stack: ExitStack,
    case: Callable[[ExitStack], tuple[DriverBase[Any, Any], Callable[[bytes], None]]],
    datagram: Callable[[int], bytes],
) -> None:
    driver, send = case(stack)
    for sequence in range(1, BURST + 1):  # nobody reads: the tiny buffer overflows
        send(datagram(sequence))
    received = len(driver.drain())
    while driver.recv(timeout_s=0.2) is not None:
        received += 1
    for sequence in range(BURST + 1, BURST + AFTER + 1):
        send(datagram(sequence))
        assert driver.recv(timeout_s=5.0) is not None, sequence
        received += 1
    health = driver.health()
    assert health.received == received
    assert health.malformed == 0
    assert 0 < health.kernel_dropped < BURST
    assert health.received + health.kernel_dropped == BURST + AFTER


def test_the_drop_count_is_carried_over_a_reopen() -> None:
    drops = KernelDrops()
    drops.update([(socket.SOL_SOCKET, SO_RXQ_OVFL, (7).to_bytes(4, "little"))])
    drops.new_socket()
    assert drops.total == 7
    drops.update([(socket.SOL_SOCKET, SO_RXQ_OVFL, (3).to_bytes(4, "little"))])
    drops.update([(socket.SOL_SOCKET, SO_RXQ_OVFL + 1, (99).to_bytes(4, "little"))])  # not it
    assert drops.total == 10


def test_the_receive_buffer_is_sized_as_asked_within_the_kernels_cap() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        granted = configure_receive(sock, 65536)
        assert granted >= 65536  # Linux doubles the request for its bookkeeping
        assert sock.getsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL) == 1


@pytest.mark.parametrize("size", [0, 4095, 1.5, True, "4096"])
def test_a_receive_buffer_below_a_page_is_refused(size: object) -> None:
    with pytest.raises(ConfigError, match="receive_buffer_bytes"):
        EgmConfig(receive_buffer_bytes=size)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("case", "datagram"),
    [(netft_case, rdt_datagram), (egm_case, egm_datagram)],
    ids=["netft", "egm"],
)
def test_datagrams_read_late_keep_the_time_they_arrived(
    stack: ExitStack,
    case: Callable[[ExitStack], tuple[DriverBase[Any, Any], Callable[[bytes], None]]],
    datagram: Callable[[int], bytes],
) -> None:
    """Datagrams sent 20 ms apart and read together half a second later: each sample is
    stamped with when it reached the host (the kernel's stamp), not with the one time the
    driver read them, so a backlog keeps its true spacing. (Six: the cases' tiny receive
    buffer holds about eight.)"""
    driver, send = case(stack)
    # Linux turns arrival stamping on for the whole host shortly after the first socket asks
    # (a deferred static key): a datagram in that moment is stamped when read. One goes first.
    send(datagram(1))
    time.sleep(0.05)
    assert [s.sequence for s in driver.drain()] == [1]
    sent_ns: list[int] = []
    for k in range(2, 8):
        sent_ns.append(time.monotonic_ns())
        send(datagram(k))
        time.sleep(0.02)
    time.sleep(0.5)  # the driver is behind: nothing is read yet
    read_ns = time.monotonic_ns()
    samples = driver.drain()
    assert [s.sequence for s in samples] == list(range(2, 8))
    stamps = np.array([s.host_ns for s in samples])
    # each arrived after it was sent and long before it was read, 20 ms or more apart
    assert np.all(stamps >= np.array(sent_ns))
    assert np.all(stamps < read_ns - 400_000_000)
    assert np.all(np.diff(stamps) >= 19_000_000)


def test_a_stamp_moved_by_a_wall_clock_step_is_not_used() -> None:
    """A wall-clock step between a datagram's arrival and its read would move the kernel's
    stamp: the read that sees the offset between the clocks move uses no stamp, and a stamp
    later than its read or older than any backlog is dropped; the read time stands in."""
    real0, mono0 = 1_700_000_000 * NS, 5_000 * NS
    offset = real0 - mono0

    def stamped(real_ns: int) -> list[tuple[int, int, bytes]]:
        return [(socket.SOL_SOCKET, SO_TIMESTAMPNS, struct.pack("@ll", *divmod(real_ns, NS)))]

    watch = WallClockWatch()
    # arrived 3 ms before the read, on a steady wall clock
    assert watch.arrival_ns(stamped(real0 - 3_000_000), real0, mono0) == mono0 - 3_000_000
    mono1 = mono0 + 10_000_000
    assert watch.arrival_ns(stamped(offset + mono1 - 1_000), offset + mono1, mono1) == mono1 - 1_000
    # the wall clock steps 2 s forward between an arrival and its read: no stamp
    mono2 = mono1 + 10_000_000
    stepped = offset + 2 * NS
    assert watch.arrival_ns(stamped(offset + mono2 - 5_000_000), stepped + mono2, mono2) is None
    assert watch.steps == 1
    # after the step, stamps taken after it are used again
    mono3 = mono2 + 10_000_000
    assert (
        watch.arrival_ns(stamped(stepped + mono3 - 2_000), stepped + mono3, mono3) == mono3 - 2_000
    )
    # a stamp after its read (a step back in between), one older than any backlog
    mono4 = mono3 + 10_000_000
    now4 = stepped + mono4
    assert watch.arrival_ns(stamped(now4 + NS), now4, mono4) is None
    assert watch.arrival_ns(stamped(now4 - 20 * NS), now4, mono4 + 1) is None


def test_host_stamps_never_go_back_when_a_stamp_is_missing(stack: ExitStack) -> None:
    """A datagram without a usable kernel stamp is stamped when read, which is later than
    the arrival of the datagrams queued behind it: theirs are raised to it, so a stream's
    host stamps never go back (each stays an upper bound of its arrival)."""
    driver, send = egm_case(stack)
    assert isinstance(driver, EgmDriver)
    send(egm_datagram(1))
    time.sleep(0.05)  # the host's stamping is on (see above)
    driver.drain()
    for k in range(2, 6):
        send(egm_datagram(k))
        time.sleep(0.01)
    time.sleep(0.2)
    # the first of the backlog comes without a stamp, as across a wall-clock step
    real_receive = udp_socket.receive_into
    calls = 0

    def first_unstamped(*args: Any) -> udp_socket.Received:
        nonlocal calls
        calls += 1
        received = real_receive(*args)
        return received._replace(arrival_ns=None) if calls == 1 else received

    egm_module = sys.modules[EgmDriver.__module__]
    stack.callback(setattr, egm_module, "receive_into", real_receive)
    egm_module.receive_into = first_unstamped  # type: ignore[attr-defined]
    read_ns = time.monotonic_ns()
    samples = driver.drain()
    stamps = [s.host_ns for s in samples]
    assert [s.sequence for s in samples] == [2, 3, 4, 5]
    assert stamps[0] >= read_ns  # stamped when read
    assert stamps == sorted(stamps)  # the others raised to it, not before it
