"""ABB EGM codec and schema: golden bytes, round trips, garbage, generated code up to date.

Golden messages are assembled by hand from the protobuf wire format: a field starts with
the tag byte ``field_number << 3 | wire_type`` (wire type 0 varint, 1 fixed64, 2
length-delimited), a length-delimited field continues with its length, and a double is
8 bytes of little-endian IEEE 754.
"""

import contextlib
import dataclasses
import enum
import hashlib
import importlib
import importlib.util
import math
import struct
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftbridge.drivers import egm_pb2
from ftbridge.drivers.egm_codec import (
    CartesianPose,
    CollisionInfo,
    EgmCodecError,
    EgmPathCorrection,
    EgmPoseCommand,
    EgmRobotMessage,
    EgmSensorCommand,
    MciState,
    MeasuredForce,
    MeasuredForceLayout,
    MessageType,
    MotorState,
    RapidData,
    RapidExecState,
    decode_path_correction,
    decode_robot,
    decode_sensor,
    encode_path_correction,
    encode_pose_command,
    encode_robot,
    encode_sensor,
    sensor_message_type,
)
from ftbridge.errors import FtBridgeError

pytestmark = pytest.mark.offline

REPO = Path(__file__).resolve().parents[1]
DETERMINISTIC = settings(derandomize=True, deadline=None, max_examples=150)
LEGACY, FC_ACTIVE = MeasuredForceLayout.LEGACY, MeasuredForceLayout.FC_ACTIVE


def f64(value: float) -> bytes:
    """A double on the wire: 8 bytes, little-endian IEEE 754."""
    return struct.pack("<d", value)


def field(tag: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2) given its tag byte.

    The length is a varint: 7 bits per byte, least significant first, the high bit set on
    every byte but the last (so 133 = 0b1_0000101 -> 0x85 0x01).
    """
    assert tag & 0b111 == 2
    n = len(payload)
    assert n < 2**14
    length = bytes([n]) if n < 0x80 else bytes([n & 0x7F | 0x80, n >> 7])
    return bytes([tag]) + length + payload


# Quaternion with four distinct components, so that a swap shows.
_NORM = math.sqrt(30.0)
Q = (1.0 / _NORM, 2.0 / _NORM, 3.0 / _NORM, 4.0 / _NORM)

# EgmHeader {seqno(1, varint) = 5, tm(2, varint) = 1234 = 0x4d2 -> d2 09, mtype(3) = DATA}
HEADER_DATA = b"\x08\x05" + b"\x10\xd2\x09" + b"\x18\x02"
# EgmCartesian {x(1, fixed64) = 100, y(2) = -200.5, z(3) = 300.25} in mm
POS_MM = b"\x09" + f64(100.0) + b"\x11" + f64(-200.5) + b"\x19" + f64(300.25)
# EgmQuaternion {u0(1) .. u3(4), fixed64}
ORIENT = b"\x09" + f64(Q[0]) + b"\x11" + f64(Q[1]) + b"\x19" + f64(Q[2]) + b"\x21" + f64(Q[3])
# EgmPose {pos(1) = 0x0a, orient(2) = 0x12}
POSE = field(0x0A, POS_MM) + field(0x12, ORIENT)
# EgmJoints {joints(1, fixed64, repeated, unpacked as proto2 writes it)}
JOINTS = b"".join(b"\x09" + f64(v) for v in (10.0, -20.0, 30.0, -40.0, 50.0, -60.0))
# EgmClock {sec(1) = 1, usec(2) = 500000 = 0x07a120 -> a0 c2 1e}
CLOCK = b"\x08\x01" + b"\x10\xa0\xc2\x1e"
# EgmFeedBack {joints(1) = 0x0a, cartesian(2) = 0x12, time(4) = 0x22}
FEEDBACK = field(0x0A, JOINTS) + field(0x12, POSE) + field(0x22, CLOCK)
FORCE_VALUES = (1.5, -2.5, 3.5, -0.25, 0.5, -0.75)
# EgmMeasuredForce, older layout {force(1, fixed64, repeated)}
FORCE_LEGACY = b"".join(b"\x09" + f64(v) for v in FORCE_VALUES)
# EgmMeasuredForce, newer layout {fcActive(1, varint) = true, force(2, fixed64, repeated)}
FORCE_FC_ACTIVE = b"\x08\x01" + b"".join(b"\x11" + f64(v) for v in FORCE_VALUES)

# EgmRobot {header(1) = 0x0a, feedBack(2) = 0x12}
MINIMAL_ROBOT = field(0x0A, HEADER_DATA) + field(0x12, field(0x12, POSE))
MINIMAL_EXPECTED = EgmRobotMessage(
    seqno=5,
    tm_ms=1234,
    flange_pose=CartesianPose((0.1, -0.2005, 0.30025), Q),
)
# EgmRobot {header(1), feedBack(2), planned(3) = 0x1a {cartesian(2)}, motorState(4) = 0x22,
# mciState(5) = 0x2a, mciConvergenceMet(6, varint) = 0x30, testSignals(7) = 0x3a,
# rapidExecState(8) = 0x42, measuredForce(9) = 0x4a, utilizationRate(10, fixed64) = 0x51}
FULL_ROBOT_HEAD = (
    field(0x0A, HEADER_DATA)
    + field(0x12, FEEDBACK)
    + field(0x1A, field(0x12, POSE))
    + field(0x22, b"\x08\x01")  # MOTORS_ON
    + field(0x2A, b"\x08\x03")  # MCI_RUNNING
    + b"\x30\x01"
)
TEST_SIGNALS_AND_RAPID = field(0x3A, b"\x09" + f64(7.0)) + field(0x42, b"\x08\x02")
UTILIZATION = b"\x51" + f64(42.0)


def full_expected(measured_force: MeasuredForce) -> EgmRobotMessage:
    pose = CartesianPose((0.1, -0.2005, 0.30025), Q)
    return EgmRobotMessage(
        seqno=5,
        tm_ms=1234,
        flange_pose=pose,
        joints_deg=(10.0, -20.0, 30.0, -40.0, 50.0, -60.0),
        message_type=MessageType.DATA,
        feedback_time_us=1_500_000,
        planned_pose=pose,
        motor_state=MotorState.ON,
        mci_state=MciState.RUNNING,
        rapid_exec_state=RapidExecState.RUNNING,
        mci_convergence_met=True,
        measured_force=measured_force,
        test_signals=(7.0,),
        utilization_rate=42.0,
    )


# --- golden bytes: decoding ------------------------------------------------------------


def test_minimal_robot_message_decodes_to_si_units() -> None:
    assert decode_robot(MINIMAL_ROBOT, LEGACY) == MINIMAL_EXPECTED


@pytest.mark.parametrize(
    ("layout", "force_bytes", "fc_active"),
    [(LEGACY, FORCE_LEGACY, None), (FC_ACTIVE, FORCE_FC_ACTIVE, True)],
)
def test_full_robot_message_decodes_with_the_configured_force_layout(
    layout: MeasuredForceLayout, force_bytes: bytes, fc_active: bool | None
) -> None:
    data = FULL_ROBOT_HEAD + TEST_SIGNALS_AND_RAPID + field(0x4A, force_bytes) + UTILIZATION
    decoded = decode_robot(data, layout)
    assert decoded == full_expected(MeasuredForce(fc_active, FORCE_VALUES))


@pytest.mark.parametrize(
    ("layout", "force_bytes"), [(LEGACY, FORCE_FC_ACTIVE), (FC_ACTIVE, FORCE_LEGACY)]
)
def test_measured_force_in_the_other_layout_is_an_error(
    layout: MeasuredForceLayout, force_bytes: bytes
) -> None:
    data = MINIMAL_ROBOT + field(0x4A, force_bytes)
    with pytest.raises(EgmCodecError, match="layout"):
        decode_robot(data, layout)


def test_measured_force_needs_six_values() -> None:
    data = MINIMAL_ROBOT + field(0x4A, FORCE_LEGACY[:-9])
    with pytest.raises(EgmCodecError, match="6"):
        decode_robot(data, LEGACY)


def test_packed_joints_decode_like_unpacked_ones() -> None:
    # joints(1) packed: one length-delimited field 0x0a holding the six doubles.
    packed = field(0x0A, b"".join(f64(v) for v in (10.0, -20.0, 30.0, -40.0, 50.0, -60.0)))
    data = field(0x0A, HEADER_DATA) + field(0x12, field(0x0A, packed) + field(0x12, POSE))
    assert decode_robot(data, LEGACY).joints_deg == (10.0, -20.0, 30.0, -40.0, 50.0, -60.0)


def test_fields_arriving_out_of_number_order_decode_the_same() -> None:
    swapped = field(0x12, field(0x12, POSE)) + field(0x0A, HEADER_DATA)
    assert decode_robot(swapped, LEGACY) == MINIMAL_EXPECTED


# The newer fields: feedBack.externalJoints(3) = 0x1a, planned(3) = 0x1a {joints(1) = 0x0a},
# moveIndex(11, varint) = 0x58, CollisionInfo(12) = 0x62 {collsionTriggered(1, varint),
# collDetQuota(2, fixed64)}, RAPIDfromRobot(13) = 0x6a {digVal(1, varint), dnum(2, fixed64)}.
NEWER_ROBOT = (
    field(0x0A, HEADER_DATA)
    + field(0x12, field(0x12, POSE) + field(0x1A, b"\x09" + f64(12.5)))
    + field(0x1A, field(0x0A, JOINTS))
    + b"\x58\x07"
    + field(0x62, b"\x08\x00" + b"\x11" + f64(0.25) + b"\x11" + f64(0.5))
    + field(0x6A, b"\x08\x01" + b"\x11" + f64(3.5))
)
NEWER_EXPECTED = dataclasses.replace(
    MINIMAL_EXPECTED,
    external_joints_deg=(12.5,),
    planned_joints_deg=(10.0, -20.0, 30.0, -40.0, 50.0, -60.0),
    move_index=7,
    collision_info=CollisionInfo(False, (0.25, 0.5)),
    rapid_from_robot=RapidData(True, (3.5,)),
)


def test_newer_robotware_fields_decode() -> None:
    assert decode_robot(NEWER_ROBOT, FC_ACTIVE) == NEWER_EXPECTED
    assert decode_robot(encode_robot(NEWER_EXPECTED, FC_ACTIVE), FC_ACTIVE) == NEWER_EXPECTED


def test_empty_newer_messages_are_present_but_empty() -> None:
    # CollisionInfo {} and RAPIDfromRobot {}: sent, with nothing in them.
    data = MINIMAL_ROBOT + field(0x62, b"") + field(0x6A, b"")
    decoded = decode_robot(data, FC_ACTIVE)
    assert (decoded.collision_info, decoded.rapid_from_robot) == (
        CollisionInfo(None),
        RapidData(None),
    )
    encoded = encode_robot(decoded, FC_ACTIVE)
    assert decode_robot(encoded, FC_ACTIVE) == decoded


def test_encoding_leaves_out_what_is_not_there() -> None:
    # No empty planned, externalJoints or testSignals messages: a reader's HasField must
    # not see a planned position the controller does not send.
    robot = egm_pb2.EgmRobot()
    robot.ParseFromString(encode_robot(MINIMAL_EXPECTED, FC_ACTIVE))
    assert not robot.HasField("planned")
    assert not robot.HasField("testSignals")
    assert not robot.feedBack.HasField("joints")
    assert not robot.feedBack.HasField("externalJoints")
    for name in ("utilizationRate", "moveIndex", "CollisionInfo", "RAPIDfromRobot"):
        assert not robot.HasField(name)


# EgmHeader as abb_robot_client writes it: {seqno(1) = 1, mtype(3) = CORRECTION}, no tm.
HEADER_NO_TM = b"\x08\x01" + b"\x18\x03"


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (  # a pose with a header that has no tm
            field(0x0A, HEADER_NO_TM) + field(0x12, field(0x12, POSE)),
            EgmSensorCommand(
                seqno=1,
                message_type=MessageType.CORRECTION,
                position_m=(0.1, -0.2005, 0.30025),
                quaternion_wxyz=Q,
            ),
        ),
        (  # no header at all: planned.joints only
            field(0x12, field(0x0A, JOINTS)),
            EgmSensorCommand(joints_deg=(10.0, -20.0, 30.0, -40.0, 50.0, -60.0)),
        ),
        (  # Euler angles instead of a quaternion: EgmPose.euler(3) = 0x1a
            field(0x12, field(0x12, field(0x0A, POS_MM) + field(0x1A, POS_MM))),
            EgmSensorCommand(position_m=(0.1, -0.2005, 0.30025), euler_deg=(100.0, -200.5, 300.25)),
        ),
        (  # speedRef(3) = 0x1a {cartesians(2) = 0x12 {value(1)}}, RAPIDtoRobot(4) = 0x22
            field(0x1A, field(0x12, b"\x09" + f64(5.0)))
            + field(0x22, b"\x08\x00" + b"\x11" + f64(1.5)),
            EgmSensorCommand(speed_cartesian=(5.0,), rapid_to_robot=RapidData(False, (1.5,))),
        ),
        (b"", EgmSensorCommand()),  # nothing: a valid, empty EgmSensor
    ],
)
def test_sensor_messages_decode_with_optional_fields_absent(
    data: bytes, expected: EgmSensorCommand
) -> None:
    assert decode_sensor(data) == expected
    assert decode_sensor(encode_sensor(expected)) == expected


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (field(0x12, field(0x12, field(0x0A, POS_MM))), "no orientation"),
        (field(0x12, field(0x12, field(0x12, ORIENT))), "no pos"),
        (field(0x12, field(0x0A, b"\x09" + f64(math.inf))), "finite"),
        (b"\x12\x7f", "valid protobuf"),
    ],
)
def test_sensor_messages_without_a_usable_pose_are_errors(data: bytes, match: str) -> None:
    with pytest.raises(EgmCodecError, match=match):
        decode_sensor(data)


# EgmSensorPathCorr {header(1) {seqno = 2, mtype = PATH_CORRECTION (4)}, pathCorr(2) = 0x12
# {pos(1) = 0x0a (mm), age(2, varint) = 33}}
PATH_CORRECTION = field(0x0A, b"\x08\x02\x18\x04") + field(0x12, field(0x0A, POS_MM) + b"\x10\x21")


def test_path_correction_decodes_and_encodes_golden_bytes() -> None:
    expected = EgmPathCorrection(offset_m=(0.1, -0.2005, 0.30025), age_ms=33, seqno=2)
    assert sensor_message_type(PATH_CORRECTION) is MessageType.PATH_CORRECTION
    assert decode_path_correction(PATH_CORRECTION) == expected
    assert encode_path_correction(expected) == PATH_CORRECTION


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (field(0x0A, b"\x18\x04"), "lacks pathCorr"),
        (field(0x12, field(0x0A, POS_MM)), "required"),  # no age
        (field(0x12, b"\x10\x21"), "required"),  # no pos
    ],
)
def test_path_correction_needs_pos_and_age(data: bytes, match: str) -> None:
    with pytest.raises(EgmCodecError, match=match):
        decode_path_correction(data)


def test_message_type_is_read_from_either_sensor_message() -> None:
    assert sensor_message_type(field(0x0A, HEADER_NO_TM)) is MessageType.CORRECTION
    assert sensor_message_type(b"") is MessageType.UNDEFINED
    # A type outside the closed enum is an unknown field to proto2: undefined.
    assert sensor_message_type(field(0x0A, b"\x18\x09")) is MessageType.UNDEFINED
    with pytest.raises(EgmCodecError):
        sensor_message_type(b"\x0a\x7f")


# --- golden bytes: encoding ------------------------------------------------------------


def test_pose_command_encodes_to_golden_bytes() -> None:
    command = EgmPoseCommand(
        seqno=7,
        tm_ms=300,
        pose=CartesianPose((0.125, -0.5, 0.0625), Q),
    )
    # EgmHeader {seqno = 7, tm = 300 = 0x12c -> ac 02, mtype = CORRECTION (3)}
    header = b"\x08\x07" + b"\x10\xac\x02" + b"\x18\x03"
    pos = b"\x09" + f64(125.0) + b"\x11" + f64(-500.0) + b"\x19" + f64(62.5)
    pose = field(0x0A, pos) + field(0x12, ORIENT)
    # EgmSensor {header(1) = 0x0a, planned(2) = 0x12 {cartesian(2) = 0x12}}
    expected = field(0x0A, header) + field(0x12, field(0x12, pose))
    encoded = encode_pose_command(command)
    assert encoded == expected
    assert decode_sensor(encoded) == EgmSensorCommand(
        seqno=7,
        tm_ms=300,
        message_type=MessageType.CORRECTION,
        position_m=(0.125, -0.5, 0.0625),
        quaternion_wxyz=Q,
    )


@pytest.mark.parametrize(
    ("layout", "force_bytes", "fc_active"),
    [(LEGACY, FORCE_LEGACY, None), (FC_ACTIVE, FORCE_FC_ACTIVE, True)],
)
def test_robot_message_encodes_to_golden_bytes(
    layout: MeasuredForceLayout, force_bytes: bytes, fc_active: bool | None
) -> None:
    expected = FULL_ROBOT_HEAD + TEST_SIGNALS_AND_RAPID + field(0x4A, force_bytes) + UTILIZATION
    assert encode_robot(full_expected(MeasuredForce(fc_active, FORCE_VALUES)), layout) == expected


def test_legacy_layout_cannot_carry_fc_active() -> None:
    message = full_expected(MeasuredForce(False, FORCE_VALUES))
    with pytest.raises(EgmCodecError, match="fcActive"):
        encode_robot(message, LEGACY)


# --- missing and invalid fields --------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "header"),
        (field(0x12, field(0x12, POSE)), "header"),  # no header
        (field(0x0A, b"\x08\x05") + field(0x12, field(0x12, POSE)), "tm"),  # no tm
        (field(0x0A, HEADER_DATA), "feedBack"),  # no feedBack
        (field(0x0A, HEADER_DATA) + field(0x12, field(0x0A, JOINTS)), "cartesian"),
        (  # pos without z: a proto2 required field
            field(0x0A, HEADER_DATA)
            + field(0x12, field(0x12, field(0x0A, POS_MM[:18]) + field(0x12, ORIENT))),
            "required",
        ),
        (  # Euler angles (field 3) instead of a quaternion
            field(0x0A, HEADER_DATA)
            + field(0x12, field(0x12, field(0x0A, POS_MM) + field(0x1A, POS_MM))),
            "Euler",
        ),
        (  # x = NaN
            field(0x0A, HEADER_DATA)
            + field(
                0x12,
                field(
                    0x12, field(0x0A, b"\x09" + f64(math.nan) + POS_MM[9:]) + field(0x12, ORIENT)
                ),
            ),
            "finite",
        ),
        (  # feedBack.time.usec = 10^6 = 0x0f4240 -> c0 84 3d
            field(0x0A, HEADER_DATA)
            + field(0x12, field(0x12, POSE) + field(0x22, b"\x08\x01\x10\xc0\x84\x3d")),
            "usec",
        ),
        (MINIMAL_ROBOT[:-1], "valid protobuf"),  # truncated inside the pose
        (b"\x0a\x7f", "valid protobuf"),  # length beyond the end
    ],
)
def test_robot_message_without_what_the_pipeline_needs_is_an_error(data: bytes, match: str) -> None:
    with pytest.raises(EgmCodecError, match=match):
        decode_robot(data, FC_ACTIVE)


def test_codec_error_belongs_to_the_package_tree() -> None:
    assert issubclass(EgmCodecError, FtBridgeError)
    assert issubclass(EgmCodecError, ValueError)


@pytest.mark.parametrize(
    "build",
    [
        lambda: CartesianPose((0.0, 0.0, math.inf), (1.0, 0.0, 0.0, 0.0)),
        lambda: CartesianPose((0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),  # type: ignore[arg-type]
        lambda: MeasuredForce(None, (1.0, 2.0)),
        lambda: EgmPoseCommand(2**32, 0, MINIMAL_EXPECTED.flange_pose),
        lambda: EgmRobotMessage(0, -1, MINIMAL_EXPECTED.flange_pose),
        lambda: EgmRobotMessage(0, 0, MINIMAL_EXPECTED.flange_pose, feedback_time_us=-1),
        lambda: EgmRobotMessage(0, 0, MINIMAL_EXPECTED.flange_pose, feedback_time_us=2**64 * 10**6),
    ],
)
def test_values_the_wire_cannot_carry_are_rejected(build: Callable[[], object]) -> None:
    with pytest.raises(EgmCodecError):
        build()


def test_position_that_overflows_in_mm_is_rejected_on_encoding() -> None:
    pose = CartesianPose((1e307, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    with pytest.raises(EgmCodecError, match="finite"):
        encode_pose_command(EgmPoseCommand(0, 0, pose))


# --- round trips -----------------------------------------------------------------------

coordinates = st.floats(-1e4, 1e4, allow_subnormal=False)
unit_floats = st.floats(-1.0, 1.0, allow_subnormal=False)
poses = st.builds(
    CartesianPose,
    st.tuples(coordinates, coordinates, coordinates),
    st.tuples(unit_floats, unit_floats, unit_floats, unit_floats),
)
uint32s = st.integers(0, 2**32 - 1)
forces = st.builds(
    MeasuredForce,
    st.one_of(st.none(), st.booleans()),
    st.one_of(st.just(()), st.tuples(*[coordinates] * 6)),
)
robot_messages = st.builds(
    EgmRobotMessage,
    seqno=uint32s,
    tm_ms=uint32s,
    flange_pose=poses,
    joints_deg=st.lists(st.floats(-720.0, 720.0), max_size=7).map(tuple),
    message_type=st.sampled_from(MessageType),
    feedback_time_us=st.one_of(st.none(), st.integers(0, 2**64 * 10**6 - 1)),
    planned_pose=st.one_of(st.none(), poses),
    motor_state=st.sampled_from(MotorState),
    mci_state=st.sampled_from(MciState),
    rapid_exec_state=st.sampled_from(RapidExecState),
    mci_convergence_met=st.booleans(),
    measured_force=st.one_of(st.none(), forces),
    planned_joints_deg=st.lists(st.floats(-720.0, 720.0), max_size=7).map(tuple),
    utilization_rate=st.one_of(st.none(), st.floats(0.0, 100.0)),
    move_index=st.one_of(st.none(), uint32s),
    collision_info=st.one_of(
        st.none(),
        st.builds(
            CollisionInfo,
            st.one_of(st.none(), st.booleans()),
            st.lists(unit_floats, max_size=6).map(tuple),
        ),
    ),
    rapid_from_robot=st.one_of(
        st.none(),
        st.builds(
            RapidData,
            st.one_of(st.none(), st.booleans()),
            st.lists(coordinates, max_size=4).map(tuple),
        ),
    ),
)


def assert_poses_close(decoded: CartesianPose, original: CartesianPose) -> None:
    """Positions survive m -> mm -> m to within a few ulp; quaternions exactly."""
    for a, b in zip(decoded.position_m, original.position_m, strict=True):
        assert math.isclose(a, b, rel_tol=1e-15, abs_tol=0.0)
    assert decoded.quaternion_wxyz == original.quaternion_wxyz


@DETERMINISTIC
@given(robot_messages, st.sampled_from(MeasuredForceLayout))
def test_robot_message_round_trip(message: EgmRobotMessage, layout: MeasuredForceLayout) -> None:
    force = message.measured_force
    if layout is LEGACY and force is not None and force.fc_active is not None:
        with pytest.raises(EgmCodecError):
            encode_robot(message, layout)
        return
    decoded = decode_robot(encode_robot(message, layout), layout)
    assert_poses_close(decoded.flange_pose, message.flange_pose)
    if message.planned_pose is None:
        assert decoded.planned_pose is None
    else:
        assert decoded.planned_pose is not None
        assert_poses_close(decoded.planned_pose, message.planned_pose)
    # Everything but the positions round-trips exactly.
    as_sent = dataclasses.replace(
        decoded, flange_pose=message.flange_pose, planned_pose=message.planned_pose
    )
    assert as_sent == message


@DETERMINISTIC
@given(uint32s, uint32s, poses)
def test_pose_command_round_trip(seqno: int, tm_ms: int, pose: CartesianPose) -> None:
    decoded = decode_sensor(encode_pose_command(EgmPoseCommand(seqno, tm_ms, pose)))
    assert (decoded.seqno, decoded.tm_ms) == (seqno, tm_ms)
    assert decoded.pose is not None
    assert_poses_close(decoded.pose, pose)


# --- garbage ---------------------------------------------------------------------------


@DETERMINISTIC
@given(st.binary(max_size=200), st.sampled_from(MeasuredForceLayout))
def test_random_bytes_raise_only_the_codec_error(data: bytes, layout: MeasuredForceLayout) -> None:
    with contextlib.suppress(EgmCodecError):
        decode_robot(data, layout)
    with contextlib.suppress(EgmCodecError):
        decode_sensor(data)
    with contextlib.suppress(EgmCodecError):
        decode_path_correction(data)


def valid_robot_datagrams() -> Iterator[bytes]:
    yield MINIMAL_ROBOT
    for force in (FORCE_LEGACY, FORCE_FC_ACTIVE):
        yield FULL_ROBOT_HEAD + TEST_SIGNALS_AND_RAPID + field(0x4A, force) + UTILIZATION


@pytest.mark.parametrize("datagram", list(valid_robot_datagrams()))
def test_every_truncation_decodes_or_raises_the_codec_error(datagram: bytes) -> None:
    errors = 0
    for cut in range(len(datagram)):
        for layout in MeasuredForceLayout:
            try:
                decode_robot(datagram[:cut], layout)
            except EgmCodecError:
                errors += 1
    # Cuts at a field boundary can leave a valid message; cuts inside a field cannot.
    assert errors > len(datagram)


@DETERMINISTIC
@given(st.sampled_from(list(valid_robot_datagrams())), st.data())
def test_corrupted_datagrams_raise_only_the_codec_error(
    datagram: bytes, data: st.DataObject
) -> None:
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    corrupted = bytearray(datagram)
    for index in rng.integers(0, len(corrupted), size=int(rng.integers(1, 6))):
        corrupted[index] = int(rng.integers(0, 256))
    for layout in MeasuredForceLayout:
        with contextlib.suppress(EgmCodecError):
            decode_robot(bytes(corrupted), layout)


# --- the schema and its generated code -------------------------------------------------

# Field numbers and types of ABB's egm.proto as public copies of it give it (RobotWare 6 and
# 7; descriptor.proto type codes: 1 double, 4 uint64, 8 bool, 11 message, 12 bytes,
# 13 uint32, 14 enum).
EXPECTED_FIELDS = {
    "EgmHeader": {"seqno": (1, 13), "tm": (2, 13), "mtype": (3, 14)},
    "EgmCartesian": {"x": (1, 1), "y": (2, 1), "z": (3, 1)},
    "EgmQuaternion": {"u0": (1, 1), "u1": (2, 1), "u2": (3, 1), "u3": (4, 1)},
    "EgmEuler": {"x": (1, 1), "y": (2, 1), "z": (3, 1)},
    "EgmClock": {"sec": (1, 4), "usec": (2, 4)},
    "EgmPose": {"pos": (1, 11), "orient": (2, 11), "euler": (3, 11)},
    "EgmJoints": {"joints": (1, 1)},
    "EgmFeedBack": {
        "joints": (1, 11),
        "cartesian": (2, 11),
        "externalJoints": (3, 11),
        "time": (4, 11),
    },
    "EgmPlanned": {
        "joints": (1, 11),
        "cartesian": (2, 11),
        "externalJoints": (3, 11),
        "time": (4, 11),
    },
    "EgmMotorState": {"state": (1, 14)},
    "EgmMCIState": {"state": (1, 14)},
    "EgmRapidCtrlExecState": {"state": (1, 14)},
    "EgmRobot": {
        "header": (1, 11),
        "feedBack": (2, 11),
        "planned": (3, 11),
        "motorState": (4, 11),
        "mciState": (5, 11),
        "mciConvergenceMet": (6, 8),
        "testSignals": (7, 11),
        "rapidExecState": (8, 11),
        "measuredForce": (9, 12),  # an embedded message read as bytes: same wire type 2
        "utilizationRate": (10, 1),
        "moveIndex": (11, 13),
        "CollisionInfo": (12, 11),
        "RAPIDfromRobot": (13, 11),
    },
    "EgmSensor": {
        "header": (1, 11),
        "planned": (2, 11),
        "speedRef": (3, 11),
        "RAPIDtoRobot": (4, 11),
    },
    "EgmSensorPathCorr": {"header": (1, 11), "pathCorr": (2, 11)},
    "EgmPathCorr": {"pos": (1, 11), "age": (2, 13)},
    "EgmCollisionInfo": {"collsionTriggered": (1, 8), "collDetQuota": (2, 1)},
    "EgmRAPIDdata": {"digVal": (1, 8), "dnum": (2, 1)},
    "EgmExternalJoints": {"joints": (1, 1)},
    "EgmSpeedRef": {"joints": (1, 11), "cartesians": (2, 11), "externalJoints": (3, 11)},
    "EgmMeasuredForceLegacy": {"force": (1, 1)},
    "EgmMeasuredForceFcActive": {"fcActive": (1, 8), "force": (2, 1)},
}


def file_descriptor_proto() -> Any:
    descriptor_pb2 = importlib.import_module("google.protobuf.descriptor_pb2")
    return descriptor_pb2.FileDescriptorProto.FromString(egm_pb2.DESCRIPTOR.serialized_pb)


def test_schema_reproduces_the_documented_field_numbers() -> None:
    proto = file_descriptor_proto()
    assert proto.package == "ftbridge.egm"  # not ABB's: see test_schema_coexists_...
    assert proto.syntax in ("", "proto2")  # descriptor.proto: empty means proto2
    actual = {
        m.name: {f.name: (f.number, f.type) for f in m.field}
        for m in proto.message_type
        if m.name in EXPECTED_FIELDS
    }
    assert actual == EXPECTED_FIELDS
    repeated = {(m.name, f.name) for m in proto.message_type for f in m.field if f.label == 3}
    assert repeated == {
        ("EgmJoints", "joints"),
        ("EgmCartesianSpeed", "value"),
        ("EgmTestSignals", "signals"),
        ("EgmMeasuredForceLegacy", "force"),
        ("EgmMeasuredForceFcActive", "force"),
        ("EgmCollisionInfo", "collDetQuota"),
        ("EgmRAPIDdata", "dnum"),
        ("EgmExternalJoints", "joints"),
    }


# Wire types (0 varint, 1 fixed64, 2 length-delimited) of descriptor.proto's field types.
_WIRE_TYPE = {1: 1, 4: 0, 8: 0, 9: 2, 11: 2, 12: 2, 13: 0, 14: 0}


def test_schema_agrees_with_abb_robot_clients_egm_proto_on_the_wire() -> None:
    """Every field the two schemas share has the same number and wire type; the client's
    schema (compiled from ABB's egm.proto by others) has no field ours lacks."""
    client_pb2 = importlib.import_module("abb_robot_client._egm_protobuf.egm_pb2")
    descriptor_pb2 = importlib.import_module("google.protobuf.descriptor_pb2")
    theirs = descriptor_pb2.FileDescriptorProto.FromString(client_pb2.DESCRIPTOR.serialized_pb)
    ours = {m.name: {f.name: f for f in m.field} for m in file_descriptor_proto().message_type}
    for message in theirs.message_type:
        if message.name == "EgmMeasuredForce":  # ours: EgmMeasuredForceFcActive, same fields
            assert {(f.name, f.number, f.type) for f in message.field} == {
                (f.name, f.number, f.type) for f in ours["EgmMeasuredForceFcActive"].values()
            }
            continue
        for f in message.field:
            mine = ours[message.name][f.name]
            assert (mine.number, _WIRE_TYPE[mine.type]) == (f.number, _WIRE_TYPE[f.type]), (
                f"{message.name}.{f.name}"
            )


def test_schema_coexists_with_another_egm_pb2_in_one_process() -> None:
    # protobuf refuses a second file that defines the same full names; ABB's package is
    # abb.egm, ours ftbridge.egm.
    client_pb2 = importlib.import_module("abb_robot_client._egm_protobuf.egm_pb2")
    assert client_pb2.EgmRobot.DESCRIPTOR.full_name == "abb.egm.EgmRobot"
    assert file_descriptor_proto().package == "ftbridge.egm"


@pytest.mark.parametrize(
    ("codec_enum", "message", "prefix"),
    [
        (MessageType, egm_pb2.EgmHeader, "MSGTYPE_"),
        (MotorState, egm_pb2.EgmMotorState, "MOTORS_"),
        (MciState, egm_pb2.EgmMCIState, "MCI_"),
        (RapidExecState, egm_pb2.EgmRapidCtrlExecState, "RAPID_"),
    ],
)
def test_codec_enums_match_the_schema(
    codec_enum: type[enum.IntEnum], message: type, prefix: str
) -> None:
    for member in codec_enum:
        assert getattr(message, prefix + member.name) == member.value
    documented_sizes = {"MSGTYPE_": 5, "MOTORS_": 3, "MCI_": 4, "RAPID_": 3}
    assert len(codec_enum) == documented_sizes[prefix]


@pytest.fixture(scope="module")
def gen_proto() -> Iterator[ModuleType]:
    """tools/gen_proto.py, loaded from the repository (it is not part of the package)."""
    spec = importlib.util.spec_from_file_location(
        "ftbridge_tools_gen_proto", REPO / "tools" / "gen_proto.py"
    )
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules[spec.name]


def test_generated_files_record_the_current_schema_digest() -> None:
    digest = hashlib.sha256((REPO / "proto" / "egm.proto").read_bytes()).hexdigest()
    for name in ("egm_pb2.py", "egm_pb2.pyi"):
        text = (REPO / "drivers" / name).read_text()
        assert f"# schema sha256: {digest}\n" in text, f"{name} is stale: run tools/gen_proto.py"


def test_stub_matches_the_generated_descriptor(gen_proto: ModuleType) -> None:
    (schema,) = [s for s in gen_proto.SCHEMAS if s.proto.name == "egm.proto"]
    digest = gen_proto.schema_digest((REPO / schema.proto).read_bytes())
    stub = gen_proto.render_stub(schema, egm_pb2.DESCRIPTOR.serialized_pb, digest)
    assert stub == (REPO / schema.stub_path).read_text()


def test_generated_module_is_what_protoc_makes_of_the_schema(gen_proto: ModuleType) -> None:
    pytest.importorskip("grpc_tools", reason="grpcio-tools (protoc) is not installed")
    (schema,) = [s for s in gen_proto.SCHEMAS if s.proto.name == "egm.proto"]
    for path, text in gen_proto.generate(schema, REPO).items():
        assert (REPO / path).read_text() == text, f"{path} is stale: run tools/gen_proto.py"
