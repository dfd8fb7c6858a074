"""ftbridge's messages and their wire forms: protobuf (the default) and JSON.

The messages are the classes protoc generates from ``proto/ftbridge.proto``
(:mod:`ftbridge.daemon.wire.ftbridge_pb2`), imported here under their schema names; the
schema's enums are :class:`Flag`, :class:`PoseSource` and :class:`TrackerPoseStatus`
(:mod:`ftbridge.daemon.wire.ftbridge_enums`, generated beside them), whose members are the
schema's numbers:

- outputs, published on zenoh: :class:`WrenchSample` (``wrench/*``), :class:`SensorPose`
  (``pose/sensor``, ``pose/sensor_full``), :class:`Status` (``status``, holding
  :class:`StreamStatus`, :class:`RecorderStatus` and :class:`PipelineCounts`);
- inputs, recorded to MCAP: :class:`ForceTorqueInput`, :class:`TrackerInput`,
  :class:`RobotInput`, built from the drivers' samples by :func:`force_torque_input`,
  :func:`tracker_input` and :func:`robot_input`.

:func:`encode` / :func:`decode` turn a message into bytes and back for ``encoding =
"protobuf"`` or ``"json"``; both forms carry the same content. The JSON form
(:mod:`ftbridge.daemon.wire.json_codec`) is one object keyed by the field names: vectors as
lists, enums as their lower-case names (``"tracker"``, ``"pose_stale"``), absent optional
values as ``null``. :func:`zenoh_encoding` names the payload for zenoh
(``application/protobuf;ftbridge.WrenchSample``, as
``zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(...)`` writes it), and
:data:`FILE_DESCRIPTOR_SET` is the schema as MCAP and Foxglove want it: a serialized
``google.protobuf.FileDescriptorSet``.

Protobuf checks each value's type and range where a message is built, but takes NaN and
infinity and vectors of any length: whoever builds an output checks that its values are
finite (:func:`require_finite`), and a decoded payload is checked against the lengths the
schema's comments give (``force`` and ``torque`` 3, ``position`` 3, ``quaternion_wxyz`` 4
scalar first, ``wrench`` 6) and for finite values (:func:`check`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from typing import Any, Literal, TypeVar, cast

from google.protobuf.descriptor import Descriptor, FieldDescriptor
from google.protobuf.message import DecodeError

from ftbridge.daemon.wire import ftbridge_pb2 as pb
from ftbridge.daemon.wire.ftbridge_enums import Flag, PoseSource, TrackerPoseStatus
from ftbridge.daemon.wire.ftbridge_pb2 import (
    ForceTorqueInput,
    PipelineCounts,
    RecorderStatus,
    RobotInput,
    SensorPose,
    Status,
    StreamStatus,
    TrackerInput,
    WrenchSample,
)
from ftbridge.daemon.wire.json_codec import from_object, to_object
from ftbridge.drivers.base import DriverHealth, FtReading, Stamped
from ftbridge.drivers.egm import EgmSample
from ftbridge.drivers.emscon import TrackerSample
from ftbridge.errors import FtBridgeError

__all__ = [
    "FILE_DESCRIPTOR_SET",
    "MESSAGE_TYPES",
    "VECTOR_LENGTHS",
    "Flag",
    "ForceTorqueInput",
    "Message",
    "MessageDecodeError",
    "MessageT",
    "PayloadEncoding",
    "PipelineCounts",
    "PoseSource",
    "RecorderStatus",
    "RobotInput",
    "SensorPose",
    "Status",
    "StreamStatus",
    "TrackerInput",
    "TrackerPoseStatus",
    "WrenchSample",
    "check",
    "decode",
    "decode_json",
    "decode_protobuf",
    "device_time_ns",
    "encode",
    "encode_json",
    "encode_protobuf",
    "force_torque_input",
    "message_type_for_schema",
    "require_finite",
    "robot_input",
    "schema_name",
    "stream_status",
    "tracker_input",
    "zenoh_encoding",
]

PayloadEncoding = Literal["protobuf", "json"]

Message = WrenchSample | SensorPose | Status | ForceTorqueInput | TrackerInput | RobotInput
MessageT = TypeVar("MessageT", bound=Message)

#: Every message published or recorded on a topic of its own, in the order of the schema.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    WrenchSample,
    SensorPose,
    Status,
    ForceTorqueInput,
    TrackerInput,
    RobotInput,
)


class MessageDecodeError(FtBridgeError, ValueError):
    """A payload is not a valid message of the expected type."""


# --- inputs from the drivers' samples --------------------------------------------------


def force_torque_input(stamped: Stamped[FtReading]) -> ForceTorqueInput:
    """The record of one force/torque sample from any F/T driver."""
    payload = stamped.payload
    return ForceTorqueInput(
        host_ns=stamped.host_ns,
        sequence=stamped.sequence,
        device_time_ns=stamped.device_time_ns,
        wrench=payload.wrench.tolist(),
        counts=payload.counts,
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
        status=TrackerPoseStatus[sample.status.name],
        position=() if sample.position_m is None else sample.position_m.tolist(),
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


def stream_status(health: DriverHealth) -> StreamStatus:
    """The status of a driver from its health snapshot (``age_s`` absent before the first
    sample, ``last_error`` absent without an error)."""
    return StreamStatus(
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


# --- what protobuf does not check -------------------------------------------------------


def require_finite(name: str, values: Iterable[float]) -> None:
    """Raise :class:`ValueError` unless every value is finite: protobuf carries NaN and
    infinity, and an output must never carry them unflagged."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite, got {list(values)!r}")


#: The lengths ``proto/ftbridge.proto`` gives its vectors, by message and field name (a
#: repeated field not named holds any number of values); :func:`check` enforces them.
VECTOR_LENGTHS: dict[str, dict[str, tuple[int, ...]]] = {
    "WrenchSample": {"force": (3,), "torque": (3,), "sigma_force": (0, 3), "sigma_torque": (0, 3)},
    "SensorPose": {"position": (3,), "quaternion_wxyz": (4,)},
    "Status": {"sigma_force": (0, 3), "sigma_torque": (0, 3)},
    "ForceTorqueInput": {"wrench": (6,), "counts": (0, 6)},
    "TrackerInput": {"position": (0, 3), "quaternion_wxyz": (0, 4)},
    "RobotInput": {"position": (3,), "quaternion_wxyz": (4,)},
}
_DOUBLE = FieldDescriptor.TYPE_DOUBLE


def check(message: Message | StreamStatus | RecorderStatus | PipelineCounts) -> None:
    """Check what the schema says and protobuf does not: every enum value is one the
    schema names (other than an ``*_UNSPECIFIED`` zero, what an unset field reads as), every
    vector has its length and every float is finite -- except in a tracker record that is
    not ``OK``, which may hold NaN, as the tracker sent it.

    Raises
    ------
    ValueError
        Naming the field.
    """
    _checker(cast(Descriptor, message.DESCRIPTOR))(message, "")


_Checker = Callable[[Any, str], None]
_CHECKERS: dict[str, _Checker] = {}
# what a field's values are checked for
_FINITE, _KNOWN, _NESTED, _EACH_NESTED, _LENGTH_ONLY = "finite", "known", "nested", "each", "len"


def _checker(descriptor: Descriptor) -> _Checker:
    """The check of one message type, worked out once per type: the fields that need one,
    each with its allowed lengths (None: any) and what its values must be."""
    checker = _CHECKERS.get(descriptor.full_name)
    if checker is not None:
        return checker
    lengths = VECTOR_LENGTHS.get(descriptor.name, {})
    plan: list[tuple[str, bool, tuple[int, ...] | None, str, Any]] = []
    for field in descriptor.fields:
        allowed = lengths.get(field.name)
        aux: Any
        if field.message_type is not None:
            kind, aux = (_EACH_NESTED if field.is_repeated else _NESTED), field.message_type
        elif field.enum_type is not None:
            kind = _KNOWN
            aux = frozenset(
                v.number for v in field.enum_type.values if not v.name.endswith("_UNSPECIFIED")
            )
        elif field.type == _DOUBLE:
            kind, aux = _FINITE, None
        elif allowed is not None:
            kind, aux = _LENGTH_ONLY, None
        else:
            continue
        plan.append((field.name, field.is_repeated, allowed, kind, aux))
    tracker = descriptor.name == "TrackerInput"

    def check_message(message: Any, path: str) -> None:
        may_be_nan = tracker and message.status != TrackerPoseStatus.OK
        for name, repeated, allowed, kind, aux in plan:
            value = getattr(message, name)
            if kind is _NESTED:
                if message.HasField(name):
                    _checker(aux)(value, f"{path}{name}.")
                continue
            if kind is _EACH_NESTED:
                for i, item in enumerate(value):
                    _checker(aux)(item, f"{path}{name}[{i}].")
                continue
            values = value[:] if repeated else (value,)  # slicing beats iterating it
            if allowed is not None and len(values) not in allowed:
                expected = " or ".join(str(n) for n in allowed)
                raise ValueError(f"{path}{name} must hold {expected} values, got {list(values)}")
            if kind is _KNOWN:
                if not aux.issuperset(values):
                    raise ValueError(f"{path}{name}: not a {name} the schema names: {list(values)}")
            # a sum of finite values is finite unless it overflows: then each is looked at
            elif kind is _FINITE and not may_be_nan and not math.isfinite(sum(values)):
                require_finite(f"{path}{name}", values)
        if (
            tracker
            and not may_be_nan
            and (len(message.position), len(message.quaternion_wxyz)) != (3, 4)
        ):
            raise ValueError(f"{path}position: an OK tracker record holds a pose")

    _CHECKERS[descriptor.full_name] = check_message
    return check_message


# --- public interface ------------------------------------------------------------------

_TYPES_BY_SCHEMA = {cls.DESCRIPTOR.full_name: cls for cls in MESSAGE_TYPES}


def _file_descriptor_set() -> bytes:
    from google.protobuf import descriptor_pb2

    # The schema imports nothing, so its own FileDescriptorProto is the whole set.
    file_proto = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    return descriptor_pb2.FileDescriptorSet(file=[file_proto]).SerializeToString()


#: ``proto/ftbridge.proto`` as a serialized ``google.protobuf.FileDescriptorSet``: the schema
#: data of every MCAP channel (schema encoding ``"protobuf"``), as Foxglove reads it.
FILE_DESCRIPTOR_SET: bytes = _file_descriptor_set()


def schema_name(message_type: type[Message] | type[MessageT]) -> str:
    """The message's full protobuf name, e.g. ``"ftbridge.WrenchSample"``.

    Raises
    ------
    ValueError
        If ``message_type`` is not one of :data:`MESSAGE_TYPES`.
    """
    if message_type not in MESSAGE_TYPES:
        raise ValueError(f"{message_type!r} is not an ftbridge message type")
    name: str = message_type.DESCRIPTOR.full_name
    return name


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
    return sample.SerializeToString()


def decode_protobuf(message_type: type[MessageT], data: bytes) -> MessageT:
    """A message of ``message_type`` from its protobuf bytes, checked (:func:`check`).

    Raises
    ------
    MessageDecodeError
        If ``data`` does not parse, or parses into values the message does not allow.
    """
    schema_name(message_type)
    try:
        sample = message_type()
        sample.ParseFromString(data)
        check(sample)
    except (DecodeError, ValueError) as err:
        raise MessageDecodeError(f"not a valid {message_type.__name__}: {err}") from err
    return sample


def encode_json(sample: Message) -> bytes:
    """The JSON bytes of a message: one compact UTF-8 object keyed by the field names.

    Raises
    ------
    ValueError
        If a value is not finite (JSON has no NaN); outputs never hold one.
    """
    return json.dumps(to_object(sample), separators=(",", ":"), allow_nan=False).encode()


def decode_json(message_type: type[MessageT], data: bytes, *, strict: bool = False) -> MessageT:
    """A message of ``message_type`` from its JSON bytes, checked (:func:`check`).

    ``strict`` refuses a missing key of a field without presence (:mod:`json_codec`): for
    ftbridge's own payloads, which carry every field.

    Raises
    ------
    MessageDecodeError
        If ``data`` is not JSON, or not an object with the message's fields and values.
    """
    schema_name(message_type)
    try:
        sample = from_object(message_type, json.loads(data), strict=strict)
        check(sample)
    except ValueError as err:  # json.JSONDecodeError and UnicodeDecodeError included
        raise MessageDecodeError(f"not a valid {message_type.__name__}: {err}") from err
    return sample


def encode(sample: Message, encoding: PayloadEncoding) -> bytes:
    """A message's payload in the configured encoding (``[output] encoding``)."""
    return sample.SerializeToString() if encoding == "protobuf" else encode_json(sample)


def decode(
    message_type: type[MessageT], data: bytes, encoding: PayloadEncoding, *, strict: bool = False
) -> MessageT:
    """The inverse of :func:`encode`; raises :class:`MessageDecodeError` on a bad payload
    (``strict``: :func:`decode_json`'s; protobuf has no presence to tell a zero from a
    missing field)."""
    if encoding == "protobuf":
        return decode_protobuf(message_type, data)
    return decode_json(message_type, data, strict=strict)


def device_time_ns(record: ForceTorqueInput | TrackerInput | RobotInput) -> int | None:
    """An input record's device clock (ns), or None where the device gave none."""
    return record.device_time_ns if record.HasField("device_time_ns") else None
