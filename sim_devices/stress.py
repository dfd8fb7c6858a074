"""Stress below the device: streams held and released in bursts, CPU-bound neighbours.

A hold relay sits between a device emulator and the daemon on loopback and forwards every
byte or datagram in both directions, except that on a schedule (``hold_s`` out of every
``period_s``) it holds what the device sends and then releases it in one burst: a switch
buffering, a NIC's interrupt moderation, a stalled network stack. The device's own clock
keeps running, so the held samples carry their true times; what the daemon must do is know
they are late. Nothing is lost: every byte or datagram held is released, and counted.

- :class:`TcpHoldRelay` for a TCP device (emScon): one upstream connection per accepted
  client; held bytes go out in one ``sendall``.
- :class:`UdpHoldRelay` for a UDP device (Net F/T RDT, EGM): the daemon talks to the relay's
  port, the relay to the device from a socket of its own; held datagrams go out back to
  back.
- :func:`cpu_hogs`: processes that spin for a bounded time, beside the daemon.
"""

from __future__ import annotations

import contextlib
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

LOOPBACK = "127.0.0.1"
_POLL_S = 0.005


@dataclass(frozen=True)
class HoldSchedule:
    """Hold the device's stream for ``hold_s`` out of every ``period_s``, from ``start_s``
    after the relay starts."""

    hold_s: float
    period_s: float
    start_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.hold_s < self.period_s:
            raise ValueError(f"need 0 < hold_s < period_s, got {self.hold_s}, {self.period_s}")

    def holding(self, elapsed_s: float) -> bool:
        """Whether the stream is held ``elapsed_s`` after the start."""
        if elapsed_s < self.start_s:
            return False
        return (elapsed_s - self.start_s) % self.period_s < self.hold_s


class _Relay:
    """The thread and the counters both relays share."""

    def __init__(self, schedule: HoldSchedule) -> None:
        self._schedule = schedule
        self._stop = threading.Event()
        self._started_s = time.monotonic()
        self._thread: threading.Thread | None = None
        self.forwarded = 0  # units (bytes or datagrams) sent on at once
        self.held = 0  # units held and released later
        self.bursts = 0

    def _holding(self) -> bool:
        return self._schedule.holding(time.monotonic() - self._started_s)

    def _start(self, target: str) -> None:
        self._started_s = time.monotonic()
        self._thread = threading.Thread(target=getattr(self, target), daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop relaying and close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def __enter__(self) -> _Relay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TcpHoldRelay(_Relay):
    """A TCP relay from ``127.0.0.1:port`` to ``upstream`` that holds the device's bytes.

    Parameters
    ----------
    upstream : (host, port)
        The device (emulator).
    schedule : HoldSchedule
    """

    def __init__(self, upstream: tuple[str, int], schedule: HoldSchedule) -> None:
        super().__init__(schedule)
        self._upstream = upstream
        self._listener = socket.create_server((LOOPBACK, 0))
        self.port: int = self._listener.getsockname()[1]
        self._start("_serve")

    def _serve(self) -> None:
        self._listener.settimeout(_POLL_S * 10)
        pumps: list[threading.Thread] = []
        with self._listener:
            while not self._stop.is_set():
                try:
                    client, _ = self._listener.accept()
                except TimeoutError:
                    continue
                pump = threading.Thread(target=self._pump, args=(client,), daemon=True)
                pump.start()
                pumps.append(pump)
        for pump in pumps:
            pump.join(timeout=5.0)

    def _pump(self, client: socket.socket) -> None:
        # Either side closing or resetting its connection ends this pair (the daemon
        # reconnects, with a pair of its own).
        with contextlib.suppress(OSError):
            self._relay(client)

    def _relay(self, client: socket.socket) -> None:
        with client, socket.create_connection(self._upstream) as device:
            pending = bytearray()  # the device's bytes being held
            while not self._stop.is_set():
                readable, _, _ = select.select([client, device], [], [], _POLL_S)
                if client in readable:
                    data = client.recv(65536)
                    if not data:
                        return
                    device.sendall(data)
                if device in readable:
                    data = device.recv(65536)
                    if not data:
                        return
                    if self._holding() or pending:
                        pending += data
                        self.held += len(data)
                    else:
                        client.sendall(data)
                        self.forwarded += len(data)
                if pending and not self._holding():
                    client.sendall(pending)  # the burst
                    pending.clear()
                    self.bursts += 1


class UdpHoldRelay(_Relay):
    """A UDP relay on ``127.0.0.1:port`` to ``upstream`` that holds the device's datagrams.

    The daemon's datagrams go to the device from the relay's own socket; the device's
    replies go back to the daemon's address (the latest one that sent).

    Parameters
    ----------
    upstream : (host, port)
        The device (emulator).
    schedule : HoldSchedule
    """

    def __init__(self, upstream: tuple[str, int], schedule: HoldSchedule) -> None:
        super().__init__(schedule)
        self._upstream = upstream
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind((LOOPBACK, 0))
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind((LOOPBACK, 0))
        self.port: int = self._front.getsockname()[1]
        self._start("_serve")

    def _serve(self) -> None:
        client: tuple[str, int] | None = None
        pending: list[bytes] = []
        with self._front, self._back:
            while not self._stop.is_set():
                readable, _, _ = select.select([self._front, self._back], [], [], _POLL_S)
                if self._front in readable:
                    data, client = self._front.recvfrom(65536)
                    self._back.sendto(data, self._upstream)
                if self._back in readable:
                    data, _ = self._back.recvfrom(65536)
                    if self._holding() or pending:
                        pending.append(data)
                        self.held += 1
                    elif client is not None:
                        self._front.sendto(data, client)
                        self.forwarded += 1
                if pending and not self._holding() and client is not None:
                    for datagram in pending:
                        with contextlib.suppress(OSError):  # a full receive buffer: counted there
                            self._front.sendto(datagram, client)
                    pending.clear()
                    self.bursts += 1


_SPIN = """import sys, time
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    pass
"""


@contextlib.contextmanager
def cpu_hogs(count: int, duration_s: float) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``count`` processes that each keep a core busy for at most ``duration_s``; killed on
    exit."""
    procs = [subprocess.Popen([sys.executable, "-c", _SPIN, str(duration_s)]) for _ in range(count)]
    try:
        yield procs
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()
