"""ATI Net F/T over Ethernet: calibration over HTTP or TCP 49151, RDT streaming over UDP.

The driver reads the counts-per-unit and the units from the device when it opens (and
again after every reconnect), never from constants: over HTTP (``/netftapi2.xml`` for the
active configuration and RDT rates, ``/netftcalapi.xml?index=<cfgcalsel>`` for the identity
of the calibration that configuration uses) or over TCP 49151 (READCALINFO). A box whose RDT
interface is disabled (``comrdte``) is refused with a clear error rather than left silent.
It then streams RDT records over UDP, real-time (one record per datagram) or buffered (N
per datagram), and hands each record to the pipeline as a
:class:`~ftbridge.drivers.base.Stamped` :class:`NetFtReading`.

- ``ft_sequence`` (the box's internal sample counter) drives gap, duplicate and reorder
  accounting. It advances at the internal rate (``runrate``), so at an RDT rate below it
  consecutive records differ by ``stride = floor(runrate / comrdtrate)``; the stride comes from
  ``/netftapi2.xml`` or, with the TCP calibration source, from the configuration.
- The receive thread drains the socket into a bounded queue; a slow consumer loses the
  oldest samples, counted in ``health().dropped``, never seconds of silent lag.
- The sensor is biased only when :meth:`NetFtDriver.bias` is called.
- After ``silence_timeout_s`` without a record the start command is sent again (the box
  answers whoever sent the last request); a socket error reopens everything with backoff.
"""

from __future__ import annotations

import contextlib
import functools
import http.client
import math
import select
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ftbridge import sample_core
from ftbridge.drivers.base import (
    Decoded,
    DriverBase,
    DriverError,
    DriverOptions,
    Stamped,
    slot_builder,
)
from ftbridge.drivers.netft_codec import (
    CALIBRATION_PAGE,
    CALINFO_RESPONSE,
    HTTP_PORT,
    RDT_PORT,
    RDT_RECORD,
    SEQUENCE_MODULUS,
    SETTINGS_PAGE,
    TCP_COMMAND_PORT,
    CalInfo,
    Counts,
    NetFtCalibration,
    NetFtCodecError,
    NetFtSettings,
    RdtCommand,
    RdtRecord,
    RdtRequest,
    RdtScaling,
    RdtStatus,
    TcpCommand,
    counts_to_si,
    decode_calinfo_response,
    decode_rdt_datagram,
    encode_rdt_request,
    encode_tcp_request,
    parse_netftapi2,
    parse_netftcalapi,
)
from ftbridge.drivers.udp_socket import (
    DEFAULT_RECEIVE_BUFFER_BYTES,
    KernelDrops,
    check_receive_buffer,
    compiled_receive,
    compiled_receive_batch,
    configure_receive,
    receive_into,
)
from ftbridge.errors import ConfigError

FloatArray = NDArray[np.float64]

#: Largest configuration page accepted over HTTP.
MAX_PAGE_BYTES = 1 << 20
#: Receive buffer: larger than any RDT datagram (40 records are 1440 bytes).
_DATAGRAM_BUFFER_BYTES = 65536

CalibrationSource = Literal["http", "tcp"]
StreamMode = Literal["realtime", "buffered"]


def _check_port(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 65536:
        raise ConfigError(f"netft.{name} must be a port number in 1..65535, got {value!r}")


@dataclass(frozen=True, slots=True)
class NetFtConfig:
    """Where the box is and how to stream from it (validated on construction).

    Parameters
    ----------
    host : str
        Address of the box.
    rdt_port, http_port, tcp_port : int
        UDP RDT port (49152), HTTP port (80), TCP command port (49151).
    calibration_source : {"http", "tcp"}
        Read counts-per-unit from the XML pages or with READCALINFO.
    mode : {"realtime", "buffered"}
        One record per datagram, or ``comrdtbsiz`` records per datagram.
    ft_sequence_stride : int or None
        ``ft_sequence`` increment per RDT record (internal rate / RDT rate). None derives it
        from ``/netftapi2.xml``; required with ``calibration_source="tcp"``.
    io_timeout_s : float
        Timeout of the HTTP and TCP calibration reads (also the longest ``close()`` waits
        for a reconnect that is reading the calibration).
    receive_buffer_bytes : int
        ``SO_RCVBUF`` requested for the RDT socket: how long the receive thread may be
        starved (by a busy machine) before the kernel drops datagrams (default
        :data:`~ftbridge.drivers.udp_socket.DEFAULT_RECEIVE_BUFFER_BYTES`, 4 MiB). Linux caps
        it at ``net.core.rmem_max``; the size granted is in
        :attr:`NetFtDriver.receive_buffer_bytes`, the datagrams the kernel dropped in
        ``health().kernel_dropped``.
    options : DriverOptions
        Queue, silence and backoff settings of the receive thread.
    """

    host: str
    rdt_port: int = RDT_PORT
    http_port: int = HTTP_PORT
    tcp_port: int = TCP_COMMAND_PORT
    calibration_source: CalibrationSource = "http"
    mode: StreamMode = "realtime"
    ft_sequence_stride: int | None = None
    io_timeout_s: float = 2.0
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES
    options: DriverOptions = field(default_factory=DriverOptions)

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise ConfigError(f"netft.host must be a non-empty address, got {self.host!r}")
        for name in ("rdt_port", "http_port", "tcp_port"):
            _check_port(name, getattr(self, name))
        if self.calibration_source not in ("http", "tcp"):
            raise ConfigError(
                f"netft.calibration_source must be 'http' or 'tcp', got {self.calibration_source!r}"
            )
        if self.mode not in ("realtime", "buffered"):
            raise ConfigError(f"netft.mode must be 'realtime' or 'buffered', got {self.mode!r}")
        stride = self.ft_sequence_stride
        if stride is not None and (
            isinstance(stride, bool) or not isinstance(stride, int) or stride < 1
        ):
            raise ConfigError(f"netft.ft_sequence_stride must be an integer >= 1, got {stride!r}")
        if stride is None and self.calibration_source == "tcp":
            raise ConfigError(
                "netft.ft_sequence_stride is required with calibration_source='tcp' "
                "(READCALINFO carries no rates): set it to internal rate / RDT rate, "
                "e.g. 7 for 1000 Hz on a 7000 Hz box"
            )
        timeout = self.io_timeout_s
        if isinstance(timeout, bool) or not isinstance(timeout, int | float):
            raise ConfigError(f"netft.io_timeout_s must be a positive number, got {timeout!r}")
        if not 0 < timeout < math.inf:
            raise ConfigError(f"netft.io_timeout_s must be a positive number, got {timeout!r}")
        check_receive_buffer("netft.receive_buffer_bytes", self.receive_buffer_bytes)
        if not isinstance(self.options, DriverOptions):
            raise ConfigError(f"netft.options must be DriverOptions, got {self.options!r}")


#: ``RdtStatus`` bits as plain ints: IntFlag arithmetic costs microseconds per sample.
_SATURATION_BIT = int(RdtStatus.SATURATION)
_MONITOR_CONDITION_BIT = int(RdtStatus.MONITOR_CONDITION)


@dataclass(frozen=True, slots=True, eq=False)
class NetFtReading:
    """One RDT record and its wrench.

    Attributes
    ----------
    record : RdtRecord
        As received: sequences, status word, raw counts.
    wrench : ndarray, shape (6,)
        ``[Fx, Fy, Fz]`` in N, ``[Tx, Ty, Tz]`` in N*m, scaled with the device's own
        counts-per-unit and units.
    """

    record: RdtRecord
    wrench: FloatArray

    @property
    def counts(self) -> tuple[int, ...]:
        """Fx, Fy, Fz, Tx, Ty, Tz counts as received."""
        return self.record.counts

    @property
    def status(self) -> int:
        """The RDT status word."""
        return self.record.status

    @property
    def healthy(self) -> bool:
        """True when the status word is 0 (any set bit is a latched fault)."""
        return self.record.status == 0

    @property
    def saturated(self) -> bool:
        """True when bit 17 is set: a transducer gauge saturated, or an A/D error."""
        return self.record.status & _SATURATION_BIT != 0

    @property
    def monitor_condition(self) -> bool:
        """True when bit 16 is set: a monitor condition (threshold) tripped and is latched
        until :meth:`NetFtDriver.reset_threshold_latch`."""
        return self.record.status & _MONITOR_CONDITION_BIT != 0

    @property
    def temp_c(self) -> None:
        """None: an RDT record carries no temperature."""
        return None


#: How the compiled batch read builds the samples (``DriverBase._hand_over``).
_BUILDERS = (slot_builder(RdtRecord), slot_builder(NetFtReading), slot_builder(Stamped))


def rdt_saturated(status: int) -> bool:
    """Whether an RDT status word has the saturation bit (bit 17)."""
    return status & _SATURATION_BIT != 0


def _http_get(host: str, port: int, path: str, timeout_s: float) -> bytes:
    connection = http.client.HTTPConnection(host, port, timeout=timeout_s)
    try:
        connection.request("GET", path)
        response = connection.getresponse()
        body = response.read(MAX_PAGE_BYTES + 1)
    except (OSError, http.client.HTTPException) as err:
        raise DriverError(f"GET http://{host}:{port}{path} failed: {err}") from err
    finally:
        connection.close()
    if response.status != 200:
        raise DriverError(f"GET http://{host}:{port}{path} answered {response.status}")
    if len(body) > MAX_PAGE_BYTES:
        raise DriverError(f"GET http://{host}:{port}{path}: page larger than {MAX_PAGE_BYTES}")
    return body


def _indexed(page: str, index: int | None) -> str:
    return page if index is None else f"{page}?index={index}"


def fetch_settings(
    host: str, port: int = HTTP_PORT, timeout_s: float = 2.0, index: int | None = None
) -> NetFtSettings:
    """Read ``/netftapi2.xml`` (configuration, units, RDT rate and buffer size).

    Parameters
    ----------
    index : int or None
        Configuration (0..15) whose ``cfg*`` elements the page describes; None: the active.

    Raises
    ------
    DriverError
        The page could not be read or is malformed.
    """
    path = _indexed(SETTINGS_PAGE, index)
    body = _http_get(host, port, path, timeout_s)
    try:
        return parse_netftapi2(body)
    except NetFtCodecError as err:
        raise DriverError(f"{host}:{port}{path} is malformed: {err}") from err


def fetch_calibration(
    host: str, port: int = HTTP_PORT, timeout_s: float = 2.0, index: int | None = None
) -> NetFtCalibration:
    """Read ``/netftcalapi.xml`` (serial, part number, calibration counts and ranges).

    Parameters
    ----------
    index : int or None
        Calibration (0..15) to read (``cfgcalsel`` of a configuration); None: the active.

    Raises
    ------
    DriverError
        The page could not be read or is malformed.
    """
    path = _indexed(CALIBRATION_PAGE, index)
    body = _http_get(host, port, path, timeout_s)
    try:
        return parse_netftcalapi(body)
    except NetFtCodecError as err:
        raise DriverError(f"{host}:{port}{path} is malformed: {err}") from err


def fetch_calinfo(host: str, port: int = TCP_COMMAND_PORT, timeout_s: float = 2.0) -> CalInfo:
    """READCALINFO over the TCP command interface.

    Raises
    ------
    DriverError
        No connection, no complete answer within ``timeout_s``, or a malformed answer.
    """
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as connection:
            connection.sendall(encode_tcp_request(TcpCommand.READCALINFO))
            reply = bytearray()
            while len(reply) < CALINFO_RESPONSE.size:
                chunk = connection.recv(CALINFO_RESPONSE.size - len(reply))
                if not chunk:
                    raise DriverError(
                        f"{host}:{port} closed after {len(reply)} of "
                        f"{CALINFO_RESPONSE.size} READCALINFO bytes"
                    )
                reply += chunk
    except OSError as err:
        raise DriverError(f"READCALINFO from {host}:{port} failed: {err}") from err
    try:
        return decode_calinfo_response(bytes(reply))
    except NetFtCodecError as err:
        raise DriverError(f"READCALINFO from {host}:{port} is malformed: {err}") from err


def stride_from_settings(settings: NetFtSettings) -> int:
    """``ft_sequence`` increment per RDT record: ``floor(runrate / comrdtrate)``.

    The box sends every n-th internal sample with ``n = floor(runrate / rate)``. Whether
    ``comrdtrate`` shows the rate asked for or ``floor(runrate / n)``, the floor gives ``n``
    back for every integer rate (enumerated over 1..7000 Hz); rounding does not (292 for
    291 at 24 Hz), and would miscount long losses.
    """
    if settings.internal_rate_hz is None:
        raise DriverError(
            "netftapi2.xml has no <runrate>: set NetFtConfig.ft_sequence_stride "
            "(internal rate / RDT rate)"
        )
    if settings.rdt_rate_hz <= 0 or settings.internal_rate_hz < settings.rdt_rate_hz:
        raise DriverError(
            f"netftapi2.xml rates are inconsistent: runrate {settings.internal_rate_hz} Hz, "
            f"comrdtrate {settings.rdt_rate_hz} Hz"
        )
    return settings.internal_rate_hz // settings.rdt_rate_hz


class NetFtDriver(DriverBase[bytes, NetFtReading]):
    """Net F/T RDT client: see the module docstring.

    Parameters
    ----------
    config : NetFtConfig
        Nothing is sent or read before :meth:`start`.

    Examples
    --------
    >>> with NetFtDriver(NetFtConfig(host="192.168.1.1")) as sensor:  # doctest: +SKIP
    ...     sample = sensor.recv(timeout_s=1.0)
    """

    malformed_input_errors = (NetFtCodecError,)
    pollable = True

    def __init__(self, config: NetFtConfig) -> None:
        super().__init__(
            f"netft@{config.host}:{config.rdt_port}",
            options=config.options,
            sequence_modulus=SEQUENCE_MODULUS,
        )
        self._config = config
        self._transport_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._receive_buffer_bytes = 0
        self._kernel_drops = KernelDrops()
        self._arrival: int | None = None  # the kernel's stamp of the datagram last read
        self._poller: select.poll | None = None
        self._buffer = bytearray(_DATAGRAM_BUFFER_BYTES)
        self._view = memoryview(self._buffer)
        self._scaling: RdtScaling | None = None
        self._settings: NetFtSettings | None = None
        self._calibration: NetFtCalibration | None = None
        self._calinfo: CalInfo | None = None
        self._streaming = True
        start = (
            RdtCommand.START_REALTIME if config.mode == "realtime" else RdtCommand.START_BUFFERED
        )
        self._start_request = encode_rdt_request(RdtRequest(start, 0))
        core = sample_core.compiled()
        # The compiled twin of the real-time record's decode (ftbridge.sample_core), or None.
        self._core_record = None if core is None else core.rdt_record
        self._core_receive = None if core is None else compiled_receive(core)
        # Every pending datagram read, stamped and decoded in one compiled call (pulled).
        self._core_batch = None if core is None else compiled_receive_batch(core)
        #: ``_core_batch`` bound to the open socket (None while there is none).
        self._batch_read: Callable[..., Any] | None = None

    # --- what was read from the device -----------------------------------------------

    @property
    def config(self) -> NetFtConfig:
        return self._config

    @property
    def receive_buffer_bytes(self) -> int:
        """``SO_RCVBUF`` the kernel granted the RDT socket (0 before the first open)."""
        return self._receive_buffer_bytes

    @property
    def scaling(self) -> RdtScaling:
        """The counts-per-unit and units read from the device (after :meth:`start`)."""
        if self._scaling is None:
            raise DriverError(f"{self._name}: the calibration is read by start()")
        return self._scaling

    @property
    def settings(self) -> NetFtSettings | None:
        """``/netftapi2.xml`` as read at the last open (None with the TCP source)."""
        return self._settings

    @property
    def calibration(self) -> NetFtCalibration | None:
        """``/netftcalapi.xml`` as read at the last open (None with the TCP source)."""
        return self._calibration

    @property
    def calinfo(self) -> CalInfo | None:
        """The READCALINFO answer of the last open (None with the HTTP source)."""
        return self._calinfo

    # --- commands --------------------------------------------------------------------

    def start_streaming(self) -> None:
        """Send the start command again (after :meth:`stop_streaming`)."""
        self._streaming = True
        self._expect_input_from_now()
        self._send(self._start_request)

    def stop_streaming(self) -> None:
        """Tell the box to stop; silence is then not treated as a fault."""
        self._streaming = False
        self._send(encode_rdt_request(RdtRequest(RdtCommand.STOP, 0)))

    def bias(self) -> None:
        """Set the software bias: the box subtracts its current reading from then on."""
        self._send(encode_rdt_request(RdtRequest(RdtCommand.SET_SOFTWARE_BIAS, 0)))

    def reset_threshold_latch(self) -> None:
        """Clear the latched status bits."""
        self._send(encode_rdt_request(RdtRequest(RdtCommand.RESET_THRESHOLD_LATCH, 0)))

    def _send(self, request: bytes) -> None:
        with self._transport_lock:
            if self._sock is None:
                raise DriverError(
                    f"{self._name} is not connected (not started, closed or reconnecting)"
                )
            try:
                self._sock.send(request)
            except OSError as err:
                raise DriverError(f"{self._name}: sending a request failed: {err}") from err

    # --- DriverBase hooks ------------------------------------------------------------

    def _transport_fileno(self) -> int | None:
        sock = self._sock
        return None if sock is None else sock.fileno()

    def _read_device_calibration(self) -> None:
        c = self._config
        if c.calibration_source == "http":
            settings = fetch_settings(c.host, c.http_port, c.io_timeout_s)
            if settings.rdt_enabled is False:
                raise DriverError(
                    f"{self._name}: RDT is disabled on the box (comrdte); enable it on the "
                    "box's Communications page or with comm.cgi?comrdte=1"
                )
            # The calibration the active configuration uses, as ATI's own clients read it.
            self._calibration = fetch_calibration(
                c.host, c.http_port, c.io_timeout_s, index=settings.calibration_index
            )
            self._settings = settings
            self._scaling = settings.scaling
            stride = c.ft_sequence_stride or stride_from_settings(settings)
            self._configure_sequence(stride=stride, counter_rate_hz=settings.internal_rate_hz)
        else:
            assert c.ft_sequence_stride is not None  # NetFtConfig requires it for "tcp"
            self._calinfo = fetch_calinfo(c.host, c.tcp_port, c.io_timeout_s)
            self._scaling = self._calinfo.scaling
            self._configure_sequence(stride=c.ft_sequence_stride, counter_rate_hz=None)

    def _open_transport(self) -> None:
        self._read_device_calibration()
        family, _, _, _, address = socket.getaddrinfo(
            self._config.host, self._config.rdt_port, type=socket.SOCK_DGRAM
        )[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._receive_buffer_bytes = configure_receive(sock, self._config.receive_buffer_bytes)
            self._kernel_drops.new_socket()
            sock.setblocking(False)
            # A connected UDP socket only hears the box, and learns of ICMP "port
            # unreachable" as ConnectionRefusedError (a transport error: reopen).
            sock.connect(address)
            poller = select.poll()
            poller.register(sock, select.POLLIN)
        except OSError:
            sock.close()
            raise
        batch = self._core_batch
        with self._transport_lock:
            self._sock = sock
            self._poller = poller
            if batch is not None and self._scaling is not None:
                # what stays the same until the next reopen, bound once
                self._batch_read = functools.partial(
                    batch,
                    sock.fileno(),
                    self._buffer,
                    self._kernel_drops,
                    self._scaling.si_per_count,
                    _BUILDERS,
                    self._tracker,
                    self._counter_rate_hz,
                )
        if self._streaming:
            self._send(self._start_request)

    def _read_raw(self, timeout_s: float) -> bytes | None:
        sock, poller = self._sock, self._poller
        if sock is None or poller is None:
            raise DriverError(f"{self._name} has no open socket")
        receive = self._core_receive
        if receive is not None:  # the compiled twin of receive_into: None, not an exception
            got = receive(sock.fileno(), self._buffer, self._kernel_drops)
            if got is None:
                if timeout_s <= 0 or not poller.poll(math.ceil(timeout_s * 1000)):
                    return None
                got = receive(sock.fileno(), self._buffer, self._kernel_drops)
                if got is None:
                    return None
            size, self._arrival = got
            return bytes(self._view[:size])
        try:
            received = receive_into(sock, self._buffer, self._kernel_drops)
        except BlockingIOError:
            if timeout_s <= 0 or not poller.poll(math.ceil(timeout_s * 1000)):
                return None
            try:
                received = receive_into(sock, self._buffer, self._kernel_drops)
            except BlockingIOError:
                return None
        self._arrival = received.arrival_ns
        return bytes(self._view[: received.size])

    def _last_arrival_ns(self) -> int | None:
        return self._arrival

    def drain(self) -> list[Stamped[NetFtReading]]:
        """Every unread sample, oldest first, without waiting.

        Pulled, with the compiled core: every datagram waiting (up to ``drain_batch``) is
        read, stamped and decoded in one call, which also takes the sequence check's common
        case (the next record in order), and the batch is counted once
        (:meth:`DriverBase._hand_over`); the same samples and counters as the receive step.
        """
        read = self._batch_read
        if read is None or not self._reads_directly():
            return super().drain()
        try:
            got = read(self._last_stamp_ns, self._options.drain_batch)
        except Exception as err:  # as the receive step in the caller's thread: it failed
            self._fail(err)
            return []
        if got is None:  # not its fast case (the scaling's type): the receive step reads
            return super().drain()
        return self._hand_over(*got)

    def _kernel_dropped(self) -> int:
        return self._kernel_drops.total

    def _decode(self, raw: bytes) -> list[Decoded[NetFtReading]]:
        scaling = self.scaling
        if self._core_record is not None:
            record = self._core_record(raw, scaling.si_per_count)
            if record is not None:  # None: not one record (the general decode below)
                rdt_seq, ft_seq, status, core_counts, core_wrench = record
                return [
                    Decoded(
                        ft_seq,
                        NetFtReading(RdtRecord(rdt_seq, ft_seq, status, core_counts), core_wrench),
                    )
                ]
        if len(raw) == RDT_RECORD.size:  # real-time mode: one record a datagram
            v = RDT_RECORD.unpack(raw)
            counts: Counts = v[3:]
            # F = counts_F / cpf * u_F,  T = counts_T / cpt * u_T (as counts_to_si)
            wrench = np.array(counts, dtype=np.float64)
            wrench *= scaling.si_per_count
            return [Decoded(v[1], NetFtReading(RdtRecord(v[0], v[1], v[2], counts), wrench))]
        return [
            Decoded(record.ft_sequence, NetFtReading(record, counts_to_si(record.counts, scaling)))
            for record in decode_rdt_datagram(raw)
        ]

    def _close_transport(self) -> None:
        with self._transport_lock:
            sock, self._sock, self._poller = self._sock, None, None
            self._batch_read = None
        if sock is None:
            return
        with contextlib.suppress(OSError):  # the box is gone or unreachable: nothing to stop
            sock.send(encode_rdt_request(RdtRequest(RdtCommand.STOP, 0)))
        sock.close()

    def _restart(self) -> None:
        self._send(self._start_request)

    def _wants_input(self) -> bool:
        return self._streaming
