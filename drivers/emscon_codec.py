"""Leica emScon TPI codec: the packets of an emScon session, bytes <-> dataclasses.

The commands of a 6DoF continuous session and its ``ProbeContinuousResultT`` have their own
message classes; every other command travels as :class:`OtherCommand` (its code and raw
parameters) and every answer as :class:`CommandAnswer` (its raw payload, unpacked with
:func:`answer_fields` by the layout table of :mod:`ftbridge.drivers.emscon_commands`,
packed with :func:`command_answer`); the other result packets (single point, continuous
3D, 6D stationary, nivel, reflector and probe position) decode into
:class:`MeasurementResult` by the same table.

Pure functions over bytes: no sockets, no clocks. A driver (client side) sends commands
with :func:`encode_command` and reads the tracker's packets with :func:`decode_reply`; an
emulator (tracker side) does the opposite with :func:`decode_command` and
:func:`encode_reply`. Both decoders follow the pymodbus framer pattern
``decode(buffer) -> (message | None, bytes_consumed)``: a partial TCP read is normal and
returns ``(None, 0)`` until a whole packet is in the buffer.

Source of the layouts
---------------------
``ES_C_API_Def.h`` and ``Enum.h`` of the emScon TPI/SDK V3.6 (Leica Geosystems), as
mirrored in the open-source client ``beckjac/emscon_ros`` (``include/emscon_ros/``). The
header packs every struct to 4 bytes (``#pragma pack(push, 4)``); ``long``, ``int``,
``ES_BOOL`` (``typedef int``) and every ``enum`` are 32-bit, ``double`` is 64-bit. With
4-byte packing a ``double`` needs only 4-byte alignment, and every member is 4 or 8 bytes
long, so **no layout below has padding**; the ``struct`` formats use ``'<'`` (little-endian,
standard sizes, no alignment) and match the C layout byte for byte.

``lPacketSize`` counts the whole packet, header included (the SDK sets it to
``sizeof(<command struct>)`` and rejects a packet whose size differs from the bytes read).

Layouts (offset: C member, format, bytes)
-----------------------------------------
``PacketHeaderT`` (8 B, ``'<ii'``): 0 ``lPacketSize`` i32, 4 ``type`` (``ES_DataType``) i32.

``BasicCommandCT`` (12 B, ``'<iii'``): 0 header (8), 8 ``command`` (``ES_Command``) i32.
``StartMeasurementCT`` and ``StopMeasurementCT`` are exactly this.

``BasicCommandRT`` (16 B, ``'<iiii'``), the answer to every command: 0 header, 8 ``command``,
12 ``status`` (``ES_ResultStatus``). Answers of Get-commands carry more bytes after it.

``SetUnitsCT`` (32 B, ``'<iii5i'``): 0 header, 8 ``command`` = 5, then ``SystemUnitsDataT``:
12 ``lenUnitType``, 16 ``angUnitType``, 20 ``tempUnitType``, 24 ``pressUnitType``,
28 ``humUnitType`` (all enums, i32).

``SetMeasurementModeCT`` (16 B, ``'<iiii'``): 0 header, 8 ``command`` = 24,
12 ``measMode`` (``ES_MeasMode``) i32.

``SetContinuousTimeModeParamsCT`` (28 B, ``'<iii4i'``): 0 header, 8 ``command`` = 30, then
``ContinuousTimeModeDataT``: 12 ``lTimeSeparation`` (ms) i32, 16 ``lNumberOfPoints``
(0 = endless) i32, 20 ``bUseRegion`` (``ES_BOOL``) i32, 24 ``regionType`` (``ES_RegionType``) i32.

``ErrorResponseT`` (16 B, ``'<iiii'``), data type 1 (unsolicited, e.g. on a beam break):
0 header, 8 ``command``, 12 ``status``.

``SystemStatusChangeT`` (12 B, ``'<iii'``), data type 8: 0 header,
8 ``systemStatusChange`` (``ES_SystemStatusChange``) i32.

``ProbeContinuousResultT`` header part (68 B, ``'<11i3d'``), data type 5:

====== ============================ ====== =====
offset member                       format bytes
====== ============================ ====== =====
0      packetHeader.lPacketSize     i32    4
4      packetHeader.type            i32    4
8      status (``ES_ResultStatus``) i32    4
12     lNumberOfResults             i32    4
16     measMode                     i32    4
20     bIsTryMode                   i32    4
24     iInternalProbeId             i32    4
28     iFieldNumber                 i32    4
32     tipStatus                    i32    4
36     iInternalTipAdapterId        i32    4
40     iTipAdapterInterface         i32    4
44     dTemperature                 f64    8
52     dPressure                    f64    8
60     dHumidity                    f64    8
====== ============================ ====== =====

followed by ``lNumberOfResults`` ``ProbeMeasValueT`` records (212 B each, ``'<5i24d'``),
record ``k`` at packet offset ``68 + 212 k``, so ``lPacketSize = 68 + 212 N``:

====== ================================================== ====== =====
offset member                                             format bytes
====== ================================================== ====== =====
0      status (``ES_MeasurementStatus``)                  i32    4
4      triggerStatus (``ES_TriggerStatus``)               i32    4
8      lRotationStatus (bit field, see RotationStatus)    i32    4
12     lTime1                                             i32    4
16     lTime2                                             i32    4
20     dPosition1, dPosition2, dPosition3                 3 f64  24
44     dStdDevPosition1, 2, 3                             3 f64  24
68     dStdDevPositionTotal                               f64    8
76     dCovarPosition12, 13, 23                           3 f64  24
100    dQuaternion0, 1, 2, 3                              4 f64  32
132    dRotationAngleX, Y, Z                              3 f64  24
156    dStdDevRotationAngleX, Y, Z                        3 f64  24
180    dStdDevRotationAngleTotal                          f64    8
188    dCovarRotationAngleXY, XZ, YZ                      3 f64  24
====== ================================================== ====== =====

Values in a result are in the units last set with ``ES_C_SetUnits``; the decoder never
converts them. :func:`length_scale_to_metres`, :func:`angle_scale_to_radians` and
:func:`position_in_metres` do.

Not from the header (*unverified*; see the named constants): the meaning of ``lTime1`` /
``lTime2`` as seconds / microseconds, the bit positions of the rotation-status bit field
(the header declares ``unsigned`` bit fields; positions assume LSB-first allocation as
MSVC and GCC do on little-endian targets) and the packet-size limit of this decoder.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from ftbridge.drivers.emscon_commands import COMMANDS, RESULTS, RETURN_DATA_SIZE, Value
from ftbridge.errors import FtBridgeError

# ---------------------------------------------------------------------------------------
# Wire layouts: each written exactly once (see the module docstring for offsets).

PACKET_HEADER = struct.Struct("<ii")
RETURN_DATA_T = struct.Struct("<iii")
BASIC_COMMAND_CT = struct.Struct("<iii")
BASIC_COMMAND_RT = struct.Struct("<iiii")
SET_UNITS_CT = struct.Struct("<iii5i")
SET_MEASUREMENT_MODE_CT = struct.Struct("<iiii")
SET_CONTINUOUS_TIME_MODE_PARAMS_CT = struct.Struct("<iii4i")
ERROR_RESPONSE_T = struct.Struct("<iiii")
SYSTEM_STATUS_CHANGE_T = struct.Struct("<iii")
PROBE_CONTINUOUS_RESULT_HEADER = struct.Struct("<11i3d")
PROBE_MEAS_VALUE_T = struct.Struct("<5i24d")
#: The first members of ``ProbeContinuousResultT``: size, type, status, lNumberOfResults.
PROBE_CONTINUOUS_RESULT_PREFIX = struct.Struct("<iiii")

#: Largest ``lPacketSize`` this decoder accepts. A project limit, *unverified* against the
#: protocol: the biggest packets the SDK defines (still images) are not used here, and a
#: 6DoF continuous packet at 1 kHz and 3 packets/s is about 70 kB.
MAX_PACKET_SIZE = 4 * 1024 * 1024

#: ``lTime2`` ticks per ``lTime1`` tick: *unverified* (the header leaves both fields
#: undocumented; seconds and microseconds per docs/protocols.md).
TIME2_TICKS_PER_TIME1 = 1_000_000

# ---------------------------------------------------------------------------------------
# Enumerations (values from ES_C_API_Def.h / Enum.h, TPI 3.6). Message fields hold plain
# ints so that a value the table does not know still decodes; these name the known ones.


class DataType(IntEnum):
    """``ES_DataType``: the ``type`` field of every packet header."""

    COMMAND = 0
    ERROR = 1
    SINGLE_MEAS_RESULT = 2
    MULTI_MEAS_RESULT = 3
    STATIONARY_PROBE_MEAS_RESULT = 4
    CONTINUOUS_PROBE_MEAS_RESULT = 5
    NIVEL_RESULT = 6
    REFLECTOR_POS_RESULT = 7
    SYSTEM_STATUS_CHANGE = 8
    SINGLE_MEAS_RESULT_2 = 9
    MULTI_MEAS_RESULT_2 = 10
    PROBE_POS_RESULT = 11


class CommandCode(IntEnum):
    """``ES_Command``: the commands named in code (every command and its layouts is in
    :data:`ftbridge.drivers.emscon_commands.COMMANDS`)."""

    EXIT_APPLICATION = 0
    GET_SYSTEM_STATUS = 1
    GET_TRACKER_STATUS = 2
    SET_UNITS = 5
    GET_UNITS = 6
    INITIALIZE = 7
    SET_ENVIRONMENT_PARAMS = 20
    GET_ENVIRONMENT_PARAMS = 21
    SET_MEASUREMENT_MODE = 24
    GET_MEASUREMENT_MODE = 25
    SET_COORDINATE_SYSTEM_TYPE = 26
    SET_STATIONARY_MODE_PARAMS = 28
    GET_STATIONARY_MODE_PARAMS = 29
    SET_CONTINUOUS_TIME_MODE_PARAMS = 30
    GET_CONTINUOUS_TIME_MODE_PARAMS = 31
    SET_REFLECTOR = 40
    GET_REFLECTOR = 41
    GET_REFLECTORS = 42
    SET_SYSTEM_SETTINGS = 47
    START_MEASUREMENT = 49
    START_NIVEL_MEASUREMENT = 51
    STOP_MEASUREMENT = 52
    CHANGE_FACE = 53
    GO_BIRD_BATH = 54
    POINT_LASER = 58
    GO_LAST_MEASURED_POINT = 62
    FIND_REFLECTOR = 63
    GET_DIRECTION = 66
    CALL_ORIENT_TO_GRAVITY = 67
    SET_STATISTIC_MODE = 80
    GET_STATISTIC_MODE = 81
    GET_FACE = 98
    GET_PROBES = 103
    GET_PROBE = 104
    GET_TIP_ADAPTERS = 105
    GET_TIP_ADAPTER = 106
    GET_MEASUREMENT_PROBE_INFO = 119
    SET_LONG_SYSTEM_PARAMETER = 120
    GET_LONG_SYSTEM_PARAMETER = 121
    GET_MEASUREMENT_STATUS_INFO = 122
    GET_CURRENT_PRISM_POSITION = 124
    SET_DOUBLE_SYSTEM_PARAMETER = 125
    GET_DOUBLE_SYSTEM_PARAMETER = 126
    RESTORE_STARTUP_CONDITIONS = 134
    SET_TIP_ADAPTER = 137
    GET_SYSTEM_SOFTWARE_VERSION = 142


class MeasMode(IntEnum):
    """``ES_MeasMode``."""

    STATIONARY = 0
    CONTINUOUS_TIME = 1
    CONTINUOUS_DISTANCE = 2
    GRID = 3
    SPHERE_CENTER = 4
    CIRCLE_CENTER = 5
    SIX_D_STATIONARY = 6
    SIX_D_CONTINUOUS_TIME = 7
    SIX_D_CONTINUOUS_DISTANCE = 8
    SIX_D_GRID = 9
    SIX_D_SPHERE_CENTER = 10
    SIX_D_CIRCLE_CENTER = 11


class ResultStatus(IntEnum):
    """``ES_ResultStatus``: the values a 6DoF continuous session meets (a subset)."""

    ALL_OK = 0
    SERVER_BUSY = 1
    NOT_IMPLEMENTED = 2
    WRONG_PARAMETER = 3
    WRONG_PARAMETER_1 = 4
    WRONG_PARAMETER_2 = 5
    WRONG_PARAMETER_3 = 6
    WRONG_PARAMETER_4 = 7
    WRONG_PARAMETER_5 = 8
    NO_TP_FOUND = 26
    NO_LAST_MEASURED_POINT = 28
    NO_NIVEL = 31
    USAGE_CONFLICT = 35
    UNKNOWN = 36
    NO_TRACKER_CONNECTED = 38
    TRACKER_NOT_INITIALIZED = 39
    NO_MEASUREMENT_CAMERA = 67
    NO_MEASUREMENT_PROBE = 75
    NO_ACTIVE_MEASUREMENT_PROBE = 76
    SIX_D_MODE_NOT_ALLOWED = 92
    BAD_6D_RESULT = 93
    SIX_D_MEASUREMENT_FACE_2_NOT_ALLOWED = 97
    MEASUREMENT_STATUS_NOT_READY = 10004
    NO_STATIONARY_RESULT = 10009
    SENSOR_NOT_LEVELED = 10010
    MULTI_CONNECTIONS_NOT_ALLOWED = 10011
    SENSOR_NOT_WARMED_UP = 10012
    SENSOR_NOT_STABLE = 10013
    SYSTEM_NOT_READY_FOR_MEASUREMENT = 10014


class SystemStatusChangeCode(IntEnum):
    """``ES_SystemStatusChange``: the events a 6DoF continuous session meets (a subset)."""

    DISTANCE_SET = 0
    LASER_WARMED_UP = 1
    ENVIRONMENT_PARAMS_CHANGED = 2
    REFRACTION_PARAMS_CHANGED = 3
    SEARCH_PARAMS_CHANGED = 4
    ADM_PARAMS_CHANGED = 5
    UNITS_CHANGED = 6
    REFLECTOR_CHANGED = 7
    SYSTEM_SETTINGS_CHANGED = 8
    TEMPERATURE_RANGE_CHANGED = 9
    CAMERA_PARAMS_CHANGED = 10
    COMPENSATION_CHANGED = 11
    COORDINATE_SYSTEM_TYPE_CHANGED = 12
    BOX_REGION_PARAMS_CHANGED = 13
    SPHERE_REGION_PARAMS_CHANGED = 14
    STATION_ORIENTATION_PARAMS_CHANGED = 15
    TRANSFORMATION_PARAMS_CHANGED = 16
    MEASUREMENT_MODE_CHANGED = 17
    STATIONARY_MODE_PARAMS_CHANGED = 18
    CONTINUOUS_TIME_MODE_PARAMS_CHANGED = 19
    CONTINUOUS_DISTANCE_MODE_PARAMS_CHANGED = 20
    GRID_MODE_PARAMS_CHANGED = 21
    CIRCLE_CENTER_MODE_PARAMS_CHANGED = 22
    SPHERE_CENTER_MODE_PARAMS_CHANGED = 23
    STATISTIC_MODE_CHANGED = 24
    MEAS_STATUS_NOT_READY = 25
    MEAS_STATUS_BUSY = 26
    MEAS_STATUS_READY = 27
    MEASUREMENT_COUNT_REACHED = 28
    TRIGGER_SOURCE_CHANGED = 29
    IS_FACE_1 = 30
    IS_FACE_2 = 31
    MEASUREMENT_CAMERA_MODE_CHANGED = 35
    PROBE_CHANGED = 36
    TIP_CHANGED = 37
    EXTERN_TRIGGER_PARAMS_CHANGED = 41
    MEAS_STATUS_6D_STATUS_INVALID = 99
    LASER_NOT_STABILIZED = 146
    INITIALIZATION_STATUS_CHANGED = 151
    TP_CONNECTION_CLOSING = 997
    SERVER_CLOSING = 998
    SERVER_STARTED = 999


class MeasurementStatus(IntEnum):
    """``ES_MeasurementStatus`` of one continuous record."""

    ALL_OK = 0
    SPEED_WARNING = 1
    SPEED_EXCEEDED = 2
    PRISM_ERROR = 3
    TRIGGER_TIME_VIOLATION = 4


class TriggerStatus(IntEnum):
    """``ES_TriggerStatus``: the probe's trigger button."""

    NOT_PRESSED = 0
    PRESSED = 1


class MeasurementTipStatus(IntEnum):
    """``ES_MeasurementTipStatus``."""

    TIP_OK = 0
    UNKNOWN_TIP = 1
    MULTIPLE_TIPS_ATTACHED = 2


class RegionType(IntEnum):
    """``ES_RegionType``."""

    SPHERE = 0
    BOX = 1


class LengthUnit(IntEnum):
    """``ES_LengthUnit``."""

    METRE = 0
    MILLIMETRE = 1
    MICRON = 2
    FOOT = 3
    YARD = 4
    INCH = 5


class AngleUnit(IntEnum):
    """``ES_AngleUnit``."""

    RADIAN = 0
    DEGREE = 1
    GON = 2


class TemperatureUnit(IntEnum):
    """``ES_TemperatureUnit``."""

    CELSIUS = 0
    FAHRENHEIT = 1


class PressureUnit(IntEnum):
    """``ES_PressureUnit``."""

    MBAR = 0
    HECTOPASCAL = 1
    KILOPASCAL = 2
    MM_HG = 3
    PSI = 4
    IN_H2O = 5
    IN_HG = 6


class HumidityUnit(IntEnum):
    """``ES_HumidityUnit``."""

    RELATIVE_HUMIDITY = 0


# ---------------------------------------------------------------------------------------
# Rotation status bit field (``struct RotationStatus`` inside ``lRotationStatus``).
# Bit positions *unverified*: LSB-first allocation of the declared ``unsigned`` bit fields.

ROTATION_STATUS_6D_VALID_BIT = 0
ROTATION_ERROR_6D_BIT = 1
ROTATION_NOT_ENOUGH_LEDS_BIT = 2
ROTATION_RMS_TOO_HIGH_BIT = 3
ROTATION_ANGLE_OUT_OF_RANGE_BIT = 4
ROTATION_FROZEN_6D_VALUES_BIT = 5
ROTATION_DISTANCE_OUT_OF_RANGE_BIT = 6
ROTATION_LEFT_RIGHT_SHIFT, ROTATION_LEFT_RIGHT_MASK = 8, 0b111
ROTATION_UP_DOWN_SHIFT, ROTATION_UP_DOWN_MASK = 11, 0b111
ROTATION_GOOD_GAUGE_SHIFT, ROTATION_GOOD_GAUGE_MASK = 14, 0b11
ROTATION_FACE_2_BIT = 16


@dataclass(frozen=True, slots=True)
class RotationStatus:
    """The flags packed in ``ProbeMeasValueT.lRotationStatus``.

    ``not_enough_leds`` is the normal event of a probe turned too far from the camera; it
    is not an error of the link.
    """

    status_6d_valid: bool = False
    error_6d: bool = False
    not_enough_leds: bool = False
    rms_too_high: bool = False
    angle_out_of_range: bool = False
    frozen_6d_values: bool = False
    distance_out_of_range: bool = False
    left_right: int = 0
    up_down: int = 0
    good_gauge: int = 0
    face_2: bool = False

    @property
    def pose_usable(self) -> bool:
        """True when the 6D status is valid and no flag says the orientation is bad."""
        return self.status_6d_valid and not (
            self.error_6d
            or self.not_enough_leds
            or self.rms_too_high
            or self.angle_out_of_range
            or self.frozen_6d_values
            or self.distance_out_of_range
        )


# A tracker repeats a handful of status words, and its records come at up to 1000 Hz: each
# word is split once (3.5 us a record on this machine, 0.1 us from the cache).
@functools.lru_cache(maxsize=256)
def decode_rotation_status(raw: int) -> RotationStatus:
    """Split a raw ``lRotationStatus`` into its flags (reserved bits are ignored)."""

    def flag(bit: int) -> bool:
        return bool((raw >> bit) & 1)

    return RotationStatus(
        status_6d_valid=flag(ROTATION_STATUS_6D_VALID_BIT),
        error_6d=flag(ROTATION_ERROR_6D_BIT),
        not_enough_leds=flag(ROTATION_NOT_ENOUGH_LEDS_BIT),
        rms_too_high=flag(ROTATION_RMS_TOO_HIGH_BIT),
        angle_out_of_range=flag(ROTATION_ANGLE_OUT_OF_RANGE_BIT),
        frozen_6d_values=flag(ROTATION_FROZEN_6D_VALUES_BIT),
        distance_out_of_range=flag(ROTATION_DISTANCE_OUT_OF_RANGE_BIT),
        left_right=(raw >> ROTATION_LEFT_RIGHT_SHIFT) & ROTATION_LEFT_RIGHT_MASK,
        up_down=(raw >> ROTATION_UP_DOWN_SHIFT) & ROTATION_UP_DOWN_MASK,
        good_gauge=(raw >> ROTATION_GOOD_GAUGE_SHIFT) & ROTATION_GOOD_GAUGE_MASK,
        face_2=flag(ROTATION_FACE_2_BIT),
    )


def encode_rotation_status(status: RotationStatus) -> int:
    """Pack flags into a raw ``lRotationStatus`` (the inverse of :func:`decode_rotation_status`).

    Raises
    ------
    EmsconCodecError
        If a multi-bit field does not fit its width.
    """
    fields = (
        ("left_right", status.left_right, ROTATION_LEFT_RIGHT_MASK),
        ("up_down", status.up_down, ROTATION_UP_DOWN_MASK),
        ("good_gauge", status.good_gauge, ROTATION_GOOD_GAUGE_MASK),
    )
    for name, value, mask in fields:
        if not 0 <= value <= mask:
            raise EmsconCodecError(f"rotation status {name}={value} outside 0..{mask}")
    flags = (
        (status.status_6d_valid, ROTATION_STATUS_6D_VALID_BIT),
        (status.error_6d, ROTATION_ERROR_6D_BIT),
        (status.not_enough_leds, ROTATION_NOT_ENOUGH_LEDS_BIT),
        (status.rms_too_high, ROTATION_RMS_TOO_HIGH_BIT),
        (status.angle_out_of_range, ROTATION_ANGLE_OUT_OF_RANGE_BIT),
        (status.frozen_6d_values, ROTATION_FROZEN_6D_VALUES_BIT),
        (status.distance_out_of_range, ROTATION_DISTANCE_OUT_OF_RANGE_BIT),
        (status.face_2, ROTATION_FACE_2_BIT),
    )
    raw = sum(1 << bit for is_set, bit in flags if is_set)
    raw |= status.left_right << ROTATION_LEFT_RIGHT_SHIFT
    raw |= status.up_down << ROTATION_UP_DOWN_SHIFT
    raw |= status.good_gauge << ROTATION_GOOD_GAUGE_SHIFT
    return raw


# ---------------------------------------------------------------------------------------
# Errors


class EmsconCodecError(FtBridgeError, ValueError):
    """A packet is malformed, or a message cannot be represented on the wire."""


# ---------------------------------------------------------------------------------------
# Messages from the client to the tracker


@dataclass(frozen=True, slots=True)
class SetUnits:
    """``ES_C_SetUnits``: units of every later result and parameter."""

    length_unit: int = LengthUnit.METRE
    angle_unit: int = AngleUnit.RADIAN
    temperature_unit: int = TemperatureUnit.CELSIUS
    pressure_unit: int = PressureUnit.MBAR
    humidity_unit: int = HumidityUnit.RELATIVE_HUMIDITY


@dataclass(frozen=True, slots=True)
class SetMeasurementMode:
    """``ES_C_SetMeasurementMode``; ``mode`` is an :class:`MeasMode` value."""

    mode: int


@dataclass(frozen=True, slots=True)
class SetContinuousTimeModeParams:
    """``ES_C_SetContinuousTimeModeParams``.

    ``time_separation_ms`` is the period between records; ``number_of_points`` 0 measures
    until ``ES_C_StopMeasurement``.
    """

    time_separation_ms: int
    number_of_points: int = 0
    use_region: bool = False
    region_type: int = RegionType.SPHERE


@dataclass(frozen=True, slots=True)
class StartMeasurement:
    """``ES_C_StartMeasurement``."""


@dataclass(frozen=True, slots=True)
class StopMeasurement:
    """``ES_C_StopMeasurement``."""


@dataclass(frozen=True, slots=True)
class OtherCommand:
    """A command this codec does not model: its code and the raw bytes after it."""

    command: int
    parameters: bytes = b""


#: Commands :func:`decode_command` turns into their own message class.
MODELLED_COMMANDS = frozenset(
    {
        CommandCode.SET_UNITS,
        CommandCode.SET_MEASUREMENT_MODE,
        CommandCode.SET_CONTINUOUS_TIME_MODE_PARAMS,
        CommandCode.START_MEASUREMENT,
        CommandCode.STOP_MEASUREMENT,
    }
)

CommandMessage = (
    SetUnits
    | SetMeasurementMode
    | SetContinuousTimeModeParams
    | StartMeasurement
    | StopMeasurement
    | OtherCommand
)

# ---------------------------------------------------------------------------------------
# Messages from the tracker to the client


@dataclass(frozen=True, slots=True)
class CommandAnswer:
    """``BasicCommandRT``: the echo of a command with its ``ES_ResultStatus``.

    ``payload`` holds the bytes a Get-command answer carries after the status.
    """

    command: int
    status: int
    payload: bytes = b""


@dataclass(frozen=True, slots=True)
class ErrorResponse:
    """``ErrorResponseT`` (data type 1), sent unsolicited, e.g. when the beam breaks."""

    command: int
    status: int


@dataclass(frozen=True, slots=True)
class SystemStatusChange:
    """``SystemStatusChangeT`` (data type 8); ``code`` is a :class:`SystemStatusChangeCode`."""

    code: int


@dataclass(frozen=True, slots=True)
class ProbeMeasValue:
    """One ``ProbeMeasValueT`` record of a continuous 6DoF packet, in the units set last.

    ``time_s`` and ``time_us`` are ``lTime1`` and ``lTime2`` (seconds and microseconds:
    *unverified*). ``quaternion_wxyz`` is ``dQuaternion0..3``, scalar first. Covariances
    are ordered (12, 13, 23) for the position and (XY, XZ, YZ) for the rotation angles.
    """

    status: int
    trigger_status: int
    rotation_status: int
    time_s: int
    time_us: int
    position: tuple[float, float, float]
    position_std_dev: tuple[float, float, float]
    position_std_dev_total: float
    position_covariance: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    rotation_angles: tuple[float, float, float]
    rotation_angle_std_dev: tuple[float, float, float]
    rotation_angle_std_dev_total: float
    rotation_angle_covariance: tuple[float, float, float]

    @property
    def rotation_flags(self) -> RotationStatus:
        """The flags of ``rotation_status``."""
        return decode_rotation_status(self.rotation_status)

    @property
    def timestamp_s(self) -> float:
        """Device time of the record, ``t = lTime1 + lTime2 / TIME2_TICKS_PER_TIME1``."""
        return self.time_s + self.time_us / TIME2_TICKS_PER_TIME1


@dataclass(frozen=True, slots=True)
class ContinuousProbeResult:
    """``ProbeContinuousResultT`` (data type 5) with its records.

    ``status`` is the packet's ``ES_ResultStatus``; temperature, pressure and humidity are
    in the units set last.
    """

    status: int
    measurement_mode: int
    is_try_mode: bool
    internal_probe_id: int
    field_number: int
    tip_status: int
    internal_tip_adapter_id: int
    tip_adapter_interface: int
    temperature: float
    pressure: float
    humidity: float
    values: tuple[ProbeMeasValue, ...]


@dataclass(frozen=True, slots=True)
class MeasurementResult:
    """A result packet other than the continuous 6DoF one: single point (data types 2, 9),
    continuous 3D (3, 10), 6DoF stationary (4), nivel (6), reflector position (7) and probe
    position (11).

    ``fields`` are the named members after ``ReturnDataT`` (layouts in
    :data:`ftbridge.drivers.emscon_commands.RESULTS`), ``records`` the ``MeasValueT`` /
    ``MeasValue2T`` records of a continuous 3D packet (empty otherwise); values are in the
    units set last.
    """

    packet_type: int
    status: int
    fields: Mapping[str, Value]
    records: tuple[Mapping[str, Value], ...] = ()


@dataclass(frozen=True, slots=True)
class UnhandledPacket:
    """A packet of a data type this codec does not model, kept whole.

    Returning it keeps the stream in step; the SDK's own receiver ignores such packets too.
    """

    packet_type: int
    body: bytes


#: Data types :func:`decode_reply` turns into their own message class.
MODELLED_DATA_TYPES = frozenset(
    {
        DataType.COMMAND,
        DataType.ERROR,
        DataType.SYSTEM_STATUS_CHANGE,
        DataType.CONTINUOUS_PROBE_MEAS_RESULT,
        *RESULTS,
    }
)

ReplyMessage = (
    CommandAnswer
    | ErrorResponse
    | SystemStatusChange
    | ContinuousProbeResult
    | MeasurementResult
    | UnhandledPacket
)


def command_answer(
    code: int, status: int, values: Mapping[str, Value] | None = None
) -> CommandAnswer:
    """The answer to command ``code`` with its full answer layout (fields not in ``values``
    are zero). An unknown code gets a bare ``BasicCommandRT``.

    Raises
    ------
    EmsconCodecError
        If ``values`` names a field the answer does not have or a value does not fit.
    """
    spec = COMMANDS.get(code)
    if spec is None:
        if values:
            raise EmsconCodecError(f"command {code} is unknown: its answer has no fields")
        return CommandAnswer(code, status)
    try:
        return CommandAnswer(code, status, spec.answer.pack(values))
    except (KeyError, struct.error) as err:
        raise EmsconCodecError(f"cannot encode the answer to {spec.name}: {err}") from err


def answer_fields(answer: CommandAnswer) -> dict[str, Value] | None:
    """The named fields of an answer, or None when the command is unknown or the payload
    is not the size of its layout (a tracker of another protocol version)."""
    spec = COMMANDS.get(answer.command)
    if spec is None or len(answer.payload) != spec.answer.size:
        return None
    return spec.answer.unpack(answer.payload)


# ---------------------------------------------------------------------------------------
# Encoding


def encode_command(message: CommandMessage) -> bytes:
    """Encode a client-to-tracker command packet.

    Parameters
    ----------
    message : CommandMessage

    Returns
    -------
    bytes
        The whole packet, ``lPacketSize`` included.

    Raises
    ------
    EmsconCodecError
        If a field does not fit its 32-bit wire type.
    """
    data_type = DataType.COMMAND
    try:
        match message:
            case SetUnits():
                return SET_UNITS_CT.pack(
                    SET_UNITS_CT.size,
                    data_type,
                    CommandCode.SET_UNITS,
                    message.length_unit,
                    message.angle_unit,
                    message.temperature_unit,
                    message.pressure_unit,
                    message.humidity_unit,
                )
            case SetMeasurementMode():
                return SET_MEASUREMENT_MODE_CT.pack(
                    SET_MEASUREMENT_MODE_CT.size,
                    data_type,
                    CommandCode.SET_MEASUREMENT_MODE,
                    message.mode,
                )
            case SetContinuousTimeModeParams():
                return SET_CONTINUOUS_TIME_MODE_PARAMS_CT.pack(
                    SET_CONTINUOUS_TIME_MODE_PARAMS_CT.size,
                    data_type,
                    CommandCode.SET_CONTINUOUS_TIME_MODE_PARAMS,
                    message.time_separation_ms,
                    message.number_of_points,
                    int(message.use_region),
                    message.region_type,
                )
            case StartMeasurement():
                return BASIC_COMMAND_CT.pack(
                    BASIC_COMMAND_CT.size, data_type, CommandCode.START_MEASUREMENT
                )
            case StopMeasurement():
                return BASIC_COMMAND_CT.pack(
                    BASIC_COMMAND_CT.size, data_type, CommandCode.STOP_MEASUREMENT
                )
            case OtherCommand():
                if message.command in MODELLED_COMMANDS:
                    raise EmsconCodecError(
                        f"command {message.command} has its own message class; "
                        "OtherCommand is for the commands this codec does not model"
                    )
                size = BASIC_COMMAND_CT.size + len(message.parameters)
                _check_size_to_send(size)
                return BASIC_COMMAND_CT.pack(size, data_type, message.command) + message.parameters
    except struct.error as err:
        raise EmsconCodecError(f"cannot encode {message!r}: {err}") from err
    raise EmsconCodecError(f"not a command message: {message!r}")


def encode_reply(message: ReplyMessage) -> bytes:
    """Encode a tracker-to-client packet (answer, error, status change or result).

    Parameters
    ----------
    message : ReplyMessage

    Returns
    -------
    bytes
        The whole packet, ``lPacketSize`` included.

    Raises
    ------
    EmsconCodecError
        If a field does not fit its wire type or a tuple has the wrong length.
    """
    try:
        match message:
            case CommandAnswer():
                size = BASIC_COMMAND_RT.size + len(message.payload)
                _check_size_to_send(size)
                head = BASIC_COMMAND_RT.pack(
                    size, DataType.COMMAND, message.command, message.status
                )
                return head + message.payload
            case ErrorResponse():
                return ERROR_RESPONSE_T.pack(
                    ERROR_RESPONSE_T.size, DataType.ERROR, message.command, message.status
                )
            case SystemStatusChange():
                return SYSTEM_STATUS_CHANGE_T.pack(
                    SYSTEM_STATUS_CHANGE_T.size, DataType.SYSTEM_STATUS_CHANGE, message.code
                )
            case ContinuousProbeResult():
                return _encode_continuous_probe_result(message)
            case MeasurementResult():
                return _encode_measurement_result(message)
            case UnhandledPacket():
                if message.packet_type in MODELLED_DATA_TYPES:
                    raise EmsconCodecError(
                        f"data type {message.packet_type} has its own message class; "
                        "UnhandledPacket is for the data types this codec does not model"
                    )
                size = PACKET_HEADER.size + len(message.body)
                _check_size_to_send(size)
                return PACKET_HEADER.pack(size, message.packet_type) + message.body
    except (KeyError, struct.error) as err:
        raise EmsconCodecError(f"cannot encode {message!r}: {err}") from err
    raise EmsconCodecError(f"not a reply message: {message!r}")


def _encode_measurement_result(message: MeasurementResult) -> bytes:
    spec = RESULTS.get(message.packet_type)
    if spec is None:
        raise EmsconCodecError(f"data type {message.packet_type} is not a result packet")
    body = spec.fixed.pack(message.fields)
    if spec.record is None:
        if message.records:
            raise EmsconCodecError(f"{spec.name} carries no records")
        records = b""
    else:
        if message.fields.get("lNumberOfResults", 0) != len(message.records):
            raise EmsconCodecError(f"{spec.name}: lNumberOfResults must be the record count")
        records = b"".join(spec.record.pack(record) for record in message.records)
    size = RETURN_DATA_SIZE + len(body) + len(records)
    _check_size_to_send(size)
    return RETURN_DATA_T.pack(size, message.packet_type, message.status) + body + records


def _encode_continuous_probe_result(message: ContinuousProbeResult) -> bytes:
    # lPacketSize = 68 + 212 N
    count = len(message.values)
    size = PROBE_CONTINUOUS_RESULT_HEADER.size + count * PROBE_MEAS_VALUE_T.size
    _check_size_to_send(size)
    parts = [
        PROBE_CONTINUOUS_RESULT_HEADER.pack(
            size,
            DataType.CONTINUOUS_PROBE_MEAS_RESULT,
            message.status,
            count,
            message.measurement_mode,
            int(message.is_try_mode),
            message.internal_probe_id,
            message.field_number,
            message.tip_status,
            message.internal_tip_adapter_id,
            message.tip_adapter_interface,
            message.temperature,
            message.pressure,
            message.humidity,
        )
    ]
    for value in message.values:
        doubles = (
            *_exactly(value.position, 3, "position"),
            *_exactly(value.position_std_dev, 3, "position_std_dev"),
            value.position_std_dev_total,
            *_exactly(value.position_covariance, 3, "position_covariance"),
            *_exactly(value.quaternion_wxyz, 4, "quaternion_wxyz"),
            *_exactly(value.rotation_angles, 3, "rotation_angles"),
            *_exactly(value.rotation_angle_std_dev, 3, "rotation_angle_std_dev"),
            value.rotation_angle_std_dev_total,
            *_exactly(value.rotation_angle_covariance, 3, "rotation_angle_covariance"),
        )
        parts.append(
            PROBE_MEAS_VALUE_T.pack(
                value.status,
                value.trigger_status,
                value.rotation_status,
                value.time_s,
                value.time_us,
                *doubles,
            )
        )
    return b"".join(parts)


def _exactly(values: tuple[float, ...], length: int, name: str) -> tuple[float, ...]:
    if len(values) != length:
        raise EmsconCodecError(f"{name} needs {length} values, got {len(values)}")
    return values


def _check_size_to_send(size: int) -> None:
    if size > MAX_PACKET_SIZE:
        raise EmsconCodecError(f"packet of {size} bytes exceeds MAX_PACKET_SIZE {MAX_PACKET_SIZE}")


# ---------------------------------------------------------------------------------------
# Decoding


def decode_reply(buffer: bytes | bytearray | memoryview) -> tuple[ReplyMessage | None, int]:
    """Decode the first tracker-to-client packet at the start of ``buffer``.

    Parameters
    ----------
    buffer : bytes-like
        Bytes received so far; may hold a partial packet or several packets.

    Returns
    -------
    message : ReplyMessage or None
        None while the first packet is incomplete.
    consumed : int
        Bytes of ``buffer`` the message used (0 when ``message`` is None).

    Raises
    ------
    EmsconCodecError
        If the header's size is absurd or the packet does not match its layout; the
        stream cannot be resynchronised after this.
    """
    framed = _frame(buffer)
    if framed is None:
        return None, 0
    packet_type, packet = framed
    match packet_type:
        case DataType.COMMAND:
            _check_at_least(packet, BASIC_COMMAND_RT, "command answer")
            _, _, command, status = BASIC_COMMAND_RT.unpack_from(packet)
            payload = bytes(packet[BASIC_COMMAND_RT.size :])
            return CommandAnswer(command=command, status=status, payload=payload), len(packet)
        case DataType.ERROR:
            _check_exactly(packet, ERROR_RESPONSE_T, "error response")
            _, _, command, status = ERROR_RESPONSE_T.unpack(packet)
            return ErrorResponse(command=command, status=status), len(packet)
        case DataType.SYSTEM_STATUS_CHANGE:
            _check_exactly(packet, SYSTEM_STATUS_CHANGE_T, "system status change")
            _, _, code = SYSTEM_STATUS_CHANGE_T.unpack(packet)
            return SystemStatusChange(code=code), len(packet)
        case DataType.CONTINUOUS_PROBE_MEAS_RESULT:
            return _decode_continuous_probe_result(packet), len(packet)
    result = _decode_measurement_result(packet_type, packet)
    if result is not None:
        return result, len(packet)
    body = bytes(packet[PACKET_HEADER.size :])
    return UnhandledPacket(packet_type=packet_type, body=body), len(packet)


def decode_command(
    buffer: bytes | bytearray | memoryview,
) -> tuple[CommandMessage | None, int]:
    """Decode the first client-to-tracker command packet at the start of ``buffer``.

    Parameters
    ----------
    buffer : bytes-like
        Bytes received so far; may hold a partial packet or several packets.

    Returns
    -------
    message : CommandMessage or None
        None while the first packet is incomplete.
    consumed : int
        Bytes of ``buffer`` the message used (0 when ``message`` is None).

    Raises
    ------
    EmsconCodecError
        If the header's size is absurd, the packet is not a command, or a modelled
        command has the wrong length.
    """
    framed = _frame(buffer)
    if framed is None:
        return None, 0
    packet_type, packet = framed
    if packet_type != DataType.COMMAND:
        raise EmsconCodecError(f"a client sends only commands, got data type {packet_type}")
    _check_at_least(packet, BASIC_COMMAND_CT, "command")
    _, _, command = BASIC_COMMAND_CT.unpack_from(packet)
    message: CommandMessage
    match command:
        case CommandCode.SET_UNITS:
            _check_exactly(packet, SET_UNITS_CT, "SetUnits")
            _, _, _, length, angle, temperature, pressure, humidity = SET_UNITS_CT.unpack(packet)
            message = SetUnits(length, angle, temperature, pressure, humidity)
        case CommandCode.SET_MEASUREMENT_MODE:
            _check_exactly(packet, SET_MEASUREMENT_MODE_CT, "SetMeasurementMode")
            message = SetMeasurementMode(mode=SET_MEASUREMENT_MODE_CT.unpack(packet)[3])
        case CommandCode.SET_CONTINUOUS_TIME_MODE_PARAMS:
            _check_exactly(packet, SET_CONTINUOUS_TIME_MODE_PARAMS_CT, "SetContinuousTimeMode")
            _, _, _, separation, points, use_region, region = (
                SET_CONTINUOUS_TIME_MODE_PARAMS_CT.unpack(packet)
            )
            message = SetContinuousTimeModeParams(separation, points, use_region != 0, region)
        case CommandCode.START_MEASUREMENT:
            _check_exactly(packet, BASIC_COMMAND_CT, "StartMeasurement")
            message = StartMeasurement()
        case CommandCode.STOP_MEASUREMENT:
            _check_exactly(packet, BASIC_COMMAND_CT, "StopMeasurement")
            message = StopMeasurement()
        case _:
            message = OtherCommand(command, bytes(packet[BASIC_COMMAND_CT.size :]))
    return message, len(packet)


def _decode_measurement_result(packet_type: int, packet: memoryview) -> MeasurementResult | None:
    """The result packet, or None for a data type that is not one or a size that does not
    match its layout (it is then passed on whole as an UnhandledPacket: the framing holds)."""
    spec = RESULTS.get(packet_type)
    if spec is None or len(packet) < RETURN_DATA_SIZE + spec.fixed.size:
        return None
    _, _, status = RETURN_DATA_T.unpack_from(packet)
    end = RETURN_DATA_SIZE + spec.fixed.size
    fields = spec.fixed.unpack(packet[RETURN_DATA_SIZE:end])
    if spec.record is None:
        return MeasurementResult(packet_type, status, fields) if len(packet) == end else None
    count = fields["lNumberOfResults"]
    step = spec.record.size
    if not isinstance(count, int) or count < 0 or len(packet) != end + count * step:
        return None
    records = tuple(
        spec.record.unpack(packet[end + k * step : end + (k + 1) * step]) for k in range(count)
    )
    return MeasurementResult(packet_type, status, fields, records)


def _frame(buffer: bytes | bytearray | memoryview) -> tuple[int, memoryview] | None:
    """Return ``(type, whole packet)`` once the first packet is complete, else None."""
    view = memoryview(buffer).cast("B")
    if len(view) < PACKET_HEADER.size:
        return None
    size, packet_type = PACKET_HEADER.unpack_from(view)
    if not PACKET_HEADER.size <= size <= MAX_PACKET_SIZE:
        raise EmsconCodecError(
            f"absurd lPacketSize {size} (accepted {PACKET_HEADER.size}..{MAX_PACKET_SIZE})"
        )
    if len(view) < size:
        return None
    return packet_type, view[:size]


def _check_exactly(packet: memoryview, layout: struct.Struct, what: str) -> None:
    if len(packet) != layout.size:
        raise EmsconCodecError(f"{what} packet must be {layout.size} bytes, got {len(packet)}")


def _check_at_least(packet: memoryview, layout: struct.Struct, what: str) -> None:
    if len(packet) < layout.size:
        raise EmsconCodecError(
            f"{what} packet must be at least {layout.size} bytes, got {len(packet)}"
        )


def _decode_continuous_probe_result(packet: memoryview) -> ContinuousProbeResult:
    _check_at_least(packet, PROBE_CONTINUOUS_RESULT_HEADER, "continuous probe result")
    (
        _,
        _,
        status,
        count,
        mode,
        try_mode,
        probe_id,
        field_number,
        tip_status,
        tip_adapter_id,
        tip_adapter_interface,
        temperature,
        pressure,
        humidity,
    ) = PROBE_CONTINUOUS_RESULT_HEADER.unpack_from(packet)
    # lPacketSize = 68 + 212 N
    expected = PROBE_CONTINUOUS_RESULT_HEADER.size + count * PROBE_MEAS_VALUE_T.size
    if count < 0 or len(packet) != expected:
        raise EmsconCodecError(
            f"continuous probe result with lNumberOfResults {count} needs "
            f"{PROBE_CONTINUOUS_RESULT_HEADER.size} + {PROBE_MEAS_VALUE_T.size} * N bytes, "
            f"got {len(packet)}"
        )
    values = tuple(
        probe_meas_value(fields)
        for fields in PROBE_MEAS_VALUE_T.iter_unpack(packet[PROBE_CONTINUOUS_RESULT_HEADER.size :])
    )
    return ContinuousProbeResult(
        status=status,
        measurement_mode=mode,
        is_try_mode=try_mode != 0,
        internal_probe_id=probe_id,
        field_number=field_number,
        tip_status=tip_status,
        internal_tip_adapter_id=tip_adapter_id,
        tip_adapter_interface=tip_adapter_interface,
        temperature=temperature,
        pressure=pressure,
        humidity=humidity,
        values=values,
    )


def probe_meas_value(fields: tuple[Any, ...]) -> ProbeMeasValue:
    """The record of the 29 fields of one ``PROBE_MEAS_VALUE_T.unpack``, in layout order."""
    f = fields
    return ProbeMeasValue(
        f[0],
        f[1],
        f[2],
        f[3],
        f[4],
        f[5:8],
        f[8:11],
        f[11],
        f[12:15],
        f[15:19],
        f[19:22],
        f[22:25],
        f[25],
        f[26:29],
    )


def probe_records_at(buffer: bytes, offset: int) -> tuple[int, int, int] | None:
    """``(packet size, packet status, number of records)`` of the continuous probe result
    starting at ``buffer[offset]`` when it is whole and sized as its layout says, else None.

    The per-record path of the tracker driver: its records are then read in place with
    ``PROBE_MEAS_VALUE_T.unpack_from(buffer, offset + PROBE_CONTINUOUS_RESULT_HEADER.size
    + k * PROBE_MEAS_VALUE_T.size)``. None says nothing about the packet (another type, a
    partial or a malformed one): :func:`decode_reply` then decodes or rejects it.
    """
    if len(buffer) - offset < PROBE_CONTINUOUS_RESULT_HEADER.size:
        return None
    size, packet_type, status, count = PROBE_CONTINUOUS_RESULT_PREFIX.unpack_from(buffer, offset)
    # lPacketSize = 68 + 212 N
    if (
        packet_type != DataType.CONTINUOUS_PROBE_MEAS_RESULT
        or count < 0  # with a size to match, it would move the reader back: decode_reply's
        or size != PROBE_CONTINUOUS_RESULT_HEADER.size + count * PROBE_MEAS_VALUE_T.size
        or size > MAX_PACKET_SIZE
        or len(buffer) - offset < size
    ):
        return None
    return size, status, count


# ---------------------------------------------------------------------------------------
# Units: the decoder keeps the tracker's units; these convert to SI.

#: Metres per length unit.
METRES_PER_LENGTH_UNIT: dict[int, float] = {
    LengthUnit.METRE: 1.0,
    LengthUnit.MILLIMETRE: 1e-3,
    LengthUnit.MICRON: 1e-6,
    LengthUnit.FOOT: 0.3048,
    LengthUnit.YARD: 0.9144,
    LengthUnit.INCH: 0.0254,
}

#: Radians per angle unit: a degree is pi/180 rad, a gon pi/200 rad.
RADIANS_PER_ANGLE_UNIT: dict[int, float] = {
    AngleUnit.RADIAN: 1.0,
    AngleUnit.DEGREE: math.pi / 180.0,
    AngleUnit.GON: math.pi / 200.0,
}


def length_scale_to_metres(length_unit: int) -> float:
    """Metres per unit of ``length_unit`` (an :class:`LengthUnit` value).

    Raises
    ------
    ValueError
        If the unit is not one of ``ES_LengthUnit``.
    """
    try:
        return METRES_PER_LENGTH_UNIT[length_unit]
    except KeyError:
        raise ValueError(f"unknown emScon length unit {length_unit}") from None


def angle_scale_to_radians(angle_unit: int) -> float:
    """Radians per unit of ``angle_unit`` (an :class:`AngleUnit` value).

    Raises
    ------
    ValueError
        If the unit is not one of ``ES_AngleUnit``.
    """
    try:
        return RADIANS_PER_ANGLE_UNIT[angle_unit]
    except KeyError:
        raise ValueError(f"unknown emScon angle unit {angle_unit}") from None


def position_in_metres(value: ProbeMeasValue, length_unit: int) -> tuple[float, float, float]:
    """The record's position in metres, ``p_m = p_unit * metres_per_unit``.

    Parameters
    ----------
    value : ProbeMeasValue
    length_unit : int
        The length unit in force when the record was measured (the last ``SetUnits``).

    Returns
    -------
    tuple of 3 floats
    """
    scale = length_scale_to_metres(length_unit)
    x, y, z = value.position
    return (x * scale, y * scale, z * scale)
