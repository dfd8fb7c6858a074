"""ATI Net F/T over CAN through python-can: polled long or short data, reassembly, bias.

The driver polls the sensor: it sends the long-data (or short-data) request to the base ID
at ``poll_rate_hz``, puts the reply frames together with the codec's
:class:`~ftbridge.drivers.netft_can_codec.Reassembler`, scales the counts and hands each
sample to the pipeline as a :class:`~ftbridge.drivers.base.Stamped`
:class:`NetFtCanReading` (docs/protocols.md, Net F/T over CAN).

- Transport: any python-can interface (``socketcan``, ``pcan``, ``kvaser``, ``slcan``,
  ``socketcand``, ``virtual``, ...) opened from a :class:`CanBusConfig`, or a bus lent by
  the caller (``NetFtCanDriver(config, bus=...)``), which the driver reads but never shuts
  down. ``udp_multicast`` is refused: it leaves the host.
- Polling: the next request goes out when it is due *and* the previous reply is complete
  or has timed out (``reply_timeout_s``, counted in ``timed_out``). The driver never cuts
  its own reply short; a request seen from another node on the bus does, and the reply it
  aborts is counted in ``aborted``. A bias request (:meth:`NetFtCanDriver.bias`) is sent
  from the receive thread in the next request slot, so it never aborts a reply either.
- Scaling: ``F = counts / counts_per_force`` (N), ``T = counts / counts_per_torque`` (N*m).
  The counts per unit are the box's calibration: ``cfgcpf``/``cfgcpt`` of
  ``/netftapi2.xml`` or the READCALINFO answer on the Ethernet side
  (:func:`counts_per_si_unit` turns either into counts per N and per N*m), or the
  calibration file. The scale of short data is *unverified* and configured separately.
- Sequence: the reply's sample number is taken as the box's internal sample counter,
  advancing at ``sample_counter_rate_hz`` (*unverified*), so consecutive polls differ by
  ``stride = round(counter rate / poll rate)``; the base counts gaps against that stride,
  drops a sample read twice as a duplicate and derives the device time from the counter.
- Filters: python-can filters pass only the base ID (requests from other nodes) and the six
  reply IDs; socketcan applies them in the kernel. Where python-can filters in software
  (virtual, socketcand, slcan, PCAN) this also hides error frames; set
  ``filter_reply_ids=False`` to see them there.
- Faults: a reply frame that is not 8 bytes, or a malformed frame on the base ID, counts
  in ``health().malformed``; aborted, timed-out, out-of-order, unsolicited and stale
  replies and error frames count in :meth:`NetFtCanDriver.stats`. A bus-off error frame
  (socketcan's error class ``CAN_ERR_BUSOFF``), or a failed send or receive, closes the
  bus and reopens it with the base's backoff.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.base import Decoded, DriverBase, DriverError, DriverOptions
from ftbridge.drivers.netft_can_codec import (
    MAX_ID_OFFSET,
    MAX_STANDARD_ID,
    CanFrame,
    Command,
    NetFtCanCodecError,
    NetFtCanSample,
    ProblemKind,
    Reassembler,
    ReplyKind,
    ReplyProblem,
    check_base_id,
    counts_to_wrench,
    decode_request,
    encode_request,
)
from ftbridge.drivers.netft_codec import RdtScaling, RdtStatus
from ftbridge.errors import ConfigError

FloatArray = NDArray[np.float64]

#: socketcan error class of a bus-off error frame (linux/can/error.h ``CAN_ERR_BUSOFF``); the
#: socketcan and socketcand interfaces report the class as the error frame's ID.
CAN_ERR_BUSOFF = 0x40
#: python-can interfaces this driver refuses: ``udp_multicast`` sends beyond the host.
REFUSED_INTERFACES = frozenset({"udp_multicast"})
#: Modulus of the sample number of each reply (32 bits long, 16 bits short).
SAMPLE_NUMBER_MODULUS = {ReplyKind.LONG: 2**32, ReplyKind.SHORT: 2**16}
_COMMAND_OF_REPLY = {ReplyKind.LONG: Command.LONG_DATA, ReplyKind.SHORT: Command.SHORT_DATA}


def _positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
        raise ConfigError(f"netft_can.{name} must be a positive number, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class CanBusConfig:
    """Which python-can bus to open: ``can.Bus(interface=..., channel=..., **kwargs)``.

    Parameters
    ----------
    interface : str
        A python-can interface name, e.g. ``"socketcan"``, ``"pcan"``, ``"kvaser"``,
        ``"slcan"``, ``"socketcand"``, ``"virtual"`` (not ``"udp_multicast"``).
    channel : str
        Its channel: ``"can0"``, ``"PCAN_USBBUS1"``, ``"/dev/ttyACM0"``,
        ``"socket://127.0.0.1:5000"``, the socketcand bus name, ...
    kwargs : mapping
        Further keyword arguments of that interface (``bitrate``, ``host``, ``port``,
        ``tcp_tune``, ``sleep_after_open``, ...). Copied into a read-only mapping.
    """

    interface: str
    channel: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.interface not in can.interfaces.VALID_INTERFACES:
            raise ConfigError(
                f"can_bus.interface must be a python-can interface "
                f"({', '.join(sorted(can.interfaces.VALID_INTERFACES))}), got {self.interface!r}"
            )
        if self.interface in REFUSED_INTERFACES:
            raise ConfigError(f"can_bus.interface {self.interface!r} leaves the host: refused")
        if not isinstance(self.channel, str) or not self.channel:
            raise ConfigError(f"can_bus.channel must be a non-empty string, got {self.channel!r}")
        if not isinstance(self.kwargs, Mapping) or not all(isinstance(k, str) for k in self.kwargs):
            raise ConfigError(f"can_bus.kwargs must map names to values, got {self.kwargs!r}")
        for reserved in ("interface", "channel", "bustype", "can_filters"):
            if reserved in self.kwargs:
                raise ConfigError(f"can_bus.kwargs must not set {reserved!r}")
        object.__setattr__(self, "kwargs", types.MappingProxyType(dict(self.kwargs)))

    def open(self) -> can.BusABC:
        """Open the bus.

        Raises
        ------
        DriverError
            python-can could not open it (no such device, no server, ...).
        """
        try:
            return can.Bus(interface=self.interface, channel=self.channel, **self.kwargs)
        except (can.CanError, OSError) as err:
            raise DriverError(
                f"cannot open the {self.interface} bus {self.channel!r}: {err}"
            ) from err


@dataclass(frozen=True, slots=True)
class NetFtCanConfig:
    """How to poll one Net F/T on a CAN bus (validated on construction).

    Parameters
    ----------
    base_id : int
        The box's base ID (its DIP switches); replies use ``base_id + 1 .. base_id + 6``.
    counts_per_force, counts_per_torque : float
        Counts per N and per N*m of long data (see the module docstring for where they
        come from).
    bus : CanBusConfig or None
        The bus to open; None when the caller lends one to the driver.
    reply : ReplyKind
        Poll long data (int32 counts, 4 frames) or short data (int16, 2 frames).
    short_counts_per_force, short_counts_per_torque : float or None
        Counts per N and per N*m of short data; required with ``reply=ReplyKind.SHORT``.
    poll_rate_hz : float
        Requests per second (fewer when replies take longer than a period).
    reply_timeout_s : float
        Longest wait for a complete reply after its request.
    sample_counter_rate_hz : int
        Rate at which the box's sample number advances (its internal rate, ``runrate`` in
        ``/netftapi2.xml``; 7000 Hz by default on the box).
    filter_reply_ids : bool
        Install python-can filters for the base ID and the reply IDs.
    options : DriverOptions
        Queue, silence and backoff settings of the receive thread.
    """

    base_id: int
    counts_per_force: float
    counts_per_torque: float
    bus: CanBusConfig | None = None
    reply: ReplyKind = ReplyKind.LONG
    short_counts_per_force: float | None = None
    short_counts_per_torque: float | None = None
    poll_rate_hz: float = 500.0
    reply_timeout_s: float = 0.05
    sample_counter_rate_hz: int = 7000
    filter_reply_ids: bool = True
    options: DriverOptions = field(default_factory=DriverOptions)

    def __post_init__(self) -> None:
        if isinstance(self.base_id, bool) or not isinstance(self.base_id, int):
            raise ConfigError(f"netft_can.base_id must be an integer, got {self.base_id!r}")
        try:
            check_base_id(self.base_id)
        except NetFtCanCodecError as err:
            raise ConfigError(f"netft_can.base_id: {err}") from err
        for name in ("counts_per_force", "counts_per_torque", "poll_rate_hz", "reply_timeout_s"):
            _positive(name, getattr(self, name))
        if not isinstance(self.reply, ReplyKind):
            raise ConfigError(f"netft_can.reply must be a ReplyKind, got {self.reply!r}")
        for name in ("short_counts_per_force", "short_counts_per_torque"):
            value = getattr(self, name)
            if value is not None:
                _positive(name, value)
            elif self.reply is ReplyKind.SHORT:
                raise ConfigError(
                    f"netft_can.{name} is required to poll short data (its scale is not the "
                    "long data's; take it from the box's documentation or a calibration)"
                )
        rate = self.sample_counter_rate_hz
        if isinstance(rate, bool) or not isinstance(rate, int) or rate < 1:
            raise ConfigError(
                f"netft_can.sample_counter_rate_hz must be an integer >= 1, got {rate!r}"
            )
        if self.bus is not None and not isinstance(self.bus, CanBusConfig):
            raise ConfigError(f"netft_can.bus must be a CanBusConfig, got {self.bus!r}")
        if not isinstance(self.filter_reply_ids, bool):
            raise ConfigError(
                f"netft_can.filter_reply_ids must be true or false, got {self.filter_reply_ids!r}"
            )
        if not isinstance(self.options, DriverOptions):
            raise ConfigError(f"netft_can.options must be DriverOptions, got {self.options!r}")

    def scale(self, kind: ReplyKind) -> tuple[float, float]:
        """(counts per N, counts per N*m) of a reply kind.

        Raises
        ------
        ConfigError
            For short data when no short scale is configured.
        """
        if kind is ReplyKind.LONG:
            return self.counts_per_force, self.counts_per_torque
        if self.short_counts_per_force is None or self.short_counts_per_torque is None:
            raise ConfigError("netft_can.short_counts_per_force/torque are not configured")
        return self.short_counts_per_force, self.short_counts_per_torque

    def sample_stride(self) -> int:
        """Sample-number increment per poll: ``max(1, round(counter rate / poll rate))``."""
        return max(1, round(self.sample_counter_rate_hz / self.poll_rate_hz))


@dataclass(frozen=True, slots=True, eq=False)
class NetFtCanReading:
    """One complete reply and its wrench.

    Attributes
    ----------
    sample : NetFtCanSample
        As received: kind, counts, status word, sample number.
    wrench : ndarray, shape (6,)
        ``[Fx, Fy, Fz]`` in N, ``[Tx, Ty, Tz]`` in N*m.
    """

    sample: NetFtCanSample
    wrench: FloatArray

    @property
    def counts(self) -> tuple[int, ...]:
        """Fx, Fy, Fz, Tx, Ty, Tz counts as received."""
        return self.sample.counts

    @property
    def status(self) -> int:
        """The reply's status word (32 bits in long data, 16 in short data)."""
        return self.sample.status

    @property
    def healthy(self) -> bool:
        """True when the status word is 0."""
        return self.sample.status == 0

    @property
    def saturated(self) -> bool:
        """True when the status word has the saturation bit (see :func:`can_saturated`)."""
        return can_saturated(self.sample.status, self.sample.kind)

    @property
    def temp_c(self) -> None:
        """None: neither data reply carries a temperature."""
        return None


#: The saturation bit of each reply's status word. The long reply carries the box's 32-bit
#: status word, whose saturation bit is the RDT one (*unverified* on CAN); the short reply
#: carries its upper 16 bits, so the same bit is 16 places lower.
_CAN_SATURATION_BIT = {
    ReplyKind.LONG: int(RdtStatus.SATURATION),
    ReplyKind.SHORT: int(RdtStatus.SATURATION) >> 16,
}


def can_saturated(status: int, kind: ReplyKind = ReplyKind.LONG) -> bool:
    """Whether the status word of a ``kind`` reply has the saturation bit."""
    return status & _CAN_SATURATION_BIT[kind] != 0


@dataclass(frozen=True, slots=True)
class NetFtCanStats:
    """Counters of the CAN link (malformed frames are in ``health().malformed``).

    Attributes
    ----------
    requests : int
        Data requests sent.
    bias_requests : int
        Bias requests sent.
    aborted, timed_out, out_of_order, unsolicited, stale : int
        Replies or frames that did not become samples, by :class:`ProblemKind`.
    foreign_replies : int
        Complete replies of the other kind (answering another node's request), dropped.
    error_frames : int
        Error frames received.
    bus_off : int
        Of them, bus-off reports (each closes and reopens the bus).
    """

    requests: int
    bias_requests: int
    aborted: int
    timed_out: int
    out_of_order: int
    unsolicited: int
    stale: int
    foreign_replies: int
    error_frames: int
    bus_off: int


def counts_per_si_unit(scaling: RdtScaling) -> tuple[float, float]:
    """Counts per N and per N*m from the box's Ethernet-side scaling.

    Parameters
    ----------
    scaling : RdtScaling
        ``cfgcpf``/``cfgcpt`` and units, as read by
        :func:`ftbridge.drivers.netft.fetch_settings` (``.scaling``) or
        :func:`ftbridge.drivers.netft.fetch_calinfo` (``.scaling``).

    Returns
    -------
    counts_per_force, counts_per_torque : float
        ``cpf / u_F`` and ``cpt / u_T`` with ``u`` the SI value of the box's unit.
    """
    si_per_count = scaling.si_per_count
    # counts per SI unit = 1 / (u / cp)
    return float(1.0 / si_per_count[0]), float(1.0 / si_per_count[3])


def frame_from_message(message: can.Message) -> CanFrame | None:
    """The Net F/T view of a python-can message.

    Returns
    -------
    CanFrame or None
        None for error, remote and extended-ID frames (the box sends none of them).

    Raises
    ------
    NetFtCanCodecError
        For a frame of more than 8 bytes (CAN FD).
    """
    if message.is_error_frame or message.is_remote_frame or message.is_extended_id:
        return None
    return CanFrame(message.arbitration_id, bytes(message.data))


def frame_to_message(frame: CanFrame) -> can.Message:
    """A classic, standard-ID python-can message carrying ``frame``."""
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False)


def reply_id_filters(base_id: int) -> list[can.typechecking.CanFilter]:
    """python-can filters passing exactly the base ID and the six reply IDs (standard)."""
    check_base_id(base_id)
    return [
        can.typechecking.CanFilter(
            can_id=base_id + offset, can_mask=MAX_STANDARD_ID, extended=False
        )
        for offset in range(MAX_ID_OFFSET + 1)
    ]


#: What the link layer hands to ``_decode``: a complete reply or why a reply failed.
LinkEvent = NetFtCanSample | ReplyProblem


class NetFtCanDriver(DriverBase[LinkEvent, NetFtCanReading]):
    """Net F/T CAN client: see the module docstring.

    Parameters
    ----------
    config : NetFtCanConfig
        Nothing is sent or read before :meth:`start`.
    bus : can.BusABC or None
        A bus to use instead of opening ``config.bus`` (exactly one of the two); the driver
        installs its filters on it (unless ``filter_reply_ids`` is False), reads it, and
        leaves its shutdown to the caller.

    Examples
    --------
    >>> config = NetFtCanConfig(
    ...     base_id=0x100, counts_per_force=1e6, counts_per_torque=1e6,
    ...     bus=CanBusConfig("socketcan", "can0", {"bitrate": 1_000_000}))
    >>> with NetFtCanDriver(config) as sensor:  # doctest: +SKIP
    ...     sample = sensor.recv(timeout_s=1.0)
    """

    malformed_input_errors = (NetFtCanCodecError,)

    def __init__(self, config: NetFtCanConfig, bus: can.BusABC | None = None) -> None:
        if (config.bus is None) == (bus is None):
            raise ConfigError("give exactly one of netft_can.bus and a lent bus")
        where = f"{config.bus.interface}:{config.bus.channel}" if config.bus is not None else "lent"
        super().__init__(
            f"netft-can@{where}/{config.base_id:#x}",
            options=config.options,
            sequence_modulus=SAMPLE_NUMBER_MODULUS[config.reply],
        )
        self._config = config
        self._lent_bus = bus
        self._bus: can.BusABC | None = None
        self._period_s = 1.0 / config.poll_rate_hz
        self._data_request = frame_to_message(
            encode_request(config.base_id, _COMMAND_OF_REPLY[config.reply])
        )
        self._bias_request = frame_to_message(encode_request(config.base_id, Command.BIAS))
        self._reassembler = Reassembler(config.base_id)
        self._requested_at = 0.0
        self._next_request_at = 0.0
        self._bias = threading.Condition(threading.Lock())
        self._bias_asked = 0
        self._bias_sent = 0
        self._counts_lock = threading.Lock()
        self._problems = dict.fromkeys(ProblemKind, 0)
        self._requests = 0
        self._bias_requests = 0
        self._foreign_replies = 0
        self._error_frames = 0
        self._bus_off = 0

    @property
    def config(self) -> NetFtCanConfig:
        return self._config

    def stats(self) -> NetFtCanStats:
        """A snapshot of the link counters."""
        with self._counts_lock:
            p = self._problems
            return NetFtCanStats(
                requests=self._requests,
                bias_requests=self._bias_requests,
                aborted=p[ProblemKind.ABORTED],
                timed_out=p[ProblemKind.TIMED_OUT],
                out_of_order=p[ProblemKind.OUT_OF_ORDER],
                unsolicited=p[ProblemKind.UNSOLICITED],
                stale=p[ProblemKind.STALE],
                foreign_replies=self._foreign_replies,
                error_frames=self._error_frames,
                bus_off=self._bus_off,
            )

    def bias(self, timeout_s: float = 1.0) -> None:
        """Bias the sensor: the box subtracts its current reading from later replies.

        The request is sent by the receive thread in the next request slot; this call
        returns once it is on the bus.

        Raises
        ------
        DriverError
            Not connected (not started, closed or reconnecting), or not sent within
            ``timeout_s``.
        """
        if self._bus is None:
            raise DriverError(
                f"{self._name} is not connected (not started, closed or reconnecting)"
            )
        with self._bias:
            self._bias_asked = max(self._bias_asked, self._bias_sent) + 1
            wanted = self._bias_asked
            if not self._bias.wait_for(lambda: self._bias_sent >= wanted, timeout_s):
                self._bias_asked = self._bias_sent  # withdrawn: no surprise bias later
                raise DriverError(
                    f"{self._name}: the bias request was not sent within {timeout_s} s "
                    "(the bus is reconnecting or the driver was closed)"
                )

    # --- DriverBase hooks ------------------------------------------------------------

    def _open_transport(self) -> None:
        bus = self._lent_bus
        if bus is None:
            assert self._config.bus is not None  # checked in __init__
            bus = self._config.bus.open()
        self._bus = bus
        if self._config.filter_reply_ids:
            try:
                bus.set_filters(reply_id_filters(self._config.base_id))
            except can.CanError as err:
                raise DriverError(f"{self._name}: cannot set the reply filters: {err}") from err
        self._reassembler = Reassembler(self._config.base_id)
        self._next_request_at = time.monotonic()
        self._configure_sequence(
            stride=self._config.sample_stride(),
            counter_rate_hz=self._config.sample_counter_rate_hz,
        )

    def _read_raw(self, timeout_s: float) -> LinkEvent | None:
        bus = self._bus
        if bus is None:
            raise DriverError(f"{self._name} has no open bus")
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            if self._reassembler.pending is not None:
                expires_at = self._requested_at + self._config.reply_timeout_s
                if now >= expires_at:
                    return self._reassembler.expire()
                wake_at = expires_at
            elif now >= self._next_request_at:
                self._send_requests(bus, now)
                continue
            else:
                wake_at = self._next_request_at
            message = self._receive(bus, max(0.0, min(wake_at, deadline) - now))
            if message is not None:
                event = self._take(message)
                if event is not None:
                    return event
            elif time.monotonic() >= deadline:
                return None

    def _decode(self, raw: LinkEvent) -> list[Decoded[NetFtCanReading]]:
        if isinstance(raw, ReplyProblem):
            if raw.kind is ProblemKind.MALFORMED:
                raise NetFtCanCodecError(raw.detail)
            with self._counts_lock:
                self._problems[raw.kind] += 1
            return []
        if raw.kind is not self._config.reply:
            with self._counts_lock:
                self._foreign_replies += 1
            return []
        cpf, cpt = self._config.scale(raw.kind)
        reading = NetFtCanReading(raw, counts_to_wrench(raw.counts, cpf, cpt))
        return [Decoded(raw.sample_number, reading)]

    def _close_transport(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None and bus is not self._lent_bus:
            with contextlib.suppress(can.CanError, OSError):
                bus.shutdown()

    # --- link layer (receive thread) ---------------------------------------------------

    def _send_requests(self, bus: can.BusABC, now: float) -> None:
        """Send a bias request if one was asked for, then the data request."""
        with self._bias:
            bias_wanted = self._bias_asked
        if bias_wanted > self._bias_sent:
            self._send(bus, self._bias_request)
            self._reassembler.on_request(Command.BIAS)
            with self._counts_lock:
                self._bias_requests += 1
            with self._bias:
                self._bias_sent = max(self._bias_sent, bias_wanted)
                self._bias.notify_all()
        self._send(bus, self._data_request)
        self._reassembler.on_request(_COMMAND_OF_REPLY[self._config.reply])
        with self._counts_lock:
            self._requests += 1
        self._requested_at = now
        # Keep the schedule t_k = t_0 + k T; a request more than half a period late starts
        # it afresh from now: no burst to catch up, requests at least T / 2 apart.
        on_schedule = self._next_request_at + self._period_s
        late = on_schedule < now + 0.5 * self._period_s
        self._next_request_at = now + self._period_s if late else on_schedule

    def _send(self, bus: can.BusABC, message: can.Message) -> None:
        try:
            bus.send(message)
        except (can.CanError, OSError) as err:
            raise DriverError(f"{self._name}: sending a request failed: {err}") from err

    def _receive(self, bus: can.BusABC, timeout_s: float) -> can.Message | None:
        try:
            message: can.Message | None = bus.recv(timeout_s)
        # ValueError: python-can's slcan interface raises it on a garbled serial line.
        except (can.CanError, OSError, ValueError) as err:
            raise DriverError(f"{self._name}: receiving failed: {err}") from err
        return message

    def _take(self, message: can.Message) -> LinkEvent | None:
        """Pass one received message through the reassembler."""
        base_id = self._config.base_id
        if message.is_error_frame:
            self._on_error_frame(message)
            return None
        if message.is_extended_id or message.is_remote_frame:
            return None
        offset = message.arbitration_id - base_id
        if not 0 <= offset <= MAX_ID_OFFSET:
            return None
        pending = self._reassembler.pending
        try:
            frame = frame_from_message(message)
            assert frame is not None  # error, remote and extended frames returned above
            if offset == 0:
                return self._on_foreign_request(decode_request(base_id, frame))
        except NetFtCanCodecError as err:
            return ReplyProblem(ProblemKind.MALFORMED, pending, 0, str(err))
        return self._reassembler.on_frame(frame)

    def _on_foreign_request(self, command: Command) -> ReplyProblem | None:
        """Another node asked the box: its reply in progress is aborted, a new one starts."""
        problem = self._reassembler.on_request(command)
        self._requested_at = time.monotonic()
        return problem

    def _on_error_frame(self, message: can.Message) -> None:
        bus_off = bool(message.arbitration_id & CAN_ERR_BUSOFF)
        with self._counts_lock:
            self._error_frames += 1
            self._bus_off += bus_off
        if bus_off:
            raise DriverError(
                f"{self._name}: bus off (error frame class {message.arbitration_id:#x})"
            )
