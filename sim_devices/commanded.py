"""The virtual robot that follows EGM commands: the cell ``ftbridge calibrate --sim`` drives.

``ftbridge sim --commanded`` serves it; the calibration run plans its paths within the
robot's limits here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ftbridge.estimator.frames import exp_so3, make_transform
from ftbridge.sim_devices.scenario import CommandedTrajectory, Scenario

#: The arbitrary start of a simulated run: a seeded turn of up to this much from the
#: scenario's start, and an offset of up to this much.
SIM_START_TURN_DEG = 20.0
SIM_START_OFFSET_M = 0.03
#: The virtual robot's own limits (the executor's paths must stay within them).
SIM_ROBOT_SPEED_M_S = 0.5
SIM_ROBOT_ACCEL_M_S2 = 0.6
SIM_ROBOT_ANGULAR_SPEED_DEG_S = 90.0
SIM_ROBOT_ANGULAR_ACCEL_DEG_S2 = 120.0


def commanded_scenario(scenario: Scenario, seed: int) -> Scenario:
    """The scenario with a robot that follows EGM commands from a seeded arbitrary start:
    its own start turned by up to :data:`SIM_START_TURN_DEG` about a random axis and moved
    by up to :data:`SIM_START_OFFSET_M`; the world's grid is one EGM cycle."""
    rng = np.random.default_rng(seed)
    start = scenario.trajectory.start
    axis = rng.normal(size=3)
    turn = exp_so3(axis / np.linalg.norm(axis) * math.radians(rng.uniform(0, SIM_START_TURN_DEG)))
    offset = rng.uniform(-1.0, 1.0, 3) * SIM_START_OFFSET_M / math.sqrt(3.0)
    moved = make_transform(start[:3, :3] @ turn, start[:3, 3] + offset)
    # The virtual robot follows its newest target with bang-bang accelerations; setpoints
    # that arrive irregularly (a starved process) make it jerk at its limits, which the
    # payload feels as m a: limits of about twice the default path's keep that near 10 N.
    trajectory = CommandedTrajectory(
        start=moved,
        frame=scenario.trajectory.frame,
        max_speed_m_s=SIM_ROBOT_SPEED_M_S,
        max_accel_m_s2=SIM_ROBOT_ACCEL_M_S2,
        max_angular_speed_deg_s=SIM_ROBOT_ANGULAR_SPEED_DEG_S,
        max_angular_accel_deg_s2=SIM_ROBOT_ANGULAR_ACCEL_DEG_S2,
    )
    # integrate the following robot in EGM cycles (4 ms): a quarter of the work of 1 ms steps
    # for emulators that share this process with the run
    world = dataclasses.replace(scenario.world, table_rate_hz=1.0 / trajectory.cycle_s)
    return dataclasses.replace(scenario, trajectory=trajectory, world=world)
