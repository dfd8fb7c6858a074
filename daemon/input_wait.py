"""One wait for every input stream the pipeline thread reads itself.

The daemon starts its drivers without receive threads when they are
:attr:`~ftbridge.drivers.base.DriverBase.pollable` (Net F/T RDT, emScon, EGM): the pipeline
thread then sleeps in a single ``poll`` on all their sockets and reads whichever turned
readable. A datagram is read by the thread that processes it, with no hand-off between
threads and no contention for the interpreter lock between a receive thread and the
pipeline (``bench/e2e_bench.py``; README, Performance).

A driver's descriptor changes when it reconnects and is gone while it waits to reconnect;
:meth:`InputWait.wait` follows that on every call (the pipeline also drains every driver
each turn, which is what reconnects it).
"""

from __future__ import annotations

import math
import select
from collections.abc import Sequence
from typing import Any

from ftbridge.drivers.base import DriverBase


class InputWait:
    """Sleep until one of ``drivers`` has input waiting, or a timeout.

    Parameters
    ----------
    drivers : sequence of DriverBase
        Pollable drivers started with ``receive_thread=False``.

    Raises
    ------
    ValueError
        If a driver is not pollable: its input could arrive without waking the wait.
    """

    def __init__(self, drivers: Sequence[DriverBase[Any, Any]]) -> None:
        for driver in drivers:
            if not driver.pollable:
                raise ValueError(f"{type(driver).__name__} cannot be waited for with poll")
        self._drivers = tuple(drivers)
        self._poll = select.poll()
        self._registered: tuple[int | None, ...] = ()

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s``; True when some driver has input to read."""
        descriptors = tuple(d.fileno() for d in self._drivers)
        if descriptors != self._registered:
            self._register(descriptors)
        # poll takes milliseconds: round up, so a short timeout still waits
        return bool(self._poll.poll(math.ceil(max(timeout_s, 0.0) * 1000)))

    def _register(self, descriptors: tuple[int | None, ...]) -> None:
        for fd in {fd for fd in self._registered if fd is not None}:
            self._poll.unregister(fd)
        for fd in {fd for fd in descriptors if fd is not None}:
            self._poll.register(fd, select.POLLIN)
        self._registered = descriptors
