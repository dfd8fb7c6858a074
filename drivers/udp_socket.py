"""The receive side of the UDP drivers (Net F/T RDT, EGM): a buffer sized for a burst, the
kernel's count of the datagrams it dropped because that buffer was full, and the time each
datagram reached the host.

A datagram that arrives while the socket's receive buffer is full is dropped by the kernel
before any driver code sees it: no sequence gap reveals it when it was the last of a burst,
nor when the device's counter is not checked. Linux counts those drops per socket
(``sk_drops``) and, with ``SO_RXQ_OVFL`` set, attaches the count so far to each datagram
it delivers, as ancillary data of ``recvmsg``. :class:`KernelDrops` keeps the newest
count across the sockets of a driver's reconnects.

The count rides on a datagram that is delivered: drops after the last one are counted once
the next arrives.

Arrival times: a datagram read late (the driver's thread was not scheduled, the host was
behind) was still received by the kernel when it arrived, and with ``SO_TIMESTAMPNS`` the
kernel attaches that time (``CLOCK_REALTIME``, as a ``struct timespec``) to it. It is moved
onto the monotonic clock with the offset between the two clocks read at the same moment::

    arrival_mono = arrival_real - (now_real - now_mono)

so a burst of backlog keeps the times its datagrams arrived at, not the one time it was read
(the clock models of :mod:`ftbridge.daemon.runtime.clock` then see the network's jitter, not the
host's). A wall-clock step between the arrival and the read would move the stamp by the
step: reads while the offset moves (:class:`WallClockWatch`), and stamps that come out
later than the read or more than ``MAX_ARRIVAL_AGE_NS`` before it, are not used (the read
time is, as without time stamps).
"""

from __future__ import annotations

import contextlib
import functools
import socket
import struct
import time
from collections.abc import Callable
from typing import Any, NamedTuple

from ftbridge.errors import ConfigError

#: ``<asm-generic/socket.h>``: SO_RXQ_OVFL (Python's socket module may not define it).
SO_RXQ_OVFL: int = getattr(socket, "SO_RXQ_OVFL", 40)
#: The ancillary data of one datagram: the drop counter, a native ``__u32``.
_DROPS = struct.Struct("=I")
#: ``<asm-generic/socket.h>``: SO_TIMESTAMPNS (SO_TIMESTAMPNS_OLD), whose control message
#: (SCM_TIMESTAMPNS, the same number) carries a native ``struct timespec``.
SO_TIMESTAMPNS: int = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_DROPS.size) + socket.CMSG_SPACE(_TIMESPEC.size)
#: A kernel stamp this much older than its read is taken for a wall-clock step (ns); no
#: datagram waits that long in a buffer sized for a burst.
MAX_ARRIVAL_AGE_NS = 10_000_000_000
_NS_PER_S = 1_000_000_000
#: The default receive buffer of the UDP drivers. Asked for 4 MiB, Linux 6.18 granted 8 MiB
#: (``net.core.rmem_max`` 4 MiB, doubled) and held 10 082 loopback datagrams of 36 or 150
#: bytes (about 830 bytes of kernel accounting each): 1.4 s of RDT at 7000 Hz, 10 s at
#: 1000 Hz, 40 s of EGM at 250 Hz (measured by filling an unread socket on this machine).
DEFAULT_RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


class KernelDrops:
    """Datagrams the kernel dropped on a driver's receive sockets, over every reopen.

    The kernel's counter belongs to one socket and starts at 0 with it; what the sockets
    before the current one dropped is carried in ``_earlier``.
    """

    def __init__(self) -> None:
        self._earlier = 0
        self._current = 0

    @property
    def total(self) -> int:
        """Datagrams dropped so far (as told by the newest datagram of each socket)."""
        return self._earlier + self._current

    def new_socket(self) -> None:
        """A new socket starts its own count."""
        self._earlier += self._current
        self._current = 0

    def update(self, ancillary: list[tuple[int, int, bytes]]) -> None:
        """Take the count from one datagram's ancillary data (absent while it is 0)."""
        for level, kind, data in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(data) >= _DROPS.size:
                self._current = _DROPS.unpack_from(data)[0]


def configure_receive(sock: socket.socket, receive_buffer_bytes: int) -> int:
    """Ask for a receive buffer of ``receive_buffer_bytes`` and for the drop count.

    Returns
    -------
    int
        The ``SO_RCVBUF`` the kernel granted (Linux doubles the request for its own
        accounting and caps it at twice ``net.core.rmem_max``).
    """
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
    # not on every system: without them the drops go uncounted and datagrams are stamped
    # when read, the stream still works
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    granted: int = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    return granted


class Received(NamedTuple):
    """One datagram read by :func:`receive_into`."""

    size: int
    sender: Any
    #: When it reached the host (monotonic ns, from the kernel's stamp); None when the
    #: kernel gave no usable stamp.
    arrival_ns: int | None


def receive_into(
    sock: socket.socket, buffer: bytearray | memoryview, drops: KernelDrops
) -> Received:
    """One datagram into ``buffer``; the kernel's drop count into ``drops``.

    Returns
    -------
    Received
        The datagram's size, its sender's address and its arrival time.

    Raises
    ------
    BlockingIOError
        On a non-blocking socket with nothing to read.
    """
    size, ancillary, _, sender = sock.recvmsg_into([buffer], _ANCILLARY_BYTES)
    arrival_ns = None
    if ancillary:
        drops.update(ancillary)
        clocks = read_clocks()
        if clocks is not None:
            arrival_ns = _WALL_CLOCK.arrival_ns(ancillary, *clocks)
    return Received(size, sender, arrival_ns)


#: Longest the two clock reads of :func:`read_clocks` may be apart (ns).
_CLOCK_PAIR_NS = 50_000


def read_clocks(tries: int = 3) -> tuple[int, int] | None:
    """``(real, mono)`` read at one moment, within ``_CLOCK_PAIR_NS``: the monotonic clock
    is read before and after the wall clock, and the pair is kept only when the thread was
    not held up between them (on a busy host it may be, for milliseconds, which would look
    like a wall-clock step); None when no try succeeds."""
    for _ in range(tries):
        before = time.monotonic_ns()
        real = time.time_ns()
        after = time.monotonic_ns()
        if after - before <= _CLOCK_PAIR_NS:
            # mono = the middle of the bracket
            return real, (before + after) // 2
    return None


class WallClockWatch:
    """Moves kernel stamps (``CLOCK_REALTIME``) onto the monotonic clock, and refuses them
    around a step of the wall clock.

    The offset ``real - mono`` moves only when the wall clock is stepped (or slewed, by
    microseconds a second). A datagram that arrived before a step and is read after it
    would be moved by the step, so while the offset read now differs from the one read last
    by more than ``STEP_NS`` no stamp is used: those datagrams are stamped when read. One
    watch serves the process (the wall clock is the host's).
    """

    #: A change of the offset between two reads taken for a step (ns).
    STEP_NS = 1_000_000

    def __init__(self) -> None:
        self._offset_ns: int | None = None
        self.steps = 0

    def arrival_ns(
        self, ancillary: list[tuple[int, int, bytes]], now_real_ns: int, now_mono_ns: int
    ) -> int | None:
        """The kernel's receive stamp in ``ancillary`` on the monotonic clock, if there is
        a plausible one (read at ``now_real_ns`` / ``now_mono_ns``)."""
        offset = now_real_ns - now_mono_ns
        last, self._offset_ns = self._offset_ns, offset
        if last is not None and abs(offset - last) > self.STEP_NS:
            self.steps += 1
            return None
        for level, kind, data in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                if len(data) < _TIMESPEC.size:
                    return None
                seconds, nanoseconds = _TIMESPEC.unpack_from(data)
                # arrival_mono = arrival_real - (now_real - now_mono)
                arrival: int = seconds * _NS_PER_S + nanoseconds - offset
                if 0 <= now_mono_ns - arrival <= MAX_ARRIVAL_AGE_NS:
                    return arrival
                return None
        return None


_WALL_CLOCK = WallClockWatch()


def compiled_receive(
    core: Any,
) -> Callable[[int, bytearray, KernelDrops], tuple[int, int | None] | None]:
    """:func:`receive_into` by the compiled core (``core``, :mod:`ftbridge.sample_core`) on a
    socket's descriptor: ``(size, arrival_ns)``, or None when nothing is waiting (no
    exception); the same drop count, clock pair and wall-clock watch (this module's)."""
    return functools.partial(
        core.receive_datagram,
        _WALL_CLOCK,
        _CLOCK_PAIR_NS,
        WallClockWatch.STEP_NS,
        MAX_ARRIVAL_AGE_NS,
    )


def compiled_receive_batch(
    core: Any,
) -> Callable[..., tuple[list[Any], OSError | None, int, int] | None]:
    """Every pending datagram by the compiled core (``core.rdt_receive_batch``), each read as
    :func:`receive_into` reads one: the same drop count, clock pair and wall-clock watch
    (this module's); the caller passes the rest (``fd, buffer, drops, si_per_count,
    builders, tracker, counter_rate_hz, last_stamp_ns, limit``)."""
    return functools.partial(
        core.rdt_receive_batch,
        _WALL_CLOCK,
        _CLOCK_PAIR_NS,
        WallClockWatch.STEP_NS,
        MAX_ARRIVAL_AGE_NS,
    )


def check_receive_buffer(name: str, value: object) -> None:
    """Refuse a receive buffer size that is not an integer of at least 4096 bytes.

    Raises
    ------
    ConfigError
        Naming ``name`` (``"netft.receive_buffer_bytes"``).
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < 4096:
        raise ConfigError(f"{name} must be an integer >= 4096, got {value!r}")
