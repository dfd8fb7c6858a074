"""The drivers' sample rate over a sliding window (``DriverHealth.rate_hz``), against
streams whose rate is known: it sums batches into buckets of 1/64 of the window, so it may
leave out up to that share of the window's samples, never more, and never counts more."""

from __future__ import annotations

import pytest

from ftbridge.drivers.base import _RateMeter

S = 1_000_000_000  # ns per s


def stream(meter: _RateMeter, start_ns: int, rate_hz: float, seconds: float, batch: int = 1) -> int:
    """Record ``batch`` samples per batch at ``rate_hz`` for ``seconds``; the last stamp."""
    step_ns = round(batch * S / rate_hz)
    t = start_ns
    for _ in range(round(seconds * rate_hz / batch)):
        meter.record(t, batch)
        t += step_ns
    return t - step_ns


@pytest.mark.offline
@pytest.mark.parametrize(("rate_hz", "batch"), [(1000.0, 1), (7000.0, 5), (250.0, 1), (3.0, 1)])
def test_a_steady_stream_reads_its_rate_within_a_64th(rate_hz: float, batch: int) -> None:
    meter = _RateMeter(window_s=1.0)
    last_ns = stream(meter, 10 * S, rate_hz, 3.0, batch)
    rate = meter.rate_hz(last_ns)
    assert rate_hz * (1 - 1 / 64) - batch <= rate <= rate_hz + batch


@pytest.mark.offline
def test_the_rate_follows_a_change_and_silence() -> None:
    meter = _RateMeter(window_s=1.0)
    last_ns = stream(meter, 0, 1000.0, 2.0)
    last_ns = stream(meter, last_ns + S // 100, 100.0, 2.0)  # slowed down
    assert 100.0 * (1 - 1 / 64) - 1 <= meter.rate_hz(last_ns) <= 101.0
    assert meter.rate_hz(last_ns + S) == 0.0  # a window of silence: nothing left


@pytest.mark.offline
def test_a_young_stream_is_rated_over_its_own_span() -> None:
    meter = _RateMeter(window_s=1.0)
    assert meter.rate_hz(5 * S) == 0.0  # nothing recorded
    last_ns = stream(meter, 5 * S, 1000.0, 0.25)
    # 250 samples over 0.249 s, not over the whole window
    assert meter.rate_hz(last_ns) == pytest.approx(250 / 0.249, rel=1e-3)
