"""What every emulator shares: start once, serve from daemon threads, close in order.

An emulator is an :class:`EmulatorBase` subclass (as a driver is a
:class:`~ftbridge.drivers.base.DriverBase` one). The subclass implements up to three hooks;
the base owns the order they run in::

    _open()        bind sockets, join buses, build the device state; return the workers
                   (thread name, target) to run. Runs in the caller's thread, so a busy
                   port raises there. A failure is cleaned up through _release.
    _interrupt()   wake the workers that wait on something other than the stop event
                   (socketserver's serve_forever: shutdown()); called once, after the
                   stop event is set and before the workers are joined, and only when
                   _open succeeded
    _release()     close what _open opened; called exactly once per _open (after the
                   workers are joined, or at once when _open raised), so it must
                   tolerate a partial open, and must not raise

The base gives:

- ``start()`` / context manager: :meth:`EmulatorBase._open`, then one daemon thread per
  worker; a second ``start()`` (or one after ``close()``) raises ``RuntimeError``; a start
  whose ``_open`` raised leaves nothing open and no thread, and may be tried again;
- an idempotent ``close()`` (also before ``start()``): set :attr:`EmulatorBase._stop`,
  interrupt, join every worker, release;
- :meth:`EmulatorBase._address_of`, the ``(host, port)`` of a bound socket, raising the
  emulator's "is not started" ``RuntimeError`` before :meth:`start`.

Workers loop ``while not self._stop.is_set()`` with a bounded wait (a ``select`` or bus
receive timeout), so setting the stop event ends them within one poll interval.
"""

from __future__ import annotations

import abc
import socket
import threading
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import ClassVar, Self

__all__ = ["Address", "EmulatorBase", "Worker"]

#: ``(host, port)`` of an IPv4 endpoint.
Address = tuple[str, int]
#: A thread to run: its name and its target.
Worker = tuple[str, Callable[[], None]]


class EmulatorBase(abc.ABC):
    """Base of every emulator; see the module docstring for the hook contract.

    Subclasses call ``super().__init__()`` before anything else and use
    :attr:`_stop` in their workers. Use as a context manager, or call :meth:`start` and
    :meth:`close`.
    """

    #: What the error messages call the emulator: "an emulator starts once", "the emulator
    #: is not started".
    _noun: ClassVar[str] = "emulator"
    _article: ClassVar[str] = "an"

    def __init__(self) -> None:
        #: Set by :meth:`close`: the workers' signal to return.
        self._stop = threading.Event()
        self._workers: list[threading.Thread] = []
        self._started = False
        self._closed = False

    # --- hooks -------------------------------------------------------------------------

    @abc.abstractmethod
    def _open(self) -> Sequence[Worker]:
        """Open the emulator's resources; the workers to run on daemon threads."""

    def _interrupt(self) -> None:  # noqa: B027 -- optional hook: most workers poll _stop
        """Wake workers blocked outside the stop event (by default none are)."""

    def _release(self) -> None:  # noqa: B027 -- optional hook: a caller's bus is not ours
        """Close what :meth:`_open` opened, tolerating a partial open (by default nothing)."""

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> Self:
        """Open the emulator and start its workers.

        Returns
        -------
        Self
            This emulator, so that ``emulator = Emulator(...).start()`` reads naturally.

        Raises
        ------
        RuntimeError
            If the emulator was started or closed before.
        """
        if self._started or self._closed:
            raise RuntimeError(f"{self._article} {self._noun} starts once")
        try:
            workers = self._open()
        except BaseException:
            self._release()
            raise
        self._started = True
        for name, target in workers:
            thread = threading.Thread(target=target, name=name, daemon=True)
            self._workers.append(thread)
            thread.start()
        return self

    def close(self) -> None:
        """Stop and join every worker and release every resource (idempotent; a no-op
        before :meth:`start` apart from making a later :meth:`start` raise)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if not self._started:
            return
        try:
            self._interrupt()
            for thread in self._workers:
                thread.join()
        finally:
            self._release()  # even when a server refused to be woken

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- helpers for subclasses --------------------------------------------------------

    def _not_started(self) -> RuntimeError:
        """The error a query that needs a started emulator raises before :meth:`start`."""
        return RuntimeError(f"the {self._noun} is not started")

    def _address_of(self, sock: socket.socket | None) -> Address:
        """``(host, port)`` ``sock`` is bound to.

        Parameters
        ----------
        sock : socket.socket or None
            None before :meth:`start` has bound it.

        Raises
        ------
        RuntimeError
            If ``sock`` is None or closed (a start that failed released it).
        """
        if sock is None or sock.fileno() == -1:
            raise self._not_started()
        host, port = sock.getsockname()[:2]
        return str(host), int(port)
