"""A shorthand for tests: a message from its field values in the schema's order."""

from __future__ import annotations

from typing import Any, TypeVar

from google.protobuf.message import Message

M = TypeVar("M", bound=Message)


def make(message_type: type[M], *values: Any, **named: Any) -> M:
    """``make(WrenchSample, seq, t_ns, utc_ns, ...)``: the positional values go to the
    fields in the order ``proto/ftbridge.proto`` declares them, the named ones by name."""
    fields = [field.name for field in message_type.DESCRIPTOR.fields]
    if len(values) > len(fields):
        raise TypeError(f"{message_type.__name__} has {len(fields)} fields, got {len(values)}")
    return message_type(**dict(zip(fields, values, strict=False)), **named)
