"""An ATI Net F/T on a python-can bus: answers data and bias requests with the codec's frames.

The device side is :class:`NetFtCanDevice`, a state machine with no bus: request frames go
in, reply frames that are due at a given time come out. :class:`NetFtCanEmulator` serves
it on any python-can bus (a ``virtual`` channel in tests) from one thread.

Device model
------------
- The box samples internally at ``internal_rate_hz``; the sample number is the index of an
  internal sample since power-up (from ``initial_sample_number``; 32 bits in long data,
  the low 16 bits in short data). Sample ``f`` is taken at the device time
  ``t = power_up_s + (f - initial_sample_number) / internal_rate_hz`` in host monotonic
  seconds, and its wrench comes from a :class:`WrenchSource` in N and N*m.
- A long-data (``0x01``) or short-data (``0x02``) request is answered with the latest
  internal sample: the first frame ``reply_latency_s`` after the request, the next ones
  ``frame_interval_s`` apart (0 and 0: all at once). Counts are ``round(cp * (w - bias))``
  with the long or the short counts per unit, clipped to int32 / int16.
- A bias request (``0x04``) stores the current wrench; later replies subtract it.
- Any new request aborts a reply in progress: its remaining frames are never sent.
- A saturated reading (the source says so, or a count clips) sets and latches
  ``SATURATION | ERROR`` in the status word (the RDT bit assignment, *unverified* on CAN);
  short data carries the upper 16 bits of it.
- Frames to other IDs are ignored; a malformed frame to the base ID is counted and ignored.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import can
import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.netft_can import frame_from_message, frame_to_message
from ftbridge.drivers.netft_can_codec import (
    CanFrame,
    Command,
    NetFtCanCodecError,
    NetFtCanSample,
    ReplyKind,
    check_base_id,
    decode_request,
    encode_reply,
    wrench_to_counts,
)
from ftbridge.drivers.netft_codec import RdtStatus
from ftbridge.sim_devices.lifecycle import EmulatorBase, Worker
from ftbridge.sim_devices.netft_emulator import WrenchSource

FloatArray = NDArray[np.float64]

_log = logging.getLogger(__name__)

#: How long the emulator thread blocks before looking at the stop flag.
_POLL_S = 0.05
_SATURATED = int(RdtStatus.SATURATION | RdtStatus.ERROR)
#: (low, high) of one count and the sample-number modulus, per reply kind.
_COUNT_RANGE = {ReplyKind.LONG: (-(2**31), 2**31 - 1), ReplyKind.SHORT: (-(2**15), 2**15 - 1)}
_MODULUS = {ReplyKind.LONG: 2**32, ReplyKind.SHORT: 2**16}
_REPLY_OF_COMMAND = {Command.LONG_DATA: ReplyKind.LONG, Command.SHORT_DATA: ReplyKind.SHORT}


@dataclass(frozen=True, slots=True)
class NetFtCanEmulatorConfig:
    """The emulated box (validated on construction).

    Parameters
    ----------
    base_id : int
        Base ID (the box's DIP switches).
    counts_per_force, counts_per_torque : float
        Counts per N and per N*m of long data.
    short_counts_per_force, short_counts_per_torque : float
        Counts per N and per N*m of short data.
    internal_rate_hz : int
        Internal sample rate, at which the sample number advances.
    initial_sample_number : int
        Sample number at power-up (set near 2**32 or 2**16 to exercise the wrap).
    reply_latency_s : float
        From a request to the first frame of its reply.
    frame_interval_s : float
        Between the frames of one reply.
    """

    base_id: int = 0x100
    counts_per_force: float = 1_000_000.0
    counts_per_torque: float = 1_000_000.0
    short_counts_per_force: float = 100.0
    short_counts_per_torque: float = 1_000.0
    internal_rate_hz: int = 7000
    initial_sample_number: int = 0
    reply_latency_s: float = 0.0
    frame_interval_s: float = 0.0

    def __post_init__(self) -> None:
        check_base_id(self.base_id)
        for name in (
            "counts_per_force",
            "counts_per_torque",
            "short_counts_per_force",
            "short_counts_per_torque",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if self.internal_rate_hz < 1:
            raise ValueError(f"internal_rate_hz must be >= 1, got {self.internal_rate_hz}")
        if not 0 <= self.initial_sample_number < 2**32:
            raise ValueError(
                f"initial_sample_number must be a uint32, got {self.initial_sample_number}"
            )
        for name in ("reply_latency_s", "frame_interval_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0 and finite, got {value}")

    def scale(self, kind: ReplyKind) -> tuple[float, float]:
        """(counts per N, counts per N*m) of a reply kind."""
        if kind is ReplyKind.LONG:
            return self.counts_per_force, self.counts_per_torque
        return self.short_counts_per_force, self.short_counts_per_torque


@dataclass(frozen=True, slots=True)
class NetFtCanEmulatorStats:
    """What the emulated box saw and did.

    Attributes
    ----------
    requests : int
        Valid requests (data and bias).
    malformed_requests : int
        Frames to the base ID that are not a valid request.
    replies_started : int
        Data requests answered (first frame scheduled).
    replies_aborted : int
        Replies cut short by a new request.
    frames_sent : int
        Reply frames sent.
    send_errors : int
        Reply frames the bus refused (nobody listening, a full queue, a closed bus).
    """

    requests: int
    malformed_requests: int
    replies_started: int
    replies_aborted: int
    frames_sent: int
    send_errors: int


class NetFtCanDevice:
    """The box as a state machine (see the module docstring); not thread-safe.

    Parameters
    ----------
    config : NetFtCanEmulatorConfig
    source : WrenchSource
    power_up_s : float
        Host monotonic time of sample ``initial_sample_number``.
    """

    def __init__(
        self, config: NetFtCanEmulatorConfig, source: WrenchSource, power_up_s: float
    ) -> None:
        self.config = config
        self._source = source
        self._power_up_s = power_up_s
        self.bias_wrench: FloatArray = np.zeros(6)
        self.latched_status = 0
        self.requests = 0
        self.malformed_requests = 0
        self.replies_started = 0
        self.replies_aborted = 0
        self.frames_sent = 0
        self._reply: list[tuple[float, CanFrame]] = []  # (due time, frame), in order

    # --- device clock ------------------------------------------------------------------

    def sample_index(self, now_s: float) -> int:
        """Index of the latest internal sample at ``now_s`` (it may exceed 2**32)."""
        c = self.config
        # f = f0 + floor((t - t_power_up) * rate)
        return c.initial_sample_number + math.floor((now_s - self._power_up_s) * c.internal_rate_hz)

    def sample_time_s(self, index: int) -> float:
        """Device time of internal sample ``index``: ``t_power_up + (f - f0) / rate``."""
        c = self.config
        return self._power_up_s + (index - c.initial_sample_number) / c.internal_rate_hz

    def unwrap(self, sample_number: int, kind: ReplyKind, now_s: float) -> int:
        """The latest index at or before ``now_s`` whose wire sample number is ``sample_number``."""
        modulus = _MODULUS[kind]
        latest = self.sample_index(now_s)
        return latest - (latest - sample_number) % modulus

    # --- requests ----------------------------------------------------------------------

    def handle(self, frame: CanFrame, now_s: float) -> None:
        """Take one frame seen on the bus at ``now_s``."""
        base_id = self.config.base_id
        if frame.arbitration_id != base_id:
            return
        try:
            command = decode_request(base_id, frame)
        except NetFtCanCodecError:
            self.malformed_requests += 1
            return
        self.requests += 1
        if self._reply:
            self.replies_aborted += 1
            self._reply = []
        if command is Command.BIAS:
            self.bias_wrench = self._wrench(self.sample_index(now_s))[0]
            return
        frames = encode_reply(base_id, self._sample(_REPLY_OF_COMMAND[command], now_s))
        first_s = now_s + self.config.reply_latency_s
        self._reply = [
            (first_s + k * self.config.frame_interval_s, f) for k, f in enumerate(frames)
        ]
        self.replies_started += 1

    def _wrench(self, index: int) -> tuple[FloatArray, bool]:
        wrench, saturated = self._source.wrench_at(self.sample_time_s(index))
        return np.asarray(wrench, dtype=np.float64), bool(saturated)

    def _sample(self, kind: ReplyKind, now_s: float) -> NetFtCanSample:
        index = self.sample_index(now_s)
        wrench, saturated = self._wrench(index)
        low, high = _COUNT_RANGE[kind]
        # counts = clip(round(cp (w - w_bias)), low, high)
        counts = wrench_to_counts(wrench - self.bias_wrench, *self.config.scale(kind))
        clipped = tuple(min(max(c, low), high) for c in counts)
        if saturated or clipped != counts:
            self.latched_status |= _SATURATED
        status = self.latched_status if kind is ReplyKind.LONG else self.latched_status >> 16
        fx, fy, fz, tx, ty, tz = clipped
        return NetFtCanSample(kind, (fx, fy, fz, tx, ty, tz), status, index % _MODULUS[kind])

    # --- output ------------------------------------------------------------------------

    def next_due_s(self) -> float | None:
        """When the next reply frame is due (None when no reply is in progress)."""
        return self._reply[0][0] if self._reply else None

    def due(self, now_s: float) -> list[CanFrame]:
        """The reply frames due by ``now_s``, in order."""
        count = 0
        while count < len(self._reply) and self._reply[count][0] <= now_s:
            count += 1
        frames = [f for _, f in self._reply[:count]]
        del self._reply[:count]
        self.frames_sent += count
        return frames


class NetFtCanEmulator(EmulatorBase):
    """Serves a :class:`NetFtCanDevice` on a python-can bus from one thread.

    Parameters
    ----------
    source : WrenchSource
        What the sensor measures.
    bus : can.BusABC
        The bus the box sits on; the emulator reads and writes it but leaves its shutdown
        to the caller.
    config : NetFtCanEmulatorConfig or None

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(
        self,
        source: WrenchSource,
        bus: can.BusABC,
        config: NetFtCanEmulatorConfig | None = None,
    ) -> None:
        super().__init__()
        self.config = config or NetFtCanEmulatorConfig()
        self._bus = bus
        self._device = NetFtCanDevice(self.config, source, time.monotonic())
        self._lock = threading.Lock()
        self._send_errors = 0

    def _open(self) -> list[Worker]:
        """The thread that answers requests (the bus is the caller's, open already)."""
        return [("netft-can-emulator", self._serve)]

    @property
    def bias_wrench(self) -> FloatArray:
        """The wrench stored by the last bias request (zeros before one)."""
        with self._lock:
            return self._device.bias_wrench.copy()

    def sample_time_s(self, sample_number: int, kind: ReplyKind) -> float:
        """Device time (host monotonic s) of the internal sample a reply's sample number
        names (valid for samples taken within the last modulus of internal samples)."""
        with self._lock:
            device = self._device
            return device.sample_time_s(device.unwrap(sample_number, kind, time.monotonic()))

    def stats(self) -> NetFtCanEmulatorStats:
        with self._lock:
            d = self._device
            return NetFtCanEmulatorStats(
                requests=d.requests,
                malformed_requests=d.malformed_requests,
                replies_started=d.replies_started,
                replies_aborted=d.replies_aborted,
                frames_sent=d.frames_sent,
                send_errors=self._send_errors,
            )

    def _serve(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                frames = self._device.due(time.monotonic())
                next_due_s = self._device.next_due_s()
            for frame in frames:
                try:
                    self._bus.send(frame_to_message(frame))
                except can.CanError as err:  # nobody listening, a full queue, a closed bus
                    with self._lock:
                        self._send_errors += 1
                    _log.debug("netft can emulator: send failed: %s", err)
            timeout_s = _POLL_S
            if next_due_s is not None:
                timeout_s = min(_POLL_S, max(0.0, next_due_s - time.monotonic()))
            try:
                message = self._bus.recv(timeout_s)
            except can.CanError as err:
                _log.debug("netft can emulator: receive failed: %s", err)
                self._stop.wait(_POLL_S)
                continue
            if message is None:
                continue
            try:
                received = frame_from_message(message)
            except NetFtCanCodecError:  # a CAN FD frame: not for a classic CAN device
                continue
            if received is not None:
                with self._lock:
                    self._device.handle(received, time.monotonic())
