"""Per-stream clock model: offset and drift from jittered receipt stamps, wrap, restarts,
stalls, the fixed latency, and the lower-envelope fit against a linear program."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.optimize import linprog

from ftbridge.daemon.runtime.clock import ClockConfig, StreamClock, lower_envelope_line

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NS_PER_S = 1_000_000_000
#: Acquisition times must be recovered to within this once the model has settled (ns), for
#: streams of 250 Hz with a mean jitter of 200 us (the worst of 40 seeds was 4.9 us).
SETTLED_TOLERANCE_NS = 10_000.0
#: Device time after (re-)acquisition from which the tolerance applies (s).
SETTLE_S = 4.0


@dataclass(frozen=True)
class Stream:
    """A simulated stream: what the driver hands over and what is true."""

    ticks: list[int]  # device counter as received (wrapped when the counter wraps)
    host_ns: list[int]  # receipt stamps
    envelope_ns: FloatArray  # true acquisition time on the host clock + minimum latency
    time_s: FloatArray  # device time since the first sample, s


def simulate(
    rng: np.random.Generator,
    *,
    ticks_per_second: float,
    ticks_per_sample: int,
    duration_s: float,
    ppm: float,
    first_tick: int = 0,
    modulus: int | None = None,
    jitter_mean_ns: float = 200e3,
    spike_fraction: float = 0.01,
    host_start_ns: int = 3_600 * NS_PER_S,
    min_latency_ns: float = 250e3,
) -> Stream:
    """Receipt = host0 + d (1 + ppm 1e-6) + minimum latency + exponential jitter (+ spikes).

    ``d`` is the device time of each sample, so the true envelope is
    ``host0 + d (1 + ppm 1e-6) + min_latency``.
    """
    n = round(duration_s * ticks_per_second / ticks_per_sample)
    counter = first_tick + ticks_per_sample * np.arange(n, dtype=np.int64)
    d_ns = ((counter - first_tick) * (NS_PER_S / ticks_per_second)).astype(np.float64)
    envelope = host_start_ns + d_ns * (1.0 + ppm * 1e-6) + min_latency_ns
    jitter = rng.exponential(jitter_mean_ns, n)
    spikes = rng.random(n) < spike_fraction
    jitter[spikes] += rng.exponential(5e6, int(spikes.sum()))
    host = np.round(envelope + jitter).astype(np.int64)
    wrapped = counter if modulus is None else counter % modulus
    return Stream(wrapped.tolist(), host.tolist(), envelope, d_ns / NS_PER_S)


def first(stream: Stream, n: int) -> Stream:
    """The first ``n`` samples of ``stream``."""
    return Stream(stream.ticks[:n], stream.host_ns[:n], stream.envelope_ns[:n], stream.time_s[:n])


def run(clock: StreamClock, stream: Stream) -> FloatArray:
    return np.array(
        [clock.update(k, h) for k, h in zip(stream.ticks, stream.host_ns, strict=True)],
        dtype=np.float64,
    )


@dataclass(frozen=True)
class StreamKind:
    ticks_per_second: float
    ticks_per_sample: int
    modulus: int | None
    first_tick: int
    tolerance_ns: float  # acquisition times once settled
    ppm_tolerance: float


STREAM_KINDS = {
    # Net F/T RDT ft_sequence at 7000 Hz, starting 3 s before its uint32 wrap
    "netft_sequence": StreamKind(7000.0, 1, 2**32, 2**32 - 21_000, 1_000.0, 0.05),
    # EGM header.tm (ms, uint32) at 250 Hz, 2 s before the wrap
    "egm_tm_ms": StreamKind(1000.0, 4, 2**32, 2**32 - 2_000, SETTLED_TOLERANCE_NS, 0.5),
    # emScon lTime1/lTime2 as ns since the epoch at 250 Hz, never wrapping
    "tracker_ns": StreamKind(
        1e9, 4_000_000, None, 1_700_000_000 * NS_PER_S, SETTLED_TOLERANCE_NS, 0.5
    ),
}


@pytest.mark.parametrize("kind", sorted(STREAM_KINDS))
@pytest.mark.parametrize("ppm", [50.0, -30.0])
def test_offset_and_drift_are_recovered_from_jittered_stamps(kind: str, ppm: float) -> None:
    k = STREAM_KINDS[kind]
    rng = np.random.default_rng(100 + 2 * sorted(STREAM_KINDS).index(kind) + int(ppm > 0))
    stream = simulate(
        rng,
        ticks_per_second=k.ticks_per_second,
        ticks_per_sample=k.ticks_per_sample,
        duration_s=12.0,
        ppm=ppm,
        first_tick=k.first_tick,
        modulus=k.modulus,
    )
    clock = StreamClock(ClockConfig(ticks_per_second=k.ticks_per_second, modulus=k.modulus))
    estimate = run(clock, stream)
    settled = stream.time_s >= SETTLE_S
    error = estimate[settled] - stream.envelope_ns[settled]
    assert np.max(np.abs(error)) < k.tolerance_ns
    state = clock.state()
    assert state.phase == "tracking"
    assert state.restarts == 0
    assert state.ppm == pytest.approx(ppm, abs=k.ppm_tolerance)
    # offset = envelope - device time at the newest sample; device time = counter / rate,
    # the counter unwrapped from its first value
    last_counter = k.first_tick + k.ticks_per_sample * (len(stream.ticks) - 1)
    last_device_ns = last_counter * NS_PER_S / k.ticks_per_second
    assert state.offset_ns == pytest.approx(
        stream.envelope_ns[-1] - last_device_ns, abs=k.tolerance_ns
    )


def test_no_estimate_follows_its_receipt() -> None:
    rng = np.random.default_rng(4)
    stream = simulate(rng, ticks_per_second=7000.0, ticks_per_sample=1, duration_s=4.0, ppm=50.0)
    estimate = run(StreamClock(ClockConfig(ticks_per_second=7000.0)), stream)
    assert np.all(estimate <= np.array(stream.host_ns))


def test_the_jitter_above_the_envelope_is_reported() -> None:
    rng = np.random.default_rng(5)
    stream = simulate(
        rng,
        ticks_per_second=7000.0,
        ticks_per_sample=1,
        duration_s=3.0,
        ppm=10.0,
        jitter_mean_ns=300e3,
        spike_fraction=0.0,
    )
    clock = StreamClock(ClockConfig(ticks_per_second=7000.0))
    run(clock, stream)
    state = clock.state()
    assert state.jitter_mean_ns == pytest.approx(300e3, rel=0.1)
    # the largest of ~1750 exponential samples in a block: several means
    assert 4 * 300e3 < state.jitter_max_ns < 15 * 300e3


def test_the_fixed_latency_shifts_every_estimate() -> None:
    rng = np.random.default_rng(6)
    stream = simulate(rng, ticks_per_second=1000.0, ticks_per_sample=4, duration_s=3.0, ppm=50.0)
    latency_ns = 3_250_000
    plain = run(StreamClock(ClockConfig(ticks_per_second=1000.0)), stream)
    shifted_clock = StreamClock(ClockConfig(ticks_per_second=1000.0, latency_ns=latency_ns))
    shifted = run(shifted_clock, stream)
    np.testing.assert_array_equal(plain - shifted, latency_ns)
    assert shifted_clock.state().latency_ns == latency_ns


def test_a_small_counter_unwraps_across_a_gap_longer_than_half_its_period() -> None:
    """An 8-bit sample counter at 1 kHz wraps every 256 ms; a 300 ms dropout is more than
    half of that, which a signed step alone would unwrap wrongly."""
    rng = np.random.default_rng(7)
    stream = simulate(
        rng, ticks_per_second=1000.0, ticks_per_sample=1, duration_s=8.0, ppm=-40.0, modulus=256
    )
    keep = (stream.time_s < 4.0) | (stream.time_s >= 4.3)
    kept = Stream(
        [k for k, m in zip(stream.ticks, keep, strict=True) if m],
        [h for h, m in zip(stream.host_ns, keep, strict=True) if m],
        stream.envelope_ns[keep],
        stream.time_s[keep],
    )
    clock = StreamClock(ClockConfig(ticks_per_second=1000.0, modulus=256))
    estimate = run(clock, kept)
    settled = kept.time_s >= SETTLE_S
    assert np.max(np.abs(estimate[settled] - kept.envelope_ns[settled])) < SETTLED_TOLERANCE_NS
    assert clock.state().restarts == 0


def _concatenate(first: Stream, second: Stream, host_gap_ns: int) -> Stream:
    """``second`` starting ``host_gap_ns`` after the end of ``first`` on the host clock."""
    shift = round(first.envelope_ns[-1] + host_gap_ns - second.envelope_ns[0])
    return Stream(
        first.ticks + second.ticks,
        first.host_ns + [h + shift for h in second.host_ns],
        np.concatenate([first.envelope_ns, second.envelope_ns + shift]),
        np.concatenate([first.time_s, first.time_s[-1] + host_gap_ns / NS_PER_S + second.time_s]),
    )


def test_a_counter_reset_is_reacquired() -> None:
    """The Net F/T restarts its ft_sequence at 0 (a reboot): the model starts over."""
    rng = np.random.default_rng(8)
    netft = functools.partial(
        simulate, rng, ticks_per_second=7000.0, ticks_per_sample=1, modulus=2**32, ppm=50.0
    )
    before = netft(duration_s=4.0, first_tick=5_000_000)
    after = netft(duration_s=5.0, first_tick=0)
    stream = _concatenate(before, after, host_gap_ns=100_000_000)
    clock = StreamClock(ClockConfig(ticks_per_second=7000.0, modulus=2**32))
    estimate = run(clock, stream)
    # re-acquired at the reset, not after a second of samples that looked late
    assert (clock.state().restarts, clock.state().late) == (1, 0)
    restart_index = len(before.ticks)
    resettled = np.arange(len(stream.ticks)) >= restart_index + SETTLE_S * 7000
    error = estimate[resettled] - stream.envelope_ns[resettled]
    assert np.max(np.abs(error)) < SETTLED_TOLERANCE_NS
    # right after the reset the estimate is at most the jitter off, never a wild value
    assert np.all(estimate[restart_index:] <= np.array(stream.host_ns[restart_index:]))


def test_a_forward_jump_of_the_device_clock_is_reacquired() -> None:
    """A new EGM session whose tm runs 10 s ahead of the old one."""
    rng = np.random.default_rng(9)
    before = simulate(rng, ticks_per_second=1000.0, ticks_per_sample=4, duration_s=4.0, ppm=20.0)
    after = simulate(
        rng,
        ticks_per_second=1000.0,
        ticks_per_sample=4,
        duration_s=6.0,
        ppm=20.0,
        first_tick=before.ticks[-1] + 10_000,
    )
    stream = _concatenate(before, after, host_gap_ns=4_000_000)
    clock = StreamClock(ClockConfig(ticks_per_second=1000.0))
    estimate = run(clock, stream)
    # re-acquired at the jump, not after a second of samples that looked late
    assert (clock.state().restarts, clock.state().late) == (1, 0)
    resettled = np.arange(len(stream.ticks)) >= len(before.ticks) + SETTLE_S * 250
    error = estimate[resettled] - stream.envelope_ns[resettled]
    assert np.max(np.abs(error)) < SETTLED_TOLERANCE_NS


@pytest.mark.parametrize("step_ms", [3, -3])
def test_a_small_step_of_the_device_clock_is_reacquired(step_ms: int) -> None:
    """A device clock stepped by 3 ms (an NTP step on the tracker's controller, say): forward
    it shows at once as a sample below the envelope, backward as a raised jitter floor that
    lasts longer than the late tolerance."""
    rng = np.random.default_rng(12 + step_ms)
    tracker = functools.partial(
        simulate, rng, ticks_per_second=1e9, ticks_per_sample=4_000_000, ppm=20.0
    )
    before = tracker(duration_s=5.0)
    after = tracker(duration_s=8.0, first_tick=before.ticks[-1] + (4 + step_ms) * 1_000_000)
    stream = _concatenate(before, after, host_gap_ns=4_000_000)
    clock = StreamClock()
    run(clock, first(stream, len(before.ticks) + 125))  # up to 0.5 s after the step
    # forward: at once; backward: only once the raised floor outlasts the late tolerance
    assert clock.state().restarts == (1 if step_ms > 0 else 0)
    clock = StreamClock()
    estimate = run(clock, stream)
    assert (clock.state().restarts, clock.state().late) == (1, 0)
    resettled = np.arange(len(stream.ticks)) >= len(before.ticks) + (1.5 + SETTLE_S) * 250
    error = estimate[resettled] - stream.envelope_ns[resettled]
    assert np.max(np.abs(error)) < SETTLED_TOLERANCE_NS


def test_host_stalls_are_mapped_through_the_model_and_not_learned() -> None:
    """The host stops reading twice for 2 s; each backlog arrives in one burst. The model maps
    the stalled samples' device times correctly and does not restart."""
    rng = np.random.default_rng(10)
    stream = simulate(rng, ticks_per_second=1000.0, ticks_per_sample=1, duration_s=12.0, ppm=50.0)
    host = np.array(stream.host_ns)
    stalled = np.zeros(len(host), dtype=bool)
    for start_s in (5.0, 8.5):
        stall = (stream.time_s >= start_s) & (stream.time_s < start_s + 2.0)
        # the backlog is read 2 us apart, the last of it when it would have been anyway
        host[stall] = host[stall][-1] - 2_000 * np.arange(int(stall.sum()))[::-1]
        stalled |= stall
    stream = Stream(stream.ticks, host.tolist(), stream.envelope_ns, stream.time_s)
    clock = StreamClock(ClockConfig(ticks_per_second=1000.0))
    estimate = run(clock, stream)
    state = clock.state()
    assert state.restarts == 0
    expected_late = int(np.sum(host[stalled] - stream.envelope_ns[stalled] > 1e9))
    assert abs(state.late - expected_late) <= 1
    assert state.late > 1800
    settled = stream.time_s >= SETTLE_S
    assert np.max(np.abs(estimate[settled] - stream.envelope_ns[settled])) < SETTLED_TOLERANCE_NS


def test_a_device_clock_that_stays_late_is_reacquired() -> None:
    """The device clock stops for 2 s and resumes: every later sample is 2 s late, at the
    device's pace and with the same delay (a stable raised floor, unlike a backlog)."""
    rng = np.random.default_rng(11)
    before = simulate(rng, ticks_per_second=1e9, ticks_per_sample=4_000_000, duration_s=4.0, ppm=5)
    after = simulate(
        rng,
        ticks_per_second=1e9,
        ticks_per_sample=4_000_000,
        duration_s=7.0,
        ppm=5,
        first_tick=before.ticks[-1] + 4_000_000,
    )
    stream = _concatenate(before, after, host_gap_ns=2 * NS_PER_S + 4_000_000)
    clock = StreamClock()
    estimate = run(clock, stream)
    state = clock.state()
    assert state.restarts == 1
    # 1 s of device time at 250 Hz before the re-acquisition, and up to one block (0.25 s)
    # more: the floor is judged per block
    assert 250 <= state.late <= 250 + 63
    resettled = np.arange(len(stream.ticks)) >= len(before.ticks) + (1.0 + SETTLE_S) * 250
    error = estimate[resettled] - stream.envelope_ns[resettled]
    assert np.max(np.abs(error)) < SETTLED_TOLERANCE_NS


def _backlogged(stream: Stream, start_s: float, duration_s: float, seed: int) -> Stream:
    """``stream`` with the host behind for ``duration_s``: it wakes every 20-300 ms (a
    starved process) and reads, 2 us apart, everything that arrived; its backlog grows and
    shrinks but never drains."""
    rng = np.random.default_rng(seed)
    host = np.array(stream.host_ns)
    end_s = start_s + duration_s
    wake_ns = float(host[np.searchsorted(stream.time_s, start_s)])
    while True:
        wake_ns += rng.uniform(20e6, 300e6)
        arrived = (stream.time_s >= start_s) & (host <= wake_ns) & (stream.time_s < end_s)
        # the samples read at this wake-up: everything that arrived, oldest first
        pending = np.flatnonzero(arrived & (host > 0))
        if not pending.size:
            if stream.time_s[np.searchsorted(host, wake_ns)] >= end_s:
                break
            continue
        host[pending] = -(round(wake_ns) + 2_000 * np.arange(pending.size))
        if stream.time_s[pending[-1]] >= end_s - 0.01:
            break
    read = host < 0
    host[read] = -host[read]
    # keep receipts in order: a sample read before its predecessor's read is read after it
    host = np.maximum.accumulate(host)
    return Stream(stream.ticks, host.tolist(), stream.envelope_ns, stream.time_s)


@pytest.mark.parametrize("kind", ["egm_tm_ms", "tracker_ns"])
def test_sustained_backlog_keeps_the_mapping(kind: str) -> None:
    """For 6 s the host reads the stream only when a starved process wakes (every 20-300 ms),
    a burst at a time, always behind: the lateness of the samples changes from read to read.
    The device clock is continuous, so this is backlog and not a clock step: the model keeps
    its mapping, every sample's acquisition time stays right, and nothing restarts."""
    k = STREAM_KINDS[kind]
    rng = np.random.default_rng(21)
    stream = simulate(
        rng,
        ticks_per_second=k.ticks_per_second,
        ticks_per_sample=k.ticks_per_sample,
        duration_s=16.0,
        ppm=30.0,
        first_tick=k.first_tick,
        modulus=k.modulus,
    )
    stream = _backlogged(stream, start_s=6.0, duration_s=6.0, seed=22)
    lateness = np.array(stream.host_ns) - stream.envelope_ns
    assert np.max(lateness) > 0.2e9  # the backlog is real
    clock = StreamClock(ClockConfig(ticks_per_second=k.ticks_per_second, modulus=k.modulus))
    estimate = run(clock, stream)
    state = clock.state()
    assert state.restarts == 0
    assert state.queued > 0.5 * np.sum((stream.time_s >= 6.0) & (stream.time_s < 12.0))
    settled = stream.time_s >= SETTLE_S
    assert np.max(np.abs(estimate[settled] - stream.envelope_ns[settled])) < k.tolerance_ns


def test_records_read_together_get_their_own_acquisition_times() -> None:
    """A TCP read carries several tracker records (one receipt time for all of them): each
    gets its own acquisition time, from its own device time, in order."""
    rng = np.random.default_rng(23)
    stream = simulate(rng, ticks_per_second=1e9, ticks_per_sample=4_000_000, duration_s=10.0, ppm=0)
    host = np.array(stream.host_ns)
    # from 5 s on, records arrive in reads of 1 to 8
    i = int(np.searchsorted(stream.time_s, 5.0))
    while i < len(host):
        n = int(rng.integers(1, 9))
        host[i : i + n] = host[min(i + n, len(host)) - 1]
        i += n
    stream = Stream(stream.ticks, host.tolist(), stream.envelope_ns, stream.time_s)
    clock = StreamClock()
    estimate = run(clock, stream)
    assert clock.state().restarts == 0
    assert np.all(np.diff(estimate) > 0)
    settled = stream.time_s >= SETTLE_S
    error = estimate[settled] - stream.envelope_ns[settled]
    assert np.max(np.abs(error)) < SETTLED_TOLERANCE_NS


def test_restart_and_state_before_and_after() -> None:
    clock = StreamClock(ClockConfig(ticks_per_second=1000.0, latency_ns=7))
    empty = clock.state()
    assert (empty.phase, empty.samples, empty.restarts, empty.latency_ns) == ("empty", 0, 0, 7)
    clock.restart()
    assert clock.state().restarts == 0  # nothing to forget yet
    assert clock.update(100, 5_000_000) == 5_000_000 - 7
    assert clock.update(101, 6_000_000) == 6_000_000 - 7
    assert clock.state().phase == "acquiring"
    clock.restart()
    state = clock.state()
    assert (state.phase, state.samples, state.restarts) == ("empty", 2, 1)
    # the next sample is the new reference, whatever its counter
    assert clock.update(7, 9_000_000) == 9_000_000 - 7


def test_counter_outside_the_modulus_is_refused() -> None:
    clock = StreamClock(ClockConfig(ticks_per_second=1000.0, modulus=256))
    with pytest.raises(ValueError, match="outside"):
        clock.update(256, 0)


@pytest.mark.parametrize(
    "bad",
    [
        {"ticks_per_second": 0.0},
        {"ticks_per_second": float("inf")},
        {"ticks_per_second": True},
        {"modulus": 1},
        {"modulus": 2.0**16},
        {"latency_ns": 1.5},
        {"block_s": -0.1},
        {"window_s": 0.3},
        {"settle_s": 40.0},
        {"settle_s": -1.0},
        {"window_s": "long"},
        {"step_tolerance_s": 0.0},
        {"late_tolerance_s": float("nan")},
    ],
)
def test_bad_configuration_is_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        ClockConfig(**bad)  # type: ignore[arg-type]


# --- the lower-envelope fit ----------------------------------------------------------------


def _linear_program_line(x: FloatArray, y: FloatArray) -> tuple[float, float]:
    # max n a + b sum(x)  s.t.  a + b x_i <= y_i
    result = linprog(
        c=[-len(x), -float(np.sum(x))],
        A_ub=np.column_stack([np.ones_like(x), x]),
        b_ub=y,
        bounds=[(None, None), (None, None)],
        method="highs",
    )
    assert result.success
    assert result.x is not None
    return float(result.x[0]), float(result.x[1])


@settings(derandomize=True, deadline=None, max_examples=60)
@given(seed=st.integers(min_value=0, max_value=2**32 - 1), n=st.integers(2, 40))
def test_lower_envelope_line_solves_the_linear_program(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.sort(rng.choice(np.arange(1, 10 * n + 1), size=n, replace=False)).astype(float)
    y = rng.uniform(-1.0, 1.0) * x + rng.exponential(1.0, n)
    a, b = lower_envelope_line(list(zip(x.tolist(), y.tolist(), strict=True)))
    assert np.all(a + b * x <= y + 1e-9)
    a_lp, b_lp = _linear_program_line(x, y)
    # the objective (the line's height at the mean abscissa) is unique even where (a, b) is not
    x_bar = float(np.mean(x))
    assert a + b * x_bar == pytest.approx(a_lp + b_lp * x_bar, abs=1e-7)


def test_lower_envelope_line_of_points_on_a_line_and_above_it() -> None:
    points = [(0.0, 1.0), (1.0, 5.0), (2.0, 2.0), (3.0, 7.0), (4.0, 3.0)]
    assert lower_envelope_line(points) == pytest.approx((1.0, 0.5))
    assert lower_envelope_line([(2.0, 3.0)]) == (3.0, 0.0)
    with pytest.raises(ValueError, match="at least one point"):
        lower_envelope_line([])
