"""ftbridge's messages and their wire forms: protobuf (the default) and JSON.

Every message is a frozen dataclass here and a message of the same name in
``proto/ftbridge.proto`` with the same field names:

- outputs, published on zenoh: :class:`WrenchSample` (``wrench/raw``, ``wrench/filtered``,
  ``wrench/compensated``), :class:`SensorPose` (``pose/sensor``), :class:`Status`
  (``status``, holding :class:`StreamStatus` and :class:`RecorderStatus`);
- inputs, recorded to MCAP: :class:`ForceTorqueInput`, :class:`TrackerInput`,
  :class:`RobotInput`, built from the drivers' samples by :func:`force_torque_input`,
  :func:`tracker_input` and :func:`robot_input`.

:func:`encode` / :func:`decode` turn a message into bytes and back for ``encoding =
"protobuf"`` or ``"json"``; both forms carry the same content. In JSON a message is one
object whose keys are the field names; vectors are lists, enums their lower-case names
(``"tracker"``, ``"pose_stale"``), absent optional values ``null``. :func:`zenoh_encoding`
names the payload for zenoh (``application/protobuf;ftbridge.WrenchSample``, as
``zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(...)`` writes it), and
:data:`FILE_DESCRIPTOR_SET` is the schema as MCAP and Foxglove want it: a serialized
``google.protobuf.FileDescriptorSet``.

Vectors are tuples of floats (``force`` and ``torque`` 3, ``position`` 3,
``quaternion_wxyz`` 4 scalar first, ``wrench`` 6); times are integer nanoseconds, ``*_ns``
on the host's monotonic clock except ``utc_ns``.
"""

from __future__ import annotations

import enum
import json
import math
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields, is_dataclass
from typing import Any, Literal, TypeVar

from google.protobuf.message import DecodeError

from ftbridge.daemon.wire import ftbridge_pb2 as pb
from ftbridge.drivers.base import DriverHealth, FtReading, Stamped
from ftbridge.drivers.egm import EgmSample
from ftbridge.drivers.emscon import PoseStatus, TrackerSample
from ftbridge.errors import FtBridgeError

PayloadEncoding = Literal["protobuf", "json"]

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
_UINT32_MAX, _UINT64_MAX = 2**32 - 1, 2**64 - 1
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


class MessageDecodeError(FtBridgeError, ValueError):
    """A payload is not a valid message of the expected type."""


class PoseSource(enum.StrEnum):
    """Which measurement gave the sensor's orientation in the gravity frame."""

    NONE = "none"
    TRACKER = "tracker"
    ROBOT = "robot"


class Flag(enum.StrEnum):
    """Conditions attached to a wrench or pose sample (see ``proto/ftbridge.proto``)."""

    POSE_STALE = "pose_stale"
    POSE_EXTRAPOLATED = "pose_extrapolated"
    SENSOR_SATURATED = "sensor_saturated"
    SENSOR_FAULT = "sensor_fault"
    FILTER_SETTLING = "filter_settling"
    UNCALIBRATED = "uncalibrated"
    INPUT_GAP = "input_gap"
    TIME_UNCERTAIN = "time_uncertain"
    MOTION_SETTLING = "motion_settling"


# --- validation ------------------------------------------------------------------------


def _check_vector(values: tuple[float, ...], lengths: tuple[int, ...], name: str) -> None:
    if not isinstance(values, tuple) or len(values) not in lengths:
        expected = " or ".join(str(n) for n in lengths)
        raise ValueError(f"{name} must be a tuple of {expected} floats, got {values!r}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite, got {values!r}")


def _check_int(value: int, low: int, high: int, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")


def _check_time(value: int, name: str) -> None:
    _check_int(value, _INT64_MIN, _INT64_MAX, name)


def _check_unsigned(value: int, name: str, high: int = _UINT64_MAX) -> None:
    _check_int(value, 0, high, name)


def _check_finite(value: float, name: str) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


# --- outputs ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WrenchSample:
    """A wrench at one force/torque sample: raw, filtered or compensated.

    Attributes
    ----------
    seq : int
        Increments by one per force/torque sample (uint64).
    t_ns, utc_ns : int
        Acquisition time on the host's monotonic clock and in UTC.
    frame : str
        Reference point and axes (:data:`ftbridge.daemon.wire.topics.FRAMES`): ``"sensor"``,
        ``"tcp"``, ``"tcp@sensor"``, ``"tcp@tracker"``, ``"tcp@base"``.
    force : tuple of 3 float
        ``[fx, fy, fz]``, N.
    torque : tuple of 3 float
        ``[tx, ty, tz]``, N*m.
    pose_source : PoseSource
        Source of the pose the gravity load was computed with.
    flags : frozenset of Flag
    sensor_seq : int
        The sensor's own counter of this sample as on the wire (Net F/T ``ft_sequence``,
        CAN sample number, CANopen counter; it wraps), joining the output to the device's
        record; 0 when unknown.
    pose_age_ns : int or None
        How far the pose lies from a pose measurement: 0 when interpolated between two
        samples around ``t_ns``, ``t_ns`` minus the newest sample's acquisition when
        extrapolated; when stale, that of the pose served last plus the time since; None
        without a pose.
    sigma_force, sigma_torque : tuple of 3 float, or empty
        One-sigma bound from the calibration's parameter covariance, same frame and point;
        empty unless asked for per sample (``[control] uncertainty_per_sample``).
    tool : str
        The named payload whose gravity load a compensated wrench had removed; empty on raw
        and filtered wrenches and without a named tool.
    """

    seq: int
    t_ns: int
    utc_ns: int
    frame: str
    force: tuple[float, ...]
    torque: tuple[float, ...]
    pose_source: PoseSource
    flags: frozenset[Flag] = frozenset()
    sensor_seq: int = 0
    pose_age_ns: int | None = None
    sigma_force: tuple[float, ...] = ()
    sigma_torque: tuple[float, ...] = ()
    tool: str = ""

    def __post_init__(self) -> None:
        # Up to 21000 of these a second at 7000 Hz: one expression accepts the usual case
        # (exact types, in range; NaN and infinity survive a sum), and anything it does not
        # accept goes through the field-by-field checks, which name what is wrong.
        seq, sensor_seq, t_ns, utc_ns = self.seq, self.sensor_seq, self.t_ns, self.utc_ns
        force, torque, sf, st = self.force, self.torque, self.sigma_force, self.sigma_torque
        try:
            usual = (
                type(seq) is int
                and type(sensor_seq) is int
                and type(t_ns) is int
                and type(utc_ns) is int
                and 0 <= seq <= _UINT64_MAX
                and 0 <= sensor_seq <= _UINT64_MAX
                and _INT64_MIN <= t_ns <= _INT64_MAX
                and _INT64_MIN <= utc_ns <= _INT64_MAX
                and type(force) is tuple
                and type(torque) is tuple
                and len(force) == 3
                and len(torque) == 3
                and type(sf) is tuple
                and type(st) is tuple
                and len(sf) in (0, 3)
                and len(st) in (0, 3)
                and math.isfinite(sum(force) + sum(torque) + sum(sf) + sum(st))
                and (self.pose_age_ns is None or type(self.pose_age_ns) is int)
                and type(self.tool) is str
            )
        except TypeError:  # a vector of something else than numbers
            usual = False
        if usual:
            return
        _check_unsigned(seq, "seq")
        _check_unsigned(sensor_seq, "sensor_seq")
        _check_time(t_ns, "t_ns")
        _check_time(utc_ns, "utc_ns")
        _check_vector(force, (3,), "force")
        _check_vector(torque, (3,), "torque")
        if self.pose_age_ns is not None:
            _check_time(self.pose_age_ns, "pose_age_ns")
        if type(self.tool) is not str:
            raise ValueError(f"tool must be a string, got {self.tool!r}")
        _check_vector(self.sigma_force, (0, 3), "sigma_force")
        _check_vector(self.sigma_torque, (0, 3), "sigma_torque")


@dataclass(frozen=True, slots=True)
class SensorPose:
    """The sensor's pose in the tracker (gravity) frame at one force/torque sample.

    Attributes
    ----------
    seq : int
        ``seq`` of the :class:`WrenchSample` this pose belongs to.
    t_ns, utc_ns : int
        The time the pose was evaluated at (host monotonic, UTC).
    frame : str
        The frame the pose is expressed in (``"tracker"``).
    position : tuple of 3 float
        m.
    quaternion_wxyz : tuple of 4 float
        Unit quaternion, scalar first.
    source : PoseSource
    flags : frozenset of Flag
    """

    seq: int
    t_ns: int
    utc_ns: int
    frame: str
    position: tuple[float, ...]
    quaternion_wxyz: tuple[float, ...]
    source: PoseSource
    flags: frozenset[Flag] = frozenset()

    def __post_init__(self) -> None:
        _check_unsigned(self.seq, "seq")
        _check_time(self.t_ns, "t_ns")
        _check_time(self.utc_ns, "utc_ns")
        _check_vector(self.position, (3,), "position")
        _check_vector(self.quaternion_wxyz, (4,), "quaternion_wxyz")


@dataclass(frozen=True, slots=True)
class StreamStatus:
    """Health of one input stream: a driver's :class:`~ftbridge.drivers.base.DriverHealth`.

    ``age_s`` is the time since the last sample (None before the first); the counters are
    those of ``DriverHealth``; ``last_error`` the latest transport error; ``kernel_dropped``
    the datagrams the operating system dropped before the driver read them.
    """

    name: str
    state: str
    rate_hz: float
    age_s: float | None
    received: int
    accepted: int
    gaps: int
    duplicates: int
    reordered: int
    resyncs: int
    malformed: int
    dropped: int
    queued: int
    reconnects: int
    last_error: str | None = None
    kernel_dropped: int = 0

    def __post_init__(self) -> None:
        _check_finite(self.rate_hz, "rate_hz")
        if self.age_s is not None:
            _check_finite(self.age_s, "age_s")
        for name in _STREAM_COUNTERS:
            _check_unsigned(getattr(self, name), name)

    @classmethod
    def from_health(cls, health: DriverHealth) -> StreamStatus:
        """The status of a driver from its health snapshot."""
        return cls(
            name=health.name,
            state=health.state,
            rate_hz=health.rate_hz,
            age_s=health.last_sample_age_s,
            received=health.received,
            accepted=health.accepted,
            gaps=health.gaps,
            duplicates=health.duplicates,
            reordered=health.reordered,
            resyncs=health.resyncs,
            malformed=health.malformed,
            dropped=health.dropped,
            queued=health.queued,
            reconnects=health.reconnects,
            last_error=health.last_error,
            kernel_dropped=health.kernel_dropped,
        )


_STREAM_COUNTERS = (
    "received",
    "accepted",
    "gaps",
    "duplicates",
    "reordered",
    "resyncs",
    "malformed",
    "dropped",
    "queued",
    "reconnects",
    "kernel_dropped",
)


@dataclass(frozen=True, slots=True)
class RecorderStatus:
    """State of the MCAP recorder.

    Attributes
    ----------
    state : str
        ``off`` (not started), ``recording``, ``failed`` (stopped on an error) or ``closed``.
    file : str or None
        The file being written.
    files : int
        Files begun so far.
    written : int
        Messages handed to the operating system (flushed to the file).
    dropped : int
        Messages lost: pushed out of a full queue, refused while not recording, or not
        yet flushed when a write failed (``written + dropped`` = messages recorded).
    bytes_written : int
        Bytes written over all files.
    error : str or None
        Why recording stopped.
    """

    state: str
    file: str | None
    files: int
    written: int
    dropped: int
    bytes_written: int
    error: str | None = None

    def __post_init__(self) -> None:
        for name in ("files", "written", "dropped", "bytes_written"):
            _check_unsigned(getattr(self, name), name)


@dataclass(frozen=True, slots=True)
class PipelineCounts:
    """What the pipeline did with the F/T samples since start (``proto/ftbridge.proto``).

    Every sample is counted once in ``processed`` and then once in ``published``,
    ``uncalibrated`` or ``no_pose_yet``; the others count published samples by flag or
    pose source.
    """

    processed: int = 0
    published: int = 0
    uncalibrated: int = 0
    no_pose_yet: int = 0
    pose_stale: int = 0
    robot_pose: int = 0
    sensor_saturated: int = 0
    sensor_fault: int = 0
    clock_steps: int = 0
    input_gaps: int = 0
    time_uncertain: int = 0
    tcp_unserved: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_unsigned(getattr(self, f.name), f.name)


@dataclass(frozen=True, slots=True)
class Status:
    """The daemon's status, published at 1 Hz and on change.

    ``tool`` is the active named payload (empty without one); ``pose_warning`` is non-empty
    while a configured pose stream goes unused for want of a frame (the tracker without the
    calibration's ``tmac_to_sensor``); ``calibration_warning`` is non-empty while the
    calibration's payload must not be used (``payload_invalid``: nothing is compensated).
    ``sigma_force`` and ``sigma_torque`` are the one-sigma bound of the compensated wrench
    (sensor origin, sensor axes) at the latest pose, empty without a parameter covariance;
    ``tcp_frame`` is the frame ``wrench/tcp`` is published in, empty when it cannot be.
    """

    t_ns: int
    utc_ns: int
    state: str
    pose_source: PoseSource
    calibration_id: str
    filter_id: str
    streams: tuple[StreamStatus, ...] = ()
    recorder: RecorderStatus | None = None
    pipeline: PipelineCounts | None = None
    sigma_force: tuple[float, ...] = ()
    sigma_torque: tuple[float, ...] = ()
    tcp_frame: str = ""
    tool: str = ""
    pose_warning: str = ""
    calibration_warning: str = ""

    def __post_init__(self) -> None:
        _check_time(self.t_ns, "t_ns")
        _check_time(self.utc_ns, "utc_ns")
        _check_vector(self.sigma_force, (0, 3), "sigma_force")
        _check_vector(self.sigma_torque, (0, 3), "sigma_torque")


# --- inputs ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ForceTorqueInput:
    """One force/torque sample as a driver delivered it (Net F/T RDT or CAN, CANopen).

    Attributes
    ----------
    host_ns : int
        Host receive time.
    sequence : int
        The device's sample counter as on the wire (it wraps).
    device_time_ns : int or None
        The device's clock (from the unwrapped counter), when known.
    wrench : tuple of 6 float
        ``[fx, fy, fz, tx, ty, tz]``, N and N*m, as the driver scaled it.
    counts : tuple of int
        The same in raw counts (6 values), or empty when the device sends none.
    status : int
        Device status word; 0 is healthy.
    temp_c : float or None
        Sensor temperature, when known.
    """

    host_ns: int
    sequence: int
    device_time_ns: int | None
    wrench: tuple[float, ...]
    counts: tuple[int, ...] = ()
    status: int = 0
    temp_c: float | None = None

    def __post_init__(self) -> None:
        _check_time(self.host_ns, "host_ns")
        _check_unsigned(self.sequence, "sequence")
        if self.device_time_ns is not None:
            _check_time(self.device_time_ns, "device_time_ns")
        _check_vector(self.wrench, (6,), "wrench")
        if len(self.counts) not in (0, 6):
            raise ValueError(f"counts must hold 0 or 6 values, got {self.counts!r}")
        for count in self.counts:
            _check_int(count, _INT32_MIN, _INT32_MAX, "counts")
        _check_unsigned(self.status, "status", _UINT32_MAX)
        if self.temp_c is not None:
            _check_finite(self.temp_c, "temp_c")


@dataclass(frozen=True, slots=True)
class TrackerInput:
    """One laser tracker record, or a beam-break event, as the emScon driver delivered it.

    Attributes
    ----------
    host_ns, sequence, device_time_ns
        As in :class:`ForceTorqueInput`.
    status : PoseStatus
    position : tuple of 3 float, or empty
        The measured position, m; empty for a beam-break event.
    quaternion_wxyz : tuple of 4 float, or empty
        The measured orientation as received (not normalised); empty without a record.
    measurement_status, rotation_status : int
        The record's ``ES_MeasurementStatus`` and ``lRotationStatus`` (0 without a record).
    """

    host_ns: int
    sequence: int
    device_time_ns: int | None
    status: PoseStatus
    position: tuple[float, ...] = ()
    quaternion_wxyz: tuple[float, ...] = ()
    measurement_status: int = 0
    rotation_status: int = 0

    def __post_init__(self) -> None:
        _check_time(self.host_ns, "host_ns")
        _check_unsigned(self.sequence, "sequence")
        if self.device_time_ns is not None:
            _check_time(self.device_time_ns, "device_time_ns")
        # A record that failed its checks may hold NaN: only the lengths are checked.
        if len(self.position) not in (0, 3) or len(self.quaternion_wxyz) not in (0, 4):
            raise ValueError(
                "position must hold 0 or 3 values and quaternion_wxyz 0 or 4, got "
                f"{self.position!r} and {self.quaternion_wxyz!r}"
            )
        if self.status is PoseStatus.OK:
            _check_vector(self.position, (3,), "position")
            _check_vector(self.quaternion_wxyz, (4,), "quaternion_wxyz")
        _check_int(self.measurement_status, _INT32_MIN, _INT32_MAX, "measurement_status")
        _check_int(self.rotation_status, _INT32_MIN, _INT32_MAX, "rotation_status")


@dataclass(frozen=True, slots=True)
class RobotInput:
    """One ``EgmRobot`` datagram as the EGM driver delivered it.

    Attributes
    ----------
    host_ns, device_time_ns
        As in :class:`ForceTorqueInput`; ``device_time_ns`` is ``tm_ms`` unwrapped.
    sequence : int
        ``header.seqno``.
    tm_ms : int
        ``header.tm``, the controller's clock in ms (uint32, wraps).
    position : tuple of 3 float
        The flange in the robot base frame, m.
    quaternion_wxyz : tuple of 4 float
    joints_deg : tuple of float
        Measured joint angles, degrees; empty when not sent.
    session : int
        EGM sessions the driver saw before this one.
    """

    host_ns: int
    sequence: int
    tm_ms: int
    device_time_ns: int | None
    position: tuple[float, ...]
    quaternion_wxyz: tuple[float, ...]
    joints_deg: tuple[float, ...] = ()
    session: int = 0

    def __post_init__(self) -> None:
        _check_time(self.host_ns, "host_ns")
        _check_unsigned(self.sequence, "sequence")
        _check_unsigned(self.tm_ms, "tm_ms", _UINT32_MAX)
        if self.device_time_ns is not None:
            _check_time(self.device_time_ns, "device_time_ns")
        _check_vector(self.position, (3,), "position")
        _check_vector(self.quaternion_wxyz, (4,), "quaternion_wxyz")
        if self.joints_deg:
            _check_vector(self.joints_deg, (len(self.joints_deg),), "joints_deg")
        _check_unsigned(self.session, "session", _UINT32_MAX)


Message = WrenchSample | SensorPose | Status | ForceTorqueInput | TrackerInput | RobotInput
MessageT = TypeVar("MessageT", bound=Message)

#: Every top-level message type, in the order of the schema.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    WrenchSample,
    SensorPose,
    Status,
    ForceTorqueInput,
    TrackerInput,
    RobotInput,
)


# --- inputs from the drivers' samples --------------------------------------------------


def force_torque_input(stamped: Stamped[FtReading]) -> ForceTorqueInput:
    """The record of one force/torque sample from any F/T driver."""
    payload = stamped.payload
    return ForceTorqueInput(
        host_ns=stamped.host_ns,
        sequence=stamped.sequence,
        device_time_ns=stamped.device_time_ns,
        wrench=tuple(payload.wrench.tolist()),
        counts=tuple(payload.counts),
        status=payload.status,
        temp_c=payload.temp_c,
    )


def tracker_input(stamped: Stamped[TrackerSample]) -> TrackerInput:
    """The record of one tracker sample; ``A_LT_T`` is rebuilt from position and quaternion
    with :func:`ftbridge.estimator.frames.pose_from_xyz_quat_floats`, as the driver does."""
    sample = stamped.payload
    record = sample.record
    return TrackerInput(
        host_ns=stamped.host_ns,
        sequence=stamped.sequence,
        device_time_ns=stamped.device_time_ns,
        status=sample.status,
        position=() if sample.position_m is None else tuple(sample.position_m.tolist()),
        quaternion_wxyz=() if record is None else record.quaternion_wxyz,
        measurement_status=0 if record is None else record.status,
        rotation_status=0 if record is None else record.rotation_status,
    )


def robot_input(stamped: Stamped[EgmSample]) -> RobotInput:
    """The record of one EGM sample; ``A_B_F`` is rebuilt from position and quaternion."""
    message = stamped.payload.message
    return RobotInput(
        host_ns=stamped.host_ns,
        sequence=stamped.sequence,
        tm_ms=message.tm_ms,
        device_time_ns=stamped.device_time_ns,
        position=message.flange_pose.position_m,
        quaternion_wxyz=message.flange_pose.quaternion_wxyz,
        joints_deg=message.joints_deg,
        session=stamped.payload.session,
    )


# --- one walk over the fields, shared by protobuf and JSON ------------------------------

_ENUM_NUMBERS: dict[type[enum.Enum], dict[Any, int]] = {
    PoseSource: {
        PoseSource.NONE: pb.POSE_SOURCE_NONE,
        PoseSource.TRACKER: pb.POSE_SOURCE_TRACKER,
        PoseSource.ROBOT: pb.POSE_SOURCE_ROBOT,
    },
    Flag: {
        Flag.POSE_STALE: pb.FLAG_POSE_STALE,
        Flag.POSE_EXTRAPOLATED: pb.FLAG_POSE_EXTRAPOLATED,
        Flag.SENSOR_SATURATED: pb.FLAG_SENSOR_SATURATED,
        Flag.SENSOR_FAULT: pb.FLAG_SENSOR_FAULT,
        Flag.FILTER_SETTLING: pb.FLAG_FILTER_SETTLING,
        Flag.UNCALIBRATED: pb.FLAG_UNCALIBRATED,
        Flag.INPUT_GAP: pb.FLAG_INPUT_GAP,
        Flag.TIME_UNCERTAIN: pb.FLAG_TIME_UNCERTAIN,
        Flag.MOTION_SETTLING: pb.FLAG_MOTION_SETTLING,
    },
    PoseStatus: {
        PoseStatus.OK: pb.TRACKER_POSE_STATUS_OK,
        PoseStatus.NOT_ENOUGH_LEDS: pb.TRACKER_POSE_STATUS_NOT_ENOUGH_LEDS,
        PoseStatus.INVALID: pb.TRACKER_POSE_STATUS_INVALID,
        PoseStatus.BEAM_BROKEN: pb.TRACKER_POSE_STATUS_BEAM_BROKEN,
    },
}
_ENUM_MEMBERS = {
    enum_type: {number: member for member, number in numbers.items()}
    for enum_type, numbers in _ENUM_NUMBERS.items()
}


# How a dataclass field maps onto protobuf: the kinds of _Field.kind (plain strings, as
# comparing enum members costs far more in the per-sample encoders).
_SCALAR = "scalar"  # int, float, str
_ENUM = "enum"
_VECTOR = "vector"  # tuple of int or float: a repeated scalar
_FLAGS = "flags"  # frozenset of an enum: a repeated enum
_MESSAGE = "message"
_MESSAGES = "messages"  # tuple of a dataclass: a repeated message


@dataclass(frozen=True, slots=True)
class _Field:
    name: str
    kind: str  # one of _SCALAR ... _MESSAGES
    inner: type[Any]  # scalar, enum or dataclass type of the value (or of its items)
    optional: bool  # ``X | None``: absent in protobuf, ``null`` in JSON
    required: bool  # no default in the dataclass


_PLANS: dict[type[Any], tuple[_Field, ...]] = {}


def _fields(message_type: type[Any]) -> tuple[_Field, ...]:
    """How each field of a message dataclass maps onto protobuf and JSON (worked out once
    per type)."""
    plan = _PLANS.get(message_type)
    if plan is None:
        plan = _PLANS[message_type] = _plan(message_type)
    return plan


def _plan(message_type: type[Any]) -> tuple[_Field, ...]:
    hints = typing.get_type_hints(message_type)
    plan = []
    for item in fields(message_type):
        hint, optional = hints[item.name], False
        if typing.get_origin(hint) is types.UnionType:  # X | None
            (hint,) = (arg for arg in typing.get_args(hint) if arg is not type(None))
            optional = True
        origin, arguments = typing.get_origin(hint), typing.get_args(hint)
        if origin is frozenset:
            kind, inner = _FLAGS, arguments[0]
        elif origin is tuple:
            inner = arguments[0]
            kind = _MESSAGES if is_dataclass(inner) else _VECTOR
        elif is_dataclass(hint):
            kind, inner = _MESSAGE, hint
        elif issubclass(hint, enum.Enum):
            kind, inner = _ENUM, hint
        else:
            kind, inner = _SCALAR, hint
        required = item.default is MISSING and item.default_factory is MISSING
        plan.append(_Field(item.name, kind, inner, optional, required))
    return tuple(plan)


def _ordered(members: frozenset[Any], enum_type: type[enum.Enum]) -> list[Any]:
    # In the order of declaration, so equal samples encode to equal bytes.
    if not members:
        return []
    return [member for member in _ENUM_NUMBERS[enum_type] if member in members]


def _enum_member(enum_type: type[enum.Enum], number: int, path: str) -> Any:
    try:
        return _ENUM_MEMBERS[enum_type][number]
    except KeyError:
        raise ValueError(f"{path}: unknown {enum_type.__name__} value {number}") from None


def _pb_encoder(message_type: type[Any], proto_type: type[Any]) -> Callable[[Any], Any]:
    """A function from a message dataclass to the protobuf message of the same name, built
    once per type: one constructor call per sample, so the hot path stays short."""
    encoder = _PB_ENCODERS.get(message_type)
    if encoder is not None:
        return encoder
    plan = [(spec.name, _pb_converter(spec, proto_type)) for spec in _fields(message_type)]

    def encode(sample: Any) -> Any:
        return proto_type(
            **{
                name: getattr(sample, name) if convert is None else convert(getattr(sample, name))
                for name, convert in plan
            }
        )

    _PB_ENCODERS[message_type] = encode
    return encode


_PB_ENCODERS: dict[type[Any], Callable[[Any], Any]] = {}


def _pb_converter(spec: _Field, proto_type: type[Any]) -> Callable[[Any], Any] | None:
    """How one field's value becomes a protobuf constructor argument (None: as it is; the
    constructor leaves a ``None`` field unset)."""
    convert: Callable[[Any], Any]
    if spec.kind == _SCALAR or spec.kind == _VECTOR:
        return None
    if spec.kind == _ENUM:
        convert = _ENUM_NUMBERS[spec.inner].__getitem__
    elif spec.kind == _FLAGS:
        numbers, enum_type = _ENUM_NUMBERS[spec.inner], spec.inner

        def convert(members: frozenset[Any]) -> list[int]:
            return [numbers[member] for member in _ordered(members, enum_type)]

    else:
        field_descriptor = proto_type.DESCRIPTOR.fields_by_name[spec.name]
        nested = _pb_encoder(spec.inner, _PROTO_CLASSES[field_descriptor.message_type.name])
        if spec.kind == _MESSAGE:
            convert = nested
        else:

            def convert(items: tuple[Any, ...]) -> list[Any]:
                return [nested(item) for item in items]

    if not spec.optional:
        return convert
    required = convert
    return lambda value: None if value is None else required(value)


def _from_pb(message_type: type[Any], message: Any, path: str) -> Any:
    """Build a message dataclass from a parsed protobuf message of the same name."""
    arguments: dict[str, Any] = {}
    for spec in _fields(message_type):
        key = f"{path}.{spec.name}" if path else spec.name
        if spec.optional and not message.HasField(spec.name):
            arguments[spec.name] = None
            continue
        value = getattr(message, spec.name)
        if spec.kind == _SCALAR:
            arguments[spec.name] = value
        elif spec.kind == _ENUM:
            arguments[spec.name] = _enum_member(spec.inner, value, key)
        elif spec.kind == _VECTOR:
            arguments[spec.name] = tuple(value)
        elif spec.kind == _FLAGS:
            arguments[spec.name] = frozenset(_enum_member(spec.inner, n, key) for n in value)
        elif spec.kind == _MESSAGE:
            arguments[spec.name] = _from_pb(spec.inner, value, key)
        else:
            arguments[spec.name] = tuple(
                _from_pb(spec.inner, item, f"{key}[{i}]") for i, item in enumerate(value)
            )
    return message_type(**arguments)


def _to_json(sample: Any) -> dict[str, Any]:
    """A message dataclass as a JSON object: the protobuf fields under the same names."""
    obj: dict[str, Any] = {}
    for spec in _fields(type(sample)):
        value = getattr(sample, spec.name)
        if value is None or spec.kind == _SCALAR:
            obj[spec.name] = value
        elif spec.kind == _ENUM:
            obj[spec.name] = value.value
        elif spec.kind == _VECTOR:
            obj[spec.name] = list(value)
        elif spec.kind == _FLAGS:
            obj[spec.name] = [member.value for member in _ordered(value, spec.inner)]
        elif spec.kind == _MESSAGE:
            obj[spec.name] = _to_json(value)
        else:
            obj[spec.name] = [_to_json(item) for item in value]
    return obj


def _json_scalar(scalar_type: type[Any], value: object, path: str) -> Any:
    if scalar_type is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if scalar_type is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if scalar_type is str and isinstance(value, str):
        return value
    raise ValueError(f"{path}: expected {scalar_type.__name__}, got {value!r}")


def _json_enum(enum_type: type[enum.Enum], value: object, path: str) -> Any:
    try:
        return enum_type(value)
    except ValueError:
        names = ", ".join(repr(member.value) for member in enum_type)
        raise ValueError(f"{path}: expected one of {names}, got {value!r}") from None


def _json_list(value: object, path: str) -> list[Any]:
    if not isinstance(value, list):
        raise ValueError(f"{path}: expected a list, got {value!r}")
    return value


def _from_json(message_type: type[Any], obj: object, path: str) -> Any:
    """Build a message dataclass from a JSON object; keys it does not know are ignored,
    as protobuf ignores unknown fields."""
    if not isinstance(obj, dict):
        raise ValueError(f"{path or 'message'}: expected an object, got {obj!r}")
    arguments: dict[str, Any] = {}
    for spec in _fields(message_type):
        key = f"{path}.{spec.name}" if path else spec.name
        if spec.name not in obj:
            if spec.required:
                raise ValueError(f"{key}: missing")
            continue
        value = obj[spec.name]
        if value is None and spec.optional:
            arguments[spec.name] = None
        elif spec.kind == _SCALAR:
            arguments[spec.name] = _json_scalar(spec.inner, value, key)
        elif spec.kind == _ENUM:
            arguments[spec.name] = _json_enum(spec.inner, value, key)
        elif spec.kind == _VECTOR:
            arguments[spec.name] = tuple(
                _json_scalar(spec.inner, item, f"{key}[{i}]")
                for i, item in enumerate(_json_list(value, key))
            )
        elif spec.kind == _FLAGS:
            arguments[spec.name] = frozenset(
                _json_enum(spec.inner, item, f"{key}[{i}]")
                for i, item in enumerate(_json_list(value, key))
            )
        elif spec.kind == _MESSAGE:
            arguments[spec.name] = _from_json(spec.inner, value, key)
        else:
            arguments[spec.name] = tuple(
                _from_json(spec.inner, item, f"{key}[{i}]")
                for i, item in enumerate(_json_list(value, key))
            )
    return message_type(**arguments)


# --- public interface ------------------------------------------------------------------

#: Message dataclass -> generated protobuf class of the same name.
_PROTO_TYPES: dict[type[Message], type[Any]] = {
    WrenchSample: pb.WrenchSample,
    SensorPose: pb.SensorPose,
    Status: pb.Status,
    ForceTorqueInput: pb.ForceTorqueInput,
    TrackerInput: pb.TrackerInput,
    RobotInput: pb.RobotInput,
}
#: Every generated message class by its name, nested ones included.
_PROTO_CLASSES: dict[str, type[Any]] = {
    cls.__name__: cls
    for cls in (*_PROTO_TYPES.values(), pb.StreamStatus, pb.RecorderStatus, pb.PipelineCounts)
}
_PACKAGE = "ftbridge"
_TYPES_BY_SCHEMA = {f"{_PACKAGE}.{cls.__name__}": cls for cls in MESSAGE_TYPES}


def _file_descriptor_set() -> bytes:
    from google.protobuf import descriptor_pb2

    # The schema imports nothing, so its own FileDescriptorProto is the whole set.
    file_proto = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    return descriptor_pb2.FileDescriptorSet(file=[file_proto]).SerializeToString()


#: ``proto/ftbridge.proto`` as a serialized ``google.protobuf.FileDescriptorSet``: the schema
#: data of every MCAP channel (schema encoding ``"protobuf"``), as Foxglove reads it.
FILE_DESCRIPTOR_SET: bytes = _file_descriptor_set()


def _proto_type(message_type: type[Any]) -> type[Any]:
    try:
        return _PROTO_TYPES[message_type]
    except KeyError:
        raise ValueError(f"{message_type!r} is not an ftbridge message type") from None


def schema_name(message_type: type[Message]) -> str:
    """The message's full protobuf name, e.g. ``"ftbridge.WrenchSample"``."""
    _proto_type(message_type)
    return f"{_PACKAGE}.{message_type.__name__}"


def message_type_for_schema(name: str) -> type[Message]:
    """The message type whose :func:`schema_name` is ``name``.

    Raises
    ------
    MessageDecodeError
        If ``name`` is not one of ftbridge's message schemas.
    """
    try:
        return _TYPES_BY_SCHEMA[name]
    except KeyError:
        raise MessageDecodeError(f"{name!r} is not an ftbridge message schema") from None


def zenoh_encoding(message_type: type[Message], encoding: PayloadEncoding) -> str:
    """The zenoh Encoding of a payload, as a string: ``application/protobuf;<schema>`` or
    ``application/json;<schema>`` (``zenoh.Encoding(...)`` accepts it as it is)."""
    media_type = {"protobuf": "application/protobuf", "json": "application/json"}[encoding]
    return f"{media_type};{schema_name(message_type)}"


def encode_protobuf(sample: Message) -> bytes:
    """The protobuf bytes of a message."""
    message_type = type(sample)
    encoder = _pb_encoder(message_type, _proto_type(message_type))
    data: bytes = encoder(sample).SerializeToString()
    return data


def decode_protobuf(message_type: type[MessageT], data: bytes) -> MessageT:
    """A message of ``message_type`` from its protobuf bytes.

    Raises
    ------
    MessageDecodeError
        If ``data`` does not parse, or parses into values the message does not allow.
    """
    message = _proto_type(message_type)()
    try:
        message.ParseFromString(data)
        sample = _from_pb(message_type, message, "")
    except (DecodeError, ValueError) as err:
        raise MessageDecodeError(f"not a valid {message_type.__name__}: {err}") from err
    assert isinstance(sample, message_type)
    return sample


def encode_json(sample: Message) -> bytes:
    """The JSON bytes of a message: one compact UTF-8 object keyed by the field names.

    Raises
    ------
    ValueError
        If a value is not finite (JSON has no NaN); outputs never hold one.
    """
    _proto_type(type(sample))
    return json.dumps(_to_json(sample), separators=(",", ":"), allow_nan=False).encode()


def decode_json(message_type: type[MessageT], data: bytes) -> MessageT:
    """A message of ``message_type`` from its JSON bytes.

    Raises
    ------
    MessageDecodeError
        If ``data`` is not JSON, or not an object with the message's fields and values.
    """
    _proto_type(message_type)
    try:
        sample = _from_json(message_type, json.loads(data), "")
    except ValueError as err:  # json.JSONDecodeError and UnicodeDecodeError included
        raise MessageDecodeError(f"not a valid {message_type.__name__}: {err}") from err
    assert isinstance(sample, message_type)
    return sample


def encode(sample: Message, encoding: PayloadEncoding) -> bytes:
    """A message's payload in the configured encoding (``[output] encoding``)."""
    return encode_protobuf(sample) if encoding == "protobuf" else encode_json(sample)


def decode(message_type: type[MessageT], data: bytes, encoding: PayloadEncoding) -> MessageT:
    """The inverse of :func:`encode`; raises :class:`MessageDecodeError` on a bad payload."""
    if encoding == "protobuf":
        return decode_protobuf(message_type, data)
    return decode_json(message_type, data)
