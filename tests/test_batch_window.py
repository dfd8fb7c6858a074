"""The batch window: a fast F/T stream's samples taken together after a short sleep
(``[output] batch_window_ms``, :func:`~ftbridge.daemon.runtime.pipeline.batch_holds`)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from sim_process import SimLauncher
from test_pipeline_bytes import BytesSink

from ftbridge.daemon.config import parse_config
from ftbridge.daemon.runtime.pipeline import Pipeline, PipelineSettings, batch_holds
from ftbridge.daemon.runtime.run_command import pipeline_settings
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.estimator.kalman import KalmanParams

WINDOW_NS = 500_000


@pytest.mark.offline
@pytest.mark.parametrize(
    ("since_last_turn_ns", "count", "one_datagram", "holds"),
    [
        (142_857, 1, False, True),  # 7000 Hz real time: a datagram every 0.14 ms
        (499_999, 1, False, True),
        (500_000, 1, False, False),  # the window would gather one datagram: no gain
        (1_000_000, 1, False, False),  # 1000 Hz
        (571_428, 4, False, True),  # 7000 Hz, held: four datagrams over the window
        # 1000 Hz, two samples read at once after a stall: close stamps when stamped as
        # read (CAN), but 1 ms apart on average since the turn before
        (2_000_000, 2, False, False),
        (1_428_571, 10, True, False),  # buffered mode: ten records of one datagram
        (2_857_142, 20, True, False),  # two of its datagrams at once: still one newest
        (0, 1, False, False),  # stamps never go back; if they did, no hold on that account
        (-1_000, 1, False, False),
    ],
)
def test_the_window_holds_only_for_datagrams_closer_than_it(
    since_last_turn_ns: int, count: int, one_datagram: bool, holds: bool
) -> None:
    newest_ns = 10_000_000_000
    previous_ns = newest_ns - since_last_turn_ns
    assert batch_holds(previous_ns, newest_ns, count, one_datagram, WINDOW_NS) is holds
    assert not batch_holds(previous_ns, newest_ns, count, one_datagram, 0)  # 0: off


@pytest.mark.offline
def test_the_window_is_configured_in_milliseconds_and_on_by_default() -> None:
    assert pipeline_settings(parse_config("")).batch_window_ns == 500_000
    text = "[output]\nbatch_window_ms = 0.25"
    assert pipeline_settings(parse_config(text)).batch_window_ns == 250_000
    assert pipeline_settings(parse_config("[output]\nbatch_window_ms = 0")).batch_window_ns == 0


@pytest.mark.offline
def test_a_negative_window_is_refused() -> None:
    with pytest.raises(ValueError, match="batch_window_ns"):
        Pipeline(
            ft=NetFtDriver(NetFtConfig("127.0.0.1")),
            tracker=None,
            robot=None,
            calibration=None,
            sink=BytesSink(protobuf=True),
            settings=PipelineSettings(batch_window_ns=-1),
        )


@pytest.fixture
def launcher() -> Iterator[SimLauncher]:
    launcher = SimLauncher()
    yield launcher
    launcher.close()


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
@pytest.mark.timeout(90)
@pytest.mark.parametrize("rate", [7000, 1000])
def test_a_fast_stream_is_taken_in_batches_and_a_slow_one_sample_by_sample(
    launcher: SimLauncher, rate: int
) -> None:
    # At 7000 Hz the window gathers at least 0.5 / 0.14 = 3.5 datagrams per turn (4.8
    # measured, the turn's own time added; more on a loaded machine, never fewer: a late
    # turn finds more waiting); without it a turn
    # finds one or two. At 1000 Hz the datagrams are 1 ms apart: no turn holds, unless the
    # sim, starved, sent two together and the thread woke for each.
    sim = launcher.start("--netft-rate", str(rate))
    host, rdt_port = sim.address(r"netft rdt udp://([\d.]+):(\d+)")
    _, http_port = sim.address(r"http://([\d.]+):(\d+)")
    ft = NetFtDriver(NetFtConfig(host, rdt_port=rdt_port, http_port=http_port))
    ft.start(receive_thread=False)
    with ft:
        pipeline = Pipeline(
            ft=ft,
            tracker=None,
            robot=None,
            calibration=None,
            sink=BytesSink(protobuf=True),
            settings=PipelineSettings(
                kalman=KalmanParams(rate_hz=float(rate)), batch_window_ns=WINDOW_NS
            ),
        )
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:  # the stream's first datagrams
            pipeline.turn(timeout_s=0.05)
        held0 = pipeline.batches_held
        turns = done = 0
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            n = pipeline.turn(timeout_s=0.05)
            turns += n > 0
            done += n
        held = pipeline.batches_held - held0
        health = ft.health()
    assert done > rate  # the stream flowed
    if rate == 7000:
        assert done / turns > 2.5
        assert held > 0
    else:
        assert held < 0.05 * turns
    assert health.dropped == 0
