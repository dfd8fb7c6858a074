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
the driver says so (:meth:`~ftbridge.drivers.base.DriverBase.watch_descriptor`), and the
next :meth:`InputWait.wait` reads the descriptors again -- only then, since reading them on
every wait cost five Python calls a turn. A driver without a descriptor is named every time,
since reading it is what reconnects it. A driver with no input is still named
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
        self._poll = select.poll()
        self._registered: tuple[int | None, ...] = ()
        #: A descriptor may have changed since they were last read.
        self._changed = True
        for driver in self._drivers:
            driver.watch_descriptor(self._descriptor_changed)
        #: Per descriptor, when every driver has its own: the driver's index and the
        #: answer naming it alone (empty while one has none, or two share one).
        self._alone: dict[int, tuple[int, tuple[DriverBase[Any, Any], ...]]] = {}
        self._service_ns = tuple(round(d.poll_interval_s * 1e9) for d in self._drivers)
        now_ns = time.monotonic_ns()
        #: When each driver was last named: it is due ``_service_ns`` after that.
        self._named_ns = [now_ns] * len(self._drivers)
        #: No driver is due before this (it may be earlier than the first due: the common
        #: case of :meth:`wait` names a driver without moving it).
        self._first_due_ns = min((now_ns + s for s in self._service_ns), default=now_ns)

    def wait(self, timeout_s: float) -> tuple[DriverBase[Any, Any], ...]:
        """Wait up to ``timeout_s``; the drivers to read now, in the order given.

        Those are the drivers with input waiting (or an error to report), the drivers
        without a descriptor, and those not named for their ``poll_interval_s``. The wait
        ends early when one falls due.
        """
        if self._changed:
            # cleared before the read: a change made meanwhile marks it for the next wait
            self._changed = False
            try:
                descriptors = tuple([driver.fileno() for driver in self._drivers])
                if descriptors != self._registered:
                    self._register(descriptors)
            except BaseException:
                self._changed = True  # read them again at the next wait
                raise
        now_ns = time.monotonic_ns()
        wait_s = min(timeout_s, (self._first_due_ns - now_ns) / 1e9)
        # poll takes milliseconds: round up, so a short timeout still waits
        ready = self._poll.poll(math.ceil(wait_s * 1000) if wait_s > 0 else 0)
        now_ns = time.monotonic_ns()
        if len(ready) == 1 and now_ns < self._first_due_ns:
            # the common case: one driver's input, none without a descriptor, none due
            alone = self._alone.get(ready[0][0])
            if alone is not None:
                index, named = alone
                self._named_ns[index] = now_ns
                return named
        return self._name_all(ready, now_ns)

    def _name_all(
        self, ready: list[tuple[int, int]], now_ns: int
    ) -> tuple[DriverBase[Any, Any], ...]:
        """:meth:`wait`'s answer outside its common case, and the next first due."""
        ready_fds = [fd for fd, _ in ready]
        named_ns, service_ns = self._named_ns, self._service_ns
        named = []
        for index, fd in enumerate(self._registered):
            if fd is None or fd in ready_fds or now_ns >= named_ns[index] + service_ns[index]:
                named.append(self._drivers[index])
                named_ns[index] = now_ns
        self._first_due_ns = min(
            (t + s for t, s in zip(named_ns, service_ns, strict=True)), default=now_ns
        )
        return tuple(named)

    def _descriptor_changed(self) -> None:
        self._changed = True

    def _register(self, descriptors: tuple[int | None, ...]) -> None:
        # a fresh poll object: nothing of the old registration is left, whatever failed
        self._poll = select.poll()
        self._registered, self._alone = (), {}
        for fd in {fd for fd in descriptors if fd is not None}:
            self._poll.register(fd, select.POLLIN)
        self._registered = descriptors
        # the shortcut of wait() names one driver per ready descriptor: only when no two
        # drivers share one (each has its own socket; the loop names every driver of it)
        known = [fd for fd in descriptors if fd is not None]
        complete = len(known) == len(descriptors) == len(set(known))
        self._alone = (
            {  # complete: known is every driver's, in order
                fd: (index, (driver,))
                for index, (fd, driver) in enumerate(zip(known, self._drivers, strict=True))
            }
            if complete
            else {}
        )
