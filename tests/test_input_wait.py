"""One wait for several drivers read by one thread (daemon/runtime/input_wait.py), over real
sockets, and their reconnects, which run off that thread."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from ftbridge.daemon.runtime.input_wait import InputWait
from ftbridge.drivers.base import Decoded, DriverBase, DriverOptions

LOOPBACK = "127.0.0.1"


class DatagramDriver(DriverBase[bytes, bytes]):
    """A pollable driver of raw UDP datagrams on a loopback port the OS chooses."""

    pollable = True

    def __init__(self, options: DriverOptions | None = None) -> None:
        super().__init__("datagrams", options=options or DriverOptions(silence_timeout_s=60.0))
        self.sock: socket.socket | None = None
        self.sequence = 0

    @property
    def address(self) -> tuple[str, int]:
        assert self.sock is not None
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def _transport_fileno(self) -> int | None:
        return None if self.sock is None else self.sock.fileno()

    def _restart(self) -> None:
        """A reconnect: a new socket opened before the old one closes, so that its
        descriptor is another number (a wait still on the old one would never wake)."""
        old = self.sock
        self._open_transport()
        assert old is not None
        old.close()

    def _open_transport(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((LOOPBACK, 0))
        sock.setblocking(False)
        self.sock = sock

    def _read_raw(self, timeout_s: float) -> bytes | None:
        assert self.sock is not None
        try:
            return self.sock.recv(2048)
        except BlockingIOError:
            return None

    def _decode(self, raw: bytes) -> list[Decoded[bytes]]:
        self.sequence += 1
        return [Decoded(self.sequence, raw)]

    def _close_transport(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class SilentDriver(DatagramDriver):
    pollable = False


@contextlib.contextmanager
def started(*drivers: DatagramDriver) -> Iterator[None]:
    """The drivers started without receive threads (pulled), closed afterwards."""
    for driver in drivers:
        driver.start(receive_thread=False)
    try:
        yield
    finally:
        for driver in drivers:
            driver.close()


@pytest.fixture
def drivers() -> Iterator[tuple[DatagramDriver, DatagramDriver]]:
    first, second = DatagramDriver(), DatagramDriver()
    with started(first, second):
        yield first, second


@pytest.fixture
def sender() -> Iterator[socket.socket]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        yield sock


def test_input_on_any_driver_ends_the_wait_and_is_read_by_its_driver(
    drivers: tuple[DatagramDriver, DatagramDriver], sender: socket.socket
) -> None:
    first, second = drivers
    wait = InputWait([first, second])
    assert wait.wait(0.01) == ()
    sender.sendto(b"pose", second.address)
    assert wait.wait(5.0) == (second,)  # only the driver with input is named
    assert first.drain() == []
    assert [s.payload for s in second.drain()] == [b"pose"]
    assert first.pulled
    assert second.pulled


def test_a_driver_without_input_is_named_once_per_its_poll_interval(
    sender: socket.socket,
) -> None:
    quiet = DatagramDriver(DriverOptions(silence_timeout_s=60.0, poll_interval_s=0.2))
    busy = DatagramDriver(DriverOptions(silence_timeout_s=60.0, poll_interval_s=60.0))
    with started(quiet, busy):
        wait = InputWait([quiet, busy])
        named: list[tuple[DriverBase[Any, Any], ...]] = []
        start = time.monotonic()
        while time.monotonic() - start < 0.5:  # the busy stream keeps waking the wait
            sender.sendto(b"ft", busy.address)
            named.append(wait.wait(5.0))
            busy.drain()
        assert all(busy in n for n in named)
        # the quiet one at 0.2 s and 0.4 s (once, if the machine stalled the loop), not on
        # every wake-up
        assert sum(quiet in n for n in named) in (1, 2)
        assert len(named) > 10
        # and a wait with nothing to read ends when the quiet one falls due
        assert wait.wait(5.0) == (quiet,)


def test_a_reopened_driver_is_waited_for_on_its_new_descriptor(sender: socket.socket) -> None:
    options = DriverOptions(silence_timeout_s=60.0, poll_interval_s=60.0)  # never due here
    first, second = DatagramDriver(options), DatagramDriver(options)
    with started(first, second):
        wait = InputWait([first, second])
        assert wait.wait(0.0) == ()
        old_descriptor = second.fileno()
        second._restart_stream()  # what a silent stream's read does (on this thread here)
        assert second.fileno() != old_descriptor
        assert wait.wait(0.05) == ()  # asleep on the new descriptor, not woken by the old
        sender.sendto(b"after the reconnect", second.address)
        assert wait.wait(5.0) == (second,)
        assert [s.payload for s in second.drain()] == [b"after the reconnect"]


def test_a_driver_without_a_descriptor_is_named_every_time_but_not_waited_on(
    sender: socket.socket,
) -> None:
    options = DriverOptions(silence_timeout_s=60.0, poll_interval_s=60.0)
    first = DatagramDriver(options)
    # reconnects after 0.5 s: the wait below sees it without a descriptor until then
    second = DatagramDriver(
        DriverOptions(silence_timeout_s=60.0, poll_interval_s=60.0, backoff_initial_s=0.5)
    )
    with started(first, second):
        wait = InputWait([first, second])
        assert wait.wait(0.0) == ()
        second._transport_failed(OSError("the device went away"))  # a failed read does this
        assert second.fileno() is None
        # named on every call, since reading it is what reconnects it; the wait sleeps on
        # the others meanwhile
        start = time.monotonic()
        assert wait.wait(0.2) == (second,)
        assert time.monotonic() - start >= 0.19
        sender.sendto(b"ft", first.address)
        assert wait.wait(5.0) == (first, second)
        assert first.drain() != []
        while second.fileno() is None:  # the reads reconnect it, on a thread of its own
            assert wait.wait(0.05) == (second,)
            second.drain()
        assert wait.wait(0.0) == ()
        sender.sendto(b"back", second.address)
        assert wait.wait(5.0) == (second,)


class BreaksOnRead(DatagramDriver):
    """A driver whose read raises what is not a transport error: its stream fails."""

    def _read_raw(self, timeout_s: float) -> bytes | None:
        raise ValueError("a bug in the driver")


def test_a_failed_driver_is_not_waited_on(sender: socket.socket) -> None:
    options = DriverOptions(silence_timeout_s=60.0, poll_interval_s=60.0)
    first, broken = DatagramDriver(options), BreaksOnRead(options)
    with started(first, broken):
        wait = InputWait([first, broken])
        sender.sendto(b"input it will never read", broken.address)
        assert wait.wait(5.0) == (broken,)
        assert broken.drain() == []
        assert broken.health().state == "failed"
        # its socket stays readable, unread: a wait on it would return at once, forever
        start = time.monotonic()
        assert wait.wait(0.2) == (broken,)  # named, as a driver without a descriptor
        assert time.monotonic() - start >= 0.19
        sender.sendto(b"ft", first.address)
        assert wait.wait(5.0) == (first, broken)


def test_a_driver_that_cannot_be_polled_is_refused() -> None:
    with pytest.raises(ValueError, match="SilentDriver cannot be waited for"):
        InputWait([SilentDriver()])


class SlowToReopen(DatagramDriver):
    """Fails once, then takes until ``release`` is set to reopen (a device whose connect and
    set-up wait for their timeouts)."""

    def __init__(self) -> None:
        super().__init__(
            DriverOptions(silence_timeout_s=60.0, poll_interval_s=60.0, backoff_initial_s=0.001)
        )
        self.fail_next = False
        self.opens = 0
        self.reopening = threading.Event()
        self.release = threading.Event()

    def _read_raw(self, timeout_s: float) -> bytes | None:
        if self.fail_next:
            self.fail_next = False
            raise OSError("the device went away")
        return super()._read_raw(timeout_s)

    def _open_transport(self) -> None:
        self.opens += 1
        if self.opens > 1:
            self.reopening.set()
            self.release.wait(30.0)
        super()._open_transport()


def test_a_reconnect_in_pull_mode_runs_off_the_reading_thread(sender: socket.socket) -> None:
    driver = SlowToReopen()
    driver.start(receive_thread=False)
    try:
        wait = InputWait([driver])  # before the failure: it follows the reconnect
        assert wait.wait(0.0) == ()
        driver.fail_next = True
        assert driver.drain() == []  # the failure: the transport is closed
        assert driver.health().state == "reconnecting"
        while not driver.reopening.is_set():  # the reopen starts on its own thread...
            driver.drain()
            driver.reopening.wait(0.01)
        assert driver.drain() == []  # ...and drain returns while it waits
        assert driver.fileno() is None  # nothing to wait on meanwhile
        driver.release.set()
        while driver.health().state == "reconnecting":  # the reopen, on its thread
            driver.release.wait(0.01)
        assert wait.wait(0.0) == (driver,)  # reopened, not yet taken back: no descriptor
        while driver.fileno() is None:
            driver.drain()  # takes the finished reconnect back
            driver.release.wait(0.01)
        assert wait.wait(0.05) == ()  # asleep on the new descriptor: no longer named
        sender.sendto(b"back", driver.address)
        assert wait.wait(5.0) == (driver,)
        assert [s.payload for s in driver.drain()] == [b"back"]
        assert driver.health().reconnects == 1
    finally:
        driver.release.set()
        driver.close()
