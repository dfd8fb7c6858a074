"""A Net F/T device side for tests, written from ATI's manual layout alone.

It shares no code with :mod:`ftbridge.drivers.netft_codec` or the emulator, so a
misreading common to both cannot pass a test that uses this box instead:

- RDT (UDP): 8-byte requests ``>HHI`` (0x1234, command, sample count); records of 36 bytes
  ``>IIIiiiiii`` (rdt_sequence from 1, ft_sequence, status, six counts). On a start request
  (0x0002 real-time, 0x0003 buffered) it sends the scripted records once, one per datagram
  or ``buffer_size`` per datagram, to whoever sent the request.
- HTTP: the pages it was given, by path and query (``/netftapi2.xml?index=0``), 404 else.
- TCP 49151: READCALINFO (command byte 0x01 in a 20-byte request) answered with 24 bytes
  ``>HBBII6H``.

Every request is logged so that tests can check what the driver sent.
"""

from __future__ import annotations

import http.server
import socket
import struct
import threading
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Self, cast

LOOPBACK = "127.0.0.1"
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">IIIiiiiii")
CALINFO = struct.Struct(">HBBII6H")

#: (status word, six counts) of one scripted record.
Script = Sequence[tuple[int, tuple[int, int, int, int, int, int]]]


class _Pages(http.server.HTTPServer):
    pages: Mapping[str, bytes]
    requested: list[str]


class _PageHandler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        server = cast(_Pages, self.server)
        server.requested.append(self.path)
        body = server.pages.get(self.path)
        if body is None:
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Type", "text/xml")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        pass


class ManualBox:
    """The box: see the module docstring. Use as a context manager.

    Parameters
    ----------
    pages : mapping of str to bytes
        HTTP path with query -> body.
    script : sequence of (status, counts)
        Records sent after each start request; ``ft_sequence`` advances by ``stride``.
    buffer_size : int
        Records per datagram in buffered mode.
    calinfo : tuple
        ``(force unit, torque unit, cpf, cpt)`` of the READCALINFO answer.
    ft_sequences : sequence of int, optional
        The records' ``ft_sequence`` (default ``1000 + n * stride``), e.g. to leave out some.
    """

    def __init__(
        self,
        pages: Mapping[str, bytes],
        script: Script,
        *,
        stride: int = 7,
        buffer_size: int = 4,
        calinfo: tuple[int, int, int, int] = (2, 3, 1_000_000, 1_000_000),
        ft_sequences: Sequence[int] | None = None,
    ) -> None:
        self.script = list(script)
        self.stride = stride
        self.ft_sequences = (
            [1000 + n * stride for n in range(len(script))]
            if ft_sequences is None
            else list(ft_sequences)
        )
        self.buffer_size = buffer_size
        self.requests: list[tuple[int, int, int]] = []
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind((LOOPBACK, 0))
        self._udp.settimeout(0.05)
        self._http = _Pages((LOOPBACK, 0), _PageHandler)
        self._http.pages = pages
        self._http.requested = []
        self._tcp = socket.create_server((LOOPBACK, 0))
        self._tcp.settimeout(0.05)
        self._calinfo = CALINFO.pack(0x1234, *calinfo, 1, 1, 1, 1, 1, 1)
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._serve_rdt, daemon=True),
            threading.Thread(target=self._http.serve_forever, args=(0.05,), daemon=True),
            threading.Thread(target=self._serve_tcp, daemon=True),
        ]

    @property
    def rdt_port(self) -> int:
        return int(self._udp.getsockname()[1])

    @property
    def http_port(self) -> int:
        return int(self._http.server_address[1])

    @property
    def tcp_port(self) -> int:
        return int(self._tcp.getsockname()[1])

    @property
    def pages_requested(self) -> list[str]:
        return list(self._http.requested)

    def __enter__(self) -> Self:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._http.shutdown()
        for thread in self._threads:
            thread.join()
        self._udp.close()
        self._http.server_close()
        self._tcp.close()

    def _records(self) -> list[bytes]:
        return [
            RECORD.pack(n + 1, ft, status, *counts)
            for n, (ft, (status, counts)) in enumerate(
                zip(self.ft_sequences, self.script, strict=True)
            )
        ]

    def _serve_rdt(self) -> None:
        while not self._stop.is_set():
            try:
                data, sender = self._udp.recvfrom(64)
            except TimeoutError:
                continue
            header, command, count = REQUEST.unpack(data)
            self.requests.append((header, command, count))
            records = self._records()
            if command == 0x0002:
                datagrams = records
            elif command == 0x0003:
                size = self.buffer_size
                datagrams = [b"".join(records[i : i + size]) for i in range(0, len(records), size)]
            else:
                continue
            for datagram in datagrams:
                self._udp.sendto(datagram, sender)

    def _serve_tcp(self) -> None:
        while not self._stop.is_set():
            try:
                connection, _ = self._tcp.accept()
            except TimeoutError:
                continue
            with connection:
                request = connection.recv(20)
                if len(request) == 20 and request[0] == 0x01:
                    connection.sendall(self._calinfo)
