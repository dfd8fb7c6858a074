"""What every device driver shares: receive thread, stamping, accounting, reconnect, health.

A driver is a :class:`DriverBase` subclass (after python-can's ``BusABC``). The subclass
implements four hooks; the base owns everything else::

    _open_transport()      open sockets/buses and send whatever starts the stream; raise
                           OSError or DriverError on failure (a partial open is cleaned up
                           through _close_transport)
    _read_raw(timeout_s)   one raw unit (datagram, CAN frame, TCP chunk) or None when nothing
                           arrived within timeout_s (0 = do not wait); transport failures
                           raise OSError or DriverError
    _decode(raw)           a raw unit -> zero or more Decoded(sequence, payload,
                           device_time_ns); no I/O, raising one of malformed_input_errors
                           for bad input (a stream decoder may keep a partial unit between
                           calls)
    _close_transport()     close everything; must tolerate a transport that is partly open
                           or already closed, and must not raise

and may override ``_restart()`` (what to do after ``silence_timeout_s`` without a sample;
the default closes and reopens the transport), ``_wants_input()`` (False while the device
has been told to be quiet, so silence is not a fault) and ``_last_arrival_ns()`` (when the
unit just read reached the host, where the transport stamps it).

The base gives:

- ``start()`` / context manager: opens the transport in the caller's thread (so a bad
  address or a dead device raises there), then starts one receive thread;
- idempotent ``close()`` that stops and joins the thread and closes the transport, and a
  ``ResourceWarning`` when a started driver is garbage-collected without ``close()``;
- a host time stamp for each raw unit: when it reached the host, where the transport knows
  (``_last_arrival_ns``: the kernel's receive stamp of a datagram), else
  ``time.monotonic_ns()`` right after it was read;
- sequence accounting (:class:`SequenceTracker`): gaps counted, duplicates and late
  (reordered) samples counted and dropped, with wrap-around;
- malformed-input accounting: a decode error is counted and the unit skipped, never fatal;
- a bounded queue (:class:`SampleQueue`): when the consumer falls behind, the oldest samples
  are dropped and counted, so lag is bounded and never silent;
- reconnect with bounded exponential backoff (:class:`Backoff`) on transport errors and on
  silence;
- :meth:`DriverBase.health`: rate over a recent window, last sample age and every counter.

The receive loop drains what is already waiting (up to ``drain_batch`` raw units after each
wake-up) and hands the batch to the queue under one lock, so a fast stream costs one lock
round trip per wake-up rather than per sample.

What an F/T driver's samples carry is :class:`FtReading`, one protocol for every F/T driver:
the pipeline reads wrench, counts, status, saturation and temperature of any of them alike.

Started with ``receive_thread=False`` (pull mode), a driver is read by its consumer's
``recv``/``drain``; a :attr:`DriverBase.pollable` one also gives its socket's
:meth:`DriverBase.fileno`, so one thread can wait for several drivers at once. A reconnect
(reopen or restart), which may block for the device's timeouts, then runs on a short-lived
thread of its own: the consumer's other streams go on, and this driver gives no samples and
no descriptor until it is done. A pull-mode ``drain`` hands what it reads to its caller
without the queue in between (the queue still bounds a read of more than it holds). A
driver whose transport reads, decodes and stamps a whole batch at once (the Net F/T driver
with the compiled core) hands it to :meth:`DriverBase._hand_over`, which counts it as a
receive step would.
"""

from __future__ import annotations

import abc
import collections
import dataclasses
import math
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, ClassVar, Generic, NamedTuple, Protocol, Self, TypeVar

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import ConfigError, FtBridgeError

RawT = TypeVar("RawT")
PayloadT = TypeVar("PayloadT")
#: A stamped sample is read-only: a Stamped[NetFtReading] is a Stamped[FtReading].
PayloadT_co = TypeVar("PayloadT_co", covariant=True)
ItemT = TypeVar("ItemT")

_NS_PER_S = 1_000_000_000


class DriverError(FtBridgeError):
    """A device or its transport failed: unreachable, timed out, or an unexpected reply."""


class FtReading(Protocol):
    """What every force/torque driver's reading gives the pipeline (Net F/T RDT and CAN,
    CANopen, a replayed record): the one contract between F/T drivers and their consumers.

    A device that does not report a quantity says so with the neutral value (no
    temperature: ``temp_c`` None), never by lacking the attribute, so that a consumer
    reads every reading alike and a missing quantity is visible in the type.
    """

    @property
    def wrench(self) -> NDArray[np.float64]:
        """``[Fx, Fy, Fz]`` in N, ``[Tx, Ty, Tz]`` in N*m, shape (6,), as scaled by the driver."""
        ...

    @property
    def counts(self) -> tuple[int, ...]:
        """The same six values in the device's raw counts."""
        ...

    @property
    def status(self) -> int:
        """The device's status word as on the wire; 0 is healthy."""
        ...

    @property
    def healthy(self) -> bool:
        """False when the status word reports any fault (saturation included)."""
        ...

    @property
    def saturated(self) -> bool:
        """True when the device reports its measuring range exceeded for this reading."""
        ...

    @property
    def temp_c(self) -> float | None:
        """The sensor's temperature (deg C) near this reading, None when the device reports
        none or the last reading of it failed."""
        ...


@dataclass(frozen=True, slots=True)
class Stamped(Generic[PayloadT_co]):
    """A sample as the pipeline receives it.

    Attributes
    ----------
    host_ns : int
        When the raw unit carrying the sample reached the host, on ``time.monotonic_ns()``'s
        clock: the kernel's receive stamp where the transport gives one (UDP), else the
        time right after it was read.
    sequence : int
        The device's own sequence number, as on the wire (it wraps).
    device_time_ns : int or None
        The device's clock, when it has one: either decoded from the message or the
        unwrapped sequence divided by the counter rate (see ``_configure_sequence``).
    payload : PayloadT_co
        The decoded sample.
    """

    host_ns: int
    sequence: int
    device_time_ns: int | None
    payload: PayloadT_co


def slot_builder(cls: type) -> tuple[type, tuple[Any, ...]]:
    """A frozen slotted dataclass and the slot descriptors of its fields, in their order:
    how the compiled core builds one as its generated ``__init__`` does (which only sets
    the fields; none of these classes has a ``__post_init__``)."""
    fields = dataclasses.fields(cls)
    if hasattr(cls, "__post_init__") or not all(f.init for f in fields):
        raise TypeError(f"{cls.__name__} is not built by setting its fields alone")
    return cls, tuple(vars(cls)[f.name] for f in fields)


class Decoded(NamedTuple, Generic[PayloadT]):
    """What ``_decode`` returns per sample; the base adds the host stamp."""

    sequence: int
    payload: PayloadT
    device_time_ns: int | None = None


@dataclass(frozen=True, slots=True)
class DriverOptions:
    """Tuning shared by every driver, validated before any I/O.

    Parameters
    ----------
    queue_size : int
        Samples held for the consumer; beyond it the oldest are dropped and counted.
    poll_interval_s : float
        Longest the receive thread blocks before checking for close and silence.
    silence_timeout_s : float
        Time without an accepted sample after which the stream is restarted.
    backoff_initial_s, backoff_max_s : float
        First and largest delay between reconnect attempts (doubling in between).
    rate_window_s : float
        Window over which ``health().rate_hz`` is measured.
    drain_batch : int
        Most raw units read without waiting after each wake-up.
    """

    queue_size: int = 4096
    poll_interval_s: float = 0.05
    silence_timeout_s: float = 0.5
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 2.0
    rate_window_s: float = 1.0
    drain_batch: int = 256

    def __post_init__(self) -> None:
        for name in ("queue_size", "drain_batch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"driver.{name} must be an integer >= 1, got {value!r}")
        for name in (
            "poll_interval_s",
            "silence_timeout_s",
            "backoff_initial_s",
            "backoff_max_s",
            "rate_window_s",
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not 0 < value < math.inf
            ):
                raise ConfigError(f"driver.{name} must be a positive number, got {value!r}")
        if self.backoff_max_s < self.backoff_initial_s:
            raise ConfigError(
                f"driver.backoff_max_s ({self.backoff_max_s}) must be >= "
                f"driver.backoff_initial_s ({self.backoff_initial_s})"
            )


@dataclass(frozen=True, slots=True)
class DriverHealth:
    """A snapshot of a driver's state and counters.

    ``state`` is one of ``idle`` (not started), ``streaming``, ``silent`` (no sample for
    longer than the silence timeout), ``paused`` (the device was told to stop),
    ``reconnecting``, ``failed`` (the receive thread died on a bug) and ``closed``.
    ``received`` counts decoded samples; ``accepted = received - duplicates - reordered``
    of them entered the queue, of which ``dropped`` were pushed out unread and ``queued``
    are waiting. ``reconnects`` counts restarts after silence and reopens after transport
    errors that went through; ``last_error`` is the latest transport error.
    ``kernel_dropped`` counts datagrams the operating system dropped before the driver
    could read them (a full socket receive buffer; UDP drivers on Linux, else 0).
    """

    name: str
    state: str
    rate_hz: float
    last_sample_age_s: float | None
    received: int
    accepted: int
    gaps: int
    duplicates: int
    reordered: int
    resyncs: int
    malformed: int
    dropped: int
    queued: int
    reconnects: int
    last_error: str | None
    kernel_dropped: int = 0


class SequenceTracker:
    """Classify device sequence numbers: in order, gap, duplicate or late.

    For a new number ``q`` after the last accepted ``p``, with modulus ``M`` and a counter
    that advances ``stride`` per sample::

        d = (q - p) mod M
        d == 0                        duplicate: dropped
        0 < d < M/2                   forward by n = round(d / stride) samples:
                                      accepted, gaps += n - 1
                                      (d > max_jump: a discontinuity, accepted as a resync)
        d >= M/2                      backward by b = round((M - d) / stride) samples:
                                      seen within the last 64 -> duplicate, else late
                                      (reordered); both dropped

    ``resync_after`` late samples in a row (a device that restarted its counter) make the
    next one the new reference, counted in ``resyncs``. A late sample that fills a gap is
    still dropped and stays counted in ``gaps``: ``gaps`` is what the consumer never saw.

    Parameters
    ----------
    modulus : int
        The counter wraps modulo this (2**32 for a uint32).
    stride : int
        Counter increment per sample (1 unless the counter runs faster than the stream).
    max_jump : int or None
        Largest forward step, in counter units, that counts as gaps rather than as a
        discontinuity (default ``modulus // 4``).
    resync_after : int
        Consecutive late samples after which the counter is taken as restarted.
    """

    WINDOW = 64

    def __init__(
        self,
        modulus: int,
        *,
        stride: int = 1,
        max_jump: int | None = None,
        resync_after: int = 16,
    ) -> None:
        if modulus < 2:
            raise ValueError(f"modulus must be >= 2, got {modulus}")
        if not 1 <= stride < modulus // 2:
            raise ValueError(f"stride must be in [1, modulus/2), got {stride}")
        if resync_after < 1:
            raise ValueError(f"resync_after must be >= 1, got {resync_after}")
        self.modulus = modulus
        self.stride = stride
        self.max_jump = modulus // 4 if max_jump is None else max_jump
        self.resync_after = resync_after
        self.gaps = 0
        self.duplicates = 0
        self.reordered = 0
        self.resyncs = 0
        self._last: int | None = None
        self._unwrapped = 0
        self._ever_accepted = False
        self._seen = 0  # bit k set: the sample k strides before the last accepted was seen
        self._late_in_a_row = 0

    def restart(self, stride: int | None = None) -> None:
        """Forget the reference (keep the counters); the next number is accepted as is."""
        if stride is not None:
            if not 1 <= stride < self.modulus // 2:
                raise ValueError(f"stride must be in [1, modulus/2), got {stride}")
            self.stride = stride
        self._last = None

    def accept(self, sequence: int) -> int | None:
        """Classify ``sequence``.

        Returns
        -------
        int or None
            The unwrapped counter value (monotonic, in counter units) if the sample is
            accepted, None if it is dropped as a duplicate or late.
        """
        if self._last is None:
            return self._rebase(sequence)
        d = (sequence - self._last) % self.modulus
        if d == 0:
            self.duplicates += 1
            return None
        if d < self.modulus // 2:
            if d > self.max_jump:
                self.resyncs += 1
                return self._rebase(sequence)
            steps = max(1, (d + self.stride // 2) // self.stride)
            self.gaps += steps - 1
            self._seen = ((self._seen << steps) | 1) & ((1 << self.WINDOW) - 1)
            self._last = sequence
            self._unwrapped += d
            self._late_in_a_row = 0
            return self._unwrapped
        back = (self.modulus - d + self.stride // 2) // self.stride
        if back < self.WINDOW and self._seen >> back & 1:
            self.duplicates += 1
            return None
        if self._late_in_a_row >= self.resync_after:
            self.resyncs += 1
            return self._rebase(sequence)
        if back < self.WINDOW:
            self._seen |= 1 << back
        self.reordered += 1
        self._late_in_a_row += 1
        return None

    def _rebase(self, sequence: int) -> int:
        # The first number ever is its own unwrapped value; after a restart or a resync the
        # unwrapped counter moves on by one stride, so it stays monotonic.
        self._unwrapped = self._unwrapped + self.stride if self._ever_accepted else sequence
        self._ever_accepted = True
        self._last = sequence
        self._seen = 1
        self._late_in_a_row = 0
        return self._unwrapped


class SampleQueue(Generic[ItemT]):
    """A bounded FIFO between the receive thread and the consumer; when full, it drops the
    oldest items and counts them."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self.dropped = 0
        self._items: collections.deque[ItemT] = collections.deque()
        self._ready = threading.Condition(threading.Lock())
        self._closed = False

    def __len__(self) -> int:
        # the driver's per-batch checks read _items directly (a call of this costs more)
        return len(self._items)

    def put_many(self, items: Sequence[ItemT]) -> int:
        """Append ``items``; returns how many old items were dropped to make room."""
        if not items:
            return 0
        with self._ready:
            self._items.extend(items)
            overflow = len(self._items) - self.maxsize
            for _ in range(overflow):
                self._items.popleft()
            dropped = max(overflow, 0)
            self.dropped += dropped
            self._ready.notify_all()
        return dropped

    def get(self, timeout_s: float | None = None) -> ItemT | None:
        """The oldest item, waiting up to ``timeout_s`` (None: until one arrives or close)."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._items or self._closed, timeout_s):
                return None
            return self._items.popleft() if self._items else None

    def drain(self) -> list[ItemT]:
        """Every item waiting now, oldest first, without blocking."""
        with self._ready:
            items = list(self._items)
            self._items.clear()
        return items

    def close(self) -> None:
        """Wake every waiting ``get``; items already queued can still be read."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()


class Backoff:
    """Bounded exponential backoff: ``initial, 2*initial, 4*initial, ...`` capped at
    ``maximum``."""

    def __init__(self, initial_s: float, maximum_s: float) -> None:
        self.initial_s = initial_s
        self.maximum_s = maximum_s
        self._next_s = initial_s
        #: A delay was taken since the last reset: a success has something to reset (read
        #: per batch, where a call to :meth:`reset` would cost more than the batch's check).
        self.raised = False

    def next_delay_s(self) -> float:
        """The delay to wait now; the following one doubles (up to the cap)."""
        delay = self._next_s
        self._next_s = min(2.0 * self._next_s, self.maximum_s)
        self.raised = True
        return delay

    def reset(self) -> None:
        """Back to the initial delay (after a success)."""
        # raised first: next_delay_s sets it after the delay, so a reset from another
        # thread never leaves a raised delay marked not raised
        self.raised = False
        self._next_s = self.initial_s


class _RateMeter:
    """Samples per second over a sliding window, from (host_ns, count) batches.

    The batches are summed into buckets of 1/64 of the window, each stamped with its first
    batch's time and expired by it: the rate never counts a sample from before the window
    and may leave out those of its oldest 1/64 (1/64 of them at a steady rate).
    Recording is then a sum per batch, not an entry to expire per batch.
    """

    def __init__(self, window_s: float) -> None:
        self._window_ns = int(window_s * _NS_PER_S)
        self._bucket_ns = max(1, self._window_ns // 64)
        #: The closed buckets, oldest first: (first host_ns, count); their sum.
        self._buckets: collections.deque[tuple[int, int]] = collections.deque()
        self._closed_count = 0
        #: The open bucket: its first host_ns, its end, its count.
        self._open_ns = 0
        self._open_end_ns = -(1 << 63)  # before any stamp: the first record opens one
        self._open_count = 0
        self._first_ns: int | None = None

    def record(self, host_ns: int, count: int) -> None:
        if host_ns >= self._open_end_ns:
            self._open_bucket(host_ns)
        self._open_count += count

    def rate_hz(self, now_ns: int) -> float:
        self._expire(now_ns)
        if self._first_ns is None:
            return 0.0
        count = self._closed_count
        if self._open_ns > now_ns - self._window_ns:
            count += self._open_count
        # rate = samples in (now - W, now] / min(W, time since the first sample)
        span_ns = min(self._window_ns, now_ns - self._first_ns)
        return count * _NS_PER_S / span_ns if span_ns > 0 else 0.0

    def _open_bucket(self, host_ns: int) -> None:
        if self._first_ns is None:
            self._first_ns = host_ns
        elif self._open_count:
            self._buckets.append((self._open_ns, self._open_count))
            self._closed_count += self._open_count
        self._open_ns, self._open_end_ns, self._open_count = host_ns, host_ns + self._bucket_ns, 0
        self._expire(host_ns)

    def _expire(self, now_ns: int) -> None:
        while self._buckets and self._buckets[0][0] <= now_ns - self._window_ns:
            self._closed_count -= self._buckets.popleft()[1]


def _receive_loop(ref: weakref.ReferenceType[DriverBase[Any, Any]], stop: threading.Event) -> None:
    # The thread holds the driver only during one step, so an unreferenced driver can be
    # garbage-collected (and warn) while its thread runs.
    while not stop.is_set():
        driver = ref()
        if driver is None:
            return
        try:
            driver._receive_step()
        except BaseException as err:
            driver._fail(err)
            raise
        finally:
            del driver


class DriverBase(abc.ABC, Generic[RawT, PayloadT]):
    """Base of every driver; see the module docstring for the hook contract.

    Parameters
    ----------
    name : str
        Names the driver in health snapshots, thread names and messages.
    options : DriverOptions
    sequence_modulus : int
        Modulus of the device's sequence counter.
    """

    #: Exceptions from ``_decode`` that mean "malformed input": counted and skipped.
    malformed_input_errors: ClassVar[tuple[type[Exception], ...]] = ()
    #: Exceptions from the transport hooks that trigger a reconnect.
    transport_errors: ClassVar[tuple[type[Exception], ...]] = (OSError, DriverError)
    #: Whether :meth:`fileno` names the descriptor input arrives on, so that one consumer
    #: thread can read several drivers started without a receive thread and wait for all of
    #: them in one ``poll`` (the daemon's pipeline thread does).
    pollable: ClassVar[bool] = False

    def __init__(self, name: str, *, options: DriverOptions, sequence_modulus: int = 2**32) -> None:
        self._name = name
        self._options = options
        self._tracker = SequenceTracker(sequence_modulus)
        self._counter_rate_hz: int | None = None
        self._queue: SampleQueue[Stamped[PayloadT]] = SampleQueue(options.queue_size)
        self._rate = _RateMeter(options.rate_window_s)
        self._backoff = Backoff(options.backoff_initial_s, options.backoff_max_s)
        self._stats_lock = threading.Lock()
        self._lifecycle_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: No receive thread: the consumer's recv/drain read the transport themselves.
        self._pull = False
        #: Pull mode: the reconnect step running on its own thread (it may block).
        self._repair: threading.Thread | None = None
        self._started = False
        self._closed = False
        self._received = 0
        self._accepted = 0
        self._malformed = 0
        self._reconnects = 0
        self._last_sample_ns: int | None = None
        self._last_stamp_ns = 0  # the newest host stamp given to a raw unit
        self._last_progress_ns = 0
        self._next_restart_ns = 0
        self._reopen_at_ns: int | None = None
        self._last_error: str | None = None
        #: Called after every change of what :meth:`fileno` returns (:meth:`watch_descriptor`).
        self._descriptor_watchers: list[Callable[[], None]] = []
        self._failure: str | None = None

    # --- hooks -------------------------------------------------------------------------

    @abc.abstractmethod
    def _open_transport(self) -> None:
        """Open the transport and start the stream."""

    @abc.abstractmethod
    def _read_raw(self, timeout_s: float) -> RawT | None:
        """One raw unit, or None if nothing arrived within ``timeout_s``."""

    @abc.abstractmethod
    def _decode(self, raw: RawT) -> Sequence[Decoded[PayloadT]]:
        """Decode one raw unit into zero or more samples."""

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Close the transport; tolerate a partial or repeated close; never raise."""

    def _restart(self) -> None:
        """Bring a silent stream back; by default close and reopen the transport."""
        self._close_transport()
        self._open_transport()

    def _wants_input(self) -> bool:
        """Whether silence is a fault right now (False while the device was told to stop)."""
        return True

    # --- helpers for subclasses --------------------------------------------------------

    def _configure_sequence(self, *, stride: int, counter_rate_hz: int | None) -> None:
        """Set the sequence counter's stride per sample and, when the counter is a clock,
        its rate (``device_time_ns = unwrapped * 1e9 / counter_rate_hz``). Call from
        ``_open_transport``; a changed stride restarts the continuity check."""
        if stride != self._tracker.stride:
            self._tracker.restart(stride)
        self._counter_rate_hz = counter_rate_hz

    def _expect_input_from_now(self) -> None:
        """Restart the silence clock (call after telling the device to stream again)."""
        self._last_progress_ns = time.monotonic_ns()
        self._backoff.reset()

    # --- lifecycle ---------------------------------------------------------------------

    def start(self, *, receive_thread: bool = True) -> Self:
        """Open the transport and start the receive thread (idempotent while open).

        With ``receive_thread=False`` no thread is started: :meth:`recv` and :meth:`drain`
        read, decode and account for the transport's input in the caller's thread (one
        consumer only). That saves the hand-off of every sample from one thread to another,
        which costs tens of microseconds of CPU per wake-up (the daemon's F/T stream).
        """
        with self._lifecycle_lock:
            if self._closed:
                raise DriverError(f"{self._name} is closed; create a new driver")
            if self._started:
                return self
            try:
                self._open_transport()
            except BaseException:
                self._close_transport()
                raise
            finally:
                self._descriptor_changed()
            self._last_progress_ns = time.monotonic_ns()
            if not receive_thread:
                self._pull = self._started = True
                return self
            thread = threading.Thread(
                target=_receive_loop,
                args=(weakref.ref(self), self._stop),
                name=f"{self._name}-rx",
                daemon=True,
            )
            self._thread = thread
            self._started = True
            thread.start()
        return self

    def close(self) -> None:
        """Stop and join the receive thread, close the transport (idempotent). Samples
        already queued can still be read."""
        with self._lifecycle_lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        for thread in (self._thread, self._repair):
            if thread is not None and thread is not threading.current_thread():
                thread.join()
        self._close_transport()
        self._descriptor_changed()
        self._queue.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_started", False) and not self._closed:
            self.close()
            warnings.warn(
                f"{self._name} was started and never closed; call close() or use 'with'",
                ResourceWarning,
                source=self,
                stacklevel=2,
            )

    # --- consumer side -----------------------------------------------------------------

    def recv(self, timeout_s: float | None = None) -> Stamped[PayloadT] | None:
        """The oldest unread sample, waiting up to ``timeout_s`` (None: until one arrives or
        the driver closes); None on timeout."""
        if not self._pull:
            return self._queue.get(timeout_s)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            item = self._queue.get(0.0)
            if item is not None or self._closed or self._failure is not None:
                return item
            wait_s = self._options.poll_interval_s
            if deadline is not None:
                wait_s = min(wait_s, deadline - time.monotonic())
                if wait_s <= 0:
                    return None
            self._pull_step(wait_s)

    @property
    def poll_interval_s(self) -> float:
        """How long a read waits for input before it looks for silence
        (:class:`DriverOptions`); a reader of a pulled driver reads it at least this often."""
        return self._options.poll_interval_s

    @property
    def pulled(self) -> bool:
        """True when started without a receive thread: :meth:`recv` and :meth:`drain` read."""
        return self._pull

    def fileno(self) -> int | None:
        """The descriptor that turns readable when input waits (:attr:`pollable` drivers);
        None while the transport is not open or is being reopened, once the stream failed
        (nothing reads it then: a wait on it would never sleep), and always for the
        others."""
        if self._repair is not None or self._failure is not None:
            return None
        fd = self._transport_fileno()
        return fd if fd is not None and fd >= 0 else None

    def _transport_fileno(self) -> int | None:
        """The open transport's descriptor (pollable drivers override this; it may change
        only in ``_open_transport`` and ``_close_transport``, which the base's callers of
        them tell the watchers of)."""
        return None

    def watch_descriptor(self, changed: Callable[[], None]) -> None:
        """Have ``changed`` called after every change of :meth:`fileno` -- the transport
        opened, closed, or a reconnect starting or done -- from whichever thread made it
        (a reconnect's own, in pull mode). A waiter then reads :meth:`fileno` only after a
        change, not before every wait; ``changed`` must be quick and must not raise."""
        self._descriptor_watchers.append(changed)

    def _descriptor_changed(self) -> None:
        for changed in self._descriptor_watchers:
            changed()

    def _fail(self, err: BaseException) -> None:
        """End the stream (state ``failed``), as an error in a receive step does."""
        self._failure = f"{type(err).__name__}: {err}"
        self._descriptor_changed()

    def _last_arrival_ns(self) -> int | None:
        """When the raw unit ``_read_raw`` returned last reached the host, on the monotonic
        clock, where the transport knows (the UDP drivers: the kernel's receive stamp);
        None: it is stamped when read."""
        return None

    def drain(self) -> list[Stamped[PayloadT]]:
        """Every unread sample, oldest first, without waiting."""
        if self._pull and self._started and not self._closed and self._failure is None:
            if not self._queue:
                # Nothing left unread by recv: what this step reads goes to the caller as
                # is, without the queue's lock and notification (the same samples, and the
                # same drops when a step brings more than the queue holds).
                handed = self._pull_step(0.0, queue=False)
                if handed or not self._queue:
                    return handed
            else:
                self._pull_step(0.0)
        return self._queue.drain()

    def _pull_step(self, timeout_s: float, *, queue: bool = True) -> list[Stamped[PayloadT]]:
        """One receive step in the consumer's thread; a failure ends the stream as a dying
        receive thread would (state ``failed``). The samples accepted that were not queued
        (``queue`` False and they fit in the queue's size)."""
        try:
            return self._receive_step(timeout_s, queue=queue)
        except Exception as err:
            self._fail(err)
            return []

    def health(self) -> DriverHealth:
        """A consistent snapshot of the counters and the stream state."""
        now_ns = time.monotonic_ns()
        with self._stats_lock:
            tracker = self._tracker
            age_s = (
                None
                if self._last_sample_ns is None
                else (now_ns - self._last_sample_ns) / _NS_PER_S
            )
            return DriverHealth(
                name=self._name,
                state=self._state(now_ns),
                rate_hz=self._rate.rate_hz(now_ns),
                last_sample_age_s=age_s,
                received=self._received,
                accepted=self._accepted,
                gaps=tracker.gaps,
                duplicates=tracker.duplicates,
                reordered=tracker.reordered,
                resyncs=tracker.resyncs,
                malformed=self._malformed,
                dropped=self._queue.dropped,
                queued=len(self._queue),
                reconnects=self._reconnects,
                last_error=self._last_error,
                kernel_dropped=self._kernel_dropped(),
            )

    def _kernel_dropped(self) -> int:
        """Datagrams the operating system dropped unread (drivers that can tell override)."""
        return 0

    def _state(self, now_ns: int) -> str:
        if self._failure is not None:
            return "failed"
        if self._closed:
            return "closed"
        if not self._started:
            return "idle"
        if self._reopen_at_ns is not None:
            return "reconnecting"
        if not self._wants_input():
            return "paused"
        silence_ns = self._options.silence_timeout_s * _NS_PER_S
        if now_ns - self._last_progress_ns > silence_ns:
            return "silent"
        return "streaming"

    # --- receive thread ----------------------------------------------------------------

    def _receive_step(
        self, timeout_s: float | None = None, *, queue: bool = True
    ) -> list[Stamped[PayloadT]]:
        """Read, decode and account for what arrives within ``timeout_s``; the samples
        accepted and not queued (see :meth:`_process`)."""
        wait_s = self._options.poll_interval_s if timeout_s is None else timeout_s
        if self._repair is not None:
            if self._repair.is_alive():  # pull mode: a reconnect step is still running
                self._stop.wait(wait_s)
                return []
            self._repair = None
            self._descriptor_changed()
        if self._reopen_at_ns is not None:
            self._try_reopen(wait_s)
            return []
        batch: list[tuple[RawT, int]] = []
        try:
            raw = self._read_raw(wait_s)
            while raw is not None:
                arrival_ns = self._last_arrival_ns()
                stamp = time.monotonic_ns() if arrival_ns is None else arrival_ns
                # A unit without an arrival stamp is stamped when read, later than a unit
                # queued behind it that has one: host stamps never go back (an upper bound
                # of the arrival stays one).
                stamp = self._last_stamp_ns = max(stamp, self._last_stamp_ns)
                batch.append((raw, stamp))
                if len(batch) >= self._options.drain_batch:
                    break
                raw = self._read_raw(0.0)
        except self.transport_errors as err:
            handed = self._process(batch, queue=queue)[1]
            self._transport_failed(err)
            return handed
        progress, handed = self._process(batch, queue=queue)
        if not progress:
            self._check_silence()
        return handed

    def _process(
        self, batch: list[tuple[RawT, int]], *, queue: bool = True
    ) -> tuple[bool, list[Stamped[PayloadT]]]:
        """Decode, classify and stamp a batch, and queue the accepted samples -- or, with
        ``queue`` False, return them instead, unless they are more than the queue holds
        (it then drops the oldest and counts them, as always). Returns whether any sample
        was accepted, and those not queued."""
        if not batch:
            return False, []
        accepted: list[Stamped[PayloadT]] = []
        received = malformed = 0
        decode, stamp = self._decode, self._stamp_accepted
        # One pass, decoding under the lock: the lock is only contended by ``health()``
        # (once a second), and a second pass over an intermediate list cost more per
        # sample than holding it (bench/pipeline_cost.py).
        with self._stats_lock:
            for raw, host_ns in batch:
                try:
                    samples = decode(raw)
                except self.malformed_input_errors:
                    malformed += 1
                    continue
                received += len(samples)
                stamp(samples, host_ns, accepted)
            handed = self._account(accepted, received, malformed, queue=queue)
        if accepted and self._backoff.raised:
            self._backoff.reset()
        return bool(accepted), handed

    def _account(
        self,
        accepted: list[Stamped[PayloadT]],
        received: int,
        malformed: int,
        *,
        queue: bool,
    ) -> list[Stamped[PayloadT]]:
        """Count a batch's samples and queue the accepted ones (or hand them back, as
        :meth:`_process` says), once per batch; the caller holds ``_stats_lock``."""
        self._received += received
        self._malformed += malformed
        self._accepted += len(accepted)
        if not accepted:
            return []
        last_ns = accepted[-1].host_ns
        self._last_sample_ns = last_ns
        self._last_progress_ns = last_ns
        self._rate.record(last_ns, len(accepted))
        if queue or len(accepted) > self._queue.maxsize:
            self._queue.put_many(accepted)
            return []
        return accepted

    # --- pulled reads of a whole batch at once --------------------------------------------

    def _reads_directly(self) -> bool:
        """Whether a :meth:`drain` now may read the transport and hand what it reads to its
        caller at once (:meth:`_hand_over`): pulled, open, nothing left queued by
        :meth:`recv`, no reconnect running or due. Otherwise the receive step decides."""
        return (
            self._pull
            and not self._closed
            and self._failure is None
            and self._repair is None
            and self._reopen_at_ns is None
            and not self._queue._items  # not len(): a Python call per batch
        )

    def _hand_over(
        self,
        items: list[Any],
        error: BaseException | None,
        in_order: int,
        last_stamp_ns: int,
    ) -> list[Stamped[PayloadT]]:
        """What :meth:`drain` returns for a batch the transport read, decoded and stamped at
        once -- the same samples, counters and faults as a receive step reading it unit by
        unit (:meth:`_receive_step`, :meth:`_process`).

        ``items`` are the units in arrival order: first ``in_order`` accepted samples (each
        one stride after the one before, the tracker already moved on for them), then, as
        they arrived, ``(host_ns, sequence, payload)`` for one decoded sample and
        ``(host_ns, None, raw)`` for a unit :meth:`_decode` decides (a stream in another
        mode, or malformed). ``last_stamp_ns`` is the newest host stamp among them (they
        never go back), ``error`` the transport error that ended the reads, if one did.
        """
        if in_order == len(items) and items and error is None:
            # the common case: every unit one sample, each the next in order
            count = in_order
            with self._stats_lock:
                self._received += count
                self._accepted += count
                self._last_sample_ns = self._last_progress_ns = last_stamp_ns
                self._rate.record(last_stamp_ns, count)
                if count > self._queue.maxsize:
                    self._queue.put_many(items)
                    items = []
            self._last_stamp_ns = last_stamp_ns
            if self._backoff.raised:
                self._backoff.reset()
            return items or self._queue.drain()
        try:
            if items:
                self._last_stamp_ns = last_stamp_ns
                accepted = items if in_order == len(items) else items[:in_order]
                with self._stats_lock:  # one hold, as _process: health() sees it whole
                    received, malformed = self._take_items(items, in_order, accepted)
                    handed = self._account(accepted, received, malformed, queue=False)
                if accepted and self._backoff.raised:
                    self._backoff.reset()
                progress = bool(accepted)
            else:
                handed, progress = [], False
            if error is not None:
                self._transport_failed(error)
            elif not progress:
                self._check_silence()
        except Exception as err:  # as _pull_step: the stream failed
            self._fail(err)
            handed = []
        if handed or not self._queue:
            return handed
        return self._queue.drain()

    def _take_items(
        self, items: list[Any], start: int, accepted: list[Stamped[PayloadT]]
    ) -> tuple[int, int]:
        """Decode, check and stamp ``items[start:]`` (see :meth:`_hand_over`) as
        :meth:`_process` does, appending the samples accepted to ``accepted``; the samples
        received and the units malformed, ``start`` in order before them included. The
        caller holds ``_stats_lock`` (the tracker's counters change under it)."""
        received, malformed = start, 0
        for index in range(start, len(items)):
            host_ns, sequence, payload = items[index]
            if sequence is not None:
                samples: Sequence[Decoded[PayloadT]] = (Decoded(sequence, payload),)
            else:
                try:
                    samples = self._decode(payload)
                except self.malformed_input_errors:
                    malformed += 1
                    continue
            received += len(samples)
            self._stamp_accepted(samples, host_ns, accepted)
        return received, malformed

    def _stamp_accepted(
        self, samples: Sequence[Decoded[PayloadT]], host_ns: int, accepted: list[Stamped[PayloadT]]
    ) -> None:
        """The sequence check of one unit's samples; those accepted, stamped, appended to
        ``accepted``. The caller holds ``_stats_lock``."""
        accept, rate_hz = self._tracker.accept, self._counter_rate_hz
        for sample in samples:
            unwrapped = accept(sample.sequence)
            if unwrapped is None:
                continue
            device_ns = sample.device_time_ns
            if device_ns is None and rate_hz is not None:
                # t_device = unwrapped counter / counter rate
                device_ns = unwrapped * _NS_PER_S // rate_hz
            accepted.append(Stamped(host_ns, sample.sequence, device_ns, sample.payload))

    def _check_silence(self) -> None:
        now_ns = time.monotonic_ns()
        if not self._wants_input():
            self._last_progress_ns = now_ns
            return
        silent_ns = now_ns - self._last_progress_ns
        if (
            silent_ns < self._options.silence_timeout_s * _NS_PER_S
            or now_ns < self._next_restart_ns
        ):
            return
        self._next_restart_ns = now_ns + int(self._backoff.next_delay_s() * _NS_PER_S)
        self._blocking_step(self._restart_stream)

    def _restart_stream(self) -> None:
        try:
            self._restart()
        except self.transport_errors as err:
            self._transport_failed(err)
            return
        finally:
            self._descriptor_changed()  # the default _restart opens a new transport
        with self._stats_lock:
            self._reconnects += 1

    def _transport_failed(self, err: BaseException) -> None:
        self._last_error = f"{type(err).__name__}: {err}"
        self._close_transport()
        self._descriptor_changed()
        delay_s = self._backoff.next_delay_s()
        self._reopen_at_ns = time.monotonic_ns() + int(delay_s * _NS_PER_S)

    def _try_reopen(self, wait_s: float) -> None:
        assert self._reopen_at_ns is not None
        wait_ns = self._reopen_at_ns - time.monotonic_ns()
        if wait_ns > 0:
            self._stop.wait(min(wait_ns / _NS_PER_S, wait_s))
            return
        self._blocking_step(self._reopen)

    def _reopen(self) -> None:
        try:
            self._open_transport()
        except self.transport_errors as err:
            self._transport_failed(err)
            return
        finally:
            self._descriptor_changed()
        self._reopen_at_ns = None
        self._last_progress_ns = time.monotonic_ns()
        with self._stats_lock:
            self._reconnects += 1

    def _blocking_step(self, step: Callable[[], None]) -> None:
        """Run a reconnect step, which may block for the device's I/O timeouts: here with a
        receive thread; on a thread of its own in pull mode, so that the consumer, which
        reads other streams too, goes on (this driver gives nothing, and no descriptor to
        wait on, until the step is done)."""
        if not self._pull:
            step()
            return

        def run() -> None:
            try:
                step()
            except Exception as err:  # as a dying receive thread would: the stream failed
                self._fail(err)

        self._repair = threading.Thread(target=run, name=f"{self._name}-reconnect", daemon=True)
        self._descriptor_changed()  # none while the step runs (fileno)
        self._repair.start()
