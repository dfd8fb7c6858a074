"""ftbridge's messages: protobuf and JSON forms, golden bytes, checks, schema and driver
inputs (the JSON form against the mirror's and the round trip: tests/test_message_json.py)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import struct
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import Descriptor
from google.protobuf.message import Message as ProtoMessage
from hypothesis import given, settings
from message_strategies import any_message

from ftbridge.daemon.wire import ftbridge_pb2
from ftbridge.daemon.wire.messages import (
    FILE_DESCRIPTOR_SET,
    MESSAGE_TYPES,
    Flag,
    ForceTorqueInput,
    Message,
    MessageDecodeError,
    PoseSource,
    RecorderStatus,
    RobotInput,
    SensorPose,
    Status,
    StreamStatus,
    TrackerInput,
    TrackerPoseStatus,
    WrenchSample,
    check,
    decode,
    decode_json,
    decode_protobuf,
    encode,
    encode_json,
    encode_protobuf,
    force_torque_input,
    message_type_for_schema,
    require_finite,
    robot_input,
    schema_name,
    stream_status,
    tracker_input,
    zenoh_encoding,
)
from ftbridge.drivers.base import DriverHealth, Stamped
from ftbridge.drivers.canopen_ft import CanOpenFtReading, FtSample
from ftbridge.drivers.egm import EgmSample
from ftbridge.drivers.egm_codec import CartesianPose, EgmRobotMessage
from ftbridge.drivers.emscon import BEAM_BROKEN_EVENT, PoseStatus, tracker_sample
from ftbridge.drivers.emscon_codec import (
    LengthUnit,
    MeasurementStatus,
    ProbeMeasValue,
    RotationStatus,
    encode_rotation_status,
)
from ftbridge.drivers.netft import NetFtReading
from ftbridge.drivers.netft_can import NetFtCanReading
from ftbridge.drivers.netft_can_codec import NetFtCanSample, ReplyKind
from ftbridge.drivers.netft_codec import RdtRecord
from ftbridge.estimator.frames import pose_from_xyz_quat, pose_from_xyz_quat_floats

pytestmark = pytest.mark.offline


def example_status() -> Status:
    health = DriverHealth("ft", "streaming", 1000.0, 0.001, 10, 9, 1, 0, 1, 0, 2, 0, 3, 1, None)
    recorder = RecorderStatus(
        state="recording",
        file="/rec/a.mcap",
        files=1,
        written=500,
        dropped=2,
        bytes_written=12345,
    )
    return Status(
        t_ns=1,
        utc_ns=2,
        state="running",
        pose_source=PoseSource.TRACKER,
        calibration_id="cal-7",
        filter_id="kf-1",
        streams=[stream_status(health)],
        recorder=recorder,
    )


def example_wrench(**changes: Any) -> WrenchSample:
    fields: dict[str, Any] = {
        "seq": 1,
        "t_ns": 2,
        "utc_ns": 3,
        "frame": "sensor",
        "force": (1.0, 2.0, 3.0),
        "torque": (0.5, -0.25, 0.125),
        "pose_source": PoseSource.TRACKER,
        "flags": [Flag.POSE_STALE, Flag.SENSOR_SATURATED],
    }
    fields.update(changes)
    return WrenchSample(**fields)


# --- round trips -----------------------------------------------------------------------


def test_status_with_nested_streams_and_recorder_round_trips() -> None:
    status = example_status()
    assert decode_protobuf(Status, encode_protobuf(status)) == status
    assert decode_json(Status, encode_json(status)) == status
    assert decode(Status, encode(status, "json"), "json") == status
    bare = Status(t_ns=1, utc_ns=2, state="running")
    decoded = decode_protobuf(Status, encode_protobuf(bare))
    assert not decoded.HasField("recorder")
    assert json.loads(encode_json(decoded))["recorder"] is None


def test_the_order_of_the_flags_is_the_messages() -> None:
    """The generated class keeps the flags as given (the pipeline gives them in the schema's
    order), and both forms carry that order."""
    sample = example_wrench(flags=[Flag.SENSOR_SATURATED, Flag.POSE_STALE])
    assert json.loads(encode_json(sample))["flags"] == ["sensor_saturated", "pose_stale"]
    assert list(decode_protobuf(WrenchSample, encode_protobuf(sample)).flags) == [3, 1]


# --- golden bytes ----------------------------------------------------------------------


def test_wrench_sample_protobuf_golden_bytes() -> None:
    expected = (
        b"\x08\x01"  # 1 seq varint 1
        b"\x10\x02"  # 2 t_ns
        b"\x18\x03"  # 3 utc_ns
        b"\x22\x06sensor"  # 4 frame, length 6
        b"\x2a\x18"
        + struct.pack("<3d", 1.0, 2.0, 3.0)  # 5 force, packed, 24 bytes
        + b"\x32\x18"
        + struct.pack("<3d", 0.5, -0.25, 0.125)  # 6 torque
        + b"\x38\x01"  # 7 pose_source = POSE_SOURCE_TRACKER
        + b"\x42\x02\x01\x03"  # 8 flags, packed: POSE_STALE, SENSOR_SATURATED
    )
    assert encode_protobuf(example_wrench()) == expected
    assert decode_protobuf(WrenchSample, expected) == example_wrench()


def test_wrench_sample_json_golden_text() -> None:
    expected = (
        b'{"seq":1,"t_ns":2,"utc_ns":3,"frame":"sensor","force":[1.0,2.0,3.0],'
        b'"torque":[0.5,-0.25,0.125],"pose_source":"tracker",'
        b'"flags":["pose_stale","sensor_saturated"],"sensor_seq":0,"pose_age_ns":null,'
        b'"sigma_force":[],"sigma_torque":[],"tool":""}'
    )
    assert encode_json(example_wrench()) == expected
    assert decode_json(WrenchSample, expected) == example_wrench()


def test_sensor_seq_is_field_9_and_absent_in_older_messages_means_0() -> None:
    sample = example_wrench(sensor_seq=300)
    encoded = encode_protobuf(sample)
    assert encoded.endswith(b"\x48\xac\x02")  # 9 sensor_seq varint 300
    assert decode_protobuf(WrenchSample, encoded).sensor_seq == 300
    # Bytes and JSON written before the field existed decode with sensor_seq 0.
    older = encode_protobuf(example_wrench())
    assert b"\x48" not in older[-3:]
    assert decode_protobuf(WrenchSample, older) == example_wrench()
    old_json = json.loads(encode_json(example_wrench()))
    del old_json["sensor_seq"]
    assert decode_json(WrenchSample, json.dumps(old_json).encode()).sensor_seq == 0


def test_the_bound_is_fields_11_and_12_and_absent_when_empty() -> None:
    sample = example_wrench(sigma_force=(0.1, 0.2, 0.3), sigma_torque=(1e-3,) * 3)
    encoded = encode_protobuf(sample)
    expected_tail = (
        b"\x5a\x18"  # 11 sigma_force, packed, 24 bytes
        + struct.pack("<3d", 0.1, 0.2, 0.3)
        + b"\x62\x18"  # 12 sigma_torque
        + struct.pack("<3d", 1e-3, 1e-3, 1e-3)
    )
    assert encoded.endswith(expected_tail)
    assert decode_protobuf(WrenchSample, encoded) == sample
    assert encode_protobuf(example_wrench()) == encoded[: -len(expected_tail)]
    old_json = json.loads(encode_json(example_wrench()))
    del old_json["sigma_force"], old_json["sigma_torque"]
    assert decode_json(WrenchSample, json.dumps(old_json).encode()) == example_wrench()


@pytest.mark.parametrize(
    ("field", "value", "error"),
    [
        ("sensor_seq", -1, ValueError),
        ("sensor_seq", 2**64, ValueError),
        ("seq", True, TypeError),
        ("t_ns", 2**63, ValueError),
        ("force", ["1.0", 2.0, 3.0], TypeError),
        ("pose_source", "tracker", ValueError),  # a label must be the schema's full name
    ],
)
def test_the_generated_class_refuses_values_of_the_wrong_type_or_out_of_range(
    field: str, value: object, error: type[Exception]
) -> None:
    with pytest.raises(error):
        example_wrench(**{field: value})


@pytest.mark.parametrize(
    "values",
    [(1.0, math.nan, 0.0), (math.inf, 0.0, 0.0), (0.0, 0.0, -math.inf)],
)
def test_outputs_must_be_finite_where_protobuf_takes_anything(values: tuple[float, ...]) -> None:
    sample = example_wrench(torque=values)  # protobuf takes it
    with pytest.raises(ValueError, match="torque must be finite"):
        check(sample)
    with pytest.raises(ValueError, match="wrench/raw must be finite"):
        require_finite("wrench/raw", values)
    with pytest.raises(MessageDecodeError, match="torque must be finite"):
        decode_protobuf(WrenchSample, encode_protobuf(sample))


def test_large_finite_values_whose_sum_overflows_are_finite() -> None:
    sample = example_wrench(force=(1e308, 1e308, 0.0))
    check(sample)
    assert list(decode_protobuf(WrenchSample, encode_protobuf(sample)).force) == [1e308, 1e308, 0]


def test_absent_optional_values_are_null_in_json_and_unset_in_protobuf() -> None:
    sample = ForceTorqueInput(host_ns=5, sequence=6, device_time_ns=None, wrench=(0.0,) * 6)
    assert json.loads(encode_json(sample))["device_time_ns"] is None
    assert not decode_json(ForceTorqueInput, encode_json(sample)).HasField("temp_c")
    # host_ns, sequence, packed wrench (6 doubles): nothing for device_time_ns or temp_c
    assert encode_protobuf(sample) == b"\x08\x05\x10\x06\x22\x30" + bytes(48)


# --- the schema ------------------------------------------------------------------------


def _descriptor(message_type: type[Message]) -> Descriptor:
    return descriptor_pool.Default().FindMessageTypeByName(schema_name(message_type))


def _json_keys_match_fields(obj: dict[str, Any], descriptor: Descriptor) -> None:
    assert set(obj) == set(descriptor.fields_by_name)
    for name, value in obj.items():
        field = descriptor.fields_by_name[name]
        if field.message_type is None or value is None:
            continue
        for item in value if isinstance(value, list) else [value]:
            _json_keys_match_fields(item, field.message_type)


@pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_json_keys_are_the_protobuf_field_names(message_type: type[Message]) -> None:
    filled: dict[type[Message], Message] = {  # one of each, every optional field set
        WrenchSample: example_wrench(),
        SensorPose: SensorPose(
            seq=1,
            t_ns=2,
            utc_ns=3,
            frame="tracker",
            position=(0.0,) * 3,
            quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
            source=PoseSource.ROBOT,
        ),
        Status: example_status(),
        ForceTorqueInput: ForceTorqueInput(
            host_ns=1,
            sequence=2,
            device_time_ns=3,
            wrench=(0.0,) * 6,
            counts=(1,) * 6,
            status=0,
            temp_c=25.0,
        ),
        TrackerInput: TrackerInput(
            host_ns=1,
            sequence=2,
            device_time_ns=3,
            status=TrackerPoseStatus.OK,
            position=(0.0,) * 3,
            quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
        ),
        RobotInput: RobotInput(
            host_ns=1,
            sequence=2,
            tm_ms=3,
            device_time_ns=4,
            position=(0.0,) * 3,
            quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
            joints_deg=(10.0,) * 6,
        ),
    }
    sample = filled[message_type]
    _json_keys_match_fields(json.loads(encode_json(sample)), _descriptor(message_type))


def test_the_drivers_tracker_statuses_are_the_schemas() -> None:
    """``tracker_input`` and the replay map the emScon driver's PoseStatus by name."""
    named = {s.name for s in TrackerPoseStatus if s != TrackerPoseStatus.UNSPECIFIED}
    assert named == {s.name for s in PoseStatus}
    assert all(TrackerPoseStatus[s.name].name.lower() == s.value for s in PoseStatus)


def test_unknown_enum_numbers_are_rejected() -> None:
    data = encode_protobuf(example_wrench()).replace(b"\x38\x01", b"\x38\x09")
    with pytest.raises(MessageDecodeError, match="pose_source"):
        decode_protobuf(WrenchSample, data)
    with pytest.raises(MessageDecodeError, match="flags"):  # the zero is no flag
        decode_protobuf(WrenchSample, encode_protobuf(example_wrench(flags=[0])))


def fresh_message_class(descriptor_set: bytes, schema: str) -> type[ProtoMessage]:
    """The message class a viewer builds from a FileDescriptorSet alone (as Foxglove)."""
    pool = descriptor_pool.DescriptorPool()
    for file_proto in descriptor_pb2.FileDescriptorSet.FromString(descriptor_set).file:
        pool.Add(file_proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema))


def plain_from_descriptor(message: ProtoMessage) -> dict[str, Any]:
    """A parsed message as our JSON form, read through its descriptor only: enum values by
    name without the prefix, in lower case; absent optional fields as None."""
    obj: dict[str, Any] = {}
    for field in message.DESCRIPTOR.fields:
        value = getattr(message, field.name)
        repeated = field.is_repeated
        if field.has_presence and not repeated and not message.HasField(field.name):
            obj[field.name] = None
        elif field.enum_type is not None:
            enum_type = field.enum_type
            names = [enum_type.values_by_number[n].name for n in (value if repeated else [value])]
            prefix = enum_type.values[0].name.rsplit("_", 1)[0] + "_"
            plain = [name.removeprefix(prefix).lower() for name in names]
            obj[field.name] = plain if repeated else plain[0]
        elif field.message_type is not None:
            obj[field.name] = (
                [plain_from_descriptor(v) for v in value]
                if repeated
                else plain_from_descriptor(value)
            )
        else:
            obj[field.name] = list(value) if repeated else value
    return obj


@settings(derandomize=True, deadline=None, max_examples=100)
@given(any_message)
def test_a_viewer_with_only_the_descriptor_set_reads_the_same_content(sample: Message) -> None:
    message_class = fresh_message_class(FILE_DESCRIPTOR_SET, schema_name(type(sample)))
    parsed = message_class.FromString(encode_protobuf(sample))
    assert plain_from_descriptor(parsed) == json.loads(encode_json(sample))


def test_the_descriptor_set_is_one_self_contained_file() -> None:
    files = descriptor_pb2.FileDescriptorSet.FromString(FILE_DESCRIPTOR_SET).file
    assert [(f.name, f.package, list(f.dependency)) for f in files] == [
        ("ftbridge/daemon/wire/ftbridge.proto", "ftbridge", [])
    ]
    assert {m.name for m in files[0].message_type} >= {t.__name__ for t in MESSAGE_TYPES}


def test_schema_names_and_zenoh_encodings() -> None:
    assert schema_name(WrenchSample) == "ftbridge.WrenchSample"
    for message_type in MESSAGE_TYPES:
        assert message_type_for_schema(schema_name(message_type)) is message_type
        expected = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema_name(message_type))
        assert zenoh.Encoding(zenoh_encoding(message_type, "protobuf")) == expected
        assert str(expected) == zenoh_encoding(message_type, "protobuf")
    assert zenoh_encoding(Status, "json") == "application/json;ftbridge.Status"
    with pytest.raises(MessageDecodeError, match=r"ftbridge\.Nothing"):
        message_type_for_schema("ftbridge.Nothing")
    with pytest.raises(ValueError, match="not an ftbridge message type"):
        schema_name(StreamStatus)  # type: ignore[type-var]


# --- bad payloads and bad values -------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"\xff\xff\xff", "WrenchSample"),  # not protobuf
        (b"", "force"),  # parses, but without a force vector
        (b"\x2a\x08" + struct.pack("<d", 1.0), "force"),  # one value, not three
    ],
)
def test_bad_protobuf_payloads_raise_message_decode_error(data: bytes, match: str) -> None:
    with pytest.raises(MessageDecodeError, match=match):
        decode_protobuf(WrenchSample, data)


def _wrench_json(**changes: Any) -> bytes:
    obj = json.loads(encode_json(example_wrench()))
    obj.update(changes)
    return json.dumps({k: v for k, v in obj.items() if v != "<drop>"}).encode()


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"{not json", "WrenchSample"),
        (b"[1, 2]", "expected an object"),
        (_wrench_json(force="<drop>"), "force must hold 3 values"),  # read as empty
        (_wrench_json(force=[1.0, 2.0]), "force must hold 3 values"),
        (_wrench_json(force=[1.0, "x", 3.0]), r"force\[1\]: expected a number"),
        (_wrench_json(seq=True), "seq: expected an integer"),
        (_wrench_json(seq=1.5), "seq: expected an integer"),
        (_wrench_json(seq=None), "seq: expected an integer"),  # null only where optional
        (_wrench_json(pose_source="laser"), "pose_source: expected one of"),
        (_wrench_json(flags=["pose_stale", "bogus"]), r"flags\[1\]: expected one of"),
        (_wrench_json(flags="pose_stale"), "flags: expected a list"),
        (_wrench_json(seq=-1), r"seq: outside \[0, 18446744073709551615\]"),
        (_wrench_json(force=[1.0, 1e999, 0.0]), "force must be finite"),
    ],
)
def test_bad_json_payloads_name_the_field(data: bytes, match: str) -> None:
    with pytest.raises(MessageDecodeError, match=match):
        decode_json(WrenchSample, data)


def test_json_ignores_unknown_keys_and_accepts_integers_for_floats() -> None:
    data = _wrench_json(added_later=1, force=[1, 2, 3])
    assert decode_json(WrenchSample, data) == example_wrench()


def test_inputs_reject_bad_values() -> None:
    def ft(**changes: Any) -> ForceTorqueInput:
        return ForceTorqueInput(**{"host_ns": 0, "sequence": 0, "wrench": (0.0,) * 6, **changes})

    with pytest.raises(ValueError, match="wrench must hold 6 values"):
        check(ft(wrench=(0.0,) * 5))
    with pytest.raises(ValueError, match="counts must hold 0 or 6 values"):
        check(ft(counts=(1, 2)))
    with pytest.raises(ValueError, match="out of range"):  # uint32
        ft(status=2**32)
    with pytest.raises(ValueError, match="an OK tracker record holds a pose"):
        check(TrackerInput(host_ns=0, sequence=0, status=TrackerPoseStatus.OK))
    with pytest.raises(ValueError, match="status"):  # no status: the unspecified zero
        check(TrackerInput(host_ns=0, sequence=0))
    with pytest.raises(ValueError, match="out of range"):
        RobotInput(tm_ms=2**32)
    # an invalid tracker record may carry NaN: it is recorded as it came
    invalid = TrackerInput(
        host_ns=0,
        sequence=0,
        status=TrackerPoseStatus.INVALID,
        position=(math.nan,) * 3,
        quaternion_wxyz=(math.nan,) * 4,
    )
    assert math.isnan(decode_protobuf(TrackerInput, encode_protobuf(invalid)).position[0])
    with pytest.raises(ValueError, match="JSON compliant"):
        encode_json(invalid)


# --- from the drivers ------------------------------------------------------------------


def test_stream_status_from_driver_health() -> None:
    health = DriverHealth(
        "tracker", "silent", 249.5, 0.75, 100, 98, 1, 1, 1, 0, 3, 4, 5, 2, "OSError: gone"
    )
    status = stream_status(health)
    assert (status.name, status.state, status.rate_hz, status.age_s) == (
        "tracker",
        "silent",
        249.5,
        0.75,
    )
    assert [getattr(status, n) for n in ("received", "accepted", "malformed", "reconnects")] == [
        100,
        98,
        3,
        2,
    ]
    assert status.last_error == "OSError: gone"
    before_the_first = stream_status(
        DriverHealth("ft", "idle", 0.0, None, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, None)
    )
    assert not before_the_first.HasField("age_s")
    assert not before_the_first.HasField("last_error")


COUNTS = (100, -200, 300, -4, 5, -6)
WRENCH = np.array([1.5, -2.5, 3.5, 0.04, 0.05, -0.06])


@pytest.mark.parametrize(
    "payload",
    [
        NetFtReading(RdtRecord(7, 1234, 0x8000_0000, COUNTS), WRENCH),
        NetFtCanReading(NetFtCanSample(ReplyKind.LONG, COUNTS, 0x8000_0000, 1234), WRENCH),
        CanOpenFtReading(FtSample(COUNTS, 0x8000_0000, 1234), WRENCH, temp_c=31.5),
    ],
    ids=["netft", "netft_can", "canopen"],
)
def test_force_torque_input_from_each_ft_driver(
    payload: NetFtReading | NetFtCanReading | CanOpenFtReading,
) -> None:
    stamped = Stamped(host_ns=10**12, sequence=1234, device_time_ns=5 * 10**9, payload=payload)
    record = force_torque_input(stamped)
    assert record == ForceTorqueInput(
        host_ns=10**12,
        sequence=1234,
        device_time_ns=5 * 10**9,
        wrench=WRENCH.tolist(),
        counts=COUNTS,
        status=0x8000_0000,
        temp_c=payload.temp_c,
    )
    assert record.HasField("temp_c") == (payload.temp_c is not None)


def _probe_value(status: int, rotation: RotationStatus) -> ProbeMeasValue:
    return ProbeMeasValue(
        status=status,
        trigger_status=0,
        rotation_status=encode_rotation_status(rotation),
        time_s=100,
        time_us=250,
        position=(1.0, -2.0, 0.5),
        position_std_dev=(0.0, 0.0, 0.0),
        position_std_dev_total=0.0,
        position_covariance=(0.0, 0.0, 0.0),
        quaternion_wxyz=(0.5, 0.5, -0.5, 0.5000001),  # not quite unit: normalised by the driver
        rotation_angles=(0.0, 0.0, 0.0),
        rotation_angle_std_dev=(0.0, 0.0, 0.0),
        rotation_angle_std_dev_total=0.0,
        rotation_angle_covariance=(0.0, 0.0, 0.0),
    )


def test_tracker_input_keeps_what_rebuilds_the_pose_exactly() -> None:
    value = _probe_value(MeasurementStatus.ALL_OK, RotationStatus(status_6d_valid=True))
    sample = tracker_sample(value, length_unit=LengthUnit.METRE)
    assert sample.A_LT_T is not None
    record = tracker_input(Stamped(10**9, 42, 10**8, sample))
    assert (record.status, record.sequence, record.rotation_status) == (
        TrackerPoseStatus.OK,
        42,
        value.rotation_status,
    )
    rebuilt = decode_protobuf(TrackerInput, encode_protobuf(record))
    x, y, z = rebuilt.position
    w, qx, qy, qz = rebuilt.quaternion_wxyz
    pose = pose_from_xyz_quat_floats((x, y, z), (w, qx, qy, qz))
    np.testing.assert_array_equal(pose, sample.A_LT_T)


def test_tracker_input_of_a_record_without_a_pose_and_of_a_beam_break() -> None:
    value = _probe_value(MeasurementStatus.ALL_OK, RotationStatus(not_enough_leds=True))
    sample = tracker_sample(value, length_unit=LengthUnit.METRE)
    record = tracker_input(Stamped(1, 2, None, sample))
    assert record.status == TrackerPoseStatus.NOT_ENOUGH_LEDS
    assert list(record.position) == [1.0, -2.0, 0.5]
    broken = tracker_input(Stamped(3, 4, None, BEAM_BROKEN_EVENT))
    assert (broken.status, len(broken.position), len(broken.quaternion_wxyz)) == (
        TrackerPoseStatus.BEAM_BROKEN,
        0,
        0,
    )


def test_robot_input_keeps_what_rebuilds_the_flange_pose_exactly() -> None:
    pose = CartesianPose((0.8, -0.1, 1.2), (0.7071068, 0.0, 0.7071068, 0.0))
    message = EgmRobotMessage(seqno=9, tm_ms=2**32 - 5, flange_pose=pose, joints_deg=(1.0,) * 6)
    A_B_F = pose_from_xyz_quat(pose.position_m, pose.quaternion_wxyz)
    record = robot_input(Stamped(10**9, 9, 77 * 10**6, EgmSample(message, A_B_F, session=3)))
    assert (record.sequence, record.tm_ms, record.session, list(record.joints_deg)) == (
        9,
        2**32 - 5,
        3,
        [1.0] * 6,
    )
    rebuilt = decode_protobuf(RobotInput, encode_protobuf(record))
    np.testing.assert_array_equal(
        pose_from_xyz_quat(list(rebuilt.position), list(rebuilt.quaternion_wxyz)), A_B_F
    )


# --- the generated code is current -----------------------------------------------------

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ftbridge_schema() -> Iterator[tuple[ModuleType, Any]]:
    """tools/gen_proto.py (not part of the package) and its entry for ftbridge.proto."""
    spec = importlib.util.spec_from_file_location(
        "ftbridge_tools_gen_proto_messages", REPO / "tools" / "gen_proto.py"
    )
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        (schema,) = [s for s in module.SCHEMAS if s.proto.name == "ftbridge.proto"]
        yield module, schema
    finally:
        del sys.modules[spec.name]


def test_generated_files_record_the_current_schema_digest() -> None:
    digest = hashlib.sha256((REPO / "proto" / "ftbridge.proto").read_bytes()).hexdigest()
    for name in ("ftbridge_pb2.py", "ftbridge_pb2.pyi", "ftbridge_enums.py"):
        text = (REPO / "daemon" / "wire" / name).read_text()
        assert f"# schema sha256: {digest}\n" in text, f"{name} is stale: run tools/gen_proto.py"


def test_stub_matches_the_generated_descriptor(ftbridge_schema: tuple[ModuleType, Any]) -> None:
    gen_proto, schema = ftbridge_schema
    digest = gen_proto.schema_digest((REPO / schema.proto).read_bytes())
    stub = gen_proto.render_stub(schema, ftbridge_pb2.DESCRIPTOR.serialized_pb, digest)
    assert stub == (REPO / schema.stub_path).read_text()


def test_generated_module_is_what_protoc_makes_of_the_schema(
    ftbridge_schema: tuple[ModuleType, Any],
) -> None:
    pytest.importorskip("grpc_tools", reason="grpcio-tools (protoc) is not installed")
    gen_proto, schema = ftbridge_schema
    for path, text in gen_proto.generate(schema, REPO).items():
        assert (REPO / path).read_text() == text, f"{path} is stale: run tools/gen_proto.py"
