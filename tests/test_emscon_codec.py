"""Leica emScon TPI codec: golden bytes from the documented layouts, round trips, garbage.

Golden packets are assembled here from the C struct layouts of ``ES_C_API_Def.h`` (TPI 3.6)
with explicit byte offsets, never with the codec's own ``struct`` constants.
"""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftbridge.drivers.emscon_codec import (
    MAX_PACKET_SIZE,
    AngleUnit,
    CommandAnswer,
    CommandMessage,
    ContinuousProbeResult,
    EmsconCodecError,
    ErrorResponse,
    LengthUnit,
    MeasurementResult,
    OtherCommand,
    ProbeMeasValue,
    RegionType,
    ReplyMessage,
    RotationStatus,
    SetContinuousTimeModeParams,
    SetMeasurementMode,
    SetUnits,
    StartMeasurement,
    StopMeasurement,
    SystemStatusChange,
    UnhandledPacket,
    angle_scale_to_radians,
    decode_command,
    decode_reply,
    decode_rotation_status,
    encode_command,
    encode_reply,
    encode_rotation_status,
    length_scale_to_metres,
    position_in_metres,
)
from ftbridge.errors import FtBridgeError

pytestmark = pytest.mark.offline

PROPERTY = settings(derandomize=True, deadline=None, max_examples=200)


def i32(value: int) -> bytes:
    return value.to_bytes(4, "little", signed=True)


def f64(value: float) -> bytes:
    return struct.pack("<d", value)


# --- golden command packets (client -> tracker) ------------------------------------------

# Each row: message, and its bytes as lPacketSize | type | command | parameters...
GOLDEN_COMMANDS: list[tuple[CommandMessage, str]] = [
    (
        # SetUnitsCT, 32 B: command 5; units mm (1), degree (1), Celsius, mbar, RH (0).
        SetUnits(LengthUnit.MILLIMETRE, AngleUnit.DEGREE, 0, 0, 0),
        "20000000 00000000 05000000 01000000 01000000 00000000 00000000 00000000",
    ),
    (
        # SetMeasurementModeCT, 16 B: command 24, ES_MM_6DContinuousTime = 7.
        SetMeasurementMode(7),
        "10000000 00000000 18000000 07000000",
    ),
    (
        # SetContinuousTimeModeParamsCT, 28 B: command 30; 10 ms, endless, no region, sphere.
        SetContinuousTimeModeParams(10, 0, False, RegionType.SPHERE),
        "1c000000 00000000 1e000000 0a000000 00000000 00000000 00000000",
    ),
    (
        # 500 points, in a box region (ES_RT_Box = 1).
        SetContinuousTimeModeParams(4, 500, True, RegionType.BOX),
        "1c000000 00000000 1e000000 04000000 f4010000 01000000 01000000",
    ),
    (StartMeasurement(), "0c000000 00000000 31000000"),  # BasicCommandCT, command 49
    (StopMeasurement(), "0c000000 00000000 34000000"),  # BasicCommandCT, command 52
    (OtherCommand(6), "0c000000 00000000 06000000"),  # ES_C_GetUnits, not modelled
]


@pytest.mark.parametrize(("message", "hex_bytes"), GOLDEN_COMMANDS)
def test_command_encodes_to_golden_bytes(message: CommandMessage, hex_bytes: str) -> None:
    assert encode_command(message) == bytes.fromhex(hex_bytes)


@pytest.mark.parametrize(("message", "hex_bytes"), GOLDEN_COMMANDS)
def test_golden_command_bytes_decode_to_message(message: CommandMessage, hex_bytes: str) -> None:
    packet = bytes.fromhex(hex_bytes)
    assert decode_command(packet) == (message, len(packet))


# --- golden reply packets (tracker -> client) --------------------------------------------

GOLDEN_REPLIES: list[tuple[ReplyMessage, str]] = [
    (
        # BasicCommandRT, 16 B: StartMeasurement (49) answered ES_RS_AllOK.
        CommandAnswer(49, 0),
        "10000000 00000000 31000000 00000000",
    ),
    (
        # SetUnits (5) answered ES_RS_WrongParameter (3).
        CommandAnswer(5, 3),
        "10000000 00000000 05000000 03000000",
    ),
    (
        # GetMeasurementModeRT: BasicCommandRT + measMode 7, kept as payload.
        CommandAnswer(25, 0, bytes.fromhex("07000000")),
        "14000000 00000000 19000000 00000000 07000000",
    ),
    (
        # ErrorResponseT, 16 B, type 1: command 49, ES_RS_TrackerNotInitialized (39).
        ErrorResponse(49, 39),
        "10000000 01000000 31000000 27000000",
    ),
    (
        # SystemStatusChangeT, 12 B, type 8: ES_SSC_MeasStatus_6DStatusInvalid (99).
        SystemStatusChange(99),
        "0c000000 08000000 63000000",
    ),
    (
        # ReflectorPosResultT (type 7): header, status, 3 doubles (1.0, -2.5, 0.5).
        MeasurementResult(7, 0, {"dVal1": 1.0, "dVal2": -2.5, "dVal3": 0.5}),
        "24000000 07000000 00000000 000000000000f03f 00000000000004c0 000000000000e03f",
    ),
    (
        # A data type outside ES_DataType (99): kept whole.
        UnhandledPacket(99, bytes.fromhex("01020304")),
        "0c000000 63000000 01020304",
    ),
]


def test_a_result_packet_of_another_size_than_its_layout_is_passed_on_whole() -> None:
    # ReflectorPosResultT (type 7) with a body of 4 bytes, not 28: the framing holds
    packet = bytes.fromhex("0c000000 07000000 00000000")
    assert decode_reply(packet) == (UnhandledPacket(7, bytes(4)), 12)


@pytest.mark.parametrize(("message", "hex_bytes"), GOLDEN_REPLIES)
def test_reply_encodes_to_golden_bytes(message: ReplyMessage, hex_bytes: str) -> None:
    assert encode_reply(message) == bytes.fromhex(hex_bytes)


@pytest.mark.parametrize(("message", "hex_bytes"), GOLDEN_REPLIES)
def test_golden_reply_bytes_decode_to_message(message: ReplyMessage, hex_bytes: str) -> None:
    packet = bytes.fromhex(hex_bytes)
    assert decode_reply(packet) == (message, len(packet))


# --- golden continuous 6DoF packet, built from the documented offsets ---------------------

HEADER_SIZE = 68
RECORD_SIZE = 212
HEADER_INT_OFFSETS = {
    "status": 8,
    "lNumberOfResults": 12,
    "measMode": 16,
    "bIsTryMode": 20,
    "iInternalProbeId": 24,
    "iFieldNumber": 28,
    "tipStatus": 32,
    "iInternalTipAdapterId": 36,
    "iTipAdapterInterface": 40,
}
HEADER_DOUBLE_OFFSETS = {"dTemperature": 44, "dPressure": 52, "dHumidity": 60}
RECORD_INT_OFFSETS = {"status": 0, "triggerStatus": 4, "lRotationStatus": 8, "lTime1": 12}
RECORD_INT_OFFSETS["lTime2"] = 16
RECORD_DOUBLE_OFFSETS = {
    "dPosition1": 20,
    "dPosition2": 28,
    "dPosition3": 36,
    "dStdDevPosition1": 44,
    "dStdDevPosition2": 52,
    "dStdDevPosition3": 60,
    "dStdDevPositionTotal": 68,
    "dCovarPosition12": 76,
    "dCovarPosition13": 84,
    "dCovarPosition23": 92,
    "dQuaternion0": 100,
    "dQuaternion1": 108,
    "dQuaternion2": 116,
    "dQuaternion3": 124,
    "dRotationAngleX": 132,
    "dRotationAngleY": 140,
    "dRotationAngleZ": 148,
    "dStdDevRotationAngleX": 156,
    "dStdDevRotationAngleY": 164,
    "dStdDevRotationAngleZ": 172,
    "dStdDevRotationAngleTotal": 180,
    "dCovarRotationAngleXY": 188,
    "dCovarRotationAngleXZ": 196,
    "dCovarRotationAngleYZ": 204,
}

HEADER_INTS = {
    "status": 0,
    "lNumberOfResults": 2,
    "measMode": 7,
    "bIsTryMode": 0,
    "iInternalProbeId": 3,
    "iFieldNumber": 1,
    "tipStatus": 0,
    "iInternalTipAdapterId": 12,
    "iTipAdapterInterface": 2,
}
HEADER_DOUBLES = {"dTemperature": 21.5, "dPressure": 1013.25, "dHumidity": 45.0}


def record_ints(k: int) -> dict[str, int]:
    return {
        "status": k,
        "triggerStatus": 1 - k,
        "lRotationStatus": 0x5 if k else 0x1,
        "lTime1": 1000 + k,
        "lTime2": 250_000 * (k + 1),
    }


def record_doubles(k: int) -> dict[str, float]:
    # Every double distinct, so a swapped field cannot go unnoticed.
    return {name: 100.0 * (k + 1) + j + 0.25 for j, name in enumerate(RECORD_DOUBLE_OFFSETS)}


def golden_continuous_packet() -> bytes:
    packet = bytearray(HEADER_SIZE + 2 * RECORD_SIZE)
    packet[0:4] = i32(len(packet))
    packet[4:8] = i32(5)  # ES_DT_ContinuousProbeMeasResult
    for name, offset in HEADER_INT_OFFSETS.items():
        packet[offset : offset + 4] = i32(HEADER_INTS[name])
    for name, offset in HEADER_DOUBLE_OFFSETS.items():
        packet[offset : offset + 8] = f64(HEADER_DOUBLES[name])
    for k in range(2):
        base = HEADER_SIZE + k * RECORD_SIZE
        for name, offset in RECORD_INT_OFFSETS.items():
            packet[base + offset : base + offset + 4] = i32(record_ints(k)[name])
        for name, offset in RECORD_DOUBLE_OFFSETS.items():
            packet[base + offset : base + offset + 8] = f64(record_doubles(k)[name])
    return bytes(packet)


def test_golden_continuous_packet_has_the_documented_size() -> None:
    # lPacketSize = 68 + 212 N, N = 2
    assert len(golden_continuous_packet()) == 492


def test_golden_continuous_packet_decodes_every_field_from_its_offset() -> None:
    packet = golden_continuous_packet()
    message, consumed = decode_reply(packet)
    assert consumed == len(packet)
    assert isinstance(message, ContinuousProbeResult)
    assert message.status == HEADER_INTS["status"]
    assert message.measurement_mode == HEADER_INTS["measMode"]
    assert message.is_try_mode is False
    assert message.internal_probe_id == HEADER_INTS["iInternalProbeId"]
    assert message.field_number == HEADER_INTS["iFieldNumber"]
    assert message.tip_status == HEADER_INTS["tipStatus"]
    assert message.internal_tip_adapter_id == HEADER_INTS["iInternalTipAdapterId"]
    assert message.tip_adapter_interface == HEADER_INTS["iTipAdapterInterface"]
    assert message.temperature == HEADER_DOUBLES["dTemperature"]
    assert message.pressure == HEADER_DOUBLES["dPressure"]
    assert message.humidity == HEADER_DOUBLES["dHumidity"]
    assert len(message.values) == 2
    for k, value in enumerate(message.values):
        ints, d = record_ints(k), record_doubles(k)
        assert value.status == ints["status"]
        assert value.trigger_status == ints["triggerStatus"]
        assert value.rotation_status == ints["lRotationStatus"]
        assert value.time_s == ints["lTime1"]
        assert value.time_us == ints["lTime2"]
        assert value.position == (d["dPosition1"], d["dPosition2"], d["dPosition3"])
        assert value.position_std_dev == (
            d["dStdDevPosition1"],
            d["dStdDevPosition2"],
            d["dStdDevPosition3"],
        )
        assert value.position_std_dev_total == d["dStdDevPositionTotal"]
        assert value.position_covariance == (
            d["dCovarPosition12"],
            d["dCovarPosition13"],
            d["dCovarPosition23"],
        )
        assert value.quaternion_wxyz == (
            d["dQuaternion0"],
            d["dQuaternion1"],
            d["dQuaternion2"],
            d["dQuaternion3"],
        )
        assert value.rotation_angles == (
            d["dRotationAngleX"],
            d["dRotationAngleY"],
            d["dRotationAngleZ"],
        )
        assert value.rotation_angle_std_dev == (
            d["dStdDevRotationAngleX"],
            d["dStdDevRotationAngleY"],
            d["dStdDevRotationAngleZ"],
        )
        assert value.rotation_angle_std_dev_total == d["dStdDevRotationAngleTotal"]
        assert value.rotation_angle_covariance == (
            d["dCovarRotationAngleXY"],
            d["dCovarRotationAngleXZ"],
            d["dCovarRotationAngleYZ"],
        )


def test_decoded_golden_continuous_packet_encodes_back_to_the_same_bytes() -> None:
    packet = golden_continuous_packet()
    message, _ = decode_reply(packet)
    assert message is not None
    assert encode_reply(message) == packet


def test_continuous_packet_without_records_is_its_header_alone() -> None:
    packet = bytearray(golden_continuous_packet()[:HEADER_SIZE])
    packet[0:4] = i32(HEADER_SIZE)
    packet[12:16] = i32(0)
    message, consumed = decode_reply(bytes(packet))
    assert consumed == HEADER_SIZE
    assert isinstance(message, ContinuousProbeResult)
    assert message.values == ()


# --- rotation status bit field ------------------------------------------------------------


def test_rotation_status_golden_bits() -> None:
    # bit 0 Status6D, bit 2 NotEnoughLED, bits 8..10 RotStatLeftRight = 5,
    # bits 11..13 RotStatUpDown = 3, bits 14..15 GoodGauge = 2, bit 16 Face2.
    raw = 0x0001_9D05
    status = decode_rotation_status(raw)
    assert status == RotationStatus(
        status_6d_valid=True,
        not_enough_leds=True,
        left_right=5,
        up_down=3,
        good_gauge=2,
        face_2=True,
    )
    assert encode_rotation_status(status) == raw


@pytest.mark.parametrize(
    ("flag", "bit"),
    [
        ("status_6d_valid", 0),
        ("error_6d", 1),
        ("not_enough_leds", 2),
        ("rms_too_high", 3),
        ("angle_out_of_range", 4),
        ("frozen_6d_values", 5),
        ("distance_out_of_range", 6),
        ("face_2", 16),
    ],
)
def test_each_rotation_flag_sits_on_its_own_bit(flag: str, bit: int) -> None:
    status = decode_rotation_status(1 << bit)
    set_flags = [name for name in RotationStatus.__dataclass_fields__ if getattr(status, name)]
    assert set_flags == [flag]


def test_reserved_bits_do_not_disturb_the_flags() -> None:
    # Reserved2 (bits 17..31) set, as a signed 32-bit long would read: only bits 0 and 2 count.
    raw = int.from_bytes(bytes.fromhex("050000fe"), "little", signed=True)
    assert raw < 0
    assert decode_rotation_status(raw) == RotationStatus(status_6d_valid=True, not_enough_leds=True)


def test_pose_is_usable_only_with_valid_status_and_no_fault_flag() -> None:
    assert RotationStatus(status_6d_valid=True, good_gauge=3).pose_usable
    assert not RotationStatus(status_6d_valid=False).pose_usable
    assert not RotationStatus(status_6d_valid=True, not_enough_leds=True).pose_usable
    assert not RotationStatus(status_6d_valid=True, frozen_6d_values=True).pose_usable


def test_record_exposes_its_rotation_flags_and_timestamp() -> None:
    message, _ = decode_reply(golden_continuous_packet())
    assert isinstance(message, ContinuousProbeResult)
    second = message.values[1]
    assert second.rotation_flags.not_enough_leds
    assert not second.rotation_flags.pose_usable
    assert second.timestamp_s == pytest.approx(1001.5)  # lTime1 1001, lTime2 500000


@given(
    st.builds(
        RotationStatus,
        *[st.booleans()] * 7,
        st.integers(0, 7),
        st.integers(0, 7),
        st.integers(0, 3),
        st.booleans(),
    )
)
@PROPERTY
def test_rotation_status_round_trips(status: RotationStatus) -> None:
    assert decode_rotation_status(encode_rotation_status(status)) == status


def test_rotation_status_field_out_of_width_is_rejected() -> None:
    with pytest.raises(EmsconCodecError, match="left_right"):
        encode_rotation_status(RotationStatus(left_right=8))


# --- hypothesis round trips ---------------------------------------------------------------

int32 = st.integers(-(2**31), 2**31 - 1)
real = st.floats(allow_nan=False)
triple = st.tuples(real, real, real)
MODELLED_COMMAND_CODES = {5, 24, 30, 49, 52}
MODELLED_DATA_TYPES = set(range(12))

commands = st.one_of(
    st.builds(SetUnits, int32, int32, int32, int32, int32),
    st.builds(SetMeasurementMode, int32),
    st.builds(SetContinuousTimeModeParams, int32, int32, st.booleans(), int32),
    st.just(StartMeasurement()),
    st.just(StopMeasurement()),
    st.builds(
        OtherCommand,
        int32.filter(lambda code: code not in MODELLED_COMMAND_CODES),
        st.binary(max_size=40),
    ),
)

probe_values = st.builds(
    ProbeMeasValue,
    int32,
    int32,
    int32,
    int32,
    int32,
    triple,
    triple,
    real,
    triple,
    st.tuples(real, real, real, real),
    triple,
    triple,
    real,
    triple,
)

replies = st.one_of(
    st.builds(CommandAnswer, int32, int32, st.binary(max_size=40)),
    st.builds(ErrorResponse, int32, int32),
    st.builds(SystemStatusChange, int32),
    st.builds(
        ContinuousProbeResult,
        int32,
        int32,
        st.booleans(),
        int32,
        int32,
        int32,
        int32,
        int32,
        real,
        real,
        real,
        st.lists(probe_values, max_size=4).map(tuple),
    ),
    st.builds(
        UnhandledPacket,
        int32.filter(lambda t: t not in MODELLED_DATA_TYPES),
        st.binary(max_size=60),
    ),
)


@given(commands)
@PROPERTY
def test_command_round_trips(message: CommandMessage) -> None:
    packet = encode_command(message)
    assert int.from_bytes(packet[0:4], "little") == len(packet)
    assert decode_command(packet) == (message, len(packet))


@given(replies)
@PROPERTY
def test_reply_round_trips(message: ReplyMessage) -> None:
    packet = encode_reply(message)
    assert int.from_bytes(packet[0:4], "little") == len(packet)
    assert decode_reply(packet) == (message, len(packet))


@given(replies, st.data())
@PROPERTY
def test_every_strict_prefix_of_a_reply_is_incomplete(
    message: ReplyMessage, data: st.DataObject
) -> None:
    packet = encode_reply(message)
    cut = data.draw(st.integers(0, len(packet) - 1))
    assert decode_reply(packet[:cut]) == (None, 0)


@given(commands, st.data())
@PROPERTY
def test_every_strict_prefix_of_a_command_is_incomplete(
    message: CommandMessage, data: st.DataObject
) -> None:
    packet = encode_command(message)
    cut = data.draw(st.integers(0, len(packet) - 1))
    assert decode_command(packet[:cut]) == (None, 0)


# --- garbage and truncation never raise anything but the codec error ----------------------


def decode_both_ways(packet: bytes) -> None:
    for decode in (decode_reply, decode_command):
        try:
            message, consumed = decode(packet)
        except EmsconCodecError:
            continue
        if message is None:
            assert consumed == 0
        else:
            assert 8 <= consumed <= len(packet)


@given(st.binary(max_size=600))
@PROPERTY
def test_random_bytes_raise_only_the_codec_error(packet: bytes) -> None:
    decode_both_ways(packet)


@given(st.integers(0, 11), st.binary(max_size=600))
@PROPERTY
def test_random_bodies_behind_a_consistent_header_raise_only_the_codec_error(
    packet_type: int, body: bytes
) -> None:
    decode_both_ways(i32(8 + len(body)) + i32(packet_type) + body)


@given(replies, st.data())
@PROPERTY
def test_packets_truncated_with_a_matching_size_raise_only_the_codec_error(
    message: ReplyMessage, data: st.DataObject
) -> None:
    packet = encode_reply(message)
    cut = data.draw(st.integers(8, len(packet)))
    decode_both_ways(i32(cut) + packet[4:cut])


@pytest.mark.parametrize("size", [-1, 0, 7, MAX_PACKET_SIZE + 1, -(2**31)])
def test_absurd_packet_size_is_an_error_as_soon_as_the_header_is_in(size: int) -> None:
    header = i32(size) + i32(0)
    with pytest.raises(EmsconCodecError, match="lPacketSize"):
        decode_reply(header)
    with pytest.raises(EmsconCodecError, match="lPacketSize"):
        decode_command(header)


def test_largest_accepted_size_waits_for_more_bytes() -> None:
    assert decode_reply(i32(MAX_PACKET_SIZE) + i32(5)) == (None, 0)


@pytest.mark.parametrize(
    "hex_bytes",
    [
        "0c000000 01000000 31000000",  # ErrorResponseT without its status
        "14000000 01000000 31000000 27000000 00000000",  # ErrorResponseT too long
        "10000000 08000000 63000000 00000000",  # SystemStatusChangeT too long
        "0c000000 00000000 31000000",  # a reply of type Command needs a status
    ],
)
def test_reply_of_wrong_length_is_an_error(hex_bytes: str) -> None:
    with pytest.raises(EmsconCodecError):
        decode_reply(bytes.fromhex(hex_bytes))


@pytest.mark.parametrize(
    "hex_bytes",
    [
        "1c000000 00000000 05000000 01000000 01000000 00000000 00000000",  # SetUnits short
        "10000000 00000000 31000000 00000000",  # StartMeasurement with a parameter
        "08000000 00000000",  # no command code
        "10000000 01000000 31000000 27000000",  # an error packet is not a command
    ],
)
def test_command_of_wrong_length_or_type_is_an_error(hex_bytes: str) -> None:
    with pytest.raises(EmsconCodecError):
        decode_command(bytes.fromhex(hex_bytes))


@pytest.mark.parametrize("count", [-1, 1, 3])
def test_continuous_packet_whose_count_disagrees_with_its_size_is_an_error(count: int) -> None:
    packet = bytearray(golden_continuous_packet())  # 2 records
    packet[12:16] = i32(count)
    with pytest.raises(EmsconCodecError, match="lNumberOfResults"):
        decode_reply(bytes(packet))


# --- the stream decoder over split TCP reads ----------------------------------------------

STREAM: list[ReplyMessage] = [message for message, _ in GOLDEN_REPLIES]


def stream_bytes() -> bytes:
    parts = [bytes.fromhex(hex_bytes) for _, hex_bytes in GOLDEN_REPLIES]
    parts.insert(2, golden_continuous_packet())
    return b"".join(parts)


def expected_stream() -> list[ReplyMessage]:
    message, _ = decode_reply(golden_continuous_packet())
    assert message is not None
    return [*STREAM[:2], message, *STREAM[2:]]


def feed(chunks: list[bytes]) -> list[ReplyMessage]:
    buffer = bytearray()
    received: list[ReplyMessage] = []
    for chunk in chunks:
        buffer += chunk
        while True:
            message, consumed = decode_reply(buffer)
            if message is None:
                break
            received.append(message)
            del buffer[:consumed]
    assert not buffer
    return received


def test_stream_split_at_every_byte_boundary_yields_every_packet() -> None:
    data = stream_bytes()
    expected = expected_stream()
    for split in range(len(data) + 1):
        assert feed([data[:split], data[split:]]) == expected


def test_stream_fed_one_byte_at_a_time_yields_every_packet() -> None:
    data = stream_bytes()
    assert feed([data[i : i + 1] for i in range(len(data))]) == expected_stream()


def test_decoder_accepts_a_memoryview_and_consumes_one_packet_only() -> None:
    data = stream_bytes()
    message, consumed = decode_reply(memoryview(data))
    assert (message, consumed) == (STREAM[0], 16)


# --- encoding errors ----------------------------------------------------------------------


def a_probe_value(**changes: object) -> ProbeMeasValue:
    fields: dict[str, object] = {
        "status": 0,
        "trigger_status": 0,
        "rotation_status": 1,
        "time_s": 0,
        "time_us": 0,
        "position": (1234.5, -10.0, 0.25),
        "position_std_dev": (0.0, 0.0, 0.0),
        "position_std_dev_total": 0.0,
        "position_covariance": (0.0, 0.0, 0.0),
        "quaternion_wxyz": (1.0, 0.0, 0.0, 0.0),
        "rotation_angles": (0.0, 0.0, 0.0),
        "rotation_angle_std_dev": (0.0, 0.0, 0.0),
        "rotation_angle_std_dev_total": 0.0,
        "rotation_angle_covariance": (0.0, 0.0, 0.0),
    }
    fields.update(changes)
    return ProbeMeasValue(**fields)  # type: ignore[arg-type]


def a_continuous_result(values: tuple[ProbeMeasValue, ...]) -> ContinuousProbeResult:
    return ContinuousProbeResult(0, 7, False, 1, 1, 0, 0, 0, 20.0, 1013.0, 50.0, values)


def test_value_that_does_not_fit_int32_is_a_codec_error() -> None:
    with pytest.raises(EmsconCodecError, match="cannot encode"):
        encode_command(SetMeasurementMode(2**31))
    with pytest.raises(EmsconCodecError, match="cannot encode"):
        encode_reply(SystemStatusChange(-(2**31) - 1))


def test_tuple_of_the_wrong_length_is_a_codec_error() -> None:
    value = a_probe_value(quaternion_wxyz=(1.0, 0.0, 0.0))
    with pytest.raises(EmsconCodecError, match="quaternion_wxyz needs 4"):
        encode_reply(a_continuous_result((value,)))


def test_generic_messages_refuse_the_codes_that_have_their_own_class() -> None:
    with pytest.raises(EmsconCodecError, match="own message class"):
        encode_command(OtherCommand(49))
    with pytest.raises(EmsconCodecError, match="own message class"):
        encode_reply(UnhandledPacket(5, b""))


def test_codec_error_belongs_to_the_package_tree_and_is_a_value_error() -> None:
    assert issubclass(EmsconCodecError, FtBridgeError)
    assert issubclass(EmsconCodecError, ValueError)


# --- units --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("unit", "metres"),
    [
        (LengthUnit.METRE, 1.0),
        (LengthUnit.MILLIMETRE, 1e-3),
        (LengthUnit.MICRON, 1e-6),
        (LengthUnit.FOOT, 0.3048),
        (LengthUnit.YARD, 0.9144),
        (LengthUnit.INCH, 0.0254),
    ],
)
def test_length_scale_to_metres(unit: LengthUnit, metres: float) -> None:
    assert length_scale_to_metres(unit) == pytest.approx(metres, rel=1e-15)


def test_angle_scale_makes_half_a_turn_pi_radians_in_every_unit() -> None:
    half_turn = {AngleUnit.RADIAN: math.pi, AngleUnit.DEGREE: 180.0, AngleUnit.GON: 200.0}
    for unit, amount in half_turn.items():
        assert amount * angle_scale_to_radians(unit) == pytest.approx(math.pi, rel=1e-15)


def test_position_in_metres_scales_millimetres() -> None:
    value = a_probe_value()
    assert position_in_metres(value, LengthUnit.MILLIMETRE) == pytest.approx(
        (1.2345, -0.010, 0.00025), rel=1e-12
    )
    assert value.position == (1234.5, -10.0, 0.25)  # the record itself keeps tracker units


@pytest.mark.parametrize("unit", [-1, 6, 99])
def test_unknown_units_are_rejected(unit: int) -> None:
    with pytest.raises(ValueError, match="unknown emScon length unit"):
        length_scale_to_metres(unit)
    with pytest.raises(ValueError, match="unknown emScon angle unit"):
        angle_scale_to_radians(unit)
