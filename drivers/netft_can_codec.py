"""ATI Net F/T over CAN: request and reply frames, reply reassembly, count scaling.

Pure code over ``(arbitration id, data bytes)`` pairs (:class:`CanFrame`), independent of
python-can, shared by the driver and the emulator (docs/protocols.md, Net F/T over CAN). All
values are little-endian two's complement. With ``b`` the base ID set on the device:

==========  =====  ==================================================================
ID          DLC    data
==========  =====  ==================================================================
b           1      request: ``0x01`` long data, ``0x02`` short data, ``0x04`` bias
b + 1       8      long reply: Fx, Tx (int32)
b + 2       8      long reply: Fy, Ty (int32)
b + 3       8      long reply: Fz, Tz (int32)
b + 4       8      long reply: status, sample number (32 bits each)
b + 5       8      short reply: Fx, Tx, Fy, Ty (int16)
b + 6       8      short reply: Fz, Tz (int16), status, sample number (16 bits each)
==========  =====  ==================================================================

The manual types status and sample number as int32 (int16 in the short reply); they are a
bit field and a counter, so they are read here as unsigned integers of the same width.
A bias request has no reply; any new request aborts a reply in progress.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import FtBridgeError

#: Largest standard (11-bit) CAN identifier.
MAX_STANDARD_ID = 0x7FF
#: Highest offset from the base ID that a reply uses.
MAX_ID_OFFSET = 6

# Wire layouts, little-endian.
LONG_PAIR = struct.Struct("<ii")  # (force, torque) counts of one axis
LONG_STATUS = struct.Struct("<II")  # status, sample number
SHORT_FORCES = struct.Struct("<hhhh")  # Fx, Tx, Fy, Ty
SHORT_REST = struct.Struct("<hhHH")  # Fz, Tz, status, sample number

_INT32 = (-(2**31), 2**31 - 1)
_UINT32 = (0, 2**32 - 1)
_INT16 = (-(2**15), 2**15 - 1)
_UINT16 = (0, 2**16 - 1)


class NetFtCanCodecError(FtBridgeError, ValueError):
    """A CAN frame is not what the Net F/T protocol allows here, or a value does not fit."""


class Command(enum.IntEnum):
    """Request codes, sent as the one data byte of a frame to the base ID."""

    LONG_DATA = 0x01
    SHORT_DATA = 0x02
    BIAS = 0x04


class ReplyKind(enum.Enum):
    """Which of the two data replies a sample came from."""

    LONG = "long"
    SHORT = "short"


#: ID offsets of each reply's frames, in the order the device sends them.
REPLY_OFFSETS = {ReplyKind.LONG: (1, 2, 3, 4), ReplyKind.SHORT: (5, 6)}
_REPLY_OF_COMMAND = {Command.LONG_DATA: ReplyKind.LONG, Command.SHORT_DATA: ReplyKind.SHORT}


@dataclass(frozen=True)
class CanFrame:
    """A classic CAN data frame with a standard identifier.

    Attributes
    ----------
    arbitration_id : int
        11-bit identifier.
    data : bytes
        0 to 8 bytes; the DLC is ``len(data)``.
    """

    arbitration_id: int
    data: bytes

    def __post_init__(self) -> None:
        if not 0 <= self.arbitration_id <= MAX_STANDARD_ID:
            raise NetFtCanCodecError(
                f"arbitration_id must be a standard 11-bit ID, got {self.arbitration_id:#x}"
            )
        if len(self.data) > 8:
            raise NetFtCanCodecError(f"a CAN frame carries at most 8 bytes, got {len(self.data)}")


@dataclass(frozen=True)
class NetFtCanSample:
    """One complete data reply.

    Attributes
    ----------
    kind : ReplyKind
    counts : tuple of 6 int
        Fx, Fy, Fz, Tx, Ty, Tz in counts (int32 for long data, int16 for short data).
    status : int
        Status word (uint32 for long data, uint16 for short); 0 is healthy.
    sample_number : int
        The device's sample counter (32 bits for long data, 16 for short); wraps.
    """

    kind: ReplyKind
    counts: tuple[int, int, int, int, int, int]
    status: int
    sample_number: int

    def __post_init__(self) -> None:
        count_range, word_range = (
            (_INT32, _UINT32) if self.kind is ReplyKind.LONG else (_INT16, _UINT16)
        )
        if len(self.counts) != 6:
            raise NetFtCanCodecError(f"counts must hold 6 values, got {len(self.counts)}")
        for name, value, (low, high) in (
            *(("counts", c, count_range) for c in self.counts),
            ("status", self.status, word_range),
            ("sample_number", self.sample_number, word_range),
        ):
            if not low <= value <= high:
                raise NetFtCanCodecError(
                    f"{self.kind.value} data {name} must be in [{low}, {high}], got {value}"
                )


class ProblemKind(enum.Enum):
    """Why a reply did not become a sample."""

    #: A new request was sent before the reply was complete (includes no reply at all).
    ABORTED = "aborted"
    #: The driver gave up waiting for the rest of the reply (:meth:`Reassembler.expire`).
    TIMED_OUT = "timed_out"
    #: A reply frame arrived out of order, twice, or from the other kind of reply.
    OUT_OF_ORDER = "out_of_order"
    #: A reply frame did not carry 8 bytes.
    MALFORMED = "malformed"
    #: A reply frame arrived while no data request was outstanding.
    UNSOLICITED = "unsolicited"
    #: A frame that cannot start the pending reply arrived before it began, e.g. one still in
    #: flight from an aborted reply; the pending reply goes on.
    STALE = "stale"


@dataclass(frozen=True)
class ReplyProblem:
    """A reply that was cut short or broken, reported by :class:`Reassembler`.

    Attributes
    ----------
    kind : ProblemKind
    reply : ReplyKind or None
        The reply that was expected; ``None`` for an unsolicited frame.
    frames_received : int
        Frames of that reply received before the problem.
    detail : str
        What happened, for logs.
    """

    kind: ProblemKind
    reply: ReplyKind | None
    frames_received: int
    detail: str


def encode_request(base_id: int, command: Command) -> CanFrame:
    """The request frame: ID = base, DLC 1, data = the command code.

    Parameters
    ----------
    base_id : int
        The device's base ID.
    command : Command

    Returns
    -------
    CanFrame
    """
    check_base_id(base_id)
    return CanFrame(base_id, bytes([int(command)]))


def decode_request(base_id: int, frame: CanFrame) -> Command:
    """The command of a request frame (the emulator's side of :func:`encode_request`).

    Raises
    ------
    NetFtCanCodecError
        If the frame is not addressed to ``base_id``, is not one byte long, or carries an
        unknown command code.
    """
    check_base_id(base_id)
    if frame.arbitration_id != base_id:
        raise NetFtCanCodecError(
            f"a request goes to the base ID {base_id:#x}, got {frame.arbitration_id:#x}"
        )
    if len(frame.data) != 1:
        raise NetFtCanCodecError(f"a request carries 1 byte, got {len(frame.data)}")
    try:
        return Command(frame.data[0])
    except ValueError as err:
        raise NetFtCanCodecError(f"unknown request code {frame.data[0]:#04x}") from err


def encode_reply(base_id: int, sample: NetFtCanSample) -> tuple[CanFrame, ...]:
    """The frames of one data reply, in the order the device sends them.

    Parameters
    ----------
    base_id : int
    sample : NetFtCanSample
        Its ``kind`` selects the long (4 frames) or short (2 frames) layout.

    Returns
    -------
    tuple of CanFrame
    """
    check_base_id(base_id)
    fx, fy, fz, tx, ty, tz = sample.counts
    payloads: tuple[bytes, ...]
    if sample.kind is ReplyKind.LONG:
        payloads = (
            LONG_PAIR.pack(fx, tx),
            LONG_PAIR.pack(fy, ty),
            LONG_PAIR.pack(fz, tz),
            LONG_STATUS.pack(sample.status, sample.sample_number),
        )
    else:
        payloads = (
            SHORT_FORCES.pack(fx, tx, fy, ty),
            SHORT_REST.pack(fz, tz, sample.status, sample.sample_number),
        )
    offsets = REPLY_OFFSETS[sample.kind]
    return tuple(CanFrame(base_id + o, p) for o, p in zip(offsets, payloads, strict=True))


def decode_reply(base_id: int, frames: Sequence[CanFrame]) -> NetFtCanSample:
    """The sample carried by the complete frames of one reply, in order.

    Raises
    ------
    NetFtCanCodecError
        If the IDs are not those of one long or one short reply in order, or a frame does
        not carry 8 bytes.
    """
    check_base_id(base_id)
    offsets = tuple(f.arbitration_id - base_id for f in frames)
    kinds = [k for k, expected in REPLY_OFFSETS.items() if offsets == expected]
    if not kinds:
        raise NetFtCanCodecError(
            f"ID offsets {offsets} from base {base_id:#x} are neither a long reply "
            f"{REPLY_OFFSETS[ReplyKind.LONG]} nor a short one {REPLY_OFFSETS[ReplyKind.SHORT]}"
        )
    for frame in frames:
        _check_reply_length(frame)
    if kinds[0] is ReplyKind.LONG:
        fx, tx = LONG_PAIR.unpack(frames[0].data)
        fy, ty = LONG_PAIR.unpack(frames[1].data)
        fz, tz = LONG_PAIR.unpack(frames[2].data)
        status, sample_number = LONG_STATUS.unpack(frames[3].data)
    else:
        fx, tx, fy, ty = SHORT_FORCES.unpack(frames[0].data)
        fz, tz, status, sample_number = SHORT_REST.unpack(frames[1].data)
    return NetFtCanSample(kinds[0], (fx, fy, fz, tx, ty, tz), status, sample_number)


def counts_to_wrench(
    counts: Sequence[int], counts_per_force: float, counts_per_torque: float
) -> NDArray[np.float64]:
    """Scale counts to a wrench: ``F = counts_F / cpf`` (N), ``T = counts_T / cpt`` (N*m).

    The device's calibration gives ``cpf`` and ``cpt`` for long data (read them from the
    Ethernet side or the calibration file); the scale of short data is *unverified*: pass
    the counts per unit that apply to it.

    Parameters
    ----------
    counts : sequence of 6 int
        Fx, Fy, Fz, Tx, Ty, Tz counts.
    counts_per_force, counts_per_torque : float
        Positive and finite.

    Returns
    -------
    ndarray, shape (6,)
        ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in N and N*m.
    """
    _check_scale(counts_per_force, counts_per_torque)
    if len(counts) != 6:
        raise ValueError(f"counts must hold 6 values, got {len(counts)}")
    raw = np.asarray(counts, dtype=np.float64)
    # [F; T] = [counts_F / cpf; counts_T / cpt]
    return np.concatenate([raw[:3] / counts_per_force, raw[3:] / counts_per_torque])


def wrench_to_counts(
    wrench: Sequence[float] | NDArray[np.float64],
    counts_per_force: float,
    counts_per_torque: float,
) -> tuple[int, int, int, int, int, int]:
    """The emulator's inverse of :func:`counts_to_wrench`, rounded to the nearest count.

    Parameters
    ----------
    wrench : array_like, shape (6,)
        ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in N and N*m, finite.
    counts_per_force, counts_per_torque : float

    Returns
    -------
    tuple of 6 int
        Counts; the range of the reply they go into is checked by :class:`NetFtCanSample`.
    """
    _check_scale(counts_per_force, counts_per_torque)
    w = np.asarray(wrench, dtype=np.float64)
    if w.shape != (6,) or not np.all(np.isfinite(w)):
        raise ValueError(f"wrench must be 6 finite values, got {w!r}")
    # counts_F = round(cpf F), counts_T = round(cpt T)
    scaled = np.concatenate([w[:3] * counts_per_force, w[3:] * counts_per_torque])
    fx, fy, fz, tx, ty, tz = (int(v) for v in np.rint(scaled))
    return fx, fy, fz, tx, ty, tz


def check_base_id(base_id: int) -> None:
    """Raise ``NetFtCanCodecError`` unless ``base_id`` leaves room for the six reply IDs."""
    if not 0 <= base_id <= MAX_STANDARD_ID - MAX_ID_OFFSET:
        raise NetFtCanCodecError(
            f"base_id must be in [0, {MAX_STANDARD_ID - MAX_ID_OFFSET:#x}] so that base + 6 "
            f"is a standard ID, got {base_id:#x}"
        )


class Reassembler:
    """Collects the frames of one reply into a :class:`NetFtCanSample`.

    A pure state machine: the driver tells it about every request it sends
    (:meth:`on_request`), every frame it receives (:meth:`on_frame`) and when it stops
    waiting (:meth:`expire`); each call returns a completed sample, a
    :class:`ReplyProblem`, or ``None``. It never raises for bus input.

    A reply is taken frame by frame in the device's order. A problem other than ``STALE``
    drops the pending reply, and its later frames are then reported as ``UNSOLICITED``.
    The frames carry no reply identifier, so a frame in flight from an aborted reply that
    happens to have the next expected ID cannot be told apart from the pending reply's.

    Parameters
    ----------
    base_id : int
        The device's base ID; frames outside ``base + 1 .. base + 6`` are ignored.
    """

    def __init__(self, base_id: int) -> None:
        check_base_id(base_id)
        self._base_id = base_id
        self._expected: ReplyKind | None = None
        self._frames: list[CanFrame] = []

    @property
    def pending(self) -> ReplyKind | None:
        """The reply being waited for, if any."""
        return self._expected

    def on_request(self, command: Command) -> ReplyProblem | None:
        """Note a request sent to the device; report the reply it aborts, if one was pending."""
        problem = None
        if self._expected is not None:
            problem = self._drop(
                ProblemKind.ABORTED, f"a {command.name} request was sent before it completed"
            )
        self._expected = _REPLY_OF_COMMAND.get(command)
        self._frames = []
        return problem

    def on_frame(self, frame: CanFrame) -> NetFtCanSample | ReplyProblem | None:
        """Take one received frame.

        Returns
        -------
        NetFtCanSample
            When the frame completes the pending reply.
        ReplyProblem
            When the frame breaks the pending reply (which is then dropped), arrives
            unsolicited, or is ``STALE`` (the pending reply then goes on).
        None
            When the frame is not a reply frame of this device, or the reply goes on.
        """
        offset = frame.arbitration_id - self._base_id
        if not 1 <= offset <= MAX_ID_OFFSET:
            return None
        if self._expected is None:
            return ReplyProblem(
                ProblemKind.UNSOLICITED,
                None,
                0,
                f"frame {frame.arbitration_id:#x} with no data request outstanding",
            )
        expected_offsets = REPLY_OFFSETS[self._expected]
        next_offset = expected_offsets[len(self._frames)]
        if offset != next_offset and not self._frames:
            return ReplyProblem(
                ProblemKind.STALE,
                self._expected,
                0,
                f"frame base+{offset} arrived before the pending reply began",
            )
        if offset != next_offset:
            return self._drop(
                ProblemKind.OUT_OF_ORDER,
                f"frame base+{offset} arrived where base+{next_offset} was expected",
            )
        if len(frame.data) != 8:
            return self._drop(
                ProblemKind.MALFORMED,
                f"frame base+{offset} carries {len(frame.data)} bytes instead of 8",
            )
        self._frames.append(frame)
        if len(self._frames) < len(expected_offsets):
            return None
        sample = decode_reply(self._base_id, self._frames)
        self._expected, self._frames = None, []
        return sample

    def expire(self) -> ReplyProblem | None:
        """Give up on the pending reply (the driver's timeout); report it, if there was one."""
        if self._expected is None:
            return None
        return self._drop(ProblemKind.TIMED_OUT, "no complete reply before the timeout")

    def _drop(self, kind: ProblemKind, detail: str) -> ReplyProblem:
        """Report the pending reply as broken and drop it."""
        problem = ReplyProblem(kind, self._expected, len(self._frames), detail)
        self._expected, self._frames = None, []
        return problem


def _check_reply_length(frame: CanFrame) -> None:
    if len(frame.data) != 8:
        raise NetFtCanCodecError(
            f"reply frame {frame.arbitration_id:#x} carries {len(frame.data)} bytes instead of 8"
        )


def _check_scale(counts_per_force: float, counts_per_torque: float) -> None:
    for name, value in (
        ("counts_per_force", counts_per_force),
        ("counts_per_torque", counts_per_torque),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive and finite, got {value}")
