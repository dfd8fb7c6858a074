"""The excitation of ``calibrate`` on the commanded virtual cell, offline: the robot follows
the swings' setpoints on the world's own clock (no sockets, no emulators), for tests and
``bench/excitation_accuracy.py``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.config import CalibrateSection
from ftbridge.estimator.calibration_plan import Excitation, plan_excitation
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.frames import exp_so3, invert, make_transform
from ftbridge.estimator.inertia_identification import identify_inertia
from ftbridge.estimator.inertial import InertiaFit
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
#: Rest before the swings start (the commanded robot stands at its start).
REST_S = 1.0
#: The executor's setpoint period (s).
COMMAND_PERIOD_S = 0.01
SIX = ([0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2])


def excite(world: World, excitation: Excitation, t0: float) -> float:
    """Command the swings from ``t0`` (world s); returns their end."""
    truth = world.truth
    A0 = world.true_flange_pose(0.0)
    X, X_inv = truth.A_F_S, invert(truth.A_F_S)
    n = math.ceil(excitation.duration_s / COMMAND_PERIOD_S) + 1
    for k in range(n):
        tau = k * COMMAND_PERIOD_S
        turn = make_transform(exp_so3(excitation.rotation_vector(tau)), np.zeros(3))
        world.command_pose(A0 @ X @ turn @ X_inv, t0 + tau)
    world.command_pose(A0, t0 + n * COMMAND_PERIOD_S)
    return t0 + n * COMMAND_PERIOD_S


def excitation_session(seed: int) -> tuple[World, Dataset]:
    """The commanded cell of one seed and its samples through the swings (F/T and tracker
    at 1000 Hz, from the rest before them to 1 s after)."""
    scenario = commanded_scenario(load_scenario("paper"), seed)
    world = World(scenario, seed, start_s=0.0)
    c = CalibrateSection()
    excitation = plan_excitation(c.limits(), c.angular_speed_deg_s, c.angular_accel_deg_s2)
    end = excite(world, excitation, REST_S)
    return world, world.sample_dataset(end_s=end + 1.0, start_s=0.0, tracker_rate_hz=1000.0)


def measure(seed: int, cog_error_m: float) -> tuple[InertiaFit, FloatArray]:
    """The fit of one seed, and its six errors against the truth."""
    world, data = excitation_session(seed)
    scenario = world.scenario
    payload = dataclasses.replace(
        world.truth.payload, cog_m=world.truth.payload.cog_m + cog_error_m
    )
    fit = identify_inertia(data, payload, None, fit_payload_errors=True)
    J = np.asarray(scenario.payload.inertia_kgm2)
    return fit, (fit.inertia_kgm2 - J)[SIX]
