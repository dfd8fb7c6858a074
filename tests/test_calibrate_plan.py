"""Calibration planning: pose sets within the limits, conditioning, and predicted standard
errors checked against the errors observed over 20 seeds.

The 20-seed check runs the planning and solve maths on dwell data simulated by the virtual
cell's world model driven offline (the robot follows the planned targets on the world's own
clock; no sockets, no emulators), because 20 live runs of about two minutes each are too
slow for a test. The live end-to-end runs are in ``test_calibrate.py``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from excitation_case import SIX, excitation_session, measure

from ftbridge.daemon.calibrate.command import excitation_inertia, plan_noise
from ftbridge.daemon.config import CalibrateSection, parse_config
from ftbridge.errors import ConfigError, EstimationError
from ftbridge.estimator.calibration_plan import (
    PlanLimits,
    PlanMode,
    Prior,
    flange_targets,
    move_duration_s,
    plan_calibration,
    plan_excitation,
    predict_global_model_std,
    predict_payload_std,
)
from ftbridge.estimator.calibration_solve import CalibrationSolution, solve_run
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.frames import (
    exp_so3,
    log_so3,
    make_transform,
    pose_from_xyz_quat,
    random_rotation,
)
from ftbridge.estimator.gravity import identify_joint
from ftbridge.estimator.inertia_identification import lost_fraction
from ftbridge.estimator.payload import gravity_wrench
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

PAPER = load_scenario("paper")


def _prior(world: World) -> Prior:
    t = world.truth
    return Prior(t.A_F_S, t.A_LT_B, t.A_T_S, t.payload, t.gravity_in_tracker)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_plan_keeps_within_its_limits(seed: int) -> None:
    world = World(commanded_scenario(PAPER, seed), seed, start_s=0.0)
    limits = PlanLimits(max_tilt_deg=40.0, max_tool_rotation_deg=60.0, max_translation_m=0.03)
    prior = _prior(world)
    S0 = world.true_sensor_pose(0.0)
    plan = plan_calibration("all", world.true_flange_pose(0.0), S0, prior, limits, seed=seed)
    labels = [p.label for p in plan.poses]
    assert labels[-2:] == ["zero", "flip"]
    assert len([label for label in labels if label.startswith("tilt")]) == limits.tilted_poses
    A_LT_S = prior.A_LT_B @ plan.A_B_F @ prior.A_F_S
    z = A_LT_S[:, :3, 2]
    u = prior.gravity_dir
    zero = A_LT_S[labels.index("zero")]
    for label, zi, A in zip(labels, z, A_LT_S, strict=True):
        tilt = math.degrees(math.acos(np.clip(zi @ u, -1, 1)))
        if label == "flip":
            assert tilt == pytest.approx(180.0, abs=1e-6)  # Z up
        else:
            assert tilt <= limits.max_tilt_deg + 1e-9
            # the turn about the tool axis, after undoing the tilt
            R_rel = zero[:3, :3].T @ A[:3, :3]
            tool = math.degrees(math.atan2(R_rel[1, 0] - R_rel[0, 1], R_rel[0, 0] + R_rel[1, 1]))
            assert abs(tool) <= limits.max_tool_rotation_deg + 2.0  # tilt couples a little
        assert np.linalg.norm(A[:3, 3] - S0[:3, 3]) <= limits.max_translation_m + 1e-9
    assert zero[:3, 2] @ u == pytest.approx(1.0, abs=1e-12)  # levelled: Z along gravity
    assert plan.axis_spread > 0.2
    assert plan.gravity_spread > 0.02


def test_a_workspace_that_holds_no_pose_set_is_refused_with_advice() -> None:
    world = World(commanded_scenario(PAPER, 0), 0, start_s=0.0)
    p = world.true_flange_pose(0.0)[:3, 3]
    limits = PlanLimits(workspace_min_m=tuple(p - 0.001), workspace_max_m=tuple(p + 0.001))
    with pytest.raises(EstimationError, match="workspace"):
        plan_calibration(
            "all", world.true_flange_pose(0.0), world.true_sensor_pose(0.0), _prior(world), limits
        )


def test_poses_about_one_axis_only_are_unobservable() -> None:
    world = World(commanded_scenario(PAPER, 0), 0, start_s=0.0)
    A0 = world.true_flange_pose(0.0)
    poses = np.stack(
        [
            make_transform(A0[:3, :3] @ exp_so3(np.array([0, 0, a])), A0[:3, 3])
            for a in (0, 0.3, 0.6)
        ]
    )
    with pytest.raises(EstimationError, match="unobservable"):
        predict_global_model_std(poses, _prior(world), plan_noise(CalibrateSection()).poses)
    R = (poses @ world.truth.A_F_S)[:, :3, :3]
    with pytest.raises(EstimationError, match="unobservable"):  # gravity about one axis too
        predict_payload_std(R, world.truth.payload, plan_noise(CalibrateSection()))


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("max_tilt_deg = 120.0", "max_tilt_deg"),
        ("max_translation_m = -0.1", "max_translation_m"),
        ("tilted_poses = 3", "tilted_poses"),
        ("speed_m_s = 0.0", "speed_m_s"),
        ("contact_force_N = -5.0", "contact_force_N"),
        ("robot_position_std_mm = -1.0", "robot_position_std_mm"),
        ("workspace_min_m = [0.0, 0.0]", "calibrate.workspace_min_m"),
        ("allow_motion = 'yes'", "calibrate.allow_motion"),
        ("max_tilt = 30.0", "calibrate.max_tilt"),
    ],
)
def test_every_invalid_calibrate_value_is_named_by_key(text: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        parse_config(f"[calibrate]\n{text}\n")


def test_motion_is_off_unless_the_configuration_allows_it() -> None:
    assert parse_config("").calibrate.allow_motion is False


def _mean_pose(t: np.ndarray, xyz: np.ndarray, q: np.ndarray, lo: float, hi: float) -> np.ndarray:
    m = (t >= lo) & (t < hi)
    A = pose_from_xyz_quat(xyz[m], q[m])
    R0 = A[0, :3, :3]
    return make_transform(
        R0 @ exp_so3(np.mean(log_so3(R0.T @ A[:, :3, :3]), axis=0)), A[:, :3, 3].mean(0)
    )


def _offline_run(
    seed: int, section: CalibrateSection
) -> tuple[dict[str, float], dict[str, float], float]:
    """One ``all`` run on the world model, offline: predicted and observed error norms, and
    the scheduled motion time (s)."""
    world = World(commanded_scenario(PAPER, seed), seed, start_s=0.0)  # 4 ms world steps
    truth = world.truth
    prior = _prior(world)
    S0 = world.true_sensor_pose(0.0)
    noise = plan_noise(section)
    plan = plan_calibration(
        "all", world.robot_measurement(0.0), S0, prior, section.limits(), noise=noise, seed=seed
    )
    # the robot follows each target; a dwell starts after the move and the settling time
    t, current = 0.5, world.robot_measurement(0.0)
    windows = []
    targets = flange_targets(plan.poses, S0[:3, 3], prior)
    for target in targets:
        world.command_pose(target, t)
        move = move_duration_s(
            current,
            target,
            speed_m_s=section.speed_m_s,
            accel_m_s2=section.accel_m_s2,
            angular_speed_deg_s=section.angular_speed_deg_s,
            angular_accel_deg_s2=section.angular_accel_deg_s2,
        )
        start = t + move + section.settle_window_s
        windows.append((start, start + section.dwell_s))
        t, current = start + section.dwell_s, target
    ds = world.sample_dataset(t, ft_rate_hz=section.ft_rate_hz, tracker_rate_hz=250.0)
    assert ds.tracker is not None
    assert ds.robot is not None
    wrench = np.stack(
        [ds.ft.wrench[(ds.ft.t >= lo) & (ds.ft.t < hi)].mean(0) for lo, hi in windows]
    )
    A_LT_T = np.stack(
        [_mean_pose(ds.tracker.t, ds.tracker.xyz, ds.tracker.q_wxyz, *w) for w in windows]
    )
    A_B_F = np.stack([_mean_pose(ds.robot.t, ds.robot.xyz, ds.robot.q_wxyz, *w) for w in windows])
    solution = solve_run("all", A_B_F, A_LT_T, wrench, truth.A_T_S)
    assert solution.global_model is not None
    assert solution.payload is not None
    gm = predict_global_model_std(plan.A_B_F, prior, noise.averaged_pose_noise())["covariance"]
    pl = predict_payload_std(np.stack([p.R_LT_S for p in plan.poses]), truth.payload, noise)[
        "covariance"
    ]
    u = truth.payload.gravity_dir
    predicted = {
        "A_F_S_rotation": float(np.sqrt(np.trace(gm[0:3, 0:3]))),
        "A_F_S_translation": float(np.sqrt(np.trace(gm[3:6, 3:6]))),
        "A_LT_B_rotation": float(np.sqrt(np.trace(gm[6:9, 6:9]))),
        "A_LT_B_translation": float(np.sqrt(np.trace(gm[9:12, 9:12]))),
        "weight": float(np.sqrt(u @ pl[0:3, 0:3] @ u)),
        "cog": float(np.sqrt(np.trace(pl[6:9, 6:9]))),
    }
    X, Y = solution.global_model.A_F_S, solution.global_model.A_LT_B
    observed = {
        "A_F_S_rotation": float(np.linalg.norm(log_so3(X[:3, :3] @ truth.A_F_S[:3, :3].T))),
        "A_F_S_translation": float(np.linalg.norm(X[:3, 3] - truth.A_F_S[:3, 3])),
        "A_LT_B_rotation": float(np.linalg.norm(log_so3(Y[:3, :3] @ truth.A_LT_B[:3, :3].T))),
        "A_LT_B_translation": float(np.linalg.norm(Y[:3, 3] - truth.A_LT_B[:3, 3])),
        "weight": abs(solution.payload.payload.weight_N - truth.payload.weight_N),
        "cog": float(np.linalg.norm(solution.payload.payload.cog_m - truth.payload.cog_m)),
    }
    return predicted, observed, windows[-1][1] - 0.5


@pytest.mark.timeout(300)  # 20 runs of ~100 s simulated motion: about 1 min on a loaded machine
def test_predicted_standard_errors_are_within_a_factor_2_of_the_observed_over_20_seeds() -> None:
    """Default ``[calibrate]`` settings (10 tilted poses, zero point, flip, 2 s dwells):
    the RMS error over 20 seeds against the plan's predicted RMS (``sqrt(trace(cov))``).
    The F/T stream is sampled at 250 Hz (the predictions assume the same) to keep the test
    short."""
    section = CalibrateSection(ft_rate_hz=250.0)
    runs = [_offline_run(seed, section) for seed in range(20)]
    for key in runs[0][0]:
        predicted = math.sqrt(np.mean([r[0][key] ** 2 for r in runs]))
        observed = math.sqrt(np.mean([r[1][key] ** 2 for r in runs]))
        assert 0.5 <= observed / predicted <= 2.0, (key, predicted, observed)
    assert max(r[2] for r in runs) < 180.0  # simulated motion, settling and dwells


def test_limits_reject_a_tilt_beyond_a_quarter_turn() -> None:
    with pytest.raises(ValueError, match="max_tilt_deg"):
        dataclasses.replace(PlanLimits(), max_tilt_deg=95.0)


@pytest.mark.parametrize(
    ("mode", "labels", "keys"),
    [
        ("handeye", {"tilt"}, {"A_F_S_rotation_deg", "A_LT_B_translation_mm"}),
        ("payload", {"tilt", "zero", "flip"}, {"weight_N", "cog_mm", "F0_N"}),
    ],
)
def test_each_mode_plans_and_predicts_what_it_solves(
    mode: PlanMode, labels: set[str], keys: set[str]
) -> None:
    world = World(commanded_scenario(PAPER, 0), 0, start_s=0.0)
    plan = plan_calibration(
        mode,
        world.true_flange_pose(0.0),
        world.true_sensor_pose(0.0),
        _prior(world),
        PlanLimits(tilted_poses=5),
    )
    assert {p.label.split("-")[0] for p in plan.poses} == labels
    assert keys <= set(plan.predicted)
    other = {"weight_N"} if mode == "handeye" else {"A_F_S_rotation_deg"}
    assert not other & set(plan.predicted)


# --- the excitation for the inertia ----------------------------------------------------------


@pytest.mark.parametrize(
    ("speed", "accel", "tilt", "tool"), [(30.0, 60.0, 50.0, 90.0), (60.0, 110.0, 20.0, 10.0)]
)
def test_the_excitation_keeps_within_the_move_and_turn_limits(
    speed: float, accel: float, tilt: float, tool: float
) -> None:
    limits = PlanLimits(max_tilt_deg=tilt, max_tool_rotation_deg=tool)
    excitation = plan_excitation(limits, speed, accel)
    assert {s.axis for s in excitation.swings} == {0, 1, 2}
    # sampled finely: the turn, its rate and acceleration by differences
    dt = 1e-3
    t = np.arange(0.0, excitation.duration_s + dt, dt)
    theta = np.array([excitation.rotation_vector(ti) for ti in t])
    rate = np.diff(theta, axis=0) / dt
    acceleration = np.diff(rate, axis=0) / dt
    assert np.degrees(np.max(np.abs(theta[:, :2]))) <= tilt + 1e-9
    assert np.degrees(np.max(np.abs(theta[:, 2]))) <= tool + 1e-9
    assert np.degrees(np.max(np.abs(rate))) <= speed * 1.001
    assert np.degrees(np.max(np.abs(acceleration))) <= accel * 1.001
    # it starts and ends where it started, at rest
    np.testing.assert_allclose(theta[[0, -1]], 0.0, atol=1e-6)
    np.testing.assert_allclose(rate[[0, -1]], 0.0, atol=1e-2)
    # each axis is swung at two frequencies with the same peak acceleration
    for axis in range(3):
        swings = [s for s in excitation.swings if s.axis == axis]
        assert len({round(s.omega_rad_s, 9) for s in swings}) == 2
        assert len({round(s.peak_acceleration_rad_s2, 9) for s in swings}) == 1


def test_the_plan_has_an_excitation_where_it_has_a_zero_point() -> None:
    world = World(commanded_scenario(PAPER, 0), 0, start_s=0.0)
    prior = _prior(world)
    args = (world.true_flange_pose(0.0), world.true_sensor_pose(0.0), prior, PlanLimits())
    without = plan_calibration("payload", *args)
    plan = plan_calibration("payload", *args, excitation=True)
    assert without.excitation is None
    assert plan.excitation is not None
    # the time estimate includes it (and a settling after it)
    assert plan.motion_time_s > without.motion_time_s + plan.excitation.duration_s
    assert plan_calibration("handeye", *args, excitation=True).excitation is None
    assert parse_config("[calibrate]\nexcitation = false\n").calibrate.excitation is False


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_excitation_identifies_the_inertia_on_the_virtual_cell(seed: int) -> None:
    # The commanded cell offline (as bench/excitation_accuracy.py runs it): the default
    # limits' swings streamed at 10 ms to the robot, the inertia fitted with a centre of
    # gravity 0.05 mm off on every axis (fitted beside it). Within 1 % of the largest
    # moment, every parameter within 3 of its stated errors (bench/excitation_accuracy.py
    # over 20 seeds: largest error 0.0020 kg*m^2, all within 3, 97.5 % within 2). Before
    # the F/T rows were averaged with the estimate's hat weights the bang-bang accelerations
    # of the follower left 0.006 kg*m^2 of bias on every moment, 2-3 times the errors.
    fit, error = measure(seed, 5e-5)
    J = np.asarray(PAPER.payload.inertia_kgm2)
    assert np.max(np.abs(error)) < 0.01 * np.max(J)
    assert np.all(np.abs(error) < 3.0 * fit.std_errors), error / fit.std_errors
    assert fit.implausible is None
    assert 1e-4 < float(np.max(fit.std_errors)) < 0.01


def _burst_losses(data: Dataset, loss: float, seed: int) -> Dataset:
    """``data`` with bursts of 10-60 ms of its F/T samples lost, ``loss`` of them in all
    (what a starved process loses)."""
    rng = np.random.default_rng(seed)
    n = len(data.ft.t)
    keep = np.ones(n, dtype=bool)
    while 1.0 - keep.mean() < loss:
        start = int(rng.integers(0, n))
        keep[start : start + int(rng.integers(10, 60))] = False
    ft = data.ft
    temp_c = None if ft.temp_c is None else ft.temp_c[keep]
    return dataclasses.replace(
        data, ft=dataclasses.replace(ft, t=ft.t[keep], wrench=ft.wrench[keep], temp_c=temp_c)
    )


def _solution(world: World) -> CalibrationSolution:
    """The static fit of the cell's payload, as calibrate's solve hands it on (exact data)."""
    rng = np.random.default_rng(4)
    R = random_rotation(rng, 12)
    payload = world.truth.payload
    W = gravity_wrench(payload, R) + np.r_[payload.F0_N, payload.M0_Nm]
    return CalibrationSolution(None, identify_joint(W, R), None, None)


def test_swings_that_lost_too_many_ft_samples_give_no_inertia_and_say_why() -> None:
    # 40 % of the F/T samples lost in bursts (an in-process run on a loaded machine loses
    # 20-40 %): beyond what was measured to leave the errors covered (30 %), the inertia
    # is not fitted and the reason names the loss (it was fitted and stored).
    world, data = excitation_session(0)
    fit, why = excitation_inertia(_burst_losses(data, 0.4, 1), _solution(world), None)
    assert fit is None
    assert why is not None
    assert "of the F/T samples were lost" in why
    assert "need at most 30 %" in why
    assert lost_fraction(_burst_losses(data, 0.4, 1).ft.t) == pytest.approx(0.4, abs=0.01)


def test_swings_that_lost_some_ft_samples_still_give_a_covered_inertia() -> None:
    # 20 % lost in bursts, below the limit: fitted, within 3 stated errors. (A grid time
    # whose averaging hat lacks rows is left out: its mean is shifted; with partial hats
    # the moments came out 1.1-1.7 errors low in the mean of 8 seeds at 5-30 % lost, with
    # full hats 0.4-0.9, the no-loss figure. One seed here does not tell them apart.)
    world, data = excitation_session(1)
    fit, why = excitation_inertia(_burst_losses(data, 0.2, 2), _solution(world), None)
    assert why is None
    assert fit is not None
    error = (fit.inertia_kgm2 - np.asarray(PAPER.payload.inertia_kgm2))[SIX]
    assert np.all(np.abs(error) < 3.0 * fit.std_errors), error / fit.std_errors
