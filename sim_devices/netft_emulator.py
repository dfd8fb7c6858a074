"""An ATI Net F/T box on loopback: RDT over UDP, its XML pages and configuration CGIs over
HTTP, READCALINFO and READFT over TCP; every wire format formatted and parsed with
:mod:`ftbridge.drivers.netft_codec`.

The device side is :class:`RdtStream`, a state machine with no sockets: requests go in,
datagrams that are due at a given time come out. The box's configuration, its pages and
CGIs are :class:`~ftbridge.sim_devices.netft_web.NetFtWeb`. :class:`NetFtEmulator` serves
both from three threads. docs/netft.md lists what is modelled and what is answered
generically.

Device model
------------
- The box samples internally at ``internal_rate_hz`` (7000 Hz). ``ft_sequence`` is the
  index of an internal sample since power-up (it starts at ``initial_ft_sequence`` and wraps
  at 2**32); the sample with index ``f`` is taken at the device time
  ``t = power_up_s + (f - initial_ft_sequence) / internal_rate_hz``, in host monotonic
  seconds, so several in-process emulators share one clock.
- RDT output carries every ``stride``-th internal sample (``internal_rate_hz / rdt_rate_hz``
  at power-up, ``floor(internal_rate_hz / comrdtrate)`` after ``comm.cgi``).
  Records are paced from that schedule: each wake-up sends however many are due, so the
  long-run rate is exact whatever the sleep granularity. A sender that fell further behind
  than ``max_burst_s`` skips the excess (counted in ``late_records``), as a late box loses
  samples rather than bursting. A start request from the client that arrives while
  records are due (or buffered but not sent) restarts the stream without them, counted in
  ``restart_lost_records`` as the client's ``ft_sequence`` step over the restart shows them.
- One client at a time: each start request makes its sender (or the destination an extended
  request names) the client, restarts ``rdt_sequence`` at 1 and starts real-time (one record
  per datagram) or buffered (``comrdtbsiz`` records per datagram) output; ``sample_count`` >
  0 stops after that many records. Stop ends the stream. Bias stores the current (unbiased)
  counts and subtracts them from every later record. A saturated reading (the source says
  so, or a count clips at the int32 limits) sets and latches ``SATURATION | ERROR`` (bits 17
  and 31) in the status word until a reset-threshold-latch request; so does a tripped
  monitor condition (``moncon.cgi``) with ``MONITOR_CONDITION | ERROR`` (bits 16 and 31).
  Multi-unit requests are not modelled and are ignored (counted); so are start requests
  while RDT is disabled (``comrdte``).
- The wrench comes from a :class:`WrenchSource` in N and N*m; the box quantises it with the
  counts-per-unit and units of its active configuration. A change of configuration, rate or
  buffer size through the CGIs takes effect at the next start request.

For latency measurements :meth:`NetFtEmulator.log_sends` notes when each datagram was sent
(:mod:`ftbridge.sim_devices.send_log`); the wire format is unchanged.

Fault hooks for tests: :meth:`NetFtEmulator.skip_next` (records produced but never sent:
the driver sees an ``ft_sequence`` gap), :meth:`NetFtEmulator.duplicate_next` and
:meth:`NetFtEmulator.inject_datagram` (any bytes to the current client).
"""

from __future__ import annotations

import http.server
import logging
import math
import select
import socket
import socketserver
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol, cast
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.netft_codec import (
    INT32_MAX,
    INT32_MIN,
    RDT_RECORD,
    SEQUENCE_MODULUS,
    SYS_COMMAND_BIAS,
    SYS_COMMAND_CLEAR_LATCH,
    TCP_REQUEST,
    CalInfo,
    Counts,
    ForceUnit,
    NetFtCalibration,
    NetFtCodecError,
    NetFtSettings,
    RdtCommand,
    RdtRecord,
    RdtRequest,
    RdtScaling,
    RdtStatus,
    ReadFtResponse,
    TcpCommand,
    TorqueUnit,
    decode_rdt_request,
    decode_readft_request,
    decode_tcp_request,
    encode_calinfo_response,
    encode_rdt_datagram,
    encode_readft_response,
    encode_write_response,
    si_to_counts,
)
from ftbridge.sim_devices.faults import DatagramFaults
from ftbridge.sim_devices.lifecycle import Address, EmulatorBase, Worker
from ftbridge.sim_devices.netft_web import (
    ABOVE,
    INT16_MAX,
    CalibrationSlot,
    Identity,
    NetFtWeb,
    RdtRuntime,
    RdtSettings,
)
from ftbridge.sim_devices.send_log import RdtSendLog

FloatArray = NDArray[np.float64]

_log = logging.getLogger(__name__)

#: How long the server threads block before looking at the stop flag.
_POLL_S = 0.05


class WrenchSource(Protocol):
    """What the emulated sensor measures.

    The virtual cell's world model implements this; tests use small deterministic classes.
    """

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        """The wrench at device time ``t_s`` (host monotonic seconds).

        Returns
        -------
        wrench : ndarray, shape (6,)
            ``[Fx, Fy, Fz]`` in N, ``[Tx, Ty, Tz]`` in N*m, in the sensor frame.
        saturated : bool
            True if the simulated gauges are out of range at ``t_s``.
        """
        ...


@dataclass(frozen=True, slots=True)
class NetFtEmulatorConfig:
    """The emulated box: addresses, rates and calibration (validated on construction).

    Parameters
    ----------
    host : str
        IPv4 address every server binds to (loopback in tests).
    rdt_port, http_port, tcp_port : int
        0 lets the OS choose (tests); the box's own ports are 49152, 80 and 49151.
    rdt_rate_hz : int
        RDT output rate; must divide ``internal_rate_hz``.
    internal_rate_hz : int
        Internal sample rate, at which ``ft_sequence`` advances.
    rdt_buffer_size : int
        Records per datagram in buffered mode (1..40 on the box).
    scaling : RdtScaling
        Counts per unit and units, served in the pages and READCALINFO.
    max_ranges : tuple of six float
        Calibrated ranges in the configured units (``cfgmr``, ``calmr``).
    serial, part_number : str
        Calibration identity (``calsn``, ``calpn``).
    initial_ft_sequence : int
        ``ft_sequence`` at power-up (set near 2**32 to exercise the wrap).
    max_burst_s : float
        Largest backlog the sender catches up on at once; older due records are skipped.
    configuration_name, product_name : str
        ``cfgnam`` of configuration 0 (active at power-up) and ``prodname``.

    These are the box's state at power-up; its CGIs change it afterwards
    (:mod:`ftbridge.sim_devices.netft_web`).
    """

    host: str = "127.0.0.1"
    rdt_port: int = 0
    http_port: int = 0
    tcp_port: int = 0
    rdt_rate_hz: int = 1000
    internal_rate_hz: int = 7000
    rdt_buffer_size: int = 10
    scaling: RdtScaling = field(
        default_factory=lambda: RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M)
    )
    max_ranges: tuple[float, ...] = (1000.0, 1000.0, 2500.0, 120.0, 120.0, 120.0)
    serial: str = "FT-EMU-0001"
    part_number: str = "SI-1000-120"
    initial_ft_sequence: int = 0
    max_burst_s: float = 0.05
    configuration_name: str = "ftbridge"
    product_name: str = "Net F/T"

    def __post_init__(self) -> None:
        for name in ("rdt_port", "http_port", "tcp_port"):
            port = getattr(self, name)
            if not isinstance(port, int) or not 0 <= port < 65536:
                raise ValueError(f"{name} must be 0..65535, got {port!r}")
        if self.internal_rate_hz < 1:
            raise ValueError(f"internal_rate_hz must be >= 1, got {self.internal_rate_hz}")
        rate = self.rdt_rate_hz
        if not 1 <= rate <= self.internal_rate_hz or self.internal_rate_hz % rate:
            raise ValueError(
                f"rdt_rate_hz must divide internal_rate_hz ({self.internal_rate_hz} Hz), "
                f"got {rate!r}: the box outputs every n-th internal sample"
            )
        if not 1 <= self.rdt_buffer_size <= 40:
            raise ValueError(f"rdt_buffer_size must be 1..40, got {self.rdt_buffer_size}")
        if len(self.max_ranges) != 6:
            raise ValueError(f"max_ranges must be six numbers, got {self.max_ranges!r}")
        if not 0 <= self.initial_ft_sequence < SEQUENCE_MODULUS:
            raise ValueError(
                f"initial_ft_sequence must be a uint32, got {self.initial_ft_sequence}"
            )
        if not 0 < self.max_burst_s < math.inf:
            raise ValueError(f"max_burst_s must be positive, got {self.max_burst_s}")

    @property
    def stride(self) -> int:
        """``ft_sequence`` increment per RDT record."""
        return self.internal_rate_hz // self.rdt_rate_hz

    def settings(self) -> NetFtSettings:
        """What ``/netftapi2.xml`` says at power-up."""
        return NetFtSettings(
            scaling=self.scaling,
            rdt_rate_hz=self.rdt_rate_hz,
            max_ranges=self.max_ranges,
            rdt_buffer_size=self.rdt_buffer_size,
            internal_rate_hz=self.internal_rate_hz,
            calibration_serial=self.serial,
            active_configuration=0,
            calibration_index=0,
            configuration_name=self.configuration_name,
            rdt_enabled=True,
            product_name=self.product_name,
        )

    def calibration(self) -> NetFtCalibration:
        """What ``/netftcalapi.xml`` says at power-up."""
        return NetFtCalibration(self.serial, self.part_number, self.scaling, self.max_ranges)

    def web(self) -> NetFtWeb:
        """The box's configuration state at power-up: calibration 0 is this one, used by
        configuration 0, which is active."""
        s = self.scaling
        calibration = CalibrationSlot(
            self.serial,
            self.part_number,
            s.counts_per_force,
            s.counts_per_torque,
            s.force_unit,
            s.torque_unit,
            self.max_ranges,
        )
        return NetFtWeb(
            calibration,
            self.internal_rate_hz,
            self.stride,
            self.rdt_buffer_size,
            self.configuration_name,
            Identity(product_name=self.product_name),
        )


@dataclass(frozen=True, slots=True)
class EmulatorStats:
    """Counters of the emulated box."""

    requests: int
    malformed_requests: int
    ignored_requests: int
    records_sent: int
    datagrams_sent: int
    records_skipped: int
    late_records: int
    restart_lost_records: int
    calinfo_requests: int
    readft_requests: int
    cgi_requests: int
    ignored_cgi_parameters: int
    refused_records: int


_SATURATED = int(RdtStatus.SATURATION | RdtStatus.ERROR)
_MONITOR_TRIPPED = int(RdtStatus.MONITOR_CONDITION | RdtStatus.ERROR)


class RdtStream:
    """The box's RDT state machine, without sockets or a clock of its own.

    ``handle`` applies a request at time ``now_s``; ``due`` returns the client and the
    datagrams due by ``now_s``; ``next_due_s`` says when the next one will be;
    ``configure`` takes the configuration the CGIs changed. Not thread-safe:
    :class:`NetFtEmulator` calls it under one lock.
    """

    def __init__(
        self,
        config: NetFtEmulatorConfig,
        source: WrenchSource,
        power_up_s: float,
        settings: RdtSettings | None = None,
    ):
        self._config = config
        self._source = source
        self._power_up_s = power_up_s
        self._next_settings = settings or config.web().rdt_settings()
        self._settings = self._next_settings
        self._monitor = self._settings.monitor
        self._peak_logging = self._settings.peak_logging
        self.client: Address | None = None
        self.command: RdtCommand = RdtCommand.STOP
        self.bias_counts: Counts = (0, 0, 0, 0, 0, 0)
        self.latched_status = 0
        self.tripped_conditions = 0  # bit i: monitor condition i tripped since the reset
        self.tripped_output = 0  # the output codes of the tripped conditions, or-ed
        self.peak_max: list[int] = [0] * 6
        self.peak_min: list[int] = [0] * 6
        self._next_f = 0  # internal sample index (unwrapped) of the next record
        self._rdt_sequence = 1
        self._remaining: int | None = None
        self._pending: list[RdtRecord] = []
        self._skip = 0
        self._duplicate = 0
        self.records_sent = 0
        self.datagrams_sent = 0
        self.records_skipped = 0
        self.late_records = 0
        self.restart_lost_records = 0
        self.ignored_requests = 0

    @property
    def _stride(self) -> int:
        return self._settings.stride

    @property
    def _max_burst(self) -> int:
        # max_burst_s in records: t_max * internal_rate / stride
        rate = self._config.internal_rate_hz / self._stride
        return max(1, int(self._config.max_burst_s * rate))

    def configure(self, settings: RdtSettings) -> None:
        """Adopt the configuration: monitor conditions and peak logging at once, the rest at
        the next start."""
        self._next_settings = settings
        self._monitor = settings.monitor
        self._peak_logging = settings.peak_logging

    def runtime(self) -> RdtRuntime:
        """What the pages report of the stream."""
        return RdtRuntime(
            self.latched_status,
            tuple(self.peak_max),
            tuple(self.peak_min),
            self.tripped_conditions,
            self.tripped_output,
        )

    # --- device clock ------------------------------------------------------------------

    def sample_index(self, now_s: float) -> int:
        """Unwrapped index of the latest internal sample taken by ``now_s``."""
        # f = f0 + floor((t - t_power_up) * internal_rate)
        elapsed = max(0.0, now_s - self._power_up_s)
        return self._config.initial_ft_sequence + math.floor(
            elapsed * self._config.internal_rate_hz
        )

    def sample_time_s(self, index: int) -> float:
        """Device time of the internal sample with unwrapped index ``index``."""
        # t = t_power_up + (f - f0) / internal_rate
        return (
            self._power_up_s
            + (index - self._config.initial_ft_sequence) / self._config.internal_rate_hz
        )

    def unwrap(self, ft_sequence: int, now_s: float) -> int:
        """The unwrapped index of a wire ``ft_sequence`` taken no later than ``now_s``."""
        latest = self.sample_index(now_s)
        return latest - ((latest - ft_sequence) % SEQUENCE_MODULUS)

    # --- requests ----------------------------------------------------------------------

    def handle(self, request: RdtRequest, sender: Address, now_s: float) -> None:
        """Apply one request from ``sender`` at ``now_s``."""
        command = request.command
        if command in (RdtCommand.START_REALTIME, RdtCommand.START_BUFFERED):
            client = request.destination or sender
            # the old stream's records, on its own grid, before the new settings apply
            lost = self._lost_to_restart(now_s) if client == self.client else 0
            self._settings = self._next_settings
            if not self._settings.enabled:  # comrdte off: the box does not answer RDT
                self.ignored_requests += 1
                return
            self.restart_lost_records += lost
            self.client = client
            self.command = command
            self._next_f = self.sample_index(now_s) + 1
            self._rdt_sequence = 1
            self._remaining = request.sample_count or None
            self._pending = []
        elif command == RdtCommand.STOP:
            self.client = None
            self.command = command
            self._pending = []
        elif command == RdtCommand.SET_SOFTWARE_BIAS:
            self.bias_counts = self._raw_counts(self.sample_index(now_s))[0]
        elif command == RdtCommand.RESET_THRESHOLD_LATCH:
            self.reset_latch()
        else:
            self.ignored_requests += 1

    def reset_latch(self) -> None:
        """Clear the latched status word and the tripped monitor conditions."""
        self.latched_status = 0
        self.tripped_conditions = 0
        self.tripped_output = 0

    def snapshot(self, now_s: float, sys_commands: int = 0) -> tuple[int, Counts]:
        """Status word and biased counts of the latest internal sample, for READFT, after its
        ``sys_commands`` (bias, clear the monitor condition latch)."""
        index = self.sample_index(now_s)
        if sys_commands & SYS_COMMAND_BIAS:
            self.bias_counts = self._raw_counts(index)[0]
        if sys_commands & SYS_COMMAND_CLEAR_LATCH:
            self.reset_latch()
        counts, saturated = self._raw_counts(index)
        if saturated:
            self.latched_status |= _SATURATED
        biased = self._biased(counts)
        self._watch(biased)
        return self.latched_status, biased

    def skip_next(self, count: int) -> None:
        """Produce the next ``count`` records but do not send them."""
        self._skip += count

    def duplicate_next(self, count: int) -> None:
        """Send each of the next ``count`` records twice."""
        self._duplicate += count

    # --- output ------------------------------------------------------------------------

    def next_due_s(self) -> float | None:
        """When the next datagram is due (None while not streaming)."""
        if self.client is None:
            return None
        records_to_datagram = 1
        if self.command == RdtCommand.START_BUFFERED:
            records_to_datagram = self._settings.buffer_size - len(self._pending)
            if self._remaining is not None:
                records_to_datagram = min(records_to_datagram, self._remaining)
        return self.sample_time_s(self._next_f + (records_to_datagram - 1) * self._stride)

    def due(self, now_s: float) -> tuple[Address | None, list[bytes]]:
        """The client and the datagrams due by ``now_s``, oldest first."""
        if self.client is None:
            return None, []
        client = self.client
        latest = self.sample_index(now_s)
        if latest < self._next_f:
            return client, []
        count = (latest - self._next_f) // self._stride + 1
        if self._remaining is not None:
            count = min(count, self._remaining)
        if count > self._max_burst:
            # Records this late are lost, as on a box that could not send them in time;
            # they still count towards sample_count.
            late = count - self._max_burst
            self._next_f += late * self._stride
            self._rdt_sequence += late
            self.late_records += late
            if self._remaining is not None:
                self._remaining -= late
            count = self._max_burst
        datagrams: list[bytes] = []
        buffered = self.command == RdtCommand.START_BUFFERED
        for _ in range(count):
            for record in self._produce():
                self._pending.append(record)
                if not buffered or len(self._pending) == self._settings.buffer_size:
                    datagrams.append(self._flush())
        if self._remaining is not None:
            self._remaining -= count
            if self._remaining == 0:
                if self._pending:
                    datagrams.append(self._flush())
                self.client = None
                self.command = RdtCommand.STOP
        return client, datagrams

    def _lost_to_restart(self, now_s: float) -> int:
        """Records a restart at ``now_s`` loses, as its client's sequence check counts them
        (``SequenceTracker``): the step from the last record sent to the restarted stream's
        first (the sample after ``now_s``, off the old stream's grid), in records rounded to
        the nearest, less one, and never below none."""
        # last sent = next_f - s (p + 1) with p records buffered; first = index(now) + 1:
        #   lost = round((first - last) / s) - 1 = floor((first - next_f + s/2) / s) + p
        s = self._stride
        step = self.sample_index(now_s) + 1 - self._next_f
        return max(0, (step + s // 2) // s + len(self._pending))

    def _flush(self) -> bytes:
        datagram = encode_rdt_datagram(self._pending)
        self.records_sent += len(self._pending)
        self.datagrams_sent += 1
        self._pending = []
        return datagram

    def _produce(self) -> Iterable[RdtRecord]:
        """The next record (zero, one or two copies of it, as the faults say)."""
        index = self._next_f
        counts, saturated = self._raw_counts(index)
        if saturated:
            self.latched_status |= _SATURATED
        biased = self._biased(counts)
        self._watch(biased)
        record = RdtRecord(
            self._rdt_sequence % SEQUENCE_MODULUS,
            index % SEQUENCE_MODULUS,
            self.latched_status,
            biased,
        )
        self._next_f += self._stride
        self._rdt_sequence += 1
        if self._skip:
            self._skip -= 1
            self.records_skipped += 1
            return ()
        copies = 1
        if self._duplicate:
            self._duplicate -= 1
            copies = 2
        return (record,) * copies

    def _biased(self, counts: Counts) -> Counts:
        return cast(
            Counts,
            tuple(
                min(max(c - b, INT32_MIN), INT32_MAX)
                for c, b in zip(counts, self.bias_counts, strict=True)
            ),
        )

    def _watch(self, counts: Counts) -> None:
        """Peaks (while peak logging is on), and the monitor conditions, which latch until the
        threshold latch reset."""
        if self._peak_logging:
            for axis, value in enumerate(counts):
                self.peak_max[axis] = max(self.peak_max[axis], value)
                self.peak_min[axis] = min(self.peak_min[axis], value)
        for i, condition in self._monitor:
            value = counts[condition.axis]
            above = condition.comparison == ABOVE
            if (value > condition.value) if above else (value < condition.value):
                self.tripped_conditions |= 1 << i
                self.tripped_output |= condition.output
                self.latched_status |= _MONITOR_TRIPPED

    def _raw_counts(self, index: int) -> tuple[Counts, bool]:
        wrench, saturated = self._source.wrench_at(self.sample_time_s(index))
        counts = si_to_counts(wrench, self._settings.scaling)
        clipped = any(c in (INT32_MIN, INT32_MAX) for c in counts)
        return counts, bool(saturated) or clipped


class _PageServer(http.server.HTTPServer):
    #: (path, query) -> (status, content type, body), taken under the emulator's lock.
    answer: Callable[[str, str], tuple[int, str, bytes]]


class _PageHandler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        url = urlsplit(self.path)
        status, content_type, body = cast(_PageServer, self.server).answer(url.path, url.query)
        if status != 200:
            self.send_error(status)
            return
        self.send_response(200)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        _log.debug("netft emulator http: " + format, *args)


class _CommandServer(socketserver.TCPServer):
    allow_reuse_address = True  # a restarted box binds its port again at once
    #: The answer to one 20-byte request (None: none), taken under the emulator's lock.
    answer: Callable[[bytes], bytes | None]
    stopping: threading.Event


class _CommandHandler(socketserver.BaseRequestHandler):
    """The TCP command interface: 20-byte requests in, their answers out, until EOF."""

    def handle(self) -> None:
        server = cast(_CommandServer, self.server)
        connection = cast(socket.socket, self.request)
        connection.settimeout(_POLL_S)
        pending = bytearray()
        while not server.stopping.is_set():
            try:
                chunk = connection.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            pending += chunk
            while len(pending) >= TCP_REQUEST.size:
                request = bytes(pending[: TCP_REQUEST.size])
                del pending[: TCP_REQUEST.size]
                answer = server.answer(request)
                if answer is not None:
                    connection.sendall(answer)


class NetFtEmulator(EmulatorBase):
    """A Net F/T box serving :class:`RdtStream`, the XML pages and READCALINFO.

    Parameters
    ----------
    source : WrenchSource
        What the sensor measures.
    config : NetFtEmulatorConfig

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(self, source: WrenchSource, config: NetFtEmulatorConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetFtEmulatorConfig()
        self._source = source
        self._lock = threading.Lock()
        self._stream: RdtStream | None = None
        self._udp: socket.socket | None = None
        self._http: _PageServer | None = None
        self._tcp: _CommandServer | None = None
        self._requests = 0
        self._malformed_requests = 0
        self._refused_records = 0  # in datagrams the kernel refused (a full buffer, no route)
        self._faults: DatagramFaults | None = None
        self._send_log: RdtSendLog | None = None
        self._web = self.config.web()
        self._calinfo_requests = 0
        self._readft_requests = 0
        self._tcp_ignored = 0

    # --- lifecycle ---------------------------------------------------------------------

    def _open(self) -> list[Worker]:
        """Bind the three servers; their threads."""
        c = self.config
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.bind((c.host, c.rdt_port))
        self._udp.setblocking(False)
        http_server = self._http = _PageServer((c.host, c.http_port), _PageHandler)
        http_server.answer = self._answer_page
        tcp_server = self._tcp = _CommandServer((c.host, c.tcp_port), _CommandHandler)
        tcp_server.answer = self._answer_command
        tcp_server.stopping = self._stop
        self._stream = RdtStream(c, self._source, time.monotonic(), self._web.rdt_settings())
        return [
            ("netft-emulator-rdt", self._serve_rdt),
            ("netft-emulator-http", lambda: http_server.serve_forever(poll_interval=_POLL_S)),
            ("netft-emulator-tcp", lambda: tcp_server.serve_forever(poll_interval=_POLL_S)),
        ]

    def _interrupt(self) -> None:
        assert self._http is not None
        assert self._tcp is not None
        self._http.shutdown()
        self._tcp.shutdown()

    def _release(self) -> None:
        if self._udp is not None:
            self._udp.close()
        if self._http is not None:
            self._http.server_close()
        if self._tcp is not None:
            self._tcp.server_close()

    def _answer_page(self, path: str, query: str) -> tuple[int, str, bytes]:
        with self._lock:
            stream = self.stream
            answer = self._web.answer(path, query, stream.runtime())
            stream.configure(self._web.rdt_settings())
            return answer

    def _answer_command(self, request: bytes) -> bytes | None:
        """READCALINFO and READFT answered as the box does; WRITETRANSFORM and WRITETHRESHOLD
        acknowledged but not applied (their value scaling is not modelled), and counted as
        ignored; other command bytes ignored and counted."""
        with self._lock:
            command = decode_tcp_request(request)
            if command == TcpCommand.READCALINFO:
                self._calinfo_requests += 1
                web = self._web
                return encode_calinfo_response(CalInfo(web.scaling(), web.scale_factors()))
            if command == TcpCommand.READFT:
                self._readft_requests += 1
                read = decode_readft_request(request)
                status, counts = self.stream.snapshot(time.monotonic(), read.sys_commands)
                # counts_16 = round(counts_32 / scale_factor), within int16
                counts16 = (
                    min(max(round(c / f), -INT16_MAX - 1), INT16_MAX)
                    for c, f in zip(counts, self._web.scale_factors(), strict=True)
                )
                return encode_readft_response(
                    ReadFtResponse(status >> 16, cast(Counts, tuple(counts16)))
                )
            self._tcp_ignored += 1
            if command in (TcpCommand.WRITETRANSFORM, TcpCommand.WRITETHRESHOLD):
                return encode_write_response(command)
            return None

    # --- addresses and state -----------------------------------------------------------

    @property
    def rdt_address(self) -> Address:
        return self._address_of(self._udp)

    @property
    def http_address(self) -> Address:
        return self._address_of(None if self._http is None else self._http.socket)

    @property
    def tcp_address(self) -> Address:
        return self._address_of(None if self._tcp is None else self._tcp.socket)

    @property
    def stream(self) -> RdtStream:
        if self._stream is None:
            raise self._not_started()
        return self._stream

    @property
    def web(self) -> NetFtWeb:
        """The box's configuration state (read it under no lock only when idle)."""
        return self._web

    @property
    def client(self) -> Address | None:
        """The address being streamed to (None when stopped)."""
        with self._lock:
            return self.stream.client

    @property
    def bias_counts(self) -> Counts:
        with self._lock:
            return self.stream.bias_counts

    @property
    def power_up_s(self) -> float:
        """Host monotonic time (s) of ``initial_ft_sequence``: the box's power-up."""
        with self._lock:
            return self.stream.sample_time_s(self.config.initial_ft_sequence)

    def sample_time_s(self, ft_sequence: int) -> float:
        """Device time (host monotonic s) of the internal sample a record's ``ft_sequence``
        names (valid for samples taken within the last 2**32 internal samples)."""
        with self._lock:
            stream = self.stream
            return stream.sample_time_s(stream.unwrap(ft_sequence, time.monotonic()))

    def stats(self) -> EmulatorStats:
        with self._lock:
            s = self.stream
            assert self._tcp is not None
            return EmulatorStats(
                requests=self._requests,
                malformed_requests=self._malformed_requests,
                ignored_requests=s.ignored_requests + self._tcp_ignored,
                records_sent=s.records_sent,
                datagrams_sent=s.datagrams_sent,
                records_skipped=s.records_skipped,
                late_records=s.late_records,
                restart_lost_records=s.restart_lost_records,
                calinfo_requests=self._calinfo_requests,
                readft_requests=self._readft_requests,
                cgi_requests=self._web.cgi_requests,
                ignored_cgi_parameters=self._web.ignored_parameters,
                refused_records=self._refused_records,
            )

    def log_sends(self) -> RdtSendLog:
        """Note the send time of every datagram from now on (see
        :mod:`ftbridge.sim_devices.send_log`); returns the log being filled."""
        log = self._send_log = RdtSendLog()
        return log

    # --- fault hooks -------------------------------------------------------------------

    def inject_faults(self, faults: DatagramFaults | None) -> None:
        """Pass every RDT datagram sent from now on through ``faults`` (None: no faults)."""
        self._faults = faults

    def skip_next(self, count: int = 1) -> None:
        """The next ``count`` records are produced (sequences advance) but never sent."""
        with self._lock:
            self.stream.skip_next(count)

    def duplicate_next(self, count: int = 1) -> None:
        """Each of the next ``count`` records is sent twice."""
        with self._lock:
            self.stream.duplicate_next(count)

    def inject_datagram(self, payload: bytes) -> None:
        """Send ``payload`` as it is to the current client, from the RDT port."""
        client = self.client
        if client is None or self._udp is None:
            raise RuntimeError("no client is streaming")
        self._udp.sendto(payload, client)

    # --- RDT thread --------------------------------------------------------------------

    def _serve_rdt(self) -> None:
        udp = self._udp
        assert udp is not None
        while not self._stop.is_set():
            with self._lock:
                client, datagrams = self.stream.due(time.monotonic())
                next_due_s = self.stream.next_due_s()
            if client is not None:
                send_log, faults = self._send_log, self._faults
                for datagram in datagrams:
                    if send_log is not None:
                        send_log.stamp(datagram)  # what the device sent, before the network
                    wire = [datagram] if faults is None else faults.apply(datagram)
                    refused = 0
                    for out in wire:
                        try:
                            udp.sendto(out, client)
                        except OSError as err:  # a full socket buffer or a vanished route
                            refused += 1
                            _log.debug("netft emulator: send to %s failed: %s", client, err)
                    if wire and refused == len(wire):  # no copy left: its records are lost
                        with self._lock:
                            self._refused_records += len(datagram) // RDT_RECORD.size
            timeout_s = _POLL_S
            if next_due_s is not None:
                timeout_s = min(_POLL_S, max(0.0, next_due_s - time.monotonic()))
            readable, _, _ = select.select([udp], [], [], timeout_s)
            if readable:
                self._read_requests(udp)

    def _read_requests(self, udp: socket.socket) -> None:
        while True:
            try:
                data, sender = udp.recvfrom(2048)
            except BlockingIOError:
                return
            except OSError as err:  # e.g. an ICMP error reported for an earlier send
                _log.debug("netft emulator: receive failed: %s", err)
                return
            with self._lock:
                self._requests += 1
                try:
                    request = decode_rdt_request(data)
                except NetFtCodecError:
                    self._malformed_requests += 1
                    continue
                self.stream.handle(request, (str(sender[0]), int(sender[1])), time.monotonic())
