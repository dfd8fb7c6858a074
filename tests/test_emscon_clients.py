"""emScon against code that others wrote: the pip package ``CESAPI`` (1.1.3, an AT4xx TPI
client by Peter G. Lane) run unchanged against the emulated tracker, and the driver against
a tracker side built from CESAPI's own packet classes.

CESAPI knows only the AT4xx part of the protocol: its ``PacketFactory`` has no class for the
continuous 6DoF packet (data type 5), so its receive thread cannot take one, nor the
command ``ES_C_SetContinuousTimeModeParams``. The continuous 6DoF test therefore sets the
session up with CESAPI's ``CommandSync`` and reads the records on a socket of its own,
decoding them with a layout written here from ``ES_C_API_Def.h`` (TPI 3.6), not with the
project's codec. Everything runs on 127.0.0.1 with OS-chosen ports.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack
from typing import Any

import CESAPI.packet as cesapi_packet  # type: ignore[import-untyped]
import numpy as np
import pytest
from CESAPI.command import CommandSync  # type: ignore[import-untyped]
from CESAPI.connection import Connection  # type: ignore[import-untyped]
from CESAPI.packet import (
    ErrorResponseT,
    ES_AU_Degree,
    ES_C_StartMeasurement,
    ES_DT_Command,
    ES_LU_Millimeter,
    ES_MM_Stationary,
    ES_RS_AllOK,
    ES_TPS_Booted,
    ES_TPS_Initialized,
    GetSystemStatusRT,
    InitializeRT,
    NivelResultT,
    PacketFactory,
    ReflectorPosResultT,
    SetMeasurementModeRT,
    SetUnitsRT,
    SingleMeasResultT,
    StartMeasurementCT,
    StartMeasurementRT,
    StationaryModeDataT,
    StopMeasurementRT,
    SystemStatusChangeT,
    SystemUnitsDataT,
)
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError, DriverOptions
from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver, PoseStatus
from ftbridge.drivers.emscon_codec import RotationStatus
from ftbridge.drivers.emscon_commands import COMMANDS, RESULTS
from ftbridge.estimator.frames import exp_so3, make_transform, matrix_to_quat_wxyz
from ftbridge.sim_devices.cell import VirtualCell, WorldTracker
from ftbridge.sim_devices.emscon_emulator import ROTATION_OK, EmsconEmulator, EmsconEmulatorConfig
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"

#: The T-Mac's pose in the tracker frame (metres): R = Rz(0.3) Ry(-0.2) Rx(0.1).
ROTATION = (
    exp_so3(np.array([0.0, 0.0, 0.3]))
    @ exp_so3(np.array([0.0, -0.2, 0.0]))
    @ exp_so3(np.array([0.1, 0.0, 0.0]))
)
A_LT_T = make_transform(ROTATION, [1.25, -0.5, 2.0])

# --- ES_C_API_Def.h (TPI 3.6), written here from the header -----------------------------------
# ProbeContinuousResultT: ReturnDataT (lPacketSize, type, status), lNumberOfResults, measMode,
# bIsTryMode, iInternalProbeId, iFieldNumber, tipStatus, iInternalTipAdapterId,
# iTipAdapterInterface, dTemperature, dPressure, dHumidity; then ProbeMeasValueT records:
# status, triggerStatus, lRotationStatus, lTime1, lTime2, 24 doubles (position 3, std dev 3,
# total, covariances 3, quaternion 4, rotation angles 3, their std dev 3, total, covariances 3).
HEADER_6D = struct.Struct("<iiiiiiiiiiiddd")
RECORD_6D = struct.Struct("<iiiii24d")
DT_CONTINUOUS_PROBE = 5
ES_C_SET_CONTINUOUS_TIME_MODE_PARAMS = 30
ES_MM_6D_CONTINUOUS_TIME = 7


class FixedTMac:
    """A T-Mac that does not move."""

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        return A_LT_T, ROTATION_OK


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as resources:
        yield resources


def start_emulator(stack: ExitStack, **config: Any) -> EmsconEmulator:
    emulator = EmsconEmulator(FixedTMac(), EmsconEmulatorConfig(host=LOOPBACK, port=0, **config))
    return stack.enter_context(emulator)


def cesapi_connection(stack: ExitStack, emulator: EmsconEmulator) -> Any:
    """CESAPI's connection, as its users open it."""
    connection = Connection()
    connection.connect(host=LOOPBACK, port=emulator.address[1])
    stack.callback(connection.disconnect)
    return connection


def cesapi(stack: ExitStack, emulator: EmsconEmulator) -> Any:
    """CESAPI's synchronous command interface on a new connection."""
    return CommandSync(cesapi_connection(stack, emulator))


def raw_socket(stack: ExitStack, emulator: EmsconEmulator) -> socket.socket:
    sock = socket.create_connection(emulator.address, timeout=2.0)
    stack.callback(sock.close)
    return sock


def units(length: int = 0, angle: int = 0) -> Any:
    data = SystemUnitsDataT()
    data.lenUnitType = length
    data.angUnitType = angle
    return data


def test_cesapi_initializes_reads_units_and_system_status(stack: ExitStack) -> None:
    emulator = start_emulator(stack, initialized=False)
    command = cesapi(stack, emulator)

    before = command.GetSystemStatus()
    assert before.trackerProcessorStatus != ES_TPS_Initialized
    assert command.Initialize().packetInfo.status == ES_RS_AllOK
    status = command.GetSystemStatus()
    assert status.packetInfo.status == ES_RS_AllOK
    assert status.trackerProcessorStatus == ES_TPS_Initialized
    assert (status.esVersionNumber.iMajorVersionNumber, status.lTrackerSerialNumber) == (3, 1)

    got = command.GetUnits().unitsSettings
    assert (got.lenUnitType, got.angUnitType, got.tempUnitType) == (0, 0, 0)
    command.SetUnits(units(ES_LU_Millimeter, ES_AU_Degree))
    got = command.GetUnits().unitsSettings
    assert (got.lenUnitType, got.angUnitType, got.pressUnitType) == (ES_LU_Millimeter, 1, 0)
    assert emulator.session.initialized


def test_cesapi_reads_the_reflectors_and_the_settings_it_sets(stack: ExitStack) -> None:
    command = cesapi(stack, start_emulator(stack))
    command.SetUnits(units(ES_LU_Millimeter))
    reflector = command.GetReflectors()
    assert (reflector.iTotalReflectors, reflector.iInternalReflectorId) == (1, 1)
    assert reflector.dSurfaceOffset == pytest.approx(19.05)  # 0.75 in, in mm
    assert reflector.cReflectorName.decode("utf-16-le").rstrip("\0") == "RRR 1.5in"
    assert command.GetTrackerStatus().trackerStatus == 2  # ES_TS_Ready
    params = StationaryModeDataT()
    params.lMeasTime, params.bUseADM = 250, 0
    command.SetStationaryModeParams(params)
    assert command.GetStationaryModeParams().stationaryModeData.lMeasTime == 250
    assert command.GetMeasurementMode().measMode == ES_MM_Stationary
    # an unsupported mode is refused as a tracker refuses it (CESAPI raises on the status)
    with pytest.raises(Exception, match="failed with status 2"):
        command.SetMeasurementMode(9)  # ES_MM_6DGrid


def test_cesapi_takes_a_stationary_single_measurement_of_the_reflector(stack: ExitStack) -> None:
    emulator = start_emulator(stack, temperature_c=21.5)
    command = cesapi(stack, emulator)
    command.SetUnits(units(ES_LU_Millimeter))
    command.SetMeasurementMode(ES_MM_Stationary)
    params = StationaryModeDataT()
    params.lMeasTime = 50
    command.SetStationaryModeParams(params)

    result = command.StartMeasurement()
    assert isinstance(result, SingleMeasResultT)
    assert result.packetInfo.status == ES_RS_AllOK
    np.testing.assert_allclose(
        [result.dVal1, result.dVal2, result.dVal3], [1250.0, -500.0, 2000.0], rtol=1e-15
    )
    assert result.dStd1 == pytest.approx(0.01)  # 10 um, in mm
    assert (result.measMode, result.dTemperature) == (ES_MM_Stationary, 21.5)
    assert emulator.stats().results_sent == 1
    assert not emulator.measuring


# ProbeStationaryResultT: ReturnDataT, measMode, bIsTryMode, triggerStatus, lRotationStatus,
# iInternalProbeId, iFieldNumber, tipStatus, iInternalTipAdapterId, iTipAdapterInterface,
# then 41 doubles: position 3, std dev 3, total, covariances 3, a-priori std dev 3, total,
# covariances 3, quaternion 4, rotation angles 3, std dev 3, total, covariances 3, a-priori
# std dev 3, total, covariances 3, temperature, pressure, humidity.
PROBE_STATIONARY = struct.Struct("<iii9i41d")


def test_cesapi_sets_the_6d_stationary_mode_whose_result_decodes_from_the_header(
    stack: ExitStack,
) -> None:
    emulator = start_emulator(stack)
    connection = cesapi_connection(stack, emulator)
    CommandSync(connection).SetMeasurementMode(6)  # ES_MM_6DStationary
    # CESAPI has no class for ProbeStationaryResultT (data type 4): its factory fails on it
    with pytest.raises(AttributeError):
        PacketFactory().packet(struct.pack("<iii", 12, 4, 0))
    connection.disconnect()

    sock = raw_socket(stack, emulator)
    sock.sendall(StartMeasurementCT().pack())
    assert struct.unpack("<iiii", read_packet(sock)) == (16, 0, ES_C_StartMeasurement, 0)
    packet = read_packet(sock)
    fields = PROBE_STATIONARY.unpack(packet)
    assert fields[:5] == (PROBE_STATIONARY.size, 4, 0, 6, 0)  # size, type, status, mode, try
    assert fields[6] & 1  # lRotationStatus: Status6D valid
    d = fields[12:]
    np.testing.assert_allclose(d[0:3], [1.25, -0.5, 2.0], rtol=1e-15)
    np.testing.assert_allclose(d[17:21], matrix_to_quat_wxyz(ROTATION), atol=1e-15)
    np.testing.assert_allclose(d[21:24], [0.1, -0.2, 0.3], rtol=1e-12)  # fixed-axis X-Y-Z
    assert d[38:41] == (20.0, 1013.25, 45.0)


def read_exactly(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        assert chunk, "the emulator closed the connection"
        data += chunk
    return data


def read_packet(sock: socket.socket) -> bytes:
    head = read_exactly(sock, 8)
    size, _ = struct.unpack("<ii", head)
    return head + read_exactly(sock, size - 8)


def test_cesapi_sets_up_a_6d_continuous_measurement_whose_records_decode_from_the_header(
    stack: ExitStack,
) -> None:
    emulator = start_emulator(stack, results_per_packet=2)
    connection = cesapi_connection(stack, emulator)
    command = CommandSync(connection)
    command.Initialize()
    command.SetUnits(units())
    command.SetMeasurementMode(ES_MM_6D_CONTINUOUS_TIME)
    connection.disconnect()  # CESAPI's receive thread cannot take data type 5

    sock = raw_socket(stack, emulator)
    # ES_C_SetContinuousTimeModeParams (not in CESAPI): 10 ms, 6 points, no region
    sock.sendall(struct.pack("<iiiiiii", 28, ES_DT_Command, 30, 10, 6, 0, 0))
    assert struct.unpack("<iiii", read_packet(sock)) == (16, 0, 30, 0)
    read_packet(sock)  # ES_SSC_ContinuousTimeModeParamsChanged
    sock.sendall(StartMeasurementCT().pack())
    answer = StartMeasurementRT()
    answer.unpack(read_packet(sock))
    assert (answer.packetInfo.command, answer.packetInfo.status) == (ES_C_StartMeasurement, 0)

    records: list[tuple[Any, ...]] = []
    while len(records) < 6:
        packet = read_packet(sock)
        if struct.unpack_from("<ii", packet)[1] != DT_CONTINUOUS_PROBE:
            continue
        header = HEADER_6D.unpack_from(packet)
        size, _, status, count, mode = header[:5]
        assert (size, status, mode) == (HEADER_6D.size + count * RECORD_6D.size, 0, 7)
        body = packet[HEADER_6D.size :]
        assert HEADER_6D.pack(*header) + body == packet  # byte-identical when packed again
        records += list(RECORD_6D.iter_unpack(body))

    times_us = [r[3] * 1_000_000 + r[4] for r in records]
    assert np.all(np.diff(times_us) == 10_000)
    for record in records:
        d = record[5:]
        np.testing.assert_allclose(d[0:3], [1.25, -0.5, 2.0], rtol=1e-15)
        np.testing.assert_allclose(d[10:14], matrix_to_quat_wxyz(ROTATION), atol=1e-15)
        assert record[2] & 1  # lRotationStatus: Status6D valid


# --- the driver against a tracker side made of CESAPI's packet classes ---------------------


def _continuous_packet(t0_us: int, count: int, period_us: int) -> bytes:
    """A ProbeContinuousResultT of ``count`` records of the fixed pose, from the layout here."""
    records = b""
    quaternion = matrix_to_quat_wxyz(ROTATION)
    for k in range(count):
        t_us = t0_us + k * period_us
        doubles = [1.25, -0.5, 2.0, *[0.0] * 7, *quaternion, *[0.0] * 10]
        records += RECORD_6D.pack(0, 0, 1, t_us // 1_000_000, t_us % 1_000_000, *doubles)
    size = HEADER_6D.size + len(records)
    head = HEADER_6D.pack(
        size, DT_CONTINUOUS_PROBE, 0, count, 7, 0, 1, 0, 0, 0, 0, 20.0, 1013.25, 45.0
    )
    return head + records


class CesapiTracker:
    """A tracker side answering the driver's session with CESAPI's packet classes, and
    sending the packets a real tracker may mix in: an unsolicited error about another
    command, reflector-position, nivel and single-point results, an unknown data type."""

    def __init__(
        self, stack: ExitStack, records: int, period_ms: int, *, refuse_units: bool = False
    ) -> None:
        self.listener = socket.create_server((LOOPBACK, 0))
        stack.callback(self.listener.close)
        self.records, self.period_ms = records, period_ms
        self.refuse_units = refuse_units
        self.commands: list[int] = []
        self.failure: BaseException | None = None
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()
        stack.callback(self.thread.join)
        stack.callback(self.done.set)

    @property
    def port(self) -> int:
        return int(self.listener.getsockname()[1])

    def _serve(self) -> None:
        try:
            sock, _ = self.listener.accept()
            with sock:
                sock.settimeout(5.0)
                self._session(sock)
                self.done.wait(10.0)
        except BaseException as err:  # reported by the test
            self.failure = err

    def _session(self, sock: socket.socket) -> None:
        while True:
            packet = read_packet(sock)
            code = struct.unpack_from("<iii", packet)[2]
            self.commands.append(code)
            for reply in self._replies(code):
                sock.sendall(reply)
            if code == ES_C_StartMeasurement or (code == 5 and self.refuse_units):
                return

    def _replies(self, code: int) -> list[bytes]:
        def packed(packet: Any) -> bytes:
            return bytes(packet.pack())

        if code == 1:
            status = GetSystemStatusRT()
            status.trackerProcessorStatus = ES_TPS_Booted
            return [packed(status)]
        if code == 7:
            changed = SystemStatusChangeT()
            changed.systemStatusChange = 151  # ES_SCC_InitializationStatusChanged
            return [packed(InitializeRT()), packed(changed)]
        if code == 5:
            error = ErrorResponseT()
            error.command, error.status = ES_C_StartMeasurement, 10004
            reflector = ReflectorPosResultT()
            reflector.dVal1 = 1.0
            single = SingleMeasResultT()
            single.dVal3 = 2.0
            unknown = struct.pack("<ii", 12, 42) + b"\0" * 4
            extras = [packed(error), packed(reflector), packed(NivelResultT()), packed(single)]
            if self.refuse_units:  # an error packet naming the command that waits
                error.command = 5
                return [packed(error)]
            return [*extras, unknown, packed(SetUnitsRT())]
        if code == 24:
            return [packed(SetMeasurementModeRT())]
        if code == ES_C_SET_CONTINUOUS_TIME_MODE_PARAMS:
            return [
                struct.pack("<iiii", 16, ES_DT_Command, code, 0)
            ]  # SetContinuousTimeModeParamsRT
        if code == ES_C_StartMeasurement:
            period_us = self.period_ms * 1000
            packets = [packed(StartMeasurementRT())]
            for first in range(0, self.records, 5):
                count = min(5, self.records - first)
                packets.append(_continuous_packet(5_000_000 + first * period_us, count, period_us))
            return packets
        return [packed(StopMeasurementRT())]


def collect(driver: EmsconDriver, count: int, timeout_s: float) -> Iterator[Any]:
    deadline = time.monotonic() + timeout_s
    got = 0
    while got < count and time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.1)
        if sample is not None:
            got += 1
            yield sample


def test_the_driver_streams_from_a_cesapi_tracker_side_and_skips_what_it_does_not_use(
    stack: ExitStack,
) -> None:
    tracker = CesapiTracker(stack, records=40, period_ms=4)
    options = DriverOptions(silence_timeout_s=5.0, poll_interval_s=0.02)
    driver = EmsconDriver(EmsconConfig(LOOPBACK, port=tracker.port, options=options))
    stack.enter_context(driver)
    samples = list(collect(driver, 40, timeout_s=5.0))
    assert tracker.failure is None

    assert tracker.commands == [1, 7, 5, 24, 30, 49]  # status, initialise, the set-up, start
    assert len(samples) == 40
    assert {s.payload.status for s in samples} == {PoseStatus.OK}
    for sample in samples:
        np.testing.assert_allclose(sample.payload.A_LT_T, A_LT_T, atol=1e-12)
    device_ns = np.array([s.device_time_ns for s in samples])
    assert np.all(np.diff(device_ns) == 4_000_000)
    stats = driver.stats()
    assert (stats.initializations, stats.error_responses, stats.last_error_status) == (1, 1, 10004)
    assert stats.unhandled_packets == 4  # reflector position, nivel, single point, type 42
    assert stats.status_changes == 1
    assert stats.beam_breaks == 0


# --- the layout table against CESAPI's classes ----------------------------------------------

#: CESAPI names four classes without the "eter" of the header's command names.
_CESAPI_NAMES = {
    "SetLongSystemParameter": "SetLongSystemParam",
    "GetLongSystemParameter": "GetLongSystemParam",
    "SetDoubleSystemParameter": "SetDoubleSystemParam",
    "GetDoubleSystemParameter": "GetDoubleSystemParam",
}


def test_every_layout_cesapi_has_agrees_with_the_table_in_size_and_code() -> None:
    compared = 0
    for code, spec in COMMANDS.items():
        name = spec.name.removeprefix("ES_C_")
        command_class = getattr(cesapi_packet, _CESAPI_NAMES.get(name, name) + "CT", None)
        if command_class is None:
            continue  # a 6DoF or older command the AT4xx header leaves out
        answer_class = getattr(cesapi_packet, _CESAPI_NAMES.get(name, name) + "RT")
        assert getattr(cesapi_packet, spec.name) == code, spec.name
        assert len(command_class().pack()) == spec.command_size, spec.name
        assert len(answer_class().pack()) == spec.answer_size, spec.name
        compared += 1
    assert compared == 76
    for packet_type, result in RESULTS.items():
        result_class = getattr(cesapi_packet, result.name, None)
        if result_class is not None:
            assert len(result_class().pack()) == 12 + result.fixed.size, result.name
            assert getattr(cesapi_packet, "ES_DT_" + result.name[:-1]) == packet_type


# --- CESAPI against the virtual cell -------------------------------------------------------


def test_cesapi_measures_the_virtual_cells_reflector_in_stationary_mode(stack: ExitStack) -> None:
    world = World(load_scenario("paper"), seed=7)
    cell = stack.enter_context(VirtualCell(world))
    connection = Connection()
    connection.connect(host=LOOPBACK, port=cell.emscon.address[1])
    stack.callback(connection.disconnect)
    command = CommandSync(connection)
    assert command.Initialize().packetInfo.status == ES_RS_AllOK
    assert command.GetSystemStatus().trackerProcessorStatus == ES_TPS_Initialized
    assert command.GetUnits().unitsSettings.lenUnitType == 0  # metres
    params = StationaryModeDataT()
    params.lMeasTime = 20
    command.SetStationaryModeParams(params)

    before_s = time.monotonic()
    result = command.StartMeasurement()
    after_s = time.monotonic()
    measured = np.array([result.dVal1, result.dVal2, result.dVal3])
    # the reflector the cell's tracker sees, at host times spanning the measurement
    tracker = WorldTracker(world)
    seen = [tracker.tracker_measurement(t) for t in np.linspace(before_s, after_s, 400)]
    positions = np.array([A[:3, 3] for A, _ in seen if A is not None])
    assert np.min(np.linalg.norm(positions - measured, axis=1)) < 1e-4


def test_an_error_packet_naming_the_command_that_waits_fails_it(stack: ExitStack) -> None:
    tracker = CesapiTracker(stack, records=0, period_ms=4, refuse_units=True)
    driver = EmsconDriver(EmsconConfig(LOOPBACK, port=tracker.port))
    stack.callback(driver.close)
    with pytest.raises(DriverError, match=r"ES_C_SetUnits failed: the tracker sent error status"):
        driver.start()
    assert tracker.commands == [1, 7, 5]
