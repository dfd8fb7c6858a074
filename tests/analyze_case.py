"""Sessions of the virtual cell for the ``analyze`` tests: a fit session and a later check.

The cell is the paper's (``sim_devices/scenarios/paper.toml``, with a smaller payload
inertia) on a program made for continuous analysis: a wave that rolls the tool by up to
120 degrees either way about its X axis (from sensor Z-down towards Z-up), swings it by 30
degrees about Y and spins it slowly about Z, for 60 s at ``speed = 1`` (angular rate up
to about 0.25 rad/s); the robot then returns to its start pose and rests, and runs the
wave again. The fit session is the first wave, the check session the second, of the same
world (same clock, the effects continuing). At ``speed = 1`` the payload's inertial loads
are about at the noise level; slower programs make them negligible.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from ftbridge.estimator.analysis import ErrorMetric
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.effects_model import WINDOW_S
from ftbridge.sim_devices.scenario import (
    Scenario,
    ScriptedTrajectory,
    TemperatureProfile,
    WaveSegment,
    WaypointsSegment,
    load_scenario,
)
from ftbridge.sim_devices.world import World

FT_RATE_HZ = 500.0
POSE_RATE_HZ = 100.0
#: The robot returns to its start pose in 10 s and rests 25 s between the two waves.
RETURN_S, REST_S = 10.0, 25.0


def wave_s(speed: float) -> float:
    """Duration of one wave of the program (s): whole periods of every swing."""
    return 60.0 / speed


def slow_wave(speed: float) -> WaveSegment:
    """One period of a 120 degree roll about X, two of a 30 degree swing about Y, a slow
    spin about Z; ``speed`` scales every frequency and rate."""
    duration = wave_s(speed)
    return WaveSegment(
        duration_s=duration,
        ramp_s=2.0 / speed,
        rotation_rate_deg_s=np.array([4.0 * speed, 0.0, 0.0]),
        rotation_amplitude_deg=np.array([0.0, 30.0, 120.0]),
        rotation_frequency_hz=np.array([0.0, 2.0, 1.0]) / duration,
        rotation_phase_deg=np.zeros(3),
        translation_amplitude_m=np.array([0.02, 0.02, 0.01]),
        translation_frequency_hz=np.array([1.0, 1.0, 2.0]) / duration,
    )


def analysis_scenario(*, speed: float = 1.0, inertia_kgm2: float = 0.05) -> Scenario:
    """The paper's cell on the analysis program: a wave, a return and rest, a second wave."""
    paper = load_scenario("paper")
    trajectory = ScriptedTrajectory(
        start=paper.trajectory.start,
        segments=(
            slow_wave(speed),
            WaypointsSegment(poses=(paper.trajectory.start,), dwell_s=REST_S, move_s=RETURN_S),
            slow_wave(speed),
        ),
        frame="sensor_in_tracker",
    )
    payload = dataclasses.replace(
        paper.payload, inertia_kgm2=np.diag([inertia_kgm2, inertia_kgm2, 0.8 * inertia_kgm2])
    )
    # A sensor at a steady temperature: bias_drift then depends on time alone, unless a
    # test gives it a warm-up (warming()).
    sensor = dataclasses.replace(paper.sensor, temperature=TemperatureProfile(22.0, 22.0))
    return dataclasses.replace(paper, trajectory=trajectory, payload=payload, sensor=sensor)


def warming(
    scenario: Scenario, start_c: float = 22.0, end_c: float = 30.0, tau_s: float = 60.0
) -> Scenario:
    """``scenario`` with a sensor warming up from ``start_c`` to ``end_c``."""
    profile = TemperatureProfile(start_c, end_c, tau_s)
    return dataclasses.replace(
        scenario, sensor=dataclasses.replace(scenario.sensor, temperature=profile)
    )


def with_effects(scenario: Scenario, effects: dict[str, dict[str, Any]]) -> Scenario:
    """``scenario`` with each effect switched on with the given parameters."""
    for name, params in effects.items():
        scenario = scenario.with_effect(name, **params)
    return scenario


@dataclass(frozen=True)
class Sessions:
    """A fit session, a later check session, and the check session's noise-only floor."""

    fit: Dataset
    check: Dataset
    floor: ErrorMetric
    world: World


def _rates() -> dict[str, float]:
    return {
        "ft_rate_hz": FT_RATE_HZ,
        "tracker_rate_hz": POSE_RATE_HZ,
        "robot_rate_hz": POSE_RATE_HZ,
    }


def session_times(speed: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """``(fit, check)`` spans (s): the first and the second wave."""
    check_start = wave_s(speed) + RETURN_S + REST_S
    return (0.0, wave_s(speed)), (check_start, check_start + wave_s(speed))


@functools.cache
def noise_floor(speed: float = 1.0, seed: int = 1) -> ErrorMetric:
    """The error of the sensor noise alone on the check session, in 50 ms windows.

    The noise is a function of the seed and the sample times only (counter-based), so the
    floor is that of the measured check session minus the same world without noise.
    """
    scenario = analysis_scenario(speed=speed)
    _, (start, end) = session_times(speed)
    noisy = World(scenario, seed=seed, start_s=0.0).sample_dataset(end, start_s=start, **_rates())
    quiet = dataclasses.replace(
        scenario,
        sensor=dataclasses.replace(
            scenario.sensor, noise=np.zeros(6), counts_per_force=None, counts_per_torque=None
        ),
    )
    clean = World(quiet, seed=seed, start_s=0.0).sample_dataset(end, start_s=start, **_rates())
    noise = noisy.ft.wrench - clean.ft.wrench
    index = np.floor((noisy.ft.t - noisy.ft.t[0]) / WINDOW_S).astype(np.int64)
    counts = np.bincount(index)
    means = np.stack([np.bincount(index, noise[:, k]) for k in range(6)], axis=1)
    return ErrorMetric.of(means[counts > 0] / counts[counts > 0, None])


def sessions(scenario: Scenario, speed: float = 1.0, seed: int = 1) -> Sessions:
    """Sample the fit session (the first wave) and the check session (the second); the
    sessions of a scenario are sampled once per test run (the world is deterministic)."""
    return _sessions(_Key(scenario), speed, seed)


@dataclass(frozen=True)
class _Key:
    """A scenario as a cache key (scenarios hold arrays, so hash their text)."""

    scenario: Scenario

    def __hash__(self) -> int:
        return hash(repr(self.scenario))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Key) and repr(self.scenario) == repr(other.scenario)


@functools.cache
def _sessions(key: _Key, speed: float, seed: int) -> Sessions:
    scenario = key.scenario
    (fit_start, fit_end), (check_start, check_end) = session_times(speed)
    world = World(scenario, seed=seed, start_s=0.0)
    fit = world.sample_dataset(fit_end, start_s=fit_start, **_rates())
    check = world.sample_dataset(check_end, start_s=check_start, **_rates())
    return Sessions(fit, check, noise_floor(speed, seed), world)


def fit_session(scenario: Scenario, duration_s: float, seed: int = 1) -> Dataset:
    """The first ``duration_s`` of the program alone (sampled once per test run)."""
    return _fit_session(_Key(scenario), duration_s, seed)


@functools.cache
def _fit_session(key: _Key, duration_s: float, seed: int) -> Dataset:
    world = World(key.scenario, seed=seed, start_s=0.0)
    return world.sample_dataset(duration_s, **_rates())


def clear_caches() -> None:
    """Forget the sampled sessions (the worlds behind them hold many objects, which every
    later garbage collection of the test run would otherwise walk)."""
    for cached in (noise_floor, _sessions, _fit_session):
        cached.cache_clear()
