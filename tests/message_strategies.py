"""Hypothesis strategies for every message published or recorded, worked out from the
protobuf descriptors (``daemon/wire/ftbridge_pb2``), so that a new message type or field
needs no strategy of its own.

Each field is drawn over its type's whole range with what :func:`check` adds: a vector one
of the lengths ``proto/ftbridge.proto`` gives it (:data:`VECTOR_LENGTHS`), finite floats,
enum values the schema names (the ``*_UNSPECIFIED`` zeros are what an unset field reads as,
so never drawn as a value); a field with presence (``optional``, a nested message) absent or
present. Rules that tie one field to another are below, by type (:data:`CROSS_FIELD`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

from google.protobuf.descriptor import Descriptor, FieldDescriptor
from google.protobuf.message_factory import GetMessageClass
from hypothesis import strategies as st

from ftbridge.daemon.wire.messages import (
    MESSAGE_TYPES,
    VECTOR_LENGTHS,
    Message,
    TrackerPoseStatus,
    WrenchSample,
)

#: How many items a repeated field without a given length holds at the most.
MAX_ITEMS = 7
#: How many items a repeated nested message holds at the most.
MAX_NESTED = 3

_F = FieldDescriptor
# (bits, signed) of each integer C++ type: the range a field of it holds
_INTEGERS = {
    _F.CPPTYPE_INT32: (32, True),
    _F.CPPTYPE_INT64: (64, True),
    _F.CPPTYPE_UINT32: (32, False),
    _F.CPPTYPE_UINT64: (64, False),
}
_SCALARS: dict[int, st.SearchStrategy[Any]] = {
    **{
        cpp: st.integers(-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
        if signed
        else st.integers(0, 2**bits - 1)
        for cpp, (bits, signed) in _INTEGERS.items()
    },
    _F.CPPTYPE_DOUBLE: st.floats(allow_nan=False, allow_infinity=False, width=64),
    _F.CPPTYPE_FLOAT: st.floats(allow_nan=False, allow_infinity=False, width=32),
    _F.CPPTYPE_BOOL: st.booleans(),
    _F.CPPTYPE_STRING: st.text(max_size=12),
}

#: Rules of one field by another, by message name: a message is drawn until it keeps them.
CROSS_FIELD: dict[str, Callable[[Any], bool]] = {
    # an OK tracker record holds a pose; any other may hold one, a position only, or none
    "TrackerInput": lambda m: (
        m.status != TrackerPoseStatus.OK or (len(m.position), len(m.quaternion_wxyz)) == (3, 4)
    ),
}


def _values(field: FieldDescriptor) -> st.SearchStrategy[Any]:
    """One value of the field's type."""
    if field.message_type is not None:
        return _message(field.message_type)
    if field.enum_type is not None:
        known = [v.number for v in field.enum_type.values if not v.name.endswith("_UNSPECIFIED")]
        return st.sampled_from(known)
    if field.type == _F.TYPE_BYTES:
        return st.binary(max_size=12)
    return _SCALARS[field.cpp_type]


def _field(descriptor: Descriptor, field: FieldDescriptor) -> st.SearchStrategy[Any]:
    values = _values(field)
    if field.is_repeated:
        lengths = VECTOR_LENGTHS.get(descriptor.name, {}).get(field.name)
        if lengths is not None:
            return st.one_of(*(st.lists(values, min_size=n, max_size=n) for n in lengths))
        if field.enum_type is not None:  # a set of flags: each once, in order
            return st.lists(values, unique=True).map(sorted)
        most = MAX_NESTED if field.message_type is not None else MAX_ITEMS
        return st.lists(values, max_size=most)
    if field.has_presence:
        return st.none() | values
    return values


def _message(descriptor: Descriptor) -> st.SearchStrategy[Any]:
    message_class = GetMessageClass(descriptor)
    fields = {f.name: _field(descriptor, f) for f in descriptor.fields}
    drawn = st.builds(message_class, **fields)
    rule = CROSS_FIELD.get(descriptor.name)
    return drawn if rule is None else drawn.filter(rule)


def messages(message_type: type[Message]) -> st.SearchStrategy[Any]:
    """Messages of ``message_type``: every field drawn as the module docstring says."""
    return _message(cast(Descriptor, message_type.DESCRIPTOR))


wrench_samples: st.SearchStrategy[WrenchSample] = messages(WrenchSample)
any_message: st.SearchStrategy[Message] = st.one_of(*(messages(t) for t in MESSAGE_TYPES))
