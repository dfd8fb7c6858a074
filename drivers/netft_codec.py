"""ATI Net F/T Ethernet codec: RDT over UDP, READCALINFO over TCP 49151, the XML pages.

Pure functions between bytes (or XML text) and frozen dataclasses. Nothing here touches a
socket or a clock: the driver (:mod:`ftbridge.drivers.netft`) and the device emulator
(:mod:`ftbridge.sim_devices.netft_emulator`) share this module. Every decoding failure
raises :class:`NetFtCodecError`, and nothing else, whatever the input.

Wire layouts (all big-endian, docs/protocols.md, Net F/T over Ethernet)::

    RDT request    >HHI        command_header = 0x1234, command, sample_count (0 = forever)
    extended       >HHIIH      the same with the command's high bit set, then the IPv4 address
                               and the port the records are to be sent to
    RDT record     >IIIiiiiii  rdt_sequence, ft_sequence, status, Fx Fy Fz Tx Ty Tz counts
    RDT datagram   one record (real-time) or N records back to back (buffered, N = buffer size)
    TCP request    20 bytes: the command byte (READCALINFO = 0x01) then 19 zero bytes
    TCP response   >HBBII6H    0x1234, force unit, torque unit, cpf, cpt, scale_factors[6]
    READFT         >B15xHH     0x00, MCEnable bitmap, sysCommands (bit 0 bias, bit 1 clear
                               the monitor condition latch)
    READFT answer  >HH6h       0x1234, upper 16 bits of the status word, six 16-bit counts
                               (counts_16 * scale_factor = the 32-bit counts)
    write answer   >HBB        0x1234, the command echoed, 0 for success (WRITETRANSFORM,
                               WRITETHRESHOLD)

Scaling: ``F = counts_F / cpf`` and ``T = counts_T / cpt`` in the configured units, which
:data:`FORCE_UNIT_SI` and :data:`TORQUE_UNIT_SI` turn into N and N*m.

The XML pages (``/netftapi2.xml`` with root ``<netft>``, ``/netftcalapi.xml`` with root
``<netftCalibration>``) are flat lists of elements; lists of numbers are ``;``-separated.
They are parsed with :mod:`xml.etree.ElementTree` (expat, whose entity-expansion limits
guard against amplification attacks).
"""

from __future__ import annotations

import re
import socket
import struct
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import FtBridgeError

FloatArray = NDArray[np.float64]
#: Six signed counts in the order Fx, Fy, Fz, Tx, Ty, Tz.
Counts = tuple[int, int, int, int, int, int]

# --- wire constants ------------------------------------------------------------------------

#: RDT request: command_header, command, sample_count.
RDT_REQUEST = struct.Struct(">HHI")
#: Extended RDT request: the same, then the IPv4 address and port to answer to.
EXTENDED_RDT_REQUEST = struct.Struct(">HHIIH")
#: The command bit that marks an extended RDT request.
EXTENDED_COMMAND = 0x8000
#: RDT record: rdt_sequence, ft_sequence, status, Fx, Fy, Fz, Tx, Ty, Tz.
RDT_RECORD = struct.Struct(">IIIiiiiii")
#: TCP command request: command byte and 19 reserved bytes.
TCP_REQUEST = struct.Struct(">B19x")
#: READCALINFO response: header, force unit, torque unit, cpf, cpt, six scale factors.
CALINFO_RESPONSE = struct.Struct(">HBBII6H")
#: READFT request: command, 15 reserved bytes, MCEnable, sysCommands.
READFT_REQUEST = struct.Struct(">B15xHH")
#: READFT response: header, upper 16 bits of the status word, six 16-bit counts.
READFT_RESPONSE = struct.Struct(">HH6h")
#: The answer to WRITETRANSFORM and WRITETHRESHOLD: header, command echo, status.
WRITE_RESPONSE = struct.Struct(">HBB")
#: READFT sysCommands bits.
SYS_COMMAND_BIAS = 0x0001
SYS_COMMAND_CLEAR_LATCH = 0x0002

#: The header word that opens every RDT request and every READCALINFO response.
COMMAND_HEADER = 0x1234
#: Default ports of the box (configurable everywhere; tests bind port 0).
RDT_PORT = 49152
TCP_COMMAND_PORT = 49151
HTTP_PORT = 80
#: HTTP paths of the two configuration pages; ``?index=N`` selects configuration or
#: calibration N (0..15), no index the active one.
SETTINGS_PAGE = "/netftapi2.xml"
CALIBRATION_PAGE = "/netftcalapi.xml"
#: Configuration and calibration slots of the box.
SLOTS = 16
#: How the pages spell a flag.
ENABLED: Mapping[bool, str] = {True: "Enabled", False: "Disabled"}

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
#: rdt_sequence and ft_sequence are uint32 and wrap modulo this.
SEQUENCE_MODULUS = 2**32


class NetFtCodecError(FtBridgeError, ValueError):
    """Bytes or XML that are not a valid Net F/T message, or a message that cannot be encoded."""


class RdtCommand(IntEnum):
    """RDT request commands. A new command overrides the previous one."""

    STOP = 0x0000
    START_REALTIME = 0x0002
    START_BUFFERED = 0x0003
    START_MULTI_UNIT = 0x0004
    RESET_THRESHOLD_LATCH = 0x0041
    SET_SOFTWARE_BIAS = 0x0042


class TcpCommand(IntEnum):
    """Commands of the TCP 49151 interface (every request is 20 bytes)."""

    READFT = 0x00
    READCALINFO = 0x01
    WRITETRANSFORM = 0x02
    WRITETHRESHOLD = 0x03


class RdtStatus(IntFlag):
    """Bits of the RDT status word, the box's system status code (0 = healthy).

    As in ATI's Net F/T manual (9620-05-NET FT, table 17.1 "system status code"). Bit 31
    summarises the others; bit 16 is a tripped monitor condition (thresholding), latched
    until an RDT reset-threshold-latch request; bit 17 is saturation of a transducer gauge
    or an A/D error. Bits 0 and 15 are reserved.
    """

    HTTP_FAILURE = 1 << 1
    TEMPERATURE = 1 << 2
    VOLTAGE_MONITOR = 1 << 3
    SERIAL_LINK_DATA_UNAVAILABLE = 1 << 4
    ANALOG_SUPPLY_LOW = 1 << 5
    ANALOG_SUPPLY_HIGH = 1 << 6
    ANALOG_GROUND_RANGE = 1 << 7
    EXCITATION_LOW = 1 << 8
    EXCITATION_HIGH = 1 << 9
    ANALOG_WATCHDOG = 1 << 10
    SERIAL_FLASH = 1 << 11
    SERIAL_EEPROM = 1 << 12
    STACK_CHECK = 1 << 13
    WATCHDOG = 1 << 14
    MONITOR_CONDITION = 1 << 16
    SATURATION = 1 << 17
    DEVICENET_FAILURE = 1 << 18
    ETHERNET_IP_FAILURE = 1 << 19
    RDT_FAILURE = 1 << 20
    CAN_FAILURE = 1 << 21
    NETWORK_FAILURE = 1 << 22
    CONFIGURATION_INCOMPATIBLE = 1 << 23
    SETTINGS_INVALID = 1 << 24
    HALTED_BY_CONFIGURATION = 1 << 25
    PROGRAM_MEMORY = 1 << 26
    SERIAL_LINK = 1 << 27
    ANALOG_BOARD = 1 << 28
    DIGITAL_BOARD = 1 << 29
    CPU_OR_RAM = 1 << 30
    ERROR = 1 << 31


class ForceUnit(IntEnum):
    """Force unit codes (READCALINFO, config pages)."""

    LBF = 1
    N = 2
    KLBF = 3
    KN = 4
    KGF = 5
    GF = 6


class TorqueUnit(IntEnum):
    """Torque unit codes (READCALINFO, config pages)."""

    LBF_IN = 1
    LBF_FT = 2
    N_M = 3
    N_MM = 4
    KGF_CM = 5
    KN_M = 6


_LBF_N = 0.45359237 * 9.80665  # avoirdupois pound (kg) times standard gravity (m/s^2)
_STANDARD_GRAVITY = 9.80665

#: Newtons per force unit.
FORCE_UNIT_SI: Mapping[ForceUnit, float] = {
    ForceUnit.LBF: _LBF_N,
    ForceUnit.N: 1.0,
    ForceUnit.KLBF: 1000.0 * _LBF_N,
    ForceUnit.KN: 1000.0,
    ForceUnit.KGF: _STANDARD_GRAVITY,
    ForceUnit.GF: 1e-3 * _STANDARD_GRAVITY,
}
#: Newton-metres per torque unit.
TORQUE_UNIT_SI: Mapping[TorqueUnit, float] = {
    TorqueUnit.LBF_IN: _LBF_N * 0.0254,
    TorqueUnit.LBF_FT: _LBF_N * 0.3048,
    TorqueUnit.N_M: 1.0,
    TorqueUnit.N_MM: 1e-3,
    TorqueUnit.KGF_CM: _STANDARD_GRAVITY * 0.01,
    TorqueUnit.KN_M: 1000.0,
}
#: Spelling written to the XML pages (as the box's web pages spell them).
FORCE_UNIT_NAME: Mapping[ForceUnit, str] = {
    ForceUnit.LBF: "lbf",
    ForceUnit.N: "N",
    ForceUnit.KLBF: "klbf",
    ForceUnit.KN: "kN",
    ForceUnit.KGF: "kgf",
    ForceUnit.GF: "gf",
}
TORQUE_UNIT_NAME: Mapping[TorqueUnit, str] = {
    TorqueUnit.LBF_IN: "lbf-in",
    TorqueUnit.LBF_FT: "lbf-ft",
    TorqueUnit.N_M: "Nm",
    TorqueUnit.N_MM: "Nmm",
    TorqueUnit.KGF_CM: "kgf-cm",
    TorqueUnit.KN_M: "kNm",
}
# Accepted spellings after normalisation (lower case, no spaces, dashes, dots or products).
_FORCE_ALIASES: Mapping[str, ForceUnit] = {
    "lbf": ForceUnit.LBF,
    "n": ForceUnit.N,
    "klbf": ForceUnit.KLBF,
    "kn": ForceUnit.KN,
    "kgf": ForceUnit.KGF,
    "kg": ForceUnit.KGF,
    "gf": ForceUnit.GF,
    "g": ForceUnit.GF,
}
_TORQUE_ALIASES: Mapping[str, TorqueUnit] = {
    "lbfin": TorqueUnit.LBF_IN,
    "inlbf": TorqueUnit.LBF_IN,
    "lbfft": TorqueUnit.LBF_FT,
    "ftlbf": TorqueUnit.LBF_FT,
    "nm": TorqueUnit.N_M,
    "nmm": TorqueUnit.N_MM,
    "kgfcm": TorqueUnit.KGF_CM,
    "kgcm": TorqueUnit.KGF_CM,
    "knm": TorqueUnit.KN_M,
}
_UNIT_SEPARATORS = re.compile(r"[\s\-.*\u00b7\u22c5]")


def parse_force_unit(text: str) -> ForceUnit:
    """Force unit from its name (``"N"``, ``"lbf"``, ``"kgf"`` or ``"kg"``, ...)."""
    unit = _FORCE_ALIASES.get(_UNIT_SEPARATORS.sub("", text).lower())
    if unit is None:
        raise NetFtCodecError(f"unknown force unit {text!r}; expected one of {_FORCE_ALIASES}")
    return unit


def parse_torque_unit(text: str) -> TorqueUnit:
    """Torque unit from its name (``"Nm"``, ``"N-m"``, ``"lbf-in"``, ``"N-mm"``, ...)."""
    unit = _TORQUE_ALIASES.get(_UNIT_SEPARATORS.sub("", text).lower())
    if unit is None:
        raise NetFtCodecError(f"unknown torque unit {text!r}; expected one of {_TORQUE_ALIASES}")
    return unit


# --- scaling ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RdtScaling:
    """How RDT counts become a wrench: counts per unit and the units themselves.

    Parameters
    ----------
    counts_per_force, counts_per_torque : int
        ``cpf`` and ``cpt`` (> 0), counts per force / torque unit.
    force_unit, torque_unit : ForceUnit, TorqueUnit
    """

    counts_per_force: int
    counts_per_torque: int
    force_unit: ForceUnit
    torque_unit: TorqueUnit
    si_per_count: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise NetFtCodecError(f"{name} must be a positive integer, got {value!r}")
        try:
            object.__setattr__(self, "force_unit", ForceUnit(self.force_unit))
            object.__setattr__(self, "torque_unit", TorqueUnit(self.torque_unit))
        except ValueError as err:
            raise NetFtCodecError(f"unknown unit code: {err}") from err
        # SI value of one count per channel: u_F / cpf for forces, u_T / cpt for torques.
        force = FORCE_UNIT_SI[self.force_unit] / self.counts_per_force
        torque = TORQUE_UNIT_SI[self.torque_unit] / self.counts_per_torque
        object.__setattr__(self, "si_per_count", np.array([force] * 3 + [torque] * 3))


def counts_to_si(counts: Sequence[int], scaling: RdtScaling) -> FloatArray:
    """Counts to a wrench in SI units.

    Parameters
    ----------
    counts : sequence of int, length 6
        Fx, Fy, Fz, Tx, Ty, Tz counts.
    scaling : RdtScaling

    Returns
    -------
    ndarray, shape (6,)
        ``[Fx, Fy, Fz]`` in N and ``[Tx, Ty, Tz]`` in N*m.
    """
    c = np.asarray(counts, dtype=np.float64)
    if c.shape != (6,):
        raise ValueError(f"counts must be six numbers, got shape {c.shape}")
    # F = counts_F / cpf * u_F,  T = counts_T / cpt * u_T
    return c * scaling.si_per_count


def si_to_counts(wrench: ArrayLike, scaling: RdtScaling) -> Counts:
    """A wrench in SI units to the nearest counts, clipped to the int32 range.

    Parameters
    ----------
    wrench : array_like, shape (6,)
        ``[Fx, Fy, Fz]`` in N and ``[Tx, Ty, Tz]`` in N*m, finite.
    scaling : RdtScaling

    Returns
    -------
    tuple of six int
        A count of exactly ``INT32_MIN`` or ``INT32_MAX`` means the value was clipped.
    """
    w = np.asarray(wrench, dtype=np.float64)
    if w.shape != (6,) or not np.all(np.isfinite(w)):
        raise ValueError(f"wrench must be six finite numbers, got {wrench!r}")
    # counts = round(F / (u_F / cpf)), saturating at the int32 limits of the record.
    counts = np.clip(np.rint(w / scaling.si_per_count), INT32_MIN, INT32_MAX)
    return cast(Counts, tuple(int(c) for c in counts))


# --- RDT over UDP ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RdtRequest:
    """An RDT request; ``sample_count`` 0 streams forever (counted in records).

    ``destination`` (IPv4 address, port) makes it an extended request (14 bytes): the box
    sends the records there instead of to the request's sender.
    """

    command: RdtCommand
    sample_count: int = 0
    destination: tuple[str, int] | None = None


@dataclass(frozen=True, slots=True)
class RdtRecord:
    """One 36-byte RDT record.

    ``rdt_sequence`` starts at 1 for each request; ``ft_sequence`` counts the box's internal
    samples since power-up; both wrap modulo 2**32. ``status`` 0 means healthy.
    """

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: Counts


def encode_rdt_request(request: RdtRequest) -> bytes:
    """Pack an RDT request (8 bytes, or 14 for an extended one)."""
    command = int(request.command)
    try:
        if request.destination is None:
            return RDT_REQUEST.pack(COMMAND_HEADER, command, request.sample_count)
        address, port = request.destination
        packed = int.from_bytes(socket.inet_aton(address), "big")
        return EXTENDED_RDT_REQUEST.pack(
            COMMAND_HEADER, command | EXTENDED_COMMAND, request.sample_count, packed, port
        )
    except (struct.error, OSError) as err:
        raise NetFtCodecError(f"cannot encode {request!r}: {err}") from err


def decode_rdt_request(data: bytes) -> RdtRequest:
    """Unpack an RDT request of 8 bytes, or an extended one of 14 (the command's high bit
    set); the header must be 0x1234 and the command known."""
    destination: tuple[str, int] | None = None
    if len(data) == RDT_REQUEST.size:
        header, command, sample_count = RDT_REQUEST.unpack(data)
        if command & EXTENDED_COMMAND:
            raise NetFtCodecError("an extended RDT request (high command bit) is 14 bytes")
    elif len(data) == EXTENDED_RDT_REQUEST.size:
        header, command, sample_count, address, port = EXTENDED_RDT_REQUEST.unpack(data)
        if not command & EXTENDED_COMMAND:
            raise NetFtCodecError("a 14-byte RDT request must set the command's high bit")
        command &= ~EXTENDED_COMMAND
        destination = (socket.inet_ntoa(address.to_bytes(4, "big")), port)
    else:
        raise NetFtCodecError(
            f"an RDT request is {RDT_REQUEST.size} or {EXTENDED_RDT_REQUEST.size} bytes, "
            f"got {len(data)}"
        )
    if header != COMMAND_HEADER:
        raise NetFtCodecError(f"RDT request header is 0x{header:04x}, expected 0x1234")
    try:
        return RdtRequest(RdtCommand(command), sample_count, destination)
    except ValueError as err:
        raise NetFtCodecError(f"unknown RDT command 0x{command:04x}") from err


def encode_rdt_record(record: RdtRecord) -> bytes:
    """Pack one RDT record (36 bytes)."""
    try:
        return RDT_RECORD.pack(
            record.rdt_sequence, record.ft_sequence, record.status, *record.counts
        )
    except (struct.error, TypeError) as err:
        raise NetFtCodecError(f"cannot encode {record!r}: {err}") from err


def encode_rdt_datagram(records: Sequence[RdtRecord]) -> bytes:
    """Pack one (real-time) or N (buffered) records into one datagram payload."""
    if not records:
        raise NetFtCodecError("an RDT datagram holds at least one record")
    return b"".join(encode_rdt_record(r) for r in records)


def decode_rdt_datagram(data: bytes) -> tuple[RdtRecord, ...]:
    """Unpack a datagram of one or more whole 36-byte records."""
    if not data or len(data) % RDT_RECORD.size:
        raise NetFtCodecError(
            f"an RDT datagram is a whole number of {RDT_RECORD.size}-byte records, "
            f"got {len(data)} bytes"
        )
    return tuple(
        RdtRecord(v[0], v[1], v[2], cast(Counts, v[3:])) for v in RDT_RECORD.iter_unpack(data)
    )


# --- TCP 49151 command interface ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CalInfo:
    """The READCALINFO response: units, counts per unit and six scale factors."""

    scaling: RdtScaling
    scale_factors: tuple[int, int, int, int, int, int] = (1, 1, 1, 1, 1, 1)


def encode_tcp_request(command: TcpCommand) -> bytes:
    """A 20-byte TCP command request (the command byte, then 19 zero bytes)."""
    return TCP_REQUEST.pack(int(command))


def decode_tcp_request(data: bytes) -> int:
    """The command byte of a 20-byte TCP request (unknown commands are returned as they are)."""
    if len(data) != TCP_REQUEST.size:
        raise NetFtCodecError(f"a TCP command request is {TCP_REQUEST.size} bytes, got {len(data)}")
    (command,) = TCP_REQUEST.unpack(data)
    return int(command)


@dataclass(frozen=True, slots=True)
class ReadFtRequest:
    """A READFT request: ``mc_enable`` bitmap of monitor conditions, ``sys_commands``."""

    mc_enable: int = 0
    sys_commands: int = 0


@dataclass(frozen=True, slots=True)
class ReadFtResponse:
    """A READFT answer: ``status_high`` (bits 31..16 of the status word) and six 16-bit counts
    (times the READCALINFO scale factor of their axis: the 32-bit counts)."""

    status_high: int
    counts16: tuple[int, int, int, int, int, int]


def encode_readft_request(request: ReadFtRequest) -> bytes:
    """Pack a READFT request (20 bytes)."""
    try:
        return READFT_REQUEST.pack(TcpCommand.READFT, request.mc_enable, request.sys_commands)
    except struct.error as err:
        raise NetFtCodecError(f"cannot encode {request!r}: {err}") from err


def decode_readft_request(data: bytes) -> ReadFtRequest:
    """Unpack a 20-byte READFT request."""
    if len(data) != READFT_REQUEST.size or data[0] != TcpCommand.READFT:
        raise NetFtCodecError(f"not a READFT request: {data!r}")
    _, mc_enable, sys_commands = READFT_REQUEST.unpack(data)
    return ReadFtRequest(mc_enable, sys_commands)


def encode_readft_response(response: ReadFtResponse) -> bytes:
    """Pack a READFT answer (16 bytes)."""
    try:
        return READFT_RESPONSE.pack(COMMAND_HEADER, response.status_high, *response.counts16)
    except struct.error as err:
        raise NetFtCodecError(f"cannot encode {response!r}: {err}") from err


def decode_readft_response(data: bytes) -> ReadFtResponse:
    """Unpack a 16-byte READFT answer."""
    if len(data) != READFT_RESPONSE.size:
        raise NetFtCodecError(f"a READFT answer is {READFT_RESPONSE.size} bytes, got {len(data)}")
    header, status_high, *counts = READFT_RESPONSE.unpack(data)
    if header != COMMAND_HEADER:
        raise NetFtCodecError(f"READFT header is 0x{header:04x}, expected 0x1234")
    return ReadFtResponse(status_high, cast(tuple[int, int, int, int, int, int], tuple(counts)))


def encode_write_response(command: int, status: int = 0) -> bytes:
    """The answer to a write command (4 bytes): header, the command echoed, status."""
    return WRITE_RESPONSE.pack(COMMAND_HEADER, command, status)


def encode_calinfo_response(info: CalInfo) -> bytes:
    """Pack a READCALINFO response (24 bytes)."""
    s = info.scaling
    try:
        return CALINFO_RESPONSE.pack(
            COMMAND_HEADER,
            int(s.force_unit),
            int(s.torque_unit),
            s.counts_per_force,
            s.counts_per_torque,
            *info.scale_factors,
        )
    except (struct.error, TypeError) as err:
        raise NetFtCodecError(f"cannot encode {info!r}: {err}") from err


def decode_calinfo_response(data: bytes) -> CalInfo:
    """Unpack a 24-byte READCALINFO response; units, cpf and cpt must be valid."""
    if len(data) != CALINFO_RESPONSE.size:
        raise NetFtCodecError(
            f"a READCALINFO response is {CALINFO_RESPONSE.size} bytes, got {len(data)}"
        )
    header, force_unit, torque_unit, cpf, cpt, *factors = CALINFO_RESPONSE.unpack(data)
    if header != COMMAND_HEADER:
        raise NetFtCodecError(f"READCALINFO header is 0x{header:04x}, expected 0x1234")
    try:
        scaling = RdtScaling(cpf, cpt, ForceUnit(force_unit), TorqueUnit(torque_unit))
    except ValueError as err:  # an unknown unit code, or cpf/cpt of 0 (NetFtCodecError)
        raise NetFtCodecError(f"invalid READCALINFO response: {err}") from err
    return CalInfo(scaling, cast(tuple[int, int, int, int, int, int], tuple(factors)))


# --- XML pages -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NetFtSettings:
    """What ``/netftapi2.xml`` says about the active configuration and RDT output.

    Parameters
    ----------
    scaling : RdtScaling
        From ``cfgcpf``, ``cfgcpt``, ``scfgfu``, ``scfgtu``.
    rdt_rate_hz : int
        ``comrdtrate``: RDT output rate.
    max_ranges : tuple of six float
        ``cfgmr``: calibrated ranges, in the configured units.
    rdt_buffer_size : int or None
        ``comrdtbsiz``: records per datagram in buffered mode.
    internal_rate_hz : int or None
        ``runrate``: the box's internal sample rate, at which ``ft_sequence`` advances.
    calibration_serial : str or None
        ``cfgcalsn``.
    active_configuration : int or None
        ``setcfgsel``: index (0..15) of the configuration the box applies.
    calibration_index : int or None
        ``cfgcalsel``: index (0..15) of the calibration the page's configuration uses, the
        ``?index=`` of its ``/netftcalapi.xml``.
    configuration_name : str or None
        ``cfgnam``.
    rdt_enabled : bool or None
        ``comrdte`` ("Enabled" or "Disabled"): whether the box answers RDT requests at all.
    product_name : str or None
        ``prodname``.
    """

    scaling: RdtScaling
    rdt_rate_hz: int
    max_ranges: tuple[float, ...]
    rdt_buffer_size: int | None = None
    internal_rate_hz: int | None = None
    calibration_serial: str | None = None
    active_configuration: int | None = None
    calibration_index: int | None = None
    configuration_name: str | None = None
    rdt_enabled: bool | None = None
    product_name: str | None = None


@dataclass(frozen=True, slots=True)
class NetFtCalibration:
    """What ``/netftcalapi.xml`` says about the selected calibration.

    ``calsn``, ``calpn``, ``calcpf``/``calcpt`` with ``scalfu``/``scaltu``, ``calmr``.
    """

    serial: str
    part_number: str
    scaling: RdtScaling
    max_ranges: tuple[float, ...]


def _parse_root(data: bytes | str, root_tag: str) -> ET.Element:
    try:
        root = ET.fromstring(data)
    except (ET.ParseError, ValueError) as err:
        raise NetFtCodecError(f"not well-formed XML ({root_tag} page): {err}") from err
    if root.tag != root_tag:
        raise NetFtCodecError(f"XML root is <{root.tag}>, expected <{root_tag}>")
    return root


def _text(root: ET.Element, tag: str) -> str:
    text = root.findtext(tag)
    if text is None:
        raise NetFtCodecError(f"<{root.tag}> has no <{tag}>")
    return text.strip()


def _optional_text(root: ET.Element, tag: str) -> str | None:
    text = root.findtext(tag)
    return None if text is None else text.strip()


def _int(root: ET.Element, tag: str, text: str | None = None) -> int:
    value = _text(root, tag) if text is None else text
    try:
        return int(value)
    except ValueError as err:
        raise NetFtCodecError(f"<{tag}> must be an integer, got {value!r}") from err


def _ranges(root: ET.Element, tag: str) -> tuple[float, ...]:
    text = _text(root, tag)
    try:
        values = tuple(float(v) for v in text.split(";"))
    except ValueError as err:
        raise NetFtCodecError(f"<{tag}> must be six ';'-separated numbers, got {text!r}") from err
    if len(values) != 6 or not all(np.isfinite(values)):
        raise NetFtCodecError(f"<{tag}> must be six ';'-separated numbers, got {text!r}")
    return values


def _scaling(root: ET.Element, cpf: str, cpt: str, fu: str, tu: str) -> RdtScaling:
    return RdtScaling(
        _int(root, cpf),
        _int(root, cpt),
        parse_force_unit(_text(root, fu)),
        parse_torque_unit(_text(root, tu)),
    )


def format_page(root_tag: str, elements: Sequence[tuple[str, str]]) -> bytes:
    """A page as the box lays it out: ``<root_tag>`` holding one element per ``(tag, text)``,
    in order (UTF-8, with an XML declaration)."""
    root = ET.Element(root_tag)
    for tag, text in elements:
        ET.SubElement(root, tag).text = text
    return cast(bytes, ET.tostring(root, encoding="utf-8", xml_declaration=True))


def _join(values: Sequence[float]) -> str:
    return ";".join(repr(float(v)) for v in values)


def _optional_int(root: ET.Element, tag: str) -> int | None:
    text = _optional_text(root, tag)
    return None if text is None else _int(root, tag, text)


def _optional_enabled(root: ET.Element, tag: str) -> bool | None:
    text = _optional_text(root, tag)
    if text is None:
        return None
    # The box writes "Enabled"/"Disabled"; its CGIs take 1/0.
    value = text.lower()
    if value in ("enabled", "1"):
        return True
    if value in ("disabled", "0"):
        return False
    raise NetFtCodecError(f"<{tag}> must be Enabled or Disabled, got {text!r}")


def parse_netftapi2(data: bytes | str) -> NetFtSettings:
    """Parse ``/netftapi2.xml``; every element but the scaling, ``comrdtrate`` and ``cfgmr``
    is optional, and elements this package does not use are ignored."""
    root = _parse_root(data, "netft")
    return NetFtSettings(
        scaling=_scaling(root, "cfgcpf", "cfgcpt", "scfgfu", "scfgtu"),
        rdt_rate_hz=_int(root, "comrdtrate"),
        max_ranges=_ranges(root, "cfgmr"),
        rdt_buffer_size=_optional_int(root, "comrdtbsiz"),
        internal_rate_hz=_optional_int(root, "runrate"),
        calibration_serial=_optional_text(root, "cfgcalsn"),
        active_configuration=_optional_int(root, "setcfgsel"),
        calibration_index=_optional_int(root, "cfgcalsel"),
        configuration_name=_optional_text(root, "cfgnam"),
        rdt_enabled=_optional_enabled(root, "comrdte"),
        product_name=_optional_text(root, "prodname"),
    )


def format_netftapi2(settings: NetFtSettings) -> bytes:
    """Write ``/netftapi2.xml`` (UTF-8, with an XML declaration)."""
    s = settings.scaling
    elements = [
        ("cfgcpf", str(s.counts_per_force)),
        ("cfgcpt", str(s.counts_per_torque)),
        ("scfgfu", FORCE_UNIT_NAME[s.force_unit]),
        ("scfgtu", TORQUE_UNIT_NAME[s.torque_unit]),
        ("cfgmr", _join(settings.max_ranges)),
        ("comrdtrate", str(settings.rdt_rate_hz)),
    ]
    if settings.rdt_buffer_size is not None:
        elements.append(("comrdtbsiz", str(settings.rdt_buffer_size)))
    if settings.internal_rate_hz is not None:
        elements.append(("runrate", str(settings.internal_rate_hz)))
    optional = (
        ("cfgcalsn", settings.calibration_serial),
        ("setcfgsel", settings.active_configuration),
        ("cfgcalsel", settings.calibration_index),
        ("cfgnam", settings.configuration_name),
        ("comrdte", None if settings.rdt_enabled is None else ENABLED[settings.rdt_enabled]),
        ("prodname", settings.product_name),
    )
    elements += [(tag, str(value)) for tag, value in optional if value is not None]
    return format_page("netft", elements)


def parse_netftcalapi(data: bytes | str) -> NetFtCalibration:
    """Parse ``/netftcalapi.xml``."""
    root = _parse_root(data, "netftCalibration")
    return NetFtCalibration(
        serial=_text(root, "calsn"),
        part_number=_text(root, "calpn"),
        scaling=_scaling(root, "calcpf", "calcpt", "scalfu", "scaltu"),
        max_ranges=_ranges(root, "calmr"),
    )


def format_netftcalapi(calibration: NetFtCalibration) -> bytes:
    """Write ``/netftcalapi.xml`` (UTF-8, with an XML declaration)."""
    s = calibration.scaling
    return format_page(
        "netftCalibration",
        [
            ("calsn", calibration.serial),
            ("calpn", calibration.part_number),
            ("calcpf", str(s.counts_per_force)),
            ("calcpt", str(s.counts_per_torque)),
            ("scalfu", FORCE_UNIT_NAME[s.force_unit]),
            ("scaltu", TORQUE_UNIT_NAME[s.torque_unit]),
            ("calmr", _join(calibration.max_ranges)),
        ],
    )
