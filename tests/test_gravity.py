"""Gravity identification on the paper's case: joint estimator and the paper's procedure."""

import numpy as np
import pytest
from paper_case import identification_poses, paper_cell, static_means

from ftbridge.errors import EstimationError
from ftbridge.estimator.frames import exp_so3, random_rotation
from ftbridge.estimator.gravity import (
    direction_spread,
    flip_pose_indices,
    identify_joint,
    identify_paper,
    tilt_angles_deg,
)
from ftbridge.estimator.payload import FloatArray, PayloadParams, gravity_wrench

pytestmark = pytest.mark.offline

CELL = paper_cell()


def _exact(payload: PayloadParams, R: FloatArray) -> FloatArray:
    offsets: FloatArray = np.concatenate([payload.F0_N, payload.M0_Nm])
    return gravity_wrench(payload, R) + offsets


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_exact_data_gives_exact_answer(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = random_rotation(rng, 8)
    truth = PayloadParams(
        rng.uniform(10, 300),
        rng.normal(0, 0.05, 3),
        rng.normal(0, 5, 3),
        rng.normal(0, 0.5, 3),
        exp_so3(rng.normal(0, 0.01, 3)) @ np.array([0.0, 0.0, -1.0]),
    )
    fit = identify_joint(_exact(truth, R), R)
    assert fit.payload.weight_N == pytest.approx(truth.weight_N, abs=1e-9)
    np.testing.assert_allclose(fit.payload.cog_m, truth.cog_m, atol=1e-12)
    np.testing.assert_allclose(fit.payload.F0_N, truth.F0_N, atol=1e-9)
    np.testing.assert_allclose(fit.payload.M0_Nm, truth.M0_Nm, atol=1e-9)
    np.testing.assert_allclose(fit.payload.gravity_dir, truth.gravity_dir, atol=1e-12)
    assert fit.force_rms < 1e-9


@pytest.mark.parametrize("seed", range(5))
def test_paper_case_tracker_poses(seed: int) -> None:
    rng = np.random.default_rng(seed)
    data = static_means(CELL, identification_poses(CELL, rng), rng)
    fit = identify_joint(data.wrench, data.R_LT_S)
    assert abs(fit.payload.weight_N - 176.032) < 0.05
    assert np.max(np.abs(fit.payload.cog_m - CELL.payload.cog_m)) < 0.3e-3
    np.testing.assert_allclose(fit.payload.F0_N, CELL.payload.F0_N, atol=0.05)
    np.testing.assert_allclose(fit.payload.M0_Nm, CELL.payload.M0_Nm, atol=0.01)
    # The tracker is levelled: gravity along -Z within the standard errors' reach.
    assert np.max(np.abs(tilt_angles_deg(fit.payload.gravity_dir))) < 0.01


@pytest.mark.parametrize("seed", range(5))
def test_robot_only_poses_recover_the_base_tilt(seed: int) -> None:
    rng = np.random.default_rng(seed)
    data = static_means(CELL, identification_poses(CELL, rng), rng)
    fit = identify_joint(data.wrench, data.R_B_S)
    true_tilt = tilt_angles_deg(CELL.base_tilt_gravity_dir)
    assert np.max(np.abs(true_tilt)) > 0.1  # the scenario's base really is tilted
    np.testing.assert_allclose(tilt_angles_deg(fit.payload.gravity_dir), true_tilt, atol=0.01)
    assert abs(fit.payload.weight_N - 176.032) < 0.05
    # Holding the direction at nominal instead leaves a visibly larger force residual.
    nominal = identify_joint(data.wrench, data.R_B_S, estimate_gravity_dir=False)
    assert nominal.force_rms > 3 * fit.force_rms


def test_standard_errors_match_the_observed_spread() -> None:
    errors, stds = [], []
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        data = static_means(CELL, identification_poses(CELL, rng), rng)
        fit = identify_joint(data.wrench, data.R_LT_S)
        errors.append(
            np.concatenate(
                [[fit.payload.weight_N - 176.032], fit.payload.cog_m - CELL.payload.cog_m]
            )
        )
        stds.append(np.concatenate([[fit.std_errors["weight_N"]], fit.std_errors["cog_m"]]))
    ratio = np.std(errors, axis=0) / np.mean(stds, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


def test_paper_procedure_on_the_paper_case() -> None:
    rng = np.random.default_rng(11)
    data = static_means(CELL, identification_poses(CELL, rng), rng)
    assert flip_pose_indices(data.R_LT_S) == (0, 1)
    fit = identify_paper(data.wrench, data.R_LT_S)
    assert fit.method == "paper"
    assert abs(fit.payload.weight_N - 176.032) < 0.05
    assert np.max(np.abs(fit.payload.cog_m - CELL.payload.cog_m)) < 0.3e-3
    np.testing.assert_allclose(fit.payload.F0_N, CELL.payload.F0_N, atol=0.05)


def test_paper_procedure_suffers_from_an_unlevelled_flip_where_the_joint_does_not() -> None:
    rng = np.random.default_rng(3)
    data = static_means(CELL, identification_poses(CELL, rng, level_in="robot"), rng)
    # Flip poses levelled in the robot's own base frame, whose Z is 0.18 deg off gravity:
    # the paper's zero point picks up G * sin(tilt) = 0.55 N in Fx/Fy.
    paper = identify_paper(data.wrench, data.R_B_S)
    joint = identify_joint(data.wrench, data.R_B_S)
    paper_f0_err = np.linalg.norm(paper.payload.F0_N - CELL.payload.F0_N)
    joint_f0_err = np.linalg.norm(joint.payload.F0_N - CELL.payload.F0_N)
    assert paper_f0_err > 0.3
    assert joint_f0_err < 0.05


def test_too_few_poses_is_an_estimation_error() -> None:
    rng = np.random.default_rng(0)
    data = static_means(CELL, identification_poses(CELL, rng, n_tilted=1), rng)
    with pytest.raises(EstimationError, match="at least 4 static poses"):
        identify_joint(data.wrench, data.R_LT_S)
    with pytest.raises(EstimationError, match="at least 6 static poses"):
        identify_paper(data.wrench, data.R_LT_S)


def test_poses_about_one_vertical_axis_are_rejected() -> None:
    # Spinning the tool about the vertical only never changes gravity in the sensor frame.
    R = np.array([exp_so3([0.0, 0.0, a]) for a in np.linspace(0, 3, 8)])
    W = _exact(CELL.payload, R)
    assert direction_spread(R) < 1e-9
    with pytest.raises(EstimationError, match="tilt the tool about two"):
        identify_joint(W, R)


def test_missing_flip_poses_are_reported() -> None:
    rng = np.random.default_rng(1)
    R = exp_so3(rng.normal(0, 0.5, (8, 3)))
    with pytest.raises(EstimationError, match="needs a Z-down and a Z-up pose"):
        identify_paper(_exact(CELL.payload, R), R)


@pytest.mark.parametrize(("wrench_shape", "rot_shape"), [((5, 3), (5, 3, 3)), ((5, 6), (4, 3, 3))])
def test_bad_shapes_are_value_errors(
    wrench_shape: tuple[int, ...], rot_shape: tuple[int, ...]
) -> None:
    with pytest.raises(ValueError, match="must have shape"):
        identify_joint(np.zeros(wrench_shape), np.zeros(rot_shape))
