"""The emulated tracker's command model: every command answered with its full layout, the
settings and their effects, initialisation, stationary and continuous 3D measurement.

The state machine (:class:`TrackerSession`) is driven directly with packets decoded by the
codec from bytes, at explicit times: no sockets and no sleeping. The layouts themselves are
checked against CESAPI's independent packet classes in test_emscon_clients.py.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.drivers.emscon_codec import (
    CommandAnswer,
    CommandMessage,
    DataType,
    ErrorResponse,
    MeasMode,
    MeasurementResult,
    OtherCommand,
    PressureUnit,
    ReplyMessage,
    ResultStatus,
    RotationStatus,
    SetContinuousTimeModeParams,
    SetMeasurementMode,
    SetUnits,
    StartMeasurement,
    SystemStatusChange,
    SystemStatusChangeCode,
    TemperatureUnit,
    answer_fields,
    decode_command,
    decode_reply,
    encode_reply,
)
from ftbridge.drivers.emscon_commands import COMMANDS, Value
from ftbridge.sim_devices.emscon_emulator import (
    ROTATION_NOT_ENOUGH_LEDS,
    ROTATION_OK,
    EmsconEmulatorConfig,
    TrackerSession,
)

FloatArray = NDArray[np.float64]
POSITION_M = (1.25, -0.5, 2.0)

#: The commands of the header the emulator answers with ES_RS_NotImplemented (docs/emscon.md
#: lists them as answered generically).
GENERIC = {
    22, 23, 65, 68, 69, 70, 71, 74, 75, 76, 77, 78, 79, 82, 85, 86, 87, 88, 89, 90, 94,
    99, 100, 107, 108, 109, 110, 111, 112, 113, 114, 117, 118, 123, 127, 128, 129, 131,
    132, 135, 136, 138, 139, 140,
}  # fmt: skip


class Source:
    """A reflector at a fixed position; ``beam`` and ``rotation`` can be changed."""

    def __init__(self) -> None:
        self.beam = True
        self.rotation: RotationStatus = ROTATION_OK

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        pose = np.eye(4)
        pose[:3, 3] = POSITION_M
        return (pose if self.beam else None), self.rotation


def session(*, initialized: bool = True) -> tuple[TrackerSession, Source]:
    source = Source()
    return TrackerSession(EmsconEmulatorConfig(initialized=initialized), source), source


def command_bytes(code: int, parameters: bytes) -> CommandMessage:
    """The command as the codec decodes it from the wire."""
    packet = struct.pack("<iii", 12 + len(parameters), 0, code) + parameters
    message, used = decode_command(packet)
    assert message is not None
    assert used == len(packet)
    return message


def send(
    tracker: TrackerSession,
    code: int,
    values: Mapping[str, Value] | None = None,
    now_s: float = 0.0,
) -> list[ReplyMessage]:
    """Command ``code`` with its parameters packed by the layout table."""
    return tracker.handle(command_bytes(code, COMMANDS[code].parameters.pack(values)), now_s)


def answer(replies: list[ReplyMessage], code: int) -> CommandAnswer:
    answers = [r for r in replies if isinstance(r, CommandAnswer) and r.command == code]
    assert len(answers) >= 1
    return answers[0]


def fields(replies: list[ReplyMessage], code: int) -> dict[str, Value]:
    reply = answer(replies, code)
    assert reply.status == ResultStatus.ALL_OK
    values = answer_fields(reply)
    assert values is not None
    return values


def test_every_command_of_the_header_is_answered_with_its_full_answer_layout() -> None:
    tracker, _ = session()
    generic = set()
    for code, spec in COMMANDS.items():
        replies = send(tracker, code)
        reply = answer(replies, code)
        packet = encode_reply(reply)
        assert len(packet) == spec.answer_size, spec.name
        assert decode_reply(packet) == (reply, len(packet))
        if reply.status == ResultStatus.NOT_IMPLEMENTED:
            generic.add(code)
        send(tracker, 52)  # ES_C_StopMeasurement: a started measurement ends
    assert generic == GENERIC
    assert tracker.unknown_commands == 0


def test_a_command_outside_the_enum_gets_a_bare_answer_and_a_wrong_size_is_refused() -> None:
    tracker, _ = session()
    assert tracker.handle(OtherCommand(141), 0.0) == [
        CommandAnswer(141, ResultStatus.NOT_IMPLEMENTED)
    ]
    reply = answer(tracker.handle(OtherCommand(6, b"\0" * 4), 0.0), 6)
    assert reply.status == ResultStatus.WRONG_PARAMETER
    assert len(reply.payload) == COMMANDS[6].answer.size


def test_an_uninitialized_tracker_neither_measures_nor_moves_until_initialized() -> None:
    tracker, _ = session(initialized=False)
    assert fields(send(tracker, 1), 1)["trackerProcessorStatus"] == 4  # ES_TPS_CompensationSet
    assert fields(send(tracker, 2), 2)["trackerStatus"] == 0  # ES_TS_NotReady
    for code in (49, 54, 58, 53):  # start, bird bath, point laser, change face
        status = answer(send(tracker, code), code).status
        assert status == ResultStatus.TRACKER_NOT_INITIALIZED
    replies = send(tracker, 7)
    assert answer(replies, 7).status == ResultStatus.ALL_OK
    assert SystemStatusChange(SystemStatusChangeCode.INITIALIZATION_STATUS_CHANGED) in replies
    system = fields(send(tracker, 1), 1)
    assert (system["trackerProcessorStatus"], system["lastResultStatus"]) == (5, 0)
    assert answer(send(tracker, 54), 54).status == ResultStatus.ALL_OK


def test_a_stationary_measurement_follows_its_measuring_time_in_the_units_set() -> None:
    tracker, source = session()
    tracker.handle(SetUnits(length_unit=1), 0.0)  # mm
    send(tracker, 28, {"lMeasTime": 200})
    assert answer(send(tracker, 62), 62).status == ResultStatus.NO_LAST_MEASURED_POINT
    assert answer(tracker.handle(StartMeasurement(), 10.0), 49).status == ResultStatus.ALL_OK
    assert tracker.next_due_s() == pytest.approx(10.2)
    assert tracker.due(10.19) == []
    [result] = tracker.due(10.2)
    assert isinstance(result, MeasurementResult)
    assert result.packet_type == DataType.SINGLE_MEAS_RESULT
    values = [float(result.fields[f"dVal{k}"]) for k in (1, 2, 3)]
    np.testing.assert_allclose(values, [1250.0, -500.0, 2000.0], rtol=1e-15)
    assert not tracker.measuring
    assert answer(send(tracker, 62), 62).status == ResultStatus.ALL_OK

    send(tracker, 80, {"stationaryMeasurements": 1})  # ES_SM_Extended
    tracker.handle(StartMeasurement(), 20.0)
    [extended] = tracker.due(20.2)
    assert isinstance(extended, MeasurementResult)
    assert extended.packet_type == DataType.SINGLE_MEAS_RESULT_2

    source.beam = False
    status = answer(tracker.handle(StartMeasurement(), 30.0), 49).status
    assert status == ResultStatus.MEASUREMENT_STATUS_NOT_READY
    source.beam = True
    tracker.handle(StartMeasurement(), 40.0)
    source.beam = False  # lost while measuring
    assert tracker.due(40.2) == [ErrorResponse(49, ResultStatus.NO_STATIONARY_RESULT)]


def test_continuous_3d_sends_reflector_positions_as_multi_measurement_packets() -> None:
    tracker = TrackerSession(EmsconEmulatorConfig(results_per_packet=3), Source())
    tracker.handle(SetMeasurementMode(MeasMode.CONTINUOUS_TIME), 0.0)
    tracker.handle(SetContinuousTimeModeParams(2, 3), 0.0)
    tracker.handle(StartMeasurement(), 1.0)
    replies = tracker.due(1.006)
    result = replies[0]
    assert isinstance(result, MeasurementResult)
    assert (result.packet_type, result.fields["lNumberOfResults"]) == (3, 3)
    assert [r["lTime2"] for r in result.records] == [2000, 4000, 6000]
    assert [r["dVal3"] for r in result.records] == [2.0, 2.0, 2.0]
    assert decode_reply(encode_reply(result))[0] == result
    assert replies[-1] == SystemStatusChange(SystemStatusChangeCode.MEASUREMENT_COUNT_REACHED)


def test_the_environment_is_reported_in_the_units_set() -> None:
    tracker, _ = session()
    unit = SetUnits(temperature_unit=TemperatureUnit.FAHRENHEIT, pressure_unit=PressureUnit.PSI)
    assert answer(tracker.handle(unit, 0.0), 5).status == ResultStatus.ALL_OK
    env = fields(send(tracker, 21), 21)
    assert env["dTemperature"] == pytest.approx(68.0)  # 20 C
    assert env["dPressure"] == pytest.approx(14.69595, rel=1e-6)  # 1013.25 hPa
    send(tracker, 20, {"dTemperature": 77.0, "dPressure": 14.5, "dHumidity": 50.0})
    tracker.handle(SetUnits(), 0.0)
    env = fields(send(tracker, 21), 21)
    assert env["dTemperature"] == pytest.approx(25.0)
    assert env["dPressure"] == pytest.approx(999.7398, rel=1e-6)  # 14.5 psi in mbar
    send(tracker, 134)  # ES_C_RestoreStartupConditions
    assert fields(send(tracker, 21), 21)["dTemperature"] == pytest.approx(20.0)


def test_settings_that_would_change_the_results_are_refused_not_ignored() -> None:
    tracker, source = session()
    for name in ("bApplyTransformationParams", "bTryMeasurementMode"):
        status = answer(send(tracker, 47, {name: 1}), 47).status
        assert status == ResultStatus.NOT_IMPLEMENTED
    assert answer(send(tracker, 26, {"coordSysType": 4}), 26).status == 2  # ES_CS_CCW
    assert answer(send(tracker, 40, {"iInternalReflectorId": 9}), 40).status == 4
    # switching unsolicited messages off silences the beam-break error packet
    assert answer(send(tracker, 47, {}), 47).status == ResultStatus.ALL_OK
    tracker.handle(SetMeasurementMode(MeasMode.SIX_D_CONTINUOUS_TIME), 0.0)
    tracker.handle(SetContinuousTimeModeParams(2), 0.0)
    tracker.handle(StartMeasurement(), 0.0)
    source.beam = False
    replies = tracker.due(0.01)
    assert not any(isinstance(r, ErrorResponse) for r in replies)
    assert SystemStatusChange(SystemStatusChangeCode.MEAS_STATUS_NOT_READY) in replies


def test_the_tracker_status_says_when_the_6d_pose_is_invalid() -> None:
    tracker, source = session()
    tracker.handle(SetMeasurementMode(MeasMode.SIX_D_CONTINUOUS_TIME), 0.0)
    assert fields(send(tracker, 2), 2)["trackerStatus"] == 2  # ES_TS_Ready
    source.rotation = ROTATION_NOT_ENOUGH_LEDS
    assert fields(send(tracker, 2), 2)["trackerStatus"] == 3  # ES_TS_6DStatusInvalid
    source.beam = False
    info = fields(send(tracker, 122), 122)["lMeasurementStatusInfo"]
    assert isinstance(info, int)
    assert not info & 2048  # ES_MSI_ReflectorFound


def test_change_face_forbids_6d_measurement_in_face_2() -> None:
    tracker, _ = session()
    replies = send(tracker, 53)
    assert SystemStatusChange(SystemStatusChangeCode.IS_FACE_2) in replies
    assert fields(send(tracker, 98), 98)["trackerFace"] == 2
    tracker.handle(SetMeasurementMode(MeasMode.SIX_D_STATIONARY), 0.0)
    status = answer(tracker.handle(StartMeasurement(), 0.0), 49).status
    assert status == ResultStatus.SIX_D_MEASUREMENT_FACE_2_NOT_ALLOWED


@given(st.sampled_from(sorted(COMMANDS)), st.data())
@settings(derandomize=True, max_examples=300, deadline=None)
def test_any_parameters_of_any_command_are_answered_and_encodable(
    code: int, data: st.DataObject
) -> None:
    tracker, _ = session()
    raw = data.draw(
        st.binary(min_size=COMMANDS[code].parameters.size, max_size=COMMANDS[code].parameters.size)
    )
    replies = tracker.handle(command_bytes(code, raw), 0.0)
    packets = [encode_reply(reply) for reply in replies]
    assert len(encode_reply(answer(replies, code))) == COMMANDS[code].answer_size
    for packet in packets:
        decoded, used = decode_reply(packet)
        assert decoded is not None
        assert (encode_reply(decoded), used) == (packet, len(packet))
    replies = tracker.due(5.0)  # a measurement started with these parameters
    for reply in replies:
        encode_reply(reply)


def test_a_setting_out_of_its_range_is_refused() -> None:
    tracker, _ = session()
    nan = float("nan")
    for values, status in (
        ({"dTemperature": nan, "dPressure": 1000.0, "dHumidity": 50.0}, 4),
        ({"dTemperature": 20.0, "dPressure": nan, "dHumidity": 50.0}, 5),
        ({"dTemperature": 20.0, "dPressure": 1000.0, "dHumidity": 101.0}, 6),
    ):
        assert answer(send(tracker, 20, values), 20).status == status
    assert fields(send(tracker, 21), 21)["dPressure"] == 1013.25
    assert answer(send(tracker, 28, {"lMeasTime": -1}), 28).status == 4
