"""One wait for every input stream the pipeline thread reads itself.

The daemon starts its drivers without receive threads when they are
:attr:`~ftbridge.drivers.base.DriverBase.pollable` (Net F/T RDT, emScon, EGM): the pipeline
thread then sleeps in a single ``poll`` on all their sockets and reads only the drivers
that :meth:`InputWait.wait` names. A datagram is read by the thread that processes it, with
no hand-off between threads and no contention for the interpreter lock between a receive
thread and the pipeline; and a driver with nothing waiting is not read at all -- an empty
non-blocking read costs an exception in Python, and the F/T stream wakes the thread four
times for every tracker record (``bench/e2e_bench.py``; README, Performance).

A driver's descriptor changes when it reconnects and is gone while it waits to reconnect;
:meth:`InputWait.wait` follows that on every call, and names a driver without a descriptor
every time, since reading it is what reconnects it. A driver with no input is still named
once per its ``poll_interval_s``, as its receive thread would wake: its read checks for
silence and restarts the stream.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Sequence
from typing import Any

from ftbridge.drivers.base import DriverBase


class InputWait:
    """Sleep until one of ``drivers`` has input waiting or is due for a read, or a timeout.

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
        self._filenos = tuple(d.fileno for d in self._drivers)
        self._poll = select.poll()
        self._registered: tuple[int | None, ...] = ()
        #: Every driver has a descriptor (none is named for the lack of one).
        self._complete = False
        self._index_of: dict[int, int] = {}
        self._service_ns = tuple(round(d.poll_interval_s * 1e9) for d in self._drivers)
        now_ns = time.monotonic_ns()
        self._due_ns = [now_ns + period for period in self._service_ns]
        self._first_due_ns = min(self._due_ns, default=now_ns)

    def wait(self, timeout_s: float) -> tuple[DriverBase[Any, Any], ...]:
        """Wait up to ``timeout_s``; the drivers to read now, in the order given.

        Those are the drivers with input waiting (or an error to report), the drivers
        without a descriptor, and those not named for their ``poll_interval_s``. The wait
        ends early when one falls due.
        """
        descriptors = tuple([fileno() for fileno in self._filenos])
        if descriptors != self._registered:
            self._register(descriptors)
        due = self._due_ns
        now_ns = time.monotonic_ns()
        wait_s = min(timeout_s, (self._first_due_ns - now_ns) / 1e9)
        # poll takes milliseconds: round up, so a short timeout still waits
        ready = self._poll.poll(math.ceil(wait_s * 1000) if wait_s > 0 else 0)
        now_ns = time.monotonic_ns()
        if len(ready) == 1 and self._complete and now_ns < self._first_due_ns:
            # the common case: one driver's input, none without a descriptor, none due
            index = self._index_of[ready[0][0]]
            due[index] = now_ns + self._service_ns[index]
            self._first_due_ns = min(due)
            return (self._drivers[index],)
        ready_fds = [fd for fd, _ in ready]
        named = []
        for index, fd in enumerate(descriptors):
            if fd is None or fd in ready_fds or now_ns >= due[index]:
                named.append(self._drivers[index])
                due[index] = now_ns + self._service_ns[index]
        self._first_due_ns = min(due, default=now_ns)
        return tuple(named)

    def _register(self, descriptors: tuple[int | None, ...]) -> None:
        for fd in {fd for fd in self._registered if fd is not None}:
            self._poll.unregister(fd)
        for fd in {fd for fd in descriptors if fd is not None}:
            self._poll.register(fd, select.POLLIN)
        self._registered = descriptors
        # the shortcut of wait() names one driver per ready descriptor: only when no two
        # drivers share one (each has its own socket; the loop names every driver of it)
        known = [fd for fd in descriptors if fd is not None]
        self._complete = len(known) == len(descriptors) == len(set(known))
        self._index_of = {fd: index for index, fd in enumerate(descriptors) if fd is not None}
