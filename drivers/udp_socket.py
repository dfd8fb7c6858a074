"""The receive side of the UDP drivers (Net F/T RDT, EGM): a buffer sized for a burst, and
the kernel's count of the datagrams it dropped because that buffer was full.

A datagram that arrives while the socket's receive buffer is full is dropped by the kernel
before any driver code sees it: no sequence gap reveals it when it was the last of a burst,
nor when the device's counter is not checked. Linux counts those drops per socket
(``sk_drops``) and, with ``SO_RXQ_OVFL`` set, attaches the count so far to each datagram
it delivers, as ancillary data of ``recvmsg``. :class:`KernelDrops` keeps the newest
count across the sockets of a driver's reconnects.

The count rides on a datagram that is delivered: drops after the last one are counted once
the next arrives.
"""

from __future__ import annotations

import contextlib
import socket
import struct
from typing import Any

from ftbridge.errors import ConfigError

#: ``<asm-generic/socket.h>``: SO_RXQ_OVFL (Python's socket module may not define it).
SO_RXQ_OVFL: int = getattr(socket, "SO_RXQ_OVFL", 40)
#: The ancillary data of one datagram: the drop counter, a native ``__u32``.
_DROPS = struct.Struct("=I")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_DROPS.size)
#: The default receive buffer of the UDP drivers: 4 MiB holds over a second of RDT at
#: 7000 Hz (36-byte records, about 600 bytes of kernel accounting each on Linux) and of EGM
#: at 250 Hz; Linux grants at most ``net.core.rmem_max`` (see :func:`configure_receive`).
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
    # not on every system: without it the drops go uncounted there, the stream still works
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    granted: int = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    return granted


def receive_into(
    sock: socket.socket, buffer: bytearray | memoryview, drops: KernelDrops
) -> tuple[int, Any]:
    """One datagram into ``buffer``; the kernel's drop count into ``drops``.

    Returns
    -------
    tuple
        The datagram's size and its sender's address.

    Raises
    ------
    BlockingIOError
        On a non-blocking socket with nothing to read.
    """
    size, ancillary, _, sender = sock.recvmsg_into([buffer], _ANCILLARY_BYTES)
    if ancillary:
        drops.update(ancillary)
    return size, sender


def check_receive_buffer(name: str, value: object) -> None:
    """Refuse a receive buffer size that is not an integer of at least 4096 bytes.

    Raises
    ------
    ConfigError
        Naming ``name`` (``"netft.receive_buffer_bytes"``).
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < 4096:
        raise ConfigError(f"{name} must be an integer >= 4096, got {value!r}")
