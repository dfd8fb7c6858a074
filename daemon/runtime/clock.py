"""Per-stream clock model: a device's counter or clock mapped onto the host monotonic clock.

Model
-----
Sample ``k`` of a stream carries a device counter value ``n_k`` (ticks at a nominal rate
``f``, possibly wrapping modulo ``M``) and the host receipt stamp ``h_k``
(``time.monotonic_ns()``). With the counter unwrapped and taken from a reference sample,
``x_k = (n_k - n_ref) * 1e9 / f`` is the device time in ns. Network and OS delays only ever
add, so the receipt is the acquisition mapped onto the host clock, plus the transport's
minimum latency, plus a non-negative jitter::

    h_k = h_ref + x_k + a + b x_k + J_k,        J_k >= 0

    y_k = h_k - h_ref - x_k  >=  a + b x_k      (the lower envelope)

``b`` is the rate error of the device clock against the host (host ns per device ns, minus
one; reported in ppm) and ``a`` the offset at the reference. A plain mean of ``y`` would be
biased by the mean jitter and pulled by every stall; the envelope is not.

Estimator
---------
- Block minima: device time is cut into blocks of ``block_s``; each block keeps its one
  sample with the lowest ``y - b x`` (a real sample, so it lies on or above the envelope).
- Lower-hull fit over the block minima of the last ``window_s`` (Moon, Skelly and Towsley,
  "Estimation and removal of clock skew from network delay measurements", INFOCOM 1999): the
  line below every point with the least total distance to them,
  ``min sum_i (y_i - a - b x_i)  s.t.  y_i >= a + b x_i``, is the edge of the points' lower
  convex hull above their mean abscissa ``x_bar`` (the objective equals
  ``sum_i y_i - n (a + b x_bar)``, so the best line is the highest one at ``x_bar`` that
  stays below every point). Refitted at every block boundary; old minima leaving the window
  let the envelope rise again (a slow upward update).
- Fast downward update: a sample below the current line lowers it at once to pass through
  that sample with the same slope, so an estimated acquisition never follows its receipt.
- Acquisition time of a sample: the envelope at its device time minus the configured fixed
  latency, ``t_acq = h_ref + x + a + b x - latency_ns``. The envelope alone cannot tell the
  transport's minimum latency from the clock offset; ``latency_ns`` is where a measured
  latency (for instance the pose stream's against the force stream) enters.

Counter wrap
------------
A wrapping counter (``modulus`` set) is unwrapped with the host's help: of the steps
``d + k M`` (``d = (n_k - n_(k-1)) mod M``) the one closest to what the host clock predicts
from the model is taken, so gaps longer than half the counter period unwrap correctly as long
as the jitter stays below half of it.

Backlog, clock steps and stalls
-------------------------------
Receipts alone cannot tell a host that fell behind (samples waiting in a socket, a starved
process) from a device clock that stepped back: both put samples above the envelope. Two
observations tell them apart, and the model uses both:

- *Paced and queued receipts.* When a sample is received less than half its device interval
  after the one before it (``2 (h_k - h_(k-1)) < x_k - x_(k-1)``), the one before was
  waiting in a queue with it: a burst of backlog, several records in one TCP read, a batch
  drained after a late wake-up. Such a *queued* sample's receipt bounds its acquisition from
  above (it may still lower the line) but says nothing about how late it was, so it never
  becomes a block minimum. Of a burst only the last, the freshest, is *paced* and counts.
- *A stable raised floor.* The floor of a block is the lowest height above the line of its
  paced samples (a block of queued samples only has none). A floor more than
  ``step_tolerance_s`` high is *raised*; once the model has settled (until then every block
  is fitted, so that a start on a busy machine settles), a raised block is not fitted. A
  device clock that stepped back or stood still for a while raises every later floor by
  the same amount; a host that falls behind raises them by amounts that change from block
  to block, since scheduling and backlog do not keep a constant delay. So the model
  re-acquires only when
  the raised floors have stayed within ``step_tolerance_s`` of each other for
  ``late_tolerance_s`` of device time; otherwise it keeps its mapping and the samples are
  late, which is what they are: sustained lateness with a continuous device clock is
  backlog, not a clock step.

The other rules:

- A sample more than ``step_tolerance_s`` below the envelope: the device clock stepped
  forward (no delay makes a sample early), so the model re-acquires: it forgets its minima
  and takes the sample as the new reference.
- A sample more than ``late_tolerance_s`` above the envelope is counted
  (:attr:`ClockState.late`); like every late sample it is mapped through the model.
- The window keeps at least its two newest minima, so a backlog longer than ``window_s``
  keeps the last line, slope included, rather than forgetting it.
- A device time that steps backward (a counter reset) and :meth:`StreamClock.restart`
  re-acquire too.

:attr:`ClockState.restarts` counts the re-acquisitions of a settled model (phase
``"tracking"``) and the explicit restarts; while still acquiring, the model re-references
without counting (a stream's first samples often arrive with backlog delays). Backward steps
of the device clock smaller than ``step_tolerance_s`` and forward ones smaller than the
jitter are not detected: they bend the fit by up to their own size until they leave the
window. :attr:`ClockState.lag_ns` is the newest sample's receipt minus its envelope: how far
behind the host is reading this stream.
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Literal, NamedTuple, Protocol

from ftbridge import sample_core

_NS_PER_S = 1_000_000_000

ClockPhase = Literal["empty", "acquiring", "tracking"]


@dataclass(frozen=True)
class ClockConfig:
    """How one stream's device time is read and how the model is tuned.

    Parameters
    ----------
    ticks_per_second : float
        Nominal rate of the device counter: 1e9 for ``Stamped.device_time_ns``, 1000 for
        EGM's ``header.tm`` (ms), the RDT rate for a Net F/T ``ft_sequence``, 1e6 for a
        microsecond clock.
    modulus : int or None
        The counter wraps modulo this (2**32 for a uint32); None when it never wraps
        (device times the driver already unwrapped).
    latency_ns : int
        Fixed latency subtracted from the envelope: acquisition = envelope - latency_ns.
        Positive when the device acquires the sample earlier than the receipt envelope says
        (may be negative for a latency measured against another stream).
    block_s : float
        Length of a block of device time, each contributing its lowest sample to the fit.
    window_s : float
        Device time spanned by the block minima the line is fitted to.
    settle_s : float
        Span of block minima after which the model reports ``phase == "tracking"``.
    step_tolerance_s : float
        Clock steps larger than this are detected: a sample this far below the envelope
        makes the model re-acquire, and so do block floors raised by more than this that
        stay within it of each other for ``late_tolerance_s``.
    late_tolerance_s : float
        A sample this far above the envelope is counted late; a raised floor must be stable
        for this long (device time) before the model takes it for a clock step.
    """

    ticks_per_second: float = 1e9
    modulus: int | None = None
    latency_ns: int = 0
    block_s: float = 0.25
    window_s: float = 30.0
    settle_s: float = 2.0
    step_tolerance_s: float = 0.0005
    late_tolerance_s: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "ticks_per_second",
            "block_s",
            "window_s",
            "settle_s",
            "step_tolerance_s",
            "late_tolerance_s",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not 0.0 <= value < math.inf or (value == 0.0 and name != "settle_s"):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if self.modulus is not None and (
            isinstance(self.modulus, bool) or not isinstance(self.modulus, int) or self.modulus < 2
        ):
            raise ValueError(f"modulus must be an integer >= 2 or None, got {self.modulus!r}")
        if isinstance(self.latency_ns, bool) or not isinstance(self.latency_ns, int):
            raise ValueError(f"latency_ns must be an integer, got {self.latency_ns!r}")
        if self.window_s < 2.0 * self.block_s:
            raise ValueError(
                f"window_s ({self.window_s!r}) must span at least two blocks "
                f"(2 * block_s = {2.0 * self.block_s})"
            )
        if self.settle_s > self.window_s:
            raise ValueError(f"settle_s must be in [0, window_s], got {self.settle_s!r}")


@dataclass(frozen=True, slots=True)
class ClockState:
    """A snapshot of a stream's clock model.

    Attributes
    ----------
    phase : {"empty", "acquiring", "tracking"}
        No sample yet; fitting (the minima span less than ``settle_s``); settled.
    offset_ns : float
        Envelope minus device time at the newest sample: ``h_env - n * 1e9 / f``, with ``n``
        the unwrapped counter (the device's own zero). 0 while empty.
    ppm : float
        Rate error ``b * 1e6``: positive when the host clock advances more than the device's
        per device second.
    jitter_mean_ns, jitter_max_ns : float
        Mean and largest height of the samples above the envelope in the last completed block
        (0 until a block completes).
    latency_ns : int
        The configured fixed latency.
    span_s : float
        Device time spanned by the block minima in the fit.
    lag_ns : float
        The newest sample's receipt minus its envelope (0 while empty): how far behind the
        host reads the stream, a backlog included.
    samples, late, queued, restarts : int
        Samples seen; samples more than ``late_tolerance_s`` above the envelope; samples
        that waited in a queue with the one after them (not fitted); re-acquisitions
        (counter resets, clock jumps, :meth:`StreamClock.restart`).
    """

    phase: ClockPhase
    offset_ns: float
    ppm: float
    jitter_mean_ns: float
    jitter_max_ns: float
    latency_ns: int
    span_s: float
    lag_ns: float
    samples: int
    late: int
    queued: int
    restarts: int


class _ModelFields(NamedTuple):
    """What :func:`_clock_state` reads of a model (``StreamClockCore.snapshot``'s order)."""

    has_reference: bool
    ref_ticks: int
    ref_host: int
    a: float
    b: float
    x: float
    span_ns: float
    jitter_mean: float
    jitter_max: float
    lag: float
    samples: int
    late: int
    queued: int
    restarts: int


def _clock_state(config: ClockConfig, m: _ModelFields) -> ClockState:
    """The :class:`ClockState` of a model's fields, for both implementations."""
    if not m.has_reference:
        return ClockState(
            phase="empty",
            offset_ns=0.0,
            ppm=0.0,
            jitter_mean_ns=0.0,
            jitter_max_ns=0.0,
            latency_ns=config.latency_ns,
            span_s=0.0,
            lag_ns=0.0,
            samples=m.samples,
            late=m.late,
            queued=m.queued,
            restarts=m.restarts,
        )
    # offset = h_ref + x + a + b x - n * 1e9 / f, with x = (n - n_ref) * 1e9 / f
    #        = h_ref - n_ref * 1e9 / f + a + b x     (the large terms in exact arithmetic)
    reference = Fraction(m.ref_host) - m.ref_ticks * (
        Fraction(_NS_PER_S) / Fraction(config.ticks_per_second)
    )
    return ClockState(
        phase="tracking" if m.span_ns >= config.settle_s * _NS_PER_S else "acquiring",
        offset_ns=float(reference) + m.a + m.b * m.x,
        ppm=m.b * 1e6,
        jitter_mean_ns=m.jitter_mean,
        jitter_max_ns=m.jitter_max,
        latency_ns=config.latency_ns,
        span_s=m.span_ns / _NS_PER_S,
        lag_ns=m.lag,
        samples=m.samples,
        late=m.late,
        queued=m.queued,
        restarts=m.restarts,
    )


def lower_envelope_line(points: list[tuple[float, float]]) -> tuple[float, float]:
    """The line ``y = a + b x`` below all points with the least total distance to them.

    Parameters
    ----------
    points : list of (x, y)
        At least one point, sorted by strictly increasing ``x``.

    Returns
    -------
    (a, b) : tuple of float
        Intercept and slope; for a single point the horizontal line through it.
    """
    if not points:
        raise ValueError("lower_envelope_line needs at least one point")
    # Lower convex hull, Andrew's monotone chain: walking left to right, the hull turns
    # counter-clockwise at every vertex; a point that does not is dropped.
    hull: list[tuple[float, float]] = []
    for q in points:
        while len(hull) >= 2:
            (ox, oy), (px, py) = hull[-2], hull[-1]
            # cross = (p - o) x (q - o); <= 0: p lies on or above the chord o-q
            if (px - ox) * (q[1] - oy) - (py - oy) * (q[0] - ox) > 0.0:
                break
            hull.pop()
        hull.append(q)
    if len(hull) == 1:
        return hull[0][1], 0.0
    # The optimum is the hull edge above the mean abscissa x_bar.
    x_bar = math.fsum(p[0] for p in points) / len(points)
    edge = next((k for k in range(1, len(hull)) if hull[k][0] >= x_bar), len(hull) - 1)
    (x0, y0), (x1, y1) = hull[edge - 1], hull[edge]
    b = (y1 - y0) / (x1 - x0)
    return y0 - b * x0, b


class StreamClock:
    """Online clock model of one stream: see the module docstring.

    Parameters
    ----------
    config : ClockConfig
    """

    def __init__(self, config: ClockConfig | None = None) -> None:
        self._config = ClockConfig() if config is None else config
        c = self._config
        self._ns_per_tick = _NS_PER_S / c.ticks_per_second
        self._ticks_per_ns = c.ticks_per_second / _NS_PER_S
        self._block_ns = c.block_s * _NS_PER_S
        self._window_ns = c.window_s * _NS_PER_S
        self._settle_ns = c.settle_s * _NS_PER_S
        self._step_ns = c.step_tolerance_s * _NS_PER_S
        self._late_ns = c.late_tolerance_s * _NS_PER_S
        self._samples = 0
        self._late = 0
        self._queued = 0
        self._restarts = 0
        self._acquire_state()

    @property
    def config(self) -> ClockConfig:
        """The configuration this model was built with."""
        return self._config

    @property
    def settled(self) -> bool:
        """True once the model tracks (``state().phase == "tracking"``), cheaply: the
        pipeline asks for every sample whether its time can be trusted."""
        return self._span_ns() >= self._settle_ns

    def _acquire_state(self) -> None:
        self._ref_ticks: int | None = None
        self._ref_host = 0
        self._last_raw = 0
        self._unwrapped = 0
        self._x = 0.0
        self._host = 0  # receipt of the newest sample
        # The newest sample (x, y), if it came paced; a block minimum once the next sample
        # shows it was not queued.
        self._candidate: tuple[float, float] | None = None
        self._lag = 0.0
        self._a = 0.0
        self._b = 0.0
        self._minima: collections.deque[tuple[float, float]] = collections.deque()
        self._open_block(0.0)
        self._jitter_mean = 0.0
        self._jitter_max = 0.0
        # A run of blocks with a raised floor: where it started and its lowest/highest floor.
        self._raised_since: float | None = None
        self._raised_low = 0.0
        self._raised_high = 0.0

    def _open_block(self, x: float) -> None:
        self._block_start = x
        self._block_min: tuple[float, float] | None = None  # lowest paced sample (x, y)
        self._block_key = math.inf  # its y - b x
        self._block_sum = 0.0
        self._block_max = 0.0
        self._block_count = 0

    def restart(self) -> None:
        """Forget the model; the next sample is the new reference (counted as a restart)."""
        if self._ref_ticks is not None:
            self._restarts += 1
        self._acquire_state()

    def update(self, device_ticks: int, host_ns: int) -> int:
        """Add one sample and return its estimated acquisition time.

        Parameters
        ----------
        device_ticks : int
            The device counter as received (in ``[0, modulus)`` when the counter wraps).
        host_ns : int
            Host receipt stamp, ``time.monotonic_ns()``.

        Returns
        -------
        int
            Estimated acquisition time on the host monotonic clock, ns.
        """
        modulus = self._config.modulus
        if modulus is not None and not 0 <= device_ticks < modulus:
            raise ValueError(f"device_ticks {device_ticks} is outside [0, {modulus})")
        self._samples += 1
        if self._ref_ticks is None:
            return self._take_reference(device_ticks, host_ns)
        a, b = self._a, self._b
        if modulus is None:
            step = device_ticks - self._unwrapped
        else:
            # step = d + k M, the one nearest the host's prediction
            #   x_pred = (h - h_ref - a) / (1 + b)
            d = (device_ticks - self._last_raw) % modulus
            x_pred = (host_ns - self._ref_host - a) / (1.0 + b)
            predicted = x_pred * self._ticks_per_ns - (self._unwrapped - self._ref_ticks)
            step = d + modulus * round((predicted - d) / modulus)
        if step < 0:
            return self._reacquire(device_ticks, host_ns)
        unwrapped = self._unwrapped + step
        x = (unwrapped - self._ref_ticks) * self._ns_per_tick
        # the previous sample waited in a queue with this one <=> 2 (h_k - h_(k-1)) < x_k - x_(k-1)
        behind = 2 * (host_ns - self._host) < x - self._x
        # y = h - h_ref - x;   residual = y - (a + b x) >= 0 for a consistent sample
        y = (host_ns - self._ref_host) - x
        if y - (a + b * x) < -self._step_ns:
            return self._reacquire(device_ticks, host_ns)
        candidate = self._candidate
        if candidate is not None:
            self._candidate = None
            if behind:
                self._queued += 1
            elif candidate[1] - b * candidate[0] < self._block_key:
                self._block_key = candidate[1] - b * candidate[0]
                self._block_min = candidate
        if x - self._block_start >= self._block_ns and not self._close_block(x):
            return self._reacquire(device_ticks, host_ns)
        a, b = self._a, self._b
        residual = y - (a + b * x)
        if residual < 0.0:
            # Fast downward update: the line through this sample, with the same slope (any
            # receipt bounds its acquisition from above, a queued one too).
            a = self._a = y - b * x
            residual = 0.0
        if residual > self._late_ns:
            self._late += 1
        self._candidate = (x, y)  # paced, unless the next sample arrives right behind it
        self._block_sum += residual
        self._block_count += 1
        if residual > self._block_max:
            self._block_max = residual
        self._last_raw = device_ticks
        self._unwrapped = unwrapped
        self._x = x
        self._host = host_ns
        self._lag = residual
        # t_acq = h_ref + x + a + b x - latency
        return self._ref_host + round(x + a + b * x) - self._config.latency_ns

    def state(self) -> ClockState:
        """A snapshot of the model."""
        return _clock_state(
            self._config,
            _ModelFields(
                self._ref_ticks is not None,
                self._ref_ticks or 0,
                self._ref_host,
                self._a,
                self._b,
                self._x,
                self._span_ns(),
                self._jitter_mean,
                self._jitter_max,
                self._lag,
                self._samples,
                self._late,
                self._queued,
                self._restarts,
            ),
        )

    def _take_reference(self, device_ticks: int, host_ns: int) -> int:
        self._ref_ticks = device_ticks
        self._ref_host = host_ns
        self._host = host_ns
        self._last_raw = device_ticks
        self._unwrapped = device_ticks
        self._block_min = (0.0, 0.0)
        self._block_key = 0.0
        self._block_count = 1
        return host_ns - self._config.latency_ns

    def _span_ns(self) -> float:
        return self._minima[-1][0] - self._minima[0][0] if self._minima else 0.0

    def _reacquire(self, device_ticks: int, host_ns: int) -> int:
        if self._span_ns() >= self._settle_ns:
            self._restarts += 1
        self._acquire_state()
        return self._take_reference(device_ticks, host_ns)

    def _close_block(self, x: float) -> bool:
        """Fit the finished block's minimum, unless its floor is raised, and open a block at
        ``x``.

        Returns False, changing nothing, when the floor has been raised, and stable, for
        longer than the late tolerance: the device clock stepped back.
        """
        if self._block_min is not None:
            # floor = min over the block's paced samples of y - (a + b x)
            floor = self._block_key - self._a
            # Until the model has settled there is no mapping to keep: every floor is fitted
            # (the lower hull follows the lowest of them), so a busy start still settles.
            if floor > self._step_ns and self.settled:
                if (
                    self._raised_since is None
                    or max(self._raised_high, floor) - min(self._raised_low, floor) > self._step_ns
                ):
                    # A new run, or an unstable one (backlog): start again from this block.
                    self._raised_since = self._block_start
                    self._raised_low = self._raised_high = floor
                else:
                    self._raised_low = min(self._raised_low, floor)
                    self._raised_high = max(self._raised_high, floor)
                    if x - self._raised_since > self._late_ns:
                        return False
            else:
                self._raised_since = None
                self._minima.append(self._block_min)
                while len(self._minima) > 2 and x - self._minima[0][0] > self._window_ns:
                    self._minima.popleft()
                self._a, self._b = lower_envelope_line(list(self._minima))
        if self._block_count:
            self._jitter_mean = self._block_sum / self._block_count
            self._jitter_max = self._block_max
        self._open_block(x)
        return True


class Clock(Protocol):
    """A stream's clock model: :class:`StreamClock` or its compiled twin."""

    @property
    def config(self) -> ClockConfig: ...

    @property
    def settled(self) -> bool: ...

    def update(self, device_ticks: int, host_ns: int, /) -> int: ...

    def restart(self) -> None: ...

    def state(self) -> ClockState: ...


def stream_clock(config: ClockConfig | None = None) -> Clock:
    """The clock model of one stream: compiled when the core is (:mod:`ftbridge.sample_core`)
    and the device time does not wrap (``config.modulus`` None), else :class:`StreamClock`.

    The two give the same estimates and states bit for bit (``tests/test_sample_core.py``
    runs both on the same streams); the compiled one takes device times and host stamps, and
    their differences from its reference, within the int64 range of nanoseconds
    (``OverflowError`` beyond), which every clock of the pipeline is.
    """
    config = ClockConfig() if config is None else config
    core = sample_core.compiled()
    if core is None or config.modulus is not None:
        return StreamClock(config)
    clock: Clock = _compiled_clock_type(core.StreamClockCore)(config)
    return clock


@functools.cache
def _compiled_clock_type(core_type: type[Any]) -> type[Any]:
    """:class:`StreamClock`'s interface over the compiled model (built once)."""

    class CompiledStreamClock(core_type):  # type: ignore[misc]
        """:class:`StreamClock` with the model in the compiled core."""

        def __init__(self, config: ClockConfig) -> None:
            c = config
            super().__init__(
                _NS_PER_S / c.ticks_per_second,
                c.block_s * _NS_PER_S,
                c.window_s * _NS_PER_S,
                c.settle_s * _NS_PER_S,
                c.step_tolerance_s * _NS_PER_S,
                c.late_tolerance_s * _NS_PER_S,
                c.latency_ns,
            )
            self._config = config

        @property
        def config(self) -> ClockConfig:
            """The configuration this model was built with."""
            return self._config

        def state(self) -> ClockState:
            """A snapshot of the model."""
            return _clock_state(self._config, _ModelFields(*self.snapshot()))

    return CompiledStreamClock
