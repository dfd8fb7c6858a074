"""A serial-line CAN adapter (SLCAN, the Lawicel ASCII protocol) bridging to a python-can bus.

The host side is what python-can's ``slcan`` interface drives through pyserial: a pty
(:class:`SlcanPtyDevice`, ``channel=device.path``) or a TCP socket
(:class:`SlcanSocketDevice`, ``channel=device.url``, pyserial's ``socket://`` URL). The
CAN side is any python-can bus (a ``virtual`` channel in tests, where the emulated sensor
lives). Commands end with ``\\r``; the adapter answers ``\\r`` (done) or ``\\a`` (error)::

    O          open the channel                    L   open listen-only
    C          close the channel                   Sn  bit rate code 0..8 (closed only)
    sXXYY      BTR0/BTR1 (closed only)             ''  (an empty command) nothing
    V          -> Vhhss\\r  hardware and software version (two decimal digits each)
    N          -> Nxxxx\\r  serial number
    F          -> Fxx\\r    status flags, then cleared (bit 3: data overrun)
    tIIIL..    standard frame: III 3 hex digits, L 0..8, 2 L hex digits of data -> z\\r
    TIIIIIIIIL..  extended frame (8 hex digits)                                  -> Z\\r
    rIIIL / RIIIIIIIIL   remote frames                                         -> z\\r / Z\\r

A command the current state does not allow (``O`` while open; ``C``, ``F`` and frames
while closed; frames while listen-only; ``S``/``s`` while open) is answered ``\\a``.
While open, every frame on the bus goes to the host as ``tIIIL..\\r`` (``T``, ``r``, ``R``
likewise); error and CAN FD frames have no SLCAN form and are not sent. When the host does
not read, lines queue up to :data:`MAX_OUTPUT_BYTES`; beyond that new ones are dropped and
the data-overrun flag is set, as an adapter's FIFO would.

The text protocol is pure functions (:func:`split_commands`, :func:`parse_command`,
:func:`format_frame`, ...) and :class:`SlcanSession` (the adapter's state); the device
classes only move bytes, from two threads each (host side, bus side).
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
import re
import select
import socket
import threading
import tty
from dataclasses import dataclass
from typing import ClassVar

import can

from ftbridge.errors import FtBridgeError
from ftbridge.sim_devices.lifecycle import EmulatorBase, Worker

_log = logging.getLogger(__name__)

OK = b"\r"
ERROR = b"\a"
#: Longest command accepted: ``T`` + 8 ID digits + length + 16 data digits is 26.
MAX_COMMAND_BYTES = 32
#: Bytes queued for a host that does not read before lines are dropped (data overrun).
MAX_OUTPUT_BYTES = 4096
#: Status flag bit of a data overrun (Lawicel ``F`` reply).
STATUS_DATA_OVERRUN = 0x08
#: How long device threads block before looking at the stop flag.
_POLL_S = 0.05


def _frame_layout(id_digits: int) -> re.Pattern[bytes]:
    """The rest of a frame line: ID digits, one length digit 0..8, data digits."""
    return re.compile(rb"(?P<id>[0-9A-Fa-f]{%d})(?P<dlc>[0-8])(?P<data>[0-9A-Fa-f]*)" % id_digits)


#: Per frame letter: (extended, remote, layout of the line after the letter).
_FRAMES = {
    ord("t"): (False, False, _frame_layout(3)),
    ord("T"): (True, False, _frame_layout(8)),
    ord("r"): (False, True, _frame_layout(3)),
    ord("R"): (True, True, _frame_layout(8)),
}
_BITRATE = re.compile(rb"S(?P<code>[0-8])")
_BTR = re.compile(rb"s(?P<btr>[0-9A-Fa-f]{4})")
_SERIAL_NUMBER = re.compile(r"[0-9A-Za-z]{4}")


class SlcanError(FtBridgeError, ValueError):
    """A command is not valid SLCAN."""


@dataclass(frozen=True, slots=True)
class Open:
    """``O`` (or ``L``: listen only)."""

    listen_only: bool = False


@dataclass(frozen=True, slots=True)
class Close:
    """``C``."""


@dataclass(frozen=True, slots=True)
class SetBitrate:
    """``Sn`` (``n`` = 0..8: 10 k, 20 k, 50 k, 100 k, 125 k, 250 k, 500 k, 800 k, 1 M)."""

    code: int


@dataclass(frozen=True, slots=True)
class SetBtr:
    """``sXXYY``: the SJA1000 bus timing registers."""

    btr0: int
    btr1: int


@dataclass(frozen=True, slots=True)
class Version:
    """``V``."""


@dataclass(frozen=True, slots=True)
class SerialNumber:
    """``N``."""


@dataclass(frozen=True, slots=True)
class StatusFlags:
    """``F``."""


@dataclass(frozen=True, slots=True)
class Empty:
    """A bare ``\\r`` (hosts send it to flush the line)."""


@dataclass(frozen=True, slots=True)
class Transmit:
    """``t``, ``T``, ``r`` or ``R``: one frame for the bus.

    Attributes
    ----------
    arbitration_id : int
    is_extended_id : bool
    is_remote_frame : bool
    dlc : int
        0..8; equals ``len(data)`` for a data frame.
    data : bytes
        Empty for a remote frame.
    """

    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    dlc: int
    data: bytes

    def to_message(self) -> can.Message:
        return can.Message(
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            dlc=self.dlc,
            data=None if self.is_remote_frame else self.data,
        )


Command = (
    Open | Close | SetBitrate | SetBtr | Version | SerialNumber | StatusFlags | Empty | Transmit
)
_LETTERS: dict[bytes, Command] = {
    b"O": Open(),
    b"L": Open(listen_only=True),
    b"C": Close(),
    b"V": Version(),
    b"N": SerialNumber(),
    b"F": StatusFlags(),
    b"": Empty(),
}


def split_commands(buffer: bytes) -> tuple[list[bytes], int]:
    """The complete commands at the start of ``buffer``, without their ``\\r``.

    Line feeds are ignored. An unterminated run longer than :data:`MAX_COMMAND_BYTES` is
    returned as a command of its own (it will not parse), so garbage cannot grow without
    bound.

    Returns
    -------
    commands : list of bytes
    used : int
        Bytes consumed; keep ``buffer[used:]`` for the next call.
    """
    commands: list[bytes] = []
    used = 0
    while True:
        end = buffer.find(b"\r", used)
        if end < 0:
            if len(buffer) - used > MAX_COMMAND_BYTES:
                commands.append(buffer[used:].replace(b"\n", b""))
                used = len(buffer)
            return commands, used
        commands.append(buffer[used:end].replace(b"\n", b""))
        used = end + 1


def parse_command(command: bytes) -> Command:
    """One host command (without its ``\\r``).

    Raises
    ------
    SlcanError
        If it is not one of the commands in the module docstring, well formed.
    """
    if command in _LETTERS:
        return _LETTERS[command]
    if match := _BITRATE.fullmatch(command):
        return SetBitrate(int(match["code"]))
    if match := _BTR.fullmatch(command):
        btr = int(match["btr"], 16)
        return SetBtr(btr >> 8, btr & 0xFF)
    if command and command[0] in _FRAMES:
        return _parse_frame(command)
    raise SlcanError(f"unknown command {command!r}")


def _parse_frame(command: bytes) -> Transmit:
    extended, remote, layout = _FRAMES[command[0]]
    match = layout.fullmatch(command, 1)
    if match is None:
        raise SlcanError(
            f"a frame is its letter, {8 if extended else 3} hex ID digits, a length 0..8 and "
            f"the data in hex, got {command!r}"
        )
    arbitration_id = int(match["id"], 16)
    if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
        raise SlcanError(f"ID {match['id'].decode()} is out of range in {command!r}")
    dlc = int(match["dlc"])
    if len(match["data"]) != (0 if remote else 2 * dlc):
        raise SlcanError(f"length {dlc} does not match the data of {command!r}")
    return Transmit(arbitration_id, extended, remote, dlc, bytes.fromhex(match["data"].decode()))


def format_frame(message: can.Message) -> bytes | None:
    """The line for a frame from the bus, or None if it has no SLCAN form (error, FD)."""
    if message.is_error_frame or message.is_fd or message.dlc > 8:
        return None
    if message.is_extended_id:
        head = f"{'R' if message.is_remote_frame else 'T'}{message.arbitration_id:08X}"
    else:
        head = f"{'r' if message.is_remote_frame else 't'}{message.arbitration_id:03X}"
    data = "" if message.is_remote_frame else bytes(message.data).hex().upper()
    return f"{head}{message.dlc}{data}\r".encode("ascii")


def format_version(hardware: int, software: int) -> bytes:
    """``Vhhss\\r``."""
    for name, value in (("hardware", hardware), ("software", software)):
        if not 0 <= value <= 99:
            raise ValueError(f"{name} version must be 0..99, got {value}")
    return f"V{hardware:02d}{software:02d}\r".encode("ascii")


def format_serial_number(serial_number: str) -> bytes:
    """``Nxxxx\\r``."""
    if not _SERIAL_NUMBER.fullmatch(serial_number):
        raise ValueError(f"a serial number is 4 letters or digits, got {serial_number!r}")
    return f"N{serial_number}\r".encode("ascii")


def format_status(flags: int) -> bytes:
    """``Fxx\\r``."""
    if not 0 <= flags <= 0xFF:
        raise ValueError(f"status flags are one byte, got {flags}")
    return f"F{flags:02X}\r".encode("ascii")


class SlcanSession:
    """The adapter's state: closed or open (listen-only or not), bit rate, status flags.

    Parameters
    ----------
    hardware_version, software_version : int
        Reported by ``V`` (0..99 each).
    serial_number : str
        Reported by ``N`` (4 letters or digits).
    """

    def __init__(
        self, hardware_version: int = 1, software_version: int = 0, serial_number: str = "FTB1"
    ) -> None:
        self._version = format_version(hardware_version, software_version)
        self._serial_number = format_serial_number(serial_number)
        self.is_open = False
        self.listen_only = False
        self.bitrate_code: int | None = None
        self.btr: tuple[int, int] | None = None
        self.status_flags = 0

    def reset(self) -> None:
        """Power-up state (a new host connection): closed, flags cleared."""
        self.is_open = False
        self.listen_only = False
        self.status_flags = 0

    def handle(self, command: Command) -> tuple[bytes, can.Message | None]:
        """The reply to ``command`` and the frame it puts on the bus, if any."""
        if isinstance(command, Empty):
            return OK, None
        if isinstance(command, Version):
            return self._version, None
        if isinstance(command, SerialNumber):
            return self._serial_number, None
        if isinstance(command, Open):
            if self.is_open:
                return ERROR, None
            self.is_open, self.listen_only = True, command.listen_only
            return OK, None
        if not self.is_open:
            return self._handle_closed(command), None
        if isinstance(command, Close):
            self.is_open = self.listen_only = False
            return OK, None
        if isinstance(command, StatusFlags):
            flags, self.status_flags = self.status_flags, 0
            return format_status(flags), None
        if isinstance(command, Transmit) and not self.listen_only:
            return (b"Z\r" if command.is_extended_id else b"z\r"), command.to_message()
        return ERROR, None

    def _handle_closed(self, command: Command) -> bytes:
        if isinstance(command, SetBitrate):
            self.bitrate_code = command.code
            return OK
        if isinstance(command, SetBtr):
            self.btr = (command.btr0, command.btr1)
            return OK
        return ERROR

    def from_bus(self, message: can.Message) -> bytes | None:
        """The line for a bus frame while the channel is open (None when closed or no form)."""
        return format_frame(message) if self.is_open else None

    def note_overrun(self) -> None:
        """A line was dropped because the host did not read."""
        self.status_flags |= STATUS_DATA_OVERRUN


class _SlcanBridge(EmulatorBase):
    """Moves bytes between a host link and a bus through a :class:`SlcanSession`.

    Subclasses provide the host link: :meth:`_open_host`, :meth:`_serve_host_once`
    (wait up to a poll interval, then read and write) and ``_release`` (close the host
    side), and hand received bytes to :meth:`_from_host`.
    """

    _noun: ClassVar[str] = "device"
    _article: ClassVar[str] = "a"

    def __init__(self, bus: can.BusABC, session: SlcanSession | None) -> None:
        super().__init__()
        self._bus = bus
        self._session = session or SlcanSession()
        self._lock = threading.Lock()  # session, output queue, host link
        self._output = bytearray()
        self._pending_input = b""
        self.malformed_commands = 0

    @abc.abstractmethod
    def _open_host(self) -> None: ...

    @abc.abstractmethod
    def _serve_host_once(self) -> None: ...

    @abc.abstractmethod
    def _write_host(self, data: bytes) -> int | None:
        """Write without blocking; bytes written, or None when no host is connected."""

    def _open(self) -> list[Worker]:
        """Open the host side; the host and bus threads."""
        self._open_host()
        return [("slcan-host", self._serve_host), ("slcan-bus", self._serve_bus)]

    @property
    def session(self) -> SlcanSession:
        return self._session

    def _serve_host(self) -> None:
        while not self._stop.is_set():
            self._serve_host_once()

    def _serve_bus(self) -> None:
        while not self._stop.is_set():
            try:
                message = self._bus.recv(_POLL_S)
            except can.CanError as err:
                _log.debug("slcan device: bus receive failed: %s", err)
                self._stop.wait(_POLL_S)
                continue
            if message is None:
                continue
            with self._lock:
                line = self._session.from_bus(message)
                if line is not None:
                    self._queue(line)

    def _from_host(self, data: bytes) -> None:
        """Follow the commands in ``data`` (which may end mid-command)."""
        commands, used = split_commands(self._pending_input + data)
        self._pending_input = (self._pending_input + data)[used:]
        for raw in commands:
            try:
                command = parse_command(raw)
            except SlcanError:
                self.malformed_commands += 1
                with self._lock:
                    self._queue(ERROR)
                continue
            with self._lock:
                reply, message = self._session.handle(command)
                self._queue(reply)
            if message is not None:
                try:
                    self._bus.send(message)
                except can.CanError as err:
                    _log.debug("slcan device: bus send failed: %s", err)

    def _queue(self, data: bytes) -> None:
        """Queue ``data`` for the host and write what the link takes (lock held)."""
        if len(self._output) + len(data) > MAX_OUTPUT_BYTES:
            self._session.note_overrun()
            return
        self._output += data
        self._flush()

    def _flush(self) -> None:
        """Write queued output without blocking (lock held)."""
        if not self._output:
            return
        written = self._write_host(bytes(self._output))
        if written is None:  # no host: nothing to deliver to
            self._output.clear()
        else:
            del self._output[:written]

    def _has_output(self) -> bool:
        with self._lock:
            return bool(self._output)


class SlcanPtyDevice(_SlcanBridge):
    """An SLCAN adapter on a pseudo-terminal: the host opens :attr:`path`.

    Parameters
    ----------
    bus : can.BusABC
        The CAN side; read and written, shut down by the caller.
    session : SlcanSession or None
        Version and serial number to report (defaults otherwise).
    """

    def __init__(self, bus: can.BusABC, session: SlcanSession | None = None) -> None:
        super().__init__(bus, session)
        self._master: int | None = None
        self._slave: int | None = None
        self._path: str | None = None

    @property
    def path(self) -> str:
        """The terminal the host opens, e.g. ``/dev/pts/3``."""
        if self._path is None:
            raise self._not_started()
        return self._path

    def _open_host(self) -> None:
        master, slave = self._master, self._slave = os.openpty()
        # Raw from the start, so nothing the host has not configured yet is echoed back.
        # The device keeps the slave open: the pty then survives the host closing it.
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._path = os.ttyname(slave)

    def _serve_host_once(self) -> None:
        master = self._master
        assert master is not None
        writers = [master] if self._has_output() else []
        readable, writable, _ = select.select([master], writers, [], _POLL_S)
        if writable:
            with self._lock:
                self._flush()
        if readable:
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                return
            self._from_host(data)

    def _write_host(self, data: bytes) -> int | None:
        assert self._master is not None
        try:
            return os.write(self._master, data)
        except BlockingIOError:
            return 0

    def _release(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None


class SlcanSocketDevice(_SlcanBridge):
    """An SLCAN adapter behind a TCP port: the host opens :attr:`url` (pyserial's
    ``socket://``). One host at a time; each connection starts from the power-up state.

    Parameters
    ----------
    bus : can.BusABC
        The CAN side; read and written, shut down by the caller.
    session : SlcanSession or None
    host : str
        Address to listen on (loopback).
    port : int
        0 lets the OS choose.
    """

    def __init__(
        self,
        bus: can.BusABC,
        session: SlcanSession | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        super().__init__(bus, session)
        self._address = (host, port)
        self._listener: socket.socket | None = None
        self._connection: socket.socket | None = None

    @property
    def url(self) -> str:
        """``socket://host:port`` for pyserial (python-can's slcan ``channel``)."""
        host, port = self._address_of(self._listener)
        return f"socket://{host}:{port}"

    def _open_host(self) -> None:
        self._listener = socket.create_server(self._address)

    def _serve_host_once(self) -> None:
        listener, connection = self._listener, self._connection
        assert listener is not None
        if connection is None:
            readable, _, _ = select.select([listener], [], [], _POLL_S)
            if readable:
                self._accept(listener)
            return
        writers = [connection] if self._has_output() else []
        readable, writable, _ = select.select([connection], writers, [], _POLL_S)
        if writable:
            with self._lock:
                self._flush()
        if readable:
            try:
                data = connection.recv(4096)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if data:
                self._from_host(data)
            else:
                self._disconnect()

    def _accept(self, listener: socket.socket) -> None:
        connection, _ = listener.accept()
        connection.setblocking(False)
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._connection = connection
            self._session.reset()
            self._output.clear()
        self._pending_input = b""

    def _disconnect(self) -> None:
        with self._lock:
            connection, self._connection = self._connection, None
            self._session.reset()
            self._output.clear()
        if connection is not None:
            connection.close()

    def _write_host(self, data: bytes) -> int | None:
        if self._connection is None:
            return None
        try:
            return self._connection.send(data)
        except BlockingIOError:
            return 0
        except OSError:  # the host went away; the host thread sees it on its next read
            return len(data)

    def _release(self) -> None:
        self._disconnect()
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()
            self._listener = None
