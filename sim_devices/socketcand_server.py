"""A socketcand server on loopback, bridging its clients to in-process python-can buses.

socketcand (linux-can/socketcand, ``doc/protocol.md``) serves CAN buses over one TCP
connection per client, in ASCII elements ``< ... >``. The part python-can's ``socketcand``
interface uses, served here::

    server  < hi >                          on connect (mode NO_BUS)
    client  < open can0 >    server < ok >  opens the bus (mode BCM)
    client  < rawmode >      server < ok >  every bus frame is forwarded (mode RAW)
    client  < send 123 2 1 F1 >             one frame to the bus (BCM and RAW)
    server  < frame 123 23.424242 01F1 >    one frame from the bus (RAW)
    server  < error 040 23.424242 >         an error frame (its socketcan error class)
    client  < echo >         server < echo >
    client  < bcmmode >      server < ok >  back to BCM (forwarding stops)

An ID of 8 hex digits is extended, of 1..3 standard; ``send`` takes the data length in
decimal and each byte in 1 or 2 hex digits, ``frame`` prints them as one hex string. An
unknown or malformed element is answered ``< error ... >``; opening a bus that is not
served ends the connection, as socketcand does.

The text protocol is pure functions (:func:`split_elements`, :func:`parse_command`,
:func:`format_frame`, ...); :class:`SocketcandServer` does the I/O: one thread per client,
plus one per client in RAW mode forwarding bus frames. Each client opens its own bus from
the factory of the bus name it asks for (a socketcand RAW socket per client), so a frame a
client sends reaches every other bus user but not itself.
"""

from __future__ import annotations

import contextlib
import logging
import re
import select
import socket
import socketserver
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import ClassVar, cast

import can

from ftbridge.errors import FtBridgeError
from ftbridge.sim_devices.lifecycle import EmulatorBase, Worker

_log = logging.getLogger(__name__)

HI = "< hi >"
OK = "< ok >"
ECHO = "< echo >"
#: Longest element accepted; socketcand's own buffer is larger than any raw-mode element.
MAX_ELEMENT_CHARS = 128
#: Longest bus name in ``< open ... >`` (socketcand's limit).
MAX_BUS_NAME_CHARS = 16
#: How long server threads block before looking at the stop flag.
_POLL_S = 0.05
#: A client that takes nothing for this long while the server sends to it is disconnected.
SEND_TIMEOUT_S = 2.0

_HEX_ID = re.compile(r"[0-9A-Fa-f]{1,8}")
_HEX_BYTE = re.compile(r"[0-9A-Fa-f]{1,2}")
_DLC = re.compile(r"[0-8]")
_BUS_NAME = re.compile(rf"[\x21-\x3b\x3d\x3f-\x7e]{{1,{MAX_BUS_NAME_CHARS}}}")

BusFactory = Callable[[], can.BusABC]


class SocketcandError(FtBridgeError, ValueError):
    """An element is not valid socketcand."""


@dataclass(frozen=True, slots=True)
class Open:
    """``< open bus >``."""

    bus: str


@dataclass(frozen=True, slots=True)
class RawMode:
    """``< rawmode >``."""


@dataclass(frozen=True, slots=True)
class BcmMode:
    """``< bcmmode >``."""


@dataclass(frozen=True, slots=True)
class Echo:
    """``< echo >``."""


@dataclass(frozen=True, slots=True)
class Send:
    """``< send id dlc data... >``: one frame for the bus."""

    arbitration_id: int
    is_extended_id: bool
    data: bytes

    def to_message(self) -> can.Message:
        return can.Message(
            arbitration_id=self.arbitration_id, is_extended_id=self.is_extended_id, data=self.data
        )


Command = Open | RawMode | BcmMode | Echo | Send
_KEYWORDS: dict[str, Command] = {"rawmode": RawMode(), "bcmmode": BcmMode(), "echo": Echo()}


def split_elements(buffer: str) -> tuple[list[str], int]:
    """The complete ``< ... >`` elements at the start of ``buffer``.

    Text before a ``<`` is skipped; an unfinished element longer than
    :data:`MAX_ELEMENT_CHARS` is dropped.

    Returns
    -------
    elements : list of str
        Each from ``<`` to ``>`` inclusive.
    used : int
        Characters consumed; keep ``buffer[used:]`` for the next call.
    """
    elements: list[str] = []
    used = 0
    while True:
        start = buffer.find("<", used)
        if start < 0:
            return elements, len(buffer)
        end = buffer.find(">", start)
        if end < 0:
            too_long = len(buffer) - start > MAX_ELEMENT_CHARS
            return elements, len(buffer) if too_long else start
        if end + 1 - start <= MAX_ELEMENT_CHARS:
            elements.append(buffer[start : end + 1])
        used = end + 1


def parse_command(element: str) -> Command:
    """One client element.

    Raises
    ------
    SocketcandError
        If it is not one of the commands in the module docstring, well formed.
    """
    if not (element.startswith("<") and element.endswith(">")):
        raise SocketcandError(f"an element is '< ... >', got {element!r}")
    words = element[1:-1].split()
    if not words:
        raise SocketcandError("empty element")
    keyword, arguments = words[0], words[1:]
    if keyword in _KEYWORDS and not arguments:
        return _KEYWORDS[keyword]
    if keyword == "open" and len(arguments) == 1 and _BUS_NAME.fullmatch(arguments[0]):
        return Open(arguments[0])
    if keyword == "send":
        return _parse_send(arguments)
    raise SocketcandError(f"unknown command {element!r}")


def _parse_send(arguments: list[str]) -> Send:
    if len(arguments) < 2:
        raise SocketcandError(f"send needs an ID and a length, got {arguments}")
    can_id, dlc, data = arguments[0], arguments[1], arguments[2:]
    if not _HEX_ID.fullmatch(can_id):
        raise SocketcandError(f"send: the ID must be 1 to 8 hex digits, got {can_id!r}")
    # socketcand: an ID written with 8 digits is extended.
    extended = len(can_id) == 8
    arbitration_id = int(can_id, 16)
    if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
        raise SocketcandError(f"send: ID {can_id} is out of range")
    if not _DLC.fullmatch(dlc):
        raise SocketcandError(f"send: the length must be 0 to 8, got {dlc!r}")
    if len(data) != int(dlc) or not all(_HEX_BYTE.fullmatch(b) for b in data):
        raise SocketcandError(f"send: expected {dlc} hex bytes, got {data}")
    return Send(arbitration_id, extended, bytes(int(b, 16) for b in data))


def _format_time(timestamp_s: float) -> str:
    # socketcand prints a struct timeval: "%ld.%06ld"
    seconds, micros = divmod(max(0, round(timestamp_s * 1_000_000)), 1_000_000)
    return f"{seconds}.{micros:06d}"


def format_frame(message: can.Message) -> str | None:
    """The element that forwards a bus message to a RAW-mode client.

    Returns
    -------
    str or None
        ``< frame ... >`` for a data frame, ``< error ... >`` for an error frame (its ID is
        the socketcan error class), None for what this server does not forward (remote
        and CAN FD frames; socketcand does not forward the former either).
    """
    stamp = _format_time(message.timestamp)
    if message.is_error_frame:
        return f"< error {message.arbitration_id & 0x1FFFFFFF:03X} {stamp} >"
    if message.is_remote_frame or message.is_fd:
        return None
    can_id = (
        f"{message.arbitration_id:08X}"
        if message.is_extended_id
        else f"{message.arbitration_id:03X}"
    )
    return f"< frame {can_id} {stamp} {bytes(message.data).hex().upper()} >"


def format_error(reason: str) -> str:
    """``< error reason >``, the answer to an element the server cannot follow."""
    return f"< error {' '.join(reason.replace('<', ' ').replace('>', ' ').split())} >"


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = False
    block_on_close = True
    buses: Mapping[str, BusFactory]
    stopping: threading.Event
    malformed_commands: int
    counter_lock: threading.Lock

    def count_malformed(self) -> None:
        with self.counter_lock:
            self.malformed_commands += 1


class _Client(socketserver.BaseRequestHandler):
    """One client connection: NO_BUS -> BCM -> RAW (and back to BCM)."""

    def setup(self) -> None:
        self.server_state = cast(_Server, self.server)
        self.connection = cast(socket.socket, self.request)
        # Frames go out one element per send, as socketcand does; no Nagle delay.
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.connection.settimeout(SEND_TIMEOUT_S)
        self.send_lock = threading.Lock()
        self.bus: can.BusABC | None = None
        self.forward_stop = threading.Event()
        self.forwarder: threading.Thread | None = None

    def handle(self) -> None:
        try:
            self.reply(HI)
            self.serve_elements()
        except OSError as err:  # the client went away
            _log.debug("socketcand client %s: %s", self.client_address, err)
        finally:
            self.stop_forwarding()
            if self.bus is not None:
                self.bus.shutdown()

    def serve_elements(self) -> None:
        pending = ""
        stopping = self.server_state.stopping
        while not stopping.is_set():
            readable, _, _ = select.select([self.connection], [], [], _POLL_S)
            if not readable:
                continue
            chunk = self.connection.recv(4096)
            if not chunk:
                return
            pending += chunk.decode("ascii", errors="replace")
            elements, used = split_elements(pending)
            pending = pending[used:]
            for element in elements:
                if not self.follow(element):
                    return

    def follow(self, element: str) -> bool:
        """Act on one element; False ends the connection."""
        try:
            command = parse_command(element)
        except SocketcandError as err:
            self.server_state.count_malformed()
            self.reply(format_error(str(err)))
            return True
        if isinstance(command, Echo):
            self.reply(ECHO)
        elif self.bus is None:
            if not isinstance(command, Open):
                self.reply(format_error("no bus is open"))
                return True
            factory = self.server_state.buses.get(command.bus)
            if factory is None:
                self.reply(format_error(f"could not open bus {command.bus}"))
                return False
            try:
                self.bus = factory()
            except (can.CanError, OSError) as err:
                self.reply(format_error(f"could not open bus {command.bus}: {err}"))
                return False
            self.reply(OK)
        elif isinstance(command, Send):
            try:
                self.bus.send(command.to_message())
            except can.CanError as err:
                self.reply(format_error(f"send failed: {err}"))
        elif isinstance(command, RawMode) and self.forwarder is None:
            self.reply(OK)
            self.forward_stop.clear()
            self.forwarder = threading.Thread(
                target=self.forward, args=(self.bus,), name="socketcand-forward", daemon=True
            )
            self.forwarder.start()
        elif isinstance(command, BcmMode) and self.forwarder is not None:
            self.stop_forwarding()
            self.reply(OK)
        else:
            self.reply(format_error(f"{element} is not allowed now"))
        return True

    def forward(self, bus: can.BusABC) -> None:
        stopping = self.server_state.stopping
        while not (stopping.is_set() or self.forward_stop.is_set()):
            try:
                message = bus.recv(_POLL_S)
            except can.CanError as err:
                _log.debug("socketcand bus receive failed: %s", err)
                return
            if message is None:
                continue
            element = format_frame(message)
            if element is None:
                continue
            try:
                self.reply(element)
            except OSError:
                # Gone, or not reading: end the connection; the element thread sees the end.
                with contextlib.suppress(OSError):
                    self.connection.shutdown(socket.SHUT_RDWR)
                return

    def stop_forwarding(self) -> None:
        forwarder, self.forwarder = self.forwarder, None
        if forwarder is not None:
            self.forward_stop.set()
            forwarder.join()

    def reply(self, element: str) -> None:
        with self.send_lock:
            self.connection.sendall(element.encode("ascii"))


class SocketcandServer(EmulatorBase):
    """socketcand on ``host:port`` (loopback, port 0 = the OS chooses), serving the named
    buses.

    Parameters
    ----------
    buses : mapping of str to callable
        Bus name (as in ``< open name >``) to a factory opening a python-can bus on it,
        e.g. ``{"can0": lambda: can.Bus(interface="virtual", channel="cell")}``; each
        client gets its own bus, shut down when it disconnects.
    host : str
    port : int

    A client: ``can.Bus(interface="socketcand", host=host, port=port, channel="can0")``.
    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    _noun: ClassVar[str] = "server"
    _article: ClassVar[str] = "a"

    def __init__(
        self, buses: Mapping[str, BusFactory], host: str = "127.0.0.1", port: int = 0
    ) -> None:
        for name in buses:
            if not _BUS_NAME.fullmatch(name):
                raise ValueError(f"bus names are 1 to {MAX_BUS_NAME_CHARS} printable, got {name!r}")
        super().__init__()
        self._buses = dict(buses)
        self._host = host
        self._port = port
        self._server: _Server | None = None

    def _open(self) -> list[Worker]:
        """Bind; the thread that accepts clients."""
        server = self._server = _Server((self._host, self._port), _Client)
        server.buses = self._buses
        server.stopping = self._stop
        server.malformed_commands = 0
        server.counter_lock = threading.Lock()
        return [("socketcand-server", lambda: server.serve_forever(poll_interval=_POLL_S))]

    def _interrupt(self) -> None:
        """Stop accepting; every client's thread sees the stop event within a poll."""
        assert self._server is not None
        self._server.shutdown()

    def _release(self) -> None:
        """Join every client's thread (``block_on_close``) and close the socket."""
        if self._server is not None:
            with contextlib.suppress(OSError):
                self._server.server_close()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        if self._server is None:
            raise self._not_started()
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    @property
    def malformed_commands(self) -> int:
        """Client elements answered with ``< error ... >`` because they did not parse."""
        if self._server is None:
            return 0
        with self._server.counter_lock:
            return self._server.malformed_commands
