"""Sessions of the virtual cell for the ``analyze`` tests: a fit session and a later check.

The cell is the paper's (``sim_devices/scenarios/paper.toml``) with a program made for
continuous analysis: a slow wave that rolls the tool by up to 150 degrees about its X axis
(from sensor Z-down towards Z-up), swings it by 30 degrees about Y and spins it slowly
about Z. The motion is slow (angular rate below 0.2 rad/s, angular acceleration below
0.02 rad/s^2), so that the payload's inertia stays well below the noise unless a test asks
for a fast program. The fit session is the first 60 s, the check session 65..125 s of the
same world (same clock, the effects continuing).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ftbridge.estimator.analysis import ErrorMetric
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.effects_model import WINDOW_S
from ftbridge.sim_devices.scenario import Scenario, ScriptedTrajectory, WaveSegment, load_scenario
from ftbridge.sim_devices.world import World

FIT_S = (0.0, 60.0)
CHECK_S = (65.0, 125.0)
FT_RATE_HZ = 1000.0
POSE_RATE_HZ = 100.0


def slow_wave(scale: float = 1.0) -> WaveSegment:
    """The analysis program; ``scale`` multiplies every frequency (and so the rates)."""
    return WaveSegment(
        duration_s=140.0,
        ramp_s=2.0,
        rotation_rate_deg_s=np.array([4.0, 0.0, 0.0]) * scale,
        rotation_amplitude_deg=np.array([0.0, 30.0, 150.0]),
        rotation_frequency_hz=np.array([0.0, 0.013, 0.008]) * scale,
        rotation_phase_deg=np.zeros(3),
        translation_amplitude_m=np.array([0.02, 0.02, 0.01]),
        translation_frequency_hz=np.array([0.01, 0.012, 0.015]) * scale,
    )


def analysis_scenario(*, speed: float = 1.0, inertia_kgm2: float = 0.05) -> Scenario:
    """The paper's cell on the analysis program."""
    paper = load_scenario("paper")
    trajectory = ScriptedTrajectory(
        start=paper.trajectory.start,
        segments=(slow_wave(speed),),
        frame="sensor_in_tracker",
    )
    payload = dataclasses.replace(
        paper.payload, inertia_kgm2=np.diag([inertia_kgm2, inertia_kgm2, 0.8 * inertia_kgm2])
    )
    return dataclasses.replace(paper, trajectory=trajectory, payload=payload)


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


def sessions(scenario: Scenario, seed: int = 1) -> Sessions:
    """Sample the fit and check sessions; the floor is the error of the sensor noise
    alone on the check session (the same world without noise, subtracted), in 50 ms windows."""
    world = World(scenario, seed=seed, start_s=0.0)
    kwargs = {"ft_rate_hz": FT_RATE_HZ, "tracker_rate_hz": POSE_RATE_HZ, "robot_rate_hz": POSE_RATE_HZ}
    fit = world.sample_dataset(FIT_S[1], start_s=FIT_S[0], **kwargs)
    check = world.sample_dataset(CHECK_S[1], start_s=CHECK_S[0], **kwargs)
    quiet = dataclasses.replace(
        scenario,
        sensor=dataclasses.replace(
            scenario.sensor, noise=np.zeros(6), counts_per_force=None, counts_per_torque=None
        ),
    )
    clean = World(quiet, seed=seed, start_s=0.0).sample_dataset(
        CHECK_S[1], start_s=CHECK_S[0], **kwargs
    )
    noise = check.ft.wrench - clean.ft.wrench
    index = np.floor((check.ft.t - check.ft.t[0]) / WINDOW_S).astype(np.int64)
    counts = np.bincount(index)
    means = np.stack([np.bincount(index, noise[:, k]) for k in range(6)], axis=1)
    floor = ErrorMetric.of(means[counts > 0] / counts[counts > 0, None])
    return Sessions(fit, check, floor, world)
