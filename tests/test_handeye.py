"""The global kinematic model: hand-eye ``X = A_F_S`` and robot-world ``Y = A_LT_B``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.frames import (
    exp_so3,
    invert,
    log_so3,
    make_transform,
    random_rotation,
    transform_error,
)
from ftbridge.estimator.global_model import (
    GlobalModelFit,
    PoseNoise,
    sensor_pose_from_robot,
    solve_global_model,
)
from ftbridge.estimator.handeye import (
    check_rotation_diversity,
    measure_rotation_diversity,
    pair_indices,
    relative_motions,
    solve_axxb,
    solve_axxb_linear,
    solve_robot_world,
)

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]

EXACT = 1e-9
seeds = st.integers(min_value=0, max_value=2**32 - 1)
exact_settings = settings(derandomize=True, deadline=None, max_examples=40)


def _rz(angle_rad: float) -> FloatArray:
    return exp_so3(np.array([0.0, 0.0, angle_rad]))


def _errors(estimate: FloatArray, truth: FloatArray) -> tuple[float, float]:
    """Rotation (deg) and translation (mm) error."""
    rotation, translation = transform_error(estimate, truth)
    return float(np.degrees(rotation)), 1e3 * float(translation)


@dataclass(frozen=True)
class Cell:
    """Poses as measured and the true transforms."""

    A_B_F: FloatArray
    A_LT_T: FloatArray
    A_T_S: FloatArray
    A_F_S: FloatArray
    A_LT_B: FloatArray


def _random_cell(rng: np.random.Generator, A_B_F: FloatArray) -> Cell:
    """Random X (up to 0.3 m), Y (up to 2 m), A_T_S; exact tracker poses for ``A_B_F``."""
    X = make_transform(random_rotation(rng), rng.uniform(-0.3, 0.3, 3))
    Y = make_transform(random_rotation(rng), rng.uniform(-2.0, 2.0, 3))
    A_T_S = make_transform(random_rotation(rng), rng.uniform(-0.2, 0.2, 3))
    # A_LT_T = Y B X A_T_S^-1
    A_LT_T = Y @ A_B_F @ X @ invert(A_T_S)
    return Cell(A_B_F, A_LT_T, A_T_S, X, Y)


def _diverse_flange_poses(rng: np.random.Generator, n: int) -> FloatArray:
    return make_transform(random_rotation(rng, n), rng.uniform(-1.5, 1.5, (n, 3)))


def _paper_like_cell(rng: np.random.Generator, n_poses: int = 20) -> Cell:
    """An IRB 6640-like cell seen by an AT960, with the measurement noise of both.

    Flange 1.5-2.5 m from the base, tool pointing down, tilted up to 40 deg about a random
    horizontal axis and turned up to 90 deg about the tool axis; tracker 3-5 m from the base.
    Noise per axis: tracker 10 um + 5 um/m and 0.002 deg, robot 0.05 mm and 0.005 deg.
    """
    X = make_transform(
        _rz(rng.uniform(-np.pi, np.pi)) @ exp_so3(rng.normal(0.0, np.radians(1.0), 3)),
        [rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.02, 0.06)],
    )
    distance, heading = rng.uniform(3.0, 5.0), rng.uniform(-np.pi, np.pi)
    Y = make_transform(
        _rz(rng.uniform(-np.pi, np.pi)) @ exp_so3(rng.normal(0.0, np.radians(0.2), 3)),
        [distance * np.cos(heading), distance * np.sin(heading), rng.uniform(-1.0, 0.0)],
    )
    A_T_S = make_transform(random_rotation(rng), rng.uniform(-0.2, 0.2, 3))
    poses = []
    for _ in range(n_poses):
        azimuth, reach = rng.uniform(-np.radians(60), np.radians(60)), rng.uniform(1.4, 2.1)
        tilt_axis = rng.uniform(0.0, 2 * np.pi)
        tilt = np.radians(rng.uniform(0.0, 40.0)) * np.array(
            [np.cos(tilt_axis), np.sin(tilt_axis), 0.0]
        )
        tool_down = _rz(azimuth) @ exp_so3(np.array([np.pi, 0.0, 0.0]))
        R = exp_so3(tilt) @ tool_down @ _rz(rng.uniform(-np.pi / 2, np.pi / 2))
        position = [reach * np.cos(azimuth), reach * np.sin(azimuth), rng.uniform(0.5, 1.5)]
        poses.append(make_transform(R, position))
    B_true = np.array(poses)
    T_true = Y @ B_true @ X @ invert(A_T_S)
    tracker_std = 10e-6 + 5e-6 * np.linalg.norm(T_true[:, :3, 3], axis=1)
    A_LT_T = make_transform(
        exp_so3(rng.normal(0.0, np.radians(0.002), (n_poses, 3))) @ T_true[:, :3, :3],
        T_true[:, :3, 3] + tracker_std[:, None] * rng.normal(size=(n_poses, 3)),
    )
    A_B_F = make_transform(
        exp_so3(rng.normal(0.0, np.radians(0.005), (n_poses, 3))) @ B_true[:, :3, :3],
        B_true[:, :3, 3] + rng.normal(0.0, 0.05e-3, (n_poses, 3)),
    )
    return Cell(A_B_F, A_LT_T, A_T_S, X, Y)


def _motions(cell: Cell) -> tuple[FloatArray, FloatArray]:
    return relative_motions(cell.A_B_F, cell.A_LT_T @ cell.A_T_S)


# --- pairs and motions ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("selection", "expected"),
    [
        ("all", [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]),
        ("consecutive", [[0, 1], [1, 2], [2, 3]]),
        ("star", [[0, 1], [0, 2], [0, 3]]),
        ("auto", [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]),
    ],
)
def test_pair_selections(selection: str, expected: list[list[int]]) -> None:
    np.testing.assert_array_equal(pair_indices(4, selection), expected)


def test_auto_pairs_switch_to_the_star_for_many_poses() -> None:
    index = pair_indices(60)
    assert index.shape == (59, 2)
    assert np.all(index[:, 0] == 0)


@pytest.mark.parametrize("bad", [[[0, 4]], [[1, 1]], [[0, 1, 2]], [[0.0, 1.0]], "every"])
def test_bad_pairs_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="pair"):
        pair_indices(4, bad)  # type: ignore[arg-type]


def test_one_pose_makes_no_motion() -> None:
    with pytest.raises(EstimationError, match="at least 2 poses"):
        pair_indices(1)


@given(seed=seeds, n_poses=st.integers(min_value=2, max_value=8))
@exact_settings
def test_relative_motions_satisfy_ax_equals_xb(seed: int, n_poses: int) -> None:
    rng = np.random.default_rng(seed)
    cell = _random_cell(rng, _diverse_flange_poses(rng, n_poses))
    A, B = _motions(cell)
    assert A.shape == B.shape == (n_poses * (n_poses - 1) // 2, 4, 4)
    np.testing.assert_allclose(A @ cell.A_F_S, cell.A_F_S @ B, atol=EXACT)


# --- exact data ----------------------------------------------------------------------------


@given(seed=seeds, n_poses=st.integers(min_value=4, max_value=10))
@exact_settings
def test_exact_poses_are_solved_exactly_by_every_solver(seed: int, n_poses: int) -> None:
    rng = np.random.default_rng(seed)
    cell = _random_cell(rng, _diverse_flange_poses(rng, n_poses))
    A, B = _motions(cell)
    linear = solve_axxb_linear(A, B)
    closed_form = solve_axxb(A, B)
    fit = solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S)

    assert linear.orthonormality_error < EXACT
    np.testing.assert_allclose(linear.rotation_raw, cell.A_F_S[:3, :3], atol=EXACT)
    for X in (linear.A_F_S, closed_form, fit.A_F_S_closed_form, fit.A_F_S):
        np.testing.assert_allclose(X, cell.A_F_S, atol=EXACT)
    for Y in (fit.A_LT_B_linear, fit.A_LT_B_closed_form, fit.A_LT_B):
        np.testing.assert_allclose(Y, cell.A_LT_B, atol=EXACT)
    np.testing.assert_allclose(
        solve_robot_world(cell.A_B_F, cell.A_LT_T @ cell.A_T_S, closed_form),
        cell.A_LT_B,
        atol=EXACT,
    )
    assert fit.n_poses == n_poses
    assert fit.rms_rotation_deg < EXACT
    assert fit.rms_position_mm < EXACT
    np.testing.assert_allclose(
        sensor_pose_from_robot(fit, cell.A_B_F), cell.A_LT_T @ cell.A_T_S, atol=EXACT
    )


def test_sensor_pose_from_robot_takes_a_fit_or_the_two_transforms() -> None:
    rng = np.random.default_rng(7)
    cell = _random_cell(rng, _diverse_flange_poses(rng, 6))
    fit = solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S)
    single = sensor_pose_from_robot((cell.A_F_S, cell.A_LT_B), cell.A_B_F[2])
    np.testing.assert_allclose(single, cell.A_LT_T[2] @ cell.A_T_S, atol=EXACT)
    np.testing.assert_allclose(sensor_pose_from_robot(fit, cell.A_B_F[2]), single, atol=EXACT)
    with pytest.raises(ValueError, match="must both be"):
        sensor_pose_from_robot((cell.A_B_F, cell.A_LT_B), cell.A_B_F)


# --- conditioning --------------------------------------------------------------------------


def _all_solvers_refuse(cell: Cell, match: str) -> str:
    """Every solver raises EstimationError matching ``match``; returns the message."""
    A, B = _motions(cell)
    with pytest.raises(EstimationError, match=match) as caught:
        check_rotation_diversity(A)
    with pytest.raises(EstimationError, match=match):
        solve_axxb_linear(A, B)
    with pytest.raises(EstimationError, match=match):
        solve_axxb(A, B)
    with pytest.raises(EstimationError, match=match):
        solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S)
    return str(caught.value)


@given(seed=seeds, n_poses=st.integers(min_value=3, max_value=10))
@exact_settings
def test_pure_translations_are_refused(seed: int, n_poses: int) -> None:
    rng = np.random.default_rng(seed)
    R0 = random_rotation(rng)
    A_B_F = make_transform(np.broadcast_to(R0, (n_poses, 3, 3)), rng.uniform(-1, 1, (n_poses, 3)))
    message = _all_solvers_refuse(_random_cell(rng, A_B_F), "pure translations")
    assert "largest relative rotation between poses is" in message
    assert "add poses that tilt the flange" in message


@given(seed=seeds, n_poses=st.integers(min_value=3, max_value=10))
@exact_settings
def test_rotations_about_one_axis_are_refused(seed: int, n_poses: int) -> None:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    step = np.radians(rng.uniform(10.0, 40.0))
    angles = rng.uniform(-np.pi, np.pi) + step * np.arange(n_poses)
    R = exp_so3(angles[:, None] * axis) @ random_rotation(rng)
    A_B_F = make_transform(R, rng.uniform(-1.5, 1.5, (n_poses, 3)))
    message = _all_solvers_refuse(_random_cell(rng, A_B_F), "parallel")
    assert "axis-spread singular values" in message
    assert "add poses rotating the flange about another axis" in message


def test_small_rotations_are_refused() -> None:
    rng = np.random.default_rng(3)
    R = exp_so3(rng.normal(0.0, np.radians(0.8), (8, 3)))
    cell = _random_cell(rng, make_transform(R, rng.uniform(-1, 1, (8, 3))))
    _all_solvers_refuse(cell, "pure translations")
    A, _ = _motions(cell)
    report = check_rotation_diversity(A, min_rotation_deg=0.5, min_axis_spread=0.05)
    assert 0.5 < report.max_angle_deg < 5.0


def test_diversity_report_of_two_perpendicular_axes() -> None:
    angles = np.radians([20.0, -30.0, 45.0, 25.0])
    axes = np.array([[1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 0], [0, 0, 1.0]])
    A = make_transform(exp_so3(angles[:, None] * axes), np.zeros((4, 3)))
    report = check_rotation_diversity(A)
    assert report.n_motions == report.n_rotating == 4
    assert report.max_angle_deg == pytest.approx(45.0)
    np.testing.assert_allclose(report.axis_spread, [np.sqrt(0.5), np.sqrt(0.5), 0.0], atol=1e-12)
    np.testing.assert_allclose(np.abs(report.principal_axes_F[2]), [0.0, 1.0, 0.0], atol=1e-12)


def test_axis_spread_threshold_is_a_keyword() -> None:
    # Axes 6 deg apart: below the default spread, accepted with a looser threshold.
    tilt = np.radians(6.0)
    axes = np.array([[0.0, 0.0, 1.0], [np.sin(tilt), 0.0, np.cos(tilt)]])
    A = make_transform(exp_so3(np.radians(30.0) * axes), np.zeros((2, 3)))
    with pytest.raises(EstimationError, match="parallel"):
        check_rotation_diversity(A)
    report = check_rotation_diversity(A, min_axis_spread=0.02)
    assert report.axis_spread[1] == pytest.approx(np.sin(tilt / 2), rel=1e-9)


def test_half_turns_do_not_count_towards_the_axis_spread() -> None:
    A = make_transform(exp_so3(np.radians([[0, 0, 30.0], [179.0, 0, 0]])), np.zeros((2, 3)))
    report = measure_rotation_diversity(A)
    assert report.n_rotating == 1
    assert report.max_angle_deg == pytest.approx(179.0)


def test_half_turns_do_not_confuse_the_closed_form() -> None:
    # Near a half turn the sign of log(R) flips with the slightest noise; such motions must not
    # enter the Park-Martin sum (with them, R_X comes out up to 180 deg wrong).
    for seed in range(20):
        rng = np.random.default_rng(seed)
        A_B_F = _diverse_flange_poses(rng, 6)
        for k, axis in ((1, [1.0, 0, 0]), (2, [0, 1.0, 0]), (3, [0, 0, 1.0])):
            half_turn = make_transform(exp_so3(np.pi * np.array(axis)), rng.uniform(-1, 1, 3))
            A_B_F[k] = A_B_F[0] @ half_turn
        cell = _random_cell(rng, A_B_F)
        wobble = exp_so3(rng.normal(0.0, 1e-6, (6, 3)))
        A_LT_S = make_transform(wobble @ cell.A_LT_T[:, :3, :3], cell.A_LT_T[:, :3, 3]) @ cell.A_T_S
        X = solve_axxb(*relative_motions(cell.A_B_F, A_LT_S))
        assert _errors(X, cell.A_F_S)[0] < 1e-3


def test_two_poses_are_too_few_for_the_global_model() -> None:
    rng = np.random.default_rng(4)
    cell = _random_cell(rng, _diverse_flange_poses(rng, 2))
    with pytest.raises(EstimationError, match="at least 3 poses"):
        solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S)


@pytest.mark.parametrize(
    "noise",
    [PoseNoise(robot_position_std_m=-1.0), PoseNoise(tracker_rotation_std_deg=[0.1, 0.2])],
)
def test_bad_noise_levels_are_refused(noise: PoseNoise) -> None:
    rng = np.random.default_rng(5)
    cell = _random_cell(rng, _diverse_flange_poses(rng, 5))
    with pytest.raises(ValueError, match="non-negative number or one per pose"):
        solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S, noise=noise)


# --- noisy data: the paper's cell ----------------------------------------------------------

N_SEEDS = 20


@pytest.fixture(scope="module")
def noisy_fits() -> list[tuple[Cell, GlobalModelFit]]:
    fits = []
    for seed in range(N_SEEDS):
        cell = _paper_like_cell(np.random.default_rng(seed))
        fits.append((cell, solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S)))
    return fits


def test_refined_model_is_accurate_in_the_paper_cell(
    noisy_fits: list[tuple[Cell, GlobalModelFit]],
) -> None:
    for cell, fit in noisy_fits:
        X_deg, X_mm = _errors(fit.A_F_S, cell.A_F_S)
        Y_deg, Y_mm = _errors(fit.A_LT_B, cell.A_LT_B)
        assert X_deg < 0.02
        assert X_mm < 0.2
        assert Y_deg < 0.01
        assert Y_mm < 0.3
        assert 0.3 < fit.reduced_chi2 < 3.0
        assert fit.rms_position_mm < 0.3
        assert fit.rms_rotation_deg < 0.03
        assert fit.linear.orthonormality_error > 1e-7  # noise bends the raw rotation block
        assert fit.diversity.axis_spread[2] > 0.1


def _tangent_error(X: FloatArray, Y: FloatArray, cell: Cell) -> FloatArray:
    """True minus estimate in the fit's tangent convention (left rotation, parent frame)."""
    return np.concatenate(
        [
            log_so3(cell.A_F_S[:3, :3] @ X[:3, :3].T),
            cell.A_F_S[:3, 3] - X[:3, 3],
            log_so3(cell.A_LT_B[:3, :3] @ Y[:3, :3].T),
            cell.A_LT_B[:3, 3] - Y[:3, 3],
        ]
    )


def test_refined_model_is_at_least_as_good_as_the_linear_reference(
    noisy_fits: list[tuple[Cell, GlobalModelFit]],
) -> None:
    refined, linear = [], []
    for cell, fit in noisy_fits:
        refined.append([*_errors(fit.A_F_S, cell.A_F_S), *_errors(fit.A_LT_B, cell.A_LT_B)])
        linear.append(
            [*_errors(fit.linear.A_F_S, cell.A_F_S), *_errors(fit.A_LT_B_linear, cell.A_LT_B)]
        )
    # Mean rotation (deg) and translation (mm) errors of X and Y over the seeds.
    assert np.all(np.mean(refined, axis=0) <= np.mean(linear, axis=0))
    # And in the metric of the fit's own covariance (chi^2 with 12 degrees of freedom).
    mahalanobis = np.array(
        [
            [
                e @ np.linalg.solve(fit.covariance, e)
                for e in (
                    _tangent_error(fit.A_F_S, fit.A_LT_B, cell),
                    _tangent_error(fit.linear.A_F_S, fit.A_LT_B_linear, cell),
                )
            ]
            for cell, fit in noisy_fits
        ]
    )
    assert mahalanobis[:, 0].mean() < mahalanobis[:, 1].mean()


def test_standard_errors_agree_with_the_error_spread(
    noisy_fits: list[tuple[Cell, GlobalModelFit]],
) -> None:
    z = []
    for cell, fit in noisy_fits:
        std = np.concatenate(
            [
                np.radians(fit.A_F_S_rotation_std_deg),
                1e-3 * fit.A_F_S_translation_std_mm,
                np.radians(fit.A_LT_B_rotation_std_deg),
                1e-3 * fit.A_LT_B_translation_std_mm,
            ]
        )
        np.testing.assert_allclose(std, np.sqrt(np.diag(fit.covariance)), rtol=1e-12)
        z.append(_tangent_error(fit.A_F_S, fit.A_LT_B, cell) / std)
    # Empirical spread of the normalised errors, per block of 3 parameters x N_SEEDS seeds.
    spread = np.sqrt(np.mean(np.square(z).reshape(N_SEEDS, 4, 3), axis=(0, 2)))
    assert np.all(spread > 0.5)
    assert np.all(spread < 2.0)


def test_covariance_is_scaled_by_the_residual_variance(
    noisy_fits: list[tuple[Cell, GlobalModelFit]],
) -> None:
    # Declaring every noise 10x larger changes the weights' scale only: reduced chi^2 drops
    # 100-fold and the covariance, rescaled by it, stays.
    cell, fit = noisy_fits[0]
    loud = PoseNoise(
        tracker_position_std_m=100e-6,
        tracker_position_std_per_m=50e-6,
        tracker_rotation_std_deg=0.02,
        robot_position_std_m=0.5e-3,
        robot_rotation_std_deg=0.05,
    )
    refit = solve_global_model(cell.A_B_F, cell.A_LT_T, cell.A_T_S, noise=loud)
    assert refit.reduced_chi2 == pytest.approx(fit.reduced_chi2 / 100, rel=1e-6)
    np.testing.assert_allclose(refit.covariance, fit.covariance, rtol=1e-5, atol=1e-16)
    np.testing.assert_allclose(refit.A_F_S, fit.A_F_S, atol=1e-12)


def test_robust_loss_resists_a_tracker_blunder() -> None:
    for seed in range(3):
        cell = _paper_like_cell(np.random.default_rng(100 + seed))
        A_LT_T = cell.A_LT_T.copy()
        A_LT_T[3, :3, 3] += [2e-3, -1e-3, 1e-3]  # one pose 2.4 mm off
        plain = solve_global_model(cell.A_B_F, A_LT_T, cell.A_T_S)
        robust = solve_global_model(cell.A_B_F, A_LT_T, cell.A_T_S, loss="soft_l1")
        assert _errors(robust.A_F_S, cell.A_F_S)[1] < 0.1
        assert _errors(robust.A_F_S, cell.A_F_S)[1] < _errors(plain.A_F_S, cell.A_F_S)[1]
        assert np.argmax(robust.residual_position_mm) == 3


def test_per_pose_noise_levels_weight_the_poses() -> None:
    # A pose declared 100x noisier than the rest counts for next to nothing: the fit is that
    # of the other poses, whatever that pose says.
    cell = _paper_like_cell(np.random.default_rng(11))
    A_LT_T = cell.A_LT_T.copy()
    A_LT_T[5, :3, 3] += [0.0, 0.0, 5e-3]
    tracker_std = np.full(20, 10e-6)
    tracker_std[5] = 1e-3
    others = np.arange(20) != 5
    without = solve_global_model(cell.A_B_F[others], A_LT_T[others], cell.A_T_S)
    plain = solve_global_model(cell.A_B_F, A_LT_T, cell.A_T_S)
    weighted = solve_global_model(
        cell.A_B_F, A_LT_T, cell.A_T_S, noise=PoseNoise(tracker_position_std_m=tracker_std)
    )
    for transform in ("A_F_S", "A_LT_B"):
        _, weighted_mm = _errors(getattr(weighted, transform), getattr(without, transform))
        _, plain_mm = _errors(getattr(plain, transform), getattr(without, transform))
        assert weighted_mm < 0.01
        assert weighted_mm < plain_mm / 5
