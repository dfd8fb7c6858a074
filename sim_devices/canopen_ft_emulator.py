"""A CANopen F/T sensor of the ftbridge profile: a :class:`canopen.LocalNode` from the shipped
EDS, on a python-can bus.

It is the counterpart of :class:`~ftbridge.drivers.canopen_ft.CanOpenFtDriver` (a
``RemoteNode``): both load the same object dictionary and leave the SDO, NMT and PDO
encoding to canopen, so the emulator shares the codec, not the driver's state machine.

Device model
------------
- Boot: a boot-up message, then PRE-OPERATIONAL; the heartbeat runs at the period in
  0x1017 (0 = none) and follows every write of it. NMT commands from the bus move the
  state (canopen's ``NmtSlave``); TPDOs are sent only in OPERATIONAL.
- Every SYNC (COB-ID from 0x1005 at boot) received in OPERATIONAL takes one sample: the
  wrench of the :class:`WrenchSource` at the host monotonic time of receipt, quantised
  with the configured counts per unit, minus the bias, clipped to int32. The sample
  counter 0x6020 numbers the samples (from ``initial_sample_counter``, wrapping at 2**32).
  A saturated reading (the source says so, or a count clips) sets
  ``SENSING_RANGE_EXCEEDED | ERROR`` in 0x6010 for that sample.
- Each enabled TPDO with a synchronous transmission type ``n`` (1..240) is sent after every
  n-th SYNC, with whatever its mapping (as last written by SDO) holds; event-driven types
  (254, 255) are not modelled and never sent. Reading 0x6000/0x6010/0x6020 by SDO gives the
  last sample.
- A write of 0x7010 sub 1 with :attr:`ControlBits.BIAS` set stores the current unbiased
  counts as the bias; with :attr:`ControlBits.CLEAR_BIAS` set (and no BIAS) it clears it.
- Calibration (0x2040), identity (0x1018) and version (0x2090) come from the configuration.
- The temperature 0x2080 sub 7 (0.01 deg C) is the :class:`TemperatureSource`'s at the
  moment it is read, when one is given; otherwise the EDS default (25.00 deg C).

Fault hooks for tests: :meth:`CanOpenFtEmulator.drop_next` (a TPDO produced but not sent:
the driver sees an incomplete set), :meth:`CanOpenFtEmulator.fail_sdo` (SDO access to an
object aborts with a given code) and :meth:`CanOpenFtEmulator.power_cycle` (the node
restarts with its EDS defaults and sends a boot-up message).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Protocol, cast

import can
import canopen
from canopen.pdo import PdoMap, PdoMaps

from ftbridge.drivers.canopen_ft import (
    CALIBRATION_INDEX,
    CONTROL_1_SUB,
    CONTROL_INDEX,
    COUNTS_PER_FORCE_SUB,
    COUNTS_PER_TORQUE_SUB,
    FORCE_UNITS_SUB,
    IDENTITY_INDEX,
    READING_KEYS,
    SAMPLE_COUNTER_KEY,
    SEQUENCE_MODULUS,
    STATUS_KEY,
    SYNC_COB_ID_INDEX,
    SYNCHRONOUS_TYPES,
    TEMPERATURE_KEY,
    TORQUE_UNITS_SUB,
    VERSION_INDEX,
    ControlBits,
    FtNetwork,
    FtStatus,
    ObjectKey,
    load_object_dictionary,
    od_variable,
)
from ftbridge.drivers.netft_codec import (
    INT32_MAX,
    INT32_MIN,
    Counts,
    ForceUnit,
    RdtScaling,
    TorqueUnit,
    si_to_counts,
)
from ftbridge.sim_devices.lifecycle import EmulatorBase, Worker
from ftbridge.sim_devices.netft_emulator import WrenchSource

_NMT_RESET_NODE = 0x81
_NMT_PRE_OPERATIONAL = 0x80
_ZERO_COUNTS: Counts = (0, 0, 0, 0, 0, 0)
_SATURATED = int(FtStatus.SENSING_RANGE_EXCEEDED | FtStatus.ERROR)


def _check_uint(name: str, value: object, bits: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 1 << bits:
        raise ValueError(f"{name} must be a uint{bits}, got {value!r}")


@dataclass(frozen=True, slots=True)
class CanOpenFtEmulatorConfig:
    """The emulated sensor (validated on construction).

    Parameters
    ----------
    node_id : int
        1..127.
    scaling : RdtScaling
        Counts per force/torque unit and the units, served in 0x2040.
    vendor_id, product_code, revision, serial_number : int
        Identity 0x1018 (uint32 each).
    firmware_version : str
        0x2090 sub 1.
    initial_sample_counter : int
        Sample counter of the first sample after boot (near 2**32 to exercise the wrap).
    """

    node_id: int = 1
    scaling: RdtScaling = field(
        default_factory=lambda: RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M)
    )
    vendor_id: int = 0
    product_code: int = 1
    revision: int = 0x0001_0000
    serial_number: int = 0x0000_1234
    firmware_version: str = "1.0.0"
    initial_sample_counter: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.node_id, bool) or not isinstance(self.node_id, int):
            raise ValueError(f"node_id must be an integer, got {self.node_id!r}")
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {self.node_id}")
        for name in ("vendor_id", "product_code", "revision", "serial_number"):
            _check_uint(name, getattr(self, name), 32)
        _check_uint("initial_sample_counter", self.initial_sample_counter, 32)
        if not isinstance(self.firmware_version, str) or not self.firmware_version.isascii():
            raise ValueError(f"firmware_version must be ASCII text, got {self.firmware_version!r}")


@dataclass(frozen=True, slots=True)
class CanOpenFtEmulatorStats:
    """Counters of the emulated sensor since :meth:`CanOpenFtEmulator.start`."""

    syncs: int
    samples: int
    frames_sent: int
    frames_dropped: int
    sdo_aborts: int
    boots: int


class _SensorNode(canopen.LocalNode):
    """canopen's LocalNode with the sensor behind its object dictionary: remote SDO access
    goes through :class:`CanOpenFtEmulator` (fault hooks, live readings, bias)."""

    def __init__(self, device: CanOpenFtEmulator, node_id: int) -> None:
        super().__init__(node_id, load_object_dictionary(node_id))
        self._device = device

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        # check_readable is set for requests from the bus (SdoServer.init_upload).
        if check_readable:
            self._device.before_remote_access(index, subindex)
        live = self._device.live_value((index, subindex))
        if live is not None:
            return od_variable(self.object_dictionary, index, subindex).encode_raw(live)
        return super().get_data(index, subindex, check_readable)

    def set_data(
        self, index: int, subindex: int, data: bytes, check_writable: bool = False
    ) -> None:
        # check_writable is set for requests from the bus (SdoServer downloads).
        if check_writable:
            self._device.before_remote_access(index, subindex)
        super().set_data(index, subindex, data, check_writable)
        self._device.after_write(index, subindex, bytes(data))


class TemperatureSource(Protocol):
    """The emulated sensor's temperature (the virtual cell's world model implements it)."""

    def temperature_at(self, t_s: float) -> float:
        """The temperature (deg C) at host monotonic time ``t_s`` (s)."""
        ...


class CanOpenFtEmulator(EmulatorBase):
    """A CANopen F/T sensor on ``bus``: see the module docstring.

    Parameters
    ----------
    source : WrenchSource
        What the sensor measures.
    bus : can.BusABC
        Owned by the caller (left open on close).
    config : CanOpenFtEmulatorConfig
    temperature : TemperatureSource, optional
        What 0x2080 sub 7 reports (by default the EDS's constant).

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(
        self,
        source: WrenchSource,
        bus: can.BusABC,
        config: CanOpenFtEmulatorConfig | None = None,
        *,
        temperature: TemperatureSource | None = None,
    ) -> None:
        super().__init__()
        self.config = config or CanOpenFtEmulatorConfig()
        self._source = source
        self._temperature = temperature
        self._bus = bus
        # Re-entrant: a SYNC re-reads the PDO maps through the node, which asks live_value.
        self._lock = threading.RLock()
        self._network: FtNetwork | None = None
        self._node: _SensorNode | None = None
        self._sync_cob_id: int | None = None
        self._pdo_maps_stale = True
        self._bias: Counts = _ZERO_COUNTS
        self._counts: Counts = _ZERO_COUNTS
        self._status = 0
        self._counter = self.config.initial_sample_counter
        self._last_counter = self._counter
        self._drops: dict[int, int] = {}
        self._sdo_failures: dict[ObjectKey, int] = {}
        self._syncs = 0
        self._samples = 0
        self._frames_sent = 0
        self._frames_dropped = 0
        self._sdo_aborts = 0
        self._boots = 0

    # --- lifecycle ---------------------------------------------------------------------

    def _open(self) -> list[Worker]:
        """Join the bus and boot (boot-up message, PRE-OPERATIONAL); canopen's receive
        thread serves from then on, so there are no workers of our own."""
        network = FtNetwork(self._bus)
        node = _SensorNode(self, self.config.node_id)
        network.add_node(node)
        self._network, self._node = network, node
        network.connect()
        # 0x1005 bits 0..10: the COB-ID of the SYNC this node consumes.
        self._sync_cob_id = int.from_bytes(node.get_data(SYNC_COB_ID_INDEX, 0), "little") & 0x7FF
        network.subscribe(self._sync_cob_id, self._on_sync)
        self.power_cycle()
        return []

    def _release(self) -> None:
        """Stop serving and leave the bus."""
        network, node = self._network, self._node
        if network is None or node is None:
            return
        # Receive thread first: a late write of 0x1017 could restart the heartbeat.
        if network.notifier is not None:
            network.notifier.stop(network.NOTIFIER_SHUTDOWN_TIMEOUT)
        node.nmt.start_heartbeat(0)  # 0 stops it
        if self._sync_cob_id is not None:
            network.unsubscribe(self._sync_cob_id, self._on_sync)
            self._sync_cob_id = None  # a start tried again must not unsubscribe it twice
        del network[self.config.node_id]

    # --- state ---------------------------------------------------------------------------

    def _require_node(self) -> _SensorNode:
        if self._node is None:
            raise self._not_started()
        return self._node

    @property
    def nmt_state(self) -> str:
        """canopen's name of the node's NMT state, e.g. ``"OPERATIONAL"``."""
        return self._require_node().nmt.state

    @property
    def bias_counts(self) -> Counts:
        with self._lock:
            return self._bias

    @property
    def sample_counter(self) -> int:
        """The sample counter of the last sample taken."""
        with self._lock:
            return self._last_counter

    def stats(self) -> CanOpenFtEmulatorStats:
        with self._lock:
            return CanOpenFtEmulatorStats(
                syncs=self._syncs,
                samples=self._samples,
                frames_sent=self._frames_sent,
                frames_dropped=self._frames_dropped,
                sdo_aborts=self._sdo_aborts,
                boots=self._boots,
            )

    # --- fault hooks -------------------------------------------------------------------

    def drop_next(self, pdo_number: int, count: int = 1) -> None:
        """The next ``count`` transmissions of TPDO ``pdo_number`` are produced but not
        sent."""
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        with self._lock:
            self._drops[pdo_number] = self._drops.get(pdo_number, 0) + count

    def fail_sdo(self, index: int, subindex: int, abort_code: int) -> None:
        """Abort every SDO access from the bus to ``index:subindex`` with ``abort_code``
        (until :meth:`clear_sdo_failures`)."""
        _check_uint("abort_code", abort_code, 32)
        with self._lock:
            self._sdo_failures[(index, subindex)] = abort_code

    def clear_sdo_failures(self) -> None:
        with self._lock:
            self._sdo_failures.clear()

    def power_cycle(self) -> None:
        """Restart: EDS defaults (PDO maps, heartbeat), no bias, the sample counter from its
        initial value, a boot-up message, then PRE-OPERATIONAL."""
        node = self._require_node()
        c = self.config
        with self._lock:
            node.nmt.start_heartbeat(0)  # 0 stops it
            node.data_store.clear()
            configured: dict[ObjectKey, int | str] = {
                (IDENTITY_INDEX, 1): c.vendor_id,
                (IDENTITY_INDEX, 2): c.product_code,
                (IDENTITY_INDEX, 3): c.revision,
                (IDENTITY_INDEX, 4): c.serial_number,
                (VERSION_INDEX, 1): c.firmware_version,
                (CALIBRATION_INDEX, FORCE_UNITS_SUB): int(c.scaling.force_unit),
                (CALIBRATION_INDEX, TORQUE_UNITS_SUB): int(c.scaling.torque_unit),
                (CALIBRATION_INDEX, COUNTS_PER_FORCE_SUB): c.scaling.counts_per_force,
                (CALIBRATION_INDEX, COUNTS_PER_TORQUE_SUB): c.scaling.counts_per_torque,
            }
            for (index, subindex), value in configured.items():
                variable = od_variable(node.object_dictionary, index, subindex)
                node.data_store.setdefault(index, {})[subindex] = variable.encode_raw(value)
            self._bias = _ZERO_COUNTS
            self._counts = _ZERO_COUNTS
            self._status = 0
            self._counter = c.initial_sample_counter
            self._last_counter = self._counter
            self._pdo_maps_stale = True
            self._boots += 1
            # INITIALISING sends the boot-up message; PRE-OPERATIONAL starts the heartbeat.
            node.nmt.send_command(_NMT_RESET_NODE)
            node.nmt.send_command(_NMT_PRE_OPERATIONAL)

    # --- the node's hooks (network receive thread) -----------------------------------------

    def before_remote_access(self, index: int, subindex: int) -> None:
        """Raise the abort injected for ``index:subindex``, if any."""
        with self._lock:
            code = self._sdo_failures.get((index, subindex))
            if code is None:
                return
            self._sdo_aborts += 1
        raise canopen.SdoAbortedError(code)

    def live_value(self, key: ObjectKey) -> int | None:
        """The last sample's value of a reading object, the temperature now (0.01 deg C),
        None for every other object."""
        if key == TEMPERATURE_KEY and self._temperature is not None:
            return round(100.0 * self._temperature.temperature_at(time.monotonic()))
        with self._lock:
            if key == STATUS_KEY:
                return self._status
            if key == SAMPLE_COUNTER_KEY:
                return self._last_counter
            if key in READING_KEYS:
                return self._counts[READING_KEYS.index(key)]
            return None

    def after_write(self, index: int, subindex: int, data: bytes) -> None:
        """React to a stored write: bias commands, PDO configuration."""
        with self._lock:
            if 0x1800 <= index <= 0x1BFF:
                self._pdo_maps_stale = True
            if (index, subindex) != (CONTROL_INDEX, CONTROL_1_SUB):
                return
            command = ControlBits(int.from_bytes(data[:4], "little") & 0b11)
            if command & ControlBits.BIAS:
                self._bias = self._measure(time.monotonic())[0]
            elif command & ControlBits.CLEAR_BIAS:
                self._bias = _ZERO_COUNTS

    # --- sampling ------------------------------------------------------------------------

    def _measure(self, t_s: float) -> tuple[Counts, bool]:
        """Unbiased counts at ``t_s`` and whether the gauges are saturated."""
        wrench, saturated = self._source.wrench_at(t_s)
        counts = si_to_counts(wrench, self.config.scaling)
        clipped = any(c in (INT32_MIN, INT32_MAX) for c in counts)
        return counts, bool(saturated) or clipped

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        node = self._require_node()
        with self._lock:
            self._syncs += 1
            if node.nmt.state != "OPERATIONAL":
                return
            maps = node.tpdo.map
            assert maps is not None  # a TPDO object always has its maps
            if self._pdo_maps_stale:
                for pdo in maps.values():
                    pdo.read()
                self._pdo_maps_stale = False
            raw, saturated = self._measure(time.monotonic())
            # counts = clip(raw - bias) to the int32 range of 0x6000
            self._counts = cast(
                Counts,
                tuple(
                    min(max(c - b, INT32_MIN), INT32_MAX)
                    for c, b in zip(raw, self._bias, strict=True)
                ),
            )
            self._status = _SATURATED if saturated else 0
            self._last_counter = self._counter
            self._counter = (self._counter + 1) % SEQUENCE_MODULUS
            self._samples += 1
            self._transmit_due(node, maps)

    def _transmit_due(self, node: _SensorNode, maps: PdoMaps) -> None:
        due: list[PdoMap] = []
        for number in sorted(maps):
            pdo = maps[number]
            every = pdo.trans_type
            if (
                not pdo.enabled
                or every is None
                or every not in SYNCHRONOUS_TYPES
                or self._syncs % every
            ):
                continue
            for variable in pdo.map:
                variable.set_data(node.get_data(variable.index, variable.subindex))
            if self._drops.get(number):
                self._drops[number] -= 1
                self._frames_dropped += 1
                continue
            due.append(pdo)
        # Encoded first, then sent back to back, as a device's CAN controller queues them.
        for pdo in due:
            pdo.transmit()
        self._frames_sent += len(due)
