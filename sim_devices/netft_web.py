"""The emulated Net F/T's configuration and its web interface: the XML pages and the CGIs.

The box keeps 16 calibrations and 16 configurations (a configuration names a calibration,
its units, a tool transform and two user fields), its settings (active configuration,
filter, peak logging, bias, monitor conditions) and its communication settings (RDT on or
off, rate, buffer size, network). :class:`NetFtWeb` holds that state and answers:

- ``/netftapi2.xml[?index=N]``: everything, with the ``cfg*`` elements of configuration N
  (0..15; any other or no index: the active configuration);
- ``/netftcalapi.xml[?index=N]``: calibration N (no or another index: the one the active
  configuration uses);
- ``setting.cgi``, ``config.cgi`` (which needs ``cfgid``), ``comm.cgi`` and ``moncon.cgi``,
  with the parameters of ATI's manual (9620-05-NET FT, section 7). A valid value is
  applied; a parameter the page does not know, or a value out of its range, is ignored and
  counted (:attr:`NetFtWeb.ignored_parameters`; what the box does with them is not
  verified). The answer is a short HTML page with status 200.

The pages are written with the codec's :func:`~ftbridge.drivers.netft_codec.format_page` and
unit names, which the driver's parser reads. What the RDT side needs of this state is
:meth:`NetFtWeb.rdt_settings`; what the pages report of the RDT side (status word, peaks,
tripped monitor conditions) is passed in as a :class:`RdtRuntime`. Not thread-safe: the
emulator calls it under its lock.
"""

from __future__ import annotations

import html
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import cast
from urllib.parse import parse_qsl

from ftbridge.drivers.netft_codec import (
    CALIBRATION_PAGE,
    ENABLED,
    FORCE_UNIT_NAME,
    FORCE_UNIT_SI,
    SETTINGS_PAGE,
    SLOTS,
    TORQUE_UNIT_NAME,
    TORQUE_UNIT_SI,
    ForceUnit,
    RdtScaling,
    TorqueUnit,
    format_page,
)

#: Tool transform units (``cfgtdu``, ``cfgtau``) as the pages spell them.
DISTANCE_UNIT_NAME: Mapping[int, str] = {1: "in", 2: "ft", 3: "mm", 4: "cm", 5: "m"}
ANGLE_UNIT_NAME: Mapping[int, str] = {1: "degrees", 2: "radians"}
#: ``setuserfilter`` codes: 0 no filter, 1..12 the box's low-pass cut-offs.
FILTER_CODES = range(13)
#: ``mcc`` comparison codes: 1 trips when the axis exceeds the value, -1 when below it.
ABOVE, BELOW = 1, -1
#: ``mcx`` axis codes: 0..5 Fx..Tz, -1 no axis.
NO_AXIS = -1

_INT16 = range(-(2**15), 2**15)
INT16_MAX = 2**15 - 1
_INT32 = range(-(2**31), 2**31)


@dataclass(slots=True)
class CalibrationSlot:
    """One of the 16 calibrations (``calsn``, ``calpn``, ``calcpf``/``calcpt``, units,
    ``calmr`` in the calibration's own units)."""

    serial: str
    part_number: str
    counts_per_force: int
    counts_per_torque: int
    force_unit: ForceUnit
    torque_unit: TorqueUnit
    max_ranges: tuple[float, ...]


def empty_calibration() -> CalibrationSlot:
    """What an unused slot holds on a box: serial FT0000, counts per unit 1, no ranges."""
    return CalibrationSlot("FT0000", "empty", 1, 1, ForceUnit.N, TorqueUnit.N_M, (0.0,) * 6)


@dataclass(slots=True)
class ConfigurationSlot:
    """One of the 16 configurations (``cfgnam``, ``cfgcalsel``, ``cfgfu``, ``cfgtu``,
    ``cfgtfx`` with ``cfgtdu``/``cfgtau``, ``cfgusra``, ``cfgusrb``)."""

    name: str = "empty"
    calibration: int = 0
    force_unit: ForceUnit = ForceUnit.N
    torque_unit: TorqueUnit = TorqueUnit.N_M
    tool_transform: list[float] = field(default_factory=lambda: [0.0] * 6)
    distance_unit: int = 3
    angle_unit: int = 1
    user_a: str = "empty"
    user_b: str = "empty"


@dataclass(slots=True)
class MonitorCondition:
    """One of the 16 monitor conditions (``mce``, ``mcx``, ``mcc``, ``mcv`` in counts,
    ``mco`` the output code)."""

    enabled: bool = False
    axis: int = NO_AXIS
    comparison: int = ABOVE
    value: int = 0
    output: int = 0


@dataclass(frozen=True, slots=True)
class RdtSettings:
    """What the RDT side takes from the configuration.

    ``scaling`` (of the active configuration), ``stride`` (internal samples per record),
    ``buffer_size`` and ``enabled`` take effect at the next start request; ``monitor``
    (index and condition of each armed one; empty while ``setmce`` is 0) and
    ``peak_logging`` at once.
    """

    scaling: RdtScaling
    stride: int
    buffer_size: int
    enabled: bool
    monitor: tuple[tuple[int, MonitorCondition], ...]
    peak_logging: bool = False


@dataclass(frozen=True, slots=True)
class RdtRuntime:
    """What the pages report of the RDT side: ``runstat``, ``runpkmx``/``runpkmn`` and
    ``runmcb``/``runmco``/``runmcl``."""

    status: int = 0
    peak_max: tuple[int, ...] = (0,) * 6
    peak_min: tuple[int, ...] = (0,) * 6
    tripped: int = 0
    output: int = 0


@dataclass(slots=True)
class Communications:
    """``comrdte``, ``comrdtrate`` (as a stride), ``comrdtbsiz``, the fieldbus switches and
    the network settings the box loads at its next power-up."""

    rdt_enabled: bool
    stride: int
    buffer_size: int
    ethernet_ip: bool = False
    devicenet: bool = False
    multi_unit_sync: bool = False
    multi_unit_id: int = 0
    dhcp: bool = False
    ip: str = "192.168.1.1"
    mask: str = "255.255.255.0"
    gateway: str = "0.0.0.0"


@dataclass(slots=True)
class Identity:
    """What the box says about itself (``prodname``, ``mfgdigsn``, ``mfgdigver``,
    ``nethwaddr``)."""

    product_name: str = "Net F/T"
    board_serial: str = "EMU0001"
    firmware: str = "emulated"
    mac: str = "00:16:BD:00:00:00"


def _ints(values: Sequence[int]) -> str:
    return ";".join(str(v) for v in values)


def _floats(values: Sequence[float]) -> str:
    # Whole numbers as the box writes them ("330"), others exactly.
    return ";".join(str(int(v)) if float(v).is_integer() else repr(float(v)) for v in values)


def _flag(text: str) -> bool | None:
    return {"0": False, "1": True}.get(text.strip())


def _integer(text: str, allowed: range) -> int | None:
    try:
        value = int(text.strip(), 0)  # the box writes codes such as mco in hex
    except ValueError:
        return None
    return value if value in allowed else None


def _number(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if abs(value) < 1e9 else None


class NetFtWeb:
    """The box's configuration state and its pages (see the module docstring).

    Parameters
    ----------
    calibration : CalibrationSlot
        Calibration 0, used by configuration 0, which is active.
    internal_rate_hz, stride, buffer_size : int
        ``runrate``; ``comrdtrate = internal_rate_hz // stride``; ``comrdtbsiz``.
    configuration_name : str
        ``cfgnam`` of configuration 0.
    identity : Identity
    """

    def __init__(
        self,
        calibration: CalibrationSlot,
        internal_rate_hz: int,
        stride: int,
        buffer_size: int,
        configuration_name: str = "ftbridge",
        identity: Identity | None = None,
    ) -> None:
        self.internal_rate_hz = internal_rate_hz
        self.calibrations = [calibration] + [empty_calibration() for _ in range(SLOTS - 1)]
        self.configurations = [
            ConfigurationSlot(
                name=configuration_name,
                force_unit=calibration.force_unit,
                torque_unit=calibration.torque_unit,
            )
        ] + [ConfigurationSlot() for _ in range(SLOTS - 1)]
        self.active = 0
        self.filter_code = 0
        self.peak_logging = False
        self.bias = [0] * 6
        self.monitor_enabled = False
        self.monitor = [MonitorCondition() for _ in range(SLOTS)]
        self.comm = Communications(True, stride, buffer_size)
        self.identity = identity or Identity()
        self.ignored_parameters = 0
        self.cgi_requests = 0

    # --- what the RDT side uses ---------------------------------------------------------

    def scaling(self, configuration: int | None = None) -> RdtScaling:
        """Counts per unit and units of a configuration (default: the active one).

        The counts per unit are the calibration's; the units are the configuration's, so
        ``F = counts / cpf`` in the configuration's force unit.
        """
        config = self.configurations[self.active if configuration is None else configuration]
        cal = self.calibrations[config.calibration]
        return RdtScaling(
            cal.counts_per_force, cal.counts_per_torque, config.force_unit, config.torque_unit
        )

    def ranges(self, configuration: int | None = None) -> list[float]:
        """``cfgmr``: the calibrated ranges in the configuration's units."""
        config = self.configurations[self.active if configuration is None else configuration]
        cal = self.calibrations[config.calibration]
        # r_cfg = r_cal u_cal / u_cfg
        force = FORCE_UNIT_SI[cal.force_unit] / FORCE_UNIT_SI[config.force_unit]
        torque = TORQUE_UNIT_SI[cal.torque_unit] / TORQUE_UNIT_SI[config.torque_unit]
        return [r * force for r in cal.max_ranges[:3]] + [r * torque for r in cal.max_ranges[3:]]

    def scale_factors(self) -> tuple[int, int, int, int, int, int]:
        """READCALINFO's scale factors of the active configuration: per axis, the smallest
        ``s`` with ``range * counts_per_unit / s`` within int16, so that READFT's 16-bit
        counts span the calibrated range (``1 <= s <= 65535``)."""
        scaling = self.scaling()
        per_unit = [scaling.counts_per_force] * 3 + [scaling.counts_per_torque] * 3
        factors = (
            min(65535, max(1, math.ceil(abs(r) * c / INT16_MAX)))
            for r, c in zip(self.ranges(), per_unit, strict=True)
        )
        return cast(tuple[int, int, int, int, int, int], tuple(factors))

    def rdt_settings(self) -> RdtSettings:
        armed = tuple(
            (i, replace(c))
            for i, c in enumerate(self.monitor)
            if self.monitor_enabled and c.enabled and c.axis != NO_AXIS
        )
        c = self.comm
        return RdtSettings(
            self.scaling(), c.stride, c.buffer_size, c.rdt_enabled, armed, self.peak_logging
        )

    @property
    def rdt_rate_hz(self) -> int:
        """``comrdtrate``: the RDT output rate, ``internal rate // stride``."""
        return self.internal_rate_hz // self.comm.stride

    # --- pages --------------------------------------------------------------------------

    def answer(self, path: str, query: str, runtime: RdtRuntime) -> tuple[int, str, bytes]:
        """``(HTTP status, content type, body)`` for a GET of ``path?query``."""
        if path == SETTINGS_PAGE:
            return 200, "text/xml", self.settings_page(self._index(query), runtime)
        if path == CALIBRATION_PAGE:
            return 200, "text/xml", self.calibration_page(self._index(query))
        handler = self._cgis().get(path)
        if handler is None:
            return 404, "text/html", b""
        self.cgi_requests += 1
        handler(parse_qsl(query, keep_blank_values=True))
        name = html.escape(path.lstrip("/"))
        return 200, "text/html", f"<html><body>{name}: done</body></html>".encode()

    def _index(self, query: str) -> int | None:
        for key, value in parse_qsl(query, keep_blank_values=True):
            if key == "index":
                return _integer(value, range(SLOTS))
        return None

    def settings_page(self, index: int | None, runtime: RdtRuntime) -> bytes:
        """``/netftapi2.xml`` with the ``cfg*`` elements of configuration ``index``."""
        n = self.active if index is None else index
        config = self.configurations[n]
        cal = self.calibrations[config.calibration]
        scaling = self.scaling(n)
        ranges = self.ranges(n)
        c, m = self.comm, self.monitor
        elements = [
            ("runstat", f"0x{runtime.status:08X}"),
            ("runrate", str(self.internal_rate_hz)),
            ("runpkmx", _ints(runtime.peak_max)),
            ("runpkmn", _ints(runtime.peak_min)),
            ("runmcb", f"0x{runtime.tripped:08X}"),
            ("runmco", f"0x{runtime.output:02X}"),
            ("runmcl", "1" if runtime.tripped else "0"),
            ("cfgnam", config.name),
            ("cfgcalsel", str(config.calibration)),
            ("cfgcalsn", cal.serial),
            ("cfgfu", str(int(config.force_unit))),
            ("cfgtu", str(int(config.torque_unit))),
            ("scfgfu", FORCE_UNIT_NAME[config.force_unit]),
            ("scfgtu", TORQUE_UNIT_NAME[config.torque_unit]),
            ("cfgtfx", _floats(config.tool_transform)),
            ("cfgtdu", str(config.distance_unit)),
            ("cfgtau", str(config.angle_unit)),
            ("scfgtdu", DISTANCE_UNIT_NAME[config.distance_unit]),
            ("scfgtau", ANGLE_UNIT_NAME[config.angle_unit]),
            ("cfgcpf", str(scaling.counts_per_force)),
            ("cfgcpt", str(scaling.counts_per_torque)),
            ("cfgmr", _floats(ranges)),
            ("cfgusra", config.user_a),
            ("cfgusrb", config.user_b),
            ("setcfgsel", str(self.active)),
            ("setuserfilter", str(self.filter_code)),
            ("setpke", "1" if self.peak_logging else "0"),
            ("setmce", "1" if self.monitor_enabled else "0"),
            ("setbias", _ints(self.bias)),
            ("mce", _ints([int(x.enabled) for x in m])),
            ("mcx", _ints([x.axis for x in m])),
            ("mcc", _ints([x.comparison for x in m])),
            ("mcv", _ints([x.value for x in m])),
            ("mco", ";".join(f"0x{x.output:02X}" for x in m)),
            ("nethwaddr", self.identity.mac),
            ("comnetdhcp", ENABLED[c.dhcp]),
            ("comnetip", c.ip),
            ("comnetmsk", c.mask),
            ("comnetgw", c.gateway),
            ("comrdte", ENABLED[c.rdt_enabled]),
            ("comrdtrate", str(self.rdt_rate_hz)),
            ("comrdtbsiz", str(c.buffer_size)),
            ("comrdtmsyn", ENABLED[c.multi_unit_sync]),
            ("comrdtmuid", str(c.multi_unit_id)),
            ("comeipe", ENABLED[c.ethernet_ip]),
            ("comdnte", ENABLED[c.devicenet]),
            ("prodname", self.identity.product_name),
            ("mfgdigsn", self.identity.board_serial),
            ("mfgdigver", self.identity.firmware),
        ]
        return format_page("netft", elements)

    def calibration_page(self, index: int | None) -> bytes:
        """``/netftcalapi.xml`` of calibration ``index`` (None: the active one's)."""
        n = self.configurations[self.active].calibration if index is None else index
        cal = self.calibrations[n]
        return format_page(
            "netftCalibration",
            [
                ("calsn", cal.serial),
                ("calpn", cal.part_number),
                ("calfu", str(int(cal.force_unit))),
                ("caltu", str(int(cal.torque_unit))),
                ("scalfu", FORCE_UNIT_NAME[cal.force_unit]),
                ("scaltu", TORQUE_UNIT_NAME[cal.torque_unit]),
                ("calcpf", str(cal.counts_per_force)),
                ("calcpt", str(cal.counts_per_torque)),
                ("calmr", _floats(cal.max_ranges)),
            ],
        )

    # --- CGIs ---------------------------------------------------------------------------

    def _cgis(self) -> dict[str, Callable[[list[tuple[str, str]]], None]]:
        return {
            "/setting.cgi": self._setting,
            "/config.cgi": self._config,
            "/comm.cgi": self._comm,
            "/moncon.cgi": self._moncon,
        }

    def _apply(self, params: list[tuple[str, str]], setters: Mapping[str, Setter]) -> None:
        for key, text in params:
            setter = setters.get(key)
            if setter is None or not setter(text):
                self.ignored_parameters += 1

    def _setting(self, params: list[tuple[str, str]]) -> None:
        setters: dict[str, Setter] = {
            "setcfgsel": self._set_int(range(SLOTS), lambda v: setattr(self, "active", v)),
            "setuserfilter": self._set_int(FILTER_CODES, lambda v: setattr(self, "filter_code", v)),
            "setpke": self._set_flag(lambda v: setattr(self, "peak_logging", v)),
        }
        for axis in range(6):
            setters[f"setbias{axis}"] = self._set_int(_INT16, _item_setter(self.bias, axis))
        self._apply(params, setters)

    def _config(self, params: list[tuple[str, str]]) -> None:
        ids = [_integer(v, range(SLOTS)) for k, v in params if k == "cfgid"]
        if len(ids) != 1 or ids[0] is None:  # nothing says which configuration to write
            self.ignored_parameters += len(params)
            return
        config = self.configurations[ids[0]]
        text_field = _text_setter(config)
        setters: dict[str, Setter] = {
            "cfgid": lambda text: True,
            "cfgnam": text_field("name"),
            "cfgusra": text_field("user_a"),
            "cfgusrb": text_field("user_b"),
            "cfgcalsel": self._set_int(range(SLOTS), lambda v: setattr(config, "calibration", v)),
            "cfgfu": self._set_int(
                range(1, 7), lambda v: setattr(config, "force_unit", ForceUnit(v))
            ),
            "cfgtu": self._set_int(
                range(1, 7), lambda v: setattr(config, "torque_unit", TorqueUnit(v))
            ),
            "cfgtdu": self._set_int(range(1, 6), lambda v: setattr(config, "distance_unit", v)),
            "cfgtau": self._set_int(range(1, 3), lambda v: setattr(config, "angle_unit", v)),
        }
        for axis in range(6):
            setters[f"cfgtfx{axis}"] = _float_setter(config.tool_transform, axis)
        self._apply(params, setters)

    def _comm(self, params: list[tuple[str, str]]) -> None:
        c = self.comm

        def rate(value: int) -> None:
            # The box outputs every n-th internal sample: n = floor(internal / requested).
            c.stride = self.internal_rate_hz // value

        text_field = _text_setter(c)

        self._apply(
            params,
            {
                "comrdte": self._set_flag(lambda v: setattr(c, "rdt_enabled", v)),
                "comrdtrate": self._set_int(range(1, self.internal_rate_hz + 1), rate),
                "comrdtbsiz": self._set_int(range(1, 41), lambda v: setattr(c, "buffer_size", v)),
                "comeipe": self._set_flag(lambda v: setattr(c, "ethernet_ip", v)),
                "comdnte": self._set_flag(lambda v: setattr(c, "devicenet", v)),
                "comrdtmsyn": self._set_flag(lambda v: setattr(c, "multi_unit_sync", v)),
                "comrdtmuid": self._set_int(range(256), lambda v: setattr(c, "multi_unit_id", v)),
                "comnetdhcp": self._set_flag(lambda v: setattr(c, "dhcp", v)),
                "comnetip": text_field("ip"),
                "comnetmsk": text_field("mask"),
                "comnetgw": text_field("gateway"),
            },
        )

    def _moncon(self, params: list[tuple[str, str]]) -> None:
        setters: dict[str, Setter] = {
            "setmce": self._set_flag(lambda v: setattr(self, "monitor_enabled", v)),
        }
        for i, condition in enumerate(self.monitor):
            setters[f"mce{i}"] = self._set_flag(_attr_setter(condition, "enabled"))
            setters[f"mcx{i}"] = self._set_int(range(-1, 6), _attr_setter(condition, "axis"))
            setters[f"mcc{i}"] = self._set_int(
                range(BELOW, ABOVE + 1, 2), _attr_setter(condition, "comparison")
            )
            setters[f"mcv{i}"] = self._set_int(_INT32, _attr_setter(condition, "value"))
            setters[f"mco{i}"] = self._set_int(range(256), _attr_setter(condition, "output"))
        self._apply(params, setters)

    @staticmethod
    def _set_int(allowed: range, apply: Callable[[int], None]) -> Setter:
        def setter(text: str) -> bool:
            value = _integer(text, allowed)
            if value is None:
                return False
            apply(value)
            return True

        return setter

    @staticmethod
    def _set_flag(apply: Callable[[bool], None]) -> Setter:
        def setter(text: str) -> bool:
            value = _flag(text)
            if value is None:
                return False
            apply(value)
            return True

        return setter


#: Applies one CGI parameter's text; False when the value is not valid for it.
Setter = Callable[[str], bool]


def _item_setter(values: list[int], index: int) -> Callable[[int], None]:
    def apply(value: int) -> None:
        values[index] = value

    return apply


def _attr_setter(target: object, name: str) -> Callable[[object], None]:
    def apply(value: object) -> None:
        setattr(target, name, value)

    return apply


def _text_setter(target: object) -> Callable[[str], Setter]:
    """Setters of ``target``'s text fields, which take any text."""

    def field_setter(name: str) -> Setter:
        def setter(text: str) -> bool:
            setattr(target, name, text)
            return True

        return setter

    return field_setter


def _float_setter(values: list[float], index: int) -> Setter:
    def setter(text: str) -> bool:
        value = _number(text)
        if value is None:
            return False
        values[index] = value
        return True

    return setter
