"""The virtual cell's world model: physics, effects, noise, determinism, commanded motion, and
the paper's identification on data the world generates."""

from __future__ import annotations

import dataclasses
import math
import threading
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ftbridge.estimator.frames import (
    exp_so3,
    invert,
    log_so3,
    make_transform,
    mean_rotation,
    transform_error,
)
from ftbridge.estimator.gravity import identify_joint, tilt_angles_deg
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.sim_devices.scenario import (
    CommandedTrajectory,
    MountSpec,
    PayloadSpec,
    RobotSpec,
    Scenario,
    ScriptedTrajectory,
    WaveSegment,
    WaypointsSegment,
    WorldSettings,
    load_scenario,
)
from ftbridge.sim_devices.trajectory import CommandedMotion, ScriptedMotion
from ftbridge.sim_devices.world import MonotonicWrenchSource, TrackerStatus, World

pytestmark = pytest.mark.offline

FloatArray = np.typing.NDArray[np.float64]


@cache
def paper() -> Scenario:
    return load_scenario("paper")


@cache
def clean_paper() -> Scenario:
    """The paper's cell without noise or quantisation (the robot's model error stays)."""
    sc = paper()
    return dataclasses.replace(
        sc,
        sensor=dataclasses.replace(
            sc.sensor, noise=np.zeros(6), counts_per_force=None, counts_per_torque=None
        ),
        tracker=dataclasses.replace(
            sc.tracker, position_noise_m=0.0, position_noise_per_m=0.0, orientation_noise_deg=0.0
        ),
        robot=dataclasses.replace(sc.robot, position_noise_m=0.0, orientation_noise_deg=0.0),
    )


def dwell_midpoints(world: World) -> list[float]:
    """Grid times (whole milliseconds) in the middle of each dwell."""
    return [round((a + b) / 2, 3) for a, b in world.dwell_windows]


def rigid_cell(trajectory: ScriptedTrajectory, inertia: FloatArray) -> Scenario:
    """A noise-free cell with the sensor at the flange origin and a perfect robot."""
    sc = clean_paper()
    return dataclasses.replace(
        sc,
        robot=RobotSpec(base_in_tracker=sc.robot.base_in_tracker),
        mounts=MountSpec(flange_to_sensor=np.eye(4), tmac_to_sensor=sc.mounts.A_T_S),
        payload=PayloadSpec(
            weight_N=176.032, cog_m=np.array([0.032, 0.013, 0.043]), inertia_kgm2=inertia
        ),
        trajectory=trajectory,
    )


START = make_transform(
    np.asarray(Rotation.from_euler("xyz", [160.0, 15.0, 30.0], degrees=True).as_matrix()),
    [1.6, 0.3, 1.1],
)


# --------------------------------------------------------------------------------------------
# Physics
# --------------------------------------------------------------------------------------------


def test_static_load_is_the_payload_gravity_wrench() -> None:
    world = World(clean_paper(), seed=1, start_s=0.0)
    truth = world.truth
    for t in dwell_midpoints(world):
        R_LT_S = world.true_sensor_pose(t)[:3, :3]
        expected = gravity_wrench(truth.payload, R_LT_S)
        np.testing.assert_allclose(world.true_load_wrench(t), expected, atol=1e-9)
        assert np.linalg.norm(world.true_load_wrench(t)[:3]) == pytest.approx(176.032, abs=1e-9)
        # the sensor reads the load plus its zero offsets (t is a grid time: no interpolation)
        measured, saturated = world.measured_wrench(t)
        offsets = np.concatenate([truth.payload.F0_N, truth.payload.M0_Nm])
        np.testing.assert_allclose(measured, expected + offsets, atol=1e-9)
        assert not saturated


def test_a_steady_spin_adds_the_centrifugal_force_and_the_gyroscopic_torque() -> None:
    rate = math.radians(90.0)
    spin = WaveSegment(duration_s=6.0, ramp_s=1.0, rotation_rate_deg_s=np.array([90.0, 0, 0]))
    inertia = np.array([[0.30, 0.02, -0.03], [0.02, 0.28, 0.05], [-0.03, 0.05, 0.22]])
    world = World(rigid_cell(ScriptedTrajectory(START, (spin,)), inertia), start_s=0.0)
    m, c = world.truth.mass_kg, np.array([0.032, 0.013, 0.043])
    for t in (2.0, 3.1, 4.25):  # within the steady part, between the ramps
        F_G = gravity_wrench(world.truth.payload, world.true_sensor_pose(t)[:3, :3])[:3]
        # w = (0, 0, r) in the sensor: w x (w x c) = -r^2 (cx, cy, 0), so F = m (g - a_c) gains
        # m r^2 (cx, cy, 0); w x (I w) = r^2 (-Iyz, Ixz, 0) is taken off the torque.
        F = F_G + m * rate**2 * np.array([c[0], c[1], 0.0])
        M = np.cross(c, F) - rate**2 * np.array([-inertia[1, 2], inertia[0, 2], 0.0])
        np.testing.assert_allclose(world.true_load_wrench(t), np.concatenate([F, M]), atol=1e-9)
    assert m * rate**2 * math.hypot(c[0], c[1]) > 1.0  # the effect is well above the tolerance
    # The truth split by cause: gravity is the paper's model at the pose, the spin is
    # inertial, nothing is external, and the parts add up to the load.
    times = [2.0, 3.1, 4.25]
    parts = world.load_truth(times)
    for i, ti in enumerate(times):
        R = world.true_sensor_pose(ti)[:3, :3]
        np.testing.assert_allclose(
            parts.gravity[i], gravity_wrench(world.truth.payload, R), atol=1e-9
        )
        total = parts.gravity[i] + parts.inertial[i] + parts.external[i]
        np.testing.assert_allclose(total, world.true_load_wrench(ti), atol=1e-9)
    np.testing.assert_allclose(parts.external, 0.0, atol=1e-12)
    np.testing.assert_allclose(parts.angular_speed_rad_s, rate, rtol=1e-9)
    assert np.all(np.linalg.norm(parts.inertial[:, :3], axis=1) > 1.0)


def test_a_translational_sinusoid_loads_the_sensor_with_minus_m_a() -> None:
    amplitude, frequency = 0.08, 0.5
    wave = WaveSegment(
        duration_s=8.0,
        ramp_s=1.0,
        translation_amplitude_m=np.array([amplitude, 0.0, 0.0]),
        translation_frequency_hz=np.array([frequency, 0.0, 0.0]),
    )
    world = World(rigid_cell(ScriptedTrajectory(START, (wave,)), np.zeros((3, 3))), start_s=0.0)
    omega = 2 * math.pi * frequency
    for t in (1.6, 3.3, 5.0):
        a_B = np.array([-amplitude * omega**2 * math.sin(omega * t), 0.0, 0.0])
        R_B_S = START[:3, :3]  # pure translation: the orientation stays the start's
        F_G = gravity_wrench(world.truth.payload, world.true_sensor_pose(t)[:3, :3])[:3]
        F = F_G - world.truth.mass_kg * (R_B_S.T @ a_B)
        np.testing.assert_allclose(world.true_load_wrench(t)[:3], F, atol=1e-9)


def test_trajectory_rates_are_the_derivatives_of_the_poses() -> None:
    wave = WaveSegment(
        duration_s=10.0,
        ramp_s=1.5,
        rotation_rate_deg_s=np.array([20.0, 5.0, -7.0]),
        rotation_amplitude_deg=np.array([10.0, 30.0, 20.0]),
        rotation_frequency_hz=np.array([0.3, 0.2, 0.15]),
        rotation_phase_deg=np.array([10.0, 20.0, 30.0]),
        translation_amplitude_m=np.array([0.1, 0.05, 0.02]),
        translation_frequency_hz=np.array([0.2, 0.3, 0.5]),
    )
    target = make_transform(
        np.asarray(Rotation.from_euler("xyz", [100.0, -30.0, 60.0], degrees=True).as_matrix()),
        [1.2, 0.5, 0.8],
    )
    motion = ScriptedMotion(START, [wave, WaypointsSegment((target,), 1.0, 2.0)], lambda A: A)
    # off the segment boundaries, where the jerk jumps and central differences lose order
    t = np.linspace(0.0, 13.0, 1301)[1:-1] + 0.00371
    h = 1e-5
    k, kp, km = motion.state(t), motion.state(t + h), motion.state(t - h)
    np.testing.assert_allclose((kp.p - km.p) / (2 * h), k.v, atol=1e-8)
    np.testing.assert_allclose((kp.p - 2 * k.p + km.p) / h**2, k.a, atol=1e-4)
    # R' R^T = S(w)
    W = (kp.R - km.R) / (2 * h) @ np.swapaxes(k.R, 1, 2)
    np.testing.assert_allclose(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], 1), k.w, atol=1e-8)
    np.testing.assert_allclose((kp.w - km.w) / (2 * h), k.alpha, atol=1e-7)
    assert np.abs(k.alpha).max() > 1.0  # the motion is not trivial
    # starts and ends at rest, lands on the waypoint
    end = motion.state(np.array([0.0, 10.0, 13.0]))
    np.testing.assert_array_equal(end.v, 0.0)
    np.testing.assert_array_equal(end.w, 0.0)
    assert transform_error(end.poses()[2], target)[0] < 1e-12


def test_the_robot_model_error_repeats_for_a_repeated_pose() -> None:
    world = World(clean_paper(), seed=4, start_s=0.0)
    first, back = dwell_midpoints(world)[0], dwell_midpoints(world)[-1]  # both at Z down
    np.testing.assert_allclose(
        world.robot_measurement(first), world.robot_measurement(back), atol=1e-12
    )
    np.testing.assert_allclose(
        world.true_flange_pose(first), world.true_flange_pose(back), atol=1e-12
    )
    errors = []
    for t in dwell_midpoints(world):
        angle, distance = transform_error(world.robot_measurement(t), world.true_flange_pose(t))
        errors.append((float(angle), float(distance)))
    distances = np.array([d for _, d in errors])
    angles = np.degrees([a for a, _ in errors])
    assert 1e-5 < np.median(distances) < 3e-4  # the scale is 5e-5 m per component
    assert 5e-4 < np.median(angles) < 0.03  # ... and 0.005 deg
    assert np.ptp(distances) > 1e-5  # it depends on the pose


# --------------------------------------------------------------------------------------------
# Effects
# --------------------------------------------------------------------------------------------

PROBE_TIMES = np.array([1.0, 3.5, 12.25, 40.2, 61.0, 75.1, 97.5, 112.0, 113.0])

EFFECT_FOOTPRINT = {
    "time_offset": {"tracker", "robot"},
    "bias_drift": {"wrench"},
    "sensor_gain": {"wrench"},
    "gravity_tilt": {"wrench"},
    "creep": {"wrench"},
    "cable": {"wrench"},
    "dropouts": {"streaming"},
    "contact": {"wrench"},
}


def outputs(world: World) -> dict[str, FloatArray]:
    ts = PROBE_TIMES.tolist()
    tracker = [world.tracker_measurement(t)[0] for t in ts]
    return {
        "wrench": world.measured_wrench_many(PROBE_TIMES)[0],
        "tracker": np.array([A if A is not None else np.full((4, 4), np.nan) for A in tracker]),
        "robot": np.array([world.robot_measurement(t) for t in ts]),
        "temperature": np.array([world.temperature_c(t) for t in ts]),
        "streaming": np.array([world.sensor_streaming(t) for t in ts], dtype=np.float64),
    }


@cache
def outputs_without_effects() -> dict[str, FloatArray]:
    return outputs(World(paper(), seed=2, start_s=0.0))


@pytest.mark.parametrize("name", sorted(EFFECT_FOOTPRINT))
def test_each_effect_changes_exactly_what_it_should(name: str) -> None:
    base = outputs_without_effects()
    changed = outputs(World(paper().with_effect(name), seed=2, start_s=0.0))
    differs = {key for key in base if not np.array_equal(base[key], changed[key], equal_nan=True)}
    assert differs == EFFECT_FOOTPRINT[name]


def test_time_offset_reports_the_pose_of_an_earlier_time() -> None:
    scenario = clean_paper().with_effect("time_offset", tracker_s=0.008, robot_s=0.012)
    late, prompt = World(scenario, start_s=0.0), World(clean_paper(), start_s=0.0)
    for t in (21.0, 120.5, 133.3):  # moving: the offset matters
        A_LT_T, status = late.tracker_measurement(t)
        assert status is TrackerStatus.OK
        assert A_LT_T is not None
        truth = prompt.true_sensor_pose(t - 0.008) @ invert(prompt.truth.A_T_S)
        np.testing.assert_allclose(A_LT_T, truth, atol=1e-12)
        np.testing.assert_allclose(
            late.robot_measurement(t), prompt.robot_measurement(t - 0.012), atol=1e-12
        )
        assert transform_error(late.robot_measurement(t), prompt.robot_measurement(t))[1] > 1e-5


def test_bias_drift_follows_the_temperature_and_time() -> None:
    per_K = np.array([0.05, -0.04, 0.08, 0.004, -0.003, 0.002])
    per_s = np.array([1e-3, 0.0, -2e-3, 0.0, 1e-4, 0.0])
    drifting = World(clean_paper().with_effect("bias_drift", per_K=per_K, per_s=per_s))
    steady = World(clean_paper())
    profile = clean_paper().sensor.temperature
    assert drifting.temperature_c(0.0) == profile.start_c
    # T(t) = end + (start - end) exp(-t / tau)
    expected_T = profile.end_c + (profile.start_c - profile.end_c) * math.exp(-1.0)
    assert drifting.temperature_c(profile.tau_s) == pytest.approx(expected_T, abs=1e-12)
    for t in (0.0, 30.0, 100.0, 153.0):
        delta = drifting.measured_wrench(t)[0] - steady.measured_wrench(t)[0]
        expected = per_K * (drifting.temperature_c(t) - profile.start_c) + per_s * t
        np.testing.assert_allclose(delta, expected, atol=1e-10)


def test_sensor_gain_multiplies_the_load_not_the_offsets() -> None:
    C = np.eye(6) + 0.01 * np.random.default_rng(5).normal(size=(6, 6))
    gained, plain = World(clean_paper().with_effect("sensor_gain", matrix=C)), World(clean_paper())
    offsets = clean_paper().sensor.offsets
    for t in (4.0, 50.3, 140.0):
        np.testing.assert_allclose(
            gained.measured_wrench(t)[0] - offsets,
            C @ (plain.measured_wrench(t)[0] - offsets),
            atol=1e-9,
        )


def test_gravity_tilt_moves_gravity_off_the_trackers_vertical() -> None:
    deg = np.array([0.3, -0.2])
    world = World(clean_paper().with_effect("gravity_tilt", deg=deg), start_s=0.0)
    np.testing.assert_allclose(tilt_angles_deg(world.truth.gravity_in_tracker), deg, atol=1e-12)
    p = world.truth.payload
    tilted = PayloadParams(p.weight_N, p.cog_m, gravity_dir=world.truth.gravity_in_tracker)
    level = PayloadParams(p.weight_N, p.cog_m)
    for t in dwell_midpoints(world)[:6]:
        R = world.true_sensor_pose(t)[:3, :3]
        np.testing.assert_allclose(world.true_load_wrench(t), gravity_wrench(tilted, R), atol=1e-9)
        assert np.abs(gravity_wrench(level, R) - gravity_wrench(tilted, R)).max() > 0.2


def test_creep_settles_exponentially_after_a_move() -> None:
    tau, fraction = 0.5, 0.02
    creeping = World(clean_paper().with_effect("creep", tau_s=tau, fraction=fraction))
    plain = World(clean_paper())
    start, _ = creeping.dwell_windows[3]  # a dwell after a move: the load is now constant
    t1, t2 = start + 0.2, start + 1.7
    d1 = creeping.measured_wrench(t1)[0] - plain.measured_wrench(t1)[0]
    d2 = creeping.measured_wrench(t2)[0] - plain.measured_wrench(t2)[0]
    assert np.abs(d1).max() > 0.05  # visible right after the move ...
    np.testing.assert_allclose(d2, d1 * math.exp(-(t2 - t1) / tau), atol=1e-9)  # ... and decays
    long_after = 160.0 + 40 * tau
    np.testing.assert_allclose(
        creeping.measured_wrench(long_after)[0], plain.measured_wrench(long_after)[0], atol=1e-9
    )


def test_the_cable_wrench_is_quadratic_in_the_orientation() -> None:
    cable = np.array([0.8, -0.5, 0.3, 0.05, 0.04, -0.02])
    with_cable = World(clean_paper().with_effect("cable", wrench=cable), start_s=0.0)
    plain = World(clean_paper(), start_s=0.0)
    for t in (*dwell_midpoints(plain)[:5], 125.0):
        R_LT_S = plain.true_sensor_pose(t)[:3, :3]
        d = R_LT_S.T @ np.array([0.0, 0.0, -1.0])
        np.testing.assert_allclose(
            with_cable.true_load_wrench(t) - plain.true_load_wrench(t),
            cable * (d[0] ** 2 - d[1] ** 2),
            atol=1e-12,
        )


def test_dropouts_stop_the_force_stream_only() -> None:
    scenario = clean_paper().with_effect("dropouts", intervals=((40.0, 40.5), (75.0, 75.2)))
    world = World(scenario, start_s=0.0)
    assert world.sensor_streaming(39.99)
    assert world.sensor_streaming(40.5)
    assert not world.sensor_streaming(40.0)
    assert not world.sensor_streaming(75.1)
    data = world.sample_dataset(80.0, start_s=35.0)
    ft_t, tracker_t = data.ft.t, data.tracker.t if data.tracker is not None else np.array([])
    assert not np.any((ft_t >= 40.0) & (ft_t < 40.5))
    assert np.count_nonzero((ft_t >= 40.5) & (ft_t < 41.0)) == 500
    assert np.count_nonzero((tracker_t >= 40.0) & (tracker_t < 40.5)) == 125


def test_the_contact_is_a_known_external_wrench_in_its_window() -> None:
    push = np.array([5.0, 0.0, -25.0, 0.1, 0.0, 0.0])
    scenario = clean_paper().with_effect(
        "contact", start_s=110.0, end_s=114.0, ramp_s=0.2, wrench=push
    )
    pushed, free = World(scenario), World(clean_paper())
    np.testing.assert_array_equal(pushed.true_external_wrench(109.9), np.zeros(6))
    np.testing.assert_allclose(pushed.true_external_wrench(110.1), 0.5 * push, atol=1e-12)
    np.testing.assert_array_equal(pushed.true_external_wrench(112.0), push)
    np.testing.assert_array_equal(free.true_external_wrench(112.0), np.zeros(6))
    for t in (109.0, 110.1, 112.0, 113.95, 115.0):
        delta = pushed.measured_wrench(t)[0] - free.measured_wrench(t)[0]
        np.testing.assert_allclose(delta, pushed.true_external_wrench(t), atol=1e-9)


# --------------------------------------------------------------------------------------------
# The sensor and tracker models
# --------------------------------------------------------------------------------------------


def test_sensor_noise_is_white_with_the_given_sigma() -> None:
    world = World(paper(), seed=7, start_s=0.0)
    start, _ = world.dwell_windows[5]
    t = start + 0.2 + np.arange(14000) / paper().sensor.rate_hz  # 2 s at the sensor's rate
    w, _ = world.measured_wrench_many(t)
    clean, _ = World(clean_paper(), seed=7).measured_wrench_many(t)
    residual = w - clean
    np.testing.assert_allclose(residual.std(axis=0), paper().sensor.noise, rtol=0.03)
    assert np.abs(residual.mean(axis=0)).max() < 0.02
    lag1 = [np.corrcoef(residual[1:, c], residual[:-1, c])[0, 1] for c in range(6)]
    assert np.abs(lag1).max() < 0.05
    # counts: multiples of 1 / cpf and 1 / cpt
    forces, torques = w[:, :3] * 32.0, w[:, 3:] * 256.0
    np.testing.assert_array_equal(forces, np.round(forces))
    np.testing.assert_array_equal(torques, np.round(torques))


def test_tracker_position_noise_grows_with_distance() -> None:
    world, clean = World(paper(), seed=8, start_s=0.0), World(clean_paper(), seed=8)
    start, _ = world.dwell_windows[2]
    ts = (start + 0.1 + np.arange(3000) / 1000.0).tolist()
    measured = np.array([world.tracker_measurement(t)[0] for t in ts])
    truth = np.array([clean.tracker_measurement(t)[0] for t in ts])
    distance = float(np.linalg.norm(truth[0][:3, 3]))
    sigma = 10e-6 + 5e-6 * distance
    np.testing.assert_allclose((measured - truth)[:, :3, 3].std(axis=0), sigma, rtol=0.08)
    angles = [log_so3(m[:3, :3] @ t[:3, :3].T) for m, t in zip(measured, truth, strict=True)]
    np.testing.assert_allclose(np.std(angles, axis=0), math.radians(0.002), rtol=0.08)


def test_saturation_clips_and_flags() -> None:
    scenario = paper().with_effect(
        "contact",
        start_s=110.0,
        end_s=114.0,
        ramp_s=0.0,
        wrench=np.array([0.0, 0.0, 5000.0, 0.0, 0.0, 0.0]),
    )
    world = World(scenario, start_s=0.0)
    wrench, saturated = world.measured_wrench(112.0)
    assert saturated
    assert wrench[2] == 2500.0
    assert not world.measured_wrench(109.0)[1]
    _, flags = world.measured_wrench_many(np.array([109.0, 112.0, 115.0]))
    assert flags.tolist() == [False, True, False]


def test_tracker_reports_beam_breaks_and_lost_leds() -> None:
    sc = clean_paper()
    tracker = dataclasses.replace(
        sc.tracker, beam_breaks=((10.0, 11.0),), not_enough_leds=((20.0, 21.0),)
    )
    world = World(dataclasses.replace(sc, tracker=tracker), start_s=0.0)
    assert world.tracker_measurement(10.5) == (None, TrackerStatus.BEAM_BROKEN)
    assert world.tracker_measurement(20.5) == (None, TrackerStatus.NOT_ENOUGH_LEDS)
    pose, status = world.tracker_measurement(11.0)
    assert status is TrackerStatus.OK
    assert pose is not None
    data = world.sample_dataset(25.0, robot_rate_hz=None)
    assert data.tracker is not None
    assert data.robot is None
    t = data.tracker.t
    assert not np.any((t >= 10.0) & (t < 11.0))
    assert not np.any((t >= 20.0) & (t < 21.0))
    assert len(t) == 25 * 250 - 2 * 250


# --------------------------------------------------------------------------------------------
# Determinism and the batch paths
# --------------------------------------------------------------------------------------------


def test_answers_do_not_depend_on_call_order_or_thread() -> None:
    times = np.random.default_rng(9).uniform(0.0, 40.0, 300)

    def ask(world: World, t: float) -> tuple[FloatArray, FloatArray | None, FloatArray]:
        return (
            world.measured_wrench(t)[0],
            world.tracker_measurement(t)[0],
            world.robot_measurement(t),
        )

    forward = World(paper(), seed=3)
    expected = {float(t): ask(forward, float(t)) for t in np.sort(times)}
    shuffled = World(paper(), seed=3)
    got: dict[float, tuple[FloatArray, FloatArray | None, FloatArray]] = {}

    def worker(chunk: FloatArray) -> None:
        for t in chunk.tolist():
            got[t] = ask(shuffled, t)

    threads = [threading.Thread(target=worker, args=(part,)) for part in np.array_split(times, 4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for t, (w, tracker, robot) in expected.items():
        np.testing.assert_array_equal(got[t][0], w)
        np.testing.assert_array_equal(got[t][1], tracker)
        np.testing.assert_array_equal(got[t][2], robot)
    other_seed = World(paper(), seed=4)
    assert not np.array_equal(other_seed.measured_wrench(50.0)[0], forward.measured_wrench(50.0)[0])


def test_batch_and_dataset_values_equal_the_single_sample_ones() -> None:
    world = World(paper(), seed=5, start_s=0.0)
    t = np.sort(np.random.default_rng(1).uniform(-0.5, 30.0, 500))
    batch, flags = world.measured_wrench_many(t)
    single = np.array([world.measured_wrench(x)[0] for x in t.tolist()])
    np.testing.assert_array_equal(batch, single)
    assert not flags.any()
    data = world.sample_dataset(12.0, start_s=2.0, ft_rate_hz=500.0, tracker_rate_hz=100.0)
    assert data.ft.t[0] == 2.0
    assert len(data.ft) == 5000
    assert data.ft.temp_c is not None
    np.testing.assert_array_equal(data.ft.wrench[123], world.measured_wrench(data.ft.t[123])[0])
    assert data.tracker is not None
    assert data.robot is not None
    tracker = data.tracker.transforms()
    robot = data.robot.transforms()
    for i in (0, 77, 999):
        A, _ = world.tracker_measurement(float(data.tracker.t[i]))
        assert A is not None
        np.testing.assert_allclose(tracker[i], A, atol=1e-12)
        np.testing.assert_allclose(
            robot[i], world.robot_measurement(float(data.robot.t[i])), atol=1e-12
        )
    assert data.meta.tmac_to_sensor is not None
    np.testing.assert_allclose(data.meta.tmac_to_sensor, world.truth.A_T_S, atol=1e-15)
    assert data.meta.flange_to_sensor is None


def test_queries_older_than_the_history_raise() -> None:
    world = World(dataclasses.replace(paper(), world=WorldSettings(history_s=5.0)), start_s=0.0)
    world.measured_wrench(30.0)
    with pytest.raises(ValueError, match="older than the history"):
        world.measured_wrench(1.0)
    with pytest.raises(ValueError, match="older than the history"):
        world.measured_wrench_many(np.array([1.0, 30.0]))
    world.measured_wrench(26.0)  # within the history


def test_the_monotonic_wrench_source_shifts_by_the_worlds_start() -> None:
    world = World(paper(), seed=6, start_s=1000.0)
    source = MonotonicWrenchSource(world)
    w, saturated = source.wrench_at(1012.5)
    np.testing.assert_array_equal(w, world.measured_wrench(12.5)[0])
    assert not saturated
    assert world.to_world_time(1012.5) == 12.5


# --------------------------------------------------------------------------------------------
# Commanded motion (EGM)
# --------------------------------------------------------------------------------------------


def commanded_cell() -> Scenario:
    sc = clean_paper()
    start = invert(sc.robot.base_in_tracker) @ sc.trajectory.start @ invert(sc.mounts.A_F_S)
    spec = CommandedTrajectory(
        start=start,
        max_speed_m_s=0.5,
        max_accel_m_s2=2.0,
        max_angular_speed_deg_s=60.0,
        max_angular_accel_deg_s2=240.0,
    )
    return dataclasses.replace(sc, trajectory=spec)


def test_following_respects_the_limits_and_converges() -> None:
    spec = commanded_cell().trajectory
    assert isinstance(spec, CommandedTrajectory)
    motion = CommandedMotion(spec.start, spec, step_s=0.001, history_s=60.0)
    target = spec.start.copy()
    target[:3, :3] = exp_so3(np.radians([40.0, -60.0, 80.0])) @ spec.start[:3, :3]
    target[:3, 3] += [0.4, -0.3, 0.25]
    motion.command(target, 0.1)
    t = np.arange(0.0, 4.0, 0.0005)
    k = motion.state(t)
    assert np.linalg.norm(k.v, axis=1).max() <= 0.5 * (1 + 1e-12)
    assert np.linalg.norm(k.a, axis=1).max() <= 2.0 * (1 + 1e-12)
    assert np.degrees(np.linalg.norm(k.w, axis=1)).max() <= 60.0 * (1 + 1e-12)
    assert np.degrees(np.linalg.norm(k.alpha, axis=1)).max() <= 240.0 * (1 + 1e-12)
    assert np.linalg.norm(k.v, axis=1).max() > 0.49  # the limits are reached, not undercut
    np.testing.assert_array_equal(k.p[t < 0.1], np.broadcast_to(spec.start[:3, 3], (200, 3)))
    rot, pos = transform_error(k.poses()[-1], target)
    assert rot < 1e-9
    assert pos < 1e-9
    # the path: 0.56 m at 0.5 m/s, with 0.0625 m to speed up and as much to slow down: 1.37 s
    arrived = t[np.argmax(transform_error(k.poses(), target)[1] < 1e-6)]
    assert 1.3 < arrived - 0.1 < 1.7


def test_the_world_follows_commands_and_never_changes_its_past() -> None:
    world = World(commanded_cell(), start_s=0.0)
    A0 = world.robot_measurement(0.0)
    target = A0.copy()
    target[:3, 3] += [0.2, -0.1, 0.05]
    before = world.measured_wrench(1.0)[0]  # evaluates (commits) the motion through 1 s
    world.command_pose(target, 0.5)  # late: it takes effect after what was evaluated
    np.testing.assert_array_equal(world.measured_wrench(1.0)[0], before)
    np.testing.assert_allclose(world.robot_measurement(1.0), A0, atol=1e-15)
    assert transform_error(world.robot_measurement(1.2), A0)[1] > 1e-3  # moving
    np.testing.assert_allclose(world.robot_measurement(3.0), target, atol=1e-9)
    # moving loads the sensor through the accelerations; at rest again it is gravity only
    inertial = world.true_load_wrench(1.05) - gravity_wrench(
        world.truth.payload, world.true_sensor_pose(1.05)[:3, :3]
    )
    assert 1.0 < np.linalg.norm(inertial[:3]) <= world.truth.mass_kg * 2.0 * (1 + 1e-9)
    rest = gravity_wrench(world.truth.payload, world.true_sensor_pose(3.0)[:3, :3])
    np.testing.assert_allclose(world.true_load_wrench(3.0), rest, atol=1e-9)


def test_a_scripted_world_refuses_commands() -> None:
    with pytest.raises(ValueError, match="kind = 'commanded'"):
        World(paper()).command_pose(np.eye(4), 0.0)


# --------------------------------------------------------------------------------------------
# The paper's identification on the world's data
# --------------------------------------------------------------------------------------------


def test_the_paper_scenario_identifies_its_payload() -> None:
    world = World(paper(), seed=11, start_s=0.0)
    last_dwell = world.dwell_windows[-1][1]
    data = world.sample_dataset(
        last_dwell, ft_rate_hz=1000.0, tracker_rate_hz=250.0, robot_rate_hz=None
    )
    assert data.tracker is not None
    assert data.meta.tmac_to_sensor is not None
    A_LT_S = data.tracker.transforms() @ data.meta.tmac_to_sensor
    wrenches, rotations = [], []
    for start, end in world.dwell_windows:
        in_ft = (data.ft.t >= start + 0.5) & (data.ft.t < end - 0.5)
        in_tracker = (data.tracker.t >= start + 0.5) & (data.tracker.t < end - 0.5)
        wrenches.append(data.ft.wrench[in_ft].mean(axis=0))
        rotations.append(mean_rotation(A_LT_S[in_tracker, :3, :3]))
    fit = identify_joint(np.array(wrenches), np.array(rotations))
    truth = world.truth.payload
    assert abs(fit.payload.weight_N - truth.weight_N) < 0.05
    assert np.linalg.norm(fit.payload.cog_m - truth.cog_m) < 0.3e-3
    np.testing.assert_allclose(fit.payload.F0_N, truth.F0_N, atol=0.05)
    np.testing.assert_allclose(fit.payload.M0_Nm, truth.M0_Nm, atol=0.01)


def test_tracker_records_at_many_stamps_are_the_records_at_each() -> None:
    sc = clean_paper()
    tracker = dataclasses.replace(
        sc.tracker, beam_breaks=((10.0, 10.01),), not_enough_leds=((10.02, 10.03),)
    )
    world = World(dataclasses.replace(paper(), tracker=tracker), start_s=0.0)
    stamps = [9.995 + 0.001 * k for k in range(40)]
    batch = world.tracker_measurements(stamps)
    one_by_one = [world.tracker_measurement(t) for t in stamps]
    assert [s for _, s in batch] == [s for _, s in one_by_one]
    assert {s for _, s in batch} == set(TrackerStatus)
    for (A, _), (B, _) in zip(batch, one_by_one, strict=True):
        assert (A is None) == (B is None)
        if A is not None and B is not None:
            np.testing.assert_allclose(A, B, rtol=0, atol=1e-12)


def test_a_commanded_world_tells_only_the_first_of_several_tracker_stamps() -> None:
    world = World(commanded_cell(), start_s=0.0)
    assert len(world.tracker_measurements([1.0, 1.001, 1.002])) == 1
