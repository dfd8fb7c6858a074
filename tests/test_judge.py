"""The judge against samples built from the virtual cell's truth: its per-sample bounds and
its window means."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from ftbridge.daemon.wire.messages import Flag, WrenchSample
from ftbridge.sim_devices.judge import WindowMeans, judge, window_means
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

#: 2 s of the paper scenario's free rotation, F/T records 1 ms apart from sequence 0.
START_S, SECONDS, RATE_HZ = 100.0, 2.0, 1000.0


def _samples(
    offset: NDArray[np.float64], noise: float, flagged_every: int = 0
) -> list[WrenchSample]:
    """Samples that are the truth (inertial + external) plus ``offset`` and white noise."""
    world = World(load_scenario("paper"), seed=2, start_s=0.0)
    t = START_S + np.arange(int(SECONDS * RATE_HZ)) / RATE_HZ
    truth = world.load_truth(t)
    rng = np.random.default_rng(1)
    values = truth.inertial + truth.external + offset + rng.normal(0.0, noise, (t.size, 6))
    out = []
    for k, v in enumerate(values):
        flags = [Flag.MOTION_SETTLING] if flagged_every and k % flagged_every == 0 else []
        out.append(WrenchSample(seq=k, sensor_seq=k, force=v[:3], torque=v[3:], flags=flags))
    return out


def _means(samples: list[WrenchSample], limits: tuple[float, float] = (0.15, 0.02)) -> WindowMeans:
    world = World(load_scenario("paper"), seed=2, start_s=0.0)
    return window_means(world, START_S, samples, limits=limits, internal_rate_hz=RATE_HZ)


def test_a_bias_shows_whole_in_every_window() -> None:
    bias = np.array([0.12, -0.05, 0.0, 0.01, 0.0, -0.02])
    means = _means(_samples(bias, noise=0.0))
    assert means.windows == 40
    assert means.max_force_N == pytest.approx(0.13, abs=1e-9)
    assert means.max_torque_Nm == pytest.approx(np.hypot(0.01, 0.02), abs=1e-9)
    assert (means.over_force, means.over_torque) == (0, 40)


def test_noise_averages_down_and_flagged_samples_are_left_out() -> None:
    # 50 samples of 0.3 N noise a window: 0.042 N per axis in the mean
    means = _means(_samples(np.zeros(6), noise=0.3))
    assert 0.05 < means.max_force_N < 0.2
    assert means.over_force <= 2
    # a flagged sample may be off by anything: the flag says so, the means leave it out
    samples = _samples(np.zeros(6), noise=0.0, flagged_every=7)
    for s in samples[::7]:
        s.force[0] += 100.0
    assert _means(samples).max_force_N == pytest.approx(0.0, abs=1e-9)


def test_a_torque_off_by_more_than_its_budget_is_outside_its_error() -> None:
    world = World(load_scenario("paper"), seed=2, start_s=0.0)
    within = judge(world, START_S, _samples(np.zeros(6), noise=0.0), internal_rate_hz=RATE_HZ)
    assert within.outside == 0
    assert within.worst_error_Nm == pytest.approx(0.0, abs=1e-9)
    # 0.1 N*m about x, nothing on the force: every sample outside, by the torque alone
    twisted = _samples(np.array([0.0, 0.0, 0.0, 0.1, 0.0, 0.0]), noise=0.0)
    verdict = judge(world, START_S, twisted, internal_rate_hz=RATE_HZ)
    assert verdict.outside == len(twisted)
    assert verdict.worst_error_N == pytest.approx(0.0, abs=1e-9)
    assert verdict.worst_error_Nm == pytest.approx(0.1, abs=1e-9)


def test_a_window_off_in_torque_alone_is_a_bad_window() -> None:
    world = World(load_scenario("paper"), seed=2, start_s=0.0)
    samples = _samples(np.zeros(6), noise=0.0)
    assert judge(world, START_S, samples, internal_rate_hz=RATE_HZ).bad_windows == 0
    # one sample 0.5 N*m off about y in each of three windows of 50 ms; the force exact
    for k in (10, 60, 1990):
        samples[k].torque[1] += 0.5
    verdict = judge(world, START_S, samples, internal_rate_hz=RATE_HZ)
    assert verdict.bad_windows == 3
    assert verdict.worst_error_N == pytest.approx(0.0, abs=1e-9)
