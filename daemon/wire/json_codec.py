"""ftbridge's JSON form of a protobuf message, worked out from the message's descriptor.

One JSON object per message, keyed by the schema's field names in the schema's order, every
field written:

- scalars as JSON numbers and strings (64-bit integers as numbers, never quoted);
- repeated fields as lists, nested messages as objects;
- enum values as their names in lower case without the enum's prefix (``POSE_SOURCE_TRACKER``
  -> ``"tracker"``, ``FLAG_POSE_STALE`` -> ``"pose_stale"``);
- a field that tracks presence (``optional``, a message) and is absent as ``null``.

Reading takes the same form back: a missing key leaves the field at its default (absent,
for a field that tracks presence), as a protobuf payload without the field does, and
``null`` is read as absent where a field tracks presence; keys the message does not have
are ignored, as protobuf ignores unknown fields. A strict reader (``strict=True``, for
payloads of ftbridge's own writer, which writes every field) refuses a missing key of a
field without presence: read as its default, a lost ``seq`` or ``force`` would be a zero
no one sent.
``google.protobuf.json_format`` writes another form (enum names with their prefix, 64-bit
integers as strings, absent fields left out), hence this module.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any, TypeVar, cast

from google.protobuf import message_factory
from google.protobuf.descriptor import Descriptor, EnumDescriptor, FieldDescriptor
from google.protobuf.message import Message

M = TypeVar("M", bound=Message)

# How a field is written and read; plain strings, compared by identity in the encoder.
_SCALAR = "scalar"
_OPTIONAL = "optional"  # a scalar that tracks presence
_ENUM = "enum"
_ENUMS = "enums"  # repeated enum
_VECTOR = "vector"  # repeated scalar
_MESSAGE = "message"
_MESSAGES = "messages"  # repeated message

_INT_RANGES = {
    FieldDescriptor.TYPE_INT64: (-(2**63), 2**63 - 1),
    FieldDescriptor.TYPE_SINT64: (-(2**63), 2**63 - 1),
    FieldDescriptor.TYPE_SFIXED64: (-(2**63), 2**63 - 1),
    FieldDescriptor.TYPE_UINT64: (0, 2**64 - 1),
    FieldDescriptor.TYPE_FIXED64: (0, 2**64 - 1),
    FieldDescriptor.TYPE_INT32: (-(2**31), 2**31 - 1),
    FieldDescriptor.TYPE_SINT32: (-(2**31), 2**31 - 1),
    FieldDescriptor.TYPE_SFIXED32: (-(2**31), 2**31 - 1),
    FieldDescriptor.TYPE_UINT32: (0, 2**32 - 1),
    FieldDescriptor.TYPE_FIXED32: (0, 2**32 - 1),
}
_FLOATS = (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT)


def enum_prefix(enum_name: str) -> str:
    """The prefix of an enum's value names: the enum's name in upper snake case
    (``TrackerPoseStatus`` -> ``TRACKER_POSE_STATUS_``), as tools/gen_proto.py strips it."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", enum_name).upper() + "_"


def enum_names(enum: EnumDescriptor) -> dict[int, str]:
    """Each value number of an enum and its JSON name (``"pose_stale"``)."""
    names = _ENUM_NAMES.get(enum.full_name)
    if names is None:
        prefix = enum_prefix(enum.name)
        names = {value.number: value.name.removeprefix(prefix).lower() for value in enum.values}
        _ENUM_NAMES[enum.full_name] = names
        _ENUM_NUMBERS[enum.full_name] = {name: number for number, name in names.items()}
    return names


_ENUM_NAMES: dict[str, dict[int, str]] = {}
_ENUM_NUMBERS: dict[str, dict[str, int]] = {}


def _kind(field: FieldDescriptor) -> str:
    if field.message_type is not None:
        return _MESSAGES if field.is_repeated else _MESSAGE
    if field.enum_type is not None:
        return _ENUMS if field.is_repeated else _ENUM
    if field.is_repeated:
        return _VECTOR
    return _OPTIONAL if field.has_presence else _SCALAR


# --- writing ---------------------------------------------------------------------------

_Encoder = Callable[[Any], dict[str, Any]]
_ENCODERS: dict[str, _Encoder] = {}


def to_object(message: Message) -> dict[str, Any]:
    """A message as its JSON object (for ``json.dumps``).

    Raises
    ------
    ValueError
        If an enum field holds a number the schema does not name.
    """
    return _encoder(cast(Descriptor, message.DESCRIPTOR))(message)


def _encoder(descriptor: Descriptor) -> _Encoder:
    """The writer of one message type, worked out once per type."""
    encoder = _ENCODERS.get(descriptor.full_name)
    if encoder is not None:
        return encoder
    plan: list[tuple[str, str, Any]] = []
    for field in descriptor.fields:
        kind = _kind(field)
        aux: Any = None
        if field.enum_type is not None:
            aux = enum_names(field.enum_type)
        elif field.message_type is not None:
            aux = field.message_type  # its encoder is looked up at the first use
        plan.append((field.name, kind, aux))

    def encode(message: Any) -> dict[str, Any]:
        obj: dict[str, Any] = {}
        for name, kind, aux in plan:
            value = getattr(message, name)
            if kind is _SCALAR:
                obj[name] = value
            elif kind is _VECTOR:
                obj[name] = value[:]  # a list; slicing beats iterating a protobuf container
            elif kind is _ENUMS:
                obj[name] = [_enum_name(aux, number, name) for number in value[:]]
            elif kind is _ENUM:
                obj[name] = _enum_name(aux, value, name)
            elif kind is _OPTIONAL:
                obj[name] = value if message.HasField(name) else None
            elif kind is _MESSAGE:
                obj[name] = _encoder(aux)(value) if message.HasField(name) else None
            else:
                nested = _encoder(aux)
                obj[name] = [nested(item) for item in value]
        return obj

    _ENCODERS[descriptor.full_name] = encode
    return encode


def _enum_name(names: dict[int, str], number: int, field: str) -> str:
    try:
        return names[number]
    except KeyError:
        raise ValueError(f"{field}: no enum value is numbered {number}") from None


# --- reading ---------------------------------------------------------------------------


def from_object(message_type: type[M], obj: object, *, strict: bool = False) -> M:
    """The message of ``message_type`` a JSON object describes.

    Parameters
    ----------
    message_type : type
    obj : object
        The parsed JSON.
    strict : bool
        Refuse a missing key of a field without presence (a scalar, an enum, a repeated
        field), in nested messages too; otherwise it reads as the field's default.

    Raises
    ------
    ValueError
        Naming the field, if a value has the wrong type, is out of its field's range or is
        not a name of the field's enum, if a key is missing while ``strict``, or if ``obj``
        is not an object.
    """
    message = _reader(cast(Descriptor, message_type.DESCRIPTOR))(obj, "", strict)
    assert isinstance(message, message_type)
    return message


_Reader = Callable[[object, str, bool], Message]
_READERS: dict[str, _Reader] = {}


def _reader(descriptor: Descriptor) -> _Reader:
    """The reader of one message type, worked out once per type."""
    reader = _READERS.get(descriptor.full_name)
    if reader is not None:
        return reader
    message_class = message_factory.GetMessageClass(descriptor)
    # (name, kind, how a value converts, the enum's numbers by name); a nested message
    # (name, kind, its descriptor) is read by its own reader, with its path
    plan: list[tuple[str, str, Callable[[Any], Any], Any]] = []
    nested: list[tuple[str, str, Descriptor]] = []
    for field in descriptor.fields:
        kind = _kind(field)
        if field.enum_type is not None:
            enum_names(field.enum_type)
            numbers = _ENUM_NUMBERS[field.enum_type.full_name]
            plan.append((field.name, kind, numbers.__getitem__, numbers))
        elif field.message_type is not None:
            nested.append((field.name, kind, field.message_type))
        else:
            plan.append((field.name, kind, _scalar_reader(field), None))
    # the fields without presence: what a strict reader wants a key of
    required = [f.name for f in descriptor.fields if _kind(f) not in (_OPTIONAL, _MESSAGE)]

    def read(obj: object, path: str, strict: bool) -> Message:
        if type(obj) is not dict:
            raise ValueError(f"{path.rstrip('.') or 'message'}: expected an object, got {obj!r}")
        if strict:
            for name in required:
                if name not in obj:
                    raise ValueError(f"{path}{name}: missing (it has no presence to be absent)")
        arguments: dict[str, Any] = {}
        for name, kind, convert, aux in plan:
            if name not in obj:
                continue
            value = obj[name]
            if value is None and kind is _OPTIONAL:
                continue
            if kind is _SCALAR or kind is _OPTIONAL:
                arguments[name] = _one(convert, value, path, name)
            elif kind is _VECTOR:
                arguments[name] = _each(convert, value, path, name)
            elif kind is _ENUM:
                arguments[name] = _one(convert, value, path, name, aux)
            else:
                arguments[name] = _each(convert, value, path, name, aux)
        for name, kind, descriptor_of in nested:
            if name not in obj:
                continue
            value = obj[name]
            read_item = _reader(descriptor_of)
            if kind is _MESSAGE:
                if value is not None:  # null: absent
                    arguments[name] = read_item(value, f"{path}{name}.", strict)
            else:
                items = enumerate(_list(value, f"{path}{name}"))
                arguments[name] = [read_item(v, f"{path}{name}[{i}].", strict) for i, v in items]
        message: Message = message_class(**arguments)
        return message

    _READERS[descriptor.full_name] = read
    return read


# The paths that name a field in an error (``recorder.file``, ``force[1]``) are put together
# only when there is an error: a message has a dozen fields, and most payloads are good.


def _one(
    convert: Callable[[Any], Any], value: object, path: str, name: str, names: Any = None
) -> Any:
    try:
        return convert(value)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}{name}: {_what(err, names)}, got {value!r}") from None


def _each(
    convert: Callable[[Any], Any], value: object, path: str, name: str, names: Any = None
) -> list[Any]:
    items = value if type(value) is list else _list(value, f"{path}{name}")
    try:
        return [convert(item) for item in items]
    except (KeyError, TypeError, ValueError):  # find the item, to name it
        for i, item in enumerate(items):
            _one(convert, item, path, f"{name}[{i}]", names)
        raise  # pragma: no cover -- an item above fails again


def _what(err: Exception, names: Any) -> str:
    if names is not None:
        return "expected one of " + ", ".join(repr(name) for name in names)
    return str(err)


def _scalar_reader(field: FieldDescriptor) -> Callable[[object], Any]:
    """A check and conversion of one JSON value to the field's type (an int where a
    float is wanted becomes that float; ``true`` is not a number)."""
    if field.type in _FLOATS:

        def read_float(value: object) -> float:
            if type(value) is float:
                return value
            if type(value) is int:
                return float(value)
            raise TypeError("expected a number")

        return read_float
    limits = _INT_RANGES.get(field.type)
    if limits is not None:
        low, high = limits

        def read_int(value: object) -> int:
            if type(value) is not int:
                raise TypeError("expected an integer")
            if not low <= value <= high:
                raise ValueError(f"outside [{low}, {high}]")
            return value

        return read_int
    expected_type: type[Any]
    if field.type == FieldDescriptor.TYPE_STRING:
        expected_type, expected = str, "a string"
    elif field.type == FieldDescriptor.TYPE_BOOL:
        expected_type, expected = bool, "true or false"
    else:
        raise NotImplementedError(f"{field.full_name}: bytes and groups have no JSON form here")

    def read_other(value: object) -> Any:
        if type(value) is not expected_type:
            raise TypeError(f"expected {expected}")
        return value

    return read_other


def _list(value: object, path: str) -> list[Any]:
    if type(value) is not list:
        raise ValueError(f"{path}: expected a list, got {value!r}")
    return value
