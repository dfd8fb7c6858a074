"""The systemd notification protocol (``sd_notify(3)``), written out: one datagram per message.

Under systemd with ``Type=notify`` the service manager names a datagram socket in
``$NOTIFY_SOCKET``; the daemon sends it newline-separated ``KEY=VALUE`` assignments:
``READY=1`` once it serves, ``STATUS=...`` for ``systemctl status``, ``WATCHDOG=1`` as the
keep-alive ping when ``WatchdogSec=`` is set, ``STOPPING=1`` when it begins to shut down.
A name that starts with ``@`` lives in Linux's abstract socket namespace (the ``@`` stands
for the leading NUL byte of the address). Without ``$NOTIFY_SOCKET`` every call is a no-op,
so the same code runs from a terminal and in tests.

The watchdog: systemd puts the timeout in ``$WATCHDOG_USEC`` and the process it is meant for
in ``$WATCHDOG_PID``; :class:`Watchdog` pings at half the timeout, as
``sd_watchdog_enabled(3)`` recommends. The pipeline thread calls :meth:`Watchdog.kick` on
every iteration of its loop -- also when it woke up without data -- so the pings stop
exactly when the pipeline stalls, and systemd kills and restarts the service.

Sending never blocks (``MSG_DONTWAIT``: a service manager that does not read its socket must
not stall the pipeline) and never raises: a failed send is counted, its error kept for the
status output, and the daemon carries on.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Mapping

from ftbridge.errors import ConfigError

NOTIFY_SOCKET_ENV = "NOTIFY_SOCKET"
WATCHDOG_USEC_ENV = "WATCHDOG_USEC"
WATCHDOG_PID_ENV = "WATCHDOG_PID"

#: An AF_UNIX address as :meth:`socket.socket.sendto` takes it: a path, or the bytes of an
#: abstract name (leading NUL).
UnixAddress = str | bytes


def notify_address(value: str | None) -> UnixAddress | None:
    """The socket address in a ``$NOTIFY_SOCKET`` value; None when it is unset or empty.

    Parameters
    ----------
    value : str or None
        ``/run/systemd/notify`` (a path) or ``@name`` (abstract namespace).

    Raises
    ------
    ConfigError
        For any other form (a relative path, ``vsock:...``): only AF_UNIX is spoken here.
    """
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + os.fsencode(value[1:])
    if value.startswith("/"):
        return value
    raise ConfigError(
        f"{NOTIFY_SOCKET_ENV}={value!r}: only absolute socket paths and '@' abstract names are "
        "supported; unset it to run without systemd notification"
    )


def _positive_int(environ: Mapping[str, str], name: str) -> int | None:
    text = environ.get(name)
    if not text:
        return None
    try:
        number = int(text)
    except ValueError:
        number = 0
    if number <= 0:
        raise ConfigError(f"${name} must be a positive integer, got {text!r}")
    return number


def watchdog_timeout_ns(environ: Mapping[str, str], pid: int) -> int | None:
    """The watchdog timeout systemd set for process ``pid``, in ns; None when there is none.

    ``$WATCHDOG_USEC`` is the timeout in microseconds; when ``$WATCHDOG_PID`` is set and is
    not ``pid``, the timeout belongs to another process (a parent that passed its
    environment on) and this one has no watchdog.

    Raises
    ------
    ConfigError
        When either variable is set but is not a positive integer.
    """
    timeout_us = _positive_int(environ, WATCHDOG_USEC_ENV)
    owner = _positive_int(environ, WATCHDOG_PID_ENV)
    if timeout_us is None or (owner is not None and owner != pid):
        return None
    return timeout_us * 1000


class SdNotifier:
    """Sends notification datagrams to the service manager; a no-op without an address.

    Safe to call from several threads: each message opens, uses and closes its own socket
    (as ``sd_notify`` does), and the counters are guarded by a lock.

    Parameters
    ----------
    address : str, bytes or None
        Where to send (see :func:`notify_address`); None disables notification.
    """

    def __init__(self, address: UnixAddress | None) -> None:
        self._address = address
        self._lock = threading.Lock()
        self._sent = 0
        self._send_errors = 0
        self._last_error: str | None = None

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> SdNotifier:
        """The notifier ``$NOTIFY_SOCKET`` asks for (``os.environ`` unless given)."""
        env = os.environ if environ is None else environ
        return cls(notify_address(env.get(NOTIFY_SOCKET_ENV)))

    @property
    def enabled(self) -> bool:
        """Whether messages go anywhere."""
        return self._address is not None

    @property
    def address(self) -> UnixAddress | None:
        """The socket address messages are sent to."""
        return self._address

    @property
    def sent(self) -> int:
        """Messages the kernel accepted."""
        return self._sent

    @property
    def send_errors(self) -> int:
        """Messages that could not be sent."""
        return self._send_errors

    @property
    def last_error(self) -> str | None:
        """The most recent send failure, e.g. ``"ConnectionRefusedError: ..."``."""
        return self._last_error

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments as one message; True if the kernel took it.

        Raises
        ------
        ValueError
            When there are no assignments, or one is not ``KEY=VALUE`` on one line (a
            programming error, raised whether or not notification is enabled).
        """
        if not assignments:
            raise ValueError("notify needs at least one KEY=VALUE assignment")
        for assignment in assignments:
            key, sep, _ = assignment.partition("=")
            if not sep or not key or "\n" in assignment:
                raise ValueError(f"not a one-line KEY=VALUE assignment: {assignment!r}")
        if self._address is None:
            return False
        message = "\n".join(assignments).encode("utf-8")
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.sendto(message, socket.MSG_DONTWAIT, self._address)
        except OSError as err:
            with self._lock:
                self._send_errors += 1
                self._last_error = f"{type(err).__name__}: {err}"
            return False
        with self._lock:
            self._sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up is complete (and an optional status line)."""
        return self.notify("READY=1", *_status(status))

    def status(self, text: str) -> bool:
        """``STATUS=text``: the line ``systemctl status`` shows."""
        return self.notify(*_status(text))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: one keep-alive ping (see :class:`Watchdog` for the rate)."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun (and an optional status line)."""
        return self.notify("STOPPING=1", *_status(status))

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC``: ask for ``seconds`` more to start or stop.

        Raises
        ------
        ValueError
            When ``seconds`` is not positive and finite.
        """
        if not 0.0 < seconds < float("inf"):
            raise ValueError(f"seconds must be positive and finite, got {seconds!r}")
        return self.notify(f"EXTEND_TIMEOUT_USEC={round(seconds * 1e6)}")


def _status(text: str | None) -> tuple[str, ...]:
    if text is None:
        return ()
    # STATUS is one line of the message; a newline would start another assignment.
    return (f"STATUS={' '.join(text.splitlines())}",)


class Watchdog:
    """Keep-alive pings for systemd's watchdog, sent by the loop that must not stall.

    Call :meth:`kick` on every iteration of that loop; it sends ``WATCHDOG=1`` when half the
    timeout has passed since the last ping (or on the first call) and otherwise only reads
    the clock. Not thread-safe: one loop owns it.

    Parameters
    ----------
    notifier : SdNotifier
        Where the pings go.
    timeout_ns : int or None
        systemd's watchdog timeout (:func:`watchdog_timeout_ns`); None disables the pings.
    clock_ns : callable, optional
        Monotonic clock in ns (:func:`time.monotonic_ns`).

    Raises
    ------
    ValueError
        When ``timeout_ns`` is given and is not a positive integer.
    """

    def __init__(
        self,
        notifier: SdNotifier,
        timeout_ns: int | None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if timeout_ns is not None and (isinstance(timeout_ns, bool) or timeout_ns <= 0):
            raise ValueError(f"timeout_ns must be a positive integer or None, got {timeout_ns!r}")
        self._notifier = notifier
        self._timeout_ns = timeout_ns
        self._clock_ns = clock_ns
        self._last_ping_ns: int | None = None
        self._pings = 0

    @classmethod
    def from_environment(
        cls,
        notifier: SdNotifier,
        environ: Mapping[str, str] | None = None,
        pid: int | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> Watchdog:
        """The watchdog ``$WATCHDOG_USEC``/``$WATCHDOG_PID`` ask for (``os.environ`` and
        ``os.getpid()`` unless given)."""
        env = os.environ if environ is None else environ
        timeout = watchdog_timeout_ns(env, os.getpid() if pid is None else pid)
        return cls(notifier, timeout, clock_ns)

    @property
    def enabled(self) -> bool:
        """Whether :meth:`kick` sends anything."""
        return self._timeout_ns is not None and self._notifier.enabled

    @property
    def timeout_ns(self) -> int | None:
        """systemd's watchdog timeout."""
        return self._timeout_ns

    @property
    def ping_interval_ns(self) -> int | None:
        """Shortest time between two pings: half the timeout."""
        return None if self._timeout_ns is None else self._timeout_ns // 2

    @property
    def pings(self) -> int:
        """Pings sent (whether or not the kernel took them)."""
        return self._pings

    def kick(self) -> bool:
        """Ping if half the timeout has passed since the last ping; True if the kernel took one."""
        interval = self.ping_interval_ns
        if interval is None or not self._notifier.enabled:
            return False
        now = self._clock_ns()
        if self._last_ping_ns is not None and now - self._last_ping_ns < interval:
            return False
        # A failed send also counts as the ping of this interval: retrying on every
        # iteration would only flood the error counter.
        self._last_ping_ns = now
        self._pings += 1
        return self._notifier.watchdog()
