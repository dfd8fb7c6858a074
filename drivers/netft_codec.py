"""ATI Net F/T Ethernet codec: RDT over UDP, READCALINFO over TCP 49151, the XML pages.

Pure functions between bytes (or XML text) and frozen dataclasses. Nothing here touches a
socket or a clock: the driver (:mod:`ftbridge.drivers.netft`) and the device emulator
(:mod:`ftbridge.sim_devices.netft_emulator`) share this module. Every decoding failure
raises :class:`NetFtCodecError`, and nothing else, whatever the input.

Wire layouts (all big-endian, docs/protocols.md, Net F/T over Ethernet)::

    RDT request    >HHI        command_header = 0x1234, command, sample_count (0 = forever)
    RDT record     >IIIiiiiii  rdt_sequence, ft_sequence, status, Fx Fy Fz Tx Ty Tz counts
    RDT datagram   one record (real-time) or N records back to back (buffered, N = buffer size)
    TCP request    20 bytes: the command byte (READCALINFO = 0x01) then 19 zero bytes
    TCP response   >HBBII6H    0x1234, force unit, torque unit, cpf, cpt, scale_factors[6]

Scaling: ``F = counts_F / cpf`` and ``T = counts_T / cpt`` in the configured units, which
:data:`FORCE_UNIT_SI` and :data:`TORQUE_UNIT_SI` turn into N and N*m.

The XML pages (``/netftapi2.xml`` with root ``<netft>``, ``/netftcalapi.xml`` with root
``<netftCalibration>``) are flat lists of elements; lists of numbers are ``;``-separated.
They are parsed with :mod:`xml.etree.ElementTree` (expat, whose entity-expansion limits
guard against amplification attacks).
"""

from __future__ import annotations

import re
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
#: RDT record: rdt_sequence, ft_sequence, status, Fx, Fy, Fz, Tx, Ty, Tz.
RDT_RECORD = struct.Struct(">IIIiiiiii")
#: TCP command request: command byte and 19 reserved bytes.
TCP_REQUEST = struct.Struct(">B19x")
#: READCALINFO response: header, force unit, torque unit, cpf, cpt, six scale factors.
CALINFO_RESPONSE = struct.Struct(">HBBII6H")

#: The header word that opens every RDT request and every READCALINFO response.
COMMAND_HEADER = 0x1234
#: Default ports of the box (configurable everywhere; tests bind port 0).
RDT_PORT = 49152
TCP_COMMAND_PORT = 49151
HTTP_PORT = 80
#: HTTP paths of the two configuration pages.
SETTINGS_PAGE = "/netftapi2.xml"
CALIBRATION_PAGE = "/netftcalapi.xml"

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
    """Commands of the TCP 49151 interface that this package speaks."""

    READCALINFO = 0x01


class RdtStatus(IntFlag):
    """Bits of the RDT status word (0 = healthy; bits stay latched on the device).

    Bit 31 is documented as the error summary. The saturation bit is this package's
    assignment (the exact bit table is *unverified*, docs/protocols.md); the emulator sets both
    when a reading saturates, and drivers should treat any non-zero status as unhealthy.
    """

    SATURATION = 1 << 16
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
    """An 8-byte RDT request; ``sample_count`` 0 streams forever (counted in records)."""

    command: RdtCommand
    sample_count: int = 0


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
    """Pack an RDT request (8 bytes)."""
    try:
        return RDT_REQUEST.pack(COMMAND_HEADER, int(request.command), request.sample_count)
    except struct.error as err:
        raise NetFtCodecError(f"cannot encode {request!r}: {err}") from err


def decode_rdt_request(data: bytes) -> RdtRequest:
    """Unpack an 8-byte RDT request; the header must be 0x1234 and the command known."""
    if len(data) != RDT_REQUEST.size:
        raise NetFtCodecError(f"an RDT request is {RDT_REQUEST.size} bytes, got {len(data)}")
    header, command, sample_count = RDT_REQUEST.unpack(data)
    if header != COMMAND_HEADER:
        raise NetFtCodecError(f"RDT request header is 0x{header:04x}, expected 0x1234")
    try:
        return RdtRequest(RdtCommand(command), sample_count)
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
    """

    scaling: RdtScaling
    rdt_rate_hz: int
    max_ranges: tuple[float, ...]
    rdt_buffer_size: int | None = None
    internal_rate_hz: int | None = None
    calibration_serial: str | None = None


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


def _document(root_tag: str, elements: Sequence[tuple[str, str]]) -> bytes:
    root = ET.Element(root_tag)
    for tag, text in elements:
        ET.SubElement(root, tag).text = text
    return cast(bytes, ET.tostring(root, encoding="utf-8", xml_declaration=True))


def _join(values: Sequence[float]) -> str:
    return ";".join(repr(float(v)) for v in values)


def parse_netftapi2(data: bytes | str) -> NetFtSettings:
    """Parse ``/netftapi2.xml``; ``comrdtbsiz``, ``runrate`` and ``cfgcalsn`` are optional."""
    root = _parse_root(data, "netft")
    buffer_size = _optional_text(root, "comrdtbsiz")
    internal_rate = _optional_text(root, "runrate")
    return NetFtSettings(
        scaling=_scaling(root, "cfgcpf", "cfgcpt", "scfgfu", "scfgtu"),
        rdt_rate_hz=_int(root, "comrdtrate"),
        max_ranges=_ranges(root, "cfgmr"),
        rdt_buffer_size=None if buffer_size is None else _int(root, "comrdtbsiz", buffer_size),
        internal_rate_hz=None if internal_rate is None else _int(root, "runrate", internal_rate),
        calibration_serial=_optional_text(root, "cfgcalsn"),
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
    if settings.calibration_serial is not None:
        elements.append(("cfgcalsn", settings.calibration_serial))
    return _document("netft", elements)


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
    return _document(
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
