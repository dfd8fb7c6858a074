"""The JSON form of the messages: what the hand-written mirror wrote, byte for byte, and a
round trip over every message type.

``tests/data/message_fixtures.jsonl`` holds 240 messages (40 of each type published or
recorded, every optional field absent in some and present in others, values over each
field's range, text with escapes and characters outside ASCII) with their protobuf bytes
and the JSON the dataclass mirror that the generated classes replaced wrote for them; it was
written by ``tests/data/make_message_fixtures.py`` at commit c6c7c8b, before the mirror went.
A field added to the schema since then is in the fixtures' JSON at its default and absent
from their bytes (``Status.calibration_warning``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from message_strategies import any_message, wrench_samples

from ftbridge.daemon.wire import ftbridge_pb2, messages
from ftbridge.daemon.wire.json_codec import enum_names, from_object, to_object
from ftbridge.daemon.wire.messages import (
    MESSAGE_TYPES,
    Flag,
    Message,
    MessageDecodeError,
    PoseSource,
    Status,
    StreamStatus,
    TrackerPoseStatus,
    WrenchSample,
    decode_json,
    decode_protobuf,
    encode_json,
    encode_protobuf,
)

pytestmark = pytest.mark.offline

FIXTURES = Path(__file__).with_name("data") / "message_fixtures.jsonl"


def _fixtures() -> list[dict[str, str]]:
    return [json.loads(line) for line in FIXTURES.read_text().splitlines()]


def _fixture_messages() -> list[Message]:
    return [
        decode_protobuf(getattr(messages, f["type"]), bytes.fromhex(f["protobuf"]))
        for f in _fixtures()
    ]


def _nested(message: Message) -> bool:
    """A message whose nested fields are there (a status with streams and counts)."""
    return not isinstance(message, Status) or (
        bool(message.streams) and message.HasField("pipeline")
    )


def test_the_fixtures_cover_every_message_type_and_both_states_of_every_optional_field() -> None:
    fixtures = _fixtures()
    assert {f["type"] for f in fixtures} == {t.__name__ for t in MESSAGE_TYPES}
    seen: dict[str, set[bool]] = {}

    def visit(obj: dict[str, Any], prefix: str) -> None:
        for key, value in obj.items():
            if isinstance(value, dict):
                visit(value, f"{prefix}.{key}")
            if isinstance(value, list) and value and isinstance(value[0], dict):
                for item in value:
                    visit(item, f"{prefix}.{key}[]")
            seen.setdefault(f"{prefix}.{key}", set()).add(value is None)

    for fixture in fixtures:
        visit(json.loads(fixture["json"]), fixture["type"])
    optional = {key for key, states in seen.items() if True in states}
    assert all(seen[key] == {True, False} for key in optional)
    assert {
        "WrenchSample.pose_age_ns",
        "Status.recorder",
        "Status.pipeline",
        "Status.streams[].age_s",
        "Status.streams[].last_error",
        "Status.recorder.file",
        "ForceTorqueInput.temp_c",
        "RobotInput.device_time_ns",
    } <= optional


@pytest.mark.parametrize("fixture", _fixtures(), ids=lambda f: f["type"])
def test_json_is_byte_identical_to_the_mirrors(fixture: dict[str, str]) -> None:
    message_type = getattr(messages, fixture["type"])
    data = bytes.fromhex(fixture["protobuf"])
    sample = decode_protobuf(message_type, data)
    assert encode_json(sample).decode() == fixture["json"]
    assert encode_protobuf(decode_json(message_type, fixture["json"].encode())) == data


# --- round trip ----------------------------------------------------------------------------


@settings(derandomize=True, deadline=None, max_examples=400)
@given(any_message)
def test_every_message_round_trips_through_json_and_protobuf(sample: Message) -> None:
    message_type = type(sample)
    text = encode_json(sample)
    from_json = decode_json(message_type, text)
    assert from_json == sample
    assert encode_json(from_json) == text
    assert decode_protobuf(message_type, encode_protobuf(sample)) == sample
    obj = json.loads(text)
    assert list(obj) == [f.name for f in message_type.DESCRIPTOR.fields]


@settings(derandomize=True, deadline=None, max_examples=100)
@given(wrench_samples)
def test_json_numbers_are_the_messages_values(sample: WrenchSample) -> None:
    obj = json.loads(encode_json(sample))
    assert obj["seq"] == sample.seq  # 64 bits as a number, not a string
    assert obj["t_ns"] == sample.t_ns
    assert obj["force"] == list(sample.force)
    assert obj["pose_source"] == PoseSource(sample.pose_source).name.lower()
    assert obj["flags"] == [Flag(f).name.lower() for f in sample.flags]
    assert obj["pose_age_ns"] == (sample.pose_age_ns if sample.HasField("pose_age_ns") else None)


@pytest.mark.parametrize("enum", [PoseSource, Flag, TrackerPoseStatus], ids=lambda e: e.__name__)
def test_json_enum_names_are_the_generated_enum_members_in_lower_case(
    enum: type[PoseSource] | type[Flag] | type[TrackerPoseStatus],
) -> None:
    descriptor = ftbridge_pb2.DESCRIPTOR.enum_types_by_name[enum.__name__]
    assert enum_names(descriptor) == {m.value: m.name.lower() for m in enum}


def test_a_float_field_given_an_integer_in_json_reads_as_that_float() -> None:
    sample = from_object(StreamStatus, {"name": "ft", "rate_hz": 5, "age_s": None})
    assert sample.rate_hz == 5.0
    assert not sample.HasField("age_s")
    assert json.dumps(to_object(sample)["rate_hz"]) == "5.0"  # a float field holds a float


@settings(derandomize=True, deadline=None, max_examples=60)
@given(any_message)
def test_a_strict_reader_reads_everything_ftbridge_writes(sample: Message) -> None:
    assert decode_json(type(sample), encode_json(sample), strict=True) == sample


def _without(obj: dict[str, Any], path: list[str | int]) -> dict[str, Any]:
    """A copy of ``obj`` without the key at ``path``."""
    out: dict[str, Any] = json.loads(json.dumps(obj))
    inner: Any = out
    for step in path[:-1]:
        inner = inner[step]
    del inner[path[-1]]
    return out


@pytest.mark.parametrize(
    ("message_type", "path", "named"),
    [
        (WrenchSample, ["seq"], "seq"),
        (WrenchSample, ["force"], "force"),
        (WrenchSample, ["pose_source"], "pose_source"),
        (WrenchSample, ["flags"], "flags"),
        (Status, ["streams", 0, "received"], "streams[0].received"),
        (Status, ["pipeline", "processed"], "pipeline.processed"),
    ],
)
def test_a_strict_reader_refuses_a_missing_key_without_presence(
    message_type: type[Message], path: list[str | int], named: str
) -> None:
    # Read as its default, a lost key is a zero (an empty list, the first enum value) that
    # no one sent; protobuf semantics allow it, a strict reader of ftbridge's own payloads,
    # which carry every field, refuses it and names the field.
    sample = next(m for m in _fixture_messages() if isinstance(m, message_type) and _nested(m))
    data = json.dumps(_without(json.loads(encode_json(sample)), path)).encode()
    with pytest.raises(MessageDecodeError, match=rf"{re.escape(named)}: missing"):
        decode_json(message_type, data, strict=True)


def test_a_strict_reader_takes_a_missing_key_with_presence_as_absent() -> None:
    sample = WrenchSample(seq=3, frame="sensor", force=(1.0, 2.0, 3.0), torque=(0.0,) * 3)
    obj = json.loads(encode_json(sample))
    del obj["pose_age_ns"]  # optional: absent is a state of its own
    read = decode_json(WrenchSample, json.dumps(obj).encode(), strict=True)
    assert read == sample
    assert not read.HasField("pose_age_ns")
