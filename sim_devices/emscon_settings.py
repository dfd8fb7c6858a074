"""The emulated tracker's configuration: what every emScon Set command stores and every Get
command of a setting reads back, with the effects a setting has on the results.

No sockets, no clock, no measurement: :class:`TrackerSettings` answers the setting
commands; :class:`~ftbridge.sim_devices.emscon_emulator.TrackerSession` asks it for the
units, modes and environment it reports results in. Layouts are those of
:data:`ftbridge.drivers.emscon_commands.COMMANDS`.

Modelling choices (*unverified* against a real tracker)
-------------------------------------------------------
- An accepted Set command is answered ``ES_RS_AllOK`` and followed by its system status
  change (``ES_SSC_<Setting>Changed``) where the header defines one.
- A stored setting that the emulator does not apply to its results (station orientation,
  transformation, regions, search, ADM, camera, trigger, laser timer, the parameters of the
  continuous-distance, grid, sphere- and circle-centre modes) is kept as sent, in the units
  of the moment it was sent: it is not converted when the units change. Settings that would
  change the results if applied are refused with ``ES_RS_NotImplemented`` instead of being
  ignored: a coordinate system other than ``ES_CS_RHR``, and system settings that switch on
  transformation, station orientation, try mode or reflector-position packets.
- The environment (``ES_C_SetEnvironmentParams``) is kept in degrees Celsius, mbar and %RH
  and converted to and from the units set; results report it.
- ``ES_C_RestoreStartupConditions`` restores every setting here to its power-up value.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from ftbridge.drivers.emscon_codec import (
    METRES_PER_LENGTH_UNIT,
    RADIANS_PER_ANGLE_UNIT,
    AngleUnit,
    CommandCode,
    HumidityUnit,
    LengthUnit,
    MeasMode,
    PressureUnit,
    ReplyMessage,
    ResultStatus,
    SetContinuousTimeModeParams,
    SetUnits,
    SystemStatusChange,
    SystemStatusChangeCode,
    TemperatureUnit,
    command_answer,
)
from ftbridge.drivers.emscon_commands import COMMANDS, Value

#: Measurement modes the emulator measures in.
SUPPORTED_MODES = frozenset(
    {
        MeasMode.STATIONARY,
        MeasMode.CONTINUOUS_TIME,
        MeasMode.SIX_D_STATIONARY,
        MeasMode.SIX_D_CONTINUOUS_TIME,
    }
)

#: Unit per mbar of each ``ES_PressureUnit``: 1 mbar = 100 Pa; 1 mmHg = 133.322387415 Pa,
#: 1 psi = 6894.757293168 Pa, 1 inH2O = 249.08891 Pa (4 degC), 1 inHg = 3386.389 Pa (0 degC).
PRESSURE_UNITS_PER_MBAR: dict[int, float] = {
    PressureUnit.MBAR: 1.0,
    PressureUnit.HECTOPASCAL: 1.0,
    PressureUnit.KILOPASCAL: 0.1,
    PressureUnit.MM_HG: 100.0 / 133.322387415,
    PressureUnit.PSI: 100.0 / 6894.757293168,
    PressureUnit.IN_H2O: 100.0 / 249.08891,
    PressureUnit.IN_HG: 100.0 / 3386.389,
}

#: ``ES_StatisticMode``.
STATISTIC_STANDARD, STATISTIC_EXTENDED = 0, 1
#: ``ES_CS_RHR``: Cartesian, right-handed (the only coordinate system modelled).
COORDINATE_SYSTEM_RHR = 0
#: ``ES_TR_Automatic``: the temperature range of AT sensors.
TEMPERATURE_RANGE_AUTOMATIC = 3
#: ``ES_WMS_ReadOnly``.
WEATHER_MONITOR_READ_ONLY = 1
#: ``ES_TS_Internal_Application``.
TRIGGER_SOURCE_INTERNAL = 1
#: ``ES_SP_SystemMax6DDataRate``: a Get-only parameter; the emulator measures at 1 ms at
#: most, so 1000 per second.
SYSTEM_PARAM_MAX_6D_DATA_RATE = 300
MAX_6D_DATA_RATE = 1000


@dataclass(frozen=True, slots=True)
class Reflector:
    """One entry of ``ES_C_GetReflectors``; ``surface_offset_m`` is in metres."""

    reflector_id: int
    target_type: int
    surface_offset_m: float
    name: str


#: The emulated tracker's reflector list: a 1.5 in red-ring reflector (``ES_TT_RRR15``),
#: whose surface offset is its radius, 0.75 in = 19.05 mm.
REFLECTORS = (Reflector(1, 5, 0.01905, "RRR 1.5in"),)


def _celsius_to(unit: int, t_c: float) -> float:
    # T_F = 9/5 T_C + 32
    return t_c * 9.0 / 5.0 + 32.0 if unit == TemperatureUnit.FAHRENHEIT else t_c


def _to_celsius(unit: int, t: float) -> float:
    return (t - 32.0) * 5.0 / 9.0 if unit == TemperatureUnit.FAHRENHEIT else t


@dataclass(frozen=True, slots=True)
class _Stored:
    """A Set/Get pair kept as sent: the Get code and the status change of the Set."""

    get_code: int
    changed: int | None


_SSC = SystemStatusChangeCode
#: Set code -> the pair it stores (the generic settings; special ones have handlers).
_STORED: dict[int, _Stored] = {
    3: _Stored(4, _SSC.TEMPERATURE_RANGE_CHANGED),
    12: _Stored(13, _SSC.STATION_ORIENTATION_PARAMS_CHANGED),
    14: _Stored(15, _SSC.TRANSFORMATION_PARAMS_CHANGED),
    16: _Stored(17, _SSC.BOX_REGION_PARAMS_CHANGED),
    18: _Stored(19, _SSC.SPHERE_REGION_PARAMS_CHANGED),
    28: _Stored(29, _SSC.STATIONARY_MODE_PARAMS_CHANGED),
    32: _Stored(33, _SSC.CONTINUOUS_DISTANCE_MODE_PARAMS_CHANGED),
    34: _Stored(35, _SSC.SPHERE_CENTER_MODE_PARAMS_CHANGED),
    36: _Stored(37, _SSC.CIRCLE_CENTER_MODE_PARAMS_CHANGED),
    38: _Stored(39, _SSC.GRID_MODE_PARAMS_CHANGED),
    43: _Stored(44, _SSC.SEARCH_PARAMS_CHANGED),
    45: _Stored(46, _SSC.ADM_PARAMS_CHANGED),
    72: _Stored(73, None),
    80: _Stored(81, _SSC.STATISTIC_MODE_CHANGED),
    83: _Stored(84, _SSC.CAMERA_PARAMS_CHANGED),
    92: _Stored(93, None),
    96: _Stored(97, _SSC.TRIGGER_SOURCE_CHANGED),
    101: _Stored(102, _SSC.MEASUREMENT_CAMERA_MODE_CHANGED),
    115: _Stored(116, _SSC.EXTERN_TRIGGER_PARAMS_CHANGED),
}

#: Power-up values that are not zero (by Get code).
_POWER_UP: dict[int, dict[str, Value]] = {
    4: {"temperatureRange": TEMPERATURE_RANGE_AUTOMATIC},
    15: {"dScale": 1.0},
    29: {"lMeasTime": 1000},
    97: {"triggerSource": TRIGGER_SOURCE_INTERNAL},
}

#: System settings the emulator would have to apply to its results; it refuses them.
_UNMODELLED_SETTINGS = (
    "bApplyTransformationParams",
    "bApplyStationOrientationParams",
    "bTryMeasurementMode",
    "bSendReflectorPositionData",
)


class TrackerSettings:
    """The configuration of the emulated tracker (see the module docstring).

    Parameters
    ----------
    temperature_c, pressure_mbar, humidity_rh : float
        The power-up environment.
    """

    def __init__(self, temperature_c: float, pressure_mbar: float, humidity_rh: float) -> None:
        self._power_up_environment = (temperature_c, pressure_mbar, humidity_rh)
        self._handlers: dict[int, Callable[[Mapping[str, Value]], list[ReplyMessage]]] = {
            CommandCode.GET_UNITS: self._get_units,
            CommandCode.SET_ENVIRONMENT_PARAMS: self._set_environment,
            CommandCode.GET_ENVIRONMENT_PARAMS: self._get_environment,
            CommandCode.GET_MEASUREMENT_MODE: self._get_measurement_mode,
            CommandCode.SET_COORDINATE_SYSTEM_TYPE: self._set_coordinate_system,
            27: self._get_coordinate_system,
            CommandCode.GET_CONTINUOUS_TIME_MODE_PARAMS: self._get_continuous_time,
            CommandCode.SET_STATIONARY_MODE_PARAMS: self._set_stationary,
            CommandCode.SET_REFLECTOR: self._set_reflector,
            CommandCode.GET_REFLECTOR: self._get_reflector,
            CommandCode.GET_REFLECTORS: self._get_reflectors,
            CommandCode.SET_SYSTEM_SETTINGS: self._set_system_settings,
            48: self._get_system_settings,
            CommandCode.SET_LONG_SYSTEM_PARAMETER: self._set_long,
            CommandCode.GET_LONG_SYSTEM_PARAMETER: self._get_long,
            CommandCode.SET_DOUBLE_SYSTEM_PARAMETER: self._set_double,
            CommandCode.GET_DOUBLE_SYSTEM_PARAMETER: self._get_double,
        }
        for set_code, stored in _STORED.items():
            self._handlers.setdefault(set_code, self._storer(set_code, stored))
            self._handlers[stored.get_code] = self._reader(stored.get_code)
        self.restore()

    def restore(self) -> None:
        """Every setting to its power-up value."""
        self.length_unit: int = LengthUnit.METRE
        self.angle_unit: int = AngleUnit.RADIAN
        self.temperature_unit: int = TemperatureUnit.CELSIUS
        self.pressure_unit: int = PressureUnit.MBAR
        self.measurement_mode: int = MeasMode.STATIONARY
        self.time_separation_ms = 100
        self.number_of_points = 0
        self.reflector_id = REFLECTORS[0].reflector_id
        self.environment_c_mbar_rh = self._power_up_environment
        self.system_settings: dict[str, Value] = {
            **COMMANDS[48].answer.defaults(),
            "weatherMonitorStatus": WEATHER_MONITOR_READ_ONLY,
            "bKeepLastPosition": 1,
            "bSendUnsolicitedMessages": 1,
        }
        self._long_params: dict[int, int] = {SYSTEM_PARAM_MAX_6D_DATA_RATE: MAX_6D_DATA_RATE}
        self._double_params: dict[int, float] = {}
        self._stored: dict[int, dict[str, Value]] = {
            stored.get_code: {
                **COMMANDS[stored.get_code].answer.defaults(),
                **_POWER_UP.get(stored.get_code, {}),
            }
            for stored in _STORED.values()
        }

    # --- what the measurement reads -----------------------------------------------------

    @property
    def stationary_meas_time_ms(self) -> int:
        """``lMeasTime`` of the stationary mode."""
        value = self._stored[CommandCode.GET_STATIONARY_MODE_PARAMS]["lMeasTime"]
        return int(value)

    def extended_statistics(self, *, stationary: bool) -> bool:
        """True when ``ES_C_SetStatisticMode`` chose ``ES_SM_Extended`` for that mode."""
        key = "stationaryMeasurements" if stationary else "continuousMeasurements"
        return self._stored[CommandCode.GET_STATISTIC_MODE][key] == STATISTIC_EXTENDED

    @property
    def send_unsolicited(self) -> bool:
        """``bSendUnsolicitedMessages`` of the system settings."""
        return bool(self.system_settings["bSendUnsolicitedMessages"])

    def environment_in_units(self) -> tuple[float, float, float]:
        """Temperature, pressure and humidity in the units set."""
        t_c, p_mbar, h_rh = self.environment_c_mbar_rh
        return (
            _celsius_to(self.temperature_unit, t_c),
            p_mbar * PRESSURE_UNITS_PER_MBAR[self.pressure_unit],
            h_rh,
        )

    @property
    def units_per_metre(self) -> float:
        """Length unit per metre."""
        return 1.0 / METRES_PER_LENGTH_UNIT[self.length_unit]

    @property
    def units_per_radian(self) -> float:
        """Angle unit per radian."""
        return 1.0 / RADIANS_PER_ANGLE_UNIT[self.angle_unit]

    # --- commands -------------------------------------------------------------------

    def handles(self, code: int) -> bool:
        """True for the setting commands :meth:`answer` answers."""
        return code in self._handlers

    def answer(self, code: int, parameters: Mapping[str, Value]) -> list[ReplyMessage]:
        """Apply a setting command (its parameters already unpacked)."""
        return self._handlers[code](parameters)

    def set_units(self, command: SetUnits) -> int:
        """Apply ``ES_C_SetUnits``; the status to answer with."""
        if command.length_unit not in METRES_PER_LENGTH_UNIT:
            return ResultStatus.WRONG_PARAMETER_1
        if command.angle_unit not in RADIANS_PER_ANGLE_UNIT:
            return ResultStatus.WRONG_PARAMETER_2
        if command.temperature_unit not in (TemperatureUnit.CELSIUS, TemperatureUnit.FAHRENHEIT):
            return ResultStatus.WRONG_PARAMETER_3
        if command.pressure_unit not in PRESSURE_UNITS_PER_MBAR:
            return ResultStatus.WRONG_PARAMETER_4
        if command.humidity_unit != HumidityUnit.RELATIVE_HUMIDITY:
            return ResultStatus.WRONG_PARAMETER_5
        self.length_unit = command.length_unit
        self.angle_unit = command.angle_unit
        self.temperature_unit = command.temperature_unit
        self.pressure_unit = command.pressure_unit
        return ResultStatus.ALL_OK

    def set_measurement_mode(self, mode: int) -> int:
        """Apply ``ES_C_SetMeasurementMode``; the status to answer with."""
        if mode not in SUPPORTED_MODES:
            return ResultStatus.NOT_IMPLEMENTED
        self.measurement_mode = mode
        return ResultStatus.ALL_OK

    def set_continuous_time(self, command: SetContinuousTimeModeParams) -> int:
        """Apply ``ES_C_SetContinuousTimeModeParams``; the status to answer with."""
        if command.time_separation_ms < 1:
            return ResultStatus.WRONG_PARAMETER_1
        if command.number_of_points < 0:
            return ResultStatus.WRONG_PARAMETER_2
        if command.use_region:
            return ResultStatus.NOT_IMPLEMENTED
        self.time_separation_ms = command.time_separation_ms
        self.number_of_points = command.number_of_points
        return ResultStatus.ALL_OK

    @staticmethod
    def _accepted(code: int, changed: int | None) -> list[ReplyMessage]:
        replies: list[ReplyMessage] = [command_answer(code, ResultStatus.ALL_OK)]
        if changed is not None:
            replies.append(SystemStatusChange(changed))
        return replies

    def _storer(
        self, set_code: int, stored: _Stored
    ) -> Callable[[Mapping[str, Value]], list[ReplyMessage]]:
        def store(parameters: Mapping[str, Value]) -> list[ReplyMessage]:
            self._stored[stored.get_code] = dict(parameters)
            return self._accepted(set_code, stored.changed)

        return store

    def _reader(self, get_code: int) -> Callable[[Mapping[str, Value]], list[ReplyMessage]]:
        def read(_: Mapping[str, Value]) -> list[ReplyMessage]:
            return [command_answer(get_code, ResultStatus.ALL_OK, self._stored[get_code])]

        return read

    def _get_units(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        units = {
            "lenUnitType": self.length_unit,
            "angUnitType": self.angle_unit,
            "tempUnitType": self.temperature_unit,
            "pressUnitType": self.pressure_unit,
            "humUnitType": HumidityUnit.RELATIVE_HUMIDITY,
        }
        return [command_answer(CommandCode.GET_UNITS, ResultStatus.ALL_OK, units)]

    def _set_environment(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        t, pressure, humidity = (float(p[k]) for k in ("dTemperature", "dPressure", "dHumidity"))
        code = CommandCode.SET_ENVIRONMENT_PARAMS
        if not math.isfinite(t):
            return [command_answer(code, ResultStatus.WRONG_PARAMETER_1)]
        if not 0.0 < pressure < math.inf:
            return [command_answer(code, ResultStatus.WRONG_PARAMETER_2)]
        if not 0.0 <= humidity <= 100.0:
            return [command_answer(code, ResultStatus.WRONG_PARAMETER_3)]
        p_mbar = pressure / PRESSURE_UNITS_PER_MBAR[self.pressure_unit]
        self.environment_c_mbar_rh = (_to_celsius(self.temperature_unit, t), p_mbar, humidity)
        return self._accepted(CommandCode.SET_ENVIRONMENT_PARAMS, _SSC.ENVIRONMENT_PARAMS_CHANGED)

    def _get_environment(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        t, p, h = self.environment_in_units()
        values = {"dTemperature": t, "dPressure": p, "dHumidity": h}
        return [command_answer(CommandCode.GET_ENVIRONMENT_PARAMS, ResultStatus.ALL_OK, values)]

    def _get_measurement_mode(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        values = {"measMode": self.measurement_mode}
        return [command_answer(CommandCode.GET_MEASUREMENT_MODE, ResultStatus.ALL_OK, values)]

    def _set_coordinate_system(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        code = CommandCode.SET_COORDINATE_SYSTEM_TYPE
        if p["coordSysType"] != COORDINATE_SYSTEM_RHR:
            return [command_answer(code, ResultStatus.NOT_IMPLEMENTED)]
        return self._accepted(code, _SSC.COORDINATE_SYSTEM_TYPE_CHANGED)

    def _get_coordinate_system(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        values = {"coordSysType": COORDINATE_SYSTEM_RHR}
        return [command_answer(27, ResultStatus.ALL_OK, values)]

    def _get_continuous_time(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        values = {
            "lTimeSeparation": self.time_separation_ms,
            "lNumberOfPoints": self.number_of_points,
        }
        code = CommandCode.GET_CONTINUOUS_TIME_MODE_PARAMS
        return [command_answer(code, ResultStatus.ALL_OK, values)]

    def _set_stationary(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        code = CommandCode.SET_STATIONARY_MODE_PARAMS
        if int(p["lMeasTime"]) < 0:
            return [command_answer(code, ResultStatus.WRONG_PARAMETER_1)]
        return self._storer(code, _STORED[code])(p)

    def _set_reflector(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        wanted = p["iInternalReflectorId"]
        if all(r.reflector_id != wanted for r in REFLECTORS):
            return [command_answer(CommandCode.SET_REFLECTOR, ResultStatus.WRONG_PARAMETER_1)]
        self.reflector_id = int(wanted)
        return self._accepted(CommandCode.SET_REFLECTOR, _SSC.REFLECTOR_CHANGED)

    def _get_reflector(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        values = {"iInternalReflectorId": self.reflector_id}
        return [command_answer(CommandCode.GET_REFLECTOR, ResultStatus.ALL_OK, values)]

    def _get_reflectors(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        """One answer per reflector, each carrying the total (as the header's
        ``iTotalReflectors`` implies)."""
        answers: list[ReplyMessage] = []
        for reflector in REFLECTORS:
            values: dict[str, Value] = {
                "iTotalReflectors": len(REFLECTORS),
                "iInternalReflectorId": reflector.reflector_id,
                "targetType": reflector.target_type,
                "dSurfaceOffset": reflector.surface_offset_m * self.units_per_metre,
                "cReflectorName": reflector.name.encode("utf-16-le"),
            }
            answers.append(command_answer(CommandCode.GET_REFLECTORS, ResultStatus.ALL_OK, values))
        return answers

    def _set_system_settings(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        code = CommandCode.SET_SYSTEM_SETTINGS
        if any(p[name] for name in _UNMODELLED_SETTINGS):
            return [command_answer(code, ResultStatus.NOT_IMPLEMENTED)]
        self.system_settings = dict(p)
        return self._accepted(code, _SSC.SYSTEM_SETTINGS_CHANGED)

    def _get_system_settings(self, _: Mapping[str, Value]) -> list[ReplyMessage]:
        return [command_answer(48, ResultStatus.ALL_OK, self.system_settings)]

    def _set_long(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        code = CommandCode.SET_LONG_SYSTEM_PARAMETER
        if p["systemParam"] == SYSTEM_PARAM_MAX_6D_DATA_RATE:  # Get only
            return [command_answer(code, ResultStatus.WRONG_PARAMETER_1)]
        self._long_params[int(p["systemParam"])] = int(p["lParameter"])
        return [command_answer(code, ResultStatus.ALL_OK)]

    def _get_long(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        param = int(p["systemParam"])
        values = {"systemParam": param, "lParameter": self._long_params.get(param, 0)}
        return [command_answer(CommandCode.GET_LONG_SYSTEM_PARAMETER, ResultStatus.ALL_OK, values)]

    def _set_double(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        self._double_params[int(p["systemParam"])] = float(p["dParameter"])
        return [command_answer(CommandCode.SET_DOUBLE_SYSTEM_PARAMETER, ResultStatus.ALL_OK)]

    def _get_double(self, p: Mapping[str, Value]) -> list[ReplyMessage]:
        param = int(p["systemParam"])
        values = {"systemParam": param, "dParameter": self._double_params.get(param, 0.0)}
        code = CommandCode.GET_DOUBLE_SYSTEM_PARAMETER
        return [command_answer(code, ResultStatus.ALL_OK, values)]
