"""A Leica laser tracker's emScon TPI server on loopback, following a T-Mac (6D stationary and
continuous time) or its reflector (stationary and continuous time); every packet is encoded
and decoded with :mod:`ftbridge.drivers.emscon_codec`.

The tracker side is :class:`TrackerSession`, a state machine with no sockets: commands go
in, answers and the results due at a given time come out. :class:`EmsconEmulator` serves it
over TCP from one thread.

Tracker model (*unverified* details are modelling choices, not facts of the protocol)
----------------------------------------------------------------------------------------
- Commands: every ``ES_Command`` of the TPI 3.6 header is answered, with the full answer
  layout of :data:`~ftbridge.drivers.emscon_commands.COMMANDS` whatever the status (fields
  zero when the status is not ``ES_RS_AllOK``); docs/emscon.md has the table of what is
  modelled and what is answered generically. Settings live in
  :class:`~ftbridge.sim_devices.emscon_settings.TrackerSettings`; units: any length and
  angle unit, Celsius or Fahrenheit, every pressure unit, %RH. A command outside the enum
  gets a bare ``BasicCommandRT`` with ``ES_RS_NotImplemented``; one of the wrong length for
  its layout ``ES_RS_WrongParameter``; a command of the enum the emulator does not model
  (the transformation and compensation processes, diagnostics, still images, camera and
  hardware information) the full answer with ``ES_RS_NotImplemented``.
- Initialisation: ``initialized`` says whether the tracker was initialised before the
  first client came (a tracker's state outlives connections). Until ``ES_C_Initialize``
  measurements and motions answer ``ES_RS_TrackerNotInitialized`` and
  ``ES_C_GetSystemStatus`` reports ``ES_TPS_CompensationSet``; ``ES_C_Initialize``
  answers at once (a tracker takes tens of seconds) and is followed by
  ``ES_SCC_InitializationStatusChanged``.
- Modes: ``ES_MM_Stationary`` (the power-up mode), ``ES_MM_ContinuousTime``,
  ``ES_MM_6DStationary`` and ``ES_MM_6DContinuousTime``; others answer
  ``ES_RS_NotImplemented``. A stationary measurement is answered ``ES_RS_AllOK`` at once
  and its result follows ``lMeasTime`` later: ``SingleMeasResultT`` (or
  ``SingleMeasResult2T`` with extended stationary statistics) with the reflector position,
  ``ProbeStationaryResultT`` with the T-Mac's pose in 6D; while the source has a loose
  reflector seated (:class:`ReflectorSource`) the stationary 3D result is that ball's
  centre. Without a lock at the start the
  answer is ``ES_RS_MeasurementStatusNotReady``; a beam lost by the end gives an
  ``ErrorResponse`` with ``ES_RS_NoStationaryResult``. Continuous 3D sends the reflector
  positions as ``MultiMeasResultT`` (``MultiMeasResult2T`` extended) on the schedule below.
  Motions (``ES_C_GoBirdBath``, ``ES_C_PointLaser``, ``ES_C_Park``, ...) are answered as
  done and move nothing: the virtual tracker stays on the cell's reflector. The nivel
  commands answer ``ES_RS_NoNivel`` (the cell's levelling error is not reported).
- The configuration outlives a connection (it is the tracker's); a measurement stops when
  its client disconnects.
- Measurement: record ``k = 1, 2, ...`` is taken at ``t_k = t_start + k * T`` on the
  tracker's clock, which is the host's monotonic clock quantised to microseconds, and
  carries ``lTime1 = floor(t_k)`` s and ``lTime2`` = the microseconds. Records are paced
  from that schedule (each wake-up emits whatever is due, so the long-run rate is exact
  whatever the sleep granularity); ``results_per_packet`` records share one
  ``ProbeContinuousResultT``. A sender more than ``max_burst_s`` behind skips the excess
  (``late_results``), as a tracker loses records rather than bursting.
- Pose: a :class:`TrackerMeasurementSource` gives ``A_LT_T`` (metres) and the rotation
  status at ``t_k``. Positions, their standard deviations and the rotation angles are sent
  in the units set last. The rotation angles are fixed-axis X-Y-Z angles,
  ``R = Rz(rz) Ry(ry) Rx(rx)`` (*unverified* convention). When the status says the 6D
  pose is not usable (e.g. not enough LEDs) the position is still sent, the quaternion is
  ``(0, 0, 0, 0)`` and the angles are 0 (*unverified*).
- Beam break: while the source returns no pose, no records are sent. Entering the break
  sends an ``ErrorResponse`` (command ``ES_C_StartMeasurement``, status
  ``ES_RS_MeasurementStatusNotReady``; only while the system settings'
  ``bSendUnsolicitedMessages`` is on, as it is at power-up) and the status change
  ``MeasStatus_NotReady``;
  re-locking sends ``MeasStatus_Ready`` and records resume on the same schedule; the
  measurement is not stopped (*unverified*: a real tracker may need a new start).
- One client at a time: a second client is accepted, its first command is answered with
  ``ES_RS_MultiConnectionsNotAllowed`` (10011) and the connection is then closed
  (*unverified*); the first client is not disturbed.
- A client packet the codec cannot decode loses the framing: the emulator closes that
  connection.

Fault hooks for tests: :meth:`EmsconEmulator.stall` (nothing more is sent on the connection,
which stays open), :meth:`~EmsconEmulator.drop_connection` (closed with a reset),
:meth:`~EmsconEmulator.inject_bytes` (any bytes, between two packets),
:meth:`~EmsconEmulator.reject_command` (a command answered with a chosen status) and
:meth:`~EmsconEmulator.skip_next` (records measured but never sent).
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.emscon_codec import (
    CommandAnswer,
    CommandCode,
    CommandMessage,
    ContinuousProbeResult,
    DataType,
    EmsconCodecError,
    ErrorResponse,
    MeasMode,
    MeasurementResult,
    MeasurementStatus,
    MeasurementTipStatus,
    OtherCommand,
    ProbeMeasValue,
    ReplyMessage,
    ResultStatus,
    RotationStatus,
    SetContinuousTimeModeParams,
    SetMeasurementMode,
    SetUnits,
    StartMeasurement,
    StopMeasurement,
    SystemStatusChange,
    SystemStatusChangeCode,
    TriggerStatus,
    command_answer,
    decode_command,
    encode_reply,
    encode_rotation_status,
)
from ftbridge.drivers.emscon_commands import COMMANDS, RESULTS, Value, encode_text
from ftbridge.estimator.frames import canonical_quat_wxyz_floats
from ftbridge.sim_devices.emscon_settings import TrackerSettings
from ftbridge.sim_devices.lifecycle import EmulatorBase, Worker

FloatArray = NDArray[np.float64]
Address = tuple[str, int]

_log = logging.getLogger(__name__)

#: ``ES_RS_MultiConnectionsNotAllowed`` (``ES_API_ERROR_OFFSET + 11``).
MULTI_CONNECTIONS_NOT_ALLOWED = ResultStatus.MULTI_CONNECTIONS_NOT_ALLOWED

SSC = SystemStatusChangeCode
#: ``ES_TrackerProcessorStatus``, ``ES_LaserProcessorStatus``, ``ES_ADMStatus``.
TPS_COMPENSATION_SET, TPS_INITIALIZED = 4, 5
LASER_READY = 3
ADM_READY = 2
#: ``ES_TrackerStatus``.
TS_NOT_READY, TS_BUSY, TS_READY, TS_6D_STATUS_INVALID = 0, 1, 2, 3
#: ``ES_TrackerFace``.
TRACKER_FACE_1, TRACKER_FACE_2 = 1, 2
#: ``ES_ProbeType`` of a T-Mac.
PROBE_TYPE_MACHINE_CONTROL = 4
#: ``ES_MeasurementStatusInfo`` bits: tracker, its compensation, ADM and its compensation,
#: measurement camera, its parameters, camera-to-tracker parameters, probe and its
#: parameters (1 + 2 + 4 + 8 + 16 + 32 + 64 + 128 + 256); and the state-dependent ones.
_MSI_HARDWARE = 511
MSI_REFLECTOR_FOUND, MSI_IN_FACE_1, MSI_INITIALIZED = 2048, 4096, 65536
#: The ``esVersionNumber`` of ``ES_C_GetSystemStatus``: the TPI version emulated.
SERVER_VERSION = (3, 6, 0)
#: What the emulator calls its probe, and itself where the protocol has room for text.
PROBE_NAME = "T-Mac"
EMULATOR_COMMENT = "ftbridge emScon emulator"

_SIX_D_MODES = frozenset({MeasMode.SIX_D_STATIONARY, MeasMode.SIX_D_CONTINUOUS_TIME})
_STATIONARY_MODES = frozenset({MeasMode.STATIONARY, MeasMode.SIX_D_STATIONARY})
#: Commands that move the head: answered as done (nothing moves), after initialisation.
_MOTIONS = (8, 9, 10, 11, 54, 55, 56, 57, 58, 59, 60, 61, 63, 95, 130)
#: Commands that need the nivel, which is not emulated.
_NEED_A_NIVEL = (51, 67, 91, 133)

#: The rotation status of a good 6D measurement, and of a T-Mac turned away from the camera.
ROTATION_OK = RotationStatus(status_6d_valid=True)
ROTATION_NOT_ENOUGH_LEDS = RotationStatus(not_enough_leds=True)

#: How long the server thread blocks before looking at the stop flag and the faults.
_POLL_S = 0.05
#: A client that does not read for this long is dropped.
_SEND_TIMEOUT_S = 1.0
#: How long a refused client may keep its connection open.
_REFUSED_LINGER_S = 1.0
#: Most reads spent on the current client before accepting another one.
_HANG_UP_READS = 16
_US_PER_S = 1_000_000
_RECV_BYTES = 1 << 16


class TrackerMeasurementSource(Protocol):
    """What the tracker sees. The virtual cell's world model implements this; tests use
    small deterministic classes."""

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        """The T-Mac at tracker time ``t_s`` (host monotonic seconds).

        Returns
        -------
        A_LT_T : ndarray, shape (4, 4), or None
            Pose of the T-Mac in the tracker frame (metres); None while the beam is broken.
        rotation_status : RotationStatus
            The 6D flags the tracker reports (:data:`ROTATION_OK`,
            :data:`ROTATION_NOT_ENOUGH_LEDS`, ...); ignored while the beam is broken.
        """
        ...


@runtime_checkable
class TrackerLookahead(Protocol):
    """A source that can also tell records ahead of time (the virtual cell's world does)."""

    def tracker_measurements(
        self, t_s: Sequence[float]
    ) -> Sequence[tuple[FloatArray | None, RotationStatus]]:
        """:meth:`TrackerMeasurementSource.tracker_measurement` at each of ``t_s``: at least
        the first, and as many after it as the source can say now."""
        ...


@runtime_checkable
class ReflectorSource(Protocol):
    """A source with a loose reflector (a target ball seated on the sensor housing) that
    stationary 3D measurements read instead of the T-Mac's own reflector while it is
    seated (the virtual cell's world does, for the T-Mac pre-calibration)."""

    def reflector_position(self, t_s: float) -> FloatArray | None:
        """The seated ball's centre in the tracker frame at ``t_s`` (m), or None."""
        ...


#: Records measured at once when the source supports :class:`TrackerLookahead`.
_LOOKAHEAD_RECORDS = 32


@dataclass(frozen=True, slots=True)
class EmsconEmulatorConfig:
    """The emulated tracker (validated on construction).

    Parameters
    ----------
    host : str
        Address the server binds to (loopback in tests).
    port : int
        0 lets the OS choose (tests); the tracker's own port is 700.
    results_per_packet : int
        Records per ``ProbeContinuousResultT`` packet.
    chunk_bytes : int or None
        Send every packet in pieces of this many bytes (so the client meets partial
        packets); None sends whole packets.
    max_burst_s : float
        Largest backlog the sender catches up on at once; older due records are skipped.
    probe_id : int
        ``iInternalProbeId`` of the results.
    temperature_c, pressure_mbar, humidity_rh : float
        Environment reported in every packet (in the units set).
    position_std_dev_m, rotation_std_dev_rad : float
        Standard deviation per axis reported in every record (in the units set).
    initialized : bool
        Whether the tracker was initialised before the first client came.
    serial_number : int
        ``lTrackerSerialNumber`` and the probe's serial number.
    """

    host: str = "127.0.0.1"
    port: int = 0
    results_per_packet: int = 1
    chunk_bytes: int | None = None
    max_burst_s: float = 0.05
    probe_id: int = 1
    temperature_c: float = 20.0
    pressure_mbar: float = 1013.25
    humidity_rh: float = 45.0
    position_std_dev_m: float = 10e-6
    rotation_std_dev_rad: float = 50e-6
    initialized: bool = True
    serial_number: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port < 65536:
            raise ValueError(f"port must be 0..65535, got {self.port!r}")
        if not 1 <= self.results_per_packet <= 1000:
            raise ValueError(f"results_per_packet must be 1..1000, got {self.results_per_packet}")
        if self.chunk_bytes is not None and self.chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be >= 1 or None, got {self.chunk_bytes}")
        if not 0 < self.max_burst_s < math.inf:
            raise ValueError(f"max_burst_s must be positive, got {self.max_burst_s}")
        if self.position_std_dev_m < 0 or self.rotation_std_dev_rad < 0:
            raise ValueError("standard deviations must be >= 0")


@dataclass(frozen=True, slots=True)
class EmsconEmulatorStats:
    """Counters of the emulated tracker."""

    connections_accepted: int
    connections_refused: int
    commands: int
    unknown_commands: int
    not_implemented: int
    rejected_commands: int
    malformed_commands: int
    results_sent: int
    packets_sent: int
    results_skipped: int
    late_results: int
    beam_breaks: int


def _command_code(command: CommandMessage) -> int:
    match command:
        case SetUnits():
            return CommandCode.SET_UNITS
        case SetMeasurementMode():
            return CommandCode.SET_MEASUREMENT_MODE
        case SetContinuousTimeModeParams():
            return CommandCode.SET_CONTINUOUS_TIME_MODE_PARAMS
        case StartMeasurement():
            return CommandCode.START_MEASUREMENT
        case StopMeasurement():
            return CommandCode.STOP_MEASUREMENT
        case OtherCommand():
            return command.command


def rotation_angles_xyz(rotation: FloatArray) -> tuple[float, float, float]:
    """Fixed-axis X-Y-Z angles ``(rx, ry, rz)`` of ``R = Rz(rz) Ry(ry) Rx(rx)``, radians.

    Parameters
    ----------
    rotation : ndarray, shape (3, 3)
    """
    R = rotation
    # R[2, 0] = -sin(ry), R[2, 1] = cos(ry) sin(rx), R[2, 2] = cos(ry) cos(rx),
    # R[1, 0] = cos(ry) sin(rz), R[0, 0] = cos(ry) cos(rz)
    rx = math.atan2(R[2, 1], R[2, 2])
    ry = math.asin(min(1.0, max(-1.0, -R[2, 0])))
    rz = math.atan2(R[1, 0], R[0, 0])
    return rx, ry, rz


class TrackerSession:
    """The tracker's command and measurement state machine, without sockets or a clock.

    ``handle`` applies a command at time ``now_s`` and returns the packets to send;
    ``due`` returns the packets due by ``now_s``; ``next_due_s`` says when the next one will
    be. Not thread-safe: :class:`EmsconEmulator` calls it under one lock.
    """

    def __init__(self, config: EmsconEmulatorConfig, source: TrackerMeasurementSource):
        self._config = config
        self._source = source
        self._lookahead = source if isinstance(source, TrackerLookahead) else None
        self.settings = TrackerSettings(
            config.temperature_c, config.pressure_mbar, config.humidity_rh
        )
        self.initialized = config.initialized
        self.face = TRACKER_FACE_1
        self.measuring = False
        self.rejections: dict[int, int] = {}
        self._last_status: int = ResultStatus.ALL_OK
        self._last_point: tuple[float, float, float] | None = None
        self._stationary_at_s: float | None = None
        self._beam_broken = False
        self._pending: list[ProbeMeasValue] = []
        #: Records measured ahead (TrackerLookahead), by record number.
        self._ahead: dict[int, tuple[FloatArray | None, RotationStatus]] = {}
        #: Records to ask for next time: twice what the source answered last time (it
        #: answers one at a time while a commanded motion runs), at most _LOOKAHEAD_RECORDS.
        self._ask = _LOOKAHEAD_RECORDS
        self._start_us = 0
        self._period_us = 0
        self._next_k = 1
        self._remaining: int | None = None
        self._skip = 0
        self.commands = 0
        self.unknown_commands = 0
        self.not_implemented = 0
        self.rejected_commands = 0
        self.results_sent = 0
        self.packets_sent = 0
        self.results_skipped = 0
        self.late_results = 0
        self.beam_breaks = 0
        self._handlers: dict[int, Callable[[Mapping[str, Value], float], list[ReplyMessage]]] = {
            CommandCode.EXIT_APPLICATION: self._exit_application,
            CommandCode.GET_SYSTEM_STATUS: self._get_system_status,
            CommandCode.GET_TRACKER_STATUS: self._get_tracker_status,
            CommandCode.INITIALIZE: self._initialize,
            CommandCode.CHANGE_FACE: self._change_face,
            CommandCode.GET_FACE: self._get_face,
            CommandCode.GO_LAST_MEASURED_POINT: self._go_last_measured_point,
            CommandCode.GET_DIRECTION: self._get_direction,
            CommandCode.GET_CURRENT_PRISM_POSITION: self._get_prism_position,
            CommandCode.GET_MEASUREMENT_STATUS_INFO: self._get_measurement_status_info,
            CommandCode.GET_PROBES: self._get_probes,
            CommandCode.GET_PROBE: self._get_probe,
            CommandCode.GET_TIP_ADAPTERS: self._get_tip_adapters,
            CommandCode.GET_TIP_ADAPTER: self._get_tip_adapter,
            CommandCode.SET_TIP_ADAPTER: self._set_tip_adapter,
            CommandCode.GET_MEASUREMENT_PROBE_INFO: self._get_probe_info,
            CommandCode.GET_SYSTEM_SOFTWARE_VERSION: self._get_software_version,
            CommandCode.RESTORE_STARTUP_CONDITIONS: self._restore,
        }
        for code in _MOTIONS:
            self._handlers[code] = self._motion(code)
        for code in _NEED_A_NIVEL:
            self._handlers[code] = self._no_nivel(code)

    # --- commands ----------------------------------------------------------------------

    def handle(self, command: CommandMessage, now_s: float) -> list[ReplyMessage]:
        """Apply one command at ``now_s``; the answer (and what follows it) to send."""
        self.commands += 1
        code = _command_code(command)
        rejection = self.rejections.get(code)
        if rejection is not None:
            self.rejected_commands += 1
            replies: list[ReplyMessage] = [command_answer(code, rejection)]
        else:
            replies = self._dispatch(command, code, now_s)
        for reply in replies:
            if isinstance(reply, CommandAnswer) and reply.command == code:
                self._last_status = reply.status
        return replies

    def _dispatch(self, command: CommandMessage, code: int, now_s: float) -> list[ReplyMessage]:
        s = self.settings
        match command:
            case SetUnits():
                return self._set(code, s.set_units(command), SSC.UNITS_CHANGED)
            case SetMeasurementMode(mode=mode):
                if self.measuring:
                    return [command_answer(code, ResultStatus.SERVER_BUSY)]
                status = s.set_measurement_mode(mode)
                return self._set(code, status, SSC.MEASUREMENT_MODE_CHANGED)
            case SetContinuousTimeModeParams():
                status = s.set_continuous_time(command)
                return self._set(code, status, SSC.CONTINUOUS_TIME_MODE_PARAMS_CHANGED)
            case StartMeasurement():
                return self._start(now_s)
            case StopMeasurement():
                replies = self._flush()
                self.measuring = False
                self._stationary_at_s = None
                return [*replies, command_answer(code, ResultStatus.ALL_OK)]
            case OtherCommand(parameters=raw):
                spec = COMMANDS.get(code)
                if spec is None:
                    self.unknown_commands += 1
                    return [CommandAnswer(code, ResultStatus.NOT_IMPLEMENTED)]
                if len(raw) != spec.parameters.size:
                    return [command_answer(code, ResultStatus.WRONG_PARAMETER)]
                parameters = spec.parameters.unpack(raw)
                if s.handles(code):
                    return s.answer(code, parameters)
                handler = self._handlers.get(code)
                if handler is not None:
                    return handler(parameters, now_s)
                self.not_implemented += 1
                return [command_answer(code, ResultStatus.NOT_IMPLEMENTED)]

    @staticmethod
    def _set(code: int, status: int, changed: int) -> list[ReplyMessage]:
        replies: list[ReplyMessage] = [command_answer(code, status)]
        if status == ResultStatus.ALL_OK:
            replies.append(SystemStatusChange(changed))
        return replies

    def _exit_application(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        # The emulated server says it closes but goes on serving (there is no one to
        # restart it in a test).
        return [
            command_answer(CommandCode.EXIT_APPLICATION, ResultStatus.ALL_OK),
            SystemStatusChange(SSC.SERVER_CLOSING),
        ]

    def _initialize(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        if self.measuring:
            return [command_answer(CommandCode.INITIALIZE, ResultStatus.SERVER_BUSY)]
        self.initialized = True
        return [
            command_answer(CommandCode.INITIALIZE, ResultStatus.ALL_OK),
            SystemStatusChange(SSC.INITIALIZATION_STATUS_CHANGED),
        ]

    def _restore(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        if self.measuring:
            return [
                command_answer(CommandCode.RESTORE_STARTUP_CONDITIONS, ResultStatus.SERVER_BUSY)
            ]
        self.settings.restore()
        self.face = TRACKER_FACE_1
        return [command_answer(CommandCode.RESTORE_STARTUP_CONDITIONS, ResultStatus.ALL_OK)]

    def _get_system_status(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        major, minor, build = SERVER_VERSION
        values: dict[str, Value] = {
            "lastResultStatus": self._last_status,
            "trackerProcessorStatus": TPS_INITIALIZED if self.initialized else TPS_COMPENSATION_SET,
            "laserStatus": LASER_READY,
            "admStatus": ADM_READY,
            "iMajorVersionNumber": major,
            "iMinorVersionNumber": minor,
            "iBuildNumber": build,
            "weatherMonitorStatus": self.settings.system_settings["weatherMonitorStatus"],
            "lFlagsValue": 0,
            "lTrackerSerialNumber": self._config.serial_number,
        }
        return [command_answer(CommandCode.GET_SYSTEM_STATUS, ResultStatus.ALL_OK, values)]

    def _get_tracker_status(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        A_LT_T, rotation = self._source.tracker_measurement(now_s)
        status = TS_READY
        if not self.initialized or A_LT_T is None:
            status = TS_NOT_READY
        elif self.measuring:
            status = TS_BUSY
        elif self.settings.measurement_mode in _SIX_D_MODES and not rotation.pose_usable:
            status = TS_6D_STATUS_INVALID
        values = {"trackerStatus": status}
        return [command_answer(CommandCode.GET_TRACKER_STATUS, ResultStatus.ALL_OK, values)]

    def _get_measurement_status_info(
        self, _: Mapping[str, Value], now_s: float
    ) -> list[ReplyMessage]:
        A_LT_T, _rotation = self._source.tracker_measurement(now_s)
        info = _MSI_HARDWARE
        if A_LT_T is not None:
            info |= MSI_REFLECTOR_FOUND
        if self.face == TRACKER_FACE_1:
            info |= MSI_IN_FACE_1
        if self.initialized:
            info |= MSI_INITIALIZED
        values = {"lastResultStatus": self._last_status, "lMeasurementStatusInfo": info}
        code = CommandCode.GET_MEASUREMENT_STATUS_INFO
        return [command_answer(code, ResultStatus.ALL_OK, values)]

    def _change_face(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        code = CommandCode.CHANGE_FACE
        if not self.initialized:
            return [command_answer(code, ResultStatus.TRACKER_NOT_INITIALIZED)]
        if self.measuring:
            return [command_answer(code, ResultStatus.SERVER_BUSY)]
        self.face = TRACKER_FACE_2 if self.face == TRACKER_FACE_1 else TRACKER_FACE_1
        changed = SSC.IS_FACE_1 if self.face == TRACKER_FACE_1 else SSC.IS_FACE_2
        return [command_answer(code, ResultStatus.ALL_OK), SystemStatusChange(changed)]

    def _get_face(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        values = {"trackerFace": self.face}
        return [command_answer(CommandCode.GET_FACE, ResultStatus.ALL_OK, values)]

    def _motion(self, code: int) -> Callable[[Mapping[str, Value], float], list[ReplyMessage]]:
        def move(_: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
            if not self.initialized:
                return [command_answer(code, ResultStatus.TRACKER_NOT_INITIALIZED)]
            if self.measuring:
                return [command_answer(code, ResultStatus.SERVER_BUSY)]
            return [command_answer(code, ResultStatus.ALL_OK)]

        return move

    @staticmethod
    def _no_nivel(code: int) -> Callable[[Mapping[str, Value], float], list[ReplyMessage]]:
        def refuse(_: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
            return [command_answer(code, ResultStatus.NO_NIVEL)]

        return refuse

    def _go_last_measured_point(self, p: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        code = CommandCode.GO_LAST_MEASURED_POINT
        if self._last_point is None:
            return [command_answer(code, ResultStatus.NO_LAST_MEASURED_POINT)]
        return self._motion(code)(p, now_s)

    def _position_in_units(self, now_s: float) -> tuple[float, float, float] | None:
        A_LT_T, _rotation = self._source.tracker_measurement(now_s)
        if A_LT_T is None:
            return None
        per_m = self.settings.units_per_metre
        x, y, z = (float(v) * per_m for v in A_LT_T[:3, 3])
        return x, y, z

    def _get_prism_position(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        code = CommandCode.GET_CURRENT_PRISM_POSITION
        position = self._position_in_units(now_s)
        if position is None:
            return [command_answer(code, ResultStatus.MEASUREMENT_STATUS_NOT_READY)]
        values = dict(zip(("dVal1", "dVal2", "dVal3"), position, strict=True))
        return [command_answer(code, ResultStatus.ALL_OK, values)]

    def _get_direction(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        code = CommandCode.GET_DIRECTION
        A_LT_T, _rotation = self._source.tracker_measurement(now_s)
        if A_LT_T is None:
            return [command_answer(code, ResultStatus.MEASUREMENT_STATUS_NOT_READY)]
        hz, vt = direction_hz_vt(A_LT_T[:3, 3])
        per_rad = self.settings.units_per_radian
        values = {"dHzAngle": hz * per_rad, "dVtAngle": vt * per_rad}
        return [command_answer(code, ResultStatus.ALL_OK, values)]

    def _get_probes(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        values: dict[str, Value] = {
            "iTotalProbes": 1,
            "iInternalProbeId": self._config.probe_id,
            "lSerialNumber": self._config.serial_number,
            "probeType": PROBE_TYPE_MACHINE_CONTROL,
            "iNumberOfFields": 1,
            "cName": encode_text(PROBE_NAME),
            "cComment": encode_text(EMULATOR_COMMENT, 128),
        }
        return [command_answer(CommandCode.GET_PROBES, ResultStatus.ALL_OK, values)]

    def _get_probe(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        values = {"iInternalProbeId": self._config.probe_id}
        return [command_answer(CommandCode.GET_PROBE, ResultStatus.ALL_OK, values)]

    def _get_tip_adapters(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        # A T-Mac has no tip: one answer saying there are none.
        values = {"iTotalTipAdapters": 0}
        return [command_answer(CommandCode.GET_TIP_ADAPTERS, ResultStatus.ALL_OK, values)]

    def _get_tip_adapter(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        return [command_answer(CommandCode.GET_TIP_ADAPTER, ResultStatus.ALL_OK)]

    def _set_tip_adapter(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        return [command_answer(CommandCode.SET_TIP_ADAPTER, ResultStatus.WRONG_PARAMETER_1)]

    def _get_probe_info(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        values = {
            "lSerialNumber": self._config.serial_number,
            "probeType": PROBE_TYPE_MACHINE_CONTROL,
            "lNumberOfFields": 1,
        }
        code = CommandCode.GET_MEASUREMENT_PROBE_INFO
        return [command_answer(code, ResultStatus.ALL_OK, values)]

    def _get_software_version(self, _: Mapping[str, Value], now_s: float) -> list[ReplyMessage]:
        values = {"cSoftwareVersion": encode_text(EMULATOR_COMMENT)}
        code = CommandCode.GET_SYSTEM_SOFTWARE_VERSION
        return [command_answer(code, ResultStatus.ALL_OK, values)]

    def _start(self, now_s: float) -> list[ReplyMessage]:
        code = CommandCode.START_MEASUREMENT
        mode = self.settings.measurement_mode
        if self.measuring:
            return [command_answer(code, ResultStatus.SERVER_BUSY)]
        if not self.initialized:
            return [command_answer(code, ResultStatus.TRACKER_NOT_INITIALIZED)]
        if mode in _SIX_D_MODES and self.face == TRACKER_FACE_2:
            return [command_answer(code, ResultStatus.SIX_D_MEASUREMENT_FACE_2_NOT_ALLOWED)]
        self.measuring = True
        self._beam_broken = False
        self._pending = []
        self._ahead = {}
        if mode in _STATIONARY_MODES:
            if self._source.tracker_measurement(now_s)[0] is None:
                self.measuring = False
                return [command_answer(code, ResultStatus.MEASUREMENT_STATUS_NOT_READY)]
            self._stationary_at_s = now_s + self.settings.stationary_meas_time_ms / 1000.0
            return [command_answer(code, ResultStatus.ALL_OK)]
        self._start_us = round(now_s * _US_PER_S)
        self._period_us = self.settings.time_separation_ms * 1000
        self._next_k = 1
        self._remaining = self.settings.number_of_points or None
        return [command_answer(code, ResultStatus.ALL_OK)]

    def disconnect(self) -> None:
        """The client went away: its measurement stops."""
        self.measuring = False
        self._stationary_at_s = None
        self._pending = []
        self._ahead = {}

    def skip_next(self, count: int) -> None:
        """Measure the next ``count`` records but do not send them."""
        self._skip += count

    # --- measurement -------------------------------------------------------------------

    def record_time_s(self, k: int) -> float:
        """Tracker time of record ``k`` of the running measurement: ``t_start + k T``."""
        return (self._start_us + k * self._period_us) / _US_PER_S

    def next_due_s(self) -> float | None:
        """When the next packet is due (None while not measuring)."""
        if not self.measuring:
            return None
        if self._stationary_at_s is not None:
            return self._stationary_at_s
        last_k = self._next_k + self._config.results_per_packet - len(self._pending) - 1
        if self._remaining is not None:
            last_k = min(last_k, self._next_k + self._remaining - 1)
        return self.record_time_s(last_k)

    def due(self, now_s: float) -> list[ReplyMessage]:
        """Every packet due by ``now_s``, oldest first."""
        if not self.measuring:
            return []
        if self._stationary_at_s is not None:
            return self._stationary_due(now_s)
        # latest record taken by now: k = floor((t_now - t_start) / T)
        latest = (math.floor(now_s * _US_PER_S) - self._start_us) // self._period_us
        if latest < self._next_k:
            return []
        count = latest - self._next_k + 1
        separation_ms = self.settings.time_separation_ms
        max_burst = max(1, math.floor(self._config.max_burst_s * 1000 / separation_ms))
        if count > max_burst:
            late = count - max_burst
            self._next_k += late
            self.late_results += late
            count = max_burst
        replies: list[ReplyMessage] = []
        for _ in range(count):
            k = self._next_k
            self._next_k += 1
            if self._skip:
                self._skip -= 1
                self.results_skipped += 1
                continue
            replies += self._measure(k)
            if len(self._pending) >= self._config.results_per_packet:
                replies += self._flush()
            if self._remaining is not None:
                self._remaining -= 1
                if self._remaining == 0:
                    replies += self._flush()
                    self.measuring = False
                    replies.append(SystemStatusChange(SSC.MEASUREMENT_COUNT_REACHED))
                    break
        return replies

    def _stationary_due(self, now_s: float) -> list[ReplyMessage]:
        """The single measurement, once its measuring time has passed."""
        at_s = self._stationary_at_s
        if at_s is None or now_s < at_s:
            return []
        self._stationary_at_s = None
        self.measuring = False
        A_LT_T, rotation = self._source.tracker_measurement(at_s)
        if A_LT_T is None:
            self.beam_breaks += 1
            code = CommandCode.START_MEASUREMENT
            return [ErrorResponse(code, ResultStatus.NO_STATIONARY_RESULT)]
        if self.settings.measurement_mode == MeasMode.STATIONARY and isinstance(
            self._source, ReflectorSource
        ):
            ball = self._source.reflector_position(at_s)
            if ball is not None:  # a seated ball: the point measured is its centre
                A_LT_T = np.eye(4)
                A_LT_T[:3, 3] = ball
        record = self._record(round(at_s * _US_PER_S), A_LT_T, rotation)
        self._last_point = record.position
        self.results_sent += 1
        self.packets_sent += 1
        return [self._stationary_result(record)]

    def _stationary_result(self, record: ProbeMeasValue) -> MeasurementResult:
        s = self.settings
        mode = s.measurement_mode
        temperature, pressure, humidity = s.environment_in_units()
        environment = {"dTemperature": temperature, "dPressure": pressure, "dHumidity": humidity}
        (x, y, z), (sx, sy, sz) = record.position, record.position_std_dev
        if mode == MeasMode.SIX_D_STATIONARY:
            fields: dict[str, Value] = {
                "measMode": mode,
                "triggerStatus": record.trigger_status,
                "lRotationStatus": record.rotation_status,
                "iInternalProbeId": self._config.probe_id,
                "tipStatus": MeasurementTipStatus.TIP_OK,
                **_named("dPosition", (x, y, z)),
                **_named("dStdDevPosition", (sx, sy, sz)),
                "dStdDevPositionTotal": record.position_std_dev_total,
                **_named("dAprioriStdDevPosition", (sx, sy, sz)),
                "dAprioriStdDevPositionTotal": record.position_std_dev_total,
                **_named("dQuaternion", record.quaternion_wxyz, first=0),
                **_named("dRotationAngle", record.rotation_angles, suffixes="XYZ"),
                **_named("dStdDevRotationAngle", record.rotation_angle_std_dev, suffixes="XYZ"),
                "dStdDevRotationAngleTotal": record.rotation_angle_std_dev_total,
                **_named(
                    "dAprioriStdDevRotationAngle", record.rotation_angle_std_dev, suffixes="XYZ"
                ),
                "dAprioriStdDevRotationAngleTotal": record.rotation_angle_std_dev_total,
                **environment,
            }
            return _result(DataType.STATIONARY_PROBE_MEAS_RESULT, fields)
        fields = {
            "measMode": mode,
            **_named("dVal", (x, y, z)),
            **_named("dStd", (sx, sy, sz)),
            "dStdTotal": record.position_std_dev_total,
            **_named("dAprioriStd", (sx, sy, sz)),
            "dAprioriStdTotal": record.position_std_dev_total,
            **environment,
        }
        packet_type = DataType.SINGLE_MEAS_RESULT
        if s.extended_statistics(stationary=True):
            packet_type = DataType.SINGLE_MEAS_RESULT_2
        return _result(packet_type, fields)

    def _measure(self, k: int) -> list[ReplyMessage]:
        """Take record ``k``; return the beam-state packets it causes (flushing first)."""
        A_LT_T, rotation = self._measurement(k)
        if A_LT_T is None:
            if self._beam_broken:
                return []
            self._beam_broken = True
            self.beam_breaks += 1
            replies = self._flush()
            if self.settings.send_unsolicited:
                replies.append(
                    ErrorResponse(
                        CommandCode.START_MEASUREMENT, ResultStatus.MEASUREMENT_STATUS_NOT_READY
                    )
                )
            replies.append(SystemStatusChange(SSC.MEAS_STATUS_NOT_READY))
            return replies
        replies = []
        if self._beam_broken:
            self._beam_broken = False
            replies.append(SystemStatusChange(SSC.MEAS_STATUS_READY))
        self._pending.append(self._record(self._start_us + k * self._period_us, A_LT_T, rotation))
        return replies

    def _measurement(self, k: int) -> tuple[FloatArray | None, RotationStatus]:
        """What the source says for record ``k``, measured ahead when it can be."""
        ahead = self._ahead.pop(k, None)
        if ahead is not None:
            return ahead
        if self._lookahead is None:
            return self._source.tracker_measurement(self.record_time_s(k))
        numbers = range(k, k + self._ask)
        answers = self._lookahead.tracker_measurements([self.record_time_s(j) for j in numbers])
        self._ahead = dict(zip(numbers[1:], answers[1:], strict=False))
        self._ask = min(_LOOKAHEAD_RECORDS, 2 * len(answers))
        return answers[0]

    def _record(self, t_us: int, A_LT_T: FloatArray, rotation: RotationStatus) -> ProbeMeasValue:
        c = self._config
        # value in the unit set = value in SI * (units per SI unit)
        per_m = self.settings.units_per_metre
        per_rad = self.settings.units_per_radian
        x, y, z = (float(v) * per_m for v in A_LT_T[:3, 3])
        quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        angles: tuple[float, float, float] = (0.0, 0.0, 0.0)
        if rotation.pose_usable:
            quaternion = canonical_quat_wxyz_floats(A_LT_T[:3, :3])
            rx, ry, rz = rotation_angles_xyz(A_LT_T[:3, :3])
            angles = (rx * per_rad, ry * per_rad, rz * per_rad)
        sigma = c.position_std_dev_m * per_m
        sigma_angle = c.rotation_std_dev_rad * per_rad
        return ProbeMeasValue(
            status=MeasurementStatus.ALL_OK,
            trigger_status=TriggerStatus.NOT_PRESSED,
            rotation_status=encode_rotation_status(rotation),
            time_s=t_us // _US_PER_S,
            time_us=t_us % _US_PER_S,
            position=(x, y, z),
            position_std_dev=(sigma, sigma, sigma),
            position_std_dev_total=sigma * math.sqrt(3.0),
            position_covariance=(0.0, 0.0, 0.0),
            quaternion_wxyz=quaternion,
            rotation_angles=angles,
            rotation_angle_std_dev=(sigma_angle, sigma_angle, sigma_angle),
            rotation_angle_std_dev_total=sigma_angle * math.sqrt(3.0),
            rotation_angle_covariance=(0.0, 0.0, 0.0),
        )

    def _flush(self) -> list[ReplyMessage]:
        """The pending records as one packet (nothing if none are pending)."""
        if not self._pending:
            return []
        c = self._config
        s = self.settings
        temperature, pressure, humidity = s.environment_in_units()
        packet: ReplyMessage
        if s.measurement_mode == MeasMode.CONTINUOUS_TIME:
            packet = self._continuous_3d(temperature, pressure, humidity)
        else:
            packet = ContinuousProbeResult(
                status=ResultStatus.ALL_OK,
                measurement_mode=s.measurement_mode,
                is_try_mode=False,
                internal_probe_id=c.probe_id,
                field_number=0,
                tip_status=MeasurementTipStatus.TIP_OK,
                internal_tip_adapter_id=0,
                tip_adapter_interface=0,
                temperature=temperature,
                pressure=pressure,
                humidity=humidity,
                values=tuple(self._pending),
            )
        self.results_sent += len(self._pending)
        self.packets_sent += 1
        self._pending = []
        return [packet]

    def _continuous_3d(
        self, temperature: float, pressure: float, humidity: float
    ) -> MeasurementResult:
        """The pending records as the reflector positions of ``MultiMeasResultT`` (or
        ``MultiMeasResult2T`` with extended statistics)."""
        extended = self.settings.extended_statistics(stationary=False)
        records: list[dict[str, Value]] = []
        for value in self._pending:
            record: dict[str, Value] = {
                "status": value.status,
                "lTime1": value.time_s,
                "lTime2": value.time_us,
                **_named("dVal", value.position),
            }
            if extended:
                record |= _named("dAprioriStd", value.position_std_dev)
                record["dAprioriStdTotal"] = value.position_std_dev_total
            records.append(record)
        fields: dict[str, Value] = {
            "lNumberOfResults": len(records),
            "measMode": MeasMode.CONTINUOUS_TIME,
            "dTemperature": temperature,
            "dPressure": pressure,
            "dHumidity": humidity,
        }
        packet_type = DataType.MULTI_MEAS_RESULT_2 if extended else DataType.MULTI_MEAS_RESULT
        return _result(packet_type, fields, records)


def _result(
    packet_type: int, fields: Mapping[str, Value], records: Sequence[Mapping[str, Value]] = ()
) -> MeasurementResult:
    """An AllOK result packet with every field of its layout (those not given are zero)."""
    spec = RESULTS[packet_type]
    full_records = tuple(
        {**spec.record.defaults(), **record} for record in records if spec.record is not None
    )
    return MeasurementResult(
        packet_type, ResultStatus.ALL_OK, {**spec.fixed.defaults(), **fields}, full_records
    )


def _named(
    prefix: str, values: Sequence[float], *, first: int = 1, suffixes: str | None = None
) -> dict[str, Value]:
    """``{prefix1: v0, prefix2: v1, ...}`` (or ``prefixX``, ``prefixY``, ... with suffixes)."""
    keys = suffixes if suffixes is not None else [str(first + k) for k in range(len(values))]
    return {prefix + key: float(v) for key, v in zip(keys, values, strict=True)}


def direction_hz_vt(position: FloatArray) -> tuple[float, float]:
    """Horizontal angle and zenith angle of a point, radians (*unverified* convention).

    ``Hz = atan2(y, x)``, counter-clockwise from the tracker's x axis;
    ``V = atan2(sqrt(x^2 + y^2), z)``, from the zenith (the tracker's z axis).
    """
    x, y, z = (float(v) for v in position[:3])
    return math.atan2(y, x), math.atan2(math.hypot(x, y), z)


@dataclass(slots=True)
class _Refused:
    """A second client: answered once with MULTI_CONNECTIONS_NOT_ALLOWED, then closed."""

    sock: socket.socket
    close_at_s: float
    received: bytes = b""
    answered: bool = False


class EmsconEmulator(EmulatorBase):
    """An emScon tracker serving :class:`TrackerSession` over TCP, one client at a time.

    Parameters
    ----------
    source : TrackerMeasurementSource
        What the tracker measures.
    config : EmsconEmulatorConfig

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(
        self, source: TrackerMeasurementSource, config: EmsconEmulatorConfig | None = None
    ) -> None:
        super().__init__()
        self.config = config or EmsconEmulatorConfig()
        self._session = TrackerSession(self.config, source)
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._received = b""
        self._refused: list[_Refused] = []
        self._stalled = False
        self._drop_requested = False
        self._outbox: list[bytes] = []
        self._connections_accepted = 0
        self._connections_refused = 0
        self._malformed_commands = 0

    # --- lifecycle ---------------------------------------------------------------------

    def _open(self) -> list[Worker]:
        """Bind the server; its thread."""
        listener = self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.config.host, self.config.port))
        listener.listen(4)
        return [("emscon-emulator", self._serve)]

    def _release(self) -> None:
        self._drop_client(reset=False)
        for refused in self._refused:
            refused.sock.close()
        self._refused = []
        if self._listener is not None:
            self._listener.close()

    # --- state -------------------------------------------------------------------------

    @property
    def address(self) -> Address:
        """``(host, port)`` the server listens on."""
        return self._address_of(self._listener)

    @property
    def session(self) -> TrackerSession:
        """The tracker state machine; the server thread changes it (tests read it)."""
        return self._session

    @property
    def measuring(self) -> bool:
        """True while a client's measurement runs."""
        with self._lock:
            return self._session.measuring

    def stats(self) -> EmsconEmulatorStats:
        with self._lock:
            s = self._session
            return EmsconEmulatorStats(
                connections_accepted=self._connections_accepted,
                connections_refused=self._connections_refused,
                commands=s.commands,
                unknown_commands=s.unknown_commands,
                not_implemented=s.not_implemented,
                rejected_commands=s.rejected_commands,
                malformed_commands=self._malformed_commands,
                results_sent=s.results_sent,
                packets_sent=s.packets_sent,
                results_skipped=s.results_skipped,
                late_results=s.late_results,
                beam_breaks=s.beam_breaks,
            )

    # --- fault hooks -------------------------------------------------------------------

    def stall(self) -> None:
        """Send nothing more on the current connection (or the next one, if there is
        none) and keep it open; the stall ends when that client disconnects."""
        with self._lock:
            self._stalled = True

    def drop_connection(self) -> None:
        """Close the current client's connection with a reset."""
        with self._lock:
            self._drop_requested = True

    def inject_bytes(self, data: bytes) -> None:
        """Send ``data`` as it is to the current client, between two packets."""
        with self._lock:
            self._outbox.append(bytes(data))

    def reject_command(self, command: int, status: int) -> None:
        """Answer every later ``command`` with ``status`` (and ignore it)."""
        with self._lock:
            self._session.rejections[command] = status

    def skip_next(self, count: int = 1) -> None:
        """The next ``count`` records are measured but never sent."""
        with self._lock:
            self._session.skip_next(count)

    # --- server thread -----------------------------------------------------------------

    def _serve(self) -> None:
        listener = self._listener
        assert listener is not None
        while not self._stop.is_set():
            with self._lock:
                next_due_s = None if self._stalled else self._session.next_due_s()
            timeout_s = _POLL_S
            if next_due_s is not None:
                timeout_s = min(_POLL_S, max(0.0, next_due_s - time.monotonic()))
            client = self._client
            watched = [listener, *([client] if client is not None else [])]
            watched += [refused.sock for refused in self._refused]
            readable, _, _ = select.select(watched, [], [], timeout_s)
            if client is not None and client in readable:
                self._read_client(client)
            for refused in list(self._refused):
                if refused.sock in readable:
                    self._read_refused(refused)
            if listener in readable:
                self._accept(listener)
            self._apply_faults()
            if self._client is not None:
                with self._lock:
                    replies = [] if self._stalled else self._session.due(time.monotonic())
                self._send(replies)
            self._expire_refused()

    def _accept(self, listener: socket.socket) -> None:
        self._notice_hang_up()
        try:
            sock, _ = listener.accept()
        except OSError as err:
            _log.debug("emscon emulator: accept failed: %s", err)
            return
        sock.settimeout(_SEND_TIMEOUT_S)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            if self._client is None:
                self._client = sock
                self._received = b""
                self._connections_accepted += 1
                return
            self._connections_refused += 1
        self._refused.append(_Refused(sock, time.monotonic() + _REFUSED_LINGER_S))

    def _read_client(self, client: socket.socket) -> None:
        try:
            chunk = client.recv(_RECV_BYTES)
        except OSError:
            chunk = b""
        if not chunk:
            self._drop_client(reset=False)
            return
        self._received += chunk
        while self._client is not None:
            try:
                command, used = decode_command(self._received)
            except EmsconCodecError as err:
                _log.debug("emscon emulator: malformed command, closing: %s", err)
                with self._lock:
                    self._malformed_commands += 1
                self._drop_client(reset=False)
                return
            if command is None:
                return
            self._received = self._received[used:]
            with self._lock:
                replies = self._session.handle(command, time.monotonic())
                if self._stalled:
                    replies = []
            self._send(replies)

    def _notice_hang_up(self) -> None:
        """Read what the current client has already sent, so that a client that has just
        closed (a reconnect: its last command, then EOF, then the new connection) is gone
        before a new one is judged."""
        for _ in range(_HANG_UP_READS):
            client = self._client
            if client is None or not select.select([client], [], [], 0.0)[0]:
                return
            self._read_client(client)

    def _read_refused(self, refused: _Refused) -> None:
        try:
            chunk = refused.sock.recv(_RECV_BYTES)
        except OSError:
            chunk = b""
        if not chunk:
            self._close_refused(refused)
            return
        if refused.answered:
            return
        refused.received += chunk
        try:
            command, _ = decode_command(refused.received)
        except EmsconCodecError:
            self._close_refused(refused)
            return
        if command is None:
            return
        refused.answered = True
        answer = command_answer(_command_code(command), MULTI_CONNECTIONS_NOT_ALLOWED)
        try:
            refused.sock.sendall(encode_reply(answer))
            refused.sock.shutdown(socket.SHUT_WR)
        except OSError:
            self._close_refused(refused)

    def _close_refused(self, refused: _Refused) -> None:
        refused.sock.close()
        self._refused.remove(refused)

    def _expire_refused(self) -> None:
        now_s = time.monotonic()
        for refused in list(self._refused):
            if now_s >= refused.close_at_s:
                self._close_refused(refused)

    def _apply_faults(self) -> None:
        with self._lock:
            drop, self._drop_requested = self._drop_requested, False
            outbox, self._outbox = self._outbox, []
        client = self._client
        if client is None:
            return
        for data in outbox:
            try:
                client.sendall(data)
            except OSError:
                self._drop_client(reset=False)
                return
        if drop:
            self._drop_client(reset=True)

    def _send(self, replies: list[ReplyMessage]) -> None:
        client = self._client
        if client is None:
            return
        step = self.config.chunk_bytes
        try:
            for reply in replies:
                packet = encode_reply(reply)
                if step is None:
                    client.sendall(packet)
                    continue
                for start in range(0, len(packet), step):
                    client.sendall(packet[start : start + step])
        except OSError as err:  # the client went away or stopped reading
            _log.debug("emscon emulator: send failed, dropping the client: %s", err)
            self._drop_client(reset=False)

    def _drop_client(self, *, reset: bool) -> None:
        with self._lock:
            client, self._client = self._client, None
            self._session.disconnect()
            self._stalled = False
            self._received = b""
        if client is None:
            return
        if reset:
            # SO_LINGER on with a zero timeout: close() sends RST instead of FIN.
            client.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        client.close()
