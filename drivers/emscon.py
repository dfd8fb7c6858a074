"""Leica AT960 over emScon TPI (TCP): the T-Mac's 6DoF continuous measurement as pose samples.

Session
-------
On every connect (in :meth:`~ftbridge.drivers.base.DriverBase.start`, in the caller's
thread, and after every reconnect, in the receive thread) the driver sends these commands
and waits for each answer:

0. ``ES_C_GetSystemStatus``; when its ``trackerProcessorStatus`` is not
   ``ES_TPS_Initialized`` (a tracker just powered up), ``ES_C_Initialize``, whose answer
   may take ``initialize_timeout_s`` (the tracker drives its head through its
   initialisation).
1. ``ES_C_SetUnits``: ``EmsconConfig.length_unit`` (metres by default), radians, Celsius,
   mbar, %RH. Angles are radians so that nothing the tracker reports needs an angle
   conversion; a non-metre length unit is converted back to metres here.
2. ``ES_C_SetMeasurementMode``: ``ES_MM_6DContinuousTime``.
3. ``ES_C_SetContinuousTimeModeParams``: ``time_separation_ms``, endless, no region.
4. ``ES_C_StartMeasurement``.

An answer whose status is not ``ES_RS_AllOK``, an ``ErrorResponse`` naming the command
that waits, no answer within ``io_timeout_s`` or a closed connection raise
:class:`DriverError` naming the command and the status. From :meth:`start` it reaches the
caller; on a reconnect the base retries with backoff. Whatever else arrives while a command
waits is counted and skipped: status changes, ``ErrorResponse`` packets about other
commands (``EmsconStats.error_responses``), answers to other commands and results
(``unexpected_packets``), packets the driver does not use (``unhandled_packets``).
``ES_C_StopMeasurement`` is sent (without waiting) when the connection is closed.

Samples
-------
Each ``ProbeMeasValueT`` record becomes one :class:`TrackerSample`, stamped with the
tracker's own clock (``lTime1`` s + ``lTime2`` us, as ``Stamped.device_time_ns``):

- ``PoseStatus.OK``: the 6D status is valid; ``A_LT_T`` (pose of the T-Mac in the tracker
  frame, metres) and ``position_m`` are set;
- ``PoseStatus.NOT_ENOUGH_LEDS``: the camera sees too few of the T-Mac's LEDs; the laser
  still measures the position (``position_m``) but there is no orientation
  (``A_LT_T`` is None);
- ``PoseStatus.INVALID``: any other reason the orientation cannot be used (a rotation
  status flag, a bad measurement or packet status, a non-unit quaternion);
  ``A_LT_T`` is None.

A beam break produces no records. When the tracker reports it (an ``ErrorResponse`` for
``ES_C_StartMeasurement`` or the status change ``MeasStatus_NotReady``) the driver emits one
sample-less :class:`TrackerSample` with ``PoseStatus.BEAM_BROKEN`` (host stamp only,
``device_time_ns`` None), counts it, and treats the silence that follows as expected
(``health().state == "paused"``). The break ends with the next record; a
``MeasStatus_Ready`` without records within ``silence_timeout_s`` restarts the session.
The pipeline's rule is therefore: the pose is unavailable from a sample without ``A_LT_T``
(or a ``BEAM_BROKEN`` event) until the next sample with one, and whenever the last sample
is older than the silence timeout. Beam breaks and hidden LEDs are normal events: they are
counted in :meth:`EmsconDriver.stats`, never raised.

``Stamped.sequence`` is the driver's running count of samples: TCP neither loses nor
reorders, and the tracker has no record counter. Records the tracker itself skipped show
as steps of its clock larger than the time separation (``EmsconStats.record_gaps``); the
health's ``gaps`` counts them.

Malformed input
---------------
TCP delivers every byte in order, so a packet the codec rejects (an absurd
``lPacketSize``, or a body that does not match its data type) means the framing is lost or
the peer speaks another protocol version. A binary stream whose doubles may hold any byte
pattern cannot be resynchronised safely by scanning for a plausible header, so the driver
counts the chunk as malformed (``health().malformed``; the samples of that chunk are
dropped), discards the buffered bytes and resets the connection: the reconnect reapplies
the configuration and restarts at a packet boundary. Packets of a data type the codec does
not model but that are properly framed are skipped in step and counted
(``EmsconStats.unhandled_packets``), as are the result packets of other modes (single
points, continuous 3D, nivel, reflector and probe positions) that a tracker shared with
another client may send. A status change saying that the units, the measurement
mode or the continuous-time parameters changed while streaming (someone else reconfigured
the tracker) also resets the session, because the records that follow may be in other units.

A stalled or half-open connection is caught by the base's silence timeout (close, reconnect
with backoff). While the beam is broken silence is expected, so a connection that dies
silently during a beam break is noticed only when the OS reports it.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ftbridge import sample_core
from ftbridge.drivers.base import (
    Decoded,
    DriverBase,
    DriverError,
    DriverHealth,
    DriverOptions,
    Stamped,
    slot_builder,
)
from ftbridge.drivers.emscon_codec import (
    METRES_PER_LENGTH_UNIT,
    PROBE_CONTINUOUS_RESULT_HEADER,
    PROBE_MEAS_VALUE_T,
    ROTATION_ANGLE_OUT_OF_RANGE_BIT,
    ROTATION_DISTANCE_OUT_OF_RANGE_BIT,
    ROTATION_ERROR_6D_BIT,
    ROTATION_FROZEN_6D_VALUES_BIT,
    ROTATION_NOT_ENOUGH_LEDS_BIT,
    ROTATION_RMS_TOO_HIGH_BIT,
    ROTATION_STATUS_6D_VALID_BIT,
    AngleUnit,
    CommandAnswer,
    CommandCode,
    CommandMessage,
    ContinuousProbeResult,
    EmsconCodecError,
    ErrorResponse,
    HumidityUnit,
    LengthUnit,
    MeasMode,
    MeasurementResult,
    MeasurementStatus,
    OtherCommand,
    PressureUnit,
    ProbeMeasValue,
    ReplyMessage,
    ResultStatus,
    SetContinuousTimeModeParams,
    SetMeasurementMode,
    SetUnits,
    StartMeasurement,
    StopMeasurement,
    SystemStatusChange,
    SystemStatusChangeCode,
    TemperatureUnit,
    UnhandledPacket,
    answer_fields,
    decode_reply,
    encode_command,
    position_in_metres,
    probe_meas_value,
    probe_records_at,
)
from ftbridge.drivers.emscon_commands import command_name
from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import UNIT_QUATERNION_TOLERANCE, pose_from_xyz_quat_floats

FloatArray = NDArray[np.float64]

#: The tracker's TPI port.
EMSCON_PORT = 700
#: Bytes asked for per ``recv``: about 60 records of 212 bytes.
_RECV_BYTES = 1 << 16
_NS_PER_S = 1_000_000_000
_NS_PER_US = 1_000
_SEQUENCE_MODULUS = 2**32

#: ``ES_TPS_Initialized`` of ``ES_TrackerProcessorStatus``.
_TPS_INITIALIZED = 5

#: Record statuses after which the position itself is unreliable.
_BAD_MEASUREMENT = frozenset({MeasurementStatus.SPEED_EXCEEDED, MeasurementStatus.PRISM_ERROR})

#: Status changes that invalidate the session's configuration while streaming.
_RECONFIGURING = frozenset(
    {
        SystemStatusChangeCode.UNITS_CHANGED,
        SystemStatusChangeCode.MEASUREMENT_MODE_CHANGED,
        SystemStatusChangeCode.CONTINUOUS_TIME_MODE_PARAMS_CHANGED,
    }
)


def status_text(status: int) -> str:
    """``"<value> (<ES_ResultStatus name>)"`` for messages; unknown values say so."""
    try:
        return f"{status} ({ResultStatus(status).name})"
    except ValueError:
        return f"{status} (not in the codec's ES_ResultStatus table)"


@dataclass(frozen=True, slots=True)
class EmsconConfig:
    """Where the tracker is and how to measure (validated on construction).

    Parameters
    ----------
    host : str
        Address of the tracker (or its emScon server).
    port : int
        TPI port (700).
    time_separation_ms : int
        Period of the continuous measurement (4 ms = 250 Hz).
    length_unit : LengthUnit
        Unit the tracker is told to report lengths in; the samples are in metres whatever
        it is.
    io_timeout_s : float
        Timeout of the connect and of each command answer.
    initialize_timeout_s : float
        Timeout of the answer to ``ES_C_Initialize`` (sent only to a tracker that is not
        initialised); 90 s, the time the CESAPI client allows.
    options : DriverOptions
        Queue, silence and backoff settings of the receive thread.
    """

    host: str
    port: int = EMSCON_PORT
    time_separation_ms: int = 4
    length_unit: LengthUnit = LengthUnit.METRE
    io_timeout_s: float = 2.0
    initialize_timeout_s: float = 90.0
    options: DriverOptions = field(default_factory=DriverOptions)

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise ConfigError(f"emscon.host must be a non-empty address, got {self.host!r}")
        port = self.port
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ConfigError(f"emscon.port must be a port number in 1..65535, got {port!r}")
        separation = self.time_separation_ms
        if (
            isinstance(separation, bool)
            or not isinstance(separation, int)
            or not 1 <= separation <= 60_000
        ):
            raise ConfigError(
                f"emscon.time_separation_ms must be an integer in 1..60000, got {separation!r}"
            )
        if self.length_unit not in METRES_PER_LENGTH_UNIT:
            raise ConfigError(
                f"emscon.length_unit must be one of {[u.name for u in LengthUnit]}, "
                f"got {self.length_unit!r}"
            )
        for name in ("io_timeout_s", "initialize_timeout_s"):
            timeout = getattr(self, name)
            if (
                isinstance(timeout, bool)
                or not isinstance(timeout, int | float)
                or not 0 < timeout < math.inf
            ):
                raise ConfigError(f"emscon.{name} must be a positive number, got {timeout!r}")
        if not isinstance(self.options, DriverOptions):
            raise ConfigError(f"emscon.options must be DriverOptions, got {self.options!r}")


class PoseStatus(enum.StrEnum):
    """What a :class:`TrackerSample` says about the T-Mac's pose."""

    OK = "ok"
    NOT_ENOUGH_LEDS = "not_enough_leds"
    INVALID = "invalid"
    BEAM_BROKEN = "beam_broken"


#: How the compiled chunk decoding builds the samples (``EmsconDriver.drain``).
_STAMPED = slot_builder(Stamped)

#: The counter of :class:`EmsconStats` each record's status adds to.
_STATUS_COUNTER = {
    PoseStatus.OK: "pose_ok",
    PoseStatus.NOT_ENOUGH_LEDS: "not_enough_leds",
    PoseStatus.INVALID: "pose_invalid",
}


@dataclass(frozen=True, slots=True, eq=False)
class TrackerSample:
    """One record of the tracker, or a beam-break event.

    Attributes
    ----------
    status : PoseStatus
    A_LT_T : ndarray, shape (4, 4), or None
        Pose of the T-Mac in the tracker frame, metres; only with ``PoseStatus.OK``.
    position_m : ndarray, shape (3,), or None
        The measured position in metres (None only for a beam-break event).
    record : ProbeMeasValue or None
        The record as received, in the units set with ``ES_C_SetUnits`` (the driver's
        compiled path decodes it when first read: :class:`ReceivedTrackerSample`).
    """

    status: PoseStatus
    A_LT_T: FloatArray | None
    position_m: FloatArray | None
    record: ProbeMeasValue | None

    @property
    def pose_available(self) -> bool:
        """True when ``A_LT_T`` is set."""
        return self.A_LT_T is not None


BEAM_BROKEN_EVENT = TrackerSample(PoseStatus.BEAM_BROKEN, None, None, None)


class ReceivedTrackerSample(TrackerSample):
    """A :class:`TrackerSample` whose ``record`` is decoded from the record's bytes when
    first read (then kept): the driver's compiled path builds its samples so, since most
    samples are never asked for their record (only the recorder does).

    Parameters
    ----------
    status, A_LT_T, position_m, record
        As :class:`TrackerSample` (``record`` is ignored with ``raw``).
    raw : bytes, optional
        The record's ``PROBE_MEAS_VALUE_T`` bytes.
    """

    __slots__ = ("_raw",)

    def __init__(
        self,
        status: PoseStatus,
        A_LT_T: FloatArray | None,
        position_m: FloatArray | None,
        record: ProbeMeasValue | None = None,
        raw: bytes | None = None,
    ) -> None:
        set_attribute = object.__setattr__  # the fields are frozen
        set_attribute(self, "status", status)
        set_attribute(self, "A_LT_T", A_LT_T)
        set_attribute(self, "position_m", position_m)
        if raw is None:  # a copy (dataclasses.replace, copy), with the record
            set_attribute(self, "record", record)
        set_attribute(self, "_raw", raw)

    def __getattr__(self, name: str) -> Any:
        # only called for an attribute not set: the record before its first read
        if name != "record":
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        record = probe_meas_value(PROBE_MEAS_VALUE_T.unpack(self._raw))
        object.__setattr__(self, "record", record)
        return record


def tracker_sample(
    value: ProbeMeasValue, *, length_unit: int, packet_status: int = ResultStatus.ALL_OK
) -> TrackerSample:
    """Turn one record into a sample: status, position in metres and, if usable, the pose.

    Parameters
    ----------
    value : ProbeMeasValue
        A record of a ``ProbeContinuousResultT`` packet.
    length_unit : int
        The length unit in force (the last ``ES_C_SetUnits``).
    packet_status : int
        The packet's ``ES_ResultStatus``; anything but ``ALL_OK`` invalidates its records.

    Returns
    -------
    TrackerSample
        ``A_LT_T = [R(q) p; 0 1]`` with ``p`` in metres and ``R(q)`` from the normalised
        scalar-first quaternion, only when every check passes.
    """
    xyz = position_in_metres(value, length_unit)
    position = np.array(xyz)
    flags = value.rotation_flags
    if (
        packet_status != ResultStatus.ALL_OK
        or value.status in _BAD_MEASUREMENT
        or not all(map(math.isfinite, xyz))
    ):
        return TrackerSample(PoseStatus.INVALID, None, position, value)
    if flags.not_enough_leds:
        return TrackerSample(PoseStatus.NOT_ENOUGH_LEDS, None, position, value)
    if not flags.pose_usable:
        return TrackerSample(PoseStatus.INVALID, None, position, value)
    try:
        pose = pose_from_xyz_quat_floats(xyz, value.quaternion_wxyz)
    except ValueError:  # not a unit quaternion (or NaN)
        return TrackerSample(PoseStatus.INVALID, None, position, value)
    return TrackerSample(PoseStatus.OK, pose, position, value)


#: ``lRotationStatus`` bits that decide a pose: the 6D-valid flag and the six error flags.
_ROTATION_DECIDING = sum(
    1 << bit
    for bit in (
        ROTATION_STATUS_6D_VALID_BIT,
        ROTATION_ERROR_6D_BIT,
        ROTATION_NOT_ENOUGH_LEDS_BIT,
        ROTATION_RMS_TOO_HIGH_BIT,
        ROTATION_ANGLE_OUT_OF_RANGE_BIT,
        ROTATION_FROZEN_6D_VALUES_BIT,
        ROTATION_DISTANCE_OUT_OF_RANGE_BIT,
    )
)
#: Their value when the pose is usable: 6D valid, no error flag.
_ROTATION_USABLE = 1 << ROTATION_STATUS_6D_VALID_BIT
_isfinite = math.isfinite


def fast_tracker_sample(
    value: ProbeMeasValue, length_scale: float, packet_status: int
) -> TrackerSample | None:
    """:func:`tracker_sample` for the common record (every check passes, ``PoseStatus.OK``),
    without its per-record lookups; None for any other record (``tracker_sample`` then
    decides). ``length_scale`` is metres per length unit (``length_scale_to_metres``).
    """
    if (
        packet_status != ResultStatus.ALL_OK
        or value.rotation_status & _ROTATION_DECIDING != _ROTATION_USABLE
        or value.status in _BAD_MEASUREMENT
    ):
        return None
    px, py, pz = value.position
    xyz = (px * length_scale, py * length_scale, pz * length_scale)
    if not (_isfinite(xyz[0]) and _isfinite(xyz[1]) and _isfinite(xyz[2])):
        return None
    try:
        pose = pose_from_xyz_quat_floats(xyz, value.quaternion_wxyz)
    except ValueError:  # not a unit quaternion (or NaN)
        return None
    return TrackerSample(PoseStatus.OK, pose, np.array(xyz), value)


class ReplyStream:
    """Cut the tracker's TCP byte stream into packets; a partial packet waits for more bytes.

    :meth:`feed` appends received bytes, :meth:`next_message` decodes one packet at a time
    (so a reader can stop after the packet it waits for and leave the rest buffered).
    """

    def __init__(self) -> None:
        self._data = b""
        self._offset = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes received but not yet decoded."""
        return len(self._data) - self._offset

    def feed(self, chunk: bytes) -> None:
        """Append received bytes."""
        if self._offset == len(self._data):  # everything decoded: no copy of bytes
            self._data = bytes(chunk)
            self._offset = 0
        elif self._offset:
            self._data = self._data[self._offset :] + chunk
            self._offset = 0
        else:
            self._data += chunk

    def next_message(self) -> ReplyMessage | None:
        """The next whole packet, or None until more bytes arrive.

        Raises
        ------
        EmsconCodecError
            The packet at the front is malformed; the buffered bytes are discarded (the
            framing is lost).
        """
        try:
            message, used = decode_reply(memoryview(self._data)[self._offset :])
        except EmsconCodecError:
            self.clear()
            raise
        self._offset += used
        return message

    def next_probe_packet(self) -> tuple[bytes, int, int, int] | None:
        """The front packet when it is a whole continuous probe result, consumed, as
        ``(buffer, offset of its first record, number of records, packet status)``; None
        otherwise (nothing is consumed: :meth:`next_message` decodes or rejects it).

        The records are read in place (``PROBE_MEAS_VALUE_T.unpack_from``), without the
        packet's message object.
        """
        data, offset = self._data, self._offset
        found = probe_records_at(data, offset)
        if found is None:
            return None
        size, status, count = found
        self._offset = offset + size
        return data, offset + PROBE_CONTINUOUS_RESULT_HEADER.size, count, status

    def clear(self) -> None:
        """Discard everything buffered (a new connection)."""
        self._data = b""
        self._offset = 0


@dataclass(frozen=True, slots=True)
class EmsconStats:
    """Counters of the tracker session (beyond the base's :class:`DriverHealth`).

    ``records`` = ``pose_ok + not_enough_leds + pose_invalid``. ``beam_breaks`` counts
    transitions into the broken state; ``beam_broken`` is the state now. ``record_gaps``
    counts records missing from the tracker's own clock (steps longer than the time
    separation), ``time_regressions`` records whose time did not advance.
    ``initializations`` counts the ``ES_C_Initialize`` commands sent to a tracker that was
    not initialised. ``unexpected_packets`` are results before a measurement was started and
    answers nobody waited for.
    """

    records: int = 0
    pose_ok: int = 0
    not_enough_leds: int = 0
    pose_invalid: int = 0
    beam_breaks: int = 0
    beam_broken: bool = False
    error_responses: int = 0
    last_error_status: int | None = None
    status_changes: int = 0
    unhandled_packets: int = 0
    unexpected_packets: int = 0
    initializations: int = 0
    record_gaps: int = 0
    time_regressions: int = 0


class EmsconDriver(DriverBase[bytes, TrackerSample]):
    """emScon TPI client streaming the T-Mac's pose: see the module docstring.

    Parameters
    ----------
    config : EmsconConfig
        Nothing is sent or read before :meth:`start`.

    Examples
    --------
    >>> with EmsconDriver(EmsconConfig(host="192.168.0.10")) as tracker:  # doctest: +SKIP
    ...     sample = tracker.recv(timeout_s=1.0)
    ...     pose = sample.payload.A_LT_T
    """

    malformed_input_errors = (EmsconCodecError,)
    pollable = True

    def __init__(self, config: EmsconConfig) -> None:
        super().__init__(
            f"emscon@{config.host}:{config.port}",
            options=config.options,
            sequence_modulus=_SEQUENCE_MODULUS,
        )
        self._config = config
        self._sock: socket.socket | None = None
        self._poller: select.poll | None = None
        #: The last recv returned less than _RECV_BYTES (see _read_raw).
        self._drained = False
        self._stream = ReplyStream()
        self._measuring = False
        self._reset_reason: str | None = None
        self._beam_broken = False
        self._emitted = 0
        self._last_record_ns: int | None = None
        self._period_ns = config.time_separation_ms * 1_000_000
        self._length_scale = METRES_PER_LENGTH_UNIT[config.length_unit]
        core = sample_core.compiled()
        #: The compiled twin of the records' decoding (``_on_records``), or None.
        self._core_samples = None if core is None else core.probe_samples
        #: The compiled twin of a whole chunk's decoding, counting and stamping (``drain``).
        self._core_batch = None if core is None else core.probe_batch
        self._counts_lock = threading.Lock()
        #: The integer counters of :class:`EmsconStats`, by field name, updated in place
        #: (a dataclass copied per record cost a quarter of the record's decoding).
        self._counts: dict[str, int] = {
            f.name: 0
            for f in dataclasses.fields(EmsconStats)
            if f.name not in ("beam_broken", "last_error_status")
        }
        self._last_error_status: int | None = None
        self._session: tuple[tuple[int, CommandMessage], ...] = (
            (
                CommandCode.SET_UNITS,
                SetUnits(
                    config.length_unit,
                    AngleUnit.RADIAN,
                    TemperatureUnit.CELSIUS,
                    PressureUnit.MBAR,
                    HumidityUnit.RELATIVE_HUMIDITY,
                ),
            ),
            (CommandCode.SET_MEASUREMENT_MODE, SetMeasurementMode(MeasMode.SIX_D_CONTINUOUS_TIME)),
            (
                CommandCode.SET_CONTINUOUS_TIME_MODE_PARAMS,
                SetContinuousTimeModeParams(config.time_separation_ms, 0, False),
            ),
            (CommandCode.START_MEASUREMENT, StartMeasurement()),
        )

    @property
    def config(self) -> EmsconConfig:
        return self._config

    def stats(self) -> EmsconStats:
        """A snapshot of the session counters."""
        with self._counts_lock:
            return EmsconStats(
                **self._counts,
                beam_broken=self._beam_broken,
                last_error_status=self._last_error_status,
            )

    def health(self) -> DriverHealth:
        """The base's health, with the records the tracker skipped counted as ``gaps``
        (TCP itself loses nothing; the tracker's clock shows what it never sent)."""
        health = super().health()
        return dataclasses.replace(health, gaps=health.gaps + self.stats().record_gaps)

    def _count(self, **increments: int) -> None:
        with self._counts_lock:
            for name, n in increments.items():
                self._counts[name] += n

    # --- session set-up ----------------------------------------------------------------

    def _open_transport(self) -> None:
        c = self._config
        self._stream.clear()
        self._drained = False
        self._reset_reason = None
        self._beam_broken = False
        self._last_record_ns = None
        try:
            sock = socket.create_connection((c.host, c.port), timeout=c.io_timeout_s)
        except OSError as err:
            raise DriverError(f"{self._name}: cannot connect: {err}") from err
        self._sock = sock  # from here on _close_transport closes it, whatever fails next
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._initialize_if_needed(sock)
            for code, command in self._session:
                self._execute(sock, code, command)
            self._measuring = True
            sock.setblocking(False)
            poller = select.poll()
            poller.register(sock, select.POLLIN)
        except OSError as err:
            raise DriverError(f"{self._name}: setting up the session failed: {err}") from err
        self._poller = poller

    def _initialize_if_needed(self, sock: socket.socket) -> None:
        """``ES_C_GetSystemStatus``, then ``ES_C_Initialize`` unless the tracker says it is
        initialised."""
        answer = self._execute(
            sock, CommandCode.GET_SYSTEM_STATUS, OtherCommand(CommandCode.GET_SYSTEM_STATUS)
        )
        fields = answer_fields(answer)
        if fields is None:
            raise DriverError(
                f"{self._name}: the answer to ES_C_GetSystemStatus has {len(answer.payload)} "
                "bytes after the status, not the layout's"
            )
        if fields["trackerProcessorStatus"] == _TPS_INITIALIZED:
            return
        self._execute(
            sock,
            CommandCode.INITIALIZE,
            OtherCommand(CommandCode.INITIALIZE),
            timeout_s=self._config.initialize_timeout_s,
        )
        self._count(initializations=1)

    def _execute(
        self,
        sock: socket.socket,
        code: int,
        command: CommandMessage,
        timeout_s: float | None = None,
    ) -> CommandAnswer:
        """Send one command and wait for its answer; raise DriverError unless it is AllOK."""
        name = command_name(code)
        try:
            sock.sendall(encode_command(command))
        except OSError as err:
            raise DriverError(f"{self._name}: sending {name} failed: {err}") from err
        timeout_s = self._config.io_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                reply = self._stream.next_message()
            except EmsconCodecError as err:
                raise DriverError(
                    f"{self._name}: malformed packet while waiting for the answer to {name}: {err}"
                ) from err
            match reply:
                case None:
                    self._stream.feed(self._recv_before(sock, deadline, name, timeout_s))
                case CommandAnswer(command=answered, status=status) if answered == code:
                    if status != ResultStatus.ALL_OK:
                        raise DriverError(
                            f"{self._name}: {name} failed with status {status_text(status)}"
                        )
                    return reply
                case ErrorResponse(command=failed, status=status) if failed == code:
                    raise DriverError(
                        f"{self._name}: {name} failed: the tracker sent error status "
                        f"{status_text(status)}"
                    )
                case ErrorResponse(status=status):  # about another command
                    with self._counts_lock:
                        self._counts["error_responses"] += 1
                        self._last_error_status = status
                case SystemStatusChange():
                    self._count(status_changes=1)
                case UnhandledPacket() | MeasurementResult():
                    self._count(unhandled_packets=1)
                case _:  # results of an earlier measurement, answers nobody waits for
                    self._count(unexpected_packets=1)

    def _recv_before(
        self, sock: socket.socket, deadline: float, name: str, timeout_s: float
    ) -> bytes:
        remaining_s = deadline - time.monotonic()
        if remaining_s <= 0:
            raise DriverError(f"{self._name}: no answer to {name} within {timeout_s} s")
        sock.settimeout(remaining_s)
        try:
            chunk = sock.recv(_RECV_BYTES)
        except TimeoutError as err:
            raise DriverError(f"{self._name}: no answer to {name} within {timeout_s} s") from err
        except OSError as err:
            raise DriverError(f"{self._name}: waiting for the answer to {name}: {err}") from err
        if not chunk:
            raise DriverError(
                f"{self._name}: the tracker closed the connection before answering {name}"
            )
        return chunk

    # --- DriverBase hooks ------------------------------------------------------------

    def drain(self) -> list[Stamped[TrackerSample]]:
        """Every unread sample, oldest first, without waiting.

        Pulled, with the compiled core and nothing buffered: what one read of the socket
        brings is decoded, counted, numbered and stamped in one call (``probe_batch``) when
        it is whole continuous probe packets of usable records -- the stream while
        measuring -- and handed over as the receive step would
        (:meth:`DriverBase._hand_over`); any other chunk is decoded as the receive step
        decodes it. The same samples and counters either way (tests/test_emscon_records.py).
        One read per call: what a full read left waiting is read at the next.
        """
        core = self._core_batch
        if (
            core is None
            or self._reset_reason is not None
            or self._stream.pending_bytes
            or not self._reads_directly()
        ):
            return super().drain()
        try:
            return self._read_and_hand_over(core)
        except Exception as err:  # as the receive step in the caller's thread: it failed
            self._fail(err)
            return []

    def _read_and_hand_over(self, core: Callable[..., Any]) -> list[Stamped[TrackerSample]]:
        """:meth:`drain`'s one read of the socket and its samples, nothing buffered;
        ``core`` is ``probe_batch`` of the compiled core."""
        try:
            chunk = self._read_raw(0.0)
        except self.transport_errors as err:
            return self._hand_over([], err, 0, self._last_stamp_ns)
        if chunk is None:
            return self._hand_over([], None, 0, self._last_stamp_ns)
        # stamped when read, as the receive step stamps a unit without an arrival stamp
        host_ns = self._last_stamp_ns = max(time.monotonic_ns(), self._last_stamp_ns)
        got = core(
            chunk,
            self._length_scale,
            UNIT_QUATERNION_TOLERANCE,
            ReceivedTrackerSample,
            PoseStatus.OK,
            _STAMPED,
            self._tracker,
            host_ns,
            self._emitted,
            _SEQUENCE_MODULUS,
            self._last_record_ns,
            self._period_ns,
        )
        if got is None:  # not the common stream: decoded as the receive step decodes it
            return self._hand_over([(host_ns, None, chunk)], None, 0, host_ns)
        items, self._emitted, self._last_record_ns, gaps, regressions = got
        if items:
            self._beam_broken = False
            records = len(items)
            with self._counts_lock:  # as _count_record, once for the chunk
                counts = self._counts
                counts["records"] += records
                counts[_STATUS_COUNTER[PoseStatus.OK]] += records
                counts["record_gaps"] += gaps
                counts["time_regressions"] += regressions
        return self._hand_over(items, None, len(items), host_ns)

    def _transport_fileno(self) -> int | None:
        sock = self._sock
        return None if sock is None else sock.fileno()

    def _read_raw(self, timeout_s: float) -> bytes | None:
        if self._reset_reason is not None:
            raise DriverError(f"{self._name}: {self._reset_reason}; reconnecting")
        sock, poller = self._sock, self._poller
        if sock is None or poller is None:
            raise DriverError(f"{self._name} has no open connection")
        if self._drained:
            # The last recv returned less than it asked for: the socket was empty then.
            # Whether anything came since, a poll says without recv's BlockingIOError.
            self._drained = False
            if timeout_s <= 0 and not poller.poll(0):
                return None
        try:
            chunk = sock.recv(_RECV_BYTES)
        except BlockingIOError:
            if timeout_s <= 0 or not poller.poll(math.ceil(timeout_s * 1000)):
                return None
            try:
                chunk = sock.recv(_RECV_BYTES)
            except BlockingIOError:
                return None
        if not chunk:
            raise DriverError(f"{self._name}: the tracker closed the connection")
        self._drained = len(chunk) < _RECV_BYTES
        return chunk

    def _decode(self, raw: bytes) -> list[Decoded[TrackerSample]]:
        if self._reset_reason is not None:  # the session is being reset: ignore the rest
            return []
        stream = self._stream
        stream.feed(raw)
        samples: list[Decoded[TrackerSample]] = []
        while self._reset_reason is None and stream.pending_bytes:
            probe = stream.next_probe_packet()
            if probe is not None:
                self._on_records(samples, *probe)
                continue
            try:
                message = stream.next_message()
            except EmsconCodecError as err:
                self._reset_reason = f"framing lost ({err})"
                raise
            if message is None:
                break
            samples.extend(self._on_message(message))
        return samples

    def _close_transport(self) -> None:
        sock, self._sock, self._poller = self._sock, None, None
        measuring, self._measuring = self._measuring, False
        if sock is None:
            return
        if measuring:
            try:
                sock.setblocking(False)
                sock.send(encode_command(StopMeasurement()))
            except OSError:
                pass  # the tracker is gone or its buffer is full: closing ends it too
        sock.close()

    def _wants_input(self) -> bool:
        return not self._beam_broken

    # --- stream messages ---------------------------------------------------------------

    def _emit(self, sample: TrackerSample, device_ns: int | None) -> Decoded[TrackerSample]:
        decoded = Decoded(self._emitted % _SEQUENCE_MODULUS, sample, device_ns)
        self._emitted += 1
        return decoded

    def _on_message(self, message: ReplyMessage) -> list[Decoded[TrackerSample]]:
        match message:
            case ContinuousProbeResult():
                return [self._on_record(value, message.status) for value in message.values]
            case ErrorResponse(command=command, status=status):
                with self._counts_lock:
                    self._counts["error_responses"] += 1
                    self._last_error_status = status
                if command == CommandCode.START_MEASUREMENT:
                    return self._on_beam_lost()
            case SystemStatusChange(code=code):
                self._count(status_changes=1)
                if code == SystemStatusChangeCode.MEAS_STATUS_NOT_READY:
                    return self._on_beam_lost()
                if code == SystemStatusChangeCode.MEAS_STATUS_READY and self._beam_broken:
                    self._beam_broken = False
                    self._expect_input_from_now()
                elif code in _RECONFIGURING:
                    self._reset_reason = (
                        f"the tracker reports {SystemStatusChangeCode(code).name} while "
                        "streaming: setting the session up again"
                    )
            case UnhandledPacket() | MeasurementResult():
                self._count(unhandled_packets=1)
            case CommandAnswer():
                self._count(unexpected_packets=1)
        return []

    def _on_beam_lost(self) -> list[Decoded[TrackerSample]]:
        if self._beam_broken:
            return []
        self._beam_broken = True
        self._last_record_ns = None  # no record gaps across a break
        self._count(beam_breaks=1)
        return [self._emit(BEAM_BROKEN_EVENT, None)]

    def _on_records(
        self,
        samples: list[Decoded[TrackerSample]],
        buffer: bytes,
        offset: int,
        count: int,
        packet_status: int,
    ) -> None:
        """Append the samples of the ``count`` records at ``buffer[offset:]`` (one packet)."""
        core = self._core_samples
        if core is not None:
            fast = core(
                buffer,
                offset,
                count,
                packet_status,
                self._length_scale,
                UNIT_QUATERNION_TOLERANCE,
                ReceivedTrackerSample,
                PoseStatus.OK,
            )
            if fast is not None:  # None: a record the Python path decides
                for sample, device_ns in fast:
                    samples.append(self._count_record(sample, device_ns))
                return
        unpack_from, size = PROBE_MEAS_VALUE_T.unpack_from, PROBE_MEAS_VALUE_T.size
        for k in range(count):
            fields = unpack_from(buffer, offset + k * size)
            samples.append(self._on_record(probe_meas_value(fields), packet_status))

    def _on_record(self, value: ProbeMeasValue, packet_status: int) -> Decoded[TrackerSample]:
        sample = fast_tracker_sample(value, self._length_scale, packet_status)
        if sample is None:
            sample = tracker_sample(
                value, length_unit=self._config.length_unit, packet_status=packet_status
            )
        # t_device = lTime1 * 1e9 + lTime2 * 1e3  [ns]
        return self._count_record(sample, value.time_s * _NS_PER_S + value.time_us * _NS_PER_US)

    def _count_record(self, sample: TrackerSample, device_ns: int) -> Decoded[TrackerSample]:
        """Count a record's sample (its status, the gaps and regressions of the tracker's
        clock) and number it."""
        self._beam_broken = False
        gaps = regressions = 0
        last_ns = self._last_record_ns
        if last_ns is not None:
            step_ns = device_ns - last_ns
            if step_ns <= 0:
                regressions = 1
            else:
                # missing records = round(step / T) - 1
                gaps = max(0, (step_ns + self._period_ns // 2) // self._period_ns - 1)
        if regressions == 0:
            self._last_record_ns = device_ns
        with self._counts_lock:
            counts = self._counts
            counts["records"] += 1
            counts[_STATUS_COUNTER[sample.status]] += 1
            counts["record_gaps"] += gaps
            counts["time_regressions"] += regressions
        return self._emit(sample, device_ns)
