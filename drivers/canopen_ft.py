"""A six-axis F/T sensor on CANopen: the ftbridge profile, its PDO codec and the driver.

The object dictionary is shipped as ``ftsensor.eds`` next to this module (CiA 306, read
with :func:`canopen.import_od`). It follows the CoE dictionary of ATI's EtherCAT F/T
(docs/protocols.md, CANopen); what no vendor document fixes is marked *unverified* and kept
configurable:

=========  ====================================================================
0x6000     readings, sub 1..6 = Fx, Fy, Fz, Tx, Ty, Tz, int32 counts
0x6010     status code, uint32 (0 = healthy; :class:`FtStatus`)
0x6020     sample counter, uint32, one per SYNC the sensor answers, wraps at 2**32
0x7010     control codes, sub 1, 2 (uint32); sub 1 bit 0 = bias, bit 1 = clear bias
           (*unverified*: :class:`ControlBits`, acted on at every write)
0x2020     tool transformation, sub 1..3 translation mm, sub 4..6 rotation deg (real32)
0x2040     calibration: sub 0x29/0x2A force/torque unit codes (Net F/T codes,
           *unverified*), sub 0x31/0x32 counts per force/torque unit (int32)
0x2080     diagnostic readings: sub 1..6 gages, 7 temperature (0.01 degC), 8 supply (mV)
0x2090     version, sub 1 firmware version (string)
=========  ====================================================================

Sample transport
----------------
Six int32 readings, the status and the counter are 32 bytes: four TPDOs of 8 bytes each,
all synchronous with transmission type 1 (sent once per SYNC)::

    TPDO1  0x180 + node   Fx, Fy
    TPDO2  0x280 + node   Fz, Tx
    TPDO3  0x380 + node   Ty, Tz
    TPDO4  0x480 + node   status, sample counter

A SYNC makes the sensor take one sample and send the four frames; CAN arbitration sends
the lower COB-IDs first, so one sample is TPDO1..TPDO4 in this order. The
:class:`SampleAssembler` accepts a set only when all its frames arrived in order, between two
set boundaries; a lost, repeated or reordered frame makes the whole set *incomplete*
(counted, never emitted half old, half new). The set boundaries are the SYNC frames, in the
order the bus carried them: those of another SYNC producer, or the driver's own when the bus
echoes its own frames (the bus the driver opens does: ``receive_own_messages=True``; open an
injected bus the same way). On a bus that does not echo, no SYNC is ever seen and the
driver falls back to time: one set spans at most three quarters of the SYNC period, on the
frames' receive time stamps (kernel or hardware time with real interfaces; in-process
emulators on a busy interpreter can exceed it and split sets). ``stats().syncs_seen`` says
which applies. The sample counter of TPDO4 numbers the set: the driver base counts its gaps,
so a set lost entirely is a gap and a set lost in part is both a gap and an incomplete set.

The driver (:class:`CanOpenFtDriver`) is a :class:`canopen.RemoteNode` over a python-can bus
(injected, or created from the configuration). At every (re)open it reads the identity, the
version, the tool transformation and the calibration by SDO, puts the node in
PRE-OPERATIONAL, writes the TPDO layout above (or reads the node's own layout), sets the
heartbeat, starts the node and, if configured, produces SYNC itself. A boot-up message
while streaming (the node restarted and lost its PDO configuration) reopens everything.

Temperature: the sensor's temperature 0x2080 sub 7 is not PDO-mappable in the profile, so
the driver reads it by SDO at every open and then every ``temperature_period_s`` on a
thread of its own (an SDO round trip must not stall the sample stream). Each reading
carries the last value read as ``temp_c``, or None once a read failed (counted in
``stats().temperature_failures``) until the next one succeeds. Per-kelvin drift moves
over minutes; a value up to one period old is what the compensation needs.
"""

from __future__ import annotations

import contextlib
import math
import queue
import struct
import threading
import time
import types
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntFlag
from importlib import resources
from typing import Any, NamedTuple, TypeVar, cast

import can
import canopen
import numpy as np
from canopen.nmt import NMT_STATES
from canopen.objectdictionary import ODVariable
from canopen.pdo import PdoMap
from numpy.typing import NDArray

from ftbridge.drivers.base import Decoded, DriverBase, DriverError, DriverOptions
from ftbridge.drivers.netft_codec import ForceUnit, RdtScaling, TorqueUnit, counts_to_si
from ftbridge.errors import ConfigError, FtBridgeError

FloatArray = NDArray[np.float64]
ObjectKey = tuple[int, int]
_T = TypeVar("_T")

# --- profile ---------------------------------------------------------------------------------

#: The EDS shipped in this package.
EDS_RESOURCE = "ftsensor.eds"

DEVICE_TYPE_INDEX = 0x1000
SYNC_COB_ID_INDEX = 0x1005
HEARTBEAT_INDEX = 0x1017
IDENTITY_INDEX = 0x1018
TOOL_TRANSFORM_INDEX = 0x2020
CALIBRATION_INDEX = 0x2040
DIAGNOSTICS_INDEX = 0x2080
VERSION_INDEX = 0x2090
READINGS_INDEX = 0x6000
STATUS_INDEX = 0x6010
SAMPLE_COUNTER_INDEX = 0x6020
CONTROL_INDEX = 0x7010

#: Sub-indices of the calibration object 0x2040.
FORCE_UNITS_SUB = 0x29
TORQUE_UNITS_SUB = 0x2A
COUNTS_PER_FORCE_SUB = 0x31
COUNTS_PER_TORQUE_SUB = 0x32
#: Sub-index of the control word in 0x7010 that carries :class:`ControlBits`.
CONTROL_1_SUB = 1
#: Sub-index of the temperature (0.01 deg C, int32) in the diagnostic readings 0x2080.
TEMPERATURE_SUB = 7
TEMPERATURE_KEY: ObjectKey = (DIAGNOSTICS_INDEX, TEMPERATURE_SUB)

READING_KEYS: tuple[ObjectKey, ...] = tuple((READINGS_INDEX, sub) for sub in range(1, 7))
STATUS_KEY: ObjectKey = (STATUS_INDEX, 0)
SAMPLE_COUNTER_KEY: ObjectKey = (SAMPLE_COUNTER_INDEX, 0)
#: Every object one sample is made of.
SAMPLE_KEYS: tuple[ObjectKey, ...] = (*READING_KEYS, STATUS_KEY, SAMPLE_COUNTER_KEY)

#: What TPDO1..TPDO4 carry (the EDS defaults, written again by the driver at every open).
TPDO_LAYOUT: tuple[tuple[ObjectKey, ...], ...] = (
    READING_KEYS[0:2],
    READING_KEYS[2:4],
    READING_KEYS[4:6],
    (STATUS_KEY, SAMPLE_COUNTER_KEY),
)
#: Transmission type of a TPDO sent after every SYNC.
EVERY_SYNC = 1
#: Transmission types 1..240: sent after every n-th SYNC.
SYNCHRONOUS_TYPES = range(1, 241)
#: COB-ID of TPDO ``n`` (1..4) in the predefined connection set: 0x180 + 0x100 (n - 1) + node.
TPDO_COB_BASE = 0x180
#: The sample counter wraps modulo this.
SEQUENCE_MODULUS = 2**32
#: The SYNC COB-ID in 0x1005 is its low 11 bits (bit 30 = this node produces SYNC).
_COB_ID_MASK = 0x7FF


#: The bus arguments the driver sets itself (``bus_kwargs`` may not).
_DRIVER_BUS_ARGUMENTS = frozenset({"interface", "channel", "bitrate", "receive_own_messages"})


class ControlBits(IntFlag):
    """Command bits of control word 1 (0x7010 sub 1); *unverified* against a vendor
    document: each acts at every write in which it is set."""

    BIAS = 1 << 0
    CLEAR_BIAS = 1 << 1


class FtStatus(IntFlag):
    """Bits of the status code 0x6010, after ATI's EtherCAT Axia table (*unverified* for
    this profile). Any set bit makes a sample unhealthy."""

    TEMPERATURE_OUT_OF_RANGE = 1 << 0
    SUPPLY_OUT_OF_RANGE = 1 << 1
    BROKEN_GAGE = 1 << 2
    BUSY = 1 << 3
    HARDWARE_ERROR = 1 << 5
    GAGE_OUT_OF_RANGE_WARNING = 1 << 26
    GAGE_OUT_OF_RANGE = 1 << 27
    SIMULATED_ERROR = 1 << 28
    CALIBRATION_CHECKSUM_ERROR = 1 << 29
    SENSING_RANGE_EXCEEDED = 1 << 30
    ERROR = 1 << 31


def tpdo_cob_id(pdo_number: int, node_id: int) -> int:
    """COB-ID of TPDO ``pdo_number`` (1..4) in the predefined connection set."""
    if not 1 <= pdo_number <= 4:
        raise ValueError(f"pdo_number must be 1..4, got {pdo_number}")
    return TPDO_COB_BASE + 0x100 * (pdo_number - 1) + node_id


def load_object_dictionary(node_id: int) -> canopen.ObjectDictionary:
    """The profile's object dictionary (from the shipped EDS) for node ``node_id``."""
    eds = resources.files("ftbridge.drivers").joinpath(EDS_RESOURCE)
    with resources.as_file(eds) as path:
        return canopen.import_od(str(path), node_id)


def od_variable(od: canopen.ObjectDictionary, index: int, subindex: int) -> ODVariable:
    """The dictionary entry ``index:subindex``; KeyError if the profile has none."""
    variable = od.get_variable(index, subindex)
    if variable is None:
        raise KeyError(f"the object dictionary has no 0x{index:04X}:{subindex:02X}")
    return variable


# --- PDO codec -------------------------------------------------------------------------------


class CanOpenFtCodecError(FtBridgeError, ValueError):
    """A PDO frame or a PDO layout does not fit the profile."""


@dataclass(frozen=True, slots=True)
class PdoField:
    """One mapped object in a PDO frame: where it is and how it is packed."""

    key: ObjectKey
    byte_offset: int
    codec: struct.Struct


@dataclass(frozen=True, slots=True)
class PdoFrameLayout:
    """What one TPDO carries.

    Parameters
    ----------
    cob_id : int
        The frame's CAN identifier.
    transmission_type : int
        1..240: sent after every n-th SYNC.
    size : int
        Mapped length in bytes (a shorter frame is malformed).
    fields : tuple of PdoField
        The mapped sample objects (other mapped objects are skipped).
    """

    cob_id: int
    transmission_type: int
    size: int
    fields: tuple[PdoField, ...]


@dataclass(frozen=True, slots=True)
class SampleLayout:
    """The TPDOs one sample arrives in, in transmission (COB-ID) order; validated: every
    object of :data:`SAMPLE_KEYS` is mapped exactly once, and every frame is synchronous
    with one transmission type."""

    frames: tuple[PdoFrameLayout, ...]

    def __post_init__(self) -> None:
        if not self.frames:
            raise CanOpenFtCodecError("no enabled TPDO carries the sample")
        mapped = [f.key for frame in self.frames for f in frame.fields]
        missing = [k for k in SAMPLE_KEYS if k not in mapped]
        repeated = sorted({k for k in mapped if mapped.count(k) > 1})
        if missing or repeated:
            raise CanOpenFtCodecError(
                f"the TPDOs must map every sample object once: missing {_keys(missing)}, "
                f"mapped twice {_keys(repeated)}"
            )
        types = {frame.transmission_type for frame in self.frames}
        if len(types) != 1 or not types <= set(SYNCHRONOUS_TYPES):
            raise CanOpenFtCodecError(
                f"the sample TPDOs must share one synchronous transmission type (1..240), "
                f"got {sorted(types)}"
            )
        cob_ids = [frame.cob_id for frame in self.frames]
        if cob_ids != sorted(set(cob_ids)):
            raise CanOpenFtCodecError(
                f"the sample TPDOs must have distinct COB-IDs in ascending order, got {cob_ids}"
            )


def _keys(keys: Iterable[ObjectKey]) -> str:
    return "[" + ", ".join(f"0x{i:04X}:{s:02X}" for i, s in keys) + "]"


def layout_from_pdo_maps(maps: Iterable[PdoMap]) -> SampleLayout:
    """The sample layout of a node's TPDO maps (as read from or written to the node).

    Raises
    ------
    CanOpenFtCodecError
        A sample object is missing, mapped twice or not byte-aligned, or the frames are not
        synchronous with one transmission type.
    """
    frames: list[PdoFrameLayout] = []
    for pdo in maps:
        if not pdo.enabled or pdo.cob_id is None:
            continue
        fields: list[PdoField] = []
        offset_bits = 0  # mapped objects follow each other without gaps (CiA 301)
        for variable in pdo.map:
            key = (variable.index, variable.subindex)
            offset, offset_bits = offset_bits, offset_bits + variable.length
            if key not in SAMPLE_KEYS:
                continue
            data_type = variable.od.data_type
            codec = None if data_type is None else ODVariable.STRUCT_TYPES.get(data_type)
            if codec is None or offset % 8 or variable.length != 8 * codec.size:
                raise CanOpenFtCodecError(
                    f"{_keys([key])} in TPDO 0x{pdo.cob_id:X} is not a whole, byte-aligned "
                    f"{len(variable.od)}-bit value"
                )
            fields.append(PdoField(key, offset // 8, codec))
        if fields:
            frames.append(
                PdoFrameLayout(
                    pdo.cob_id, pdo.trans_type or 0, math.ceil(offset_bits / 8), tuple(fields)
                )
            )
    frames.sort(key=lambda frame: frame.cob_id)
    return SampleLayout(tuple(frames))


@dataclass(frozen=True, slots=True)
class FtSample:
    """One assembled sample as the sensor sent it.

    Attributes
    ----------
    counts : tuple of six int
        Fx, Fy, Fz, Tx, Ty, Tz in counts (0x6000 sub 1..6).
    status : int
        Status code 0x6010.
    sample_counter : int
        Sample counter 0x6020.
    """

    counts: tuple[int, int, int, int, int, int]
    status: int
    sample_counter: int


class SampleAssembler:
    """Frames in, complete samples out: the pure half of the driver's receive path.

    A set opens with its first frame (or any frame that cannot belong to the open set) and
    is complete when its frames arrived in layout order, each once. The open set is closed
    (counted incomplete unless it completed) by

    - a frame whose position does not follow the last one seen (a new set began),
    - a SYNC frame,
    - as long as no SYNC frame has been seen (a bus that does not echo the driver's own
      SYNC), a frame more than ``set_window_s`` after the set's first frame: the frames
      of one SYNC arrive within a fraction of the period, those of the next a period later.

    Order alone cannot tell the tail of one set from the head of the next when frames are
    lost on both sides (TPDO1, TPDO2 of one SYNC, then TPDO3, TPDO4 of the next): that is
    what the SYNC frames, or the time window, are for. An incomplete set's values are
    dropped, never emitted half old, half new; a reordered set may count as two.

    Parameters
    ----------
    layout : SampleLayout
    sync_cob_id : int
        COB-ID of the SYNC frames.
    set_window_s : float or None
        Longest span of one set's frame time stamps while no SYNC is seen (None: no limit).
    """

    def __init__(
        self, layout: SampleLayout, *, sync_cob_id: int, set_window_s: float | None = None
    ) -> None:
        if set_window_s is not None and not 0 < set_window_s < math.inf:
            raise ValueError(f"set_window_s must be positive, got {set_window_s}")
        self.layout = layout
        self.sync_cob_id = sync_cob_id
        self.set_window_s = math.inf if set_window_s is None else set_window_s
        self._position = {frame.cob_id: i for i, frame in enumerate(layout.frames)}
        self._values: dict[ObjectKey, int] = {}
        self._last = -1  # position of the open set's last frame; -1: no open set
        self._opened_s = 0.0  # time stamp of the open set's first frame
        self._broken = False  # the open set lost a frame: it can no longer complete
        self.complete_sets = 0
        self.incomplete_sets = 0
        self.syncs = 0
        self.stray_frames = 0

    def push(self, cob_id: int, data: bytes, timestamp_s: float = 0.0) -> FtSample | None:
        """Feed one frame received at ``timestamp_s``; returns the sample it completes.

        Raises
        ------
        CanOpenFtCodecError
            The frame is shorter than its mapping (its set is then incomplete).
        """
        if cob_id == self.sync_cob_id:
            self.syncs += 1
            self._close_open_set()
            return None
        position = self._position.get(cob_id)
        if position is None:
            self.stray_frames += 1
            return None
        late = not self.syncs and timestamp_s - self._opened_s > self.set_window_s
        if position <= self._last or late:
            self._close_open_set()
        if self._last < 0:
            self._opened_s = timestamp_s
            self._broken = position != 0
        elif position != self._last + 1:
            self._broken = True
        self._last = position
        if self._broken:
            return None
        frame = self.layout.frames[position]
        if len(data) < frame.size:
            self._broken = True
            raise CanOpenFtCodecError(
                f"PDO 0x{cob_id:X} has {len(data)} bytes, its mapping needs {frame.size}"
            )
        for f in frame.fields:
            (self._values[f.key],) = f.codec.unpack_from(data, f.byte_offset)
        if position < len(self.layout.frames) - 1:
            return None
        values = self._values
        self._values = {}
        self._last = -1
        self.complete_sets += 1
        counts = cast(tuple[int, int, int, int, int, int], tuple(values[k] for k in READING_KEYS))
        return FtSample(counts, values[STATUS_KEY], values[SAMPLE_COUNTER_KEY])

    def _close_open_set(self) -> None:
        if self._last >= 0:
            self.incomplete_sets += 1
        self._values = {}
        self._last = -1
        self._broken = False


# --- driver ----------------------------------------------------------------------------------


class CanOpenSdoAbortError(DriverError):
    """The node aborted an SDO transfer; ``abort_code`` is the CiA 301 abort code.

    Attributes
    ----------
    abort_code : int
    node_id : int
    what : str
        The transfer that was aborted, e.g. ``"read of 0x2040:31 (Counts per force)"``.
    """

    def __init__(self, node_id: int, what: str, abort_code: int) -> None:
        meaning = canopen.SdoAbortedError.CODES.get(abort_code, "unknown abort code")
        super().__init__(
            f"CANopen node {node_id} aborted the SDO {what} with code 0x{abort_code:08X}: {meaning}"
        )
        self.node_id = node_id
        self.what = what
        self.abort_code = abort_code


def _check_int(name: str, value: object, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"canopen_ft.{name} must be an integer in {low}..{high}, got {value!r}")


def _check_positive(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
        raise ConfigError(f"canopen_ft.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True, slots=True)
class CanOpenFtConfig:
    """Which node, on which bus, and how to stream from it (validated on construction).

    Parameters
    ----------
    node_id : int
        CANopen node id, 1..127.
    interface, channel : str
        python-can interface and channel of the bus the driver opens itself (ignored when a
        bus is injected).
    bitrate : int or None
        Bit rate of that bus (None: the interface's default or configuration).
    bus_kwargs : mapping
        Further keyword arguments of that interface (``host``, ``port`` of socketcand, ...),
        copied into a read-only mapping.
    sync_period_s : float or None
        Period of the SYNC the driver produces; None expects another SYNC producer on the
        bus.
    configure_pdos : bool
        Write the profile's TPDO layout at every open (True) or use the node's own layout
        as read by SDO (False; it must still map every sample object synchronously).
    heartbeat_ms : int
        Producer heartbeat time written to 0x1017 (0 leaves the node's setting alone).
    sdo_timeout_s : float
        How long each SDO request waits for its answer.
    counter_rate_hz : int or None
        Rate of the sample counter if it is a clock (device time = counter / rate); None
        leaves ``device_time_ns`` unset.
    temperature_period_s : float or None
        Period of the SDO read of the temperature (0x2080 sub 7) that the readings carry;
        None reads it never (readings then carry no temperature).
    options : DriverOptions
        Queue, silence and backoff settings of the receive thread.
    """

    node_id: int = 1
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None
    bus_kwargs: Mapping[str, Any] = field(default_factory=dict)
    sync_period_s: float | None = 0.002
    configure_pdos: bool = True
    heartbeat_ms: int = 100
    sdo_timeout_s: float = 0.3
    counter_rate_hz: int | None = None
    temperature_period_s: float | None = 1.0
    options: DriverOptions = field(default_factory=DriverOptions)

    def __post_init__(self) -> None:
        _check_int("node_id", self.node_id, 1, 127)
        for name in ("interface", "channel"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ConfigError(f"canopen_ft.{name} must be a non-empty string, got {value!r}")
        if self.bitrate is not None:
            _check_int("bitrate", self.bitrate, 1, 8_000_000)
        if not isinstance(self.bus_kwargs, Mapping) or not all(
            isinstance(k, str) for k in self.bus_kwargs
        ):
            raise ConfigError(
                f"canopen_ft.bus_kwargs must map names to values, got {self.bus_kwargs!r}"
            )
        reserved = _DRIVER_BUS_ARGUMENTS & set(self.bus_kwargs)
        if reserved:
            raise ConfigError(f"canopen_ft.bus_kwargs may not set {', '.join(sorted(reserved))}")
        object.__setattr__(self, "bus_kwargs", types.MappingProxyType(dict(self.bus_kwargs)))
        if self.sync_period_s is not None:
            _check_positive("sync_period_s", self.sync_period_s)
        if not isinstance(self.configure_pdos, bool):
            raise ConfigError(
                f"canopen_ft.configure_pdos must be true or false, got {self.configure_pdos!r}"
            )
        _check_int("heartbeat_ms", self.heartbeat_ms, 0, 0xFFFF)
        _check_positive("sdo_timeout_s", self.sdo_timeout_s)
        if self.counter_rate_hz is not None:
            _check_int("counter_rate_hz", self.counter_rate_hz, 1, 10_000_000)
        if self.temperature_period_s is not None:
            _check_positive("temperature_period_s", self.temperature_period_s)
        if not isinstance(self.options, DriverOptions):
            raise ConfigError(f"canopen_ft.options must be DriverOptions, got {self.options!r}")


@dataclass(frozen=True, slots=True)
class CanOpenFtDeviceInfo:
    """What the driver read from the node at its last open.

    Attributes
    ----------
    device_type : int
        0x1000.
    vendor_id, product_code, revision, serial_number : int
        Identity 0x1018 sub 1..4.
    firmware_version : str
        0x2090 sub 1.
    scaling : RdtScaling
        Counts per force/torque unit and the units (0x2040).
    tool_transform : tuple of six float
        0x2020: translation x, y, z in mm, rotation x, y, z in degrees (all zero: readings
        are in the sensor's own frame).
    """

    device_type: int
    vendor_id: int
    product_code: int
    revision: int
    serial_number: int
    firmware_version: str
    scaling: RdtScaling
    tool_transform: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class DiagnosticReadings:
    """0x2080: raw gage counts, temperature and supply voltage (units *unverified*)."""

    gages: tuple[int, ...]
    temperature_c: float
    supply_v: float


@dataclass(frozen=True, slots=True, eq=False)
class CanOpenFtReading:
    """One assembled sample and its wrench.

    Attributes
    ----------
    sample : FtSample
        As received: counts, status, sample counter.
    wrench : ndarray, shape (6,)
        ``[Fx, Fy, Fz]`` in N, ``[Tx, Ty, Tz]`` in N*m, scaled with the node's own
        calibration (0x2040).
    temp_c : float or None
        The sensor temperature last read from 0x2080 sub 7 (deg C), None when it is not
        read or the last read failed.
    """

    sample: FtSample
    wrench: FloatArray
    temp_c: float | None = None

    @property
    def counts(self) -> tuple[int, ...]:
        """Fx, Fy, Fz, Tx, Ty, Tz counts (0x6000 sub 1..6)."""
        return self.sample.counts

    @property
    def status(self) -> int:
        """The status code 0x6010."""
        return self.sample.status

    @property
    def healthy(self) -> bool:
        """True when the status code is 0."""
        return self.sample.status == 0

    @property
    def saturated(self) -> bool:
        """True when the sensing range was exceeded."""
        return canopen_saturated(self.sample.status)


def canopen_saturated(status: int) -> bool:
    """Whether a status code 0x6010 has :attr:`FtStatus.SENSING_RANGE_EXCEEDED`."""
    return bool(status & FtStatus.SENSING_RANGE_EXCEEDED)


@dataclass(frozen=True, slots=True)
class CanOpenFtStats:
    """PDO assembly and NMT state, beside the base's :meth:`~DriverBase.health`.

    ``complete_sets``, ``incomplete_sets``, ``stray_frames`` and ``syncs_seen`` count since
    the driver was created (over reconnects); ``nmt_state`` is the state of the last
    heartbeat (None before the first), ``heartbeat_age_s`` its age; ``boot_ups`` counts the
    node's boot-up messages seen while open. ``temperature_c`` is what the readings carry
    now (None: not read, or the last read failed); ``temperature_failures`` counts the
    temperature reads that failed.
    """

    complete_sets: int
    incomplete_sets: int
    stray_frames: int
    syncs_seen: int
    nmt_state: str | None
    heartbeat_age_s: float | None
    boot_ups: int
    temperature_c: float | None = None
    temperature_failures: int = 0


class _Frame(NamedTuple):
    cob_id: int
    data: bytes
    timestamp_s: float


class FtNetwork(canopen.Network):
    """A :class:`canopen.Network` whose receive thread stops within 50 ms (the default
    waits up to a second), so opening and closing a node is quick."""

    NOTIFIER_CYCLE = 0.05


#: NMT state byte in heartbeats (CiA 301) -> canopen's state name.
_NMT_STATE_NAMES = NMT_STATES
#: Longest span of one set's frames, as a fraction of the SYNC period the driver produces.
_SET_WINDOW_FRACTION = 0.75
#: Heartbeat state byte of a boot-up message.
_BOOT_UP = 0
#: NMT command specifiers (CiA 301).
_NMT_START = 0x01
_NMT_PRE_OPERATIONAL = 0x80


@dataclass(frozen=True, slots=True)
class _AssemblyCounts:
    complete_sets: int = 0
    incomplete_sets: int = 0
    stray_frames: int = 0
    syncs: int = 0

    def plus(self, assembler: SampleAssembler | None) -> _AssemblyCounts:
        if assembler is None:
            return self
        return _AssemblyCounts(
            self.complete_sets + assembler.complete_sets,
            self.incomplete_sets + assembler.incomplete_sets,
            self.stray_frames + assembler.stray_frames,
            self.syncs + assembler.syncs,
        )


class CanOpenFtDriver(DriverBase[_Frame, CanOpenFtReading]):
    """CANopen F/T client over python-can: see the module docstring.

    Parameters
    ----------
    config : CanOpenFtConfig
    bus : can.BusABC or None
        A bus owned by the caller (left open on close), best opened with
        ``receive_own_messages=True`` (see the module docstring); None opens
        ``config.interface``/``config.channel`` at start and shuts it down on close.

    Examples
    --------
    >>> config = CanOpenFtConfig(node_id=5, channel="can0")
    >>> with CanOpenFtDriver(config) as sensor:  # doctest: +SKIP
    ...     sample = sensor.recv(timeout_s=1.0)
    """

    malformed_input_errors = (CanOpenFtCodecError,)

    def __init__(self, config: CanOpenFtConfig, bus: can.BusABC | None = None) -> None:
        where = f"{config.interface}:{config.channel}" if bus is None else bus.channel_info
        super().__init__(
            f"canopen_ft@{where}#{config.node_id}",
            options=config.options,
            sequence_modulus=SEQUENCE_MODULUS,
        )
        self._config = config
        self._injected_bus = bus
        self._owned_bus: can.BusABC | None = None
        self._network: FtNetwork | None = None
        self._node: canopen.RemoteNode | None = None
        self._subscriptions: list[int] = []
        self._sync_task: can.broadcastmanager.CyclicSendTaskABC | None = None
        self._inbox: queue.SimpleQueue[_Frame] = queue.SimpleQueue()
        self._sdo_lock = threading.Lock()
        self._device_info: CanOpenFtDeviceInfo | None = None
        self._layout: SampleLayout | None = None
        self._assembler: SampleAssembler | None = None
        self._closed_sessions = _AssemblyCounts()
        self._nmt_state: int | None = None
        self._heartbeat_ns: int | None = None
        self._boot_ups = 0
        self._rebooted = False
        #: The last temperature read (deg C), which every reading carries.
        self._temp_c: float | None = None
        self._temperature_failures = 0
        self._temperature_stop = threading.Event()
        self._temperature_thread: threading.Thread | None = None

    # --- what was read from the node ---------------------------------------------------

    @property
    def config(self) -> CanOpenFtConfig:
        return self._config

    @property
    def device_info(self) -> CanOpenFtDeviceInfo:
        """Identity, version, tool transformation and calibration (after :meth:`start`)."""
        if self._device_info is None:
            raise DriverError(f"{self._name}: the device is read by start()")
        return self._device_info

    @property
    def layout(self) -> SampleLayout:
        """The TPDO layout in use (after :meth:`start`)."""
        if self._layout is None:
            raise DriverError(f"{self._name}: the PDO layout is set up by start()")
        return self._layout

    def stats(self) -> CanOpenFtStats:
        """PDO assembly counters and the node's NMT state."""
        counts = self._closed_sessions.plus(self._assembler)
        state = self._nmt_state
        heartbeat_ns = self._heartbeat_ns
        return CanOpenFtStats(
            complete_sets=counts.complete_sets,
            incomplete_sets=counts.incomplete_sets,
            stray_frames=counts.stray_frames,
            syncs_seen=counts.syncs,
            nmt_state=None if state is None else _NMT_STATE_NAMES.get(state, f"0x{state:02X}"),
            heartbeat_age_s=None
            if heartbeat_ns is None
            else (time.monotonic_ns() - heartbeat_ns) / 1e9,
            boot_ups=self._boot_ups,
            temperature_c=self._temp_c,
            temperature_failures=self._temperature_failures,
        )

    # --- commands ----------------------------------------------------------------------

    def bias(self) -> None:
        """Bias the sensor: it subtracts its current reading from then on (SDO write of
        :attr:`ControlBits.BIAS` to 0x7010 sub 1)."""
        self._write(CONTROL_INDEX, CONTROL_1_SUB, int(ControlBits.BIAS))

    def clear_bias(self) -> None:
        """Remove the bias (SDO write of :attr:`ControlBits.CLEAR_BIAS`)."""
        self._write(CONTROL_INDEX, CONTROL_1_SUB, int(ControlBits.CLEAR_BIAS))

    def read_diagnostics(self) -> DiagnosticReadings:
        """Read 0x2080 by SDO."""
        gages = tuple(self._read_int(DIAGNOSTICS_INDEX, sub) for sub in range(1, 7))
        temperature = self._read_int(DIAGNOSTICS_INDEX, 7)
        supply = self._read_int(DIAGNOSTICS_INDEX, 8)
        # T = 0x2080:07 * 0.01 degC, U = 0x2080:08 * 1 mV
        return DiagnosticReadings(gages, temperature / 100.0, supply / 1000.0)

    def _read_temperature(self) -> None:
        """Read 0x2080 sub 7 into what the readings carry; a failure leaves None."""
        try:
            centi_c = self._read_int(*TEMPERATURE_KEY)
        except DriverError:
            self._temp_c = None
            self._temperature_failures += 1
            return
        self._temp_c = centi_c / 100.0  # T = 0x2080:07 * 0.01 degC

    def _poll_temperature(self, stop: threading.Event, period_s: float) -> None:
        while not stop.wait(period_s):
            self._read_temperature()

    def _start_temperature_polling(self) -> None:
        period_s = self._config.temperature_period_s
        if period_s is None:
            return
        self._read_temperature()
        stop = threading.Event()
        thread = threading.Thread(
            target=self._poll_temperature,
            args=(stop, period_s),
            name=f"{self._name}-temperature",
            daemon=True,
        )
        self._temperature_stop, self._temperature_thread = stop, thread
        thread.start()

    def _stop_temperature_polling(self) -> None:
        self._temperature_stop.set()
        thread, self._temperature_thread = self._temperature_thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join()

    # --- SDO -----------------------------------------------------------------------------

    def _require_node(self) -> canopen.RemoteNode:
        node = self._node
        if node is None:
            raise DriverError(
                f"{self._name} is not connected (not started, closed or reconnecting)"
            )
        return node

    def _request(self, what: str, transfer: Callable[[], _T]) -> _T:
        """Run one request to the node (SDO transfers, NMT, SYNC), one at a time, turning
        canopen's and python-can's errors into ours."""
        node_id = self._config.node_id
        with self._sdo_lock:
            try:
                return transfer()
            except canopen.SdoAbortedError as err:
                raise CanOpenSdoAbortError(node_id, what, err.code) from err
            except canopen.SdoCommunicationError as err:
                raise DriverError(f"CANopen node {node_id}: SDO {what} failed: {err}") from err
            except can.CanError as err:
                raise DriverError(f"CANopen node {node_id}: {what}: bus error: {err}") from err

    def _read(self, index: int, subindex: int) -> int | float | str | bytes:
        node = self._require_node()
        variable = od_variable(node.object_dictionary, index, subindex)
        what = f"read of 0x{index:04X}:{subindex:02X} ({variable.name})"
        data = self._request(what, lambda: node.sdo.upload(index, subindex))
        value = variable.decode_raw(data)
        if isinstance(value, bytearray):
            return bytes(value)
        return value

    def _read_int(self, index: int, subindex: int) -> int:
        value = self._read(index, subindex)
        if not isinstance(value, int):
            raise DriverError(f"0x{index:04X}:{subindex:02X} read as {value!r}, not an integer")
        return value

    def _read_float(self, index: int, subindex: int) -> float:
        value = self._read(index, subindex)
        if not isinstance(value, int | float):
            raise DriverError(f"0x{index:04X}:{subindex:02X} read as {value!r}, not a number")
        return float(value)

    def _write(self, index: int, subindex: int, value: int) -> None:
        node = self._require_node()
        variable = od_variable(node.object_dictionary, index, subindex)
        what = f"write of 0x{index:04X}:{subindex:02X} ({variable.name})"
        data = variable.encode_raw(value)
        self._request(what, lambda: node.sdo.download(index, subindex, data))

    # --- open: device, PDOs, NMT, SYNC ------------------------------------------------

    def _read_device_info(self) -> CanOpenFtDeviceInfo:
        counts_per_force = self._read_int(CALIBRATION_INDEX, COUNTS_PER_FORCE_SUB)
        counts_per_torque = self._read_int(CALIBRATION_INDEX, COUNTS_PER_TORQUE_SUB)
        force_unit = self._read_int(CALIBRATION_INDEX, FORCE_UNITS_SUB)
        torque_unit = self._read_int(CALIBRATION_INDEX, TORQUE_UNITS_SUB)
        try:
            scaling = RdtScaling(
                counts_per_force, counts_per_torque, ForceUnit(force_unit), TorqueUnit(torque_unit)
            )
        except ValueError as err:
            raise DriverError(f"{self._name}: the calibration 0x2040 is unusable: {err}") from err
        return CanOpenFtDeviceInfo(
            device_type=self._read_int(DEVICE_TYPE_INDEX, 0),
            vendor_id=self._read_int(IDENTITY_INDEX, 1),
            product_code=self._read_int(IDENTITY_INDEX, 2),
            revision=self._read_int(IDENTITY_INDEX, 3),
            serial_number=self._read_int(IDENTITY_INDEX, 4),
            firmware_version=str(self._read(VERSION_INDEX, 1)),
            scaling=scaling,
            tool_transform=tuple(
                self._read_float(TOOL_TRANSFORM_INDEX, sub) for sub in range(1, 7)
            ),
        )

    def _tpdo_maps(self, node: canopen.RemoteNode) -> Iterator[PdoMap]:
        maps = node.tpdo.map
        assert maps is not None  # a TPDO object always has its maps
        for number in sorted(maps):
            yield maps[number]

    def _setup_pdos(self, node: canopen.RemoteNode) -> SampleLayout:
        """Write the profile's TPDO layout (or read the node's), return what is mapped."""
        node_id = self._config.node_id
        maps = list(self._tpdo_maps(node))
        if self._config.configure_pdos:
            if len(maps) < len(TPDO_LAYOUT):
                raise DriverError(f"{self._name}: the EDS defines fewer than 4 TPDOs")
            for number, (pdo, keys) in enumerate(zip(maps, TPDO_LAYOUT, strict=False), 1):
                pdo.clear()
                for index, subindex in keys:
                    pdo.add_variable(index, subindex)
                pdo.cob_id = tpdo_cob_id(number, node_id)
                pdo.trans_type = EVERY_SYNC
                pdo.enabled = True
                self._request(f"configuration of TPDO{number}", pdo.save)
        else:
            for number, pdo in enumerate(maps, 1):
                self._request(f"read of the TPDO{number} configuration", pdo.read)
        try:
            return layout_from_pdo_maps(maps)
        except CanOpenFtCodecError as err:
            raise DriverError(f"{self._name}: unusable TPDO layout: {err}") from err

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # Runs in the canopen network's receive thread: hand over, nothing else.
        self._inbox.put(_Frame(can_id, bytes(data), timestamp))

    def _on_heartbeat(self, state: int) -> None:
        # Runs in the canopen network's receive thread.
        self._heartbeat_ns = time.monotonic_ns()
        self._nmt_state = state
        if state == _BOOT_UP:
            self._boot_ups += 1
            self._rebooted = True

    def _subscribe(self, network: FtNetwork, cob_id: int) -> None:
        network.subscribe(cob_id, self._on_frame)
        self._subscriptions.append(cob_id)

    def _open_transport(self) -> None:
        c = self._config
        bus = self._injected_bus
        if bus is None:
            try:
                # Own frames echoed: the driver sees the SYNCs it produces, in bus order.
                kwargs = dict(c.bus_kwargs)
                if c.bitrate is not None:
                    kwargs["bitrate"] = c.bitrate
                bus = can.Bus(
                    interface=c.interface,
                    channel=c.channel,
                    receive_own_messages=True,
                    **kwargs,
                )
            except (can.CanError, OSError) as err:
                raise DriverError(f"{self._name}: cannot open the bus: {err}") from err
            self._owned_bus = bus
        network = FtNetwork(bus)
        self._network = network
        self._inbox = queue.SimpleQueue()
        self._rebooted = False
        network.connect()
        node = canopen.RemoteNode(c.node_id, load_object_dictionary(c.node_id))
        node.sdo.RESPONSE_TIMEOUT = c.sdo_timeout_s
        network.add_node(node)
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self._node = node
        self._device_info = self._read_device_info()
        # PDO mapping may only change outside OPERATIONAL (CiA 301).
        self._request(
            "NMT enter pre-operational", lambda: node.nmt.send_command(_NMT_PRE_OPERATIONAL)
        )
        layout = self._setup_pdos(node)
        if c.heartbeat_ms:
            self._write(HEARTBEAT_INDEX, 0, c.heartbeat_ms)
        # The SYNC COB-ID the node consumes (0x1005, bits 0..10): produced there (and seen if
        # the bus echoes the driver's own frames) or produced by another node.
        sync_cob_id = self._read_int(SYNC_COB_ID_INDEX, 0) & _COB_ID_MASK
        self._subscribe(network, sync_cob_id)
        for frame in layout.frames:
            self._subscribe(network, frame.cob_id)
        self._layout = layout
        window_s = None if c.sync_period_s is None else _SET_WINDOW_FRACTION * c.sync_period_s
        self._assembler = SampleAssembler(layout, sync_cob_id=sync_cob_id, set_window_s=window_s)
        self._configure_sequence(stride=1, counter_rate_hz=c.counter_rate_hz)
        self._request("NMT start", lambda: node.nmt.send_command(_NMT_START))
        if c.sync_period_s is not None:
            sync = can.Message(arbitration_id=sync_cob_id, data=b"", is_extended_id=False)
            period_s = c.sync_period_s
            self._sync_task = self._request("SYNC start", lambda: bus.send_periodic(sync, period_s))
        self._start_temperature_polling()
        self._expect_input_from_now()

    def _read_raw(self, timeout_s: float) -> _Frame | None:
        if self._network is None:
            raise DriverError(f"{self._name} has no open network")
        if self._rebooted:
            raise DriverError(
                f"CANopen node {self._config.node_id} sent a boot-up message: it restarted "
                "and lost its PDO configuration"
            )
        try:
            if timeout_s <= 0:
                return self._inbox.get_nowait()
            return self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            notifier = self._network.notifier
            if notifier is not None and notifier.exception is not None:
                raise DriverError(
                    f"{self._name}: the bus failed: {notifier.exception}"
                ) from notifier.exception
            return None

    def _decode(self, raw: _Frame) -> Sequence[Decoded[CanOpenFtReading]]:
        assembler = self._assembler
        if assembler is None:
            return ()
        sample = assembler.push(raw.cob_id, raw.data, raw.timestamp_s)
        if sample is None:
            return ()
        wrench = counts_to_si(sample.counts, self.device_info.scaling)
        return (Decoded(sample.sample_counter, CanOpenFtReading(sample, wrench, self._temp_c)),)

    def _close_transport(self) -> None:
        # First, while the node is still there: a read in flight ends within the SDO timeout.
        self._stop_temperature_polling()
        network, self._network = self._network, None
        node, self._node = self._node, None
        assembler, self._assembler = self._assembler, None
        self._closed_sessions = self._closed_sessions.plus(assembler)
        sync_task, self._sync_task = self._sync_task, None
        if sync_task is not None:
            with contextlib.suppress(can.CanError, ValueError):
                sync_task.stop()
        if network is not None:
            for cob_id in self._subscriptions:
                with contextlib.suppress(KeyError, ValueError):
                    network.unsubscribe(cob_id, self._on_frame)
            if network.notifier is not None:
                network.notifier.stop(network.NOTIFIER_SHUTDOWN_TIMEOUT)
            if node is not None:
                del network[self._config.node_id]
        self._subscriptions = []
        bus, self._owned_bus = self._owned_bus, None
        if bus is not None:
            bus.shutdown()
